"""Configuration of the latent video-diffusion decoder (cheap to import: no torch, no diffusers).

The defaults are the ``small`` decoder: sized so that decoding runs at >= 4 frames/s with
<= 4 sampling steps on 2 CPU cores for 64x64 cameras (see docs/diffusion.md), and small
enough that the tests build it in well under a second for 32x32 cameras.
"""

from __future__ import annotations

from dataclasses import dataclass, field


def default_vae_config() -> dict:
    """Constructor arguments of the default ``diffusers.AutoencoderKL``: 3 levels (spatial
    factor 4: 64x64 RGB -> 4x16x16 latents), narrow at full resolution because that layer
    dominates the cost on CPU, and the scenes are flat-shaded boxes that need little width."""
    return {
        "in_channels": 3,
        "out_channels": 3,
        "down_block_types": ["DownEncoderBlock2D"] * 3,
        "up_block_types": ["UpDecoderBlock2D"] * 3,
        "block_out_channels": [16, 32, 64],
        "layers_per_block": 1,
        "latent_channels": 4,
        "norm_num_groups": 8,
        "scaling_factor": 1.0,  # set by `wmgen train-vae` to 1 / std of the dataset's latents
    }


@dataclass(frozen=True)
class DiffusionConfig:
    # -- the frozen RGB autoencoder (its weights travel in decoder.safetensors under "vae.")
    vae: dict = field(default_factory=default_vae_config)  # AutoencoderKL constructor arguments
    # -- the spatio-temporal denoising UNet (diffusers UNetSpatioTemporalConditionModel)
    # per level, multiples of 32 (the video UNet's GroupNorm has 32 groups); the grid halves per level
    unet_channels: tuple[int, ...] = (32, 64)
    unet_heads: tuple[int, ...] = (2, 4)  # attention heads per level (head width 16)
    layers_per_block: int = 1
    cond_dim: int = 64  # width of the z_t tokens the UNet cross-attends to
    cond_channels: int = 4  # channels of the z_t feature map concatenated to the UNet input
    cond_grid: int = 8  # vector layout: that map is predicted on a cond_grid^2 grid, then resized
    # -- scene-grid latents (spec.layout "bev"): width of the convolutional trunk over the grid;
    # its features at each camera pixel's ground point, pooled to the latents, give the z_t map,
    # its pooled summary the tokens, its features at each BEV pixel the BEV head's input
    grid_channels: int = 32
    # -- clips and autoregression
    clip_frames: int = 6  # K: frames denoised together (temporal layers see these)
    context_frames: int = 2  # C: previously generated frames given clean to the next clip
    context_noise: float = 0.02  # sigma of the noise put on context latents at inference
    # -- EDM (Karras et al. 2022); sigmas are in units of the scaled VAE latents (std ~ 1)
    sigma_data: float = 1.0  # std of the latents after the VAE's scaling_factor
    p_mean: float = -0.4  # log-normal training sigmas: ln sigma ~ N(p_mean, p_std^2) ...
    p_std: float = (
        1.2  # ... shifted up from EDM's -1.2 because few-step sampling lives at high sigma
    )
    sigma_min: float = 0.002
    sigma_max: float = 80.0
    rho: float = 7.0  # Karras sampling schedule exponent
    sampler: str = (
        "euler"  # "euler" (EDMEulerScheduler) or "dpmsolver" (EDMDPMSolverMultistepScheduler)
    )
    default_steps: int = 4
    # -- BEV head (deterministic, on the conditioning; see model.py for why); vector layout only,
    # the grid's head is sized by grid_channels
    bev_style_dim: int = 64
    bev_channels: int = 32
    # -- loss
    rgb_weight: float = 1.0  # the EDM denoising loss on the camera latents
    bev_weight: float = 1.0
    # off-road, road, lane marking, vehicle, ego: thin and small classes count more
    bev_class_weights: tuple[float, ...] | None = (1.0, 1.0, 2.0, 3.0, 1.0)

    def __post_init__(self) -> None:
        for name in ("unet_channels", "unet_heads"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        if self.bev_class_weights is not None:
            object.__setattr__(
                self, "bev_class_weights", tuple(float(w) for w in self.bev_class_weights)
            )
        if not isinstance(self.vae, dict) or "block_out_channels" not in self.vae:
            raise ValueError(
                f"diffusion.vae must be a dict of AutoencoderKL arguments with block_out_channels, got {self.vae!r}"
            )
        if len(self.unet_channels) != len(self.unet_heads) or len(self.unet_channels) < 2:
            raise ValueError(
                f"diffusion.unet_channels {self.unet_channels} and unet_heads {self.unet_heads} need the "
                "same length, at least 2"
            )
        if any(c % 32 for c in self.unet_channels):
            raise ValueError(
                f"diffusion.unet_channels must be multiples of 32, got {self.unet_channels}"
            )
        for name in ("cond_dim", "cond_channels", "cond_grid", "grid_channels"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"diffusion.{name} must be >= 1, got {getattr(self, name)}")
        if self.clip_frames < 2:
            raise ValueError(f"diffusion.clip_frames must be >= 2, got {self.clip_frames}")
        if not 1 <= self.context_frames < self.clip_frames:
            raise ValueError(
                f"diffusion.context_frames must be in [1, clip_frames - 1 = {self.clip_frames - 1}], "
                f"got {self.context_frames}"
            )
        if self.sampler not in ("euler", "dpmsolver"):
            raise ValueError(
                f"diffusion.sampler must be 'euler' or 'dpmsolver', got {self.sampler!r}"
            )
        if not 0 < self.sigma_min < self.sigma_max:
            raise ValueError(
                f"diffusion: need 0 < sigma_min < sigma_max, got {self.sigma_min}, {self.sigma_max}"
            )
        if self.sigma_data <= 0 or self.p_std <= 0 or self.context_noise < 0:
            raise ValueError("diffusion: sigma_data and p_std must be > 0 and context_noise >= 0")
        if self.default_steps < 1:
            raise ValueError(f"diffusion.default_steps must be >= 1, got {self.default_steps}")
