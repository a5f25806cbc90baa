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


#: Largest block of reference-by-source dot products held at once (floats): 2^21 is 8 MiB, which the allocator
#: reuses from block to block (larger blocks cost page faults on every call and measured slower).
CORRELATION_BLOCK_FLOATS = 2 ** 21
#: Where the dot-product form is used (see plane_sweep_correlation): features of at least this many channels on
#: at most this many pixels. Measured on a 2-core AVX2 CPU against sampling: 128 channels 3.4x faster at
#: 80x64 feature pixels (320x256 input), 2.4x at 104x80, 1.9x at 128x96, 0.95x at 160x120 (640x480); 32
#: channels (the base variant) 1.2x at 80x64, which is within the spread of a whole forward, and 1.5-3x slower
#: beyond (benchmarks/bench_headroom.py times the forward both ways).
DOT_PRODUCT_MIN_CHANNELS = 64
DOT_PRODUCT_MAX_PIXELS = 128 * 96
#: "auto" is the choice for torch; "onnxruntime" the choice for an exported graph, whose GridSample kernel is slow
#: at any channel count (3x torch's at 128 channels), so there only the pixel count decides.
FORMS = ("auto", "onnxruntime", "dot_products", "sampling")


def plane_sweep_correlation(ref: torch.Tensor, src: torch.Tensor, T: torch.Tensor, K_quarter: torch.Tensor,
                            bins: torch.Tensor, scale: float, form: str = "auto",
                            block_floats: int = CORRELATION_BLOCK_FLOATS) -> torch.Tensor:
    """Correlation volume [B, D, H, W] averaged over V source views.

    ref: [B,C,H,W] reference feature at 1/4; src: [B,V,C,H,W] source features; T: [B,V,4,4] ref→src;
    K_quarter: [B,V+1,3,3] intrinsics at the feature resolution (index 0 = reference); bins: [D] metres.
    Each (pixel, plane) is projected into the source, read bilinearly (zeros outside, not masked) and dotted
    with the reference feature times `scale`: the authors' `grid_sample(align_corners=True)` of the source
    feature followed by a dot product.

    Two forms of the same arithmetic (equal up to float rounding). "sampling" is the authors': grid_sample of
    all C channels on every plane, then the dot product. "dot_products" uses that bilinear reading is linear in
    the feature, so the dot product of the read feature is the bilinear reading of the dot products: one
    matrix product per block of reference pixels (at most `block_floats` dot products at once) gives every
    reference-by-source-pixel dot product, and each (pixel, plane) reads its four corners. Its matrix product
    grows with the square of the pixel count, so it pays on wide features at small sizes; "auto" picks it
    there (DOT_PRODUCT_MIN_CHANNELS, DOT_PRODUCT_MAX_PIXELS). It exports to ONNX as MatMul and
    GatherElements, where onnxruntime's GridSample kernel is slow, so "onnxruntime" (what the export traces)
    takes it at any channel count. The choice depends on shapes only, so a graph of fixed size holds one form.
    """
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}, got {form!r}")
    b, v, c, h, w = src.shape
    if form in ("auto", "onnxruntime"):
        wide = c >= DOT_PRODUCT_MIN_CHANNELS or form == "onnxruntime"
        form = "dot_products" if wide and h * w <= DOT_PRODUCT_MAX_PIXELS else "sampling"
    d, hw = bins.shape[0], h * w
    depths = bins.view(1, d, 1).expand(b, d, hw)
    ref_rows = ref.reshape(b, c, hw).transpose(1, 2)                     # [B,HW,C]
    volume = None
    for j in range(v):
        grid = project_to_grid(projection_matrices(K_quarter[:, j + 1], T[:, j], K_quarter[:, 0]), depths, h, w)
        if form == "dot_products":
            view_volume = _read_dot_products(ref_rows, src[:, j].reshape(b, c, hw), grid, h, w, block_floats)
        else:
            view_volume = _sample_and_dot(ref, src[:, j], grid)
        volume = view_volume * scale if volume is None else volume + view_volume * scale
    return (volume / v).view(b, d, h, w)


def _sample_and_dot(ref: torch.Tensor, src: torch.Tensor, grid: torch.Tensor,
                    planes_per_chunk: int = 16) -> torch.Tensor:
    """grid_sample of src [B,C,H,W] at grid [B,D,HW,2], dotted with ref [B,C,H,W] -> [B,D,HW], in plane chunks
    (bounds the [B,C,chunk,HW] temporary)."""
    b, c = ref.shape[:2]
    ref_flat = ref.reshape(b, c, 1, -1)
    chunks = [(F.grid_sample(src, grid[:, start:start + planes_per_chunk], mode="bilinear", padding_mode="zeros",
                             align_corners=True) * ref_flat).sum(1)
              for start in range(0, grid.shape[1], planes_per_chunk)]
    return torch.cat(chunks, 1)


def _read_dot_products(ref_rows: torch.Tensor, src_cols: torch.Tensor, grid: torch.Tensor, height: int,
                       width: int, block_floats: int) -> torch.Tensor:
    """Blocks of reference pixels: [B,n,C] · [B,C,HW] dot products, read at each plane's corners -> [B,D,HW]."""
    b, hw, planes = ref_rows.shape[0], ref_rows.shape[1], grid.shape[1]
    corners, weights = bilinear_corners(grid, height, width)              # [B,HW,4D] each
    block = max(1, block_floats // (b * hw))
    parts = []
    for start in range(0, hw, block):
        rows = slice(start, start + block)
        dots = torch.bmm(ref_rows[:, rows], src_cols)                     # [B,n,HW]
        read = torch.gather(dots, 2, corners[:, rows]) * weights[:, rows]  # [B,n,4D]
        parts.append(read.view(b, read.shape[1], 4, planes).sum(2).transpose(1, 2))
    return torch.cat(parts, 2)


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
