"""Pictures and motion for the viewer: colourised frames, side-by-side panels, the ego path.

Images are (H, W, 3) uint8 RGB. Decoded camera frames arrive as (NCAM, H, W, 3)
and are tiled left to right; BEV class rasters (Hb, Wb) with ids 0..4 become the
simulator's palette (``wmgen.sim.bev.colorize_bev``).

The imagined ego path is not decoded from pixels: it integrates the imagined
*actions* with highway-env's kinematic bicycle model (the simulator's own
``Vehicle.step``): front-wheel angle δ = steering × 45°, slip β = atan(tan δ / 2),
x += v cos(ψ + β) dt, y += v sin(ψ + β) dt, ψ += v sin β / (L / 2) dt,
v += acceleration × 5 m/s² × dt, with L = 5 m, dt = 0.1 s and v clipped to
[0, 40] m/s. Poses are (x, y, yaw) in the world frame W (x forward along the
road, y left, yaw counter-clockwise, see ``wmgen.sim.config``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from wmgen.sim.config import BEV_CLASSES, BEVConfig

DT = 0.1  # s, the simulator's step (10 Hz)
VEHICLE_LENGTH = 5.0  # m, highway-env Vehicle.LENGTH
MAX_STEERING_RAD = math.pi / 4  # steering action 1 = 45° front-wheel angle
ACCELERATION_RANGE = 5.0  # acceleration action 1 = 5 m/s²
MAX_SPEED = 40.0  # m/s, highway-env Vehicle.MAX_SPEED


def bicycle_step(pose: np.ndarray, speed: float, action: np.ndarray) -> tuple[np.ndarray, float]:
    """One 0.1 s step of the kinematic bicycle: (x, y, yaw) and speed after ``action``
    = [steering, acceleration] in [-1, 1] (wmgen convention: positive steering = left)."""
    delta = float(np.clip(action[0], -1, 1)) * MAX_STEERING_RAD
    beta = math.atan(0.5 * math.tan(delta))
    x, y, yaw = (float(v) for v in pose)
    x += speed * math.cos(yaw + beta) * DT
    y += speed * math.sin(yaw + beta) * DT
    yaw += speed * math.sin(beta) / (VEHICLE_LENGTH / 2) * DT
    speed = float(
        np.clip(speed + float(np.clip(action[1], -1, 1)) * ACCELERATION_RANGE * DT, 0.0, MAX_SPEED)
    )
    return np.array([x, y, yaw], dtype=np.float64), speed


def to_ego_frame(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """World poses (N, 3) into the ego frame of ``origin`` (3,): (N, 2) x forward, y left [m]."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    c, s = math.cos(origin[2]), math.sin(origin[2])
    dx, dy = poses[:, 0] - origin[0], poses[:, 1] - origin[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def colour_bev(labels: np.ndarray, route: np.ndarray | None = None) -> np.ndarray:
    """(Hb, Wb) class ids (clipped to the known classes) -> (Hb, Wb, 3) uint8."""
    from wmgen.sim.bev import colorize_bev

    return colorize_bev(np.clip(np.asarray(labels), 0, len(BEV_CLASSES) - 1), route)


SCAN_RATE_FULL = 10.0  # m/s of range rate drawn at full colour
SCAN_FREE, SCAN_EGO = 70, (60, 200, 90)


def colour_scan(planes: np.ndarray, ego_cell: tuple[int, int] | None = None) -> np.ndarray:
    """A range scan in the grid (3, Gh, Gw): return (probability), free space, range rate [m/s]
    → (Gh, Gw, 3) uint8, farthest row on top as in the BEV. Unknown cells are black, free space
    grey, a return white, turning red as it closes and blue as it draws away; the ego's cell green."""
    p = np.clip(planes[0], 0.0, 1.0)[..., None]
    free = np.clip(planes[1], 0.0, 1.0)[..., None] * SCAN_FREE
    closing = np.clip(-planes[2] / SCAN_RATE_FULL, 0.0, 1.0)[..., None]
    away = np.clip(planes[2] / SCAN_RATE_FULL, 0.0, 1.0)[..., None]
    hit = 255.0 - 200.0 * np.concatenate([away, closing + away, closing], -1)
    img = free * (1.0 - p) + hit * p
    img = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    if ego_cell is not None:
        img[ego_cell] = SCAN_EGO
    return img


def upscale_nearest(img: np.ndarray, factor: int) -> np.ndarray:
    """Each pixel as a factor × factor block (crisp class rasters in the 3D scene)."""
    return np.ascontiguousarray(np.repeat(np.repeat(img, factor, axis=0), factor, axis=1))


TITLE_SCALE = 0.45  # cv2 font scale of tile titles (studio.render's label size)
TITLE_LINE = 16  # px per title line
TITLE_BACKGROUND = (24, 24, 28)  # studio.render's header colour
TITLE_TEXT = (235, 235, 235)


def wrap_title(text: str, width: int, scale: float = TITLE_SCALE) -> list[str]:
    """``text`` split at spaces into lines that fit ``width`` px; a word longer than a line is
    cut into pieces that fit, so no line is ever clipped. cv2's font is ASCII: "·" becomes "-"."""
    text = text.replace("·", "-").encode("ascii", "replace").decode()

    def fits(line: str) -> bool:
        return cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] <= width - 8

    lines: list[str] = []
    for word in text.split():
        while not fits(word) and len(word) > 1:  # a long word: the longest head that fits,
            heads = [
                j for j in range(1, len(word)) if fits(word[:j])
            ]  # ending at / or - if one does
            breaks = [j for j in heads if word[j - 1] in "/-"]
            k = max(breaks or heads or [1])
            if lines and fits(f"{lines[-1]} {word[:k]}"):
                lines[-1] = f"{lines[-1]} {word[:k]}"
            else:
                lines.append(word[:k])
            word = word[k:]
        if lines and fits(f"{lines[-1]} {word}"):
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    return lines or [""]


