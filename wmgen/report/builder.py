"""``build_report(ReportConfig) -> dict``: the safety-inspection report of one checkpoint.

Steps (one tqdm bar over them): load the checkpoint and its decoder; gather held-out real
drives (fresh expert drives on evaluation seeds ``EVAL_SEED_BASE + 100·scenario + k``,
never used in training, or the drives of ``--data``) and the same drives re-rendered
under the held-out appearances; filter each with the posterior and decode it; then the
sections (reconstruction, surprise, counterfactuals, predicted collisions, imagination
against the simulator, closed loop, provenance), the one-screen summary, ``report.json`` and
the self-contained HTML.

The returned dict is exactly what ``report.json`` holds (no images); the HTML shows the
same numbers (each one carries its JSON path in a ``data-key`` attribute).

The decoder is ``wmgen.studio.decode.choose_decoder``'s: without ``decoder`` and
``decoder_checkpoint`` the first decoder shipped for the world model, else the joint one;
``decoder="joint"`` asks for the joint one. ``report.json`` records the choice
(``decoder``, ``decoder_choice``).

With ``bundle`` (an episode bundle of ``wmgen view``, ``wmgen.studio.bundle``) the report is
about that episode alone: it is replayed (``wmgen.report.replay``) and shown real beside decoded
with its action log, followed by the provenance; the world model is the bundle's unless
``checkpoint`` is given (its sha256 must match either way).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from wmgen.errors import WmgenError

REPORT_FORMAT = "wmgen-report-v1"


@dataclass(frozen=True)
class ReportConfig:
    checkpoint: str | None  # run directory or step_* folder written by `wmgen train` (None: the bundle's)
    out: str  # the HTML file; report.json goes beside it (same basename)
    decoder: str | None = None  # None: the first shipped decoder, else the joint one (choose_decoder)
    decoder_checkpoint: str | None = None  # folder of a post-hoc decoder (`wmgen train-decoder`)
    bundle: str | None = None  # an episode bundle of `wmgen view`: report on its replayed episode only
    scenarios: tuple[str, ...] = ("highway", "roundabout")
    seeds: int = 2  # fresh held-out drives per scenario
    steps: int = 80  # frames per fresh drive (10 Hz)
    data: str | None = None  # a dataset directory: its drives replace the fresh ones
    data_drives: int = 4  # how many of its drives (the first ones)
    results: tuple[str, ...] = ()  # results.json files of `wmgen eval`; none = a fresh short eval
    fresh_eval: bool = True  # run that short eval when no results are given
    eval_steps: int = 150  # frames per drive of the fresh eval
    workers: int = 0  # processes for the fresh eval (0 = this process)
    warmup: int = 10  # real frames the posterior sees before imagination starts
    horizon: int = 30  # imagined steps per counterfactual
    real_steps: int = 60  # frames of each real pushed drive (the push starts at frame `warmup`)
    heldout_appearances: bool = True  # also drive the drives under night / dense_fog
    collision_stride: int = 20  # extra policy imaginations start every this many real frames
    frames_shown: int = 4  # reconstruction frames shown per drive
    top_surprise: int = 4  # most surprising frames shown
    fidelity: bool = True  # the "Is imagination faithful?" section (wmgen.report.fidelity)
    fidelity_drives: int = 2  # its fresh drives per scenario, one fork start each
    fidelity_plans: tuple[str, ...] = ("replay", "push-left", "push-right", "ram")  # wmgen.fidelity.plans
    fidelity_horizons: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0)  # seconds after the fork's last real frame
    fidelity_clips: int = 3  # forks with the lowest model mIoU at the longest horizon shown as clips
    overwrite: bool = False  # replace an earlier report (the HTML, its report.json, its fresh eval's results)
    progress: bool = True

    def __post_init__(self) -> None:
        if self.checkpoint is None and self.bundle is None:
            raise ValueError("report: give --checkpoint RUN (or --bundle FILE, whose world model it names)")
        if self.bundle is not None and self.results:
            raise ValueError("report: --bundle reports on the bundle's episode alone; drop --results")
        for name in ("seeds", "steps", "warmup", "horizon", "real_steps", "eval_steps", "data_drives",
                     "collision_stride", "frames_shown", "fidelity_drives"):
            if getattr(self, name) < 1:
                raise ValueError(f"report: --{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.steps <= self.warmup:
            raise ValueError(f"report: --steps ({self.steps}) must exceed --warmup ({self.warmup})")
        if not str(self.out).endswith(".html"):
            raise ValueError(f"report: --out must be an .html file, got {self.out!r}")
        if not self.scenarios:
            raise ValueError("report: --scenarios must name at least one scenario")
        if self.fidelity_clips < 0:
            raise ValueError(f"report: --fidelity-clips must be >= 0, got {self.fidelity_clips}")
        if self.fidelity:
            from wmgen.report.fidelity import fidelity_config

            if not self.fidelity_horizons or min(self.fidelity_horizons) <= 0:
                raise ValueError(f"report: --fidelity-horizons must be seconds > 0, got {self.fidelity_horizons}")
            fidelity_config(self).plan_objects()  # the fidelity run's own checks fail now, not sections later


@dataclass
class EpisodeView:
    """A real drive and what the model makes of it (first camera for pictures)."""

    ep: object  # wmgen.studio.episodes.RealEpisode
    name: str  # e.g. "highway s50000000 clear"
    heldout_appearance: bool
    rollout: object  # posterior Rollout over the whole drive (B = 1)
    kl: np.ndarray | None  # (T,) KL(q ‖ p) per frame, None for bc
    dec_rgb: np.ndarray  # (T, H, W, 3) uint8, decoded first camera
    dec_bev: np.ndarray  # (T, Hb, Wb) class ids


@dataclass
class Context:
    cfg: ReportConfig
    model: object
    meta: dict
    sensors: object  # SensorConfig
    decoder: object
    choice: object = None  # wmgen.studio.decode.DecoderChoice: which decoder, and why
    bundle: object = None  # wmgen.studio.bundle.EpisodeBundle in the bundle mode
    compare: bool = False  # the bundle mode: the decoder is the bundle's, so frames are checked
    views: list[EpisodeView] = field(default_factory=list)
    drive_rows: list[dict] = field(default_factory=list)  # drives inspected besides ``views`` (the bundle's)
    imagined: list = field(default_factory=list)  # (name, view, start frame, readings) per imagined rollout
    skipped: list[str] = field(default_factory=list)  # drives too short to inspect
    bar: object = None

    @property
    def has_prior(self) -> bool:
        return self.model.cfg.mode == "wm"

    @property
    def train_views(self) -> list[EpisodeView]:
        return [v for v in self.views if not v.heldout_appearance]


def _view(ctx: Context, ep, heldout: bool):
    import torch

    from wmgen.model.rssm import gaussian_kl
    from wmgen.report import core
    from wmgen.report.media import to_uint8_images

    core.check_model_shapes(ep, ctx.model)
    rollout = core.warm_up(ctx.model, ep, ep.frames)
    kl = None
    if rollout.prior is not None:
        with torch.no_grad():
            kl = gaussian_kl(rollout.posterior, rollout.prior)[0].numpy().astype(np.float64)  # (T,)
    dec = core.decode_latents(ctx.decoder, rollout.latents, reference=core.reference_frame(ep.rgb[0]))
    name = f"{ep.scenario} s{ep.seed} {ep.appearance}"
    return EpisodeView(ep=ep, name=name, heldout_appearance=heldout, rollout=rollout, kl=kl,
                       dec_rgb=to_uint8_images(dec.rgb[0, :, 0].numpy()), dec_bev=dec.bev[0].numpy())


def gather_episodes(ctx: Context) -> None:
    """Held-out real drives (+ their held-out-appearance variants), filtered and decoded."""
    from wmgen.eval.runner import EVAL_SEED_BASE
    from wmgen.report import core
    from wmgen.sim.appearance import HELDOUT_APPEARANCES, TRAIN_APPEARANCES
    from wmgen.sim.scenarios import get_scenario

    cfg = ctx.cfg
    base: list = []
    if cfg.data:
        for d in core.recorded_drives(cfg.data)[: cfg.data_drives]:
            ep = core.load_recorded(cfg.data, int(d["index"]))
            core.check_sensors(ep, ctx.meta.get("sensors"))
            base.append(ep)
    else:
        for i, sc in enumerate(cfg.scenarios):
            get_scenario(sc)
            for k in range(cfg.seeds):
                app = TRAIN_APPEARANCES[k % len(TRAIN_APPEARANCES)]
                base.append(core.drive_fresh(sc, EVAL_SEED_BASE + 100 * i + k, cfg.steps, ctx.sensors, app))
    kept = []
    for ep in base:
        if ep.frames <= cfg.warmup:  # the drive ended early (crash or off-road)
            ctx.skipped.append(f"{ep.source}: {ep.frames} frames, not more than --warmup {cfg.warmup}")
            continue
        kept.append(ep)
        ctx.views.append(_view(ctx, ep, heldout=ep.appearance in HELDOUT_APPEARANCES))
    if not kept:
        raise WmgenError(f"no drive is longer than --warmup {cfg.warmup} frames ({'; '.join(ctx.skipped)}); "
                         "lower --warmup or raise --steps")
    base = kept
    if cfg.heldout_appearances:
        for ep in base:
            if ep.seed is None:
                continue
            for app in HELDOUT_APPEARANCES:
                if app != ep.appearance:
                    # same scenario and seed: the same traffic and geometry, another look
                    alt = core.drive_fresh(ep.scenario, ep.seed, ep.frames, ctx.sensors, app)
                    ctx.views.append(_view(ctx, alt, heldout=True))


def _sections(cfg: ReportConfig):
    from wmgen.report import counterfactual, fidelity, replay, sections

    if cfg.bundle is not None:
        return [("Replayed episode", replay.replayed_episode), ("Provenance", sections.provenance)]
    return [
        ("Real drives: filtering and decoding", gather_episodes),
        ("Reconstruction", sections.reconstruction),
        ("Surprise (posterior/prior KL)", sections.surprise),
        ("Counterfactuals", counterfactual.counterfactuals),
        ("Predicted collisions", counterfactual.collisions),
        ("Is imagination faithful?", fidelity.fidelity),
        ("Closed-loop metrics", sections.closed_loop),
        ("Provenance", sections.provenance),
    ]


def build_report(cfg: ReportConfig) -> dict:
    """Write ``cfg.out`` (HTML) and ``report.json`` beside it; return the JSON dict."""
    import torch

    with torch.no_grad():  # inspection only; the caller's grad mode is left as it was
        return _build(cfg)


def _build(cfg: ReportConfig) -> dict:
    from wmgen.fileio import check_output
    from wmgen.model.pretrained import load_world_model
    from wmgen.report.html import write_html
    from wmgen.report.sections import summarise
    from wmgen.sim.config import SensorConfig

    t0 = time.perf_counter()
    out = Path(cfg.out)
    for target in report_outputs(cfg):  # before any work: nothing is replaced unless asked
        check_output(target, cfg.overwrite)
    from wmgen.eval.table import load_results

    for p in cfg.results:
        if not Path(p).is_file():
            raise FileNotFoundError(f"--results {p}: file not found (write one with `wmgen eval --out`)")
        load_results(p)  # a file of the wrong shape is named before any work
    bundle, compare = None, False
    if cfg.bundle is not None:
        from wmgen.studio.bundle import EpisodeBundle, load_for_replay

        bundle = EpisodeBundle.load(cfg.bundle)
        model, meta, decoder, choice, compare = load_for_replay(bundle, cfg.checkpoint, cfg.decoder,
                                                                cfg.decoder_checkpoint)
    else:
        from wmgen.studio.decode import choose_decoder

        model, meta = load_world_model(cfg.checkpoint)
        decoder, choice = choose_decoder(model, cfg.checkpoint, cfg.decoder, cfg.decoder_checkpoint, meta["path"])
    if not meta.get("sensors"):
        raise WmgenError(f"{meta['path']}: the checkpoint records no sensor config; retrain it with this wmgen")
    ctx = Context(cfg=cfg, model=model, meta=meta, sensors=SensorConfig.from_dict(meta["sensors"]), decoder=decoder,
                  choice=choice, bundle=bundle, compare=compare)
    steps = _sections(cfg)
    result: dict = {}
    media: dict = {}
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(steps) + 1, desc="report", unit="section", dynamic_ncols=True)
    ctx.bar = bar
    for title, fn in steps:
        if bar is not None:
            bar.set_postfix_str(title)
        produced = fn(ctx)
        if produced is not None:
            sec, sec_media = produced
            result[sec["id"]] = sec
            media[sec["id"]] = sec_media
        if bar is not None:
            bar.update(1)
    report = {
        "format": REPORT_FORMAT,
        "checkpoint": meta["path"],
        "mode": model.cfg.mode,
        "decoder": choice.label,
        "decoder_choice": choice.to_dict(),
        "bundle": cfg.bundle,
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "drives": [{"name": v.name, "source": v.ep.source, "scenario": v.ep.scenario, "seed": v.ep.seed,
                    "appearance": v.ep.appearance, "frames": v.ep.frames,
                    "heldout_appearance": v.heldout_appearance} for v in ctx.views] + ctx.drive_rows,
        "skipped_drives": ctx.skipped,
        "sections": result,
    }
    report["summary"] = summarise(report)
    report["wall_s"] = round(time.perf_counter() - t0, 2)
    if bar is not None:
        bar.set_postfix_str("writing")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_html(out, report, media)
    from wmgen.fileio import atomic_write_json

    atomic_write_json(json_path(out), report)
    if bar is not None:
        bar.update(1)
        bar.close()
    return report


def report_outputs(cfg: ReportConfig) -> list[Path]:
    """Every file a report writes: the HTML, report.json beside it and, when no results are
    given, the fresh evaluation's results (``X.eval.json``)."""
    out = Path(cfg.out)
    files = [out, json_path(out)]
    if not cfg.results and cfg.fresh_eval and cfg.bundle is None:
        files.append(out.with_suffix(".eval.json"))
    return files


def json_path(html: str | Path) -> Path:
    """report.json beside the HTML file, same basename: out/report.html -> out/report.json."""
    html = Path(html)
    return html.with_suffix(".json")
