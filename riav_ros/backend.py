"""The inference backend behind the pipeline: the torch model itself, or its ONNX export under onnxruntime.

Both are called the same way (``backend(images, intrinsics, cam_to_world, iters=..., depth_range=...)`` returns
``depth`` and, for the full variant, ``confidence``) and expose the model facts the pipeline reads, so the
pipeline never branches on which one runs. ``backend`` and ``onnx_providers`` (NodeParams) choose it.
"""
from __future__ import annotations

from typing import Any, Mapping, Protocol

import torch

from riav_ros.params import NodeParams, ParamError

__all__ = ["DepthBackend", "make_backend", "check_device"]


class DepthBackend(Protocol):
    """What DepthPipeline calls for a prediction."""

    config: Any
    variant: str
    has_confidence: bool

    def __call__(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor, *,
                 iters: int, depth_range: tuple[float, float]) -> Mapping[str, torch.Tensor]: ...


def check_device(device: str) -> None:
    """ParamError when this torch build cannot run on ``device``: never a silent move to the CPU."""
    if device.startswith("cuda") and not torch.cuda.is_available():
        reason = "this torch build has no CUDA" if torch.version.cuda is None else "no CUDA device is visible"
        raise ParamError(f"device={device!r}, but {reason} (torch {torch.__version__}); use device:=cpu or "
                         "install a CUDA build of torch")
    if device.startswith("cuda:") and int(device[5:]) >= torch.cuda.device_count():
        raise ParamError(f"device={device!r}, but only {torch.cuda.device_count()} CUDA device(s) are visible")
    if device == "mps" and not torch.backends.mps.is_available():
        raise ParamError("device='mps', but MPS is not available here; use device:=cpu")


def make_backend(params: NodeParams, model: Any) -> DepthBackend:
    """The backend ``params.backend`` names, running ``model`` (a loaded RIAVMVS, or a stand-in for tests)."""
    if params.backend == "torch":
        return model
    from riav_core.export import OnnxRuntimeMissing, OnnxRuntimeModel

    try:
        return OnnxRuntimeModel(model, device=params.device, providers=params.provider_list)
    except (OnnxRuntimeMissing, ValueError) as err:
        raise ParamError(f"backend onnxruntime: {err}") from err
