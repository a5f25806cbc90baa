"""frame-NNNNNN RGB-D folders: discovery, repeats, invalid depth, bad poses, frame ranges, registration warp,
and the training / evaluation entries that read them."""
from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from riav_core.data import datasets
from riav_core.data.rgbd_folder import (CameraRegistration, FrameRange, RepeatConfig, RgbdFolderError, is_rgbd_folder,
                                        parse_frame_range, read_rgbd_folder, register_depth)
from rgbd_folders import CX, CY, FX, HEIGHT, WIDTH, K, colour, depth_mm, pose, write_folder


def test_frames_are_sorted_repeats_skipped_and_values_exact(tmp_path):
    root = write_folder(tmp_path / "seq", count=6, repeat_of={3: 2})
    folder = read_rgbd_folder(root)
    assert folder.frame_numbers == (0, 1, 2, 4, 5)
    assert folder.skipped_repeats == (3,)
    assert [p.name for p in folder.color_paths] == [f"frame-{i:06d}.color.png" for i in (0, 1, 2, 4, 5)]
    np.testing.assert_array_equal(folder.K, K)
    np.testing.assert_allclose(folder.cam_to_world[3], pose(4 * 0.04, 1.2), atol=1e-12)  # frame 4's pose
    depth = folder.load_depth(3)  # kept frame 4
    expected = depth_mm(4).astype(np.float32) / 1000.0
    np.testing.assert_array_equal(depth, expected)
    assert np.all(depth[:5, :7] == 0) and np.all(depth[5:] > 1.1)  # invalid stays invalid (0), no fill-in
    assert len(read_rgbd_folder(root, repeats=None)) == 6


def test_near_identical_colour_is_a_repeat_within_the_tolerance(tmp_path):
    root = write_folder(tmp_path / "seq", count=4)
    almost = colour(1).astype(np.int16)
    almost[almost < 200] += 1  # 78 % of the values one level up (mean 0.78): the same picture, re-encoded
    cv2.imwrite(str(root / "frame-000002.color.png"), np.clip(almost, 0, 255).astype(np.uint8))
    assert read_rgbd_folder(root).skipped_repeats == (2,)
    assert read_rgbd_folder(root, repeats=RepeatConfig(color_tolerance=None)).skipped_repeats == ()
    assert read_rgbd_folder(root, repeats=RepeatConfig(color_tolerance=0.01)).skipped_repeats == ()


def test_a_stale_depth_file_is_a_repeat_unless_disabled(tmp_path):
    root = write_folder(tmp_path / "seq", count=4)
    shutil.copyfile(root / "frame-000000.depth.png", root / "frame-000001.depth.png")
    assert read_rgbd_folder(root).skipped_repeats == (1,)
    assert read_rgbd_folder(root, repeats=RepeatConfig(depth=False)).skipped_repeats == ()


@pytest.mark.parametrize("text, problem", [
    ("2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n", "not orthonormal"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n", "NaN or inf"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "needs 16 numbers"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n1 0 0 1\n", "last row"),
    ("one two\n", "cannot read"),
])
def test_a_bad_pose_is_an_error_naming_the_file(tmp_path, text, problem):
    root = write_folder(tmp_path / "seq", count=4)
    (root / "frame-000002.pose.txt").write_text(text)
    with pytest.raises(RgbdFolderError, match=problem) as info:
        read_rgbd_folder(root)
    assert "frame-000002.pose.txt" in str(info.value)
    read_rgbd_folder(root, FrameRange(0, 2))  # the frames outside the range are not read


def test_missing_files_are_errors_naming_them(tmp_path):
    root = write_folder(tmp_path / "seq", count=4, suffix=".jpg")
    (root / "frame-000001.depth.png").unlink()
    with pytest.raises(RgbdFolderError, match="frame-000001.depth.png"):
        read_rgbd_folder(root)
    (root / "frame-000002.color.jpg").unlink()
    with pytest.raises(RgbdFolderError, match="frame-000002.color"):
        read_rgbd_folder(root)
    for p in root.glob("*.depth.png"):
        p.unlink()
    (root / "frame-000002.pose.txt").unlink()
    assert read_rgbd_folder(root).depth_paths is None  # colour and poses alone: a folder without supervision


def test_frame_ranges():
    assert parse_frame_range("800:") == FrameRange(800, None)
    assert parse_frame_range(":10") == FrameRange(None, 10)
    assert parse_frame_range("2:5") == FrameRange(2, 5) and 4 in FrameRange(2, 5) and 5 not in FrameRange(2, 5)
    assert parse_frame_range("") is None and parse_frame_range(None) is None
    for bad in ("5", "a:b", "5:5", "-1:3", "x" * 500):
        with pytest.raises(ValueError) as info:
            parse_frame_range(bad)
        assert len(str(info.value)) < 200


