"""Small file helpers every writer in wmgen shares: atomic writes and checksums.

An atomic write goes to a per-process temporary file beside the target, is flushed
and fsynced, then ``os.replace``d over the target (and the directory fsynced), so a
reader sees either the old file or the new one, never half of one.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path


def fsync_path(path: str | os.PathLike) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` via a per-process temp file, fsync and ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_path(path.parent)


def atomic_write_json(path: str | os.PathLike, data, indent: int | None = 2) -> None:
    atomic_write_text(path, json.dumps(data, indent=indent, default=str) + "\n")


_PROTECTED = ("manifest.json", "model.safetensors", "decoder.safetensors")
"""Files that mark a dataset or checkpoint folder: no command writes its outputs into one."""


def check_output(path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Check an output file before any work: FileExistsError when it exists and ``overwrite``
    is not set; WmgenError when it is a directory, sits in a dataset or checkpoint folder,
    or its folder cannot be created or written. Returns the path."""
    from wmgen.errors import WmgenError

    path = Path(path)
    if path.is_dir():
        raise WmgenError(f"{path}: is a directory; give a file name")
    folder = path.parent
    marks = [m for m in _PROTECTED if (folder / m).is_file()]
    if marks:  # named first: --overwrite would not help
        raise WmgenError(f"{path}: {folder} is a dataset or checkpoint folder (it holds {marks[0]}); "
                         "write outputs elsewhere")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists; pass --overwrite to replace it, or choose another name")
    _check_writable(path, folder)
    return path


def _check_writable(path: Path, folder: Path) -> None:
    """WmgenError unless the nearest existing folder at or above ``folder`` can be written."""
    from wmgen.errors import WmgenError

    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise WmgenError(f"{path}: cannot write into {existing} (not a writable folder)")


_RUN_MARKS = ("latest.json", "train_config.json")
"""Files that mark a training run folder (``wmgen train``, ``train-vae``, ``train-decoder``)."""
_RUN_OWN = frozenset({"train_config.json", "metrics.jsonl", "train_summary.json"})
"""What a run folder holds before its first checkpoint: such a folder is a start that failed."""


def _marks(folder: Path, names) -> list[str]:
    """The marks in ``folder``; the generic names count only with wmgen's content, so that a
    web project's manifest.json above the output is no reason to refuse it."""
    found = []
    for m in names:
        path = folder / m
        if not path.is_file():
            continue
        if m == "manifest.json" and not any(folder.glob("shard_*.h5")):
            try:
                if json.loads(path.read_text()).get("format") != "wmgen-episodes":
                    continue
            except (OSError, ValueError, AttributeError):
                continue
        if m == "latest.json":
            try:
                if "checkpoint" not in json.loads(path.read_text()):
                    continue
            except (OSError, ValueError, TypeError):
                pass  # a damaged latest.json still marks a run
        found.append(m)
    return found


def marked_ancestor(path: str | os.PathLike, names=_PROTECTED) -> tuple[Path, str] | None:
    """The nearest existing folder above ``path`` (not ``path`` itself) that holds one of
    ``names``, and the file found; None when there is none."""
    path = Path(os.path.abspath(path))
    for folder in path.parents:
        if folder.is_dir():
            found = _marks(folder, names)
            if found:
                return folder, found[0]
    return None


def unfinished_run(path: Path) -> bool:
    """A run folder that holds no checkpoint yet (only train_config.json / metrics / a temp step):
    what a training start that failed leaves; starting afresh there loses nothing."""
    names = {p.name for p in path.iterdir()}
    return bool(names) and "latest.json" not in names and all(
        n in _RUN_OWN or (n.startswith(".step_") and n.endswith(".tmp")) for n in names
    )


