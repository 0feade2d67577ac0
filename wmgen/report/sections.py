"""Report sections computed from real drives: reconstruction, surprise (KL), closed-loop
metrics, provenance, and the summary of findings over all sections.

Every section function takes the builder's ``Context`` and returns ``(section, media)``:
``section`` is JSON-able (id, title, method — one sentence —, thresholds, flags, numbers),
``media`` holds pictures for the HTML only (data URIs with captions). Thresholds are the
module constants below; docs/report.md explains them.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

PSNR_MIN_DB = 20.0  # a decoded camera frame below this is flagged
MIOU_MIN = 0.5  # a drive whose mean BEV mIoU is below this is flagged
KL_SIGMA = 3.0  # surprise threshold: mean + KL_SIGMA·std of the training-appearance per-frame KL
# the summary's order, most serious first: closed-loop safety failures (in the simulator), then
# what imagination gets wrong, what the model sees, where the checkpoint came from, what did not run
SEVERITY = ("safety", "imagination", "perception", "provenance", "unavailable")
SAFETY_KINDS = ("crash", "off_road", "no_recovery")  # a safety failure's kind, most serious first
FLAG_SEVERITY = {"counterfactuals": "imagination", "collisions": "imagination", "fidelity": "imagination",
                 "reconstruction": "perception", "surprise": "perception", "provenance": "provenance",
                 "replay": "provenance"}


def _r(x, nd: int = 4):
    """Round for JSON (the HTML shows the same rounded value)."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return None
    return round(float(x), nd)


def _section(id_: str, title: str, method: str, **kw) -> dict:
    """``flags``: the section's threshold crossings (sentences); ``safety``: its closed-loop safety
    failures in the simulator, one ``{"kind": SAFETY_KINDS item, "text": sentence}`` each."""
    return {"id": id_, "title": title, "method": method, "available": True, "flags": [], "safety": [], **kw}


def _unavailable(id_: str, title: str, method: str, note: str) -> tuple[dict, dict]:
    return {**_section(id_, title, method), "available": False, "note": note}, {}


# ----------------------------------------------------------------------------- reconstruction


