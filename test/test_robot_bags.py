"""Bags as robots record them, written by rosbags (test/robot_bags.py): sqlite3 and MCAP storage, types the
pip install lacks (tf2_msgs, a type only the bag defines), compressed images, TF-only camera poses; read by
open_bag and replayed by riav-replay, compared with a replay of the same scene as a plain demo bag."""
from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from riav_ros.bag import BagError, BagReader, open_bag
from riav_ros.bag.rosbags_reader import RosbagsReader
from riav_ros.tools.demo import DEMO_TOPICS, START_NS, make_demo_bag
from riav_ros.tools.replay import ReplayError, ReplayTopics, main as replay_main, make_params, replay

from robot_bags import BASE_FROM_CAMERA, STORE, T, camera_info, write_robot_bag

FRAMES, WIDTH, HEIGHT, FPS = 6, 96, 64, 3.0
SMALL = {"inference_width": 96, "inference_height": 64, "gru_iters": 2}
TF_FRAMES = ("map", "camera_optical")

pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("robot")
    return {"sqlite3": write_robot_bag(root / "sqlite3_png", storage="sqlite3", gt="compressedDepth"),
            "mcap": write_robot_bag(root / "mcap_jpeg", storage="mcap", image_format="jpeg", gt="raw"),
            "root": root}


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_rosbags_bags_are_read_with_every_type_decoded(bags, storage):
    bag = bags[storage]
    with open_bag(bag.path) as reader:
        assert isinstance(reader, RosbagsReader) == (storage == "sqlite3")
        topics = reader.topics
        assert {t: (i.type, i.count) for t, i in topics.items()} == {
            "/camera/camera_info": ("sensor_msgs/msg/CameraInfo", FRAMES),
            bag.topics["image"]: ("sensor_msgs/msg/CompressedImage", FRAMES),
            bag.topics["gt"]: ("sensor_msgs/msg/CompressedImage" if storage == "sqlite3" else "sensor_msgs/msg/Image",
                               FRAMES),
            "/tf_static": ("tf2_msgs/msg/TFMessage", 1), "/tf": ("tf2_msgs/msg/TFMessage", 2 * FRAMES - 1)}
        assert topics["/tf_static"].qos[0]["durability"] == "transient_local"
        assert reader.time_range_ns == (bag.stamps_ns[0] - 1, bag.stamps_ns[-1])
        messages = list(reader.messages())
        assert not reader.skipped and len(messages) == reader.message_count == 4 * FRAMES + 1 + FRAMES - 1
        assert [m.log_time_ns for m in messages] == sorted(m.log_time_ns for m in messages)
        static = next(m.msg for m in messages if m.topic == "/tf_static")
        camera = next(t for t in static.transforms if t.child_frame_id == "camera_optical")
        assert camera.header.frame_id == "base_link"
        r = camera.transform.rotation
        assert (r.x, r.y, r.z, r.w) == (-0.5, 0.5, -0.5, 0.5)
        assert camera.transform.translation.z == BASE_FROM_CAMERA[2, 3]
        info = next(m.msg for m in messages if m.topic == "/camera/camera_info")
        np.testing.assert_array_equal(np.asarray(info.k).reshape(3, 3), bag.K)
        # the CDR handed to a player is what rosbags wrote
        first = next(reader.raw_messages(topics=["/camera/camera_info"]))
        assert first.data == bytes(STORE.serialize_cdr(camera_info(bag.stamps_ns[0], bag.K, WIDTH, HEIGHT),
                                                       "sensor_msgs/msg/CameraInfo"))


MARKER = "uint32 id\nstring label\nfloat64[] values\n"


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_a_type_only_the_bag_defines_is_decoded_from_its_schema(tmp_path, storage):
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(MARKER, "riav_test_msgs/msg/Marker"))
    marker = store.types["riav_test_msgs/msg/Marker"](id=7, label="left", values=np.array([1.5, -2.0]))
    with Writer(tmp_path / "b", version=9, storage_plugin=storage) as w:
        conn = w.add_connection("/markers", "riav_test_msgs/msg/Marker", typestore=store)
        w.write(conn, START_NS, store.serialize_cdr(marker, "riav_test_msgs/msg/Marker"))
    with open_bag(tmp_path / "b") as reader:
        (message,) = list(reader.messages())
    assert (message.msg.id, message.msg.label, list(message.msg.values)) == (7, "left", [1.5, -2.0])


