"""The depth-parity criterion shared by the parity tests (model vs the authors, onnxruntime vs torch).

|Δdepth| ≤ 1e-4 m at every pixel except where the fine index θ↑ lies within 1e-3 of an integer: there the
floor() of the depth regression may legitimately pick the neighbouring plane (those pixels are reported apart).
"""
from __future__ import annotations

import torch

DEPTH_TOL_M = 1e-4


def near_integer(index_up: torch.Tensor) -> torch.Tensor:
    """Bin-boundary pixels: θ↑ within 1e-3 of an integer."""
    return (index_up - index_up.round()).abs() < 1e-3


def off_boundary_error(ours: torch.Tensor, reference: torch.Tensor, boundary: torch.Tensor) -> float:
    """Largest |ours − reference| over the pixels that are not bin-boundary pixels."""
    assert ours.shape == reference.shape == boundary.shape, (ours.shape, reference.shape, boundary.shape)
    return (ours - reference).abs()[~boundary].max().item()
