"""Scene readers, resizing with consistent intrinsics, the DVMVS sample heuristics, and the synthetic dataset."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from riav_core import keyframes
from riav_core.geometry import resize_intrinsics
from riav_core.data.datasets import (
                                     SampleConfig,
                                     SceneDataset,
                                     SyntheticDataset,
                                     SyntheticDatasetConfig,
                                     crawl_subsequences,
                                     keyframe_samples,
                                     penalty_sources,
                                     pose_measures,
                                     read_scene,
                                     resize_depth,
                                     training_triplets,
                                     )


pytestmark = pytest.mark.usefixtures("single_torch_thread")

FX, FY, CX, CY = 60.0, 62.0, 37.3, 29.1
SRC_H, SRC_W = 64, 80


def _translation_trajectory(n: int, step_m: float) -> np.ndarray:
    """Camera sliding along world x by step_m per frame, no rotation."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * step_m
    return poses


def _blob_point_camera() -> np.ndarray:
    return np.array([0.2, -0.1, 2.0])


def _project(K: np.ndarray, point: np.ndarray) -> np.ndarray:
    p = K @ point
    return p[:2] / p[2]


def _write_scene(root: Path, n: int = 6) -> Path:
    """A tiny export: a Gaussian blob at a known sub-pixel spot, depth in mm with invalid zeros, poses, K."""
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    K = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
    u, v = _project(K, _blob_point_camera())
    ys, xs = np.mgrid[0:SRC_H, 0:SRC_W].astype(np.float64)
    blob = np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / (2 * 4.0**2))
    for i in range(n):
        image = np.zeros((SRC_H, SRC_W, 3), np.uint8)
        image[..., 1] = np.round(255 * blob).astype(np.uint8)  # green channel carries the blob
        image[..., 2] = 10 * i  # red (BGR index 2) encodes the frame index
        cv2.imwrite(str(root / "images" / f"{i:06d}.png"), image)
        depth_mm = np.full((SRC_H, SRC_W), 1000 + 100 * i, np.uint16)
        depth_mm[:, : SRC_W // 4] = 0  # invalid strip
        cv2.imwrite(str(root / "depth" / f"{i:06d}.png"), depth_mm)
    poses = _translation_trajectory(n, 0.05)
    np.savetxt(root / "poses.txt", poses.reshape(n, 16))
    np.savetxt(root / "K.txt", K)
    return root


def test_read_scene(tmp_path):
    scene = read_scene(_write_scene(tmp_path / "scene0000_00"))
    assert len(scene) == 6 and scene.depth_paths is not None
    assert scene.cam_to_world.shape == (6, 4, 4)
    np.testing.assert_allclose(scene.cam_to_world[3, 0, 3], 0.15)
    np.testing.assert_allclose(scene.K, [[FX, 0, CX], [0, FY, CY], [0, 0, 1]])


def test_read_scene_rejects_mismatched_poses(tmp_path):
    root = _write_scene(tmp_path / "s")
    np.savetxt(root / "poses.txt", _translation_trajectory(5, 0.05).reshape(5, 16))
    with pytest.raises(ValueError):
        read_scene(root)


def test_dataset_sample_full_resolution(tmp_path):
    root = _write_scene(tmp_path / "s")
    dataset = SceneDataset([root], SampleConfig(height=SRC_H, width=SRC_W), samples=[(0, 4, 1, 5)])
    sample = dataset[0]
    assert sample["images"].shape == (3, 3, SRC_H, SRC_W)
    assert sample["depth"].shape == (1, SRC_H, SRC_W)
    assert sample["intrinsics"].shape == (3, 3, 3) and sample["cam_to_world"].shape == (3, 4, 4)
    assert sample["frame_indices"].tolist() == [4, 1, 5]
    # Reference first: its depth (1.4 m), its colour code, its pose.
    assert torch.allclose(sample["depth"][0, :, SRC_W // 2], torch.tensor(1.4))
    assert (sample["depth"][0, :, : SRC_W // 4] == 0).all()
    assert torch.allclose(sample["images"][:, 0, 0, 0], torch.tensor([40.0, 10.0, 50.0]) / 255)
    assert torch.allclose(sample["cam_to_world"][:, 0, 3], torch.tensor([0.2, 0.05, 0.25]))
    assert 0 <= sample["images"].min() and sample["images"].max() <= 1


def test_resize_scales_intrinsics_to_the_pixels(tmp_path):
    """After resizing, the blob's centroid sits where the output K projects the 3-D point."""
    root = _write_scene(tmp_path / "s")
    out_h, out_w = SRC_H // 2, SRC_W // 2
    sample = SceneDataset([root], SampleConfig(height=out_h, width=out_w), samples=[(0, 0, 1, 2)])[0]
    K_out = sample["intrinsics"][0].double().numpy()
    np.testing.assert_allclose(K_out[0], [FX / 2, 0, (CX + 0.5) / 2 - 0.5], atol=1e-5)
    np.testing.assert_allclose(K_out[1], [0, FY / 2, (CY + 0.5) / 2 - 0.5], atol=1e-5)
    green = sample["images"][0, 1].double().numpy()
    ys, xs = np.mgrid[0:out_h, 0:out_w]
    centroid = np.array([(green * xs).sum(), (green * ys).sum()]) / green.sum()
    expected = _project(K_out, _blob_point_camera())
    assert np.abs(centroid - expected).max() < 0.08
    naive = _project(resize_intrinsics(np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1]]), (SRC_W, SRC_H), (out_w, out_h),
                                       pixel_centres=False), _blob_point_camera())
    assert np.abs(centroid - naive).max() > 0.2, "the DVMVS convention is a quarter pixel off at half size"
    # Depth is resized with nearest neighbour: only original values, invalid strip kept.
    depth = sample["depth"][0]
    assert set(np.unique(depth.numpy()).round(4).tolist()) <= {0.0, 1.0}
    assert (depth[:, : out_w // 4] == 0).all()


def test_resize_depth_never_blends():
    depth = np.zeros((6, 8), np.float32)
    depth[:, 4:] = 3.0
    up = resize_depth(depth, (12, 16))
    down = resize_depth(depth, (3, 4))
    assert set(np.unique(up).tolist()) <= {0.0, 3.0} and set(np.unique(down).tolist()) <= {0.0, 3.0}
    assert (up[:, :8] == 0).all() and (up[:, 8:] == 3).all()


def test_pose_measures_match_reference_formula():
    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (5, 1, 1))
    for i in range(5):
        poses[i, :3, :3] = cv2.Rodrigues(rng.normal(size=3) * 0.2)[0]
        poses[i, :3, 3] = rng.normal(size=3)
    combined, rotation, translation = pose_measures(poses[0], poses)
    for i in range(5):
        expected = keyframes.pose_distance(poses[0], poses[i])
        np.testing.assert_allclose([combined[i], rotation[i], translation[i]], expected, atol=1e-7)
    # 7.02 degrees of pure rotation is a combined distance of 0.100.
    turned = np.eye(4)
    turned[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(7.02), 0.0]))[0]
    assert abs(pose_measures(np.eye(4), turned[None])[0][0] - 0.100) < 1e-3


def test_crawler_on_a_sliding_camera():
    """5 cm per frame: pass 1 (window [0.125, 0.325] m, t >= 0.0625 m) links frames 3 apart at the earliest."""
    poses = _translation_trajectory(30, 0.05)
    chains = crawl_subsequences(poses, 3)
    assert chains[0] == [0, 3, 6]
    assert chains[1] == [3, 7, 10], "link (3, 6) is used, so the chain from 3 skips to 7"
    usage = np.bincount(np.concatenate(chains), minlength=30)
    assert usage.max() <= 2
    links = {(a, b) for c in chains for a, b in zip(c[:-1], c[1:])}
    assert len(links) == sum(len(c) - 1 for c in chains), "no link is used twice"
    for chain in chains:
        gaps = np.abs(np.diff(chain)) * 0.05
        assert ((gaps >= 0.125 * 0.666 - 1e-9) & (gaps <= 0.325 * 1.5 + 1e-9)).all()
    triplets = training_triplets(poses)
    assert triplets[0] == (3, 0, 6), "middle frame is the reference"
    assert len(triplets) == len(chains)


def test_crawler_needs_translation_and_valid_poses():
    spin = np.tile(np.eye(4), (20, 1, 1))
    for i in range(20):
        spin[i, :3, :3] = cv2.Rodrigues(np.array([0.0, 0.05 * i, 0.0]))[0]
    assert training_triplets(spin) == [], "pure rotation has no baseline"
    poses = _translation_trajectory(30, 0.05)
    poses[10] = np.nan
    assert all(10 not in chain for chain in crawl_subsequences(poses, 3))


def test_keyframe_samples_on_a_sliding_camera():
    """4 cm per frame: keyframes every 3 frames (>= 0.1); penalty prefers the two nearest-to-0.15 m keyframes."""
    rows = keyframe_samples(_translation_trajectory(20, 0.04), 2)
    assert rows[0] == (6, 0, 3), "the first prediction (frame 3) has one source and is dropped"
    assert rows[1] == (9, 3, 6)
    assert penalty_sources(_translation_trajectory(20, 0.04), 10, 2) == [6, 14]


def test_synthetic_dataset_items():
    config = SyntheticDatasetConfig(num_frames=90, samples_per_sequence=2, sample=SampleConfig(height=32, width=40))
    dataset = SyntheticDataset([0, 1], config)
    assert len(dataset) == 4
    item = dataset[1]
    assert item["images"].shape == (3, 3, 32, 40)
    assert item["depth"].shape == (1, 32, 40) and (item["depth"] > 0).all()
    assert item["intrinsics"].shape == (3, 3, 3) and item["cam_to_world"].shape == (3, 4, 4)
    poses = item["cam_to_world"].double().numpy()
    combined, _, translation = pose_measures(poses[0], poses[1:])
    assert (combined >= 0.125 * 0.666 - 1e-6).all() and (combined <= 0.325 * 1.5 + 1e-6).all()
    again = SyntheticDataset([0, 1], config)[1]
    assert torch.equal(item["images"], again["images"]) and torch.equal(item["frame_indices"], again["frame_indices"])


def test_keyframe_share_picks_test_time_samples_for_a_seeded_share_of_sequences():
    """keyframe_share=1: every item is a row of the DVMVS keyframe buffer (past sources, as the node picks
    them); 0: the crawler's triplets; 0.5: a fixed mix of both, the same on every build."""
    from riav_core.data import synthetic

    seeds = list(range(40, 52))

    def frames(share: float) -> dict[int, list[tuple[int, ...]]]:
        dataset = SyntheticDataset(seeds, SyntheticDatasetConfig(num_frames=90, samples_per_sequence=3,
                                                                 keyframe_share=share))
        chosen: dict[int, list[tuple[int, ...]]] = {}
        for index in range(len(dataset)):
            seed, picked = dataset.frames_for(index)
            chosen.setdefault(seed, []).append(tuple(picked))
        return chosen

    def test_time_rows(seed: int) -> set[tuple[int, ...]]:
        config = SyntheticDatasetConfig(num_frames=90)
        _, poses = synthetic.sequence_poses(seed, 90, config.fps, config.scene, config.trajectory)
        return set(keyframe_samples(poses.double().numpy(), 2))

    always, never, mixed = frames(1.0), frames(0.0), frames(0.5)
    rows = {seed: test_time_rows(seed) for seed in seeds}
    for seed in seeds:
        assert set(always[seed]) <= rows[seed]
        assert all(ref > max(sources) for ref, *sources in always[seed])        # sources from the past only
        triplets = set(training_triplets(synthetic.sequence_poses(seed, 90)[1].double().numpy()))
        assert set(never[seed]) <= triplets or not triplets
    like_test_time = [seed for seed in seeds if mixed[seed] == always[seed]]
    like_crawler = [seed for seed in seeds if mixed[seed] == never[seed]]
    assert sorted(like_test_time + like_crawler) == seeds and like_test_time and like_crawler
    assert frames(0.5) == mixed
    with pytest.raises(ValueError, match="keyframe_share"):
        SyntheticDatasetConfig(keyframe_share=1.5)


def test_keyframe_sample_share_reaches_the_synthetic_dataset_and_is_refused_for_scene_folders(tmp_path):
    from riav_core.train.trainer import TrainConfig, build_dataset

    assert build_dataset(TrainConfig(steps=16, keyframe_sample_share=0.5)).config.keyframe_share == 0.5
    with pytest.raises(ValueError, match="synthetic data only"):
        build_dataset(TrainConfig(data=str(tmp_path), keyframe_sample_share=0.5))
