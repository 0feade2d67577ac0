"""``wmgen demo --no-serve --tiny`` end to end through ``wmgen.cli.main`` (about a minute)."""

from __future__ import annotations

import json
import resource
import time

import pytest

from wmgen.cli import main


def test_tiny_demo_writes_everything_and_prints_the_table(tmp_path, capsys):
    out = tmp_path / "demo"
    def cpu_s() -> float:  # this process and its finished worker processes
        return sum(resource.getrusage(w).ru_utime + resource.getrusage(w).ru_stime
                   for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))

    t0, c0 = time.perf_counter(), cpu_s()
    assert main(["demo", "--no-serve", "--tiny", "--out", str(out)]) == 0
    wall, cpu = time.perf_counter() - t0, cpu_s() - c0
    printed = capsys.readouterr().out
    # the metrics table: one column per agent, the paper's rows
    assert "| Metric | Expert | Behaviour cloning | World model |" in printed
    assert "| Driving score ↑ |" in printed and "| Recovered after push % ↑ |" in printed
    assert "wmgen demo finished" in printed
    for name in ("expert", "bc", "wm"):
        result = json.loads((out / "eval" / f"{name}.json").read_text())
        assert result["format"] == "wmgen-eval-v1" and result["config"]["disturb"]
        assert len(result["drives"]) == 1 and result["drives"][0]["pushes"]
    assert (out / "tiny-wm" / "latest.json").is_file() and (out / "tiny-bc" / "latest.json").is_file()
    videos = sorted((out / "decode").rglob("*.webm"))
    assert len(videos) == 3 and all(v.stat().st_size > 0 for v in videos)  # reconstruction + 2 pushes
    report = json.loads((out / "report.json").read_text())
    assert report["format"] == "wmgen-report-v1" and (out / "report.html").stat().st_size > 10_000
    assert [a["kind"] for a in report["sections"]["closed_loop"]["agents"]] == ["expert", "bc", "wm"]
    for path in (out / "report.html", out / "eval" / "wm.json", videos[0]):
        assert str(path) in printed  # the end says where everything went
    # the tiny model has no shipped decoder: every stage renders with the joint one, and says so
    demo = json.loads((out / "demo.json").read_text())
    assert demo["decoder"]["label"] == "joint" and demo["decoder"]["folder"] is None
    assert "decoder: joint (stylegan, trained with the world model); no decoder is shipped" in printed
    assert report["decoder"] == "joint" and json.loads((out / "decode" / "summary.json").read_text())["decoder"] == "joint"
    # CPU time, not wall time: the budget must hold on a shared CI machine too (wall ~70 s on 2
    # free cores; under heavy contention it stretches while the CPU time stays ~40 s)
    assert cpu < 150, f"tiny demo used {cpu:.0f} s of CPU ({wall:.0f} s wall)"


def test_demo_env_switch_and_missing_checkpoints(tmp_path, monkeypatch, capsys):
    from wmgen.demo import DemoConfig, shipped_checkpoints

    monkeypatch.setenv("WMGEN_DEMO_TINY", "1")
    assert DemoConfig().is_tiny
    monkeypatch.setenv("WMGEN_DEMO_TINY", "0")
    assert not DemoConfig().is_tiny
    with pytest.raises(FileNotFoundError, match="--checkpoints DIR"):
        shipped_checkpoints(str(tmp_path))
    assert main(["demo", "--no-serve", "--checkpoints", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "small-bev-wm/, small-bev-bc/" in capsys.readouterr().err  # the default: the scene-grid pair
    assert main(["demo", "--no-serve", "--pair", "small", "--checkpoints", str(tmp_path), "--out",
                 str(tmp_path / "o")]) == 2
    assert "small-wm/, small-bc/" in capsys.readouterr().err
    with pytest.raises(ValueError, match="demo.pair"):
        DemoConfig(pair="paper")
    shipped = shipped_checkpoints()  # this checkout ships both pairs
    assert (shipped / "small-bev-wm").is_dir() and shipped_checkpoints(pair="small") == shipped
