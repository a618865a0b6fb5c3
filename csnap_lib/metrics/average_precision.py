"""The NOCS mean average precision: matching, AP, :func:`nocs_map`, summaries (notebook ``09``).

This re-implements the NOCS / object-deformnet ``compute_mAP`` protocol that the CenterSnap paper reports
(Table I), so that our numbers are computed the same way as the published ones (official-code notes,
section 6):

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

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from tqdm.auto import tqdm

from ..geometry import CLASS_NAMES, MUG_CLASS_ID, NUM_CLASSES
from .checks import validate_result
from .iou_pose import IOU_MODES, compute_3d_iou, compute_rt_errors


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


# ---------------------------------------------------------------------------------------------- mAP
def _threshold_array(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.size == 0 or not np.all(np.isfinite(a)):
        raise ValueError(f"nocs_map: {name} must be a non-empty list of finite numbers, got {x!r}")
    return a


@dataclass
class _ClassTally:
    """What :func:`nocs_map` gathers for one class over the images: per-image flags, scores, ground-truth counts."""

    iou_tp: list = field(default_factory=list)  # (T, M) true-positive flags per image
    iou_scores: list = field(default_factory=list)  # (M,) prediction scores per image
    iou_ngt: int = 0
    pose_tp: list = field(default_factory=list)  # (D, S, M') flags per image (the predictions matched at IoU)
    pose_scores: list = field(default_factory=list)  # (M',) per image
    pose_ngt: int = 0


def _map_thresholds(degree_thresholds, shift_thresholds, iou_3d_thresholds, iou_pose_thres: float,
                    use_matches_for_pose: bool):
    """Checked threshold arrays (360 degrees and 100 cm appended) and the row of ``iou_pose_thres``.

    Returns ``(iou_thr (T,), deg_thr (D,), shift_thr (S,), pose_index)``; ``pose_index`` is ``None``
    unless ``use_matches_for_pose``.
    """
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
    return iou_thr, deg_thr, shift_thr, pose_index


def _overlaps(pr_RT, gt_RT, pr_size, gt_size, c: int, gt_hv, iou_mode: str, n_sym: int) -> np.ndarray:
    """3D IoU of every prediction (M) with every ground truth (N) of class ``c`` -> (M, N) float32."""
    m, n = len(pr_RT), len(gt_RT)
    overlaps = np.zeros((m, n), dtype=np.float32)  # float32, as in the published code
    for i in range(m):
        for j in range(n):
            overlaps[i, j] = compute_3d_iou(pr_RT[i], gt_RT[j], pr_size[i], gt_size[j], c, c, gt_hv[j],
                                            mode=iou_mode, n_sym=n_sym)
    return overlaps


def _pose_errors(pr_RT, gt_RT, gt_cls, gt_hv) -> np.ndarray:
    """(degrees, cm) of every prediction (M) against every ground truth (N) -> (M, N, 2)."""
    errors = np.zeros((len(pr_RT), len(gt_RT), 2))
    for i in range(len(pr_RT)):
        for j in range(len(gt_RT)):
            errors[i, j] = compute_rt_errors(pr_RT[i], gt_RT[j], gt_cls[j], gt_hv[j])
    return errors


def _match_class(r: dict, c: int, tally: _ClassTally, iou_thr, deg_thr, shift_thr, pose_index,
                 iou_mode: str, n_sym: int) -> None:
    """Match the predictions of class ``c`` in one clean result ``r`` and add the flags to ``tally``.

    IoU matching at every threshold, then (with ``pose_index``) pose matching on the pairs matched at
    that IoU threshold only. An image with neither ground truth nor predictions of ``c`` adds nothing.
    """
    g = r["gt_class_ids"] == c
    p = r["pred_class_ids"] == c
    if not np.any(g) and not np.any(p):
        return
    gt_RT, gt_size = r["gt_RTs"][g], r["gt_scales"][g]
    gt_hv = r["gt_handle_visibility"][g] if c == MUG_CLASS_ID else np.ones(int(g.sum()))
    order = np.argsort(r["pred_scores"][p])[::-1]
    pr_RT, pr_size, pr_score = r["pred_RTs"][p][order], r["pred_scales"][p][order], r["pred_scores"][p][order]
    m, n = len(pr_RT), len(gt_RT)
    pr_cls, gt_cls = np.full(m, c), np.full(n, c)

    overlaps = _overlaps(pr_RT, gt_RT, pr_size, gt_size, c, gt_hv, iou_mode, n_sym)  # (M, N)
    pm, gm = _iou_matches(overlaps, pr_cls, gt_cls, iou_thr)  # (T, M), (T, N)
    tally.iou_tp.append(pm > -1)
    tally.iou_scores.append(pr_score)
    tally.iou_ngt += n

    if pose_index is not None:
        keep_p, keep_g = pm[pose_index] > -1, gm[pose_index] > -1
        pr_RT, pr_score, pr_cls = pr_RT[keep_p], pr_score[keep_p], pr_cls[keep_p]
        gt_RT, gt_hv, gt_cls = gt_RT[keep_g], gt_hv[keep_g], gt_cls[keep_g]
    errors = _pose_errors(pr_RT, gt_RT, gt_cls, gt_hv)  # (M', N', 2)
    ppm, _ = _pose_matches(errors, pr_cls, gt_cls, deg_thr, shift_thr)  # (D, S, M')
    tally.pose_tp.append(ppm > -1)
    tally.pose_scores.append(pr_score)
    tally.pose_ngt += len(gt_RT)


def _map_tables(tallies: dict, n_t: int, n_d: int, n_s: int):
    """The four tables of :func:`nocs_map` from the per-class tallies: rows 0 (background), 1..6, mean."""
    iou_aps = np.zeros((NUM_CLASSES + 1, n_t))
    iou_acc = np.zeros((NUM_CLASSES + 1, n_t))
    pose_aps = np.zeros((NUM_CLASSES + 1, n_d, n_s))
    pose_acc = np.zeros((NUM_CLASSES + 1, n_d, n_s))
    for c in range(1, NUM_CLASSES):
        t = tallies[c]
        iou_aps[c], iou_acc[c] = _ap_table(t.iou_tp, t.iou_scores, t.iou_ngt, (n_t,))
        if t.iou_ngt > 0 and t.pose_ngt == 0:  # ground truth, none matched at iou_pose_thres: AP 0 (as OD)
            pose_aps[c], pose_acc[c] = np.zeros((n_d, n_s)), np.full((n_d, n_s), np.nan)
        else:
            pose_aps[c], pose_acc[c] = _ap_table(t.pose_tp, t.pose_scores, t.pose_ngt, (n_d, n_s))
    for table in (iou_aps, iou_acc, pose_aps, pose_acc):
        table[-1] = _nanmean_rows(table[1:-1])
    return iou_aps, pose_aps, iou_acc, pose_acc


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
    if isinstance(results, Mapping) or not isinstance(results, Sequence):
        raise ValueError(f"nocs_map: expected a list of result dicts, got {type(results).__name__}")
    if iou_mode not in IOU_MODES:
        raise ValueError(f"nocs_map: iou_mode must be one of {IOU_MODES}, got {iou_mode!r}")
    iou_thr, deg_thr, shift_thr, pose_index = _map_thresholds(degree_thresholds, shift_thresholds,
                                                              iou_3d_thresholds, iou_pose_thres,
                                                              use_matches_for_pose)
    clean = [validate_result(r, k) for k, r in enumerate(results)]
    tallies = {c: _ClassTally() for c in range(1, NUM_CLASSES)}
    for r in tqdm(clean, desc="nocs_map", disable=not progress, leave=False):
        for c in range(1, NUM_CLASSES):
            _match_class(r, c, tallies[c], iou_thr, deg_thr, shift_thr, pose_index, iou_mode, n_sym)
    return _map_tables(tallies, len(iou_thr), len(deg_thr), len(shift_thr))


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


def _summary_row(iou_aps: np.ndarray, pose_aps: np.ndarray, r: int, iou_idx: dict, pose_idx: dict) -> dict:
    """The :data:`SUMMARY_KEYS` of row ``r`` of the AP tables, in percent."""
    out = {k: float(100.0 * iou_aps[r, i]) for k, i in iou_idx.items()}
    out.update({k: float(100.0 * pose_aps[r, i, j]) for k, (i, j) in pose_idx.items()})
    return {k: out[k] for k in SUMMARY_KEYS}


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
    summary = _summary_row(iou_aps, pose_aps, -1, iou_idx, pose_idx)
    summary["per_class"] = {CLASS_NAMES[c]: _summary_row(iou_aps, pose_aps, c, iou_idx, pose_idx)
                            for c in range(1, NUM_CLASSES)}
    return summary


def evaluate_results(results: Sequence[Mapping], iou_mode: str = "nocs", progress: bool = True) -> dict:
    """Run :func:`nocs_map` with :data:`DEFAULT_THRESHOLDS` and return :func:`summarize`'s dict (notebook 09)."""
    t = DEFAULT_THRESHOLDS
    iou_aps, pose_aps, _, _ = nocs_map(results, t["degree"], t["shift"], t["iou"], iou_pose_thres=0.1,
                                       use_matches_for_pose=True, iou_mode=iou_mode, progress=progress)
    return summarize(iou_aps, pose_aps, t["iou"], t["degree"], t["shift"])
