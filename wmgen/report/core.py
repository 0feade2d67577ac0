"""What the report takes from the studio core, plus its own small helpers: PSNR/mIoU,
and PNG/WebM encoding into data URIs.

Real episodes (``RealEpisode``: rgb (T, NCAM, H, W, 3) uint8, bev (T, Hb, Wb) uint8 class
ids, ...), warm-up, imagination under action scripts and decoding come from
``wmgen.studio``. ``PUSH_SCRIPTS`` are the counterfactual pushes the report imagines, in
the studio's action-script grammar.
"""

from __future__ import annotations

import base64
import tempfile
from pathlib import Path

import numpy as np

from wmgen.studio.decoding import decode_latents, reference_frame, resolve_decoder  # noqa: F401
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


# ----------------------------------------------------------------------------- encoding


def png_data_uri(img: np.ndarray) -> str:
    """An (H, W, 3) uint8 RGB image as a data:image/png;base64 URI."""
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def webm_bytes(frames: np.ndarray, fps: int = 10) -> bytes:
    """(N, H, W, 3) uint8 RGB frames encoded as a VP8 WebM (plays in browsers)."""
    from wmgen.studio.render import write_video

    with tempfile.TemporaryDirectory(prefix="wmgen-report-") as tmp:
        return write_video(Path(tmp) / "clip.webm", frames, fps).read_bytes()


def webm_data_uri(frames: np.ndarray, fps: int = 10) -> str:
    return "data:video/webm;base64," + base64.b64encode(webm_bytes(frames, fps)).decode("ascii")


def clip_item(frames: np.ndarray, native: int, caption: str, fps: int = 10) -> dict:
    """A clip for the page: its WebM data URI, its frame size (the size the page shows it at) and
    ``native``, the sensor's own tile height in pixels (``media.clip_tile`` makes tiles >= 2x that)."""
    return {"uri": webm_data_uri(frames, fps), "width": int(frames.shape[2]), "height": int(frames.shape[1]),
            "native": int(native), "caption": caption}
