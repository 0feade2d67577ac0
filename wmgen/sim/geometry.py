"""Road geometry: extraction from highway-env and per-sensor packed forms.

* ``extract_road_geometry`` turns a highway-env ``RoadNetwork`` into a plain
  ``RoadGeometry`` in the world frame W (y flipped, see ``wmgen.sim.config``).
* ``packed_road`` concatenates a ``RoadGeometry`` into flat arrays with one
  bounding box per element, so a sensor culls to its view and transforms what
  is left with one matmul per frame (the BEV does this).
* ``ground_raster`` draws the road once into a world-frame coverage raster
  (road, marking) that the camera samples with ``cv2.remap`` every frame.

Both derived forms are cached by the identity of the ``RoadGeometry``: extract it
once per reset and reuse the object.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from wmgen.sim.state import RoadGeometry

STRIPE_LENGTH = 3.0  # dash length [m] (highway-env LaneGraphics.STRIPE_LENGTH)
STRIPE_SPACING = 4.33  # dash period: start-to-start [m] (highway-env LaneGraphics.STRIPE_SPACING)
MARKING_WIDTH = 0.2  # painted line width [m] (highway-env draws 0.3; 0.2 looks closer to real paint)
CURVE_STEP = 1.0  # sampling step along curved lanes [m]

# highway-env LineType values
_NONE, _STRIPED, _CONTINUOUS, _CONTINUOUS_LINE = 0, 1, 2, 3


def _to_world(points_hw: np.ndarray) -> np.ndarray:
    """highway-env (x, y) points (..., 2) to the world frame W (y flipped)."""
    out = np.array(points_hw, dtype=np.float64)
    out[..., 1] *= -1.0
    return out


def _lane_samples(lane) -> np.ndarray:
    """Longitudinal sample positions s (K,) [m]: ends only for straight lanes, ~1 m otherwise."""
    length = float(lane.length)
    if type(lane).__name__ == "StraightLane":
        return np.array([0.0, length])
    n = max(2, int(math.ceil(length / CURVE_STEP)) + 1)
    return np.linspace(0.0, length, n)


def _positions(lane, s: np.ndarray, r: np.ndarray) -> np.ndarray:
    """lane.position(s, r) for arrays (K,) -> (K, 2) highway-env coords; vectorised for straight lanes."""
    if type(lane).__name__ == "StraightLane":
        return lane.start + s[:, None] * lane.direction + r[:, None] * lane.direction_lateral
    return np.array([lane.position(float(a), float(b)) for a, b in zip(s, r)]).reshape(-1, 2)


def _half_widths(lane, s: np.ndarray, side: int) -> np.ndarray:
    """Signed lateral offset (K,) of a border: side 0 = r=-w/2 (left in W), 1 = r=+w/2 (right)."""
    sign = -0.5 if side == 0 else 0.5
    return np.array([sign * float(lane.width_at(float(si))) for si in s])


def _side_points(lane, s: np.ndarray, side: int) -> np.ndarray:
    """Points (K, 2) of one lane border in highway-env coords."""
    return _positions(lane, s, _half_widths(lane, s, side))


def _dashes(lane, side: int) -> np.ndarray:
    """Dashed-marking segments (D, 2, 2) in highway-env coords, spaced like highway-env draws them."""
    length = float(lane.length)
    starts = np.arange(0.0, length, STRIPE_SPACING)  # (D,) aligned to the lane origin
    ends = np.minimum(starts + STRIPE_LENGTH, length)
    keep = ends - starts > 0.5 * STRIPE_LENGTH  # highway-env drops stubs shorter than half a dash
    starts, ends = starts[keep], ends[keep]
    r = _half_widths(lane, starts, side)  # highway-env uses the width at the dash start
    return np.stack([_positions(lane, starts, r), _positions(lane, ends, r)], axis=1)  # (D, 2, 2)


def extract_road_geometry(network) -> RoadGeometry:
    """Road surfaces, solid lines and dashes of a highway-env ``RoadNetwork``, in W.

    One surface polygon per lane; a lane side whose line type is STRIPED gives
    dashes, CONTINUOUS / CONTINUOUS_LINE gives a solid polyline, NONE nothing.
    """
    lanes = network.lanes_dict()
    if not lanes:
        raise ValueError("extract_road_geometry: the road network has no lanes (was the env reset?)")
    surfaces: list[np.ndarray] = []
    solid_lines: list[np.ndarray] = []
    dashes: list[np.ndarray] = []
    seen_dashes: set[bytes] = set()
    for lane in lanes.values():
        s = _lane_samples(lane)
        left, right = _side_points(lane, s, 0), _side_points(lane, s, 1)  # (K, 2) each
        surfaces.append(_to_world(np.concatenate([left, right[::-1]], axis=0)))  # (2K, 2)
        for side, border in ((0, left), (1, right)):
            kind = int(lane.line_types[side]) if lane.line_types is not None else _NONE
            if kind in (_CONTINUOUS, _CONTINUOUS_LINE):
                solid_lines.append(_to_world(border))
            elif kind == _STRIPED:
                d = _dashes(lane, side)
                # adjacent lanes may both mark their shared border: keep each dash once
                keys = [k.tobytes() for k in np.round(d.reshape(-1, 4), 2)]
                fresh = [i for i, k in enumerate(keys) if k not in seen_dashes]
                seen_dashes.update(keys)
                dashes.append(_to_world(d[fresh]))
    dash_arr = np.concatenate(dashes, axis=0) if dashes else np.zeros((0, 2, 2))
    return RoadGeometry(surfaces=surfaces, solid_lines=solid_lines, dashes=dash_arr)


# --------------------------------------------------------------------------- packed form


@dataclass
class PackedRoad:
    """A RoadGeometry as flat arrays with per-element bounding boxes (x0, y0, x1, y1) in W."""

    surf_points: np.ndarray  # (P, 2) all surface vertices, concatenated
    surf_splits: np.ndarray  # (S-1,) split indices into surf_points
    surf_bbox: np.ndarray  # (S, 4)
    line_points: np.ndarray  # (Q, 2)
    line_splits: np.ndarray  # (L-1,)
    line_bbox: np.ndarray  # (L, 4)
    dashes: np.ndarray  # (D, 2, 2)
    dash_bbox: np.ndarray  # (D, 4)

    @staticmethod
    def _pack(polys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not polys:
            return np.zeros((0, 2)), np.zeros(0, dtype=np.int64), np.zeros((0, 4))
        pts = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polys])
        splits = np.cumsum([len(p) for p in polys])[:-1]
        bbox = np.array([[*np.min(p, axis=0), *np.max(p, axis=0)] for p in polys])
        return pts, splits, bbox

    @classmethod
    def from_geometry(cls, road: RoadGeometry) -> "PackedRoad":
        sp, ss, sb = cls._pack(road.surfaces)
        lp, ls, lb = cls._pack(road.solid_lines)
        d = np.asarray(road.dashes, dtype=np.float64).reshape(-1, 2, 2)
        db = np.concatenate([d.min(axis=1), d.max(axis=1)], axis=1)  # (D, 4)
        return cls(sp, ss, sb, lp, ls, lb, d, db)

    @staticmethod
    def near(bbox: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
        """Indices of the boxes (E, 4) that intersect the square center ± radius."""
        cx, cy = center
        hit = (bbox[:, 0] <= cx + radius) & (bbox[:, 2] >= cx - radius)
        hit &= (bbox[:, 1] <= cy + radius) & (bbox[:, 3] >= cy - radius)
        return np.flatnonzero(hit)


class _IdentityCache:
    """Derived data keyed by the identity of a RoadGeometry (holds the last few)."""

    def __init__(self, size: int = 4) -> None:
        self.size = size
        self.items: list[tuple[RoadGeometry, object, object]] = []  # (road, key, value)

    def get(self, road: RoadGeometry, key, build):
        for r, k, v in self.items:
            if r is road and k == key:
                return v
        value = build()
        self.items.append((road, key, value))
        del self.items[: -self.size]
        return value


_PACKED = _IdentityCache()
_RASTERS = _IdentityCache(size=2)


def packed_road(road: RoadGeometry) -> PackedRoad:
    """The cached PackedRoad of ``road``."""
    return _PACKED.get(road, None, lambda: PackedRoad.from_geometry(road))


# --------------------------------------------------------------------------- ground raster


@dataclass
class GroundRaster:
    """World-frame coverage raster: channel 0 road, channel 1 marking, 0..255.

    Pixel (col, row) centre = origin + (col + 0.5, row + 0.5) * cell, i.e. rows
    grow with y_W (the raster is only ever sampled, never shown).
    """

    image: np.ndarray  # (R, C, 2) uint8
    origin: np.ndarray  # (2,) world x, y of the raster's corner [m]
    cell: float  # metres per raster pixel

    def world_to_raster(self, xy: np.ndarray) -> np.ndarray:
        """World points (..., 2) to continuous raster (col, row) for cv2.remap (pixel centres at ints)."""
        return (xy - self.origin) / self.cell - 0.5


_SHIFT = 3  # sub-pixel bits for cv2 drawing


def _draw_pts(xy: np.ndarray, origin: np.ndarray, cell: float) -> np.ndarray:
    return np.round((xy - origin) / cell * (1 << _SHIFT)).astype(np.int32)


def _build_raster(road: RoadGeometry, cell: float, max_pixels: float) -> GroundRaster:
    pk = packed_road(road)
    boxes = [b for b in (pk.surf_bbox, pk.line_bbox, pk.dash_bbox) if len(b)]
    if not boxes:
        return GroundRaster(np.zeros((1, 1, 2), np.uint8), np.zeros(2), cell)
    allb = np.concatenate(boxes)
    lo, hi = allb[:, :2].min(axis=0) - 2.0, allb[:, 2:].max(axis=0) + 2.0
    area = float(np.prod(hi - lo))
    cell = max(cell, math.sqrt(area / max_pixels))  # bound the memory of very long roads
    cols, rows = (int(math.ceil(v)) for v in (hi - lo) / cell)
    image = np.zeros((rows, cols, 2), np.uint8)  # drawn in place: no copy of a raster that can be 40 MB
    for poly in road.surfaces:  # one call per polygon: overlapping lanes must not cancel (even-odd fill)
        cv2.fillPoly(image, [_draw_pts(poly, lo, cell)], (255, 0), cv2.LINE_8, _SHIFT)  # AA would seam shared borders
    thick = max(1, int(round(MARKING_WIDTH / cell)))
    lines = [_draw_pts(p, lo, cell) for p in road.solid_lines]
    lines += list(_draw_pts(pk.dashes, lo, cell))  # (2, 2) each
    if lines:  # paint is on the road: it sets both channels
        cv2.polylines(image, lines, False, (255, 255), thick, cv2.LINE_AA, _SHIFT)
    return GroundRaster(image, lo, cell)


def ground_raster(road: RoadGeometry, cell: float = 0.1, max_pixels: float = 3.0e7) -> GroundRaster:
    """The cached GroundRaster of ``road`` at ``cell`` m/px (coarser if the road is huge)."""
    if cell <= 0:
        raise ValueError(f"ground_raster: cell must be > 0 m/px, got {cell}")
    return _RASTERS.get(road, (cell, max_pixels), lambda: _build_raster(road, cell, max_pixels))
