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
    """A CUDA device that torch cannot use is a start-up error, never a silent move to the CPU."""
    if device.startswith("cuda"):
        index = int(device.split(":")[1]) if ":" in device else 0
        if not torch.cuda.is_available() or index >= torch.cuda.device_count():
            raise ParamError(f"device={device} but torch {torch.__version__} sees "
                             f"{torch.cuda.device_count() if torch.cuda.is_available() else 'no'} CUDA device(s)")


def make_backend(params: NodeParams, model: Any) -> DepthBackend:
    """The backend ``params.backend`` names, running ``model`` (a loaded RIAVMVS, or a stand-in for tests)."""
    if params.backend == "torch":
        return model
    from riav_core.export import OnnxRuntimeMissing, OnnxRuntimeModel

    try:
        return OnnxRuntimeModel(model, device=params.device, providers=params.provider_list)
    except (OnnxRuntimeMissing, ValueError) as err:
        raise ParamError(f"backend onnxruntime: {err}") from err
