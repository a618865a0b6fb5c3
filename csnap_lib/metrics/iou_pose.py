"""3D IoU of two boxes and the rotation / translation errors of two poses, as NOCS computes them (notebook ``09``).

Both compare one prediction with one ground truth, each given by an sRT (4, 4) that maps its canonical box
``+-scales/2`` to the camera (scale folded into the rotation block). What the protocol does here
(official-code notes, section 6):

* **3D IoU** (:func:`compute_3d_iou`). ``mode="nocs"`` reproduces the published code *including its quirk*:
  the 8 box corners are mapped to the camera and max/min are taken over each corner's xyz coordinates
  instead of over the corners, so the number depends on where the box is (two boxes shifted by 2 cm at
  z = 1 m score 0.922, the same boxes at the origin 0.512; the true IoU is 0.667). ``mode="exact"`` is the
  true IoU of the two oriented boxes. Symmetric objects (bottle, bowl, can; a mug with hidden handle) keep
  the best IoU over ``n_sym`` rotations of the prediction about its y axis.
* **Pose errors** (:func:`compute_rt_errors`): rotation angle in degrees (only the y axes for symmetric
  objects) and translation error in centimetres.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .. import geometry
from ..geometry import MUG_CLASS_ID, SYMMETRIC_CLASS_IDS
from .checks import _class_id, _matrix44, _size3

IOU_MODES = ("nocs", "exact")


# --------------------------------------------------------------------------------------------- 3D IoU
def _is_symmetric_pair(class_id_1: int, class_id_2: int, handle_visibility) -> bool:
    """The NOCS rule for the y-rotation search: same class, bottle/bowl/can, or a mug with hidden handle."""
    if class_id_1 != class_id_2:
        return False
    return class_id_1 in SYMMETRIC_CLASS_IDS or (class_id_1 == MUG_CLASS_ID and handle_visibility == 0)


def _rot_y_4x4(n: int) -> np.ndarray:
    """The ``n`` homogeneous rotations about y by ``2 pi i / n`` (n, 4, 4)."""
    out = np.zeros((n, 4, 4))
    for i in range(n):
        out[i, :3, :3] = geometry.rot_y(2.0 * math.pi * i / float(n))
        out[i, 3, 3] = 1.0
    return out


def _box_corners_cam(sRTs: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Corners ``+-size/2`` mapped by each sRT (n, 4, 4) -> (n, 8, 3), with the homogeneous divide."""
    corners = np.concatenate([geometry.box_corners(size), np.ones((8, 1))], axis=1)  # (8, 4)
    h = corners @ np.swapaxes(sRTs, -1, -2)  # (n, 8, 4)
    return h[..., :3] / h[..., 3:4]


def _iou_nocs(sRTs_1: np.ndarray, sRT_2: np.ndarray, size_1: np.ndarray, size_2: np.ndarray) -> np.ndarray:
    """The published NOCS 'axis 0' box overlap for n first boxes against one second box -> (n,)."""
    c1 = _box_corners_cam(sRTs_1, size_1)  # (n, 8, 3)
    c2 = _box_corners_cam(sRT_2[None], size_2)  # (1, 8, 3)
    # The quirk: max/min over each corner's xyz coordinates, giving one number per corner.
    max1, min1 = c1.max(axis=-1), c1.min(axis=-1)  # (n, 8)
    max2, min2 = c2.max(axis=-1), c2.min(axis=-1)  # (1, 8)
    extent = np.minimum(max1, max2) - np.maximum(min1, min2)  # (n, 8)
    inter = np.where(extent.min(axis=-1) < 0, 0.0, np.prod(extent, axis=-1))  # (n,)
    union = np.prod(max1 - min1, axis=-1) + np.prod(max2 - min2, axis=-1) - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return inter / union


_EDGES = np.array(geometry.BOX_EDGES)  # (12, 2) corner indices of the box edges

_TOL = 1e-9  # inside tests in a box's local frame, where the box is the cube [-1, 1]^3


