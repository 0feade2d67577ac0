"""Checkpoints: folders of JSON + safetensors, written atomically, never unpickled.

A run directory::

    RUN/train_config.json            the TrainConfig of the run
    RUN/metrics.jsonl                one JSON line per logged step
    RUN/latest.json                  {"checkpoint": "step_000400"}   <- replaced atomically
    RUN/step_000400/
        config.json                  WorldModelConfig (rebuilds the model on its own) + sensor config
        model.safetensors            the model's weights
        training_state.safetensors   optimizer moments + RNG state
        training_state.json          step, optimizer/scheduler hyper-parameters, seeds
        provenance.json              wmgen/torch versions, git commit, data manifest hash, command

A checkpoint folder is written under a temporary name and renamed into place,
then ``latest.json`` is replaced: a kill at any moment leaves the previous
checkpoint intact and pointed to. ``RUN/step_*`` folders are also what
``--checkpoint`` accepts elsewhere (``RUN`` itself resolves through latest.json).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from wmgen.errors import WmgenError
from wmgen.fileio import atomic_write_json, file_sha256, latest_step
from wmgen.model.world_model import WorldModel, WorldModelConfig

CHECKPOINT_FORMAT = 1


class CheckpointError(WmgenError, ValueError):
    """A checkpoint folder is missing, incomplete or from an incompatible version."""


class CorruptCheckpointError(CheckpointError):
    """A checkpoint's files are damaged (bad data, not bad arguments): the CLI exits 1."""

    exit_code = 1


CHECKSUMS = "checksums.json"
"""{file name: sha256} of every file of a step folder, written last (older folders have none)."""


write_json_atomic = atomic_write_json


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
            text=True, timeout=5,
        )
        return out.stdout.strip() if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance(data_dir: str | None) -> dict:
    import wmgen

    manifest = Path(data_dir) / "manifest.json" if data_dir else None
    return {
        "wmgen_version": wmgen.__version__,
        "torch_version": torch.__version__,
        "git_commit": git_commit(),
        "data_dir": str(data_dir) if data_dir else None,
        "data_manifest_sha256": file_sha256(manifest) if manifest and manifest.is_file() else None,
        "command": " ".join(sys.argv),
        "created_unix": time.time(),
    }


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
        write_json_atomic(tmp / "config.json", {
            "format": CHECKPOINT_FORMAT, "model": model.cfg.to_dict(), "sensors": sensors,
        })
        save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
                  str(tmp / "model.safetensors"))
        write_training_state(tmp, optimizer, scheduler, step, extra_state)
        write_json_atomic(tmp / "provenance.json", provenance_info)

    return write_step_folder(run_dir, step, write, keep)


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A checkpoint folder from a run dir (via latest.json) or a step_* folder."""
    path = Path(path)
    path = latest_step(path, CheckpointError, "point --checkpoint at a step_* folder") or path
    if not (path / "config.json").is_file() or not (path / "model.safetensors").is_file():
        raise CheckpointError(
            f"{path}: not a wmgen checkpoint (needs config.json and model.safetensors); "
            f"give a run directory written by `wmgen train` or one of its step_* folders"
        )
    return path


def verify_step_folder(folder: str | os.PathLike, required: tuple[str, ...] = ()) -> list[str]:
    """Problems of a checkpoint folder's files, one line each: ``required`` files missing, a
    checksum that differs from checksums.json, a safetensors file or JSON file that does not parse."""
    from safetensors import SafetensorError, safe_open

    folder = Path(folder)
    if not folder.is_dir():
        return [f"{folder}: missing"]
    problems = [f"{folder / name}: missing" for name in required if not (folder / name).is_file()]
    sums_path = folder / CHECKSUMS
    if sums_path.is_file():
        try:
            sums = json.loads(sums_path.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            return problems + [f"{sums_path}: not valid JSON ({e})"]
        for name, sha in sums.items():
            p = folder / name
            if p.is_file() and file_sha256(p) != sha:
                problems.append(f"{p}: damaged (its sha256 differs from {CHECKSUMS})")
            elif not p.is_file():
                problems.append(f"{p}: missing (listed in {CHECKSUMS})")
    for p in sorted(folder.glob("*.safetensors")):
        try:
            with safe_open(str(p), "pt") as f:
                f.keys()
        except (SafetensorError, OSError) as e:  # truncated or not safetensors at all
            problems.append(f"{p}: unreadable ({e})")
    for p in sorted(folder.glob("*.json")):
        try:
            json.loads(p.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            problems.append(f"{p}: not valid JSON ({e})")
    return list(dict.fromkeys(problems))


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
    """Rebuild a model from a checkpoint's config alone and load its weights.

    Returns (model in eval mode, {"config", "sensors" (SensorConfig dict), "provenance", "path"}).
    """
    ckpt = resolve_checkpoint(path)
    try:
        meta = json.loads((ckpt / "config.json").read_text())
    except (ValueError, UnicodeDecodeError):
        meta = None
    if isinstance(meta, dict) and meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{ckpt / 'config.json'}: checkpoint format {meta.get('format')!r}, this wmgen reads "
            f"{CHECKPOINT_FORMAT}; retrain or use the wmgen version that wrote it"
        )
    problems = verify_step_folder(ckpt) + ([] if isinstance(meta, dict) else [f"{ckpt / 'config.json'}: not a JSON object"])
    if problems:
        older = sorted(p for p in ckpt.parent.glob("step_*") if p.is_dir() and p != ckpt and not verify_step_folder(p))
        hint = f"use the previous kept step: --checkpoint {older[-1]}" if older else "retrain or restore the file"
        raise CorruptCheckpointError(f"{problems[0]}; {hint}")
    try:
        cfg = WorldModelConfig.from_dict(meta.get("model"))
    except ValueError as e:
        raise CorruptCheckpointError(f"{ckpt / 'config.json'}: {e}") from None
    # the weights below already hold any DINOv2 featurizer: don't read the original file again
    cfg = replace(cfg, encoder=replace(cfg.encoder, featurizer_weights=None))
    model = WorldModel(cfg)
    state = load_file(str(ckpt / "model.safetensors"), device=str(device))
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{ckpt / 'model.safetensors'}: weights do not match the config "
            f"(missing {missing[:5]}, unexpected {unexpected[:5]})"
        )
    prov_path = ckpt / "provenance.json"
    prov = json.loads(prov_path.read_text()) if prov_path.is_file() else {}
    return model.to(device).eval(), {
        "config": meta["model"], "sensors": meta.get("sensors"), "provenance": prov, "path": str(ckpt),
    }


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
