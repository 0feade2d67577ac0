"""Driving policy (Popov et al. 2024 §III-B): a 4-layer ReLU MLP from the latent state
to (steering, acceleration), bounded to [-1, 1] by tanh (wmgen's action convention).

The paper feeds the state alone; MILE also feeds the history. ``use_history``
switches between them. Shapes: s (B, S) [, h (B, Hd)] → a (B, 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class PolicyConfig:
    hidden_dim: int = 128
    layers: int = 4  # linear layers, ReLU between them
    use_history: bool = False

    def __post_init__(self) -> None:
        if self.layers < 2:
            raise ValueError(f"policy.layers must be >= 2, got {self.layers}")


def relu_mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers of the given widths with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class DrivingPolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig, state_dim: int, history_dim: int, action_dim: int = 2) -> None:
        super().__init__()
        self.cfg = cfg
        sizes = [state_dim + (history_dim if cfg.use_history else 0)]
        self.net = relu_mlp(sizes + [cfg.hidden_dim] * (cfg.layers - 1) + [action_dim])

    def forward(self, s: torch.Tensor, h: torch.Tensor | None = None) -> torch.Tensor:
        x = torch.cat([s, h], dim=-1) if self.cfg.use_history else s
        return torch.tanh(self.net(x))
