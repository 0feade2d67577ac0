"""Episode bundles: a viewer timeline as one small JSON file that renders the same frames again.

A bundle names what a viewer export was made of — the world model (its folder and the sha256 of
its model.safetensors), the decoder, the real episode and the warm-up — and logs every timeline
step: its kind, the action applied, the policy's action and what drove it, plus the kept
branches. ``replay`` turns it back into the timeline: it re-drives the fresh drive (same
scenario, seed, appearance and length) or re-loads the recorded one, warms the posterior up on
the same real frames and applies the logged actions through the viewer's own imagination step
(``ViewerSession.step``), so the decoded frames are the export's; each step's frame digest in
the bundle says whether they are, bit for bit.

Writing: ``bundle_from_viewer(viewer, checkpoint)`` (``viewer.export.export_timeline`` calls it
beside every export), ``EpisodeBundle.to_json`` / ``save``. Reading: ``EpisodeBundle.from_json`` /
``load`` (a ``BundleError`` names the file and the field), ``load_for_replay`` (world model and
decoder, sha256s checked), ``replay``.

Format (``format`` "wmgen-episode-bundle", ``version`` 1)::

    checkpoint  {path, sha256}            the world-model folder, sha256 of its model.safetensors
    decoder     {label, name, joint, folder, sha256, diffusion_steps}
                label: the viewer's title for it ("joint", a folder's name); joint: the decoder
                trained with the world model (folder and sha256 null), else its folder and the
                sha256 of the folder's weights (folder null when the export could not tell it)
    episode     {kind: "recorded" | "fresh", scenario, seed, appearance, frames, sha256,
                 data, drive (recorded: the dataset folder and drive index),
                 steps (fresh: the frames the expert was asked to drive)}
                sha256: of the real frames (rgb, bev, applied actions), checked when replayed
    warmup      real frames the posterior filtered (steps 0 .. warmup-1)
    cursor      the step under the viewer's cursor
    steps       one entry per timeline step, in order:
                {t, kind: "real" | "imagined" | "observed",
                 source: "posterior" (the warm-up) | "policy" | "manual" | "push" (imagined) | "observe",
                 applied_action: [steering, acceleration] (the action applied at this step,
                 which led to the next; null at the last), policy_action: [steering, acceleration],
                 prior_std, kl (null where no real frame), speed [m/s],
                 frame (the first 16 hex digits of the sha256 of the decoded camera and BEV)}
    branches    kept branches: {at (the last step they share with the timeline), steps (the
                branch's entries from ``at`` on, frame null)}

Actions are [steering, acceleration] in [-1, 1] and stored at full float precision, so that a
replay applies exactly the logged values.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from wmgen.errors import WmgenError

BUNDLE_FORMAT = "wmgen-episode-bundle"
BUNDLE_VERSION = 1
BUNDLE_SUFFIX = ".bundle.json"  # beside an export: X.webm -> X.webm.bundle.json
KINDS = ("real", "imagined", "observed")
SOURCES = ("posterior", "policy", "manual", "push", "observe")
IMAGINED_SOURCES = ("policy", "manual", "push")  # what drives an imagined step; an observed one: "observe"
ACTION_TOL = 1e-5  # a replayed action this far from the logged one means another policy or model


class BundleError(WmgenError, ValueError):
    """A bundle that cannot be read or replayed here; the message names the file and the field."""


# ----------------------------------------------------------------------------- the format


@dataclass(frozen=True)
class StepEntry:
    """One timeline step (see the module docstring)."""

    t: int
    kind: str
    source: str
    applied_action: tuple[float, float] | None
    policy_action: tuple[float, float]
    prior_std: float | None = None
    kl: float | None = None
    speed: float = 0.0
    frame: str | None = None


@dataclass(frozen=True)
class BranchEntry:
    at: int  # the last timeline step the branch shares
    steps: tuple[StepEntry, ...]  # the branch from step ``at`` on


@dataclass(frozen=True)
class DecoderRecord:
    label: str
    name: str
    joint: bool
    folder: str | None = None
    sha256: str | None = None
    diffusion_steps: int | None = None


@dataclass(frozen=True)
class EpisodeRecord:
    kind: str  # "recorded" | "fresh"
    scenario: str
    appearance: str
    frames: int
    sha256: str
    seed: int | None = None
    data: str | None = None  # recorded
    drive: int | None = None  # recorded
    steps: int | None = None  # fresh

    @property
    def name(self) -> str:
        """The episode's name in ``wmgen decode``'s outputs: drive_NNNN or <scenario>_seed<K>."""
        return f"drive_{self.drive:04d}" if self.kind == "recorded" else f"{self.scenario}_seed{self.seed}"


@dataclass(frozen=True)
class CheckpointRecord:
    path: str
    sha256: str


@dataclass(frozen=True)
class EpisodeBundle:
    """A replayable viewer timeline (module docstring); ``where``: the file it was read from."""

    checkpoint: CheckpointRecord
    decoder: DecoderRecord
    episode: EpisodeRecord
    warmup: int
    steps: tuple[StepEntry, ...]
    branches: tuple[BranchEntry, ...] = ()
    cursor: int = -1
    created_utc: str = ""
    wmgen_version: str = ""
    where: str = field(default="the bundle", compare=False)

    @property
    def imagined(self) -> int:
        """Steps the prior imagined (after the warm-up; the others observed the recording)."""
        return sum(e.kind == "imagined" for e in self.steps)

    @property
    def observed(self) -> int:
        """Steps after the warm-up that followed the recording (``Command("observe")``)."""
        return sum(e.kind == "observed" for e in self.steps)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("where")
        return {"format": BUNDLE_FORMAT, "version": BUNDLE_VERSION, **d}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, allow_nan=False) + "\n"

    @classmethod
    def from_json(cls, text: str, where: str = "the bundle") -> EpisodeBundle:
        """Parse and check a bundle; BundleError naming ``where`` and the field otherwise."""
        try:
            raw = json.loads(text)
        except ValueError as e:
            raise BundleError(f"{where}: not a JSON bundle ({e})") from None
        return _parse(raw, _Fields(where))

    def save(self, path: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write the bundle to ``path`` atomically; FileExistsError for an existing file unless ``overwrite``."""
        from wmgen.fileio import atomic_write_text

        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path}: exists; pass --overwrite to replace it")
        atomic_write_text(path, self.to_json())
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> EpisodeBundle:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: bundle file not found (the viewer writes X{BUNDLE_SUFFIX} beside an export)")
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as e:
            raise BundleError(f"{path}: not a JSON bundle ({e})") from None
        return cls.from_json(text, str(path))


