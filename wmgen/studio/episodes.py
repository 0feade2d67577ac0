"""Real episodes for the studio: a recorded drive from a dataset, or a fresh one driven now.

A ``RealEpisode`` holds one whole drive as numpy arrays, exactly as a shard stores
it (T frames at 10 Hz, NCAM cameras of H×W pixels, Hb×Wb BEV rasters):

==============  ======================  =======  ==========================================
field           shape                   dtype    values
==============  ======================  =======  ==========================================
rgb             (T, NCAM, H, W, 3)      uint8    camera images, RGB
bev             (T, Hb, Wb)             uint8    class ids 0..4 = ``BEV_CLASSES``
route           (T, Hb, Wb)             uint8    {0, 1}, 1 on the ego's route
speed           (T,)                    float32  m/s
action          (T, 2)                  float32  expert label [steering, acceleration], [-1, 1]
applied_action  (T, 2)                  float32  what was applied (label or a disturbance)
ego_motion      (T, 6)                  float32  pose of frame t in frame t-1's ego frame
ego_pose        (T, 3)                  float32  world x, y [m], yaw [rad]
crashed/on_road (T,)                    bool     per-frame flags
intrinsics      (NCAM, 3, 3)            float32  pinhole K [px]
extrinsics      (NCAM, 4, 4)            float32  camera-to-ego T_E_C [m]
==============  ======================  =======  ==========================================

``model_batch`` turns a slice of it into the batch layout every model call expects
(``wmgen.data.batch.ModelBatch``, as ``EpisodeWindowDataset`` gives it, with batch dimension 1).
``check_sensors`` compares an episode's sensor config with a checkpoint's.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from wmgen.data.batch import ModelBatch
from wmgen.errors import WmgenError


@dataclass
class RealEpisode:
    """One whole real drive (see the module docstring for shapes and value ranges)."""

    rgb: np.ndarray
    bev: np.ndarray
    route: np.ndarray
    speed: np.ndarray
    action: np.ndarray
    applied_action: np.ndarray
    ego_motion: np.ndarray
    ego_pose: np.ndarray
    crashed: np.ndarray
    on_road: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    source: str  # "recorded:<dir>#<drive>" or "fresh:<scenario>/seed<k>"
    scenario: str
    appearance: str
    seed: int | None = None
    sensors: dict | None = None  # SensorConfig.to_dict() (JSON form) the drive was rendered with
    disturbed: np.ndarray | None = None  # (T,) bool: a disturbance overrode the steering
    range_scan: np.ndarray | None = None  # (T, R) float32 m: the range sensor, where the drive has one
    range_rate: np.ndarray | None = None  # (T, R) float32 m/s
    attrs: dict = field(default_factory=dict)  # the drive's remaining attributes

    @property
    def frames(self) -> int:
        return int(self.speed.shape[0])

    @property
    def num_cameras(self) -> int:
        return int(self.rgb.shape[1])


def _json_form(d: Mapping | None) -> dict | None:
    return None if d is None else json.loads(json.dumps(d))  # tuples -> lists, as stored


def _canonical_sensors(d: Mapping) -> dict:
    """A sensor config as ``SensorConfig`` reads it (fields added later filled in: a config written
    before the range scan existed has ``range`` None), in its stored JSON form."""
    from wmgen.sim.config import SensorConfig

    return _json_form(SensorConfig.from_dict(_json_form(d)).to_dict())


def _from_record(record, source: str, sensors: dict | None) -> RealEpisode:
    a, c, attrs = record.arrays, record.constants, dict(record.attrs)
    return RealEpisode(
        rgb=np.asarray(a["rgb"], np.uint8),
        bev=np.asarray(a["bev"], np.uint8),
        route=np.asarray(a["route"], np.uint8),
        speed=np.asarray(a["speed"], np.float32),
        action=np.asarray(a["action"], np.float32),
        applied_action=np.asarray(a["applied_action"], np.float32),
        ego_motion=np.asarray(a["ego_motion"], np.float32),
        ego_pose=np.asarray(a["ego_pose"], np.float32),
        crashed=np.asarray(a["crashed"], bool),
        on_road=np.asarray(a["on_road"], bool),
        intrinsics=np.asarray(c["intrinsics"], np.float32),
        extrinsics=np.asarray(c["extrinsics"], np.float32),
        source=source,
        scenario=str(attrs.get("scenario", "?")),
        appearance=str(attrs.get("appearance", "?")),
        seed=int(attrs["seed"]) if "seed" in attrs else None,
        sensors=_json_form(sensors),
        disturbed=np.asarray(a["disturbed"], bool) if "disturbed" in a else None,
        range_scan=np.asarray(a["range"], np.float32) if "range" in a else None,
        range_rate=np.asarray(a["range_rate"], np.float32) if "range_rate" in a else None,
        attrs=attrs,
    )


def index_ranges(indices: list[int]) -> str:
    """[0, 1, 2, 5, 6] -> '0..2, 5..6' (the valid drive indices, readable)."""
    out, start = [], None
    for i, v in enumerate(indices):
        if start is None:
            start = v
        if i + 1 == len(indices) or indices[i + 1] != v + 1:
            out.append(str(v) if start == v else f"{start}..{v}")
            start = None
    return ", ".join(out) or "none"


def recorded_drives(data_dir: str | os.PathLike) -> list[dict]:
    """The manifest entries (index, scenario, seed, appearance, frames, ...) of a dataset's
    finished drives, sorted by index, each with its shard ``file`` added."""
    from wmgen.data.manifest import Manifest

    root = Path(data_dir)
    if not root.is_dir():
        raise FileNotFoundError(
            f"{root}: dataset directory does not exist (give a directory written by `wmgen "
            "collect`)"
        )
    try:
        manifest = Manifest.load(root)
    except ValueError as e:  # DatasetError: missing/foreign manifest
        raise WmgenError(str(e)) from None
    drives = [
        {**d, "file": entry["file"]} for entry in manifest.shards.values() for d in entry["drives"]
    ]
    return sorted(drives, key=lambda d: d["index"])


def load_recorded(data_dir: str | os.PathLike, drive_index: int) -> RealEpisode:
    """Drive ``drive_index`` (its index in the collection plan) of a dataset, read whole.

    Raises FileNotFoundError for a missing directory, WmgenError for a directory that is
    not a wmgen dataset or an index that is not among its finished drives (the message
    names the valid range).
    """
    from wmgen.data.format import read_drive
    from wmgen.data.manifest import Manifest

    drives = recorded_drives(data_dir)
    by_index = {int(d["index"]): d for d in drives}
    if int(drive_index) not in by_index:
        raise WmgenError(
            f"{data_dir}: drive {drive_index} is out of range; this dataset holds drives "
            f"{index_ranges(sorted(by_index))} (see `wmgen info {data_dir}`)"
        )
    entry = by_index[int(drive_index)]
    sensors = Manifest.load(data_dir).sensor_config
    try:
        record = read_drive(Path(data_dir) / entry["file"], int(drive_index))
    except (OSError, KeyError) as e:
        raise WmgenError(
            f"{Path(data_dir) / entry['file']}: cannot read drive {drive_index} ({e}); "
            f"check the dataset with `wmgen info {data_dir}`"
        ) from None
    return _from_record(record, f"recorded:{data_dir}#{int(drive_index)}", sensors)


def drive_fresh(
    scenario: str,
    seed: int,
    steps: int,
    sensors,
    appearance: str | None = None,
    disturb: str = "",
    on_frame=None,
) -> RealEpisode:
    """Drive ``scenario`` with seed ``seed`` for ``steps`` frames now (the privileged expert
    drives, the sensors render). ``sensors``: a ``SensorConfig`` or its dict (e.g. a
    checkpoint's ``meta["sensors"]``); ``appearance`` defaults to ``"clear"``; ``disturb``
    is a disturbance spec such as ``"30@50:3"``. The drive ends early on a crash or off-road.
    ``on_frame`` reaches ``wmgen.sim.drive.record_drive`` (a hook at each rendered frame).
    """
    from wmgen.sim.config import SensorConfig
    from wmgen.sim.drive import DriveSpec, record_drive
    from wmgen.sim.scenarios import get_scenario

    get_scenario(scenario)  # ValueError naming the known scenarios
    if isinstance(sensors, Mapping):
        sensors = SensorConfig.from_dict(sensors)
    if not isinstance(sensors, SensorConfig):
        raise TypeError(f"sensors must be a SensorConfig or its dict, got {type(sensors).__name__}")
    spec = DriveSpec(
        scenario=scenario,
        seed=int(seed),
        appearance=appearance or "clear",
        steps=int(steps),
        disturbances=disturb,
    )
    record = record_drive(spec, sensors, on_frame=on_frame)
    return _from_record(record, f"fresh:{scenario}/seed{int(seed)}", sensors.to_dict())


def check_sensors(
    ep: RealEpisode, model_sensors: Mapping | None, what: str = "the checkpoint"
) -> None:
    """Raise WmgenError when the episode was rendered with other sensors than the model's.

    ``model_sensors`` is a checkpoint's ``meta["sensors"]`` (None = unknown, not checked).
    """
    if model_sensors is None or ep.sensors is None:
        return
    want, got = _canonical_sensors(model_sensors), _canonical_sensors(ep.sensors)
    if want.get("range") is None:
        got.pop("range", None)  # a model without the range scan reads the cameras and the BEV only
        want.pop("range", None)
    if want == got:
        return
    diffs = []
    wc, gc = want.get("cameras", []), got.get("cameras", [])
    if len(wc) != len(gc):
        diffs.append(f"{len(gc)} camera(s) vs {len(wc)}")
    for i, (w, g) in enumerate(zip(wc, gc)):
        diffs += [f"camera {i} {k}={g.get(k)} vs {w.get(k)}" for k in w if w.get(k) != g.get(k)]
    wb, gb = want.get("bev", {}), got.get("bev", {})
    diffs += [f"bev {k}={gb.get(k)} vs {wb.get(k)}" for k in wb if wb.get(k) != gb.get(k)]
    if want.get("range") != got.get("range"):
        diffs.append(f"range scan {got.get('range')} vs {want.get('range')}")
    raise WmgenError(
        f"episode {ep.source} was rendered with other sensors than {what} was trained on "
        f"({'; '.join(diffs) or 'configs differ'}); use a dataset collected with the same "
        "--preset as the checkpoint's training data, or a fresh --scenario drive"
    )


def check_model_shapes(ep: RealEpisode, model) -> None:
    """Raise WmgenError when the episode's array shapes do not fit ``model`` (a WorldModel)."""
    cfg = model.cfg
    _, ncam, h, w, _ = ep.rgb.shape
    hb = ep.bev.shape[1]
    if (ncam, h, w, hb) != (cfg.num_cameras, cfg.image_size, cfg.image_size, cfg.bev_size):
        raise WmgenError(
            f"episode {ep.source} has {ncam} camera(s) of {w}x{h} px and a {hb}x{hb} BEV, the "
            "model "
            f"expects {cfg.num_cameras} camera(s) of {cfg.image_size}x{cfg.image_size} px and a "
            f"{cfg.bev_size}x{cfg.bev_size} BEV; use data collected with the checkpoint's --preset"
        )


def model_batch(ep: RealEpisode, start: int = 0, stop: int | None = None) -> ModelBatch:
    """Frames ``start .. stop-1`` of ``ep`` as a ``ModelBatch`` (B = 1, T = stop - start):

    rgb (1, T, NCAM, 3, H, W) float32 [0, 1]; bev (1, T, Hb, Wb) int64; route
    (1, T, 1, Hb, Wb) float32 {0, 1}; speed (1, T, 1); action (1, T, 2) (the expert's
    labels); applied_action (1, T, 2) (what the drive executed: the posterior's a*, which
    differs from the label on pushed or noised frames); ego_motion (1, T, 6); intrinsics (1, NCAM, 3, 3);
    extrinsics (1, NCAM, 4, 4). The ego motion of frame ``start`` stays the recorded one.
    """
    stop = ep.frames if stop is None else int(stop)
    start = int(start)
    if not 0 <= start < stop <= ep.frames:
        raise WmgenError(
            f"frames {start}..{stop - 1} are not inside episode {ep.source} "
            f"(it has {ep.frames} frames: 0..{ep.frames - 1}); lower --start/--frames/--warmup"
        )
    s = slice(start, stop)
    rgb = ep.rgb[s].transpose(0, 1, 4, 2, 3)  # (T, NCAM, H, W, 3) -> (T, NCAM, 3, H, W)
    rgb = np.multiply(rgb, np.float32(1.0 / 255.0), dtype=np.float32, order="C")

    def t(x: np.ndarray, dtype=np.float32) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x, dtype=dtype))[None]

    batch: ModelBatch = {
        "rgb": torch.from_numpy(rgb)[None],
        "bev": t(ep.bev[s], np.int64),  # (1, T, Hb, Wb)
        "route": t(ep.route[s][:, None]),  # (1, T, 1, Hb, Wb)
        "speed": t(ep.speed[s][:, None]),  # (1, T, 1)
        "action": t(ep.action[s]),  # (1, T, 2)
        "applied_action": t(ep.applied_action[s]),  # (1, T, 2)
        "ego_motion": t(ep.ego_motion[s]),  # (1, T, 6)
        "intrinsics": t(ep.intrinsics),  # (1, NCAM, 3, 3)
        "extrinsics": t(ep.extrinsics),  # (1, NCAM, 4, 4)
    }
    if ep.range_scan is not None:  # (1, T, R) each: the range sensor
        batch["range"], batch["range_rate"] = t(ep.range_scan[s]), t(ep.range_rate[s])
    return batch
