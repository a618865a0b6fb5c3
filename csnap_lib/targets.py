"""Ground-truth maps of the CenterSnap network, computed on the fly from a scene (notebooks ``05`` and ``06``).

A scene (the dict of :func:`csnap_lib.dataset.load_scene`) holds raw ground truth only: poses, scales, class
and shape ids, an instance mask and the clean depth. :func:`build_targets` turns it into the maps the network
is trained on, at the output stride ``R = 8`` (a ``H x W`` image gives ``H/8 x W/8`` cells):

============  =======================  ==========================================================================
key           shape, dtype             meaning
============  =======================  ==========================================================================
``heatmap``   (H/8, W/8) float32       Gaussian centre heatmap in [0, 1], the pixel-wise max over objects
``params``    (141, H/8, W/8) float32  the 141-D vector of the object that owns each cell (0 outside ``mask``)
``mask``      (H/8, W/8) bool          the loss mask: ``heatmap > mask_threshold``
``owner``     (H/8, W/8) int64         index of the owning object inside ``mask``, -1 elsewhere
``weight``    (H/8, W/8) float32       object balance: 1 / (number of cells its owner holds) inside ``mask``, 0
                                       elsewhere, so that every object weighs the same in the 141-D loss
``facing``    (H/8, W/8) float32       the owner's facing angle in degrees (``geometry.facing_angle_deg``) inside
                                       ``mask`` for a camera, laptop or mug; NaN elsewhere (no target)
``semantic``  (H/8, W/8) int64         class id per cell: segmentation, with each centre region set to its class
``depth``     (H/8, W/8) float32       clean depth (m): mean of the valid pixels of the 8x8 block, 0 = none valid
``centres``   (N, 2) float64           ``(u, v)`` pixel of each object's heatmap centre
``sigmas``    (N, 2, 2) float64        each object's Gaussian covariance (px^2)
``has_peak``  (N,) bool                which objects got a peak (category, visible enough, centre in the image)
``cells``     (N, 2) int64             ``(row, col)`` of the cell holding each centre (-1 without a peak)
============  =======================  ==========================================================================

and ``latent_unit`` (a float), the loss unit of the code channels (:func:`latent_unit`).

The shape codes come from the frozen auto-encoder as a ``{shape_id: (128,) code}`` dict (or any callable
``shape_id -> code``) passed in at build time, so retraining the auto-encoder needs no data regeneration.

**Cell geometry.** Cell ``(i, j)`` covers pixels ``[8i, 8i + 8) x [8j, 8j + 8)``; its centre is the pixel
coordinate ``(u, v) = (8j + 3.5, 8i + 3.5)`` (integer pixel coordinates are pixel centres, see ``geometry``).
Gaussians are evaluated at the cell centres, so a peak lands on the cell nearest to the object's centre.

**The 141 channels** (``layout``: ``LATENT``, ``ROTATION``, ``TRANSLATION``, ``SCALE``):
``[0:128]`` shape code, ``[128:137]`` rotation row-major, ``[137:140]`` translation (m), ``[140]`` scale (m).
For bottle, bowl and can the rotation is canonicalised (``geometry.canonicalize_rotation``): their twist
about the symmetry axis is unobservable, so the network is asked for one representative.

Two heatmap rules are implemented (the ``heatmap`` argument):

* ``"scale"`` (default, the paper's "scale-based standard deviation"): an isotropic Gaussian centred at the
  projection of ``t`` (the canonical origin, the bounding-box centre) with
  ``sigma = max(sigma_scale * s * fx / z, min_sigma_px)`` pixels, i.e. proportional to the object's projected
  diameter.
* ``"mask_cov"`` (the official code, ``obb_inputs.py::compute_heatmap_from_mask``): centred at the mean of
  the visible mask pixels, covariance ``0.8 x`` the covariance of the mask pixel coordinates (anisotropic).
"""

from __future__ import annotations

from typing import Callable, Mapping

import numpy as np
import torch

from . import geometry
from .config import MIN_PIXELS_REFERENCE_SIZE, net_config
from .facing import object_angles
from .geometry import NUM_CLASSES
from .layout import CODE_DIM, LATENT, PARAM_DIM, ROTATION, SCALE, TRANSLATION

