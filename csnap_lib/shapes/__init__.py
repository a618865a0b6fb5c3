"""Procedural objects of the six NOCS categories, in the canonical frame (notebook ``02``).

CenterSnap learns its shape codes from ShapeNet CAD models; this course generates its own objects instead,
so that everything runs offline and every instance is reproducible from two integers:
``(class_id, seed)``. One generator per NOCS category (ids from ``geometry.CLASS_NAMES``; how each is
built: :mod:`csnap_lib.shapes.generators`), class 0 gives a distractor.

Canonical frame (the style guide's NOCS convention, see ``geometry``): **y up**, centred on the centre of
the axis-aligned bounding box, **unit bounding-box diagonal**. The "front" of each category:

* bottle, bowl, can: symmetric about y (the opening / cap points to +y); x and z carry no meaning.
* mug: opening to +y, **handle towards +x** (at z = 0).
* laptop: base in the x-z plane, hinge along x at the back (-z); the keyboard is on top of the base
  and the screen faces **+z** when the lid is open.
* camera: lens axis along **+z**, viewfinder and shutter button on top (+y), hand grip at -x (the
  photographer's right hand when standing behind the camera, looking along +z).

Each :class:`Shape` carries its mesh, named parts (each part is a closed, watertight mesh; parts may
overlap), the 2048-point area-weighted surface sample that the auto-encoder reconstructs (notebook 04),
and its canonical bounding-box extents ``size`` (whose norm is 1).

Instance seeds are split so that the test scenes contain only *novel* instances (as NOCS evaluates on
unseen objects): train seeds ``0..n-1``, val ``1000..``, test ``2000..`` (:func:`split_seeds`).

The package re-exports every name below, so ``shapes.X`` works whichever submodule holds ``X``. Its
submodules, each importing only the ones listed before it:

* ``ids``: category ids, seeds, shape ids and splits (:func:`shape_id`, :func:`split_seeds`);
* ``meshes``: mesh building blocks (:func:`sample_surface`, :func:`revolve_profile`, boxes, tubes);
* ``generators``: the six category generators, :data:`PARAM_SPACES`, :func:`sample_params`;
* ``instances``: :class:`Shape`, :func:`build_shape`, the cached :func:`make_shape`, the shape bank and
  the instance store.
"""

from .generators import (
    DISTRACTOR_KINDS,
    GENERATOR_VERSION,
    PARAM_SPACES,
    STYLE_RANGES,
    param_space,
    profile,
    sample_params,
    unnormalized_parts,
)
from .ids import CATEGORY_IDS, DISTRACTOR_ID, SPLIT_OFFSETS, parse_shape_id, seed_split, shape_id, split_seeds
from .instances import (
    N_POINTS,
    Shape,
    ShapeBank,
    _from_store,  # noqa: F401  (the tests read the instance store directly)
    build_instance_store,
    build_shape,
    instance_store_path,
    load_instance_store,
    make_distractor,
    make_shape,
    shape_bank,
    shape_bank_path,
    unload_instance_stores,
)
from .meshes import revolve_profile, sample_surface

__all__ = [
    "CATEGORY_IDS", "DISTRACTOR_ID", "DISTRACTOR_KINDS", "GENERATOR_VERSION", "N_POINTS", "PARAM_SPACES",
    "SPLIT_OFFSETS", "STYLE_RANGES", "Shape", "ShapeBank", "build_instance_store", "build_shape",
    "instance_store_path", "load_instance_store", "make_distractor", "make_shape", "param_space",
    "parse_shape_id", "profile", "revolve_profile", "sample_params", "sample_surface", "seed_split",
    "shape_bank", "shape_bank_path", "shape_id", "split_seeds", "unload_instance_stores", "unnormalized_parts",
]
