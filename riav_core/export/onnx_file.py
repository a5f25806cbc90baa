"""Writing a model as an ONNX file (one file per GRU iteration count, image size and view count) and reading
back what it records.

The exporter is torch.onnx's TorchScript-based one (``dynamo=False``): it traces the unrolled graph in seconds
where the torch.export-based one takes minutes for the same model, and both give the same operators here. The
file is written next to its destination and renamed into place, so a reader never sees half a file.
"""
from __future__ import annotations

import hashlib
import importlib
import json
import os
import secrets
import warnings
from dataclasses import dataclass, replace
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import torch

from riav_core.model.riavmvs import SIZE_MULTIPLE, RIAVMVS
from riav_core.export.graph import INPUT_NAMES, FixedIterationForward, output_names

#: GridSample (the pose net's input warp) needs opset 16; TensorRT 8.6 (JetPack 6) parses up to 17, newer
#: TensorRT releases more.
DEFAULT_OPSET = 17
OPSETS = range(16, 21)
#: fp32: the traced graph; int8: its statically quantised copy (riav_core.export.quantize).
GRAPH_PRECISIONS = ("fp32", "int8")
META_PREFIX = "riav."


@dataclass(frozen=True)
class ExportSpec:
    """What one ONNX file is fixed to: GRU iterations, input size in pixels, number of views, ONNX opset, and
    its precision (int8: with the calibration set its activation ranges come from; None = CalibrationSet())."""

    iters: int
    width: int
    height: int
    views: int
    opset: int = DEFAULT_OPSET
    precision: str = "fp32"
    calibration: Any = None  # a riav_core.export.quantize.CalibrationSet, for int8 only

    def validate(self) -> None:
        if self.iters < 1:
            raise ValueError(f"iters must be >= 1, got {self.iters}")
        if self.width <= 0 or self.height <= 0 or self.width % SIZE_MULTIPLE or self.height % SIZE_MULTIPLE:
            raise ValueError(f"size must be positive multiples of {SIZE_MULTIPLE}, got {self.width}x{self.height}")
        if self.views < 2:
            raise ValueError(f"views must be >= 2 (a reference and a source), got {self.views}")
        if self.opset not in OPSETS:
            raise ValueError(f"opset must be in {OPSETS.start}..{OPSETS.stop - 1}, got {self.opset}")
        if self.precision not in GRAPH_PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(GRAPH_PRECISIONS)}, got {self.precision!r:.40}")
        if self.precision == "fp32" and self.calibration is not None:
            raise ValueError("a calibration set belongs to an int8 graph, not an fp32 one")
        if self.calibration is not None:
            self.calibration.validate()

    @property
    def float_spec(self) -> "ExportSpec":
        """The fp32 graph this one is (or would be) quantised from."""
        return replace(self, precision="fp32", calibration=None)


