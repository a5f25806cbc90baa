"""Plane-sweep baseline: the model's planes, a known fronto-parallel plane, masking, invariances, real gain."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from riav_core.data.datasets import pose_measures
from riav_core.data.synthetic import make_sequence, sequence_poses
from riav_core.evaluation.metrics import depth_metrics
from riav_core.evaluation.plane_sweep import PlaneSweepConfig, inverse_depth_planes, plane_sweep, plane_sweep_depth


pytestmark = pytest.mark.usefixtures("single_torch_thread")

H, W = 64, 80
PLANE_DEPTH_M = 2.0
K = torch.tensor([[70.0, 0.0, 39.5], [0.0, 70.0, 31.5], [0.0, 0.0, 1.0]])


def _pose(yaw_deg: float, centre: tuple[float, float, float]) -> torch.Tensor:
    yaw = math.radians(yaw_deg)
    pose = torch.eye(4)
    pose[:3, :3] = torch.tensor([[math.cos(yaw), 0.0, math.sin(yaw)], [0.0, 1.0, 0.0], [-math.sin(yaw), 0.0, math.cos(yaw)]])
    pose[:3, 3] = torch.tensor(centre)
    return pose


def _texture(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """A rich analytic texture on the plane (metres in, grey in [0,1] out): random sinusoids at many scales."""
    g = torch.Generator().manual_seed(0)
    value = torch.zeros_like(x)
    for _ in range(24):
        freq = 2 * math.pi * (1.0 + 7.0 * torch.rand(1, generator=g))  # <= 8 cycles/m: >= 4 px per period
        angle = 2 * math.pi * torch.rand(1, generator=g)
        phase = 2 * math.pi * torch.rand(1, generator=g)
        value = value + torch.sin(freq * (x * torch.cos(angle) + y * torch.sin(angle)) + phase)
    return (0.5 + 0.08 * value).clamp(0.0, 1.0)


def _render_plane(pose: torch.Tensor) -> torch.Tensor:
    """Image [3,H,W] of the textured plane z = PLANE_DEPTH_M (world = reference camera frame)."""
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    rays = torch.stack([xs, ys, torch.ones_like(xs)], dim=-1) @ torch.linalg.inv(K).T @ pose[:3, :3].T
    t = (PLANE_DEPTH_M - pose[2, 3]) / rays[..., 2]
    hit = pose[:3, 3] + t[..., None] * rays
    return _texture(hit[..., 0], hit[..., 1]).expand(3, H, W)


def _plane_inputs(poses: list[torch.Tensor]):
    images = torch.stack([_render_plane(p) for p in poses])[None]
    return images, K.expand(len(poses), 3, 3)[None], torch.stack(poses)[None]


def _plane_spacing_m(depth: float, config: PlaneSweepConfig = PlaneSweepConfig()) -> float:
    d_min, d_max = config.depth_range
    step = (1 / d_min - 1 / d_max) / (config.num_planes - 1)
    return 1 / (1 / depth - step) - depth  # spacing towards the far side (the larger one)


def test_planes_match_the_model_bins():
    planes = inverse_depth_planes((0.25, 20.0), 64)
    assert planes[0] == pytest.approx(0.25) and planes[-1] == pytest.approx(20.0)
    np.testing.assert_allclose(planes[[1, 61, 62]].numpy(), [0.2540, 5.7014, 8.8732], atol=1e-4)
    assert (planes[1:] > planes[:-1]).all(), "near to far"


def test_recovers_fronto_parallel_plane():
    poses = [_pose(0.0, (0.0, 0.0, 0.0)), _pose(2.0, (0.12, 0.0, 0.0)), _pose(-1.5, (-0.08, 0.05, 0.02))]
    result = plane_sweep(*_plane_inputs(poses), PlaneSweepConfig(fill_unreliable=False))
    depth, reliable = result.raw_depth[0, 0], result.reliable[0, 0]
    assert reliable.float().mean() > 0.9, "only a corner that no source sees well is left out"
    spacing = _plane_spacing_m(PLANE_DEPTH_M)
    error = (depth[reliable] - PLANE_DEPTH_M).abs()
    assert (error < spacing).all(), "within one plane spacing"
    assert float(error.median()) < 0.05 * spacing, "sub-plane refinement lands close to the truth"
    filled = plane_sweep(*_plane_inputs(poses)).depth[0, 0]
    assert ((filled - PLANE_DEPTH_M).abs() < spacing).float().mean() > 0.99, "holes filled from neighbours"


def test_gain_and_offset_between_views_do_not_matter():
    poses = [_pose(0.0, (0.0, 0.0, 0.0)), _pose(1.0, (0.1, 0.0, 0.0)), _pose(0.0, (-0.1, 0.0, 0.0))]
    images, intrinsics, cam_to_world = _plane_inputs(poses)
    images_changed = images.clone()
    images_changed[0, 1] = 0.6 * images[0, 1] + 0.2
    a = plane_sweep_depth(images, intrinsics, cam_to_world)
    b = plane_sweep_depth(images_changed, intrinsics, cam_to_world)
    assert ((a - b).abs() < 0.05 * PLANE_DEPTH_M).float().mean() > 0.95


def test_sources_that_do_not_see_the_reference_are_masked_out():
    good = [_pose(0.0, (0.0, 0.0, 0.0)), _pose(0.0, (0.1, 0.0, 0.0))]
    images, intrinsics, cam_to_world = _plane_inputs(good)
    intrinsics_3 = K.expand(3, 3, 3)[None]
    config = PlaneSweepConfig(fill_unreliable=False)
    alone = plane_sweep(images, intrinsics, cam_to_world, config).raw_depth
    # A source looking the other way (every plane point is behind it) must not change anything.
    away = _pose(180.0, (0.0, 0.0, 0.0))
    with_away = plane_sweep(
        torch.cat([images, torch.rand(1, 1, 3, H, W)], dim=1), intrinsics_3, torch.cat([cam_to_world, away[None, None]], dim=1), config
    ).raw_depth
    torch.testing.assert_close(with_away, alone)
    # A source turned 25 degrees away sees only part of the reference; it helps where it sees and is
    # ignored elsewhere: accuracy on what the good source matched stays as good.
    partial = _pose(25.0, (0.05, 0.0, 0.0))
    with_partial = plane_sweep(
        torch.cat([images, _render_plane(partial)[None, None]], dim=1), intrinsics_3,
        torch.cat([cam_to_world, partial[None, None]], dim=1), config,
    ).raw_depth[0, 0]
    matched = alone[0, 0] > 0
    spacing = _plane_spacing_m(PLANE_DEPTH_M)
    ok_alone = ((alone[0, 0] - PLANE_DEPTH_M).abs() < spacing)[matched].float().mean()
    ok_partial = ((with_partial - PLANE_DEPTH_M).abs() < spacing)[matched].float().mean()
    assert ok_partial >= ok_alone - 0.01 and ok_partial > 0.95


def test_batch_items_are_independent():
    poses_a = [_pose(0.0, (0.0, 0.0, 0.0)), _pose(0.0, (0.1, 0.0, 0.0))]
    poses_b = [_pose(0.0, (0.0, 0.0, 0.0)), _pose(0.0, (0.0, 0.1, 0.0))]
    a, b = _plane_inputs(poses_a), _plane_inputs(poses_b)
    batch = plane_sweep_depth(*(torch.cat([x, y]) for x, y in zip(a, b)), num_planes=32, window=5)
    assert batch.shape == (2, 1, H, W)
    torch.testing.assert_close(batch[1:], plane_sweep_depth(*b, num_planes=32, window=5))


def _sources_on_both_sides(cam_to_world: np.ndarray, reference: int) -> list[int]:
    """One earlier and one later frame, each 0.1-0.2 m from the reference, preferring 0.15 m and little rotation."""
    _, rotation, translation = pose_measures(cam_to_world[reference], cam_to_world)
    penalty = rotation**2 + (translation - 0.15) ** 2
    penalty[(translation < 0.1) | (translation > 0.2)] = np.inf
    frames = np.arange(len(cam_to_world))
    past = int(np.argmin(np.where(frames < reference, penalty, np.inf)))
    future = int(np.argmin(np.where(frames > reference, penalty, np.inf)))
    assert np.isfinite(penalty[[past, future]]).all()
    return [past, future]


def test_much_better_than_a_constant_depth_on_synthetic_sequences():
    """The constant is an oracle: the median of the true depth. Fixed seeds 4 and 5, frame 75, 96x128."""
    sweep, constant = [], []
    for seed in (4, 5):
        _, poses = sequence_poses(seed, 150)
        sources = _sources_on_both_sides(poses.double().numpy(), 75)
        seq = make_sequence(seed, 150, 96, 128, frame_indices=[75, *sources])
        depth = plane_sweep_depth(seq.images[None], seq.K.expand(3, 3, 3)[None], seq.cam_to_world[None])
        gt = seq.depths[0, 0]
        sweep.append(depth_metrics(depth[0, 0], gt))
        constant.append(depth_metrics(torch.full_like(gt, float(gt.median())), gt))
    mean = lambda rows, key: float(np.mean([row[key] for row in rows]))  # noqa: E731
    assert mean(sweep, "abs_rel") < 0.6 * mean(constant, "abs_rel")
    assert mean(sweep, "a1") > mean(constant, "a1") + 0.1
