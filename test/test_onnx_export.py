"""riav-export-onnx and the onnxruntime drop-in: the file, its metadata, and depth parity with the torch model.

Parity criterion (depth_parity.py, as for the model parity): onnxruntime's CPU provider against our torch model,
|Δdepth| ≤ 1e-4 m at every pixel whose fine index θ↑ (torch's) is not within 1e-3 of an integer.
"""
from __future__ import annotations

import hashlib
import importlib.metadata
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from depth_parity import DEPTH_TOL_M, near_integer, off_boundary_error

from riav_core import build_model, load_model
from riav_core.export import OnnxRuntimeMissing, OnnxRuntimeModel, read_metadata, select_providers
from riav_core.export.cli import main as export_main
from riav_core.export.onnx_file import remove_stale_partials
from riav_core.export.runtime import import_onnxruntime
from riav_core.geometry import pose_from_axis_angle

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def _torch_reference(model, images, intrinsics, cam_to_world, iters, depth_range):
    """Torch depth, confidence and the bin-boundary mask from torch's own final fine index."""
    with torch.no_grad():
        out = model(images, intrinsics, cam_to_world, iters=iters, depth_range=depth_range, keep_debug=True)
    return out, near_integer(out["index_up_iters"][-1])


@pytest.fixture(scope="module", params=["base", "full"])
def fixture_export(request, golden_dir, tmp_path_factory):
    variant = request.param
    checkpoint = golden_dir / f"riavmvs_{variant}_dev.pth.tar"
    fixture = torch.load(golden_dir / f"parity_{variant}_dev.pt", map_location="cpu", weights_only=True)
    out = tmp_path_factory.mktemp("onnx") / f"{variant}.onnx"
    width, height = fixture["images"].shape[-1], fixture["images"].shape[-2]
    code = export_main([str(checkpoint), "-o", str(out), "--gru-iters", str(fixture["iters"]),
                        "--size", f"{width}x{height}", "--views", str(fixture["images"].shape[1])])
    assert code == 0
    return variant, checkpoint, fixture, out


@pytest.mark.slow
def test_exported_file_passes_the_checker_and_records_its_origin(fixture_export):
    variant, checkpoint, fixture, path = fixture_export
    onnx.checker.check_model(onnx.load(str(path)))
    meta = read_metadata(path)
    assert meta["checkpoint_sha256"] == hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    assert (meta["variant"], meta["gru_iters"], meta["width"], meta["height"], meta["views"], meta["opset"]) == (
        variant, "6", "160", "128", "3", "17")
    assert meta["version"] == importlib.metadata.version("riav_ros")
    runner = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [(i.name, i.shape) for i in runner.get_inputs()] == [
        ("images", [1, 3, 3, 128, 160]), ("intrinsics", [1, 3, 3, 3]), ("cam_to_world", [1, 3, 4, 4]),
        ("depth_range", [2])]
    outputs = [(o.name, o.shape) for o in runner.get_outputs()]
    expected = [("depth", [1, 1, 128, 160])] + ([("confidence", [1, 1, 128, 160])] if variant == "full" else [])
    assert outputs == expected


@pytest.mark.slow
def test_onnxruntime_matches_torch_on_the_dev_fixture(fixture_export):
    variant, checkpoint, fixture, path = fixture_export
    inputs = (fixture["images"], fixture["intrinsics"], fixture["cam_to_world"])
    depth_range = (fixture["depth_min"], fixture["depth_max"])
    runner = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {"images": inputs[0].numpy(), "intrinsics": inputs[1].numpy(), "cam_to_world": inputs[2].numpy(),
             "depth_range": np.array(depth_range, np.float32)}
    results = dict(zip([o.name for o in runner.get_outputs()], runner.run(None, feeds)))
    reference, boundary = _torch_reference(load_model(checkpoint), *inputs, fixture["iters"], depth_range)
    depth = torch.from_numpy(results["depth"])
    err = off_boundary_error(depth, reference["depth"], boundary)
    print(f"{variant}: onnxruntime vs torch {err:.2e} m off {int(boundary.sum())} bin-boundary pixels")
    assert err <= DEPTH_TOL_M
    assert boundary.sum().item() < 0.01 * boundary.numel()
    # Also within the authors' tolerance of the authors' output.
    assert off_boundary_error(depth, fixture["depth"], fixture["intermediates"]["index_up_near_integer"]) <= DEPTH_TOL_M
    if variant == "full":
        conf = torch.from_numpy(results["confidence"])
        assert off_boundary_error(conf, reference["confidence"], boundary) <= 1e-5


