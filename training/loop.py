"""The training loop: joint ELBO (or BC) over 12-frame episodes, AdamW + 1cycle,
gradient clipping, atomic checkpoints, exact resume, JSONL metrics, DDP.

Batches are drawn by a stateless sampler: step k's episode indices depend only on
(seed, k), so a resumed run sees exactly the batches the uninterrupted run would
have, and under DDP each process takes its own slice of the same draw.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from wmgen.training.checkpoint import (
    load_training_state, provenance, resume_checkpoint, save_checkpoint, write_json_atomic,
)
from wmgen.errors import WmgenError
from wmgen.fileio import atomic_write_text
from wmgen.training.config import TrainConfig
from wmgen.training.distributed import DistributedContext


class TrainingError(WmgenError, RuntimeError):
    """Training cannot go on (non-finite loss, mismatched resume, ...)."""


class StepSampler(torch.utils.data.Sampler):
    """Yields, for steps start..steps-1, this rank's slice of a (seed, step)-seeded draw."""

    def __init__(self, size: int, batch: int, steps: int, start: int, seed: int, rank: int, world: int) -> None:
        self.size, self.batch, self.steps, self.start = size, batch, steps, start
        self.seed, self.rank, self.world = seed, rank, world

    def indices(self, step: int) -> list[int]:
        rng = np.random.default_rng([self.seed, step])
        draw = rng.integers(0, self.size, size=self.batch * self.world)
        return draw[self.rank * self.batch : (self.rank + 1) * self.batch].tolist()

    def __iter__(self):
        for step in range(self.start, self.steps):
            yield self.indices(step)

    def __len__(self) -> int:
        return self.steps - self.start


def one_cycle(total: int, pct_start: float, start: float = 1 / 25, final: float = 1e-4):
    """The 1cycle schedule (Smith 2018) as a multiplier of the peak rate: linear warm-up from
    ``start`` over ``pct_start`` of the steps, then cosine annealing to ``final``.
    (torch's OneCycleLR divides by zero when the warm-up is exactly one step.)"""
    warm = max(1, round(pct_start * total))

    def factor(step: int) -> float:
        if step < warm:
            return start + (1.0 - start) * step / warm
        progress = min(1.0, (step - warm) / max(1, total - warm))
        return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def _check_resume(run: Path, cfg: TrainConfig) -> None:
    saved = json.loads((run / "train_config.json").read_text())
    now = cfg.to_dict()
    diff = [k for k in now if k not in TrainConfig.RESUME_FREE and saved.get(k) != now[k]]
    if diff:
        raise TrainingError(
            f"{run}: --resume with different settings ({', '.join(f'{k}: {saved.get(k)!r} -> {now[k]!r}' for k in diff)}); "
            f"resume with the original arguments or train into a new --out"
        )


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


MODEL_FILES = ("config.json", "model.safetensors", "training_state.safetensors", "training_state.json")
"""What a world-model step folder must hold to be resumed from."""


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


