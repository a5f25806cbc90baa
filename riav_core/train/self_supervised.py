"""Self-supervised depth objective (Monodepth2 style) for posed videos without ground-truth depth.

With metric poses given, a depth map is right when every source view, warped into the reference with it,
looks like the reference. Per reference pixel:

    reprojection_j = 0.85 · (1 − SSIM)/2 + 0.15 · L1   of source j warped with the predicted depth
    identity_j     = the same error of source j *not* warped
    loss           = min_j reprojection_j   over the sources that see the pixel (occlusions: another view does)
    auto-mask      = min_j reprojection_j < min_j identity_j   (static scenes, objects moving with the camera
                     and textureless regions look the same unwarped: they carry no depth signal and are dropped)

plus an edge-aware smoothness on mean-normalised inverse depth, |∂ d*| · exp(−|∂ I|), which fills the regions
the photometric term cannot see. Gradients reach the depth and, through the corrected relative poses, the
residual pose net: both learn from the same photometric signal.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from riav_core.train.losses import photometric_error, sequence_weights, warp_for_loss

#: The error given to a pixel a source does not see, so the per-pixel minimum picks a source that does.
_UNSEEN_ERROR = 1e3


@dataclass(frozen=True)
class SelfSupervisedConfig:
    gamma: float = 0.9                     #: weight decay over GRU iterations, as the supervised sequence loss
    ssim_weight: float = 0.85
    smoothness_weight: float = 1e-3        #: Monodepth2's value, on mean-normalised inverse depth
    auto_mask: bool = True


def reprojection_errors(reference: torch.Tensor, sources: torch.Tensor, depth: torch.Tensor, T: torch.Tensor,
                        intrinsics: torch.Tensor, ssim_weight: float = 0.85) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-source photometric error of the sources warped into the reference, and where each sees it.

    reference [B,3,H,W], sources [B,V,3,H,W], depth [B,1,H,W] metres, T [B,V,4,4] ref→src, intrinsics
    [B,1+V,3,3] (reference first). Returns errors [B,V,H,W] and in-view masks [B,V,H,W] (bool).
    """
    errors, seen = [], []
    for j in range(sources.shape[1]):
        warped, inside = warp_for_loss(sources[:, j], depth, T[:, j], intrinsics[:, j + 1], intrinsics[:, 0])
        errors.append(photometric_error(warped, reference, ssim_weight)[:, 0])
        seen.append(inside[:, 0] > 0.5)
    return torch.stack(errors, 1), torch.stack(seen, 1)


def identity_errors(reference: torch.Tensor, sources: torch.Tensor, ssim_weight: float = 0.85) -> torch.Tensor:
    """Photometric error of every source against the reference without warping, [B,V,H,W]."""
    return torch.stack([photometric_error(sources[:, j], reference, ssim_weight)[:, 0]
                        for j in range(sources.shape[1])], 1)


def min_reprojection(errors: torch.Tensor, seen: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel minimum over the sources that see the pixel [B,H,W], and whether any does [B,H,W]."""
    masked = torch.where(seen, errors, torch.full_like(errors, _UNSEEN_ERROR))
    return masked.min(1)[0], seen.any(1)


def auto_mask(min_error: torch.Tensor, identity: torch.Tensor) -> torch.Tensor:
    """Monodepth2's auto-mask [B,H,W]: True where warping explains the reference strictly better than not
    moving at all (a frame identical to the reference masks every pixel)."""
    return min_error < identity.min(1)[0]


def edge_aware_smoothness(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Mean |∂x d*|·exp(−|∂x I|) + mean |∂y d*|·exp(−|∂y I|), d* = inverse depth / its mean (scale-free)."""
    inverse = 1.0 / depth.clamp(min=1e-3)
    inverse = inverse / inverse.mean((2, 3), keepdim=True).clamp(min=1e-6)
    dx = (inverse[..., :, 1:] - inverse[..., :, :-1]).abs()
    dy = (inverse[..., 1:, :] - inverse[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def photometric_term(reference: torch.Tensor, sources: torch.Tensor, depth: torch.Tensor, T: torch.Tensor,
                     intrinsics: torch.Tensor, identity: torch.Tensor | None,
                     ssim_weight: float = 0.85) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean min-reprojection error over the kept pixels (seen by a source, and auto-masked when `identity`
    is given), and the kept share of pixels (for logging)."""
    errors, seen = reprojection_errors(reference, sources, depth, T, intrinsics, ssim_weight)
    minimum, any_seen = min_reprojection(errors, seen)
    keep = any_seen if identity is None else any_seen & auto_mask(minimum, identity)
    kept = keep.float()
    return (minimum * kept).sum() / kept.sum().clamp(min=1.0), kept.mean()


def self_supervised_loss(out: dict, batch: dict, num_iters: int, config: SelfSupervisedConfig = SelfSupervisedConfig()
                         ) -> tuple[torch.Tensor, dict[str, float]]:
    """The whole self-supervised objective for one batch; returns the loss and its parts (floats).

    Every GRU iteration's depth is scored (weights γ^(T−t−1), as the supervised sequence loss), and the cost
    volume's 1/4-resolution soft-argmin depth too: photometrically after bilinear upsampling, for smoothness at
    its own scale against the downsampled image (weight / 4, Monodepth2's 1/2^scale). Views 1… of the batch
    are the photometric sources; the poses are the pose net's corrected ones when the model has one.
    """
    images = batch["images"]
    reference, sources = images[:, 0], images[:, 1:]
    T = out.get("relative_pose_corrected", out["relative_pose"])
    intrinsics = batch["intrinsics"]
    identity = identity_errors(reference, sources, config.ssim_weight) if config.auto_mask else None
    preds = out["depth_iters"][1:]
    photometric = smoothness = reference.new_zeros(())
    kept = reference.new_zeros(())
    for weight, depth in zip(sequence_weights(len(preds), config.gamma), preds):
        term, kept = photometric_term(reference, sources, depth, T, intrinsics, identity, config.ssim_weight)
        photometric = photometric + weight * term
        smoothness = smoothness + weight * edge_aware_smoothness(depth, reference)
    coarse = out["softargmin_depth"]
    coarse_weight = config.gamma ** (num_iters - 2)
    upsampled = F.interpolate(coarse, size=reference.shape[-2:], mode="bilinear", align_corners=False)
    photometric = photometric + coarse_weight * photometric_term(reference, sources, upsampled, T, intrinsics,
                                                                 identity, config.ssim_weight)[0]
    small_reference = F.interpolate(reference, size=coarse.shape[-2:], mode="area")
    smoothness = smoothness + coarse_weight / 4 * edge_aware_smoothness(coarse, small_reference)
    smoothness = config.smoothness_weight * smoothness
    loss = photometric + smoothness
    return loss, {"photometric": float(photometric.detach()), "smoothness": float(smoothness.detach()),
                  "kept_pixels": float(kept.detach())}


def validation_photometric_error(out: dict, batch: dict, ssim_weight: float = 0.85) -> float:
    """Mean per-pixel minimum reprojection error of the final depth over every pixel a source sees (no
    auto-mask, which a worse depth could enlarge): the validation score when no ground truth exists."""
    images = batch["images"]
    T = out.get("relative_pose_corrected", out["relative_pose"])
    errors, seen = reprojection_errors(images[:, 0], images[:, 1:], out["depth"], T, batch["intrinsics"],
                                       ssim_weight)
    minimum, any_seen = min_reprojection(errors, seen)
    return float(minimum[any_seen].mean()) if any_seen.any() else float("nan")
