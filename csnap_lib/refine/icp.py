"""CenterSnap-R's point-to-plane ICP: one detection's pose refined against the depth image (notebook ``10``).

:func:`refine_pose` runs steps 1 to 6 of the package docstring (:mod:`csnap_lib.refine`) and returns a
:class:`RefineResult`. The building blocks are here too: the model points the camera sees (a coarse z-buffer
and the observed depth as occluder), the canonical cloud's normals (:class:`_Model`), the robust pose score that
keeps the result never worse than the input (:func:`_pose_terms`, for many poses at once in the yaw search), and
the small rotation helpers.

Paper vs. code: the paper (Sec. IV) names "a standard point-to-plane iterative pose refinement" and gives no
details; the official code does not contain it. The choices here (visibility, normal-compatible pairs, a
shrinking gate, Huber weights, Levenberg-Marquardt damping, a rotation cap, the never-worse score) are the
course's own.
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .. import geometry
from .depth import _depth_image, _DepthImage, _nearest_surface, _observed_points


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


# ------------------------------------------------------------------------------------- building blocks
def _visible(X: np.ndarray, K: np.ndarray, depth: np.ndarray, thickness: float, occl_tol: float) -> np.ndarray:
    """Boolean (P,) of the posed model points ``X`` (P, 3, camera frame, m) that the camera sees: near the front
    of their z-buffer cell (within ``thickness`` m), and not behind the observed ``depth`` (H, W, m) at their
    pixel by more than ``occl_tol`` m. ``K`` (3, 3) projects them.

    The cell size is chosen so that the projected cloud covers about P/8 cells (a few front points each).
    """
    z = X[:, 2]
    vis = z > 1e-6
    everywhere = bool(vis.all())  # the usual case: no point behind the camera, nothing to select
    if not everywhere and not np.any(vis):
        return vis
    Xv, zv = (X, z) if everywhere else (X[vis], z[vis])
    uvw = Xv @ K.T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]  # (P',) each: one coordinate at a time reduces faster
    u_min, v_min = u.min(), v.min()
    extent_u, extent_v = max(u.max() - u_min, 1.0), max(v.max() - v_min, 1.0)
    cell = max(np.sqrt(extent_u * extent_v / max(len(u) / 8.0, 1.0)), 1.0)
    key = (np.floor((v - v_min) / cell).astype(np.int64) * (int(extent_u / cell) + 2)
           + np.floor((u - u_min) / cell).astype(np.int64))
    zmin = np.full(key.max() + 1, np.inf)
    np.minimum.at(zmin, key, zv)
    front = zv <= zmin[key] + thickness
    # occlusion by something closer in the observed depth at the point's own pixel
    h, w = depth.shape
    pu, pv = np.round(u).astype(np.int64), np.round(v).astype(np.int64)
    inside = (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
    observed = np.zeros(len(u))
    observed[inside] = depth[pv[inside], pu[inside]]
    seen = front & ~((observed > 0) & (observed < zv - occl_tol))
    if everywhere:
        return seen
    out = np.zeros(len(X), dtype=bool)
    out[np.flatnonzero(vis)] = seen
    return out


_NORMALS_CACHE: dict = {}  # the last few clouds' normals: a notebook refines one cloud several times
_NORMALS_LOCK = threading.Lock()  # refine_detections fits the detections of an image in threads


def _cloud_normals(points: np.ndarray, k: int = 12) -> tuple[np.ndarray, float]:
    """Unoriented unit normals (P, 3) of a point cloud (the least-variance direction of each point's k-NN)
    and the cloud's noise level: the median RMS distance of a neighbourhood from its best-fit plane.

    The result (read-only) is remembered for the last 8 clouds, keyed by their bytes (about 5 to 25 ms per
    1024-point cloud on 2 cores; :func:`refine_pose` and :func:`yaw_search` of one cloud need it again)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    key = (points.shape, int(k), hashlib.blake2b(points.tobytes(), digest_size=16).digest())
    with _NORMALS_LOCK:
        if key in _NORMALS_CACHE:
            return _NORMALS_CACHE[key]
    k = min(k, len(points))
    _, idx = cKDTree(points).query(points, k=k)  # (P, k)
    nb = points[idx]  # (P, k, 3) each point's neighbourhood, centred below
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("pki,pkj->pij", nb, nb) / k  # (P, 3, 3)
    vals, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    normals = np.ascontiguousarray(vecs[:, :, 0])
    normals.setflags(write=False)
    result = (normals, float(np.median(np.sqrt(np.maximum(vals[:, 0], 0.0)))))
    with _NORMALS_LOCK:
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


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    """``geometry.svd_plus`` of one (3, 3) matrix, without its batched checks: the ICP calls it every update."""
    U, _, Vt = np.linalg.svd(M)
    if np.linalg.det(U @ Vt) < 0:
        U[:, 2] = -U[:, 2]  # the determinant fix: U diag(1, 1, -1), the last column of U turned round
    return U @ Vt


def _limit_rotation(R: np.ndarray, R_ref: np.ndarray, max_angle: float) -> np.ndarray:
    """``R`` turned back along the geodesic to ``R_ref`` so that it is at most ``max_angle`` (rad) away."""
    turn = R @ R_ref.T
    if (np.trace(turn) - 1.0) / 2.0 > np.cos(max_angle) + 1e-9:  # cos of the turn's angle: clearly inside the cap
        return R
    angle = float(np.arccos(np.clip((np.trace(turn) - 1.0) / 2.0, -1.0, 1.0)))
    if angle < 3.0:  # the log map in closed form, away from a half turn where it is ill-conditioned
        w = angle / (2.0 * np.sin(angle)) * np.array([turn[2, 1] - turn[1, 2], turn[0, 2] - turn[2, 0],
                                                       turn[1, 0] - turn[0, 1]])
    else:
        w = Rotation.from_matrix(turn).as_rotvec()  # axis-angle of the turn from R_ref to R
        angle = float(np.linalg.norm(w))
    if angle <= max_angle:
        return R
    return _exp_so3(w * (max_angle / angle)) @ R_ref


# -------------------------------------------------------------------------------------- the pose score
@dataclass(frozen=True, eq=False)
class _Model:
    """The canonical cloud at its metric scale and what every pose of it needs (built once per detection)."""

    P: np.ndarray  # (P, 3) canonical model cloud
    s: float  # metric scale (m)
    sP: np.ndarray  # (P, 3) s * P: the cloud in metres, object frame
    Nm: np.ndarray  # (P, 3) its unoriented normals (:func:`_cloud_normals`)
    Nm_cols: np.ndarray  # (3, P) the same, one coordinate per row (faster to gather)
    noise: float  # the cloud's noise level (canonical units)
    tree: cKDTree  # over sP: any pose's nearest model points, found in the object frame


def _model(P: np.ndarray, s: float) -> _Model:
    """The :class:`_Model` of the canonical cloud ``P`` (P, 3) at scale ``s`` (m)."""
    Nm, noise = _cloud_normals(P)
    sP = s * P
    return _Model(P, float(s), sP, Nm, np.ascontiguousarray(Nm.T), noise, cKDTree(sP, balanced_tree=False))


def _floating_share(X: np.ndarray, depth, K: np.ndarray, free_space_tol: float) -> np.ndarray:
    """The share of the posed model points ``X`` (..., P, 3) that float in space the camera sees through: the
    nearest observed surface at their pixel and its 8 neighbours lies more than ``free_space_tol`` (m) behind
    them; one share per pose (the leading axes). The neighbours count so that a point on the model's
    silhouette, whose pixel rounds onto the background, does not. ``depth`` is the (H, W) depth image or a
    checked :class:`~.depth._DepthImage`, whose map of those nearest surfaces is made once for all its poses."""
    surface = depth.nearest_surface if isinstance(depth, _DepthImage) else _nearest_surface(depth)
    shape, X = X.shape[:-1], X.reshape(-1, 3)
    z = np.maximum(X[:, 2], 1e-6)
    u = np.round(X[:, 0] / z * K[0, 0] + K[0, 2]).astype(np.int64)
    v = np.round(X[:, 1] / z * K[1, 1] + K[1, 2]).astype(np.int64)
    h, w = surface.shape
    inside = (X[:, 2] > 1e-6) & (u >= 1) & (u < w - 1) & (v >= 1) & (v < h - 1)
    seen = np.full(len(X), -np.inf)  # the nearest surface seen at the point's pixel and its 8 neighbours
    seen[inside] = surface[v[inside], u[inside]]
    floating = np.isfinite(seen) & (seen > X[:, 2] + free_space_tol)
    return floating.reshape(shape).mean(axis=-1)


def _first_compatible(tree: cKDTree, tree_normals: np.ndarray, points: np.ndarray, normals: np.ndarray, k: int,
                      bound: float, normal_cos: float) -> np.ndarray:
    """For each of the points (n, 3) (normals (n, 3)) the index into ``tree``'s data of the nearest of its ``k``
    nearest neighbours within ``bound`` whose normal (a column of ``tree_normals`` (3, N)) is compatible,
    ``|n_p . n_q| >= normal_cos``; -1 where none is. Returns (n,) int64.

    When more than 2 neighbours are asked for (and the tree holds more than 2 points), it works in two steps
    with the same answer. Every point first gets its nearest neighbour; only the points whose nearest is
    incompatible then ask for ``k``. Why: a query for 1 neighbour is much cheaper than one for 4, and few
    points need the second step. Against a query for 2 it saved nothing, so ``k`` <= 2 is one query
    (docs/experiments.md, "Refinement: the same figures, fewer calls")."""
    n_tree = tree.n
    if min(k, n_tree) <= 2:
        return _compatible_of(tree, tree_normals, points, normals, k, bound, normal_cos)
    dist, idx = tree.query(points, k=1, distance_upper_bound=bound)  # (n,) each; none within the bound: inf
    found = np.isfinite(dist)
    near = np.minimum(idx, n_tree - 1)
    ok = found & (_abs_cos(tree_normals, near[:, None], normals)[:, 0] >= normal_cos)
    j = np.where(ok, idx, -1)
    retry = np.flatnonzero(found & ~ok)  # the nearest is incompatible: look at the next ones
    if len(retry):
        j[retry] = _compatible_of(tree, tree_normals, points[retry], normals[retry], k, bound, normal_cos, skip=1)
    return j


def _compatible_of(tree: cKDTree, tree_normals, points, normals, k: int, bound: float, normal_cos: float,
                   skip: int = 0) -> np.ndarray:
    """:func:`_first_compatible` in one query of ``k`` neighbours, the first ``skip`` of them left out."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    dist, idx = tree.query(points, k=min(k, tree.n), distance_upper_bound=bound)
    dist, idx = dist.reshape(len(points), -1)[:, skip:], idx.reshape(len(points), -1)[:, skip:]
    near = np.minimum(idx, tree.n - 1)
    ok = np.isfinite(dist) & (_abs_cos(tree_normals, near, normals) >= normal_cos)
    first = np.argmax(ok, axis=1)
    rows = np.arange(len(points))
    return np.where(ok[rows, first], idx[rows, first], -1)


def _abs_cos(tree_normals: np.ndarray, near: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """``|n_p . n_q|`` (n, k) of each point's normal (``normals`` (n, 3)) and those of its neighbours ``near``
    (n, k), indices into the columns of ``tree_normals`` (3, N), gathered one coordinate at a time."""
    return np.abs(tree_normals[0][near] * normals[:, :1] + tree_normals[1][near] * normals[:, 1:2]
                  + tree_normals[2][near] * normals[:, 2:])


def _pose_terms(model: _Model, Rs, ts, Qc, Nc, max_corr_dist: float, huber: float, normal_cos: float = 0.8,
                depth=None, K=None, free_space_weight: float = 0.0, free_space_tol: float = 0.02):
    """How badly each of T posed models ``R (s P) + t`` (``Rs`` (T, 3, 3), ``ts`` (T, 3)) explains the observed
    points ``Qc`` (n, 3) (normals ``Nc``). Returns ``(each, free)``: ``each`` (T, n) the truncated Huber
    point-to-plane residual of every observed point to its nearest model point with a compatible normal (of the 2
    nearest within ``max_corr_dist``), ``free`` (T,) a free-space term. The observed set is fixed, so a pose
    cannot lower its cost by hiding model points. With ``free_space_weight`` > 0 (needs ``depth`` and ``K``)
    ``free`` is the share of model points that float in space the camera sees through (:func:`_floating_share`)
    times ``free_space_weight`` times the truncated residual; else 0. The nearest model points of all T poses
    come from one query of the model's tree (built once): an observed point ``q`` is looked up in the object
    frame, at ``R^T (q - t)``, where its distances to the model points are the same as in the camera frame."""
    Rs, ts = np.asarray(Rs, dtype=np.float64).reshape(-1, 3, 3), np.asarray(ts, dtype=np.float64).reshape(-1, 3)
    local = np.matmul(Qc[None] - ts[:, None, :], Rs).reshape(-1, 3)  # (T n, 3) in each pose's object frame
    normals = np.matmul(Nc[None], Rs).reshape(-1, 3)  # (T n, 3) their normals there: dot products are the same
    j = _first_compatible(model.tree, model.Nm_cols, local, normals, 2, max_corr_dist, normal_cos)
    truncated = float(_huber(np.array(max_corr_dist), huber))
    each = np.full(len(Rs) * len(Qc), truncated)
    has = np.flatnonzero(j >= 0)
    r = np.sum(normals[has] * (model.sP[j[has]] - local[has]), axis=1)
    each[has] = np.minimum(_huber(r, huber), truncated)
    each = each.reshape(len(Rs), len(Qc))
    free = np.zeros(len(Rs))
    if free_space_weight > 0:
        X = np.stack([model.sP @ R.T + t for R, t in zip(Rs, ts, strict=True)])  # (T, P, 3) the posed model points
        free = free_space_weight * truncated * _floating_share(X, depth, K, free_space_tol)
    return each, free


# --------------------------------------------------------------------------------------------- the ICP
def _check_pose_inputs(points_canon, R, t, s, depth, K, iterations, crop_margin, max_corr_dist, huber,
                       max_rotation_deg, exclude_mask):
    """:func:`refine_pose`'s inputs checked and converted: ``(P (P, 3), R0 (3, 3), t0 (3,), s, depth (H, W),
    K (3, 3), valid (H, W) bool)``, all float64; ``valid`` marks the pixels with depth not in ``exclude_mask``."""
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
    image = _depth_image(depth, K, "refine_pose")
    d, K = image.d, image.K
    if max_rotation_deg is not None and not (np.isfinite(max_rotation_deg) and max_rotation_deg >= 0):
        raise ValueError(f"refine_pose: max_rotation_deg must be None or >= 0, got {max_rotation_deg}")
    for name, v in (("crop_margin", crop_margin), ("max_corr_dist", max_corr_dist), ("huber", huber)):
        if not np.isfinite(v) or v <= 0:
            raise ValueError(f"refine_pose: {name} must be positive, got {v}")
    if int(iterations) < 0:
        raise ValueError(f"refine_pose: iterations must be >= 0, got {iterations}")
    valid = image.has_depth
    if exclude_mask is not None:
        ex = np.asarray(exclude_mask, dtype=bool)
        if ex.shape != d.shape:
            raise ValueError(f"refine_pose: exclude_mask shape {ex.shape} != depth shape {d.shape}")
        valid = valid & ~ex
    return P, R0, t0, s, d, K, valid


@dataclass(frozen=True, eq=False)
class _IcpProblem:
    """What every step of one :func:`refine_pose` call needs: the model, the observed points and the
    thresholds derived from both."""

    model: _Model  # the canonical cloud, its scale, normals and tree
    d: np.ndarray  # (H, W) depth (m)
    K: np.ndarray  # (3, 3)
    Q: np.ndarray  # (n, 3) observed points, camera frame
    N: np.ndarray  # (n, 3) their normals
    N_cols: np.ndarray  # (3, n) the same, one coordinate per row (faster to gather)
    tree: cKDTree  # over Q
    Qc: np.ndarray  # the fixed sample of Q that the cost uses
    Nc: np.ndarray  # its normals
    thickness: float  # z-buffer: how far behind its cell's front a point is still visible (m)
    occl_tol: float  # an observed surface this much in front hides a model point (m)
    gate_floor: float  # the correspondence gate shrinks to this (m)
    max_corr_dist: float
    huber: float
    normal_cos: float = 0.8  # a pair's normals may differ by at most ~37 degrees (rejects e.g. side face vs table)


def _icp_problem(model: _Model, d, K, Q, N, step, max_corr_dist: float, huber: float) -> _IcpProblem:
    """The :class:`_IcpProblem` of ``model`` against the observed points ``Q`` (normals ``N``), sampled from the
    depth ``d`` every ``step`` pixels."""
    s = model.s
    # z-buffer: a point is visible within 15 % of the object size of its cell's front (a cell is several
    # pixels wide, so an oblique face spans some depth in it), more for a noisy cloud (else only the points
    # that the noise pushed towards the camera would count, biasing the depth)
    thickness = s * max(0.15, 10.0 * model.noise)
    occl_tol = max(3.0 * max_corr_dist, 0.1 * s)  # an observed surface this much in front hides the point
    pixel = step * float(np.median(Q[:, 2])) / K[0, 0]  # spacing of the observed points on the object (m)
    gate_floor = min(max(2.0 * huber, 1.5 * pixel), max_corr_dist)
    stride = max(1, len(Q) // _COST_SAMPLE)  # the cost needs a fixed sample of the observed points, not all of them
    return _IcpProblem(model, d, K, Q, N, np.ascontiguousarray(N.T), cKDTree(Q, balanced_tree=False), Q[::stride],
                       N[::stride], thickness, occl_tol, gate_floor, max_corr_dist, huber)


def _posed(pb: _IcpProblem, Rm, tm):
    """Visible posed model points (n, 3) and their normals (n, 3)."""
    X = pb.model.sP @ Rm.T + tm  # (P, 3)
    vis = _visible(X, pb.K, pb.d, pb.thickness, pb.occl_tol)
    return X[vis], pb.model.Nm[vis] @ Rm.T


def _pairs(pb: _IcpProblem, X, NX, gate):
    """Model -> observed pairs: the nearest of the 4 nearest observed points with a compatible normal.

    Returns the indices into ``X`` that found a partner and the partners' indices into ``pb.Q``."""
    j = _first_compatible(pb.tree, pb.N_cols, X, NX, 4, gate, pb.normal_cos)
    has = np.flatnonzero(j >= 0)
    return has, j[has]


