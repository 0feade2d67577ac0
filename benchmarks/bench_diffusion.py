"""Benchmark the latent video-diffusion decoder's decoding speed on CPU.

Run:  .venv/bin/python benchmarks/bench_diffusion.py [--decoder DEC] [--threads 2] [--steps 1,2,4,8]
Writes benchmarks/results/diffusion.json and prints a table.

For each sampling-step count: frames/s of ``decode(z)`` on a 24-frame latent sequence
(batch 1, autoregressive clips; camera RGB + BEV, VAE decoding included) and of the
incremental ``stream().push(z_t)`` (one frame at a time, the viewer's path). ``--decoder``
is a decoder folder or a `wmgen train-decoder` run; without it a freshly initialised decoder
of the default (small) config for the small sensor preset (one 64x64 camera, 64x64 BEV,
latent 192) is timed: speed does not depend on the weights. Target: >= 4 frames/s at
<= 4 steps on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

from wmgen.fileio import atomic_write_json

RESULTS = Path(__file__).resolve().parent / "results" / "diffusion.json"


def _decoder(path: str | None):
    from wmgen.decoders import DecoderSpec, build_decoder

    if path:
        from wmgen.training.decoder_train import load_trained_decoder

        return load_trained_decoder(path).eval(), str(path)
    spec = DecoderSpec(
        latent_dim=192, num_cameras=1, image_height=64, image_width=64, bev_size=64, bev_classes=5
    )
    torch.manual_seed(0)
    return build_decoder("diffusion", spec).eval(), "fresh default config (small sensors)"


def time_call(fn, repeats: int) -> tuple[float, float]:
    """(best wall seconds, CPU seconds of this process in that repeat) over ``repeats`` calls.
    CPU seconds tell what the call costs when the machine is busy with other work."""
    fn()  # warm-up
    best, best_cpu = float("inf"), float("inf")
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        if wall < best:
            best, best_cpu = wall, cpu
    return best, best_cpu


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--decoder", default=None, help="decoder folder or train-decoder run (default: fresh small)"
    )
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", default="1,2,4,8", help="comma-separated sampling-step counts")
    ap.add_argument("--frames", type=int, default=24, help="frames of the decoded sequence")
    ap.add_argument(
        "--repeats", type=int, default=2, help="timed repeats per setting (best is kept)"
    )
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    decoder, source = _decoder(args.decoder)
    spec, cfg = decoder.spec, decoder.config
    z = torch.randn(1, args.frames, spec.latent_dim, generator=torch.Generator().manual_seed(0))
    rows = []
    for steps in (int(s) for s in args.steps.split(",")):
        seq, seq_cpu = time_call(lambda steps=steps: decoder.decode(z, steps=steps), args.repeats)

        def stream_run(steps: int = steps) -> None:
            stream = decoder.stream(steps=steps)
            for t in range(8):
                stream.push(z[:, t])

        push, push_cpu = (v / 8 for v in time_call(stream_run, args.repeats))
        rows.append(
            {
                "steps": steps,
                "decode_frames_per_s": args.frames / seq,
                "decode_s": seq,
                "decode_cpu_s": seq_cpu,
                "stream_frames_per_s": 1.0 / push,
                "stream_ms_per_frame": 1000 * push,
                "stream_cpu_ms_per_frame": 1000 * push_cpu,
            }
        )
        print(
            f"steps {steps:2d}: decode {args.frames / seq:6.1f} frames/s   stream {1 / push:6.1f} frames/s "
            f"({1000 * push:.0f} ms/frame; CPU s: decode {seq_cpu:.2f}, stream {push_cpu:.2f}/frame)",
            flush=True,
        )
    with torch.no_grad():
        lat = torch.randn(args.frames, decoder.lat_c, *decoder.lat_hw)
        from wmgen.decoders.diffusion.vae import decode_latents

        vae_s = time_call(lambda: decode_latents(decoder.vae, lat), args.repeats)[0]
    result = {
        "benchmark": "diffusion decoder decode speed",
        "decoder": source,
        "threads": args.threads,
        "frames": args.frames,
        "clip_frames": cfg.clip_frames,
        "context_frames": cfg.context_frames,
        "sampler": cfg.sampler,
        "camera": [spec.num_cameras, spec.image_height, spec.image_width],
        "latent_grid": [decoder.lat_c, *decoder.lat_hw],
        "params_unet_M": sum(p.numel() for p in decoder.unet.parameters()) / 1e6,
        "params_vae_M": sum(p.numel() for p in decoder.vae.parameters()) / 1e6,
        "vae_decode_frames_per_s": args.frames / vae_s,
        "rows": rows,
        "target": ">= 4 frames/s at <= 4 steps on 2 CPU cores",
        "target_met": all(r["decode_frames_per_s"] >= 4 for r in rows if r["steps"] <= 4),
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "torch": torch.__version__,
            "load_avg_1m": os.getloadavg()[0],
        },
        "command": " ".join(
            [Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]
        ),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, result)
    print(json.dumps({k: result[k] for k in ("vae_decode_frames_per_s", "target_met")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
