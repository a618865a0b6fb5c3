"""The observed side of CenterSnap-R: the depth image checked, lifted to 3D, its normals, and the model's box
in it (notebook ``10``).

:func:`estimate_normals` gives the depth image's surface normals; the private helpers check a depth image and
its intrinsics, back-project pixels to the camera frame, and find the model's (enlarged) box and the pixel
rectangle it covers. :func:`_observed_points` combines them into the observed points (with normals) that the
ICP (:mod:`.icp`) and the yaw search (:mod:`.yaw`) fit the model to; the shape fit (:mod:`.shape_fit`) takes
its own points from the same box.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .. import geometry


# ----------------------------------------------------------------------------------------- depth image
def _check_depth_k(depth, K, where: str) -> tuple[np.ndarray, np.ndarray]:
    """``depth`` (H, W) as float64 metres (non-finite values set to 0, missing) and ``K`` as a float64 (3, 3);
    a ValueError that names ``where`` for anything else."""
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"{where}: expected depth of shape (H, W), got {d.shape}")
    if not np.issubdtype(d.dtype, np.floating):
        raise ValueError(f"{where}: expected float depth in metres, got dtype {d.dtype}")
    d = np.where(np.isfinite(d), d, 0.0).astype(np.float64)
    if np.nanmax(d, initial=0.0) > 100.0:
        raise ValueError(f"{where}: depth values up to {d.max():.1f}; expected metres (millimetres given?)")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"{where}: expected a finite 3x3 K, got shape {K.shape}")
    return d, K


@dataclass(frozen=True, eq=False)
class _DepthImage:
    """A depth image checked once by :func:`_check_depth_k`, for the many fits of one image's detections
    (:func:`~csnap_lib.refine.refine_detections` passes it as their ``depth``)."""

    d: np.ndarray  # (H, W) float64 metres, 0 = missing
    K: np.ndarray  # (3, 3) float64
    has_depth: np.ndarray  # (H, W) bool: d > 0

    @functools.cached_property
    def nearest_surface(self) -> np.ndarray:
        """(H, W): the nearest observed surface (m) at each pixel and its 8 neighbours (:func:`_nearest_surface`;
        inf where none has depth, and on the image's border). The free-space test of the yaw search's scores
        reads it; it is computed on first use, once for the whole image."""
        return _nearest_surface(self.d)


def _nearest_surface(d: np.ndarray) -> np.ndarray:
    """(H, W): the smallest depth > 0 of ``d`` (H, W) at each pixel and its 8 neighbours (inf: none), exact
    on every pixel off the border (the border's own row or column is left as inf)."""
    surface = np.where(d > 0, d, np.inf)
    out = np.full(d.shape, np.inf)
    h, w = d.shape
    if h < 3 or w < 3:
        return out
    inner = out[1:-1, 1:-1]
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            np.minimum(inner, surface[1 + dv:h - 1 + dv, 1 + du:w - 1 + du], out=inner)
    return out


def _depth_image(depth, K, where: str) -> _DepthImage:
    """``depth`` (H, W) and ``K`` (3, 3) checked (:func:`_check_depth_k`) as a :class:`_DepthImage`; a
    :class:`_DepthImage` given as ``depth`` comes back as it is (its own ``K`` is the one used)."""
    if isinstance(depth, _DepthImage):
        return depth
    d, K = _check_depth_k(depth, K, where)
    return _DepthImage(d, K, d > 0)


def _backproject_image(depth: np.ndarray, K: np.ndarray, rect=None) -> np.ndarray:
    """Every pixel lifted to the camera frame (H, W, 3); missing depth gives z = 0. With ``rect`` =
    ``(v0, v1, u0, u1)`` only that rectangle of the image, (v1 - v0, u1 - u0, 3)."""
    h, w = depth.shape
    v0, v1, u0, u1 = (0, h, 0, w) if rect is None else rect
    return _backproject_pixels(depth, K, slice(v0, v1), slice(u0, u1))


def _backproject_pixels(depth: np.ndarray, K: np.ndarray, rows: slice, cols: slice) -> np.ndarray:
    """The pixels ``depth[rows, cols]`` (slices, a step allowed) lifted to the camera frame, (h, w, 3)."""
    return np.stack(_lifted_planes(depth, K, rows, cols), axis=-1)


def _lifted_planes(depth: np.ndarray, K: np.ndarray, rows: slice, cols: slice):
    """:func:`_backproject_pixels` as a tuple of three (h, w) arrays ``(x, y, z)``, the camera-frame coordinates
    (m); ``z`` is the depth crop itself (a view of ``depth``)."""
    crop = depth[rows, cols]
    v = np.arange(depth.shape[0], dtype=np.float64)[rows][:, None]  # pixel coordinates, (h, 1) and (1, w)
    u = np.arange(depth.shape[1], dtype=np.float64)[cols][None, :]
    return (u - K[0, 2]) / K[0, 0] * crop, (v - K[1, 2]) / K[1, 1] * crop, crop


def estimate_normals(depth, K, max_rel_jump: float = 0.05) -> np.ndarray:
    """Unit surface normals (H, W, 3) from a depth image, pointing towards the camera (notebook 10).

    The normal at a pixel is the cross product of the central differences of its back-projected
    neighbours (left/right and up/down). It is zero where a neighbour has no depth or where the depth
    jumps by more than ``max_rel_jump`` times the pixel's depth (an object silhouette), and on the border.
    """
    d, K = _check_depth_k(depth, K, "estimate_normals")
    normals = np.zeros(d.shape + (3,))
    if d.shape[0] < 3 or d.shape[1] < 3:
        return normals
    normals[1:-1, 1:-1] = _normals_at(d, K, slice(1, d.shape[0] - 1), slice(1, d.shape[1] - 1), max_rel_jump)
    return normals


def _normals_at(d: np.ndarray, K: np.ndarray, rows: slice, cols: slice, max_rel_jump: float) -> np.ndarray:
    """:func:`estimate_normals` at the pixels ``d[rows, cols]`` (slices, a step allowed, none on the border of
    ``d`` (H, W) float64): (h, w, 3), from the 3D points of each pixel's four neighbours."""
    # lift the block of the wanted pixels grown by one pixel once; each neighbour is a shifted view of it (the
    # same numbers as lifting every shifted set of pixels on its own, in one call instead of five); the three
    # coordinates are kept as separate planes, which the arithmetic below reads faster than (h, w, 3) arrays
    step_r, step_c = rows.step or 1, cols.step or 1
    r0, c0 = rows.start - 1, cols.start - 1
    block = _lifted_planes(d, K, slice(r0, rows.stop + 1), slice(c0, cols.stop + 1))  # (x, y, z), z the depth

    def shifted(dv: int, du: int):  # the (x, y, z) planes of the pixels one step off the wanted ones
        view = (slice(1 + dv, 1 + dv + rows.stop - rows.start, step_r),
                slice(1 + du, 1 + du + cols.stop - cols.start, step_c))
        return [plane[view] for plane in block]

    P, left, right, up, down = shifted(0, 0), shifted(0, -1), shifted(0, 1), shifted(-1, 0), shifted(1, 0)
    c = P[2]
    ok = (c > 0) & (left[2] > 0) & (right[2] > 0) & (up[2] > 0) & (down[2] > 0)
    tol = max_rel_jump * c
    for nb in (left, right, up, down):
        ok &= np.abs(nb[2] - c) <= tol
    du = [r - l for r, l in zip(right, left, strict=True)]  # along image x
    dv = [b - a for b, a in zip(down, up, strict=True)]  # along image y (down)
    # dv x du points towards the camera for a surface facing it
    n = np.stack([dv[1] * du[2] - dv[2] * du[1], dv[2] * du[0] - dv[0] * du[2], dv[0] * du[1] - dv[1] * du[0]],
                 axis=-1)
    norm = np.sqrt(n[..., 0] * n[..., 0] + n[..., 1] * n[..., 1] + n[..., 2] * n[..., 2])[..., None]
    ok &= norm[..., 0] > 0
    n = np.where(ok[..., None], n / np.maximum(norm, 1e-30), 0.0)
    # a normal must face the camera: n . p < 0 (flip the rare ones that do not)
    flip = n[..., 0] * P[0] + n[..., 1] * P[1] + n[..., 2] * P[2] > 0
    n[flip] *= -1
    return n


# ------------------------------------------------------------------------------------- the model's box
def _box_of(points_canon: np.ndarray, s: float, margin: float, pad: float = 0.0):
    """Centre (3,) and half extents (3,) (metres, object frame) of the model's box, scaled by ``margin``
    and then grown by ``pad`` metres on every side."""
    lo, hi = points_canon.min(axis=0), points_canon.max(axis=0)
    centre = s * (lo + hi) / 2.0
    half = s * (hi - lo) / 2.0 * margin + pad + 1e-6
    return centre, half


def _inside_box(points: np.ndarray, R: np.ndarray, t: np.ndarray, centre: np.ndarray, half: np.ndarray):
    local = (points - t) @ R - centre  # camera -> (scaled) canonical frame: R^T (p - t)
    return np.all(np.abs(local) <= half, axis=-1)


def _box_pixel_rect(R, t, centre, half, K, shape):
    """Integer pixel rectangle (v0, v1, u0, u1), half-open, covering the box corners' projections."""
    corners = geometry.box_corners(2.0 * half) + centre  # (8, 3) in the scaled canonical frame
    cam = corners @ R.T + t  # (8, 3)
    h, w = shape
    if np.any(cam[:, 2] <= 1e-6):  # the box reaches behind the camera: use the whole image
        return 0, h, 0, w
    uv = cam @ K.T
    uv = uv[:, :2] / uv[:, 2:3]
    u0, v0 = np.floor(uv.min(axis=0)).astype(int)
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 1
    return max(v0, 0), min(v1, h), max(u0, 0), min(u1, w)


# ------------------------------------------------------------------------------------- observed points
def _sampled_normals(d: np.ndarray, K: np.ndarray, rect, step: int) -> np.ndarray:
    """The normals (h, w, 3) of every ``step``-th pixel of the rectangle ``rect`` = ``(v0, v1, u0, u1)`` of the
    depth ``d``: :func:`estimate_normals` of the rectangle grown by one pixel (a normal needs its neighbours) with
    the depth as float32, evaluated at those pixels only (zero where the grown rectangle has its border)."""
    v0, v1, u0, u1 = rect
    pv0, pv1, pu0, pu1 = max(v0 - 1, 0), min(v1 + 1, d.shape[0]), max(u0 - 1, 0), min(u1 + 1, d.shape[1])
    K_pad = K.copy()
    K_pad[0, 2] -= pu0
    K_pad[1, 2] -= pv0
    pad = d[pv0:pv1, pu0:pu1].astype(np.float32).astype(np.float64)  # d is checked already (finite, metres)
    vs = np.arange(v0 - pv0, v1 - pv0, step)  # the wanted pixels in the grown rectangle
    us = np.arange(u0 - pu0, u1 - pu0, step)
    iv = np.flatnonzero((vs >= 1) & (vs <= pad.shape[0] - 2))  # those off its border (a run of them)
    iu = np.flatnonzero((us >= 1) & (us <= pad.shape[1] - 2))
    normals = np.zeros((len(vs), len(us), 3))
    if len(iv) and len(iu):
        rows, cols = slice(vs[iv[0]], vs[iv[-1]] + 1, step), slice(us[iu[0]], us[iu[-1]] + 1, step)
        normals[iv[0]:iv[-1] + 1, iu[0]:iu[-1] + 1] = _normals_at(pad, K_pad, rows, cols, 0.05)
    return normals


def _observed_points(P, R, t, s, d, K, valid, crop_margin: float, max_corr_dist: float,
                     any_yaw: bool = False):
    """The observed points of the depth image that may belong to the posed model, with their normals.

    Back-projects the valid pixels of the rectangle the model's box (scaled by ``crop_margin``, grown by
    ``max_corr_dist``; with ``any_yaw`` widened in x and z so that it holds the box turned by any angle about
    its up axis) covers in the image, at most about 8000 of them (every ``step``-th pixel of a larger one; only
    those get normals), and keeps those inside that box.
    Returns ``(Q (n, 3), N (n, 3), pixel step, box centre, box half extents)``, or None (fewer than 6 points).
    """
    # the box grown by crop_margin and by max_corr_dist: an observed point farther than that from the box
    # can never be a correspondence of a model point inside it
    centre, half = _box_of(P, s, crop_margin, pad=max_corr_dist)
    if any_yaw:
        r = float(np.hypot(half[0] + abs(centre[0]), half[2] + abs(centre[2])))
        centre, half = np.array([0.0, centre[1], 0.0]), np.array([r, half[1], r])
    v0, v1, u0, u1 = _box_pixel_rect(R, t, centre, half, K, d.shape)
    if v1 <= v0 or u1 <= u0:
        return None
    step = max(1, int(np.ceil(np.sqrt((v1 - v0) * (u1 - u0) / 8000.0))))  # at most ~8000 pixels, any resolution
    pts = _backproject_pixels(d, K, slice(v0, v1, step), slice(u0, u1, step))  # (h, w, 3) camera frame
    nrm = _sampled_normals(d, K, (v0, v1, u0, u1), step)
    keep = valid[v0:v1:step, u0:u1:step] & np.any(nrm != 0, axis=-1)  # a normal is a unit vector or zero
    Q, N = pts[keep], nrm[keep]  # (n, 3) each
    Q_in = _inside_box(Q, R, t, centre, half)
    Q, N = Q[Q_in], N[Q_in]
    if len(Q) < 6:
        return None
    return Q, N, step, centre, half
