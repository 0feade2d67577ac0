"""Export recorded drives to a rerun ``.rrd`` file for inspection in the rerun viewer.

Per drive (entity ``drives/<NNNNNN>/...``, on the ``frame`` timeline = frame index
within the drive): every camera image, the colourised BEV with the route overlaid,
the route raster, speed / expert actions / reward as scalars, and, for drives recorded
with a range sensor, the scan's returns as 3-D points in the ego frame (``.../range``,
metres, x forward, y left, z up; beams without a return are left out). Open the result
with ``rerun <file>.rrd``.

Nothing here starts the rerun viewer or contacts the network: the SDK only writes
the file (checked in the tests with a fake $HOME that stays empty). Rerun's
analytics belong to the viewer/CLI, which this module never runs.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from wmgen.data.format import open_shard, read_drive
from wmgen.data.manifest import Manifest
from wmgen.sim.config import BEV_CLASSES, RangeSensorConfig, SensorConfig
from wmgen.sim.range_sensor import scan_points


def colourise_bev(bev: np.ndarray, route: np.ndarray | None = None) -> np.ndarray:
    """(..., Hb, Wb) class ids -> (..., Hb, Wb, 3) uint8 in the simulator's BEV palette.

    ``route`` (same shape, {0, 1}) is blended on top; out-of-range ids are clipped, so
    a decoder's raw argmax can be shown too.
    """
    from wmgen.sim.bev import colorize_bev

    bev = np.clip(np.asarray(bev), 0, len(BEV_CLASSES) - 1)
    lead = bev.shape[:-2]
    flat = bev.reshape((-1,) + bev.shape[-2:])
    routes = [None] * len(flat) if route is None else np.asarray(route).reshape(flat.shape)
    out = np.stack([colorize_bev(b, r) for b, r in zip(flat, routes)])
    return out.reshape(lead + out.shape[-3:])


def log_dataset_to_rerun(
    root: str | os.PathLike,
    rrd_path: str | os.PathLike,
    max_drives: int | None = 4,
    drives: list[int] | None = None,
    max_frames: int | None = None,
) -> Path:
    """Write the first ``max_drives`` drives (or the plan indices in ``drives``) to ``rrd_path``."""
    import rerun as rr

    root, rrd_path = Path(root), Path(rrd_path)
    manifest = Manifest.load(root)
    where = {d["index"]: s["file"] for s in manifest.shards.values() for d in s["drives"]}
    chosen = sorted(where) if drives is None else list(drives)
    missing = [i for i in chosen if i not in where]
    if missing:
        raise ValueError(
            f"{root}: drives {missing} are not in the finished shards "
            f"(first ones there: {sorted(where)[:10]})"
        )
    if max_drives is not None:
        chosen = chosen[:max_drives]
    scan = SensorConfig.from_dict(manifest.sensor_config).range
    rrd_path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("wmgen_dataset", recording_id=f"{root.resolve()}")
    rec.save(str(rrd_path))
    for index in chosen:
        with open_shard(root / where[index]) as f:
            record = read_drive(f, index)
        _log_drive(rec, rr, index, record, max_frames, scan)
    rec.flush()
    rec.disconnect()
    return rrd_path


def _log_drive(rec, rr, index: int, record, max_frames: int | None, scan: RangeSensorConfig | None = None) -> None:
    a = record.arrays
    base = f"drives/{index:06d}"
    cameras = json.loads(record.attrs.get("camera_names", "[]")) or [
        f"cam{i}" for i in range(a["rgb"].shape[1])
    ]
    rec.log(
        base,
        rr.TextDocument(
            f"scenario {record.attrs['scenario']}, seed {record.attrs['seed']}, appearance "
            f"{record.attrs['appearance']}, {record.steps} frames, "
            f"crashed {bool(record.attrs['crashed'])}"
        ),
        static=True,
    )
    bev_rgb = colourise_bev(a["bev"], a["route"])  # (T, Hb, Wb, 3)
    steps = record.steps if max_frames is None else min(record.steps, max_frames)
    for t in range(steps):
        rec.set_time("frame", sequence=t)
        for c, name in enumerate(cameras):
            rec.log(f"{base}/camera/{name}", rr.Image(a["rgb"][t, c]))
        rec.log(f"{base}/bev", rr.Image(bev_rgb[t]))
        rec.log(f"{base}/route", rr.Image((a["route"][t] * 255).astype(np.uint8), color_model="L"))
        rec.log(f"{base}/speed", rr.Scalars(float(a["speed"][t])))
        rec.log(f"{base}/action/steering", rr.Scalars(float(a["action"][t, 0])))
        rec.log(f"{base}/action/acceleration", rr.Scalars(float(a["action"][t, 1])))
        rec.log(f"{base}/applied_action/steering", rr.Scalars(float(a["applied_action"][t, 0])))
        rec.log(f"{base}/reward", rr.Scalars(float(a["reward"][t])))
        if scan is not None and "range" in a:
            rec.log(f"{base}/range", rr.Points3D(scan_points(scan, a["range"][t]).astype(np.float32), radii=0.3))
