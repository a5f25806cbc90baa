"""C-Net: RAFT-Stereo's multi-level context encoder in the 1/4 layout (reference image only).

Gives, at 1/4, 1/8 and 1/16, a hidden-state head (the GRUs' initial state after tanh) and a context head
(ReLU, then one conv per level that splits into the GRU gate biases cz, cr, cq).
"""
from __future__ import annotations

import torch
from torch import nn


class ResidualBlock(nn.Module):
    """conv3x3(stride)-BN-ReLU-conv3x3-BN-ReLU with a 1x1 conv + BN skip when the shape changes.

    The skip's BatchNorm is registered twice, as `norm3` and as `downsample.1`, exactly as RAFT-Stereo does, so
    official checkpoints (which contain both names) load strictly.
    """

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, padding=1)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)
        self.norm1 = nn.BatchNorm2d(out_ch)
        self.norm2 = nn.BatchNorm2d(out_ch)
        if stride == 1 and in_ch == out_ch:
            self.downsample = None
        else:
            self.norm3 = nn.BatchNorm2d(out_ch)
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride), self.norm3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


def _layer(in_ch: int, out_ch: int, stride: int) -> nn.Sequential:
    return nn.Sequential(ResidualBlock(in_ch, out_ch, stride), ResidualBlock(out_ch, out_ch, 1))


class ContextEncoder(nn.Module):
    """`depth.cnet`: full-resolution stem, residual stages to 1/4, 1/8, 1/16, and (hidden, context) heads per level."""

    def __init__(self, hidden_dim: int = 128):
        super().__init__()
        self.norm1 = nn.BatchNorm2d(64)   # registered before conv1, as upstream (state-dict order)
        self.conv1 = nn.Conv2d(3, 64, 7, stride=1, padding=3)
        self.relu1 = nn.ReLU(inplace=True)
        self.layer1 = _layer(64, 64, 1)      # full resolution
        self.layer2 = _layer(64, 96, 2)      # 1/2
        self.layer3 = _layer(96, 128, 2)     # 1/4
        self.layer4 = _layer(128, 128, 2)    # 1/8
        self.layer5 = _layer(128, 128, 2)    # 1/16
        self.outputs08 = nn.ModuleList(
            nn.Sequential(ResidualBlock(128, 128), nn.Conv2d(128, hidden_dim, 3, padding=1)) for _ in range(2))
        self.outputs16 = nn.ModuleList(
            nn.Sequential(ResidualBlock(128, 128), nn.Conv2d(128, hidden_dim, 3, padding=1)) for _ in range(2))
        self.outputs32 = nn.ModuleList(nn.Conv2d(128, hidden_dim, 3, padding=1) for _ in range(2))

    def forward(self, image: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """image in [0,1] [B,3,H,W] -> [(hidden_raw, context_raw)] at 1/4, 1/8, 1/16."""
        x = self.relu1(self.norm1(self.conv1(2 * image - 1)))
        x = self.layer3(self.layer2(self.layer1(x)))
        y = self.layer4(x)
        z = self.layer5(y)
        return [tuple(head(f) for head in heads)
                for f, heads in ((x, self.outputs08), (y, self.outputs16), (z, self.outputs32))]
