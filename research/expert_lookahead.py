"""How far ahead is the car the expert brakes for, and can a policy's sensors see it?

The privileged expert's IDM reads the simulator state: it starts slowing for a leader at
about ``DISTANCE_WANTED + speed × TIME_WANTED`` (10 m + 1.5 s × 25 m/s ≈ 48 m on the highway).
A learned policy sees that leader only through the camera and learns to brake only where its
training signal (the BEV decoder's loss) can teach it where the cars are. This script drives the
expert and, on every frame where it brakes, measures the gap to the nearest vehicle ahead in
its corridor (``DrivingWorld.lead_gap_and_ttc``), then asks:

* the share of braking frames with the leader beyond the BEV's reach ahead
  (``bev.ego_row × bev.size × bev.resolution``; 24 m for the ``small`` preset), where no BEV
  cell shows it;
* how many camera pixels a 1.8 m-wide car spans at the median gap (pinhole, the preset's
  sharpest camera): the size the encoder has to pick it out at;
* the share of braking frames whose leader is *observable by the preset's sensors*: within the
  BEV's reach, or returned by its range scan. The scan returns the leader when one of its beams,
  with the sensor's noise and dropout (``render_range`` on the scene of that frame), reads a
  point within ``SCAN_TOLERANCE_M`` of the leader's box (in the box's frame: |u| <= length/2 +
  1.5 m and |v| <= width/2 + 1.5 m): a return at the right distance in another direction does
  not count, and a car in front of the leader hides it. ``braking_leader_beyond_range_sensor``
  counts the leaders whose rear bumper lies beyond the scan's ``max_range_m`` from the ego's
  centre, which no beam can return.

    python research/expert_lookahead.py --preset small,small-far,paper --drives 6 --steps 300

Writes ``research/results/expert_lookahead.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from wmgen.fileio import atomic_write_json
from wmgen.sim.config import SENSOR_PRESETS
from wmgen.sim.world import ACCELERATION_RANGE

BRAKE_MS2 = -0.5  # a frame the expert brakes on: commanded acceleration below this [m/s²]
CAR_WIDTH_M = 1.8
EGO_LENGTH_M = 5.0  # highway-env's vehicle length, for drives that do not record the ego's
CORRIDOR_M, LOOKAHEAD_M = 2.0, 150.0  # the leader: nearest vehicle ahead within ±2 m of the heading line
SCAN_TOLERANCE_M = 1.5  # a scan return this close to the leader's box returns the leader


def leader_row(scene, vehicles: int) -> int | None:
    """Row of ``scene.vehicles`` (among its first ``vehicles`` rows, the road's vehicles) of the
    nearest vehicle ahead in the corridor: ``DrivingWorld.lead_gap_and_ttc``'s leader."""
    xy = scene.world_to_ego(scene.vehicles[:vehicles, :2])
    gap = xy[:, 0] - 0.5 * (scene.ego_size[0] + scene.vehicles[:vehicles, 3])
    ok = (xy[:, 0] > 0) & (xy[:, 0] <= LOOKAHEAD_M) & (np.abs(xy[:, 1]) <= CORRIDOR_M)
    return int(np.flatnonzero(ok)[np.argmin(gap[ok])]) if ok.any() else None


def scan_returns(cfg, scene, row: int, rng: np.random.Generator) -> bool:
    """Whether a noisy scan of ``scene`` has a return within SCAN_TOLERANCE_M of vehicle ``row``'s box."""
    from wmgen.sim.range_sensor import render_range, scan_points

    points = scan_points(cfg, render_range(cfg, scene, rng)["range"])[:, :2]  # (K, 2) ego frame
    x, y, yaw, length, width = scene.vehicles[row]
    centre = scene.world_to_ego(np.array([x, y]))
    phi = yaw - scene.ego_pose[2]
    d = points - centre
    u = np.cos(phi) * d[:, 0] + np.sin(phi) * d[:, 1]  # in the leader's box frame
    v = -np.sin(phi) * d[:, 0] + np.cos(phi) * d[:, 1]
    return bool(((np.abs(u) <= length / 2 + SCAN_TOLERANCE_M) & (np.abs(v) <= width / 2 + SCAN_TOLERANCE_M)).any())


def drive(scenario: str, seed: int, steps: int) -> dict:
    """The expert's drive: per frame commanded acceleration, leader gap and speed; and the scene
    and leader row of every braking frame with a leader (for the range scan)."""
    from wmgen.sim.expert import PrivilegedExpert
    from wmgen.sim.world import DrivingWorld

    world = DrivingWorld(scenario, seed)
    world.reset()
    expert = PrivilegedExpert(world)
    expert.reset()
    accel, gap, speed, braking = [], [], [], {}
    for t in range(steps):
        action = expert.act()
        g, _ = world.lead_gap_and_ttc(corridor_m=CORRIDOR_M, range_m=LOOKAHEAD_M)
        accel.append(float(action[1]) * ACCELERATION_RANGE)
        gap.append(g)
        if accel[-1] < BRAKE_MS2 and math.isfinite(g):
            scene = world.scene_state()
            row = leader_row(scene, len(world.road.vehicles) - 1)
            braking[t] = (scene, row)
        r = world.step(action)
        speed.append(r.speed)
        if r.crashed:
            break
    ego_length = float(world.ego.LENGTH)
    world.close()
    return {"accel": np.asarray(accel), "gap": np.asarray(gap), "speed": np.asarray(speed), "seed": seed,
            "ego_length": ego_length, "braking_scenes": braking}


def scan_sees_leader(d: dict, cfg) -> np.ndarray:
    """(frames,) bool: the range scan ``cfg`` returns the leader (False where no scan or leader)."""
    seen = np.zeros(len(d["accel"]), dtype=bool)
    if cfg is None or "braking_scenes" not in d:
        return seen
    rng = np.random.default_rng([d["seed"], 0x5E15])  # per drive, as the recorder's sensor noise
    for t, (scene, row) in sorted(d["braking_scenes"].items()):
        seen[t] = row is not None and scan_returns(cfg, scene, row, rng)
    return seen


def pixels_across(distance_m: float, width_px: int, fov_deg: float, object_m: float = CAR_WIDTH_M) -> float:
    """Horizontal pixels a centred object of width ``object_m`` spans at ``distance_m`` (pinhole)."""
    focal = 0.5 * width_px / math.tan(math.radians(fov_deg) / 2)
    return focal * object_m / distance_m


def summarise(drives: list[dict], reach_m: float, width_px: int, fov_deg: float, scan=None) -> dict:
    accel = np.concatenate([d["accel"] for d in drives])
    gap = np.concatenate([d["gap"] for d in drives])
    scanned = np.concatenate([scan_sees_leader(d, scan) for d in drives])
    brake = accel < BRAKE_MS2
    g = gap[brake]
    with_leader = g[np.isfinite(g)]
    led = np.isfinite(g)
    observable = (g <= reach_m) | scanned[brake]
    # the leader's rear bumper beyond the scan's range from the ego's centre, where no beam reaches it
    half_ego = np.concatenate([np.full(len(d["accel"]), d.get("ego_length", EGO_LENGTH_M) / 2) for d in drives])[brake]
    out_of_scan = led & (g + half_ego > (scan.max_range_m if scan is not None else 0.0))
    median = float(np.median(with_leader)) if len(with_leader) else None
    return {
        "frames": len(accel),
        "braking_frames": int(brake.sum()),
        "braking_share": float(brake.mean()) if len(accel) else 0.0,
        # shares of the braking frames: no vehicle in the corridor within 150 m (yielding, the
        # route's end), a leader beyond the BEV's reach, a leader the BEV shows
        "braking_no_leader": float((~np.isfinite(g)).mean()) if len(g) else None,
        "braking_leader_beyond_bev_reach": float((np.isfinite(g) & (g > reach_m)).mean()) if len(g) else None,
        "braking_leader_within_bev_reach": float((g <= reach_m).mean()) if len(g) else None,
        "braking_leader_gap_median_m": median,
        "braking_leader_gap_quartiles_m": ([float(q) for q in np.percentile(with_leader, [25, 75])]
                                           if len(with_leader) else None),
        "car_pixels_across_at_median_gap": pixels_across(median, width_px, fov_deg) if median else None,
        "frames_leader_within_bev_reach": float((gap <= reach_m).mean()) if len(gap) else 0.0,
        # of the braking frames with a leader: the BEV shows it or the range scan returns it
        "braking_leader_observable": float(observable[led].mean()) if led.any() else None,
        "braking_leader_returned_by_range_sensor": float(scanned[brake][led].mean()) if led.any() and scan is not None else None,
        "braking_leader_beyond_range_sensor": float(out_of_scan[led].mean()) if led.any() and scan is not None else None,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="small,small-far,paper",
                   help="comma-separated sensor presets whose BEV reach and camera are measured on the same drives")
    p.add_argument("--scenarios", default="highway,merge,roundabout,racetrack")
    p.add_argument("--drives", type=int, default=4, help="drives per scenario (seeds 1000, 1001, ...)")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--out", default="research/results/expert_lookahead.json")
    args = p.parse_args(argv)
    presets = args.preset.split(",")
    for name in presets:
        if name not in SENSOR_PRESETS:
            p.error(f"--preset {name!r} unknown; choose from {sorted(SENSOR_PRESETS)}")
    result: dict = {"brake_threshold_ms2": BRAKE_MS2, "drives_per_scenario": args.drives, "steps": args.steps,
                    "presets": {}}
    drives = {sc: [drive(sc, 1000 + i, args.steps) for i in range(args.drives)] for sc in args.scenarios.split(",")}
    for name in presets:
        sensors = SENSOR_PRESETS[name]
        reach = sensors.bev.ego_row * sensors.bev.size * sensors.bev.resolution
        cam = max(sensors.cameras, key=lambda c: c.width / c.fov_deg)  # the sharpest camera
        scan = sensors.range
        entry = {"bev_reach_ahead_m": reach, "camera": {"name": cam.name, "width": cam.width, "fov_deg": cam.fov_deg},
                 "range_sensor": None if scan is None else scan.__dict__.copy(),
                 "scan_tolerance_m": SCAN_TOLERANCE_M, "scenarios": {}}
        print(f"{name}: BEV reaches {reach:.1f} m ahead; {cam.name} camera {cam.width} px across {cam.fov_deg:.0f}°; "
              + ("no range sensor" if scan is None else f"range scan {scan.beams} beams to {scan.max_range_m:g} m"))
        for sc, ds in drives.items():
            s = summarise(ds, reach, cam.width, cam.fov_deg, scan)
            entry["scenarios"][sc] = s
            med = s["braking_leader_gap_median_m"]
            print(f"  {sc:11s} brakes on {100 * s['braking_share']:4.1f}% of {s['frames']} frames; "
                  + (f"of those, leader within {reach:.0f} m {100 * s['braking_leader_within_bev_reach']:.0f}%, "
                     f"beyond {100 * s['braking_leader_beyond_bev_reach']:.0f}%, none {100 * s['braking_no_leader']:.0f}%; "
                     f"median leader gap {med:.0f} m = {s['car_pixels_across_at_median_gap']:.1f} px across; "
                     f"leader observable on {100 * s['braking_leader_observable']:.0f}% of those with one"
                     + ("" if scan is None else
                        f" (beyond the scan's {scan.max_range_m:g} m on {100 * s['braking_leader_beyond_range_sensor']:.0f}%)")
                     if med else "no leader ahead when braking"))
        result["presets"][name] = entry
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
