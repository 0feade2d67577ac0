"""Bird's-eye-view rasters: semantic classes (BEV_CLASSES) and the binary route.

Both are ego-centred and heading-aligned (up = ego forward, right = ego right),
through ``BEVConfig.ego_to_pixel``. Road elements are culled to the raster by
their bounding boxes (``wmgen.sim.geometry.packed_road``) and what is left is
moved into pixels with one matmul per element kind, then drawn with OpenCV:
road surfaces, then markings, then vehicles as rotated rectangles, the ego last.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from wmgen.sim.config import BEV_CLASSES, BEVConfig
from wmgen.sim.geometry import MARKING_WIDTH, PackedRoad, packed_road
from wmgen.sim.state import SceneState

OFF_ROAD, ROAD, MARKING, VEHICLE, EGO = range(5)
assert BEV_CLASSES[EGO] == "ego" and BEV_CLASSES[MARKING] == "lane_marking"

ROUTE_WIDTH = 2.0  # drawn width of the route polyline [m]
_SHIFT = 3  # sub-pixel bits for cv2 drawing
_SCALE = float(1 << _SHIFT)

BEV_COLORS = np.array(
    [[40, 40, 40], [120, 120, 120], [240, 240, 240], [40, 110, 230], [230, 60, 50]], dtype=np.uint8
)  # (5, 3) RGB per class, for colorize_bev
ROUTE_COLOR = np.array([60, 200, 90], dtype=np.float32)


def _world_to_pixel(cfg: BEVConfig, scene: SceneState) -> tuple[np.ndarray, np.ndarray]:
    """Affine (A (2, 2), b (2,)) with (row, col) = xy_W @ A + b, in cv2 fixed-point units (x _SCALE).

    Drawing happens in a transposed buffer (cv2 x = row): roads run mostly along the
    ego's heading, i.e. along the rows, and cv2.fillPoly is ~200x slower on polygons
    that reach far beyond the image in y than in x (a 10 km lane is 20000 px long).
    """
    x, y, yaw = (float(v) for v in scene.ego_pose)
    c, s = math.cos(yaw), math.sin(yaw)
    to_ego = np.array([[c, -s], [s, c]])  # xy_W row-vector @ to_ego = ego xy (rotation by -yaw)
    # ego -> pixel: col = size/2 - y_e / res, row = ego_row * size - x_e / res
    to_pix = np.array([[0.0, -1.0], [-1.0, 0.0]]) / cfg.resolution
    a = to_ego @ to_pix * _SCALE
    b = (np.array([cfg.size / 2.0, cfg.ego_row * cfg.size]) - np.array([x, y]) @ to_ego @ to_pix) * _SCALE
    # pixel centres sit at +0.5 in ego_to_pixel; cv2 puts pixel centres at integers
    b = b - 0.5 * _SCALE
    return a[:, ::-1].copy(), b[::-1].copy()  # swap to (row, col)


def _fixed(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """World points (..., 2) to cv2 fixed-point pixel coordinates (..., 2) int32."""
    return np.round(points @ a + b).astype(np.int32)


def _box_corners(xy: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """World corners (N, 4, 2) of oriented rectangles."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    lx = np.array([1, 1, -1, -1.0]) * (length[:, None] / 2)  # (N, 4)
    ly = np.array([1, -1, -1, 1.0]) * (width[:, None] / 2)
    return np.stack([xy[:, :1] + c * lx - s * ly, xy[:, 1:] + s * lx + c * ly], axis=-1)


