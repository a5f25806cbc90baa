"""The ONNX cache: keyed on the graph's code and weights, verified on load, bounded, TensorRT engines per entry,
and the live path that never waits for an export while a graph is ready.

Real exports of the tiny model take seconds each: the corruption and the background tests start from a copy of
the one-iteration graph that conftest.py's tiny_fp32_graph exports once for all tests, and export once each; the
key, record and eviction tests write entries with the cache's own writer on fake bytes.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from depth_parity import DEPTH_TOL_M, near_integer, off_boundary_error

import riav_core.export.cache as cache_module
from riav_core.export import CacheError, CacheLimits, ExportSpec, OnnxCache, OnnxRuntimeModel, weights_sha256
from riav_core.export.cache import graph_source_files, sources_sha256
from riav_core.export.child_export import export_in_child
from riav_ros.pipeline.backend import prediction_details

ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")
pytestmark = pytest.mark.usefixtures("single_torch_thread")

DEPTH_RANGE = (0.25, 20.0)
WEIGHTS = "ab" * 32  # a weights hash for entries that are never loaded


def _inputs(views: int = 2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    images = torch.rand(1, views, 3, 64, 96, generator=torch.Generator().manual_seed(0))
    K = torch.tensor([[80.0, 0.0, 48.0], [0.0, 80.0, 32.0], [0.0, 0.0, 1.0]]).repeat(1, views, 1, 1)
    cam_to_world = torch.eye(4).repeat(1, views, 1, 1)
    cam_to_world[0, :, 0, 3] = 0.1 * torch.arange(views)
    return images, K, cam_to_world


def _torch_depth_error(model, out: dict, iters: int, views: int = 2) -> float:
    """|onnxruntime - torch| depth off the bin-boundary pixels (the parity criterion of test_onnx_export)."""
    with torch.no_grad():
        reference = model(*_inputs(views), iters=iters, depth_range=DEPTH_RANGE, keep_debug=True)
    boundary = near_integer(reference["index_up_iters"][-1])
    return off_boundary_error(out["depth"], reference["depth"], boundary)


def _fake_entry(cache: OnnxCache, iters: int, size: int = 1000):
    """An entry with `size` bytes of graph and its record, written by the cache's own writer."""
    entry = cache.entry("base", WEIGHTS, ExportSpec(iters, 96, 64, 2))
    entry.onnx.parent.mkdir(parents=True, exist_ok=True)
    entry.onnx.write_bytes(bytes([iters % 256]) * size)
    cache.record(entry)
    return entry


@pytest.fixture
def clock(monkeypatch):
    """time.time() as the cache reads it, a counter: use order without waiting."""
    now = [1000.0]

    def tick() -> float:
        now[0] += 1.0
        return now[0]

    monkeypatch.setattr(cache_module.time, "time", tick)
    return now


def test_the_key_covers_the_graph_source_and_a_changed_source_gives_another_key(tmp_path, monkeypatch):
    files = graph_source_files()
    names = {f"{p.parent.name}/{p.name}" for p in files}
    for needed in ("model/riavmvs.py", "model/depth_net.py", "model/update_block.py", "model/depth_head.py",
                   "model/feature_net.py", "model/attention.py", "model/cost_volume.py", "model/context_net.py",
                   "model/pose_net.py", "riav_core/geometry.py", "model/config.py", "export/graph.py",
                   "export/onnx_file.py"):
        assert needed in names
    assert "riav_core/keyframes.py" not in names and "model/checkpoint.py" not in names

    copies = []
    for path in files:
        copy = tmp_path / path.parent.name / path.name
        copy.parent.mkdir(exist_ok=True)
        shutil.copyfile(path, copy)
        copies.append(copy)
    original = sources_sha256(files)
    assert sources_sha256(copies) == original
    edited = tmp_path / "model" / "update_block.py"
    edited.write_bytes(edited.read_bytes().replace(b"def ", b"def  ", 1))  # one byte more
    assert sources_sha256(copies) != original

    cache = OnnxCache(tmp_path / "cache")
    spec = ExportSpec(2, 96, 64, 2)
    before = cache.entry("base", WEIGHTS, spec)
    monkeypatch.setattr(cache_module, "model_code_sha256", lambda: "0" * 64)
    after = cache.entry("base", WEIGHTS, spec)
    assert after.key != before.key and after.onnx.name != before.onnx.name
    assert before.onnx.name.startswith("base-") and "-T2-96x64-N2-opset17" in before.onnx.name
    assert cache.entry("base", "cd" * 32, spec).onnx.name != before.onnx.name  # the weights count too


