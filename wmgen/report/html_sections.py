"""The tables of each report section (one function per section id), numbers via ``Page.num``
so each carries its report.json path."""

from __future__ import annotations

import re
import time

from wmgen.report.html import _table, esc
from wmgen.report.sections import closed_loop_n, plural


def reconstruction(sec: dict, page) -> str:
    p = "sections.reconstruction"
    text = (f"<p>Training-appearance drives: mean PSNR {page.num(p + '.psnr_mean_db', 2, unit=' dB')}, "
            f"mean BEV mIoU {page.num(p + '.miou_mean', 3)}; {page.num(p + '.frames_below_psnr')} of "
            f"{page.num(p + '.frames_total')} frames below the PSNR threshold.</p>")
    rows = [[esc(r["drive"]), page.num(f"{p}.drives.{i}.heldout_appearance"), page.num(f"{p}.drives.{i}.frames"),
             page.num(f"{p}.drives.{i}.psnr_mean_db", 2), page.num(f"{p}.drives.{i}.psnr_min_db", 2),
             page.num(f"{p}.drives.{i}.miou_mean", 3), page.num(f"{p}.drives.{i}.frames_below_psnr")]
            for i, r in enumerate(sec["drives"])]
    drives = _table(["drive", "held-out appearance", "frames", "PSNR mean dB", "PSNR min dB", "mIoU",
                     "frames < threshold"], rows, n=f"{len(rows)} drives, each over its frames (column 'frames')")
    classes = _table(["class"] + list(sec["class_iou"]),
                     [["IoU"] + [page.num(f"{p}.class_iou.{c}", 3) for c in sec["class_iou"]],
                      ["frames"] + [page.num(f"{p}.class_frames.{c}") for c in sec["class_iou"]]],
                     n="frames with the class in the real or decoded BEV (row 'frames'), training appearances")
    return (text + drives + "<h3>Per-class BEV IoU (training appearances)</h3>" + classes
            + "<h3>Frames: real camera | decoded camera | real BEV (route tinted) | decoded BEV</h3>")


def surprise(sec: dict, page) -> str:
    p = "sections.surprise"
    text = (f"<p>Training-appearance frames: KL {page.num(p + '.train_kl_mean', 3)} ± "
            f"{page.num(p + '.train_kl_std', 3)} nats; threshold {page.num(p + '.thresholds.kl_threshold', 3)}; "
            f"{page.num(p + '.frames_above')} of these {page.num(p + '.frames_total')} frames above it (held-out "
            "appearances: per appearance below).</p>")
    apps = _table(["appearance", "held out", "frames", "mean KL", "frames above"],
                  [[esc(r["appearance"]), page.num(f"{p}.per_appearance.{i}.heldout"),
                    page.num(f"{p}.per_appearance.{i}.frames"), page.num(f"{p}.per_appearance.{i}.kl_mean", 3),
                    page.num(f"{p}.per_appearance.{i}.frames_above")] for i, r in enumerate(sec["per_appearance"])],
                  n="frames after the warm-up, per appearance (column 'frames')")
    every = sum(r["frames"] for r in sec["per_appearance"])
    top = _table(["drive", "frame", "KL", "above threshold"],
                 [[esc(r["drive"]), page.num(f"{p}.top_frames.{i}.frame"), page.num(f"{p}.top_frames.{i}.kl", 3),
                   page.num(f"{p}.top_frames.{i}.above")] for i, r in enumerate(sec["top_frames"])],
                 n=f"{len(sec['top_frames'])} frames: the highest KL of {every} (every appearance)")
    return (text + "<h3>Mean KL per appearance</h3>" + apps + "<h3>Most surprising frames</h3>" + top
            + "<p>real camera | decoded camera | real BEV | decoded BEV</p>")


