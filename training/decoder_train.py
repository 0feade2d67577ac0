"""``wmgen train-decoder``: train a post-hoc decoder on the latent sequences of a FROZEN
world model, and load such a decoder back only against the model it was trained on.

Each step draws ``batch_size`` windows of ``window`` frames (default 12) of the dataset,
runs the frozen model's posterior means over them —
``model.observe(model.encode(batch), batch["applied_action"], sample=False).latents``, z (B, T, L) —
and takes one AdamW step on ``decoder.loss(z, rgb, bev)``. An exponential moving average
(EMA) of the trainable weights is kept; it is what each checkpoint's decoder files hold.

A fresh decoder is built from the registry with what its own pre-training step hands it
(``Decoder.pretraining``: the diffusion decoder's ``--vae``, its config and weights).

A checkpoint ``RUN/step_XXXXXX/`` (layout in ``wmgen.training.skeleton``) is a decoder
folder as ``Decoder.save_pretrained`` writes it (``wmgen.decoders.pretrained``: config.json
with the world-model checkpoint it was trained on — path, sha256 of model.safetensors,
latent_dim —, model.safetensors with the EMA weights, the diffusion decoder's VAE inside under
``vae.``, provenance.json). The raw (non-EMA) weights sit in training_state.safetensors under
``train.`` for resume. Runs of the earlier layout (decoder.json + decoder.safetensors +
world_model.json) resume too.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from wmgen.decoders.pretrained import (  # noqa: F401  (re-exported: the names callers had here)
    DecoderMismatchError,
    check_decoder_for_model,
    read_decoder_folder,
    resolve_decoder_folder,
    save_pretrained_decoder,
)
from wmgen.training.skeleton import (
    Checkpoint,
    Step,
    TrainingRun,
    TrainingStep,
    one_cycle,
    step_seed,
)

from wmgen.model.pretrained import world_model_fingerprint


@dataclass
class TrainDecoderConfig:
    checkpoint: str  # world-model run or step folder (frozen)
    data: str
    out: str
    decoder: str = "diffusion"
    vae: str | None = None  # diffusers AutoencoderKL folder (diffusion only), e.g. a train-vae run
    steps: int = 3000
    batch_size: int = 8  # windows per step
    lr: float = 5e-4
    window: int = 12
    stride: int = 2
    ema_decay: float = 0.999
    seed: int = 0
    checkpoint_every: int = 250
    log_every: int = 10
    keep_checkpoints: int = 2
    decoder_config: dict = field(default_factory=dict)  # overrides of the decoder's config fields
    resume: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every", "log_every", "window", "stride"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"train-decoder: --{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"train-decoder: --ema-decay must be in [0, 1), got {self.ema_decay}")
        if not 0 < self.lr < float("inf"):
            raise ValueError(f"train-decoder: --lr must be a finite number > 0, got {self.lr}")
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"train-decoder: --seed must be in [0, 2**32), got {self.seed}")


def load_trained_decoder(folder: str | os.PathLike, checkpoint: str | os.PathLike | None = None):
    """The decoder (eval mode) of a train-decoder run or step folder; with ``checkpoint``,
    first verified to have been trained on that world model (``Decoder.from_pretrained``)."""
    from wmgen.decoders.base import Decoder

    return Decoder.from_pretrained(folder, world_model=checkpoint)


def _spec(model):
    return model.decoder_spec()


def _build(cfg: TrainDecoderConfig, model):
    """A fresh decoder for the model, with what its own pre-training step hands it (the
    diffusion decoder: the --vae's config and weights); an option it has no step for is refused."""
    from wmgen.decoders.registry import build_decoder, prepare_pretraining

    parts = prepare_pretraining(cfg.decoder, {"vae": cfg.vae})
    overrides = {**cfg.decoder_config, **parts.overrides}
    try:
        decoder = build_decoder(cfg.decoder, _spec(model), overrides)
    except (TypeError, ZeroDivisionError) as e:  # a --set value of the wrong type reached the decoder's config
        raise ValueError(f"--decoder {cfg.decoder} with --set {cfg.decoder_config}: {e}") from None
    parts.load_into(decoder)
    return decoder


class DecoderStep(TrainingStep):
    """train-decoder's step: the decoder's loss on the frozen model's posterior means of a batch
    of windows, then an EMA update of the trainable weights; checkpoints hold the EMA weights
    as the decoder folder, the raw ones under ``train.`` in the training state."""

    def __init__(self, cfg: TrainDecoderConfig, model, fingerprint: dict, dataset, resume_from: Path | None) -> None:
        from safetensors.torch import load_file
        from wmgen.decoders.base import accepts, init_decoder_from_dataset
        from wmgen.training.checkpoint import provenance

        decoder = _build(cfg, model).train()
        if resume_from is None:
            init_decoder_from_dataset(decoder, dataset)  # e.g. stylegan's data_prior; no-op otherwise
        params = dict(decoder.named_parameters())
        self.names = [n for n, p in params.items() if p.requires_grad and not n.startswith("vae.")]
        self.params = [params[n] for n in self.names]
        self.optimizer = torch.optim.AdamW(self.params, lr=cfg.lr, weight_decay=0.0)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, one_cycle(cfg.steps, 0.05))
        if resume_from is not None:
            decoder.load_state_dict(load_file(str(read_decoder_folder(resume_from).weights)))  # EMA values ...
        self.ema = {n: p.detach().clone() for n, p in zip(self.names, self.params)}
        if resume_from is not None:
            raw = load_file(str(resume_from / "training_state.safetensors"))
            with torch.no_grad():  # ... then the raw weights training continues from
                for n, p in zip(self.names, self.params):
                    p.copy_(raw[f"train.{n}"])
        self.decoder, self.model, self.dataset, self.fingerprint = decoder, model, dataset, fingerprint
        self.seed, self.ema_decay, self.provenance = cfg.seed, cfg.ema_decay, provenance(cfg.data)
        self.takes_generator = accepts(decoder.loss, "generator")
        self.takes_reference = accepts(decoder.loss, "reference")

    def loss(self, step: Step):
        batch = step.batch
        with torch.no_grad():
            z = self.model.observe(self.model.encode(batch), batch["applied_action"], sample=False).latents  # (B, T, L)
        kw = {"generator": step.generator} if self.takes_generator else {}
        if self.takes_reference:  # one random frame of each window's drive (its appearance, not its layout)
            kw["reference"] = self.dataset.reference_frames(step.indices, seed=step_seed(self.seed, step.index, salt=1))
        return self.decoder.loss(z, batch["rgb"], batch["bev"], **kw)

    def after_update(self, step: Step) -> None:
        # EMA with the usual warm-up, so early checkpoints are not dominated by the init
        decay = min(self.ema_decay, (1 + step.done) / (10 + step.done))
        with torch.no_grad():
            for n, p in zip(self.names, self.params):
                self.ema[n].lerp_(p.detach(), 1.0 - decay)

    def checkpoint(self, step: Step) -> Checkpoint:
        return Checkpoint(
            lambda folder: save_pretrained_decoder(
                self.decoder, folder, world_model=self.fingerprint, provenance_info=self.provenance, weights=self.ema
            ),
            tensors={f"train.{n}": p.detach().clone() for n, p in zip(self.names, self.params)},
        )