def _costs(pb: _IcpProblem, Rs, ts) -> list[float]:
    """The scores of T poses (``Rs`` (T, 3, 3), ``ts`` (T, 3)), each the mean of its :func:`_pose_terms` on the
    fixed sample of observed points: lower explains more. One call for all T: one k-d tree query."""
    each, _ = _pose_terms(pb.model, Rs, ts, pb.Qc, pb.Nc, pb.max_corr_dist, pb.huber, pb.normal_cos)
    return [float(row.mean()) for row in each]


def _stats(pb: _IcpProblem, Rm, tm):
    """Inlier count and point-to-plane RMSE of the visible model points' pairs within max_corr_dist."""
    X, NX = _posed(pb, Rm, tm)
    if len(X) == 0:
        return 0, float("nan")
    return _pair_stats(pb, X, *_pairs(pb, X, NX, pb.max_corr_dist))


def _pair_stats(pb: _IcpProblem, X, i, j) -> tuple[int, float]:
    """:func:`_stats` of the pairs ``(i, j)`` (:func:`_pairs` within max_corr_dist) of the visible points ``X``."""
    r = np.einsum("ij,ij->i", pb.N[j], X[i] - pb.Q[j])
    return int(len(i)), (float(np.sqrt(np.mean(r**2))) if r.size else float("nan"))


