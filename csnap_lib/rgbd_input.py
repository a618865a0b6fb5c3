"""The RGB-D input an image-level prediction accepts, checked and resized (notebook ``08``).

:func:`check_rgbd` turns the inputs that used to give silent wrong answers (depth in millimetres, a float image
in 0-255, a transposed camera matrix) into errors that say how to fix them; :func:`_resize` brings an image to
the network's resolution. ``inference.Predictor`` calls both, and ``inference`` re-exports :func:`check_rgbd`.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

DEPTH_MEDIAN_RANGE_M = (0.15, 20.0)
"""The median depth (m) of the valid pixels :func:`check_rgbd` accepts; outside it the units are wrong."""


def _rgb_hint(rgb: np.ndarray) -> str:
    """How to turn a non-uint8 image into uint8 0-255: scaled from [0, 1], or rounded when already 0-255."""
    if np.issubdtype(rgb.dtype, np.floating) and np.nanmax(rgb) > 1.0:
        return "its values run to 255, so round it: np.clip(img, 0, 255).round().astype(np.uint8)"
    if np.issubdtype(rgb.dtype, np.floating):
        return "convert a float image in [0, 1] with (img * 255).round().astype(np.uint8)"
    return "convert it with np.clip(img, 0, 255).astype(np.uint8)"


def _depth_unit_hint(depth: np.ndarray) -> str:
    """The conversion to metres (centimetres or millimetres) that puts the median depth nearest 1 m."""
    d = np.asarray(depth, dtype=np.float64)
    valid = d[np.isfinite(d) & (d > 0)]
    med = float(np.median(valid)) if valid.size else 0.0
    if med <= 0:
        return "expected metres"
    unit, div = min((("centimetres", 100), ("millimetres", 1000)), key=lambda u: abs(np.log10(med / u[1])))
    return (f"it looks like {unit}: depth_m = depth.astype(np.float32) / {div} "
            f"(median {med / div:.2f} m)")


def _negative_depth_hint(depth: np.ndarray) -> str:
    if (depth <= 0).all():
        return "every value is <= 0: the sign is flipped (use -depth)"
    return "mark missing pixels with 0 (or NaN), e.g. depth[depth < 0] = 0"


def _check_intrinsics(K) -> np.ndarray:
    """``K`` as a float64 pinhole matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, or a ValueError."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K: expected a finite 3x3 intrinsics matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "
                         f"got {K.tolist()}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0], rtol=0, atol=1e-9):
        hint = ("; it looks transposed (cx, cy in the last row): pass K.T"
                if abs(K[0, 2]) < 1e-9 and abs(K[1, 2]) < 1e-9 and abs(K[2, 2] - 1) < 1e-9 else "")
        raise ValueError(f"K: the last row must be [0, 0, 1], got {K[2].tolist()}{hint}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K: expected positive focal lengths fx = K[0, 0] and fy = K[1, 1], got "
                         f"{K[0, 0]} and {K[1, 1]}")
    if abs(K[0, 1]) > 1e-9 * K[0, 0] or abs(K[1, 0]) > 1e-9 * K[1, 1]:
        raise ValueError(f"K: expected a pinhole matrix with zero skew (K[0, 1] = K[1, 0] = 0), got "
                         f"K[0, 1] = {K[0, 1]}, K[1, 0] = {K[1, 0]}")
    return K


def check_rgbd(rgb, depth, K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate and normalise ``predict``'s inputs; raise ``ValueError`` saying what is wrong (notebook 08).

    ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float metres (NaN counts as missing and becomes 0); ``K`` 3x3.
    """
    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb: expected an (H, W, 3) image, got shape {rgb.shape}")
    if rgb.size == 0:
        raise ValueError(f"rgb: the image is empty (shape {rgb.shape}); expected an (H, W, 3) image with H, W >= 1")
    if rgb.dtype != np.uint8:
        raise ValueError(f"rgb: expected dtype uint8 (0-255), got {rgb.dtype}; {_rgb_hint(rgb)}")
    if depth.ndim != 2:
        raise ValueError(f"depth: expected an (H, W) image, got shape {depth.shape}")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"rgb {rgb.shape[:2]} and depth {depth.shape} have different sizes (H, W)")
    if not np.issubdtype(depth.dtype, np.floating):
        hint = f"; {_depth_unit_hint(depth)}" if np.issubdtype(depth.dtype, np.integer) else ""
        raise ValueError(f"depth: expected float metres, got dtype {depth.dtype}{hint}")
    K = _check_intrinsics(K)
    finite = np.isfinite(depth)
    if not finite.any():
        raise ValueError("depth: every pixel is NaN or inf -- there is no depth to work with")
    depth = np.where(finite, depth, 0.0).astype(np.float32)
    if depth.min() < 0:
        raise ValueError(f"depth: {int((depth < 0).sum())} of {depth.size} pixels are negative (min "
                         f"{depth.min():.3g}); expected metres >= 0 (0 = missing); {_negative_depth_hint(depth)}")
    valid = depth > 0
    if not valid.any():
        raise ValueError("depth: every pixel is 0 (missing) -- there is no depth to work with")
    med = float(np.median(depth[valid]))
    if med > DEPTH_MEDIAN_RANGE_M[1]:
        raise ValueError(f"depth: median {med:.4g} is not metres (expected a median of "
                         f"{DEPTH_MEDIAN_RANGE_M[0]}-{DEPTH_MEDIAN_RANGE_M[1]:.0f} m); {_depth_unit_hint(depth)}")
    if med < DEPTH_MEDIAN_RANGE_M[0]:
        raise ValueError(f"depth: median {med:.3g} m is implausibly close for an RGB-D camera (expected a median of "
                         f"{DEPTH_MEDIAN_RANGE_M[0]}-{DEPTH_MEDIAN_RANGE_M[1]:.0f} m); if it was converted from "
                         f"centimetres with / 1000, use / 100 instead (median {10 * med:.2f} m)")
    rgb = np.ascontiguousarray(rgb)  # views such as rgb[..., ::-1] (BGR -> RGB) have negative strides
    return rgb, depth, K


def _resize(img: np.ndarray, h: int, w: int, nearest: bool) -> np.ndarray:
    """Resize an (H, W[, C]) image to (h, w) (nearest for depth, area-like bilinear for colour)."""
    H, W = img.shape[:2]
    if (H, W) == (h, w):
        return img
    t = torch.from_numpy(np.ascontiguousarray(img)).float()
    t = t.permute(2, 0, 1)[None] if t.ndim == 3 else t[None, None]  # (1, C, H, W)
    if nearest:
        out = F.interpolate(t, size=(h, w), mode="nearest-exact")
    else:
        out = F.interpolate(t, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
    out = out[0].permute(1, 2, 0) if img.ndim == 3 else out[0, 0]
    return out.round().clamp(0, 255).byte().numpy() if img.dtype == np.uint8 else out.numpy().astype(img.dtype)
