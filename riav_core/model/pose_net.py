"""Residual pose net (paper §3.6): corrects a given relative pose from the reference image and the source image
warped into the reference with a first depth estimate.

Encoder: ResNet-18 with a 6-channel stem (`pose_encoder.encoder`, torchvision names; its classifier `fc` is part of
the official checkpoint but never used). Decoder (`pose`): squeeze, two 3x3 convs, a 6-channel head, spatial mean,
×0.01 -> (axis-angle, translation).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from riav_core.geometry import pose_from_axis_angle


class BasicBlock(nn.Module):
    """ResNet basic block with torchvision's parameter names."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        skip = x if self.downsample is None else self.downsample(x)
        return self.relu(y + skip)


class ResNet18(nn.Module):
    """ResNet-18 trunk on `in_channels` inputs; returns the 1/32 feature (the only one the pose decoder reads)."""

    def __init__(self, in_channels: int = 6, num_classes: int = 1000):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(64, 64), BasicBlock(64, 64))
        self.layer2 = nn.Sequential(BasicBlock(64, 128, 2), BasicBlock(128, 128))
        self.layer3 = nn.Sequential(BasicBlock(128, 256, 2), BasicBlock(256, 256))
        self.layer4 = nn.Sequential(BasicBlock(256, 512, 2), BasicBlock(512, 512))
        self.fc = nn.Linear(512, num_classes)  # unused; kept so official checkpoints load strictly

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu(self.bn1(self.conv1(x)))
        x = self.layer1(self.maxpool(x))
        return self.layer4(self.layer3(self.layer2(x)))


class PoseEncoder(nn.Module):
    """`pose_encoder`: normalises the [reference, warped source] stack with (x − 0.45)/0.225."""

    def __init__(self):
        super().__init__()
        self.encoder = ResNet18(in_channels=6)

    def forward(self, stacked: torch.Tensor) -> torch.Tensor:
        return self.encoder((stacked - 0.45) / 0.225)


class PoseDecoder(nn.Module):
    """`pose`: 1/32 feature -> residual pose (axis-angle [B,3] radians, translation [B,3] metres)."""

    def __init__(self, in_ch: int = 512, mid: int = 256):
        super().__init__()
        self.squeeze = nn.Conv2d(in_ch, mid, 1)
        self.pose_0 = nn.Conv2d(mid, mid, 3, 1, 1)
        self.pose_1 = nn.Conv2d(mid, mid, 3, 1, 1)
        self.pose_2 = nn.Conv2d(mid, 6, 1)

    def forward(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = F.relu(self.squeeze(feature))
        x = F.relu(self.pose_1(F.relu(self.pose_0(x))))
        out = 0.01 * self.pose_2(x).mean(3).mean(2)                      # [B,6]
        return out[:, :3], out[:, 3:]


def residual_pose(encoder: PoseEncoder, decoder: PoseDecoder, reference: torch.Tensor,
                  warped_source: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ΔT [B,4,4] (= [R(axis-angle) | t]) plus the raw axis-angle and translation, from two [B,3,H,W] images."""
    axis_angle, translation = decoder(encoder(torch.cat([reference, warped_source], 1)))
    return pose_from_axis_angle(axis_angle, translation), axis_angle, translation
