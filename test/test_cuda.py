"""On a CUDA device: the same depths as on the CPU, no host synchronisation inside the forward, one in the input
checks, and onnxruntime's CUDA provider matching torch. Skipped without CUDA (scripts/device_check.sh runs them).

fp32 parity on the GPU needs TF32 off (cuDNN uses it for convolutions by default on Ampere and later).
"""
from __future__ import annotations

import warnings

import pytest
import torch
from depth_parity import DEPTH_TOL_M, near_integer, off_boundary_error

from riav_core import build_model
from riav_core.geometry import pose_from_axis_angle
from riav_core.model.riavmvs import validate_inputs

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


@pytest.fixture(autouse=True)
def no_tf32():
    previous = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    yield
    torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = previous


def _inputs(device: str, height: int = 96, width: int = 128):
    g = torch.Generator().manual_seed(1)
    images = torch.rand(1, 3, 3, height, width, generator=g)
    K = torch.tensor([[110.0, 0.0, 63.5], [0.0, 110.0, 47.5], [0.0, 0.0, 1.0]]).repeat(1, 3, 1, 1)
    c2w = pose_from_axis_angle(torch.tensor([[[0.0, 0.0, 0.0], [0.01, -0.03, 0.02], [-0.02, 0.01, 0.0]]]),
                               torch.tensor([[[0.3, -0.1, 1.0], [0.45, -0.1, 1.02], [0.2, -0.05, 0.98]]]))
    return images.to(device), K.to(device), c2w.to(device)


@pytest.mark.parametrize("variant", ["base", "full"])
def test_cuda_depth_matches_cpu(variant):
    torch.manual_seed(5)
    model = build_model(variant)
    with torch.no_grad():
        cpu = model(*_inputs("cpu"), iters=3, keep_debug=True)
        gpu = model.to("cuda")(*_inputs("cuda"), iters=3)
    boundary = near_integer(cpu["index_up_iters"][-1])
    assert off_boundary_error(gpu["depth"].cpu(), cpu["depth"], boundary) <= DEPTH_TOL_M


def test_forward_core_never_waits_for_the_gpu_and_the_input_checks_once():
    torch.manual_seed(5)
    model = build_model("full", device="cuda")
    images, K, c2w = _inputs("cuda")
    with torch.no_grad():
        planes = model.bins((0.25, 20.0), torch.device("cuda"))
        model.predict(images, K, c2w, 3, planes)  # warm-up: per-device constants are made once
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
        try:
            model.predict(images, K, c2w, 3, planes)
        finally:
            torch.cuda.set_sync_debug_mode("default")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                validate_inputs(images, K, c2w, (0.25, 20.0))
        finally:
            torch.cuda.set_sync_debug_mode("default")
    assert len([w for w in caught if "synchroniz" in str(w.message)]) == 1


def test_onnxruntime_cuda_provider_matches_torch(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        pytest.skip("onnxruntime without the CUDA provider (install onnxruntime-gpu)")
    from riav_core.export import OnnxRuntimeModel

    torch.manual_seed(5)
    model = build_model("full")
    runtime = OnnxRuntimeModel(model, device="cuda", providers=["CUDAExecutionProvider"], cache_dir=tmp_path)
    out = runtime(*_inputs("cuda"), iters=3)
    assert runtime.providers_in_use[0] == "CUDAExecutionProvider"
    with torch.no_grad():
        cpu = model(*_inputs("cpu"), iters=3, keep_debug=True)
    assert off_boundary_error(out["depth"].cpu(), cpu["depth"], near_integer(cpu["index_up_iters"][-1])) <= DEPTH_TOL_M