@pytest.mark.slow
def test_onnxruntime_matches_torch_with_random_weights_at_another_size(tmp_path):
    torch.manual_seed(3)
    model = build_model("full")
    g = torch.Generator().manual_seed(1)
    height, width = 96, 128
    images = torch.rand(1, 2, 3, height, width, generator=g)
    K = torch.tensor([[110.0, 0.0, 63.5], [0.0, 110.0, 47.5], [0.0, 0.0, 1.0]]).repeat(1, 2, 1, 1)
    cam_to_world = pose_from_axis_angle(torch.tensor([[[0.0, 0.0, 0.0], [0.01, -0.03, 0.02]]]),
                                        torch.tensor([[[0.3, -0.1, 1.0], [0.45, -0.1, 1.02]]]))
    runtime = OnnxRuntimeModel(model, cache_dir=tmp_path, providers=["CPUExecutionProvider"])
    out = runtime(images, K, cam_to_world, iters=1, depth_range=(0.5, 8.0))  # the fixture tests cover T > 1
    reference, boundary = _torch_reference(model, images, K, cam_to_world, 1, (0.5, 8.0))
    err = off_boundary_error(out["depth"], reference["depth"], boundary)
    print(f"random full 128x96: onnxruntime vs torch {err:.2e} m off {int(boundary.sum())} bin-boundary pixels")
    assert err <= DEPTH_TOL_M
    assert off_boundary_error(out["confidence"], reference["confidence"], boundary) <= 1e-5
    assert boundary.sum().item() < 0.01 * boundary.numel()


def test_inference_graphs_are_cached_per_iteration_count_and_exported_once(tmp_path, tiny_model):
    runtime = OnnxRuntimeModel(tiny_model, cache_dir=tmp_path, providers=["CPUExecutionProvider"])
    images = torch.rand(1, 2, 3, 64, 96, generator=torch.Generator().manual_seed(0))
    K = torch.tensor([[80.0, 0.0, 48.0], [0.0, 80.0, 32.0], [0.0, 0.0, 1.0]]).repeat(1, 2, 1, 1)
    cam_to_world = torch.eye(4).repeat(1, 2, 1, 1)
    cam_to_world[0, 1, 0, 3] = 0.1
    first = runtime(images, K, cam_to_world, iters=2, depth_range=(0.25, 20.0))
    files = sorted(p.name for p in tmp_path.glob("*.onnx"))
    assert len(files) == 1 and "-T2-96x64-N2-" in files[0] and files[0].startswith("base-")
    # The cost volume is exported as dot products read at the corners: the base graph has no GridSample at all.
    ops = {node.op_type for node in onnx.load(str(tmp_path / files[0])).graph.node}
    assert {"MatMul", "GatherElements"} <= ops and "GridSample" not in ops
    assert tiny_model.depth.correlation_form == "auto"          # the torch model keeps its own choice
    stamp = (tmp_path / files[0]).stat().st_mtime_ns
    runtime(images, K, cam_to_world, iters=3, depth_range=(0.25, 20.0))
    assert sorted(p.name for p in tmp_path.glob("*.onnx")) == sorted(files + [files[0].replace("-T2-", "-T3-")])
    # A new runtime (another process, say) reuses the file instead of exporting again.
    again = OnnxRuntimeModel(tiny_model, cache_dir=tmp_path, providers=["CPUExecutionProvider"])
    second = again(images, K, cam_to_world, iters=2, depth_range=(0.25, 20.0))
    assert (tmp_path / files[0]).stat().st_mtime_ns == stamp
    assert torch.equal(first["depth"], second["depth"])
    assert not list(tmp_path.glob(".*partial"))
    with pytest.raises(ValueError, match="NaN"):
        runtime(images * float("nan"), K, cam_to_world, iters=2, depth_range=(0.25, 20.0))


