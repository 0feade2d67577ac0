"""Imagination checked against the simulator: the fork, the baselines, the collision reading,
and `wmgen fidelity` end to end."""

from __future__ import annotations

import hashlib
import itertools
import json
import math

import numpy as np
import pytest
from _sensor_scenes import scene

from wmgen.cli import main
from wmgen.fidelity.fork import DriveForks, simulate
from wmgen.fidelity.plans import PLANS, parse_plans
from wmgen.fidelity.run import FidelityConfig, collision_forecast
from wmgen.fidelity.scores import (
    EGO,
    VEHICLE,
    CameraWarp,
    CollisionReader,
    class_counts,
    frame_scores,
    warp_bev,
)
from wmgen.sim.bev import render_bev
from wmgen.sim.config import SENSOR_PRESETS, BEVConfig
from wmgen.sim.sensors import SensorSuite

TINY = SENSOR_PRESETS["tiny"]


def _iou(pred, target) -> dict[int, float]:
    inter, union = class_counts(pred, target)
    return {i: inter[i] / union[i] for i in range(len(inter)) if union[i]}


def test_a_fork_under_the_experts_actions_replays_the_drive_frame_for_frame():
    forks = DriveForks("highway", 7, "overcast", TINY, starts=[5, 12], steps=30)
    ep = forks.episode
    assert sorted(forks.snapshots) == [5, 12]
    suite = SensorSuite(TINY)
    for t0 in (5, 12):
        world, rng = forks.fork(t0)
        sim, actions = simulate(world, rng, suite, ep.appearance, {"rgb": ep.rgb[t0], "bev": ep.bev[t0]}, 10,
                                lambda j, w, t0=t0: ep.applied_action[t0 + j])
        np.testing.assert_array_equal(sim.rgb, ep.rgb[t0:t0 + 11])  # sensor noise included
        np.testing.assert_array_equal(sim.bev, ep.bev[t0:t0 + 11])
        np.testing.assert_array_equal(actions, ep.applied_action[t0:t0 + 10])
        assert not sim.crashed.any()
    # the snapshot itself is untouched by its forks: the same future again, and another one
    world, rng = forks.fork(5)
    pushed, _ = simulate(world, rng, suite, ep.appearance, {"rgb": ep.rgb[5], "bev": ep.bev[5]}, 10,
                         lambda j, w: np.array([0.6, 0.0]))
    assert (pushed.bev[3:] != ep.bev[8:16]).any()
    assert pushed.motion[-1, 1] > 1.0  # steered left: the ego ends up left of where it forked


def test_ego_warp_is_exact_on_a_static_scene_and_frozen_at_horizon_zero():
    cfg = BEVConfig(size=64, resolution=0.5)
    before = render_bev(cfg, scene(ego=(0.0, -4.0, 0.0)))
    # 3 m forward and 1 m left: whole pixels, so nearest resampling is exact
    after = render_bev(cfg, scene(ego=(3.0, -3.0, 0.0)))
    assert (before != after).any()
    warped = warp_bev(before, (3.0, 1.0, 0.0), cfg)
    iou = _iou(warped, after)
    assert set(iou) >= {1, 2, EGO} and all(v == 1.0 for v in iou.values())
    # frozen at horizon 0 is the frame itself, and the identity warp too
    rgb = np.random.default_rng(0).integers(0, 256, (1, 32, 32, 3), dtype=np.uint8)
    s = frame_scores(before, before, rgb, rgb, cfg)
    assert s["inter"] == s["union"] and s["psnr_db"] == 100.0 and s["ssim"] == pytest.approx(1.0)
    assert s["lane"] == {"lateral_err_m": 0.0, "heading_err_deg": 0.0}
    np.testing.assert_array_equal(warp_bev(before, (0.0, 0.0, 0.0), cfg), before)


def test_camera_warp_moves_the_ground_and_keeps_the_sky():
    cam = TINY.cameras[0]
    warp = CameraWarp(cam.intrinsics(), cam.extrinsics(), cam.height, cam.width, cam.max_distance)
    img = np.random.default_rng(1).integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8)
    np.testing.assert_array_equal(warp(img, (0.0, 0.0, 0.0)), img)
    moved = warp(img, (2.0, 0.0, 0.0))
    sky = ~warp.hits
    assert sky.any() and warp.hits.any()
    np.testing.assert_array_equal(moved[sky], img[sky])
    assert (moved[warp.hits] != img[warp.hits]).any()


def _bev_with_vehicle(cfg: BEVConfig, x_ahead: float | None, y: float = 0.0) -> np.ndarray:
    vehicles = [] if x_ahead is None else [(x_ahead, y, 0.0, 5.0, 2.0)]
    return render_bev(cfg, scene(ego=(0.0, -4.0, 0.0), vehicles_ego=vehicles))


