"""Reduced precision only where the device runs it natively: a clear refusal instead of an emulated slow path."""
from __future__ import annotations

import pytest
import torch

import riav_core
import riav_core.model.precision as precision_module
from riav_core.model.precision import PrecisionUnsupported, autocast_dtype, unsupported_reason


def _tiny_inputs():
    images = torch.rand(1, 2, 3, 32, 64)
    K = torch.tensor([[50.0, 0, 32], [0, 50.0, 16], [0, 0, 1]]).expand(1, 2, 3, 3)
    cam_to_world = torch.eye(4).repeat(1, 2, 1, 1)
    cam_to_world[0, 1, 0, 3] = 0.1
    return images, K, cam_to_world


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_a_cpu_without_native_support_refuses_reduced_precision(monkeypatch, precision):
    monkeypatch.setattr(precision_module, "cpu_has_native", lambda name: False)
    with pytest.raises(PrecisionUnsupported, match=f"precision {precision} needs .* use fp32"):
        autocast_dtype(precision, "cpu")
    model = riav_core.build_model("base").eval()
    with pytest.raises(ValueError, match="emulated"), torch.inference_mode():
        model(*_tiny_inputs(), iters=1, precision=precision)


def test_a_cpu_with_native_support_gets_the_autocast_dtype(monkeypatch):
    monkeypatch.setattr(precision_module, "cpu_has_native", lambda name: True)
    assert autocast_dtype("bf16", "cpu") is torch.bfloat16
    assert autocast_dtype("fp16", "cpu") is torch.float16


def test_fp32_is_always_supported_and_unknown_names_are_refused(monkeypatch):
    monkeypatch.setattr(precision_module, "cpu_has_native", lambda name: False)
    assert autocast_dtype("fp32", "cpu") is None
    assert unsupported_reason("fp32", "cpu") is None
    assert "one of fp32, bf16, fp16" in unsupported_reason("int4", "cpu")
    assert "one of" in unsupported_reason(["bf16"], "cpu")  # not a string: refused, not a TypeError
    assert len(unsupported_reason("x" * 10_000, "cpu")) < 200


def test_the_probe_reads_this_cpus_features():
    """bf16 is native exactly where torch reports AVX512-BF16 or AMX tiles (this AVX2 machine: not)."""
    expected = bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    assert precision_module.cpu_has_native("bf16") is expected
    assert precision_module.cpu_has_native("fp16") is bool(torch.cpu._is_amx_fp16_supported())


# -- the node parameter ------------------------------------------------------------------------------------

def test_the_node_parameter_refuses_an_emulated_precision_at_start_up_and_at_runtime(monkeypatch):
    from riav_ros.pipeline.params import NodeParams, ParamError

    monkeypatch.setattr(precision_module, "cpu_has_native", lambda name: False)
    with pytest.raises(ParamError, match="precision bf16 needs AVX512-BF16 or AMX"):
        NodeParams.from_dict({"precision": "bf16"})
    running = NodeParams()
    with pytest.raises(ParamError, match="precision fp16 needs AMX-FP16"):
        running.with_changes({"precision": "fp16"})
    monkeypatch.setattr(precision_module, "cpu_has_native", lambda name: True)
    assert running.with_changes({"precision": "bf16"}).precision == "bf16"
    with pytest.raises(ParamError, match="needs backend torch"):
        NodeParams.from_dict({"precision": "bf16", "backend": "onnxruntime"})


@pytest.mark.ros
@pytest.mark.timeout(60)
@pytest.mark.skipif(precision_module.cpu_has_native("fp16"), reason="this CPU runs fp16 natively (AMX-FP16)")
def test_the_node_exits_2_when_asked_for_an_emulated_precision(tiny_checkpoint):
    from conftest import unique_namespace
    from node_process import NodeProcess

    proc = NodeProcess(tiny_checkpoint, "-p", "precision:=fp16", namespace=unique_namespace("riav_fp16"))
    try:
        code = proc.proc.wait(45)
    finally:
        proc.stop()
    assert code == 2 and "precision fp16 needs AMX-FP16" in proc.output and "cannot start" in proc.output, \
        proc.output
