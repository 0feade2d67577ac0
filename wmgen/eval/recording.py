"""Pictures of evaluation drives: an mp4 per recorded drive, and one rerun recording of them.

``wmgen eval ... --video DIR --rerun FILE.rrd [--record-drives N]`` records N drives of the plan,
taken round-robin over the scenarios (the first drive of every scenario, then the second ...).
Recording does not change a drive: a model renders its sensors anyway, and the expert, which
reads the simulator, gets them rendered beside it from the renderer's own noise generator.

Per frame a recording holds the camera images, the BEV with the route, the action the agent
wanted and the one applied (they differ while a push overrides the steering) and the speed.
Each mp4 frame is ``wmgen.studio.render.frame_panel``: real camera | real BEV, the two actions
as bars below (policy blue, applied red), and a caption naming the drive, the time and a push.
The rerun file holds the same on a ``frame`` timeline under ``drives/<NN>_<scenario>_<seed>/``,
with the drive's outcome as a text document; open it with ``rerun FILE.rrd``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def recorded_indices(num_scenarios: int, episodes: int, groups: int, count: int) -> list[int]:
    """Plan indices of the drives to record: ``count`` of them, round-robin over scenarios.

    The plan (``runner.plan_drives``) is ordered group → scenario → episode, so index
    g·S·E + k·E + i is group g, scenario k, episode i; recording takes (g, i) pairs in order
    and every scenario of each.
    """
    order = sorted(range(groups * num_scenarios * episodes),
                   key=lambda j: (j // (num_scenarios * episodes), j % episodes, (j // episodes) % num_scenarios))
    return sorted(order[: max(0, count)])


def stack_frames(frames: list[dict]) -> dict[str, np.ndarray]:
    """The per-frame dicts ``run_drive`` appends, as arrays with a leading time axis."""
    return {k: np.stack([f[k] for f in frames]) for k in frames[0]}


def drive_name(k: int, drive: dict) -> str:
    return f"{k:02d}_{drive['scenario']}_{drive['seed']}"


def _caption(kind: str, drive: dict, t: int, speed: float, pushed: bool) -> str:
    text = f"{kind} | {drive['scenario']} {drive['appearance']} seed {drive['seed']} | t {t / 10:.1f} s | {speed:.1f} m/s"
    return text + (" | PUSH" if pushed else "")


def write_drive_video(path: str | os.PathLike, kind: str, drive: dict, rec: dict[str, np.ndarray],
                      size: int = 272, fps: float = 10.0) -> Path:
    """One recorded drive as an mp4 (or .webm) of ``frame_panel`` pictures (``size`` px tiles: the
    action strip's two labels need two tiles of at least 272 px beside each other)."""
    from wmgen.studio.render import frame_panel, write_video

    panels = [
        frame_panel(real_rgb=rec["rgb"][t], real_bev=rec["bev"][t], route=rec["route"][t],
                    policy_action=rec["policy"][t], applied_action=rec["applied"][t],
                    caption=_caption(kind, drive, t, float(rec["speed"][t]), bool(rec["push"][t])), size=size)
        for t in range(len(rec["speed"]))
    ]
    return write_video(path, panels, fps=fps)


def write_rerun(path: str | os.PathLike, kind: str, recorded: list[tuple[int, dict, dict[str, np.ndarray]]],
                camera_names: list[str]) -> Path:
    """The recorded drives ``(k, drive, frames)`` in one rerun ``.rrd`` file, written atomically."""
    import rerun as rr

    from wmgen.data.rerun_log import colourise_bev

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    rec = rr.RecordingStream("wmgen_eval", recording_id=f"{path.resolve()}")
    rec.save(str(tmp))
    try:
        for k, drive, frames in recorded:
            base = f"drives/{drive_name(k, drive)}"
            rec.log(base, rr.TextDocument(
                f"{kind} | scenario {drive['scenario']}, seed {drive['seed']}, appearance {drive['appearance']} | "
                f"{drive['frames']} frames, ended by {drive['end']} | driving score {drive['driving_score']:.3f}, "
                f"route completion {drive['route_completion']:.3f}, infractions {drive['infractions'] or 'none'}"),
                static=True)
            bev = colourise_bev(frames["bev"], frames["route"])
            for t in range(len(frames["speed"])):
                rec.set_time("frame", sequence=t)
                for c, name in enumerate(camera_names):
                    rec.log(f"{base}/camera/{name}", rr.Image(frames["rgb"][t, c]))
                rec.log(f"{base}/bev", rr.Image(bev[t]))
                rec.log(f"{base}/speed", rr.Scalars(float(frames["speed"][t])))
                for i, what in enumerate(("steering", "acceleration")):
                    rec.log(f"{base}/action/policy/{what}", rr.Scalars(float(frames["policy"][t, i])))
                    rec.log(f"{base}/action/applied/{what}", rr.Scalars(float(frames["applied"][t, i])))
                rec.log(f"{base}/push", rr.Scalars(float(frames["push"][t])))
        rec.flush()
    finally:
        rec.disconnect()
    if not tmp.is_file():
        raise OSError(f"{path}: rerun wrote no file")
    os.replace(tmp, path)
    return path

