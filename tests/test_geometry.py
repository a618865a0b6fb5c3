import numpy as np
import pytest

from csnap_lib import geometry as g


def test_intrinsics_nocs_camera_and_scaling():
    K = g.intrinsics(640, 480)
    assert np.allclose(K, [[577.5, 0, 319.5], [0, 577.5, 239.5], [0, 0, 1]])
    K2 = g.intrinsics(320, 240)
    assert np.allclose(K2, [[288.75, 0, 159.5], [0, 288.75, 119.5], [0, 0, 1]])
    # the same 3D point lands on the same place of the image, in relative coordinates
    p = np.array([[0.1, -0.05, 1.2]])
    uv640 = g.project(p, K)
    uv320 = g.project(p, K2)
    assert np.allclose((uv640 + 0.5) / 2, uv320 + 0.5)
    with pytest.raises(ValueError):
        g.intrinsics(0, 10)
    # a narrower view: the focal lengths scale, the principal point stays; a point keeps its offset times 2
    K4 = g.intrinsics(320, 240, focal_scale=2.0)
    assert np.allclose(K4, [[577.5, 0, 159.5], [0, 577.5, 119.5], [0, 0, 1]])
    assert np.allclose(g.project(p, K4) - K4[:2, 2], 2 * (uv320 - K2[:2, 2]))
    with pytest.raises(ValueError, match="focal_scale"):
        g.intrinsics(320, 240, focal_scale=0.0)


def test_project_backproject_round_trip(rng):
    K = g.intrinsics(320, 240)
    pts = rng.uniform([-0.3, -0.2, 0.5], [0.3, 0.2, 2.0], size=(100, 3))
    uv = g.project(pts, K)
    back = g.backproject_pixels(uv, pts[:, 2], K)
    assert np.allclose(back, pts, atol=1e-12)
    with pytest.raises(ValueError, match="behind the camera"):
        g.project([[0, 0, -1.0]], K)


def test_depth_to_points_skips_missing_and_honours_mask():
    K = g.intrinsics(32, 24)
    depth = np.full((24, 32), 2.0, np.float32)
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan
    pts, (v, u) = g.depth_to_points(depth, K, return_pixels=True)
    assert len(pts) == 24 * 32 - 2 and np.allclose(pts[:, 2], 2.0)
    assert np.allclose(g.project(pts, K), np.stack([u, v], -1))
    mask = np.zeros((24, 32), bool)
    mask[5:7, 5:9] = True
    assert len(g.depth_to_points(depth, K, mask=mask)) == 8
    with pytest.raises(ValueError, match="float depth"):
        g.depth_to_points(np.ones((24, 32), np.uint16), K)


def test_sim3_inverse_and_compose(rng):
    R = g.random_rotation(rng)
    T = g.sim3(R, [0.1, 0.2, 0.9], 0.35)
    assert np.allclose(g.compose(T, g.sim3_inverse(T)), np.eye(4), atol=1e-12)
    assert np.allclose(g.sim3_inverse(T), np.linalg.inv(T), atol=1e-12)
    R2, t2, s2 = g.sim3_decompose(T)
    assert np.allclose(R2, R) and np.allclose(t2, [0.1, 0.2, 0.9]) and np.isclose(s2, 0.35)
    p = rng.normal(size=(10, 3))
    assert np.allclose(g.canonical_to_camera(p, R, t2, s2), (R @ (0.35 * p).T).T + t2)
    with pytest.raises(ValueError):
        g.sim3(R, [0, 0, 0], -1.0)


def test_svd_plus_is_the_nearest_rotation(rng):
    for _ in range(20):
        R = g.random_rotation(rng)
        M = R + rng.normal(scale=0.2, size=(3, 3))
        Rp = g.svd_plus(M)
        assert g.is_rotation(Rp)
        # nearest: no other rotation (random samples near it) is closer in Frobenius norm
        best = np.linalg.norm(M - Rp)
        for _ in range(50):
            Q = g.svd_plus(Rp + rng.normal(scale=0.05, size=(3, 3)))
            assert np.linalg.norm(M - Q) >= best - 1e-9
    # reflections are fixed by the determinant correction
    refl = np.diag([1.0, 1.0, -1.0])
    assert np.isclose(np.linalg.det(g.svd_plus(refl)), 1.0)
    # batched
    Ms = rng.normal(size=(5, 3, 3))
    assert all(g.is_rotation(r) for r in g.svd_plus(Ms))


