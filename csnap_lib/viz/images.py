"""Image-space figures: RGB / depth / mask grids and projected 3D boxes and axes (notebooks 03, 08-10)."""

from __future__ import annotations

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from .. import geometry

MISSING_DEPTH_COLOR = "black"  # every depth figure draws missing depth (0) in this colour
CLASS_COLORS = {0: "#9e9e9e", 1: "#1f77b4", 2: "#ff7f0e", 3: "#2ca02c", 4: "#d62728", 5: "#9467bd", 6: "#8c564b"}


def depth_to_rgb(depth, vmin=None, vmax=None, cmap="viridis") -> np.ndarray:
    """Colour-map a metric depth image (H, W) in metres to uint8 RGB (H, W, 3); missing depth (0) gets
    :data:`MISSING_DEPTH_COLOR` (notebooks 01, 03)."""
    d = np.asarray(depth, dtype=np.float32)
    valid = d > 0
    lo = float(np.min(d[valid])) if vmin is None and valid.any() else (vmin or 0.0)
    hi = float(np.max(d[valid])) if vmax is None and valid.any() else (vmax or 1.0)
    x = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
    rgb = matplotlib.colormaps[cmap](x)[..., :3]
    rgb[~valid] = matplotlib.colors.to_rgb(MISSING_DEPTH_COLOR)
    return (rgb * 255).astype(np.uint8)


def mask_to_rgb(instance_mask, seed: int = 3) -> np.ndarray:
    """Random colours per instance label; background black."""
    m = np.asarray(instance_mask)
    palette = np.random.default_rng(seed).uniform(0.2, 1.0, size=(int(m.max(initial=0)) + 1, 3))
    palette[0] = 0
    return (palette[m] * 255).astype(np.uint8)


def show_rgbd(scene: dict, axes=None, title: str | None = None):
    """Three panels: colour, depth (metres, colour bar) and instance mask of a scene dict. Returns the figure."""
    if axes is None:
        fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    else:
        fig = axes[0].figure
    axes[0].imshow(scene["rgb"])
    axes[0].set_title("colour" if title is None else title)
    d = np.ma.masked_equal(scene["depth"], 0)
    cmap = plt.get_cmap("viridis").with_extremes(bad=MISSING_DEPTH_COLOR)
    im = axes[1].imshow(d, cmap=cmap)
    axes[1].set_title(f"depth (m; {MISSING_DEPTH_COLOR} = missing)")
    fig.colorbar(im, ax=axes[1], fraction=0.035)
    axes[2].imshow(mask_to_rgb(scene["instance_mask"]))
    axes[2].set_title("instance mask")
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    return fig


def project_box(T_cam_obj, scale: float, size, K) -> np.ndarray | None:
    """Pixel coordinates (8, 2) of an object's 3D box corners, or ``None`` if a corner is behind the camera."""
    sRT = geometry.sim3(np.asarray(T_cam_obj)[:3, :3], np.asarray(T_cam_obj)[:3, 3], scale)
    corners = geometry.transform_points(sRT, geometry.box_corners(size))
    if np.any(corners[:, 2] <= 1e-3):
        return None
    return geometry.project(corners, K)


def draw_box(ax, T_cam_obj, scale: float, size, K, color="lime", lw: float = 1.5, ls: str = "-",
             axes_len: float | None = 0.5, label: str | None = None) -> None:
    """Draw an object's projected 3D box (and its canonical x/y/z axes in red/green/blue) on ``ax``.

    ``axes_len`` is in canonical units (0.5 = half the diagonal); ``None`` draws no axes.
    """
    uv = project_box(T_cam_obj, scale, size, K)
    if uv is None:
        return
    for a, b in geometry.BOX_EDGES:
        ax.plot(uv[[a, b], 0], uv[[a, b], 1], color=color, lw=lw, ls=ls)
    if axes_len:
        R, t = np.asarray(T_cam_obj)[:3, :3], np.asarray(T_cam_obj)[:3, 3]
        ends = geometry.canonical_to_camera(np.vstack([np.zeros(3), np.eye(3) * axes_len * np.max(size)]), R, t, scale)
        if np.all(ends[:, 2] > 1e-3):
            e = geometry.project(ends, K)
            for k, c in enumerate(("r", "g", "b")):
                ax.plot(e[[0, k + 1], 0], e[[0, k + 1], 1], color=c, lw=lw)
    if label:
        ax.text(uv[:, 0].min(), uv[:, 1].min() - 2, label, color=color, fontsize=7,
                bbox=dict(facecolor="black", alpha=0.5, pad=1, lw=0))


def draw_ground_truth(scene: dict, ax=None, classes: bool = True, axes_len: float | None = 0.5):
    """The colour image with every object's projected 3D box and axes (notebook 03). Returns the axes."""
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 4.5))
    ax.imshow(scene["rgb"])
    h, w = scene["rgb"].shape[:2]
    for i, cid in enumerate(scene["class_ids"]):
        name = geometry.CLASS_NAMES[cid] if cid > 0 else "distractor"
        draw_box(ax, scene["T_cam_obj"][i], scene["scales"][i], scene["sizes"][i], scene["K"],
                 color=CLASS_COLORS[int(cid)], axes_len=axes_len if cid > 0 else None,
                 label=name if classes else None)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.axis("off")
    return ax


def image_grid(images, titles=None, cols: int = 4, size: float = 3.0):
    """A grid of images (H, W, 3) with optional titles. Returns the figure."""
    n = len(images)
    rows = max(1, int(np.ceil(n / cols)))
    fig, axes = plt.subplots(rows, cols, figsize=(cols * size, rows * size * 0.78), squeeze=False)
    for k, ax in enumerate(axes.ravel()):
        ax.axis("off")
        if k < n:
            ax.imshow(images[k])
            if titles is not None:
                ax.set_title(titles[k], fontsize=8)
    fig.tight_layout()
    return fig


def draw_predictions(rgb, detections, K, scene: dict | None = None, ax=None, title: str | None = None,
                     axes_len: float | None = 0.5):
    """Predicted 3D boxes and axes (solid, class colours) over the image, with the ground truth (dashed white)
    when ``scene`` is given (notebook 08). ``detections`` are ``inference.Detection`` records."""
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 4.5))
    ax.imshow(rgb)
    h, w = np.asarray(rgb).shape[:2]
    if scene is not None:
        for i, cid in enumerate(scene["class_ids"]):
            if cid > 0:
                draw_box(ax, scene["T_cam_obj"][i], scene["scales"][i], scene["sizes"][i], K, color="white",
                         lw=1.0, ls="--", axes_len=None)
    for d in detections:
        T = geometry.make_pose(d.R, d.t)
        draw_box(ax, T, d.s, d.size, K, color=CLASS_COLORS[d.class_id], axes_len=axes_len,
                 label=f"{d.class_name} {d.score:.2f}")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=10)
    return ax

