"""Collect expert drives into a sharded dataset, in parallel, resumably.

The plan is a pure function of the arguments (``make_plan``): drive ``i`` drives
scenario ``scenarios[i % S]`` with seed ``seed * 100003 + i`` and appearance
``appearances[(i // S) % A]`` (so every scenario meets every appearance), and lives
in shard ``i // drives_per_shard``. Each shard is written by one worker process to
``shard_NNNNNN.h5.<pid>.tmp`` and renamed into place when complete, so a killed run
loses at most the shards in progress; the manifest is rewritten (atomically) after
every shard.

Resume (``resume=True``) re-reads the manifest, refuses if the arguments differ,
removes stale temp files, keeps shards that are complete and valid (checksum, or full
validation when the manifest does not know them yet) and redoes the rest.

Cluster fan-out: give every machine the same ``out`` on a shared filesystem, the same
arguments, ``resume=True`` and its own ``shard_range=(start, end)`` (shard indices,
end exclusive; see ``Manifest.num_shards``). Machines touch only the temp files of
their own range. When all are done, one plain ``wmgen collect ... --resume`` (no range)
verifies every shard and writes the full manifest; nothing is re-collected.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

from wmgen.data.format import (
    FORMAT_VERSION,
    MANIFEST_NAME,
    DatasetError,
    ShardWriter,
    file_sha256,
    open_shard,
    shard_entry,
    shard_name,
    validate_shard,
)
from wmgen.data.manifest import Manifest
from wmgen.data.synthetic import synthetic_drive  # noqa: F401  (re-exported)
from wmgen.fileio import check_output_dir
from wmgen.sim.config import SENSOR_PRESETS, SensorConfig
from wmgen.sim.drive import DriveRecord, DriveSpec, check_action_noise, record_drive

DriveFn = Callable[[DriveSpec, SensorConfig], DriveRecord]
SEED_STRIDE = 100003
"""Drive i gets seed ``cfg.seed * SEED_STRIDE + i``: distinct datasets never share seeds
unless they have more than SEED_STRIDE drives."""
SEED_MAX = 2**32 - 1
"""The largest simulator seed (numpy's legacy seeding and most tools take 32-bit seeds)."""
MAX_STEPS = 36_000
"""Frames per drive at most (an hour at 10 Hz): a drive is held in memory until its shard is written."""
_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")


@dataclass
class CollectConfig:
    """Arguments of one collection; all but out/workers/resume/shard_range define the dataset."""

    out: str
    # key of wmgen.sim.config.SENSOR_PRESETS; `wmgen collect` defaults to "small" (the sensors of the
    # shipped checkpoints), the library keeps "tiny" (32 px, the datasets the tests collect)
    preset: str = "tiny"
    # the shipped checkpoints' training scenarios: intersection stays out, the held-out scenario
    # of docs/results.md; None = every scenario of wmgen.sim.scenarios.training_scenarios()
    scenarios: tuple[str, ...] | None = ("highway", "merge", "roundabout", "racetrack")
    episodes: int = 8  # drives in the plan
    steps: int = 200  # frames per drive (10 Hz); a drive ends early on a crash / off-road
    workers: int = 2  # processes; 0 = write in this process (debugging, tests)
    seed: int = 0
    drives_per_shard: int = 4
    appearances: tuple[str, ...] | None = None  # None = wmgen.sim.appearance.TRAIN_APPEARANCES
    disturbances: str = ""  # wmgen.sim.disturbance spec applied to every drive; "" = none
    action_noise: tuple[float, float] = (0.0, 0.0)  # DriveSpec.action_noise of every drive
    range_m: float | None = None  # the range scan's reach [m]; None = the preset's
    resume: bool = False
    shard_range: tuple[int, int] | str | None = None  # collect only shards [start, end)

    def __post_init__(self) -> None:
        if self.preset not in SENSOR_PRESETS:
            raise ValueError(
                f"preset {self.preset!r} unknown; choose one of {sorted(SENSOR_PRESETS)}"
            )
        for name in ("episodes", "steps", "drives_per_shard", "seed", "workers"):
            if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int):
                raise ValueError(f"{name} must be an integer, got {getattr(self, name)!r}")
        for name in ("episodes", "steps", "drives_per_shard"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.episodes > SEED_STRIDE:  # more would reuse the drive seeds of the dataset with seed + 1
            raise ValueError(f"episodes must be <= {SEED_STRIDE} (drive i has seed seed*{SEED_STRIDE} + i), "
                             f"got {self.episodes}; collect more datasets with other --seed values")
        if self.steps > MAX_STEPS:
            raise ValueError(f"steps must be <= {MAX_STEPS} frames per drive ({MAX_STEPS // 600} min at 10 Hz), "
                             f"got {self.steps}")
        top = (SEED_MAX - (self.episodes - 1)) // SEED_STRIDE
        if not 0 <= self.seed <= top:
            raise ValueError(f"seed must be in [0, {top}] (drive seeds seed*{SEED_STRIDE} + i must lie in "
                             f"[0, 2**32)), got {self.seed}")
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0 (0 = in-process), got {self.workers}")
        for name in ("scenarios", "appearances"):
            value = getattr(self, name)
            if value is not None:
                if isinstance(value, str) or not value:
                    raise ValueError(f"{name} must be a non-empty list of names, got {value!r}")
                setattr(self, name, tuple(value))
        self.action_noise = check_action_noise(self.action_noise)
        if self.range_m is not None:
            if SENSOR_PRESETS[self.preset].range is None:
                raise ValueError(f"range_m: the {self.preset!r} preset has no range scan; drop --range-m")
            self.range_m = float(self.range_m)
            if not 0.0 < self.range_m <= 1000.0:
                raise ValueError(f"range_m must be in (0, 1000] m, got {self.range_m}")
        if isinstance(self.shard_range, str):
            self.shard_range = parse_shard_range(self.shard_range)
        if self.shard_range is not None:
            start, end = self.shard_range
            if not 0 <= start < end:
                raise ValueError(f"shard_range must satisfy 0 <= START < END, got {start}:{end}")
            self.shard_range = (int(start), int(end))

    @property
    def num_shards(self) -> int:
        return -(-self.episodes // self.drives_per_shard)

    def dataset_args(self) -> dict:
        """The arguments that define the dataset, defaults resolved (kept in the manifest)."""
        return {
            "preset": self.preset,
            "scenarios": list(self.scenarios or _default_scenarios()),
            "episodes": self.episodes,
            "steps": self.steps,
            "seed": self.seed,
            "drives_per_shard": self.drives_per_shard,
            "appearances": list(self.appearances or _default_appearances()),
            "disturbances": self.disturbances,
            # only when used, so that manifests written before the option still resume
            **({"action_noise": list(self.action_noise)} if any(self.action_noise) else {}),
            **({"range_m": self.range_m} if self.range_m is not None else {}),
        }

    def sensors(self) -> SensorConfig:
        """The preset's sensors, the range scan's reach replaced by ``range_m`` when given."""
        sensors = SENSOR_PRESETS[self.preset]
        if self.range_m is None:
            return sensors
        return replace(sensors, range=replace(sensors.range, max_range_m=self.range_m))


def parse_shard_range(text: str) -> tuple[int, int]:
    """``"START:END"`` -> (START, END), END exclusive."""
    try:
        start, end = (int(part) for part in text.split(":"))
    except ValueError:
        raise ValueError(
            f"shard range {text!r}: expected START:END (shard indices, END exclusive)"
        ) from None
    return start, end


def _default_scenarios() -> list[str]:
    from wmgen.sim.scenarios import training_scenarios

    return training_scenarios()


def _check_names(args: dict) -> None:
    """Refuse unknown scenarios, appearances and bad disturbance specs before any work starts."""
    from wmgen.sim.appearance import get_appearance
    from wmgen.sim.disturbance import parse_disturbances
    from wmgen.sim.scenarios import get_scenario

    for name in args["scenarios"]:
        get_scenario(name)
    for name in args["appearances"]:
        get_appearance(name)
    parse_disturbances(args["disturbances"])


def _default_appearances() -> list[str]:
    try:
        from wmgen.sim.appearance import TRAIN_APPEARANCES
    except ImportError as err:
        raise ValueError(
            f"appearances not given and wmgen.sim.appearance is unavailable ({err}); "
            "pass appearances=[...] explicitly"
        ) from None
    return list(TRAIN_APPEARANCES)


def _appearance_split(used: list[str]) -> dict:
    try:
        from wmgen.sim.appearance import HELDOUT_APPEARANCES, TRAIN_APPEARANCES

        train, heldout = list(TRAIN_APPEARANCES), list(HELDOUT_APPEARANCES)
    except ImportError:
        train, heldout = None, None
    return {"used": used, "train": train, "heldout": heldout}


def make_plan(args: dict) -> list[dict]:
    """One entry per drive: index, shard, scenario, seed, appearance, steps, disturbances."""
    scen, apps = args["scenarios"], args["appearances"]
    return [
        {
            "index": i,
            "shard": i // args["drives_per_shard"],
            "scenario": scen[i % len(scen)],
            "seed": args["seed"] * SEED_STRIDE + i,
            "appearance": apps[(i // len(scen)) % len(apps)],
            "steps": args["steps"],
            "disturbances": args["disturbances"],
            **({"action_noise": args["action_noise"]} if "action_noise" in args else {}),
        }
        for i in range(args["episodes"])
    ]


def _spec(entry: dict) -> DriveSpec:
    return DriveSpec(
        entry["scenario"], entry["seed"], entry["appearance"], entry["steps"], entry["disturbances"],
        tuple(entry.get("action_noise", (0.0, 0.0))),
    )


# ---- workers ---------------------------------------------------------------------------

_progress_queue = None  # set in worker processes by _worker_init


def _worker_init(queue, parent_pid: int) -> None:
    """Single-threaded numeric libraries; die with the parent (Linux) instead of lingering."""
    global _progress_queue
    _progress_queue = queue
    for name in _THREAD_ENV:
        os.environ[name] = "1"
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:
        pass
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _write_shard_task(
    out: str,
    shard: int,
    entries: list[dict],
    sensors: dict,
    collection_id: str,
    drive_fn: DriveFn,
    report: Callable[[int], None] | None = None,
) -> dict:
    """Record every drive of one shard and write it; returns the shard's manifest entry."""
    sensor_config = SensorConfig.from_dict(sensors)
    report = report or (lambda frames: _progress_queue is not None and _progress_queue.put(frames))
    writer = ShardWriter(
        Path(out) / shard_name(shard),
        shard_index=shard,
        sensor_config=sensors,
        collection_id=collection_id,
    )
    with writer:
        for entry in entries:
            try:
                record = drive_fn(_spec(entry), sensor_config)
            except Exception as err:
                raise RuntimeError(
                    f"drive {entry['index']} ({entry['scenario']}, seed {entry['seed']}, "
                    f"{entry['appearance']}) of shard {shard} failed: {err!r}"
                ) from err
            writer.add(entry["index"], record)
            report(record.steps)
    return writer.summary()


@contextmanager
def _single_threaded_env():
    """Spawned workers inherit these before they import numpy/torch."""
    saved = {name: os.environ.get(name) for name in _THREAD_ENV}
    os.environ.update({name: "1" for name in _THREAD_ENV})
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


# ---- the collection --------------------------------------------------------------------


def _collection_id(args: dict, sensors: dict) -> str:
    blob = json.dumps({"args": args, "sensors": sensors, "format": FORMAT_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _open_manifest(out: Path, cfg: CollectConfig, args: dict, sensors: dict) -> Manifest:
    entries = [p for p in out.iterdir() if not p.name.endswith(".tmp")] if out.is_dir() else []
    if entries and not cfg.resume:
        raise DatasetError(
            f"{out}: exists and is not empty; pass --resume to continue the collection "
            "there, or choose another --out"
        )
    if (out / MANIFEST_NAME).is_file():
        manifest = Manifest.load(out)
        diffs = [
            f"{k}: on disk {manifest.collect_args.get(k)!r}, given {v!r}"
            for k, v in args.items()
            if manifest.collect_args.get(k) != v
        ]
        if manifest.sensor_config != sensors:
            diffs.append("sensor config differs from the preset's")
        if diffs:
            raise DatasetError(
                f"{out / MANIFEST_NAME}: refusing to resume with different arguments ("
                + "; ".join(diffs)
                + "); repeat the original arguments or choose another --out"
            )
        return manifest
    collection_id = _collection_id(args, sensors)
    if entries:
        _check_adoptable(out, entries, collection_id)
    out.mkdir(parents=True, exist_ok=True)
    manifest = Manifest(
        sensor_config=sensors,
        collect_args=args,
        plan=make_plan(args),
        num_shards=cfg.num_shards,
        collection_id=collection_id,
        appearance_split=_appearance_split(args["appearances"]),
    )
    manifest.save(out)
    return manifest


def _check_adoptable(out: Path, entries: list[Path], collection_id: str) -> None:
    """A folder without a manifest is resumed only when it holds nothing but shards of this very
    collection (their collection_id attr is the digest of these arguments): the manifest is then
    rebuilt around them, each shard fully validated before it is kept."""
    hint = ("empty it or choose another --out (or, if it held a dataset whose manifest.json was lost, "
            f"run `wmgen info {out} --repair-manifest`)")
    for path in sorted(entries):
        if not (path.is_file() and path.name.startswith("shard_") and path.suffix == ".h5"):
            raise DatasetError(f"{out}: not empty but has no {MANIFEST_NAME} ({path.name} is not a shard); {hint}")
        try:
            with open_shard(path) as f:
                cid = f.attrs.get("collection_id")
        except OSError:
            cid = None
        if cid != collection_id:
            raise DatasetError(
                f"{out}: not empty but has no {MANIFEST_NAME}, and {path.name} is not a shard of a collection "
                f"with these arguments (collection_id differs); repeat the original arguments, or {hint}"
            )


def _save_merged(out: Path, manifest: Manifest, mine: range) -> None:
    """Save, keeping the shards outside ``mine`` that another machine recorded meanwhile."""
    try:
        disk = Manifest.load(out)
        if disk.collection_id == manifest.collection_id:
            theirs = {k: v for k, v in disk.shards.items() if k not in mine}
            manifest.shards = {**manifest.shards, **theirs}
    except DatasetError:
        pass
    manifest.save(out)


def _existing_shard_ok(path: Path, shard: int, manifest: Manifest) -> dict | None:
    """The manifest entry of a finished shard on disk, or None if it must be redone."""
    known = manifest.shards.get(shard)
    if known is not None:  # the manifest's checksum is the authority on a shard it recorded
        if known["sha256"] == file_sha256(path):
            return known
        print(
            f"wmgen collect: redoing {path.name}: checksum differs from {MANIFEST_NAME}",
            file=sys.stderr,
        )
        return None
    expected = [e["index"] for e in manifest.plan if e["shard"] == shard]
    problems = validate_shard(path, manifest.sensor_config, expected_drives=expected)
    if not problems:
        with open_shard(path) as f:
            if f.attrs.get("collection_id") != manifest.collection_id:
                problems = [f"{path}: written by another collection (collection_id differs)"]
    if not problems:
        return shard_entry(path)
    print(f"wmgen collect: redoing {path.name}: " + "; ".join(problems), file=sys.stderr)
    return None


def collect(
    cfg: CollectConfig, drive_fn: DriveFn = record_drive, progress: bool = True
) -> Manifest:
    """Run (or resume) the collection described by ``cfg``; returns the final manifest."""
    out = Path(cfg.out)
    sensors = json.loads(json.dumps(cfg.sensors().to_dict()))
    args = cfg.dataset_args()
    if drive_fn is record_drive:
        _check_names(args)
    check_output_dir(out, resume=cfg.resume, kind="dataset")
    manifest = _open_manifest(out, cfg, args, sensors)
    start, end = cfg.shard_range or (0, manifest.num_shards)
    shards = range(start, min(end, manifest.num_shards))
    names = {shard_name(k) for k in shards}
    for tmp in out.glob("*.tmp"):  # leftovers of killed writers (only our range when fanned out)
        base = tmp.name.split(".h5.")[0] + ".h5" if ".h5." in tmp.name else None
        if base in names or (cfg.shard_range is None and tmp.name.startswith(MANIFEST_NAME)):
            tmp.unlink(missing_ok=True)
    todo = []
    for k in shards:
        path = out / shard_name(k)
        entry = _existing_shard_ok(path, k, manifest) if path.is_file() else None
        if entry is None:
            manifest.shards.pop(k, None)
            path.unlink(missing_ok=True)
            todo.append(k)
        else:
            manifest.shards[k] = entry
    _save_merged(out, manifest, shards)
    by_shard = {k: [e for e in manifest.plan if e["shard"] == k] for k in todo}
    _run_shards(out, manifest, shards, by_shard, drive_fn, cfg.workers, progress)
    return manifest


def _run_shards(
    out: Path,
    manifest: Manifest,
    mine: range,
    by_shard: dict[int, list[dict]],
    drive_fn: DriveFn,
    workers: int,
    progress: bool,
) -> None:
    from tqdm import tqdm

    total = sum(len(v) for v in by_shard.values())
    bar = tqdm(total=total, unit="drive", desc="collect", disable=not progress or total == 0)
    t0, frames = time.monotonic(), 0

    def advance(n: int) -> None:
        nonlocal frames
        frames += n
        bar.update(1)
        bar.set_postfix_str(f"{frames / max(time.monotonic() - t0, 1e-9):.0f} frames/s")

    def finished(entry: dict) -> None:
        manifest.shards[entry["index"]] = entry
        _save_merged(out, manifest, mine)

    task_args = (manifest.sensor_config, manifest.collection_id, drive_fn)
    try:
        if workers == 0:
            for k, entries in by_shard.items():
                finished(_write_shard_task(str(out), k, entries, *task_args, report=advance))
            return
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        with (
            _single_threaded_env(),
            ProcessPoolExecutor(
                max_workers=min(workers, max(1, len(by_shard))),
                mp_context=ctx,
                initializer=_worker_init,
                initargs=(queue, os.getpid()),
            ) as pool,
        ):
            pending = {
                pool.submit(_write_shard_task, str(out), k, e, *task_args): k
                for k, e in by_shard.items()
            }
            error = None
            while pending:
                done, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                while not queue.empty():
                    advance(queue.get())
                for fut in done:
                    k = pending.pop(fut)
                    try:
                        finished(fut.result())
                    except BrokenProcessPool:
                        error = error or DatasetError(
                            f"a collection worker died (killed or out of memory) while writing "
                            f"shard {k} or another; finished shards are kept: rerun with --resume"
                        )
                    except Exception as err:  # noqa: BLE001 - re-raised below, once the others finish
                        error = error or err
                        for other in pending:
                            other.cancel()
            while not queue.empty():
                advance(queue.get())
            if error is not None:
                raise error
    finally:
        bar.close()
