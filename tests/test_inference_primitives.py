"""Inference primitives: peak extraction with 3x3 NMS, reading vectors, SVD+, classes at peaks."""

import numpy as np
import pytest
import torch

from csnap_lib import geometry, inference, layout, targets


def _brute_force_peaks(h, threshold):
    """Independent implementation: a cell is a peak if no cell of its 3x3 neighbourhood is larger."""
    out = set()
    H, W = h.shape
    for r in range(H):
        for c in range(W):
            win = h[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2]
            if h[r, c] > threshold and h[r, c] >= win.max():
                out.add((r, c))
    return out


def test_finds_planted_peaks_sorted_by_score():
    rng = np.random.default_rng(0)
    heat = 0.2 * rng.random((30, 40))  # clutter below the threshold
    planted = [(3, 5, 0.9), (10, 30, 0.7), (25, 12, 0.95), (0, 39, 0.6)]  # one on the border
    u, v = np.meshgrid(np.arange(40), np.arange(30))
    for r, c, a in planted:
        heat = np.maximum(heat, a * np.exp(-((u - c) ** 2 + (v - r) ** 2) / (2 * 1.5**2)))
    peaks = inference.extract_peaks(heat, threshold=0.3)
    assert [(r, c) for r, c, _ in peaks] == [(25, 12), (3, 5), (10, 30), (0, 39)]
    assert [s for _, _, s in peaks] == pytest.approx([0.95, 0.9, 0.7, 0.6])


def test_suppresses_neighbours_and_plateaus():
    heat = np.zeros((10, 10), np.float32)
    heat[4, 4] = 0.9
    heat[4, 5] = 0.8  # neighbour, suppressed by 3x3 NMS
    heat[5, 5] = 0.85  # neighbour, suppressed
    heat[4, 7] = 0.7  # two cells away from (4, 5) but not a neighbour of (4, 4): local max of its window
    heat[8, 1] = heat[8, 2] = 0.6  # a plateau: one of the two is kept
    heat[0, 0] = 0.3  # equal to the threshold: not strictly above
    peaks = inference.extract_peaks(heat, threshold=0.3)
    assert [(r, c) for r, c, _ in peaks] == [(4, 4), (4, 7), (8, 1)]
    assert len(inference.extract_peaks(heat, threshold=0.3, nms_kernel=5)) == 2  # (4, 5) is in the 5x5 of (4, 7)
    assert [(r, c) for r, c, _ in inference.extract_peaks(heat, 0.3, max_peaks=1)] == [(4, 4)]


def test_agrees_with_brute_force_on_random_maps():
    rng = np.random.default_rng(1)
    for _ in range(5):
        heat = rng.random((17, 23)).astype(np.float32)
        got = {(r, c) for r, c, _ in inference.extract_peaks(heat, 0.5, max_peaks=1000)}
        assert got == _brute_force_peaks(heat, 0.5)


def test_accepts_torch_maps_with_leading_axes():
    heat = torch.zeros(1, 1, 6, 8)
    heat[0, 0, 2, 3] = 0.8
    assert inference.extract_peaks(heat, 0.3) == [(2, 3, pytest.approx(0.8))]
    with pytest.raises(ValueError, match="2-D"):
        inference.extract_peaks(torch.zeros(2, 6, 8))
    with pytest.raises(ValueError, match="odd"):
        inference.extract_peaks(heat, nms_kernel=2)


def test_svd_plus_returns_the_nearest_rotation():
    rng = np.random.default_rng(2)
    M = rng.normal(size=(64, 3, 3))
    M[:8] *= -1  # includes matrices with negative determinant (nearest proper rotation needs the sign fix)
    R = inference.svd_plus_torch(torch.from_numpy(M).float()).double().numpy()
    for Rk in R:
        assert geometry.is_rotation(Rk, atol=1e-5)
    np.testing.assert_allclose(R, geometry.svd_plus(M), atol=1e-5)  # numpy reference implementation
    rots = np.stack([geometry.random_rotation(rng) for _ in range(5)])
    noisy = rots + 0.01 * rng.normal(size=rots.shape)
    back = inference.svd_plus_torch(torch.from_numpy(noisy)).numpy()
    assert max(geometry.rotation_error_deg(a, b) for a, b in zip(back, rots)) < 2.0
    np.testing.assert_allclose(inference.svd_plus_torch(torch.from_numpy(rots)).numpy(), rots, atol=1e-10)


