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
    CorruptDataError,
    DatasetError,
    file_sha256,
    shard_entry,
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
    scan = info["sensor_config"].get("range")  # absent in datasets collected before the range sensor
    state = "complete" if info["complete"] else "INCOMPLETE (run `wmgen collect ... --resume`)"
    lines = [
        f"dataset {info['dir']}  (format v{info['format_version']}, "
        f"wmgen {info['wmgen_version']}, {state})",
        f"  shards  {info['shards']}/{info['planned_shards']}   "
        f"drives {info['drives']}/{info['planned_drives']}   "
        f"frames {info['frames']}   {info['bytes'] / 1e6:.1f} MB",
        f"  sensors {len(cam)} camera(s) {', '.join(c['name'] for c in cam)} "
        f"{cam[0]['width']}x{cam[0]['height']}; "
        f"BEV {bev['size']}x{bev['size']} at {bev['resolution']} m/px"
        + ("" if not scan else f"; range scan {scan['beams']} beams to {scan['max_range_m']:g} m"),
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
    for path in sorted(root.glob("*.tmp")):
        problems.append(
            f"{path}: leftover temporary file of an interrupted collection; "
            "`wmgen collect ... --resume` removes it (or delete it)"
        )
    return problems + foreign_files(root, m)


def foreign_files(root: str | os.PathLike, m: Manifest) -> list[str]:
    """Files and folders in a dataset directory that do not belong to it (shards outside the
    plan, anything that is not the manifest or a planned shard; temp files of a collection in
    progress are not counted): one problem line each. ``wmgen info`` and training refuse them."""
    root = Path(root)
    problems = []
    for path in sorted(root.iterdir()):
        match = _SHARD_RE.match(path.name)
        if path.name == MANIFEST_NAME or path.name.endswith(".tmp"):
            continue
        if match and int(match.group(1)) < m.num_shards:
            continue
        if match:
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


def repair_manifest(root: str | os.PathLike) -> list[str]:
    """Rebuild a lost or unreadable ``manifest.json`` from the shards' own metadata; returns what
    was done, one line each.

    Every shard stores its index, the collection's sensor config and collection_id (a digest of
    the collect arguments), and per drive its plan index, scenario, seed, appearance, requested
    steps, disturbances and action noise. From those the collect arguments are inferred (the plan
    is round-robin: ``wmgen.data.collect.make_plan``) and accepted only when their digest equals
    the shards' collection_id, so the rebuilt manifest is the one ``wmgen collect`` wrote. Shards
    that fail validation are left out (``wmgen collect ... --resume`` redoes them); nothing is
    deleted. A readable manifest is never replaced.
    """
    from wmgen.data.collect import _appearance_split, _collection_id, make_plan

    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    path = root / MANIFEST_NAME
    if path.is_file():
        try:
            Manifest.load(root)
        except DatasetError:
            pass
        else:
            raise DatasetError(f"{path}: present and readable, nothing to repair; `wmgen info {root}` checks "
                               "the shards against it")
    shards = sorted(p for p in root.iterdir() if _SHARD_RE.match(p.name))
    if not shards:
        raise DatasetError(f"{root}: no shard_NNNNNN.h5 files to rebuild a manifest from")
    notes, good = [], []
    for p in shards:
        problems = validate_shard(p)
        if problems:
            notes.append(f"left out {p.name} (re-collect it with `wmgen collect ... --resume`): {problems[0]}")
        else:
            good.append(p)
    if not good:
        raise CorruptDataError(f"{root}: no valid shard to rebuild a manifest from; " + "; ".join(notes))
    shard_meta = [_shard_meta(p) for p in good]
    ids = {m["collection_id"] for m in shard_meta}
    sensors = {json.dumps(m["sensors"], sort_keys=True) for m in shard_meta}
    if len(ids) > 1 or len(sensors) > 1:
        raise CorruptDataError(f"{root}: its shards come from {len(ids)} different collections (collection_id "
                               "differs); move the foreign ones out first")
    args = _infer_args(shard_meta)
    if args is None:
        raise DatasetError(
            f"{root}: the collect arguments cannot be recovered from the shards alone (e.g. the last shards are "
            "missing); run `wmgen collect` with the original arguments and --resume: it adopts the shards of "
            "that collection"
        )
    sensors = shard_meta[0]["sensors"]
    entries = {m["index"]: shard_entry(p) for m, p in zip(shard_meta, good)}
    manifest = Manifest(
        sensor_config=sensors, collect_args=args, plan=make_plan(args),
        num_shards=-(-args["episodes"] // args["drives_per_shard"]),
        collection_id=_collection_id(args, sensors), appearance_split=_appearance_split(args["appearances"]),
        shards=entries,
    )
    manifest.save(root)
    return notes + [f"rebuilt {path} from {len(entries)} shard(s): " + ", ".join(
        f"{k}={v}" for k, v in args.items() if k != "appearances") + f", appearances={args['appearances']}"]


def _shard_meta(path: Path) -> dict:
    from wmgen.data.format import open_shard

    with open_shard(path) as f:
        drives = []
        for key in sorted(f["drives"]):
            a = f["drives"][key].attrs
            drives.append({
                "index": int(a["drive_index"]), "scenario": str(a["scenario"]), "seed": int(a["seed"]),
                "appearance": str(a["appearance"]),
                "steps": int(a["requested_steps"]) if "requested_steps" in a else None,
                "disturbances": json.loads(str(a.get("disturbances", "[]")) or "[]"),
                "action_noise": tuple(json.loads(str(a["action_noise"]))) if "action_noise" in a else (0.0, 0.0),
            })
        return {"index": int(f.attrs["shard_index"]), "collection_id": str(f.attrs.get("collection_id", "")),
                "sensors": json.loads(f.attrs["sensor_config"]), "drives": drives}


def _round_robin(values: dict[int, str], period_of, default: list[str]) -> list[list[str]]:
    """Candidate lists L with values[i] == L[period_of(i, len(L))] for every observed i: the
    default list first, then the shortest lists the observations pin down."""
    out = []
    if default and all(default[period_of(i, len(default))] == v for i, v in values.items()):
        out.append(tuple(default))
    for n in range(1, len(values) + 1):
        slots: dict[int, str] = {}
        if all(slots.setdefault(period_of(i, n), v) == v for i, v in values.items()) and len(slots) == n:
            out.append(tuple(slots[k] for k in range(n)))
    return [list(c) for c in dict.fromkeys(out)]


def _infer_args(shard_meta: list[dict]) -> dict | None:
    """The collect arguments whose digest is the shards' collection_id, or None."""
    from wmgen.data.collect import SEED_STRIDE, _collection_id
    from wmgen.sim.config import SENSOR_PRESETS

    sensors = shard_meta[0]["sensors"]
    target = shard_meta[0]["collection_id"]

    def as_stored(config) -> dict:  # shards written before the range sensor existed have no "range" key
        d = json.loads(json.dumps(config.to_dict()))
        return d if "range" in sensors else {k: v for k, v in d.items() if k != "range"}

    presets = [n for n, c in SENSOR_PRESETS.items() if as_stored(c) == sensors]
    drives = sorted((d for m in shard_meta for d in m["drives"]), key=lambda d: d["index"])
    seeds = {(d["seed"] - d["index"]) // SEED_STRIDE for d in drives}
    steps = {d["steps"] for d in drives}
    noise = {d["action_noise"] for d in drives}
    spans = {json.dumps(d["disturbances"]) for d in drives}
    if not presets or len(seeds) != 1 or len(steps) != 1 or len(noise) != 1 or len(spans) != 1:
        return None
    by_shard = {m["index"]: sorted(d["index"] for d in m["drives"]) for m in shard_meta}
    # drives per shard: shard k > 0 starts at drive k·D; a shard 0 alone only bounds it from below
    per = {ix[0] // k for k, ix in by_shard.items() if k > 0 and ix}
    low = max(len(ix) for ix in by_shard.values())
    per_candidates = sorted(per) if per else [low] + [n for n in (2, 4, 8, 16, 32, 64, 100, 128, 256) if n > low]
    last = max(by_shard)
    scen = {d["index"]: d["scenario"] for d in drives}
    apps = {d["index"]: d["appearance"] for d in drives}
    disturb = _disturbance_specs(drives[0]["disturbances"])
    try:
        from wmgen.sim.appearance import TRAIN_APPEARANCES
        from wmgen.sim.scenarios import training_scenarios

        default_scen, default_apps = training_scenarios(), list(TRAIN_APPEARANCES)
    except ImportError:
        default_scen, default_apps = [], []
    for dps in per_candidates:
        tail = by_shard[last]
        if len(tail) < dps:  # a partial last shard ends the plan
            episodes_options = [tail[-1] + 1]
        else:
            episodes_options = range((last + 1) * dps, min(SEED_STRIDE, (last + 1) * dps + 4096) + 1)
        for scenarios in _round_robin(scen, lambda i, n: i % n, default_scen):
            s = len(scenarios)
            for appearances in _round_robin(apps, lambda i, n, s=s: (i // s) % n, default_apps):
                for spec in disturb:
                    base = {
                        "preset": presets[0], "scenarios": scenarios, "episodes": 0, "steps": next(iter(steps)),
                        "seed": next(iter(seeds)), "drives_per_shard": dps, "appearances": appearances,
                        "disturbances": spec,
                        **({"action_noise": list(next(iter(noise)))} if any(next(iter(noise))) else {}),
                    }
                    for episodes in episodes_options:
                        args = {**base, "episodes": episodes}
                        for preset in presets:
                            if _collection_id({**args, "preset": preset}, sensors) == target:
                                return {**args, "preset": preset}
    return None


def _disturbance_specs(items: list[dict]) -> list[str]:
    """Text forms (``wmgen.sim.disturbance``) a stored schedule may have been given in."""
    if not items:
        return [""]
    full = ",".join(f"{d['angle_deg']:g}@{d['start']}:{d['duration']}" for d in items)
    short = ",".join(f"{d['angle_deg']:g}@{d['start']}" + ("" if d["duration"] == 3 else f":{d['duration']}")
                     for d in items)
    return list(dict.fromkeys([full, short]))
