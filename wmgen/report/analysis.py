"""What a decoded BEV says about the ego: lateral offset and heading in its lane, and
whether another vehicle overlaps the ego's footprint (a predicted collision).

The BEV raster is ego-centred and heading-aligned (``wmgen.sim.config.BEVConfig``): up =
ego forward, right = ego right, the ego centre at column ``size / 2`` and row
``ego_row * size`` (continuous pixel coordinates), ``resolution`` metres per pixel. Class
ids are ``BEV_CLASSES`` (0 off_road, 1 road, 2 lane_marking, 3 vehicle, 4 ego).

Lane estimate (``LANE_METHOD`` is the sentence the report prints): in every raster row
from 10 m ahead of the ego centre to 4 m behind it that does not show the ego's own box
(it hides the markings it is near), the nearest lane-marking or off-road pixel left and
right of the ego column bound the ego's lane (vehicles are looked through), rows whose
bounded width is not a plausible lane (2.5–6 m) are dropped, and a straight line fitted to
the remaining rows' midpoints gives the lateral offset of the ego from the lane centre (at
the ego's row, + = ego left of centre) and the heading error (+ = ego turned left of the
lane direction). The nearest off-road pixels alone bound the road the same way
(``LanePose.road_edges_m``); where no row is bounded by markings, that road reading is all
there is (``basis="road"``, its offset measured from the road's centre).

Offset from the start lane: a road's centre is not a lane's (on a 3-lane highway the ego in
an outer lane sits 4 m from it), and the lane nearest the ego changes when the ego changes
lane. ``start_lane`` therefore fixes the lane the ego was in at the push, from the real BEV
of that frame, as the distance of its centre from the nearer road edge, and
``offset_from_start_lane`` measures every later reading from that lane: from its own
markings where they are decoded and bound it, else from the point at that distance from
the same road edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

OFF_ROAD, ROAD, MARKING, VEHICLE, EGO = range(5)
AHEAD_M, BEHIND_M = 10.0, 4.0  # the band of rows the lane is estimated from
LANE_WIDTH_RANGE_M = (2.5, 6.0)  # highway-env lanes are 4 m wide
ROAD_WIDTH_RANGE_M = (2.5, 30.0)  # the road fallback: one to several lanes
MIN_ROWS = 3
COLLISION_OVERLAP = 0.2  # share of the ego footprint decoded as `vehicle` that counts as a collision
LANE_METHOD = (
    "where the lane is read from each decoded BEV: in every raster row from 10 m ahead of the ego to 4 m "
    "behind that does not show the ego's own box, the nearest lane-marking or off-road pixel left and right of "
    "the fixed ego column bound its lane (rows 2.5-6 m wide kept), and a line fitted to their midpoints gives "
    "the ego's lateral offset from the lane centre and its heading error; the offset is always measured from "
    "the lane the ego was in at the push (read from the real BEV of that frame as the distance of its centre "
    "from the nearer road edge): from that lane's markings where they are decoded, else from the point at "
    "that distance from the decoded road edge."
)


@dataclass(frozen=True)
class LanePose:
    lateral_m: float  # + = ego left of the lane (or road) centre
    heading_deg: float  # + = ego heading turned left of the lane direction
    rows: int  # raster rows the estimate used
    basis: str = "lane"  # "lane": bounded by lane markings; "road": no markings, by the road edges;
    # "edge": the start lane placed from a road edge (offset_from_start_lane)
    half_width_m: float = 2.0  # half the bounded width (lane or road)
    road_edges_m: tuple[float, float] | None = None  # (left, right) road edge at the ego's row, m right of the ego


@dataclass(frozen=True)
class StartLane:
    """The lane the ego was in at the push (or at the start): where its centre lies from
    the nearer road edge, read from a real BEV (markings and edges both drawn)."""

    edge: int | None  # 0: placed from the left road edge, 1: from the right one; None: no edge was seen
    centre_from_edge_m: float  # lane centre minus that edge, metres rightwards (+ from the left edge)
    half_width_m: float  # half the lane's width


def _row_bounds(row: np.ndarray, c0: int, boundary_classes: tuple[int, ...]) -> tuple[int, int] | None:
    """Indices of the nearest boundary pixel left (< c0) and right (>= c0) of the ego column."""
    boundary = np.isin(row, boundary_classes)
    left = np.flatnonzero(boundary[:c0])
    right = np.flatnonzero(boundary[c0:])
    if len(left) == 0 or len(right) == 0:
        return None
    return int(left[-1]), int(right[0]) + c0


def _fit(bev, resolution, r_top, r_bot, c0, classes, width_range):
    """Rows (pixel centres) and the continuous columns of their left and right bounds (the
    free pixels between the boundaries), for rows of plausible width; None if too few."""
    lo, hi = width_range
    rows, lefts, rights = [], [], []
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
        lefts.append(b[0] + 1.0)
        rights.append(float(b[1]))
    if len(rows) < MIN_ROWS or max(rows) - min(rows) < 2:
        return None
    return np.asarray(rows), np.asarray(lefts), np.asarray(rights)


def _line(rows: np.ndarray, cols: np.ndarray, r_ego: float, c_ego: float, resolution: float) -> tuple[float, float]:
    """A straight line through (row, col) points: (where it crosses the ego's row, in metres right
    of the ego; its heading relative to the ego's, degrees, + = turned left)."""
    slope, intercept = np.polyfit(rows, cols, 1)  # col = slope * row + intercept
    # the lane runs up the raster; one row forward moves the line by -slope columns, i.e.
    # +slope·res metres to the left: it points atan(slope) left of the ego's heading
    return float((slope * r_ego + intercept - c_ego) * resolution), float(-math.degrees(math.atan(slope)))


def lane_pose(bev: np.ndarray, resolution: float, ego_row: float) -> LanePose | None:
    """The ego's pose in its lane from one class raster (H, W); None when no lane is visible.

    Falls back to the road edges (``basis="road"``) when no row is bounded by lane markings
    (decoders of weakly trained models often draw the road without its markings). The road
    edges (``road_edges_m``) are two lines fitted apart, so that a road widening on one
    side (a junction, another carriageway) leaves the other edge where it is.
    """
    bev = np.asarray(bev)
    h, w = bev.shape
    r_ego = ego_row * h  # continuous row of the ego centre
    c_ego = w / 2.0
    c0 = math.floor(c_ego)
    r_top = max(0, math.floor(r_ego - AHEAD_M / resolution))
    r_bot = min(h, math.ceil(r_ego + BEHIND_M / resolution))
    lane = _fit(bev, resolution, r_top, r_bot, c0, (MARKING, OFF_ROAD), LANE_WIDTH_RANGE_M)
    road = _fit(bev, resolution, r_top, r_bot, c0, (OFF_ROAD,), ROAD_WIDTH_RANGE_M)
    fit, basis = (lane, "lane") if lane is not None else (road, "road")
    if fit is None:
        return None
    rows, lefts, rights = fit
    lateral, heading = _line(rows, (lefts + rights) / 2.0, r_ego, c_ego, resolution)
    edges = None
    if road is not None:
        edges = tuple(_line(road[0], cols, r_ego, c_ego, resolution)[0] for cols in road[1:])
    return LanePose(lateral_m=lateral, heading_deg=heading, rows=len(rows), basis=basis,
                    half_width_m=float(np.median(rights - lefts)) * resolution / 2.0, road_edges_m=edges)


def start_lane(p: LanePose | None) -> StartLane | None:
    """The lane of a real BEV's reading ``p`` as a ``StartLane``; None without a marked lane."""
    if p is None or p.basis != "lane":
        return None
    if p.road_edges_m is None:
        return StartLane(edge=None, centre_from_edge_m=0.0, half_width_m=p.half_width_m)
    from_edge = [p.lateral_m - e for e in p.road_edges_m]  # (+ from the left edge, - from the right one)
    edge = int(abs(from_edge[1]) < abs(from_edge[0]))
    return StartLane(edge=edge, centre_from_edge_m=from_edge[edge], half_width_m=p.half_width_m)


def offset_from_start_lane(p: LanePose | None, lane: StartLane | None) -> LanePose | None:
    """Reading ``p`` re-measured from the start lane: ``lateral_m`` = ego offset from its centre
    (+ = ego left of it); ``basis`` "lane" (its own markings bound it) or "edge" (placed at its
    start distance from the road edge). None when neither places it (or no start lane)."""
    if p is None or lane is None:
        return None
    placed = None
    if lane.edge is not None and p.road_edges_m is not None:
        placed = p.road_edges_m[lane.edge] + lane.centre_from_edge_m
    if p.basis == "lane" and (placed is None or abs(p.lateral_m - placed) < lane.half_width_m):
        return p  # the markings bound the start lane: the sharper reading
    if placed is None:
        return None  # a road reading without an edge to place the lane from, or only another lane's markings
    return replace(p, lateral_m=float(placed), basis="edge")


def offsets_from_push_lane(
    push_bev: np.ndarray, bevs, resolution: float, ego_row: float,
) -> tuple[LanePose | None, StartLane | None, list[LanePose | None]]:
    """The lateral offsets the counterfactuals report: the lane the ego was in at the push, read
    from ``push_bev`` (the real BEV of the frame the push starts after), and every raster of
    ``bevs`` (decoded or real, (H, W) each) read against that lane.

    Returns (the push frame's own reading, its lane, one ``offset_from_start_lane`` per raster).
    """
    start = lane_pose(push_bev, resolution, ego_row)
    lane = start_lane(start)
    return start, lane, [offset_from_start_lane(lane_pose(b, resolution, ego_row), lane) for b in bevs]


def back_in_lane(p: LanePose, lateral_m: float, heading_deg: float) -> bool:
    """The recovery test of one step (``p`` measured from the start lane): near its centre and
    aligned with it."""
    return abs(p.lateral_m) < lateral_m and abs(p.heading_deg) < heading_deg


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
    poses: list[LanePose | None], collided: list[bool], push_end: int | None,
    lateral_m: float, heading_deg: float,
) -> dict:
    """Did the imagined ego get back into its start lane after the push, with no predicted collision?

    ``poses``: readings measured from the start lane (``offset_from_start_lane``).
    ``push_end``: first imagined step after the push; None for a rollout without a steering
    push, which has nothing to recover from: its recovery stays None (only the peak offset,
    the visible steps and any predicted collision are read). Recovered = some step >= push_end
    has |lateral| < lateral_m and |heading| < heading_deg, and no predicted collision happens
    up to it. Unknown when the lane is not visible in any decoded frame after the push.
    """
    first_hit = next((k for k, c in enumerate(collided) if c), None)
    seen = [k for k in range(push_end or 0, len(poses)) if poses[k] is not None]
    lat = [abs(p.lateral_m) for p in poses if p is not None]
    out = {
        "pushed": push_end is not None,
        "lane_visible_steps": len(seen),
        "peak_lateral_m": float(max(lat)) if lat else None,
        "predicted_collision_step": first_hit,
        "basis": "lane" if any(poses[k].basis == "lane" for k in seen) else ("edge" if seen else None),
        "steps_to_recover": None,
        "recovered": None,
    }
    if push_end is None:
        return out
    back = [k for k in seen if back_in_lane(poses[k], lateral_m, heading_deg)]
    if back and (first_hit is None or first_hit > back[0]):
        out.update(recovered=True, steps_to_recover=back[0] - push_end)
    elif first_hit is not None or seen:
        out["recovered"] = False
    return out
