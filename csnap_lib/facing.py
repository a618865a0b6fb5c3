"""The course's facing bins: which way a camera, laptop or mug faces, classified (notebooks 06-08).

Not in the paper. A camera's lens, a laptop's screen and a mug's handle are small; a regression of the 3x3
rotation hedges between the ways such an object could face and lands between them. The course therefore
classifies the facing angle (``geometry.facing_angle_deg``: the turn about the object's up axis, seen from
the camera) into ``NetConfig.facing_bins`` bins, with extra channels of the parameter head
(``layout``: they ride along after the 141). Everything about it lives here:

* the bins and their soft labels (:func:`bin_centres`, :func:`soft_labels`) and the training loss
  (:func:`facing_loss`);
* the targets of one scene (:func:`object_angles`);
* the decoding: an angle from the logits (:func:`angles_from_logits`), combined with the regressed
  rotation's own angle (:func:`combine_angles`), and the rotations turned to it (:func:`turn_rotations`).

The paper's pipeline reads without it: ``Predictor(facing="regressed")`` keeps the rotation as regressed.
See docs/experiments.md, "Facing bins" and "Facing angles combined".
"""

from __future__ import annotations

import numpy as np
import torch

from . import geometry

FACING_MODES = ("combined", "regressed")
"""How ``inference.Predictor`` reads the facing: the bins with the regressed angle, or the rotation alone."""


def check_bins(bins: int) -> int:
    """``bins`` as an int when it is 0 (no facing bins) or at least 3; else a ``ValueError``."""
    if int(bins) in (1, 2) or int(bins) < 0:
        raise ValueError(f"NetConfig.facing_bins must be 0 (none) or at least 3, got {bins}")
    return int(bins)


# ---- the bins and the loss ---------------------------------------------------------------------------


def bin_centres(bins: int) -> torch.Tensor:
    """Centres (degrees) of ``bins`` equal bins of the facing angle over [-180, 180) (180 is -180): bin ``k``
    covers ``[-180 + k w, -180 + (k + 1) w)`` with ``w = 360 / bins`` (notebook 06)."""
    if int(bins) < 3:
        raise ValueError(f"facing bins: need at least 3, got {bins}")
    w = 360.0 / int(bins)
    return -180.0 + w * (torch.arange(int(bins), dtype=torch.float32) + 0.5)


def soft_labels(angle_deg: torch.Tensor, bins: int, sigma_bins: float = 1.0) -> torch.Tensor:
    """Soft class labels of facing angles ``(...,)`` -> ``(..., bins)``: a Gaussian of the circular distance to
    each bin centre (``sigma_bins`` bins wide), normalised to sum to 1 (notebook 06).

    Neighbouring bins share the label, so a prediction one bin off costs less than one half a turn off, and
    the probabilities around the peak locate the angle within a bin (:func:`angles_from_logits`).
    """
    if not sigma_bins > 0:
        raise ValueError(f"sigma_bins must be positive, got {sigma_bins}")
    centres = bin_centres(bins).to(angle_deg.device)
    # (..., bins) in [-180, 180)
    d = torch.remainder(angle_deg.unsqueeze(-1) - centres + 180.0, 360.0) - 180.0
    logits = -0.5 * (d / (sigma_bins * 360.0 / bins)) ** 2
    return torch.softmax(logits, dim=-1)


def facing_loss(logits: torch.Tensor, target_deg: torch.Tensor, weight: torch.Tensor | None = None,
                sigma_bins: float = 1.0) -> torch.Tensor:
    """``L_facing``: cross-entropy of the facing-angle bins against soft labels, at the cells with a target.

    ``logits`` ``(B, bins, h, w)``; ``target_deg`` ``(B, h, w)`` in degrees, NaN where there is no target
    (``targets.build_targets``' ``facing``: the cells owned by a camera, laptop or mug); ``weight``
    ``(B, 1, h, w)``: a weighted mean over those cells (the object balance), a plain mean when ``None``. With no
    target cell the loss is 0 (still connected to the graph). Introduced in notebook 06.
    """
    if not isinstance(logits, torch.Tensor) or logits.ndim != 4:
        got = tuple(logits.shape) if isinstance(logits, torch.Tensor) else type(logits).__name__
        raise ValueError(f"facing logits: expected a tensor (B, C, h, w), got {got}")
    if target_deg.shape != (logits.shape[0], *logits.shape[2:]):
        raise ValueError(f"facing_loss: target must be (B, h, w) = {(logits.shape[0], *logits.shape[2:])}, "
                         f"got {tuple(target_deg.shape)}")
    valid = torch.isfinite(target_deg)  # (B, h, w)
    if weight is None:
        w = valid.to(logits.dtype)
    else:
        if weight.shape != (logits.shape[0], 1, *logits.shape[2:]):
            raise ValueError(f"facing_loss: weight must be (B, 1, h, w), got {tuple(weight.shape)}")
        w = torch.where(valid, weight[:, 0].to(logits.dtype), torch.zeros((), dtype=logits.dtype,
                                                                           device=logits.device))
    if not bool(valid.any()):
        return logits.sum() * 0.0
    labels = soft_labels(torch.nan_to_num(target_deg[valid]), logits.shape[1], sigma_bins)  # (n, bins)
    logp = torch.log_softmax(logits.permute(0, 2, 3, 1)[valid].float(), dim=-1)  # (n, bins)
    ce = -(labels * logp).sum(-1)  # (n,)
    wv = w[valid]
    return (ce * wv).sum() / wv.sum().clamp(min=1e-12)


