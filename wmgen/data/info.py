"""Summaries and integrity checks of a dataset directory.

``dataset_info`` reads only ``manifest.json`` (fast, no pixels); ``validate_dataset``
checks everything on disk: the manifest, every planned shard (present, checksum,
format, fields, dtypes, shapes, class ranges) and files that do not belong there.
Every problem is one line naming the file, what is wrong and what to do.
"""

from __future__ import annotations

import json
import os
import re
from collections import Counter
from pathlib import Path

from wmgen.data.format import (
    MANIFEST_NAME,
    DatasetError,
    file_sha256,
    shard_name,
    validate_shard,
)
from wmgen.data.manifest import Manifest

_SHARD_RE = re.compile(r"^shard_(\d{6})\.h5$")


def dataset_info(root: str | os.PathLike) -> dict:
    """What a dataset holds (from its manifest): counts, crashes, appearances, BEV classes."""
    m = Manifest.load(root)
    drives = [d for k in sorted(m.shards) for d in m.shards[k]["drives"]]
    frames_per_scenario: Counter = Counter()
    drives_per_scenario: Counter = Counter()
    drives_per_appearance: Counter = Counter()
    class_counts = [0] * len(m.class_names)
    for d in drives:
        frames_per_scenario[d["scenario"]] += d["frames"]
        drives_per_scenario[d["scenario"]] += 1
        drives_per_appearance[d["appearance"]] += 1
        class_counts = [a + b for a, b in zip(class_counts, d["bev_class_counts"])]
    pixels = max(sum(class_counts), 1)
    return {
        "dir": str(root),
        "format_version": m.format_version,
        "wmgen_version": m.wmgen_version,
        "complete": m.complete,
        "shards": len(m.shards),
        "planned_shards": m.num_shards,
        "planned_drives": len(m.plan),
        "drives": len(drives),
        "frames": sum(d["frames"] for d in drives),
        "bytes": sum(s["bytes"] for s in m.shards.values()),
        "scenarios": list(m.collect_args.get("scenarios", sorted(drives_per_scenario))),
        "drives_per_scenario": dict(drives_per_scenario),
        "frames_per_scenario": dict(frames_per_scenario),
        "crashed_drives": sum(d["crashed"] for d in drives),
        "off_road_drives": sum(d["off_road"] for d in drives),
        "drives_per_appearance": dict(drives_per_appearance),
        "appearance_split": m.appearance_split,
        "class_names": list(m.class_names),
        "bev_class_frequencies": {n: c / pixels for n, c in zip(m.class_names, class_counts)},
        "sensor_config": m.sensor_config,
        "collect_args": m.collect_args,
        "packages": m.packages,
    }


def format_info(info: dict) -> str:
    """A human-readable summary of ``dataset_info``'s result."""
    cam = info["sensor_config"]["cameras"]
    bev = info["sensor_config"]["bev"]
    state = "complete" if info["complete"] else "INCOMPLETE (run `wmgen collect ... --resume`)"
    lines = [
        f"dataset {info['dir']}  (format v{info['format_version']}, "
        f"wmgen {info['wmgen_version']}, {state})",
        f"  shards  {info['shards']}/{info['planned_shards']}   "
        f"drives {info['drives']}/{info['planned_drives']}   "
        f"frames {info['frames']}   {info['bytes'] / 1e6:.1f} MB",
        f"  sensors {len(cam)} camera(s) {', '.join(c['name'] for c in cam)} "
        f"{cam[0]['width']}x{cam[0]['height']}; "
        f"BEV {bev['size']}x{bev['size']} at {bev['resolution']} m/px",
        f"  crashed drives {info['crashed_drives']}   off-road drives {info['off_road_drives']}",
        "  scenario        drives   frames",
    ]
    for name in info["scenarios"]:
        lines.append(
            f"    {name:<14}{info['drives_per_scenario'].get(name, 0):>6}"
            f"{info['frames_per_scenario'].get(name, 0):>9}"
        )
    split = info["appearance_split"]
    lines.append(
        "  appearances "
        + ", ".join(f"{k} ({v})" for k, v in sorted(info["drives_per_appearance"].items()))
    )
    if split.get("heldout"):
        lines.append(
            f"    train split {split.get('train')}; held out for evaluation {split['heldout']}"
        )
    lines.append(
        "  BEV classes "
        + ", ".join(f"{k} {v:.1%}" for k, v in info["bev_class_frequencies"].items())
    )
    return "\n".join(lines)


def validate_dataset(root: str | os.PathLike) -> list[str]:
    """Every problem found in a dataset directory; an empty list means it is sound."""
    root = Path(root)
    if not root.is_dir():
        return [f"{root}: not a directory; create a dataset with `wmgen collect --out {root}`"]
    try:
        m = Manifest.load(root)
    except DatasetError as err:
        return [str(err)]
    problems: list[str] = []
    planned = {k: [e["index"] for e in m.plan if e["shard"] == k] for k in range(m.num_shards)}
    for k, drives in planned.items():
        path = root / shard_name(k)
        entry = m.shards.get(k)
        if not path.is_file():
            if entry is not None:
                problems.append(
                    f"{path}: listed in {MANIFEST_NAME} but missing on disk; run "
                    "`wmgen collect ... --resume` to re-collect it"
                )
            else:
                problems.append(
                    f"{path}: not collected yet (drives {drives[0]}..{drives[-1]}); "
                    "run `wmgen collect ... --resume` to finish the collection"
                )
            continue
        if entry is None:
            problems.append(
                f"{path}: present but not recorded in {MANIFEST_NAME}; run "
                "`wmgen collect ... --resume` to verify and record it"
            )
        else:
            sha = file_sha256(path)
            if sha != entry["sha256"]:
                problems.append(
                    f"{path}: checksum mismatch (manifest sha256 {entry['sha256'][:12]}..., file "
                    f"{sha[:12]}..., {path.stat().st_size} bytes vs {entry['bytes']}): the file is "
                    "corrupt or was replaced; delete it and run `wmgen collect ... --resume`"
                )
        problems += validate_shard(path, m.sensor_config, expected_drives=drives)
    for path in sorted(root.iterdir()):
        match = _SHARD_RE.match(path.name)
        if path.name == MANIFEST_NAME or (match and int(match.group(1)) in planned):
            continue
        if path.name.endswith(".tmp"):
            problems.append(
                f"{path}: leftover temporary file of an interrupted collection; "
                "`wmgen collect ... --resume` removes it (or delete it)"
            )
        elif match:
            problems.append(
                f"{path}: shard {int(match.group(1))} is not in the plan ({m.num_shards} shards); "
                "it belongs to another collection: move it out of the dataset"
            )
        else:
            kind = "directory" if path.is_dir() else "file"
            problems.append(
                f"{path}: unknown {kind}, not part of this dataset; move it out of {root}"
            )
    return problems


def info_json(root: str | os.PathLike) -> str:
    """``dataset_info`` as indented JSON (for ``wmgen info --json``)."""
    return json.dumps(dataset_info(root), indent=1)
