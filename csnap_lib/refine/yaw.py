"""CenterSnap-R's yaw search: the ICP started from the object turned round its up axis as well (notebook ``10``).

:func:`yaw_search` is step 7 of the package docstring (:mod:`csnap_lib.refine`), for the classes in
:data:`YAW_SEARCH_CLASS_IDS` (camera, laptop, mug: no symmetry about the up axis). It scores the model turned
in equal steps against the depth, refines the best turns with :func:`~csnap_lib.refine.icp.refine_pose` and
keeps the result that explains the depth best.

Paper vs. code: neither the paper nor the official code has this step; it is the course's addition (the
course network learns the up axis of every class long before the yaw of the asymmetric ones).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .. import geometry
from .depth import _depth_image, _DepthImage, _observed_points
from .icp import (
    _COST_SAMPLE,
    ICP_ITERATIONS,
    RefineResult,
    _fit_pose,
    _huber,
    _Model,
    _model,
    _pose_terms,
    _refine_result,
    _resume_fit,
)

# the classes without a symmetry about the up axis: camera, laptop, mug
YAW_SEARCH_CLASS_IDS = tuple(c for c in range(1, len(geometry.CLASS_NAMES))
                             if c not in geometry.SYMMETRIC_CLASS_IDS)
# the classes whose turns sit at the refined translation (yaw_search's turn_from="refined"): the laptops
# (docs/experiments.md, "Laptops turned at the refined translation")
TURN_FROM_REFINED_CLASS_IDS = (geometry.CLASS_NAMES.index("laptop"),)
TURN_FROM = ("predicted", "refined")


@dataclass(frozen=True, eq=False)
class _TurnScorer:
    """What scoring a turned pose needs: the model, a fixed sample of the observed points around every turn,
    the depth for the free-space term and the thresholds."""

    model: _Model  # the canonical cloud, its scale, normals and tree
    Qc: np.ndarray  # (n, 3) observed points (camera frame), a fixed sample
    Nc: np.ndarray  # (n, 3) their normals
    image: _DepthImage  # the depth (m), its K and its nearest surfaces, for the free-space term
    max_corr_dist: float
    huber: float
    free_space_weight: float


def _check_yaw_args(n_hypotheses, candidates, margin, free_space_weight, turn_from="predicted") -> None:
    if turn_from not in TURN_FROM:
        raise ValueError(f"yaw_search: turn_from must be one of {TURN_FROM}, got {turn_from!r}")
    if int(n_hypotheses) < 1 or int(candidates) < 0:
        raise ValueError(f"yaw_search: n_hypotheses must be >= 1 and candidates >= 0, got {n_hypotheses}, "
                         f"{candidates}")
    if not (np.isfinite(margin) and margin > 0) or not (np.isfinite(free_space_weight) and free_space_weight >= 0):
        raise ValueError(f"yaw_search: margin must be > 0 and free_space_weight >= 0, got {margin}, "
                         f"{free_space_weight}")


def _turn_scorer(model: _Model, base: RefineResult, image: _DepthImage, exclude_mask, free_space_weight,
                 kwargs) -> _TurnScorer | None:
    """The :class:`_TurnScorer` of ``model`` around the refined pose ``base``: the observed points in the box
    widened to hold every turn (``kwargs`` are :func:`refine_pose`'s), or None with fewer than 20 of them."""
    valid = image.has_depth
    if exclude_mask is not None:
        valid = valid & ~np.asarray(exclude_mask, dtype=bool)
    max_corr_dist = float(kwargs.get("max_corr_dist", 0.02))
    huber = float(kwargs.get("huber", 0.005))
    observed = _observed_points(model.P, base.R, base.t, model.s, image.d, image.K, valid,
                                float(kwargs.get("crop_margin", 1.2)), max_corr_dist, any_yaw=True)
    if observed is None or len(observed[0]) < 20:
        return None
    Q, N = observed[:2]
    stride = max(1, len(Q) // _COST_SAMPLE)  # the same sample size as the ICP's pose score
    return _TurnScorer(model, Q[::stride], N[::stride], image, max_corr_dist, huber, free_space_weight)


def _within_reach(sc: _TurnScorer, R_in: np.ndarray, t_in: np.ndarray) -> _TurnScorer:
    """``sc`` keeping only the observed points (``Qc``, ``Nc``) that some turn of the model about ``R_in``'s up
    axis at ``t_in`` can explain: none farther from that axis than the model reaches plus ``max_corr_dist``, nor
    beyond its height range by that much. Why: :func:`yaw_search` scores every pose, the fitted ones too, on the
    points some turn explains alone, so the others need no k-d tree query and the scores stay the same."""
    local = (sc.Qc - t_in) @ R_in  # (n, 3) object frame of the unturned pose; a turn keeps y and the radius
    sP = sc.model.sP
    reach = sc.max_corr_dist + 1e-9  # a little beyond it: no point that rounding might bring within it is lost
    radius = np.hypot(local[:, 0], local[:, 2])
    keep = ((radius <= np.hypot(sP[:, 0], sP[:, 2]).max() + reach)
            & (local[:, 1] >= sP[:, 1].min() - reach) & (local[:, 1] <= sP[:, 1].max() + reach))
    return dataclasses.replace(sc, Qc=sc.Qc[keep], Nc=sc.Nc[keep])


def _turn_terms(sc: _TurnScorer, Rs, ts):
    """The per-observed-point residuals (T, n) and the free-space terms (T,) of T poses (:func:`_pose_terms`)."""
    return _pose_terms(sc.model, Rs, ts, sc.Qc, sc.Nc, sc.max_corr_dist, sc.huber, depth=sc.image, K=sc.image.K,
                       free_space_weight=sc.free_space_weight)


def _turn_score(each: np.ndarray, free: float, informative: np.ndarray) -> float:
    """A pose's score from its :func:`_turn_terms` (``each`` (n,), ``free``): the mean residual of the
    ``informative`` observed points plus the free-space term."""
    return float(each[informative].mean()) + free


def yaw_search(points_canon, R, t, s, depth, K, *, n_hypotheses: int = 24, candidates: int = 5,
               margin: float = 0.9, free_space_weight: float = 4.0, exclude_mask=None,
               screen_iterations: int | None = 3, turn_from: str = "predicted", **kwargs) -> RefineResult:
    """:func:`refine_pose`, and the same ICP started from the object turned about its own up axis (notebook 10).

    ICP is local: it cannot turn round a camera, laptop or mug that the network placed facing the wrong way
    (the course network learns the up axis of every class long before the yaw of the asymmetric ones). This
    step, the course's addition to CenterSnap-R, first refines the pose as predicted, then scores the model
    turned about its canonical y axis by ``360 / n_hypotheses`` degree steps against the depth around it
    (:func:`_pose_terms` on a set of observed points that covers every turn, plus ``free_space_weight`` times
    the share of model points that float in front of the observed surface), refines the ``candidates``
    best-scoring turns with :func:`refine_pose` as well, and keeps the refined pose that scores best, a turned
    one only when its score is below ``margin`` times the unturned one's. With ``screen_iterations`` each
    candidate first gets that many ICP updates without the ICP's scores. The turn score of each candidate's
    last pose ranks them; only the best runs the rest of its updates, and its run is then scored (``None``:
    every candidate runs them all). Why: the ranking after a few updates is the final one nearly always, and
    the other candidates' updates and scores cost most of the search's time (docs/experiments.md, "Screened
    yaw candidates" and "Refinement: fewer scores, the shape fit by hand"). ``turn_from`` says where the
    turns sit: ``"predicted"`` (default) turns the predicted pose, ``"refined"`` the predicted rotation at the
    refined pose's translation. Why: the ICP may tilt a pose that faces the wrong way, so the turned rotation
    is always the predicted one; but a laptop's predicted centre is often a few centimetres off, and its turns
    then score unfairly (:func:`refine_detections` picks the start by class; docs/experiments.md, "Laptops
    turned at the refined translation"). ``kwargs`` go to :func:`refine_pose`
    (``max_rotation_deg`` then caps the ICP's turn away from each start). Only the observed points that some
    turn explains enter the comparison (the table and neighbours inside the widened box would dilute it).
    The ``margin`` below 1 keeps the true pose of a mug, whose turns explain a small image almost equally well,
    from being turned away. Takes the inputs of :func:`refine_pose` and returns the :class:`RefineResult` of
    the chosen start. The defaults were chosen on the validation split (see
    docs/experiments.md, "Yaw search" and "Rotation read up first; five yaw candidates").
    """
    _check_yaw_args(n_hypotheses, candidates, margin, free_space_weight, turn_from)
    image = _depth_image(depth, K, "yaw_search")  # checked once for every fit below
    base_fit = _fit_pose(points_canon, R, t, s, image, image.K, exclude_mask=exclude_mask, **kwargs)
    base = _refine_result(base_fit)
    if int(n_hypotheses) == 1 or int(candidates) == 0:
        return base
    P = np.asarray(points_canon, dtype=np.float64)
    model = base_fit.pb.model if base_fit.pb is not None else _model(P, float(s))
    scorer = _turn_scorer(model, base, image, exclude_mask, free_space_weight, kwargs)
    if scorer is None:
        return base

    angles = 2.0 * np.pi * np.arange(int(n_hypotheses)) / int(n_hypotheses)
    # the turns start from the predicted rotation, not the refined one: the ICP may have tilted that to fit the
    # wrong orientation; the translation is the predicted one or, with turn_from="refined", the refined one
    R_in = geometry.svd_plus(np.asarray(R, dtype=np.float64))
    t_in = np.asarray(t if turn_from == "predicted" else base.t, dtype=np.float64).reshape(3)
    turned = np.stack([R_in @ geometry.rot_y(a) for a in angles])  # (T, 3, 3)
    scorer = _within_reach(scorer, R_in, t_in)
    each, free = _turn_terms(scorer, turned, np.broadcast_to(t_in, (len(turned), 3)))  # (T, n), (T,)
    # only the observed points that some turn explains tell the turns apart (the table and the neighbours
    # inside the widened box are unexplained by all of them and would only dilute the comparison)
    truncated = float(_huber(np.array(scorer.max_corr_dist), scorer.huber))
    informative = np.any(each < truncated, axis=0)
    if informative.sum() < 20:
        return base

    order = np.argsort([_turn_score(e, f, informative) for e, f in zip(each, free, strict=True)], kind="stable")
    picks = [int(k) for k in order if k != 0][:int(candidates)]
    iterations = int(kwargs.pop("iterations", ICP_ITERATIONS))
    short = min(iterations, int(screen_iterations)) if screen_iterations is not None else iterations
    screened = short < iterations  # the screened turns' poses are not scored: they are ranked by their last iterate
    fits = [_fit_pose(P, turned[k], t_in, s, image, image.K, exclude_mask=exclude_mask, model=model, iterations=short,
                      score=not screened, **kwargs) for k in picks]  # the turns' ICP, statistics for the chosen one
    if screened and fits:  # the best screened turn alone runs the remaining updates (and scores its run)
        each, free = _turn_terms(scorer, [f.R for f in fits], [f.t for f in fits])
        lead = int(np.argmin([_turn_score(e, f, informative) for e, f in zip(each, free, strict=True)]))
        picks, fits = [picks[lead]], [_resume_fit(fits[lead], iterations - short)]
    each, free = _turn_terms(scorer, [base.R] + [f.R for f in fits], [base.t] + [f.t for f in fits])
    best_score = unturned = _turn_score(each[0], free[0], informative)
    best = None
    for i in range(len(picks)):
        sc = _turn_score(each[i + 1], free[i + 1], informative)
        if sc < best_score:
            best_score, best = sc, i
    if best is not None and best_score < margin * unturned:
        return dataclasses.replace(_refine_result(fits[best]), rmse_before=base.rmse_before, accepted=True,
                                   yaw_turn_deg=float(np.degrees(angles[picks[best]])))
    return base
