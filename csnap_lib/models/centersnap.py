"""The CenterSnap network: backbone + four stride-8 heads in one forward pass (notebooks ``05`` and ``06``).

**Forward contract** (``CenterSnap.forward(rgb, depth)``):

* ``rgb``  ``(B, 3, H, W)`` float in [0, 1] (RGB order), ``depth`` ``(B, 1, H, W)`` float metres, 0 = missing.
  ``H`` and ``W`` must be divisible by the output stride 8. The model normalises internally (ImageNet
  mean/std for the colour, ``(depth - 1 m) / 0.5 m`` for the depth), so callers never do.
* Sizes not divisible by 32 (the course's 320x240, the tiny 160x120) are padded internally at the bottom
  and right by edge replication up to a multiple of 32, and every output map is cropped back to
  ``(H/8, W/8)``.
* Returns a dict of float32 maps, all at stride 8:

  ============  ====================  =================================================================
  key           shape                 meaning
  ============  ====================  =================================================================
  ``heatmap``   (B, 1, H/8, W/8)      raw object-centre heatmap, regressed (MSE) to a [0, 1] target; not
                                      squashed, so values may stray slightly outside [0, 1]
  ``params``    (B, 141, H/8, W/8)    object-centric parameter map in physical units: code [0:128],
                                      rotation row-major [128:137], translation m [137:140], scale m [140]
  ``depth``     (B, 1, H/8, W/8)      auxiliary depth (m) at stride 8 (the loss compares with the clean
                                      depth averaged over each 8x8 block)
  ``semantic``  (B, 7, H/8, W/8)      class logits, background + 6 categories, read at each peak
  ``facing``    (B, F, H/8, W/8)      logits of the ``F = NetConfig.facing_bins`` bins of the facing angle
                                      (``geometry.facing_angle_deg``) of a camera, laptop or mug, read at
                                      its peak; extra channels of the parameter head; absent when F = 0
  ============  ====================  =================================================================

Paper vs. code: the official network has a separate 128-channel latent head and 13-channel pose head,
full-resolution heatmap / depth / segmentation heads, and regresses every parameter x100. The course keeps
all heads at the paper's stride R = 8, one 141-channel head (with the course's facing-bin channels beside the
141), and physical units (the loss measures each channel group in its own unit, see ``losses``). The
semantic head is trained by the official code too, but its class ids came from Mask R-CNN detections at
evaluation; the course reads the class at each peak from its own semantic head, so no external detector is
needed.

Speed on CPU: :func:`prepare_model` puts the weights in ``channels_last`` and :func:`autocast_context` runs
bf16 autocast on CPUs with native bf16 (AMX / AVX512-BF16), fp32 otherwise; CUDA when present.
"""

from __future__ import annotations

import contextlib
import copy

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from ..config import Config, net_config
from ..facing import check_bins
from ..geometry import NUM_CLASSES
from ..layout import PARAM_DIM, SCALE, TRANSLATION, check_code_size
from ..utils import cpu_has_bf16
from .backbone import ResNet18FPN
from .heads import FusedMergeHeads, MergeHead

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DEPTH_MEAN_M = 1.0  # the course's cameras stand 55-130 cm from the table centre
DEPTH_STD_M = 0.5
PAD_MULTIPLE = 32  # the coarsest pyramid level has stride 32
TYPICAL_Z_M = 1.0  # initial bias of the translation-z channel
TYPICAL_SCALE_M = 0.2  # initial bias of the scale channel
OUTPUT_KEYS = ("heatmap", "params", "depth", "semantic")


_net = net_config  # a Config, a NetConfig or None -> NetConfig


