"""Known-answer geometry: plane bins, plane-induced warps, rotations, pose composition, index upsampling."""
from __future__ import annotations

import math

import pytest
import torch

from riav_core.model.depth_head import convex_upsample, sample_bins
from riav_core.geometry import (affine_inverse, axis_angle_to_matrix, inverse_depth_bins, pose_from_axis_angle,
                                project_to_grid, projection_matrices, relative_poses)


def intrinsics(fx=72.2, fy=77.0, cx=39.9, cy=31.9) -> torch.Tensor:
    return torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def to_pixels(grid: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Undo the (x − W/2)/(W/2) normalisation of `project_to_grid`."""
    return torch.stack([grid[..., 0] * width / 2 + width / 2, grid[..., 1] * height / 2 + height / 2], -1)


def test_bins_closed_form_and_endpoints():
    bins = inverse_depth_bins(0.25, 20.0, 64)
    assert bins[0].item() == pytest.approx(0.25, abs=1e-7) and bins[-1].item() == pytest.approx(20.0, rel=1e-6)
    inv = 1.0 / bins.double()
    assert torch.allclose(inv[1:] - inv[:-1], torch.full((63,), (1 / 20 - 1 / 0.25) / 63, dtype=torch.float64),
                          atol=1e-5)
    assert bool((bins[1:] > bins[:-1]).all())                       # near to far
    assert inverse_depth_bins(0.25, 20.0, 256)[128].item() == pytest.approx(0.4957, abs=1e-4)


def test_bins_match_fixture(golden_dir):
    it = torch.load(golden_dir / "parity_base_dev.pt", weights_only=True)["intermediates"]
    assert torch.allclose(inverse_depth_bins(0.25, 20.0, 64), it["depth_bins"][0], rtol=1e-6, atol=1e-6)
    assert torch.allclose(inverse_depth_bins(0.25, 20.0, 256), it["depth_bins_up"][0], rtol=1e-6, atol=1e-6)


def test_fronto_parallel_plane_warps_exactly():
    """A camera shifted by b along x sees a plane at depth Z shifted by fx·b/Z pixels, at every pixel."""
    K, h, w, b, Z = intrinsics(), 16, 20, 0.2, 2.5
    T = torch.eye(4)
    T[0, 3] = -b                                      # source camera at +b: P_src = P_ref − b
    P = projection_matrices(K[None], T[None], K[None])
    grid = project_to_grid(P, torch.full((1, 1, h * w), Z), h, w)
    pix = to_pixels(grid, h, w).view(h, w, 2)
    xs, ys = torch.meshgrid(torch.arange(w, dtype=torch.float32), torch.arange(h, dtype=torch.float32),
                            indexing="xy")
    shift = K[0, 0] * b / Z
    inside = (xs - shift >= 0)
    assert torch.allclose(pix[..., 0][inside], (xs - shift)[inside], atol=1e-4)
    assert torch.allclose(pix[..., 1][inside], ys[inside], atol=1e-4)
    assert bool((grid.view(h, w, 2)[~inside] == 2).all())   # left the image: marked as padding


def test_slanted_plane_matches_homography():
    """Points on a plane nᵀX = d map through H = K (R − t nᵀ / d) K⁻¹ (general pose)."""
    K, h, w = intrinsics(), 16, 20
    T = pose_from_axis_angle(torch.tensor([0.02, -0.05, 0.01]), torch.tensor([0.1, -0.03, 0.05]))
    n, d = torch.tensor([0.0, 0.3, 1.0]) / math.sqrt(1.09), 2.0
    pix = torch.stack(torch.meshgrid(torch.arange(w, dtype=torch.float32), torch.arange(h, dtype=torch.float32),
                                     indexing="xy"), -1).reshape(-1, 2)
    rays = torch.linalg.inv(K) @ torch.cat([pix, torch.ones(h * w, 1)], 1).T
    depth = d / (n @ rays)                            # z-depth of the plane along each ray
    grid = project_to_grid(projection_matrices(K[None], T[None], K[None]), depth.view(1, 1, -1), h, w)
    H = K @ (T[:3, :3] + torch.outer(T[:3, 3], n) / d) @ torch.linalg.inv(K)
    expected = H @ torch.cat([pix, torch.ones(h * w, 1)], 1).T
    expected = (expected[:2] / expected[2]).T
    got = to_pixels(grid, h, w).view(-1, 2)
    inside = (grid.view(-1, 2) != 2).all(-1)
    assert inside.sum() > 0.5 * h * w
    assert torch.allclose(got[inside], expected[inside], atol=2e-3)


def test_pure_rotation_warp_is_depth_independent():
    K, h, w = intrinsics(), 16, 20
    T = pose_from_axis_angle(torch.tensor([0.01, 0.03, -0.02]), torch.zeros(3))
    depths = torch.tensor([0.3, 1.0, 5.0, 20.0]).view(1, 4, 1).expand(1, 4, h * w)
    grid = project_to_grid(projection_matrices(K[None], T[None], K[None]), depths, h, w)
    assert torch.allclose(grid[:, 0], grid[:, 1], atol=1e-5) and torch.allclose(grid[:, 0], grid[:, 3], atol=1e-5)


def test_rodrigues_known_rotation_and_orthonormality():
    R = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2]))
    assert torch.allclose(R @ torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 1.0, 0]), atol=1e-6)
    vecs = torch.randn(50, 3, generator=torch.Generator().manual_seed(0))
    Rs = axis_angle_to_matrix(vecs)
    assert torch.allclose(Rs @ Rs.transpose(-1, -2), torch.eye(3).expand(50, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(Rs), torch.ones(50), atol=1e-5)
    # rotation angle equals the vector norm (mod 2π)
    angle = torch.arccos(((Rs.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    expected = vecs.norm(dim=-1) % (2 * math.pi)
    expected = torch.minimum(expected, 2 * math.pi - expected)
    assert torch.allclose(angle, expected, atol=1e-3)


def test_relative_pose_maps_reference_points_into_source():
    g = torch.Generator().manual_seed(1)
    c2w = pose_from_axis_angle(torch.randn(1, 3, 3, generator=g) * 0.3, torch.randn(1, 3, 3, generator=g))
    T = relative_poses(c2w)                                             # [1,2,4,4]
    p_ref = torch.tensor([0.3, -0.2, 2.0, 1.0])
    p_world = c2w[0, 0] @ p_ref
    for j in range(2):
        assert torch.allclose(T[0, j] @ p_ref, torch.linalg.inv(c2w[0, j + 1]) @ p_world, atol=1e-5)


def test_sample_bins_is_linear_with_zero_padding():
    bins = torch.tensor([1.0, 2.0, 4.0])
    pos = torch.tensor([0.0, 0.5, 1.25, 2.0, -0.5, 2.5, -1.5, 3.5])
    assert torch.allclose(sample_bins(bins, pos), torch.tensor([1.0, 1.5, 2.5, 4.0, 0.5, 2.0, 0.0, 0.0]))


def test_convex_upsampling_maps_coarse_to_fine_units_with_zero_padding():
    index = torch.full((1, 1, 4, 5), 10.0)
    up = convex_upsample(index, torch.zeros(1, 144, 4, 5))
    assert up.shape == (1, 1, 16, 20)
    assert torch.allclose(up[..., 4:12, 4:16], torch.full((8, 12), 40.0))          # interior: exactly 4θ
    assert torch.allclose(up[..., 0, 4:16], torch.full((12,), 40.0 * 6 / 9))        # top border: 3 zero taps
    assert torch.allclose(up[..., 0, 0], torch.tensor(40.0 * 4 / 9))                # corner: 5 zero taps


def test_affine_inverse_known_answers():
    # 90° about z, then translate by (1, 2, 3): the inverse rotates by −90° and translates by −Rᵀt.
    M = torch.tensor([[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]])
    expected = torch.tensor([[0.0, 1.0, 0.0, -2.0], [-1.0, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, -3.0],
                             [0.0, 0.0, 0.0, 1.0]])
    assert torch.allclose(affine_inverse(M), expected, atol=1e-7)
    # A pinhole matrix with skew (not orthonormal): [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
    fx, s, cx, fy, cy = 500.0, 2.0, 320.0, 400.0, 240.0
    K = torch.tensor([[fx, s, cx, 0.0], [0.0, fy, cy, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    K_inv = torch.tensor([[1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy), 0.0],
                          [0.0, 1 / fy, -cy / fy, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    assert torch.allclose(affine_inverse(K[None, None]), K_inv[None, None], rtol=1e-6, atol=1e-9)
