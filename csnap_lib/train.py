"""Training loops with cached, resumable weights: ``python -m csnap_lib.train --preset course [--only NAME]``.

Every model the course needs is trained by one function and cached under ``paths.weights_dir()``, keyed by
the configuration sections it depends on (``Config.fingerprint``). ``train_or_load(cfg, what)`` returns the
cached model when the key matches and trains it otherwise. While training, a checkpoint (weights,
optimizer state, step and random state) is written atomically every few steps; a rerun after an
interruption continues from it. The command line trains everything selected with ``--only``
(default: all) for one preset.

Sections: the shape auto-encoder (notebook ``04``), then the CenterSnap network.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from . import weights
from .config import Config, preset
from .models.autoencoder import PointCloudAE, build_autoencoder, encode_bank
from .paths import ensure_dir, weights_dir
from .utils import atomic_write
from .weights import (  # noqa: F401  (re-exported: notebooks and tests name them as train.*)
    AE_SECTIONS,
    NET_SECTIONS,
    load_autoencoder,
    load_checkpoint,
    load_network,
    load_state_checked,
    save_autoencoder,
    save_checkpoint,
    save_network,
)

TRAINERS: dict = {}
"""name -> ``fn(cfg, force=False, progress=True) -> model``; filled by :func:`register_trainer`."""


def register_trainer(name: str):
    """Decorator: make ``fn(cfg, force=False, progress=True)`` available as ``train_or_load(cfg, name)``."""

    def deco(fn):
        TRAINERS[name] = fn
        return fn

    return deco


QUICK_PRESETS = ("tiny",)  # presets whose models train in about a minute; others train only when asked


def train_or_load(cfg: Config, what: str = "ae", force: bool = False, progress: bool = True,
                  allow_training: bool | None = None, **kwargs):
    """The trained model ``what`` of preset ``cfg``: weights from ``weights.find``, else train (notebook 04).

    ``what`` is a key of :data:`TRAINERS` (``"ae"``: the shape auto-encoder, ``"net"``: the network).
    ``force=True`` retrains. Training that takes long never starts by surprise: with
    ``allow_training=None`` only the quick presets (:data:`QUICK_PRESETS`) train; for the others a
    ``FileNotFoundError`` says what to run (``make weights`` passes ``allow_training=True``).
    """
    if not isinstance(cfg, Config):
        raise ValueError(f"train_or_load: expected a Config (csnap_lib.config.preset(...)), got {type(cfg).__name__}")
    if what not in TRAINERS:
        raise ValueError(f"train_or_load: unknown model {what!r}; expected one of {sorted(TRAINERS)}")
    if allow_training is None:
        allow_training = cfg.name in QUICK_PRESETS
    if not allow_training and (force or weights.find(cfg, what) is None):
        raise FileNotFoundError(weights.missing_message(cfg, (what,)) or f"retraining {what} needs allow_training=True")
    return TRAINERS[what](cfg, force=force, progress=progress, **kwargs)


def ae_weights_path(cfg: Config) -> Path:
    """Where training writes the auto-encoder: ``<data root>/trained/autoencoder_<name>_<fingerprint>.pt``."""
    return weights.trained_path(cfg, "ae")


def ae_checkpoint_path(cfg: Config) -> Path:
    """The in-progress checkpoint beside the trained weights (deleted when training finishes)."""
    return weights.checkpoint_path(cfg, "ae")


def net_weights_path(cfg: Config) -> Path:
    """Where training writes the network: ``<data root>/trained/centersnap_<name>_<fingerprint>.pt`` (notebook 07)."""
    return weights.trained_path(cfg, "net")


def net_checkpoint_path(cfg: Config) -> Path:
    """The resumable training state beside the trained weights (removed when training finishes)."""
    return weights.checkpoint_path(cfg, "net")


def cosine_lr(step: int, total: int, lr: float, warmup: int = 0, final_frac: float = 0.01) -> float:
    """Learning rate at ``step``: linear warm-up over ``warmup`` steps, then cosine decay to ``final_frac * lr``."""
    if warmup > 0 and step < warmup:
        return lr * (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, total - warmup))
    return lr * (final_frac + (1.0 - final_frac) * 0.5 * (1.0 + math.cos(math.pi * t)))


# ---- shape auto-encoder ---------------------------------------------------------------------------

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
    the shape bank, ``cfg.shapes.n_train`` instances per category). Each step draws ``cfg.ae.batch_size``
    distinct shapes, feeds a jittered random subset of ``cfg.ae.n_in_points`` of their points to the
    encoder and minimises the Chamfer distance of the decoded ``cfg.ae.n_out_points`` to the full ground
    truth. Every ``checkpoint_every`` steps the state is saved atomically to ``checkpoint_path`` (default
    :func:`ae_checkpoint_path`; ``None`` with ``checkpoint_every=0`` saves nothing); with ``resume=True``
    a matching checkpoint is continued. ``callback(step, loss)`` is called after every step (a live plot;
    raising in it interrupts training). ``model`` trains a given auto-encoder instead of a fresh
    ``build_autoencoder(cfg.ae)`` (notebook 04 compares the official encoder without BatchNorm).
    ``history`` holds the per-step ``loss`` and ``lr`` and ``seconds``.
    """
    from tqdm.auto import tqdm

    from .losses import chamfer_distance

    a = cfg.ae
    if points is None:
        from . import shapes

        points = shapes.shape_bank("train", cfg.shapes.n_train).points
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
        checkpoint_path = ae_checkpoint_path(cfg)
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


