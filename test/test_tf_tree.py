"""riav_ros.inputs.tf_tree: chains, static and dynamic links, interpolation and the gap rule, with hand-made answers."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from riav_ros.bag import BagReader, BagWriter
from riav_ros.inputs.tf_poses import load_transform_tree
from riav_ros.inputs.tf_tree import MAX_DEPTH, TransformLookupError, TransformRefusedError, TransformTree


def _T(x=0.0, y=0.0, z=0.0, yaw_deg=0.0) -> np.ndarray:
    """Translation (x, y, z) and a rotation about z."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = (x, y, z)
    return T


@pytest.fixture
def robot() -> TransformTree:
    """map -(static)-> odom -(dynamic)-> base_link -(static)-> camera; plus a side branch base_link -> lidar."""
    tree = TransformTree()
    tree.add("map", "odom", _T(x=10.0), static=True)
    tree.add("base_link", "camera", _T(z=1.0), static=True)
    tree.add("base_link", "lidar", _T(y=0.5), static=True)
    tree.add("odom", "base_link", _T(x=0.0), 100.0)
    tree.add("odom", "base_link", _T(x=2.0, yaw_deg=90.0), 101.0)  # added out of order on purpose
    tree.add("odom", "base_link", _T(x=1.0), 100.5)
    return tree


def test_chain_composes_static_and_dynamic_links(robot):
    # at 100.5 s the base is at odom x=1: camera = map(10) + 1 forward, 1 up
    np.testing.assert_allclose(robot.lookup("map", "camera", 100.5), _T(x=11.0, z=1.0), atol=1e-12)
    # the reverse lookup is the inverse
    np.testing.assert_allclose(robot.lookup("camera", "map", 100.5), np.linalg.inv(_T(x=11.0, z=1.0)), atol=1e-12)
    # siblings through their common parent: lidar seen from the camera, independent of time
    np.testing.assert_allclose(robot.lookup("camera", "lidar", 100.2), _T(y=0.5, z=-1.0), atol=1e-12)
    np.testing.assert_allclose(robot.lookup("camera", "camera", 3.0), np.eye(4))
    assert robot.frames == ["base_link", "camera", "lidar", "map", "odom"]


def test_the_tree_keeps_its_own_copy_of_each_transform():
    tree = TransformTree()
    static, dynamic = _T(z=1.0), _T(x=2.0)
    tree.add("base_link", "camera", static, static=True)
    tree.add("odom", "base_link", dynamic, 5.0)
    static[:3, 3] = dynamic[:3, 3] = 99.0  # a caller reusing its buffers for the next message
    np.testing.assert_allclose(tree.lookup("odom", "camera", 5.0), _T(x=2.0, z=1.0), atol=1e-12)


def test_interpolation_lerps_translation_and_slerps_rotation(robot):
    # half-way from (x=1, yaw 0) at 100.5 to (x=2, yaw 90) at 101.0: x=1.5, yaw 45 degrees
    got = robot.lookup("odom", "base_link", 100.75, max_gap=1.0)
    np.testing.assert_allclose(got, _T(x=1.5, yaw_deg=45.0), atol=1e-9)
    # a quarter of the way: yaw 22.5 (slerp is uniform in angle, a matrix lerp would not be a rotation)
    got = robot.lookup("map", "camera", 100.625, max_gap=1.0)
    np.testing.assert_allclose(got, _T(x=10.0 + 1.25, yaw_deg=22.5) @ _T(z=1.0), atol=1e-9)


def test_gap_and_range_rules(robot):
    with pytest.raises(TransformLookupError) as err:
        robot.lookup("map", "camera", 100.75, max_gap=0.4)  # bracketing transforms 0.5 s apart
    assert err.value.reason == "pose_gap" and "odom -> base_link" in err.value.detail
    for stamp, reason in ((99.0, "pose_too_old"), (101.5, "pose_timeout")):
        with pytest.raises(TransformLookupError) as err:
            robot.lookup("map", "camera", stamp)
        assert err.value.reason == reason
    # an exact stamp needs no bracket, whatever the gap
    np.testing.assert_allclose(robot.lookup("odom", "base_link", 101.0, max_gap=1e-3), _T(x=2.0, yaw_deg=90.0),
                               atol=1e-12)