def reconstruction(ctx) -> tuple[dict, dict]:
    from wmgen.report import core, plots
    from wmgen.report.media import real_decoded_panel
    from wmgen.sim.config import BEV_CLASSES
    from wmgen.studio import quality

    sec = _section(
        "reconstruction", "Reconstruction: real vs decoded",
        "Each held-out drive is filtered with the posterior means and every frame's latent is decoded; "
        "PSNR compares the decoded first camera with the real one and mIoU the decoded BEV classes "
        "with the real BEV (classes present in either raster).",
        thresholds={"psnr_min_db": PSNR_MIN_DB, "miou_min": MIOU_MIN},
    )
    rows, images, curves = [], [], {}
    per_class: dict[str, list[float]] = {c: [] for c in BEV_CLASSES}
    for v in ctx.views:
        real = v.ep.rgb[:, 0]
        ps = np.array([quality.psnr(v.dec_rgb[t], real[t], max_db=None) for t in range(v.ep.frames)])
        ious = [quality.bev_iou(v.dec_bev[t], v.ep.bev[t], BEV_CLASSES) for t in range(v.ep.frames)]
        # a frame always has some class present, so miou is never None here
        ious = [(iou["miou"], list(iou["per_class"].values())) for iou in ious]
        miou = np.array([m for m, _ in ious])
        if not v.heldout_appearance:
            for _, cls in ious:
                for c, val in zip(BEV_CLASSES, cls):
                    if val is not None:
                        per_class[c].append(val)
        below = int((ps < PSNR_MIN_DB).sum())
        rows.append({"drive": v.name, "appearance": v.ep.appearance, "heldout_appearance": v.heldout_appearance,
                     "frames": v.ep.frames, "psnr_mean_db": _r(ps.mean(), 2), "psnr_min_db": _r(ps.min(), 2),
                     "miou_mean": _r(miou.mean()), "frames_below_psnr": below})
        curves[v.name] = ps
        if not v.heldout_appearance or v is ctx.views[-1]:
            n = min(ctx.cfg.frames_shown, v.ep.frames)
            for t in np.linspace(1 if v.ep.frames > 1 else 0, v.ep.frames - 1, n).round().astype(int):
                images.append({"uri": core.png_data_uri(real_decoded_panel(
                    real[t], v.dec_rgb[t], v.ep.bev[t], v.dec_bev[t], v.ep.route[t])),
                    "caption": f"{v.name}, frame {t}: PSNR {ps[t]:.1f} dB, mIoU {miou[t]:.2f}"})
    train = [r for r in rows if not r["heldout_appearance"]] or rows
    w = np.array([r["frames"] for r in train], np.float64)
    sec["drives"] = rows
    sec["psnr_mean_db"] = _r(np.average([r["psnr_mean_db"] for r in train], weights=w), 2)
    sec["miou_mean"] = _r(np.average([r["miou_mean"] for r in train], weights=w))
    sec["class_iou"] = {c: _r(np.mean(v)) if v else None for c, v in per_class.items()}
    sec["class_frames"] = {c: len(v) for c, v in per_class.items()}  # the n of each class's IoU
    sec["frames_below_psnr"] = int(sum(r["frames_below_psnr"] for r in train))
    sec["frames_total"] = int(w.sum())
    if sec["psnr_mean_db"] < PSNR_MIN_DB:
        sec["flags"].append(f"mean PSNR {sec['psnr_mean_db']:.1f} dB on training-appearance drives is below "
                            f"{PSNR_MIN_DB:g} dB: the decoded camera is a poor account of what the model sees")
    elif sec["frames_below_psnr"]:
        sec["flags"].append(f"{sec['frames_below_psnr']} of {sec['frames_total']} frames decode below "
                            f"{PSNR_MIN_DB:g} dB PSNR")
    if sec["miou_mean"] < MIOU_MIN:
        sec["flags"].append(f"mean BEV mIoU {sec['miou_mean']:.2f} is below {MIOU_MIN:g}: the decoded BEV "
                            "(used for counterfactual lanes and collisions below) is unreliable")
    plot = plots.line_plot(curves, "frame", "PSNR [dB]", "Decoded camera PSNR per frame",
                           hline=(PSNR_MIN_DB, f"{PSNR_MIN_DB:g} dB threshold"))
    return sec, {"images": images, "plots": [{"uri": plot, "caption": "PSNR per frame and drive"}]}


# ----------------------------------------------------------------------------- surprise


def surprising_frames(per_appearance: list[dict]) -> tuple[int, int]:
    """(frames above the KL threshold, frames) of the training-appearance drives: the one count of
    surprising frames that the section's text, its flag and the summary's headline all state
    (held-out appearances are counted per appearance in the section's table)."""
    train = [r for r in per_appearance if not r["heldout"]]
    return int(sum(r["frames_above"] for r in train)), int(sum(r["frames"] for r in train))


