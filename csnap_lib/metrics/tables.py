"""The published numbers of the CenterSnap paper and the markdown tables that set ours beside them (notebook ``09``).

:data:`PAPER_TABLE1_CAMERA25` / :data:`PAPER_TABLE1_REAL275` hold paper Table I (mAP in percent), the
``PAPER_TABLE2_*_CD`` dicts paper Table II (Chamfer distance x 1e-2). :func:`results_table_markdown`
and :func:`chamfer_table_markdown` print ours in the same layouts, from :func:`csnap_lib.metrics.summarize`
and :func:`csnap_lib.metrics.chamfer_per_category`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..geometry import CATEGORY_NAMES

TABLE1_KEYS = ("iou25", "iou50", "5deg5cm", "5deg10cm", "10deg5cm", "10deg10cm")
TABLE1_HEADERS = ("IOU25", "IOU50", "5°5cm", "5°10cm", "10°5cm", "10°10cm")

PAPER_TABLE1_CAMERA25 = {
    "CenterSnap": {"iou25": 93.2, "iou50": 92.3, "5deg5cm": 63.0, "5deg10cm": 69.5, "10deg5cm": 79.5,
                   "10deg10cm": 87.9},
    "CenterSnap-R": {"iou25": 93.2, "iou50": 92.5, "5deg5cm": 66.2, "5deg10cm": 71.7, "10deg5cm": 81.3,
                     "10deg10cm": 87.9},
}
"""Paper Table I, CAMERA25 columns (mAP in percent): direct regression and with ICP refinement."""

PAPER_TABLE1_REAL275 = {
    "CenterSnap": {"iou25": 83.5, "iou50": 80.2, "5deg5cm": 27.2, "5deg10cm": 29.2, "10deg5cm": 58.8,
                   "10deg10cm": 64.4},
    "CenterSnap-R": {"iou25": 83.5, "iou50": 80.2, "5deg5cm": 29.1, "5deg10cm": 31.6, "10deg5cm": 64.3,
                     "10deg10cm": 70.9},
}
"""Paper Table I, REAL275 columns (mAP in percent)."""

PAPER_TABLE2_CAMERA25_CD = {"bottle": 0.11, "bowl": 0.10, "camera": 0.29, "can": 0.13, "laptop": 0.07,
                            "mug": 0.12, "mean": 0.14}
"""Paper Table II, CenterSnap row, CAMERA25: Chamfer distance in units of 1e-2 (i.e. 0.11 means 0.0011)."""

PAPER_TABLE2_REAL275_CD = {"bottle": 0.13, "bowl": 0.10, "camera": 0.43, "can": 0.09, "laptop": 0.07,
                           "mug": 0.06, "mean": 0.15}
"""Paper Table II, CenterSnap row, REAL275: Chamfer distance in units of 1e-2."""


def _fmt(x) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.1f}"


def results_table_markdown(direct: Mapping, refined: Mapping | None = None,
                           title: str = "Ours (course data)", refined_name: str = "CenterSnap-R (ICP, shape fit)") -> str:
    """A markdown table in the layout of paper Table I: the paper's CAMERA25 rows and ours (notebook 09).

    ``direct`` (and optionally ``refined``, after refinement, its row named ``refined_name``) are
    :func:`summarize` dicts, in percent.
    """
    for name, d in (("direct", direct), ("refined", refined)):
        if d is not None:
            missing = [k for k in TABLE1_KEYS if k not in d]
            if missing:
                raise ValueError(f"results_table_markdown: {name} lacks key(s) {missing}; pass summarize()'s dict")
    lines = ["| Method | " + " | ".join(TABLE1_HEADERS) + " |", "|---|" + "---:|" * len(TABLE1_HEADERS)]
    rows = [("CenterSnap (paper, CAMERA25)", PAPER_TABLE1_CAMERA25["CenterSnap"]),
            ("CenterSnap-R (paper, CAMERA25)", PAPER_TABLE1_CAMERA25["CenterSnap-R"]),
            (f"{title}: CenterSnap", direct)]
    if refined is not None:
        rows.append((f"{title}: {refined_name}", refined))
    for name, d in rows:
        lines.append(f"| {name} | " + " | ".join(_fmt(d[k]) for k in TABLE1_KEYS) + " |")
    return "\n".join(lines)


def _chamfer_row(name: str, values: Mapping, cols: list) -> str:
    """One markdown row of :func:`chamfer_table_markdown`: ``values`` x 100, the mean filled in when absent."""
    ours = {k: float(v) * 100.0 for k, v in values.items()}
    if "mean" not in ours:
        present = [ours[c] for c in CATEGORY_NAMES if c in ours]
        ours["mean"] = float(np.mean(present)) if present else float("nan")
    return f"| {name} | " + " | ".join("–" if c not in ours or not np.isfinite(ours[c]) else f"{ours[c]:.2f}"
                                       for c in cols) + " |"


def chamfer_table_markdown(per_category: Mapping, title: str = "Ours (course data)",
                           extra: Mapping[str, Mapping] | None = None) -> str:
    """Paper Table II layout (CAMERA25, Chamfer x 1e-2): the paper's CenterSnap row and ours (notebook 09).

    ``per_category`` maps category names (and optionally ``"mean"``) to Chamfer distances in squared units
    of the canonical frame (unit bounding-box diagonal), as :func:`chamfer_per_category` returns them;
    ``extra`` maps the titles of further rows (the refined reconstructions) to such mappings.
    """
    cols = list(CATEGORY_NAMES) + ["mean"]
    lines = ["| Method | " + " | ".join(c.capitalize() for c in cols) + " |", "|---|" + "---:|" * len(cols)]
    lines.append("| CenterSnap (paper, CAMERA25) | " + " | ".join(f"{PAPER_TABLE2_CAMERA25_CD[c]:.2f}" for c in cols)
                 + " |")
    lines.append(_chamfer_row(title, per_category, cols))
    lines.extend(_chamfer_row(name, values, cols) for name, values in (extra or {}).items())
    return "\n".join(lines)
