"""``wmgen train-vae``: train the diffusion decoder's ``diffusers.AutoencoderKL`` on the
camera frames of a wmgen dataset.

Every camera frame of every (non-crashed) drive is a sample: rgb (3, H, W) in [0, 1],
mapped to [-1, 1]. Loss = L1(reconstruction) + kl_weight * KL(q(latent|x) || N(0, I)),
both per-element means; the KL is small (as in Stable Diffusion's VAE): it only keeps the
latent scale bounded, the diffusion model sees the posterior means.

Each checkpoint (``RUN/step_XXXXXX/``, layout in ``wmgen.training.posthoc_run``) is also a
plain diffusers folder (config.json + diffusion_pytorch_model.safetensors), whose
``scaling_factor`` is set to 1 / std of the latents of a fixed set of dataset frames, so the
diffusion model's latents have std ~ 1. ``--vae RUN`` (or any step folder) loads it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch
from wmgen.training import posthoc_run as pr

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


def train_vae(cfg: TrainVAEConfig) -> dict:
    """Train (or resume) a VAE run; returns a summary."""
    import numpy as np
    from safetensors.torch import load_file
    from wmgen.decoders.diffusion.config import default_vae_config
    from wmgen.decoders.diffusion.vae import VAE_WEIGHTS, build_vae
    from wmgen.training.checkpoint import load_training_state, provenance
    from wmgen.training.loop import one_cycle

    from wmgen.data.dataset import EpisodeWindowDataset

    run = pr.check_run(cfg.out, cfg.resume)
    dataset = EpisodeWindowDataset(cfg.data, window=1, stride=1, verify=True)  # one item = one frame
    if len(dataset) == 0:
        raise ValueError(
            f"{cfg.data}: no frames to train on (every drive crashed or the dataset is empty)"
        )
    ckpt = pr.prepare_run(run, cfg, cfg.resume,
                          required=(VAE_WEIGHTS, "training_state.safetensors", "training_state.json"))
    torch.manual_seed(cfg.seed)
    vae = build_vae(cfg.vae or default_vae_config()).train()
    optimizer = torch.optim.AdamW(vae.parameters(), lr=cfg.lr, weight_decay=0.0)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, one_cycle(cfg.steps, 0.05))
    start = 0
    if ckpt is not None:
        vae.load_state_dict(load_file(str(ckpt / VAE_WEIGHTS)))
        start = int(load_training_state(ckpt, optimizer, scheduler)["step"])
    pr.truncate_metrics(run, start)
    # a fixed, evenly spread set of frames calibrates the latent scale and measures PSNR
    probe_idx = np.linspace(0, len(dataset) - 1, num=min(64, len(dataset))).astype(int).tolist()
    probe = _frames(dataset, probe_idx)
    prov = provenance(cfg.data)
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=cfg.steps, initial=start, desc="train-vae", unit="step", dynamic_ncols=True
        )
    gen = torch.Generator()
    t0, cpu0 = time.perf_counter(), time.process_time()
    values: dict[str, float] = {}
    last = ckpt
    for step in range(start, cfg.steps):
        x = _frames(dataset, pr.step_indices(cfg.seed, step, len(dataset), cfg.batch_size)) * 2 - 1
        gen.manual_seed(pr.step_seed(cfg.seed, step))
        post = vae.encode(x).latent_dist
        rec = vae.decode(post.sample(generator=gen)).sample
        l1 = (rec - x).abs().mean()
        kl = post.kl().mean() / post.mean[0].numel()  # per latent element
        total = l1 + cfg.kl_weight * kl
        values = {
            "total": float(total.detach()),
            "l1": float(l1.detach()),
            "kl": float(kl.detach()),
        }
        if not all(math.isfinite(v) for v in values.values()):
            raise pr.RunError(
                f"train-vae: non-finite loss at step {step + 1} ({values}); last checkpoint: {last}"
            )
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_(vae.parameters(), 1.0))
        optimizer.step()
        scheduler.step()
        done = step + 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix({k: f"{v:.3g}" for k, v in values.items()})
        record = None
        if done % cfg.log_every == 0 or done == cfg.steps:
            record = {
                "step": done,
                "lr": scheduler.get_last_lr()[0],
                "grad_norm": grad_norm,
                "elapsed_s": time.perf_counter() - t0,
                **values,
            }
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            cal = calibrate(vae, probe)
            record = {**(record or {"step": done, **values}), **cal}
            last = pr.save_step(
                run,
                done,
                optimizer,
                scheduler,
                {"seed": cfg.seed, **cal},
                lambda tmp: (
                    vae.save_pretrained(str(tmp), safe_serialization=True),
                    atomic_write_json(tmp / "provenance.json", prov),
                ),
                keep=cfg.keep_checkpoints,
            )
        if record is not None:
            pr.append_metrics(run, record)
    if bar is not None:
        bar.close()
    return pr.write_summary(run, cfg.steps, start, t0, cpu0, values, last)
