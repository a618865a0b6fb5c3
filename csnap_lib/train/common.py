"""What both trainings share: when training may start, the learning-rate schedule, the optimiser (notebooks 04, 07)."""

from __future__ import annotations

import math

import torch

from .. import weights
from ..config import Config

QUICK_PRESETS = ("tiny",)  # presets whose models train in about a minute; others train only when asked


def check_training_allowed(cfg: Config, what: str, force: bool, allow_training: bool | None) -> None:
    """Raise ``FileNotFoundError`` (saying what to run) when ``what`` would have to train but may not.

    Why: training that takes long never starts by surprise. With ``allow_training=None`` only the quick
    presets (:data:`QUICK_PRESETS`) train; ``make weights`` passes ``allow_training=True``.
    """
    if allow_training is None:
        allow_training = cfg.name in QUICK_PRESETS
    if not allow_training and (force or weights.find(cfg, what) is None):
        raise FileNotFoundError(weights.missing_message(cfg, (what,)) or f"retraining {what} needs allow_training=True")


def cosine_lr(step: int, total: int, lr: float, warmup: int = 0, final_frac: float = 0.01) -> float:
    """Learning rate at ``step``: linear warm-up over ``warmup`` steps, then cosine decay to ``final_frac * lr``."""
    if warmup > 0 and step < warmup:
        return lr * (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, total - warmup))
    return lr * (final_frac + (1.0 - final_frac) * 0.5 * (1.0 + math.cos(math.pi * t)))


def make_adam(params, lr: float) -> "torch.optim.Adam":
    """Adam for the network: the fused implementation where this torch has it (one kernel over all
    parameters, nearly twice as fast on 2 CPU threads; see docs/experiments.md, "Inference model and fused
    heads"), the default one otherwise. Both keep the same state, so checkpoints resume with either."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):  # no fused kernel for this device / dtype / version
        return torch.optim.Adam(params, lr=lr)

