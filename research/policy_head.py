"""Does the frozen state hold what the expert's actions follow? A fresh policy on a trained model.

The world model's encoder, posterior and history are frozen; the posterior means (and the histories
they build) of training windows are computed once, and a fresh policy of the model's own
architecture is fit to the expert's actions on them (L1, Adam). Its open-loop fit on held-out
windows, beside the trained policy's, separates "the state lacks the cue" from "joint training did
not learn to read it". The model with the fresh policy is written with ``save_pretrained``, so
``wmgen eval --checkpoint OUT`` drives it closed loop.

    python research/policy_head.py runs/small-bev-egofree --train data/small256r --test data/heldout16r \\
        --out out/egofree-fresh-policy

Writes ``OUT/policy_head.json`` (the fit) beside the checkpoint.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from wmgen.data.dataset import EpisodeWindowDataset
from wmgen.fileio import atomic_write_json
from wmgen.model.pretrained import load_world_model, save_world_model

BRAKING = -0.1


def states(model, root: str, window: int, count: int, skip: int, seed: int) -> dict[str, torch.Tensor]:
    """Posterior means, histories, speeds, routes and expert actions of ``count`` random windows,
    their first ``skip`` frames left out."""
    ds = EpisodeWindowDataset(root, window=window, stride=window)
    if len(ds) == 0:
        raise SystemExit(f"{root}: no drive has {window} frames; lower the window")
    keep = np.random.RandomState(seed).permutation(len(ds))[:count]
    cols: dict[str, list] = {k: [] for k in ("s", "h", "speed", "route", "action")}
    for i in keep:
        b = {k: v[None] for k, v in ds[int(i)].items()}
        with torch.no_grad():
            r = model.observe(model.encode(b), b["applied_action"], sample=False)
        cols["s"].append(r.states[0, skip:])
        cols["h"].append(r.histories[0, skip:])
        cols["speed"].append(b["speed"][0, skip:])
        cols["route"].append(b["route"][0, skip:])
        cols["action"].append(b["action"][0, skip:])
    return {k: torch.cat(v) for k, v in cols.items()}


def _act(model, policy, d: dict, idx) -> torch.Tensor:
    if model.grid:
        return policy(d["s"][idx], d["h"][idx], d["speed"][idx], d["route"][idx])
    return policy(d["s"][idx], d["h"][idx])


def fit(model, policy, d: dict) -> dict:
    with torch.no_grad():
        p = torch.cat([_act(model, policy, d, slice(j, j + 256)) for j in range(0, len(d["s"]), 256)]).numpy()
    e = d["action"].numpy()
    braking = e[:, 1] < BRAKING
    return {"acceleration_corr": float(np.corrcoef(p[:, 1], e[:, 1])[0, 1]),
            "steering_corr": float(np.corrcoef(p[:, 0], e[:, 0])[0, 1]),
            "l1": float(np.abs(p - e).mean()),
            "acceleration_when_braking": float(p[braking, 1].mean()),
            "expert_acceleration_when_braking": float(e[braking, 1].mean()), "frames": int(len(e))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="world-model folder (run, step or save_pretrained)")
    p.add_argument("--train", required=True, help="dataset the fresh policy is fit on")
    p.add_argument("--test", required=True, help="held-out dataset for the open-loop fit")
    p.add_argument("--out", required=True, help="folder for the model with the fresh policy (must not exist)")
    p.add_argument("--windows", type=int, default=600, help="training windows of --window frames")
    p.add_argument("--window", type=int, default=24)
    p.add_argument("--skip", type=int, default=0, help="first frames of each training window left out")
    p.add_argument("--test-window", type=int, default=96, help="frames per held-out window (32 windows, the first 10 left out)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    out = Path(args.out)
    if out.exists():
        p.error(f"{out} exists; give a new folder")
    torch.set_num_threads(2)
    model, meta = load_world_model(args.checkpoint)
    t0 = time.time()
    train = states(model, args.train, args.window, args.windows, args.skip, args.seed)
    test = states(model, args.test, args.test_window, 32, min(10, args.test_window // 2), 0)
    print(f"{len(train['s'])} training frames, {len(test['s'])} held-out frames ({time.time() - t0:.0f} s)")
    torch.manual_seed(args.seed)
    fresh = type(model)(model.cfg).policy  # the same architecture, freshly initialised
    opt = torch.optim.Adam(fresh.parameters(), args.lr)
    g = torch.Generator().manual_seed(args.seed)
    for _ in range(args.steps):
        idx = torch.randint(0, len(train["s"]), (args.batch_size,), generator=g)
        loss = (_act(model, fresh, train, idx) - train["action"][idx]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    result = {"checkpoint": args.checkpoint, "args": vars(args), "trained_policy": fit(model, model.policy, test),
              "fresh_policy": fit(model, fresh, test)}
    for name in ("trained_policy", "fresh_policy"):
        r = result[name]
        print(f"{name}: acceleration corr {r['acceleration_corr']:.3f}, when braking {r['acceleration_when_braking']:+.3f} "
              f"(expert {r['expert_acceleration_when_braking']:+.3f}); steering corr {r['steering_corr']:.3f}")
    model.policy.load_state_dict(fresh.state_dict())
    save_world_model(model, out, sensors=meta["sensors"],
                     provenance_info={"fresh_policy_of": str(meta["path"]), "command": " ".join(sys.argv)})
    atomic_write_json(out / "policy_head.json", result)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
