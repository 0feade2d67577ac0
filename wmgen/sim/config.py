"""Sensor configuration: cameras, BEV rasters, and the frames every sensor uses.

Frames (stated once, used everywhere in wmgen):

* **World frame W** — highway-env's ground plane with its y axis flipped:
  ``x_W = x_hw``, ``y_W = -y_hw``, ``z_W`` up, ``yaw_W = -heading_hw``. This is a
  proper right-handed frame (highway-env's own (x, y, heading) is right-handed only
  with z pointing down), so traffic keeps to the right and left is +y.
* **Ego frame E** — origin at the ego's centre on the ground, x forward, y left,
  z up (ISO 8855 / ROS REP-103).
* **Camera frame C** — OpenCV: x right, y down, z along the optical axis.
  ``CameraConfig.extrinsics()`` is the 4×4 camera-to-ego transform ``T_E_C``.
* **Range scan** — planar, in the ego frame's ground plane; beam i points at the bearing
  ``2π·i / beams``, counter-clockwise from ego-forward (beam 0 ahead, beam beams/4 left).

Units: metres, radians inside the code, degrees only in config fields whose
name ends in ``_deg``.
"""

from __future__ import annotations

import math
import numbers
import operator
from dataclasses import dataclass, field

import numpy as np

BEV_CLASSES: tuple[str, ...] = ("off_road", "road", "lane_marking", "vehicle", "ego")
"""Semantic classes of the BEV raster, in label order (uint8 values 0..4)."""

