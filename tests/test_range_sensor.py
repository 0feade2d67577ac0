"""The range scan: geometry, range rate, noise, config, recording and the dataset's optional fields."""

from __future__ import annotations

import json
import math
import shutil

import h5py
import numpy as np
import pytest
from _sensor_scenes import scene

from wmgen.cli import main
from wmgen.data.dataset import EpisodeWindowDataset
from wmgen.data.format import read_drive, shard_entry, validate_shard, write_shard
from wmgen.data.info import dataset_info, format_info, repair_manifest, validate_dataset
from wmgen.data.manifest import Manifest
from wmgen.sim.config import SENSOR_PRESETS, BEVConfig, CameraConfig, RangeSensorConfig, SensorConfig
from wmgen.sim.drive import DriveRecord
from wmgen.sim.range_sensor import beam_bearings, render_range, scan_points, trace_beams
from wmgen.sim.sensors import SensorSuite

EXACT = RangeSensorConfig(max_range_m=100.0, range_noise_m=0.0, dropout=0.0)  # 360 beams, 100 m, no noise
CAR = (5.0, 2.0)  # length, width [m]


def _scan(sc, cfg=EXACT, seed=0):
    return render_range(cfg, sc, np.random.default_rng(seed))


def test_beams_are_counter_clockwise_from_forward():
    theta = beam_bearings(RangeSensorConfig(beams=8))
    np.testing.assert_allclose(theta, np.arange(8) * math.pi / 4)


def test_car_ahead_is_read_by_beam_0_at_its_rear_bumper():
    out = _scan(scene(vehicles_ego=[(30.0, 0.0, 0.0, *CAR)]))
    assert out["range"].dtype == np.float32 and out["range"].shape == (360,)
    assert out["range"][0] == pytest.approx(30.0 - CAR[0] / 2, abs=1e-4)
    assert out["range"][180] == EXACT.max_range_m and out["range"][90] == EXACT.max_range_m
    noisy = _scan(scene(vehicles_ego=[(30.0, 0.0, 0.0, *CAR)]), RangeSensorConfig(dropout=0.0))
    assert noisy["range"][0] == pytest.approx(27.5, abs=0.5)


def test_car_to_the_left_is_read_by_beam_a_quarter_round():
    out = _scan(scene(ego=(3.0, -4.0, 0.7), vehicles_ego=[(0.0, 10.0, 0.0, *CAR)]))
    assert int(np.argmin(out["range"])) == 90
    assert out["range"][90] == pytest.approx(10.0 - CAR[1] / 2, abs=1e-4)
    assert out["range"][270] == EXACT.max_range_m  # right: nothing


def test_empty_scene_and_far_cars_read_max_range_and_zero_rate():
    for sc in (scene(), scene(vehicles_ego=[(140.0, 0.0, 0.0, *CAR)])):
        out = _scan(sc, RangeSensorConfig(max_range_m=100.0))
        assert (out["range"] == 100.0).all() and (out["range_rate"] == 0.0).all()


def test_the_nearer_car_hides_the_one_behind_it_and_rotated_boxes_are_hit_by_their_corners():
    ranges, hit = trace_beams(EXACT, scene(vehicles_ego=[(40.0, 0.0, 0.0, *CAR), (20.0, 0.0, 0.0, *CAR)]))
    assert hit[0] == 1 and ranges[0] == pytest.approx(17.5)
    # a box turned 45°: the ray straight ahead meets its corner at centre - half diagonal
    ranges, _ = trace_beams(EXACT, scene(vehicles_ego=[(20.0, 0.0, math.pi / 4, 2.0, 2.0)]))
    assert ranges[0] == pytest.approx(20.0 - math.sqrt(2.0), abs=1e-6)


@pytest.mark.parametrize("ego_yaw", [0.0, 1.2])
def test_range_rate_is_positive_for_a_car_pulling_away(ego_yaw):
    sc = scene(ego=(0.0, 0.0, ego_yaw), vehicles_ego=[(30.0, 0.0, 0.0, *CAR), (0.0, -12.0, 0.0, *CAR)])
    heading = np.array([math.cos(ego_yaw), math.sin(ego_yaw)])  # ego-forward in W
    sc.ego_velocity = 20.0 * heading
    sc.vehicle_velocities = np.stack([28.0 * heading, 20.0 * heading])  # ahead: 8 m/s faster; right: same
    out = _scan(sc)
    assert out["range_rate"][0] == pytest.approx(8.0, abs=1e-4)
    assert out["range_rate"][270] == pytest.approx(0.0, abs=1e-4)
    sc.vehicle_velocities = np.stack([12.0 * heading, 20.0 * heading])  # ahead, approaching
    assert _scan(sc)["range_rate"][0] == pytest.approx(-8.0, abs=1e-4)
    assert (_scan(sc)["range_rate"][_scan(sc)["range"] == 100.0] == 0.0).all()
    sc.vehicle_velocities = None  # no velocities: rate 0
    assert (_scan(sc)["range_rate"] == 0.0).all()


