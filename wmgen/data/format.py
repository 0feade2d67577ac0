"""On-disk format of a wmgen episode dataset: HDF5 shards plus a JSON manifest.

Dataset directory::

    <dir>/manifest.json                 the collection manifest (``wmgen.data.manifest``)
    <dir>/shard_000000.h5               shard 0: drives 0 .. D-1 of the collection plan
    <dir>/shard_000001.h5               shard 1: drives D .. 2D-1, ...
    <dir>/shard_000003.h5.<pid>.tmp     a shard being written (or left by a killed writer);
                                        never read, removed by ``wmgen collect --resume``

Shard file (plain HDF5: h5py, h5dump, HDFView and friends read it)::

    file attrs   format = "wmgen-episodes", format_version (= FORMAT_VERSION), wmgen_version,
                 shard_index, collection_id (digest of the collect arguments + sensor config),
                 sensor_config (JSON of SensorConfig.to_dict()), num_drives, num_frames,
                 complete = True  <- written last, just before the file is renamed into place
    /drives/<NNNNNN>/                   one group per drive; NNNNNN = the drive's plan index
        attrs    scenario, seed, appearance, steps, requested_steps, crashed, off_road,
                 disturbances (JSON), action_noise (JSON, newer shards), camera_names (JSON), drive_index,
                 bev_class_counts (int64[len(BEV_CLASSES)], pixels per class over the drive)
        rgb             (T, NCAM, H, W, 3) uint8   chunks of 1 frame, gzip level 1
        bev, route      (T, Hb, Wb)        uint8   chunks of 4 frames, gzip level 1
        speed, action, applied_action, disturbed, ego_motion, ego_pose, crashed, on_road,
        reward          (T, ...) as in wmgen.sim.drive.ARRAY_FIELDS, chunks of 256 frames, gzip 1
        range, range_rate  (T, beams) float32 [m], [m/s]: the range scan, only where
                        sensor_config has a "range" sensor (wmgen.sim.drive.OPTIONAL_FIELDS; a
                        drive holds both or neither, and so do all drives of a shard), chunks of
                        256 frames, gzip 1
        constants/intrinsics (NCAM, 3, 3) float32, constants/extrinsics (NCAM, 4, 4) float32

Optional fields keep format version 1 readable both ways: a shard without them is what wmgen
wrote before the range sensor existed, and readers that do not know them skip them.

Field meanings and units: ``docs/dev/CONTRACTS.md``. A drive is stored whole; readers
slice windows out of it. Writing is deterministic: the same drives give byte-identical
shards (no timestamps inside), so checksums compare runs. That is why the filter is
gzip and not lzf: h5py's lzf leaves its hash table uninitialised, so equal data can
compress to different bytes (measured: same arrays, different shard checksums).
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator, Mapping

import h5py
import numpy as np

from wmgen.fileio import file_sha256, fsync_path  # noqa: F401  (file_sha256 is part of this module's API)
from wmgen.sim.config import BEV_CLASSES, SensorConfig
from wmgen.sim.drive import ARRAY_FIELDS, OPTIONAL_FIELDS, DriveRecord

FORMAT_NAME = "wmgen-episodes"
FORMAT_VERSION = 1
"""Bump when the shard or manifest layout changes; readers refuse other versions."""

MANIFEST_NAME = "manifest.json"
CONSTANT_FIELDS: dict[str, tuple[str, tuple[int, ...]]] = {
    "intrinsics": ("float32", (3, 3)),
    "extrinsics": ("float32", (4, 4)),
}
"""Per-drive constants, stored under ``constants/``: dtype, shape after the camera axis."""
_COMPRESSION = {"compression": "gzip", "compression_opts": 1}  # deterministic; see docstring
DRIVE_ATTRS = ("scenario", "seed", "appearance", "steps", "crashed", "off_road", "drive_index")
_FIX = "delete the file and run `wmgen collect ... --resume` to re-collect it"


class DatasetError(ValueError):
    """A dataset directory, manifest or shard is missing, foreign or inconsistent."""


class CorruptDataError(DatasetError):
    """A dataset's files are damaged or foreign (bad data, not bad arguments): the CLI exits 1."""

    exit_code = 1


