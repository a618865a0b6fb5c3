"""Plots of cameras, frames, RGB-D images and point clouds (notebook ``01``; reused by later notebooks).

Plot styling lives here so that the lessons stay short. Every function draws into matplotlib axes and
returns what it drew (or the figure it made); none of them calls ``plt.show``.

3D plots and the camera frame. Points are given in the OpenCV camera frame (x right, y down, z forward).
matplotlib's 3D axes have their vertical axis last, so :func:`camera_to_plot` maps a camera-frame point
``(x, y, z)`` to plot coordinates ``(x, z, -y)``: the plot's floor is the camera's x-z plane and "up" in
the plot is "up" in the image. Axis labels say which camera axis each plot axis shows.
"""

from __future__ import annotations

import matplotlib.patches as mpatches
import matplotlib.pyplot as plt
import numpy as np

from ..geometry import BOX_EDGES, project

AXIS_COLORS = ("tab:red", "tab:green", "tab:blue")  # x, y, z (the usual RGB = XYZ convention)
# (elevation, azimuth) in degrees of two 3D viewpoints
DEFAULT_VIEWS = ((25.0, -65.0), (8.0, -140.0))


def _points(points, name: str = "points") -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {p.shape}")
    return p


def camera_to_plot(points) -> np.ndarray:
    """Map camera-frame points (N, 3) ``(x, y, z)`` to matplotlib 3D coordinates ``(x, z, -y)`` (notebook 01)."""
    p = _points(points)
    return np.stack([p[:, 0], p[:, 2], -p[:, 1]], axis=1)  # (N, 3)


def set_axes_equal(ax) -> None:
    """Give a 3D axes the same scale on all three axes (a cube around the plotted data) (notebook 01)."""
    lims = np.array([ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()])  # (3, 2)
    centre = lims.mean(axis=1)
    half = (lims[:, 1] - lims[:, 0]).max() / 2
    ax.set_xlim3d(centre[0] - half, centre[0] + half)
    ax.set_ylim3d(centre[1] - half, centre[1] + half)
    ax.set_zlim3d(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))


def label_axes_3d(ax) -> None:
    """Name the plot axes after the camera axes they show (see :func:`camera_to_plot`)."""
    ax.set_xlabel("x (right)")
    ax.set_ylabel("z (forward)")
    ax.set_zlabel("-y (up)")


def draw_axes_3d(ax, T_cam_frame=None, length: float = 0.1, label: str | None = None, lw: float = 2.0):
    """Draw the x, y, z axes (red, green, blue) of a frame posed by ``T_cam_frame`` (4x4) in a 3D plot.

    ``T_cam_frame`` maps frame coordinates to camera coordinates (identity: the camera's own axes). A
    similarity (``sim3``) is drawn with its scale, so a unit-diagonal canonical frame gets axes of length
    ``length * s``. Returns the drawn lines (notebook 01).
    """
    T = np.eye(4) if T_cam_frame is None else np.asarray(T_cam_frame, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"draw_axes_3d: T_cam_frame must be 4x4, got {T.shape}")
    origin = T[:3, 3]
    tips = origin + (T[:3, :3] * length).T  # (3, 3): one axis tip per row
    o = camera_to_plot(origin[None])[0]
    lines = []
    for tip, color in zip(camera_to_plot(tips), AXIS_COLORS):
        lines += ax.plot(*np.stack([o, tip], axis=1), color=color, lw=lw)
    if label:
        ax.text(*o, f" {label}", fontsize=8)
    return lines


def frustum_corners(K, width: int, height: int, depth: float) -> np.ndarray:
    """Camera-frame corners (4, 3) of the image rectangle pushed out to ``depth`` metres (notebook 01)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"frustum_corners: K must be 3x3, got {K.shape}")
    # outer edges of the corner pixels (pixel centres are at integers, so edges at -0.5 and W - 0.5)
    uv = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]])
    rays = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(4)], axis=1)
    return rays * depth  # (4, 3)


def draw_camera_frustum_3d(ax, K, width: int, height: int, depth: float = 0.2, color: str = "0.3",
                           axes_length: float | None = None):
    """Draw the camera at the origin as a pyramid: its centre, its image rectangle at ``depth`` metres and
    its axes. The top edge of the image (row 0) is drawn thicker so the image's "up" is visible (notebook 01)."""
    corners = camera_to_plot(frustum_corners(K, width, height, depth))  # (4, 3)
    o = np.zeros(3)
    lines = []
    for c in corners:
        lines += ax.plot(*np.stack([o, c], axis=1), color=color, lw=0.8)
    ring = np.vstack([corners, corners[:1]])
    lines += ax.plot(*ring.T, color=color, lw=0.8)
    lines += ax.plot(*corners[:2].T, color=color, lw=2.5)  # top edge of the image
    lines += draw_axes_3d(ax, None, length=axes_length or depth * 0.6, label="camera")
    return lines


