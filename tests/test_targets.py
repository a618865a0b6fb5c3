"""Ground-truth maps: the round trip from a scene's maps back to its objects, and the map properties."""

import numpy as np
import pytest

from csnap_lib import geometry, inference, layout, targets
from csnap_lib.config import NetConfig, preset


def _round_trip(scene, tg, stride=8, threshold=0.3, codes=None):
    """Peaks of the GT heatmap -> per-object values; check every object with a peak is recovered."""
    peaks = inference.extract_peaks(tg["heatmap"], threshold, max_peaks=50)
    want = np.nonzero(tg["has_peak"])[0]
    assert len(peaks) == len(want), f"{len(peaks)} peaks for {len(want)} objects with a peak"
    centres = targets.projected_centres(scene)
    pix = inference.cell_to_pixel([p[0] for p in peaks], [p[1] for p in peaks], stride)
    vec = inference.read_vectors(tg["params"], peaks)
    code, R, t, s = inference.split_params(vec)
    onehot = np.eye(geometry.NUM_CLASSES)[tg["semantic"]].transpose(2, 0, 1)  # perfect logits (7, h, w)
    cls, _ = inference.peak_classes(10.0 * onehot, peaks)
    found = set()
    for k_peak, (u, v) in enumerate(pix):
        d = np.hypot(centres[want, 0] - u, centres[want, 1] - v)
        k = int(want[np.argmin(d)])
        # the peak is the cell containing the projected centre: within half a cell in u and v
        assert abs(centres[k, 0] - u) <= stride / 2 + 1e-6 and abs(centres[k, 1] - v) <= stride / 2 + 1e-6
        assert (peaks[k_peak][0], peaks[k_peak][1]) == tuple(tg["cells"][k])
        found.add(k)
        T = scene["T_cam_obj"][k]
        c = int(scene["class_ids"][k])
        assert cls[k_peak] == c
        np.testing.assert_allclose(t[k_peak], T[:3, 3], atol=1e-6)
        np.testing.assert_allclose(s[k_peak], scene["scales"][k], rtol=1e-6)
        sym = geometry.is_symmetric(c, bool(scene["handle_visible"][k]))
        np.testing.assert_allclose(R[k_peak], geometry.canonicalize_rotation(T[:3, :3], c), atol=1e-5)
        assert geometry.rotation_error_deg(R[k_peak], T[:3, :3], symmetric=sym) < 0.05  # float32 arccos
        if codes is not None:
            np.testing.assert_array_equal(code[k_peak], codes[int(scene["shape_ids"][k])])
    assert found == set(want.tolist())