def test_frame_range_selects_by_frame_number_after_repeats(tmp_path):
    root = write_folder(tmp_path / "seq", count=6, repeat_of={3: 2})
    assert read_rgbd_folder(root, FrameRange(2, 5)).frame_numbers == (2, 4)
    assert read_rgbd_folder(root, FrameRange(4, None)).frame_numbers == (4, 5)
    with pytest.raises(RgbdFolderError, match="in frames 9:"):
        read_rgbd_folder(root, FrameRange(9, None))


def test_colour_intrinsics_override(tmp_path):
    root = write_folder(tmp_path / "seq", count=3)
    other = np.array([[50.0, 0, 20], [0, 51.0, 16], [0, 0, 1]])
    np.testing.assert_array_equal(read_rgbd_folder(root, color_intrinsics=other).K, other)


# ---------------------------------------------------------------------------------------- registration


def _registration(color_from_depth: np.ndarray) -> CameraRegistration:
    return CameraRegistration(color_K=K, depth_K=K, color_from_depth=color_from_depth)


def test_identity_registration_returns_the_same_depth():
    depth = depth_mm(0).astype(np.float32) / 1000.0
    np.testing.assert_array_equal(register_depth(depth, _registration(np.eye(4))), depth)


def test_x_translation_shifts_a_fronto_parallel_plane_by_fx_t_over_z():
    z, t = 2.0, 0.1  # colour camera 0.1 m to the -x of the depth camera: points move +x in its frame
    depth = np.full((HEIGHT, WIDTH), z, dtype=np.float32)
    depth[10, 20] = 0.0  # an invalid pixel lands nowhere
    M = np.eye(4)
    M[0, 3] = t
    out = register_depth(depth, _registration(M))
    shift = int(FX * t / z)  # 2 pixels
    assert shift == 2
    assert np.all(out[:, :shift] == 0)  # nothing lands in the first columns: invalid
    np.testing.assert_array_equal(out[:, shift:][depth[:, :-shift] > 0], z)
    assert out[10, 20 + shift] == 0


def test_registration_keeps_the_nearest_surface():
    depth = np.zeros((HEIGHT, WIDTH), dtype=np.float32)
    depth[8, 10] = 1.0  # shifts by FX * 0.1 / 1 = 4 px -> column 14
    depth[8, 12] = 2.0  # shifts by 2 px -> column 14 as well, behind
    M = np.eye(4)
    M[0, 3] = 0.1
    out = register_depth(depth, _registration(M))
    assert out[8, 14] == 1.0 and np.count_nonzero(out) == 1


def test_registration_into_a_larger_colour_image_with_other_intrinsics():
    depth = np.full((HEIGHT, WIDTH), 1.5, dtype=np.float32)
    color_K = np.array([[2 * FX, 0, 2 * CX + 1], [0, 2 * FX, 2 * CY + 1], [0, 0, 1]])  # u -> 2u + 1
    reg = CameraRegistration(color_K=color_K, depth_K=K, color_from_depth=np.eye(4),
                             color_size=(2 * WIDTH, 2 * HEIGHT))
    out = register_depth(depth, reg)
    assert out.shape == (2 * HEIGHT, 2 * WIDTH)
    assert np.count_nonzero(out) == HEIGHT * WIDTH  # each depth pixel lands on its own colour pixel
    assert out[1, 1] == 1.5 and out[0, 0] == 0.0 and out[2, 2] == 0.0  # the pixels in between stay invalid


def test_registration_refuses_a_non_rigid_transform():
    with pytest.raises(ValueError, match="not rigid"):
        _registration(np.diag([2.0, 1.0, 1.0, 1.0]))


def test_registration_reaches_the_dataset_depth(tmp_path):
    root = write_folder(tmp_path / "seq", count=3)
    M = np.eye(4)
    M[0, 3] = 0.1
    folder = read_rgbd_folder(root, registration=_registration(M))
    scene = datasets.recording_from_rgbd(folder)
    item = datasets.SceneDataset([scene], datasets.SampleConfig(height=HEIGHT, width=WIDTH), samples=[(0, 1, 0, 2)])[0]
    raw = depth_mm(1).astype(np.float32) / 1000.0
    np.testing.assert_array_equal(item["depth"][0].numpy(), register_depth(raw, folder.registration))
    assert not np.array_equal(item["depth"][0].numpy(), raw)


# ---------------------------------------------------------------------------------------- entries