def check_output_dir(
    path: str | os.PathLike,
    *,
    overwrite: bool = False,
    resume: bool = False,
    kind: str = "folder",
    own: str | None = None,
) -> Path:
    """Check an output folder before any work; returns the path.

    ``kind``: "dataset" (``wmgen collect``), "run" (the trainers) or "folder" (any other
    command's output folder). Refused always: a path that is a file; a folder inside a dataset
    or checkpoint folder; a dataset or checkpoint folder itself (except the dataset ``collect
    --resume`` finishes); a run inside a run; an unwritable place. An existing, non-empty
    folder is refused (FileExistsError) unless ``resume`` (runs, datasets: the trainer or
    collector then checks its arguments) or ``overwrite`` (plain folders, and only when the
    folder holds ``own``, the summary the command writes there, so nothing foreign is replaced).
    A run folder must be a run (hold train_config.json) to be resumed or restarted.
    A run folder that a failed start left behind (``unfinished_run``) may be started afresh.
    ``resume`` on a missing run folder is a FileNotFoundError.
    """
    from wmgen.errors import WmgenError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise WmgenError(f"{path}: is a file, not a folder; give a folder name")
    above = marked_ancestor(path)
    if above is not None:
        raise WmgenError(f"{path}: inside {above[0]}, a dataset or checkpoint folder (it holds {above[1]}); "
                         "write outputs elsewhere")
    marks = _marks(path, _PROTECTED) if path.is_dir() else []
    if marks and not (kind == "dataset" and marks == ["manifest.json"]):  # collect decides on its own
        what = "dataset" if marks == ["manifest.json"] else "checkpoint"
        hint = " (give its run folder to --resume)" if kind == "run" and what == "checkpoint" else ""
        raise WmgenError(f"{path}: is a {what} folder (it holds {marks[0]}); write outputs elsewhere{hint}")
    if kind == "run":
        above = marked_ancestor(path, _RUN_MARKS)
        if above is not None:
            raise WmgenError(f"{path}: inside {above[0]}, a training run (it holds {above[1]}); "
                             "a run cannot live inside another: choose a --out outside it")
    if path.is_dir():
        runs = _marks(path, _RUN_MARKS)
        if runs and kind != "run":
            raise WmgenError(f"{path}: is a training run (it holds {runs[0]}); write outputs elsewhere")
        if any(path.iterdir()):
            if kind == "run" and not runs:
                raise FileExistsError(f"{path} exists and is not empty, and is not a training run (no "
                                      "train_config.json); pick a new --out")
            if kind == "run" and not resume and not unfinished_run(path):
                raise FileExistsError(
                    f"{path} exists and is not empty; pass --resume to continue it or pick a new --out")
            if kind == "folder" and not overwrite:
                raise FileExistsError(
                    f"{path}: exists and is not empty; pass --overwrite to replace it, or choose another --out")
            if kind == "folder" and own is not None and not (path / own).is_file():
                raise WmgenError(f"{path}: not an earlier output of this command (no {own}); "
                                 "--overwrite replaces only those: choose another --out")
    elif resume and kind == "run":
        raise FileNotFoundError(f"{path}: nothing to resume (the directory does not exist)")
    _check_writable(path, path)
    return path


def write_results(json_path: str | os.PathLike, data, markdown: str, indent: int | None = 2) -> tuple[Path, Path]:
    """Write a benchmark's ``data`` to ``json_path`` and its ``markdown`` table beside it (the
    same name with ``.md``), each atomically, creating the folder; returns the two paths."""
    json_path = Path(json_path)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    md_path = json_path.with_suffix(".md")
    atomic_write_json(json_path, data, indent=indent)
    atomic_write_text(md_path, markdown)
    return json_path, md_path


def latest_step(run_dir: str | os.PathLike, error: type[Exception], fix: str) -> Path | None:
    """The step folder ``RUN/latest.json`` points at (every trainer writes one), or None when
    there is no latest.json; an unreadable one raises ``error`` naming the file and ``fix``."""
    latest = Path(run_dir) / "latest.json"
    if not latest.is_file():
        return None
    try:
        return latest.parent / json.loads(latest.read_text())["checkpoint"]
    except (json.JSONDecodeError, KeyError) as e:
        raise error(f"{latest}: unreadable ({e}); {fix}") from e


def file_sha256(path: str | os.PathLike, block: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()
