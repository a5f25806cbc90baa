"""The computation an ONNX file holds: RIAVMVS at a fixed number of GRU iterations, tensors in, tensors out.

Everything that is Python-level in the torch call (the iteration count, the depth range turned into planes, the
input checks) is fixed or moved: the iterations are unrolled, the planes are computed inside the graph from the
`depth_range` input, and the inputs are checked by the caller (OnnxRuntimeModel runs the same validate_inputs).
"""
from __future__ import annotations

import torch
from torch import nn

from riav_core.geometry import inverse_depth_bins
from riav_core.model.output import ModelOutput
from riav_core.model.riavmvs import RIAVMVS

INPUT_NAMES = ("images", "intrinsics", "cam_to_world", "depth_range")


def output_names(model: RIAVMVS) -> tuple[str, ...]:
    """The ModelOutput keys a graph returns: `depth`, plus `confidence` for the variant with a confidence head."""
    return ("depth", "confidence") if model.has_confidence else ("depth",)


class FixedIterationForward(nn.Module):
    """images [1,N,3,H,W], intrinsics [1,N,3,3], cam_to_world [1,N,4,4], depth_range [2] -> depth (+ confidence)."""

    def __init__(self, model: RIAVMVS, iters: int):
        super().__init__()
        if iters < 1:
            raise ValueError(f"iters must be >= 1, got {iters}")
        self.model = model
        self.iters = int(iters)

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor,
                depth_range: torch.Tensor) -> tuple[torch.Tensor, ...]:
        config = self.model.config
        near, far = depth_range[0], depth_range[1]
        planes = (inverse_depth_bins(near, far, config.num_bins, images.device),
                  inverse_depth_bins(near, far, config.num_fine_bins, images.device))
        depth_net = self.model.depth
        form, depth_net.correlation_form = depth_net.correlation_form, "onnxruntime"  # the form for the graph
        try:
            out: ModelOutput = self.model.predict(images, intrinsics, cam_to_world, self.iters, planes)
        finally:
            depth_net.correlation_form = form
        return tuple(out[name] for name in output_names(self.model))
