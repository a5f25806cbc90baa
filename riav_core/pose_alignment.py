"""Photometric alignment of a given relative pose to a first depth estimate: a classical guard against SLAM error.

Why: a SLAM or VIO pose errs by about a degree and a few centimetres, and the plane sweep then compares the
wrong pixels. With the first depth pass's depth, the reference image and a source image, the pose that makes
the source, warped into the reference, agree with it best can be found by Gauss-Newton (direct image
alignment, as DSO and LSD-SLAM track). With the true depth that recovers the pose almost exactly; with a
predicted depth it is biased by the depth's own errors, so the aligned pose is adopted only where it removes
most of the photometric error (`accept_below`). Where the given pose is already right the alignment only
explains a little of the depth's error away and the given pose stays, bit for bit.

Residual per pixel: grey(reference) − grey(source warped with depth and ΔT·T), Huber-weighted, over the
pixels that land inside the source; ΔT = [R(ω) | v] for a 6-vector (ω, v), solved coarse to fine on image
pyramids with a damped Gauss-Newton step and a forward-difference Jacobian (six more warps per iteration: at
a few thousand pixels per level that is cheaper to get right than an analytic one). float64 throughout.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from riav_core.geometry import pixel_grid, pose_from_axis_angle
from riav_core.image import grey

_DIFFERENCE_STEP = 1e-6   # radians / metres of the forward differences
_DAMPING = 1e-3           # Levenberg-style: the diagonal of the normal equations grows by this fraction


@dataclass(frozen=True)
class PoseAlignmentConfig:
    """How hard to align, and when to believe it."""

    iterations: int = 10                  #: Gauss-Newton steps per pyramid level (fewer when converged)
    scales: tuple[int, ...] = (4, 2, 1)   #: pyramid levels, coarse to fine, as downsampling factors
    huber_delta: float = 0.05             #: residuals above this (images in [0, 1]) count linearly
    #: Adopt the aligned pose only when its photometric cost is below this share of the given pose's: with the
    #: true pose the cost falls by 2-25 % (the depth's own errors), with a degree of error by 16-86 %.
    accept_below: float = 0.7
    #: Alignments at most: once the first is adopted for some source (the given poses were wrong), the depth
    #: pass runs again with the aligned poses and the poses are aligned to that depth, up to this many times in
    #: all, each adopted unless it raises the photometric cost. Exact poses cost one alignment.
    rounds: int = 2

    def __post_init__(self) -> None:
        if self.iterations < 1 or not self.scales or any(s < 1 for s in self.scales):
            raise ValueError(f"need iterations >= 1 and scales >= 1, got {self.iterations}, {self.scales}")
        if self.rounds < 1:
            raise ValueError(f"rounds must be >= 1, got {self.rounds}")
        if not 0.0 < self.accept_below <= 1.0:
            raise ValueError(f"accept_below is a share of the cost in (0, 1], got {self.accept_below}")


def _delta(xi: torch.Tensor) -> torch.Tensor:
    return pose_from_axis_angle(xi[:3], xi[3:])


def _back_projected(depth: torch.Tensor, K_ref: torch.Tensor) -> torch.Tensor:
    """The reference pixels' 3-D points [3, H*W] in the reference camera (pixel centres at integer coordinates)."""
    pixels = pixel_grid(*depth.shape[-2:]).to(depth.dtype)  # integer coordinates: exact in any float type
    return torch.linalg.inv(K_ref) @ pixels * depth.reshape(1, -1)


