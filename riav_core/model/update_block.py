"""The recurrent index update (paper §3.4): motion encoder, 3-level ConvGRU, index-offset and mask heads.

One iteration updates the 1/16, then 1/8, then 1/4 hidden states, encodes the matching-pyramid lookup together
with the current index field θ, and predicts Δθ (coarse-bin units) and the convex-upsampling mask.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def pool2x(x: torch.Tensor) -> torch.Tensor:
    """3x3 average, stride 2, zero padding counted in the mean."""
    return F.avg_pool2d(x, 3, stride=2, padding=1)


def interp(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, like.shape[2:], mode="bilinear", align_corners=True)


class ConvGRU(nn.Module):
    """h' = (1−z)h + z·q with 3x3 gates; cz, cr, cq are per-level context biases computed once per prediction."""

    def __init__(self, hidden_dim: int, input_dim: int):
        super().__init__()
        self.convz = nn.Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)
        self.convr = nn.Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)
        self.convq = nn.Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)

    def forward(self, h: torch.Tensor, context: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
                *inputs: torch.Tensor) -> torch.Tensor:
        cz, cr, cq = context
        x = torch.cat(inputs, 1)
        hx = torch.cat([h, x], 1)
        # z and r read the same input: one convolution with both weight sets (same result, one pass over hx).
        zr = F.conv2d(hx, torch.cat([self.convz.weight, self.convr.weight]),
                      torch.cat([self.convz.bias, self.convr.bias]), padding=1)
        z_logit, r_logit = zr.split(h.shape[1], dim=1)
        z = torch.sigmoid(z_logit + cz)
        r = torch.sigmoid(r_logit + cr)
        q = torch.tanh(self.convq(torch.cat([r * h, x], 1)) + cq)
        return torch.lerp(h, q, z)  # (1 − z)·h + z·q in one pass


class MotionEncoder(nn.Module):
    """Encodes the pyramid lookup [B,36,H,W] and the absolute index θ [B,1,H,W] into 128 channels (127 + θ)."""

    def __init__(self, corr_channels: int = 36):
        super().__init__()
        self.convc1 = nn.Conv2d(corr_channels, 64, 1)
        self.convc2 = nn.Conv2d(64, 64, 3, padding=1)
        self.convf1 = nn.Conv2d(1, 64, 3, padding=1)
        self.convf2 = nn.Conv2d(64, 64, 3, padding=1)
        self.conv = nn.Conv2d(128, 127, 3, padding=1)

    def forward(self, index: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
        c = F.relu(self.convc2(F.relu(self.convc1(corr))))
        f = F.relu(self.convf2(F.relu(self.convf1(index))))
        return torch.cat([F.relu(self.conv(torch.cat([c, f], 1))), index], 1)


class IndexHead(nn.Module):
    """Δθ from the 1/4 hidden state (`flow_head`)."""

    def __init__(self, hidden_dim: int = 128, mid: int = 256):
        super().__init__()
        self.conv1 = nn.Conv2d(hidden_dim, mid, 3, padding=1)
        self.conv2 = nn.Conv2d(mid, 1, 3, padding=1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(h)))


class UpdateBlock(nn.Module):
    """`depth.update_block` (RAFT-Stereo's BasicMultiUpdateBlock with a 1-channel index field, 3 GRU levels)."""

    def __init__(self, hidden_dim: int = 128, corr_channels: int = 36, upsample_factor: int = 4):
        super().__init__()
        self.encoder = MotionEncoder(corr_channels)
        self.flow_head = IndexHead(hidden_dim, 256)            # registration order = official state-dict order
        self.gru08 = ConvGRU(hidden_dim, 128 + hidden_dim)     # [motion, interp(h16)]
        self.gru16 = ConvGRU(hidden_dim, hidden_dim * 2)       # [pool2x(h08), interp(h32)]
        self.gru32 = ConvGRU(hidden_dim, hidden_dim)           # [pool2x(h16)]
        self.mask = nn.Sequential(nn.Conv2d(hidden_dim, 256, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(256, upsample_factor ** 2 * 9, 1))

    def forward(self, hidden: list[torch.Tensor], context: list[tuple[torch.Tensor, ...]], corr: torch.Tensor,
                index: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        """One iteration: returns the new hidden states [h08, h16, h32] and Δθ. The mask is a separate call."""
        h08, h16, h32 = hidden
        h32 = self.gru32(h32, context[2], pool2x(h16))
        h16 = self.gru16(h16, context[1], pool2x(h08), interp(h32, h16))
        motion = self.encoder(index, corr)
        h08 = self.gru08(h08, context[0], motion, interp(h16, h08))
        return [h08, h16, h32], self.flow_head(h08)

    def upsample_mask(self, h08: torch.Tensor) -> torch.Tensor:
        """Convex-combination logits [B, 9·4·4, H, W], scaled by 0.25 as in the official network.

        Only needed where an upsampled index is read (every iteration in training, the last one at inference), so
        it is not computed inside the recurrence.
        """
        return 0.25 * self.mask(h08)
