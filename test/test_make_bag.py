"""riav-make-bag: a generated frame-NNNNNN folder as a bag, read back with rosbags and with the project's reader."""
from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from riav_ros.bag import BagReader
from riav_ros.messages.conversions import pose_msg_to_cam_to_world
from riav_ros.tools.demo import START_NS
from riav_ros.tools.evaluate import ground_truth_metres
from riav_ros.messages.image_codec import any_image_to_rgb8
from riav_ros.tools.make_bag import COMPRESSED_IMAGE_TOPIC, main, make_bag
from riav_ros.tools.replay_inputs import ReplayTopics, resolve_topics
from rgbd_folders import HEIGHT, WIDTH, K, colour, depth_mm, pose, write_folder

KEPT = (0, 1, 2, 4, 5)  # frame 3 repeats frame 2
FPS = 30.0


def _stamp(number: int) -> int:
    return START_NS + round(number * 1e9 / FPS)


def test_bag_round_trips_through_rosbags(tmp_path):
    from rosbags.highlevel import AnyReader

    root = write_folder(tmp_path / "seq", count=6, repeat_of={3: 2}, suffix=".jpg")
    out = tmp_path / "seq.mcap"
    made = make_bag(root, out, fps=FPS)
    assert (made.frames, made.skipped_repeats, made.width, made.height) == (5, 1, WIDTH, HEIGHT)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq", "seq.mcap"]  # no temporary file left
    by_topic: dict[str, list] = {}
    with AnyReader([out]) as reader:
        for connection, t_ns, raw in reader.messages():
            by_topic.setdefault(connection.topic, []).append((t_ns, reader.deserialize(raw, connection.msgtype)))
    assert {t: len(v) for t, v in by_topic.items()} == {
        "/camera/camera_info": 5, "/camera/pose": 5, "/camera/depth/ground_truth": 5, COMPRESSED_IMAGE_TOPIC: 5}
    for topic, rows in by_topic.items():
        assert [t for t, _ in rows] == [_stamp(n) for n in KEPT], topic
        for t, msg in rows:
            assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == t
    for (_, msg), number in zip(by_topic["/camera/pose"], KEPT):
        assert msg.header.frame_id == "map"
        T = pose(number * 0.04, 0.3 * number)
        np.testing.assert_allclose([msg.pose.position.x, msg.pose.position.y, msg.pose.position.z], T[:3, 3],
                                   atol=1e-12)
    for (_, msg), number in zip(by_topic["/camera/depth/ground_truth"], KEPT):
        assert (msg.encoding, msg.width, msg.height) == ("16UC1", WIDTH, HEIGHT)
        np.testing.assert_array_equal(np.frombuffer(bytes(msg.data), "<u2").reshape(HEIGHT, WIDTH), depth_mm(number))
    for (_, msg), number in zip(by_topic[COMPRESSED_IMAGE_TOPIC], KEPT):
        assert bytes(msg.data) == (root / f"frame-{number:06d}.color.jpg").read_bytes()  # the file, not re-encoded
    info = by_topic["/camera/camera_info"][0][1]
    np.testing.assert_array_equal(np.asarray(info.k).reshape(3, 3), K)
    assert (info.width, info.height) == (WIDTH, HEIGHT)


def test_bag_reads_with_the_project_reader_as_replay_input(tmp_path):
    root = write_folder(tmp_path / "seq", count=6, repeat_of={3: 2})
    out = tmp_path / "seq.mcap"
    make_bag(root, out, fps=FPS, raw_images=True)
    with BagReader(out) as reader:
        topics, _ = resolve_topics(reader, ReplayTopics(gt_depth="/camera/depth/ground_truth"))
        assert topics.image == "/camera/image_raw"
        rows = list(reader.messages())
        assert not reader.skipped
    images = [(t, m) for topic, _, t, m in rows if topic == "/camera/image_raw"]
    depths = [m for topic, _, _, m in rows if topic == "/camera/depth/ground_truth"]
    poses = [m for topic, _, _, m in rows if topic == "/camera/pose"]
    assert [t for t, _ in images] == [_stamp(n) for n in KEPT]
    for (_, image), depth, pose_msg, number in zip(images, depths, poses, KEPT):
        np.testing.assert_array_equal(any_image_to_rgb8(image), colour(number)[..., ::-1])  # PNG: lossless
        expected = depth_mm(number).astype(np.float64) / 1000.0
        got = ground_truth_metres(depth)
        assert np.all(np.isnan(got[:5, :7]) | (got[:5, :7] == 0))  # invalid stays invalid
        np.testing.assert_allclose(got[5:], expected[5:], rtol=0, atol=5e-7)  # float32 metres
        np.testing.assert_allclose(pose_msg_to_cam_to_world(pose_msg), pose(number * 0.04, 0.3 * number), atol=1e-9)


