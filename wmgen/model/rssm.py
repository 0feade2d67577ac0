"""History network, state estimator (posterior) and world model (prior).

Popov et al. 2024 §III-B:
  H_t   = GRU(H_{t-1}, s_t)                         history, DreamerV3's GRU
  q(ŝ_t | o_t, H_{t-1}, a*_{t-1})                   posterior, diagonal Gaussian (MLP)
  p(s_t | H_{t-1}, a_{t-1})                         prior = the latent world model (MLP)

The posterior takes the *expert's* previous action, the prior the *policy's*, so
the KL between them reaches the policy through the prior. Feeding the action to
the GRU as well (DreamerV3 does, MILE does not) is ``RSSMConfig.action_in_gru``.

Shapes: state s (B, S); history h (B, Hd); action a (B, 2); o (B, O).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.func import functional_call


@dataclass(frozen=True)
class RSSMConfig:
    state_dim: int = 64  # s_t (the paper: 512)
    history_dim: int = 128  # H_t, the GRU width
    hidden_dim: int = 128  # width of the posterior/prior/input MLPs
    action_embed_dim: int = 32
    min_std: float = 0.1  # σ = softplus(raw) + min_std keeps the KL finite
    action_in_gru: bool = False
    # σ of both heads at initialisation; None = softplus(0) + min_std (≈ 0.79 at min_std 0.1).
    # A noisy posterior makes s_t a low-SNR channel the policy learns to ignore (docs/results.md).
    init_std: float | None = None

    def __post_init__(self) -> None:
        if self.min_std <= 0:
            raise ValueError(f"rssm.min_std must be > 0, got {self.min_std}")
        if self.init_std is not None and self.init_std <= self.min_std:
            raise ValueError(f"rssm.init_std must be > rssm.min_std ({self.min_std}), got {self.init_std}")


@dataclass
class Gaussian:
    """A diagonal Gaussian with mean and std of shape (..., S)."""

    mean: torch.Tensor
    std: torch.Tensor

    def rsample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        eps = torch.randn(self.mean.shape, generator=generator, device=self.mean.device, dtype=self.mean.dtype)
        return self.mean + self.std * eps

    def detach(self) -> "Gaussian":
        return Gaussian(self.mean.detach(), self.std.detach())


def gaussian_kl(q: Gaussian, p: Gaussian) -> torch.Tensor:
    """KL(q ‖ p) summed over the last dimension: (..., S) → (...)."""
    var_ratio = (q.std / p.std) ** 2
    mahalanobis = ((q.mean - p.mean) / p.std) ** 2
    return 0.5 * (var_ratio + mahalanobis - 1.0 - torch.log(var_ratio)).sum(-1)


def _call(module: nn.Module, frozen: bool, *args: torch.Tensor):
    """``module(*args)``; ``frozen``: with its weights detached, so that only the inputs get a
    gradient from the call."""
    if not frozen:
        return module(*args)
    return functional_call(module, {k: v.detach() for k, v in module.named_parameters()}, args)


class DreamerGRU(nn.Module):
    """DreamerV3's GRU cell: one fused bias-free linear over [x, h] to 3H, LayerNorm over 3H,
    update-gate bias −1 (remember by default), the reset gate scales the candidate."""

    def __init__(self, input_dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.linear = nn.Linear(input_dim + hidden_dim, 3 * hidden_dim, bias=False)
        self.norm = nn.LayerNorm(3 * hidden_dim)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        parts = self.norm(self.linear(torch.cat([x, h], dim=-1)))  # (B, 3H)
        reset, cand, update = parts.chunk(3, dim=-1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * h


def _mlp(i: int, hidden: int, o: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(i, hidden), nn.LayerNorm(hidden), nn.SiLU(),
        nn.Linear(hidden, hidden), nn.LayerNorm(hidden), nn.SiLU(),
        nn.Linear(hidden, o),
    )


class GaussianHead(nn.Module):
    """MLP → (mean, std) with std = softplus(raw) + min_std."""

    def __init__(
        self, input_dim: int, hidden: int, state_dim: int, min_std: float, init_std: float | None = None
    ) -> None:
        super().__init__()
        self.net = _mlp(input_dim, hidden, 2 * state_dim)
        self.min_std = min_std
        if init_std is not None:
            # bias of the std half = softplus⁻¹(init_std − min_std), so σ starts at init_std
            x = torch.tensor(init_std - min_std)
            with torch.no_grad():
                self.net[-1].bias[state_dim:] = x + torch.log(-torch.expm1(-x))

    def forward(self, x: torch.Tensor) -> Gaussian:
        mean, raw = self.net(x).chunk(2, dim=-1)
        return Gaussian(mean, F.softplus(raw) + self.min_std)


class RSSM(nn.Module):
    """History + posterior + prior. Stateless: callers carry (h, s) in a ``LatentState``."""

    def __init__(self, cfg: RSSMConfig, obs_dim: int, action_dim: int = 2) -> None:
        super().__init__()
        self.cfg = cfg
        self.action_embed = nn.Sequential(nn.Linear(action_dim, cfg.action_embed_dim), nn.SiLU())
        gru_in = cfg.state_dim + (action_dim if cfg.action_in_gru else 0)
        self.gru_input = nn.Sequential(nn.Linear(gru_in, cfg.hidden_dim), nn.LayerNorm(cfg.hidden_dim), nn.SiLU())
        self.gru = DreamerGRU(cfg.hidden_dim, cfg.history_dim)
        self.posterior_head = GaussianHead(
            obs_dim + cfg.history_dim + cfg.action_embed_dim, cfg.hidden_dim, cfg.state_dim, cfg.min_std,
            cfg.init_std,
        )
        self.prior_head = GaussianHead(
            cfg.history_dim + cfg.action_embed_dim, cfg.hidden_dim, cfg.state_dim, cfg.min_std, cfg.init_std
        )

    def history(
        self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor | None = None, frozen: bool = False
    ) -> torch.Tensor:
        """H_t = GRU(H_{t-1}, s_t) (and a_t when ``action_in_gru``). ``frozen``: the GRU's
        weights get no gradient from this call; h, s and the action still do."""
        x = torch.cat([s, action], dim=-1) if self.cfg.action_in_gru else s
        return _call(self.gru, frozen, _call(self.gru_input, frozen, x), h)

    def posterior(self, obs: torch.Tensor, h: torch.Tensor, expert_action: torch.Tensor) -> Gaussian:
        """q(ŝ_t | o_t, H_{t-1}, a*_{t-1})."""
        return self.posterior_head(torch.cat([obs, h, self.action_embed(expert_action)], dim=-1))

    def prior(self, h: torch.Tensor, action: torch.Tensor, frozen: bool = False) -> Gaussian:
        """p(s_t | H_{t-1}, a_{t-1}). ``frozen``: the prior's weights (its head and the action
        embedding) get no gradient from this call; h and the action still do."""
        embed = _call(self.action_embed, frozen, action)
        return _call(self.prior_head, frozen, torch.cat([h, embed], dim=-1))