@register_trainer("ae")
def train_or_load_autoencoder(cfg: Config, force: bool = False, progress: bool = True,
                              callback=None) -> PointCloudAE:
    """The preset's trained auto-encoder: cached weights when present, else train and cache (notebook 04).

    The weights file is :func:`ae_weights_path`; an interrupted training resumes from its checkpoint.
    The returned model is in eval mode and carries ``model.history`` (loss per step, seconds).
    """
    found = None if force else weights.find(cfg, "ae")
    if found is not None:
        model, history = load_autoencoder(found[0], cfg)
        model.weights_file, model.weights_source = found
    else:
        path = ae_weights_path(cfg)
        ensure_dir(path.parent)
        ck = ae_checkpoint_path(cfg)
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
    if split not in ("train", "val", "test"):
        raise ValueError(f"split must be 'train', 'val' or 'test', got {split!r}")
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
    from . import shapes

    path = latent_codes_path(cfg, split)
    n = {"train": cfg.shapes.n_train, "val": cfg.shapes.n_val, "test": cfg.shapes.n_test}[split]
    if path.exists():
        with np.load(path, allow_pickle=False) as z:
            ids, codes = z["shape_ids"], z["codes"]
        if len(ids) == n * len(shapes.CATEGORY_IDS) and codes.shape[1] == cfg.ae.latent_dim:
            return {int(i): c for i, c in zip(ids, codes)}
    model = train_or_load(cfg, "ae", progress=progress)
    bank = shapes.shape_bank(split, n)
    codes = encode_bank(model, bank.points[:, : cfg.ae.n_in_points])  # (M, latent_dim)
    with atomic_write(path) as f:
        np.savez(f, shape_ids=bank.shape_ids, codes=codes)
    return {int(i): c for i, c in zip(bank.shape_ids, codes)}


# ---- CenterSnap network ----------------------------------------------------------------------------
# Joint training (paper Sec. III-D and IV; notebook 07): the combined loss of `losses.centersnap_loss`, Adam
# with a linear warm-up and a cosine decay, on-the-fly depth noise and colour jitter, a DataLoader with
# workers, channels_last + bf16 autocast where the CPU supports it (CUDA when present), validation every
# epoch with losses and quick pose figures, early stopping on the validation loss, atomic per-epoch
# checkpoints with resume, and data-parallel training under `torchrun` (DistributedDataParallel; gloo on
# CPU, NCCL on GPU; each rank reads its own shard of the training scenes).