ICP_ITERATIONS = 10  # updates of one refine_pose run (and of each yaw search start)
_COST_SAMPLE = 800  # observed points the pose score uses (between this and twice this many)
_MAX_ROT_STEP = np.radians(5.0)  # trust region of one update's rotation (rad)


def _gauss_newton_step(Xi, Qi, Ni, huber: float, gate: float):
    """One damped Gauss-Newton step of the Huber-weighted point-to-plane residual of the pairs ``Xi`` (model)
    and ``Qi`` (observed, normals ``Ni``), each (n, 3). Returns the step (6,) (rotation about the pairs'
    model centre, translation), clipped to the trust region, and that centre (3,)."""
    c = Xi.mean(axis=0)
    r = np.einsum("ij,ij->i", Ni, Xi - Qi)  # (n,) point-to-plane residuals
    a = np.abs(r)
    wts = np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-12))  # Huber IRLS weights
    lever = Xi - c  # (n, 3)
    J = np.empty((len(Xi), 6))  # d r / d (rotation, translation): the lever arm crossed with the normal, the normal
    J[:, 0] = lever[:, 1] * Ni[:, 2] - lever[:, 2] * Ni[:, 1]
    J[:, 1] = lever[:, 2] * Ni[:, 0] - lever[:, 0] * Ni[:, 2]
    J[:, 2] = lever[:, 0] * Ni[:, 1] - lever[:, 1] * Ni[:, 0]
    J[:, 3:] = Ni
    H = J.T @ (J * wts[:, None])  # (6, 6)
    g = J.T @ (wts * r)
    lever2 = float(np.mean(np.einsum("ij,ij->i", lever, lever)))
    # Levenberg-Marquardt damping keeps weakly observed directions (a single visible face, the axis of a
    # cylinder) still; the step is then clipped to a small trust region.
    damping = 0.05 * np.diag(np.diag(H)) + 1e-4 * wts.sum() * np.diag([lever2] * 3 + [1.0] * 3)
    step = -np.linalg.solve(H + damping, g)
    rot_norm, trans_norm = np.linalg.norm(step[:3]), np.linalg.norm(step[3:])
    if rot_norm > _MAX_ROT_STEP:
        step[:3] *= _MAX_ROT_STEP / rot_norm
    if trans_norm > gate:
        step[3:] *= gate / trans_norm
    return step, c


