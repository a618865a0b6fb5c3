"""Offline 3D views in notebooks: several meshcat scenes in one small page (notebooks 01, 03, 04 and 08).

A view is one ``<iframe srcdoc=...>`` that needs no server and no network. It holds:

- **one** copy of meshcat's bundled viewer (``main.min.js``, three.js included), gzip-compressed and
  base64-encoded (about 0.29 MB instead of 0.85 MB); the browser unpacks it with ``DecompressionStream``;
- the scenes, each a list of meshcat commands packed with msgpack (base64);
- a row of buttons when there are several scenes: a click deletes ``/meshcat`` and replays that scene.

So a notebook shows all its 3D scenes in **one** view with a selector, and carries the viewer once.
Every scene is drawn in the camera frame (x right, y down, z forward), turned so that meshcat's z is up
(the camera's -y) and shifted so the scene's centre sits at the origin, where the orbit controls turn.
The viewer's own camera starts a little above the real camera, so the first picture looks like the image.

Build the commands with :func:`points`, :func:`lines`, :func:`boxes` and :func:`frame` (or the scene
builders below), then show them with :func:`show` (``{"name": commands, ...}`` in, an ``IPython`` HTML
out), or get the page itself with :func:`page_html`.
"""

from __future__ import annotations

import base64
import functools
import gzip
import html
import json
from pathlib import Path

import meshcat
import meshcat.geometry as mcg
import numpy as np
import umsgpack
from IPython.display import HTML
from matplotlib.colors import to_rgb
from meshcat.commands import Delete, SetObject, SetProperty, SetTransform
from meshcat.path import Path as MPath

from .. import geometry
from .frames import frustum_corners
from .images import CLASS_COLORS
from .scene3d import ground_truth_points

# camera frame (x right, y down, z forward) -> meshcat (z up): (x, y, z) -> (x, z, -y)
CAMERA_TO_MESHCAT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@functools.lru_cache(maxsize=1)
def viewer_script_b64() -> str:
    """meshcat's bundled viewer script, gzip-compressed and base64-encoded (an ASCII str, about 0.29 MB)."""
    js = (Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js").read_bytes()
    return base64.b64encode(gzip.compress(js, compresslevel=9, mtime=0)).decode("ascii")


def _rgb(color) -> np.ndarray:
    return np.asarray(to_rgb(color), np.float32)


def _hex(color) -> int:
    r, g, b = (np.clip(_rgb(color), 0, 1) * 255).round().astype(int)
    return int(r) << 16 | int(g) << 8 | int(b)


def _path(name: str):
    parts = tuple(p for p in name.split("/") if p)
    if not parts:
        raise ValueError("a meshcat path needs at least one name, got an empty string")
    return MPath(("meshcat",) + parts)


def _xyz(points, what: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float32)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"{what}: expected finite points of shape (N, 3), got shape {p.shape}")
    return p


