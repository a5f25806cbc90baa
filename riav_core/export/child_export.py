"""export_onnx in a child process, for exports that run while a node predicts.

An export traced on a thread of the node's own process competes with inference for the interpreter lock, and
a node that exits mid-export aborts the process ("terminate called without an active exception": Python ends
daemon threads that are inside C++ code). A child process exports instead; it is a daemon, so the parent's
exit terminates it, and on SIGTERM it removes its temporary file before ending (the cache never sees a
partial graph: export_onnx renames the finished file into place). With TensorRT among the providers the
child also builds the engines into the entry's engine directory, so the parent only loads them.
"""
from __future__ import annotations

import multiprocessing
import signal
import sys
from pathlib import Path
from typing import Any

import torch

from riav_core.text import clip_repr
from riav_core.export.onnx_file import ExportSpec, export_onnx, weights_sha256


def export_in_child(model: Any, path: str | Path, spec: ExportSpec, checkpoint_sha256: str = "",
                    weights_hash: str | None = None, *, build_providers: list[Any] | None = None) -> Path:
    """export_onnx(model, path, spec, ...) in a child process; RuntimeError with the child's reason on failure.

    build_providers: onnxruntime providers (with options) of an InferenceSession the child creates on the finished file
    (TensorRT builds and caches its engines then); None for none.
    """
    context = multiprocessing.get_context("spawn")  # no fork of a process with CUDA and ROS threads
    state = {key: value.detach().cpu() for key, value in model.state_dict().items()}
    receive, send = context.Pipe(duplex=False)
    child = context.Process(
        target=_export_child, name="riav-onnx-export", daemon=True,
        args=(model.config.to_dict(), state, str(path), spec, checkpoint_sha256,
              weights_hash or weights_sha256(model), build_providers, send))
    child.start()
    send.close()
    try:
        status, detail = receive.recv()
    except EOFError:
        status, detail = "error", "the export process ended without a result"
    finally:
        receive.close()
        child.join()
    if status != "ok":
        raise RuntimeError(f"{detail} (export process exit code {child.exitcode})")
    return Path(path)


def _export_child(config: dict[str, Any], state: dict[str, torch.Tensor], path: str, spec: ExportSpec,
                  checkpoint_sha256: str, weights_hash: str, build_providers: list[Any] | None, send: Any) -> None:
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # unwinds export_onnx, which removes its partial file
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the whole group: the parent decides
    try:
        from riav_core.model.config import ModelConfig
        from riav_core.model.riavmvs import RIAVMVS

        torch.set_num_threads(1)  # leave the cores to the inference that goes on meanwhile
        model = RIAVMVS(ModelConfig.from_dict(config))
        model.load_state_dict(state)
        export_onnx(model.eval(), path, spec, checkpoint_sha256=checkpoint_sha256, weights_hash=weights_hash)
        if build_providers:
            import onnxruntime

            onnxruntime.InferenceSession(path, providers=build_providers)
        send.send(("ok", ""))
    except Exception as err:
        send.send(("error", f"{type(err).__name__}: {clip_repr(str(err), 400)}"))
    finally:
        send.close()