def test_read_scenes_finds_rgbd_folders_and_keeps_frame_numbers(tmp_path):
    write_folder(tmp_path / "all" / "a", count=6, repeat_of={3: 2})
    write_folder(tmp_path / "all" / "b", count=4)
    (tmp_path / "all" / "notes").mkdir()
    assert is_rgbd_folder(tmp_path / "all" / "a") and not is_rgbd_folder(tmp_path / "all")
    scenes = datasets.read_scenes(tmp_path / "all", FrameRange(1, None))
    assert [(s.name, s.frame_numbers, s.skipped_repeats) for s in scenes] == [
        ("a", (1, 2, 4, 5), (3,)), ("b", (1, 2, 3), ())]
    item = datasets.SceneDataset(scenes, datasets.SampleConfig(height=HEIGHT, width=WIDTH),
                                 samples=[(0, 2, 1, 3)])[0]
    np.testing.assert_array_equal(item["depth"][0].numpy(), depth_mm(4).astype(np.float32) / 1000.0)
    np.testing.assert_allclose(item["cam_to_world"][0].numpy(), pose(4 * 0.04, 1.2), atol=1e-6)
    with pytest.raises(FileNotFoundError, match="no scene folders"):
        datasets.read_scenes(tmp_path / "all" / "notes")


def test_scene_benchmark_scores_the_range_and_reports_frame_numbers(tmp_path):
    from riav_core.evaluation.datasets_eval import DatasetEvalConfig, SceneBenchmark

    root = write_folder(tmp_path / "seq", count=30, step_m=0.06, repeat_of={21: 20})
    full = SceneBenchmark(root, DatasetEvalConfig(height=HEIGHT, width=WIDTH))
    tail = SceneBenchmark(root, DatasetEvalConfig(height=HEIGHT, width=WIDTH, frames=FrameRange(15, None)))
    assert len(tail) >= 1 and tail.skipped_repeats == {"seq": 1}
    for sample in tail:
        frames = (sample.reference, *sample.measurements)
        assert all(f >= 15 and f != 21 for f in frames)
        np.testing.assert_allclose(sample.cam_to_world[0, 0].numpy(), pose(sample.reference * 0.06,
                                                                           0.3 * sample.reference), atol=1e-6)
        np.testing.assert_array_equal(sample.depth[0, 0].numpy(), depth_mm(sample.reference) / np.float32(1000.0))
    assert max(s.reference for s in full) > 21  # frame numbers, not positions, past the skipped frame


def test_riav_eval_data_with_a_frame_range(tmp_path, capsys):
    from riav_core.evaluation import cli

    root = write_folder(tmp_path / "seq", count=30, step_m=0.06)
    out = tmp_path / "eval.json"
    assert cli.main(["--data", str(root), "--frame-range", "15:", "--methods", "plane_sweep", "--size", "48x36",
                     "--planes", "8", "--plane-range", "1", "3", "--quiet", "--json", str(out)]) == 0
    import json

    result = json.loads(out.read_text())["plane_sweep"]
    assert result["setup"]["frames"] == "15:" and result["setup"]["skipped_repeats"] == {"seq": 0}
    assert result["overall"]["predictions"] >= 1
    assert all(row["reference"] >= 15 for row in result["rows"])
    with pytest.raises(SystemExit, match="frame-000003.pose.txt"):
        (root / "frame-000003.pose.txt").write_text("1 2 3\n")
        cli.main(["--data", str(root), "--methods", "plane_sweep", "--quiet"])
    with pytest.raises(SystemExit, match="applies to --data only"):
        cli.main(["--frame-range", "1:2", "--methods", "plane_sweep", "--quiet"])


def test_riav_train_rgbd_folder_data(tmp_path):
    from riav_core.train.trainer import TrainConfig, build_dataset

    root = write_folder(tmp_path / "seq", count=30, step_m=0.06, repeat_of={5: 4})
    assert datasets.parse_rgbd_folder_spec(f"rgbd_folder:{root}@0:20") == (root, FrameRange(0, 20))
    assert datasets.parse_rgbd_folder_spec("rgbd_folder:/a@b/c") == (datasets.Path("/a@b/c"), None)
    dataset = build_dataset(TrainConfig(data=f"rgbd_folder:{root}@0:20", height=HEIGHT, width=WIDTH))
    assert len(dataset) >= 1
    numbers = dataset.scenes[0].frame_numbers
    assert all(numbers[f] < 20 and numbers[f] != 5 for sample in dataset.samples for f in sample[1:])
    item = dataset[0]
    reference = numbers[int(item["frame_indices"][0])]
    np.testing.assert_array_equal(item["depth"][0].numpy(), depth_mm(reference) / np.float32(1000.0))
    # a plain path to the folder (or a folder of them) reads the same frames, without a frame range
    assert len(build_dataset(TrainConfig(data=str(root), height=HEIGHT, width=WIDTH))) >= len(dataset)
    with pytest.raises(ValueError, match="keyframe_sample_share"):
        build_dataset(TrainConfig(data=f"rgbd_folder:{root}", keyframe_sample_share=0.5))
