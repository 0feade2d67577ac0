"""What does a checkpoint's latent state know about the scene? Linear probes on held-out drives.

The policy can only brake for the car ahead if its inputs (s_t, H_{t-1}) carry where that car
is. This script fits ridge-regression probes from the posterior means to scene quantities read
off the ground-truth BEV of each frame, on windows of one dataset (the training drives), and
scores them (R²) on another (held-out drives):

* ``lead_gap_m`` — distance from the ego's front to the nearest vehicle cell in the ego's lane
  corridor (±1.5 m), capped at the BEV's reach ahead (no vehicle = the cap);
* ``lead_within_15m`` — 1 if that gap is under 15 m (a car close enough to matter at speed);
* ``vehicles_4x4`` — share of vehicle cells in each cell of a 4×4 grid over the BEV (mean R²
  over the grid cells that hold a vehicle in at least 1 % of the test frames);
* ``road_4x4`` — share of drivable cells (road or lane marking) in the same grid (mean R²);
* ``speed`` — the ego speed (an input of the encoder: a sanity check);
* ``appearance_acc`` / ``scenario_acc`` — not R² but the share of held-out frames whose drive's
  appearance (clear, overcast, ...) / scenario the argmax of a ridge one-hot probe names (test
  frames of a class no training drive has are left out). The appearance sets the colour of most
  pixels, so what a decoder can draw depends on it.

* ``vehicles_4x4_in_view`` — ``vehicles_4x4`` over only the grid cells that the camera sees
  for the most part (``wmgen.sim.camera.bev_cells_in_view``): the cells beside and behind the
  ego hold cars that no camera frame shows, so their R² says nothing about the representation.

Feature sets: ``s`` (posterior mean s_t), ``s+H`` (with H_{t-1}, what the policy reads), and
``pixels`` (the camera frame averaged down to 16×16×3, no model: how linearly the raw frame
gives the answer). The ridge strength is chosen per probe on a split of the training windows.
With ``--mlp`` every feature set is also probed by a small MLP (two hidden layers of 256,
early-stopped on the last fifth of the training rows; rows ``s (mlp)`` ...), so that an R²
near 0 cannot be a linear probe's blind spot; ``pixels`` is then the camera frame at 32×32×3.

    python research/probe_latent.py --train data/small256 --test data/heldout-small \\
        checkpoints/small-bc checkpoints/small-wm

Writes ``research/results/latent_probes.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from wmgen.training.checkpoint import load_model

from wmgen.data.dataset import EpisodeWindowDataset
from wmgen.fileio import atomic_write_json
from wmgen.sim.camera import bev_cells_in_view
from wmgen.sim.config import BEV_CLASSES, SensorConfig
from wmgen.studio.episodes import recorded_drives

VEHICLE, EGO = BEV_CLASSES.index("vehicle"), BEV_CLASSES.index("ego")
DRIVABLE = (BEV_CLASSES.index("road"), BEV_CLASSES.index("lane_marking"))
LEAD_CLOSE_M = 15.0
GRID = 4
LAMBDAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)


def scene_targets(bev: np.ndarray, speed: np.ndarray, resolution: float, ego_row: float,
                  corridor_m: float = 1.5) -> dict[str, np.ndarray]:
    """Probe targets of N BEV frames (N, H, W) of class ids, ego heading up."""
    n, h, w = bev.shape
    row0 = round(ego_row * h)
    half = max(1, round(corridor_m / resolution))
    c = w // 2
    corridor = bev[:, :row0, c - half:c + half]  # rows above the ego centre: ahead
    ego_front = np.array([np.nonzero((b[:, c - half:c + half] == EGO).any(1))[0].min(initial=row0) for b in bev])
    reach = ego_front * resolution
    gap = reach.astype(np.float64).copy()
    for i in range(n):
        rows = np.nonzero((corridor[i, :ego_front[i]] == VEHICLE).any(1))[0]
        if len(rows):
            gap[i] = (ego_front[i] - 1 - rows.max()) * resolution
    cells = bev.reshape(n, GRID, h // GRID, GRID, w // GRID)
    vehicles = (cells == VEHICLE).mean((2, 4)).reshape(n, -1)
    road = np.isin(cells, DRIVABLE).mean((2, 4)).reshape(n, -1)
    return {"lead_gap_m": gap[:, None], "lead_within_15m": (gap < LEAD_CLOSE_M).astype(np.float64)[:, None],
            "vehicles_4x4": vehicles, "road_4x4": road, "speed": speed.reshape(n, 1).astype(np.float64)}


def collect(model, dataset: EpisodeWindowDataset, windows: int, batch_size: int) -> dict[str, np.ndarray]:
    """Posterior means, histories, small camera frames, BEVs and speeds of ``windows`` windows spread
    evenly over the dataset."""
    idx = np.linspace(0, len(dataset) - 1, min(windows, len(dataset))).round().astype(int)
    meta = {int(d["index"]): d for d in recorded_drives(dataset.root)}
    out: dict[str, list] = {"s": [], "h": [], "pixels": [], "pixels32": [], "bev": [], "speed": [], "appearance": [],
                            "scenario": []}
    for k in range(0, len(idx), batch_size):
        items = [dataset[int(i)] for i in idx[k:k + batch_size]]
        b = {key: torch.stack([it[key] for it in items]) for key in items[0]}
        with torch.no_grad():
            r = model.observe(model.encode(b), b["action"], sample=False)
        out["s"].append(r.states.flatten(0, 1).numpy())
        out["h"].append(r.histories.flatten(0, 1).numpy())
        rgb = b["rgb"][:, :, 0].flatten(0, 1)  # first camera (B*T, 3, H, W)
        out["pixels"].append(torch.nn.functional.adaptive_avg_pool2d(rgb, 16).flatten(1).numpy())
        out["pixels32"].append(torch.nn.functional.adaptive_avg_pool2d(rgb, 32).flatten(1).numpy())
        out["bev"].append(b["bev"].flatten(0, 1).numpy())
        out["speed"].append(b["speed"].flatten().numpy())
        for key in ("appearance", "scenario"):  # the drive's label, for each of its frames
            out[key].append(np.repeat([meta[int(d)][key] for d in b["drive_index"]], b["rgb"].shape[1]))
    return {k: np.concatenate(v) for k, v in out.items()}


def _ridge(x: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
    xa = np.concatenate([x, np.ones((len(x), 1))], 1)
    reg = lam * np.eye(xa.shape[1])
    reg[-1, -1] = 0.0  # no penalty on the bias
    return np.linalg.solve(xa.T @ xa + reg, xa.T @ y)


def _predict(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    return np.concatenate([x, np.ones((len(x), 1))], 1) @ w


def r2(y: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """R² per target column; NaN where the target does not vary."""
    ss_tot = ((y - y.mean(0)) ** 2).sum(0)
    ss_res = ((y - pred) ** 2).sum(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ss_tot > 1e-12, 1.0 - ss_res / ss_tot, np.nan)


def _fit(x_train: np.ndarray, y_train: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Standardised ridge fit, its strength chosen on the last fifth of the training rows, then
    refit on all of them: (feature mean, feature std, weights, strength)."""
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    xt = (x_train - mu) / sd
    cut = int(0.8 * len(xt))

    def val(lam: float) -> float:
        s = r2(y_train[cut:], _predict(xt[cut:], _ridge(xt[:cut], y_train[:cut], lam)))
        return float(np.nanmean(s)) if np.isfinite(s).any() else -np.inf

    best = max(LAMBDAS, key=val)
    return mu, sd, _ridge(xt, y_train, best), best


