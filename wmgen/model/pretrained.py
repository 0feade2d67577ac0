"""A world model as a folder, diffusers-style: ``WorldModel.save_pretrained(folder)`` and
``WorldModel.from_pretrained(folder)`` are thin wrappers of ``save_world_model`` and
``load_world_model`` here. Inference (eval, studio, report, viewer) loads models through this
module and never imports ``wmgen.training``.

A world-model folder (decoder folders share the layout: ``wmgen.decoders.pretrained``)::

    FOLDER/config.json        {"kind": "world_model", "format": 1,
                               "model": WorldModelConfig (rebuilds the model on its own),
                               "sensors": SensorConfig the model was trained on, or null}
    FOLDER/model.safetensors  the weights
    FOLDER/provenance.json    wmgen/torch versions, git commit, data manifest hash, command

A step folder written by ``wmgen train`` is one (plus its training state and checksums.json,
which loading verifies); a run folder resolves to its latest step through latest.json. Folders
written before config.json named its kind (no "kind" field) load the same way. Loading reads
JSON and safetensors only, never a pickle.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from wmgen.errors import WmgenError
from wmgen.fileio import atomic_write_json, file_sha256, latest_step
from wmgen.model.world_model import WorldModel, WorldModelConfig

CHECKPOINT_FORMAT = 1
WORLD_MODEL_KIND = "world_model"  # config.json "kind" of a world-model folder
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
PROVENANCE_FILE = "provenance.json"
CHECKSUMS = "checksums.json"
"""{file name: sha256} of every file of a step folder, written last (older folders have none)."""


class CheckpointError(WmgenError, ValueError):
    """A checkpoint folder is missing, incomplete or from an incompatible version."""


class CorruptCheckpointError(CheckpointError):
    """A checkpoint's files are damaged (bad data, not bad arguments): the CLI exits 1."""

    exit_code = 1


# ----------------------------------------------------------------------------- provenance


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
            text=True, timeout=5,
        )
        return out.stdout.strip() if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance(data_dir: str | os.PathLike | None = None) -> dict:
    """What made a folder: wmgen/torch versions, git commit, the data (and its manifest's sha256), command."""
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


def save_weights(tensors: dict[str, torch.Tensor], path: Path) -> None:
    """Write ``tensors`` as safetensors to ``path`` via a temporary file and ``os.replace``."""
    from safetensors.torch import save_file

    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp))
    os.replace(tmp, path)


def read_config(path: Path) -> dict | None:
    """config.json of a folder as a dict; None when it is missing, not JSON or not an object."""
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return meta if isinstance(meta, dict) else None


# ----------------------------------------------------------------------------- saving


def world_model_config(model: WorldModel, sensors: dict | None = None) -> dict:
    """The config.json of a world-model folder (also what ``wmgen train`` writes per step)."""
    if sensors is not None and not isinstance(sensors, dict):
        sensors = sensors.to_dict()  # a SensorConfig
    return {
        "kind": WORLD_MODEL_KIND, "format": CHECKPOINT_FORMAT, "model": model.cfg.to_dict(), "sensors": sensors,
    }


def save_world_model(
    model: WorldModel, folder: str | os.PathLike, sensors: dict | None = None,
    provenance_info: dict | None = None,
) -> Path:
    """Write config.json, model.safetensors and provenance.json into ``folder`` (each atomically);
    ``sensors``: the SensorConfig (or its dict) the model renders for; ``provenance_info``: default
    the current wmgen version, git commit and command. Returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / CHECKSUMS).unlink(missing_ok=True)  # it would describe the files replaced here
    save_weights(model.state_dict(), folder / WEIGHTS_FILE)
    atomic_write_json(folder / PROVENANCE_FILE, provenance() if provenance_info is None else provenance_info)
    atomic_write_json(folder / CONFIG_FILE, world_model_config(model, sensors))  # last: the folder is whole
    return folder


# ----------------------------------------------------------------------------- loading


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """The world-model folder behind ``path``: a run folder (via its latest.json), a step folder
    or a folder written by ``save_pretrained``. CheckpointError for anything else, a decoder
    folder included."""
    path = Path(path)
    path = latest_step(path, CheckpointError, "point --checkpoint at a step_* folder") or path
    meta = read_config(path / CONFIG_FILE)
    if (meta is not None and meta.get("kind", WORLD_MODEL_KIND) != WORLD_MODEL_KIND) or (
        meta is None and (path / "decoder.json").is_file()
    ):
        name = (meta or {}).get("name") or "a"
        raise CheckpointError(
            f"{path}: a decoder folder ({name} decoder), not a world model; give it as "
            "--decoder-checkpoint and a world-model run or step folder as --checkpoint"
        )
    if not (path / CONFIG_FILE).is_file() or not (path / WEIGHTS_FILE).is_file():
        raise CheckpointError(
            f"{path}: not a wmgen checkpoint (needs {CONFIG_FILE} and {WEIGHTS_FILE}); "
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


def load_world_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[WorldModel, dict]:
    """Rebuild a model from a folder's config alone and load its weights (``resolve_checkpoint``
    says which folders). Returns (model in eval mode, {"config" (the model's config dict),
    "sensors" (SensorConfig dict or None), "provenance", "path" (the folder)})."""
    from safetensors.torch import load_file

    ckpt = resolve_checkpoint(path)
    meta = read_config(ckpt / CONFIG_FILE)
    if meta is not None and meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{ckpt / CONFIG_FILE}: checkpoint format {meta.get('format')!r}, this wmgen reads "
            f"{CHECKPOINT_FORMAT}; retrain or use the wmgen version that wrote it"
        )
    problems = verify_step_folder(ckpt) + ([] if meta is not None else [f"{ckpt / CONFIG_FILE}: not a JSON object"])
    if problems:
        older = sorted(p for p in ckpt.parent.glob("step_*") if p.is_dir() and p != ckpt and not verify_step_folder(p))
        hint = f"use the previous kept step: --checkpoint {older[-1]}" if older else "retrain or restore the file"
        raise CorruptCheckpointError(f"{problems[0]}; {hint}")
    try:
        cfg = WorldModelConfig.from_dict(meta.get("model"))
    except ValueError as e:
        raise CorruptCheckpointError(f"{ckpt / CONFIG_FILE}: {e}") from None
    # the weights below already hold any DINOv2 featurizer: don't read the original file again
    cfg = replace(cfg, encoder=replace(cfg.encoder, featurizer_weights=None))
    model = WorldModel(cfg)
    state = load_file(str(ckpt / WEIGHTS_FILE), device=str(device))
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{ckpt / WEIGHTS_FILE}: weights do not match the config "
            f"(missing {missing[:5]}, unexpected {unexpected[:5]})"
        )
    prov_path = ckpt / PROVENANCE_FILE
    prov = json.loads(prov_path.read_text()) if prov_path.is_file() else {}
    return model.to(device).eval(), {
        "config": meta["model"], "sensors": meta.get("sensors"), "provenance": prov, "path": str(ckpt),
    }


def world_model_fingerprint(checkpoint: str | os.PathLike) -> dict:
    """What identifies a world-model folder: path, sha256 of its weights, latent size, mode.
    A decoder folder records it as the world model it was trained on."""
    ckpt = resolve_checkpoint(checkpoint)
    model_cfg = json.loads((ckpt / CONFIG_FILE).read_text())["model"]
    return {
        "checkpoint": str(ckpt),
        "model_sha256": file_sha256(ckpt / WEIGHTS_FILE),
        "latent_dim": WorldModelConfig.from_dict(model_cfg).latent_dim,
        "mode": model_cfg.get("mode"),
    }
