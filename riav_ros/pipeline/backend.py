"""The inference backend behind the pipeline: the torch model itself, or its ONNX export under onnxruntime.

Both are called the same way (``backend(images, intrinsics, cam_to_world, iters=..., depth_range=...)`` returns
``depth`` and, for the full variant, ``confidence``) and expose the model facts the pipeline reads, so the
pipeline never branches on which one runs. ``backend`` and ``onnx_providers`` (NodeParams) choose it.

The live node never waits for an ONNX export while it has a graph to run: with background exports on, a
prediction whose graph (gru_iters, views) is not exported yet runs the current one and the new setting takes
effect when the export finishes; ``prediction_details`` tells diagnostics what actually ran.
"""
from __future__ import annotations

from typing import Any, Protocol

import torch

from riav_core.model.output import ModelOutput
from riav_core.pose_alignment import PoseAlignmentConfig
from riav_ros.pipeline.params import NodeParams, ParamError

__all__ = ["DepthBackend", "make_backend", "check_device", "use_background_exports", "prediction_details"]


class DepthBackend(Protocol):
    """What DepthPipeline calls for a prediction."""

    config: Any
    variant: str
    has_confidence: bool

    def __call__(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor, *,
                 iters: int, depth_range: tuple[float, float], precision: str,
                 pose_alignment: PoseAlignmentConfig | None) -> ModelOutput: ...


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


def use_background_exports(backend: DepthBackend, enabled: bool) -> None:
    """Live node: ONNX graphs that need an export are prepared off the inference path (no-op for torch)."""
    if hasattr(backend, "background_exports"):
        backend.background_exports = enabled


def prediction_details(backend: DepthBackend, gru_iters: int, n_measurement_frames: int) -> dict[str, Any]:
    """The iteration count and measurement frames the latest prediction ran, for diagnostics.

    Under onnxruntime a prediction whose graph is still being exported runs a ready one meanwhile; then
    ``onnx_pending`` names the requested setting that takes effect when its export finishes (or that failed).
    """
    from riav_core.export.runtime import RunInfo

    run = getattr(backend, "last_run", None)
    if not isinstance(run, RunInfo):
        return {"gru_iters": gru_iters, "n_measurement_frames": n_measurement_frames}
    details: dict[str, Any] = {"gru_iters": run.used.iters, "n_measurement_frames": run.used.views - 1}
    if run.used != run.requested:
        state = "export failed, see the log" if run.requested in run.failed else "exporting, applies when done"
        precision = "" if run.requested.precision == "fp32" else f", {run.requested.precision}"
        details["onnx_pending"] = (f"gru_iters {run.requested.iters}, {run.requested.views - 1} measurement "
                                   f"frames{precision} ({state})")
    if run.used.precision != "fp32":
        details["precision_run"] = run.used.precision
    return details
