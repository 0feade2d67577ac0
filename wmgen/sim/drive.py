"""One recorded drive: world + privileged expert + sensors + disturbances.

This is where the simulator, the expert and the sensors meet. ``record_drive``
returns a ``DriveRecord`` whose fields are the ones a dataset shard stores (see
``docs/dev/CONTRACTS.md``); ``wmgen.data`` writes it to disk.

Order of events at frame t: the sensors observe the world, the expert picks its
action (the label), a scheduled disturbance may override the steering, or else
``DriveSpec.action_noise`` perturb both channels (the applied action), and the world
advances to frame t + 1. A drive stops early
after a crash or after leaving the road (the frame of the event is kept).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from wmgen.sim.config import SensorConfig

ARRAY_FIELDS: dict[str, tuple[str, int | None]] = {
    # name: (dtype, number of trailing dims or None for "see shape check")
    "rgb": ("uint8", 4),
    "bev": ("uint8", 2),
    "route": ("uint8", 2),
    "speed": ("float32", 0),
    "action": ("float32", 1),
    "applied_action": ("float32", 1),
    "disturbed": ("bool", 0),
    "ego_motion": ("float32", 1),
    "ego_pose": ("float32", 1),
    "crashed": ("bool", 0),
    "on_road": ("bool", 0),
    "reward": ("float32", 0),
}
"""Per-frame arrays of a drive, leading dimension T (frames)."""

OPTIONAL_FIELDS: dict[str, tuple[str, int | None]] = {
    "range": ("float32", 1),  # (T, beams) [m], when SensorConfig.range is set
    "range_rate": ("float32", 1),  # (T, beams) [m/s]
}
"""Per-frame arrays a drive holds only when its sensor config has the sensor; a drive has all of
them or none (``optional_fields``)."""


def optional_fields(sensors: SensorConfig) -> tuple[str, ...]:
    """The ``OPTIONAL_FIELDS`` a drive recorded with ``sensors`` holds."""
    return tuple(OPTIONAL_FIELDS) if sensors.range is not None else ()


def check_action_noise(value) -> tuple[float, float]:
    """``(σ steering, σ acceleration)``, both in [0, 1] action units, as floats; ValueError otherwise."""
    try:
        noise = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        noise = ()
    if len(noise) != 2 or not all(0.0 <= x <= 1.0 for x in noise):
        raise ValueError(
            f"action_noise must be two standard deviations in [0, 1] (steering, acceleration), got {value!r}"
        )
    return noise


@dataclass(frozen=True)
class DriveSpec:
    """What to drive: everything needed to reproduce a drive exactly."""

    scenario: str
    seed: int
    appearance: str
    steps: int
    disturbances: str = ""  # wmgen.sim.disturbance spec, e.g. "30@50:3,-30@120:3"; "" = none
    # DART-style noise (Laskey et al. 2017): σ of Gaussian noise added to the applied [steering,
    # acceleration] on every frame no disturbance covers, in action units; the label stays the
    # expert's. It gives the data actions that vary independently of the state (what a prior
    # needs to learn what an action does) and the expert's recoveries from the drift it causes.
    action_noise: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"drive steps must be >= 1, got {self.steps}")
        object.__setattr__(self, "action_noise", check_action_noise(self.action_noise))


@dataclass
class DriveRecord:
    """A recorded drive. ``arrays`` follow ``ARRAY_FIELDS`` (plus ``OPTIONAL_FIELDS`` its sensors
    record); ``constants`` are per drive."""

    attrs: dict
    arrays: dict[str, np.ndarray]
    constants: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(self.arrays["speed"].shape[0])


def relative_motion(prev_pose: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """6-DoF pose of ``pose`` in the ego frame of ``prev_pose`` (both W-frame x, y, yaw).

    Returns (dx, dy, dz, droll, dpitch, dyaw); the ground is flat, so dz, roll and
    pitch are zero.
    """
    dx, dy = pose[0] - prev_pose[0], pose[1] - prev_pose[1]
    c, s = math.cos(prev_pose[2]), math.sin(prev_pose[2])
    dyaw = math.atan2(math.sin(pose[2] - prev_pose[2]), math.cos(pose[2] - prev_pose[2]))
    return np.array([c * dx + s * dy, -s * dx + c * dy, 0.0, 0.0, 0.0, dyaw], dtype=np.float32)


def record_drive(spec: DriveSpec, sensors: SensorConfig, on_frame=None) -> DriveRecord:
    """Drive ``spec`` with the privileged expert and record every sensor at 10 Hz.

    ``on_frame(t, world, noise_rng)``, when given, is called after frame t is rendered and
    before its action is applied (where ``wmgen.fidelity`` forks the world); it must not
    step the world or draw from the generator (fork or copy them instead).
    """
    # Heavy imports stay local so that `wmgen --help` and data reading do not import the simulator.
    from wmgen.sim.disturbance import DisturbanceSchedule, parse_disturbances
    from wmgen.sim.expert import PrivilegedExpert
    from wmgen.sim.sensors import SensorSuite
    from wmgen.sim.world import DrivingWorld

    world = DrivingWorld(spec.scenario, spec.seed)
    world.reset()
    expert = PrivilegedExpert(world)
    expert.reset()
    suite = SensorSuite(sensors)
    schedule = DisturbanceSchedule(parse_disturbances(spec.disturbances))
    # Sensor noise has its own stream so that it never changes the traffic.
    noise_rng = np.random.default_rng([spec.seed, 0x5E15])
    action_rng = np.random.default_rng([spec.seed, 0xDA27])
    action_std = np.asarray(spec.action_noise, dtype=np.float32)

    extra = optional_fields(sensors)
    fields = {**ARRAY_FIELDS, **{name: OPTIONAL_FIELDS[name] for name in extra}}
    frames: dict[str, list] = {name: [] for name in fields}
    prev_pose = None
    crashed = off_road = False
    for t in range(spec.steps):
        scene = world.scene_state()
        obs = suite.render(scene, spec.appearance, noise_rng)
        if on_frame is not None:
            on_frame(t, world, noise_rng)
        pose = np.asarray(world.ego_pose, dtype=np.float64)
        label = np.asarray(expert.act(), dtype=np.float32)
        applied, active = schedule.apply(t, label)
        if not active and action_std.any():
            applied = np.clip(applied + action_std * action_rng.standard_normal(2), -1.0, 1.0).astype(np.float32)
        result = world.step(applied)

        frames["rgb"].append(obs["rgb"])
        frames["bev"].append(obs["bev"])
        frames["route"].append(obs["route"])
        for name in extra:
            frames[name].append(obs[name])
        frames["speed"].append(scene.speed)
        frames["action"].append(label)
        frames["applied_action"].append(np.asarray(applied, dtype=np.float32))
        frames["disturbed"].append(active)
        frames["ego_motion"].append(
            np.zeros(6, np.float32) if prev_pose is None else relative_motion(prev_pose, pose)
        )
        frames["ego_pose"].append(pose.astype(np.float32))
        frames["crashed"].append(result.crashed)
        frames["on_road"].append(result.on_road)
        frames["reward"].append(result.reward)
        prev_pose = pose
        crashed |= bool(result.crashed)
        off_road |= not result.on_road
        if result.crashed or not result.on_road or result.terminated:
            break

    arrays = {
        name: np.asarray(values, dtype=fields[name][0]) for name, values in frames.items()
    }
    attrs = {
        "scenario": spec.scenario,
        "seed": int(spec.seed),
        "appearance": spec.appearance,
        "steps": int(arrays["speed"].shape[0]),
        "requested_steps": int(spec.steps),
        "crashed": crashed,
        "off_road": off_road,
        "disturbances": schedule.to_json(),
        "action_noise": json.dumps(list(spec.action_noise)),
        "camera_names": json.dumps([c.name for c in sensors.cameras]),
    }
    constants = {"intrinsics": suite.intrinsics, "extrinsics": suite.extrinsics}
    return DriveRecord(attrs=attrs, arrays=arrays, constants=constants)