def test_a_missing_link_lists_the_frames_seen(robot):
    with pytest.raises(TransformLookupError) as err:
        robot.lookup("map", "camera_optical_frame", 100.0)
    assert err.value.reason == "no_path"
    assert "frames seen: base_link, camera, lidar, map, odom" in str(err.value)
    assert not robot.path_exists("map", "camera_optical_frame") and robot.path_exists("lidar", "map")


def test_replacing_transforms():
    tree = TransformTree()
    tree.add("a", "b", _T(x=1.0), 5.0)
    tree.add("a", "b", _T(x=3.0), 5.0)  # same stamp: replaced
    np.testing.assert_allclose(tree.lookup("a", "b", 5.0), _T(x=3.0))
    tree.add("a", "c", _T(y=1.0), static=True)
    tree.add("a", "c", _T(y=2.0), static=True)  # a static one again: replaced
    np.testing.assert_allclose(tree.lookup("a", "c", 0.0), _T(y=2.0))
    with pytest.raises(ValueError):
        tree.add("a", "a", np.eye(4), static=True)


# ------------------------------------------------------------------------------ what tf2 refuses or bounds

def test_a_transform_that_closes_a_loop_is_refused_and_counted():
    tree = TransformTree()
    tree.add("map", "odom", _T(x=1.0), static=True)
    tree.add("odom", "cam", _T(x=1.0), 10.0)
    with pytest.raises(TransformRefusedError) as err:
        tree.add("cam", "map", _T(x=-104.0), 10.0)  # cam -> map closes map -> odom -> cam
    assert err.value.reason == "cycle" and "cam -> map" in str(err.value)
    with pytest.raises(TransformRefusedError, match="cycle"):
        tree.add("cam", "odom", _T(x=5.0), static=True)  # a loop of two
    assert tree.refused == {"cycle": 2}
    np.testing.assert_allclose(tree.lookup("map", "cam", 10.0), _T(x=2.0), atol=1e-12)
    assert tree.frames == ["cam", "map", "odom"]


def test_a_chain_deeper_than_max_depth():
    """8,000 links of x = 1 m each. Built from the root down, every link that would put a frame more than 1000
    links below its root is refused (7 of them); built from the leaf up, the tree takes all but a lookup
    across more than 1000 links is no_path."""
    assert MAX_DEPTH == 1000
    down = TransformTree()
    refused = []
    for k in range(1, 8001):
        try:
            down.add(f"f{k - 1}", f"f{k}", _T(x=1.0), static=True)
        except TransformRefusedError as err:
            assert err.reason == "too_deep" and "more than 1000 links below its root" in err.detail
            refused.append(k)
    assert refused == [1001, 2002, 3003, 4004, 5005, 6006, 7007] and down.refused == {"too_deep": 7}
    np.testing.assert_allclose(down.lookup("f0", "f1000", 0.0), _T(x=1000.0), atol=1e-9)
    assert not down.path_exists("f0", "f1001")

    up = TransformTree()
    for k in range(8000, 0, -1):
        up.add(f"g{k - 1}", f"g{k}", _T(x=1.0), 5.0)
    np.testing.assert_allclose(up.lookup("g7000", "g8000", 5.0), _T(x=1000.0), atol=1e-9)
    with pytest.raises(TransformLookupError) as err:
        up.lookup("g0", "g8000", 5.0)
    assert err.value.reason == "no_path" and "more than 1000 links below its root" in err.value.detail
    assert not up.path_exists("g0", "g8000") and up.refused == {}