def _walled_in():
    """Four long walls 15-25 m from the ego: every beam hits something."""
    return scene(vehicles_ego=[(25.0, 0.0, 0.0, 1.0, 200.0), (-15.0, 0.0, 0.0, 1.0, 200.0),
                               (0.0, 20.0, 0.0, 200.0, 1.0), (0.0, -18.0, 0.0, 200.0, 1.0)])


def test_noise_and_dropout_follow_the_config_and_the_generator():
    sc, cfg = _walled_in(), RangeSensorConfig(beams=2048, range_noise_m=0.2, dropout=0.25)
    truth, hit = trace_beams(cfg, sc)
    assert (hit >= 0).all()
    a, b, c = _scan(sc, cfg, 7), _scan(sc, cfg, 7), _scan(sc, cfg, 8)
    assert all(np.array_equal(a[k], b[k]) for k in a) and not np.array_equal(a["range"], c["range"])
    dropped = a["range"] == cfg.max_range_m
    assert 0.2 < dropped.mean() < 0.3
    assert (a["range_rate"][dropped] == 0.0).all()
    error = a["range"][~dropped] - truth[~dropped]
    assert abs(error.mean()) < 0.03 and 0.18 < error.std() < 0.22
    # a fixed number of draws per frame, hits or not: what follows in the stream does not depend on the scene
    r1, r2 = np.random.default_rng(3), np.random.default_rng(3)
    render_range(cfg, sc, r1), render_range(cfg, scene(), r2)
    assert r1.random() == r2.random()


def test_scan_points_are_the_returns_in_the_ego_frame():
    cfg = RangeSensorConfig(beams=4, max_range_m=50.0)
    pts = scan_points(cfg, np.array([10.0, 50.0, 5.0, 50.0]))
    np.testing.assert_allclose(pts, [[10.0, 0.0, 0.8], [-5.0, 0.0, 0.8]], atol=1e-9)


@pytest.mark.parametrize(
    "field, value",
    [("beams", 2), ("beams", 3.5), ("max_range_m", 0.0), ("max_range_m", "far"), ("range_noise_m", -0.1),
     ("dropout", 1.0), ("dropout", -0.5), ("height_m", -1.0)],
)
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"range.{field}"):
        RangeSensorConfig(**{field: value})


def test_sensor_config_round_trip_with_without_and_before_the_range_sensor():
    for cfg in (*SENSOR_PRESETS.values(), SensorConfig()):
        d = json.loads(json.dumps(cfg.to_dict()))
        assert "range" in d and SensorConfig.from_dict(d) == cfg
    assert SensorConfig().to_dict()["range"] is None
    old = {k: v for k, v in SENSOR_PRESETS["small"].to_dict().items() if k != "range"}  # manifests before it
    assert SensorConfig.from_dict(old).range is None
    assert SENSOR_PRESETS["tiny"].range == RangeSensorConfig(beams=64, max_range_m=48.0)
    assert SENSOR_PRESETS["small"].range == SENSOR_PRESETS["small-far"].range == RangeSensorConfig()
    assert SENSOR_PRESETS["paper"].range == RangeSensorConfig()
    with pytest.raises(ValueError, match="sensors.range"):
        SensorConfig(range={"beams": 360})


def test_suite_adds_the_scan_after_the_cameras_noise():
    sc = scene(vehicles_ego=[(15.0, 0.0, 0.0, *CAR)])
    cams = (CameraConfig(width=32, height=32),)
    plain = SensorSuite(SensorConfig(cameras=cams, bev=BEVConfig(size=16)))
    scan = SensorSuite(SensorConfig(cameras=cams, bev=BEVConfig(size=16), range=RangeSensorConfig(beams=32)))
    a, b = plain.render(sc, "clear", np.random.default_rng(5)), scan.render(sc, "clear", np.random.default_rng(5))
    assert set(a) == {"rgb", "bev", "route"} and set(b) == set(a) | {"range", "range_rate"}
    assert np.array_equal(a["rgb"], b["rgb"]) and b["range"].shape == b["range_rate"].shape == (32,)


def test_world_fills_velocities_in_the_world_frame():
    from wmgen.sim.world import DrivingWorld

    world = DrivingWorld("highway", 3)
    world.reset()
    for _ in range(5):
        world.step([0.0, 0.0])
    sc = world.scene_state()
    world.close()
    assert sc.vehicle_velocities.shape == (len(sc.vehicles), 2)
    yaw = sc.ego_pose[2]
    np.testing.assert_allclose(sc.ego_velocity, sc.speed * np.array([math.cos(yaw), math.sin(yaw)]), atol=1e-9)
    speeds = np.linalg.norm(sc.vehicle_velocities, axis=1)
    moving = speeds > 1.0
    headings = np.arctan2(sc.vehicle_velocities[moving, 1], sc.vehicle_velocities[moving, 0])
    np.testing.assert_allclose(np.cos(headings - sc.vehicles[moving, 2]), 1.0, atol=1e-9)


