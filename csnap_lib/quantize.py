"""The network in int8 for CPUs without native bf16 (notebook ``08``).

On a CPU with AMX-BF16 or AVX512-BF16 the inference model runs in bf16 (``centersnap.inference_model``). Most
student laptops have AVX2 only: there bf16 is emulated and slow, and fp32 is the float path. Their integer
units still multiply 8-bit numbers fast, so this module offers a third path, for when speed matters more
than the last points of accuracy (a live widget, a quick look):

1. **Prepare.** The BatchNorm-folded network (backbone and fused heads) is traced with PyTorch's FX graph mode
   quantization for x86 (``torch.ao.quantization``, the ``fbgemm`` kernels). The convolutions of the ResNet
   layers and the FPN get int8 weights (one scale per output channel) and int8 activations (one scale per
   tensor). Three parts stay in fp32 (:data:`FLOAT_MODULES`). The depth stem reads metres, and one 8-bit step
   of the normalised depth would be about 1.5 cm. The RGB stem has 3 input channels, too few for the int8
   kernels to gain. The heads write metres and shape codes side by side; in int8 they cost the 2 cm figures
   several points (docs/experiments.md, "int8 fine-tuned").
2. **Calibrate.** Observers record the range of every activation on a few training scenes (``calibration``),
   the same preprocessing the predictor uses.
3. **Convert.** The observed ranges become the int8 scales. The result is cached under
   ``<data root>/cache/int8``, keyed by the weights, so the next predictor skips the calibration.

Calibration alone costs the refinement accuracy on cameras: it moves the regressed translation and scale by
about half a centimetre and a percent, enough to tip some of the yaw search's choices (docs/experiments.md,
"int8 recipes, and why the cameras lose points"). ``train.int8`` recovers most of it with quantization-aware
training: a short run of the training loss through the int8 rounding, so that the weights learn to live
with it (``python -m csnap_lib.train.int8 finetune``). Its result is a file of int8 weights of its own,
shipped beside the float network, which :func:`int8_model` loads instead of calibrating.

:func:`choose_precision` picks the path: ``"auto"`` is bf16 where the CPU has it. Elsewhere it is int8 for a
network with fine-tuned int8 weights (the shipped one has them) and fp32 for one without
(docs/experiments.md#int8-auto).
The ``CSNAP_PRECISION`` environment variable (``fp32``, ``bf16``, ``int8``) overrides ``auto``.
``inference.Predictor(precision=...)`` and ``python -m csnap_lib.evaluate --precision`` take the same names.
"""

from __future__ import annotations

import copy
import hashlib
import os
import pickle
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from . import dataset, weights
from .config import Config
from .models.centersnap import CenterSnap, inference_model
from .paths import cache_dir, ensure_dir, split_dir, weights_dir
from .utils import atomic_write, cpu_has_bf16

PRECISIONS = ("auto", "fp32", "bf16", "int8")
PRECISION_ENV = "CSNAP_PRECISION"
ENGINE = "fbgemm"  # PyTorch's x86 int8 kernels; as fast as onednn within the spread (docs/experiments.md, "int8 inference")
FLOAT_MODULES = ("backbone.depth_stem", "backbone.rgb_stem", "heads")  # kept fp32 (see above)
CALIBRATION_SCENES = 16  # training scenes whose activations set the int8 scales
CACHE_VERSION = 3  # bump when the quantization recipe changes: old cache files are then ignored
FINETUNE_VERSION = 1  # of the fine-tuned files (``train.int8``): bump when their recipe or layout changes
INT8_KIND = "int8"  # the kind of a fine-tuned file's entry in the shipped weights' manifest


def int8_available() -> bool:
    """True when this PyTorch build has the x86 int8 kernels (``fbgemm``)."""
    return ENGINE in torch.backends.quantized.supported_engines


