"""Joint training of the CenterSnap network (paper Sec. III-D and IV; notebook 07).

The combined loss of ``losses.centersnap_loss``; Adam with a linear warm-up and a cosine decay; on-the-fly
depth noise and colour jitter; channels_last with bf16 autocast where the CPU supports it (CUDA when
present); validation every epoch with losses and quick pose figures; early stopping on the validation loss;
atomic per-epoch checkpoints with resume; data-parallel training under ``torchrun``
(DistributedDataParallel: gloo on CPU, NCCL on GPU; each rank reads its own shard of the training scenes).
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from scipy import ndimage
from tqdm.auto import tqdm

from .. import dataset, depth_noise, geometry, targets, weights
from ..config import Config
from ..dataset import SceneDataset
from ..facing import angles_from_logits
from ..layout import ROTATION, SCALE, TRANSLATION
from ..losses import centersnap_loss
from ..models.centersnap import (
    autocast_context,
    build_model,
    default_device,
    fold_batchnorm,
    prepare_model,
    unfold_batchnorm,
)
from ..paths import split_dir
from ..weights import (
    NET_SECTIONS,
    load_checkpoint,
    load_network,
    load_state_checked,
    save_checkpoint,
    save_network,
)
from .autoencoder import latent_codes
from .common import check_training_allowed, cosine_lr, make_adam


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
                a = float(angles_from_logits(face[b, :, i, j][None])[0][0])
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


def network_train_step(model, opt, batch: dict, cfg: Config, device, lr: float) -> tuple:
    """One optimiser step of joint training on a batch already on ``device``; returns ``(total, parts)``.

    Autocast forward (bf16 where the CPU has it), the combined loss of ``losses.centersnap_loss``, backward,
    gradient clipping at norm 10 and an Adam step at learning rate ``lr``. ``python -m csnap_lib.bench``
    (``train_step_s``) times exactly this function.
    """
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
    rank, world = distributed_context()
    device = torch.device(device) if device is not None else default_device()
    epochs = cfg.net.epochs if epochs is None else int(epochs)
    checkpoint_path = Path(checkpoint_path or weights.checkpoint_path(cfg, "net"))
    weights_path = Path(weights_path or weights.trained_path(cfg, "net"))
    train_set, val_set = _training_data(cfg, rank, world, progress, max_val_scenes)
    torch.manual_seed(cfg.net.seed)
    model = build_model(cfg, device)
    steps_per_epoch = len(train_set) // cfg.net.batch_size
    if max_steps is not None:
        steps_per_epoch = min(steps_per_epoch, int(max_steps))
    if steps_per_epoch == 0:
        raise ValueError(f"{len(train_set)} training scenes per rank are fewer than one batch of {cfg.net.batch_size}")
    total_steps = epochs * steps_per_epoch
    opt = make_adam(model.parameters(), cfg.net.lr)
    history, state = _resume(checkpoint_path, model, opt, cfg, progress and rank == 0)
    best_path = weights_path.with_name(weights_path.stem + ".best.pt")
    ddp = model
    if world > 1:
        ddp = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    val_loader = make_loader(val_set, cfg, False, device)
    epochs_this_call = 0
    while state["epoch"] < epochs and state["bad_epochs"] < cfg.net.patience:
        t0 = time.perf_counter()
        bar = tqdm(total=steps_per_epoch, desc=f"epoch {state['epoch'] + 1}/{epochs}", unit="step",
                   disable=not progress or rank != 0, leave=False)
        sums = _train_epoch(ddp, opt, train_set, cfg, device, state, history, steps_per_epoch, total_steps, bar)
        bar.close()
        state["epoch"] += 1
        state["elapsed"] += time.perf_counter() - t0
        if rank == 0:
            val = validate(model, val_loader, cfg, device)
            _record_epoch(history, state, sums, val, steps_per_epoch, opt)
            _save_epoch(model, opt, cfg, history, state, val, best_path, checkpoint_path)
            if progress:
                print(_epoch_line(state, history, val), flush=True)
            if on_epoch_end is not None:
                on_epoch_end(history)
        if world > 1:  # everyone follows rank 0's early-stopping decision
            flag = [state["bad_epochs"]]
            torch.distributed.broadcast_object_list(flag, src=0)
            state["bad_epochs"] = flag[0]
        epochs_this_call += 1
        if stop_after_epochs is not None and epochs_this_call >= stop_after_epochs and state["epoch"] < epochs:
            return model, history
    if rank == 0:  # under torchrun the folded fine-tuning runs on rank 0 alone (its shard of the scenes)
        if best_path.exists():
            model.load_state_dict(load_checkpoint(best_path)["model"])
        if cfg.net.finetune_steps:
            finetune_folded(model, cfg, train_set, device, finetune_checkpoint_path(checkpoint_path), history,
                            progress=progress, val_loader=val_loader)
        _finish(model, cfg, history, best_path, weights_path, checkpoint_path)
    if world > 1:
        torch.distributed.barrier()
    return model.eval(), history


def _training_data(cfg: Config, rank: int, world: int, progress: bool, max_val_scenes: int | None):
    """The training and validation :class:`NetSamples` (the splits and shape codes made first, on rank 0)."""
    if rank == 0:
        for split in ("train", "val"):
            dataset.ensure_split(cfg, split, progress=progress)
        latent_codes(cfg, "train", progress=progress)
        latent_codes(cfg, "val", progress=progress)
    if world > 1:
        torch.distributed.barrier()
    # one dict for both splits, so the automatic loss unit of the codes (targets.latent_unit) is the same
    codes = {**latent_codes(cfg, "train", progress=False), **latent_codes(cfg, "val", progress=False)}
    train_set = NetSamples(split_dir(cfg, "train"), codes, cfg, augment=True, seed=cfg.net.seed,
                           rank=rank, world=world)
    val_set = NetSamples(split_dir(cfg, "val"), codes, cfg, augment=False)
    if max_val_scenes is not None:
        if int(max_val_scenes) < 1:
            raise ValueError(f"max_val_scenes must be at least 1, got {max_val_scenes}")
        val_set.order = val_set.order[: int(max_val_scenes)]
    return train_set, val_set


def _resume(checkpoint_path: Path, model, opt, cfg: Config, verbose: bool) -> tuple[dict, dict]:
    """``(history, state)`` of a run: from the checkpoint when one exists (weights and optimizer restored), else new."""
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
        if verbose:
            print(f"resuming from {checkpoint_path.name}: epoch {state['epoch']}, step {state['step']}")
    return history, state


def _train_epoch(ddp, opt, train_set, cfg: Config, device, state: dict, history: dict, steps_per_epoch: int,
                 total_steps: int, bar) -> dict:
    """One epoch of optimiser steps; returns the loss terms summed over it (``state["step"]`` advances)."""
    train_set.set_epoch(state["epoch"])
    ddp.train()
    sums: dict = {}
    window: dict = {}  # loss terms summed since the last entry of the per-step log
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
    return sums


def _record_epoch(history: dict, state: dict, sums: dict, val: dict, steps_per_epoch: int, opt) -> None:
    """Append the epoch's mean training losses, validation figures, step, learning rate and time to ``history``."""
    row = {f"train_{k}": v / steps_per_epoch for k, v in sums.items()} | val
    for key, v in row.items():
        history.setdefault(key, []).append(float(v))
    history["epoch"].append(state["epoch"])
    history["step"].append(state["step"])
    history["lr"].append(opt.param_groups[0]["lr"])
    history["time_s"].append(state["elapsed"])