@dataclass(frozen=True, eq=False)
class _IcpState:
    """Where an ICP loop stands: ``k`` updates done, the last iterate ``(R, t)`` and its ``cost``, the best pose
    seen ``best = (cost, R, t)``, and whether the updates became negligible. ``start_cost`` is the score of the
    run's start and ``start_stats`` its ``(n_inliers, rmse)`` (:func:`_stats`). A run's first state has no
    scores yet (``best`` None, ``cost`` and ``start_cost`` NaN): :func:`_icp_iterations` then scores the start
    together with the updates. ``unscored`` holds the poses a run without scores (``score=False``) has reached,
    its start first, for the call that scores them."""

    k: int
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    cost: float
    best: tuple | None
    converged: bool = False
    start_cost: float = float("nan")
    start_stats: tuple | None = None  # (n_inliers, rmse) of the start, from the run's first update's pairs
    unscored: tuple = ()  # (R, t, n_pairs, gate) of each pose not scored yet, in the order reached


def _icp_iterations(pb: _IcpProblem, R0, st: _IcpState, iterations: int, max_rotation_deg, history,
                    score: bool = True) -> _IcpState:
    """The ICP loop from ``st`` for at most ``iterations`` more updates: the gate shrinking from
    ``max_corr_dist`` to ``gate_floor`` (by update number ``st.k`` onwards), each rotation kept within
    ``max_rotation_deg`` of ``R0``, the run's start. Returns the new :class:`_IcpState`. No update depends on
    a score, so the new iterates (and an unscored start, first) are scored together after the loop (one
    :func:`_costs` call, far less overhead than one per pose), and the best pose seen is then found in the
    same order. ``history`` (a list or None) gets one entry per scored pose in that order, the start first.
    A run's first update pairs the start at the full gate, so it also records the start's statistics
    (``start_stats``). With ``score`` False nothing is scored: the poses wait in the state's ``unscored`` for a
    later call (the scores, and so the best pose, are the same as if they had been scored at once)."""
    Rk, tk, k, converged, start_stats = st.R.copy(), st.t.copy(), st.k, st.converged, st.start_stats
    # (R, t, n_pairs, gate) of each pose to score: an unscored run's start first, then every update
    iterates = list(st.unscored) if st.best is not None or st.unscored else [(st.R, st.t, 0, pb.max_corr_dist)]
    for _ in range(int(iterations)):
        if converged:
            break
        gate = max(pb.max_corr_dist * 0.75**k, pb.gate_floor)
        X, NX = _posed(pb, Rk, tk)
        if len(X) < 6:
            break
        i, j = _pairs(pb, X, NX, gate)
        if k == 0:  # a run's first update pairs at the full gate: the start's statistics (see _refine_result)
            start_stats = _pair_stats(pb, X, i, j)
        if len(i) < 6:
            break
        step, c = _gauss_newton_step(X[i], pb.Q[j], pb.N[j], pb.huber, gate)
        Rd = _exp_so3(step[:3])
        Rk = _nearest_rotation(Rd @ Rk)
        tk = Rd @ (tk - c) + c + step[3:]
        if max_rotation_deg is not None:
            Rk = _limit_rotation(Rk, R0, np.radians(max_rotation_deg))
        k += 1
        iterates.append((Rk.copy(), tk.copy(), int(len(i)), gate))
        converged = bool(np.linalg.norm(step[:3]) < 1e-4 and np.linalg.norm(step[3:]) < 1e-5)
    if not score or not iterates:
        return _IcpState(k, Rk, tk, st.cost, st.best, converged, st.start_cost, start_stats, tuple(iterates))
    costs = _costs(pb, [it[0] for it in iterates], [it[1] for it in iterates])
    best = st.best if st.best is not None else (costs[0], iterates[0][0], iterates[0][1])
    for (R_i, t_i, n_pairs, gate), cost_i in zip(iterates, costs, strict=True):
        if history is not None:
            history.append({"R": R_i.copy(), "t": t_i.copy(), "cost": cost_i, "n_pairs": n_pairs, "gate": gate})
        if cost_i < best[0]:
            best = (cost_i, R_i, t_i)  # the iterates are copies already
    return _IcpState(k, Rk, tk, costs[-1], best, converged, costs[0] if st.best is None else st.start_cost,
                     start_stats)


