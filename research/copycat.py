"""Does a policy read the scene, or copy the previous action back out of its state?

The posterior of the paper's layout (and of the grid layout with ``grid.posterior_ego``) is
conditioned on the action applied at the previous frame, and the expert's actions are smooth, so a
policy that reads s_t can imitate a_t by copying a*_{t-1} ("copycat" imitation). Open loop that
looks like a good fit; closed loop the copy is of the policy's own last action, and a policy that
is not braking never starts.

For every window of ``--window`` frames of a dataset (the held-out drives), the posterior is
filtered with the recorded previous actions, with zeros and with the window's actions shuffled in
time (``observe(sample=False)``; the policy acts on the posterior means). Reported per variant,
over the frames after ``--warmup``: the correlation of the policy's acceleration and steering with
the expert's, and the mean acceleration on the expert's braking frames (acceleration < -0.1). A
policy that reads the scene keeps its fit when the previous actions are replaced; a copycat loses it.

    python research/copycat.py --data data/heldout16r checkpoints/small-wm checkpoints/small-bev-wm RUN...

Writes ``research/results/copycat.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from wmgen.data.dataset import EpisodeWindowDataset
from wmgen.fileio import atomic_write_json
from wmgen.model.pretrained import load_world_model

VARIANTS = ("recorded", "zero", "shuffled")
BRAKING = -0.1  # acceleration action below which the expert is braking


def _corr(x: np.ndarray, y: np.ndarray) -> float:
    if x.std() < 1e-9 or y.std() < 1e-9:
        return 0.0
    return float(np.corrcoef(x, y)[0, 1])


def probe(checkpoint: str, dataset: EpisodeWindowDataset, warmup: int, seed: int = 0) -> dict:
    model, meta = load_world_model(checkpoint)
    g = torch.Generator().manual_seed(seed)
    acts = {v: [] for v in VARIANTS}
    expert = []
    for i in range(len(dataset)):
        b = {k: v[None] for k, v in dataset[i].items()}
        prev = b["applied_action"]
        inputs = {"recorded": prev, "zero": torch.zeros_like(prev),
                  "shuffled": prev[:, torch.randperm(prev.shape[1], generator=g)]}
        with torch.no_grad():
            obs = model.encode(b)
            for name, a in inputs.items():
                acts[name].append(model.observe(obs, a, sample=False).actions[0, warmup:].numpy())
        expert.append(b["action"][0, warmup:].numpy())
    e = np.concatenate(expert)
    braking = e[:, 1] < BRAKING
    out = {"checkpoint": checkpoint, "layout": model.cfg.latent, "mode": model.cfg.mode,
           "posterior_ego": model.cfg.grid.posterior_ego if model.grid else True,
           "windows": len(dataset), "frames": int(len(e)), "braking_frames": int(braking.sum()),
           "expert_acceleration_when_braking": float(e[braking, 1].mean()), "variants": {}}
    for name in VARIANTS:
        p = np.concatenate(acts[name])
        out["variants"][name] = {
            "acceleration_corr": _corr(p[:, 1], e[:, 1]),
            "steering_corr": _corr(p[:, 0], e[:, 0]),
            "acceleration_l1": float(np.abs(p[:, 1] - e[:, 1]).mean()),
            "acceleration_when_braking": float(p[braking, 1].mean()),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+", help="world-model folders (run, step or save_pretrained)")
    p.add_argument("--data", required=True, help="dataset directory (e.g. held-out drives)")
    p.add_argument("--window", type=int, default=96, help="frames filtered per window")
    p.add_argument("--warmup", type=int, default=10, help="frames of each window left out of the figures")
    p.add_argument("--out", default="research/results/copycat.json")
    args = p.parse_args(argv)
    if args.warmup >= args.window:
        p.error(f"--warmup ({args.warmup}) must be below --window ({args.window})")
    torch.set_num_threads(1)
    dataset = EpisodeWindowDataset(args.data, window=args.window, stride=args.window)
    if len(dataset) == 0:
        p.error(f"{args.data}: no drive has {args.window} frames; lower --window")
    results = []
    for c in args.checkpoints:
        r = probe(c, dataset, args.warmup)
        results.append(r)
        print(f"{c} ({r['layout']}, {r['mode']}): {r['frames']} frames, {r['braking_frames']} braking "
              f"(expert {r['expert_acceleration_when_braking']:+.3f})")
        for name, v in r["variants"].items():
            print(f"  previous actions {name:8s}: acceleration corr {v['acceleration_corr']:.3f}, when braking "
                  f"{v['acceleration_when_braking']:+.3f}; steering corr {v['steering_corr']:.3f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, {"data": args.data, "window": args.window, "warmup": args.warmup,
                                 "results": results})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
