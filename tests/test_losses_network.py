"""Losses of the CenterSnap network: zero at the ground truth, blind outside the mask, known values, weights."""

import numpy as np
import pytest
import torch

from csnap_lib import losses, targets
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
    onehot = torch.nn.functional.one_hot(t["semantic"], targets.NUM_CLASSES).permute(0, 3, 1, 2).float()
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
    pred[:, targets.TRANSLATION] += 2 * cfg.translation_unit_m  # 2 cm everywhere
    pred[:, targets.ROTATION] += 0.5 * cfg.rotation_unit
    pred[:, targets.LATENT] += 3 * batch["latent_unit"][0]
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
    pred = torch.randn(1, targets.PARAM_DIM, 4, 5, requires_grad=True)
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


def test_facing_soft_labels_peak_at_the_nearest_bin_and_wrap_around():
    centres = losses.facing_bin_centres(24)
    assert centres[0].item() == pytest.approx(-172.5) and centres[-1].item() == pytest.approx(172.5)
    lab = losses.facing_soft_labels(torch.tensor([-172.5, 179.0, 10.0]), 24)
    assert torch.allclose(lab.sum(-1), torch.ones(3))
    assert lab.argmax(-1).tolist() == [0, 23, 12]
    assert lab[0, 23] == pytest.approx(lab[0, 1].item(), rel=1e-5)  # -172.5 sits between bins 23 and 1
    assert lab[1, 0] > lab[1, 22]  # 179 is 6.5 degrees from bin 0 (-172.5) across the wrap, 21.5 from bin 22
    with pytest.raises(ValueError, match="at least 3"):
        losses.facing_bin_centres(2)


def test_facing_loss_prefers_the_true_angle_and_ignores_cells_without_target():
    target = torch.full((1, 2, 3), float("nan"))
    target[0, 0, 0], target[0, 1, 2] = 40.0, -120.0
    good = torch.log(losses.facing_soft_labels(torch.nan_to_num(target), 24)).permute(0, 3, 1, 2)  # (1, 24, 2, 3)
    bad = good.roll(12, dims=1)  # the same shape of belief, half a turn off
    assert losses.facing_loss(good, target) < losses.facing_loss(bad, target) - 1.0
    noisy = good.clone()
    noisy[:, :, 0, 1] = 50 * torch.randn(24)  # a cell without target: changes nothing
    assert losses.facing_loss(noisy, target).item() == pytest.approx(losses.facing_loss(good, target).item())
    # the weighted mean over the two target cells: weights 0.5 (the 40-degree cell, predicted half a turn off)
    # and 2.0 (the -120 cell, right); the weight of the cell without target does not count
    w = torch.zeros(1, 1, 2, 3)
    w[0, 0, 0, 0], w[0, 0, 1, 2], w[0, 0, 0, 1] = 0.5, 2.0, 7.0
    half = good.clone()
    half[:, :, 0, 0] = bad[:, :, 0, 0]

    def ce(angle, logits):
        return -(losses.facing_soft_labels(torch.tensor(angle), 24) * torch.log_softmax(logits, 0)).sum()

    expect = (0.5 * ce(40.0, bad[0, :, 0, 0]) + 2.0 * ce(-120.0, good[0, :, 1, 2])) / 2.5
    assert losses.facing_loss(half, target, w).item() == pytest.approx(expect.item(), rel=1e-5)
    # gradients stay finite with NaN targets in the map, and reach only the target cells
    x = torch.randn(1, 24, 2, 3, requires_grad=True)
    losses.facing_loss(x, target, w).backward()
    assert torch.isfinite(x.grad).all() and (x.grad[0, :, 0, 1] == 0).all() and (x.grad[0, :, 1, 2] != 0).any()
    empty = losses.facing_loss(good.requires_grad_(True), torch.full((1, 2, 3), float("nan")))
    assert empty.item() == 0.0 and empty.requires_grad
    with pytest.raises(ValueError, match="target must be"):
        losses.facing_loss(good, target[:, :1])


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