def test_compressed_png_images_decode_to_the_files_pixels(tmp_path):
    root = write_folder(tmp_path / "seq", count=3)
    out = tmp_path / "seq.mcap"
    make_bag(root, out)
    with BagReader(out) as reader:
        images = [m for topic, _, _, m in reader.messages(topics=[COMPRESSED_IMAGE_TOPIC])]
    assert [m.format for m in images] == ["bgr8; png compressed bgr8"] * 3
    for i, msg in enumerate(images):
        np.testing.assert_array_equal(any_image_to_rgb8(msg), colour(i)[..., ::-1])


def test_existing_output_refused_overwrite_only_a_regular_file(tmp_path, capsys):
    root = write_folder(tmp_path / "seq", count=3)
    out = tmp_path / "out.mcap"
    out.write_bytes(b"not mine")
    assert main([str(root), "-o", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err and out.read_bytes() == b"not mine"
    assert main([str(root), "-o", str(out), "--overwrite", "--fps", "15", "--frame-range", "1:"]) == 0
    with BagReader(out) as reader:
        stamps = [t for _, _, t, _ in reader.messages(topics=["/camera/pose"])]
    assert stamps == [START_NS + round(n * 1e9 / 15) for n in (1, 2)]
    folder_out = tmp_path / "dir.mcap"
    folder_out.mkdir()
    assert main([str(root), "-o", str(folder_out), "--overwrite"]) == 1
    assert "not a regular file" in capsys.readouterr().err and folder_out.is_dir()
    link = tmp_path / "link.mcap"
    os.symlink(out, link)
    assert main([str(root), "-o", str(link), "--overwrite"]) == 1 and link.is_symlink()


def test_a_bad_folder_writes_nothing(tmp_path, capsys):
    root = write_folder(tmp_path / "seq", count=4)
    (root / "frame-000002.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 2\n")
    out = tmp_path / "out.mcap"
    assert main([str(root), "-o", str(out)]) == 1
    assert "frame-000002.pose.txt" in capsys.readouterr().err
    (root / "frame-000002.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    cv2.imwrite(str(root / "frame-000003.color.png"), np.zeros((HEIGHT + 2, WIDTH, 3), np.uint8))
    assert main([str(root), "-o", str(out)]) == 1
    assert "frame-000003.color.png" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]  # neither the bag nor a temporary file
    with pytest.raises(ValueError, match=".mcap"):
        make_bag(root, tmp_path / "out.bag")


def test_a_registration_gives_colour_camera_poses_and_registered_depth(tmp_path):
    """Colour camera 2 cm to the right of the depth camera (x), same K: poses move by -2 cm along the camera's
    x axis, and every registered depth value is one of the recorded ones (a sideways shift keeps z)."""
    from riav_core.data.rgbd_folder import CameraRegistration

    root = write_folder(tmp_path / "seq", count=3)
    color_from_depth = np.eye(4)
    color_from_depth[0, 3] = 0.02
    registration = CameraRegistration(color_K=K, depth_K=K, color_from_depth=color_from_depth)
    out = tmp_path / "registered.mcap"
    make_bag(root, out, fps=FPS, registration=registration)
    reader = BagReader(out)
    poses = [m.msg for m in reader.messages(["/camera/pose"])]
    depths = [m.msg for m in reader.messages(["/camera/depth/ground_truth"])]
    assert len(poses) == len(depths) == 3
    for number, (pose_msg, depth_msg) in enumerate(zip(poses, depths)):
        depth_pose = pose(number * 0.04, 0.3 * number)
        expected = depth_pose[:3, 3] - 0.02 * depth_pose[:3, 0]
        np.testing.assert_allclose(pose_msg_to_cam_to_world(pose_msg)[:3, 3], expected, atol=1e-9)
        registered = np.frombuffer(bytes(depth_msg.data), "<u2").reshape(HEIGHT, WIDTH)
        recorded = depth_mm(number)
        assert 0.5 * np.count_nonzero(recorded) < np.count_nonzero(registered) <= np.count_nonzero(recorded)
        assert set(np.unique(registered[registered > 0])) <= set(np.unique(recorded[recorded > 0]))
        assert not np.array_equal(registered, recorded)  # the depth did move into the colour camera
