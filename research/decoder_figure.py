"""The README's side-by-side picture of the decoders (docs/decoders.png).

One recorded drive, a few of its frames: the real camera, each decoder's RGB, the real
BEV, each decoder's BEV, one row each. The latents are the posterior means over the
drive (as in ``bench_decoders.py``), so every decoder renders the same states.

    python research/decoder_figure.py --checkpoint checkpoints/small-wm --data out/heldout-small \\
        --diffusion checkpoints/small-wm-diffusion [--stylegan DIR] [--episode 0] \\
        [--frames 0,20,40,60,80,99] --out docs/decoders.png
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from wmgen.sim.bev import colorize_bev
from wmgen.studio.decoding import decode_latents, reference_frame, resolve_decoder
from wmgen.studio.episodes import check_model_shapes, check_sensors, load_recorded
from wmgen.studio.imagine import warm_up
from wmgen.studio.render import put_text, to_uint8, upscale

TILE = 128  # px per frame
LABEL = 16  # px of caption above each tile


def _tile(img: np.ndarray, caption: str) -> np.ndarray:
    body = upscale(to_uint8(img), TILE)
    out = np.full((TILE + LABEL, body.shape[1], 3), 24, np.uint8)
    out[LABEL:] = body
    put_text(out, caption, (3, LABEL - 4), scale=0.35)
    return out


def figure(args: argparse.Namespace) -> np.ndarray:
    from wmgen.training.checkpoint import load_model

    model, meta = load_model(args.checkpoint)
    model.eval()
    ep = load_recorded(args.data, args.episode)
    check_sensors(ep, meta.get("sensors"), f"checkpoint {meta['path']}")
    check_model_shapes(ep, model)
    frames = [int(f) for f in args.frames.split(",")]
    if max(frames) >= ep.frames:
        raise SystemExit(f"--frames: drive {args.episode} has {ep.frames} frames (0..{ep.frames - 1})")
    decoders = {"stylegan": resolve_decoder(model, "stylegan", args.stylegan, model_checkpoint=meta["path"])}
    if args.diffusion:
        decoders["diffusion"] = resolve_decoder(model, "diffusion", args.diffusion, model_checkpoint=meta["path"])
    torch.manual_seed(0)
    with torch.no_grad():
        latents = warm_up(model, ep, max(frames) + 1).latents  # (1, n, L)
        ref = reference_frame(ep.rgb[0])  # the appearance reference of decoders that take one
        decoded = {name: decode_latents(d, latents, steps=args.steps_diffusion, reference=ref)
                   for name, d in decoders.items()}
    rows = [[_tile(ep.rgb[f, 0], "real camera") for f in frames]]
    for name, out in decoded.items():
        rows.append([_tile(out.rgb[0, f, 0].permute(1, 2, 0).numpy(), f"decoded RGB ({name})") for f in frames])
    rows.append([_tile(colorize_bev(ep.bev[f]), "real BEV") for f in frames])
    for name, out in decoded.items():
        rows.append([_tile(colorize_bev(out.bev[0, f].numpy()), f"decoded BEV ({name})") for f in frames])
    grid = np.concatenate([np.concatenate(r, axis=1) for r in rows], axis=0)
    foot = np.full((LABEL, grid.shape[1], 3), 24, np.uint8)
    for k, f in enumerate(frames):
        put_text(foot, f"frame {f}", (k * grid.shape[1] // len(frames) + 3, LABEL - 4), scale=0.35)
    return np.concatenate([grid, foot], axis=0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="checkpoints/small-wm")
    p.add_argument("--data", required=True, help="dataset directory (held-out drives)")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--frames", default="0,20,40,60,80,99", help="comma-separated frame indices")
    p.add_argument("--stylegan", default=None, help="a saved stylegan folder instead of the joint one")
    p.add_argument("--diffusion", default=None, help="a diffusion decoder folder (wmgen train-decoder)")
    p.add_argument("--steps-diffusion", type=int, default=4)
    p.add_argument("--out", default="docs/decoders.png")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    img = figure(args)
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise SystemExit("could not encode the PNG")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_bytes(png.tobytes())
    os.replace(tmp, out)  # atomic: a reader sees the old picture or the new one
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
