"""``camera_sweep``: scenes seen from a moved camera, and the NOCS figures per camera setting."""

import dataclasses

import numpy as np
import pytest
from test_evaluate import gt_detections

from csnap_lib import camera_sweep, dataset, geometry, paths, render, scenes, weights
from csnap_lib.config import FINGERPRINT_NEUTRAL, DataConfig, preset

CFG = preset("tiny")


def test_camera_at_is_the_sampled_camera():
    rng = np.random.default_rng(3)
    T = scenes.sample_camera(rng)
    eye = -T[:3, :3].T @ T[:3, 3]  # the camera centre in the world
    assert 0.55 - 0.1 <= np.linalg.norm(eye - [0, 0.03, 0]) <= 1.3 + 0.1
    T2 = scenes.camera_at(1.0, 90.0 - 1e-6, 0.0)
    assert np.allclose(-T2[:3, :3].T @ T2[:3, 3], [0.0, 1.03, 0.0], atol=1e-6)  # straight above the target


def test_a_farther_camera_sees_the_same_objects_smaller_and_deeper():
    renderer = render.get_renderer(CFG.render.width, CFG.render.height)
    near = camera_sweep.moved_scene(CFG, "test", 0, 0.6, 45.0, renderer)
    far = camera_sweep.moved_scene(CFG, "test", 0, 1.6, 45.0, renderer)
    assert near is not None and far is not None
    assert np.array_equal(near["shape_ids"], far["shape_ids"])  # the same draw, only the camera moved
    assert np.median(far["T_cam_obj"][:, 2, 3]) > np.median(near["T_cam_obj"][:, 2, 3]) + 0.5
    assert far["visible_pixels"].sum() < near["visible_pixels"].sum()


def test_sweep_scores_a_perfect_and_an_empty_predictor():
    settings = [("distance", 0.8, 45.0), ("elevation", 0.9, 80.0)]
    perfect = camera_sweep.camera_sweep(lambda rgb, depth, K: gt_detections(_scene_of(depth)), CFG, n_scenes=2,
                                        settings=settings, progress=False)
    empty = camera_sweep.camera_sweep(lambda rgb, depth, K: [], CFG, n_scenes=2, settings=settings, progress=False)
    assert [r["in_training_range"] for r in perfect] == [True, False]
    assert all(r["scenes"] == 2 and r["objects"] > 0 for r in perfect)
    assert all(r["iou50"] == 100.0 and r["iou50_exact"] == 100.0 and r["10deg10cm"] == 100.0 for r in perfect)
    assert all(r["iou50"] == 0.0 for r in empty)
    fig = camera_sweep.plot_sweep(perfect)
    assert len(fig.axes) == 2
    with pytest.raises(ValueError, match="n_scenes"):
        camera_sweep.camera_sweep(lambda *a: [], CFG, n_scenes=0, progress=False)


_RENDERED: dict = {}


def _scene_of(depth):
    """The moved scene whose depth image this is (the perfect predictor looks its ground truth up)."""
    if not _RENDERED:
        renderer = render.get_renderer(CFG.render.width, CFG.render.height)
        for dist, elev in ((0.8, 45.0), (0.9, 80.0)):
            for i in range(2):
                s = camera_sweep.moved_scene(CFG, "test", i, dist, elev, renderer)
                _RENDERED[s["depth"].tobytes()] = s
    return _RENDERED[np.asarray(depth, dtype=np.float32).tobytes()]


@pytest.fixture(scope="module")
def samples():
    return [dataset.load_scene(f) for f in sorted(paths.sample_dir().glob("course_test_*.npz"))]


def _perfect(samples, turn: float = 0.0):
    """A predictor that returns the ground truth of the sample it is shown, turned by ``turn`` about the up axis."""
    def predict(rgb, depth, K):
        dets = gt_detections(next(s for s in samples if np.array_equal(s["depth"], depth)))
        return [dataclasses.replace(d, R=d.R @ geometry.rot_y(turn)) for d in dets]
    return predict


def test_facing_by_footprint_groups_objects_by_their_pixel_size(samples):
    perfect = camera_sweep.facing_by_footprint(_perfect(samples), samples, classes=range(1, 7), groups=2)
    assert perfect and all(r["within_10deg"] == 100.0 and r["median_deg"] < 1e-3 for r in perfect)
    for name in {r["class"] for r in perfect}:
        rows = [r for r in perfect if r["class"] == name]
        assert all(a["px_high"] <= b["px_low"] for a, b in zip(rows, rows[1:]))  # small ones first
        assert all(0 < r["px_low"] <= r["px_high"] for r in rows)
    assert sum(r["objects"] for r in perfect) == sum(int(np.sum(s["class_ids"] > 0)) for s in samples)

    wrong = camera_sweep.facing_by_footprint(_perfect(samples, np.pi), samples, groups=1)  # turned half round
    assert {r["class"] for r in wrong} <= {"camera", "laptop", "mug"} and any(r["class"] != "mug" for r in wrong)
    assert all(r["median_deg"] > 170.0 for r in wrong if r["class"] != "mug")
    with pytest.raises(ValueError, match="groups"):
        camera_sweep.facing_by_footprint(_perfect(samples), samples, groups=0)


WIDE = {"camera_distance_m": (0.4, 1.8), "camera_elevation_deg": (15.0, 80.0)}


