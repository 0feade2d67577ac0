"""Action plans: what is done from the fork on, the same in imagination and in the simulator.

A plan is an action script (``wmgen.studio.imagine`` grammar: steering in degrees, positive =
left; acceleration in [-1, 1]) whose step 0 is the action applied at the last real frame,
or ``replay``: the expert's own next actions, as the drive went on without the fork. Steps
a script leaves to the policy follow the world model's policy as it imagines; the simulator
then gets the very same actions, so both futures answer one question: what happens under
these actions.

``ram`` is a plan of the simulator's: a privileged controller that steers at the nearest
vehicle beside or ahead (pure pursuit on its current position) at full throttle, so that a
good share of forks do crash; the imagination then gets the actions it took, as it does for
``replay``.

Named plans (``PLANS``); ``--plans`` also takes ``NAME=SCRIPT`` for a plan of one's own,
e.g. ``swerve=hold:10``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from wmgen.errors import WmgenError
from wmgen.studio.imagine import ActionScript, parse_action_script

REPLAY = "replay"
RAM = "ram"

PLANS: dict[str, str] = {
    REPLAY: "",  # the expert's recorded actions
    "policy": "policy",
    "push-left": "push:30@0-2",  # the paper's disturbance: 30° for 3 frames, then the policy
    "push-right": "push:-30@0-2",
    "brake": "brake@0-",  # full braking throughout
    "accelerate": "accel:1@0-",  # full throttle throughout: into the car ahead
    # one 4 m lane at highway speed (24 m/s) in 1.6 s: 3° left for 0.8 s, 3° right for 0.8 s
    "lane-change-left": "push:3@0-7;push:-3@8-15",
    "lane-change-right": "push:-3@0-7;push:3@8-15",
    RAM: "",  # the simulator's controller: at the nearest vehicle ahead, full throttle
}
"""Plan name → action script (``replay``: the expert's actions)."""

_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]{0,31}$")


@dataclass(frozen=True)
class Plan:
    name: str
    script: str  # "" for replay

    @property
    def is_replay(self) -> bool:
        return self.name == REPLAY and not self.script

    @property
    def is_ram(self) -> bool:
        return self.name == RAM and not self.script

    def action_script(self) -> ActionScript:
        return parse_action_script(self.script or "policy")

    @property
    def pushed(self) -> bool:
        """Whether the plan overrides the steering anywhere (a push, a lane change, a swerve)."""
        if self.is_ram:
            return True
        return any(item.steering is not None for item in self.action_script().items)


def parse_plans(items) -> tuple[Plan, ...]:
    """Plan names (``PLANS``) and ``NAME=SCRIPT`` items → Plans; WmgenError naming the bad one."""
    out: list[Plan] = []
    for item in items:
        item = str(item).strip()
        if not item:
            continue
        name, eq, script = item.partition("=")
        name = name.strip().lower()
        if eq:
            if not _NAME.match(name) or name in PLANS:
                raise WmgenError(
                    f"--plans {item!r}: a plan of your own needs a new name (letters, digits, '-', "
                    f"'_'; not one of {', '.join(PLANS)}) before '='"
                )
            parse_action_script(script)  # the grammar's own error names what is wrong
            out.append(Plan(name, script.strip()))
        elif name in PLANS:
            out.append(Plan(name, PLANS[name]))
        else:
            raise WmgenError(
                f"--plans: unknown plan {name!r}; named plans: {', '.join(PLANS)}; or NAME=SCRIPT "
                "with an action script such as 'swerve=hold:10'"
            )
    names = [p.name for p in out]
    if not out:
        raise WmgenError(f"--plans: give at least one plan ({', '.join(PLANS)})")
    if len(set(names)) != len(names):
        raise WmgenError(f"--plans: each plan once, got {names}")
    return tuple(out)


RAM_RANGE_M = 40.0  # vehicles farther than this are not aimed at
RAM_FIELD_RAD = 2.0  # vehicles within ±115° of the heading: ahead and beside
RAM_BEHIND_M = 2.5  # ... whose centre is at most this far behind the ego's
WHEELBASE_M = 5.0  # highway-env's vehicle length, the bicycle model's wheelbase
MAX_STEERING_DEG = 45.0


def ram_action(world) -> np.ndarray:
    """The ``ram`` controller: [steering, acceleration] steering at the nearest vehicle beside
    or ahead (pure pursuit: δ = atan(2 L sin α / d)), full throttle; straight on when none is."""
    scene = world.scene_state()
    x, y, yaw = (float(v) for v in scene.ego_pose)
    steer = 0.0
    if len(scene.vehicles):
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = scene.vehicles[:, 0] - x, scene.vehicles[:, 1] - y
        xe, ye = c * dx + s * dy, -s * dx + c * dy  # in the ego frame (x forward, y left)
        dist, bearing = np.hypot(xe, ye), np.arctan2(ye, xe)
        ok = (xe > -RAM_BEHIND_M) & (dist < RAM_RANGE_M) & (np.abs(bearing) < RAM_FIELD_RAD)
        if ok.any():
            i = int(np.argmin(np.where(ok, dist, np.inf)))
            delta = math.atan(2.0 * WHEELBASE_M * math.sin(bearing[i]) / max(dist[i], 1.0))
            steer = float(np.clip(math.degrees(delta) / MAX_STEERING_DEG, -1.0, 1.0))
    return np.array([steer, 1.0], dtype=np.float32)


def nearest_vehicle_m(world) -> float:
    """Centre distance [m] from the ego to the nearest vehicle beside or ahead of it (inf: none);
    what the ``near`` start rule of ``wmgen fidelity`` reads."""
    scene = world.scene_state()
    if not len(scene.vehicles):
        return math.inf
    x, y, yaw = (float(v) for v in scene.ego_pose)
    dx, dy = scene.vehicles[:, 0] - x, scene.vehicles[:, 1] - y
    xe = math.cos(yaw) * dx + math.sin(yaw) * dy
    dist = np.where(xe > -RAM_BEHIND_M, np.hypot(dx, dy), np.inf)
    return float(dist.min())
