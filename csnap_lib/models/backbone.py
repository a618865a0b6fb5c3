"""The CenterSnap backbone: two ResNet stems (RGB, depth) and a ResNet18 with a feature pyramid (notebook ``05``).

Paper Sec. III-C: the RGB image and the depth image each go through a ResNet stem with ``C_s = 32`` output
channels at stride 4; the two feature maps are concatenated (64 channels) and fed to a ResNet18-FPN, whose
pyramid levels all have 64 channels.

Shapes for an input ``(B, C, H, W)`` with ``H`` and ``W`` divisible by 32::

    rgb (B, 3, H, W) --RGB stem--> (B, 32, H/4, W/4) --+
                                                        +--cat--> (B, 64, H/4, W/4)
    depth (B, 1, H, W) --depth stem--> (B, 32, H/4, W/4) -+
    layer1 (2 BasicBlocks)  C2 (B, 64, H/4,  W/4)
    layer2                  C3 (B, 128, H/8,  W/8)
    layer3                  C4 (B, 256, H/16, W/16)
    layer4                  C5 (B, 512, H/32, W/32)
    FPN (top-down + lateral) P3, P4, P5: (B, 64, H/8 | H/16 | H/32, ...)

The two stems together replace ResNet18's own 64-channel stem, so ``layer1`` onwards is exactly ResNet18
([2, 2, 2, 2] BasicBlocks of 64/128/256/512 channels). The pyramid keeps the levels the stride-8 heads read
(P3-P5); the official code also builds P2 for its full-resolution heads.

``inputs="rgb"`` or ``"depth"`` (``NetConfig.inputs``, the paper's Table III input ablation) keeps one stem of
``2 C_s`` channels, so ``layer1`` onwards is unchanged and the other image is ignored (notebook 07).

Paper vs. code: the official code (``simnet/lib/net/models/panoptic_backbone.py``) uses a *bottleneck* ResNet with the
ResNet-50 layout [3, 4, 6, 3] at reduced width (about 4.2 M backbone parameters), a 1-channel depth stem
with a dilated residual block, and P2-P5. The course implements the paper's ResNet18, in plain torch
(torchvision does not install beside this torch build). Both are trained from scratch (no ImageNet weights).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def conv_bn(c_in: int, c_out: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    """``Conv (no bias) + BatchNorm`` with 'same' padding."""
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, stride=stride, padding=k // 2, bias=False), nn.BatchNorm2d(c_out))


class BasicBlock(nn.Module):
    """ResNet18's residual block: ``relu(x' + bn(conv(relu(bn(conv(x))))))`` (notebook 05).

    The shortcut ``x'`` is ``x`` itself, or a strided 1x1 conv + BN when the shape changes.
    """

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = conv_bn(c_in, c_out, 3, stride)
        self.conv2 = conv_bn(c_out, c_out, 3, 1)
        self.shortcut = conv_bn(c_in, c_out, 1, stride) if (stride != 1 or c_in != c_out) else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.conv1(x), inplace=True)
        return F.relu(self.conv2(y) + self.shortcut(x), inplace=True)


class Stem(nn.Module):
    """A ResNet stem: conv 7x7 stride 2 + BN + ReLU, then max-pool 3x3 stride 2 -> stride 4 (notebook 05)."""

    def __init__(self, c_in: int, c_out: int = 32):
        super().__init__()
        self.conv = conv_bn(c_in, c_out, 7, 2)
        self.pool = nn.MaxPool2d(3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pool(F.relu(self.conv(x), inplace=True))  # (B, C_s, H/4, W/4)


def make_stage(c_in: int, c_out: int, blocks: int, stride: int) -> nn.Sequential:
    """``blocks`` BasicBlocks, the first one carrying the stride."""
    layers = [BasicBlock(c_in, c_out, stride)] + [BasicBlock(c_out, c_out, 1) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class FPN(nn.Module):
    """Feature pyramid (Lin et al. 2017): 1x1 laterals, nearest x2 top-down sums, 3x3 output convs (notebook 05).

    ``C3, C4, C5 -> P3, P4, P5``, all with ``channels`` channels; no activation at the outputs (as the
    official code, whose heads apply a ReLU first).
    """

    def __init__(self, in_channels=(128, 256, 512), channels: int = 64):
        super().__init__()
        self.lateral = nn.ModuleList([conv_bn(c, channels, 1) for c in in_channels])
        self.output = nn.ModuleList([conv_bn(channels, channels, 3) for _ in in_channels])

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        laterals = [lat(f) for lat, f in zip(self.lateral, feats)]  # fine to coarse
        merged = [laterals[-1]]
        for lat in reversed(laterals[:-1]):
            up = F.interpolate(merged[0], size=lat.shape[-2:], mode="nearest")
            merged.insert(0, lat + up)
        return [out(m) for out, m in zip(self.output, merged)]  # [P3, P4, P5]


INPUTS = ("rgbd", "rgb", "depth")  # what the backbone reads: both images (the course), or one (ablation)


class ResNet18FPN(nn.Module):
    """RGB stem + depth stem -> ResNet18 -> FPN (see the module docstring for the shapes) (notebook 05).

    ``forward(rgb, depth)`` takes *normalised* inputs ``(B, 3, H, W)`` and ``(B, 1, H, W)`` with ``H, W``
    divisible by 32 and returns the dict ``{"C2", "C3", "C4", "C5", "P3", "P4", "P5"}`` of feature maps.
    ``inputs`` (one of :data:`INPUTS`) says which images it reads; with one, the other stem is ``None``.
    """

    def __init__(self, stem_channels: int = 32, fpn_channels: int = 64, inputs: str = "rgbd"):
        super().__init__()
        if inputs not in INPUTS:
            raise ValueError(f"inputs must be one of {INPUTS}, got {inputs!r}")
        self.inputs = inputs
        one = 1 if inputs == "rgbd" else 2  # a single stem is twice as wide, so layer1 sees 2 C_s channels
        self.rgb_stem = Stem(3, one * stem_channels) if inputs != "depth" else None
        self.depth_stem = Stem(1, one * stem_channels) if inputs != "rgb" else None
        self.layer1 = make_stage(2 * stem_channels, 64, 2, 1)  # C2, stride 4
        self.layer2 = make_stage(64, 128, 2, 2)  # C3, stride 8
        self.layer3 = make_stage(128, 256, 2, 2)  # C4, stride 16
        self.layer4 = make_stage(256, 512, 2, 2)  # C5, stride 32
        self.fpn = FPN((128, 256, 512), fpn_channels)
        self.out_channels = fpn_channels
        init_weights(self)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> dict:
        if self.inputs == "rgbd":
            x = torch.cat([self.rgb_stem(rgb), self.depth_stem(depth)], dim=1)  # (B, 2 C_s, H/4, W/4)
        else:  # the input ablation: one stem of 2 C_s channels
            x = self.rgb_stem(rgb) if self.inputs == "rgb" else self.depth_stem(depth)
        c2 = self.layer1(x)  # (B, 64, H/4, W/4)
        c3 = self.layer2(c2)  # (B, 128, H/8, W/8)
        c4 = self.layer3(c3)  # (B, 256, H/16, W/16)
        c5 = self.layer4(c4)  # (B, 512, H/32, W/32)
        p3, p4, p5 = self.fpn([c3, c4, c5])  # (B, 64, H/8 | H/16 | H/32, ...)
        return {"C2": c2, "C3": c3, "C4": c4, "C5": c5, "P3": p3, "P4": p4, "P5": p5}


def init_weights(module: nn.Module) -> None:
    """Kaiming-normal convs (fan-in, ReLU gain) with zero bias, BatchNorm weight 1 / bias 0 (official init)."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
