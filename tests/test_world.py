"""DrivingWorld and the scenario registry: reset/step, frames, determinism, route, scene state."""

from __future__ import annotations

import importlib.util
import math
import sys
import types

import numpy as np
import pytest

from wmgen.sim.scenarios import SCENARIOS, get_scenario, training_scenarios
from wmgen.sim.state import RoadGeometry, SceneState
from wmgen.sim.world import DrivingWorld, StepResult


@pytest.fixture
def road_geometry(monkeypatch):
    """The real ``wmgen.sim.geometry`` when it exists, else a stand-in returning an empty geometry."""
    if importlib.util.find_spec("wmgen.sim.geometry") is None:
        stub = types.ModuleType("wmgen.sim.geometry")
        stub.extract_road_geometry = lambda network: RoadGeometry()
        monkeypatch.setitem(sys.modules, "wmgen.sim.geometry", stub)


def _world(name: str, seed: int = 0) -> DrivingWorld:
    w = DrivingWorld(name, seed)
    w.reset()
    return w


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_every_scenario_resets_and_steps(name):
    w = _world(name, seed=3)
    assert w.steps == 0 and w.time == 0.0
    for _ in range(5):
        r = w.step([0.0, 0.0])
    assert isinstance(r, StepResult)
    assert math.isfinite(r.reward) and r.speed > 0
    assert isinstance(r.crashed, bool) and isinstance(r.on_road, bool) and isinstance(r.terminated, bool)
    assert w.steps == 5 and w.time == pytest.approx(0.5)
    assert w.env.config["simulation_frequency"] == w.env.config["policy_frequency"] == 10
    assert type(w.env.action_type).__name__ == "ContinuousAction"


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_config_is_deterministic_by_seed(name):
    spec = get_scenario(name)
    assert spec.make_config(7) == spec.make_config(7)
    assert spec.make_config(7)["action"]["type"] == "ContinuousAction"


def test_configs_are_randomised():
    highway = {SCENARIOS["highway"].make_config(s)["lanes_count"] for s in range(30)}
    assert highway == {3, 4, 5}
    destinations = {SCENARIOS["intersection"].make_config(s)["wmgen_destination"] for s in range(30)}
    assert destinations == {"o1", "o2", "o3"}


def test_unknown_scenario_lists_known_names():
    with pytest.raises(ValueError, match="unknown scenario 'mars'.*highway.*roundabout"):
        DrivingWorld("mars", 0)


def test_in_training_is_listed():
    assert set(training_scenarios()) <= set(SCENARIOS)
    assert "highway" in training_scenarios()


def _rollout(name: str, seed: int, steps: int) -> list[np.ndarray]:
    w = _world(name, seed)
    actions = np.random.default_rng(0).uniform(-0.2, 0.2, size=(steps, 2))
    out = []
    for a in actions:
        w.step(a)
        others = np.array([[v.position[0], v.position[1], v.speed] for v in w.road.vehicles])
        out.append(np.concatenate([w.ego_pose, others.ravel()]))
    return out


@pytest.mark.parametrize("name", ["highway", "intersection"])
def test_same_seed_same_trajectory(name):
    a, b = _rollout(name, 11, 25), _rollout(name, 11, 25)
    assert all(x.shape == y.shape and np.array_equal(x, y) for x, y in zip(a, b))


def test_different_seed_different_traffic():
    a, b = _rollout("highway", 1, 3), _rollout("highway", 2, 3)
    assert a[-1].shape != b[-1].shape or not np.allclose(a[-1], b[-1])


def test_reset_replays_the_drive():
    w = _world("roundabout", 5)
    first = [w.step([0.1, 0.1]) and w.ego_pose.copy() for _ in range(10)]
    w.reset()
    second = [w.step([0.1, 0.1]) and w.ego_pose.copy() for _ in range(10)]
    np.testing.assert_array_equal(np.array(first), np.array(second))


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_positive_steering_turns_left(sign):
    w = _world("highway", 0)
    x0, y0, yaw0 = w.ego_pose
    lat0 = w.lane_frame()[0]
    for _ in range(5):
        w.step([sign * 0.3, 0.0])
    x1, y1, yaw1 = w.ego_pose
    assert sign * (yaw1 - yaw0) > 0.05  # yaw_W increases for a left (positive) steer
    assert sign * (y1 - y0) > 0.1  # and the car moves towards +y_W (left)
    assert sign * (w.lane_frame()[0] - lat0) > 0.1  # lane_frame's offset: + = left
    assert sign * w.lane_frame()[1] > 0.05


def test_acceleration_sign():
    w = _world("racetrack", 0)
    v0 = w.ego.speed
    for _ in range(5):
        r = w.step([0.0, 1.0])
    assert r.speed == pytest.approx(v0 + 5 * 0.1 * 5.0, abs=1e-6)  # +1 = +5 m/s²


