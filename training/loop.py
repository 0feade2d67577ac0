"""``wmgen train``: the joint ELBO (or BC) over 12-frame episodes, AdamW + 1cycle, gradient
clipping, bfloat16 autocast on CUDA, DDP (``wmgen.training.distributed``); ``--stage policy``:
the policy alone, on a trained model held fixed.

The run folder, exact resume, atomic checkpoints, metrics and summary are the training
skeleton's (``wmgen.training.skeleton``); this module supplies the world model's step. Each
step folder is a world-model folder (``WorldModel.save_pretrained``) plus the training state.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from wmgen.training.checkpoint import provenance
from wmgen.training.config import TrainConfig
from wmgen.training.distributed import DistributedContext
from wmgen.training.skeleton import (  # noqa: F401  (StepSampler, TrainingError, one_cycle: re-exported)
    Checkpoint,
    Step,
    StepSampler,
    TrainingError,
    TrainingRun,
    TrainingStep,
    one_cycle,
)

from wmgen.errors import WmgenError

MODEL_FILES = ("config.json", "model.safetensors")
"""The world-model files a step folder must hold to be resumed from (besides the training state)."""


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def build_model_config(cfg: TrainConfig, sensors):
    from wmgen.model.presets import MODEL_PRESETS, model_preset
    from wmgen.model.world_model import check_override_types
    from wmgen.sim.config import SensorConfig

    if isinstance(sensors, dict):
        sensors = SensorConfig.from_dict(sensors)
    overrides = check_override_types(MODEL_PRESETS[cfg.preset], cfg.model_overrides)
    try:
        return model_preset(cfg.preset, sensors, mode=cfg.mode, **overrides)
    except (TypeError, ZeroDivisionError) as e:  # a value a nested config's own checks cannot compare
        raise ValueError(f"model overrides {cfg.model_overrides}: {e}") from None


def open_training_data(data: str, window: int, stride: int, verify: bool = True):
    """The dataset of a training run, checked before any work: shards against the manifest's
    checksums, no foreign files, and at least one window of ``window`` frames."""
    from wmgen.data.dataset import EpisodeWindowDataset

    dataset = EpisodeWindowDataset(data, window=window, stride=stride, verify=verify)
    if len(dataset) == 0:
        longest = max((int(d["frames"]) for d in dataset.drives), default=0)
        raise WmgenError(
            f"{data}: no window of {window} frames: "
            + (f"the longest usable drive has {longest} frames; give --window {longest} or less"
               if longest else "no usable drive (every drive crashed, or the dataset is empty)")
        )
    return dataset


class WorldModelStep(TrainingStep):
    """``wmgen train``'s step: the world model's loss (``WorldModel.loss``) on a batch of episodes,
    weight decay on matrices only; with ``cfg.rerun``, reconstructions at every checkpoint."""

    def __init__(self, cfg: TrainConfig, model_cfg, dataset, sensors: dict, device: torch.device,
                 dist: DistributedContext, resume_from: Path | None) -> None:
        from wmgen.decoders.base import init_decoder_from_dataset

        from wmgen.model.world_model import WorldModel

        try:
            model = WorldModel(model_cfg).to(device)
        except RuntimeError as e:  # sizes that pass the config's checks but not torch's
            raise WmgenError(f"the model cannot be built with overrides {cfg.model_overrides}: {e}") from None
        if resume_from is None:  # e.g. stylegan's data_prior: start from the data's mean frame; no-op otherwise
            init_decoder_from_dataset(model.decoder, dataset)
        else:
            from safetensors.torch import load_file

            model.load_state_dict(load_file(str(resume_from / "model.safetensors"), device=str(device)))
        decay, no_decay = [], []
        for n, p in model.named_parameters():
            if p.requires_grad:
                (no_decay if p.ndim < 2 or "norm" in n or "token" in n or "query" in n else decay).append(p)
        self.optimizer = torch.optim.AdamW(
            [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=cfg.lr, betas=(0.9, 0.99),
        )
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, one_cycle(cfg.steps, cfg.pct_start))
        self.params, self.grad_clip = list(model.parameters()), cfg.grad_clip
        self.model = model.train()
        # bc never runs the prior, and coarse decoder heads beyond loss_scales get no gradient
        self.module = dist.wrap(model, find_unused=True)
        self.device, self.amp = device, cfg.amp and device.type == "cuda"
        self.sensors, self.provenance = sensors, provenance(cfg.data)
        self.recon_log = None
        if cfg.rerun and dist.is_main:
            from wmgen.training.visualize import ReconstructionLogger

            self.recon_log = ReconstructionLogger(cfg.rerun)

    def loss(self, step: Step):
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            return self.module(step.batch, generator=step.generator)

    def checkpoint(self, step: Step) -> Checkpoint:
        # the sensor config travels with the model: deployment must render exactly what it trained on
        return Checkpoint(lambda folder: self.model.save_pretrained(folder, self.sensors, self.provenance))

    def saved(self, step: Step, folder: Path) -> None:
        if self.recon_log is not None:
            self.recon_log.log(self.model, step.batch, step.done)

    def close(self) -> None:
        if self.recon_log is not None:
            self.recon_log.close()


class PolicyStep(TrainingStep):
    """``wmgen train --stage policy``'s step: ``WorldModel.policy_loss`` with every weight but the
    policy's frozen at those of ``cfg.init``. A step folder is a whole world-model folder (the
    frozen parts copied), so ``wmgen eval`` and the studio read it as any other."""

    def __init__(self, cfg: TrainConfig, init, sensors: dict, device: torch.device,
                 resume_from: Path | None) -> None:
        from safetensors.torch import load_file

        model = init.to(device)
        if resume_from is not None:
            model.load_state_dict(load_file(str(resume_from / "model.safetensors"), device=str(device)))
        elif cfg.fresh_policy:  # torch's default initialisation, from the run's seed
            for m in model.policy.modules():
                if m is not model.policy and hasattr(m, "reset_parameters"):
                    m.reset_parameters()
        for p in model.parameters():
            p.requires_grad_(False)
        self.params = list(model.policy.parameters())
        for p in self.params:
            p.requires_grad_(True)
        self.optimizer = torch.optim.AdamW(self.params, lr=cfg.lr, betas=(0.9, 0.99), weight_decay=cfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, one_cycle(cfg.steps, cfg.pct_start))
        self.grad_clip, self.model = cfg.grad_clip, model.eval()
        self.sensors = sensors
        self.provenance = {**provenance(cfg.data), "policy_stage_of": str(cfg.init)}

    def loss(self, step: Step):
        return self.model.policy_loss(step.batch, generator=step.generator)

    def checkpoint(self, step: Step) -> Checkpoint:
        return Checkpoint(lambda folder: self.model.save_pretrained(folder, self.sensors, self.provenance))


POLICY_STAGE_KEYS = ("loss.", "policy.", "grid.policy_")


def _rebuilt_policy(model, cfg):
    """``model``'s weights in a model of ``cfg``, which differs from its config in the policy only;
    the new policy keeps torch's initialisation."""
    from wmgen.model.world_model import WorldModel

    new = WorldModel(cfg)
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("policy.")}
    missing, unexpected = new.load_state_dict(state, strict=False)
    assert not unexpected and all(k.startswith("policy.") for k in missing), (missing, unexpected)
    return new.eval()