@dataclass(frozen=True, eq=False)
class _PoseFit:
    """One ICP run before its statistics (:func:`_refine_result` adds them): the problem (None: too few observed
    points), the start and the returned pose, and what :func:`_resume_fit` needs to run it further."""

    pb: _IcpProblem | None
    R0: np.ndarray  # (3, 3) start
    t0: np.ndarray  # (3,)
    R: np.ndarray  # (3, 3) returned pose (the start unless accepted; an unscored fit's last iterate)
    t: np.ndarray  # (3,)
    converged: bool
    accepted: bool
    cost0: float = float("nan")  # the start's score
    state: _IcpState | None = None  # the loop's state (None: no problem)
    max_rotation_deg: float | None = None


def _chosen(pb: _IcpProblem | None, R0, t0, cost0: float, st: _IcpState, max_rotation_deg) -> _PoseFit:
    """The :class:`_PoseFit` of a loop's state: the last iterate if it scores within 5 % of the best pose seen
    (and below the start), else the best one; the start when nothing scored lower."""
    cost, Rb, tb = st.best
    if st.k and st.cost < cost0 and st.cost <= 1.05 * cost:
        # the last iterate is usually the most accurate; keep it unless an earlier one was clearly better
        cost, Rb, tb = st.cost, st.R, st.t
    return _PoseFit(pb, R0, t0, Rb, tb, st.converged, bool(cost < cost0), cost0, st, max_rotation_deg)


