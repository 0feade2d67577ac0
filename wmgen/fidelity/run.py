"""``wmgen fidelity``: how true a world model's imagination is, measured in the simulator.

Drives are fresh and held out: scenario k, drive i → seed ``FIDELITY_SEED_BASE + 100·k + i``
(training data uses small seeds, evaluation ``wmgen.eval.runner.EVAL_SEED_BASE``), the
appearances cycling through the chosen set. In each drive the expert drives; with the
``spaced`` start rule the starts are ``warmup − 1 + j·K`` (K = the longest horizon in frames)
so the futures of one drive do not overlap; the ``near`` rule takes instead the first frames
(at least K apart, from ``warmup − 1`` on) where a vehicle beside or ahead is within
``near_m``: the interactions a safety check is about. Each start × plan is a fork
(``wmgen.fidelity.fork``).

Aggregates (``summarise``), per horizon and predictor (model, frozen, ego_warp), over all
forks and per plan: BEV IoU per class pooled over forks (Σ intersection / Σ union; the same
definition as ``wmgen.studio.quality.bev_iou``) and its mean over the classes (mIoU), mean
PSNR and SSIM, mean absolute error of the ego's lateral offset and heading read from the
BEV (forks where both rasters show a lane). Collision forecast per horizon: the simulator's
crash within the horizon against a collision read from each predictor's BEV frames up to it
(the reader applied to the simulator's own BEV, ``truth``, is the reader's ceiling), with
precision, recall and a reliability table of the model's smallest decoded gap.
"""

from __future__ import annotations

import itertools
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from wmgen.errors import WmgenError
from wmgen.fidelity.plans import PLANS, Plan, parse_plans
from wmgen.fidelity.scores import NUM_CLASSES, CollisionReader
from wmgen.sim.config import BEV_CLASSES

FIDELITY_SEED_BASE = 60_000_000
START_RULES = ("spaced", "near")
NEAR_SEARCH_STARTS = 4  # the near rule drives this many times longer than the spaced one to find its starts
GAP_BINS_M = (0.0, 1.0, 3.0, 6.0)  # reliability table: smallest decoded gap in [0], (0, 1], (1, 3], (3, 6], > 6 m


@dataclass(frozen=True)
class FidelityConfig:
    checkpoint: str
    out: str  # results .json; the markdown table goes beside it (.md)
    decoder: str | None = None  # None: the first decoder shipped for the checkpoint, else the joint one; "joint"
    decoder_checkpoint: str | None = None
    scenarios: tuple[str, ...] = ("highway", "merge", "roundabout", "racetrack")
    seeds: int = 2  # drives per scenario
    starts_per_drive: int = 2
    plans: tuple[str, ...] = tuple(PLANS)  # names or NAME=SCRIPT items (wmgen.fidelity.plans)
    horizons: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0)  # seconds after the last real frame
    warmup: int = 10  # real frames the posterior observes before each start
    start_rule: str = "spaced"  # "spaced" | "near" (see the module docstring)
    near_m: float = 12.0  # the near rule: a vehicle beside or ahead within this [m]
    appearance: str = "train"  # "train" | "heldout" | an appearance name
    workers: int = 2  # processes (0 = this one)
    steps_diffusion: int | None = None  # sampling steps for decoders that take them
    # the collision reading (CollisionReader); on the simulator's own BEV, contact within 0.25 m
    # (the next pixel at 0.5 m/px) and no TTC rule read the crashes of 288 forks without a miss or
    # a false alarm up to 2 s; a TTC rule of 0.5-1 s cut its precision to 0.2-0.4
    contact_m: float = 0.25
    ttc_s: float = 0.0  # 0 = off
    overwrite: bool = False
    progress: bool = True
    keep_frames: bool = False  # return each fork's frames (report clips); never written to JSON
    extra: dict = field(default_factory=dict)  # recorded as given (e.g. the command line)

    def __post_init__(self) -> None:
        for name in ("seeds", "starts_per_drive", "warmup"):
            if getattr(self, name) < 1:
                raise WmgenError(f"fidelity.{name} must be >= 1, got {getattr(self, name)}")
        if not self.horizons or any(not (0.0 <= h <= 30.0) or not math.isfinite(h) for h in self.horizons):
            raise WmgenError(f"--horizons must be seconds in [0, 30], got {self.horizons}")
        if self.contact_m < 0 or self.ttc_s < 0:
            raise WmgenError(f"--contact-m and --ttc-s must be >= 0, got {self.contact_m}, {self.ttc_s}")
        if self.start_rule not in START_RULES:
            raise WmgenError(f"--starts must be one of {', '.join(START_RULES)}, got {self.start_rule!r}")
        if not str(self.out).endswith(".json"):
            raise WmgenError(f"--out {self.out}: the results file must end in .json (the table goes beside it as .md)")

    def horizon_steps(self, dt: float = 0.1) -> dict[str, int]:
        """Horizon label (seconds, as written in the results) → frames after the last real one."""
        return {f"{h:g}": round(h / dt) for h in sorted(set(self.horizons))}

    def plan_objects(self) -> tuple[Plan, ...]:
        return parse_plans(self.plans)