MASK_COV_CONCENTRATION = 0.8  # the official code's _PEAK_CONCENTRATION
LATENT_UNIT_FRACTION = 0.1  # automatic latent unit: this fraction of the codes' spread
_SPREAD_CACHE: dict = {}  # id(codes) -> (codes, n, spread); holds the dict itself so its id is not reused

Codes = Mapping[int, np.ndarray] | Callable[[int], np.ndarray]


# ---- small pieces -------------------------------------------------------------------------------------
_net = net_config  # a Config, a NetConfig or None -> NetConfig


def check_scene(scene: dict, stride: int = 8) -> tuple[int, int, int]:
    """Check the arrays :func:`build_targets` reads; return ``(H, W, N)`` (notebook 05).

    Raises ``ValueError`` naming the first missing or malformed array.
    """
    if not isinstance(scene, Mapping):
        raise ValueError(f"scene: expected a dict of arrays, got {type(scene).__name__}")
    need = ("depth", "instance_mask", "K", "class_ids", "shape_ids", "T_cam_obj", "scales")
    missing = [k for k in need if k not in scene]
    if missing:
        raise ValueError(f"scene: missing arrays {missing}; expected the keys of dataset.load_scene")
    depth = np.asarray(scene["depth"])
    if depth.ndim != 2:
        raise ValueError(f"scene['depth']: expected (H, W), got {depth.shape}")
    h, w = depth.shape
    if h % stride or w % stride:
        raise ValueError(f"scene: image size {h}x{w} (HxW) is not divisible by the output stride {stride}")
    if np.asarray(scene["instance_mask"]).shape != (h, w):
        raise ValueError(f"scene['instance_mask']: expected {(h, w)}, got {np.asarray(scene['instance_mask']).shape}")
    n = len(np.asarray(scene["class_ids"]))
    for key, tail in (("shape_ids", ()), ("T_cam_obj", (4, 4)), ("scales", ())):
        a = np.asarray(scene[key])
        if a.shape != (n, *tail):
            raise ValueError(f"scene[{key!r}]: expected shape {(n, *tail)} for {n} objects, got {a.shape}")
    if np.asarray(scene["K"]).shape != (3, 3):
        raise ValueError(f"scene['K']: expected (3, 3), got {np.asarray(scene['K']).shape}")
    return h, w, n