class _Fields:
    """Reads one bundle's JSON, raising BundleError with the file and the dotted field name."""

    def __init__(self, where: str) -> None:
        self.where = where

    def fail(self, name: str, want: str, got) -> BundleError:
        shown = json.dumps(got)[:60] if not isinstance(got, _Missing) else "nothing (the field is missing)"
        return BundleError(f"{self.where}: field {name!r}: expected {want}, got {shown}")

    def get(self, obj: dict, key: str, name: str, want: str, optional: bool = False):
        if key not in obj:
            if optional:
                return None
            raise self.fail(name, want, _Missing())
        return obj[key]

    def obj(self, obj: dict, key: str, name: str) -> dict:
        v = self.get(obj, key, name, "an object")
        if not isinstance(v, dict):
            raise self.fail(name, "an object", v)
        return v

    def text(self, obj: dict, key: str, name: str, optional: bool = False, choices=None) -> str | None:
        want = "one of " + ", ".join(map(repr, choices)) if choices else "a string"
        v = self.get(obj, key, name, want, optional)
        if v is None and optional:
            return None
        if not isinstance(v, str) or (choices and v not in choices):
            raise self.fail(name, want, v)
        return v

    def integer(self, obj: dict, key: str, name: str, low: int | None = None, optional: bool = False) -> int | None:
        want = "an integer" + (f" >= {low}" if low is not None else "")
        v = self.get(obj, key, name, want, optional)
        if v is None and optional:
            return None
        if isinstance(v, bool) or not isinstance(v, int) or (low is not None and v < low):
            raise self.fail(name, want, v)
        return v

    def number(self, obj: dict, key: str, name: str, optional: bool = False) -> float | None:
        v = self.get(obj, key, name, "a number", optional)
        if v is None and optional:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(name, "a finite number", v)
        return float(v)

    def action(self, obj: dict, key: str, name: str, optional: bool = False) -> tuple[float, float] | None:
        want = "[steering, acceleration], two numbers in [-1, 1]"
        v = self.get(obj, key, name, want, optional)
        if v is None and optional:
            return None
        if (not isinstance(v, list) or len(v) != 2
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and -1.0 <= x <= 1.0 for x in v)):
            raise self.fail(name, want, v)
        return float(v[0]), float(v[1])