def counterfactuals(sec: dict, page) -> str:
    p = "sections.counterfactuals"
    text = (f"<p>Left/right pushes recovered: {page.num(p + '.imagined_recovered')} of "
            f"{page.num(p + '.pushes_total')} in imagination, {page.num(p + '.real_recovered')} of "
            f"{page.num(p + '.pushes_total')} in the simulator. Reality drives from frame 0 with the policy, "
            "imagination starts from the expert's drive after the warm-up: the two start from near, not "
            "identical, states.</p>")
    rows = []
    basis = {"lane": "its markings", "edge": "road edge", None: "–"}
    for i, r in enumerate(sec["rows"]):
        q = f"{p}.rows.{i}"
        # hold and brake do not steer the car away: there is no recovery to read, not a "recovered"
        pushed = r["imagined"]["pushed"]
        none = "no push" if r["push"] == "hold" else "no steering push"
        rows.append([esc(r["drive"]), esc(r["push"]), page.num(f"{q}.imagined.bev_changed", 1, 100.0, " %"),
                     esc(basis.get(r["imagined"]["basis"], r["imagined"]["basis"])),
                     page.num(f"{q}.imagined.recovered") if pushed else none,
                     page.num(f"{q}.imagined.steps_to_recover") if pushed else "–",
                     page.num(f"{q}.imagined.peak_lateral_m", 2),
                     page.num(f"{q}.imagined.predicted_collision_step"), page.num(f"{q}.imagined.lane_visible_steps"),
                     page.num(f"{q}.real.recovered") if r["real"]["pushed"] else none,
                     page.num(f"{q}.real.crashed"),
                     page.num(f"{q}.real.peak_deviation_m", 2) if r["real"]["pushed"] else "–",
                     esc(r["real"]["end"])])
    table = _table(["drive", "push", "BEV changed vs no push", "start lane read from", "imagined: recovered",
                    "steps to recover", "peak |offset| from start lane m", "collision step", "lane visible steps",
                    "simulator: recovered", "crashed", "peak deviation m", "end"], rows,
                   n=f"1 drive per row (one imagined rollout, one simulator drive); {len(rows)} rows")
    return text + table


def collisions(sec: dict, page) -> str:
    p = "sections.collisions"
    text = (f"<p>{page.num(p + '.rollouts')} imagined rollouts checked: {page.num(p + '.predicted')} with a "
            f"predicted collision, {page.num(p + '.unreliable')} more where the decoder paints a vehicle on the "
            "ego even in the real start frame.</p>")
    if not sec["events"]:
        return text
    rows = [[esc(e["rollout"]), page.num(f"{p}.events.{i}.step"), page.num(f"{p}.events.{i}.time_s", 1),
             page.num(f"{p}.events.{i}.overlap", 0, scale=100.0, unit=" %"),
             page.num(f"{p}.events.{i}.start_overlap", 0, scale=100.0, unit=" %"),
             page.num(f"{p}.events.{i}.reliable")] for i, e in enumerate(sec["events"])]
    return text + _table(["rollout", "imagined step", "time ahead s", "ego footprint covered",
                          "covered in real start frame", "reliable"], rows,
                         n=f"{len(rows)} events in {page.num(p + '.rollouts')} imagined rollouts, one per row")


