"""Run-folder plumbing shared by the post-hoc trainers (``wmgen train-vae``,
``wmgen train-decoder``): the same layout and guarantees as the world model's runs.

    RUN/train_config.json      the trainer's config (resume must match it, steps aside)
    RUN/metrics.jsonl          one JSON line per logged step
    RUN/latest.json            {"checkpoint": "step_000400", "step": 400}   <- replaced atomically
    RUN/step_000400/           written as RUN/.step_000400.tmp, then renamed into place
        training_state.safetensors / training_state.json   (optimizer, scheduler, torch RNG, step)
        + what the trainer puts there (its model files)

Batches and noise of step k depend only on (seed, k), so a run killed at any moment and
resumed continues exactly as the uninterrupted run would have.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from wmgen.training.checkpoint import resume_checkpoint, write_step_folder, write_training_state

from wmgen.errors import WmgenError
from wmgen.fileio import atomic_write_json, atomic_write_text, check_output_dir


class RunError(WmgenError, ValueError):
    """A run folder cannot be created or resumed as asked."""


def check_run(out: str | os.PathLike, resume: bool) -> Path:
    """The output policy of a run folder (``wmgen.fileio.check_output_dir``), before any work."""
    return check_output_dir(out, resume=resume, kind="run")


def prepare_run(
    out: str | os.PathLike,
    config,
    resume: bool,
    resume_free: tuple[str, ...] = ("out", "steps", "resume", "progress"),
    required: tuple[str, ...] = ("training_state.safetensors", "training_state.json"),
) -> Path | None:
    """Create/validate RUN; returns the checkpoint folder to resume from (or None): the newest
    sound one (``resume_checkpoint``), so a damaged latest step falls back to the one before."""
    run = check_run(out, resume)
    now = {k: v for k, v in asdict(config).items()}
    now = json.loads(json.dumps(now, default=str))
    ckpt = None
    if resume and run.is_dir():
        saved_path = run / "train_config.json"
        if saved_path.is_file() and (run / "latest.json").is_file():
            saved = json.loads(saved_path.read_text())
            diff = [k for k in now if k not in resume_free and saved.get(k) != now[k]]
            if diff:
                raise RunError(
                    f"{run}: --resume with different settings "
                    f"({', '.join(f'{k}: {saved.get(k)!r} -> {now[k]!r}' for k in diff)}); "
                    "resume with the original arguments or train into a new --out"
                )
        ckpt = resume_checkpoint(run, required)
    run.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run / "train_config.json", now)
    return ckpt


def truncate_metrics(run: Path, start_step: int) -> None:
    """Drop metrics lines after the checkpoint we resume from: they will be logged again."""
    path = run / "metrics.jsonl"
    if path.exists():
        kept = [
            ln
            for ln in path.read_text().splitlines()
            if ln and json.loads(ln)["step"] <= start_step
        ]
        atomic_write_text(path, "".join(ln + "\n" for ln in kept))  # a kill keeps the old lines


def append_metrics(run: Path, record: dict) -> None:
    with open(run / "metrics.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")


def step_seed(seed: int, step: int, salt: int = 0) -> int:
    """A generator seed that depends only on (seed, step): exact resume."""
    return int(np.random.default_rng([seed, step, salt]).integers(2**62))


def step_indices(seed: int, step: int, size: int, batch: int) -> list[int]:
    """Dataset indices of step ``step`` (the world model's StepSampler draw, one process)."""
    return np.random.default_rng([seed, step]).integers(0, size, size=batch).tolist()


def save_step(
    run: Path,
    step: int,
    optimizer: torch.optim.Optimizer,
    scheduler,
    extra_state: dict,
    write_model: Callable[[Path], None],
    extra_tensors: dict[str, torch.Tensor] | None = None,
    keep: int = 2,
) -> Path:
    """Write RUN/step_XXXXXX atomically (``write_model(tmp)`` adds the model files), point
    latest.json at it, keep the newest ``keep`` step folders."""

    def write(tmp: Path) -> None:
        write_model(tmp)
        write_training_state(tmp, optimizer, scheduler, step, extra_state, extra_tensors)

    return write_step_folder(run, step, write, keep)


def write_summary(run: Path, steps: int, start: int, t0: float, cpu0: float, final: dict, last) -> dict:
    """RUN/train_summary.json for a run that went from step ``start`` to ``steps``, timed
    from ``t0`` (perf_counter) and ``cpu0`` (process_time); returns it."""
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    summary = {
        "run": str(run),
        "steps": steps,
        "steps_this_call": steps - start,
        "wall_s": wall,
        "s_per_step": wall / max(1, steps - start),
        # CPU seconds of this process per step: the cost on an unloaded machine, whatever the load
        "cpu_s_per_step": cpu / max(1, steps - start),
        "final": final,
        "checkpoint": str(last) if last else None,
    }
    atomic_write_json(run / "train_summary.json", summary)
    return summary