def test_unreadable_sqlite3_bags_are_bag_errors(tmp_path):
    bag = tmp_path / "broken"
    bag.mkdir()
    (bag / "broken_0.db3").write_bytes(b"SQLite format 3\x00" + b"\x00" * 100)
    with pytest.raises(BagError, match="sqlite3"):
        open_bag(bag / "broken_0.db3")


# --------------------------------------------------------------------------------------------- replay

@pytest.fixture(scope="module")
def packaged_model():
    import riav_core
    return riav_core.load_model(None)


def _depths(path) -> dict[int, np.ndarray]:
    with BagReader(path) as r:
        return {m.msg.header.stamp.sec * 10**9 + m.msg.header.stamp.nanosec:
                np.frombuffer(bytes(m.msg.data), np.float32).reshape(m.msg.height, m.msg.width)
                for m in r.messages(topics=["/depth/image"])}


@pytest.mark.slow
def test_sqlite3_png_tf_bag_replays_like_the_plain_demo_bag(bags, packaged_model):
    """Same scene two ways: raw rgb8 + PoseStamped (MCAP, this project's writer) against PNG CompressedImage +
    TF chain map->odom->base_link->camera_optical + compressedDepth ground truth (sqlite3, rosbags)."""
    root, params = bags["root"], make_params(overrides=SMALL)
    demo = make_demo_bag(root / "demo.mcap", frames=FRAMES, width=WIDTH, height=HEIGHT, fps=FPS)
    reference = replay(demo.path, root / "reference.mcap", topics=DEMO_TOPICS, params=params, model=packaged_model)
    robot = replay(bags["sqlite3"].path, root / "robot.mcap", params=params, model=packaged_model,
                   topics=ReplayTopics(gt_depth=bags["sqlite3"].topics["gt"], pose_frames=TF_FRAMES))
    assert robot.drops == {} and robot.frames == FRAMES
    assert robot.predictions == reference.predictions >= 2
    ref, got = _depths(root / "reference.mcap"), _depths(root / "robot.mcap")
    assert sorted(got) == sorted(ref)
    for stamp in ref:  # poses composed through TF differ from the originals by float rounding only
        np.testing.assert_allclose(got[stamp], ref[stamp], atol=0.02)
    # ground truth from compressedDepth (millimetres) scores like the 32FC1 original
    assert robot.evaluation.scored == reference.evaluation.scored == reference.predictions
    for name, value in reference.evaluation.overall.items():
        assert robot.evaluation.overall[name] == pytest.approx(value, rel=0.01, abs=0.003), name


@pytest.mark.slow
def test_mcap_jpeg_tf_bag_replays_and_a_missing_frame_is_a_clear_error(bags, packaged_model, capsys):
    root, params = bags["root"], make_params(overrides=SMALL)
    summary = replay(bags["mcap"].path, root / "jpeg.mcap", params=params, model=packaged_model,
                     topics=ReplayTopics(gt_depth="/camera/depth/ground_truth", pose_frames=TF_FRAMES))
    assert summary.frames == FRAMES and summary.drops == {} and summary.predictions >= 2
    assert summary.evaluation.scored == summary.predictions
    # JPEG costs accuracy, not much: still the packaged weights' league on this scene
    assert summary.evaluation.overall["abs_rel"] < 0.35
    code = replay_main([str(bags["mcap"].path), "-o", str(root / "never.mcap"), "--pose-frames", "map",
                        "camera_color_optical_frame", "-q"])
    err = capsys.readouterr().err
    assert code == 1 and "camera_color_optical_frame" in err
    assert "frames seen: base_link, camera_optical, map, odom" in err
    assert not (root / "never.mcap").exists()


def test_a_tf_gap_drops_the_image_with_a_counted_reason(bags, tiny_model):
    """max_pose_gap below the TF spacing: only images at a transform's exact stamp keep a pose (all of them
    here), so shifting the tolerance cannot drop any; an image stamped between transforms does drop."""
    root = bags["root"]
    params = make_params(overrides={**SMALL, "max_pose_gap": 0.01})
    summary = replay(bags["sqlite3"].path, root / "gap.mcap", params=params, model=tiny_model,
                     topics=ReplayTopics(pose_frames=TF_FRAMES))
    assert summary.drops == {} and summary.synced == FRAMES
    shifted = root / "shifted"
    write_robot_bag(shifted, storage="sqlite3", frames=3, image_stamp_offset_ns=50_000_000)
    summary = replay(shifted, root / "shifted.mcap", params=params, model=tiny_model,
                     topics=ReplayTopics(pose_frames=TF_FRAMES))
    assert summary.drops == {"pose_gap": 2, "pose_timeout": 1} and summary.synced == 0


