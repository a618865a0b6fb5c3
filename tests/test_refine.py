"""Tests of csnap_lib.refine (CenterSnap-R ICP) on synthetic depth images made without the renderer.

The scenes are ray cast exactly in numpy at 160x120: boxes on a table plane seen from above at 35 degrees.
"""

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from csnap_lib import geometry as G
from csnap_lib import refine
from csnap_lib.refine import depth as refine_depth
from csnap_lib.refine import icp as refine_icp
from csnap_lib.refine import yaw as refine_yaw

W, H = 160, 120
K = G.intrinsics(W, H)
EXTENTS = np.array([0.6, 0.5, 0.4]) / np.linalg.norm([0.6, 0.5, 0.4])  # canonical box, unit diagonal
S = 0.2  # metric diagonal (m)
AZIMUTH = np.radians(20.0)


def camera() -> np.ndarray:
    el = np.radians(35.0)
    eye = 0.6 * np.array([np.cos(el) * np.sin(AZIMUTH), np.sin(el), np.cos(el) * np.cos(AZIMUTH)])
    return G.look_at(eye, [0.0, 0.04, 0.0])  # T_cam_world, world y up, table top at y = 0


def box_on_table(T_cw, position, yaw):
    """(R, t) in the camera of the box standing on the table at world ``position`` (x, 0, z)."""
    T = T_cw @ G.make_pose(G.rot_y(yaw), np.asarray(position, float) + [0.0, S * EXTENTS[1] / 2, 0.0])
    return T[:3, :3], T[:3, 3]


def pixel_rays() -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W].astype(float)
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)


def raycast(T_cw, boxes, table=True) -> np.ndarray:
    """Exact depth (H, W) float32 of boxes [(R, t)] (extents S * EXTENTS) or [(R, t, half extents)] and the
    table plane y = 0."""
    rays = pixel_rays()  # (HW, 3), z = 1 so the ray parameter is the depth
    depth = np.full(len(rays), np.inf)
    if table:
        n, p = T_cw[:3, :3] @ [0.0, 1.0, 0.0], T_cw[:3, 3]
        den = rays @ n
        lam = (n @ p) / np.where(np.abs(den) < 1e-12, 1e-12, den)
        depth = np.where(lam > 0, lam, np.inf)
    for box in boxes:  # slab test in the box frame
        R, t = box[:2]
        half = box[2] if len(box) > 2 else S * EXTENTS / 2
        o, dirs = -R.T @ t, rays @ R
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - o) / dirs, (half - o) / dirs
        t_in = np.nanmax(np.minimum(t1, t2), axis=1)
        t_out = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (t_out >= t_in) & (t_in > 0) & (t_in < depth)
        depth = np.where(hit, t_in, depth)
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(H, W).astype(np.float32)


def box_surface(n, rng) -> np.ndarray:
    """n points uniformly on the canonical box surface (the 'reconstructed' cloud)."""
    half = EXTENTS / 2
    areas = np.array([EXTENTS[1] * EXTENTS[2], EXTENTS[0] * EXTENTS[2], EXTENTS[0] * EXTENTS[1]])
    face = rng.choice(3, size=n, p=areas / areas.sum())
    pts = rng.uniform(-half, half, size=(n, 3))
    pts[np.arange(n), face] = rng.choice([-1.0, 1.0], size=n) * half[face]
    return pts


def perturb(R, t, rng, deg=5.0, cm=1.5):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    dt = rng.normal(size=3)
    dt *= cm / 100 / np.linalg.norm(dt)
    return refine._exp_so3(np.radians(deg) * axis) @ R, t + dt


def errors(R, t, R_gt, t_gt):
    return G.rotation_error_deg(R, R_gt), 1000.0 * float(np.linalg.norm(t - t_gt))  # degrees, mm


@pytest.fixture(scope="module")
def scene():
    T_cw = camera()
    R, t = box_on_table(T_cw, [0.0, 0.0, 0.0], yaw=1.13)
    depth = raycast(T_cw, [(R, t)])
    P = box_surface(1024, np.random.default_rng(0))
    return T_cw, R, t, depth, P


# ------------------------------------------------------------------------------------------ normals
def test_estimate_normals_of_a_tilted_plane():
    n_true = np.array([0.3, -0.4, -1.0])
    n_true /= np.linalg.norm(n_true)  # faces the camera (n . p < 0)
    p0 = np.array([0.0, 0.0, 1.0])
    rays = pixel_rays()
    depth = ((n_true @ p0) / (rays @ n_true)).reshape(H, W).astype(np.float32)
    depth[50, 70] = 0.0  # a hole
    nrm = refine.estimate_normals(depth, K)
    assert nrm.shape == (H, W, 3)
    inner = nrm[1:-1, 1:-1].reshape(-1, 3)
    defined = np.linalg.norm(inner, axis=1) > 0
    assert np.allclose(inner[defined], n_true, atol=1e-4)
    # undefined on the border, at the hole and next to it
    assert np.all(nrm[0] == 0) and np.all(nrm[:, -1] == 0)
    assert np.all(nrm[50, 70] == 0) and np.all(nrm[50, 71] == 0) and np.all(nrm[49, 70] == 0)
    assert np.linalg.norm(nrm[60, 100]) == pytest.approx(1.0)


def test_estimate_normals_zero_at_silhouettes(scene):
    T_cw, R, t, depth, _ = scene
    box_only = raycast(T_cw, [(R, t)], table=False)
    nrm = refine.estimate_normals(box_only, K)
    edge = (box_only > 0) & ~((np.roll(box_only, 1, 1) > 0) & (np.roll(box_only, -1, 1) > 0))
    assert np.all(np.linalg.norm(nrm[edge], axis=-1) == 0)
    facing = np.einsum("hwc,hwc->hw", nrm, refine._backproject_image(box_only.astype(float), K))
    assert np.all(facing <= 1e-12)  # every normal points towards the camera


# ---------------------------------------------------------------------------------------- refine_pose
def test_recovers_a_small_perturbation(scene):
    _, R, t, depth, P = scene
    rng = np.random.default_rng(1)
    for _ in range(3):
        R0, t0 = perturb(R, t, rng)
        assert errors(R0, t0, R, t) == pytest.approx((5.0, 15.0))
        res = refine.refine_pose(P, R0, t0, S, depth, K, max_rotation_deg=None)  # plain ICP, no cap
        rot, trans = errors(res.R, res.t, R, t)
        assert rot < 1.0 and trans < 3.0, (rot, trans)
        assert res.accepted and res.rmse_after < 0.5 * res.rmse_before and res.n_inliers > 100
        assert G.is_rotation(res.R)


