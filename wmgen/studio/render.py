"""Human-readable pictures of real and decoded frames, and the files they go into.

``frame_panel`` composes one time step as labelled tiles — real camera | decoded RGB |
real BEV | decoded BEV — upscaled (nearest neighbour, so pixels stay honest) to
``size`` pixels high, with the action below as steering/acceleration bars (the
policy's proposal and the applied action when both exist) and a caption. Imagined
(prior) steps have no real frame: their real tiles are grey placeholders and the
decoded tiles carry an "imagined" marker.

All images here are RGB ``uint8`` arrays (H, W, 3). Inputs may be uint8 or float in
[0, 1] (numpy or torch), channels last (H, W, 3) or first (3, H, W); camera inputs may
hold several cameras (NCAM, H, W, 3) / (NCAM, 3, H, W), shown side by side.

``write_video(path, frames, fps)`` writes (N, H, W, 3) frames atomically (temp file with
the same extension, then ``os.replace``); the codec follows the extension: ``.webm`` =
VP8 (plays in Chromium), ``.mp4`` = MPEG-4 Part 2 ``mp4v`` (desktop players; browsers do
not play it). ``write_png`` writes one image atomically. ``read_video`` reads one back.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from wmgen.errors import WmgenError
from wmgen.sim.bev import colorize_bev
from wmgen.sim.disturbance import MAX_STEERING_DEG

BACKGROUND = (24, 24, 28)
TEXT = (235, 235, 235)
PLACEHOLDER = (110, 110, 110)
IMAGINED = (255, 150, 40)  # orange marker of prior (imagined) frames
POLICY_COLOR = (80, 170, 255)
APPLIED_COLOR = (255, 90, 90)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_HEADER = 22  # px of label bar above each tile
_CODECS = {".webm": "VP80", ".mp4": "mp4v"}


def _numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def to_uint8(img) -> np.ndarray:
    """An image (or stack) as uint8 channels-last: float is taken as [0, 1] and clipped;
    a (…, 3, H, W) array (3 in the channel slot, not in the last) is transposed."""
    a = _numpy(img)
    if a.ndim >= 3 and a.shape[-3] in (1, 3) and a.shape[-1] not in (1, 3):
        a = np.moveaxis(a, -3, -1)
    if a.dtype != np.uint8:
        a = (np.clip(a.astype(np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    return np.ascontiguousarray(a)


def upscale(img: np.ndarray, height: int) -> np.ndarray:
    """Nearest-neighbour resize to ``height`` px high, aspect kept."""
    h, w = img.shape[:2]
    width = max(1, round(w * height / h))
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_NEAREST)


def put_text(
    img: np.ndarray, text: str, xy: tuple[int, int], color=TEXT, scale: float = 0.45
) -> None:
    cv2.putText(img, text, xy, _FONT, scale, color, 1, cv2.LINE_AA)


def labelled(tile: np.ndarray, label: str, color=TEXT) -> np.ndarray:
    """``tile`` with a dark header bar holding ``label`` above it."""
    h, w = tile.shape[:2]
    out = np.empty((h + _HEADER, w, 3), np.uint8)
    out[:_HEADER] = BACKGROUND
    out[_HEADER:] = tile
    put_text(out, label, (4, _HEADER - 7), color)
    return out


def placeholder(height: int, width: int, text: str = "imagined: no real frame") -> np.ndarray:
    img = np.full((height, width, 3), PLACEHOLDER, np.uint8)
    (tw, th), _ = cv2.getTextSize(text, _FONT, 0.45, 1)
    put_text(img, text, (max(2, (width - tw) // 2), (height + th) // 2), (225, 225, 225))
    return img


def camera_strip(rgb) -> np.ndarray:
    """(NCAM, H, W, 3) or (H, W, 3) → one (H, NCAM·W, 3) uint8 strip, cameras left to right."""
    a = to_uint8(rgb)
    return np.concatenate(list(a), axis=1) if a.ndim == 4 else a


def _mark_imagined(tile: np.ndarray) -> np.ndarray:
    tile = tile.copy()
    cv2.rectangle(tile, (0, 0), (tile.shape[1] - 1, tile.shape[0] - 1), IMAGINED, 3)
    put_text(tile, "imagined", (6, 18), IMAGINED, 0.5)
    return tile


def _bar(img: np.ndarray, y: int, x0: int, x1: int, value: float, color, thickness: int) -> None:
    """A horizontal bar from the centre of [x0, x1] towards ``value`` in [-1, 1]."""
    mid = (x0 + x1) // 2
    end = round(mid + float(np.clip(value, -1, 1)) * (x1 - x0) / 2)
    cv2.line(img, (mid, y), (end, y), color, thickness)


def action_strip(width: int, policy=None, applied=None) -> np.ndarray:
    """Steering and acceleration bars (centre = 0; left = steer left / brake) for the
    policy's action (blue) and the applied one (red), with their values as text."""
    rows = [("steer", 0), ("accel", 1)]
    img = np.full((22 * len(rows) + 6, width, 3), BACKGROUND, np.uint8)
    x0, x1 = 60, max(120, width // 2)
    for r, (name, i) in enumerate(rows):
        y = 16 + 22 * r
        put_text(img, name, (6, y + 4))
        cv2.line(img, (x0, y), (x1, y), (70, 70, 70), 9)
        cv2.line(img, ((x0 + x1) // 2, y - 7), ((x0 + x1) // 2, y + 7), (150, 150, 150), 1)
        texts = []
        for label, a, color, th in (
            ("policy", policy, POLICY_COLOR, 9),
            ("applied", applied, APPLIED_COLOR, 3),
        ):
            if a is None:
                continue
            v = float(_numpy(a).reshape(-1)[i])
            # steering: positive = left, so the bar grows to the left as on a steering wheel view
            _bar(img, y, x0, x1, -v if i == 0 else v, color, th)
            shown = f"{v * MAX_STEERING_DEG:+.0f} deg" if i == 0 else f"{v:+.2f}"
            texts.append((f"{label} {shown}", color))
        x = x1 + 12
        for text, color in texts:
            put_text(img, text, (x, y + 4), color)
            x += 130
    return img


def frame_panel(
    real_rgb=None,
    decoded_rgb=None,
    real_bev=None,
    decoded_bev=None,
    route=None,
    policy_action=None,
    applied_action=None,
    decoder_name: str = "stylegan",
    imagined: bool = False,
    caption: str = "",
    size: int = 192,
    layout: str = "row",
) -> np.ndarray:
    """One time step as an (H, W, 3) uint8 image (see the module docstring).

    real_rgb / decoded_rgb: camera image(s) ((NCAM,)H,W,3 or (NCAM,)3,H,W; None = a grey
    placeholder); real_bev / decoded_bev: class rasters (Hb, Wb) with ids 0..4 (None =
    placeholder); route (Hb, Wb) {0, 1} is blended into the real BEV; actions are
    [steering, acceleration] in [-1, 1]. ``layout``: "row" (tiles side by side) or
    "column" (tiles stacked, for grids whose columns are time steps).
    """
    if layout not in ("row", "column"):
        raise ValueError(f"layout must be 'row' or 'column', got {layout!r}")
    if real_rgb is None and decoded_rgb is None:
        raise ValueError("frame_panel needs real_rgb or decoded_rgb")
    ref = camera_strip(real_rgb if real_rgb is not None else decoded_rgb)
    cam_w = max(1, round(ref.shape[1] * size / ref.shape[0]))
    tiles = []
    real_cam = (
        upscale(camera_strip(real_rgb), size) if real_rgb is not None else placeholder(size, cam_w)
    )
    tiles.append(labelled(real_cam, "real camera"))
    if decoded_rgb is not None:
        dec = upscale(camera_strip(decoded_rgb), size)
        tiles.append(
            labelled(
                _mark_imagined(dec) if imagined else dec,
                f"decoded RGB ({decoder_name})",
                IMAGINED if imagined else TEXT,
            )
        )
    if real_bev is not None:
        bev_img = colorize_bev(_numpy(real_bev), None if route is None else _numpy(route))
        tiles.append(labelled(upscale(bev_img, size), "real BEV"))
    elif decoded_bev is not None:
        tiles.append(labelled(placeholder(size, size), "real BEV"))
    if decoded_bev is not None:
        dec_bev = upscale(colorize_bev(_numpy(decoded_bev)), size)
        tiles.append(
            labelled(
                _mark_imagined(dec_bev) if imagined else dec_bev,
                "decoded BEV",
                IMAGINED if imagined else TEXT,
            )
        )
    body = _concat(tiles, axis=1 if layout == "row" else 0, gap=4)
    parts = [body]
    if policy_action is not None or applied_action is not None:
        parts.append(action_strip(body.shape[1], policy_action, applied_action))
    if caption:
        bar = np.full((20, body.shape[1], 3), BACKGROUND, np.uint8)
        put_text(bar, caption, (6, 14), IMAGINED if imagined else TEXT)
        parts.append(bar)
    return _concat(parts, axis=0, gap=0)


def _concat(images: Sequence[np.ndarray], axis: int, gap: int) -> np.ndarray:
    """Concatenate along ``axis`` (1 = side by side), padding the other axis with background."""
    other = 1 - axis
    extent = max(im.shape[other] for im in images)
    out = []
    for i, im in enumerate(images):
        pad = [(0, 0), (0, 0), (0, 0)]
        pad[other] = (0, extent - im.shape[other])
        out.append(np.pad(im, pad, constant_values=0) if extent != im.shape[other] else im)
        if gap and i + 1 < len(images):
            shape = [0, 0, 3]
            shape[axis], shape[other] = gap, extent
            out.append(np.full(shape, BACKGROUND, np.uint8))
    return np.concatenate(out, axis=axis)


def grid(images: Sequence[np.ndarray], columns: int, gap: int = 6) -> np.ndarray:
    """Tile images row-major into ``columns`` columns (uneven sizes are padded)."""
    if not images:
        raise ValueError("grid needs at least one image")
    columns = max(1, min(columns, len(images)))
    rows = [
        _concat(images[i : i + columns], axis=1, gap=gap) for i in range(0, len(images), columns)
    ]
    return _concat(rows, axis=0, gap=gap)


def _even(frame: np.ndarray, h: int, w: int) -> np.ndarray:
    if frame.shape[:2] == (h, w):
        return frame
    return np.pad(frame, [(0, h - frame.shape[0]), (0, w - frame.shape[1]), (0, 0)])


@contextlib.contextmanager
def _quiet_stderr():
    """Silence file descriptor 2 for a moment (isOpened is still checked after it)."""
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


def write_video(path: str | os.PathLike, frames, fps: float = 10.0) -> Path:
    """Write frames (N, H, W, 3) RGB (uint8, or float in [0, 1]) to ``.webm`` (VP8) or ``.mp4``
    (mp4v), atomically. Odd sizes are padded by one pixel (the codecs need even sizes)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _CODECS:
        raise WmgenError(
            f"{path}: unsupported video extension {suffix!r}; use one of {sorted(_CODECS)}"
        )
    frames = [to_uint8(f) for f in frames]
    if not frames:
        raise WmgenError(f"{path}: no frames to write")
    shapes = {f.shape for f in frames}
    if len(shapes) != 1 or frames[0].ndim != 3 or frames[0].shape[2] != 3:
        raise WmgenError(f"{path}: frames must all be (H, W, 3), got shapes {sorted(shapes)}")
    h, w = frames[0].shape[:2]
    h2, w2 = h + h % 2, w + w % 2
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(
        f".{path.stem}.{os.getpid()}.tmp{suffix}"
    )  # same extension: cv2 picks the container by it
    with _quiet_stderr():  # FFmpeg prints a harmless VP80 tag warning as the writer opens
        writer = cv2.VideoWriter(
            str(tmp), cv2.VideoWriter_fourcc(*_CODECS[suffix]), float(fps), (w2, h2)
        )
    if not writer.isOpened():
        tmp.unlink(missing_ok=True)
        raise WmgenError(
            f"{path}: OpenCV cannot open a {_CODECS[suffix]} video writer on this system"
        )
    try:
        for f in frames:
            writer.write(cv2.cvtColor(_even(f, h2, w2), cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    if not tmp.is_file() or tmp.stat().st_size == 0:
        tmp.unlink(missing_ok=True)
        raise WmgenError(f"{path}: OpenCV wrote no data ({_CODECS[suffix]} codec)")
    os.replace(tmp, path)
    return path


def read_video(path: str | os.PathLike) -> np.ndarray:
    """All frames of a video as (N, H, W, 3) uint8 RGB."""
    cap = cv2.VideoCapture(str(path))
    frames = []
    try:
        while True:
            ok, f = cap.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
    finally:
        cap.release()
    if not frames:
        raise WmgenError(f"{path}: no frames could be read (missing or not a video)")
    return np.stack(frames)


def write_png(path: str | os.PathLike, image) -> Path:
    """Write an RGB image (H, W, 3) to ``path`` (.png) atomically."""
    path = Path(path)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(to_uint8(image), cv2.COLOR_RGB2BGR))
    if not ok:
        raise WmgenError(f"{path}: PNG encoding failed")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(buf.tobytes())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path
