"""Closed-loop driving metrics: the CARLA leaderboard's, adapted to highway-env.

All functions are pure: they take per-frame arrays of one drive (10 Hz) and return
numbers, so they are tested on hand-made trajectories.

* **Route completion** — share of the route length driven: the largest arc length
  reached along the route polyline (fixed at the start of the drive) divided by
  the route length, capped at 1.
* **Route length** — ``min(distance to the destination, ROUTE_PACE × target speed ×
  drive duration)``: the distance a driver keeping half the scenario's cruise speed
  covers in the drive's time (endless routes: highway, merge, racetrack), or the way to
  the destination when that is shorter (roundabout, intersection).
* **Infraction penalty** — the product of one factor per infraction: collision with a
  vehicle 0.60, leaving the road 0.65 (both as in CARLA), blocked 0.70 (stopped for
  ``BLOCKED_S`` with no vehicle within ``BLOCKED_CLEAR_M`` ahead or to the sides ahead:
  a frozen policy, not one queueing or yielding).
  Each of these ends the drive.
* **Driving score** = completion × penalty.
* **Recovery** after a steering disturbance (the same definition as
  ``benchmarks/bench_expert.py``): within ``RECOVER_WINDOW`` frames after the push ends
  the ego is back within a lane — centre within 0.5 m of a lane centre line, heading
  within 5° of it — with no crash from the push on and no off-road frame from 1 s
  after the push on, both until the window ends.
"""

from __future__ import annotations

import math

import numpy as np

PENALTY = {"collision": 0.60, "off_road": 0.65, "blocked": 0.70}
ROUTE_PACE = 0.5  # share of the scenario's cruise speed a route is sized for
BLOCKED_S = 20.0
BLOCKED_SPEED = 0.5  # m/s
BLOCKED_CLEAR_M = 15.0
RECOVER_WINDOW = 50  # frames (5 s at 10 Hz)
RECOVER_LATERAL_M = 0.5
RECOVER_HEADING_DEG = 5.0
RECOVER_GRACE = 10  # frames after the push before an off-road frame fails the recovery
DT = 0.1


def polyline_arclength(route: np.ndarray) -> np.ndarray:
    """Cumulative arc length (M,) of a polyline (M, 2)."""
    seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def project_onto_polyline(points: np.ndarray, route: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(arc length along the route, distance to it) of each point (N, 2)."""
    points = np.atleast_2d(points).astype(np.float64)
    a, b = route[:-1], route[1:]  # (S, 2) segments
    ab = b - a
    denom = np.maximum((ab**2).sum(1), 1e-12)
    t = np.clip(((points[:, None, :] - a[None]) * ab[None]).sum(-1) / denom[None], 0.0, 1.0)  # (N, S)
    closest = a[None] + t[..., None] * ab[None]  # (N, S, 2)
    dist = np.linalg.norm(points[:, None, :] - closest, axis=-1)  # (N, S)
    k = dist.argmin(1)
    s = polyline_arclength(route)
    idx = np.arange(len(points))
    return s[k] + t[idx, k] * np.sqrt(denom[k]), dist[idx, k]


def route_completion(positions: np.ndarray, route: np.ndarray, route_length: float) -> float:
    """Largest arc length reached along ``route`` over ``route_length``, capped at 1."""
    if len(positions) == 0 or route_length <= 0:
        return 0.0
    s, _ = project_onto_polyline(positions, route)
    return float(min(1.0, max(0.0, s.max()) / route_length))


def infraction_penalty(infractions: list[str]) -> float:
    p = 1.0
    for name in infractions:
        if name not in PENALTY:
            raise ValueError(f"unknown infraction {name!r}; known: {', '.join(PENALTY)}")
        p *= PENALTY[name]
    return p


def mean_abs_jerk(speed: np.ndarray, dt: float = DT) -> float:
    """Mean |d²v/dt²| [m/s³] of the longitudinal speed series (0 for fewer than 3 frames)."""
    if len(speed) < 3:
        return 0.0
    return float(np.abs(np.diff(speed, n=2)).mean() / dt**2)


def blocked_frame(speed: np.ndarray, lead_gap: np.ndarray, dt: float = DT) -> int | None:
    """First frame at which the ego has stood still for BLOCKED_S with a clear road ahead."""
    need = int(round(BLOCKED_S / dt))
    run = 0
    for t, (v, gap) in enumerate(zip(speed, lead_gap)):
        run = run + 1 if (v < BLOCKED_SPEED and gap > BLOCKED_CLEAR_M) else 0
        if run >= need:
            return t
    return None


def recovery(
    start: int, end: int, lateral: np.ndarray, heading_err: np.ndarray, crashed: np.ndarray,
    on_road: np.ndarray, deviation: np.ndarray, window: int = RECOVER_WINDOW,
) -> dict:
    """Outcome of one push covering frames [start, end) of a drive.

    lateral / heading_err: per frame, w.r.t. the ego's current lane; deviation: per frame,
    distance from the path the ego was on when the push began. A drive that ends inside
    the window (crash, off-road) has shorter arrays: that counts as not recovered.
    """
    stop = min(len(lateral), end + window)
    crash = bool(np.any(crashed[start:stop]))
    off = bool(np.any(~on_road[start + RECOVER_GRACE : stop]))
    back = (np.abs(lateral[end:stop]) < RECOVER_LATERAL_M) & (
        np.abs(heading_err[end:stop]) < math.radians(RECOVER_HEADING_DEG)
    )
    first = int(np.argmax(back)) if back.any() else None
    ok = first is not None and not crash and not off
    return {
        "start": int(start),
        "recovered": bool(ok),
        "steps_to_recover": first if ok else None,
        "time_to_recover_s": first * DT if ok else None,
        "peak_deviation_m": float(deviation[start:stop].max()) if stop > start else 0.0,
        "crashed": crash,
        "off_road": off,
    }


def aggregate(values: list[float]) -> dict:
    """mean ± std (population std over seed groups) of finite values."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if len(v) == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(len(v))}
