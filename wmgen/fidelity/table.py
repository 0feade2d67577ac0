"""The markdown tables of a ``wmgen fidelity`` result (written beside its JSON)."""

from __future__ import annotations

CLASSES = ("road", "lane_marking", "vehicle", "ego")
PREDICTOR_NAMES = {"model": "model (imagined)", "frozen": "frozen (last real frame)",
                   "ego_warp": "ego-warp (static world, true ego-motion)", "truth": "reader on the simulator's BEV"}


def _f(x, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def scores_table(group: dict) -> list[str]:
    lines = ["| horizon | predictor | road | lane marking | vehicle | ego | mIoU | PSNR dB | SSIM | lateral err m | heading err ° |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, preds in group["horizons"].items():
        for name, s in preds.items():
            lines.append(
                f"| {label} s | {PREDICTOR_NAMES[name]} | "
                + " | ".join(_f(s["iou"][c]) for c in CLASSES)
                + f" | {_f(s['miou'])} | {_f(s['psnr_db'], 2)} | {_f(s['ssim'])} | {_f(s['lateral_err_m'], 2)}"
                f" | {_f(s['heading_err_deg'], 1)} |")
    return lines


def collision_table(group: dict) -> list[str]:
    lines = ["| horizon | forks | crashed | predictor | precision | recall | TP | FP | FN |",
             "|---|---|---|---|---|---|---|---|---|"]
    for label, c in group["collision"].items():
        for name, p in c["predictors"].items():
            lines.append(f"| {label} s | {c['n']} | {c['crashed']} | {PREDICTOR_NAMES[name]} | "
                         f"{_f(p['precision'], 2)} | {_f(p['recall'], 2)} | {p['tp']} | {p['fp']} | {p['fn']} |")
    return lines


def reliability_table(group: dict, label: str) -> list[str]:
    c = group["collision"].get(label)
    if c is None:
        return []
    lines = [(f"Reliability at {label} s: the model's smallest decoded gap between the ego and a vehicle "
              "up to the horizon, against the simulator's crash rate."), "",
             "| smallest decoded gap | forks | crashed | crash rate |", "|---|---|---|---|"]
    lines += [f"| {b['gap_m']} | {b['n']} | {b['crashed']} | {_f(b['crash_rate'], 2)} |" for b in c["reliability"]]
    return lines


def scan_table(group: dict) -> list[str]:
    """The range scan in the grid (models with a scan head): return-cell IoU, over the grid and
    beyond the BEV's reach, and the range rate's error on the true return cells."""
    first = next(iter(group["horizons"].values()))
    if first["model"].get("scan") is None:
        return []
    lines = ["| horizon | predictor | return IoU, whole grid | return IoU, beyond the BEV | range-rate MAE m/s | true return cells |",
             "|---|---|---|---|---|---|"]
    for label, preds in group["horizons"].items():
        for name, s in preds.items():
            sc = s["scan"]
            lines.append(f"| {label} s | {PREDICTOR_NAMES[name]} | {_f(sc['iou'])} | {_f(sc['far_iou'])} | "
                         f"{_f(sc['rate_mae_ms'], 2)} | {sc['return_cells']} |")
    return lines


def plan_table(summary: dict) -> list[str]:
    """Vehicle IoU per plan and horizon, model beside frozen."""
    plans = [k for k in summary if k.startswith("plan:")]
    if not plans:
        return []
    labels = list(summary[plans[0]]["horizons"])
    head = "| plan | forks | " + " | ".join(f"vehicle IoU {h} s (model / frozen)" for h in labels) + " |"
    lines = [head, "|---|---|" + "---|" * len(labels)]
    for k in plans:
        g = summary[k]
        cells = [f"{_f(g['horizons'][h]['model']['iou']['vehicle'])} / {_f(g['horizons'][h]['frozen']['iou']['vehicle'])}"
                 for h in labels]
        lines.append(f"| {k[5:]} | {g['n']} | " + " | ".join(cells) + " |")
    return lines


def markdown_table(result: dict) -> str:
    cfg, summary = result["config"], result["summary"]
    out = [
        f"# Imagination against the simulator: {cfg['checkpoint']} ({cfg['decoder']} decoder)", "",
        (f"{result['forks']} forks = {result['drives']} fresh drives ({', '.join(cfg['scenarios'])}; "
        f"{cfg['seeds']} per scenario, appearances {cfg['appearance']}) × up to {cfg['starts_per_drive']} starts × "
        f"{len(cfg['plans'])} plans, start rule {cfg.get('start_rule', 'spaced')}; warm-up {cfg['warmup']} real frames; {result['wall_s']:.0f} s with "
        f"{result['workers']} worker(s), {_f(result['forks_per_s'], 2)} forks/s."), "",
        ("IoU is pooled over forks (Σ intersection / Σ union) per class; PSNR/SSIM and lane errors are means over "
        "forks (lane errors: forks where both BEVs show a lane). Horizon 0 s is the last real frame: there the "
        "model row is its posterior reconstruction and both baselines are exact."), "",
        "## All forks", "", *scores_table(summary["all"]), "",
    ]
    for key, title in (("not_pushed", "Forks without a steering override (replay, policy, brake, accelerate)"),
                       ("pushed", "Forks with a steering override (pushes, lane changes, ram)")):
        if key in summary:
            out += [f"## {title}", "", *scores_table(summary[key]), ""]
    scan = scan_table(summary["all"])
    if scan:
        out += ["## Range scan in the grid", "",
                ("The model's scan head read from its imagined states against the simulator's scan rasterised "
                 "into the same cells: a cell holds a return where the predicted probability exceeds ½. "
                 "The frozen and ego-warp rows move the last real scan as the BEV baselines do."), "", *scan, ""]
        for key in ("pushed", "not_pushed"):
            if key in summary:
                out += [f"With{'' if key == 'pushed' else 'out'} a steering override:", "", *scan_table(summary[key]), ""]
    out += ["## Vehicle IoU per plan", "", *plan_table(summary), "",
            "## Collision forecast", "",
            (f"A collision is read from a BEV sequence when a vehicle pixel comes within {cfg['contact_m']:g} m of "
             "the ego's box") + (f" or the time to collision with the nearest vehicle ahead falls under {cfg['ttc_s']:g} s"
                               if cfg["ttc_s"] > 0 else "")
            + "; the simulator's crash within the horizon is the truth. The reader applied to the simulator's own "
            "BEV is the reading's ceiling; a predictor that never reads a collision has no precision (–).", "",
            *collision_table(summary["all"]), ""]
    labels = list(summary["all"]["collision"])
    if labels:
        out += [*reliability_table(summary["all"], "1" if "1" in labels else labels[0]), ""]
    return "\n".join(out)