def cell_centres(h_out: int, w_out: int, stride: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(u, v)`` of the cell centres of an ``h_out x w_out`` map, each ``(h_out, w_out)``.

    Cell ``(i, j)`` has its centre at ``u = stride * j + (stride - 1) / 2``, ``v = stride * i + (stride - 1) / 2``
    (notebook 05).
    """
    off = (stride - 1) / 2.0
    u = stride * np.arange(w_out, dtype=np.float64) + off
    v = stride * np.arange(h_out, dtype=np.float64) + off
    return np.meshgrid(u, v)  # each (h_out, w_out)


def projected_centres(scene: dict) -> np.ndarray:
    """Pixel ``(u, v)`` of each object's canonical origin, the projection of ``t`` (N, 2) (notebook 05).

    Objects behind the camera (z <= 0) get NaN.
    """
    t = np.asarray(scene["T_cam_obj"], dtype=np.float64)[:, :3, 3]  # (N, 3)
    if len(t) == 0:
        return np.zeros((0, 2))
    uv = np.full((len(t), 2), np.nan)
    front = t[:, 2] > 0
    if np.any(front):
        uv[front] = geometry.project(t[front], scene["K"])
    return uv


def scale_sigmas(scene: dict, sigma_scale: float = 0.25, min_sigma_px: float = 6.0) -> np.ndarray:
    """The paper's scale-based spread: ``sigma = max(sigma_scale * s * fx / z, min_sigma_px)`` pixels (N,).

    ``s * fx / z`` is the object's projected bounding-box diagonal in pixels (notebook 05).
    """
    if sigma_scale <= 0 or min_sigma_px < 0:
        raise ValueError(f"sigma_scale must be > 0 and min_sigma_px >= 0, got {sigma_scale}, {min_sigma_px}")
    s = np.asarray(scene["scales"], dtype=np.float64)
    z = np.asarray(scene["T_cam_obj"], dtype=np.float64)[:, 2, 3]
    fx = float(np.asarray(scene["K"])[0, 0])
    diameter_px = s * fx / np.where(z > 0, z, np.inf)
    return np.maximum(sigma_scale * diameter_px, min_sigma_px)


def mask_gaussians(instance_mask, n_objects: int, concentration: float = MASK_COV_CONCENTRATION):
    """The official rule: per object, the mean ``(u, v)`` and ``concentration x`` covariance of its mask pixels.

    Returns ``(centres (N, 2), covariances (N, 2, 2))``; objects with fewer than 3 pixels get NaN
    (notebook 05). A quarter-pixel variance is added on the diagonal so thin masks stay invertible.
    """
    m = np.asarray(instance_mask)
    centres = np.full((n_objects, 2), np.nan)
    covs = np.full((n_objects, 2, 2), np.nan)
    v, u = np.nonzero(m > 0)
    ids = m[v, u].astype(np.int64) - 1
    for k in range(n_objects):
        sel = ids == k
        if np.count_nonzero(sel) < 3:
            continue
        uv = np.stack([u[sel], v[sel]], axis=0).astype(np.float64)  # (2, n)
        centres[k] = uv.mean(axis=1)
        covs[k] = concentration * np.cov(uv) + 0.25 * np.eye(2)
    return centres, covs


def gaussian_maps(centres, covariances, h_out: int, w_out: int, stride: int = 8) -> np.ndarray:
    """Each object's Gaussian ``exp(-d^T S^-1 d / 2)`` at the cell centres: ``(N, h_out, w_out)`` (notebook 05).

    ``centres`` (N, 2) are pixels ``(u, v)``, ``covariances`` (N, 2, 2) in px^2 (``sigma^2 I`` for the
    isotropic rule). The value is exactly 1 at the centre itself.
    """
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    S = np.asarray(covariances, dtype=np.float64).reshape(-1, 2, 2)
    if len(c) != len(S):
        raise ValueError(f"gaussian_maps: {len(c)} centres but {len(S)} covariances")
    u, v = cell_centres(h_out, w_out, stride)
    out = np.zeros((len(c), h_out, w_out), dtype=np.float64)
    for k in range(len(c)):
        if not (np.all(np.isfinite(c[k])) and np.all(np.isfinite(S[k]))):
            continue
        d = np.stack([u - c[k, 0], v - c[k, 1]], axis=-1)  # (h, w, 2)
        Sinv = np.linalg.inv(S[k])
        m2 = np.einsum("hwi,ij,hwj->hw", d, Sinv, d)  # squared Mahalanobis distance
        out[k] = np.exp(-0.5 * m2)
    return out


def lookup_codes(codes: Codes, shape_ids, wanted=None) -> np.ndarray:
    """Shape codes ``(N, 128)`` float32 for ``shape_ids``, from a dict or a callable (notebook 06).

    Only the objects with ``wanted[k]`` true are looked up (others get zeros); a missing code raises a
    ``ValueError`` naming the shape id.
    """
    ids = np.asarray(shape_ids, dtype=np.int64)
    wanted = np.ones(len(ids), bool) if wanted is None else np.asarray(wanted, dtype=bool)
    out = np.zeros((len(ids), CODE_DIM), dtype=np.float32)
    for k in np.nonzero(wanted)[0]:
        sid = int(ids[k])
        if callable(codes):
            z = codes(sid)
        else:
            if sid not in codes:
                raise ValueError(f"no shape code for shape_id {sid} (object {k}); the codes hold "
                                 f"{len(codes)} ids -- were they computed for this split?")
            z = codes[sid]
        z = np.asarray(z, dtype=np.float32).reshape(-1)
        if z.shape != (CODE_DIM,) or not np.all(np.isfinite(z)):
            raise ValueError(f"shape code of {sid}: expected {CODE_DIM} finite numbers, got shape {z.shape}")
        out[k] = z
    return out


def param_vectors(scene: dict, codes: Codes, wanted=None) -> np.ndarray:
    """The 141-D target vector of each object ``(N, 141)`` float32 (notebook 06).

    ``[code (128), R row-major (9, canonicalised for bottle/bowl/can), t (3, m), s (1, m)]``.
    """
    T = np.asarray(scene["T_cam_obj"], dtype=np.float64)
    cls = np.asarray(scene["class_ids"], dtype=np.int64)
    n = len(cls)
    out = np.zeros((n, PARAM_DIM), dtype=np.float32)
    out[:, LATENT] = lookup_codes(codes, scene["shape_ids"], wanted)
    for k in range(n):
        out[k, ROTATION] = geometry.canonicalize_rotation(T[k, :3, :3], cls[k]).reshape(9)  # row-major
        out[k, TRANSLATION] = T[k, :3, 3]
        out[k, SCALE] = float(np.asarray(scene["scales"])[k])
    return out


def min_pixels_at(min_visible_pixels: int, h: int, w: int) -> int:
    """``min_visible_pixels`` (given at ``config.MIN_PIXELS_REFERENCE_SIZE``) scaled to an ``h x w`` image, at least 1."""
    ref_h, ref_w = MIN_PIXELS_REFERENCE_SIZE
    return max(1, int(round(min_visible_pixels * h * w / (ref_h * ref_w))))


def block_mean_depth(depth, stride: int = 8) -> np.ndarray:
    """Clean depth at the output stride: mean of each block's valid (> 0) pixels, 0 where none (notebook 06)."""
    d = np.asarray(depth, dtype=np.float32)
    h, w = d.shape
    blocks = d.reshape(h // stride, stride, w // stride, stride)  # (h/8, 8, w/8, 8)
    valid = blocks > 0
    count = valid.sum(axis=(1, 3))
    total = np.where(valid, blocks, 0).sum(axis=(1, 3))
    return np.where(count > 0, total / np.maximum(count, 1), 0).astype(np.float32)


def block_mode_labels(labels, n_labels: int, stride: int = 8) -> np.ndarray:
    """The most frequent label of each ``stride x stride`` block (ties: the smaller label) ``(h/8, w/8)``."""
    lab = np.asarray(labels).astype(np.int64)
    h, w = lab.shape
    ho, wo = h // stride, w // stride
    if lab.min(initial=0) < 0 or lab.max(initial=0) >= n_labels:
        raise ValueError(f"block_mode_labels: labels must lie in [0, {n_labels}), got [{lab.min()}, {lab.max()}]")
    rows = np.arange(h) // stride
    cols = np.arange(w) // stride
    block = rows[:, None] * wo + cols[None, :]  # (h, w) index of each pixel's block
    counts = np.bincount((block * n_labels + lab).ravel(), minlength=ho * wo * n_labels)
    return counts.reshape(ho, wo, n_labels).argmax(axis=-1).astype(np.int64)  # ties: the smaller label


# ---- the whole target ----------------------------------------------------------------------------------
def heatmap_targets(scene: dict, cfg=None, *, heatmap: str | None = None, stride: int | None = None,
                    sigma_scale: float | None = None, min_sigma_px: float | None = None,
                    mask_threshold: float | None = None, min_visible_pixels: int | None = None) -> dict:
    """The centre heatmap of a scene and what hangs on it, without shape codes (notebook 05).

    Returns ``heatmap``, ``mask``, ``owner``, ``centres``, ``sigmas``, ``has_peak`` and ``cells`` (see the
    module docstring). Settings default to ``cfg.net`` (a ``Config``, a ``NetConfig`` or ``None`` for the
    defaults); keyword arguments override single ones.

    An object gets a heatmap peak when it is a category object (class 1-6; distractors are background),
    has at least ``min_visible_pixels`` visible pixels (scaled from ``config.MIN_PIXELS_REFERENCE_SIZE`` to this image size) and its
    centre lies inside the image. Objects without a peak own no cell.
    """
    net = _net(cfg)
    stride = net.output_stride if stride is None else int(stride)
    heatmap = net.heatmap_mode if heatmap is None else heatmap
    sigma_scale = net.heatmap_sigma_scale if sigma_scale is None else sigma_scale
    min_sigma_px = net.heatmap_min_sigma_px if min_sigma_px is None else min_sigma_px
    mask_threshold = net.mask_threshold if mask_threshold is None else mask_threshold
    min_visible_pixels = net.min_visible_pixels if min_visible_pixels is None else min_visible_pixels
    if heatmap not in ("scale", "mask_cov"):
        raise ValueError(f"heatmap must be 'scale' or 'mask_cov', got {heatmap!r}")
    h, w, n = check_scene(scene, stride)
    ho, wo = h // stride, w // stride
    cls = np.asarray(scene["class_ids"], dtype=np.int64)
    inst = np.asarray(scene["instance_mask"]).astype(np.int64)

    # which objects get a peak
    visible = np.bincount(inst[inst > 0] - 1, minlength=n)[:n] if n else np.zeros(0, np.int64)
    if heatmap == "scale":
        centres = projected_centres(scene)
        sig = scale_sigmas(scene, sigma_scale, min_sigma_px)
        covs = sig[:, None, None] ** 2 * np.eye(2)  # (N, 2, 2)
    else:
        centres, covs = mask_gaussians(inst, n)
    inside = np.all(np.isfinite(centres), axis=1)
    inside &= (centres[:, 0] >= -0.5) & (centres[:, 0] < w - 0.5) & (centres[:, 1] >= -0.5) & (centres[:, 1] < h - 0.5)
    has_peak = (cls > 0) & (visible >= min_pixels_at(min_visible_pixels, h, w)) & inside

    # heatmap (max over objects) and ownership (argmax over objects)
    g = gaussian_maps(centres[has_peak], covs[has_peak], ho, wo, stride)  # (P, ho, wo)
    peak_ids = np.nonzero(has_peak)[0]
    if len(peak_ids):
        heat = g.max(axis=0)
        owner_all = peak_ids[g.argmax(axis=0)]
    else:
        heat = np.zeros((ho, wo))
        owner_all = np.full((ho, wo), -1)
    mask = heat > mask_threshold
    cells = np.full((n, 2), -1, dtype=np.int64)
    if np.any(has_peak):
        cells[has_peak] = np.floor((centres[has_peak, ::-1] + 0.5) / stride).astype(np.int64)  # (row, col)
    return {
        "heatmap": heat.astype(np.float32),
        "mask": mask,
        "owner": np.where(mask, owner_all, -1).astype(np.int64),
        "centres": centres,
        "sigmas": covs,
        "has_peak": has_peak,
        "cells": cells,
    }


def build_targets(scene: dict, codes: Codes, cfg=None, **settings) -> dict:
    """All ground-truth maps of one scene at the output stride (see the module docstring) (notebooks 05, 06).

    ``codes`` maps ``shape_id -> (128,)`` (dict or callable). The heatmap and its settings (keyword
    arguments ``heatmap``, ``stride``, ``sigma_scale``, ``min_sigma_px``, ``mask_threshold``,
    ``min_visible_pixels``) are those of :func:`heatmap_targets`. Objects without a peak still count in the
    ``semantic`` segmentation with their visible pixels.
    """
    net = _net(cfg)
    out = heatmap_targets(scene, net, **settings)
    stride = int(settings.get("stride") or net.output_stride)
    mask, owner, has_peak = out["mask"], out["owner"], out["has_peak"]
    cls = np.asarray(scene["class_ids"], dtype=np.int64)
    inst = np.asarray(scene["instance_mask"]).astype(np.int64)

    # the 141-D maps: each masked cell holds its owner's vector
    vectors = param_vectors(scene, codes, wanted=has_peak)  # (N, 141)
    params = np.zeros((PARAM_DIM, *mask.shape), dtype=np.float32)
    if np.any(mask):
        params[:, mask] = vectors[owner[mask]].T  # (141, n_masked)

    # semantic: block-wise segmentation (distractors are background), centre regions get their class
    cls_of_label = np.concatenate([[0], cls]).astype(np.int64)  # instance label -> class id
    semantic = block_mode_labels(cls_of_label[inst], NUM_CLASSES, stride)
    semantic[mask] = cls[owner[mask]]

    # object balance: a laptop owns ~180 cells of the course grid, a mug ~20; 1/count gives each object the
    # same total weight in the loss of the 141 channels (losses.masked_huber_loss, NetConfig.balance_objects)
    weight = np.zeros(mask.shape, dtype=np.float32)
    if np.any(mask):
        counts = np.bincount(owner[mask], minlength=len(cls))
        weight[mask] = 1.0 / counts[owner[mask]]

    # the facing angle of cameras, laptops and mugs (classified by the network into NetConfig.facing_bins bins)
    facing = np.full(mask.shape, np.nan, dtype=np.float32)
    angles = object_angles(scene)
    if np.any(mask):
        facing[mask] = angles[owner[mask]]

    out.update(params=params, semantic=semantic, depth=block_mean_depth(scene["depth"], stride),
               latent_unit=latent_unit(codes, net), weight=weight, facing=facing)
    return out


def toy_scene(rng: np.random.Generator, width: int = 320, height: int = 240, class_ids=(1, 2, 3, 4, 5, 6),
              min_separation: float = 3.0, z_range=(0.6, 1.2), scale_range=(0.12, 0.3)) -> dict:
    """A hand-made scene dict (no renderer): objects as discs at known poses, for tests and demos (notebook 05).

    Each object has a random rotation, scale and depth; its mask is a disc of radius ``0.3 s fx / z`` around
    the projection of ``t``, drawn far to near, on a flat background at 1.6 m. Centres are at least
    ``min_separation`` scale-based sigmas apart, so every object has its own heatmap peak. Class 0 entries are
    distractors. Keys and dtypes follow ``dataset.load_scene`` (except ``T_cam_world``, which is left out).
    """
    K = geometry.intrinsics(width, height)
    cls = np.asarray(class_ids, dtype=np.int64)
    n = len(cls)
    fx = K[0, 0]
    T = np.zeros((n, 4, 4))
    scales = rng.uniform(*scale_range, size=n)
    placed: list[tuple[float, float, float]] = []  # (u, v, sigma)
    for k in range(n):
        for _ in range(1000):
            z = rng.uniform(*z_range)
            sigma = 0.25 * scales[k] * fx / z
            u = rng.uniform(0.1 * width, 0.9 * width)
            v = rng.uniform(0.1 * height, 0.9 * height)
            if all(np.hypot(u - pu, v - pv) > min_separation * max(sigma, ps) for pu, pv, ps in placed):
                break
        else:
            raise ValueError(f"toy_scene: cannot place {n} objects {min_separation} sigmas apart in {width}x{height}")
        placed.append((u, v, sigma))
        t = geometry.backproject_pixels(np.array([u, v]), z, K)
        T[k] = geometry.make_pose(geometry.random_rotation(rng), t)
    sizes = rng.uniform(0.3, 1.0, size=(n, 3))
    sizes /= np.linalg.norm(sizes, axis=1, keepdims=True)  # unit diagonal
    vv, uu = np.mgrid[0:height, 0:width]
    inst = np.zeros((height, width), dtype=np.int16)
    depth = np.full((height, width), 1.6, dtype=np.float32)
    rgb = np.full((height, width, 3), 200, dtype=np.uint8)
    for k in np.argsort(-T[:, 2, 3]):  # far to near: nearer discs occlude farther ones
        u, v, _ = placed[k]
        z = T[k, 2, 3]
        disc = (uu - u) ** 2 + (vv - v) ** 2 <= (0.3 * scales[k] * fx / z) ** 2
        inst[disc] = k + 1
        depth[disc] = z
        rgb[disc] = rng.integers(0, 255, size=3, dtype=np.uint8)
    visible = np.bincount(inst[inst > 0].astype(np.int64) - 1, minlength=n)[:n]
    return {
        "rgb": rgb, "depth": depth, "instance_mask": inst, "K": K, "class_ids": cls,
        "shape_ids": cls * 10000 + np.arange(n, dtype=np.int64), "T_cam_obj": T, "scales": scales,
        "sizes": sizes, "handle_visible": np.ones(n, bool), "visible_pixels": visible.astype(np.int64),
    }


def random_codes(shape_ids, rng: np.random.Generator, spread: float = 1.0) -> dict:
    """Random stand-in shape codes ``{shape_id: (128,) float32}`` for tests and demos (notebook 06)."""
    return {int(s): (spread * rng.standard_normal(CODE_DIM)).astype(np.float32) for s in np.unique(shape_ids)}


def code_spread(codes: Mapping[int, np.ndarray]) -> float:
    """Root-mean-square deviation of the codes from their mean, per dimension: the natural size of a code error.

    The automatic loss unit of the code channels is a tenth of it (:func:`latent_unit`, notebook 06).
    """
    Z = np.stack([np.asarray(z, dtype=np.float64) for z in codes.values()])  # (n, 128)
    return float(np.sqrt(((Z - Z.mean(axis=0)) ** 2).mean()))


def latent_unit(codes: Codes, cfg=None) -> float:
    """The loss unit of the 128 code channels (notebook 06).

    ``NetConfig.latent_unit`` when it is positive; when it is 0 (the default), a tenth of the codes' spread
    (:func:`code_spread`): the codes of a trained auto-encoder sit wherever its training put them (their
    scale is not fixed), and an error of one unit then means "a tenth of the way to a typical other shape".
    Computed once per codes dict.
    """
    net = _net(cfg)
    if net.latent_unit > 0:
        return float(net.latent_unit)
    if not isinstance(codes, Mapping):
        raise ValueError("latent_unit: with NetConfig.latent_unit = 0 (automatic) the codes must be a dict "
                         "(their spread sets the unit); pass a dict or set latent_unit > 0")
    hit = _SPREAD_CACHE.get(id(codes))
    if hit is None or hit[0] is not codes or hit[1] != len(codes):
        if len(_SPREAD_CACHE) >= 8:
            _SPREAD_CACHE.clear()
        hit = (codes, len(codes), code_spread(codes))
        _SPREAD_CACHE[id(codes)] = hit
    if not hit[2] > 0:
        raise ValueError(f"latent_unit: the {len(codes)} codes do not vary (spread {hit[2]}); set "
                         f"NetConfig.latent_unit > 0")
    return LATENT_UNIT_FRACTION * hit[2]


def stack_targets(targets: list[dict], device=None) -> dict:
    """Batch a list of :func:`build_targets` dicts into torch tensors for the loss (notebook 06).

    Returns ``heatmap (B, 1, h, w)``, ``params (B, 141, h, w)``, ``mask (B, 1, h, w)`` bool,
    ``depth (B, 1, h, w)``, ``semantic (B, h, w)`` int64 and, when the dicts hold them, ``weight (B, 1, h, w)``,
    ``facing (B, h, w)`` (degrees, NaN = no target) and ``latent_unit (B,)``.
    """
    if not targets:
        raise ValueError("stack_targets: expected a non-empty list of target dicts")

    def stack(key, dtype):
        return torch.from_numpy(np.stack([t[key] for t in targets])).to(device=device, dtype=dtype)

    out = {
        "heatmap": stack("heatmap", torch.float32).unsqueeze(1),  # (B, 1, h, w)
        "params": stack("params", torch.float32),  # (B, 141, h, w)
        "mask": stack("mask", torch.bool).unsqueeze(1),  # (B, 1, h, w)
        "depth": stack("depth", torch.float32).unsqueeze(1),  # (B, 1, h, w)
        "semantic": stack("semantic", torch.int64),  # (B, h, w)
    }
    if all("weight" in t for t in targets):
        out["weight"] = stack("weight", torch.float32).unsqueeze(1)  # (B, 1, h, w)
    if all("facing" in t for t in targets):
        out["facing"] = stack("facing", torch.float32)  # (B, h, w) degrees, NaN = no target
    if all("latent_unit" in t for t in targets):
        out["latent_unit"] = torch.tensor([float(t["latent_unit"]) for t in targets], device=device)  # (B,)
    return out
