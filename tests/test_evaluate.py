"""``evaluate``: NOCS result dicts from scenes, the perfect-prediction score, JSON helpers, the CLI."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from csnap_lib import dataset, evaluate, geometry, inference, metrics, paths, shapes, weights
from csnap_lib.config import preset
from csnap_lib.targets import min_pixels_at

CFG = preset("tiny")
SAMPLES = sorted(paths.sample_dir().glob("course_test_*.npz"))


def gt_detections(scene, min_visible_pixels=0, score=1.0):
    """The ground truth of a scene as ``inference.Detection`` records: a perfect detector."""
    dets = []
    for i, cid in enumerate(scene["class_ids"]):
        if cid == 0 or scene["visible_pixels"][i] < min_visible_pixels:
            continue
        T, s, size = scene["T_cam_obj"][i], float(scene["scales"][i]), scene["sizes"][i]
        pts = shapes.make_shape(*shapes.parse_shape_id(int(scene["shape_ids"][i]))).points
        R, t = T[:3, :3].copy(), T[:3, 3].copy()
        dets.append(inference.Detection(
            class_id=int(cid), class_name=geometry.CLASS_NAMES[int(cid)], score=score, class_score=1.0,
            pixel=geometry.project(t[None], scene["K"])[0], R=R, t=t, s=s, code=np.zeros(128, np.float32),
            points_canon=pts, points_cam=geometry.canonical_to_camera(pts, R, t, s).astype(np.float32),
            size=np.asarray(size, dtype=np.float64), box_cam=geometry.canonical_to_camera(geometry.box_corners(size), R, t, s)))
    return dets


@pytest.fixture(scope="module")
def samples():
    return [dataset.load_scene(f) for f in SAMPLES]


def test_nocs_result_builds_valid_dicts(samples):
    assert len(samples) >= 3
    for scene in samples:
        dets = gt_detections(scene)
        r = evaluate.nocs_result(scene, dets)
        clean = metrics.validate_result(r)
        cat = np.flatnonzero(scene["class_ids"] > 0)
        assert set(r) == set(metrics.RESULT_KEYS)
        assert r["gt_RTs"].shape == (len(cat), 4, 4) and r["pred_RTs"].shape == (len(dets), 4, 4)
        np.testing.assert_array_equal(clean["gt_class_ids"], scene["class_ids"][cat])
        np.testing.assert_array_equal(r["gt_handle_visibility"], scene["handle_visible"][cat].astype(int))
        np.testing.assert_allclose(r["gt_scales"], scene["sizes"][cat])
        for k, i in enumerate(cat):  # sRT = [[s R, t], [0, 1]] decomposes back into the scene's pose and scale
            R, t, s = geometry.sim3_decompose(r["gt_RTs"][k])
            np.testing.assert_allclose(R, scene["T_cam_obj"][i][:3, :3], atol=1e-9)
            np.testing.assert_allclose(t, scene["T_cam_obj"][i][:3, 3], atol=1e-12)
            assert s == pytest.approx(scene["scales"][i])
        np.testing.assert_allclose(r["pred_RTs"], r["gt_RTs"], atol=1e-12)
    # a mug with a hidden handle is marked 0, the others 1 (sample 1 holds one)
    assert 0 in evaluate.nocs_result(samples[1], [])["gt_handle_visibility"]


def test_nocs_result_visibility_filter_and_empty_predictions(samples):
    scene = samples[3]
    limit = 1000
    r = evaluate.nocs_result(scene, [], min_visible_pixels=limit)
    keep = (scene["class_ids"] > 0) & (scene["visible_pixels"] >= limit)
    assert 0 < keep.sum() < (scene["class_ids"] > 0).sum()  # the filter drops some objects here
    np.testing.assert_array_equal(r["gt_class_ids"], scene["class_ids"][keep])
    for key, shape in (("pred_class_ids", (0,)), ("pred_RTs", (0, 4, 4)), ("pred_scales", (0, 3)), ("pred_scores", (0,))):
        assert r[key].shape == shape
    metrics.validate_result(r)
    iou_aps, _, _, _ = metrics.nocs_map([r], [5], [5], [0.1, 0.5], progress=False)
    assert np.all(iou_aps[-1] == 0)  # ground truth but no predictions: AP 0


@pytest.mark.parametrize("mode", metrics.IOU_MODES)
def test_ground_truth_as_predictions_scores_100(samples, mode):
    results = [evaluate.nocs_result(s, gt_detections(s)) for s in samples]
    summary = metrics.evaluate_results(results, iou_mode=mode, progress=False)
    assert {k: summary[k] for k in metrics.SUMMARY_KEYS} == pytest.approx(dict.fromkeys(metrics.SUMMARY_KEYS, 100.0))
    present = {geometry.CLASS_NAMES[c] for s in samples for c in s["class_ids"] if c > 0}
    for name, row in summary["per_class"].items():
        assert all(math.isnan(v) for v in row.values()) if name not in present else min(row.values()) == 100.0


def test_a_shifted_or_missing_prediction_lowers_the_right_numbers(samples):
    scene = samples[0]  # two bowls, a bottle, two cameras
    dets = gt_detections(scene)
    bottle = next(k for k, d in enumerate(dets) if d.class_name == "bottle")
    dets[bottle].t = dets[bottle].t + np.array([0.03, 0.0, 0.0])  # 3 cm off, rotation exact
    s = metrics.evaluate_results([evaluate.nocs_result(scene, dets)], progress=False)["per_class"]
    assert s["bottle"]["5deg2cm"] == 0.0 and s["bottle"]["5deg5cm"] == 100.0
    assert s["bowl"]["5deg2cm"] == 100.0
    full = gt_detections(scene)
    dropped = [d for d in full if d.class_name != "camera"] + [d for d in full if d.class_name == "camera"][:1]
    s = metrics.evaluate_results([evaluate.nocs_result(scene, dropped)], progress=False)["per_class"]
    assert s["camera"]["iou50"] == pytest.approx(50.0) and s["bowl"]["iou50"] == 100.0  # recall 1/2 at precision 1


class GroundTruthPredictor:
    """Stands in for ``inference.Predictor``: returns each scene's ground truth (found by its depth image)."""

    def __init__(self, scenes, min_visible_pixels):
        self.by_depth = {s["depth"].tobytes(): gt_detections(s, min_visible_pixels, score=0.9) for s in scenes}
        self.timings = {}

    def __call__(self, rgb, depth, K):
        self.timings = {"network_ms": 1.0, "reconstruction_ms": 0.5}
        return self.by_depth[np.asarray(depth, dtype=np.float32).tobytes()]


