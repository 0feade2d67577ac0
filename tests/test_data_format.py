"""Shard format: round trip, determinism, atomic writes, and named validation problems."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from wmgen.data.collect import CollectConfig, collect, synthetic_drive
from wmgen.data.format import (
    FORMAT_VERSION,
    ShardWriter,
    file_sha256,
    list_drives,
    read_drive,
    validate_shard,
    write_shard,
)
from wmgen.data.info import dataset_info, format_info, validate_dataset
from wmgen.data.manifest import Manifest
from wmgen.sim.config import SENSOR_PRESETS
from wmgen.sim.drive import ARRAY_FIELDS, DriveSpec

TINY = SENSOR_PRESETS["tiny"]


def _records(n=3, steps=20):
    return {
        i: synthetic_drive(DriveSpec("highway", 10 + i, "clear", steps), TINY) for i in range(n)
    }


def _shard(tmp_path: Path, n=3, steps=20) -> Path:
    path = tmp_path / "shard_000000.h5"
    write_shard(path, _records(n, steps), {"shard_index": 0, "sensor_config": TINY})
    return path


def test_round_trip_is_exact(tmp_path):
    records = _records()
    path = tmp_path / "shard_000000.h5"
    entry = write_shard(path, records, {"shard_index": 0, "sensor_config": TINY})
    assert list_drives(path) == [0, 1, 2]
    assert entry["frames"] == sum(r.steps for r in records.values())
    assert entry["sha256"] == file_sha256(path)
    for i, rec in records.items():
        back = read_drive(path, i)
        for name, (dtype, _) in ARRAY_FIELDS.items():
            assert back.arrays[name].dtype == np.dtype(dtype), name
            np.testing.assert_array_equal(back.arrays[name], rec.arrays[name], err_msg=name)
        for name in ("intrinsics", "extrinsics"):
            np.testing.assert_array_equal(back.constants[name], rec.constants[name])
        for key, value in rec.attrs.items():
            assert back.attrs[key] == value, key
        assert back.attrs["drive_index"] == i
    with h5py.File(path) as f:
        assert f.attrs["format_version"] == FORMAT_VERSION and f.attrs["complete"]
        assert (
            f["drives/000000/rgb"].chunks[0] == 1 and f["drives/000000/rgb"].compression == "gzip"
        )
    assert validate_shard(path, TINY) == []


def test_same_drives_give_identical_bytes(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    assert file_sha256(_shard(a)) == file_sha256(_shard(b))


def test_failed_write_leaves_no_file(tmp_path):
    path = tmp_path / "shard_000000.h5"
    with pytest.raises(RuntimeError):
        with ShardWriter(path, shard_index=0, sensor_config=TINY) as w:
            w.add(0, _records(1)[0])
            assert w.tmp_path.exists() and not path.exists()  # only the temp name while writing
            raise RuntimeError("simulated failure mid-shard")
    assert list(tmp_path.iterdir()) == []


def _set(name, fn):
    def corrupt(path):
        with h5py.File(path, "a") as f:
            fn(f)

    corrupt.__name__ = name
    return corrupt


def _replace(f, field, data):
    del f[f"drives/000001/{field}"]
    f[f"drives/000001/{field}"] = data


CORRUPTIONS = [
    # (mutation, words every message about it must contain)
    (_set("version", lambda f: f.attrs.__setitem__("format_version", 99)), ["format_version 99"]),
    (_set("incomplete", lambda f: f.attrs.__delitem__("complete")), ["'complete'"]),
    (
        _set("missing", lambda f: f.__delitem__("drives/000001/speed")),
        ["drive 000001", "'speed' missing"],
    ),
    (
        _set("dtype", lambda f: _replace(f, "speed", np.zeros(20, np.float64))),
        ["'speed'", "float64", "float32"],
    ),
    (
        _set("t_mismatch", lambda f: _replace(f, "reward", np.zeros(7, np.float32))),
        ["disagree on T"],
    ),
    (
        _set("img_shape", lambda f: _replace(f, "rgb", np.zeros((20, 1, 16, 16, 3), np.uint8))),
        ["'rgb'", "(T, 1, 32, 32, 3)"],
    ),
    (
        _set("bev_range", lambda f: _replace(f, "bev", np.full((20, 32, 32), 7, np.uint8))),
        ["'bev'", "value 7", "0..4"],
    ),
]


@pytest.mark.parametrize("corrupt,words", CORRUPTIONS, ids=[c.__name__ for c, _ in CORRUPTIONS])
def test_validate_shard_names_the_problem(tmp_path, corrupt, words):
    path = _shard(tmp_path)
    corrupt(path)
    problems = validate_shard(path, TINY)
    assert problems, "corruption not detected"
    text = "\n".join(problems)
    assert all(p.startswith(str(path)) for p in problems), problems  # the file is named
    for word in words:
        assert word in text, (word, problems)


def test_validate_shard_against_another_sensor_config(tmp_path):
    problems = validate_shard(_shard(tmp_path), SENSOR_PRESETS["small"])
    assert any("sensor_config" in p for p in problems)
    assert any("'rgb'" in p and "(T, 1, 64, 64, 3)" in p for p in problems)


def test_validate_shard_rejects_foreign_and_truncated_files(tmp_path):
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["images"] = np.zeros((4, 8, 8), np.uint8)
    assert (
        "not a wmgen shard" in validate_shard(foreign)[0]
        and str(foreign) in validate_shard(foreign)[0]
    )
    path = _shard(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    problems = validate_shard(path, TINY)
    assert (
        len(problems) == 1
        and "cannot be opened as HDF5" in problems[0]
        and str(path) in problems[0]
    )


@pytest.fixture
def dataset(tmp_path) -> Path:
    out = tmp_path / "ds"
    collect(
        CollectConfig(
            out=str(out),
            episodes=6,
            steps=20,
            workers=0,
            drives_per_shard=2,
            scenarios=("highway", "merge"),
            appearances=("clear", "dusk"),
        ),
        drive_fn=synthetic_drive,
        progress=False,
    )
    return out


def test_dataset_info_and_summary(dataset):
    info = dataset_info(dataset)
    assert info["complete"] and info["drives"] == 6 and info["shards"] == 3
    assert info["frames"] == sum(info["frames_per_scenario"].values())
    assert info["drives_per_scenario"] == {"highway": 3, "merge": 3}
    assert info["crashed_drives"] == 1  # synthetic seed 4 crashes
    assert set(info["bev_class_frequencies"]) == {
        "off_road",
        "road",
        "lane_marking",
        "vehicle",
        "ego",
    }
    assert abs(sum(info["bev_class_frequencies"].values()) - 1) < 1e-9
    text = format_info(info)
    assert "highway" in text and "frames" in text and "complete" in text
    assert validate_dataset(dataset) == []


def _flip_bytes(path: Path) -> None:
    data = bytearray(path.read_bytes())
    for i in range(len(data) // 2, len(data) // 2 + 64):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def _foreign(path: Path) -> None:
    path.unlink()
    with h5py.File(path, "w") as f:
        f["other"] = np.zeros(3)


DATASET_CORRUPTIONS = {
    "truncated": (
        lambda p: p.write_bytes(p.read_bytes()[:1000]),
        ["checksum mismatch", "cannot be opened"],
    ),
    "flipped": (_flip_bytes, ["checksum mismatch"]),
    "foreign": (_foreign, ["checksum mismatch", "not a wmgen shard"]),
    "missing": (lambda p: p.unlink(), ["missing on disk"]),
}


@pytest.mark.parametrize("kind", sorted(DATASET_CORRUPTIONS))
def test_validate_dataset_names_corrupt_shard(dataset, kind):
    corrupt, words = DATASET_CORRUPTIONS[kind]
    path = dataset / "shard_000001.h5"
    corrupt(path)
    problems = validate_dataset(dataset)
    assert problems and all(str(path) in p for p in problems), problems
    for word in words:
        assert any(word in p for p in problems), (word, problems)


def test_validate_dataset_names_unknown_files_and_bad_manifest(dataset):
    (dataset / "notes.txt").write_text("hi")
    (dataset / "shard_000007.h5").write_bytes(b"x")
    (dataset / "shard_000002.h5.123.tmp").write_bytes(b"x")
    problems = validate_dataset(dataset)
    assert any("notes.txt" in p and "unknown file" in p for p in problems)
    assert any("shard_000007.h5" in p and "not in the plan" in p for p in problems)
    assert any(".tmp" in p and "--resume" in p for p in problems)
    manifest = dataset / "manifest.json"
    d = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({**d, "format_version": 0}))
    assert "version 0" in validate_dataset(dataset)[0]
    manifest.write_text("{not json")
    assert "not valid JSON" in validate_dataset(dataset)[0]
    manifest.unlink()
    assert "manifest.json: missing" in validate_dataset(dataset)[0]


def test_manifest_round_trip(dataset):
    m = Manifest.load(dataset)
    m2 = Manifest.from_dict(json.loads(json.dumps(m.to_dict())))
    assert m2 == m and m.complete and m.totals()["drives"] == 6
