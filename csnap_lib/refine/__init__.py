"""CenterSnap-R: point-to-plane ICP refinement of a detection's pose against the depth image (notebook ``10``).

The paper (Sec. IV, "CenterSnap-R") refines the regressed pose with "a standard point-to-plane iterative
pose refinement between the projected canonical pointclouds in the 3D space and the depth-map". The official
code does not contain it, so this package is the course's own version, kept short and explicit:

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
   against the depth; the best turns get a few ICP updates each, the best of them the rest, and the
   best-explaining result is kept. A laptop's turns sit at the refined translation, the others' at the
   predicted one.

Model normals, needed to reject pairs whose surfaces disagree (an object's side against the table top), come
from a local plane fit of the canonical cloud.

The package: :mod:`.depth` (the depth image checked, lifted to 3D, its normals, the model's box in it),
:mod:`.icp` (:func:`refine_pose`, steps 1 to 6, and :class:`RefineResult`), :mod:`.yaw` (:func:`yaw_search`,
step 7), :mod:`.shape_fit` (:func:`fit_shape` / :func:`fit_shapes`, the course's fit of the shape code and scale
to the depth at the refined pose) and, here, :func:`refine_detections`, which runs them on every detection of
an image. Every public name is importable from ``csnap_lib.refine``.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol

import numpy as np
import torch

from .. import geometry
from .depth import (
    _backproject_image,
    _box_of,
    _box_pixel_rect,
    _check_depth_k,
    _depth_image,
    _inside_box,
    estimate_normals,
)
from .icp import RefineResult, refine_pose
from .icp import _exp_so3 as _exp_so3  # re-exported: the tests use refine._exp_so3
from .shape_fit import ShapeFitResult, fit_shape, fit_shapes
from .yaw import TURN_FROM_REFINED_CLASS_IDS, YAW_SEARCH_CLASS_IDS, yaw_search

__all__ = ["TURN_FROM_REFINED_CLASS_IDS", "YAW_SEARCH_CLASS_IDS", "PosedDetection", "RefineResult", "ShapeFitResult",
           "estimate_normals", "fit_shape", "fit_shapes", "refine_detections", "refine_pose", "yaw_search"]


class PosedDetection(Protocol):
    """A detection as :func:`refine_detections` takes it: an object with these attributes (an
    ``inference.Detection``, say) or a dict with these keys; ``code`` (L,) too for the shape fit."""

    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    s: float  # metric scale (bounding-box diagonal, m)
    points_canon: np.ndarray  # (P, 3) reconstructed canonical cloud


# ---------------------------------------------------------------------------------------- many objects
def _get(det: Any, key: str):
    """A detection's field ``key`` (a dict's key or an object's attribute); a ValueError naming it if absent."""
    if isinstance(det, Mapping):
        if key not in det:
            raise ValueError(f"refine_detections: a detection dict lacks key {key!r} (needs R, t, s, points_canon; code for the shape fit)")
        return det[key]
    if not hasattr(det, key):
        raise ValueError(f"refine_detections: a detection lacks attribute {key!r} (needs R, t, s, points_canon; code for the shape fit)")
    return getattr(det, key)


def _pose_of(det: Any) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """A detection's ``(R (3, 3), t (3,), s, points_canon (P, 3))`` as the ICP takes them: a rotation that is not
    orthonormal projected with ``geometry.svd_plus``, the cloud scaled back by ``extras["decoded_diagonal"]``."""
    R = np.asarray(_get(det, "R"), dtype=np.float64)
    if R.shape == (3, 3) and np.all(np.isfinite(R)) and not geometry.is_rotation(R, atol=1e-4):
        R = geometry.svd_plus(R)
    P = np.asarray(_get(det, "points_canon"), dtype=np.float64)
    if P.ndim != 2 or P.shape[1:] != (3,) or len(P) < 3:
        raise ValueError(f"refine_detections: points_canon must be (P, 3) with P >= 3, got {P.shape}")
    extras = det.get("extras", {}) if isinstance(det, Mapping) else getattr(det, "extras", {})
    P = P * float((extras or {}).get("decoded_diagonal", 1.0))  # the ICP fits the cloud as decoded
    return R, np.asarray(_get(det, "t"), dtype=np.float64).reshape(-1), float(_get(det, "s")), P


