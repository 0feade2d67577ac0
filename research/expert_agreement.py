"""On a policy's own closed-loop drives, what would the expert have done?

Open-loop fits measure the policy on the expert's states; closed loop it meets its own. This
drives a checkpoint exactly as ``wmgen eval`` does (the same drive seeds, sensors and pushes)
and, at every frame, asks the privileged expert for its action in the state the policy reached
(the expert decides on a shadow vehicle and leaves the world untouched, so the drive is the
eval's drive). Per scenario:

* the acceleration's correlation with the expert's, and the steering's mean absolute difference;
* on the frames where the expert brakes (acceleration < ``--brake`` in action units), the
  policy's mean acceleration: a policy that reads the car ahead brakes there too;
* on the frames with a car closing ahead (gap < ``--near`` m, time to collision < 4 s), the
  same two accelerations; and on the frames below 2 m/s (does it start again where the expert
  would, and steer as it would);
* where the drives end, and how (as ``wmgen eval`` reports them).

    python research/expert_agreement.py checkpoints/small-bev-wm checkpoints/small-bev-bc \\
        --scenarios highway,highway-dense,racetrack-slow --seeds 3 --episodes 2 --steps 300

Writes ``research/results/expert_agreement.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

from wmgen.eval.agents import ModelAgent
from wmgen.eval.runner import EvalConfig, plan_drives, run_drive
from wmgen.fileio import atomic_write_json

CLOSING_TTC_S = 4.0
SLOW_MPS = 2.0  # below this the ego is (nearly) stopped: does the policy start again where the expert would?


class ExpertLabelledAgent:
    """A model agent whose every decision is logged beside the expert's in the same state."""

    needs_sensors = True

    def __init__(self, checkpoint: str) -> None:
        self.model = ModelAgent(checkpoint)
        self.sensors = self.model.sensors
        self.frames: list[dict] = []

    def reset(self, world) -> None:
        from wmgen.sim.expert import PrivilegedExpert

        self.model.reset(world)
        self.expert = PrivilegedExpert(world)
        self.expert.reset()
        self.frames = []

    def act(self, world, scene, obs) -> np.ndarray:
        action = self.model.act(world, scene, obs)
        gap, ttc = world.lead_gap_and_ttc()
        self.frames.append({"policy": action.tolist(), "expert": self.expert.act().tolist(),
                            "speed": float(scene.speed), "gap": gap, "ttc": ttc})
        return action

    def applied(self, action: np.ndarray) -> None:
        self.model.applied(action)
        self.frames[-1]["pushed"] = bool(np.any(np.abs(np.asarray(action) - self.frames[-1]["policy"]) > 1e-6))


def agreement(frames: list[dict], brake: float, near: float) -> dict:
    """The per-scenario numbers of the module docstring from the logged frames (unpushed only)."""
    fr = [f for f in frames if not f.get("pushed")]
    if not fr:
        return {"frames": 0}
    pol, exp = np.array([f["policy"] for f in fr]), np.array([f["expert"] for f in fr])
    gap, ttc = np.array([f["gap"] for f in fr]), np.array([f["ttc"] for f in fr])
    brakes = exp[:, 1] < brake
    closing = (gap < near) & (ttc < CLOSING_TTC_S)
    slow = np.array([f["speed"] for f in fr]) < SLOW_MPS

    def corr(a: np.ndarray, b: np.ndarray) -> float | None:
        return float(np.corrcoef(a, b)[0, 1]) if len(a) > 2 and a.std() > 1e-6 and b.std() > 1e-6 else None

    def mean(x: np.ndarray) -> float | None:
        return float(x.mean()) if len(x) else None

    return {
        "frames": len(fr),
        "acceleration_corr": corr(pol[:, 1], exp[:, 1]),
        "steering_mae": float(np.abs(pol[:, 0] - exp[:, 0]).mean()),
        "expert_brakes_frames": int(brakes.sum()),
        "policy_acc_when_expert_brakes": mean(pol[brakes, 1]),
        "expert_acc_when_expert_brakes": mean(exp[brakes, 1]),
        "closing_frames": int(closing.sum()),
        "policy_acc_when_closing": mean(pol[closing, 1]),
        "expert_acc_when_closing": mean(exp[closing, 1]),
        "steering_mae_when_closing": mean(np.abs(pol[closing, 0] - exp[closing, 0])),
        "slow_frames": int(slow.sum()),
        "policy_acc_when_slow": mean(pol[slow, 1]),
        "expert_acc_when_slow": mean(exp[slow, 1]),
        "steering_mae_when_slow": mean(np.abs(pol[slow, 0] - exp[slow, 0])),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--scenarios", default="highway-dense,racetrack-slow")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--disturb", default="")
    ap.add_argument("--brake", type=float, default=-0.1, help="expert braking: acceleration below this")
    ap.add_argument("--near", type=float, default=40.0, help="a closing car: gap below this [m]")
    ap.add_argument("--out", default="research/results/expert_agreement.json")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    scenarios = tuple(s for s in args.scenarios.split(",") if s)
    cfg = EvalConfig(checkpoint=args.checkpoints[0], out=args.out, scenarios=scenarios, seeds=args.seeds,
                     episodes=args.episodes, steps=args.steps, disturb=args.disturb, workers=1)
    plan = plan_drives(cfg)
    out = {"args": vars(args), "models": {}}
    for ck in args.checkpoints:
        agent = ExpertLabelledAgent(ck)
        drives, frames = [], {s: [] for s in scenarios}
        for i, entry in enumerate(plan):
            d = run_drive(agent, entry, args.steps, args.disturb, agent.sensors)
            drives.append({k: d[k] for k in ("scenario", "seed", "frames", "end", "driving_score", "mean_speed")})
            frames[entry["scenario"]] += agent.frames
            print(f"{ck} {i + 1}/{len(plan)} {entry['scenario']} seed {entry['seed']}: {d['end']} at frame "
                  f"{d['frames']}, {d['mean_speed']:.1f} m/s", file=sys.stderr)
        per = {s: agreement(frames[s], args.brake, args.near) for s in scenarios}
        out["models"][ck] = {"per_scenario": per, "drives": drives}
    atomic_write_json(args.out, _finite(out))
    for ck, m in out["models"].items():
        print(f"\n{ck}")
        print("| scenario | frames | acc corr | steer MAE | expert brakes: frames, policy acc / expert acc "
              "| closing car: frames, policy acc / expert acc, steer MAE | below 2 m/s: frames, policy acc / expert acc, "
              "steer MAE |")
        print("|---|---|---|---|---|---|---|")
        for s, a in m["per_scenario"].items():
            if not a["frames"]:
                continue
            f = lambda x: "–" if x is None else f"{x:+.2f}"  # noqa: E731
            print(f"| {s} | {a['frames']} | {f(a['acceleration_corr'])} | {a['steering_mae']:.2f} | "
                  f"{a['expert_brakes_frames']}, {f(a['policy_acc_when_expert_brakes'])} / "
                  f"{f(a['expert_acc_when_expert_brakes'])} | {a['closing_frames']}, "
                  f"{f(a['policy_acc_when_closing'])} / {f(a['expert_acc_when_closing'])}, "
                  f"{f(a['steering_mae_when_closing'])} | {a['slow_frames']}, {f(a['policy_acc_when_slow'])} / "
                  f"{f(a['expert_acc_when_slow'])}, {f(a['steering_mae_when_slow'])} |")
    return 0


def _finite(x):
    """inf gaps and times to collision as None (JSON has no infinity)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


if __name__ == "__main__":
    sys.exit(main())
