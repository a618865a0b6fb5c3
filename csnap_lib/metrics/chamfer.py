"""Chamfer distance of reconstructed point clouds, per object and per category (notebooks ``04`` and ``09``).

Paper Eq. (2): squared nearest-neighbour distances, a mean each way, summed. numpy / scipy only: the
evaluation does not need torch. :func:`chamfer_distance_np` (one pair, float64, KD-tree) and
:func:`chamfer_per_category` give paper Table II (notebook 09). The auto-encoder is scored with the
differentiable training loss itself (``losses.chamfer_distance``, float32; ``evaluate.sampling_floor``).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import CLASS_NAMES
from .checks import _class_id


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