def _fit_pose(points_canon, R, t, s, depth, K, *, iterations: int = ICP_ITERATIONS, crop_margin: float = 1.2,
              max_corr_dist: float = 0.02, huber: float = 0.005, max_rotation_deg: float | None = 2.0,
              exclude_mask=None, history: list | None = None, model: _Model | None = None,
              score: bool = True) -> _PoseFit:
    """:func:`refine_pose` (the same arguments and defaults) up to its statistics, which :func:`_refine_result`
    adds. :func:`~.yaw.yaw_search`, which refines one cloud from several starts, passes its ``model``
    (:func:`_model`, of ``points_canon`` at ``s``) so that it is built once. With ``score`` False the run's
    poses are not scored: the fit's ``R, t`` are its last iterate, not accepted, until :func:`_resume_fit`
    scores them. The yaw search screens its turns this way and resumes only the best one."""
    P, R0, t0, s, d, K, valid = _check_pose_inputs(points_canon, R, t, s, depth, K, iterations, crop_margin,
                                                   max_corr_dist, huber, max_rotation_deg, exclude_mask)
    # 1. observed points in the enlarged predicted box, with normals from the depth image
    observed = _observed_points(P, R0, t0, s, d, K, valid, crop_margin, max_corr_dist)
    if observed is None:
        return _PoseFit(None, R0, t0, R0, t0, False, False)
    Q, N, step = observed[:3]
    pb = _icp_problem(model if model is not None else _model(P, s), d, K, Q, N, step, max_corr_dist, huber)

    # the start is scored with the updates, in one call (its entry comes first in the history)
    st = _icp_iterations(pb, R0, _IcpState(0, R0, t0, float("nan"), None), iterations, max_rotation_deg, history,
                         score)
    if not score:
        return _PoseFit(pb, R0, t0, st.R, st.t, st.converged, False, float("nan"), st, max_rotation_deg)
    return _chosen(pb, R0, t0, st.start_cost, st, max_rotation_deg)


