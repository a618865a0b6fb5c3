"""The PointNet shape auto-encoder that gives every object its 128-D shape code (notebook ``04``).

CenterSnap (Sec. III-B) learns a *shape code* ``z`` for every object by training an auto-encoder on
canonical point clouds (centred, unit bounding-box diagonal):

* the **encoder** ``g_phi`` is a PointNet: the same small MLP is applied to every point, and a max over
  the points turns the per-point features into one global feature. A max does not care about the order of
  its arguments, so the code is invariant to the order of the points -- a point cloud is a *set*;
* the **decoder** ``d_theta`` is three fully connected layers of output 512, 1024 and ``n_out x 3``
  (paper Sec. IV, "Implementation Details"), reshaped to ``n_out`` points.

The encoder follows the official layout (``shape_pretraining/model/auto_encoder.py``): a per-point MLP of
widths 3, 64, 128, a first max-pool whose 128-D result is appended to every point's features, a second
per-point MLP of widths 256, 256, 1024, a second max-pool and a linear map from 1024 to 128. The official
code has no BatchNorm. The course adds BatchNorm after the per-point layers *before* the widest one
(``batch_norm=True``, the default): it learns shape-specific codes several times sooner (notebook 04
compares the two), while the widest layer (256 to 1024) stays without it, so that its max-pool can use
the fast :func:`max_pool_linear`. ``batch_norm=False`` gives the official encoder.

Points are stored as ``(B, N, 3)`` tensors throughout, and the per-point MLP is a stack of ``nn.Linear``
layers acting on the last axis. That is exactly a ``Conv1d`` with kernel size 1 on ``(B, 3, N)`` -- the
usual way PointNet is written -- but it maps onto one plain matrix product per layer.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..losses import check_cloud

__all__ = [
    "max_pool_linear", "PointNetEncoder", "PointDecoder", "PointCloudAE", "build_autoencoder", "check_points",
    "encode_bank", "decode_codes", "reconstruct",
]


def check_points(points: torch.Tensor, name: str = "points") -> torch.Tensor:
    """Check that ``points`` is a float tensor ``(B, N, 3)`` with N >= 1 and finite values (notebook 04)."""
    return check_cloud(points, name, finite=True)


class SharedMLP(nn.Module):
    """A per-point MLP: ``Linear (+ BatchNorm) + ReLU`` applied to every point of ``(B, N, C_in)``.

    Notebook 04 shows that it equals a ``Conv1d(kernel_size=1)`` on the channels-first layout.
    """

    def __init__(self, channels: list[int], batch_norm: bool = False):
        super().__init__()
        layers: list[nn.Module] = []
        for c_in, c_out in zip(channels[:-1], channels[1:]):
            layers.append(nn.Linear(c_in, c_out, bias=not batch_norm))
            if batch_norm:
                layers.append(_PointBatchNorm(c_out))
            layers.append(nn.ReLU(inplace=True))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)  # (B, N, C_out)


class _PointBatchNorm(nn.BatchNorm1d):
    """BatchNorm over the batch and point axes of a ``(B, N, C)`` tensor."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        return super().forward(x.reshape(b * n, c)).reshape(b, n, c)  # (B, N, C)


def max_pool_linear(f: torch.Tensor, layer: nn.Linear) -> torch.Tensor:
    """``relu(layer(f)).max over points`` for ``f`` of shape ``(B, N, C_in)`` -> ``(B, C_out)`` (notebook 04).

    The same numbers and the same gradient as the plain expression, computed in two steps:

    1. *which* point wins each output channel is found without gradient, one shape at a time
       (``W @ f_b^T`` is ``(C_out, N)``; the bias and the ReLU do not change the winner);
    2. only the winning points' features are gathered, ``(B, C_out, C_in)``, and the winning values are
       recomputed from them with gradient.

    The gradient of a max flows only into its winner, so step 2 *is* the exact gradient, while the
    autograd graph holds ``B x C_out`` values instead of the ``B x N x C_out`` activations of the widest
    layer (1024 channels x 1024 points per shape). Training steps get about twice as fast.
    """
    weight, bias = layer.weight, layer.bias  # (C_out, C_in), (C_out,)
    with torch.no_grad():
        f_d, w_d = f.detach(), weight.detach()
        winner = torch.stack([torch.mm(w_d, f_d[b].t()).max(dim=1).indices for b in range(f.shape[0])])  # (B, C_out)
    f_win = torch.gather(f, 1, winner.unsqueeze(-1).expand(-1, -1, f.shape[2]))  # (B, C_out, C_in)
    h = (f_win * weight).sum(-1)  # (B, C_out): channel c evaluated at its winning point
    if bias is not None:
        h = h + bias
    return torch.relu(h)  # (B, C_out)


