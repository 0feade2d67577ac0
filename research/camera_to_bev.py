"""A supervised reference for the decoders' BEV: a small network from one camera frame to the BEV.

The decoders draw the BEV from the world model's latent state; no decoder has drawn the other
cars (vehicle IoU <= 0.04 on held-out drives). Is that the latent, or can these 64-pixel frames
and this much data not teach any network where the cars are? This script trains the most direct
model there is — camera frame in, BEV classes out, no latent, no history, no route — on frames of
the training drives, and scores it on held-out drives as ``benchmarks/bench_decoders.py`` scores
decoders (per-class IoU per drive, mean over drives; also over the cells the camera sees).

Network: four stride-2 convolutions (64 -> 4 px, 128 channels), a learned linear map from the 16
image positions to the 8×8 BEV positions per channel (the view transform; the camera is fixed on
the car), three upsampling convolutions to the 64×64 BEV. Loss: cross-entropy, each class weighted
by its frequency to the power -P (``--weight-power``, default 0.5: the inverse square root).
Adam, batch 32, one thread.

    python research/camera_to_bev.py --train data/small256 --test out/heldout16 --steps 1500

Writes ``research/results/camera_to_bev.json`` and ``.md`` (``--out``, without suffix).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from wmgen.data.format import read_drive
from wmgen.data.manifest import Manifest
from wmgen.fileio import write_results
from wmgen.sim.camera import bev_cells_in_view
from wmgen.sim.config import BEV_CLASSES, SensorConfig
from wmgen.studio.episodes import recorded_drives
from wmgen.studio.quality import bev_iou, mean_metrics


def load_frames(data: Path, stride: int) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Every ``stride``-th frame of every drive: first-camera RGB (N, 3, H, W) uint8, BEV (N, Hb, Wb)
    uint8, and the number of frames taken from each drive."""
    rgb, bev, counts = [], [], []
    for d in recorded_drives(data):
        rec = read_drive(data / d["file"], int(d["index"]), fields=["rgb", "bev"]).arrays
        rgb.append(rec["rgb"][::stride, 0].transpose(0, 3, 1, 2))
        bev.append(rec["bev"][::stride])
        counts.append(len(bev[-1]))
    return np.concatenate(rgb), np.concatenate(bev), counts


