"""Benchmark of the sensor suite against highway-env's own step, and sample pictures.

    .venv/bin/python benchmarks/bench_sensors.py               # timings -> benchmarks/results/sensors.json
    .venv/bin/python benchmarks/bench_sensors.py --pictures    # docs/sensors/<scenario>_<appearance>.png

Single thread (``cv2.setNumThreads(1)``): collection runs one worker per core.
The target: for the ``small`` preset, rendering adds <= 25 % to ``env.step``.
``render_ms`` is the whole suite, the range scan included where the preset has one;
``range_ms`` is the scan alone (``wmgen.sim.range_sensor.render_range``, noise included).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import cv2
import gymnasium as gym
import highway_env  # noqa: F401  (registers the envs)
import numpy as np

from wmgen.sim.bev import colorize_bev
from wmgen.sim.config import SENSOR_PRESETS
from wmgen.sim.geometry import extract_road_geometry
from wmgen.sim.range_sensor import render_range
from wmgen.sim.sensors import SensorSuite
from wmgen.sim.state import SceneState

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = {
    "highway": ("highway-v0", {"vehicles_count": 50}),
    "racetrack": ("racetrack-v0", {}),
    "roundabout": ("roundabout-v0", {}),
}
PICTURES = {
    "highway": ("highway-v0", {"vehicles_count": 50}),
    "merge": ("merge-v0", {}),
    "roundabout": ("roundabout-v0", {}),
    "racetrack": ("racetrack-v0", {}),
    "intersection": ("intersection-v0", {}),
}


def make_env(env_id: str, extra: dict):
    config = {"simulation_frequency": 10, "policy_frequency": 10, **extra}
    env = gym.make(env_id, config=config)
    env.reset(seed=0)
    return env


def lane_keeping_action(env):
    """IDLE for meta-actions; for continuous steering a small pure-pursuit along the ego's lane."""
    u = env.unwrapped
    if isinstance(env.action_space, gym.spaces.Discrete):
        return 1
    ego = u.vehicle
    lane = u.road.network.get_lane(ego.lane_index)
    s, r = lane.local_coordinates(ego.position)
    err = (lane.heading_at(s + 8.0) - ego.heading - 0.15 * r + np.pi) % (2 * np.pi) - np.pi
    steer = float(np.clip(err / (np.pi / 4), -1, 1))
    n = env.action_space.shape[0]
    return np.array([0.0, steer] if n == 2 else [steer], dtype=np.float32)


def _route_ahead(env, length: float = 80.0, step: float = 2.0) -> np.ndarray:
    """Centre line (M, 2) of the ego's lane ahead, following its planned route, in W."""
    ego = env.unwrapped.vehicle
    net = env.unwrapped.road.network
    index = ego.lane_index
    plan = [r for r in (getattr(ego, "route", None) or [])]
    picker = np.random.RandomState(0)  # deterministic choice where the plan ends
    lane = net.get_lane(index)
    s, _ = lane.local_coordinates(ego.position)
    pts, travelled = [], 0.0
    for _ in range(20):
        pts += [lane.position(float(x), 0.0) for x in np.arange(max(s, 0.0), lane.length, step)]
        travelled += max(lane.length - s, 0.0)
        if travelled >= length:
            break
        while plan and plan[0][:2] != index[:2]:
            plan.pop(0)
        plan = plan[1:]
        nxt = plan[0] if plan else None
        if nxt is not None and nxt[2] is None:
            nxt = (nxt[0], nxt[1], min(index[2], len(net.graph[nxt[0]][nxt[1]]) - 1))
        if nxt is None:
            tos = net.graph.get(index[1], {})
            if not tos:
                break
            to = sorted(tos)[picker.randint(len(tos))]
            nxt = (index[1], to, min(index[2], len(tos[to]) - 1))
        index, lane, s = nxt, net.get_lane(nxt), 0.0
    pts = np.asarray(pts[: int(length / step) + 1], dtype=np.float64).reshape(-1, 2)
    pts[:, 1] *= -1.0  # highway-env -> W
    return pts


def scene_from_env(env, road=None) -> SceneState:
    """SceneState in W of a live highway-env env (a private stand-in for wmgen.sim.world)."""
    u = env.unwrapped
    ego = u.vehicle
    others = [v for v in u.road.vehicles if v is not ego]
    veh = np.array([[v.position[0], -v.position[1], -v.heading, v.LENGTH, v.WIDTH] for v in others]).reshape(-1, 5)
    return SceneState(
        ego_pose=np.array([ego.position[0], -ego.position[1], -ego.heading]),
        ego_size=np.array([ego.LENGTH, ego.WIDTH]),
        vehicles=veh,
        vehicle_ids=np.array([id(v) % 100003 for v in others], dtype=np.int64),
        route=_route_ahead(env),
        road=road if road is not None else extract_road_geometry(u.road.network),
        speed=float(ego.speed),
        vehicle_velocities=np.array([[v.velocity[0], -v.velocity[1]] for v in others]).reshape(-1, 2),
        ego_velocity=np.array([ego.velocity[0], -ego.velocity[1]]),
    )