class PointNetEncoder(nn.Module):
    """PointNet encoder ``g_phi``: points ``(B, N, 3)`` -> shape codes ``(B, latent_dim)`` (notebook 04).

    Two per-point MLPs with a max-pool after each; the first pooled feature is appended to every point
    (official layout), the second goes through a linear layer (no activation) to the code. The widest
    layer and its max-pool are computed by :func:`max_pool_linear`. ``batch_norm=True`` puts BatchNorm
    after the per-point layers of widths 3, 64, 128 and 256, 256 (not after the widest, 256 to 1024:
    BatchNorm there would need all ``N x 1024`` activations in the graph).
    """

    def __init__(self, latent_dim: int = 128, batch_norm: bool = True):
        super().__init__()
        self.latent_dim = int(latent_dim)
        self.batch_norm = bool(batch_norm)
        self.mlp1 = SharedMLP([3, 64, 128], batch_norm)
        self.mlp2 = SharedMLP([256, 256], batch_norm)
        self.mlp3 = SharedMLP([256, 1024])  # the widest layer: 1024 features per point, never BatchNorm
        self.fc = nn.Linear(1024, self.latent_dim)

    def point_features(self, points: torch.Tensor) -> torch.Tensor:
        """The features entering the widest layer: ``(B, N, 3) -> (B, N, 256)``."""
        f = self.mlp1(points)  # (B, N, 128) per-point features
        g = f.max(dim=1, keepdim=True).values  # (B, 1, 128) first global feature
        f = torch.cat([f, g.expand_as(f)], dim=2)  # (B, N, 256) local + global
        return self.mlp2(f)  # (B, N, 256)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        f = self.point_features(points)  # (B, N, 256)
        h = max_pool_linear(f, self.mlp3.net[0])  # (B, 1024) = self.mlp3(f).max(dim=1).values
        return self.fc(h)  # (B, latent_dim)


class PointDecoder(nn.Module):
    """MLP decoder ``d_theta``: codes ``(B, latent_dim)`` -> points ``(B, n_points, 3)`` (notebook 04).

    Three fully connected layers of output 512, 1024 and ``3 * n_points`` (ReLU between, none at the end).
    """

    def __init__(self, latent_dim: int = 128, n_points: int = 1024):
        super().__init__()
        self.latent_dim = int(latent_dim)
        self.n_points = int(n_points)
        self.net = nn.Sequential(
            nn.Linear(self.latent_dim, 512),
            nn.ReLU(inplace=True),
            nn.Linear(512, 1024),
            nn.ReLU(inplace=True),
            nn.Linear(1024, 3 * self.n_points),
        )

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        out = self.net(z)  # (B, 3 * n_points)
        return out.reshape(z.shape[0], self.n_points, 3)  # (B, n_points, 3)