def shard_name(index: int) -> str:
    return f"shard_{index:06d}.h5"


def drive_key(index: int) -> str:
    return f"{index:06d}"


def _wmgen_version() -> str:
    import wmgen

    return wmgen.__version__


def _sensor_dict(sensors: SensorConfig | Mapping | None) -> dict | None:
    if sensors is None or isinstance(sensors, Mapping):
        return None if sensors is None else json.loads(json.dumps(sensors))
    return json.loads(json.dumps(sensors.to_dict()))  # tuples -> lists, as stored


def _without_absent_range(sensors: dict) -> dict:
    """``sensors`` with ``"range": None`` dropped: dicts written before the range sensor existed
    lack the key and mean the same."""
    return {k: v for k, v in sensors.items() if not (k == "range" and v is None)}


_fsync_path = fsync_path


def _bev_counts(bev: np.ndarray) -> np.ndarray:
    return np.bincount(bev.reshape(-1), minlength=len(BEV_CLASSES))[: len(BEV_CLASSES)].astype(
        np.int64
    )


class ShardWriter:
    """Write one shard drive by drive, then rename it into place atomically.

    Use as a context manager. The file lives at ``<path>.<pid>.tmp`` until ``__exit__``
    without an exception marks it ``complete``, flushes, fsyncs and ``os.replace``s it;
    an exception removes the temp file, a killed process leaves it behind (never read).
    """

    def __init__(
        self, path: str | os.PathLike, *, shard_index: int, sensor_config, collection_id: str = ""
    ):
        self.path = Path(path)
        self.tmp_path = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
        self.shard_index = int(shard_index)
        self.sensor_config = _sensor_dict(sensor_config)
        self.collection_id = collection_id
        self.num_drives = self.num_frames = 0
        self._file: h5py.File | None = None

    def __enter__(self) -> ShardWriter:
        self._file = h5py.File(self.tmp_path, "w")
        f = self._file
        f.attrs["format"] = FORMAT_NAME
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["wmgen_version"] = _wmgen_version()
        f.attrs["shard_index"] = self.shard_index
        f.attrs["collection_id"] = self.collection_id
        f.attrs["sensor_config"] = json.dumps(self.sensor_config, sort_keys=True)
        f.create_group("drives")
        return self

    def add(self, drive_index: int, record: DriveRecord) -> None:
        """Append one drive."""
        assert self._file is not None, "use ShardWriter as a context manager"
        g = self._file["drives"].create_group(drive_key(drive_index))
        for key, value in record.attrs.items():
            g.attrs[key] = value
        g.attrs["drive_index"] = int(drive_index)
        g.attrs["bev_class_counts"] = _bev_counts(np.asarray(record.arrays["bev"]))
        optional = self._optional_fields(drive_index, record)
        for name, (dtype, _) in {**ARRAY_FIELDS, **optional}.items():
            data = np.asarray(record.arrays[name], dtype=dtype)
            rows = 1 if name == "rgb" else 4 if data.ndim >= 3 else 256
            chunks = (min(rows, data.shape[0]),) + data.shape[1:]
            g.create_dataset(name, data=data, chunks=chunks, **_COMPRESSION)
        c = g.create_group("constants")
        for name, (dtype, _) in CONSTANT_FIELDS.items():
            c.create_dataset(name, data=np.asarray(record.constants[name], dtype=dtype))
        self.num_drives += 1
        self.num_frames += record.steps

    def _optional_fields(self, drive_index: int, record: DriveRecord) -> dict:
        """The ``OPTIONAL_FIELDS`` in ``record``: all or none, and only if its sensors have them."""
        present = {name: spec for name, spec in OPTIONAL_FIELDS.items() if name in record.arrays}
        if present and len(present) != len(OPTIONAL_FIELDS):
            raise ValueError(
                f"drive {drive_index}: holds {sorted(present)} of the range fields "
                f"{sorted(OPTIONAL_FIELDS)}; record all of them or none"
            )
        if present and (self.sensor_config or {}).get("range") is None:
            raise ValueError(
                f"drive {drive_index}: holds range fields but the shard's sensor_config has no "
                "range sensor; record the drive with the sensor config of this shard"
            )
        return present

    def __exit__(self, exc_type, exc, tb) -> None:
        f, self._file = self._file, None
        if exc_type is not None:
            f.close()
            self.tmp_path.unlink(missing_ok=True)
            return
        f.attrs["num_drives"] = self.num_drives
        f.attrs["num_frames"] = self.num_frames
        f.attrs["complete"] = True  # last attribute written: a reader trusts nothing without it
        f.flush()
        f.close()
        _fsync_path(self.tmp_path)
        os.replace(self.tmp_path, self.path)
        _fsync_path(self.path.parent)

    def summary(self) -> dict:
        """The manifest entry of the finished shard (call after the ``with`` block)."""
        return shard_entry(self.path)


