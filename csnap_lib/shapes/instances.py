"""Instances: the :class:`Shape` record, its builder and cache, the shape bank and the instance store (notebooks ``02``-``04``).

:func:`build_shape` runs a category generator (:mod:`csnap_lib.shapes.generators`) on a parameter dict,
moves the parts into the canonical frame and draws the 2048-point surface sample; :func:`make_shape` is the
cached ``(class_id, seed) -> Shape`` that the scenes, the data set and the notebooks use. The shape bank
(:func:`shape_bank`, the auto-encoder's data set, notebooks 02 and 04) and the instance store
(:func:`build_instance_store`, read by the scene generator's worker processes, notebook 03) cache the
instances of a split on disk, keyed by :data:`GENERATOR_VERSION`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from tqdm.auto import tqdm

from ..geometry import CLASS_NAMES
from ..paths import cache_dir
from ..utils import atomic_write
from .generators import _GENERATORS, GENERATOR_VERSION, _check_params, sample_params
from .ids import CATEGORY_IDS, DISTRACTOR_ID, _check_class, _check_seed, shape_id, split_seeds
from .meshes import _canonicalize, sample_surface

N_POINTS = 2048


# ============================================================================================ the record
@dataclass
class Shape:
    """One procedural object instance in its canonical frame (notebook 02).

    Attributes:
        class_id: 0 (distractor) or 1..6 (NOCS order, ``geometry.CLASS_NAMES``).
        seed: instance seed inside its category.
        shape_id: ``class_id * 10000 + seed`` (:func:`shape_id`).
        params: the generator parameters (:func:`sample_params`); floats, ints or a style string.
        mesh: the whole object (``trimesh.Trimesh``), canonical frame.
        parts: name -> closed mesh in the same frame (every shape has ``"body"``; mugs have ``"handle"``).
        points: (2048, 3) float32 area-weighted uniform surface sample, canonical frame.
        size: (3,) float64 canonical bounding-box extents; ``np.linalg.norm(size) == 1``.

    Shapes returned by :func:`make_shape` are cached and shared: treat them as read-only
    (``mesh.copy()`` before transforming a mesh). ``points`` and ``size`` are write-protected.
    """

    class_id: int
    seed: int
    shape_id: int
    params: dict
    mesh: trimesh.Trimesh
    parts: dict = field(default_factory=dict)
    points: np.ndarray = None
    size: np.ndarray = None

    @property
    def name(self) -> str:
        """Category name (``"BG"`` for distractors)."""
        return CLASS_NAMES[self.class_id]

    @property
    def n_faces(self) -> int:
        """Number of triangles of the whole mesh."""
        return int(len(self.mesh.faces))


# ======================================================================================== public builders
def build_shape(class_id: int, params: dict, seed: int = 0) -> Shape:
    """Build the instance described by ``params`` (see :func:`sample_params`) in the canonical frame.

    ``seed`` only seeds the 2048-point surface sample (and names the instance); the geometry comes from
    ``params`` alone, so the notebook-02 explorer can change one parameter and rebuild.
    """
    class_id, seed = _check_class(class_id), _check_seed(seed)
    p = _check_params(class_id, params)
    parts, mesh, _, _ = _canonicalize(_GENERATORS[class_id](p))
    rng = np.random.default_rng([class_id, seed, GENERATOR_VERSION, 1])
    points = sample_surface(mesh, N_POINTS, rng)
    size = np.asarray(mesh.extents, dtype=np.float64)
    points.flags.writeable = False
    size.flags.writeable = False
    return Shape(class_id=class_id, seed=seed, shape_id=shape_id(class_id, seed), params=dict(params),
                 mesh=mesh, parts=parts, points=points, size=size)


@functools.lru_cache(maxsize=8192)
def make_shape(class_id: int, seed: int) -> Shape:
    """Instance ``seed`` of category ``class_id``: ``build_shape(class_id, sample_params(class_id, seed))``.

    Cached (``make_shape.cache_clear()`` empties the cache); the result is shared, treat it as read-only.
    ``class_id`` 0 gives a distractor (same as :func:`make_distractor`). Introduced in notebook 02.
    When an instance store is loaded (:func:`load_instance_store`) and holds the instance, the shape is
    read from it instead of being built: the same arrays, bit for bit, at a fraction of the cost.
    """
    stored = _from_store(int(class_id), int(seed))
    if stored is not None:
        return stored
    return build_shape(class_id, sample_params(class_id, seed), seed=seed)


def make_distractor(seed: int) -> Shape:
    """A distractor object (class 0): a box, ellipsoid, tilted torus or cylinder pile (notebook 02)."""
    return make_shape(DISTRACTOR_ID, seed)


# ============================================================================================ shape bank
@dataclass
class ShapeBank:
    """The canonical point clouds of many instances, the auto-encoder's data set (notebooks 02 and 04).

    Attributes:
        points: (M, 2048, 3) float32 canonical surface samples.
        class_ids: (M,) int64 categories (1..6).
        shape_ids: (M,) int64 instance ids (:func:`shape_id`).
        sizes: (M, 3) float64 canonical bounding-box extents.
    """

    points: np.ndarray
    class_ids: np.ndarray
    shape_ids: np.ndarray
    sizes: np.ndarray

    def __len__(self) -> int:
        return int(len(self.shape_ids))

    def index_of(self, sid: int) -> int:
        """Row of shape id ``sid`` in the bank."""
        rows = np.flatnonzero(self.shape_ids == int(sid))
        if len(rows) == 0:
            raise ValueError(f"shape id {sid} is not in this bank")
        return int(rows[0])


def shape_bank_path(split: str, n_per_class: int) -> Path:
    """Cache file of a shape bank, keyed by split, count and :data:`GENERATOR_VERSION` (notebook 02)."""
    split_seeds(split, n_per_class)  # validates both
    return cache_dir() / f"shape_bank_{split}_n{int(n_per_class)}_v{GENERATOR_VERSION}.npz"


def shape_bank(split: str, n_per_class: int, cache: bool = True) -> ShapeBank:
    """Point clouds of ``n_per_class`` instances of each of the 6 categories of a split (notebook 02).

    No distractors. Rows are ordered by category then seed. With ``cache=True`` the bank is read from,
    or written atomically to, :func:`shape_bank_path` (under ``paths.cache_dir()``).
    """
    seeds = split_seeds(split, n_per_class)
    path = shape_bank_path(split, n_per_class)
    if cache and path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                bank = ShapeBank(z["points"], z["class_ids"], z["shape_ids"], z["sizes"])
            if bank.points.shape == (len(seeds) * len(CATEGORY_IDS), N_POINTS, 3):
                return bank
        except (OSError, ValueError, KeyError):
            pass  # unreadable or stale cache: rebuild it below
    jobs = [(c, int(s)) for c in CATEGORY_IDS for s in seeds]
    shapes = [make_shape(c, s) for c, s in tqdm(jobs, desc=f"shape bank ({split})", leave=False)]
    bank = ShapeBank(
        points=np.stack([s.points for s in shapes]).astype(np.float32).reshape(len(jobs), N_POINTS, 3),
        class_ids=np.array([s.class_id for s in shapes], dtype=np.int64),
        shape_ids=np.array([s.shape_id for s in shapes], dtype=np.int64),
        sizes=np.stack([s.size for s in shapes]).astype(np.float64).reshape(len(jobs), 3),
    )
    if cache:
        with atomic_write(path) as f:
            np.savez(f, points=bank.points, class_ids=bank.class_ids, shape_ids=bank.shape_ids,
                     sizes=bank.sizes)
    return bank


# ========================================================================================= instance store
# Building an instance costs about 6 ms (generator, canonicalisation, surface sample); a scene needs 2-7 of
# them and every worker process of the scene generator would otherwise build each instance it meets again.
# The instance store keeps the finished meshes, samples and sizes of a split's instances in one file, so
# that they are built once per machine and loaded by every process (notebook 03).
_STORE: dict = {}  # (class_id, seed) -> (arrays of a store, instance row, part rows)
_LOADED: dict = {}  # resolved store path -> number of instances


def instance_store_path(split: str, n_per_class: int, n_distractors: int) -> Path:
    """Cache file of the instance store of a split, keyed by the counts and :data:`GENERATOR_VERSION`."""
    split_seeds(split, n_per_class)  # validates both
    return cache_dir() / (f"instances_{split}_n{int(n_per_class)}_d{int(n_distractors)}"
                          f"_v{GENERATOR_VERSION}.npz")


def build_instance_store(jobs, path, progress: bool = True) -> Path:
    """Build the instances ``jobs`` (a list of ``(class_id, seed)``) and write them to ``path`` atomically.

    The file holds plain arrays (no pickles): per instance its key, size and surface sample; per part its
    owner, name and slices of one vertex (float64) and one face (int32) table.
    """
    jobs = [(int(c), int(s)) for c, s in jobs]
    if not jobs:
        raise ValueError("build_instance_store: no instances to store")
    keys, sizes, points = [], [], []
    owner, names, vstart, fstart, verts, faces = [], [], [0], [0], [], []
    for i, (c, s) in enumerate(tqdm(jobs, desc="instance store", leave=False, disable=not progress)):
        shape = build_shape(c, sample_params(c, s), seed=s)
        keys.append((c, s))
        sizes.append(shape.size)
        points.append(shape.points)
        for name, part in shape.parts.items():
            owner.append(i)
            names.append(name)
            verts.append(np.asarray(part.vertices, dtype=np.float64))
            faces.append(np.asarray(part.faces, dtype=np.int32))
            vstart.append(vstart[-1] + len(part.vertices))
            fstart.append(fstart[-1] + len(part.faces))
    with atomic_write(path) as f:
        np.savez(f, keys=np.array(keys, dtype=np.int64), sizes=np.array(sizes, dtype=np.float64),
                 points=np.array(points, dtype=np.float32), part_owner=np.array(owner, dtype=np.int64),
                 part_name=np.array(names), part_vstart=np.array(vstart, dtype=np.int64),
                 part_fstart=np.array(fstart, dtype=np.int64), vertices=np.concatenate(verts),
                 faces=np.concatenate(faces), generator_version=np.int64(GENERATOR_VERSION))
    return Path(path)


def load_instance_store(path) -> int:
    """Let :func:`make_shape` read the instances of the store at ``path``; returns how many it holds.

    A store written by another :data:`GENERATOR_VERSION` or an unreadable file raises ``ValueError``.
    Instances that are not in any loaded store are still built as usual.
    """
    key = str(Path(path).resolve())
    if key in _LOADED:
        return _LOADED[key]
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(f"{path}: unreadable instance store ({exc})") from exc
    if int(data.get("generator_version", -1)) != GENERATOR_VERSION:
        raise ValueError(f"{path}: instance store of generator version {data.get('generator_version')}, "
                         f"this code is version {GENERATOR_VERSION}")
    parts_of: dict = {}
    for p, o in enumerate(data["part_owner"]):
        parts_of.setdefault(int(o), []).append(p)
    for i, (c, s) in enumerate(data["keys"]):
        _STORE[(int(c), int(s))] = (data, i, parts_of.get(i, []))
    _LOADED[key] = int(len(data["keys"]))
    return _LOADED[key]


def unload_instance_stores() -> None:
    """Forget every loaded instance store (already returned shapes stay cached by :func:`make_shape`)."""
    _STORE.clear()
    _LOADED.clear()


def _from_store(class_id: int, seed: int) -> Shape | None:
    entry = _STORE.get((class_id, seed))
    if entry is None:
        return None
    data, i, part_rows = entry
    parts = {}
    for p in part_rows:
        v0, v1 = data["part_vstart"][p], data["part_vstart"][p + 1]
        f0, f1 = data["part_fstart"][p], data["part_fstart"][p + 1]
        parts[str(data["part_name"][p])] = trimesh.Trimesh(
            data["vertices"][v0:v1].copy(), data["faces"][f0:f1].astype(np.int64), process=False)
    mesh = trimesh.util.concatenate(list(parts.values()))
    points = data["points"][i].copy()
    size = data["sizes"][i].copy()
    points.flags.writeable = False
    size.flags.writeable = False
    return Shape(class_id=class_id, seed=seed, shape_id=shape_id(class_id, seed),
                 params=dict(sample_params(class_id, seed)), mesh=mesh, parts=parts, points=points, size=size)
