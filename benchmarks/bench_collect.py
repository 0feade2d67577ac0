"""Benchmark: simulator step vs. full collection step, and collection scaling over workers.

Run:  .venv/bin/python benchmarks/bench_collect.py [--preset small] [--frames 200]
Writes benchmarks/results/collect.json and prints a table.

Part 1 (one process, one thread): per scenario, the median cost per 10 Hz frame of
  sim      highway-env's step (DrivingWorld.step)
  expert   the privileged expert's decision
  sensors  every sensor of the preset (cameras, BEV, route)
and the sensors' overhead relative to the simulator step (target: <= 25 %).

Part 2: `wmgen collect` of the same plan with 1 and with 2 worker processes,
frames/s end to end (drive + sensors + HDF5 write); target speed-up >= 1.8x.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from wmgen.fileio import atomic_write_json  # noqa: E402


def time_frames(scenario: str, preset: str, frames: int, seed: int = 7) -> dict:
    import cv2

    from wmgen.sim.config import SENSOR_PRESETS
    from wmgen.sim.expert import PrivilegedExpert
    from wmgen.sim.sensors import SensorSuite
    from wmgen.sim.world import DrivingWorld

    cv2.setNumThreads(1)
    suite = SensorSuite(SENSOR_PRESETS[preset])
    rng = np.random.default_rng(seed)
    sim, exp, sen = [], [], []
    world = expert = None
    done = True
    n = 0
    while n < frames:
        if done:
            world = DrivingWorld(scenario, seed + n)
            world.reset()
            expert = PrivilegedExpert(world)
            expert.reset()
        t0 = time.perf_counter()
        scene = world.scene_state()
        suite.render(scene, "clear", rng)
        t1 = time.perf_counter()
        action = expert.act()
        t2 = time.perf_counter()
        result = world.step(action)
        t3 = time.perf_counter()
        sen.append(t1 - t0)
        exp.append(t2 - t1)
        sim.append(t3 - t2)
        done = result.crashed or not result.on_road or result.terminated
        n += 1
    med = {k: 1e3 * statistics.median(v) for k, v in (("sim_ms", sim), ("expert_ms", exp), ("sensors_ms", sen))}
    med["sensor_overhead"] = med["sensors_ms"] / med["sim_ms"]
    med["frames_per_s_one_worker"] = 1e3 / (med["sim_ms"] + med["expert_ms"] + med["sensors_ms"])
    return med


def time_collect(workers: int, preset: str, episodes: int, steps: int) -> dict:
    from wmgen.data.collect import CollectConfig, collect

    out = Path(tempfile.mkdtemp(prefix="wmgen-bench-")) / "data"
    try:
        cfg = CollectConfig(
            out=str(out), preset=preset, scenarios=("highway", "racetrack"), episodes=episodes,
            steps=steps, workers=workers, seed=3, drives_per_shard=1,
        )
        t0 = time.perf_counter()
        manifest = collect(cfg, progress=False)
        wall = time.perf_counter() - t0
        frames = sum(int(d["frames"]) for s in manifest.shards.values() for d in s["drives"])
        return {"workers": workers, "wall_s": wall, "frames": frames, "frames_per_s": frames / wall}
    finally:
        shutil.rmtree(out.parent, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--frames", type=int, default=200, help="frames timed per scenario (part 1)")
    ap.add_argument("--scenarios", default="highway,merge,roundabout,racetrack,intersection")
    ap.add_argument("--episodes", type=int, default=8, help="drives in the scaling run (part 2)")
    ap.add_argument("--steps", type=int, default=100, help="frames per drive in the scaling run")
    ap.add_argument("--out", default="benchmarks/results/collect.json")
    args = ap.parse_args()

    rows = {}
    for sc in args.scenarios.split(","):
        rows[sc] = time_frames(sc, args.preset, args.frames)
        r = rows[sc]
        print(f"{sc:13s} sim {r['sim_ms']:6.2f} ms  expert {r['expert_ms']:5.2f} ms  "
              f"sensors {r['sensors_ms']:5.2f} ms  overhead {100 * r['sensor_overhead']:5.1f} %  "
              f"{r['frames_per_s_one_worker']:6.1f} frames/s")
    scaling = [time_collect(w, args.preset, args.episodes, args.steps) for w in (1, 2)]
    speedup = scaling[1]["frames_per_s"] / scaling[0]["frames_per_s"]
    for s in scaling:
        print(f"collect, {s['workers']} worker(s): {s['frames']} frames in {s['wall_s']:.1f} s = "
              f"{s['frames_per_s']:.1f} frames/s")
    print(f"speed-up with 2 workers: {speedup:.2f}x")

    result = {
        "preset": args.preset,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "per_frame": rows,
        "scaling": scaling,
        "speedup_2_workers": speedup,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