def test_rotation_limit_caps_the_turn(scene):
    _, R, t, depth, P = scene
    R0, t0 = perturb(R, t, np.random.default_rng(1))  # 5 degrees off
    free = refine.refine_pose(P, R0, t0, S, depth, K, max_rotation_deg=None)
    capped = refine.refine_pose(P, R0, t0, S, depth, K, max_rotation_deg=1.0)
    assert G.rotation_error_deg(free.R, R0) > 3.0  # unconstrained, ICP turns back most of the 5 degrees
    assert G.rotation_error_deg(capped.R, R0) <= 1.0 + 1e-6 and G.is_rotation(capped.R)
    assert errors(capped.R, capped.t, R, t)[0] > errors(free.R, free.t, R, t)[0]
    with pytest.raises(ValueError, match="max_rotation_deg"):
        refine.refine_pose(P, R0, t0, S, depth, K, max_rotation_deg=-1.0)


def test_a_correct_pose_stays_correct(scene):
    _, R, t, depth, P = scene
    res = refine.refine_pose(P, R, t, S, depth, K)
    rot, trans = errors(res.R, res.t, R, t)
    assert rot < 0.3 and trans < 1.0, (rot, trans)


def test_survives_20_percent_outliers(scene):
    _, R, t, depth, P = scene
    rng = np.random.default_rng(2)
    v0, v1, u0, u1 = refine._box_pixel_rect(R, t, *refine._box_of(P, S, 1.3), K, depth.shape)
    noisy = depth.copy()
    region = noisy[v0:v1, u0:u1]  # a view
    hit = rng.random(region.shape) < 0.2
    region[hit] += rng.uniform(-0.05, 0.05, size=int(hit.sum())).astype(np.float32)  # spikes of up to 5 cm
    for _ in range(2):
        R0, t0 = perturb(R, t, rng)
        res = refine.refine_pose(P, R0, t0, S, noisy, K, max_rotation_deg=None)
        rot, trans = errors(res.R, res.t, R, t)
        assert rot < 1.5 and trans < 3.0, (rot, trans)


def test_occlusion_by_a_neighbour_in_front():
    T_cw = camera()
    R, t = box_on_table(T_cw, [0.0, 0.0, 0.0], yaw=1.13)
    forward = np.array([np.sin(AZIMUTH), 0.0, np.cos(AZIMUTH)])
    sideways = np.array([np.cos(AZIMUTH), 0.0, -np.sin(AZIMUTH)])
    Rb, tb = box_on_table(T_cw, 0.16 * forward + 0.05 * sideways, yaw=0.4)  # hides about half of the box
    depth = raycast(T_cw, [(R, t), (Rb, tb)])
    alone = raycast(T_cw, [(R, t)])
    assert np.sum(depth < alone - 0.01) > 300  # the neighbour really covers the box
    P = box_surface(1024, np.random.default_rng(3))
    rng = np.random.default_rng(4)
    for _ in range(3):
        R0, t0 = perturb(R, t, rng)
        res = refine.refine_pose(P, R0, t0, S, depth, K, max_rotation_deg=None)
        rot, trans = errors(res.R, res.t, R, t)
        assert rot < 1.5 and trans < 3.0, (rot, trans)


def test_never_worse_and_history(scene):
    _, R, t, depth, P = scene
    rng = np.random.default_rng(5)
    R0, t0 = perturb(R, t, rng, deg=40.0, cm=6.0)  # far outside the basin of convergence
    history = []
    res = refine.refine_pose(P, R0, t0, S, depth, K, history=history)
    assert len(history) >= 2 and np.array_equal(history[0]["R"], R0)
    returned = [h["cost"] for h in history if np.array_equal(h["R"], res.R) and np.array_equal(h["t"], res.t)]
    assert returned, "the returned pose is one of the poses tried"
    if res.accepted:
        assert returned[0] < history[0]["cost"]
    else:
        assert np.array_equal(res.R, R0) and np.array_equal(res.t, t0)
    # whatever happened, the result does not explain the depth worse than the start
    assert returned[0] <= history[0]["cost"]


def test_no_observation_returns_the_input(scene):
    _, R, t, _, P = scene
    empty = np.zeros((H, W), np.float32)
    res = refine.refine_pose(P, R, t, S, empty, K)
    assert not res.accepted and res.n_inliers == 0 and np.isnan(res.rmse_after)
    assert np.array_equal(res.R, R) and np.array_equal(res.t, t)
    # everything masked out: the same
    _, _, _, depth, _ = scene
    res = refine.refine_pose(P, R, t, S, depth, K, exclude_mask=np.ones((H, W), bool))
    assert not res.accepted and np.array_equal(res.t, t)
    # zero iterations never move
    R0, t0 = perturb(R, t, np.random.default_rng(6))
    res = refine.refine_pose(P, R0, t0, S, depth, K, iterations=0)
    assert np.array_equal(res.R, R0) and not res.accepted


def test_input_validation(scene):
    _, R, t, depth, P = scene
    with pytest.raises(ValueError, match="rotation"):
        refine.refine_pose(P, 1.1 * R, t, S, depth, K)
    with pytest.raises(ValueError, match="metres"):
        refine.refine_pose(P, R, t, S, (depth * 1000).astype(np.uint16), K)
    with pytest.raises(ValueError, match="millimetres"):
        refine.refine_pose(P, R, t, S, depth * 1000, K)
    with pytest.raises(ValueError, match="points_canon"):
        refine.refine_pose(P[:, :2], R, t, S, depth, K)
    with pytest.raises(ValueError, match="scale"):
        refine.refine_pose(P, R, t, -1.0, depth, K)
    with pytest.raises(ValueError, match="exclude_mask"):
        refine.refine_pose(P, R, t, S, depth, K, exclude_mask=np.ones((2, 2), bool))
    with pytest.raises(ValueError, match="lacks"):
        refine.refine_detections([{"R": R, "t": t}], depth, K)


# ------------------------------------------------------------------------------------- many objects
@dataclasses.dataclass
class Det:
    R: np.ndarray
    t: np.ndarray
    s: float
    points_canon: np.ndarray
    class_id: int = 1


def two_boxes():
    """Two boxes side by side on the table: their true poses, the depth and a box cloud (P, 3)."""
    T_cw = camera()
    truth = [box_on_table(T_cw, [-0.09, 0.0, 0.0], 1.13), box_on_table(T_cw, [0.09, 0.0, 0.0], 0.75)]
    return truth, raycast(T_cw, truth), box_surface(1024, np.random.default_rng(7))


