"""The generated dataset: on-disk format, generator CLI and loader (notebook ``03``).

Generate a split::

    python -m csnap_lib.dataset generate --preset course --split train --n 3000 --seed 0 \\
        --out data_small/course/train --workers 2

writes ``scene_00000.npz ...`` and ``manifest.json``. The same arguments give byte-identical files (scene
``i`` depends only on ``(seed, i)``), each file is written atomically, and a rerun after an interruption
skips the finished scenes. The manifest records the settings the scenes were generated with
(``split_parameters``), and a rerun in a folder of scenes generated with other settings regenerates them. ``--shard K/N``
generates only the indices ``i`` with ``i % N == K - 1``, so N machines can share a split and the union of
their folders equals the single-machine result.

Each scene file is an ``.npz`` holding at least (exact names, read by other tools):

=================  ===============  =====================================================================
key                shape, dtype     meaning
=================  ===============  =====================================================================
``rgb``            (H,W,3) uint8    colour image
``depth``          (H,W) float32    clean rendered depth in metres, 0 = missing (noise is added in training)
``instance_mask``  (H,W) int16      0 background, i + 1 for object i
``K``              (3,3) float64    intrinsics
``class_ids``      (N,) int64       1 bottle, 2 bowl, 3 camera, 4 can, 5 laptop, 6 mug; 0 distractor
``shape_ids``      (N,) int64       ``class_id * 10000 + instance seed`` (see ``csnap_lib.shapes``)
``T_cam_obj``      (N,4,4) float64  rotation and translation only (object -> camera)
``scales``         (N,) float64     metric bounding-box diagonal (m)
``sizes``          (N,3) float64    canonical box extents (unit diagonal)
``handle_visible`` (N,) bool        mugs: is any of the handle seen by the camera (others: True)
``visible_pixels`` (N,) int64       pixels of the object in ``instance_mask``
``T_cam_world``    (4,4) float64    camera pose (the table top is the world plane y = 0)
=================  ===============  =====================================================================

Only objects with at least one visible pixel are stored.
"""

from __future__ import annotations

import argparse
import io
import json
import multiprocessing as mp
import os
import sys
import zipfile
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from . import geometry, paths, scenes, shapes
from .cli import non_negative_int, output_dir_problem, positive_int, run_cli
from .config import MIN_PIXELS_REFERENCE_SIZE, PRESET_NAMES, SPLITS, Config, check_split, preset
from .utils import atomic_write

FORMAT_VERSION = 1
N_DISTRACTORS = {"train": 6, "val": 3, "test": 3}
MIN_HANDLE_PIXELS = 8  # a mug's handle is "visible" from this many pixels (at config.MIN_PIXELS_REFERENCE_SIZE)

# key -> (dtype kind, ndim, trailing shape or None)
SCHEMA = {
    "rgb": ("u", 3, (3,)),
    "depth": ("f", 2, None),
    "instance_mask": ("i", 2, None),
    "K": ("f", 2, (3, 3)),
    "class_ids": ("i", 1, None),
    "shape_ids": ("i", 1, None),
    "T_cam_obj": ("f", 3, (4, 4)),
    "scales": ("f", 1, None),
    "sizes": ("f", 2, (3,)),
    "handle_visible": ("b", 1, None),
    "visible_pixels": ("i", 1, None),
    "T_cam_world": ("f", 2, (4, 4)),
}


class SceneFileError(ValueError):
    """A scene file is truncated, corrupted or does not follow the format."""


# ------------------------------------------------------------------------------------------ instances
def instance_seeds(cfg: Config, split: str) -> tuple[dict, np.ndarray]:
    """The shape instances a split may use: ``({class_id: seeds}, distractor_seeds)`` (notebook 03).

    Test scenes use only test instances (novel shapes), as NOCS evaluates on unseen objects.
    """
    n = cfg.instances_per_category(split)  # checks the split
    cats = {cid: shapes.split_seeds(split, n) for cid in shapes.CATEGORY_IDS}
    return cats, shapes.split_seeds(split, N_DISTRACTORS[split])


