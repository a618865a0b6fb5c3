"""Losses of the CenterSnap network: zero at the ground truth, blind outside the mask, known values, weights."""

import numpy as np
import pytest
import torch

from csnap_lib import geometry, layout, losses, targets
from csnap_lib.config import NetConfig


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(0)
    tgs = []
    for _ in range(2):
        scene = targets.toy_scene(rng, 160, 120, class_ids=(1, 3, 6, 0))
        tgs.append(targets.build_targets(scene, targets.random_codes(scene["shape_ids"], rng)))
    return targets.stack_targets(tgs)


def _perfect_outputs(t):
    onehot = torch.nn.functional.one_hot(t["semantic"], geometry.NUM_CLASSES).permute(0, 3, 1, 2).float()
    return {"heatmap": t["heatmap"].clone(), "params": t["params"].clone(), "depth": t["depth"].clone(),
            "semantic": 100.0 * onehot}


def test_all_losses_vanish_at_the_ground_truth(batch):
    total, parts = losses.centersnap_loss(_perfect_outputs(batch), batch)
    for key in ("heatmap", "o3d", "latent", "rotation", "translation", "scale", "depth"):
        assert parts[key].item() == 0.0, key
    assert parts["semantic"].item() < 1e-6
    assert total.item() < 1e-5


def test_masked_loss_ignores_unmasked_cells(batch):
    mask = batch["mask"]
    assert mask.any() and (~mask).any()
    pred = batch["params"].clone()
    noise = 100.0 * torch.randn_like(pred)
    pred = torch.where(mask, pred, noise).requires_grad_(True)  # garbage everywhere outside the mask
    unit = batch["latent_unit"][0]
    loss, _ = losses.o3d_loss(pred, batch["params"], mask, latent_unit=unit)
    assert loss.item() == 0.0
    inside = torch.where(mask, batch["params"] + 0.05, pred.detach()).requires_grad_(True)
    loss_in, _ = losses.o3d_loss(inside, batch["params"], mask, latent_unit=unit)
    loss_in.backward()
    assert loss_in.item() > 0
    assert torch.all(inside.grad.masked_select(~mask.expand_as(inside.grad)) == 0)
    assert torch.any(inside.grad.masked_select(mask.expand_as(inside.grad)) != 0)


def test_huber_known_values():
    e = torch.tensor([0.0, 0.5, -0.5, 1.0, 3.0, -3.0])
    torch.testing.assert_close(losses.huber(e), torch.tensor([0.0, 0.125, 0.125, 0.5, 2.5, 2.5]))
    torch.testing.assert_close(losses.huber(torch.tensor([3.0]), delta=2.0), torch.tensor([4.0]))


def test_errors_are_measured_in_group_units(batch):
    cfg = NetConfig()
    mask = batch["mask"]
    pred = batch["params"].clone()
    pred[:, layout.TRANSLATION] += 2 * cfg.translation_unit_m  # 2 cm everywhere
    pred[:, layout.ROTATION] += 0.5 * cfg.rotation_unit
    pred[:, layout.LATENT] += 3 * batch["latent_unit"][0]
    _, parts = losses.o3d_loss(pred, batch["params"], mask, cfg, batch["latent_unit"][0])
    assert parts["latent"].item() == pytest.approx(2.5, rel=1e-4)  # huber(3) = 3 - 1/2
    assert parts["translation"].item() == pytest.approx(1.5, rel=1e-4)  # huber(2) = 2 - 1/2
    assert parts["rotation"].item() == pytest.approx(0.125, rel=1e-4)  # huber(0.5) = 0.5^2 / 2
    assert parts["scale"].item() == 0.0
    with pytest.raises(ValueError, match="automatic"):
        losses.o3d_loss(pred, batch["params"], mask, cfg)  # the latent unit must come from the codes
    _, fixed = losses.o3d_loss(pred, batch["params"], mask, NetConfig(latent_unit=1.0))
    assert fixed["latent"].item() < parts["latent"].item()


def test_empty_mask_gives_zero_with_a_graph():
    pred = torch.randn(1, layout.PARAM_DIM, 4, 5, requires_grad=True)
    loss, _ = losses.o3d_loss(pred, torch.zeros_like(pred), torch.zeros(1, 1, 4, 5, dtype=torch.bool),
                              latent_unit=1.0)
    assert loss.item() == 0.0
    loss.backward()
    assert torch.all(pred.grad == 0)


def test_depth_loss_only_where_the_target_is_valid():
    target = torch.tensor([[[[1.0, 0.0], [2.0, 0.0]]]])
    pred = torch.tensor([[[[1.0 + 0.005, 7.0], [2.0 - 0.005, -3.0]]]])
    # two valid cells, each 0.5 cm = 0.5 unit off: huber(0.5) = 0.125; the invalid cells do not count
    assert losses.depth_loss(pred, target).item() == pytest.approx(0.125, rel=1e-4)


