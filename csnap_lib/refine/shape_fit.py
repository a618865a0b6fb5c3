"""CenterSnap-R's shape fit: a posed detection's shape code and scale fitted to the depth around it
(notebook ``10``).

:func:`fit_shape` fits one detection, :func:`fit_shapes` the detections of one image in one batch (one
decoder call per step for all of them); both return :class:`ShapeFitResult` s. The pose stays fixed: Adam
steps on the code (and a log-scale) lower a truncated observed-to-model distance and a free-space term, with a
pull towards the network's code.

Paper vs. code: the paper's CenterSnap-R refines the pose only, and the official code has neither; fitting
the shape to the depth is the course's addition.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from .. import geometry
from ..models.autoencoder import PointCloudAE, PointDecoder
from .depth import _backproject_image, _box_of, _box_pixel_rect, _check_depth_k


@dataclass(frozen=True)
class ShapeFitResult:
    """The outcome of :func:`fit_shape` (notebook 10).

    ``code`` (L,) the fitted shape code, ``points_canon`` (P, 3) its decoded canonical points and ``s`` the
    fitted metric scale (the inputs when the fit did not lower the cost: then ``accepted`` is False).
    ``cost_before`` / ``cost_after`` are the data cost (observed-to-model term plus free-space term, without
    the pull towards the predicted code) at the input and at the returned shape; ``n_observed`` counts the
    observed points the fit used (fewer than ``min_points``, or ``iterations=0``: nothing fitted, the costs NaN),
    ``observed`` (n, 3) those points in the canonical frame at the input scale (``R^T (q - t) / s``), to look at.
    """

    code: np.ndarray
    points_canon: np.ndarray
    s: float
    cost_before: float
    cost_after: float
    n_observed: int
    accepted: bool
    observed: np.ndarray | None = None


def _decoder_fn(decoder):
    """A callable codes (B, L) -> points (B, P, 3) from an auto-encoder (its ``decode``) or a decoder."""
    fn = getattr(decoder, "decode", decoder)
    if not callable(fn):
        raise ValueError(f"fit_shape: decoder must be an auto-encoder or a callable, got {type(decoder).__name__}")
    return fn


def _shape_observation(P, R, t, s, d, K, valid, margin: float, floor: float, max_points: int):
    """The observed points (canonical frame, divided by ``s``) of the object: the valid pixels whose 3D point
    lies inside the posed model's box grown by ``margin``, less those within ``floor`` (canonical units) of the
    box's bottom, where the table is."""
    centre, half = _box_of(P, s, margin)
    v0, v1, u0, u1 = _box_pixel_rect(R, t, centre, half, K, d.shape)
    if v1 <= v0 or u1 <= u0:
        return np.zeros((0, 3))
    Q = _backproject_image(d, K, (v0, v1, u0, u1))[valid[v0:v1, u0:u1]]  # (n, 3) camera frame
    Qc = (Q - t) @ R / s  # canonical frame, p_c = R^T (q - t) / s
    keep = np.all(np.abs(Qc - centre / s) <= half / s, axis=1) & (Qc[:, 1] > P[:, 1].min() + floor)
    Qc = Qc[keep]
    if len(Qc) > max_points:  # an even subset, the same on every call
        Qc = Qc[np.linspace(0, len(Qc) - 1, max_points).round().astype(int)]
    return Qc


