"""Export a viewer session's timeline: a video of its panels and a rerun ``.rrd`` recording.

Video (``export_video``): one ``wmgen.studio.render.frame_panel`` per timeline step
(real camera | decoded RGB | real BEV | decoded BEV, the policy's and the applied action
as bars, a caption), 10 fps, written atomically by ``wmgen.studio.render.write_video``:
``.webm`` = VP8 (plays in Chromium), ``.mp4`` = mp4v (desktop players).

Recording (``export_rrd``), on the ``step`` timeline (one tick per timeline step):
``decoded/camera/<i>`` and ``real/camera/<i>`` images, ``decoded/bev`` and ``real/bev``
(colourised), scalars ``action/{applied,policy}/{steering,acceleration}``, ``prior_std``,
``kl`` (only where a real frame exists), ``speed``; ``world/ego`` (the pose at each step) and
the static ``world/ego_path`` (x, y, 0 in the world frame, metres) and ``world/real_path``;
``info`` (a text document naming the checkpoint, episode and decoder). The file is written
under a temporary name and renamed into place. Open it with ``rerun FILE.rrd``.

From the browser (``export_timeline``) the server picks the name, never the client:
``<scenario>-<fresh-seed<k>|recorded-drive<k>>-<UTC time><suffix>`` reduced to
``[A-Za-z0-9_-]``, inside the export folder (checked after resolving), written under a hidden
temporary name and published with a hard link, which fails rather than replace a file: a
taken name gets ``-2``, ``-3``, ... before the suffix.

Bundle: when ``meta`` names the world-model folder (``meta["checkpoint"]``), every export also
gets an episode bundle beside it, ``<export file name>.bundle.json`` (``wmgen.studio.bundle``:
checkpoint and decoder sha256, episode, warm-up, the action log and branch points), published
the same way; ``wmgen decode --bundle`` and ``wmgen report --bundle`` render it again.
``meta["decoders"]`` ({viewer label: decoder folder, None for the joint decoder}) names the
decoder folders where the caller knows them; otherwise the folder is found among the world
model's shipped decoders by its weights.
"""

from __future__ import annotations

import math
import os
import re
import uuid
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from wmgen.errors import WmgenError

VIDEO_SUFFIXES = (".webm", ".mp4")
EXPORT_SUFFIXES = (*VIDEO_SUFFIXES, ".rrd")  # what the viewer's export buttons may ask for
MAX_STEM = 80  # characters of a generated file name before its suffix
MAX_NUMBERED = 1000  # numbered names tried before an export gives up
_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")


def safe_stem(text: str, limit: int = MAX_STEM) -> str:
    """``text`` reduced to ``[A-Za-z0-9_-]`` (each other run becomes one ``-``), at most
    ``limit`` characters, never empty and never starting with ``-`` (not read as an option)."""
    stem = _UNSAFE.sub("-", str(text)).strip("-")[:limit].strip("-")
    return stem or "rollout"


def default_stem(session) -> str:
    """What the timeline holds, as a safe stem: <scenario>-<fresh-seed<k>|recorded-drive<k>>-<UTC>."""
    ep = session.state.episode
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    if ep.source.startswith("fresh:"):  # "fresh:<scenario>/seed<k>"
        tag = f"fresh-seed{ep.source.rpartition('/seed')[2]}"
    else:  # "recorded:<dir>#<drive>": the folder stays out of the name
        tag = f"recorded-drive{ep.source.rpartition('#')[2]}"
    return safe_stem(f"{ep.scenario}-{tag}-{stamp}")


def default_name(session, suffix: str) -> str:
    """A file name that says what it holds: ``default_stem`` + ``suffix`` (one of
    ``EXPORT_SUFFIXES``)."""
    return default_stem(session) + _checked_suffix(suffix)


def _checked_suffix(suffix: str) -> str:
    if suffix not in EXPORT_SUFFIXES:
        raise WmgenError(f"export writes {', '.join(EXPORT_SUFFIXES)}, not {str(suffix)[:40]!r}")
    return suffix


def inside(folder: str | os.PathLike, path: str | os.PathLike) -> bool:
    """Whether ``path`` resolves (symlinks followed) to somewhere inside ``folder``."""
    return Path(path).resolve().is_relative_to(Path(folder).resolve())


def export_timeline(
    session, folder: str | os.PathLike, suffix: str, meta: dict | None = None
) -> Path:
    """The viewer's export: the timeline as ``suffix`` (``.webm``, ``.mp4`` or ``.rrd``) in
    ``folder`` under a name chosen here (``default_stem``), never over an existing file, and its
    bundle beside it when ``meta`` names the checkpoint (module docstring); returns the resolved
    path of the export (``bundle_path`` gives the bundle's). Nothing the client sends becomes part
    of a path."""
    suffix = _checked_suffix(suffix)
    session._need_episode()
    root = Path(folder).resolve()
    root.mkdir(parents=True, exist_ok=True)
    stem = default_stem(session)
    bundle = None
    if meta and meta.get("checkpoint"):  # built first: a bundle that cannot be made publishes nothing
        from wmgen.studio.bundle import bundle_from_viewer

        bundle = bundle_from_viewer(session, meta["checkpoint"], meta.get("decoders"))
    # a hidden, unique temporary name in the same folder, so that publishing it is one link
    tmp = root / f".{stem}.{uuid.uuid4().hex}.partial{suffix}"
    try:
        if suffix == ".rrd":
            export_rrd(session, tmp, meta)
        else:
            export_video(session, tmp)
        path = _publish(tmp, root, stem, suffix)
    finally:
        tmp.unlink(missing_ok=True)
    if bundle is not None:
        _write_bundle(bundle, root, path.name)
    return path


