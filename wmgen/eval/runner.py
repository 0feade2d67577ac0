"""Closed-loop evaluation: drive an agent in highway-env, measure, aggregate over seeds.

Drives are planned deterministically: seed group g (``--seeds``), scenario, episode i
→ simulator seed ``EVAL_SEED_BASE + 10_000·g + 100·scenario_index + i``. Training data
uses seeds ``seed·100003 + i`` for small seeds, far below EVAL_SEED_BASE, so evaluation
seeds are always held out. Appearances cycle through the training or held-out set.

Each drive: the agent acts from the world (expert) or from rendered sensors (model),
an optional disturbance schedule overrides the steering, and the drive ends at a
crash, leaving the road, being blocked, reaching the destination, or after ``steps``.
Leaving the road within ``RECOVER_GRACE`` frames of a push's start is forgiven (the
push, not the driver, put the car there) unless the car is still off the road after.
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from wmgen.eval import metrics as M
from wmgen.fileio import atomic_write_json

EVAL_SEED_BASE = 50_000_000


@dataclass(frozen=True)
class EvalConfig:
    checkpoint: str | None  # None with expert=True
    out: str  # results.json path
    expert: bool = False
    scenarios: tuple[str, ...] = ("highway", "merge", "roundabout", "racetrack")
    seeds: int = 3  # seed groups (mean ± std is over these)
    episodes: int = 4  # drives per scenario and seed group
    steps: int = 300  # 30 s at 10 Hz
    appearance: str = "train"  # "train" | "heldout" | an appearance name
    disturb: str = ""  # wmgen.sim.disturbance spec applied to every drive
    workers: int = 2
    progress: bool = True
    video_dir: str | None = None  # an mp4 per recorded drive (wmgen.eval.recording)
    rerun: str | None = None  # one .rrd of the recorded drives
    record_drives: int = 4  # how many drives of the plan are recorded, round-robin over scenarios

    def __post_init__(self) -> None:
        if self.expert == (self.checkpoint is not None):
            raise ValueError("give either --checkpoint RUN or --expert (not both, not neither)")
        for name in ("seeds", "episodes", "steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"eval.{name} must be >= 1, got {getattr(self, name)}")
        # the seed layout BASE + 10_000·group + 100·scenario + episode: more would reuse seeds
        if self.episodes > 100 or len(self.scenarios) > 100:
            raise ValueError(f"eval: at most 100 episodes and 100 scenarios (drive seeds are {EVAL_SEED_BASE} + "
                             f"10000·group + 100·scenario + episode), got {self.episodes} and {len(self.scenarios)}")
        if EVAL_SEED_BASE + 10_000 * self.seeds > 2**32:
            raise ValueError(f"eval.seeds must be <= {(2**32 - EVAL_SEED_BASE) // 10_000} (drive seeds stay "
                             f"below 2**32), got {self.seeds}")
        if self.steps > 36_000:
            raise ValueError(f"eval.steps must be <= 36000 frames (an hour at 10 Hz), got {self.steps}")
        if (self.video_dir or self.rerun) and self.record_drives < 1:
            raise ValueError(f"eval.record_drives must be >= 1 with --video or --rerun, got {self.record_drives}")
        if self.rerun and not str(self.rerun).endswith(".rrd"):
            raise ValueError(f"--rerun {self.rerun}: the recording file must end in .rrd")


def _appearances(choice: str) -> tuple[str, ...]:
    from wmgen.sim.appearance import HELDOUT_APPEARANCES, TRAIN_APPEARANCES, get_appearance

    if choice == "train":
        return tuple(TRAIN_APPEARANCES)
    if choice == "heldout":
        return tuple(HELDOUT_APPEARANCES)
    get_appearance(choice)
    return (choice,)


def plan_drives(cfg: EvalConfig) -> list[dict]:
    apps = _appearances(cfg.appearance)
    plan = []
    for g in range(cfg.seeds):
        for k, sc in enumerate(cfg.scenarios):
            for i in range(cfg.episodes):
                plan.append({"group": g, "scenario": sc, "seed": EVAL_SEED_BASE + 10_000 * g + 100 * k + i,
                             "appearance": apps[(g * cfg.episodes + i) % len(apps)]})
    return plan


def run_drive(agent, entry: dict, steps: int, disturb: str, sensors=None, recorder: list | None = None) -> dict:
    """One closed-loop drive; returns every per-drive number (JSON-able).

    ``recorder``: a list that gets one dict per frame (camera, BEV, route, wanted and applied
    action, speed, push) for ``wmgen.eval.recording``; the drive itself is unchanged by it.
    """
    from wmgen.sim.disturbance import DisturbanceSchedule, parse_disturbances
    from wmgen.sim.world import DrivingWorld

    world = DrivingWorld(entry["scenario"], entry["seed"])
    world.reset()
    agent.reset(world)
    suite = None
    if agent.needs_sensors or recorder is not None:
        from wmgen.sim.config import SENSOR_PRESETS
        from wmgen.sim.sensors import SensorSuite

        suite = SensorSuite(sensors if sensors is not None else SENSOR_PRESETS["small"])
    rng = np.random.default_rng([entry["seed"], 0x5E15])
    schedule = DisturbanceSchedule(parse_disturbances(disturb))
    duration = steps * M.DT
    to_go = world.remaining_route_m()
    route_len = M.ROUTE_PACE * world.spec.target_speed * duration
    if to_go is not None:
        route_len = min(route_len, to_go)
    route = world.route_polyline(ahead_m=route_len + 50.0)

    pos, speed, lateral, heading, crashed, on_road, gaps, ttcs, rewards, actions = ([] for _ in range(10))
    push_paths: dict[int, np.ndarray] = {}
    infractions: list[str] = []
    end_reason = "steps"
    latencies = []
    for t in range(steps):
        scene = world.scene_state() if suite is not None else None
        obs = None
        if suite is not None:
            obs = suite.render(scene, entry["appearance"], rng)
            obs["intrinsics"], obs["extrinsics"] = suite.intrinsics, suite.extrinsics
        t0 = time.perf_counter()
        wanted = agent.act(world, scene, obs if agent.needs_sensors else None)
        latencies.append(time.perf_counter() - t0)
        applied, active = schedule.apply(t, wanted)
        if recorder is not None:
            recorder.append({"rgb": obs["rgb"], "bev": obs["bev"], "route": obs["route"],
                             "policy": np.asarray(wanted, np.float32), "applied": np.asarray(applied, np.float32),
                             "speed": np.float32(scene.speed), "push": bool(active)})
        if active and schedule.active(t).start == t:
            push_paths[t] = world.route_polyline(ahead_m=300.0)  # longer than the recovery window drives
        agent.applied(applied)
        r = world.step(applied)
        lat, head, _ = world.lane_frame()
        gap, ttc = world.lead_gap_and_ttc()
        clear = world.lead_gap_and_ttc(corridor_m=M.BLOCKED_CLEAR_M, range_m=2 * M.BLOCKED_CLEAR_M)[0]
        pos.append(world.ego_pose[:2].copy())
        speed.append(r.speed)
        lateral.append(lat)
        heading.append(head)
        crashed.append(r.crashed)
        on_road.append(r.on_road)
        gaps.append(clear)
        ttcs.append(ttc)
        rewards.append(r.reward)
        actions.append(applied)
        if r.crashed:
            infractions.append("collision")
            end_reason = "collision"
            break
        # the push itself may carry the car over the road edge: that only counts once the
        # agent has had RECOVER_GRACE frames to react (the same rule as the recovery metric)
        in_grace = any(d.start <= t < d.start + M.RECOVER_GRACE for d in schedule.disturbances)
        if not r.on_road and not in_grace:
            infractions.append("off_road")
            end_reason = "off_road"
            break
        if M.blocked_frame(np.asarray(speed), np.asarray(gaps)) is not None:
            infractions.append("blocked")
            end_reason = "blocked"
            break
        if to_go is not None and (r.terminated or (r.speed < 1.0 and world.remaining_route_m() < 3.0)):
            end_reason = "destination"  # arrived (and stopped at the end of the exit road)
            break
    world.close()

    pos_a = np.asarray(pos)
    completion = M.route_completion(pos_a, route, route_len)
    penalty = M.infraction_penalty(infractions)
    pushes = []
    for d in schedule.disturbances:
        if d.start >= len(pos):
            continue
        path = push_paths.get(d.start, route)
        _, dev = M.project_onto_polyline(pos_a, path) if len(path) > 1 else (None, np.zeros(len(pos)))
        pushes.append({**M.recovery(d.start, d.end, np.asarray(lateral), np.asarray(heading),
                                    np.asarray(crashed), np.asarray(on_road), dev),
                       "angle_deg": d.angle_deg})
    finite_ttc = [x for x in ttcs if math.isfinite(x)]
    return {
        **entry,
        "frames": len(pos),
        "end": end_reason,
        "route_length_m": route_len,
        "route_completion": completion,
        "infractions": infractions,
        "infraction_penalty": penalty,
        "driving_score": completion * penalty,
        "crashed": "collision" in infractions,
        "off_road": "off_road" in infractions,
        "completed_without_crash": completion >= 0.99 and not infractions,
        "mean_speed": float(np.mean(speed)) if speed else 0.0,
        "jerk": M.mean_abs_jerk(np.asarray(speed)),
        "min_ttc_s": min(finite_ttc) if finite_ttc else None,
        "reward": float(np.sum(rewards)),
        "latency_ms": 1e3 * float(np.median(latencies)) if latencies else None,
        "pushes": pushes,
    }


# ----------------------------------------------------------------------------- workers

_AGENT = None
_SENSORS = None


def _init_worker(checkpoint: str | None) -> None:
    global _AGENT, _SENSORS
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    from wmgen.eval.agents import ExpertAgent, ModelAgent

    if checkpoint is None:
        _AGENT = ExpertAgent()
    else:
        _AGENT = ModelAgent(checkpoint)
        _SENSORS = _AGENT.sensors


def _run(args: tuple[dict, int, str, bool]) -> tuple[dict, dict | None]:
    """One drive in a worker: its results, and its recorded frames (stacked) when asked."""
    from wmgen.eval.recording import stack_frames

    entry, steps, disturb, record = args
    frames: list | None = [] if record else None
    drive = run_drive(_AGENT, entry, steps, disturb, _SENSORS, recorder=frames)
    return drive, (stack_frames(frames) if frames else None)


# ----------------------------------------------------------------------------- aggregate

SUMMARY_METRICS = ("driving_score", "route_completion", "infraction_penalty", "crashed", "off_road",
                   "completed_without_crash", "mean_speed", "jerk", "min_ttc_s", "reward", "latency_ms")


def summarise(drives: list[dict], groups: int) -> dict:
    """Per metric: mean over each seed group's drives, then mean ± std over the groups."""
    out = {}
    keys = list(SUMMARY_METRICS) + ["recovery_rate", "time_to_recover_s", "peak_deviation_m"]
    per_group: dict[str, list[float]] = {k: [] for k in keys}
    for g in range(groups):
        ds = [d for d in drives if d["group"] == g]
        if not ds:
            continue
        for k in SUMMARY_METRICS:
            vals = [float(d[k]) for d in ds if d[k] is not None]
            per_group[k].append(float(np.mean(vals)) if vals else None)
        pushes = [p for d in ds for p in d["pushes"]]
        if pushes:
            per_group["recovery_rate"].append(float(np.mean([p["recovered"] for p in pushes])))
            ttr = [p["time_to_recover_s"] for p in pushes if p["time_to_recover_s"] is not None]
            per_group["time_to_recover_s"].append(float(np.mean(ttr)) if ttr else None)
            per_group["peak_deviation_m"].append(float(np.mean([p["peak_deviation_m"] for p in pushes])))
    for k, vals in per_group.items():
        if vals:
            out[k] = M.aggregate(vals)
    return out


