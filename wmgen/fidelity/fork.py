"""One drive of ``wmgen fidelity``: the expert drives, the world is forked at each start, and
every plan runs in imagination and in the fork.

Timing (frames at 10 Hz). A start t0 is a rendered frame of the drive: the posterior has
observed frames t0 − warmup + 1 .. t0, and the plan's step 0 is the action applied at t0.
The fork is taken after frame t0 is rendered and before its action is applied (the hook of
``record_drive``), with a copy of the sensor-noise generator, so the fork under the expert's
actions renders the drive's own frames t0 + 1, t0 + 2, ... exactly (``replay``).

Imagination from t0: s_t0 and H_t0−1 are the posterior's; H_t0 = GRU(H_t0−1, s_t0, p_0) with
the plan's first action p_0; the prior then rolls forward, imagined step k (0-based) being the
state at frame t0 + k + 1, the policy proposing and the plan deciding each next action. Frame
index j of a ``Future`` is frame t0 + j: j = 0 is the last real frame (the model's entry is
its posterior reconstruction), j ≥ 1 are imagined.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from wmgen.fidelity.plans import Plan, ram_action
from wmgen.fidelity.scores import CameraWarp, CollisionReader, frame_scores, warp_bev
from wmgen.model.world_model import LatentState
from wmgen.report.analysis import ego_footprint
from wmgen.sim.drive import relative_motion
from wmgen.studio.decoding import decode_latents, reference_frame
from wmgen.studio.episodes import RealEpisode, drive_fresh, model_batch

PREDICTORS = ("model", "frozen", "ego_warp")
"""What is scored against the simulator: the decoded imagination and the two baselines."""


@dataclass
class Future:
    """Frames t0 .. t0 + K of one plan: camera (K+1, NCAM, H, W, 3) uint8, BEV (K+1, Hb, Wb), and
    where there is one the range scan in the model's grid (K+1, 3, Gh, Gw): return, free space,
    range rate [m/s] (``GridGeometry.range_raster``'s planes; a model's decoded ones are
    probabilities)."""

    rgb: np.ndarray
    bev: np.ndarray
    scan: np.ndarray | None = None


@dataclass
class SimFuture(Future):
    crashed: np.ndarray | None = None  # (K+1,) bool
    on_road: np.ndarray | None = None  # (K+1,) bool
    motion: np.ndarray | None = None  # (K+1, 3) pose of frame t0 + j in the ego frame of t0: dx, dy [m], dyaw [rad]
    ranges: np.ndarray | None = None  # (K+1, 2, R) the simulator's range scan and range rate, where rendered


def simulate(world, rng, suite, appearance: str, first: dict, steps: int, act) -> tuple[SimFuture, np.ndarray]:
    """Step ``world`` (a fork, consumed) ``steps`` times with ``act(j, world)`` → action,
    rendering after each step with the noise generator ``rng`` (a copy, consumed); frame 0 is
    ``first`` (the rendered fork frame: rgb, bev). Returns the future and the actions (K, 2)."""
    pose0 = np.asarray(world.ego_pose, np.float64)
    rgb, bev, crashed, on_road, motion = [first["rgb"]], [first["bev"]], [False], [True], [np.zeros(3)]
    ranges = [np.stack([first["range"], first["range_rate"]])] if first.get("range") is not None else None
    actions = []
    for j in range(steps):
        a = np.asarray(act(j, world), np.float32)
        actions.append(a)
        r = world.step(a)
        obs = suite.render(world.scene_state(), appearance, rng)
        rgb.append(obs["rgb"])
        bev.append(obs["bev"])
        if ranges is not None:
            ranges.append(np.stack([obs["range"], obs["range_rate"]]))
        crashed.append(r.crashed)
        on_road.append(r.on_road)
        m = relative_motion(pose0, np.asarray(world.ego_pose, np.float64))
        motion.append(np.array([m[0], m[1], m[5]]))
    world.close()
    return SimFuture(rgb=np.stack(rgb), bev=np.stack(bev).astype(np.uint8), crashed=np.asarray(crashed),
                     on_road=np.asarray(on_road), motion=np.stack(motion),
                     ranges=None if ranges is None else np.stack(ranges).astype(np.float32)), np.stack(actions)


class DriveForks:
    """The expert's drive of one (scenario, seed, appearance) with a fork at each start frame:
    ``starts`` is a list of frames, or a callable ``(t, world, taken) -> bool`` deciding at each
    rendered frame (``taken``: the start frames chosen so far)."""

    def __init__(self, scenario: str, seed: int, appearance: str, sensors, starts, steps: int) -> None:
        self.snapshots: dict[int, tuple] = {}
        choose = starts if callable(starts) else (lambda t, world, taken, wanted=frozenset(starts): t in wanted)

        def hook(t, world, rng) -> None:
            if choose(t, world, sorted(self.snapshots)):
                self.snapshots[t] = (world.fork(), copy.deepcopy(rng))

        self.episode: RealEpisode = drive_fresh(scenario, seed, steps, sensors, appearance, on_frame=hook)

    def starts(self, horizon: int) -> list[int]:
        """The start frames whose whole future (``horizon`` frames) the expert drove on."""
        return sorted(t for t in self.snapshots if t + horizon < self.episode.frames)

    def fork(self, t0: int) -> tuple:
        """A fresh (world, noise generator) at frame t0, leaving the snapshot untouched."""
        world, rng = self.snapshots[t0]
        return world.fork(), copy.deepcopy(rng)


class ImaginationScorer:
    """Runs plans from the starts of a drive in the model and in the simulator and scores them."""

    def __init__(self, model, decoder, sensors, warmup: int, horizon_steps: dict[str, int],
                 reader: CollisionReader, steps_diffusion: int | None = None) -> None:
        from wmgen.sim.sensors import SensorSuite

        self.model, self.decoder, self.sensors = model, decoder, sensors
        self.warmup = warmup
        self.horizons = dict(horizon_steps)  # label ("0.5", "1") -> frames after t0
        self.k = max(self.horizons.values())
        self.reader = reader
        self.steps_diffusion = steps_diffusion
        self.suite = SensorSuite(sensors)
        cams = sensors.cameras
        self.camera_warps = [CameraWarp(c.intrinsics(), c.extrinsics(), c.height, c.width, c.max_distance)
                             for c in cams]

    # ------------------------------------------------------------------ imagination
    def warm_up(self, ep: RealEpisode, t0: int):
        """The posterior means over frames t0 − warmup + 1 .. t0 (the actions the drive applied)."""
        batch = model_batch(ep, t0 - self.warmup + 1, t0 + 1)
        with torch.no_grad():
            return self.model.observe(self.model.encode(batch), batch["applied_action"], sample=False)

    def imagine(self, ep: RealEpisode, t0: int, rollout, plan: Plan,
                commanded: np.ndarray | None = None) -> tuple[Future, np.ndarray]:
        """Decoded frames t0 .. t0 + K under ``plan`` (or the ``commanded`` actions (K, 2) at
        frames t0 .. t0+K−1) and the actions (K, 2) it applied."""
        model, k = self.model, self.k
        s0, h_prev, a_policy = rollout.states[:, -1], rollout.histories[:, -1], rollout.actions[:, -1]
        with torch.no_grad():
            if commanded is not None:
                given = torch.from_numpy(np.ascontiguousarray(commanded, dtype=np.float32))[None]  # (1, K, 2)
                p0 = given[:, 0]
                later = torch.cat([given[:, 1:], given[:, -1:]], 1)  # imagined step i applies plan step i+1
            else:
                script = plan.action_script()
                p0 = script(0, a_policy)

                def later(i: int, proposed: torch.Tensor) -> torch.Tensor:
                    return script(i + 1, proposed)

            speed = None if rollout.speeds is None else rollout.speeds[:, -1]
            route = None if rollout.routes is None else rollout.routes[:, -1]
            state = LatentState(model.history_step(h_prev, s0, p0), s0, p0, speed, route=route)
            r = model.imagine(state, k, actions=later)
            z0 = torch.cat([s0, h_prev], -1)[:, None]  # the last real frame's posterior latent
            latents = torch.cat([z0, r.latents], 1)  # (1, K+1, L)
            actions = torch.cat([p0[:, None], r.actions[:, : k - 1]], 1)[0].numpy()  # (K, 2)
        gen = torch.Generator().manual_seed(int(ep.seed or 0) * 1009 + t0)
        dec = decode_latents(self.decoder, latents, steps=self.steps_diffusion, generator=gen,
                             reference=reference_frame(ep.rgb[0]))
        rgb = (dec.rgb[0].permute(0, 1, 3, 4, 2).numpy() * 255.0 + 0.5).astype(np.uint8)  # (K+1, NCAM, H, W, 3)
        scan = None
        if model.scan_head is not None:  # the range planes the states hold, s_t0 first
            with torch.no_grad():
                scan = model.decode_scan(torch.cat([s0[:, None], r.states], 1))[0].numpy()
        return Future(rgb=rgb, bev=dec.bev[0].numpy().astype(np.uint8), scan=scan), actions.astype(np.float32)

    # ------------------------------------------------------------------ baselines and scores
    def baselines(self, ep: RealEpisode, t0: int, sim: SimFuture) -> dict[str, Future]:
        """frozen: frame t0 repeated; ego_warp: frame t0 moved by the simulator's ego-motion. With
        a range scan, the same for the scan's planes in the grid."""
        n = sim.bev.shape[0]
        frozen = Future(rgb=np.repeat(ep.rgb[t0][None], n, 0), bev=np.repeat(ep.bev[t0][None], n, 0))
        warped_rgb = np.stack([np.stack([w(ep.rgb[t0][c], m) for c, w in enumerate(self.camera_warps)])
                               for m in sim.motion])
        warped_bev = np.stack([warp_bev(ep.bev[t0], m, self.sensors.bev) for m in sim.motion])
        warped = Future(rgb=warped_rgb, bev=warped_bev)
        if sim.scan is not None:
            frozen.scan = np.repeat(sim.scan[:1], n, 0)
            geo = self.model.rssm.geometry
            with torch.no_grad():
                first = torch.from_numpy(sim.scan[:1]).expand(n, -1, -1, -1)
                warped.scan = geo.warp(first, torch.from_numpy(sim.motion.astype(np.float32))).numpy()
        return {"frozen": frozen, "ego_warp": warped}

    def true_scan(self, sim: SimFuture) -> np.ndarray | None:
        """The simulator's range scans rasterised into the model's grid (K+1, 3, Gh, Gw), rate in
        m/s; None unless the model has a scan head and the sensors a range scan."""
        if sim.ranges is None or self.model.scan_head is None:
            return None
        r = torch.from_numpy(sim.ranges)
        with torch.no_grad():
            return self.model.rssm.geometry.scan_planes(r[:, 0], r[:, 1], self.model.cfg.range_max_m).numpy()

    def score(self, ep: RealEpisode, t0: int, plan: Plan, imagined: Future, sim: SimFuture,
              actions: np.ndarray) -> dict:
        """One fork's record: scores per horizon and predictor, and the collision reading."""
        sim.scan = self.true_scan(sim)
        futures = {"model": imagined, **self.baselines(ep, t0, sim)}
        scores = {
            label: {name: frame_scores(f.bev[j], sim.bev[j], f.rgb[j], sim.rgb[j], self.sensors.bev)
                    for name, f in futures.items()}
            for label, j in self.horizons.items()
        }
        if sim.scan is not None:
            near_rows = self.scan_near_rows()
            for label, j in self.horizons.items():
                for name, f in futures.items():
                    scores[label][name]["scan"] = scan_scores(f.scan[j], sim.scan[j], near_rows)
        footprint = ego_footprint(ep.bev[t0])
        crash = np.flatnonzero(sim.crashed[1:])
        off = np.flatnonzero(~sim.on_road[1:])
        reads = {name: self.reader.read(f.bev[1:], footprint) for name, f in {**futures, "truth": sim}.items()}
        return {
            "scenario": ep.scenario, "seed": int(ep.seed), "appearance": ep.appearance, "t0": int(t0),
            "plan": plan.name, "script": plan.script or plan.name, "pushed": plan.pushed,
            "actions": np.round(actions, 4).tolist(),
            "scores": scores,
            "collision": {
                "sim_step": int(crash[0]) + 1 if len(crash) else None,
                "off_road_step": int(off[0]) + 1 if len(off) else None,
                # per predictor and frame t0+1 ..: gap to the nearest vehicle and TTC ahead (None = none)
                "reading": {name: {key: [_num(v) for v in r[key]] for key in ("gap_m", "ttc_s")}
                            for name, r in reads.items()},
            },
        }

    def run_drive(self, forks: DriveForks, plans: tuple[Plan, ...], keep_frames: bool = False) -> list[dict]:
        """Every (start, plan) fork of one drive; with ``keep_frames`` each record carries its
        imagined and simulated frames under ``"frames"`` (for clips; not JSON)."""
        ep, out = forks.episode, []
        for t0 in forks.starts(self.k):
            if t0 - self.warmup + 1 < 0:
                continue
            rollout = self.warm_up(ep, t0)
            first = {"rgb": ep.rgb[t0], "bev": ep.bev[t0]}
            if ep.range_scan is not None:
                first.update(range=ep.range_scan[t0], range_rate=ep.range_rate[t0])
            for plan in plans:
                world, rng = forks.fork(t0)
                sim_args = (world, rng, self.suite, ep.appearance, first, self.k)
                if plan.is_ram:  # the simulator's controller decides; imagination is told what it did
                    sim, actions = simulate(*sim_args, lambda j, w: ram_action(w))
                    imagined, _ = self.imagine(ep, t0, rollout, plan, commanded=actions)
                else:
                    commanded = ep.applied_action[t0:t0 + self.k] if plan.is_replay else None
                    imagined, actions = self.imagine(ep, t0, rollout, plan, commanded)
                    sim, _ = simulate(*sim_args, lambda j, w, acts=actions: acts[j])
                rec = self.score(ep, t0, plan, imagined, sim, actions)
                if keep_frames:
                    rec["frames"] = {"imagined": imagined, "sim": sim}
                out.append(rec)
        return out


    def scan_near_rows(self) -> int:
        """The grid rows (from the far end) that lie beyond the BEV's reach ahead: the far field."""
        g = self.model.cfg.grid
        bev = self.sensors.bev
        reach = bev.ego_row * bev.size * bev.resolution
        return max(0, min(g.rows, int(np.floor((g.ahead_m - reach) / g.cell_m))))


def scan_scores(pred: np.ndarray, true: np.ndarray, far_rows: int) -> dict:
    """Counts of one predicted scan raster (3, Gh, Gw) against the simulator's: cells with a
    return (a prediction's above ½) as intersection and union, over the grid and over its first
    ``far_rows`` rows (beyond the BEV), and the range rate's absolute error summed over the true
    return cells (a predictor's rate where it has none is 0)."""
    p, t = pred[0] > 0.5, true[0] > 0.5
    err = np.abs(pred[2] - true[2])[t]
    return {"inter": int((p & t).sum()), "union": int((p | t).sum()),
            "far_inter": int((p & t)[:far_rows].sum()), "far_union": int((p | t)[:far_rows].sum()),
            "rate_abs_sum": round(float(err.sum()), 4), "rate_n": int(t.sum())}


def _num(x: float) -> float | None:
    return round(float(x), 3) if np.isfinite(x) else None