# -------------------------------------------------------------------------------------------- render
def render_spec(spec: "scenes.SceneSpec", renderer, rng: np.random.Generator) -> dict:
    """Render a :class:`~csnap_lib.scenes.SceneSpec` and compute its per-object ground truth (notebook 03).

    Returns the arrays of a scene file (module docstring). A mug's handle counts as visible from
    :data:`MIN_HANDLE_PIXELS` pixels at ``config.MIN_PIXELS_REFERENCE_SIZE``, scaled with the image area (at least 3).
    """
    from . import render  # OpenGL: loaded only where a scene is rendered

    items, keys, owner, is_handle = [], [], [], []
    table = scenes.table_mesh(spec.table_color, spec.table_tiles, rng)
    items.append(render.RenderItem(table, spec.T_cam_world, color=None))
    keys.append(None)
    owner.append(-1)
    is_handle.append(False)
    for i, obj in enumerate(spec.objects):
        shape = obj.shape()
        T_cam_obj = spec.T_cam_world @ obj.T_world_obj
        for part_name, part in shape.parts.items():
            items.append(render.RenderItem(part, T_cam_obj, color=obj.color, scale=obj.scale,
                                           roughness=0.5, metallic=0.1 if obj.class_id in (3, 4) else 0.0))
            keys.append((obj.shape_id, part_name))
            owner.append(i)
            is_handle.append(part_name == "handle")
    lights = [render.light_from_direction(d, inten, col) for d, inten, col in spec.lights]
    out = renderer.render(items, spec.K, lights=lights, ambient=spec.ambient, bg_color=spec.background,
                          cache_keys=keys)
    owner = np.asarray(owner + [-1])  # label 0 (nothing) -> index -1 via owner[label - 1]
    label_owner = owner[out.labels - 1]  # (H, W) object index or -1
    handle_px = np.zeros(len(spec.objects), dtype=np.int64)
    for label, (o, h) in enumerate(zip(owner[:-1], is_handle), start=1):
        if h:
            handle_px[o] += int(np.sum(out.labels == label))
    visible = np.bincount(label_owner[label_owner >= 0], minlength=len(spec.objects))
    keep = np.nonzero(visible > 0)[0]
    remap = np.full(len(spec.objects) + 1, 0, dtype=np.int16)
    remap[keep] = np.arange(1, len(keep) + 1, dtype=np.int16)
    instance_mask = np.where(label_owner >= 0, remap[label_owner], 0).astype(np.int16)
    ref_h, ref_w = MIN_PIXELS_REFERENCE_SIZE
    min_handle_px = max(3, int(round(MIN_HANDLE_PIXELS * spec.width * spec.height / (ref_w * ref_h))))
    objs = [spec.objects[i] for i in keep]
    return {
        "rgb": out.rgb.astype(np.uint8),
        "depth": out.depth.astype(np.float32),
        "instance_mask": instance_mask,
        "K": spec.K.astype(np.float64),
        "class_ids": np.array([o.class_id for o in objs], dtype=np.int64),
        "shape_ids": np.array([o.shape_id for o in objs], dtype=np.int64),
        "T_cam_obj": np.array([spec.T_cam_world @ o.T_world_obj for o in objs], dtype=np.float64).reshape(-1, 4, 4),
        "scales": np.array([o.scale for o in objs], dtype=np.float64),
        "sizes": np.array([o.shape().size for o in objs], dtype=np.float64).reshape(-1, 3),
        "handle_visible": np.array([(o.class_id != 6) or handle_px[i] >= min_handle_px
                                    for i, o in zip(keep, objs)], dtype=bool),
        "visible_pixels": visible[keep].astype(np.int64),
        "T_cam_world": spec.T_cam_world.astype(np.float64),
    }


def sample_spec(cfg: Config, split: str, rng: np.random.Generator) -> "scenes.SceneSpec":
    """One scene draw of ``split`` from ``rng``: ``scenes.sample_scene`` with the split's instances and ``cfg``'s
    image size, object counts and camera band (notebook 03; the camera sweep of notebook 09 moves its camera)."""
    cats, distractors = instance_seeds(cfg, split)
    return scenes.sample_scene(rng, cfg.render.width, cfg.render.height, cats, distractors,
                               cfg.data.min_objects, cfg.data.max_objects, cfg.data.p_distractor,
                               camera_distance_m=cfg.data.camera_distance_m,
                               camera_elevation_deg=cfg.data.camera_elevation_deg,
                               focal_scale=cfg.data.focal_scale, layout_scale=cfg.data.layout_scale)


