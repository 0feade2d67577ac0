"""``wmgen train-decoder``: train a post-hoc decoder on the latent sequences of a FROZEN
world model, and load such a decoder back only against the model it was trained on.

Each step draws ``batch_size`` windows of ``window`` frames (default 12) of the dataset,
runs the frozen model's posterior means over them —
``model.observe(model.encode(batch), batch["applied_action"], sample=False).latents``, z (B, T, L) —
and takes one AdamW step on ``decoder.loss(z, rgb, bev)``. An exponential moving average
(EMA) of the trainable weights is kept; it is what each checkpoint's decoder files hold.

A checkpoint ``RUN/step_XXXXXX/`` (layout in ``wmgen.training.posthoc_run``) is a decoder
folder as ``wmgen.decoders.save_decoder`` writes it (decoder.json + decoder.safetensors, EMA
weights, the diffusion decoder's VAE inside under ``vae.``) plus ``world_model.json``: the
world-model checkpoint it was trained on (path, sha256 of model.safetensors, latent_dim).
The raw (non-EMA) weights sit in training_state.safetensors under ``train.`` for resume.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from wmgen.training import posthoc_run as pr

from wmgen.errors import WmgenError
from wmgen.fileio import atomic_write_json, file_sha256, latest_step

WORLD_MODEL_FILE = "world_model.json"


class DecoderMismatchError(WmgenError, ValueError):
    """A decoder folder was trained on another world model than the one given."""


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


def world_model_fingerprint(checkpoint: str | os.PathLike) -> dict:
    """What identifies a world-model checkpoint: path, sha256 of its weights, latent size."""
    from wmgen.training.checkpoint import resolve_checkpoint

    ckpt = resolve_checkpoint(checkpoint)
    from wmgen.model.world_model import WorldModelConfig

    model_cfg = json.loads((ckpt / "config.json").read_text())["model"]
    return {
        "checkpoint": str(ckpt),
        "model_sha256": file_sha256(ckpt / "model.safetensors"),
        "latent_dim": WorldModelConfig.from_dict(model_cfg).latent_dim,
        "mode": model_cfg.get("mode"),
    }


def resolve_decoder_folder(path: str | os.PathLike) -> Path:
    """A decoder folder from a train-decoder run (via latest.json) or the folder itself."""
    path = latest_step(path, ValueError, "point at a step_* folder") or Path(path)
    if not (path / "decoder.json").is_file():
        raise FileNotFoundError(
            f"{path}: not a decoder folder (decoder.json missing); give a run written by "
            "`wmgen train-decoder` or one of its step_* folders"
        )
    return path


def check_decoder_for_model(folder: str | os.PathLike, checkpoint: str | os.PathLike) -> dict:
    """Raise DecoderMismatchError unless decoder ``folder`` was trained on ``checkpoint``;
    returns the recorded fingerprint."""
    folder = resolve_decoder_folder(folder)
    now = world_model_fingerprint(checkpoint)
    spec_dim = json.loads((folder / "decoder.json").read_text())["spec"]["latent_dim"]
    if spec_dim != now["latent_dim"]:
        raise DecoderMismatchError(
            f"decoder {folder} takes latents of size {spec_dim}, the world model {now['checkpoint']} has "
            f"latent_dim {now['latent_dim']}; train a decoder for it with `wmgen train-decoder --checkpoint "
            f"{now['checkpoint']} ...`"
        )
    rec_path = folder / WORLD_MODEL_FILE
    if not rec_path.is_file():
        raise DecoderMismatchError(
            f"{rec_path} is missing, so it is unknown which world model decoder {folder} was trained on; "
            "use a decoder written by `wmgen train-decoder`"
        )
    rec = json.loads(rec_path.read_text())
    if rec.get("model_sha256") != now["model_sha256"]:
        raise DecoderMismatchError(
            f"decoder {folder} was trained on world model {rec.get('checkpoint')} "
            f"(model.safetensors sha256 {str(rec.get('model_sha256'))[:12]}...), not on {now['checkpoint']} "
            f"(sha256 {now['model_sha256'][:12]}...); train a decoder for this model with "
            f"`wmgen train-decoder --checkpoint {now['checkpoint']} ...`"
        )
    return rec


def load_trained_decoder(folder: str | os.PathLike, checkpoint: str | os.PathLike | None = None):
    """The decoder (eval mode) of a train-decoder run or step folder; with ``checkpoint``,
    first verified to have been trained on that world model."""
    from wmgen.decoders.registry import load_decoder

    folder = resolve_decoder_folder(folder)
    if checkpoint is not None:
        check_decoder_for_model(folder, checkpoint)
    return load_decoder(folder).eval()


def _spec(model):
    return model.decoder_spec()


def _build(cfg: TrainDecoderConfig, model):
    """A fresh decoder for the model (diffusion: with the --vae weights inside)."""
    from wmgen.decoders.registry import build_decoder

    overrides = dict(cfg.decoder_config)
    vae = None
    if cfg.decoder == "diffusion":
        from wmgen.decoders.diffusion.vae import load_vae, vae_config

        if cfg.vae is None:
            raise ValueError(
                "train-decoder --decoder diffusion needs --vae VAE: a run of `wmgen train-vae --data DIR "
                "--out VAE` or a local diffusers AutoencoderKL folder"
            )
        vae = load_vae(cfg.vae)
        overrides["vae"] = vae_config(vae)
    elif cfg.vae is not None:
        raise ValueError(f"--vae is only for --decoder diffusion, not {cfg.decoder!r}")
    try:
        decoder = build_decoder(cfg.decoder, _spec(model), overrides)
    except (TypeError, ZeroDivisionError) as e:  # a --set value of the wrong type reached the decoder's config
        raise ValueError(f"--decoder {cfg.decoder} with --set {cfg.decoder_config}: {e}") from None
    if vae is not None:
        decoder.vae.load_state_dict(vae.state_dict())
    return decoder


def _write_decoder(
    folder: Path, decoder, weights: dict[str, torch.Tensor], fingerprint: dict
) -> None:
    """decoder.json + decoder.safetensors (given weights) + world_model.json, as save_decoder does."""
    from safetensors.torch import save_file
    from wmgen.decoders.registry import decoder_state

    meta, tensors = decoder_state(decoder)
    tensors.update({k: v.detach().contiguous() for k, v in weights.items()})
    save_file(tensors, str(folder / "decoder.safetensors"))
    atomic_write_json(folder / "decoder.json", meta)
    atomic_write_json(folder / WORLD_MODEL_FILE, fingerprint)


def train_decoder(cfg: TrainDecoderConfig) -> dict:
    """Train (or resume) a post-hoc decoder run; returns a summary."""
    from safetensors.torch import load_file
    from torch.utils.data import default_collate
    from wmgen.decoders.base import accepts, init_decoder_from_dataset
    from wmgen.training.checkpoint import load_model, load_training_state, provenance
    from wmgen.training.loop import one_cycle

    from wmgen.data.dataset import EpisodeWindowDataset

    run = pr.check_run(cfg.out, cfg.resume)  # before the model or the data are read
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
    torch.manual_seed(cfg.seed)
    decoder = _build(cfg, model).train()
    ckpt = pr.prepare_run(run, cfg, cfg.resume, required=("decoder.safetensors", "decoder.json",
                                                           "training_state.safetensors", "training_state.json"))
    if ckpt is None:
        init_decoder_from_dataset(decoder, dataset)  # e.g. stylegan's data_prior; no-op otherwise
    params = dict(decoder.named_parameters())
    train_names = [n for n, p in params.items() if p.requires_grad and not n.startswith("vae.")]
    optimizer = torch.optim.AdamW([params[n] for n in train_names], lr=cfg.lr, weight_decay=0.0)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, one_cycle(cfg.steps, 0.05))
    start = 0
    if ckpt is not None:
        decoder.load_state_dict(load_file(str(ckpt / "decoder.safetensors")))  # EMA values ...
        ema = {n: params[n].detach().clone() for n in train_names}
        raw = load_file(str(ckpt / "training_state.safetensors"))
        with torch.no_grad():  # ... then the raw weights training continues from
            for n in train_names:
                params[n].copy_(raw[f"train.{n}"])
        start = int(load_training_state(ckpt, optimizer, scheduler)["step"])
    else:
        ema = {n: params[n].detach().clone() for n in train_names}
    pr.truncate_metrics(run, start)
    prov = provenance(cfg.data)
    takes_generator = accepts(decoder.loss, "generator")
    takes_reference = accepts(decoder.loss, "reference")
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=cfg.steps,
            initial=start,
            desc=f"train-decoder {cfg.decoder}",
            unit="step",
            dynamic_ncols=True,
        )
    gen = torch.Generator()
    t0, cpu0 = time.perf_counter(), time.process_time()
    values: dict[str, float] = {}
    last = ckpt
    for step in range(start, cfg.steps):
        batch_indices = pr.step_indices(cfg.seed, step, len(dataset), cfg.batch_size)
        batch = default_collate([dataset[i] for i in batch_indices])
        with torch.no_grad():
            z = model.observe(
                model.encode(batch), batch["applied_action"], sample=False
            ).latents  # (B, T, L)
        gen.manual_seed(pr.step_seed(cfg.seed, step))
        kw = {"generator": gen} if takes_generator else {}
        if takes_reference:  # one random frame of each window's drive (its appearance, not its layout)
            kw["reference"] = dataset.reference_frames(batch_indices, seed=pr.step_seed(cfg.seed, step, salt=1))
        total, terms = decoder.loss(z, batch["rgb"], batch["bev"], **kw)
        values = {
            "total": float(total.detach()),
            **{k: float(v.detach()) for k, v in terms.items()},
        }
        if not all(math.isfinite(v) for v in values.values()):
            raise pr.RunError(
                f"train-decoder: non-finite loss at step {step + 1} ({values}); last checkpoint: {last}"
            )
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_([params[n] for n in train_names], 1.0))
        optimizer.step()
        scheduler.step()
        done = step + 1
        # EMA with the usual warm-up, so early checkpoints are not dominated by the init
        decay = min(cfg.ema_decay, (1 + done) / (10 + done))
        with torch.no_grad():
            for n in train_names:
                ema[n].lerp_(params[n].detach(), 1.0 - decay)
        if bar is not None:
            bar.update(1)
            bar.set_postfix({k: f"{v:.3g}" for k, v in values.items()})
        if done % cfg.log_every == 0 or done == cfg.steps:
            pr.append_metrics(
                run,
                {
                    "step": done,
                    "lr": scheduler.get_last_lr()[0],
                    "grad_norm": grad_norm,
                    "elapsed_s": time.perf_counter() - t0,
                    **values,
                },
            )
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:

            def write(tmp: Path) -> None:
                _write_decoder(tmp, decoder, ema, fingerprint)
                atomic_write_json(tmp / "provenance.json", prov)

            last = pr.save_step(
                run,
                done,
                optimizer,
                scheduler,
                {"seed": cfg.seed},
                write,
                extra_tensors={f"train.{n}": params[n].detach().clone() for n in train_names},
                keep=cfg.keep_checkpoints,
            )
    if bar is not None:
        bar.close()
    return pr.write_summary(run, cfg.steps, start, t0, cpu0, values, last)
