"""Shared fixtures: a tiny real dataset collected once per test session."""

from __future__ import annotations

import os

import pytest

# rerun must not prompt or phone home from tests
os.environ.setdefault("RERUN_ANALYTICS", "0")
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """2 short expert drives (highway, racetrack), tiny sensors, collected in-process."""
    from wmgen.data.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("tiny_data") / "data"
    collect(
        CollectConfig(out=str(out), preset="tiny", scenarios=("highway", "racetrack"), episodes=2,
                      steps=30, workers=0, seed=0, drives_per_shard=1),
        progress=False,
    )
    return out


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_dataset, tmp_path_factory):
    """A tiny world-model (mode wm) run trained for 2 steps on ``tiny_dataset``: a real
    checkpoint folder in wmgen's format, for commands that load one (eval, decode, view, report)."""
    from wmgen.training.config import TrainConfig
    from wmgen.training.loop import train

    run = tmp_path_factory.mktemp("tiny_ckpt") / "run"
    train(TrainConfig(data=str(tiny_dataset), out=str(run), preset="tiny", steps=2, batch_size=1, window=4,
                      progress=False))
    return run