def titled(tile: np.ndarray, title: str | Sequence[str], lines: int | None = None) -> np.ndarray:
    """``tile`` under a dark header holding ``title`` (a str, or one str per line), each line
    wrapped to the tile's width; ``lines`` pads the header to that many lines (tiles of a row
    share one height)."""
    parts = [title] if isinstance(title, str) else list(title)
    text = [ln for part in parts for ln in wrap_title(part, tile.shape[1])]
    n = max(len(text), lines or 0)
    header = np.full((n * TITLE_LINE + 6, tile.shape[1], 3), TITLE_BACKGROUND, np.uint8)
    for k, line in enumerate(text):
        cv2.putText(
            header,
            line,
            (4, TITLE_LINE * (k + 1)),
            cv2.FONT_HERSHEY_SIMPLEX,
            TITLE_SCALE,
            TITLE_TEXT,
            1,
            cv2.LINE_AA,
        )
    return np.concatenate([header, tile], axis=0)


def title_lines(title: str | Sequence[str], width: int) -> int:
    """How many header lines ``titled`` needs for ``title`` on a tile ``width`` px wide."""
    parts = [title] if isinstance(title, str) else list(title)
    return sum(len(wrap_title(part, width)) for part in parts)


def tile_row(
    real: np.ndarray | None,
    decoded: Sequence[tuple[np.ndarray, str | Sequence[str]]],
    height: int,
    what: str,
    truth: np.ndarray | str | None = None,
) -> np.ndarray:
    """Real | each decoded picture (with its title) [| truth], upscaled to ``height`` px, each
    under a full title (wrapped, never clipped). A missing real frame (imagination past the
    recording) is a grey placeholder; ``truth`` is the simulator's frame, or a str saying why
    there is none (shown on a placeholder)."""
    from wmgen.studio.render import grid, placeholder, upscale

    pictures = [(upscale(img, height), title) for img, title in decoded]
    width = pictures[0][0].shape[1]
    real_tile = (
        upscale(real, height) if real is not None else placeholder(height, width, "no real frame")
    )
    tiles = [(real_tile, f"real {what}"), *pictures]
    if truth is not None:
        sim = (
            placeholder(height, width, truth) if isinstance(truth, str) else upscale(truth, height)
        )
        tiles.append((sim, f"simulator {what}"))
    lines = max(title_lines(title, tile.shape[1]) for tile, title in tiles)
    return grid([titled(tile, title, lines) for tile, title in tiles], columns=len(tiles), gap=4)


def pair(
    real: np.ndarray | None,
    decoded: np.ndarray,
    height: int,
    what: str,
    decoder: str,
    truth: np.ndarray | str | None = None,
) -> np.ndarray:
    """Real | decoded side by side (``tile_row`` with one decoded picture titled
    "decoded <what>" and the decoder's name)."""
    return tile_row(real, [(decoded, [f"decoded {what}", decoder])], height, what, truth)


def draw_path(
    bev_rgb: np.ndarray, bev_cfg: BEVConfig, path_xy: np.ndarray, colour=(255, 0, 255)
) -> np.ndarray:
    """Draw an ego-frame path (N, 2) [m] onto a colourised BEV of the geometry ``bev_cfg``."""
    out = np.ascontiguousarray(bev_rgb).copy()
    if len(path_xy) < 2:
        return out
    px = bev_cfg.ego_to_pixel(path_xy) * (out.shape[0] / bev_cfg.size)
    cv2.polylines(out, [np.round(px).astype(np.int32)], False, colour, 1, cv2.LINE_AA)
    return out


def encode_jpeg(img: np.ndarray, quality: int = 80) -> bytes:
    """RGB uint8 -> JPEG bytes (what viser streams; the benchmark times it)."""
    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()
