"""``wmgen demo``: the main job on a fresh install, in stages, each with a header and a bar.

Default (the shipped scene-grid pair ``checkpoints/small-bev-wm`` and ``checkpoints/small-bev-bc``;
``pair="small"``: the vector pair ``small-wm``, ``small-bc``):

1. closed loop — the expert, BC and the world model drive highway and roundabout routes
   (15 s each, 30° steering push at frame 50) with ``run_eval`` in 2 worker processes;
   the metrics table (``comparison_table``) is printed;
2. counterfactual — ``wmgen decode``'s library function renders a fresh highway drive and
   an imagined 30° push to WebM/MP4/PNG, real beside decoded;
3. safety report — ``build_report`` writes report.html + report.json from the same results;
4. viewer — ``wmgen view``'s server on 127.0.0.1 (skipped with ``serve=False``).

Tiny (``tiny=True``, or env ``WMGEN_DEMO_TINY=1``; about a minute, for CI): the shipped
checkpoints are small-scale models, so the tiny run first collects its own tiny dataset
(32×32 sensors, 3 short expert drives), trains a tiny world model and a tiny BC model on it
for a few steps (they drive badly: this checks the pipeline, not the method), then runs the
same stages at a tiny scale.

Everything is written under ``out`` (default ``out/demo``); the end prints where.

Decoder: the counterfactual videos, the report and the viewer render with the first decoder
shipped for the world model (``checkpoints/small-wm-stylegan`` for the vector one), else the
joint one (the grid pair's), unless ``decoder`` / ``decoder_checkpoint`` say otherwise (``decoder="joint"``: the
joint one); which one is printed and recorded in ``demo.json`` (``decoder``).
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from wmgen.errors import WmgenError

TINY_ENV = "WMGEN_DEMO_TINY"
PAIRS = ("small-bev", "small")  # the shipped pairs: PAIR-wm/ and PAIR-bc/ under checkpoints/
DEMO_FILE = "demo.json"
"""What a demo's folder holds: {complete, written}; --overwrite reruns only into such a folder."""


@dataclass(frozen=True)
class DemoConfig:
    out: str = "out/demo"
    tiny: bool = False
    serve: bool = True
    port: int = 8080
    progress: bool = True
    checkpoints: str | None = None  # folder holding PAIR-wm/ and PAIR-bc/ (default: the shipped ones)
    pair: str = "small-bev"  # which shipped pair: small-bev (the scene grid) or small (the paper's vector state)
    workers: int = 2
    decoder: str | None = None  # None: the first decoder shipped for the world model, else the joint one
    decoder_checkpoint: str | None = None  # a decoder folder of one's own (`wmgen train-decoder`)
    overwrite: bool = False  # rerun into an earlier demo's ``out`` (its tiny checkpoints are reused)

    def __post_init__(self) -> None:
        if self.pair not in PAIRS:
            raise ValueError(f"demo.pair must be one of {', '.join(PAIRS)}, got {self.pair!r}")

    @property
    def is_tiny(self) -> bool:
        return self.tiny or os.environ.get(TINY_ENV, "").strip() not in ("", "0", "false", "no")


@dataclass
class _Scale:
    scenarios: tuple[str, ...]
    eval_steps: int
    push: str
    report_steps: int
    warmup: int
    horizon: int
    real_steps: int
    decode_frames: int
    extra: dict = field(default_factory=dict)


FULL = _Scale(scenarios=("highway", "roundabout"), eval_steps=150, push="30@50:3", report_steps=60, warmup=10,
              horizon=30, real_steps=60, decode_frames=40)
TINY = _Scale(scenarios=("highway",), eval_steps=30, push="30@10:3", report_steps=24, warmup=6, horizon=10,
              real_steps=20, decode_frames=16)


