"""The viewer's app: one person's episode, its imagined future and its timeline — no browser.

A ``ViewerSession`` owns a ``SessionState`` (a dataclass) and a shared, read-only
world model with its decoders. Flow:

1. ``start_recorded(data_dir, drive)`` or ``start_fresh(scenario, seed)`` loads a real
   episode and warms the posterior up on its first ``warmup`` frames
   (``WorldModel.observe`` with posterior means): timeline steps 0..warmup-1 are
   ``kind="real"``.
2. ``step(command)`` imagines one step with the prior from the step under the cursor:
   the command's action a_t is applied at the cursor's state s_t, so
   H_t = GRU(H_{t-1}, s_t) and s_{t+1} = mean of p(s_{t+1} | H_t, a_t). The new step's
   frames are decoded on demand (``frame``). Commands: the policy's own action, a
   manual (steering°, acceleration) or a push (steering held, the policy's
   acceleration). ``queue_push`` schedules the paper's disturbance — 3 steps at ±30°
   — followed by policy steps, consumed by the next ``step()`` calls.
   ``Command("observe")`` instead follows the recording: the drive's applied action
   a_t and the posterior mean of q(s_{t+1} | o_{t+1}, H_t, a_t) on the real frame t+1
   (``can_observe``: while the episode has one); the step is ``kind="observed"`` and sits
   at the recorded pose.
3. ``scrub(i)`` moves the cursor back; stepping from there (or ``branch()``) cuts the
   timeline after the cursor. The cut future is kept in ``state.branches`` (newest
   last, at most ``MAX_BRANCHES``) and ``restore_branch(k)`` swaps it back in.
4. ``reset()`` returns to the end of the warm-up of the same episode.

Shown per step (``StepRecord``): the command that produced it, the policy's suggestion
next to the applied action,
the prior's uncertainty (mean std of p over the state), and KL(q ‖ p) whenever the
recorded episode has a real frame at that time (for imagined steps: the posterior of
the real frame given the imagined history), the ego pose (real: recorded; imagined:
``frames.bicycle_step`` of the applied action) and the speed.

Frames: camera RGB (NCAM, H, W, 3) uint8 and BEV class ids (Hb, Wb), decoded from
z_t = [s_t, H_{t-1}] by the chosen decoder (or any other, ``decoded(i, decoder=...)``, as
the viewer's A/B mode does) and cached per (decoder, steps, index); ``ms_per_frame(name)``
is the median wall time of that decoder's recent decodes.

Truth (fresh episodes only): ``truth(i)`` is what the simulator does under the same applied
actions — a fork of the drive's world at the last real step, stepped with the applied
actions since (``viewer.truth``); ``truth_agreement(i)`` scores the decoded BEV against it.
A recorded episode has no simulator: ``has_truth`` is False and ``truth`` raises.

Not thread-safe: the server gives each client its own session and worker thread.
"""

from __future__ import annotations

import itertools
import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import torch
from wmgen.viewer import frames as fr

from wmgen.errors import WmgenError
from wmgen.model.rssm import gaussian_kl
from wmgen.model.world_model import WorldModel

MAX_BRANCHES = 8
MAX_STEPS = 600  # timeline length cap (60 s of imagination): bounds memory per client
PUSH_DEG = 30.0  # the paper's disturbance: 30° ...
PUSH_STEPS = 3  # ... for 3 frames at 10 Hz
RECOVERY_STEPS = 20  # policy steps queued after a push: 2 s to watch the recovery
_UIDS = itertools.count()  # unique ids of step records: the decoded-frame cache's key
TAPS = {  # on-screen buttons: one imagined step of this (steering°, acceleration)
    "left": (15.0, 0.0),
    "right": (-15.0, 0.0),
    "accelerate": (0.0, 0.6),
    "brake": (0.0, -1.0),
}


COMMAND_KINDS = ("policy", "manual", "push", "observe")
DECODE_TIMES = 32  # decode wall times kept per decoder for ``ms_per_frame``


