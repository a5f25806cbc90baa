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


#: Largest reference-by-source block of dot products held at once (floats): 2^25 is 128 MiB, one block for
#: every reference pixel of a 320x256 input (80x64 at 1/4), a few blocks at 640x480.
CORRELATION_BLOCK_FLOATS = 2 ** 25


def plane_sweep_correlation(ref: torch.Tensor, src: torch.Tensor, T: torch.Tensor, K_quarter: torch.Tensor,
                            bins: torch.Tensor, scale: float,
                            block_floats: int = CORRELATION_BLOCK_FLOATS) -> torch.Tensor:
    """Correlation volume [B, D, H, W] averaged over V source views.

    ref: [B,C,H,W] reference feature at 1/4; src: [B,V,C,H,W] source features; T: [B,V,4,4] ref→src;
    K_quarter: [B,V+1,3,3] intrinsics at the feature resolution (index 0 = reference); bins: [D] metres.
    Each (pixel, plane) is projected into the source, read bilinearly (zeros outside, not masked) and dotted
    with the reference feature times `scale`: the authors' `grid_sample(align_corners=True)` of the source
    feature followed by a dot product.

    Bilinear reading is linear in the feature, so the dot product of the read feature is the bilinear reading of
    the dot products: this computes every reference-by-source-pixel dot product with one matrix product (per
    block of reference pixels, at most `block_floats` of them at once) and reads the four corners of each
    (pixel, plane) from it. That does the same arithmetic as sampling C channels D times, in a fraction of the
    time on a CPU, and exports to ONNX as MatMul and GatherElements (onnxruntime's GridSample is slow).
    """
    b, v, c, h, w = src.shape
    d, hw = bins.shape[0], h * w
    ref_rows = ref.reshape(b, c, hw).transpose(1, 2)                     # [B,HW,C]
    depths = bins.view(1, d, 1).expand(b, d, hw)
    block = max(1, block_floats // (b * hw))
    volume = None
    for j in range(v):
        P = projection_matrices(K_quarter[:, j + 1], T[:, j], K_quarter[:, 0])
        corners, weights = bilinear_corners(project_to_grid(P, depths, h, w), h, w)   # [B,HW,4D] each
        src_cols = src[:, j].reshape(b, c, hw)
        parts = [_read_dot_products(ref_rows[:, start:start + block], src_cols,
                                    corners[:, start:start + block], weights[:, start:start + block], d)
                 for start in range(0, hw, block)]
        view_volume = torch.cat(parts, 2) * scale                            # [B,D,HW]
        volume = view_volume if volume is None else volume + view_volume
    return (volume / v).view(b, d, h, w)


def bilinear_corners(grid: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """grid [B,D,HW,2] (normalised, align_corners=True) -> flat source indices and weights [B, HW, 4·D].

    Corner-major along the last axis (top-left, top-right, bottom-left, bottom-right, each D planes). A corner
    outside the image gets weight 0 (zero padding) and a clamped, valid index; a point outside [−1, 1] (which
    project_to_grid moves to 2) gets weight 0 at all four corners.
    """
    inside = (grid.abs() <= 1).all(-1).to(grid.dtype)                    # [B,D,HW]
    x = ((grid[..., 0] + 1) / 2 * (width - 1)).clamp(0, width - 1)
    y = ((grid[..., 1] + 1) / 2 * (height - 1)).clamp(0, height - 1)
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.long(), y0.long()
    x1, y1 = (x0 + 1).clamp(max=width - 1), (y0 + 1).clamp(max=height - 1)
    index = torch.cat([y0 * width + x0, y0 * width + x1, y1 * width + x0, y1 * width + x1], 1)
    weight = torch.cat([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1) * inside.repeat(1, 4, 1)
    return index.transpose(1, 2), weight.transpose(1, 2)


def _read_dot_products(ref_rows: torch.Tensor, src_cols: torch.Tensor, corners: torch.Tensor,
                       weights: torch.Tensor, planes: int) -> torch.Tensor:
    """One block of reference pixels: [B,n,C] · [B,C,HW] dot products, read at the corners -> [B, D, n]."""
    dots = torch.bmm(ref_rows, src_cols)                                  # [B,n,HW]
    read = torch.gather(dots, 2, corners) * weights                       # [B,n,4D]
    b, n = read.shape[:2]
    return read.view(b, n, 4, planes).sum(2).transpose(1, 2)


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
