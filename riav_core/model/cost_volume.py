"""Plane-sweep cost volume and its depth-pooled matching pyramid (paper §3.3, "asymmetric volume").

The volume correlates the (attention-augmented) reference feature with each source feature warped onto the
inverse-depth planes, and averages over sources; it has no parameters. The index field θ (coarse-bin units)
then reads a 9-tap window around θ/2^ℓ from each of 4 pyramid levels (pooled along depth only).
"""
from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

from riav_core.geometry import project_to_grid, projection_matrices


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
    """Depth-only average pooling of the volume into `levels` levels, and the radius-r lookup at an index field.

    The levels are kept side by side as one row per pixel, each level with two zeros on either side, so that one
    lookup is one gather for all levels and taps.
    """

    def __init__(self, volume: torch.Tensor, levels: int = 4, radius: int = 4):
        b, d, h, w = volume.shape
        self.shape = (b, h, w)
        self.radius = radius
        signal = volume.permute(0, 2, 3, 1).reshape(b * h * w, 1, 1, d)
        curves, lengths = [], []
        for level in range(levels):
            if level:
                signal = F.avg_pool2d(signal, (1, 2), stride=(1, 2))
            curves.append(F.pad(signal.reshape(b * h * w, -1), (2, 2)))
            lengths.append(signal.shape[-1])
        self.curves = torch.cat(curves, 1)                                  # [BHW, Σ(L_l + 4)]
        self._scale, self._taps, self._last, self._start = _tap_tables(radius, tuple(lengths), volume.device,
                                                                       volume.dtype)

    def lookup(self, index: torch.Tensor) -> torch.Tensor:
        """index [B,1,H,W] in coarse-bin units -> [B, levels·(2r+1), H, W], level-major, taps −r…r.

        Linear interpolation with zero padding outside each level: the authors' `grid_sample(align_corners=True)`
        on a 1-row image, written as what it is (two gathers and a lerp per tap), which costs a fraction of it.
        Positions are clamped to [−2, L]: everything outside (−1, L − 1] reads padding either way.
        """
        b, h, w = self.shape
        x = index.reshape(b * h * w, 1) * self._scale + self._taps              # [BHW, levels·(2r+1)]
        x = torch.minimum(x.clamp(min=-2.0), self._last)
        lower = torch.floor(x)
        frac = x - lower
        at = lower.long() + self._start
        low = torch.gather(self.curves, 1, at)
        high = torch.gather(self.curves, 1, at + 1)
        return (low * (1 - frac) + high * frac).view(b, h, w, -1).permute(0, 3, 1, 2).contiguous()


@functools.lru_cache(maxsize=16)
def _tap_tables(radius: int, lengths: tuple[int, ...], device: torch.device,
                dtype: torch.dtype) -> tuple[torch.Tensor, ...]:
    """Per tap (level-major): the level's scale 2^-l (exact), the tap offset, the level length L_l and where the
    level's curve starts in the concatenated row. Cached per device: no host-to-device copy per prediction."""
    taps = 2 * radius + 1
    offsets = [sum(n + 4 for n in lengths[:level]) for level in range(len(lengths))]

    def per_tap(values: list[float]) -> torch.Tensor:
        return torch.tensor([float(v) for v in values for _ in range(taps)], dtype=dtype, device=device)

    scale = per_tap([2.0 ** -level for level in range(len(lengths))])
    tap = torch.tensor([float(t) for t in range(-radius, radius + 1)], dtype=dtype, device=device)
    return scale, tap.repeat(len(lengths)), per_tap(list(lengths)), per_tap(offsets).long() + 2
