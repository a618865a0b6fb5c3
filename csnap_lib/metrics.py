"""Evaluation: NOCS 3D IoU, pose errors, mAP and Chamfer distance (notebook ``09``).

This module re-implements the evaluation that the CenterSnap paper reports (Table I, Table II): the NOCS
/ object-deformnet ``compute_mAP`` protocol, so that our numbers are computed the same way as the published
ones.

Inputs are **NOCS result dictionaries**, one per image, with exactly these keys (``N`` ground-truth objects,
``M`` predictions)::

    gt_class_ids (N,)         int, 0 background/distractor, 1 bottle ... 6 mug
    gt_RTs (N, 4, 4)          sRT: canonical box -> camera, scale folded into the rotation block
    gt_scales (N, 3)          canonical box extents (the box is +-gt_scales/2, then mapped by gt_RTs)
    gt_handle_visibility (N,) 0 when a mug's handle is hidden (the mug then counts as symmetric)
    pred_class_ids (M,), pred_RTs (M, 4, 4), pred_scales (M, 3), pred_scores (M,)

With the course conventions an object of pose ``(R, t)``, metric scale ``s`` (bounding-box diagonal) and
canonical box extents ``e`` (unit diagonal) has ``sRT = geometry.sim3(R, t, s)`` and ``scales = e``.

What the protocol does (official-code notes, section 6):

* **3D IoU** (:func:`compute_3d_iou`). ``mode="nocs"`` reproduces the published code *including its quirk*:
  the 8 box corners are mapped to the camera and max/min are taken over each corner's xyz coordinates
  instead of over the corners, so the number depends on where the box is (two boxes shifted by 2 cm at
  z = 1 m score 0.922, the same boxes at the origin 0.512; the true IoU is 0.667). ``mode="exact"`` is the
  true IoU of the two oriented boxes. Symmetric objects (bottle, bowl, can; a mug with hidden handle) keep
  the best IoU over ``n_sym`` rotations of the prediction about its y axis.
* **Pose errors** (:func:`compute_rt_errors`): rotation angle in degrees (only the y axes for symmetric
  objects) and translation error in centimetres.
* **Matching**: per class and image, predictions in descending score order greedily take the unmatched
  ground truth of highest IoU above the threshold (strict ``>``). Pose matching runs on the pairs matched
  at IoU 0.1 and takes, per prediction, the unmatched ground truth of smallest ``degrees + cm`` within both
  thresholds. IoUs are stored in float32 and compared with the thresholds in float64, as the published
  code did under NumPy 1.
* **AP** (:func:`compute_ap_and_acc`): VOC all-points interpolated average precision, per class over the
  whole test set; the mAP is the plain mean over the six classes.

One deliberate difference: object-deformnet gives a class that has no ground truth anywhere in the test set
an AP of 0 (no predictions) or NaN (some predictions), which then drags or poisons the mean. Here such a class
gets NaN and the mean row averages the classes that do have ground truth. With every class present (the usual
case) the numbers are identical.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from csnap_lib import geometry
from csnap_lib.geometry import CATEGORY_NAMES, CLASS_NAMES, MUG_CLASS_ID, SYMMETRIC_CLASS_IDS

RESULT_KEYS = ("gt_class_ids", "gt_RTs", "gt_scales", "gt_handle_visibility",
               "pred_class_ids", "pred_RTs", "pred_scales", "pred_scores")

NUM_CLASSES = len(CLASS_NAMES)  # 7: background + 6 categories

IOU_MODES = ("nocs", "exact")


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


DEFAULT_THRESHOLDS = {
    # i / 100 and i / 2 exactly as object-deformnet's evaluate.py writes them (np.linspace(0, 1, 101) can
    # differ from i / 100 in the last bit, which matters for the strict IoU > threshold test).
    "iou": _frozen(np.arange(101) / 100.0),  # 0, 0.01, ..., 1
    "degree": _frozen(np.arange(61, dtype=np.float64)),  # 0, 1, ..., 60 degrees
    "shift": _frozen(np.arange(21) / 2.0),  # 0, 0.5, ..., 10 cm
}
"""The threshold arrays of object-deformnet's ``evaluate.py`` (read-only). :func:`nocs_map` appends 360
degrees and 100 cm to the pose thresholds itself."""

SUMMARY_KEYS = ("iou25", "iou50", "iou75", "5deg2cm", "5deg5cm", "5deg10cm", "10deg2cm", "10deg5cm", "10deg10cm")
_SUMMARY_IOU = {"iou25": 0.25, "iou50": 0.50, "iou75": 0.75}
_SUMMARY_POSE = {"5deg2cm": (5, 2), "5deg5cm": (5, 5), "5deg10cm": (5, 10), "10deg2cm": (10, 2),
                 "10deg5cm": (10, 5), "10deg10cm": (10, 10)}

# ---------------------------------------------------------------------------------- published numbers
TABLE1_KEYS = ("iou25", "iou50", "5deg5cm", "5deg10cm", "10deg5cm", "10deg10cm")
TABLE1_HEADERS = ("IOU25", "IOU50", "5°5cm", "5°10cm", "10°5cm", "10°10cm")

PAPER_TABLE1_CAMERA25 = {
    "CenterSnap": {"iou25": 93.2, "iou50": 92.3, "5deg5cm": 63.0, "5deg10cm": 69.5, "10deg5cm": 79.5,
                   "10deg10cm": 87.9},
    "CenterSnap-R": {"iou25": 93.2, "iou50": 92.5, "5deg5cm": 66.2, "5deg10cm": 71.7, "10deg5cm": 81.3,
                     "10deg10cm": 87.9},
}
"""Paper Table I, CAMERA25 columns (mAP in percent): direct regression and with ICP refinement."""

PAPER_TABLE1_REAL275 = {
    "CenterSnap": {"iou25": 83.5, "iou50": 80.2, "5deg5cm": 27.2, "5deg10cm": 29.2, "10deg5cm": 58.8,
                   "10deg10cm": 64.4},
    "CenterSnap-R": {"iou25": 83.5, "iou50": 80.2, "5deg5cm": 29.1, "5deg10cm": 31.6, "10deg5cm": 64.3,
                     "10deg10cm": 70.9},
}
"""Paper Table I, REAL275 columns (mAP in percent)."""

PAPER_TABLE2_CAMERA25_CD = {"bottle": 0.11, "bowl": 0.10, "camera": 0.29, "can": 0.13, "laptop": 0.07,
                            "mug": 0.12, "mean": 0.14}
"""Paper Table II, CenterSnap row, CAMERA25: Chamfer distance in units of 1e-2 (i.e. 0.11 means 0.0011)."""

PAPER_TABLE2_REAL275_CD = {"bottle": 0.13, "bowl": 0.10, "camera": 0.43, "can": 0.09, "laptop": 0.07,
                           "mug": 0.06, "mean": 0.15}
"""Paper Table II, CenterSnap row, REAL275: Chamfer distance in units of 1e-2."""


# --------------------------------------------------------------------------------------------- checks
def _class_id(c, name: str) -> int:
    if isinstance(c, (bool, np.bool_)) or not isinstance(c, (int, np.integer, float, np.floating)):
        raise ValueError(f"{name}: expected an integer class id 0..{NUM_CLASSES - 1}, got {c!r}")
    if float(c) != int(c) or not 0 <= int(c) < NUM_CLASSES:
        raise ValueError(f"{name}: expected an integer class id 0..{NUM_CLASSES - 1}, got {c!r}")
    return int(c)


def _matrix44(T, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 sRT matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: contains NaN or inf")
    return T


def _size3(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (3,):
        raise ValueError(f"{name}: expected box extents of shape (3,), got {x.shape}")
    if not np.all(np.isfinite(x)) or np.any(x < 0):
        raise ValueError(f"{name}: expected finite non-negative box extents, got {x}")
    return x


def validate_result(result: Mapping, index: int | None = None) -> dict:
    """Check one NOCS result dictionary and return a clean copy of its arrays (notebook 09).

    Raises ``ValueError`` naming the key, the expected and the actual shape. Empty arrays of any shape are
    accepted for an image without ground truth or without predictions (object-deformnet writes ``[]``).
    """
    where = "result" if index is None else f"results[{index}]"
    if not isinstance(result, Mapping):
        raise ValueError(f"{where}: expected a dict with keys {RESULT_KEYS}, got {type(result).__name__}")
    missing = [k for k in RESULT_KEYS if k not in result]
    if missing:
        raise ValueError(f"{where}: missing key(s) {missing}; a NOCS result needs {RESULT_KEYS}")
    out = {}
    for prefix, keys in (("gt", RESULT_KEYS[:4]), ("pred", RESULT_KEYS[4:])):
        ids_key = keys[0]
        ids = np.asarray(result[ids_key])
        if ids.ndim != 1 and ids.size > 0:
            raise ValueError(f"{where}['{ids_key}']: expected shape (n,), got {ids.shape}")
        n = int(ids.size)
        tails = {"_class_ids": (), "_RTs": (4, 4), "_scales": (3,), "_handle_visibility": (), "_scores": ()}
        for key in keys:
            a = np.asarray(result[key])
            tail = tails[key[len(prefix):]]
            expected = (n,) + tail
            if a.size == 0 and n == 0:
                a = a.reshape(expected)
            if a.shape != expected:
                raise ValueError(f"{where}['{key}']: expected shape {expected}, got {a.shape}")
            if a.size and not np.issubdtype(a.dtype, np.number) and a.dtype != np.bool_:
                raise ValueError(f"{where}['{key}']: expected a numeric array, got dtype {a.dtype}")
            a = a.astype(np.float64)
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{where}['{key}']: contains NaN or inf")
            out[key] = a
        cls = out[ids_key]
        if np.any(cls != np.round(cls)) or np.any((cls < 0) | (cls >= NUM_CLASSES)):
            raise ValueError(f"{where}['{ids_key}']: expected integer class ids 0..{NUM_CLASSES - 1}, "
                             f"got {np.unique(cls)}")
        out[ids_key] = cls.astype(np.int64)
        RTs = out[f"{prefix}_RTs"]
        bad = np.flatnonzero(~np.all(RTs[:, 3, :] == [0.0, 0.0, 0.0, 1.0], axis=1))
        if bad.size:
            raise ValueError(f"{where}['{prefix}_RTs'][{bad[0]}]: expected the bottom row [0, 0, 0, 1], "
                             f"got {RTs[bad[0], 3, :]}")
    return out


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
    from scipy.spatial import ConvexHull, QhullError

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


# ------------------------------------------------------------------------------------------------- AP
def _ap_rows(tp_sorted: np.ndarray, n_gt: int) -> np.ndarray:
    """VOC all-points AP of each row of ``tp_sorted`` (..., M) (already in descending score order)."""
    m = tp_sorted.shape[-1]
    cum = np.cumsum(tp_sorted, axis=-1)  # (..., M)
    precision = cum / np.arange(1, m + 1)
    # object-deformnet keeps recalls in float32; reproduce that to the last bit.
    recall = (cum.astype(np.float32) / np.float32(n_gt)).astype(np.float64)
    lead = tp_sorted.shape[:-1]
    precision = np.concatenate([np.zeros(lead + (1,)), precision, np.zeros(lead + (1,))], axis=-1)
    recall = np.concatenate([np.zeros(lead + (1,)), recall, np.ones(lead + (1,))], axis=-1)
    precision = np.flip(np.maximum.accumulate(np.flip(precision, -1), axis=-1), -1)  # non-increasing
    step = recall[..., 1:] - recall[..., :-1]  # zero where recall does not change
    return np.sum(step * precision[..., 1:], axis=-1)


def compute_ap_and_acc(pred_matches, pred_scores, gt_matches) -> tuple[float, float]:
    """VOC all-points interpolated average precision and accuracy of one match list (notebook 09).

    ``pred_matches`` (M,): the index of the matched ground truth per prediction, -1 for a false positive;
    ``pred_scores`` (M,); ``gt_matches`` (N,): only its length (the number of ground truths) is used.
    Predictions are sorted by descending score; precision is made non-increasing from the right and
    integrated over recall. ``acc`` is the fraction of predictions that are true positives. With no ground
    truth AP is NaN; with no predictions AP is 0 and acc NaN.
    """
    pred_matches = np.asarray(pred_matches, dtype=np.float64).reshape(-1)
    pred_scores = np.asarray(pred_scores, dtype=np.float64).reshape(-1)
    n_gt = int(np.asarray(gt_matches).size)
    if pred_matches.shape != pred_scores.shape:
        raise ValueError(f"compute_ap_and_acc: pred_matches {pred_matches.shape} and pred_scores "
                         f"{pred_scores.shape} must have the same shape")
    if n_gt == 0:
        return float("nan"), (float(np.mean(pred_matches > -1)) if pred_matches.size else float("nan"))
    order = np.argsort(pred_scores)[::-1]
    tp = (pred_matches[order] > -1).astype(np.float64)
    ap = float(_ap_rows(tp, n_gt)) if tp.size else 0.0
    acc = float(tp.mean()) if tp.size else float("nan")
    return ap, acc


# ------------------------------------------------------------------------------------------- matching
def _iou_matches(overlaps: np.ndarray, pred_cls: np.ndarray, gt_cls: np.ndarray, thresholds: np.ndarray):
    """Greedy IoU matching for all thresholds at once (predictions already in descending score order).

    For each prediction the ground truths are visited in descending IoU: an already matched one is skipped,
    an IoU below the threshold ends the search, another class is skipped, and IoU > threshold matches.
    Returns ``pred_matches`` (T, M) and ``gt_matches`` (T, N): matched index or -1.
    """
    n_thr = len(thresholds)
    m, n = overlaps.shape
    pred_matches = -np.ones((n_thr, m), dtype=np.int64)
    gt_matches = -np.ones((n_thr, n), dtype=np.int64)
    thr = np.asarray(thresholds, dtype=np.float64)
    for i in range(m):
        searching = np.ones(n_thr, dtype=bool)
        for j in np.argsort(overlaps[i])[::-1]:
            iou = float(overlaps[i, j])  # float32 IoU compared in float64, as numpy 1.x did
            looking = searching & (gt_matches[:, j] == -1)
            if not np.any(looking):
                continue
            below = looking & (iou < thr)
            searching &= ~below
            if pred_cls[i] != gt_cls[j]:
                continue
            hit = looking & ~below & (iou > thr)
            gt_matches[hit, j] = i
            pred_matches[hit, i] = j
            searching &= ~hit
            if not np.any(searching):
                break
    return pred_matches, gt_matches


def _pose_matches(errors: np.ndarray, pred_cls: np.ndarray, gt_cls: np.ndarray, degrees: np.ndarray,
                  shifts: np.ndarray):
    """Greedy pose matching for every (degree, shift) threshold pair at once.

    ``errors`` (M, N, 2) holds (degrees, cm). Per prediction the ground truths are visited in ascending
    ``degrees + cm``; the first unmatched one of the same class within both thresholds is taken.
    Returns ``pred_matches`` (D, S, M) and ``gt_matches`` (D, S, N).
    """
    m, n = errors.shape[:2]
    d, s = len(degrees), len(shifts)
    pred_matches = -np.ones((d, s, m), dtype=np.int64)
    gt_matches = -np.ones((d, s, n), dtype=np.int64)
    if m == 0 or n == 0:
        return pred_matches, gt_matches
    deg = np.asarray(degrees, dtype=np.float64)[:, None]  # (D, 1)
    sh = np.asarray(shifts, dtype=np.float64)[None, :]  # (1, S)
    for i in range(m):
        searching = np.ones((d, s), dtype=bool)
        for j in np.argsort(np.sum(errors[i], axis=-1)):
            if pred_cls[i] != gt_cls[j]:
                continue
            ok = (errors[i, j, 0] <= deg) & (errors[i, j, 1] <= sh)  # (D, S)
            hit = searching & ok & (gt_matches[:, :, j] == -1)
            gt_matches[hit, j] = i
            pred_matches[hit, i] = j
            searching &= ~hit
            if not np.any(searching):
                break
    return pred_matches, gt_matches


def _threshold_array(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.size == 0 or not np.all(np.isfinite(a)):
        raise ValueError(f"nocs_map: {name} must be a non-empty list of finite numbers, got {x!r}")
    return a


def nocs_map(results: Sequence[Mapping], degree_thresholds, shift_thresholds, iou_3d_thresholds,
             iou_pose_thres: float = 0.1, use_matches_for_pose: bool = True, iou_mode: str = "nocs",
             n_sym: int = 20, progress: bool = True):
    """NOCS / object-deformnet mean average precision over a list of result dicts (notebook 09).

    Returns ``(iou_aps, pose_aps, iou_acc, pose_acc)`` laid out like object-deformnet's ``compute_mAP``:
    ``iou_aps`` and ``iou_acc`` have shape (8, T) and ``pose_aps`` and ``pose_acc`` (8, D + 1, S + 1):
    row 0 is the background (always 0), rows 1..6 the classes bottle..mug, the last row the mean over the six
    classes. 360 degrees and 100 cm are appended to the pose thresholds (so ``pose_aps[:, -1, j]`` ignores
    rotation and ``pose_aps[:, i, -1]`` ignores translation). With ``use_matches_for_pose`` only the
    predictions and ground truths matched at IoU ``iou_pose_thres`` (which must be one of the IoU
    thresholds) take part in the pose matching. ``iou_mode`` picks :func:`compute_3d_iou`'s mode. A class
    without any ground truth gets NaN and is left out of the mean (object-deformnet: 0 or NaN).
    """
    from tqdm.auto import tqdm

    if isinstance(results, Mapping) or not isinstance(results, Sequence):
        raise ValueError(f"nocs_map: expected a list of result dicts, got {type(results).__name__}")
    if iou_mode not in IOU_MODES:
        raise ValueError(f"nocs_map: iou_mode must be one of {IOU_MODES}, got {iou_mode!r}")
    iou_thr = _threshold_array(iou_3d_thresholds, "iou_3d_thresholds")
    deg_thr = np.append(_threshold_array(degree_thresholds, "degree_thresholds"), 360.0)
    shift_thr = np.append(_threshold_array(shift_thresholds, "shift_thresholds"), 100.0)
    pose_index = None
    if use_matches_for_pose:
        close = np.flatnonzero(np.isclose(iou_thr, iou_pose_thres, rtol=0, atol=1e-12))
        if close.size == 0:
            raise ValueError(f"nocs_map: iou_pose_thres={iou_pose_thres} must be one of the IoU thresholds "
                             f"when use_matches_for_pose=True")
        pose_index = int(close[0])
    clean = [validate_result(r, k) for k, r in enumerate(results)]

    n_t, n_d, n_s = len(iou_thr), len(deg_thr), len(shift_thr)
    # per class: lists of per-image true-positive flags and scores, and ground-truth counts
    iou_tp = {c: [] for c in range(1, NUM_CLASSES)}
    iou_scores = {c: [] for c in range(1, NUM_CLASSES)}
    iou_ngt = dict.fromkeys(range(1, NUM_CLASSES), 0)
    pose_tp = {c: [] for c in range(1, NUM_CLASSES)}
    pose_scores = {c: [] for c in range(1, NUM_CLASSES)}
    pose_ngt = dict.fromkeys(range(1, NUM_CLASSES), 0)

    for r in tqdm(clean, desc="nocs_map", disable=not progress, leave=False):
        for c in range(1, NUM_CLASSES):
            g = r["gt_class_ids"] == c
            p = r["pred_class_ids"] == c
            if not np.any(g) and not np.any(p):
                continue
            gt_RT, gt_size = r["gt_RTs"][g], r["gt_scales"][g]
            gt_hv = r["gt_handle_visibility"][g] if c == MUG_CLASS_ID else np.ones(int(g.sum()))
            order = np.argsort(r["pred_scores"][p])[::-1]
            pr_RT, pr_size, pr_score = r["pred_RTs"][p][order], r["pred_scales"][p][order], r["pred_scores"][p][order]
            m, n = len(pr_RT), len(gt_RT)
            pr_cls, gt_cls = np.full(m, c), np.full(n, c)

            overlaps = np.zeros((m, n), dtype=np.float32)  # float32, as in the published code
            for i in range(m):
                for j in range(n):
                    overlaps[i, j] = compute_3d_iou(pr_RT[i], gt_RT[j], pr_size[i], gt_size[j], c, c, gt_hv[j],
                                                    mode=iou_mode, n_sym=n_sym)
            pm, gm = _iou_matches(overlaps, pr_cls, gt_cls, iou_thr)  # (T, M), (T, N)
            iou_tp[c].append(pm > -1)
            iou_scores[c].append(pr_score)
            iou_ngt[c] += n

            if use_matches_for_pose:
                keep_p, keep_g = pm[pose_index] > -1, gm[pose_index] > -1
                pr_RT, pr_score, pr_cls = pr_RT[keep_p], pr_score[keep_p], pr_cls[keep_p]
                gt_RT, gt_hv, gt_cls = gt_RT[keep_g], gt_hv[keep_g], gt_cls[keep_g]
            errors = np.zeros((len(pr_RT), len(gt_RT), 2))
            for i in range(len(pr_RT)):
                for j in range(len(gt_RT)):
                    errors[i, j] = compute_rt_errors(pr_RT[i], gt_RT[j], gt_cls[j], gt_hv[j])
            ppm, _ = _pose_matches(errors, pr_cls, gt_cls, deg_thr, shift_thr)  # (D, S, M')
            pose_tp[c].append(ppm > -1)
            pose_scores[c].append(pr_score)
            pose_ngt[c] += len(gt_RT)

    iou_aps = np.zeros((NUM_CLASSES + 1, n_t))
    iou_acc = np.zeros((NUM_CLASSES + 1, n_t))
    pose_aps = np.zeros((NUM_CLASSES + 1, n_d, n_s))
    pose_acc = np.zeros((NUM_CLASSES + 1, n_d, n_s))
    for c in range(1, NUM_CLASSES):
        iou_aps[c], iou_acc[c] = _ap_table(iou_tp[c], iou_scores[c], iou_ngt[c], (n_t,))
        if iou_ngt[c] > 0 and pose_ngt[c] == 0:  # ground truth, none matched at iou_pose_thres: AP 0 (as OD)
            pose_aps[c], pose_acc[c] = np.zeros((n_d, n_s)), np.full((n_d, n_s), np.nan)
        else:
            pose_aps[c], pose_acc[c] = _ap_table(pose_tp[c], pose_scores[c], pose_ngt[c], (n_d, n_s))
    for table in (iou_aps, iou_acc, pose_aps, pose_acc):
        table[-1] = _nanmean_rows(table[1:-1])
    return iou_aps, pose_aps, iou_acc, pose_acc


def _nanmean_rows(a: np.ndarray) -> np.ndarray:
    """Mean over axis 0 ignoring NaN; NaN where every entry is NaN (no warning)."""
    valid = np.isfinite(a)
    count = valid.sum(axis=0)
    total = np.where(valid, a, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _ap_table(tp_list, score_list, n_gt: int, lead: tuple):
    """AP and accuracy for every threshold (``lead`` shape) of one class from the per-image flags."""
    if n_gt == 0:
        return np.full(lead, np.nan), np.full(lead, np.nan)
    if not tp_list or sum(s.size for s in score_list) == 0:
        return np.zeros(lead), np.full(lead, np.nan)
    tp = np.concatenate(tp_list, axis=-1).astype(np.float64)  # (*lead, M)
    scores = np.concatenate(score_list)
    order = np.argsort(scores)[::-1]
    tp = tp[..., order]
    return _ap_rows(tp, n_gt), tp.mean(axis=-1)


# ------------------------------------------------------------------------------------------- summaries
def _index_of(values: np.ndarray, target: float, name: str) -> int:
    idx = np.flatnonzero(np.isclose(values, target, rtol=0, atol=1e-9))
    if idx.size == 0:
        raise ValueError(f"summarize: {name} thresholds do not contain {target}; got {values}")
    return int(idx[0])


def summarize(iou_aps, pose_aps, iou_thresholds, degree_thresholds, shift_thresholds) -> dict:
    """The headline numbers in percent: mean row and ``per_class`` (notebook 09).

    Keys: ``iou25, iou50, iou75, 5deg2cm, 5deg5cm, 5deg10cm, 10deg2cm, 10deg5cm, 10deg10cm`` and
    ``per_class`` (category name -> the same keys). The thresholds are the lists given to :func:`nocs_map`
    (without the 360 / 100 it appends).
    """
    iou_aps = np.asarray(iou_aps, dtype=np.float64)
    pose_aps = np.asarray(pose_aps, dtype=np.float64)
    iou_t = np.asarray(iou_thresholds, dtype=np.float64).reshape(-1)
    deg_t = np.asarray(degree_thresholds, dtype=np.float64).reshape(-1)
    sh_t = np.asarray(shift_thresholds, dtype=np.float64).reshape(-1)
    if iou_aps.shape != (NUM_CLASSES + 1, len(iou_t)):
        raise ValueError(f"summarize: iou_aps expected shape {(NUM_CLASSES + 1, len(iou_t))}, got {iou_aps.shape}")
    expected = (NUM_CLASSES + 1, len(deg_t) + 1, len(sh_t) + 1)
    if pose_aps.shape != expected:
        raise ValueError(f"summarize: pose_aps expected shape {expected} (thresholds plus the appended 360 deg / "
                         f"100 cm), got {pose_aps.shape}")
    iou_idx = {k: _index_of(iou_t, v, "IoU") for k, v in _SUMMARY_IOU.items()}
    pose_idx = {k: (_index_of(deg_t, d, "degree"), _index_of(sh_t, s, "shift")) for k, (d, s) in _SUMMARY_POSE.items()}

    def row(r: int) -> dict:
        out = {k: float(100.0 * iou_aps[r, i]) for k, i in iou_idx.items()}
        out.update({k: float(100.0 * pose_aps[r, i, j]) for k, (i, j) in pose_idx.items()})
        return {k: out[k] for k in SUMMARY_KEYS}

    summary = row(-1)
    summary["per_class"] = {CLASS_NAMES[c]: row(c) for c in range(1, NUM_CLASSES)}
    return summary


def evaluate_results(results: Sequence[Mapping], iou_mode: str = "nocs", progress: bool = True) -> dict:
    """Run :func:`nocs_map` with :data:`DEFAULT_THRESHOLDS` and return :func:`summarize`'s dict (notebook 09)."""
    t = DEFAULT_THRESHOLDS
    iou_aps, pose_aps, _, _ = nocs_map(results, t["degree"], t["shift"], t["iou"], iou_pose_thres=0.1,
                                       use_matches_for_pose=True, iou_mode=iou_mode, progress=progress)
    return summarize(iou_aps, pose_aps, t["iou"], t["degree"], t["shift"])


