"""benchmarks/error_sources.py reads the model's debug outputs: its rows must stay what their names say."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

import riav_core
from riav_core.evaluation import benchmark as bm

pytestmark = pytest.mark.usefixtures("single_torch_thread")
SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "error_sources.py"


def _script():
    spec = importlib.util.spec_from_file_location("error_sources", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_intermediate_depths_match_the_model():
    script = _script()
    sample = next(iter(bm.build_benchmark(bm.BenchmarkConfig(num_sequences=1, num_frames=60, height=64, width=96,
                                                             max_predictions=1))))
    model = riav_core.load_model().eval()
    depths = script.intermediate_depths(model, sample, iters=2)
    assert set(depths) == set(script.ROWS[:5])
    for depth in depths.values():
        assert depth.shape == (1, 64, 96) and torch.isfinite(depth).all()
    with torch.inference_mode():
        expected = model(sample.images, sample.intrinsics, sample.cam_to_world, iters=2)["depth"][0]
    torch.testing.assert_close(depths["final"], expected)
    coarse_bins, _ = model.bins((model.config.min_depth, model.config.max_depth), torch.device("cpu"))
    winner = depths["cost volume winner-take-all"]
    assert torch.isin(winner, coarse_bins).all()  # one of the 64 planes, nothing in between


def test_edge_mask_marks_only_pixels_near_a_depth_jump():
    script = _script()
    gt = torch.full((1, 20, 20), 2.0)
    gt[:, :, 10:] = 3.0  # a 50 % jump between columns 9 and 10
    edges = script.edge_mask(gt)[0]
    assert edges[:, 8:12].all() and not edges[:, :8].any() and not edges[:, 12:].any()
