"""EpisodeWindowDataset shapes, ranges, window bounds, DataLoader workers; rerun export."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from wmgen.data.collect import CollectConfig, collect, synthetic_drive
from wmgen.data.dataset import EpisodeWindowDataset
from wmgen.data.format import DatasetError, read_drive
from wmgen.data.manifest import Manifest

WINDOW = 12


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data") / "ds"
    # 10 drives of 30 frames; synthetic seeds 4 and 9 crash at frame 15
    collect(
        CollectConfig(
            out=str(out),
            episodes=10,
            steps=30,
            workers=0,
            drives_per_shard=3,
            scenarios=("highway", "merge"),
            appearances=("clear", "dusk"),
        ),
        drive_fn=synthetic_drive,
        progress=False,
    )
    return out


def test_item_shapes_dtypes_and_ranges(dataset):
    ds = EpisodeWindowDataset(dataset, window=WINDOW)
    assert len(ds) == 8 * 2  # 8 uncrashed drives x windows at 0, 12
    x = ds[0]
    expected = {
        "rgb": ((WINDOW, 1, 3, 32, 32), torch.float32),
        "bev": ((WINDOW, 32, 32), torch.int64),
        "route": ((WINDOW, 1, 32, 32), torch.float32),
        "speed": ((WINDOW, 1), torch.float32),
        "action": ((WINDOW, 2), torch.float32),
        "applied_action": ((WINDOW, 2), torch.float32),
        "ego_motion": ((WINDOW, 6), torch.float32),
        "intrinsics": ((1, 3, 3), torch.float32),
        "extrinsics": ((1, 4, 4), torch.float32),
        "drive_index": ((), torch.int64),
        "start": ((), torch.int64),
        "range": ((WINDOW, 64), torch.float32),  # the tiny preset's 64-beam range scan
        "range_rate": ((WINDOW, 64), torch.float32),
    }
    assert {k: (tuple(v.shape), v.dtype) for k, v in x.items()} == expected
    for i in range(len(ds)):
        x = ds[i]
        assert 0 <= x["rgb"].min() and x["rgb"].max() <= 1
        assert 0 <= x["bev"].min() and x["bev"].max() <= 4
        assert set(x["route"].unique().tolist()) <= {0.0, 1.0}
        assert x["action"].abs().max() <= 1 and x["speed"].min() >= 0


def test_windows_match_drives_and_never_cross_their_end(dataset):
    manifest = Manifest.load(dataset)
    frames = {
        d["index"]: (s["file"], d["frames"]) for s in manifest.shards.values() for d in s["drives"]
    }
    ds = EpisodeWindowDataset(dataset, window=WINDOW, stride=5, exclude_crashed=False)
    seen = set()
    for i in range(len(ds)):
        x = ds[i]
        drive, start = int(x["drive_index"]), int(x["start"])
        file, n = frames[drive]
        assert start + WINDOW <= n
        seen.add((drive, start))
        if i % 7 == 0:  # compare content with the stored drive
            rec = read_drive(dataset / file, drive, ["rgb", "bev", "action"])
            np.testing.assert_array_equal(
                x["bev"].numpy(), rec.arrays["bev"][start : start + WINDOW]
            )
            np.testing.assert_allclose(
                x["rgb"][3, 0].permute(1, 2, 0).numpy() * 255,
                rec.arrays["rgb"][start + 3, 0],
                atol=1e-3,
            )
    expected = {(d, s) for d, (_, n) in frames.items() for s in range(0, n - WINDOW + 1, 5)}
    assert seen == expected


def test_filters(dataset):
    assert len(EpisodeWindowDataset(dataset, exclude_crashed=False)) == 8 * 2 + 2 * 1
    merge = EpisodeWindowDataset(dataset, scenarios=["merge"])
    assert {d["scenario"] for d in merge.drives} == {"merge"} and len(merge) > 0
    dusk = EpisodeWindowDataset(dataset, appearances=["dusk"])
    assert {d["appearance"] for d in dusk.drives} == {"dusk"}
    assert len(EpisodeWindowDataset(dataset, window=31)) == 0  # longer than every drive


def test_dataloader_with_two_workers_sees_every_window(dataset):
    ds = EpisodeWindowDataset(dataset, window=WINDOW)
    assert ds._handles == {}  # nothing open before the workers fork
    ds[0]  # opening in the parent must not break forked workers either
    loader = DataLoader(ds, batch_size=4, num_workers=2, shuffle=False)
    starts = []
    for batch in loader:
        assert batch["rgb"].shape[1:] == (WINDOW, 1, 3, 32, 32)
        starts += list(zip(batch["drive_index"].tolist(), batch["start"].tolist()))
    assert len(starts) == len(ds) == len(set(starts))


def test_open_validates_version_and_shapes(dataset, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    manifest = bad / "manifest.json"
    d = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({**d, "format_version": 2}))
    with pytest.raises(DatasetError, match="version 2"):
        EpisodeWindowDataset(bad)
    manifest.write_text(json.dumps(d))
    with h5py.File(bad / "shard_000001.h5", "a") as f:
        del f["drives/000004/route"]
        f["drives/000004/route"] = np.zeros((15, 16, 16), np.uint8)
    with pytest.raises(
        DatasetError, match=r"shard_000001\.h5: drive 000004: field 'route' has shape"
    ):
        EpisodeWindowDataset(bad)


def test_rerun_export(dataset, tmp_path, monkeypatch):
    home = tmp_path / "home"
    home.mkdir()
    for var in ("HOME", "XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        monkeypatch.setenv(var, str(home))
    from rerun.chunk import RrdReader

    from wmgen.data.rerun_log import log_dataset_to_rerun

    path = log_dataset_to_rerun(dataset, tmp_path / "out" / "ds.rrd", max_drives=2, max_frames=5)
    assert path.stat().st_size > 0
    summary = str(RrdReader(path).store().summary())
    for entity in (
        "/drives/000000/camera/front",
        "/drives/000001/bev",
        "/drives/000000/speed",
        "/drives/000001/action/steering",
        "/drives/000000/route",
    ):
        assert entity in summary
    assert "/drives/000002" not in summary and "frame" in summary
    assert list(home.iterdir()) == []  # nothing written into the (fake) home directory