def _residuals(reference: torch.Tensor, source: torch.Tensor, depth: torch.Tensor, points_ref: torch.Tensor,
               K_src: torch.Tensor, T: torch.Tensor, xi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel reference − warped source [H*W] and whether the pixel lands inside the source [H*W], for the
    reference's back-projected points (`_back_projected`).

    Sampled with align_corners=True: the identity pose warps every pixel onto itself (the cost volume's
    authors' convention is half a pixel off that, which alignment must not learn).
    """
    h, w = reference.shape[-2:]
    moved = _delta(xi) @ T
    points = moved[:3, :3] @ points_ref + moved[:3, 3:]
    projected = K_src @ points
    z = projected[2]
    in_front = z > 1e-6
    z = torch.where(in_front, z, torch.ones_like(z))
    u, v = projected[0] / z, projected[1] / z
    inside = in_front & (depth.reshape(-1) > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    grid = torch.stack([u / (w - 1) * 2 - 1, v / (h - 1) * 2 - 1], -1).reshape(1, h, w, 2)
    warped = F.grid_sample(source[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
    return (reference[None] - warped).reshape(-1), inside


def _huber_weights(r: torch.Tensor, delta: float) -> torch.Tensor:
    return torch.clamp(delta / r.abs().clamp_min(1e-12), max=1.0)


def _huber_cost(r: torch.Tensor, delta: float) -> torch.Tensor:
    a = r.abs()
    return torch.where(a < delta, 0.5 * a * a, delta * (a - 0.5 * delta)).mean()


def _pooled(image: torch.Tensor, scale: int) -> torch.Tensor:
    """The image [C,H,W] average-pooled by `scale`."""
    return image if scale == 1 else F.avg_pool2d(image[None], scale)[0]


def _pooled_depth(depth: torch.Tensor, scale: int) -> torch.Tensor:
    """Depth [1,H,W] pooled by `scale`: the mean of the valid (> 0) depths, 0 where there are none."""
    if scale == 1:
        return depth
    valid = (depth > 0).to(depth.dtype)
    weight = _pooled(valid, scale)
    return torch.where(weight > 0, _pooled(depth * valid, scale) / weight.clamp_min(1e-12), torch.zeros_like(weight))


def _pooled_intrinsics(K: torch.Tensor, scale: int) -> torch.Tensor:
    """K [3,3] for the pixel centres of an image pooled by `scale`."""
    if scale == 1:
        return K
    K = K.clone()
    K[:2] /= scale
    K[:2, 2] -= 0.5 * (1 - 1 / scale)
    return K


def align_relative_pose(reference: torch.Tensor, source: torch.Tensor, depth: torch.Tensor, K_ref: torch.Tensor,
                        K_src: torch.Tensor, T: torch.Tensor,
                        config: PoseAlignmentConfig = PoseAlignmentConfig()) -> tuple[torch.Tensor, float]:
    """One view pair: reference, source [3,H,W] in [0, 1], reference depth [1,H,W] (0 = unknown), intrinsics
    [3,3], the given reference-to-source pose T [4,4]. Returns (the pose to use [4,4], cost aligned / given):
    the aligned pose where that ratio is below config.accept_below, else T itself."""
    dtype = torch.float64
    ref_grey, src_grey = grey(reference).to(dtype), grey(source).to(dtype)
    depth, K_ref, K_src, T64 = depth.to(dtype), K_ref.to(dtype), K_src.to(dtype), T.to(dtype)
    zero = torch.zeros(6, dtype=dtype)
    points = _back_projected(depth, K_ref)
    r0, inside0 = _residuals(ref_grey, src_grey, depth, points, K_src, T64, zero)
    if not inside0.any():
        return T, 1.0
    xi = zero
    for scale in config.scales:
        ref_l, src_l, depth_l = _pooled(ref_grey, scale), _pooled(src_grey, scale), _pooled_depth(depth, scale)
        K_ref_l, K_src_l = _pooled_intrinsics(K_ref, scale), _pooled_intrinsics(K_src, scale)
        points_l = _back_projected(depth_l, K_ref_l)
        for _ in range(config.iterations):
            r, inside = _residuals(ref_l, src_l, depth_l, points_l, K_src_l, T64, xi)
            if int(inside.sum()) < 12:
                break
            r = r[inside]
            columns = []
            for k in range(6):
                step = torch.zeros(6, dtype=dtype)
                step[k] = _DIFFERENCE_STEP
                rk, _ = _residuals(ref_l, src_l, depth_l, points_l, K_src_l, T64, xi + step)
                columns.append((rk[inside] - r) / _DIFFERENCE_STEP)
            J = torch.stack(columns, 1)
            weights = _huber_weights(r, config.huber_delta)
            H = J.T @ (weights[:, None] * J)
            g = J.T @ (weights * r)
            H = H + _DAMPING * torch.diag(torch.diagonal(H)) + 1e-12 * torch.eye(6, dtype=dtype)
            update = -torch.linalg.solve(H, g)
            if not torch.isfinite(update).all():
                break
            xi = xi + update
            if float(update.abs().max()) < 1e-7:
                break
    aligned = _delta(xi) @ T64
    r1, inside1 = _residuals(ref_grey, src_grey, depth, points, K_src, aligned, zero)
    # Both costs over the pixels both poses see, so leaving the image is no way of lowering the cost.
    common = inside0 & inside1
    if not common.any():
        return T, 1.0
    ratio = float(_huber_cost(r1[common], config.huber_delta) / _huber_cost(r0[common], config.huber_delta).clamp_min(1e-18))
    if ratio < config.accept_below:
        return aligned.to(T.dtype), ratio
    return T, ratio


def align_poses(images: torch.Tensor, intrinsics: torch.Tensor, T: torch.Tensor, depth: torch.Tensor,
                config: PoseAlignmentConfig = PoseAlignmentConfig()) -> tuple[torch.Tensor, bool]:
    """Every source of a batch: images [B,N,3,H,W], intrinsics [B,N,3,3], T [B,N-1,4,4] (reference-to-source),
    reference depth [B,1,H,W] -> (T with each pose aligned where the alignment is believed, whether any was)."""
    out = T.clone()
    adopted = False
    with torch.no_grad():
        for b in range(T.shape[0]):
            for j in range(T.shape[1]):
                pose, ratio = align_relative_pose(images[b, 0], images[b, j + 1], depth[b], intrinsics[b, 0],
                                                  intrinsics[b, j + 1], T[b, j], config)
                out[b, j] = pose
                adopted = adopted or ratio < config.accept_below
    return out, adopted
