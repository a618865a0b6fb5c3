"""Procedural mesh building blocks: surface sampling, revolved profiles, boxes, cylinders, tubes (notebook ``02``).

The six category generators (:mod:`csnap_lib.shapes.generators`) assemble their parts from these blocks;
:func:`sample_surface` draws the 2048-point sample of every instance and ``_canonicalize`` moves a set of
parts into the canonical frame (centred on the bounding box, unit bounding-box diagonal, y up).
All meshes are ``trimesh.Trimesh`` in float64; lengths are in the generator's own units until
``_canonicalize``.
"""

from __future__ import annotations

import numpy as np
import trimesh

from ..geometry import rot_x

_RADIAL = 40  # radial segments of the revolved categories
_Z_TO_Y = rot_x(-np.pi / 2)  # (x, y, z) -> (x, z, -y): trimesh revolves about z, the course wants y up


# ======================================================================================== surface sample
def sample_surface(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points drawn uniformly over the surface area of ``mesh``: (n, 3) float32 (notebook 02).

    A face is chosen with probability proportional to its area, then a point uniformly inside it
    (two uniforms ``u, v``, reflected when ``u + v > 1``). Deterministic given ``rng``.
    """
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"sample_surface: expected a trimesh.Trimesh with faces, got {type(mesh).__name__}")
    if not isinstance(n, (int, np.integer)) or int(n) <= 0:
        raise ValueError(f"sample_surface: n must be a positive integer, got {n!r}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"sample_surface: rng must be a numpy Generator, got {type(rng).__name__}")
    tri = np.asarray(mesh.triangles, dtype=np.float64)  # (F, 3, 3)
    area = np.asarray(mesh.area_faces, dtype=np.float64)  # (F,)
    if not np.isfinite(area).all() or area.sum() <= 0:
        raise ValueError("sample_surface: the mesh has no (finite) surface area")
    cdf = np.cumsum(area)
    face = np.searchsorted(cdf, rng.random(int(n)) * cdf[-1], side="right")
    face = np.minimum(face, len(area) - 1)  # (n,)
    u, v = rng.random((2, int(n)))
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]  # (n, 3) each
    return (a + u[:, None] * (b - a) + v[:, None] * (c - a)).astype(np.float32)


# ================================================================================== mesh-building helpers
def _mesh(vertices, faces) -> trimesh.Trimesh:
    return trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=True)


def _revolve_y(profile, sections: int = _RADIAL) -> trimesh.Trimesh:
    """Revolve a closed (radius, height) profile about the y axis; the ends must lie on the axis."""
    p = np.asarray(profile, dtype=np.float64)
    p[:, 0] = np.maximum(p[:, 0], 0.0)
    p[0, 0] = p[-1, 0] = 0.0
    keep = np.r_[True, np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9]  # drop repeated points
    p = p[keep]
    x, y = p[:, 0], p[:, 1]
    if 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) < 0:  # shoelace: must be counter-clockwise
        p = p[::-1]
    m = trimesh.creation.revolve(p, sections=sections)
    m.apply_transform(_homog(_Z_TO_Y))
    return m


def _homog(R=None, t=None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def _box(extents, center=(0.0, 0.0, 0.0), R=None) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=np.asarray(extents, np.float64))
    m.apply_transform(_homog(R, center) if R is not None else _homog(t=center))
    return m


def _cylinder(radius, length, center, axis: str = "z", sections: int = 32) -> trimesh.Trimesh:
    """A closed cylinder along ``axis`` ("x", "y" or "z") centred at ``center``."""
    m = trimesh.creation.cylinder(radius=float(radius), height=float(length), sections=sections)
    R = {"z": np.eye(3), "y": _Z_TO_Y, "x": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])}[axis]
    m.apply_transform(_homog(R, center))
    return m


def _tube(path, half_width: float, half_depth: float, sections: int = 10) -> trimesh.Trimesh:
    """A capped tube swept along a planar centre line ``path`` (N, 3) in the x-y plane.

    The cross-section is an ellipse: ``half_width`` in the path's plane, ``half_depth`` along z.
    """
    path = np.asarray(path, dtype=np.float64)
    T = np.gradient(path, axis=0)
    T /= np.linalg.norm(T, axis=1, keepdims=True)  # (N, 3) tangents
    # binormal: the plane's normal
    B = np.tile([0.0, 0.0, 1.0], (len(path), 1))
    Nrm = np.cross(B, T)  # (N, 3) in-plane normals
    phi = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    ring = (np.cos(phi)[None, :, None] * half_width * Nrm[:, None, :]
            + np.sin(phi)[None, :, None] * half_depth * B[:, None, :])  # (N, S, 3)
    verts = (path[:, None, :] + ring).reshape(-1, 3)  # (N*S, 3)
    n, s = len(path), sections
    i = np.arange(n - 1)[:, None] * s
    k = np.arange(s)[None, :]
    a, b = i + k, i + (k + 1) % s  # (N-1, S)
    c, d = a + s, b + s
    side = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
    c0, c1 = len(verts), len(verts) + 1
    cap0 = np.stack([np.full(s, c0), (k[0] + 1) % s, k[0]], -1)
    cap1 = np.stack([np.full(s, c1), (n - 1) * s + k[0], (n - 1) * s + (k[0] + 1) % s], -1)
    verts = np.vstack([verts, path[0], path[-1]])
    m = _mesh(verts, np.vstack([side, cap0, cap1]))
    if m.volume < 0:
        m.invert()
    return m


def _arc(center, radius, a0, a1, n):
    """``n`` points on a circular arc in the (r, h) plane from angle ``a0`` to ``a1`` (radians)."""
    t = np.linspace(a0, a1, n)
    return np.stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)], -1)


def _offset_polyline(p, dist):
    """Offset a 2D polyline (N, 2) by ``dist`` along its left normals."""
    t = np.gradient(p, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return p + dist * np.stack([-t[:, 1], t[:, 0]], -1)


def _canonicalize(parts: dict) -> tuple[dict, trimesh.Trimesh, np.ndarray, float]:
    """Centre the union of ``parts`` on its bounding box and scale it to unit bounding-box diagonal."""
    lo = np.min([m.bounds[0] for m in parts.values()], axis=0)
    hi = np.max([m.bounds[1] for m in parts.values()], axis=0)
    center, diag = (lo + hi) / 2.0, float(np.linalg.norm(hi - lo))
    T = np.diag([1.0 / diag] * 3 + [1.0])
    T[:3, 3] = -center / diag
    out = {}
    for name, m in parts.items():
        m = m.copy()
        m.apply_transform(T)
        out[name] = m
    mesh = trimesh.util.concatenate(list(out.values()))
    return out, mesh, center, diag


def revolve_profile(profile_rh, sections: int = _RADIAL) -> trimesh.Trimesh:
    """Revolve a closed (radius, height) profile (N, 2) about the y axis into a watertight mesh (notebook 02).

    The first and last points are put on the axis; a clockwise profile is reversed so normals face out.
    Vertex ring ``k`` of the result lies at angle ``2 pi k / sections`` from +x towards -z.
    """
    p = np.asarray(profile_rh, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3 or not np.isfinite(p).all():
        raise ValueError(f"revolve_profile: expected a finite (N>=3, 2) profile, got shape {p.shape}")
    if not isinstance(sections, (int, np.integer)) or sections < 3:
        raise ValueError(f"revolve_profile: sections must be an integer >= 3, got {sections!r}")
    return _revolve_y(p, int(sections))