def fidelity(sec: dict, page) -> str:
    from wmgen.fidelity.table import PREDICTOR_NAMES
    from wmgen.report.fidelity import LABELS

    p = "sections.fidelity"
    preds = ("model", "frozen", "ego_warp")
    last = sec["horizons"][-1]["label"]
    text = (f'<p><b>Verdict:</b> {esc(sec["verdict"])}</p>'
            f"<p>{page.num(p + '.forks')} forks from {page.num(p + '.drives')} fresh drive(s), plans "
            f"{esc(', '.join(sec['plans']))}; this section took {page.num(p + '.wall_s', 0)} s.</p>")
    metrics = (("vehicle_iou", "vehicle IoU", 3), ("miou", "mIoU", 3), ("psnr_db", "PSNR dB", 2),
               ("ssim", "SSIM", 3))
    rows = []
    for i, h in enumerate(sec["horizons"]):
        q = f"{p}.horizons.{i}.predictors"
        rows.append([f"{esc(h['label'])} s", page.num(q + ".model.n")]
                    + [page.num(f"{q}.{n}.{key}", digits) for key, _, digits in metrics for n in preds])
    head = ["horizon", "forks"] + [f"{title}: model" if n == "model" else LABELS[n]
                                   for _, title, _ in metrics for n in preds]
    scores = _table(head, rows, n="forks per horizon (column 'forks')")
    crashed = sum(c["crashed"] for c in sec["collision"])
    none = ("" if crashed else f"<p><b>No fork crashed</b> within {esc(last)} s in the simulator: precision and "
            "recall have no crash to be measured against; only false alarms (FP) can show.</p>")
    rows = []
    for i, c in enumerate(sec["collision"]):
        q = f"{p}.collision.{i}"
        cells = [f"{esc(c['label'])} s", page.num(q + ".forks"), page.num(q + ".crashed")]
        for name in (*preds, "truth"):
            r = f"{q}.predictors.{name}"
            cells.append(f"{page.num(r + '.precision', 2)} / {page.num(r + '.recall', 2)} <span class=\"thr\">"
                         f"(TP {page.num(r + '.tp')}, FP {page.num(r + '.fp')}, FN {page.num(r + '.fn')})</span>")
        rows.append(cells)
    head = ["horizon", "forks", "crashed"] + [f"{PREDICTOR_NAMES[n]}: precision / recall" for n in (*preds, "truth")]
    collision = _table(head, rows, n="forks per horizon (column 'forks')")
    rows = []
    for i, r in enumerate(sec["per_plan"]):
        q = f"{p}.per_plan.{i}"
        rows.append([esc(r["plan"]), page.num(q + ".forks"), page.num(q + ".left_road")]
                    + [page.num(f"{q}.predictors.{n}.vehicle_iou", 3) for n in preds]
                    + [page.num(f"{q}.predictors.{n}.miou", 3) for n in preds])
    plans = _table(["plan", "forks", "simulated ego left the road"]
                   + [f"{title}: model" if n == "model" else LABELS[n] for title in ("vehicle IoU", "mIoU")
                      for n in preds], rows, n="forks per plan (column 'forks')")
    rows = []
    for i, w in enumerate(sec["worst"]):
        q = f"{p}.worst.{i}"
        rows.append([f"{esc(w['scenario'])} s{esc(w['seed'])} frame {esc(w['t0'])}", esc(w["plan"]),
                     page.num(q + ".crash_step", 1, 0.1), page.num(q + ".off_road_step", 1, 0.1)]  # frames at 10 Hz
                    + [page.num(f"{q}.miou.{n}", 3) for n in preds])
    worst = _table(["fork", "plan", "simulator: crash s", "off road s"]
                   + [f"mIoU: {LABELS[n]}" if n == "model" else LABELS[n] for n in preds], rows,
                   n=f"{len(rows)} of {page.num(p + '.forks')} forks: those with the lowest model mIoU, one per row")
    return (text + "<h3>Imagined frames against the simulated ones, per horizon</h3>" + scores
            + "<h3>Collision forecast: a collision read from each BEV sequence against the simulator's crash</h3>"
            + none + collision
            + f"<h3>Per plan, at {esc(last)} s</h3>" + plans
            + f"<h3>The worst forks: lowest model mIoU at {esc(last)} s (clips below the curves)</h3>" + worst)


def _digits(fmt: str) -> int:
    m = re.search(r"\.(\d+)f", fmt)
    return int(m.group(1)) if m else 2


def closed_loop(sec: dict, page) -> str:
    p = "sections.closed_loop"
    head = ["metric"] + [a["label"] for a in sec["agents"]]
    rows = []
    for row in sec["rows"]:
        cells = [esc(row["label"])]
        for i, a in enumerate(sec["agents"]):
            if row["key"] not in a["summary"]:
                cells.append("–")
                continue
            q, d, s = f"{p}.agents.{i}.summary.{row['key']}", _digits(row["format"]), row["scale"]
            n = a["summary"][row["key"]]["n"]
            # a std over one seed group is no spread: such a cell gives its n instead of "± 0.0"
            cell = page.num(q + ".mean", d, s) + (f" ± {page.num(q + '.std', d, s)}" if n >= 2 else "")
            if n != a["seed_groups"] or n < 2:
                n_text = closed_loop_n(a["summary"][row["key"]], row["key"], page.num(q + ".count"), page.num(q + ".n"))
                cell += f' <span class="thr">({n_text})</span>'
            cells.append(cell)
        rows.append(cells)
    settings = "".join(f"<li>{esc(a['label'])}: {esc(a['setting'])}</li>" for a in sec["agents"])
    n = "per column: " + "; ".join(
        f"{esc(a['label'])} {page.num(f'{p}.agents.{i}.drives')} {plural(a['drives'], 'drive', 'drives')} in "
        f"{page.num(f'{p}.agents.{i}.seed_groups')} {plural(a['seed_groups'], 'seed group', 'seed groups')} "
        f"({page.num(f'{p}.agents.{i}.drives_per_group')} per group)" for i, a in enumerate(sec["agents"])) + \
        "; a cell over other drives or pushes states its own n"
    return f"<p>From {esc(sec['source'])}.</p>" + _table(head, rows, n=n) + f"<ul>{settings}</ul>"


