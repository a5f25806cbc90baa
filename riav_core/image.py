"""Image operations the classical parts share (the plane-sweep baseline, photometric pose alignment)."""
from __future__ import annotations

import torch

#: Rec. 601 luma weights of R, G, B.
LUMA_WEIGHTS = (0.299, 0.587, 0.114)


def grey(images: torch.Tensor) -> torch.Tensor:
    """[..., 3, H, W] RGB -> [..., 1, H, W] luma."""
    weights = torch.tensor(LUMA_WEIGHTS, device=images.device, dtype=images.dtype)
    return (images * weights[:, None, None]).sum(dim=-3, keepdim=True)