class CameraToBEV(nn.Module):
    def __init__(self, image: int, bev: int, classes: int, width: int = 128):
        super().__init__()
        chans = [3, 32, 64, 128, width]
        self.down = nn.Sequential(*[layer for i in range(4) for layer in (
            nn.Conv2d(chans[i], chans[i + 1], 4, stride=2, padding=1), nn.GELU())])
        self.src = (image // 16) ** 2
        self.grid = bev // 8
        self.view = nn.Linear(self.src, self.grid ** 2)  # image positions -> BEV positions
        self.up = nn.Sequential(
            nn.ConvTranspose2d(width, 64, 4, stride=2, padding=1), nn.GELU(),
            nn.ConvTranspose2d(64, 32, 4, stride=2, padding=1), nn.GELU(),
            nn.ConvTranspose2d(32, 32, 4, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(32, classes, 3, padding=1),
        )

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        f = self.down(rgb)  # (B, C, image/16, image/16)
        f = self.view(f.flatten(2)).unflatten(2, (self.grid, self.grid))
        return self.up(f)


def evaluate(net: CameraToBEV, rgb: np.ndarray, bev: np.ndarray, counts: list[int], view: np.ndarray) -> dict:
    rows, start = [], 0
    with torch.no_grad():
        for n in counts:
            x = torch.from_numpy(rgb[start:start + n]).float() / 255.0
            pred = torch.cat([net(x[i:i + 64]).argmax(1) for i in range(0, n, 64)]).numpy()
            true = bev[start:start + n]
            iou, iv = bev_iou(pred, true, BEV_CLASSES), bev_iou(pred[:, view], true[:, view], BEV_CLASSES)
            rows.append({"bev_miou": iou["miou"], "bev_iou": iou["per_class"], "frames": n,
                         "bev_miou_in_view": iv["miou"], "vehicle_in_view": iv["per_class"]["vehicle"]})
            start += n
    return mean_metrics(rows, extra=("bev_miou_in_view", "vehicle_in_view"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", required=True, help="training drives (wmgen collect)")
    ap.add_argument("--test", required=True, help="held-out drives")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--stride", type=int, default=4, help="take every N-th training frame (default 4)")
    ap.add_argument("--weight-power", type=float, default=0.5,
                    help="class weight = frequency ** -P, normalised to mean 1 (default 0.5)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="research/results/camera_to_bev", help="output path without suffix")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    sensors = SensorConfig.from_dict(Manifest.load(args.test).sensor_config)
    train_sensors = SensorConfig.from_dict(Manifest.load(args.train).sensor_config)
    if train_sensors.to_dict() != sensors.to_dict():
        raise SystemExit(f"{args.train} and {args.test} were collected with different sensors; "
                         "give drives of one preset")
    rgb, bev, _ = load_frames(Path(args.train), args.stride)
    test_rgb, test_bev, test_counts = load_frames(Path(args.test), 1)
    view = bev_cells_in_view(sensors)
    freq = np.bincount(bev.ravel(), minlength=len(BEV_CLASSES)) / bev.size
    weight = torch.tensor(np.maximum(freq, 1e-6) ** -args.weight_power, dtype=torch.float32)
    weight = weight / weight.mean()

    net = CameraToBEV(rgb.shape[-1], bev.shape[-1], len(BEV_CLASSES))
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, args.lr, total_steps=args.steps,
                                                pct_start=max(0.1, 2.0 / args.steps))
    t0, log = time.perf_counter(), []
    for step in range(1, args.steps + 1):
        idx = rng.integers(0, len(rgb), args.batch_size)
        x = torch.from_numpy(rgb[idx]).float() / 255.0
        y = torch.from_numpy(bev[idx]).long()
        loss = nn.functional.cross_entropy(net(x), y, weight=weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == args.steps:
            log.append({"step": step, "loss": loss.item(), "elapsed_s": time.perf_counter() - t0})
            print(f"step {step}: loss {log[-1]['loss']:.3f} ({log[-1]['elapsed_s']:.0f} s)", file=sys.stderr)
    seconds = time.perf_counter() - t0
    result = {
        "train": args.train, "test": args.test, "train_frames": len(rgb), "test_frames": len(test_rgb),
        "steps": args.steps, "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed,
        "threads": args.threads, "train_seconds": seconds, "weight_power": args.weight_power,
        "class_weights": weight.tolist(),
        "parameters": sum(p.numel() for p in net.parameters()), "log": log,
        "test_metrics": evaluate(net, test_rgb, test_bev, test_counts, view),
    }
    table = to_markdown(result)
    write_results(Path(args.out).with_suffix(".json"), result, table)
    print(table)
    return 0


def to_markdown(r: dict) -> str:
    m = r["test_metrics"]

    def f(v):
        return "–" if v is None else f"{v:.3f}"

    return "\n".join([
        (f"Camera frame -> BEV, trained {r['steps']} steps × {r['batch_size']} on {r['train_frames']} frames of "
         f"`{r['train']}` ({r['train_seconds']:.0f} s, {r['threads']} thread(s), {r['parameters'] / 1e6:.2f} M "
         f"parameters, class weights frequency^-{r.get('weight_power', 0.5):g}), scored on `{r['test']}` "
         f"({r['test_frames']} frames):"),
        "",
        "| BEV mIoU | BEV mIoU in view | " + " | ".join(f"IoU {c}" for c in BEV_CLASSES) + " | IoU vehicle in view |",
        "|---|---|" + "---|" * len(BEV_CLASSES) + "---|",
        (f"| {f(m['bev_miou'])} | {f(m['bev_miou_in_view'])} | "
         + " | ".join(f(m["bev_iou"].get(c)) for c in BEV_CLASSES) + f" | {f(m['vehicle_in_view'])} |"),
    ]) + "\n"


if __name__ == "__main__":
    sys.exit(main())
