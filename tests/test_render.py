"""Rendered depth against analytic depth; the two pyrender fixes of csnap_lib.render."""

import numpy as np
import pytest
import trimesh

from csnap_lib import geometry as g
from csnap_lib import render

W, H = 320, 240


def _ray_grid(K):
    v, u = np.mgrid[0:H, 0:W]
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)


def test_environment_renders_headless():
    assert render.check_headless() == "ok"


def test_tilted_plane_depth_is_exact():
    """Depth of a plane tilted by 60 degrees matches ray-plane intersection to < 0.1 mm.

    Without the MSAA fix the depth is taken 0.375 px off the pixel centre (errors of millimetres).
    """
    K = g.intrinsics(W, H)
    R = g.rot_x(np.radians(60))
    t = np.array([0.05, -0.02, 1.0])
    plane = trimesh.creation.box((3, 3, 0.002))
    out = render.render([render.RenderItem(plane, g.make_pose(R, t))], K, W, H)
    n = R[:, 2]
    p0 = t - n * 0.001  # the face seen by the camera (its normal points towards the camera)
    z = (p0 @ n) / (_ray_grid(K) @ n)
    hit = out.depth > 0
    assert hit.mean() > 0.5
    err = np.abs(out.depth[hit] - z[hit])
    assert err.max() < 1e-4, f"max depth error {err.max() * 1000:.3f} mm"


def test_box_depth_and_mask_agree():
    """A box facing the camera: its front face depth is exact and its label mask equals its depth support."""
    K = g.intrinsics(W, H)
    box = trimesh.creation.box((0.2, 0.1, 0.1))
    T = g.make_pose(g.rot_y(np.radians(30)), [0.02, 0.01, 0.8])
    out = render.render([render.RenderItem(box, T)], K, W, H)
    assert np.array_equal(out.labels == 1, out.depth > 0)
    # every rendered point lies on the box surface (distance to the surface ~ 0)
    pts, (v, u) = g.depth_to_points(out.depth, K, return_pixels=True)
    local = g.transform_points(g.sim3_inverse(T), pts)
    dist_to_surface = np.min(np.abs(np.abs(local) - [0.1, 0.05, 0.05]), axis=1)
    assert np.all(np.all(np.abs(local) <= [0.1 + 1e-4, 0.05 + 1e-4, 0.05 + 1e-4], axis=1))
    assert dist_to_surface.max() < 1e-4
    # the projected box corners contain the mask
    uv = g.project(g.transform_points(T, g.box_corners([0.2, 0.1, 0.1])), K)
    assert u.min() >= uv[:, 0].min() - 1 and u.max() <= uv[:, 0].max() + 1
    assert v.min() >= uv[:, 1].min() - 1 and v.max() <= uv[:, 1].max() + 1


def test_occlusion_labels():
    K = g.intrinsics(W, H)
    near = render.RenderItem(trimesh.creation.box((0.1, 0.1, 0.1)), g.make_pose(np.eye(3), [0, 0, 0.6]))
    far = render.RenderItem(trimesh.creation.box((0.4, 0.4, 0.1)), g.make_pose(np.eye(3), [0, 0, 1.0]))
    out = render.render([far, near], K, W, H)
    assert out.labels[H // 2, W // 2] == 2 and np.isclose(out.depth[H // 2, W // 2], 0.55, atol=1e-4)
    assert out.labels[H // 2, W // 2 + 40] == 1 and np.isclose(out.depth[H // 2, W // 2 + 40], 0.95, atol=1e-4)
    assert out.labels[0, 0] == 0 and out.depth[0, 0] == 0


def test_coincident_surfaces_draw_in_the_order_given():
    """Two parts of one object share a pose; where their surfaces coincide the first item wins, every time
    (pyrender alone left the order of such ties to the iteration order of a set)."""
    K = g.intrinsics(W, H)
    T = g.make_pose(np.eye(3), [0, 0, 0.8])
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    junk = []
    for trial in range(6):
        items = [render.RenderItem(box, T, color=(1, 0, 0)), render.RenderItem(box.copy(), T, color=(0, 0, 1))]
        if trial % 2:
            items = items[::-1]
        out = render.render(items, K, W, H)
        first_red = trial % 2 == 0
        assert out.labels[H // 2, W // 2] == 1
        r, b = out.rgb[H // 2, W // 2, 0], out.rgb[H // 2, W // 2, 2]
        assert (r > b) == first_red, trial
        junk.append([object() for _ in range(97 * (trial + 1))])  # other node ids (and set orders) next time


def test_numpy2_fix_is_in_place():
    """pyrender 0.1.45 uses np.infty; without csnap_lib.render's fix Mesh.bounds raises AttributeError."""
    import pyrender

    mesh = pyrender.Mesh.from_trimesh(trimesh.creation.box((1, 1, 1)))
    assert np.allclose(mesh.bounds, [[-0.5] * 3, [0.5] * 3])


def test_msaa_fix_is_in_place():
    import pyrender.renderer

    assert getattr(pyrender.renderer.glRenderbufferStorageMultisample, "_csnap_single_sample", False)


def test_bad_intrinsics():
    with pytest.raises(ValueError, match="3x3"):
        render.render([], np.eye(4), W, H)
