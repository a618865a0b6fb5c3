"""Input checks of the evaluation: the NOCS result dictionary and single boxes, poses and class ids (notebook ``09``).

:func:`validate_result` checks one result dictionary (the keys in :data:`RESULT_KEYS`, described in
:mod:`csnap_lib.metrics`) and returns a clean float64 / int64 copy; the private checks raise a
``ValueError`` that names the argument for one 4x4 sRT, one box-extent vector or one class id.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..geometry import NUM_CLASSES

RESULT_KEYS = ("gt_class_ids", "gt_RTs", "gt_scales", "gt_handle_visibility",
               "pred_class_ids", "pred_RTs", "pred_scales", "pred_scores")


def _class_id(c, name: str) -> int:
    if isinstance(c, (bool, np.bool_)) or not isinstance(c, (int, np.integer, float, np.floating)):
        raise ValueError(f"{name}: expected an integer class id 0..{NUM_CLASSES - 1}, got {c!r}")
    if float(c) != int(c) or not 0 <= int(c) < NUM_CLASSES:
        raise ValueError(f"{name}: expected an integer class id 0..{NUM_CLASSES - 1}, got {c!r}")
    return int(c)


def _matrix44(T, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 sRT matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: contains NaN or inf")
    return T


def _size3(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (3,):
        raise ValueError(f"{name}: expected box extents of shape (3,), got {x.shape}")
    if not np.all(np.isfinite(x)) or np.any(x < 0):
        raise ValueError(f"{name}: expected finite non-negative box extents, got {x}")
    return x


def validate_result(result: Mapping, index: int | None = None) -> dict:
    """Check one NOCS result dictionary and return a clean copy of its arrays (notebook 09).

    Raises ``ValueError`` naming the key, the expected and the actual shape. Empty arrays of any shape are
    accepted for an image without ground truth or without predictions (object-deformnet writes ``[]``).
    """
    where = "result" if index is None else f"results[{index}]"
    if not isinstance(result, Mapping):
        raise ValueError(f"{where}: expected a dict with keys {RESULT_KEYS}, got {type(result).__name__}")
    missing = [k for k in RESULT_KEYS if k not in result]
    if missing:
        raise ValueError(f"{where}: missing key(s) {missing}; a NOCS result needs {RESULT_KEYS}")
    out = {}
    for prefix, keys in (("gt", RESULT_KEYS[:4]), ("pred", RESULT_KEYS[4:])):
        ids_key = keys[0]
        ids = np.asarray(result[ids_key])
        if ids.ndim != 1 and ids.size > 0:
            raise ValueError(f"{where}['{ids_key}']: expected shape (n,), got {ids.shape}")
        n = int(ids.size)
        tails = {"_class_ids": (), "_RTs": (4, 4), "_scales": (3,), "_handle_visibility": (), "_scores": ()}
        for key in keys:
            a = np.asarray(result[key])
            tail = tails[key[len(prefix):]]
            expected = (n,) + tail
            if a.size == 0 and n == 0:
                a = a.reshape(expected)
            if a.shape != expected:
                raise ValueError(f"{where}['{key}']: expected shape {expected}, got {a.shape}")
            if a.size and not np.issubdtype(a.dtype, np.number) and a.dtype != np.bool_:
                raise ValueError(f"{where}['{key}']: expected a numeric array, got dtype {a.dtype}")
            a = a.astype(np.float64)
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{where}['{key}']: contains NaN or inf")
            out[key] = a
        cls = out[ids_key]
        if np.any(cls != np.round(cls)) or np.any((cls < 0) | (cls >= NUM_CLASSES)):
            raise ValueError(f"{where}['{ids_key}']: expected integer class ids 0..{NUM_CLASSES - 1}, "
                             f"got {np.unique(cls)}")
        out[ids_key] = cls.astype(np.int64)
        RTs = out[f"{prefix}_RTs"]
        bad = np.flatnonzero(~np.all(RTs[:, 3, :] == [0.0, 0.0, 0.0, 1.0], axis=1))
        if bad.size:
            raise ValueError(f"{where}['{prefix}_RTs'][{bad[0]}]: expected the bottom row [0, 0, 0, 1], "
                             f"got {RTs[bad[0], 3, :]}")
    return out