def write_shard(
    path, records: Mapping[int, DriveRecord] | Iterable[tuple[int, DriveRecord]], meta: dict
) -> dict:
    """Write ``records`` ({plan index: DriveRecord}) as one shard; returns its manifest entry.

    ``meta``: ``shard_index`` (int), ``sensor_config`` (SensorConfig or its dict) and
    optionally ``collection_id`` (str).
    """
    items = records.items() if isinstance(records, Mapping) else records
    writer = ShardWriter(
        path,
        shard_index=meta["shard_index"],
        sensor_config=meta["sensor_config"],
        collection_id=meta.get("collection_id", ""),
    )
    with writer:
        for index, record in items:
            writer.add(index, record)
    return writer.summary()


@contextmanager
def open_shard(path: str | os.PathLike) -> Iterator[h5py.File]:
    """Open a shard read-only (no HDF5 file locking: shards are immutable once renamed)."""
    f = h5py.File(path, "r", locking=False)
    try:
        yield f
    finally:
        f.close()


def shard_entry(path: str | os.PathLike) -> dict:
    """A finished shard's manifest entry (file, per-drive summaries, frames, bytes, sha256).

    Built from attributes and shapes only; no pixel data is read.
    """
    path = Path(path)
    drives = []
    with open_shard(path) as f:
        for key in sorted(f["drives"]):
            g = f["drives"][key]
            a = g.attrs
            drives.append(
                {
                    "index": int(a["drive_index"]),
                    "scenario": str(a["scenario"]),
                    "seed": int(a["seed"]),
                    "appearance": str(a["appearance"]),
                    "frames": int(g["speed"].shape[0]),
                    "crashed": bool(a["crashed"]),
                    "off_road": bool(a["off_road"]),
                    "bev_class_counts": [int(c) for c in a["bev_class_counts"]],
                }
            )
        index = int(f.attrs["shard_index"])
    return {
        "index": index,
        "file": path.name,
        "drives": drives,
        "frames": sum(d["frames"] for d in drives),
        "bytes": path.stat().st_size,
        "sha256": file_sha256(path),
    }


def list_drives(path: str | os.PathLike) -> list[int]:
    with open_shard(path) as f:
        return sorted(int(k) for k in f["drives"].keys())


def read_drive(source, drive_index: int, fields: Iterable[str] | None = None) -> DriveRecord:
    """Read one drive from a shard path (or open ``h5py.File``) back into a ``DriveRecord``
    (``fields`` None: every field, the optional ones the drive holds included)."""
    if not isinstance(source, h5py.File):
        with open_shard(source) as f:
            return read_drive(f, drive_index, fields)
    key = drive_key(drive_index)
    if key not in source.get("drives", {}):
        raise DatasetError(
            f"{source.filename}: drive {key} not found (drives: {list(source['drives'])})"
        )
    g = source["drives"][key]
    if fields is None:
        names = list(ARRAY_FIELDS) + [n for n in OPTIONAL_FIELDS if n in g]
    else:
        names = list(fields)
    attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in g.attrs.items()}
    arrays = {name: g[name][()] for name in names}
    constants = {name: g["constants"][name][()] for name in CONSTANT_FIELDS}
    return DriveRecord(attrs=attrs, arrays=arrays, constants=constants)


