"""Pictures of canonical meshes and point clouds: static matplotlib images and offline meshcat views.

Introduced in notebook ``02`` (procedural objects). The canonical frame is y up; matplotlib's 3D axes are z
up, so every function here draws the canonical point ``(x, y, z)`` at plot coordinates ``(x, -z, y)`` (a
proper rotation: handedness is kept). With the default view the object's front (+z) faces the reader.

The meshcat view is built without any server: the scene commands are packed with msgpack, embedded as
``data:`` URLs next to meshcat's bundled ``main.min.js``, and shown in an ``<iframe srcdoc=...>``. It works
offline and from a saved notebook; each view weighs about 0.9 MB (the three.js viewer), so use one per
notebook.
"""

from __future__ import annotations

import base64
from pathlib import Path

import matplotlib.pyplot as plt
import meshcat
import meshcat.geometry as mcg
import numpy as np
import umsgpack
from IPython.display import HTML
from matplotlib.colors import to_rgb
from meshcat.commands import SetObject, SetTransform
from meshcat.path import Path as MPath
from mpl_toolkits.mplot3d.art3d import Poly3DCollection
from trimesh.remesh import subdivide_to_size

from ..geometry import BOX_EDGES, CLASS_NAMES, box_corners
from ..shapes import STYLE_RANGES, param_space

CATEGORY_COLORS = {
    0: "#9e9e9e",  # distractor
    1: "#4caf50",  # bottle
    2: "#ff9800",  # bowl
    3: "#546e7a",  # camera
    4: "#e53935",  # can
    5: "#90a4ae",  # laptop
    6: "#1e88e5",  # mug
}
PART_COLORS = {"handle": "#0d47a1", "lens": "#263238", "screen": "#212121", "keyboard": "#37474f",
               "grip": "#37474f", "viewfinder": "#455a64", "button": "#b71c1c", "hinge": "#424242"}
AXIS_COLORS = ("#d62728", "#2ca02c", "#1f77b4")  # x red, y green, z blue
# canonical frame, from front-top-right
_LIGHT = np.array([0.4, 0.8, 0.6]) / np.linalg.norm([0.4, 0.8, 0.6])


