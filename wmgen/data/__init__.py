"""Episode datasets on disk: collection, format, validation, loading, rerun export.

Names are imported lazily (PEP 562) so that ``import wmgen.data`` stays cheap: the
collector's worker processes and ``wmgen --help`` do not pull in torch or rerun.

* ``wmgen.data.format``     — HDF5 shard layout, ``Manifest``, ``write_shard``, ``read_drive``,
  ``validate_shard``.
* ``wmgen.data.manifest``   — ``Manifest`` (``manifest.json``).
* ``wmgen.data.synthetic``  — ``synthetic_drive``, a fast fake of ``record_drive``.
* ``wmgen.data.collect``    — ``CollectConfig``, ``collect`` (parallel, resumable).
* ``wmgen.data.info``       — ``dataset_info``, ``validate_dataset``, ``format_info``.
* ``wmgen.data.dataset``    — ``EpisodeWindowDataset`` (torch).
* ``wmgen.data.rerun_log``  — ``log_dataset_to_rerun``.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "FORMAT_VERSION": "format",
    "DatasetError": "format",
    "Manifest": "manifest",
    "ShardWriter": "format",
    "write_shard": "format",
    "read_drive": "format",
    "list_drives": "format",
    "validate_shard": "format",
    "CollectConfig": "collect",
    "collect": "collect",
    "make_plan": "collect",
    "synthetic_drive": "synthetic",
    "dataset_info": "info",
    "validate_dataset": "info",
    "format_info": "info",
    "EpisodeWindowDataset": "dataset",
    "log_dataset_to_rerun": "rerun_log",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"wmgen.data.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'wmgen.data' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
