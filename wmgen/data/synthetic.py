"""Synthetic drives: a fast stand-in for ``wmgen.sim.drive.record_drive``.

Random but valid ``DriveRecord``s (every field, dtype, shape and value range of
``docs/dev/CONTRACTS.md``), deterministic in the seed, for testing and benchmarking
the data layer without the simulator: ``collect(cfg, drive_fn=synthetic_drive)``.
"""

from __future__ import annotations

import json

import numpy as np

from wmgen.sim.config import SensorConfig
from wmgen.sim.drive import DriveRecord, DriveSpec


def _images(rng: np.random.Generator, shape: tuple[int, int, int, int]) -> np.ndarray:
    """Smooth colour gradients plus a little noise: compressible, like rendered frames."""
    t, ncam, h, w = shape
    ramp = np.linspace(0.0, 1.0, h * w).reshape(1, 1, h, w, 1)
    base = rng.uniform(0, 200, (1, ncam, 1, 1, 3)) + 50 * ramp + rng.uniform(0, 5, (t, 1, 1, 1, 1))
    return (base + rng.integers(0, 4, (t, ncam, h, w, 3))).clip(0, 255).astype(np.uint8)


def synthetic_drive(spec: DriveSpec, sensors: SensorConfig) -> DriveRecord:
    """A stand-in for ``record_drive``: random but valid drives, deterministic in the seed.

    For tests and for benchmarking the data layer without the simulator. Every fifth
    seed (seed % 5 == 4) "crashes" at half its steps, so lengths and crash flags vary.
    """
    rng = np.random.default_rng(spec.seed)
    crashed = spec.seed % 5 == 4
    t = max(1, spec.steps // 2) if crashed else spec.steps
    cam, b, ncam = sensors.cameras[0], sensors.bev.size, len(sensors.cameras)
    flags = np.zeros(t, bool)
    arrays = {
        "rgb": _images(rng, (t, ncam, cam.height, cam.width)),
        "bev": rng.integers(0, 5, (t, b, b), dtype=np.uint8),
        "route": rng.integers(0, 2, (t, b, b), dtype=np.uint8),
        "speed": rng.uniform(0, 30, t).astype(np.float32),
        "action": rng.uniform(-1, 1, (t, 2)).astype(np.float32),
        "applied_action": rng.uniform(-1, 1, (t, 2)).astype(np.float32),
        "disturbed": flags,
        "ego_motion": rng.normal(0, 0.1, (t, 6)).astype(np.float32),
        "ego_pose": rng.normal(0, 10, (t, 3)).astype(np.float32),
        "crashed": np.r_[flags[:-1], crashed],
        "on_road": ~flags,
        "reward": rng.uniform(0, 1, t).astype(np.float32),
    }
    arrays["ego_motion"][0] = 0.0
    if sensors.range is not None:  # drawn last, so the other arrays keep their values
        arrays["range"] = rng.uniform(0, sensors.range.max_range_m, (t, sensors.range.beams)).astype(np.float32)
        arrays["range_rate"] = rng.normal(0, 5, (t, sensors.range.beams)).astype(np.float32)
    attrs = {
        "scenario": spec.scenario,
        "seed": int(spec.seed),
        "appearance": spec.appearance,
        "steps": t,
        "requested_steps": int(spec.steps),
        "crashed": bool(crashed),
        "off_road": False,
        "disturbances": "[]",
        "camera_names": json.dumps([c.name for c in sensors.cameras]),
    }
    constants = {
        "intrinsics": np.stack([c.intrinsics() for c in sensors.cameras]).astype(np.float32),
        "extrinsics": np.stack([c.extrinsics() for c in sensors.cameras]).astype(np.float32),
    }
    return DriveRecord(attrs=attrs, arrays=arrays, constants=constants)
