"""Training with cached, resumable weights: ``python -m csnap_lib.train --preset course [--only NAME]``.

Every model the course needs is trained by one function and cached under ``paths.weights_dir()``, keyed by
the configuration sections it depends on (``Config.fingerprint``). ``train_or_load(cfg, what)`` returns the
cached model when the key matches and trains it otherwise. While training, a checkpoint (weights,
optimizer state, step and random state) is written atomically every few steps; a rerun after an
interruption continues from it.

* ``train.autoencoder``: the shape auto-encoder and its shape codes (notebook ``04``);
* ``train.network``: the CenterSnap network, its epochs and then its steps with BatchNorm folded (notebook ``07``);
* ``train.common``: the learning-rate schedule, the optimiser and when training may start;
* ``train.int8``: the int8 weights fine-tuned for the int8 rounding (notebook ``08``; ``make int8-weights``);
* ``train.cli``: the command line (``make weights``).

The names notebooks use are importable from ``csnap_lib.train`` itself.
"""

from __future__ import annotations

from .. import weights
from ..config import Config
from .autoencoder import (
    latent_codes,
    latent_codes_path,
    train_autoencoder,
    train_or_load_autoencoder,
    training_batch,
)
from .common import QUICK_PRESETS, check_training_allowed, cosine_lr, make_adam
from .network import (
    FINETUNE_SAVE_EVERY,
    LOG_EVERY,
    NetSamples,
    collate_net,
    color_jitter,
    distributed_context,
    finetune_checkpoint_path,
    finetune_folded,
    finetune_network,
    make_loader,
    network_train_step,
    quick_pose_figures,
    to_device,
    train_network,
    train_or_load_network,
    validate,
)

__all__ = [
    "check_training_allowed",
    "collate_net",
    "color_jitter",
    "cosine_lr",
    "distributed_context",
    "finetune_checkpoint_path",
    "finetune_folded",
    "finetune_network",
    "FINETUNE_SAVE_EVERY",
    "latent_codes",
    "latent_codes_path",
    "LOG_EVERY",
    "make_adam",
    "make_loader",
    "NetSamples",
    "network_train_step",
    "quick_pose_figures",
    "QUICK_PRESETS",
    "to_device",
    "train_autoencoder",
    "train_network",
    "train_or_load",
    "train_or_load_autoencoder",
    "train_or_load_network",
    "training_batch",
    "validate",
]

def train_or_load(cfg: Config, what: str = "ae", force: bool = False, progress: bool = True,
                  allow_training: bool | None = None, **kwargs):
    """The trained model ``what`` of preset ``cfg``: weights from ``weights.find``, else train (notebook 04).

    ``what`` is ``"ae"`` (the shape auto-encoder) or ``"net"`` (the network). ``force=True`` retrains.
    Training that takes long never starts by surprise: with ``allow_training=None`` only the quick presets
    (:data:`QUICK_PRESETS`) train; for the others a ``FileNotFoundError`` says what to run (``make weights``
    passes ``allow_training=True``).
    """
    if not isinstance(cfg, Config):
        raise ValueError(f"train_or_load: expected a Config (csnap_lib.config.preset(...)), got {type(cfg).__name__}")
    if what not in weights.KINDS:
        raise ValueError(f"train_or_load: unknown model {what!r}; expected one of {list(weights.KINDS)}")
    trainer = train_or_load_autoencoder if what == "ae" else train_or_load_network
    return trainer(cfg, force=force, progress=progress, allow_training=allow_training, **kwargs)