# The camera axes expressed in the ego frame, before the mount's own rotation:
# camera z (optical axis) = ego x (forward), camera x = ego -y (right), camera y = ego -z (down).
_R_EGO_FROM_CAM_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix R = Rz(yaw) @ Ry(pitch) @ Rx(roll), angles in radians.

    In the ego frame (x forward, y left, z up) a positive pitch tilts the x axis
    down and a positive yaw turns it left.
    """
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class CameraConfig:
    """A pinhole camera rigidly mounted on the ego vehicle."""

    name: str = "front"
    width: int = 64  # pixels
    height: int = 64  # pixels
    fov_deg: float = 90.0  # horizontal field of view; fx = fy (square pixels)
    position: tuple[float, float, float] = (0.5, 0.0, 1.6)  # mount point in the ego frame [m]
    rotation_deg: tuple[float, float, float] = (0.0, 8.0, 0.0)  # roll, pitch (+ = down), yaw (+ = left)
    max_distance: float = 150.0  # beyond this the ground fades into the horizon colour [m]

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ValueError(f"camera {self.name!r}: width/height must be >= 8, got {self.width}x{self.height}")
        if not 10.0 <= self.fov_deg <= 170.0:
            raise ValueError(f"camera {self.name!r}: fov_deg must be in [10, 170], got {self.fov_deg}")

    def intrinsics(self) -> np.ndarray:
        """3×3 pinhole matrix K; pixel centres sit at integer + 0.5 coordinates."""
        f = 0.5 * self.width / math.tan(math.radians(self.fov_deg) / 2.0)
        return np.array(
            [[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]]
        )

    def extrinsics(self) -> np.ndarray:
        """4×4 camera-to-ego transform T_E_C (maps camera-frame points into the ego frame)."""
        roll, pitch, yaw = (math.radians(a) for a in self.rotation_deg)
        t = np.eye(4)
        t[:3, :3] = rotation_rpy(roll, pitch, yaw) @ _R_EGO_FROM_CAM_BASE
        t[:3, 3] = self.position
        return t


@dataclass(frozen=True)
class BEVConfig:
    """An ego-centred, heading-aligned raster: up in the image is ego-forward, right is ego-right."""

    size: int = 64  # pixels, square
    resolution: float = 0.5  # metres per pixel
    ego_row: float = 0.75  # row of the ego centre as a fraction of the height from the top

    def __post_init__(self) -> None:
        if self.size < 8:
            raise ValueError(f"bev.size must be >= 8, got {self.size}")
        if self.resolution <= 0:
            raise ValueError(f"bev.resolution must be > 0 m/px, got {self.resolution}")
        if not 0.0 < self.ego_row < 1.0:
            raise ValueError(f"bev.ego_row must be in (0, 1), got {self.ego_row}")

    @property
    def extent_m(self) -> float:
        return self.size * self.resolution

    def ego_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """Ego-frame points (..., 2) [m] to continuous (col, row) pixel coordinates (..., 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        col = self.size / 2.0 - xy[..., 1] / self.resolution
        row = self.ego_row * self.size - xy[..., 0] / self.resolution
        return np.stack([col, row], axis=-1)


@dataclass(frozen=True)
class RangeSensorConfig:
    """A 360° lidar-like range scan with radar-like range rate, from the vehicles' boxes.

    The scan is planar: rays start at the ego's centre and run in the ground plane, so
    ``height_m`` only documents where such a sensor would sit. Noise model: every return's
    range gains N(0, ``range_noise_m``²), clipped to [0, max_range_m]; each beam independently
    returns nothing with probability ``dropout``. See ``wmgen.sim.range_sensor``.
    """

    beams: int = 360  # evenly spaced over 360°
    # no return reads this [m]; 125 m returns the leader on 97 % of the highway expert's braking
    # frames, 100 m on 78 % (its rear bumper is beyond 100 m on the rest; research/expert_lookahead.py)
    max_range_m: float = 125.0
    range_noise_m: float = 0.1  # Gaussian σ of each return's range [m]
    dropout: float = 0.02  # probability that a beam returns nothing
    height_m: float = 0.8  # mount height above the ground [m]; documented only

    def __post_init__(self) -> None:
        try:  # canonical types, so that to_dict() of equal configs is equal JSON
            object.__setattr__(self, "beams", operator.index(self.beams))
        except TypeError:
            raise ValueError(f"range.beams must be an integer number of beams (e.g. 360), got {self.beams!r}") from None
        for name in ("max_range_m", "range_noise_m", "dropout", "height_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"range.{name} must be a number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if not 4 <= self.beams <= 4096:
            raise ValueError(f"range.beams must be in [4, 4096] (e.g. 360 for 1° steps), got {self.beams}")
        if not 0.0 < self.max_range_m <= 1000.0:
            raise ValueError(f"range.max_range_m must be in (0, 1000] m (e.g. 100), got {self.max_range_m}")
        if not 0.0 <= self.range_noise_m < self.max_range_m:
            raise ValueError(
                f"range.range_noise_m must be >= 0 m and below max_range_m (e.g. 0.1), got {self.range_noise_m}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"range.dropout must be a probability in [0, 1) (e.g. 0.02), got {self.dropout}")
        if not 0.0 <= self.height_m <= 10.0:
            raise ValueError(f"range.height_m must be in [0, 10] m (e.g. 0.8), got {self.height_m}")


@dataclass(frozen=True)
class SensorConfig:
    """Every sensor of a drive. The route raster shares the BEV's geometry; ``range`` is the
    optional range scan (None: none recorded)."""

    cameras: tuple[CameraConfig, ...] = field(default_factory=lambda: (CameraConfig(),))
    bev: BEVConfig = field(default_factory=BEVConfig)
    range: RangeSensorConfig | None = None

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ValueError("sensors.cameras: at least one camera is required")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"sensors.cameras: names must be unique, got {names}")
        sizes = {(c.width, c.height) for c in self.cameras}
        if len(sizes) != 1:
            raise ValueError(f"sensors.cameras: all cameras must share one resolution, got {sorted(sizes)}")
        if self.range is not None and not isinstance(self.range, RangeSensorConfig):
            raise ValueError(
                f"sensors.range must be a RangeSensorConfig or None, got {type(self.range).__name__}; "
                "build it with RangeSensorConfig(**fields)"
            )

    def to_dict(self) -> dict:
        return {
            "cameras": [c.__dict__.copy() for c in self.cameras],
            "bev": self.bev.__dict__.copy(),
            "range": None if self.range is None else self.range.__dict__.copy(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "SensorConfig":
        """Inverse of ``to_dict``; a dict without ``"range"`` (written before the scan existed) has none."""
        cams = tuple(
            CameraConfig(**{**c, "position": tuple(c["position"]), "rotation_deg": tuple(c["rotation_deg"])})
            for c in d["cameras"]
        )
        scan = d.get("range")
        return cls(cameras=cams, bev=BEVConfig(**d["bev"]), range=None if scan is None else RangeSensorConfig(**scan))


SENSOR_PRESETS: dict[str, SensorConfig] = {
    # tests: seconds on a CPU
    "tiny": SensorConfig(
        cameras=(CameraConfig(width=32, height=32),), bev=BEVConfig(size=32, resolution=1.0),
        range=RangeSensorConfig(beams=64, max_range_m=48.0),
    ),
    # CPU training in under an hour. The expert's highway leader is beyond the 24 m BEV on every
    # braking frame; the 100 m scan returns it on 78 % of them (the rest: beyond 100 m; docs/sensors.md)
    "small": SensorConfig(
        cameras=(CameraConfig(width=64, height=64),), bev=BEVConfig(size=64, resolution=0.5),
        range=RangeSensorConfig(),
    ),
    # ``small`` that sees the car the expert brakes for (docs/results.md, "Why"). On the
    # highway that car is a median 57 m ahead (quartiles 53-67 m; research/expert_lookahead.py):
    # 1 px wide in the 90° camera and beyond the small BEV's 24 m. A second, 30° camera pitched
    # to the horizon draws it 4 px wide, and a BEV at 1.25 m/px with the ego low in it reaches
    # 70 m ahead (10 m behind, 40 m either side), so the decoder's loss covers it.
    "small-far": SensorConfig(
        cameras=(
            CameraConfig(name="front", width=64, height=64),
            CameraConfig(name="tele", width=64, height=64, fov_deg=30.0, rotation_deg=(0.0, 3.0, 0.0)),
        ),
        bev=BEVConfig(size=64, resolution=1.25, ego_row=0.875),
        range=RangeSensorConfig(),
    ),
    # the paper's scale: 192×192 BEV at 0.2 m/px; 224×224 camera for a patch-14 DINOv2
    "paper": SensorConfig(
        cameras=(CameraConfig(width=224, height=224),), bev=BEVConfig(size=192, resolution=0.2),
        range=RangeSensorConfig(),
    ),
}
