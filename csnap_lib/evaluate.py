"""Evaluation on held-out data: ``python -m csnap_lib.evaluate --preset course --split test --json PATH``.

Each *section* (``--only NAME ...``, default: all) measures one trained model and returns a dictionary
that is stored under its name in one JSON file. An existing file at ``PATH`` is read and updated, so the
sections can be run one at a time; the file is replaced atomically.

Sections: ``autoencoder`` (notebook ``04``), then those of the CenterSnap network.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .config import Config, preset
from .geometry import CLASS_NAMES
from .utils import atomic_write

SECTIONS: dict = {}
"""name -> ``fn(cfg, split, progress=True) -> dict``; filled by :func:`register_section`."""


FLAT_SECTIONS: set = set()
"""Sections whose dictionary holds several top-level JSON keys (merged into the file, not nested)."""


SECTION_WEIGHTS: dict = {}
"""Section name -> the trained models it needs (``"ae"``, ``"net"``), checked before any section runs."""


def register_section(name: str, flat: bool = False, needs=("ae", "net")):
    """Decorator: make ``fn(cfg, split, progress=True) -> dict`` the evaluation section ``name``.

    With ``flat=True`` the returned keys are stored at the top level of the JSON instead of under ``name``.
    """

    def deco(fn):
        SECTIONS[name] = fn
        SECTION_WEIGHTS[name] = tuple(needs)
        if flat:
            FLAT_SECTIONS.add(name)
        return fn

    return deco


def _split_size(cfg: Config, split: str) -> int:
    if split not in ("train", "val", "test"):
        raise ValueError(f"split must be 'train', 'val' or 'test', got {split!r}")
    return {"train": cfg.shapes.n_train, "val": cfg.shapes.n_val, "test": cfg.shapes.n_test}[split]


def per_category_means(values, class_ids) -> dict:
    """``{category name: mean of values}`` over the categories present in ``class_ids``."""
    values, class_ids = np.asarray(values, dtype=np.float64), np.asarray(class_ids)
    return {CLASS_NAMES[int(c)]: float(values[class_ids == c].mean()) for c in np.unique(class_ids)}


# ---- shape auto-encoder ---------------------------------------------------------------------------


def _chamfer_np(a: np.ndarray, b: np.ndarray, batch: int = 32) -> np.ndarray:
    """Per-element Chamfer distance of two stacks of clouds ``(M, N, 3)`` and ``(M, K, 3)`` -> ``(M,)``."""
    import torch

    from .losses import chamfer_distance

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
    from . import shapes

    samples = np.empty((len(bank), n_points, 3), dtype=np.float32)
    for i, sid in enumerate(bank.shape_ids):
        class_id, s = shapes.parse_shape_id(int(sid))
        rng = np.random.default_rng([int(sid), int(seed), 4])
        samples[i] = shapes.sample_surface(shapes.make_shape(class_id, s).mesh, n_points, rng)
    return _chamfer_np(samples, bank.points)


def reconstruction_chamfer(model, bank, n_in: int) -> np.ndarray:
    """Chamfer distance of the auto-encoder's reconstructions to the ground truth, per shape ``(M,)``.

    The encoder sees each instance's first ``n_in`` ground-truth points (as :func:`train.latent_codes`);
    the decoded points are compared with all 2048.
    """
    from .models.autoencoder import reconstruct

    recon = reconstruct(model, bank.points[:, :n_in])  # (M, n_out, 3)
    return _chamfer_np(recon, bank.points)


def _require_weights(cfg: Config, models=("ae", "net")) -> None:
    """A one-line :class:`cli.UserError` when a weight file is missing: evaluation never trains."""
    from .cli import require_weights

    require_weights(cfg, models, note="evaluation does not train: ")


@register_section("autoencoder", needs=("ae",))
def evaluate_autoencoder(cfg: Config, split: str = "test", progress: bool = True) -> dict:
    """Chamfer distance of the auto-encoder on a split's (novel) instances, and the sampling floor (notebook 04).

    Returns ``chamfer_mean`` (mean over the categories of the per-category means), ``chamfer_per_category``,
    the same for the floor (:func:`sampling_floor` at the decoder's point count), their ratios and counts.
    """
    from . import shapes
    from .train import train_or_load

    _require_weights(cfg, ("ae",))
    bank = shapes.shape_bank(split, _split_size(cfg, split))
    model = train_or_load(cfg, "ae", progress=progress)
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

NOCS_KEYS = ("iou25", "iou50", "iou75", "5deg2cm", "5deg5cm", "5deg10cm", "10deg2cm", "10deg5cm", "10deg10cm")


def nocs_result(scene: dict, detections, min_visible_pixels: int = 0) -> dict:
    """The NOCS result dict of one image: ground truth (category objects with at least
    ``min_visible_pixels`` visible pixels) and predictions (``inference.Detection`` records) (notebook 09).

    ``gt_RTs``/``pred_RTs`` are 4x4 with the metric scale folded into the rotation block; ``gt_scales`` are the
    canonical box extents (unit diagonal), ``pred_scales`` the NOCS box ``2 max |p|`` of the decoded points.
    """
    from . import geometry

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
    """Where the evaluation writes its figures and table: ``results/<preset>_<split>/`` under the data root."""
    from .paths import data_root

    return data_root() / "results" / f"{cfg.name}_{split}"


def evaluate_network(cfg: Config, split: str = "test", progress: bool = True, out_dir=None,
                     max_scenes: int | None = None, predictor=None, fit_shapes: bool = True,
                     refine_poses: bool = True) -> dict:
    """NOCS mAP (direct, refined, exact IoU), Chamfer distances and timings on a split (notebooks 09, 10).

    Returns ``{"direct", "refined", "direct_exact_iou", "reconstruction", "reconstruction_refined", "timing"}``;
    with ``refine_poses=False`` there is no refinement, so no ``refined`` nor ``reconstruction_refined``
    (notebook 09 measures the network alone, notebook 10 adds CenterSnap-R).
    ``refined`` is :func:`refine.refine_detections` (ICP, the yaw search) and, with ``fit_shapes`` and a
    predictor that has an ``autoencoder``, the shape fit (:func:`refine.fit_shape`), whose reconstructions
    ``reconstruction_refined`` measures like ``reconstruction`` the direct ones (``fitted``: how many of the
    matched objects' fits were accepted; ``timing["refine_ms_per_object"]`` includes the fit). It writes the AP curves
    (``ap_direct.png``, ``ap_refined.png``) and ``table.md`` (our rows next to the paper's CAMERA25 rows) into
    ``out_dir`` (default :func:`default_out_dir`).
    """
    import time

    import matplotlib.pyplot as plt
    from tqdm.auto import tqdm

    from . import dataset, metrics, refine, shapes
    from .geometry import canonical_to_camera
    from .inference import Predictor, match_detections
    from .paths import REPO_ROOT, ensure_dir
    from .targets import min_pixels_at
    from .viz.metrics_plots import plot_ap_curves

    if predictor is None:
        _require_weights(cfg)
        predictor = Predictor.from_cache(cfg)
    files = sorted(dataset.ensure_split(cfg, split, progress=progress).glob("scene_*.npz"))[:max_scenes]
    direct, refined = [], []
    canon_pred, canon_gt, cam_pred, cam_gt, chamfer_cls = [], [], [], [], []
    canon_ref, cam_ref, n_fitted = [], [], 0
    decoder = getattr(predictor, "autoencoder", None) if fit_shapes and refine_poses else None
    t_net = t_rec = t_ref = 0.0
    n_ref = 0
    for f in tqdm(files, desc=f"evaluating {cfg.name}/{split}", disable=not progress):
        scene = dataset.load_scene(f)
        h, w = scene["depth"].shape
        dets = predictor(scene["rgb"], scene["depth"], scene["K"])
        t_net += predictor.timings["network_ms"]
        t_rec += predictor.timings["reconstruction_ms"]
        t0 = time.perf_counter()
        ref = (refine.refine_detections(dets, scene["depth"], scene["K"], shape_decoder=decoder) if refine_poses
               else dets)
        t_ref += 1000 * (time.perf_counter() - t0)
        n_ref += len(dets)
        mv = min_pixels_at(cfg.net.min_visible_pixels, h, w)
        direct.append(nocs_result(scene, dets, mv))
        refined.append(nocs_result(scene, ref, mv))
        for k, i, _ in match_detections(dets, scene):
            cid, seed = shapes.parse_shape_id(int(scene["shape_ids"][i]))
            true = shapes.make_shape(cid, seed).points  # (2048, 3) canonical ground truth
            T = scene["T_cam_obj"][i]
            canon_pred.append(dets[k].points_canon)
            canon_gt.append(true)
            cam_pred.append(dets[k].points_cam)
            canon_ref.append(ref[k].points_canon)
            cam_ref.append(ref[k].points_cam)  # refine_detections keeps it in step with the refined pose and shape
            fit = ref[k].extras.get("shape_fit")
            n_fitted += int(fit is not None and fit.accepted)
            cam_gt.append(canonical_to_camera(true, T[:3, :3], T[:3, 3], scene["scales"][i]))
            chamfer_cls.append(cid)
    th = metrics.DEFAULT_THRESHOLDS
    out = {}
    variants = [("direct", direct, "nocs"), ("direct_exact_iou", direct, "exact")]
    if refine_poses:
        variants.insert(1, ("refined", refined, "nocs"))
    for name, res, mode in variants:
        iou_aps, pose_aps, _, _ = metrics.nocs_map(res, th["degree"], th["shift"], th["iou"], iou_mode=mode,
                                                   progress=False)
        summary = metrics.summarize(iou_aps, pose_aps, th["iou"], th["degree"], th["shift"])
        out[name] = {k: round(float(summary[k]), 2) for k in NOCS_KEYS}
        out[name]["per_class"] = {c: {k: round(float(v[k]), 2) for k in NOCS_KEYS} for c, v in summary["per_class"].items()}
        if name != "direct_exact_iou":
            out[f"_curves_{name}"] = (iou_aps, pose_aps)
    def chamfers(canon, cam) -> dict:
        if chamfer_cls:
            cd_mean, cd_cls = metrics.chamfer_per_category(canon, canon_gt, chamfer_cls)
            cam_mean, cam_cls = metrics.chamfer_per_category(cam, cam_gt, chamfer_cls)
        else:  # nothing matched (an untrained model): no reconstruction to measure
            cd_mean, cd_cls, cam_mean, cam_cls = None, {}, None, {}
        return {"chamfer_mean": cd_mean, "chamfer_per_category": cd_cls, "chamfer_camera_frame_mean_m2": cam_mean,
                "chamfer_camera_frame_per_category_m2": cam_cls, "matched_objects": len(chamfer_cls)}

    out["reconstruction"] = chamfers(canon_pred, cam_pred)
    if refine_poses:
        out["reconstruction_refined"] = {**chamfers(canon_ref, cam_ref), "fitted": n_fitted}
    cd_cls = out["reconstruction"]["chamfer_per_category"]
    cd_ref_cls = out["reconstruction_refined"]["chamfer_per_category"] if refine_poses else None
    n = max(len(files), 1)
    out["timing"] = {"scenes": len(files), "network_ms_mean": t_net / n, "reconstruction_ms_mean": t_rec / n,
                     "detections": n_ref} | ({"refine_ms_per_object": t_ref / max(n_ref, 1)} if refine_poses else {})
    out_dir = ensure_dir(Path(out_dir or default_out_dir(cfg, split)))
    curves = ("direct", "refined") if refine_poses else ("direct",)
    for name in curves:
        iou_aps, pose_aps = out.pop(f"_curves_{name}")
        fig = plot_ap_curves(iou_aps, pose_aps, th["iou"], th["degree"], th["shift"],
                             title=f"CenterSnap{'-R' if name == 'refined' else ''} on {cfg.name}/{split} ({len(files)} scenes)")
        fig.savefig(out_dir / f"ap_{name}.png", dpi=80, bbox_inches="tight")
        plt.close(fig)
    table = metrics.results_table_markdown(out["direct"], out.get("refined"), title=f"Ours ({cfg.name} {split}, {len(files)} scenes)",
                                           refined_name="CenterSnap-R (ICP, shape fit)" if decoder is not None
                                           else "CenterSnap-R (ICP)")
    table += "\n\n" + metrics.chamfer_table_markdown(
        cd_cls, title=f"Ours ({cfg.name} {split}), direct",
        extra={f"Ours ({cfg.name} {split}), refined": cd_ref_cls} if decoder is not None else None) + "\n"
    (out_dir / "table.md").write_text(table)
    folder = out_dir.resolve()
    out["outputs"] = {"folder": str(folder.relative_to(REPO_ROOT) if folder.is_relative_to(REPO_ROOT) else folder),
                      "files": [f"ap_{name}.png" for name in curves] + ["table.md"]}
    return out


@register_section("centersnap", flat=True)
def _centersnap_section(cfg: Config, split: str, progress: bool = True, out_dir=None) -> dict:
    return evaluate_network(cfg, split, progress=progress, out_dir=out_dir)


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
    from .cli import output_file_problem

    problem = output_file_problem(path)
    if problem or not Path(path).exists():
        return problem
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return f"{path} exists but is not valid JSON ({exc}); move it away or fix it"
    return None if isinstance(data, dict) else f"{path} holds a JSON {type(data).__name__}, expected an object"


def main(argv=None, prog: str = "python -m csnap_lib.evaluate") -> dict:
    """Run the selected evaluation sections of a preset and print (and optionally store) their results."""
    import inspect

    from .cli import output_dir_problem
    from .config import PRESET_NAMES

    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default=None, choices=PRESET_NAMES,
                        help="tiny, course or paper (default: CSNAP_FAST decides)")
    parser.add_argument("--split", default="test", choices=("train", "val", "test"))
    parser.add_argument("--only", nargs="+", choices=sorted(SECTIONS), help="sections to run (default: all)")
    parser.add_argument("--json", type=Path, help="JSON file to create or update with the results (after each section)")
    parser.add_argument("--out", type=Path,
                        help="folder for the figures and tables (default: <data root>/results/<preset>_<split>)")
    args = parser.parse_args(argv)
    if args.json is not None and _json_problem(args.json):
        parser.error(f"argument --json: {_json_problem(args.json)}")
    if args.out is not None and output_dir_problem(args.out):
        parser.error(f"argument --out: {output_dir_problem(args.out)}")
    cfg = preset(args.preset)
    names = args.only or sorted(SECTIONS)
    _require_weights(cfg, tuple(dict.fromkeys(m for n in names for m in SECTION_WEIGHTS.get(n, ("ae", "net")))))
    results = {}
    for name in names:
        fn = SECTIONS[name]
        kwargs = {"out_dir": args.out} if args.out is not None and "out_dir" in inspect.signature(fn).parameters else {}
        res = fn(cfg, args.split, **kwargs)
        part = json_safe(res if name in FLAT_SECTIONS else {name: res})
        results.update(part)
        print(json.dumps(part, indent=2), flush=True)
        if args.json:
            update_json(args.json, part)
            print(f"updated {args.json} ({name})", flush=True)
    return results


if __name__ == "__main__":
    import sys

    from .cli import run_cli

    sys.exit(run_cli(main))
