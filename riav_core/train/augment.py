"""Training augmentations of the authors' recipe: colour jitter on the network input, metric scale jitter."""
from __future__ import annotations

import random

import torch


def color_augment(images: torch.Tensor, strength: float = 0.2) -> torch.Tensor:
    """Gamma, contrast and brightness jitter in random order, per sample, applied to all its views alike.

    As upstream, a sample is left alone unless its mean RGB (0–255 scale) lies in (55, 200): very dark or very
    bright images would be pushed out of range. images: [B,N,3,H,W] in [0,1]; the losses keep the originals.
    """
    out = images.clone()
    for b in range(images.shape[0]):
        mean = float(images[b].mean()) * 255
        if not 55 < mean < 200:
            continue
        ops = ["gamma", "contrast", "brightness"]
        random.shuffle(ops)
        x = out[b]
        for op in ops:
            factor = random.uniform(1 - strength, 1 + strength)
            if op == "gamma":
                x = x.clamp(min=0) ** factor
            elif op == "contrast":
                x = (x - x.mean()) * factor + x.mean()
            else:
                x = x * factor
        out[b] = x.clamp(0, 1)
    return out


def scale_augment(batch: dict[str, torch.Tensor], depth_range: tuple[float, float],
                  wide: tuple[float, float] = (0.666, 1.5), narrow: tuple[float, float] = (0.8, 1.25),
                  p_wide: float = 0.5) -> dict[str, torch.Tensor]:
    """Scale the world: depth and camera translations × s, with s limited so valid depths stay in range.

    Multi-view geometry is scale-invariant but a metric network is not; this teaches it the range of scales.
    """
    lo, hi = depth_range
    batch = dict(batch)
    depth = batch["depth"].clone()
    poses = {k: batch[k].clone() for k in ("cam_to_world", "cam_to_world_noisy") if k in batch}
    for b in range(depth.shape[0]):
        valid = depth[b][(depth[b] >= lo) & (depth[b] <= hi)]
        if valid.numel() == 0:
            continue
        s_lo, s_hi = wide if random.random() < p_wide else narrow
        s_lo = max(s_lo, lo / float(valid.min()))
        s_hi = min(s_hi, hi / float(valid.max()))
        if s_lo >= s_hi:
            continue
        s = random.uniform(s_lo, s_hi)
        depth[b] = depth[b] * s
        for pose in poses.values():
            pose[b, :, :3, 3] *= s
    batch["depth"] = depth
    batch.update(poses)
    return batch
