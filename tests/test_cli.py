"""The command line as a person uses it: help, collect -> info -> train, and clear errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from wmgen.cli import build_parser, main

COMMANDS = ["collect", "info", "train", "decoders", "scenarios"]


def wmgen(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "RERUN_ANALYTICS": "0"}
    return subprocess.run([sys.executable, "-m", "wmgen.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_help_lists_every_command():
    out = wmgen("--help")
    assert out.returncode == 0
    for cmd in COMMANDS:
        assert cmd in out.stdout


@pytest.mark.parametrize("cmd", COMMANDS)
def test_command_help(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    assert "usage: wmgen " + cmd in capsys.readouterr().out


def test_collect_info_train_end_to_end(tmp_path):
    data, run = tmp_path / "data", tmp_path / "run"
    out = wmgen("collect", "--out", str(data), "--preset", "tiny", "--scenarios", "highway,roundabout",
                "--episodes", "2", "--steps", "20", "--workers", "2", "--seed", "3", "--quiet")
    assert out.returncode == 0, out.stderr
    info = wmgen("info", str(data), "--json")
    assert info.returncode == 0, info.stderr
    summary = json.loads(info.stdout)
    assert summary["problems"] == []
    assert sorted(summary["scenarios"]) == ["highway", "roundabout"]
    rrd = tmp_path / "drives.rrd"
    assert wmgen("info", str(data), "--rerun", str(rrd)).returncode == 0 and rrd.stat().st_size > 1000
    out = wmgen("train", "--data", str(data), "--out", str(run), "--preset", "tiny", "--steps", "2",
                "--window", "6", "--quiet", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["steps"] == 2

    # a damaged shard is named, with exit code 1
    shard = sorted(data.glob("*.h5"))[0]
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    shard.write_bytes(bytes(raw))
    bad = wmgen("info", str(data))
    assert bad.returncode == 1 and shard.name in bad.stderr


def test_user_errors_are_one_line_with_exit_2(tmp_path, capsys):
    assert main(["collect", "--out", str(tmp_path / "d"), "--scenarios", "moon", "--episodes", "1",
                 "--workers", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "moon" in err and "highway" in err  # names the bad value and the known ones
    assert main(["info", str(tmp_path / "missing")]) != 0
    assert main(["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r"), "--preset", "tiny"]) == 2


def test_scenarios_json_lists_routes():
    out = wmgen("scenarios", "--json")
    rows = json.loads(out.stdout)["scenarios"]
    assert {r["name"] for r in rows} >= {"highway", "merge", "roundabout", "racetrack", "intersection"}
    assert all(r["route"] for r in rows)


def test_parser_defaults_are_sane():
    args = build_parser().parse_args(["collect", "--out", "x"])
    assert args.workers == 2 and args.preset == "small" and args.resume is False
    assert args.action_noise == (0.0, 0.0)


def test_collect_action_noise_and_preset_arguments(capsys):
    args = build_parser().parse_args(["collect", "--out", "x", "--action-noise", "0.1,0.3", "--preset", "small-far"])
    assert args.action_noise == (0.1, 0.3) and args.preset == "small-far"
    for bad in ("0.1", "0.1,x", "0.1,1.5"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["collect", "--out", "x", "--action-noise", bad])
        assert "--action-noise" in capsys.readouterr().err
