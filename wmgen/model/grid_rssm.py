"""The scene-grid layout of the state (``WorldModelConfig.latent = "bev"``).

Per step t, every tensor an ego-centred grid (N, C, Gh, Gw) (``wmgen.model.grid``):

  L_t  = lift(camera features_t) ⊕ range scan_t ⊕ route_t ⊕ cell positions      (``GridEncoder``)
  H̃_t  = warp(H_{t-1}, ego-motion t-1→t)       observing: the recorded motion
  H̄_t  = warp(H_{t-1}, bicycle(a_{t-1}, v_{t-1})) the prior's: the policy's action moves the world
  q_t  = conv(L_t, H̃_t, a*_{t-1}, v_t, o_t)       posterior; o_t the paper's scene vector, broadcast
  p_t  = conv(H̄_t, a_{t-1}, v_t)                 prior
  H_t  = ConvGRU(H̃_t, s_t)                        history
  a_t  = π(strided conv(s_t, H̃_t), v_t)           policy

Outside the model the state, history and their Gaussians are flat vectors (N, C·Gh·Gw), so
rollouts, latent states and decoders keep one shape for both layouts; ``unflat``/``flat``
convert. The camera features are sampled at each cell's points at a few heights through the
known intrinsics and extrinsics (no learned depth) from a stride-4 map: a small convolutional
stem beside the ViT's patch tokens, which alone are too coarse for a car a few pixels wide.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from wmgen.model.encoder import SPEED_SCALE, EncoderConfig, PerceptionEncoder
from wmgen.model.grid import RATE_PLANE_UNIT, GridConfig, GridGeometry, bev_points
from wmgen.model.policy import relu_mlp
from wmgen.model.rssm import Gaussian, _call


def flat(x: torch.Tensor) -> torch.Tensor:
    """(N, C, Gh, Gw) → (N, C·Gh·Gw)."""
    return x.flatten(1)


def unflat(x: torch.Tensor, channels: int, cfg: GridConfig) -> torch.Tensor:
    """(..., C·Gh·Gw) → (N, C, Gh, Gw), every leading dimension folded into N."""
    return x.reshape(-1, channels, cfg.rows, cfg.cols)


@dataclass
class GridObservation:
    """What the encoder gives the grid filter for a sequence: lifted inputs (B, T, F, Gh, Gw),
    the paper's scene vector o_t (B, T, O), recorded ego-motion (B, T, 6), speed (B, T, 1) and the
    route raster (B, T, 1, Hb, Wb). Indexing (``obs[:, t]``, ``obs[:, :w]``) indexes every field alike."""

    lifted: torch.Tensor
    scene: torch.Tensor
    ego_motion: torch.Tensor
    speed: torch.Tensor
    route: torch.Tensor

    def _fields(self) -> tuple[torch.Tensor, ...]:
        return self.lifted, self.scene, self.ego_motion, self.speed, self.route

    def __getitem__(self, index) -> GridObservation:
        return GridObservation(*(x[index] for x in self._fields()))

    def unbind_time(self) -> list[GridObservation]:
        """The T single-step observations of a (B, T, ...) sequence."""
        fields = [x.unbind(1) for x in self._fields()]
        return [GridObservation(*parts) for parts in zip(*fields)]

    @property
    def shape(self) -> torch.Size:
        return self.scene.shape[:-1]


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(4, channels), channels)


class ConvStem(nn.Module):
    """RGB (N, 3, H, W) in [0, 1] → stride-4 feature map (N, C, H/4, W/4)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        half = max(channels // 2, 8)
        self.net = nn.Sequential(
            nn.Conv2d(3, half, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(half, channels, 3, stride=2, padding=1), _norm(channels), nn.GELU(),
            nn.Conv2d(channels, channels, 3, padding=1),
        )

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.net(rgb * 2.0 - 1.0)


class GridEncoder(nn.Module):
    """Cameras, range scan and route → lifted grid inputs, beside the paper's scene vector."""

    def __init__(self, encoder: EncoderConfig, cfg: GridConfig, image_size: int, bev_size: int,
                 bev_resolution: float, bev_ego_row: float, range_beams: int, range_max_m: float) -> None:
        super().__init__()
        self.cfg = cfg
        self.geometry = GridGeometry(cfg)
        f = cfg.feature_channels
        self.stem = ConvStem(f)
        self.token_map = nn.Conv2d(encoder.dim, f, 1)  # ViT patch tokens → the stem's channels
        k = len(cfg.heights)
        self.lift_mix = nn.Sequential(nn.Conv2d(k * f + k, f, 1), _norm(f), nn.GELU())
        self.range_beams, self.range_max_m = range_beams, range_max_m
        self.image_size = image_size
        # route raster (BEV geometry) → cells: the cell centres as BEV pixel coordinates
        pts = self.geometry.centres
        col = bev_size / 2.0 - pts[..., 1] / bev_resolution
        row = bev_ego_row * bev_size - pts[..., 0] / bev_resolution
        uv = torch.stack([2 * col / bev_size - 1, 2 * row / bev_size - 1], dim=-1)
        self.register_buffer("route_uv", uv[None], persistent=False)  # (1, Gh, Gw, 2)
        self.route_pool = max(1, round(cfg.cell_m / bev_resolution))
        self.register_buffer("coords", self.geometry.coordinates()[None], persistent=False)
        self._lift_key, self._lift_value = None, None  # the last rig's projected cells (_lift_points)

    @property
    def out_channels(self) -> int:
        return self.cfg.feature_channels + 1 + 3 + 2 + 2  # lifted, seen, range (3), route (2), position (2)

    @property
    def scan_channels(self) -> slice:
        """The range planes among the lifted channels: return, free space, range rate / 10 m/s."""
        f = self.cfg.feature_channels
        return slice(f + 1, f + 4)

    def _lift_points(self, intrinsics: torch.Tensor, extrinsics: torch.Tensor, h: int, w: int):
        """``GridGeometry.lift_points``, kept for the last camera rig: the cameras of a drive (and of
        a dataset) do not move, so deployment and training project the cells once."""
        key = self._lift_key
        if key is not None and key[2] == (h, w, intrinsics.device, intrinsics.dtype) \
                and key[0].shape == intrinsics.shape and key[1].shape == extrinsics.shape \
                and torch.equal(key[0], intrinsics) and torch.equal(key[1], extrinsics):
            return self._lift_value
        value = self.geometry.lift_points(intrinsics, extrinsics, h, w)
        self._lift_key, self._lift_value = (intrinsics.detach().clone(), extrinsics.detach().clone(),
                                             (h, w, intrinsics.device, intrinsics.dtype)), value
        return value

    def lift(self, rgb: torch.Tensor, tokens: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor
             ) -> torch.Tensor:
        """rgb (B, T, NCAM, 3, H, W), patch tokens (B, T, NCAM, N, D) → (B·T, F + 1, Gh, Gw)."""
        b, t, ncam, _, h, w = rgb.shape
        feats = self.stem(rgb.flatten(0, 2))  # (B·T·NCAM, F, H/4, W/4)
        side = round(tokens.shape[3] ** 0.5)  # the ViT's square patch grid
        tok = tokens.flatten(0, 2).transpose(1, 2).reshape(-1, tokens.shape[-1], side, side)
        feats = feats + F.interpolate(self.token_map(tok), size=feats.shape[-2:], mode="bilinear", align_corners=False)
        uv, valid = self._lift_points(intrinsics, extrinsics, h, w)  # (B, NCAM, K·Gh, Gw, 2)
        uv = uv[:, None].expand(-1, t, -1, -1, -1, -1).flatten(0, 2)  # (B·T·NCAM, K·Gh, Gw, 2)
        valid = valid[:, None].expand(-1, t, -1, -1, -1).flatten(0, 2).to(feats)  # (B·T·NCAM, K·Gh, Gw)
        sampled = F.grid_sample(feats, uv, mode="bilinear", padding_mode="zeros", align_corners=False)
        c, k = self.cfg, len(self.cfg.heights)
        sampled = (sampled * valid[:, None]).reshape(b * t, ncam, -1, k, c.rows, c.cols)
        seen = valid.reshape(b * t, ncam, k, c.rows, c.cols).sum(1)  # (B·T, K, Gh, Gw) cameras seeing each point
        lifted = sampled.sum(1) / seen.clamp_min(1.0)[:, None]  # mean over the cameras that see it
        lifted = self.lift_mix(torch.cat([lifted.flatten(1, 2), seen.clamp(max=1.0)], 1))
        return torch.cat([lifted, (seen.amax(1, keepdim=True) > 0).to(lifted)], 1)

    def forward(self, batch: dict, pe: PerceptionEncoder) -> GridObservation:
        """A batch of the episode dataset → the grid inputs; ``pe`` is the paper's encoder (its ViT
        tokens are lifted, its scene vector o_t is broadcast into the posterior). Optional keys:
        ``prev_rgb`` (B, NCAM, 3, H, W), the frame before the first, or ``prev_tokens`` (B, 1, L, D),
        its tokens already computed; ``tokens`` (B, T, L, D), the frames' own (deployment passes them
        on from step to step so that each frame goes through the ViT once)."""
        rgb, route, speed = batch["rgb"], batch["route"], batch["speed"]
        b, t = rgb.shape[:2]
        tokens = batch.get("tokens")
        if tokens is None:
            tokens = pe.frame_tokens(rgb, batch["intrinsics"], batch["extrinsics"])  # (B, T, NCAM·(1+N), D)
        first = tokens[:, :1]
        if batch.get("prev_tokens") is not None:
            first = batch["prev_tokens"]
        elif batch.get("prev_rgb") is not None:
            first = pe.frame_tokens(batch["prev_rgb"][:, None], batch["intrinsics"], batch["extrinsics"])
        prev = torch.cat([first, tokens[:, :-1]], dim=1)
        scene = pe.scene_vector(tokens.flatten(0, 1), prev.flatten(0, 1)).reshape(b, t, -1)
        scene = scene + pe.context(route, speed, batch["ego_motion"], extra=batch.get("extra"),
                                   ego=self.cfg.posterior_ego)
        ncam = rgb.shape[2]
        patches = tokens.reshape(b, t, ncam, -1, tokens.shape[-1])[:, :, :, 1:]  # drop the class token
        parts = [self.lift(rgb, patches, batch["intrinsics"], batch["extrinsics"])]
        if self.range_beams:
            if "range" not in batch:
                raise ValueError(f"the model reads a {self.range_beams}-beam range scan (range_beams) but the batch "
                                 "has none: collect the data with a sensor preset that has the range sensor")
            rng, rate = batch["range"].flatten(0, 1), batch["range_rate"].flatten(0, 1)
            if rng.shape[-1] != self.range_beams:
                raise ValueError(f"range scan has {rng.shape[-1]} beams, the model was built for {self.range_beams}")
            parts.append(self.geometry.range_raster(rng, rate, self.range_max_m))
        else:
            parts.append(rgb.new_zeros(b * t, 3, self.cfg.rows, self.cfg.cols))
        r = route.flatten(0, 1)  # (B·T, 1, Hb, Wb)
        if self.route_pool > 1:
            r = F.avg_pool2d(r, self.route_pool, ceil_mode=True)
        known = torch.ones_like(r)
        uv = self.route_uv.expand(b * t, -1, -1, -1)
        parts.append(F.grid_sample(torch.cat([r, known], 1), uv, align_corners=False))
        parts.append(self.coords.expand(b * t, -1, -1, -1))
        lifted = torch.cat(parts, 1).reshape(b, t, self.out_channels, self.cfg.rows, self.cfg.cols)
        return GridObservation(lifted, scene, batch["ego_motion"], speed, route)


class ConvGaussianHead(nn.Module):
    """Convolutions over a grid → per-cell diagonal Gaussian (mean, std = softplus + min_std)."""

    def __init__(self, cin: int, hidden: int, cout: int, min_std: float, context_dim: int = 0,
                 init_std: float | None = None) -> None:
        super().__init__()
        self.inp = nn.Conv2d(cin, hidden, 3, padding=1)
        self.context = nn.Linear(context_dim, hidden) if context_dim else None
        self.body = nn.Sequential(
            _norm(hidden), nn.SiLU(), nn.Conv2d(hidden, hidden, 3, padding=2, dilation=2),
            _norm(hidden), nn.SiLU(), nn.Conv2d(hidden, hidden, 3, padding=1),
            _norm(hidden), nn.SiLU(),
        )
        self.out = nn.Conv2d(hidden, 2 * cout, 3, padding=1)
        self.min_std = min_std
        if init_std is not None:
            x = torch.tensor(init_std - min_std)
            with torch.no_grad():
                self.out.bias[cout:] = x + torch.log(-torch.expm1(-x))

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> Gaussian:
        y = self.inp(x)
        if self.context is not None:
            y = y + self.context(context)[:, :, None, None]
        mean, raw = self.out(self.body(y)).chunk(2, dim=1)
        return Gaussian(flat(mean), flat(F.softplus(raw) + self.min_std))


RATE_UNIT = 5.0  # m/s: the scan head's range-rate error is measured in these units


class ScanHead(nn.Module):
    """s_t (N, Cs·Gh·Gw) → the range scan's planes per cell (``GridGeometry.range_raster``): logits of
    a return and of free space, and the returns' range rate in ``RATE_UNIT``. Two convolutions, so
    each cell's reading comes from its own and its neighbours' state."""

    def __init__(self, cfg: GridConfig, hidden: int = 32) -> None:
        super().__init__()
        self.cfg = cfg
        self.net = nn.Sequential(nn.Conv2d(cfg.state_channels, hidden, 3, padding=1), nn.SiLU(),
                                 nn.Conv2d(hidden, 3, 1))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.net(unflat(s, self.cfg.state_channels, self.cfg))

    def loss(self, s: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Mean over cells of the return's and the free space's binary cross-entropy, plus the L1
        of the range rate over the cells with a return; ``target`` (N, 3, Gh, Gw) the raster."""
        y = self(s)
        hit = target[:, 0]
        bce = F.binary_cross_entropy_with_logits(y[:, :2], target[:, :2])
        rate = target[:, 2] * (RATE_PLANE_UNIT / RATE_UNIT)
        l1 = (hit * (y[:, 2] - rate).abs()).sum() / hit.sum().clamp_min(1.0)
        return 2.0 * bce + l1  # two planes' mean: the sum of their per-cell entropies

    def decode(self, s: torch.Tensor) -> torch.Tensor:
        """(N, 3, Gh, Gw): p(return), p(free space), range rate [m/s]."""
        y = self(s)
        return torch.cat([torch.sigmoid(y[:, :2]), y[:, 2:] * RATE_UNIT], 1)


LANE_M = 4.0  # the corridors' width and spacing: highway-env's lane width
LEAD_FEATURES = 9  # (distance, range rate, probability) × (left lane, own lane, right lane)


@functools.lru_cache(maxsize=8)
def _cell_centres(cfg: GridConfig) -> torch.Tensor:
    """The grid's cell centres, built once per layout: the readout runs at every policy step."""
    return GridGeometry(cfg).centres


def lead_readout(planes: torch.Tensor, cfg: GridConfig) -> torch.Tensor:
    """The nearest return ahead in three corridors along the ego's heading, from scan planes
    (N, 3, Gh, Gw) = p(return), p(free), range rate [m/s] (``ScanHead.decode``) → (N, 9).

    The corridors are a lane wide, centred on the ego and a lane to each side. A row of a corridor
    holds a return with q = 1 − ∏(1 − p)^w over its cells, w the cell's share of the corridor's
    width; the first return, nearest row first, has
    f_r = q_r ∏_{r' nearer} (1 − q_r'). Per corridor: E[distance] / ahead_m (ahead_m where nothing
    returns), the first return's range rate / ``RATE_UNIT`` (0 where nothing returns), Σ f_r.
    Differentiable, so a policy reading it trains the scan head's reading of the state as well."""
    centres = _cell_centres(cfg).to(planes)  # (Gh, Gw, 2)
    ahead = centres[:, 0, 0] > 0  # rows in front of the ego's centre
    x = centres[ahead, 0, 0].flip(0)  # (A,) nearest first
    p = planes[:, 0][:, ahead].flip(1).clamp(0.0, 1.0)  # (N, A, Gw)
    rate = planes[:, 2][:, ahead].flip(1)
    out = []
    for side in (LANE_M, 0.0, -LANE_M):  # y is positive to the left
        y = centres[0, :, 1]  # (Gw,) each column's share of the corridor [side ± LANE_M / 2]
        m = ((torch.minimum(y + cfg.cell_m / 2, y.new_tensor(side + LANE_M / 2))
              - torch.maximum(y - cfg.cell_m / 2, y.new_tensor(side - LANE_M / 2))) / cfg.cell_m).clamp(0.0, 1.0)
        miss = torch.exp((torch.log1p(-p.clamp(max=1 - 1e-6)) * m).sum(-1))  # (N, A): ∏ (1 − p)
        q = 1.0 - miss
        before = torch.cumprod(torch.cat([torch.ones_like(miss[:, :1]), miss[:, :-1]], 1), 1)
        first = q * before  # (N, A)
        found = first.sum(1)
        row_rate = (p * rate * m).sum(-1) / (p * m).sum(-1).clamp_min(1e-6)
        dist = (first * x).sum(1) + (1.0 - found) * cfg.ahead_m
        out += [dist / cfg.ahead_m, (first * row_rate).sum(1) / RATE_UNIT, found]
    return torch.stack(out, dim=1)


class ConvGRU(nn.Module):
    """DreamerV3's GRU cell with convolutions: one 3×3 conv over [x, h] to 3C, GroupNorm,
    update-gate bias −1, the reset gate scales the candidate."""

    def __init__(self, input_channels: int, hidden_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(input_channels + hidden_channels, 3 * hidden_channels, 3, padding=1, bias=False)
        self.norm = nn.GroupNorm(3, 3 * hidden_channels)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        reset, cand, update = self.norm(self.conv(torch.cat([x, h], 1))).chunk(3, dim=1)
        cand = torch.tanh(torch.sigmoid(reset) * cand)
        update = torch.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * h


class GridRSSM(nn.Module):
    """History, posterior and prior over the grid. Inputs and outputs are flat (N, C·Gh·Gw)."""

    def __init__(self, cfg: GridConfig, obs_channels: int, scene_dim: int, min_std: float,
                 init_std: float | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.geometry = GridGeometry(cfg)
        cs, ch, hid = cfg.state_channels, cfg.history_channels, cfg.hidden_channels
        ego = 3 if cfg.posterior_ego else 0  # a*_{t-1} and v_t, broadcast
        self.posterior_head = ConvGaussianHead(obs_channels + ch + ego, hid, cs, min_std, scene_dim, init_std)
        self.prior_head = ConvGaussianHead(ch + 3 + 2, hid, cs, min_std, 0, init_std)
        self.gru = ConvGRU(cs, ch)
        self.register_buffer("coords", self.geometry.coordinates()[None], persistent=False)

    def _broadcast(self, action: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        """(N, 2), (N, 1) → (N, 3, Gh, Gw) constant planes."""
        c = self.cfg
        return torch.cat([action, speed / SPEED_SCALE], -1)[:, :, None, None].expand(-1, -1, c.rows, c.cols)

    def warp(self, h: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
        """Flat history (N, Ch·G) moved into the next ego frame by ``motion`` (N, 3)."""
        return flat(self.geometry.warp(unflat(h, self.cfg.history_channels, self.cfg), motion))

    def history(self, h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """H_t = ConvGRU(H̃_t, s_t): both flat, H̃_t already in frame t."""
        c = self.cfg
        return flat(self.gru(unflat(s, c.state_channels, c), unflat(h, c.history_channels, c)))

    def posterior(self, obs: GridObservation, h: torch.Tensor, action: torch.Tensor) -> Gaussian:
        """q(s_t | L_t, H̃_t, a*_{t-1}, v_t, o_t) (without ``grid.posterior_ego``: q(s_t | L_t, H̃_t,
        o_t), and ``action`` is not read); ``obs`` one time step (N, ...)."""
        c = self.cfg
        parts = [obs.lifted, unflat(h, c.history_channels, c)]
        if c.posterior_ego:
            parts.append(self._broadcast(action, obs.speed))
        return self.posterior_head(torch.cat(parts, 1), obs.scene)

    def prior(self, h: torch.Tensor, action: torch.Tensor, speed: torch.Tensor, frozen: bool = False) -> Gaussian:
        """p(s_t | H̄_t, a_{t-1}, v_t): H̄_t already moved by the bicycle of a_{t-1}. ``frozen``:
        the prior's weights get no gradient from this call; its inputs still do."""
        c = self.cfg
        hh = unflat(h, c.history_channels, c)
        x = torch.cat([hh, self._broadcast(action, speed), self.coords.expand(hh.shape[0], -1, -1, -1)], 1)
        return _call(self.prior_head, frozen, x)


class RouteEmbedding(nn.Module):
    """Route raster (N, 1, Hb, Wb) → (N, D): a 4-pixel patch convolution (it keeps the route's
    position inside a patch, which pooling into cells loses), a strided one, a linear layer."""

    def __init__(self, bev_size: int, dim: int = 64) -> None:
        super().__init__()
        side = -(-bev_size // 8)
        self.net = nn.Sequential(
            nn.Conv2d(1, 8, 4, stride=4), nn.SiLU(), nn.Conv2d(8, 16, 3, stride=2, padding=1), nn.SiLU(),
            nn.Flatten(), nn.Linear(16 * side * side, dim), nn.SiLU(),
        )
        self.dim = dim

    def forward(self, route: torch.Tensor) -> torch.Tensor:
        return self.net(route)


class GridPolicy(nn.Module):
    """(s_t, H̃_t) grids → two strided convolutions → with the speed (and with ``policy_route``
    the route raster's embedding), an MLP → tanh action."""

    def __init__(self, cfg: GridConfig, hidden_dim: int, layers: int, bev_size: int = 0) -> None:
        super().__init__()
        self.cfg = cfg
        pc = cfg.policy_channels
        self.convs = nn.Sequential(
            nn.Conv2d(cfg.state_channels + cfg.history_channels, pc, 3, stride=2, padding=1), nn.SiLU(),
            nn.Conv2d(pc, pc, 3, stride=2, padding=1), nn.SiLU(),
        )
        cells = ((cfg.rows + 3) // 4) * ((cfg.cols + 3) // 4)
        self.route = RouteEmbedding(bev_size) if cfg.policy_route else None
        extra = (self.route.dim if self.route is not None else 0) + (LEAD_FEATURES if cfg.policy_lead else 0)
        self.mlp = relu_mlp([pc * cells + 1 + extra] + [hidden_dim] * (layers - 1) + [2])

    def forward(self, s: torch.Tensor, h: torch.Tensor, speed: torch.Tensor,
                route: torch.Tensor | None = None, lead: torch.Tensor | None = None) -> torch.Tensor:
        """``lead`` (B, 9): ``lead_readout`` of s_t's scan planes, with ``grid.policy_lead``."""
        c = self.cfg
        x = torch.cat([unflat(s, c.state_channels, c), unflat(h, c.history_channels, c)], 1)
        parts = [self.convs(x).flatten(1), speed / SPEED_SCALE]
        if self.route is not None:
            if route is None:
                raise ValueError("this grid policy reads the route raster (grid.policy_route): pass the route "
                                 "(B, 1, Hb, Wb); LatentState.route carries it (observe's final state, imagine)")
            parts.append(self.route(route))
        if c.policy_lead:
            if lead is None:
                raise ValueError("this grid policy reads the lead readout (grid.policy_lead): pass "
                                 "lead_readout(scan planes of s) (B, 9); WorldModel.policy_action does")
            parts.append(lead)
        return torch.tanh(self.mlp(torch.cat(parts, -1)))


def grid_layout(cfg: GridConfig, bev_size: int, bev_resolution: float, bev_ego_row: float,
                cameras: list) -> dict:
    """The grid's geometry as a decoder needs it (``DecoderSpec.grid``): plain JSON numbers."""
    return {
        "cell_m": cfg.cell_m, "ahead_m": cfg.ahead_m, "behind_m": cfg.behind_m, "side_m": cfg.side_m,
        "state_channels": cfg.state_channels, "history_channels": cfg.history_channels,
        "bev_resolution": bev_resolution, "bev_ego_row": bev_ego_row, "cameras": cameras,
    }


__all__ = [
    "ConvGRU",
    "GridEncoder",
    "GridObservation",
    "GridPolicy",
    "GridRSSM",
    "RouteEmbedding",
    "bev_points",
    "flat",
    "grid_layout",
    "lead_readout",
    "unflat",
]
