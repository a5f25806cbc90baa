"""Posed RGB-D sequences: a scene, a trajectory, rendered frames and the noisy poses a consumer is given."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import torch
from torch import Tensor

from riav_core.data.synthetic.config import NoiseConfig, SceneConfig, TrajectoryConfig
from riav_core.data.synthetic.linalg import axis_angle_to_matrix
from riav_core.data.synthetic.raycast import render
from riav_core.data.synthetic.scene import Scene, make_scene
from riav_core.data.synthetic.trajectory import make_trajectory


@dataclass
class SyntheticSequence:
    """A rendered sequence. ``cam_to_world`` is the truth; ``cam_to_world_noisy`` is what a consumer gets."""

    images: Tensor  # [N,3,H,W] RGB in [0, 1]
    depths: Tensor  # [N,1,H,W] z-depth, metres, 0 = invalid
    cam_to_world: Tensor  # [N,4,4]
    cam_to_world_noisy: Tensor  # [N,4,4]
    K: Tensor  # [3,3] pixels
    fps: float
    scene: Scene = field(repr=False)


def default_intrinsics(height: int, width: int, fov_x_deg: float = 58.0) -> Tensor:
    """Square-pixel pinhole K [3,3] with the principal point at the image centre ((W-1)/2, (H-1)/2).

    58 degrees horizontally gives fx ~ 289 px at 320 wide, close to ScanNet's colour camera at that size.
    """
    focal = (width / 2.0) / math.tan(math.radians(fov_x_deg) / 2.0)
    return torch.tensor(
        [[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float32
    )


def perturb_poses(cam_to_world: Tensor, rotation_deg: float, translation_m: float, seed: int) -> Tensor:
    """Independent per-frame pose errors: R' = exp(w) R, c' = c + e, w ~ N(0, σ_R²), e ~ N(0, σ_t²) per axis."""
    g = torch.Generator().manual_seed(int(seed))
    n = cam_to_world.shape[0]
    rotvec = torch.randn(n, 3, generator=g, dtype=torch.float64) * math.radians(rotation_deg)
    offset = torch.randn(n, 3, generator=g, dtype=torch.float64) * translation_m
    noisy = cam_to_world.detach().cpu().double().clone()
    noisy[:, :3, :3] = axis_angle_to_matrix(rotvec) @ noisy[:, :3, :3]
    noisy[:, :3, 3] += offset
    return noisy.to(device=cam_to_world.device, dtype=cam_to_world.dtype)


def _derived_seed(seed: int, stream: int) -> int:
    """Independent, reproducible seeds for the scene, trajectory and noise streams of one sequence seed."""
    return (int(seed) * 1_000_003 + stream * 7_919) % (2**63 - 1)


def sequence_poses(
    seed: int,
    num_frames: int,
    fps: float = 30.0,
    scene_config: SceneConfig = SceneConfig(),
    trajectory_config: TrajectoryConfig = TrajectoryConfig(),
    device: torch.device | str = "cpu",
) -> tuple[Scene, Tensor]:
    """The scene and true camera-to-world poses [N,4,4] of sequence ``seed``, without rendering anything.

    Lets a training sampler choose frames from the trajectory first and render only those.
    """
    scene = make_scene(_derived_seed(seed, 1), scene_config, device)
    return scene, make_trajectory(scene, num_frames, _derived_seed(seed, 2), fps, trajectory_config)


def make_sequence(
    seed: int,
    num_frames: int,
    height: int = 256,
    width: int = 320,
    fps: float = 30.0,
    K: Tensor | None = None,
    scene_config: SceneConfig = SceneConfig(),
    trajectory_config: TrajectoryConfig = TrajectoryConfig(),
    noise: NoiseConfig = NoiseConfig(),
    device: torch.device | str = "cpu",
    views_per_batch: int = 8,
    frame_indices: Sequence[int] | None = None,
) -> SyntheticSequence:
    """Scene + trajectory + rendering in one call, deterministic per ``seed``.

    ``frame_indices`` renders only those frames of the ``num_frames``-long trajectory (and returns only their
    poses). Pose and pixel noise are drawn per frame index, so a frame looks the same whichever subset it
    is rendered in.
    """
    scene, cam_to_world = sequence_poses(seed, num_frames, fps, scene_config, trajectory_config, device)
    noisy = cam_to_world
    if noise.pose_rotation_deg > 0 or noise.pose_translation_m > 0:
        noisy = perturb_poses(cam_to_world, noise.pose_rotation_deg, noise.pose_translation_m, _derived_seed(seed, 4))
    indices = list(range(num_frames)) if frame_indices is None else [int(i) for i in frame_indices]
    index_tensor = torch.as_tensor(indices, dtype=torch.long, device=cam_to_world.device)
    cam_to_world, noisy = cam_to_world[index_tensor], noisy[index_tensor]
    K = default_intrinsics(height, width) if K is None else K.to(torch.float32)
    K = K.to(scene.device)
    images, depths = [], []
    for start in range(0, cam_to_world.shape[0], views_per_batch):
        frames = render(scene, cam_to_world[start : start + views_per_batch], K, height, width)
        images.append(frames["image"])
        depths.append(frames["depth"])
    images_t = torch.cat(images)
    if noise.image_std > 0:
        pixel_noise = torch.stack(
            [
                torch.randn(images_t.shape[1:], generator=torch.Generator().manual_seed(_derived_seed(seed, 1000 + i)))
                for i in indices
            ]
        )
        images_t = (images_t + noise.image_std * pixel_noise.to(images_t.device)).clamp(0.0, 1.0)
    return SyntheticSequence(
        images=images_t,
        depths=torch.cat(depths),
        cam_to_world=cam_to_world,
        cam_to_world_noisy=noisy.clone(),
        K=K,
        fps=fps,
        scene=scene,
    )
