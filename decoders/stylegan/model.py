"""StyleGAN-like decoder (after StyleGAN2, Karras et al. 2020, as MILE uses it): a learned
constant grows into an image through style-modulated convolutions, with an output
head at every scale so the ELBO supervises coarse and fine detail alike.

z (B, T, L) → mapping MLP → style w → two synthesis branches (camera RGB, BEV
logits), each: learned constant (C, h0, w0) → [×2 upsample, 2 modulated 3×3 convs]×k
→ 1×1 heads at every scale. Frames decode independently; the history inside z
carries the time context. Three options for short trainings (config): ``spatial_input``
adds a linear map of w to the constant, ``skip`` makes each scale's head a residual
over the upsampled coarser output (StyleGAN2's skip generator), and ``equalized_lr=False``
stores the convolutions' weights at their scale instead of StyleGAN's run-time scaling.
With ``appearance_dim`` > 0 the mapping network also reads an appearance code pooled from
one real reference frame of the drive (``reference``, (B, NCAM, 3, H, W) in [0, 1]): the
weather and light that the world model's latent need not carry.

Scene-grid latents (``spec.layout == "bev"``): a convolutional trunk turns the grid into
features; the BEV head samples them at each BEV pixel's ground point (spatially aligned) and
refines them with convolutions at the BEV's resolution; the camera branch gets them sampled at
each pixel's ground point (the lift in reverse: the pixel's ray meets the ground) as a
conditioning map added at every scale, while its style — the sky, the far field, the light —
comes from the pooled trunk and the appearance code.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from wmgen.decoders.base import DecodedFrames, Decoder, DecoderSpec
from wmgen.decoders.stylegan.config import StyleGANConfig


def upsample_plan(height: int, width: int, min_base: int = 4) -> tuple[int, int, int]:
    """(k, h0, w0): the most ×2 upsamplings k with an integer base grid no smaller than min_base."""
    k = 0
    while height % 2 ** (k + 1) == 0 and width % 2 ** (k + 1) == 0 and min(height, width) // 2 ** (k + 1) >= min_base:
        k += 1
    return k, height // 2**k, width // 2**k


class ModulatedConv2d(nn.Module):
    """Convolution whose input channels are scaled per sample by the style (with demodulation)."""

    def __init__(
        self, cin: int, cout: int, kernel: int, style_dim: int, demodulate: bool = True, equalized_lr: bool = True
    ) -> None:
        super().__init__()
        he = 1.0 / math.sqrt(cin * kernel * kernel)
        # equalized: store N(0, 1) and scale at run time; plain: store the scaled weights
        self.weight = nn.Parameter(torch.randn(cout, cin, kernel, kernel) * (1.0 if equalized_lr else he))
        self.bias = nn.Parameter(torch.zeros(cout))
        self.affine = nn.Linear(style_dim, cin)
        nn.init.ones_(self.affine.bias)  # start as an unmodulated convolution
        self.scale = he if equalized_lr else 1.0
        self.demodulate = demodulate
        self.padding = kernel // 2

    def forward(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        # Modulating the activations and demodulating the output equals StyleGAN2's per-sample
        # weights exactly, with one ordinary convolution instead of a grouped one (~10x faster on CPU).
        style = self.affine(w)  # (N, Cin)
        weight = self.scale * self.weight  # (Cout, Cin, k, k)
        y = F.conv2d(x * style[:, :, None, None], weight, padding=self.padding)  # (N, Cout, H, W)
        if self.demodulate:
            demod = torch.rsqrt(style.pow(2) @ weight.pow(2).sum(dim=(2, 3)).t() + 1e-8)  # (N, Cout)
            y = y * demod[:, :, None, None]
        return y + self.bias[None, :, None, None]


class StyleBlock(nn.Module):
    def __init__(self, cin: int, cout: int, style_dim: int, upsample: bool, equalized_lr: bool = True) -> None:
        super().__init__()
        self.upsample = upsample
        self.conv1 = ModulatedConv2d(cin, cout, 3, style_dim, equalized_lr=equalized_lr)
        self.conv2 = ModulatedConv2d(cout, cout, 3, style_dim, equalized_lr=equalized_lr)

    def forward(self, x: torch.Tensor, w: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        """``extra``: a map added to the (upsampled) input, the spatial conditioning."""
        if self.upsample:
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        if extra is not None:
            x = x + extra
        x = F.leaky_relu(self.conv1(x, w), 0.2)
        return F.leaky_relu(self.conv2(x, w), 0.2)


class SynthesisBranch(nn.Module):
    """Learned constant → image of (out_channels, height, width), with a head at every scale."""

    def __init__(self, height: int, width: int, out_channels: int, style_dim: int, cfg: StyleGANConfig,
                 cond_channels: int = 0) -> None:
        super().__init__()
        k, h0, w0 = upsample_plan(height, width)
        chans = [max(cfg.min_channels, cfg.base_channels // 2 ** (i // 2)) for i in range(k + 1)]
        # a spatial conditioning map (N, cond_channels, height, width), pooled to each scale and
        # added to its input through a 1×1 convolution
        self.cond = nn.ModuleList(
            nn.Conv2d(cond_channels, chans[max(i - 1, 0)], 1) for i in range(k + 1)
        ) if cond_channels else None
        self.const = nn.Parameter(torch.randn(1, chans[0], h0, w0))
        self.base = nn.Linear(style_dim, chans[0] * h0 * w0) if cfg.spatial_input else None
        self.skip = cfg.skip
        self.blocks = nn.ModuleList(
            StyleBlock(chans[max(i - 1, 0)], chans[i], style_dim, upsample=i > 0, equalized_lr=cfg.equalized_lr)
            for i in range(k + 1)
        )
        self.heads = nn.ModuleList(
            ModulatedConv2d(c, out_channels, 1, style_dim, demodulate=False, equalized_lr=cfg.equalized_lr)
            for c in chans
        )
        # per-pixel output bias at the finest size, pooled for coarser heads (``data_prior``)
        self.prior = nn.Parameter(torch.zeros(1, out_channels, height, width)) if cfg.data_prior else None

    def forward(self, w: torch.Tensor, cond: torch.Tensor | None = None) -> list[torch.Tensor]:
        """w (N, style) [and the conditioning map (N, cond_channels, height, width)] → outputs at
        every scale, coarse to fine: [(N, out, h_i, w_i)]."""
        x = self.const.expand(w.shape[0], -1, -1, -1)
        if self.base is not None:
            x = x + self.base(w).view(-1, *self.const.shape[1:])
        outs: list[torch.Tensor] = []
        for i, (block, head) in enumerate(zip(self.blocks, self.heads)):
            extra = None
            if self.cond is not None:
                size = x.shape[-2:] if i == 0 else (2 * x.shape[-2], 2 * x.shape[-1])
                extra = self.cond[i](cond if cond.shape[-2:] == size else F.adaptive_avg_pool2d(cond, size))
            x = block(x, w, extra)
            y = head(x, w)
            if self.skip and outs:
                y = y + F.interpolate(outs[-1], size=y.shape[-2:], mode="bilinear", align_corners=False)
            outs.append(y)
        if self.prior is not None:  # added after the skip sums, so each scale counts it once
            outs = [y + F.adaptive_avg_pool2d(self.prior, y.shape[-2:]) for y in outs]
        return outs


class AppearanceEncoder(nn.Module):
    """A reference camera frame (N, NCAM, 3, H, W) in [0, 1] → appearance code (N, dim): three
    stride-2 convolutions, then the mean over the whole image, so that the code holds the
    frame's colours and light but little of where things are."""

    def __init__(self, num_cameras: int, dim: int, width: int = 32) -> None:
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(3 * num_cameras, width, 3, stride=2, padding=1),
            nn.LeakyReLU(0.2),
            nn.Conv2d(width, 2 * width, 3, stride=2, padding=1),
            nn.LeakyReLU(0.2),
            nn.Conv2d(2 * width, 2 * width, 3, stride=2, padding=1),
            nn.LeakyReLU(0.2),
        )
        self.out = nn.Linear(2 * width, dim)

    def forward(self, reference: torch.Tensor) -> torch.Tensor:
        x = self.convs(reference.flatten(1, 2) * 2.0 - 1.0)
        return self.out(x.mean(dim=(2, 3)))


