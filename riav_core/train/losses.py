"""The paper's training objective, as the authors' code computes it.

total = Σ_t γ^(T−t−1) · L1inv(depth_t)            sequence loss over the T GRU iterations (off-by-one weights)
      + γ^(T−2) · L1inv(upsampled soft-argmin)     the cost volume's own depth, masked by gt > 0
      + photometric(SSIM + L1, min over sources)   pose variants only; trains the pose net and the depth
      [+ w · two-hot CE on the cost volume]          optional (matching_weight, 0 = the authors' objective)

`pose_loss` is the project's supervised objective for the pose net alone (TrainConfig objective "pose").
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from riav_core.geometry import homogeneous_intrinsics, inverse_depth_bins
from riav_core.train.matching import matching_loss


@dataclass(frozen=True)
class LossConfig:
    gamma: float = 0.9
    ssim_weight: float = 0.85
    photometric_weight: float = 1.0
    #: Clamp predictions to the depth range inside the loss (value only; the gradient passes straight through).
    #: Off in the authors' objective; on, it stops the 1/0.001 = 1000 inverse-depth spikes a freshly initialised
    #: net produces from dominating early training, while clipped pixels are still pulled back into range.
    clamp_prediction: bool = False
    #: Weight of the matching cross-entropy (matching.py) on the final pass's cost volume; 0 in the authors'
    #: objective. Kept on after matching pre-training so the features do not drift while the GRU learns.
    matching_weight: float = 0.0


def sequence_weights(num_iters: int, gamma: float = 0.9) -> list[float]:
    """Weights of iterations t = 1…T: γ^(T−t−1), so the last gets γ^−1 and the first γ^(T−2)."""
    return [gamma ** (num_iters - t - 1) for t in range(1, num_iters + 1)]


def inverse_depth_l1(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Σ|1/gt − 1/pred| over valid pixels / number of valid pixels (pooled over the batch)."""
    count = valid.sum().clamp(min=1)
    diff = (1.0 / gt.clamp(min=1e-6) - 1.0 / pred.clamp(min=1e-6)).abs()
    return (diff * valid).sum() / count


def sequence_loss(depth_iters: list[torch.Tensor], gt: torch.Tensor, depth_range: tuple[float, float],
                  gamma: float = 0.9, valid: torch.Tensor | None = None,
                  clamp_prediction: bool = False) -> torch.Tensor:
    """Iteration-weighted L1 on inverse depth. depth_iters[0] is the (unsupervised) initial depth."""
    lo, hi = depth_range
    if valid is None:
        valid = (gt >= lo) & (gt <= hi)
    valid = valid.float()
    preds = depth_iters[1:]
    total = gt.new_zeros(())
    for weight, pred in zip(sequence_weights(len(preds), gamma), preds):
        if clamp_prediction:  # clamped value, identity gradient: out-of-range pixels still get pulled back
            pred = pred + (pred.clamp(lo, hi) - pred).detach()
        total = total + weight * inverse_depth_l1(pred, gt, valid)
    return total


def softargmin_loss(softargmin_depth: torch.Tensor, gt: torch.Tensor, num_iters: int,
                    gamma: float = 0.9) -> torch.Tensor:
    """L1-inv of the 1/4 soft-argmin depth upsampled (bilinear, align_corners=False), over gt > 0, × γ^(T−2)."""
    up = F.interpolate(softargmin_depth, size=gt.shape[-2:], mode="bilinear", align_corners=False)
    return gamma ** (num_iters - 2) * inverse_depth_l1(up, gt, (gt > 0).float())


