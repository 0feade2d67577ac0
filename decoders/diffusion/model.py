"""Latent video-diffusion decoder (VideoLDM-style, Blattmann et al. 2023) with EDM
preconditioning (Karras et al. 2022), built from diffusers parts.

Camera RGB: each frame is encoded by a frozen ``AutoencoderKL`` into scaled latents
(C, h, w) (std ~ 1); a ``UNetSpatioTemporalConditionModel`` (spatial ResNet/attention layers
interleaved with temporal convolutions and temporal attention, as in Stable Video Diffusion)
denoises a clip of K = ``clip_frames`` latents jointly, so the frames of a clip agree with
each other. Conditioning on the world model's z_t = [s_t, H_{t-1}] (B, T, L):

* per frame, a feature map: MLP(LayerNorm(z_t)) -> a ``cond_grid``^2 map, resized to (h, w)
  and concatenated to the UNet input (the only route that is per *frame*: diffusers'
  video UNets repeat cross-attention states and added embeddings over a clip's frames);
* per clip, cross-attention to the clip's z_t tokens (+ frame position, + camera embedding);
* per clip, added embeddings of the context noise level and the number of context frames.

UNet input channels: [c_in * noisy latents (0 on context frames), context latents (0 on
generated frames), context mask, z_t map]. Context frames are previously generated latents
given (lightly noised) so a clip continues the last one: ``decode(z)`` for T > K slides a
window of K frames by K - C, the first C of each window being context; training draws
0..C context frames and clip lengths 1..K so every such case (and ``DiffusionStream``'s one
frame at a time) is in distribution. No seams: each new frame sees the C frames before it.

BEV semantics come from a light deterministic head on the conditioning (a StyleGAN-style
synthesis branch from z_t, cross-entropy), not from the diffusion: BEV is a low-entropy
semantic map that z_t (trained with a BEV term in the ELBO) determines almost fully, so
sampling it adds cost and variance for nothing; the head gives it in one pass, identical
across sampling-step counts, and consistent with the conditioning the RGB sees.

Scene-grid latents (``spec.layout == "bev"``, z the flat grid [s_t, H_{t-1}]): a convolutional
trunk (``GridReader``) turns the grid into features; the per-frame map is those features
sampled at each camera pixel's ground point (with the mask of pixels whose ray meets the grid),
average-pooled to the latent grid and projected to ``cond_channels`` by a small convolution;
the tokens come from the pooled summary of the features (sky, far field, whatever the ground
lookup misses); the BEV head is ``AlignedBEVHead`` over the features at each BEV pixel, so BEV is
spatially aligned with the grid. The UNet, the context route and the sampler are the same.

Multi-camera: cameras are separate clips of the UNet batch, told apart by a camera
embedding in their tokens (and, for grid latents, by their own ground-point map).
Shapes: rgb (B, T, NCAM, 3, H, W) in [0, 1] after ``decode``; bev_logits (B, T, C, Hb, Wb).
"""

from __future__ import annotations

import copy
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from wmgen.decoders.base import DecodedFrames, Decoder, DecoderSpec, Pretraining
from wmgen.decoders.diffusion import edm
from wmgen.decoders.diffusion.config import DiffusionConfig
from wmgen.decoders.diffusion.vae import build_vae, decode_latents, encode_frames

_FIXED_SEED = 0  # generator=None means this seed: decode and loss are deterministic by default


def _generator(generator: torch.Generator | None) -> torch.Generator:
    return generator if generator is not None else torch.Generator().manual_seed(_FIXED_SEED)


