"""The Chamfer distance (losses, point-cloud section) against a brute-force float64 reference."""

import pytest
import torch

from csnap_lib.losses import chamfer_distance, nearest_neighbours, squared_distances


def brute_force_chamfer(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Independent reference: explicit pairwise differences, min over the full matrix, float64. (B,)"""
    d = ((x[:, :, None, :] - y[:, None, :, :]) ** 2).sum(-1)  # (B, N, M)
    return d.min(dim=2).values.mean(dim=1) + d.min(dim=1).values.mean(dim=1)


def _clouds(b=3, n=40, m=57, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, n, 3, generator=g) - 0.5, torch.rand(b, m, 3, generator=g) - 0.5


def test_values_match_brute_force():
    x, y = _clouds()
    ref = brute_force_chamfer(x.double(), y.double())
    got = chamfer_distance(x, y, reduction="none")
    assert got.shape == (3,)
    torch.testing.assert_close(got.double(), ref, rtol=1e-5, atol=1e-8)
    torch.testing.assert_close(chamfer_distance(x, y).double(), ref.mean(), rtol=1e-5, atol=1e-8)


def test_gradients_match_brute_force():
    x, y = _clouds(seed=1)
    x64, y64 = x.double().requires_grad_(), y.double().requires_grad_()
    brute_force_chamfer(x64, y64).sum().backward()
    x32, y32 = x.clone().requires_grad_(), y.clone().requires_grad_()
    chamfer_distance(x32, y32, reduction="none").sum().backward()
    torch.testing.assert_close(x32.grad.double(), x64.grad, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(y32.grad.double(), y64.grad, rtol=1e-4, atol=1e-7)


def test_gradcheck_in_float64():
    x, y = _clouds(b=2, n=7, m=9, seed=2)
    x, y = x.double().requires_grad_(), y.double().requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: chamfer_distance(a, b, reduction="none"), (x, y))


def test_zero_for_identical_sets_and_permutations():
    x, _ = _clouds(seed=3)
    assert float(chamfer_distance(x, x)) == pytest.approx(0.0, abs=1e-12)
    perm = torch.randperm(x.shape[1], generator=torch.Generator().manual_seed(0))
    assert float(chamfer_distance(x, x[:, perm])) == pytest.approx(0.0, abs=1e-12)


def test_symmetric():
    x, y = _clouds(seed=4)
    torch.testing.assert_close(chamfer_distance(x, y, reduction="none"), chamfer_distance(y, x, reduction="none"))


def test_known_value_two_points():
    # x = {0}, y = {(1,0,0), (3,0,0)}: x->y min is 1, y->x mean is (1 + 9) / 2 = 5; total 6.
    x = torch.zeros(1, 1, 3)
    y = torch.tensor([[[1.0, 0, 0], [3.0, 0, 0]]])
    assert float(chamfer_distance(x, y)) == pytest.approx(6.0)


def test_batch_elements_are_independent():
    x, y = _clouds(b=4, seed=5)
    full = chamfer_distance(x, y, reduction="none")
    single = torch.stack([chamfer_distance(x[i:i + 1], y[i:i + 1]) for i in range(4)])
    torch.testing.assert_close(full, single)


def test_nearest_neighbours_and_squared_distances():
    x, y = _clouds(b=2, n=30, m=25, seed=6)
    d = ((x[:, :, None] - y[:, None]) ** 2).sum(-1)  # (B, N, M)
    torch.testing.assert_close(squared_distances(x, y), d, rtol=1e-5, atol=1e-6)
    idx_xy, idx_yx = nearest_neighbours(x, y)
    assert torch.equal(idx_xy, d.argmin(2)) and torch.equal(idx_yx, d.argmin(1))


@pytest.mark.parametrize("x, y, match", [
    (torch.zeros(2, 5, 2), torch.zeros(2, 5, 3), "shape"),
    (torch.zeros(2, 5, 3), torch.zeros(3, 5, 3), "batch sizes"),
    (torch.zeros(5, 3), torch.zeros(5, 3), "shape"),
    (torch.zeros(1, 5, 3, dtype=torch.long), torch.zeros(1, 5, 3), "floating"),
])
def test_bad_inputs_raise(x, y, match):
    with pytest.raises(ValueError, match=match):
        chamfer_distance(x, y)


def test_bad_reduction_raises():
    x, y = _clouds()
    with pytest.raises(ValueError, match="reduction"):
        chamfer_distance(x, y, reduction="sum")
