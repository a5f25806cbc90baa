"""Static int8 copies of exported graphs: onnxruntime's QDQ quantization of the convolutions, calibrated on
keyframes chosen and rendered deterministically (plus, optionally, keyframes of a real recording).

Why only convolutions: they are where int8 pays (F-Net/FPN, C-Net, the GRU's gates and encoders, the pose
encoder). The cost volume's dot products and corner reads (MatMul, GatherElements), the pyramid lookups, the
softmaxes, the depth regression and every other float operation stay fp32 because they are not Conv; among the
convolutions, those whose outputs are read as probabilities, upsampling masks, per-iteration depth updates or
poses (FLOAT_CONV_SCOPES) stay fp32 too: an 8-bit step in them moves the depth directly instead of through the
next layers.

Weights are quantised per output channel to 7 bits (signed; ``reduce_range``: a CPU without VNNI multiplies
u8 x s8 pairs into saturating int16 sums, which 7-bit weights never overflow), activations per tensor (unsigned,
MinMax over the calibration set). The calibration set is a function of its CalibrationSet and the graph's size
and view count, so the cache key (CalibrationSet.identity plus this module's source) fixes what an int8 file
holds.
"""
from __future__ import annotations

import hashlib
import json
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np

from riav_core.atomic_file import replace_file
from riav_core.text import clip_repr
from riav_core.export.graph import INPUT_NAMES

if TYPE_CHECKING:
    from riav_core.export.onnx_file import ExportSpec

__all__ = ["CalibrationSet", "FLOAT_CONV_SCOPES", "QUANTIZED_OP_TYPES", "calibration_feeds", "float_conv_nodes",
           "graph_feeds", "quantize_graph", "quantizer_sha256"]

#: The only operator type that is quantised.
QUANTIZED_OP_TYPES = ("Conv",)
#: Name prefixes (module scopes of the export) of convolutions kept fp32: upsampling masks, the probability
#: masks of the depth head, the GRU's flow head (the depth update of each iteration) and the pose decoder.
FLOAT_CONV_SCOPES = ("/mask/", "/prob_net", "/update_block/flow_head/", "/pose/")


@dataclass(frozen=True)
class CalibrationSet:
    """Which keyframes calibrate the activation ranges: synthetic training sequences (never the benchmark's
    seeds), and optionally the first keyframes of a real recording folder (riav_core.data.rgbd_folder or a
    DeepVideoMVS scene)."""

    synthetic_sequences: int = 4
    predictions_per_sequence: int = 2
    first_seed: int = 0
    num_frames: int = 120
    real_folder: str = ""
    real_frames: str = "0:500"  # frame numbers of real_folder the keyframes are drawn from (END excluded)
    real_predictions: int = 4

    def validate(self) -> None:
        if self.synthetic_sequences < 0 or self.predictions_per_sequence < 1 or self.real_predictions < 0:
            raise ValueError("calibration counts must be >= 0 (predictions per sequence >= 1)")
        if self.synthetic_sequences == 0 and not self.real_folder:
            raise ValueError("the calibration set is empty: give synthetic sequences or a real folder")
        if self.real_folder and not Path(self.real_folder).is_dir():
            raise ValueError(f"calibration folder {clip_repr(self.real_folder)} is not a directory")

    def identity(self) -> str:
        """sha256 of the fields, the synthetic renderer and keyframe selection sources, and (for a real folder)
        the names and sizes of its files: a changed recipe or folder never reuses an old int8 file."""
        from riav_core.evaluation.benchmark import renderer_fingerprint, selection_fingerprint

        digest = hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode())
        digest.update(f"{renderer_fingerprint()}:{selection_fingerprint()}".encode())
        if self.real_folder:
            for path in sorted(Path(self.real_folder).rglob("*")):
                if path.is_file():
                    digest.update(f"{path.relative_to(self.real_folder)}:{path.stat().st_size}".encode())
        return digest.hexdigest()


def quantizer_sha256() -> str:
    """The identity of the quantisation step: this module's source and the onnxruntime version."""
    import onnxruntime

    return hashlib.sha256(Path(__file__).read_bytes() + onnxruntime.__version__.encode()).hexdigest()


def graph_feeds(images: Any, intrinsics: Any, cam_to_world: Any,
                depth_range: tuple[float, float]) -> dict[str, np.ndarray]:
    """The graph's named inputs as contiguous float32 arrays."""
    arrays = (np.asarray(images, np.float32), np.asarray(intrinsics, np.float32),
              np.asarray(cam_to_world, np.float32), np.asarray(depth_range, np.float32))
    return dict(zip(INPUT_NAMES, (np.ascontiguousarray(a) for a in arrays)))