def fit_shape(decoder, code, R, t, s, depth, K, *, exclude_mask=None, **params) -> ShapeFitResult:
    """Fit the shape code (and the scale) of a posed detection to the depth around it (notebook 10).

    The course's addition to CenterSnap-R: the network's shape code of a novel object is a guess from one image
    (its Chamfer distance is several times the auto-encoder's own), while the depth shows the visible side of
    the object. With the pose ``(R, t)`` fixed, ``iterations`` Adam steps (learning rate ``lr``) on the code
    ``z`` and, with ``fit_scale``, a log-scale ``rho`` (the scale kept between ``1 / (1 + max_scale_change)``
    and ``1 + max_scale_change`` times the input's) minimise

    - the mean of ``min(dist, trunc)^2 / trunc^2`` from every observed point (canonical frame; the pixels inside
      the posed box grown by ``margin``, not in ``exclude_mask``, less the table: within ``floor`` of the box's
      bottom) to the nearest decoded point scaled by ``exp(rho)``: the model must explain what is seen, and an
      observed point farther than ``trunc`` (canonical units, 1 = the object's diagonal) is an outlier;
    - ``free_space_weight`` times the mean squared depth (in units of ``trunc`` of the object's size, capped
      at 1) by which posed model points float in front of the observed surface (more than ``free_space_tol``
      metres), since the camera sees through that space: the model must not grow into it;
    - ``reg`` times the mean squared change of the code over the code's mean square: the pull towards the
      network's guess that keeps the unseen side plausible.

    The result is kept only when the data cost (the first two terms) went down. ``decoder`` is the shape
    auto-encoder (its ``decode`` is used) or any callable codes ``(B, L)`` -> points ``(B, P, 3)``; its
    parameters are not changed and get no gradient. The scale is fitted too, since a shape fitted at a wrong
    scale distorts to cover the points; with ``margin`` 1.1 a shape or scale more than about 10 % too small
    cannot see its whole object, and the network's scales are closer than that. Returns a
    :class:`ShapeFitResult` (the fitted code (L,), scale ``s`` in metres, canonical points (P, 3), whether it was
    accepted). The defaults were chosen on the validation split (see docs/experiments.md, "Shape fitted to the
    depth", "Fewer shape-fit steps" and "Refinement: fewer scores, the shape fit by hand").
    """
    return fit_shapes(decoder, [code], [(R, t, s)], depth, K, exclude_masks=[exclude_mask], **params)[0]


def _check_shape_inputs(codes, poses, exclude_masks, iterations, lr, reg, trunc, free_space_weight,
                        max_scale_change):
    """:func:`fit_shapes`' codes and poses checked and converted: ``(z0 (B, L) float32, Rs, ts, ss)``, the
    B rotations (3, 3), translations (3,) float64 and scales."""
    z0 = np.asarray(codes, dtype=np.float32)
    if z0.size == 0 and len(poses) == 0:
        z0 = z0.reshape(0, max(z0.shape[-1] if z0.ndim == 2 else 1, 1))  # no detections: nothing to fit
    if z0.ndim != 2 or z0.shape[1] == 0 or not np.all(np.isfinite(z0)):
        raise ValueError(f"fit_shape: codes must be finite (B, L) vectors, got shape {z0.shape}")
    if len(poses) != len(z0) or (exclude_masks is not None and len(exclude_masks) != len(z0)):
        raise ValueError(f"fit_shape: {len(z0)} codes need as many poses and exclude masks, got {len(poses)} and "
                         f"{None if exclude_masks is None else len(exclude_masks)}")
    Rs, ts, ss = [], [], []
    for R, t, sc in poses:
        R, t, sc = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64).reshape(-1), float(sc)
        if R.shape != (3, 3) or not geometry.is_rotation(R, atol=1e-4) or t.shape != (3,) or not (np.isfinite(sc) and sc > 0):
            raise ValueError(f"fit_shape: needs a rotation R (3, 3), t (3,) and s > 0, got {R.shape}, {t.shape}, {sc}")
        Rs.append(R), ts.append(t), ss.append(sc)
    if int(iterations) < 0 or not (lr > 0 and reg >= 0 and trunc > 0 and free_space_weight >= 0
                                   and 0 <= max_scale_change < 1):
        raise ValueError("fit_shape: iterations >= 0, lr > 0, reg >= 0, trunc > 0, free_space_weight >= 0 and "
                         f"0 <= max_scale_change < 1 required, got {iterations}, {lr}, {reg}, {trunc}, "
                         f"{free_space_weight}, {max_scale_change}")
    return z0, Rs, ts, ss


def _decoder_device(decoder) -> tuple[torch.device, torch.dtype]:
    """The device and dtype of the decoder's first parameter (the CPU and float32 without parameters)."""
    parameters = getattr(decoder, "parameters", None)  # a plain callable has none
    param = next(iter(parameters()), None) if parameters is not None else None
    return (param.device, param.dtype) if param is not None else (torch.device("cpu"), torch.float32)


def _decode(fn, z: torch.Tensor, dev: torch.device, dt: torch.dtype) -> torch.Tensor:
    """Codes (B, L) float32 decoded by ``fn`` on its device: points (B, P, 3) float32 on the CPU."""
    return fn(z.to(dev, dt)).float().cpu()


