"""The simulator beside the imagination: what the world does under the applied actions.

A fresh episode is driven with a snapshot of the world (``DrivingWorld.fork``) and of the
sensor-noise generator at every warm-up frame (``wmgen.fidelity.fork.DriveForks``). The
truth of timeline step i is then:

* a real (warm-up) step: the drive's own frame at its time t;
* an imagined step: the snapshot at the real step its branch started from (the last real
  step before it), stepped with the applied actions of the steps in between and rendered by
  the same sensors after each step. Real frame t is the state after t applied actions, so
  the fork at t stepped with a_t is the true frame t + 1; under the expert's recorded
  actions this reproduces the drive's frames exactly.

One live fork follows the branch: asking for the next step of the branch steps it once.
After a scrub, branch, restore or reset the live fork is off the current branch and is made
again, replaying the recorded applied actions (deterministic: the world and the noise
generator are copies) from the nearest of the snapshot and the forks kept every
``checkpoint_every`` steps of a branch, so that going back in a long timeline replays at
most that many steps (one simulator step is ~25 ms). Truth frames are cached per step record.

``bev_agreement`` compares a decoded BEV with the simulated one: mIoU over the classes either
raster shows and the vehicle IoU (None when neither shows a vehicle).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from wmgen.fidelity.scores import VEHICLE, class_counts

if TYPE_CHECKING:
    from wmgen.viewer.app import StepRecord

    from wmgen.fidelity.fork import DriveForks

UNAVAILABLE = "truth unavailable: a recorded episode has no simulator (start a fresh episode)"


@dataclass
class TruthFrame:
    """The simulator at one step: what its sensors see and whether the ego is still fine."""

    rgb: np.ndarray  # (NCAM, H, W, 3) uint8
    bev: np.ndarray  # (Hb, Wb) uint8 class ids (BEV_CLASSES)
    route: np.ndarray  # (Hb, Wb) uint8 {0, 1}
    crashed: bool  # the ego has hit something by this step (highway-env keeps it crashed)
    on_road: bool


@dataclass(frozen=True)
class BevAgreement:
    """A decoded BEV against the simulated one."""

    miou: float  # mean IoU over the classes present in either raster
    vehicle_iou: float | None  # None: neither raster has a vehicle pixel


def bev_agreement(decoded_bev: np.ndarray, true_bev: np.ndarray) -> BevAgreement:
    inter, union = class_counts(decoded_bev, true_bev)
    ious = [i / u for i, u in zip(inter, union) if u]
    vehicle = inter[VEHICLE] / union[VEHICLE] if union[VEHICLE] else None
    return BevAgreement(miou=float(np.mean(ious)), vehicle_iou=vehicle)


def readout(agreement: BevAgreement, frame: TruthFrame) -> str:
    """One markdown status line: 'BEV mIoU 0.62 · vehicle IoU 0.31', then **CRASH** and
    **OFF ROAD** when the simulated ego has crashed or left the road."""
    v = agreement.vehicle_iou
    vehicle = "no vehicle" if v is None else f"{v:.2f}"
    flags = " · **CRASH**" if frame.crashed else ""
    flags += "" if frame.on_road else " · **OFF ROAD**"
    return f"BEV mIoU {agreement.miou:.2f} · vehicle IoU {vehicle}{flags}"


class SimulatorTruth:
    """Truth frames of one fresh episode's timeline (see the module docstring)."""

    def __init__(
        self,
        forks: DriveForks,
        sensors,
        max_cached: int = 2400,
        checkpoint_every: int = 20,  # steps of a branch between kept forks
        max_checkpoints: int = 64,  # kept forks (~0.3 MB each), oldest dropped first
    ) -> None:
        from wmgen.sim.config import SensorConfig
        from wmgen.sim.sensors import SensorSuite

        if isinstance(sensors, dict):
            sensors = SensorConfig.from_dict(sensors)
        self.forks, self.episode = forks, forks.episode
        self.suite = SensorSuite(sensors)
        self.max_cached = max_cached
        self.checkpoint_every, self.max_checkpoints = checkpoint_every, max_checkpoints
        self.cache: dict[int, TruthFrame] = {}  # step record uid -> its truth
        self.checkpoints: dict[int, tuple] = {}  # step record uid -> (world, noise generator)
        self._live = None  # (uid of the step it sits at, world, noise generator)
        self.replays = 0  # forks made again from a snapshot or checkpoint (leaving the branch)
        self.simulated = 0  # simulator steps taken (each ~25 ms)

    def frame(self, steps: list[StepRecord], i: int) -> TruthFrame:
        """The truth of ``steps[i]`` (``steps``: the current timeline, warm-up first)."""
        rec = steps[i]
        if rec.uid in self.cache:
            return self.cache[rec.uid]
        if rec.kind == "real":  # the drive's own frame; its flags at t - 1 are the step into t
            ep, t = self.episode, rec.t
            crashed = bool(ep.crashed[t - 1]) if t else False
            on_road = bool(ep.on_road[t - 1]) if t else True
            return self._keep(rec, TruthFrame(ep.rgb[t], ep.bev[t], ep.route[t], crashed, on_road))
        start = max(k for k in range(i) if steps[k].kind == "real")  # where the branch begins
        resume, world, rng = self._resume(steps, start, i)
        for k in range(resume, i):
            result = world.step(steps[k].applied)
            self.simulated += 1
            obs = self.suite.render(world.scene_state(), self.episode.appearance, rng)
            self._keep(
                steps[k + 1],
                TruthFrame(obs["rgb"], obs["bev"], obs["route"], result.crashed, result.on_road),
            )
            if (k + 1 - start) % self.checkpoint_every == 0:
                self.checkpoints[steps[k + 1].uid] = (world.fork(), copy.deepcopy(rng))
                if len(self.checkpoints) > self.max_checkpoints:
                    self.checkpoints.pop(next(iter(self.checkpoints)))[0].close()
        self._live = (rec.uid, world, rng)
        return self.cache[rec.uid]

    def _resume(self, steps: list[StepRecord], start: int, i: int) -> tuple:
        """(k, world, rng): the latest step k < i of the branch a fork sits at — the live fork,
        else a copy of a checkpoint, else of the snapshot at ``start``."""
        live_uid = None if self._live is None else self._live[0]
        for k in range(i - 1, start, -1):
            if steps[k].uid == live_uid:
                return k, self._live[1], self._live[2]
            if steps[k].uid in self.checkpoints:
                world, rng = self.checkpoints[steps[k].uid]
                return self._refork(k, world.fork(), copy.deepcopy(rng))
        return self._refork(start, *self.forks.fork(steps[start].t))

    def _refork(self, k: int, world, rng) -> tuple:
        if self._live is not None:
            self._live[1].close()
        self._live = None
        self.replays += 1
        return k, world, rng

    def _keep(self, rec: StepRecord, frame: TruthFrame) -> TruthFrame:
        self.cache[rec.uid] = frame
        if len(self.cache) > self.max_cached:
            self.cache.pop(next(iter(self.cache)))
        return frame

    def close(self) -> None:
        """Let go of the live fork and the checkpoints (the snapshots stay with ``forks``)."""
        if self._live is not None:
            self._live[1].close()
            self._live = None
        for world, _ in self.checkpoints.values():
            world.close()
        self.checkpoints.clear()
