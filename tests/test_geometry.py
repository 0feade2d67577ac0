"""Road geometry extraction from real highway-env networks (W frame: y flipped) and its caches."""

from __future__ import annotations

import gymnasium as gym
import highway_env  # noqa: F401  (registers the envs)
import numpy as np
import pytest

from _sensor_scenes import straight_road
from wmgen.sim.geometry import (
    STRIPE_LENGTH, STRIPE_SPACING, extract_road_geometry, ground_raster, packed_road,
)


def network(env_id: str):
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    return env.road.network


def test_highway_lanes_in_world_frame():
    net = network("highway-v0")
    road = extract_road_geometry(net)
    assert len(road.surfaces) == 4
    # highway-env lane i has its centre at y_hw = 4 i; in W that is y = -4 i, so lane 0 is the left-most
    for i, poly in enumerate(road.surfaces):
        assert poly.shape == (4, 2)  # straight lanes: just the ends
        np.testing.assert_allclose([poly[:, 1].min(), poly[:, 1].max()], [-4 * i - 2, -4 * i + 2], atol=1e-9)
        np.testing.assert_allclose([poly[:, 0].min(), poly[:, 0].max()], [0.0, 10000.0], atol=1e-6)
    lane = net.get_lane(("0", "1", 2))
    hw = lane.position(123.0, 0.0)
    assert hw[1] == pytest.approx(8.0)  # highway-env's own coordinates
    assert road.surfaces[2][:, 1].min() < -hw[1] < road.surfaces[2][:, 1].max()
    # edges are solid, the 3 inner borders dashed with highway-env's spacing
    edges = sorted(float(line[0, 1]) for line in road.solid_lines)
    np.testing.assert_allclose(edges, [-14.0, 2.0])
    d = road.dashes
    assert d.shape[1:] == (2, 2)
    assert sorted(np.unique(np.round(d[:, 0, 1], 6))) == [-10.0, -6.0, -2.0]
    lengths = np.linalg.norm(d[:, 1] - d[:, 0], axis=1)
    assert (lengths <= STRIPE_LENGTH + 1e-6).all() and (lengths > 0.5 * STRIPE_LENGTH).all()  # clipped at lane ends
    assert (np.abs(lengths - STRIPE_LENGTH) < 1e-6).sum() >= len(d) - 3
    starts = np.sort(d[d[:, 0, 1] == -2.0][:, 0, 0])
    np.testing.assert_allclose(np.diff(starts), STRIPE_SPACING, atol=1e-6)
    assert len(d) == pytest.approx(3 * 10000 / STRIPE_SPACING, rel=0.01)  # no duplicated shared borders


def test_roundabout_curves_sampled_and_flipped():
    net = network("roundabout-v0")
    road = extract_road_geometry(net)
    lanes = net.lanes_dict()
    assert len(road.surfaces) == len(lanes)
    for poly, lane in zip(road.surfaces, lanes.values()):
        assert np.isfinite(poly).all()
        # the first vertex is the left border (r = -w/2) at s = 0, with y flipped
        p = lane.position(0.0, -lane.width_at(0.0) / 2)
        np.testing.assert_allclose(poly[0], [p[0], -p[1]], atol=1e-9)
        if type(lane).__name__ == "CircularLane":
            k = len(poly) // 2
            step = np.linalg.norm(np.diff(poly[:k], axis=0), axis=1)
            assert step.max() < 1.6  # ~1 m along the centre line
    assert len(road.dashes) > 0 and len(road.solid_lines) > 0


def test_racetrack_and_empty_network():
    road = extract_road_geometry(network("racetrack-v0"))
    assert len(road.surfaces) > 10 and road.dashes.ndim == 3
    with pytest.raises(ValueError, match="no lanes"):
        extract_road_geometry(type("Empty", (), {"lanes_dict": lambda self: {}})())


def test_packed_and_raster_caches_by_identity():
    road = straight_road()
    assert packed_road(road) is packed_road(road)
    assert packed_road(straight_road()) is not packed_road(road)
    pk = packed_road(road)
    near = pk.near(pk.dash_bbox, np.array([0.0, 0.0]), 10.0)
    assert 0 < len(near) < 10 and (np.abs(pk.dashes[near][:, :, 0]) < 14).all()
    r = ground_raster(road, 0.1)
    assert r is ground_raster(road, 0.1)
    col, row = np.round(r.world_to_raster(np.array([[10.0, -4.0], [10.0, 3.5], [10.0, 2.0]]))).astype(int).T
    assert r.image[row[0], col[0], 0] == 255 and r.image[row[0], col[0], 1] == 0  # road, no paint
    assert r.image[row[1], col[1], 0] == 0  # off road
    assert r.image[row[2], col[2], 1] > 0  # the solid left edge
    with pytest.raises(ValueError, match="cell"):
        ground_raster(road, 0.0)
