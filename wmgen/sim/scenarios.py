"""The driving scenarios wmgen knows: which highway-env environment, which road, which route.

Each ``ScenarioSpec`` turns a seed into a highway-env config with the road
layout and the traffic randomised (the same seed always gives the same config).
Every config uses ``ContinuousAction`` at 10 Hz (``simulation_frequency =
policy_frequency = 10``) and an effectively unlimited duration: wmgen decides
how long a drive lasts.

``in_training`` follows the product rule: a scenario whose privileged expert
crashes in more than 5 % of drives stays out of the training data until fixed.
The numbers quoted in the descriptions come from ``benchmarks/bench_expert.py``
(20 drives x 30 s, seeds 1000+, see ``benchmarks/results/expert.md``; the held-out traffic's in
``benchmarks/results/expert-heldout-traffic/expert.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

FREQUENCY_HZ = 10
"""Simulation and policy frequency of every scenario [Hz]."""

_LONG_DURATION_S = 100_000  # wmgen controls the drive length, never highway-env


def _base_config() -> dict:
    """Config keys shared by all scenarios."""
    return {
        "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True},
        "observation": {"type": "Kinematics"},  # cheapest; wmgen renders its own sensors
        "simulation_frequency": FREQUENCY_HZ,
        "policy_frequency": FREQUENCY_HZ,
        "duration": _LONG_DURATION_S,
        "offroad_terminal": False,
        "show_trajectories": False,
        "render_agent": False,
        # Traffic's IDM also sees cars on the next/previous lane segment (highway-env >= 1.12),
        # so it brakes for an ego standing just past a segment boundary (roundabout, junctions).
        "neighbour_vehicles_connected_lanes": True,
    }


@dataclass(frozen=True)
class ScenarioSpec:
    """One scenario: a highway-env environment plus how wmgen randomises and drives it.

    name:        registry key (``SCENARIOS[name]``).
    env_id:      default highway-env environment id; ``make_config`` may pick another
                 (racetrack chooses among three tracks) and says so under ``"env_id"``.
    description: one paragraph, including the expert's measured crash rate.
    route:       what "the route" (the path the ego should follow) is in this scenario.
    in_training: whether drives of this scenario go into the training data.
    destination: road-network node the ego's route leads to, or None to follow the
                 current lane ahead forever (the per-seed value is in the config
                 under ``"wmgen_destination"``).
    target_speed: cruise speed of the expert [m/s] (lane speed limits still apply).
    yield_rule:  whether the expert predicts crossing/merging traffic and yields to it.
    make_config_fn: seed -> highway-env config dict (see ``make_config``).
    """

    name: str
    env_id: str
    description: str
    route: str
    in_training: bool
    target_speed: float
    yield_rule: bool
    make_config_fn: Callable[[np.random.Generator], dict]
    destination: str | None = None

    def make_config(self, seed: int) -> dict:
        """The highway-env config for ``seed`` (deterministic).

        Besides highway-env's own keys it holds ``"env_id"`` (the environment to make),
        ``"wmgen_destination"`` (route destination node or None) and ``"wmgen_slow_leader"``
        (None, or ``{"gap_m", "speed"}``: a car placed that far ahead on the ego's route, driving
        that slowly in its lane); ``DrivingWorld`` removes them before handing the config to
        highway-env.
        """
        rng = np.random.default_rng([seed, 0x5CE7A])  # independent of highway-env's own RNG
        cfg = _base_config()
        cfg.update({"env_id": self.env_id, "wmgen_destination": self.destination, "wmgen_slow_leader": None})
        cfg.update(self.make_config_fn(rng))
        return cfg


def _motorway(lanes: int, cars: int, density: float) -> dict:
    return {"lanes_count": lanes, "vehicles_count": cars, "vehicles_density": density,
            "initial_lane_id": None, "ego_spacing": 2}


def _highway(rng: np.random.Generator) -> dict:
    # 3-5 lanes, 20-40 cars (the draws in this order: the same configs for the same seeds)
    return _motorway(int(rng.integers(3, 6)), int(rng.integers(20, 41)), float(rng.uniform(0.8, 1.5)))


def _merge(rng: np.random.Generator) -> dict:
    return {
        "lanes_count": int(rng.integers(2, 4)),  # 2..3 highway lanes + the ramp
        "vehicles_count": int(rng.integers(3, 9)),
        "before_merge_length": float(rng.uniform(100.0, 200.0)),
        "converge_merge_length": float(rng.uniform(60.0, 100.0)),
        "parallel_merge_length": float(rng.uniform(60.0, 120.0)),
        # Long enough that a 60 s drive at 30 m/s never reaches the end of the road.
        "after_merge_length": 2500.0,
    }


_ROUNDABOUT_EXITS = ("exr", "nxr", "wxr")  # east (right turn), north (straight), west (left turn)


def _roundabout(rng: np.random.Generator) -> dict:
    return {
        "roundabout_radius": float(rng.uniform(16.0, 30.0)),
        "roundabout_lanes": int(rng.integers(1, 3)),  # 1..2
        "vehicles_count": int(rng.integers(3, 8)),
        "wmgen_destination": str(rng.choice(_ROUNDABOUT_EXITS)),
    }


_RACETRACKS = ("racetrack-v0", "racetrack-large-v0", "racetrack-oval-v0")


def _racetrack(rng: np.random.Generator) -> dict:
    env_id = str(rng.choice(_RACETRACKS))
    cfg = {
        "env_id": env_id,
        "other_vehicles": int(rng.integers(1, 6)),
        "terminate_off_road": False,
        "speed_limit": 10.0,
    }
    if env_id == "racetrack-oval-v0":
        cfg.update({"length": float(rng.uniform(100.0, 200.0)), "no_lanes": int(rng.integers(2, 4))})
    return cfg


def _highway_dense(rng: np.random.Generator) -> dict:
    # about twice the training highway's traffic: 50-60 cars at density 2-2.5 on 3-4 lanes
    return _motorway(int(rng.integers(3, 5)), int(rng.integers(50, 61)), float(rng.uniform(2.0, 2.5)))


def _racetrack_slow(rng: np.random.Generator) -> dict:
    # the two-lane circuit with a car 25-40 m ahead in the ego's lane at 3-5 m/s that never changes
    # lane: the ego must brake behind it or overtake; training's slow cars drive 6-9 m/s
    return {
        "env_id": "racetrack-v0",
        "other_vehicles": int(rng.integers(1, 4)),
        "terminate_off_road": False,
        "speed_limit": 10.0,
        "wmgen_slow_leader": {"gap_m": float(rng.uniform(25.0, 40.0)), "speed": float(rng.uniform(3.0, 5.0))},
    }


def _intersection(rng: np.random.Generator) -> dict:
    return {
        "wmgen_destination": f"o{int(rng.integers(1, 4))}",  # o1 right, o2 straight, o3 left
        "initial_vehicle_count": int(rng.integers(4, 9)),
        # Traffic here never yields to a lower-priority ego; thinner traffic keeps gaps acceptable.
        "spawn_probability": float(rng.uniform(0.2, 0.4)),
        # A wmgen subclass, so that highway-env's class-level tuning of the intersection
        # traffic (IDMVehicle.DISTANCE_WANTED = 7, ...) does not leak into other scenarios.
        "other_vehicles_type": "wmgen.sim.world.IntersectionTrafficVehicle",
    }


SCENARIOS: dict[str, ScenarioSpec] = {
    "highway": ScenarioSpec(
        name="highway",
        env_id="highway-v0",
        description=(
            "A straight multi-lane motorway (3-5 lanes, 20-40 IDM/MOBIL cars at a random density). "
            "The expert cruises at up to 25 m/s and overtakes with MOBIL. "
            "Expert benchmark: 0/20 crashes, 0/20 off-road, 21.7 m/s. In the training set."
        ),
        route="The lane the ego is in, continued straight ahead (no destination).",
        in_training=True,
        target_speed=25.0,
        yield_rule=False,
        make_config_fn=_highway,
    ),
    "merge": ScenarioSpec(
        name="merge",
        env_id="merge-generic-v0",
        description=(
            "A 2-3 lane motorway with an on-ramp of random length; ramp traffic merges into the "
            "rightmost lane the ego starts in. The expert yields to merging cars. "
            "Expert benchmark: 0/20 crashes, 0/20 off-road. In the training set."
        ),
        route="The lane the ego is in, continued along the motorway past the merge (no destination).",
        in_training=True,
        target_speed=25.0,
        yield_rule=True,
        make_config_fn=_merge,
    ),
    "roundabout": ScenarioSpec(
        name="roundabout",
        env_id="roundabout-generic-v0",
        description=(
            "A roundabout of random radius (16-30 m) with 1-2 circulating lanes and 3-7 cars; the ego "
            "enters from the south and leaves at a random exit. The expert yields to circulating and "
            "entering traffic and stops at the end of the exit road. "
            "Expert benchmark: 0/20 crashes, 0/20 off-road. In the training set."
        ),
        route=(
            "From the ego's lane through the roundabout to the seed's exit (east, north or west), "
            "ending at the end of that exit road (shortest path in the road network)."
        ),
        in_training=True,
        target_speed=10.0,
        yield_rule=True,
        make_config_fn=_roundabout,
        destination="nxr",  # per-seed choice overrides this
    ),
    "racetrack": ScenarioSpec(
        name="racetrack",
        env_id="racetrack-v0",
        description=(
            "A closed circuit with curves: one of highway-env's racetrack, large racetrack or oval "
            "(random length and 2-3 lanes), with 1-5 slow IDM cars. Speed limit 10 m/s. "
            "Expert benchmark: 0/20 crashes, 0/20 off-road. In the training set."
        ),
        route="The lane the ego is in, continued around the circuit (no destination).",
        in_training=True,
        target_speed=10.0,
        yield_rule=False,
        make_config_fn=_racetrack,
    ),
    "intersection": ScenarioSpec(
        name="intersection",
        env_id="intersection-v0",
        description=(
            "A four-way unsignalled crossing; the ego comes from the south on the minor road and turns "
            "right, goes straight or turns left (random per seed). Higher-priority traffic never yields "
            "to the ego; the expert predicts it and waits for a gap, then stops at the end of the exit "
            "road. Expert benchmark: 1/20 crashes (5 %, exactly at the limit; traffic cars also crash "
            "into each other and can block the crossing). In the training set, to be re-checked."
        ),
        route=(
            "From the ego's approach lane across the crossing to the seed's destination o1 (right), "
            "o2 (straight) or o3 (left), ending at the end of that exit road."
        ),
        in_training=True,
        target_speed=9.0,
        yield_rule=True,
        make_config_fn=_intersection,
        destination="o1",  # per-seed choice overrides this
    ),
}
"""Every scenario by name."""

# held-out traffic: the training roads with traffic no training drive has
SCENARIOS["highway-dense"] = replace(
    SCENARIOS["highway"], name="highway-dense", in_training=False, make_config_fn=_highway_dense,
    description=(
        "Held-out traffic: the highway with about twice the training traffic (3-4 lanes, 50-60 cars "
        "at density 2-2.5). No training drive is this dense. "
        "Expert benchmark: 1/20 crashes, 0/20 off-road, 16.5 m/s."
    ),
)
SCENARIOS["racetrack-slow"] = replace(
    SCENARIOS["racetrack"], name="racetrack-slow", in_training=False, make_config_fn=_racetrack_slow,
    description=(
        "Held-out traffic: the two-lane racetrack with a slow car (3-5 m/s, never changing lane) "
        "placed 25-40 m ahead in the ego's lane, besides 1-3 other cars; the training circuits' "
        "cars drive 6-9 m/s. Expert benchmark: 0/20 crashes, 1/20 off-road, 9.7 m/s (it overtakes)."
    ),
)

HELD_OUT_TRAFFIC = ("highway-dense", "racetrack-slow")
"""Scenarios whose traffic no training drive saw: the closed-loop rows beside the training
distribution (``wmgen eval --scenarios highway-dense,racetrack-slow``)."""


def get_scenario(name: str) -> ScenarioSpec:
    """The scenario called ``name``; ValueError listing the known names otherwise."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known scenarios: {', '.join(sorted(SCENARIOS))}") from None


def training_scenarios() -> list[str]:
    """Names of the scenarios whose drives may go into the training data."""
    return [name for name, spec in SCENARIOS.items() if spec.in_training]
