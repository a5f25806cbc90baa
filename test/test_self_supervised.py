"""The self-supervised objective's pieces on known answers: exact warps, rendered scenes, static pairs."""
from __future__ import annotations

import math

import pytest
import torch

from riav_core import keyframes
from riav_core.data import synthetic
from riav_core.geometry import relative_poses
from riav_core.train.losses import ssim_dissimilarity
from riav_core.train.self_supervised import (auto_mask, edge_aware_smoothness, identity_errors, min_reprojection,
                                             photometric_term, reprojection_errors, validation_photometric_error)

FOCAL, DEPTH_M = 50.0, 2.0


def _shifted_pair(shift_px: int = 2, height: int = 24, width: int = 40):
    """A random texture and the view of a camera moved along +x in front of a fronto-parallel plane at 2 m:
    every point moves shift_px = f·t/d pixels to the left, so the source is the reference shifted exactly."""
    g = torch.Generator().manual_seed(3)
    reference = torch.rand(1, 3, height, width, generator=g)
    source = torch.roll(reference, -shift_px, dims=-1)
    K = torch.tensor([[FOCAL, 0.0, (width - 1) / 2], [0.0, FOCAL, (height - 1) / 2], [0.0, 0.0, 1.0]])
    cam_to_world = torch.eye(4).repeat(1, 2, 1, 1)
    cam_to_world[0, 1, 0, 3] = shift_px * DEPTH_M / FOCAL
    return reference, source[:, None], K.expand(1, 2, 3, 3), relative_poses(cam_to_world)


def test_ssim_of_identical_images_is_one():
    x = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    ssim = 1 - 2 * ssim_dissimilarity(x, x)
    assert torch.allclose(ssim, torch.ones_like(ssim), atol=1e-5)


def test_true_depth_warps_the_source_onto_the_reference_exactly():
    reference, sources, K, T = _shifted_pair()
    depth = torch.full((1, 1, 24, 40), DEPTH_M)
    errors, seen = reprojection_errors(reference, sources, depth, T, K)
    # Pixels whose 3x3 SSIM window is fully inside the seen region: exactly the shifted texture.
    interior = seen[0, 0].clone()
    interior[:, :3] = interior[:, -6:] = False
    interior[:2] = interior[-2:] = False
    assert interior.sum() > 300
    assert errors[0, 0][interior].abs().max().item() < 1e-4
    for wrong in (1.5, 3.0):                      # 2.67 and 1.33 px shifts: misregistered texture
        wrong_errors, _ = reprojection_errors(reference, sources, torch.full_like(depth, wrong), T, K)
        assert wrong_errors[0, 0][interior].mean().item() > 0.05


def test_true_depth_gives_the_lowest_error_on_a_rendered_scene():
    seed = 10**6 + 5000
    _, poses = synthetic.sequence_poses(seed, 90, 15.0)
    reference, measurements = [row for row in keyframes.simulate(poses.double().numpy(), 2) if len(row[1]) == 2][2]
    seq = synthetic.make_sequence(seed, 90, 64, 96, fps=15.0, frame_indices=[reference, *measurements])
    images, K = seq.images[None], seq.K.expand(1, 3, 3, 3)
    T, depth = relative_poses(seq.cam_to_world[None].float()), seq.depths[:1]

    def mean_error(d):
        minimum, any_seen = min_reprojection(*reprojection_errors(images[:, 0], images[:, 1:], d, T, K))
        return minimum[any_seen].mean().item()

    true = mean_error(depth)
    # Measured 0.030 (interpolation and occlusion edges) against 0.100 and 0.084 for depth scaled by 0.8/1.25.
    assert true < 0.05
    assert true < 0.5 * mean_error(depth * 0.8) and true < 0.5 * mean_error(depth * 1.25)
    identity = identity_errors(images[:, 0], images[:, 1:])
    minimum, _ = min_reprojection(*reprojection_errors(images[:, 0], images[:, 1:], depth, T, K))
    assert auto_mask(minimum, identity).float().mean().item() > 0.7   # the moving camera keeps most pixels


def test_min_reprojection_ignores_sources_that_do_not_see_a_pixel():
    errors = torch.tensor([[[[0.5, 0.2]], [[0.1, 0.9]]]])        # [B=1, V=2, H=1, W=2]
    seen = torch.tensor([[[[True, True]], [[False, True]]]])
    minimum, any_seen = min_reprojection(errors, seen)
    assert minimum.flatten().tolist() == pytest.approx([0.5, 0.2])  # 0.1 is unseen: 0.5 wins at pixel 0
    assert any_seen.all()


def test_auto_mask_on_a_static_pair_masks_everything():
    g = torch.Generator().manual_seed(1)
    reference = torch.rand(1, 3, 24, 40, generator=g)
    sources = reference[:, None].repeat(1, 2, 1, 1, 1)            # the camera never moved
    K = torch.tensor([[FOCAL, 0, 19.5], [0, FOCAL, 11.5], [0, 0, 1.0]]).expand(1, 3, 3, 3)
    T = torch.eye(4).expand(1, 2, 4, 4)
    identity = identity_errors(reference, sources)
    for depth_m in (0.5, 2.0, 10.0):                               # any depth: warping cannot beat "no motion"
        minimum, _ = min_reprojection(*reprojection_errors(reference, sources, torch.full((1, 1, 24, 40), depth_m),
                                                           T, K))
        assert not auto_mask(minimum, identity).any()
    loss, kept = photometric_term(reference, sources, torch.full((1, 1, 24, 40), 2.0), T, K, identity)
    assert kept.item() == 0.0 and loss.item() == 0.0


def test_edge_aware_smoothness_known_values():
    depth = torch.full((1, 1, 4, 6), 2.0)
    flat = torch.full((1, 3, 4, 6), 0.5)
    assert edge_aware_smoothness(depth, flat).item() == 0.0            # constant depth is smooth
    depth[..., 3:] = 1.0                                                # inverse depth 0.5 | 1.0
    # d* = inverse / mean(0.75): one jump of 0.5/0.75 per row, 4 of the 4x5 horizontal differences.
    jump_mean = (0.5 / 0.75) * 4 / 20
    assert edge_aware_smoothness(depth, flat).item() == pytest.approx(jump_mean, rel=1e-5)
    edge = flat.clone()
    edge[..., 3:] = 1.5                                                 # an image edge where the depth jumps
    assert edge_aware_smoothness(depth, edge).item() == pytest.approx(jump_mean * math.exp(-1.0), rel=1e-5)


def test_validation_error_uses_every_seen_pixel():
    reference, sources, K, T = _shifted_pair()
    batch = {"images": torch.cat([reference[:, None], sources], 1), "intrinsics": K}
    exact = validation_photometric_error({"depth": torch.full((1, 1, 24, 40), DEPTH_M), "relative_pose": T}, batch)
    wrong = validation_photometric_error({"depth": torch.full((1, 1, 24, 40), 1.0), "relative_pose": T}, batch)
    assert exact < 0.05 < wrong
