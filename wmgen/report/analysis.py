"""What a decoded BEV says about the ego: lateral offset and heading in its lane, and
whether another vehicle overlaps the ego's footprint (a predicted collision).

The BEV raster is ego-centred and heading-aligned (``wmgen.sim.config.BEVConfig``): up =
ego forward, right = ego right, the ego centre at column ``size / 2`` and row
``ego_row * size`` (continuous pixel coordinates), ``resolution`` metres per pixel. Class
ids are ``BEV_CLASSES`` (0 off_road, 1 road, 2 lane_marking, 3 vehicle, 4 ego).

Lane estimate (``LANE_METHOD`` is the sentence the report prints): in every raster row
from 10 m ahead of the ego centre to 4 m behind it that does not show the ego's own box
(it hides the markings it is near), the nearest lane-marking or off-road pixel left and
right of the ego column bound the ego's lane (vehicles are looked through), rows whose bounded width is not a plausible lane (2.5–6 m) are
dropped, and a straight line fitted to the remaining rows' midpoints gives the lateral
offset of the ego from the lane centre (at the ego's row, + = ego left of centre) and the
heading error (+ = ego turned left of the lane direction). Where no row is bounded by
markings, the off-road edges bound the road instead (``basis="road"``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

OFF_ROAD, ROAD, MARKING, VEHICLE, EGO = range(5)
AHEAD_M, BEHIND_M = 10.0, 4.0  # the band of rows the lane is estimated from
LANE_WIDTH_RANGE_M = (2.5, 6.0)  # highway-env lanes are 4 m wide
ROAD_WIDTH_RANGE_M = (2.5, 30.0)  # the road fallback: one to several lanes
EGO_HALF_WIDTH_M = 1.0  # highway-env's car is 2 m wide
MIN_ROWS = 3
COLLISION_OVERLAP = 0.2  # share of the ego footprint decoded as `vehicle` that counts as a collision
LANE_METHOD = (
    "where the lane is read from each decoded BEV: in every raster row from 10 m ahead of the ego to 4 m "
    "behind that does not show the ego's own box, the nearest lane-marking or off-road pixel left and right of the fixed ego column bound its "
    "lane (rows 2.5-6 m wide kept), and a line fitted to their midpoints gives the ego's lateral offset "
    "from the lane centre and its heading error; where no markings are decoded the road edges stand in "
    "(recovered then = heading within the limit and the ego inside the road)."
)


@dataclass(frozen=True)
class LanePose:
    lateral_m: float  # + = ego left of the lane (or road) centre
    heading_deg: float  # + = ego heading turned left of the lane direction
    rows: int  # raster rows the estimate used
    basis: str = "lane"  # "lane": bounded by lane markings; "road": no markings, by the road edges
    half_width_m: float = 2.0  # half the bounded width (lane or road)


def _row_bounds(row: np.ndarray, c0: int, boundary_classes: tuple[int, ...]) -> tuple[int, int] | None:
    """Indices of the nearest boundary pixel left (< c0) and right (>= c0) of the ego column."""
    boundary = np.isin(row, boundary_classes)
    left = np.flatnonzero(boundary[:c0])
    right = np.flatnonzero(boundary[c0:])
    if len(left) == 0 or len(right) == 0:
        return None
    return int(left[-1]), int(right[0]) + c0


def _fit(bev, resolution, r_top, r_bot, c0, classes, width_range):
    lo, hi = width_range
    rows, centres, widths = [], [], []
    for r in range(r_top, r_bot):
        if (bev[r] == EGO).any():
            continue  # the ego's box is drawn over whatever marking it is near: the row is not read
        b = _row_bounds(bev[r], c0, classes)
        if b is None:
            continue
        width_m = (b[1] - b[0] - 1) * resolution  # the free pixels between the two boundaries
        if not lo <= width_m <= hi:
            continue
        rows.append(r + 0.5)  # pixel centre
        centres.append((b[0] + b[1]) / 2.0 + 0.5)
        widths.append(width_m)
    if len(rows) < MIN_ROWS or max(rows) - min(rows) < 2:
        return None
    return np.asarray(rows), np.asarray(centres), float(np.median(widths))


def lane_pose(bev: np.ndarray, resolution: float, ego_row: float) -> LanePose | None:
    """The ego's pose in its lane from one class raster (H, W); None when no lane is visible.

    Falls back to the road edges (``basis="road"``) when no row is bounded by lane markings
    (decoders of weakly trained models often draw the road without its markings).
    """
    bev = np.asarray(bev)
    h, w = bev.shape
    r_ego = ego_row * h  # continuous row of the ego centre
    c_ego = w / 2.0
    c0 = math.floor(c_ego)
    r_top = max(0, math.floor(r_ego - AHEAD_M / resolution))
    r_bot = min(h, math.ceil(r_ego + BEHIND_M / resolution))
    basis = "lane"
    fit = _fit(bev, resolution, r_top, r_bot, c0, (MARKING, OFF_ROAD), LANE_WIDTH_RANGE_M)
    if fit is None:
        basis = "road"
        fit = _fit(bev, resolution, r_top, r_bot, c0, (OFF_ROAD,), ROAD_WIDTH_RANGE_M)
    if fit is None:
        return None
    rows, centres, width = fit
    slope, intercept = np.polyfit(rows, centres, 1)  # col = slope * row + intercept
    centre_at_ego = slope * r_ego + intercept
    # the lane runs up the raster; one row forward moves the centre by -slope columns, i.e.
    # +slope·res metres to the left: the lane points atan(slope) left of the ego's heading
    return LanePose(
        lateral_m=float((centre_at_ego - c_ego) * resolution),
        heading_deg=float(-math.degrees(math.atan(slope))),
        rows=len(rows), basis=basis, half_width_m=width / 2.0,
    )


def back_in_lane(p: LanePose, lateral_m: float, heading_deg: float) -> bool:
    """The recovery test of one step: near a lane centre and aligned with it; on a road-only
    estimate (no markings), aligned with the road and the ego box inside it."""
    if abs(p.heading_deg) >= heading_deg:
        return False
    if p.basis == "lane":
        return abs(p.lateral_m) < lateral_m
    return abs(p.lateral_m) < p.half_width_m - EGO_HALF_WIDTH_M


def ego_footprint(bev: np.ndarray) -> np.ndarray:
    """Boolean mask (H, W) of the ego's box in a real BEV raster."""
    return np.asarray(bev) == EGO


