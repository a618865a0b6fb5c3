"""From output maps to objects: peaks, the vectors under them, SVD+ and the class (notebooks ``05``-``06``).

Paper Sec. III-D: "we perform peak detection [...] on the heatmap output to get detected centerpoints for each
object [...] We perform non-maximum suppression on the detected heatmap maximas using a 3x3 max-pooling [...]
Lastly, we directly sample the object-centric 3D parameter map of each object [...] at the predicted center
location." The primitives here do exactly that on the stride-8 maps of ``models.centersnap``:

* :func:`extract_peaks` -- cells that equal the maximum of their 3x3 neighbourhood and exceed a threshold;
* :func:`read_vectors` -- the 141-D vector (or any map's channels) at each peak cell;
* :func:`split_params` -- code, rotation (projected onto SO(3) by :func:`svd_plus_torch`, or
  :func:`up_first_torch`), translation, scale;
* :func:`peak_classes` -- the category from the semantic head at each peak; :func:`peak_background` its
  background probability.

:class:`Predictor` puts them together (with the course's facing bins of ``facing``). Matching detections to
the ground truth is evaluation: ``evaluate.match_detections``.

Paper vs. code: the official inference (``inference/inference_real.py``) runs skimage ``peak_local_max`` on a
full-resolution heatmap (a 21x21 window, threshold 0.5, peaks sorted by distance to the image corner) and uses
the 9 rotation numbers as they are, with no SVD. The course follows the paper: 3x3 max-pool NMS on the
stride-8 heatmap, peaks sorted by score, SVD+ on the rotation (and, by default in :class:`Predictor`, the
course's "up first" reading of the same 9 numbers, better for cameras, laptops and mugs: see
docs/experiments.md, "Rotation read up first").
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from . import geometry, weights
from .config import preset
from .facing import FACING_MODES, angles_from_logits, turn_rotations
from .layout import LATENT, PARAM_DIM, ROTATION, SCALE, TRANSLATION
from .models.centersnap import autocast_context, default_device, inference_model
from .quantize import choose_precision, finetuned_file, int8_model
from .rgbd_input import DEPTH_MEDIAN_RANGE_M as DEPTH_MEDIAN_RANGE_M  # re-exported: the input checks
from .rgbd_input import _resize, check_rgbd

TRANSLATION_MODES = ("peak", "regressed")
ROTATION_MODES = ("up_first", "svd")
SCORE_MODES = ("heatmap_class", "heatmap")  # a detection's confidence: the peak times its class probability, or the peak


def _as_2d_tensor(x, name: str) -> torch.Tensor:
    t = torch.as_tensor(x).detach()
    while t.ndim > 2 and t.shape[0] == 1:
        t = t[0]
    if t.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D map (h, w) (or with leading 1-sized axes), got {tuple(t.shape)}")
    if not torch.is_floating_point(t):
        t = t.float()
    return t.float().cpu()


def _as_chw(x, name: str) -> torch.Tensor:
    t = torch.as_tensor(x).detach()
    if t.ndim == 4 and t.shape[0] == 1:
        t = t[0]
    if t.ndim != 3:
        raise ValueError(f"{name}: expected a map (C, h, w) (or (1, C, h, w)), got {tuple(t.shape)}")
    return t.float().cpu()


def cell_to_pixel(rows, cols, stride: int = 8) -> np.ndarray:
    """Pixel ``(u, v)`` of cell centres ``(rows, cols)`` at ``stride``: ``u = stride * col + (stride - 1) / 2``.

    Returns ``(K, 2)`` (notebook 05); the inverse of the cell geometry of ``targets.cell_centres``.
    """
    r = np.asarray(rows, dtype=np.float64).reshape(-1)
    c = np.asarray(cols, dtype=np.float64).reshape(-1)
    off = (stride - 1) / 2.0
    return np.stack([stride * c + off, stride * r + off], axis=-1)


def extract_peaks(heatmap, threshold: float = 0.3, nms_kernel: int = 3, max_peaks: int = 100) -> list:
    """Peaks of a heatmap ``(h, w)``: list of ``(row, col, score)`` sorted by score, highest first (notebook 05).

    A cell is a peak when it equals the maximum over its ``nms_kernel x nms_kernel`` neighbourhood (max-pool
    non-maximum suppression, cells outside the map do not count) and its value is strictly above
    ``threshold``. Plateaus (equal neighbours) keep one cell: a peak within the kernel radius of a
    higher-ranked kept peak is dropped. At most ``max_peaks`` peaks are returned. Accepts numpy or torch,
    optionally with leading axes of size 1.
    """
    if nms_kernel < 1 or nms_kernel % 2 == 0:
        raise ValueError(f"nms_kernel must be a positive odd number, got {nms_kernel}")
    if max_peaks < 1:
        raise ValueError(f"max_peaks must be >= 1, got {max_peaks}")
    h = _as_2d_tensor(heatmap, "heatmap")
    if not torch.isfinite(h).all():
        raise ValueError("extract_peaks: heatmap contains NaN or inf")
    hmax = F.max_pool2d(h[None, None], nms_kernel, stride=1, padding=nms_kernel // 2)[0, 0]  # (h, w)
    keep = (h == hmax) & (h > threshold)
    rows, cols = torch.nonzero(keep, as_tuple=True)
    scores = h[rows, cols]
    order = torch.argsort(scores, descending=True, stable=True)
    radius = nms_kernel // 2
    peaks: list = []
    for i in order.tolist():
        r, c = int(rows[i]), int(cols[i])
        if any(abs(r - pr) <= radius and abs(c - pc) <= radius for pr, pc, _ in peaks):
            continue  # a plateau neighbour of a kept peak
        peaks.append((r, c, float(scores[i])))
        if len(peaks) >= max_peaks:
            break
    return peaks


def subcell_offsets(heatmap, peaks) -> np.ndarray:
    """Sub-cell position of each peak: ``(K, 2)`` offsets ``(d_row, d_col)`` in cells, each in [-0.5, 0.5].

    A parabola through the peak cell and its two neighbours along each axis, vertex taken as the offset (the
    usual sub-pixel refinement of a sampled maximum); 0 on the map border or a flat neighbourhood (notebook 08).
    """
    h = _as_2d_tensor(heatmap, "heatmap").double().numpy()
    out = np.zeros((len(peaks), 2))
    H, W = h.shape
    for k, p in enumerate(peaks):
        r, c = int(p[0]), int(p[1])
        for axis, (lo, hi) in enumerate((((r - 1, c), (r + 1, c)), ((r, c - 1), (r, c + 1)))):
            if not (0 <= lo[0] < H and 0 <= lo[1] < W and 0 <= hi[0] < H and 0 <= hi[1] < W):
                continue
            a, b, cc = h[lo], h[r, c], h[hi]
            den = a - 2.0 * b + cc
            if den < -1e-12:  # a proper maximum
                out[k, axis] = float(np.clip(0.5 * (a - cc) / den, -0.5, 0.5))
    return out


def _peak_index(peaks, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    rc = [(int(p[0]), int(p[1])) for p in peaks]
    for r, c in rc:
        if not (0 <= r < h and 0 <= c < w):
            raise ValueError(f"peak ({r}, {c}) lies outside the {h}x{w} map")
    rows = torch.tensor([r for r, _ in rc], dtype=torch.long)
    cols = torch.tensor([c for _, c in rc], dtype=torch.long)
    return rows, cols


def read_vectors(maps, peaks) -> np.ndarray:
    """The channels of ``maps`` ``(C, h, w)`` at each peak cell: ``(K, C)`` float32 (notebook 06).

    ``peaks`` are ``(row, col, ...)`` tuples as :func:`extract_peaks` returns; nearest cell, no interpolation.
    """
    m = _as_chw(maps, "maps")
    rows, cols = _peak_index(peaks, m.shape[1], m.shape[2])
    return m[:, rows, cols].T.contiguous().numpy()  # (K, C)


def _matrices33(M, name: str) -> torch.Tensor:
    """``M`` as a float32 (float64 stays float64) tensor of 3x3 matrices ``(..., 3, 3)``, finite, or a ValueError."""
    M = torch.as_tensor(M)
    if M.ndim < 2 or M.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected (..., 3, 3), got {tuple(M.shape)}")
    if M.dtype != torch.float64:
        M = M.float()
    if not torch.isfinite(M).all():
        raise ValueError(f"{name}: input contains NaN or inf")
    return M


def svd_plus_torch(M: torch.Tensor) -> torch.Tensor:
    r"""The paper's SVD+: the rotation nearest to each 3x3 matrix ``(..., 3, 3)`` (notebook 06).

    .. math:: \operatorname{SVD}^+(M) = U \operatorname{diag}(1, 1, \det(U V^T)) V^T, \quad M = U \Sigma V^T

    Computed in float32 (float64 stays float64); the same as ``geometry.svd_plus`` in numpy.
    """
    M = _matrices33(M, "svd_plus_torch")
    U, _, Vh = torch.linalg.svd(M)
    d = torch.sign(torch.linalg.det(U @ Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.ones(M.shape[:-1], dtype=M.dtype, device=M.device)  # (..., 3)
    D[..., 2] = d
    return (U * D.unsqueeze(-2)) @ Vh  # U diag(D) V^T


def up_first_torch(M: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """``geometry.up_first_rotation`` in torch ``(..., 3, 3)``: the up axis from the y column, then the closest turn.

    Computed in float32 (float64 stays float64); degenerate cases as there (a matrix without a y column falls
    back to :func:`svd_plus_torch`).
    """
    M = _matrices33(M, "up_first_torch")
    size = torch.linalg.matrix_norm(M)[..., None]  # (..., 1) Frobenius
    y = M[..., :, 1]
    ny = y.norm(dim=-1, keepdim=True)
    y = y / torch.where(ny > 0, ny, torch.ones_like(ny))
    x = M[..., :, 0] + torch.linalg.cross(y, M[..., :, 2], dim=-1)
    x = x - (x * y).sum(-1, keepdim=True) * y
    nx = x.norm(dim=-1, keepdim=True)
    spare = torch.eye(3, dtype=M.dtype, device=M.device)[y.abs().argmin(dim=-1)]  # least aligned with y
    x = torch.where(nx > eps * size, x, torch.linalg.cross(y, spare, dim=-1))  # any turn fits: one perpendicular
    z = torch.linalg.cross(x, y, dim=-1)
    z = z / z.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    R = torch.stack([torch.linalg.cross(y, z, dim=-1), y, z], dim=-1)
    bad = (ny[..., 0] <= eps * size[..., 0]) | (size[..., 0] == 0)
    if bad.any():
        R[bad] = svd_plus_torch(M[bad])
    return R


def split_params(vec, rotation: str = "svd") -> tuple:
    """Split 141-D vectors ``(..., 141)`` into ``(code (..., 128), R (..., 3, 3), t (..., 3), s (...))`` (notebook 06).

    ``R`` is the rotation nearest the 9 rotation numbers (row-major): ``rotation="svd"`` (default, the paper's
    SVD+, :func:`svd_plus_torch`) or ``"up_first"`` (:func:`up_first_torch`: the up axis from its own three
    numbers, then the closest turn about it; what :class:`Predictor` uses by default). Numpy in, numpy out;
    torch in, torch out.
    """
    if rotation not in ROTATION_MODES:
        raise ValueError(f"rotation must be one of {ROTATION_MODES}, got {rotation!r}")
    is_numpy = not isinstance(vec, torch.Tensor)
    v = torch.as_tensor(np.asarray(vec) if is_numpy else vec)
    if v.shape[-1:] != (PARAM_DIM,):
        raise ValueError(f"split_params: expected vectors (..., {PARAM_DIM}), got {tuple(v.shape)}")
    if v.dtype != torch.float64:
        v = v.float()
    code = v[..., LATENT]
    M = v[..., ROTATION].reshape(*v.shape[:-1], 3, 3)  # (..., 3, 3) row-major
    R = svd_plus_torch(M) if rotation == "svd" else up_first_torch(M)
    t = v[..., TRANSLATION]
    s = v[..., SCALE][..., 0]
    out = (code, R, t, s)
    return tuple(x.detach().cpu().numpy() for x in out) if is_numpy else out


def _peak_probabilities(semantic_logits, peaks) -> torch.Tensor:
    """The semantic head's class probabilities (K, 7) at each peak of the logits ``(7, h, w)``."""
    logits = _as_chw(semantic_logits, "semantic_logits")
    if not peaks:
        return torch.zeros(0, logits.shape[0])
    rows, cols = _peak_index(peaks, logits.shape[1], logits.shape[2])
    return torch.softmax(logits[:, rows, cols].T, dim=1)  # (K, 7)