def test_refine_detections_two_boxes():
    truth, depth, P = two_boxes()
    rng = np.random.default_rng(8)
    starts = [perturb(R, t, rng) for R, t in truth]
    raw = 1.02 * starts[0][0]  # a raw, slightly non-orthonormal network rotation is projected first
    dets = [{"R": raw, "t": starts[0][1], "s": S, "points_canon": P, "class_id": 3},
            Det(starts[1][0], starts[1][1], S, P)]
    # plain ICP: a box turned half round is the same box, which a yaw search may pick
    out, results = refine.refine_detections(dets, depth, K, return_results=True, max_rotation_deg=None,
                                            yaw_search_classes=())
    assert isinstance(out[0], dict) and isinstance(out[1], Det) and len(results) == 2
    assert out[0]["class_id"] == 3 and out[0]["refine"] is results[0]
    assert np.array_equal(dets[0]["R"], raw) and np.array_equal(dets[1].t, starts[1][1])  # inputs untouched
    assert G.is_rotation(out[0]["R"]) and G.is_rotation(out[1].R)
    for (Ro, to), (R, t) in zip([(out[0]["R"], out[0]["t"]), (out[1].R, out[1].t)], truth, strict=True):
        rot, trans = errors(Ro, to, R, t)
        assert rot < 1.0 and trans < 3.0, (rot, trans)


def test_refine_detections_in_threads_equals_one_thread():
    truth, depth, P = two_boxes()
    rng = np.random.default_rng(9)
    dets = [Det(*perturb(R, t, rng), S, P, class_id=c) for (R, t), c in zip(truth, (3, 1), strict=True)]
    one = refine.refine_detections(dets, depth, K, threads=1)  # a camera (yaw search) and a bottle (ICP)
    two = refine.refine_detections(dets, depth, K, threads=2)
    for a, b in zip(one, two, strict=True):
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)
    with pytest.raises(ValueError, match="threads must be at least 1"):
        refine.refine_detections(dets, depth, K, threads=0)


def test_refine_detections_uses_one_thread_by_default(monkeypatch):
    truth, depth, P = two_boxes()
    dets = [Det(R, t, S, P, class_id=1) for R, t in truth]

    def no_pool(*args, **kwargs):
        raise AssertionError("a thread pool was started")

    monkeypatch.setattr(refine, "ThreadPoolExecutor", no_pool)
    assert len(refine.refine_detections(dets, depth, K)) == 2
    with pytest.raises(AssertionError, match="thread pool"):
        refine.refine_detections(dets, depth, K, threads=2)


# -------------------------------------------------------------------------------------------- yaw search
# a "camera": the box with a lens (a smaller box) on its +z face; the canonical origin is the body's centre
LENS_HALF = S * np.array([0.12, 0.12, 0.08])
LENS_CENTRE = np.array([0.0, 0.0, EXTENTS[2] / 2 + 0.08])  # canonical units (x S in metres)


