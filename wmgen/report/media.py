"""Pictures for the report: real-beside-decoded panels and imagined-rollout clips.

Inputs are numpy: camera images (H, W, 3) uint8, BEV class rasters (Hb, Wb) uint8/int.
Every tile of a still panel is upscaled (nearest neighbour) to ``TILE`` pixels high so that
small sensors stay readable, every tile of a clip to ``clip_tile(native)``: at least
``CLIP_TILE`` and at least twice the sensor's own size, since a clip plays past too fast to
study small; tiles are separated by a 2-pixel white gutter. Outputs are (H, W, 3) uint8 RGB
images and (N, H, W, 3) clips.
"""

from __future__ import annotations

import numpy as np

TILE = 128
CLIP_TILE = 256  # a 64-px sensor's clip tile is 4× its size: a 2-tile clip is 514 px wide
_GUTTER = 2


def clip_tile(*native: int) -> int:
    """Tile height of a clip whose tiles are ``native`` pixels high (camera, BEV, ...)."""
    return max(CLIP_TILE, 2 * max(native))


def _tile(img: np.ndarray, size: int = TILE) -> np.ndarray:
    import cv2

    img = np.ascontiguousarray(img, dtype=np.uint8)
    h, w = img.shape[:2]
    return cv2.resize(img, (max(1, round(w * size / h)), size), interpolation=cv2.INTER_NEAREST)


def bev_rgb(bev: np.ndarray, route: np.ndarray | None = None) -> np.ndarray:
    from wmgen.sim.bev import colorize_bev

    return colorize_bev(np.asarray(bev, dtype=np.int64), route)


def hstack(tiles: list[np.ndarray]) -> np.ndarray:
    """Tiles of equal height side by side with white gutters."""
    h = tiles[0].shape[0]
    gutter = np.full((h, _GUTTER, 3), 255, np.uint8)
    parts: list[np.ndarray] = []
    for i, t in enumerate(tiles):
        if i:
            parts.append(gutter)
        parts.append(t)
    return np.concatenate(parts, axis=1)


def real_decoded_panel(
    real_rgb: np.ndarray, dec_rgb: np.ndarray, real_bev: np.ndarray, dec_bev: np.ndarray,
    route: np.ndarray | None = None,
) -> np.ndarray:
    """real camera | decoded camera | real BEV | decoded BEV (one frame, first camera)."""
    return hstack([_tile(real_rgb), _tile(dec_rgb), _tile(bev_rgb(real_bev, route)), _tile(bev_rgb(dec_bev))])


def imagined_panel(dec_rgb: np.ndarray, dec_bev: np.ndarray, marker: bool = False, size: int = TILE) -> np.ndarray:
    """decoded camera | decoded BEV of one imagined step, tiles ``size`` pixels high; ``marker``
    draws a red frame (e.g. the push is active or a collision is predicted)."""
    img = hstack([_tile(dec_rgb, size), _tile(bev_rgb(dec_bev), size)])
    if marker:
        img = img.copy()
        img[:3], img[-3:], img[:, :3], img[:, -3:] = (230, 40, 40), (230, 40, 40), (230, 40, 40), (230, 40, 40)
    return img


def even(img: np.ndarray) -> np.ndarray:
    """Pad to even height and width (VP8 wants even frame sizes)."""
    h, w = img.shape[:2]
    return np.pad(img, ((0, h % 2), (0, w % 2), (0, 0)), constant_values=255)


def to_uint8_images(rgb: np.ndarray) -> np.ndarray:
    """Decoded camera frames (T, 3, H, W) in [0, 1] float to (T, H, W, 3) uint8."""
    return (np.clip(np.asarray(rgb), 0.0, 1.0).transpose(0, 2, 3, 1) * 255.0 + 0.5).astype(np.uint8)


def imagined_vs_simulated_panel(im_rgb: np.ndarray, sim_rgb: np.ndarray, im_bev: np.ndarray, sim_bev: np.ndarray,
                                marker: bool = False) -> np.ndarray:
    """imagined camera | simulated camera | imagined BEV | simulated BEV of one clip frame, tiles
    ``clip_tile`` high; ``marker`` draws a red frame (e.g. the simulator crashed)."""
    size = clip_tile(im_rgb.shape[0], np.asarray(im_bev).shape[0])
    img = hstack([_tile(im_rgb, size), _tile(sim_rgb, size), _tile(bev_rgb(im_bev), size),
                  _tile(bev_rgb(sim_bev), size)])
    if marker:
        img = img.copy()
        img[:3], img[-3:], img[:, :3], img[:, -3:] = (230, 40, 40), (230, 40, 40), (230, 40, 40), (230, 40, 40)
    return img
