"""The whole system of Popov et al. 2024 (Fig. 2): encoder → history → posterior/prior →
policy → decoders, trained jointly with the ELBO (Eq. 1–2), and its BC ablation.

Training step t of a T-frame episode (``observe``):
  p_t = prior(H_{t-1}, a_{t-1})          a_{t-1} = the policy's previous action   (wm only)
  q_t = posterior(o_t, H_{t-1}, a*_{t-1}) a*_{t-1} = the expert's previous action
  s_t = sample of p_t with probability p (rollout switching), else a sample of q_t
        (bc: the posterior mean, no prior)
  a_t = π(s_t [, H_{t-1}]),  z_t = [s_t, H_{t-1}] → decoders,  H_t = GRU(H_{t-1}, s_t)

Loss (``loss``): L2 RGB + CE BEV (the decoder's) + L1 action + balanced KL(q ‖ p)
(0.5 on the prior's side, 0.01 on the posterior's — see LossConfig; free nats on the
posterior's side only); every
term is a mean over batch and time (a sum over time divided by T).

Deployment (``act``): encoder → history → posterior → policy; the prior is not run.
Imagination (``imagine``): prior rollouts under given actions or the policy.
"""

from __future__ import annotations

import types
import typing
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import Callable

import torch
from torch import nn

from wmgen.decoders.base import DecodedFrames, DecoderSpec, accepts
from wmgen.decoders.registry import build_decoder
from wmgen.model.encoder import EncoderConfig, PerceptionEncoder
from wmgen.model.grid import GridConfig, bicycle, planar_motion
from wmgen.model.policy import DrivingPolicy, PolicyConfig
from wmgen.model.rssm import RSSM, Gaussian, RSSMConfig, gaussian_kl

MODES = ("wm", "bc")
LATENTS = ("vector", "bev")


@dataclass(frozen=True)
class LossConfig:
    """Weights of the negated ELBO's terms and of the gradient paths through the KL.

    The reconstruction terms are per-pixel means; the KL is in nats summed over the state (the
    grid layout: summed over a cell's channels, averaged over cells). The measurements behind
    each preset's values are in docs/results.md and docs/scene-grid.md.
    """

    action_weight: float = 1.0  # L1 action (a Laplace likelihood)
    # relative weight of the L1 on frames where the expert brakes (acceleration < -0.1): the
    # expert brakes on about one frame in eight, and an L1 fit tends to the median there; 1 = the paper
    brake_weight: float = 1.0
    kl_weight: float = 1.0
    # weight of the range-scan planes decoded from s_t (grid layout with ``grid.scan_head``): binary
    # cross-entropy of a return and of free space per cell, L1 of the range rate in 5 m/s units
    scan_weight: float = 1.0
    kl_dyn: float = 0.5  # weight of KL(sg(q) ‖ p): trains the prior (and, through a_{t-1}, the policy)
    kl_rep: float = 0.01  # weight of KL(q ‖ sg(p)): regularises the posterior
    free_nats: float = 1.0  # the posterior's KL(q ‖ sg(p)) below this per step is not penalised
    # the same floor on the dynamics side; 0 keeps the KL's gradient to the prior (and through
    # a_{t-1} to the policy) at every step
    free_nats_dyn: float = 0.0
    # scale of the KL's gradient into the policy through a_{t-1}: 1 = the paper (the KL trains the
    # policy), 0 = the world model is an auxiliary task of the shared encoder and history
    policy_kl_grad: float = 1.0
    # scale of the KL's gradient into H_{t-1} and through it into the GRU, earlier samples and the
    # encoder: 1 = the paper, 0 = the representation learns from reconstruction and action only
    history_kl_grad: float = 1.0
    # weight of KL(sg(q_t) ‖ p(sg(H_t-1), a_t-1)) with the action *applied* in the data: trains the
    # prior as a dynamics model of what happened (useful on pushed or noised data, where applied
    # and expert actions differ); with it, the policy-side KL no longer trains the prior. 0 = the paper
    kl_applied: float = 0.0
    # reconstruct only this many random frames of each episode (an unbiased estimate of the
    # per-frame mean; the decoder dominates the cost); None = every frame, as in the paper
    decode_frames: int | None = None
    # Imagined pushes (not in the paper): from a random frame t0 the frozen world model imagines
    # the policy's drive after a steering push, and KL(sg(q_{t0+k}) ‖ p_k) over the next frames
    # pulls it back to the demonstration; only the policy learns from it. 0 = off (the paper).
    recover_weight: float = 0.0
    recover_horizon: int = 8  # frames imagined from t0: the push's, then the policy's to correct it
    recover_push: float = 30.0 / 45.0  # steering action of the push (30°)
    recover_push_frames: int = 3

    def __post_init__(self) -> None:
        if self.free_nats < 0 or self.free_nats_dyn < 0:
            raise ValueError(f"loss.free_nats/free_nats_dyn must be >= 0, got {self.free_nats}/{self.free_nats_dyn}")
        if self.kl_applied < 0:
            raise ValueError(f"loss.kl_applied must be >= 0, got {self.kl_applied}")
        if self.scan_weight < 0:
            raise ValueError(f"loss.scan_weight must be >= 0, got {self.scan_weight}")
        if not self.brake_weight > 0:
            raise ValueError(f"loss.brake_weight must be > 0, got {self.brake_weight}")
        for name in ("policy_kl_grad", "history_kl_grad"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"loss.{name} must be in [0, 1], got {getattr(self, name)}")
        if self.recover_weight < 0:
            raise ValueError(f"loss.recover_weight must be >= 0, got {self.recover_weight}")
        if self.recover_horizon < 1 or self.recover_push_frames < 1:
            raise ValueError(
                f"loss.recover_horizon and loss.recover_push_frames must be >= 1, got "
                f"{self.recover_horizon}/{self.recover_push_frames}"
            )
        if not 0.0 <= self.recover_push <= 1.0:
            raise ValueError(f"loss.recover_push must be a steering action in [0, 1], got {self.recover_push}")
        if self.decode_frames is not None and self.decode_frames < 1:
            raise ValueError(f"loss.decode_frames must be >= 1 or None, got {self.decode_frames}")


