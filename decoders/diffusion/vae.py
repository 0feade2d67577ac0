"""The RGB autoencoder of the latent diffusion decoder: a ``diffusers.AutoencoderKL``.

It is either trained on wmgen's own camera frames (``wmgen train-vae``, see
``wmgen.training.vae``) or loaded from a local diffusers folder (e.g. the ``vae/`` folder of
a Stable Diffusion checkpoint the user has on disk). Nothing is downloaded: only
``from_pretrained(local_path, local_files_only=True, use_safetensors=True)`` (never pickle).

Pixels enter as RGB in [0, 1] and are mapped to [-1, 1], the range diffusers VAEs use;
latents are ``(mean - shift_factor) * scaling_factor`` (std ~ 1 on the training data).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from wmgen.errors import WmgenError
from wmgen.fileio import latest_step

VAE_WEIGHTS = "diffusion_pytorch_model.safetensors"


class VAEError(WmgenError, ValueError):
    """A --vae folder is missing or is not a diffusers AutoencoderKL."""


def build_vae(config: dict):
    """A fresh AutoencoderKL from constructor arguments (as stored in DiffusionConfig.vae)."""
    from diffusers import AutoencoderKL

    return AutoencoderKL.from_config({k: v for k, v in config.items() if not k.startswith("_")})


def vae_config(vae) -> dict:
    """The JSON-able constructor arguments of an AutoencoderKL (its diffusers config)."""
    return json.loads(
        json.dumps({k: v for k, v in dict(vae.config).items() if not k.startswith("_")})
    )


def resolve_vae_folder(path: str | os.PathLike) -> Path:
    """The diffusers folder (config.json + weights) behind ``path``: a `wmgen train-vae` run
    (via latest.json), one of its step folders, a diffusers AutoencoderKL folder, or a
    pipeline folder holding one in ``vae/``."""
    path = Path(path)
    hint = (
        "give a folder written by `wmgen train-vae`, or a local diffusers AutoencoderKL folder "
        f"(config.json + {VAE_WEIGHTS}), e.g. the vae/ folder of a Stable Diffusion checkpoint"
    )
    if not path.exists():
        raise VAEError(f"--vae {path}: the folder does not exist; {hint}")
    if not path.is_dir():
        raise VAEError(f"--vae {path}: not a folder; {hint}")
    step = latest_step(path, VAEError, "point --vae at a step_* folder")
    if step is not None:
        path = step
    elif not (path / "config.json").is_file() and (path / "vae" / "config.json").is_file():
        path = path / "vae"
    cfg_path = path / "config.json"
    if not cfg_path.is_file():
        raise VAEError(f"--vae {path}: no config.json, so not a diffusers model folder; {hint}")
    try:
        cfg = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as e:
        raise VAEError(f"{cfg_path}: not valid JSON ({e}); {hint}") from e
    if cfg.get("_class_name") != "AutoencoderKL":
        raise VAEError(
            f"{cfg_path}: describes a {cfg.get('_class_name')!r}, not an AutoencoderKL; {hint}"
        )
    if not (path / VAE_WEIGHTS).is_file():
        raise VAEError(
            f"--vae {path}: {VAE_WEIGHTS} is missing (only safetensors weights are read, never "
            f"pickled .bin files); {hint}"
        )
    return path


def load_vae(path: str | os.PathLike):
    """An AutoencoderKL (eval mode, float32, CPU) from a local folder; see ``resolve_vae_folder``."""
    from diffusers import AutoencoderKL

    folder = resolve_vae_folder(path)
    try:
        vae = AutoencoderKL.from_pretrained(
            str(folder), local_files_only=True, use_safetensors=True, low_cpu_mem_usage=False
        )
    except (OSError, ValueError, RuntimeError) as e:
        raise VAEError(
            f"--vae {folder}: diffusers could not load it as an AutoencoderKL ({e})"
        ) from e
    return vae.float().eval()


def vae_scale(vae) -> tuple[float, float]:
    """(scaling_factor, shift_factor) of a VAE's config (shift 0 when it has none)."""
    return float(vae.config.scaling_factor), float(getattr(vae.config, "shift_factor", None) or 0.0)


def encode_frames(vae, rgb: torch.Tensor) -> torch.Tensor:
    """rgb (N, 3, H, W) in [0, 1] -> scaled latents (N, C, H/f, W/f): the posterior mean
    (deterministic targets for the diffusion model)."""
    scale, shift = vae_scale(vae)
    mean = vae.encode(rgb * 2.0 - 1.0).latent_dist.mean
    return (mean - shift) * scale


def decode_latents(vae, latents: torch.Tensor) -> torch.Tensor:
    """Scaled latents (N, C, h, w) -> rgb (N, 3, H, W), nominally [0, 1] (not clamped)."""
    scale, shift = vae_scale(vae)
    return (vae.decode(latents / scale + shift).sample + 1.0) * 0.5