def _fmt(x) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.1f}"


def results_table_markdown(direct: Mapping, refined: Mapping | None = None,
                           title: str = "Ours (course data)", refined_name: str = "CenterSnap-R (ICP, shape fit)") -> str:
    """A markdown table in the layout of paper Table I: the paper's CAMERA25 rows and ours (notebook 09).

    ``direct`` (and optionally ``refined``, after refinement, its row named ``refined_name``) are
    :func:`summarize` dicts, in percent.
    """
    for name, d in (("direct", direct), ("refined", refined)):
        if d is not None:
            missing = [k for k in TABLE1_KEYS if k not in d]
            if missing:
                raise ValueError(f"results_table_markdown: {name} lacks key(s) {missing}; pass summarize()'s dict")
    lines = ["| Method | " + " | ".join(TABLE1_HEADERS) + " |", "|---|" + "---:|" * len(TABLE1_HEADERS)]
    rows = [("CenterSnap (paper, CAMERA25)", PAPER_TABLE1_CAMERA25["CenterSnap"]),
            ("CenterSnap-R (paper, CAMERA25)", PAPER_TABLE1_CAMERA25["CenterSnap-R"]),
            (f"{title}: CenterSnap", direct)]
    if refined is not None:
        rows.append((f"{title}: {refined_name}", refined))
    for name, d in rows:
        lines.append(f"| {name} | " + " | ".join(_fmt(d[k]) for k in TABLE1_KEYS) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------- Chamfer
def _points(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise ValueError(f"{name}: expected a non-empty point cloud of shape (P, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf")
    return a


def chamfer_distance_np(a, b) -> float:
    """Symmetric Chamfer distance of two clouds (P, 3), (Q, 3): squared NN distances, mean each way, summed.

    This is paper Eq. (2) (and pytorch3d's default), computed with a KD-tree, independent of torch
    (notebook 09).
    """
    from scipy.spatial import cKDTree

    a = _points(a, "a")
    b = _points(b, "b")
    d_ab, _ = cKDTree(b).query(a)
    d_ba, _ = cKDTree(a).query(b)
    return float(np.mean(d_ab**2) + np.mean(d_ba**2))


def chamfer_per_category(pred_points, gt_points, class_ids) -> tuple[float, dict]:
    """Mean Chamfer distance per category and the mean over the categories present (notebook 09).

    ``pred_points`` and ``gt_points`` are sequences of (P, 3) clouds, one per object (the same frame for
    both: canonical for paper Table II, or camera), ``class_ids`` (K,) their classes 1..6. Returns
    ``(mean_over_categories, {category name: mean})`` in the clouds' squared units (Table II prints x100).
    """
    class_ids = np.asarray(class_ids).reshape(-1)
    if not (len(pred_points) == len(gt_points) == len(class_ids)):
        raise ValueError(f"chamfer_per_category: got {len(pred_points)} predicted clouds, {len(gt_points)} "
                         f"ground-truth clouds and {len(class_ids)} class ids; expected equal counts")
    if len(class_ids) == 0:
        raise ValueError("chamfer_per_category: no objects given")
    per: dict[int, list] = {}
    for k, (p, g, c) in enumerate(zip(pred_points, gt_points, class_ids, strict=True)):
        c = _class_id(c, f"class_ids[{k}]")
        if c == 0:
            raise ValueError(f"class_ids[{k}]: background/distractor (0) has no category")
        per.setdefault(c, []).append(chamfer_distance_np(p, g))
    by_name = {CLASS_NAMES[c]: float(np.mean(v)) for c, v in sorted(per.items())}
    return float(np.mean(list(by_name.values()))), by_name


def chamfer_table_markdown(per_category: Mapping, title: str = "Ours (course data)",
                           extra: Mapping[str, Mapping] | None = None) -> str:
    """Paper Table II layout (CAMERA25, Chamfer x 1e-2): the paper's CenterSnap row and ours (notebook 09).

    ``per_category`` maps category names (and optionally ``"mean"``) to Chamfer distances in squared units
    of the canonical frame (unit bounding-box diagonal), as :func:`chamfer_per_category` returns them;
    ``extra`` maps the titles of further rows (the refined reconstructions) to such mappings.
    """
    cols = list(CATEGORY_NAMES) + ["mean"]

    def row(name: str, values: Mapping) -> str:
        ours = {k: float(v) * 100.0 for k, v in values.items()}
        if "mean" not in ours:
            present = [ours[c] for c in CATEGORY_NAMES if c in ours]
            ours["mean"] = float(np.mean(present)) if present else float("nan")
        return f"| {name} | " + " | ".join("–" if c not in ours or not np.isfinite(ours[c]) else f"{ours[c]:.2f}"
                                           for c in cols) + " |"

    lines = ["| Method | " + " | ".join(c.capitalize() for c in cols) + " |", "|---|" + "---:|" * len(cols)]
    lines.append("| CenterSnap (paper, CAMERA25) | " + " | ".join(f"{PAPER_TABLE2_CAMERA25_CD[c]:.2f}" for c in cols)
                 + " |")
    lines.append(row(title, per_category))
    lines.extend(row(name, values) for name, values in (extra or {}).items())
    return "\n".join(lines)
