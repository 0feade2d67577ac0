"""The privileged expert: reads the simulator state and drives.

Recipe (pure IDM does not yield at merges and crossings, hence the yield rule of step 2;
``benchmarks/bench_expert.py`` measures the result, ``benchmarks/results/expert.md``):

1. A persistent *shadow* ``IDMVehicle`` is synced to the ego's pose and speed and
   put in the ego's place in ``road.vehicles`` while it decides (so the ego is not
   its own leader). Its decision gives IDM acceleration, lane-following steering
   and MOBIL lane changes along the world's planned route.
2. A yield rule (merge, roundabout, intersection): other vehicles are predicted
   along their own lanes and routes for a few seconds; the ego's path is predicted
   "if I go now" (along its route, accelerating towards its cruise speed). The first
   ego position closer to the other than a conflict radius (smaller for near-parallel
   headings than for crossing ones) at times less than ``time_window_s`` apart becomes
   a virtual stopped car, ``stop_margin_m`` before it, that IDM brakes for.
3. Routes with a destination end in a virtual stopped car at the end of the route.
4. Commands are mapped into ContinuousAction's range, and never ask for reverse
   at standstill (IDM can).

Traffic never yields to the ego in highway-env, except lower-priority cars at the
intersection (its ``RegulatedRoad``), so the ego yields to everyone but followers.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle

from wmgen.sim.world import ACCELERATION_RANGE, STEERING_RANGE_RAD, DrivingWorld


class _ShadowIDM(IDMVehicle):
    """The expert's decision maker; class attributes are its own, never touched by the envs."""

    ACC_MAX = 6.0
    COMFORT_ACC_MAX = 3.0
    COMFORT_ACC_MIN = -5.0
    DISTANCE_WANTED = 5.0 + ControlledVehicle.LENGTH
    TIME_WANTED = 1.5
    DELTA = 4.0
    POLITENESS = 0.0
    LANE_CHANGE_MIN_ACC_GAIN = 0.2
    LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0
    LANE_CHANGE_DELAY = 1.0


class PrivilegedExpert:
    """Drives a ``DrivingWorld``; ``act()`` returns the wmgen action for the current frame.

    horizon_s / dt_s:   prediction horizon and time step of the yield rule [s].
    time_window_s:      two vehicles closer than a conflict radius at times less than this
                        apart are in conflict [s] (a required time gap).
    conflict_radius_m / crossing_radius_m: centre distance that is a conflict for
                        near-parallel / crossing headings [m].
    go_acceleration:    acceleration of the ego's "if I go now" path [m/s²].
    stop_margin_m:      where to stop, before the first conflicting ego position [m].
    max_braking:        deceleration that decides whether the ego can still stop [m/s²].
    commit_speed:       above this speed an ego that can no longer stop before the conflict
                        drives on to clear it rather than stop in the other's path [m/s].
    """

    def __init__(
        self,
        world: DrivingWorld,
        horizon_s: float = 4.0,
        dt_s: float = 0.1,
        time_window_s: float = 1.0,
        conflict_radius_m: float = 3.0,
        crossing_radius_m: float = 5.0,
        go_acceleration: float = 2.0,
        sensing_radius_m: float = 70.0,
        stop_margin_m: float = 3.0,
        max_braking: float = 5.0,
        commit_speed: float = 3.0,
    ) -> None:
        self.world = world
        self.horizon_s = horizon_s
        self.times = np.arange(0.0, horizon_s + 1e-9, dt_s)  # (K,)
        self.window_steps = int(round(time_window_s / dt_s))
        self.conflict_radius_m = conflict_radius_m
        self.crossing_radius_m = crossing_radius_m
        self.go_acceleration = go_acceleration
        self.sensing_radius_m = sensing_radius_m
        self.stop_margin_m = stop_margin_m
        self.max_braking = max_braking
        self.commit_speed = commit_speed
        self._shadow: _ShadowIDM | None = None
        self.last_conflict: dict | None = None  # debugging aid: the conflict braked for

    def reset(self) -> None:
        """Forget the shadow vehicle (call after ``world.reset()``)."""
        self._shadow = None
        self.last_conflict = None

    # ------------------------------------------------------------------ decision
    def act(self) -> np.ndarray:
        """(2,) float32 ``[steering, acceleration]`` in [-1, 1] (wmgen convention)."""
        world, spec = self.world, self.world.spec
        ego, road = world.ego, world.road
        shadow = self._sync_shadow()
        slot = road.vehicles.index(ego)
        road.vehicles[slot] = shadow  # the shadow decides in the ego's place
        try:
            shadow.act()
            steering_rad = float(shadow.action["steering"])
            acc = float(shadow.action["acceleration"])
        finally:
            road.vehicles[slot] = ego

        remaining = world.remaining_route_m()
        if remaining is not None:
            acc = min(acc, self._idm_stop(ego.speed, remaining - 3.0))
        self.last_conflict = None
        if spec.yield_rule:
            acc = min(acc, self._yield_acceleration())

        dt = world.dt
        acc = max(acc, -max(ego.speed, 0.0) / dt)  # brake to a stop, never into reverse
        steer = float(np.clip(-steering_rad / STEERING_RANGE_RAD, -1.0, 1.0))  # + = left in wmgen
        acc_n = float(np.clip(acc / ACCELERATION_RANGE, -1.0, 1.0))
        return np.array([steer, acc_n], dtype=np.float32)

    def _sync_shadow(self) -> _ShadowIDM:
        world, ego = self.world, self.world.ego
        route = [(r[0], r[1], None) for r in world.route]  # ids left to MOBIL / next_lane
        if self._shadow is None:
            self._shadow = _ShadowIDM(
                world.road,
                ego.position.copy(),
                heading=ego.heading,
                speed=ego.speed,
                target_lane_index=ego.lane_index,
                target_speed=world.spec.target_speed,
                route=route,
                enable_lane_change=world.destination is None,
                timer=0.0,
            )
        s = self._shadow
        s.position = ego.position.copy()
        s.heading = ego.heading
        s.speed = ego.speed
        s.lane_index, s.lane = ego.lane_index, ego.lane
        s.route = route
        s.crashed = False
        s.timer += world.dt  # IDMVehicle.step would do this; the shadow is never stepped
        ahead = [r[:2] for r in world.route[:2]]
        if s.target_lane_index[:2] not in ahead:  # drifted onto another road: follow the route again
            s.target_lane_index = world.route[0]
        return s

    # ------------------------------------------------------------------ IDM helpers
    def _idm_stop(self, speed: float, gap: float) -> float:
        """IDM acceleration towards a stopped car ``gap`` metres ahead of the ego's front."""
        p, v = _ShadowIDM, max(speed, 0.0)
        v0 = max(self.world.spec.target_speed, 1.0)
        free = p.COMFORT_ACC_MAX * (1.0 - (v / v0) ** p.DELTA)
        s_star = 2.0 + v * 1.0 + v * v / (2.0 * math.sqrt(-p.COMFORT_ACC_MAX * p.COMFORT_ACC_MIN))
        if gap <= 0.1:
            return -ACCELERATION_RANGE
        return free - p.COMFORT_ACC_MAX * (s_star / gap) ** 2

    # ------------------------------------------------------------------ yield rule
    def _yield_acceleration(self) -> float:
        """IDM acceleration for the first predicted conflict (``+inf`` when there is none)."""
        world, ego = self.world, self.world.ego
        ego_xy, ego_h, ego_s = self._ego_go_path()  # (K, 2), (K,), (K,)
        k = len(self.times)
        lag = np.abs(np.arange(k)[:, None] - np.arange(k)[None, :]) <= self.window_steps  # (K, K)
        stop_s, culprit = math.inf, None
        for v in world.road.vehicles:
            if v is ego or np.linalg.norm(v.position - ego.position) > self.sensing_radius_m:
                continue
            if self._is_follower(ego, v):
                continue
            other, other_h = self._predict(v)  # (K, 2), (K,)
            d = np.linalg.norm(ego_xy[:, None, :] - other[None, :, :], axis=-1)  # (K, K)
            # Side by side (near-parallel paths) two cars need less room than crossing ones.
            parallel = np.abs(np.cos(ego_h[:, None] - other_h[None, :])) > 0.9
            near = d < np.where(parallel, self.conflict_radius_m, self.crossing_radius_m)  # (K, K)
            if not (near & lag).any():  # never there at about the same time: no conflict
                continue
            # Stop before the ego's path first comes near the other's path at all: that
            # entry point stays put while the other approaches (the timed one does not).
            entry = float(ego_s[int(np.nonzero(near.any(axis=1))[0][0])])
            if entry < stop_s:
                stop_s, culprit = entry, v
        if culprit is None:
            return math.inf
        # The entry point is a conflict radius from the other's path; stop the ego's
        # centre stop_margin_m before it so that its front stays clear.
        gap = stop_s - self.stop_margin_m
        self.last_conflict = {"gap_m": gap, "other": culprit}
        v = max(ego.speed, 0.0)
        if v > self.commit_speed and stop_s < v * v / (2.0 * self.max_braking):
            # Committed: it cannot stop before the conflict any more. Brake only for a car
            # in front; otherwise braking would leave it standing in the other's path.
            ahead = np.dot(culprit.position - ego.position, ego.direction) > 0
            return -ACCELERATION_RANGE if ahead else math.inf
        return self._idm_stop(ego.speed, gap)

    @staticmethod
    def _is_follower(ego, v) -> bool:
        """Behind the ego and heading the same way: its own IDM keeps its distance."""
        rel = v.position - ego.position
        aligned = math.cos(v.heading - ego.heading) > 0.5
        return aligned and float(np.dot(rel, ego.direction)) < 0.0

    def _ego_go_path(self) -> tuple[np.ndarray, np.ndarray]:
        """Ego positions along its route if it accelerates now, and their arc lengths."""
        world, ego = self.world, self.world.ego
        v0 = max(ego.speed, 0.0)
        v_max = max(world.spec.target_speed, v0)
        a = self.go_acceleration
        t = self.times
        t_reach = (v_max - v0) / a
        s = np.where(t < t_reach, v0 * t + 0.5 * a * t**2, v0 * t_reach + 0.5 * a * t_reach**2 + v_max * (t - t_reach))
        lanes = world.route_lanes(ahead_m=float(s[-1]) + 5.0)
        return (*_along(lanes, s), s)

    def _predict(self, v) -> tuple[np.ndarray, np.ndarray]:
        """(K, 2) positions and (K,) headings of another vehicle at ``self.times`` (constant speed)."""
        s = max(v.speed, 0.0) * self.times
        if not isinstance(v, ControlledVehicle):
            return v.position[None, :] + s[:, None] * v.direction[None, :], np.full(len(s), v.heading)
        net = self.world.road.network
        index = v.target_lane_index
        lane = net.get_lane(index)
        s0, _ = lane.local_coordinates(v.position)
        lanes = [(lane, float(s0), lane.length)]
        route = list(v.route) if v.route else None
        total = lane.length - s0
        while total < s[-1] + 5.0 and len(lanes) < 16:
            nxt = net.next_lane(index, route=route, position=lane.position(lane.length, 0.0))
            if nxt == index:
                break
            index, lane = nxt, net.get_lane(nxt)
            lanes.append((lane, 0.0, lane.length))
            total += lane.length
        path, heading = _along(lanes, s)
        offset = v.position - lanes[0][0].position(lanes[0][1], 0.0)  # lateral offset, fading out
        return path + offset[None, :] * np.exp(-self.times / 0.6)[:, None], heading


def _along(lanes: list[tuple[object, float, float]], s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (K, 2) and headings (K,) (highway-env frame) at arc lengths ``s`` along lane pieces.

    Beyond the last piece the path continues straight along its final heading.
    """
    out, heading = np.zeros((len(s), 2)), np.zeros(len(s))
    starts = np.cumsum([0.0] + [s1 - s0 for _, s0, s1 in lanes])  # arc length at each piece start
    for i, si in enumerate(s):
        j = min(int(np.searchsorted(starts, si, side="right")) - 1, len(lanes) - 1)
        lane, s0, s1 = lanes[j]
        local = s0 + si - starts[j]
        if local > s1:  # past the end of the known path
            end = lane.position(s1, 0.0)
            h = lane.heading_at(s1)
            out[i] = end + (local - s1) * np.array([math.cos(h), math.sin(h)])
            heading[i] = h
        else:
            out[i] = lane.position(local, 0.0)
            heading[i] = lane.heading_at(local)
    return out, heading