def shipped_checkpoints(explicit: str | None = None, pair: str = "small-bev") -> Path:
    """The folder with PAIR-wm/ and PAIR-bc/: ``explicit``, the repository's checkpoints/,
    or ./checkpoints."""
    here = Path(__file__).resolve().parent.parent / "checkpoints"
    for cand in ([Path(explicit)] if explicit else [here, Path.cwd() / "checkpoints"]):
        if (cand / f"{pair}-wm" / "config.json").is_file() and (cand / f"{pair}-bc" / "config.json").is_file():
            return cand
    raise FileNotFoundError(
        f"the shipped checkpoints ({pair}-wm/, {pair}-bc/) were not found in {explicit or here}; run the demo "
        "from a wmgen checkout, pass --checkpoints DIR, or use --tiny (it trains its own)"
    )


def _stage(n: int, total: int, title: str, progress: bool) -> float:
    if progress:
        print(f"\n== [{n}/{total}] {title}", flush=True)
    return time.perf_counter()


def _train_tiny(out: Path, progress: bool) -> tuple[str, str, str]:
    """Collect a tiny dataset and train tiny wm + bc checkpoints on it: (data, wm, bc)."""
    from wmgen.data.collect import CollectConfig, collect
    from wmgen.training.config import TrainConfig
    from wmgen.training.loop import train

    data = out / "tiny_data"
    collect(CollectConfig(out=str(data), preset="tiny", scenarios=("highway", "racetrack", "roundabout"),
                          episodes=3, steps=40, workers=0, seed=0, drives_per_shard=3, resume=data.exists()),
            progress=progress)
    runs = {}
    for mode in ("wm", "bc"):
        run = out / f"tiny-{mode}"
        train(TrainConfig(data=str(data), out=str(run), preset="tiny", mode=mode, steps=40, batch_size=2,
                          window=8, seed=0, progress=progress, resume=(run / "latest.json").is_file()))
        runs[mode] = str(run)
    return str(data), runs["wm"], runs["bc"]


def _counterfactual_video(out: Path, wm: str, scale: _Scale, cfg: DemoConfig) -> tuple[list[str], dict]:
    """The decode stage's videos and its DecoderChoice (as a dict)."""
    from wmgen.studio.decode import DecodeConfig, run_decode

    summary = run_decode(DecodeConfig(
        out=str(out / "decode"), overwrite=True, checkpoint=wm, scenario="highway", seed=50_000_000, frames=scale.decode_frames,
        warmup=scale.warmup, horizon=scale.horizon, imagine=("push:30@0-2", "push:-30@0-2"), progress=cfg.progress,
        decoder=cfg.decoder, decoder_checkpoint=cfg.decoder_checkpoint,
    ))
    files = []
    for ep in summary["episodes"]:
        files.append(ep["reconstruction"]["files"]["webm"])
        files += [im["files"]["webm"] for im in ep["imagined"]]
    return files, summary["decoder_choice"]


