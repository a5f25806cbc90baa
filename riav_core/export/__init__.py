"""ONNX export of RIAV-MVS and an onnxruntime drop-in for the torch forward (needs the `[onnx]` extra)."""
from riav_core.export.cache import CacheError, CacheLimits, OnnxCache, cached_export, default_cache_dir
from riav_core.export.graph import INPUT_NAMES, FixedIterationForward, output_names
from riav_core.export.onnx_file import (DEFAULT_OPSET, ExportSpec, export_onnx, file_sha256, read_metadata,
                                       weights_sha256)
from riav_core.export.runtime import DEFAULT_PROVIDERS, OnnxRuntimeMissing, OnnxRuntimeModel, RunInfo, select_providers

__all__ = ["ExportSpec", "export_onnx", "read_metadata", "file_sha256", "weights_sha256", "cached_export",
           "default_cache_dir", "OnnxCache", "CacheLimits", "CacheError", "FixedIterationForward", "INPUT_NAMES",
           "output_names", "DEFAULT_OPSET", "OnnxRuntimeModel", "OnnxRuntimeMissing", "RunInfo", "DEFAULT_PROVIDERS",
           "select_providers"]