def render_bev(bev_cfg: BEVConfig, scene: SceneState) -> np.ndarray:
    """Semantic BEV (size, size) uint8 of ``scene``: classes 0..4 (BEV_CLASSES)."""
    size, res = bev_cfg.size, bev_cfg.resolution
    out = np.zeros((size, size), np.uint8)  # transposed: out[col, row]
    a, b = _world_to_pixel(bev_cfg, scene)
    centre = np.asarray(scene.ego_pose[:2], dtype=np.float64)
    radius = bev_cfg.extent_m * math.sqrt(2.0) + 1.0  # covers the raster at any heading
    pk = packed_road(scene.road)

    near = PackedRoad.near(pk.surf_bbox, centre, radius)
    if len(near):
        pts = np.split(_fixed(pk.surf_points, a, b), pk.surf_splits)  # one matmul for all surfaces
        for i in near:  # one fill per lane: overlapping lanes must not cancel (even-odd fill)
            cv2.fillPoly(out, [pts[i]], ROAD, cv2.LINE_8, _SHIFT)
    thick = max(1, int(round(MARKING_WIDTH / res)))
    lines = []
    near = PackedRoad.near(pk.line_bbox, centre, radius)
    if len(near):
        pts = np.split(_fixed(pk.line_points, a, b), pk.line_splits)
        lines += [pts[i] for i in near]
    near = PackedRoad.near(pk.dash_bbox, centre, radius)
    if len(near):
        lines += list(_fixed(pk.dashes[near], a, b))  # (2, 2) each
    if lines:
        cv2.polylines(out, lines, False, MARKING, thick, cv2.LINE_8, _SHIFT)

    veh = np.asarray(scene.vehicles, dtype=np.float64).reshape(-1, 5)
    if len(veh):
        close = np.flatnonzero(np.hypot(*(veh[:, :2] - centre).T) < radius + veh[:, 3])
        if len(close):
            v = veh[close]
            for poly in _fixed(_box_corners(v[:, :2], v[:, 2], v[:, 3], v[:, 4]), a, b):
                cv2.fillConvexPoly(out, poly, VEHICLE, cv2.LINE_8, _SHIFT)
    ego = _box_corners(centre[None], np.asarray(scene.ego_pose[2:3], dtype=np.float64),
                       np.asarray(scene.ego_size[:1], dtype=np.float64), np.asarray(scene.ego_size[1:2], dtype=np.float64))
    cv2.fillConvexPoly(out, _fixed(ego[0], a, b), EGO, cv2.LINE_8, _SHIFT)
    return np.ascontiguousarray(out.T)


def render_route(bev_cfg: BEVConfig, scene: SceneState) -> np.ndarray:
    """Route raster (size, size) uint8 in {0, 1}: the route polyline, about ROUTE_WIDTH wide."""
    out = np.zeros((bev_cfg.size, bev_cfg.size), np.uint8)  # transposed, like render_bev
    route = np.asarray(scene.route, dtype=np.float64).reshape(-1, 2)
    if len(route) == 0:
        return out
    a, b = _world_to_pixel(bev_cfg, scene)
    thick = max(1, int(round(ROUTE_WIDTH / bev_cfg.resolution)))
    pts = _fixed(route, a, b)
    if len(pts) == 1:
        cv2.circle(out, tuple(int(v) for v in pts[0]), int(thick * _SCALE / 2), 1, -1, cv2.LINE_8, _SHIFT)
    else:
        cv2.polylines(out, [pts], False, 1, thick, cv2.LINE_8, _SHIFT)
    return np.ascontiguousarray(out.T)


def colorize_bev(bev: np.ndarray, route: np.ndarray | None = None) -> np.ndarray:
    """RGB picture (H, W, 3) uint8 of a class raster, with the route blended on top if given."""
    bev = np.asarray(bev)
    if bev.min() < 0 or bev.max() >= len(BEV_COLORS):
        raise ValueError(f"colorize_bev: classes must be in 0..{len(BEV_COLORS) - 1}, got {bev.min()}..{bev.max()}")
    rgb = BEV_COLORS[bev.astype(np.intp)]  # (H, W, 3)
    if route is not None:
        on = (np.asarray(route) > 0) & (bev < VEHICLE)  # vehicles stay visible above the route
        rgb = rgb.copy()
        rgb[on] = (0.45 * rgb[on] + 0.55 * ROUTE_COLOR).astype(np.uint8)
    return rgb