def plan_drives(cfg: FidelityConfig) -> list[dict]:
    from wmgen.eval.runner import _appearances

    apps = _appearances(cfg.appearance)
    return [{"scenario": sc, "seed": FIDELITY_SEED_BASE + 100 * k + i, "appearance": apps[i % len(apps)]}
            for k, sc in enumerate(cfg.scenarios) for i in range(cfg.seeds)]


def start_frames(cfg: FidelityConfig):
    """The start rule of each drive (frames, or a per-frame decision) and the drive's length."""
    k = max(cfg.horizon_steps().values())
    stride = max(k, 1)
    first = cfg.warmup - 1
    if cfg.start_rule == "spaced":
        starts = [first + j * stride for j in range(cfg.starts_per_drive)]
        return starts, starts[-1] + k + 1
    from wmgen.fidelity.plans import nearest_vehicle_m

    def near(t: int, world, taken: list[int]) -> bool:
        if t < first or len(taken) >= cfg.starts_per_drive or (taken and t < taken[-1] + stride):
            return False
        return nearest_vehicle_m(world) <= cfg.near_m

    return near, first + NEAR_SEARCH_STARTS * stride * cfg.starts_per_drive + k + 1


# ----------------------------------------------------------------------------- workers

_SCORER = None


def _load(cfg: FidelityConfig):
    """(model, decoder, sensors, meta) of the checkpoint; WmgenError for a BC checkpoint."""
    import torch

    from wmgen.model.pretrained import load_world_model
    from wmgen.sim.config import SensorConfig
    from wmgen.studio.decode import choose_decoder
    from wmgen.studio.imagine import require_prior

    model, meta = load_world_model(cfg.checkpoint)
    require_prior(model, f"{cfg.checkpoint}")
    if not meta.get("sensors"):
        raise WmgenError(f"{cfg.checkpoint}: the checkpoint records no sensor config; retrain it with this wmgen")
    decoder, _ = choose_decoder(model, cfg.checkpoint, cfg.decoder, cfg.decoder_checkpoint)
    torch.manual_seed(0)
    return model.eval(), decoder, SensorConfig.from_dict(meta["sensors"]), meta


def reader_for(cfg: FidelityConfig, sensors) -> CollisionReader:
    return CollisionReader(sensors.bev.resolution, cfg.contact_m, cfg.ttc_s)


def _scorer(cfg: FidelityConfig, loaded=None):
    """The worker's ImaginationScorer, from ``loaded`` (``_load``'s tuple) or the checkpoint."""
    from wmgen.fidelity.fork import ImaginationScorer

    model, decoder, sensors, _ = loaded or _load(cfg)
    return ImaginationScorer(model, decoder, sensors, cfg.warmup, cfg.horizon_steps(), reader_for(cfg, sensors),
                             cfg.steps_diffusion)


