"""F-Net: the matching-feature network (MnasNet-1.0 slices + FPN) and the fusion to 1/4 resolution.

Module and parameter names follow the official state dict (`depth.feature_extractor.*`,
`depth.feature_shrinker.fpn.*`, `depth.spf.*` / `depth.feature_fusion.*`), so released checkpoints load as is.
The MnasNet layers are written here (no torchvision) with torchvision's index layout inside each Sequential.
"""
from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_BN_MOMENTUM = 0.0003  # MnasNet's BatchNorm momentum (matters only when training)


def _bn(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, momentum=_BN_MOMENTUM)


class InvertedResidual(nn.Module):
    """MnasNet block: 1x1 expand, BN, ReLU; kxk depthwise (stride here), BN, ReLU; 1x1 project, BN; skip if shapes match."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int, stride: int, expansion: int):
        super().__init__()
        mid = in_ch * expansion
        self.use_skip = stride == 1 and in_ch == out_ch
        self.layers = nn.Sequential(
            nn.Conv2d(in_ch, mid, 1, bias=False), _bn(mid), nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, kernel, stride, padding=kernel // 2, groups=mid, bias=False), _bn(mid),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, out_ch, 1, bias=False), _bn(out_ch),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.layers(x)
        return x + y if self.use_skip else y


def _stack(in_ch: int, out_ch: int, kernel: int, stride: int, expansion: int, repeats: int) -> nn.Sequential:
    blocks = [InvertedResidual(in_ch, out_ch, kernel, stride, expansion)]
    blocks += [InvertedResidual(out_ch, out_ch, kernel, 1, expansion) for _ in range(repeats - 1)]
    return nn.Sequential(*blocks)


class MnasNetFeatures(nn.Module):
    """MnasNet-1.0 trunk cut into the five slices DeepVideoMVS uses: outputs at 1/2, 1/4, 1/8, 1/16, 1/32."""

    def __init__(self):
        super().__init__()
        self.layer1 = nn.Sequential(                      # layers[0:8]
            nn.Conv2d(3, 32, 3, 2, 1, bias=False), _bn(32), nn.ReLU(inplace=True),
            nn.Conv2d(32, 32, 3, 1, 1, groups=32, bias=False), _bn(32), nn.ReLU(inplace=True),
            nn.Conv2d(32, 16, 1, bias=False), _bn(16),
        )
        self.layer2 = nn.Sequential(_stack(16, 24, 3, 2, 3, 3))                                   # layers[8]
        self.layer3 = nn.Sequential(_stack(24, 40, 5, 2, 3, 3))                                   # layers[9]
        self.layer4 = nn.Sequential(_stack(40, 80, 5, 2, 6, 3), _stack(80, 96, 3, 1, 6, 2))      # layers[10:12]
        self.layer5 = nn.Sequential(_stack(96, 192, 5, 2, 6, 4), _stack(192, 320, 3, 1, 6, 1))   # layers[12:14]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4, self.layer5):
            x = layer(x)
            feats.append(x)
        return feats  # channels 16, 24, 40, 96, 320


class FeaturePyramid(nn.Module):
    """torchvision-style FPN (in 16/24/40/96/320, out 32): lateral 1x1, nearest top-down add, 3x3 output convs."""

    def __init__(self, in_channels=(16, 24, 40, 96, 320), out_channels: int = 32):
        super().__init__()
        self.inner_blocks = nn.ModuleList(nn.Sequential(nn.Conv2d(c, out_channels, 1)) for c in in_channels)
        self.layer_blocks = nn.ModuleList(nn.Sequential(nn.Conv2d(out_channels, out_channels, 3, padding=1))
                                          for _ in in_channels)

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        last = self.inner_blocks[-1](feats[-1])
        outs = [self.layer_blocks[-1](last)]
        for i in range(len(feats) - 2, -1, -1):
            lateral = self.inner_blocks[i](feats[i])
            last = lateral + F.interpolate(last, size=lateral.shape[-2:], mode="nearest")
            outs.insert(0, self.layer_blocks[i](last))
        return outs


class FeatureShrinker(nn.Module):
    """Holds the FPN under the official name `feature_shrinker.fpn`; returns the 1/2 ... 1/16 maps (1/32 is dropped)."""

    def __init__(self):
        super().__init__()
        self.fpn = FeaturePyramid()

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        return self.fpn(feats)[:4]


class FeatureFusion(nn.Module):
    """Fuse the four FPN maps at 1/4: resize (bilinear, align_corners) and concat [1/4, 1/2, 1/8, 1/16], conv-BN-ReLU-conv."""

    def __init__(self, in_channels: int = 128, out_channels: int = 128):
        super().__init__()
        self.fusion_conv = nn.Sequential(
            nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False), nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True), nn.Conv2d(out_channels, out_channels, 1, bias=False),
        )

    def forward(self, half: torch.Tensor, quarter: torch.Tensor, eighth: torch.Tensor,
                sixteenth: torch.Tensor) -> torch.Tensor:
        size = quarter.shape[-2:]
        resized = [quarter] + [F.interpolate(f, size=size, mode="bilinear", align_corners=True)
                               for f in (half, eighth, sixteenth)]
        return self.fusion_conv(torch.cat(resized, 1))


def imagenet_normalize(images: torch.Tensor) -> torch.Tensor:
    mean, std = _imagenet_constants(images.device, images.dtype)
    return (images - mean) / std


@functools.lru_cache(maxsize=8)
def _imagenet_constants(device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Made once per device: a host-to-device copy per prediction would synchronise a GPU stream."""
    return (torch.tensor(IMAGENET_MEAN, dtype=dtype, device=device).view(-1, 3, 1, 1),
            torch.tensor(IMAGENET_STD, dtype=dtype, device=device).view(-1, 3, 1, 1))
