"""Closed-loop evaluation: metric functions on hand-made trajectories, the runner end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from wmgen.eval import metrics as M


def straight_route(length=100.0):
    return np.stack([np.linspace(0, length, 101), np.zeros(101)], axis=1)


def test_crash_at_half_the_route_gives_half_completion_and_collision_penalty():
    positions = np.stack([np.linspace(0, 50, 26), np.full(26, 0.3)], axis=1)  # stops at 50 m of 100
    completion = M.route_completion(positions, straight_route(), route_length=100.0)
    penalty = M.infraction_penalty(["collision"])
    assert completion == pytest.approx(0.5)
    assert penalty == pytest.approx(0.60)
    assert completion * penalty == pytest.approx(0.30)
    assert M.infraction_penalty(["collision", "off_road"]) == pytest.approx(0.60 * 0.65)
    with pytest.raises(ValueError, match="unknown infraction"):
        M.infraction_penalty(["speeding"])


def test_completion_uses_the_furthest_point_and_caps_at_one():
    back_and_forth = np.array([[0, 0], [40, 0], [20, 0]], dtype=float)
    assert M.route_completion(back_and_forth, straight_route(), 100.0) == pytest.approx(0.4)
    assert M.route_completion(np.array([[150.0, 0.0]]), straight_route(200), 100.0) == 1.0


def test_projection_onto_a_bent_route():
    route = np.array([[0, 0], [10, 0], [10, 10]], dtype=float)
    s, d = M.project_onto_polyline(np.array([[10.5, 5.0], [5.0, -1.0]]), route)
    assert s == pytest.approx([15.0, 5.0]) and d == pytest.approx([0.5, 1.0])


def test_jerk_and_blocked():
    assert M.mean_abs_jerk(np.full(10, 20.0)) == 0.0
    v = np.array([0.0, 0.0, 1.0, 1.0])  # +1 m/s in 0.1 s then constant
    assert M.mean_abs_jerk(v) == pytest.approx(100.0 * np.abs(np.diff(v, 2)).mean())
    stopped = np.zeros(250)
    assert M.blocked_frame(stopped, np.full(250, math.inf)) == 199  # 20 s at 10 Hz
    assert M.blocked_frame(stopped, np.full(250, 5.0)) is None  # a car just ahead: queueing, not blocked


def test_recovery_definition():
    n = 80
    lateral = np.concatenate([np.zeros(10), np.linspace(0, 2, 5), np.linspace(2, 0, 20), np.zeros(45)])
    heading = np.zeros(n)
    ok = M.recovery(10, 13, lateral, heading, np.zeros(n, bool), np.ones(n, bool), np.abs(lateral))
    assert ok["recovered"] and ok["peak_deviation_m"] == pytest.approx(2.0)
    assert ok["time_to_recover_s"] == pytest.approx(0.1 * ok["steps_to_recover"])
    crashed = np.zeros(n, bool)
    crashed[40] = True
    assert not M.recovery(10, 13, lateral, heading, crashed, np.ones(n, bool), lateral)["recovered"]
    on_road = np.ones(n, bool)
    on_road[12] = False  # inside the 1 s grace after the push: forgiven
    assert M.recovery(10, 13, lateral, heading, np.zeros(n, bool), on_road, lateral)["recovered"]
    on_road[30] = False
    assert not M.recovery(10, 13, lateral, heading, np.zeros(n, bool), on_road, lateral)["recovered"]


def test_aggregate_mean_std():
    a = M.aggregate([0.2, 0.4, None])
    assert a["mean"] == pytest.approx(0.3) and a["std"] == pytest.approx(0.1) and a["n"] == 2


def test_eval_of_tiny_checkpoint_writes_valid_results(tiny_checkpoint, tmp_path):
    from wmgen.eval.runner import EvalConfig, run_eval
    from wmgen.eval.table import comparison_table, load_results

    out = tmp_path / "results.json"
    run_eval(EvalConfig(checkpoint=str(tiny_checkpoint), out=str(out), scenarios=("highway",), seeds=1,
                        episodes=1, steps=12, disturb="30@2:3", workers=0, progress=False))
    data = load_results(out)
    (drive,) = data["drives"]
    assert drive["frames"] >= 1 and 0.0 <= drive["route_completion"] <= 1.0
    assert drive["driving_score"] == pytest.approx(drive["route_completion"] * drive["infraction_penalty"])
    assert len(drive["pushes"]) == 1 and drive["latency_ms"] > 0
    assert data["agent"]["kind"] == "wm" and "driving_score" in data["summary"]
    assert "World model" in comparison_table([data])


def test_bad_arguments_give_named_errors(tmp_path):
    from wmgen.cli import main
    from wmgen.eval.runner import EvalConfig, run_eval

    with pytest.raises(ValueError, match="unknown scenario 'moon'"):
        run_eval(EvalConfig(checkpoint=None, expert=True, out=str(tmp_path / "r.json"), scenarios=("moon",)))
    with pytest.raises(ValueError, match="either --checkpoint"):
        EvalConfig(checkpoint=None, out="x")
    assert main(["eval", "--checkpoint", str(tmp_path / "nope"), "--out", str(tmp_path / "r.json")]) == 2
    other = tmp_path / "other" / "step_000001"
    other.mkdir(parents=True)
    (other / "config.json").write_text(json.dumps({"format": 99, "model": {}}))
    (other / "model.safetensors").write_bytes(b"")
    from wmgen.training.checkpoint import CheckpointError, load_model

    with pytest.raises(CheckpointError, match="format 99"):
        load_model(other)
    assert main(["compare", str(tmp_path / "missing.json")]) == 2


def _results(scores, pushes=None, disturb=""):
    cfg = {"scenarios": ["highway"], "seeds": 1, "episodes": len(scores), "steps": 10, "appearance": "train",
           "disturb": disturb}
    drives = [{"scenario": "highway", "seed": i, "appearance": "clear", "driving_score": s, "route_completion": s,
               "crashed": s < 1, "off_road": False, "pushes": [] if pushes is None else pushes[i]}
              for i, s in enumerate(scores)]
    return {"format": "wmgen-eval-v1", "config": cfg, "agent": {"kind": "bc"}, "summary": {}, "drives": drives}


def test_paired_difference_on_hand_made_drives():
    from wmgen.eval.table import paired_difference, paired_table

    base = _results([0.5, 1.0, 0.6, 0.2], pushes=[[{"recovered": False}], [], [{"recovered": True}], [{"recovered": False}]])
    other = _results([0.7, 1.0, 0.3, 0.6], pushes=[[{"recovered": True}], [{"recovered": True}], [], [{"recovered": True}]])
    other["drives"] = other["drives"][::-1]  # pairing is by drive, not by position
    p = paired_difference(base, other, "driving_score")
    assert p["mean"] == pytest.approx((0.2 + 0.0 - 0.3 + 0.4) / 4)
    assert (p["above"], p["level"], p["below"], p["n"]) == (2, 1, 1, 4)
    assert p["lo"] <= p["mean"] <= p["hi"] and p["lo"] >= -0.3 and p["hi"] <= 0.4
    assert paired_difference(base, other, "driving_score") == p  # seeded: the same interval every time
    r = paired_difference(base, other, "recovery_rate")  # only drives where both reached a push
    assert r["n"] == 2 and r["mean"] == pytest.approx(1.0)
    same = paired_difference(base, base, "driving_score")
    assert same["mean"] == 0.0 and same["lo"] == same["hi"] == 0.0 and same["level"] == 4
    table = paired_table([base, other], ["A", "B"])
    assert "| Driving score | +7.5 [" in table and "2/1/1 of 4" in table
    assert "| Crash rate % | +0.0 [+0.0, +0.0]; 0/4/0 of 4 |" in table
    safer = paired_table([base, _results([1.0] * 4)], ["A", "C"])  # three crashes fewer: better on 3 drives
    assert "| Crash rate % | -75.0 [" in safer and "3/1/0 of 4" in safer
    with pytest.raises(ValueError, match="config field 'disturb'"):
        paired_difference(base, _results([0.1] * 4, disturb="30@5:3"), "driving_score")


def test_compare_paired_cli(tmp_path, capsys):
    from wmgen.cli import main

    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_results([0.5, 0.5])))
    b.write_text(json.dumps(_results([1.0, 0.5])))
    assert main(["compare", str(a), str(b), "--paired", "--names", "A,B"]) == 0
    out = capsys.readouterr().out
    assert "Paired by drive against A" in out and "+25.0 [+0.0, +50.0]; 1/1/0 of 2" in out
    assert main(["compare", str(a), "--paired"]) == 2
    assert "at least two results files" in capsys.readouterr().err


def test_pool_training_seeds_averages_each_drive(tmp_path, capsys):
    from wmgen.cli import main
    from wmgen.eval.table import pool_training_seeds

    def full(scores, recovered):
        r = _results(scores, pushes=[[{"recovered": x, "time_to_recover_s": 1.0, "peak_deviation_m": 2.0}]
                                     for x in recovered])
        for d in r["drives"]:
            d.update(group=0, infraction_penalty=1.0, completed_without_crash=False, mean_speed=10.0, jerk=0.1,
                     min_ttc_s=None, reward=1.0, latency_ms=5.0)
        return r

    a, b = full([0.2, 1.0], [True, False]), full([0.6, 1.0], [False, False])
    b["drives"] = b["drives"][::-1]
    pooled = pool_training_seeds([a, b])
    first = next(d for d in pooled["drives"] if d["seed"] == 0)
    assert first["driving_score"] == pytest.approx(0.4) and first["crashed"] == 1.0  # both crashed (score < 1)
    assert len(first["pushes"]) == 2
    assert pooled["summary"]["driving_score"]["mean"] == pytest.approx(0.7)
    assert pooled["summary"]["recovery_rate"]["mean"] == pytest.approx(0.25)
    assert pooled["per_scenario"]["highway"]["driving_score"]["mean"] == pytest.approx(0.7)
    with pytest.raises(ValueError, match=r"b.json: cannot pool with a.json: config field 'steps'"):
        pool_training_seeds([a, {**b, "config": {**b["config"], "steps": 99}}], ["a.json", "b.json"])
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(a))
    pb.write_text(json.dumps(b))
    assert main(["compare", f"{pa}+{pb}", str(pa), "--paired", "--names", "pooled,A"]) == 0
    assert "| Driving score | -10.0 [" in capsys.readouterr().out  # A (0.2, 1.0) minus pooled (0.4, 1.0)


def test_recorded_drives_are_taken_round_robin_over_scenarios():
    from wmgen.eval.recording import recorded_indices

    # plan order is group -> scenario -> episode: 4 scenarios x 2 episodes, the first drive of each first
    assert recorded_indices(num_scenarios=4, episodes=2, groups=3, count=4) == [0, 2, 4, 6]
    assert recorded_indices(num_scenarios=4, episodes=2, groups=3, count=5) == [0, 1, 2, 4, 6]
    assert recorded_indices(num_scenarios=2, episodes=1, groups=2, count=3) == [0, 1, 2]  # next group after
    assert recorded_indices(num_scenarios=1, episodes=2, groups=1, count=9) == [0, 1]


def test_eval_writes_videos_and_a_rerun_recording_of_unchanged_drives(tiny_checkpoint, tmp_path, monkeypatch):
    home = tmp_path / "home"
    home.mkdir()
    for var in ("HOME", "XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        monkeypatch.setenv(var, str(home))
    from rerun.chunk import RrdReader

    from wmgen.cli import main
    from wmgen.eval.table import load_results
    from wmgen.studio.render import read_video

    common = ["eval", "--checkpoint", str(tiny_checkpoint), "--scenarios", "highway,merge", "--seeds", "1",
              "--episodes", "1", "--steps", "8", "--disturb", "30@2:3", "--workers", "0", "--quiet"]
    assert main([*common, "--out", str(tmp_path / "plain.json")]) == 0
    rrd, videos = tmp_path / "rec" / "drives.rrd", tmp_path / "videos"
    assert main([*common, "--out", str(tmp_path / "rec.json"), "--video", str(videos), "--rerun", str(rrd),
                 "--record-drives", "1"]) == 0
    plain, rec = load_results(tmp_path / "plain.json"), load_results(tmp_path / "rec.json")
    keys = ("frames", "end", "route_completion", "infractions", "driving_score", "mean_speed", "pushes")
    assert [{k: d[k] for k in keys} for d in rec["drives"]] == [{k: d[k] for k in keys} for d in plain["drives"]]
    first = rec["drives"][0]
    assert rec["recordings"]["drives"] == [0]  # one drive asked for: the first scenario's
    (video,) = rec["recordings"]["videos"]
    assert video == str(videos / f"00_highway_{first['seed']}.mp4")
    frames = read_video(video)
    assert frames.shape[0] == first["frames"] and frames.shape[3] == 3 and frames.shape[2] >= 544
    summary = str(RrdReader(rrd).store().summary())
    base = f"/drives/00_highway_{first['seed']}"
    for entity in ("/camera/front", "/bev", "/speed", "/action/policy/steering", "/action/applied/steering", "/push"):
        assert base + entity in summary
    assert "/drives/01_" not in summary and rec["recordings"]["rerun"] == str(rrd)
    assert list(home.iterdir()) == []  # rerun wrote nothing into the (fake) home directory
    assert main([*common, "--out", str(tmp_path / "x.json"), "--rerun", str(tmp_path / "x.txt")]) == 2