@dataclass(frozen=True, eq=False)
class _Mlp:
    """The course decoder's layers (:class:`PointDecoder`, notebook 04), run by hand: the forward pass keeps the
    hidden activations, and :meth:`input_grad` takes a gradient back to the codes alone. Why: torch's autograd
    spends a good part of a step's decoder time on its bookkeeping at these batch sizes. These are the same
    operations in the same order, so the gradients are equal to the last bit (docs/experiments.md,
    "Refinement: fewer scores, the shape fit by hand")."""

    layers: tuple  # ((W (out, in), b (out,)), ...) float32, no gradient; a ReLU after every layer but the last
    n_points: int

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, list]:
        """Codes (J, L) -> decoded points (J, P, 3) and the hidden activations (after their ReLU)."""
        hidden, x = [], z
        for i, (W, b) in enumerate(self.layers):
            x = torch.nn.functional.linear(x, W, b)
            if i < len(self.layers) - 1:
                x = x.relu_()
                hidden.append(x)
        return x.reshape(len(z), self.n_points, 3), hidden

    def input_grad(self, hidden: list, g: torch.Tensor) -> torch.Tensor:
        """Back-propagates ``g`` (J, P, 3), a gradient at the decoded points, to the codes: returns (J, L).
        ``hidden`` must be what :meth:`forward` returned for the same codes."""
        g = g.reshape(len(g), -1)
        for i in range(len(self.layers) - 1, -1, -1):
            g = g.mm(self.layers[i][0])  # through the linear layer: g W
            if i > 0:
                g = torch.where(hidden[i - 1] > 0, g, 0.0)  # through the ReLU before it
        return g


def _mlp_of(decoder) -> _Mlp | None:
    """The :class:`_Mlp` of a course auto-encoder or decoder (:class:`PointCloudAE`, :class:`PointDecoder`,
    exactly these classes) whose layers are Linear and ReLU in turn, in float32 on the CPU; None for anything
    else (it is then decoded through torch's autograd)."""
    net = decoder.decoder if type(decoder) is PointCloudAE else decoder
    if type(net) is not PointDecoder:
        return None
    mods = list(net.net)
    linear = mods[0::2]
    if (len(mods) % 2 == 0 or not all(type(m) is torch.nn.Linear and m.bias is not None for m in linear)
            or not all(type(m) is torch.nn.ReLU for m in mods[1::2])):
        return None
    if any(m.weight.device.type != "cpu" or m.weight.dtype != torch.float32 for m in linear):
        return None
    return _Mlp(tuple((m.weight.detach(), m.bias.detach()) for m in linear), int(net.n_points))


@dataclass(frozen=True, eq=False)
class _ShapeBatch:
    """The fitted objects of one image as tensors: their observed points, poses, the depth and the cost's
    parameters (what :func:`_data_cost` needs besides the codes and log-scales)."""

    fn: Any  # the decoder: codes (J, L) -> points (J, P, 3)
    dev: torch.device
    dt: torch.dtype
    q: torch.Tensor  # (J, n, 3) observed points (canonical frame at the input scale), zero-padded
    mask: torch.Tensor  # (J, n) 1 for a real point, 0 for padding
    count: torch.Tensor  # (J,) real points per object
    Rt: torch.Tensor  # (J, 3, 3)
    tt: torch.Tensor  # (J, 3)
    st: torch.Tensor  # (J,) input scales (m)
    dep: torch.Tensor  # (H, W) depth (m)
    fx: float
    fy: float
    cx: float
    cy: float
    trunc: float
    free_space_weight: float
    free_space_tol: float


def _shape_batch(fn, dev, dt, obs, idx, Rs, ts, ss, d, Kc, trunc, free_space_weight, free_space_tol) -> _ShapeBatch:
    """The :class:`_ShapeBatch` of the objects ``idx`` (their observed points ``obs[b]``, poses ``Rs[b], ts[b],
    ss[b]``) in the depth ``d`` (H, W) with intrinsics ``Kc``."""
    n = max(len(obs[b]) for b in idx)
    q = torch.zeros(len(idx), n, 3)
    mask = torch.zeros(len(idx), n)
    for j, b in enumerate(idx):
        q[j, :len(obs[b])] = torch.from_numpy(obs[b].astype(np.float32))
        mask[j, :len(obs[b])] = 1.0
    count = mask.sum(dim=1)  # (J,)
    Rt = torch.from_numpy(np.stack([Rs[b] for b in idx]).astype(np.float32))  # (J, 3, 3)
    tt = torch.from_numpy(np.stack([ts[b] for b in idx]).astype(np.float32))  # (J, 3)
    st = torch.tensor([ss[b] for b in idx], dtype=torch.float32)  # (J,)
    dep = torch.from_numpy(np.ascontiguousarray(d, dtype=np.float32))
    fx, fy, cx, cy = (float(Kc[0, 0]), float(Kc[1, 1]), float(Kc[0, 2]), float(Kc[1, 2]))
    return _ShapeBatch(fn, dev, dt, q, mask, count, Rt, tt, st, dep, fx, fy, cx, cy, trunc, free_space_weight,
                       free_space_tol)


