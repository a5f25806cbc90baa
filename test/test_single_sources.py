"""Values the model, the node and the evaluation share come from one place: the default GRU iteration count,
the checkpoint's trained plane range, and NodeParams validity (checked once, when the object is built)."""
from __future__ import annotations

import inspect

import pytest
import torch

import riav_core
from riav_core.evaluation import benchmark as bm
from riav_core.model.config import DEFAULT_ITERS, ModelConfig
from riav_ros.pipeline.params import NodeParams, ParamError


def test_every_default_iteration_count_is_the_model_configs():
    assert DEFAULT_ITERS == 12
    assert ModelConfig().default_iters == DEFAULT_ITERS
    assert NodeParams().gru_iters == DEFAULT_ITERS
    assert bm.BenchmarkConfig().iters == DEFAULT_ITERS  # riav-eval's default iteration count
    assert inspect.signature(bm.model_method).parameters["iters"].default == DEFAULT_ITERS


def test_trained_depth_range_is_the_configs_min_and_max_depth_as_floats():
    config = ModelConfig(min_depth=1, max_depth=8)
    assert config.trained_depth_range == (1.0, 8.0)
    assert all(type(v) is float for v in config.trained_depth_range)
    assert ModelConfig().trained_depth_range == (0.25, 20.0)


def test_a_call_without_a_range_sweeps_the_trained_range():
    model = riav_core.build_model("base", min_depth=0.5, max_depth=5.0)
    images = torch.rand(1, 2, 3, 64, 96, generator=torch.Generator().manual_seed(0))
    K = torch.tensor([[80.0, 0, 48], [0, 80.0, 32], [0, 0, 1]]).expand(1, 2, 3, 3).clone()
    poses = torch.eye(4).expand(1, 2, 4, 4).clone()
    poses[0, 1, 0, 3] = 0.1
    with torch.inference_mode():
        default = model(images, K, poses, iters=1)["depth"]
        trained = model(images, K, poses, iters=1, depth_range=(0.5, 5.0))["depth"]
        other = model(images, K, poses, iters=1, depth_range=(0.25, 20.0))["depth"]
    assert torch.equal(default, trained) and not torch.equal(default, other)


def test_node_params_are_validated_when_built_not_only_when_changed():
    with pytest.raises(ParamError, match="gru_iters"):
        NodeParams(gru_iters=0)
    with pytest.raises(ParamError, match="min_depth"):
        NodeParams(min_depth=8.0, max_depth=2.0)
    with pytest.raises(ParamError, match="gru_iters"):
        NodeParams().with_changes({"gru_iters": 65})
    assert NodeParams(gru_iters=3).gru_iters == 3


def test_a_pipeline_reads_its_parameters_through_one_attribute(tiny_checkpoint):
    from riav_ros.pipeline.depth_pipeline import DepthPipeline

    params = NodeParams.from_dict({"checkpoint": str(tiny_checkpoint), "inference_width": 96,
                                   "inference_height": 64, "gru_iters": 1})
    pipeline = DepthPipeline(params, lambda key, msg: None, riav_core.build_model("base"))
    assert pipeline.params is params
    assert not hasattr(pipeline, "_params")
    changed = params.with_changes({"gru_iters": 2})
    pipeline.update_params(changed)
    assert pipeline.params is changed


def test_evaluation_calls_the_ground_truth_it_scores_its_score_range():
    from riav_core.evaluation.datasets_eval import DatasetEvalConfig

    config = bm.BenchmarkConfig(score_range=(0.5, 8.0))
    assert config.metrics_config.score_range == (0.5, 8.0)
    assert (config.metrics_config.min_depth, config.metrics_config.max_depth) == (0.5, 8.0)
    assert DatasetEvalConfig().score_range == (0.25, 20.0)
    with pytest.raises(ValueError, match="score_range"):
        bm.BenchmarkConfig(score_range=(8.0, 0.5))
