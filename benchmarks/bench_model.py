"""Benchmark the world model: parameters, training throughput, memory, deployment latency, DDP.

Run:  .venv/bin/python benchmarks/bench_model.py [--presets tiny,small] [--ddp] [--gpu-paper]
Writes benchmarks/results/model.json and prints a table.

* parameters per module and preset;
* training throughput (episodes/s of 12 frames, forward + backward + AdamW step) on
  synthetic batches of the preset's shapes, with 1 and 2 torch threads, and peak RSS
  of the process (each preset measured in a fresh subprocess);
* deployment step latency (encoder → GRU → posterior → policy, batch 1), median of
  200 steps, 1 and 2 threads; goal <= 10 ms for ``small``;
* ``--ddp``: `wmgen train` on a small collected dataset, 1 process vs torchrun 2 processes;
* ``--gpu-paper``: the ``paper`` preset on CUDA, a few hundred steps: episodes/s, memory.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from wmgen.fileio import atomic_write_json
from wmgen.model.presets import MODEL_PRESETS
from wmgen.model.world_model import WorldModel
from wmgen.sim.config import CameraConfig


def synthetic_batch(cfg, batch: int, window: int = 12, device: str = "cpu") -> dict:
    g = torch.Generator().manual_seed(0)
    n, img, bev = cfg.num_cameras, cfg.image_size, cfg.bev_size
    cam = CameraConfig(width=img, height=img)
    b = {
        "rgb": torch.rand(batch, window, n, 3, img, img, generator=g),
        "route": (torch.rand(batch, window, 1, bev, bev, generator=g) > 0.9).float(),
        "speed": torch.rand(batch, window, 1, generator=g) * 30,
        "action": torch.rand(batch, window, 2, generator=g) * 2 - 1,
        "ego_motion": torch.randn(batch, window, 6, generator=g),
        "bev": torch.randint(0, cfg.bev_classes, (batch, window, bev, bev), generator=g),
        "intrinsics": torch.tensor(cam.intrinsics(), dtype=torch.float32).expand(batch, n, 3, 3).contiguous(),
        "extrinsics": torch.tensor(cam.extrinsics(), dtype=torch.float32).expand(batch, n, 4, 4).contiguous(),
    }
    if cfg.range_beams:  # the range scan a grid model reads
        b["range"] = torch.rand(batch, window, cfg.range_beams, generator=g) * cfg.range_max_m
        b["range_rate"] = torch.randn(batch, window, cfg.range_beams, generator=g)
    return {k: v.to(device) for k, v in b.items()}


def preset_config(preset: str):
    """The model preset fitted to its sensor preset (``tiny-bev`` → ``tiny``'s sensors)."""
    from wmgen.model.presets import model_preset
    from wmgen.sim.config import SENSOR_PRESETS

    return model_preset(preset, SENSOR_PRESETS[preset.removesuffix("-bev")])


def param_counts(model: WorldModel) -> dict:
    def count(m):
        return sum(p.numel() for p in m.parameters())

    return {
        "featurizer": count(model.encoder.featurizer),
        "encoder_rest": count(model.encoder) - count(model.encoder.featurizer),
        "grid_encoder": count(model.grid_encoder) if hasattr(model, "grid_encoder") else 0,
        "rssm": count(model.rssm),
        "policy": count(model.policy),
        "decoder": count(model.decoder),
        "total": count(model),
    }


def measure_training(preset: str, threads: int, batch: int, steps: int, device: str = "cpu") -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = preset_config(preset)
    model = WorldModel(cfg).to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    data = synthetic_batch(cfg, batch, device=device)
    times = []
    for i in range(steps + 2):  # two warm-up steps
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        total, _ = model.loss(data)
        opt.zero_grad()
        total.backward()
        opt.step()
        if device == "cuda":
            torch.cuda.synchronize()
        if i >= 2:
            times.append(time.perf_counter() - t0)
    step_s = statistics.median(times)
    out = {"preset": preset, "threads": threads, "batch": batch, "step_s": step_s,
           "episodes_per_s": batch / step_s, "params": param_counts(model)}
    if device == "cuda":
        out["cuda_max_memory_gb"] = torch.cuda.max_memory_allocated() / 2**30
        out["device_name"] = torch.cuda.get_device_name()
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def measure_deploy(preset: str, threads: int, steps: int = 200) -> dict:
    torch.set_num_threads(threads)
    cfg = preset_config(preset)
    model = WorldModel(cfg).eval()
    b = synthetic_batch(cfg, 1, window=1)
    state = model.initial(1)
    prev = b["rgb"][:, 0]
    times = []
    for i in range(steps + 10):
        t0 = time.perf_counter()
        scan = (b["range"][:, 0], b["range_rate"][:, 0]) if "range" in b else (None, None)
        _, state = model.act(state, b["rgb"][:, 0], prev, b["route"][:, 0], b["speed"][:, 0],
                             b["ego_motion"][:, 0], b["intrinsics"], b["extrinsics"], *scan)
        if i >= 10:
            times.append(time.perf_counter() - t0)
    return {"preset": preset, "threads": threads, "median_ms": 1e3 * statistics.median(times),
            "p90_ms": 1e3 * sorted(times)[int(0.9 * len(times))]}


def in_subprocess(fn: str, *args) -> dict:
    code = f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import bench_model as b; " \
           f"print('RESULT' + json.dumps(b.{fn}(*{args!r})))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT")][-1]
    return json.loads(line[len("RESULT"):])


def measure_ddp(steps: int) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="wmgen-ddp-"))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-m", "wmgen.cli", "collect", "--out", str(tmp / "data"), "--preset", "small",
                    "--scenarios", "highway,racetrack", "--episodes", "4", "--steps", "60", "--workers", "2",
                    "--quiet"], check=True, env=env)
    common = ["train", "--data", str(tmp / "data"), "--preset", "small", "--steps", str(steps),
              "--batch-size", "4", "--quiet", "--json"]
    rows = {}
    for name, prefix, batch in (
        ("1 process", [sys.executable, "-m", "wmgen.cli"], "8"),
        ("torchrun 2 processes", [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                                  "-m", "wmgen.cli"], "4"),
    ):
        cmd = prefix + common + ["--out", str(tmp / name.replace(" ", "_"))]
        cmd[cmd.index("--batch-size") + 1] = batch  # 8 episodes per step in both
        env_run = {**env, "OMP_NUM_THREADS": "2" if name == "1 process" else "1"}
        out = subprocess.run(cmd, capture_output=True, text=True, env=env_run)
        if out.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
        summary = json.loads((tmp / name.replace(" ", "_") / "train_summary.json").read_text())
        rows[name] = summary["episodes_per_s"]
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="tiny,small")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--ddp", action="store_true")
    ap.add_argument("--gpu-paper", action="store_true")
    ap.add_argument("--out", default="benchmarks/results/model.json")
    args = ap.parse_args()
    result: dict = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                                "torch": torch.__version__}, "training": [], "deploy": []}
    for preset in args.presets.split(","):
        for threads in (1, 2):
            batch = 8 if preset != "paper" else 2
            r = in_subprocess("measure_training", preset, threads, batch, args.steps)
            result["training"].append(r)
            print(f"train  {preset:6s} {threads} thr  batch {batch}: {r['step_s']:.3f} s/step = "
                  f"{r['episodes_per_s']:.2f} episodes/s, peak RSS {r['peak_rss_mb']:.0f} MB, "
                  f"{r['params']['total'] / 1e6:.2f} M params")
            d = in_subprocess("measure_deploy", preset, threads)
            result["deploy"].append(d)
            print(f"deploy {preset:6s} {threads} thr: median {d['median_ms']:.2f} ms, p90 {d['p90_ms']:.2f} ms")
    result["params"] = {p: param_counts(WorldModel(preset_config(p))) for p in MODEL_PRESETS}
    for p, c in result["params"].items():
        print(f"params {p:6s} " + "  ".join(f"{k} {v / 1e6:.2f}M" for k, v in c.items()))
    if args.ddp:
        result["ddp"] = measure_ddp(steps=10)
        print("ddp    " + "  ".join(f"{k}: {v:.2f} episodes/s" for k, v in result["ddp"].items()))
    if args.gpu_paper and torch.cuda.is_available():
        r = measure_training("paper", 4, 16, 50, device="cuda")
        result["gpu_paper"] = r
        print(f"gpu paper ({r['device_name']}): {r['episodes_per_s']:.1f} episodes/s, "
              f"{r['cuda_max_memory_gb']:.1f} GB")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
