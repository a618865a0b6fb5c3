"""Training losses of the course.

Sections: point clouds (the Chamfer distance of the shape auto-encoder, notebook ``04``), then the losses
of the CenterSnap network (notebooks ``05``-``07``).
"""

from __future__ import annotations

import torch

from .config import net_config
from .facing import facing_loss
from .layout import PARAM_DIM, PARAM_GROUPS

# ---- point clouds ---------------------------------------------------------------------------------


def check_cloud(p, name: str = "points", finite: bool = False) -> torch.Tensor:
    """Raise ``ValueError`` unless ``p`` is a float tensor ``(B, N, 3)`` with N >= 1 (and, with ``finite``, no
    NaN or inf); return it. Used by the Chamfer distance and the auto-encoder (notebook 04)."""
    if not isinstance(p, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor (B, N, 3), got {type(p).__name__}")
    if p.ndim != 3 or p.shape[-1] != 3 or p.shape[1] < 1:
        raise ValueError(f"{name}: expected shape (B, N, 3) with N >= 1, got {tuple(p.shape)}")
    if not p.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got dtype {p.dtype}")
    if finite and not torch.isfinite(p).all():
        raise ValueError(f"{name}: contains NaN or inf")
    return p


def squared_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """All squared distances ``|x_i - y_j|^2`` between two batched clouds: ``(B, N, 3), (B, M, 3) -> (B, N, M)``.

    Uses ``|x|^2 + |y|^2 - 2 x.y`` (one batched matrix product), clamped at 0 against round-off.
    Introduced in notebook 04.
    """
    check_cloud(x, "x")
    check_cloud(y, "y")
    x2 = (x * x).sum(-1)  # (B, N)
    y2 = (y * y).sum(-1)  # (B, M)
    d = torch.baddbmm(y2.unsqueeze(1), x, y.transpose(1, 2), alpha=-2.0)  # (B, N, M) = |y|^2 - 2 x.y
    return d.add_(x2.unsqueeze(2)).clamp_(min=0.0)  # (B, N, M)


def nearest_neighbours(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the nearest neighbours in both directions, without gradient (notebook 04).

    Returns ``(idx_xy, idx_yx)``: ``idx_xy[b, i]`` is the point of ``y[b]`` nearest to ``x[b, i]``
    (shape ``(B, N)``) and ``idx_yx[b, j]`` the point of ``x[b]`` nearest to ``y[b, j]`` (``(B, M)``).

    ``|x - y|^2 = |x|^2 - 2 x.y + |y|^2`` and ``|x|^2`` is the same along a row, so the nearest ``y`` of
    ``x`` minimises ``[x, 1] . [-2y, |y|^2]``: one matrix product with 4-D rows. One shape at a time,
    each direction's ``N x M`` matrix is built, reduced along its contiguous last axis and freed.
    """
    check_cloud(x, "x")
    check_cloud(y, "y")
    with torch.no_grad():
        x, y = x.detach(), y.detach()
        idx_xy = _nearest_rows(x, y)  # (B, N)
        idx_yx = _nearest_rows(y, x)  # (B, M)
    return idx_xy, idx_yx


def _nearest_rows(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """For each point of ``x`` (B, N, 3) the index of its nearest point in ``y`` (B, M, 3) -> (B, N)."""
    ones = torch.ones_like(x[..., :1])  # (B, N, 1)
    x_aug = torch.cat([x, ones], dim=2)  # (B, N, 4)
    y_aug = torch.cat([-2.0 * y, (y * y).sum(-1, keepdim=True)], dim=2).transpose(1, 2).contiguous()  # (B, 4, M)
    return torch.stack([torch.mm(x_aug[b], y_aug[b]).min(dim=1).indices for b in range(x.shape[0])])  # (B, N)


def chamfer_distance(x: torch.Tensor, y: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    r"""The paper's Chamfer distance between batched point clouds (notebook 04).

    .. math::
        D_{cd}(P, \hat P) = \frac{1}{|P|}\sum_{x\in P}\min_{y\in\hat P}\|x-y\|_2^2
                         + \frac{1}{|\hat P|}\sum_{y\in\hat P}\min_{x\in P}\|x-y\|_2^2

    squared nearest-neighbour distances, a mean in each direction, the two summed (as pytorch3d's
    ``chamfer_distance`` and the official training). ``x`` is ``(B, N, 3)``, ``y`` is ``(B, M, 3)``;
    ``N`` and ``M`` may differ. ``reduction="mean"`` averages over the batch (a scalar), ``"none"``
    returns one value per element ``(B,)``.

    Speed: the nearest neighbours are found without gradient (:func:`nearest_neighbours`), then the
    neighbours are gathered and only ``N + M`` squared distances enter the autograd graph. The gradient
    is the exact gradient of the formula above: the derivative of a ``min`` is the derivative of the
    term that attains it (ties have probability zero for continuous data).
    """
    check_cloud(x, "x")
    check_cloud(y, "y")
    if x.shape[0] != y.shape[0]:
        raise ValueError(f"chamfer_distance: batch sizes differ, x has {x.shape[0]} and y has {y.shape[0]}")
    if reduction not in ("mean", "none"):
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    idx_xy, idx_yx = nearest_neighbours(x, y)
    y_near = torch.gather(y, 1, idx_xy.unsqueeze(-1).expand(-1, -1, 3))  # (B, N, 3) nearest y of each x
    x_near = torch.gather(x, 1, idx_yx.unsqueeze(-1).expand(-1, -1, 3))  # (B, M, 3) nearest x of each y
    d_xy = ((x - y_near) ** 2).sum(-1).mean(1)  # (B,)
    d_yx = ((y - x_near) ** 2).sum(-1).mean(1)  # (B,)
    cd = d_xy + d_yx  # (B,)
    return cd.mean() if reduction == "mean" else cd


# ---- CenterSnap network ---------------------------------------------------------------------------
# Paper Sec. III-D: L = lambda_inst L_inst + lambda_O3d L_O3d + lambda_D L_D with weights 100, 1, 1; the course
# adds lambda_sem L_sem (weight 10) for the semantic head that names each detection's class (at weight 1 its
# cross-entropy, ~0.2 late in training, was the smallest term by far and the classes were learnt last), and
# lambda_facing L_facing (weight 5): the cross-entropy of the facing-angle bins of cameras, laptops and mugs
# (``facing.facing_loss``).
#
# Units of the 141 channels. Translation in metres (errors of centimetres) and rotation entries in [-1, 1]
# live on scales far from the shape codes, so a plain loss over the 141 numbers would weigh them by accident.
# The course measures every error in its group's *unit* (NetConfig: latent_unit, rotation_unit,
# translation_unit_m, scale_unit_m; by default a tenth of the codes' spread (targets.latent_unit), 0.033 (a
# turn of about 2 degrees), 1 cm, 1 cm): the Huber loss with delta = 1 on
# (prediction - target) / unit, averaged over the masked cells and the group's channels, so each of the four
# groups contributes on its own scale, whatever its number of channels. An error of one unit is where the loss
# turns from quadratic to linear. With NetConfig.balance_objects (the default) the mean over the masked cells is
# weighted by targets.build_targets' "weight" (1 / the number of cells the owner holds), so every object counts
# the same: a laptop owns ~180 cells of the course grid, a mug ~20.
#
# Paper vs. code: the official training (panoptic_trainer.py, abs_pose_outputs.py) uses masked L1 summed over
# channels on x100-scaled targets with weights 0.1 (latent) and 0.1 (pose), heatmap MSE x 100, Smooth-L1 on two
# depth outputs and a full-resolution 7-class cross-entropy. The paper writes L_inst as a sum over cells; the course takes the mean,
# so the weights do not depend on the image size.

O3D_GROUPS = ("latent", "rotation", "translation", "scale")


_net_cfg = net_config  # a Config, a NetConfig or None -> NetConfig


def _check_map(x, name: str, channels: int | None = None) -> None:
    if not isinstance(x, torch.Tensor) or x.ndim != 4:
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name}: expected a tensor (B, C, h, w), got {got}")
    if channels is not None and x.shape[1] != channels:
        raise ValueError(f"{name}: expected {channels} channels, got {tuple(x.shape)}")


def huber(e: torch.Tensor, delta: float = 1.0) -> torch.Tensor:
    """The paper's Huber loss (Eq. 3), element-wise: ``e^2 / 2`` below ``delta``, ``delta (|e| - delta / 2)`` above."""
    a = e.abs()
    return torch.where(a < delta, 0.5 * e * e, delta * (a - 0.5 * delta))


def heatmap_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``L_inst``: mean squared error between the raw predicted heatmap and its [0, 1] target (notebook 05)."""
    _check_map(pred, "pred heatmap", 1)
    if pred.shape != target.shape:
        raise ValueError(f"heatmap_loss: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    return ((pred - target) ** 2).mean()


def masked_huber_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, unit=1.0,
                      delta: float = 1.0, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Huber of ``(pred - target) / unit`` averaged over the masked cells and all channels (notebook 06).

    ``pred``, ``target`` ``(B, C, h, w)``; ``mask`` ``(B, 1, h, w)`` (bool, or float > 0.5 counts); ``unit`` a
    number or a ``(C,)`` tensor. Unmasked cells contribute nothing, whatever their values; with no masked cell
    the loss is 0 (still connected to the graph). ``weight`` ``(B, 1, h, w)``: a weighted mean over the masked
    cells instead (the object balance of ``targets.build_targets``: every object counts the same).
    """
    _check_map(pred, "pred")
    if target.shape != pred.shape:
        raise ValueError(f"masked_huber_loss: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    if mask.ndim != 4 or mask.shape[1] != 1 or mask.shape[0] != pred.shape[0] or mask.shape[2:] != pred.shape[2:]:
        raise ValueError(f"masked_huber_loss: mask must be (B, 1, h, w) = {(pred.shape[0], 1, *pred.shape[2:])}, "
                         f"got {tuple(mask.shape)}")
    m = (mask > 0.5) if mask.dtype != torch.bool else mask
    unit = torch.as_tensor(unit, dtype=pred.dtype, device=pred.device)
    if unit.ndim == 1:
        unit = unit.view(1, -1, 1, 1)  # (1, C, 1, 1)
    err = torch.where(m, (pred - target) / unit, torch.zeros((), dtype=pred.dtype, device=pred.device))
    if weight is None:
        n = m.sum() * pred.shape[1]
        return huber(err, delta).sum() / n.clamp(min=1)
    if weight.shape != mask.shape:
        raise ValueError(f"masked_huber_loss: weight must have the mask's shape {tuple(mask.shape)}, "
                         f"got {tuple(weight.shape)}")
    w = torch.where(m, weight.to(pred.dtype), torch.zeros((), dtype=pred.dtype, device=pred.device))
    if bool((w < 0).any()):
        raise ValueError("masked_huber_loss: weights must not be negative")
    return (huber(err, delta) * w).sum() / (w.sum() * pred.shape[1]).clamp(min=1e-12)


def o3d_units(cfg=None, latent_unit=None) -> dict:
    """The loss unit of each group of the 141 channels, from ``NetConfig`` (see the section comment).

    The latent unit is ``latent_unit`` when given, else ``NetConfig.latent_unit``; when that is 0 (automatic,
    the default) it must be given -- ``targets.build_targets`` computes it from the codes.
    """
    net = _net_cfg(cfg)
    if latent_unit is None:
        if not net.latent_unit > 0:
            raise ValueError("the latent unit is automatic (NetConfig.latent_unit = 0): pass latent_unit=, e.g. "
                             "the 'latent_unit' of targets.build_targets / stack_targets")
        latent_unit = net.latent_unit
    latent_unit = float(latent_unit)
    if not latent_unit > 0:
        raise ValueError(f"latent_unit must be positive, got {latent_unit}")
    return {"latent": latent_unit, "rotation": net.rotation_unit,
            "translation": net.translation_unit_m, "scale": net.scale_unit_m}


def o3d_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, cfg=None,
             latent_unit=None, weight: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """``L_O3d``: the sum over the four channel groups of their masked Huber loss in their unit (notebook 06).

    Returns ``(loss, {group: loss})``. ``latent_unit``: see :func:`o3d_units`; ``weight``: see
    :func:`masked_huber_loss`.
    """
    _check_map(pred, "pred params", PARAM_DIM)
    units = o3d_units(cfg, latent_unit)
    parts = {g: masked_huber_loss(pred[:, PARAM_GROUPS[g]], target[:, PARAM_GROUPS[g]], mask, units[g],
                                  weight=weight)
             for g in O3D_GROUPS}
    return sum(parts.values()), parts


def depth_loss(pred: torch.Tensor, target: torch.Tensor, cfg=None) -> torch.Tensor:
    """``L_D``: Huber of the depth error in ``depth_unit_m`` over the cells with valid (> 0) target (notebook 06).

    The network sees the noisy depth and is asked for the clean one (paper Sec. III-C).
    """
    _check_map(pred, "pred depth", 1)
    return masked_huber_loss(pred, target, target > 0, _net_cfg(cfg).depth_unit_m)


def semantic_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``L_sem``: cross-entropy of the 7-class logits ``(B, 7, h, w)`` against class ids ``(B, h, w)``."""
    _check_map(logits, "semantic logits")
    if target.shape != (logits.shape[0], *logits.shape[2:]):
        raise ValueError(f"semantic_loss: target must be (B, h, w) = {(logits.shape[0], *logits.shape[2:])}, "
                         f"got {tuple(target.shape)}")
    return torch.nn.functional.cross_entropy(logits, target.long())


def centersnap_loss(outputs: dict, targets: dict, cfg=None) -> tuple[torch.Tensor, dict]:
    """The total training loss of the network and its parts (notebooks 05-07).

    ``outputs`` is the dict of ``CenterSnap.forward``, ``targets`` that of ``targets.stack_targets`` (its
    ``latent_unit`` sets the unit of the code channels unless ``NetConfig.latent_unit`` is positive). Returns
    ``(total, parts)`` where ``parts`` holds the detached terms ``heatmap``, ``o3d``, the four O3d groups,
    ``depth``, ``semantic`` and, when the model has facing bins, ``facing`` (unweighted). A term whose output
    is missing from ``outputs`` is skipped, so a heatmap-only model trains with the same function.
    """
    net = _net_cfg(cfg)
    terms, parts = [], {}
    weight = targets.get("weight") if net.balance_objects else None  # the object balance, for params and facing
    if "heatmap" in outputs:
        l_heat = heatmap_loss(outputs["heatmap"], targets["heatmap"])
        terms.append(net.lambda_heat * l_heat)
        parts["heatmap"] = l_heat
    if "params" in outputs:
        unit = None
        if not net.latent_unit > 0:
            if "latent_unit" not in targets:
                raise ValueError("centersnap_loss: targets hold no 'latent_unit' (NetConfig.latent_unit = 0 means "
                                 "automatic); keep the 'latent_unit' of targets.build_targets in the batch")
            unit = float(torch.as_tensor(targets["latent_unit"]).float().mean())
        if net.balance_objects and weight is None:
            raise ValueError("centersnap_loss: NetConfig.balance_objects needs the 'weight' map of "
                             "targets.build_targets in the batch")
        l_o3d, groups = o3d_loss(outputs["params"], targets["params"], targets["mask"], net, unit, weight)
        terms.append(net.lambda_o3d * l_o3d)
        parts["o3d"] = l_o3d
        parts.update(groups)
    if "depth" in outputs:
        l_d = depth_loss(outputs["depth"], targets["depth"], net)
        terms.append(net.lambda_depth * l_d)
        parts["depth"] = l_d
    if "semantic" in outputs:
        l_sem = semantic_loss(outputs["semantic"], targets["semantic"])
        terms.append(net.lambda_sem * l_sem)
        parts["semantic"] = l_sem
    if "facing" in outputs:
        if "facing" not in targets:
            raise ValueError("centersnap_loss: the model predicts facing bins but the batch holds no 'facing' map "
                             "(targets.build_targets / stack_targets)")
        l_face = facing_loss(outputs["facing"], targets["facing"], weight, net.facing_label_sigma_bins)
        terms.append(net.lambda_facing * l_face)
        parts["facing"] = l_face
    if not terms:
        raise ValueError(f"centersnap_loss: outputs hold none of heatmap/params/depth/semantic: {list(outputs)}")
    total = sum(terms)
    return total, {k: v.detach() for k, v in parts.items()}
