"""A planar 360° range scan with range rate, traced against the other vehicles' boxes.

Beam i leaves the ego's centre at the bearing ``θ_i = 2π·i / beams`` in the ego frame
(counter-clockwise from ego-forward: beam 0 ahead, beam beams/4 left) and stops at the
first vehicle box it enters. Every box of ``SceneState.vehicles`` is hit (the vehicles and
the solid obstacles the BEV draws); the road, its edges and the ego itself are not. A box
hides what lies behind it; nothing else occludes. The scan has no height: it is the ego's
ground plane (``RangeSensorConfig.height_m`` only documents a mount).

Per beam::

    range       float32 [m]    distance to the hit, max_range_m where nothing is returned
    range_rate  float32 [m/s]  (v_hit - v_ego) · beam direction: positive = moving away;
                               0 where nothing is returned

Noise model (drawn from the generator passed in, a fixed number of draws per frame):
a return's range gains N(0, range_noise_m²) and is clipped to [0, max_range_m]; each beam
independently returns nothing with probability ``dropout``. Range rate is the hit box's
centre velocity, noise-free (a box's own rotation is ignored). A return clipped to
max_range_m counts as no return.
"""

from __future__ import annotations

import numpy as np

from wmgen.sim.config import RangeSensorConfig
from wmgen.sim.state import SceneState

_MIN_DIRECTION = 1e-12  # a ray parallel to a box side: a tiny slope instead of a division by 0


def beam_bearings(cfg: RangeSensorConfig) -> np.ndarray:
    """(beams,) bearings θ_i = 2π·i / beams [rad] in the ego frame, counter-clockwise from forward."""
    return (2.0 * np.pi / cfg.beams) * np.arange(cfg.beams, dtype=np.float64)