class _Missing:
    pass


def _step(f: _Fields, raw, name: str) -> StepEntry:
    if not isinstance(raw, dict):
        raise f.fail(name, "an object", raw)
    return StepEntry(
        t=f.integer(raw, "t", f"{name}.t", low=0),
        kind=f.text(raw, "kind", f"{name}.kind", choices=KINDS),
        source=f.text(raw, "source", f"{name}.source", choices=SOURCES),
        applied_action=f.action(raw, "applied_action", f"{name}.applied_action", optional=True),
        policy_action=f.action(raw, "policy_action", f"{name}.policy_action"),
        prior_std=f.number(raw, "prior_std", f"{name}.prior_std", optional=True),
        kl=f.number(raw, "kl", f"{name}.kl", optional=True),
        speed=f.number(raw, "speed", f"{name}.speed"),
        frame=f.text(raw, "frame", f"{name}.frame", optional=True),
    )


def _steps(f: _Fields, raw, name: str) -> tuple[StepEntry, ...]:
    if not isinstance(raw, list):
        raise f.fail(name, "a list of steps", raw)
    return tuple(_step(f, s, f"{name}[{i}]") for i, s in enumerate(raw))


def _parse(raw, f: _Fields) -> EpisodeBundle:
    if not isinstance(raw, dict):
        raise f.fail("(top level)", "an object", raw)
    if raw.get("format") != BUNDLE_FORMAT:
        raise f.fail("format", repr(BUNDLE_FORMAT), raw.get("format", _Missing()))
    version = f.integer(raw, "version", "version", low=1)
    if version > BUNDLE_VERSION:
        raise BundleError(f"{f.where}: field 'version': {version} is newer than this wmgen reads "
                          f"({BUNDLE_VERSION}); replay it with the wmgen that wrote it")
    ck = f.obj(raw, "checkpoint", "checkpoint")
    checkpoint = CheckpointRecord(f.text(ck, "path", "checkpoint.path"), f.text(ck, "sha256", "checkpoint.sha256"))
    d = f.obj(raw, "decoder", "decoder")
    joint = f.get(d, "joint", "decoder.joint", "true or false")
    if not isinstance(joint, bool):
        raise f.fail("decoder.joint", "true or false", joint)
    decoder = DecoderRecord(
        label=f.text(d, "label", "decoder.label"), name=f.text(d, "name", "decoder.name"), joint=joint,
        folder=f.text(d, "folder", "decoder.folder", optional=True),
        sha256=f.text(d, "sha256", "decoder.sha256", optional=True),
        diffusion_steps=f.integer(d, "diffusion_steps", "decoder.diffusion_steps", low=1, optional=True))
    e = f.obj(raw, "episode", "episode")
    kind = f.text(e, "kind", "episode.kind", choices=("recorded", "fresh"))
    episode = EpisodeRecord(
        kind=kind, scenario=f.text(e, "scenario", "episode.scenario"),
        appearance=f.text(e, "appearance", "episode.appearance"),
        frames=f.integer(e, "frames", "episode.frames", low=1), sha256=f.text(e, "sha256", "episode.sha256"),
        seed=f.integer(e, "seed", "episode.seed", low=0, optional=kind == "recorded"),
        data=f.text(e, "data", "episode.data", optional=kind == "fresh"),
        drive=f.integer(e, "drive", "episode.drive", low=0, optional=kind == "fresh"),
        steps=f.integer(e, "steps", "episode.steps", low=1, optional=kind == "recorded"))
    warmup = f.integer(raw, "warmup", "warmup", low=1)
    steps = _steps(f, f.get(raw, "steps", "steps", "a list of steps"), "steps")
    if len(steps) < warmup:
        raise f.fail("steps", f"at least the {warmup} warm-up steps", len(steps))
    for i, s in enumerate(steps):
        if i < warmup:
            ok, want = (s.kind, s.source) == ("real", "posterior"), "kind 'real', source 'posterior'"
        else:
            ok = (s.kind == "imagined" and s.source in IMAGINED_SOURCES) or (s.kind, s.source) == ("observed", "observe")
            want = "kind 'imagined' with source policy | manual | push, or kind 'observed' with source 'observe'"
        if not ok:
            raise f.fail(f"steps[{i}]", f"{want} (the warm-up is steps 0..{warmup - 1})",
                         {"kind": s.kind, "source": s.source})
        if s.t != steps[0].t + i:
            raise f.fail(f"steps[{i}].t", f"{steps[0].t + i} (one frame after the step before)", s.t)
        if s.applied_action is None and i < len(steps) - 1:
            raise f.fail(f"steps[{i}].applied_action", "the action that led to the next step", None)
    branches = []
    raw_branches = f.get(raw, "branches", "branches", "a list", optional=True) or []
    if not isinstance(raw_branches, list):
        raise f.fail("branches", "a list of branches", raw_branches)
    for k, b in enumerate(raw_branches):
        if not isinstance(b, dict):
            raise f.fail(f"branches[{k}]", "an object", b)
        branches.append(BranchEntry(f.integer(b, "at", f"branches[{k}].at", low=0),
                                    _steps(f, f.get(b, "steps", f"branches[{k}].steps", "a list"),
                                           f"branches[{k}].steps")))
    cursor = f.integer(raw, "cursor", "cursor", optional=True)
    if cursor is None:
        cursor = len(steps) - 1
    if not 0 <= cursor < len(steps):
        raise f.fail("cursor", f"a step index 0..{len(steps) - 1}", cursor)
    return EpisodeBundle(
        checkpoint=checkpoint, decoder=decoder, episode=episode, warmup=warmup, steps=steps,
        branches=tuple(branches), cursor=cursor,
        created_utc=f.text(raw, "created_utc", "created_utc", optional=True) or "",
        wmgen_version=f.text(raw, "wmgen_version", "wmgen_version", optional=True) or "", where=f.where)