def ssim_dissimilarity(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(1 − SSIM)/2 over 3x3 windows with reflection padding, clamped to [0, 1] (monodepth2 style)."""
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x ** 2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y ** 2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    den = (mu_x ** 2 + mu_y ** 2 + c1) * (sigma_x + sigma_y + c2)
    return ((1 - num / den) / 2).clamp(0, 1)


def photometric_error(pred: torch.Tensor, target: torch.Tensor, ssim_weight: float = 0.85) -> torch.Tensor:
    """Per-pixel 0.85·SSIM-dissimilarity + 0.15·L1, averaged over channels: [B,1,H,W]."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    return ssim_weight * ssim_dissimilarity(pred, target).mean(1, keepdim=True) + (1 - ssim_weight) * l1


def warp_for_loss(src: torch.Tensor, depth: torch.Tensor, T: torch.Tensor, K_src: torch.Tensor,
                  K_ref: torch.Tensor, border: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp a source image into the reference for the photometric loss, plus the in-view mask [B,1,H,W].

    This warp uses the x/(W−1)·2−1 normalisation with border padding (monodepth2's BackprojectDepth/Project3D),
    unlike the cost volume's convention; the mask keeps pixels landing at least `border` px inside the source.
    """
    b, _, h, w = src.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=src.dtype, device=src.device),
                            torch.arange(w, dtype=src.dtype, device=src.device), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)], 0).view(1, 3, -1)
    cam = torch.linalg.inv(K_ref) @ pix * depth.view(b, 1, -1)                      # [B,3,HW]
    P = homogeneous_intrinsics(K_src) @ T                                          # [B,4,4]
    proj = P[:, :3, :3] @ cam + P[:, :3, 3:]
    uv = proj[:, :2] / (proj[:, 2:3] + 1e-7)
    grid = torch.stack([uv[:, 0] / (w - 1) * 2 - 1, uv[:, 1] / (h - 1) * 2 - 1], -1).view(b, h, w, 2)
    warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=True)
    tol = 1e-3  # projection round-off must not drop pixels that land exactly on the margin
    inside = ((uv[:, 0] >= border - tol) & (uv[:, 0] <= w - 1 - border + tol) & (uv[:, 1] >= border - tol)
              & (uv[:, 1] <= h - 1 - border + tol) & (proj[:, 2] > 0)).view(b, 1, h, w)
    return warped, inside.to(src.dtype)


def photometric_loss(reference: torch.Tensor, sources: torch.Tensor, depth: torch.Tensor, T: torch.Tensor,
                     intrinsics: torch.Tensor, ssim_weight: float = 0.85) -> torch.Tensor:
    """Mean over pixels of the per-pixel minimum over sources of the masked photometric error.

    reference [B,3,H,W], sources [B,V,3,H,W] (un-augmented), depth [B,1,H,W], T [B,V,4,4] corrected ref→src,
    intrinsics [B,N,3,3]. Prediction and target are both multiplied by the in-view mask, as upstream does.
    """
    errors = []
    for j in range(sources.shape[1]):
        warped, mask = warp_for_loss(sources[:, j], depth, T[:, j], intrinsics[:, j + 1], intrinsics[:, 0])
        errors.append(photometric_error(warped * mask, reference * mask, ssim_weight))
    return torch.cat(errors, 1).min(1)[0].mean()


def total_loss(out: dict, batch: dict, depth_range: tuple[float, float], num_iters: int,
               config: LossConfig = LossConfig()) -> tuple[torch.Tensor, dict[str, float]]:
    """The whole objective for one batch; returns the loss and its parts (floats, for logging)."""
    gt = batch["depth"]
    parts = {"sequence": sequence_loss(out["depth_iters"], gt, depth_range, config.gamma,
                                       batch.get("depth_mask"), config.clamp_prediction),
             "softargmin": softargmin_loss(out["softargmin_depth"], gt, num_iters, config.gamma)}
    if config.matching_weight and "cost_volume" in out:
        volume = out["cost_volume"]
        bins = inverse_depth_bins(depth_range[0], depth_range[1], volume.shape[1], volume.device)
        parts["matching"] = config.matching_weight * matching_loss(volume, gt, bins)[0]
    if "relative_pose_corrected" in out:
        images = batch["images"]
        parts["photometric"] = config.photometric_weight * photometric_loss(
            images[:, 0], images[:, 1:], out["depth"], out["relative_pose_corrected"], batch["intrinsics"],
            config.ssim_weight)
    loss = sum(parts.values())
    return loss, {k: float(v.detach()) for k, v in parts.items()}


def pose_errors(T: torch.Tensor, T_true: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per view [...]: rotation angle (radians) and translation distance (metres) between two sets of rigid
    transforms [..., 4, 4]; for logging (the angle's arccos has no useful gradient at zero)."""
    R = T[..., :3, :3] @ T_true[..., :3, :3].transpose(-1, -2)
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    return torch.arccos(cos), (T[..., :3, 3] - T_true[..., :3, 3]).norm(dim=-1)


def pose_loss(T: torch.Tensor, T_true: torch.Tensor, translation_weight: float = 1.0) -> torch.Tensor:
    """Supervised relative-pose error of the corrected poses T [B,V,4,4] against the truth: the Frobenius
    distance of the rotations (√2·angle for small angles, smooth at zero) plus the translation distance in
    metres × `translation_weight`, averaged over views. At the scale of SLAM error (1°, 2 cm) both terms
    are about 0.02, so neither dominates."""
    rotation = (T[..., :3, :3] - T_true[..., :3, :3]).flatten(-2).norm(dim=-1)
    translation = (T[..., :3, 3] - T_true[..., :3, 3]).norm(dim=-1)
    return (rotation + translation_weight * translation).mean()
