"""Plane-sweep cost volume and its depth-pooled matching pyramid (paper §3.3, "asymmetric volume").

The volume correlates the (attention-augmented) reference feature with each source feature warped onto the
inverse-depth planes, and averages over sources; it has no parameters. The index field θ (coarse-bin units)
then reads a 9-tap window around θ/2^ℓ from each of 4 pyramid levels (pooled along depth only).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .geometry import project_to_grid, projection_matrices


def plane_sweep_correlation(ref: torch.Tensor, src: torch.Tensor, T: torch.Tensor, K_quarter: torch.Tensor,
                            bins: torch.Tensor, scale: float, planes_per_chunk: int = 16) -> torch.Tensor:
    """Correlation volume [B, D, H, W] averaged over V source views.

    ref: [B,C,H,W] reference feature at 1/4; src: [B,V,C,H,W] source features; T: [B,V,4,4] ref→src;
    K_quarter: [B,V+1,3,3] intrinsics at the feature resolution (index 0 = reference); bins: [D] metres.
    Each (pixel, plane) is projected into the source, read bilinearly (zeros outside, not masked) and dotted
    with the reference feature times `scale`. Planes are processed in chunks to bound memory.
    """
    b, v, c, h, w = src.shape
    d = bins.shape[0]
    ref_flat = ref.reshape(b, c, 1, h * w)
    depths = bins.view(1, d, 1).expand(b, d, h * w)
    volume = None
    for j in range(v):
        P = projection_matrices(K_quarter[:, j + 1], T[:, j], K_quarter[:, 0])
        grid = project_to_grid(P, depths, h, w)                          # [B,D,HW,2]
        chunks = []
        for start in range(0, d, planes_per_chunk):
            warped = F.grid_sample(src[:, j], grid[:, start:start + planes_per_chunk], mode="bilinear",
                                   padding_mode="zeros", align_corners=True)  # [B,C,d',HW]
            chunks.append((warped * ref_flat).sum(1) * scale)
        view_volume = torch.cat(chunks, 1)                               # [B,D,HW]
        volume = view_volume if volume is None else volume + view_volume
    return (volume / v).view(b, d, h, w)


class MatchingPyramid:
    """Depth-only average pooling of the volume into `levels` levels, and the radius-r lookup at an index field."""

    def __init__(self, volume: torch.Tensor, levels: int = 4, radius: int = 4):
        b, d, h, w = volume.shape
        self.shape = (b, h, w)
        self.radius = radius
        signal = volume.permute(0, 2, 3, 1).reshape(b * h * w, 1, 1, d)
        self.levels = [signal]
        for _ in range(levels - 1):
            signal = F.avg_pool2d(signal, (1, 2), stride=(1, 2))
            self.levels.append(signal)

    def lookup(self, index: torch.Tensor) -> torch.Tensor:
        """index [B,1,H,W] in coarse-bin units -> [B, levels·(2r+1), H, W], level-major, taps −r…r.

        Linear interpolation with zero padding outside each level, the same result as the authors'
        `grid_sample(align_corners=True)` on a 1-row image.
        """
        b, h, w = self.shape
        taps = torch.arange(-self.radius, self.radius + 1, dtype=index.dtype, device=index.device)
        centre = index.reshape(b * h * w, 1)
        out = []
        for level, signal in enumerate(self.levels):
            length = signal.shape[-1]
            x = centre / 2 ** level + taps                               # [BHW, 2r+1]
            grid_x = 2 * x / (length - 1) - 1
            grid = torch.stack([grid_x, torch.zeros_like(grid_x)], -1).view(b * h * w, 1, -1, 2)
            sampled = F.grid_sample(signal, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
            out.append(sampled.view(b, h, w, -1))
        return torch.cat(out, -1).permute(0, 3, 1, 2).contiguous()