def test_out_of_order_stamps_stay_within_the_window():
    """200,000 stamps 1 ms apart (200 s), each block of 10 added newest first: the tree never holds more than
    twice the 10 s window (10,001 stamps) plus 64, refuses what is older than the window, and interpolates."""
    tree = TransformTree(buffer_duration=10.0)
    most = 0
    for block in range(20_000):
        for k in range(9, -1, -1):
            i = block * 10 + k
            tree.add("odom", "base", _T(x=i * 1e-3), i * 1e-3)
        most = max(most, tree.stored)
    assert most <= 2 * 10_001 + 64
    newest = 199.999
    with pytest.raises(TransformRefusedError) as err:
        tree.add("odom", "base", _T(), newest - 10.5)
    assert err.value.reason == "old_data" and tree.refused == {"old_data": 1}
    np.testing.assert_allclose(tree.lookup("odom", "base", 195.0005)[:3, 3], (195.0005, 0.0, 0.0), atol=1e-9)
    np.testing.assert_allclose(tree.lookup("odom", "base", 190.0)[:3, 3], (190.0, 0.0, 0.0), atol=1e-9)
    with pytest.raises(TransformLookupError, match="pose_too_old"):
        tree.lookup("odom", "base", 189.9)
    assert tree.stored <= 2 * 10_001 + 64


def test_the_window_drops_transforms_older_than_10_s_behind_the_newest():
    tree = TransformTree()  # tf2's default cache_time
    assert tree.buffer_duration == 10.0
    tree.add("map", "odom", _T(y=1.0), static=True)
    for i in range(2001):  # 0 .. 100 s, every 50 ms, x = t
        tree.add("odom", "base", _T(x=i * 0.05), i * 0.05)
    assert tree.stored <= 2 * 201 + 64
    for stamp in (89.99, 50.0, 0.0):
        with pytest.raises(TransformLookupError) as err:
            tree.lookup("map", "base", stamp)
        assert err.value.reason == "pose_too_old" and "90.000 s" in err.value.detail
    for stamp, x in ((90.0, 90.0), (95.025, 95.025), (99.99, 99.99)):
        np.testing.assert_allclose(tree.lookup("map", "base", stamp), _T(x=x, y=1.0), atol=1e-9)
    np.testing.assert_allclose(tree.lookup("map", "odom", 0.0), _T(y=1.0))  # static: no time limit


def test_a_static_transform_keeps_the_dynamic_history_of_its_child():
    tree = TransformTree()
    tree.add("a", "b", _T(x=1.0), 1.0)
    tree.add("a", "b", _T(x=2.0), 2.0)
    tree.add("a", "b", _T(x=9.0), static=True)  # one /tf_static message for a child that moves
    np.testing.assert_allclose(tree.lookup("a", "b", 1.5, max_gap=1.0), _T(x=1.5), atol=1e-12)
    np.testing.assert_allclose(tree.lookup("a", "b", 2.0), _T(x=2.0), atol=1e-12)
    tree.add("a", "b", _T(x=3.0), 3.0)
    np.testing.assert_allclose(tree.lookup("a", "b", 2.5, max_gap=1.0), _T(x=2.5), atol=1e-12)


def test_a_new_parent_applies_from_its_stamp_and_keeps_the_old_history():
    tree = TransformTree()
    tree.add("a", "b", _T(x=1.0), 1.0)
    tree.add("a", "b", _T(x=2.0), 2.0)
    tree.add("c", "b", _T(y=3.0), 3.0)  # b moves under c from 3 s on
    tree.add("c", "b", _T(y=4.0), 4.0)
    np.testing.assert_allclose(tree.lookup("a", "b", 1.5, max_gap=1.0), _T(x=1.5), atol=1e-12)
    np.testing.assert_allclose(tree.lookup("c", "b", 3.5, max_gap=1.0), _T(y=3.5), atol=1e-12)
    with pytest.raises(TransformLookupError, match="no_path"):
        tree.lookup("a", "b", 3.5)
    with pytest.raises(TransformLookupError) as err:
        tree.lookup("a", "b", 2.5, max_gap=5.0)  # b is under a until 3 s, bracketed by a transform under c
    assert err.value.reason == "pose_gap" and "changes parent from a to c" in err.value.detail
    with pytest.raises(TransformLookupError, match="no_path"):
        tree.lookup("c", "b", 2.5, max_gap=5.0)
    assert tree.path_exists("c", "b") and not tree.path_exists("a", "b")


