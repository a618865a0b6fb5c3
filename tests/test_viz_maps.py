"""Figures of ``csnap_lib.viz``: what a reader needs on them (legends, colour bars, missing depth)."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from csnap_lib.viz import images as vimg  # noqa: E402
from csnap_lib.viz import maps as vmaps  # noqa: E402


def test_a_semantic_map_names_its_classes_and_an_owner_map_does_not():
    rgb = np.zeros((32, 48, 3), np.uint8)
    sem = np.zeros((4, 6), int)
    sem[1, 1], sem[2, 4] = 1, 6  # a bottle and a mug
    fig, axes = plt.subplots(1, 2)
    vmaps.class_map_overlay(axes[0], rgb, sem)
    vmaps.class_map_overlay(axes[1], rgb, sem, legend=False)
    assert [t.get_text() for t in axes[0].get_legend().get_texts()] == ["bottle", "mug"]
    assert axes[1].get_legend() is None
    plt.close(fig)


def test_heatmap_panels_carry_one_colour_bar():
    rgb = np.zeros((32, 48, 3), np.uint8)
    fig = vmaps.heatmap_panels(rgb, {"a": np.zeros((4, 6)), "b": np.ones((4, 6))})
    assert len(fig.axes) == 3  # two panels and the colour bar
    plt.close(fig)


def test_missing_depth_has_one_colour():
    depth = np.array([[0.0, 1.0], [2.0, 0.0]], np.float32)
    rgb = vimg.depth_to_rgb(depth)
    want = (255 * np.array(matplotlib.colors.to_rgb(vimg.MISSING_DEPTH_COLOR))).astype(np.uint8)
    assert (rgb[0, 0] == want).all() and (rgb[1, 1] == want).all() and not (rgb[0, 1] == want).all()
