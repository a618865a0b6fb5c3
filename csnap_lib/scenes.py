"""Tabletop scene composition (notebook ``03``).

A scene is a table with 2-6 category objects (and sometimes one distractor) standing upright with a random
yaw, seen by a camera at 0.5-1.5 m. :func:`sample_scene` draws everything from a seeded generator and
returns a :class:`SceneSpec`: plain numbers (object ids, metric scales, poses, colours, camera, lights), no
pixels. ``csnap_lib.dataset`` turns a spec into render items, renders it and stores the ground truth.

Frames: the **world** frame has y up and the table top at y = 0 (so an upright canonical object, y up, only
needs a yaw about y). The camera pose is ``T_cam_world`` (OpenCV), and each object's ground truth is
``T_cam_obj = T_cam_world @ T_world_obj``.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import numpy as np
import trimesh

from . import geometry, shapes
from .config import DataConfig

# Largest metric dimension of each category in metres (the range instances are scaled to).
# Sources: everyday objects -- a mug 8-12 cm, a laptop 25-40 cm wide, a bottle 16-30 cm tall.
METRIC_EXTENT_RANGE = {
    0: (0.06, 0.18),  # distractor
    1: (0.16, 0.30),  # bottle (height)
    2: (0.12, 0.22),  # bowl (diameter)
    3: (0.10, 0.16),  # camera (width)
    4: (0.09, 0.16),  # can (height)
    5: (0.25, 0.40),  # laptop (width)
    6: (0.08, 0.12),  # mug
}


@dataclass
class SceneObject:
    """One object of a scene: which shape, how big (metric diagonal ``scale``), where (``T_world_obj``)."""

    class_id: int
    seed: int
    scale: float
    T_world_obj: np.ndarray
    color: tuple

    @property
    def shape_id(self) -> int:
        return shapes.shape_id(self.class_id, self.seed)

    def shape(self) -> "shapes.Shape":
        """The canonical shape (cached by ``csnap_lib.shapes``)."""
        return shapes.make_distractor(self.seed) if self.class_id == 0 else shapes.make_shape(self.class_id, self.seed)


@dataclass
class SceneSpec:
    """Everything needed to render a scene and know its ground truth (see the module docstring)."""

    objects: list
    T_cam_world: np.ndarray
    K: np.ndarray
    width: int
    height: int
    table_color: tuple
    table_tiles: int
    background: tuple
    ambient: float
    lights: list = field(default_factory=list)  # (direction in camera frame (3,), intensity, colour)


def random_color(rng: np.random.Generator, sat=(0.25, 0.9), val=(0.35, 0.95)) -> tuple:
    """A random saturated RGB colour in [0, 1]."""
    return colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(*sat), rng.uniform(*val))


CAMERA_DISTANCE_M = DataConfig.camera_distance_m  # the default band (m from the look-at point), one place for it
CAMERA_ELEVATION_DEG = DataConfig.camera_elevation_deg  # and its elevations above the table plane (degrees)


def sample_camera(rng: np.random.Generator, distance_m=CAMERA_DISTANCE_M,
                  elevation_deg=CAMERA_ELEVATION_DEG) -> np.ndarray:
    """A random camera looking at the table: ``T_cam_world`` (4, 4) (notebook 03 writes it by hand).

    Distance uniform in ``distance_m`` (m, default :data:`CAMERA_DISTANCE_M`) from a look-at point jittered
    around the table centre (a few cm), elevation uniform in ``elevation_deg`` (degrees, default
    :data:`CAMERA_ELEVATION_DEG`), azimuth uniform; the image's up is the world's +y (``geometry.look_at``).
    Draws from ``rng`` in a fixed order: distance, elevation, azimuth, then the three numbers of the jitter
    (notebook 03's checker replays them), so another band moves the cameras and leaves everything else drawn.
    """
    dist = rng.uniform(*distance_m)
    elev = rng.uniform(*elevation_deg)
    azim = rng.uniform(0, 2 * np.pi)
    target = np.array([rng.normal(0, 0.04), rng.uniform(0.0, 0.06), rng.normal(0, 0.04)])
    return camera_at(dist, elev, azim, target)


def camera_at(distance_m: float, elevation_deg: float, azimuth_rad: float, target=(0.0, 0.03, 0.0)) -> np.ndarray:
    """``T_cam_world`` (4, 4) of a camera ``distance_m`` metres from ``target`` (3,), world metres, default 3 cm
    above the table centre; ``elevation_deg`` above the table plane, at ``azimuth_rad`` about the vertical,
    looking at ``target`` with the world's +y up. One place for the camera's geometry: :func:`sample_camera`
    draws its arguments, the camera sweep sets them (notebook 09)."""
    elev, target = np.radians(float(elevation_deg)), np.asarray(target, dtype=np.float64)
    eye = target + float(distance_m) * np.array([np.cos(elev) * np.cos(azimuth_rad), np.sin(elev),
                                                  np.cos(elev) * np.sin(azimuth_rad)])
    return geometry.look_at(eye, target, up=(0, 1, 0))


def sample_scene(rng: np.random.Generator, width: int, height: int, category_seeds: dict,
                 distractor_seeds, min_objects: int = 2, max_objects: int = 6,
                 p_distractor: float = 0.5, max_tries: int = 200, camera_distance_m=CAMERA_DISTANCE_M,
                 camera_elevation_deg=CAMERA_ELEVATION_DEG, focal_scale: float = 1.0,
                 layout_scale: float = 1.0) -> SceneSpec:
    """Draw a random tabletop scene (notebook 03).

    ``category_seeds`` maps each class id 1..6 to the instance seeds this split may use (train scenes use
    training instances, test scenes only novel ones); ``distractor_seeds`` likewise for class 0.
    Objects do not interpenetrate: their footprints (circles around the rotated canonical box) are kept apart.
    The camera comes from :func:`sample_camera` with the band ``camera_distance_m`` and ``camera_elevation_deg``,
    its intrinsics from ``geometry.intrinsics(width, height, focal_scale)``. ``layout_scale`` scales the radius
    of the area the objects stand in (below 1 for a narrower view; objects that find no room are left out).
    """
    if not 1 <= min_objects <= max_objects:
        raise ValueError(f"sample_scene: need 1 <= min_objects <= max_objects, got {min_objects}, {max_objects}")
    n = int(rng.integers(min_objects, max_objects + 1))
    classes = list(rng.choice(shapes.CATEGORY_IDS, size=n, replace=True))
    if rng.uniform() < p_distractor and len(distractor_seeds):
        classes.append(0)
    placed: list[SceneObject] = []
    footprints: list[tuple[float, float, float]] = []  # (x, z, radius)
    spread = (0.18 + 0.025 * len(classes)) * float(layout_scale)  # radius of the area objects are scattered over (m)
    for cid in classes:
        cid = int(cid)
        pool = distractor_seeds if cid == 0 else category_seeds[cid]
        seed = int(rng.choice(pool))
        shape = shapes.make_distractor(seed) if cid == 0 else shapes.make_shape(cid, seed)
        lo, hi = METRIC_EXTENT_RANGE[cid]
        scale = float(rng.uniform(lo, hi) / np.max(shape.size))  # metric diagonal
        radius = 0.5 * scale * float(np.hypot(shape.size[0], shape.size[2]))
        for _ in range(max_tries):
            r = spread * np.sqrt(rng.uniform())
            a = rng.uniform(0, 2 * np.pi)
            x, z = r * np.cos(a), r * np.sin(a)
            if all(np.hypot(x - fx, z - fz) > radius + fr + 0.005 for fx, fz, fr in footprints):
                break
        else:
            continue  # no room: leave this object out
        footprints.append((x, z, radius))
        yaw = rng.uniform(0, 2 * np.pi)
        T = geometry.make_pose(geometry.rot_y(yaw), [x, 0.5 * scale * shape.size[1], z])
        placed.append(SceneObject(cid, seed, scale, T, random_color(rng)))

    T_cam_world = sample_camera(rng, camera_distance_m, camera_elevation_deg)

    lights = []
    for _ in range(int(rng.integers(1, 3))):
        # mostly from behind the camera, above
        d = rng.normal(size=3) + np.array([0.0, 0.6, 1.0])
        lights.append((d / np.linalg.norm(d), float(rng.uniform(1.5, 4.0)), random_color(rng, (0, 0.15), (0.9, 1))))
    return SceneSpec(
        objects=placed, T_cam_world=T_cam_world, K=geometry.intrinsics(width, height, focal_scale), width=width, height=height,
        table_color=random_color(rng, (0.05, 0.6), (0.25, 0.9)), table_tiles=int(rng.choice([1, 4, 8, 16])),
        background=random_color(rng, (0.0, 0.5), (0.1, 0.9)), ambient=float(rng.uniform(0.25, 0.5)), lights=lights)


def table_mesh(color, tiles: int, rng: np.random.Generator, size: float = 4.0) -> trimesh.Trimesh:
    """The table top: a ``size`` x ``size`` m square at y = 0 (normal +y), in ``tiles x tiles`` tiles of
    slightly varied colours (a checker pattern when ``tiles > 1``). Built directly as arrays (fast)."""
    n = max(1, int(tiles))
    edges = np.linspace(-size / 2, size / 2, n + 1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    i, j = i.ravel(), j.ravel()
    x0, x1, z0, z1 = edges[i], edges[i + 1], edges[j], edges[j + 1]
    zeros = np.zeros_like(x0)
    verts = np.stack([np.stack([x0, zeros, z0], -1), np.stack([x1, zeros, z0], -1),
                      np.stack([x1, zeros, z1], -1), np.stack([x0, zeros, z1], -1)], 1).reshape(-1, 3)  # (4 n^2, 3)
    base = 4 * np.arange(n * n)[:, None]
    faces = np.concatenate([base + [0, 2, 1], base + [0, 3, 2]])  # counter-clockwise seen from +y
    checker = np.where((i + j) % 2 == 1, 0.25, -0.1) * (n > 1)
    shade = np.clip(np.asarray(color)[None] * (1.0 + checker + rng.normal(0, 0.04, size=n * n))[:, None], 0, 1)
    face_rgb = np.concatenate([shade, shade])  # both triangles of a tile share its colour
    colors = np.concatenate([(face_rgb * 255).astype(np.uint8), np.full((2 * n * n, 1), 255, np.uint8)], 1)
    return trimesh.Trimesh(vertices=verts, faces=faces, face_colors=colors, process=False)