def train_decoder(cfg: TrainDecoderConfig) -> dict:
    """Train (or resume) a post-hoc decoder run; returns a summary."""
    from wmgen.training.checkpoint import load_model

    from wmgen.data.dataset import EpisodeWindowDataset

    # checked before the model or the data are read; no required files: the decoder's own are
    # checked when read (either layout; checksums.json covers them)
    run = TrainingRun(cfg, desc=f"train-decoder {cfg.decoder}")
    model, meta = load_model(cfg.checkpoint)
    model.requires_grad_(False)
    fingerprint = world_model_fingerprint(cfg.checkpoint)
    dataset = EpisodeWindowDataset(cfg.data, window=cfg.window, stride=cfg.stride, verify=True)
    if meta.get("sensors") is not None and dict(dataset.sensor_config) != meta["sensors"]:
        raise ValueError(
            f"{cfg.data}: its sensor config differs from the one world model {meta['path']} was trained on; "
            "train the decoder on data collected with the model's sensors"
        )
    if len(dataset) == 0:
        longest = max((int(d["frames"]) for d in dataset.drives), default=0)
        raise ValueError(
            f"{cfg.data}: no windows of {cfg.window} frames (drives too short or all crashed; the longest "
            f"usable drive has {longest} frames)"
        )
    return run.train(dataset, lambda resume_from: DecoderStep(cfg, model, fingerprint, dataset, resume_from))