class CenterSnap(nn.Module):
    """RGB-D -> heatmap, 141-D parameter map, depth and class logits at stride 8 (module docstring) (notebook 05).

    ``CenterSnap(cfg)`` takes a ``Config``, a ``NetConfig`` or ``None`` (defaults); a ``Config``'s code size
    (``ae.latent_dim``) must be the one of the 141-channel layout (``layout.check_code_size``).
    """

    def __init__(self, cfg=None):
        super().__init__()
        if isinstance(cfg, Config):
            check_code_size(cfg.ae.latent_dim)
        net = _net(cfg)
        self.stride = net.output_stride  # 8: NetConfig refuses any other (the heads are built at stride 8)
        self.backbone = ResNet18FPN(net.stem_channels, net.fpn_channels, net.inputs)
        c, hc = net.fpn_channels, net.head_channels
        self.heatmap_head = MergeHead(c, hc, 1)
        self.facing_bins = check_bins(net.facing_bins)
        self.params_head = MergeHead(c, hc, PARAM_DIM + self.facing_bins)  # the facing logits ride along
        self.depth_head = MergeHead(c, hc, 1)
        self.semantic_head = MergeHead(c, hc, NUM_CLASSES)
        self.fused_heads = None  # inference_model sets a FusedMergeHeads of the four heads
        with torch.no_grad():  # start near typical values: z ~ 1 m, s ~ 0.2 m, depth ~ 1 m
            self.params_head.predictor.bias[TRANSLATION.stop - 1] = TYPICAL_Z_M
            self.params_head.predictor.bias[SCALE.start] = TYPICAL_SCALE_M
            self.depth_head.predictor.bias.fill_(DEPTH_MEAN_M)
        self.register_buffer("rgb_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("rgb_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    # ---- input handling
    def check_inputs(self, rgb: torch.Tensor, depth: torch.Tensor) -> None:
        """Raise ``ValueError`` unless ``rgb (B, 3, H, W)`` and ``depth (B, 1, H, W)`` follow the contract."""
        for name, x, ch in (("rgb", rgb, 3), ("depth", depth, 1)):
            if not isinstance(x, torch.Tensor):
                raise ValueError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
            if x.ndim != 4 or x.shape[1] != ch:
                raise ValueError(f"{name}: expected shape (B, {ch}, H, W), got {tuple(x.shape)}")
            if not x.is_floating_point():
                raise ValueError(f"{name}: expected a float tensor ({'[0, 1]' if ch == 3 else 'metres'}), "
                                 f"got dtype {x.dtype}")
        if rgb.shape[0] != depth.shape[0] or rgb.shape[-2:] != depth.shape[-2:]:
            raise ValueError(f"rgb {tuple(rgb.shape)} and depth {tuple(depth.shape)} disagree in batch or size")
        h, w = rgb.shape[-2:]
        if h % self.stride or w % self.stride:
            raise ValueError(f"image size {h}x{w} (HxW) must be divisible by the output stride {self.stride}")

    def normalise(self, rgb: torch.Tensor, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """ImageNet mean/std for the colour, ``(depth - 1 m) / 0.5 m`` for the depth."""
        return (rgb - self.rgb_mean) / self.rgb_std, (depth - DEPTH_MEAN_M) / DEPTH_STD_M

    @staticmethod
    def pad(x: torch.Tensor) -> torch.Tensor:
        """Replicate-pad bottom and right up to a multiple of 32."""
        h, w = x.shape[-2:]
        ph, pw = (-h) % PAD_MULTIPLE, (-w) % PAD_MULTIPLE
        return F.pad(x, (0, pw, 0, ph), mode="replicate") if (ph or pw) else x

    # ---- forward
    def backbone_inputs(self, rgb: torch.Tensor, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``rgb (B, 3, H, W)`` in [0, 1] and ``depth (B, 1, H, W)`` in metres, checked, normalised in fp32 (depth
        in bf16 would lose millimetres) and padded to a multiple of 32: what the backbone reads."""
        self.check_inputs(rgb, depth)
        x_rgb, x_d = self.normalise(rgb.float(), depth.float())
        return self.pad(x_rgb), self.pad(x_d)

    def features(self, rgb: torch.Tensor, depth: torch.Tensor) -> dict:
        """The backbone's feature maps (``C2``-``C5``, ``P3``-``P5``) of the padded, normalised input."""
        x_rgb, x_d = self.backbone_inputs(rgb, depth)
        dtype = self.backbone.layer1[0].conv1[0].weight.dtype  # bf16 for an inference_model, else fp32
        return self.backbone(x_rgb.to(dtype), x_d.to(dtype))

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> dict:
        """All output maps, float32, cropped to ``(H/8, W/8)`` (see the module docstring)."""
        feats = self.features(rgb, depth)
        pyramid = [feats["P3"], feats["P4"], feats["P5"]]
        if self.fused_heads is not None:
            maps = self.fused_heads(pyramid)
        else:
            maps = [self.heatmap_head(pyramid),  # (B, 1, H/8, W/8)
                    self.params_head(pyramid),  # (B, 141, H/8, W/8)
                    self.depth_head(pyramid),  # (B, 1, H/8, W/8)
                    self.semantic_head(pyramid)]  # (B, 7, H/8, W/8)
        return self.output_dict(maps, rgb.shape[-2], rgb.shape[-1])

    def output_dict(self, maps: list, h: int, w: int) -> dict:
        """The heads' ``maps`` (in ``OUTPUT_KEYS`` order, padded) as the output dict of an ``h x w`` input:
        the facing logits split off the parameter map, every map cropped to ``(h/8, w/8)`` and float32."""
        out = dict(zip(OUTPUT_KEYS, maps, strict=True))
        if self.facing_bins:  # the parameter head's last channels are the facing-angle logits
            p = out["params"]
            out["params"], out["facing"] = p[:, :PARAM_DIM], p[:, PARAM_DIM:]
        ho, wo = h // self.stride, w // self.stride
        return {k: v[..., :ho, :wo].float() for k, v in out.items()}


def build_model(cfg=None, device=None) -> CenterSnap:
    """A fresh :class:`CenterSnap` on ``device`` (default: :func:`default_device`), ready for speed (notebook 05)."""
    return prepare_model(CenterSnap(cfg), device)


# ---- speed helpers -------------------------------------------------------------------------------------
def default_device() -> torch.device:
    """CUDA when available, else the CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def prepare_model(model: nn.Module, device=None) -> nn.Module:
    """Move ``model`` to ``device`` with ``channels_last`` weights (faster convolutions on CPU and GPU)."""
    device = default_device() if device is None else torch.device(device)
    return model.to(device=device, memory_format=torch.channels_last)


def _conv_bn_pairs(model: nn.Module) -> list:
    """``(seq, i, conv_name, bn_name)`` of every ``Conv2d -> BatchNorm2d`` pair ``seq[i], seq[i + 1]`` in
    ``model``'s ``Sequential`` s (the names are the modules' names): the pairs :func:`fold_batchnorm` merges and
    :func:`unfold_batchnorm` restores. A list, so the caller may replace the modules."""
    pairs = []
    for seq_name, seq in model.named_modules():
        if not isinstance(seq, nn.Sequential):
            continue
        prefix = f"{seq_name}." if seq_name else ""
        pairs += [(seq, i, f"{prefix}{i}", f"{prefix}{i + 1}") for i in range(len(seq) - 1)
                  if isinstance(seq[i], nn.Conv2d) and isinstance(seq[i + 1], nn.BatchNorm2d)]
    return pairs


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """An inference copy of ``model`` with every ``Conv2d -> BatchNorm2d`` pair folded into one conv.

    In eval mode a BatchNorm is an affine map per channel, ``y = g (x - mu) / sqrt(var + eps) + b``, so it can
    be merged into the preceding convolution's weights and bias: one pass over memory fewer per layer. The
    copy gives the same outputs as ``model.eval()`` up to rounding (notebook 05). It has no batch statistics,
    so training it trains the function inference runs (``train.network.finetune_folded``, notebook 07).
    """
    folded = copy.deepcopy(model).eval()
    for seq, i, _, _ in _conv_bn_pairs(folded):
        conv, bn = seq[i], seq[i + 1]
        with torch.no_grad():
            k = bn.weight / torch.sqrt(bn.running_var + bn.eps)  # (C_out,)
            bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
            new = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride,
                            conv.padding, conv.dilation, conv.groups, bias=True).to(conv.weight.device)
            new.weight.copy_(conv.weight * k.view(-1, 1, 1, 1))
            new.bias.copy_((bias - bn.running_mean) * k + bn.bias)
        if conv.weight.is_contiguous(memory_format=torch.channels_last):
            new = new.to(memory_format=torch.channels_last)
        seq[i], seq[i + 1] = new, nn.Identity()
    return folded


def unfold_batchnorm(model: nn.Module, folded: nn.Module) -> nn.Module:
    """Write the weights of ``folded`` (a copy of ``model`` by :func:`fold_batchnorm`, trained further) back into
    ``model`` in place; returns ``model``.

    Each BatchNorm becomes an identity map that carries the folded bias: running mean 0, running variance 1,
    weight ``sqrt(1 + eps)``. In eval mode ``model`` then computes what ``folded`` computes, and folding it
    again gives ``folded``'s weights. Why: the folded fine-tuning of ``train.network`` (notebook 07) ends
    in the usual weights file.
    """
    src = dict(folded.named_modules())
    paired = set()
    with torch.no_grad():
        for seq, i, conv_name, bn_name in _conv_bn_pairs(model):
            conv, bn, new = seq[i], seq[i + 1], src.get(conv_name)
            if not isinstance(new, nn.Conv2d) or new.bias is None or new.weight.shape != conv.weight.shape:
                raise ValueError(f"unfold_batchnorm: {conv_name} of the folded copy is not a folded convolution")
            conv.weight.copy_(new.weight)
            if conv.bias is not None:
                conv.bias.zero_()
            bn.bias.copy_(new.bias)
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0)
            bn.weight.copy_(torch.sqrt(bn.running_var + bn.eps))
            paired.update((conv_name, bn_name))
        for name, p in model.named_parameters():  # the layers without BatchNorm (the heads' predictors)
            if name.rsplit(".", 1)[0] not in paired:
                p.copy_(folded.get_parameter(name))
    return model


def inference_model(model: nn.Module, device=None, bf16: bool | None = None) -> nn.Module:
    """The fastest inference copy of ``model``: BatchNorm folded (:func:`fold_batchnorm`), ``channels_last``,
    and on CPUs with native bf16 the weights stored in bf16, and the four heads run as one
    :class:`~csnap_lib.models.heads.FusedMergeHeads` (``inference.Predictor`` runs it; notebook 08).

    bf16 autocast, which training uses, casts every weight to bf16 again at every call (24 MB written per
    forward pass for 11.9 M parameters); storing them in bf16 once does the same arithmetic without the
    casts. The input normalisation stays in fp32 and every output comes back as fp32. Elsewhere (fp32 CPUs,
    CUDA) the copy keeps fp32 weights and is meant to run under :func:`autocast_context` as before.
    ``bf16`` (default: where native) chooses the bf16 weights on the CPU; ``bf16=False`` keeps fp32 (the int8
    path of ``csnap_lib.quantize`` starts from it).
    """
    device = default_device() if device is None else torch.device(device)
    fast = prepare_model(fold_batchnorm(model), device)
    if bf16 is None:
        bf16 = autocast_dtype(device) == torch.bfloat16
    if device.type == "cpu" and bf16:
        fast = fast.to(torch.bfloat16)
        for name, buf in list(fast.named_buffers(recurse=False)):
            setattr(fast, name, buf.float())  # the ImageNet mean / std stay fp32
    if isinstance(fast, CenterSnap):
        fast.fused_heads = FusedMergeHeads([getattr(fast, f"{k}_head") for k in OUTPUT_KEYS])
    return fast


def autocast_dtype(device=None) -> torch.dtype | None:
    """The autocast dtype used on ``device``: bf16 on CUDA with bf16 (else fp16) and on CPUs with native
    bf16 (``utils.cpu_has_bf16``); ``None`` (fp32) otherwise."""
    device = default_device() if device is None else torch.device(device)
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    if device.type == "cpu" and cpu_has_bf16():
        return torch.bfloat16
    return None


def autocast_context(device=None, enabled: bool = True):
    """A context manager for fast forward passes on ``device`` (notebook 05).

    ``torch.autocast`` with :func:`autocast_dtype` where it helps, a no-op context (fp32) otherwise or when
    ``enabled`` is false. The model returns float32 maps either way.
    """
    device = default_device() if device is None else torch.device(device)
    dtype = autocast_dtype(device) if enabled else None
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)


# ---- anatomy -----------------------------------------------------------------------------------------
def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def parameter_table(model: CenterSnap) -> dict:
    """Parameters per part: stems, layer1-4, FPN, each head, and the total (notebook 05)."""
    b = model.backbone
    parts = {"rgb_stem": b.rgb_stem, "depth_stem": b.depth_stem, "layer1": b.layer1, "layer2": b.layer2,
             "layer3": b.layer3, "layer4": b.layer4, "fpn": b.fpn, "heatmap_head": model.heatmap_head,
             "params_head": model.params_head, "depth_head": model.depth_head,
             "semantic_head": model.semantic_head}
    table = {name: count_parameters(m) for name, m in parts.items() if m is not None}  # one stem: input ablation
    table["total"] = count_parameters(model)
    return table


def count_flops(model: nn.Module, height: int, width: int) -> int:
    """FLOPs (2 x multiply-adds) of one forward pass at batch 1, counted by ``torch.utils.flop_counter``."""
    p = next(model.parameters())
    rgb = torch.zeros(1, 3, height, width, device=p.device)
    depth = torch.ones(1, 1, height, width, device=p.device)
    was_training = model.training
    model.eval()
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(rgb, depth)
    model.train(was_training)
    return int(counter.get_total_flops())


def feature_shapes(model: CenterSnap, height: int, width: int) -> dict:
    """``{name: shape}`` of the inputs, every backbone feature map and every output at ``height x width``."""
    p = next(model.parameters())
    rgb = torch.zeros(1, 3, height, width, device=p.device)
    depth = torch.ones(1, 1, height, width, device=p.device)
    was_training = model.training
    model.eval()
    with torch.no_grad():
        feats = model.features(rgb, depth)
        outs = model(rgb, depth)
    model.train(was_training)
    shapes = {"rgb": tuple(rgb.shape), "depth": tuple(depth.shape),
              "padded input": (1, 4, *CenterSnap.pad(rgb).shape[-2:])}
    shapes.update({k: tuple(v.shape) for k, v in feats.items()})
    shapes.update({f"out.{k}": tuple(v.shape) for k, v in outs.items()})
    return shapes