@dataclass(frozen=True)
class Command:
    """What drives one imagined step. kind: "policy" | "manual" | "push"."""

    kind: str = "policy"  # or "observe": the recorded action and the posterior on the real frame
    steer_deg: float = 0.0  # manual/push: front-wheel angle, + = left, within ±45°
    accel: float = 0.0  # manual: acceleration action in [-1, 1] (×5 m/s²)
    label: str = field(default="", compare=False)  # what the person pressed, for the status line

    def __post_init__(self) -> None:
        if self.kind not in COMMAND_KINDS:
            raise ValueError(
                f"command kind must be one of {', '.join(COMMAND_KINDS)}, got {self.kind!r}"
            )
        if not (math.isfinite(self.steer_deg) and abs(self.steer_deg) <= 45.0):
            raise ValueError(f"steering must be within ±45°, got {self.steer_deg}")
        if not (math.isfinite(self.accel) and abs(self.accel) <= 1.0):
            raise ValueError(f"acceleration must be within [-1, 1], got {self.accel}")


@dataclass
class StepRecord:
    """One step of the timeline (time t of the episode)."""

    t: int
    kind: str  # "real" (posterior warm-up), "imagined" (prior) or "observed" (posterior after it)
    state: torch.Tensor  # s_t (1, S)
    history: torch.Tensor  # H_{t-1} (1, Hd)
    policy_action: np.ndarray  # π(s_t) (2,), the policy's suggestion at t
    prior_std: float  # mean std of p(s_t | ·) over the state (nan without a prior)
    kl: float  # KL(q_t ‖ p_t) in nats while a real frame exists at t, else nan
    pose: np.ndarray  # (x, y, yaw) world frame [m, rad]
    speed: float  # m/s
    applied: np.ndarray | None = None  # a_t that led to step t+1 (None at the timeline's end)
    source: str = "posterior"  # what produced this step: posterior | policy | manual | push | observe
    command: Command | None = None  # the command that produced it (None: the warm-up)
    route: torch.Tensor | None = None  # route raster (1, 1, Hb, Wb) the grid policy read (policy_route)
    uid: int = field(default_factory=lambda: next(_UIDS))

    @property
    def latent(self) -> torch.Tensor:
        """z_t = [s_t, H_{t-1}] (1, L): the decoders' input."""
        return torch.cat([self.state, self.history], dim=-1)


@dataclass
class SessionState:
    """Everything one viewer client owns (the model and decoders are shared)."""

    episode: object | None = None  # wmgen.studio.episodes.RealEpisode
    obs: torch.Tensor | None = None  # (1, T, O) encoded real frames
    warmup: int = 0
    steps: list[StepRecord] = field(default_factory=list)
    cursor: int = -1
    branches: list[list[StepRecord]] = field(default_factory=list)
    pending: list[Command] = field(default_factory=list)
    decoder: str = "stylegan"
    diffusion_steps: int | None = None
    cache: dict = field(default_factory=dict)  # (decoder, steps, record uid) -> (rgb, bev)
    decode_ms: dict = field(default_factory=dict)  # decoder -> deque of recent decode times [ms]
    truth: object | None = None  # viewer.truth.SimulatorTruth of a fresh episode, else None


