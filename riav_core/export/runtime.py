"""onnxruntime in place of the torch forward: the same call, the same outputs, an exported graph underneath.

    model = OnnxRuntimeModel(riav_core.load_model(path), device="cpu")
    out = model(images, intrinsics, cam_to_world, iters=12, depth_range=(0.25, 20.0))   # out["depth"], ...

One onnxruntime InferenceSession per (iters, width, height, views, precision), created from the verified cached
export (riav_core.export.cache) the first time that combination is asked for; exports, int8 quantisations and
InferenceSession builds (a TensorRT engine build takes minutes) run one at a time. ``precision="int8"`` runs the statically
quantised copy of the graph (riav_core.export.quantize; CPU only), calibrated on ``calibration``.

- ``background_exports = False`` (default: tools, replay): the call prepares its graph in the calling thread
  and waits, so every call runs exactly the iteration count and views it asked for.
- ``background_exports = True`` (the live node): a call whose graph is not ready starts its preparation on a
  background thread (the export itself in a child process, see child_export) and runs the most recently used
  ready graph of the same size with at most as many views (the first views of the input: the reference and
  the best measurement frames), one of the requested precision first; ``last_run`` says what ran. Only when
  no such graph exists does the call wait. A preparation that failed is not retried in this mode.

Execution providers are tried in the given order (default TensorRT, CUDA, CPU) among those this onnxruntime
build has; with a CUDA device an InferenceSession that would run on the CPU is an error, never a silent fallback.
"""
from __future__ import annotations

import atexit
import functools
import logging
import threading
from collections import OrderedDict
from concurrent.futures import Future, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence, cast

import numpy as np
import torch

from riav_core.model.output import ModelOutput
from riav_core.model.riavmvs import RIAVMVS, validate_inputs, validate_iters
from riav_core.pose_alignment import PoseAlignmentConfig
from riav_core.text import clip_repr
from riav_core.export.cache import CacheEntry, CacheLimits, OnnxCache
from riav_core.export.child_export import export_in_child
from riav_core.export.graph import INPUT_NAMES, output_names
from riav_core.export.onnx_file import DEFAULT_OPSET, GRAPH_PRECISIONS, ExportSpec, weights_sha256
from riav_core.export.quantize import CalibrationSet

log = logging.getLogger(__name__)

DEFAULT_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
GPU_PROVIDERS = frozenset({"TensorrtExecutionProvider", "CUDAExecutionProvider"})


# InferenceSession builds run on daemon threads, which Python ends mid-C++ at exit (aborting the process): at exit,
# the build in progress finishes and no new one starts.
_session_builds = threading.Lock()
_exiting = threading.Event()


@atexit.register
def _finish_session_builds() -> None:
    _exiting.set()
    with _session_builds:
        pass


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


@dataclass(frozen=True)
class RunInfo:
    """What the latest call asked for, what it ran, and the graphs still being prepared or failed."""

    requested: ExportSpec
    used: ExportSpec
    preparing: tuple[ExportSpec, ...] = ()
    failed: tuple[ExportSpec, ...] = ()


