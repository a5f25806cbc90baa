"""Matching pre-training: teach F-Net to match before the recurrent part is trained.

The authors start F-Net (MnasNet) from ImageNet weights, so their cost volume is informative from step one and
the index field has something to follow. Those weights cannot be downloaded here, and from a random start the
paper's objective reaches the cost volume only through the soft-argmin term: after 1,000 CPU steps the
volume was still flat (mean peak probability 0.017 ≈ 1/64) and the network had settled on a per-frame
constant depth. This stage stands in for the ImageNet start: cross-entropy between the volume's softmax over
planes and the ground-truth plane, split linearly between the two planes around it ("two-hot"). It trains only
F-Net, fusion and attention, costs a fraction of a full step, and its gradient does not vanish on a flat volume.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def plane_position(depth: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """Continuous plane index of each depth on inverse-depth planes (bins[0] nearest): i = (1/d0 − 1/d)/Δ."""
    inv_near, inv_far = 1.0 / bins[0], 1.0 / bins[-1]
    step = (inv_near - inv_far) / (bins.numel() - 1)
    return (inv_near - 1.0 / depth.clamp(min=1e-6)) / step


def two_hot_targets(depth: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """[B,1,h,w] metres -> [B,D,h,w] weights on the two planes around each depth (summing to 1).

    Depths outside the planes' range get clamped to the end planes; callers mask them out anyway.
    """
    position = plane_position(depth, bins).clamp(0, bins.numel() - 1)
    lower = position.floor().clamp(max=bins.numel() - 2)
    upper_weight = position - lower
    targets = torch.zeros(depth.shape[0], bins.numel(), *depth.shape[2:], dtype=depth.dtype, device=depth.device)
    targets.scatter_(1, lower.long(), 1.0 - upper_weight)
    targets.scatter_add_(1, lower.long() + 1, upper_weight)
    return targets


def quarter_resolution_depth(depth: torch.Tensor, factor: int = 4) -> torch.Tensor:
    """Ground truth at the volume's pixels: with K scaled by 1/factor, volume pixel (i, j) sees full pixel
    (factor·i, factor·j), so it is read there (no averaging across depth edges)."""
    return depth[..., ::factor, ::factor]


def matching_loss(volume: torch.Tensor, depth: torch.Tensor, bins: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """Two-hot cross-entropy over planes on pixels with ground truth inside the planes' range.

    volume [B,D,h,w] correlation logits, depth [B,1,H,W] metres (0 = invalid). Returns the loss and, for the
    log, `plane_error` (mean |argmax − gt| in planes) and `peak_probability` (mean max softmax).
    """
    gt = quarter_resolution_depth(depth, depth.shape[-1] // volume.shape[-1])
    valid = ((gt >= bins[0]) & (gt <= bins[-1])).float()                   # [B,1,h,w]
    log_prob = F.log_softmax(volume.float(), dim=1)
    per_pixel = -(two_hot_targets(gt, bins) * log_prob).sum(1, keepdim=True)
    count = valid.sum().clamp(min=1)
    loss = (per_pixel * valid).sum() / count
    with torch.no_grad():
        error = (log_prob.argmax(1, keepdim=True).float() - plane_position(gt, bins)).abs()
        stats = {"plane_error": float((error * valid).sum() / count),
                 "peak_probability": float((log_prob.exp().amax(1, keepdim=True) * valid).sum() / count)}
    return loss, stats
