"""DINOv2-architecture vision transformer: the per-frame featurizer of the encoder.

Oquab et al. 2023 (DINOv2) use a plain pre-norm ViT with a class token, learned
absolute position embeddings (interpolated when the input grid differs from the
one they were trained at), LayerScale on both residual branches and a final
LayerNorm. This file writes that architecture with the parameter names of the
official release (``patch_embed.proj``, ``blocks.N.attn.qkv``, ``ls1.gamma``...),
so its state dict loads directly; ``wmgen.model.dinov2_weights`` converts the
Hugging Face layout to it.

Shapes: images (B, 3, H, W) in [0, 1] → tokens (B, 1 + N, D), N = (H/p)·(W/p).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

# DINOv2 normalises images with the ImageNet statistics.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ViTConfig:
    image_size: int = 64  # the grid the position embeddings are stored for (square)
    patch_size: int = 8  # DINOv2 uses 14
    dim: int = 128  # token width (ViT-S/14: 384)
    depth: int = 4  # blocks (ViT-S/14: 12)
    heads: int = 4  # (ViT-S/14: 6)
    mlp_ratio: float = 4.0
    layerscale_init: float = 0.1  # DINOv2 trains with 1e-5; larger learns faster from scratch
    pos_grid: int | None = None  # side of the stored position-embedding grid; None = image_size // patch_size

    def __post_init__(self) -> None:
        if self.image_size % self.patch_size:
            raise ValueError(
                f"vit.image_size ({self.image_size}) must be a multiple of vit.patch_size ({self.patch_size})"
            )
        if self.dim % self.heads:
            raise ValueError(f"vit.dim ({self.dim}) must be divisible by vit.heads ({self.heads})")

    @property
    def grid(self) -> int:
        """Side of the stored position-embedding grid (DINOv2 releases store 37 = 518 / 14)."""
        return self.pos_grid or self.image_size // self.patch_size


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.proj(x)  # (B, D, H/p, W/p)
        return x.flatten(2).transpose(1, 2)  # (B, N, D)


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # (B, h, N, d/h)
        y = F.scaled_dot_product_attention(q, k, v)  # (B, h, N, d/h)
        return self.proj(y.transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.dim, eps=1e-6)
        self.attn = Attention(cfg.dim, cfg.heads)
        self.ls1 = LayerScale(cfg.dim, cfg.layerscale_init)
        self.norm2 = nn.LayerNorm(cfg.dim, eps=1e-6)
        self.mlp = Mlp(cfg.dim, int(cfg.dim * cfg.mlp_ratio))
        self.ls2 = LayerScale(cfg.dim, cfg.layerscale_init)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoV2ViT(nn.Module):
    """The featurizer. ``forward`` returns all tokens, class token first."""

    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.patch_embed = PatchEmbed(cfg.patch_size, cfg.dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + cfg.grid**2, cfg.dim))
        # unused here (masked-image pre-training only); kept so official weights load as they are
        self.mask_token = nn.Parameter(torch.zeros(1, cfg.dim), requires_grad=False)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.dim, eps=1e-6)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)

    def position_embedding(self, gh: int, gw: int) -> torch.Tensor:
        """(1, 1 + gh·gw, D): the stored grid, bicubically resized when the input grid differs."""
        stored = self.pos_embed.shape[1] - 1
        if gh * gw == stored and gh == gw:
            return self.pos_embed
        side = int(math.isqrt(stored))
        cls, grid = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        grid = grid.reshape(1, side, side, -1).permute(0, 3, 1, 2)  # (1, D, s, s)
        grid = F.interpolate(grid, size=(gh, gw), mode="bicubic", align_corners=False)
        return torch.cat([cls, grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)], dim=1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) in [0, 1] → tokens (B, 1 + N, D)."""
        b, _, h, w = images.shape
        p = self.cfg.patch_size
        if h % p or w % p:
            raise ValueError(f"image size {h}x{w} is not a multiple of the patch size {p}")
        x = self.patch_embed((images - self.mean) / self.std)  # (B, N, D)
        x = torch.cat([self.cls_token.expand(b, -1, -1), x], dim=1)  # (B, 1 + N, D)
        x = x + self.position_embedding(h // p, w // p)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)
