"""The diagnostic scripts in research/ on the tiny checkpoint: diagnose_policy.py (every
number there and finite), decoder_figure.py (the picture is written, one row per decoder),
decoder_capacity.py, probe_latent.py (its targets on a hand-made BEV), expert_lookahead.py (its
leader and scan tests on hand-made scenes), bev_visibility.py and camera_to_bev.py."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest


def _load(name: str = "diagnose_policy"):
    path = Path(__file__).resolve().parents[2] / "research" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_diagnose_policy_with_gradient_sources(tiny_checkpoint, tiny_dataset, tmp_path):
    out = tmp_path / "diag.json"
    rc = _load().main([str(tiny_checkpoint), "--data", str(tiny_dataset), "--batches", "2", "--batch-size", "2",
                       "--grad-sources", "--out", str(out)])
    assert rc == 0
    (r,) = json.loads(out.read_text())["results"]
    assert r["mode"] == "wm" and r["windows"] == 4
    assert all(math.isfinite(v) for v in r["action_l1"].values())
    assert r["prior_change_when_action_swapped"] > 0 and r["prior_change_when_h_swapped"] > 0
    ip = r["imagined_push"]
    assert len(ip["kl_pushed_per_frame"]) == len(ip["kl_unpushed_per_frame"]) >= 1
    assert all(v > 0 for v in ip["kl_pushed_per_frame"] + ip["kl_unpushed_per_frame"])
    assert ip["kl_pushed_per_frame"] != ip["kl_unpushed_per_frame"] and math.isfinite(ip["counter_steer"])
    grads = r["gradient_norms"]
    assert {"rgb", "bev", "action", "kl"} <= set(grads)
    assert grads["action"]["policy"] > 0 and grads["action"]["decoder"] == 0.0  # the action term skips the decoder
    assert grads["kl"]["prior"] > 0 and grads["kl"]["decoder"] == 0.0  # nor does the KL


def test_decoder_figure(tiny_checkpoint, tiny_dataset, tmp_path):
    import cv2

    out = tmp_path / "fig.png"
    fig = _load("decoder_figure")
    assert fig.main(["--checkpoint", str(tiny_checkpoint), "--data", str(tiny_dataset), "--frames", "0,2",
                     "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    # rows: real camera, stylegan RGB, real BEV, stylegan BEV, + the footer; 2 frames across
    assert img.shape == (4 * (fig.TILE + fig.LABEL) + fig.LABEL, 2 * fig.TILE, 3)
    assert not (tmp_path / ".fig.png.tmp").exists()


def test_decoder_capacity_runs_every_variant(tiny_dataset, tmp_path):
    out = tmp_path / "cap.json"
    cap = _load("decoder_capacity")
    assert cap.main(["--data", str(tiny_dataset), "--frames", "4", "--steps", "2", "--batch-size", "2",
                     "--latent-dim", "8", "--config", '{"style_dim": 8, "base_channels": 8, "min_channels": 8}',
                     "--out", str(out)]) == 0
    res = json.loads(out.read_text())["results"]
    assert set(res) == set(cap.VARIANTS)
    assert all(math.isfinite(r["psnr_db"]) and 0 <= r["bev_accuracy"] <= 1 for r in res.values())


def test_probe_targets_on_a_hand_made_bev():
    probe = _load("probe_latent")
    bev = np.zeros((2, 16, 16), np.int64)  # 0.5 m/px, ego centre at row 12 (ego_row 0.75)
    bev[:, 11:14, 7:9] = probe.EGO  # ego front at row 11
    bev[0, 3:5, 7:9] = probe.VEHICLE  # a car ahead, its rear at row 4: 6 free rows = 3 m
    bev[1, 3:5, 1:3] = probe.VEHICLE  # a car in another lane: no leader, the gap is the reach (5.5 m)
    bev[:, :, 4:12] = np.where(bev[:, :, 4:12] == 0, 1, bev[:, :, 4:12])  # road under the corridor
    t = probe.scene_targets(bev, np.array([10.0, 20.0]), resolution=0.5, ego_row=0.75)
    assert t["lead_gap_m"][:, 0].tolist() == [3.0, 5.5]
    assert t["lead_within_15m"][:, 0].tolist() == [1.0, 1.0]
    # the car's 4 cells (rows 3-4, cols 7-8) straddle 4 grid cells of 4x4 BEV cells: 1/16 of each
    assert t["vehicles_4x4"].shape == (2, 16) and t["vehicles_4x4"][0, [1, 2, 5, 6]].tolist() == [1 / 16] * 4
    assert t["vehicles_4x4"][0].sum() == 4 / 16
    assert t["speed"][:, 0].tolist() == [10.0, 20.0]
    y = np.random.default_rng(0).normal(size=(50, 2))
    assert np.allclose(probe.r2(y, y), 1.0) and np.allclose(probe.r2(y, np.zeros_like(y) + y.mean(0)), 0.0)


def test_probe_latent_runs_on_the_tiny_checkpoint(tiny_checkpoint, tiny_dataset, tmp_path):
    out = tmp_path / "probes.json"
    assert _load("probe_latent").main([str(tiny_checkpoint), "--train", str(tiny_dataset), "--test",
                                       str(tiny_dataset), "--windows", "4", "--out", str(out)]) == 0
    (r,) = json.loads(out.read_text())["results"]
    assert set(r["probes"]) == {"s", "s+H", "pixels"} and r["test_frames"] == 48
    assert r["probes"]["s"]["speed"] is not None and r["probes"]["s"]["speed"] <= 1.0
    # both tiny drives are clear: one appearance class, no appearance probe; two scenarios
    assert r["probes"]["s"]["appearance_acc"] is None
    assert 0.0 <= r["probes"]["pixels"]["scenario_acc"] <= 1.0
    probe = _load("probe_latent")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 5))
    labels = np.where(x[:, 0] > 0, "dusk", "clear")  # one feature decides it: the probe finds it
    assert probe.label_accuracy(x[:100], labels[:100], x[100:], labels[100:]) > 0.9
    noise = rng.normal(size=(200, 5))
    assert probe.label_accuracy(noise[:100], labels[:100], noise[100:], labels[100:]) < 0.75
    other = np.array(["haze"] * 100)  # a class the probe never saw: nothing to score
    assert probe.label_accuracy(x[:100], labels[:100], x[100:], other) is None


def test_expert_lookahead(tmp_path):
    look = _load("expert_lookahead")
    # a 1.8 m car at 18 m, 64 px across 90°: focal 32 px -> 3.2 px
    assert look.pixels_across(18.0, 64, 90.0) == pytest.approx(3.2)
    drives = [{"accel": np.array([-2.0, -1.0, 0.0, -3.0]), "gap": np.array([10.0, 40.0, 5.0, np.inf])}]
    s = look.summarise(drives, reach_m=24.0, width_px=64, fov_deg=90.0)
    assert s["braking_frames"] == 3 and s["braking_leader_within_bev_reach"] == pytest.approx(1 / 3)
    assert s["braking_leader_beyond_bev_reach"] == pytest.approx(1 / 3)
    assert s["braking_no_leader"] == pytest.approx(1 / 3) and s["braking_leader_gap_median_m"] == 25.0
    out = tmp_path / "look.json"
    assert look.main(["--preset", "tiny", "--scenarios", "highway", "--drives", "1", "--steps", "5",
                      "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    tiny = res["presets"]["tiny"]
    assert tiny["scenarios"]["highway"]["frames"] == 5 and tiny["bev_reach_ahead_m"] > 0



def test_lookahead_counts_a_leader_as_returned_only_where_a_beam_lands_on_it():
    # a helper of tests/, on sys.path through research/tests/conftest.py
    from _sensor_scenes import scene

    from wmgen.sim.config import RangeSensorConfig

    car = (5.0, 2.0)  # length, width [m]
    look = _load("expert_lookahead")
    cfg = RangeSensorConfig(max_range_m=100.0)
    sc = scene(vehicles_ego=[(60.0, 0.5, 0.0, *car), (40.0, 6.0, 0.0, *car)])
    assert look.leader_row(sc, 2) == 0
    assert look.scan_returns(cfg, sc, 0, np.random.default_rng(0))
    hidden = scene(vehicles_ego=[(60.0, 0.0, 0.0, *car), (20.0, 0.0, 0.0, 5.0, 4.0)])  # a wide car in front
    assert not look.scan_returns(cfg, hidden, 0, np.random.default_rng(0))
    far = scene(vehicles_ego=[(110.0, 0.0, 0.0, *car)])
    assert not look.scan_returns(cfg, far, 0, np.random.default_rng(0))

def test_bev_visibility_oracles(tiny_dataset, tmp_path):
    vis = _load("bev_visibility")
    out = tmp_path / "vis"
    assert vis.main(["--data", str(tiny_dataset), "--out", str(out)]) == 0
    r = json.loads(out.with_suffix(".json").read_text())
    assert r["drives"] == 2 and r["frames"] == 60 and 0.2 < r["cells_in_view"] < 0.8
    assert "sees_now" in out.with_suffix(".md").read_text()
    # the oracle that knows the road everywhere is perfect on the static classes; the carless
    # one draws no vehicle; neither can beat perfect
    road = r["oracles"]["road_everywhere_cars_in_view"]["bev_iou"]
    assert road["off_road"] == road["lane_marking"] == road["ego"] == 1.0
    assert r["oracles"]["no_cars"]["bev_iou"]["vehicle"] in (0.0, None)
    assert all(0 < o["bev_miou"] <= 1 for o in r["oracles"].values())
    # on hand-made frames: a car in view survives, one beside the ego does not
    ground = np.zeros((4, 4), bool)
    ground[:2] = True
    bev = np.zeros((1, 4, 4), np.uint8)
    bev[0, 0, 1] = bev[0, 3, 0] = vis.VEHICLE
    preds = vis.oracles(bev, ground, ground, np.zeros((4, 4), np.uint8))
    assert preds["road_everywhere_cars_in_view"][0, 0, 1] == vis.VEHICLE
    assert preds["road_everywhere_cars_in_view"][0, 3, 0] == vis.ROAD
    assert preds["sees_now"][0, 3, 0] == 0 and (preds["no_cars"] != vis.VEHICLE).all()


def test_probe_latent_mlp_finds_what_a_linear_probe_cannot(tiny_checkpoint, tiny_dataset, tmp_path):
    probe = _load("probe_latent")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(600, 4))
    y = (x[:, :1] * x[:, 1:2]) + 0.05 * rng.normal(size=(600, 1))  # a product: no linear signal
    assert probe.probe(x[:400], y[:400], x[400:], y[400:])["r2"][0] < 0.1
    assert probe.mlp_probe(x[:400], y[:400], x[400:], y[400:])["r2"][0] > 0.6
    # the grid cells in view: ahead, not behind the ego
    from wmgen.sim.config import SENSOR_PRESETS
    grid = probe.grid_in_view(SENSOR_PRESETS["small"].to_dict()).reshape(4, 4)
    assert grid[0].all() and not grid[3].any()
    out = tmp_path / "probes.json"
    assert probe.main([str(tiny_checkpoint), "--train", str(tiny_dataset), "--test", str(tiny_dataset),
                       "--windows", "4", "--mlp", "--out", str(out)]) == 0
    (r,) = json.loads(out.read_text())["results"]
    assert set(r["probes"]) == {"s", "s+H", "pixels", "s (mlp)", "s+H (mlp)", "pixels (mlp)"}
    assert "vehicles_4x4_in_view" in r["probes"]["s (mlp)"] and "appearance_acc" not in r["probes"]["s (mlp)"]


def test_camera_to_bev_trains_and_scores(tiny_dataset, tmp_path):
    c2b = _load("camera_to_bev")
    out = tmp_path / "c2b"
    assert c2b.main(["--train", str(tiny_dataset), "--test", str(tiny_dataset), "--steps", "30",
                     "--batch-size", "8", "--stride", "1", "--out", str(out)]) == 0
    r = json.loads(out.with_suffix(".json").read_text())
    assert r["train_frames"] == r["test_frames"] == 60 and r["log"][-1]["step"] == 30
    m = r["test_metrics"]
    assert 0 < m["bev_miou"] <= 1 and 0 <= m["bev_miou_in_view"] <= 1 and m["frames"] == 60
    assert math.isfinite(r["log"][-1]["loss"]) and r["parameters"] > 0
    assert "IoU vehicle in view" in out.with_suffix(".md").read_text()


def test_copycat_probe_reports_each_variant_of_the_previous_actions(tiny_checkpoint, tiny_dataset, tmp_path):
    out = tmp_path / "copycat.json"
    rc = _load("copycat").main([str(tiny_checkpoint), "--data", str(tiny_dataset), "--window", "8",
                                "--warmup", "2", "--out", str(out)])
    assert rc == 0
    doc = json.loads(out.read_text())
    (r,) = doc["results"]
    assert r["layout"] == "vector" and r["posterior_ego"] and r["frames"] == 6 * r["windows"] > 0
    assert set(r["variants"]) == {"recorded", "zero", "shuffled"}
    for v in r["variants"].values():
        assert all(math.isfinite(x) and -1.0 <= x <= 1.0 for k, x in v.items() if k.endswith("corr"))
    # the vector layout's posterior reads the previous action: replacing it moves the policy's action
    assert r["variants"]["recorded"]["acceleration_l1"] != r["variants"]["zero"]["acceleration_l1"]


def test_action_cue_fits_the_expert_acceleration_from_the_scan(tiny_dataset, tmp_path):
    out = tmp_path / "cue.json"
    assert _load("action_cue").main(["--train", str(tiny_dataset), "--test", str(tiny_dataset), "--sector", "2",
                                     "--steps", "50", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["train_frames"] == r["test_frames"] > 0 and set(r["per_scenario"]) == {"highway", "racetrack"}
    assert -1.0 <= r["acceleration_corr"] <= 1.0


def test_policy_head_writes_a_checkpoint_that_drives_with_the_fresh_policy(tiny_checkpoint, tiny_dataset, tmp_path):
    import torch
    from wmgen.model.pretrained import load_world_model

    out = tmp_path / "fresh"
    mod = _load("policy_head")
    assert mod.main([str(tiny_checkpoint), "--train", str(tiny_dataset), "--test", str(tiny_dataset),
                     "--windows", "2", "--window", "8", "--test-window", "8", "--steps", "20", "--out", str(out)]) == 0
    r = json.loads((out / "policy_head.json").read_text())
    assert {"trained_policy", "fresh_policy"} <= set(r)
    fresh, _ = load_world_model(out)
    old, _ = load_world_model(tiny_checkpoint)
    # the world model is unchanged, the policy is the fresh one
    a, b = fresh.state_dict(), old.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a if not k.startswith("policy."))
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("policy."))
    with pytest.raises(SystemExit):  # an existing folder is refused
        mod.main([str(tiny_checkpoint), "--train", str(tiny_dataset), "--test", str(tiny_dataset), "--out", str(out)])


def test_far_cue_reads_the_forward_return_and_probes_each_feature_set(tiny_dataset, tmp_path):
    from wmgen.training.config import TrainConfig
    from wmgen.training.loop import train

    mod = _load("far_cue")
    scan = np.full((2, 360), 100.0)
    rate = np.zeros((2, 360))
    scan[0, 359], rate[0, 359] = 40.0, -3.0  # 1° right of the heading: the leader
    scan[0, 90] = 5.0  # a car to the left is not ahead
    scan[1, 10] = 20.0  # 10° off the heading: outside the ±3° cone
    dist, closing = mod.forward_return(scan, rate, 100.0)
    assert dist.tolist() == [40.0, 100.0] and closing.tolist() == [-3.0, 0.0]

    run = tmp_path / "grid"
    train(TrainConfig(data=str(tiny_dataset), out=str(run), preset="tiny-bev", steps=2, batch_size=1, window=4,
                      progress=False))
    with pytest.raises(SystemExit, match="1 training and 1 held-out frames"):  # the tiny drives: one leader
        mod.main([str(run), "--train", str(tiny_dataset), "--test", str(tiny_dataset), "--windows", "4",
                  "--window", "10", "--test-window", "10", "--out", str(tmp_path / "far.json")])

    # the probe itself, on made-up features: the first set encodes the distance, the second is noise
    rng = np.random.default_rng(0)

    def frames(n: int) -> dict:
        y = rng.uniform(5.0, 120.0, n)
        rate = rng.normal(0, 1, n)
        cue = np.stack([y, y**2 / 100.0, rate], 1) + rng.normal(0, [0.5, 0.5, 0.1], (n, 3))
        return {"y": y, "rate": rate, "lifted scan": cue, "s": rng.normal(0, 1, (n, 4)),
                "s+H": np.concatenate([cue, rng.normal(0, 1, (n, 4))], 1)}

    rows, base, counts = mod.probe(frames(400), frames(200), 32.0, 80.0)
    assert rows["lifted scan"]["distance_r2"] > 0.95 and rows["s+H"]["distance_r2"] > 0.95
    assert rows["s"]["distance_r2"] < 0.1 and rows["s"]["far_distance_mae_m"] > 5 * rows["lifted scan"]["far_distance_mae_m"]
    assert 0 < counts["test_frames_leader_beyond_bev"] < counts["test_frames_leader_in_grid"] < 200
    assert base > rows["lifted scan"]["far_distance_mae_m"]
    assert rows["lifted scan"]["closing_rate_r2"] > 0.9 and rows["s"]["closing_rate_r2"] < 0.1


def test_expert_agreement_leaves_the_drive_as_eval_drives_it(tiny_checkpoint, tmp_path):
    """The expert asked along the drive changes nothing: the same frames and end as ``wmgen eval``;
    its numbers on hand-made frames are the ones the docstring names."""
    from wmgen.cli import main

    mod = _load("expert_agreement")
    out = tmp_path / "agree.json"
    args = ["--scenarios", "highway", "--seeds", "1", "--episodes", "1", "--steps", "8"]
    assert mod.main([str(tiny_checkpoint), *args, "--out", str(out)]) == 0
    assert main(["eval", "--checkpoint", str(tiny_checkpoint), *args, "--workers", "0", "--quiet",
                 "--out", str(tmp_path / "eval.json")]) == 0
    agree = json.loads(out.read_text())["models"][str(tiny_checkpoint)]
    drive = json.loads((tmp_path / "eval.json").read_text())["drives"][0]
    assert [(d["seed"], d["frames"], d["end"]) for d in agree["drives"]] == [(drive["seed"], drive["frames"], drive["end"])]
    assert agree["per_scenario"]["highway"]["frames"] == drive["frames"]

    frames = [{"policy": [0.0, 0.5], "expert": [0.1, -0.5], "speed": 20.0, "gap": 10.0, "ttc": 2.0},
              {"policy": [0.0, -0.2], "expert": [0.0, 0.3], "speed": 1.0, "gap": math.inf, "ttc": math.inf},
              {"policy": [0.0, 0.1], "expert": [0.0, -0.9], "speed": 20.0, "gap": 30.0, "ttc": 9.0, "pushed": True}]
    a = mod.agreement(frames, brake=-0.1, near=40.0)
    assert a["frames"] == 2 and a["expert_brakes_frames"] == 1 and a["policy_acc_when_expert_brakes"] == 0.5
    assert a["closing_frames"] == 1 and a["slow_frames"] == 1 and a["expert_acc_when_slow"] == 0.3
    assert a["steering_mae"] == pytest.approx(0.05)


def test_lead_readout_compares_the_decoded_and_the_recorded_scan(tiny_dataset, tmp_path):
    from wmgen.training.config import TrainConfig
    from wmgen.training.loop import train

    run = tmp_path / "grid"
    train(TrainConfig(data=str(tiny_dataset), out=str(run), preset="tiny-bev", steps=2, batch_size=1, window=4,
                      progress=False, model_overrides={"grid.scan_head": True, "grid.policy_lead": True}))
    mod = _load("lead_readout")
    out = tmp_path / "lead.json"
    assert mod.main([str(run), "--data", str(tiny_dataset), "--windows", "2", "--window", "10", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["frames"] == 20 and list(result["features"]) == mod.FEATURES
    assert "policy" in result  # the policy reads the lead: its open-loop acceleration is scored too
    plain = tmp_path / "plain"
    train(TrainConfig(data=str(tiny_dataset), out=str(plain), preset="tiny-bev", steps=1, batch_size=1, window=4,
                      progress=False))
    assert mod.main([str(plain), "--data", str(tiny_dataset), "--out", str(tmp_path / "x.json")]) == 2