def thin(points, max_points: int, *others):
    """Every k-th row of ``points (N, ...)`` (and of each array in ``others``) so that at most ``max_points`` remain."""
    if max_points < 1:
        raise ValueError(f"thin: max_points must be at least 1, got {max_points}")
    step = max(1, -(-len(points) // max_points))
    out = (np.asarray(points)[::step],) + tuple(np.asarray(o)[::step] for o in others)
    return out if others else out[0]


def points(name: str, pts, color="k", size: float = 0.005, max_points: int = 4000):
    """A ``SetObject`` command of a point cloud (camera frame, metres) at ``/meshcat/<name>``.

    ``color`` is one matplotlib colour or an (N, 3) array of RGB values in [0, 1] (uint8 is scaled); the cloud
    is thinned to at most ``max_points`` points (every k-th) to keep the notebook small."""
    p = _xyz(pts, "points")
    if isinstance(color, str) or np.ndim(color) == 1:
        c = np.tile(_rgb(color), (len(p), 1))
    else:
        c = np.asarray(color)
        c = (c / 255.0 if c.dtype == np.uint8 else c).astype(np.float32)
        if c.shape != p.shape:
            raise ValueError(f"points: colours must be (N, 3) like the points {p.shape}, got {c.shape}")
    p, c = thin(p, max_points, c)
    return SetObject(mcg.PointsGeometry(p.T.copy(), color=c.T.copy()), mcg.PointsMaterial(size=size), _path(name))


def lines(name: str, segments, color="k"):
    """A ``SetObject`` command of line segments ``(E, 2, 3)`` (camera frame, metres) at ``/meshcat/<name>``."""
    s = np.asarray(segments, dtype=np.float32)
    if s.ndim != 3 or s.shape[1:] != (2, 3):
        raise ValueError(f"lines: expected segments of shape (E, 2, 3), got {s.shape}")
    pos = s.reshape(-1, 3).T.copy()  # (3, 2E)
    return SetObject(mcg.LineSegments(mcg.PointsGeometry(pos), mcg.LineBasicMaterial(color=_hex(color))), path=_path(name))


def box_segments(corners) -> np.ndarray:
    """The 12 edges ``(12, 2, 3)`` of a box from its 8 corners ``(8, 3)`` in ``geometry.box_corners`` order."""
    c = np.asarray(corners, dtype=np.float64)
    if c.shape != (8, 3):
        raise ValueError(f"box_segments: expected corners of shape (8, 3), got {c.shape}")
    return np.stack([c[[i, j]] for i, j in geometry.BOX_EDGES])


def boxes(name: str, corner_sets, color="k"):
    """One ``SetObject`` command drawing several 3D boxes (each ``(8, 3)`` corners, camera frame)."""
    segs = [box_segments(c) for c in corner_sets]
    return lines(name, np.concatenate(segs) if segs else np.zeros((0, 2, 3)), color=color)


def frame(name: str, T_cam_frame, length: float = 0.05) -> list:
    """The commands of a frame's axes (x red, y green, z blue) drawn at the pose ``T_cam_frame`` (4x4)."""
    T = np.asarray(T_cam_frame, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"frame: expected a 4x4 pose, got {T.shape}")
    o = T[:3, 3]
    cmds = []
    for axis, col in zip(range(3), ("#d62728", "#2ca02c", "#1f77b4"), strict=True):
        tip = o + length * T[:3, axis] / max(np.linalg.norm(T[:3, axis]), 1e-12)
        cmds.append(lines(f"{name}/{'xyz'[axis]}", [[o, tip]], color=col))
    return cmds


def frustum_segments(K, width: int, height: int, depth: float = 0.2) -> np.ndarray:
    """The 8 edges ``(8, 2, 3)`` of the camera pyramid: centre to the image corners at ``depth``, and the rectangle."""
    c = frustum_corners(K, width, height, depth)  # (4, 3)
    o = np.zeros(3)
    return np.stack([[o, c[i]] for i in range(4)] + [[c[i], c[(i + 1) % 4]] for i in range(4)])


def _centre_and_camera(commands_points: list) -> tuple[np.ndarray, np.ndarray]:
    """(4x4 transform camera frame -> centred meshcat frame, viewer camera position in three.js's y-up frame)."""
    allp = np.concatenate(commands_points) if commands_points else np.zeros((1, 3))
    c = 0.5 * (allp.min(axis=0) + allp.max(axis=0))  # centre of the scene's bounding box, camera frame
    T = np.eye(4)
    T[:3, :3] = CAMERA_TO_MESHCAT
    T[:3, 3] = -CAMERA_TO_MESHCAT @ c
    cam = -CAMERA_TO_MESHCAT @ c  # where the real camera is, in the centred meshcat frame (z up)
    # a little above it
    cam = cam + np.array([0.0, 0.0, 0.35 * np.linalg.norm(c)])
    return T, np.array([cam[0], cam[2], -cam[1]])  # meshcat world (z up) -> the rotated camera node (y up)


def finish_scene(commands: list, centre_points=None) -> list:
    """A scene's full command list: clear ``/meshcat``, the ``commands``, then the turn to z up, the
    centring (on the bounding box of ``centre_points``, a list of (N, 3) arrays, camera frame), the
    viewer's starting camera, and a light background without meshcat's grid and axes."""
    T, cam = _centre_and_camera(list(centre_points or []))
    return ([Delete(MPath(("meshcat",)))] + list(commands)
            + [SetTransform(T, MPath(("meshcat",))),
               SetProperty("position", [float(v) for v in cam], MPath(("Cameras", "default", "rotated", "<object>"))),
               SetProperty("visible", False, MPath(("Grid",))), SetProperty("visible", False, MPath(("Axes",))),
               SetProperty("top_color", [1.0, 1.0, 1.0], MPath(("Background",))),
               SetProperty("bottom_color", [0.85, 0.87, 0.9], MPath(("Background",)))])


def _pack(cmd) -> str:
    return base64.b64encode(umsgpack.packb(cmd.lower())).decode("ascii")


_PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{title}</title>
<style>html, body {{margin: 0; height: 100%; overflow: hidden; font: 12px sans-serif; background: #fff}}
#meshcat-pane {{width: 100vw; height: 100vh; overflow: hidden}}
#bar {{position: absolute; left: 6px; top: 6px; z-index: 10}}
#bar button {{margin: 0 3px 3px 0; padding: 2px 7px; border: 1px solid #888; border-radius: 3px; background: #f4f4f4;
  cursor: pointer; font: 12px sans-serif}}
#bar button.on {{background: #333; color: #fff}}
#note {{position: absolute; left: 6px; bottom: 4px; z-index: 10; color: #555}}</style></head>
<body><div id="bar"></div><div id="meshcat-pane"></div><div id="note">{note}</div>
<script>
const VIEWER_GZ_B64 = "{viewer}";
const SCENES = {scenes};
function bytes(b64) {{
  const s = atob(b64), a = new Uint8Array(s.length);
  for (let i = 0; i < s.length; i++) a[i] = s.charCodeAt(i);
  return a;
}}
async function boot() {{
  const unzip = new Blob([bytes(VIEWER_GZ_B64)]).stream().pipeThrough(new DecompressionStream("gzip"));
  const tag = document.createElement("script");
  tag.textContent = await new Response(unzip).text();
  document.head.appendChild(tag);  // defines MeshCat
  const viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
  const bar = document.getElementById("bar"), buttons = [];
  function show(k) {{
    for (const b of SCENES[k][1]) viewer.handle_command_bytearray(bytes(b));
    buttons.forEach((btn, j) => btn.classList.toggle("on", j === k));
  }}
  if (SCENES.length > 1) SCENES.forEach(([name], k) => {{
    const btn = document.createElement("button");
    btn.textContent = name; btn.onclick = () => show(k); bar.appendChild(btn); buttons.push(btn);
  }});
  show(0);
}}
boot().catch(e => {{ document.getElementById("note").textContent = "3D view failed: " + e; }});
</script></body></html>
"""


def page_html(scenes: dict, title: str = "3D view", note: str = "drag: rotate, scroll: zoom, right-drag: pan") -> str:
    """A self-contained HTML page (str): one compressed copy of meshcat's viewer and every scene of ``scenes``.

    ``scenes`` maps a button label to a list of meshcat commands (best made with :func:`finish_scene`, which
    clears the previous scene first). The page loads nothing from a network and needs no server."""
    if not scenes:
        raise ValueError("page_html: got no scenes")
    packed = [[str(name), [_pack(c) for c in cmds]] for name, cmds in scenes.items()]
    return _PAGE.format(title=html.escape(title), note=html.escape(note), viewer=viewer_script_b64(),
                        scenes=json.dumps(packed))


def show(scenes: dict, height: int = 420, title: str = "3D view"):
    """An ``IPython.display.HTML`` iframe of :func:`page_html` for a notebook cell (notebooks 01, 03, 04, 08).

    Use one call per notebook: put all the notebook's scenes in ``scenes`` and the viewer is stored once."""
    srcdoc = html.escape(page_html(scenes, title=title), quote=True)
    return HTML(f'<div class="csnap-3d"><iframe srcdoc="{srcdoc}" style="width: 100%; height: {int(height)}px; '
                'border: 1px solid #ddd"></iframe></div>')


# ============================================================================================== scenes
def point_cloud_scene(pts, colors, K, image_size, frustum_depth: float = 0.2, frames=(), max_points: int = 6000) -> list:
    """A back-projected point cloud (camera frame) with the camera's pyramid and axes, and optional object
    frames ``[(T_cam_obj 4x4, name, length), ...]`` (notebook 01). Returns the scene's commands."""
    w, h = image_size
    cmds = [points("cloud", pts, colors, size=0.008, max_points=max_points),
            lines("camera/pyramid", frustum_segments(K, w, h, frustum_depth), color="0.25")]
    cmds += frame("camera/axes", np.eye(4), length=0.6 * frustum_depth)
    for T, name, length in frames:
        Tn = np.asarray(T, np.float64).copy()
        Tn[:3, :3] /= np.linalg.norm(Tn[:3, :3], axis=0, keepdims=True)  # a Sim(3) pose: draw its axes at unit length
        cmds += frame(f"objects/{name}", Tn, length=0.1 * length)
    return finish_scene(cmds, centre_points=[np.asarray(pts)])


def _object_corners(T, scale, size) -> np.ndarray:
    T = np.asarray(T, np.float64)
    return geometry.canonical_to_camera(geometry.box_corners(size), T[:3, :3], T[:3, 3], scale)


def ground_truth_scene(scene: dict, max_points: int = 6000, axes: bool = True) -> list:
    """A rendered scene's depth as a point cloud in its own colours, with every object's true 3D box in its
    class colour and its canonical axes (notebook 03). ``scene`` is a ``dataset`` scene dict."""
    pts, (v, u) = geometry.depth_to_points(scene["depth"], scene["K"], return_pixels=True)
    cmds = [points("depth_cloud", pts, np.asarray(scene["rgb"])[v, u], size=0.008, max_points=max_points)]
    for i, cid in enumerate(scene["class_ids"]):
        name = f"{i:02d}_{geometry.CLASS_NAMES[int(cid)] if cid > 0 else 'distractor'}"
        col = CLASS_COLORS.get(int(cid), "0.5") if cid > 0 else "0.5"
        cmds.append(boxes(f"boxes/{name}", [_object_corners(scene["T_cam_obj"][i], scene["scales"][i],
                                                            scene["sizes"][i])], color=col))
        if axes and cid > 0:
            T = np.asarray(scene["T_cam_obj"][i], np.float64)
            cmds += frame(f"axes/{name}", T, length=0.5 * float(scene["scales"][i]) * 0.5)
    return finish_scene(cmds, centre_points=[pts])


def reconstruction_pair(inputs, reconstruction, color="tab:blue", gap: float = 1.2, size: float = 0.012) -> list:
    """An encoder input (canonical points) on the left and its reconstruction on the right, ``gap`` apart
    (notebook 04). Canonical y is up; both clouds are shown in the same frame."""
    a, b = _xyz(inputs, "inputs"), _xyz(reconstruction, "reconstruction")
    # canonical (y up, z front) -> camera-like (y down), seen from the front
    to_cam = np.diag([1.0, -1.0, -1.0])
    shift = np.array([gap / 2, 0.0, 0.0])
    pa, pb = a @ to_cam.T - shift, b @ to_cam.T + shift
    pa[:, 2] += 2.0
    pb[:, 2] += 2.0  # 2 m in front of the viewer's starting point
    cmds = [points("input", pa, "0.25", size=size), points("reconstruction", pb, color, size=size)]
    return finish_scene(cmds, centre_points=[pa, pb])


def predictions_scene(detections, scene: dict, max_points: int = 400, observed: bool = True) -> list:
    """Predicted point clouds and boxes (class colours) next to the ground truth (grey surfaces, white boxes)
    and the observed depth (black dots) of a test scene (notebook 08). Each group can be hidden in the
    viewer's scene tree (``predicted``, ``ground_truth``, ``observed``)."""
    cmds, centre = [], []
    for k, d in enumerate(detections):
        p = np.asarray(d.points_cam)
        col = CLASS_COLORS.get(d.class_id, "m")
        cmds.append(points(f"predicted/{k:02d}_{d.class_name}/cloud", p, col, size=0.006, max_points=max_points))
        cmds.append(boxes(f"predicted/{k:02d}_{d.class_name}/box", [_object_corners(geometry.make_pose(d.R, d.t),
                                                                                   d.s, d.size)], color=col))
        centre.append(p)
    gt = [i for i, c in enumerate(scene["class_ids"]) if c > 0]
    for (cid, p), i in zip(ground_truth_points(scene), gt, strict=True):
        name = f"ground_truth/{i:02d}_{geometry.CLASS_NAMES[cid]}"
        cmds.append(points(f"{name}/cloud", p, "0.6", size=0.005, max_points=max_points))
        cmds.append(boxes(f"{name}/box", [_object_corners(scene["T_cam_obj"][i], scene["scales"][i],
                                                          scene["sizes"][i])], color="0.45"))
        centre.append(p)
    if observed:
        obs = geometry.depth_to_points(scene["depth"], scene["K"], mask=scene["instance_mask"] > 0)
        if len(obs):
            cmds.append(points("observed", obs, "k", size=0.003, max_points=2000))
    return finish_scene(cmds, centre_points=centre)