def _policy_stage_model(cfg: TrainConfig, dataset):
    """The model of ``cfg.init``, checked against the run's mode, overrides and data."""
    from wmgen.model.presets import apply_overrides
    from wmgen.model.pretrained import load_world_model
    from wmgen.model.world_model import check_override_types

    model, meta = load_world_model(cfg.init)
    if model.cfg.mode != cfg.mode:
        raise WmgenError(f"{meta['path']}: a {model.cfg.mode} model; train its policy with --mode {model.cfg.mode}")
    # only the policy learns: the loss and the policy's own architecture may change, nothing else
    foreign = [k for k in cfg.model_overrides if not k.startswith(POLICY_STAGE_KEYS)]
    if foreign:
        raise WmgenError(f"--set {', '.join(foreign)}: the policy stage keeps {cfg.init}'s world model; "
                         f"only fields starting with {', '.join(POLICY_STAGE_KEYS)} may be set")
    if cfg.model_overrides:
        try:
            new_cfg = apply_overrides(model.cfg, check_override_types(model.cfg, cfg.model_overrides))
        except (TypeError, ValueError) as e:
            raise WmgenError(f"--set {cfg.model_overrides}: {e}") from None
        if any(not k.startswith("loss.") for k in cfg.model_overrides):
            if not cfg.fresh_policy:
                raise WmgenError(f"--set {', '.join(k for k in cfg.model_overrides if not k.startswith('loss.'))} "
                                 "changes the policy's architecture: it cannot continue the policy of "
                                 f"{cfg.init}; drop --keep-policy")
            model = _rebuilt_policy(model, new_cfg)
        model.cfg = new_cfg
    if model.cfg.loss.recover_weight > 0:
        raise WmgenError("the policy stage has no imagined-push term: give --set loss.recover_weight=0")
    sensors = dict(dataset.sensor_config)
    # both as JSON holds them (tuples as lists), so that only real differences are named
    plain, saved = json.loads(json.dumps(sensors)), json.loads(json.dumps(meta["sensors"]))
    if saved is not None and saved != plain:
        changed = sorted(k for k in set(plain) | set(saved) if plain.get(k) != saved.get(k))
        raise WmgenError(f"{cfg.data}: its sensors differ from those {meta['path']} was trained on "
                         f"({', '.join(changed)}); train the policy on data collected with the same sensors")
    return model, sensors


def train(cfg: TrainConfig) -> dict:
    """Train (or resume) a run; returns a summary with the final losses and timings."""
    cfg = cfg.resolved()
    dist = DistributedContext.from_env()
    device = dist.device if dist.enabled else _device(cfg.device)
    policy = cfg.stage == "policy"
    if policy and dist.enabled:
        raise WmgenError("the policy stage runs in one process: start it without torchrun")
    run = TrainingRun(  # checks the run folder before anything is read: a refusal leaves no trace
        cfg, desc=f"train {cfg.mode}" + (" policy" if policy else ""), required=MODEL_FILES,
        resume_free=TrainConfig.RESUME_FREE,
        postfix=("total", "action", "kl_raw") if policy else ("total", "rgb", "bev", "scan", "action", "kl_raw"),
        batch_unit="episodes", device=device, loader_workers=cfg.loader_workers, dist=dist,
    )
    dataset = open_training_data(cfg.data, cfg.window, cfg.stride, verify=dist.is_main)
    if policy:
        init, sensors = _policy_stage_model(cfg, dataset)
        return run.train(dataset, lambda resume_from: PolicyStep(cfg, init, sensors, device, resume_from))
    sensors = dict(dataset.sensor_config)
    model_cfg = build_model_config(cfg, sensors)
    return run.train(dataset, lambda resume_from: WorldModelStep(
        cfg, model_cfg, dataset, sensors, device, dist, resume_from))