def test_cli_refuses_an_existing_output_and_bad_arguments(tmp_path, tiny_checkpoint, capsys):
    existing = tmp_path / "mine.onnx"
    existing.write_bytes(b"not ours")
    args = [str(tiny_checkpoint), "-o", str(existing), "--gru-iters", "2", "--size", "96x64", "--views", "2"]
    assert export_main(args) == 2
    assert existing.read_bytes() == b"not ours"
    assert "--overwrite" in capsys.readouterr().err
    assert export_main([str(tiny_checkpoint), "-o", str(tmp_path / "a.onnx"), "--gru-iters", "2", "--size", "100x64",
                        "--views", "2"]) == 2
    assert "multiples of 32" in capsys.readouterr().err
    assert export_main([str(tmp_path / "missing.pt"), "-o", str(tmp_path / "b.onnx"), "--gru-iters", "2",
                        "--size", "96x64", "--views", "2"]) == 1
    assert "not found" in capsys.readouterr().err
    assert not (tmp_path / "a.onnx").exists() and not (tmp_path / "b.onnx").exists()


def test_provider_order_filtering_and_no_silent_cpu_for_cuda():
    everything = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    cpu_build = ["CPUExecutionProvider"]
    assert select_providers(everything, everything, "cuda") == everything
    assert select_providers(everything, everything, "cpu") == ["CPUExecutionProvider"]
    assert select_providers(["CUDAExecutionProvider", "CPUExecutionProvider"], everything, "cuda:1") == [
        "CUDAExecutionProvider", "CPUExecutionProvider"]
    assert select_providers(everything, cpu_build, "cpu") == ["CPUExecutionProvider"]
    with pytest.raises(ValueError, match="onnxruntime-gpu"):
        select_providers(everything, cpu_build, "cuda")
    with pytest.raises(ValueError, match="none of the requested"):
        select_providers(["CUDAExecutionProvider"], everything, "cpu")


def test_missing_onnxruntime_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # makes `import onnxruntime` fail
    with pytest.raises(OnnxRuntimeMissing, match=r"pip install 'riav_ros\[onnx\]'"):
        import_onnxruntime()


def test_an_export_removes_what_killed_exports_left_and_nothing_else(tmp_path):
    """kill -9 during an export leaves its .partial file; the next export of that path deletes it, but never a
    live process's file, a link, or a file of another name."""
    finished = subprocess.Popen(["true"])
    finished.wait()
    dead = finished.pid
    target = tmp_path / "graph.onnx"
    target.write_bytes(b"finished graph")
    stale = [tmp_path / f".graph.onnx.{dead}-0a1b2c3d.partial", tmp_path / f".graph.onnx.{dead}-0a1b2c3d.fp32.partial"]
    live = tmp_path / f".graph.onnx.{os.getpid()}-0a1b2c3d.partial"
    other = tmp_path / f".other.onnx.{dead}-0a1b2c3d.partial"
    outside = tmp_path / "outside.bin"
    link = tmp_path / f".graph.onnx.{dead}-99999999.partial"
    for path in (*stale, live, other, outside):
        path.write_bytes(b"x")
    link.symlink_to(outside)

    assert sorted(remove_stale_partials(target)) == sorted(stale)
    assert not any(p.exists() for p in stale)
    assert live.exists() and other.exists() and link.is_symlink() and outside.read_bytes() == b"x"
    assert target.read_bytes() == b"finished graph"