def _nearest(q: torch.Tensor, X: torch.Tensor, count: torch.Tensor, bound: float) -> torch.Tensor:
    """For every point of ``q`` (J, n, 3) the index (J, n) of its nearest point of ``X`` (J, P, 3), object by
    object (a k-d tree over each object's P points: far less work than the (n, P) distance matrix). Only the
    first ``count[j]`` points of object ``j`` are real (the rest is padding: index 0), and only a neighbour
    within ``bound`` is searched for: a point with none gets index 0, which is at least as far, so a cost
    truncated at ``bound`` or below is the same as with the true nearest point."""
    q_np, X_np = q.numpy(), X.detach().numpy()
    out = np.zeros(q_np.shape[:2], dtype=np.int64)
    for j in range(len(X_np)):
        m = int(count[j])
        idx = cKDTree(X_np[j], balanced_tree=False).query(q_np[j, :m], distance_upper_bound=bound)[1]
        out[j, :m] = np.where(idx < len(X_np[j]), idx, 0)  # none within the bound: the query answers P
    return torch.from_numpy(out)


def _data_cost(b: _ShapeBatch, points: torch.Tensor, rr: torch.Tensor, grad: bool = False):
    """Each object's data cost (J,) at the decoded ``points`` (J, P, 3) (of the codes being fitted) and the
    log-scales ``rr`` (J,): the truncated observed-to-model term plus the free-space term (see
    :func:`fit_shape`). With ``grad`` it returns ``(cost, d cost / d points (J, P, 3), d cost / d rr (J,))``,
    the derivatives written out (each observed point pulls its nearest decoded point; each model point floating
    in front of the observed surface is pushed back). Why by hand: autograd's bookkeeping over these few dozen
    small operations costs more than the arithmetic (docs/experiments.md, "Refinement: fewer scores, the shape
    fit by hand"); the values equal autograd's up to rounding (tests/test_refine.py checks them)."""
    with torch.no_grad():
        e = torch.exp(rr)[:, None, None]
        X = points * e  # (J, P, 3) canonical, scaled
        # the nearest decoded point of each observed one; the gradient flows through it alone (a little beyond
        # trunc: every point nearer than trunc is found whatever the rounding)
        nearest = _nearest(b.q, X, b.count, b.trunc * (1 + 1e-3))  # (J, n)
        gathered = nearest[..., None].expand(-1, -1, 3)
        diff = b.q - torch.gather(X, 1, gathered)  # (J, n, 3)
        near = diff.norm(dim=2)  # (J, n)
        cost = (torch.clamp(near, max=b.trunc) ** 2 * b.mask).sum(dim=1) / b.count / b.trunc ** 2
        if grad:  # d/dX of |q - X_n|^2 where not truncated: -2 (q - X_n), summed over the points that chose X_n
            pull = diff * (((near <= b.trunc) * b.mask) * (-2.0 / b.trunc ** 2) / b.count[:, None])[..., None]
            gX = torch.zeros_like(X).scatter_add_(1, gathered, pull)
        if b.free_space_weight > 0:
            h, w = b.dep.shape
            Xc = torch.einsum("jpk,jlk->jpl", X * b.st[:, None, None], b.Rt) + b.tt[:, None, :]  # (J, P, 3) camera
            zc = Xc[..., 2].clamp_min(1e-4)
            u = torch.round(b.fx * Xc[..., 0] / zc + b.cx).long()
            v = torch.round(b.fy * Xc[..., 1] / zc + b.cy).long()
            inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            seen = b.dep[v.clamp(0, h - 1), u.clamp(0, w - 1)] * inside  # (J, P) observed depth, 0 = none
            ahead = torch.relu(seen - zc - b.free_space_tol) * (seen > 0)  # metres in front of the observed surface
            unit = b.st[:, None] * b.trunc  # (J, 1)
            share = (ahead / unit).clamp(max=1.0)
            cost = cost + b.free_space_weight * share.pow(2).mean(dim=1)
            if grad:  # d/dz of share^2 where not clamped: -2 share / unit (a floating point is pushed back)
                dz = (share < 1.0) * (ahead > 0) * (Xc[..., 2] >= 1e-4) * share * (
                    -2.0 * b.free_space_weight / X.shape[1]) / unit  # (J, P)
                gX = gX + dz[..., None] * (b.st[:, None] * b.Rt[:, 2, :])[:, None, :]  # z = st (R X)_z + t_z
    if not grad:
        return cost
    return cost, gX * e, (gX * X).sum(dim=(1, 2))


