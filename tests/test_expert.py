"""The privileged expert and steering disturbances."""

from __future__ import annotations

import json

import numpy as np
import pytest

from wmgen.sim.disturbance import Disturbance, DisturbanceSchedule, parse_disturbances
from wmgen.sim.expert import PrivilegedExpert
from wmgen.sim.world import DrivingWorld


def _drive(name: str, seed: int, steps: int, disturbances: str = ""):
    world = DrivingWorld(name, seed)
    world.reset()
    expert = PrivilegedExpert(world)
    expert.reset()
    schedule = DisturbanceSchedule(parse_disturbances(disturbances))
    log = []
    for t in range(steps):
        label = expert.act()
        applied, _ = schedule.apply(t, label)
        r = world.step(applied)
        log.append((label, r, world.lane_frame()))
    return world, log


@pytest.mark.parametrize("name,seed", [("highway", 1000), ("racetrack", 1001)])
def test_expert_drives_without_crash_or_leaving_the_road(name, seed):
    world, log = _drive(name, seed, steps=150)  # 15 s
    assert not any(r.crashed for _, r, _ in log)
    assert all(r.on_road for _, r, _ in log)
    speeds = np.array([r.speed for _, r, _ in log])
    assert speeds.mean() > 0.5 * world.spec.target_speed  # it drives, it does not just stand
    labels = np.array([a for a, _, _ in log])
    assert labels.dtype == np.float32 and labels.shape == (150, 2)
    assert np.all(np.abs(labels) <= 1.0)


def test_expert_recovers_after_a_push_on_a_straight_highway():
    world = DrivingWorld("highway", 1002)
    world.reset()
    lane_id = world.ego.lane_index[2]
    lanes = len(world.road.network.graph[world.ego.lane_index[0]][world.ego.lane_index[1]])
    # push towards the inside of the road (lane 0 is the leftmost): the road edge is not the test
    angle = -30 if lane_id == 0 else 30
    assert 0 <= lane_id < lanes
    _, log = _drive("highway", 1002, steps=80, disturbances=f"{angle}@20:3")
    heading_after_push = log[22][2][1]
    assert np.sign(heading_after_push) == np.sign(angle) and abs(heading_after_push) > np.radians(10)
    assert not any(r.crashed for _, r, _ in log)
    lat, heading, width = log[-1][2]
    assert abs(lat) < 0.5 and abs(heading) < np.radians(5)  # back in a lane, 5.7 s after the push
    assert log[-1][1].on_road
    # during the push the label is the expert's own (it steers against the push)
    assert np.sign(log[22][0][0]) == -np.sign(angle)


def test_expert_yields_at_the_intersection():
    """Drives towards and into the crossing (30 s) without a crash and without reversing."""
    world = DrivingWorld("intersection", 1003)
    world.reset()
    start = world.remaining_route_m()
    world2, log = _drive("intersection", 1003, steps=300)
    assert not any(r.crashed for _, r, _ in log)
    assert start - world2.remaining_route_m() > 30.0  # it drove up to the crossing (traffic then blocks it)
    assert min(r.speed for _, r, _ in log) > -1e-6


# ---------------------------------------------------------------- disturbances
def test_schedule_overrides_exactly_the_asked_frames():
    sched = DisturbanceSchedule(parse_disturbances("30@5:3,-45@10:2"))
    label = np.array([0.1, 0.4], dtype=np.float32)
    applied = {t: sched.apply(t, label) for t in range(15)}
    active = [t for t, (_, on) in applied.items() if on]
    assert active == [5, 6, 7, 10, 11]
    for t, (a, on) in applied.items():
        assert a[1] == pytest.approx(0.4)  # acceleration untouched
        expected = 30 / 45 if 5 <= t < 8 else (-1.0 if 10 <= t < 12 else 0.1)
        assert a[0] == pytest.approx(expected)
    assert label[0] == pytest.approx(0.1)  # input not modified in place


def test_parse_defaults_and_empty():
    assert parse_disturbances("") == []
    assert parse_disturbances("30@50") == [Disturbance(start=50, duration=3, angle_deg=30.0)]
    assert parse_disturbances(" -12.5@7:4 ") == [Disturbance(7, 4, -12.5)]


@pytest.mark.parametrize("spec,bad", [("30@", "30@"), ("abc", "abc"), ("30@5:3,x@1", "x@1"), ("30@5:0", "30@5:0"),
                                      ("60@5", "60@5"), ("30@-2", "30@-2")])
def test_parse_errors_name_the_token_and_the_form(spec, bad):
    with pytest.raises(ValueError) as e:
        parse_disturbances(spec)
    msg = str(e.value)
    assert repr(bad) in msg
    assert "ANGLE@START" in msg or "must be" in msg


def test_overlapping_disturbances_are_refused():
    with pytest.raises(ValueError, match="overlap"):
        DisturbanceSchedule(parse_disturbances("30@5:3,-30@6:3"))


def test_json_round_trip():
    sched = DisturbanceSchedule(parse_disturbances("30@50:3,-30@120:3"))
    text = sched.to_json()
    assert json.loads(text) == [
        {"start": 50, "duration": 3, "angle_deg": 30.0},
        {"start": 120, "duration": 3, "angle_deg": -30.0},
    ]
    assert DisturbanceSchedule.from_json(text).disturbances == sched.disturbances
    assert len(DisturbanceSchedule.from_json("[]")) == 0


def test_action_noise_perturbs_applied_actions_only_off_the_pushes():
    from wmgen.data.collect import CollectConfig, make_plan
    from wmgen.sim.config import SENSOR_PRESETS
    from wmgen.sim.drive import DriveSpec, record_drive

    spec = DriveSpec("highway", 1003, "clear", 30, "30@10:3", action_noise=(0.1, 0.3))
    rec = record_drive(spec, SENSOR_PRESETS["tiny"])
    label, applied, pushed = rec.arrays["action"], rec.arrays["applied_action"], rec.arrays["disturbed"]
    assert rec.steps == 30 and pushed[10:13].all() and pushed.sum() == 3
    np.testing.assert_allclose(applied[10:13, 0], 30 / 45)  # the push holds the steering ...
    np.testing.assert_array_equal(applied[10:13, 1], label[10:13, 1])  # ... and leaves the pedal alone
    noise = (applied - label)[~pushed]
    assert (noise != 0).mean() > 0.9 and np.abs(applied).max() <= 1.0  # zero only where clipped at ±1
    assert 0.04 < noise[:, 0].std() < 0.2 and 0.12 < noise[:, 1].std() < 0.5
    again = record_drive(spec, SENSOR_PRESETS["tiny"])
    np.testing.assert_array_equal(again.arrays["applied_action"], applied)  # seeded
    assert json.loads(rec.attrs["action_noise"]) == [0.1, 0.3]
    clean = record_drive(DriveSpec("highway", 1003, "clear", 30, "30@10:3"), SENSOR_PRESETS["tiny"])
    off = ~clean.arrays["disturbed"]
    np.testing.assert_array_equal(clean.arrays["applied_action"][off], clean.arrays["action"][off])
    # collection: carried into every drive of the plan; absent from old-style arguments when unused
    args = CollectConfig(out="x", action_noise=(0.1, 0.3)).dataset_args()
    assert all(e["action_noise"] == [0.1, 0.3] for e in make_plan(args))
    assert "action_noise" not in CollectConfig(out="x").dataset_args()
    with pytest.raises(ValueError, match="action_noise"):
        CollectConfig(out="x", action_noise=(2.0, 0.0))