def make_scene(cfg: Config, split: str, index: int, seed: int, renderer) -> dict:
    """Scene ``index`` of a split: drawn from ``default_rng([seed, index])``, rendered, with ground truth.

    A draw in which no category object is visible is redrawn from the same generator.
    """
    rng = np.random.default_rng([int(seed), int(index)])
    for _ in range(20):
        spec = sample_spec(cfg, split, rng)
        arrays = render_spec(spec, renderer, rng)
        if np.any(arrays["class_ids"] > 0):
            return arrays
    raise RuntimeError(f"make_scene: no visible category object in 20 draws (seed {seed}, index {index})")


# ------------------------------------------------------------------------------------------- file I/O
def save_scene(path, arrays: dict) -> None:
    """Write a scene ``.npz`` atomically and deterministically (fixed zip timestamps, sorted keys)."""
    check_arrays(arrays, str(path))
    with atomic_write(path, "wb") as f:
        with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
            for key in sorted(arrays):
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.ascontiguousarray(arrays[key]), allow_pickle=False)
                info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                zf.writestr(info, buf.getvalue(), compresslevel=1)


def check_arrays(arrays: dict, where: str = "scene") -> None:
    """Raise :class:`SceneFileError` naming ``where`` and the problem if ``arrays`` break the format."""
    missing = [k for k in SCHEMA if k not in arrays]
    if missing:
        raise SceneFileError(f"{where}: missing arrays {missing}")
    for key, (kind, ndim, tail) in SCHEMA.items():
        a = arrays[key]
        if a.dtype.kind != kind or a.ndim != ndim or (tail and a.shape[-len(tail):] != tail):
            raise SceneFileError(f"{where}: array {key!r} has shape {a.shape} dtype {a.dtype}; "
                                 f"expected ndim {ndim}{' ending in ' + str(tail) if tail else ''}, kind {kind!r}")
    h, w = arrays["depth"].shape
    if arrays["rgb"].shape[:2] != (h, w) or arrays["instance_mask"].shape != (h, w):
        raise SceneFileError(f"{where}: rgb {arrays['rgb'].shape}, depth {arrays['depth'].shape} and "
                             f"instance_mask {arrays['instance_mask'].shape} sizes disagree")
    n = len(arrays["class_ids"])
    for key in ("shape_ids", "T_cam_obj", "scales", "sizes", "handle_visible", "visible_pixels"):
        if len(arrays[key]) != n:
            raise SceneFileError(f"{where}: {key!r} has {len(arrays[key])} entries but class_ids has {n}")
    if arrays["instance_mask"].max(initial=0) > n:
        raise SceneFileError(f"{where}: instance_mask refers to object {arrays['instance_mask'].max()} of {n}")
    if not np.all(np.isfinite(arrays["depth"])):
        raise SceneFileError(f"{where}: depth contains NaN or inf")


def load_scene(path, check: bool = True) -> dict:
    """Read a scene ``.npz`` into a dict of arrays; a clear :class:`SceneFileError` names a bad file."""
    path = Path(path)
    if not path.is_file():
        raise SceneFileError(f"{path}: no such scene file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as exc:
        raise SceneFileError(f"{path}: cannot be read ({type(exc).__name__}: {exc}); the file is truncated "
                             f"or corrupted -- delete it and rerun the generator, which regenerates it") from exc
    if check:
        check_arrays(arrays, str(path))
    return arrays


def scene_path(out: Path, index: int) -> Path:
    return Path(out) / f"scene_{index:05d}.npz"


# ------------------------------------------------------------------------------------------ generator
_WORKER: dict = {}


def instance_store_path(cfg: Config, split: str) -> Path:
    """Where :func:`instance_store` keeps the instances of a split of ``cfg``."""
    cats, distractors = instance_seeds(cfg, split)
    return shapes.instance_store_path(split, len(next(iter(cats.values()))), len(distractors))


def instance_store(cfg: Config, split: str, progress: bool = True) -> Path:
    """The instance store of a split's shapes (``shapes.build_instance_store``), built once if missing.

    Every generator process loads it instead of building the meshes of the instances it meets.
    """
    path = instance_store_path(cfg, split)
    if not path.exists():
        cats, distractors = instance_seeds(cfg, split)
        jobs = [(c, int(s)) for c, seeds in cats.items() for s in seeds]
        jobs += [(shapes.DISTRACTOR_ID, int(s)) for s in distractors]
        shapes.build_instance_store(jobs, path, progress=progress)
    return path


def _worker_init(cfg: Config, split: str, seed: int, out: str, store: str | None = None,
                 pool_worker: bool = False) -> None:
    """Set up a generator process: ``cfg`` (a frozen ``Config``, pickled to pool workers), the split, a renderer."""
    if pool_worker:
        # One generator process per core: llvmpipe's own raster threads would only compete with the other
        # worker (rasterising in the calling thread costs less CPU time per scene; see docs/experiments.md,
        # "Scene generator speed").
        os.environ.setdefault("LP_NUM_THREADS", "0")
    from . import render  # OpenGL: loaded after LP_NUM_THREADS is set

    if store is not None:
        shapes.load_instance_store(store)
    _WORKER.update(cfg=cfg, split=split, seed=seed, out=Path(out),
                   renderer=render.get_renderer(cfg.render.width, cfg.render.height))


def _worker_make(index: int) -> int:
    w = _WORKER
    save_scene(scene_path(w["out"], index), make_scene(w["cfg"], w["split"], index, w["seed"], w["renderer"]))
    return index


def pool_context():
    """Worker processes without an inherited OpenGL context or torch thread pool: forked from a clean server
    process that has imported the generator once (so each later pool starts in a fraction of a second: about 0.5 s instead of
    2 s for two workers), or spawned where there is no fork server."""
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["csnap_lib.dataset", "csnap_lib.render"])
    return ctx


