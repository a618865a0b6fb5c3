"""The input and loss ablation (paper Table III): one-image backbones, neutral fingerprints, the row runner."""

import json

import pytest
import torch

from csnap_lib import ablation, weights
from csnap_lib.config import NetConfig, preset
from csnap_lib.models.centersnap import CenterSnap

SMALL = preset("tiny").replace(data={"n_train": 8, "n_val": 4, "n_test": 4},
                               net={"batch_size": 4, "warmup_steps": 2, "num_workers": 0})


@pytest.mark.parametrize("inputs, ignored", [("rgb", "depth"), ("depth", "rgb")])
def test_a_one_image_network_ignores_the_other_image(inputs, ignored):
    torch.manual_seed(0)
    model = CenterSnap(preset("tiny").replace(net={"inputs": inputs})).eval()
    rgb, depth = torch.rand(1, 3, 64, 96), 0.5 + torch.rand(1, 1, 64, 96)
    other = {"rgb": (torch.rand_like(rgb), depth), "depth": (rgb, 0.5 + torch.rand_like(depth))}[ignored]
    used = {"rgb": (torch.rand_like(rgb), depth), "depth": (rgb, 0.5 + torch.rand_like(depth))}[inputs]
    with torch.no_grad():
        base, same, moved = model(rgb, depth), model(*other), model(*used)
    assert torch.equal(base["params"], same["params"])
    assert not torch.allclose(base["params"], moved["params"])
    assert getattr(model.backbone, f"{ignored}_stem") is None


def test_the_input_field_is_checked_and_leaves_the_shipped_fingerprints_alone():
    with pytest.raises(ValueError, match="inputs must be"):
        NetConfig(inputs="rgbx")
    course = preset("course")
    shipped = {e["fingerprint"] for e in weights.read_manifest()["files"] if e["kind"] == "net"}
    assert weights.fingerprint(course, "net") in shipped
    assert weights.fingerprint(course.replace(net={"inputs": "depth"}), "net") not in shipped


def test_row_config_refuses_unknown_rows_and_budgets():
    with pytest.raises(ValueError, match="row must be one of"):
        ablation.row_config(SMALL, "rgbdx", 2)
    with pytest.raises(ValueError, match="epochs must be at least 1"):
        ablation.row_config(SMALL, "rgb", 0)
    c = ablation.row_config(SMALL, "rgbd_no_daux", 3)
    assert (c.net.epochs, c.net.patience, c.net.lambda_depth, c.net.inputs) == (3, 3, 0.0, "rgbd")


def test_run_ablation_writes_each_row_and_the_table(data_root, tmp_path):
    path = tmp_path / "ablation.json"
    result = ablation.run_ablation(SMALL, epochs=1, rows=["rgb", "rgbd"], json_path=path, progress=False,
                                   max_steps=2, max_scenes=2)
    assert json.loads(path.read_text()) == json.loads(json.dumps(result))
    assert list(result["rows"]) == ["rgb", "rgbd"] and result["epochs"] == 1
    for row in result["rows"].values():
        assert row["steps"] == 2 and row["s_per_step"] > 0
        assert set(row["direct"]) == set(ablation.FIGURES)
    table = ablation.ablation_table(result).splitlines()
    assert len(table) == 2 + 2 * 2 and table[2].startswith("| ours | RGB |") and "| 63.7 |" in table[3]
    assert table[4].startswith("| ours | RGB-D | yes |") and "| 83.5 | 80.2 | 31.6 | 70.9 | - |" in table[5]
    ours, paper = ablation.ranking(result, "iou50")
    assert sorted(ours) == ["rgb", "rgbd"] and paper == ["rgbd", "rgb"]
    with pytest.raises(ValueError, match="figure must be one of"):
        ablation.ranking(result, "5deg5cm")
    assert ablation.load_result(path) == result
    with pytest.raises(FileNotFoundError, match="python -m csnap_lib.ablation"):
        ablation.load_result(tmp_path / "none.json")
    # a capped run is kept apart from the row's real weights
    assert not weights.trained_path(ablation.row_config(SMALL, "rgb", 1), "net").exists()