class OnnxRuntimeModel:
    """Callable like RIAVMVS at inference (batch 1, fp32), running per-configuration ONNX exports of `model`."""

    def __init__(self, model: RIAVMVS, *, device: str = "cpu", providers: Sequence[str] = DEFAULT_PROVIDERS,
                 cache_dir: str | Path | None = None, threads: int | None = None, max_graphs: int = 4,
                 opset: int = DEFAULT_OPSET, cache_limits: CacheLimits = CacheLimits(),
                 calibration: CalibrationSet = CalibrationSet()) -> None:
        self._ort = import_onnxruntime()
        self.model = model
        self.device = device
        self.providers = select_providers(tuple(providers), self._ort.get_available_providers(), device)
        self.cache = OnnxCache(cache_dir, cache_limits)
        self.cache_dir = self.cache.directory
        self.threads = threads
        self.max_graphs = max_graphs
        self.opset = opset
        #: the keyframes that calibrate int8 graphs (part of their cache key)
        self.calibration = calibration
        #: True: a graph that is not ready is prepared in the background meanwhile (see the module docstring)
        self.background_exports = False
        #: How background mode exports: in a child process (called like export_onnx)
        self.background_exporter: Callable[..., Any] = export_in_child
        self._weights_hash = weights_sha256(model)
        self._lock = threading.Lock()  # guards _graphs and _preparing
        self._one_export = threading.Lock()  # exports and InferenceSession builds run one at a time
        self._graphs: OrderedDict[ExportSpec, Any] = OrderedDict()
        self._preparing: dict[ExportSpec, Future] = {}  # in flight, or failed (done with an exception)
        #: the providers of the most recently created InferenceSession, best first (empty before the first call)
        self.providers_in_use: tuple[str, ...] = ()
        #: what the latest call ran (None before the first call)
        self.last_run: RunInfo | None = None
        self._stand_in_noted: set[ExportSpec] = set()  # requested specs whose stand-in was logged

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
        """The onnxruntime InferenceSession for `spec`, waiting for its export and load when it is not ready."""
        with self._lock:
            if spec in self._graphs:
                self._graphs.move_to_end(spec)
                return self._graphs[spec]
            future = self._preparing.get(spec)
            if future is not None and future.done() and future.exception() is not None:
                future = None  # a caller that waits asks again
            run_here = future is None
            if run_here:
                future = self._preparing[spec] = Future()
        if run_here:  # in this thread: Ctrl-C interrupts it, and an exit never finds it half done
            self._prepare(spec, future, in_child=False)
        return future.result()

    def wait_for_exports(self, timeout: float | None = None) -> None:
        """Block until every preparation in flight has ended (tools and tests; never the inference path)."""
        with self._lock:
            futures = list(self._preparing.values())
        _, not_done = wait(futures, timeout)  # a failure is reported to the calls that need that graph
        if not_done:
            raise TimeoutError(f"{len(not_done)} ONNX graph(s) still being prepared after {timeout} s")

    def _prepare_in_background(self, spec: ExportSpec) -> Future:
        """The preparation of `spec`, started unless one is in flight or has failed."""
        with self._lock:
            future = self._preparing.get(spec)
            if future is None:
                future = self._preparing[spec] = Future()
                threading.Thread(target=self._prepare, args=(spec, future, self.background_exports),
                                 name="riav-onnx-export", daemon=True).start()
            return future

    def _prepare(self, spec: ExportSpec, future: Future, in_child: bool) -> None:
        try:
            with self._one_export:
                graph = self._load(spec, in_child)
        except BaseException as err:  # kept in the future: the calls that need this graph report it
            log.error("ONNX graph for %s could not be prepared: %s: %s", _describe(spec), type(err).__name__,
                      clip_repr(str(err), 300))
            future.set_exception(err)
            return
        with self._lock:
            self._graphs[spec] = graph
            while len(self._graphs) > self.max_graphs:
                self._graphs.popitem(last=False)
            del self._preparing[spec]
        future.set_result(graph)

    def _load(self, spec: ExportSpec, in_child: bool) -> Any:
        exporter = None
        if in_child:
            exporter = self.background_exporter
            if "TensorrtExecutionProvider" in self.providers:  # the child builds the engines too
                engines_for = self.cache.entry(self.model.variant, self._weights_hash, spec)
                exporter = functools.partial(exporter, build_providers=self._provider_options(engines_for))
        entry = self.cache.get(self.model, spec, self._weights_hash, exporter=exporter)
        options = self._ort.SessionOptions()
        threads = self.threads if self.threads is not None else torch.get_num_threads()
        options.intra_op_num_threads = threads
        options.graph_optimization_level = self._ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.execution_mode = self._ort.ExecutionMode.ORT_SEQUENTIAL
        options.inter_op_num_threads = 1
        with _session_builds:
            if _exiting.is_set():
                raise RuntimeError("the process is exiting")
            graph = self._ort.InferenceSession(str(entry.onnx), sess_options=options,
                                               providers=self._provider_options(entry))
        active = graph.get_providers()
        if self.device.startswith("cuda") and active[0] not in GPU_PROVIDERS:
            raise RuntimeError(f"device={self.device} but onnxruntime placed the graph on {active[0]} "
                               f"(CUDA libraries missing?); refusing to run on the CPU")
        log.info("onnxruntime InferenceSession for %s on %s", entry.onnx.name, ", ".join(active))
        self.providers_in_use = tuple(active)
        return graph

    def _provider_options(self, entry: CacheEntry) -> list[Any]:
        out: list[Any] = []
        for name in self.providers:
            if name == "TensorrtExecutionProvider":  # engines of this graph only, removed with its cache entry
                out.append((name, {"trt_engine_cache_enable": True, "trt_engine_cache_path": str(entry.engines)}))
            elif name == "CUDAExecutionProvider" and ":" in self.device:
                out.append((name, {"device_id": int(self.device.split(":")[1])}))
            else:
                out.append(name)
        return out

    def _session_for(self, spec: ExportSpec) -> tuple[ExportSpec, Any]:
        """(the spec that runs, its InferenceSession): `spec`'s own, or in background mode a ready stand-in."""
        with self._lock:
            if spec in self._graphs:
                self._graphs.move_to_end(spec)
                return spec, self._graphs[spec]
        if not self.background_exports:
            return spec, self.graph(spec)
        future = self._prepare_in_background(spec)
        with self._lock:
            if spec in self._graphs:  # became ready just now
                return spec, self._graphs[spec]
            stand_ins = [(s.precision == spec.precision, s.views, order, s) for order, s in enumerate(self._graphs)
                         if (s.width, s.height, s.opset) == (spec.width, spec.height, spec.opset)
                         and s.views <= spec.views]
            if stand_ins:
                used = max(stand_ins)[-1]
                self._graphs.move_to_end(used)
                return used, self._graphs[used]
        return spec, future.result()  # nothing to run meanwhile; raises when the preparation failed

    def __call__(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor,
                 iters: int | None = None, depth_range: tuple[float, float] | None = None,
                 precision: str = "fp32", pose_alignment: PoseAlignmentConfig | None = None) -> ModelOutput:
        """The forward's ModelOutput, restricted to what a graph returns (`depth`, and `confidence` for full)."""
        if pose_alignment is not None:  # the graph is the authors' inference; alignment runs in torch only
            raise ValueError("pose_alignment runs in the torch model only, not in an exported graph")
        if precision not in GRAPH_PRECISIONS:  # the same call as the torch model otherwise
            raise ValueError(f"the onnxruntime backend runs {' or '.join(GRAPH_PRECISIONS)} graphs, not "
                             f"{clip_repr(precision)}")
        if precision == "int8" and self.device != "cpu":
            raise ValueError(f"int8 graphs are calibrated for onnxruntime's CPU provider; device={self.device} "
                             "runs fp32")
        config = self.model.config
        iters = config.default_iters if iters is None else int(iters)
        depth_range = config.trained_depth_range if depth_range is None else depth_range
        validate_iters(iters)
        validate_inputs(images, intrinsics, cam_to_world, depth_range)
        if images.shape[0] != 1:
            raise ValueError(f"the ONNX graph takes one sample (batch 1), got a batch of {images.shape[0]}")
        n, _, height, width = images.shape[1:]
        requested = ExportSpec(iters, width, height, n, self.opset, precision,
                               self.calibration if precision == "int8" else None)
        used, graph = self._session_for(requested)
        views = used.views  # a stand-in with fewer views runs the reference and the first (best) sources
        feeds = dict(zip(INPUT_NAMES, (_numpy(images[:, :views]), _numpy(intrinsics[:, :views]),
                                       _numpy(cam_to_world[:, :views]), np.asarray(depth_range, dtype=np.float32))))
        results = graph.run(list(output_names(self.model)), feeds)
        with self._lock:
            preparing = tuple(s for s, f in self._preparing.items() if not f.done())
            failed = tuple(s for s, f in self._preparing.items() if f.done() and f.exception() is not None)
        self.last_run = RunInfo(requested, used, preparing, failed)
        if used != requested and requested not in self._stand_in_noted:
            self._stand_in_noted.add(requested)
            log.info("ONNX graph for %s not ready (%s); running %s until it is", _describe(requested),
                     "its preparation failed" if requested in failed else "exporting", _describe(used))
        return cast(ModelOutput, {name: torch.from_numpy(value).to(images.device)
                                  for name, value in zip(output_names(self.model), results)})


def _describe(spec: ExportSpec) -> str:
    return f"T={spec.iters}, {spec.views} views, {spec.width}x{spec.height}, {spec.precision}"


def _numpy(tensor: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(tensor.detach().to("cpu", torch.float32).numpy())
