"""Two training sources at a fixed share, one sample format, and noise on the given poses only."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from riav_core.data.mixing import SAMPLE_KEYS, MixedDataset, with_given_pose_noise
from riav_core.train.trainer import TrainConfig, build_dataset
from rgbd_folders import HEIGHT, WIDTH, K, write_folder


def _sample(tag: float, noisy: bool = False) -> dict[str, torch.Tensor]:
    poses = torch.eye(4).repeat(3, 1, 1)
    poses[:, 0, 3] = torch.tensor([0.0, 0.1, 0.2])
    sample = {"images": torch.full((3, 3, 4, 4), tag), "depth": torch.ones(1, 4, 4), "intrinsics": torch.eye(3).repeat(3, 1, 1),
              "cam_to_world": poses, "frame_indices": torch.tensor([0, 1, 2])}
    if noisy:
        sample["cam_to_world_noisy"] = poses + 1.0
    else:
        sample["scene_index"] = torch.tensor(7)   # a key only scene folders carry
    return sample


def _rotation_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    relative = a[:, :3, :3].transpose(1, 2) @ b[:, :3, :3]
    cos = ((relative.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.arccos(cos))


def test_the_share_and_the_order_of_the_two_sources():
    primary = [_sample(float(i), noisy=True) for i in range(6)]
    secondary = [_sample(100.0 + i) for i in range(2)]
    mixed = MixedDataset(primary, secondary, share=0.25)
    assert len(mixed) == 8                                  # 6 primary + 2 = a quarter of 8
    tags = [float(mixed[i]["images"][0, 0, 0, 0]) for i in range(len(mixed))]
    assert tags == [0, 1, 2, 3, 4, 5, 100, 101]
    assert len(MixedDataset(primary, secondary, share=0.5)) == 12   # secondary repeats to fill its half
    assert float(MixedDataset(primary, secondary, share=0.5)[11]["images"][0, 0, 0, 0]) == 101.0
    with pytest.raises(IndexError):
        mixed[8]
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="share"):
            MixedDataset(primary, secondary, share=bad)


def test_every_sample_has_one_key_set_so_sources_batch_together():
    mixed = MixedDataset([_sample(1.0, noisy=True)] * 3, [_sample(2.0)], share=0.5)
    assert all(tuple(mixed[i]) == SAMPLE_KEYS for i in range(len(mixed)))
    batch = next(iter(DataLoader(mixed, batch_size=len(mixed))))
    assert batch["images"].shape[0] == 6
    # primary keeps its own given poses; without noise the second source's given poses are its true ones
    assert torch.equal(mixed[0]["cam_to_world_noisy"], _sample(1.0)["cam_to_world"] + 1.0)
    assert torch.equal(mixed[5]["cam_to_world_noisy"], mixed[5]["cam_to_world"])


def test_given_pose_noise_has_the_asked_size_and_leaves_the_truth_alone():
    truth = _sample(0.0)["cam_to_world"].repeat(400, 1, 1)
    noisy = with_given_pose_noise({**_sample(0.0), "cam_to_world": truth}, 1.0, 0.02, seed=3)
    assert torch.equal(noisy["cam_to_world"], truth)
    angles = _rotation_deg(truth, noisy["cam_to_world_noisy"])
    # |w| of w ~ N(0, σ² I₃) is Maxwell distributed: mean σ·√(8/π) = 1.596σ
    assert abs(float(angles.mean()) - 1.596) < 0.1
    offsets = (noisy["cam_to_world_noisy"][:, :3, 3] - truth[:, :3, 3]).numpy()
    assert np.allclose(offsets.std(0), 0.02, rtol=0.12) and np.abs(offsets.mean(0)).max() < 0.004
    again = with_given_pose_noise({**_sample(0.0), "cam_to_world": truth}, 1.0, 0.02, seed=3)
    assert torch.equal(again["cam_to_world_noisy"], noisy["cam_to_world_noisy"])   # a seed, the same noise


def test_the_same_index_draws_the_same_noise_and_indices_differ():
    mixed = MixedDataset([_sample(1.0, noisy=True)], [_sample(2.0)], share=0.75, pose_noise=(1.0, 0.02), seed=5)
    first, second = mixed[1], mixed[2]
    assert torch.equal(first["cam_to_world_noisy"], mixed[1]["cam_to_world_noisy"])
    assert not torch.equal(first["cam_to_world_noisy"], second["cam_to_world_noisy"])
    assert float(_rotation_deg(first["cam_to_world"], first["cam_to_world_noisy"]).max()) > 0.05


def test_riav_train_mixes_a_registered_real_folder_into_synthetic_data(tmp_path):
    root = write_folder(tmp_path / "seq", count=30, step_m=0.06)
    registration = tmp_path / "registration.json"
    shifted = np.eye(4)
    shifted[0, 3] = 0.05
    registration.write_text(json.dumps({"color_K": K.tolist(), "depth_K": K.tolist(),
                                        "color_from_depth": shifted.tolist(), "color_size": [WIDTH, HEIGHT]}))
    config = TrainConfig(data="synthetic", real_data=f"rgbd_folder:{root}@0:20", real_share=0.5, steps=4,
                         height=64, width=96, registration=str(registration), pose_noise_rotation_deg=1.0,
                         pose_noise_translation_m=0.02, synthetic_frames=30)
    dataset = build_dataset(config)
    assert isinstance(dataset, MixedDataset) and dataset.secondary_count == dataset.primary_count
    real = dataset[dataset.primary_count]
    assert tuple(real) == SAMPLE_KEYS and real["images"].shape[-2:] == (64, 96)
    # the registration moved the colour camera 5 cm along x: its poses are the depth camera's, shifted back
    plain = build_dataset(TrainConfig(data=f"rgbd_folder:{root}@0:20", height=64, width=96))
    moved = real["cam_to_world"][0, :3, 3] - plain[0]["cam_to_world"][0, :3, 3]
    assert math.isclose(float(moved.norm()), 0.05, rel_tol=1e-3)
    translation_error = (real["cam_to_world_noisy"][:, :3, 3] - real["cam_to_world"][:, :3, 3]).norm(dim=-1)
    assert float(translation_error.max()) > 0.002


def test_real_data_and_its_share_come_together():
    with pytest.raises(ValueError, match="real_share"):
        TrainConfig(real_data="rgbd_folder:/somewhere")
    with pytest.raises(ValueError, match="real_share"):
        TrainConfig(real_share=0.3)
    with pytest.raises(ValueError, match="not synthetic"):
        build_dataset(TrainConfig(real_data="synthetic", real_share=0.3, steps=2, synthetic_frames=30))
