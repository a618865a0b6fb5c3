"""Average-precision curves in the style of the paper's Fig. 6 (notebook ``09``).

Three panels, as in the NOCS / object-deformnet evaluation plots: 3D IoU AP against the IoU threshold,
rotation AP against the degree threshold (translation ignored) and translation AP against the centimetre
threshold (rotation ignored). One line per class, the mean dashed.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from ..geometry import CLASS_NAMES

CLASS_COLORS = {1: "#1f77b4", 2: "#ff7f0e", 3: "#2ca02c", 4: "#d62728", 5: "#9467bd", 6: "#8c564b"}


def plot_ap_curves(iou_aps, pose_aps, iou_thresholds, degree_thresholds, shift_thresholds, title=None,
                   figsize=(10.0, 3.4)):
    """The three AP panels of paper Fig. 6 from :func:`csnap_lib.metrics.nocs_map`'s output (notebook 09).

    ``iou_aps`` (8, T) and ``pose_aps`` (8, D + 1, S + 1) as ``nocs_map`` returns them, with the thresholds
    given to it (without the 360 degrees / 100 cm it appends). The rotation panel reads the last shift column
    (100 cm: translation ignored), the translation panel the last degree row (360 degrees). Returns the figure.
    """
    iou_aps = np.asarray(iou_aps, dtype=np.float64)
    pose_aps = np.asarray(pose_aps, dtype=np.float64)
    iou_t = np.asarray(iou_thresholds, dtype=np.float64).reshape(-1)
    deg_t = np.asarray(degree_thresholds, dtype=np.float64).reshape(-1)
    sh_t = np.asarray(shift_thresholds, dtype=np.float64).reshape(-1)
    n_rows = len(CLASS_NAMES) + 1
    if iou_aps.shape != (n_rows, len(iou_t)):
        raise ValueError(f"plot_ap_curves: iou_aps expected shape {(n_rows, len(iou_t))}, got {iou_aps.shape}")
    if pose_aps.shape != (n_rows, len(deg_t) + 1, len(sh_t) + 1):
        raise ValueError(f"plot_ap_curves: pose_aps expected shape {(n_rows, len(deg_t) + 1, len(sh_t) + 1)} "
                         f"(thresholds plus the appended 360 deg / 100 cm), got {pose_aps.shape}")

    fig, (ax_iou, ax_rot, ax_tr) = plt.subplots(1, 3, figsize=figsize, sharey=True)
    curves = [(ax_iou, 100.0 * iou_t, iou_aps, "3D IoU", "IoU threshold (%)", (0, 100)),
              (ax_rot, deg_t, pose_aps[:, :len(deg_t), -1], "Rotation", "degree", (0, float(deg_t.max()))),
              (ax_tr, sh_t, pose_aps[:, -1, :len(sh_t)], "Translation", "centimetre", (0, float(sh_t.max())))]
    for ax, x, table, name, xlabel, xlim in curves:
        for c in range(1, len(CLASS_NAMES)):
            ax.plot(x, 100.0 * table[c], color=CLASS_COLORS[c], lw=1.5, label=CLASS_NAMES[c])
        ax.plot(x, 100.0 * table[-1], color="k", ls="--", lw=2.0, label="mean")
        ax.set_title(name, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_xlim(*xlim)
        ax.set_ylim(0, 101)
        ax.grid(alpha=0.4)
    ax_iou.set_ylabel("average precision (%)")
    ax_tr.legend(loc="lower right", fontsize="small")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig
