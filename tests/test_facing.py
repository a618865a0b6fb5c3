"""The facing bins (csnap_lib.facing): bins and soft labels, the loss, decoding, combining, turning."""

import numpy as np
import pytest
import torch

from csnap_lib import facing, geometry, layout
from csnap_lib.config import preset


def test_angles_from_logits_recover_angles_between_bin_centres():

    truth = torch.tensor([-179.0, -100.0, -3.7, 0.0, 41.2, 97.5, 180.0])
    logits = torch.log(facing.soft_labels(truth, 24) + 1e-9)  # (7, 24)
    ang, conf = facing.angles_from_logits(logits)
    err = (ang - truth.numpy() + 180.0) % 360.0 - 180.0
    assert np.all(np.abs(err) < 1.0) and np.all((ang > -180.0) & (ang <= 180.0))
    assert np.all(conf > 0.8)
    flat_ang, flat_conf = facing.angles_from_logits(torch.zeros(1, 24))  # no idea: 3 of 24 bins
    assert np.isclose(flat_conf[0], 3 / 24)
    assert facing.angles_from_logits(torch.zeros(0, 24))[0].shape == (0,)
    with pytest.raises(ValueError, match="bins"):
        facing.angles_from_logits(torch.zeros(3))


def test_combine_angles_averages_agreeing_angles_and_falls_back_to_the_confident_bins():
    bins = np.array([10.0, 170.0, 0.0, 0.0, 90.0, 0.0])
    conf = np.array([0.2, 0.2, 0.9, 0.2, 0.2, 0.9])
    reg = np.array([30.0, -170.0, 100.0, 100.0, np.nan, np.nan])
    a, use = facing.combine_angles(bins, conf, reg, min_confidence=0.5, agree_deg=45.0)
    np.testing.assert_allclose(a[:2], [20.0, 180.0], atol=1e-9)  # circular means (the second wraps round)
    assert a[2] == 0.0 and use[2]  # disagree, bins confident: the bins
    assert np.isnan(a[3]) and not use[3]  # disagree, bins unsure: nothing to change
    assert np.isnan(a[4]) and not use[4]  # no regressed angle, bins unsure
    assert a[5] == 0.0 and use[5]
    assert use[:2].all()
    a_wide, _ = facing.combine_angles(bins, conf, reg, agree_deg=120.0)
    assert abs(a_wide[2] - 50.0) < 1e-9  # within a 120-degree window the 100-degree gap is averaged too
    with pytest.raises(ValueError, match="lengths"):
        facing.combine_angles(bins, conf, reg[:3])


def test_facing_soft_labels_peak_at_the_nearest_bin_and_wrap_around():
    centres = facing.bin_centres(24)
    assert centres[0].item() == pytest.approx(-172.5) and centres[-1].item() == pytest.approx(172.5)
    lab = facing.soft_labels(torch.tensor([-172.5, 179.0, 10.0]), 24)
    assert torch.allclose(lab.sum(-1), torch.ones(3))
    assert lab.argmax(-1).tolist() == [0, 23, 12]
    assert lab[0, 23] == pytest.approx(lab[0, 1].item(), rel=1e-5)  # -172.5 sits between bins 23 and 1
    assert lab[1, 0] > lab[1, 22]  # 179 is 6.5 degrees from bin 0 (-172.5) across the wrap, 21.5 from bin 22
    with pytest.raises(ValueError, match="at least 3"):
        facing.bin_centres(2)


