"""Pictures of the shape auto-encoder (notebook ``04``): loss curves, reconstructions, the latent space.

* :func:`plot_loss_curve` and :class:`LiveLossPlot` -- the training loss (log scale), live while training;
* :func:`plot_reconstructions` -- input clouds above their reconstructions;
* :func:`plot_chamfer_vs_floor` -- per-category Chamfer distance next to the sampling floor;
* :func:`tsne_embedding` and :func:`plot_embedding` -- the t-SNE map of the shape codes (paper Fig. 3c);
* :func:`plot_cloud_strip` -- a row of point clouds (the interpolation between two codes).

Point clouds are drawn with ``viz.shapes3d`` (canonical y up, shown as matplotlib's z up).
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import display
from sklearn.manifold import TSNE

from ..geometry import CLASS_NAMES
from .shapes3d import CATEGORY_COLORS, new_axes, plot_points


def _smooth(values, window: int) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    if window <= 1 or len(v) < window:
        return v
    kernel = np.ones(window) / window
    head = np.cumsum(v[: window - 1]) / np.arange(1, window)  # running mean of the first few steps
    return np.concatenate([head, np.convolve(v, kernel, mode="valid")])


def plot_loss_curve(losses, ax=None, floor: float | None = None, smooth: int = 20, title: str | None = None,
                    label: str = "training Chamfer distance", color: str = "tab:blue"):
    """Per-step loss (faint) and its running mean (bold) on a log axis; ``floor`` draws a dashed line.

    Call it again with the same ``ax`` (and another ``color``) to add a second curve.
    """
    losses = np.asarray(losses, dtype=np.float64)
    if ax is None:
        _, ax = plt.subplots(figsize=(6.0, 3.2))
    steps = np.arange(1, len(losses) + 1)
    ax.plot(steps, losses, color=color, alpha=0.25, lw=0.8)
    ax.plot(steps, _smooth(losses, smooth), color=color, lw=2.0, label=label)
    if floor is not None:
        ax.axhline(floor, color="k", ls="--", lw=1.0, label=f"sampling floor {floor:.1e}")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("Chamfer distance")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    if title:
        ax.set_title(title)
    return ax


class LiveLossPlot:
    """Loss curves that redraw themselves in a notebook while training runs.

    ``live.callback(i)`` is a ``callback(step, loss)`` for ``train.train_autoencoder`` that feeds curve
    ``i`` (named ``labels[i]``); the figure is redrawn every ``every`` steps and by :meth:`close`, which
    leaves the final figure as the cell's output.
    """

    COLORS = ("tab:gray", "tab:blue", "tab:orange", "tab:green")

    def __init__(self, total_steps: int, every: int = 10, floor: float | None = None, title: str | None = None,
                 labels=("training Chamfer distance",)):
        self.total, self.every, self.floor, self.title = int(total_steps), max(1, int(every)), floor, title
        self.labels = tuple(labels)
        self.losses: list[list[float]] = [[] for _ in self.labels]
        self.fig, self.ax = plt.subplots(figsize=(6.0, 3.2))
        plt.close(self.fig)  # shown only through the display handle below
        self.handle = display(self.fig, display_id=True)

    def _draw(self):
        self.ax.clear()
        for i, (label, losses) in enumerate(zip(self.labels, self.losses)):
            if losses:
                plot_loss_curve(losses, ax=self.ax, floor=self.floor if i == 0 else None, title=self.title,
                                label=label, color=self.COLORS[i % len(self.COLORS)], smooth=10)
        self.ax.set_xlim(0, self.total)
        self.handle.update(self.fig)

    def callback(self, i: int = 0):
        """The ``callback(step, loss)`` that feeds curve ``i``."""

        def update(step: int, loss: float) -> None:
            self.losses[i].append(float(loss))
            if step % self.every == 0 or step == self.total:
                self._draw()

        return update

    def close(self) -> None:
        """Draw the final curves."""
        self._draw()


def plot_reconstructions(inputs, recons, titles=None, class_ids=None, cell: float = 1.9, s: float = 1.5,
                         row_labels=("input", "reconstruction")):
    """Two rows of 3D scatter plots: each input cloud above its reconstruction (notebook 04).

    ``inputs`` and ``recons`` are sequences of ``(N, 3)`` canonical clouds (their point counts may
    differ); ``class_ids`` colours each column by category.
    """
    k = len(inputs)
    if len(recons) != k:
        raise ValueError(f"plot_reconstructions: {k} inputs but {len(recons)} reconstructions")
    fig = plt.figure(figsize=(cell * k, cell * 2.1))
    for j in range(k):
        color = CATEGORY_COLORS[int(class_ids[j])] if class_ids is not None else None
        for i, cloud in enumerate((inputs[j], recons[j])):
            ax = new_axes(fig, (2, k, i * k + j + 1))
            plot_points(ax, cloud, color=color, s=s)
            if i == 0 and titles is not None:
                ax.set_title(titles[j], fontsize=9)
            if j == 0:
                ax.text2D(-0.08, 0.5, row_labels[i], transform=ax.transAxes, rotation=90, va="center",
                          fontsize=9)
    fig.subplots_adjust(left=0.03, right=0.99, top=0.9, bottom=0.01, wspace=0.0, hspace=0.05)
    return fig


def plot_chamfer_vs_floor(chamfer: dict, floor: dict, ax=None, title: str | None = None):
    """Grouped bars per category: the auto-encoder's mean Chamfer distance beside the sampling floor."""
    names = list(chamfer)
    x = np.arange(len(names))
    if ax is None:
        _, ax = plt.subplots(figsize=(6.4, 3.0))
    ax.bar(x - 0.2, [chamfer[n] for n in names], 0.4, label="auto-encoder", color="tab:blue")
    ax.bar(x + 0.2, [floor[n] for n in names], 0.4, label="sampling floor", color="0.6")
    for xi, n in zip(x, names):
        ax.text(xi - 0.2, chamfer[n], f"{chamfer[n] / floor[n]:.2f}x", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(x, names)
    ax.margins(y=0.15)
    ax.set_ylabel("Chamfer distance")
    ax.legend(fontsize=8, loc="lower right")
    if title:
        ax.set_title(title)
    return ax


def tsne_embedding(codes, seed: int = 0, perplexity: float = 30.0) -> np.ndarray:
    """2-D t-SNE (scikit-learn) of shape codes ``(M, D)`` -> ``(M, 2)``; perplexity is capped for small M."""
    codes = np.asarray(codes, dtype=np.float64)
    if codes.ndim != 2 or len(codes) < 3:
        raise ValueError(f"tsne_embedding: expected codes (M >= 3, D), got shape {codes.shape}")
    perplexity = float(min(perplexity, (len(codes) - 1) / 3.0))
    return TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(codes)


def plot_embedding(xy, class_ids, ax=None, highlight=None, title: str | None = None, s: float = 8.0):
    """Scatter a 2-D embedding coloured by category; ``highlight`` (boolean mask) draws those points ringed."""
    xy, class_ids = np.asarray(xy), np.asarray(class_ids)
    if ax is None:
        _, ax = plt.subplots(figsize=(5.2, 4.6))
    for c in np.unique(class_ids):
        m = class_ids == c
        ax.scatter(xy[m, 0], xy[m, 1], s=s, color=CATEGORY_COLORS[int(c)], label=CLASS_NAMES[int(c)], alpha=0.8)
    if highlight is not None:
        h = np.asarray(highlight, dtype=bool)
        ax.scatter(xy[h, 0], xy[h, 1], s=s * 4, facecolors="none", edgecolors="k", linewidths=0.8,
                   label="novel (test)")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(fontsize=8, markerscale=1.5, loc="best")
    if title:
        ax.set_title(title)
    return ax


def plot_cloud_strip(clouds, titles=None, color=None, cell: float = 1.9, s: float = 1.5):
    """One row of 3D scatter plots of canonical clouds (e.g. decoded interpolations)."""
    fig = plt.figure(figsize=(cell * len(clouds), cell * 1.05))
    for j, cloud in enumerate(clouds):
        ax = new_axes(fig, (1, len(clouds), j + 1))
        plot_points(ax, cloud, color=color, s=s)
        if titles is not None:
            ax.set_title(titles[j], fontsize=9)
    fig.subplots_adjust(left=0.0, right=1.0, top=0.88, bottom=0.0, wspace=0.0)
    return fig
