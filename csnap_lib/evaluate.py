"""Evaluation on held-out data: ``python -m csnap_lib.evaluate --preset course --split test --json PATH``.

Two *sections* (``--only NAME ...``, default: both) each measure one trained model: ``autoencoder``
(notebook ``04``: Chamfer distance of the reconstructions) and ``centersnap`` (notebooks ``09`` and ``10``:
the NOCS mAP, Chamfer distances and timings of the network, direct and refined). The results go into one
JSON file; an existing file at ``PATH`` is read and updated, so the sections can run one at a time; the file
is replaced atomically.

The matching of detections to the ground truth lives here too (:func:`match_detections`), with the quick
check of a training run (:func:`quick_evaluation`, notebook ``07``) and the causes of each error
(:func:`failure_causes`, notebook ``08``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from tqdm.auto import tqdm

from . import dataset, geometry, metrics, refine, shapes, weights
from .cli import output_dir_problem, output_file_problem, positive_int, run_cli
from .config import PRESET_NAMES, SPLITS, Config, preset
from .geometry import CLASS_NAMES, canonical_to_camera
from .inference import SCORE_MODES, Predictor
from .losses import chamfer_distance
from .models.autoencoder import reconstruct
from .paths import REPO_ROOT, data_root, ensure_dir
from .quantize import PRECISIONS
from .targets import min_pixels_at
from .utils import atomic_write
from .viz.metrics_plots import plot_ap_curves


def per_category_means(values, class_ids) -> dict:
    """``{category name: mean of values}`` over the categories present in ``class_ids``."""
    values, class_ids = np.asarray(values, dtype=np.float64), np.asarray(class_ids)
    return {CLASS_NAMES[int(c)]: float(values[class_ids == c].mean()) for c in np.unique(class_ids)}


# ---- shape auto-encoder ---------------------------------------------------------------------------


def _loss_chamfer(a: np.ndarray, b: np.ndarray, batch: int = 32) -> np.ndarray:
    """Chamfer distance of each pair of two stacks of clouds ``(M, N, 3)`` and ``(M, K, 3)`` -> ``(M,)`` float64.

    The auto-encoder's training loss itself (``losses.chamfer_distance``, float32), in batches: notebook 04
    scores the auto-encoder on what it was trained on. The network's clouds use ``metrics.chamfer_per_category``.
    """
    out = []
    with torch.no_grad():
        for s in range(0, len(a), batch):
            out.append(chamfer_distance(torch.as_tensor(a[s:s + batch]), torch.as_tensor(b[s:s + batch]),
                                        reduction="none").numpy())
    return np.concatenate(out).astype(np.float64)


def sampling_floor(bank, n_points: int, seed: int = 0) -> np.ndarray:
    """Chamfer distance a *perfect* reconstruction scores, per shape of ``bank``: ``(M,)`` (notebook 04).

    For each instance an independent uniform, area-weighted sample of ``n_points`` points of its true
    surface (``shapes.sample_surface`` with its own random stream) is compared with the bank's 2048-point
    ground truth. It is not zero because two random samples of one surface do not coincide.
    """
    samples = np.empty((len(bank), n_points, 3), dtype=np.float32)
    for i, sid in enumerate(bank.shape_ids):
        class_id, s = shapes.parse_shape_id(int(sid))
        rng = np.random.default_rng([int(sid), int(seed), 4])
        samples[i] = shapes.sample_surface(shapes.make_shape(class_id, s).mesh, n_points, rng)
    return _loss_chamfer(samples, bank.points)


def reconstruction_chamfer(model, bank, n_in: int) -> np.ndarray:
    """Chamfer distance of the auto-encoder's reconstructions to the ground truth, per shape ``(M,)``.

    The encoder sees each instance's first ``n_in`` ground-truth points (as :func:`train.latent_codes`);
    the decoded points are compared with all 2048.
    """
    recon = reconstruct(model, bank.points[:, :n_in])  # (M, n_out, 3)
    return _loss_chamfer(recon, bank.points)


def _require_weights(cfg: Config, kinds=weights.KINDS) -> None:
    """A one-line :class:`cli.UserError` when a weight file is missing: evaluation never trains."""
    weights.require(cfg, kinds, note="evaluation does not train: ")


def evaluate_autoencoder(cfg: Config, split: str = "test", progress: bool = True) -> dict:
    """Chamfer distance of the auto-encoder on a split's (novel) instances, and the sampling floor (notebook 04).

    Returns ``chamfer_mean`` (mean over the categories of the per-category means), ``chamfer_per_category``,
    the same for the floor (:func:`sampling_floor` at the decoder's point count), their ratios and counts.
    """
    _require_weights(cfg, ("ae",))
    bank = shapes.shape_bank(split, cfg.instances_per_category(split))
    model = weights.load(cfg, "ae")[0]
    cd = reconstruction_chamfer(model, bank, cfg.ae.n_in_points)
    floor = sampling_floor(bank, cfg.ae.n_out_points)
    cd_cat = per_category_means(cd, bank.class_ids)
    floor_cat = per_category_means(floor, bank.class_ids)
    ratio_cat = {k: cd_cat[k] / floor_cat[k] for k in cd_cat}
    return {
        "split": split,
        "n_shapes": int(len(bank)),
        "n_out_points": int(cfg.ae.n_out_points),
        "chamfer_mean": float(np.mean(list(cd_cat.values()))),
        "chamfer_per_category": cd_cat,
        "floor_mean": float(np.mean(list(floor_cat.values()))),
        "floor_per_category": floor_cat,
        "ratio_mean": float(np.mean(list(cd_cat.values())) / np.mean(list(floor_cat.values()))),
        "ratio_per_category": ratio_cat,
    }


# ---- CenterSnap network: NOCS mAP, Chamfer, CenterSnap-R -----------------------------------------------
# Paper Sec. IV, Tables I-II and Fig. 6 (notebook 09). Every test scene is predicted once; the detections
# are evaluated as they come out of the network ("direct") and after the ICP refinement ("refined"), with
# the NOCS / object-deformnet mAP (3D IoU in the published "nocs" mode, and again in the "exact" mode), and
# the reconstructed shapes are compared with the true surfaces (Chamfer distance).

def nocs_result(scene: dict, detections, min_visible_pixels: int = 0) -> dict:
    """The NOCS result dict of one image: ground truth (category objects with at least
    ``min_visible_pixels`` visible pixels) and predictions (``inference.Detection`` records) (notebook 09).

    ``gt_RTs``/``pred_RTs`` are 4x4 with the metric scale folded into the rotation block; ``gt_scales`` are the
    canonical box extents (unit diagonal), ``pred_scales`` the NOCS box ``2 max |p|`` of the decoded points.
    """
    keep = [i for i, c in enumerate(scene["class_ids"]) if c > 0 and scene["visible_pixels"][i] >= min_visible_pixels]
    T = scene["T_cam_obj"]
    return {
        "gt_class_ids": np.array([int(scene["class_ids"][i]) for i in keep], dtype=np.int64),
        "gt_RTs": np.array([geometry.sim3(T[i][:3, :3], T[i][:3, 3], scene["scales"][i]) for i in keep]).reshape(-1, 4, 4),
        "gt_scales": np.array([scene["sizes"][i] for i in keep]).reshape(-1, 3),
        "gt_handle_visibility": np.array([int(scene["handle_visible"][i]) for i in keep], dtype=np.int64),
        "pred_class_ids": np.array([d.class_id for d in detections], dtype=np.int64),
        "pred_RTs": np.array([d.sRT for d in detections]).reshape(-1, 4, 4),
        "pred_scales": np.array([d.size for d in detections]).reshape(-1, 3),
        "pred_scores": np.array([d.score for d in detections], dtype=np.float64),
    }


def default_out_dir(cfg: Config, split: str) -> Path:
    """Where the evaluation writes its figures and table: ``results/<preset>_<split>/`` under the data root
    (``Config.data_folder`` for the preset: a network of another camera band keeps its own results)."""
    return data_root() / "results" / f"{cfg.data_folder}_{split}"


def evaluate_network(cfg: Config, split: str = "test", progress: bool = True, out_dir=None,
                     max_scenes: int | None = None, predictor=None, fit_shapes: bool = True,
                     refine_poses: bool = True, precision: str = "auto", workers: int | None = None,
                     score: str = "heatmap_class") -> dict:
    """NOCS mAP (direct, refined, exact IoU), Chamfer distances and timings on a split (notebooks 09, 10).

    Returns ``{"direct", "refined", "direct_exact_iou", "reconstruction", "reconstruction_refined", "timing"}``;
    with ``refine_poses=False`` there is no refinement, so no ``refined`` nor ``reconstruction_refined``
    (notebook 09 measures the network alone, notebook 10 adds CenterSnap-R).
    ``refined`` is :func:`refine.refine_detections` (ICP, the yaw search) and, with ``fit_shapes`` and a
    predictor that has an ``autoencoder``, the shape fit (:func:`refine.fit_shape`), whose reconstructions
    ``reconstruction_refined`` measures like ``reconstruction`` the direct ones (``fitted``: how many of the
    matched objects' fits were accepted; ``timing["refine_ms_per_object"]`` includes the fit). It writes the AP curves
    (``ap_direct.png``, ``ap_refined.png``) and ``table.md`` (our rows next to the paper's CAMERA25 rows) into
    ``out_dir`` (default :func:`default_out_dir`). Without a ``predictor`` it loads the cached weights with the
    network's ``precision`` (``quantize.choose_precision``); ``timing`` records the precision and ``total_s``.
    Without a ``predictor`` the scenes are shared among ``workers`` processes (default: up to 2, the CPU's
    cores), one torch thread each: the refinement runs on one core, so two processes take about half the
    time. The results are merged in scene order; ``timing``'s per-image times are then those of a worker.
    ``score`` is the loaded predictor's ranking (``inference.SCORE_MODES``; ``"heatmap"``: the official code's).
    """
    start = time.perf_counter()
    files = sorted(dataset.ensure_split(cfg, split, progress=progress).glob("scene_*.npz"))[:max_scenes]
    workers = _worker_count(workers, predictor, len(files))
    if predictor is None:
        _require_weights(cfg)
    if workers > 1:
        run = _parallel_run(files, cfg, (precision, score), refine_poses, fit_shapes, workers, progress,
                            f"evaluating {cfg.name}/{split}")
        used = run.precision  # what the workers' Predictor.from_cache resolved it to
    else:
        predictor = Predictor.from_cache(cfg, precision=precision, score=score) if predictor is None else predictor
        used = getattr(predictor, "precision", None)
        decoder = getattr(predictor, "autoencoder", None) if fit_shapes and refine_poses else None
        run = _SplitRun()
        for f in tqdm(files, desc=f"evaluating {cfg.name}/{split}", disable=not progress):
            run.add_scene(dataset.load_scene(f), predictor, cfg, refine_poses, decoder)
    fitted = fit_shapes and refine_poses
    variants = [("direct", run.direct, "nocs"), ("direct_exact_iou", run.direct, "exact")]
    if refine_poses:
        variants.insert(1, ("refined", run.refined, "nocs"))
    out, curves = {}, {}
    for name, results, mode in variants:
        out[name], iou_aps, pose_aps = nocs_summary(results, mode)
        if name != "direct_exact_iou":
            curves[name] = (iou_aps, pose_aps)
    out["reconstruction"] = run.chamfers(run.canon_pred, run.cam_pred)
    if refine_poses:
        out["reconstruction_refined"] = {**run.chamfers(run.canon_ref, run.cam_ref), "fitted": run.n_fitted}
    n = max(len(files), 1)
    out["timing"] = {"scenes": len(files), "precision": used, "workers": workers,
                     "score": getattr(predictor, "score", None) if workers == 1 else score,
                     "total_s": time.perf_counter() - start,
                     "network_ms_mean": run.t_net / n, "reconstruction_ms_mean": run.t_rec / n,
                     "detections": run.n_ref} | ({"refine_ms_per_object": run.t_ref / max(run.n_ref, 1)}
                                                  if refine_poses else {})
    out_dir = ensure_dir(Path(out_dir or default_out_dir(cfg, split)))
    out["outputs"] = _write_outputs(out, curves, out_dir, f"{cfg.name}/{split}", len(files), fitted)
    return out


def _worker_count(workers, predictor, n_files: int) -> int:
    """How many processes evaluate: 1 with a given ``predictor`` or few scenes, else ``workers`` (default: the
    CPU's cores, at most 2)."""
    if workers is not None and int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if predictor is not None or n_files < 8:
        return 1
    return int(workers) if workers is not None else max(1, min(2, os.cpu_count() or 1))


_EVAL_WORKER: dict = {}  # one evaluation worker process's predictor and settings


def _eval_worker_init(cfg: Config, arithmetic: tuple, refine_poses: bool, fit_shapes: bool) -> None:
    """Set up an evaluation process: one torch thread (the other worker has the other core), the predictor
    with ``arithmetic = (precision, score)``."""
    torch.set_num_threads(1)
    precision, score = arithmetic
    predictor = Predictor.from_cache(cfg, precision=precision, score=score)
    decoder = predictor.autoencoder if fit_shapes and refine_poses else None
    _EVAL_WORKER.update(cfg=cfg, predictor=predictor, refine_poses=refine_poses, decoder=decoder)


def _eval_worker_scene(path: str) -> "_SplitRun":
    """One scene evaluated in a worker: its own :class:`_SplitRun`."""
    w, run = _EVAL_WORKER, _SplitRun()
    run.add_scene(dataset.load_scene(path), w["predictor"], w["cfg"], w["refine_poses"], w["decoder"])
    return run


def _parallel_run(files, cfg: Config, arithmetic: tuple, refine_poses: bool, fit_shapes: bool, workers: int,
                  progress: bool, desc: str) -> "_SplitRun":
    """The scenes ``files`` evaluated by ``workers`` processes (predictors of ``arithmetic = (precision,
    score)``), merged in order."""
    run = _SplitRun()
    ctx = dataset.pool_context()
    with ctx.Pool(workers, initializer=_eval_worker_init, initargs=(cfg, arithmetic, refine_poses, fit_shapes)) as pool:
        for part in tqdm(pool.imap(_eval_worker_scene, [str(f) for f in files], chunksize=2), total=len(files),
                         desc=desc, disable=not progress):
            run.merge(part)
    return run


class _SplitRun:
    """What :func:`evaluate_network` collects scene by scene: NOCS results, matched clouds, timings."""

    def __init__(self):
        self.direct, self.refined = [], []
        self.canon_pred, self.canon_gt, self.cam_pred, self.cam_gt, self.classes = [], [], [], [], []
        self.canon_ref, self.cam_ref, self.n_fitted = [], [], 0
        self.t_net = self.t_rec = self.t_ref = 0.0
        self.n_ref = 0
        self.precision = None  # the predictor's arithmetic (fp32, bf16 or int8)

    def add_scene(self, scene: dict, predictor, cfg: Config, refine_poses: bool, decoder) -> None:
        """Predict one scene, refine (when asked) and keep its results and its matched objects' clouds."""
        h, w = scene["depth"].shape
        dets = predictor(scene["rgb"], scene["depth"], scene["K"])
        self.precision = getattr(predictor, "precision", None)
        self.t_net += predictor.timings["network_ms"]
        self.t_rec += predictor.timings["reconstruction_ms"]
        t0 = time.perf_counter()
        ref = (refine.refine_detections(dets, scene["depth"], scene["K"], shape_decoder=decoder) if refine_poses
               else dets)
        self.t_ref += 1000 * (time.perf_counter() - t0)
        self.n_ref += len(dets)
        mv = min_pixels_at(cfg.net.min_visible_pixels, h, w)
        self.direct.append(nocs_result(scene, dets, mv))
        if refine_poses:
            self.refined.append(nocs_result(scene, ref, mv))
        for k, i, _ in match_detections(dets, scene):
            cid, seed = shapes.parse_shape_id(int(scene["shape_ids"][i]))
            true = shapes.make_shape(cid, seed).points  # (2048, 3) canonical ground truth
            T = scene["T_cam_obj"][i]
            self.canon_pred.append(dets[k].points_canon)
            self.canon_gt.append(true)
            self.cam_pred.append(dets[k].points_cam)
            self.canon_ref.append(ref[k].points_canon)
            self.cam_ref.append(ref[k].points_cam)  # refine_detections keeps it in step with the refined pose and shape
            fit = ref[k].extras.get("shape_fit")
            self.n_fitted += int(fit is not None and fit.accepted)
            self.cam_gt.append(canonical_to_camera(true, T[:3, :3], T[:3, 3], scene["scales"][i]))
            self.classes.append(cid)

    def merge(self, other: "_SplitRun") -> None:
        """Append ``other``'s scenes (evaluated after this run's) to this run."""
        for name in ("direct", "refined", "canon_pred", "canon_gt", "cam_pred", "cam_gt", "classes", "canon_ref",
                     "cam_ref"):
            getattr(self, name).extend(getattr(other, name))
        for name in ("n_fitted", "t_net", "t_rec", "t_ref", "n_ref"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.precision = self.precision or other.precision

    def chamfers(self, canon: list, cam: list) -> dict:
        """Chamfer distances of the matched objects' clouds ``canon`` / ``cam`` to the truth, per category."""
        if self.classes:
            cd_mean, cd_cls = metrics.chamfer_per_category(canon, self.canon_gt, self.classes)
            cam_mean, cam_cls = metrics.chamfer_per_category(cam, self.cam_gt, self.classes)
        else:  # nothing matched (an untrained model): no reconstruction to measure
            cd_mean, cd_cls, cam_mean, cam_cls = None, {}, None, {}
        return {"chamfer_mean": cd_mean, "chamfer_per_category": cd_cls, "chamfer_camera_frame_mean_m2": cam_mean,
                "chamfer_camera_frame_per_category_m2": cam_cls, "matched_objects": len(self.classes)}


def nocs_summary(results: list, iou_mode: str = "nocs") -> tuple[dict, np.ndarray, np.ndarray]:
    """The NOCS figures of a list of result dicts (:func:`nocs_result`), rounded to 0.01 (notebook 09).

    Returns ``(figures, iou_aps, pose_aps)``: ``figures`` holds ``metrics.SUMMARY_KEYS`` (in percent) and
    ``per_class``; the AP arrays are those of ``metrics.nocs_map`` (for the curves).
    """
    th = metrics.DEFAULT_THRESHOLDS
    iou_aps, pose_aps, _, _ = metrics.nocs_map(results, th["degree"], th["shift"], th["iou"], iou_mode=iou_mode,
                                               progress=False)
    summary = metrics.summarize(iou_aps, pose_aps, th["iou"], th["degree"], th["shift"])
    keys = metrics.SUMMARY_KEYS
    figures = {k: round(float(summary[k]), 2) for k in keys}
    figures["per_class"] = {c: {k: round(float(v[k]), 2) for k in keys} for c, v in summary["per_class"].items()}
    return figures, iou_aps, pose_aps


def _write_outputs(out: dict, curves: dict, out_dir: Path, what: str, n_scenes: int, fitted: bool) -> dict:
    """Write the AP curves (``ap_<variant>.png``) and ``table.md`` into ``out_dir``; returns ``out["outputs"]``."""
    th = metrics.DEFAULT_THRESHOLDS
    for name, (iou_aps, pose_aps) in curves.items():
        fig = plot_ap_curves(iou_aps, pose_aps, th["iou"], th["degree"], th["shift"],
                             title=f"CenterSnap{'-R' if name == 'refined' else ''} on {what} ({n_scenes} scenes)")
        fig.savefig(out_dir / f"ap_{name}.png", dpi=80, bbox_inches="tight")
        plt.close(fig)
    label = what.replace("/", " ")
    table = metrics.results_table_markdown(out["direct"], out.get("refined"), title=f"Ours ({label}, {n_scenes} scenes)",
                                           refined_name="CenterSnap-R (ICP, shape fit)" if fitted
                                           else "CenterSnap-R (ICP)")
    refined_cd = out["reconstruction_refined"]["chamfer_per_category"] if "refined" in out else None
    table += "\n\n" + metrics.chamfer_table_markdown(
        out["reconstruction"]["chamfer_per_category"], title=f"Ours ({label}), direct",
        extra={f"Ours ({label}), refined": refined_cd} if fitted else None) + "\n"
    (out_dir / "table.md").write_text(table)
    folder = out_dir.resolve()
    return {"folder": str(folder.relative_to(REPO_ROOT) if folder.is_relative_to(REPO_ROOT) else folder),
            "files": [f"ap_{name}.png" for name in curves] + ["table.md"]}


# ---- detections against the ground truth (notebooks 07-09) --------------------------------------------


def match_detections(dets: list, scene: dict, max_dist_m: float = 0.1) -> list:
    """Greedy matching of detections to a scene's category objects by 3D centre distance and class.

    Returns ``[(det_index, gt_index, distance_m), ...]``; detections are taken in score order and each
    ground-truth object is used once.
    """
    gt = [i for i, c in enumerate(scene["class_ids"]) if c > 0]
    used, pairs = set(), []
    for k, d in enumerate(dets):
        best, best_d = None, max_dist_m
        for i in gt:
            if i in used or int(scene["class_ids"][i]) != d.class_id:
                continue
            dist = float(np.linalg.norm(d.t - scene["T_cam_obj"][i][:3, 3]))
            if dist < best_d:
                best, best_d = i, dist
        if best is not None:
            used.add(best)
            pairs.append((k, best, best_d))
    return pairs


FAILURE_CAUSES = ("false peak on a distractor", "false peak elsewhere", "class confusion", "occluded or small",
                  "no peak", "facing the wrong way")


def failure_causes(dets: list, scene: dict, min_visible_pixels: int = 0, max_dist_m: float = 0.1) -> list:
    """Why each error of one image happened: ``[(cause, detail, det_index, gt_index), ...]`` (notebook 08).

    ``cause`` is one of :data:`FAILURE_CAUSES`. An unmatched detection (:func:`match_detections`) is a false
    peak, "on a distractor" when a distractor's pixel lies under it (``det_index`` set, ``gt_index`` the
    object under it or -1). A missed category object with at least ``min_visible_pixels`` visible pixels is a
    "class confusion" when an unmatched detection of another class lies within ``max_dist_m``, "occluded or
    small" when fewer than three times ``min_visible_pixels`` (at least 100) of its pixels are visible, else
    "no peak". A matched camera, laptop or mug (not symmetric) turned more than 90 degrees about its up axis
    is "facing the wrong way". ``detail`` is a short text for a figure title.
    """
    pairs = match_detections(dets, scene, max_dist_m)
    matched_det, matched_gt = {k for k, _, _ in pairs}, {i for _, i, _ in pairs}
    names, h, w = geometry.CLASS_NAMES, *np.asarray(scene["depth"]).shape
    out = []
    for k, d in enumerate(dets):
        if k in matched_det:
            continue
        u, v = np.clip(np.round(d.pixel).astype(int), 0, [w - 1, h - 1])
        owner = int(scene["instance_mask"][v, u]) - 1
        on_distractor = owner >= 0 and int(scene["class_ids"][owner]) == 0
        out.append(("false peak on a distractor" if on_distractor else "false peak elsewhere",
                    f"a {d.class_name} on " + ("a distractor" if on_distractor else "the table" if owner < 0
                                               else f"a {names[int(scene['class_ids'][owner])]}"), k, owner))
    small = max(3 * int(min_visible_pixels), 100)
    for i, c in enumerate(scene["class_ids"]):
        if c <= 0 or i in matched_gt or scene["visible_pixels"][i] < min_visible_pixels:
            continue
        t = scene["T_cam_obj"][i][:3, 3]
        near = [k for k, d in enumerate(dets) if k not in matched_det and np.linalg.norm(d.t - t) < max_dist_m]
        if near:
            out.append(("class confusion", f"a {names[int(c)]} named {dets[near[0]].class_name}", near[0], i))
        elif scene["visible_pixels"][i] < small:
            out.append(("occluded or small", f"a {names[int(c)]}, {int(scene['visible_pixels'][i])} px visible", -1, i))
        else:
            out.append(("no peak", f"a {names[int(c)]} missed", -1, i))
    for k, i, _ in pairs:
        c = int(scene["class_ids"][i])
        if c in geometry.FACING_CLASS_IDS and not geometry.is_symmetric(c, bool(scene["handle_visible"][i])):
            _, yaw = geometry.up_and_yaw_error_deg(dets[k].R, scene["T_cam_obj"][i][:3, :3])
            if abs(yaw) > 90:
                out.append(("facing the wrong way", f"a {names[c]} turned {abs(yaw):.0f} deg", k, i))
    return out


def quick_evaluation(predictor: "Predictor", scenes, min_visible_pixels: int | None = None, progress=True) -> dict:
    """Detection recall/precision and mean rotation/translation errors of matched detections (notebook 07).

    A ground-truth object counts when it is a category object with at least ``min_visible_pixels`` visible
    pixels (default ``cfg.net.min_visible_pixels`` scaled to the image size). Rotation errors follow the NOCS
    symmetry rule (bottle, bowl, can; mugs with an invisible handle).
    """
    n_gt = n_det = n_match = 0
    rot, trans, scale = [], [], []
    for scene in tqdm(scenes, desc="quick evaluation", disable=not progress, leave=False):
        h, w = scene["depth"].shape
        mv = min_pixels_at(predictor.cfg.net.min_visible_pixels if min_visible_pixels is None else min_visible_pixels, h, w)
        dets = predictor(scene["rgb"], scene["depth"], scene["K"])
        counted = [(i, c) for i, c in enumerate(scene["class_ids"]) if c > 0 and scene["visible_pixels"][i] >= mv]
        n_gt += len(counted)
        n_det += len(dets)
        for k, i, dist in match_detections(dets, scene):
            if scene["visible_pixels"][i] < mv:
                continue
            n_match += 1
            sym = geometry.is_symmetric(int(scene["class_ids"][i]), bool(scene["handle_visible"][i]))
            rot.append(geometry.rotation_error_deg(dets[k].R, scene["T_cam_obj"][i][:3, :3], symmetric=sym))
            trans.append(100 * dist)
            scale.append(100 * abs(dets[k].s / scene["scales"][i] - 1))
    return {"scenes": len(scenes), "objects": n_gt, "detections": n_det, "matched": n_match,
            "recall": n_match / max(n_gt, 1), "precision": n_match / max(n_det, 1),
            "rot_err_deg_mean": float(np.mean(rot)) if rot else float("nan"),
            "rot_err_deg_median": float(np.median(rot)) if rot else float("nan"),
            "trans_err_cm_mean": float(np.mean(trans)) if trans else float("nan"),
            "scale_err_pct_mean": float(np.mean(scale)) if scale else float("nan")}


# ---- command line (keep this section last) --------------------------------------------------------


def json_safe(x):
    """``x`` with NaN/inf floats replaced by ``None`` and numpy scalars by Python numbers (strict JSON)."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def update_json(path, results: dict) -> dict:
    """Merge ``results`` (section -> dict) into the JSON file at ``path`` (created if missing), atomically."""
    path = Path(path)
    data = {}
    if path.exists():
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path} exists but is not valid JSON ({exc}); move it away or fix it") from exc
        if not isinstance(data, dict):
            raise ValueError(f"{path} holds a JSON {type(data).__name__}, expected an object")
    data.update(json_safe(results))
    with atomic_write(path, "w") as f:
        json.dump(data, f, indent=2, sort_keys=True)
        f.write("\n")
    return data


def _json_problem(path) -> str | None:
    """What keeps ``--json PATH`` from being updated (``None``: nothing), checked before any section runs."""
    problem = output_file_problem(path)
    if problem or not Path(path).exists():
        return problem
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return f"{path} exists but is not valid JSON ({exc}); move it away or fix it"
    return None if isinstance(data, dict) else f"{path} holds a JSON {type(data).__name__}, expected an object"


SECTIONS = ("autoencoder", "centersnap")
"""The evaluation's sections: the auto-encoder's Chamfer distance (under its name in the JSON) and the
network's figures (:func:`evaluate_network`, whose keys go to the top level of the JSON)."""


def _run_section(name: str, cfg: Config, split: str, out_dir=None, precision: str = "auto",
                 workers: int | None = None, score: str = "heatmap_class") -> dict:
    """One section's results as they go into the JSON file."""
    if name == "autoencoder":
        return {"autoencoder": evaluate_autoencoder(cfg, split)}
    return evaluate_network(cfg, split, out_dir=out_dir, precision=precision, workers=workers, score=score)


def main(argv=None, prog: str = "python -m csnap_lib.evaluate") -> dict:
    """Run the selected evaluation sections of a preset and print (and optionally store) their results."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default=None, choices=PRESET_NAMES,
                        help="tiny, course or paper (default: CSNAP_FAST decides)")
    parser.add_argument("--split", default="test", choices=SPLITS)
    parser.add_argument("--only", nargs="+", choices=SECTIONS, help="sections to run (default: all)")
    parser.add_argument("--json", type=Path, help="JSON file to create or update with the results (after each section)")
    parser.add_argument("--out", type=Path,
                        help="folder for the figures and tables (default: <data root>/results/<preset>_<split>)")
    parser.add_argument("--workers", type=positive_int, default=None,
                        help="processes sharing the scenes (default: the CPU's cores, at most 2)")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS,
                        help="the network's arithmetic: auto (bf16 with native bf16, else int8 where the network has "
                             "fine-tuned int8 weights, else fp32), fp32, bf16 or int8 "
                             "(default auto; see csnap_lib.quantize)")
    parser.add_argument("--score", default="heatmap_class", choices=SCORE_MODES,
                        help="how detections are ranked: heatmap_class (the peak times the class probability, "
                             "default) or heatmap (the peak alone, the official code's)")
    args = parser.parse_args(argv)
    if args.json is not None and _json_problem(args.json):
        parser.error(f"argument --json: {_json_problem(args.json)}")
    if args.out is not None and output_dir_problem(args.out):
        parser.error(f"argument --out: {output_dir_problem(args.out)}")
    cfg = preset(args.preset)
    names = [n for n in SECTIONS if n in (args.only or SECTIONS)]
    _require_weights(cfg, ("ae",) if names == ["autoencoder"] else weights.KINDS)
    results = {}
    for name in names:
        part = json_safe(_run_section(name, cfg, args.split, args.out, args.precision, args.workers, args.score))
        results.update(part)
        print(json.dumps(part, indent=2), flush=True)
        if args.json:
            update_json(args.json, part)
            print(f"updated {args.json} ({name})", flush=True)
    return results


if __name__ == "__main__":
    sys.exit(run_cli(main))
