"""From the index field to metric depth (paper §3.5): convex upsampling, the fine-plane probability head,
the 9-tap depth regression and the confidence.

The authors materialise a softmax over all 256 fine planes at every full-resolution pixel
([B, H, W, 256], 84 MB at 320×256) and then read 9 (or 4) of its entries. The same probabilities are obtained
here from the logits and one log-sum-exp per pixel, reading only the entries that are used.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn


class PlaneLogits(NamedTuple):
    """Per-pixel logits over the fine planes [B,D,H,W] and their log-normaliser [B,1,H,W]."""

    logits: torch.Tensor
    log_norm: torch.Tensor

    def probability(self, planes: torch.Tensor) -> torch.Tensor:
        """softmax probabilities at integer plane indices [B,K,H,W] (already clamped to the valid range)."""
        return (torch.gather(self.logits, 1, planes) - self.log_norm).exp()


class ProbabilityHead(nn.Module):
    """`depth.prob_net`: per-pixel logits over the fine planes at 4x4 sub-pixels, from the 1/4 hidden state."""

    def __init__(self, hidden_dim: int = 128, num_fine_bins: int = 256, factor: int = 4):
        super().__init__()
        self.num_fine_bins, self.factor = num_fine_bins, factor
        self.prob_mask = nn.Sequential(
            nn.Conv2d(hidden_dim, 128, 3, padding=1, bias=False), nn.ReLU(inplace=True),
            nn.Conv2d(128, 256, 1, bias=False), nn.ReLU(inplace=True),
            nn.Conv2d(256, num_fine_bins * factor ** 2, 1, bias=False),
        )

    def forward(self, h08: torch.Tensor) -> PlaneLogits:
        """[B,128,h,w] -> logits [B, D, 4h, 4w] over the D fine planes (channel c = d·16 + i·4 + j)."""
        b, _, h, w = h08.shape
        f, d = self.factor, self.num_fine_bins
        logits = self.prob_mask(h08).view(b, d, f, f, h, w)
        logits = logits.permute(0, 1, 4, 2, 5, 3).reshape(b, d, h * f, w * f)
        return PlaneLogits(logits, torch.logsumexp(logits, dim=1, keepdim=True))


def convex_upsample(index: torch.Tensor, mask: torch.Tensor, factor: int = 4) -> torch.Tensor:
    """Coarse index [B,1,h,w] -> fine index [B,1,4h,4w] as convex combinations of 3x3 neighbours.

    The index is multiplied by `factor` (coarse-bin -> fine-bin units, the authors' ×4 mapping) and the
    neighbourhoods are zero padded, so border pixels are pulled toward index 0: a trained checkpoint expects this.
    """
    b, _, h, w = index.shape
    weights = torch.softmax(mask.view(b, 1, 9, factor, factor, h, w), dim=2)
    patches = F.unfold(factor * index, [3, 3], padding=1).view(b, 1, 9, 1, 1, h, w)
    up = (weights * patches).sum(dim=2)                                  # [B,1,f,f,h,w]
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 1, factor * h, factor * w)


def sample_bins(bins: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
    """Read depth planes [D] linearly at fractional positions (any shape); zero outside [0, D−1]."""
    count = bins.numel()
    lower = torch.floor(position)
    frac = position - lower
    lo = lower.long()
    padded = F.pad(bins, (1, 1))                                         # index k+1 holds bins[k]
    lo_val = padded[(lo + 1).clamp(0, count + 1)] * ((lo >= 0) & (lo <= count - 1))
    hi_val = padded[(lo + 2).clamp(0, count + 1)] * ((lo + 1 >= 0) & (lo + 1 <= count - 1))
    return lo_val * (1 - frac) + hi_val * frac


def regress_depth(planes_logits: PlaneLogits, index_up: torch.Tensor, fine_bins: torch.Tensor,
                  radius: int = 4) -> torch.Tensor:
    """Depth [B,1,H,W] from the fine index θ↑ and the plane probabilities.

    Depth sample k is read at the fractional position θ↑ + k − r; its weight is the probability at the integer
    plane clamp(floor(θ↑) + k − r); depth = Σ w_k d_k / (1e-6 + Σ w_k), clipped to [0.001, 1000] m.
    """
    taps = torch.arange(-radius, radius + 1, device=index_up.device, dtype=index_up.dtype).view(1, -1, 1, 1)
    depth_k = sample_bins(fine_bins, index_up + taps)                   # [B,2r+1,H,W]
    planes = (torch.floor(index_up).long() + taps.long()).clamp(0, fine_bins.numel() - 1)
    weight_k = planes_logits.probability(planes)
    depth = (weight_k * depth_k).sum(1, keepdim=True) / (1e-6 + weight_k.sum(1, keepdim=True))
    return depth.clamp(0.001, 1000.0)


def depth_confidence(planes_logits: PlaneLogits, index_up: torch.Tensor) -> torch.Tensor:
    """Probability mass of the planes trunc(θ↑)−1 … trunc(θ↑)+2 (zero outside the planes), [B,1,H,W].

    The authors describe it as a ×4 pooling of the plane probabilities; their released output is the sum of the
    four (not the mean), which the parity fixture confirms, so the sum is what a checkpoint's users expect.
    """
    count = planes_logits.logits.shape[1]
    # floor equals trunc once clamped to [0, count − 1] (they differ only on (−1, 0), where both give 0); ONNX has
    # Floor but no Trunc.
    centre = torch.floor(index_up).long().clamp(0, count - 1)
    total = torch.zeros_like(index_up)
    for offset in (-1, 0, 1, 2):
        plane = centre + offset
        valid = (plane >= 0) & (plane < count)
        total = total + planes_logits.probability(plane.clamp(0, count - 1)) * valid
    return total