def test_canonicalisation_removes_the_twist(rng):
    for _ in range(20):
        R = g.random_rotation(rng)
        target = g.canonicalize_symmetric_rotation(R)
        assert g.is_rotation(target)
        assert np.allclose(target @ [0, 1, 0], R @ [0, 1, 0])  # symmetry axis kept
        assert np.isclose(target[0, 2], target[2, 0])
        for b in rng.uniform(0, 2 * np.pi, size=5):
            assert np.allclose(g.canonicalize_symmetric_rotation(R @ g.rot_y(b)), target, atol=1e-9)
    assert np.allclose(g.canonicalize_symmetric_rotation(g.rot_y(1.234)), np.eye(3))
    # only bottle, bowl and can are canonicalised
    R = g.random_rotation(rng)
    assert np.allclose(g.canonicalize_rotation(R, 5), R)
    assert not np.allclose(g.canonicalize_rotation(R, 1), R)


def test_rotation_error_with_symmetry(rng):
    R = g.random_rotation(rng)
    assert np.isclose(g.rotation_error_deg(R, R @ g.rot_x(np.radians(10))), 10)
    twisted = R @ g.rot_y(np.radians(70))
    assert np.isclose(g.rotation_error_deg(R, twisted), 70)
    assert g.rotation_error_deg(R, twisted, symmetric=True) < 1e-5
    assert g.is_symmetric(1) and g.is_symmetric(6, handle_visible=False) and not g.is_symmetric(6)


def test_look_at_opencv_axes():
    T = g.look_at(eye=[0, 1, -2], target=[0, 0, 0])
    # the target is straight ahead on the optical axis
    p = g.transform_points(T, [[0, 0, 0]])[0]
    assert np.allclose(p[:2], 0, atol=1e-12) and p[2] > 0
    # world up is image up (negative camera y)
    up = T[:3, :3] @ np.array([0, 1, 0])
    assert up[1] < 0


def test_box_corners():
    c = g.box_corners([0.1, 0.2, 0.3])
    assert c.shape == (8, 3) and np.allclose(c.max(0), [0.05, 0.1, 0.15]) and np.allclose(c.min(0), -c.max(0))


def test_up_and_yaw_error_splits_a_rotation_error():
    rng = np.random.default_rng(7)
    for _ in range(20):
        R = g.random_rotation(rng)
        a = rng.uniform(-179, 179)
        up, yaw = g.up_and_yaw_error_deg(R @ g.rot_y(np.radians(a)), R)
        assert up == pytest.approx(0.0, abs=1e-5) and yaw == pytest.approx(a, abs=1e-5)
        # a tilt on top: the up error is the symmetric rotation error, and the parts bound the whole
        P = g.rot_x(np.radians(rng.uniform(-20, 20))) @ R @ g.rot_y(np.radians(a))
        up, yaw = g.up_and_yaw_error_deg(P, R)
        assert up == pytest.approx(g.rotation_error_deg(P, R, symmetric=True), abs=1e-6)
        assert g.rotation_error_deg(P, R) <= up + abs(yaw) + 1e-6
        assert abs(yaw) == pytest.approx(g.rotation_error_deg(P, R), abs=up + 1e-6)
    R = g.random_rotation(rng)
    assert g.up_and_yaw_error_deg(R, R) == pytest.approx((0.0, 0.0), abs=1e-6)
    up, yaw = g.up_and_yaw_error_deg(R @ g.rot_x(np.pi), R)  # upside down
    assert up == pytest.approx(180.0) and -180.0 < yaw <= 180.0
    with pytest.raises(ValueError):
        g.up_and_yaw_error_deg(np.eye(3)[None], np.eye(3))