def plot_point_cloud_views(points, colors=None, views=DEFAULT_VIEWS, K=None, image_size=None,
                           frames=(), max_points: int = 15000, point_size: float = 1.5,
                           frustum_depth: float = 0.15, titles=None, figsize=(11.0, 5.0)):
    """A figure with one 3D subplot per viewpoint of a camera-frame point cloud (N, 3) (notebook 01).

    ``colors``: (N, 3) floats in [0, 1] or uint8, or None for a depth colouring. ``views``: (elevation,
    azimuth) pairs in degrees. With ``K`` and ``image_size = (width, height)`` the camera is drawn too.
    ``frames``: ``(T_cam_frame, label, length)`` tuples drawn with :func:`draw_axes_3d`. At most
    ``max_points`` points are drawn (an even stride through the cloud, so the figure is deterministic).
    """
    p = _points(points)
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != p.shape:
            raise ValueError(f"plot_point_cloud_views: colors must have shape {p.shape}, got {colors.shape}")
        colors = colors / 255.0 if colors.dtype == np.uint8 else colors.astype(np.float64)
    stride = max(1, int(np.ceil(len(p) / max_points)))
    q = camera_to_plot(p[::stride])
    c = colors[::stride] if colors is not None else p[::stride, 2]
    fig = plt.figure(figsize=figsize)
    for i, (elev, azim) in enumerate(views):
        ax = fig.add_subplot(1, len(views), i + 1, projection="3d")
        ax.scatter(*q.T, c=c, s=point_size, depthshade=False, cmap=None if colors is not None else "viridis")
        if K is not None:
            if image_size is None:
                raise ValueError("plot_point_cloud_views: image_size=(width, height) is needed with K")
            draw_camera_frustum_3d(ax, K, *image_size, depth=frustum_depth)
        for T, label, length in frames:
            draw_axes_3d(ax, T, length=length, label=label)
        set_axes_equal(ax)
        label_axes_3d(ax)
        ax.view_init(elev=elev, azim=azim)
        ax.tick_params(labelsize=7)
        ax.locator_params(nbins=5)
        ax.set_title(titles[i] if titles else f"view {i + 1}: elev {elev:.0f}, azim {azim:.0f}", fontsize=9)
    fig.tight_layout()
    return fig


def show_depth(ax, depth, title: str = "depth (m)", cmap: str = "viridis", colorbar: bool = True):
    """Show a metric depth image (H, W) with a colourbar in metres; missing depth (0) is drawn white."""
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"show_depth: expected depth of shape (H, W), got {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    shown = np.ma.masked_where(~valid, d)
    cm = plt.get_cmap(cmap).copy()
    cm.set_bad("white")
    vmin, vmax = (d[valid].min(), d[valid].max()) if valid.any() else (0.0, 1.0)
    im = ax.imshow(shown, cmap=cm, vmin=vmin, vmax=vmax)
    ax.set_title(title, fontsize=10)
    ax.set_axis_off()
    if colorbar:
        ax.figure.colorbar(im, ax=ax, fraction=0.036, pad=0.02).ax.tick_params(labelsize=7)
    return im


def label_image_to_rgb(labels) -> np.ndarray:
    """Colour an integer label image (H, W): 0 black, label i a fixed colour from matplotlib's tab10."""
    lab = np.asarray(labels)
    if lab.ndim != 2 or not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"label_image_to_rgb: expected an integer (H, W) image, got {lab.dtype} {lab.shape}")
    palette = np.array(plt.get_cmap("tab10").colors)  # (10, 3)
    out = palette[(lab - 1) % 10]  # (H, W, 3)
    out[lab <= 0] = 0.0
    return out


def show_labels(ax, labels, names=None, title: str = "labels"):
    """Show a label image with a small legend (``names[i]`` for label i + 1, optional)."""
    ax.imshow(label_image_to_rgb(labels), interpolation="nearest")
    ax.set_title(title, fontsize=10)
    ax.set_axis_off()
    if names:
        palette = plt.get_cmap("tab10").colors
        handles = [mpatches.Patch(color=palette[i % 10], label=f"{i + 1}: {n}") for i, n in enumerate(names)]
        ax.legend(handles=handles, fontsize=7, loc="lower right", framealpha=0.8)