def bundle_path(export: str | os.PathLike) -> Path:
    """Where ``export_timeline`` puts the bundle of export ``export``: ``<its name>.bundle.json``."""
    from wmgen.studio.bundle import BUNDLE_SUFFIX

    export = Path(export)
    return export.with_name(export.name + BUNDLE_SUFFIX)


def _write_bundle(bundle, root: Path, name: str) -> Path:
    """Publish ``bundle`` as ``<name>.bundle.json`` in ``root`` (numbered if taken, never replacing a file)."""
    from wmgen.fileio import atomic_write_text
    from wmgen.studio.bundle import BUNDLE_SUFFIX

    tmp = root / f".{name}.{uuid.uuid4().hex}.partial{BUNDLE_SUFFIX}"
    try:
        atomic_write_text(tmp, bundle.to_json())
        return _publish(tmp, root, name, BUNDLE_SUFFIX)
    finally:
        tmp.unlink(missing_ok=True)


def _publish(tmp: Path, root: Path, stem: str, suffix: str) -> Path:
    """Give ``tmp`` its final name in ``root``: ``stem+suffix``, else ``stem-2+suffix``, ...
    ``os.link`` fails on a name that exists, so a file is never replaced, even by a
    concurrent export; on a file system without hard links an ``O_EXCL`` placeholder
    reserves the name before ``os.replace`` fills it."""
    for k in range(1, MAX_NUMBERED + 1):
        path = root / (f"{stem}{suffix}" if k == 1 else f"{stem}-{k}{suffix}")
        if not inside(root, path):  # a symlink planted in the folder cannot lead out of it
            continue
        try:
            os.link(tmp, path, follow_symlinks=False)
            return path
        except FileExistsError:
            continue
        except OSError:  # no hard links here (e.g. FAT, some network mounts)
            try:
                os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644))
            except FileExistsError:
                continue
            os.replace(tmp, path)
            return path
    raise WmgenError(
        f"{root}: {MAX_NUMBERED} files named {stem}*{suffix} already; clear the folder"
    )


def export_video(session, path: str | os.PathLike, fps: float = 10.0, size: int = 160) -> Path:
    """Write every step of ``session``'s timeline as a panel video; returns the path."""
    from wmgen.studio.render import write_video

    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise WmgenError(
            f"{path}: video export writes {' or '.join(VIDEO_SUFFIXES)}, not {path.suffix!r}"
        )
    steps = session._need_episode().steps
    frames = [session.panel(i, size=size) for i in range(len(steps))]
    return write_video(path, np.stack(frames), fps=fps)


def export_rrd(session, path: str | os.PathLike, meta: dict | None = None) -> Path:
    """Write the timeline as a rerun recording (see the module docstring); returns the path."""
    import rerun as rr
    from wmgen.viewer.frames import colour_bev

    path = Path(path)
    if path.suffix.lower() != ".rrd":
        raise WmgenError(f"{path}: a rerun recording must end in .rrd")
    st = session._need_episode()
    ep = st.episode
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.rrd")
    rec = rr.RecordingStream("wmgen_view")
    rec.save(str(tmp))
    try:
        info = {
            "episode": ep.source,
            "scenario": ep.scenario,
            "appearance": ep.appearance,
            "decoder": st.decoder,
            "warmup_frames": st.warmup,
            "steps": len(st.steps),
            **(meta or {}),
        }
        rec.log(
            "info",
            rr.TextDocument(
                "\n".join(f"- **{k}**: {v}" for k, v in info.items()), media_type="text/markdown"
            ),
            static=True,
        )
        poses = np.stack([r.pose for r in st.steps])
        xyz = np.concatenate([poses[:, :2], np.zeros((len(poses), 1))], axis=1).astype(np.float32)
        rec.log("world/ego_path", rr.LineStrips3D([xyz], colors=[(255, 0, 255)]), static=True)
        real_xyz = np.concatenate([ep.ego_pose[:, :2], np.zeros((ep.frames, 1))], axis=1).astype(
            np.float32
        )
        rec.log("world/real_path", rr.LineStrips3D([real_xyz], colors=[(60, 200, 90)]), static=True)
        for i, r in enumerate(st.steps):
            rec.set_time("step", sequence=i)
            rgb, bev = session.decoded(i)
            real_rgb, real_bev = session.real(i)
            route = ep.route[r.t] if r.t < ep.frames else None
            for c in range(rgb.shape[0]):
                rec.log(f"decoded/camera/{c}", rr.Image(rgb[c]))
                if real_rgb is not None:
                    rec.log(f"real/camera/{c}", rr.Image(real_rgb[c]))
            rec.log("decoded/bev", rr.Image(colour_bev(bev)))
            if real_bev is not None:
                rec.log("real/bev", rr.Image(colour_bev(real_bev, route)))
            for name, a in (("policy", r.policy_action), ("applied", r.applied)):
                if a is not None:
                    rec.log(f"action/{name}/steering", rr.Scalars(float(a[0])))
                    rec.log(f"action/{name}/acceleration", rr.Scalars(float(a[1])))
            rec.log("prior_std", rr.Scalars(float(r.prior_std)))
            if not math.isnan(r.kl):
                rec.log("kl", rr.Scalars(float(r.kl)))
            rec.log("speed", rr.Scalars(float(r.speed)))
            rec.log("world/ego", rr.Points3D([xyz[i]], radii=0.8, colors=[(255, 150, 40)]))
        rec.flush()
    finally:
        rec.disconnect()
    if not tmp.is_file() or tmp.stat().st_size == 0:
        tmp.unlink(missing_ok=True)
        raise WmgenError(f"{path}: rerun wrote no data")
    os.replace(tmp, path)
    return path