def test_evaluate_network_with_a_perfect_predictor(tmp_path):
    files = sorted(dataset.ensure_split(CFG, "test", progress=False).glob("scene_*.npz"))[:4]
    scenes = [dataset.load_scene(f) for f in files]
    h, w = CFG.image_size
    out = evaluate.evaluate_network(CFG, "test", progress=False, out_dir=tmp_path, max_scenes=4,
                                    predictor=GroundTruthPredictor(scenes, min_pixels_at(CFG.net.min_visible_pixels, h, w)))
    assert {"direct", "refined", "direct_exact_iou", "reconstruction", "timing", "outputs"} <= set(out)
    for name in ("direct", "direct_exact_iou"):
        assert [out[name][k] for k in metrics.SUMMARY_KEYS] == [100.0] * 9
    for k in metrics.SUMMARY_KEYS:  # ICP from the true pose with the true shape stays close to it
        assert 0.0 <= out["refined"][k] <= 100.0
    assert out["refined"]["iou25"] == 100.0 and out["refined"]["10deg10cm"] == 100.0
    rec = out["reconstruction"]
    assert rec["matched_objects"] == sum(int(np.sum(s["class_ids"] > 0)) for s in scenes) - \
        sum(int(np.sum((s["class_ids"] > 0) & (s["visible_pixels"] < min_pixels_at(CFG.net.min_visible_pixels, h, w))))
            for s in scenes)
    assert rec["chamfer_mean"] == pytest.approx(0.0, abs=1e-12)  # the true points are the prediction
    ref = out["reconstruction_refined"]  # no auto-encoder in this predictor: no shape fit, the same points
    assert ref["fitted"] == 0 and ref["matched_objects"] == rec["matched_objects"]
    assert ref["chamfer_mean"] == pytest.approx(0.0, abs=1e-12)
    assert out["timing"]["scenes"] == 4 and out["timing"]["network_ms_mean"] == 1.0
    assert out["outputs"]["files"] == ["ap_direct.png", "ap_refined.png", "table.md"]
    for f in out["outputs"]["files"]:
        assert (tmp_path / f).stat().st_size > (10_000 if f.endswith(".png") else 300)
    assert "| Ours (tiny test, 4 scenes): CenterSnap | 100.0 | 100.0 |" in (tmp_path / "table.md").read_text()


def test_evaluate_network_without_refinement(tmp_path):
    files = sorted(dataset.ensure_split(CFG, "test", progress=False).glob("scene_*.npz"))[:2]
    scenes = [dataset.load_scene(f) for f in files]
    h, w = CFG.image_size
    out = evaluate.evaluate_network(CFG, "test", progress=False, out_dir=tmp_path, max_scenes=2, refine_poses=False,
                                    predictor=GroundTruthPredictor(scenes, min_pixels_at(CFG.net.min_visible_pixels, h, w)))
    assert {"direct", "direct_exact_iou", "reconstruction", "timing"} <= set(out)
    assert not {"refined", "reconstruction_refined"} & set(out) and "refine_ms_per_object" not in out["timing"]
    assert [out["direct"][k] for k in metrics.SUMMARY_KEYS] == [100.0] * 9
    assert out["outputs"]["files"] == ["ap_direct.png", "table.md"] and not (tmp_path / "ap_refined.png").exists()
    assert "CenterSnap-R" not in (tmp_path / "table.md").read_text().split("| Ours")[1]


