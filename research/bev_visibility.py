"""How much of the BEV can a camera-only model know? The ceiling on a decoder's BEV mIoU.

The BEV target covers ground the front camera never sees: behind the ego, beside it, and
outside the camera's field of view. A decoder reads only the latent state, and the latent
state is built from the camera frames (and the route and speed). Road layout outside the view
can be inferred (from the route raster, from memory of earlier frames, from the road's
regularity); a car outside the view mostly cannot, unless it was seen earlier and remembered.

This script marks, for each BEV cell, whether the camera sees it in the current frame — the
cell's ground point (or, for the vehicle class, the point 1.5 m above it: a car's roof shows
before its footprint does) projects inside the image — and scores three oracle decoders on a
dataset's frames with the same pooled per-class IoU as ``benchmarks/bench_decoders.py``:

* ``sees_now`` — the true BEV inside the current view; outside it, each cell's most frequent
  class in the training drives (``--train``; the test drives themselves when not given). What
  a decoder could get from the current frame alone, without memory or inference.
* ``road_everywhere_cars_in_view`` — the true static classes (off road, road, lane marking,
  ego) everywhere, vehicles only where in view (a vehicle cell out of view becomes road). A
  decoder with perfect knowledge of the road and no memory of cars: its vehicle IoU is the
  share of vehicle cells in view.
* ``no_cars`` — the true BEV with every vehicle cell drawn as road: perfect but carless.

No occlusion is modelled (a car hidden behind another counts as seen), so each is an upper
bound on what a current-frame model can draw.

    python research/bev_visibility.py --data out/heldout16 --train data/small256

Writes ``research/results/bev_visibility.json`` and ``.md`` (``--out``, without suffix).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from wmgen.data.format import read_drive
from wmgen.data.manifest import Manifest
from wmgen.fileio import write_results
from wmgen.sim.camera import bev_cells_in_view
from wmgen.sim.config import BEV_CLASSES, SensorConfig
from wmgen.studio.episodes import recorded_drives
from wmgen.studio.quality import bev_iou, mean_metrics

ROAD, VEHICLE = BEV_CLASSES.index("road"), BEV_CLASSES.index("vehicle")
CAR_HEIGHT_M = 1.5
ORACLES = ("sees_now", "road_everywhere_cars_in_view", "no_cars")


def sensor_masks(sensors: SensorConfig) -> tuple[np.ndarray, np.ndarray]:
    """(ground, vehicle) visibility masks over the BEV: a vehicle cell counts as seen when its
    ground point or the point a car's height above it is in view."""
    ground = bev_cells_in_view(sensors)
    return ground, ground | bev_cells_in_view(sensors, CAR_HEIGHT_M)


def load_bevs(data_dir: Path) -> list[np.ndarray]:
    """Each drive's BEV class rasters, (T, size, size) uint8, in plan order."""
    return [read_drive(data_dir / d["file"], int(d["index"]), fields=["bev"]).arrays["bev"]
            for d in recorded_drives(data_dir)]


def modal_classes(drives: list[np.ndarray]) -> np.ndarray:
    """Each cell's most frequent class over all the frames, (size, size)."""
    counts = sum(np.stack([(b == c).sum(0) for c in range(len(BEV_CLASSES))]) for b in drives)
    return counts.argmax(0).astype(np.uint8)


def oracles(bev: np.ndarray, ground: np.ndarray, car: np.ndarray, prior: np.ndarray) -> dict[str, np.ndarray]:
    """The three oracle predictions (see the module docstring) of BEV frames (T, size, size)."""
    is_car = bev == VEHICLE
    return {
        "sees_now": np.where(ground | (is_car & car), bev, prior[None]),
        "road_everywhere_cars_in_view": np.where(is_car & ~car[None], ROAD, bev),
        "no_cars": np.where(is_car, ROAD, bev),
    }


def visibility(data: Path, train: Path | None = None) -> dict:
    sensors = SensorConfig.from_dict(Manifest.load(data).sensor_config)
    ground, car = sensor_masks(sensors)
    drives = load_bevs(data)
    prior = modal_classes(load_bevs(train) if train else drives)
    seen = np.zeros(len(BEV_CLASSES))
    total = np.zeros(len(BEV_CLASSES))
    rows: dict[str, list[dict]] = {name: [] for name in ORACLES}
    for bev in drives:
        for i in range(len(BEV_CLASSES)):
            cells = bev == i
            total[i] += cells.sum()
            seen[i] += (cells & (car if i == VEHICLE else ground)).sum()
        for name, pred in oracles(bev, ground, car, prior).items():
            iou = bev_iou(pred, bev, BEV_CLASSES)
            rows[name].append({"bev_miou": iou["miou"], "bev_iou": iou["per_class"], "frames": len(bev)})
    frames = sum(len(b) for b in drives)
    return {
        "data": str(data), "train": str(train) if train else None, "drives": len(drives), "frames": frames,
        "bev": sensors.bev.__dict__, "cameras": [c.name for c in sensors.cameras],
        "cells_in_view": float(ground.mean()),
        "class_share_of_cells": {n: float(total[i] / (frames * ground.size)) for i, n in enumerate(BEV_CLASSES)},
        "class_share_in_view": {n: float(seen[i] / total[i]) if total[i] else None for i, n in enumerate(BEV_CLASSES)},
        # per drive, then the mean over drives: as benchmarks/bench_decoders.py scores decoders
        "oracles": {name: mean_metrics(r) for name, r in rows.items()},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="dataset to score (held-out drives)")
    ap.add_argument("--train", help="training dataset for the out-of-view prior (default: --data)")
    ap.add_argument("--out", default="research/results/bev_visibility", help="output path without suffix")
    args = ap.parse_args(argv)
    result = visibility(Path(args.data), Path(args.train) if args.train else None)
    table = to_markdown(result)
    write_results(Path(args.out).with_suffix(".json"), result, table)
    print(table)
    return 0


def to_markdown(r: dict) -> str:
    def f(v):
        return "–" if v is None else f"{v:.3f}"

    bev = r["bev"]
    lines = [
        (f"BEV cells the camera sees, `{r['data']}` ({r['drives']} drives, {r['frames']} frames; BEV "
         f"{bev['size']} px at {bev['resolution']} m/px, ego at row {bev['ego_row']}): "
         f"{100 * r['cells_in_view']:.1f} % of the raster."),
        "",
        "| class | share of all cells | share of its cells in view |",
        "|---|---|---|",
    ]
    for n in BEV_CLASSES:
        lines.append(f"| {n} | {100 * r['class_share_of_cells'][n]:.2f} % | {f(r['class_share_in_view'][n])} |")
    lines += ["", "Oracle decoders (BEV mIoU per drive, mean over drives):", "",
              "| oracle decoder | BEV mIoU | " + " | ".join(f"IoU {n}" for n in BEV_CLASSES) + " |",
              "|---|---|" + "---|" * len(BEV_CLASSES)]
    for name, iou in r["oracles"].items():
        lines.append(f"| {name} | {f(iou['bev_miou'])} | " + " | ".join(f(iou['bev_iou'].get(n)) for n in BEV_CLASSES) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
