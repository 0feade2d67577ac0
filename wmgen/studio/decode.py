"""``wmgen decode``: batch renders of real episodes beside what a decoder makes of the latents.

For every episode (recorded drives of a dataset, or one fresh drive of a scenario):

* **reconstruction** — the posterior means over the real frames ``start ..``, decoded:
  ``reconstruction.{mp4,webm,png}`` (panel per frame: real camera | decoded RGB | real
  BEV | decoded BEV, the policy's action vs the applied one) and quality metrics
  (``wmgen.studio.quality``) plus the decoder's speed in frames per second;
* **imagination** (one per ``--imagine`` script) — ``warmup`` real frames through the
  posterior, then ``horizon`` prior steps under the script (``wmgen.studio.imagine``):
  ``imagine_NN_<script>.{mp4,webm,png}``; imagined steps have no real frame.

Output directory::

    OUT/summary.json                 what was written, metrics, decode fps (also --json)
    OUT/<episode>/reconstruction.mp4 .webm .png
    OUT/<episode>/imagine_01_push-30-2-3.mp4 .webm .png
    OUT/<episode>/trace.json         per-frame actions: policy, applied, expert

``<episode>`` is ``drive_NNNN`` (recorded) or ``<scenario>_seed<K>`` (fresh). The
``.webm`` files play in a browser; ``.mp4`` (mp4v) in desktop players; the ``.png`` is a
grid of a few frames side by side.

Which decoder renders (``choose_decoder``): without ``decoder`` and ``decoder_checkpoint`` the
first decoder shipped for the world model (``wmgen.studio.decoding.shipped_decoders``), else the
one trained jointly with it; ``decoder="joint"`` asks for the joint one, a registered name for the
first shipped folder of that decoder, ``decoder_checkpoint`` for a folder of one's own. The
summary records the choice (``decoder``, ``decoder_checkpoint``, ``decoder_choice``).

With ``bundle`` (an episode bundle exported by ``wmgen view``, ``wmgen.studio.bundle``) the
episode, warm-up and actions are the bundle's: ``OUT/<episode>/replay.{mp4,webm,png}`` (one panel
per timeline step), ``decoded.npz`` (the decoded frames) and ``trace.json`` (the action log).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from wmgen.errors import WmgenError
from wmgen.fileio import atomic_write_json, check_output_dir
from wmgen.sim.config import BEV_CLASSES
from wmgen.sim.disturbance import MAX_STEERING_DEG
from wmgen.studio import render
from wmgen.studio.decoding import decode_latents, reference_frame
from wmgen.studio.episodes import (
    RealEpisode,
    check_model_shapes,
    check_sensors,
    drive_fresh,
    load_recorded,
)
from wmgen.studio.imagine import ActionScript, imagine, parse_action_script, require_prior, warm_up
from wmgen.studio.quality import mean_metrics, reconstruction_metrics

VIDEO_EXTS = (".mp4", ".webm")
SUMMARY = "summary.json"
DEFAULT_CHECKPOINT = "checkpoints/small-bev-wm"  # the shipped scene-grid world model
JOINT = "joint"
"""``decoder="joint"`` (``--decoder joint``): the decoder trained jointly with the world model; the
viewer labels it so too."""


@dataclass(frozen=True)
class DecoderChoice:
    """Which decoder renders and why (``choose_decoder``); outputs record ``to_dict()``."""

    label: str  # "joint", or the registered name of the decoder folder used ("stylegan", ...)
    name: str  # registered decoder name (the joint decoder's: the world model's cfg.decoder)
    folder: str | None  # the decoder folder; None for the joint decoder
    sha256: str | None  # of the folder's weights file; None for the joint decoder (inside the checkpoint)
    reason: str  # why this one, e.g. "the first decoder shipped for this world model"

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DecoderChoice:
        return cls(**{k: d.get(k) for k in ("label", "name", "folder", "sha256", "reason")})

    def describe(self) -> str:
        """One line for stdout: ``decoder: stylegan from DIR (the first decoder shipped ...)``."""
        where = f" from {self.folder}" if self.folder else f" ({self.name}, trained with the world model)"
        return f"decoder: {self.label}{where}; {self.reason}"


def decoder_folder_choice(folder, reason: str) -> DecoderChoice:
    """The DecoderChoice of decoder folder ``folder`` (its registered name, resolved path, weights' sha256)."""
    from wmgen.decoders.pretrained import read_decoder_folder
    from wmgen.fileio import file_sha256

    found = read_decoder_folder(folder)
    name = found.meta["name"]
    return DecoderChoice(name, name, str(found.path), file_sha256(found.weights), reason)


def _folder_name(folder) -> str:
    from wmgen.decoders.pretrained import read_decoder_folder

    if not Path(folder).is_dir():
        raise FileNotFoundError(f"{folder}: decoder folder does not exist (--decoder-checkpoint)")
    return read_decoder_folder(folder).meta["name"]


def choose_decoder(
    model,
    checkpoint,
    decoder: str | None = None,
    decoder_checkpoint: str | None = None,
    model_checkpoint=None,
):
    """(Decoder in eval mode, DecoderChoice) for world model ``model`` loaded from ``checkpoint``.

    * neither ``decoder`` nor ``decoder_checkpoint``: the first of ``shipped_decoders(checkpoint)``,
      else the joint decoder;
    * ``decoder="joint"``: the joint decoder (``model.decoder``);
    * ``decoder_checkpoint``: that folder (``decoder``, if given, must name what it holds);
    * a registered ``decoder`` name alone: the first shipped folder holding that decoder, else the
      joint decoder when it is one, else an error naming ``--decoder-checkpoint``.

    ``model_checkpoint`` (default ``checkpoint``): the world-model folder a decoder folder that
    records its world model is checked against."""
    from wmgen.studio.decoding import registered_decoders, resolve_decoder, shipped_decoders

    bound = model_checkpoint if model_checkpoint is not None else checkpoint
    if decoder == JOINT:
        if decoder_checkpoint is not None:
            raise WmgenError(
                f"--decoder {JOINT} is the decoder trained with the world model; drop --decoder-checkpoint "
                "or name the decoder it holds"
            )
        return model.decoder.eval(), DecoderChoice(JOINT, model.cfg.decoder, None, None, f"asked for (--decoder {JOINT})")
    names = registered_decoders()
    if decoder is not None and decoder not in names:
        raise WmgenError(
            f"unknown decoder {decoder!r}; registered decoders: {', '.join(names)} "
            f"(or {JOINT}: the one trained with the world model)"
        )
    if decoder_checkpoint is not None:
        name = decoder or _folder_name(decoder_checkpoint)
        found = resolve_decoder(model, name, decoder_checkpoint, model_checkpoint=bound)
        return found, decoder_folder_choice(decoder_checkpoint, "given (--decoder-checkpoint)")
    shipped = shipped_decoders(checkpoint)
    if decoder is None:
        if not shipped:
            return model.decoder.eval(), DecoderChoice(
                JOINT, model.cfg.decoder, None, None, "no decoder is shipped for this world model")
        folder = shipped[0]
        found = resolve_decoder(model, _folder_name(folder), folder, model_checkpoint=bound)
        return found, decoder_folder_choice(folder, "the first decoder shipped for this world model")
    for folder in shipped:
        if _folder_name(folder) == decoder:
            found = resolve_decoder(model, decoder, folder, model_checkpoint=bound)
            return found, decoder_folder_choice(folder, f"the first {decoder} decoder shipped for this world model")
    found = resolve_decoder(model, decoder)  # the joint decoder when it is a ``decoder``, else the error
    return found, DecoderChoice(
        JOINT, model.cfg.decoder, None, None, f"--decoder {decoder}: none is shipped; the joint one is a {decoder}")


@dataclass
class DecodeConfig:
    out: str
    checkpoint: str | None = None  # None: the bundle's with ``bundle``, else DEFAULT_CHECKPOINT
    decoder: str | None = None  # None: the first shipped decoder, else the joint one (choose_decoder)
    decoder_checkpoint: str | None = None
    bundle: str | None = None  # an episode bundle (wmgen.studio.bundle) to replay instead of episodes
    data: str | None = None  # recorded episodes: a dataset directory (with bundle: where its dataset is) ...
    episodes: tuple[int, ...] = ()  # ... and drive indices (empty with data = every drive)
    scenario: str | None = None  # or one fresh drive of this scenario ...
    seed: int = 0  # ... with this seed
    appearance: str | None = None  # fresh drives only (default "clear")
    disturb: str = ""  # fresh drives only: real disturbances, e.g. "30@20:3"
    start: int = 0  # first real frame used
    warmup: int = 10  # real frames before imagination
    frames: int | None = None  # reconstruction frames (None = to the end; fresh: 60)
    imagine: tuple[str, ...] = ()  # action scripts, one imagined rollout each
    horizon: int = 20  # imagined steps
    steps_diffusion: int | None = None  # sampling steps for decoders that take them
    fps: float = 10.0
    size: int = 192  # panel tile height [px]
    grid_frames: int = 6  # frames in each .png grid
    overwrite: bool = False  # replace an earlier decode output in ``out`` (never anything else)
    progress: bool = True

    def __post_init__(self) -> None:
        if self.bundle is not None:
            given = [flag for flag, value in (("--scenario", self.scenario), ("--episodes", self.episodes),
                                              ("--imagine", self.imagine), ("--appearance", self.appearance),
                                              ("--disturb", self.disturb)) if value]
            if given:
                raise WmgenError(
                    f"--bundle replays the bundle's own episode and actions; drop {', '.join(given)}"
                )
        elif self.checkpoint is None:
            self.checkpoint = DEFAULT_CHECKPOINT
        if self.bundle is None and (self.data is None) == (self.scenario is None):
            raise WmgenError(
                "give either --data DIR --episodes IDS (recorded), --scenario S --seed K (fresh) or "
                "--bundle FILE (an episode exported by `wmgen view`)"
            )
        if self.scenario is not None and self.episodes:
            raise WmgenError("--episodes selects recorded drives; it needs --data, not --scenario")
        for name, value, low in (
            ("--start", self.start, 0),
            ("--warmup", self.warmup, 1),
            ("--horizon", self.horizon, 1),
            ("--frames", self.frames, 1),
            ("--steps-diffusion", self.steps_diffusion, 1),
        ):
            if value is not None and value < low:
                raise WmgenError(f"{name} must be >= {low}, got {value}")
        if not 0 <= self.seed < 2**32:
            raise WmgenError(f"--seed must be in [0, 2**32), got {self.seed}")
        if not 0 < self.fps <= 1000:
            raise WmgenError(f"--fps must be in (0, 1000], got {self.fps}")
        self.episodes = tuple(int(e) for e in self.episodes)
        self.imagine = tuple(self.imagine)


def parse_episode_ids(text: str) -> tuple[int, ...]:
    """``"0,2,5-7"`` → (0, 2, 5, 6, 7); ``"all"`` → () (= every drive)."""
    if text.strip().lower() == "all":
        return ()
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m or (m.group(2) is not None and int(m.group(2)) < int(m.group(1))):
            raise WmgenError(
                f"--episodes: {part!r} is not a drive index or range (e.g. '0,2,5-7' or 'all')"
            )
        out += list(range(int(m.group(1)), int(m.group(2) or m.group(1)) + 1))
    return tuple(out)


def _slug(spec: str) -> str:
    """A file-name part for an action script; a negative angle keeps its sign as ``m``
    (``push:-30@0-2`` -> ``push-m30-0-2``) so left and right pushes are told apart."""
    spec = re.sub(r"(?<![0-9])-(?=[0-9])", "m", spec)
    return re.sub(r"[^A-Za-z0-9]+", "-", spec).strip("-")[:40] or "policy"


def _hwc(rgb: torch.Tensor) -> np.ndarray:
    """Decoded (1, T, NCAM, 3, H, W) → (T, NCAM, H, W, 3) float32 numpy."""
    return rgb[0].permute(0, 1, 3, 4, 2).cpu().numpy()


def _vec(a) -> list[float]:
    return [round(float(v), 5) for v in np.asarray(a, dtype=np.float64).reshape(-1)]


def _write_media(
    folder: Path, stem: str, panels: list[np.ndarray], grid_panels: list[np.ndarray], fps: float
) -> dict:
    files = {}
    for ext in VIDEO_EXTS:
        files[ext[1:]] = str(render.write_video(folder / f"{stem}{ext}", panels, fps=fps))
    files["png"] = str(
        render.write_png(folder / f"{stem}.png", render.grid(grid_panels, columns=len(grid_panels)))
    )
    return files


def _tiles(ep: RealEpisode | None, f: int, rgb: np.ndarray, bev: np.ndarray) -> dict:
    """frame_panel's image arguments: real frame f of ``ep`` (None = imagined) and decoded ones."""
    if ep is None:
        return {
            "real_rgb": None,
            "decoded_rgb": rgb,
            "real_bev": None,
            "decoded_bev": bev,
            "imagined": True,
        }
    return {
        "real_rgb": ep.rgb[f],
        "decoded_rgb": rgb,
        "real_bev": ep.bev[f],
        "decoded_bev": bev,
        "route": ep.route[f],
    }


def _pick(n: int, k: int) -> list[int]:
    return sorted(set(np.linspace(0, n - 1, num=min(k, n)).round().astype(int).tolist()))


class _Renderer:
    """Holds the model, decoder and config for one ``run_decode`` call."""

    def __init__(self, cfg: DecodeConfig, model, decoder, scripts: list[ActionScript], label: str) -> None:
        self.cfg, self.model, self.decoder, self.scripts = cfg, model, decoder, scripts
        self.label = label  # the decoder's name on the panels (DecoderChoice.label)

    def decode(self, latents: torch.Tensor, ep: RealEpisode):
        # a fixed seed per render: sampling decoders give the same video on every run; the
        # render's first real frame is the appearance reference of decoders that take one
        gen = torch.Generator().manual_seed(0)
        ref = reference_frame(ep.rgb[self.cfg.start])
        return decode_latents(self.decoder, latents, steps=self.cfg.steps_diffusion, generator=gen, reference=ref)

    def panel(self, **kw) -> np.ndarray:
        return render.frame_panel(decoder_name=self.label, size=self.cfg.size, **kw)

    def reconstruction(self, ep: RealEpisode, name: str, folder: Path) -> tuple[dict, list[dict]]:
        cfg, start = self.cfg, self.cfg.start
        n = ep.frames - start if cfg.frames is None else min(cfg.frames, ep.frames - start)
        rollout = warm_up(self.model, ep, n, start)
        t0 = time.perf_counter()
        dec = self.decode(rollout.latents, ep)
        fps = n / max(time.perf_counter() - t0, 1e-9)
        rgb, bev = _hwc(dec.rgb), dec.bev[0].cpu().numpy()
        s = slice(start, start + n)
        metrics = reconstruction_metrics(ep.rgb[s], rgb, ep.bev[s], bev, BEV_CLASSES)
        metrics["decode_fps"] = fps
        policy = rollout.actions[0].cpu().numpy()
        trace, panels, cols = [], [], []
        picks = set(_pick(n, cfg.grid_frames))
        for t in range(n):
            f = start + t
            kw = _tiles(ep, f, rgb[t], bev[t])
            panels.append(
                self.panel(
                    **kw,
                    policy_action=policy[t],
                    applied_action=ep.applied_action[f],
                    caption=f"{name}  frame {f}  posterior reconstruction",
                )
            )
            if t in picks:
                cols.append(self.panel(**kw, layout="column", caption=f"frame {f}"))
            trace.append(
                {
                    "frame": f,
                    "policy": _vec(policy[t]),
                    "applied": _vec(ep.applied_action[f]),
                    "expert": _vec(ep.action[f]),
                }
            )
        files = _write_media(folder, "reconstruction", panels, cols, cfg.fps)
        return {"frames": [start, start + n - 1], "files": files, "metrics": metrics}, trace

    def imagined(
        self, ep: RealEpisode, name: str, folder: Path, i: int, script: ActionScript
    ) -> dict:
        cfg, start, w = self.cfg, self.cfg.start, self.cfg.warmup
        if start + w > ep.frames:
            raise WmgenError(
                f"episode {name} has {ep.frames} frames: --start {start} + --warmup {w} does not "
                "fit; "
                "lower --start or --warmup"
            )
        warm = warm_up(self.model, ep, w, start)
        im = imagine(self.model, warm.final, cfg.horizon, script)
        dec = self.decode(torch.cat([warm.latents, im.latents], dim=1), ep)
        rgb, bev = _hwc(dec.rgb), dec.bev[0].cpu().numpy()
        panels, cols, steps = [], [], []
        picks = {w - 1} | {w + k for k in _pick(cfg.horizon, max(1, cfg.grid_frames - 1))}
        warm_policy = warm.actions[0].cpu().numpy()
        proposed, applied = im.policy_actions[0].cpu().numpy(), im.actions[0].cpu().numpy()
        for t in range(w + cfg.horizon):
            if t < w:
                f = start + t
                kw = _tiles(ep, f, rgb[t], bev[t])
                act = {"policy_action": warm_policy[t], "applied_action": ep.applied_action[f]}
                caption, short = f"{name}  frame {f}  warm-up (posterior)", f"real frame {f}"
            else:
                k = t - w
                kw = _tiles(None, 0, rgb[t], bev[t])
                act = {"policy_action": proposed[k], "applied_action": applied[k]}
                mark = " (script)" if script.overrides(k) else ""
                caption, short = f"{name}  imagined step {k}{mark}  {script.spec}", f"imagined {k}"
                steps.append(
                    {
                        "step": k,
                        "policy": _vec(proposed[k]),
                        "applied": _vec(applied[k]),
                        "scripted": script.overrides(k),
                    }
                )
            panels.append(self.panel(**kw, **act, caption=caption))
            if t in picks:
                a = np.asarray(act["applied_action"], dtype=np.float64).reshape(-1)
                short += f"  {a[0] * MAX_STEERING_DEG:+.0f} deg, acc {a[1]:+.1f}"
                cols.append(self.panel(**kw, layout="column", caption=short))
        files = _write_media(folder, f"imagine_{i:02d}_{_slug(script.spec)}", panels, cols, cfg.fps)
        return {
            "script": script.spec,
            "warmup_frames": [start, start + w - 1],
            "horizon": cfg.horizon,
            "files": files,
            "actions": steps,
        }


def _episodes(cfg: DecodeConfig, sensors: dict | None):
    """(name, loader) pairs; recorded indices are checked before any work starts."""
    if cfg.data is not None:
        from wmgen.studio.episodes import index_ranges, recorded_drives

        valid = [int(d["index"]) for d in recorded_drives(cfg.data)]
        ids = cfg.episodes or tuple(valid)
        bad = [i for i in ids if i not in set(valid)]
        if bad:
            raise WmgenError(
                f"--episodes: drive(s) {bad} out of range; "
                f"{cfg.data} holds drives {index_ranges(valid)}"
            )
        return [(f"drive_{i:04d}", lambda i=i: load_recorded(cfg.data, i)) for i in ids]
    if sensors is None:
        raise WmgenError(
            f"{cfg.checkpoint}: the checkpoint has no sensor config; a fresh drive needs one"
        )
    frames = cfg.frames or 60
    steps = cfg.start + max(frames, cfg.warmup + (cfg.horizon if cfg.imagine else 0))
    return [
        (
            f"{cfg.scenario}_seed{cfg.seed}",
            lambda: drive_fresh(
                cfg.scenario, cfg.seed, steps, sensors, cfg.appearance, cfg.disturb
            ),
        )
    ]


def run_decode(cfg: DecodeConfig) -> dict:
    """Render every episode of ``cfg`` (module docstring); returns the summary it writes."""
    from tqdm import tqdm

    from wmgen.model.pretrained import load_world_model

    check_output_dir(cfg.out, overwrite=cfg.overwrite, own=SUMMARY)  # before anything is loaded
    if cfg.bundle is not None:
        return _run_bundle(cfg)
    model, meta = load_world_model(cfg.checkpoint)
    scripts = [parse_action_script(s) for s in cfg.imagine]  # bad scripts fail before any work
    if scripts:
        require_prior(model, f"checkpoint {meta['path']}")
    decoder, choice = choose_decoder(model, cfg.checkpoint, cfg.decoder, cfg.decoder_checkpoint, meta["path"])
    if cfg.scenario is not None:
        from wmgen.sim.scenarios import get_scenario

        get_scenario(cfg.scenario)
    episodes = _episodes(cfg, meta.get("sensors"))
    out = Path(cfg.out)
    _clear_previous(out)
    out.mkdir(parents=True, exist_ok=True)
    # written first, so that a run cut short is still known as this command's output (--overwrite)
    atomic_write_json(out / SUMMARY, {"complete": False, "episodes": [name for name, _ in episodes]})
    job = _Renderer(cfg, model, decoder, scripts, choice.label)
    rows = []
    bar = tqdm(
        total=len(episodes) * (1 + len(scripts)),
        desc="decode",
        unit="render",
        disable=not cfg.progress,
    )
    try:
        for name, load in episodes:
            bar.set_postfix_str(name)
            ep = load()
            check_sensors(ep, meta.get("sensors"), f"checkpoint {meta['path']}")
            check_model_shapes(ep, model)
            if cfg.start >= ep.frames:
                raise WmgenError(f"--start {cfg.start}: episode {name} has only {ep.frames} frames")
            folder = out / name
            folder.mkdir(parents=True, exist_ok=True)
            recon, trace = job.reconstruction(ep, name, folder)
            bar.update(1)
            imagined = []
            for i, script in enumerate(scripts, 1):
                imagined.append(job.imagined(ep, name, folder, i, script))
                bar.update(1)
            atomic_write_json(
                folder / "trace.json",
                {
                    "episode": name,
                    "reconstruction": trace,
                    "imagined": [
                        {"script": r["script"], "steps": r.pop("actions")} for r in imagined
                    ],
                },
            )
            rows.append(
                {
                    "name": name,
                    "source": ep.source,
                    "scenario": ep.scenario,
                    "seed": ep.seed,
                    "appearance": ep.appearance,
                    "episode_frames": ep.frames,
                    "crashed": bool(ep.crashed.any()),
                    "reconstruction": recon,
                    "imagined": imagined,
                    "trace": str(folder / "trace.json"),
                }
            )
    finally:
        bar.close()
    summary = {
        **_summary_head(meta, model, choice),
        "config": asdict(cfg),
        "metrics_mean": mean_metrics([r["reconstruction"]["metrics"] for r in rows]),
        "episodes": rows,
        "summary": str(out / SUMMARY),
    }
    atomic_write_json(out / SUMMARY, summary)
    return summary


def _summary_head(meta: dict, model, choice: DecoderChoice) -> dict:
    """What every summary.json opens with: the checkpoint and the decoder that rendered."""
    return {"checkpoint": meta["path"], "mode": model.cfg.mode, "decoder": choice.label,
            "decoder_checkpoint": choice.folder, "decoder_choice": choice.to_dict()}


def _run_bundle(cfg: DecodeConfig) -> dict:
    """``run_decode`` with ``cfg.bundle``: the bundle's timeline rendered again (module docstring)."""
    from wmgen.studio.bundle import EpisodeBundle, load_for_replay, replay

    bundle = EpisodeBundle.load(cfg.bundle)
    model, meta, decoder, choice, compare = load_for_replay(
        bundle, cfg.checkpoint, cfg.decoder, cfg.decoder_checkpoint)
    name = bundle.episode.name
    # replayed before anything is written: an episode or action that differs fails here
    rep = replay(bundle, model, decoder, meta.get("sensors"), label=choice.label, data=cfg.data, compare=compare)
    try:
        out = Path(cfg.out)
        _clear_previous(out)
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / SUMMARY, {"complete": False, "episodes": [name]})
        st = rep.viewer.state
        ep = st.episode
        panels = [rep.viewer.panel(i, size=cfg.size) for i in range(len(st.steps))]
        cols = []
        for i in _pick(len(st.steps), cfg.grid_frames):
            r = st.steps[i]
            real_rgb, real_bev = rep.viewer.real(i)  # the recording at the step's time, as the viewer shows
            cols.append(render.frame_panel(
                real_rgb, rep.rgb[i], real_bev, rep.bev[i], ep.route[r.t] if real_rgb is not None else None,
                policy_action=r.policy_action, applied_action=r.applied, decoder_name=choice.label,
                imagined=r.kind == "imagined", size=cfg.size, layout="column", caption=f"step {i} ({r.kind}, {r.source})"))
        files = _write_media(folder, "replay", panels, cols, cfg.fps)
        files["npz"] = str(_write_npz(folder / "decoded.npz", rgb=rep.rgb, bev=rep.bev,
                                      t=np.array([r.t for r in st.steps]),
                                      imagined=np.array([r.kind == "imagined" for r in st.steps])))
        log = [{"step": i, "t": r.t, "kind": r.kind, "source": r.source,
                "applied": None if r.applied is None else _vec(r.applied), "policy": _vec(r.policy_action),
                "frame_matches": m} for i, (r, m) in enumerate(zip(st.steps, rep.matches))]
        atomic_write_json(folder / "trace.json", {"episode": name, "bundle": str(cfg.bundle), "steps": log,
                                                  "branches": [{"at": b.at, "steps": len(b.steps) - 1}
                                                               for b in bundle.branches]})
        differ = [i for i, m in enumerate(rep.matches) if m is False]
        row = {
            "name": name, "source": ep.source, "scenario": ep.scenario, "seed": ep.seed,
            "appearance": ep.appearance, "episode_frames": ep.frames,
            "replay": {
                "steps": len(st.steps), "warmup": bundle.warmup, "imagined": bundle.imagined,
                "observed": bundle.observed,
                "branches": len(bundle.branches), "files": files,
                "frames_compared": rep.compared, "frames_matched": rep.matched, "frames_differ": differ,
                "comparison": ("decoded frames against the bundle's digests" if compare else
                               f"the decoder ({choice.label}) is not the bundle's ({bundle.decoder.label})"),
            },
            "trace": str(folder / "trace.json"),
        }
    finally:
        rep.close()
    summary = {
        **_summary_head(meta, model, choice),
        "bundle": str(cfg.bundle),
        "config": asdict(cfg),
        "episodes": [row],
        "summary": str(out / SUMMARY),
    }
    atomic_write_json(out / SUMMARY, summary)
    return summary