@pytest.mark.parametrize("window", [{}, {"start": 0.3, "duration": 1.1}, {"max_frames": 3}],
                         ids=["whole bag", "time window", "max frames"])
@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_copied_inputs_carry_every_tf_message_the_poses_came_from(bags, tmp_path, tiny_model, storage, window):
    """--copy-inputs with --pose-frames: OUTPUT holds every /tf and /tf_static message, byte for byte as
    recorded, in log-time order with the rest (also the ones before a --start and after the window or
    --max-frames, which the poses used too), /tf_static still latched; so the copy replays by itself."""
    bag, params = bags[storage], make_params(overrides=SMALL)
    out = tmp_path / "copy.mcap"
    summary = replay(bag.path, out, params=params, model=tiny_model, copy_inputs=True,
                     topics=ReplayTopics(pose_frames=TF_FRAMES), **window)
    assert summary.predictions >= 1 and summary.drops == {}
    tf_topics = ["/tf", "/tf_static"]
    with open_bag(bag.path) as reader:
        recorded = [(m.topic, m.log_time_ns, m.data) for m in reader.raw_messages(topics=tf_topics)]
    assert len(recorded) == 1 + 2 * FRAMES - 1
    with BagReader(out) as reader:
        assert [(m.topic, m.log_time_ns, m.data) for m in reader.raw_messages(topics=tf_topics)] == recorded
        assert reader.topics["/tf_static"].qos[0]["durability"] == "transient_local"
        static = next(reader.messages(topics=["/tf_static"])).msg           # decoded from the copied schema
        assert sorted(ts.child_frame_id for ts in static.transforms) == ["camera_optical", "odom"]
    with open(out, "rb") as fh:                                             # file order, not the index's
        log_times = [m.log_time for _, _, m in make_reader(fh).iter_messages(log_time_order=False)]
    assert log_times == sorted(log_times)
    again = replay(out, tmp_path / "again.mcap", params=params, model=tiny_model,
                   topics=ReplayTopics(pose_frames=TF_FRAMES))
    assert again.predictions == summary.predictions
    first, second = _depths(out), _depths(tmp_path / "again.mcap")
    assert sorted(first) == sorted(second)
    for stamp, depth in first.items():
        np.testing.assert_array_equal(second[stamp], depth)


# ---------------------------------------------------------------------------------------- topic choice

def _image_bag(path, topics: dict[str, str]):
    """One frame per topic; ``topics`` maps a name to 'colour' (PNG CompressedImage) or 'depth' (32FC1 Image)."""
    import cv2
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="c")
        info = w.add_connection("/camera/camera_info", "sensor_msgs/msg/CameraInfo", typestore=STORE)
        w.write(info, 1, STORE.serialize_cdr(camera_info(1, np.eye(3) * [[9], [9], [1]], 8, 8),
                                             "sensor_msgs/msg/CameraInfo"))
        pose = w.add_connection("/camera/pose", "geometry_msgs/msg/PoseStamped", typestore=STORE)
        w.write(pose, 1, STORE.serialize_cdr(T["geometry_msgs/msg/PoseStamped"](
            header=header, pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))),
            "geometry_msgs/msg/PoseStamped"))
        for name, kind in topics.items():
            if kind == "colour":
                png = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].reshape(-1)
                msg, typ = T["sensor_msgs/msg/CompressedImage"](header=header, format="rgb8; png compressed bgr8",
                                                               data=png), "sensor_msgs/msg/CompressedImage"
            else:
                data = np.ones((8, 8), np.float32).view(np.uint8).reshape(-1)
                msg, typ = T["sensor_msgs/msg/Image"](header=header, height=8, width=8, encoding="32FC1",
                                                     is_bigendian=0, step=32, data=data), "sensor_msgs/msg/Image"
            conn = w.add_connection(name, typ, typestore=STORE)
            w.write(conn, 2, STORE.serialize_cdr(msg, typ))
    return path