def _expected_shapes(sensors: dict, ncam: int) -> dict[str, tuple[int, ...]]:
    cam, b = sensors["cameras"][0], sensors["bev"]["size"]
    trailing = {"rgb": (ncam, cam["height"], cam["width"], 3), "bev": (b, b), "route": (b, b)}
    trailing.update(action=(2,), applied_action=(2,), ego_motion=(6,), ego_pose=(3,))
    scan = sensors.get("range")
    if scan is not None:
        trailing.update(range=(scan["beams"],), range_rate=(scan["beams"],))
    return {name: trailing.get(name, ()) for name in (*ARRAY_FIELDS, *OPTIONAL_FIELDS)}


def validate_shard(
    path: str | os.PathLike,
    expected_sensor_config: SensorConfig | Mapping | None = None,
    *,
    expected_drives: Iterable[int] | None = None,
    check_values: bool = True,
) -> list[str]:
    """Problems found in one shard, each naming the file, drive, field, expectation and fix.

    ``expected_sensor_config`` defaults to the one stored in the shard. ``check_values``
    also reads the BEV and route rasters to check their class range (slower).
    """
    path = Path(path)
    if not path.is_file():
        return [f"{path}: missing; run `wmgen collect ... --resume` to collect it"]
    try:
        f = h5py.File(path, "r", locking=False)
    except Exception as err:  # truncated, foreign or not HDF5 at all
        return [f"{path}: cannot be opened as HDF5 ({err}); truncated or not a shard: {_FIX}"]
    with f:
        return _validate_open_shard(
            f, path, _sensor_dict(expected_sensor_config), expected_drives, check_values
        )


def _validate_open_shard(f, path, expected, expected_drives, check_values) -> list[str]:
    problems: list[str] = []
    version = f.attrs.get("format_version")
    if f.attrs.get("format") != FORMAT_NAME or version is None:
        return [
            f"{path}: not a wmgen shard (file attr format={f.attrs.get('format')!r}, "
            f"expected {FORMAT_NAME!r} with a format_version); move this foreign file out of "
            "the dataset"
        ]
    if int(version) != FORMAT_VERSION:
        return [
            f"{path}: format_version {int(version)}, this wmgen reads version {FORMAT_VERSION}; "
            "re-collect the dataset with this wmgen version (or use the wmgen that wrote it)"
        ]
    if not bool(f.attrs.get("complete", False)):
        problems.append(f"{path}: no 'complete' marker (the writer did not finish); {_FIX}")
    try:
        stored = json.loads(f.attrs["sensor_config"])
    except (KeyError, ValueError, TypeError):
        return problems + [f"{path}: file attr 'sensor_config' missing or not JSON; {_FIX}"]
    sensors = expected if expected is not None else stored
    if _without_absent_range(stored) != _without_absent_range(sensors):
        problems.append(
            f"{path}: sensor_config {stored} differs from the expected {sensors}; "
            "the shard belongs to another collection: move it out of the dataset"
        )
    if "drives" not in f:
        return problems + [f"{path}: group '/drives' missing; {_FIX}"]
    present = sorted(f["drives"].keys())
    if expected_drives is not None:
        want = [drive_key(i) for i in expected_drives]
        if present != want:
            problems.append(f"{path}: holds drives {present}, the plan expects {want}; {_FIX}")
    ncam = len(sensors["cameras"])
    shapes = _expected_shapes(sensors, ncam)
    for key in present:
        problems += _validate_drive(
            f["drives"][key], f"{path}: drive {key}", shapes, ncam, check_values,
            sensors.get("range"),
        )
    with_scan = [key for key in present if "range" in f["drives"][key]]
    if with_scan and len(with_scan) != len(present):
        problems.append(
            f"{path}: drives {with_scan} hold the range scan, drives "
            f"{sorted(set(present) - set(with_scan))} do not; a shard's drives hold it all or "
            f"none: {_FIX}"
        )
    return problems