def test_a_corrupted_cached_graph_is_detected_and_exported_again(tmp_path, tiny_model, tiny_fp32_graph):
    shutil.copytree(tiny_fp32_graph, tmp_path, dirs_exist_ok=True)  # the T=1 graph, exported by the cache
    images, K, cam_to_world = _inputs()
    OnnxRuntimeModel(tiny_model, cache_dir=tmp_path, providers=["CPUExecutionProvider"])(
        images, K, cam_to_world, iters=1, depth_range=DEPTH_RANGE)
    (path,) = tmp_path.glob("*.onnx")
    record = json.loads(path.with_suffix(".json").read_text())
    assert record["onnx_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert record["weights_sha256"] == weights_sha256(tiny_model) and record["iters"] == 1

    data = np.fromfile(path, dtype=np.uint8)
    data[len(data) // 4: 3 * len(data) // 4] ^= 0xFF  # half the weights flipped, the size kept
    data.tofile(path)
    with pytest.raises(Exception):  # the corrupted graph gives other depths (or does not even load)
        runner = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        feeds = {"images": images.numpy(), "intrinsics": K.numpy(), "cam_to_world": cam_to_world.numpy(),
                 "depth_range": torch.tensor(DEPTH_RANGE).numpy()}
        corrupted = {"depth": torch.from_numpy(runner.run(["depth"], feeds)[0])}
        assert _torch_depth_error(tiny_model, corrupted, iters=1) <= DEPTH_TOL_M  # raises: the depths differ

    again = OnnxRuntimeModel(tiny_model, cache_dir=tmp_path, providers=["CPUExecutionProvider"])
    out = again(images, K, cam_to_world, iters=1, depth_range=DEPTH_RANGE)
    assert _torch_depth_error(tiny_model, out, iters=1) <= DEPTH_TOL_M
    assert hashlib.sha256(path.read_bytes()).hexdigest() == json.loads(path.with_suffix(".json").read_text())[
        "onnx_sha256"]


def test_a_planted_graph_with_a_wrong_or_missing_record_is_not_used(tmp_path, monkeypatch):
    cache = OnnxCache(tmp_path)
    spec = ExportSpec(2, 96, 64, 2)
    entry = cache.entry("base", WEIGHTS, spec)
    planted = b"planted graph"
    entry.onnx.write_bytes(planted)
    assert not cache.lookup(entry) and not entry.onnx.exists()  # no record

    entry.onnx.write_bytes(planted)  # a record with the right file hash, for other weights
    entry.record.write_text(json.dumps(dict(entry.fields, weights_sha256="cd" * 32, key="0" * 64,
                                            onnx_sha256=hashlib.sha256(planted).hexdigest(),
                                            onnx_bytes=len(planted), last_used=0.0)))
    assert not cache.lookup(entry)
    assert not entry.onnx.exists() and not entry.record.exists()

    entry.onnx.write_bytes(planted)  # the right fields, another file hash
    entry.record.write_text(json.dumps(dict(entry.fields, onnx_sha256="0" * 64, onnx_bytes=len(planted))))
    assert not cache.lookup(entry) and not entry.onnx.exists()

    exports = []

    def fake_export(model, path, spec, checkpoint_sha256="", weights_hash=None):
        exports.append(spec)
        Path(path).write_bytes(b"exported graph")
        return Path(path)

    class Model:
        variant = "base"

    monkeypatch.setattr(cache_module, "export_onnx", fake_export)
    entry.onnx.write_bytes(planted)
    assert cache.get(Model(), spec, WEIGHTS).onnx.read_bytes() == b"exported graph" and exports == [spec]
    assert cache.lookup(entry)  # the cache's own entry verifies
    assert cache.get(Model(), spec, WEIGHTS) == entry and exports == [spec]  # and is used, not exported again


def test_a_linked_entry_is_refused_and_its_target_kept(tmp_path):
    cache = OnnxCache(tmp_path / "cache")
    entry = cache.entry("base", WEIGHTS, ExportSpec(2, 96, 64, 2))
    entry.onnx.parent.mkdir()
    target = tmp_path / "elsewhere.onnx"
    target.write_bytes(b"not the cache's")
    entry.onnx.symlink_to(target)
    with pytest.raises(CacheError, match="symbolic link"):
        cache.lookup(entry)
    cache.discard(entry)
    cache.evict()
    assert entry.onnx.is_symlink() and target.read_bytes() == b"not the cache's"


def test_eviction_keeps_the_most_recently_used_entries_within_count_and_bytes(tmp_path, clock):
    cache = OnnxCache(tmp_path, CacheLimits(max_entries=3, max_bytes=10_000))
    entries = [_fake_entry(cache, iters) for iters in range(1, 6)]  # used in this order
    foreign = [tmp_path / "notes.onnx", tmp_path / "base-0123456789abcdef-T2-96x64-N2-opset17-v0.1.0.onnx"]
    for path in foreign:
        path.write_bytes(b"someone else's")
    assert cache.lookup(entries[0])  # a hit makes the oldest the most recent
    assert sorted(cache.evict()) == sorted(e.onnx.stem for e in entries[1:3])
    assert [e.onnx.exists() for e in entries] == [True, False, False, True, True]
    assert not entries[1].record.exists()
    assert all(path.exists() for path in foreign)

    by_bytes = OnnxCache(tmp_path, CacheLimits(max_entries=8, max_bytes=2_500))
    entries[3].engines.mkdir()
    (entries[3].engines / "engine.bin").write_bytes(b"e" * 600)  # engines count, and go with their entry
    # entries 0 (1000 B), 3 (1000 + 600 B), 4 (1000 B): 3600 B; the least recent (3) goes first.
    assert by_bytes.evict() == [entries[3].onnx.stem]
    assert not entries[3].engines.exists()
    assert [e.onnx.exists() for e in entries] == [True, False, False, False, True]

    tiny = OnnxCache(tmp_path, CacheLimits(max_entries=1, max_bytes=10))
    newest = _fake_entry(tiny, 9)
    assert sorted(tiny.evict(keep=newest)) == sorted(e.onnx.stem for e in (entries[0], entries[4]))
    assert newest.onnx.exists() and newest.record.exists()  # the one just stored stays, even over max_bytes


def test_tensorrt_engines_are_kept_per_entry(tmp_path, tiny_model):
    runtime = OnnxRuntimeModel(tiny_model, cache_dir=tmp_path, providers=["CPUExecutionProvider"])
    runtime.providers = ["TensorrtExecutionProvider", "CPUExecutionProvider"]  # as a TensorRT build selects
    first = runtime.cache.entry("base", WEIGHTS, ExportSpec(2, 96, 64, 2))
    second = runtime.cache.entry("base", WEIGHTS, ExportSpec(3, 96, 64, 2))
    (trt, options), cpu = runtime._provider_options(first)
    assert trt == "TensorrtExecutionProvider" and cpu == "CPUExecutionProvider"
    assert options["trt_engine_cache_enable"] and options["trt_engine_cache_path"] == str(first.engines)
    assert runtime._provider_options(second)[0][1]["trt_engine_cache_path"] == str(second.engines) != str(
        first.engines)
    assert first.engines.parent == tmp_path and first.engines.name == first.onnx.stem + ".trt"


def test_with_background_exports_a_call_runs_the_ready_graph_while_its_own_exports(tmp_path, tiny_model,
                                                                                   tiny_fp32_graph):
    shutil.copytree(tiny_fp32_graph, tmp_path, dirs_exist_ok=True)  # the T=1 graph, exported by the cache
    runtime = OnnxRuntimeModel(tiny_model, cache_dir=tmp_path, providers=["CPUExecutionProvider"])
    runtime.background_exports = True
    assert runtime.background_exporter is export_in_child  # the default: exports in a child process
    images, K, cam_to_world = _inputs()
    # Nothing loaded, so no stand-in: the call waits for its graph (here a load of the cached file).
    first = runtime(images, K, cam_to_world, iters=1, depth_range=DEPTH_RANGE)
    assert runtime.last_run.used == runtime.last_run.requested == ExportSpec(1, 96, 64, 2)
    assert _torch_depth_error(tiny_model, first, iters=1) <= DEPTH_TOL_M

    entered, release = threading.Event(), threading.Event()

    def gated_export(model, path, spec, **kwargs):
        if spec.views == 3:
            raise RuntimeError("no room for this graph")
        entered.set()
        assert release.wait(120.0)
        return export_in_child(model, path, spec, **kwargs)

    runtime.background_exporter = gated_export
    out = runtime(images, K, cam_to_world, iters=2, depth_range=DEPTH_RANGE)
    assert entered.wait(60.0)  # the export of T=2 has started and waits for `release`: this call did not wait
    assert not release.is_set()
    assert torch.equal(out["depth"], first["depth"])  # the T=1 graph ran
    run = runtime.last_run
    assert run.used == ExportSpec(1, 96, 64, 2) and run.requested == ExportSpec(2, 96, 64, 2)
    assert run.requested in run.preparing
    details = prediction_details(runtime, gru_iters=2, n_measurement_frames=1)
    assert details["gru_iters"] == 1 and details["n_measurement_frames"] == 1
    assert details["onnx_pending"] == "gru_iters 2, 1 measurement frames (exporting, applies when done)"

    # Three views, no graph for three: the two-view graph runs on the reference and the first source.
    three = runtime(*_inputs(3), iters=1, depth_range=DEPTH_RANGE)
    assert torch.equal(three["depth"], first["depth"]) and runtime.last_run.used.views == 2

    release.set()
    runtime.wait_for_exports(timeout=120.0)
    out = runtime(images, K, cam_to_world, iters=2, depth_range=DEPTH_RANGE)
    assert runtime.last_run.used == runtime.last_run.requested == ExportSpec(2, 96, 64, 2)
    assert _torch_depth_error(tiny_model, out, iters=2) <= DEPTH_TOL_M
    assert prediction_details(runtime, gru_iters=2, n_measurement_frames=1) == {"gru_iters": 2,
                                                                                "n_measurement_frames": 1}
    # The failed three-view export is not retried; its stand-in keeps running and diagnostics say so.
    runtime(*_inputs(3), iters=1, depth_range=DEPTH_RANGE)
    assert ExportSpec(1, 96, 64, 3) in runtime.last_run.failed and runtime.last_run.used.views == 2
    assert "export failed" in prediction_details(runtime, 1, 2)["onnx_pending"]
    assert sorted(p.name.split("-")[2] for p in tmp_path.glob("*.onnx")) == ["T1", "T2"]


def test_the_live_worker_prepares_graphs_in_the_background_and_replay_waits(tiny_checkpoint, tiny_model,
                                                                            monkeypatch, tmp_path):
    from riav_ros.pipeline.params import NodeParams
    from riav_ros.pipeline.depth_pipeline import DepthPipeline

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    params = NodeParams.from_dict(dict(checkpoint=str(tiny_checkpoint), inference_width=96, inference_height=64,
                                       backend="onnxruntime", onnx_providers="CPUExecutionProvider"))
    pipeline = DepthPipeline(params, lambda key, msg: None, model=tiny_model)
    assert isinstance(pipeline.model, OnnxRuntimeModel) and not pipeline.model.background_exports
    assert pipeline.model.cache_dir == tmp_path / "riav_ros" / "onnx"
    pipeline.start_worker()
    try:
        assert pipeline.model.background_exports
    finally:
        assert pipeline.stop_worker()
    assert not pipeline.model.background_exports