def summarise_per_scenario(drives: list[dict], scenarios, groups: int) -> dict:
    """``summarise`` of each scenario's drives."""
    return {sc: summarise([d for d in drives if d["scenario"] == sc], groups) for sc in scenarios}


def _write_recordings(cfg: EvalConfig, agent_info: dict, recorded: list, camera_names: list[str]) -> dict:
    """The mp4s and the .rrd of the recorded drives; returns where they went (for results.json)."""
    from wmgen.eval import recording

    kind = agent_info["kind"]
    out: dict = {"drives": [k for k, _, _ in recorded]}
    if cfg.video_dir:
        out["videos"] = [
            str(recording.write_drive_video(Path(cfg.video_dir) / f"{recording.drive_name(k, d)}.mp4", kind, d, f))
            for k, d, f in recorded
        ]
    if cfg.rerun:
        out["rerun"] = str(recording.write_rerun(cfg.rerun, kind, recorded, camera_names))
    return out


def check_outputs(cfg: EvalConfig, overwrite: bool = False) -> None:
    """The output policy of an evaluation (``wmgen.fileio``), before any drive: the results file,
    the video folder and the .rrd. With ``overwrite`` existing ones may be replaced; never a
    directory for a file, nor anything inside a dataset or checkpoint folder."""
    from wmgen.fileio import check_output, check_output_dir

    check_output(cfg.out, overwrite)
    if cfg.video_dir:
        check_output_dir(cfg.video_dir, overwrite=overwrite)
    if cfg.rerun:
        check_output(cfg.rerun, overwrite)


