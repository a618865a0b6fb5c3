"""Instance identity: category ids, instance seeds, shape ids and the train / val / test splits (notebook ``02``).

Every procedural instance is named by two integers ``(class_id, seed)``; its global id is
``class_id * 10000 + seed``. The seeds are split so that the test scenes contain only *novel* instances (as
NOCS evaluates on unseen objects): train seeds ``0..n-1``, val ``1000..``, test ``2000..``.
This is the lowest module of :mod:`csnap_lib.shapes`: it builds nothing and imports only numpy.
"""

from __future__ import annotations

import numpy as np

from ..config import check_split

CATEGORY_IDS = (1, 2, 3, 4, 5, 6)
DISTRACTOR_ID = 0
SPLIT_OFFSETS = {"train": 0, "val": 1000, "test": 2000}
_SEED_STRIDE = 10000  # shape_id = class_id * 10000 + seed


def _check_class(class_id, allow_distractor: bool = True) -> int:
    ok = (0,) + CATEGORY_IDS if allow_distractor else CATEGORY_IDS
    if not isinstance(class_id, (int, np.integer)) or int(class_id) not in ok:
        raise ValueError(f"class_id: expected one of {ok}, got {class_id!r}")
    return int(class_id)


def _check_seed(seed) -> int:
    if not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < _SEED_STRIDE:
        raise ValueError(f"seed: expected an integer in [0, {_SEED_STRIDE}), got {seed!r}")
    return int(seed)


def shape_id(class_id: int, seed: int) -> int:
    """The global instance id ``class_id * 10000 + seed`` (notebook 02)."""
    return _check_class(class_id) * _SEED_STRIDE + _check_seed(seed)


def parse_shape_id(sid: int) -> tuple[int, int]:
    """Inverse of :func:`shape_id`: ``sid -> (class_id, seed)`` (notebook 02)."""
    if not isinstance(sid, (int, np.integer)) or int(sid) < 0:
        raise ValueError(f"shape id: expected a non-negative integer, got {sid!r}")
    class_id, seed = divmod(int(sid), _SEED_STRIDE)
    return _check_class(class_id), seed


def split_seeds(split: str, n: int) -> np.ndarray:
    """Instance seeds of a split: train ``0..n-1``, val ``1000..1000+n-1``, test ``2000..`` (notebook 02).

    The three ranges never overlap (``n <= 1000``), so val and test instances are novel objects.
    """
    check_split(split)
    if not isinstance(n, (int, np.integer)) or not 0 <= int(n) <= 1000:
        raise ValueError(f"n: expected an integer in [0, 1000] (instances per category), got {n!r}")
    return np.arange(int(n), dtype=np.int64) + SPLIT_OFFSETS[split]


def seed_split(seed: int) -> str:
    """Which split an instance seed belongs to: ``"train"``, ``"val"`` or ``"test"`` (notebook 02)."""
    seed = _check_seed(seed)
    if seed < 1000:
        return "train"
    if seed < 2000:
        return "val"
    if seed < 3000:
        return "test"
    raise ValueError(f"seed {seed} is in no split (train 0-999, val 1000-1999, test 2000-2999)")
