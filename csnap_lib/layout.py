"""The channels of the network's outputs: where each part of the 141-D vector lives (notebooks 05-06).

At every cell of the stride-8 grid the parameter head predicts one vector (paper Sec. III-C, "object-centric
3D parameter maps"):

=============  ============  ====================================================================
channels       slice         meaning
=============  ============  ====================================================================
``[0:128]``    ``LATENT``    the shape code of the frozen auto-encoder (``config.AEConfig.latent_dim``)
``[128:137]``  ``ROTATION``  the 3x3 rotation, row-major (canonicalised for bottle, bowl and can)
``[137:140]``  ``TRANSLATION``  the camera-frame position of the canonical origin (m)
``[140]``      ``SCALE``     the metric bounding-box diagonal (m)
=============  ============  ====================================================================

The semantic head has ``geometry.NUM_CLASSES`` channels; the course's facing bins (``facing``) ride along
after the 141 channels of the parameter head. The model, the targets, the losses, the decoding, the figures
and the benchmark all read the layout from here.
"""

from __future__ import annotations

from .config import AEConfig

CODE_DIM = AEConfig().latent_dim  # 128: the auto-encoder's code size, the same in every preset
LATENT = slice(0, CODE_DIM)  # shape code of the frozen auto-encoder
ROTATION = slice(CODE_DIM, CODE_DIM + 9)  # 3x3 rotation, row-major
TRANSLATION = slice(ROTATION.stop, ROTATION.stop + 3)  # camera-frame position of the canonical origin (m)
SCALE = slice(TRANSLATION.stop, TRANSLATION.stop + 1)  # metric bounding-box diagonal (m)
PARAM_DIM = SCALE.stop  # 141
PARAM_GROUPS = {"latent": LATENT, "rotation": ROTATION, "translation": TRANSLATION, "scale": SCALE}


def check_code_size(latent_dim: int) -> None:
    """Raise a ``ValueError`` unless ``latent_dim`` (``cfg.ae.latent_dim``) is the layout's ``CODE_DIM``.

    Why: the parameter head, the targets and the decoding share one fixed 141-channel layout.
    """
    if int(latent_dim) != CODE_DIM:
        raise ValueError(f"ae.latent_dim is {latent_dim}, but the network's output layout (csnap_lib.layout) holds "
                         f"codes of {CODE_DIM} numbers; keep latent_dim = {CODE_DIM}")
