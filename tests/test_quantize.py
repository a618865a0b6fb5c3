"""``quantize``: which precision runs where, the int8 network against the fp32 one, and its cache."""

import numpy as np
import pytest
import torch
from torch import nn

from csnap_lib import geometry, inference, paths, quantize, weights
from csnap_lib.config import preset
from csnap_lib.models.autoencoder import build_autoencoder
from csnap_lib.models.centersnap import CenterSnap
from csnap_lib.train import int8

CFG = preset("tiny")
needs_int8 = pytest.mark.skipif(not quantize.int8_available(), reason="this PyTorch build has no x86 int8 kernels")


def _scenes(n=3, seed=0):
    """Calibration scenes of the tiny image size: a smooth colour ramp over a table 0.6-1.4 m away."""
    rng = np.random.default_rng(seed)
    h, w = CFG.image_size
    out = []
    for _ in range(n):
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        depth = np.linspace(0.6, 1.4, h, dtype=np.float32)[:, None].repeat(w, 1)
        out.append({"rgb": rgb, "depth": depth + rng.uniform(0, 0.05, (h, w)).astype(np.float32)})
    return out


def _model(seed=0):
    """A tiny CenterSnap whose predictors read their features (the default init nearly ignores them)."""
    torch.manual_seed(seed)
    model = CenterSnap(CFG).eval()
    with torch.no_grad():
        for head in (model.heatmap_head, model.params_head, model.depth_head, model.semantic_head):
            head.predictor.weight.normal_(std=0.05)
    return model


def test_choose_precision_rules(monkeypatch):
    monkeypatch.delenv(quantize.PRECISION_ENV, raising=False)
    monkeypatch.setattr(quantize, "cpu_has_bf16", lambda: True)
    assert quantize.choose_precision("auto", "cpu", int8_ready=lambda: 1 / 0) == "bf16"  # not even asked
    monkeypatch.setattr(quantize, "cpu_has_bf16", lambda: False)
    monkeypatch.setattr(quantize, "int8_available", lambda: True)
    assert quantize.choose_precision("auto", "cpu") == "fp32"  # a network without fine-tuned int8 weights
    assert quantize.choose_precision("auto", "cpu", int8_ready=True) == "int8"
    assert quantize.choose_precision("auto", "cpu", int8_ready=lambda: True) == "int8"
    assert quantize.choose_precision("int8", "cpu") == "int8"
    monkeypatch.setattr(quantize, "int8_available", lambda: False)
    assert quantize.choose_precision("auto", "cpu", int8_ready=True) == "fp32"  # no int8 kernels
    assert quantize.choose_precision("fp32", "cpu") == "fp32"
    with pytest.raises(ValueError, match="no native bf16"):
        quantize.choose_precision("bf16", "cpu")
    with pytest.raises(ValueError, match="int8 needs the CPU"):
        quantize.choose_precision("int8", "cpu")
    with pytest.raises(ValueError, match="precision must be one of"):
        quantize.choose_precision("half", "cpu")


def test_environment_variable_overrides_auto_only(monkeypatch):
    monkeypatch.setattr(quantize, "cpu_has_bf16", lambda: False)
    monkeypatch.setenv(quantize.PRECISION_ENV, "FP32")
    assert quantize.choose_precision("auto", "cpu") == "fp32"
    monkeypatch.setattr(quantize, "int8_available", lambda: True)
    assert quantize.choose_precision("int8", "cpu") == "int8"  # an explicit choice wins
    monkeypatch.setenv(quantize.PRECISION_ENV, "int4")
    with pytest.raises(ValueError, match="CSNAP_PRECISION must be one of"):
        quantize.choose_precision("auto", "cpu")


def test_int8_is_refused_on_cuda(monkeypatch):
    monkeypatch.setattr(quantize, "int8_available", lambda: True)
    with pytest.raises(ValueError, match="int8 needs the CPU"):
        quantize.choose_precision("int8", "cuda")


def test_identities_removed_for_fusion():
    seq = nn.Sequential(nn.Conv2d(2, 2, 1), nn.Identity())
    holder = nn.Module()
    holder.block = nn.Sequential(seq, nn.ReLU())
    quantize._without_identities(holder)
    assert not any(isinstance(m, nn.Identity) for m in holder.modules())
    assert isinstance(holder.block[0][0], nn.Conv2d)