def test_facing_angle_follows_the_turn_and_ignores_where_the_object_stands():
    # an upright object 1 m in front of a camera looking horizontally (camera y down, so world up = -y)
    up = g.rot_x(np.pi)  # object y -> camera -y, object z -> camera -z (front towards the camera)
    t = np.array([0.0, 0.0, 1.0])
    assert g.facing_angle_deg(up, t) == pytest.approx(0.0, abs=1e-9)
    for a in (30.0, -75.0, 120.0, 180.0):
        assert abs(g.facing_angle_deg(up @ g.rot_y(np.radians(a)), t)) == pytest.approx(abs(a), abs=1e-9)
    # turning the object and its position together about the camera's vertical axis keeps the angle
    R = up @ g.rot_y(np.radians(40.0))
    spin = g.rot_y(np.radians(25.0))
    assert g.facing_angle_deg(spin @ R, spin @ t) == pytest.approx(g.facing_angle_deg(R, t), abs=1e-9)
    # off-centre too, a turn by a changes the angle by a, with the sign of up_and_yaw_error_deg
    t2 = np.array([0.2, 0.1, 1.0])
    for a in (30.0, -75.0, 120.0):
        P = R @ g.rot_y(np.radians(a))
        assert g.facing_angle_deg(P, t2) - g.facing_angle_deg(R, t2) == pytest.approx(a, abs=1e-9)
        assert g.up_and_yaw_error_deg(P, R)[1] == pytest.approx(a, abs=1e-9)
    with pytest.raises(ValueError):
        g.facing_angle_deg(up, np.zeros(3))
    with pytest.raises(ValueError):
        g.facing_angle_deg(np.eye(3), np.array([0.0, 1.0, 0.0]))  # looking along the up axis
    # many at once: the same angles, in (-180, 180] (a half turn is +180)
    Rs = np.stack([up @ g.rot_y(np.radians(a)) for a in (30.0, -75.0, 180.0)])
    np.testing.assert_allclose(g.facing_angles_deg(Rs, np.tile(t, (3, 1))), [30.0, -75.0, 180.0], atol=1e-9)
    with pytest.raises(ValueError):
        g.facing_angles_deg(Rs, np.tile(t, (2, 1)))
    with pytest.raises(ValueError):
        g.facing_angles_deg(np.stack([up, np.eye(3)]), np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]))
    both = g.facing_angles_deg(np.stack([up, np.eye(3)]), np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]),
                               undefined="nan")  # the second is seen along its up axis
    assert both[0] == pytest.approx(0.0, abs=1e-9) and np.isnan(both[1])
    with pytest.raises(ValueError, match="undefined"):
        g.facing_angles_deg(up, t, undefined="zero")


def test_with_facing_angle_turns_about_the_up_axis_only():
    rng = np.random.default_rng(5)
    for _ in range(20):
        R, t = g.random_rotation(rng), rng.normal(size=3) + np.array([0, 0, 2.0])
        a = float(rng.uniform(-180, 180))
        R2 = g.with_facing_angle(R, t, a)
        assert g.is_rotation(R2) and np.allclose(R2[:, 1], R[:, 1])  # up axis unchanged
        assert abs((g.facing_angle_deg(R2, t) - a + 180) % 360 - 180) < 1e-6
        assert np.allclose(g.with_facing_angle(R, t, g.facing_angle_deg(R, t)), R)
    Rs = np.stack([g.random_rotation(rng) for _ in range(5)])
    ts, angles = rng.normal(size=(5, 3)) + [0, 0, 2.0], rng.uniform(-180, 180, 5)
    batched = g.with_facing_angle(Rs, ts, angles)  # one vectorised call
    assert np.allclose(batched, [g.with_facing_angle(R, t, a) for R, t, a in zip(Rs, ts, angles)])
    with pytest.raises(ValueError, match="up axis"):  # seen from straight above
        g.with_facing_angle(np.eye(3), [0.0, 2.0, 0.0], 10.0)
    with pytest.raises(ValueError, match="disagree"):
        g.with_facing_angle(Rs, ts[:4], angles)
    assert set(g.FACING_CLASS_IDS).isdisjoint(g.SYMMETRIC_CLASS_IDS) and len(g.FACING_CLASS_IDS) == 3


def test_to_unit_diagonal():
    rng = np.random.default_rng(0)
    P = rng.uniform(-0.3, 0.2, size=(2, 50, 3))
    U = g.to_unit_diagonal(P)
    assert U.shape == P.shape
    np.testing.assert_allclose(np.linalg.norm(U.max(axis=1) - U.min(axis=1), axis=-1), 1.0)
    np.testing.assert_allclose(U[0] * np.linalg.norm(np.ptp(P[0], axis=0)), P[0])  # a scaling about the origin
    C = g.to_unit_diagonal(P[0], recentre=True)
    np.testing.assert_allclose((C.max(axis=0) + C.min(axis=0)) / 2, 0.0, atol=1e-12)
    assert g.to_unit_diagonal(P.astype(np.float32)).dtype == np.float32
    np.testing.assert_allclose(g.bbox_diagonal(P), np.linalg.norm(np.ptp(P, axis=1), axis=-1))
    assert g.bbox_diagonal(np.array([[0.0, 0, 0], [3, 4, 0]])) == pytest.approx(5.0)
    with pytest.raises(ValueError, match="no extent"):
        g.to_unit_diagonal(np.ones((4, 3)))
    with pytest.raises(ValueError, match="finite"):
        g.to_unit_diagonal(np.zeros((4, 2)))