def parse_shard(shard: str | None) -> tuple[int, int]:
    """``"K/N"`` -> ``(K, N)`` with 1 <= K <= N; ``None`` -> ``(1, 1)``."""
    if shard is None:
        return 1, 1
    try:
        k, n = (int(x) for x in shard.split("/"))
    except ValueError as exc:
        raise ValueError(f"--shard must look like K/N (e.g. 2/4), got {shard!r}") from exc
    if not 1 <= k <= n:
        raise ValueError(f"--shard K/N needs 1 <= K <= N, got {shard!r}")
    return k, n


def generate(cfg: Config, split: str, n: int, seed: int, out, workers: int = 1,
             shard: str | None = None, progress: bool = True) -> dict:
    """Generate scenes ``0..n-1`` (or one shard of them) of ``cfg`` into ``out``; returns the manifest (notebook 03).

    ``cfg`` is a ``Config`` (a preset or a ``replace``-d copy); its manifest records ``cfg.name`` as the preset.
    Finished files are skipped, so an interrupted run resumes where it stopped. A folder whose manifest records
    other generation settings (:func:`split_parameters`) has its scenes deleted and regenerated; a folder of
    another split, or with an unreadable manifest, or with scenes of another image size but no manifest, raises
    a ``ValueError`` instead (its files are left alone).
    """
    if not isinstance(cfg, Config):
        hint = f"; for a preset name pass config.preset({cfg!r})" if isinstance(cfg, str) else ""
        raise TypeError(f"cfg: expected a Config, got {type(cfg).__name__}{hint}")
    check_split(split)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    k, num = parse_shard(shard)
    out = paths.ensure_dir(Path(out))
    params = split_parameters(cfg, split, seed)
    changed = _stale_parameters(out, params)
    if changed is not None:
        stale = sorted(out.glob("scene_*.npz"))
        print(f"{out}: its {len(stale)} scenes were generated with other settings ({changed}); deleting them and "
              f"generating the split again")
        for p in stale:
            p.unlink(missing_ok=True)  # another process regenerating the same folder may have been first
    mine = sum(1 for i in range(n) if i % num == k - 1)
    manifest = {
        "format_version": FORMAT_VERSION,
        "generator_version": shapes.GENERATOR_VERSION,
        "preset": cfg.name,
        "split": split,
        "seed": int(seed),
        "n": int(n),
        "shard": f"{k}/{num}",
        "count": mine,
        "width": cfg.render.width,
        "height": cfg.render.height,
        "K": geometry.intrinsics_of(cfg).tolist(),
        "split_parameters": params,
        "parameters": {"shapes": cfg.to_dict()["shapes"], "data": cfg.to_dict()["data"],
                       "instances_per_class": params["instances_per_class"],
                       "metric_extent_range": params["metric_extent_range"]},
    }
    # written first, so that an interrupted run leaves a folder that says what its scenes are
    with atomic_write(out / "manifest.json", "w") as f:
        json.dump(manifest, f, indent=2)
    todo = [i for i in range(n) if i % num == k - 1 and not scene_path(out, i).exists()]
    if todo:
        store = str(instance_store(cfg, split, progress=progress))
        bar = tqdm(total=len(todo), desc=f"{cfg.name}/{split}", unit="scene", disable=not progress)
        if workers <= 1:
            _worker_init(cfg, split, seed, str(out), store)
            for i in todo:
                _worker_make(i)
                bar.update()
        else:
            ctx = pool_context()
            with ctx.Pool(workers, initializer=_worker_init,
                          initargs=(cfg, split, seed, str(out), store, True)) as pool:
                for _ in pool.imap_unordered(_worker_make, todo, chunksize=4):
                    bar.update()
        bar.close()
    return manifest