def _box_masks(poses, d: np.ndarray, Kc: np.ndarray) -> list[np.ndarray]:
    """Per pose ``(R, t, s, P)`` the (H, W) bool mask of the pixels with depth whose 3D point lies inside the
    posed model's box. Only the pixel rectangle that the box covers (:func:`_box_pixel_rect`) can hold one."""
    cloud = _backproject_image(d, Kc)  # (H, W, 3)
    inside = []
    for R, t, s, P in poses:
        centre, half = _box_of(P, s, 1.0)
        v0, v1, u0, u1 = _box_pixel_rect(R, t, centre, half, Kc, d.shape)
        mask = np.zeros(d.shape, dtype=bool)
        if v1 > v0 and u1 > u0:
            mask[v0:v1, u0:u1] = _inside_box(cloud[v0:v1, u0:u1], R, t, centre, half) & (d[v0:v1, u0:u1] > 0)
        inside.append(mask)
    return inside


def _exclusion_mask(i: int, inside: list[np.ndarray], user_mask, shape) -> np.ndarray | None:
    """The (H, W) pixels detection ``i`` ignores: ``user_mask`` (or none), and the pixels inside another
    detection's box (``inside``, from :func:`_box_masks`; empty: none) but not inside its own."""
    mask = None if user_mask is None else np.asarray(user_mask, dtype=bool).copy()
    if inside:
        others = np.zeros(shape, dtype=bool)
        for j, m in enumerate(inside):
            if j != i:
                others |= m
        others &= ~inside[i]
        mask = others if mask is None else (mask | others)
    return mask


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


def _fit_one(job: tuple):
    """One detection's pose fit: ``job = (fit, P, R, t, s, depth, K, exclude_mask, kwargs)`` -> its result."""
    fit, P, R, t, s, d, K, mask, kwargs = job
    return fit(P, R, t, s, d, K, exclude_mask=mask, **kwargs)


def _thread_count(threads: int | None, n_jobs: int, kwargs: Mapping) -> int:
    """How many threads fit the poses: ``threads`` (None: torch's thread count), at most one per detection, and
    1 when a ``history`` list is to be filled in order."""
    threads = torch.get_num_threads() if threads is None else int(threads)
    if threads < 1:
        raise ValueError(f"refine_detections: threads must be at least 1, got {threads}")
    return 1 if "history" in kwargs else max(1, min(threads, n_jobs))


def refine_detections(detections: Sequence[PosedDetection | Mapping[str, Any]], depth, K, *,
                      exclude_others: bool = True, return_results: bool = False,
                      yaw_search_classes: Sequence[int] = YAW_SEARCH_CLASS_IDS,
                      turn_from_refined_classes: Sequence[int] = TURN_FROM_REFINED_CLASS_IDS,
                      shape_decoder=None, shape_kwargs: Mapping | None = None, threads: int | None = 1,
                      **kwargs):
    """Refine every detection with :func:`refine_pose`; returns refined copies (notebook 10).

    Each detection is a dict or an object with ``R``, ``t``, ``s`` and ``points_canon``; a dict copy also
    gets the :class:`RefineResult` under ``"refine"``; a dataclass is copied with ``dataclasses.replace``.
    A rotation that is not orthonormal (a raw network output) is first projected with
    ``geometry.svd_plus``. With ``exclude_others`` the pixels whose 3D point lies inside another
    detection's predicted box but outside this one's are ignored, so that a neighbour's surface inside
    the enlarged crop does not pull the pose; points inside both boxes are kept (they may well be ours).
    A detection whose ``class_id`` is in ``yaw_search_classes`` (default camera, laptop, mug) is refined with
    :func:`yaw_search`, any other with :func:`refine_pose`; pass ``yaw_search_classes=()`` for plain ICP. The
    searched classes in ``turn_from_refined_classes`` (default: laptop) get ``yaw_search(turn_from="refined")``.
    With a ``shape_decoder`` (the shape auto-encoder) each detection's shape code and scale are then fitted to
    the depth at the refined pose with :func:`fit_shape` (``shape_kwargs`` go to it; a detection needs a
    ``code``); an accepted fit replaces ``code``, ``points_canon`` and ``s`` (and a Detection's ``size``,
    ``points_cam``, ``box_cam``), and the :class:`ShapeFitResult` is kept under ``"shape_fit"`` (a dict) or
    ``extras["shape_fit"]`` (a Detection). ``kwargs`` go to :func:`refine_pose`. With ``return_results`` returns
    ``(copies, results)``. A detection whose ``extras`` hold ``decoded_diagonal`` (``Predictor(unit_diagonal=True)``
    scaled its decoded cloud to unit diagonal) has its pose fitted with the cloud as decoded, scaled back by
    that diagonal: the decoded faces sit about right and only the extreme corners are thin, so the cloud scaled
    to the corners has its faces about 3 % too far out (see docs/experiments.md, "ICP with the cloud as
    decoded"). The detections' poses are fitted one after another; with ``threads`` > 1 (None: torch's thread
    count) in a pool of that many threads (at most one per detection; one when ``history`` is given), with the
    same results (each fit reads its own detection only). Why one by default: a fit is mostly small numpy
    calls that hold the interpreter's lock, so two threads were slower on one 2-core CPU and a little faster on
    another (docs/experiments.md, "The poses of an image fitted in threads" and "Refinement: one thread, scores
    batched").
    """
    d, Kc = _check_depth_k(depth, K, "refine_detections")
    poses = [_pose_of(det) for det in detections]
    inside = _box_masks(poses, d, Kc) if exclude_others and len(detections) > 1 else []
    user_mask = kwargs.pop("exclude_mask", None)
    searched = {int(c) for c in yaw_search_classes}
    from_refined = {int(c) for c in turn_from_refined_classes}
    refined_start = {**kwargs, "turn_from": "refined"}  # yaw_search's arguments for those classes
    d_icp = _depth_image(d.astype(np.float32), Kc, "refine_detections")  # the ICP's depth, checked once
    jobs, masks = [], []
    for i, (det, (R, t, s, P)) in enumerate(zip(detections, poses, strict=True)):
        mask = _exclusion_mask(i, inside, user_mask, d.shape)
        cid = det.get("class_id") if isinstance(det, Mapping) else getattr(det, "class_id", None)
        fit = yaw_search if cid is not None and int(cid) in searched else refine_pose
        args = refined_start if fit is yaw_search and int(cid) in from_refined else kwargs
        jobs.append((fit, P, R, t, s, d_icp, Kc, mask, args))
        masks.append(mask)
    workers = _thread_count(threads, len(jobs), kwargs)
    if workers > 1:  # the k-d tree queries release the interpreter's lock (the small numpy calls do not)
        with ThreadPoolExecutor(workers) as pool:
            results = list(pool.map(_fit_one, jobs))
    else:
        results = [_fit_one(job) for job in jobs]
    shapes = [None] * len(detections)
    if shape_decoder is not None and len(detections):
        codes = np.stack([np.asarray(_get(det, "code"), dtype=np.float32).reshape(-1) for det in detections])
        shapes = fit_shapes(shape_decoder, codes, [(r.R, r.t, p[2]) for r, p in zip(results, poses, strict=True)],
                            d, Kc, exclude_masks=masks, **dict(shape_kwargs or {}))
    out = [_with_pose(det, r.R, r.t, r, sh) for det, r, sh in zip(detections, results, shapes, strict=True)]
    return (out, results) if return_results else out
