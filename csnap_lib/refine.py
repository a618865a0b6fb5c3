"""CenterSnap-R: point-to-plane ICP refinement of a detection's pose against the depth image (notebook ``10``).

The paper (Sec. IV, "CenterSnap-R") refines the regressed pose with "a standard point-to-plane iterative
pose refinement between the projected canonical pointclouds in the 3D space and the depth-map". The official
code does not contain it, so this module is the course's own version, kept short and explicit:

1. **Observed points.** Back-project the depth pixels inside the 2D rectangle that the predicted box
   (scaled by ``crop_margin`` and grown by ``max_corr_dist``) covers in the image, and keep those whose 3D
   point lies inside that enlarged box. Normals come from the depth image (:func:`estimate_normals`).
2. **Model points.** The reconstructed canonical cloud posed with ``p = R (s p_c) + t``. Only the points the
   camera can see take part: a coarse z-buffer keeps, per image cell, the points near the front-most one,
   and points that the observed depth shows to be hidden behind something closer (an occluder) are dropped.
3. **Correspondences.** Each model point takes its nearest observed point (``scipy.spatial.cKDTree``); pairs
   farther apart than a gate (``max_corr_dist``, shrinking over the iterations) are rejected.
4. **Update.** One Gauss-Newton step of the Huber-weighted point-to-plane residual
   ``r_i = n_i . (R_d (p_i - c) + c + t_d - q_i)`` for a small rotation ``R_d`` about the model centre ``c``
   and a translation ``t_d``; scale is fixed.
5. **Never worse.** Each pose is scored by how well it explains the observed points: the mean truncated
   Huber point-to-plane distance from every observed point (a fixed set) to its nearest compatible model
   point. The last iterate is returned if it scores within 5 % of the best pose seen, else the best one;
   the input pose is kept unless the score went down.
6. **Stay local.** The rotation may turn at most ``max_rotation_deg`` (default 2) away from the input; ICP
   refines a pose, it cannot turn round one that faces the wrong way, and without the cap it would try.
7. **Turn round, then refine** (:func:`yaw_search`, the course's addition, for the classes without a symmetry
   about the up axis: camera, laptop, mug). The model turned about its up axis in 15-degree steps is scored
   against the depth; the best turns are refined like the prediction, and the best-explaining result is kept.

Model normals, needed to reject pairs whose surfaces disagree (an object's side against the table top), come
from a local plane fit of the canonical cloud.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from csnap_lib import geometry


@dataclass(frozen=True)
class RefineResult:
    """The outcome of :func:`refine_pose` (notebook 10).

    ``R`` (3, 3) and ``t`` (3,) are the refined pose (the input pose when the refinement did not lower the
    cost: then ``accepted`` is False). ``n_inliers`` counts the model points with an observed point within
    ``max_corr_dist`` at the returned pose; ``rmse_before`` / ``rmse_after`` are the point-to-plane RMSE (m)
    of those inlier pairs at the input and the returned pose. ``converged`` tells whether the updates became
    negligible before ``iterations`` ran out. ``yaw_turn_deg`` is the turn about the object's up axis that
    :func:`yaw_search` chose before the ICP (0 for :func:`refine_pose`).
    """

    R: np.ndarray
    t: np.ndarray
    n_inliers: int
    rmse_before: float
    rmse_after: float
    converged: bool
    accepted: bool = True
    yaw_turn_deg: float = 0.0


class Detection(Protocol):
    """What :func:`refine_detections` needs from a detection (an object with these attributes, or a dict)."""

    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    s: float  # metric scale (bounding-box diagonal, m)
    points_canon: np.ndarray  # (P, 3) reconstructed canonical cloud


# -------------------------------------------------------------------------------------------- normals
def _check_depth_k(depth, K, where: str) -> tuple[np.ndarray, np.ndarray]:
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


def _backproject_image(depth: np.ndarray, K: np.ndarray, rect=None) -> np.ndarray:
    """Every pixel lifted to the camera frame (H, W, 3); missing depth gives z = 0. With ``rect`` =
    ``(v0, v1, u0, u1)`` only that rectangle of the image, (v1 - v0, u1 - u0, 3)."""
    h, w = depth.shape
    v0, v1, u0, u1 = (0, h, 0, w) if rect is None else rect
    crop = depth[v0:v1, u0:u1]
    v, u = np.mgrid[v0:v1, u0:u1].astype(np.float64)  # pixel coordinates, each (v1 - v0, u1 - u0)
    x = (u - K[0, 2]) / K[0, 0] * crop
    y = (v - K[1, 2]) / K[1, 1] * crop
    return np.stack([x, y, crop], axis=-1)


def estimate_normals(depth, K, max_rel_jump: float = 0.05) -> np.ndarray:
    """Unit surface normals (H, W, 3) from a depth image, pointing towards the camera (notebook 10).

    The normal at a pixel is the cross product of the central differences of its back-projected
    neighbours (left/right and up/down). It is zero where a neighbour has no depth or where the depth
    jumps by more than ``max_rel_jump`` times the pixel's depth (an object silhouette), and on the border.
    """
    d, K = _check_depth_k(depth, K, "estimate_normals")
    P = _backproject_image(d, K)  # (H, W, 3)
    normals = np.zeros_like(P)
    if d.shape[0] < 3 or d.shape[1] < 3:
        return normals
    c = d[1:-1, 1:-1]
    left, right, up, down = d[1:-1, :-2], d[1:-1, 2:], d[:-2, 1:-1], d[2:, 1:-1]
    ok = (c > 0) & (left > 0) & (right > 0) & (up > 0) & (down > 0)
    tol = max_rel_jump * c
    for nb in (left, right, up, down):
        ok &= np.abs(nb - c) <= tol
    du = P[1:-1, 2:] - P[1:-1, :-2]  # (H-2, W-2, 3) along image x
    dv = P[2:, 1:-1] - P[:-2, 1:-1]  # along image y (down)
    n = np.cross(dv, du)  # dv x du points towards the camera for a surface facing it
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ok &= norm[..., 0] > 0
    n = np.where(ok[..., None], n / np.maximum(norm, 1e-30), 0.0)
    # a normal must face the camera: n . p < 0 (flip the rare ones that do not)
    flip = np.sum(n * P[1:-1, 1:-1], axis=-1) > 0
    n[flip] *= -1
    normals[1:-1, 1:-1] = n
    return normals


# ------------------------------------------------------------------------------------ building blocks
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


def _visible(X: np.ndarray, K: np.ndarray, depth: np.ndarray, thickness: float, occl_tol: float) -> np.ndarray:
    """Boolean (P,) of model points the camera sees: near the front of their z-buffer cell, not occluded.

    The cell size is chosen so that the projected cloud covers about P/8 cells (a few front points each).
    """
    z = X[:, 2]
    vis = z > 1e-6
    if not np.any(vis):
        return vis
    uv = X[vis] @ K.T
    uv = uv[:, :2] / uv[:, 2:3]  # (P', 2)
    extent = np.maximum(uv.max(axis=0) - uv.min(axis=0), 1.0)
    cell = max(np.sqrt(extent[0] * extent[1] / max(len(uv) / 8.0, 1.0)), 1.0)
    ij = np.floor((uv - uv.min(axis=0)) / cell).astype(np.int64)  # (P', 2)
    key = ij[:, 1] * (int(extent[0] / cell) + 2) + ij[:, 0]
    zmin = np.full(key.max() + 1, np.inf)
    np.minimum.at(zmin, key, z[vis])
    front = z[vis] <= zmin[key] + thickness
    # occlusion by something closer in the observed depth at the point's own pixel
    h, w = depth.shape
    px = np.round(uv).astype(np.int64)
    inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    observed = np.zeros(len(px))
    observed[inside] = depth[px[inside, 1], px[inside, 0]]
    occluded = (observed > 0) & (observed < z[vis] - occl_tol)
    out = np.zeros(len(X), dtype=bool)
    out[np.flatnonzero(vis)] = front & ~occluded
    return out


_NORMALS_CACHE: dict = {}  # the last few clouds' normals: yaw_search refines one cloud from several starts


def _cloud_normals(points: np.ndarray, k: int = 12) -> tuple[np.ndarray, float]:
    """Unoriented unit normals (P, 3) of a point cloud (the least-variance direction of each point's k-NN)
    and the cloud's noise level: the median RMS distance of a neighbourhood from its best-fit plane.

    The result (read-only) is remembered for the last 8 clouds, keyed by their bytes (about 25 ms per 1024-point
    cloud on 2 cores, several times per object in :func:`yaw_search`)."""
    import hashlib

    from scipy.spatial import cKDTree

    points = np.ascontiguousarray(points, dtype=np.float64)
    key = (points.shape, int(k), hashlib.blake2b(points.tobytes(), digest_size=16).digest())
    if key in _NORMALS_CACHE:
        return _NORMALS_CACHE[key]
    k = min(k, len(points))
    _, idx = cKDTree(points).query(points, k=k)  # (P, k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)  # (P, k, 3)
    cov = np.einsum("pki,pkj->pij", nb, nb) / k  # (P, 3, 3)
    vals, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    normals = np.ascontiguousarray(vecs[:, :, 0])
    normals.setflags(write=False)
    result = (normals, float(np.median(np.sqrt(np.maximum(vals[:, 0], 0.0)))))
    if len(_NORMALS_CACHE) >= 8:
        _NORMALS_CACHE.pop(next(iter(_NORMALS_CACHE)))
    _NORMALS_CACHE[key] = result
    return result


def _huber(r: np.ndarray, delta: float) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= delta, 0.5 * r * r, delta * (a - 0.5 * delta))


def _exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation of axis-angle vector ``w`` (3,)."""
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * Kx + (1.0 - np.cos(theta)) * (Kx @ Kx)


def _limit_rotation(R: np.ndarray, R_ref: np.ndarray, max_angle: float) -> np.ndarray:
    """``R`` turned back along the geodesic to ``R_ref`` so that it is at most ``max_angle`` (rad) away."""
    from scipy.spatial.transform import Rotation

    w = Rotation.from_matrix(R @ R_ref.T).as_rotvec()  # axis-angle of the turn from R_ref to R
    angle = float(np.linalg.norm(w))
    if angle <= max_angle:
        return R
    return _exp_so3(w * (max_angle / angle)) @ R_ref


def _observed_points(P, R, t, s, d, K, valid, crop_margin: float, max_corr_dist: float,
                     any_yaw: bool = False):
    """The observed points of the depth image that may belong to the posed model, with their normals.

    Back-projects the valid pixels of the rectangle the model's box (scaled by ``crop_margin``, grown by
    ``max_corr_dist``; with ``any_yaw`` widened in x and z so that it holds the box turned by any angle about
    its up axis) covers in the image, at most about 8000 of them, and keeps those inside that box.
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
    pts = _backproject_image(d, K, (v0, v1, u0, u1))  # (h, w, 3) the crop in the camera frame
    pad = 1  # normals need one pixel of context around the crop
    pv0, pv1, pu0, pu1 = max(v0 - pad, 0), min(v1 + pad, d.shape[0]), max(u0 - pad, 0), min(u1 + pad, d.shape[1])
    K_pad = K.copy()
    K_pad[0, 2] -= pu0
    K_pad[1, 2] -= pv0
    nrm = estimate_normals(d[pv0:pv1, pu0:pu1].astype(np.float32), K_pad)[v0 - pv0:v1 - pv0, u0 - pu0:u1 - pu0]
    keep = valid[v0:v1, u0:u1] & (np.linalg.norm(nrm, axis=-1) > 0)
    step = max(1, int(np.ceil(np.sqrt(keep.size / 8000.0))))  # at most ~8000 pixels, whatever the resolution
    keep, pts, nrm = keep[::step, ::step], pts[::step, ::step], nrm[::step, ::step]
    Q, N = pts[keep], nrm[keep]  # (n, 3) each
    Q_in = _inside_box(Q, R, t, centre, half)
    Q, N = Q[Q_in], N[Q_in]
    if len(Q) < 6:
        return None
    return Q, N, step, centre, half


def _pose_cost(P, Nm, s, R, t, Qc, Nc, max_corr_dist: float, huber: float, normal_cos: float = 0.8,
               depth=None, K=None, free_space_weight: float = 0.0, free_space_tol: float = 0.02,
               per_point: bool = False):
    """How badly the posed model ``R (s P) + t`` (normals ``Nm``) explains the observed points ``Qc`` (normals
    ``Nc``): the mean truncated Huber point-to-plane residual of every observed point to its nearest model
    point with a compatible normal. The observed set is fixed, so a pose cannot lower the cost by hiding
    model points. With ``free_space_weight`` > 0 (needs ``depth`` and ``K``) the share of model points that
    float in space the camera sees through (the observed depth at their pixel and at its 8 neighbours lies more
    than ``free_space_tol`` behind them) is added, ``free_space_weight`` times the truncated residual each."""
    from scipy.spatial import cKDTree

    X = (s * P) @ R.T + t  # (P, 3)
    NX = Nm @ R.T
    dist, idx = cKDTree(X).query(Qc, k=min(2, len(X)), distance_upper_bound=max_corr_dist)  # (n, 2)
    if dist.ndim == 1:
        dist, idx = dist[:, None], idx[:, None]
    ok = np.isfinite(dist)
    ok &= np.abs(np.einsum("nj,nkj->nk", Nc, NX[np.minimum(idx, len(X) - 1)])) >= normal_cos
    first = np.argmax(ok, axis=1)
    has = ok[np.arange(len(Qc)), first]
    j = idx[np.arange(len(Qc)), first][has]
    r = np.einsum("ij,ij->i", Nc[has], X[j] - Qc[has])
    truncated = float(_huber(np.array(max_corr_dist), huber))
    each = np.full(len(Qc), truncated)
    each[has] = np.minimum(_huber(r, huber), truncated)
    cost = float(each.mean())
    free = 0.0
    if free_space_weight > 0:
        z = np.maximum(X[:, 2], 1e-6)
        u = np.round(X[:, 0] / z * K[0, 0] + K[0, 2]).astype(np.int64)
        v = np.round(X[:, 1] / z * K[1, 1] + K[1, 2]).astype(np.int64)
        h, w = depth.shape
        inside = (X[:, 2] > 1e-6) & (u >= 1) & (u < w - 1) & (v >= 1) & (v < h - 1)
        # the nearest surface seen at the point's pixel and its 8 neighbours (missing depth: none), so that a
        # point on the model's silhouette, whose pixel rounds onto the background, does not count
        seen = np.full(len(X), -np.inf)
        closest = np.full(int(inside.sum()), np.inf)
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                z_nb = depth[v[inside] + dv, u[inside] + du]
                closest = np.minimum(closest, np.where(z_nb > 0, z_nb, np.inf))
        seen[inside] = closest
        floating = np.isfinite(seen) & (seen > X[:, 2] + free_space_tol)
        free = free_space_weight * truncated * float(floating.mean())
    if per_point:
        return each, free
    return cost + free


# ------------------------------------------------------------------------------------------- the ICP
def refine_pose(points_canon, R, t, s, depth, K, *, iterations: int = 10, crop_margin: float = 1.2,
                max_corr_dist: float = 0.02, huber: float = 0.005, max_rotation_deg: float | None = 2.0,
                exclude_mask=None, history: list | None = None) -> RefineResult:
    """Refine one detection's rotation and translation by point-to-plane ICP against the depth (notebook 10).

    ``points_canon`` (P, 3) is the reconstructed canonical cloud, ``(R, t, s)`` the predicted pose and
    metric scale (``p = R (s p_c) + t``; ``s`` stays fixed), ``depth`` (H, W) float metres with 0 = missing,
    ``K`` (3, 3). ``exclude_mask`` (H, W) bool marks pixels to ignore (e.g. other objects). ``huber`` is the
    Huber threshold (m) of the robust weights, ``max_corr_dist`` the largest accepted model-to-observed
    distance (m). ``max_rotation_deg`` (None: no limit) caps how far the refined rotation may turn away from the
    input one: ICP is a local method, and a pose whose orientation is already wrong can be fitted more tightly
    to the depth while turning further from the truth. The default, 2 degrees, was chosen on the course
    validation split (see docs/experiments.md, "ICP rotation cap"). Returns a :class:`RefineResult` with the
    refined ``R`` (3, 3) and ``t`` (3,) metres; the returned pose never explains the observed depth worse than
    the input does (see the module docstring), and without enough observed points the input pose comes back
    with NaN RMSEs. Pass a list as ``history`` to receive one dict per pose evaluated (``R``, ``t``, ``cost``,
    ``n_pairs``, ``gate``), the input pose first, e.g. to plot the cost per iteration.
    """
    P = np.asarray(points_canon, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 3 or not np.all(np.isfinite(P)):
        raise ValueError(f"refine_pose: points_canon must be finite (P, 3) with P >= 3, got {P.shape}")
    R0 = np.asarray(R, dtype=np.float64)
    if R0.shape != (3, 3) or not geometry.is_rotation(R0, atol=1e-4):
        raise ValueError(f"refine_pose: R must be a 3x3 rotation (orthonormalise with geometry.svd_plus), "
                         f"got shape {R0.shape}")
    t0 = np.asarray(t, dtype=np.float64).reshape(-1)
    if t0.shape != (3,) or not np.all(np.isfinite(t0)):
        raise ValueError(f"refine_pose: t must be a finite (3,) translation in metres, got {np.shape(t)}")
    s = float(s)
    if not np.isfinite(s) or s <= 0:
        raise ValueError(f"refine_pose: s must be a positive scale in metres, got {s}")
    d, K = _check_depth_k(depth, K, "refine_pose")
    if max_rotation_deg is not None and not (np.isfinite(max_rotation_deg) and max_rotation_deg >= 0):
        raise ValueError(f"refine_pose: max_rotation_deg must be None or >= 0, got {max_rotation_deg}")
    for name, v in (("crop_margin", crop_margin), ("max_corr_dist", max_corr_dist), ("huber", huber)):
        if not np.isfinite(v) or v <= 0:
            raise ValueError(f"refine_pose: {name} must be positive, got {v}")
    if int(iterations) < 0:
        raise ValueError(f"refine_pose: iterations must be >= 0, got {iterations}")
    valid = d > 0
    if exclude_mask is not None:
        ex = np.asarray(exclude_mask, dtype=bool)
        if ex.shape != d.shape:
            raise ValueError(f"refine_pose: exclude_mask shape {ex.shape} != depth shape {d.shape}")
        valid &= ~ex

    # 1. observed points in the enlarged predicted box, with normals from the depth image
    unchanged = RefineResult(R0.copy(), t0.copy(), 0, float("nan"), float("nan"), False, False)
    observed = _observed_points(P, R0, t0, s, d, K, valid, crop_margin, max_corr_dist)
    if observed is None:
        return unchanged
    Q, N, step, centre, half = observed

    from scipy.spatial import cKDTree

    tree = cKDTree(Q)
    Nm, noise = _cloud_normals(P)  # (P, 3) model normals (canonical frame, unoriented), noise level
    # z-buffer: a point is visible within 15 % of the object size of its cell's front (a cell is several
    # pixels wide, so an oblique face spans some depth in it), more for a noisy cloud (else only the points
    # that the noise pushed towards the camera would count, biasing the depth)
    thickness = s * max(0.15, 10.0 * noise)
    occl_tol = max(3.0 * max_corr_dist, 0.1 * s)  # an observed surface this much in front hides the point
    pixel = step * float(np.median(Q[:, 2])) / K[0, 0]  # spacing of the observed points on the object (m)
    gate_floor = min(max(2.0 * huber, 1.5 * pixel), max_corr_dist)
    max_rot_step = np.radians(5.0)  # trust region of one update
    normal_cos = 0.8  # a pair's normals may differ by at most ~37 degrees (rejects e.g. side face vs table)

    def posed(Rm, tm):
        """Visible posed model points (n, 3) and their normals (n, 3)."""
        X = (s * P) @ Rm.T + tm  # (P, 3)
        vis = _visible(X, K, d, thickness, occl_tol)
        return X[vis], Nm[vis] @ Rm.T

    def pairs(X, NX, gate):
        """Model -> observed pairs: the nearest of the 4 nearest observed points with a compatible normal.

        Returns the indices into ``X`` that found a partner and the partners' indices into ``Q``."""
        dist, idx = tree.query(X, k=min(4, len(Q)), distance_upper_bound=gate)  # (n, 4)
        ok = np.isfinite(dist)
        ok &= np.abs(np.einsum("nj,nkj->nk", NX, N[np.minimum(idx, len(Q) - 1)])) >= normal_cos
        first = np.argmax(ok, axis=1)
        has = ok[np.arange(len(X)), first]
        return np.flatnonzero(has), idx[np.arange(len(X)), first][has]

    stride = max(1, len(Q) // 800)  # the cost needs a fixed sample of the observed points, not all of them
    Qc, Nc = Q[::stride], N[::stride]

    def cost_of(Rm, tm) -> float:
        return _pose_cost(P, Nm, s, Rm, tm, Qc, Nc, max_corr_dist, huber, normal_cos)

    def stats(Rm, tm):
        """Inlier count and point-to-plane RMSE of the visible model points' pairs within max_corr_dist."""
        X, NX = posed(Rm, tm)
        if len(X) == 0:
            return 0, float("nan")
        i, j = pairs(X, NX, max_corr_dist)
        r = np.einsum("ij,ij->i", N[j], X[i] - Q[j])
        return int(len(i)), (float(np.sqrt(np.mean(r**2))) if r.size else float("nan"))

    cost0 = cost_of(R0, t0)
    if history is not None:
        history.append({"R": R0.copy(), "t": t0.copy(), "cost": cost0, "n_pairs": 0, "gate": max_corr_dist})
    best = (cost0, R0, t0)
    Rk, tk, cost_k = R0.copy(), t0.copy(), cost0
    converged = False
    for k in range(int(iterations)):
        gate = max(max_corr_dist * 0.75**k, gate_floor)
        X, NX = posed(Rk, tk)
        if len(X) < 6:
            break
        i, j = pairs(X, NX, gate)
        if len(i) < 6:
            break
        Xi, Qi, Ni = X[i], Q[j], N[j]  # (n, 3) each
        c = Xi.mean(axis=0)
        r = np.einsum("ij,ij->i", Ni, Xi - Qi)  # (n,) point-to-plane residuals
        wts = np.where(np.abs(r) <= huber, 1.0, huber / np.maximum(np.abs(r), 1e-12))  # Huber IRLS weights
        J = np.concatenate([np.cross(Xi - c, Ni), Ni], axis=1)  # (n, 6): d r / d (rotation, translation)
        H = J.T @ (J * wts[:, None])  # (6, 6)
        g = J.T @ (wts * r)
        lever2 = float(np.mean(np.sum((Xi - c) ** 2, axis=1)))
        # Levenberg-Marquardt damping keeps weakly observed directions (a single visible face, the axis of a
        # cylinder) still; the step is then clipped to a small trust region.
        damping = 0.05 * np.diag(np.diag(H)) + 1e-4 * wts.sum() * np.diag([lever2] * 3 + [1.0] * 3)
        step = -np.linalg.solve(H + damping, g)
        rot_norm, trans_norm = np.linalg.norm(step[:3]), np.linalg.norm(step[3:])
        if rot_norm > max_rot_step:
            step[:3] *= max_rot_step / rot_norm
        if trans_norm > gate:
            step[3:] *= gate / trans_norm
        Rd = _exp_so3(step[:3])
        Rk = geometry.svd_plus(Rd @ Rk)
        tk = Rd @ (tk - c) + c + step[3:]
        if max_rotation_deg is not None:
            Rk = _limit_rotation(Rk, R0, np.radians(max_rotation_deg))
        cost_k = cost_of(Rk, tk)
        if history is not None:
            history.append({"R": Rk.copy(), "t": tk.copy(), "cost": cost_k, "n_pairs": int(len(i)), "gate": gate})
        if cost_k < best[0]:
            best = (cost_k, Rk.copy(), tk.copy())
        if np.linalg.norm(step[:3]) < 1e-4 and np.linalg.norm(step[3:]) < 1e-5:
            converged = True
            break

    cost, Rb, tb = best
    if iterations and cost_k < cost0 and cost_k <= 1.05 * cost:
        # the last iterate is usually the most accurate; keep it unless an earlier one was clearly better
        cost, Rb, tb = cost_k, Rk, tk
    accepted = cost < cost0
    n0, rmse0 = stats(R0, t0)
    n_in, rmse = stats(Rb, tb) if accepted else (n0, rmse0)
    return RefineResult(Rb.copy(), tb.copy(), n_in, rmse0, rmse, converged, bool(accepted))


# ------------------------------------------------------------------------------------------ yaw search
# the classes without a symmetry about the up axis: camera, laptop, mug
YAW_SEARCH_CLASS_IDS = tuple(c for c in range(1, len(geometry.CLASS_NAMES))
                             if c not in geometry.SYMMETRIC_CLASS_IDS)


def yaw_search(points_canon, R, t, s, depth, K, *, n_hypotheses: int = 24, candidates: int = 5,
               margin: float = 0.9, free_space_weight: float = 4.0, exclude_mask=None,
               **kwargs) -> RefineResult:
    """:func:`refine_pose`, and the same ICP started from the object turned about its own up axis (notebook 10).

    ICP is local: it cannot turn round a camera, laptop or mug that the network placed facing the wrong way
    (the course network learns the up axis of every class long before the yaw of the asymmetric ones). This
    step, the course's addition to CenterSnap-R, first refines the pose as predicted, then scores the model
    turned about its canonical y axis by ``360 / n_hypotheses`` degree steps against the depth around it
    (:func:`_pose_cost` on a set of observed points that covers every turn, plus ``free_space_weight`` times
    the share of model points that float in front of the observed surface), refines the ``candidates``
    best-scoring turns with :func:`refine_pose` as well, and keeps the refined pose that scores best, a turned
    one only when its score is below ``margin`` times the unturned one's. ``kwargs`` go to :func:`refine_pose`
    (``max_rotation_deg`` then caps the ICP's turn away from each start). Only the observed points that some
    turn explains enter the comparison (the table and neighbours inside the widened box would dilute it).
    The ``margin`` below 1 keeps the true pose of a mug, whose turns explain a small image almost equally well,
    from being turned away. Takes the inputs of :func:`refine_pose` and returns the :class:`RefineResult` of
    the chosen start. The defaults were chosen on the validation split (see
    docs/experiments.md, "Yaw search" and "Rotation read up first; five yaw candidates").
    """
    if int(n_hypotheses) < 1 or int(candidates) < 0:
        raise ValueError(f"yaw_search: n_hypotheses must be >= 1 and candidates >= 0, got {n_hypotheses}, "
                         f"{candidates}")
    if not (np.isfinite(margin) and margin > 0) or not (np.isfinite(free_space_weight) and free_space_weight >= 0):
        raise ValueError(f"yaw_search: margin must be > 0 and free_space_weight >= 0, got {margin}, "
                         f"{free_space_weight}")
    base = refine_pose(points_canon, R, t, s, depth, K, exclude_mask=exclude_mask, **kwargs)
    if int(n_hypotheses) == 1 or int(candidates) == 0:
        return base
    P = np.asarray(points_canon, dtype=np.float64)
    d, Kc = _check_depth_k(depth, K, "yaw_search")
    valid = d > 0
    if exclude_mask is not None:
        valid &= ~np.asarray(exclude_mask, dtype=bool)
    max_corr_dist = float(kwargs.get("max_corr_dist", 0.02))
    huber = float(kwargs.get("huber", 0.005))
    observed = _observed_points(P, base.R, base.t, float(s), d, Kc, valid, float(kwargs.get("crop_margin", 1.2)),
                                max_corr_dist, any_yaw=True)
    if observed is None or len(observed[0]) < 20:
        return base
    Q, N = observed[:2]
    stride = max(1, len(Q) // 800)
    Qc, Nc = Q[::stride], N[::stride]
    Nm, _ = _cloud_normals(P)

    def terms(Rm, tm):
        return _pose_cost(P, Nm, float(s), Rm, tm, Qc, Nc, max_corr_dist, huber, depth=d, K=Kc,
                          free_space_weight=free_space_weight, per_point=True)

    angles = 2.0 * np.pi * np.arange(int(n_hypotheses)) / int(n_hypotheses)
    # the turns start from the predicted pose, not the refined one: the ICP may have shifted and tilted that to
    # fit the wrong orientation
    R_in = geometry.svd_plus(np.asarray(R, dtype=np.float64))
    t_in = np.asarray(t, dtype=np.float64).reshape(3)
    turned = [R_in @ geometry.rot_y(a) for a in angles]
    coarse = [terms(Rm, t_in) for Rm in turned]
    # only the observed points that some turn explains tell the turns apart (the table and the neighbours
    # inside the widened box are unexplained by all of them and would only dilute the comparison)
    truncated = float(_huber(np.array(max_corr_dist), huber))
    informative = np.any(np.stack([each for each, _ in coarse]) < truncated, axis=0)
    if informative.sum() < 20:
        return base

    def score(each_free) -> float:
        each, free = each_free
        return float(each[informative].mean()) + free

    picks = [int(k) for k in np.argsort([score(c) for c in coarse], kind="stable") if k != 0][:int(candidates)]
    best_score, best = score(terms(base.R, base.t)), base
    unturned = best_score
    for k in picks:
        res = refine_pose(P, turned[k], t_in, s, d, Kc, exclude_mask=exclude_mask, **kwargs)
        sc = score(terms(res.R, res.t))
        if sc < best_score:
            best_score, best = sc, dataclasses.replace(res, rmse_before=base.rmse_before, accepted=True,
                                                       yaw_turn_deg=float(np.degrees(angles[k])))
    if best is not base and best_score < margin * unturned:
        return best
    return base


# ------------------------------------------------------------------------------------------- shape fit
@dataclass(frozen=True)
class ShapeFitResult:
    """The outcome of :func:`fit_shape` (notebook 10).

    ``code`` (L,) the fitted shape code, ``points_canon`` (P, 3) its decoded canonical points and ``s`` the
    fitted metric scale (the inputs when the fit did not lower the cost: then ``accepted`` is False).
    ``cost_before`` / ``cost_after`` are the data cost (observed-to-model term plus free-space term, without
    the pull towards the predicted code) at the input and at the returned shape; ``n_observed`` counts the
    observed points the fit used (fewer than ``min_points``, or ``iterations=0``: nothing fitted, the costs NaN),
    ``observed`` (n, 3) those points in the canonical frame at the input scale (``R^T (q - t) / s``), to look at.
    """

    code: np.ndarray
    points_canon: np.ndarray
    s: float
    cost_before: float
    cost_after: float
    n_observed: int
    accepted: bool
    observed: np.ndarray | None = None


def _decoder_fn(decoder):
    """A callable codes (B, L) -> points (B, P, 3) from an auto-encoder (its ``decode``) or a decoder."""
    fn = getattr(decoder, "decode", decoder)
    if not callable(fn):
        raise ValueError(f"fit_shape: decoder must be an auto-encoder or a callable, got {type(decoder).__name__}")
    return fn


def _shape_observation(P, R, t, s, d, K, valid, margin: float, floor: float, max_points: int):
    """The observed points (canonical frame, divided by ``s``) of the object: the valid pixels whose 3D point
    lies inside the posed model's box grown by ``margin``, less those within ``floor`` (canonical units) of the
    box's bottom, where the table is."""
    centre, half = _box_of(P, s, margin)
    v0, v1, u0, u1 = _box_pixel_rect(R, t, centre, half, K, d.shape)
    if v1 <= v0 or u1 <= u0:
        return np.zeros((0, 3))
    Q = _backproject_image(d, K, (v0, v1, u0, u1))[valid[v0:v1, u0:u1]]  # (n, 3) camera frame
    Qc = (Q - t) @ R / s  # canonical frame, p_c = R^T (q - t) / s
    keep = np.all(np.abs(Qc - centre / s) <= half / s, axis=1) & (Qc[:, 1] > P[:, 1].min() + floor)
    Qc = Qc[keep]
    if len(Qc) > max_points:  # an even subset, the same on every call
        Qc = Qc[np.linspace(0, len(Qc) - 1, max_points).round().astype(int)]
    return Qc


def fit_shape(decoder, code, R, t, s, depth, K, *, exclude_mask=None, **params) -> ShapeFitResult:
    """Fit the shape code (and the scale) of a posed detection to the depth around it (notebook 10).

    The course's addition to CenterSnap-R: the network's shape code of a novel object is a guess from one image
    (its Chamfer distance is several times the auto-encoder's own), while the depth shows the visible side of
    the object. With the pose ``(R, t)`` fixed, ``iterations`` Adam steps (learning rate ``lr``) on the code
    ``z`` and, with ``fit_scale``, a log-scale ``rho`` (the scale kept between ``1 / (1 + max_scale_change)``
    and ``1 + max_scale_change`` times the input's) minimise

    - the mean of ``min(dist, trunc)^2 / trunc^2`` from every observed point (canonical frame; the pixels inside
      the posed box grown by ``margin``, not in ``exclude_mask``, less the table: within ``floor`` of the box's
      bottom) to the nearest decoded point scaled by ``exp(rho)``: the model must explain what is seen, and an
      observed point farther than ``trunc`` (canonical units, 1 = the object's diagonal) is an outlier;
    - ``free_space_weight`` times the mean squared depth (in units of ``trunc`` of the object's size, capped
      at 1) by which posed model points float in front of the observed surface (more than ``free_space_tol``
      metres), since the camera sees through that space: the model must not grow into it;
    - ``reg`` times the mean squared change of the code over the code's mean square: the pull towards the
      network's guess that keeps the unseen side plausible.

    The result is kept only when the data cost (the first two terms) went down. ``decoder`` is the shape
    auto-encoder (its ``decode`` is used) or any callable codes ``(B, L)`` -> points ``(B, P, 3)``; its
    parameters are not changed and get no gradient. The scale is fitted too, since a shape fitted at a wrong
    scale distorts to cover the points; with ``margin`` 1.1 a shape or scale more than about 10 % too small
    cannot see its whole object, and the network's scales are closer than that. Returns a
    :class:`ShapeFitResult` (the fitted code (L,), scale ``s`` in metres, canonical points (P, 3), whether it was
    accepted). The defaults were chosen on the validation split (see docs/experiments.md, "Shape fitted to the
    depth").
    """
    return fit_shapes(decoder, [code], [(R, t, s)], depth, K, exclude_masks=[exclude_mask], **params)[0]


def fit_shapes(decoder, codes, poses, depth, K, *, exclude_masks=None, iterations: int = 30, lr: float = 0.02,
               reg: float = 0.1, trunc: float = 0.05, free_space_weight: float = 1.0, free_space_tol: float = 0.01,
               fit_scale: bool = True, max_scale_change: float = 0.2, margin: float = 1.1, floor: float = 0.02,
               max_points: int = 600, min_points: int = 30, unit_diagonal: bool = True) -> list[ShapeFitResult]:
    """:func:`fit_shape` for several detections of one image at once: ``codes`` (B, L), ``poses`` B tuples
    ``(R, t, s)``, ``exclude_masks`` None or B masks (each None or (H, W) bool). The fits are independent (Adam
    works per element, and each object's cost depends on its own code and scale only); one batch shares the
    decoder's calls, which is faster than one fit at a time (``python -m csnap_lib.bench --only refine``
    measures both; see docs/experiments.md, "Shape fitted to the depth"). Returns B :class:`ShapeFitResult` s in
    order. The gradient is taken through each observed point's
    nearest decoded point alone, found without gradient: the same gradient as through the full distance
    matrix's minimum, for about half the time. With ``unit_diagonal`` an accepted fit's points are scaled to unit
    bounding-box diagonal (the canonical convention, as ``Predictor(unit_diagonal=True)`` does) and the factor
    folded into its ``s``, so that the posed cloud stays the one fitted."""
    import torch

    fn = _decoder_fn(decoder)
    z0 = np.asarray(codes, dtype=np.float32)
    if z0.size == 0 and len(poses) == 0:
        z0 = z0.reshape(0, max(z0.shape[-1] if z0.ndim == 2 else 1, 1))  # no detections: nothing to fit
    if z0.ndim != 2 or z0.shape[1] == 0 or not np.all(np.isfinite(z0)):
        raise ValueError(f"fit_shape: codes must be finite (B, L) vectors, got shape {z0.shape}")
    if len(poses) != len(z0) or (exclude_masks is not None and len(exclude_masks) != len(z0)):
        raise ValueError(f"fit_shape: {len(z0)} codes need as many poses and exclude masks, got {len(poses)} and "
                         f"{None if exclude_masks is None else len(exclude_masks)}")
    Rs, ts, ss = [], [], []
    for R, t, sc in poses:
        R, t, sc = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64).reshape(-1), float(sc)
        if R.shape != (3, 3) or not geometry.is_rotation(R, atol=1e-4) or t.shape != (3,) or not (np.isfinite(sc) and sc > 0):
            raise ValueError(f"fit_shape: needs a rotation R (3, 3), t (3,) and s > 0, got {R.shape}, {t.shape}, {sc}")
        Rs.append(R), ts.append(t), ss.append(sc)
    if int(iterations) < 0 or not (lr > 0 and reg >= 0 and trunc > 0 and free_space_weight >= 0
                                   and 0 <= max_scale_change < 1):
        raise ValueError("fit_shape: iterations >= 0, lr > 0, reg >= 0, trunc > 0, free_space_weight >= 0 and "
                         f"0 <= max_scale_change < 1 required, got {iterations}, {lr}, {reg}, {trunc}, "
                         f"{free_space_weight}, {max_scale_change}")
    d, Kc = _check_depth_k(depth, K, "fit_shape")
    if len(z0) == 0:
        return []
    param = next(iter(getattr(decoder, "parameters", lambda: iter(()))()), None)
    dev, dt = (param.device, param.dtype) if param is not None else (torch.device("cpu"), torch.float32)

    def decode(z):  # (B, L) float32 -> (B, P, 3) float32 on the CPU
        return fn(z.to(dev, dt)).float().cpu()

    with torch.no_grad():
        P0 = decode(torch.from_numpy(z0)).numpy().astype(np.float64)  # (B, P, 3)
    obs = []
    for b in range(len(z0)):
        valid = d > 0
        if exclude_masks is not None and exclude_masks[b] is not None:
            valid &= ~np.asarray(exclude_masks[b], dtype=bool)
        obs.append(_shape_observation(P0[b], Rs[b], ts[b], ss[b], d, Kc, valid, float(margin), float(floor),
                                      int(max_points)))
    results = [ShapeFitResult(z0[b], P0[b].astype(np.float32), ss[b], float("nan"), float("nan"), len(obs[b]), False,
                              obs[b]) for b in range(len(z0))]
    idx = [b for b in range(len(z0)) if len(obs[b]) >= max(int(min_points), 1)]
    if not idx or int(iterations) == 0:
        return results

    n = max(len(obs[b]) for b in idx)
    q = torch.zeros(len(idx), n, 3)
    mask = torch.zeros(len(idx), n)
    for j, b in enumerate(idx):
        q[j, :len(obs[b])] = torch.from_numpy(obs[b].astype(np.float32))
        mask[j, :len(obs[b])] = 1.0
    count = mask.sum(dim=1)  # (J,)
    Rt = torch.from_numpy(np.stack([Rs[b] for b in idx]).astype(np.float32))  # (J, 3, 3)
    tt = torch.from_numpy(np.stack([ts[b] for b in idx]).astype(np.float32))  # (J, 3)
    st = torch.tensor([ss[b] for b in idx], dtype=torch.float32)  # (J,)
    dep = torch.from_numpy(np.ascontiguousarray(d, dtype=np.float32))
    fx, fy, cx, cy = (float(Kc[0, 0]), float(Kc[1, 1]), float(Kc[0, 2]), float(Kc[1, 2]))
    h, w = d.shape
    zt0 = torch.from_numpy(z0[idx])  # (J, L)
    # the pull's unit: the code's mean square (at least 1e-3, so that a code near zero is not frozen by it)
    norm = torch.from_numpy(np.maximum(np.mean(z0[idx].astype(np.float64) ** 2, axis=1), 1e-3).astype(np.float32))
    lim = float(np.log1p(max_scale_change))

    def data_cost(zz, rr):  # (J, L), (J,) -> (J,) each object's cost
        X = decode(zz) * torch.exp(rr)[:, None, None]  # (J, P, 3) canonical, scaled
        with torch.no_grad():  # the nearest decoded point of each observed one; the gradient flows through it alone
            nearest = torch.cdist(q, X).argmin(dim=2)  # (J, n)
        near = (q - torch.gather(X, 1, nearest[..., None].expand(-1, -1, 3))).norm(dim=2)  # (J, n)
        cost = (torch.clamp(near, max=trunc) ** 2 * mask).sum(dim=1) / count / trunc ** 2
        if free_space_weight > 0:
            Xc = torch.einsum("jpk,jlk->jpl", X * st[:, None, None], Rt) + tt[:, None, :]  # (J, P, 3) camera frame
            zc = Xc[..., 2].clamp_min(1e-4)
            u = torch.round(fx * Xc[..., 0] / zc + cx).long()
            v = torch.round(fy * Xc[..., 1] / zc + cy).long()
            inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            seen = dep[v.clamp(0, h - 1), u.clamp(0, w - 1)] * inside  # (J, P) observed depth, 0 = none
            ahead = torch.relu(seen - zc - free_space_tol) * (seen > 0)  # metres in front of the observed surface
            cost = cost + free_space_weight * (ahead / (st[:, None] * trunc)).clamp(max=1.0).pow(2).mean(dim=1)
        return cost

    z = zt0.clone().requires_grad_(True)
    rho = torch.zeros(len(idx), requires_grad=bool(fit_scale))
    opt = torch.optim.Adam([z, rho] if fit_scale else [z], lr=float(lr))
    with torch.no_grad():
        before = data_cost(zt0, torch.zeros(len(idx)))
    with torch.enable_grad():
        for _ in range(int(iterations)):
            # the sum: each object's gradient is its own cost's (Adam scales each element by itself)
            loss = (data_cost(z, rho) + reg * ((z - zt0) ** 2).mean(dim=1) / norm).sum()
            grads = torch.autograd.grad(loss, [z, rho] if fit_scale else [z])  # the decoder's own grads untouched
            z.grad = grads[0]
            if fit_scale:
                rho.grad = grads[1]
            opt.step()
            if fit_scale:
                with torch.no_grad():
                    rho.clamp_(-lim, lim)
    with torch.no_grad():
        after = data_cost(z, rho)
        pts = decode(z).numpy()
    for j, b in enumerate(idx):
        bf, af = float(before[j]), float(after[j])
        if af < bf:
            pj, sj = pts[j].astype(np.float64), ss[b] * float(torch.exp(rho[j].detach()))
            if unit_diagonal:
                sj *= float(geometry.bbox_diagonal(pj))  # the factor goes into s: the posed cloud is unchanged
                pj = geometry.to_unit_diagonal(pj)
            results[b] = ShapeFitResult(z[j].detach().numpy().astype(np.float32), pj.astype(np.float32), sj, bf, af,
                                        len(obs[b]), True, obs[b])
        else:
            results[b] = dataclasses.replace(results[b], cost_before=bf, cost_after=bf)
    return results


# ------------------------------------------------------------------------------------- many objects
def _get(det: Any, key: str):
    if isinstance(det, Mapping):
        if key not in det:
            raise ValueError(f"refine_detections: a detection dict lacks key {key!r} (needs R, t, s, points_canon; code for the shape fit)")
        return det[key]
    if not hasattr(det, key):
        raise ValueError(f"refine_detections: a detection lacks attribute {key!r} (needs R, t, s, points_canon; code for the shape fit)")
    return getattr(det, key)


def _with_pose(det: Any, R: np.ndarray, t: np.ndarray, result: RefineResult, shape: ShapeFitResult | None = None):
    """A copy of ``det`` with the refined pose and, when ``shape`` is given and accepted, the fitted shape code,
    canonical points and scale (its derived camera-frame fields and box recomputed)."""
    new = {"R": R, "t": t}
    if shape is not None and shape.accepted:
        new.update(code=shape.code, points_canon=shape.points_canon, s=shape.s)
    if isinstance(det, Mapping):
        out = dict(det)
        out.update(new)
        out["refine"] = result
        if shape is not None:
            out["shape_fit"] = shape
            if shape.accepted and "size" in out:
                out["size"] = (2.0 * np.abs(out["points_canon"]).max(axis=0)).astype(np.float64)
        # the derived camera-frame fields a dict may carry follow the new pose (and shape)
        if "points_cam" in out:
            out["points_cam"] = geometry.canonical_to_camera(out["points_canon"], R, t, out["s"]).astype(np.float32)
        if "box_cam" in out and "size" in out:
            out["box_cam"] = geometry.canonical_to_camera(geometry.box_corners(out["size"]), R, t, out["s"])
        return out
    if dataclasses.is_dataclass(det) and not isinstance(det, type):
        names = {f.name for f in dataclasses.fields(det)}
        new = {k: v for k, v in new.items() if k in names or k in ("R", "t")}
        P = new.get("points_canon", det.points_canon)
        sc = new.get("s", det.s)
        if "size" in names and "points_canon" in new:
            new["size"] = (2.0 * np.abs(P).max(axis=0)).astype(np.float64)  # NOCS convention, as predicted
        if "points_cam" in names:  # keep the derived camera-frame fields of a Detection in step
            new["points_cam"] = geometry.canonical_to_camera(P, R, t, sc).astype(np.float32)
        if "box_cam" in names and "size" in names:
            new["box_cam"] = geometry.canonical_to_camera(geometry.box_corners(new.get("size", det.size)), R, t, sc)
        if "extras" in names and shape is not None:
            new["extras"] = {**det.extras, "shape_fit": shape}
        return dataclasses.replace(det, **new)
    out = copy.copy(det)
    for k, v in new.items():
        setattr(out, k, v)
    return out


def refine_detections(detections: Sequence, depth, K, *, exclude_others: bool = True,
                      return_results: bool = False, yaw_search_classes: Sequence[int] = YAW_SEARCH_CLASS_IDS,
                      shape_decoder=None, shape_kwargs: Mapping | None = None, **kwargs):
    """Refine every detection with :func:`refine_pose`; returns refined copies (notebook 10).

    Each detection is a dict or an object with ``R``, ``t``, ``s`` and ``points_canon``; a dict copy also
    gets the :class:`RefineResult` under ``"refine"``; a dataclass is copied with ``dataclasses.replace``.
    A rotation that is not orthonormal (a raw network output) is first projected with
    ``geometry.svd_plus``. With ``exclude_others`` the pixels whose 3D point lies inside another
    detection's predicted box but outside this one's are ignored, so that a neighbour's surface inside
    the enlarged crop does not pull the pose; points inside both boxes are kept (they may well be ours).
    A detection whose ``class_id`` is in ``yaw_search_classes`` (default camera, laptop, mug) is refined with
    :func:`yaw_search`, any other with :func:`refine_pose`; pass ``yaw_search_classes=()`` for plain ICP.
    With a ``shape_decoder`` (the shape auto-encoder) each detection's shape code and scale are then fitted to
    the depth at the refined pose with :func:`fit_shape` (``shape_kwargs`` go to it; a detection needs a
    ``code``); an accepted fit replaces ``code``, ``points_canon`` and ``s`` (and a Detection's ``size``,
    ``points_cam``, ``box_cam``), and the :class:`ShapeFitResult` is kept under ``"shape_fit"`` (a dict) or
    ``extras["shape_fit"]`` (a Detection). ``kwargs`` go to :func:`refine_pose`. With ``return_results`` returns
    ``(copies, results)``. A detection whose ``extras`` hold ``decoded_diagonal`` (``Predictor(unit_diagonal=True)``
    scaled its decoded cloud to unit diagonal) has its pose fitted with the cloud as decoded, scaled back by
    that diagonal: the decoded faces sit about right and only the extreme corners are thin, so the cloud scaled
    to the corners has its faces about 3 % too far out (see docs/experiments.md, "ICP with the cloud as
    decoded").
    """
    d, Kc = _check_depth_k(depth, K, "refine_detections")
    poses = []
    for det in detections:
        R = np.asarray(_get(det, "R"), dtype=np.float64)
        if R.shape == (3, 3) and np.all(np.isfinite(R)) and not geometry.is_rotation(R, atol=1e-4):
            R = geometry.svd_plus(R)
        P = np.asarray(_get(det, "points_canon"), dtype=np.float64)
        if P.ndim != 2 or P.shape[1:] != (3,) or len(P) < 3:
            raise ValueError(f"refine_detections: points_canon must be (P, 3) with P >= 3, got {P.shape}")
        extras = det.get("extras", {}) if isinstance(det, Mapping) else getattr(det, "extras", {})
        P = P * float((extras or {}).get("decoded_diagonal", 1.0))  # the ICP fits the cloud as decoded
        poses.append((R, np.asarray(_get(det, "t"), dtype=np.float64).reshape(-1), float(_get(det, "s")), P))

    inside = []
    if exclude_others and len(detections) > 1:
        cloud = _backproject_image(d, Kc).reshape(-1, 3)  # (H*W, 3)
        has_depth = d.reshape(-1) > 0
        for R, t, s, P in poses:
            centre, half = _box_of(P, s, 1.0)
            inside.append((_inside_box(cloud, R, t, centre, half) & has_depth).reshape(d.shape))

    user_mask = kwargs.pop("exclude_mask", None)
    searched = {int(c) for c in yaw_search_classes}
    results, masks = [], []
    for i, (det, (R, t, s, P)) in enumerate(zip(detections, poses, strict=True)):
        mask = None if user_mask is None else np.asarray(user_mask, dtype=bool).copy()
        if inside:
            others = np.zeros(d.shape, dtype=bool)
            for j, m in enumerate(inside):
                if j != i:
                    others |= m
            others &= ~inside[i]
            mask = others if mask is None else (mask | others)
        cid = det.get("class_id") if isinstance(det, Mapping) else getattr(det, "class_id", None)
        fit = yaw_search if cid is not None and int(cid) in searched else refine_pose
        res = fit(P, R, t, s, d.astype(np.float32), Kc, exclude_mask=mask, **kwargs)
        results.append(res)
        masks.append(mask)
    shapes = [None] * len(detections)
    if shape_decoder is not None and len(detections):
        codes = np.stack([np.asarray(_get(det, "code"), dtype=np.float32).reshape(-1) for det in detections])
        shapes = fit_shapes(shape_decoder, codes, [(r.R, r.t, p[2]) for r, p in zip(results, poses, strict=True)],
                            d, Kc, exclude_masks=masks, **dict(shape_kwargs or {}))
    out = [_with_pose(det, r.R, r.t, r, sh) for det, r, sh in zip(detections, results, shapes, strict=True)]
    return (out, results) if return_results else out
