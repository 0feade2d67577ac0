"""BEV and route rasters on hand-made scenes: classes at hand-computed pixels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from _sensor_scenes import scene, straight_road
from wmgen.sim.bev import EGO, MARKING, OFF_ROAD, ROAD, VEHICLE, colorize_bev, render_bev, render_route
from wmgen.sim.config import BEVConfig

CFG = BEVConfig(size=64, resolution=0.5, ego_row=0.75)  # ego centre at (col 32, row 48)


def px(x_ego: float, y_ego: float) -> tuple[int, int]:
    """(row, col) of the pixel containing an ego-frame point, by hand: col = 32 - y/0.5, row = 48 - x/0.5."""
    return int(math.floor(48 - x_ego / 0.5)), int(math.floor(32 - y_ego / 0.5))


def test_road_marking_offroad_classes():
    bev = render_bev(CFG, scene())
    assert bev.shape == (64, 64) and bev.dtype == np.uint8
    assert bev[px(10.2, -4.1)] == ROAD  # right lane centre
    assert bev[px(10.2, 0.9)] == ROAD  # ego lane, beside the ego
    assert bev[px(10.2, 5.1)] == OFF_ROAD  # left of the left edge (y=2)
    assert bev[px(10.2, -9.1)] == OFF_ROAD  # right of the right edge (y=-6)
    assert bev[px(10.2, 2.0)] == MARKING  # solid left edge
    assert bev[px(10.2, -6.0)] == MARKING  # solid right edge
    # the dashed centre line: dashes and gaps alternate with highway-env's 4.33 m period
    column = bev[:48, px(0, -2.0)[1]]
    assert (column == MARKING).sum() > 10 and (column == ROAD).sum() > 3


def test_vehicle_and_ego_cells():
    bev = render_bev(CFG, scene(vehicles_ego=[(10.0, 0.0, 0.0, 4.0, 2.0)]))
    assert bev[px(10.2, 0.2)] == VEHICLE and bev[px(8.2, -0.8)] == VEHICLE and bev[px(11.8, 0.8)] == VEHICLE
    assert bev[px(12.4, 0.0)] != VEHICLE and bev[px(10.0, 1.4)] != VEHICLE
    assert bev[px(0.2, 0.2)] == EGO and bev[px(-2.3, -0.8)] == EGO and bev[px(2.3, 0.8)] == EGO
    assert bev[px(3.0, 0.0)] != EGO


def test_heading_aligned_and_rotated_boxes():
    # ego facing +y_W: a vehicle 10 m further along +y_W is straight ahead (up in the raster)
    yaw = math.pi / 2
    sc = scene(ego=(50.0, -2.0, yaw), vehicles_ego=[(10.0, 0.0, math.pi / 2, 4.0, 2.0)])
    bev = render_bev(CFG, sc)
    assert bev[px(10.2, 0.2)] == VEHICLE
    assert bev[px(10.2, 1.8)] == VEHICLE and bev[px(10.2, -1.8)] == VEHICLE  # rotated 90°: 4 m across
    assert bev[px(11.7, 0.0)] != VEHICLE  # only 2 m along
    assert bev[px(0.2, 0.2)] == EGO


def test_ego_drawn_last_over_an_overlapping_vehicle():
    bev = render_bev(CFG, scene(vehicles_ego=[(0.5, 0.0, 0.0, 5.0, 2.0)]))
    assert bev[px(0.2, 0.2)] == EGO and bev[px(2.8, 0.2)] == VEHICLE


def test_route_raster():
    route = np.stack([np.linspace(0.0, 30.0, 16), np.zeros(16)], axis=1)  # straight ahead, world = ego frame
    r = render_route(CFG, scene(route=route))
    assert r.dtype == np.uint8 and set(np.unique(r)) <= {0, 1}
    assert r[px(10.2, 0.2)] == 1 and r[px(20.2, -0.2)] == 1
    assert r[px(10.2, 3.1)] == 0 and r[px(10.2, -3.1)] == 0
    width = int(r[px(10.2, 0.0)[0]].sum())
    assert 3 <= width <= 5  # about 2 m at 0.5 m/px
    assert render_route(CFG, scene()).sum() == 0  # no route, empty raster


def test_colorize_bev():
    sc = scene(vehicles_ego=[(10.0, 0.0, 0.0, 4.0, 2.0)], route=[[0, 0], [20, 0]])
    bev, route = render_bev(CFG, sc), render_route(CFG, sc)
    rgb = colorize_bev(bev, route)
    assert rgb.shape == (64, 64, 3) and rgb.dtype == np.uint8
    plain = colorize_bev(bev)
    assert not np.array_equal(rgb, plain)  # the route shows
    assert np.array_equal(rgb[px(10.2, 0.2)], plain[px(10.2, 0.2)])  # but not over vehicles
    with pytest.raises(ValueError, match="classes"):
        colorize_bev(np.full((4, 4), 9, np.uint8))


def test_long_road_is_culled_not_skipped():
    # a 20 km road far from the origin: the ego 15 km along it still sees road and dashes
    road = straight_road(x0=-5000.0, x1=15000.0)
    bev = render_bev(CFG, scene(ego=(14000.0, 0.0, 0.0), road=road))
    assert bev[px(10.2, -4.1)] == ROAD and (bev == MARKING).sum() > 50
