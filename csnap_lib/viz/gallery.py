"""A gallery of random test scenes (paper Fig. 7 style) and an interactive detection explorer (notebook 08).

Both show, for a test scene: its RGB image, the predicted 3D boxes over it (class colours, ground truth dashed)
and the reconstructed point clouds from a second viewpoint (``scene3d.plot_reconstruction``).
"""

from __future__ import annotations

from functools import partial

import ipywidgets as widgets
import matplotlib.pyplot as plt
import numpy as np

from .. import dataset, inference, refine
from . import images as vimg
from . import scene3d

SECOND_VIEW = scene3d.VIEWS[1]  # (elevation, azimuth): from above and to the side, unlike the camera


def random_indices(n_total: int, n: int, seed: int = 2022) -> list:
    """``min(n, n_total)`` distinct indices in ``[0, n_total)`` drawn by ``np.random.default_rng(seed)``, sorted
    (random scenes, not the best ones; notebook 08)."""
    if n_total < 1 or n < 1:
        raise ValueError(f"random_indices: need n_total >= 1 and n >= 1, got n_total={n_total}, n={n}")
    rng = np.random.default_rng(seed)
    return sorted(int(i) for i in rng.choice(n_total, size=min(n, n_total), replace=False))


def _recon_panel(fig, grid, pos, dets, scene, title):
    scene3d.plot_reconstruction(dets, scene=scene, fig=fig, positions=(pos,), grid=grid, views=(SECOND_VIEW,),
                                point_size=0.6)
    ax = fig.axes[-1]
    ax.set_title(title, fontsize=8)
    return ax


def plot_gallery(rows, cell: float = 2.3, dpi: int = 60, titles=None):
    """One row per ``(scene, detections)`` pair: the RGB, the predicted boxes over it (ground truth dashed) and
    the reconstructed clouds (colour) with the true surfaces (grey) from a second viewpoint (notebook 08).

    ``rows`` is a list of ``(scene dict, list of inference.Detection)``; ``titles`` an optional label per row.
    Returns the figure (at ``dpi``, which keeps the notebook small)."""
    rows = list(rows)
    if not rows:
        raise ValueError("plot_gallery: got no rows")
    n = len(rows)
    fig = plt.figure(figsize=(3 * cell * 1.25, n * cell), dpi=dpi)
    for r, (scene, dets) in enumerate(rows):
        label = titles[r] if titles is not None else f"row {r}"
        ax = fig.add_subplot(n, 3, 3 * r + 1)
        ax.imshow(scene["rgb"])
        ax.set_title(f"{label}: RGB", fontsize=8)
        ax.axis("off")
        ax = fig.add_subplot(n, 3, 3 * r + 2)
        vimg.draw_predictions(scene["rgb"], dets, scene["K"], scene=scene, ax=ax, axes_len=None)
        ax.set_title(f"{len(dets)} detections (ground truth dashed)", fontsize=8)
        _recon_panel(fig, (n, 3), 3 * r + 3, dets, scene, "reconstruction, second viewpoint")
    fig.subplots_adjust(left=0.01, right=0.99, top=0.97, bottom=0.01, wspace=0.05, hspace=0.2)
    return fig


class DetectionExplorer:
    """Detections of the test scenes for a chosen scene, peak threshold and pose (direct or refined) (notebook 08).

    ``predictor`` is an ``inference.Predictor``; ``files`` the test scenes' ``.npz`` paths. Results are cached
    per (scene, threshold), since the refinement takes a while per object on a CPU."""

    MODES = ("direct", "refined")

    def __init__(self, predictor, files, dpi: int = 60):
        if not files:
            raise ValueError("DetectionExplorer: got no scene files")
        self.predictor, self.files, self.dpi = predictor, list(files), dpi
        self._scenes: dict = {}
        self._dets: dict = {}

    def scene(self, index: int) -> dict:
        """The scene dict of test scene ``index`` (loaded once)."""
        if not 0 <= index < len(self.files):
            raise ValueError(f"scene index must be in [0, {len(self.files) - 1}], got {index}")
        if index not in self._scenes:
            self._scenes[index] = dataset.load_scene(self.files[index])
        return self._scenes[index]

    def detections(self, index: int, threshold: float, mode: str = "direct") -> list:
        """The detections (``inference.Detection`` list) of scene ``index`` at a peak ``threshold``, as the network
        gives them (``"direct"``) or after ``refine.refine_detections`` (``"refined"``, ICP and the yaw search)."""
        if mode not in self.MODES:
            raise ValueError(f"mode must be one of {self.MODES}, got {mode!r}")
        key = (index, round(float(threshold), 4), mode)
        if key not in self._dets:
            sc = self.scene(index)
            if mode == "direct":
                self._dets[key] = inference.predict(sc["rgb"], sc["depth"], sc["K"], predictor=self.predictor,
                                                    threshold=float(threshold))
            else:
                direct = self.detections(index, threshold, "direct")
                self._dets[key] = refine.refine_detections(direct, sc["depth"], sc["K"]) if direct else []
        return self._dets[key]

    def figure(self, index: int, threshold: float, mode: str = "direct"):
        """Two panels: the boxes over the RGB (ground truth dashed), and the clouds from a second viewpoint."""
        sc, dets = self.scene(index), self.detections(index, threshold, mode)
        fig = plt.figure(figsize=(9, 3.4), dpi=self.dpi)
        ax = fig.add_subplot(1, 2, 1)
        vimg.draw_predictions(sc["rgb"], dets, sc["K"], scene=sc, ax=ax, axes_len=None)
        ax.set_title(f"scene {index}, threshold {threshold:.2f}, {mode}: {len(dets)} detections", fontsize=9)
        _recon_panel(fig, (1, 2), 2, dets, sc, "reconstruction, second viewpoint")
        fig.subplots_adjust(left=0.01, right=0.99, top=0.9, bottom=0.02, wspace=0.05)
        return fig

    def widget(self, index: int = 0, threshold: float | None = None, mode: str = "direct"):
        """Sliders for the scene and the threshold and buttons for the pose (``continuous_update=False``), with
        an output area that redraws :meth:`figure` after a change. Returns an ``ipywidgets.VBox``."""
        thr = self.predictor.threshold if threshold is None else float(threshold)
        style = {"description_width": "initial"}
        s_scene = widgets.IntSlider(value=index, min=0, max=len(self.files) - 1, description="scene index",
                                    continuous_update=False, style=style)
        s_thr = widgets.FloatSlider(value=thr, min=0.05, max=0.95, step=0.05, description="peak threshold",
                                    continuous_update=False, readout_format=".2f", style=style)
        b_mode = widgets.ToggleButtons(options=list(self.MODES), value=mode, description="pose", style=style)
        hint = widgets.Label("Move a control to redraw; the figure above is the starting setting.")
        out = widgets.Output()  # written only after a change, never while the notebook itself runs (why: below)
        for w in (s_scene, s_thr, b_mode):
            w.observe(partial(self._redraw, out, s_scene, s_thr, b_mode), names="value")
        return widgets.VBox([widgets.HBox([s_scene, s_thr]), b_mode, hint, out])

    def _redraw(self, out, s_scene, s_thr, b_mode, _change=None) -> None:
        """Redraw :meth:`figure` into ``out`` for the controls' values.

        Why only on a change: capturing into an Output widget while a notebook is executed headless (nbclient,
        as the tests run it) makes the executor write on the kernel's shell channel while it waits for the
        cell's reply, which can stall the cell until its timeout.
        """
        with out:
            out.clear_output(wait=True)
            self.figure(s_scene.value, s_thr.value, b_mode.value)
            plt.show()
