"""The driving world: one highway-env scenario behind a small, frame-correct API.

``DrivingWorld`` is the only place (with ``wmgen.sim.expert``) that touches
highway-env objects. Everything it returns is in the world frame W of
``wmgen.sim.config`` (highway-env's ground plane with y flipped, so left is +y
and yaw is counter-clockwise), and actions follow the wmgen convention of
``docs/dev/CONTRACTS.md``: ``[steering, acceleration]`` in [-1, 1], steering
positive = left. This module is the single place converting them into
highway-env's ``ContinuousAction`` order ``[acceleration, steering]`` with
steering positive = right.

The ego of a ``ContinuousAction`` env has no route of its own, so the world plans
one: the current lane plus the shortest path in the road network to the
scenario's destination (or, without a destination, the current lane continued
ahead). The route is updated after every step as the ego advances.
"""

from __future__ import annotations

import copy
import importlib
import math
from dataclasses import dataclass, field

import numpy as np

import highway_env  # noqa: F401  (registers the environments with gymnasium)
import gymnasium as gym
from highway_env.road.lane import StraightLane
from highway_env.vehicle.behavior import IDMVehicle

from wmgen.sim.scenarios import ScenarioSpec, get_scenario
from wmgen.sim.state import RoadGeometry, SceneState

STEERING_RANGE_RAD = math.pi / 4  # ContinuousAction's steering at |action| = 1
ACCELERATION_RANGE = 5.0  # ContinuousAction's acceleration at |action| = 1 [m/s²]
_ROUTE_STEP_M = 1.0  # spacing of route polyline points [m]
_ROUTE_GAP_M = 8.0  # a road starting farther than this from the previous road's end is no continuation
_ROUTE_SNAP_M = 4.0  # farther than this from every route lane ahead: the ego is off its route, replan


class IntersectionTrafficVehicle(IDMVehicle):
    """Traffic of the intersection scenario.

    highway-env's intersection tunes its traffic by assigning class attributes on
    the configured vehicle type (``DISTANCE_WANTED``, ``COMFORT_ACC_*``). Giving it
    this subclass keeps that tuning away from ``IDMVehicle`` itself, which every
    other scenario (and the expert) uses.
    """


def _scalar_action_rewards(base: type):
    """A ``_rewards`` that hands the base env a scalar action.

    merge and roundabout compute ``action in [0, 2]`` (a lane-change term for the
    discrete meta-actions), which raises on a ContinuousAction ndarray. ``1`` is the
    meta-action IDLE: the lane-change term is simply 0.
    """

    def _rewards(self, action):
        return base._rewards(self, 1)

    return _rewards


def _env_class(env_id: str) -> type:
    """The highway-env class registered as ``env_id``, patched where its reward needs it."""
    entry = gym.spec(env_id).entry_point
    module_name, class_name = entry.split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    from highway_env.envs.merge_env import MergeEnv
    from highway_env.envs.roundabout_env import RoundaboutEnv

    if issubclass(cls, (MergeEnv, RoundaboutEnv)):
        cls = type(f"Wmgen{cls.__name__}", (cls,), {"_rewards": _scalar_action_rewards(cls)})
    return cls