# ----------------------------------------------------------------------------- digests


def episode_digest(ep) -> str:
    """sha256 of a RealEpisode's camera frames, BEV rasters and applied actions (shapes included)."""
    h = hashlib.sha256()
    for a in (ep.rgb, ep.bev, ep.applied_action):
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def frame_digest(rgb: np.ndarray, bev: np.ndarray) -> str:
    """The first 16 hex digits of the sha256 of a decoded frame: camera (NCAM, H, W, 3) uint8 and BEV ids."""
    h = hashlib.sha256()
    for a in (rgb, bev):
        a = np.ascontiguousarray(a, dtype=np.uint8)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------- writing


def _pair(a) -> tuple[float, float] | None:
    return None if a is None else tuple(float(x) for x in np.asarray(a, np.float64).reshape(-1)[:2])


def _finite(x) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def _entry(rec, frame: str | None = None) -> StepEntry:
    """A viewer StepRecord as a StepEntry (actions at full precision)."""
    return StepEntry(t=int(rec.t), kind=rec.kind, source=rec.source, applied_action=_pair(rec.applied),
                     policy_action=_pair(rec.policy_action), prior_std=_finite(rec.prior_std), kl=_finite(rec.kl),
                     speed=_finite(rec.speed) or 0.0, frame=frame)


