"""Headless RGB-D rendering with pyrender over EGL (notebook ``01``; scenes in notebook ``03``).

``render(items, K, width, height)`` draws a list of meshes, each with its own pose in the camera frame
(``T_cam_obj``, OpenCV convention), and returns colour (uint8), metric depth (float32 metres, 0 where
nothing was hit) and a per-item label image (0 = nothing, i + 1 = item i).

Two defects of pyrender 0.1.45 on this stack are handled here, in this one module, and nowhere else:

1. **numpy 2** removed ``np.infty``, which pyrender uses for ``Mesh.bounds`` / ``Scene.bounds`` (and so for
   shadows and the viewer). :func:`_fix_numpy2` restores the alias before pyrender is imported.
2. **MSAA depth offset.** pyrender renders into a 4x multisampled framebuffer and blits the depth with
   ``GL_NEAREST``; Mesa's llvmpipe then returns *sample 0*, which sits 0.375 px below and 0.125 px left of the
   pixel centre. On oblique surfaces that shifts depth by millimetres (measured: up to 4.6 mm).
   :func:`_fix_msaa` makes pyrender allocate single-sample renderbuffers, so depth and labels are taken at
   the pixel centre (error < 0.01 mm). Colour edges are then not anti-aliased, which matches the labels.

The OpenGL platform must be chosen before OpenGL is imported: this module sets ``PYOPENGL_PLATFORM=egl``
(unless the user chose another) before importing pyrender, so users never have to.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # must happen before OpenGL is imported anywhere

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from . import geometry  # noqa: E402


def _fix_numpy2() -> None:
    """Restore ``np.infty`` (removed in numpy 2, still used by pyrender 0.1.45)."""
    if not hasattr(np, "infty"):
        np.infty = np.inf


_fix_numpy2()

import pyrender  # noqa: E402
import pyrender.renderer  # noqa: E402


def _fix_msaa() -> None:
    """Make pyrender's multisampled renderbuffers single-sampled (depth at the pixel centre)."""
    original = pyrender.renderer.glRenderbufferStorageMultisample
    if getattr(original, "_csnap_single_sample", False):
        return

    def single_sample(target, samples, internalformat, width, height):
        return original(target, 0, internalformat, width, height)

    single_sample._csnap_single_sample = True
    pyrender.renderer.glRenderbufferStorageMultisample = single_sample


_fix_msaa()


def _fix_draw_order() -> None:
    """Draw meshes in a reproducible order: pyrender sorts opaque meshes back to front by the distance of
    their origins and leaves ties (the parts of one object share a pose) in the iteration order of a set of
    nodes, which changes from run to run. Where two parts touch, the first one drawn wins the depth test,
    so a few pixels of 2 % of the scenes changed between runs. Ties now keep the order the items were given."""
    renderer_cls = pyrender.renderer.Renderer
    if getattr(renderer_cls._sorted_mesh_nodes, "_csnap_ordered", False):
        return

    def sorted_mesh_nodes(self, scene):
        cam = scene.get_pose(scene.main_camera_node)[:3, 3]
        nodes = sorted(scene.mesh_nodes, key=lambda n: (-float(np.linalg.norm(scene.get_pose(n)[:3, 3] - cam)),
                                                        getattr(n, "_csnap_order", 0), n.name or ""))
        return [n for n in nodes if not n.mesh.is_transparent] + [n for n in nodes if n.mesh.is_transparent]

    sorted_mesh_nodes._csnap_ordered = True
    renderer_cls._sorted_mesh_nodes = sorted_mesh_nodes


_fix_draw_order()

ZNEAR = 0.05
ZFAR = 20.0
# OpenCV camera (y down, z forward) -> OpenGL camera (y up, z backward)
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class RenderItem:
    """One mesh to draw: a ``trimesh.Trimesh`` (any frame), its pose ``T_cam_obj`` and an RGB colour in [0, 1].

    ``scale`` multiplies the mesh coordinates before the pose (canonical unit-diagonal meshes use the metric
    scale ``s``). ``roughness``/``metallic`` control the material.
    """

    mesh: object
    T_cam_obj: np.ndarray
    # None: use the mesh's own vertex/face colours
    color: tuple | None = (0.7, 0.7, 0.7)
    scale: float = 1.0
    roughness: float = 0.6
    metallic: float = 0.0


@dataclass
class Light:
    """A light posed in the camera frame: ``kind`` is "directional" (shining along the +z axis of
    ``T_cam_light``) or "point" (at its origin)."""

    T_cam_light: np.ndarray
    kind: str = "directional"
    color: tuple = (1.0, 1.0, 1.0)
    intensity: float = 3.0


@dataclass
class RenderResult:
    """What :func:`render` returns: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres (0 = no hit),
    ``labels`` (H, W) int32 (0 = nothing, i + 1 = item i)."""

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    extras: dict = field(default_factory=dict)


