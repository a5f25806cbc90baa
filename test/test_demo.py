"""The demo: riav-make-demo-bag's contents (topics, types, counts, stamps, frames, values) and riav-demo end to
end on a tiny bag with the tiny random-weight checkpoint (the real default weights are too slow for a test)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from riav_core.data.synthetic import default_intrinsics, make_sequence
from riav_ros.messages import conversions as cv
from riav_ros.tools import demo
from riav_ros.bag import BagReader

FRAMES, WIDTH, HEIGHT, FPS, SEED = 6, 64, 48, 5.0, demo.DEMO_SEED


pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def demo_bag(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("demo") / "demo.mcap"
    code = demo.make_demo_bag_main([str(path), "--frames", str(FRAMES), "--width", str(WIDTH), "--height",
                                    str(HEIGHT), "--fps", str(FPS)])
    assert code == 0
    return path


def test_demo_bag_topics_types_counts_and_stamps(demo_bag):
    t = demo.DEMO_TOPICS
    with BagReader(demo_bag) as r:
        assert {name: (info.type, info.count) for name, info in r.topics.items()} == {
            t.image: ("sensor_msgs/msg/Image", FRAMES), t.camera_info: ("sensor_msgs/msg/CameraInfo", FRAMES),
            t.pose: ("geometry_msgs/msg/PoseStamped", FRAMES), t.gt_depth: ("sensor_msgs/msg/Image", FRAMES)}
        messages = list(r.messages())
    assert [m.topic for m in messages[:4]] == [t.camera_info, t.pose, t.gt_depth, t.image]  # per frame, in order
    expected_ns = [demo.START_NS + round(i * 1e9 / FPS) for i in range(FRAMES)]
    for topic in (t.image, t.camera_info, t.pose, t.gt_depth):
        msgs = [m for m in messages if m.topic == topic]
        assert [m.log_time_ns for m in msgs] == expected_ns
        assert [m.msg.header.stamp.sec * 10**9 + m.msg.header.stamp.nanosec for m in msgs] == expected_ns
        frame = demo.WORLD_FRAME if topic == t.pose else demo.CAMERA_FRAME
        assert {m.msg.header.frame_id for m in msgs} == {frame}


def test_demo_bag_holds_the_synthetic_sequence(demo_bag):
    t = demo.DEMO_TOPICS
    seq = make_sequence(SEED, FRAMES, height=HEIGHT, width=WIDTH, fps=FPS, frame_indices=[3])
    frame3_ns = demo.START_NS + round(3e9 / FPS)
    with BagReader(demo_bag) as r:
        msgs = {m.topic: m.msg for m in r.messages(start_ns=frame3_ns, end_ns=frame3_ns + 1)}
    image, info, pose, gt = msgs[t.image], msgs[t.camera_info], msgs[t.pose], msgs[t.gt_depth]
    assert (image.encoding, image.width, image.height) == ("rgb8", WIDTH, HEIGHT)
    expected_rgb = (seq.images[0] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    np.testing.assert_array_equal(cv.image_to_numpy(image), expected_rgb)
    assert (gt.encoding, gt.width, gt.height) == ("32FC1", WIDTH, HEIGHT)
    np.testing.assert_allclose(cv.image_to_numpy(gt), seq.depths[0, 0].numpy(), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(info.k).reshape(3, 3), default_intrinsics(HEIGHT, WIDTH).numpy(), rtol=1e-6)
    assert info.distortion_model == "plumb_bob" and not np.any(np.asarray(info.d))
    assert (info.width, info.height) == (WIDTH, HEIGHT)
    np.testing.assert_allclose(cv.pose_msg_to_cam_to_world(pose), seq.cam_to_world[0].double().numpy(), atol=1e-5)


def test_pose_noise_changes_only_the_poses(tmp_path, demo_bag):
    noisy = demo.make_demo_bag(tmp_path / "noisy.mcap", frames=2, width=WIDTH, height=HEIGHT, fps=FPS,
                               pose_noise_deg=1.0, pose_noise_m=0.05)
    with BagReader(demo_bag) as clean_r, BagReader(noisy.path) as noisy_r:
        clean = [m.msg for m in clean_r.messages(topics=[demo.DEMO_TOPICS.pose])][:2]
        moved = [m.msg for m in noisy_r.messages(topics=[demo.DEMO_TOPICS.pose])]
    offsets = [np.linalg.norm(cv.pose_msg_to_cam_to_world(a)[:3, 3] - cv.pose_msg_to_cam_to_world(b)[:3, 3])
               for a, b in zip(clean, moved)]
    assert all(0.0 < d < 0.5 for d in offsets)


def test_riav_demo_without_default_weights_says_so(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(demo, "DEFAULT_WEIGHTS", tmp_path / "missing.pt")
    assert demo.main(["--output-dir", str(tmp_path / "out")]) == 2
    assert "no default weights" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_riav_demo_end_to_end_prints_the_accuracy_table(tmp_path, tiny_checkpoint, capsys):
    out = tmp_path / "demo_output"
    demo.make_demo_bag(out / demo.BAG_NAME, frames=8, width=96, height=64, fps=3.0)  # riav-demo reuses it
    code = demo.main(["--output-dir", str(out), "--checkpoint", str(tiny_checkpoint), "-p", "inference_width:=96",
                      "-p", "inference_height:=64", "-p", "gru_iters:=2"])
    stdout = capsys.readouterr().out
    assert code == 0, stdout
    for name in ("abs_rel", "rmse", "a1", "predictions", "latency median / p95", "bag-s per wall-s"):
        assert name in stdout
    assert (out / demo.OUTPUT_NAME).is_file() and (out / "demo_depth_metrics.json").is_file()
    assert (out / "demo_depth_metrics.csv").is_file() and len(list((out / "demo_depth_previews").glob("*.png"))) == 3