def test_collision_reader_on_a_hand_made_crash():
    cfg = BEVConfig(size=64, resolution=0.5)
    reader = CollisionReader(cfg.resolution, contact_m=0.5, ttc_s=1.0)
    footprint = _bev_with_vehicle(cfg, None) == EGO
    # a car ahead closing at 5 m/s from a 10 m gap: bumper to bumper (5 m centre to centre) at frame 20
    closing = np.stack([_bev_with_vehicle(cfg, 15.0 - 0.5 * j) for j in range(21)])
    r = reader.read(closing, footprint)
    assert r["gap_m"][0] == pytest.approx(10.0, abs=0.51) and r["gap_m"][-1] == 0.0
    assert r["ttc_s"][4] == pytest.approx(8.0 / 5.0, abs=0.2)
    by_ttc = reader.first_collision(r["gap_m"], r["ttc_s"])  # TTC under 1 s: ~5 m before the contact
    by_contact = CollisionReader(cfg.resolution, contact_m=0.5, ttc_s=0.0).first_collision(r["gap_m"], r["ttc_s"])
    assert 9 <= by_ttc <= 11 and 19 <= by_contact <= 21
    # a car keeping its distance, and one in the next lane, never read as a collision
    steady = np.stack([_bev_with_vehicle(cfg, 12.0)] * 5)
    beside = np.stack([_bev_with_vehicle(cfg, 0.0, y=4.0)] * 5)
    for seq in (steady, beside):
        r = reader.read(seq, footprint)
        assert reader.first_collision(r["gap_m"], r["ttc_s"]) is None
    # a car overlapping the ego box in a decoded raster is contact
    overlap = closing[-1].copy()
    overlap[footprint] = VEHICLE
    assert reader.gaps(overlap, footprint)[0] == 0.0


def _record(sim_step, model_gaps):
    never = {"gap_m": [None] * 4, "ttc_s": [None] * 4}
    return {"pushed": True, "plan": "ram", "collision": {
        "sim_step": sim_step, "off_road_step": None,
        "reading": {"model": {"gap_m": model_gaps, "ttc_s": [None] * 4}, "frozen": never, "ego_warp": never,
                    "truth": {"gap_m": [5.0, 0.0, 0.0, 0.0] if sim_step else [5.0] * 4, "ttc_s": [None] * 4}}}}


def test_collision_forecast_counts_hits_misses_and_false_alarms():
    reader = CollisionReader(0.5, contact_m=0.5, ttc_s=1.0)
    forks = [_record(2, [3.0, 0.0, 0.0, 0.0]),  # crash at frame 2, read at 2: hit
             _record(2, [9.0, 9.0, 9.0, 9.0]),  # crash missed
             _record(None, [2.0, 0.2, 0.2, 0.2]),  # false alarm
             _record(None, [None] * 4)]  # nothing, rightly
    c = collision_forecast(forks, 4, reader)
    m = c["predictors"]["model"]
    assert (c["n"], c["crashed"]) == (4, 2)
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (1, 1, 1, 1) and m["precision"] == 0.5 and m["recall"] == 0.5
    assert c["predictors"]["truth"]["recall"] == 1.0 and c["predictors"]["frozen"]["recall"] == 0.0
    assert [b["n"] for b in c["reliability"]] == [1, 1, 0, 0, 2]  # contact, (0,1], ..., > 6 or none
    # within 1 frame the crash at frame 2 has not happened yet
    assert collision_forecast(forks, 1, reader)["crashed"] == 0


