"""How well can a decoder render real frames when its latent is free? (GLO-style check.)

Each of N real frames of a dataset gets its own free latent code; the StyleGAN decoder
and the codes are trained together to reconstruct the frames (RGB + BEV, the decoder's
own loss). A decoder that fits here but not on a world model's latents is limited by
what the latents carry, not by its architecture. Compares the plain decoder with the
``spatial_input`` and ``skip`` options, each with and without StyleGAN's equalized learning
rate (same seed, batches and steps).

    python research/decoder_capacity.py --data data/small256 [--frames 32] [--steps 300]

Writes ``research/results/decoder_capacity.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from wmgen.data.dataset import EpisodeWindowDataset
from wmgen.decoders.base import DecoderSpec
from wmgen.decoders.registry import build_decoder
from wmgen.fileio import atomic_write_json

VARIANTS = {
    "plain": {},
    "spatial_input": {"spatial_input": True},
    "spatial_input+skip": {"spatial_input": True, "skip": True},
    "plain, no equalized lr": {"equalized_lr": False},
    "spatial_input+skip, no equalized lr": {"spatial_input": True, "skip": True, "equalized_lr": False},
}


def fit(rgb, bev, spec, options: dict, config: dict, steps: int, batch: int, seed: int) -> dict:
    torch.manual_seed(seed)
    dec = build_decoder("stylegan", spec, {**config, **options})
    codes = torch.nn.Parameter(torch.randn(rgb.shape[0], 1, spec.latent_dim))
    params = list(dec.parameters()) + [codes]
    opt = torch.optim.AdamW(params, lr=6e-4)
    g = torch.Generator().manual_seed(seed)
    start = time.perf_counter()
    for _ in range(steps):
        b = torch.randint(0, rgb.shape[0], (batch,), generator=g)
        loss, terms = dec.loss(codes[b], rgb[b], bev[b])
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
    with torch.no_grad():
        out = dec(codes)
        loss, terms = dec.loss(codes, rgb, bev)
        mse = float(((out.rgb - rgb) ** 2).mean())
    return {
        "rgb_loss": float(terms["rgb"]), "bev_loss": float(terms["bev"]),
        "psnr_db": 10 * float(torch.log10(torch.tensor(1.0 / mse))),
        "bev_accuracy": float((out.bev_logits.argmax(2) == bev).float().mean()),
        "seconds": time.perf_counter() - start,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--frames", type=int, default=32)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--latent-dim", type=int, default=192, help="code size (the small preset's s + H: 192)")
    p.add_argument("--config", default='{"style_dim": 96, "base_channels": 64, "min_channels": 16}',
                   help="stylegan config as JSON (default: the small preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="research/results/decoder_capacity.json")
    args = p.parse_args(argv)
    import json

    torch.set_num_threads(1)
    ds = EpisodeWindowDataset(args.data, window=1, stride=37)
    idx = torch.randperm(len(ds), generator=torch.Generator().manual_seed(args.seed))[: args.frames].tolist()
    items = [ds[i] for i in idx]
    rgb = torch.stack([torch.as_tensor(it["rgb"]) for it in items])  # (N, 1, NCAM, 3, H, W)
    bev = torch.stack([torch.as_tensor(it["bev"]) for it in items]).long()  # (N, 1, Hb, Wb)
    spec = DecoderSpec(latent_dim=args.latent_dim, num_cameras=rgb.shape[2], image_height=rgb.shape[-2],
                       image_width=rgb.shape[-1], bev_size=bev.shape[-1], bev_classes=5)
    config = json.loads(args.config)
    results = {}
    for name, options in VARIANTS.items():
        results[name] = fit(rgb, bev, spec, options, config, args.steps, args.batch_size, args.seed)
        r = results[name]
        print(f"{name:36s} RGB loss {r['rgb_loss']:.4f}  BEV loss {r['bev_loss']:.3f}  PSNR {r['psnr_db']:.1f} dB  "
              f"BEV accuracy {r['bev_accuracy']:.3f}  ({r['seconds']:.0f} s)", flush=True)
    atomic_write_json(args.out, {"args": vars(args), "results": results})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