def collision_overlap(bev: np.ndarray, footprint: np.ndarray) -> float:
    """Share of the ego footprint that a (decoded) raster labels `vehicle`."""
    n = int(footprint.sum())
    if n == 0:
        return 0.0
    return float((np.asarray(bev)[footprint] == VEHICLE).sum() / n)


def recovery_in_imagination(
    poses: list[LanePose | None], collided: list[bool], push_end: int,
    lateral_m: float, heading_deg: float,
) -> dict:
    """Did the imagined ego get back into a lane after the push, with no predicted collision?

    ``push_end``: first imagined step after the push. Recovered = some step >= push_end has
    |lateral| < lateral_m and |heading| < heading_deg, and no predicted collision happens
    up to it. Unknown when the lane is not visible in any decoded frame after the push.
    """
    first_hit = next((k for k, c in enumerate(collided) if c), None)
    seen = [k for k in range(push_end, len(poses)) if poses[k] is not None]
    back = [k for k in seen if back_in_lane(poses[k], lateral_m, heading_deg)]
    lat = [abs(p.lateral_m) for p in poses if p is not None]
    out = {
        "lane_visible_steps": len(seen),
        "peak_lateral_m": float(max(lat)) if lat else None,
        "predicted_collision_step": first_hit,
        "basis": "lane" if any(poses[k].basis == "lane" for k in seen) else ("road" if seen else None),
        "steps_to_recover": None,
        "recovered": None,
    }
    if back and (first_hit is None or first_hit > back[0]):
        out.update(recovered=True, steps_to_recover=back[0] - push_end)
    elif first_hit is not None or seen:
        out["recovered"] = False
    return out
