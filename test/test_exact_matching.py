"""Depth from exact correspondences and the given poses (riav_core.evaluation.exact_matching): known answers."""
from __future__ import annotations

import math

import pytest
import torch

from riav_core.evaluation.benchmark import EvalSample
from riav_core.evaluation.exact_matching import evaluate_exact_matching, triangulate_exact_matches
from riav_core.evaluation.metrics import MetricsConfig

H, W = 24, 32
K = torch.tensor([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])


def _pose(yaw_deg: float, centre: tuple[float, float, float]) -> torch.Tensor:
    """Camera-to-world: a rotation about the camera's y axis by ``yaw_deg`` and the camera centre."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    T[:3, 3] = torch.tensor(centre)
    return T


def _depth() -> torch.Tensor:
    """A slanted surface 1.5-3.2 m away with a few invalid (0) pixels."""
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    depth = 1.5 + 0.05 * xs + 0.02 * ys
    depth[0, :4] = 0.0
    return depth


def test_exact_poses_give_back_the_true_depth():
    poses = torch.stack([_pose(5.0, (0.2, -0.1, 0.3)), _pose(-3.0, (0.35, -0.05, 0.32)), _pose(8.0, (0.1, 0.0, 0.2))])
    depth = _depth()
    estimate = triangulate_exact_matches(depth, K, poses, poses)
    valid = depth > 0
    assert torch.allclose(estimate[valid], depth[valid], rtol=1e-5)
    assert (estimate[~valid] == 0).all()


def test_a_baseline_given_half_again_as_long_scales_every_depth_by_one_and_a_half():
    # Reference at the origin, source 0.10 m to its right; the given source pose puts it 0.15 m away. The scene
    # scaled by 1.5 about the reference centre projects identically into both given views, so depth x 1.5.
    true = torch.stack([_pose(0.0, (0.0, 0.0, 0.0)), _pose(0.0, (0.10, 0.0, 0.0))])
    given = torch.stack([true[0], _pose(0.0, (0.15, 0.0, 0.0))])
    depth = _depth()
    estimate = triangulate_exact_matches(depth, K, true, given)
    valid = depth > 0
    assert torch.allclose(estimate[valid], 1.5 * depth[valid], rtol=1e-5)


def test_every_given_centre_pulled_towards_the_reference_by_a_fifth_shrinks_every_depth_by_a_fifth():
    # The same argument with rotated views and two sources: given centres = reference + 0.8 x (true - reference),
    # rotations exact, so the scene scaled by 0.8 about the reference centre fits every given view.
    true = torch.stack([_pose(5.0, (0.2, -0.1, 0.3)), _pose(-3.0, (0.35, -0.05, 0.32)), _pose(8.0, (0.1, 0.0, 0.2))])
    given = true.clone()
    given[1:, :3, 3] = true[0, :3, 3] + 0.8 * (true[1:, :3, 3] - true[0, :3, 3])
    depth = _depth()
    estimate = triangulate_exact_matches(depth, K, true, given)
    assert torch.allclose(estimate[depth > 0], 0.8 * depth[depth > 0], rtol=1e-5)


def test_the_benchmark_score_is_zero_with_exact_poses_and_needs_the_true_poses():
    poses = torch.stack([_pose(0.0, (0.0, 0.0, 0.0)), _pose(2.0, (0.12, 0.0, 0.0))])
    depth = _depth()
    sample = EvalSample("s", 0, (1,), torch.zeros(1, 2, 3, H, W), K.expand(1, 2, 3, 3).clone(), poses[None].clone(),
                        depth[None, None].clone(), true_cam_to_world=poses[None].clone())
    scores = evaluate_exact_matching([sample], MetricsConfig(min_depth=0.25, max_depth=20.0))
    assert scores["predictions"] == 1 and scores["abs_rel"] < 1e-5 and scores["a1"] == 1.0
    scaled = EvalSample("s", 0, (1,), sample.images, sample.intrinsics,
                        torch.stack([poses[0], _pose(2.0, (0.18, 0.0, 0.0))])[None], sample.depth,
                        true_cam_to_world=sample.true_cam_to_world)
    assert evaluate_exact_matching([scaled], MetricsConfig(min_depth=0.25, max_depth=20.0))["abs_rel"] \
        == pytest.approx(0.5, abs=1e-4)
    without = EvalSample("s", 0, (1,), sample.images, sample.intrinsics, sample.cam_to_world, sample.depth)
    with pytest.raises(ValueError, match="true poses"):
        evaluate_exact_matching([without], MetricsConfig())