def _save_epoch(model, opt, cfg: Config, history: dict, state: dict, val: dict, best_path: Path,
                checkpoint_path: Path) -> None:
    """Keep the best weights so far (early stopping counts the epochs without progress) and checkpoint the run."""
    if val["val_total"] < state["best"] - 1e-4:
        state["best"], state["bad_epochs"] = val["val_total"], 0
        save_network(best_path, model, cfg, history)
    else:
        state["bad_epochs"] += 1
    save_checkpoint(checkpoint_path, {
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": opt.state_dict(), "history": history, "state": state, "rng": _rng_state(),
        "fingerprint": cfg.fingerprint(*NET_SECTIONS)})


def _epoch_line(state: dict, history: dict, val: dict) -> str:
    """The one line printed after each epoch."""
    return (f"epoch {state['epoch']:2d}: train {history['train_total'][-1]:.3f}  val {val['val_total']:.3f}  "
            f"centre recall {val['val_centre_recall']:.2f}  rot {val['val_rot_deg']:.1f} deg  "
            f"trans {val['val_trans_cm']:.1f} cm  "
            + (f"facing {val['val_facing_deg']:.1f} deg  " if "val_facing_deg" in val else "")
            + f"({state['elapsed']:.0f} s)")


def _finish(model, cfg: Config, history: dict, best_path: Path, weights_path: Path, checkpoint_path: Path) -> None:
    """Write ``model`` (the best epoch, fine-tuned) to ``weights_path`` and remove the run's files."""
    save_network(weights_path, model, cfg, history)
    for path in (best_path, checkpoint_path, finetune_checkpoint_path(checkpoint_path)):
        path.unlink(missing_ok=True)