def test_up_first_keeps_the_y_column_and_takes_the_best_turn_about_it():
    rng = np.random.default_rng(5)
    M = rng.normal(size=(32, 3, 3))
    R = geometry.up_first_rotation(M)
    for Mk, Rk in zip(M, R):
        assert geometry.is_rotation(Rk, atol=1e-9)
        np.testing.assert_allclose(Rk[:, 1], Mk[:, 1] / np.linalg.norm(Mk[:, 1]), atol=1e-12)  # up from y alone
        # brute force over the turns about that up axis: none fits M better (trace of R^T M)
        turns = [Rk @ geometry.rot_y(a) for a in np.linspace(-np.pi, np.pi, 721)]
        assert np.trace(Rk.T @ Mk) >= max(np.trace(T.T @ Mk) for T in turns) - 1e-9
    np.testing.assert_allclose(inference.up_first_torch(torch.from_numpy(M)).numpy(), R, atol=1e-10)  # torch twin
    np.testing.assert_allclose(inference.up_first_torch(torch.from_numpy(M).float()).numpy(), R, atol=1e-5)
    rots = np.stack([geometry.random_rotation(rng) for _ in range(5)])
    np.testing.assert_allclose(geometry.up_first_rotation(rots), rots, atol=1e-12)  # a rotation stays itself
    # a hedge between facing towards and away from the camera: x and z columns average to zero, y survives
    R0 = geometry.rot_x(0.3) @ geometry.rot_z(0.2)
    hedge = 0.5 * (R0 + R0 @ geometry.rot_y(np.pi)) + 0.01 * rng.normal(size=(3, 3))
    assert geometry.rotation_error_deg(geometry.up_first_rotation(hedge), R0, symmetric=True) < 1.5
    degenerate = np.zeros((2, 3, 3))
    degenerate[1] = np.diag([1.0, 0.0, 1.0])  # no y column: falls back to SVD+
    out = geometry.up_first_rotation(degenerate)
    assert all(geometry.is_rotation(r) for r in out)
    np.testing.assert_allclose(out, geometry.svd_plus(degenerate), atol=1e-12)
    np.testing.assert_allclose(inference.up_first_torch(torch.from_numpy(degenerate)).numpy(), out, atol=1e-12)
    with pytest.raises(ValueError, match="NaN"):
        inference.up_first_torch(torch.full((3, 3), float("nan")))
    with pytest.raises(ValueError):
        geometry.up_first_rotation(np.full((3, 3), np.nan))
    # no turn to read (the x target lies along y): any turn fits equally, the up axis is kept
    y = np.array([0.6, 0.8, 0.0])
    flat = np.zeros((3, 3))
    flat[:, 1], flat[:, 0] = y, 2 * y
    for R_flat in (geometry.up_first_rotation(flat), inference.up_first_torch(torch.from_numpy(flat)).numpy(),
                   inference.up_first_torch(torch.from_numpy(flat).float()).double().numpy()):
        assert geometry.is_rotation(R_flat, atol=1e-6) and np.allclose(R_flat[:, 1], y, atol=1e-6)
    # nearly degenerate in float32: still a rotation with the y column's direction
    near = flat.copy()
    near[:, 0] += 1e-6 * rng.normal(size=3)
    R_near = inference.up_first_torch(torch.from_numpy(near).float()).double().numpy()
    assert geometry.is_rotation(R_near, atol=1e-5) and np.allclose(R_near[:, 1], y, atol=1e-6)
    # any leading batch shape, float32 and float64 alike
    B = rng.normal(size=(2, 4, 3, 3))
    R_b = geometry.up_first_rotation(B)
    assert R_b.shape == B.shape
    np.testing.assert_allclose(R_b[1, 2], geometry.up_first_rotation(B[1, 2]), atol=1e-12)
    np.testing.assert_allclose(inference.up_first_torch(torch.from_numpy(B).float()).numpy(), R_b, atol=1e-5)


