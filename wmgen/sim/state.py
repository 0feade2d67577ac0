"""Plain-data snapshots of the driving world, the only thing sensors read.

Sensors never touch highway-env objects: a ``SceneState`` (everything in the
world frame W, see ``wmgen.sim.config``) is built by ``wmgen.sim.world`` from the
simulator, or by hand in tests. ``RoadGeometry`` is static for a drive and is
extracted once per reset.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class RoadGeometry:
    """Road surfaces and markings of one road network, in the world frame W [m].

    surfaces:     list of closed polygons (K, 2), one per lane, the drivable area.
    solid_lines:  list of polylines (K, 2): continuous lane lines and road edges.
    dashes:       (D, 2, 2) array of dashed-marking segments (start, end).
    """

    surfaces: list[np.ndarray] = field(default_factory=list)
    solid_lines: list[np.ndarray] = field(default_factory=list)
    dashes: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))


@dataclass
class SceneState:
    """The world at one instant, as the sensors see it (world frame W).

    ego_pose:  (3,) x, y [m], yaw [rad].
    ego_size:  (2,) length, width [m].
    vehicles:  (N, 5) other vehicles: x, y, yaw, length, width (ego excluded).
    vehicle_ids: (N,) int, stable per drive (used for per-vehicle colours).
    route:     (M, 2) polyline of the path the ego should follow, from near the ego onwards.
    road:      the drive's static road geometry.
    speed:     ego speed [m/s].
    vehicle_velocities: (N, 2) other vehicles' velocities [m/s], or None (range rate reads 0).
    ego_velocity: (2,) the ego's velocity [m/s], or None (taken as zero).
    """

    ego_pose: np.ndarray
    ego_size: np.ndarray
    vehicles: np.ndarray
    vehicle_ids: np.ndarray
    route: np.ndarray
    road: RoadGeometry
    speed: float = 0.0
    vehicle_velocities: np.ndarray | None = None
    ego_velocity: np.ndarray | None = None

    def world_to_ego(self, xy: np.ndarray) -> np.ndarray:
        """World-frame points (..., 2) to the ego frame (x forward, y left)."""
        x, y, yaw = self.ego_pose
        c, s = np.cos(yaw), np.sin(yaw)
        d = np.asarray(xy, dtype=np.float64) - np.array([x, y])
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)