FINETUNE_SAVE_EVERY = 50  # steps between the checkpoints of the folded fine-tuning


def finetune_checkpoint_path(checkpoint_path) -> Path:
    """Where the folded fine-tuning of a run with checkpoint ``checkpoint_path`` keeps its own checkpoint."""
    checkpoint_path = Path(checkpoint_path)
    return checkpoint_path.with_name(checkpoint_path.stem + ".finetune" + checkpoint_path.suffix)


def finetune_folded(model, cfg: Config, train_set, device, checkpoint_path, history: dict, progress: bool = True,
                    val_loader=None):
    """Train ``model`` ``cfg.net.finetune_steps`` more steps with every BatchNorm folded; returns ``model``.

    A BatchNorm normalises a training batch by the batch's own statistics but an inference input by the
    running ones. The folded copy (``centersnap.fold_batchnorm``) has no statistics: it trains the function
    that inference runs (notebook 07; ``docs/experiments.md#folded-finetune``). The steps use the training
    loss, Adam at ``cfg.net.finetune_lr`` with a cosine schedule, and ``train_set``'s passes, numbered on
    from the epochs. A checkpoint every :data:`FINETUNE_SAVE_EVERY` steps lets an interrupted run go on.
    The result goes back into ``model`` (``centersnap.unfold_batchnorm``). ``history["finetune"]`` gets the
    step log, the time and, with ``val_loader``, the validation figures before and after.
    """
    steps, batch_size = int(cfg.net.finetune_steps), cfg.net.batch_size
    folded = prepare_model(fold_batchnorm(model), device)
    opt = make_adam(folded.parameters(), cfg.net.finetune_lr)
    per_pass, first_pass = train_set.per_rank // batch_size, len(history.get("epoch", []))
    if per_pass == 0:
        raise ValueError(f"{train_set.per_rank} training scenes are fewer than one batch of {batch_size}")
    checkpoint_path = Path(checkpoint_path)
    ft, step, window = _resume_finetune(checkpoint_path, folded, opt, cfg)
    if step == 0 and val_loader is not None:
        ft["val_before"] = validate(model, val_loader, cfg, device)
    bar = tqdm(total=steps, initial=step, desc="folded fine-tuning", unit="step", disable=not progress, leave=False)
    t0 = time.perf_counter()
    while step < steps:
        done_passes, skip = divmod(step, per_pass)
        train_set.set_epoch(first_pass + done_passes)
        train_set.order = train_set.order[skip * batch_size:]  # a resumed pass goes on where it stopped
        folded.train()
        for batch in make_loader(train_set, cfg, True, device):
            lr = cosine_lr(step, steps, cfg.net.finetune_lr, warmup=min(20, steps // 10))
            total, parts = network_train_step(folded, opt, to_device(batch, device), cfg, device, lr)
            step += 1
            for name, v in {"total": total.detach(), **parts}.items():
                window[name] = window.get(name, 0.0) + float(v)
            if step % LOG_EVERY == 0 or step == steps:
                _append_step_log(ft, step, window)
                window = {}
            bar.update()
            if step % FINETUNE_SAVE_EVERY == 0 or step == steps:
                ft["time_s"] += time.perf_counter() - t0
                t0 = time.perf_counter()
                save_checkpoint(checkpoint_path, {
                    "model": {k: v.detach().cpu() for k, v in folded.state_dict().items()},
                    "optimizer": opt.state_dict(), "log": ft, "window": window, "step": step, "rng": _rng_state(),
                    "fingerprint": cfg.fingerprint(*NET_SECTIONS)})
            if step >= steps:
                break
    bar.close()
    unfold_batchnorm(model, folded)
    if val_loader is not None:
        ft["val"] = validate(model, val_loader, cfg, device)
        if progress and "val_before" in ft:
            print(f"folded fine-tuning, {steps} steps: val {ft['val_before']['val_total']:.3f} -> "
                  f"{ft['val']['val_total']:.3f}  rot {ft['val']['val_rot_deg']:.1f} deg  "
                  f"trans {ft['val']['val_trans_cm']:.1f} cm  ({ft['time_s']:.0f} s)", flush=True)
    history["finetune"] = ft
    return model


def _resume_finetune(checkpoint_path: Path, folded, opt, cfg: Config) -> tuple[dict, int, dict]:
    """``(log, step, window)`` of the folded fine-tuning (``window``: the loss sums since the log's last entry):
    from its checkpoint (``folded`` and ``opt`` restored), else new."""
    if not checkpoint_path.exists():
        return {"steps": {"step": []}, "time_s": 0.0, "lr": cfg.net.finetune_lr}, 0, {}
    ck = weights.require_keys(load_checkpoint(checkpoint_path), ("model", "optimizer", "log", "window", "step", "rng"),
                              checkpoint_path, "folded fine-tuning checkpoint")
    if ck.get("fingerprint") != cfg.fingerprint(*NET_SECTIONS):
        raise ValueError(f"{checkpoint_path} belongs to another configuration; delete it to start afresh")
    load_state_checked(folded, ck["model"], source=str(checkpoint_path))
    opt.load_state_dict(ck["optimizer"])
    torch.set_rng_state(ck["rng"]["torch"])
    return ck["log"], int(ck["step"]), ck["window"]


def finetune_network(cfg: Config, base_path, *, weights_path=None, checkpoint_path=None, progress: bool = True,
                     device=None):
    """``cfg``'s network made from one trained without the folded steps (``base_path``, the weights of
    ``cfg`` with ``finetune_steps = 0``) by :func:`finetune_folded` alone; returns ``(model, history)``.

    Why: a network trained before the fine-tuning joined the recipe needs its minutes, not a new training.
    """
    device = torch.device(device) if device is not None else default_device()
    checkpoint_path = Path(checkpoint_path or weights.checkpoint_path(cfg, "net"))
    weights_path = Path(weights_path or weights.trained_path(cfg, "net"))
    model, payload = load_network(base_path, cfg.replace(net={"finetune_steps": 0}), device)
    history = dict(payload.get("history") or {})
    train_set, val_set = _training_data(cfg, 0, 1, progress, None)
    torch.manual_seed(cfg.net.seed)
    finetune_folded(model, cfg, train_set, device, finetune_checkpoint_path(checkpoint_path), history,
                    progress=progress, val_loader=make_loader(val_set, cfg, False, device))
    history["finetune"]["from"] = {"file": Path(base_path).name, "provenance": payload.get("provenance")}
    save_network(weights_path, model, cfg, history)
    finetune_checkpoint_path(checkpoint_path).unlink(missing_ok=True)
    return model.eval(), history


def train_or_load_network(cfg: Config, force: bool = False, progress: bool = True,
                          allow_training: bool | None = None, **kwargs):
    """The trained CenterSnap network of preset ``cfg``: cached weights when they match, else train (notebook 07).

    A network of the same recipe without the folded fine-tuning (``cfg.net.finetune_steps = 0``) is only
    fine-tuned (:func:`finetune_network`). ``allow_training``: see ``common.check_training_allowed``;
    ``kwargs`` go to :func:`train_network`.
    """
    check_training_allowed(cfg, "net", force, allow_training)
    found = None if force else weights.find(cfg, "net")
    if found is not None:
        model = load_network(found[0], cfg)[0]
        model.weights_file, model.weights_source = found
        return model
    path = weights.trained_path(cfg, "net")
    if force:
        path.unlink(missing_ok=True)
    base = None if force or not cfg.net.finetune_steps else weights.find(cfg.replace(net={"finetune_steps": 0}), "net")
    if base is not None:  # trained before the folded fine-tuning: fine-tune it rather than train anew
        if progress:
            print(f"fine-tuning {base[1]} {base[0].name} with its BatchNorm folded ({cfg.net.finetune_steps} steps)")
        model = finetune_network(cfg, base[0], progress=progress)[0]
        model.weights_file, model.weights_source = path, "trained"
        return model
    model = train_network(cfg, progress=progress, **kwargs)[0]
    model.weights_file, model.weights_source = path, "trained"
    return model
