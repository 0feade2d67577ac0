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
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists; pass --overwrite to replace it, or choose another name")
    folder = path.parent
    marks = [m for m in _PROTECTED if (folder / m).is_file()]
    if marks:
        raise WmgenError(f"{path}: {folder} is a dataset or checkpoint folder (it holds {marks[0]}); "
                         "write outputs elsewhere")
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise WmgenError(f"{path}: cannot write into {existing} (not a writable folder)")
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