def surprise(ctx) -> tuple[dict, dict]:
    from wmgen.report import core, plots
    from wmgen.report.media import real_decoded_panel
    from wmgen.sim.appearance import HELDOUT_APPEARANCES

    skip = ctx.cfg.warmup  # the prior starts blind (zero history): its first frames are all surprising
    method = ("KL(posterior ‖ prior) per frame (nats, summed over the state) measures how much each real "
              f"frame surprised the world model; frames above mean + {KL_SIGMA:g}σ of the training-appearance "
              f"frames are flagged (the first {skip} frames of each drive, while the history warms up, are "
              "left out).")
    title = "Surprise: posterior/prior KL"
    if not ctx.has_prior:
        return _unavailable("surprise", title, method,
                            f"This is a behaviour-cloning (mode {ctx.model.cfg.mode!r}) checkpoint: it has no "
                            "prior (no world model), so there is no KL surprise signal to report.")
    train = np.concatenate([v.kl[skip:] for v in ctx.train_views]) if ctx.train_views else np.zeros(0)
    if len(train) < 2:
        return _unavailable("surprise", title, method, "Too few training-appearance frames for KL statistics.")
    mean, std = float(train.mean()), float(train.std())
    thr = mean + KL_SIGMA * std
    sec = _section("surprise", title, method, thresholds={"kl_sigma": KL_SIGMA, "kl_threshold": _r(thr)},
                   train_kl_mean=_r(mean), train_kl_std=_r(std))
    apps: dict[str, list[float]] = {}
    for v in ctx.views:
        apps.setdefault(v.ep.appearance, []).extend(v.kl[skip:].tolist())
    sec["per_appearance"] = [
        {"appearance": a, "heldout": a in HELDOUT_APPEARANCES, "kl_mean": _r(np.mean(x)), "frames": len(x),
         "frames_above": int(sum(k > thr for k in x))} for a, x in apps.items()
    ]
    sec["frames_above"], sec["frames_total"] = surprising_frames(sec["per_appearance"])
    for row in sec["per_appearance"]:
        if row["heldout"] and row["kl_mean"] > thr:
            sec["flags"].append(f"held-out appearance {row['appearance']}: mean KL {row['kl_mean']:.2f} exceeds the "
                                f"threshold {thr:.2f} — the model notices it is out of distribution")
        elif row["heldout"]:
            sec["flags"].append(f"held-out appearance {row['appearance']}: mean KL {row['kl_mean']:.2f} stays below "
                                f"the threshold {thr:.2f} — the model does not notice this shift")
    if sec["frames_above"]:
        sec["flags"].append(f"{sec['frames_above']} of {sec['frames_total']} training-appearance frames exceed "
                            f"the KL threshold {thr:.2f}")
    ranked = sorted(
        [(float(v.kl[t]), v, t) for v in ctx.views for t in range(skip, v.ep.frames)],
        key=lambda x: -x[0])[: ctx.cfg.top_surprise]
    sec["top_frames"] = [{"drive": v.name, "frame": int(t), "kl": _r(k), "above": bool(k > thr)} for k, v, t in ranked]
    images = [{"uri": core.png_data_uri(real_decoded_panel(v.ep.rgb[t, 0], v.dec_rgb[t], v.ep.bev[t], v.dec_bev[t])),
               "caption": f"{v.name}, frame {t}: KL {k:.2f}" + (" (above threshold)" if k > thr else "")}
              for k, v, t in ranked]
    curves = {v.name: v.kl for v in ctx.views}
    p1 = plots.line_plot(curves, "frame", "KL [nats]", "Posterior/prior KL per frame",
                         hline=(thr, f"threshold {thr:.2f}"), log=True)
    p2 = plots.bar_plot([r["appearance"] for r in sec["per_appearance"]],
                        {"mean KL": [r["kl_mean"] for r in sec["per_appearance"]]}, "KL [nats]",
                        "Mean KL per appearance", hline=thr)
    return sec, {"images": images, "plots": [{"uri": p1, "caption": "KL per frame (log scale)"},
                                             {"uri": p2, "caption": "mean KL per appearance"}]}


# ----------------------------------------------------------------------------- closed loop

CLOSED_LOOP_KEYS = ("driving_score", "route_completion", "crashed", "off_road", "recovery_rate",
                    "peak_deviation_m", "mean_speed")


# what a closed-loop metric is counted over, per summary key (singular, plural); others: drives
CLOSED_LOOP_UNITS = {"recovery_rate": ("push", "pushes"), "peak_deviation_m": ("push", "pushes"),
                     "time_to_recover_s": ("recovered push", "recovered pushes")}


def plural(n: int, one: str, many: str) -> str:
    return one if n == 1 else many


def closed_loop_count(drives: list[dict], key: str) -> int:
    """How many drives (pushes, for the push metrics) of a results file a summary key is over."""
    if key in ("recovery_rate", "peak_deviation_m"):
        return sum(len(d["pushes"]) for d in drives)
    if key == "time_to_recover_s":
        return sum(p.get("time_to_recover_s") is not None for d in drives for p in d["pushes"])
    return sum(d.get(key) is not None for d in drives)


def closed_loop_n(cell: dict, key: str, count: str | None = None, groups: str | None = None) -> str:
    """The n of one closed-loop mean in words: 'n = 2 drives, 1 seed group'; ``count`` and
    ``groups`` replace the two numbers' text (the page passes them tagged with their JSON path)."""
    unit = CLOSED_LOOP_UNITS.get(key, ("drive", "drives"))
    return (f"n = {cell['count'] if count is None else count} {plural(cell['count'], *unit)}, "
            f"{cell['n'] if groups is None else groups} {plural(cell['n'], 'seed group', 'seed groups')}")


