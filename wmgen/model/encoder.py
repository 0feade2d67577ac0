"""Perception encoder (Popov et al. 2024, §III-B "Perception encoder", Fig. 3).

Per time step t:
  F_t   = ViT(RGB_t) + MLP(camera intrinsics, extrinsics)     tokens of every camera
  M_t   = CrossAttention(queries F_t, keys/values F_{t-1})    motion: match patches over time
  S_t   = 4 × SelfAttention(M_t), 8 heads                      one token set for all cameras
  o_t   = CrossAttention(learned query Q, S_t)                 one scene vector (K queries:
                                                               K tokens, concatenated)
        + MLP(route BEV) + MLP(speed) + MLP(ego-motion) [+ MLP(GPS/IMU)]

Shapes: rgb (B, T, NCAM, 3, H, W) in [0, 1]; route (B, T, 1, Hb, Wb) in {0, 1};
speed (B, T, 1) m/s; ego_motion (B, T, 6); intrinsics (B, NCAM, 3, 3);
extrinsics (B, NCAM, 4, 4) → o (B, T, obs_dim).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from wmgen.model.vit import DinoV2ViT, ViTConfig

SPEED_SCALE = 30.0  # m/s; speeds are divided by this before their MLP
MOTION_SCALE = (4.0, 1.0, 1.0, 0.1, 0.1, 0.2)  # per-frame ego-motion magnitudes at 10 Hz


@dataclass(frozen=True)
class EncoderConfig:
    vit: ViTConfig = field(default_factory=ViTConfig)
    dim: int = 128  # width of the attention stack (ViT tokens are projected to it)
    heads: int = 8
    blocks: int = 4
    obs_dim: int = 128  # size of o_t (the paper: 512)
    scene_queries: int = 1  # learned queries read out of S_t (the paper: 1); their tokens are concatenated
    route_grid: int = 16  # the route BEV is area-pooled to route_grid² before its MLP
    extra_dim: int = 0  # optional GPS/IMU vector appended per step (0 = unused)
    featurizer_weights: str | None = None  # local DINOv2 weights (HF folder or .pth); None = from scratch
    freeze_featurizer: bool = False

    def __post_init__(self) -> None:
        if self.dim % self.heads:
            raise ValueError(f"encoder.dim ({self.dim}) must be divisible by encoder.heads ({self.heads})")
        if self.scene_queries < 1:
            raise ValueError(f"encoder.scene_queries must be >= 1, got {self.scene_queries}")


def mlp(sizes: list[int], act: type[nn.Module] = nn.GELU) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(act())
    return nn.Sequential(*layers)


class CrossAttentionBlock(nn.Module):
    """Pre-norm cross-attention + MLP, both residual on the queries."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = mlp([dim, 4 * dim, dim])

    def forward(self, q: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
        kv = self.norm_kv(kv)
        q = q + self.attn(self.norm_q(q), kv, kv, need_weights=False)[0]
        return q + self.mlp(self.norm_mlp(q))


class PerceptionEncoder(nn.Module):
    def __init__(self, cfg: EncoderConfig, route_size: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.featurizer = DinoV2ViT(cfg.vit)
        if cfg.featurizer_weights:
            from wmgen.model.dinov2_weights import load_dinov2_weights

            load_dinov2_weights(self.featurizer, cfg.featurizer_weights)
        if cfg.freeze_featurizer:
            self.featurizer.requires_grad_(False)
        self.token_proj = nn.Linear(cfg.vit.dim, cfg.dim) if cfg.vit.dim != cfg.dim else nn.Identity()
        # 4 intrinsics (fx/W, fy/H, cx/W, cy/H) + 12 extrinsics (top 3×4 of T_E_C)
        self.intrinsics_mlp = mlp([4, cfg.dim, cfg.dim])
        self.extrinsics_mlp = mlp([12, cfg.dim, cfg.dim])
        self.motion_attn = CrossAttentionBlock(cfg.dim, cfg.heads)
        self.self_attn = nn.ModuleList(
            nn.TransformerEncoderLayer(
                cfg.dim, cfg.heads, 4 * cfg.dim, dropout=0.0, activation="gelu",
                batch_first=True, norm_first=True,
            )
            for _ in range(cfg.blocks)
        )
        k = cfg.scene_queries
        self.scene_query = nn.Parameter(torch.randn(1, k, cfg.dim) * 0.02)
        self.scene_attn = CrossAttentionBlock(cfg.dim, cfg.heads)
        self.scene_out = nn.Sequential(nn.LayerNorm(k * cfg.dim), nn.Linear(k * cfg.dim, cfg.obs_dim))
        g = min(cfg.route_grid, route_size)
        self.route_grid = g
        self.route_mlp = mlp([g * g, cfg.obs_dim, cfg.obs_dim])
        self.speed_mlp = mlp([1, cfg.obs_dim // 2, cfg.obs_dim])
        self.motion_mlp = mlp([6, cfg.obs_dim // 2, cfg.obs_dim])
        self.extra_mlp = mlp([cfg.extra_dim, cfg.obs_dim, cfg.obs_dim]) if cfg.extra_dim else None
        self.register_buffer("motion_scale", torch.tensor(MOTION_SCALE), persistent=False)

    # ------------------------------------------------------------------ pieces

    def frame_tokens(
        self, rgb: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor
    ) -> torch.Tensor:
        """F: rgb (B, T, NCAM, 3, H, W) → tokens (B, T, NCAM·(1+N), dim), camera embeddings added."""
        b, t, ncam, _, h, w = rgb.shape
        tokens = self.featurizer(rgb.reshape(b * t * ncam, 3, h, w))  # (B·T·NCAM, 1+N, Dv)
        tokens = self.token_proj(tokens).reshape(b, t, ncam, tokens.shape[1], -1)  # (B, T, NCAM, 1+N, D)
        k = torch.stack(
            [intrinsics[..., 0, 0] / w, intrinsics[..., 1, 1] / h, intrinsics[..., 0, 2] / w,
             intrinsics[..., 1, 2] / h], dim=-1,
        )  # (B, NCAM, 4)
        e = extrinsics[..., :3, :].reshape(b, ncam, 12)  # (B, NCAM, 12)
        cam = self.intrinsics_mlp(k) + self.extrinsics_mlp(e)  # (B, NCAM, D)
        tokens = tokens + cam[:, None, :, None, :]
        return tokens.flatten(2, 3)  # (B, T, NCAM·(1+N), D)

    def scene_vector(self, tokens: torch.Tensor, prev_tokens: torch.Tensor) -> torch.Tensor:
        """M → S → scene descriptor: tokens, prev_tokens (B', L, D) → (B', obs_dim)."""
        x = self.motion_attn(tokens, prev_tokens)  # M_t (B', L, D)
        for block in self.self_attn:
            x = block(x)  # S_t (B', L, D)
        q = self.scene_query.expand(x.shape[0], -1, -1)  # (B', K, D)
        return self.scene_out(self.scene_attn(q, x).flatten(1))  # (B', K·D) → (B', obs_dim)

    def context(
        self, route: torch.Tensor, speed: torch.Tensor, ego_motion: torch.Tensor,
        extra: torch.Tensor | None = None, ego: bool = True,
    ) -> torch.Tensor:
        """Route, speed, ego-motion (and GPS/IMU) embeddings: (B, T, ...) → (B, T, obs_dim);
        ``ego=False``: the route's (and GPS/IMU's) alone."""
        b, t = route.shape[:2]
        r = F.adaptive_avg_pool2d(route.reshape(b * t, 1, *route.shape[-2:]), self.route_grid)
        out = self.route_mlp(r.reshape(b, t, -1))
        if ego:
            out = out + self.speed_mlp(speed / SPEED_SCALE)
            out = out + self.motion_mlp(ego_motion / self.motion_scale)
        if self.extra_mlp is not None:
            if extra is None:
                raise ValueError(f"encoder.extra_dim = {self.cfg.extra_dim} but no GPS/IMU vector was given")
            out = out + self.extra_mlp(extra)
        return out

    # ------------------------------------------------------------------ API

    def forward(
        self, rgb: torch.Tensor, route: torch.Tensor, speed: torch.Tensor, ego_motion: torch.Tensor,
        intrinsics: torch.Tensor, extrinsics: torch.Tensor, prev_rgb: torch.Tensor | None = None,
        extra: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """o (B, T, obs_dim) for a whole sequence.

        ``prev_rgb`` (B, NCAM, 3, H, W) is the frame before the first; without it the
        first frame is matched against itself (no motion cue at t = 0).
        """
        b, t = rgb.shape[:2]
        tokens = self.frame_tokens(rgb, intrinsics, extrinsics)  # (B, T, L, D)
        if prev_rgb is not None:
            first_prev = self.frame_tokens(prev_rgb[:, None], intrinsics, extrinsics)  # (B, 1, L, D)
        else:
            first_prev = tokens[:, :1]
        prev = torch.cat([first_prev, tokens[:, :-1]], dim=1)  # (B, T, L, D): F_{t-1}
        scene = self.scene_vector(tokens.flatten(0, 1), prev.flatten(0, 1)).reshape(b, t, -1)
        return scene + self.context(route, speed, ego_motion, extra)
