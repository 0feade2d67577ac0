"""Configuration of the StyleGAN-like decoder (cheap to import: no torch)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class StyleGANConfig:
    style_dim: int = 128  # width of the style vector w
    mapping_layers: int = 2  # MLP z → w (StyleGAN uses 8)
    base_channels: int = 128  # channels at the learned constant; halved every 2 upsamplings
    min_channels: int = 32
    loss_scales: int = 3  # finest scales supervised by the ELBO
    scale_decay: float = 0.5  # weight of each coarser scale relative to the next finer one
    rgb_weight: float = 1.0
    bev_weight: float = 1.0
    # off-road, road, lane marking, vehicle, ego: thin and small classes count more
    bev_class_weights: tuple[float, ...] | None = (1.0, 1.0, 2.0, 3.0, 1.0)
    # The style only rescales channels, so with a z-independent constant every spatial layout
    # (where the lane lines and the other cars are) has to be built from channel mixes of fixed
    # feature maps: slow to learn. ``spatial_input`` adds a linear map w → base grid to the constant,
    # so the layout can depend on z from the first layer.
    spatial_input: bool = False
    # StyleGAN2's "skip" generator: each scale's output adds the upsampled output of the scale
    # below, so the finest image is a sum of coarse-to-fine residuals.
    skip: bool = False
    # StyleGAN's equalized learning rate: weights start as N(0, 1) and are scaled by 1/sqrt(fan_in)
    # at run time, so Adam changes every layer by about ``lr`` relative to its scale per step. At
    # the world model's lr (6e-4) and a CPU run's 2000 steps that is slow: the jointly trained
    # decoder ends below a constant mean frame in PSNR. False stores the scaled weights instead
    # (same initial function), so each step changes a convolution's weights sqrt(fan_in) times
    # more relative to their size (4-24x in the small preset; less at the output, after
    # demodulation and with the unscaled affine and bias parameters).
    # True is the default so that checkpoints written before this field load unchanged.
    equalized_lr: bool = True
    # A learned per-pixel output bias, set before the first step to the training data's mean frame
    # (RGB) and log class frequency per cell (BEV), so the decoder starts at the best constant
    # image and learns what varies (the bias-to-the-prior trick of classifier heads, per pixel).
    # False is the default so that checkpoints written before this field load unchanged.
    data_prior: bool = False
    # Appearance from a reference frame. The world model's latent need not carry the weather and
    # light of a drive (the policy does not need them; the shipped latent names the appearance of
    # 44 % of held-out frames), so a decoder of the latent alone paints the wrong sky. With
    # ``appearance_dim`` > 0 a small convolutional encoder reads ONE real camera frame of the same
    # drive (the first frame of a render; in post-hoc training a random frame of the window's drive,
    # so it cannot carry the window's layout; in joint training the window's first frame), pools it over the whole image to ``appearance_dim``
    # numbers and feeds them to the mapping network beside z. Without a reference a learned
    # "unknown appearance" code is used; ``appearance_dropout`` of the training samples get it,
    # so the decoder also renders from the latent alone. 0 (off) is the default so that
    # checkpoints written before this field load unchanged.
    appearance_dim: int = 0
    appearance_dropout: float = 0.1
    # Scene-grid latents (spec.layout "bev"): width of the convolutional trunk over the grid whose
    # features the BEV head samples at each BEV pixel and the camera branch at each pixel's ground point.
    grid_channels: int = 32

    def __post_init__(self) -> None:
        if self.mapping_layers < 1:
            raise ValueError(f"stylegan.mapping_layers must be >= 1, got {self.mapping_layers}")
        if self.loss_scales < 1:
            raise ValueError(f"stylegan.loss_scales must be >= 1, got {self.loss_scales}")
        if self.grid_channels < 1:
            raise ValueError(f"stylegan.grid_channels must be >= 1, got {self.grid_channels}")
        if self.appearance_dim < 0:
            raise ValueError(f"stylegan.appearance_dim must be >= 0 (0 = off), got {self.appearance_dim}")
        if not 0.0 <= self.appearance_dropout < 1.0:
            raise ValueError(f"stylegan.appearance_dropout must be in [0, 1), got {self.appearance_dropout}")
        if self.bev_class_weights is not None:
            object.__setattr__(self, "bev_class_weights", tuple(float(w) for w in self.bev_class_weights))
