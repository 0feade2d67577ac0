"""Does a grid model's state keep the car ahead beyond the BEV decoder's reach?

The highway expert brakes mostly for a leader 50–65 m ahead; the `small` BEV, the only target
that asks the state to hold a car, reaches 24–32 m. The range scan marks the far leader in the
lifted grid input; whether the posterior passes it on to the state the policy reads is what this
probe measures. Targets: the distance along the ego's heading to the nearest return of the scan's
forward beams (±3°), and that return's range rate (what IDM's braking follows besides the gap).
Ridge probes (``probe_latent``'s fit, each target its own strength) from the grid cells ahead of
the ego in a corridor of ``--columns`` cells, one feature set at a time:

* ``lifted scan`` — the range planes of the grid input (no learned weights: the cue as given);
* ``s`` — the posterior mean s_t in those cells; ``s+H`` — with the history H̃_t the policy reads.

Fit and scored on the frames whose leader lies inside the grid ahead (training drives, then
held-out ones): R², and the mean absolute error on the held-out frames whose leader is beyond
the BEV's reach, beside a constant (the training frames' mean distance: R² 0).

    python research/far_cue.py runs/small-bev-egofree/step_001500 --train data/small256r --test data/heldout16r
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

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling probe's ridge fit
from probe_latent import _fit, _predict, r2

FORWARD_DEG = 3.0


def forward_return(scan: np.ndarray, rate: np.ndarray, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest return of the beams within ±FORWARD_DEG of the heading (beam 0), capped, and its
    range rate (negative: closing): (N,), (N,)."""
    beams = scan.shape[-1]
    k = max(1, round(FORWARD_DEG / 360.0 * beams))
    idx = np.r_[0 : k + 1, beams - k : beams]
    near = idx[scan[:, idx].argmin(1)]
    rows = np.arange(len(scan))
    return np.minimum(scan[rows, near], max_range), rate[rows, near]


def features(model, root: str, windows: int, window: int, columns: int, seed: int) -> dict[str, np.ndarray]:
    ds = EpisodeWindowDataset(root, window=window, stride=window)
    keep = np.random.RandomState(seed).permutation(len(ds))[:windows]
    g = model.cfg.grid
    ahead = round(g.ahead_m / g.cell_m)  # rows 0..ahead-1 lie ahead of the ego
    c0 = (g.cols - columns) // 2
    ch = model.grid_encoder.out_channels
    scan_ch = slice(g.feature_channels + 1, g.feature_channels + 4)  # after the lifted features and "seen"
    out: dict[str, list] = {"lifted scan": [], "s": [], "s+H": [], "y": [], "rate": []}
    for i in keep:
        b = {k: v[None] for k, v in ds[int(i)].items()}
        with torch.no_grad():
            obs = model.encode(b)
            r = model.observe(obs, b["applied_action"], sample=False)
        t = r.states.shape[1]
        lifted = obs.lifted[0].reshape(t, ch, g.rows, g.cols)[:, scan_ch, :ahead, c0 : c0 + columns]
        s = r.states[0].reshape(t, g.state_channels, g.rows, g.cols)[:, :, :ahead, c0 : c0 + columns]
        h = r.histories[0].reshape(t, g.history_channels, g.rows, g.cols)[:, :, :ahead, c0 : c0 + columns]
        out["lifted scan"].append(lifted.flatten(1).numpy())
        out["s"].append(s.flatten(1).numpy())
        out["s+H"].append(torch.cat([s.flatten(1), h.flatten(1)], 1).numpy())
        y, rate = forward_return(b["range"][0].numpy(), b["range_rate"][0].numpy(), model.grid_encoder.range_max_m)
        out["y"].append(y)
        out["rate"].append(rate)
    return {k: np.concatenate(v).astype(np.float64) for k, v in out.items()}


def probe(train: dict, test: dict, near_m: float, far_m: float) -> tuple[dict, float, dict]:
    """Ridge probes of each feature set on the frames whose return ahead lies inside the grid
    (``far_m``): (rows, the constant's MAE beyond ``near_m``, frame counts)."""
    inside_tr, inside_te = train["y"] < far_m, test["y"] < far_m
    if min(inside_tr.sum(), inside_te.sum()) < 10:
        raise SystemExit(f"{int(inside_tr.sum())} training and {int(inside_te.sum())} held-out frames have a return "
                         f"ahead within the grid's {far_m:.0f} m; the probe needs 10 of each: give more --windows")
    ytr = np.stack([train["y"], train["rate"]], 1)[inside_tr]
    yte = np.stack([test["y"], test["rate"]], 1)[inside_te]
    far = yte[:, 0] > near_m
    base = float(np.abs(yte[far, 0] - ytr[:, 0].mean()).mean())
    rows = {}
    for name in ("lifted scan", "s", "s+H"):
        xtr, xte = train[name][inside_tr], test[name][inside_te]
        pred, lams = [], []
        for k in range(2):  # each target its own ridge strength: the rate's is not the distance's
            mu, sd, w, lam = _fit(xtr, ytr[:, k : k + 1])
            pred.append(_predict((xte - mu) / sd, w)[:, 0])
            lams.append(lam)
        pred = np.stack(pred, 1)
        score = r2(yte, pred)
        rows[name] = {"distance_r2": float(score[0]), "closing_rate_r2": float(score[1]),
                      "far_distance_mae_m": float(np.abs(pred[far, 0] - yte[far, 0]).mean()),
                      "far_closing_rate_r2": float(r2(yte[far, 1:], pred[far, 1:])[0]),
                      "ridge": lams[0], "ridge_rate": lams[1], "dims": int(train[name].shape[1])}
    counts = {"train_frames_leader_in_grid": int(inside_tr.sum()), "test_frames_leader_in_grid": int(inside_te.sum()),
              "test_frames_leader_beyond_bev": int(far.sum())}
    return rows, base, counts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="a grid world-model folder (run, step or save_pretrained)")
    p.add_argument("--train", required=True)
    p.add_argument("--test", required=True)
    p.add_argument("--windows", type=int, default=200, help="training windows")
    p.add_argument("--window", type=int, default=24)
    p.add_argument("--test-window", type=int, default=96, help="frames per held-out window (32 windows)")
    p.add_argument("--columns", type=int, default=2, help="grid columns of the corridor ahead")
    p.add_argument("--near-m", type=float, default=32.0, help="the BEV decoder's reach ahead")
    p.add_argument("--out", default="research/results/far_cue.json")
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    model, meta = load_world_model(args.checkpoint)
    if not model.grid:
        p.error(f"{args.checkpoint}: not a grid model (latent = {model.cfg.latent!r})")
    train = features(model, args.train, args.windows, args.window, args.columns, 0)
    test = features(model, args.test, 32, args.test_window, args.columns, 0)
    far_m = model.cfg.grid.ahead_m
    rows, base, counts = probe(train, test, args.near_m, far_m)
    for name, r in rows.items():
        print(f"{name:12s} distance R² {r['distance_r2']:.3f}, MAE beyond {args.near_m:.0f} m {r['far_distance_mae_m']:.1f} m; "
              f"range rate R² {r['closing_rate_r2']:.3f} (beyond {args.near_m:.0f} m {r['far_closing_rate_r2']:.3f}); "
              f"{r['dims']} features")
    print(f"{'constant':12s} R² 0, MAE beyond {args.near_m:.0f} m {base:.1f} m")
    result = {"checkpoint": str(meta["path"]), "args": vars(args), "probes": rows, "constant_far_mae_m": base,
              **counts, "test_frames": len(test["y"])}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