def train(cfg: TrainConfig) -> dict:
    """Train (or resume) a run; returns a summary with the final losses and timings."""
    from wmgen.decoders.base import init_decoder_from_dataset
    from wmgen.fileio import check_output_dir
    from wmgen.model.world_model import WorldModel

    cfg = cfg.resolved()
    dist = DistributedContext.from_env()
    device = dist.device if dist.enabled else _device(cfg.device)
    run = Path(cfg.out)

    # everything is checked before the run folder is created or touched: a refusal leaves no trace
    if dist.is_main:
        check_output_dir(run, resume=cfg.resume, kind="run")
        if cfg.resume and (run / "latest.json").is_file():
            _check_resume(run, cfg)
    dataset = open_training_data(cfg.data, cfg.window, cfg.stride, verify=dist.is_main)
    sensors = dict(dataset.sensor_config)
    model_cfg = build_model_config(cfg, sensors)
    start_step = 0
    ckpt = resume_checkpoint(run, MODEL_FILES, warn=dist.is_main) if cfg.resume and run.is_dir() else None

    torch.manual_seed(cfg.seed + dist.rank)
    try:
        model = WorldModel(model_cfg).to(device)
    except RuntimeError as e:  # sizes that pass the config's checks but not torch's
        raise WmgenError(f"the model cannot be built with overrides {cfg.model_overrides}: {e}") from None
    if ckpt is None:  # e.g. stylegan's data_prior: start from the data's mean frame; no-op otherwise
        init_decoder_from_dataset(model.decoder, dataset)
    if dist.is_main:
        run.mkdir(parents=True, exist_ok=True)
        write_json_atomic(run / "train_config.json", cfg.to_dict())
    dist.barrier()
    decay, no_decay = [], []
    for n, p in model.named_parameters():
        if p.requires_grad:
            (no_decay if p.ndim < 2 or "norm" in n or "token" in n or "query" in n else decay).append(p)
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.lr, betas=(0.9, 0.99),
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, one_cycle(cfg.steps, cfg.pct_start))
    if ckpt is not None:
        from safetensors.torch import load_file

        model.load_state_dict(load_file(str(ckpt / "model.safetensors"), device=str(device)))
        state = load_training_state(ckpt, optimizer, scheduler)
        start_step = int(state["step"])
    # bc never runs the prior, and coarse decoder heads beyond loss_scales get no gradient
    train_model = dist.wrap(model, find_unused=True)

    sampler = StepSampler(len(dataset), cfg.batch_size, cfg.steps, start_step, cfg.seed, dist.rank, dist.world_size)
    loader = torch.utils.data.DataLoader(
        dataset, batch_sampler=sampler, num_workers=cfg.loader_workers,
        persistent_workers=cfg.loader_workers > 0,
    )
    metrics_path = run / "metrics.jsonl"
    if dist.is_main and metrics_path.exists():
        # drop lines logged after the checkpoint we resume from: they will be logged again
        kept = [ln for ln in metrics_path.read_text().splitlines() if ln and json.loads(ln)["step"] <= start_step]
        atomic_write_text(metrics_path, "".join(ln + "\n" for ln in kept))  # a kill keeps the old lines
    prov = provenance(cfg.data)

    bar = None
    if cfg.progress and dist.is_main:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=start_step, desc=f"train {cfg.mode}", unit="step", dynamic_ncols=True)
    generator = torch.Generator(device=device)
    use_amp = cfg.amp and device.type == "cuda"
    recon_log = None
    if cfg.rerun and dist.is_main:
        from wmgen.training.visualize import ReconstructionLogger

        recon_log = ReconstructionLogger(cfg.rerun)
    model.train()
    step = start_step
    terms_f: dict[str, float] = {}
    t0 = time.perf_counter()
    last_ckpt = ckpt
    for batch in loader:
        batch = _to(batch, device)
        # the sampling noise of step k depends only on (seed, k, rank): resume is exact
        generator.manual_seed(int(np.random.default_rng([cfg.seed, step, dist.rank]).integers(2**62)))
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_amp):
            total, terms = train_model(batch, generator=generator)
        values = {k: float(v.detach()) for k, v in terms.items()}
        values["total"] = float(total.detach())
        bad = [k for k, v in values.items() if not math.isfinite(v)]
        if bad:
            raise TrainingError(
                f"non-finite loss at step {step + 1}: {', '.join(f'{k} = {values[k]}' for k in bad)}; "
                f"stopped without saving; the last good checkpoint is {last_ckpt or 'none (no checkpoint yet)'}"
            )
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip))
        optimizer.step()
        scheduler.step()
        step += 1
        terms_f = values
        if dist.is_main:
            if step % cfg.log_every == 0 or step == cfg.steps:
                rec = {"step": step, "lr": scheduler.get_last_lr()[0], "grad_norm": grad_norm,
                       "elapsed_s": time.perf_counter() - t0, **values}
                with open(metrics_path, "a") as f:
                    f.write(json.dumps(rec) + "\n")
            if bar is not None:
                bar.update(1)
                bar.set_postfix({k: f"{v:.3g}" for k, v in values.items() if k in ("total", "rgb", "bev", "action", "kl_raw")})
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                last_ckpt = save_checkpoint(
                    run, model, optimizer, scheduler, step, {"seed": cfg.seed}, prov, keep=cfg.keep_checkpoints,
                    sensors=sensors,
                )
                if recon_log is not None:
                    recon_log.log(model, batch, step)
        dist.barrier_if_needed(step, cfg.checkpoint_every, cfg.steps)
    if bar is not None:
        bar.close()
    if recon_log is not None:
        recon_log.close()
    wall = time.perf_counter() - t0
    dist.shutdown()
    done = step - start_step
    summary = {
        "run": str(run), "steps": step, "steps_this_call": done, "wall_s": wall,
        "world_size": dist.world_size,
        "episodes_per_s": done * cfg.batch_size * dist.world_size / wall if wall > 0 else 0.0,
        "final": terms_f, "checkpoint": str(last_ckpt) if last_ckpt else None,
    }
    if dist.is_main:
        write_json_atomic(run / "train_summary.json", summary)
    return summary
