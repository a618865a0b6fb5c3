"""``inference.predict``: records, the empty case, bad inputs, resizing, and the demo command."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from csnap_lib import evaluate, geometry, inference, paths, weights
from csnap_lib.config import preset
from csnap_lib.facing import soft_labels
from csnap_lib.layout import PARAM_DIM, ROTATION, SCALE, TRANSLATION
from csnap_lib.models.autoencoder import build_autoencoder
from csnap_lib.models.centersnap import CenterSnap

CFG = preset("tiny")
SAMPLE = paths.sample_dir() / "course_test_00000.npz"


def _planted_predictor(peak_cell=None, t=(0.05, -0.02, 0.9), s=0.2, translation="peak", class_id=4,
                       facing=None, facing_mode="combined", min_confidence=0.5, rotation_bias=None,
                       rotation="up_first"):
    """A predictor whose network outputs constant maps: no peak, or one planted at ``peak_cell``; with
    ``facing`` (degrees) the facing bins say that angle."""
    model = CenterSnap(CFG)
    with torch.no_grad():
        for head in (model.heatmap_head, model.params_head, model.semantic_head):
            head.predictor.weight.zero_()
            head.predictor.bias.zero_()
        model.params_head.predictor.bias[ROTATION] = (torch.eye(3).reshape(9) * 2.0 if rotation_bias is None
                                                      else torch.as_tensor(rotation_bias).float().reshape(9))
        model.params_head.predictor.bias[TRANSLATION] = torch.tensor(t)
        model.params_head.predictor.bias[SCALE] = s
        model.semantic_head.predictor.bias[class_id] = 5.0  # "can" everywhere by default
        if facing is not None:
            labels = soft_labels(torch.tensor([float(facing)]), CFG.net.facing_bins)[0]
            model.params_head.predictor.bias[PARAM_DIM:] = torch.log(labels + 1e-6)
    pred = inference.Predictor(model, build_autoencoder(CFG.ae), CFG, translation=translation,
                               facing=facing_mode, facing_min_confidence=min_confidence,
                               rotation=rotation)
    if peak_cell is not None:
        original = pred.maps

        def maps(rgb, depth):
            out = original(rgb, depth)
            out["heatmap"][0, 0, peak_cell[0], peak_cell[1]] = 0.9
            return out

        pred.maps = maps
    return pred


def _rgbd(h=120, w=160):
    rng = np.random.default_rng(0)
    return (rng.uniform(0, 255, (h, w, 3))).astype(np.uint8), np.full((h, w), 1.0, np.float32)


def test_the_score_modes_and_the_background_filter():
    rgb, depth = _rgbd()
    K = geometry.intrinsics(160, 120)
    pred = _planted_predictor(peak_cell=(7, 9))
    pred.score = "heatmap"  # the paper's: the peak value alone
    assert np.isclose(inference.predict(rgb, depth, K, predictor=pred)[0].score, 0.9)
    pred.max_background = 0.01  # the peak's background probability is about 0.0065: kept
    assert len(inference.predict(rgb, depth, K, predictor=pred)) == 1
    pred.max_background = 0.005  # dropped
    assert inference.predict(rgb, depth, K, predictor=pred) == []
    for bad in ({"score": "peak"}, {"max_background": 0.0}, {"max_background": 1.5}):
        with pytest.raises(ValueError, match="score must be|max_background must be"):
            inference.Predictor(pred.model, pred.autoencoder, CFG, **bad)


def test_no_objects_gives_an_empty_list():
    rgb, depth = _rgbd()
    assert inference.predict(rgb, depth, geometry.intrinsics(160, 120), predictor=_planted_predictor()) == []


def test_a_planted_peak_becomes_a_documented_record():
    rgb, depth = _rgbd()
    pred = _planted_predictor(peak_cell=(7, 9))
    dets = inference.predict(rgb, depth, geometry.intrinsics(160, 120), predictor=pred)
    assert len(dets) == 1
    d = dets[0]
    assert d.class_name == "can" and d.class_id == 4 and np.isclose(d.extras["heatmap_score"], 0.9)
    # the confidence is the peak times the class probability; the semantic head's logits are 5 for a can, 0 else
    assert np.isclose(d.class_score, np.exp(5) / (np.exp(5) + 6), atol=1e-3) and np.isclose(d.score, 0.9 * d.class_score)
    assert np.isclose(d.extras["background_prob"], 1 / (np.exp(5) + 6), atol=1e-4)
    assert geometry.is_rotation(d.R) and np.allclose(d.R, np.eye(3), atol=1e-3)
    # bf16 autocast (on CPUs with native bf16) rounds the outputs to ~3 significant digits; the default
    # "peak" translation keeps the regressed depth on the ray through the peak (a lone cell: its centre)
    assert np.allclose(d.pixel, [9 * 8 + 3.5, 7 * 8 + 3.5])
    ray = np.linalg.inv(geometry.intrinsics(160, 120)) @ np.array([9 * 8 + 3.5, 7 * 8 + 3.5, 1.0])
    assert np.allclose(d.t, 0.9 * ray, atol=5e-3) and np.isclose(d.s, 0.2, atol=2e-3)
    d_reg = inference.predict(rgb, depth, geometry.intrinsics(160, 120),
                              predictor=_planted_predictor(peak_cell=(7, 9), translation="regressed"))[0]
    assert np.allclose(d_reg.t, [0.05, -0.02, 0.9], atol=5e-3)  # the paper's: the channels as they are
    assert d.points_canon.shape == (CFG.ae.n_out_points, 3) and d.code.shape == (128,)
    assert np.allclose(d.points_cam, d.points_canon @ (d.s * d.R).T + d.t, atol=1e-5)
    assert np.allclose(d.box_cam, geometry.box_corners(d.size) @ (d.s * d.R).T + d.t, atol=1e-6)
    assert np.allclose(d.size, 2 * np.abs(d.points_canon).max(0))
    assert np.allclose(d.sRT, geometry.sim3(d.R, d.t, d.s))
    assert set(pred.timings) == {"network_ms", "reconstruction_ms"}
    # another resolution: resized to the model's, the peak is reported in the input's pixels
    rgb2, depth2 = _rgbd(240, 320)
    d2 = inference.predict(rgb2, depth2, geometry.intrinsics(320, 240), predictor=pred)[0]
    assert np.allclose(d2.pixel, (d.pixel + 0.5) * 2 - 0.5)


@pytest.mark.parametrize("case, match", [
    ("mismatch", "different sizes"),
    ("rgb_float", "uint8"),
    ("depth_uint16", "millimetres"),
    ("depth_mm", "millimetres"),
    ("all_nan", "NaN"),
    ("empty", "every pixel is 0"),
    ("K", "3x3"),
])
def test_bad_input_is_refused_with_a_helpful_message(case, match):
    rgb, depth = _rgbd()
    K = geometry.intrinsics(160, 120)
    if case == "mismatch":
        depth = depth[:100]
    elif case == "rgb_float":
        rgb = rgb / 255.0
    elif case == "depth_uint16":
        depth = (depth * 1000).astype(np.uint16)
    elif case == "depth_mm":
        depth = depth * 1000
    elif case == "all_nan":
        depth = np.full_like(depth, np.nan)
    elif case == "empty":
        depth = np.zeros_like(depth)
    elif case == "K":
        K = np.eye(4)
    with pytest.raises(ValueError, match=match):
        inference.predict(rgb, depth, K, predictor=_planted_predictor())


def test_nan_depth_counts_as_missing():
    rgb, depth = _rgbd()
    depth[:10] = np.nan
    _, clean, _ = inference.check_rgbd(rgb, depth, geometry.intrinsics(160, 120))
    assert np.all(clean[:10] == 0) and np.all(clean[10:] == 1)


def test_demo_explains_missing_weights(tmp_path):
    env = dict(os.environ, CSNAP_DATA=str(tmp_path / "empty"))
    done = subprocess.run([sys.executable, "-m", "csnap_lib", "demo", str(SAMPLE), "--out", str(tmp_path / "r.png"),
                           "--preset", "tiny"], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "python -m csnap_lib.train --preset tiny" in done.stderr


def test_demo_runs_on_the_committed_sample_with_tiny_weights(tmp_path):

    if not weights.trained_path(CFG, "net").exists():
        pytest.skip("tiny weights are trained by `make test` before the notebooks; run it once")
    out = tmp_path / "result.png"
    done = subprocess.run([sys.executable, "-m", "csnap_lib", "demo", str(SAMPLE), "--out", str(out),
                           "--preset", "tiny"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert out.stat().st_size > 10_000 and "wrote" in done.stdout


def test_reconstruction_views_are_offline_and_static():
    from csnap_lib import dataset
    from csnap_lib.viz import scene3d

    scene = dataset.load_scene(SAMPLE)
    rgb, depth = _rgbd()
    dets = inference.predict(rgb, depth, geometry.intrinsics(160, 120), predictor=_planted_predictor(peak_cell=(7, 9)))
    html = scene3d.meshcat_html(dets, scene)
    assert html.count("fetch(\"data:application/octet-binary;base64,") == len(dets) + int((scene["class_ids"] > 0).sum()) + 2
    assert "src=\"http" not in html and "<link" not in html  # no external scripts or stylesheets: works offline
    fig = scene3d.plot_reconstruction(dets, scene=scene)
    assert len(fig.axes) == 2


def test_translation_mode_is_checked():
    model = CenterSnap(CFG)
    with pytest.raises(ValueError, match="translation must be one of"):
        inference.Predictor(model, build_autoencoder(CFG.ae), CFG, translation="ray")


def test_the_up_first_rotation_keeps_the_up_axis_the_y_column_gives():
    rgb, depth, K = *_rgbd(), geometry.intrinsics(160, 120)
    R0 = geometry.rot_x(0.4) @ geometry.rot_z(-0.3)  # a laptop leaning back and to the side
    M = R0.copy()  # the y column right, the x and z columns each tilted 20 degrees towards the y axis
    M[:, 0] = (R0 @ geometry.rot_z(0.35))[:, 0]
    M[:, 2] = (R0 @ geometry.rot_x(-0.35))[:, 2]
    kw = dict(peak_cell=(7, 9), class_id=5, rotation_bias=M, facing_mode="regressed")
    up = inference.predict(rgb, depth, K, predictor=_planted_predictor(**kw))[0]
    svd = inference.predict(rgb, depth, K, predictor=_planted_predictor(**kw, rotation="svd"))[0]
    assert geometry.is_rotation(up.R, atol=1e-5) and geometry.is_rotation(svd.R, atol=1e-5)
    assert geometry.rotation_error_deg(up.R, R0, symmetric=True) < 0.1  # the up axis is exactly R0's
    assert geometry.rotation_error_deg(svd.R, R0, symmetric=True) > 5.0  # SVD+ tilts it
    assert geometry.rotation_error_deg(svd.R, geometry.svd_plus(M)) < 1.0  # (the maps may be bf16)
    assert inference.Predictor(CenterSnap(CFG), build_autoencoder(CFG.ae), CFG).rotation == "up_first"  # default
    with pytest.raises(ValueError, match="rotation must be one of"):
        inference.Predictor(CenterSnap(CFG), build_autoencoder(CFG.ae), CFG, rotation="nearest")


def test_combined_facing_averages_the_bins_and_the_regressed_rotation():
    rgb, depth, K = *_rgbd(), geometry.intrinsics(160, 120)
    probe = inference.predict(rgb, depth, K, predictor=_planted_predictor(peak_cell=(7, 9), class_id=3,
                                                                          facing=0.0, facing_mode="regressed"))[0]
    own = geometry.facing_angle_deg(probe.R, probe.t)  # the regressed (identity) rotation's facing angle
    kw = dict(peak_cell=(7, 9), class_id=3, facing_mode="combined")
    near = inference.predict(rgb, depth, K, predictor=_planted_predictor(**kw, facing=own + 30.0))[0]
    assert abs((geometry.facing_angle_deg(near.R, near.t) - (own + 15.0) + 180) % 360 - 180) < 1.0  # the mean
    assert near.extras["facing_used"] and geometry.rotation_error_deg(near.R, np.eye(3), symmetric=True) < 0.5
    far = inference.predict(rgb, depth, K, predictor=_planted_predictor(**kw, facing=own + 120.0))[0]
    assert abs((geometry.facing_angle_deg(far.R, far.t) - (own + 120.0) + 180) % 360 - 180) < 1.0  # the bins
    assert inference.Predictor(CenterSnap(CFG), build_autoencoder(CFG.ae), CFG).facing == "combined"  # default


def test_the_facing_bins_turn_a_camera_about_its_up_axis():
    rgb, depth, K = *_rgbd(), geometry.intrinsics(160, 120)
    kw = dict(peak_cell=(7, 9), class_id=3, facing=-100.0)  # a camera, its front turned 100 degrees
    d = inference.predict(rgb, depth, K, predictor=_planted_predictor(**kw))[0]
    assert d.class_name == "camera" and geometry.is_rotation(d.R)
    assert abs(geometry.facing_angle_deg(d.R, d.t) - -100.0) < 1.0 and abs(d.extras["facing_deg"] + 100) < 1.0
    assert d.extras["facing_confidence"] > 0.8  # soft labels one bin wide: ~0.88 in three bins
    assert geometry.rotation_error_deg(d.R, np.eye(3), symmetric=True) < 0.5  # the up axis stays
    assert np.allclose(d.extras["R_regressed"], np.eye(3), atol=1e-3)
    assert np.allclose(d.points_cam, d.points_canon @ (d.s * d.R).T + d.t, atol=1e-5)  # posed with the new R
    assert d.extras["facing_used"]
    kept = inference.predict(rgb, depth, K, predictor=_planted_predictor(**kw, facing_mode="regressed"))[0]
    assert np.allclose(kept.R, np.eye(3), atol=1e-3) and abs(kept.extras["facing_deg"] + 100) < 1.0
    unsure = inference.predict(rgb, depth, K, predictor=_planted_predictor(**kw, min_confidence=0.95))[0]
    assert np.allclose(unsure.R, np.eye(3), atol=1e-3) and not unsure.extras["facing_used"]  # not confident enough
    can = inference.predict(rgb, depth, K, predictor=_planted_predictor(peak_cell=(7, 9), facing=-100.0))[0]
    assert np.allclose(can.R, np.eye(3), atol=1e-3) and "facing_deg" not in can.extras  # symmetric: untouched
    with pytest.raises(ValueError, match="facing must be one of"):
        inference.Predictor(CenterSnap(CFG), build_autoencoder(CFG.ae), CFG, facing="both")
    with pytest.raises(ValueError, match="facing_min_confidence"):
        inference.Predictor(CenterSnap(CFG), build_autoencoder(CFG.ae), CFG, facing_min_confidence=1.5)


def test_decoded_shapes_are_unit_diagonal_unless_asked_not_to():
    rgb, depth = _rgbd()
    K = geometry.intrinsics(160, 120)
    pred = _planted_predictor(peak_cell=(7, 9))
    assert pred.unit_diagonal  # the default
    unit = inference.predict(rgb, depth, K, predictor=pred)[0]
    pred.unit_diagonal = False
    raw = inference.predict(rgb, depth, K, predictor=pred)[0]
    assert np.linalg.norm(np.ptp(unit.points_canon, axis=0)) == pytest.approx(1.0, abs=1e-5)
    diag = np.linalg.norm(np.ptp(raw.points_canon, axis=0))
    np.testing.assert_allclose(unit.points_canon * diag, raw.points_canon, atol=1e-5)  # the same cloud, scaled
    assert unit.extras["decoded_diagonal"] == pytest.approx(diag, rel=1e-6) and "decoded_diagonal" not in raw.extras
    np.testing.assert_allclose(unit.size, 2 * np.abs(unit.points_canon).max(axis=0), rtol=1e-6)
    np.testing.assert_allclose(unit.points_cam, geometry.canonical_to_camera(unit.points_canon, unit.R, unit.t, unit.s),
                               atol=1e-5)


def _record(class_id, t, R=None, pixel=(0.0, 0.0)):
    """A bare Detection at translation t (what failure_causes reads: class, t, R, peak pixel)."""
    z = np.zeros(3)
    R = np.eye(3) if R is None else R
    return inference.Detection(class_id=class_id, class_name=geometry.CLASS_NAMES[class_id], score=0.9,
                               class_score=1.0, pixel=np.asarray(pixel, float), R=np.asarray(R, float),
                               t=np.asarray(t, float), s=0.2, code=np.zeros(128), points_canon=np.zeros((1, 3)),
                               points_cam=np.zeros((1, 3)), size=z, box_cam=np.zeros((8, 3)))


def test_failure_causes_name_each_kind_of_error():
    h, w = 40, 60
    T = np.stack([np.eye(4)] * 5)
    centres = [(0.0, 0, 1.0), (0.3, 0, 1.0), (-0.3, 0, 1.0), (0.0, 0.3, 1.0), (0.0, -0.3, 1.2)]
    for k, c in enumerate(centres):
        T[k, :3, 3] = c
    mask = np.zeros((h, w), np.int32)
    mask[5, 50] = 5  # object 4 (a distractor) under a false peak
    scene = {"class_ids": np.array([3, 6, 1, 2, 0]), "T_cam_obj": T, "handle_visible": np.array([1, 1, 1, 1, 0]),
             "visible_pixels": np.array([900, 900, 40, 900, 900]), "instance_mask": mask, "depth": np.ones((h, w))}
    dets = [_record(3, centres[0], R=geometry.rot_y(np.pi)),  # the camera, found but turned round
            _record(5, centres[1]),  # the mug, named laptop
            _record(4, (0.0, -0.3, 1.2), pixel=(50, 5)),  # a can on the distractor
            _record(4, (0.5, 0.5, 2.0), pixel=(1, 1))]  # a can on the table
    causes = evaluate.failure_causes(dets, scene, min_visible_pixels=20)
    kinds = sorted((c, k, i) for c, _, k, i in causes)
    assert kinds == sorted([("facing the wrong way", 0, 0), ("false peak on a distractor", 2, 4),
                            ("false peak elsewhere", 3, -1), ("false peak elsewhere", 1, -1),
                            ("class confusion", 1, 1), ("occluded or small", -1, 2), ("no peak", -1, 3)])
    assert all(c in evaluate.FAILURE_CAUSES for c, *_ in causes)
    assert "mug named laptop" in dict((c, d) for c, d, *_ in causes)["class confusion"]
    perfect = [_record(c, centres[k]) for k, c in enumerate(scene["class_ids"]) if c > 0]
    assert evaluate.failure_causes(perfect, scene, min_visible_pixels=20) == []