def _resume_fit(fit: _PoseFit, iterations: int) -> _PoseFit:
    """``fit`` run for at most ``iterations`` more updates, as if its run had been that much longer (the gate
    goes on shrinking, the rotation cap stays about its start), its poses scored (those of an unscored fit too).
    A fit without a problem comes back as it is."""
    if fit.pb is None or fit.state is None or (int(iterations) <= 0 and not fit.state.unscored):
        return fit
    st = _icp_iterations(fit.pb, fit.R0, fit.state, max(int(iterations), 0), fit.max_rotation_deg, None)
    return _chosen(fit.pb, fit.R0, fit.t0, st.start_cost, st, fit.max_rotation_deg)


def _refine_result(fit: _PoseFit) -> RefineResult:
    """The :class:`RefineResult` of an ICP run: its pose, with the inlier statistics at the start and the end."""
    if fit.pb is None:
        return RefineResult(fit.R0.copy(), fit.t0.copy(), 0, float("nan"), float("nan"), False, False)
    start = fit.state.start_stats if fit.state is not None else None  # the first update's pairs, if it ran
    n0, rmse0 = start if start is not None else _stats(fit.pb, fit.R0, fit.t0)
    n_in, rmse = _stats(fit.pb, fit.R, fit.t) if fit.accepted else (n0, rmse0)
    return RefineResult(fit.R.copy(), fit.t.copy(), n_in, rmse0, rmse, fit.converged, fit.accepted)


def refine_pose(points_canon, R, t, s, depth, K, *, iterations: int = ICP_ITERATIONS, crop_margin: float = 1.2,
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
    the input does (see the package docstring), and without enough observed points the input pose comes back
    with NaN RMSEs. Pass a list as ``history`` to receive one dict per pose evaluated (``R``, ``t``, ``cost``,
    ``n_pairs``, ``gate``), the input pose first, e.g. to plot the cost per iteration.
    """
    fit = _fit_pose(points_canon, R, t, s, depth, K, iterations=iterations, crop_margin=crop_margin,
                    max_corr_dist=max_corr_dist, huber=huber, max_rotation_deg=max_rotation_deg,
                    exclude_mask=exclude_mask, history=history)
    return _refine_result(fit)
