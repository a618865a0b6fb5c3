"""The CenterSnap network: output contract for every preset, ResNet18 anatomy, speed helpers."""

import contextlib

import pytest
import torch

from csnap_lib.config import PRESET_NAMES, preset
from csnap_lib.geometry import NUM_CLASSES
from csnap_lib.layout import PARAM_DIM
from csnap_lib.models import centersnap
from csnap_lib.models.backbone import ResNet18FPN
from csnap_lib.models.centersnap import CenterSnap
from csnap_lib.models.heads import FusedMergeHeads


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return CenterSnap(preset("tiny")).eval()


def _inputs(b, h, w, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g), 0.5 + torch.rand(b, 1, h, w, generator=g)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_output_shapes_for_every_preset(model, name):
    h, w = preset(name).image_size
    rgb, depth = _inputs(1, h, w)
    with torch.no_grad():
        out = model(rgb, depth)
    expect = {"heatmap": 1, "params": PARAM_DIM, "depth": 1, "semantic": NUM_CLASSES,
              "facing": preset(name).net.facing_bins}
    assert set(out) == set(expect)
    for key, c in expect.items():
        assert out[key].shape == (1, c, h // 8, w // 8), key
        assert out[key].dtype == torch.float32 and torch.isfinite(out[key]).all(), key


def test_sizes_divisible_by_8_only_and_batch_independence(model):
    rgb, depth = _inputs(2, 136, 200)  # 136 = 8 x 17, 200 = 8 x 25: neither divisible by 32
    with torch.no_grad():
        both = model(rgb, depth)
        one = model(rgb[1:], depth[1:])
    assert both["params"].shape == (2, PARAM_DIM, 17, 25)
    for key in both:  # in eval mode each image is processed on its own
        torch.testing.assert_close(both[key][1:], one[key], rtol=1e-4, atol=1e-5)


def test_facing_bins_can_be_switched_off_and_bad_counts_raise():
    from dataclasses import replace

    net = preset("tiny").net
    with torch.no_grad():
        out = centersnap.CenterSnap(replace(net, facing_bins=0)).eval()(*_inputs(1, 120, 160))
    assert "facing" not in out and out["params"].shape[1] == PARAM_DIM
    with pytest.raises(ValueError, match="facing_bins"):
        centersnap.CenterSnap(replace(net, facing_bins=1))


def test_bad_inputs_raise(model):
    rgb, depth = _inputs(1, 120, 160)
    with pytest.raises(ValueError, match="divisible"):
        model(rgb[..., :-4], depth[..., :-4])
    with pytest.raises(ValueError, match="float"):
        model((rgb * 255).to(torch.uint8), depth)
    with pytest.raises(ValueError, match=r"\(B, 1, H, W\)"):
        model(rgb, depth.expand(1, 3, 120, 160))
    with pytest.raises(ValueError, match="disagree"):
        model(rgb, depth[..., :112, :])


def test_backbone_is_resnet18_with_two_stems():
    b = ResNet18FPN(32, 64)
    count = centersnap.count_parameters
    # torchvision's resnet18 layer1..layer4 hold 147,968 / 525,568 / 2,099,712 / 8,393,728 parameters
    assert [count(getattr(b, f"layer{i}")) for i in range(1, 5)] == [147968, 525568, 2099712, 8393728]
    assert count(b.rgb_stem) == 3 * 32 * 49 + 2 * 32 and count(b.depth_stem) == 32 * 49 + 2 * 32


def test_feature_shapes_through_the_network(model):
    shapes = centersnap.feature_shapes(model, 240, 320)
    assert shapes["padded input"] == (1, 4, 256, 320)
    assert shapes["C2"] == (1, 64, 64, 80) and shapes["C3"] == (1, 128, 32, 40)
    assert shapes["C4"] == (1, 256, 16, 20) and shapes["C5"] == (1, 512, 8, 10)
    assert shapes["P3"] == (1, 64, 32, 40) and shapes["P5"] == (1, 64, 8, 10)
    assert shapes["out.params"] == (1, PARAM_DIM, 30, 40)


def test_initial_predictions_start_near_typical_values():
    torch.manual_seed(2)
    fresh = CenterSnap().train()  # batch statistics: the features are normalised as in training
    rgb, depth = _inputs(2, 64, 96)
    with torch.no_grad():
        out = fresh(rgb, depth)
    assert out["params"][:, 139].mean().item() == pytest.approx(centersnap.TYPICAL_Z_M, abs=0.05)
    assert out["params"][:, 140].mean().item() == pytest.approx(centersnap.TYPICAL_SCALE_M, abs=0.05)
    assert out["depth"].mean().item() == pytest.approx(centersnap.DEPTH_MEAN_M, abs=0.05)
    assert out["heatmap"].abs().max().item() < 0.1


def test_every_parameter_gets_a_gradient():
    torch.manual_seed(1)
    m = CenterSnap().train()
    rgb, depth = _inputs(2, 64, 96)
    out = m(rgb, depth)
    sum(v.square().mean() for v in out.values()).backward()
    missing = [n for n, p in m.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing


def test_autocast_context_and_channels_last(model):
    ctx = centersnap.autocast_context("cpu", enabled=False)
    assert isinstance(ctx, contextlib.nullcontext)
    dtype = centersnap.autocast_dtype("cpu")
    assert dtype in (None, torch.bfloat16)
    fast = centersnap.prepare_model(CenterSnap(), "cpu").eval()
    fast.load_state_dict(model.state_dict())
    assert fast.backbone.layer1[0].conv1[0].weight.is_contiguous(memory_format=torch.channels_last)
    rgb, depth = _inputs(1, 120, 160)
    with torch.no_grad():
        ref = model(rgb, depth)
        with centersnap.autocast_context("cpu"):
            got = fast(rgb, depth)
    assert all(v.dtype == torch.float32 for v in got.values())
    tol = 0.05 if dtype is not None else 1e-4  # bf16 keeps ~3 significant digits
    scale = ref["params"].abs().max().item()
    assert (got["params"] - ref["params"]).abs().max().item() <= tol * scale


def test_inference_model_matches_the_training_model():
    torch.manual_seed(1)
    net = CenterSnap(preset("tiny"))
    with torch.no_grad():  # non-trivial BatchNorm statistics, so that folding them matters
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
    net.eval()
    fast = centersnap.inference_model(net, "cpu")
    bf16 = centersnap.autocast_dtype("cpu") == torch.bfloat16
    assert fast.backbone.layer1[0].conv1[0].weight.dtype == (torch.bfloat16 if bf16 else torch.float32)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())
    assert fast.rgb_mean.dtype == torch.float32
    assert net.backbone.layer1[0].conv1[0].weight.dtype == torch.float32  # the original is untouched
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    rgb, depth = _inputs(1, 96, 128, seed=3)
    with torch.no_grad():
        ref = net(rgb, depth)
        got = fast(rgb.contiguous(memory_format=torch.channels_last), depth)
    for key, r in ref.items():
        assert got[key].dtype == torch.float32 and got[key].shape == r.shape
        tol = 0.05 if bf16 else 1e-4  # bf16 keeps ~3 significant digits
        assert (got[key] - r).abs().max().item() <= tol * r.abs().max().item(), key
    # the four heads run fused; the separate heads of the same copy give the same maps
    assert isinstance(fast.fused_heads, FusedMergeHeads)
    with torch.no_grad():
        fused, fast.fused_heads = fast.fused_heads, None
        separate = fast(rgb.contiguous(memory_format=torch.channels_last), depth)
        fast.fused_heads = fused
    for key, r in separate.items():
        assert (got[key] - r).abs().max().item() <= 1e-5 * max(1.0, r.abs().max().item()), key
    with pytest.raises(ValueError, match="fold"):
        FusedMergeHeads([net.heatmap_head, net.depth_head])  # BatchNorm still in place


def test_flop_count_matches_the_order_of_a_resnet18(model):
    flops = centersnap.count_flops(model, 240, 320)
    # ResNet18 costs 1.8 GMAC at 224x224; our padded 320x256 input has 1.63x the pixels, minus its stem
    assert 5.0e9 < flops < 8.0e9


def test_unfold_batchnorm_writes_a_trained_folded_copy_back_into_the_training_model():
    torch.manual_seed(0)
    cfg = preset("tiny")
    model = centersnap.build_model(cfg, "cpu")
    for m in model.modules():  # BatchNorm layers with statistics of their own
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_()
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.normal_()
    folded = centersnap.fold_batchnorm(model)
    with torch.no_grad():  # as if trained further
        for p in folded.parameters():
            p.add_(0.01 * torch.randn_like(p))
    back = centersnap.unfold_batchnorm(centersnap.build_model(cfg, "cpu"), folded).eval()
    x, d = torch.rand(2, 3, 120, 160), torch.rand(2, 1, 120, 160) + 0.5
    with torch.no_grad():
        want, got, before = folded(x, d), back(x, d), model.eval()(x, d)
    assert all(torch.allclose(want[k], got[k], rtol=1e-5, atol=1e-4) for k in want)
    assert not torch.allclose(want["params"], before["params"], atol=1e-3)  # the perturbation shows
    again = centersnap.fold_batchnorm(back).state_dict()
    assert all(torch.allclose(v, again[k], atol=1e-7) for k, v in folded.state_dict().items())
    with pytest.raises(ValueError, match="not a folded convolution"):
        centersnap.unfold_batchnorm(centersnap.build_model(cfg, "cpu"), centersnap.build_model(cfg, "cpu"))