class PointCloudAE(nn.Module):
    """The shape auto-encoder: ``decode(encode(P))`` reconstructs a canonical point cloud (notebook 04).

    Any number of points goes in (the encoder does not care), ``n_out_points`` come out.
    ``batch_norm=False`` is the official encoder without BatchNorm (see :class:`PointNetEncoder`); in eval
    mode BatchNorm uses its running statistics, so the codes of a shape do not depend on its batch.
    """

    def __init__(self, latent_dim: int = 128, n_out_points: int = 1024, batch_norm: bool = True):
        super().__init__()
        if int(latent_dim) < 1 or int(n_out_points) < 1:
            raise ValueError(f"latent_dim and n_out_points must be positive, got {latent_dim}, {n_out_points}")
        self.latent_dim = int(latent_dim)
        self.n_out_points = int(n_out_points)
        self.batch_norm = bool(batch_norm)
        self.encoder = PointNetEncoder(latent_dim, batch_norm)
        self.decoder = PointDecoder(latent_dim, n_out_points)

    def hparams(self) -> dict:
        """The constructor arguments, stored in checkpoints so a mismatch can be reported clearly."""
        return {"latent_dim": self.latent_dim, "n_out_points": self.n_out_points, "batch_norm": self.batch_norm}

    def encode(self, points: torch.Tensor) -> torch.Tensor:
        """Canonical points ``(B, N, 3)`` -> shape codes ``(B, latent_dim)``."""
        return self.encoder(check_points(points))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Shape codes ``(B, latent_dim)`` -> points ``(B, n_out_points, 3)``."""
        if not isinstance(z, torch.Tensor) or z.ndim != 2 or z.shape[1] != self.latent_dim:
            got = tuple(z.shape) if isinstance(z, torch.Tensor) else type(z).__name__
            raise ValueError(f"decode: expected codes of shape (B, {self.latent_dim}), got {got}")
        return self.decoder(z)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(points))  # (B, n_out_points, 3)


def build_autoencoder(ae_cfg, batch_norm: bool = True) -> PointCloudAE:
    """The auto-encoder for an ``AEConfig`` (``cfg.ae``): latent size and output point count (notebook 04)."""
    return PointCloudAE(latent_dim=ae_cfg.latent_dim, n_out_points=ae_cfg.n_out_points, batch_norm=batch_norm)


def _as_points_tensor(points) -> torch.Tensor:
    t = torch.as_tensor(points, dtype=torch.float32) if not isinstance(points, torch.Tensor) else points.float()
    return check_points(t if t.ndim == 3 else t.unsqueeze(0), "points")


def _in_eval_batches(model: nn.Module, fn, x: torch.Tensor, batch_size: int) -> torch.Tensor:
    """``fn`` applied to ``x`` in batches of ``batch_size`` with ``model`` in eval mode and no gradient,
    concatenated; the model's mode is restored afterwards."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            return torch.cat([fn(x[s:s + batch_size]) for s in range(0, len(x), batch_size)])
    finally:
        model.train(was_training)


def encode_bank(model: PointCloudAE, points, batch_size: int = 64):
    """Shape codes of many point clouds: ``(M, N, 3)`` array or tensor -> ``(M, latent_dim)`` float32 numpy.

    The encoder runs in eval mode without gradient, in batches; the model's mode is restored afterwards.
    Introduced in notebook 04 (the ground-truth codes of the CenterSnap targets).
    """
    pts = _as_points_tensor(points)  # (M, N, 3)
    codes = _in_eval_batches(model, model.encode, pts, batch_size)
    return codes.numpy().astype(np.float32)  # (M, latent_dim)


def decode_codes(model: PointCloudAE, codes, batch_size: int = 64):
    """Point clouds of shape codes: ``(M, latent_dim)`` -> ``(M, n_out_points, 3)`` float32 numpy (notebook 04)."""
    z = torch.as_tensor(np.asarray(codes, dtype=np.float32))
    if z.ndim == 1:
        z = z.unsqueeze(0)
    out = _in_eval_batches(model, model.decode, z, batch_size)
    return out.numpy().astype(np.float32)  # (M, n_out_points, 3)


def reconstruct(model: PointCloudAE, points, batch_size: int = 64):
    """``decode(encode(points))`` without gradient: ``(M, N, 3)`` -> ``(M, n_out_points, 3)`` numpy (notebook 04)."""
    return decode_codes(model, encode_bank(model, points, batch_size), batch_size)