def project_version() -> str:
    try:
        return importlib_metadata.version("riav_ros")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def weights_sha256(model: RIAVMVS) -> str:
    """A hash of the configuration and every state-dict tensor: the same weights give the same hash whichever
    file (official, project format, float16 or not) they were loaded from."""
    digest = hashlib.sha256(json.dumps(model.config.to_dict(), sort_keys=True).encode())
    for key, value in sorted(model.state_dict().items()):
        value = value.detach().cpu().contiguous()
        digest.update(f"{key}:{value.dtype}:{tuple(value.shape)}".encode())
        digest.update(value.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def example_inputs(spec: ExportSpec, device: torch.device | str = "cpu") -> tuple[torch.Tensor, ...]:
    """Plausible inputs for tracing, on the model's device (nothing in the graph depends on their values)."""
    n, h, w = spec.views, spec.height, spec.width
    images = torch.full((1, n, 3, h, w), 0.5)
    K = torch.tensor([[float(w), 0.0, w / 2], [0.0, float(w), h / 2], [0.0, 0.0, 1.0]])
    cam_to_world = torch.eye(4).repeat(1, n, 1, 1)
    cam_to_world[0, :, 0, 3] = 0.1 * torch.arange(n)
    tensors = images, K.repeat(1, n, 1, 1), cam_to_world, torch.tensor([0.25, 20.0])
    return tuple(t.to(device) for t in tensors)


def export_onnx(model: RIAVMVS, path: str | Path, spec: ExportSpec, checkpoint_sha256: str = "",
                weights_hash: str | None = None) -> Path:
    """Write `model` at `spec` to `path` (checked with onnx.checker, metadata attached); returns the path.

    `checkpoint_sha256` is the hash of the file the weights came from (empty for an in-memory model);
    `weights_hash` is weights_sha256(model), computed when not given. An int8 spec exports the fp32 graph
    beside `path` under a temporary name, quantises it into `path` (calibration included) and removes it.
    """
    import onnx

    spec.validate()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(path)
    if spec.precision == "int8":
        source = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.fp32.partial")
        try:
            export_onnx(model, source, spec.float_spec, checkpoint_sha256, weights_hash)
            quantize = _quantizer()
            return quantize.quantize_graph(source, path, spec.calibration or quantize.CalibrationSet())
        finally:
            source.unlink(missing_ok=True)
    was_training = model.training
    graph = FixedIterationForward(model.eval(), spec.iters).eval()
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.partial")
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # The legacy exporter announces its deprecation and the tracer notes the (intended) unrolling.
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.filterwarnings("ignore", message="Constant folding - Only steps=1")
            device = next(model.parameters()).device
            torch.onnx.export(graph, example_inputs(spec, device), str(tmp), dynamo=False, opset_version=spec.opset,
                              input_names=list(INPUT_NAMES), output_names=list(output_names(model)),
                              do_constant_folding=True)
        proto = onnx.load(str(tmp))
        onnx.checker.check_model(proto)
        values = {"checkpoint_sha256": checkpoint_sha256, "weights_sha256": weights_hash or weights_sha256(model),
                  "variant": model.variant, "gru_iters": spec.iters, "width": spec.width, "height": spec.height,
                  "views": spec.views, "opset": spec.opset, "version": project_version(),
                  "trained_depth_range": ",".join(map(str, model.config.trained_depth_range)),
                  "exporter": f"torch {torch.__version__} (TorchScript-based torch.onnx.export)"}
        onnx.helper.set_model_props(proto, {META_PREFIX + k: str(v) for k, v in values.items()})
        onnx.save(proto, str(tmp))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
        model.train(was_training)
    return path


def remove_stale_partials(path: Path) -> list[Path]:
    """Delete the temporary files an export of `path` left when its process was killed (kill -9, power loss).

    Only files named as export_onnx names them (``.NAME.PID-HEX[.fp32].partial`` beside `path`) whose process
    no longer exists; a live process's file, a symbolic link and any other name are left alone.
    """
    removed = []
    for candidate in path.parent.glob(f".{path.name}.*.partial"):
        pid_text = candidate.name[len(path.name) + 2:].split("-", 1)[0]
        if not pid_text.isdigit() or candidate.is_symlink() or not candidate.is_file() or _alive(int(pid_text)):
            continue
        candidate.unlink(missing_ok=True)
        removed.append(candidate)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True  # another user's process, or a number no process has: not provably gone, so kept
    return True


def _quantizer() -> Any:
    """riav_core.export.quantize, imported by name: the quantiser is no part of the traced graph, so it must not
    enter the fp32 graph's code identity (riav_core.export.cache follows import statements from this module);
    int8 cache keys name it and its calibration set separately."""
    return importlib.import_module(f"{__package__}.quantize")


def read_metadata(path: str | Path) -> dict[str, str]:
    """The `riav.*` metadata of an ONNX file, without the prefix (weights are not loaded)."""
    import onnx

    proto = onnx.load(str(path), load_external_data=False)
    return {p.key[len(META_PREFIX):]: p.value for p in proto.metadata_props if p.key.startswith(META_PREFIX)}
