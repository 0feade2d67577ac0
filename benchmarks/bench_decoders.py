"""Benchmark decoders: reconstruction quality and speed on held-out episodes.

Run:  .venv/bin/python benchmarks/bench_decoders.py --checkpoint checkpoints/small-wm \\
          --data out/heldout16 [--diffusion DIR] [--steps-diffusion N]
Writes benchmarks/results/decoders.json and decoders.md (a markdown table) and prints it.

Held-out episodes are drives the world model never trained on, e.g. a fresh
``wmgen collect --seed 999`` set with the checkpoint's sensor preset. For each episode
the posterior means over all its frames give the latents (the same latents for every
decoder); each decoder decodes them and is scored against the real frames
(``wmgen.studio.quality``): RGB PSNR (dB) and SSIM, BEV per-class IoU and mIoU,
temporal consistency, and decode speed (frames/s, after one untimed warm-up call, with
``--threads`` torch threads). The BEV mIoU is also given over the cells the camera sees
(``wmgen.sim.camera.bev_cells_in_view``: about half the small BEV; the rest, behind, beside
and outside the field of view, a decoder can only infer; ``research/bev_visibility.py``). A decoder-free reference row predicts every frame as the
episode's mean real frame and per-pixel majority BEV class (it sees the real frames, so
it is a bar to clear, not a model). With ``--reference-data DIR`` (the training drives) two more:
every frame predicted as one constant image, the mean frame and per-pixel majority BEV class of
all those drives (what a decoder that ignores its latent would learn), and as the mean frame of
the training drives of the same scenario and appearance (what a decoder would draw that knew
only those two labels; the appearance — clear, overcast, dusk, haze — sets the colours of most
pixels).
Decoders: ``stylegan`` = the checkpoint's jointly trained decoder; ``diffusion`` = a folder
written by ``wmgen train-decoder`` (``--diffusion``). Every decoder is given the drive's first
real frame as its appearance reference (``wmgen decode`` does the same); one that uses it
(``Decoder.uses_reference``: StyleGAN with ``appearance_dim`` > 0, diffusion) is also scored
without it, on the latent alone, as a second row.

Quality targets (a benchmark, not a test): each decoder PSNR >= 25 dB and BEV mIoU
>= 0.8 on held-out episodes.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from wmgen.data.manifest import Manifest
from wmgen.fileio import write_results
from wmgen.sim.camera import bev_cells_in_view
from wmgen.sim.config import BEV_CLASSES, SensorConfig
from wmgen.studio.decode import parse_episode_ids
from wmgen.studio.decoding import decode_latents, reference_frame, resolve_decoder
from wmgen.studio.episodes import check_model_shapes, check_sensors, load_recorded, recorded_drives
from wmgen.studio.imagine import warm_up
from wmgen.studio.quality import bev_iou, mean_metrics, reconstruction_metrics

BASELINE = "reference: episode-mean frame (no model)"
CONSTANT = "reference: training-set mean frame (no model)"
GROUP = "reference: training mean frame of the drive's scenario + appearance (no model, given both)"
TARGETS = {"psnr_db": 25.0, "bev_miou": 0.8}  # what a decoder row must reach to be called met
RESULTS = Path(__file__).resolve().parent / "results"


def decode_timed(decoder, latents: torch.Tensor, steps: int | None, reference: torch.Tensor | None) -> tuple:
    decode_latents(decoder, latents[:, :2], steps, reference=reference)  # untimed: first-call allocations
    t0 = time.perf_counter()
    out = decode_latents(decoder, latents, steps, generator=torch.Generator().manual_seed(0), reference=reference)
    return out, time.perf_counter() - t0



def _frame_stats(rgb: np.ndarray, bev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sum of the RGB frames in [0, 1] (NCAM, H, W, 3), count of each BEV class per cell (C, Hb, Wb))."""
    counts = np.stack([(bev == c).sum(0) for c in range(len(BEV_CLASSES))])
    return rgb.astype(np.float64).sum(0) / 255.0, counts


def training_frame_sums(data) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray, int]]:
    """Per (scenario, appearance) of ``data``'s drives, all of them: (sum of the RGB frames in
    [0, 1] (NCAM, H, W, 3), count of each BEV class per cell (C, Hb, Wb), frames)."""
    sums: dict[tuple[str, str], tuple[np.ndarray, np.ndarray, int]] = {}
    for d in recorded_drives(data):
        ep = load_recorded(data, int(d["index"]))
        new = (*_frame_stats(ep.rgb, ep.bev), ep.frames)
        key = (ep.scenario, ep.appearance)
        sums[key] = tuple(a + b for a, b in zip(sums[key], new)) if key in sums else new
    return sums


def mean_frame(sums: dict, keys=None) -> tuple[np.ndarray, np.ndarray]:
    """(mean RGB frame in [0, 1] (NCAM, H, W, 3), majority BEV class per cell (Hb, Wb)) over the
    groups ``keys`` of ``training_frame_sums`` (default: all of them)."""
    picked = [sums[k] for k in (sums if keys is None else keys)]
    frames = sum(n for _, _, n in picked)
    return (sum(r for r, _, _ in picked) / frames).astype(np.float32), sum(c for _, c, _ in picked).argmax(0)


def _in_view(m: dict, real_bev: np.ndarray, decoded_bev: np.ndarray, view: np.ndarray) -> dict:
    """Add ``bev_miou_in_view`` / ``bev_iou_in_view``: BEV mIoU and per-class IoU over the cells
    the camera sees (``view``, (Hb, Wb))."""
    iou = bev_iou(decoded_bev[:, view], real_bev[:, view], BEV_CLASSES)
    m["bev_miou_in_view"], m["bev_iou_in_view"] = iou["miou"], iou["per_class"]
    return m


def _constant_row(ep, drive: int, n: int, rgb: np.ndarray, bev: np.ndarray, view: np.ndarray) -> dict:
    """Metrics of predicting each of ``ep``'s first n frames as the one image ``rgb`` / ``bev``."""
    decoded_bev = np.broadcast_to(bev, ep.bev[:n].shape)
    m = reconstruction_metrics(ep.rgb[:n], np.broadcast_to(rgb, ep.rgb[:n].shape), ep.bev[:n],
                               decoded_bev, BEV_CLASSES)
    m.update(decode_fps=None, drive=drive, scenario=ep.scenario, appearance=ep.appearance)
    return _in_view(m, ep.bev[:n], decoded_bev, view)


def bench(args: argparse.Namespace) -> dict:
    from wmgen.model.pretrained import load_world_model

    torch.set_num_threads(args.threads)
    model, meta = load_world_model(args.checkpoint)
    decoders = {
        "stylegan": resolve_decoder(model, "stylegan", args.stylegan, model_checkpoint=meta["path"])
    }
    if args.diffusion:
        decoders["diffusion"] = resolve_decoder(
            model, "diffusion", args.diffusion, model_checkpoint=meta["path"]
        )
    ids = parse_episode_ids(args.episodes) or tuple(
        int(d["index"]) for d in recorded_drives(args.data)
    )
    # (row, decoder name, whether it is given the drive's first frame as appearance reference): a
    # decoder that uses the reference is scored with it and, as its own row, on the latent alone
    runs = [(name, name, True) for name in decoders]
    runs += [(f"{name}, latent only (no reference frame)", name, False)
             for name, d in decoders.items() if d.uses_reference]
    rows: dict[str, list[dict]] = {row: [] for row, _, _ in runs}
    sums = training_frame_sums(args.reference_data) if args.reference_data else None
    constant = mean_frame(sums) if sums else None
    groups = {key: mean_frame(sums, [key]) for key in sums} if sums else {}
    # the BEV cells the camera sees: the rest (behind, beside, outside the field of view) a
    # decoder can only infer (research/bev_visibility.py)
    view = bev_cells_in_view(SensorConfig.from_dict(Manifest.load(args.data).sensor_config))
    for i in ids:
        ep = load_recorded(args.data, i)
        check_sensors(ep, meta.get("sensors"), f"checkpoint {meta['path']}")
        check_model_shapes(ep, model)
        n = ep.frames if args.frames is None else min(args.frames, ep.frames)
        with torch.no_grad():
            latents = warm_up(model, ep, n).latents  # (1, n, L)
        for name, dec_name, with_reference in runs:
            out, seconds = decode_timed(
                decoders[dec_name], latents, args.steps_diffusion if decoders[dec_name].takes_steps else None,
                reference_frame(ep.rgb[0]) if with_reference else None,
            )
            rgb = out.rgb[0].permute(0, 1, 3, 4, 2).numpy()  # (n, NCAM, H, W, 3)
            m = reconstruction_metrics(ep.rgb[:n], rgb, ep.bev[:n], out.bev[0].numpy(), BEV_CLASSES)
            _in_view(m, ep.bev[:n], out.bev[0].numpy(), view)
            m.update(
                decode_fps=n / seconds, drive=i, scenario=ep.scenario, appearance=ep.appearance
            )
            rows[name].append(m)
            print(
                f"drive {i} ({ep.scenario}, {n} frames) {name}: PSNR {m['psnr_db']:.2f} dB, "
                f"SSIM {m['ssim']:.3f}, mIoU {m['bev_miou']:.3f}, {m['decode_fps']:.0f} fps",
                file=sys.stderr,
            )
        # a decoder-free reference: every frame predicted as the episode's mean real frame and
        # per-pixel majority BEV class; a decoder near it has learned little beyond the average
        rgb_sum, counts = _frame_stats(ep.rgb[:n], ep.bev[:n])
        rows.setdefault(BASELINE, []).append(_constant_row(ep, i, n, (rgb_sum / n).astype(np.float32), counts.argmax(0), view))
        if constant is not None:
            if constant[0].shape != ep.rgb.shape[1:] or constant[1].shape != ep.bev.shape[1:]:
                raise SystemExit(f"--reference-data {args.reference_data}: its frames {constant[0].shape} / BEV "
                                 f"{constant[1].shape} differ from {args.data}'s; give drives of the same sensors")
            rows.setdefault(CONSTANT, []).append(_constant_row(ep, i, n, *constant, view))
            # what a decoder that recognised only the scenario and the appearance would draw
            # (falls back to the whole set's mean for a combination no training drive has)
            key = (ep.scenario, ep.appearance)
            row = _constant_row(ep, i, n, *groups.get(key, constant), view)
            row["reference_group"] = list(key) if key in groups else "all"
            rows.setdefault(GROUP, []).append(row)
    results = {}
    for name, per_episode in rows.items():
        mean = mean_metrics(per_episode, extra=("bev_miou_in_view",))
        results[name] = {"mean": mean, "episodes": per_episode}
        if name in decoders:
            results[name]["targets"] = {
                k: {"target": v, "measured": mean[k], "met": mean[k] is not None and mean[k] >= v}
                for k, v in TARGETS.items()
            }
    return {
        "checkpoint": meta["path"],
        "checkpoint_git_commit": meta.get("provenance", {}).get("git_commit"),
        "data": str(args.data),
        "episodes": list(ids),
        "reference_data": str(args.reference_data) if args.reference_data else None,
        "frames_per_episode": args.frames,
        "steps_diffusion": args.steps_diffusion,
        "torch_threads": args.threads,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "torch": torch.__version__,
        "decoders": results,
    }


