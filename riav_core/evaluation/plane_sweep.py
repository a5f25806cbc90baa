"""Classical plane-sweep stereo: a no-learning baseline on the model's own depth hypotheses and poses.

Why: a learned multi-view depth network should beat plain photometric matching on the same inputs. This sweeps
the model's inverse-depth planes (``bin_i = 1/(1/d_max + (1 − i/(N−1))·(1/d_min − 1/d_max))``, near to far),
warps every source view's grey image onto each fronto-parallel plane of the reference camera, scores each
plane with windowed ZNCC (robust to the gain and offset changes real cameras have), averages the score over the
sources that see the window, takes the best plane per pixel and refines it to sub-plane precision with a
parabola fitted in plane index, i.e. in inverse depth (where the planes are uniformly spaced).

Winner-take-all is unreliable where the reference is textureless, the texture repeats, or the sources stop
seeing the window; such pixels (high cost, a second minimum almost as good, or an unmatched neighbouring
plane) are marked unreliable and, by default, filled from nearby reliable inverse depths, so the baseline
returns a dense map like the network does. ``PlaneSweepResult.raw_depth`` keeps the unfilled estimate.

Conventions: view 0 of each batch item is the reference, views 1… are sources; ``cam_to_world`` 4x4
(OpenCV camera axes), K in pixels with pixel centres at integer coordinates; depth is z-depth in metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from riav_core.image import grey

_INVALID_COST = 2.0  # worse than the worst ZNCC cost (1 − (−1))


@dataclass(frozen=True)
class PlaneSweepConfig:
    """Sweep and matching parameters."""

    depth_range: tuple[float, float] = (0.25, 20.0)  # (d_min, d_max) metres, the model's bin range
    num_planes: int = 64  # the model's coarse bin count
    window: int = 7  # odd side length of the square matching window, pixels
    variance_floor: float = 1e-4  # grey-level variance (images in [0,1]) below which a window is "textureless"
    planes_per_chunk: int = 16  # planes processed together (bounds memory: ~sources·chunk·H·W floats per temp)
    subplane_refinement: bool = True  # parabolic refinement of the winning plane in inverse depth
    max_reliable_cost: float = 0.5  # winning cost (1 − ZNCC) above which a match is unreliable (textureless…)
    uniqueness_planes: int = 2  # planes this close to the winner belong to the same minimum
    uniqueness_margin: float = 0.1  # the best other minimum must cost at least this much more
    fill_unreliable: bool = True  # replace unreliable / unmatched pixels by nearby reliable inverse depth
    fill_window: int = 15  # box size (pixels) of each hole-filling step; steps repeat until holes close


@dataclass
class PlaneSweepResult:
    """Depth and the evidence behind it (for confidence maps and diagnostics)."""

    depth: Tensor  # [B,1,H,W] metres (holes filled if configured, else 0 where no source saw the pixel)
    raw_depth: Tensor  # [B,1,H,W] metres, winner-take-all + refinement, 0 where no source saw the pixel
    reliable: Tensor  # [B,1,H,W] bool: low cost, unique minimum, both neighbouring planes matched
    cost: Tensor  # [B,P,H,W] 1 − mean ZNCC over valid sources (2 where no source is valid)
    best_cost: Tensor  # [B,1,H,W] cost of the winning plane (a confidence cue: low is good)


def inverse_depth_planes(depth_range: tuple[float, float], num_planes: int, device=None, dtype=torch.float32) -> Tensor:
    """Plane depths [P] in metres, uniform in inverse depth, near to far (plane 0 = d_min, last = d_max)."""
    d_min, d_max = depth_range
    i = torch.arange(num_planes, device=device, dtype=torch.float64)
    inverse = 1.0 / d_max + (1.0 - i / (num_planes - 1)) * (1.0 / d_min - 1.0 / d_max)
    return (1.0 / inverse).to(dtype)


def _plane_index_to_depth(index: Tensor, depth_range: tuple[float, float], num_planes: int) -> Tensor:
    """Depth at a fractional plane index (linear in inverse depth between planes)."""
    d_min, d_max = depth_range
    inverse = 1.0 / d_max + (1.0 - index / (num_planes - 1)) * (1.0 / d_min - 1.0 / d_max)
    return 1.0 / inverse


def _grey(images: Tensor) -> Tensor:
    """[...,3,H,W] RGB -> [...,H,W] luma, centred on 0 to keep box sums small."""
    return grey(images)[..., 0, :, :] - 0.5


def _box_mean(x: Tensor, window: int) -> Tensor:
    """Mean over the window around each pixel, clipped to the image (separable; borders average fewer pixels)."""
    shape = x.shape
    flat = x.reshape(-1, 1, shape[-2], shape[-1])
    r = window // 2
    flat = F.avg_pool2d(flat, (1, window), stride=1, padding=(0, r), count_include_pad=False)
    flat = F.avg_pool2d(flat, (window, 1), stride=1, padding=(r, 0), count_include_pad=False)
    return flat.reshape(shape)


def _window_inside(in_view: Tensor, window: int) -> Tensor:
    """1.0 where the whole (image-clipped) window around a reference pixel projects into the source.

    A plane induces a homography, which maps the square window to a convex quadrilateral; it lies inside the
    (convex) source image iff its four corners do, so testing the corner pixels replaces a window filter.
    """
    shape = in_view.shape
    r = window // 2
    flat = in_view.reshape(-1, 1, shape[-2], shape[-1]).to(torch.float32)
    padded = F.pad(flat, (r, r, r, r), mode="replicate")  # clip corners to the image like the box means
    h, w = shape[-2], shape[-1]
    inside = padded[..., :h, :w] * padded[..., :h, 2 * r :] * padded[..., 2 * r :, :w] * padded[..., 2 * r :, 2 * r :]
    return inside.reshape(shape)  # float 0/1, ready to weight with


def _source_projections(intrinsics: Tensor, cam_to_world: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """For one batch item: A [S,H*W,3], b [S,3] with q = d·A[pixel] + b, whose (q_x/q_z, q_y/q_z) is the
    grid_sample coordinate (align_corners=True) of reference pixel ``pixel`` at depth d in source s.

    X_ref = d·K_ref⁻¹ (x, y, 1); X_s = R_sr X_ref + t_sr with T_sr = T_s⁻¹ T_ref (camera-to-world poses); the
    pixel-to-[-1, 1] normalisation u = 2x/(W−1) − 1 is folded into the matrix, so no extra pass is needed.
    """
    dtype = torch.float64  # compose the relative geometry in double, sweep in the image dtype
    K = intrinsics.to(dtype)
    T = cam_to_world.to(dtype)
    relative = torch.linalg.inv(T[1:]) @ T[0]  # [S,4,4] source_from_reference
    to_grid = torch.tensor(
        [[2.0 / max(width - 1, 1), 0.0, -1.0], [0.0, 2.0 / max(height - 1, 1), -1.0], [0.0, 0.0, 1.0]],
        device=K.device, dtype=dtype,
    )
    ys, xs = torch.meshgrid(
        torch.arange(height, device=K.device, dtype=dtype), torch.arange(width, device=K.device, dtype=dtype), indexing="ij"
    )
    pixels = torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones(height * width, device=K.device, dtype=dtype)])
    rays = torch.linalg.inv(K[0]) @ pixels  # [3,HW], z = 1
    projection = to_grid @ K[1:]  # [S,3,3]
    A = (projection @ relative[:, :3, :3] @ rays).transpose(1, 2)  # [S,HW,3]
    b = (projection @ relative[:, :3, 3:])[..., 0]  # [S,3]
    return A, b


def _item_cost(grey: Tensor, A: Tensor, b: Tensor, planes: Tensor, config: PlaneSweepConfig) -> Tensor:
    """Matching cost [P,H,W] of one batch item; grey [V,H,W] with the reference first.

    Masking: a source counts for a (pixel, plane) only if the whole window lands inside the source image
    (and in front of it); the cost is 1 − ZNCC averaged over the sources that count.
    """
    views, height, width = grey.shape
    sources = views - 1
    dtype = grey.dtype
    reference = grey[0]
    mean_r = _box_mean(reference, config.window)
    std_r = (_box_mean(reference * reference, config.window) - mean_r**2).clamp_min(config.variance_floor).sqrt()
    source_images = grey[1:, None]  # [S,1,H,W]
    A, b = A.to(dtype), b.to(dtype)
    chunks = []
    for start in range(0, planes.shape[0], config.planes_per_chunk):
        depth = planes[start : start + config.planes_per_chunk]  # [C]
        c = depth.shape[0]
        projected = torch.addcmul(b[:, None, None, :], depth[None, :, None, None], A[:, None])  # [S,C,HW,3]
        z = projected[..., 2]
        grid = projected[..., :2] / z.clamp_min(1e-9)[..., None]  # [S,C,HW,2] in [-1,1] when in view
        in_view = (z > 1e-6) & (grid.abs().amax(dim=-1) <= 1.0 + 1e-6)
        warped = F.grid_sample(
            source_images, grid.reshape(sources, c * height, width, 2), mode="bilinear", padding_mode="zeros", align_corners=True
        ).reshape(sources, c, height, width)
        mean_s = _box_mean(warped, config.window)
        var_s = _box_mean(warped * warped, config.window) - mean_s**2
        covariance = _box_mean(warped * reference, config.window) - mean_r * mean_s
        zncc = covariance / (std_r * var_s.clamp_min(config.variance_floor).sqrt())  # [S,C,H,W]
        valid = _window_inside(in_view.reshape(sources, c, height, width), config.window)
        valid_count = valid.sum(dim=0)  # [C,H,W]
        mean_zncc = ((zncc * valid).sum(dim=0) / valid_count.clamp_min(1.0)).clamp(-1.0, 1.0)
        chunks.append(torch.where(valid_count > 0, 1.0 - mean_zncc, torch.full_like(mean_zncc, _INVALID_COST)))
    return torch.cat(chunks)


def _proper_minimum(cost: Tensor, best: Tensor) -> Tensor:
    """False where a neighbour of the winning plane is unmatched: the minimum may be an artefact of where
    the sources stop seeing the window (e.g. only far planes in view), not of the photometry."""
    num_planes = cost.shape[1]
    below = cost.gather(1, (best - 1).clamp_min(0))
    above = cost.gather(1, (best + 1).clamp_max(num_planes - 1))
    return (below < _INVALID_COST) & (above < _INVALID_COST)


def _unique_minimum(cost: Tensor, best: Tensor, config: PlaneSweepConfig) -> Tensor:
    """True where no plane farther than ``uniqueness_planes`` from the winner comes within ``uniqueness_margin``
    of its cost: repetitive texture (stripes, checkers) matches at several depths and is ambiguous."""
    index = torch.arange(cost.shape[1], device=cost.device).view(1, -1, 1, 1)
    far = (index - best).abs() > config.uniqueness_planes
    runner_up = torch.where(far, cost, torch.full_like(cost, _INVALID_COST)).amin(dim=1, keepdim=True)
    return runner_up - cost.gather(1, best) >= config.uniqueness_margin


def _parabola_offset(cost: Tensor, best: Tensor) -> Tensor:
    """Sub-plane offset in [-0.5, 0.5] of the minimum of a parabola through the best plane and its neighbours."""
    num_planes = cost.shape[1]
    inner = best.clamp(1, num_planes - 2)
    c_minus = cost.gather(1, inner - 1)
    c_zero = cost.gather(1, inner)
    c_plus = cost.gather(1, inner + 1)
    curvature = c_minus - 2.0 * c_zero + c_plus
    usable = (best == inner) & (curvature > 1e-9) & (c_minus < _INVALID_COST) & (c_plus < _INVALID_COST)
    offset = (0.5 * (c_minus - c_plus) / curvature.clamp_min(1e-9)).clamp(-0.5, 0.5)
    return torch.where(usable, offset, torch.zeros_like(offset))


def plane_sweep(images: Tensor, intrinsics: Tensor, cam_to_world: Tensor, config: PlaneSweepConfig = PlaneSweepConfig()) -> PlaneSweepResult:
    """Plane sweep for a batch: images [B,V,3,H,W] in [0,1], intrinsics [B,V,3,3], cam_to_world [B,V,4,4]."""
    if images.dim() != 5 or images.shape[1] < 2:
        raise ValueError(f"expected images [B, V>=2, 3, H, W], got {tuple(images.shape)}")
    batch, _, _, height, width = images.shape
    planes = inverse_depth_planes(config.depth_range, config.num_planes, images.device, images.dtype)
    grey = _grey(images)  # [B,V,H,W]
    costs = []
    for item in range(batch):
        A, b = _source_projections(intrinsics[item], cam_to_world[item], height, width)
        costs.append(_item_cost(grey[item], A, b, planes, config))
    cost = torch.stack(costs)  # [B,P,H,W]
    best_cost, best = cost.min(dim=1, keepdim=True)
    index = best.to(images.dtype)
    if config.subplane_refinement and config.num_planes >= 3:
        index = index + _parabola_offset(cost, best)
    raw = _plane_index_to_depth(index, config.depth_range, config.num_planes).to(images.dtype)
    raw = torch.where(best_cost < _INVALID_COST, raw, torch.zeros_like(raw))
    reliable = (best_cost <= config.max_reliable_cost) & _proper_minimum(cost, best) & _unique_minimum(cost, best, config)
    depth = _fill_holes(raw, reliable, config) if config.fill_unreliable else raw
    return PlaneSweepResult(depth=depth, raw_depth=raw, reliable=reliable, cost=cost, best_cost=best_cost)


def _fill_holes(depth: Tensor, reliable: Tensor, config: PlaneSweepConfig) -> Tensor:
    """Fill unreliable pixels with the local mean inverse depth of reliable ones (normalised box filtering,
    repeated so holes close from their borders), then any rest with the image's median reliable depth.

    Why: winner-take-all in textureless regions picks a random plane, which is mostly very near (planes are
    uniform in inverse depth); a classical pipeline interpolates such holes from confident neighbours.
    """
    inverse = torch.where(reliable, 1.0 / depth.clamp_min(1e-6), torch.zeros_like(depth))
    weight = reliable.to(depth.dtype)
    filled_inverse, known = inverse.clone(), weight.clone()
    for _ in range(32):
        if bool(known.min() > 0):
            break
        numerator = _box_mean(filled_inverse * known, config.fill_window)
        denominator = _box_mean(known, config.fill_window)
        grow = (known == 0) & (denominator > 0)
        filled_inverse = torch.where(grow, numerator / denominator.clamp_min(1e-12), filled_inverse)
        known = torch.where(grow, torch.ones_like(known), known)
    out = torch.where(known > 0, 1.0 / filled_inverse.clamp_min(1e-6), torch.zeros_like(depth))
    for item in range(depth.shape[0]):  # nothing reliable nearby at all: the median reliable depth
        hole = known[item] == 0
        if bool(hole.any()):
            values = depth[item][reliable[item]]
            fallback = values.median() if values.numel() else torch.tensor(0.0, dtype=depth.dtype)
            out[item] = torch.where(hole, fallback, out[item])
    return out


def plane_sweep_depth(
    images: Tensor,
    intrinsics: Tensor,
    cam_to_world: Tensor,
    depth_range: tuple[float, float] = (0.25, 20.0),
    num_planes: int = 64,
    window: int = 7,
    config: PlaneSweepConfig | None = None,
) -> Tensor:
    """Depth [B,1,H,W] (metres) of view 0 from views 1… by plane sweep; see plane_sweep.

    ``config``, when given, replaces depth_range / num_planes / window and sets the other options.
    """
    if config is None:
        config = PlaneSweepConfig(depth_range=depth_range, num_planes=num_planes, window=window)
    return plane_sweep(images, intrinsics, cam_to_world, config).depth