@dataclass(frozen=True)
class WorldModelConfig:
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    rssm: RSSMConfig = field(default_factory=RSSMConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    mode: str = "wm"  # "wm": world model + KL; "bc": the paper's ablation
    # "vector": the paper's flat state s_t, H_t; "bev": an ego-centred grid of cells that the
    # cameras and the range scan are lifted into and the ego's motion warps (wmgen.model.grid_rssm)
    latent: str = "vector"
    grid: GridConfig = field(default_factory=GridConfig)  # the grid's extent and widths (latent "bev")
    switch_prob: float = 0.15  # p of continuing from the prior sample (MILE: 0.15)
    decoder: str = "stylegan"  # the jointly trained decoder
    decoder_config: dict = field(default_factory=dict)
    # sensor geometry the model is built for (from the dataset manifest)
    num_cameras: int = 1
    image_size: int = 64
    bev_size: int = 64
    bev_classes: int = 5
    bev_resolution: float = 0.5  # m per BEV pixel
    bev_ego_row: float = 0.75  # the ego's row in the BEV as a fraction of its height
    # per camera {"intrinsics": 3x3, "extrinsics": 4x4 camera-to-ego}: the grid decoders' ground lookup
    cameras: list = field(default_factory=list)
    range_beams: int = 0  # beams of the dataset's 360° range scan (0 = none); only the grid layout reads it
    range_max_m: float = 100.0

    def __post_init__(self) -> None:
        check_field_types(self, "model")
        if self.mode not in MODES:
            raise ValueError(f"model.mode must be one of {MODES}, got {self.mode!r}")
        if self.latent not in LATENTS:
            raise ValueError(f"model.latent must be one of {LATENTS}, got {self.latent!r}")
        if not 0.0 <= self.switch_prob <= 1.0:
            raise ValueError(f"model.switch_prob must be in [0, 1], got {self.switch_prob}")
        if self.latent == "bev" and self.grid.scan_head and self.range_beams == 0:
            raise ValueError("grid.scan_head decodes the range scan, and this model has none (range_beams = 0): "
                             "collect the data with a sensor preset that records the range sensor, or drop "
                             "grid.scan_head")
        if self.latent == "bev" and self.loss.recover_weight > 0:
            raise ValueError("loss.recover_weight > 0 (imagined pushes) needs model.latent = \"vector\"")

    @property
    def latent_dim(self) -> int:
        """L: the flat size of [s_t, H_t-1] (for the grid, channels × cells)."""
        if self.latent == "bev":
            g = self.grid
            return (g.state_channels + g.history_channels) * g.cells
        return self.rssm.state_dim + self.rssm.history_dim

    @property
    def state_dim(self) -> int:
        return self.grid.state_channels * self.grid.cells if self.latent == "bev" else self.rssm.state_dim

    @property
    def history_dim(self) -> int:
        return self.grid.history_channels * self.grid.cells if self.latent == "bev" else self.rssm.history_dim

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "WorldModelConfig":
        """Rebuild from ``to_dict`` output. Every field must be there with its type (ints are
        taken for floats), except those in ``OPTIONAL_FIELDS``; unknown, missing and wrongly
        typed fields are a ValueError naming the field."""
        return _from_dict(cls, d, "model")


OPTIONAL_FIELDS = frozenset({
    "encoder.scene_queries", "rssm.init_std", "loss.policy_kl_grad", "loss.history_kl_grad",
    "loss.kl_applied", "loss.recover_weight", "loss.recover_horizon", "loss.recover_push",
    "loss.recover_push_frames", "latent", "grid", "bev_resolution", "bev_ego_row", "cameras",
    "range_beams", "range_max_m", "grid.policy_route", "grid.posterior_ego", "loss.brake_weight",
    "grid.scan_head", "loss.scan_weight", "grid.policy_lead",
})
"""Fields added after the first checkpoints were written: when a config.json lacks one, its
default reproduces what that older wmgen did. Any other missing field is an error."""
_NON_NEGATIVE_INTS = frozenset({"extra_dim", "range_beams"})  # every other int field of the model is a size >= 1


def _type_name(hint) -> str:
    args = typing.get_args(hint)
    if args:
        return " or ".join(_type_name(a) for a in args)
    return "null" if hint is type(None) else getattr(hint, "__name__", str(hint))


def _coerce(value, hint):
    """``value`` as a value of ``hint`` (an int is taken for a float), or raise TypeError."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        for a in args:
            try:
                return _coerce(value, a)
            except TypeError:
                pass
        raise TypeError
    if hint is type(None):
        if value is None:
            return None
        raise TypeError
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif hint is float:
        if isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        ok = isinstance(value, float)
    elif hint in (str, dict, list, tuple) or typing.get_origin(hint) in (dict, list, tuple):
        base = typing.get_origin(hint) or hint
        ok = isinstance(value, (list, tuple) if base in (list, tuple) else base)
    elif is_dataclass(hint):
        ok = isinstance(value, hint)
    else:
        return value  # an annotation this check does not know: left to the field's own checks
    if not ok:
        raise TypeError
    return value


def check_field_value(where: str, value, hint):
    """``value`` checked against a config field's annotation ``hint``; ValueError naming ``where``."""
    try:
        return _coerce(value, hint)
    except TypeError:
        nested = " (give its fields one by one, e.g. KEY.FIELD=VALUE)" if is_dataclass(hint) else ""
        raise ValueError(f"{where}: expected {_type_name(hint)}, got {value!r} "
                         f"({type(value).__name__}){nested}") from None


def check_field_types(cfg, where: str) -> None:
    """Every field of config dataclass ``cfg`` and its nested configs has its annotated type, and
    every int size is >= 1 (``extra_dim`` >= 0); a ValueError names the first that is not."""
    hints = typing.get_type_hints(type(cfg))
    for f in fields(cfg):
        value, key = getattr(cfg, f.name), f"{where}.{f.name}"
        check_field_value(key, value, hints[f.name])
        if is_dataclass(value):
            check_field_types(value, key)
        _check_size(key, value)


def _check_size(key: str, value) -> None:
    if isinstance(value, int) and not isinstance(value, bool):
        low = 0 if key.rpartition(".")[2] in _NON_NEGATIVE_INTS else 1
        if value < low:
            raise ValueError(f"{key} must be >= {low}, got {value}")


def check_override_types(cfg, overrides: dict) -> dict:
    """``overrides`` (dotted keys, as ``apply_overrides`` takes them) checked against the field
    types of ``cfg``; returns them with ints taken for floats converted. Keys inside a dict field
    (``decoder_config.*``) and unknown keys are left to ``apply_overrides``."""
    out = {}
    for key, value in overrides.items():
        node, parts = cfg, key.split(".")
        for i, part in enumerate(parts):
            if not is_dataclass(node) or part not in {f.name for f in fields(node)}:
                break
            hint = typing.get_type_hints(type(node))[part]
            if i == len(parts) - 1:
                value = check_field_value(f"model override {key}={value!r}", value, hint)
                _check_size(f"model override {key}", value)
            node = getattr(node, part)
        out[key] = value
    return out


def _from_dict(cls, d, where: str):
    if not isinstance(d, dict):
        raise ValueError(f"field {where}: expected an object of {cls.__name__} fields, got {d!r}")
    names = [f.name for f in fields(cls)]
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ValueError(f"field {where}.{unknown[0]} is unknown (the fields are {', '.join(names)}); "
                         "the config was written by another wmgen version")
    hints = typing.get_type_hints(cls)
    kw = {}
    for name in names:
        key = f"{where}.{name}"
        if name not in d:
            if key.partition(".")[2] in OPTIONAL_FIELDS:
                continue
            raise ValueError(f"field {key} is missing; the file is damaged or hand-edited: restore it")
        hint = hints[name]
        kw[name] = _from_dict(hint, d[name], key) if is_dataclass(hint) else check_field_value(
            f"field {key}", d[name], hint)
        _check_size(f"field {key}", kw[name])
    return cls(**kw)


@dataclass
class LatentState:
    """What carries over between steps: H_t, s_t, the last action a_t (B, ·), and for the grid
    layout the ego's speed v_t (B, 1), which the bicycle model needs to move the grid."""

    history: torch.Tensor  # (B, Hd)
    state: torch.Tensor  # (B, S)
    action: torch.Tensor  # (B, 2)
    speed: torch.Tensor | None = None  # (B, 1) m/s
    # deployment of the grid layout: the last frame's ViT tokens (B, 1, L, D), the next step's
    # motion cue, so that each frame goes through the featurizer once
    frame_tokens: torch.Tensor | None = None
    # a grid policy with ``policy_route``: the route raster (B, 1, Hb, Wb) in the current ego frame
    # (observed, or the last observed one moved with the imagined ego)
    route: torch.Tensor | None = None

    def detach(self) -> "LatentState":
        speed = None if self.speed is None else self.speed.detach()
        route = None if self.route is None else self.route.detach()
        return LatentState(self.history.detach(), self.state.detach(), self.action.detach(), speed, route=route)

    def index(self, i) -> "LatentState":
        def pick(x):
            return None if x is None else x[i]

        return LatentState(self.history[i], self.state[i], self.action[i], pick(self.speed),
                           pick(self.frame_tokens), pick(self.route))


@dataclass
class Rollout:
    """A latent sequence (B, T, ·) from ``observe`` or ``imagine``."""

    states: torch.Tensor  # s_t (B, T, S)
    histories: torch.Tensor  # H_{t-1} (B, T, Hd): the history each step was conditioned on
    actions: torch.Tensor  # policy (or commanded) action a_t (B, T, 2)
    prior: Gaussian | None  # p_t, (B, T, S) each; None in bc mode
    posterior: Gaussian | None  # q_t; None in imagination
    final: LatentState
    # p(s_t | sg(H_t-1), applied a_t-1), only when training with loss.kl_applied > 0
    prior_applied: Gaussian | None = None
    speeds: torch.Tensor | None = None  # v_t (B, T, 1), grid layout: observed, or integrated in imagination
    routes: torch.Tensor | None = None  # the route raster each step's policy read (B, T, 1, Hb, Wb), grid layout

    @property
    def latents(self) -> torch.Tensor:
        """z_t = [s_t, H_{t-1}] (B, T, S + Hd): the decoders' input."""
        return torch.cat([self.states, self.histories], dim=-1)


BRAKING = -0.1
"""An expert acceleration below this is a braking frame (``loss.brake_weight``)."""
PUSHED_STEER = 0.25
"""A frame whose applied steering is this far from the expert's was pushed: a disturbance (20-45°
= 0.44-1.0 in action units), not DART noise (σ a few hundredths)."""


def pushed_transitions(batch: dict) -> torch.Tensor:
    """(B, T) bool: whether frame t was reached by a pushed a_{t-1} (applied steering more than
    ``PUSHED_STEER`` from the expert's); frame 0 has no action before it in the window."""
    applied = batch.get("applied_action", batch["action"])
    pushed = (applied - batch["action"])[:, :-1, 0].abs() > PUSHED_STEER
    return torch.cat([torch.zeros_like(pushed[:, :1]), pushed], 1)


def _scale_grad(x: torch.Tensor, k: float) -> torch.Tensor:
    """x with its gradient scaled by k (the value is unchanged)."""
    if k == 1.0 or not x.requires_grad:
        return x
    return x.detach() if k == 0.0 else x.detach() + k * (x - x.detach())


def _need_speed(speed: torch.Tensor | None) -> torch.Tensor:
    if speed is None:
        raise ValueError("the grid layout moves the state by the ego's speed: give the LatentState its speed "
                         "(B, 1) m/s (observe's final state and imagine's carry it)")
    return speed


def _stack(gs: list[Gaussian]) -> Gaussian:
    return Gaussian(torch.stack([g.mean for g in gs], 1), torch.stack([g.std for g in gs], 1))


class WorldModel(nn.Module):
    def __init__(self, cfg: WorldModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = PerceptionEncoder(cfg.encoder, route_size=cfg.bev_size)
        if cfg.latent == "bev" and len(cfg.cameras) != cfg.num_cameras:
            raise ValueError(
                f"model.cameras has {len(cfg.cameras)} entries for {cfg.num_cameras} cameras: the grid layout "
                "needs each camera's intrinsics and extrinsics (build the config with model_preset(name, sensors))"
            )
        if cfg.latent == "bev":
            from wmgen.model.grid_rssm import GridEncoder, GridPolicy, GridRSSM, ScanHead

            self.grid_encoder = GridEncoder(
                cfg.encoder, cfg.grid, cfg.image_size, cfg.bev_size, cfg.bev_resolution, cfg.bev_ego_row,
                cfg.range_beams, cfg.range_max_m,
            )
            self.rssm = GridRSSM(cfg.grid, self.grid_encoder.out_channels, cfg.encoder.obs_dim,
                                 cfg.rssm.min_std, cfg.rssm.init_std)
            self.policy = GridPolicy(cfg.grid, cfg.policy.hidden_dim, cfg.policy.layers, cfg.bev_size)
            self.scan_head = ScanHead(cfg.grid) if cfg.grid.scan_head else None
            if cfg.grid.policy_route:
                from wmgen.model.grid import GridGeometry, raster_grid

                self.route_geometry = GridGeometry(raster_grid(cfg.bev_size, cfg.bev_resolution, cfg.bev_ego_row))
        else:
            self.rssm = RSSM(cfg.rssm, obs_dim=cfg.encoder.obs_dim)
            self.policy = DrivingPolicy(cfg.policy, cfg.rssm.state_dim, cfg.rssm.history_dim)
            self.scan_head = None
        self.decoder = build_decoder(cfg.decoder, self.decoder_spec(), cfg.decoder_config)

    @property
    def grid(self) -> bool:
        return self.cfg.latent == "bev"

    def decoder_spec(self) -> DecoderSpec:
        """What a decoder of this model's latents must take and produce."""
        c = self.cfg
        layout = None
        if self.grid:
            from wmgen.model.grid_rssm import grid_layout

            layout = grid_layout(c.grid, c.bev_size, c.bev_resolution, c.bev_ego_row, c.cameras)
        return DecoderSpec(
            latent_dim=c.latent_dim, num_cameras=c.num_cameras, image_height=c.image_size,
            image_width=c.image_size, bev_size=c.bev_size, bev_classes=c.bev_classes,
            layout=c.latent, grid=layout,
        )

    # ------------------------------------------------------------------ state

    def initial(self, batch_size: int, device: torch.device | str = "cpu") -> LatentState:
        c = self.cfg
        return LatentState(
            history=torch.zeros(batch_size, c.history_dim, device=device),
            state=torch.zeros(batch_size, c.state_dim, device=device),
            action=torch.zeros(batch_size, 2, device=device),
        )

    def _act(self, s: torch.Tensor, h_prev: torch.Tensor) -> torch.Tensor:
        return self.policy(s, h_prev)

    def _to_prior(self, a: torch.Tensor) -> torch.Tensor:
        """The policy's action as the next prior's input, its gradient scaled by
        ``loss.policy_kl_grad`` (the value is unchanged)."""
        return _scale_grad(a, self.cfg.loss.policy_kl_grad)

    # ------------------------------------------------------------------ one step, both layouts
    # The viewer and the fidelity forks step the model by hand; these name the step in either
    # layout. ``h_cond`` is the history a step is conditioned on (``Rollout.histories``): for the
    # grid, H_{t-1} already moved into frame t.

    def policy_action(self, s: torch.Tensor, h_cond: torch.Tensor, speed: torch.Tensor | None = None,
                      route: torch.Tensor | None = None) -> torch.Tensor:
        """a_t = π(s_t, H_{t-1}) (the grid's policy also reads the speed (B, 1), with
        ``grid.policy_route`` the route raster (B, 1, Hb, Wb), and with ``grid.policy_lead`` the
        nearest return ahead per lane that the scan head reads from s_t)."""
        if self.grid:
            lead = None
            if self.cfg.grid.policy_lead:
                from wmgen.model.grid_rssm import lead_readout

                lead = lead_readout(self.scan_head.decode(s), self.cfg.grid)
            return self.policy(s, h_cond, _need_speed(speed), route, lead)
        return self.policy(s, h_cond)

    def route_step(self, route: torch.Tensor | None, action: torch.Tensor, speed: torch.Tensor | None
                   ) -> torch.Tensor | None:
        """The route raster of step t moved into the ego frame of step t+1 by the kinematic bicycle
        of a_t at v_t (what ``prior_step`` does to the history); unchanged where no policy reads it."""
        if route is None or not (self.grid and self.cfg.grid.policy_route):
            return route
        motion, _ = bicycle(action, _need_speed(speed))
        return self.route_geometry.warp(route, motion)

    def history_step(self, h_cond: torch.Tensor, s: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """H_t from the history step t was conditioned on, s_t and a_t."""
        if self.grid:
            return self.rssm.history(h_cond, s)
        return self.rssm.history(h_cond, s, action)

    def prior_step(self, h: torch.Tensor, action: torch.Tensor, speed: torch.Tensor | None = None
                   ) -> tuple[Gaussian, torch.Tensor, torch.Tensor | None]:
        """p(s_{t+1} | H_t, a_t) and the history and speed step t+1 is conditioned on (the grid:
        H_t moved by the kinematic bicycle of a_t at speed v_t (B, 1))."""
        if self.grid:
            motion, v = bicycle(action, _need_speed(speed))
            h_cond = self.rssm.warp(h, motion)
            return self.rssm.prior(h_cond, action, v), h_cond, v
        return self.rssm.prior(h, action), h, speed

    def posterior_step(self, obs, h_cond: torch.Tensor, action: torch.Tensor) -> Gaussian:
        """q(s_t | o_t, H_{t-1}, a_{t-1}) for one step of ``encode``'s output (``obs[:, t]``)."""
        return self.rssm.posterior(obs, h_cond, action)

    # ------------------------------------------------------------------ training-time filtering

    def encode(self, batch: dict):
        """o (B, T, obs_dim) from a batch of the episode dataset; the grid layout: a
        ``GridObservation`` (lifted inputs, scene vector, ego-motion, speed; indexable like o)."""
        if self.grid:
            return self.grid_encoder(batch, self.encoder)
        return self.encoder(
            batch["rgb"], batch["route"], batch["speed"], batch["ego_motion"],
            batch["intrinsics"], batch["extrinsics"], extra=batch.get("extra"),
        )

    def observe(
        self, obs: torch.Tensor, actions: torch.Tensor, state: LatentState | None = None,
        generator: torch.Generator | None = None, switch_prob: float | None = None, sample: bool = True,
    ) -> Rollout:
        """Posterior filtering over o (B, T, O) with the actions the data's frames followed
        (B, T, 2): the applied ones, which are the expert's except where a disturbance or
        action noise changed them.

        ``sample=False`` follows the posterior means without switching (deterministic:
        inspection, decoding, reports).
        """
        if self.grid:
            return self._observe_grid(obs, actions, state, generator, switch_prob, sample)
        b, t_len = obs.shape[:2]
        bc = self.cfg.mode == "bc"
        p_switch = (self.cfg.switch_prob if switch_prob is None else switch_prob) if sample else 0.0
        applied_kl = not bc and self.cfg.loss.kl_applied > 0
        state = state or self.initial(b, obs.device)
        h, a_policy = state.history, state.action
        a_applied = state.action  # a_{t-1} as applied; the episode's first step has none before it
        states, hists, acts, priors, posts, priors_applied = [], [], [], [], [], []
        for t in range(t_len):
            post = self.rssm.posterior(obs[:, t], h, a_applied)
            if bc:
                s = post.mean
            else:
                # with kl_applied the policy-side KL reaches the policy (and H_t-1) but not the prior's weights
                prior = self.rssm.prior(_scale_grad(h, self.cfg.loss.history_kl_grad), a_policy, frozen=applied_kl)
                priors.append(prior)
                if applied_kl:
                    priors_applied.append(self.rssm.prior(h.detach(), a_applied))
                s = post.rsample(generator) if sample else post.mean
                if p_switch > 0 and t > 0:
                    use_prior = torch.rand(b, 1, generator=generator, device=obs.device) < p_switch
                    s = torch.where(use_prior, prior.rsample(generator), s)
            a = self._act(s, h)
            states.append(s)
            hists.append(h)
            acts.append(a)
            posts.append(post)
            h = self.rssm.history(h, s, a)
            a_policy, a_applied = self._to_prior(a), actions[:, t]
        return Rollout(
            states=torch.stack(states, 1), histories=torch.stack(hists, 1), actions=torch.stack(acts, 1),
            prior=_stack(priors) if priors else None, posterior=_stack(posts),
            final=LatentState(h, states[-1], a_policy),
            prior_applied=_stack(priors_applied) if priors_applied else None,
        )

    def _observe_grid(self, obs, actions, state, generator, switch_prob, sample) -> Rollout:
        """``observe`` for the grid: the posterior's history moves by the recorded ego-motion, the
        prior's by the kinematic bicycle of the policy's previous action, so the dynamics KL
        reaches the policy through the warp."""
        b, t_len = obs.shape[:2]
        bc = self.cfg.mode == "bc"
        p_switch = (self.cfg.switch_prob if switch_prob is None else switch_prob) if sample else 0.0
        applied_kl = not bc and self.cfg.loss.kl_applied > 0
        state = state or self.initial(b, obs.scene.device)
        h, a_policy = state.history, state.action
        a_applied = state.action
        v_prev = obs.speed[:, 0] if state.speed is None else state.speed
        rssm = self.rssm
        steps = obs.unbind_time()  # one unbind: its backward is one stack, not a full-size zero per step
        states, hists, acts, priors, posts, priors_applied = [], [], [], [], [], []
        for t in range(t_len):
            o = steps[t]
            h_obs = rssm.warp(h, planar_motion(o.ego_motion))
            post = rssm.posterior(o, h_obs, a_applied)
            if bc:
                s = post.mean
            else:
                motion, v_hat = bicycle(a_policy, v_prev)
                h_pol = rssm.warp(_scale_grad(h, self.cfg.loss.history_kl_grad), motion)
                prior = rssm.prior(h_pol, a_policy, v_hat, frozen=applied_kl)
                priors.append(prior)
                if applied_kl:
                    m_app, v_app = bicycle(a_applied, v_prev)
                    priors_applied.append(rssm.prior(rssm.warp(h.detach(), m_app), a_applied, v_app))
                s = post.rsample(generator) if sample else post.mean
                if p_switch > 0 and t > 0:
                    use_prior = torch.rand(b, 1, generator=generator, device=s.device) < p_switch
                    s = torch.where(use_prior, prior.rsample(generator), s)
            a = self.policy_action(s, h_obs, o.speed, o.route)
            states.append(s)
            hists.append(h_obs)
            acts.append(a)
            posts.append(post)
            h = rssm.history(h_obs, s)
            a_policy, a_applied, v_prev = self._to_prior(a), actions[:, t], o.speed
        return Rollout(
            states=torch.stack(states, 1), histories=torch.stack(hists, 1), actions=torch.stack(acts, 1),
            prior=_stack(priors) if priors else None, posterior=_stack(posts),
            final=LatentState(h, states[-1], a_policy, v_prev, route=steps[-1].route),
            prior_applied=_stack(priors_applied) if priors_applied else None, speeds=obs.speed, routes=obs.route,
        )

    def forward(self, batch: dict, generator: torch.Generator | None = None):
        """Training forward = the loss (so DistributedDataParallel can wrap the model)."""
        return self.loss(batch, generator)

    def loss(
        self, batch: dict, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The ELBO (negated) over the whole episode: (total, {term: value})."""
        lc = self.cfg.loss
        # the posterior (and the dynamics of kl_applied) see the action that was applied; the
        # policy imitates the expert's (they differ only on disturbed or noised frames)
        obs = self.encode(batch)
        rollout = self.observe(obs, batch.get("applied_action", batch["action"]), generator=generator)
        z, rgb, bev = rollout.latents, batch["rgb"], batch["bev"]
        t_len = z.shape[1]
        if lc.decode_frames is not None and lc.decode_frames < t_len:
            idx = torch.randperm(t_len, generator=generator, device=z.device)[: lc.decode_frames].sort().values
            z, rgb, bev = z[:, idx], rgb[:, idx], bev[:, idx]
        kw = {}
        if accepts(self.decoder.loss, "reference"):  # appearance from the window's first real frame
            kw["reference"] = batch["rgb"][:, 0]
        if accepts(self.decoder.loss, "generator"):
            kw["generator"] = generator
        total, terms = self.decoder.loss(z, rgb, bev, **kw)
        terms = dict(terms)
        terms["action"] = lc.action_weight * self.action_l1(rollout.actions, batch["action"])
        total = total + terms["action"]
        if self.scan_head is not None:
            target = obs.lifted[:, :, self.grid_encoder.scan_channels]  # every frame: the head is cheap
            terms["scan"] = lc.scan_weight * self.scan_head.loss(rollout.states.flatten(0, 1), target.flatten(0, 1))
            total = total + terms["scan"]
        if rollout.prior is not None:
            q, p = rollout.posterior, rollout.prior
            # the grid's KL is summed over each cell's channels and averaged over the cells, as the
            # reconstruction terms are averaged over pixels; free nats are then per cell
            per = 1.0 / self.cfg.grid.cells if self.grid else 1.0
            kl_dyn = per * gaussian_kl(q.detach(), p)  # (B, T)
            kl_rep = per * gaussian_kl(q, p.detach())  # (B, T)
            dyn = kl_dyn.clamp(min=lc.free_nats_dyn)
            # the prior steps by the policy's a_{t-1}; after a pushed a_{t-1} the posterior shows the
            # push, and the dynamics KL would teach the policy to steer as the push did
            driven = pushed_transitions(batch).logical_not()
            dyn = dyn.mean() if driven.all() else (dyn * driven).sum() / driven.sum().clamp(min=1)
            kl = lc.kl_dyn * dyn + lc.kl_rep * kl_rep.clamp(min=lc.free_nats).mean()
            if rollout.prior_applied is not None:
                kl = kl + lc.kl_applied * per * gaussian_kl(q.detach(), rollout.prior_applied).mean()
            terms["kl"] = lc.kl_weight * kl
            terms["kl_raw"] = kl_dyn.mean().detach()  # the unclipped KL, for logging
            total = total + terms["kl"]
            if lc.recover_weight > 0 and t_len >= 2:
                terms["recover"] = lc.recover_weight * self.imagine_push(rollout, generator)[0].mean()
                total = total + terms["recover"]
        return total, terms

    def action_l1(self, actions: torch.Tensor, expert: torch.Tensor) -> torch.Tensor:
        """The mean L1 between the policy's and the expert's actions (B, T, 2), each frame where the
        expert brakes weighted ``loss.brake_weight`` against 1 (the weights normalised to mean 1)."""
        err = (actions - expert).abs()
        if self.cfg.loss.brake_weight == 1.0:
            return err.mean()
        w = torch.where(expert[..., 1:] < BRAKING, self.cfg.loss.brake_weight, 1.0)
        return (w * err).mean() / w.mean()

    def policy_loss(
        self, batch: dict, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The terms of the ELBO that reach the policy, with every other part of the model held
        fixed (``wmgen train --stage policy``): L1 to the expert's actions on the posterior means,
        and (mode wm) the dynamics KL, whose only path to a trainable weight is then the policy's
        action a_{t-1} into the prior (for the grid, through the bicycle warp as well).

        The posterior does not read the policy's actions, so the states are computed once without
        a graph; only the vector layout's GRU reads a_t, and there the histories are those of the
        policy being trained, without a gradient through them."""
        lc = self.cfg.loss
        if lc.recover_weight > 0:
            raise ValueError("loss.recover_weight > 0 is not part of the policy stage; set it to 0")
        with torch.no_grad():
            r = self.observe(self.encode(batch), batch.get("applied_action", batch["action"]), sample=False)
        b, t_len = r.states.shape[:2]
        s, h = r.states.flatten(0, 1), r.histories.flatten(0, 1)
        if self.grid:
            route = None if r.routes is None else r.routes.flatten(0, 1)
            a = self.policy_action(s, h, r.speeds.flatten(0, 1), route)
        else:
            a = self.policy(s, h)
        a = a.unflatten(0, (b, t_len))
        terms = {"action": lc.action_weight * self.action_l1(a, batch["action"])}
        weight = lc.kl_weight * lc.kl_dyn * lc.policy_kl_grad
        if self.cfg.mode == "bc" or weight == 0 or t_len < 2:
            return terms["action"], terms
        a_prev = a[:, :-1].flatten(0, 1)
        q = Gaussian(r.posterior.mean[:, 1:].flatten(0, 1), r.posterior.std[:, 1:].flatten(0, 1))
        if self.grid:
            with torch.no_grad():  # H_{t-1}, before any warp: what observe's prior moved
                h_prev = self.rssm.history(r.histories[:, :-1].flatten(0, 1), r.states[:, :-1].flatten(0, 1))
            motion, v_hat = bicycle(a_prev, r.speeds[:, :-1].flatten(0, 1))
            prior = self.rssm.prior(self.rssm.warp(h_prev, motion), a_prev, v_hat)
            per = 1.0 / self.cfg.grid.cells
        else:
            prior = self.rssm.prior(r.histories[:, 1:].flatten(0, 1), a_prev)
            per = 1.0
        kl = per * gaussian_kl(q, prior)
        # a pushed transition was made by the push, not by the policy's action: the KL would teach
        # the policy to steer as the push did, so only the transitions the expert drove count
        driven = pushed_transitions(batch)[:, 1:].logical_not().flatten()
        if not driven.all():
            kl = kl[driven]
        if kl.numel() == 0:
            return terms["action"], terms
        terms["kl"] = weight * kl.clamp(min=lc.free_nats_dyn).mean()
        terms["kl_raw"] = kl.mean().detach()
        return terms["action"] + terms["kl"], terms

    def imagine_push(
        self, rollout: Rollout, generator: torch.Generator | None = None, push: float | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The policy's imagined drive after a push at t0: (KL(sg(q_{t0+k}) ‖ p_k) (B, K), the
        actions it followed (B, K, 2), the push's sign (B, 1)).

        K = min(recover_horizon, T − 1); t0 is drawn once per batch so that K frames follow
        it, the push's sign once per episode. The imagination starts from the posterior's (s_t0,
        H_t0−1), detached, and runs the prior and the GRU with frozen weights: its gradient
        reaches only the policy, through the actions it takes after (and, in acceleration,
        during) the push. ``push`` overrides ``loss.recover_push`` (diagnostics: 0 = no push).
        """
        lc = self.cfg.loss
        q = rollout.posterior.detach()
        b, t_len = rollout.states.shape[:2]
        horizon = min(lc.recover_horizon, t_len - 1)
        t0 = int(torch.randint(0, t_len - horizon, (1,), generator=generator).item())
        sign = torch.randint(0, 2, (b, 1), generator=generator).to(rollout.states) * 2 - 1
        push = sign * (lc.recover_push if push is None else push)
        s, h = rollout.states[:, t0].detach(), rollout.histories[:, t0].detach()
        kls, acts = [], []
        for k in range(horizon):
            a = self._act(s, h)
            if k < lc.recover_push_frames:
                a = torch.cat([push, a[:, 1:]], dim=-1)  # the push holds the steering
            h = self.rssm.history(h, s, a, frozen=True)
            prior = self.rssm.prior(h, a, frozen=True)
            s = prior.rsample(generator)
            kls.append(gaussian_kl(Gaussian(q.mean[:, t0 + k + 1], q.std[:, t0 + k + 1]), prior))
            acts.append(a)
        return torch.stack(kls, 1), torch.stack(acts, 1), sign

    # ------------------------------------------------------------------ deployment and imagination

    @torch.no_grad()
    def act(
        self, state: LatentState, rgb: torch.Tensor, prev_rgb: torch.Tensor, route: torch.Tensor,
        speed: torch.Tensor, ego_motion: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor,
        range_scan: torch.Tensor | None = None, range_rate: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, LatentState]:
        """One deployment step (batch-first, no time axis): returns a_t (B, 2) and the new state.

        ``state.action`` must hold the action actually applied at t−1 (it stands in for
        the expert's in the posterior). ``range_scan``/``range_rate`` (B, R): the range sensor,
        read by a grid model built with ``range_beams``.
        """
        if self.grid:
            tokens = self.encoder.frame_tokens(rgb[:, None], intrinsics, extrinsics)  # (B, 1, L, D)
            batch = {"rgb": rgb[:, None], "route": route[:, None], "speed": speed[:, None],
                     "ego_motion": ego_motion[:, None], "intrinsics": intrinsics, "extrinsics": extrinsics,
                     "tokens": tokens, "prev_rgb": prev_rgb, "prev_tokens": state.frame_tokens}
            if range_scan is not None:
                batch["range"], batch["range_rate"] = range_scan[:, None], range_rate[:, None]
            o = self.encode(batch)[:, 0]
            h_obs = self.rssm.warp(state.history, planar_motion(ego_motion))
            s = self.rssm.posterior(o, h_obs, state.action).mean
            a = self.policy_action(s, h_obs, speed, o.route)
            return a, LatentState(self.rssm.history(h_obs, s), s, a, speed, tokens, o.route)
        obs = self.encoder(
            rgb[:, None], route[:, None], speed[:, None], ego_motion[:, None], intrinsics, extrinsics,
            prev_rgb=prev_rgb,
        )[:, 0]  # (B, O)
        h = state.history
        s = self.rssm.posterior(obs, h, state.action).mean
        a = self._act(s, h)
        return a, LatentState(self.rssm.history(h, s, a), s, a)

    @torch.no_grad()
    def imagine(
        self, state: LatentState, horizon: int,
        actions: torch.Tensor | Callable[[int, torch.Tensor], torch.Tensor] | None = None,
        sample: bool = False, generator: torch.Generator | None = None,
    ) -> Rollout:
        """Prior rollout of ``horizon`` steps from ``state``.

        actions: None = follow the policy; a tensor (B, horizon, 2) = commanded actions;
        a callable (k, policy_action) → action = e.g. the policy with a push at some steps.
        ``sample`` draws from the prior instead of taking its mean. The grid layout needs
        ``state.speed``: the bicycle model moves the grid by the action at that speed.
        """
        h, a_prev, v, route = state.history, state.action, state.speed, state.route
        if self.grid:
            _need_speed(v)
        states, hists, acts, priors = [], [], [], []
        speeds, routes = [], []
        for k in range(horizon):
            route = self.route_step(route, a_prev, v)
            prior, h, v = self.prior_step(h, a_prev, v)
            s = prior.rsample(generator) if sample else prior.mean
            a = self.policy_action(s, h, v, route)
            if isinstance(actions, torch.Tensor):
                a = actions[:, k]
            elif actions is not None:
                a = actions(k, a)
            states.append(s)
            hists.append(h)
            acts.append(a)
            priors.append(prior)
            speeds.append(v)
            routes.append(route)
            h = self.history_step(h, s, a)
            a_prev = a
        return Rollout(
            states=torch.stack(states, 1), histories=torch.stack(hists, 1), actions=torch.stack(acts, 1),
            prior=_stack(priors), posterior=None, final=LatentState(h, states[-1], a_prev, v, route=route),
            speeds=torch.stack(speeds, 1) if self.grid else None,
            routes=torch.stack(routes, 1) if route is not None else None,
        )

    @torch.no_grad()
    def decode(self, rollout: Rollout, **options) -> DecodedFrames:
        return self.decoder.decode(rollout.latents, **options)

    def decode_scan(self, states: torch.Tensor) -> torch.Tensor:
        """The range-scan planes a ``grid.scan_head`` model reads from its states (..., S) →
        (..., 3, Gh, Gw): the probability of a return in each cell, of free space, and the range
        rate [m/s] of the cell's returns (positive: moving away). Posterior or imagined states alike."""
        if self.scan_head is None:
            raise ValueError("this model has no range-scan head (grid.scan_head); train one with "
                             "--set grid.scan_head=true on data that records the range scan")
        g = self.cfg.grid
        return self.scan_head.decode(states.reshape(-1, self.cfg.state_dim)).reshape(
            *states.shape[:-1], 3, g.rows, g.cols)

    # ------------------------------------------------------------------ folders

    def save_pretrained(self, folder, sensors: dict | None = None, provenance: dict | None = None):
        """Write config.json + model.safetensors + provenance.json into ``folder`` (layout in
        ``wmgen.model.pretrained``); ``sensors``: the SensorConfig (or dict) it renders for.
        Returns the folder's Path."""
        from wmgen.model.pretrained import save_world_model

        return save_world_model(self, folder, sensors, provenance)

    @classmethod
    def from_pretrained(cls, folder, device: str | torch.device = "cpu") -> "WorldModel":
        """The model of a folder written by ``save_pretrained`` or ``wmgen train`` (a run resolves
        to its latest step), in eval mode, with ``.sensors``: the sensor config (a dict) it was
        trained on, or None; ``wmgen.model.pretrained.load_world_model`` also gives the provenance."""
        from wmgen.model.pretrained import load_world_model

        model, meta = load_world_model(folder, device)
        model.sensors = meta.get("sensors")
        return model
