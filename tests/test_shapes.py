"""Tests of csnap_lib.shapes: determinism, canonical frame, symmetry, sampling, splits and the shape bank."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from csnap_lib import shapes
from csnap_lib.geometry import CLASS_NAMES, SYMMETRIC_CLASS_IDS, rot_y

ALL_IDS = (0,) + shapes.CATEGORY_IDS
SEEDS = (0, 1, 2, 7, 1003, 2011)


def _fresh(class_id, seed):
    """Build an instance without the lru_cache."""
    return shapes.build_shape(class_id, shapes.sample_params(class_id, seed), seed=seed)


def _chamfer(a, b):
    return cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()


# ------------------------------------------------------------------------------------------ determinism
@pytest.mark.parametrize("class_id", ALL_IDS)
def test_same_seed_same_bytes(class_id):
    a, b = _fresh(class_id, 5), _fresh(class_id, 5)
    assert a.params == b.params
    assert a.mesh.vertices.tobytes() == b.mesh.vertices.tobytes()
    assert a.mesh.faces.tobytes() == b.mesh.faces.tobytes()
    assert a.points.tobytes() == b.points.tobytes()
    assert a.size.tobytes() == b.size.tobytes()


@pytest.mark.parametrize("class_id", ALL_IDS)
def test_other_seed_differs(class_id):
    a, b = _fresh(class_id, 5), _fresh(class_id, 6)
    assert a.params != b.params
    assert a.points.tobytes() != b.points.tobytes()
    assert not np.allclose(a.size, b.size)


def test_params_depend_only_on_class_and_seed():
    later = shapes.sample_params(6, 3)
    for s in range(20):  # drawing other instances in between changes nothing
        shapes.sample_params(6, s)
        shapes.sample_params(1, s)
    assert shapes.sample_params(6, 3) == later
    assert set(shapes.sample_params(1, 3)) == set(shapes.PARAM_SPACES[1])


def test_make_shape_is_cached_and_read_only():
    a = shapes.make_shape(2, 11)
    assert shapes.make_shape(2, 11) is a
    assert shapes.make_distractor(4) is shapes.make_shape(0, 4)
    with pytest.raises(ValueError):
        a.points[0, 0] = 1.0  # write-protected: the cached instance is shared


# ---------------------------------------------------------------------------------- canonical frame
@pytest.mark.parametrize("class_id", ALL_IDS)
def test_canonical_normalisation(class_id):
    for seed in SEEDS:
        s = shapes.make_shape(class_id, seed)
        lo, hi = s.mesh.bounds
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)  # centred on its bounding box
        assert abs(np.linalg.norm(hi - lo) - 1.0) < 1e-12  # unit diagonal
        np.testing.assert_allclose(s.size, hi - lo, atol=1e-12)
        assert s.points.shape == (shapes.N_POINTS, 3) and s.points.dtype == np.float32
        assert np.all(np.abs(s.points) <= s.size / 2 + 1e-6)  # the sample lies inside the box
        parts = trimesh.util.concatenate(list(s.parts.values()))  # the parts are the mesh, same frame
        np.testing.assert_allclose(parts.bounds, s.mesh.bounds, atol=1e-12)
        assert s.shape_id == shapes.shape_id(class_id, seed) and s.class_id == class_id


@pytest.mark.parametrize("class_id", ALL_IDS)
def test_parts_closed_and_light(class_id):
    for seed in SEEDS:
        s = shapes.make_shape(class_id, seed)
        assert "body" in s.parts
        for name, m in s.parts.items():
            assert m.is_watertight, f"{CLASS_NAMES[class_id]} {seed}: part {name} is not watertight"
            assert m.volume > 0, f"{CLASS_NAMES[class_id]} {seed}: part {name} has inward normals"
        assert s.n_faces <= 2500  # scenes render 2-7 objects at 30 frames/s on a CPU


def test_category_aspect_ratios():
    for seed in range(25):
        h_w = {c: shapes.make_shape(c, seed).size[1] / shapes.make_shape(c, seed).size[0]
               for c in shapes.CATEGORY_IDS}
        assert h_w[1] > 2.0  # bottles are tall
        assert h_w[2] < 0.6  # bowls are wide and shallow
        assert 1.2 - 0.03 <= h_w[4] <= 2.0 + 0.03  # cans: height / diameter in [1.2, 2]
        assert 0.6 < h_w[6] < 1.3  # mugs about as tall as wide (handle included)
        laptop = shapes.make_shape(5, seed)
        assert 60 <= laptop.params["opening_deg"] <= 150
        assert laptop.size[1] < laptop.size[0]  # wider than tall


def test_mug_handle_on_plus_x():
    for seed in SEEDS:
        s = shapes.make_shape(6, seed)
        assert set(s.parts) == {"body", "handle"}
        h = s.parts["handle"].vertices
        body = s.parts["body"]
        assert h[:, 0].max() > body.bounds[1][0] + 0.02  # the handle sticks out on +x
        assert h[:, 0].mean() > 0 and abs(h[:, 2].mean()) < 1e-9  # ... in the plane z = 0
        assert abs(s.mesh.bounds[1][0] - h[:, 0].max()) < 1e-12  # it sets the +x extent


def test_camera_lens_points_to_plus_z_and_laptop_screen_faces_plus_z():
    for seed in SEEDS:
        cam = shapes.make_shape(3, seed)
        assert cam.parts["lens"].bounds[1][2] == pytest.approx(cam.mesh.bounds[1][2])  # lens is frontmost
        lap = shapes.make_shape(5, seed)
        screen = lap.parts["screen"]
        big = screen.face_normals[np.argmax(screen.area_faces)]
        front = big if big @ (screen.centroid - lap.parts["lid"].centroid) > 0 else -big
        assert front[2] > 0.3, f"laptop {seed}: the screen faces {front} (expected +z)"


# ------------------------------------------------------------------------------------------ symmetry
def _max_rotated_gap(s, angles_deg=(37, 90, 143, 211)):
    """Largest distance from the y-rotated sample to a dense sample of the original surface."""
    ref = cKDTree(shapes.sample_surface(s.mesh, 30000, np.random.default_rng(1)))
    return max(ref.query(s.points @ rot_y(np.radians(a)).T)[0].max() for a in angles_deg)


@pytest.mark.parametrize("class_id", SYMMETRIC_CLASS_IDS)
def test_symmetric_categories_invariant_under_y_rotation(class_id):
    for seed in (0, 3, 2001):
        assert _max_rotated_gap(shapes.make_shape(class_id, seed)) < 0.03


@pytest.mark.parametrize("class_id", (3, 5, 6))
def test_mugs_cameras_laptops_not_symmetric(class_id):
    for seed in (0, 3, 2001):
        assert _max_rotated_gap(shapes.make_shape(class_id, seed)) > 0.06


# ------------------------------------------------------------------------------------ intra-class variety
@pytest.mark.parametrize("class_id", shapes.CATEGORY_IDS)
def test_instances_differ_more_than_sampling_noise(class_id):
    S = [shapes.make_shape(class_id, s) for s in range(8)]
    noise = _chamfer(S[0].points, shapes.sample_surface(S[0].mesh, 2048, np.random.default_rng(9)))
    d = [_chamfer(S[i].points, S[j].points) for i in range(8) for j in range(i + 1, 8)]
    assert np.median(d) > 1.5 * noise


def test_styles_all_appear():
    for class_id in (1, 3, 4):
        seen = {shapes.sample_params(class_id, s)["style"] for s in range(60)}
        assert seen == set(shapes.PARAM_SPACES[class_id]["style"])
    assert {shapes.sample_params(0, s)["kind"] for s in range(60)} == set(shapes.DISTRACTOR_KINDS)


# ------------------------------------------------------------------------------------------ sampling
def test_sample_surface_area_weighted():
    # two triangles of area 0.5 and 1.5 (a 1x1 and a 1x3 right triangle)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 5], [1, 0, 5], [0, 3, 5]], float)
    m = trimesh.Trimesh(v, [[0, 1, 2], [3, 4, 5]], process=False)
    p = shapes.sample_surface(m, 40000, np.random.default_rng(0))
    frac_big = np.mean(p[:, 2] > 2.5)
    assert abs(frac_big - 0.75) < 0.01  # 5 sigma is 0.011
    small = p[p[:, 2] < 2.5]
    assert np.all(small[:, 0] + small[:, 1] <= 1 + 1e-6) and np.all(small[:, :2] >= -1e-6)  # inside
    assert abs(small[:, 0].mean() - 1 / 3) < 0.01 and abs(small[:, 1].mean() - 1 / 3) < 0.01  # centroid


def test_sample_surface_on_box_faces_and_deterministic():
    box = trimesh.creation.box(extents=(1.0, 2.0, 4.0))
    p = shapes.sample_surface(box, 30000, np.random.default_rng(3))
    on_face = np.isclose(np.abs(p), np.array([0.5, 1.0, 2.0]), atol=1e-5)
    assert np.all(on_face.any(axis=1))
    # area fractions of the +-x, +-y, +-z face pairs: 8 : 4 : 2 over 28
    np.testing.assert_allclose(on_face.mean(axis=0), np.array([16, 8, 4]) / 28, atol=0.015)
    q = shapes.sample_surface(box, 30000, np.random.default_rng(3))
    assert p.tobytes() == q.tobytes()
    with pytest.raises(ValueError):
        shapes.sample_surface(box, 0, np.random.default_rng(0))
    with pytest.raises(ValueError):
        shapes.sample_surface(box, 10, 3)


def test_revolve_profile_volume_matches_pappus():
    # an annular cup profile; Pappus: V = 2 pi * area * centroid radius; n facets scale it by
    # (n / 2pi) sin(2pi / n) (each circle becomes an inscribed n-gon)
    prof = np.array([[0, 0], [1.0, 0], [1.2, 2.0], [1.1, 2.0], [0.9, 0.2], [0, 0.2]])
    x, y = prof[:, 0], prof[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    area = 0.5 * cross.sum()
    cx = ((x + np.roll(x, -1)) * cross).sum() / (6 * area)
    for n in (12, 40):
        m = shapes.revolve_profile(prof, sections=n)
        assert m.is_watertight
        expected = 2 * np.pi * area * cx * n / (2 * np.pi) * np.sin(2 * np.pi / n)
        assert m.volume == pytest.approx(expected, rel=1e-9)
    assert shapes.revolve_profile(prof[::-1]).volume > 0  # clockwise input is reoriented


# ---------------------------------------------------------------------------------------- ids / splits
def test_shape_id_round_trip_and_splits():
    for c in ALL_IDS:
        for s in (0, 17, 999, 2042):
            assert shapes.parse_shape_id(shapes.shape_id(c, s)) == (c, s)
    assert shapes.shape_id(6, 3) == 60003
    tr, va, te = (set(shapes.split_seeds(k, 200).tolist()) for k in ("train", "val", "test"))
    assert not (tr & va or tr & te or va & te)
    assert min(tr) == 0 and max(tr) == 199 and min(va) == 1000 and min(te) == 2000
    assert shapes.split_seeds("test", 3).dtype == np.int64
    assert shapes.seed_split(1500) == "val"
    for bad in (lambda: shapes.split_seeds("dev", 3), lambda: shapes.split_seeds("train", 1001),
                lambda: shapes.shape_id(7, 0), lambda: shapes.shape_id(1, 10000),
                lambda: shapes.parse_shape_id(-1)):
        with pytest.raises(ValueError):
            bad()


def test_build_shape_validates_params():
    p = shapes.sample_params(1, 0)
    with pytest.raises(ValueError, match="missing"):
        shapes.build_shape(1, {k: v for k, v in p.items() if k != "neck_length"})
    with pytest.raises(ValueError, match="neck_length"):
        shapes.build_shape(1, {**p, "neck_length": 5.0})
    with pytest.raises(ValueError, match="style"):
        shapes.build_shape(1, {**p, "style": "amphora"})


def test_param_space_corners_build():
    """Every generator accepts the extremes of its sliders (the notebook explorer can reach them)."""
    for c in ALL_IDS:
        base = shapes.sample_params(c, 0)
        for k, rg in shapes.param_space(c).items():
            if isinstance(rg[0], str):
                continue
            for v in rg:
                s = shapes.build_shape(c, {**base, k: v})
                assert abs(np.linalg.norm(s.size) - 1) < 1e-9 and np.isfinite(s.points).all()


# ------------------------------------------------------------------------------------------ shape bank
def test_shape_bank_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CSNAP_DATA", str(tmp_path))
    bank = shapes.shape_bank("test", 2)
    assert len(bank) == 12
    assert bank.points.shape == (12, 2048, 3) and bank.points.dtype == np.float32
    assert bank.class_ids.tolist() == [c for c in shapes.CATEGORY_IDS for _ in range(2)]
    assert bank.shape_ids[0] == shapes.shape_id(1, 2000) and bank.sizes.shape == (12, 3)
    np.testing.assert_array_equal(bank.points[bank.index_of(60001 + 2000)], shapes.make_shape(6, 2001).points)
    path = shapes.shape_bank_path("test", 2)
    assert path.exists() and path.parent == tmp_path / "cache"
    assert f"v{shapes.GENERATOR_VERSION}" in path.name
    again = shapes.shape_bank("test", 2)
    assert again.points.tobytes() == bank.points.tobytes()
    assert not list(path.parent.glob("*.tmp"))  # the atomic write left no temporary file


def test_instance_store_gives_the_same_shapes_bit_for_bit(tmp_path, monkeypatch):
    monkeypatch.setenv("CSNAP_DATA", str(tmp_path))
    jobs = [(c, s) for c in ALL_IDS for s in (3, 1004)]
    path = shapes.instance_store_path("train", 2, 1)
    assert path.parent == tmp_path / "cache" and f"v{shapes.GENERATOR_VERSION}" in path.name
    shapes.build_instance_store(jobs, path, progress=False)
    assert not list(path.parent.glob("*.tmp"))
    shapes.unload_instance_stores()  # stores loaded by earlier tests in this process would also answer
    try:
        assert shapes.load_instance_store(path) == len(jobs)
        for c, s in jobs:
            built, stored = _fresh(c, s), shapes._from_store(c, s)
            assert stored is not None and list(stored.parts) == list(built.parts)
            for name, part in built.parts.items():
                assert stored.parts[name].vertices.tobytes() == part.vertices.tobytes()
                assert stored.parts[name].faces.tobytes() == part.faces.tobytes()
                assert stored.parts[name].face_normals.tobytes() == part.face_normals.tobytes()
            assert stored.mesh.vertices.tobytes() == built.mesh.vertices.tobytes()
            assert stored.mesh.faces.tobytes() == built.mesh.faces.tobytes()
            assert stored.points.tobytes() == built.points.tobytes() and not stored.points.flags.writeable
            assert stored.size.tobytes() == built.size.tobytes() and stored.params == built.params
        assert shapes._from_store(1, 5) is None  # not in the store: built as usual by make_shape
    finally:
        shapes.unload_instance_stores()
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["generator_version"] = np.int64(shapes.GENERATOR_VERSION + 1)
    stale = tmp_path / "stale.npz"
    np.savez(stale, **arrays)
    with pytest.raises(ValueError, match="generator version"):
        shapes.load_instance_store(stale)
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="unreadable"):
        shapes.load_instance_store(tmp_path / "broken.npz")


# ------------------------------------------------------------------------------- figures (viz.shapes3d)
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # meshcat imports a deprecated zmq module
def test_plot_frame_is_a_rotation_and_meshcat_page_is_self_contained():
    import base64
    import re

    import umsgpack

    from csnap_lib.viz import shapes3d

    R = shapes3d.to_plot(np.eye(3))  # rows: images of x, y, z
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(shapes3d.to_plot([[0, 1, 0]]), [[0, 0, 1]])  # canonical y up -> matplotlib z up
    objs = [shapes.make_shape(6, 0), shapes.make_shape(5, 0)]
    html = shapes3d.meshcat_html(objs)
    blobs = re.findall(r"base64,([A-Za-z0-9+/=]+)\"", html)
    cmds = [umsgpack.unpackb(base64.b64decode(b)) for b in blobs]
    paths = {c["path"] for c in cmds if c["type"] == "set_object"}
    assert {"/meshcat/objects/00_mug/handle", "/meshcat/objects/01_laptop/screen"} <= paths
    assert all(u.startswith("http://www.w3.org/") for u in re.findall(r"https?://[^\s\"'<>]+", html))
    mug = next(c for c in cmds if c["path"] == "/meshcat/objects/00_mug/body")
    n_vert = mug["object"]["geometries"][0]["data"]["attributes"]["position"]["array"].data
    assert len(n_vert) == 4 * 3 * len(objs[0].parts["body"].vertices)  # float32 xyz of every vertex