def probe(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray) -> dict:
    """Ridge probe (``_fit``) scored by R² per target column on the test rows."""
    mu, sd, w, best = _fit(x_train, y_train)
    return {"r2": r2(y_test, _predict((x_test - mu) / sd, w)), "lambda": best}


def mlp_probe(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray,
              hidden: int = 256, epochs: int = 400, seed: int = 0) -> dict:
    """A two-hidden-layer MLP on standardised features and targets (Adam, weight decay 1e-4,
    full batch), trained on the first four fifths of the training rows and kept at the epoch
    with the best R² on the last fifth; scored by R² per target column on the test rows."""
    g = torch.Generator().manual_seed(seed)
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    ymu, ysd = y_train.mean(0), y_train.std(0) + 1e-9
    xt, xv = (torch.tensor((a - mu) / sd, dtype=torch.float32) for a in (x_train, x_test))
    yt = torch.tensor((y_train - ymu) / ysd, dtype=torch.float32)
    cut = int(0.8 * len(xt))
    net = torch.nn.Sequential(torch.nn.Linear(xt.shape[1], hidden), torch.nn.GELU(),
                              torch.nn.Linear(hidden, hidden), torch.nn.GELU(), torch.nn.Linear(hidden, yt.shape[1]))
    with torch.no_grad():
        for layer in net:
            if isinstance(layer, torch.nn.Linear):
                layer.weight.copy_(torch.randn(layer.weight.shape, generator=g) / layer.weight.shape[1] ** 0.5)
                layer.bias.zero_()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=1e-4)
    best, best_state = -np.inf, None
    for epoch in range(epochs):
        opt.zero_grad()
        torch.nn.functional.mse_loss(net(xt[:cut]), yt[:cut]).backward()
        opt.step()
        if epoch % 10 == 9:
            with torch.no_grad():
                score = r2(y_train[cut:], net(xt[cut:]).numpy() * ysd + ymu)
            score = float(np.nanmean(score)) if np.isfinite(score).any() else -np.inf
            if score > best:
                best, best_state = score, {k: v.clone() for k, v in net.state_dict().items()}
    if best_state is not None:
        net.load_state_dict(best_state)
    with torch.no_grad():
        pred = net(xv).numpy() * ysd + ymu
    return {"r2": r2(y_test, pred), "val_r2": best}


