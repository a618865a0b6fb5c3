"""Figures of the network's stride-8 maps: heatmaps over images and the 141 channels as images (notebooks 05, 06)."""

from __future__ import annotations

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import ListedColormap
from matplotlib.patches import Patch

from .. import geometry
from ..geometry import CLASS_NAMES
from ..layout import LATENT, PARAM_DIM, ROTATION, SCALE, TRANSLATION


def _to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x)


def _squeeze_map(x) -> np.ndarray:
    a = _to_numpy(x)
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise ValueError(f"expected a 2-D map (h, w), got shape {a.shape}")
    return a


def heatmap_overlay(ax, rgb, heatmap, peaks=None, stride: int = 8, alpha: float = 0.55, cmap: str = "magma",
                    vmax: float = 1.0, title: str | None = None, colorbar: bool = False):
    """Draw ``heatmap`` (h, w) over the image ``rgb`` (H, W, 3), cells stretched over their 8x8 pixels.

    ``peaks`` (``(row, col, score)`` tuples) are marked at their cell centres. Returns the image artist
    (notebook 05).
    """
    img = _to_numpy(rgb)
    heat = _squeeze_map(heatmap)
    H, W = img.shape[:2]
    if heat.shape != (H // stride, W // stride):
        raise ValueError(f"heatmap {heat.shape} does not match an image {H}x{W} at stride {stride}")
    ax.imshow(img)
    art = ax.imshow(np.clip(heat, 0, vmax), extent=(-0.5, W - 0.5, H - 0.5, -0.5), cmap=cmap, alpha=alpha,
                    vmin=0, vmax=vmax, interpolation="nearest")
    if peaks:
        off = (stride - 1) / 2
        ax.scatter([stride * p[1] + off for p in peaks], [stride * p[0] + off for p in peaks], s=60,
                   facecolors="none", edgecolors="cyan", linewidths=1.6)
    if colorbar:
        ax.figure.colorbar(art, ax=ax, fraction=0.035, pad=0.02)
    if title:
        ax.set_title(title, fontsize=9)
    ax.set_axis_off()
    return art


def heatmap_panels(rgb, maps: dict, peaks: dict | None = None, stride: int = 8, size: float = 3.2):
    """One :func:`heatmap_overlay` panel per entry of ``maps`` (``{title: heatmap}``), side by side, with one
    colour bar (the heatmap value, 0 to 1) on the last panel.

    ``peaks`` optionally maps the same titles to peak lists. Returns the figure (notebook 05).
    """
    n = len(maps)
    H, W = _to_numpy(rgb).shape[:2]
    fig, axes = plt.subplots(1, n, figsize=(size * n, size * H / W + 0.4), squeeze=False)
    for k, (ax, (title, heat)) in enumerate(zip(axes[0], maps.items())):
        heatmap_overlay(ax, rgb, heat, (peaks or {}).get(title), stride=stride, title=title, colorbar=k == n - 1)
    fig.tight_layout()
    return fig


def _panel(ax, a, mask, title, cmap="coolwarm", symmetric=True):
    a = np.where(mask, a, np.nan) if mask is not None else a
    finite = a[np.isfinite(a)]
    if finite.size:
        lim = np.abs(finite).max() if symmetric else None
        vmin, vmax = (-lim, lim) if symmetric else (finite.min(), finite.max())
        if vmin == vmax:
            vmin, vmax = vmin - 1e-6, vmax + 1e-6
    else:
        vmin, vmax = -1, 1
    cm = matplotlib.colormaps[cmap].copy()
    cm.set_bad("0.85")
    art = ax.imshow(a, cmap=cm, vmin=vmin, vmax=vmax, interpolation="nearest")
    ax.set_title(title, fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    return art


def param_channels_figure(params, mask=None, latent_channels: int = 6, size: float = 1.9):
    """The 141 channels of a parameter map ``(141, h, w)`` as images, one row per group (notebook 06).

    Row 1: the first ``latent_channels`` code channels; row 2: the 9 rotation entries ``R_ij``; row 3: the
    translation ``t_x, t_y, t_z`` (m) and the scale ``s`` (m). With ``mask`` (h, w) the cells outside it are
    grey (they never enter the loss). Returns the figure.
    """
    p = _to_numpy(params)
    while p.ndim > 3 and p.shape[0] == 1:
        p = p[0]
    if p.ndim != 3 or p.shape[0] != PARAM_DIM:
        raise ValueError(f"param_channels_figure: expected ({PARAM_DIM}, h, w), got {p.shape}")
    m = None if mask is None else _squeeze_map(mask).astype(bool)
    h, w = p.shape[1:]
    cols = max(9, latent_channels)
    fig, axes = plt.subplots(3, cols, figsize=(size * cols, 3 * size * h / w + 0.9), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for k in range(latent_channels):
        axes[0, k].set_axis_on()
        _panel(axes[0, k], p[LATENT.start + k], m, f"code[{k}]")
    for k in range(9):
        axes[1, k].set_axis_on()
        _panel(axes[1, k], p[ROTATION.start + k], m, f"R{k // 3}{k % 3}")
    for k, name in enumerate(("t_x (m)", "t_y (m)")):
        axes[2, k].set_axis_on()
        fig.colorbar(_panel(axes[2, k], p[TRANSLATION.start + k], m, name), ax=axes[2, k], fraction=0.04)
    axes[2, 2].set_axis_on()
    art = _panel(axes[2, 2], p[TRANSLATION.start + 2], m, "t_z (m)", cmap="viridis", symmetric=False)
    fig.colorbar(art, ax=axes[2, 2], fraction=0.04)
    axes[2, 3].set_axis_on()
    art = _panel(axes[2, 3], p[SCALE.start], m, "s (m)", cmap="viridis", symmetric=False)
    fig.colorbar(art, ax=axes[2, 3], fraction=0.04)
    fig.suptitle("141-D parameter map: shape code (row 1, first channels), rotation (row 2), t and s (row 3)",
                 fontsize=9)
    fig.tight_layout()
    return fig


def class_map_overlay(ax, rgb, semantic, stride: int = 8, alpha: float = 0.5, title: str | None = None,
                      legend: bool = True):
    """Draw a class-id map (h, w) (0 = background, transparent) over ``rgb`` (H, W, 3) with one colour per class,
    and (``legend``) a legend of the classes present (notebook 06)."""
    img = _to_numpy(rgb)
    sem = _squeeze_map(semantic).astype(float)
    H, W = img.shape[:2]
    colours = ["#00000000", "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]
    ax.imshow(img)
    ax.imshow(np.where(sem > 0, sem, np.nan), extent=(-0.5, W - 0.5, H - 0.5, -0.5), cmap=ListedColormap(colours),
              vmin=-0.5, vmax=6.5, alpha=alpha, interpolation="nearest")
    present = [int(c) for c in np.unique(sem[np.isfinite(sem)]) if 0 < c < len(colours)]
    if legend and present:
        ax.legend(handles=[Patch(color=colours[c], alpha=0.8, label=CLASS_NAMES[c]) for c in present],
                  fontsize=7, loc="lower left", framealpha=0.7)
    if title:
        ax.set_title(title, fontsize=9)
    ax.set_axis_off()


def loss_curves(history: dict, ax=None, log: bool = True, title: str | None = None, smooth: int = 0):
    """Plot ``{name: [values per step]}`` as lines (log scale by default). Returns the axes.

    With ``smooth > 1`` each curve is drawn faintly and, on top, its running mean over ``smooth`` steps.
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 3))
    for name, values in history.items():
        v = np.asarray(values, dtype=np.float64)
        steps = np.arange(1, len(v) + 1)
        if smooth > 1 and len(v) >= smooth:
            line = ax.plot(steps, v, lw=0.8, alpha=0.3)[0]
            mean = np.convolve(v, np.ones(smooth) / smooth, mode="valid")
            ax.plot(steps[smooth - 1:], mean, lw=1.6, color=line.get_color(), label=f"{name} (mean of {smooth})")
        else:
            ax.plot(steps, v, label=name, lw=1.2)
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def live_loss_panels(live: dict, reference: dict | None = None, terms=("total", "heatmap", "o3d", "depth",
                     "semantic", "facing"), max_step: int | None = None, title: str | None = None,
                     log_x: bool = True):
    """One panel per loss term: a run's logged means against a reference run's (notebook 07).

    ``live`` and ``reference`` are per-step logs ``{"step": [...], term: [...]}`` (``history["steps"]`` of a
    network checkpoint: each value is the term's mean over the steps since the previous entry). The
    reference is drawn in grey up to ``max_step`` (default: twice the live run's last step), on a logarithmic
    step axis with ``log_x`` so that a short run's start and a long run's end both show. Returns the figure.
    """
    terms = [t for t in terms if t in live or (reference and t in reference)]
    fig, axes = plt.subplots(1, len(terms), figsize=(2.6 * len(terms), 2.4), squeeze=False)
    last = live["step"][-1] if live.get("step") else 1
    max_step = max_step or 2 * last
    for ax, term in zip(axes[0], terms):
        if reference and term in reference:
            steps = np.asarray(reference["step"])
            keep = steps <= max_step
            ax.plot(steps[keep], np.asarray(reference[term])[keep], color="0.6", lw=2, label="shipped run")
        if term in live and live.get("step"):
            ax.plot(live["step"], live[term], "o-", ms=3, color="#d62728", lw=1.4, label="this run")
        ax.set_yscale("log")
        if log_x:
            ax.set_xscale("log")
            ax.set_xlim(min(10, last), max_step)
        else:
            ax.set_xlim(0, max_step)
        ax.set_xlabel("optimiser step" + (" (log scale)" if log_x else ""))
        ax.set_title(term, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("loss (mean per log interval)")
    axes[0][0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def points_overlay(ax, rgb, clouds, K, colors=None, size: float = 1.0, title: str | None = None):
    """Project camera-frame point clouds (a list of ``(n, 3)``) onto ``rgb`` with ``K``, one colour each (notebook 06)."""
    img = _to_numpy(rgb)
    H, W = img.shape[:2]
    ax.imshow(img)
    palette = colors or ["#ff3b30", "#34c759", "#0a84ff", "#ffd60a", "#bf5af2", "#64d2ff", "#ff9f0a", "#ffffff"]
    for k, pts in enumerate(clouds):
        p = np.asarray(pts, dtype=np.float64)
        p = p[p[:, 2] > 1e-3]
        if len(p) == 0:
            continue
        uv = geometry.project(p, K)
        ax.scatter(uv[:, 0], uv[:, 1], s=size, c=palette[k % len(palette)], linewidths=0)
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    if title:
        ax.set_title(title, fontsize=9)
    ax.set_axis_off()