def markdown(res: dict) -> str:
    lines = [
        (
            f"Decoder quality on held-out episodes `{res['data']}` (drives {res['episodes']}), "
            f"checkpoint `{res['checkpoint']}`, {res['torch_threads']} torch thread(s)."
        ),
        "",
        "| decoder | frames | RGB PSNR (dB) | RGB SSIM | BEV mIoU | BEV mIoU in view | "
        + " | ".join(f"IoU {c}" for c in BEV_CLASSES)
        + " | temporal consistency | sharpness | decode fps |",
        "|---" * (9 + len(BEV_CLASSES)) + "|",
    ]

    def f(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    for name, r in res["decoders"].items():
        m = r["mean"]
        ious = " | ".join(f(m["bev_iou"].get(c), ".3f") for c in BEV_CLASSES)
        lines.append(
            f"| {name} | {m['frames']} | {f(m['psnr_db'], '.2f')} | {f(m['ssim'], '.3f')} | "
            f"{f(m['bev_miou'], '.3f')} | {f(m.get('bev_miou_in_view'), '.3f')} | {ious} | {f(m['temporal_consistency'], '.4f')} | "
            f"{f(m.get('sharpness'), '.2f')} | {f(m['decode_fps'], '.0f')} |"
        )
    # the appearance sets the colour of most pixels: PSNR per appearance shows which ones a
    # decoder tells apart (mean over the drives of each; a drive's PSNR is its frames' mean)
    apps = sorted({e["appearance"] for r in res["decoders"].values() for e in r["episodes"]})
    lines += ["", "RGB PSNR (dB) by appearance (drives):", "",
              "| decoder | " + " | ".join(apps) + " |", "|---" * (1 + len(apps)) + "|"]
    for name, r in res["decoders"].items():
        by = [[e["psnr_db"] for e in r["episodes"] if e["appearance"] == a] for a in apps]
        lines.append(f"| {name} | " + " | ".join(f"{np.mean(v):.2f} ({len(v)})" if v else "n/a" for v in by) + " |")
    t = res["decoders"]["stylegan"].get("targets", {})
    if t:
        lines += [
            "",
            "Targets (stylegan): "
            + ", ".join(
                f"{k} >= {v['target']} ({'met' if v['met'] else 'not met'}: "
                f"{f(v['measured'], '.3f')})"
                for k, v in t.items()
            ),
        ]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="checkpoints/small-wm")
    p.add_argument(
        "--data", required=True, help="held-out dataset directory (e.g. wmgen collect --seed 999)"
    )
    p.add_argument("--episodes", default="all", help="drive indices: 0,2,5-7 or all (default)")
    p.add_argument("--frames", type=int, default=None, help="frames per episode (default: all)")
    p.add_argument(
        "--stylegan",
        default=None,
        metavar="DIR",
        help="a saved stylegan folder instead of the joint one",
    )
    p.add_argument(
        "--diffusion",
        default=None,
        metavar="DIR",
        help="a diffusion decoder folder (wmgen train-decoder)",
    )
    p.add_argument("--steps-diffusion", type=int, default=None, help="diffusion sampling steps")
    p.add_argument("--reference-data", default=None, metavar="DIR",
                   help="training drives: adds a constant-image reference row (their mean frame)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--out", default=str(RESULTS / "decoders.json"))
    args = p.parse_args()
    res = bench(args)
    table = markdown(res)
    paths = write_results(args.out, res, table)
    print(table)
    print(f"wrote {paths[0]} and {paths[1]}")


if __name__ == "__main__":
    main()
