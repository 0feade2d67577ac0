"""The ``wmgen`` command line: thin dispatch to library functions.

Every subcommand parses its arguments into the library's own config object and
calls one function, the same function the tests call. Heavy modules are imported
inside the command so that ``wmgen --help`` stays instant.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Callable, Sequence

from wmgen import __version__
from wmgen.errors import WmgenError
from wmgen.sim.config import SENSOR_PRESETS
from wmgen.training.config import TRAIN_PRESETS


class UserError(WmgenError):
    """A problem with the user's input: printed as one clear line, exit code 2."""


def _csv(value: str) -> list[str]:
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise argparse.ArgumentTypeError("expected a comma-separated list, got an empty value")
    return items


def _floats(value: str) -> list[float]:
    try:
        return [float(x) for x in _csv(value)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {value!r}") from None


def _shard_range(value: str) -> tuple[int, int]:
    try:
        start, end = (int(v) for v in value.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:END (shard indices), got {value!r}") from None
    if not 0 <= start < end:
        raise argparse.ArgumentTypeError(f"need 0 <= START < END, got {value!r}")
    return start, end


def _action_noise(value: str) -> tuple[float, float]:
    from wmgen.sim.drive import check_action_noise

    try:
        return check_action_noise(value.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected STEER,ACCEL, two standard deviations in [0, 1], got {value!r}"
        ) from None


# ----------------------------------------------------------------------------- commands


def cmd_collect(args: argparse.Namespace) -> int:
    from wmgen.data.collect import CollectConfig, collect
    from wmgen.fileio import check_output

    if args.rerun:
        check_output(args.rerun, args.overwrite)
    cfg = CollectConfig(
        out=args.out,
        preset=args.preset,
        scenarios=tuple(args.scenarios),
        episodes=args.episodes,
        steps=args.steps,
        workers=args.workers,
        seed=args.seed,
        drives_per_shard=args.drives_per_shard,
        appearances=tuple(args.appearances) if args.appearances else None,
        disturbances=args.disturb,
        action_noise=args.action_noise,
        resume=args.resume,
        shard_range=args.shard_range,
    )
    collect(cfg, progress=not args.quiet)
    if args.rerun:
        from wmgen.data.rerun_log import log_dataset_to_rerun

        log_dataset_to_rerun(args.out, args.rerun)
        print(f"wrote rerun recording {args.rerun}")
    if not args.quiet:
        from wmgen.data.info import dataset_info, format_info

        print(format_info(dataset_info(args.out)))
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from wmgen.data.info import dataset_info, format_info, repair_manifest, validate_dataset

    if args.rerun:
        from wmgen.fileio import check_output

        check_output(args.rerun, args.overwrite)
    if args.repair_manifest:
        for line in repair_manifest(args.dir):
            print(line)
    problems = validate_dataset(args.dir)
    info = dataset_info(args.dir) if not problems else {"dir": str(args.dir)}
    info["problems"] = problems
    if args.json:
        print(json.dumps(info, indent=2, default=str))
    else:
        if not problems:
            print(format_info(info))
        for p in problems:
            print(f"error: {p}", file=sys.stderr)
        if not problems:
            print("valid: yes")
    if args.rerun and not problems:
        from wmgen.data.rerun_log import log_dataset_to_rerun

        log_dataset_to_rerun(args.dir, args.rerun, max_drives=args.rerun_drives)
        print(f"wrote rerun recording {args.rerun}")
    return 1 if problems else 0


def _overrides(items: list[str] | None) -> dict:
    """--set key=value (JSON values) into a dict of WorldModelConfig overrides."""
    out: dict = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"--set expects KEY=VALUE (e.g. switch_prob=0.3), got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def cmd_train(args: argparse.Namespace) -> int:
    from wmgen.training.config import TrainConfig
    from wmgen.training.loop import train

    cfg = TrainConfig(
        data=args.data, out=args.out, preset=args.preset, mode=args.mode, steps=args.steps,
        batch_size=args.batch_size, lr=args.lr, window=args.window, seed=args.seed,
        loader_workers=args.loader_workers, device=args.device, amp=args.amp, resume=args.resume,
        checkpoint_every=args.checkpoint_every,
        rerun=args.rerun, model_overrides=_overrides(args.set), progress=not args.quiet,
    )
    summary = train(cfg)
    print(json.dumps(summary, indent=2) if args.json else
          f"trained {summary['steps']} steps ({summary['steps_this_call']} now) in {summary['wall_s']:.1f} s, "
          f"{summary['episodes_per_s']:.2f} episodes/s; checkpoint {summary['checkpoint']}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from wmgen.eval.runner import EvalConfig, check_outputs, run_eval
    from wmgen.eval.table import comparison_table

    if args.checkpoint is None and not args.expert:
        raise UserError("give --checkpoint RUN (a trained run or step folder) or --expert")
    if args.checkpoint is not None and args.expert:
        raise UserError("--checkpoint and --expert exclude each other")
    cfg = EvalConfig(
        checkpoint=None if args.expert else args.checkpoint, out=args.out, expert=args.expert,
        scenarios=tuple(args.scenarios), seeds=args.seeds, episodes=args.episodes, steps=args.steps,
        appearance=args.appearance, disturb=args.disturb, workers=args.workers, progress=not args.quiet,
        video_dir=args.video, rerun=args.rerun, record_drives=args.record_drives,
    )
    check_outputs(cfg, args.overwrite)  # before any drive: a refused output costs nothing
    result = run_eval(cfg)
    print(comparison_table([result]))
    print(f"wrote {args.out} ({len(result['drives'])} drives in {result['wall_s']:.0f} s)")
    rec = result.get("recordings", {})
    for path in rec.get("videos", []) + ([rec["rerun"]] if "rerun" in rec else []):
        print(f"wrote {path}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from wmgen.eval.table import comparison_table, load_results, paired_table, pool_training_seeds

    results = []
    for arg in args.results:  # "a.json+b.json": one model trained with several seeds, pooled
        paths = arg.split("+")
        group = [load_results(p) for p in paths]
        try:
            results.append(group[0] if len(group) == 1 else pool_training_seeds(group, paths))
        except ValueError as e:
            raise UserError(str(e)) from None
    names = args.names.split(",") if args.names else None
    if names and len(names) != len(results):
        raise UserError(f"--names has {len(names)} entries for {len(results)} results files")
    print(comparison_table(results, names))
    if args.paired:
        if len(results) < 2:
            raise UserError("--paired needs at least two results files: the first is the baseline")
        try:
            print()
            print(paired_table(results, names))
        except ValueError as e:
            raise UserError(str(e)) from None
    return 0


def cmd_decoders(args: argparse.Namespace) -> int:
    from wmgen.decoders.registry import DECODERS, decoder_module

    rows = []
    for name, entry in DECODERS.items():
        try:
            decoder_module(name)
            status = "installed"
        except ImportError as e:
            status = f"not installed: {e}"
        rows.append({"name": name, "status": status, "description": entry.description})
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            print(f"{r['name']:10s} {r['status']}\n           {r['description']}")
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from wmgen.sim.appearance import HELDOUT_APPEARANCES, TRAIN_APPEARANCES
    from wmgen.sim.scenarios import SCENARIOS

    if args.json:
        rows = [
            {"name": s.name, "env_id": s.env_id, "in_training": s.in_training,
             "description": s.description, "route": s.route}
            for s in SCENARIOS.values()
        ]
        print(json.dumps({"scenarios": rows, "train_appearances": list(TRAIN_APPEARANCES),
                          "heldout_appearances": list(HELDOUT_APPEARANCES)}, indent=2))
        return 0
    for s in SCENARIOS.values():
        tag = "training" if s.in_training else "held out of training"
        print(f"{s.name}  ({s.env_id}, {tag})\n  {s.description}\n  route: {s.route}\n")
    print(f"appearances for training: {', '.join(TRAIN_APPEARANCES)}")
    print(f"appearances held out:     {', '.join(HELDOUT_APPEARANCES)}")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from wmgen.viewer.server import ViewConfig, ViewerServer

    cfg = ViewConfig(
        checkpoint=args.checkpoint, decoder=args.decoder,
        decoder_checkpoint=args.decoder_checkpoint, data=args.data, host=args.host, port=args.port,
        export_dir=args.export_dir, warmup=args.warmup, max_clients=args.max_clients,
    )
    app = ViewerServer(cfg)  # loads and checks everything before a socket opens
    if cfg.needs_token:
        print(f"warning: --host {cfg.host}: the viewer may be reachable from the network; it serves "
              "only requests that carry the token of the URL below", file=sys.stderr)
    url = app.start()
    app.serve_forever(on_ready=lambda: print(f"wmgen view: open {url} (Ctrl-C or SIGTERM stops it)", flush=True))
    print("wmgen view: stopped", flush=True)
    if app.workers:  # a worker still inside torch or the simulator: finalizing Python under it
        sys.stderr.flush()  # can abort (SIGABRT): end the process here, its output flushed
        os._exit(0)
    return 0


def cmd_decode(args: argparse.Namespace) -> int:
    from wmgen.studio.decode import DecodeConfig, format_summary, parse_episode_ids, run_decode

    if args.data is not None and args.episodes is None:
        raise UserError("--data needs --episodes IDS (e.g. 0,2,5-7 or all)")
    cfg = DecodeConfig(
        out=args.out, checkpoint=args.checkpoint, decoder=args.decoder,
        decoder_checkpoint=args.decoder_checkpoint, data=args.data,
        episodes=parse_episode_ids(args.episodes) if args.episodes else (), scenario=args.scenario,
        seed=args.seed, appearance=args.appearance, disturb=args.disturb, start=args.start,
        warmup=args.warmup, frames=args.frames, imagine=tuple(args.imagine or ()), horizon=args.horizon,
        steps_diffusion=args.steps_diffusion, fps=args.fps, overwrite=args.overwrite,
        progress=not (args.quiet or args.json),
    )
    summary = run_decode(cfg)
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    elif not args.quiet:
        print(format_summary(summary))
    return 0


def cmd_train_vae(args: argparse.Namespace) -> int:
    from wmgen.training.vae import TrainVAEConfig, train_vae

    cfg = TrainVAEConfig(data=args.data, out=args.out, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                         seed=args.seed, checkpoint_every=args.checkpoint_every, resume=args.resume,
                         progress=not args.quiet)
    s = train_vae(cfg)
    print(f"trained the VAE {s['steps']} steps ({s['steps_this_call']} now, {s['s_per_step']:.2f} s/step, {s['cpu_s_per_step']:.2f} CPU-s/step); "
          f"checkpoint {s['checkpoint']} (use it as --vae {args.out})")
    return 0


def cmd_train_decoder(args: argparse.Namespace) -> int:
    from wmgen.training.decoder_train import TrainDecoderConfig, train_decoder

    cfg = TrainDecoderConfig(
        checkpoint=args.checkpoint, data=args.data, out=args.out, decoder=args.decoder, vae=args.vae,
        steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
        checkpoint_every=args.checkpoint_every, decoder_config=_overrides(args.set), resume=args.resume,
        progress=not args.quiet,
    )
    s = train_decoder(cfg)
    print(f"trained the {args.decoder} decoder {s['steps']} steps ({s['steps_this_call']} now, "
          f"{s['s_per_step']:.2f} s/step, {s['cpu_s_per_step']:.2f} CPU-s/step); decoder folder {s['checkpoint']}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from wmgen.report import ReportConfig, build_report, json_path

    cfg = ReportConfig(
        checkpoint=args.checkpoint, out=args.out, decoder=args.decoder,
        decoder_checkpoint=args.decoder_checkpoint, scenarios=tuple(args.scenarios), seeds=args.seeds,
        steps=args.steps, data=args.data, data_drives=args.drives, results=tuple(args.results or ()),
        fresh_eval=not args.no_eval, eval_steps=args.eval_steps, workers=args.workers, warmup=args.warmup,
        horizon=args.horizon, real_steps=args.real_steps, fidelity=not args.no_fidelity,
        fidelity_drives=args.fidelity_drives, fidelity_plans=tuple(args.fidelity_plans),
        fidelity_horizons=tuple(args.fidelity_horizons), fidelity_clips=args.fidelity_clips,
        overwrite=args.overwrite, progress=not args.quiet,
    )
    report = build_report(cfg)
    print(f"wrote {args.out} and {json_path(args.out)}: {report['summary']['flags']} finding(s)")
    for f in report["summary"]["findings"]:
        print(f"  [{f['section']}] {f['text']}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from wmgen.demo import DemoConfig, run_demo

    run_demo(DemoConfig(out=args.out, tiny=args.tiny, serve=not args.no_serve, port=args.port,
                        progress=not args.quiet, checkpoints=args.checkpoints, workers=args.workers,
                        overwrite=args.overwrite))
    return 0


def _defaults(cls) -> dict:
    """A config dataclass's field defaults, so that CLI defaults are written once, in the config."""
    import dataclasses

    return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}


def cmd_fidelity(args: argparse.Namespace) -> int:
    from wmgen.fidelity.run import FidelityConfig, run_fidelity

    cfg = FidelityConfig(
        checkpoint=args.checkpoint, out=args.out, decoder=args.decoder, decoder_checkpoint=args.decoder_checkpoint,
        scenarios=tuple(args.scenarios), seeds=args.seeds, starts_per_drive=args.starts_per_drive,
        plans=tuple(args.plans) + tuple(args.plan), horizons=tuple(args.horizons), warmup=args.warmup,
        start_rule=args.starts, near_m=args.near_m, appearance=args.appearance,
        workers=args.workers, steps_diffusion=args.steps_diffusion, contact_m=args.contact_m, ttc_s=args.ttc_s,
        overwrite=args.overwrite, progress=not args.quiet,
    )
    result = run_fidelity(cfg)
    def f(x) -> str:
        return "  –  " if x is None else f"{x:.3f}"

    for label, preds in result["summary"]["all"]["horizons"].items():
        cells = "   ".join(f"{name} {f(p['iou']['vehicle'])} / {f(p['miou'])}" for name, p in preds.items())
        print(f"{label:>4} s  vehicle IoU / mIoU:  {cells}")
    print(f"wrote {args.out} and {args.out[:-5]}.md ({result['forks']} forks, {result['wall_s']:.0f} s, "
          f"{result['forks_per_s']:.2f} forks/s)")
    return 0


# (new cmd_* functions go above this line; edit this file only with small inserts)


# ----------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wmgen",
        description="Latent generative world model for driving (Popov et al. 2024) on highway-env.",
    )
    parser.add_argument("--version", action="version", version=f"wmgen {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    def add(name: str, fn: Callable[[argparse.Namespace], int], help: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help, description=help)
        p.set_defaults(func=fn)
        return p

    p = add("collect", cmd_collect, "Drive the privileged expert and record episode shards (HDF5) + manifest.")
    p.add_argument("--out", required=True, help="dataset directory to create (or finish with --resume)")
    p.add_argument("--preset", default="small", choices=sorted(SENSOR_PRESETS), help="sensor preset (default: small)")
    p.add_argument("--scenarios", type=_csv, default=["highway", "merge", "roundabout", "racetrack"],
                   help="comma-separated scenario names (see `wmgen scenarios`)")
    p.add_argument("--episodes", type=int, default=8, help="number of drives (default: 8)")
    p.add_argument("--steps", type=int, default=200, help="frames per drive at 10 Hz (default: 200)")
    p.add_argument("--workers", type=int, default=2, help="parallel worker processes (default: 2)")
    p.add_argument("--seed", type=int, default=0, help="global seed; each drive's seed derives from it")
    p.add_argument("--drives-per-shard", type=int, default=4, help="drives per HDF5 shard (default: 4)")
    p.add_argument("--appearances", type=_csv, default=None,
                   help="comma-separated appearance variants (default: the training set)")
    p.add_argument("--disturb", default="", metavar="SPEC",
                   help="steering disturbances in every drive, e.g. '30@50:3,-30@120:3' (angle@start:frames)")
    p.add_argument("--action-noise", type=_action_noise, default=(0.0, 0.0), metavar="STEER,ACCEL",
                   help="DART-style noise: σ of Gaussian noise added to the applied steering and acceleration "
                        "(action units, [-1, 1] range) on every undisturbed frame; labels stay the expert's "
                        "(default: 0,0)")
    p.add_argument("--shard-range", type=_shard_range, default=None, metavar="START:END",
                   help="collect only these shards of the plan (cluster fan-out); finish with --resume")
    p.add_argument("--resume", action="store_true", help="finish an interrupted collection in --out")
    p.add_argument("--rerun", default=None, metavar="FILE.rrd", help="also write a rerun recording of the drives")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --rerun file (the dataset itself is never replaced: see --resume)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")

    p = add("info", cmd_info, "Summarise and validate a dataset directory (exit 1 when invalid).")
    p.add_argument("dir", help="dataset directory written by `wmgen collect`")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--rerun", default=None, metavar="FILE.rrd", help="write a rerun recording of the drives")
    p.add_argument("--rerun-drives", type=int, default=8, help="drives to put in the recording (default: 8)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --rerun file")
    p.add_argument("--repair-manifest", action="store_true",
                   help="rebuild a lost or unreadable manifest.json from the shards' own metadata, then validate")

    p = add("train", cmd_train, "Train the world model (--mode wm) or the behaviour-cloning ablation (--mode bc).")
    p.add_argument("--data", required=True, help="dataset directory written by `wmgen collect`")
    p.add_argument("--out", required=True, help="run directory (checkpoints, metrics.jsonl)")
    p.add_argument("--preset", default="small", choices=list(TRAIN_PRESETS), help="model preset: tiny, small, paper, or tiny-bev/small-bev with the scene-grid state (default: small)")
    p.add_argument("--mode", default="wm", choices=["wm", "bc"], help="wm: world model + KL; bc: the ablation")
    p.add_argument("--steps", type=int, default=None, help="optimizer steps (default: the preset's)")
    p.add_argument("--batch-size", type=int, default=None, help="episodes per step per process (default: preset's)")
    p.add_argument("--lr", type=float, default=None, help="peak 1cycle learning rate (default: preset's)")
    p.add_argument("--window", type=int, default=12, help="frames per episode (default: 12)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=None, help="steps between checkpoints (default: preset's)")
    p.add_argument("--loader-workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1 ...")
    p.add_argument("--amp", action="store_true", help="bfloat16 autocast on CUDA")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a model config field (JSON value), e.g. --set switch_prob=0.3; repeatable")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--rerun", default=None, metavar="FILE.rrd", help="log reconstructions at each checkpoint")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = add("eval", cmd_eval, "Drive a checkpoint's policy (or the expert) closed-loop in highway-env and measure it.")
    p.add_argument("--checkpoint", default=None, help="run directory or step_* folder written by `wmgen train`")
    p.add_argument("--expert", action="store_true", help="evaluate the privileged expert instead")
    p.add_argument("--scenarios", type=_csv, default=["highway", "merge", "roundabout", "racetrack"])
    p.add_argument("--seeds", type=int, default=3, help="seed groups; metrics are mean ± std over them (default 3)")
    p.add_argument("--episodes", type=int, default=4, help="drives per scenario and seed group (default 4)")
    p.add_argument("--steps", type=int, default=300, help="frames per drive at 10 Hz (default 300 = 30 s)")
    p.add_argument("--appearance", default="train", help="train, heldout, or one appearance name")
    p.add_argument("--disturb", default="", metavar="SPEC", help="steering pushes, e.g. '30@100:3,-30@200:3'")
    p.add_argument("--workers", type=int, default=2, help="parallel drive processes (0 = in this process)")
    p.add_argument("--out", required=True, help="results.json to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing results file, videos and .rrd")
    p.add_argument("--video", default=None, metavar="DIR",
                   help="also write an mp4 of each recorded drive here: camera | BEV, wanted and applied action")
    p.add_argument("--rerun", default=None, metavar="FILE.rrd", help="also write a rerun recording of the recorded drives")
    p.add_argument("--record-drives", type=int, default=4, metavar="N",
                   help="drives recorded by --video/--rerun, round-robin over the scenarios (default 4)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = add("compare", cmd_compare, "Print results files side by side (a table like the paper's Table II).")
    p.add_argument("results", nargs="+",
                   help="results.json files written by `wmgen eval`; join files with + (a.json+b.json) to pool "
                        "evals of one model trained with several seeds: each drive averaged over them")
    p.add_argument("--names", default=None, help="comma-separated column names (default: from the agents)")
    p.add_argument("--paired", action="store_true",
                   help="also compare every file with the first drive by drive: mean difference, 95%% bootstrap "
                        "interval, drives better/level/worse")

    p = add("decoders", cmd_decoders, "List the registered decoders and whether their dependencies are installed.")
    p.add_argument("--json", action="store_true", help="machine-readable output")

    p = add("scenarios", cmd_scenarios, "List the driving scenarios, their routes and the appearance variants.")
    p.add_argument("--json", action="store_true", help="machine-readable output")

    p = add("view", cmd_view, "Steer an imagined episode in the browser (viser).")
    p.add_argument("--checkpoint", default="checkpoints/small-wm",
                   help="world-model run or step folder (default: checkpoints/small-wm)")
    p.add_argument("--decoder", default="stylegan",
                   help="decoder shown first (default: stylegan, the model's own)")
    p.add_argument("--decoder-checkpoint", default=None, metavar="DIR",
                   help="a decoder folder from `wmgen train-decoder` (e.g. diffusion) for --decoder")
    p.add_argument("--data", default=None,
                   help="dataset directory for recorded episodes (default: fresh drives only)")
    from wmgen.viewer.server import ViewConfig

    d = _defaults(ViewConfig)
    p.add_argument("--host", default=d["host"],
                   help=f"address to bind (default {d['host']}; any other address, e.g. 0.0.0.0 = reachable "
                        "from the network, needs the token printed in the URL)")
    p.add_argument("--port", type=int, default=d["port"], help=f"port (default {d['port']})")
    p.add_argument("--export-dir", default=d["export_dir"],
                   help=f"where exported videos and .rrd files go (default ./{d['export_dir']})")
    p.add_argument("--max-clients", type=int, default=d["max_clients"],
                   help=f"browser tabs served at once; more are told the viewer is full (default {d['max_clients']})")
    p.add_argument("--warmup", type=int, default=d["warmup"],
                   help=f"real frames the posterior sees before imagining (default {d['warmup']})")

    p = add("decode", cmd_decode, "Render real episodes beside decoded reconstructions and imagined rollouts "
                                  "(mp4, webm, png grids, summary.json with quality metrics).")
    p.add_argument("--checkpoint", default="checkpoints/small-wm", help="world-model run or step_* folder")
    p.add_argument("--decoder", default="stylegan", help="registered decoder name (see `wmgen decoders`)")
    p.add_argument("--decoder-checkpoint", default=None, metavar="DIR",
                   help="decoder folder from `wmgen train-decoder` (needed for post-hoc decoders)")
    p.add_argument("--data", default=None, metavar="DIR", help="dataset directory of recorded episodes")
    p.add_argument("--episodes", default=None, metavar="IDS", help="drive indices with --data: 0,2,5-7 or all")
    p.add_argument("--scenario", default=None, help="drive one fresh episode of this scenario instead")
    p.add_argument("--seed", type=int, default=0, help="seed of the fresh drive (default 0)")
    p.add_argument("--appearance", default=None, help="appearance of the fresh drive (default clear)")
    p.add_argument("--disturb", default="", metavar="SPEC", help="real pushes in the fresh drive, e.g. '30@20:3'")
    p.add_argument("--start", type=int, default=0, help="first real frame (default 0)")
    p.add_argument("--warmup", type=int, default=10, help="real frames before imagination (default 10)")
    p.add_argument("--frames", type=int, default=None,
                   help="reconstruction frames (default: to the end; 60 for a fresh drive)")
    p.add_argument("--imagine", action="append", metavar="SCRIPT",
                   help="imagine after the warm-up under an action script, e.g. 'policy', 'push:30@2-3', "
                        "'brake@0-5'; repeatable (docs/decode.md)")
    p.add_argument("--horizon", type=int, default=20, help="imagined steps (default 20)")
    p.add_argument("--steps-diffusion", type=int, default=None, metavar="N",
                   help="sampling steps for decoders that take them (diffusion)")
    p.add_argument("--fps", type=float, default=10.0, help="video frame rate (default 10 = real time)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier decode output in --out (its episode folders and summary.json)")
    p.add_argument("--json", action="store_true", help="print summary.json")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")

    p = add("train-vae", cmd_train_vae, "Train the diffusion decoder's RGB autoencoder (diffusers AutoencoderKL) on a dataset's camera frames.")
    p.add_argument("--data", required=True, help="dataset directory written by `wmgen collect`")
    p.add_argument("--out", required=True, help="run directory (step_* folders are diffusers AutoencoderKL folders)")
    p.add_argument("--steps", type=int, default=3000, help="optimizer steps (default: 3000)")
    p.add_argument("--batch-size", type=int, default=16, help="frames per step (default: 16)")
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (default: 1e-3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=250, help="steps between checkpoints (default: 250)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = add("train-decoder", cmd_train_decoder, "Train a decoder post hoc on the latent sequences of a frozen world model.")
    p.add_argument("--checkpoint", required=True, help="world-model run or step_* folder (kept frozen)")
    p.add_argument("--decoder", default="diffusion", help="registered decoder to train (default: diffusion; see `wmgen decoders`)")
    p.add_argument("--data", required=True, help="dataset directory written by `wmgen collect`")
    p.add_argument("--out", required=True, help="run directory; its step_* folders are decoder folders")
    p.add_argument("--vae", default=None, help="diffusion: a `wmgen train-vae` run or a local diffusers AutoencoderKL folder")
    p.add_argument("--steps", type=int, default=3000, help="optimizer steps (default: 3000)")
    p.add_argument("--batch-size", type=int, default=8, help="12-frame windows per step (default: 8)")
    p.add_argument("--lr", type=float, default=5e-4, help="peak learning rate (default: 5e-4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=250, help="steps between checkpoints (default: 250)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a decoder config field (JSON value), e.g. --set clip_frames=8; repeatable")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = add("report", cmd_report, "Write a self-contained HTML safety-inspection report (+ report.json) of a checkpoint.")
    p.add_argument("--checkpoint", required=True, help="run directory or step_* folder written by `wmgen train`")
    p.add_argument("--out", required=True, help="the .html file to write; report.json goes beside it")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier report (its .html, .json and fresh-eval .eval.json)")
    p.add_argument("--decoder", default="stylegan", help="registered decoder (default: the model's own stylegan)")
    p.add_argument("--decoder-checkpoint", default=None, help="folder of a post-hoc decoder (`wmgen train-decoder`)")
    p.add_argument("--scenarios", type=_csv, default=["highway", "roundabout"], help="scenarios of the fresh drives")
    p.add_argument("--seeds", type=int, default=2, help="fresh held-out drives per scenario (default 2)")
    p.add_argument("--steps", type=int, default=80, help="frames per fresh drive (default 80)")
    p.add_argument("--data", default=None, help="dataset directory: inspect its first --drives drives instead")
    p.add_argument("--drives", type=int, default=4, help="drives of --data to inspect (default 4)")
    p.add_argument("--results", nargs="+", default=None, metavar="RESULTS.json",
                   help="results files of `wmgen eval` for the closed-loop section (default: a fresh short eval)")
    p.add_argument("--no-eval", action="store_true", help="no fresh evaluation when --results is not given")
    p.add_argument("--eval-steps", type=int, default=150, help="frames per drive of the fresh evaluation")
    p.add_argument("--workers", type=int, default=0,
                   help="processes for the fresh evaluation and the fidelity run (0 = this one)")
    p.add_argument("--warmup", type=int, default=10, help="real frames before imagination starts (default 10)")
    p.add_argument("--horizon", type=int, default=30, help="imagined steps per counterfactual (default 30)")
    p.add_argument("--real-steps", type=int, default=60, help="frames of each real pushed drive (default 60)")
    from wmgen.report import ReportConfig

    d = _defaults(ReportConfig)
    p.add_argument("--no-fidelity", action="store_true",
                   help="skip the 'Is imagination faithful?' section (imagination against a fork of the simulator)")
    p.add_argument("--fidelity-drives", type=int, default=d["fidelity_drives"],
                   help=f"fresh drives per scenario for that section, one start each (default {d['fidelity_drives']})")
    p.add_argument("--fidelity-plans", type=_csv, default=list(d["fidelity_plans"]), metavar="NAMES",
                   help=f"its action plans (wmgen fidelity's; default {','.join(d['fidelity_plans'])})")
    p.add_argument("--fidelity-horizons", type=_floats, default=list(d["fidelity_horizons"]), metavar="SECONDS",
                   help=f"its scored horizons (default {','.join(f'{h:g}' for h in d['fidelity_horizons'])})")
    p.add_argument("--fidelity-clips", type=int, default=d["fidelity_clips"],
                   help=f"its worst forks shown as clips (default {d['fidelity_clips']})")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = add("demo", cmd_demo, "The main job: closed-loop drives, metrics table, counterfactual video, report, viewer.")
    p.add_argument("--out", default="out/demo", help="output directory (default out/demo)")
    p.add_argument("--tiny", action="store_true",
                   help="CI scale (~1 min): trains its own tiny checkpoints first (also env WMGEN_DEMO_TINY=1)")
    p.add_argument("--no-serve", action="store_true", help="stop after the report (do not start the viewer)")
    p.add_argument("--port", type=int, default=8080, help="viewer port on 127.0.0.1 (default 8080)")
    p.add_argument("--checkpoints", default=None, help="folder with small-wm/ and small-bc/ (default: the shipped)")
    p.add_argument("--workers", type=int, default=2, help="evaluation worker processes (default 2)")
    p.add_argument("--overwrite", action="store_true", help="rerun into the --out of an earlier demo")
    p.add_argument("--quiet", action="store_true", help="no stage headers or progress bars")

    from wmgen.fidelity.plans import PLANS
    from wmgen.fidelity.run import START_RULES, FidelityConfig

    d = _defaults(FidelityConfig)
    p = add("fidelity", cmd_fidelity, "Check imagination against the simulator: run action plans in the world model's "
                                      "prior and in a fork of the simulator, score the decoded frames against the "
                                      "simulated ones beside the frozen and ego-warp baselines, forecast collisions.")
    p.add_argument("--checkpoint", required=True, help="world-model run or step_* folder (mode wm: it needs a prior)")
    p.add_argument("--decoder", default=d["decoder"], help=f"registered decoder (default {d['decoder']}, the model's own)")
    p.add_argument("--decoder-checkpoint", default=None, metavar="DIR",
                   help="decoder folder from `wmgen train-decoder` for --decoder")
    p.add_argument("--scenarios", type=_csv, default=list(d["scenarios"]),
                   help=f"comma-separated scenarios of the fresh drives (default {','.join(d['scenarios'])})")
    p.add_argument("--seeds", type=int, default=d["seeds"], help=f"fresh drives per scenario (default {d['seeds']})")
    p.add_argument("--starts-per-drive", type=int, default=d["starts_per_drive"],
                   help=f"fork points per drive (default {d['starts_per_drive']})")
    p.add_argument("--plans", type=_csv, default=list(d["plans"]), metavar="NAMES",
                   help=f"comma-separated named plans: {', '.join(PLANS)} (default all; docs/fidelity.md)")
    p.add_argument("--plan", action="append", default=[], metavar="NAME=SCRIPT",
                   help="a plan of your own: an action script of `wmgen decode --imagine` whose step 0 is the "
                        "fork's frame, e.g. 'swerve=hold:10' or 'dodge=push:20@0-4;brake@5-'; repeatable")
    p.add_argument("--horizons", type=_floats, default=list(d["horizons"]),
                   metavar="SECONDS", help=f"scored horizons in seconds (default {','.join(f'{h:g}' for h in d['horizons'])})")
    p.add_argument("--warmup", type=int, default=d["warmup"],
                   help=f"real frames the posterior observes before each fork (default {d['warmup']})")
    p.add_argument("--starts", default=d["start_rule"], choices=START_RULES,
                   help="spaced: every K frames from the warm-up on (K = the longest horizon); near: the first "
                        "frames with a vehicle beside or ahead within --near-m (default spaced)")
    p.add_argument("--near-m", type=float, default=d["near_m"],
                   help=f"distance of the near start rule [m] (default {d['near_m']:g})")
    p.add_argument("--appearance", default=d["appearance"], help="train | heldout | an appearance name (default train)")
    p.add_argument("--workers", type=int, default=d["workers"], help=f"processes (0 = this one; default {d['workers']})")
    p.add_argument("--steps-diffusion", type=int, default=None, metavar="N",
                   help="sampling steps for decoders that take them (diffusion)")
    p.add_argument("--contact-m", type=float, default=d["contact_m"],
                   help=f"collision reading: a vehicle this close to the ego's box [m] (default {d['contact_m']:g})")
    p.add_argument("--ttc-s", type=float, default=d["ttc_s"],
                   help=f"collision reading: time to collision ahead under this [s] (default {d['ttc_s']:g})")
    p.add_argument("--out", required=True, metavar="X.json", help="results file; the markdown table goes beside it (X.md)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing results file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    # (new subcommands go above this line, one `p = add(...)` block each)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (UserError, WmgenError, ValueError, FileNotFoundError, FileExistsError) as e:
        if os.environ.get("WMGEN_DEBUG"):
            raise
        print(f"wmgen {args.command}: error: {e}", file=sys.stderr)
        return getattr(e, "exit_code", 2)  # 2: the arguments; 1: damaged data (CorruptDataError, ...)
    except OSError as e:  # the disk, permissions, a damaged file h5py or torch could not read
        if os.environ.get("WMGEN_DEBUG"):
            raise
        print(f"wmgen {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"wmgen {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