def show_rgbd(rgb, depth, labels=None, names=None, figsize=None, titles=("rgb", "depth (m)", "labels")):
    """A row of panels: colour, depth with a colourbar and (optionally) labels (notebook 01). Returns the figure."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"show_rgbd: expected rgb of shape (H, W, 3), got {rgb.shape}")
    n = 2 if labels is None else 3
    fig, axes = plt.subplots(1, n, figsize=figsize or (4.2 * n, 3.4))
    axes[0].imshow(rgb)
    axes[0].set_title(titles[0], fontsize=10)
    axes[0].set_axis_off()
    show_depth(axes[1], depth, title=titles[1])
    if labels is not None:
        show_labels(axes[2], labels, names=names, title=titles[2])
    fig.tight_layout()
    return fig


def draw_box_2d(ax, uv, edges=None, color: str = "yellow", lw: float = 1.5):
    """Draw a projected 3D box: ``uv`` (8, 2) pixel corners in :func:`csnap_lib.geometry.box_corners` order."""
    uv = np.asarray(uv, dtype=np.float64)
    if uv.shape != (8, 2):
        raise ValueError(f"draw_box_2d: expected 8 projected corners (8, 2), got {uv.shape}")
    lines = []
    for i, j in edges or BOX_EDGES:
        lines += ax.plot(uv[[i, j], 0], uv[[i, j], 1], color=color, lw=lw)
    return lines


def draw_axes_2d(ax, K, T_cam_frame, length: float = 0.1, lw: float = 2.5):
    """Project the x, y, z axes (red, green, blue) of a frame posed by ``T_cam_frame`` onto an image axes.

    As in :func:`draw_axes_3d`, a similarity pose scales the axes by its ``s``.
    """
    T = np.asarray(T_cam_frame, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"draw_axes_2d: T_cam_frame must be 4x4, got {T.shape}")
    pts = np.vstack([T[:3, 3], T[:3, 3] + (T[:3, :3] * length).T])  # (4, 3): origin, x tip, y tip, z tip
    uv = project(pts, K)
    lines = []
    for k, color in enumerate(AXIS_COLORS):
        lines += ax.plot(uv[[0, k + 1], 0], uv[[0, k + 1], 1], color=color, lw=lw)
    return lines


def pinhole_side_view(ax, f: float, point_yz, image_half_height: float | None = None):
    """The pinhole camera seen from its side (the y-z plane): centre, image plane at distance ``f`` and the ray
    to a point ``(y, z)``, with the similar triangles that give ``v - c_y = f y / z`` (notebook 01).

    Units are arbitrary (draw ``f`` in the same units as the point). The image plane is drawn in front of
    the centre, as is usual in computer vision. Returns the image-plane coordinate ``f y / z``.
    """
    y, z = map(float, point_yz)
    if z <= 0:
        raise ValueError(f"pinhole_side_view: the point must be in front of the camera (z > 0), got z={z}")
    y_img = f * y / z
    h = image_half_height or 1.3 * max(abs(y_img), 0.3 * f)
    # optical axis
    ax.plot([0, z * 1.1], [0, 0], color="0.6", lw=0.8, ls="--")
    ax.plot([f, f], [-h, h], color="0.2", lw=2)  # image plane
    ax.plot([0, z], [0, y], color="tab:orange", lw=1.5)  # the ray
    ax.plot([z, z], [0, y], color="tab:orange", lw=0.8, ls=":")
    ax.plot([f], [y_img], "o", color="tab:red", ms=6)
    ax.plot([z], [y], "o", color="tab:orange", ms=7)
    ax.plot([0], [0], "ks", ms=6)
    pts = dict(textcoords="offset points", fontsize=9)
    ax.annotate("camera centre", (0, 0), xytext=(-10, 14), **pts)
    ax.annotate("image plane (z = f)", (f, -h), xytext=(4, -4), **pts)
    ax.annotate(r"$f\,y/z$", (f, y_img), xytext=(6, -12), color="tab:red", **pts)
    ax.annotate(r"point $(y, z)$", (z, y), xytext=(-20, 10), color="tab:orange", **pts)
    ax.annotate(r"$f$", (f / 2, 0), xytext=(0, -12), **pts)
    ax.set_xlabel("z (forward)")
    ax.set_ylabel("y (down is positive)")
    ax.invert_yaxis()  # OpenCV: y grows downwards, as in the image
    ax.set_aspect("equal", adjustable="datalim")
    return y_img
