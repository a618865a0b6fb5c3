"""Cameras, frames and rotations: the conventions of the whole course, named once (notebook ``01``).

Conventions used everywhere in ``csnap_lib``:

* **Camera**: OpenCV pinhole. x right, y down, z forward (into the scene). Pixel ``(u, v)`` is column
  ``u``, row ``v``; integer coordinates are pixel *centres*.
* **Units**: metres. Depth images are ``float32`` metres with ``0`` meaning "no measurement".
* **Intrinsics** ``K`` (3x3): ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``. The course camera follows the
  NOCS CAMERA camera (fx = fy = 577.5, cx = 319.5, cy = 239.5 at 640x480), scaled to any resolution.
* **Poses**: 4x4 ``T_cam_obj`` maps object coordinates to camera coordinates (rotation + translation).
* **Canonical objects** (NOCS style): centred on their bounding box, unit bounding-box diagonal, y up.
* **Metric scale** ``s`` = bounding-box diagonal in metres, so a canonical point ``p`` lands at
  ``p_cam = R @ (s * p) + t``. The NOCS evaluation folds ``s`` into the rotation block: ``sRT``.
* **Classes** (NOCS order): 0 distractor/background, 1 bottle, 2 bowl, 3 camera, 4 can, 5 laptop, 6 mug.
  Bottle, bowl and can are symmetric about their y axis.
"""

from __future__ import annotations

import numpy as np

CLASS_NAMES = ("BG", "bottle", "bowl", "camera", "can", "laptop", "mug")
CATEGORY_NAMES = CLASS_NAMES[1:]
NUM_CLASSES = len(CLASS_NAMES)  # 7: background + the six categories
SYMMETRIC_CLASS_IDS = (1, 2, 4)  # bottle, bowl, can
FACING_CLASS_IDS = (3, 5, 6)  # camera, laptop, mug: the way they face (facing_angle_deg) is part of the pose
MUG_CLASS_ID = 6

NOCS_CAMERA = {"width": 640, "height": 480, "fx": 577.5, "fy": 577.5, "cx": 319.5, "cy": 239.5}


# --------------------------------------------------------------------------------------------- checks
def _as_array(x, name: str, shape_tail: tuple, dtype=np.float64) -> np.ndarray:
    """Convert to an array and check its trailing shape and finiteness; raise a clear ValueError."""
    a = np.asarray(x)
    if a.ndim < len(shape_tail) or tuple(a.shape[a.ndim - len(shape_tail):]) != shape_tail:
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, shape_tail))}), got {a.shape}")
    if not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{name}: expected a numeric array, got dtype {a.dtype}")
    a = a.astype(dtype, copy=False)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf")
    return a


# ----------------------------------------------------------------------------------------- intrinsics
def intrinsics(width: int, height: int, focal_scale: float = 1.0) -> np.ndarray:
    """The course camera ``K`` (3x3, float64) at ``width x height``: NOCS CAMERA scaled (notebook 01).

    Scaling keeps the pixel-centre convention: a pixel edge at 0 maps to 0, so
    ``c' = (c + 0.5) * ratio - 0.5``. At 640x480 this is exactly fx = fy = 577.5, cx = 319.5, cy = 239.5.
    ``focal_scale`` multiplies fx and fy (a narrower view, ``config.DataConfig.focal_scale``); the centre stays.
    """
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"intrinsics: width and height must be positive, got {width}x{height}")
    if not float(focal_scale) > 0:
        raise ValueError(f"intrinsics: focal_scale must be positive, got {focal_scale!r}")
    sx = width / NOCS_CAMERA["width"]
    sy = height / NOCS_CAMERA["height"]
    K = scale_intrinsics_xy(_k_from(NOCS_CAMERA), sx, sy)
    K[0, 0] *= float(focal_scale)
    K[1, 1] *= float(focal_scale)
    return K


def intrinsics_of(cfg) -> np.ndarray:
    """The camera ``K`` (3x3, float64) of a ``config.Config``'s scenes: :func:`intrinsics` at its image size with
    its ``data.focal_scale``. One place for it: the manifests, the weights and ``Predictor`` read this camera."""
    return intrinsics(cfg.render.width, cfg.render.height, cfg.data.focal_scale)