def test_read_vectors_and_split_params():
    rng = np.random.default_rng(3)
    maps = rng.normal(size=(layout.PARAM_DIM, 5, 7)).astype(np.float32)
    peaks = [(1, 2, 0.9), (4, 6, 0.5)]
    vec = inference.read_vectors(maps, peaks)
    np.testing.assert_array_equal(vec, maps[:, [1, 4], [2, 6]].T)
    np.testing.assert_array_equal(inference.read_vectors(torch.from_numpy(maps)[None], peaks), vec)
    code, R, t, s = inference.split_params(vec)
    assert code.shape == (2, 128) and R.shape == (2, 3, 3) and t.shape == (2, 3) and s.shape == (2,)
    np.testing.assert_array_equal(t, vec[:, 137:140])
    np.testing.assert_array_equal(s, vec[:, 140])
    assert all(geometry.is_rotation(r, atol=1e-5) for r in R)
    code_t, R_t, _, s_t = inference.split_params(torch.from_numpy(vec[0]))
    assert isinstance(R_t, torch.Tensor) and R_t.shape == (3, 3) and s_t.shape == ()
    with pytest.raises(ValueError, match="outside"):
        inference.read_vectors(maps, [(5, 0, 1.0)])
    with pytest.raises(ValueError, match="141"):
        inference.split_params(vec[:, :140])
    _, R_up, t_up, _ = inference.split_params(vec, rotation="up_first")
    np.testing.assert_allclose(R_up, geometry.up_first_rotation(vec[:, 128:137].reshape(2, 3, 3)), atol=1e-5)
    np.testing.assert_array_equal(t_up, t)
    with pytest.raises(ValueError, match="rotation must be one of"):
        inference.split_params(vec, rotation="gram")


def test_peak_classes():
    logits = torch.zeros(geometry.NUM_CLASSES, 4, 4)
    logits[0, 1, 1] = 5.0  # background wins here...
    logits[3, 1, 1] = 2.0  # ...but the best category is 3
    logits[5, 2, 3] = 4.0
    cls, score = inference.peak_classes(logits, [(1, 1, 0.9), (2, 3, 0.8)])
    assert cls.tolist() == [3, 5]
    assert score[1] == pytest.approx(np.exp(4) / (np.exp(4) + 6), rel=1e-5)
    cls_bg, _ = inference.peak_classes(logits, [(1, 1, 0.9)], exclude_background=False)
    assert cls_bg.tolist() == [0]
    assert inference.peak_classes(logits, [])[0].shape == (0,)


def test_cell_to_pixel_inverts_cell_centres():
    u, v = targets.cell_centres(3, 4, 8)
    px = inference.cell_to_pixel([2], [3], 8)
    np.testing.assert_array_equal(px[0], [u[2, 3], v[2, 3]])
    np.testing.assert_array_equal(px[0], [27.5, 19.5])


def test_subcell_offsets_recover_a_fractional_centre():
    u, v = np.meshgrid(np.arange(40), np.arange(30))
    heat = np.zeros((30, 40))
    truth = [(10.3, 20.0), (5.0, 7.42), (20.6, 30.2)]  # (row, col) of Gaussians centred between cells
    for r, c in truth:
        heat = np.maximum(heat, np.exp(-((u - c) ** 2 + (v - r) ** 2) / (2 * 1.5**2)))
    peaks = inference.extract_peaks(heat, threshold=0.3)
    off = inference.subcell_offsets(heat, peaks)
    assert off.shape == (3, 2) and np.all(np.abs(off) <= 0.5)
    found = sorted((p[0] + o[0], p[1] + o[1]) for p, o in zip(peaks, off))
    assert np.allclose(found, sorted(truth), atol=0.08)  # vs. 0.5 cell from the cell alone
    # on the border an axis stays at the cell; a two-cell plateau puts the top half-way between them;
    # a flat neighbourhood (no maximum) stays at the cell
    flat = np.zeros((5, 5))
    flat[0, 2] = 1.0
    flat[3, 3] = flat[3, 4] = 0.8
    assert np.allclose(inference.subcell_offsets(flat, [(0, 2, 1.0)]), [[0.0, 0.0]])
    assert np.allclose(inference.subcell_offsets(flat, [(3, 3, 0.8)]), [[0.0, 0.5]])
    assert np.allclose(inference.subcell_offsets(np.ones((5, 5)), [(2, 2, 1.0)]), [[0.0, 0.0]])