def _init_worker(cfg: FidelityConfig) -> None:
    """A worker process: one thread each (the pool is the parallelism), its own model."""
    global _SCORER
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    _SCORER = _scorer(cfg)


def _run(args: tuple[FidelityConfig, dict]) -> list[dict]:
    from wmgen.fidelity.fork import DriveForks

    cfg, entry = args
    starts, steps = start_frames(cfg)
    forks = DriveForks(entry["scenario"], entry["seed"], entry["appearance"], _SCORER.sensors, starts, steps)
    return _SCORER.run_drive(forks, cfg.plan_objects(), keep_frames=cfg.keep_frames)


# ----------------------------------------------------------------------------- aggregate


def _mean(vals) -> float | None:
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def summarise_scores(forks: list[dict], label: str, predictor: str) -> dict:
    """Pooled IoU per class, mIoU, PSNR, SSIM and lane errors of one predictor at one horizon."""
    rows = [f["scores"][label][predictor] for f in forks]
    inter = np.sum([r["inter"] for r in rows], axis=0) if rows else np.zeros(NUM_CLASSES)
    union = np.sum([r["union"] for r in rows], axis=0) if rows else np.zeros(NUM_CLASSES)
    iou = {name: (float(inter[i] / union[i]) if union[i] else None) for i, name in enumerate(BEV_CLASSES)}
    present = [v for v in iou.values() if v is not None]
    lanes = [r["lane"] for r in rows if r["lane"] is not None]
    scans = [r["scan"] for r in rows if r.get("scan") is not None]
    scan = None
    if scans:  # pooled like the BEV's IoU; the rate error is per true return cell
        tot = {k: sum(x[k] for x in scans) for k in scans[0]}
        scan = {"n": len(scans), "iou": _ratio(tot["inter"], tot["union"]),
                "far_iou": _ratio(tot["far_inter"], tot["far_union"]),
                "rate_mae_ms": _ratio(tot["rate_abs_sum"], tot["rate_n"]), "return_cells": tot["rate_n"]}
    return {
        "n": len(rows), "iou": iou, "miou": float(np.mean(present)) if present else None,
        "psnr_db": _mean(r["psnr_db"] for r in rows), "ssim": _mean(r["ssim"] for r in rows),
        "lateral_err_m": _mean(r["lateral_err_m"] for r in lanes),
        "heading_err_deg": _mean(r["heading_err_deg"] for r in lanes), "lane_n": len(lanes),
        "scan": scan,
    }


def _ratio(a: int, b: int) -> float | None:
    return a / b if b else None


def collision_forecast(forks: list[dict], steps: int, reader: CollisionReader) -> dict:
    """Per predictor: confusion counts, precision and recall of 'a collision within ``steps``
    frames' against the simulator's crash; and the model's reliability table."""
    crashed = [f["collision"]["sim_step"] is not None and f["collision"]["sim_step"] <= steps for f in forks]
    out: dict = {"n": len(forks), "crashed": int(sum(crashed)), "predictors": {}}
    for name in (*("model", "frozen", "ego_warp"), "truth"):
        pred = []
        for f in forks:
            r = f["collision"]["reading"][name]
            first = reader.first_collision(r["gap_m"][:steps], r["ttc_s"][:steps])
            pred.append(first is not None)
        tp = sum(p and c for p, c in zip(pred, crashed))
        fp = sum(p and not c for p, c in zip(pred, crashed))
        fn = sum(c and not p for p, c in zip(pred, crashed))
        out["predictors"][name] = {"tp": tp, "fp": fp, "fn": fn, "tn": len(forks) - tp - fp - fn,
                                   "precision": _ratio(tp, tp + fp), "recall": _ratio(tp, tp + fn)}
    bins = [{"gap_m": label, "n": 0, "crashed": 0} for label in _gap_labels()]
    for f, c in zip(forks, crashed):
        gaps = [g for g in f["collision"]["reading"]["model"]["gap_m"][:steps] if g is not None]
        i = _gap_bin(min(gaps) if gaps else math.inf)
        bins[i]["n"] += 1
        bins[i]["crashed"] += int(c)
    for b in bins:
        b["crash_rate"] = _ratio(b["crashed"], b["n"])
    out["reliability"] = bins
    return out


