"""Scores of one imagined frame against the simulated one, the ego-warp baseline, and the
collision reading of a BEV sequence.

Frames follow ``wmgen.sim.config``: the BEV is ego-centred and heading-aligned (up = ego
forward, the ego centre at column ``size / 2``, row ``ego_row · size``, pixel centres at
+0.5), class ids ``BEV_CLASSES``; cameras are pinholes with intrinsics K and camera-to-ego
extrinsics T_E_C. An ego-motion ``(dx, dy, dyaw)`` is the pose of a later frame in the ego
frame of the earlier one (``wmgen.sim.drive.relative_motion``, planar part).

* ``warp_bev`` / ``CameraWarp`` — the *ego-warp* baseline: the last real frame moved by the
  true ego-motion as if the world stood still (the BEV resampled; the camera image
  re-projected through the flat ground, pixels above the horizon kept).
* ``frame_scores`` — per-class BEV intersections and unions (pooled over forks later), PSNR,
  SSIM and the ego's lane pose read from the BEV (``wmgen.report.analysis.lane_pose``).
* ``CollisionReader`` — whether a BEV sequence shows the ego hitting a vehicle: a vehicle
  pixel within ``contact_m`` of the ego's box, or a time to collision under ``ttc_s`` read
  from the gap to the nearest vehicle in the corridor ahead shrinking between frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from wmgen.report.analysis import lane_pose
from wmgen.sim.config import BEV_CLASSES, BEVConfig
from wmgen.studio.quality import psnr, ssim

OFF_ROAD, ROAD, MARKING, VEHICLE, EGO = range(5)
assert BEV_CLASSES[VEHICLE] == "vehicle" and BEV_CLASSES[EGO] == "ego"
NUM_CLASSES = len(BEV_CLASSES)


def _rotation(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def bev_pixel_centres(cfg: BEVConfig) -> np.ndarray:
    """Ego-frame (x, y) [m] of every BEV pixel centre, (H, W, 2)."""
    idx = np.arange(cfg.size) + 0.5
    rows, cols = np.meshgrid(idx, idx, indexing="ij")
    x = (cfg.ego_row * cfg.size - rows) * cfg.resolution
    y = (cfg.size / 2.0 - cols) * cfg.resolution
    return np.stack([x, y], axis=-1)


def warp_bev(bev: np.ndarray, motion, cfg: BEVConfig) -> np.ndarray:
    """The class raster ``bev`` (H, W) seen from a pose ``motion`` = (dx, dy, dyaw) in its ego
    frame, the world standing still: every pixel takes the class of the source pixel under
    its ground point (nearest); beyond the source raster the edge pixel is repeated (roads
    continue). The ego's own box is not moved: the source's ego pixels read as road and the
    box is drawn back where it was."""
    bev = np.asarray(bev, dtype=np.uint8)
    ego = bev == EGO
    src = np.where(ego, np.uint8(ROAD), bev)
    dx, dy, dyaw = (float(v) for v in motion[:3])
    p0 = bev_pixel_centres(cfg) @ _rotation(dyaw).T + np.array([dx, dy])  # (H, W, 2) in the source frame
    col = cfg.size / 2.0 - p0[..., 1] / cfg.resolution - 0.5  # cv2: pixel centres at integers
    row = cfg.ego_row * cfg.size - p0[..., 0] / cfg.resolution - 0.5
    out = cv2.remap(src, col.astype(np.float32), row.astype(np.float32), cv2.INTER_NEAREST,
                    borderMode=cv2.BORDER_REPLICATE)
    out[ego] = EGO
    return out


class CameraWarp:
    """Re-projects a camera image (H, W, 3) to a moved pose through the flat ground (z = 0).

    Each target pixel's ray is cut with the ground within ``max_distance``; the ground point
    is moved into the source pose and projected into the source image (bilinear). Rays that
    miss the ground (sky, far field) keep the source pixel: far away, a small motion barely
    moves them."""

    def __init__(self, intrinsics: np.ndarray, extrinsics: np.ndarray, height: int, width: int,
                 max_distance: float = 150.0) -> None:
        self.k = np.asarray(intrinsics, np.float64)
        t = np.asarray(extrinsics, np.float64)
        self.r, self.t = t[:3, :3], t[:3, 3]
        v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
        rays_c = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(self.k).T  # (H, W, 3)
        rays_e = rays_c @ self.r.T
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = -self.t[2] / rays_e[..., 2]
        ground = self.t + lam[..., None] * rays_e  # (H, W, 3)
        dist = np.linalg.norm(ground[..., :2] - self.t[:2], axis=-1)
        self.hits = (rays_e[..., 2] < 0) & (dist <= max_distance)
        self.ground = ground[..., :2]
        self.identity = (u - 0.5, v - 0.5)

    def __call__(self, image: np.ndarray, motion) -> np.ndarray:
        dx, dy, dyaw = (float(x) for x in motion[:3])
        p0 = self.ground @ _rotation(dyaw).T + np.array([dx, dy])  # (H, W, 2), z = 0
        p0 = np.concatenate([p0, np.zeros_like(p0[..., :1])], -1)
        pc = (p0 - self.t) @ self.r  # into the source camera: R^T (p - t)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = pc @ self.k.T
            u, v = uv[..., 0] / uv[..., 2] - 0.5, uv[..., 1] / uv[..., 2] - 0.5
        ok = self.hits & (pc[..., 2] > 1e-3)
        map_x = np.where(ok, u, self.identity[0]).astype(np.float32)
        map_y = np.where(ok, v, self.identity[1]).astype(np.float32)
        return cv2.remap(np.asarray(image), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def class_counts(pred: np.ndarray, target: np.ndarray) -> tuple[list[int], list[int]]:
    """Per-class |pred ∩ target| and |pred ∪ target| of two class rasters (pooled later)."""
    p, t = np.asarray(pred).ravel(), np.asarray(target).ravel()
    inter = np.bincount(p[p == t], minlength=NUM_CLASSES)[:NUM_CLASSES]
    pc = np.bincount(p, minlength=NUM_CLASSES)[:NUM_CLASSES]
    tc = np.bincount(t, minlength=NUM_CLASSES)[:NUM_CLASSES]
    return inter.tolist(), (pc + tc - inter).tolist()


def frame_scores(pred_bev, true_bev, pred_rgb, true_rgb, cfg: BEVConfig) -> dict:
    """Scores of one predicted frame: BEV (H, W) class ids, RGB (NCAM, H, W, 3) uint8."""
    inter, union = class_counts(pred_bev, true_bev)
    pp, tp = lane_pose(pred_bev, cfg.resolution, cfg.ego_row), lane_pose(true_bev, cfg.resolution, cfg.ego_row)
    # compared only when both read the same thing: a lane from its markings, or the road from its edges
    same = pp is not None and tp is not None and pp.basis == tp.basis
    lane = None if not same else {
        "lateral_err_m": abs(pp.lateral_m - tp.lateral_m), "heading_err_deg": abs(pp.heading_deg - tp.heading_deg)}
    if lane is not None:
        lane = {k: round(v, 4) for k, v in lane.items()}
    return {"inter": inter, "union": union, "psnr_db": round(psnr(pred_rgb, true_rgb), 4),
            "ssim": round(ssim(pred_rgb, true_rgb), 5), "lane": lane}


@dataclass(frozen=True)
class CollisionReader:
    """Reads a predicted collision from a sequence of BEV rasters (see the module docstring).

    ``footprint`` (H, W) bool is the ego's box (fixed in an ego-centred raster: the real
    frame's ``ego`` pixels). The gap is measured between pixel edges: a vehicle pixel next
    to the box is 0 m away."""

    resolution: float
    contact_m: float = 0.25  # a vehicle this close to the ego's box is a collision [m]
    ttc_s: float = 0.0  # a time to collision below this is a collision about to happen [s]; 0 = off
    corridor_m: float = 1.5  # half-width of the corridor ahead the TTC reads [m]
    dt: float = 0.1

    def gaps(self, bev: np.ndarray, footprint: np.ndarray, dist: np.ndarray | None = None) -> tuple[float, float]:
        """(gap to the nearest vehicle pixel, gap to the nearest one in the corridor ahead) [m];
        inf when there is none."""
        bev = np.asarray(bev)
        vehicle = (bev == VEHICLE) & ~footprint
        if dist is None:
            dist = cv2.distanceTransform((~footprint).astype(np.uint8), cv2.DIST_L2, 5)
        if (np.asarray(bev)[footprint] == VEHICLE).any():
            near = 0.0
        else:
            near = float(max(dist[vehicle].min() - 1.0, 0.0) * self.resolution) if vehicle.any() else math.inf
        rows = np.nonzero(footprint)[0]
        if len(rows) == 0:
            return near, math.inf
        w = bev.shape[1]
        centre = (np.arange(w) + 0.5 - w / 2.0) * self.resolution
        in_corridor = np.abs(centre) <= self.corridor_m
        ahead = vehicle[: rows.min(), :] & in_corridor[None, :]
        r = np.nonzero(ahead.any(axis=1))[0]
        front = float((rows.min() - r.max() - 1) * self.resolution) if len(r) else math.inf
        return near, front

    def fires(self, gap_m: float | None, ttc_s: float | None) -> bool:
        """Whether one frame's reading (None = no vehicle / not closing) is a collision."""
        return (gap_m is not None and gap_m <= self.contact_m) or (
            self.ttc_s > 0 and ttc_s is not None and ttc_s <= self.ttc_s)

    def first_collision(self, gaps, ttcs) -> int | None:
        """1-based index of the first frame read as a collision, or None."""
        return next((j + 1 for j, (g, t) in enumerate(zip(gaps, ttcs)) if self.fires(g, t)), None)

    def read(self, bevs: np.ndarray, footprint: np.ndarray) -> dict:
        """Per frame of ``bevs`` (K, H, W): the gap, the TTC ahead (inf = none), and whether a
        collision is read."""
        footprint = np.asarray(footprint, bool)
        dist = cv2.distanceTransform((~footprint).astype(np.uint8), cv2.DIST_L2, 5)
        near, ttc, fired = [], [], []
        prev_front = math.inf
        for bev in bevs:
            g, front = self.gaps(bev, footprint, dist)
            closing = (prev_front - front) / self.dt if math.isfinite(prev_front) and math.isfinite(front) else 0.0
            t = front / closing if closing > 1e-6 else math.inf
            near.append(g)
            ttc.append(t)
            fired.append(bool(g <= self.contact_m or t <= self.ttc_s))
            prev_front = front
        return {"gap_m": near, "ttc_s": ttc, "collision": fired}
