"""The ``wmgen`` command line: thin dispatch to library functions.

Every subcommand parses its arguments into the library's own config object and
calls one function, the same function the tests call. Each option's default is that
config dataclass's field default (``_defaults``), and the options named like its
fields fill it (``_config``). Library modules are imported inside the functions
that use them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence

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


def _defaults(cls, **cli) -> dict:
    """The field defaults of config dataclass ``cls`` (``default_factory`` ones built): the parser
    reads its defaults here and writes none of its own. ``cli`` holds the few that the command
    line sets otherwise, each explained at its field."""
    import dataclasses

    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    unknown = sorted(set(cli) - set(out))
    if unknown:
        raise TypeError(f"{cls.__name__} has no defaulted field(s) {', '.join(unknown)}")
    return {**out, **cli}


def _show(value) -> str:
    """A default as --help writes it: lists comma-separated, floats short."""
    if isinstance(value, (list, tuple)):
        return ",".join(_show(v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def _config(cls, args: argparse.Namespace, **given):
    """``cls`` built from the parsed options named like its fields (lists as tuples), then ``given``."""
    import dataclasses

    names = {f.name for f in dataclasses.fields(cls)}
    parsed = {k: tuple(v) if isinstance(v, list) else v for k, v in vars(args).items() if k in names}
    return cls(**{**parsed, **given})


# ----------------------------------------------------------------------------- commands


def cmd_collect(args: argparse.Namespace) -> int:
    from wmgen.data.collect import CollectConfig, collect
    from wmgen.fileio import check_output

    if args.rerun:
        check_output(args.rerun, args.overwrite)
    collect(_config(CollectConfig, args, disturbances=args.disturb), progress=not args.quiet)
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

    summary = train(_config(TrainConfig, args, model_overrides=_overrides(args.set), progress=not args.quiet))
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
    cfg = _config(EvalConfig, args, checkpoint=None if args.expert else args.checkpoint, video_dir=args.video,
                  progress=not args.quiet)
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

    cfg = _config(ViewConfig, args, decoder_checkpoints=tuple(args.decoder_checkpoints or ()))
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

    if args.data is not None and args.episodes is None and args.bundle is None:
        raise UserError("--data needs --episodes IDS (e.g. 0,2,5-7 or all)")
    cfg = _config(DecodeConfig, args, episodes=parse_episode_ids(args.episodes) if args.episodes else (),
                  imagine=tuple(args.imagine or ()), progress=not (args.quiet or args.json))
    summary = run_decode(cfg)
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    elif not args.quiet:
        print(format_summary(summary))
    return 0


def cmd_train_vae(args: argparse.Namespace) -> int:
    from wmgen.training.vae import TrainVAEConfig, train_vae

    s = train_vae(_config(TrainVAEConfig, args, progress=not args.quiet))
    print(f"trained the VAE {s['steps']} steps ({s['steps_this_call']} now, {s['s_per_step']:.2f} s/step, {s['cpu_s_per_step']:.2f} CPU-s/step); "
          f"checkpoint {s['checkpoint']} (use it as --vae {args.out})")
    return 0


def cmd_train_decoder(args: argparse.Namespace) -> int:
    from wmgen.training.decoder_train import TrainDecoderConfig, train_decoder

    s = train_decoder(_config(TrainDecoderConfig, args, decoder_config=_overrides(args.set), progress=not args.quiet))
    print(f"trained the {args.decoder} decoder {s['steps']} steps ({s['steps_this_call']} now, "
          f"{s['s_per_step']:.2f} s/step, {s['cpu_s_per_step']:.2f} CPU-s/step); decoder folder {s['checkpoint']}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from wmgen.report import ReportConfig, build_report, json_path
    from wmgen.studio.decode import DecoderChoice

    cfg = _config(ReportConfig, args, data_drives=args.drives, results=tuple(args.results or ()),
                  fresh_eval=not args.no_eval, fidelity=not args.no_fidelity, progress=not args.quiet)
    report = build_report(cfg)
    print(DecoderChoice.from_dict(report["decoder_choice"]).describe())
    print(f"wrote {args.out} and {json_path(args.out)}: {report['summary']['flags']} finding(s)")
    for f in report["summary"]["findings"]:
        print(f"  [{f['section']}] {f['text']}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from wmgen.demo import DemoConfig, run_demo

    run_demo(_config(DemoConfig, args, serve=not args.no_serve, progress=not args.quiet))
    return 0


def cmd_fidelity(args: argparse.Namespace) -> int:
    from wmgen.fidelity.run import FidelityConfig, run_fidelity

    cfg = _config(FidelityConfig, args, plans=tuple(args.plans) + tuple(args.plan), start_rule=args.starts,
                  progress=not args.quiet)
    result = run_fidelity(cfg)
    def f(x) -> str:
        return "  –  " if x is None else f"{x:.3f}"

    for label, preds in result["summary"]["all"]["horizons"].items():
        cells = "   ".join(f"{name} {f(p['iou']['vehicle'])} / {f(p['miou'])}" for name, p in preds.items())
        print(f"{label:>4} s  vehicle IoU / mIoU:  {cells}")
    print(f"wrote {args.out} and {args.out[:-5]}.md ({result['forks']} forks, {result['wall_s']:.0f} s, "
          f"{result['forks_per_s']:.2f} forks/s)")
    return 0


# (new cmd_* functions go above this line, each with its _add_* parser below)


# ----------------------------------------------------------------------------- parser
# One _add_* per command. Each reads its defaults from the command's config dataclass
# (_defaults), so that --help shows the value the library uses.


def _command(sub, name: str, fn: Callable[[argparse.Namespace], int], help: str) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=help, description=help)
    p.set_defaults(func=fn)
    return p


def _add_collect(sub) -> None:
    from wmgen.data.collect import CollectConfig

    d = _defaults(CollectConfig, preset="small")  # the shipped checkpoints' sensors (see CollectConfig.preset)
    p = _command(sub, "collect", cmd_collect, "Drive the privileged expert and record episode shards (HDF5) + manifest.")
    p.add_argument("--out", required=True, help="dataset directory to create (or finish with --resume)")
    p.add_argument("--preset", default=d["preset"], choices=sorted(SENSOR_PRESETS),
                   help=f"sensor preset (default {d['preset']})")
    p.add_argument("--scenarios", type=_csv, default=list(d["scenarios"]),
                   help=f"comma-separated scenario names (see `wmgen scenarios`; default {_show(d['scenarios'])})")
    p.add_argument("--episodes", type=int, default=d["episodes"], help=f"number of drives (default {d['episodes']})")
    p.add_argument("--steps", type=int, default=d["steps"], help=f"frames per drive at 10 Hz (default {d['steps']})")
    p.add_argument("--workers", type=int, default=d["workers"],
                   help=f"parallel worker processes (0 = this one; default {d['workers']})")
    p.add_argument("--seed", type=int, default=d["seed"],
                   help=f"global seed; each drive's seed derives from it (default {d['seed']})")
    p.add_argument("--drives-per-shard", type=int, default=d["drives_per_shard"],
                   help=f"drives per HDF5 shard (default {d['drives_per_shard']})")
    p.add_argument("--appearances", type=_csv, default=d["appearances"],
                   help="comma-separated appearance variants (default: the training set)")
    p.add_argument("--disturb", default=d["disturbances"], metavar="SPEC",
                   help="steering disturbances in every drive, e.g. '30@50:3,-30@120:3' (angle@start:frames)")
    p.add_argument("--action-noise", type=_action_noise, default=d["action_noise"], metavar="STEER,ACCEL",
                   help="DART-style noise: σ of Gaussian noise added to the applied steering and acceleration "
                        "(action units, [-1, 1] range) on every undisturbed frame; labels stay the expert's "
                        f"(default {_show(d['action_noise'])})")
    p.add_argument("--range-m", type=float, default=d["range_m"], metavar="M",
                   help="the range scan's reach in metres (default: the preset's; recorded in the manifest)")
    p.add_argument("--shard-range", type=_shard_range, default=d["shard_range"], metavar="START:END",
                   help="collect only these shards of the plan (cluster fan-out); finish with --resume")
    p.add_argument("--resume", action="store_true", help="finish an interrupted collection in --out")
    p.add_argument("--rerun", default=None, metavar="FILE.rrd", help="also write a rerun recording of the drives")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --rerun file (the dataset itself is never replaced: see --resume)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")


def _add_info(sub) -> None:
    p = _command(sub, "info", cmd_info, "Summarise and validate a dataset directory (exit 1 when invalid).")
    p.add_argument("dir", help="dataset directory written by `wmgen collect`")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--rerun", default=None, metavar="FILE.rrd", help="write a rerun recording of the drives")
    p.add_argument("--rerun-drives", type=int, default=8, help="drives to put in the recording (default 8)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --rerun file")
    p.add_argument("--repair-manifest", action="store_true",
                   help="rebuild a lost or unreadable manifest.json from the shards' own metadata, then validate")


def _add_train(sub) -> None:
    from wmgen.training.config import POLICY_STAGE, TrainConfig

    d = _defaults(TrainConfig)
    p = _command(sub, "train", cmd_train, "Train the world model (--mode wm) or the behaviour-cloning ablation (--mode bc).")
    p.add_argument("--data", required=True, help="dataset directory written by `wmgen collect`")
    p.add_argument("--out", required=True, help="run directory (checkpoints, metrics.jsonl)")
    p.add_argument("--preset", default=d["preset"], choices=list(TRAIN_PRESETS),
                   help="model preset: tiny, small, paper, or tiny-bev/small-bev with the scene-grid state "
                        f"(default {d['preset']})")
    p.add_argument("--mode", default=d["mode"], choices=["wm", "bc"],
                   help=f"wm: world model + KL; bc: the ablation (default {d['mode']})")
    p.add_argument("--steps", type=int, default=d["steps"], help="optimizer steps (default: the preset's)")
    p.add_argument("--batch-size", type=int, default=d["batch_size"],
                   help="episodes per step per process (default: the preset's)")
    p.add_argument("--lr", type=float, default=d["lr"], help="peak 1cycle learning rate (default: the preset's)")
    p.add_argument("--window", type=int, default=d["window"],
                   help="frames per episode (default 12; the policy stage: 24)")
    p.add_argument("--seed", type=int, default=d["seed"], help=f"random seed (default {d['seed']})")
    p.add_argument("--checkpoint-every", type=int, default=d["checkpoint_every"],
                   help="steps between checkpoints (default: the preset's)")
    p.add_argument("--stage", default=d["stage"], choices=["joint", "policy"],
                   help="joint: the whole model; policy: only the policy, on the frozen model of --init "
                        f"(its own defaults: {POLICY_STAGE['steps']} steps of {POLICY_STAGE['batch_size']} "
                        f"episodes of {POLICY_STAGE['window']} frames at lr {POLICY_STAGE['lr']}) (default {d['stage']})")
    p.add_argument("--init", default=d["init"], metavar="RUN",
                   help="the policy stage's trained model: a run, step or save_pretrained folder")
    p.add_argument("--keep-policy", dest="fresh_policy", action="store_false",
                   help="the policy stage continues the policy of --init instead of a new one")
    p.add_argument("--loader-workers", type=int, default=d["loader_workers"],
                   help=f"DataLoader worker processes (default {d['loader_workers']})")
    p.add_argument("--device", default=d["device"], help=f"auto, cpu, cuda, cuda:1 ... (default {d['device']})")
    p.add_argument("--amp", action="store_true", help="bfloat16 autocast on CUDA")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a model config field (JSON value), e.g. --set switch_prob=0.3; repeatable")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--rerun", default=d["rerun"], metavar="FILE.rrd", help="log reconstructions at each checkpoint")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_eval(sub) -> None:
    from wmgen.eval.runner import EvalConfig

    d = _defaults(EvalConfig)
    p = _command(sub, "eval", cmd_eval, "Drive a checkpoint's policy (or the expert) closed-loop in highway-env and measure it.")
    p.add_argument("--checkpoint", default=None, help="run directory or step_* folder written by `wmgen train`")
    p.add_argument("--expert", action="store_true", help="evaluate the privileged expert instead")
    p.add_argument("--scenarios", type=_csv, default=list(d["scenarios"]),
                   help=f"comma-separated scenario names (default {_show(d['scenarios'])})")
    p.add_argument("--seeds", type=int, default=d["seeds"],
                   help=f"seed groups; metrics are mean ± std over them (default {d['seeds']})")
    p.add_argument("--episodes", type=int, default=d["episodes"],
                   help=f"drives per scenario and seed group (default {d['episodes']})")
    p.add_argument("--steps", type=int, default=d["steps"],
                   help=f"frames per drive at 10 Hz (default {d['steps']} = {d['steps'] / 10:g} s)")
    p.add_argument("--appearance", default=d["appearance"],
                   help=f"train, heldout, or one appearance name (default {d['appearance']})")
    p.add_argument("--disturb", default=d["disturb"], metavar="SPEC", help="steering pushes, e.g. '30@100:3,-30@200:3'")
    p.add_argument("--workers", type=int, default=d["workers"],
                   help=f"parallel drive processes (0 = in this process; default {d['workers']})")
    p.add_argument("--out", required=True, help="results.json to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing results file, videos and .rrd")
    p.add_argument("--video", default=d["video_dir"], metavar="DIR",
                   help="also write an mp4 of each recorded drive here: camera | BEV, wanted and applied action")
    p.add_argument("--rerun", default=d["rerun"], metavar="FILE.rrd",
                   help="also write a rerun recording of the recorded drives")
    p.add_argument("--record-drives", type=int, default=d["record_drives"], metavar="N",
                   help=f"drives recorded by --video/--rerun, round-robin over the scenarios (default {d['record_drives']})")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_compare(sub) -> None:
    p = _command(sub, "compare", cmd_compare, "Print results files side by side (a table like the paper's Table II).")
    p.add_argument("results", nargs="+",
                   help="results.json files written by `wmgen eval`; join files with + (a.json+b.json) to pool "
                        "evals of one model trained with several seeds: each drive averaged over them")
    p.add_argument("--names", default=None, help="comma-separated column names (default: from the agents)")
    p.add_argument("--paired", action="store_true",
                   help="also compare every file with the first drive by drive: mean difference, 95%% bootstrap "
                        "interval, drives better/level/worse")


def _add_decoders(sub) -> None:
    p = _command(sub, "decoders", cmd_decoders, "List the registered decoders and whether their dependencies are installed.")
    p.add_argument("--json", action="store_true", help="machine-readable output")


def _add_scenarios(sub) -> None:
    p = _command(sub, "scenarios", cmd_scenarios, "List the driving scenarios, their routes and the appearance variants.")
    p.add_argument("--json", action="store_true", help="machine-readable output")


def _add_view(sub) -> None:
    from wmgen.viewer.server import ViewConfig

    d = _defaults(ViewConfig)
    p = _command(sub, "view", cmd_view, "Steer an imagined episode in the browser (viser).")
    p.add_argument("--checkpoint", default=d["checkpoint"],
                   help=f"world-model run or step folder (default {d['checkpoint']})")
    p.add_argument("--decoder", default=d["decoder"],
                   help="decoder shown first: 'joint' (trained with the model) or a decoder name (default: the "
                        "first given or shipped decoder, else the joint one)")
    p.add_argument("--decoder-checkpoint", action="append", dest="decoder_checkpoints", metavar="DIR",
                   help="a decoder folder from `wmgen train-decoder`; repeatable, each joins the decoder menu "
                        "beside the joint decoder and the ones shipped for the checkpoint")
    p.add_argument("--data", default=d["data"], help="dataset directory for recorded episodes (default: fresh drives only)")
    p.add_argument("--host", default=d["host"],
                   help=f"address to bind (default {d['host']}; any other address, e.g. 0.0.0.0 = reachable "
                        "from the network, needs the token printed in the URL)")
    p.add_argument("--port", type=int, default=d["port"], help=f"port (default {d['port']})")
    p.add_argument("--export-dir", default=d["export_dir"],
                   help=f"where exported videos and .rrd files go (default {d['export_dir']})")
    p.add_argument("--max-clients", type=int, default=d["max_clients"],
                   help=f"browser tabs served at once; more are told the viewer is full (default {d['max_clients']})")
    p.add_argument("--warmup", type=int, default=d["warmup"],
                   help=f"real frames the posterior sees before imagining (default {d['warmup']})")


def _add_decode(sub) -> None:
    from wmgen.studio.decode import DEFAULT_CHECKPOINT, JOINT, DecodeConfig

    d = _defaults(DecodeConfig)
    p = _command(sub, "decode", cmd_decode, "Render real episodes beside decoded reconstructions and imagined rollouts "
                                            "(mp4, webm, png grids, summary.json with quality metrics).")
    p.add_argument("--checkpoint", default=d["checkpoint"],
                   help=f"world-model run or step_* folder (default: the bundle's with --bundle, else {DEFAULT_CHECKPOINT})")
    p.add_argument("--decoder", default=d["decoder"], metavar="NAME",
                   help=f"{JOINT} (the decoder trained with the world model) or a registered decoder (`wmgen decoders`): "
                        "the first folder of it shipped for the checkpoint (default: the first decoder shipped for the "
                        f"checkpoint, listed in its decoders.json or beside it, else {JOINT})")
    p.add_argument("--decoder-checkpoint", default=d["decoder_checkpoint"], metavar="DIR",
                   help="a decoder folder of your own from `wmgen train-decoder`")
    p.add_argument("--bundle", default=d["bundle"], metavar="FILE",
                   help="replay an episode bundle that `wmgen view` wrote beside an export (X.webm.bundle.json): its "
                        "episode, warm-up and logged actions, decoded again and checked against the export's frames")
    p.add_argument("--data", default=d["data"], metavar="DIR",
                   help="dataset directory of recorded episodes (with --bundle: where the bundle's dataset is now)")
    p.add_argument("--episodes", default=None, metavar="IDS", help="drive indices with --data: 0,2,5-7 or all")
    p.add_argument("--scenario", default=d["scenario"], help="drive one fresh episode of this scenario instead")
    p.add_argument("--seed", type=int, default=d["seed"], help=f"seed of the fresh drive (default {d['seed']})")
    p.add_argument("--appearance", default=d["appearance"], help="appearance of the fresh drive (default clear)")
    p.add_argument("--disturb", default=d["disturb"], metavar="SPEC", help="real pushes in the fresh drive, e.g. '30@20:3'")
    p.add_argument("--start", type=int, default=d["start"], help=f"first real frame (default {d['start']})")
    p.add_argument("--warmup", type=int, default=d["warmup"],
                   help=f"real frames before imagination (default {d['warmup']})")
    p.add_argument("--frames", type=int, default=d["frames"],
                   help="reconstruction frames (default: to the end; 60 for a fresh drive)")
    p.add_argument("--imagine", action="append", metavar="SCRIPT",
                   help="imagine after the warm-up under an action script, e.g. 'policy', 'push:30@2-3', "
                        "'brake@0-5'; repeatable (docs/decode.md)")
    p.add_argument("--horizon", type=int, default=d["horizon"], help=f"imagined steps (default {d['horizon']})")
    p.add_argument("--steps-diffusion", type=int, default=d["steps_diffusion"], metavar="N",
                   help="sampling steps for decoders that take them (diffusion)")
    p.add_argument("--fps", type=float, default=d["fps"], help=f"video frame rate (default {_show(d['fps'])} = real time)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier decode output in --out (its episode folders and summary.json)")
    p.add_argument("--json", action="store_true", help="print summary.json")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")


def _add_train_vae(sub) -> None:
    from wmgen.training.vae import TrainVAEConfig

    d = _defaults(TrainVAEConfig)
    p = _command(sub, "train-vae", cmd_train_vae,
                 "Train the diffusion decoder's RGB autoencoder (diffusers AutoencoderKL) on a dataset's camera frames.")
    p.add_argument("--data", required=True, help="dataset directory written by `wmgen collect`")
    p.add_argument("--out", required=True, help="run directory (step_* folders are diffusers AutoencoderKL folders)")
    p.add_argument("--steps", type=int, default=d["steps"], help=f"optimizer steps (default {d['steps']})")
    p.add_argument("--batch-size", type=int, default=d["batch_size"], help=f"frames per step (default {d['batch_size']})")
    p.add_argument("--lr", type=float, default=d["lr"], help=f"peak learning rate (default {_show(d['lr'])})")
    p.add_argument("--seed", type=int, default=d["seed"], help=f"random seed (default {d['seed']})")
    p.add_argument("--checkpoint-every", type=int, default=d["checkpoint_every"],
                   help=f"steps between checkpoints (default {d['checkpoint_every']})")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_train_decoder(sub) -> None:
    from wmgen.training.decoder_train import TrainDecoderConfig

    d = _defaults(TrainDecoderConfig)
    p = _command(sub, "train-decoder", cmd_train_decoder,
                 "Train a decoder post hoc on the latent sequences of a frozen world model.")
    p.add_argument("--checkpoint", required=True, help="world-model run or step_* folder (kept frozen)")
    p.add_argument("--decoder", default=d["decoder"],
                   help=f"registered decoder to train (default {d['decoder']}; see `wmgen decoders`)")
    p.add_argument("--data", required=True, help="dataset directory written by `wmgen collect`")
    p.add_argument("--out", required=True, help="run directory; its step_* folders are decoder folders")
    p.add_argument("--vae", default=d["vae"],
                   help="diffusion: a `wmgen train-vae` run or a local diffusers AutoencoderKL folder")
    p.add_argument("--steps", type=int, default=d["steps"], help=f"optimizer steps (default {d['steps']})")
    p.add_argument("--batch-size", type=int, default=d["batch_size"],
                   help=f"{d['window']}-frame windows per step (default {d['batch_size']})")
    p.add_argument("--lr", type=float, default=d["lr"], help=f"peak learning rate (default {_show(d['lr'])})")
    p.add_argument("--seed", type=int, default=d["seed"], help=f"random seed (default {d['seed']})")
    p.add_argument("--checkpoint-every", type=int, default=d["checkpoint_every"],
                   help=f"steps between checkpoints (default {d['checkpoint_every']})")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a decoder config field (JSON value), e.g. --set clip_frames=8; repeatable")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_report(sub) -> None:
    from wmgen.report import ReportConfig
    from wmgen.studio.decode import JOINT

    d = _defaults(ReportConfig)
    p = _command(sub, "report", cmd_report,
                 "Write a self-contained HTML safety-inspection report (+ report.json) of a checkpoint.")
    p.add_argument("--checkpoint", default=None,
                   help="run directory or step_* folder written by `wmgen train` (needed unless --bundle names one)")
    p.add_argument("--out", required=True, help="the .html file to write; report.json goes beside it")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier report (its .html, .json and fresh-eval .eval.json)")
    p.add_argument("--decoder", default=d["decoder"], metavar="NAME",
                   help=f"{JOINT} (the decoder trained with the world model) or a registered decoder: the first folder "
                        "of it shipped for the checkpoint (default: the first decoder shipped for the checkpoint, "
                        f"else {JOINT})")
    p.add_argument("--decoder-checkpoint", default=d["decoder_checkpoint"],
                   help="folder of a post-hoc decoder of your own (`wmgen train-decoder`)")
    p.add_argument("--bundle", default=d["bundle"], metavar="FILE",
                   help="report on an episode bundle of `wmgen view` instead: its episode replayed, real beside decoded "
                        "frames and the action log (and provenance; the other sections are left out)")
    p.add_argument("--scenarios", type=_csv, default=list(d["scenarios"]),
                   help=f"scenarios of the fresh drives (default {_show(d['scenarios'])})")
    p.add_argument("--seeds", type=int, default=d["seeds"], help=f"fresh held-out drives per scenario (default {d['seeds']})")
    p.add_argument("--steps", type=int, default=d["steps"], help=f"frames per fresh drive (default {d['steps']})")
    p.add_argument("--data", default=d["data"], help="dataset directory: inspect its first --drives drives instead")
    p.add_argument("--drives", type=int, default=d["data_drives"], help=f"drives of --data to inspect (default {d['data_drives']})")
    p.add_argument("--results", nargs="+", default=None, metavar="RESULTS.json",
                   help="results files of `wmgen eval` for the closed-loop section (default: a fresh short eval)")
    p.add_argument("--no-eval", action="store_true", help="no fresh evaluation when --results is not given")
    p.add_argument("--eval-steps", type=int, default=d["eval_steps"],
                   help=f"frames per drive of the fresh evaluation (default {d['eval_steps']})")
    p.add_argument("--workers", type=int, default=d["workers"],
                   help=f"processes for the fresh evaluation and the fidelity run (0 = this one; default {d['workers']})")
    p.add_argument("--warmup", type=int, default=d["warmup"],
                   help=f"real frames before imagination starts (default {d['warmup']})")
    p.add_argument("--horizon", type=int, default=d["horizon"],
                   help=f"imagined steps per counterfactual (default {d['horizon']})")
    p.add_argument("--real-steps", type=int, default=d["real_steps"],
                   help=f"frames of each real pushed drive (default {d['real_steps']})")
    p.add_argument("--no-fidelity", action="store_true",
                   help="skip the 'Is imagination faithful?' section (imagination against a fork of the simulator)")
    p.add_argument("--fidelity-drives", type=int, default=d["fidelity_drives"],
                   help=f"fresh drives per scenario for that section, one start each (default {d['fidelity_drives']})")
    p.add_argument("--fidelity-plans", type=_csv, default=list(d["fidelity_plans"]), metavar="NAMES",
                   help=f"its action plans (wmgen fidelity's; default {_show(d['fidelity_plans'])})")
    p.add_argument("--fidelity-horizons", type=_floats, default=list(d["fidelity_horizons"]), metavar="SECONDS",
                   help=f"its scored horizons (default {_show(d['fidelity_horizons'])})")
    p.add_argument("--fidelity-clips", type=int, default=d["fidelity_clips"],
                   help=f"its worst forks shown as clips (default {d['fidelity_clips']})")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_demo(sub) -> None:
    from wmgen.demo import PAIRS, DemoConfig
    from wmgen.studio.decode import JOINT

    d = _defaults(DemoConfig)
    p = _command(sub, "demo", cmd_demo,
                 "The main job: closed-loop drives, metrics table, counterfactual video, report, viewer.")
    p.add_argument("--out", default=d["out"], help=f"output directory (default {d['out']})")
    p.add_argument("--tiny", action="store_true",
                   help="CI scale (~1 min): trains its own tiny checkpoints first (also env WMGEN_DEMO_TINY=1)")
    p.add_argument("--no-serve", action="store_true", help="stop after the report (do not start the viewer)")
    p.add_argument("--port", type=int, default=d["port"], help=f"viewer port on 127.0.0.1 (default {d['port']})")
    p.add_argument("--pair", default=d["pair"], choices=list(PAIRS),
                   help="the shipped pair to run: small-bev (the scene-grid state) or small (the paper's vector "
                        f"state) (default {d['pair']})")
    p.add_argument("--checkpoints", default=d["checkpoints"],
                   help="folder with PAIR-wm/ and PAIR-bc/ (default: the shipped)")
    p.add_argument("--workers", type=int, default=d["workers"], help=f"evaluation worker processes (default {d['workers']})")
    p.add_argument("--decoder", default=d["decoder"], metavar="NAME",
                   help=f"decoder of the videos, report and viewer: {JOINT} or a registered name (default: the first "
                        f"decoder shipped for the world model, else {JOINT}; as `wmgen decode`)")
    p.add_argument("--decoder-checkpoint", default=d["decoder_checkpoint"], metavar="DIR",
                   help="a decoder folder of your own from `wmgen train-decoder`")
    p.add_argument("--overwrite", action="store_true", help="rerun into the --out of an earlier demo")
    p.add_argument("--quiet", action="store_true", help="no stage headers or progress bars")


def _add_fidelity(sub) -> None:
    from wmgen.fidelity.run import START_RULES, FidelityConfig

    d = _defaults(FidelityConfig)
    p = _command(sub, "fidelity", cmd_fidelity,
                 "Check imagination against the simulator: run action plans in the world model's "
                 "prior and in a fork of the simulator, score the decoded frames against the "
                 "simulated ones beside the frozen and ego-warp baselines, forecast collisions.")
    p.add_argument("--checkpoint", required=True, help="world-model run or step_* folder (mode wm: it needs a prior)")
    p.add_argument("--decoder", default=d["decoder"], metavar="NAME",
                   help="joint (the decoder trained with the world model) or a registered decoder (default: the "
                        "first decoder shipped for the checkpoint, else the joint one)")
    p.add_argument("--decoder-checkpoint", default=d["decoder_checkpoint"], metavar="DIR",
                   help="decoder folder from `wmgen train-decoder` for --decoder")
    p.add_argument("--scenarios", type=_csv, default=list(d["scenarios"]),
                   help=f"comma-separated scenarios of the fresh drives (default {_show(d['scenarios'])})")
    p.add_argument("--seeds", type=int, default=d["seeds"], help=f"fresh drives per scenario (default {d['seeds']})")
    p.add_argument("--starts-per-drive", type=int, default=d["starts_per_drive"],
                   help=f"fork points per drive (default {d['starts_per_drive']})")
    p.add_argument("--plans", type=_csv, default=list(d["plans"]), metavar="NAMES",
                   help=f"comma-separated named plans (default {_show(d['plans'])}; docs/fidelity.md)")
    p.add_argument("--plan", action="append", default=[], metavar="NAME=SCRIPT",
                   help="a plan of your own: an action script of `wmgen decode --imagine` whose step 0 is the "
                        "fork's frame, e.g. 'swerve=hold:10' or 'dodge=push:20@0-4;brake@5-'; repeatable")
    p.add_argument("--horizons", type=_floats, default=list(d["horizons"]), metavar="SECONDS",
                   help=f"scored horizons in seconds (default {_show(d['horizons'])})")
    p.add_argument("--warmup", type=int, default=d["warmup"],
                   help=f"real frames the posterior observes before each fork (default {d['warmup']})")
    p.add_argument("--starts", default=d["start_rule"], choices=START_RULES,
                   help="spaced: every K frames from the warm-up on (K = the longest horizon); near: the first "
                        f"frames with a vehicle beside or ahead within --near-m (default {d['start_rule']})")
    p.add_argument("--near-m", type=float, default=d["near_m"],
                   help=f"distance of the near start rule [m] (default {_show(d['near_m'])})")
    p.add_argument("--appearance", default=d["appearance"],
                   help=f"train | heldout | an appearance name (default {d['appearance']})")
    p.add_argument("--workers", type=int, default=d["workers"], help=f"processes (0 = this one; default {d['workers']})")
    p.add_argument("--steps-diffusion", type=int, default=d["steps_diffusion"], metavar="N",
                   help="sampling steps for decoders that take them (diffusion)")
    p.add_argument("--contact-m", type=float, default=d["contact_m"],
                   help=f"collision reading: a vehicle this close to the ego's box [m] (default {_show(d['contact_m'])})")
    p.add_argument("--ttc-s", type=float, default=d["ttc_s"],
                   help=f"collision reading: time to collision ahead under this [s] (default {_show(d['ttc_s'])})")
    p.add_argument("--out", required=True, metavar="X.json", help="results file; the markdown table goes beside it (X.md)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing results file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wmgen",
        description="Latent generative world model for driving (Popov et al. 2024) on highway-env.",
    )
    parser.add_argument("--version", action="version", version=f"wmgen {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in (_add_collect, _add_info, _add_train, _add_eval, _add_compare, _add_decoders, _add_scenarios,
                _add_view, _add_decode, _add_train_vae, _add_train_decoder, _add_report, _add_demo, _add_fidelity):
        add(sub)  # a new command: its cmd_* above, its _add_* here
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
