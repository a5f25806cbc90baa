"""Synthetic renderer: exact geometry (depth agrees with poses and K), determinism, variety, noise bookkeeping."""
from __future__ import annotations

import math

import pytest
import torch

from riav_core.data.synthetic import (
                                      NoiseConfig,
                                      SceneConfig,
                                      TrajectoryConfig,
                                      cast_rays,
                                      clearance,
                                      default_intrinsics,
                                      make_scene,
                                      make_sequence,
                                      make_trajectory,
                                      render,
                                      )


pytestmark = pytest.mark.usefixtures("single_torch_thread")

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
H, W = 48, 64


@pytest.fixture(scope="module")
def sequence():
    return make_sequence(seed=3, num_frames=40, height=H, width=W, frame_indices=[0, 20, 39])


def _project(points_world: torch.Tensor, cam_to_world: torch.Tensor, K: torch.Tensor):
    """World points [P,3] -> pixel coordinates [P,2] and z-depth [P] in the given camera."""
    R, c = cam_to_world[:3, :3], cam_to_world[:3, 3]
    cam = (points_world - c) @ R  # R^T (X - c) with row vectors
    pix = cam @ K.T
    return pix[:, :2] / pix[:, 2:3], cam[:, 2]


def _backproject(depth: torch.Tensor, cam_to_world: torch.Tensor, K: torch.Tensor):
    """Depth [H,W] -> world points [P,3] of the valid pixels."""
    h, w = depth.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    valid = depth > 0
    pix = torch.stack([xs[valid], ys[valid], torch.ones_like(xs[valid])], dim=-1)
    cam = (pix @ torch.linalg.inv(K).T) * depth[valid][:, None]
    return cam @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]


def test_depth_consistent_with_poses_exact_rays(sequence):
    """Reproject view A's depth into view B; casting B's ray through the projection hits the same point
    (agreement 1e-3 relative) unless something nearer occludes it, and never hits anything farther."""
    K = sequence.K
    points = _backproject(sequence.depths[0, 0], sequence.cam_to_world[0], K)
    pixels, z_b = _project(points, sequence.cam_to_world[2], K)
    inside = (z_b > 0.05) & (pixels[:, 0] >= 0) & (pixels[:, 0] <= W - 1) & (pixels[:, 1] >= 0) & (pixels[:, 1] <= H - 1)
    assert inside.float().mean() > 0.3, "views should overlap"
    pose_b = sequence.cam_to_world[2]
    dirs = torch.cat([pixels[inside], torch.ones_like(pixels[inside][:, :1])], dim=-1) @ torch.linalg.inv(K).T
    t, _ = cast_rays(sequence.scene, pose_b[:3, 3].expand(dirs.shape[0], 3).contiguous(), dirs @ pose_b[:3, :3].T)
    rel = (t - z_b[inside]) / z_b[inside]
    visible = rel.abs() < 1e-3
    assert visible.float().mean() > 0.7
    assert (rel < 1e-3).all(), "a reprojected surface point must never be behind what view B sees"


def test_depth_consistent_with_rendered_depth_map(sequence):
    """The same check against view B's rendered depth map, read bilinearly at the projected pixels (looser,
    since depth is not linear across a pixel and edges mix surfaces)."""
    K = sequence.K
    points = _backproject(sequence.depths[0, 0], sequence.cam_to_world[0], K)
    pixels, z_b = _project(points, sequence.cam_to_world[1], K)
    inside = (z_b > 0.05) & (pixels[:, 0] >= 0) & (pixels[:, 0] <= W - 1) & (pixels[:, 1] >= 0) & (pixels[:, 1] <= H - 1)
    grid = (pixels[inside] / torch.tensor([W - 1, H - 1]) * 2 - 1).view(1, 1, -1, 2)
    d_b = torch.nn.functional.grid_sample(sequence.depths[1:2], grid, align_corners=True).view(-1)
    rel = ((d_b - z_b[inside]) / z_b[inside]).abs()
    assert (rel < 5e-3).float().mean() > 0.6
    assert rel.median() < 2e-3


