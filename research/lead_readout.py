"""Does the lead readout of a grid model's state say what the simulator's scan says?

``grid.policy_lead`` hands the policy the nearest return ahead in three lane-wide corridors
(``wmgen.model.grid_rssm.lead_readout``), read from the scan head's planes of s_t. This applies
the same readout to the simulator's own range scan rasterised into the grid, and compares, on
windows of a dataset's drives (posterior means): per feature the correlation of the two, and each
one's correlation with the expert's acceleration; the own lane's distance where the expert brakes
and where it does not; and, for a model whose policy reads the lead, the policy's acceleration
against the expert's (open loop).

    python research/lead_readout.py checkpoints/small-bev-bc --data data/small128-push

Writes ``research/results/lead_readout.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from wmgen.data.dataset import EpisodeWindowDataset
from wmgen.fileio import atomic_write_json
from wmgen.model.grid_rssm import lead_readout
from wmgen.model.pretrained import load_world_model

FEATURES = [f"{lane} {f}" for lane in ("left", "own", "right") for f in ("distance", "range rate", "probability")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--data", required=True)
    ap.add_argument("--windows", type=int, default=60)
    ap.add_argument("--window", type=int, default=24)
    ap.add_argument("--brake", type=float, default=-0.1, help="expert braking: acceleration below this")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="research/results/lead_readout.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    model, meta = load_world_model(args.checkpoint)
    if model.scan_head is None:
        print(f"lead_readout.py: {args.checkpoint} has no scan head (grid.scan_head)", file=sys.stderr)
        return 2
    g, enc = model.cfg.grid, model.grid_encoder
    ds = EpisodeWindowDataset(args.data, window=args.window, stride=args.window)
    keep = np.random.RandomState(args.seed).permutation(len(ds))[: args.windows]
    true, dec, acc, pol = [], [], [], []
    for i in keep:
        b = {k: v[None] for k, v in ds[int(i)].items()}
        with torch.no_grad():
            r = model.observe(model.encode(b), b["applied_action"], sample=False)
            s = r.states[0]
            true.append(lead_readout(enc.geometry.scan_planes(b["range"][0], b["range_rate"][0], enc.range_max_m), g))
            dec.append(lead_readout(model.scan_head.decode(s), g))
            if g.policy_lead:
                pol.append(model.policy_action(s, r.histories[0], r.speeds[0], r.routes[0])[:, 1])
        acc.append(b["action"][0, :, 1])
    true, dec, acc = (torch.cat(x).numpy().astype(np.float64) for x in (true, dec, acc))
    brakes = acc < args.brake
    def corr(a: np.ndarray, b: np.ndarray) -> float | None:  # None where one side is constant
        return float(np.corrcoef(a, b)[0, 1]) if a.std() > 1e-9 and b.std() > 1e-9 else None

    out = {
        "checkpoint": meta["path"], "args": vars(args), "frames": len(acc), "expert_brakes_frames": int(brakes.sum()),
        "features": {n: {"corr_decoded_true": corr(true[:, j], dec[:, j]), "corr_true_acc": corr(true[:, j], acc),
                         "corr_decoded_acc": corr(dec[:, j], acc), "mean_true": float(true[:, j].mean()),
                         "mean_decoded": float(dec[:, j].mean())} for j, n in enumerate(FEATURES)},
        "own_distance_m_when_braking": float(true[brakes, 3].mean() * g.ahead_m),
        "own_distance_m_otherwise": float(true[~brakes, 3].mean() * g.ahead_m),
    }
    if pol:
        p = torch.cat(pol).numpy().astype(np.float64)
        out["policy"] = {"acceleration_corr": corr(p, acc), "acc_when_expert_brakes": float(p[brakes].mean()),
                         "expert_acc_when_braking": float(acc[brakes].mean())}
    atomic_write_json(args.out, out)
    print("| feature | corr(decoded, simulator) | corr(simulator, expert acc) | corr(decoded, expert acc) |")
    print("|---|---|---|---|")
    fmt = lambda x: "–" if x is None else f"{x:+.2f}"  # noqa: E731
    for n, f in out["features"].items():
        print(f"| {n} | {fmt(f['corr_decoded_true'])} | {fmt(f['corr_true_acc'])} | {fmt(f['corr_decoded_acc'])} |")
    print(f"\n{out['frames']} frames, the expert brakes on {out['expert_brakes_frames']}: own-lane distance "
          f"{out['own_distance_m_when_braking']:.1f} m there, {out['own_distance_m_otherwise']:.1f} m elsewhere")
    if pol:
        q = out["policy"]
        print(f"policy: acceleration corr {fmt(q['acceleration_corr'])}, {q['acc_when_expert_brakes']:+.2f} where "
              f"the expert brakes ({q['expert_acc_when_braking']:+.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