@needs_int8
def test_int8_network_follows_the_fp32_one(tmp_data_root):
    model = _model()
    q = quantize.int8_model(model, CFG, scenes=_scenes(), cache=False)
    assert isinstance(q, quantize.Int8CenterSnap)
    assert any(type(m).__module__.startswith("torch.ao.nn.intrinsic.quantized") for m in q.core.modules())
    scene = _scenes(1, seed=5)[0]
    rgb = torch.from_numpy(scene["rgb"]).permute(2, 0, 1)[None].float() / 255
    depth = torch.from_numpy(scene["depth"])[None, None]
    with torch.no_grad():
        ref = q.float_model(rgb, depth)
        out = q(rgb, depth)
    assert set(out) == set(ref)
    for key in ("heatmap", "params", "semantic"):
        assert out[key].shape == ref[key].shape and out[key].dtype == torch.float32
        a, b = out[key].flatten().double(), ref[key].flatten().double()
        corr = float(torch.corrcoef(torch.stack([a - a.mean(), b - b.mean()]))[0, 1])
        assert corr > 0.95, f"{key}: int8 and fp32 maps correlate only {corr:.3f}"


@needs_int8
def test_int8_calibration_is_cached(tmp_data_root):
    model = _model(seed=1)
    first = quantize.int8_model(model, CFG, scenes=_scenes())
    files = list((tmp_data_root / "cache" / "int8").glob("*.pt"))
    assert len(files) == 1 and quantize.weights_key(model) in files[0].name
    again = quantize.int8_model(model, CFG, scenes=[])  # no scenes: the scales can only come from the file
    scene = _scenes(1, seed=7)[0]
    rgb = torch.from_numpy(scene["rgb"]).permute(2, 0, 1)[None].float() / 255
    depth = torch.from_numpy(scene["depth"])[None, None]
    with torch.no_grad():
        a, b = first(rgb, depth), again(rgb, depth)
    assert all(torch.equal(a[k], b[k]) for k in a)
    other = _model(seed=2)
    assert quantize.weights_key(other) != quantize.weights_key(model)


@needs_int8
def test_calibration_scene_of_the_wrong_size_is_refused(tmp_data_root):
    bad = [{"rgb": np.zeros((60, 80, 3), np.uint8), "depth": np.ones((60, 80), np.float32)}]
    with pytest.raises(ValueError, match="cfg.image_size"):
        quantize.int8_model(_model(), CFG, scenes=bad, cache=False)


@needs_int8
def test_predictor_runs_each_precision(tmp_data_root, monkeypatch):
    monkeypatch.setattr(quantize, "calibration_scenes", lambda cfg, **kw: _scenes())
    ae = build_autoencoder(CFG.ae)
    fp32 = inference.Predictor(_model(), ae, CFG, device="cpu", precision="fp32")
    int8 = inference.Predictor(_model(), ae, CFG, device="cpu", precision="int8")
    assert (fp32.precision, int8.precision) == ("fp32", "int8")
    assert isinstance(int8.model, quantize.Int8CenterSnap) and not isinstance(fp32.model, quantize.Int8CenterSnap)
    scene = _scenes(1, seed=3)[0]
    a, b = fp32.maps(scene["rgb"], scene["depth"]), int8.maps(scene["rgb"], scene["depth"])
    assert {k: v.shape for k, v in a.items()} == {k: v.shape for k, v in b.items()}
    h, w = CFG.image_size
    assert isinstance(int8(scene["rgb"], scene["depth"], geometry.intrinsics(w, h)), list)


# a small variant of the tiny preset (as in test_train_network): 8 training scenes, batches of 4
SMALL = CFG.replace(data={"n_train": 8, "n_val": 4, "n_test": 4}, net={"batch_size": 4, "num_workers": 0})


def test_finetune_arguments_are_checked():
    with pytest.raises(ValueError, match="steps >= 1"):
        int8.finetune(_model(), SMALL, steps=0)
    with pytest.raises(ValueError, match="observe_steps <= steps"):
        int8.finetune(_model(), SMALL, steps=2, observe_steps=3)