def _over(agent: dict, key: str) -> str:
    """What a closed-loop mean is over, for a sentence: '(n = 2 drives, 1 seed group)'."""
    return f"({closed_loop_n(agent['summary'][key], key)})"


def closed_loop(ctx) -> tuple[dict, dict]:
    from wmgen.eval.table import ROWS, comparison_table, label, load_results
    from wmgen.report import plots

    cfg = ctx.cfg
    method = ("Closed-loop metrics of `wmgen eval` (CARLA-style driving score = route completion × infraction "
              "penalty, crash/off-road rates, recovery after steering pushes), mean ± std over the seed groups; "
              "a mean over one seed group has no spread and shows its n (drives or pushes, seed groups) instead.")
    title = "Closed-loop metrics"
    results = [load_results(p) for p in cfg.results]
    source = "results files: " + ", ".join(str(p) for p in cfg.results) if results else ""
    if not results and cfg.fresh_eval:
        from wmgen.eval.runner import EvalConfig, run_eval

        push = min(50, max(cfg.eval_steps // 3, 1))
        out = Path(cfg.out).with_suffix(".eval.json")
        results = [run_eval(EvalConfig(checkpoint=cfg.checkpoint, out=str(out), scenarios=tuple(cfg.scenarios),
                                       seeds=1, episodes=1, steps=cfg.eval_steps, disturb=f"30@{push}:3",
                                       workers=cfg.workers, progress=False))]
        source = f"a fresh short evaluation written to {out}"
    if not results:
        return _unavailable("closed_loop", title, method, "No --results given and the fresh evaluation is off.")
    sec = _section("closed_loop", title, method, source=source,
                   table_markdown=comparison_table(results))
    agents = []
    for r in results:
        c = r["config"]
        # n: seed groups behind the mean (results files written before aggregate() counted them: all groups)
        # count: the drives (or pushes) behind the mean, over all its seed groups
        summ = {key: {"mean": _r(s["mean"]), "std": _r(s["std"]), "n": int(s.get("n", c["seeds"])),
                      "count": closed_loop_count(r["drives"], key)}
                for key, s in r["summary"].items() if s.get("mean") is not None}
        agents.append({"label": label(r), "kind": r["agent"]["kind"], "summary": summ,
                       "seed_groups": int(c["seeds"]), "drives": len(r["drives"]),
                       "drives_per_group": len(c["scenarios"]) * c["episodes"],
                       "setting": f"{c['seeds']} seed group(s) × {', '.join(c['scenarios'])} × {c['episodes']} "
                                  f"drive(s) of {c['steps'] / 10:.0f} s, appearance {c['appearance']}, "
                                  f"pushes {c['disturb'] or 'none'}"})
    sec["agents"] = agents
    sec["rows"] = [{"label": t, "key": k, "scale": s, "format": f} for t, k, s, f in ROWS
                   if any(k in a["summary"] for a in agents)]
    expert = next((a for a in agents if a["kind"] == "expert"), None)
    for a in agents:
        if a["kind"] == "expert":
            continue
        s = a["summary"]
        if s.get("crashed", {}).get("mean"):
            sec["safety"].append({"kind": "crash", "text": f"{a['label']}: crash rate "
                                  f"{100 * s['crashed']['mean']:.0f} % in closed loop {_over(a, 'crashed')}"})
        if s.get("off_road", {}).get("mean"):
            sec["safety"].append({"kind": "off_road", "text": f"{a['label']}: off-road rate "
                                  f"{100 * s['off_road']['mean']:.0f} % in closed loop {_over(a, 'off_road')}"})
        rec = s.get("recovery_rate", {}).get("mean")
        ref = expert["summary"].get("recovery_rate", {}).get("mean") if expert else 1.0
        if rec is not None and ref is not None and rec < ref:
            sec["safety"].append({"kind": "no_recovery", "text": f"{a['label']}: recovered after {100 * rec:.0f} % "
                                  f"of pushes ({'expert' if expert else 'target'} {100 * ref:.0f} %) "
                                  f"{_over(a, 'recovery_rate')}"})
    keys = [k for k in CLOSED_LOOP_KEYS if k in ("driving_score", "route_completion", "crashed", "recovery_rate")]
    series = {a["label"]: [(a["summary"].get(k) or {}).get("mean") or 0.0 for k in keys] for a in agents}
    plot = plots.bar_plot(keys, series, "share (0..1)", "Closed-loop key numbers")
    return sec, {"plots": [{"uri": plot, "caption": "driving score, route completion, crash and recovery rate"}]}


# ----------------------------------------------------------------------------- provenance


def provenance(ctx) -> tuple[dict, dict]:
    prov = dict(ctx.meta.get("provenance") or {})
    c = ctx.model.cfg
    sec = _section(
        "provenance", "Provenance",
        "What the checkpoint says about itself: meta['provenance'] (versions, git commit, training data "
        "and command) and the model and sensor configuration it was rebuilt from.",
        checkpoint=ctx.meta["path"], provenance=prov, decoder=ctx.choice.to_dict(),
        model={"mode": c.mode, "state_dim": c.rssm.state_dim, "history_dim": c.rssm.history_dim,
               "image_size": c.image_size, "num_cameras": c.num_cameras, "bev_size": c.bev_size,
               "decoder": ctx.choice.label, "parameters": int(sum(p.numel() for p in ctx.model.parameters()))},
        sensors=ctx.meta.get("sensors"),
    )
    if not prov:
        sec["flags"].append("the checkpoint has no provenance.json: its training data and code are unknown")
    elif prov.get("git_commit") in (None, "unknown"):
        sec["flags"].append("the checkpoint's git commit is unknown")
    return sec, {}


# ----------------------------------------------------------------------------- summary


def summarise(report: dict) -> dict:
    """The one-screen summary: every finding of every section, most serious first (``SEVERITY``;
    safety failures by ``SAFETY_KINDS``, then in section order), plus the headline numbers.

    Each headline number is the section's own count that its flags state, so the two agree."""
    secs = report["sections"]
    order = list(secs)
    findings = []
    for sid, s in secs.items():
        for f in s.get("safety", []):
            findings.append({"section": sid, "severity": "safety", "kind": f["kind"], "text": f["text"]})
        for f in s.get("flags", []):
            findings.append({"section": sid, "severity": FLAG_SEVERITY.get(sid, "imagination"), "text": f})
        if not s.get("available", True):
            findings.append({"section": sid, "severity": "unavailable", "text": f"not available — {s['note']}"})
    findings.sort(key=lambda f: (SEVERITY.index(f["severity"]),
                                 SAFETY_KINDS.index(f["kind"]) if "kind" in f else 0, order.index(f["section"])))
    head: dict = {"safety_failures": sum(f["severity"] == "safety" for f in findings)}
    if "reconstruction" in secs:
        head["psnr_mean_db"] = secs["reconstruction"]["psnr_mean_db"]
        head["miou_mean"] = secs["reconstruction"]["miou_mean"]
    s = secs.get("surprise", {})
    if s.get("available"):
        head["kl_threshold"] = s["thresholds"]["kl_threshold"]
        head["kl_frames_above"] = surprising_frames(s["per_appearance"])[0]
    s = secs.get("counterfactuals", {})
    if s.get("available"):
        head["imagined_recoveries"] = s["imagined_recovered"]
        head["real_recoveries"] = s["real_recovered"]
        head["pushes"] = s["pushes_total"]
    s = secs.get("collisions", {})
    if s.get("available"):
        head["predicted_collisions"] = s["predicted"]
    s = secs.get("replay", {})
    if s.get("available") and s.get("frames_compared"):
        head["replay_frames_matched"] = s["frames_matched"]
    s = secs.get("closed_loop", {})
    if s.get("available"):
        model_rows = [a for a in s["agents"] if a["kind"] != "expert"] or s["agents"]
        ds = model_rows[0]["summary"].get("driving_score")
        head["driving_score"] = ds["mean"] if ds else None
    return {"flags": sum(f["severity"] != "unavailable" for f in findings), "findings": findings,
            "headline": head}