def run_eval(cfg: EvalConfig) -> dict:
    """Drive the plan and write ``cfg.out`` (existing outputs are replaced: callers that must not
    replace them call ``check_outputs`` first, as ``wmgen eval`` does)."""
    from wmgen.sim.disturbance import parse_disturbances
    from wmgen.sim.scenarios import get_scenario

    check_outputs(cfg, overwrite=True)  # a directory, a dataset/checkpoint folder, unwritable: fail now

    for sc in cfg.scenarios:
        get_scenario(sc)
    parse_disturbances(cfg.disturb)
    from wmgen.sim.config import SENSOR_PRESETS

    agent_info: dict = {"kind": "expert"}
    cameras = [c.name for c in SENSOR_PRESETS["small"].cameras]  # what the expert's recordings show
    if cfg.checkpoint is not None:
        from wmgen.model.pretrained import load_world_model

        _, meta = load_world_model(cfg.checkpoint)  # fails early, with a named error, on a bad checkpoint
        agent_info = {"kind": meta["config"]["mode"], "checkpoint": meta["path"], "provenance": meta["provenance"]}
        cameras = [c["name"] for c in (meta.get("sensors") or {}).get("cameras", [])] or cameras
    plan = plan_drives(cfg)
    t0 = time.perf_counter()
    record = set()
    if cfg.video_dir or cfg.rerun:
        from wmgen.eval.recording import recorded_indices

        record = set(recorded_indices(len(cfg.scenarios), cfg.episodes, cfg.seeds, cfg.record_drives))
    tasks = [(e, cfg.steps, cfg.disturb, i in record) for i, e in enumerate(plan)]
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc=f"eval {agent_info['kind']}", unit="drive", dynamic_ncols=True)
    drives, recorded = [], []

    def collect(done: tuple[dict, dict | None]) -> None:
        drive, frames = done
        if frames is not None:
            recorded.append((len(drives), drive, frames))
        drives.append(drive)
        if bar is not None:
            bar.update(1)

    if cfg.workers <= 0:
        _init_worker(cfg.checkpoint)
        for task in tasks:
            collect(_run(task))
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                 initargs=(cfg.checkpoint,)) as pool:
            for done in pool.map(_run, tasks):
                collect(done)
    if bar is not None:
        bar.close()
    recordings = _write_recordings(cfg, agent_info, recorded, cameras) if recorded else {}
    result = {
        "format": "wmgen-eval-v1",
        "config": asdict(cfg),
        "agent": agent_info,
        "wall_s": time.perf_counter() - t0,
        "summary": summarise(drives, cfg.seeds),
        "per_scenario": summarise_per_scenario(drives, cfg.scenarios, cfg.seeds),
        "drives": drives,
        **({"recordings": recordings} if recordings else {}),
    }
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result)
    return result
