"""Sim-to-real depth corruption in the style of SimNet (notebook ``03``; used in training, notebook ``07``).

Rendered depth is perfect; a real RGB-D sensor's is not: it loses depth at object borders and steep
gradients, has random holes, and a low-frequency correlated error. The paper trains on synthetic data with
such noise on the *input* depth while the auxiliary depth target stays clean.

The official parameters are given in millimetres/255 at 640x480 (1 unit = 0.255 m); here they are restated
in metres and scaled to the image size, in the official order:

1. gradient dropout: pixels whose depth gradient magnitude (here a Sobel estimate; the official code uses
   a Gaussian derivative with sigma 1) exceeds a random threshold (mean ~0.16 m/px at
   640x480) are dropped;
2. border ellipses: ~Poisson(1000) small ellipses (radii ~Gamma(0.75, 0.75) px) centred on pixels with
   gradient > 0.026 m/px are dropped;
3. random dropout: ~Poisson(3000) ellipses (radii ~Gamma(0.8, 0.8) px) at random valid pixels;
4. correlated Gaussian noise: an N(0, 12.75 mm) grid of (W/40) x (H/40) values, bilinearly upsampled and
   added where depth is valid;
5. border ellipses again on pixels closer than 5.1 m (including the new holes).

Counts scale with the image area relative to 640x480 and thresholds with the pixel size, so a course image
(320x240) is corrupted like the same view at 640x480.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

UNIT_M = 0.255  # one official depth unit (mm / 255) in metres
REF_W, REF_H = 640, 480


def _grad_mag(d: np.ndarray) -> np.ndarray:
    """Depth gradient magnitude per pixel (Sobel, normalised to units per pixel; ~ a sigma-1 derivative)."""
    gx = ndimage.sobel(d, axis=1, mode="nearest")
    gy = ndimage.sobel(d, axis=0, mode="nearest")
    return np.hypot(gx, gy) * 0.125


def _upsample_bilinear(grid: np.ndarray, h: int, w: int) -> np.ndarray:
    """Bilinear upsampling of a small (gh, gw) grid to (h, w), pixel-centre aligned, edges clamped.

    Written with indexing only: a BLAS call here costs milliseconds of thread wake-up on a busy CPU.
    """
    def axis(n_out, n_in):
        x = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0, n_in - 1)
        i0 = np.floor(x).astype(int)
        return i0, np.minimum(i0 + 1, n_in - 1), (x - i0).astype(np.float32)

    r0, r1, wr = axis(h, grid.shape[0])
    c0, c1, wc = axis(w, grid.shape[1])
    rows = grid[r0] * (1 - wr)[:, None] + grid[r1] * wr[:, None]  # (h, gw)
    return rows[:, c0] * (1 - wc) + rows[:, c1] * wc  # (h, w)


def _nonzero(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    flat = np.flatnonzero(mask)
    return np.divmod(flat, mask.shape[1])


def drop_ellipses(depth: np.ndarray, centres_v, centres_u, rng: np.random.Generator,
                  shape_k: float, scale_k: float) -> None:
    """Zero small random ellipses (radii ~ Gamma(shape_k, scale_k) px) at the given centres, in place."""
    n = len(centres_v)
    if n == 0:
        return
    ry = rng.gamma(shape_k, scale_k, size=n)
    rx = rng.gamma(shape_k, scale_k, size=n)
    rmax = int(np.ceil(min(max(ry.max(), rx.max()), 8.0)))
    oy, ox = np.mgrid[-rmax:rmax + 1, -rmax:rmax + 1]  # stencil offsets
    inside = (oy[None] / np.maximum(ry, 1e-6)[:, None, None]) ** 2 + (ox[None] / np.maximum(rx, 1e-6)[:, None, None]) ** 2 < 1
    k, yy, xx = np.nonzero(inside)  # every pixel of every ellipse (the centre is always inside)
    v = centres_v[k] + oy[yy, xx]
    u = centres_u[k] + ox[yy, xx]
    h, w = depth.shape
    ok = (v >= 0) & (v < h) & (u >= 0) & (u < w)
    depth[v[ok], u[ok]] = 0.0


NOISE_STAGES = ("gradient dropout", "border ellipses", "random dropout", "correlated noise", "border ellipses again")


def _corrupt(depth, rng: np.random.Generator, strength: float, stages: list | None) -> np.ndarray:
    """The five stages on a float32 copy of ``depth``; with a ``stages`` list, a copy after each is appended."""
    d = np.asarray(depth)
    if d.ndim != 2 or not np.issubdtype(d.dtype, np.floating):
        raise ValueError(f"add_depth_noise: expected float depth (H, W) in metres, got {d.shape} {d.dtype}")
    d = np.nan_to_num(d.astype(np.float32), nan=0.0)

    def done(k: int) -> None:
        if stages is not None:
            stages.append((NOISE_STAGES[k], d.copy()))

    if strength <= 0:
        for k in range(len(NOISE_STAGES)):
            done(k)
        return d
    h, w = d.shape
    area = (h * w) / (REF_H * REF_W)
    px = REF_W / w  # one pixel here is this many reference pixels wide

    # 1. gradient dropout
    g = _grad_mag(d)
    thr = rng.gamma(0.8, 0.8, size=100).mean() * UNIT_M * px
    d[g > thr] = 0.0
    done(0)
    # 2. border ellipses on steep pixels
    g = _grad_mag(d)
    cv, cu = _nonzero(g > 0.1 * UNIT_M * px)
    if len(cv):
        pick = rng.integers(0, len(cv), size=rng.poisson(1000 * area * strength))
        drop_ellipses(d, cv[pick], cu[pick], rng, 0.75, 0.75)
    done(1)
    # 3. random dropout at valid pixels
    cv, cu = _nonzero(d > 0)
    if len(cv):
        pick = rng.integers(0, len(cv), size=rng.poisson(3000 * area * strength))
        drop_ellipses(d, cv[pick], cu[pick], rng, 0.8, 0.8)
    done(2)
    # 4. correlated Gaussian noise
    gh, gw = max(2, h // 40), max(2, w // 40)
    grid = rng.normal(0.0, 0.05 * UNIT_M * strength, size=(gh, gw)).astype(np.float32)
    noise = _upsample_bilinear(grid, h, w)  # (H, W)
    valid = d > 0
    d[valid] += noise[valid]
    d[d < 0] = 0.0
    done(3)
    # 5. border ellipses again, on everything closer than 20 units
    cv, cu = _nonzero(d < 20 * UNIT_M)
    if len(cv):
        pick = rng.integers(0, len(cv), size=rng.poisson(1000 * area * strength))
        drop_ellipses(d, cv[pick], cu[pick], rng, 0.75, 0.75)
    done(4)
    return d


def noise_stages(depth, rng: np.random.Generator, strength: float = 1.0) -> list:
    """The depth image after each stage of :func:`add_depth_noise`: ``[(stage name, (H, W) float32), ...]``
    in the order of :data:`NOISE_STAGES` (notebook 03 shows them one by one).

    ``depth`` (H, W) float metres (0 or NaN = missing); the last image is what :func:`add_depth_noise`
    returns for the same ``rng`` state. ``strength`` scales the ellipse counts and the correlated noise.
    """
    stages: list = []
    _corrupt(depth, rng, strength, stages)
    return stages


def add_depth_noise(depth, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """Return a corrupted copy of a metric depth image (H, W) float32 (0 = missing) (notebook 03).

    ``strength`` scales the numbers of dropped ellipses and the correlated noise (0 returns a copy).
    The five stages are :func:`noise_stages`; training (notebook 07) applies them to every input depth, so
    this path keeps no copies of the stages.
    """
    return _corrupt(depth, rng, strength, None)