def test_fronto_parallel_wall_has_constant_depth():
    """An empty room seen square-on: every pixel on the far wall has z-depth = distance to the wall."""
    empty = SceneConfig(num_boxes=(0, 0), num_slanted_planes=(0, 0), num_poles=(0, 0), num_wall_panels=(0, 0), num_spheres=(0, 0))
    scene = make_scene(0, empty)
    size = scene.room_max
    centre = torch.tensor([float(size[0]) / 2 - 0.3, float(size[1]) / 2, float(size[2]) / 2])
    pose = torch.eye(4)
    pose[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # right=-y, down=-z, fwd=+x
    pose[:3, 3] = centre
    out = render(scene, pose, default_intrinsics(H, W, fov_x_deg=40.0), H, W)
    expected = float(size[0]) - float(centre[0])
    middle = out["depth"][0, 0, H // 4 : 3 * H // 4, W // 4 : 3 * W // 4]
    torch.testing.assert_close(middle, torch.full_like(middle, expected), rtol=1e-5, atol=1e-5)
    assert out["image"].shape == (1, 3, H, W)


def test_deterministic_per_seed():
    a = make_sequence(seed=11, num_frames=10, height=H, width=W, frame_indices=[0, 9])
    b = make_sequence(seed=11, num_frames=10, height=H, width=W, frame_indices=[0, 9])
    assert torch.equal(a.images, b.images)
    assert torch.equal(a.depths, b.depths)
    assert torch.equal(a.cam_to_world, b.cam_to_world)


def test_textures_differ_between_seeds():
    a, b = make_scene(1), make_scene(2)
    assert not torch.allclose(a.materials.color_a[:6], b.materials.color_a[:6])
    # Same camera in both rooms (same relative place): the images differ, geometry aside.
    images = []
    for scene in (a, b):
        pose = make_trajectory(scene, 1, seed=0)
        images.append(render(scene, pose, default_intrinsics(H, W), H, W)["image"])
    assert (images[0] - images[1]).abs().mean() > 0.05


def test_images_have_texture_and_depth_range(sequence):
    assert sequence.images.min() >= 0 and sequence.images.max() <= 1
    grey = sequence.images.mean(dim=1)
    assert grey.std() > 0.05
    depth = sequence.depths[sequence.depths > 0]
    assert (sequence.depths > 0).all(), "rays from inside a closed room always hit something"
    assert 0.2 < depth.min() and depth.max() < 12.0


def test_trajectory_is_smooth_and_stays_in_free_space():
    scene = make_scene(5)
    for config in (TrajectoryConfig(), TrajectoryConfig.robot()):
        poses = make_trajectory(scene, 120, seed=7, fps=30.0, config=config).double()
        R = poses[:, :3, :3]
        torch.testing.assert_close(R.transpose(1, 2) @ R, torch.eye(3, dtype=torch.float64).expand_as(R), atol=1e-5, rtol=0)
        assert torch.allclose(torch.linalg.det(R), torch.ones(120, dtype=torch.float64), atol=1e-5)
        centres = poses[:, :3, 3]
        to_wall, to_object = clearance(scene, centres)
        assert (to_wall > 0.25).all() and (to_object > 0.2).all()
        step = (centres[1:] - centres[:-1]).norm(dim=-1)
        assert step.max() < 0.05, "at 30 fps a walking camera moves a few cm per frame at most"
        assert step.sum() > 0.2, "the camera does move"
        rel = R[:-1].transpose(1, 2) @ R[1:]
        angle = torch.acos(((rel.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1))
        assert math.degrees(float(angle.max())) < 30.0


def test_pose_noise_is_separate_and_sized():
    clean = make_sequence(seed=4, num_frames=30, height=16, width=20, frame_indices=[0, 29])
    noisy = make_sequence(
        seed=4, num_frames=30, height=16, width=20, frame_indices=[0, 29],
        noise=NoiseConfig(pose_rotation_deg=1.0, pose_translation_m=0.02, image_std=0.02),
    )
    assert torch.equal(clean.cam_to_world, noisy.cam_to_world), "true poses are unaffected by noise"
    assert torch.equal(clean.cam_to_world, clean.cam_to_world_noisy)
    offset = (noisy.cam_to_world_noisy[:, :3, 3] - noisy.cam_to_world[:, :3, 3]).norm(dim=-1)
    assert (offset > 1e-4).all() and (offset < 0.15).all()
    rel = noisy.cam_to_world[:, :3, :3].transpose(1, 2) @ noisy.cam_to_world_noisy[:, :3, :3]
    angle = torch.acos(((rel.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1))
    assert (angle > 1e-4).all() and (angle < math.radians(6)).all()
    residual = noisy.images - clean.images
    assert 0.01 < float(residual.std()) < 0.03
    assert torch.equal(clean.depths, noisy.depths)


def test_subset_rendering_matches_full_sequence():
    full = make_sequence(seed=8, num_frames=6, height=16, width=20, noise=NoiseConfig(image_std=0.01, pose_translation_m=0.01))
    part = make_sequence(seed=8, num_frames=6, height=16, width=20, frame_indices=[4, 1], noise=NoiseConfig(image_std=0.01, pose_translation_m=0.01))
    torch.testing.assert_close(part.images, full.images[[4, 1]])
    torch.testing.assert_close(part.cam_to_world_noisy, full.cam_to_world_noisy[[4, 1]])


@pytest.mark.parametrize("device", DEVICES)
def test_batched_render_matches_single_views(device):
    scene = make_scene(9, device=device)
    poses = make_trajectory(scene, 3, seed=1)
    K = default_intrinsics(H, W)
    batch = render(scene, poses, K, H, W)
    single = render(scene, poses[2], K, H, W)
    assert batch["depth"].device.type == device
    torch.testing.assert_close(batch["depth"][2:], single["depth"])
    torch.testing.assert_close(batch["image"][2:], single["image"])


def test_culled_rendering_matches_all_pairs_ray_casting():
    """render() tests each primitive only inside its screen rectangle; cast_rays() tests all rays against all."""
    scene = make_scene(12)
    pose = make_trajectory(scene, 1, seed=3)
    K = default_intrinsics(H, W)
    frames = render(scene, pose, K, H, W)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    dirs = torch.stack([xs, ys, torch.ones_like(xs)], dim=-1).reshape(-1, 3) @ torch.linalg.inv(K).T @ pose[0, :3, :3].T
    t, rgb = cast_rays(scene, pose[0, :3, 3].expand_as(dirs).contiguous(), dirs)
    torch.testing.assert_close(frames["depth"].reshape(-1), t, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(frames["image"][0].permute(1, 2, 0).reshape(-1, 3), rgb, rtol=1e-4, atol=1e-4)
    unculled = render(scene, pose, K, H, W, culled=False)
    torch.testing.assert_close(unculled["depth"], frames["depth"], rtol=1e-5, atol=1e-5)