def _write_npz(path: Path, **arrays) -> Path:
    """``np.savez_compressed`` under a temporary name, then renamed into place."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _clear_previous(out: Path) -> None:
    """Remove an earlier output of ``run_decode`` in ``out``: the episode folders its summary.json
    names and the summary itself, so that no stale episode stays beside the new ones."""
    path = out / SUMMARY
    if not path.is_file():
        return
    try:
        episodes = json.loads(path.read_text()).get("episodes", [])
    except (ValueError, AttributeError):
        episodes = []
    for e in episodes:
        name = e if isinstance(e, str) else e.get("name") if isinstance(e, dict) else None
        # only plain names of folders right inside ``out`` (a hand-edited summary cannot reach out)
        if isinstance(name, str) and re.fullmatch(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*", name) and (out / name).is_dir():
            shutil.rmtree(out / name)
    path.unlink()


def format_summary(summary: dict) -> str:
    """A few human-readable lines of a summary."""
    lines = [DecoderChoice.from_dict(summary["decoder_choice"]).describe()]
    if summary.get("bundle"):
        for r in summary["episodes"]:
            rep = r["replay"]
            match = ("not compared: " + rep["comparison"] if rep["frames_compared"] == 0 else
                     f"{rep['frames_matched']} of {rep['frames_compared']} equal the export's")
            observed = f", {rep['observed']} observed" if rep["observed"] else ""
            lines.append(f"{r['name']}: replayed {rep['steps']} steps ({rep['warmup']} real, {rep['imagined']} "
                         f"imagined{observed}, {rep['branches']} kept branch(es)); decoded frames: {match}")
            lines.append(f"  {rep['files']['webm']}")
        lines.append(f"wrote {summary['summary']}")
        return "\n".join(lines)
    for r in summary["episodes"]:
        m = r["reconstruction"]["metrics"]
        tc, sh = m["temporal_consistency"], m.get("sharpness")
        lines.append(
            f"{r['name']}: PSNR {m['psnr_db']:.2f} dB, SSIM {m['ssim']:.3f}, BEV mIoU "
            f"{m['bev_miou']:.3f}, "
            f"temporal {'n/a' if tc is None else f'{tc:.4f}'}, sharpness {'n/a' if sh is None else f'{sh:.2f}'}, "
            f"{m['decode_fps']:.0f} frames/s decoded"
        )
        lines.append(f"  {r['reconstruction']['files']['webm']}")
        lines += [f"  {im['files']['webm']}  ({im['script']})" for im in r["imagined"]]
    lines.append(f"wrote {summary['summary']}")
    return "\n".join(lines)


__all__ = ["JOINT", "DecodeConfig", "DecoderChoice", "choose_decoder", "decoder_folder_choice", "format_summary",
           "parse_episode_ids", "run_decode"]