def to_plot(points) -> np.ndarray:
    """Canonical (N, 3) -> matplotlib 3D coordinates (N, 3): ``(x, y, z) -> (x, -z, y)`` (notebook 02)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=-1)


def _rgb(color) -> np.ndarray:
    return np.asarray(to_rgb(color))


def _parts_of(obj) -> dict:
    """name -> mesh for a Shape, a dict of meshes or a single trimesh."""
    if hasattr(obj, "parts") and hasattr(obj, "mesh"):
        return dict(obj.parts) if obj.parts else {"body": obj.mesh}
    if isinstance(obj, dict):
        return dict(obj)
    return {"body": obj}


def new_axes(fig, pos, elev: float = 22.0, azim: float = -62.0, lim: float = 0.5):
    """A bare 3D axes with equal scale (a cube of half-size ``lim``) and no panes or ticks (notebook 02)."""
    ax = fig.add_subplot(*pos, projection="3d") if isinstance(pos, tuple) else fig.add_subplot(pos,
                                                                                              projection="3d")
    style_axes(ax, elev=elev, azim=azim, lim=lim)
    return ax


def style_axes(ax, elev: float = 22.0, azim: float = -62.0, lim: float = 0.5, axis_off: bool = True):
    """Equal aspect, fixed limits ``[-lim, lim]^3`` and a chosen view on a 3D axes (notebook 02)."""
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_zlim(-lim, lim)
    ax.set_box_aspect((1, 1, 1), zoom=1.25)
    ax.view_init(elev=elev, azim=azim)
    ax.set_proj_type("ortho")
    if axis_off:
        ax.set_axis_off()
    return ax


DECAL_PARTS = ("screen", "keyboard")  # thin plates lying on another part: drawn after it


def _face_normals(tri) -> np.ndarray:
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def plot_mesh(ax, obj, color=None, alpha: float = 1.0, part_colors: bool = True, cull: bool = True,
              max_edge: float = 0.06):
    """Draw a Shape, a dict of part meshes or a trimesh on a 3D axes, flat-shaded by a fixed light (notebook 02).

    matplotlib has no z-buffer: it paints whole polygons sorted by depth. To keep that honest, faces
    turned away from the viewer are skipped (``cull``; right for closed parts seen from outside), long
    faces are split to ``max_edge``, and thin decals (screen, keyboard) are painted last. Set the view
    (``style_axes``) before calling: culling uses it.
    """
    class_id = getattr(obj, "class_id", 0)
    base = _rgb(color if color is not None else CATEGORY_COLORS.get(class_id, "#9e9e9e"))
    el, az = np.radians(ax.elev), np.radians(ax.azim)
    eye = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])  # towards the viewer
    layers = {0: ([], []), 1: ([], [])}
    for name, m in _parts_of(obj).items():
        c = _rgb(PART_COLORS[name]) if (part_colors and name in PART_COLORS) else base
        v, f = subdivide_to_size(np.asarray(m.vertices), np.asarray(m.faces), max_edge=max_edge, max_iter=6)
        tri = v[f]  # (F, 3, 3) canonical
        n = _face_normals(tri)
        front = to_plot(n) @ eye > 0 if cull else np.ones(len(n), bool)
        shade = 0.35 + 0.65 * np.clip(n[front] @ _LIGHT, 0.0, 1.0) + 0.15 * np.clip(n[front] @ -_LIGHT, 0, 1)
        tris, cols = layers[int(name in DECAL_PARTS)]
        cols.append(np.clip(c[None, :] * shade[:, None], 0, 1))
        tris.append(to_plot(tri[front].reshape(-1, 3)).reshape(-1, 3, 3))  # (F', 3, 3) plot coordinates
    ax.computed_zorder = False  # layers are painted in order: object, decals, then frames and labels
    out = []
    for z, (tris, cols) in layers.items():
        if not tris:
            continue
        fc = np.concatenate(cols)
        coll = Poly3DCollection(np.concatenate(tris), facecolors=fc, edgecolors="none", linewidths=0.0,
                                antialiased=False, alpha=alpha, zorder=1 + z)  # no AA: no seams, small PNGs
        ax.add_collection3d(coll)
        out.append(coll)
    return out


def plot_points(ax, points, color=None, s: float = 1.0, depth_shade: bool = True, **kw):
    """Scatter canonical points (N, 3) on a 3D axes (colour by height when ``color`` is None; notebook 02)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    q = to_plot(p)
    c = p[:, 1] if color is None else color
    return ax.scatter(q[:, 0], q[:, 1], q[:, 2], c=c, s=s, cmap="viridis" if color is None else None,
                      depthshade=depth_shade, linewidths=0, **kw)


def draw_frame(ax, length: float = 0.45, origin=(0.0, 0.0, 0.0), labels: bool = True, lw: float = 2.0):
    """Draw the canonical axes x (red), y (green, up) and z (blue, front) as arrows from ``origin`` (notebook 02)."""
    o = np.asarray(origin, dtype=np.float64)
    for i, (name, col) in enumerate(zip("xyz", AXIS_COLORS, strict=True)):
        e = np.zeros(3)
        e[i] = length
        a, b = to_plot(o)[0], to_plot(o + e)[0]
        ax.quiver(a[0], a[1], a[2], *(b - a), color=col, lw=lw, arrow_length_ratio=0.15, zorder=5)
        if labels:
            ax.text(*(a + 1.12 * (b - a)), name, color=col, fontsize=9, fontweight="bold", zorder=6)


def draw_bbox(ax, size, center=(0.0, 0.0, 0.0), color: str = "k", lw: float = 0.8, ls: str = "--"):
    """Draw an axis-aligned box of extents ``size`` (canonical frame) as 12 edges (notebook 02)."""
    corners = box_corners(size) + np.asarray(center, dtype=np.float64)
    q = to_plot(corners)
    for i, j in BOX_EDGES:
        ax.plot(*q[[i, j]].T, color=color, lw=lw, ls=ls, zorder=4)


