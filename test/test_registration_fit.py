"""Colour intrinsics and depth-to-colour offset fitted by photometric reprojection (riav_core.data.registration_fit).

The synthetic rig: the renderer's camera is the depth camera (fx 146.25 at 160x120, i.e. 585 at 640x480); the
colour image is the same room rendered from ``depth pose @ inv(color_from_depth)`` with a shorter focal length
(131.25, i.e. 525) and the camera 25 mm to the side. The fit starts from the depth camera's K and no offset.
"""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from riav_core.data import synthetic
from rgbd_folders import write_folder
from riav_core.data.registration_fit import (FitConfig, PairConfig, RegistrationFrames, choose_pairs, fit_registration,
                                             main, pair_loss, write_fit)
from riav_core.data.rgbd_folder import (CameraRegistration, RgbdFolderError, read_registration, read_rgbd_folder,
                                        registration_to_dict)

WIDTH, HEIGHT = 160, 120
DEPTH_K = np.array([[146.25, 0.0, 79.5], [0.0, 146.25, 59.5], [0.0, 0.0, 1.0]])
COLOR_K = np.array([[131.25, 0.0, 79.5], [0.0, 131.25, 59.5], [0.0, 0.0, 1.0]])
SUPERSAMPLING = 2  # colour rendered at twice the size and area-averaged, as a camera integrates over a pixel


def _color_from_depth() -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = synthetic.axis_angle_to_matrix(torch.tensor([0.004, -0.006, 0.003], dtype=torch.float64)).numpy()
    M[:3, 3] = (-0.025, 0.004, -0.006)
    return M


@pytest.fixture(scope="module")
def rig():
    """Frames of 13 pairs with enough turn or travel, rendered as depth (depth camera) and gray (colour camera)."""
    scene, poses = synthetic.sequence_poses(seed=3, num_frames=400,
                                            scene_config=synthetic.SceneConfig(low_texture_prob=0.0))
    poses = poses.double()
    chosen = choose_pairs(poses.numpy(), 24, PairConfig(min_translation_m=0.5, min_rotation_deg=25.0, max_gap=90))
    frames = sorted({k for pair in chosen for k in pair})
    position = {k: n for n, k in enumerate(frames)}
    depth_poses = poses[frames]
    color_poses = depth_poses @ torch.from_numpy(np.linalg.inv(_color_from_depth()))
    depth = synthetic.render(scene, depth_poses.float(), torch.from_numpy(DEPTH_K).float(), HEIGHT, WIDTH)["depth"]
    big_K = COLOR_K.copy()
    big_K[:2, :2] *= SUPERSAMPLING
    big_K[:2, 2] = (COLOR_K[:2, 2] + 0.5) * SUPERSAMPLING - 0.5
    colour = synthetic.render(scene, color_poses.float(), torch.from_numpy(big_K).float(),
                              HEIGHT * SUPERSAMPLING, WIDTH * SUPERSAMPLING)["image"]
    gray = (colour * torch.tensor([0.299, 0.587, 0.114])[None, :, None, None]).sum(1).numpy()
    gray = np.stack([cv2.resize(g, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA) for g in gray])
    data = RegistrationFrames(gray, depth[:, 0].numpy(), depth_poses.numpy(), DEPTH_K)
    return data, [(position[i], position[j]) for i, j in chosen]


FAST = FitConfig(scale=1, points_per_pair=4000, stages=((3.0, 100), (1.5, 100), (0.7, 100)), refine_iterations=60)


def test_choose_pairs_takes_the_first_frame_that_moved_enough():
    poses = np.tile(np.eye(4), (10, 1, 1))
    poses[:, 0, 3] = np.arange(10) * 0.04  # 4 cm per frame along x, no turn
    assert choose_pairs(poses, 3, PairConfig(min_translation_m=0.1, min_rotation_deg=90.0, max_gap=5)) == [
        (0, 3), (4, 7)]  # the pair from frame 8 would need frame 11: there is none
    turned = poses.copy()
    turned[5, :3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(20.0), 0.0]))[0]
    assert choose_pairs(turned, 1, PairConfig(min_translation_m=1.0, min_rotation_deg=15.0, max_gap=9)) == [(0, 5)]


def test_fit_recovers_colour_focal_length_and_offset(rig):
    data, pairs = rig
    truth = _color_from_depth()
    result = fit_registration(data, pairs, DEPTH_K, None, FAST)
    fitted = result.registration
    # Starting 11 % off (146.25 vs 131.25) and 26 mm away from the true offset.
    assert fitted.color_K[0, 0] == pytest.approx(131.25, rel=0.01)
    assert fitted.color_K[1, 1] == pytest.approx(131.25, rel=0.01)
    np.testing.assert_allclose(fitted.color_K[:2, 2], COLOR_K[:2, 2])  # principal point fixed by default
    np.testing.assert_allclose(fitted.color_from_depth[:3, 3], truth[:3, 3], atol=0.005)
    assert result.loss_after < 0.3 * result.loss_before
    assert fitted.color_size == (WIDTH, HEIGHT)
    np.testing.assert_array_equal(fitted.depth_K, DEPTH_K)


def test_true_registration_scores_better_than_the_depth_intrinsics(rig):
    data, pairs = rig
    truth = CameraRegistration(color_K=COLOR_K, depth_K=DEPTH_K, color_from_depth=_color_from_depth())
    unregistered = CameraRegistration(color_K=DEPTH_K, depth_K=DEPTH_K, color_from_depth=np.eye(4))
    assert pair_loss(data, pairs, truth, FAST) < 0.3 * pair_loss(data, pairs, unregistered, FAST)