def _same_weights(decoder, folder: Path) -> bool:
    """Whether ``decoder``'s weights are exactly those saved in decoder folder ``folder``."""
    import torch
    from safetensors.torch import load_file

    from wmgen.decoders.pretrained import read_decoder_folder

    saved = load_file(str(read_decoder_folder(folder).weights))
    mine = decoder.state_dict()
    return saved.keys() == mine.keys() and all(torch.equal(saved[k], mine[k].detach().cpu()) for k in saved)


def _decoder_record(viewer, checkpoint: str, folders: dict | None) -> DecoderRecord:
    """The viewer's current decoder: joint (the model's own), the folder ``folders`` names for its
    label, or the shipped decoder folder holding exactly its weights (folder null when none does)."""
    from wmgen.decoders.pretrained import read_decoder_folder
    from wmgen.fileio import file_sha256
    from wmgen.studio.decoding import shipped_decoders

    st = viewer.state
    decoder = viewer.decoders[st.decoder]
    steps = st.diffusion_steps if decoder.takes_steps else None
    label = getattr(viewer, "titles", {}).get(st.decoder, st.decoder)  # the picture title ("joint", a folder's name)
    folders = folders or {}
    if decoder is viewer.model.decoder or (st.decoder in folders and folders[st.decoder] is None):
        return DecoderRecord(label, viewer.model.cfg.decoder, True, diffusion_steps=steps)
    # the folder: the caller's word, else the shipped folder holding exactly these weights
    folder = folders.get(st.decoder)
    if folder is None:
        folder = next((f for f in shipped_decoders(checkpoint)
                       if read_decoder_folder(f).meta["name"] == decoder.name and _same_weights(decoder, f)), None)
    if folder is None:
        return DecoderRecord(label, decoder.name, False, diffusion_steps=steps)
    found = read_decoder_folder(folder)
    return DecoderRecord(label, decoder.name, False, str(Path(found.path).resolve()), file_sha256(found.weights), steps)


def _episode_record(ep) -> EpisodeRecord:
    common = {"scenario": ep.scenario, "appearance": ep.appearance, "frames": ep.frames,
              "sha256": episode_digest(ep), "seed": ep.seed}
    if ep.source.startswith("recorded:"):  # "recorded:<dir>#<drive>"
        data, _, drive = ep.source[len("recorded:"):].rpartition("#")
        return EpisodeRecord(kind="recorded", data=str(Path(data).resolve()), drive=int(drive), **common)
    return EpisodeRecord(kind="fresh", steps=int(ep.attrs.get("requested_steps", ep.frames)), **common)


def _shared(branch: list, steps: list) -> int:
    """The last index at which ``branch`` and ``steps`` hold the same step (records keep their uid)."""
    j = 0
    while j < min(len(branch), len(steps)) and branch[j].uid == steps[j].uid:
        j += 1
    return j - 1


def bundle_from_viewer(viewer, checkpoint: str | os.PathLike, decoder_folders: dict | None = None) -> EpisodeBundle:
    """The bundle of a viewer.app.ViewerSession's timeline; ``checkpoint``: the folder its world model
    was loaded from; ``decoder_folders``: {viewer label: decoder folder, None for the joint one}
    where the caller knows them. Decodes every step (the frame digests) with the current decoder."""
    import wmgen
    from wmgen.model.pretrained import world_model_fingerprint

    st = viewer.state
    if st.episode is None:
        raise WmgenError("no episode yet: start a recorded or fresh episode first")
    fp = world_model_fingerprint(checkpoint)
    steps = tuple(_entry(r, frame_digest(*viewer.decoded(i))) for i, r in enumerate(st.steps))
    branches = []
    for b in st.branches:
        at = _shared(b, st.steps)
        branches.append(BranchEntry(at, tuple(_entry(r) for r in b[at:])))
    return EpisodeBundle(
        checkpoint=CheckpointRecord(str(Path(fp["checkpoint"]).resolve()), fp["model_sha256"]),
        decoder=_decoder_record(viewer, fp["checkpoint"], decoder_folders),
        episode=_episode_record(st.episode), warmup=int(st.warmup), steps=steps, branches=tuple(branches),
        cursor=int(st.cursor), created_utc=datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        wmgen_version=wmgen.__version__)