def trace_beams(cfg: RangeSensorConfig, scene: SceneState) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free scan: (beams,) float64 range [m] (max_range_m where nothing is hit) and (beams,)
    int64 row of ``scene.vehicles`` each beam hits first (-1 for none).

    Each box is slab-tested, in its own frame, only against the beams inside the bearing cone
    of its bounding circle: one flat array of (beam, box) pairs instead of beams × boxes.
    """
    beams = cfg.beams
    ranges = np.full(beams, cfg.max_range_m)
    hit = np.full(beams, -1, dtype=np.int64)
    veh = np.asarray(scene.vehicles, dtype=np.float64).reshape(-1, 5)
    if len(veh) == 0:
        return ranges, hit
    centre = scene.world_to_ego(veh[:, :2])  # (N, 2)
    dist = np.hypot(centre[:, 0], centre[:, 1])
    radius = 0.5 * np.hypot(veh[:, 3], veh[:, 4])  # bounding circle of each box
    near = np.flatnonzero(dist - radius < cfg.max_range_m)  # the others cannot be hit
    if len(near) == 0:
        return ranges, hit
    centre, dist, radius = centre[near], dist[near], radius[near]
    # beams of each box's cone [bearing - half_angle, bearing + half_angle]; all beams from inside it
    step = 2.0 * np.pi / beams
    inside = dist <= radius
    half_angle = np.arcsin(np.clip(radius / np.maximum(dist, 1e-9), 0.0, 1.0)) + 1e-9
    bearing = np.arctan2(centre[:, 1], centre[:, 0])
    lo = np.where(inside, 0, np.ceil((bearing - half_angle) / step)).astype(np.int64)
    count = np.where(inside, beams, np.floor((bearing + half_angle) / step) - lo + 1).astype(np.int64)
    count = np.minimum(count, beams)
    total = int(count.sum())
    if total == 0:
        return ranges, hit
    box = np.repeat(np.arange(len(near)), count)  # (P,) pair -> box
    offset = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
    beam = (lo[box] + offset) % beams  # (P,) pair -> beam
    # the ray origin (the ego's centre) and direction in each box's frame
    phi = veh[near, 2] - scene.ego_pose[2]  # box yaw in the ego frame
    cp, sp = np.cos(phi), np.sin(phi)
    ox = -(cp * centre[:, 0] + sp * centre[:, 1])
    oy = sp * centre[:, 0] - cp * centre[:, 1]
    theta = beam_bearings(cfg)[beam]
    rel = theta - phi[box]
    dx, dy = np.cos(rel), np.sin(rel)
    dx[np.abs(dx) < _MIN_DIRECTION] = _MIN_DIRECTION
    dy[np.abs(dy) < _MIN_DIRECTION] = _MIN_DIRECTION
    ix, iy = 1.0 / dx, 1.0 / dy
    mid_x, mid_y = -ox[box] * ix, -oy[box] * iy  # ray parameter where it crosses the box's centre lines
    reach_x, reach_y = 0.5 * veh[near, 3][box] * np.abs(ix), 0.5 * veh[near, 4][box] * np.abs(iy)
    t_in = np.maximum(mid_x - reach_x, mid_y - reach_y)
    t_out = np.minimum(mid_x + reach_x, mid_y + reach_y)
    ok = (t_in <= t_out) & (t_out > 0.0)
    t = np.maximum(t_in[ok], 0.0)  # a ray starting inside a box reads 0
    beam, box = beam[ok], box[ok]
    order = np.lexsort((t, beam))  # by beam, nearest first
    beam, box, t = beam[order], box[order], t[order]
    first = np.ones(len(beam), dtype=bool)
    first[1:] = beam[1:] != beam[:-1]
    beam, box, t = beam[first], box[first], t[first]
    seen = t < cfg.max_range_m
    ranges[beam[seen]] = t[seen]
    hit[beam[seen]] = near[box[seen]]
    return ranges, hit


def render_range(cfg: RangeSensorConfig, scene: SceneState, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One noisy scan: ``{"range": (beams,) float32 [m], "range_rate": (beams,) float32 [m/s]}``.

    Draws exactly 2 × beams numbers from ``rng`` (normal, then uniform), hits or not.
    """
    true_range, hit = trace_beams(cfg, scene)
    noise = rng.standard_normal(cfg.beams)
    dropped = rng.random(cfg.beams) < cfg.dropout
    returned = (hit >= 0) & ~dropped
    ranges = np.where(returned, np.clip(true_range + cfg.range_noise_m * noise, 0.0, cfg.max_range_m), cfg.max_range_m)
    ranges = ranges.astype(np.float32)
    returned &= ranges < np.float32(cfg.max_range_m)  # in float32, as stored: max_range_m is "no return"
    rate = np.zeros(cfg.beams)
    if returned.any() and scene.vehicle_velocities is not None:
        ego_v = np.zeros(2) if scene.ego_velocity is None else np.asarray(scene.ego_velocity, dtype=np.float64)
        rel = np.asarray(scene.vehicle_velocities, dtype=np.float64).reshape(-1, 2)[hit[returned]] - ego_v
        yaw = scene.ego_pose[2]
        c, s = np.cos(yaw), np.sin(yaw)
        rel_x, rel_y = c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]  # W -> ego frame
        theta = beam_bearings(cfg)[returned]
        rate[returned] = rel_x * np.cos(theta) + rel_y * np.sin(theta)
    return {"range": ranges, "range_rate": rate.astype(np.float32)}


def scan_points(cfg: RangeSensorConfig, ranges: np.ndarray) -> np.ndarray:
    """(K, 3) ego-frame points [m] of a scan's returns (beams reading below max_range_m), at
    ``height_m`` above the ground."""
    keep = np.asarray(ranges, dtype=np.float32) < np.float32(cfg.max_range_m)  # the scan's dtype
    r = np.asarray(ranges, dtype=np.float64)
    theta = beam_bearings(cfg)
    return np.stack(
        [r[keep] * np.cos(theta[keep]), r[keep] * np.sin(theta[keep]), np.full(int(keep.sum()), cfg.height_m)], axis=-1
    )