def calibration_feeds(calibration: CalibrationSet, spec: ExportSpec,
                      depth_range: tuple[float, float]) -> Iterator[dict[str, np.ndarray]]:
    """The graph inputs of the calibration keyframes at `spec`'s size and view count, in a fixed order."""
    from riav_core.data import synthetic
    from riav_core.evaluation.benchmark import select_predictions

    calibration.validate()
    for k in range(calibration.synthetic_sequences):
        seed = calibration.first_seed + k
        _, poses = synthetic.sequence_poses(seed, calibration.num_frames)
        chosen = select_predictions(poses.double().numpy(), spec.views - 1)
        step = max(1, len(chosen) // calibration.predictions_per_sequence)
        for reference, measurements in chosen[::step][:calibration.predictions_per_sequence]:
            frames = [reference, *measurements]
            seq = synthetic.make_sequence(seed, calibration.num_frames, spec.height, spec.width, frame_indices=frames)
            images = seq.images.clamp(0, 1)[None].numpy()
            intrinsics = seq.K.expand(len(frames), 3, 3)[None].numpy()
            yield graph_feeds(images, intrinsics, seq.cam_to_world_noisy[None].numpy(), depth_range)
    if calibration.real_folder and calibration.real_predictions:
        from riav_core.data.rgbd_folder import parse_frame_range
        from riav_core.evaluation.datasets_eval import DatasetEvalConfig, SceneBenchmark

        config = DatasetEvalConfig(height=spec.height, width=spec.width, n_measurement_frames=spec.views - 1,
                                   max_predictions=calibration.real_predictions,
                                   frames=parse_frame_range(calibration.real_frames))
        for sample in SceneBenchmark(calibration.real_folder, config):
            yield graph_feeds(sample.images.numpy(), sample.intrinsics.numpy(), sample.cam_to_world.numpy(),
                         depth_range)


def float_conv_nodes(proto: Any) -> list[str]:
    """Names of the Conv nodes kept fp32 (their scope is one of FLOAT_CONV_SCOPES)."""
    return [n.name for n in proto.graph.node
            if n.op_type == "Conv" and any(n.name.startswith(scope) for scope in FLOAT_CONV_SCOPES)]


class _Reader:
    """onnxruntime's CalibrationDataReader protocol over calibration_feeds."""

    def __init__(self, feeds: Iterator[dict[str, np.ndarray]]) -> None:
        self._feeds = feeds
        self.count = 0

    def get_next(self) -> dict[str, np.ndarray] | None:
        feed = next(self._feeds, None)
        self.count += feed is not None
        return feed


def quantize_graph(source: str | Path, destination: str | Path, calibration: CalibrationSet = CalibrationSet()) -> Path:
    """Write the int8 copy of the fp32 graph `source` to `destination` (riav_core.atomic_file: whole or absent).

    The activation ranges come from `calibration` at the graph's own size and view count (read from its
    metadata), in the depth range the weights were trained for. Returns `destination`.
    """
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    from riav_core.export.onnx_file import META_PREFIX, ExportSpec, read_metadata

    source, destination = Path(source), Path(destination)
    meta = read_metadata(source)
    spec = ExportSpec(int(meta["gru_iters"]), int(meta["width"]), int(meta["height"]), int(meta["views"]),
                      int(meta["opset"]))
    near, far = (float(v) for v in meta["trained_depth_range"].split(","))
    proto = onnx.load(str(source))
    excluded = float_conv_nodes(proto)
    reader = _Reader(calibration_feeds(calibration, spec, (near, far)))
    destination.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".riav-quantize-", dir=destination.parent) as work:
        raw = Path(work) / "int8.onnx"
        quantize_static(
            str(source), str(raw), reader, quant_format=QuantFormat.QDQ,
            op_types_to_quantize=list(QUANTIZED_OP_TYPES), nodes_to_exclude=excluded, per_channel=True,
            reduce_range=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax, calibration_providers=["CPUExecutionProvider"])
        quantized = onnx.load(str(raw))
    props = {p.key: p.value for p in proto.metadata_props}
    props.update({META_PREFIX + "precision": "int8", META_PREFIX + "calibration": calibration.identity(),
                  META_PREFIX + "calibration_samples": str(reader.count),
                  META_PREFIX + "float_convs": str(len(excluded))})
    del quantized.metadata_props[:]
    onnx.helper.set_model_props(quantized, props)
    replace_file(destination, lambda handle: handle.write(quantized.SerializeToString()))
    return destination
