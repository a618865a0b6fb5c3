"""Training the shape auto-encoder, and the shape codes it gives (notebook 04).

:func:`train_autoencoder` trains with Adam and a cosine schedule on the shape bank's train split,
checkpointing atomically so an interrupted run resumes; :func:`train_or_load_autoencoder` caches the
result beside the other weights; :func:`latent_codes` encodes every instance of a split (the targets the
CenterSnap network learns to predict, paper Sec. III-C).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from .. import shapes, weights
from ..config import Config, check_split
from ..losses import chamfer_distance
from ..models.autoencoder import PointCloudAE, build_autoencoder, encode_bank
from ..paths import ensure_dir, weights_dir
from ..utils import atomic_write
from ..weights import (
    AE_SECTIONS,
    load_autoencoder,
    load_checkpoint,
    load_state_checked,
    save_autoencoder,
    save_checkpoint,
)
from .common import check_training_allowed, cosine_lr


def training_batch(points: torch.Tensor, index: torch.Tensor, n_in: int, jitter: float,
                   generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """One auto-encoder batch: ``(input, target)`` for the rows ``index`` of ``points`` (notebook 04).

    The target is the full ground truth ``(B, P, 3)``; the input is a random subset of ``n_in`` of its
    points, drawn without replacement for each shape, plus Gaussian jitter of std ``jitter`` clipped at
    ``2 * jitter`` (as the official training clips 0.01 at 0.02).
    """
    target = points[index]  # (B, P, 3)
    b, p, _ = target.shape
    if not 1 <= n_in <= p:
        raise ValueError(f"n_in must be in [1, {p}] (points per shape), got {n_in}")
    subset = torch.rand(b, p, generator=generator).argsort(dim=1)[:, :n_in]  # (B, n_in) random subsets
    inp = torch.gather(target, 1, subset.unsqueeze(-1).expand(-1, -1, 3))  # (B, n_in, 3)
    if jitter > 0:
        noise = torch.randn(inp.shape, generator=generator) * jitter
        inp = inp + noise.clamp_(-2.0 * jitter, 2.0 * jitter)
    return inp, target


def _new_autoencoder(cfg: Config) -> PointCloudAE:
    """A freshly initialised auto-encoder; the initial weights depend only on ``cfg.ae.seed``."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.ae.seed)
        return build_autoencoder(cfg.ae)