def peak_classes(semantic_logits, peaks, exclude_background: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Class id and probability at each peak from the semantic logits ``(7, h, w)`` (notebook 06).

    ``(class_ids (K,) int64, scores (K,) float32)``: softmax over the 7 classes at the peak cell, then the most
    likely class -- among the 6 categories when ``exclude_background`` (a detected centre is an object; its
    background probability is then simply not considered).
    """
    prob = _peak_probabilities(semantic_logits, peaks)
    if not peaks:
        return np.zeros(0, np.int64), np.zeros(0, np.float32)
    start = 1 if exclude_background else 0
    score, idx = prob[:, start:].max(dim=1)
    return (idx + start).numpy().astype(np.int64), score.numpy().astype(np.float32)


def peak_background(semantic_logits, peaks) -> np.ndarray:
    """The semantic head's background probability (K,) float32 at each peak of the logits ``(7, h, w)``.

    A peak on a distractor (class 0 in the scenes, background for the semantic head) may be recognised by it
    (``Predictor(max_background=...)``; notebook 09).
    """
    return _peak_probabilities(semantic_logits, peaks)[:, 0].numpy().astype(np.float32)


# ---- full prediction ---------------------------------------------------------------------------------
# ``predict`` (paper Sec. III-D; notebook 08): one forward pass, peaks, and at each peak the class, score, rotation
# (read up first, or SVD+), translation, scale and shape code; the code decoded to canonical points by the frozen
# auto-encoder; the points put in the camera frame (p_cam = R (s p) + t); the object's 3D box and size from the
# decoded points and the scale.


@dataclass
class Detection:
    """One detected object (a plain record; all arrays numpy, metres, camera frame) (notebook 08).

    ``class_id``/``class_name`` (NOCS ids, from the semantic head), ``score`` (the confidence the evaluation
    ranks by: the heatmap peak value times ``class_score`` or the peak alone, as ``Predictor.score`` says),
    ``class_score`` (the semantic head's probability of the class),
    ``pixel`` ``(u, v)`` of the peak cell centre in the input image, ``R`` (3, 3) rotation (read as
    ``Predictor.rotation`` says), ``t`` (3,) translation (m), ``s`` metric scale (bounding-box diagonal, m),
    ``code`` (128,) shape code, ``points_canon`` (P, 3) decoded canonical points, ``points_cam`` (P, 3) the same
    in the camera frame, ``size`` (3,) canonical box extents ``2 max |p|`` (the NOCS convention), ``box_cam``
    (8, 3) box corners in the camera frame. ``sRT`` is the 4x4 ``[[s R, t], [0, 1]]`` the NOCS evaluation
    expects.
    """

    class_id: int
    class_name: str
    score: float
    class_score: float
    pixel: np.ndarray
    R: np.ndarray
    t: np.ndarray
    s: float
    code: np.ndarray
    points_canon: np.ndarray
    points_cam: np.ndarray
    size: np.ndarray
    box_cam: np.ndarray
    extras: dict = field(default_factory=dict)

    @property
    def sRT(self) -> np.ndarray:
        """The 4x4 ``[[s R, t], [0, 1]]`` of the NOCS evaluation."""
        return geometry.sim3(self.R, self.t, max(float(self.s), 1e-6))

    @property
    def metric_size(self) -> np.ndarray:
        """Box extents in metres (``s * size``)."""
        return float(self.s) * self.size


class Predictor:
    """The trained network and shape decoder, ready to turn RGB-D images into :class:`Detection` lists.

    ``Predictor(model, autoencoder, cfg)``; :meth:`from_cache` loads the cached weights of a preset.
    The network runs at the resolution it was trained at (``cfg.image_size``): other image sizes are resized
    to it, with the intrinsics scaled the same way, and the detections are reported in the input's pixels.

    ``translation``: ``"regressed"`` takes the three translation channels at the peak as they are (the paper);
    ``"peak"`` (default) keeps the regressed depth ``t_z`` (metres) but places the centre on the viewing ray
    through the heatmap peak, refined below the cell size (:func:`subcell_offsets`). Why: the heatmap is centred
    on the projection of ``t`` (``targets``, scale mode), and a convolutional network localises a peak better
    than it regresses a position in metres (notebook 08; see docs/experiments.md, "Translation along the peak's
    ray").

    ``rotation``: how the 9 rotation numbers become a rotation (3, 3). ``"svd"`` is the paper's SVD+ (the
    nearest rotation); ``"up_first"`` (default) takes the up axis from the y column alone and then the closest
    turn about it (:func:`up_first_torch`). Why: the network gets the up axis of every class right long before
    the turn of a camera, laptop or mug, and SVD+ would spread the turn's error into the up axis (notebooks 06
    and 08; see docs/experiments.md, "Rotation read up first"). Bottles, bowls and cans are unchanged (their
    rotation target has no turn about the up axis).

    ``facing``: for a camera, laptop or mug (when the network has facing bins). ``"combined"`` (default): the
    rotation is turned about its own up axis to a facing angle from the bins (``facing.turn_rotations``): where
    the bins' angle and the regressed rotation's own agree within 45 degrees, their circular mean; otherwise
    the bins' angle when the most likely bin and its two neighbours hold at least ``facing_min_confidence``
    (in [0, 1]; default 0.5, chosen on the validation split) of the probability. ``"regressed"``: the rotation
    read from the 9 rotation channels stays as it is (the paper, with ``rotation="svd"``). Notebooks 06 and 08
    introduce both; see docs/experiments.md, "Facing bins" and "Facing angles combined". Each such
    detection's ``extras`` hold ``facing_deg`` (degrees) and ``facing_confidence`` of the bins,
    ``facing_used`` (turned or not) and ``R_regressed`` (3, 3).

    ``unit_diagonal`` (default True): each decoded cloud (P, 3) is scaled to unit bounding-box diagonal
    (:func:`geometry.to_unit_diagonal`), the convention of the canonical frame and of the predicted scale ``s``
    (the metric diagonal, metres). Why: the decoder's clouds come out a little small (notebook 08; see
    docs/experiments.md, "Decoded clouds scaled to unit diagonal"). Each detection's
    ``extras["decoded_diagonal"]`` keeps the decoded cloud's diagonal, which the refinement's ICP uses.

    ``score``: a detection's confidence, by which the NOCS mAP ranks the detections of a class. ``"heatmap"``
    is the paper's, the heatmap peak value; ``"heatmap_class"`` (default) multiplies it by the semantic head's
    probability of the class. Why: a peak on a distractor or with a doubtful class then ranks below the sure
    ones, so the false peaks cost less precision (notebook 09; see docs/experiments.md, "The semantic head
    against distractor peaks"). ``extras["heatmap_score"]`` keeps the peak value.

    ``max_background`` (in (0, 1]; default 1, none dropped): a peak whose background probability from the
    semantic head (:func:`peak_background`, kept in ``extras["background_prob"]``) is at least this is dropped.
    Why: most false peaks sit on distractor objects, which the semantic head learns as background (notebook 09;
    see docs/experiments.md, "The semantic head against distractor peaks").

    ``precision``: the network's arithmetic (``quantize.choose_precision``). ``"auto"`` (default) is bf16 on a
    CPU with native bf16; elsewhere int8 when ``model`` has fine-tuned int8 weights (the shipped network has
    them), else fp32. ``"int8"`` runs ``quantize.int8_model``: the fine-tuned int8 weights where they exist,
    else calibrated ones. It takes about two thirds of fp32's time on an AVX2 CPU (notebook 08;
    docs/experiments.md#int8-auto). ``self.precision`` holds the path chosen.
    """

    def __init__(self, model, autoencoder, cfg, device=None, threshold: float | None = None,
                 translation: str = "peak", facing: str = "combined", facing_min_confidence: float = 0.5,
                 rotation: str = "up_first", unit_diagonal: bool = True, precision: str = "auto",
                 max_background: float = 1.0, score: str = "heatmap_class"):
        if translation not in TRANSLATION_MODES:
            raise ValueError(f"translation must be one of {TRANSLATION_MODES}, got {translation!r}")
        if facing not in FACING_MODES:
            raise ValueError(f"facing must be one of {FACING_MODES}, got {facing!r}")
        if rotation not in ROTATION_MODES:
            raise ValueError(f"rotation must be one of {ROTATION_MODES}, got {rotation!r}")
        if not 0.0 <= float(facing_min_confidence) <= 1.0:
            raise ValueError(f"facing_min_confidence must be in [0, 1], got {facing_min_confidence}")
        if score not in SCORE_MODES:
            raise ValueError(f"score must be one of {SCORE_MODES}, got {score!r}")
        self.score = score
        if not 0.0 < float(max_background) <= 1.0:
            raise ValueError(f"max_background must be in (0, 1], got {max_background}")
        self.max_background = float(max_background)
        self.translation, self.facing, self.rotation = translation, facing, rotation
        self.facing_min_confidence = float(facing_min_confidence)
        self.unit_diagonal = bool(unit_diagonal)

        self.device = torch.device(device) if device is not None else default_device()
        self.precision = choose_precision(precision, self.device,  # fp32, bf16 or int8 (quantize module)
                                          int8_ready=lambda: finetuned_file(cfg, model) is not None)
        if self.precision == "int8":
            self.model = int8_model(model, cfg)
        else:  # a folded copy, bf16 weights on a CPU with native bf16
            self.model = inference_model(model, self.device, bf16=self.precision == "bf16")
        self.autoencoder = autoencoder.to(self.device).eval()
        self.cfg = cfg
        self.threshold = cfg.net.peak_threshold if threshold is None else float(threshold)
        self.timings: dict = {}

    @classmethod
    def from_cache(cls, cfg=None, **kwargs) -> "Predictor":
        """A predictor with the weights of ``cfg`` (default: ``preset()``) that ``weights.find`` picks.

        The shipped weights when they match the preset (sha256 checked), else the ones you trained
        (``CSNAP_WEIGHTS=trained`` asks for yours first). A ``FileNotFoundError`` says what to run when
        neither exists; nothing trains here.
        """
        cfg = preset() if cfg is None else cfg
        message = weights.missing_message(cfg)
        if message:
            raise FileNotFoundError(message)
        model = weights.load(cfg, "net")[0]
        ae = weights.load(cfg, "ae")[0]
        predictor = cls(model, ae, cfg, **kwargs)
        predictor.weights = {kind: weights.find(cfg, kind) for kind in weights.KINDS}  # kind -> (path, origin)
        return predictor

    def network_input(self, rgb: np.ndarray, depth: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """``rgb (1, 3, H, W)`` in [0, 1] and ``depth (1, 1, H, W)`` metres, channels_last, on the device."""
        x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float().div_(255.0)
        d = torch.from_numpy(depth)[None, None].float()
        cl = torch.channels_last
        return x.to(self.device).contiguous(memory_format=cl), d.to(self.device).contiguous(memory_format=cl)

    @torch.no_grad()
    def maps(self, rgb: np.ndarray, depth: np.ndarray) -> dict:
        """The network's output maps for one validated image at the training resolution."""
        x, d = self.network_input(rgb, depth)
        with autocast_context(self.device, enabled=self.precision == "bf16"):
            return self.model(x, d)

    @torch.no_grad()
    def __call__(self, rgb, depth, K) -> list:
        """Detections of one RGB-D image (see :func:`predict`)."""
        rgb, depth, K = check_rgbd(rgb, depth, K)
        H, W = depth.shape
        h, w = self.cfg.image_size
        sx, sy = w / W, h / H
        if (H, W) != (h, w):
            rgb, depth = _resize(rgb, h, w, nearest=False), _resize(depth, h, w, nearest=True)
        K_net = geometry.scale_intrinsics_xy(K, sx, sy)
        K_train = geometry.intrinsics_of(self.cfg)
        if abs(K_net[0, 0] / K_train[0, 0] - 1) > 0.05 or abs(K_net[1, 1] / K_train[1, 1] - 1) > 0.05:
            warnings.warn(f"the camera's focal length ({K_net[0, 0]:.1f} px at {w}x{h}) differs from the training "
                          f"camera's ({K_train[0, 0]:.1f} px): translations will be biased", stacklevel=2)
        t0 = time.perf_counter()
        out = self.maps(rgb, depth)
        t1 = time.perf_counter()
        dets = self.decode(out, scale_back=(1 / sx, 1 / sy), K=K_net)
        t2 = time.perf_counter()
        self.timings = {"network_ms": 1000 * (t1 - t0), "reconstruction_ms": 1000 * (t2 - t1)}
        return dets

    @torch.no_grad()
    def decode(self, out: dict, scale_back=(1.0, 1.0), K=None) -> list:
        """Output maps -> detections: peaks, vectors, rotations (``self.rotation``), classes, posed shapes.

        ``K``: the intrinsics at the network's resolution (default: the training camera's), used by the
        ``"peak"`` translation.
        """
        peaks = extract_peaks(out["heatmap"][0, 0], threshold=self.threshold, max_peaks=self.cfg.net.max_peaks)
        background = peak_background(out["semantic"][0], peaks)  # (K,)
        if self.max_background < 1.0:  # 1: keep every peak (a probability never exceeds 1)
            peaks = [p for p, b in zip(peaks, background, strict=True) if b < self.max_background]
            background = background[background < self.max_background]
        if not peaks:
            return []
        vec = read_vectors(out["params"][0], peaks)  # (K, 141)
        code, R, t, s = split_params(vec, rotation=self.rotation)
        stride = self.cfg.net.output_stride
        pix = cell_to_pixel([p[0] for p in peaks], [p[1] for p in peaks], stride)  # (K, 2) peak cell centres
        if self.translation == "peak":
            K = geometry.intrinsics_of(self.cfg) if K is None else np.asarray(K, dtype=np.float64)
            uv = pix + stride * subcell_offsets(out["heatmap"][0, 0], peaks)[:, ::-1]  # (K, 2) sub-cell (u, v)
            rays = np.concatenate([uv, np.ones((len(peaks), 1))], axis=1) @ np.linalg.inv(K).T  # (K, 3), z = 1
            t = (rays * t[:, 2:3]).astype(t.dtype)  # the regressed depth along the peak's viewing ray
        cls, cls_p = peak_classes(out["semantic"][0], peaks)
        face, face_p = (angles_from_logits(read_vectors(out["facing"][0], peaks)) if "facing" in out
                        else (None, None))
        R_regressed = R.copy() if face is not None else R  # kept for the extras of facing classes
        turned = np.zeros(len(peaks), dtype=bool)  # the confident cameras, laptops and mugs (class docstring)
        if face is not None and self.facing == "combined":
            R, turned = turn_rotations(R, t, cls, face, face_p, self.facing_min_confidence)
        pts = self.autoencoder.decode(torch.from_numpy(code).float().to(self.device)).float().cpu().numpy()  # (K, P, 3)
        decoded_diag = geometry.bbox_diagonal(pts) if len(pts) else np.zeros(0)
        if self.unit_diagonal and len(pts):
            pts = geometry.to_unit_diagonal(pts)
        dets = []
        for k, (row, col, score) in enumerate(peaks):
            sk = float(max(s[k], 1e-4))
            extras = {"cell": (int(row), int(col)), "background_prob": float(background[k]),
                      "heatmap_score": float(score)}
            confidence = float(score) * (float(cls_p[k]) if self.score == "heatmap_class" else 1.0)
            if self.unit_diagonal:  # the refinement's ICP fits the cloud as decoded (refine.refine_detections)
                extras["decoded_diagonal"] = float(decoded_diag[k])
            if face is not None and int(cls[k]) in geometry.FACING_CLASS_IDS:
                extras.update(facing_deg=float(face[k]), facing_confidence=float(face_p[k]),
                              R_regressed=R_regressed[k].astype(np.float64), facing_used=bool(turned[k]))
            size = 2.0 * np.abs(pts[k]).max(axis=0)  # (3,) canonical extents, NOCS convention
            pc = pts[k] @ (sk * R[k]).T + t[k]  # (P, 3) p_cam = R (s p) + t
            box = geometry.box_corners(size) @ (sk * R[k]).T + t[k]
            dets.append(Detection(
                class_id=int(cls[k]), class_name=geometry.CLASS_NAMES[int(cls[k])], score=confidence,
                class_score=float(cls_p[k]),
                pixel=np.array([(pix[k, 0] + 0.5) * scale_back[0] - 0.5, (pix[k, 1] + 0.5) * scale_back[1] - 0.5]),
                R=R[k].astype(np.float64), t=t[k].astype(np.float64), s=sk, code=code[k].astype(np.float32),
                points_canon=pts[k], points_cam=pc.astype(np.float32), size=size.astype(np.float64),
                box_cam=box, extras=extras))
        return dets


_PREDICTORS: dict = {}


def predict(rgb, depth, K, predictor: "Predictor | None" = None, threshold: float | None = None) -> list:
    """Single-shot detection, 6D pose, size and shape of every object in one RGB-D image (notebook 08).

    ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float metres (0 or NaN = missing), ``K`` 3x3 intrinsics of this
    image. Returns a list of :class:`Detection` sorted by score (empty when no object is found). Without a
    ``predictor`` the cached weights of ``preset()`` are used (train them with ``make weights``).
    """
    if predictor is None:
        name = preset().name
        if name not in _PREDICTORS:
            _PREDICTORS[name] = Predictor.from_cache(preset())
        predictor = _PREDICTORS[name]
    if threshold is not None:
        old, predictor.threshold = predictor.threshold, float(threshold)
        try:
            return predictor(rgb, depth, K)
        finally:
            predictor.threshold = old
    return predictor(rgb, depth, K)
