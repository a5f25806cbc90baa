"""riav-bag-play with robot bags: a sqlite3 bag written by rosbags played over real DDS, the subscriber wait
that gives up with a clear message, and riav-make-demo-bag's refusal naming --overwrite."""
from __future__ import annotations

from pathlib import Path

import pytest
from rclpy.qos import QoSProfile
from sensor_msgs.msg import CameraInfo, CompressedImage

from riav_ros.bag import message_class, open_bag
from riav_ros.tools.demo import make_demo_bag_main

from robot_bags import write_robot_bag
from test_bag_play import _log, _unpad, node, player, spin_until  # noqa: F401 - fixtures

FRAMES = 4


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(90)
def test_a_sqlite3_bag_plays_its_recorded_bytes(tmp_path: Path, node, player) -> None:  # noqa: F811
    bag = write_robot_bag(tmp_path / "robot", storage="sqlite3", frames=FRAMES)
    with open_bag(bag.path) as reader:
        recorded = {t: [m.data for m in reader.raw_messages(topics=[t])] for t in ("/camera/image_raw/compressed",
                                                                                    "/camera/camera_info")}
    n, ex = node
    got: dict[str, list[bytes]] = {t: [] for t in recorded}
    for topic, cls in (("/camera/image_raw/compressed", CompressedImage), ("/camera/camera_info", CameraInfo)):
        n.create_subscription(cls, topic, lambda data, t=topic: got[t].append(data), QoSProfile(depth=50), raw=True)
    # Where tf2_msgs is installed (scripts/build_tf2_msgs.sh, a ROS installation) /tf is playable and would wait for
    # a subscriber of its own: only the camera topics are played then.
    tf_installed = message_class("tf2_msgs/msg/TFMessage") is not None
    only_camera = ["--topics", *recorded] if tf_installed else []
    p = player(str(bag.path), "--wait-for-subscribers", "--rate", "4", *only_camera)
    assert spin_until(ex, lambda: all(len(got[t]) == FRAMES for t in got), 40), ({t: len(v) for t, v in got.items()},
                                                                                _log(p))
    for topic in got:
        assert [_unpad(g, r) for g, r in zip(got[topic], recorded[topic])] == recorded[topic]
    assert p.wait(20) == 0, _log(p)
    log = _log(p)
    if not tf_installed:
        assert "/tf" in log and "not installed here; not played" in log  # a type not installed: said, not fatal
    assert f"published {2 * FRAMES} messages" in log


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_waiting_for_subscribers_gives_up_with_the_topics_named(tmp_path: Path, player) -> None:  # noqa: F811
    bag = write_robot_bag(tmp_path / "robot", storage="mcap", frames=2, tf=False)
    p = player(str(bag.path), "--wait-for-subscribers", "--wait-timeout", "1.5", "--topics", "/camera/camera_info")
    assert p.wait(30) == 1, _log(p)
    log = _log(p)
    assert "no subscriber on /camera/camera_info after 1.5 s; not playing" in log and "--wait-timeout" in log


def test_make_demo_bag_refuses_an_existing_output_naming_the_flag(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demo.mcap"
    args = [str(out), "--frames", "1", "--width", "32", "--height", "32"]
    assert make_demo_bag_main(args) == 0
    before = out.read_bytes()
    capsys.readouterr()
    assert make_demo_bag_main(args) == 1
    err = capsys.readouterr().err
    assert "pass --overwrite to replace it" in err and "overwrite=True" not in err and out.read_bytes() == before