def test_a_camera_band_moves_the_cameras_and_keeps_its_own_folder():
    course = preset("course")
    wide = course.replace(data=WIDE)
    assert course.data.default_cameras and not wide.data.default_cameras
    shipped = {e["fingerprint"] for e in weights.read_manifest()["files"] if e["kind"] == "net"}
    assert weights.fingerprint(course, "net") in shipped  # the new fields leave the shipped keys alone
    assert weights.fingerprint(wide, "net") not in shipped
    assert paths.split_dir(course, "train") == paths.split_dir("course", "train")
    assert paths.split_dir(wide, "train").parent.name.startswith("course_cameras_")
    assert "camera_distance_m" not in dataset.split_parameters(course, "train", 0)  # old manifests still match
    assert dataset.split_parameters(wide, "train", 0)["camera_elevation_deg"] == [15.0, 80.0]
    # the same draws, only the camera moved: the objects stay, the distances follow the band
    spec = dataset.sample_spec(CFG, "test", np.random.default_rng([5, 0]))
    moved = dataset.sample_spec(CFG.replace(data=WIDE), "test", np.random.default_rng([5, 0]))
    assert [o.shape_id for o in spec.objects] == [o.shape_id for o in moved.objects]
    for k in range(40):
        T = scenes.sample_camera(np.random.default_rng([9, k]), (1.6, 1.8), (70.0, 80.0))
        eye = -T[:3, :3].T @ T[:3, 3]
        assert 1.6 - 0.1 <= np.linalg.norm(eye - [0, 0.03, 0]) <= 1.8 + 0.1 and eye[1] > 1.4
    for bad in ({"camera_distance_m": (1.0, 0.5)}, {"camera_elevation_deg": (20.0, 95.0)}):
        with pytest.raises(ValueError, match="camera_"):
            course.replace(data=bad)


def test_the_sweep_reads_the_training_band_from_the_config():
    settings = [("distance", 1.6, 45.0)]
    rows = camera_sweep.camera_sweep(lambda *a: [], CFG.replace(data=WIDE), n_scenes=1, settings=settings,
                                     progress=False)
    assert rows[0]["in_training_range"]
    assert not camera_sweep.camera_sweep(lambda *a: [], CFG, n_scenes=1, settings=settings,
                                         progress=False)[0]["in_training_range"]
    assert rows[0]["training_band"] == {"distance_m": [0.4, 1.8], "elevation_deg": [15.0, 80.0]}
    fig = camera_sweep.plot_sweep(rows)
    spans = [p.get_bbox() for p in fig.axes[0].patches]  # the shaded band of the distance panel (data units)
    assert len(spans) == 1 and np.allclose([spans[0].x0, spans[0].x1], [0.4, 1.8])


def test_the_default_band_is_written_once():
    d = DataConfig()
    assert d.camera_distance_m == scenes.CAMERA_DISTANCE_M and d.camera_elevation_deg == scenes.CAMERA_ELEVATION_DEG
    assert FINGERPRINT_NEUTRAL["data"] == {"camera_distance_m": list(scenes.CAMERA_DISTANCE_M),
                                           "camera_elevation_deg": list(scenes.CAMERA_ELEVATION_DEG),
                                           "focal_scale": d.focal_scale, "layout_scale": d.layout_scale}
    # a band written with ints, floats or a list is one band: one folder, one key
    same = [preset("course").replace(data={"camera_distance_m": b}) for b in ((1, 2), (1.0, 2.0), [1, 2.0])]
    assert len({c.data_folder for c in same}) == 1 and len({weights.fingerprint(c, "net") for c in same}) == 1


def test_a_folder_of_another_band_is_stale_for_the_default_one(tmp_path):
    dataset.generate(CFG.replace(data=WIDE), "test", 1, CFG.scene_seed("test"), tmp_path, workers=1, progress=False)
    default = dataset.split_parameters(CFG, "test", CFG.scene_seed("test"))
    assert "camera_distance_m" in (dataset._stale_parameters(tmp_path, default) or "")
    wide = dataset.split_parameters(CFG.replace(data=WIDE), "test", CFG.scene_seed("test"))
    assert dataset._stale_parameters(tmp_path, wide) is None


NARROW = {"focal_scale": 2.0, "layout_scale": 0.7}


def test_a_narrower_camera_doubles_the_pixels_and_keeps_its_own_folder():
    course = preset("course")
    narrow = course.replace(data=NARROW)
    assert not narrow.data.default_cameras and narrow.data_folder != course.data_folder
    assert weights.fingerprint(narrow, "net") != weights.fingerprint(course, "net")
    assert "focal_scale" not in dataset.split_parameters(course, "train", 0)  # old manifests still match
    assert dataset.split_parameters(narrow, "train", 0)["focal_scale"] == 2.0
    spec = dataset.sample_spec(CFG, "test", np.random.default_rng([5, 0]))
    near = dataset.sample_spec(CFG.replace(data=NARROW), "test", np.random.default_rng([5, 0]))
    assert np.allclose(near.K[:2, :2], 2 * spec.K[:2, :2]) and np.allclose(near.K[:2, 2], spec.K[:2, 2])
    # the objects stand closer to the table centre: within 0.7 of the largest area of the default layout
    bound = 0.7 * (0.18 + 0.025 * (CFG.data.max_objects + 1))  # scenes.sample_scene's spread, one distractor
    radii = {}
    for name, c in (("narrow", CFG.replace(data=NARROW)), ("default", CFG)):
        draws = [dataset.sample_spec(c, "train", np.random.default_rng([7, k])) for k in range(20)]
        radii[name] = [np.hypot(o.T_world_obj[0, 3], o.T_world_obj[2, 3]) for d in draws for o in d.objects]
    assert max(radii["narrow"]) <= bound < max(radii["default"])
    for bad in ({"focal_scale": 0.0}, {"layout_scale": 9.0}, {"focal_scale": True}, {"layout_scale": "1"}):
        with pytest.raises(ValueError, match="DataConfig"):
            course.replace(data=bad)