def test_a_10_kb_frame_name_is_clipped_in_every_message():
    name = "x" * 10_000
    tree = TransformTree()
    tree.add("map", "odom", _T(), 1.0)
    tree.add(name, "map", _T(), static=True)
    errors = []
    for call in (lambda: tree.lookup("map", "y" * 10_000, 1.0),        # no_path, lists the frames
                 lambda: tree.lookup(name, "odom", 0.0),                 # pose_too_old names the link
                 lambda: tree.add("odom", name, _T(), 1.0),              # cycle
                 lambda: tree.add(name, name, _T(), 1.0)):               # ValueError
        with pytest.raises((TransformLookupError, ValueError)) as err:
            call()
        errors.append(str(err.value))
    assert all(len(text) < 600 for text in errors), [len(text) for text in errors]
    assert all("x" * 100 not in text and "y" * 100 not in text for text in errors)


# ------------------------------------------------------------------------------ TF from a bag

def _cdr_strings(values: list[str]) -> bytes:
    """CDR (little endian) of a message whose only field is ``string[]``."""
    out = bytearray(b"\x00\x01\x00\x00") + struct.pack("<I", len(values))
    for value in values:
        out += b"\x00" * (-len(out) % 4)  # the CDR header is not counted in the alignment
        data = value.encode() + b"\x00"
        out += struct.pack("<I", len(data)) + data
    return bytes(out)


@pytest.mark.parametrize("definition, data, what", [
    ("string data", b"\x00\x01\x00\x00" + struct.pack("<I", 3) + b"hi\x00", "no list 'transforms'"),
    ("string[] transforms", _cdr_strings(["map", "odom"]), "a transform lacks a field"),
], ids=["no transforms field", "transforms of strings"])
def test_a_tf_message_without_the_expected_fields_is_a_clear_error(tmp_path, monkeypatch, definition, data, what):
    """A bag whose /tf schema is named tf2_msgs/msg/TFMessage but defines other fields. The reader decodes it
    with the bag's own schema, as it does where tf2_msgs is not installed (where it is, the installed class
    fails to deserialize such a message and the reader skips it, counted)."""
    import riav_ros.bag.reader_base as bag_reader
    installed = bag_reader.message_class
    monkeypatch.setattr(bag_reader, "message_class",
                        lambda name: None if name == "tf2_msgs/msg/TFMessage" else installed(name))
    path = tmp_path / "odd_tf.mcap"
    with BagWriter(path) as writer:
        writer.add_topic("/tf", "tf2_msgs/msg/TFMessage", schema=("ros2msg", definition))
        writer.write("/tf", data, 1_000_000_000)
    with BagReader(path) as reader:
        assert len(list(reader.messages(topics=["/tf"]))) == 1  # the bag decodes, only the fields are wrong
        with pytest.raises(TransformLookupError) as err:
            load_transform_tree(reader, ["/tf"])
    assert err.value.reason == "bad_tf_message" and what in err.value.detail and "'/tf'" in err.value.detail


def test_a_bag_of_30_s_keeps_every_transform_and_counts_the_loop(tmp_path):
    """A real MCAP written by rosbags: map -> odom static, odom -> base every 0.1 s for 30 s (x = t), and one
    base -> map that would close a loop. Replay reads the bag whole, so the first seconds still answer."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from robot_bags import STORE, _tf, _transform

    path = tmp_path / "tf_30s"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        static = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=STORE)
        dynamic = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=STORE)
        w.write(static, 1, STORE.serialize_cdr(_tf(_transform(0, "map", "odom", _T(y=1.0))), "tf2_msgs/msg/TFMessage"))
        for i in range(301):
            t_ns = i * 100_000_000
            w.write(dynamic, t_ns + 2, STORE.serialize_cdr(_tf(_transform(t_ns, "odom", "base", _T(x=i * 0.1))),
                                                           "tf2_msgs/msg/TFMessage"))
        w.write(dynamic, 31_000_000_000, STORE.serialize_cdr(_tf(_transform(30_000_000_000, "base", "map", _T())),
                                                             "tf2_msgs/msg/TFMessage"))
    with BagReader(path) as reader:
        tree, bad = load_transform_tree(reader, ["/tf", "/tf_static"])
    assert bad == 1 and tree.refused == {"cycle": 1}
    for stamp in (0.05, 1.25, 29.95):
        np.testing.assert_allclose(tree.lookup("map", "base", stamp), _T(x=stamp, y=1.0), atol=1e-9)
