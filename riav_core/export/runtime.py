"""onnxruntime in place of the torch forward: the same call, the same outputs, an exported graph underneath.

    model = OnnxRuntimeModel(riav_core.load_model(path), device="cpu")
    out = model(images, intrinsics, cam_to_world, iters=12, depth_range=(0.25, 20.0))   # out["depth"], ...

One onnxruntime InferenceSession per (iters, width, height, views), created from the cached export (riav_core.export.cache) the first
time that combination is asked for, so a changed iteration count applies to the very next call. Execution
providers are tried in the given order (default TensorRT, CUDA, CPU) among those this onnxruntime build has;
with a CUDA device an InferenceSession that would run on the CPU is an error, never a silent fallback.
"""
from __future__ import annotations

import logging
from collections import OrderedDict
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from ..model import RIAVMVS, validate_inputs, validate_iters
from .cache import cached_export, default_cache_dir
from .graph import INPUT_NAMES, output_names
from .onnx_file import DEFAULT_OPSET, ExportSpec, weights_sha256

log = logging.getLogger(__name__)

DEFAULT_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
GPU_PROVIDERS = frozenset({"TensorrtExecutionProvider", "CUDAExecutionProvider"})


class OnnxRuntimeMissing(ImportError):
    """onnxruntime is not installed; the message says what to install."""


def import_onnxruntime() -> Any:
    try:
        import onnxruntime
    except ImportError as err:
        raise OnnxRuntimeMissing(
            "the onnxruntime backend needs the onnx and onnxruntime packages: pip install 'riav_ros[onnx]' "
            "(on a GPU machine, onnxruntime-gpu in place of onnxruntime)") from err
    return onnxruntime


def select_providers(requested: Sequence[str], available: Sequence[str], device: str) -> list[str]:
    """The requested providers this build has, in the requested order; GPU ones only for a CUDA device.

    Raises ValueError when nothing is left, or when a CUDA device is asked for and no GPU provider is available.
    """
    unknown = [p for p in requested if p not in available]
    if unknown:
        log.info("onnxruntime providers not in this build, skipped: %s", ", ".join(unknown))
    chosen = [p for p in requested if p in available]
    if not device.startswith("cuda"):
        chosen = [p for p in chosen if p not in GPU_PROVIDERS]
    elif not any(p in GPU_PROVIDERS for p in chosen):
        raise ValueError(f"device={device} but none of the requested onnxruntime providers "
                         f"({', '.join(requested)}) runs on the GPU in this build (available: "
                         f"{', '.join(available)}); install onnxruntime-gpu or set device to cpu")
    if not chosen:
        raise ValueError(f"none of the requested onnxruntime providers ({', '.join(requested)}) suits "
                         f"device={device} (available: {', '.join(available)})")
    return chosen


class OnnxRuntimeModel:
    """Callable like RIAVMVS at inference (batch 1, fp32), running per-configuration ONNX exports of `model`."""

    def __init__(self, model: RIAVMVS, *, device: str = "cpu", providers: Sequence[str] = DEFAULT_PROVIDERS,
                 cache_dir: str | Path | None = None, threads: int | None = None, max_graphs: int = 4,
                 opset: int = DEFAULT_OPSET) -> None:
        self._ort = import_onnxruntime()
        self.model = model
        self.device = device
        self.providers = select_providers(tuple(providers), self._ort.get_available_providers(), device)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.threads = threads
        self.max_graphs = max_graphs
        self.opset = opset
        self._weights_hash = weights_sha256(model)
        self._graphs: OrderedDict[ExportSpec, Any] = OrderedDict()
        #: the providers of the most recently created InferenceSession, best first (empty before the first call)
        self.providers_in_use: tuple[str, ...] = ()

    # The attributes the pipeline and the tools read from a model.
    @property
    def config(self):
        return self.model.config

    @property
    def variant(self) -> str:
        return self.model.variant

    @property
    def has_confidence(self) -> bool:
        return self.model.has_confidence

    def graph(self, spec: ExportSpec) -> Any:
        """The onnxruntime InferenceSession for `spec`, exporting and loading it on first use (least recently used go)."""
        if spec in self._graphs:
            self._graphs.move_to_end(spec)
            return self._graphs[spec]
        path = cached_export(self.model, spec, self._weights_hash, self.cache_dir)
        options = self._ort.SessionOptions()
        threads = self.threads if self.threads is not None else torch.get_num_threads()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        graph = self._ort.InferenceSession(str(path), sess_options=options,
                                             providers=self._provider_options())
        active = graph.get_providers()
        if self.device.startswith("cuda") and active[0] not in GPU_PROVIDERS:
            raise RuntimeError(f"device={self.device} but onnxruntime placed the graph on {active[0]} "
                               f"(CUDA libraries missing?); refusing to run on the CPU")
        log.info("onnxruntime InferenceSession for %s on %s", path.name, ", ".join(active))
        self.providers_in_use = tuple(active)
        self._graphs[spec] = graph
        while len(self._graphs) > self.max_graphs:
            self._graphs.popitem(last=False)
        return graph

    def _provider_options(self) -> list[Any]:
        out: list[Any] = []
        for name in self.providers:
            if name == "TensorrtExecutionProvider":  # engine builds take minutes: keep them next to the files
                out.append((name, {"trt_engine_cache_enable": True,
                                   "trt_engine_cache_path": str(self.cache_dir / "tensorrt")}))
            elif name == "CUDAExecutionProvider" and ":" in self.device:
                out.append((name, {"device_id": int(self.device.split(":")[1])}))
            else:
                out.append(name)
        return out

    def __call__(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor,
                 iters: int | None = None, depth_range: tuple[float, float] | None = None) -> dict[str, torch.Tensor]:
        config = self.model.config
        iters = config.default_iters if iters is None else int(iters)
        depth_range = (config.min_depth, config.max_depth) if depth_range is None else depth_range
        validate_iters(iters)
        validate_inputs(images, intrinsics, cam_to_world, depth_range)
        if images.shape[0] != 1:
            raise ValueError(f"the ONNX graph takes one sample (batch 1), got a batch of {images.shape[0]}")
        n, _, height, width = images.shape[1:]
        graph = self.graph(ExportSpec(iters, width, height, n, self.opset))
        feeds = dict(zip(INPUT_NAMES, (_numpy(images), _numpy(intrinsics), _numpy(cam_to_world),
                                       np.asarray(depth_range, dtype=np.float32))))
        results = graph.run(list(output_names(self.model)), feeds)
        return {name: torch.from_numpy(value).to(images.device)
                for name, value in zip(output_names(self.model), results)}


def _numpy(tensor: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(tensor.detach().to("cpu", torch.float32).numpy())