@dataclass
class StepResult:
    """What one 0.1 s step did.

    terminated is highway-env's own terminal flag (a crash, or the scenario's end such
    as arriving at the intersection exit); stepping on after it is allowed.
    """

    crashed: bool
    on_road: bool
    reward: float
    rewards: dict = field(default_factory=dict)
    speed: float = 0.0
    terminated: bool = False


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class DrivingWorld:
    """One scenario, one seed: the same seed always replays the same drive.

    Call ``reset()`` before anything else; ``step(action)`` advances 0.1 s.
    """

    def __init__(self, scenario: str, seed: int) -> None:
        self.spec: ScenarioSpec = get_scenario(scenario)
        self.scenario = scenario
        self.seed = int(seed)
        cfg = self.spec.make_config(self.seed)
        self.env_id: str = cfg.pop("env_id")
        self.destination: str | None = cfg.pop("wmgen_destination")
        self.slow_leader: dict | None = cfg.pop("wmgen_slow_leader", None)
        self.config = cfg
        self.env = None
        self._road_geometry: RoadGeometry | None = None
        self._route: list[tuple] = []
        self._vehicle_ids: dict[int, tuple[object, int]] = {}
        self._lane_samples: dict[int, tuple] = {}
        self.steps = 0

    # ------------------------------------------------------------------ lifecycle
    def reset(self) -> None:
        """Start (or restart) the drive of this seed."""
        if self.env is None:
            self.env = _env_class(self.env_id)(config=dict(self.config))
        self.env.reset(seed=self.seed)
        self.steps = 0
        self._road_geometry = None
        self._vehicle_ids = {}
        self._lane_samples = {}
        self._route = self._plan_route(self.ego.lane_index)
        if self.slow_leader is not None:
            self._place_slow_leader(self.slow_leader["gap_m"], self.slow_leader["speed"])

    def _place_slow_leader(self, gap_m: float, speed: float) -> None:
        """A car ``gap_m`` ahead of the ego along its route, at ``speed`` m/s in its lane for good
        (IDM, no lane changes); traffic within 15 m of that spot is removed so nothing overlaps."""
        lane, _, s = self.route_lanes(ahead_m=gap_m)[-1]  # where the route's first gap_m end
        position = lane.position(s, 0.0)
        road = self.road
        road.vehicles = [v for v in road.vehicles
                         if v is self.ego or np.linalg.norm(v.position - position) > 15.0]
        road.vehicles.append(IDMVehicle(road, position, heading=lane.heading_at(s), speed=speed,
                                        target_speed=speed, enable_lane_change=False))

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None

    def fork(self) -> "DrivingWorld":
        """An independent copy of the world at this instant: traffic, route and the simulator's
        random state. Stepping it with the actions this world gets replays this world's future
        exactly; other actions give the future the traffic would have reacted with. The static
        road geometry is shared, not copied."""
        self._require_reset()
        memo = {} if self._road_geometry is None else {id(self._road_geometry): self._road_geometry}
        twin = copy.deepcopy(self, memo)
        # the identity-keyed caches hold copied objects under the originals' ids: re-key them
        twin._vehicle_ids = {id(v): (v, n) for v, n in twin._vehicle_ids.values()}
        twin._lane_samples = {id(entry[0]): entry for entry in twin._lane_samples.values()}
        return twin

    def step(self, action) -> StepResult:
        """Apply a wmgen action ``[steering, acceleration]`` (each in [-1, 1]) for 0.1 s."""
        self._require_reset()
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 2 finite numbers [steering, acceleration], got {action!r}")
        steer, acc = np.clip(a, -1.0, 1.0)
        hw_action = np.array([acc, -steer], dtype=np.float32)  # highway-env: [acc, steer], steer + = right
        _, reward, terminated, _, info = self.env.step(hw_action)
        self.steps += 1
        self._update_route()
        ego = self.ego
        rewards = {k: float(v) for k, v in info.get("rewards", {}).items()}
        return StepResult(
            crashed=bool(ego.crashed),
            on_road=bool(ego.on_road),
            reward=float(reward),
            rewards=rewards,
            speed=float(ego.speed),
            terminated=bool(terminated),
        )

    # ------------------------------------------------------------------ state
    @property
    def ego(self):
        """The highway-env ego vehicle (for ``wmgen.sim.expert`` only)."""
        self._require_reset()
        return self.env.vehicle

    @property
    def road(self):
        """The highway-env road (for ``wmgen.sim.expert`` only)."""
        self._require_reset()
        return self.env.road

    @property
    def time(self) -> float:
        """Seconds since reset."""
        return self.steps / self.config["policy_frequency"]

    @property
    def dt(self) -> float:
        return 1.0 / self.config["policy_frequency"]

    @property
    def ego_pose(self) -> np.ndarray:
        """(3,) W-frame x, y [m], yaw [rad]."""
        ego = self.ego
        return np.array([ego.position[0], -ego.position[1], _wrap(-ego.heading)])

    @property
    def route(self) -> list[tuple]:
        """The planned route: lane indices ``(from, to, id)``; ids after the first may be None."""
        return list(self._route)

    def scene_state(self) -> SceneState:
        """Plain-data snapshot of the world for the sensors (W frame)."""
        ego = self.ego
        others = [v for v in self.road.vehicles if v is not ego]
        others += [o for o in self.road.objects if getattr(o, "solid", False)]
        rows, ids, vel = [], [], []
        for v in others:
            rows.append([v.position[0], -v.position[1], _wrap(-v.heading), v.LENGTH, v.WIDTH])
            ids.append(self._vehicle_id(v))
            vel.append([v.velocity[0], -v.velocity[1]])  # highway-env -> W
        return SceneState(
            ego_pose=self.ego_pose,
            ego_size=np.array([ego.LENGTH, ego.WIDTH], dtype=np.float64),
            vehicles=np.asarray(rows, dtype=np.float64).reshape(-1, 5),
            vehicle_ids=np.asarray(ids, dtype=np.int64),
            route=self.route_polyline(),
            road=self.road_geometry(),
            speed=float(ego.speed),
            vehicle_velocities=np.asarray(vel, dtype=np.float64).reshape(-1, 2),
            ego_velocity=np.array([ego.velocity[0], -ego.velocity[1]], dtype=np.float64),
        )

    def road_geometry(self) -> RoadGeometry:
        """The drive's static road geometry (extracted once per reset)."""
        if self._road_geometry is None:
            from wmgen.sim.geometry import extract_road_geometry  # heavy; only when a sensor needs it

            self._road_geometry = extract_road_geometry(self.road.network)
        return self._road_geometry

    def lane_frame(self) -> tuple[float, float, float]:
        """(lateral offset [m], heading error [rad], lane width [m]) w.r.t. the ego's current lane.

        Offset and heading error are W-frame signed: positive = left of / turned left
        of the lane centre line.
        """
        ego = self.ego
        lane = ego.lane
        s, r = lane.local_coordinates(ego.position)
        heading_error = _wrap(-(ego.heading - lane.heading_at(s)))
        return float(-r), float(heading_error), float(lane.width_at(s))

    def lead_gap_and_ttc(self, corridor_m: float = 2.0, range_m: float = 100.0) -> tuple[float, float]:
        """(bumper gap [m], time to collision [s]) to the nearest vehicle ahead within ±corridor_m
        of the ego's heading line; (inf, inf) if none, ttc inf when not closing in."""
        ego = self.ego
        c, s = math.cos(ego.heading), math.sin(ego.heading)
        v_ego = ego.speed
        best_gap, best_ttc = math.inf, math.inf
        for v in self.road.vehicles:
            if v is ego:
                continue
            dx, dy = v.position[0] - ego.position[0], v.position[1] - ego.position[1]
            x, y = c * dx + s * dy, -s * dx + c * dy  # in the ego's heading frame (highway-env)
            if x <= 0 or x > range_m or abs(y) > corridor_m:
                continue
            gap = x - 0.5 * (ego.LENGTH + v.LENGTH)
            if gap < best_gap:
                closing = v_ego - v.speed * math.cos(v.heading - ego.heading)
                best_gap = max(gap, 0.0)
                best_ttc = best_gap / closing if closing > 1e-3 else math.inf
        return best_gap, best_ttc

    # ------------------------------------------------------------------ route
    def route_polyline(self, ahead_m: float = 60.0) -> np.ndarray:
        """(M, 2) W-frame centre line of the planned lanes, from the ego's projection onwards."""
        parts = [self._lane_points(lane, s0, s1) for lane, s0, s1 in self.route_lanes(ahead_m)]
        xy = np.concatenate(parts, axis=0) if parts else np.zeros((0, 2))
        xy[:, 1] *= -1.0  # highway-env -> W
        return xy

    def route_lanes(self, ahead_m: float = 60.0) -> list[tuple[object, float, float]]:
        """The lanes of the route ahead: ``(lane, s_start, s_end)`` covering ``ahead_m`` metres.

        Without a destination the ego's lane is continued with highway-env's
        ``next_lane``; with one, the route ends at the end of the destination road.
        """
        net = self.road.network
        index = self._route[0]
        lane = net.get_lane(index)
        s0 = float(np.clip(lane.local_coordinates(self.ego.position)[0], 0.0, lane.length))
        out = [(lane, s0, min(lane.length, s0 + ahead_m))]
        remaining = ahead_m - (lane.length - s0)
        planned = list(self._route[1:])
        while remaining > 0 and len(out) < 64:
            end = lane.position(lane.length, 0.0)
            if self.destination is not None:
                if not planned:
                    break
                _from, _to, _ = index
                if planned[0][0] != _to:
                    break
                nxt_to = planned.pop(0)[1]
                nxt_id, _ = net.next_lane_given_next_road(_from, _to, index[2], nxt_to, None, end)
                nxt = (_to, nxt_to, nxt_id)
            else:
                nxt = net.next_lane(index, position=end)
                if nxt == index:
                    break
            index, lane = nxt, net.get_lane(nxt)
            out.append((lane, 0.0, min(lane.length, remaining)))
            remaining -= lane.length
        return out

    def remaining_route_m(self) -> float | None:
        """Distance from the ego to the end of its route [m], or None for endless routes."""
        if self.destination is None:
            return None
        lanes = self.route_lanes(ahead_m=1e4)
        return float(sum(s1 - s0 for _, s0, s1 in lanes))

    def _plan_route(self, lane_index) -> list[tuple]:
        if self.destination is None or lane_index[1] == self.destination:
            return [lane_index]
        net = self.road.network
        path = net.shortest_path(lane_index[1], self.destination)
        route = [lane_index] + [(path[i], path[i + 1], None) for i in range(len(path) - 1)]
        # Only drivable paths: each road must start where the previous one ends. (The
        # intersection's exit and entry roads share a node, which would route a U-turn.)
        for prev, nxt in zip(route, route[1:]):
            end = net.get_lane((*prev[:2], 0)).position(net.get_lane((*prev[:2], 0)).length, 0.0)
            starts = [lane.position(0.0, 0.0) for lane in net.graph[nxt[0]][nxt[1]]]
            if min(np.linalg.norm(p - end) for p in starts) > _ROUTE_GAP_M:
                return [lane_index]
        return route

    def _update_route(self) -> None:
        """Advance the route to the ego's lane; replan if the ego left it."""
        net = self.road.network
        ego = self.ego
        current = ego.lane_index
        for i, planned in enumerate(self._route[:3]):
            if planned[:2] == current[:2]:
                self._route = [current] + self._route[i + 1 :]
                return
        # The closest lane is not on the route (e.g. overlapping lanes in a junction):
        # stay on the route while the ego is near one of its next lanes.
        for i, planned in enumerate(self._route[:2]):
            ids = range(len(net.graph[planned[0]][planned[1]]))
            dist, lane_id = min((net.get_lane((*planned[:2], k)).distance(ego.position), k) for k in ids)
            if dist < _ROUTE_SNAP_M:
                self._route = [(*planned[:2], lane_id)] + self._route[i + 1 :]
                return
        self._route = self._plan_route(current)

    # ------------------------------------------------------------------ helpers
    def _lane_points(self, lane, s0: float, s1: float) -> np.ndarray:
        """(K, 2) highway-env-frame centre-line points of ``lane`` from s0 to s1, ~1 m apart.

        Each lane is sampled once per drive (lanes are static) and sliced per call; only
        the two end points are computed anew, so the route costs microseconds per frame.
        """
        if s1 <= s0 or isinstance(lane, StraightLane):  # a straight lane is exact with its ends
            return np.asarray([lane.position(s0, 0.0), lane.position(max(s0, s1), 0.0)], dtype=np.float64)
        key = id(lane)
        if key not in self._lane_samples:
            ss = np.linspace(0.0, lane.length, max(2, int(math.ceil(lane.length / _ROUTE_STEP_M)) + 1))
            self._lane_samples[key] = (lane, ss, np.array([lane.position(v, 0.0) for v in ss]))
        _, ss, pts = self._lane_samples[key]
        if s1 <= s0:
            return np.asarray([lane.position(s0, 0.0)], dtype=np.float64)
        inner = (ss > s0) & (ss < s1)
        return np.concatenate([[lane.position(s0, 0.0)], pts[inner], [lane.position(s1, 0.0)]])

    def _vehicle_id(self, v) -> int:
        key = id(v)
        if key not in self._vehicle_ids:  # keep a reference so that id() is never reused
            self._vehicle_ids[key] = (v, len(self._vehicle_ids) + 1)
        return self._vehicle_ids[key][1]

    def _require_reset(self) -> None:
        if self.env is None:
            raise RuntimeError("DrivingWorld: call reset() first")