def grid_in_view(sensors: dict, grid: int = GRID, share: float = 0.5) -> np.ndarray:
    """(grid*grid,) bool: the probe grid's cells of which at least ``share`` of the BEV cells are
    in the camera's view (in the order of ``scene_targets``' grid columns)."""
    view = bev_cells_in_view(SensorConfig.from_dict(sensors))
    h, w = view.shape
    return (view.reshape(grid, h // grid, grid, w // grid).mean((1, 3)) >= share).reshape(-1)


def label_accuracy(x_train: np.ndarray, labels_train: np.ndarray, x_test: np.ndarray,
                   labels_test: np.ndarray) -> float | None:
    """Share of test rows whose label the argmax of a ridge one-hot probe names (rows with a label
    absent from training left out); None with fewer than two training classes or no such row."""
    classes = sorted(set(labels_train.tolist()))
    keep = np.isin(labels_test, classes)
    if len(classes) < 2 or not keep.any():
        return None
    onehot = (labels_train[:, None] == np.array(classes)[None]).astype(np.float64)
    mu, sd, w, _ = _fit(x_train, onehot)
    pred = np.array(classes)[_predict((x_test[keep] - mu) / sd, w).argmax(1)]
    return float((pred == labels_test[keep]).mean())


def run(checkpoint: str, train: EpisodeWindowDataset, test: EpisodeWindowDataset, windows: int,
        batch_size: int, include_pixels: bool, mlp: bool = False) -> dict:
    model, meta = load_model(checkpoint)
    model.eval()
    sensors = meta["sensors"]["bev"]
    in_view = grid_in_view(meta["sensors"])
    a, b = collect(model, train, windows, batch_size), collect(model, test, windows, batch_size)
    ya = scene_targets(a["bev"], a["speed"], sensors["resolution"], sensors["ego_row"])
    yb = scene_targets(b["bev"], b["speed"], sensors["resolution"], sensors["ego_row"])
    present = (yb["vehicles_4x4"] > 0).mean(0) >= 0.01
    features = {"s": (a["s"], b["s"]), "s+H": (np.concatenate([a["s"], a["h"]], 1), np.concatenate([b["s"], b["h"]], 1))}
    if include_pixels:
        features["pixels"] = (a["pixels"], b["pixels"])
    if mlp:
        pix = "pixels32" if include_pixels else None
        features.update({f"{k} (mlp)": v for k, v in features.items() if k != "pixels"})
        if pix:
            features["pixels (mlp)"] = (a[pix], b[pix])
    result = {"checkpoint": checkpoint, "mode": meta["config"]["mode"], "train_frames": len(a["s"]),
              "test_frames": len(b["s"]), "lead_within_15m_share": float(yb["lead_within_15m"].mean()),
              "probes": {}}
    def mean(scores: np.ndarray) -> float | None:
        return float(np.nanmean(scores)) if np.isfinite(scores).any() else None

    for fname, (fa, fb) in features.items():
        nonlinear = fname.endswith("(mlp)")
        row = {}
        for tname in ya:
            p = (mlp_probe if nonlinear else probe)(fa, ya[tname], fb, yb[tname])
            if tname == "vehicles_4x4":
                row[tname] = mean(p["r2"][present])
                row["vehicles_4x4_in_view"] = mean(p["r2"][present & in_view])
            else:
                row[tname] = mean(p["r2"])
        if not nonlinear:
            for key in ("appearance", "scenario"):
                row[f"{key}_acc"] = label_accuracy(fa, a[key], fb, b[key])
        result["probes"][fname] = row
    return result


def _name(checkpoint: str) -> str:
    """``run/step_002000`` -> ``run/step_002000``'s run name and step; a plain folder -> its name."""
    path = Path(checkpoint)
    return f"{path.parent.name}/{path.name}" if path.name.startswith("step_") else path.name


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+", help="run or step folders written by `wmgen train`")
    p.add_argument("--train", required=True, help="dataset the probes are fitted on (e.g. the training drives)")
    p.add_argument("--test", required=True, help="dataset the probes are scored on (held-out drives)")
    p.add_argument("--windows", type=int, default=96, help="12-frame windows taken from each dataset")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--mlp", action="store_true", help="also probe every feature set with a small MLP")
    p.add_argument("--out", default="research/results/latent_probes.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    train = EpisodeWindowDataset(args.train, window=12)
    test = EpisodeWindowDataset(args.test, window=12)
    results = [run(c, train, test, args.windows, args.batch_size, include_pixels=(i == 0), mlp=args.mlp)
               for i, c in enumerate(args.checkpoints)]
    names = list(results[0]["probes"]["s"])
    print("held-out R² of the probes, linear unless marked (mlp); accuracy for *_acc (" + ", ".join(names) + ")")
    for r in results:
        for fname, row in r["probes"].items():
            cells = "  ".join(f"{row[t]:6.3f}" if row.get(t) is not None else "     –" for t in names)
            print(f"  {_name(r['checkpoint']):40s} {fname:13s} {cells}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, {"train": args.train, "test": args.test, "results": results})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
