"""Evaluation: NOCS 3D IoU, pose errors, mAP and Chamfer distance (notebook ``09``).

This package re-implements the evaluation that the CenterSnap paper reports (Table I, Table II): the NOCS
/ object-deformnet ``compute_mAP`` protocol, so that our numbers are computed the same way as the published
ones. It is model-free: numpy, scipy and ``csnap_lib.geometry`` only.

Inputs are **NOCS result dictionaries**, one per image, with exactly these keys (``N`` ground-truth objects,
``M`` predictions)::

    gt_class_ids (N,)         int, 0 background/distractor, 1 bottle ... 6 mug
    gt_RTs (N, 4, 4)          sRT: canonical box -> camera, scale folded into the rotation block
    gt_scales (N, 3)          canonical box extents (the box is +-gt_scales/2, then mapped by gt_RTs)
    gt_handle_visibility (N,) 0 when a mug's handle is hidden (the mug then counts as symmetric)
    pred_class_ids (M,), pred_RTs (M, 4, 4), pred_scales (M, 3), pred_scores (M,)

With the course conventions an object of pose ``(R, t)``, metric scale ``s`` (bounding-box diagonal) and
canonical box extents ``e`` (unit diagonal) has ``sRT = geometry.sim3(R, t, s)`` and ``scales = e``.

The package re-exports every public name of its submodules, so ``metrics.X`` works whichever holds ``X``.
Each submodule's docstring says what the protocol does there (official-code notes, section 6):

* ``checks``: :data:`RESULT_KEYS` and :func:`validate_result`;
* ``iou_pose``: :func:`compute_3d_iou` (the NOCS quirk and the exact IoU) and :func:`compute_rt_errors`;
* ``average_precision``: matching, :func:`compute_ap_and_acc`, :func:`nocs_map`, :func:`summarize`,
  :func:`evaluate_results`, and the one deliberate difference from object-deformnet (a class without ground
  truth gets NaN and is left out of the mean);
* ``chamfer``: :func:`chamfer_distance_np` and :func:`chamfer_per_category` (paper Table II);
* ``tables``: the paper's published numbers and the markdown tables that put ours beside them.
"""

from .average_precision import (
    DEFAULT_THRESHOLDS,
    SUMMARY_KEYS,
    compute_ap_and_acc,
    evaluate_results,
    nocs_map,
    summarize,
)
from .chamfer import chamfer_distance_np, chamfer_per_category
from .checks import RESULT_KEYS, validate_result
from .iou_pose import IOU_MODES, compute_3d_iou, compute_rt_errors
from .tables import (
    PAPER_TABLE1_CAMERA25,
    PAPER_TABLE1_REAL275,
    PAPER_TABLE2_CAMERA25_CD,
    PAPER_TABLE2_REAL275_CD,
    TABLE1_HEADERS,
    TABLE1_KEYS,
    chamfer_table_markdown,
    results_table_markdown,
)

__all__ = [
    "DEFAULT_THRESHOLDS", "IOU_MODES", "PAPER_TABLE1_CAMERA25", "PAPER_TABLE1_REAL275", "PAPER_TABLE2_CAMERA25_CD",
    "PAPER_TABLE2_REAL275_CD", "RESULT_KEYS", "SUMMARY_KEYS", "TABLE1_HEADERS", "TABLE1_KEYS",
    "chamfer_distance_np", "chamfer_per_category", "chamfer_table_markdown", "compute_3d_iou", "compute_ap_and_acc", "compute_rt_errors",
    "evaluate_results", "nocs_map", "results_table_markdown", "summarize", "validate_result",
]