def test_facing_loss_prefers_the_true_angle_and_ignores_cells_without_target():
    target = torch.full((1, 2, 3), float("nan"))
    target[0, 0, 0], target[0, 1, 2] = 40.0, -120.0
    good = torch.log(facing.soft_labels(torch.nan_to_num(target), 24)).permute(0, 3, 1, 2)  # (1, 24, 2, 3)
    bad = good.roll(12, dims=1)  # the same shape of belief, half a turn off
    assert facing.facing_loss(good, target) < facing.facing_loss(bad, target) - 1.0
    noisy = good.clone()
    noisy[:, :, 0, 1] = 50 * torch.randn(24)  # a cell without target: changes nothing
    assert facing.facing_loss(noisy, target).item() == pytest.approx(facing.facing_loss(good, target).item())
    # the weighted mean over the two target cells: weights 0.5 (the 40-degree cell, predicted half a turn off)
    # and 2.0 (the -120 cell, right); the weight of the cell without target does not count
    w = torch.zeros(1, 1, 2, 3)
    w[0, 0, 0, 0], w[0, 0, 1, 2], w[0, 0, 0, 1] = 0.5, 2.0, 7.0
    half = good.clone()
    half[:, :, 0, 0] = bad[:, :, 0, 0]

    def ce(angle, logits):
        return -(facing.soft_labels(torch.tensor(angle), 24) * torch.log_softmax(logits, 0)).sum()

    expect = (0.5 * ce(40.0, bad[0, :, 0, 0]) + 2.0 * ce(-120.0, good[0, :, 1, 2])) / 2.5
    assert facing.facing_loss(half, target, w).item() == pytest.approx(expect.item(), rel=1e-5)
    # gradients stay finite with NaN targets in the map, and reach only the target cells
    x = torch.randn(1, 24, 2, 3, requires_grad=True)
    facing.facing_loss(x, target, w).backward()
    assert torch.isfinite(x.grad).all() and (x.grad[0, :, 0, 1] == 0).all() and (x.grad[0, :, 1, 2] != 0).any()
    empty = facing.facing_loss(good.requires_grad_(True), torch.full((1, 2, 3), float("nan")))
    assert empty.item() == 0.0 and empty.requires_grad
    with pytest.raises(ValueError, match="target must be"):
        facing.facing_loss(good, target[:, :1])


def test_turn_rotations_turns_only_cameras_laptops_and_mugs_about_their_up_axis():
    R = np.repeat(np.eye(3)[None], 3, axis=0).astype(np.float32)  # (3, 3, 3): a camera, a can, a mug
    t = np.array([[0.05, 0.0, 0.9], [0.0, 0.05, 0.9], [-0.05, 0.0, 0.8]])
    own = geometry.facing_angles_deg(R[[0, 2]], t[[0, 2]], undefined="nan")
    bins = np.array([own[0] + 120.0, 0.0, own[1] + 20.0])  # camera: far off (the bins win); mug: close (the mean)
    turned_R, turned = facing.turn_rotations(R, t, [3, 4, 6], bins, np.array([0.9, 0.9, 0.9]))
    assert turned.tolist() == [True, False, True] and turned_R.dtype == R.dtype
    assert np.array_equal(turned_R[1], R[1]) and np.array_equal(R[0], np.eye(3))  # the can stays; R is not changed
    assert abs((geometry.facing_angle_deg(turned_R[0], t[0]) - bins[0] + 180) % 360 - 180) < 1e-3
    assert abs((geometry.facing_angle_deg(turned_R[2], t[2]) - (own[1] + 10.0) + 180) % 360 - 180) < 1e-3
    for k in (0, 2):  # the up axis stays
        assert np.allclose(turned_R[k][:, 1], R[k][:, 1], atol=1e-6)
    _, unsure = facing.turn_rotations(R, t, [3, 4, 6], bins, np.array([0.1, 0.1, 0.1]))
    assert unsure.tolist() == [False, False, True]  # not confident: only the agreeing mug is turned


def test_check_bins_and_the_code_size_check_refuse_what_the_network_cannot_do():
    assert facing.check_bins(0) == 0 and facing.check_bins(24) == 24
    for bad in (1, 2, -3):
        with pytest.raises(ValueError, match="facing_bins"):
            facing.check_bins(bad)
    assert layout.PARAM_DIM == layout.SCALE.stop == layout.CODE_DIM + 13 == 141
    layout.check_code_size(preset("course").ae.latent_dim)
    with pytest.raises(ValueError, match="latent_dim"):
        layout.check_code_size(64)