def camera_cloud(n, rng) -> np.ndarray:
    body = box_surface(n, rng)
    lens = rng.uniform(-LENS_HALF / S, LENS_HALF / S, size=(n // 4, 3))
    face = rng.choice([0, 1], size=len(lens))  # the lens's four sides and its front face
    side = rng.choice([-1.0, 1.0], size=len(lens))
    lens[np.arange(len(lens)), face] = side * (LENS_HALF / S)[face]
    front = rng.random(len(lens)) < 0.3
    lens[front, 2] = (LENS_HALF / S)[2]
    return np.concatenate([body, lens + LENS_CENTRE])


def camera_scene(yaw):
    T_cw = camera()
    R, t = box_on_table(T_cw, [0.0, 0.0, 0.0], yaw)
    depth = raycast(T_cw, [(R, t), (R, t + R @ (S * LENS_CENTRE), LENS_HALF)])
    return R, t, depth


@pytest.mark.parametrize("turn_deg", [180.0, 90.0, -90.0])
def test_yaw_search_turns_an_asymmetric_object_round(turn_deg):
    # the lens faces the viewer (azimuth 20 deg); the start faces it away by turn_deg about the up axis
    R, t, depth = camera_scene(yaw=0.4)
    P = camera_cloud(1200, np.random.default_rng(3))
    R0 = R @ G.rot_y(np.radians(turn_deg))
    plain = refine.refine_pose(P, R0, t, S, depth, K)
    assert errors(plain.R, plain.t, R, t)[0] > 80.0  # ICP alone cannot turn it round
    res = refine.yaw_search(P, R0, t, S, depth, K)
    rot, trans = errors(res.R, res.t, R, t)
    assert rot < 3.0 and trans < 5.0, (rot, trans, res.yaw_turn_deg)
    assert res.accepted and abs(abs(res.yaw_turn_deg - 360.0 * (res.yaw_turn_deg > 180)) - abs(turn_deg)) < 1e-6


def test_yaw_search_keeps_a_right_pose_and_refine_detections_uses_it_by_class():
    R, t, depth = camera_scene(yaw=0.4)
    P = camera_cloud(1200, np.random.default_rng(4))
    rng = np.random.default_rng(5)
    R0, t0 = perturb(R, t, rng, deg=1.5, cm=0.8)
    res = refine.yaw_search(P, R0, t0, S, depth, K)
    assert res.yaw_turn_deg == 0.0 and errors(res.R, res.t, R, t)[0] < 3.0
    flipped = R @ G.rot_y(np.pi)
    dets = [Det(flipped, t, S, P, class_id=3), Det(flipped, t, S, P, class_id=1)]
    for det, turned in zip(refine.refine_detections(dets, depth, K, exclude_others=False), (True, False), strict=True):
        assert (errors(det.R, det.t, R, t)[0] < 3.0) == turned  # camera (3) searched, bottle (1) not
    with pytest.raises(ValueError, match="n_hypotheses"):
        refine.yaw_search(P, R0, t0, S, depth, K, n_hypotheses=0)


def test_yaw_search_turns_at_the_refined_translation_for_laptops_only(monkeypatch):
    R, t, depth = camera_scene(yaw=0.4)
    P = camera_cloud(1200, np.random.default_rng(4))
    R0, t0 = perturb(R, t, np.random.default_rng(5), deg=1.5, cm=0.8)
    res = refine.yaw_search(P, R0, t0, S, depth, K, turn_from="refined")
    assert res.yaw_turn_deg == 0.0 and errors(res.R, res.t, R, t)[0] < 3.0  # a right pose stays
    with pytest.raises(ValueError, match="turn_from"):
        refine.yaw_search(P, R0, t0, S, depth, K, turn_from="observed")
    starts = {}  # a detection's scale -> the turn_from its yaw search got

    def recording(*args, turn_from="predicted", **kwargs):
        starts[round(float(args[3]), 6)] = turn_from  # the scale tells the detections apart
        return real(*args, turn_from=turn_from, **kwargs)
    real = refine.yaw_search
    monkeypatch.setattr(refine, "yaw_search", recording)
    laptop, mug, camera_id = (G.CLASS_NAMES.index(n) for n in ("laptop", "mug", "camera"))
    assert refine.TURN_FROM_REFINED_CLASS_IDS == (laptop,)
    dets = [Det(R0, t0, S + 0.001 * k, P, class_id=c) for k, c in enumerate((camera_id, laptop, mug, 1))]
    refine.refine_detections(dets, depth, K, exclude_others=False, threads=1)
    assert starts == {round(S, 6): "predicted", round(S + 0.001, 6): "refined", round(S + 0.002, 6): "predicted"}
    starts.clear()
    refine.refine_detections(dets, depth, K, exclude_others=False, threads=1, turn_from_refined_classes=())
    assert set(starts.values()) == {"predicted"} and len(starts) == 3  # the bottle (1) gets plain ICP


# -------------------------------------------------------------------------------------------- shape fit
class BoxDecoder:
    """A differentiable stand-in for the shape decoder: code (B, 3) = log of the box extents over EXTENTS."""

    def __init__(self, n=1024):
        import torch

        self.unit = torch.from_numpy((box_surface(n, np.random.default_rng(11)) / EXTENTS).astype(np.float32))

    def __call__(self, z):
        import torch

        return self.unit[None] * torch.from_numpy(EXTENTS.astype(np.float32)) * torch.exp(z[:, None, :3])


def fitted_extents(res) -> np.ndarray:
    return np.asarray(res.points_canon).max(axis=0) - np.asarray(res.points_canon).min(axis=0)


def test_fit_shape_recovers_the_box_it_sees(scene):
    T_cw, R, t, depth, _ = scene
    wrong = np.log([1.2, 0.85, 1.15]).astype(np.float32)
    # a box 15 % too small needs a crop wider than the default 1.1 times the box to see the whole object
    res = refine.fit_shape(BoxDecoder(), wrong, R, t, S, depth, K, iterations=80, fit_scale=False, reg=0.0,
                           margin=1.3, unit_diagonal=False)
    assert res.accepted and res.cost_after < 0.5 * res.cost_before and res.n_observed >= 30
    before = np.abs(np.exp(wrong) - 1).max()
    after = np.abs(fitted_extents(res) / EXTENTS - 1).max()
    assert before > 0.14 and after < 0.05, (before, after, fitted_extents(res) / EXTENTS)
    assert res.s == S  # the scale was not fitted
    assert res.observed.shape == (res.n_observed, 3) and np.abs(res.observed).max() < 0.6  # canonical units


def test_fit_shape_fits_the_scale(scene):
    T_cw, R, t, depth, _ = scene
    res = refine.fit_shape(BoxDecoder(), np.zeros(3, np.float32), R, t, 0.85 * S, depth, K, iterations=80,
                           reg=10.0, margin=1.3)  # the code held near the (right) shape: the scale has to move
    assert res.accepted and abs(res.s / S - 1) < 0.04, res.s / S
    capped = refine.fit_shape(BoxDecoder(), np.zeros(3, np.float32), R, t, 0.9 * S, depth, K, iterations=80,
                              reg=10.0, max_scale_change=0.05, margin=1.2, unit_diagonal=False)
    assert capped.accepted and abs(capped.s / (0.9 * S * 1.05) - 1) < 1e-5, capped.s / S  # grows up to the cap


def test_fit_shape_without_an_observation_keeps_the_input(scene):
    T_cw, R, t, depth, _ = scene
    code = np.log([1.2, 0.85, 1.15]).astype(np.float32)
    res = refine.fit_shape(BoxDecoder(), code, R, t, S, np.zeros_like(depth), K)
    assert not res.accepted and res.n_observed == 0 and res.s == S and np.array_equal(res.code, code)
    np.testing.assert_allclose(fitted_extents(res), np.exp(code) * EXTENTS, rtol=1e-5)
    masked = refine.fit_shape(BoxDecoder(), code, R, t, S, depth, K, exclude_mask=np.ones(depth.shape, bool))
    assert not masked.accepted and masked.n_observed == 0


def test_fit_shape_input_validation(scene):
    T_cw, R, t, depth, _ = scene
    dec, z = BoxDecoder(), np.zeros(3, np.float32)
    for bad in ({"iterations": -1}, {"lr": 0.0}, {"trunc": 0.0}, {"max_scale_change": 1.0}, {"reg": -1.0}):
        with pytest.raises(ValueError, match="fit_shape"):
            refine.fit_shape(dec, z, R, t, S, depth, K, **bad)
    with pytest.raises(ValueError, match="rotation"):
        refine.fit_shape(dec, z, 2 * R, t, S, depth, K)
    with pytest.raises(ValueError, match="s > 0"):
        refine.fit_shape(dec, z, R, t, -1.0, depth, K)
    with pytest.raises(ValueError, match="finite"):
        refine.fit_shape(dec, np.array([np.nan, 0, 0]), R, t, S, depth, K)
    with pytest.raises(ValueError, match="callable"):
        refine.fit_shape(3, z, R, t, S, depth, K)


@dataclasses.dataclass
class CodedDet:
    R: np.ndarray
    t: np.ndarray
    s: float
    code: np.ndarray
    points_canon: np.ndarray
    size: np.ndarray
    points_cam: np.ndarray
    box_cam: np.ndarray
    class_id: int = 1
    extras: dict = dataclasses.field(default_factory=dict)


def test_refine_detections_fits_shapes_with_a_real_decoder_untouched(scene):
    import torch

    from csnap_lib.models.autoencoder import PointCloudAE

    T_cw, R, t, depth, _ = scene
    dec = BoxDecoder()
    code = np.log([1.06, 0.95, 1.05]).astype(np.float32)
    P = dec(torch.from_numpy(code)[None])[0].numpy()
    size = 2 * np.abs(P).max(axis=0)
    det = CodedDet(R, t, S, code, P, size, G.canonical_to_camera(P, R, t, S), G.canonical_to_camera(G.box_corners(size), R, t, S))
    as_dict = {"R": R, "t": t, "s": S, "points_canon": P, "code": code, "class_id": 1, "size": size,
               "points_cam": det.points_cam}
    out = refine.refine_detections([det, as_dict], depth, K, exclude_others=False, shape_decoder=dec,
                                   shape_kwargs={"iterations": 80, "fit_scale": False, "reg": 0.0, "unit_diagonal": False})
    fit = out[0].extras["shape_fit"]
    assert fit.accepted and out[1]["shape_fit"].accepted and det.extras == {}  # the input is untouched
    assert np.array_equal(out[0].code, fit.code) and np.array_equal(out[0].points_canon, fit.points_canon)
    # (how close the fitted box comes is the test above: here the ICP first shifts the pose to suit the wrong box)
    assert fit.cost_after < fit.cost_before and fit.s == S
    np.testing.assert_allclose(out[0].size, 2 * np.abs(fit.points_canon).max(axis=0), rtol=1e-6)
    np.testing.assert_allclose(out[0].points_cam, G.canonical_to_camera(out[0].points_canon, out[0].R, out[0].t, out[0].s),
                               atol=1e-5)
    np.testing.assert_allclose(out[0].box_cam, G.canonical_to_camera(G.box_corners(out[0].size), out[0].R, out[0].t,
                                                                     out[0].s), atol=1e-9)
    d = out[1]  # a dict's derived fields follow too
    np.testing.assert_allclose(d["size"], 2 * np.abs(d["points_canon"]).max(axis=0), rtol=1e-6)
    np.testing.assert_allclose(d["points_cam"], G.canonical_to_camera(d["points_canon"], d["R"], d["t"], d["s"]), atol=1e-5)
    # an auto-encoder is used through its decode, and its parameters get no gradient
    ae = PointCloudAE(latent_dim=8, n_out_points=256).eval()
    res = refine.fit_shape(ae, np.zeros(8, np.float32), R, t, S, depth, K, iterations=3, min_points=1)
    assert res.code.shape == (8,) and res.points_canon.shape == (256, 3)
    assert all(p.grad is None for p in ae.parameters())
    with pytest.raises(ValueError, match="code"):
        refine.refine_detections([{"R": R, "t": t, "s": S, "points_canon": P}], depth, K, shape_decoder=dec)


def test_fit_shapes_in_one_batch_equal_one_at_a_time():
    T_cw = camera()
    truth = [box_on_table(T_cw, [-0.09, 0.0, 0.0], 1.13), box_on_table(T_cw, [0.09, 0.0, 0.0], 0.75)]
    depth = raycast(T_cw, truth)
    codes = np.log([[1.1, 0.9, 1.1], [0.92, 1.05, 1.08], [1.0, 1.0, 1.0]]).astype(np.float32)
    poses = [(truth[0][0], truth[0][1], S), (truth[1][0], truth[1][1], 0.95 * S), (truth[0][0], truth[0][1] + 5.0, S)]
    batch = refine.fit_shapes(BoxDecoder(), codes, poses, depth, K, iterations=20)
    one = [refine.fit_shape(BoxDecoder(), c, *p, depth, K, iterations=20) for c, p in zip(codes, poses, strict=True)]
    assert [r.accepted for r in batch] == [r.accepted for r in one] == [True, True, False]  # the third sees nothing
    for a, b in zip(batch, one, strict=True):
        np.testing.assert_allclose(a.code, b.code, atol=1e-5)
        assert a.s == pytest.approx(b.s, rel=1e-5) and a.n_observed == b.n_observed
    assert refine.fit_shapes(BoxDecoder(), np.zeros((0, 3), np.float32), [], depth, K) == []
    assert refine.fit_shapes(BoxDecoder(), [], [], depth, K) == []
    with pytest.raises(ValueError, match="as many poses"):
        refine.fit_shapes(BoxDecoder(), codes, poses[:2], depth, K)


def _data_cost_by_autograd(b, points, rr):
    """The shape fit's data cost (J,) written plainly in torch, for autograd: the truncated observed-to-model
    term plus the free-space term (fit_shape's docstring)."""
    import torch

    X = points * torch.exp(rr)[:, None, None]
    with torch.no_grad():
        nearest = torch.cdist(b.q, X).argmin(dim=2)  # (J, n) the nearest decoded point of each observed one
    near = (b.q - torch.gather(X, 1, nearest[..., None].expand(-1, -1, 3))).norm(dim=2)
    cost = (torch.clamp(near, max=b.trunc) ** 2 * b.mask).sum(dim=1) / b.count / b.trunc ** 2
    Xc = torch.einsum("jpk,jlk->jpl", X * b.st[:, None, None], b.Rt) + b.tt[:, None, :]
    zc = Xc[..., 2].clamp_min(1e-4)
    h, w = b.dep.shape
    u = torch.round(b.fx * Xc[..., 0] / zc + b.cx).long()
    v = torch.round(b.fy * Xc[..., 1] / zc + b.cy).long()
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    seen = b.dep[v.clamp(0, h - 1), u.clamp(0, w - 1)] * inside
    ahead = torch.relu(seen - zc - b.free_space_tol) * (seen > 0)
    return cost + b.free_space_weight * (ahead / (b.st[:, None] * b.trunc)).clamp(max=1.0).pow(2).mean(dim=1)


def test_shape_fit_gradient_by_hand_is_autograds():
    import torch

    from csnap_lib.refine import shape_fit as sf

    T_cw = camera()
    truth = [box_on_table(T_cw, [-0.09, 0.0, 0.0], 1.13), box_on_table(T_cw, [0.09, 0.0, 0.0], 0.75)]
    depth = raycast(T_cw, truth).astype(np.float64)
    dec = BoxDecoder()
    codes = np.log([[1.1, 0.9, 1.1], [0.92, 1.05, 1.08]]).astype(np.float32)
    P0 = dec(torch.from_numpy(codes)).numpy().astype(np.float64)
    Rs, ts, ss = [b[0] for b in truth], [b[1] for b in truth], [S, 0.95 * S]
    obs = [sf._shape_observation(P0[j], Rs[j], ts[j], ss[j], depth, K, depth > 0, 1.1, 0.02, 600) for j in range(2)]
    batch = sf._shape_batch(dec, torch.device("cpu"), torch.float32, obs, [0, 1], Rs, ts, ss, depth, K, 0.05, 1.0,
                            0.01)
    # the shapes as coded and grown by a quarter: parts of the clouds float in front of the surface seen
    for grow in (1.0, 1.25):
        points = torch.from_numpy((grow * P0).astype(np.float32))
        rr = torch.tensor([0.05, -0.02])
        cost, g_points, g_rr = sf._data_cost(batch, points, rr, grad=True)
        p, r = points.clone().requires_grad_(True), rr.clone().requires_grad_(True)
        ref = _data_cost_by_autograd(batch, p, r)
        ref_points, ref_rr = torch.autograd.grad(ref.sum(), [p, r])
        torch.testing.assert_close(cost, ref.detach(), rtol=1e-6, atol=1e-9)
        torch.testing.assert_close(g_points, ref_points, rtol=1e-4, atol=1e-6 * float(ref_points.abs().max()))
        torch.testing.assert_close(g_rr, ref_rr, rtol=1e-4, atol=1e-6)
        assert float(ref_points.abs().max()) > 0 and float(g_rr.abs().max()) > 0
        floating = cost - sf._data_cost(dataclasses.replace(batch, free_space_weight=0.0), points, rr)
        assert float(floating.max()) > 1e-3  # some points float: the free-space term's gradient is tested too


def test_shape_fit_runs_the_course_decoder_by_hand():
    import torch

    from csnap_lib.models.autoencoder import PointCloudAE, PointDecoder
    from csnap_lib.refine import shape_fit as sf

    torch.manual_seed(0)
    ae = PointCloudAE(latent_dim=8, n_out_points=64).eval()
    mlp = sf._mlp_of(ae)
    assert mlp is not None and sf._mlp_of(ae.decoder) is not None
    z = torch.randn(3, 8, requires_grad=True)
    out = ae.decode(z)
    g = torch.randn_like(out)
    (ref,) = torch.autograd.grad(out, z, g)
    with torch.no_grad():
        points, hidden = mlp.forward(z)
        assert torch.equal(points, out.detach())  # the same operations: equal to the last bit
        assert torch.equal(mlp.input_grad(hidden, g), ref)

    class Tweaked(PointDecoder):  # a subclass may compute something else: autograd then
        pass

    assert sf._mlp_of(Tweaked(8, 64)) is None and sf._mlp_of(BoxDecoder()) is None
    assert sf._mlp_of(PointCloudAE(latent_dim=8, n_out_points=64).double()) is None


def test_fit_shape_unit_diagonal_keeps_the_posed_cloud(scene):
    T_cw, R, t, depth, _ = scene
    wrong = np.log([1.1, 0.9, 1.1]).astype(np.float32)
    raw = refine.fit_shape(BoxDecoder(), wrong, R, t, S, depth, K, unit_diagonal=False)
    unit = refine.fit_shape(BoxDecoder(), wrong, R, t, S, depth, K)
    assert raw.accepted and unit.accepted and np.array_equal(raw.code, unit.code)
    assert np.linalg.norm(np.ptp(unit.points_canon, axis=0)) == pytest.approx(1.0, abs=1e-6)
    assert abs(np.linalg.norm(np.ptp(raw.points_canon, axis=0)) - 1.0) > 1e-3  # the raw fit is not unit-diagonal
    np.testing.assert_allclose(unit.s * unit.points_canon, raw.s * raw.points_canon, atol=1e-6)  # same metric cloud


def test_refine_detections_fits_the_pose_with_the_cloud_as_decoded(scene):
    # a unit-diagonal cloud 10 % larger than the object, whose decoded cloud (diagonal 1/1.1) is the object's
    T_cw, R, t, depth, P = scene
    rng = np.random.default_rng(12)
    R0, t0 = perturb(R, t, rng, deg=2.0, cm=1.0)
    told = Det(R0, t0, S, 1.1 * P)
    told.extras = {"decoded_diagonal": 1 / 1.1}  # as Predictor(unit_diagonal=True) records it
    right = refine.refine_detections([Det(R0, t0, S, P)], depth, K, exclude_others=False, yaw_search_classes=())[0]
    out = refine.refine_detections([told], depth, K, exclude_others=False, yaw_search_classes=())[0]
    np.testing.assert_allclose(out.R, right.R, atol=1e-9)
    np.testing.assert_allclose(out.t, right.t, atol=1e-9)
    assert np.array_equal(out.points_canon, told.points_canon)  # the reported cloud stays as it was


# --------------------------------------------------------------------------- batched and sampled pieces
def observed_sample(depth, step=2):
    """Every ``step``-th pixel with depth and a normal: points (n, 3) and normals (n, 3) in the camera frame."""
    pts = refine._backproject_image(depth.astype(float), K)[::step, ::step]
    nrm = refine.estimate_normals(depth, K)[::step, ::step]
    keep = (depth[::step, ::step] > 0) & (np.linalg.norm(nrm, axis=-1) > 0)
    return pts[keep], nrm[keep]


def pose_terms_one_by_one(model, R, t, Qc, Nc, max_corr_dist, huber):
    """The residuals of :func:`refine_icp._pose_terms` as first written: the 2 nearest posed model points of every
    observed point from a k-d tree over the posed cloud, in the camera frame."""
    X, NX = model.sP @ R.T + t, model.Nm @ R.T
    dist, idx = cKDTree(X).query(Qc, k=2, distance_upper_bound=max_corr_dist)
    ok = np.isfinite(dist) & (np.abs(np.einsum("nj,nkj->nk", Nc, NX[np.minimum(idx, len(X) - 1)])) >= 0.8)
    first = np.argmax(ok, axis=1)
    has = ok[np.arange(len(Qc)), first]
    r = np.einsum("ij,ij->i", Nc[has], X[idx[np.arange(len(Qc)), first][has]] - Qc[has])
    truncated = float(refine_icp._huber(np.array(max_corr_dist), huber))
    each = np.full(len(Qc), truncated)
    each[has] = np.minimum(refine_icp._huber(r, huber), truncated)
    return each


def test_pose_terms_of_many_poses_equal_one_at_a_time(scene):
    T_cw, R, t, depth, P = scene
    Qc, Nc = observed_sample(depth)
    model = refine_icp._model(P, S)
    rng = np.random.default_rng(13)
    poses = [(R, t)] + [perturb(R, t, rng, deg=4.0, cm=1.0) for _ in range(3)] + [(R @ G.rot_y(1.0), t)]
    Rs, ts = np.stack([p[0] for p in poses]), np.stack([p[1] for p in poses])
    args = (Qc, Nc, 0.02, 0.005)
    kw = {"depth": depth.astype(float), "K": K, "free_space_weight": 4.0}
    each, free = refine_icp._pose_terms(model, Rs, ts, *args, **kw)
    assert each.shape == (len(poses), len(Qc)) and free.shape == (len(poses),)
    for i, (Ri, ti) in enumerate(poses):
        one_each, one_free = refine_icp._pose_terms(model, Ri[None], ti[None], *args, **kw)
        assert np.array_equal(one_each[0], each[i]) and one_free[0] == free[i]
        # the object-frame lookup finds what a k-d tree over the posed cloud finds
        np.testing.assert_allclose(each[i], pose_terms_one_by_one(model, Ri, ti, *args), rtol=0, atol=1e-15)
    assert each[0].mean() < each[1:].mean(axis=1).min()  # the true pose explains the depth best
    assert free[-1] > free[0]  # the turned box floats in front of the observed surface
    assert np.all(refine_icp._pose_terms(model, Rs, ts, *args)[1] == 0.0)  # no free-space term without a weight


@pytest.mark.parametrize("step", [1, 2, 3])
def test_sampled_normals_are_those_of_the_grown_crop(scene, step):
    _, _, _, depth, _ = scene
    d = depth.astype(float)
    for v0, v1, u0, u1 in [(10, 70, 20, 130), (0, 40, 0, 50), (H - 37, H, W - 61, W), (0, H, 0, W)]:
        pv0, pv1, pu0, pu1 = max(v0 - 1, 0), min(v1 + 1, H), max(u0 - 1, 0), min(u1 + 1, W)
        K_crop = K.copy()
        K_crop[0, 2] -= pu0
        K_crop[1, 2] -= pv0
        crop = refine.estimate_normals(depth[pv0:pv1, pu0:pu1], K_crop)[v0 - pv0:v1 - pv0, u0 - pu0:u1 - pu0]
        assert np.array_equal(refine_depth._sampled_normals(d, K, (v0, v1, u0, u1), step), crop[::step, ::step])


def test_limit_rotation_inside_and_beyond_the_cap():
    R_ref = G.rot_y(0.3)
    cap = np.radians(2.0)
    inside = refine._exp_so3(np.array([0.0, 0.0, 0.99 * cap])) @ R_ref
    assert refine_icp._limit_rotation(inside, R_ref, cap) is inside  # left as it is
    beyond = refine._exp_so3(np.array([0.0, 0.03, 0.04])) @ R_ref
    capped = refine_icp._limit_rotation(beyond, R_ref, cap)
    assert np.degrees(cap) == pytest.approx(G.rotation_error_deg(capped, R_ref), abs=1e-9)


def test_box_masks_are_those_of_the_whole_image():
    T_cw = camera()
    truth = [box_on_table(T_cw, [-0.09, 0.0, 0.0], 1.13), box_on_table(T_cw, [0.09, 0.0, 0.0], 0.75)]
    d = raycast(T_cw, truth).astype(float)
    P = box_surface(1024, np.random.default_rng(7))
    poses = [(R, t, S, P) for R, t in truth] + [(truth[0][0], truth[0][1] + [0.0, 0.0, -0.9], S, P)]  # behind
    cloud = refine._backproject_image(d, K).reshape(-1, 3)
    for mask, (R, t, s, Pc) in zip(refine._box_masks(poses, d, K), poses, strict=True):
        centre, half = refine._box_of(Pc, s, 1.0)
        whole = (refine_depth._inside_box(cloud, R, t, centre, half) & (d.reshape(-1) > 0)).reshape(d.shape)
        assert np.array_equal(mask, whole)
    assert refine._box_masks(poses, d, K)[0].sum() > 100


def test_limit_rotation_matches_the_rotation_vector_geodesic():
    rng = np.random.default_rng(11)
    cap = np.radians(2.0)
    for _ in range(200):
        R_ref = Rotation.random(random_state=rng).as_matrix()
        axis = rng.normal(size=3)
        w = axis / np.linalg.norm(axis) * rng.uniform(cap, np.pi - 1e-3)
        R = Rotation.from_rotvec(w).as_matrix() @ R_ref
        expected = Rotation.from_rotvec(w * cap / np.linalg.norm(w)).as_matrix() @ R_ref
        assert np.allclose(refine_icp._limit_rotation(R, R_ref, cap), expected, atol=1e-9)


def test_an_icp_run_resumed_is_the_longer_run():
    R, t, depth = camera_scene(yaw=0.4)
    P = camera_cloud(1200, np.random.default_rng(4))
    R0, t0 = perturb(R, t, np.random.default_rng(8), deg=1.5, cm=1.5)
    whole = refine_icp._fit_pose(P, R0, t0, S, depth, K, iterations=10)
    part = refine_icp._fit_pose(P, R0, t0, S, depth, K, iterations=3)
    resumed = refine_icp._resume_fit(part, 7)
    assert part.state.k == 3 and resumed.state.k == whole.state.k
    assert np.array_equal(resumed.R, whole.R) and np.array_equal(resumed.t, whole.t)
    assert not np.array_equal(part.R, whole.R)  # the three updates alone end elsewhere
    # a run without scores holds its last iterate, and resuming it scores the whole run: the same result
    quiet = refine_icp._fit_pose(P, R0, t0, S, depth, K, iterations=3, score=False)
    assert len(quiet.state.unscored) == 4 and not quiet.accepted  # the start and three updates wait
    assert np.array_equal(quiet.R, part.state.R) and np.array_equal(quiet.t, part.state.t)
    for n, longer in ((7, whole), (0, part)):
        done = refine_icp._resume_fit(quiet, n)
        assert np.array_equal(done.R, longer.R) and np.array_equal(done.t, longer.t) and not done.state.unscored
        assert done.accepted == longer.accepted and done.state.best[0] == longer.state.best[0]
        assert done.state.start_cost == longer.state.start_cost and done.state.k == longer.state.k


def test_screened_yaw_search_turns_round_as_the_full_one():
    R, t, depth = camera_scene(yaw=0.4)
    P = camera_cloud(1200, np.random.default_rng(3))
    R0 = R @ G.rot_y(np.pi)
    full = refine.yaw_search(P, R0, t, S, depth, K, screen_iterations=None)
    screened = refine.yaw_search(P, R0, t, S, depth, K)  # the default screens the candidates
    assert screened.yaw_turn_deg == full.yaw_turn_deg
    assert errors(screened.R, screened.t, R, t)[0] < 3.0


def test_the_scores_of_a_run_are_those_of_each_pose_alone(scene):
    # the ICP scores its updates together after the loop; each score is the one that pose gets on its own
    _, R, t, depth, P = scene
    R0, t0 = perturb(R, t, np.random.default_rng(12), deg=4.0, cm=1.5)
    history = []
    fit = refine_icp._fit_pose(P, R0, t0, S, depth, K, history=history)
    assert len(history) > 3
    for h in history:
        assert refine_icp._costs(fit.pb, h["R"][None], h["t"][None])[0] == h["cost"]
    costs = [h["cost"] for h in history]
    assert fit.state.best[0] == min(costs) and fit.cost0 == costs[0]


def test_normals_of_every_pixel_are_those_of_every_other_one(scene):
    # a block lifted once (every pixel wanted) gives the numbers of the five shifted lifts (every 2nd pixel)
    _, _, _, depth, _ = scene
    d = depth.astype(float)
    every = refine_depth._normals_at(d, K, slice(1, H - 1), slice(1, W - 1), 0.05)
    other = refine_depth._normals_at(d, K, slice(1, H - 1, 2), slice(1, W - 1, 2), 0.05)
    assert np.array_equal(every[::2, ::2], other) and np.abs(every).sum() > 100


def test_yaw_search_leaves_out_only_points_no_turn_reaches(monkeypatch):
    R, t, depth = camera_scene(yaw=0.4)
    P = camera_cloud(1200, np.random.default_rng(3))
    R0 = R @ G.rot_y(np.pi)
    kept = []
    within = refine_yaw._within_reach

    def counting(sc, R_in, t_in):
        out = within(sc, R_in, t_in)
        kept.append((len(sc.Qc), len(out.Qc)))
        return out

    monkeypatch.setattr(refine_yaw, "_within_reach", counting)
    fewer = refine.yaw_search(P, R0, t, S, depth, K)
    assert kept and 0 < kept[0][1] < kept[0][0]  # some observed points left out, most kept
    monkeypatch.setattr(refine_yaw, "_within_reach", lambda sc, R_in, t_in: sc)
    every = refine.yaw_search(P, R0, t, S, depth, K)
    assert np.array_equal(fewer.R, every.R) and np.array_equal(fewer.t, every.t)
    assert fewer.yaw_turn_deg == every.yaw_turn_deg != 0.0


# ------------------------------------------------------------------------ the same answers, fewer calls
def test_first_compatible_in_two_steps_equals_one_query():
    # the nearest compatible of the 4 nearest: asked of everyone at once, or of the points whose nearest fails
    rng = np.random.default_rng(21)
    data = rng.uniform(-0.1, 0.1, size=(800, 3))
    data_normals = rng.normal(size=(800, 3))
    data_normals /= np.linalg.norm(data_normals, axis=1, keepdims=True)
    tree = cKDTree(data)
    points = rng.uniform(-0.12, 0.12, size=(600, 3))  # some beyond the bound of every data point
    normals = rng.normal(size=(600, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    cols = np.ascontiguousarray(data_normals.T)
    for k in (2, 4):
        dist, idx = tree.query(points, k=k, distance_upper_bound=0.03)
        ok = np.isfinite(dist) & (np.abs(np.einsum("nj,nkj->nk", normals, data_normals[np.minimum(idx, 799)])) >= 0.8)
        first = np.argmax(ok, axis=1)
        rows = np.arange(len(points))
        want = np.where(ok[rows, first], idx[rows, first], -1)
        got = refine_icp._first_compatible(tree, cols, points, normals, k, 0.03, 0.8)
        assert np.array_equal(got, want)
        assert (got == -1).sum() > 50 and (first > 0).sum() > 20  # none found, and found past the nearest
    assert refine_icp._first_compatible(tree, cols, points[:0], normals[:0], 4, 0.03, 0.8).shape == (0,)


def test_free_space_share_reads_the_nearest_surface_map(scene):
    # the map made once per image gives every pixel's nearest surface among itself and its 8 neighbours
    _, R, t, depth, P = scene
    d = depth.astype(float)
    surface = refine_depth._nearest_surface(d)
    padded = np.where(d > 0, d, np.inf)
    for v, u in [(1, 1), (40, 70), (H - 2, W - 2), (60, 3)]:
        assert surface[v, u] == padded[v - 1:v + 2, u - 1:u + 2].min()
    X = np.stack([(S * P) @ (R @ G.rot_y(a)).T + t + [0.0, 0.0, -0.03] for a in (0.0, 1.0)])  # (2, P, 3)
    image = refine_depth._depth_image(depth, K, "test")
    share = refine_icp._floating_share(X, image, K, 0.02)
    assert np.array_equal(share, refine_icp._floating_share(X, d, K, 0.02)) and share.max() > 0.1


def test_start_statistics_are_those_of_the_start(scene):
    # a run's first update pairs the start at the full gate: its statistics are the start's
    _, R, t, depth, P = scene
    R0, t0 = perturb(R, t, np.random.default_rng(31), deg=3.0, cm=1.0)
    fit = refine_icp._fit_pose(P, R0, t0, S, depth, K)
    assert fit.state.start_stats is not None
    assert fit.state.start_stats == refine_icp._stats(fit.pb, R0, t0)
    result = refine_icp._refine_result(fit)
    assert (result.n_inliers, result.rmse_after) == refine_icp._stats(fit.pb, fit.R, fit.t)


def _visible_reference(X, K, depth, thickness, occl_tol):
    """The z-buffer of :func:`refine_icp._visible` as first written, on (P', 2) pixel arrays."""
    z = X[:, 2]
    vis = z > 1e-6
    uv = X[vis] @ K.T
    uv = uv[:, :2] / uv[:, 2:3]
    extent = np.maximum(uv.max(axis=0) - uv.min(axis=0), 1.0)
    cell = max(np.sqrt(extent[0] * extent[1] / max(len(uv) / 8.0, 1.0)), 1.0)
    ij = np.floor((uv - uv.min(axis=0)) / cell).astype(np.int64)
    key = ij[:, 1] * (int(extent[0] / cell) + 2) + ij[:, 0]
    zmin = np.full(key.max() + 1, np.inf)
    np.minimum.at(zmin, key, z[vis])
    front = z[vis] <= zmin[key] + thickness
    px = np.round(uv).astype(np.int64)
    inside = (px[:, 0] >= 0) & (px[:, 0] < depth.shape[1]) & (px[:, 1] >= 0) & (px[:, 1] < depth.shape[0])
    observed = np.zeros(len(px))
    observed[inside] = depth[px[inside, 1], px[inside, 0]]
    out = np.zeros(len(X), dtype=bool)
    out[np.flatnonzero(vis)] = front & ~((observed > 0) & (observed < z[vis] - occl_tol))
    return out


def test_visible_points_one_coordinate_at_a_time(scene):
    _, R, t, depth, P = scene
    d = depth.astype(float)
    X = (S * P) @ R.T + t
    behind = X.copy()
    behind[:100, 2] = -0.1  # some points behind the camera
    for pts in (X, behind, X + [0.3, 0.0, 0.0]):  # the last partly outside the image
        got = refine_icp._visible(pts, K, d, 0.03, 0.06)
        assert np.array_equal(got, _visible_reference(pts, K, d, 0.03, 0.06))
        assert 0 < got.sum() < len(pts)


def test_nearest_rotation_is_svd_plus():
    rng = np.random.default_rng(41)
    for M in [rng.normal(size=(3, 3)) for _ in range(20)] + [np.diag([1.0, 1.0, -1.0])]:
        assert np.array_equal(refine_icp._nearest_rotation(M), G.svd_plus(M))
