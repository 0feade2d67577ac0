"""Hand-made scenes shared by the sensor tests (world frame W)."""

from __future__ import annotations

import math

import numpy as np

from wmgen.sim.state import RoadGeometry, SceneState


def straight_road(y_left: float = 2.0, y_right: float = -6.0, x0: float = -500.0, x1: float = 500.0) -> RoadGeometry:
    """Two lanes along +x: surfaces y in [y_right, y_left], a dashed centre line at y=-2, solid edges."""
    mid = -2.0
    surfaces = [
        np.array([[x0, y_left], [x1, y_left], [x1, mid], [x0, mid]]),
        np.array([[x0, mid], [x1, mid], [x1, y_right], [x0, y_right]]),
    ]
    solid = [np.array([[x0, y_left], [x1, y_left]]), np.array([[x0, y_right], [x1, y_right]])]
    starts = np.arange(x0, x1, 4.33)
    dashes = np.stack([np.stack([starts, np.full_like(starts, mid)], 1),
                       np.stack([starts + 3.0, np.full_like(starts, mid)], 1)], axis=1)  # (D, 2, 2)
    return RoadGeometry(surfaces=surfaces, solid_lines=solid, dashes=dashes)


def scene(ego=(0.0, 0.0, 0.0), vehicles_ego=(), ids=None, road=None, route=None) -> SceneState:
    """A scene whose other vehicles are given in the ego frame as (x, y, yaw, length, width)."""
    ex, ey, eyaw = ego
    c, s = math.cos(eyaw), math.sin(eyaw)
    veh = np.array(vehicles_ego, dtype=np.float64).reshape(-1, 5)
    world = veh.copy()
    world[:, 0] = ex + c * veh[:, 0] - s * veh[:, 1]
    world[:, 1] = ey + s * veh[:, 0] + c * veh[:, 1]
    world[:, 2] = veh[:, 2] + eyaw
    return SceneState(
        ego_pose=np.array(ego, dtype=np.float64),
        ego_size=np.array([5.0, 2.0]),
        vehicles=world,
        vehicle_ids=np.arange(len(veh)) if ids is None else np.asarray(ids),
        route=np.zeros((0, 2)) if route is None else np.asarray(route, dtype=np.float64),
        road=road if road is not None else straight_road(),
    )