# ----------------------------------------------------------------------------- replaying


def load_for_replay(bundle: EpisodeBundle, checkpoint=None, decoder: str | None = None,
                    decoder_checkpoint: str | None = None):
    """(model, meta, decoder, DecoderChoice, compare) to replay ``bundle``.

    The world model: ``checkpoint``, else the bundle's path; its model.safetensors must have the
    bundle's sha256. The decoder: the bundle's (joint, or its folder, whose weights' sha256 must
    match), unless ``decoder`` / ``decoder_checkpoint`` choose another (``choose_decoder``);
    ``compare`` says whether the frames can be held against the bundle's digests (same decoder)."""
    from wmgen.model.pretrained import load_world_model, world_model_fingerprint
    from wmgen.studio.decode import JOINT, DecoderChoice, choose_decoder, decoder_folder_choice
    from wmgen.studio.decoding import resolve_decoder

    where, rec = bundle.where, bundle.decoder
    path = checkpoint if checkpoint is not None else bundle.checkpoint.path
    if checkpoint is None and not Path(path).exists():
        raise BundleError(f"{where}: its world model {path} (field 'checkpoint.path') is not on this machine; pass "
                          f"--checkpoint DIR, a folder whose model.safetensors has sha256 {bundle.checkpoint.sha256}")
    fp = world_model_fingerprint(path)
    if fp["model_sha256"] != bundle.checkpoint.sha256:
        raise BundleError(
            f"{where}: exported with the world model whose model.safetensors has sha256 "
            f"{bundle.checkpoint.sha256[:12]}... (field 'checkpoint.sha256', {bundle.checkpoint.path}), but "
            f"{fp['checkpoint']} has {fp['model_sha256'][:12]}...; pass --checkpoint with the world model it was "
            "exported from")
    model, meta = load_world_model(path)
    if decoder is not None or decoder_checkpoint is not None:
        dec, choice = choose_decoder(model, path, decoder, decoder_checkpoint, meta["path"])
        same = (choice.folder is None) == rec.joint and (rec.joint or choice.sha256 == rec.sha256)
        return model, meta, dec, choice, same
    if rec.joint:
        return (model, meta, model.decoder.eval(),
                DecoderChoice(JOINT, model.cfg.decoder, None, None, f"the bundle's ({rec.label})"), True)
    if rec.folder is None or not Path(rec.folder).is_dir():
        missing = "names no decoder folder" if rec.folder is None else f"names decoder folder {rec.folder}, not here"
        raise BundleError(f"{where}: {missing} (field 'decoder.folder'); pass --decoder-checkpoint DIR with its "
                          f"{rec.name} decoder" + (f" (weights sha256 {rec.sha256})" if rec.sha256 else ""))
    dec = resolve_decoder(model, rec.name, rec.folder, model_checkpoint=meta["path"])
    choice = decoder_folder_choice(rec.folder, f"the bundle's ({rec.label})")
    if rec.sha256 is not None and choice.sha256 != rec.sha256:
        raise BundleError(f"{where}: decoder folder {rec.folder} now holds weights with sha256 {choice.sha256[:12]}..., "
                          f"the bundle's have {rec.sha256[:12]}... (field 'decoder.sha256'); pass "
                          "--decoder-checkpoint DIR with the decoder it was exported with")
    return model, meta, dec, choice, True