def run_demo(cfg: DemoConfig) -> dict:
    """Run the stages (module docstring); returns {what: path} of everything written."""
    from wmgen.eval.runner import EvalConfig, run_eval
    from wmgen.eval.table import comparison_table
    from wmgen.fileio import atomic_write_json, check_output_dir
    from wmgen.report import ReportConfig, build_report, json_path

    t0 = time.perf_counter()
    out = check_output_dir(cfg.out, overwrite=cfg.overwrite, own=DEMO_FILE)
    tiny = cfg.is_tiny
    scale = TINY if tiny else FULL
    if not tiny:
        shipped_checkpoints(cfg.checkpoints, cfg.pair)  # fail before anything is written
    out.mkdir(parents=True, exist_ok=True)
    # written first, so that a demo cut short is still known as a demo's folder (--overwrite)
    atomic_write_json(out / DEMO_FILE, {"complete": False})
    total = 5 if tiny else 4
    n = 0
    written: dict[str, str | list[str]] = {}
    if tiny:
        n += 1
        _stage(n, total, "tiny checkpoints: collect 3 tiny drives, train a tiny world model and BC (40 steps)",
               cfg.progress)
        data, wm, bc = _train_tiny(out, cfg.progress)
        written.update(data=data, wm_checkpoint=wm, bc_checkpoint=bc)
    else:
        ck = shipped_checkpoints(cfg.checkpoints, cfg.pair)
        wm, bc = str(ck / f"{cfg.pair}-wm"), str(ck / f"{cfg.pair}-bc")

    n += 1
    _stage(n, total, f"closed loop: expert, BC, world model on {', '.join(scale.scenarios)} with a 30° push "
           f"({scale.push}), {cfg.workers} workers", cfg.progress)
    results, paths = [], []
    for name, ckpt in (("expert", None), ("bc", bc), ("wm", wm)):
        path = out / "eval" / f"{name}.json"
        results.append(run_eval(EvalConfig(checkpoint=ckpt, expert=ckpt is None, out=str(path),
                                           scenarios=scale.scenarios, seeds=1, episodes=1, steps=scale.eval_steps,
                                           disturb=scale.push, workers=cfg.workers, progress=cfg.progress)))
        paths.append(str(path))
    table = comparison_table(results)
    print(table, flush=True)
    written["results"] = paths

    n += 1
    _stage(n, total, "counterfactual: decode a fresh drive and imagined ±30° pushes to video", cfg.progress)
    written["videos"], decoder = _counterfactual_video(out, wm, scale, cfg)
    from wmgen.studio.decode import DecoderChoice

    said = DecoderChoice.from_dict(decoder).describe()
    print(said, flush=True)

    n += 1
    _stage(n, total, "safety report", cfg.progress)
    html = out / "report.html"
    report = build_report(ReportConfig(
        checkpoint=wm, out=str(html), scenarios=scale.scenarios[:1] if tiny else scale.scenarios, seeds=1,
        steps=scale.report_steps, results=tuple(paths), warmup=scale.warmup, horizon=scale.horizon,
        real_steps=scale.real_steps, progress=cfg.progress, decoder=cfg.decoder, decoder_checkpoint=cfg.decoder_checkpoint,
        overwrite=True))  # the demo's own folder, checked above: a rerun replaces its report
    written.update(report=str(html), report_json=str(json_path(html)))
    if cfg.progress:
        print(f"report: {report['summary']['flags']} finding(s); open file://{html.resolve()}", flush=True)

    atomic_write_json(out / DEMO_FILE, {"complete": True, "written": written, "decoder": decoder})
    print(f"\nwmgen demo finished in {time.perf_counter() - t0:.0f} s; {said}; wrote:", flush=True)
    for k, v in written.items():
        for p in ([v] if isinstance(v, str) else v):
            print(f"  {k:14s} {p}", flush=True)
    if cfg.serve:
        n += 1
        _stage(n, total, "viewer (Ctrl-C stops it)", cfg.progress)
        _serve(wm, cfg)
    return written


def _serve(checkpoint: str, cfg: DemoConfig) -> None:
    try:
        from wmgen.viewer.server import ViewConfig, ViewerServer
    except ImportError as e:
        raise WmgenError(f"the viewer cannot start ({e}); rerun with --no-serve, or install wmgen's viewer extra") from e
    # the viewer's own default picks the same decoder; only what the user gave is passed on
    given = {"decoder": cfg.decoder} if cfg.decoder is not None else {}
    if cfg.decoder_checkpoint is not None:
        given["decoder_checkpoints"] = (cfg.decoder_checkpoint,)
    app = ViewerServer(ViewConfig(checkpoint=checkpoint, port=cfg.port, **given))
    url = app.start()
    app.serve_forever(on_ready=lambda: print(f"wmgen viewer: open {url} (Ctrl-C or SIGTERM stops it)", flush=True))
    if app.workers:  # as `wmgen view`: a worker still inside torch or the simulator could abort
        sys.stdout.flush()  # Python's finalisation, so the process ends here, its output flushed
        sys.stderr.flush()
        os._exit(0)