def color_jitter(rgb: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """Random brightness, contrast, saturation and hue of a uint8 image (H, W, 3) (notebook 07)."""
    # every step is a 3x3 colour matrix (or a shift); they are combined first and applied once, channel by
    # channel (a small BLAS call per image costs milliseconds of thread wake-up on a busy 2-core CPU)
    b = rng.uniform(1 - 0.3 * strength, 1 + 0.3 * strength)  # brightness
    c = rng.uniform(1 - 0.25 * strength, 1 + 0.25 * strength)  # contrast (about the image mean)
    sat = rng.uniform(1 - 0.3 * strength, 1 + 0.3 * strength)  # saturation (about the grey level)
    a = rng.uniform(-0.05, 0.05) * strength * 2 * np.pi  # hue: a rotation of the chroma plane of YIQ
    luma = np.array([0.299, 0.587, 0.114])
    yiq = np.array([luma, [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
    rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    M = np.linalg.inv(yiq) @ rot @ yiq @ (sat * np.eye(3) + (1 - sat) * np.outer(np.ones(3), luma)) * (b * c)
    mean = float(rgb.mean()) / 255.0 * b
    offset = (1 - c) * mean * (M.sum(axis=1) / (b * c))  # the contrast pivot, carried through the colour steps
    x = rgb.astype(np.float32) * np.float32(1 / 255.0)
    out = np.empty(rgb.shape, np.uint8)
    for k in range(3):
        ch = x[..., 0] * np.float32(M[k, 0]) + x[..., 1] * np.float32(M[k, 1]) + x[..., 2] * np.float32(M[k, 2])
        out[..., k] = np.clip((ch + np.float32(offset[k])) * 255 + 0.5, 0, 255).astype(np.uint8)
    return out


class NetSamples:
    """Training samples of the network: scene files -> (input, ground-truth maps) (notebook 07).

    Item ``k`` reads scene ``order[k]``, builds its maps with ``targets.build_targets`` from the frozen
    encoder's ``codes``, and with ``augment`` corrupts the input depth (``depth_noise``; a share
    ``NetConfig.p_clean_depth`` of the samples keeps it clean) and jitters the colour with a generator
    seeded by ``(seed, epoch, scene index)``, so a resumed run sees the same data.
    :meth:`set_epoch` reshuffles (deterministically) and draws new augmentations.
    """

    def __init__(self, root, codes, cfg: Config, augment: bool, seed: int = 0, rank: int = 0, world: int = 1,
                 cache: bool = True):
        from .dataset import SceneDataset

        self.scenes = SceneDataset(root, expect_size=cfg.image_size)
        self.cache = {} if cache else None  # decoded scenes, kept in memory after the first epoch
        self.codes, self.cfg, self.augment, self.seed = codes, cfg, augment, int(seed)
        self.rank, self.world = int(rank), int(world)
        self.per_rank = len(self.scenes) // self.world
        if self.per_rank == 0:
            raise ValueError(f"{root}: {len(self.scenes)} scenes cannot be shared by {self.world} ranks")
        self.set_epoch(0)

    def set_epoch(self, epoch: int) -> None:
        """Shuffle for ``epoch`` (training) and take this rank's shard; keep file order otherwise."""
        self.epoch = int(epoch)
        n = len(self.scenes)
        order = np.random.default_rng([self.seed, self.epoch]).permutation(n) if self.augment else np.arange(n)
        self.order = order[: self.per_rank * self.world][self.rank::self.world]  # this rank's shard

    def __len__(self) -> int:
        return len(self.order)

    def __getitem__(self, k: int) -> dict:
        from . import depth_noise, targets

        index = int(self.order[k])
        if self.cache is None:
            scene = self.scenes[index]
        else:
            scene = self.cache.get(index)
            if scene is None:
                scene = self.cache[index] = self.scenes[index]
        tg = targets.build_targets(scene, self.codes, self.cfg)
        rgb, depth = scene["rgb"], scene["depth"]
        if self.augment:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            if rng.random() >= self.cfg.net.p_clean_depth:  # else the input keeps the clean depth
                depth = depth_noise.add_depth_noise(depth, rng)
            rgb = color_jitter(rgb, rng)
        return {"rgb": np.ascontiguousarray(rgb.transpose(2, 0, 1)),  # (3, H, W) uint8
                "input_depth": depth[None].astype(np.float32),  # (1, H, W) m, noisy when augmenting
                "heatmap": tg["heatmap"], "params": tg["params"], "mask": tg["mask"],
                "semantic": tg["semantic"], "depth": tg["depth"], "weight": tg["weight"], "facing": tg["facing"],
                "latent_unit": tg["latent_unit"], "index": index}


def collate_net(items: list) -> dict:
    """Batch :class:`NetSamples` items: ``rgb (B,3,H,W)`` float in [0, 1], ``input_depth (B,1,H,W)`` m and
    the target maps of ``targets.stack_targets``."""
    from . import targets

    batch = targets.stack_targets(items)
    batch["rgb"] = torch.from_numpy(np.stack([it["rgb"] for it in items])).float().div_(255.0)
    batch["input_depth"] = torch.from_numpy(np.stack([it["input_depth"] for it in items]))
    batch["index"] = torch.tensor([it["index"] for it in items])
    return batch


def to_device(batch: dict, device) -> dict:
    """A batch of :func:`collate_net` on ``device``; the image inputs in ``channels_last`` (notebook 07)."""
    out = {}
    for k, v in batch.items():
        v = v.to(device, non_blocking=True)
        out[k] = v.contiguous(memory_format=torch.channels_last) if k in ("rgb", "input_depth") else v
    return out


def distributed_context() -> tuple[int, int]:
    """``(rank, world_size)``; starts the process group when launched by ``torchrun`` (gloo on CPU, NCCL on GPU)."""
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
        if torch.cuda.is_available():
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    return dist.get_rank(), dist.get_world_size()


def quick_pose_figures(outputs: dict, batch: dict, cfg: Config) -> dict:
    """Validation figures read at the ground-truth centre cells (no peak search, notebook 07).

    For every object with a peak: is the predicted heatmap above ``peak_threshold`` at its centre cell
    (``centre_recall``), the rotation error there after SVD+ (symmetry-aware for bottle, bowl and can), the
    translation error and, for cameras, laptops and mugs when the model has facing bins, the error of the
    classified facing angle. Returns sums and counts to be averaged over the validation set.
    """
    from scipy import ndimage

    from . import geometry
    from .inference import facing_from_logits
    from .targets import ROTATION, SCALE, TRANSLATION

    heat = outputs["heatmap"][:, 0].float().cpu().numpy()  # (B, h, w)
    pred = outputs["params"].float().cpu().numpy()  # (B, 141, h, w)
    gt_heat = batch["heatmap"][:, 0].cpu().numpy()
    gt = batch["params"].cpu().numpy()
    sem = batch["semantic"].cpu().numpy()
    face = outputs["facing"].float().cpu() if "facing" in outputs and "facing" in batch else None
    gt_face = batch["facing"].cpu().numpy() if face is not None else None
    out = {"n": 0, "found": 0, "rot_deg": 0.0, "trans_cm": 0.0, "scale_pct": 0.0, "facing_n": 0, "facing_deg": 0.0}
    for b in range(heat.shape[0]):
        g = gt_heat[b]
        peaks = np.argwhere((g == ndimage.maximum_filter(g, size=3, mode="constant")) & (g > 0.5))  # GT centres
        for i, j in peaks:
            cid = int(sem[b, i, j])
            Rp = geometry.svd_plus(pred[b, ROTATION, i, j].reshape(3, 3))
            Rg = gt[b, ROTATION, i, j].reshape(3, 3)
            out["n"] += 1
            out["found"] += int(heat[b, i, j] >= cfg.net.peak_threshold)
            out["rot_deg"] += geometry.rotation_error_deg(Rp, Rg, symmetric=cid in geometry.SYMMETRIC_CLASS_IDS)
            out["trans_cm"] += 100 * float(np.linalg.norm(pred[b, TRANSLATION, i, j] - gt[b, TRANSLATION, i, j]))
            out["scale_pct"] += 100 * abs(float(pred[b, SCALE, i, j][0] / gt[b, SCALE, i, j][0]) - 1)
            if face is not None and np.isfinite(gt_face[b, i, j]):
                a = float(facing_from_logits(face[b, :, i, j][None])[0][0])
                out["facing_n"] += 1
                out["facing_deg"] += abs((a - float(gt_face[b, i, j]) + 180.0) % 360.0 - 180.0)
    return out


def make_loader(samples, cfg: Config, shuffle_workers: bool, device) -> "torch.utils.data.DataLoader":
    """A DataLoader of :class:`NetSamples` batches (``cfg.net.batch_size``, ``cfg.net.num_workers`` workers);
    with ``shuffle_workers`` the last partial batch is dropped, as in training (notebook 07)."""
    workers = cfg.net.num_workers
    return torch.utils.data.DataLoader(
        samples, batch_size=cfg.net.batch_size, shuffle=False, drop_last=shuffle_workers,
        num_workers=workers, collate_fn=collate_net, pin_memory=device.type == "cuda",
        persistent_workers=False, prefetch_factor=2 if workers else None)


@torch.no_grad()
def validate(model, loader, cfg: Config, device, max_batches: int | None = None) -> dict:
    """Mean validation losses (clean input depth) and quick pose figures (notebook 07)."""
    from .losses import centersnap_loss
    from .models.centersnap import autocast_context

    model.eval()
    sums: dict = {}
    pose: dict = {}
    batches, has_facing = 0, False
    for k, batch in enumerate(loader):
        if max_batches is not None and k >= max_batches:
            break
        batch = to_device(batch, device)
        with autocast_context(device):
            out = model(batch["rgb"], batch["input_depth"])
        total, parts = centersnap_loss(out, batch, cfg)
        has_facing = has_facing or "facing" in out
        for name, v in {"total": total, **parts}.items():
            sums[name] = sums.get(name, 0.0) + float(v)
        for name, v in quick_pose_figures(out, batch, cfg).items():
            pose[name] = pose.get(name, 0) + v
        batches += 1
    res = {f"val_{k}": v / max(batches, 1) for k, v in sums.items()}
    n = max(pose.get("n", 0), 1)
    res.update(val_centre_recall=pose.get("found", 0) / n, val_rot_deg=pose.get("rot_deg", 0.0) / n,
               val_trans_cm=pose.get("trans_cm", 0.0) / n, val_scale_pct=pose.get("scale_pct", 0.0) / n)
    if has_facing:  # mean facing-angle error of the cameras, laptops and mugs at their centres (facing bins)
        res["val_facing_deg"] = pose["facing_deg"] / pose["facing_n"] if pose.get("facing_n") else float("nan")
    return res


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state()}


def make_adam(params, lr: float) -> "torch.optim.Adam":
    """Adam for the network: the fused implementation where this torch has it (one kernel over all
    parameters, nearly twice as fast on 2 CPU threads; see docs/experiments.md, "Inference model and fused
    heads"), the default one otherwise. Both keep the same state, so checkpoints resume with either."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):  # no fused kernel for this device / dtype / version
        return torch.optim.Adam(params, lr=lr)


def network_train_step(model, opt, batch: dict, cfg: Config, device, lr: float) -> tuple:
    """One optimiser step of joint training on a batch already on ``device``; returns ``(total, parts)``.

    Autocast forward (bf16 where the CPU has it), the combined loss of ``losses.centersnap_loss``, backward,
    gradient clipping at norm 10 and an Adam step at learning rate ``lr``. ``python -m csnap_lib.bench``
    (``train_step_s``) times exactly this function.
    """
    from .losses import centersnap_loss
    from .models.centersnap import autocast_context

    for group in opt.param_groups:
        group["lr"] = lr
    with autocast_context(device):
        out = model(batch["rgb"], batch["input_depth"])
    total, parts = centersnap_loss(out, batch, cfg)
    opt.zero_grad(set_to_none=True)
    total.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
    opt.step()
    return total, parts


LOG_EVERY = 25  # steps per entry of the per-step training log (history["steps"])


def _append_step_log(history: dict, step: int, window: dict) -> None:
    """Add one entry to ``history["steps"]``: the step and each loss term's mean since the previous entry."""
    log = history.setdefault("steps", {"step": []})
    n = max(1, step - (log["step"][-1] if log["step"] else 0))
    log["step"].append(int(step))
    for name, v in window.items():
        log.setdefault(name, []).append(float(v) / n)


def train_network(cfg: Config, *, epochs: int | None = None, max_steps: int | None = None,
                  stop_after_epochs: int | None = None, checkpoint_path=None, weights_path=None,
                  progress: bool = True, on_epoch_end=None, device=None, max_val_scenes: int | None = None):
    """Train the CenterSnap network of preset ``cfg`` (resuming from its checkpoint); returns ``(model, history)``.

    ``epochs`` overrides ``cfg.net.epochs``; ``max_steps`` caps the optimiser steps per epoch (short demos);
    ``stop_after_epochs`` ends this call early after that many epochs *without* finishing training (used to
    demonstrate and test resuming). ``on_epoch_end(history)`` is called after each validation (live plots).
    ``max_val_scenes`` validates on the first that many validation scenes only (short demos; ``None``: all).
    The best epoch's weights (lowest validation loss) are written to ``weights_path`` at the end.
    """
    from tqdm.auto import tqdm

    from . import dataset
    from .models.centersnap import build_model, default_device

    rank, world = distributed_context()
    device = torch.device(device) if device is not None else default_device()
    epochs = cfg.net.epochs if epochs is None else int(epochs)
    checkpoint_path = Path(checkpoint_path or net_checkpoint_path(cfg))
    weights_path = Path(weights_path or net_weights_path(cfg))
    if rank == 0:
        for split in ("train", "val"):
            dataset.ensure_split(cfg, split, progress=progress)
        latent_codes(cfg, "train", progress=progress)
        latent_codes(cfg, "val", progress=progress)
    if world > 1:
        torch.distributed.barrier()
    from .paths import split_dir

    # one dict for both splits, so the automatic loss unit of the codes (targets.latent_unit) is the same
    codes = {**latent_codes(cfg, "train", progress=False), **latent_codes(cfg, "val", progress=False)}
    train_set = NetSamples(split_dir(cfg.name, "train"), codes, cfg, augment=True, seed=cfg.net.seed,
                           rank=rank, world=world)
    val_set = NetSamples(split_dir(cfg.name, "val"), codes, cfg, augment=False)
    if max_val_scenes is not None:
        if int(max_val_scenes) < 1:
            raise ValueError(f"max_val_scenes must be at least 1, got {max_val_scenes}")
        val_set.order = val_set.order[: int(max_val_scenes)]
    torch.manual_seed(cfg.net.seed)
    model = build_model(cfg, device)
    steps_per_epoch = len(train_set) // cfg.net.batch_size
    if max_steps is not None:
        steps_per_epoch = min(steps_per_epoch, int(max_steps))
    if steps_per_epoch == 0:
        raise ValueError(f"{len(train_set)} training scenes per rank are fewer than one batch of {cfg.net.batch_size}")
    total_steps = epochs * steps_per_epoch
    opt = make_adam(model.parameters(), cfg.net.lr)
    history: dict = {"epoch": [], "step": [], "lr": [], "time_s": []}
    state = {"epoch": 0, "step": 0, "best": math.inf, "bad_epochs": 0, "elapsed": 0.0}
    if checkpoint_path.exists():
        ck = weights.require_keys(load_checkpoint(checkpoint_path), ("model", "optimizer", "history", "state", "rng"),
                                  checkpoint_path, "network training checkpoint")
        if ck.get("fingerprint") != cfg.fingerprint(*NET_SECTIONS):
            raise ValueError(f"{checkpoint_path} belongs to another configuration; delete it to start afresh")
        load_state_checked(model, ck["model"], source=str(checkpoint_path))
        opt.load_state_dict(ck["optimizer"])
        history, state = ck["history"], ck["state"]
        torch.set_rng_state(ck["rng"]["torch"])
        if progress and rank == 0:
            print(f"resuming from {checkpoint_path.name}: epoch {state['epoch']}, step {state['step']}")
    best_path = weights_path.with_name(weights_path.stem + ".best.pt")
    ddp = model
    if world > 1:
        ddp = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    val_loader = make_loader(val_set, cfg, False, device)
    epochs_this_call = 0
    while state["epoch"] < epochs and state["bad_epochs"] < cfg.net.patience:
        epoch = state["epoch"]
        t0 = time.perf_counter()
        train_set.set_epoch(epoch)
        ddp.train()
        sums: dict = {}
        window: dict = {}  # loss terms summed since the last entry of the per-step log
        bar = tqdm(total=steps_per_epoch, desc=f"epoch {epoch + 1}/{epochs}", unit="step",
                   disable=not progress or rank != 0, leave=False)
        for k, batch in enumerate(make_loader(train_set, cfg, True, device)):
            if k >= steps_per_epoch:
                break
            batch = to_device(batch, device)
            lr = cosine_lr(state["step"], total_steps, cfg.net.lr, cfg.net.warmup_steps)
            total, parts = network_train_step(ddp, opt, batch, cfg, device, lr)
            state["step"] += 1
            for name, v in {"total": total.detach(), **parts}.items():
                sums[name] = sums.get(name, 0.0) + float(v)
                window[name] = window.get(name, 0.0) + float(v)
            if state["step"] % LOG_EVERY == 0 or k == steps_per_epoch - 1:
                _append_step_log(history, state["step"], window)
                window = {}
            bar.update()
            bar.set_postfix(loss=f"{float(total.detach()):.3f}")
        bar.close()
        state["epoch"] += 1
        state["elapsed"] += time.perf_counter() - t0
        if rank == 0:
            val = validate(model, val_loader, cfg, device)
            row = {f"train_{k}": v / steps_per_epoch for k, v in sums.items()} | val
            for key, v in row.items():
                history.setdefault(key, []).append(float(v))
            history["epoch"].append(state["epoch"])
            history["step"].append(state["step"])
            history["lr"].append(opt.param_groups[0]["lr"])
            history["time_s"].append(state["elapsed"])
            if val["val_total"] < state["best"] - 1e-4:
                state["best"], state["bad_epochs"] = val["val_total"], 0
                save_network(best_path, model, cfg, history)
            else:
                state["bad_epochs"] += 1
            save_checkpoint(checkpoint_path, {
                "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                "optimizer": opt.state_dict(), "history": history, "state": state, "rng": _rng_state(),
                "fingerprint": cfg.fingerprint(*NET_SECTIONS)})
            if progress:
                print(f"epoch {state['epoch']:2d}: train {row['train_total']:.3f}  val {val['val_total']:.3f}  "
                      f"centre recall {val['val_centre_recall']:.2f}  rot {val['val_rot_deg']:.1f} deg  "
                      f"trans {val['val_trans_cm']:.1f} cm  "
                      + (f"facing {val['val_facing_deg']:.1f} deg  " if "val_facing_deg" in val else "")
                      + f"({state['elapsed']:.0f} s)", flush=True)
            if on_epoch_end is not None:
                on_epoch_end(history)
        if world > 1:  # everyone follows rank 0's early-stopping decision
            flag = [state["bad_epochs"]]
            torch.distributed.broadcast_object_list(flag, src=0)
            state["bad_epochs"] = flag[0]
        epochs_this_call += 1
        if stop_after_epochs is not None and epochs_this_call >= stop_after_epochs and state["epoch"] < epochs:
            return model, history
    if rank == 0:
        if best_path.exists():
            best = load_checkpoint(best_path)
            model.load_state_dict(best["model"])
        save_network(weights_path, model, cfg, history)
        best_path.unlink(missing_ok=True)
        checkpoint_path.unlink(missing_ok=True)
    if world > 1:
        torch.distributed.barrier()
    return model.eval(), history


@register_trainer("net")
def train_or_load_network(cfg: Config, force: bool = False, progress: bool = True, **kwargs):
    """The trained CenterSnap network of preset ``cfg``: cached weights when they match, else train (notebook 07)."""
    found = None if force else weights.find(cfg, "net")
    if found is not None:
        model = load_network(found[0], cfg)[0]
        model.weights_file, model.weights_source = found
        return model
    path = net_weights_path(cfg)
    if force:
        path.unlink(missing_ok=True)
    model = train_network(cfg, progress=progress, **kwargs)[0]
    model.weights_file, model.weights_source = path, "trained"
    return model


# ---- command line (keep this section last) --------------------------------------------------------


def parameter_checksum(model: torch.nn.Module) -> str:
    """A hash of every parameter's bytes: equal on all data-parallel ranks when they stay in sync."""
    import hashlib

    h = hashlib.sha256()
    for name, p in sorted(model.state_dict().items()):
        if p.is_floating_point() and "running" not in name:  # BatchNorm statistics are per rank
            h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def main(argv=None, prog: str = "python -m csnap_lib.train") -> None:
    """Train and cache every selected model of a preset (``make weights`` calls this).

    Under ``torchrun --nproc_per_node N`` the network trains data-parallel (each rank on its shard of the
    scenes); the auto-encoder is small and trains on rank 0 before the others start.
    """
    from .cli import non_negative_int, positive_int
    from .config import PRESET_NAMES

    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default=None, choices=PRESET_NAMES, help="tiny, course or paper (default: CSNAP_FAST decides)")
    parser.add_argument("--only", nargs="+", choices=sorted(TRAINERS), help="models to train (default: all)")
    parser.add_argument("--force", action="store_true", help="retrain even when cached weights exist")
    parser.add_argument("--threads", type=positive_int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--epochs", type=positive_int, help="network epochs (default: the preset's)")
    parser.add_argument("--max-steps", type=positive_int, help="cap the network's optimiser steps per epoch (short runs)")
    parser.add_argument("--sync-report", type=Path,
                        help="write each rank's parameter checksum to DIR/rank<R>.txt (checks data-parallel sync)")
    parser.add_argument("--quick-eval", type=non_negative_int, default=None, metavar="N",
                        help="after training, evaluate on N test scenes (default: all of the preset's test split; 0: skip)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = preset(args.preset)
    if args.epochs is not None:
        cfg = cfg.replace(net={"epochs": args.epochs})
    os.environ[weights.CHOICE_ENV] = "trained"  # this command trains your own weights; the shipped ones stay
    rank, world = distributed_context()
    names = args.only or sorted(TRAINERS)
    if "net" in names and "ae" not in names and weights.find(cfg, "ae") is None:
        names = ["ae", *names]  # the network learns the auto-encoder's codes
    for name in names:
        t0 = time.perf_counter()
        if name == "net":
            kwargs = {"max_steps": args.max_steps} if args.max_steps else {}
            model = train_or_load(cfg, name, force=args.force, allow_training=True, **kwargs)
        else:
            if rank == 0:
                train_or_load(cfg, name, force=args.force, allow_training=True)
            if world > 1:
                torch.distributed.barrier()
            continue
        if rank == 0:
            where = getattr(model, "weights_file", None)
            print(f"{name}: ready for preset {cfg.name!r} in {time.perf_counter() - t0:.1f} s"
                  + (f" ({model.weights_source} weights: {where})" if where else ""), flush=True)
        if args.sync_report is not None:
            ensure_dir(args.sync_report)
            (args.sync_report / f"rank{rank}.txt").write_text(parameter_checksum(model) + "\n")
    if "net" in names and rank == 0 and args.quick_eval != 0:
        from . import dataset
        from .inference import Predictor, quick_evaluation  # the CLI orchestrates; the library stays upstream
        from .paths import split_dir

        test_dir = dataset.ensure_split(cfg, "test")
        files = sorted(test_dir.glob("scene_*.npz"))[: args.quick_eval or None]
        res = quick_evaluation(Predictor.from_cache(cfg), [dataset.load_scene(f) for f in files])
        print(f"quick evaluation on {res['scenes']} novel test scenes ({split_dir(cfg.name, 'test').name} split): "
              f"recall {100 * res['recall']:.1f}%, precision {100 * res['precision']:.1f}%, rotation error "
              f"{res['rot_err_deg_mean']:.1f} deg (median {res['rot_err_deg_median']:.1f}), translation error "
              f"{res['trans_err_cm_mean']:.1f} cm, scale error {res['scale_err_pct_mean']:.1f}%", flush=True)
    if world > 1:
        torch.distributed.destroy_process_group()


if __name__ == "__main__":
    import sys

    from .cli import run_cli

    sys.exit(run_cli(main))