@dataclass
class Replay:
    """A bundle's timeline rendered again (``replay``)."""

    viewer: object  # the viewer.app.ViewerSession holding the replayed timeline
    rgb: np.ndarray  # (N, NCAM, H, W, 3) uint8: decoded camera of each step
    bev: np.ndarray  # (N, Hb, Wb) uint8: decoded BEV class ids of each step
    matches: list  # per step: its frame equals the bundle's digest (True / False), or None (not compared)

    @property
    def compared(self) -> int:
        return sum(m is not None for m in self.matches)

    @property
    def matched(self) -> int:
        return sum(m is True for m in self.matches)

    def close(self) -> None:
        self.viewer.close()


def _command(entry: StepEntry, applied: tuple[float, float]):
    """The viewer Command that makes ``applied`` the action of a step driven by ``entry.source``."""
    from wmgen.sim.disturbance import MAX_STEERING_DEG  # steering action 1 = this many degrees
    from wmgen.viewer.app import Command

    if entry.source in ("policy", "observe"):  # the policy's action / the recording's
        return Command(entry.source)
    if entry.source == "push":  # steering held, the policy's acceleration
        return Command("push", applied[0] * MAX_STEERING_DEG)
    return Command("manual", applied[0] * MAX_STEERING_DEG, applied[1])


def replay(bundle: EpisodeBundle, model, decoder, sensors, label: str | None = None, data=None,
           compare: bool = True) -> Replay:
    """Re-drive (fresh) or re-load (recorded; ``data``: where its dataset is now, default the
    bundle's) the episode, warm up on the same real frames, apply the logged actions through the
    viewer's imagination step and decode every step with ``decoder`` (``label``: its name on the
    panels). BundleError when the episode or a replayed action differs from the bundle's."""
    from wmgen.viewer.app import ViewerSession

    where, ep = bundle.where, bundle.episode
    label = label or bundle.decoder.label
    s = ViewerSession(model, {label: decoder}, sensors, warmup=bundle.warmup)
    try:
        if ep.kind == "recorded":
            s.start_recorded(data if data is not None else ep.data, ep.drive)
        else:
            s.start_fresh(ep.scenario, ep.seed, ep.steps, ep.appearance)
        got = s.state.episode
        if got.frames != ep.frames or episode_digest(got) != ep.sha256:
            how = "re-driven" if ep.kind == "fresh" else f"re-loaded from {data or ep.data}"
            raise BundleError(f"{where}: the episode {how} is not the exported one ({got.frames} frames, sha256 "
                              f"{episode_digest(got)[:12]}...; field 'episode.sha256' says {ep.frames} frames, "
                              f"{ep.sha256[:12]}...): the simulator or dataset changed")
        s.set_decoder(label, bundle.decoder.diffusion_steps)
        for i in range(bundle.warmup, len(bundle.steps)):
            applied = bundle.steps[i - 1].applied_action
            s.step(_command(bundle.steps[i], applied))
            now = s.state.steps[i - 1].applied
            if float(np.max(np.abs(np.asarray(now, np.float64) - applied))) > ACTION_TOL:
                raise BundleError(
                    f"{where}: field 'steps[{i - 1}].applied_action': the replay applied {_pair(now)}, the log says "
                    f"{applied}: the policy is not the one the bundle was exported with")
        s.scrub(bundle.cursor)
        frames = [s.decoded(i) for i in range(len(bundle.steps))]
    except BaseException:
        s.close()
        raise
    matches = [None if not compare or e.frame is None else frame_digest(*f) == e.frame
               for e, f in zip(bundle.steps, frames)]
    return Replay(s, np.stack([f[0] for f in frames]), np.stack([f[1] for f in frames]), matches)


__all__ = ["BUNDLE_FORMAT", "BUNDLE_SUFFIX", "BUNDLE_VERSION", "BundleError", "EpisodeBundle", "Replay",
           "bundle_from_viewer", "episode_digest", "frame_digest", "load_for_replay", "replay"]
