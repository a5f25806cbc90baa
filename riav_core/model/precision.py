"""Numeric precisions the model runs in, and whether a device runs them natively.

Why refuse instead of trying: a CPU without bf16 (or fp16) instructions still accepts autocast, but every
convolution then goes through a slow emulated path (a full 4-iteration forward that takes 8 s in fp32 did not
finish in 5 minutes in bf16 on an AVX2 CPU). A robot is better served by a clear error at start-up than by a
node that silently never answers.
"""
from __future__ import annotations

import torch

from riav_core.text import clip_repr

__all__ = ["PRECISIONS", "ONNX_PRECISIONS", "ALL_PRECISIONS", "PrecisionUnsupported", "autocast_dtype",
           "unsupported_reason", "backend_precision_reason"]

#: Precision name -> autocast dtype (None: plain fp32, what parity with the authors' code is defined for).
PRECISIONS: dict[str, torch.dtype | None] = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
#: What the onnxruntime backend runs: the exported graph, or its statically quantised int8 copy (CPU only).
ONNX_PRECISIONS = ("fp32", "int8")
#: Every precision a user can ask for (int8 with backend onnxruntime only).
ALL_PRECISIONS = (*PRECISIONS, "int8")


class PrecisionUnsupported(ValueError):
    """The device has no native support for the requested precision."""


def _cpu_probe(name: str) -> bool:
    """One of torch's CPU feature probes (``torch.cpu._is_*_supported``); False where this build lacks it."""
    probe = getattr(torch.cpu, name, None)
    return bool(probe()) if callable(probe) else False


def cpu_has_native(precision: str) -> bool:
    """Whether this CPU has instructions for ``precision`` matrix work (AVX512-BF16 / AMX for bf16, AMX-FP16)."""
    if precision == "bf16":
        return _cpu_probe("_is_avx512_bf16_supported") or _cpu_probe("_is_amx_tile_supported")
    if precision == "fp16":
        return _cpu_probe("_is_amx_fp16_supported")
    return True


def unsupported_reason(precision: str, device: torch.device | str) -> str | None:
    """Why ``precision`` cannot run natively on ``device`` in the torch model, or None when it can (fp32 always
    can)."""
    if precision == "int8":
        return ("precision int8 is the statically quantised ONNX graph of the onnxruntime backend; the torch model "
                "runs fp32, bf16 or fp16")
    if not isinstance(precision, str) or precision not in PRECISIONS:
        return f"precision must be one of {', '.join(PRECISIONS)}, got {clip_repr(precision)}"
    if precision == "fp32":
        return None
    kind = torch.device(device).type
    if kind == "cpu" and not cpu_has_native(precision):
        instructions = "AVX512-BF16 or AMX" if precision == "bf16" else "AMX-FP16"
        return (f"precision {precision} needs {instructions} instructions on a CPU, and this one "
                f"({torch.backends.cpu.get_cpu_capability()}) has none: it would run emulated, many times slower "
                "than fp32; use fp32 on this CPU")
    if kind == "cuda" and precision == "bf16" and not torch.cuda.is_bf16_supported(including_emulation=False):
        return "precision bf16 needs a CUDA device of compute capability 8.0 or newer; use fp16 or fp32"
    return None


def backend_precision_reason(precision: str, backend: str, device: str) -> str | None:
    """Why ``precision`` cannot run with ``backend`` ("torch" or "onnxruntime") on ``device``, or None.

    int8 is not emulated anywhere: it is onnxruntime's CPU provider running the quantised graph, so it needs
    both backend onnxruntime and device cpu (the choice is explicit rather than implied, so a parameter file
    always says which runtime serves the depth).
    """
    if backend != "onnxruntime":
        if precision == "int8":
            return "precision int8 needs backend onnxruntime (it runs the statically quantised ONNX graph)"
        return unsupported_reason(precision, device)
    if precision not in ONNX_PRECISIONS:
        return (f"precision {clip_repr(precision)} needs backend torch: the onnxruntime graphs are "
                f"{' or '.join(ONNX_PRECISIONS)}")
    if precision == "int8" and torch.device(device).type != "cpu":
        return f"precision int8 runs on the CPU (onnxruntime's CPU provider), not device {clip_repr(device)}"
    return None


def autocast_dtype(precision: str, device: torch.device | str) -> torch.dtype | None:
    """The autocast dtype for ``precision`` on ``device``; PrecisionUnsupported when it would run emulated."""
    reason = unsupported_reason(precision, device)
    if reason is not None:
        raise PrecisionUnsupported(reason)
    return PRECISIONS[precision]