class Renderer:
    """A reusable offscreen renderer of a fixed size (creating one costs ~100 ms; reuse it)."""

    def __init__(self, width: int, height: int):
        if width <= 0 or height <= 0:
            raise ValueError(f"Renderer: width and height must be positive, got {width}x{height}")
        self.width, self.height = int(width), int(height)
        self._r = pyrender.OffscreenRenderer(self.width, self.height)
        self._mesh_cache: dict = {}

    def close(self) -> None:
        """Release the OpenGL context."""
        if self._r is not None:
            self._r.delete()
            self._r = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _pyrender_mesh(self, item: RenderItem, key):
        if item.color is None:  # the mesh carries its own colours (e.g. a tiled table)
            return pyrender.Mesh.from_trimesh(item.mesh, smooth=False)
        material = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=(*map(float, item.color[:3]), 1.0),
            metallicFactor=float(item.metallic), roughnessFactor=float(item.roughness))
        if key is not None and key in self._mesh_cache:
            mesh = self._mesh_cache[key]
            for prim in mesh.primitives:
                prim.material = material
            return mesh
        mesh = pyrender.Mesh.from_trimesh(item.mesh, material=material, smooth=False)
        if key is not None:
            if len(self._mesh_cache) > 512:
                self._mesh_cache.clear()
            self._mesh_cache[key] = mesh
        return mesh

    def render(self, items, K, lights=None, ambient: float = 0.35, bg_color=(0, 0, 0),
               cache_keys=None) -> RenderResult:
        """Render ``items`` (list of :class:`RenderItem`) seen by a camera with intrinsics ``K``.

        ``cache_keys`` (optional, one hashable per item or None) lets repeated meshes reuse their GPU
        buffers. Returns a :class:`RenderResult`.
        """
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"render: K must be 3x3, got {K.shape}")
        if cache_keys is None:
            cache_keys = [None] * len(items)
        scene = pyrender.Scene(ambient_light=np.full(3, ambient), bg_color=(*bg_color, 0.0))
        # pyrender's IntrinsicsCamera uses window coordinates (pixel centres at +0.5); ours are OpenCV
        # pixel indices (centres at integers), hence the +0.5 on the principal point.
        cam = pyrender.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5,
                                        znear=ZNEAR, zfar=ZFAR)
        scene.add(cam, pose=_CV_TO_GL)  # camera frame == our OpenCV frame (poses are camera-frame)
        seg_map = {}
        for i, (item, key) in enumerate(zip(items, cache_keys)):
            T = np.asarray(item.T_cam_obj, dtype=np.float64).copy()
            if T.shape != (4, 4):
                raise ValueError(f"render: item {i} T_cam_obj must be 4x4, got {T.shape}")
            T[:3, :3] = T[:3, :3] * float(item.scale)
            node = scene.add(self._pyrender_mesh(item, key), pose=T)
            node._csnap_order = i  # ties in pyrender's depth sorting keep the items' order (_fix_draw_order)
            seg_map[node] = _label_color(i + 1)
        for light in lights or [Light(np.eye(4))]:
            cls = pyrender.DirectionalLight if light.kind == "directional" else pyrender.PointLight
            # lights point along their -z (OpenGL); convert the OpenCV-frame pose
            scene.add(cls(color=np.asarray(light.color), intensity=light.intensity),
                      pose=np.asarray(light.T_cam_light) @ _CV_TO_GL)
        rgb, depth = self._r.render(scene)
        seg, _ = self._r.render(scene, flags=pyrender.RenderFlags.SEG, seg_node_map=seg_map)
        labels = _decode_labels(seg)
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        return RenderResult(rgb=np.ascontiguousarray(rgb[..., :3]), depth=depth, labels=labels)


def light_from_direction(direction, intensity: float = 3.0, color=(1.0, 1.0, 1.0)) -> Light:
    """A directional :class:`Light` travelling along ``direction`` (camera frame; +y is down)."""
    z = np.asarray(direction, dtype=np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return Light(T, "directional", tuple(color), float(intensity))


def _label_color(label: int) -> np.ndarray:
    """Encode a label 1..2^24-1 as an RGB uint8 colour for pyrender's segmentation pass."""
    return np.array([label & 255, (label >> 8) & 255, (label >> 16) & 255], dtype=np.uint8)


def _decode_labels(seg: np.ndarray) -> np.ndarray:
    seg = seg.astype(np.int32)
    return seg[..., 0] | (seg[..., 1] << 8) | (seg[..., 2] << 16)


_SHARED: dict = {}


def get_renderer(width: int, height: int) -> Renderer:
    """The process-wide :class:`Renderer` of size ``width x height`` (created once, then reused).

    Sharing matters: pyrender's OpenGL contexts are expensive, and deleting one while another is in use
    breaks the other's ``eglMakeCurrent``.
    """
    key = (int(width), int(height))
    if key not in _SHARED:
        _SHARED[key] = Renderer(*key)
    return _SHARED[key]


def render(items, K, width: int, height: int, lights=None, **kwargs) -> RenderResult:
    """Render ``items`` with the shared :class:`Renderer` of size ``width x height`` (notebook 01).

    A one-call interface: see :meth:`Renderer.render` for the arguments.
    """
    return get_renderer(width, height).render(items, K, lights=lights, **kwargs)


def check_headless() -> str:
    """Render a 32x24 box and return "ok" when depth and labels come back (used by the environment report)."""
    K = geometry.intrinsics(32, 24)
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    out = render([RenderItem(box, geometry.make_pose(np.eye(3), [0, 0, 1.0]))], K, 32, 24)
    if out.labels[12, 16] != 1 or not (0.85 < out.depth[12, 16] < 0.95):
        return f"wrong output (label {out.labels[12, 16]}, depth {out.depth[12, 16]:.3f})"
    return "ok"