def split_parameters(cfg: Config, split: str, seed: int) -> dict:
    """The settings a split's scenes are generated with, besides their number (in its manifest; notebook 03).

    Format and generator versions, split, seed, image size, instance pools, objects per scene, the chance of a
    distractor and the metric size ranges, and the camera band where it is not the default one (so the
    manifests of splits generated before the band was configurable still match). :func:`generate` compares
    them with the manifest of a folder it resumes, so that scenes generated with other settings are
    regenerated, not mixed in. A change of the scene or render code itself is seen only where it comes with a
    new ``shapes.GENERATOR_VERSION``.
    """
    cats, distractors = instance_seeds(cfg, split)
    band = {} if cfg.data.default_cameras else {"camera_distance_m": list(cfg.data.camera_distance_m),
                                                 "camera_elevation_deg": list(cfg.data.camera_elevation_deg),
                                                 **{k: getattr(cfg.data, k) for k in ("focal_scale", "layout_scale")
                                                    if getattr(cfg.data, k) != 1.0}}
    return json.loads(json.dumps({
        "format_version": FORMAT_VERSION,
        "generator_version": shapes.GENERATOR_VERSION,
        "split": split,
        "seed": int(seed),
        "width": int(cfg.render.width),
        "height": int(cfg.render.height),
        "instances_per_class": len(next(iter(cats.values()))),
        "distractor_instances": len(distractors),
        "min_objects": int(cfg.data.min_objects),
        "max_objects": int(cfg.data.max_objects),
        "p_distractor": float(cfg.data.p_distractor),
        "metric_extent_range": {str(c): r for c, r in scenes.METRIC_EXTENT_RANGE.items()},
        **band,
    }))


def _manifest_parameters(m: dict) -> dict:
    """:func:`split_parameters` as recorded by a manifest (rebuilt for manifests written before it existed,
    whose splits all drew from the distractor pools of :data:`N_DISTRACTORS`)."""
    if "split_parameters" in m:
        if not isinstance(m["split_parameters"], dict):
            raise ValueError("its split_parameters are not a mapping")
        return m["split_parameters"]
    p = m.get("parameters", {})
    d = p.get("data", {})
    return {"format_version": m.get("format_version"), "generator_version": m.get("generator_version"),
            "split": m.get("split"), "seed": m.get("seed"), "width": m.get("width"), "height": m.get("height"),
            "instances_per_class": p.get("instances_per_class"),
            "distractor_instances": N_DISTRACTORS.get(m.get("split")),
            "min_objects": d.get("min_objects"), "max_objects": d.get("max_objects"),
            "p_distractor": d.get("p_distractor"), "metric_extent_range": p.get("metric_extent_range")}


def _stale_parameters(out: Path, params: dict) -> str | None:
    """What of ``params`` the scenes in ``out`` were generated with otherwise, in words; ``None`` if nothing.

    Raises a ``ValueError`` (and deletes nothing) where the folder is not this split's: its manifest names
    another split or cannot be read, or it has no manifest but scenes of another image size.
    """
    path = out / "manifest.json"
    if not path.exists():
        first = next(iter(sorted(out.glob("scene_*.npz"))), None)
        if first is not None:
            size = load_scene(first, check=False)["depth"].shape
            if size != (params["height"], params["width"]):
                raise ValueError(f"{out} holds scenes of size {size[1]}x{size[0]} and no manifest, but this split's "
                                 f"are {params['width']}x{params['height']}: another output folder, or delete "
                                 f"those scenes to generate the split here")
        return None  # scenes of an interrupted run, written before manifests were written first
    try:
        m = json.loads(path.read_text())
        if not isinstance(m, dict):
            raise ValueError("it is not a JSON object")
        old = _manifest_parameters(m)
    except (ValueError, AttributeError, TypeError) as exc:
        raise ValueError(f"{path} cannot be read ({exc}); delete it (and the scenes, unless you know they are "
                         f"this split's) and run again") from exc
    if old.get("split") != params["split"]:
        raise ValueError(f"{out} holds the {old.get('split')!r} split, not {params['split']!r}: another output "
                         f"folder, or delete its scenes and manifest to generate the split here")
    diff = [f"{k} {old.get(k)!r} -> {params.get(k)!r}" if k != "metric_extent_range" else "metric_extent_range"
            for k in [*params, *(k for k in old if k not in params)] if old.get(k) != params.get(k)]
    return ", ".join(diff) or None


