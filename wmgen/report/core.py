"""What the report takes from the studio core, plus its own small helpers: PSNR/mIoU,
and PNG/WebM encoding into data URIs.

Real episodes (``RealEpisode``: rgb (T, NCAM, H, W, 3) uint8, bev (T, Hb, Wb) uint8 class
ids, ...), warm-up, imagination under action scripts and decoding come from
``wmgen.studio``. ``PUSH_SCRIPTS`` are the counterfactual pushes the report imagines, in
the studio's action-script grammar.
"""

from __future__ import annotations

import base64
import contextlib
import importlib
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from wmgen.studio.decoding import decode_latents, resolve_decoder  # noqa: F401
from wmgen.studio.episodes import (  # noqa: F401
    RealEpisode,
    check_model_shapes,
    check_sensors,
    drive_fresh,
    load_recorded,
    model_batch,
    recorded_drives,
)
from wmgen.studio.imagine import imagine, parse_action_script, require_prior, warm_up  # noqa: F401

PUSH_SCRIPTS = {
    # the paper's push: 30° for 3 frames at 10 Hz, then the policy takes over
    "left": "push:30@0-2",
    "right": "push:-30@0-2",
    "brake": "brake@0-5",  # full braking (-5 m/s²) for 0.6 s
    "hold": "policy",  # no push: the policy holds its course
}
PUSH_STEPS = {"left": 3, "right": 3, "brake": 6, "hold": 0}  # imagined steps the push lasts


def studio(module: str, name: str):
    """``wmgen.studio.<module>.<name>`` if the studio provides it, else None."""
    try:
        mod = importlib.import_module(f"wmgen.studio.{module}")
    except ImportError:
        return None
    return getattr(mod, name, None)


# ----------------------------------------------------------------------------- quality


def psnr(pred: np.ndarray, target: np.ndarray) -> float:
    """PSNR [dB] of two uint8 (or [0, 255] float) images of the same shape."""
    mse = float(np.mean((np.asarray(pred, np.float64) - np.asarray(target, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


def bev_miou(pred: np.ndarray, target: np.ndarray, classes: int) -> tuple[float, list[float | None]]:
    """(mIoU over the classes present in either raster, per-class IoU or None if absent)."""
    ious: list[float | None] = []
    for c in range(classes):
        p, t = pred == c, target == c
        union = np.logical_or(p, t).sum()
        ious.append(None if union == 0 else float(np.logical_and(p, t).sum() / union))
    present = [v for v in ious if v is not None]
    return (float(np.mean(present)) if present else 0.0), ious


# ----------------------------------------------------------------------------- encoding


def png_data_uri(img: np.ndarray) -> str:
    """An (H, W, 3) uint8 RGB image as a data:image/png;base64 URI."""
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


@contextlib.contextmanager
def _quiet_stderr():
    """Silence file descriptor 2 for a moment: FFmpeg prints a harmless tag warning for VP8
    in WebM when the writer opens (the file is fine; ``isOpened`` is still checked)."""
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # captured stderr (pytest): nothing to silence
        yield
        return
    sys.stderr.flush()
    saved, null = os.dup(fd), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(null)


def webm_bytes(frames: np.ndarray, fps: int = 10) -> bytes:
    """(N, H, W, 3) uint8 RGB frames encoded as a VP8 WebM (plays in browsers)."""
    import cv2

    frames = np.asarray(frames)
    h, w = frames.shape[1:3]
    with tempfile.TemporaryDirectory(prefix="wmgen-report-") as tmp:
        path = os.path.join(tmp, "clip.webm")
        with _quiet_stderr():
            writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"VP80"), float(fps), (w, h))
        if not writer.isOpened():
            raise RuntimeError("OpenCV could not open a VP8 WebM writer (opencv-python-headless needed)")
        for f in frames:
            writer.write(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR))
        writer.release()
        return Path(path).read_bytes()


def webm_data_uri(frames: np.ndarray, fps: int = 10) -> str:
    return "data:video/webm;base64," + base64.b64encode(webm_bytes(frames, fps)).decode("ascii")


def upscale(img: np.ndarray, scale: int) -> np.ndarray:
    """Nearest-neighbour upscale of an (H, W, 3) image by an integer factor."""
    return np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)