def _validate_drive(
    g, where: str, shapes: dict, ncam: int, check_values: bool, scan: dict | None = None
) -> list[str]:
    problems = [f"{where}: attr {a!r} missing; {_FIX}" for a in DRIVE_ATTRS if a not in g.attrs]
    steps = int(g.attrs["steps"]) if "steps" in g.attrs else None
    lengths = {}
    for name, (dtype, _) in ARRAY_FIELDS.items():
        if name not in g or not isinstance(g[name], h5py.Dataset):
            problems.append(
                f"{where}: field {name!r} missing (expected {dtype} {('T',) + shapes[name]}); "
                + _FIX
            )
            continue
        d = g[name]
        if d.dtype != np.dtype(dtype):
            problems.append(
                f"{where}: field {name!r} has dtype {d.dtype}, expected {dtype}; {_FIX}"
            )
        if d.ndim == 0 or tuple(d.shape[1:]) != shapes[name]:
            problems.append(
                f"{where}: field {name!r} has shape {d.shape}, expected (T, "
                f"{', '.join(map(str, shapes[name]))}) from the sensor config; {_FIX}"
            )
            continue
        lengths[name] = d.shape[0]
        if check_values and name in ("bev", "route") and d.dtype == np.uint8:
            limit = len(BEV_CLASSES) - 1 if name == "bev" else 1
            try:
                top = int(d[()].max(initial=0))
            except Exception as err:  # corrupt compressed chunk
                problems.append(f"{where}: field {name!r} cannot be read ({err}); {_FIX}")
                continue
            if top > limit:
                problems.append(
                    f"{where}: field {name!r} has value {top}, expected classes 0..{limit}; {_FIX}"
                )
    problems += _validate_optional(g, where, shapes, check_values, scan, lengths)
    if len(set(lengths.values())) > 1:
        problems.append(f"{where}: fields disagree on T (frames): {lengths}; {_FIX}")
    elif lengths and steps is not None and steps != next(iter(lengths.values())):
        problems.append(
            f"{where}: attr steps={steps} but the fields hold {next(iter(lengths.values()))} "
            f"frames; {_FIX}"
        )
    for name, (dtype, trailing) in CONSTANT_FIELDS.items():
        full = f"constants/{name}"
        if full not in g:
            problems.append(
                f"{where}: constant {full!r} missing (expected {dtype} {(ncam,) + trailing}); "
                + _FIX
            )
        elif g[full].shape != (ncam,) + trailing or g[full].dtype != np.dtype(dtype):
            problems.append(
                f"{where}: constant {full!r} is {g[full].dtype} {g[full].shape}, "
                f"expected {dtype} {(ncam,) + trailing}; {_FIX}"
            )
    return problems


def _validate_optional(
    g, where: str, shapes: dict, check_values: bool, scan: dict | None, lengths: dict
) -> list[str]:
    """Problems of the optional per-frame fields (the range scan) a drive holds; records their T
    in ``lengths``. A drive may lack them (one recorded without the sensor), not hold only some."""
    held = [name for name in OPTIONAL_FIELDS if name in g]
    if not held:
        return []
    if scan is None:
        return [
            f"{where}: holds {held} but the sensor_config has no range sensor; the shard belongs "
            "to another collection: move it out of the dataset"
        ]
    beams = scan["beams"]
    problems = [
        f"{where}: field {name!r} missing (the drive holds {held}; expected {dtype} (T, {beams})); "
        + _FIX
        for name, (dtype, _) in OPTIONAL_FIELDS.items()
        if name not in held
    ]
    for name in held:
        d, dtype = g[name], OPTIONAL_FIELDS[name][0]
        is_array = isinstance(d, h5py.Dataset)
        if not is_array or d.dtype != np.dtype(dtype) or d.ndim == 0 or d.shape[1:] != shapes[name]:
            what = f"{d.dtype} {d.shape}" if is_array else "a group"
            problems.append(
                f"{where}: field {name!r} is {what}, expected {dtype} (T, {beams}) from the sensor "
                f"config; {_FIX}"
            )
            continue
        lengths[name] = d.shape[0]
        if not check_values:
            continue
        try:
            values = d[()]
        except Exception as err:  # corrupt compressed chunk
            problems.append(f"{where}: field {name!r} cannot be read ({err}); {_FIX}")
            continue
        low, high = (0, np.float32(scan["max_range_m"])) if name == "range" else (-np.inf, np.inf)
        inside = values.min(initial=low) >= low and values.max(initial=low) <= high
        if not (np.isfinite(values).all() and inside):
            problems.append(
                f"{where}: field {name!r} has values outside [{low}, {high}] or not finite; {_FIX}"
            )
    return problems
