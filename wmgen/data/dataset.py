"""``EpisodeWindowDataset``: fixed-length windows of consecutive frames from whole drives.

Drives are stored whole; a window is ``window`` consecutive frames of one drive,
starting every ``stride`` frames, and never crosses the end of a drive (drives
shorter than ``window`` give no window). The index is built from ``manifest.json``
alone; HDF5 files are opened lazily, once per process, on first access, so the
dataset works with ``DataLoader(num_workers=N)`` (fork or spawn): no handle exists
before the workers start.

One item (T = window, NCAM cameras, H×W camera images, Hb×Wb BEV, B range beams):

==============  =========================  ========  ==========================================
key             shape                      dtype     values
==============  =========================  ========  ==========================================
rgb             (T, NCAM, 3, H, W)         float32   [0, 1] (uint8 / 255), channels RGB
bev             (T, Hb, Wb)                int64     class ids 0..4 = BEV_CLASSES
route           (T, 1, Hb, Wb)             float32   {0, 1}, 1 on the ego's route
speed           (T, 1)                     float32   m/s, >= 0
action          (T, 2)                     float32   expert [steering, acceleration], [-1, 1]
applied_action  (T, 2)                     float32   the action applied: the expert's, except
                                                     where a disturbance or action noise changed it
ego_motion      (T, 6)                     float32   pose of frame t in frame t-1's ego frame:
                                                     dx, dy, dz [m], droll, dpitch, dyaw [rad];
                                                     zero at the drive's first frame
range           (T, B)                     float32   range scan [m], beam i at bearing 2π·i/B
                                                     counter-clockwise from ego-forward;
                                                     max_range_m = no return. Only in datasets
                                                     recorded with a range sensor
range_rate      (T, B)                     float32   radial velocity of each return relative to
                                                     the ego [m/s], + = moving away; 0 = no return
intrinsics      (NCAM, 3, 3)               float32   pinhole K [px]
extrinsics      (NCAM, 4, 4)               float32   camera-to-ego transform T_E_C [m]
drive_index     ()                         int64     the drive's index in the collection plan
start           ()                         int64     first frame of the window in its drive
==============  =========================  ========  ==========================================

Batched by a DataLoader every tensor gains a leading batch dimension B.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Iterable

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from wmgen.data.format import MANIFEST_NAME, CorruptDataError, drive_key, file_sha256, validate_shard
from wmgen.data.info import foreign_files
from wmgen.data.manifest import Manifest
from wmgen.sim.drive import OPTIONAL_FIELDS

_READ_FIELDS = ("rgb", "bev", "route", "speed", "action", "applied_action", "ego_motion")


class EpisodeWindowDataset(Dataset):
    """Windows of ``window`` frames from the drives of a dataset directory.

    Args:
        root: dataset directory (``manifest.json`` + shards).
        window: frames per item (T).
        stride: frames between the starts of consecutive windows of a drive
            (default ``window``: non-overlapping; 1 = every start).
        scenarios / appearances: keep only drives of these names (None = all).
        exclude_crashed: drop drives that ended in a failure (a crash or leaving the road).
        validate: check format version, fields, dtypes and shapes of every shard against
            the manifest's sensor config on open (metadata only; raises ``DatasetError``).
        verify: also check every shard's sha256 against the manifest and refuse files that do
            not belong to the dataset, the rules of ``wmgen info`` (reads every byte once; the
            trainers use it). Raises ``CorruptDataError``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        window: int = 12,
        stride: int | None = None,
        scenarios: Iterable[str] | None = None,
        appearances: Iterable[str] | None = None,
        exclude_crashed: bool = True,
        validate: bool = True,
        verify: bool = False,
    ):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        stride = window if stride is None else stride
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        self.root = Path(root)
        self.window, self.stride = window, stride
        manifest = Manifest.load(self.root)
        self.sensor_config = manifest.sensor_config
        self.class_names = list(manifest.class_names)
        if not manifest.complete:
            warnings.warn(
                f"{self.root}: collection incomplete ({len(manifest.shards)}/{manifest.num_shards} "
                "shards); using the finished shards only",
                stacklevel=2,
            )
        keep_scen = None if scenarios is None else set(scenarios)
        keep_app = None if appearances is None else set(appearances)
        problems: list[str] = foreign_files(self.root, manifest) if verify else []
        windows: list[tuple[int, int, int]] = []  # (shard, drive, start)
        self.drives: list[dict] = []
        for k in sorted(manifest.shards):
            entry = manifest.shards[k]
            path = self.root / entry["file"]
            if verify and (not path.is_file() or file_sha256(path) != entry["sha256"]):
                problems.append(f"{path}: " + ("missing" if not path.is_file() else
                                f"damaged or replaced (its sha256 differs from {MANIFEST_NAME})"))
                continue
            if validate:
                problems += validate_shard(
                    path,
                    manifest.sensor_config,
                    expected_drives=[d["index"] for d in entry["drives"]],
                    check_values=False,
                )
            for d in entry["drives"]:
                if keep_scen is not None and d["scenario"] not in keep_scen:
                    continue
                if keep_app is not None and d["appearance"] not in keep_app:
                    continue
                if exclude_crashed and (d["crashed"] or d["off_road"]):
                    continue
                self.drives.append(d)
                windows += [(k, d["index"], s) for s in range(0, d["frames"] - window + 1, stride)]
        if problems:
            fix = f"; run `wmgen info {self.root}` for what to do" if verify else ""
            if len(problems) == 1:
                raise CorruptDataError(problems[0] + fix)
            raise CorruptDataError(
                f"{self.root}: {len(problems)} problem(s){fix}:\n  " + "\n  ".join(problems)
            )
        self._files_by_shard = {
            k: str(self.root / manifest.shards[k]["file"]) for k in manifest.shards
        }
        self._windows = np.asarray(windows, dtype=np.int64).reshape(-1, 3)
        self._drive_frames = {int(d["index"]): int(d["frames"]) for d in self.drives}
        self._handles: dict[int, h5py.File] = {}
        self._constants: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self._optional: dict[int, tuple[str, ...]] = {}  # drive -> the OPTIONAL_FIELDS it holds
        self._pid: int | None = None

    def __len__(self) -> int:
        return len(self._windows)

    def _group(self, shard: int, drive: int) -> h5py.Group:
        if self._pid != os.getpid():  # first use in this process (or a fork inherited stale state)
            self._handles, self._constants, self._optional, self._pid = {}, {}, {}, os.getpid()
        f = self._handles.get(shard)
        if f is None:
            f = self._handles[shard] = h5py.File(self._files_by_shard[shard], "r", locking=False)
        return f["drives"][drive_key(drive)]

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        shard, drive, start = (int(v) for v in self._windows[i])
        try:
            g = self._group(shard, drive)
            s = slice(start, start + self.window)
            if drive not in self._optional:
                self._optional[drive] = tuple(name for name in OPTIONAL_FIELDS if name in g)
            raw = {name: g[name][s] for name in (*_READ_FIELDS, *self._optional[drive])}
            if drive not in self._constants:
                c = g["constants"]
                self._constants[drive] = (
                    torch.from_numpy(c["intrinsics"][()].astype(np.float32)),
                    torch.from_numpy(c["extrinsics"][()].astype(np.float32)),
                )
        except (OSError, KeyError) as err:  # a damaged compressed chunk or group (h5py)
            raise CorruptDataError(
                f"{self._files_by_shard[shard]}: drive {drive_key(drive)} cannot be read ({err}); the shard "
                f"is damaged: run `wmgen info {self.root}`"
            ) from None
        intrinsics, extrinsics = self._constants[drive]
        # Conversions in numpy: torch's elementwise kernels on such small tensors cost ~100x more.
        rgb = raw["rgb"].transpose(0, 1, 4, 2, 3)  # (T, NCAM, H, W, 3) -> (T, NCAM, 3, H, W)
        rgb = np.multiply(rgb, np.float32(1.0 / 255.0), dtype=np.float32, order="C")
        item = {
            "rgb": torch.from_numpy(rgb),
            "bev": torch.from_numpy(raw["bev"].astype(np.int64)),  # (T, Hb, Wb)
            "route": torch.from_numpy(raw["route"][:, None].astype(np.float32)),  # (T, 1, Hb, Wb)
            "speed": torch.from_numpy(raw["speed"][:, None].astype(np.float32)),  # (T, 1)
            "action": torch.from_numpy(raw["action"].astype(np.float32)),  # (T, 2)
            "applied_action": torch.from_numpy(raw["applied_action"].astype(np.float32)),  # (T, 2)
            "ego_motion": torch.from_numpy(raw["ego_motion"].astype(np.float32)),  # (T, 6)
            "intrinsics": intrinsics.clone(),
            "extrinsics": extrinsics.clone(),
            "drive_index": torch.tensor(drive, dtype=torch.int64),
            "start": torch.tensor(start, dtype=torch.int64),
        }
        for name in self._optional[drive]:  # range, range_rate: (T, B)
            item[name] = torch.from_numpy(raw[name].astype(np.float32))
        return item

    def reference_frames(self, indices: Iterable[int], seed: int) -> torch.Tensor:
        """One camera frame of each window's drive, at a random time of the whole drive (not only
        the window's): (len(indices), NCAM, 3, H, W) float in [0, 1]. A decoder given it as an
        appearance reference can learn the drive's weather and light from it, but not the layout
        of the window's frames. ``seed`` makes the draw repeatable."""
        rng = np.random.default_rng(seed)
        frames = []
        for i in indices:
            shard, drive, _ = (int(v) for v in self._windows[int(i)])
            t = int(rng.integers(0, self._drive_frames[drive]))
            rgb = self._group(shard, drive)["rgb"][t].transpose(0, 3, 1, 2)  # (NCAM, 3, H, W)
            frames.append(np.multiply(rgb, np.float32(1.0 / 255.0), dtype=np.float32))
        return torch.from_numpy(np.stack(frames))

    def close(self) -> None:
        for f in self._handles.values():
            f.close()
        self._handles = {}

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()  # h5py handles do not pickle (spawned DataLoader workers)
        state.update(_handles={}, _constants={}, _optional={}, _pid=None)
        return state

    def __del__(self) -> None:
        try:
            if self._pid == os.getpid():
                self.close()
        except Exception:  # interpreter shutdown
            pass