def _record(cfg: SensorConfig, steps=6, beams=None, only=None) -> DriveRecord:
    from wmgen.data.synthetic import synthetic_drive
    from wmgen.sim.drive import DriveSpec

    rec = synthetic_drive(DriveSpec("highway", 1, "clear", steps), cfg)
    n = cfg.range.beams if beams is None else beams
    for name in ("range", "range_rate"):
        if name in (only or ("range", "range_rate")):
            rec.arrays[name] = np.full((rec.steps, n), 10.0, np.float32)
        else:
            rec.arrays.pop(name, None)
    return rec


def test_shards_round_trip_and_validate_the_scan(tmp_path):
    tiny = SENSOR_PRESETS["tiny"]
    path = tmp_path / "shard_000000.h5"
    write_shard(path, {0: _record(tiny)}, {"shard_index": 0, "sensor_config": tiny})
    back = read_drive(path, 0)
    assert back.arrays["range"].shape == (6, 64) and back.arrays["range_rate"].dtype == np.float32
    with h5py.File(path) as f:
        assert f["drives/000000/range"].compression == "gzip"
    assert validate_shard(path) == []
    wrong = tmp_path / "wrong" / "shard_000000.h5"
    wrong.parent.mkdir()
    write_shard(wrong, {0: _record(tiny, beams=32)}, {"shard_index": 0, "sensor_config": tiny})
    assert any("field 'range' is float32 (6, 32)" in p for p in validate_shard(wrong))
    with pytest.raises(ValueError, match="all of them or none"):
        write_shard(tmp_path / "x.h5", {0: _record(tiny, only=("range",))}, {"shard_index": 0, "sensor_config": tiny})
    no_scan = SensorConfig(cameras=tiny.cameras, bev=tiny.bev)
    with pytest.raises(ValueError, match="no range sensor"):
        write_shard(tmp_path / "y.h5", {0: _record(tiny)}, {"shard_index": 0, "sensor_config": no_scan})


@pytest.fixture(scope="module")
def scan_dataset(tmp_path_factory):
    """A tiny expert collection through the CLI: the tiny preset records a 64-beam scan."""
    out = tmp_path_factory.mktemp("scan") / "data"
    rc = main(["collect", "--out", str(out), "--preset", "tiny", "--scenarios", "highway", "--episodes", "1",
               "--steps", "12", "--workers", "0", "--seed", "5", "--quiet"])
    assert rc == 0
    return out


def test_collected_items_carry_the_scan(scan_dataset):
    assert validate_dataset(scan_dataset) == []
    info = dataset_info(scan_dataset)
    assert info["sensor_config"]["range"]["beams"] == 64
    assert "range scan 64 beams to 48 m" in format_info(info)
    item = EpisodeWindowDataset(scan_dataset, window=4, verify=True)[0]
    for key in ("range", "range_rate"):
        assert item[key].shape == (4, 64) and item[key].dtype.is_floating_point
    assert 0.0 <= float(item["range"].min()) and float(item["range"].max()) <= 48.0
    assert (item["range"] < 48.0).any()  # the highway traffic is returned


def test_a_lost_manifest_is_rebuilt_with_the_scan_config(scan_dataset, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(scan_dataset, copy)
    (copy / "manifest.json").unlink()
    repair_manifest(copy)
    rebuilt, original = Manifest.load(copy), Manifest.load(scan_dataset)
    assert rebuilt.collect_args == original.collect_args and rebuilt.sensor_config == original.sensor_config


def test_a_dataset_written_before_the_scan_still_loads(scan_dataset, tmp_path):
    """The same dataset with the scan and its config key removed, as wmgen wrote it before."""
    old = tmp_path / "old"
    shutil.copytree(scan_dataset, old)
    manifest = Manifest.load(old)
    del manifest.sensor_config["range"]
    for k, entry in manifest.shards.items():
        with h5py.File(old / entry["file"], "a") as f:
            sensors = json.loads(f.attrs["sensor_config"])
            del sensors["range"]
            f.attrs["sensor_config"] = json.dumps(sensors, sort_keys=True)
            for g in f["drives"].values():
                del g["range"], g["range_rate"]
        manifest.shards[k] = shard_entry(old / entry["file"])
    manifest.save(old)
    assert validate_dataset(old) == []
    assert "range scan" not in format_info(dataset_info(old))
    item = EpisodeWindowDataset(old, window=4, verify=True)[0]
    assert "range" not in item and "range_rate" not in item and item["rgb"].shape[:2] == (4, 1)


def test_rerun_export_logs_the_scan_returns(scan_dataset, tmp_path, monkeypatch):
    for var in ("HOME", "XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        monkeypatch.setenv(var, str(tmp_path))
    from rerun.chunk import RrdReader

    from wmgen.data.rerun_log import log_dataset_to_rerun

    path = log_dataset_to_rerun(scan_dataset, tmp_path / "scan.rrd", max_frames=3)
    assert "/drives/000000/range" in str(RrdReader(path).store().summary())