def test_total_uses_the_paper_weights(batch):
    cfg = NetConfig()
    torch.manual_seed(0)
    out = {k: v + 0.1 * torch.randn_like(v) for k, v in _perfect_outputs(batch).items()}
    total, parts = losses.centersnap_loss(out, batch, cfg)
    expect = (cfg.lambda_heat * parts["heatmap"] + cfg.lambda_o3d * parts["o3d"]
              + cfg.lambda_depth * parts["depth"] + cfg.lambda_sem * parts["semantic"])
    assert (cfg.lambda_heat, cfg.lambda_o3d, cfg.lambda_depth) == (100.0, 1.0, 1.0)
    assert total.item() == pytest.approx(expect.item(), rel=1e-5)
    assert parts["o3d"].item() == pytest.approx(sum(parts[g].item() for g in losses.O3D_GROUPS), rel=1e-5)
    no_unit = {k: v for k, v in batch.items() if k != "latent_unit"}
    with pytest.raises(ValueError, match="latent_unit"):
        losses.centersnap_loss(out, no_unit, cfg)
    heat_only, heat_parts = losses.centersnap_loss({"heatmap": out["heatmap"]}, batch, cfg)
    assert set(heat_parts) == {"heatmap"}
    assert heat_only.item() == pytest.approx(100 * parts["heatmap"].item(), rel=1e-5)


def test_shape_errors_raise(batch):
    with pytest.raises(ValueError, match="141 channels"):
        losses.o3d_loss(batch["params"][:, :140], batch["params"][:, :140], batch["mask"], latent_unit=1.0)
    with pytest.raises(ValueError, match="mask"):
        losses.masked_huber_loss(batch["params"], batch["params"], batch["mask"][:, :, :-1])
    with pytest.raises(ValueError, match="differ"):
        losses.heatmap_loss(batch["heatmap"], batch["heatmap"][..., :-1])


def test_object_balance_gives_every_object_the_same_weight():
    # two objects, one owning 1 cell and one owning 4: unweighted, the big one's error counts 4x; balanced,
    # both count the same
    mask = torch.zeros(1, 1, 3, 4, dtype=torch.bool)
    mask[0, 0, 0, 0] = True
    mask[0, 0, 1:3, 2:4] = True
    weight = torch.zeros(1, 1, 3, 4)
    weight[0, 0, 0, 0] = 1.0
    weight[0, 0, 1:3, 2:4] = 0.25
    target = torch.zeros(1, 1, 3, 4)
    pred = torch.zeros(1, 1, 3, 4)
    pred[0, 0, 0, 0] = 3.0  # the small object is 3 units off (Huber 2.5), the big one exact
    plain = losses.masked_huber_loss(pred, target, mask)
    balanced = losses.masked_huber_loss(pred, target, mask, weight=weight)
    assert plain.item() == pytest.approx(2.5 / 5) and balanced.item() == pytest.approx(2.5 / 2)
    pred2 = torch.zeros(1, 1, 3, 4)
    pred2[0, 0, 1:3, 2:4] = 3.0  # now the big one is off everywhere: the same balanced loss
    assert losses.masked_huber_loss(pred2, target, mask, weight=weight).item() == pytest.approx(2.5 / 2)
    assert losses.masked_huber_loss(pred, target, torch.zeros_like(mask), weight=weight).item() == 0.0
    with pytest.raises(ValueError, match="shape"):
        losses.masked_huber_loss(pred, target, mask, weight=weight[..., :3])
    with pytest.raises(ValueError, match="negative"):
        losses.masked_huber_loss(pred, target, mask, weight=-weight)


def test_balanced_loss_needs_the_weight_map(batch):
    assert "weight" in batch and batch["weight"].shape == batch["mask"].shape
    out = _perfect_outputs(batch)
    out["params"] = out["params"] + 0.01
    no_weight = {k: v for k, v in batch.items() if k != "weight"}
    with pytest.raises(ValueError, match="weight"):
        losses.centersnap_loss(out, no_weight)
    _, plain = losses.centersnap_loss(out, no_weight, NetConfig(balance_objects=False))
    _, balanced = losses.centersnap_loss(out, batch)
    # a constant error is the same per cell, so the weighted and the plain mean agree
    assert balanced["rotation"].item() == pytest.approx(plain["rotation"].item(), rel=1e-5)


def test_total_includes_the_facing_term(batch):
    cfg = NetConfig()
    torch.manual_seed(1)
    out = {k: v + 0.1 * torch.randn_like(v) for k, v in _perfect_outputs(batch).items()}
    b, _, h, w = batch["params"].shape
    out["facing"] = torch.randn(b, cfg.facing_bins, h, w)
    assert torch.isfinite(batch["facing"]).any()  # the toy scenes hold a camera and a mug
    total, parts = losses.centersnap_loss(out, batch, cfg)
    rest = (cfg.lambda_heat * parts["heatmap"] + cfg.lambda_o3d * parts["o3d"] + cfg.lambda_depth * parts["depth"]
            + cfg.lambda_sem * parts["semantic"])
    assert parts["facing"] > 0
    assert total.item() == pytest.approx((rest + cfg.lambda_facing * parts["facing"]).item(), rel=1e-5)
    with pytest.raises(ValueError, match="facing"):
        losses.centersnap_loss(out, {k: v for k, v in batch.items() if k != "facing"}, cfg)
