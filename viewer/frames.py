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


def upscale_nearest(img: np.ndarray, factor: int) -> np.ndarray:
    """Each pixel as a factor × factor block (crisp class rasters in the 3D scene)."""
    return np.ascontiguousarray(np.repeat(np.repeat(img, factor, axis=0), factor, axis=1))


def pair(
    real: np.ndarray | None,
    decoded: np.ndarray,
    height: int,
    what: str,
    decoder: str,
    truth: np.ndarray | str | None = None,
) -> np.ndarray:
    """Real | decoded side by side, each labelled and upscaled to ``height`` px (studio.render
    tiles); a missing real frame (imagination past the recording) is a grey placeholder.
    ``truth``, when given, is a third tile: the simulator's frame, or a str saying why there
    is none (shown on a placeholder)."""
    from wmgen.studio.render import grid, labelled, placeholder, upscale

    dec = upscale(decoded, height)
    real_tile = (
        upscale(real, height)
        if real is not None
        else placeholder(height, dec.shape[1], "no real frame")
    )
    tiles = [labelled(real_tile, f"real {what}"), labelled(dec, f"decoded {what} ({decoder})")]
    if truth is not None:
        if isinstance(truth, str):
            sim = placeholder(height, dec.shape[1], truth)
        else:
            sim = upscale(truth, height)
        tiles.append(labelled(sim, f"simulator {what}"))
    return grid(tiles, columns=len(tiles), gap=4)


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