def ensure_split(cfg: Config, split: str, workers: int | None = None, progress: bool = True) -> Path:
    """Generate the split of ``cfg`` under ``paths.split_dir`` if it is missing or incomplete; return the folder.

    Its ``cfg.scene_count(split)`` scenes from ``cfg.scene_seed(split)`` (used from notebook 05 on).
    """
    out = paths.split_dir(cfg, split)
    n = cfg.scene_count(split)
    if workers is None:
        workers = 1 if n < 64 else min(2, os.cpu_count() or 1)
    generate(cfg, split, n, cfg.scene_seed(split), out, workers=workers, progress=progress)
    return out


# --------------------------------------------------------------------------------------------- loader
class SceneDataset:
    """A map-style dataset (usable with ``torch.utils.data.DataLoader``) over a folder of scene files.

    ``dataset[i]`` returns the dict of :func:`load_scene` (numpy arrays: inputs and raw ground truth).
    Every file is validated when read; a bad file raises :class:`SceneFileError` naming it.
    """

    def __init__(self, root, expect_size: tuple[int, int] | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: no such split folder; generate it with "
                                    f"`python -m csnap_lib.dataset generate ...` or dataset.ensure_split(cfg, split)")
        self.files = sorted(self.root.glob("scene_*.npz"))
        if not self.files:
            raise FileNotFoundError(f"{self.root}: holds no scene_*.npz files")
        self.expect_size = expect_size
        manifest = self.root / "manifest.json"
        self.manifest = json.loads(manifest.read_text()) if manifest.exists() else None

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> dict:
        arrays = load_scene(self.files[i])
        if self.expect_size is not None and arrays["depth"].shape != tuple(self.expect_size):
            raise SceneFileError(f"{self.files[i]}: image size {arrays['depth'].shape} but this dataset expects "
                                 f"{tuple(self.expect_size)} (a file from another preset?)")
        arrays["path"] = str(self.files[i])
        return arrays


# ------------------------------------------------------------------------------------------------ CLI
def _shard_arg(text: str) -> str:
    """An argparse ``type`` for ``--shard K/N`` (a usage error unless 1 <= K <= N)."""
    try:
        parse_shard(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).replace("--shard ", "")) from None
    return text


def main(argv=None, prog: str = "python -m csnap_lib.dataset") -> None:
    """``python -m csnap_lib.dataset generate --preset P --split S ...``: generate (or resume) a split."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser("generate", help="generate (or resume) a split")
    g.add_argument("--preset", choices=PRESET_NAMES, required=True)
    g.add_argument("--split", choices=SPLITS, required=True)
    g.add_argument("--n", type=non_negative_int, help="number of scenes (default: the preset's split size)")
    g.add_argument("--seed", type=non_negative_int, help="generator seed (default: the preset's seed of the split)")
    g.add_argument("--out", type=Path, help="output folder (default: data_small/<preset>/<split>)")
    g.add_argument("--workers", type=positive_int, default=1)
    g.add_argument("--shard", type=_shard_arg, help="K/N: generate only the K-th of N disjoint parts")
    args = parser.parse_args(argv)
    if args.out is not None and output_dir_problem(args.out):
        g.error(f"argument --out: {output_dir_problem(args.out)}")
    cfg = preset(args.preset)
    n = cfg.scene_count(args.split) if args.n is None else args.n
    seed = cfg.scene_seed(args.split) if args.seed is None else args.seed
    out = args.out or paths.split_dir(args.preset, args.split)
    manifest = generate(cfg, args.split, n, seed, out, workers=args.workers, shard=args.shard)
    print(f"{out}: {manifest['count']} scenes ({args.preset}/{args.split}, seed {seed}, shard {manifest['shard']})")


if __name__ == "__main__":
    sys.exit(run_cli(main))