def _k_from(c: dict) -> np.ndarray:
    return np.array([[c["fx"], 0.0, c["cx"]], [0.0, c["fy"], c["cy"]], [0.0, 0.0, 1.0]])


def scale_intrinsics_xy(K, sx: float, sy: float) -> np.ndarray:
    """``K`` for an image resized by ``sx`` horizontally and ``sy`` vertically (pixel-centre convention)."""
    K = _as_array(K, "K", (3, 3))
    out = K.copy()
    out[0, 0] *= sx
    out[1, 1] *= sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


# ------------------------------------------------------------------------------ projection and back
def project(points, K) -> np.ndarray:
    """Project camera-frame points (N, 3) to pixel coordinates (N, 2) ``(u, v)`` (notebook 01).

    Points must be in front of the camera (z > 0).
    """
    p = _as_array(points, "points", (3,))
    K = _as_array(K, "K", (3, 3))
    z = p[..., 2]
    if np.any(z <= 0):
        raise ValueError(f"project: {int(np.sum(z <= 0))} point(s) have z <= 0 (behind the camera)")
    uv = p @ K.T  # (..., 3)
    return uv[..., :2] / uv[..., 2:3]


def backproject_pixels(uv, depth_values, K) -> np.ndarray:
    """Lift pixels ``(u, v)`` (N, 2) with depths (N,) in metres to camera-frame points (N, 3)."""
    uv = _as_array(uv, "uv", (2,))
    z = np.asarray(depth_values, dtype=np.float64)
    K = _as_array(K, "K", (3, 3))
    x = (uv[..., 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[..., 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def depth_to_points(depth, K, mask=None, return_pixels: bool = False):
    """Back-project a depth image (H, W) in metres to a camera-frame point cloud (N, 3) (notebook 01).

    Pixels with depth 0 (missing) or NaN are skipped; ``mask`` (H, W) bool keeps only those pixels.
    With ``return_pixels=True`` also returns the ``(v, u)`` index arrays of the kept pixels.
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth_to_points: expected depth of shape (H, W), got {d.shape}")
    if not np.issubdtype(d.dtype, np.floating):
        raise ValueError(f"depth_to_points: expected float depth in metres, got dtype {d.dtype}")
    valid = np.isfinite(d) & (d > 0)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != d.shape:
            raise ValueError(f"depth_to_points: mask shape {mask.shape} != depth shape {d.shape}")
        valid &= mask
    v, u = np.nonzero(valid)
    pts = backproject_pixels(np.stack([u, v], -1).astype(np.float64), d[v, u], K)
    return (pts, (v, u)) if return_pixels else pts


# ------------------------------------------------------------------------------------- rigid / Sim(3)
def rot_x(a: float) -> np.ndarray:
    """Rotation by angle ``a`` (radians) about x."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rot_y(a: float) -> np.ndarray:
    """Rotation by angle ``a`` (radians) about y (the canonical up / symmetry axis)."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def rot_z(a: float) -> np.ndarray:
    """Rotation by angle ``a`` (radians) about z."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (from a random unit quaternion)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def make_pose(R, t) -> np.ndarray:
    """A 4x4 rigid transform from rotation (3, 3) and translation (3,)."""
    R = _as_array(R, "R", (3, 3))
    t = _as_array(t, "t", (3,))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def sim3(R, t, s: float) -> np.ndarray:
    """The 4x4 similarity ``[[s R, t], [0, 1]]``: NOCS's ``sRT`` (canonical -> camera, notebook 01)."""
    if not np.isfinite(s) or s <= 0:
        raise ValueError(f"sim3: scale must be a positive finite number, got {s}")
    T = make_pose(R, t)
    T[:3, :3] *= s
    return T


def sim3_decompose(T) -> tuple[np.ndarray, np.ndarray, float]:
    """Split a similarity ``sRT`` (4x4) into ``(R, t, s)`` with ``s = cbrt(det(sR))``."""
    T = _as_array(T, "T", (4, 4))
    sR = T[:3, :3]
    det = np.linalg.det(sR)
    if det <= 0:
        raise ValueError(f"sim3_decompose: the 3x3 block has det {det:.3g} <= 0 (not a similarity)")
    s = float(np.cbrt(det))
    return sR / s, T[:3, 3].copy(), s


def sim3_inverse(T) -> np.ndarray:
    """Inverse of a 4x4 similarity (or rigid) transform, computed in closed form."""
    R, t, s = sim3_decompose(T)
    inv = np.eye(4)
    inv[:3, :3] = R.T / s
    inv[:3, 3] = -(R.T @ t) / s
    return inv


def compose(*Ts) -> np.ndarray:
    """Product ``T1 @ T2 @ ...`` of 4x4 transforms (apply the right-most first)."""
    out = np.eye(4)
    for i, T in enumerate(Ts):
        out = out @ _as_array(T, f"T[{i}]", (4, 4))
    return out


def transform_points(T, points) -> np.ndarray:
    """Apply a 4x4 transform to points (N, 3)."""
    T = _as_array(T, "T", (4, 4))
    p = _as_array(points, "points", (3,))
    return p @ T[:3, :3].T + T[:3, 3]


def canonical_to_camera(points, R, t, s) -> np.ndarray:
    """``p_cam = R @ (s * p) + t`` for canonical points (N, 3) (the course's central formula)."""
    return transform_points(sim3(R, t, s), points)


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """``T_cam_world`` (4x4) of an OpenCV camera at ``eye`` looking at ``target``.

    ``up`` is the world up direction; the camera's y axis (image down) points away from it.
    """
    eye = _as_array(eye, "eye", (3,))
    target = _as_array(target, "target", (3,))
    up = _as_array(up, "up", (3,))
    z = target - eye
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, up)  # image right = forward x up ... so that y = z x x points down
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_world_cam = np.stack([x, y, z], axis=1)  # columns: camera axes in world
    return sim3_inverse(make_pose(R_world_cam, eye))


# ------------------------------------------------------------------------------------------ rotations
def svd_plus(M) -> np.ndarray:
    """Nearest rotation to a 3x3 matrix (batched ``(..., 3, 3)``): SVD with the determinant fix.

    The paper's "SVD+": ``M = U S V^T  ->  R = U diag(1, 1, det(U V^T)) V^T``. The result is the
    rotation closest to ``M`` in Frobenius norm (notebook 06).
    """
    M = _as_array(M, "M", (3, 3))
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros(M.shape[:-2] + (3, 3))
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return U @ D @ Vt


def up_first_rotation(M, eps: float = 1e-6) -> np.ndarray:
    """The rotation whose up (y) axis is the direction of ``M``'s y column (batched ``(..., 3, 3)``) (notebook 06).

    Then, among the rotations with that up axis, the one closest to ``M`` (largest ``trace(R^T M)``): with
    ``z = x cross y``, ``trace(R^T M) = x . (m_x + y cross m_z) + y . m_y``, so ``x`` is ``m_x + y cross m_z``
    made perpendicular to ``y`` and normalised. Unlike :func:`svd_plus`, which fits all three columns at once
    and so lets errors of the x and z columns tilt the up axis, the up axis is read from its own three numbers
    alone: the network predicts the way an object stands far better than the way it faces (notebook 08).
    Degenerate cases, relative to the size of ``M`` (``eps``): where ``m_x + y cross m_z`` has no part
    perpendicular to ``y``, every turn about the up axis fits equally well and one is picked (the up axis is
    kept); only a matrix without a y column falls back to :func:`svd_plus`. The axes are orthonormalised once
    more at the end, so the result is a rotation to rounding also in float32.
    """
    M = _as_array(M, "M", (3, 3))
    size = np.linalg.norm(M, axis=(-2, -1))[..., None]  # (..., 1)
    y = M[..., :, 1]
    ny = np.linalg.norm(y, axis=-1, keepdims=True)
    y = y / np.where(ny > 0, ny, 1.0)
    x = M[..., :, 0] + np.cross(y, M[..., :, 2])
    x = x - np.sum(x * y, axis=-1, keepdims=True) * y
    nx = np.linalg.norm(x, axis=-1, keepdims=True)
    spare = np.eye(3)[np.argmin(np.abs(y), axis=-1)]  # the basis axis least aligned with y
    x = np.where(nx > eps * size, x, np.cross(y, spare))  # any turn fits: one perpendicular to y
    z = np.cross(x, y)
    z = z / np.linalg.norm(z, axis=-1, keepdims=True).clip(1e-300)
    R = np.stack([np.cross(y, z), y, z], axis=-1)
    bad = (ny[..., 0] <= eps * size[..., 0]) | (size[..., 0] == 0)
    if np.any(bad):
        R[bad] = svd_plus(M[bad])
    return R


def is_rotation(R, atol: float = 1e-6) -> bool:
    """True when ``R`` (3x3) is orthonormal with determinant +1."""
    R = np.asarray(R, dtype=np.float64)
    return bool(np.allclose(R.T @ R, np.eye(3), atol=atol) and abs(np.linalg.det(R) - 1) < atol * 10)


def canonicalize_symmetric_rotation(R) -> np.ndarray:
    """Remove the twist about the canonical y axis from ``R`` (batched ``(..., 3, 3)``) (notebook 01).

    For an object symmetric about y, ``R`` and ``R @ rot_y(b)`` describe the same object for every b,
    so a network cannot be asked to regress one of them. Following the official code's
    ``align_rotation``: with ``a = R00 + R22`` and ``b = R02 - R20``, right-multiply by the y rotation
    whose cosine is ``a/n`` and sine ``-b/n`` (``n = hypot(a, b)``). The result keeps ``R @ y`` and is the
    unique member of the class whose x-z block is symmetric (``R'02 == R'20``).
    """
    R = _as_array(R, "R", (3, 3))
    a = R[..., 0, 0] + R[..., 2, 2]
    b = R[..., 0, 2] - R[..., 2, 0]
    n = np.hypot(a, b)
    n = np.where(n < 1e-12, 1.0, n)
    a = np.where(np.hypot(a, b) < 1e-12, 1.0, a / n)  # degenerate (y flipped by 180): keep R
    b = b / n
    S = np.zeros(R.shape)
    S[..., 0, 0] = a
    S[..., 0, 2] = -b
    S[..., 1, 1] = 1.0
    S[..., 2, 0] = b
    S[..., 2, 2] = a
    return R @ S


def canonicalize_rotation(R, class_id: int) -> np.ndarray:
    """The training target rotation: canonicalised for bottle, bowl and can, unchanged otherwise."""
    if int(class_id) in SYMMETRIC_CLASS_IDS:
        return canonicalize_symmetric_rotation(R)
    return _as_array(R, "R", (3, 3)).copy()


def rotation_error_deg(R1, R2, symmetric: bool = False) -> float:
    """Angle between two rotations in degrees (notebook 01).

    With ``symmetric=True`` only the y axes are compared (the angle between ``R1 @ y`` and ``R2 @ y``),
    which is the NOCS rule for bottle, bowl, can and a mug whose handle is not visible.
    """
    R1 = _as_array(R1, "R1", (3, 3))
    R2 = _as_array(R2, "R2", (3, 3))
    if symmetric:
        y1, y2 = R1[:, 1], R2[:, 1]
        c = float(y1 @ y2 / (np.linalg.norm(y1) * np.linalg.norm(y2)))
    else:
        c = (float(np.trace(R1 @ R2.T)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def up_and_yaw_error_deg(R_pred, R_true) -> tuple[float, float]:
    """A rotation error split in two: the tilt of the up axis and the turn about it, in degrees (notebook 08).

    ``up``: the angle between the two y (up) axes, as ``rotation_error_deg(..., symmetric=True)``. ``yaw``:
    after tilting ``R_pred``'s y axis onto ``R_true``'s by the smallest rotation, what is left is a turn about
    the object's own y axis; its signed angle in (-180, 180]. A pose that stands right but faces the wrong
    way has ``up ~ 0`` and a large ``|yaw|``; for a pure turn ``R_pred = R_true @ rot_y(a)``, ``yaw = a``.
    """
    R_pred = _as_array(R_pred, "R_pred", (3, 3))
    R_true = _as_array(R_true, "R_true", (3, 3))
    if R_pred.ndim != 2 or R_true.ndim != 2:
        raise ValueError("up_and_yaw_error_deg: expects one 3x3 rotation each")
    up = rotation_error_deg(R_pred, R_true, symmetric=True)
    y_p, y_t = R_pred[:, 1] / np.linalg.norm(R_pred[:, 1]), R_true[:, 1] / np.linalg.norm(R_true[:, 1])
    axis = np.cross(y_p, y_t)
    s, c = np.linalg.norm(axis), float(y_p @ y_t)
    if s < 1e-12:  # parallel (nothing to tilt) or opposite (any half turn about a perpendicular axis will do)
        A = np.eye(3) if c > 0 else 2.0 * np.outer(R_pred[:, 0], R_pred[:, 0]) - np.eye(3)
    else:
        k = axis / s
        Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        A = np.eye(3) + s * Kx + (1.0 - c) * Kx @ Kx  # Rodrigues: turns y_p onto y_t
    M = R_true.T @ A @ R_pred  # a rotation about y
    yaw = float(np.degrees(np.arctan2(M[0, 2], M[0, 0])))
    return up, 180.0 if yaw <= -180.0 else yaw


def _facing_angle_rad(R: np.ndarray, t: np.ndarray, undefined: str = "raise") -> np.ndarray:
    """The facing angle (radians, in [-pi, pi]) of checked arrays ``R`` (..., 3, 3) and ``t`` (..., 3).

    Where it is undefined (``t`` zero, or the camera looking along the up axis): a ``ValueError``, or NaN
    with ``undefined="nan"``.
    """
    y = R[..., :, 1] / np.linalg.norm(R[..., :, 1], axis=-1, keepdims=True)
    n_t = np.linalg.norm(t, axis=-1, keepdims=True)
    if undefined == "raise" and np.any(n_t == 0):
        raise ValueError("facing angle: the position t must not be zero")
    v = -t / np.where(n_t > 0, n_t, 1.0)  # towards the camera
    v = v - np.sum(v * y, -1, keepdims=True) * y  # both within the object's horizontal plane
    z = R[..., :, 2] - np.sum(R[..., :, 2] * y, -1, keepdims=True) * y
    bad = (np.linalg.norm(v, axis=-1) < 1e-9) | (np.linalg.norm(z, axis=-1) < 1e-9)
    if undefined == "raise" and np.any(bad):
        raise ValueError("facing angle: the camera looks along the object's up axis (or +z is vertical)")
    a = np.arctan2(np.sum(np.cross(v, z) * y, -1), np.sum(v * z, -1))
    return np.where(bad, np.nan, a)


def facing_angle_deg(R, t) -> float:
    """Which way an upright object faces as seen from the camera, in degrees (notebook 08).

    The angle, about the object's own up (y) axis, from the direction towards the camera to the object's
    front (its canonical +z: a camera's lens, a laptop's open side), in (-180, 180]: 0 when the front faces
    the camera, +-180 when it faces away. ``R`` is the object's rotation in the camera frame, ``t`` its
    position (the camera sits at the origin). The same appearance gives the same angle wherever the object
    stands in the image, which makes it the natural thing to compare between prediction and truth.
    """
    R = _as_array(R, "R", (3, 3))
    t = _as_array(t, "t", (3,))
    if R.ndim != 2 or t.ndim != 1 or not np.linalg.norm(t) > 0:
        raise ValueError("facing_angle_deg: expects one 3x3 rotation and a non-zero position (3,)")
    return float(facing_angles_deg(R, t))


def facing_angles_deg(R, t, undefined: str = "raise") -> np.ndarray:
    """:func:`facing_angle_deg` of many objects at once: ``R`` (..., 3, 3), ``t`` (..., 3) -> degrees (...).

    In (-180, 180]. Where one is undefined (see :func:`facing_angle_deg`): a ``ValueError``, or NaN with
    ``undefined="nan"``.
    """
    if undefined not in ("raise", "nan"):
        raise ValueError(f"facing_angles_deg: undefined must be 'raise' or 'nan', got {undefined!r}")
    R = _as_array(R, "R", (3, 3))
    t = _as_array(t, "t", (3,))
    if t.shape[:-1] != R.shape[:-2]:
        raise ValueError(f"facing_angles_deg: R {R.shape} and t {t.shape} disagree")
    a = np.degrees(_facing_angle_rad(R, t, undefined))
    return np.where(a <= -180.0, a + 360.0, a)


def with_facing_angle(R, t, angle_deg) -> np.ndarray:
    """``R`` turned about the object's own up (y) axis until :func:`facing_angle_deg` ``(R, t)`` is ``angle_deg``.

    ``R @ rot_y(d)`` with ``d = angle_deg - facing_angle_deg(R, t)``: the up axis stays where it is, so only the
    way the object faces changes (the network's classified facing angle replaces the regressed one this way,
    ``inference.Predictor``; notebook 08). Batched too: ``R`` (..., 3, 3), ``t`` (..., 3), ``angle_deg`` (...)
    in one vectorised step. A ``ValueError`` when a facing angle is undefined (see :func:`facing_angle_deg`).
    """
    R = _as_array(R, "R", (3, 3))
    t = _as_array(t, "t", (3,))
    a = np.asarray(angle_deg, dtype=np.float64)
    if t.shape[:-1] != R.shape[:-2] or a.shape != R.shape[:-2]:
        raise ValueError(f"with_facing_angle: R {R.shape}, t {t.shape} and angle_deg {a.shape} disagree")
    d = np.radians(a) - _facing_angle_rad(R, t)
    c, s = np.cos(d), np.sin(d)
    turn = np.zeros(R.shape)
    turn[..., 0, 0], turn[..., 0, 2], turn[..., 1, 1], turn[..., 2, 0], turn[..., 2, 2] = c, s, 1.0, -s, c
    return R @ turn  # rot_y(d) for each


def is_symmetric(class_id: int, handle_visible: bool = True) -> bool:
    """NOCS symmetry rule: bottle, bowl, can always; a mug when its handle is not visible."""
    return int(class_id) in SYMMETRIC_CLASS_IDS or (int(class_id) == MUG_CLASS_ID and not handle_visible)


# ---------------------------------------------------------------------------------------------- boxes
def bbox_diagonal(points) -> np.ndarray:
    """The bounding-box diagonal of each cloud: ``(..., P, 3)`` -> ``(...)`` (notebook 08)."""
    p = np.asarray(points, dtype=np.float64)
    return np.linalg.norm(p.max(axis=-2) - p.min(axis=-2), axis=-1)


def to_unit_diagonal(points, recentre: bool = False) -> np.ndarray:
    """Canonical clouds ``(..., P, 3)`` scaled to unit bounding-box diagonal, the convention of the canonical
    frame (notebook 02); with ``recentre`` also moved so that their bounding box is centred on the origin.

    A decoded cloud comes out a little smaller than its shape (the Chamfer loss pulls its points inside the
    surface, so the extreme corners are thinly covered; notebook 08 measures it, see docs/experiments.md,
    "Decoded clouds scaled to unit diagonal"). Returns an array of the input's shape (float64). A cloud with no
    extent raises ``ValueError``.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim < 2 or p.shape[-1] != 3 or p.shape[-2] < 1 or not np.all(np.isfinite(p)):
        raise ValueError(f"to_unit_diagonal: points must be finite (..., P, 3), got shape {p.shape}")
    lo, hi = p.min(axis=-2, keepdims=True), p.max(axis=-2, keepdims=True)
    diag = bbox_diagonal(p)[..., None, None]  # (..., 1, 1)
    if np.any(diag <= 1e-9):
        raise ValueError("to_unit_diagonal: a cloud has no extent (all its points coincide)")
    if recentre:
        p = p - (lo + hi) / 2.0
    return (p / diag).astype(np.asarray(points).dtype if np.asarray(points).dtype.kind == "f" else np.float64)


def box_corners(size) -> np.ndarray:
    """The 8 corners (8, 3) of an axis-aligned box of extents ``size`` (3,) centred at the origin."""
    size = _as_array(size, "size", (3,))
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    return signs * (size / 2.0)


BOX_EDGES = ((0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7))