def shape_grid(shapes, ncols: int = 6, kind: str = "mesh", titles=None, cell: float = 1.9,
               elev: float = 22.0, azim: float = -62.0, frame: bool = False, bbox: bool = False,
               point_size: float = 0.6, suptitle: str | None = None):
    """A figure of many shapes (meshes or point samples), one small 3D axes each (notebook 02)."""
    if kind not in ("mesh", "points"):
        raise ValueError(f"shape_grid: kind must be 'mesh' or 'points', got {kind!r}")
    shapes = list(shapes)
    if not shapes:
        raise ValueError("shape_grid: got no shapes")
    nrows = int(np.ceil(len(shapes) / ncols))
    fig = plt.figure(figsize=(cell * ncols, cell * nrows))
    for i, sh in enumerate(shapes):
        ax = new_axes(fig, (nrows, ncols, i + 1), elev=elev, azim=azim)
        if kind == "mesh":
            plot_mesh(ax, sh)
        else:
            plot_points(ax, sh.points, s=point_size)
        if frame:
            draw_frame(ax, length=0.35, labels=False, lw=1.2)
        if bbox:
            draw_bbox(ax, sh.size, lw=0.6)
        t = titles[i] if titles is not None else f"{CLASS_NAMES[sh.class_id]} {sh.seed}"
        ax.set_title(t, fontsize=8, pad=0)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.93 if suptitle else 0.97, wspace=0, hspace=0.08)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    return fig


def show_shape(shape, views=((22.0, -62.0), (0.0, -90.0), (90.0, -90.0)), points: bool = True,
               frame: bool = True, cell: float = 2.6, title: str | None = None):
    """One shape from several views (3/4, front, top) plus its point sample: the explorer's picture (notebook 02)."""
    n = len(views) + int(points)
    fig = plt.figure(figsize=(cell * n, cell))
    names = {(22.0, -62.0): "3/4 view", (0.0, -90.0): "front (+z)", (90.0, -90.0): "top (+y)"}
    for i, (el, az) in enumerate(views):
        ax = new_axes(fig, (1, n, i + 1), elev=el, azim=az)
        plot_mesh(ax, shape)
        if frame:
            draw_frame(ax, length=0.35, labels=True, lw=1.2)
        draw_bbox(ax, shape.size, lw=0.5)
        ax.set_title(names.get((el, az), f"elev {el:g}, azim {az:g}"), fontsize=8, pad=0)
    if points:
        ax = new_axes(fig, (1, n, n), elev=views[0][0], azim=views[0][1])
        plot_points(ax, shape.points, s=0.8)
        ax.set_title(f"{len(shape.points)} surface points", fontsize=8, pad=0)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.8 if title else 0.92, wspace=0)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def plot_profiles(ax, profiles, labels=None, colors=None, spacing: float | None = None):
    """Draw closed (radius, height) profiles (N, 2) with their mirror image, as a lathe would see them (notebook 02).

    With ``spacing`` the profiles stand side by side (profile ``i`` around x = ``i * spacing``), labelled
    above; without it they overlap around one axis, with a legend.
    """
    for i, prof in enumerate(profiles):
        p = np.asarray(prof, dtype=np.float64)
        x0 = 0.0 if spacing is None else i * spacing
        c = None if colors is None else colors[i]
        lab = None if (labels is None or spacing is not None) else labels[i]
        line, = ax.plot(x0 + p[:, 0], p[:, 1], "-", lw=1.5, color=c, label=lab)
        ax.plot(x0 - p[:, 0], p[:, 1], "-", lw=0.8, color=line.get_color(), alpha=0.35)
        ax.plot(x0 + p[:, 0], p[:, 1], ".", ms=3, color=line.get_color())
        ax.axvline(x0, color="k", lw=0.5, ls=":")
        if spacing is not None and labels is not None:
            ax.text(x0, p[:, 1].max() * 1.04, labels[i], ha="center", va="bottom", fontsize=8)
    top = max(np.asarray(p)[:, 1].max() for p in profiles)
    ax.set_ylim(-0.05 * top, 1.18 * top)
    ax.set_aspect("equal")
    ax.set_xlabel("radius (each profile about its own axis)" if spacing is not None else "radius")
    ax.set_ylabel("height (y)")
    if labels is not None and spacing is None:
        ax.legend(fontsize=7, loc="best")


def param_table(class_id: int) -> str:
    """A markdown table of a category's parameters: the full slider range and, per style, the sampled range (notebook 02)."""
    space = param_space(class_id)
    styles = STYLE_RANGES.get(class_id, {})
    head = ["parameter", "range"] + [f"`{st}`" for st in styles]
    rows = []
    for name, rg in space.items():
        if isinstance(rg[0], str):
            rows.append([f"`{name}`", ", ".join(rg)] + [""] * len(styles))
            continue
        sub = [f"[{styles[st][name][0]:.3g}, {styles[st][name][1]:.3g}]" for st in styles]
        rows.append([f"`{name}`", f"[{rg[0]:.3g}, {rg[1]:.3g}]"] + sub)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


