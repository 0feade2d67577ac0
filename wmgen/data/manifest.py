"""``manifest.json``: the index of a dataset directory, written atomically.

It holds the format and wmgen versions, package versions, the sensor config
(``SensorConfig.to_dict()``: cameras, BEV and the optional range scan; manifests written
before the scan existed have no ``"range"`` key, read as none), the collect arguments, the
plan (one entry per drive: index, shard, scenario, seed, appearance, steps, disturbances),
every finished shard (file, per-drive summaries with frame counts, crash flags and BEV class
counts, bytes, sha256), totals, class names and the appearance split. Readers plan from it alone,
without opening shards. One line per plan entry and per shard keeps it diffable.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

from wmgen.data.format import (
    FORMAT_NAME,
    FORMAT_VERSION,
    MANIFEST_NAME,
    DatasetError,
    _wmgen_version,
)
from wmgen.sim.config import BEV_CLASSES


from wmgen.fileio import atomic_write_text  # noqa: E402  (re-exported: wmgen.data.atomic_write_text)


def _dump_manifest(d: dict) -> str:
    """Indented JSON with one line per plan entry and per shard, so diffs stay readable."""
    parts = []
    for key, value in d.items():
        if key in ("plan", "shards") and value:
            text = "[\n" + ",\n".join("  " + json.dumps(v) for v in value) + "\n ]"
        else:
            text = json.dumps(value, indent=1).replace("\n", "\n ")
        parts.append(f" {json.dumps(key)}: {text}")
    return "{\n" + ",\n".join(parts) + "\n}\n"


def _package_versions() -> dict[str, str | None]:
    from importlib import metadata

    out: dict[str, str | None] = {}
    for name in (
        "highway-env",
        "gymnasium",
        "numpy",
        "h5py",
        "opencv-python-headless",
        "opencv-python",
        "torch",
    ):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


@dataclass
class Manifest:
    """``manifest.json``: what was collected, how, and the checksum of every finished shard.

    ``plan`` has one entry per drive (index, shard, scenario, seed, appearance, steps,
    disturbances); ``shards`` maps a finished shard's index to its entry (file, drives
    with per-drive summaries, frames, bytes, sha256). ``collect_args`` are the arguments
    that define the dataset; a resume must repeat them exactly.
    """

    sensor_config: dict
    collect_args: dict
    plan: list[dict]
    num_shards: int
    collection_id: str
    appearance_split: dict = field(default_factory=dict)
    shards: dict[int, dict] = field(default_factory=dict)
    packages: dict = field(default_factory=_package_versions)
    class_names: list[str] = field(default_factory=lambda: list(BEV_CLASSES))
    format: str = FORMAT_NAME
    format_version: int = FORMAT_VERSION
    wmgen_version: str = field(default_factory=_wmgen_version)

    @property
    def complete(self) -> bool:
        return len(self.shards) == self.num_shards

    def totals(self) -> dict:
        drives = [d for s in self.shards.values() for d in s["drives"]]
        return {
            "planned_drives": len(self.plan),
            "planned_shards": self.num_shards,
            "shards": len(self.shards),
            "drives": len(drives),
            "frames": sum(d["frames"] for d in drives),
            "crashed_drives": sum(d["crashed"] for d in drives),
            "bytes": sum(s["bytes"] for s in self.shards.values()),
        }

    def to_dict(self) -> dict:
        d = asdict(self)
        d["shards"] = [self.shards[k] for k in sorted(self.shards)]
        head = {k: d.pop(k) for k in ("format", "format_version", "wmgen_version", "collection_id")}
        return {**head, "complete": self.complete, "totals": self.totals(), **d}

    @classmethod
    def from_dict(cls, d: dict) -> Manifest:
        d = dict(d)
        d.pop("totals", None), d.pop("complete", None)
        d["shards"] = {int(s["index"]): s for s in d.get("shards", [])}
        return cls(**d)

    def save(self, root: str | os.PathLike) -> None:
        atomic_write_text(Path(root) / MANIFEST_NAME, _dump_manifest(self.to_dict()))

    @classmethod
    def load(cls, root: str | os.PathLike) -> Manifest:
        path = Path(root) / MANIFEST_NAME
        if not path.is_file():
            raise DatasetError(
                f"{path}: missing; {root} is not a wmgen dataset (create one with `wmgen collect`)"
            )
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise DatasetError(
                f"{path}: not valid JSON ({err}); restore it or re-run `wmgen collect ... --resume`"
            ) from None
        if d.get("format") != FORMAT_NAME or d.get("format_version") != FORMAT_VERSION:
            raise DatasetError(
                f"{path}: format {d.get('format')!r} version {d.get('format_version')!r}, "
                f"expected {FORMAT_NAME!r} version {FORMAT_VERSION}; re-collect with this wmgen"
            )
        try:
            return cls.from_dict(d)
        except (KeyError, TypeError, ValueError) as err:
            raise DatasetError(
                f"{path}: malformed manifest ({err!r}); re-run `wmgen collect ... --resume`"
            ) from None
