"""Checkpoints: folders of JSON + safetensors, written atomically, never unpickled.

A run directory::

    RUN/train_config.json            the TrainConfig of the run
    RUN/metrics.jsonl                one JSON line per logged step
    RUN/latest.json                  {"checkpoint": "step_000400"}   <- replaced atomically
    RUN/step_000400/
        config.json                  kind "world_model", WorldModelConfig (rebuilds the model) + sensor config
        model.safetensors            the model's weights
        training_state.safetensors   optimizer moments + RNG state
        training_state.json          step, optimizer/scheduler hyper-parameters, seeds
        provenance.json              wmgen/torch versions, git commit, data manifest hash, command

A checkpoint folder is written under a temporary name and renamed into place,
then ``latest.json`` is replaced: a kill at any moment leaves the previous
checkpoint intact and pointed to. ``RUN/step_*`` folders are also what
``--checkpoint`` accepts elsewhere (``RUN`` itself resolves through latest.json).

A step folder is a world-model folder (``wmgen.model.pretrained``, what
``WorldModel.save_pretrained`` writes) plus the training state; loading, checking and the
provenance live there, and the names below re-export them for the trainers.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from wmgen.fileio import atomic_write_json, file_sha256, latest_step
from wmgen.model.pretrained import (  # noqa: F401  (re-exported: the trainers' and tests' names)
    CHECKPOINT_FORMAT,
    CHECKSUMS,
    CheckpointError,
    CorruptCheckpointError,
    git_commit,
    load_world_model,
    provenance,
    resolve_checkpoint,
    verify_step_folder,
    world_model_config,
)
from wmgen.model.world_model import WorldModel

write_json_atomic = atomic_write_json


def _optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Split an optimizer state dict into flat tensors (safetensors) and JSON-able rest."""
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"optim.{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(pid), {})[k] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _optimizer_state(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        if key.startswith("optim."):
            _, pid, name = key.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    for pid, st in meta["scalars"].items():
        state.setdefault(int(pid), {}).update(st)
    return {"state": state, "param_groups": meta["param_groups"]}


def write_training_state(
    folder: Path, optimizer: torch.optim.Optimizer, scheduler, step: int, extra_state: dict,
    extra_tensors: dict[str, torch.Tensor] | None = None,
) -> None:
    """training_state.safetensors (optimizer tensors, torch RNG, ``extra_tensors``) and
    training_state.json (step, optimizer layout, scheduler, ``extra_state``) into ``folder``."""
    tensors, optim_meta = _optimizer_tensors(optimizer)
    tensors["rng.torch"] = torch.get_rng_state()
    tensors.update(extra_tensors or {})
    save_file(tensors, str(folder / "training_state.safetensors"))
    write_json_atomic(folder / "training_state.json", {
        "step": step, "optimizer": optim_meta,
        "scheduler": scheduler.state_dict() if scheduler is not None else None, **extra_state,
    })


def write_step_folder(run_dir: str | os.PathLike, step: int, write: Callable[[Path], None], keep: int = 2) -> Path:
    """RUN/step_XXXXXX written atomically: ``write(tmp)`` fills a temporary folder, which is
    renamed into place; then latest.json points at it and only the newest ``keep`` remain."""
    run_dir = Path(run_dir)
    name = f"step_{step:06d}"
    final = run_dir / name
    tmp = run_dir / f".{name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    write(tmp)
    write_json_atomic(tmp / CHECKSUMS, {p.name: file_sha256(p) for p in sorted(tmp.iterdir()) if p.is_file()})
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    write_json_atomic(run_dir / "latest.json", {"checkpoint": name, "step": step})
    old = sorted(p for p in run_dir.glob("step_*") if p.is_dir() and p.name != name)
    for p in old[: max(0, len(old) - (keep - 1))]:
        shutil.rmtree(p, ignore_errors=True)
    return final


def save_checkpoint(
    run_dir: str | os.PathLike, model: WorldModel, optimizer: torch.optim.Optimizer, scheduler, step: int,
    extra_state: dict, provenance_info: dict, keep: int = 2, sensors: dict | None = None,
) -> Path:
    """Write RUN/step_XXXXXX atomically, point latest.json at it, keep the newest ``keep``."""

    def write(tmp: Path) -> None:
        # the sensor config travels with the model: deployment must render exactly what it trained on
        write_json_atomic(tmp / "config.json", world_model_config(model, sensors))
        save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
                  str(tmp / "model.safetensors"))
        write_training_state(tmp, optimizer, scheduler, step, extra_state)
        write_json_atomic(tmp / "provenance.json", provenance_info)

    return write_step_folder(run_dir, step, write, keep)


def resume_checkpoint(run: str | os.PathLike, required: tuple[str, ...] = (), warn: bool = True) -> Path | None:
    """The step folder a ``--resume`` continues from: the one latest.json names or, when that one
    is damaged or missing, the newest kept step folder that is sound (a warning on stderr names
    what was skipped). None when the run has no checkpoint yet; CorruptCheckpointError when none
    of its step folders is sound."""
    run = Path(run)
    notes: list[str] = []
    try:
        latest = latest_step(run, CorruptCheckpointError, "")
    except CorruptCheckpointError as e:
        latest, notes = None, [str(e).rstrip("; ")]
    steps = sorted((p for p in run.glob("step_*") if p.is_dir()), reverse=True)
    candidates = list(dict.fromkeys(([latest] if latest is not None else []) + steps))
    for folder in candidates:
        problems = verify_step_folder(folder, required)
        if not problems:
            if notes and warn:
                print(f"warning: resuming from {folder.name}, the newest sound checkpoint; skipped: "
                      + "; ".join(notes), file=sys.stderr)
            return folder
        notes.append(problems[0])
    if notes and candidates:
        raise CorruptCheckpointError(f"{run}: no sound checkpoint to resume from ({'; '.join(notes)}); "
                                     "train into a new --out")
    return None


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[WorldModel, dict]:
    """``wmgen.model.pretrained.load_world_model``: (model in eval mode, {"config", "sensors",
    "provenance", "path"})."""
    return load_world_model(path, device)


def load_training_state(
    ckpt: Path, optimizer: torch.optim.Optimizer, scheduler
) -> dict:
    """Restore optimizer, scheduler and torch RNG from a checkpoint; returns training_state.json."""
    meta = json.loads((ckpt / "training_state.json").read_text())
    tensors = load_file(str(ckpt / "training_state.safetensors"))
    optimizer.load_state_dict(_optimizer_state(tensors, meta["optimizer"]))
    if scheduler is not None and meta.get("scheduler") is not None:
        scheduler.load_state_dict(meta["scheduler"])
    torch.set_rng_state(tensors["rng.torch"])
    return meta