@pytest.mark.parametrize("size", [(160, 120), (320, 240), (640, 480)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_round_trip_toy_scenes(size, seed):
    rng = np.random.default_rng(seed)
    scene = targets.toy_scene(rng, *size, class_ids=(1, 2, 3, 4, 5, 6, 0))
    codes = targets.random_codes(scene["shape_ids"], rng)
    tg = targets.build_targets(scene, codes)
    assert tg["has_peak"].tolist() == [True] * 6 + [False]  # the distractor gets no peak
    _round_trip(scene, tg, codes=codes)


def test_round_trip_mask_covariance_rule():
    rng = np.random.default_rng(5)
    scene = targets.toy_scene(rng, 320, 240)
    codes = targets.random_codes(scene["shape_ids"], rng)
    tg = targets.build_targets(scene, codes, heatmap="mask_cov")
    # the toy masks are discs centred on the projected centres, so both rules peak at the same cells
    _round_trip(scene, tg, codes=codes)


def _rendered_scenes(n):
    from csnap_lib import dataset, paths

    sample = sorted(paths.sample_dir().glob("*.npz"))
    if len(sample) >= n:
        return [dataset.load_scene(p) for p in sample[:n]]
    render = pytest.importorskip("csnap_lib.render")
    cfg = preset("course")
    r = render.Renderer(cfg.render.width, cfg.render.height)
    return [dataset.make_scene(cfg, "train", i, 0, r) for i in range(n)]


def test_round_trip_rendered_course_scenes():
    """On real generated scenes, every category object that is visible enough and whose centre is in view is
    recovered from its own peak (at 320x240 no peak is swallowed by a neighbour's Gaussian)."""
    n_objects = 0
    for scene in _rendered_scenes(4):
        codes = targets.random_codes(scene["shape_ids"], np.random.default_rng(0))
        tg = targets.build_targets(scene, codes, preset("course"))
        _round_trip(scene, tg, codes=codes)
        n_objects += int(tg["has_peak"].sum())
    assert n_objects >= 8


def test_heatmap_values_and_peak_conditions():
    rng = np.random.default_rng(3)
    scene = targets.toy_scene(rng, 320, 240, class_ids=(1, 6, 0))
    tg = targets.build_targets(scene, targets.random_codes(scene["shape_ids"], rng))
    heat = tg["heatmap"]
    assert heat.dtype == np.float32 and heat.shape == (30, 40)
    assert 0.0 <= heat.min() and heat.max() <= 1.0
    # value at the cell nearest the centre: exp(-d^2 / 2 sigma^2) with the scale-based sigma
    c = targets.projected_centres(scene)
    sig = targets.scale_sigmas(scene, NetConfig().heatmap_sigma_scale, NetConfig().heatmap_min_sigma_px)
    for k in (0, 1):
        i, j = int(c[k, 1] // 8), int(c[k, 0] // 8)
        d2 = (8 * j + 3.5 - c[k, 0]) ** 2 + (8 * i + 3.5 - c[k, 1]) ** 2
        assert heat[i, j] == pytest.approx(np.exp(-d2 / (2 * sig[k] ** 2)), abs=1e-6)
    np.testing.assert_array_equal(tg["mask"], heat > 0.3)
    assert np.all(tg["params"][:, ~tg["mask"]] == 0)
    assert np.all(tg["owner"][~tg["mask"]] == -1) and set(np.unique(tg["owner"][tg["mask"]])) == {0, 1}


def test_too_few_visible_pixels_gives_no_peak_but_keeps_segmentation():
    rng = np.random.default_rng(4)
    scene = targets.toy_scene(rng, 320, 240, class_ids=(2, 4))
    tg = targets.build_targets(scene, targets.random_codes(scene["shape_ids"], rng),
                               min_visible_pixels=int(scene["visible_pixels"][1]) + 1)
    assert tg["has_peak"][0] == (scene["visible_pixels"][0] > scene["visible_pixels"][1])
    assert not tg["has_peak"][1]
    assert not np.any(tg["owner"] == 1)
    # its pixels still count as class 4 in the segmentation part of the semantic target
    blocks = targets.block_mode_labels(np.where(scene["instance_mask"] == 2, 4, 0), 7)
    assert np.all(tg["semantic"][(blocks == 4) & ~tg["mask"]] == 4)


def test_min_visible_pixels_scales_with_image_area():
    assert targets.min_pixels_at(30, 240, 320) == 30
    assert targets.min_pixels_at(30, 120, 160) == 8  # 7.5 rounds to 8
    assert targets.min_pixels_at(30, 480, 640) == 120


def test_symmetric_rotation_is_canonicalised():
    rng = np.random.default_rng(6)
    scene = targets.toy_scene(rng, 320, 240, class_ids=(1, 6))  # bottle (symmetric), mug (not)
    codes = targets.random_codes(scene["shape_ids"], rng)
    base = targets.param_vectors(scene, codes)
    twisted = dict(scene, T_cam_obj=scene["T_cam_obj"].copy())
    for k in (0, 1):
        twisted["T_cam_obj"][k, :3, :3] = scene["T_cam_obj"][k, :3, :3] @ geometry.rot_y(0.7)
    new = targets.param_vectors(twisted, codes)
    np.testing.assert_allclose(new[0], base[0], atol=1e-6)  # bottle: the twist about y is gone
    assert np.abs(new[1, layout.ROTATION] - base[1, layout.ROTATION]).max() > 0.1  # mug: kept
    R = new[0, layout.ROTATION].reshape(3, 3)
    assert R[0, 2] == pytest.approx(R[2, 0], abs=1e-6)  # the canonical member has a symmetric x-z block


def test_codes_dict_or_callable_and_missing_code():
    rng = np.random.default_rng(7)
    scene = targets.toy_scene(rng, 160, 120, class_ids=(3, 5))
    codes = targets.random_codes(scene["shape_ids"], rng)
    a = targets.build_targets(scene, codes)
    fixed = NetConfig(latent_unit=0.1)  # a callable has no spread to set the automatic unit
    b = targets.build_targets(scene, lambda sid: codes[sid], fixed)
    np.testing.assert_array_equal(a["params"], b["params"])
    assert b["latent_unit"] == 0.1
    with pytest.raises(ValueError, match="must be a dict"):
        targets.build_targets(scene, lambda sid: codes[sid])
    with pytest.raises(ValueError, match="no shape code"):
        targets.build_targets(scene, {}, fixed)


def test_automatic_latent_unit_is_a_tenth_of_the_code_spread():
    rng = np.random.default_rng(10)
    scene = targets.toy_scene(rng, 160, 120, class_ids=(1, 2))
    codes = targets.random_codes(range(500), rng, spread=0.02)
    codes.update(targets.random_codes(scene["shape_ids"], rng, spread=0.02))
    Z = np.stack(list(codes.values())).astype(np.float64)
    expect = 0.1 * np.sqrt(np.mean((Z - Z.mean(0)) ** 2))  # independent of the cache
    assert targets.build_targets(scene, codes)["latent_unit"] == pytest.approx(expect, rel=1e-9)
    assert 0.1 * 0.02 * 0.95 < expect < 0.1 * 0.02 * 1.05  # random normal codes of spread 0.02
    codes[123456] = np.zeros(128, np.float32)  # the dict changed: the cached spread is recomputed
    Z2 = np.stack(list(codes.values())).astype(np.float64)
    assert targets.latent_unit(codes) == pytest.approx(0.1 * np.sqrt(np.mean((Z2 - Z2.mean(0)) ** 2)), rel=1e-9)


def test_mask_gaussian_of_a_disc():
    m = np.zeros((200, 200), np.int16)
    vv, uu = np.mgrid[0:200, 0:200]
    m[(uu - 90.0) ** 2 + (vv - 110.0) ** 2 <= 40.0 ** 2] = 1
    centres, covs = targets.mask_gaussians(m, 1)
    np.testing.assert_allclose(centres[0], [90, 110], atol=1e-9)
    # a uniform disc of radius r has variance r^2 / 4 along each axis
    np.testing.assert_allclose(np.diag(covs[0]), 0.8 * 40.0**2 / 4 + 0.25, rtol=0.01)
    assert abs(covs[0, 0, 1]) < 1.0


def test_semantic_depth_and_batching():
    rng = np.random.default_rng(8)
    scene = targets.toy_scene(rng, 160, 120, class_ids=(5, 0))
    tg = targets.build_targets(scene, targets.random_codes(scene["shape_ids"], rng))
    # distractor pixels are background, the centre region carries the class
    assert np.all(tg["semantic"][tg["mask"]] == 5)
    inst = scene["instance_mask"]
    dist_blocks = targets.block_mode_labels(np.where(inst == 2, 1, 0), 2) == 1
    assert np.all(tg["semantic"][dist_blocks & ~tg["mask"]] == 0)
    # depth: block means of valid pixels (a block with one hole averages the others)
    d = np.ones((16, 16), np.float32)
    d[:8, :8] = 2.0
    d[0, 0] = 0.0
    d[8:, 8:] = 0.0
    np.testing.assert_allclose(targets.block_mean_depth(d), [[2.0, 1.0], [1.0, 0.0]])
    batch = targets.stack_targets([tg, tg])
    assert batch["heatmap"].shape == (2, 1, 15, 20) and batch["params"].shape == (2, 141, 15, 20)
    assert batch["mask"].dtype.is_floating_point is False and batch["semantic"].shape == (2, 15, 20)


def test_bad_inputs_raise():
    rng = np.random.default_rng(9)
    scene = targets.toy_scene(rng, 160, 120, class_ids=(1,))
    codes = targets.random_codes(scene["shape_ids"], rng)
    bad = {k: (v[:, :-4] if k in ("depth", "instance_mask") else v) for k, v in scene.items()}
    with pytest.raises(ValueError, match="divisible"):
        targets.build_targets(bad, codes)
    with pytest.raises(ValueError, match="missing"):
        targets.build_targets({"depth": scene["depth"]}, codes)
    with pytest.raises(ValueError, match="heatmap"):
        targets.build_targets(scene, codes, heatmap="disc")


def test_object_balance_weights_sum_to_one_per_object():
    rng = np.random.default_rng(11)
    scene = targets.toy_scene(rng, 320, 240)
    tg = targets.build_targets(scene, targets.random_codes(scene["shape_ids"], rng))
    w, owner, mask = tg["weight"], tg["owner"], tg["mask"]
    assert w.dtype == np.float32 and np.all(w[~mask] == 0) and np.all(w[mask] > 0)
    for k in np.flatnonzero(tg["has_peak"]):
        if np.any(owner == k):
            assert w[owner == k].sum() == pytest.approx(1.0, rel=1e-6)
    assert w.sum() == pytest.approx(len(np.unique(owner[mask])), rel=1e-5)


def test_facing_map_holds_each_owners_facing_angle():
    rng = np.random.default_rng(12)
    scene = targets.toy_scene(rng, 320, 240)  # one object of each category
    tg = targets.build_targets(scene, targets.random_codes(scene["shape_ids"], rng))
    facing, owner, mask = tg["facing"], tg["owner"], tg["mask"]
    assert facing.dtype == np.float32 and np.all(np.isnan(facing[~mask]))
    seen = set()
    for k in np.unique(owner[mask]):
        cls, T = int(scene["class_ids"][k]), scene["T_cam_obj"][k]
        cells = facing[owner == k]
        if cls in geometry.FACING_CLASS_IDS:
            assert np.allclose(cells, geometry.facing_angle_deg(T[:3, :3], T[:3, 3]), atol=1e-3)
            seen.add(cls)
        else:
            assert np.all(np.isnan(cells)), geometry.CLASS_NAMES[cls]  # bottle, bowl, can: no facing
    assert seen == set(geometry.FACING_CLASS_IDS)
    batch = targets.stack_targets([tg, tg])
    assert batch["facing"].shape == (2, *mask.shape)