def test_registration_json_round_trip(tmp_path):
    registration = CameraRegistration(color_K=COLOR_K, depth_K=DEPTH_K, color_from_depth=_color_from_depth(),
                                      color_size=(640, 480))
    path = write_fit(tmp_path / "registration.json", {**registration_to_dict(registration), "fit": {"pairs": [[0, 9]]}})
    back = read_registration(path)
    np.testing.assert_array_equal(back.color_K, COLOR_K)
    np.testing.assert_array_equal(back.depth_K, DEPTH_K)
    np.testing.assert_array_equal(back.color_from_depth, _color_from_depth())
    assert back.color_size == (640, 480)
    assert json.loads(path.read_text())["fit"]["pairs"] == [[0, 9]]


@pytest.mark.parametrize("record, message", [
    ({"color_K": COLOR_K.tolist(), "depth_K": DEPTH_K.tolist()}, "lacks color_from_depth"),
    ({"color_K": "x" * 500, "depth_K": DEPTH_K.tolist(), "color_from_depth": np.eye(4).tolist()}, "numeric"),
    ({"color_K": COLOR_K.tolist(), "depth_K": DEPTH_K.tolist(), "color_from_depth": np.diag([2, 1, 1, 1.0]).tolist()},
     "not rigid"),
    ({"color_K": COLOR_K.tolist(), "depth_K": DEPTH_K.tolist(), "color_from_depth": np.eye(4).tolist(),
      "color_size": [640, "x" * 500]}, "color_size"),
    ([1, 2], "JSON object"),
])
def test_unusable_registration_files_are_refused_naming_the_file(tmp_path, record, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(record))
    with pytest.raises(RgbdFolderError, match=message) as err:
        read_registration(path)
    assert str(path) in str(err.value) and len(str(err.value)) < 400 + len(str(path))


def test_registered_folder_gives_colour_camera_poses_and_intrinsics(tmp_path):
    root = write_folder(tmp_path / "scene", count=3)
    registration = CameraRegistration(color_K=COLOR_K, depth_K=DEPTH_K, color_from_depth=_color_from_depth())
    plain = read_rgbd_folder(root, repeats=None)
    registered = read_rgbd_folder(root, repeats=None, registration=registration)
    # colour camera-to-world = depth camera-to-world @ inv(color_from_depth); its centre is the depth centre
    # plus the colour camera's position in depth coordinates, -R^T t
    R, t = _color_from_depth()[:3, :3], _color_from_depth()[:3, 3]
    for depth_pose, color_pose in zip(plain.cam_to_world, registered.cam_to_world):
        np.testing.assert_allclose(color_pose[:3, 3], depth_pose[:3, 3] + depth_pose[:3, :3] @ (-R.T @ t), atol=1e-12)
        np.testing.assert_allclose(color_pose[:3, :3], depth_pose[:3, :3] @ R.T, atol=1e-12)
    np.testing.assert_array_equal(registered.K, COLOR_K)


def test_command_writes_the_registration_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "registration.json"
    out.write_text("mine")
    with pytest.raises(SystemExit, match="exists"):
        main([str(tmp_path / "nowhere"), "-o", str(out)])
    assert out.read_text() == "mine"
    with pytest.raises(SystemExit, match="is not a folder"):
        main([str(tmp_path / "nowhere"), "-o", str(tmp_path / "other.json")])
    assert not (tmp_path / "other.json").exists()


def test_scene_benchmark_scores_registered_depth_from_colour_camera_poses(tmp_path):
    from riav_core.evaluation.datasets_eval import DatasetEvalConfig, SceneBenchmark
    from rgbd_folders import HEIGHT as H, K, WIDTH as W, depth_mm, pose

    root = write_folder(tmp_path / "seq", count=30, step_m=0.06)
    M = np.eye(4)
    M[0, 3] = -0.025  # the colour camera 25 mm along +x of the depth camera
    colour_K = K.copy()
    colour_K[0, 0] = colour_K[1, 1] = 36.0
    registration = CameraRegistration(color_K=colour_K, depth_K=K, color_from_depth=M)
    scenes = SceneBenchmark(root, DatasetEvalConfig(height=H, width=W), registration=registration)
    assert len(scenes) >= 1
    for sample in scenes:
        expected_pose = pose(sample.reference * 0.06, 0.3 * sample.reference)
        expected_pose[:3, 3] += expected_pose[:3, :3] @ np.array([0.025, 0.0, 0.0])
        np.testing.assert_allclose(sample.cam_to_world[0, 0].numpy(), expected_pose, atol=1e-6)
        np.testing.assert_allclose(sample.intrinsics[0, 0].numpy(), colour_K, atol=1e-5)
        from riav_core.data.rgbd_folder import register_depth

        expected_depth = register_depth(depth_mm(sample.reference) / np.float32(1000.0), registration)
        np.testing.assert_array_equal(sample.depth[0, 0].numpy(), expected_depth)


def test_riav_eval_refuses_a_registration_without_data(tmp_path):
    from riav_core.evaluation import cli

    with pytest.raises(SystemExit, match="--registration applies to --data only"):
        cli.main(["--registration", str(tmp_path / "r.json"), "--methods", "plane_sweep", "--quiet"])