def test_plans_parse_names_and_scripts_and_name_the_bad_one():
    plans = parse_plans(["replay", "push-left", "ram", "swerve=hold:10"])
    assert [p.name for p in plans] == ["replay", "push-left", "ram", "swerve"]
    assert plans[0].is_replay and plans[2].is_ram and not plans[0].pushed and plans[1].pushed and plans[3].pushed
    assert not parse_plans(["brake"])[0].pushed
    for bad, words in ((["nope"], "unknown plan 'nope'"), (["x=push:30"], "needs @RANGE"),
                       (["replay=policy"], "a new name"), (["brake", "brake"], "each plan once")):
        with pytest.raises(Exception, match=words):
            parse_plans(bad)
    assert set(PLANS) >= {"replay", "push-left", "push-right", "brake", "accelerate", "lane-change-left",
                          "lane-change-right", "policy", "ram"}


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_wmgen_fidelity_end_to_end(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "fid" / "tiny.json"
    args = ["fidelity", "--checkpoint", str(tiny_checkpoint), "--scenarios", "highway", "--seeds", "1",
            "--starts-per-drive", "2", "--plans", "replay,push-left,ram", "--plan", "swerve=hold:10",
            "--horizons", "0,0.5,1", "--warmup", "4", "--workers", "0", "--quiet", "--out", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "vehicle IoU / mIoU" in printed and "forks/s" in printed
    result = json.loads(out.read_text())
    assert result["format"] == "wmgen-fidelity-v1"
    assert result["forks"] == 8 and len(result["fork_records"]) == 8  # 2 starts x 4 plans
    s = result["summary"]
    assert {"all", "pushed", "not_pushed", "plan:replay", "plan:swerve"} <= set(s)
    h0 = s["all"]["horizons"]["0"]
    assert h0["frozen"]["miou"] == 1.0 and h0["ego_warp"]["miou"] == 1.0  # exact at the last real frame
    assert h0["model"]["n"] == 8 and math.isfinite(h0["model"]["psnr_db"])
    assert set(s["all"]["collision"]) == {"0.5", "1"}  # no forecast at horizon 0
    assert s["all"]["collision"]["1"]["n"] == 8
    rec = result["fork_records"][0]
    assert len(rec["actions"]) == 10 and len(rec["collision"]["reading"]["model"]["gap_m"]) == 10
    md = out.with_suffix(".md").read_text()
    assert "frozen (last real frame)" in md and "Collision forecast" in md and "| swerve |" in md
    assert result["forks_per_s"] > 0

    # nothing is overwritten unless asked, and the refusal comes before any work
    before = _sha(out)
    assert main(args) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert _sha(out) == before
    bad = ["fidelity", "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "x.json"), "--plans", "fly"]
    assert main(bad) == 2 and "unknown plan 'fly'" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()
    inside = ["fidelity", "--checkpoint", str(tiny_checkpoint), "--out", str(tiny_checkpoint / "step_000002" / "f.json")]
    assert main(inside) == 2 and "checkpoint folder" in capsys.readouterr().err


def test_a_bc_checkpoint_has_no_prior_to_check(tiny_dataset, tmp_path, capsys):
    from wmgen.training.config import TrainConfig
    from wmgen.training.loop import train

    run = tmp_path / "bc"
    train(TrainConfig(data=str(tiny_dataset), out=str(run), preset="tiny", mode="bc", steps=1, batch_size=1,
                      window=4, progress=False))
    out = tmp_path / "bc.json"
    assert main(["fidelity", "--checkpoint", str(run), "--out", str(out), "--workers", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "behaviour-cloning" in err and "no prior" in err and not out.exists()


def test_config_names_bad_values():
    with pytest.raises(Exception, match="horizons"):
        FidelityConfig(checkpoint="c", out="x.json", horizons=(-1.0,))
    with pytest.raises(Exception, match=r"\.json"):
        FidelityConfig(checkpoint="c", out="x.txt")
    with pytest.raises(Exception, match="seeds"):
        FidelityConfig(checkpoint="c", out="x.json", seeds=0)


def test_the_near_start_rule_forks_where_a_vehicle_is_close():
    from wmgen.fidelity.plans import nearest_vehicle_m
    from wmgen.fidelity.run import start_frames

    cfg = FidelityConfig(checkpoint="c", out="x.json", start_rule="near", near_m=22.0, starts_per_drive=2,
                         warmup=4, horizons=(0.5,))
    rule, steps = start_frames(cfg)
    seen = {}

    def spy(t, world, taken):
        ok = rule(t, world, taken)
        if ok:
            seen[t] = nearest_vehicle_m(world)
        return ok

    forks = DriveForks("highway", 3, "clear", TINY, spy, steps)
    starts = sorted(forks.snapshots)
    assert starts == sorted(seen) and 1 <= len(starts) <= 2
    assert all(d <= 22.0 for d in seen.values()) and starts[0] >= 3
    assert all(b - a >= 5 for a, b in itertools.pairwise(starts))


def test_scan_scores_count_return_cells_far_cells_and_the_rate_error():
    from wmgen.fidelity.fork import scan_scores

    true = np.zeros((3, 6, 4), np.float32)
    true[0, 1, 1], true[2, 1, 1] = 1.0, -5.0  # a far car closing at 5 m/s
    true[0, 4, 2], true[2, 4, 2] = 1.0, 0.0  # a near one keeping its distance
    pred = np.zeros_like(true)
    pred[0, 1, 1], pred[2, 1, 1] = 0.9, -3.0  # the far car found, its rate 2 m/s off
    pred[0, 5, 0] = 0.7  # a phantom near
    pred[0, 4, 2] = 0.4  # the near car below ½: missed
    s = scan_scores(pred, true, far_rows=3)
    assert (s["inter"], s["union"]) == (1, 3) and (s["far_inter"], s["far_union"]) == (1, 1)
    assert s["rate_n"] == 2 and s["rate_abs_sum"] == pytest.approx(2.0)
