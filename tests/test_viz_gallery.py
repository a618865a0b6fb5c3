"""The detection explorer's widget (viz.gallery, notebook 08)."""

from types import SimpleNamespace

import ipywidgets as widgets

from csnap_lib.viz import gallery


def test_the_explorer_widget_writes_nothing_into_its_output_area_until_a_control_moves():
    explorer = gallery.DetectionExplorer(SimpleNamespace(threshold=0.3), ["scene_00000.npz", "scene_00001.npz"])
    box = explorer.widget()
    outs = [w for w in box.children if isinstance(w, widgets.Output)]
    assert len(outs) == 1 and outs[0].outputs == ()  # a headless run never captures into it (nbclient stalls)
    assert any(isinstance(w, widgets.Label) for w in box.children)  # the hint is a label, not captured output
    sliders = [w for row in box.children if isinstance(row, widgets.HBox) for w in row.children]
    assert [s.description for s in sliders] == ["scene index", "peak threshold"]
    assert sliders[0].max == 1 and abs(sliders[1].value - 0.3) < 1e-9