class BEVHead(nn.Module):
    """z_t (N, L) -> BEV logits (N, C, Hb, Wb): mapping MLP + StyleGAN synthesis branch."""

    def __init__(self, spec: DecoderSpec, cfg: DiffusionConfig) -> None:
        super().__init__()
        from wmgen.decoders.stylegan.config import StyleGANConfig
        from wmgen.decoders.stylegan.model import SynthesisBranch

        d = cfg.bev_style_dim
        self.mapping = nn.Sequential(
            nn.LayerNorm(spec.latent_dim),
            nn.Linear(spec.latent_dim, d),
            nn.LeakyReLU(0.2),
            nn.Linear(d, d),
            nn.LeakyReLU(0.2),
        )
        sg = StyleGANConfig(
            style_dim=d, base_channels=cfg.bev_channels, min_channels=max(8, cfg.bev_channels // 4)
        )
        self.branch = SynthesisBranch(spec.bev_size, spec.bev_size, spec.bev_classes, d, sg)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.branch(self.mapping(z))[-1]


class DiffusionDecoder(Decoder):
    """Post-hoc latent video-diffusion decoder (``joint = False``).

    ``decode(z, steps=4, generator=None)`` renders z (B, T, L), any T: clips of
    ``clip_frames``, later ones conditioned on the ``context_frames`` generated before them.
    ``generator=None`` uses a fixed seed, so decoding the same z twice gives the same frames
    (pass a ``torch.Generator`` for other samples). ``steps`` = network evaluations per
    clip (1-4 for interactive use; 8+ for renders).

    Interactive viewer (``streams = True``): ``stream = decoder.stream(steps=2)``; each
    ``stream.push(z_t)`` with z_t (B, L) returns that one frame as DecodedFrames (B, 1, ...),
    conditioned on the stream's last ``context_frames`` frames (cost: one clip of <=
    context_frames + 1 frames per step, independent of the episode length). ``stream.fork()``
    copies it for branching.
    """

    name = "diffusion"
    joint = False
    layouts = ("vector", "bev")
    streams = True  # ``stream()``: one frame per push, after the context_frames before it
    pretraining_options = ("vae",)  # its RGB autoencoder: `wmgen train-vae` or a diffusers folder

    def __init__(self, spec: DecoderSpec, config: DiffusionConfig) -> None:
        super().__init__(spec, config)
        from diffusers import UNetSpatioTemporalConditionModel

        cfg = config
        self.vae = build_vae(cfg.vae).eval()
        self.vae.requires_grad_(False)  # frozen: trained by `wmgen train-vae` or loaded
        factor = 2 ** (len(cfg.vae["block_out_channels"]) - 1)
        need = factor * 2 ** (len(cfg.unet_channels) - 1)
        if spec.image_height % need or spec.image_width % need:
            raise ValueError(
                f"diffusion decoder: camera size {spec.image_height}x{spec.image_width} must be divisible by "
                f"{need} (VAE factor {factor} x UNet levels {len(cfg.unet_channels)}); change the sensors "
                "or diffusion.unet_channels / diffusion.vae.block_out_channels"
            )
        self.lat_c = int(cfg.vae.get("latent_channels", 4))
        self.lat_hw = (spec.image_height // factor, spec.image_width // factor)
        d = cfg.cond_dim
        self.grid = None
        if spec.layout == "bev":
            from wmgen.decoders.grid_input import GridReader

            self.grid = GridReader(spec, cfg.grid_channels)
        # the tokens read z_t (vector) or the grid's pooled summary (bev)
        tok_in = self.grid.summary_dim if self.grid else spec.latent_dim
        self.token = nn.Sequential(
            nn.LayerNorm(tok_in), nn.Linear(tok_in, d), nn.SiLU(), nn.Linear(d, d)
        )
        self.frame_pos = nn.Parameter(torch.zeros(cfg.clip_frames, d))
        self.camera = nn.Parameter(torch.zeros(spec.num_cameras, d))
        if self.grid is None:
            self.cond_map = nn.Linear(d, cfg.cond_channels * cfg.cond_grid**2)
        else:  # one camera's ground-point features + mask (D + 1, h, w) -> (cond_channels, h, w)
            g = cfg.grid_channels
            self.cond_map = nn.Sequential(
                nn.Conv2d(g + 1, g, 1), nn.SiLU(), nn.Conv2d(g, cfg.cond_channels, 3, padding=1)
            )
        n = len(cfg.unet_channels)
        embed = 16  # width of each added-embedding id's sinusoidal projection
        self.unet = UNetSpatioTemporalConditionModel(
            in_channels=2 * self.lat_c + 1 + cfg.cond_channels,
            out_channels=self.lat_c,
            # no attention at the finest level: cheap on CPU; the coarser levels attend
            down_block_types=("DownBlockSpatioTemporal",)
            + ("CrossAttnDownBlockSpatioTemporal",) * (n - 1),
            up_block_types=("CrossAttnUpBlockSpatioTemporal",) * (n - 1)
            + ("UpBlockSpatioTemporal",),
            block_out_channels=cfg.unet_channels,
            num_attention_heads=cfg.unet_heads,
            layers_per_block=cfg.layers_per_block,
            cross_attention_dim=d,
            addition_time_embed_dim=embed,
            projection_class_embeddings_input_dim=2 * embed,
            num_frames=cfg.clip_frames,
        )
        if self.grid is None:
            self.bev_head = BEVHead(spec, cfg)
        else:
            from wmgen.decoders.grid_input import AlignedBEVHead

            self.bev_head = AlignedBEVHead(cfg.grid_channels, spec.bev_classes, spec.bev_size)
        weights = cfg.bev_class_weights or (1.0,) * spec.bev_classes
        if len(weights) != spec.bev_classes:
            raise ValueError(
                f"diffusion.bev_class_weights has {len(weights)} entries for {spec.bev_classes} classes"
            )
        self.register_buffer(
            "bev_weights", torch.tensor(weights, dtype=torch.float32), persistent=False
        )

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Everything but the frozen VAE."""
        return [p for n, p in self.named_parameters() if not n.startswith("vae.")]

    @property
    def context_frames(self) -> int:
        return self.config.context_frames  # the generated frames each new clip continues from

    @classmethod
    def pretraining(cls, options: dict[str, Any]) -> Pretraining:
        """``--vae`` (required): its AutoencoderKL, whose constructor arguments become the config's
        ``vae`` and whose weights go into the ``vae`` submodule."""
        from wmgen.decoders.diffusion.vae import load_vae, vae_config

        if options.get("vae") is None:
            raise ValueError(
                "train-decoder --decoder diffusion needs --vae VAE: a run of `wmgen train-vae --data DIR "
                "--out VAE` or a local diffusers AutoencoderKL folder"
            )
        vae = load_vae(options["vae"])
        return Pretraining(overrides={"vae": vae_config(vae)}, weights={"vae": vae.state_dict()})

    # ------------------------------------------------------------------ conditioning

    def conditioning(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z (B, T, L) -> per-camera tokens (B·NCAM, T, D) (no frame position yet) and
        z_t maps (B·NCAM, T, cond_channels, h, w)."""
        if self.grid is not None:
            return self._grid_conditioning(z)
        b, t = z.shape[:2]
        ncam, cfg = self.spec.num_cameras, self.config
        tok = self.token(z)[:, None] + self.camera[None, :, None]  # (B, NCAM, T, D)
        tok = tok.flatten(0, 1)  # (B·NCAM, T, D)
        g = cfg.cond_grid
        maps = self.cond_map(tok).reshape(b * ncam * t, cfg.cond_channels, g, g)
        maps = F.interpolate(maps, size=self.lat_hw, mode="bilinear", align_corners=False)
        return tok, maps.reshape(b * ncam, t, cfg.cond_channels, *self.lat_hw)

    def _grid_conditioning(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Grid latents z (B, T, L) -> tokens (B·NCAM, T, D) from the pooled summary and maps
        (B·NCAM, T, cond_channels, h, w) from each camera's ground-point features."""
        b, t = z.shape[:2]
        ncam, cfg = self.spec.num_cameras, self.config
        f = self.grid.features(z)  # (B·T, G, Gh, Gw)
        tok = self.token(self.grid.summary(f).reshape(b, t, -1))[:, None] + self.camera[None, :, None]
        tok = tok.flatten(0, 1)  # (B·NCAM, T, D)
        # features at every pixel's ground point, averaged over each latent cell's pixels
        cams = F.adaptive_avg_pool2d(self.grid.at_cameras(f), self.lat_hw)  # (B·T, NCAM·(G+1), h, w)
        # one map per camera clip, in the tokens' order: (B·NCAM·T, G+1, h, w)
        cams = cams.reshape(b, t, ncam, -1, *self.lat_hw).transpose(1, 2).flatten(0, 2)
        maps = self.cond_map(cams)
        return tok, maps.reshape(b * ncam, t, cfg.cond_channels, *self.lat_hw)

    def bev_logits(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, T, L) -> BEV logits (B, T, C, Hb, Wb), from the deterministic head."""
        if self.grid is None:
            logits = self.bev_head(z.flatten(0, 1))
        else:
            logits = self.bev_head(self.grid.at_bev(self.grid.features(z)))
        return logits.reshape(*z.shape[:2], *logits.shape[1:])

    def network(
        self,
        scaled_x: torch.Tensor,
        c_noise: torch.Tensor,
        tokens: torch.Tensor,
        maps: torch.Tensor,
        context: torch.Tensor,
        mask: torch.Tensor,
        ctx_sigma: torch.Tensor,
    ) -> torch.Tensor:
        """F_theta: scaled_x = c_in·x (N, F, C, h, w), c_noise (N,) or (1,), tokens (N, F, D),
        maps (N, F, Cc, h, w), context latents (N, F, C, h, w), mask (N, F) 1 = context frame,
        ctx_sigma (N,) noise on the context -> raw output (N, F, C, h, w)."""
        n, f = scaled_x.shape[:2]
        m = mask[:, :, None, None, None].to(scaled_x.dtype)
        mask_map = m.expand(-1, -1, 1, *self.lat_hw)
        inp = torch.cat([scaled_x * (1 - m), context * m, mask_map, maps], dim=2)
        states = tokens + self.frame_pos[None, :f]  # (N, F, D)
        ids = torch.stack([100.0 * ctx_sigma, mask.sum(1).to(ctx_sigma.dtype)], dim=1)  # (N, 2)
        return self.unet(inp, c_noise.expand(n), states, ids).sample

    # ------------------------------------------------------------------ training

    def encode_rgb(self, rgb: torch.Tensor) -> torch.Tensor:
        """rgb (B, T, NCAM, 3, H, W) in [0, 1] -> latents (B·NCAM, T, C, h, w)."""
        b, t, ncam = rgb.shape[:3]
        with torch.no_grad():
            lat = encode_frames(self.vae, rgb.flatten(0, 2))  # (B·T·NCAM, C, h, w)
        return lat.reshape(b, t, ncam, *lat.shape[1:]).transpose(1, 2).flatten(0, 1)

    def loss(
        self,
        z: torch.Tensor,
        rgb: torch.Tensor,
        bev: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """EDM denoising loss on a random clip of the camera latents + BEV cross-entropy.

        z (B, T, L), rgb (B, T, NCAM, 3, H, W) in [0, 1], bev (B, T, Hb, Wb) int64.
        ``generator=None`` uses a fixed seed (a deterministic function of the inputs, for
        validation); training passes a per-step generator. Terms: "rgb" (EDM loss, ~1 at
        init by construction), "bev".
        """
        cfg, g = self.config, _generator(generator)
        t_len = z.shape[1]
        # clip layout: c context frames then generated ones, length f (full clips half the time)
        k = min(cfg.clip_frames, t_len)
        c = int(torch.randint(0, min(cfg.context_frames, k - 1) + 1, (1,), generator=g))
        full = bool(torch.rand(1, generator=g) < 0.5)
        f = k if full else int(torch.randint(c + 1, k + 1, (1,), generator=g))
        start = int(torch.randint(0, t_len - f + 1, (1,), generator=g))
        zc, rgbc = z[:, start : start + f], rgb[:, start : start + f]
        y = self.encode_rgb(rgbc)  # (N, f, C, h, w), N = B·NCAM
        n = y.shape[0]
        tokens, maps = self.conditioning(zc)
        mask = torch.zeros(n, f, device=z.device)
        mask[:, :c] = 1.0
        # noise: one sigma per clip (the video UNet takes one timestep per clip)
        sigma = edm.training_sigmas(n, cfg.p_mean, cfg.p_std, generator=g).to(z.device)
        noise = torch.randn(y.shape, generator=g).to(z.device)
        x = y + edm.expand_as(sigma, y) * noise
        # context latents as inference will see them: lightly noised, level drawn in [0, 2·context_noise]
        ctx_sigma = 2 * cfg.context_noise * torch.rand(n, generator=g).to(z.device)
        context = y + edm.expand_as(ctx_sigma, y) * torch.randn(y.shape, generator=g).to(z.device)
        c_skip, c_out, c_in, c_noise = (
            edm.expand_as(v, y) for v in edm.edm_coefficients(sigma, cfg.sigma_data)
        )
        out = self.network(c_in * x, c_noise.flatten(), tokens, maps, context, mask, ctx_sigma)
        denoised = c_skip * x + c_out * out
        weight = edm.expand_as(edm.loss_weight(sigma, cfg.sigma_data), y)
        per_frame = (weight * (denoised - y) ** 2).mean(dim=(2, 3, 4))  # (N, f)
        gen = 1.0 - mask
        l_rgb = (per_frame * gen).sum() / gen.sum()
        logits = self.bev_logits(z).flatten(0, 1)  # (B·T, C, Hb, Wb)
        l_bev = F.cross_entropy(logits, bev.flatten(0, 1), weight=self.bev_weights)
        terms = {"rgb": cfg.rgb_weight * l_rgb, "bev": cfg.bev_weight * l_bev}
        return terms["rgb"] + terms["bev"], terms

    # ------------------------------------------------------------------ sampling

    def sample_clip(
        self,
        tokens: torch.Tensor,
        maps: torch.Tensor,
        context: torch.Tensor | None,
        steps: int,
        generator: torch.Generator,
    ) -> torch.Tensor:
        """Latents (N, F, C, h, w) of one clip; the first ``context.shape[1]`` frames are the
        given context latents (N, c, C, h, w) (returned unchanged), the rest are sampled."""
        cfg = self.config
        n, f = tokens.shape[:2]
        c = 0 if context is None else context.shape[1]
        shape = (n, f, self.lat_c, *self.lat_hw)
        dev = tokens.device
        mask = torch.zeros(n, f, device=dev)
        ctx = torch.zeros(shape, device=dev)
        ctx_sigma = torch.zeros(n, device=dev)
        if c:
            mask[:, :c] = 1.0
            ctx_sigma += cfg.context_noise
            ctx[:, :c] = context + cfg.context_noise * torch.randn(
                context.shape, generator=generator
            ).to(dev)
        scheduler = edm.make_scheduler(
            cfg.sampler, cfg.sigma_min, cfg.sigma_max, cfg.sigma_data, cfg.rho
        )

        def net(scaled: torch.Tensor, c_noise: torch.Tensor) -> torch.Tensor:
            return self.network(scaled, c_noise, tokens, maps, ctx, mask, ctx_sigma)

        x = edm.sample(net, shape, steps, scheduler, generator=generator).to(dev)
        if c:
            x[:, :c] = context
        return x

    @property
    def uses_reference(self) -> bool:
        return True  # it continues from the reference frame (``sample_latents``)

    def reference_latents(self, reference: torch.Tensor, batch: int) -> torch.Tensor:
        """A real frame per sequence (B, NCAM, 3, H, W) in [0, 1] -> its VAE latents (B·NCAM, C, h, w)."""
        self.check_reference(reference, batch)
        return encode_frames(self.vae, reference.flatten(0, 1).float())

    def sample_latents(
        self, z: torch.Tensor, steps: int, generator: torch.Generator, reference: torch.Tensor | None = None
    ) -> torch.Tensor:
        """z (B, T, L) -> latents (B·NCAM, T, C, h, w), autoregressively: windows of
        ``clip_frames``, each after the first starting with the last ``context_frames``
        generated frames as context (stride clip_frames - context_frames). ``reference``
        (B·NCAM, C, h, w), the VAE latents of a real frame: the first clip continues from it as
        from a generated frame before frame 0 (conditioned on z_0), so the frames take up its
        appearance; it is not returned."""
        cfg = self.config
        if reference is not None:
            z = torch.cat([z[:, :1], z], 1)
        t_len = z.shape[1]
        tokens, maps = self.conditioning(z)  # (N, T, D), (N, T, Cc, h, w)
        out: list[torch.Tensor] = [] if reference is None else [reference]  # latents frame by frame (N, C, h, w)
        first = done = len(out)
        c = min(cfg.context_frames, done)
        while done < t_len:
            new = min(cfg.clip_frames - c, t_len - done)
            sl = slice(done - c, done + new)  # context frames then new frames
            context = torch.stack(out[done - c : done], 1) if c else None
            clip = self.sample_clip(tokens[:, sl], maps[:, sl], context, steps, generator)
            out.extend(clip[:, c:].unbind(1))
            done += new
            c = min(cfg.context_frames, done)
        return torch.stack(out[first:], 1)

    def render(self, latents: torch.Tensor, batch: int) -> torch.Tensor:
        """Latents (B·NCAM, T, C, h, w) -> rgb (B, T, NCAM, 3, H, W) (not clamped)."""
        n, t = latents.shape[:2]
        ncam = n // batch
        rgb = decode_latents(self.vae, latents.flatten(0, 1))  # (B·NCAM·T, 3, H, W)
        return rgb.reshape(batch, ncam, t, *rgb.shape[1:]).transpose(1, 2)

    def forward(
        self,
        z: torch.Tensor,
        steps: int | None = None,
        generator: torch.Generator | None = None,
        reference: torch.Tensor | None = None,
    ) -> DecodedFrames:
        """Sampled frames for z (B, T, L); rgb not clamped (``decode`` clamps). ``reference``
        (B, NCAM, 3, H, W) in [0, 1]: a real frame to continue from (see ``sample_latents``)."""
        if z.ndim != 3 or z.shape[1] < 1 or z.shape[2] != self.spec.latent_dim:
            raise ValueError(
                f"diffusion decoder: z must be (B, T >= 1, {self.spec.latent_dim}), got {tuple(z.shape)}"
            )
        steps = self.config.default_steps if steps is None else int(steps)
        if steps < 1:
            raise ValueError(f"diffusion decoder: steps must be >= 1, got {steps}")
        ref = None if reference is None else self.reference_latents(reference, z.shape[0]).to(z)
        lat = self.sample_latents(z, steps, _generator(generator), ref)
        return DecodedFrames(self.render(lat, z.shape[0]), self.bev_logits(z))

    @torch.no_grad()
    def decode(
        self,
        z: torch.Tensor,
        steps: int | None = None,
        generator: torch.Generator | None = None,
        reference: torch.Tensor | None = None,
        **options: Any,
    ) -> DecodedFrames:
        """Inference: frames for z (B, T, L), any T; rgb clamped to [0, 1]. ``reference`` (B,
        NCAM, 3, H, W) in [0, 1]: one real frame of the drive whose appearance to continue."""
        if options:
            raise ValueError(
                f"diffusion decoder: unknown decode options {sorted(options)} (it takes steps, generator, reference)"
            )
        out = self.forward(z, steps=steps, generator=generator, reference=reference)
        return DecodedFrames(out.rgb.clamp(0.0, 1.0), out.bev_logits)

    def stream(
        self,
        steps: int | None = None,
        generator: torch.Generator | None = None,
        reference: torch.Tensor | None = None,
    ) -> DiffusionStream:
        return DiffusionStream(self, steps, generator, reference)


class DiffusionStream:
    """Incremental decoding, one frame per ``push(z_t)`` (z_t (B, L)), each conditioned on the
    stream's previous ``context_frames`` frames. ``fork()`` branches (copies the context and
    the generator state). Frames match what the training distribution covers (clips of
    c + 1 frames with c <= context_frames context), not bit-identical to ``decode``. With a
    ``reference`` frame (B, NCAM, 3, H, W) the first push continues from it, as ``decode`` does."""

    def __init__(
        self,
        decoder: DiffusionDecoder,
        steps: int | None,
        generator: torch.Generator | None,
        reference: torch.Tensor | None = None,
    ) -> None:
        self.decoder = decoder
        self.steps = decoder.config.default_steps if steps is None else int(steps)
        self.generator = _generator(generator)
        self.z_ctx: torch.Tensor | None = None  # (B, c, L)
        self.lat_ctx: torch.Tensor | None = None  # (B·NCAM, c, C, h, w)
        if reference is not None:
            with torch.no_grad():
                self.lat_ctx = decoder.reference_latents(reference, reference.shape[0])[:, None]

    @torch.no_grad()
    def push(self, z_t: torch.Tensor) -> DecodedFrames:
        dec, keep = self.decoder, self.decoder.config.context_frames
        z_new = z_t[:, None]  # (B, 1, L)
        if self.z_ctx is None and self.lat_ctx is not None:  # the reference, conditioned like z_0
            self.z_ctx = z_new
        z_clip = z_new if self.z_ctx is None else torch.cat([self.z_ctx, z_new], 1)
        tokens, maps = dec.conditioning(z_clip)
        lat = dec.sample_clip(
            tokens, maps, self.lat_ctx, self.steps, self.generator
        )  # (N, c+1, C, h, w)
        self.z_ctx, self.lat_ctx = z_clip[:, -keep:], lat[:, -keep:]
        rgb = dec.render(lat[:, -1:], z_t.shape[0]).clamp(0.0, 1.0)
        return DecodedFrames(rgb, dec.bev_logits(z_new))

    def fork(self) -> DiffusionStream:
        other = copy.copy(self)
        other.generator = torch.Generator().set_state(self.generator.get_state())
        return other