def train_autoencoder(cfg: Config, points=None, checkpoint_path=None, checkpoint_every: int = 100,
                      resume: bool = True, progress: bool = True, callback=None,
                      model: PointCloudAE | None = None) -> tuple[PointCloudAE, dict]:
    """Train the shape auto-encoder of ``cfg`` with Adam and a cosine schedule; return ``(model, history)``.

    Introduced in notebook 04. ``points`` is the ``(M, P, 3)`` training set (default: the train split of
    the shape bank, ``cfg.instances_per_category("train")`` instances per category). Each step draws ``cfg.ae.batch_size``
    distinct shapes, feeds a jittered random subset of ``cfg.ae.n_in_points`` of their points to the
    encoder and minimises the Chamfer distance of the decoded ``cfg.ae.n_out_points`` to the full ground
    truth. Every ``checkpoint_every`` steps the state is saved atomically to ``checkpoint_path`` (default
    ``weights.checkpoint_path(cfg, "ae")``; ``None`` with ``checkpoint_every=0`` saves nothing); with ``resume=True``
    a matching checkpoint is continued. ``callback(step, loss)`` is called after every step (a live plot;
    raising in it interrupts training). ``model`` trains a given auto-encoder instead of a fresh
    ``build_autoencoder(cfg.ae)`` (notebook 04 compares the official encoder without BatchNorm).
    ``history`` holds the per-step ``loss`` and ``lr`` and ``seconds``.
    """
    a = cfg.ae
    if points is None:
        points = shapes.shape_bank("train", cfg.instances_per_category("train")).points
    points = torch.as_tensor(np.asarray(points, dtype=np.float32))
    if points.ndim != 3 or points.shape[2] != 3 or len(points) < 1:
        raise ValueError(f"train_autoencoder: expected points (M, P, 3), got {tuple(points.shape)}")
    batch = min(a.batch_size, len(points))
    model = _new_autoencoder(cfg) if model is None else model
    optimizer = torch.optim.Adam(model.parameters(), lr=a.lr)
    generator = torch.Generator().manual_seed(a.seed)
    losses, lrs, step, seconds = [], [], 0, 0.0
    warmup = max(1, a.steps // 50)
    key = {"fingerprint": cfg.fingerprint(*AE_SECTIONS), "n_shapes": int(len(points)), **model.hparams()}
    if checkpoint_path is None and checkpoint_every:
        checkpoint_path = weights.checkpoint_path(cfg, "ae")
    if resume and checkpoint_path is not None and Path(checkpoint_path).exists():
        ck = load_checkpoint(checkpoint_path)
        if ck.get("key") == key:
            weights.require_keys(ck, ("model", "optimizer", "rng", "loss", "lr", "step", "seconds"), checkpoint_path,
                                 "auto-encoder training checkpoint")
            load_state_checked(model, ck["model"], f"checkpoint {checkpoint_path}")
            optimizer.load_state_dict(ck["optimizer"])
            generator.set_state(ck["rng"])
            losses, lrs = ck["loss"].tolist(), ck["lr"].tolist()
            step, seconds = int(ck["step"]), float(ck["seconds"])

    model.train()
    bar = tqdm(total=a.steps, initial=step, desc=f"auto-encoder ({cfg.name})", disable=not progress)
    t0 = time.perf_counter() - seconds
    while step < a.steps:
        lr = cosine_lr(step, a.steps, a.lr, warmup)
        for group in optimizer.param_groups:
            group["lr"] = lr
        index = torch.randperm(len(points), generator=generator)[:batch]  # (B,) distinct shapes
        inp, target = training_batch(points, index, a.n_in_points, a.jitter, generator)
        loss = chamfer_distance(model(inp), target)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        step += 1
        losses.append(loss.item())
        lrs.append(lr)
        bar.update(1)
        if step % 10 == 0 or step == a.steps:
            bar.set_postfix(chamfer=f"{np.mean(losses[-10:]):.2e}")
        if checkpoint_every and checkpoint_path is not None and (step % checkpoint_every == 0):
            save_checkpoint(checkpoint_path, {
                "key": key, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "rng": generator.get_state(), "step": step, "seconds": time.perf_counter() - t0,
                "loss": torch.tensor(losses, dtype=torch.float64), "lr": torch.tensor(lrs, dtype=torch.float64)})
        if callback is not None:
            callback(step, losses[-1])
    bar.close()
    model.eval()
    history = {"loss": losses, "lr": lrs, "seconds": time.perf_counter() - t0}
    return model, history


def train_or_load_autoencoder(cfg: Config, force: bool = False, progress: bool = True,
                              callback=None, allow_training: bool | None = None) -> PointCloudAE:
    """The preset's trained auto-encoder: cached weights when present, else train and cache (notebook 04).

    The weights file is ``weights.trained_path(cfg, "ae")``; an interrupted training resumes from its checkpoint.
    The returned model is in eval mode and carries ``model.history`` (loss per step, seconds).
    ``allow_training``: see ``common.check_training_allowed``.
    """
    check_training_allowed(cfg, "ae", force, allow_training)
    found = None if force else weights.find(cfg, "ae")
    if found is not None:
        model, history = load_autoencoder(found[0], cfg)
        model.weights_file, model.weights_source = found
    else:
        path = weights.trained_path(cfg, "ae")
        ensure_dir(path.parent)
        ck = weights.checkpoint_path(cfg, "ae")
        model, history = train_autoencoder(cfg, checkpoint_path=ck, resume=not force, progress=progress,
                                           callback=callback)
        save_autoencoder(path, model, cfg, history)
        if ck.exists():
            ck.unlink()
        model.weights_file, model.weights_source = path, "trained"
    model.history = history
    return model


def latent_codes_path(cfg: Config, split: str) -> Path:
    """Cache file of the shape codes of a split, beside the auto-encoder weights."""
    check_split(split)
    found = weights.find(cfg, "ae")
    origin = found[1] if found else "trained"  # codes of the shipped and of a trained encoder differ
    return weights_dir() / f"latent_codes_{cfg.name}_{cfg.fingerprint(*AE_SECTIONS)}_{origin}_{split}.npz"


def latent_codes(cfg: Config, split: str, progress: bool = True) -> dict:
    """Shape codes of every instance of a split: ``{shape_id: np.ndarray (latent_dim,) float32}`` (notebook 04).

    The ground-truth codes the CenterSnap network learns to predict (paper Sec. III-C: ``z = g_phi(P)``):
    the trained encoder in eval mode applied to each instance's first ``cfg.ae.n_in_points`` ground-truth
    points (a uniform random subset, as in training, without jitter). Deterministic; cached beside the
    weights.
    """
    path = latent_codes_path(cfg, split)
    n = cfg.instances_per_category(split)
    if path.exists():
        with np.load(path, allow_pickle=False) as z:
            ids, codes = z["shape_ids"], z["codes"]
        if len(ids) == n * len(shapes.CATEGORY_IDS) and codes.shape[1] == cfg.ae.latent_dim:
            return {int(i): c for i, c in zip(ids, codes)}
    model = train_or_load_autoencoder(cfg, progress=progress)
    bank = shapes.shape_bank(split, n)
    codes = encode_bank(model, bank.points[:, : cfg.ae.n_in_points])  # (M, latent_dim)
    with atomic_write(path) as f:
        np.savez(f, shape_ids=bank.shape_ids, codes=codes)
    return {int(i): c for i, c in zip(bank.shape_ids, codes)}
