"""Faults a user or an attacker can cause, each met with one line, the right exit code and no
change outside the intended output: outputs that would replace data, damaged data, bad values.

Every test works on copies in tmp_path of the tiny dataset and checkpoint of conftest.py; the probes
and what they used to do are listed in docs/faults.md.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from wmgen.cli import main


def _tree(root: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under ``root``."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _run(capsys, *argv) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _error(err: str, command: str) -> str:
    """The error line; the command printed one line and no traceback."""
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if ln.startswith(f"wmgen {command}: error:")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def world(tiny_dataset, tiny_checkpoint, tmp_path):
    """Copies of the tiny dataset ("data") and checkpoint run ("run") in a fresh tmp_path."""
    shutil.copytree(tiny_dataset, tmp_path / "data")
    shutil.copytree(tiny_checkpoint, tmp_path / "run")
    return tmp_path


def _step(world: Path) -> Path:
    return max((world / "run").glob("step_*"))


# ----------------------------------------------------------------------------- output policy


def test_eval_refuses_outputs_that_replace_data_before_any_drive(world, capsys, monkeypatch):
    from wmgen.eval import runner

    monkeypatch.setattr(runner, "plan_drives", lambda cfg: pytest.fail("eval started driving"))
    (world / "old.json").write_text("{}")
    before = _tree(world)
    base = ["eval", "--expert", "--scenarios", "highway", "--seeds", "1", "--episodes", "1", "--steps", "3",
            "--workers", "0", "--quiet"]
    for out, words in ((_step(world) / "model.safetensors", "dataset or checkpoint folder"),
                       (world / "data" / "r.json", "dataset or checkpoint folder"),
                       (world / "old.json", "exists; pass --overwrite"),
                       (world / "data", "is a directory")):
        rc, _, err = _run(capsys, *base, "--out", out)
        assert rc == 2 and words in _error(err, "eval")
    rc, _, err = _run(capsys, *base, "--out", world / "new.json", "--video", _step(world))
    assert rc == 2 and "checkpoint folder" in _error(err, "eval")
    assert _tree(world) == before


def test_eval_overwrite_replaces_only_its_results(world, capsys):
    (world / "old.json").write_text("{}")
    before = _tree(world)
    rc, _, err = _run(capsys, "eval", "--expert", "--scenarios", "highway", "--seeds", "1", "--episodes", "1",
                      "--steps", "3", "--workers", "0", "--quiet", "--out", world / "old.json", "--overwrite")
    assert rc == 0, err
    assert json.loads((world / "old.json").read_text())["format"] == "wmgen-eval-v1"
    after = _tree(world)
    assert {k for k in after if after[k] != before.get(k)} == {"old.json"}


def test_decode_refuses_an_earlier_output_and_overwrite_replaces_it_whole(world, capsys):
    out = world / "dec"
    common = ["decode", "--checkpoint", world / "run", "--data", world / "data", "--frames", "3", "--quiet"]
    rc, _, err = _run(capsys, *common, "--episodes", "0,1", "--out", out)
    assert rc == 0, err
    before = _tree(world)
    rc, _, err = _run(capsys, *common, "--episodes", "0", "--out", out)
    assert rc == 2 and "pass --overwrite" in _error(err, "decode")
    assert _tree(world) == before
    rc, _, err = _run(capsys, *common, "--episodes", "0", "--out", out, "--overwrite")
    assert rc == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert [e["name"] for e in summary["episodes"]] == ["drive_0000"]
    assert sorted(p.name for p in out.iterdir()) == ["drive_0000", "summary.json"]  # no stale drive_0001
    after = _tree(world)
    changed = (after.keys() ^ before.keys()) | {k for k in after.keys() & before.keys() if after[k] != before[k]}
    assert changed and all(k.startswith("dec/") for k in changed)


def test_decode_refuses_data_and_foreign_folders(world, capsys):
    (world / "mine").mkdir()
    (world / "mine" / "notes.txt").write_text("keep")
    before = _tree(world)
    common = ["decode", "--checkpoint", world / "run", "--data", world / "data", "--episodes", "0", "--quiet"]
    for out, extra, words in ((world / "data", [], "is a dataset folder"),
                              (_step(world), ["--overwrite"], "is a checkpoint folder"),
                              (world / "run", ["--overwrite"], "is a training run"),
                              (world / "mine", ["--overwrite"], "not an earlier output")):
        rc, _, err = _run(capsys, *common, "--out", out, *extra)
        assert rc == 2 and words in _error(err, "decode")
    assert _tree(world) == before


def test_train_never_writes_into_a_checkpoint_a_run_or_a_dataset(world, capsys):
    before = _tree(world)
    common = ["train", "--data", world / "data", "--preset", "tiny", "--steps", "1", "--batch-size", "1",
              "--window", "4", "--quiet"]
    for out, extra, words in ((_step(world), ["--resume"], "give its run folder to --resume"),
                              (world / "run" / "inner", [], "a run cannot live inside another"),
                              (world / "data", [], "is a dataset folder"),
                              (world / "data" / "run", [], "inside"),
                              (world / "run", [], "pass --resume")):
        rc, _, err = _run(capsys, *common, "--out", out, *extra)
        assert rc == 2 and words in _error(err, "train")
    assert _tree(world) == before


def test_a_failed_train_leaves_nothing_and_a_failed_start_does_not_block(world, capsys):
    common = ["train", "--data", world / "data", "--preset", "tiny", "--steps", "1", "--batch-size", "1", "--quiet"]
    rc, _, err = _run(capsys, *common, "--window", "1000", "--out", world / "new")
    assert rc == 2 and "--window" in _error(err, "train") and not (world / "new").exists()
    # what a start killed before its first checkpoint leaves: a rerun starts afresh there
    (world / "new").mkdir()
    (world / "new" / "train_config.json").write_text("{}")
    (world / "new" / "metrics.jsonl").write_text("")
    rc, _, err = _run(capsys, *common, "--window", "4", "--out", world / "new")
    assert rc == 0, err
    assert (world / "new" / "latest.json").is_file()


def test_posthoc_trainers_refuse_a_checkpoint_folder_before_loading(world, capsys):
    before = _tree(world)
    rc, _, err = _run(capsys, "train-decoder", "--checkpoint", world / "run", "--decoder", "stylegan",
                      "--data", world / "data", "--out", _step(world), "--steps", "1", "--quiet")
    assert rc == 2 and "is a checkpoint folder" in _error(err, "train-decoder")
    rc, _, err = _run(capsys, "train-vae", "--data", world / "data", "--out", world / "run" / "vae",
                      "--steps", "1", "--quiet")
    assert rc == 2 and "inside" in _error(err, "train-vae")
    assert _tree(world) == before


def test_collect_refuses_runs_checkpoints_and_files_and_checks_values_first(world, capsys):
    (world / "x.rrd").write_bytes(b"old")
    before = _tree(world)
    common = ["collect", "--preset", "tiny", "--scenarios", "highway", "--episodes", "1", "--steps", "3",
              "--workers", "0", "--quiet"]
    for argv, words in (([*common, "--out", world / "run"], "is a training run"),
                        ([*common, "--out", _step(world) / "d"], "dataset or checkpoint folder"),
                        ([*common, "--out", world / "x.rrd"], "is a file"),
                        ([*common, "--out", world / "d", "--rerun", world / "x.rrd"], "exists; pass --overwrite"),
                        ([*common, "--out", world / "d", "--seed=-1"], "seed must be in [0, "),
                        ([*common, "--out", world / "d", "--seed", str(10**20)], "seed must be in [0, "),
                        ([*common, "--out", world / "d", "--episodes", str(10**8)], "episodes must be <= 100003"),
                        ([*common, "--out", world / "d", "--steps", str(10**9)], "steps must be <= 36000")):
        rc, _, err = _run(capsys, *argv)
        assert rc == 2 and words in _error(err, "collect")
    assert _tree(world) == before and not (world / "d").exists()


def test_demo_refuses_a_foreign_folder(world, capsys):
    (world / "mine").mkdir()
    (world / "mine" / "notes.txt").write_text("keep")
    before = _tree(world)
    for extra, words in (([], "pass --overwrite"), (["--overwrite"], "no demo.json")):
        rc, _, err = _run(capsys, "demo", "--no-serve", "--tiny", "--quiet", "--out", world / "mine", *extra)
        assert rc == 2 and words in _error(err, "demo")
    rc, _, err = _run(capsys, "demo", "--no-serve", "--tiny", "--quiet", "--out", world / "data" / "demo")
    assert rc == 2 and "dataset or checkpoint folder" in _error(err, "demo")
    assert _tree(world) == before


# ----------------------------------------------------------------------------- damaged data


def test_flipped_bytes_in_a_shard_are_named_by_train(world, capsys):
    shard = world / "data" / "shard_000000.h5"
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    shard.write_bytes(bytes(raw))
    rc, _, err = _run(capsys, "train", "--data", world / "data", "--out", world / "new", "--preset", "tiny",
                      "--steps", "1", "--batch-size", "1", "--window", "4", "--quiet")
    line = _error(err, "train")
    assert rc == 1 and "shard_000000.h5" in line and "sha256" in line and f"wmgen info {world / 'data'}" in line
    assert not (world / "new").exists()


def test_a_foreign_file_is_refused_by_info_and_train_alike(world, capsys):
    foreign = world / "data" / "extra.h5"
    foreign.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    rc, _, err = _run(capsys, "info", world / "data")
    assert rc == 1 and "extra.h5: unknown file, not part of this dataset" in err
    rc, _, err = _run(capsys, "train", "--data", world / "data", "--out", world / "new", "--preset", "tiny",
                      "--steps", "1", "--batch-size", "1", "--window", "4", "--quiet")
    assert rc == 1 and "extra.h5: unknown file, not part of this dataset" in _error(err, "train")


def test_damaged_model_file_is_named_and_the_previous_step_suggested(world, capsys, tiny_dataset):
    run = world / "run2"
    rc, _, err = _run(capsys, "train", "--data", world / "data", "--out", run, "--preset", "tiny", "--steps", "2",
                      "--batch-size", "1", "--window", "4", "--checkpoint-every", "1", "--quiet")
    assert rc == 0, err
    weights = run / "step_000002" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])  # truncated
    for argv in (["eval", "--checkpoint", run, "--scenarios", "highway", "--seeds", "1", "--episodes", "1",
                  "--steps", "2", "--workers", "0", "--quiet", "--out", world / "r.json"],
                 ["decode", "--checkpoint", run, "--data", world / "data", "--episodes", "0", "--quiet",
                  "--out", world / "dec"]):
        rc, _, err = _run(capsys, *argv)
        line = _error(err, argv[0])
        assert rc == 1 and "step_000002/model.safetensors" in line and "--checkpoint" in line
        assert "step_000001" in line


def test_resume_falls_back_to_the_previous_kept_step(world, capsys):
    run = world / "run2"
    args = ["train", "--data", world / "data", "--out", run, "--preset", "tiny", "--steps", "2", "--batch-size",
            "1", "--window", "4", "--checkpoint-every", "1", "--quiet", "--json"]
    assert _run(capsys, *args)[0] == 0
    weights = run / "step_000002" / "model.safetensors"
    raw = bytearray(weights.read_bytes())
    raw[-10] ^= 0xFF  # flipped bytes in the tensor data: only the checksum sees them
    weights.write_bytes(bytes(raw))
    rc, out, err = _run(capsys, *args, "--resume")
    assert rc == 0, err
    assert "resuming from step_000001" in err and "model.safetensors: damaged" in err
    summary = json.loads(out)
    assert summary["steps"] == 2 and summary["steps_this_call"] == 1
    assert json.loads((run / "latest.json").read_text())["checkpoint"] == "step_000002"


def test_bad_config_json_fields_are_named(world, capsys):
    config = _step(world) / "config.json"
    good = json.loads(config.read_text())
    argv = ["eval", "--checkpoint", world / "run", "--scenarios", "highway", "--seeds", "1", "--episodes", "1",
            "--steps", "2", "--workers", "0", "--quiet", "--out", world / "r.json"]
    bad = json.loads(json.dumps(good))
    bad["model"]["rssm"]["state_dim"] = "16"
    config.write_text(json.dumps(bad))
    (_step(world) / "checksums.json").unlink()  # a hand edit, not damage: the fields are still checked
    rc, _, err = _run(capsys, *argv)
    assert rc == 1 and "field model.rssm.state_dim: expected int, got '16' (str)" in _error(err, "eval")
    del bad["model"]["rssm"]["state_dim"]
    config.write_text(json.dumps(bad))
    rc, _, err = _run(capsys, *argv)
    assert rc == 1 and "field model.rssm.state_dim is missing" in _error(err, "eval")


@pytest.mark.parametrize("item, words", [
    ("switch_prob=abc", "model override switch_prob='abc': expected float, got 'abc' (str)"),
    ("rssm.min_std=abc", "model override rssm.min_std='abc': expected float"),
    ("rssm.state_dim=0", "rssm.state_dim must be >= 1"),
    ("encoder={}", "give its fields one by one"),
    ("nope=1", "unknown model config field 'nope'"),
])
def test_set_values_are_checked_before_training(world, capsys, item, words):
    rc, _, err = _run(capsys, "train", "--data", world / "data", "--out", world / "new", "--preset", "tiny",
                      "--steps", "1", "--batch-size", "1", "--window", "4", "--quiet", "--set", item)
    assert rc == 2 and words in _error(err, "train")
    assert not (world / "new").exists()


def test_numeric_ranges_are_checked_before_any_work(world, capsys):
    common = ["--data", world / "data", "--out", world / "new", "--quiet"]
    for argv, words in ((["train", *common, "--preset", "tiny", "--seed=-1"], "train.seed must be in [0, 2**32)"),
                        (["train", *common, "--preset", "tiny", "--seed", str(2**32)], "train.seed"),
                        (["train", *common, "--preset", "tiny", "--window", "31"], "or less"),
                        (["decode", "--checkpoint", world / "run", "--scenario", "highway", "--seed=-1",
                          "--out", world / "new"], "--seed must be in [0, 2**32)"),
                        (["eval", "--expert", "--episodes", "101", "--out", world / "new.json"], "at most 100")):
        rc, _, err = _run(capsys, *argv)
        assert rc == 2 and words in _error(err, argv[0])
    assert not (world / "new").exists() and not (world / "new.json").exists()


# ----------------------------------------------------------------------------- a lost manifest


def test_repair_manifest_rebuilds_the_same_manifest(world, capsys):
    manifest = world / "data" / "manifest.json"
    original = json.loads(manifest.read_text())
    shards = {k: v for k, v in _tree(world / "data").items() if k.endswith(".h5")}
    manifest.unlink()
    rc, _, err = _run(capsys, "info", world / "data")
    assert rc == 1 and "missing" in err
    rc, out, err = _run(capsys, "info", world / "data", "--repair-manifest")
    assert rc == 0, err
    assert "rebuilt" in out and "valid: yes" in out
    rebuilt = json.loads(manifest.read_text())
    for key in ("collection_id", "collect_args", "plan", "shards", "sensor_config", "num_shards"):
        assert rebuilt[key] == original[key], key
    assert {k: v for k, v in _tree(world / "data").items() if k.endswith(".h5")} == shards
    rc, _, err = _run(capsys, "info", world / "data", "--repair-manifest")
    assert rc == 2 and "nothing to repair" in _error(err, "info")


def test_collect_resume_adopts_the_shards_of_a_lost_manifest(world, capsys):
    shards = {k: v for k, v in _tree(world / "data").items() if k.endswith(".h5")}
    (world / "data" / "manifest.json").unlink()
    args = ["collect", "--out", world / "data", "--preset", "tiny", "--scenarios", "highway,racetrack",
            "--episodes", "2", "--steps", "30", "--drives-per-shard", "1", "--workers", "0", "--quiet", "--resume"]
    rc, _, err = _run(capsys, *args, "--seed", "1")  # other arguments: not this collection's shards
    assert rc == 2 and "collection_id differs" in _error(err, "collect")
    rc, _, err = _run(capsys, *args, "--seed", "0")
    assert rc == 0, err
    assert {k: v for k, v in _tree(world / "data").items() if k.endswith(".h5")} == shards  # nothing redone
    assert main(["info", str(world / "data")]) == 0


def test_a_moved_run_resumes_and_a_foreign_manifest_above_is_no_dataset(world, tiny_dataset, capsys):
    from wmgen.fileio import check_output_dir

    moved = world / "moved"
    shutil.move(world / "run", moved)
    rc, out, err = _run(capsys, "train", "--data", tiny_dataset, "--out", moved, "--preset", "tiny", "--steps", "2",
                        "--batch-size", "1", "--window", "4", "--resume", "--quiet", "--json")
    assert rc == 0, err
    assert json.loads(out)["steps_this_call"] == 0
    (world / "manifest.json").write_text(json.dumps({"name": "a web app"}))  # a generic name, not wmgen's
    assert check_output_dir(world / "out") == world / "out"


def test_a_results_file_of_the_wrong_shape_is_named_before_any_work(world, capsys):
    bad = {"list.json": "[1, 2]", "no-agent.json": json.dumps({"format": "wmgen-eval-v1", "config": {}, "summary": {},
                                                                "per_scenario": {}, "drives": []}),
           "broken.json": "{not json"}
    for name, text in bad.items():
        (world / name).write_text(text)
    for name, words in (("list.json", "not a wmgen eval results file"), ("no-agent.json", "field 'agent'"),
                        ("broken.json", "not JSON")):
        out = world / f"r-{name}.html"
        assert main(["report", "--checkpoint", str(world / "run"), "--out", str(out), "--results",
                     str(world / name)]) == 1
        assert words in _error(capsys.readouterr().err, "report") and not out.exists()
        assert main(["compare", str(world / name)]) == 1
        assert words in _error(capsys.readouterr().err, "compare")