def test_image_topic_choice_never_takes_depth_and_refuses_ambiguity(tmp_path, tiny_model):
    params = make_params(overrides=SMALL)
    # colour only under .../compressed beside a raw depth Image: the depth topic must never be taken as the image
    bag = _image_bag(tmp_path / "one", {"/camera/image_raw/compressed": "colour",
                                        "/camera/depth/ground_truth": "depth"})
    summary = replay(bag, tmp_path / "one.mcap", params=params, model=tiny_model)
    assert summary.frames == 1 and "unknown_encoding" not in summary.drops
    # a default name that is missing, two colour candidates: exit 1 naming both
    bag = _image_bag(tmp_path / "two", {"/left/image_rect/compressed": "colour",
                                        "/right/image_rect/compressed": "colour", "/depth/image": "depth"})
    with pytest.raises(ReplayError, match="several colour image topics") as err:
        replay(bag, tmp_path / "two.mcap", params=params, model=tiny_model)
    assert "/left/image_rect/compressed" in str(err.value) and "/right/image_rect/compressed" in str(err.value)
    assert "/depth/image" not in str(err.value).split("could be it:")[1]
    # a depth topic named as the colour input is refused, not replayed into drops
    with pytest.raises(ReplayError, match="a depth image, not colour"):
        replay(bag, tmp_path / "three.mcap", params=params, model=tiny_model, topics=ReplayTopics(image="/depth/image"))
    assert not (tmp_path / "two.mcap").exists() and not (tmp_path / "three.mcap").exists()


@pytest.mark.slow
def test_riav_eval_scores_a_sqlite3_bag_with_tf_poses(bags, tmp_path, capsys):
    from riav_ros.tools import eval_cli  # riav-eval: riav_core's evaluation CLI plus --bag
    sqlite3 = bags["sqlite3"]
    code = eval_cli.main(["--bag", str(sqlite3.path), "--gt-depth", sqlite3.topics["gt"], "--pose-frames", *TF_FRAMES,
                     "--size", "96x64", "--gru-iters", "2", "--quiet", "--json", str(tmp_path / "eval.json")])
    assert code == 0
    report = json.loads((tmp_path / "eval.json").read_text())["model"]
    assert report["overall"]["predictions"] >= 2 and report["setup"]["topics"]["pose_frames"] == list(TF_FRAMES)
    assert 0.0 < report["overall"]["abs_rel"] < 0.35


def test_a_rectified_stream_uses_p_and_is_not_undistorted(tmp_path, tiny_model):
    """camera_info of an image_rect stream: the raw camera's D (non-zero) and K, and the rectified P."""
    P = np.array([[80.0, 0.0, 50.0, 0.0], [0.0, 82.0, 30.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    bag = write_robot_bag(tmp_path / "rect", storage="sqlite3", frames=3, d=(0.2, -0.1, 0.0, 0.0, 0.0), P=P)
    outputs: list = []
    params = make_params(overrides={**SMALL, "input_rectified": True})
    summary = replay(bag.path, tmp_path / "rect.mcap", params=params, model=tiny_model,
                     topics=ReplayTopics(pose_frames=TF_FRAMES),
                     on_output=lambda key, msg: outputs.append(msg) if key == "depth/camera_info" else None)
    assert summary.predictions >= 1 and outputs
    np.testing.assert_array_equal(outputs[0].k.reshape(3, 3), P[:, :3])  # same size in and out: P itself
    # without the parameter the raw K is used (and the image undistorted with it)
    outputs.clear()
    replay(bag.path, tmp_path / "raw.mcap", params=make_params(overrides=SMALL), model=tiny_model,
           topics=ReplayTopics(pose_frames=TF_FRAMES),
           on_output=lambda key, msg: outputs.append(msg) if key == "depth/camera_info" else None)
    np.testing.assert_array_equal(outputs[0].k.reshape(3, 3), bag.K)
    # a rectified stream whose P is empty is refused per camera_info, as a counted drop
    empty = write_robot_bag(tmp_path / "nop", storage="sqlite3", frames=2, P=np.zeros((3, 4)))
    summary = replay(empty.path, tmp_path / "nop.mcap", params=params, model=tiny_model,
                     topics=ReplayTopics(pose_frames=TF_FRAMES))
    assert summary.drops.get("camera_info_invalid") == 2 and summary.predictions == 0
