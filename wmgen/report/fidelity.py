"""Is imagination faithful? Imagined futures scored against the simulator's, beside two baselines.

A small ``wmgen fidelity`` run (``wmgen.fidelity.run.run_fidelity``) with the report's
checkpoint, decoder, scenarios and warm-up: ``fidelity_drives`` fresh held-out drives per
scenario, one start each (after ``warmup`` real frames), every plan of ``fidelity_plans`` run
from it in the prior and in a fork of the simulator under the same actions. Per horizon the
decoded frames are scored against the simulated ones, beside *frozen* (the last real frame
repeated) and *ego-warp* (the last real frame moved by the true ego-motion, a static world):
BEV IoU pooled over forks per class, mIoU, PSNR, SSIM; a collision read from each BEV
sequence is checked against the simulator's crash. The forks with the lowest model mIoU at
the longest horizon become clips, imagined beside simulated.

Only numbers go to report.json; the forks' frames are used for the clips and dropped.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from wmgen.report.sections import _r, _section, _unavailable

PREDICTORS = ("model", "frozen", "ego_warp")
LABELS = {"model": "model", "frozen": "frozen", "ego_warp": "ego-warp"}  # short names: legends, table heads
VERDICT_HORIZON_S = 1.0  # the verdict compares the predictors at the horizon nearest to this
FEW_FORKS = 30  # below this many forks the verdict says it is a first look


def fidelity_config(cfg, choice=None):
    """The ``FidelityConfig`` of the report's small run (frames kept for clips, nothing written);
    ``choice`` (the report's DecoderChoice) sets its decoder, else FidelityConfig's default stays."""
    from wmgen.fidelity.run import FidelityConfig

    decoder = {} if choice is None else {"decoder": choice.name, "decoder_checkpoint": choice.folder}
    return FidelityConfig(  # with keep_frames nothing is written to ``out``
        checkpoint=cfg.checkpoint, out=str(Path(cfg.out).with_suffix(".fidelity.json")), **decoder,
        scenarios=tuple(cfg.scenarios), seeds=cfg.fidelity_drives,
        starts_per_drive=1, plans=tuple(cfg.fidelity_plans), horizons=tuple(cfg.fidelity_horizons),
        warmup=cfg.warmup, workers=cfg.workers, keep_frames=True, progress=False,
    )


def _method(cfg, fcfg) -> str:
    ttc = f" or the time to collision ahead falls under {fcfg.ttc_s:g} s" if fcfg.ttc_s > 0 else ""
    return (f"From one start (after {cfg.warmup} real frames) in each of {cfg.fidelity_drives} fresh held-out "
            f"drive(s) per scenario ({', '.join(cfg.scenarios)}), each plan "
            f"({', '.join(cfg.fidelity_plans)}) runs in the prior, decoded, and in a fork of the simulator under "
            "the same actions; at each horizon the decoded BEV is scored against the simulated one (IoU pooled "
            "over forks, Σ intersection / Σ union per class; mIoU its mean over the classes present) and the "
            "decoded camera by PSNR, beside two baselines: frozen (the last real frame repeated) and ego-warp "
            "(the last real frame moved by the simulator's true ego-motion, as if the world stood still); a "
            f"collision is read from a BEV sequence when a vehicle pixel comes within {fcfg.contact_m:g} m of the "
            f"ego's box{ttc}, and the simulator's crash within the horizon is the truth.")


# ----------------------------------------------------------------------------- numbers


def _scores(s: dict) -> dict:
    """One predictor's numbers at one horizon (``run.summarise_scores``), rounded for JSON."""
    return {"n": s["n"], "vehicle_iou": _r(s["iou"]["vehicle"]), "miou": _r(s["miou"]),
            "psnr_db": _r(s["psnr_db"], 2), "ssim": _r(s["ssim"]), "iou": {c: _r(v) for c, v in s["iou"].items()}}


def horizon_rows(group: dict, steps: dict[str, int]) -> list[dict]:
    """Per horizon (a list: labels such as "0.5" cannot be keys of a dotted JSON path)."""
    return [{"label": label, "horizon_s": float(label), "steps": steps[label],
             "predictors": {p: _scores(group["horizons"][label][p]) for p in PREDICTORS}}
            for label in group["horizons"]]


def collision_rows(group: dict) -> list[dict]:
    return [{"label": label, "horizon_s": float(label), "forks": c["n"], "crashed": c["crashed"],
             "predictors": {name: {k: (_r(v) if k in ("precision", "recall") else v) for k, v in p.items()}
                            for name, p in c["predictors"].items()}}
            for label, c in group["collision"].items()]


def fork_miou(record: dict, label: str, predictor: str) -> float | None:
    """One fork's mIoU at one horizon: inter / union per class present, averaged."""
    s = record["scores"][label][predictor]
    ious = [i / u for i, u in zip(s["inter"], s["union"]) if u]
    return float(np.mean(ious)) if ious else None


def worst_forks(records: list[dict], label: str, n: int) -> list[int]:
    """Indices of the ``n`` forks with the lowest model mIoU at ``label``, the worst first."""
    scored = [(m, i) for i, r in enumerate(records) if (m := fork_miou(r, label, "model")) is not None]
    return [i for _, i in sorted(scored)[:n]]


def _left_road(records: list[dict], plan: str, steps: int) -> int:
    """Forks of ``plan`` whose simulated ego left the road within ``steps`` frames."""
    return sum(r["plan"] == plan and r["collision"]["off_road_step"] is not None
               and r["collision"]["off_road_step"] <= steps for r in records)


def _worst_row(record: dict, label: str) -> dict:
    c = record["collision"]  # steps are frames after t0 (10 Hz)
    return {"scenario": record["scenario"], "seed": record["seed"], "t0": record["t0"], "plan": record["plan"],
            "horizon_s": float(label), "crash_step": c["sim_step"], "off_road_step": c["off_road_step"],
            "miou": {p: _r(fork_miou(record, label, p)) for p in PREDICTORS}}


def _nearest(rows: list[dict], seconds: float) -> dict:
    return min(rows, key=lambda r: (abs(r["horizon_s"] - seconds), r["horizon_s"]))


def verdict(rows: list[dict], collision: list[dict], forks: int) -> str:
    """One sentence from the numbers: vehicles against frozen, the whole BEV against ego-warp,
    and the collision forecast at the longest horizon."""
    row = _nearest(rows, VERDICT_HORIZON_S)
    m, f, e = (row["predictors"][p] for p in PREDICTORS)
    if m["vehicle_iou"] is None or f["vehicle_iou"] is None:
        vehicles = "no vehicle was in view to compare"
    else:
        than = "better than" if m["vehicle_iou"] > f["vehicle_iou"] else "no better than"
        vehicles = (f"the imagined vehicles overlap the simulator's {than} the frozen last frame does "
                    f"(vehicle IoU {m['vehicle_iou']:.3f} vs {f['vehicle_iou']:.3f})")
    if m["miou"] is None or e["miou"] is None:
        scene = "the BEVs have no class to compare"
    else:
        near = "closer to" if m["miou"] > e["miou"] else "further from"
        scene = (f"the whole imagined BEV is {near} the simulator's than the static-world ego-warp is "
                 f"(mIoU {m['miou']:.2f} vs {e['miou']:.2f})")
    text = f"At {row['label']} s, over {forks} forks, {vehicles}, and {scene}"
    if collision:
        c = collision[-1]
        p = c["predictors"]["model"]
        if c["crashed"] == 0:
            text += f"; no fork crashed within {c['label']} s, so the collision forecast is untested"
        else:
            text += (f"; of the {c['crashed']} fork(s) that crashed within {c['label']} s the model foresaw "
                     f"{p['tp']}, with {p['fp']} false alarm(s)")
    if forks < FEW_FORKS:
        text += f" ({forks} forks: a first look, not a measurement)"
    return text + "."


def findings(rows: list[dict], collision: list[dict]) -> list[str]:
    """The section's flags: vehicles no better than frozen; crashes missed; false alarms."""
    out = []
    row = _nearest(rows, VERDICT_HORIZON_S)
    m, f = row["predictors"]["model"], row["predictors"]["frozen"]
    if m["vehicle_iou"] is not None and f["vehicle_iou"] is not None and m["vehicle_iou"] <= f["vehicle_iou"]:
        out.append(f"at {row['label']} s the imagined vehicles overlap the simulator's no better than the frozen "
                   f"last frame (vehicle IoU {m['vehicle_iou']:.3f} vs {f['vehicle_iou']:.3f}, {m['n']} forks)")
    if collision:
        c = collision[-1]
        p = c["predictors"]["model"]
        if p["fn"]:
            out.append(f"the model foresaw {p['tp']} of the {c['crashed']} crash(es) within {c['label']} s in the "
                       "simulator")
        if p["fp"]:
            out.append(f"the model read a collision within {c['label']} s in {p['fp']} fork(s) that did not crash")
    return out


# ----------------------------------------------------------------------------- media


def horizon_plot(rows: list[dict]) -> str:
    """Vehicle IoU, mIoU and PSNR against the horizon, one line per predictor (PNG data URI)."""
    import base64
    import io

    import matplotlib

    matplotlib.use("Agg")  # reports are written on headless machines
    import matplotlib.pyplot as plt

    x = [r["horizon_s"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(10.5, 3.0), dpi=90)
    for ax, (key, ylabel) in zip(axes, (("vehicle_iou", "vehicle IoU"), ("miou", "BEV mIoU"),
                                        ("psnr_db", "camera PSNR [dB]"))):
        for p in PREDICTORS:
            y = [np.nan if r["predictors"][p][key] is None else r["predictors"][p][key] for r in rows]
            ax.plot(x, y, marker="o", linewidth=1.2, label=LABELS[p])
        ax.set_xlabel("horizon [s]")
        ax.set_ylabel(ylabel)
        ax.set_xticks(x)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle("Imagined vs simulated frames, against the frozen and ego-warp baselines", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def fork_clip(imagined, sim) -> np.ndarray:
    """(K+1, H, W, 3) frames: imagined camera | simulated camera | imagined BEV | simulated BEV
    (first camera), red-framed once the simulated ego has crashed or left the road."""
    from wmgen.report.media import even, imagined_vs_simulated_panel

    return np.stack([even(imagined_vs_simulated_panel(imagined.rgb[j, 0], sim.rgb[j, 0], imagined.bev[j],
                                                      sim.bev[j], marker=bool(sim.crashed[j] or not sim.on_road[j])))
                     for j in range(len(sim.bev))])


# ----------------------------------------------------------------------------- section


def fidelity(ctx) -> tuple[dict, dict]:
    from wmgen.fidelity.run import run_fidelity
    from wmgen.report import core

    cfg = ctx.cfg
    fcfg = fidelity_config(cfg, ctx.choice)
    title = "Is imagination faithful?"  # no colon: the summary and the nav show a title up to its first one
    method = _method(cfg, fcfg)
    if not cfg.fidelity:
        return _unavailable("fidelity", title, method, "skipped (--no-fidelity).")
    if not ctx.has_prior:
        return _unavailable("fidelity", title, method,
                            f"This is a behaviour-cloning (mode {ctx.model.cfg.mode!r}) checkpoint: it has no prior, "
                            "so it imagines no futures to hold against the simulator.")
    t0 = time.perf_counter()
    result = run_fidelity(fcfg)
    records, frames = result["fork_records"], result["frames"]
    if not records:
        return _unavailable("fidelity", title, method,
                            f"No drive lasted the {max(fcfg.horizons):g} s after its start that a fork needs "
                            "(crashed or left the road first).")
    group = result["summary"]["all"]
    rows, collision = horizon_rows(group, result["horizon_steps"]), collision_rows(group)
    last = rows[-1]["label"]
    thresholds = {"contact_m": fcfg.contact_m, **({"ttc_s": fcfg.ttc_s} if fcfg.ttc_s > 0 else {})}
    sec = _section("fidelity", title, method, thresholds=thresholds,
                   forks=len(records), drives=result["drives"], plans=list(cfg.fidelity_plans),
                   horizons=rows, collision=collision)
    k = rows[-1]["steps"]
    sec["per_plan"] = [{"plan": p.name, "forks": g["n"], "left_road": _left_road(records, p.name, k),
                        "predictors": {q: _scores(g["horizons"][last][q]) for q in PREDICTORS}}
                       for p in fcfg.plan_objects() if (g := result["summary"].get(f"plan:{p.name}"))]
    worst = worst_forks(records, last, cfg.fidelity_clips)
    sec["worst"] = [_worst_row(records[i], last) for i in worst]
    sec["verdict"] = verdict(rows, collision, len(records))
    sec["flags"] += findings(rows, collision)
    videos = []
    for i, w in zip(worst, sec["worst"]):
        events = [f"{what} {0.1 * w[key]:.1f} s in" for what, key in (("crashed", "crash_step"),
                                                                          ("left the road", "off_road_step"))
                  if w[key] is not None]
        crash = f"; in the simulator the ego {' and '.join(events)} (red frame)" if events else ""
        im, sim = frames[i]["imagined"], frames[i]["sim"]
        videos.append(core.clip_item(
            fork_clip(im, sim), max(im.rgb.shape[2], im.bev.shape[1]),
            f"{w['scenario']} s{w['seed']} frame {w['t0']}, plan {w['plan']}: model mIoU {w['miou']['model']:.2f} "
            f"at {last} s{crash}. Imagined camera | simulated camera | imagined BEV | simulated BEV; frame 0 is the "
            "last real frame (for the model, its posterior reconstruction)"))
    plot = {"uri": horizon_plot(rows), "caption": "vehicle IoU, mIoU and PSNR per horizon: model against the "
                                                  "frozen and ego-warp baselines"}
    sec["wall_s"] = _r(time.perf_counter() - t0, 1)
    return sec, {"images": [plot], "videos": videos}