class StyleGANDecoder(Decoder):
    name = "stylegan"
    joint = True
    layouts = ("vector", "bev")

    def __init__(self, spec: DecoderSpec, config: StyleGANConfig) -> None:
        super().__init__(spec, config)
        layers: list[nn.Module] = []
        a = config.appearance_dim
        self.appearance = AppearanceEncoder(spec.num_cameras, a) if a else None
        # the code used without a reference frame (and for ``appearance_dropout`` of training samples)
        self.unknown_appearance = nn.Parameter(torch.zeros(a)) if a else None
        self.grid = None
        if spec.layout == "bev":
            from wmgen.decoders.grid_input import AlignedBEVHead, GridReader

            self.grid = GridReader(spec, config.grid_channels)
        d = (self.grid.summary_dim if self.grid else spec.latent_dim) + a
        for _ in range(config.mapping_layers):
            layers += [nn.Linear(d, config.style_dim), nn.LeakyReLU(0.2)]
            d = config.style_dim
        self.mapping = nn.Sequential(*layers)
        self.rgb_branch = SynthesisBranch(
            spec.image_height, spec.image_width, 3 * spec.num_cameras, config.style_dim, config,
            cond_channels=self.grid.camera_channels if self.grid else 0,
        )
        if self.grid:
            self.bev_branch = AlignedBEVHead(config.grid_channels, spec.bev_classes, spec.bev_size, config.data_prior)
        else:
            self.bev_branch = SynthesisBranch(spec.bev_size, spec.bev_size, spec.bev_classes, config.style_dim, config)
        weights = config.bev_class_weights or (1.0,) * spec.bev_classes
        if len(weights) != spec.bev_classes:
            raise ValueError(
                f"stylegan.bev_class_weights has {len(weights)} entries for {spec.bev_classes} BEV classes"
            )
        self.register_buffer("bev_weights", torch.tensor(weights, dtype=torch.float32), persistent=False)

    @property
    def uses_reference(self) -> bool:
        return self.appearance is not None

    @property
    def uses_data_statistics(self) -> bool:
        return self.config.data_prior

    @torch.no_grad()
    def init_from_data(self, rgb_mean: torch.Tensor, bev_freq: torch.Tensor) -> bool:
        """``data_prior``: the RGB bias becomes the mean frame and the BEV bias the log class
        frequency per cell, minus the network's mean output at init, so the decoder's average
        output starts at the data's."""
        if not self.config.data_prior:
            return False
        s = self.spec
        rgb_target = rgb_mean.reshape(1, 3 * s.num_cameras, s.image_height, s.image_width)
        if tuple(bev_freq.shape) != (s.bev_classes, s.bev_size, s.bev_size):
            raise ValueError(f"init_from_data: BEV frequencies {tuple(bev_freq.shape)} do not match the decoder's "
                             f"{(s.bev_classes, s.bev_size, s.bev_size)}")
        bev_target = bev_freq.clamp_min(1e-3).log()[None]
        # the heads' output at init is not zero: measure it on random latents
        z = torch.randn(64, 1, s.latent_dim, generator=torch.Generator().manual_seed(0))
        for branch in (self.rgb_branch, self.bev_branch):
            branch.prior.zero_()
        rgb, bev = self.multiscale(z.to(self.rgb_branch.prior.device))
        for branch, target, out in ((self.rgb_branch, rgb_target, rgb[-1]), (self.bev_branch, bev_target, bev[-1])):
            branch.prior.copy_(target.to(branch.prior) - out.mean(0, keepdim=True))
        return True

    def appearance_code(
        self, reference: torch.Tensor | None, batch: int, generator: torch.Generator | None = None,
        dropout: bool = False,
    ) -> torch.Tensor:
        """(B, appearance_dim): the code of each reference frame, or the unknown-appearance code
        without one; with ``dropout`` (the training loss), ``appearance_dropout`` of the samples
        get the unknown code."""
        unknown = self.unknown_appearance.expand(batch, -1)
        if reference is None:
            return unknown
        self.check_reference(reference, batch)
        code = self.appearance(reference.to(unknown))
        p = self.config.appearance_dropout
        if dropout and p > 0:
            drop = torch.rand(batch, generator=generator, device=code.device) < p
            code = torch.where(drop[:, None], unknown, code)
        return code

    def styles(
        self, z: torch.Tensor, reference: torch.Tensor | None = None, generator: torch.Generator | None = None,
        dropout: bool = False,
    ) -> torch.Tensor:
        """z (B, T, L) [and the reference frames (B, NCAM, 3, H, W)] → styles w (B·T, style_dim);
        for grid latents z is the pooled summary of the grid's features (B·T, 2D)."""
        b, t = z.shape[:2]
        x = z.flatten(0, 1) if z.ndim == 3 else z
        if self.appearance is not None:
            code = self.appearance_code(reference, b, generator, dropout)  # (B, A), the same for every frame
            x = torch.cat([x, code[:, None].expand(b, t, -1).flatten(0, 1)], dim=-1)
        return self.mapping(x)

    def multiscale(
        self, z: torch.Tensor, reference: torch.Tensor | None = None, generator: torch.Generator | None = None,
        dropout: bool = False,
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """z (B, T, L) → ([rgb (B·T, NCAM·3, h, w)], [bev logits (B·T, C, h, w)]) coarse to fine
        (grid latents: one BEV scale, the aligned head's)."""
        if self.grid is None:
            w = self.styles(z, reference, generator, dropout)  # (B·T, style)
            return self.rgb_branch(w), self.bev_branch(w)
        f = self.grid.features(z)  # (B·T, D, Gh, Gw)
        b, t = z.shape[:2]
        w = self.styles(self.grid.summary(f).reshape(b, t, -1), reference, generator, dropout)
        return self.rgb_branch(w, self.grid.at_cameras(f)), [self.bev_branch(self.grid.at_bev(f))]

    def forward(self, z: torch.Tensor, reference: torch.Tensor | None = None) -> DecodedFrames:
        b, t = z.shape[:2]
        rgb, bev = self.multiscale(z, reference)
        s = self.spec
        return DecodedFrames(
            rgb=rgb[-1].reshape(b, t, s.num_cameras, 3, s.image_height, s.image_width),
            bev_logits=bev[-1].reshape(b, t, s.bev_classes, s.bev_size, s.bev_size),
        )

    @torch.no_grad()
    def decode(self, z: torch.Tensor, reference: torch.Tensor | None = None, **options) -> DecodedFrames:
        """Frames for z (B, T, L), rgb clamped to [0, 1]; ``reference`` (B, NCAM, 3, H, W): one real
        camera frame per sequence whose appearance to render (``appearance_dim`` > 0; ignored
        otherwise)."""
        out = self.forward(z, reference)
        return DecodedFrames(out.rgb.clamp(0.0, 1.0), out.bev_logits)

    def loss(
        self,
        z: torch.Tensor,
        rgb: torch.Tensor,
        bev: torch.Tensor,
        reference: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """L2 on RGB (Gaussian likelihood) and cross-entropy on BEV (categorical), at the finest
        ``loss_scales`` scales, coarser scales down-weighted by ``scale_decay`` each.
        ``reference``/``generator``: the appearance frames and the appearance dropout's draws."""
        cfg = self.config
        rgb_outs, bev_outs = self.multiscale(z, reference, generator, dropout=True)
        rgb_target = rgb.flatten(0, 1).flatten(1, 2)  # (B·T, NCAM·3, H, W)
        bev_target = bev.flatten(0, 1)  # (B·T, Hb, Wb)
        l_rgb = z.new_zeros(())
        l_bev = z.new_zeros(())
        n = min(cfg.loss_scales, len(rgb_outs), len(bev_outs))
        n_rgb, n_bev = (min(cfg.loss_scales, len(rgb_outs)), min(cfg.loss_scales, len(bev_outs))) if self.grid else (n, n)
        for i in range(1, n_rgb + 1):
            pr = rgb_outs[-i]
            tr = rgb_target if pr.shape[-2:] == rgb_target.shape[-2:] else F.adaptive_avg_pool2d(rgb_target, pr.shape[-2:])
            l_rgb = l_rgb + cfg.scale_decay ** (i - 1) * F.mse_loss(pr, tr)
        for i in range(1, n_bev + 1):
            pb, tb = bev_outs[-i], bev_target
            if pb.shape[-2:] != tb.shape[-2:]:
                tb = F.interpolate(tb[:, None].float(), size=pb.shape[-2:], mode="nearest")[:, 0].long()
            l_bev = l_bev + cfg.scale_decay ** (i - 1) * F.cross_entropy(pb, tb, weight=self.bev_weights)
        terms = {"rgb": cfg.rgb_weight * l_rgb, "bev": cfg.bev_weight * l_bev}
        return terms["rgb"] + terms["bev"], terms
