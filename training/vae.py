"""``wmgen train-vae``: train the diffusion decoder's ``diffusers.AutoencoderKL`` on the
camera frames of a wmgen dataset.

Every camera frame of every (non-crashed) drive is a sample: rgb (3, H, W) in [0, 1],
mapped to [-1, 1]. Loss = L1(reconstruction) + kl_weight * KL(q(latent|x) || N(0, I)),
both per-element means; the KL is small (as in Stable Diffusion's VAE): it only keeps the
latent scale bounded, the diffusion model sees the posterior means.

Each checkpoint (``RUN/step_XXXXXX/``, layout in ``wmgen.training.skeleton``) is also a
plain diffusers folder (config.json + diffusion_pytorch_model.safetensors), whose
``scaling_factor`` is set to 1 / std of the latents of a fixed set of dataset frames, so the
diffusion model's latents have std ~ 1. ``--vae RUN`` (or any step folder) loads it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
from wmgen.training.skeleton import Checkpoint, Step, TrainingRun, TrainingStep, one_cycle

from wmgen.fileio import atomic_write_json


@dataclass
class TrainVAEConfig:
    data: str
    out: str
    steps: int = 3000
    batch_size: int = 16  # frames per step (all cameras of a frame count separately)
    lr: float = 1e-3
    kl_weight: float = 1e-4
    seed: int = 0
    checkpoint_every: int = 250
    log_every: int = 10
    keep_checkpoints: int = 2
    vae: dict | None = None  # AutoencoderKL arguments; None = the diffusion decoder's default
    resume: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"train-vae: --{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if not 0 < self.lr < float("inf"):
            raise ValueError(f"train-vae: --lr must be a finite number > 0, got {self.lr}")
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"train-vae: --seed must be in [0, 2**32), got {self.seed}")


def _frames(dataset, indices: list[int]) -> torch.Tensor:
    """(N·NCAM, 3, H, W) in [0, 1] from window-1 dataset items."""
    return torch.cat([dataset[i]["rgb"][0] for i in indices], 0)


@torch.no_grad()
def calibrate(vae, frames: torch.Tensor) -> dict:
    """Set scaling_factor = 1 / std of the latent means of ``frames``; returns {scale, psnr}."""
    was_training = vae.training
    vae.eval()
    x = frames * 2 - 1
    mean = vae.encode(x).latent_dist.mean
    scale = 1.0 / max(float(mean.std()), 1e-6)
    vae.register_to_config(scaling_factor=scale)
    rec = vae.decode(mean).sample.clamp(-1, 1)
    mse = float(((rec - x) / 2).pow(2).mean())
    vae.train(was_training)
    return {"scaling_factor": scale, "psnr": 10 * math.log10(1.0 / max(mse, 1e-12))}


class VAEStep(TrainingStep):
    """train-vae's step: L1 reconstruction + kl_weight * KL on the camera frames of a batch;
    each checkpoint first calibrates the latent scale on a fixed set of frames (``calibrate``)."""

    def __init__(self, cfg: TrainVAEConfig, dataset, resume_from: Path | None) -> None:
        import numpy as np
        from wmgen.decoders.diffusion.config import default_vae_config
        from wmgen.decoders.diffusion.vae import build_vae
        from wmgen.training.checkpoint import provenance

        self.vae = build_vae(cfg.vae or default_vae_config()).train()
        self.params = list(self.vae.parameters())
        self.optimizer = torch.optim.AdamW(self.params, lr=cfg.lr, weight_decay=0.0)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, one_cycle(cfg.steps, 0.05))
        if resume_from is not None:
            from safetensors.torch import load_file
            from wmgen.decoders.diffusion.vae import VAE_WEIGHTS

            self.vae.load_state_dict(load_file(str(resume_from / VAE_WEIGHTS)))
        # a fixed, evenly spread set of frames calibrates the latent scale and measures PSNR
        probe_idx = np.linspace(0, len(dataset) - 1, num=min(64, len(dataset))).astype(int).tolist()
        self.probe = _frames(dataset, probe_idx)
        self.kl_weight, self.provenance = cfg.kl_weight, provenance(cfg.data)

    def loss(self, step: Step):
        x = step.batch["rgb"][:, 0].flatten(0, 1) * 2 - 1  # (B, 1, NCAM, 3, H, W) -> (B·NCAM, 3, H, W) in [-1, 1]
        post = self.vae.encode(x).latent_dist
        rec = self.vae.decode(post.sample(generator=step.generator)).sample
        l1 = (rec - x).abs().mean()
        kl = post.kl().mean() / post.mean[0].numel()  # per latent element
        return l1 + self.kl_weight * kl, {"l1": l1, "kl": kl}

    def checkpoint(self, step: Step) -> Checkpoint:
        cal = calibrate(self.vae, self.probe)

        def write(folder: Path) -> None:
            self.vae.save_pretrained(str(folder), safe_serialization=True)
            atomic_write_json(folder / "provenance.json", self.provenance)

        return Checkpoint(write, state=cal, metrics=cal)


def train_vae(cfg: TrainVAEConfig) -> dict:
    """Train (or resume) a VAE run; returns a summary."""
    from wmgen.decoders.diffusion.vae import VAE_WEIGHTS

    from wmgen.data.dataset import EpisodeWindowDataset

    run = TrainingRun(cfg, desc="train-vae", required=(VAE_WEIGHTS,))  # before the data are read
    dataset = EpisodeWindowDataset(cfg.data, window=1, stride=1, verify=True)  # one item = one frame
    if len(dataset) == 0:
        raise ValueError(
            f"{cfg.data}: no frames to train on (every drive crashed or the dataset is empty)"
        )
    return run.train(dataset, lambda resume_from: VAEStep(cfg, dataset, resume_from))
