"""Reconstructed scenes in 3D: two static viewpoints (paper Fig. 7 style) and an offline meshcat view (notebook 08).

Both take ``inference.Detection`` records (their ``points_cam``) and, optionally, the scene's ground truth:
the true surface samples of every category object (``shapes.make_shape(...).points``) posed with
``p_cam = R (s p) + t``.
"""

from __future__ import annotations

import matplotlib.colors as mcolors
import matplotlib.pyplot as plt
import meshcat.geometry as mcg
import numpy as np
from meshcat.commands import SetObject, SetTransform
from meshcat.path import Path as MPath

from .. import geometry, shapes
from .frames import camera_to_plot, set_axes_equal
from .images import CLASS_COLORS
from .shapes3d import meshcat_page

# (elevation, azimuth) of the two static viewpoints
VIEWS = ((20.0, -90.0), (55.0, -35.0))


def ground_truth_points(scene: dict, n: int = 1024) -> list:
    """``[(class_id, points_cam (n, 3)), ...]`` of the scene's category objects from their true surfaces."""
    out = []
    for i, cid in enumerate(scene["class_ids"]):
        if cid <= 0:
            continue
        _, seed = shapes.parse_shape_id(int(scene["shape_ids"][i]))
        pts = shapes.make_shape(int(cid), seed).points[:n]
        T = scene["T_cam_obj"][i]
        out.append((int(cid), geometry.canonical_to_camera(pts, T[:3, :3], T[:3, 3], scene["scales"][i])))
    return out


def plot_reconstruction(detections, scene: dict | None = None, fig=None, positions=(1, 2), grid=(2, 2),
                        views=VIEWS, point_size: float = 1.0, backproject_depth: bool = True):
    """The reconstructed point clouds (class colours) from two viewpoints; ground truth in grey when ``scene``
    is given, and the observed depth as faint dots (notebook 08). Returns the figure."""
    if fig is None:
        fig = plt.figure(figsize=(12, 5))
        grid, positions = (1, 2), (1, 2)
    clouds = [(d.class_id, np.asarray(d.points_cam)) for d in detections]
    gt = ground_truth_points(scene) if scene is not None else []
    obs = None
    if scene is not None and backproject_depth:
        mask = scene["instance_mask"] > 0
        obs = geometry.depth_to_points(scene["depth"], scene["K"], mask=mask)
        obs = obs[:: max(1, len(obs) // 4000)]
    for pos, (elev, azim) in zip(positions, views):
        ax = fig.add_subplot(*grid, pos, projection="3d")
        for _, p in gt:
            q = camera_to_plot(p)
            ax.scatter(q[:, 0], q[:, 1], q[:, 2], s=point_size * 0.6, c="0.65", alpha=0.35, depthshade=False)
        if obs is not None and len(obs):
            q = camera_to_plot(obs)
            ax.scatter(q[:, 0], q[:, 1], q[:, 2], s=0.3, c="k", alpha=0.15, depthshade=False)
        for cid, p in clouds:
            q = camera_to_plot(p)
            ax.scatter(q[:, 0], q[:, 1], q[:, 2], s=point_size, c=CLASS_COLORS.get(cid, "m"), depthshade=False)
        if clouds or gt:
            set_axes_equal(ax)
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(f"view {pos}: predicted (colour)" + (", ground truth (grey)" if gt else ""), fontsize=8)
        ax.set_xticklabels([])
        ax.set_yticklabels([])
        ax.set_zticklabels([])
    return fig


def _thin(points: np.ndarray, max_points: int) -> np.ndarray:
    """Every k-th row of ``points (P, 3)`` so that at most ``max_points`` remain."""
    if max_points < 1:
        raise ValueError(f"max_points must be at least 1, got {max_points}")
    return points[:: -(-len(points) // max_points)] if len(points) > max_points else points


def meshcat_commands(detections, scene: dict | None = None, point_size: float = 0.006, max_points: int = 512) -> list:
    """meshcat ``SetObject`` commands of the predicted (colour) and true (grey) point clouds, camera frame.

    Each cloud is thinned to at most ``max_points`` points (every k-th point), which keeps a notebook that
    embeds the page small."""
    cmds = []
    to_z_up = np.eye(4)
    to_z_up[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # camera (y down, z forward) -> meshcat (z up)
    for k, d in enumerate(detections):
        pts = _thin(np.asarray(d.points_cam, np.float32), max_points).T  # (3, P)
        rgb = np.array(mcolors.to_rgb(CLASS_COLORS.get(d.class_id, "m")), np.float32)
        cmds.append(SetObject(mcg.PointsGeometry(pts, color=np.tile(rgb[:, None], pts.shape[1])),
                              mcg.PointsMaterial(size=point_size), MPath(("meshcat", "predicted", f"{k:02d}_{d.class_name}"))))
    if scene is not None:
        for k, (cid, p) in enumerate(ground_truth_points(scene)):
            pts = _thin(np.asarray(p, np.float32), max_points).T
            cmds.append(SetObject(mcg.PointsGeometry(pts, color=np.full(pts.shape, 0.6, np.float32)),
                                  mcg.PointsMaterial(size=point_size * 0.8),
                                  MPath(("meshcat", "ground_truth", f"{k:02d}_{geometry.CLASS_NAMES[cid]}"))))
    cmds.append(SetObject(mcg.triad(0.1), path=MPath(("meshcat", "camera"))))
    cmds.append(SetTransform(to_z_up, MPath(("meshcat",))))
    return cmds


def meshcat_html(detections, scene: dict | None = None) -> str:
    """A self-contained interactive HTML page of the reconstruction (no server, no network) (notebook 08)."""
    return meshcat_page(meshcat_commands(detections, scene), title="CenterSnap reconstruction")
