"""Benchmark the privileged expert per scenario: crashes, off-road, speed, recovery.

For every scenario and seed (1000, 1001, ...) two drives of ``--steps`` frames:

* a clean drive: crash rate, off-road rate (any frame off the road), mean speed;
* the same seed with one 30° / 3-frame steering push at ``--disturb-at`` (left for
  even seeds, right for odd ones).

Recovery (disturbed drive), over a window of ``--window`` frames (default 50 = 5 s)
after the push ends:

* recovered: at some frame in the window the ego is back within a lane — centre
  within 0.5 m of its lane's centre line and heading within 5° of the lane's — and
  there is no crash from the push's start to the window's end and no off-road frame
  from 1 s after the push to the window's end (a push in an edge lane can carry the
  car over the road edge before any controller could react; such excursions are
  reported separately as "off-road after push");
* steps to recover: frames from the push's end to the first "back within a lane";
* peak lateral deviation: the largest distance, from the push's start to the
  window's end, between the ego and the path it drove in the clean drive.

Push failures are to be read against the clean drive of the same seed (a seed whose
clean drive crashes counts against the expert, not the recovery).

    .venv/bin/python benchmarks/bench_expert.py                 # 20 drives x 300 steps
    .venv/bin/python benchmarks/bench_expert.py --drives 4 --steps 150   # quick check
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import time
from pathlib import Path

import numpy as np

from wmgen.eval.metrics import (  # noqa: E402  (one definition of "recovered" for every agent)
    RECOVER_GRACE as GRACE_FRAMES,
    RECOVER_HEADING_DEG,
    RECOVER_LATERAL_M,
    project_onto_polyline,
)


def _drive(scenario: str, seed: int, steps: int, disturbance_spec: str) -> dict:
    from wmgen.sim.disturbance import DisturbanceSchedule, parse_disturbances
    from wmgen.sim.expert import PrivilegedExpert
    from wmgen.sim.world import DrivingWorld

    world = DrivingWorld(scenario, seed)
    world.reset()
    expert = PrivilegedExpert(world)
    expert.reset()
    schedule = DisturbanceSchedule(parse_disturbances(disturbance_spec))
    poses, lane, speeds, crashed, on_road = [], [], [], [], []
    for t in range(steps):
        action, _ = schedule.apply(t, expert.act())
        r = world.step(action)
        poses.append(world.ego_pose[:2].copy())
        lane.append(world.lane_frame())
        speeds.append(r.speed)
        crashed.append(r.crashed)
        on_road.append(r.on_road)
        if r.crashed:
            break
    world.close()
    return {
        "xy": np.asarray(poses),
        "lane": np.asarray(lane).reshape(-1, 3),
        "speed": np.asarray(speeds),
        "crashed": bool(any(crashed)),
        "off_road": not all(on_road),
        "crashed_at": crashed.index(True) if any(crashed) else None,
        "off_road_flags": ~np.asarray(on_road, dtype=bool),
    }


def _distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each point (N, 2) to the polyline ``path`` (M, 2)."""
    if len(path) < 2:
        return np.linalg.norm(points - path[:1], axis=1)
    return project_onto_polyline(points, path)[1]


def _job(args: tuple) -> dict:
    scenario, seed, steps, push_at, window = args
    angle = 30.0 if seed % 2 == 0 else -30.0
    clean = _drive(scenario, seed, steps, "")
    pushed = _drive(scenario, seed, steps, f"{angle:g}@{push_at}:3")
    out = {
        "scenario": scenario,
        "seed": seed,
        "crashed": clean["crashed"],
        "off_road": clean["off_road"],
        "mean_speed": float(clean["speed"].mean()) if len(clean["speed"]) else 0.0,
        "push_angle_deg": angle,
        "push_crashed": pushed["crashed"],
    }
    # Step t of the arrays is the state after action t; the push covers actions push_at .. push_at+2.
    end = push_at + 3
    lo, hi = push_at, min(end + window, steps)
    n = len(pushed["speed"])
    off = pushed["off_road_flags"]
    out["push_off_road"] = bool(off[lo:hi].any())
    # Off-road frames count from GRACE_FRAMES after the push: a push in an edge lane can put
    # the car past the road edge before any controller could have caught it.
    failed = pushed["crashed"] and pushed["crashed_at"] < hi or bool(off[end + GRACE_FRAMES : hi].any())
    steps_to_recover = None
    if n >= end:
        lat, head = np.abs(pushed["lane"][end - 1 : hi, 0]), np.abs(pushed["lane"][end - 1 : hi, 1])
        ok = np.nonzero((lat <= RECOVER_LATERAL_M) & (head <= np.radians(RECOVER_HEADING_DEG)))[0]
        if ok.size:
            steps_to_recover = int(ok[0])
    if n > lo:
        deviation = _distance_to_path(pushed["xy"][lo : min(hi, n)], clean["xy"])
        out["peak_lateral_m"] = float(deviation.max())
    out["recovered"] = bool(n >= hi and not failed and steps_to_recover is not None)
    out["steps_to_recover"] = steps_to_recover if out["recovered"] else None
    return out