class _Adam:
    """Adam (``torch.optim.Adam``'s defaults: betas 0.9 and 0.999, eps 1e-8) on a few tensors, in the same
    arithmetic as torch's single-tensor path, without the optimiser's per-call bookkeeping (most of a step's
    time when the tensors are this small)."""

    def __init__(self, params: list, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params, self.lr, (self.b1, self.b2), self.eps = params, float(lr), betas, eps
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.k = 0

    @torch.no_grad()
    def step(self, grads: list) -> None:
        self.k += 1
        bc1, bc2 = 1 - self.b1 ** self.k, 1 - self.b2 ** self.k
        for p, g, m, v in zip(self.params, grads, self.m, self.v, strict=True):
            m.lerp_(g, 1 - self.b1)
            v.mul_(self.b2).addcmul_(g, g, value=1 - self.b2)
            p.addcdiv_(m, (v.sqrt() / bc2 ** 0.5).add_(self.eps), value=-(self.lr / bc1))


def _step_grads(b: _ShapeBatch, mlp: _Mlp | None, z, rho, zt0, norm, reg: float, fit_scale: bool):
    """One Adam step's data cost and gradients. Takes the codes ``z`` (J, L), log-scales ``rho`` (J,), the start
    codes ``zt0`` (J, L), the pull's unit ``norm`` (J,) and its weight ``reg``. Returns ``(data cost (J,),
    [d/dz (J, L), d/drho (J,)])``, or ``[d/dz]`` only without ``fit_scale``, of the loss: the data cost plus
    the pull towards ``zt0``, summed over the objects (each object's gradient is its own: Adam scales each
    element by itself). The data cost's derivatives are written out (:func:`_data_cost`). The decoder's are
    taken by hand with an ``mlp`` (:class:`_Mlp`), else by autograd through ``b.fn`` (its own parameters'
    gradients untouched)."""
    if mlp is None:
        with torch.enable_grad():
            zg = z.detach().requires_grad_(True)
            points = _decode(b.fn, zg, b.dev, b.dt)
        data, g_points, g_rho = _data_cost(b, points.detach(), rho, grad=True)
        g_z = torch.autograd.grad(points, zg, g_points)[0]
    else:
        points, hidden = mlp.forward(z)
        data, g_points, g_rho = _data_cost(b, points, rho, grad=True)
        g_z = mlp.input_grad(hidden, g_points)
    g_z = g_z + (2.0 * reg / z.shape[1]) * (z - zt0) / norm[:, None]  # the pull's gradient
    return data, ([g_z, g_rho] if fit_scale else [g_z])


def _adam_fit(b: _ShapeBatch, zt0: torch.Tensor, norm: torch.Tensor, iterations: int, lr: float, reg: float,
              fit_scale: bool, lim: float, mlp: _Mlp | None = None):
    """``iterations`` Adam steps on the codes (from ``zt0`` (J, L)) and, with ``fit_scale``, the log-scales
    (kept within ``+-lim``). Returns ``(codes (J, L), log-scales (J,), data cost before (J,), after (J,),
    decoded points (J, P, 3) numpy)``. One decoder call per step (the cost before is the first step's); an
    ``mlp`` (:func:`_mlp_of`) runs the decoder by hand (:func:`_step_grads`)."""
    z = zt0.clone()
    rho = torch.zeros(len(zt0))
    fitted = [z, rho] if fit_scale else [z]
    opt = _Adam(fitted, lr=lr)
    before = None
    with torch.no_grad():
        for _ in range(int(iterations)):
            data, grads = _step_grads(b, mlp, z, rho, zt0, norm, reg, fit_scale)
            if before is None:  # the first step starts at the input codes and scales
                before = data
            opt.step(grads)
            if fit_scale:
                rho.clamp_(-lim, lim)
        pts = _decode(b.fn, z, b.dev, b.dt)
        after = _data_cost(b, pts, rho)
    return z, rho, (after if before is None else before), after, pts.numpy()


def fit_shapes(decoder, codes, poses, depth, K, *, exclude_masks=None, iterations: int = 10, lr: float = 0.02,
               reg: float = 0.1, trunc: float = 0.05, free_space_weight: float = 1.0, free_space_tol: float = 0.01,
               fit_scale: bool = True, max_scale_change: float = 0.2, margin: float = 1.1, floor: float = 0.02,
               max_points: int = 600, min_points: int = 30, unit_diagonal: bool = True) -> list[ShapeFitResult]:
    """:func:`fit_shape` for several detections of one image at once: ``codes`` (B, L), ``poses`` B tuples
    ``(R, t, s)``, ``exclude_masks`` None or B masks (each None or (H, W) bool). The fits are independent (Adam
    works per element, and each object's cost depends on its own code and scale only); one batch shares the
    decoder's calls, which is faster than one fit at a time (``python -m csnap_lib.bench --only refine``
    measures both; see docs/experiments.md, "Shape fitted to the depth"). Returns B :class:`ShapeFitResult` s in
    order. The gradient is taken through each observed point's nearest decoded point alone, found without
    gradient (a k-d tree per object, :func:`_nearest`): the same gradient as through the full distance matrix's
    minimum, for a fraction of the time. A course decoder in float32 on the CPU is run by hand (:func:`_mlp_of`),
    any other through autograd. With ``unit_diagonal`` an accepted fit's points are scaled to unit
    bounding-box diagonal (the canonical convention, as ``Predictor(unit_diagonal=True)`` does) and the factor
    folded into its ``s``, so that the posed cloud stays the one fitted."""
    fn = _decoder_fn(decoder)
    z0, Rs, ts, ss = _check_shape_inputs(codes, poses, exclude_masks, iterations, lr, reg, trunc,
                                         free_space_weight, max_scale_change)
    d, Kc = _check_depth_k(depth, K, "fit_shape")
    if len(z0) == 0:
        return []
    dev, dt = _decoder_device(decoder)
    with torch.no_grad():
        P0 = _decode(fn, torch.from_numpy(z0), dev, dt).numpy().astype(np.float64)  # (B, P, 3)
    obs = []
    for b in range(len(z0)):
        valid = d > 0
        if exclude_masks is not None and exclude_masks[b] is not None:
            valid &= ~np.asarray(exclude_masks[b], dtype=bool)
        obs.append(_shape_observation(P0[b], Rs[b], ts[b], ss[b], d, Kc, valid, float(margin), float(floor),
                                      int(max_points)))
    results = [ShapeFitResult(z0[b], P0[b].astype(np.float32), ss[b], float("nan"), float("nan"), len(obs[b]), False,
                              obs[b]) for b in range(len(z0))]
    idx = [b for b in range(len(z0)) if len(obs[b]) >= max(int(min_points), 1)]
    if not idx or int(iterations) == 0:
        return results

    batch = _shape_batch(fn, dev, dt, obs, idx, Rs, ts, ss, d, Kc, trunc, free_space_weight, free_space_tol)
    zt0 = torch.from_numpy(z0[idx])  # (J, L)
    # the pull's unit: the code's mean square (at least 1e-3, so that a code near zero is not frozen by it)
    norm = torch.from_numpy(np.maximum(np.mean(z0[idx].astype(np.float64) ** 2, axis=1), 1e-3).astype(np.float32))
    lim = float(np.log1p(max_scale_change))
    z, rho, before, after, pts = _adam_fit(batch, zt0, norm, iterations, lr, reg, fit_scale, lim, _mlp_of(decoder))
    for j, b in enumerate(idx):
        bf, af = float(before[j]), float(after[j])
        if af < bf:
            pj, sj = pts[j].astype(np.float64), ss[b] * float(torch.exp(rho[j].detach()))
            if unit_diagonal:
                sj *= float(geometry.bbox_diagonal(pj))  # the factor goes into s: the posed cloud is unchanged
                pj = geometry.to_unit_diagonal(pj)
            results[b] = ShapeFitResult(z[j].detach().numpy().astype(np.float32), pj.astype(np.float32), sj, bf, af,
                                        len(obs[b]), True, obs[b])
        else:
            results[b] = dataclasses.replace(results[b], cost_before=bf, cost_after=bf)
    return results
