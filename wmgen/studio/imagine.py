"""Warm up the posterior on real frames, then imagine forward with the prior under a script.

``warm_up(model, ep, frames)`` runs the posterior means over the first ``frames`` real
frames (``model.observe(model.encode(batch), batch["applied_action"], sample=False)``: the
posterior conditions on the actions the drive executed, as in training); its
``final`` state is where imagination starts. ``imagine(model, state, horizon, script)``
rolls the prior forward ``horizon`` steps; at each imagined step k (0-based) the script
sees k and the policy's proposed action and returns the action applied.

A behaviour-cloning (``bc``) checkpoint has no prior (no world model), so it can warm
up but cannot imagine: ``imagine`` raises a WmgenError saying so.

Actions are [steering, acceleration] in [-1, 1] (``docs/dev/CONTRACTS.md``); in scripts
steering is written in degrees of front-wheel angle (positive = left, action = deg / 45,
clipped to [-1, 1]) and acceleration as a number in [-1, 1] (× 5 m/s²).

Action-script grammar (items joined with ``;``; later items win where they overlap;
steps not covered by any item follow the policy)::

    policy                        follow the policy everywhere (also: the empty string)
    hold:STEER_DEG[,ACCEL]        every step: steering STEER_DEG (and ACCEL if given)
    push:STEER_DEG[,ACCEL]@RANGE  steering STEER_DEG (and ACCEL) at the steps of RANGE
    steer:STEER_DEG@RANGE         the same as push
    brake[:STRENGTH]@RANGE        acceleration -STRENGTH (default 1) at the steps of RANGE
    accel:ACCEL@RANGE             acceleration ACCEL at the steps of RANGE

    RANGE = K (one step) | A-B (steps A..B inclusive) | A- (step A to the end)

Examples: ``push:30@3-5`` (30° left for imagined steps 3, 4, 5, then the policy);
``push:-30@0-2;brake@6-10``; ``hold:0,0`` (straight ahead, no throttle); ``accel:0.5@0-``.
A component the item does not set (the acceleration of ``push:30@3-5``) stays the policy's.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import torch

from wmgen.errors import WmgenError
from wmgen.model.world_model import Rollout
from wmgen.sim.disturbance import MAX_STEERING_DEG
from wmgen.studio.episodes import RealEpisode, check_model_shapes, model_batch

_GRAMMAR = (
    "policy | hold:DEG[,ACCEL] | push:DEG[,ACCEL]@RANGE | brake[:STRENGTH]@RANGE | "
    "accel:ACCEL@RANGE, joined with ';', RANGE = K | A-B | A-  (e.g. 'push:30@3-5;brake@6-9')"
)
_RANGE = re.compile(r"^(\d+)(?:(-)(\d+)?)?$")


@dataclass(frozen=True)
class ScriptItem:
    """Set steering and/or acceleration (None = the policy's) at steps first..last."""

    first: int
    last: float  # inclusive; math.inf = to the end
    steering: float | None  # action units [-1, 1]
    accel: float | None

    def covers(self, k: int) -> bool:
        return self.first <= k <= self.last


class ActionScript:
    """A parsed action script: ``script(k, policy_action) -> action`` (tensors (B, 2))."""

    def __init__(self, items: tuple[ScriptItem, ...] = (), spec: str = "policy") -> None:
        self.items = tuple(items)
        self.spec = spec

    def __call__(self, k: int, policy_action: torch.Tensor) -> torch.Tensor:
        a = policy_action.clone()
        for item in self.items:
            if item.covers(k):
                if item.steering is not None:
                    a[..., 0] = item.steering
                if item.accel is not None:
                    a[..., 1] = item.accel
        return a

    def overrides(self, k: int) -> bool:
        """Whether the script changes anything at imagined step k."""
        return any(item.covers(k) for item in self.items)

    def __repr__(self) -> str:
        return f"ActionScript({self.spec!r})"


def _number(text: str, token: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise WmgenError(
            f"action script: {what} {text!r} in {token!r} is not a number; grammar: {_GRAMMAR}"
        ) from None
    if not math.isfinite(v):
        raise WmgenError(f"action script: {what} {text!r} in {token!r} must be finite")
    return v


def _steer(text: str, token: str) -> float:
    deg = _number(text, token, "steering angle (degrees)")
    return max(-1.0, min(1.0, deg / MAX_STEERING_DEG))


def _accel(text: str, token: str) -> float:
    v = _number(text, token, "acceleration")
    if not -1.0 <= v <= 1.0:
        raise WmgenError(f"action script: acceleration {text!r} in {token!r} must be in [-1, 1]")
    return v


def _range(text: str, token: str) -> tuple[int, float]:
    m = _RANGE.match(text.strip())
    if not m:
        raise WmgenError(
            f"action script: step range {text!r} in {token!r} is not K, A-B or A-; grammar: "
            f"{_GRAMMAR}"
        )
    first = int(m.group(1))
    last: float = (
        first if m.group(2) is None else (math.inf if m.group(3) is None else int(m.group(3)))
    )
    if last < first:
        raise WmgenError(f"action script: step range {text!r} in {token!r} ends before it starts")
    return first, last


def _item(token: str) -> ScriptItem | None:
    body, at, rng = token.partition("@")
    name, _, args = body.partition(":")
    name = name.strip().lower()
    if name == "policy":
        if at or args:
            raise WmgenError(f"action script: 'policy' takes no arguments, got {token!r}")
        return None
    if name == "hold":
        if at:
            raise WmgenError(
                f"action script: 'hold' applies to every step, drop the '@' in {token!r} (or use "
                "push)"
            )
        first, last = 0, math.inf
    else:
        if not at:
            raise WmgenError(
                f"action script: {token!r} needs @RANGE (e.g. '{name}@2-4'); grammar: {_GRAMMAR}"
            )
        first, last = _range(rng, token)
    parts = [p.strip() for p in args.split(",")] if args.strip() else []
    if name in ("hold", "push", "steer"):
        if not 1 <= len(parts) <= (1 if name == "steer" else 2):
            raise WmgenError(
                f"action script: {token!r} needs {name}:STEER_DEG[,ACCEL]; grammar: {_GRAMMAR}"
            )
        accel = _accel(parts[1], token) if len(parts) == 2 else None
        return ScriptItem(first, last, _steer(parts[0], token), accel)
    if name == "brake":
        if len(parts) > 1:
            raise WmgenError(f"action script: {token!r} takes at most one STRENGTH in [0, 1]")
        strength = _accel(parts[0], token) if parts else 1.0
        if strength < 0:
            raise WmgenError(f"action script: brake strength in {token!r} must be in [0, 1]")
        return ScriptItem(first, last, None, -strength)
    if name == "accel":
        if len(parts) != 1:
            raise WmgenError(f"action script: {token!r} needs accel:ACCEL@RANGE")
        return ScriptItem(first, last, None, _accel(parts[0], token))
    raise WmgenError(f"action script: unknown action {name!r} in {token!r}; grammar: {_GRAMMAR}")


def parse_action_script(spec: str) -> ActionScript:
    """Parse a script such as ``"push:30@3-5;brake@6-9"`` (grammar in the module docstring)."""
    if not isinstance(spec, str):
        raise WmgenError(f"action script must be a string, got {type(spec).__name__}")
    items = []
    for token in spec.split(";"):
        if token.strip():
            item = _item(token.strip())
            if item is not None:
                items.append(item)
    return ActionScript(tuple(items), spec.strip() or "policy")


def warm_up(model, ep: RealEpisode, frames: int, start: int = 0) -> Rollout:
    """Posterior means over real frames ``start .. start+frames-1`` of ``ep`` (B = 1).

    Returns the ``Rollout`` (states (1, frames, S), latents (1, frames, S+Hd), policy
    actions (1, frames, 2)); ``.final`` is the latent state after the last real frame.
    """
    if frames < 1:
        raise WmgenError(f"warm-up needs at least 1 real frame, got {frames}")
    check_model_shapes(ep, model)
    batch = model_batch(ep, start, start + frames)
    with torch.no_grad():
        return model.observe(model.encode(batch), batch["applied_action"], sample=False)


@dataclass
class ScriptedRollout(Rollout):
    """An imagined ``Rollout`` that also keeps what the policy proposed at each step:
    ``policy_actions`` (B, H, 2); ``actions`` are the ones applied (the script's)."""

    policy_actions: torch.Tensor | None = None


def require_prior(model, what: str = "this checkpoint") -> None:
    """WmgenError unless the model has a prior (mode ``wm``)."""
    if model.cfg.mode != "wm":
        raise WmgenError(
            f"{what} is a behaviour-cloning (mode {model.cfg.mode!r}) model: it has no prior, so "
            "it cannot imagine; use a world-model checkpoint (`wmgen train --mode wm`) or drop "
            "--imagine"
        )


def imagine(
    model, state, horizon: int, script: ActionScript | str | None = None
) -> ScriptedRollout:
    """Prior means for ``horizon`` steps from ``state`` (a ``LatentState``) under ``script``
    (an ActionScript, its text, or None = the policy). Returns a ``ScriptedRollout``
    (a Rollout: latents (B, horizon, S+Hd), applied actions, plus ``policy_actions``)."""
    require_prior(model)
    if horizon < 1:
        raise WmgenError(f"imagination horizon must be >= 1 step, got {horizon}")
    if script is None or isinstance(script, str):
        script = parse_action_script(script or "policy")
    proposed: list[torch.Tensor] = []

    def act(k: int, policy_action: torch.Tensor) -> torch.Tensor:
        proposed.append(policy_action.clone())
        return script(k, policy_action)

    r = model.imagine(state, horizon, actions=act)
    return ScriptedRollout(
        states=r.states,
        histories=r.histories,
        actions=r.actions,
        prior=r.prior,
        posterior=r.posterior,
        final=r.final,
        policy_actions=torch.stack(proposed, 1),
    )
