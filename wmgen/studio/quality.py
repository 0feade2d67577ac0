"""Reconstruction quality of decoded frames against real ones.

Images are float in [0, 1] (uint8 inputs are divided by 255), numpy or torch, channels
last (…, H, W, C) unless ``channel_axis`` says otherwise.

* ``psnr`` — 10·log10(1 / MSE) in dB, data range 1, over all the pixels given. Identical
  images have MSE 0 (infinite PSNR): the value is capped at ``max_db`` (100 dB by default,
  so summaries stay finite JSON); ``max_db=None`` returns ``inf``.
* ``ssim`` — the structural similarity of Wang et al. 2004: an 11×11 Gaussian window
  (σ = 1.5; smaller for images under 11 px), C1 = (0.01)², C2 = (0.03)², computed per
  channel over the valid window positions and averaged over channels, positions and
  leading dimensions. Identical images give 1.
* ``bev_iou`` — per-class IoU = |pred ∩ target| / |pred ∪ target| summed over every
  pixel given (all frames pooled); a class absent from both is ``None``; mIoU is the
  mean over the classes present in the target or the prediction.
* ``temporal_consistency`` — mean |(d_{t+1} − d_t) − (r_{t+1} − r_t)| over time (axis 0)
  and pixels: how far the decoded frame-to-frame change departs from the real one. 0 =
  the decoded video changes exactly as the real one; a decoder that flickers or freezes
  while the scene moves scores higher. Same units as the images (0..1).

* ``sharpness`` — the decoded frames' high-frequency energy over the real ones': the mean
  squared response of the 3×3 Laplacian to the grey image (mean of the channels), pooled
  over every frame and camera given, decoded divided by real. 1 = as much fine detail as the
  real frames; a blurry decoder (regression to the mean) scores below 1, one that adds noise
  or false texture above. It says nothing about whether the detail is in the right place
  (PSNR and SSIM do); it is what "visibly sharper" means, measured.

``reconstruction_metrics`` applies all of them to a real/decoded episode pair.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F


def _float(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    return a.astype(np.float64) / 255.0 if a.dtype == np.uint8 else a.astype(np.float64)


def psnr(pred, target, max_db: float | None = 100.0) -> float:
    """PSNR in dB (data range 1) of ``pred`` against ``target`` (same shape); see module doc."""
    p, t = _float(pred), _float(target)
    if p.shape != t.shape:
        raise ValueError(f"psnr: shapes differ: {p.shape} vs {t.shape}")
    mse = float(np.mean((p - t) ** 2))
    value = math.inf if mse == 0 else 10.0 * math.log10(1.0 / mse)
    return value if max_db is None else min(value, max_db)


def _gaussian_window(size: int, sigma: float) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return g[:, None] @ g[None, :]  # (size, size), sums to 1


def ssim(pred, target, channel_axis: int = -1, window: int = 11, sigma: float = 1.5) -> float:
    """Mean SSIM of ``pred`` against ``target`` (…, H, W, C) in [0, 1]; see module doc."""
    p, t = _float(pred), _float(target)
    if p.shape != t.shape:
        raise ValueError(f"ssim: shapes differ: {p.shape} vs {t.shape}")
    if p.ndim < 3:
        raise ValueError(f"ssim: expected (..., H, W, C) images, got shape {p.shape}")
    p, t = np.moveaxis(p, channel_axis, -1), np.moveaxis(t, channel_axis, -1)
    h, w, c = p.shape[-3:]
    size = min(window, h, w)
    size -= 1 - size % 2  # odd
    sig = sigma * size / window

    # (N, H, W, C) -> (N*C, 1, H, W): every channel of every image filtered on its own
    def planes(a: np.ndarray) -> torch.Tensor:
        a = a.reshape(-1, h, w, c).transpose(0, 3, 1, 2).reshape(-1, 1, h, w)
        return torch.from_numpy(np.ascontiguousarray(a))

    x, y = planes(p), planes(t)
    k = _gaussian_window(size, sig)[None, None]

    def blur(a: torch.Tensor) -> torch.Tensor:
        return F.conv2d(a, k)  # valid positions only

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return float(s.mean())


def bev_iou(pred, target, classes: Sequence[str] | int) -> dict:
    """Per-class IoU and mIoU of class rasters ``pred`` vs ``target`` (same shape, int ids).

    Returns {"per_class": {name: IoU or None}, "miou": mean over present classes (or None
    when no class is present, which cannot happen for non-empty inputs)}.
    """
    p, t = np.asarray(_int(pred)), np.asarray(_int(target))
    if p.shape != t.shape:
        raise ValueError(f"bev_iou: shapes differ: {p.shape} vs {t.shape}")
    names = [f"class_{i}" for i in range(classes)] if isinstance(classes, int) else list(classes)
    per_class: dict[str, float | None] = {}
    for i, name in enumerate(names):
        pi, ti = p == i, t == i
        union = int(np.count_nonzero(pi | ti))
        per_class[name] = None if union == 0 else int(np.count_nonzero(pi & ti)) / union
    present = [v for v in per_class.values() if v is not None]
    return {"per_class": per_class, "miou": float(np.mean(present)) if present else None}


def _int(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x).astype(np.int64)


def temporal_consistency(decoded, real) -> float:
    """Mean |(d_{t+1} − d_t) − (r_{t+1} − r_t)| over axis 0 (time); needs T >= 2."""
    d, r = _float(decoded), _float(real)
    if d.shape != r.shape:
        raise ValueError(f"temporal_consistency: shapes differ: {d.shape} vs {r.shape}")
    if d.shape[0] < 2:
        raise ValueError(f"temporal_consistency needs at least 2 frames, got {d.shape[0]}")
    return float(np.mean(np.abs(np.diff(d, axis=0) - np.diff(r, axis=0))))


def _laplacian_energy(images: np.ndarray) -> float:
    """Mean squared 3×3 Laplacian response of the grey version of (…, H, W, C) images."""
    g = images.mean(axis=-1)
    lap = (g[..., :-2, 1:-1] + g[..., 2:, 1:-1] + g[..., 1:-1, :-2] + g[..., 1:-1, 2:]
           - 4.0 * g[..., 1:-1, 1:-1])
    return float(np.mean(np.square(lap, dtype=np.float64)))


def sharpness(decoded, real) -> float | None:
    """High-frequency energy of ``decoded`` over that of ``real`` (same shape, (…, H, W, C));
    None when the real images have none (flat)."""
    d, r = _float(decoded), _float(real)
    if d.shape != r.shape:
        raise ValueError(f"sharpness: shapes differ: {d.shape} vs {r.shape}")
    if d.shape[-2] < 3 or d.shape[-3] < 3:
        raise ValueError(f"sharpness needs images of at least 3×3 pixels, got {d.shape}")
    real_energy = _laplacian_energy(r)
    return None if real_energy == 0.0 else _laplacian_energy(d) / real_energy


def reconstruction_metrics(
    real_rgb, decoded_rgb, real_bev, decoded_bev, classes: Sequence[str]
) -> dict:
    """All metrics for one episode: real_rgb / decoded_rgb (T, NCAM, H, W, 3) in [0, 1] or
    uint8, real_bev / decoded_bev (T, Hb, Wb) class ids.

    PSNR and SSIM are means over frames of the per-frame values (each frame pooled over its
    cameras); temporal consistency is None for a single frame.
    """
    r, d = _float(real_rgb), _float(decoded_rgb)
    if r.shape != d.shape:
        raise ValueError(f"real and decoded RGB differ in shape: {r.shape} vs {d.shape}")
    iou = bev_iou(decoded_bev, real_bev, classes)
    return {
        "psnr_db": float(np.mean([psnr(d[i], r[i]) for i in range(len(r))])),
        "ssim": float(np.mean([ssim(d[i], r[i]) for i in range(len(r))])),
        "bev_miou": iou["miou"],
        "bev_iou": iou["per_class"],
        "temporal_consistency": temporal_consistency(d, r) if len(r) >= 2 else None,
        "sharpness": sharpness(d, r),
        "frames": len(r),
    }


def mean_metrics(rows: Sequence[dict], extra: Sequence[str] = ()) -> dict:
    """Mean of each numeric metric over episodes (per-class IoU too; None values skipped), and
    of the scalar keys ``extra`` that a caller adds to its rows."""
    out: dict = {}
    for key in ("psnr_db", "ssim", "bev_miou", "temporal_consistency", "sharpness", "decode_fps", *extra):
        vals = [r[key] for r in rows if r.get(key) is not None]
        out[key] = float(np.mean(vals)) if vals else None
    names = dict.fromkeys(n for r in rows for n in (r.get("bev_iou") or {}))  # class order kept
    out["bev_iou"] = {}
    for n in names:
        vals = [r["bev_iou"][n] for r in rows if (r.get("bev_iou") or {}).get(n) is not None]
        out["bev_iou"][n] = float(np.mean(vals)) if vals else None
    out["frames"] = int(sum(r.get("frames", 0) for r in rows))
    return out
