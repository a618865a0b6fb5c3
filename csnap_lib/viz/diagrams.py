"""Block diagrams and small tables for the course overview (notebook ``00``).

:func:`draw_pipeline` draws a left-to-right chain of labelled boxes joined by arrows;
:func:`pipeline_comparison_figure` uses it for the paper's Fig. 1 idea: a multi-stage
detect-then-regress pipeline next to CenterSnap's single-shot one. :func:`markdown_table` formats rows
for ``IPython.display.Markdown``, so tables render on a code host without pandas.
"""

from __future__ import annotations

from dataclasses import dataclass

import matplotlib.pyplot as plt
from matplotlib.patches import FancyBboxPatch

STAGE_COLORS = {
    "input": "#dbe9f6",
    "network": "#fde2c8",
    "per_object": "#f7c6c6",
    "map": "#e2f0d9",
    "output": "#eeeeee",
}


@dataclass(frozen=True)
class Stage:
    """One box of a block diagram: its text, its kind (a key of ``STAGE_COLORS``) and how many copies it
    stands for (``repeat > 1`` draws a stack of boxes, e.g. one network run per detected object)."""

    text: str
    kind: str = "network"
    repeat: int = 1


def draw_pipeline(ax, stages, y: float = 0.4, box_w: float = 0.15, box_h: float = 0.4, gap: float = 0.05,
                  x0: float = 0.01, fontsize: float = 8.0):
    """Draw ``stages`` (a list of :class:`Stage`) as boxes from left to right at height ``y``, joined by arrows.

    Coordinates are in axes units (0..1). Returns the box centres ``[(x, y), ...]`` (notebook 00).
    """
    centres = []
    for i, st in enumerate(stages):
        if st.kind not in STAGE_COLORS:
            raise ValueError(f"draw_pipeline: unknown stage kind {st.kind!r}; expected one of {list(STAGE_COLORS)}")
        left = x0 + i * (box_w + gap)
        for k in reversed(range(min(st.repeat, 3))):  # a stack of at most three boxes, shifted upwards
            ax.add_patch(FancyBboxPatch((left + 0.004 * k, y - box_h / 2 + 0.07 * k), box_w, box_h,
                                        boxstyle="round,pad=0.008", fc=STAGE_COLORS[st.kind], ec="0.25",
                                        lw=1.0, transform=ax.transAxes))
        ax.text(left + box_w / 2, y, st.text, ha="center", va="center", fontsize=fontsize, wrap=True,
                transform=ax.transAxes)
        centres.append((left + box_w / 2, y))
        if i > 0:
            ax.annotate("", xy=(left - 0.004, y), xytext=(left - gap + 0.004, y), xycoords="axes fraction",
                        arrowprops=dict(arrowstyle="->", lw=1.3, color="0.2"))
    ax.set_axis_off()
    return centres


MULTI_STAGE = (
    Stage("RGB-D\nimage", "input"),
    Stage("2D detector\n(e.g. Mask R-CNN)", "network"),
    Stage("crop each of\nthe K boxes", "per_object", repeat=3),
    Stage("per-object\nnetwork (K runs)", "per_object", repeat=3),
    Stage("shape, 6D pose\nand size per object", "output"),
)

SINGLE_SHOT = (
    Stage("RGB-D\nimage", "input"),
    Stage("one backbone\n(ResNet + FPN)", "network"),
    Stage("centre heatmap\n+ 141-D maps", "map"),
    Stage("peaks = objects;\nread 141-D vectors", "map"),
    Stage("shape, 6D pose\nand size per object", "output"),
)


def pipeline_comparison_figure(figsize=(10.0, 3.6)):
    """The two pipelines of the paper's Fig. 1 as block diagrams, one above the other (notebook 00)."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=figsize)
    draw_pipeline(top, MULTI_STAGE)
    top.set_title("(1) multi-stage: detect, crop, then regress each object (cost grows with K)",
                  fontsize=10, loc="left")
    draw_pipeline(bottom, SINGLE_SHOT)
    bottom.set_title("(2) single-shot (CenterSnap): one forward pass for all objects",
                     fontsize=10, loc="left")
    fig.tight_layout()
    return fig


def markdown_table(headers, rows) -> str:
    """A Markdown table (a string) with one header row; cells are formatted with ``str`` (notebook 00)."""
    headers = [str(h) for h in headers]
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for i, row in enumerate(rows):
        row = [str(c) for c in row]
        if len(row) != len(headers):
            raise ValueError(f"markdown_table: row {i} has {len(row)} cells, expected {len(headers)}")
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in row) + " |")
    return "\n".join(lines)