def test_bad_action_and_no_reset():
    w = DrivingWorld("highway", 0)
    with pytest.raises(RuntimeError, match="reset"):
        w.step([0.0, 0.0])
    w.reset()
    with pytest.raises(ValueError, match="steering, acceleration"):
        w.step([0.0])
    with pytest.raises(ValueError):
        w.step([np.nan, 0.0])


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_route_polyline_starts_at_ego_and_goes_ahead(name):
    w = _world(name, seed=2)
    route = w.route_polyline(ahead_m=40.0)
    assert route.ndim == 2 and route.shape[1] == 2 and len(route) >= 2
    x, y, yaw = w.ego_pose
    assert np.linalg.norm(route[0] - [x, y]) < 2.5  # from (the projection of) the ego
    seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
    assert seg.sum() == pytest.approx(40.0, rel=0.1)  # about ahead_m of road
    # straight pieces are exact with their two ends; curves are sampled about every metre
    turn = np.abs(np.diff(np.unwrap(np.arctan2(*np.diff(route, axis=0).T[::-1]))))
    assert np.all((seg[1:] < 1.5) | (turn < 1e-6) | (seg[:-1] < 1.5)) if len(seg) > 1 else True
    ahead = (route[-1] - route[0]) @ np.array([math.cos(yaw), math.sin(yaw)])
    assert ahead > 3.0  # and it leads forward


def test_route_reaches_the_destination():
    w = _world("intersection", 0)
    assert w.route[0][:2] == w.ego.lane_index[:2]
    assert w.route[-1][1] == w.destination
    assert w.remaining_route_m() > 100.0
    # endless routes (no destination) have no end
    assert _world("highway", 0).remaining_route_m() is None


@pytest.mark.parametrize("name", ["highway", "merge", "intersection"])
def test_scene_state_fields(name, road_geometry):
    w = _world(name, seed=4)
    w.step([0.0, 0.0])
    s = w.scene_state()
    assert isinstance(s, SceneState) and isinstance(s.road, RoadGeometry)
    assert s.ego_pose.shape == (3,) and s.ego_size.shape == (2,)
    n = len(w.road.vehicles) - 1 + sum(getattr(o, "solid", False) for o in w.road.objects)
    assert s.vehicles.shape == (n, 5) and s.vehicle_ids.shape == (n,)
    assert len(set(s.vehicle_ids.tolist())) == n
    assert s.route.ndim == 2 and s.route.shape[1] == 2
    np.testing.assert_allclose(s.ego_pose, w.ego_pose)
    # W frame = highway-env with y flipped
    other = next(v for v in w.road.vehicles if v is not w.ego)
    row = s.vehicles[0]
    assert row[0] == pytest.approx(other.position[0]) and row[1] == pytest.approx(-other.position[1])
    assert s.speed == pytest.approx(w.ego.speed)
    assert s.road is w.scene_state().road  # cached per reset


def test_vehicle_ids_are_stable(road_geometry):
    w = _world("highway", 1)
    w.step([0.0, 0.0])
    a = w.scene_state()
    w.step([0.0, 0.0])
    b = w.scene_state()
    np.testing.assert_array_equal(a.vehicle_ids, b.vehicle_ids)
    # the same id follows the same car: it moved by about speed * 0.1 s
    assert np.all(np.abs(b.vehicles[:, 0] - a.vehicles[:, 0]) < 5.0)


def test_intersection_does_not_retune_other_traffic():
    from highway_env.vehicle.behavior import IDMVehicle

    before = (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)
    _world("intersection", 0)
    assert (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN) == before


def test_held_out_traffic_is_out_of_training_and_denser_or_slower():
    from wmgen.sim.scenarios import HELD_OUT_TRAFFIC

    assert set(HELD_OUT_TRAFFIC) <= set(SCENARIOS) and not set(HELD_OUT_TRAFFIC) & set(training_scenarios())
    dense = [SCENARIOS["highway-dense"].make_config(s) for s in range(10)]
    train = [SCENARIOS["highway"].make_config(s) for s in range(10)]
    assert min(c["vehicles_count"] for c in dense) > max(c["vehicles_count"] for c in train)
    assert min(c["vehicles_density"] for c in dense) > max(c["vehicles_density"] for c in train)
    assert all(c["wmgen_slow_leader"] is None for c in train)


@pytest.mark.parametrize("seed", [0, 2])
def test_the_slow_leader_is_ahead_in_the_egos_lane_and_stays_slow(seed):
    w = _world("racetrack-slow", seed)
    leader_cfg = w.slow_leader
    assert 25.0 <= leader_cfg["gap_m"] <= 40.0 and 3.0 <= leader_cfg["speed"] <= 5.0
    leader = min((v for v in w.road.vehicles if v is not w.ego), key=lambda v: abs(v.speed - leader_cfg["speed"]))
    assert leader.speed == pytest.approx(leader_cfg["speed"]) and not leader.enable_lane_change
    # gap_m along the ego's route, so the straight-line distance is at most that
    dist = float(np.linalg.norm(leader.position - w.ego.position))
    assert leader_cfg["gap_m"] * 0.8 < dist <= leader_cfg["gap_m"] + 1e-6
    assert leader.lane_index[2] == w.ego.lane_index[2]  # the ego's lane, continued along the circuit
    # no other car within 15 m of it, and it is still slow 5 s later while the ego holds still
    assert all(np.linalg.norm(v.position - leader.position) > 15.0 for v in w.road.vehicles if v not in (leader, w.ego))
    for _ in range(50):
        w.step([0.0, -1.0])
    assert leader.speed < leader_cfg["speed"] + 0.5
    # the same seed places it the same way, and a fork carries it
    again = _world("racetrack-slow", seed)
    assert again.slow_leader == leader_cfg
    assert any(abs(v.speed - leader.speed) < 1e-9 for v in w.fork().road.vehicles)
