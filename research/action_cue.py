"""How much of the expert's acceleration do the raw sensors explain, with no world model?

A small MLP (two hidden layers of 128, L1, Adam) maps the speed and the forward sector of the range
scan (range and range rate of the beams within ±``--sector`` beams of straight ahead) to the
expert's acceleration action on every frame of the training drives; reported is its correlation
with the expert on the held-out drives, overall and per scenario. It bounds from below what a
policy could learn of braking from a state that keeps the scan.

    python research/action_cue.py --train data/small256r --test data/heldout16r

Writes ``research/results/action_cue.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import h5py
import numpy as np
import torch

from wmgen.data.format import drive_key
from wmgen.data.manifest import Manifest
from wmgen.fileio import atomic_write_json

SPEED_SCALE, RANGE_SCALE, RATE_SCALE = 30.0, 100.0, 30.0


def frames(root: str, sector: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features (N, 1 + 2·(2·sector+1)), expert acceleration (N,), scenario (N,)) of every frame."""
    manifest = Manifest.load(Path(root))
    xs, ys, names = [], [], []
    for k in sorted(manifest.shards):
        entry = manifest.shards[k]
        with h5py.File(Path(root) / entry["file"], "r") as f:
            for d in entry["drives"]:
                g = f["drives"][drive_key(d["index"])]
                if "range" not in g:
                    raise SystemExit(f"{root}: drive {d['index']} has no range scan; collect with the `small` preset")
                beams = g["range"].shape[1]
                sec = np.arange(-sector, sector + 1) % beams
                xs.append(np.concatenate([g["speed"][:][:, None] / SPEED_SCALE, g["range"][:][:, sec] / RANGE_SCALE,
                                          g["range_rate"][:][:, sec] / RATE_SCALE], 1))
                ys.append(g["action"][:][:, 1])
                names.append(np.full(len(ys[-1]), d["scenario"]))
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.float32), np.concatenate(names)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--train", required=True, help="dataset directory the MLP is fit on")
    p.add_argument("--test", required=True, help="held-out dataset directory")
    p.add_argument("--sector", type=int, default=8, help="beams either side of straight ahead")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="research/results/action_cue.json")
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)
    xtr, ytr, _ = frames(args.train, args.sector)
    xte, yte, scen = frames(args.test, args.sector)
    net = torch.nn.Sequential(torch.nn.Linear(xtr.shape[1], 128), torch.nn.ReLU(), torch.nn.Linear(128, 128),
                              torch.nn.ReLU(), torch.nn.Linear(128, 1))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    x, y = torch.from_numpy(xtr), torch.from_numpy(ytr)
    for _ in range(args.steps):
        i = torch.randint(0, len(x), (512,))
        loss = (net(x[i])[:, 0] - y[i]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = net(torch.from_numpy(xte))[:, 0].numpy()
    braking = yte < -0.1
    result = {"train": args.train, "test": args.test, "sector_beams": args.sector, "steps": args.steps,
              "train_frames": int(len(ytr)), "test_frames": int(len(yte)),
              "acceleration_corr": float(np.corrcoef(pred, yte)[0, 1]),
              "acceleration_when_braking": float(pred[braking].mean()),
              "expert_acceleration_when_braking": float(yte[braking].mean()),
              "per_scenario": {s: float(np.corrcoef(pred[scen == s], yte[scen == s])[0, 1]) for s in np.unique(scen)}}
    print(f"held-out acceleration corr {result['acceleration_corr']:.3f} ({result['test_frames']} frames); when the "
          f"expert brakes {result['acceleration_when_braking']:+.3f} (expert {result['expert_acceleration_when_braking']:+.3f})")
    for s, c in result["per_scenario"].items():
        print(f"  {s}: {c:.3f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