# ============================================================================================== meshcat
def _hex(color) -> int:
    r, g, b = (np.clip(_rgb(color), 0, 1) * 255).round().astype(int)
    return int(r) << 16 | int(g) << 8 | int(b)


def meshcat_scene_commands(objects, spacing: float = 1.15, frames: bool = True, points: bool = False) -> list:
    """The meshcat commands (``SetObject`` / ``SetTransform``) of a row of objects, without any server (notebook 02).

    ``objects`` holds Shapes (or trimeshes); they are placed side by side along x, standing on the grid.
    Meshcat is z up, so each object gets the rotation canonical ``(x, y, z) -> (x, -z, y)``.
    """
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # canonical (y up) -> meshcat (z up)
    cmds = []
    objects = list(objects)
    for i, obj in enumerate(objects):
        label = f"{i:02d}_{CLASS_NAMES[getattr(obj, 'class_id', 0)]}"
        root = ("meshcat", "objects", label)
        base = CATEGORY_COLORS.get(getattr(obj, "class_id", 0), "#9e9e9e")
        lo = min(m.bounds[0][1] for m in _parts_of(obj).values())
        for name, m in _parts_of(obj).items():
            col = PART_COLORS.get(name, base)
            geom = mcg.TriangularMeshGeometry(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32))
            cmds.append(SetObject(geom, mcg.MeshLambertMaterial(color=_hex(col)), MPath(root + (name,))))
        if points and hasattr(obj, "points"):
            pts = np.asarray(obj.points, np.float32).T  # (3, N)
            cmds.append(SetObject(mcg.PointsGeometry(pts, color=np.tile([[0.1], [0.1], [0.1]], pts.shape[1])
                                                   .astype(np.float32)),
                                  mcg.PointsMaterial(size=0.01), MPath(root + ("points",))))
        if frames:
            cmds.append(SetObject(mcg.triad(0.4), path=MPath(root + ("frame",))))
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = [(i - (len(objects) - 1) / 2) * spacing, 0.0, -lo]
        cmds.append(SetTransform(T, MPath(root)))
    return cmds


def meshcat_html(objects, spacing: float = 1.15, frames: bool = True, points: bool = False) -> str:
    """A self-contained HTML page (str) with an interactive meshcat view of ``objects`` (notebook 02).

    No server process, no network: the commands are embedded as base64 msgpack next to meshcat's bundled
    ``main.min.js`` (the same page meshcat's ``Visualizer.static_html()`` asks its server for).
    """
    return meshcat_page(meshcat_scene_commands(objects, spacing=spacing, frames=frames, points=points))


def meshcat_page(commands, title: str = "MeshCat") -> str:
    """A self-contained HTML page that replays meshcat ``commands`` in meshcat's bundled viewer (no server)."""
    js = (Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js").read_text(encoding="utf-8")
    calls = []
    for cmd in commands:
        blob = base64.b64encode(umsgpack.packb(cmd.lower())).decode("ascii")
        calls.append(f'fetch("data:application/octet-binary;base64,{blob}").then(r => r.arrayBuffer())'
                     f'.then(b => viewer.handle_command_bytearray(new Uint8Array(b)));')
    return (f"<!DOCTYPE html>\n<html><head><meta charset=utf-8><title>{title}</title></head><body>"
            '<div id="meshcat-pane"></div>\n<script>' + js + "</script>\n<script>\n"
            'var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));\n'
            + "\n".join(calls) + "\n</script>"
            "<style>body {margin: 0;} #meshcat-pane {width: 100vw; height: 100vh; overflow: hidden;}</style>"
            "</body></html>")


def meshcat_iframe(html: str, height: int = 420):
    """Wrap a static meshcat page in an ``<iframe srcdoc>`` for display in a notebook (no server)."""
    srcdoc = html.replace("&", "&amp;").replace('"', "&quot;")
    return HTML(f'<div style="height: {int(height)}px; width: 100%; overflow: hidden; resize: both">'
                f'<iframe srcdoc="{srcdoc}" style="width: 100%; height: 100%; border: none"></iframe></div>')