def object_angles(scene: dict) -> np.ndarray:
    """Each object's facing angle in degrees ``(N,)`` (``geometry.facing_angle_deg``), NaN unless it is a
    camera, laptop or mug (``geometry.FACING_CLASS_IDS``) (notebook 06)."""
    T = np.asarray(scene["T_cam_obj"], dtype=np.float64)
    cls = np.asarray(scene["class_ids"], dtype=np.int64)
    out = np.full(len(cls), np.nan, dtype=np.float32)
    for k in range(len(cls)):
        if int(cls[k]) in geometry.FACING_CLASS_IDS:
            try:
                out[k] = geometry.facing_angle_deg(T[k, :3, :3], T[k, :3, 3])
            except ValueError:  # seen straight from above: no way it faces
                pass
    return out


# ---- decoding ----------------------------------------------------------------------------------------


def angles_from_logits(logits) -> tuple[np.ndarray, np.ndarray]:
    """Facing angle (degrees) and its confidence from facing-bin logits ``(K, bins)`` (notebook 08).

    The most likely bin, refined within it by a parabola through the log-probabilities of that bin and its
    two neighbours (exact for the Gaussian :func:`soft_labels`, whose logarithm is a parabola). Returns
    ``(angles (K,) in (-180, 180], confidence (K,))``, the confidence being the probability of the three bins.
    """
    x = logits.detach().cpu().double().numpy() if isinstance(logits, torch.Tensor) else np.asarray(logits, np.float64)
    if x.ndim != 2 or x.shape[1] < 3:
        raise ValueError(f"angles_from_logits: expected (K, bins) with bins >= 3, got {tuple(x.shape)}")
    if x.shape[0] == 0:
        return np.zeros(0), np.zeros(0)
    K, bins = x.shape
    x = x - x.max(axis=1, keepdims=True)
    logp = x - np.log(np.exp(x).sum(axis=1, keepdims=True))  # log-softmax (K, bins)
    k = logp.argmax(axis=1)  # (K,)
    rows = np.arange(K)
    lm, l0, lp = logp[rows, (k - 1) % bins], logp[rows, k], logp[rows, (k + 1) % bins]
    curv = lm - 2 * l0 + lp  # <= 0 at a maximum
    offset = np.where(curv < -1e-9, 0.5 * (lm - lp) / np.minimum(curv, -1e-9), 0.0)
    centres = bin_centres(bins).numpy().astype(np.float64)
    ang = centres[k] + np.clip(offset, -1.0, 1.0) * (360.0 / bins)
    ang = np.remainder(ang + 180.0, 360.0) - 180.0
    ang = np.where(ang <= -180.0, ang + 360.0, ang)
    return ang, np.exp(lm) + np.exp(l0) + np.exp(lp)


def combine_angles(bins_deg, confidence, regressed_deg, min_confidence: float = 0.5,
                   agree_deg: float = 45.0) -> tuple[np.ndarray, np.ndarray]:
    """One facing angle from the facing bins and from the regressed rotation (degrees, ``(K,)`` each) (notebook 08).

    Where the two agree within ``agree_deg`` their circular mean (two estimates with partly independent errors);
    otherwise the bins' angle where they are confident (``confidence >= min_confidence``), else nothing to change.
    Returns ``(angles (K,) in (-180, 180], use (K,) bool)``; ``angles`` is NaN where ``use`` is False. NaN
    inputs count as unknown (a NaN regressed angle leaves the bins' rule).
    """
    a_bin = np.asarray(bins_deg, dtype=np.float64).reshape(-1)
    conf = np.asarray(confidence, dtype=np.float64).reshape(-1)
    a_reg = np.asarray(regressed_deg, dtype=np.float64).reshape(-1)
    if not (len(a_bin) == len(conf) == len(a_reg)):
        raise ValueError(f"combine_angles: lengths differ ({len(a_bin)}, {len(conf)}, {len(a_reg)})")
    diff = (a_reg - a_bin + 180.0) % 360.0 - 180.0
    agree = np.isfinite(diff) & (np.abs(diff) <= float(agree_deg))
    confident = np.isfinite(a_bin) & (conf >= float(min_confidence))
    out = np.where(agree, a_bin + 0.5 * np.nan_to_num(diff), np.where(confident, a_bin, np.nan))
    out = (out + 180.0) % 360.0 - 180.0
    out = np.where(out <= -180.0, out + 360.0, out)  # in (-180, 180], as geometry.facing_angle_deg
    return out, agree | confident


def turn_rotations(R: np.ndarray, t: np.ndarray, class_ids, bins_deg, confidence,
                   min_confidence: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """The rotations of the cameras, laptops and mugs turned to the combined facing angle (notebook 08).

    ``R`` (K, 3, 3), ``t`` (K, 3) metres, ``class_ids`` (K,), the bins' angles and confidences (K,) from
    :func:`angles_from_logits`. Returns ``(R (K, 3, 3), turned (K,) bool)``: a new array, turned about each
    object's own up axis (``geometry.with_facing_angle``) where :func:`combine_angles` gives an angle and the
    regressed rotation has one (an object seen along its up axis has none).
    """
    R = np.array(R, copy=True)
    cls = np.asarray(class_ids)
    turned = np.zeros(len(R), dtype=bool)
    ids = np.flatnonzero(np.isin(cls, geometry.FACING_CLASS_IDS))
    own = np.full(len(R), np.nan)  # the regressed rotation's facing angle; NaN: seen along its up axis
    own[ids] = geometry.facing_angles_deg(R[ids], t[ids], undefined="nan")
    target, use = combine_angles(bins_deg, confidence, own, min_confidence)
    turned[ids] = use[ids] & np.isfinite(own[ids])
    idx = np.flatnonzero(turned)
    R[idx] = geometry.with_facing_angle(R[idx], t[idx], target[idx])
    return R, turned
