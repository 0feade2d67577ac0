"""Training loop: checkpoints rebuild the model alone, resume continues the same schedule,
non-finite losses stop the run, BC mode trains too."""

from __future__ import annotations

import json

import pytest
import torch

from wmgen.training.checkpoint import CheckpointError, load_model, resolve_checkpoint
from wmgen.training.config import TrainConfig
from wmgen.training.loop import TrainingError, train


def _cfg(data, out, **kw) -> TrainConfig:
    base = dict(data=str(data), out=str(out), preset="tiny", steps=6, batch_size=2, window=6,
                checkpoint_every=3, log_every=1, progress=False, seed=1)
    base.update(kw)
    return TrainConfig(**base)


def test_train_writes_checkpoint_that_rebuilds_from_config(tiny_dataset, tmp_path):
    summary = train(_cfg(tiny_dataset, tmp_path / "run"))
    assert summary["steps"] == 6
    ckpt = resolve_checkpoint(tmp_path / "run")
    assert ckpt.name == "step_000006"
    for name in ("config.json", "model.safetensors", "training_state.safetensors", "provenance.json"):
        assert (ckpt / name).is_file(), name
    assert json.loads((ckpt / "config.json").read_text())["sensors"]["bev"]["size"] == 32
    prov = json.loads((ckpt / "provenance.json").read_text())
    assert prov["data_manifest_sha256"] and prov["wmgen_version"]
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(ln)["step"] for ln in lines] == [1, 2, 3, 4, 5, 6]

    # save -> load gives bit-identical outputs
    a, _ = load_model(ckpt)
    b, _ = load_model(tmp_path / "run")
    from wmgen.data.dataset import EpisodeWindowDataset

    batch = torch.utils.data.default_collate([EpisodeWindowDataset(tiny_dataset, window=6)[0]])
    with torch.no_grad():
        oa, ob = a.encode(batch), b.encode(batch)
        ra, rb = a.observe(oa, batch["action"], sample=False), b.observe(ob, batch["action"], sample=False)
    assert torch.equal(oa, ob)
    assert torch.equal(a.decode(ra).rgb, b.decode(rb).rgb)


def test_resume_continues_the_same_schedule(tiny_dataset, tmp_path):
    full = train(_cfg(tiny_dataset, tmp_path / "full"))
    # an interrupted run: as if killed after step 3's checkpoint (newer one gone, latest -> 3)
    import shutil

    train(_cfg(tiny_dataset, tmp_path / "cut", steps=6, checkpoint_every=3))
    shutil.rmtree(tmp_path / "cut" / "step_000006")
    (tmp_path / "cut" / "latest.json").write_text(json.dumps({"checkpoint": "step_000003", "step": 3}))
    resumed = train(_cfg(tiny_dataset, tmp_path / "cut", resume=True))
    assert resumed["steps"] == 6 and resumed["steps_this_call"] == 3
    assert resumed["final"]["total"] == pytest.approx(full["final"]["total"], rel=1e-5)
    lines = [json.loads(ln) for ln in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert [ln["step"] for ln in lines] == [1, 2, 3, 4, 5, 6]
    full_lr = [json.loads(ln)["lr"] for ln in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    assert [ln["lr"] for ln in lines] == pytest.approx(full_lr)


def test_resume_refuses_changed_settings_and_fresh_run_refuses_existing_dir(tiny_dataset, tmp_path):
    train(_cfg(tiny_dataset, tmp_path / "run", steps=3))
    with pytest.raises(FileExistsError, match="--resume"):
        train(_cfg(tiny_dataset, tmp_path / "run", steps=3))
    with pytest.raises(TrainingError, match="lr"):
        train(_cfg(tiny_dataset, tmp_path / "run", steps=3, lr=0.5, resume=True))


def test_non_finite_loss_stops_with_named_term(tiny_dataset, tmp_path):
    with pytest.raises(TrainingError, match=r"non-finite loss at step 1: .*rgb"):
        train(_cfg(tiny_dataset, tmp_path / "run", model_overrides={"decoder_config": {
            "style_dim": 32, "base_channels": 32, "min_channels": 16, "rgb_weight": float("nan")}}))


def test_bc_mode_trains(tiny_dataset, tmp_path):
    summary = train(_cfg(tiny_dataset, tmp_path / "bc", mode="bc", steps=3))
    assert "kl" not in summary["final"] and summary["steps"] == 3
    model, meta = load_model(tmp_path / "bc")
    assert meta["config"]["mode"] == "bc"


def test_load_model_errors_name_the_problem(tmp_path):
    with pytest.raises(CheckpointError, match="not a wmgen checkpoint"):
        load_model(tmp_path)


def test_one_cycle_schedule_shape():
    from wmgen.training.loop import one_cycle

    f = one_cycle(100, 0.1)
    values = [f(k) for k in range(101)]
    assert values[0] == pytest.approx(1 / 25) and max(values) == pytest.approx(1.0) and values.index(1.0) == 10
    assert values[-1] == pytest.approx(1e-4) and all(a >= b for a, b in zip(values[10:], values[11:]))
    for total in (1, 2, 3, 10):  # short runs must not divide by zero
        assert all(0 < one_cycle(total, 0.1)(k) <= 1 for k in range(total + 1))


def test_kill_9_then_resume_matches_an_uninterrupted_run(tiny_dataset, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    args = ["--data", str(tiny_dataset), "--preset", "tiny", "--steps", "8", "--batch-size", "1",
            "--window", "4", "--seed", "2", "--checkpoint-every", "2", "--quiet"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    full = tmp_path / "full"
    subprocess.run([sys.executable, "-m", "wmgen.cli", "train", *args, "--out", str(full)], check=True, env=env,
                   capture_output=True, timeout=300)
    cut = tmp_path / "cut"
    # kill -9 as soon as the first checkpoint (step 2) has landed
    proc = subprocess.Popen([sys.executable, "-m", "wmgen.cli", "train", *args, "--out", str(cut)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while not (cut / "latest.json").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    subprocess.run([sys.executable, "-m", "wmgen.cli", "train", *args, "--out", str(cut), "--resume"], check=True,
                   env=env, capture_output=True, timeout=300)
    a = json.loads((full / "train_summary.json").read_text())
    b = json.loads((cut / "train_summary.json").read_text())
    assert b["steps"] == a["steps"] == 8
    assert b["final"]["total"] == pytest.approx(a["final"]["total"], rel=1e-5)