class ViewerSession:
    """One client's episode; see the module docstring. ``decoders`` maps name -> Decoder."""

    def __init__(
        self, model: WorldModel, decoders: dict, sensors: dict | None = None, warmup: int = 4,
        titles: dict | None = None,
    ) -> None:
        if model.cfg.mode == "bc":
            raise WmgenError(
                "this checkpoint is a behaviour-cloning run (mode bc): it has no prior, so there "
                "is nothing to imagine; give a world-model checkpoint (mode wm), e.g. "
                "checkpoints/small-bev-wm"
            )
        if not decoders:
            raise ValueError("ViewerSession needs at least one decoder")
        if warmup < 1:
            raise ValueError(f"warmup must be >= 1 real frame, got {warmup}")
        self.model, self.decoders = model, dict(decoders)
        # short decoder names for picture titles (exports); the dictionary key otherwise
        self.titles = {name: (titles or {}).get(name, name) for name in self.decoders}
        self.sensors, self.warmup = sensors, warmup
        self.state = SessionState(decoder=next(iter(self.decoders)))

    # ------------------------------------------------------------------ starting an episode

    def start_recorded(self, data_dir, drive_index: int) -> None:
        from wmgen.studio.episodes import load_recorded

        self._start(load_recorded(data_dir, drive_index))

    def start_fresh(self, scenario: str = "highway", seed: int = 0, steps: int = 60,
                    appearance: str | None = None) -> None:  # fmt: skip
        """Drive ``scenario``/``seed`` with the expert now (``steps`` real frames) and warm up;
        the world is snapshotted at each warm-up frame for ``truth``."""
        from wmgen.viewer.truth import SimulatorTruth

        from wmgen.fidelity.fork import DriveForks

        if self.sensors is None:
            raise WmgenError(
                "the checkpoint has no sensor config: a fresh drive cannot be rendered for it"
            )
        frames = max(steps, self.warmup)
        forks = DriveForks(
            scenario, seed, appearance or "clear", self.sensors, list(range(self.warmup)), frames
        )
        self._start(forks.episode)
        self.state.truth = SimulatorTruth(forks, self.sensors, max_cached=4 * MAX_STEPS)

    @torch.no_grad()
    def _start(self, ep) -> None:
        from wmgen.studio.episodes import check_model_shapes, check_sensors, model_batch

        check_sensors(ep, self.sensors)
        check_model_shapes(ep, self.model)
        if ep.frames < self.warmup:
            raise WmgenError(
                f"episode {ep.source} has {ep.frames} frames, fewer than the warm-up "
                f"({self.warmup})"
            )
        batch = model_batch(ep)
        obs = self.model.encode(batch)  # (1, T, O)
        w = self.warmup
        roll = self.model.observe(obs[:, :w], batch["applied_action"][:, :w], sample=False)  # what the drive executed
        kl = gaussian_kl(roll.posterior, roll.prior)[0]  # (w,)
        st = self.state
        if st.truth is not None:
            st.truth.close()
        st.episode, st.obs, st.warmup, st.cache, st.truth = ep, obs, w, {}, None
        st.decode_ms = {}
        st.branches, st.pending = [], []
        st.steps = [
            StepRecord(
                t=t, kind="real", state=roll.states[:, t], history=roll.histories[:, t],
                policy_action=roll.actions[0, t].numpy().copy(),
                prior_std=float(roll.prior.std[0, t].mean()), kl=float(kl[t]),
                pose=ep.ego_pose[t].astype(np.float64), speed=float(ep.speed[t]),
                applied=ep.applied_action[t].copy() if t < w - 1 else None,
                route=None if roll.routes is None else roll.routes[:, t],
            )
            for t in range(w)
        ]
        st.cursor = w - 1

    def close(self) -> None:
        """Let go of the episode, its timeline, frames and simulator fork (the client left)."""
        if self.state.truth is not None:
            self.state.truth.close()
        self.state = SessionState(decoder=self.state.decoder)

    def _need_episode(self) -> SessionState:
        if self.state.episode is None:
            raise WmgenError("no episode yet: start a recorded or fresh episode first")
        return self.state

    def reset(self) -> None:
        """Back to the end of the warm-up of the same episode (imagined steps dropped)."""
        st = self._need_episode()
        st.steps, st.cursor, st.pending, st.branches = st.steps[: st.warmup], st.warmup - 1, [], []
        st.steps[-1].applied = None

    # ------------------------------------------------------------------ imagination

    def queue_push(
        self,
        angle_deg: float = PUSH_DEG,
        push_steps: int = PUSH_STEPS,
        recovery_steps: int = RECOVERY_STEPS,
    ) -> None:
        """Schedule a push (steering held at ``angle_deg``) then ``recovery_steps`` policy steps."""
        side = "left" if angle_deg >= 0 else "right"
        push = Command("push", angle_deg, label=f"push {abs(angle_deg):.0f}° {side}")  # validates
        self._need_episode().pending = [push] * push_steps + [
            Command("policy", label="policy, after the push")
        ] * recovery_steps

    def can_observe(self, i: int | None = None) -> bool:
        """Whether a step from step ``i`` (default the cursor) can observe: the episode has a
        real frame at the time after it."""
        st = self._need_episode()
        return st.steps[st.cursor if i is None else i].t + 1 < st.episode.frames

    @torch.no_grad()
    def step(self, command: Command | None = None) -> StepRecord:
        """Imagine one step from the cursor (queued push steps go first). Returns the new step."""
        st = self._need_episode()
        if st.pending:
            command = st.pending.pop(0)
        command = command or Command("policy")
        if command.kind == "observe" and not self.can_observe():  # before the timeline is cut
            raise WmgenError(
                f"nothing to observe at t = {self.current.t + 1}: the recording ends at "
                f"t = {st.episode.frames - 1}; imagine from here"
            )
        if st.cursor < len(st.steps) - 1:
            self.branch()
        if len(st.steps) >= MAX_STEPS:
            raise WmgenError(
                f"the timeline is full ({MAX_STEPS} steps): reset or scrub back and branch"
            )
        cur = st.steps[-1]
        if command.kind == "observe":
            return self._observe_step(cur, command)
        if command.kind == "policy":
            a = cur.policy_action
        elif command.kind == "push":
            a = np.array([command.steer_deg / 45.0, cur.policy_action[1]])
        else:
            a = np.array([command.steer_deg / 45.0, command.accel])
        a = np.clip(np.asarray(a, np.float32), -1.0, 1.0)
        cur.applied = a
        at = torch.from_numpy(a)[None]  # (1, 2)
        m = self.model
        h = m.history_step(cur.history, cur.state, at)  # H_t
        v = torch.tensor([[cur.speed]], dtype=torch.float32)
        route = m.route_step(cur.route, at, v)  # the route moves with the ego like the history
        prior, h, _ = m.prior_step(h, at, v)  # p(s_{t+1} | H_t, a_t); the grid: H_t moved by the bicycle
        s = prior.mean
        t = cur.t + 1
        kl = math.nan
        ep = st.episode
        if t < ep.frames:  # a real frame to compare with: posterior of it given the imagined past
            post = m.posterior_step(st.obs[:, t], h, at)
            kl = float(gaussian_kl(post, prior)[0])
        pose, speed = fr.bicycle_step(cur.pose, cur.speed, a)
        rec = StepRecord(
            t=t, kind="imagined", state=s, history=h,
            policy_action=m.policy_action(s, h, torch.tensor([[speed]], dtype=torch.float32), route)[0].numpy().copy(),
            prior_std=float(prior.std.mean()), kl=kl, pose=pose, speed=speed, source=command.kind, route=route,
            command=command,
        )  # fmt: skip
        st.steps.append(rec)
        st.cursor = len(st.steps) - 1
        return rec

    def _observe_step(self, cur: StepRecord, command: Command) -> StepRecord:
        """One step on the recording: a_t = the drive's applied action, s_{t+1} = the posterior
        mean on the real frame t+1, the recorded pose and speed at t+1."""
        st, m, ep = self.state, self.model, self.state.episode
        t = cur.t + 1  # step() checked that the recording has frame t
        a = np.clip(np.asarray(ep.applied_action[cur.t], np.float32), -1.0, 1.0)
        cur.applied = a
        at = torch.from_numpy(a)[None]  # (1, 2)
        h = m.history_step(cur.history, cur.state, at)  # H_t
        v = torch.tensor([[cur.speed]], dtype=torch.float32)
        prior, h, _ = m.prior_step(h, at, v)  # p(s_{t+1} | H_t, a_t): what imagination would say
        real = st.obs[:, t]
        post = m.posterior_step(real, h, at)  # q(s_{t+1} | o_{t+1}, H_t, a_t)
        route = getattr(real, "route", None) if cur.route is not None else None  # the grid's own
        speed = float(ep.speed[t])
        s = post.mean
        rec = StepRecord(
            t=t, kind="observed", state=s, history=h,
            policy_action=m.policy_action(s, h, torch.tensor([[speed]], dtype=torch.float32), route)[0].numpy().copy(),
            prior_std=float(prior.std.mean()), kl=float(gaussian_kl(post, prior)[0]),
            pose=ep.ego_pose[t].astype(np.float64), speed=speed, source="observe", route=route,
            command=command,
        )  # fmt: skip
        st.steps.append(rec)
        st.cursor = len(st.steps) - 1
        return rec

    def run_pending(self) -> int:
        """Run every queued step now; returns how many ran."""
        n = 0
        while self.state.pending:
            self.step()
            n += 1
        return n

    # ------------------------------------------------------------------ timeline

    def scrub(self, i: int) -> StepRecord:
        """Put the cursor on step ``i`` (0 .. len-1); the steps after it stay until a new step."""
        st = self._need_episode()
        if not isinstance(i, (int, np.integer)) or not 0 <= i < len(st.steps):
            raise ValueError(f"scrub: step {i!r} is outside the timeline 0..{len(st.steps) - 1}")
        st.cursor, st.pending = int(i), []
        return st.steps[st.cursor]

    def branch(self) -> None:
        """Cut the timeline after the cursor; the cut future is kept in ``state.branches``."""
        st = self._need_episode()
        if st.cursor < st.warmup - 1:
            raise WmgenError(
                f"cannot branch at step {st.cursor}: the warm-up runs on real frames up to step "
                f"{st.warmup - 1}; scrub to step {st.warmup - 1} or later"
            )
        if st.cursor < len(st.steps) - 1:
            st.branches.append(st.steps)
            del st.branches[:-MAX_BRANCHES]
            st.steps = st.steps[: st.cursor + 1]
            # the cursor's record is shared with the kept branch: copy before changing it
            st.steps[-1] = _copy_record(st.steps[-1])
            st.steps[-1].applied = None

    def restore_branch(self, k: int = -1) -> None:
        """Swap branch ``k`` (default the newest) back in; the current future becomes a branch."""
        st = self._need_episode()
        if not st.branches:
            raise WmgenError("there is no branch to restore")
        try:
            steps = st.branches.pop(k)
        except IndexError:
            raise ValueError(
                f"branch {k} does not exist; there are {len(st.branches) + 1}"
            ) from None
        st.branches.append(st.steps)
        st.steps, st.cursor = steps, len(steps) - 1

    @property
    def current(self) -> StepRecord:
        st = self._need_episode()
        return st.steps[st.cursor]

    # ------------------------------------------------------------------ frames

    def set_decoder(self, name: str, steps: int | None = None) -> None:
        self._check_decoder(name)
        if steps is not None and steps < 1:
            raise ValueError(f"diffusion steps must be >= 1, got {steps}")
        self.state.decoder, self.state.diffusion_steps = name, steps

    def _check_decoder(self, name: str) -> None:
        if name not in self.decoders:
            raise ValueError(
                f"unknown decoder {name!r}; this viewer has: {', '.join(self.decoders)}"
            )

    def ms_per_frame(self, name: str | None = None) -> float | None:
        """Median wall time [ms] of decoder ``name``'s (default the chosen one's) recent frames
        (cache hits not counted); None before its first."""
        times = self.state.decode_ms.get(self.state.decoder if name is None else name)
        return float(np.median(times)) if times else None

    @torch.no_grad()
    def decoded(
        self, i: int | None = None, decoder: str | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Decoded camera RGB (NCAM, H, W, 3) uint8 and BEV ids (Hb, Wb) uint8 of step ``i``, by
        ``decoder`` (a key of ``decoders``; default the chosen one).

        A decoder that streams (``Decoder.streams``) renders the timeline step after step, each
        frame after the frames it drew before: its stream after each step is cached beside the
        frame, so the next step costs one push. A step whose stream before it is not cached within
        ``context_frames + 1`` steps (another decoder or step count chosen late in the timeline,
        a scrub back past evicted entries) starts a fresh stream that many steps earlier, so a
        frame costs at most ``context_frames + 2`` pushes; a frame once drawn is kept. Any other
        decoder decodes the last ``context_frames + 1`` latents as a clip."""
        from wmgen.studio.decoding import reference_frame

        st = self._need_episode()
        i = st.cursor if i is None else i
        name = st.decoder if decoder is None else decoder
        self._check_decoder(name)
        decoder = self.decoders[name]
        steps = st.diffusion_steps if decoder.takes_steps else None

        def frame_key(j: int) -> tuple:  # a record's uid fixes every step before it, branches included
            return (name, steps, st.steps[j].uid)

        def keep(k: tuple, value) -> None:  # at most 4 * MAX_STEPS entries, the oldest dropped first
            st.cache[k] = value
            if len(st.cache) > 4 * MAX_STEPS:
                st.cache.pop(next(iter(st.cache)))

        if frame_key(i) in st.cache:
            return st.cache[frame_key(i)]
        started, drawn = time.perf_counter(), 1
        if decoder.streams:
            # the stream after step j is cached under (*frame_key(j), "stream"): go on from the latest
            # one before i, at most context_frames + 1 steps back
            first, warm = i, decoder.context_frames + 1
            while first > max(0, i - warm) and (*frame_key(first - 1), "stream") not in st.cache:
                first -= 1
            stream = st.cache.get((*frame_key(first - 1), "stream")) if first else None
            if stream is None:  # a fresh one continues from the episode's first real frame, if it takes one
                ref = reference_frame(st.episode.rgb[0])[None] if decoder.uses_reference else None
                stream = decoder.stream(steps=steps, reference=ref)  # ref (1, NCAM, 3, H, W)
            drawn = i + 1 - first
            for j in range(first, i + 1):
                stream = stream.fork()  # the cached state stays as it was
                frame = _last_frame(stream.push(st.steps[j].latent))  # z_t (1, L)
                if frame_key(j) not in st.cache:  # a frame once drawn is kept
                    keep(frame_key(j), frame)
                keep((*frame_key(j), "stream"), stream)
        else:
            k = decoder.context_frames + 1
            z = torch.stack([r.latent[0] for r in st.steps[max(0, i - k + 1) : i + 1]])[None]  # (1, k, L)
            keep(frame_key(i), _last_frame(_decode(decoder, z, steps, st.episode.rgb[0])))
        ms = 1000 * (time.perf_counter() - started) / max(1, drawn)
        st.decode_ms.setdefault(name, deque(maxlen=DECODE_TIMES)).append(ms)
        return st.cache[frame_key(i)]

    def real(self, i: int | None = None) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The recorded camera (NCAM, H, W, 3) and BEV ids at step ``i``'s time (Nones past
        the end of the recording)."""
        st = self._need_episode()
        t = st.steps[st.cursor if i is None else i].t
        ep = st.episode
        return (ep.rgb[t], ep.bev[t]) if t < ep.frames else (None, None)

    def frame(
        self, i: int | None = None, truth: bool = False, decoder: str | None = None
    ) -> dict:
        """Pictures of step ``i`` (default the cursor): decoded_rgb, decoded_bev (by ``decoder``,
        default the chosen one), real_rgb, real_bev as (h, w, 3) uint8 (real ones None past the
        recording; cameras side by side, the route blended into the real BEV). With ``truth``
        also truth_rgb and truth_bev, the simulator's (None for a recorded episode)."""
        from wmgen.studio.render import camera_strip

        st = self._need_episode()
        i = st.cursor if i is None else i
        rgb, bev = self.decoded(i, decoder)
        real_rgb, real_bev = self.real(i)
        route = st.episode.route[st.steps[i].t] if st.steps[i].t < st.episode.frames else None
        out = {
            "decoded_rgb": camera_strip(rgb),
            "decoded_bev": fr.colour_bev(bev),
            "real_rgb": None if real_rgb is None else camera_strip(real_rgb),
            "real_bev": None if real_bev is None else fr.colour_bev(real_bev, route),
        }
        if truth:
            sim = self.truth(i) if self.has_truth else None
            out["truth_rgb"] = None if sim is None else camera_strip(sim.rgb)
            out["truth_bev"] = None if sim is None else fr.colour_bev(sim.bev, sim.route)
        return out

    @property
    def has_scan(self) -> bool:
        """Whether the model reads a range scan back from its states (``grid.scan_head``)."""
        return self.model.scan_head is not None

    @torch.no_grad()
    def scan(self, i: int | None = None) -> dict:
        """The range scan in the grid at step ``i`` (default the cursor), coloured by
        ``frames.colour_scan``: decoded (what the state holds, imagined or observed) and real (the
        recorded scan rasterised, None past the recording or without a scan)."""
        if not self.has_scan:
            raise WmgenError("this model has no range-scan head (grid.scan_head): there is no scan to show")
        st = self._need_episode()
        rec = st.steps[st.cursor if i is None else i]
        model, g = self.model, self.model.cfg.grid
        ego = (min(g.rows - 1, int(g.ahead_m / g.cell_m)), g.cols // 2)
        decoded = model.decode_scan(rec.state)[0].numpy()
        real = None
        ep = st.episode
        if ep.range_scan is not None and rec.t < ep.frames:
            planes = model.rssm.geometry.scan_planes(torch.from_numpy(ep.range_scan[rec.t][None]),
                                                     torch.from_numpy(ep.range_rate[rec.t][None]),
                                                     model.cfg.range_max_m)[0].numpy()
            real = fr.colour_scan(planes, ego)
        return {"decoded_scan": fr.colour_scan(decoded, ego), "real_scan": real}

    def panel(self, i: int | None = None, size: int = 160) -> np.ndarray:
        """Step ``i`` as one studio ``frame_panel``: real camera | decoded RGB | real BEV | decoded
        BEV, the policy's and the applied action as bars, a caption (uncertainty, KL)."""
        from wmgen.studio.render import frame_panel

        st = self._need_episode()
        i = st.cursor if i is None else i
        rec = st.steps[i]
        rgb, bev = self.decoded(i)
        real_rgb, real_bev = self.real(i)
        route = st.episode.route[rec.t] if rec.t < st.episode.frames else None
        kl = "" if math.isnan(rec.kl) else f", KL(q||p) {rec.kl:.2f}"
        caption = (
            f"step {i} (t = {rec.t}, {rec.kind}, {rec.source}), prior std {rec.prior_std:.3f}{kl}, "
            f"speed {rec.speed:.1f} m/s"
        )
        return frame_panel(
            real_rgb,
            rgb,
            real_bev,
            bev,
            route,
            policy_action=rec.policy_action,
            applied_action=rec.applied,
            decoder_name=self.titles[st.decoder],
            imagined=rec.kind == "imagined",
            caption=caption,
            size=size,
        )

    # ------------------------------------------------------------------ truth

    @property
    def has_truth(self) -> bool:
        """Whether the episode has a simulator to compare with (fresh drives do)."""
        return self._need_episode().truth is not None

    def truth(self, i: int | None = None):
        """The simulator at step ``i`` (default the cursor) under the timeline's applied
        actions: a ``viewer.truth.TruthFrame`` (rgb, bev, route, crashed, on_road)."""
        from wmgen.viewer.truth import UNAVAILABLE

        st = self._need_episode()
        if st.truth is None:
            raise WmgenError(UNAVAILABLE)
        return st.truth.frame(st.steps, st.cursor if i is None else i)

    def truth_agreement(self, i: int | None = None):
        """The decoded BEV of step ``i`` against the simulated one (a ``BevAgreement``)."""
        from wmgen.viewer.truth import bev_agreement

        return bev_agreement(self.decoded(i)[1], self.truth(i).bev)

    def path(self, i: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Ego-frame (at step ``i``) paths (N, 2) [m]: the timeline's (warm-up + imagined) and the
        recorded drive's."""
        st = self._need_episode()
        origin = st.steps[st.cursor if i is None else i].pose
        imagined = fr.to_ego_frame(np.stack([r.pose for r in st.steps]), origin)
        return imagined, fr.to_ego_frame(st.episode.ego_pose, origin)

    # ------------------------------------------------------------------ export

    def export_video(self, path, fps: float = 10.0):
        """The timeline as a panel video (.webm VP8 / .mp4 mp4v); see ``viewer.export``."""
        from wmgen.viewer.export import export_video

        return export_video(self, path, fps=fps)

    def export_rrd(self, path, meta: dict | None = None):
        """The timeline as a rerun recording (.rrd); see ``viewer.export``."""
        from wmgen.viewer.export import export_rrd

        return export_rrd(self, path, meta)



def _copy_record(rec: StepRecord) -> StepRecord:
    from dataclasses import replace

    return replace(rec)


def _decode(decoder, z: torch.Tensor, steps: int | None, reference: np.ndarray):
    """Decode z (1, k, L) with the studio's decoding helper (steps only for decoders that sample;
    ``reference``, the episode's first real camera frame, for decoders with an appearance code)."""
    from wmgen.studio.decoding import decode_latents, reference_frame

    return decode_latents(decoder, z, steps=steps, reference=reference_frame(reference))


def _last_frame(out) -> tuple[np.ndarray, np.ndarray]:
    """The last frame of DecodedFrames (1, k, ...): RGB (NCAM, H, W, 3) uint8 and BEV ids (Hb, Wb) uint8."""
    rgb = (out.rgb[0, -1].permute(0, 2, 3, 1).clamp(0, 1) * 255).round().to(torch.uint8).numpy()
    return rgb, out.bev[0, -1].to(torch.uint8).numpy()