def _edge_face_points(corners_a: np.ndarray, local_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points where box A's 12 edges cross box B's 6 face planes and lie inside B.

    ``corners_a`` (n, 8, 3) are A's corners in the camera frame, ``local_a`` (n, 8, 3) the same corners in
    B's local frame, where B is the cube ``[-1, 1]^3``. Returns camera-frame points (n, 72, 3) and a mask
    (n, 72) of the valid ones (12 edges x 3 axes x 2 planes).
    """
    p0, p1 = local_a[:, _EDGES[:, 0]], local_a[:, _EDGES[:, 1]]  # (n, 12, 3)
    w0, w1 = corners_a[:, _EDGES[:, 0]], corners_a[:, _EDGES[:, 1]]
    d = p1 - p0  # (n, 12, 3)
    planes = np.array([-1.0, 1.0])
    crossing = np.abs(d) > 1e-12  # (n, 12, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (planes[None, None, None, :] - p0[..., None]) / d[..., None]  # (n, 12, 3 axes, 2 planes)
    ok = crossing[..., None] & (lam >= -_TOL) & (lam <= 1 + _TOL)
    lam = np.where(ok, lam, 0.0)
    loc = p0[:, :, None, None, :] + lam[..., None] * d[:, :, None, None, :]  # (n, 12, 3, 2, 3)
    ok &= np.all(np.abs(loc) <= 1 + _TOL, axis=-1)
    world = w0[:, :, None, None, :] + lam[..., None] * (w1 - w0)[:, :, None, None, :]  # (n, 12, 3, 2, 3)
    n = len(corners_a)
    return world.reshape(n, 72, 3), ok.reshape(n, 72)


def _iou_exact(sRTs_1: np.ndarray, sRT_2: np.ndarray, size_1: np.ndarray, size_2: np.ndarray) -> np.ndarray:
    """True IoU of n oriented boxes (parallelepipeds) against one, via their intersection polytopes -> (n,).

    Every vertex of a convex intersection is a corner of one box inside the other, or a point where an
    edge of one box crosses a face of the other; the intersection volume is the convex hull of those points.
    """
    M1 = sRTs_1[:, :3, :3] * (size_1 / 2.0)  # (n, 3, 3) columns: half-axes of the boxes 1 (camera frame)
    M2 = sRT_2[:3, :3] * (size_2 / 2.0)  # (3, 3)
    vol1 = 8.0 * np.abs(np.linalg.det(M1))  # (n,)
    vol2 = 8.0 * abs(np.linalg.det(M2))
    ious = np.zeros(len(sRTs_1))
    if vol2 <= 0:
        return ious
    c1, c2 = sRTs_1[:, :3, 3], sRT_2[:3, 3]  # (n, 3), (3,)
    radius1 = np.linalg.norm(M1, axis=1).sum(axis=-1)  # (n,) circumradius bound: sum of half-axis lengths
    radius2 = np.linalg.norm(M2, axis=0).sum()
    todo = np.flatnonzero((vol1 > 0) & (np.linalg.norm(c1 - c2, axis=1) <= radius1 + radius2))
    if todo.size == 0:
        return ious
    M1, c1, vol1_t = M1[todo], c1[todo], vol1[todo]
    corners1 = _box_corners_cam(sRTs_1[todo], size_1)  # (m, 8, 3)
    corners2 = _box_corners_cam(sRT_2[None], size_2)[0]  # (8, 3)
    local1 = (corners1 - c2) @ np.linalg.inv(M2).T  # (m, 8, 3): box 2 is [-1, 1]^3 here
    inv1 = np.linalg.inv(M1)  # (m, 3, 3)
    local2 = np.einsum("mij,mkj->mki", inv1, corners2[None] - c1[:, None])  # (m, 8, 3) in each box 1's frame
    corners2_m = np.broadcast_to(corners2, corners1.shape)
    e1, ok1 = _edge_face_points(corners1, local1)
    e2, ok2 = _edge_face_points(corners2_m, local2)
    pts = np.concatenate([corners1, corners2_m, e1, e2], axis=1)  # (m, 160, 3)
    ok = np.concatenate([np.all(np.abs(local1) <= 1 + _TOL, axis=-1), np.all(np.abs(local2) <= 1 + _TOL, axis=-1),
                         ok1, ok2], axis=1)  # (m, 160)
    for row, k in enumerate(todo):
        p = pts[row][ok[row]]
        if len(p) < 4:
            continue
        try:
            inter = float(ConvexHull(p).volume)
        except QhullError:  # flat or degenerate intersection: zero volume
            continue
        inter = min(inter, vol1_t[row], vol2)
        ious[k] = inter / (vol1_t[row] + vol2 - inter)
    return ious


def compute_3d_iou(sRT_1, sRT_2, scales_1, scales_2, class_id_1: int, class_id_2: int, handle_visibility,
                   mode: str = "nocs", n_sym: int = 20) -> float:
    """3D IoU of a predicted box (``sRT_1``, ``scales_1``) and a ground-truth box (notebook 09).

    ``sRT`` (4, 4) maps the canonical box ``+-scales/2`` to the camera. ``handle_visibility`` is the ground
    truth's. ``mode="nocs"`` reproduces the published NOCS / object-deformnet number, quirk included (see the
    module docstring); ``mode="exact"`` is the true IoU of the two oriented boxes. For a symmetric pair
    (same class, bottle/bowl/can, or mug with ``handle_visibility == 0``) the prediction is right-multiplied
    by ``rot_y(2 pi i / n_sym)``, ``i = 0 .. n_sym-1``, and the best IoU is kept. A ``None`` sRT gives -1.
    """
    if sRT_1 is None or sRT_2 is None:
        return -1.0
    if mode not in IOU_MODES:
        raise ValueError(f"compute_3d_iou: mode must be one of {IOU_MODES}, got {mode!r}")
    if int(n_sym) < 1:
        raise ValueError(f"compute_3d_iou: n_sym must be >= 1, got {n_sym}")
    sRT_1 = _matrix44(sRT_1, "sRT_1")
    sRT_2 = _matrix44(sRT_2, "sRT_2")
    size_1 = _size3(scales_1, "scales_1")
    size_2 = _size3(scales_2, "scales_2")
    c1 = _class_id(class_id_1, "class_id_1")
    c2 = _class_id(class_id_2, "class_id_2")
    if _is_symmetric_pair(c1, c2, handle_visibility):
        candidates = sRT_1[None] @ _rot_y_4x4(int(n_sym))  # (n, 4, 4)
    else:
        candidates = sRT_1[None]  # (1, 4, 4)
    if mode == "nocs":
        ious = _iou_nocs(candidates, sRT_2, size_1, size_2)
    else:
        ious = _iou_exact(candidates, sRT_2, size_1, size_2)
    if not np.any(np.isfinite(ious)):
        return float("nan")  # degenerate boxes (zero volume), as the published code gives 0/0
    return float(max(0.0, np.nanmax(ious)))



# ---------------------------------------------------------------------------------------- pose errors
def compute_rt_errors(sRT_1, sRT_2, class_id: int, handle_visibility) -> tuple[float, float]:
    """Rotation error (degrees) and translation error (cm) between two sRTs, as NOCS computes them (notebook 09).

    ``R = sR / cbrt(det(sR))``. For a ground truth ``class_id`` of bottle, bowl or can, or a mug with
    ``handle_visibility == 0``, only the y axes are compared (any twist about y is free); otherwise the full
    angle ``arccos((trace(R1 R2^T) - 1) / 2)``. The shift is ``||t1 - t2|| * 100``. Both matrices must have
    the bottom row ``[0, 0, 0, 1]``.
    """
    T1 = _matrix44(sRT_1, "sRT_1")
    T2 = _matrix44(sRT_2, "sRT_2")
    for name, T in (("sRT_1", T1), ("sRT_2", T2)):
        if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError(f"compute_rt_errors: {name} must have bottom row [0, 0, 0, 1], got {T[3]}")
    cid = _class_id(class_id, "class_id")
    R1 = T1[:3, :3] / np.cbrt(np.linalg.det(T1[:3, :3]))
    R2 = T2[:3, :3] / np.cbrt(np.linalg.det(T2[:3, :3]))
    symmetric = geometry.is_symmetric(cid, handle_visible=not (handle_visibility == 0))
    theta = geometry.rotation_error_deg(R1, R2, symmetric=symmetric)
    shift = float(np.linalg.norm(T1[:3, 3] - T2[:3, 3]) * 100.0)
    return theta, shift