def _gap_labels() -> list[str]:
    edges = GAP_BINS_M
    return ["0 (contact)"] + [f"({a:g}, {b:g}]" for a, b in itertools.pairwise(edges)] + [f"> {edges[-1]:g} or none"]


def _gap_bin(gap: float) -> int:
    if gap <= GAP_BINS_M[0]:
        return 0
    for i, edge in enumerate(GAP_BINS_M[1:], start=1):
        if gap <= edge:
            return i
    return len(GAP_BINS_M)


def summarise(forks: list[dict], horizon_steps: dict[str, int], plans: list[str], reader: CollisionReader) -> dict:
    """Scores and collision forecasts over all forks, with and without pushes, and per plan."""
    groups = {"all": forks, "pushed": [f for f in forks if f["pushed"]],
              "not_pushed": [f for f in forks if not f["pushed"]]}
    groups.update({f"plan:{p}": [f for f in forks if f["plan"] == p] for p in plans})
    out = {}
    for name, fs in groups.items():
        if not fs:
            continue
        out[name] = {
            "n": len(fs),
            "horizons": {label: {p: summarise_scores(fs, label, p) for p in ("model", "frozen", "ego_warp")}
                         for label in horizon_steps},
            "collision": {label: collision_forecast(fs, k, reader) for label, k in horizon_steps.items() if k > 0},
        }
    return out


# ----------------------------------------------------------------------------- run


def run_fidelity(cfg: FidelityConfig) -> dict:
    """Run every fork of ``cfg``; write the results JSON and the markdown table (unless
    ``keep_frames``, which returns the forks' frames to the caller instead of writing)."""
    from wmgen.fidelity.table import markdown_table
    from wmgen.fileio import check_output, write_results
    from wmgen.sim.scenarios import get_scenario

    for sc in cfg.scenarios:
        get_scenario(sc)
    plans = cfg.plan_objects()
    out = Path(cfg.out)
    if not cfg.keep_frames:
        check_output(out, cfg.overwrite)
        check_output(out.with_suffix(".md"), cfg.overwrite)
    global _SCORER
    loaded = _load(cfg)  # a BC checkpoint or a wrong decoder fails here, before any drive
    _, _, sensors, meta = loaded
    plan = plan_drives(cfg)
    t0 = time.perf_counter()
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(plan), desc="fidelity", unit="drive", dynamic_ncols=True)
    forks: list[dict] = []
    tasks = [(cfg, e) for e in plan]
    if cfg.workers <= 0:
        _SCORER = _scorer(cfg, loaded)
        results = map(_run, tasks)
        pool = None
    else:
        import multiprocessing as mp

        pool = ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                   initargs=(cfg,))
        results = pool.map(_run, tasks)
    try:
        for drive in results:
            forks.extend(drive)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(forks=len(forks))
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        else:
            _SCORER = None  # an in-process run lets go of its model
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    steps = cfg.horizon_steps()
    frames = {i: f.pop("frames") for i, f in enumerate(forks) if "frames" in f}
    result = {
        "format": "wmgen-fidelity-v1",
        "config": {**asdict(cfg), "plans": [asdict(p) for p in plans], "keep_frames": False},
        "checkpoint": {"path": meta["path"], "provenance": meta.get("provenance")},
        "horizon_steps": steps,
        "drives": len(plan),
        "forks": len(forks),
        "wall_s": wall,
        "forks_per_s": len(forks) / wall if wall > 0 else None,
        "workers": cfg.workers,
        "summary": summarise(forks, steps, [p.name for p in plans], reader_for(cfg, sensors)),
        "fork_records": forks,
    }
    if cfg.keep_frames:
        result["frames"] = frames
        return result
    write_results(out, result, markdown_table(result), indent=None)  # compact: one record per fork, many forks
    return result