def provenance(sec: dict, page) -> str:
    p = "sections.provenance"
    prov = sec["provenance"]
    rows = [["checkpoint", esc(sec["checkpoint"])]]
    if sec.get("decoder"):  # which decoder rendered the report, and why
        d = sec["decoder"]
        rows.append(["decoder", esc(f"{d['label']}" + (f" from {d['folder']}" if d.get("folder") else "")
                                    + f" ({d['reason']})")])
    for k, v in prov.items():
        if k == "created_unix" and isinstance(v, (int, float)):
            v = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(v))
        rows.append([esc(k), esc(v)])
    model = [[esc(k), page.num(f"{p}.model.{k}") if isinstance(v, (int, float)) else esc(v)]
             for k, v in sec["model"].items()]
    return (_table(["field", "value"], rows, n="1 checkpoint") + "<h3>Model</h3>"
            + _table(["field", "value"], model, n="1 checkpoint"))


def replay(sec: dict, page) -> str:
    p = "sections.replay"
    match = (f"{page.num(p + '.frames_matched')} of {page.num(p + '.frames_compared')} decoded frames equal the "
             "export's, bit for bit" if sec["frames_compared"] else esc(sec["comparison"]))
    text = (f"<p>Episode {esc(sec['episode'])}, exported {esc(sec['exported_utc'] or 'at an unknown time')}: "
            f"{page.num(p + '.steps')} steps, {page.num(p + '.warmup')} real (warm-up) and "
            f"{page.num(p + '.imagined')} imagined, {page.num(p + '.observed')} observing the recording; {match}. "
            "Steps filtered on their real frame "
            f"({page.num(p + '.real_steps')}): mean PSNR {page.num(p + '.psnr_mean_db', 2, unit=' dB')}, "
            f"mean BEV mIoU {page.num(p + '.miou_mean', 3)}.</p>")

    def cell(i: int, key: str, digits: int) -> str:
        return page.num(f"{p}.log.{i}.{key}", digits)

    rows = [[page.num(f"{p}.log.{i}.step"), page.num(f"{p}.log.{i}.t"), esc(r["kind"]), esc(r["source"]),
             cell(i, "steer_deg", 1), cell(i, "accel", 2), cell(i, "policy_steer_deg", 1), cell(i, "policy_accel", 2),
             cell(i, "prior_std", 3), cell(i, "kl", 2), cell(i, "psnr_db", 1), cell(i, "frame_matches", 0)]
            for i, r in enumerate(sec["log"])]
    log = _table(["step", "t", "kind", "driven by", "steering °", "accel", "policy's steering °",
                  "policy's accel", "prior std", "KL", "PSNR dB", "frame = export's"], rows,
                 n=f"{len(rows)} timeline steps (steering, accel: the action that led into the step; policy's: "
                   "what the policy proposed then)")
    branches = ""
    if sec["branches"]:
        brows = [[str(k), page.num(f"{p}.branches.{k}.at"), page.num(f"{p}.branches.{k}.steps"),
                  esc(", ".join(b["sources"]))] for k, b in enumerate(sec["branches"])]
        branches = "<h3>Branch points (kept branches)</h3>" + _table(
            ["branch", "leaves after step", "steps of its own", "driven by"], brows, n=f"{len(brows)} kept branches")
    return (text + "<h3>Action log</h3>" + log + branches
            + "<h3>Steps: real camera | decoded camera | real BEV (route tinted) | decoded BEV</h3>")