def choose_precision(precision: str = "auto", device=None, int8_ready=False) -> str:
    """The inference path for ``precision`` on ``device``: ``"fp32"``, ``"bf16"`` or ``"int8"`` (notebook 08).

    ``device`` is a str, a ``torch.device`` or None (CUDA when available, else the CPU). ``int8_ready`` (a
    bool, or a function returning one, called only when needed) says whether fine-tuned int8 weights exist
    for the network (:func:`finetuned_file`).

    ``"auto"`` reads ``CSNAP_PRECISION`` first; unset, it is ``"bf16"`` on CUDA (autocast) and on CPUs with
    native bf16. Elsewhere it is ``"int8"`` when the network has fine-tuned int8 weights, else ``"fp32"``.
    Why: fine-tuned, int8 is about a third faster than fp32 on an AVX2 CPU and no test figure falls by a
    point; calibrated alone, it costs refined figures (docs/experiments.md#int8-auto). A ``ValueError`` names
    the problem when a path cannot run here: bf16 on a CPU without native bf16 would be emulated (slow), and
    int8 runs on the CPU only.
    """
    device = torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    source = "precision"
    if precision == "auto" and os.environ.get(PRECISION_ENV):
        precision, source = os.environ[PRECISION_ENV].strip().lower(), PRECISION_ENV
        if precision not in PRECISIONS:
            raise ValueError(f"{PRECISION_ENV} must be one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        if device.type == "cuda" or cpu_has_bf16():
            return "bf16"
        ready = int8_ready() if callable(int8_ready) else bool(int8_ready)
        return "int8" if ready and int8_available() else "fp32"
    if precision == "bf16" and device.type == "cpu" and not cpu_has_bf16():
        raise ValueError(f"{source}={precision!r}: this CPU has no native bf16 (AMX-BF16 or AVX512-BF16); "
                         "use fp32 or int8")
    if precision == "int8" and (device.type != "cpu" or not int8_available()):
        raise ValueError(f"{source}={precision!r}: int8 needs the CPU and PyTorch's x86 int8 kernels "
                         f"({ENGINE}); use fp32" + (" or bf16" if device.type == "cuda" else ""))
    return precision


class _Core(nn.Module):
    """The part of a folded :class:`CenterSnap` that int8 runs: normalised, padded ``rgb`` and ``depth`` ->
    the fused heads' four maps ``(heatmap, params, depth, semantic)`` at stride 8, uncropped."""

    def __init__(self, fast: CenterSnap):
        super().__init__()
        self.backbone, self.heads = fast.backbone, fast.fused_heads

    def forward(self, x: torch.Tensor, d: torch.Tensor) -> tuple:
        f = self.backbone(x, d)
        return tuple(self.heads([f["P3"], f["P4"], f["P5"]]))


def _without_identities(module: nn.Module) -> nn.Module:
    """``module`` with the ``nn.Identity`` that BatchNorm folding leaves in each ``nn.Sequential`` removed, so
    that the quantizer sees ``conv -> relu`` and fuses the pair into one int8 kernel."""
    for name, child in list(module.named_children()):
        if isinstance(child, nn.Sequential) and any(isinstance(m, nn.Identity) for m in child):
            kept = [m for m in child if not isinstance(m, nn.Identity)]
            setattr(module, name, nn.Sequential(*kept) if kept else nn.Identity())
        _without_identities(getattr(module, name))
    return module


class Int8CenterSnap(nn.Module):
    """A :class:`CenterSnap` whose backbone and heads run in int8: the same ``forward(rgb, depth)`` contract
    and the same float32 output dict (``models.centersnap``), from :func:`int8_model` (notebook 08).

    ``source`` says where the int8 weights came from: ``"finetuned"`` (``train.int8``) or ``"calibrated"``.
    """

    def __init__(self, fast: CenterSnap, core: nn.Module, source: str = "calibrated"):
        super().__init__()
        self.float_model = fast  # its input checks, normalisation, padding and output layout
        self.core = core
        self.stride = fast.stride
        self.source = source

    def inputs(self, rgb: torch.Tensor, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``rgb (B, 3, H, W)`` in [0, 1] and ``depth (B, 1, H, W)`` in metres, checked, normalised and padded
        to a multiple of 32: the fp32 inputs of the int8 core (what calibration feeds it too)."""
        x, d = self.float_model.backbone_inputs(rgb, depth)
        return x.contiguous(memory_format=torch.channels_last), d.contiguous(memory_format=torch.channels_last)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> dict:
        maps = self.core(*self.inputs(rgb, depth))
        return self.float_model.output_dict(list(maps), rgb.shape[-2], rgb.shape[-1])


def _qconfig_mapping(qat: bool = False):
    """The x86 default without :data:`FLOAT_MODULES`: per-channel int8 weights and histogram-calibrated
    activations, or with ``qat`` the fake-quantizing version of the same (quantization-aware training)."""
    from torch.ao.quantization import (  # only where int8 is asked for
        get_default_qat_qconfig_mapping,
        get_default_qconfig_mapping,
    )
    mapping = (get_default_qat_qconfig_mapping if qat else get_default_qconfig_mapping)(ENGINE)
    for name in FLOAT_MODULES:
        mapping = mapping.set_module_name(name, None)
    return mapping


def _prepared(fast: CenterSnap, example: tuple, qat: bool = False):
    """The FX-prepared core (observers inserted; with ``qat`` fake quantization, in training mode) of the
    folded model ``fast``."""
    # only where int8 is asked for: importing it warns that FX quantization moves to torchao (not installable
    # beside this torch build), and PyTorch's own FX quantization still works
    from torch.ao.quantization.quantize_fx import prepare_fx, prepare_qat_fx
    core = _without_identities(_Core(copy.deepcopy(fast)).train(qat))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return (prepare_qat_fx if qat else prepare_fx)(core, _qconfig_mapping(qat), example)


def prepared_for_training(fast: CenterSnap, example: tuple):
    """The core of the folded model ``fast`` prepared for quantization-aware training (``train.int8``).

    The same layout as :func:`int8_model` (:data:`FLOAT_MODULES` kept float), with PyTorch's x86 QAT defaults:
    every forward pass rounds the weights (per channel) and activations (per tensor) as int8 would, and the
    gradients pass the rounding straight through. ``example`` is one ``(x, d)`` input of the core.
    """
    return _prepared(fast, example, qat=True)


def example_inputs(fast: CenterSnap, cfg: Config) -> tuple:
    """A zero image at ``cfg.image_size`` as the int8 core's ``(x, d)`` inputs: what FX traces."""
    h, w = cfg.image_size
    return Int8CenterSnap(fast, nn.Identity()).inputs(torch.zeros(1, 3, h, w), torch.ones(1, 1, h, w))


def convert_core(prepared) -> nn.Module:
    """The int8 core of an FX-prepared one (:func:`prepared_for_training`, or calibrated observers)."""
    from torch.ao.quantization.quantize_fx import convert_fx  # see _prepared
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return convert_fx(prepared)


def weights_key(model: nn.Module) -> str:
    """16 hex digits digesting ``model``'s parameters and buffers (names, shapes, values): the cache key."""
    h = hashlib.blake2b(digest_size=8)
    for name, t in model.state_dict().items():
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def calibration_scenes(cfg: Config, n: int = CALIBRATION_SCENES, progress: bool = False) -> list[dict]:
    """The first ``n`` training scenes of ``cfg`` as ``dataset.load_scene`` dicts: from its train split when
    generated, else rendered first into ``<data root>/cache/calibration/<preset>`` (the same scenes: scene ``i``
    depends on the seed and ``i`` alone)."""
    train = split_dir(cfg, "train")
    files = sorted(train.glob("scene_*.npz"))[:n] if train.is_dir() else []
    if len(files) < n:
        out = cache_dir() / "calibration" / cfg.data_folder
        dataset.generate(cfg, "train", n, cfg.scene_seed("train"), out, progress=progress)
        files = sorted(out.glob("scene_*.npz"))[:n]
    return [dataset.load_scene(f) for f in files]


def _cache_path(cfg: Config, key: str) -> Path:
    tag = f"{cfg.name}_{key}_{ENGINE}_torch{torch.__version__.split('+')[0]}_v{CACHE_VERSION}"
    return cache_dir() / "int8" / f"{tag}.pt"


def int8_model(model: CenterSnap, cfg: Config, scenes=None, cache: bool = True,
               progress: bool = False) -> Int8CenterSnap:
    """``model`` (a trained :class:`CenterSnap`) as an :class:`Int8CenterSnap` on the CPU (notebook 08).

    The fine-tuned int8 weights of ``model`` (:func:`finetuned_file`) when they exist: then ``source`` of the
    result is ``"finetuned"``. Otherwise (``source`` ``"calibrated"``) it is calibrated on ``scenes`` (dicts
    with ``rgb`` (H, W, 3) uint8 and ``depth`` (H, W) metres; default :func:`calibration_scenes`) at
    ``cfg.image_size``. With ``cache`` the calibrated int8 scales and weights are read from, or written to,
    ``<data root>/cache/int8`` (keyed by :func:`weights_key`), so calibration runs once per set of weights.
    Needs :func:`int8_available`.
    """
    if not int8_available():
        raise ValueError(f"int8 needs PyTorch's x86 int8 kernels ({ENGINE}), which this build lacks; use fp32")
    torch.backends.quantized.engine = ENGINE
    fast = inference_model(model, "cpu", bf16=False)
    h, w = cfg.image_size
    example = example_inputs(fast, cfg)
    key = weights_key(model)
    tuned = finetuned_file(cfg, model, key)
    if tuned is not None:
        core = _load_core(fast, example, tuned, finetuned=True)
        if core is not None:
            return Int8CenterSnap(fast, core, source="finetuned")
    path = _cache_path(cfg, key) if cache else None
    if path is not None and path.is_file():
        core = _load_core(fast, example, path, finetuned=False)
        if core is not None:
            return Int8CenterSnap(fast, core)
    prepared = _prepared(fast, example)
    wrapper = Int8CenterSnap(fast, prepared)
    for scene in (calibration_scenes(cfg, progress=progress) if scenes is None else scenes):
        rgb = torch.from_numpy(np.ascontiguousarray(scene["rgb"])).permute(2, 0, 1)[None].float() / 255.0
        depth = torch.from_numpy(np.ascontiguousarray(scene["depth"], dtype=np.float32))[None, None]
        if tuple(rgb.shape[-2:]) != (h, w):
            raise ValueError(f"calibration scene of {tuple(rgb.shape[-2:])} pixels, expected {(h, w)} (cfg.image_size)")
        with torch.no_grad():
            prepared(*wrapper.inputs(rgb, depth))
    core = convert_core(prepared).eval()
    if path is not None:
        ensure_dir(path.parent)
        with atomic_write(path, "wb") as f, warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # as on loading
            torch.save(core.state_dict(), f)
    return Int8CenterSnap(fast, core)


def _load_core(fast: CenterSnap, example: tuple, path: Path, finetuned: bool) -> nn.Module | None:
    """The int8 core stored at ``path`` (a calibration cache file, or with ``finetuned`` a file of
    ``train.int8.finetune``), or None with a warning when it cannot be read (the caller then calibrates)."""
    prepared = _prepared(fast, example)
    with torch.no_grad():
        prepared(*example)  # any range: the scales come from the file
    core = convert_core(prepared)
    try:
        with warnings.catch_warnings():  # the packed int8 weights are stored through the old TypedStorage
            warnings.simplefilter("ignore", UserWarning)
            state = torch.load(path, map_location="cpu", weights_only=True)
        if finetuned:
            if not isinstance(state, dict) or state.get("version") != FINETUNE_VERSION:
                raise ValueError(f"version {state.get('version') if isinstance(state, dict) else None}, "
                                 f"expected {FINETUNE_VERSION}")
            state = state["core"]
        core.load_state_dict(state)
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, pickle.UnpicklingError) as exc:
        what = "fine-tuned int8 weights" if finetuned else "int8 cache"
        warnings.warn(f"{what} {path.name} unreadable ({type(exc).__name__}: {exc}); calibrating instead",
                      stacklevel=3)
        return None
    return core.eval()


# ---- fine-tuned int8 weights (made by ``train.int8``) ------------------------------------------------------
def finetuned_name(cfg: Config, key: str) -> str:
    """``int8_<preset>_<weights key>.pt``: the file name of the fine-tuned int8 weights of one float network."""
    return f"int8_{cfg.name}_{key}.pt"


def shipped_entry(cfg: Config, key: str) -> dict | None:
    """The manifest entry of the shipped int8 weights of preset ``cfg`` for float weights ``key``, or None."""
    for entry in weights.read_manifest()["files"]:
        if entry.get("kind") == INT8_KIND and entry.get("preset") == cfg.name and entry.get("weights_key") == key:
            return entry
    return None


def shipped_int8_ready(cfg: Config) -> bool:
    """Whether the shipped weights of preset ``cfg`` include int8 weights made for its shipped network (the
    precision ``"auto"`` picks for it on a CPU without native bf16; ``python -m csnap_lib.bench`` reports it)."""
    files = weights.read_manifest()["files"]
    nets = {e.get("file") for e in files if e.get("kind") == "net" and e.get("preset") == cfg.name}
    return any(e.get("kind") == INT8_KIND and e.get("preset") == cfg.name and e.get("for_file") in nets
               for e in files)


def finetuned_file(cfg: Config, model: nn.Module, key: str | None = None) -> Path | None:
    """The fine-tuned int8 weights of ``model`` (its :func:`weights_key`, or ``key``), or None.

    The shipped file of ``data_small/weights`` (listed in ``MANIFEST.json``, sha256 checked) comes first, then
    one you made with ``python -m csnap_lib.train.int8 finetune`` in ``<data root>/trained``. Either belongs
    to one set of float weights only: the key in its name is their digest.
    """
    key = weights_key(model) if key is None else key
    entry = shipped_entry(cfg, key)
    if entry is not None:
        return weights.verify_shipped(weights.shipped_weights_dir() / entry["file"], entry)
    path = weights_dir() / finetuned_name(cfg, key)
    return path if path.is_file() else None