@needs_int8
def test_finetuned_weights_load_ship_and_are_picked_by_auto(data_root, tmp_path, monkeypatch):
    shipped = tmp_path / "shipped"
    monkeypatch.setattr(weights, "shipped_weights_dir", lambda: shipped)
    monkeypatch.delenv(weights.CHOICE_ENV, raising=False)
    stray = tmp_path / "stray.pt"
    torch.save({"version": quantize.FINETUNE_VERSION, "weights_key": "0" * 16}, stray)
    with pytest.raises(ValueError, match="no shipped network"):
        int8.ship(SMALL, stray)
    ae = build_autoencoder(SMALL.ae)
    weights.save_autoencoder(weights.trained_path(SMALL, "ae"), ae, SMALL)
    weights.save_network(weights.trained_path(SMALL, "net"), _model(seed=3), SMALL, {"epoch": [1], "time_s": [1.0]})
    weights.ship(SMALL, folder=shipped)
    model, other = weights.load(SMALL, "net")[0], _model(seed=4)  # the shipped (float16-rounded) network
    key = quantize.weights_key(model)

    path = int8.finetune(model, SMALL, steps=3, observe_steps=2, progress=False)
    assert path.name == quantize.finetuned_name(SMALL, key) and path.parent == paths.weights_dir()
    payload = torch.load(path, weights_only=True)
    assert payload["weights_key"] == key and payload["version"] == quantize.FINETUNE_VERSION
    assert len(payload["losses"]) == 3 and np.isfinite(payload["losses"]).all()
    assert quantize.finetuned_file(SMALL, model) == path and quantize.finetuned_file(SMALL, other) is None

    q = quantize.int8_model(model, SMALL, scenes=[], cache=False)  # no scenes: the scales come from the file
    assert q.source == "finetuned"
    assert quantize.int8_model(other, SMALL, scenes=_scenes(), cache=False).source == "calibrated"
    scene = _scenes(1, seed=9)[0]
    rgb = torch.from_numpy(scene["rgb"]).permute(2, 0, 1)[None].float() / 255
    depth = torch.from_numpy(scene["depth"])[None, None]
    with torch.no_grad():
        out, ref = q(rgb, depth), q.float_model(rgb, depth)
    assert {k: v.shape for k, v in out.items()} == {k: v.shape for k, v in ref.items()}
    a, b = out["params"].flatten().double(), ref["params"].flatten().double()
    assert float(torch.corrcoef(torch.stack([a, b]))[0, 1]) > 0.9  # three small steps: still the same network

    monkeypatch.delenv(quantize.PRECISION_ENV, raising=False)
    monkeypatch.setattr(quantize, "cpu_has_bf16", lambda: False)
    auto = inference.Predictor(model, ae, SMALL, device="cpu")  # fine-tuned int8 weights: auto picks them
    assert auto.precision == "int8" and auto.model.source == "finetuned"
    assert inference.Predictor(other, ae, SMALL, device="cpu").precision == "fp32"  # none for this network
    assert inference.Predictor(model, ae, SMALL, device="cpu", precision="fp32").precision == "fp32"
    assert not quantize.shipped_int8_ready(SMALL)

    torch.save({**payload, "weights_key": quantize.weights_key(other)}, stray)
    with pytest.raises(ValueError, match="not the shipped network's"):
        int8.ship(SMALL, stray)
    entry = int8.ship(SMALL, path)
    assert entry["weights_key"] == key and (shipped / entry["file"]).is_file()
    assert [e["kind"] for e in weights.read_manifest(shipped)["files"]].count(quantize.INT8_KIND) == 1
    assert quantize.shipped_int8_ready(SMALL)
    path.unlink()  # the shipped copy is found now
    assert quantize.finetuned_file(SMALL, model) == shipped / entry["file"]
    weights.ship(SMALL, folder=shipped)  # a new network: the int8 entry goes
    assert all(e["kind"] != quantize.INT8_KIND for e in weights.read_manifest(shipped)["files"])
    assert not quantize.shipped_int8_ready(SMALL)


@needs_int8
def test_a_damaged_finetuned_file_falls_back_to_calibration(tmp_data_root):
    model = _model(seed=5)
    bad = paths.weights_dir() / quantize.finetuned_name(CFG, quantize.weights_key(model))
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"not a torch file")
    with pytest.warns(UserWarning, match="unreadable"):
        q = quantize.int8_model(model, CFG, scenes=_scenes(), cache=False)
    assert q.source == "calibrated"