def summarise(rows: list[dict]) -> dict:
    """Per-scenario aggregates of per-drive rows."""
    out = {}
    for scenario in dict.fromkeys(r["scenario"] for r in rows):
        rs = [r for r in rows if r["scenario"] == scenario]
        n = len(rs)
        rec_steps = [r["steps_to_recover"] for r in rs if r["recovered"]]
        peaks = [r["peak_lateral_m"] for r in rs if "peak_lateral_m" in r]
        clean_ok = [r for r in rs if not r["crashed"] and not r["off_road"]]
        out[scenario] = {
            "drives": n,
            "crash_rate": sum(r["crashed"] for r in rs) / n,
            "off_road_rate": sum(r["off_road"] for r in rs) / n,
            "mean_speed": statistics.fmean(r["mean_speed"] for r in rs),
            "recovery_rate": sum(r["recovered"] for r in rs) / n,
            "recovery_rate_clean_seeds": (sum(r["recovered"] for r in clean_ok) / len(clean_ok)) if clean_ok else None,
            "push_crash_rate": sum(r["push_crashed"] for r in rs) / n,
            "push_off_road_rate": sum(r["push_off_road"] for r in rs) / n,
            "median_steps_to_recover": statistics.median(rec_steps) if rec_steps else None,
            "median_peak_lateral_m": statistics.median(peaks) if peaks else None,
            "max_peak_lateral_m": max(peaks) if peaks else None,
            "failed_seeds": [r["seed"] for r in rs if r["crashed"] or r["off_road"]],
            "not_recovered_seeds": [r["seed"] for r in rs if not r["recovered"]],
        }
    return out


def _fmt(x, pct=False, digits=1) -> str:
    if x is None:
        return "–"
    return f"{100 * x:.0f} %" if pct else f"{x:.{digits}f}"


def to_markdown(summary: dict, meta: dict) -> str:
    lines = [
        "# Privileged expert benchmark",
        "",
        f"`{meta['command']}` — {meta['drives']} drives x {meta['steps']} steps (10 Hz) per scenario, "
        f"seeds {meta['seed0']}+, push 30° x 3 frames at frame {meta['push_at']} "
        f"(left on even seeds, right on odd), recovery window {meta['window']} frames. "
        f"{meta['elapsed_s']:.0f} s on {meta['workers']} workers.",
        "",
        "| scenario | crash | off-road | mean speed [m/s] | recovered | recovered (clean seeds) "
        "| crash after push | off-road after push | median steps to recover | peak lateral median / max [m] | in training |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in summary.items():
        lines.append(
            f"| {name} | {_fmt(s['crash_rate'], True)} | {_fmt(s['off_road_rate'], True)} | "
            f"{_fmt(s['mean_speed'])} | {_fmt(s['recovery_rate'], True)} | "
            f"{_fmt(s['recovery_rate_clean_seeds'], True)} | {_fmt(s['push_crash_rate'], True)} | "
            f"{_fmt(s['push_off_road_rate'], True)} | "
            f"{_fmt(s['median_steps_to_recover'])} | {_fmt(s['median_peak_lateral_m'], digits=2)} / "
            f"{_fmt(s['max_peak_lateral_m'], digits=2)} | {'yes' if s['crash_rate'] <= 0.05 else 'no'} |"
        )
    lines += [
        "",
        "Recovered: back within a lane (centre within "
        f"{RECOVER_LATERAL_M} m of the lane centre, heading within {RECOVER_HEADING_DEG:g}°) inside the "
        "window, with no crash from the push to the window's end and no off-road frame from 1 s after "
        "the push to the window's end. Peak lateral: "
        "largest distance from the clean drive's path. 'in training' applies the product rule "
        "(crash rate <= 5 %).",
        "",
    ]
    for name, s in summary.items():
        if s["failed_seeds"] or s["not_recovered_seeds"]:
            lines.append(
                f"- {name}: clean drive failed on seeds {s['failed_seeds'] or 'none'}; "
                f"not recovered on seeds {s['not_recovered_seeds'] or 'none'}"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    from wmgen.sim.scenarios import SCENARIOS

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--drives", type=int, default=20, help="drives per scenario")
    p.add_argument("--steps", type=int, default=300, help="frames per drive (10 Hz)")
    p.add_argument("--seed0", type=int, default=1000)
    p.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated names")
    p.add_argument("--disturb-at", type=int, default=None, help="push frame (default: min(100, steps/3))")
    p.add_argument("--window", type=int, default=50, help="recovery window after the push [frames]")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out-dir", default=str(Path(__file__).parent / "results"))
    a = p.parse_args(argv)
    names = [s.strip() for s in a.scenarios.split(",") if s.strip()]
    for n in names:
        if n not in SCENARIOS:
            p.error(f"unknown scenario {n!r}; known: {', '.join(SCENARIOS)}")
    push_at = a.disturb_at if a.disturb_at is not None else min(100, a.steps // 3)
    jobs = [(n, a.seed0 + i, a.steps, push_at, a.window) for n in names for i in range(a.drives)]
    t0 = time.time()
    with mp.get_context("spawn").Pool(a.workers) as pool:
        rows = pool.map(_job, jobs, chunksize=1)
    summary = summarise(rows)
    cmd = "python benchmarks/bench_expert.py" + (" " + " ".join(argv) if argv else "")
    meta = {
        "command": cmd,
        "drives": a.drives,
        "steps": a.steps,
        "seed0": a.seed0,
        "push_at": push_at,
        "window": a.window,
        "workers": a.workers,
        "elapsed_s": time.time() - t0,
    }
    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "expert.json").write_text(json.dumps({"meta": meta, "summary": summary, "drives": rows}, indent=1))
    md = to_markdown(summary, meta)
    (out / "expert.md").write_text(md)
    print(md)
    return summary


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
