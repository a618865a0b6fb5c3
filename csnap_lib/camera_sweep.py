"""Beyond the training cameras: accuracy as the camera moves away from the generator's range (notebook ``09``).

The course's scenes are seen from a band of cameras (``config.DataConfig.camera_distance_m`` and
``camera_elevation_deg``; by default ``scenes.CAMERA_DISTANCE_M`` and ``scenes.CAMERA_ELEVATION_DEG``). A user's
camera may stand closer, farther, lower or higher. :func:`camera_sweep` renders test scenes (novel shapes)
with the camera moved to one distance and elevation at a time, runs a predictor on them, and scores each
setting with the NOCS metrics, so a plot shows where accuracy falls.

A setting's scenes are the split's scene draws ``0..n-1`` (objects, colours, lights as in the split), with only
the camera replaced: its azimuth comes from its own seeded draw and it looks at a point 3 cm above the table
centre. A draw in which the moved camera sees no category object is left out (``scenes`` counts the ones kept).
The published 3D IoU favours objects far from the camera (notebook 09, section 1), so the sweep reports the
exact IoU50 beside it, and 5deg10cm and 10deg5cm to tell rotation errors from translation errors.

:func:`facing_by_footprint` asks a related question on the split's own scenes: do the objects that cover more
pixels get a better rotation? The course renders at 320x240 with the NOCS camera's field of view, so an
object covers a quarter of the pixels it would in the paper's 640x480 images.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from tqdm.auto import tqdm

from . import dataset, geometry, scenes
from .config import Config
from .evaluate import match_detections, nocs_result, nocs_summary
from .targets import min_pixels_at

# the distances are swept at SWEEP_ELEVATION_DEG, the elevations at SWEEP_DISTANCE_M
SWEEP_DISTANCES_M = (0.35, 0.55, 0.8, 1.05, 1.3, 1.6, 2.0)
SWEEP_ELEVATIONS_DEG = (10.0, 25.0, 45.0, 65.0, 80.0)
SWEEP_DISTANCE_M = 0.9  # inside the training range, for the elevation sweep
SWEEP_ELEVATION_DEG = 45.0  # inside the training range, for the distance sweep
FIGURES = ("iou50", "iou50_exact", "5deg5cm", "5deg10cm", "10deg5cm", "10deg10cm")
PLOTTED = ("iou50_exact", "5deg10cm", "10deg5cm", "10deg10cm")


def moved_scene(cfg: Config, split: str, index: int, distance_m: float, elevation_deg: float, renderer) -> dict | None:
    """Scene draw ``index`` of ``split`` rendered from ``distance_m`` (m) and ``elevation_deg`` (degrees): the
    arrays of a scene file, or None when the moved camera sees no category object."""
    rng = np.random.default_rng([cfg.scene_seed(split), int(index)])
    spec = dataset.sample_spec(cfg, split, rng)
    azimuth = np.random.default_rng([cfg.scene_seed(split), int(index), 1]).uniform(0, 2 * np.pi)
    spec = dataclasses.replace(spec, T_cam_world=scenes.camera_at(distance_m, elevation_deg, azimuth))
    arrays = dataset.render_spec(spec, renderer, rng)
    return arrays if np.any(arrays["class_ids"] > 0) else None


def sweep_settings(distances=SWEEP_DISTANCES_M, elevations=SWEEP_ELEVATIONS_DEG) -> list[tuple[str, float, float]]:
    """The sweep's ``(which, distance_m, elevation_deg)`` settings: every distance at the middle elevation,
    then every elevation at the middle distance."""
    return ([("distance", float(d), SWEEP_ELEVATION_DEG) for d in distances]
            + [("elevation", SWEEP_DISTANCE_M, float(e)) for e in elevations])


def camera_sweep(predictor, cfg: Config, n_scenes: int = 20, split: str = "test", settings=None,
                 progress: bool = True) -> list[dict]:
    """The NOCS figures of ``predictor`` (as it predicts, no refinement) per camera setting (notebook 09).

    Why: a user's camera is not the generator's, and this shows how far from the training cameras the
    network still works. ``predictor`` is any callable ``(rgb, depth, K) -> detections`` (an
    ``inference.Predictor`` brings its own precision). ``settings`` are ``(which, distance_m, elevation_deg)``
    tuples (default :func:`sweep_settings`); each is scored on the first ``n_scenes`` scene draws of ``split``.
    Returns one dict per setting: ``which``, ``distance_m``, ``elevation_deg``, ``in_training_range`` (inside
    ``cfg``'s camera band), ``training_band`` (that band: ``distance_m`` and ``elevation_deg`` pairs),
    ``scenes``, ``objects`` and the :data:`FIGURES` in % (``iou50_exact`` with the exact 3D IoU; None where no
    scene was kept).
    """
    if int(n_scenes) < 1:
        raise ValueError(f"n_scenes must be >= 1, got {n_scenes}")
    from . import render  # OpenGL: loaded only where a scene is rendered

    renderer = render.get_renderer(cfg.render.width, cfg.render.height)
    mv = min_pixels_at(cfg.net.min_visible_pixels, cfg.render.height, cfg.render.width)
    rows = []
    (d0, d1), (e0, e1) = cfg.data.camera_distance_m, cfg.data.camera_elevation_deg  # the training band
    settings = sweep_settings() if settings is None else list(settings)
    for which, dist, elev in tqdm(settings, desc="camera sweep", disable=not progress):
        results, objects = [], 0
        for i in range(int(n_scenes)):
            scene = moved_scene(cfg, split, i, dist, elev, renderer)
            if scene is None:
                continue
            results.append(nocs_result(scene, predictor(scene["rgb"], scene["depth"], scene["K"]), mv))
            objects += len(results[-1]["gt_class_ids"])
        summary = nocs_summary(results)[0] if results else {}
        if results:
            summary["iou50_exact"] = nocs_summary(results, "exact")[0]["iou50"]
        rows.append({"which": which, "distance_m": dist, "elevation_deg": elev,
                     "in_training_range": bool(d0 <= dist <= d1 and e0 <= elev <= e1),
                     "training_band": {"distance_m": [d0, d1], "elevation_deg": [e0, e1]},
                     "scenes": len(results), "objects": objects, **{k: summary.get(k) for k in FIGURES}})
    return rows


def plot_sweep(rows: list[dict], axes=None):
    """Two panels of :func:`camera_sweep`'s ``rows``: the :data:`PLOTTED` figures against the distance and
    against the elevation, the band the network was trained on shaded (the rows' ``training_band``).
    Returns the matplotlib figure."""
    import matplotlib.pyplot as plt  # pyplot only where a figure is drawn (the backend is the caller's)

    if axes is None:
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.4))
    fig = axes[0].figure
    band = rows[0]["training_band"] if rows else {"distance_m": scenes.CAMERA_DISTANCE_M,
                                                  "elevation_deg": scenes.CAMERA_ELEVATION_DEG}
    for ax, which, key, unit in ((axes[0], "distance", "distance_m", "m"),
                                 (axes[1], "elevation", "elevation_deg", "deg")):
        part = [r for r in rows if r["which"] == which]
        ax.axvspan(*band[key], color="0.9", label="training cameras")
        for name in PLOTTED:
            ax.plot([r[key] for r in part], [np.nan if r[name] is None else r[name] for r in part], "o-", label=name)
        ax.set_xlabel(f"camera {which} ({unit})")
        ax.set_ylabel("mAP (%)")
        ax.set_ylim(0, 100)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return fig


def footprint_px(scene: dict, i: int) -> float:
    """How many pixels across object ``i`` of a scene is (notebook 09): its diagonal ``scales[i]`` (m) seen at
    its depth ``T_cam_obj[i][2, 3]`` (m), ``fx * scale / z`` with ``fx`` from ``K`` (3, 3). Why: a pinhole size
    that groups objects without their masks (it ignores occlusion and the image border)."""
    return float(scene["K"][0, 0] * scene["scales"][i] / scene["T_cam_obj"][i][2, 3])


def facing_by_footprint(predictor, scene_list, classes=geometry.FACING_CLASS_IDS, groups: int = 3) -> list[dict]:
    """The rotation error of ``predictor``'s matched detections against the objects' pixel footprint
    (notebook 09).

    Why: if small images of an object hid which way it faces, the objects that cover more pixels would face
    right more often. ``predictor`` is a callable ``(rgb, depth, K) -> detections`` (no refinement);
    ``scene_list`` an iterable of scene dicts (``dataset.load_scene``); ``classes`` class ids (default camera,
    laptop, mug). Detections are matched to objects by :func:`evaluate.match_detections`, and unmatched objects
    are left out; the rotation error follows the NOCS symmetry rule (``geometry.rotation_error_deg`` with
    ``geometry.is_symmetric``: a mug whose handle is hidden only needs its up axis), as in
    :func:`evaluate.quick_evaluation`. Per class, the matched objects are split into ``groups`` groups of nearly
    equal size by :func:`footprint_px`. Returns one dict per class and group, by class and then smallest group first:
    ``class`` (its name), ``px_low``, ``px_high`` (the group's footprint range, pixels), ``objects`` (how many),
    ``within_10deg`` (% of them with a rotation error under 10 degrees) and ``median_deg``.
    """
    if int(groups) < 1:
        raise ValueError(f"groups must be >= 1, got {groups}")
    classes = tuple(int(c) for c in classes)
    found = {c: [] for c in classes}  # class -> [(footprint px, rotation error deg)]
    for scene in scene_list:
        dets = predictor(scene["rgb"], scene["depth"], scene["K"])
        for k, i, _ in match_detections(dets, scene):
            c = int(scene["class_ids"][i])
            if c not in found:
                continue
            sym = geometry.is_symmetric(c, bool(scene["handle_visible"][i]))
            deg = geometry.rotation_error_deg(dets[k].R, scene["T_cam_obj"][i][:3, :3], symmetric=sym)
            found[c].append((footprint_px(scene, i), deg))
    rows = []
    for c in classes:
        if not found[c]:
            continue
        px, deg = np.array(found[c]).T
        order = np.argsort(px, kind="stable")
        for part in np.array_split(order, min(int(groups), len(order))):
            rows.append({"class": geometry.CLASS_NAMES[c], "px_low": float(px[part].min()),
                         "px_high": float(px[part].max()), "objects": int(len(part)),
                         "within_10deg": float(100.0 * np.mean(deg[part] < 10.0)),
                         "median_deg": float(np.median(deg[part]))})
    return rows
