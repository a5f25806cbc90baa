"""precision int8: the statically quantised ONNX graph (riav_core.export.quantize) behind the onnxruntime backend.

The graph tests use the random-weight base checkpoint of conftest.py at 96x64 with one GRU iteration and a
one-sequence calibration set, so an export plus a quantisation takes seconds; the replay test runs the packaged
full-variant weights at 96x64 with two iterations and the node's default calibration: their depth there is still
real (mean relative error about 0.2 against the demo bag's ground truth), and the quantisation of the full graph,
not the image size, is most of that test's time.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from riav_core.export.cache import OnnxCache, entry_fields
from riav_core.export.cli import main as export_main
from riav_core.export.onnx_file import ExportSpec, read_metadata
from riav_core.export.quantize import FLOAT_CONV_SCOPES, CalibrationSet
from riav_core.export.runtime import OnnxRuntimeModel
from riav_core.model.precision import PrecisionUnsupported
from riav_ros.pipeline.params import NodeParams, ParamError

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

pytestmark = pytest.mark.usefixtures("single_torch_thread")

SMALL_CALIBRATION = CalibrationSet(synthetic_sequences=1, predictions_per_sequence=2, num_frames=60)
#: Operators that must never read a quantised tensor of their own making (they stay fp32 end to end).
FLOAT_OPS = ("Softmax", "GridSample", "GatherElements", "ReduceLogSumExp")


def _inputs(views: int = 2, width: int = 96, height: int = 64):
    g = torch.Generator().manual_seed(4)
    images = torch.rand(1, views, 3, height, width, generator=g)
    K = torch.tensor([[80.0, 0.0, width / 2], [0.0, 80.0, height / 2], [0.0, 0.0, 1.0]]).repeat(1, views, 1, 1)
    cam_to_world = torch.eye(4).repeat(1, views, 1, 1)
    cam_to_world[0, :, 0, 3] = 0.1 * torch.arange(views)
    return images, K, cam_to_world


@pytest.fixture(scope="module")
def int8_file(tiny_checkpoint, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("int8") / "tiny_int8.onnx"
    code = export_main([str(tiny_checkpoint), "-o", str(out), "--iters", "1", "--size", "96x64", "--views", "2",
                        "--precision", "int8", "--calibration-sequences", "1"])
    assert code == 0
    return out


def test_the_int8_graph_quantises_convolutions_and_keeps_the_float_parts(int8_file):
    proto = onnx.load(str(int8_file))
    producer = {out: node for node in proto.graph.node for out in node.output}
    initializers = {t.name for t in proto.graph.initializer}
    convs = [n for n in proto.graph.node if n.op_type == "Conv"]
    kept = [n for n in convs if n.name.startswith(FLOAT_CONV_SCOPES)]
    quantised = [n for n in convs if n not in kept]
    assert kept and quantised
    for node in quantised:  # activation and weight both arrive through DequantizeLinear, the output leaves via Q
        assert [producer[name].op_type for name in node.input[:2]] == ["DequantizeLinear"] * 2, node.name
        assert any(n.op_type == "QuantizeLinear" and node.output[0] in n.input for n in proto.graph.node)
    for node in kept:  # fp32 weights, and no QuantizeLinear on what they compute
        assert node.input[1] in initializers, node.name
        assert not any(n.op_type == "QuantizeLinear" and node.output[0] in n.input for n in proto.graph.node)
    float_outputs = {out for n in proto.graph.node if n.op_type in FLOAT_OPS for out in n.output}
    assert float_outputs
    assert not any(n.op_type == "QuantizeLinear" and set(n.input) & float_outputs for n in proto.graph.node)
    meta = read_metadata(int8_file)
    assert meta["precision"] == "int8" and meta["float_convs"] == str(len(kept))
    assert meta["calibration"] == CalibrationSet(synthetic_sequences=1).identity()
    assert meta["calibration_samples"] == "2" and meta["gru_iters"] == "1" and meta["variant"] == "base"


def test_int8_depth_stays_close_to_fp32(tmp_path, tiny_model, tiny_fp32_graph):
    shutil.copytree(tiny_fp32_graph, tmp_path, dirs_exist_ok=True)  # the fp32 graph, exported by the cache
    runtime = OnnxRuntimeModel(tiny_model, cache_dir=tmp_path, providers=["CPUExecutionProvider"],
                               calibration=SMALL_CALIBRATION)
    images, K, cam_to_world = _inputs()
    fp32 = runtime(images, K, cam_to_world, iters=1, depth_range=(0.25, 20.0))["depth"]
    int8 = runtime(images, K, cam_to_world, iters=1, depth_range=(0.25, 20.0), precision="int8")["depth"]
    relative = ((int8 - fp32).abs() / fp32).flatten()
    print(f"tiny 96x64 T=1: int8 vs fp32 relative depth difference mean {relative.mean():.4f}, "
          f"95th percentile {relative.quantile(0.95):.4f}")
    assert not torch.equal(int8, fp32)  # the int8 graph did run
    assert relative.mean() <= 0.002 and relative.quantile(0.95) <= 0.005  # measured: 1e-4 and 1e-4
    # Both graphs sit in the cache: the int8 one quantised from the fp32 export, named by its calibration.
    names = sorted(p.name for p in tmp_path.glob("*.onnx"))
    stem = min(names, key=len)[:-len(".onnx")]
    assert sorted(names) == sorted([f"{stem}.onnx", f"{stem}-int8-{SMALL_CALIBRATION.identity()[:8]}.onnx"])
    record = json.loads((tmp_path / f"{stem}-int8-{SMALL_CALIBRATION.identity()[:8]}.json").read_text())
    assert record["precision"] == "int8" and record["calibration"] == SMALL_CALIBRATION.identity()
    with pytest.raises(ValueError, match="fp32 or int8 graphs, not 'bf16'"):
        runtime(images, K, cam_to_world, iters=1, precision="bf16")


def test_the_cache_key_covers_precision_and_calibration(tmp_path):
    cache = OnnxCache(tmp_path)
    spec = ExportSpec(2, 96, 64, 2)
    fp32 = cache.entry("base", "w" * 64, spec)
    int8 = cache.entry("base", "w" * 64, ExportSpec(2, 96, 64, 2, precision="int8"))
    other = cache.entry("base", "w" * 64, ExportSpec(2, 96, 64, 2, precision="int8", calibration=SMALL_CALIBRATION))
    assert len({fp32.key, int8.key, other.key}) == 3
    assert len({fp32.onnx.name, int8.onnx.name, other.onnx.name}) == 3
    assert int8.onnx.name == fp32.onnx.name.replace(".onnx", f"-int8-{CalibrationSet().identity()[:8]}.onnx")
    assert "precision" not in entry_fields("base", "w" * 64, spec)  # fp32 records keep their fields
    assert int8.fields["model_key"] == fp32.fields["model_key"]
    with pytest.raises(ValueError, match="int8 graph, not an fp32"):
        ExportSpec(2, 96, 64, 2, calibration=SMALL_CALIBRATION).validate()
    with pytest.raises(ValueError, match="precision must be one of fp32, int8"):
        ExportSpec(2, 96, 64, 2, precision="int4").validate()


def test_precision_int8_needs_backend_onnxruntime_on_the_cpu(tiny_model):
    assert NodeParams.from_dict({"precision": "int8", "backend": "onnxruntime"}).precision == "int8"
    with pytest.raises(ParamError, match="precision int8 needs backend onnxruntime"):
        NodeParams.from_dict({"precision": "int8"})
    with pytest.raises(ParamError, match="precision int8 runs on the CPU"):
        NodeParams.from_dict({"precision": "int8", "backend": "onnxruntime", "device": "cuda"})
    with pytest.raises(ParamError, match="precision 'fp16' needs backend torch"):
        NodeParams.from_dict({"precision": "fp16", "backend": "onnxruntime"})
    # At runtime: onnxruntime switches between its two graphs, torch refuses int8 and keeps running.
    running = NodeParams.from_dict({"backend": "onnxruntime"})
    assert running.with_changes({"precision": "int8"}).with_changes({"precision": "fp32"}).precision == "fp32"
    with pytest.raises(ParamError, match="needs backend onnxruntime"):
        NodeParams().with_changes({"precision": "int8"})
    images, K, cam_to_world = _inputs()
    with pytest.raises(PrecisionUnsupported, match="int8 is the statically quantised ONNX graph"):
        tiny_model(images, K, cam_to_world, iters=1, precision="int8")


def test_the_cli_refuses_a_missing_calibration_folder(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "x.onnx"
    code = export_main([str(tiny_checkpoint), "-o", str(out), "--iters", "1", "--size", "96x64", "--views", "2",
                        "--precision", "int8", "--calibration-folder", str(tmp_path / "absent")])
    assert code == 2 and "is not a directory" in capsys.readouterr().err and not out.exists()


@pytest.mark.slow
def test_replay_with_precision_int8_gives_the_fp32_depths_within_tolerance(tmp_path, monkeypatch):
    """The packaged full-variant weights through riav-replay: onnxruntime int8 against torch fp32."""
    from riav_ros.messages import conversions as cv
    from riav_ros.bag import BagReader
    from riav_ros.tools.demo import DEMO_TOPICS, make_demo_bag
    from riav_ros.tools.replay import make_params, replay

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    bag = make_demo_bag(tmp_path / "in.mcap", frames=6, width=96, height=64, fps=3.0).path
    small = {"inference_width": 96, "inference_height": 64, "gru_iters": 2, "n_measurement_frames": 1}
    depths = {}
    for name, extra in (("fp32", {}), ("int8", {"backend": "onnxruntime", "precision": "int8",
                                                "onnx_providers": "CPUExecutionProvider"})):
        out = tmp_path / f"{name}.mcap"
        summary = replay(bag, out, topics=DEMO_TOPICS, params=make_params(overrides={**small, **extra}))
        assert summary.drops == {}
        with BagReader(out) as reader:
            depths[name] = np.stack([cv.image_to_numpy(m.msg) for m in reader.messages(["/depth/image"])])
    fp32, int8 = depths["fp32"], depths["int8"]
    assert len(fp32) == len(int8) >= 2
    valid = np.isfinite(fp32) & np.isfinite(int8)
    assert valid.mean() > 0.99
    relative = np.abs(int8 - fp32)[valid] / fp32[valid]
    print(f"replay 96x64 T=2, {len(fp32)} depths: int8 vs fp32 relative difference mean {relative.mean():.4f}, "
          f"median {np.median(relative):.4f}, 95th percentile {np.quantile(relative, 0.95):.4f}")
    # measured (onnxruntime 1.32, default calibration): mean 0.026, median 0.011, 95th percentile 0.097; a few
    # pixels near depth edges flip to a neighbouring plane, the bulk moves by about 1 %
    assert relative.mean() <= 0.05 and np.median(relative) <= 0.02
    names = [p.name for p in (tmp_path / "cache" / "riav_ros" / "onnx").glob("*.onnx")]
    assert any("-int8-" in n for n in names)