def test_json_safe():
    x = {"a": np.float32(1.5), "b": [np.nan, np.inf, -np.inf, 2.0], "c": (np.int64(3), {"d": np.float64(np.nan)}),
         "e": "text", "f": None, "g": True}
    y = evaluate.json_safe(x)
    assert y == {"a": 1.5, "b": [None, None, None, 2.0], "c": [3, {"d": None}], "e": "text", "f": None, "g": True}
    assert type(y["a"]) is float and type(y["c"][0]) is int
    json.dumps(y, allow_nan=False)  # strict JSON
    with pytest.raises(ValueError):
        json.dumps(x, allow_nan=False, default=float)


def test_update_json_merges(tmp_path):
    path = tmp_path / "sub" / "results.json"
    first = evaluate.update_json(path, {"autoencoder": {"chamfer_mean": np.float32(0.25)}, "x": 1})
    assert first == {"autoencoder": {"chamfer_mean": 0.25}, "x": 1}
    merged = evaluate.update_json(path, {"direct": {"iou50": np.nan}, "x": 2})
    assert merged == {"autoencoder": {"chamfer_mean": 0.25}, "direct": {"iou50": None}, "x": 2}
    assert json.loads(path.read_text()) == merged
    assert not [p for p in path.parent.iterdir() if p.name != "results.json"]  # no temporary file left behind
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        evaluate.update_json(path, {"y": 1})
    path.write_text("[1, 2]")
    with pytest.raises(ValueError, match="expected an object"):
        evaluate.update_json(path, {"y": 1})


def test_cli_writes_the_centersnap_sections(tmp_path):
    if not weights.trained_path(CFG, "net").exists() or not weights.trained_path(CFG, "ae").exists():
        pytest.skip("tiny weights are trained by `make test` before the tests; run it once")
    path = tmp_path / "eval.json"
    path.write_text(json.dumps({"autoencoder": {"chamfer_mean": 0.5}}))
    env = dict(os.environ, CSNAP_FAST="1", MPLBACKEND="Agg", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    done = subprocess.run([sys.executable, "-m", "csnap_lib.evaluate", "--preset", "tiny", "--only", "centersnap",
                           "--json", str(path)], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"updated {path}" in done.stdout
    data = json.loads(path.read_text())
    assert data["autoencoder"] == {"chamfer_mean": 0.5}  # the other section survives the update
    for name in ("direct", "refined", "direct_exact_iou"):
        assert set(metrics.SUMMARY_KEYS) <= set(data[name])
        assert set(data[name]["per_class"]) == set(geometry.CATEGORY_NAMES)
        for k in metrics.SUMMARY_KEYS:
            assert data[name][k] is None or 0.0 <= data[name][k] <= 100.0
    assert {"chamfer_mean", "chamfer_per_category", "matched_objects"} <= set(data["reconstruction"])
    fitted = data["reconstruction_refined"]  # the tiny model's predictor has the auto-encoder: shapes are fitted
    assert {"chamfer_mean", "chamfer_per_category", "matched_objects", "fitted"} <= set(fitted)
    assert fitted["matched_objects"] == data["reconstruction"]["matched_objects"]
    assert 0 <= fitted["fitted"] <= fitted["matched_objects"]
    assert data["timing"]["scenes"] == CFG.data.n_test
    assert data["outputs"]["files"] == ["ap_direct.png", "ap_refined.png", "table.md"]


def test_two_worker_processes_give_the_sequential_figures(tmp_path):
    if not weights.trained_path(CFG, "net").exists() or not weights.trained_path(CFG, "ae").exists():
        pytest.skip("tiny weights are trained by `make test` before the tests; run it once")
    one = evaluate.evaluate_network(CFG, "test", progress=False, out_dir=tmp_path / "one", workers=1)
    two = evaluate.evaluate_network(CFG, "test", progress=False, out_dir=tmp_path / "two", workers=2)
    assert (one["timing"]["workers"], two["timing"]["workers"]) == (1, 2)
    assert one["timing"]["score"] == two["timing"]["score"] == "heatmap_class"
    assert one["timing"]["detections"] == two["timing"]["detections"]
    for name in ("direct", "refined"):
        assert [one[name][k] for k in metrics.SUMMARY_KEYS] == pytest.approx([two[name][k] for k in metrics.SUMMARY_KEYS],
                                                                                abs=1e-6, nan_ok=True)
    assert one["reconstruction_refined"]["chamfer_mean"] == pytest.approx(two["reconstruction_refined"]["chamfer_mean"])
    with pytest.raises(ValueError, match="workers must be >= 1"):
        evaluate.evaluate_network(CFG, "test", progress=False, out_dir=tmp_path, workers=0)
    # the official code's ranking: the same detections, each ranked by its peak alone
    peak = evaluate.evaluate_network(CFG, "test", progress=False, out_dir=tmp_path / "peak", workers=2,
                                     refine_poses=False, score="heatmap")
    assert peak["timing"]["score"] == "heatmap" and peak["timing"]["detections"] == one["timing"]["detections"]
