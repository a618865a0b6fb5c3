"""Scenes, depth noise and the on-disk dataset: determinism, ground truth consistent with pixels, errors."""

import hashlib
import json

import numpy as np
import pytest

from csnap_lib import dataset, depth_noise, geometry
from csnap_lib.config import preset

CFG = preset("tiny")


def _md5(path):
    return hashlib.md5(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def tiny_split(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "train"
    dataset.generate(CFG, "train", 6, 0, out, workers=1, progress=False)
    return out


def test_same_seed_same_bytes_other_seed_differs(tiny_split, tmp_path):
    again = tmp_path / "again"
    dataset.generate(CFG, "train", 3, 0, again, workers=1, progress=False)
    for i in range(3):
        assert _md5(dataset.scene_path(again, i)) == _md5(dataset.scene_path(tiny_split, i))
    other = tmp_path / "other"
    dataset.generate(CFG, "train", 1, 1, other, workers=1, progress=False)
    assert _md5(dataset.scene_path(other, 0)) != _md5(dataset.scene_path(tiny_split, 0))


def test_scenes_from_the_instance_store_equal_scenes_built_from_scratch(tiny_split):
    from csnap_lib import render, shapes

    store = dataset.instance_store(CFG, "train", progress=False)
    assert store.exists()  # generate built it
    shapes.unload_instance_stores()
    shapes.make_shape.cache_clear()  # every shape below is built by its generator again
    try:
        fresh = dataset.make_scene(CFG, "train", 2, 0, render.get_renderer(CFG.render.width, CFG.render.height))
    finally:
        shapes.make_shape.cache_clear()
    saved = dataset.load_scene(dataset.scene_path(tiny_split, 2))
    assert sorted(fresh) == sorted(saved)
    for key, value in fresh.items():
        assert value.tobytes() == saved[key].tobytes(), key


def test_worker_processes_write_the_same_bytes(tiny_split, tmp_path):
    out = tmp_path / "pool"
    dataset.generate(CFG, "train", 4, 0, out, workers=2, progress=False)  # forked worker processes
    for i in range(4):
        assert _md5(dataset.scene_path(out, i)) == _md5(dataset.scene_path(tiny_split, i))


def test_manifest(tiny_split):
    m = json.loads((tiny_split / "manifest.json").read_text())
    assert m["preset"] == "tiny" and m["split"] == "train" and m["count"] == 6 and m["seed"] == 0
    assert np.allclose(m["K"], geometry.intrinsics(160, 120))
    assert "generator_version" in m and "parameters" in m
    assert m["split_parameters"] == dataset.split_parameters(CFG, "train", 0)
    assert m["split_parameters"]["distractor_instances"] == dataset.N_DISTRACTORS["train"] == 6


def test_a_folder_of_other_parameters_is_regenerated_a_matching_one_resumed(tmp_path, capsys):
    out = tmp_path / "stale"
    dataset.generate(CFG, "train", 2, 0, out, progress=False)
    manifest = out / "manifest.json"
    m = json.loads(manifest.read_text())

    def mtimes():
        return [dataset.scene_path(out, i).stat().st_mtime_ns for i in range(2)]

    def rerun(written, seed=0):
        before = mtimes()
        manifest.write_text(json.dumps(written))
        dataset.generate(CFG, "train", 2, seed, out, progress=False)
        return [a != b for a, b in zip(before, mtimes())], capsys.readouterr().out

    # a manifest written before split_parameters existed, with the same parameters: resumed, nothing rewritten
    legacy = {k: v for k, v in m.items() if k != "split_parameters"}
    assert rerun(legacy) == ([False, False], "")
    # another image size in such a manifest, another distractor pool, another seed: every scene regenerated
    rewritten, said = rerun({**legacy, "width": 320})
    assert rewritten == [True, True] and "(width 320 -> 160)" in said and "deleting them" in said
    other_pool = {**m, "split_parameters": {**m["split_parameters"], "distractor_instances": 200}}
    rewritten, said = rerun(other_pool)
    assert rewritten == [True, True] and "generated with other settings (distractor_instances 200 -> 6)" in said
    assert rerun(m, seed=5)[0] == [True, True]
    assert json.loads(manifest.read_text())["split_parameters"] == dataset.split_parameters(CFG, "train", 5)
    fresh = tmp_path / "fresh"
    dataset.generate(CFG, "train", 2, 5, fresh, progress=False)
    for i in range(2):  # regenerated = what a fresh run writes
        assert _md5(dataset.scene_path(out, i)) == _md5(dataset.scene_path(fresh, i))


def test_a_folder_that_is_not_the_splits_raises_and_keeps_its_files(tmp_path):
    out = tmp_path / "other"
    dataset.generate(CFG, "train", 1, 0, out, progress=False)
    manifest = out / "manifest.json"
    m = json.loads(manifest.read_text())
    scene = dataset.scene_path(out, 0)
    before = _md5(scene)
    with pytest.raises(ValueError, match="holds the 'train' split, not 'val'"):
        dataset.generate(CFG, "val", 1, 0, out, progress=False)
    for bad in ("{not json", "[1, 2]", json.dumps({**m, "split_parameters": 3})):
        manifest.write_text(bad)
        with pytest.raises(ValueError, match="cannot be read"):
            dataset.generate(CFG, "train", 1, 0, out, progress=False)
    manifest.unlink()  # scenes without a manifest (an interrupted run of an older version): resumed at their size
    dataset.generate(CFG, "train", 1, 0, out, progress=False)
    with pytest.raises(ValueError, match="holds scenes of size 160x120 and no manifest"):
        manifest.unlink()
        dataset.generate(preset("course"), "train", 1, 0, out, progress=False)
    assert scene.exists() and _md5(scene) == before


def test_generate_honours_the_config_it_is_given(tiny_split, tmp_path):
    single = CFG.replace(data={"min_objects": 1, "max_objects": 1, "p_distractor": 0.0})
    out = tmp_path / "single"
    m = dataset.generate(single, "train", 2, 0, out, progress=False)
    assert m["preset"] == "tiny" and m["split_parameters"] == dataset.split_parameters(single, "train", 0)
    assert m["split_parameters"]["max_objects"] == 1 and m["parameters"]["data"]["p_distractor"] == 0.0
    for i in range(2):
        assert len(dataset.load_scene(dataset.scene_path(out, i))["class_ids"]) == 1  # one object, no distractor
    assert _md5(dataset.scene_path(out, 0)) != _md5(dataset.scene_path(tiny_split, 0))
    with pytest.raises(TypeError, match=r"expected a Config, got str; for a preset name pass config.preset\('tiny'\)"):
        dataset.generate("tiny", "train", 1, 0, tmp_path / "by_name", progress=False)
    with pytest.raises(ValueError, match="split must be 'train', 'val' or 'test', got 'dev'"):
        dataset.generate(CFG, "dev", 1, 0, tmp_path / "dev", progress=False)


def test_ensure_split_generates_the_configs_scene_count_from_its_seed(tmp_data_root, monkeypatch):
    calls = []
    monkeypatch.setattr(dataset, "generate", lambda cfg, split, n, seed, out, **kw: calls.append((cfg, split, n, seed)))
    small = CFG.replace(data={"n_val": 5, "seed_val": 7})
    assert dataset.ensure_split(small, "val", progress=False) == tmp_data_root.resolve() / "tiny" / "val"
    assert calls == [(small, "val", 5, 7)]  # the copy itself, not the preset of its name


def test_resume_skips_finished_and_shards_union(tiny_split, tmp_path):
    out = tmp_path / "sharded"
    dataset.generate(CFG, "train", 6, 0, out, shard="1/2", progress=False)
    assert sorted(p.name for p in out.glob("scene_*.npz")) == ["scene_00000.npz", "scene_00002.npz", "scene_00004.npz"]
    dataset.generate(CFG, "train", 6, 0, out, shard="2/2", progress=False)
    for i in range(6):
        assert _md5(dataset.scene_path(out, i)) == _md5(dataset.scene_path(tiny_split, i))
    # a finished file is not rewritten on rerun
    before = dataset.scene_path(out, 0).stat().st_mtime_ns
    dataset.generate(CFG, "train", 6, 0, out, progress=False)
    assert dataset.scene_path(out, 0).stat().st_mtime_ns == before
    with pytest.raises(ValueError, match="K/N"):
        dataset.parse_shard("3/2")


def test_ground_truth_is_consistent_with_pixels(tiny_split):
    """Depth points inside each object's mask, taken to its canonical frame, fall inside its canonical box;
    the projected 3D box contains the mask."""
    checked = 0
    for scene in dataset.SceneDataset(tiny_split):
        K = scene["K"]
        for i, cid in enumerate(scene["class_ids"]):
            mask = scene["instance_mask"] == i + 1
            assert mask.sum() == scene["visible_pixels"][i] > 0
            T = geometry.sim3(scene["T_cam_obj"][i][:3, :3], scene["T_cam_obj"][i][:3, 3], scene["scales"][i])
            pts = geometry.depth_to_points(scene["depth"], K, mask=mask)
            local = geometry.transform_points(geometry.sim3_inverse(T), pts)
            half = scene["sizes"][i] / 2 + 2e-3  # 2 mm (unit-diagonal units) of slack
            assert np.all(np.abs(local) <= half), f"class {cid}: point outside its box"
            corners = geometry.transform_points(T, geometry.box_corners(scene["sizes"][i]))
            if np.all(corners[:, 2] > 0):
                uv = geometry.project(corners, K)
                v, u = np.nonzero(mask)
                assert u.min() >= uv[:, 0].min() - 1 and u.max() <= uv[:, 0].max() + 1
                assert v.min() >= uv[:, 1].min() - 1 and v.max() <= uv[:, 1].max() + 1
            assert np.isclose(np.linalg.norm(scene["sizes"][i]), 1.0, atol=1e-6)
            assert geometry.is_rotation(scene["T_cam_obj"][i][:3, :3])
            checked += 1
        assert np.any(scene["class_ids"] > 0)
        assert 0.3 < scene["depth"][scene["depth"] > 0].min() and scene["depth"].max() < 20
    assert checked >= 6


def test_test_split_uses_only_novel_instances():
    train, train_d = dataset.instance_seeds(CFG, "train")
    test, test_d = dataset.instance_seeds(CFG, "test")
    for cid in train:
        assert not set(train[cid]) & set(test[cid])
    assert not set(train_d) & set(test_d)


def test_loader_errors_on_corrupted_and_truncated_files(tiny_split, tmp_path):
    good = dataset.scene_path(tiny_split, 0).read_bytes()
    truncated = tmp_path / "scene_00000.npz"
    truncated.write_bytes(good[: len(good) // 2])
    with pytest.raises(dataset.SceneFileError, match="scene_00000.npz.*truncated or corrupted"):
        dataset.load_scene(truncated)
    corrupted = tmp_path / "scene_00001.npz"
    corrupted.write_bytes(good[:100] + bytes(200) + good[300:])
    with pytest.raises(dataset.SceneFileError, match="scene_00001.npz"):
        dataset.load_scene(corrupted)
    arrays = dataset.load_scene(dataset.scene_path(tiny_split, 0))
    arrays["scales"] = arrays["scales"][:-1]
    with pytest.raises(dataset.SceneFileError, match="scales"):
        dataset.check_arrays(arrays, "x")
    wrong_size = dataset.SceneDataset(tiny_split, expect_size=(240, 320))
    with pytest.raises(dataset.SceneFileError, match="image size"):
        wrong_size[0]


def test_depth_noise_corrupts_input_but_not_much(rng):
    depth = np.full((120, 160), 1.0, np.float32)
    depth[40:80, 50:110] = 0.7
    noisy = depth_noise.add_depth_noise(depth, rng)
    assert noisy.dtype == np.float32 and noisy.shape == depth.shape
    dropped = (noisy == 0) & (depth > 0)
    assert 0.005 < dropped.mean() < 0.3
    # holes concentrate on the depth edges of the box
    edge = np.zeros_like(depth, bool)
    edge[38:42, 48:112] = edge[78:82, 48:112] = True
    assert dropped[edge].mean() > 3 * dropped[~edge].mean()
    ok = noisy > 0
    assert np.abs(noisy[ok] - depth[ok]).mean() < 0.03  # centimetre-level correlated noise
    assert np.array_equal(depth_noise.add_depth_noise(depth, rng, strength=0), depth)
    with pytest.raises(ValueError):
        depth_noise.add_depth_noise(depth.astype(np.uint16), rng)


def test_noise_stages_end_where_add_depth_noise_ends():
    depth = np.full((120, 160), 1.0, np.float32)
    depth[40:80, 50:110] = 0.7
    stages = depth_noise.noise_stages(depth, np.random.default_rng(4))
    assert [name for name, _ in stages] == list(depth_noise.NOISE_STAGES)
    assert np.array_equal(stages[-1][1], depth_noise.add_depth_noise(depth, np.random.default_rng(4)))
    holes = [int((img == 0).sum()) for _, img in stages]
    assert holes[0] <= holes[1] < holes[2]  # the dropout stages only add holes
    kept = (stages[2][1] > 0) & (stages[3][1] > 0)
    assert not np.array_equal(stages[3][1][kept], stages[2][1][kept])  # the correlated noise moves depth values
    assert np.array_equal(stages[0][1][depth == 0], depth[depth == 0])


def test_sampled_cameras_look_at_the_table_from_the_stated_ranges():
    from csnap_lib import scenes

    rng = np.random.default_rng(0)
    for _ in range(50):
        T = scenes.sample_camera(rng)
        assert geometry.is_rotation(T[:3, :3], 1e-9)
        eye = geometry.sim3_inverse(T)[:3, 3]  # the camera centre in the world
        forward = T[2, :3]  # the optical axis (camera z) in world coordinates
        target = eye + forward * (eye[1] - 0.03) / -forward[1]  # where the axis meets y = 0.03 (about the target)
        assert np.hypot(target[0], target[2]) < 0.25  # it looks at the table centre
        elev = np.degrees(np.arcsin(-forward[1]))
        lo, hi = scenes.CAMERA_ELEVATION_DEG
        assert lo - 1e-6 <= elev <= hi + 1e-6
        assert scenes.CAMERA_DISTANCE_M[0] - 0.07 < np.linalg.norm(eye - target) < scenes.CAMERA_DISTANCE_M[1] + 0.07