def bench(frames: int) -> dict:
    cv2.setNumThreads(1)
    results: dict = {"frames": frames, "python": platform.python_version(), "cpu": platform.processor(), "rows": []}
    for scen, (env_id, extra) in SCENARIOS.items():
        env = make_env(env_id, extra)
        road = extract_road_geometry(env.unwrapped.road.network)
        scenes, step_ms, resets = [], [], 0
        for _ in range(frames):
            t0 = time.perf_counter()
            _, _, term, trunc, _ = env.step(lane_keeping_action(env))
            step_ms.append((time.perf_counter() - t0) * 1e3)
            scenes.append(scene_from_env(env, road))
            if term or trunc:
                resets += 1
                env.reset(seed=len(scenes))
                road = extract_road_geometry(env.unwrapped.road.network)
        env.close()
        for preset, cfg in SENSOR_PRESETS.items():
            suite = SensorSuite(cfg)
            rng = np.random.default_rng(0)
            suite.render(scenes[0], "clear", rng)  # warm the caches (rays, road raster)
            ms = []
            for i, sc in enumerate(scenes):
                t0 = time.perf_counter()
                suite.render(sc, "clear", rng)
                ms.append((time.perf_counter() - t0) * 1e3)
            range_ms = []
            if cfg.range is not None:
                for sc in scenes:
                    t0 = time.perf_counter()
                    render_range(cfg.range, sc, rng)
                    range_ms.append((time.perf_counter() - t0) * 1e3)
            row = {
                "scenario": scen, "preset": preset, "render_ms": float(np.median(ms)),
                "range_ms": float(np.median(range_ms)) if range_ms else None,
                "range_beams": None if cfg.range is None else cfg.range.beams,
                "render_p90_ms": float(np.percentile(ms, 90)), "step_ms": float(np.median(step_ms)),
                "vehicles": int(len(scenes[-1].vehicles)), "resets": resets,
            }
            row["overhead_pct"] = 100.0 * row["render_ms"] / row["step_ms"]
            results["rows"].append(row)
    return results


def print_table(results: dict) -> None:
    print(f"{'scenario':<11} {'preset':<9} {'veh':>4} {'step ms':>8} {'render ms':>10} {'p90 ms':>7} {'overhead':>9} "
          f"{'resets':>6} {'range ms':>9}")
    for r in results["rows"]:
        scan = "-" if r.get("range_ms") is None else f"{r['range_ms']:.3f}"
        print(f"{r['scenario']:<11} {r['preset']:<9} {r['vehicles']:>4} {r['step_ms']:>8.2f} "
              f"{r['render_ms']:>10.2f} {r['render_p90_ms']:>7.2f} {r['overhead_pct']:>8.1f}% {r['resets']:>6} {scan:>9}")


def picture(obs: dict, scale: int) -> np.ndarray:
    """camera | BEV | route side by side (RGB), upscaled with nearest."""
    cam = obs["rgb"][0]
    bev = colorize_bev(obs["bev"], obs["route"])
    route = np.repeat((obs["route"] * 255)[..., None], 3, axis=-1).astype(np.uint8)
    h = max(cam.shape[0], bev.shape[0])
    tiles = [cv2.resize(t, (t.shape[1] * h // t.shape[0], h), interpolation=cv2.INTER_NEAREST) for t in (cam, bev, route)]
    sep = np.full((h, 2, 3), 255, np.uint8)
    row = np.concatenate([tiles[0], sep, tiles[1], sep, tiles[2]], axis=1)
    return cv2.resize(row, (row.shape[1] * scale, row.shape[0] * scale), interpolation=cv2.INTER_NEAREST)


def pictures(preset: str, steps: int, appearances: list[str]) -> list[Path]:
    out_dir = ROOT / "docs" / "sensors"
    out_dir.mkdir(parents=True, exist_ok=True)
    suite = SensorSuite(SENSOR_PRESETS[preset])
    paths = []
    for scen, (env_id, extra) in PICTURES.items():
        env = make_env(env_id, extra)
        for _ in range(steps):
            env.step(lane_keeping_action(env))
        scene = scene_from_env(env)
        for app in appearances:
            obs = suite.render(scene, app, np.random.default_rng(0))
            path = out_dir / f"{scen}_{app}.png"
            cv2.imwrite(str(path), cv2.cvtColor(picture(obs, 3 if preset == "small" else 1), cv2.COLOR_RGB2BGR),
                        [cv2.IMWRITE_PNG_COMPRESSION, 9])
            paths.append(path)
        env.close()
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--pictures", action="store_true", help="write docs/sensors/*.png instead of timing")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--steps", type=int, default=15, help="sim steps before the picture")
    ap.add_argument("--appearances", default="clear,night")
    args = ap.parse_args()
    if args.pictures:
        for p in pictures(args.preset, args.steps, args.appearances.split(",")):
            print(p.relative_to(ROOT), f"{p.stat().st_size / 1024:.0f} KB")
        return
    results = bench(args.frames)
    out = ROOT / "benchmarks" / "results" / "sensors.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print_table(results)
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
