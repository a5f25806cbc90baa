"""pose_source tf: camera poses from live /tf + /tf_static, and frame checks on the pose topic.

The transforms: map -> odom static (a 90 degree yaw and a shift), odom -> base_link stamped every 0.1 s
(the robot drives along odom's x at 1 m/s) and base_link -> cam_optical static (the optical rotation: z
forward along base x, x right, y down, 0.2 m up). Expected poses are composed here by hand from those
numbers. The DDS tests run the console script and publish /tf_static transient-local, as tf2's static
broadcaster does.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

tf2_msgs = pytest.importorskip("tf2_msgs.msg", reason="tf2_msgs: scripts/build_tf2_msgs.sh builds it into the venv")
import rclpy  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import TransformStamped  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from riav_ros.messages import conversions as cv  # noqa: E402
from riav_ros.inputs.frame_checks import POSE_CHILD_FRAME, POSE_FRAME_CHANGED, PoseFrameCheck  # noqa: E402
from riav_ros.inputs.sync import FrameSynchronizer  # noqa: E402
from riav_ros.inputs.tf_live import LiveTransforms  # noqa: E402
from riav_ros.inputs.tf_poses import TfPoses  # noqa: E402

from conftest import unique_namespace  # noqa: E402
from test_node_dds import Tester, dds_node  # noqa: E402

TFMessage = tf2_msgs.TFMessage
UPSTREAM_TF_HASH = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"  # ROS 2 Jazzy's
S = math.sqrt(0.5)
MAP_FROM_ODOM = np.array([[0.0, -1, 0, 5], [1, 0, 0, -2], [0, 0, 1, 0], [0, 0, 0, 1]])  # yaw +90 deg, (5, -2, 0)
BASE_FROM_CAM = np.array([[0.0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0.2], [0, 0, 0, 1]])  # optical axes, 0.2 m up


def _transform(parent: str, child: str, seconds: float, xyz, quat_xyzw) -> TransformStamped:
    ts = TransformStamped()
    ts.header.stamp, ts.header.frame_id, ts.child_frame_id = cv.seconds_to_stamp(seconds), parent, child
    t, q = ts.transform.translation, ts.transform.rotation
    t.x, t.y, t.z = (float(v) for v in xyz)
    q.x, q.y, q.z, q.w = (float(v) for v in quat_xyzw)
    return ts


def static_tf() -> TFMessage:
    return TFMessage(transforms=[_transform("map", "odom", 0.0, (5, -2, 0), (0, 0, S, S)),
                                 _transform("base_link", "cam_optical", 0.0, (0, 0, 0.2), (-0.5, 0.5, -0.5, 0.5))])


def odom_tf(seconds: float, t0: float) -> TFMessage:
    """odom -> base_link at ``seconds``: x = seconds - t0 metres (1 m/s), no rotation."""
    return TFMessage(transforms=[_transform("odom", "base_link", seconds, (seconds - t0, 0, 0), (0, 0, 0, 1))])


def expected_cam_to_world(seconds: float, t0: float) -> np.ndarray:
    odom_from_base = np.eye(4)
    odom_from_base[0, 3] = seconds - t0
    return MAP_FROM_ODOM @ odom_from_base @ BASE_FROM_CAM


def test_the_quaternions_above_are_the_matrices_above():
    """The hand-written constants agree (else every expected pose below would be wrong)."""
    np.testing.assert_allclose(cv.transform_from_xyz_quat((5, -2, 0, 0, 0, S, S)), MAP_FROM_ODOM, atol=1e-12)
    np.testing.assert_allclose(cv.transform_from_xyz_quat((0, 0, 0.2, -0.5, 0.5, -0.5, 0.5)), BASE_FROM_CAM,
                               atol=1e-12)


def _synchronizer(drops: list, **kwargs) -> FrameSynchronizer:
    return FrameSynchronizer(max_pose_gap=0.15, on_drop=lambda reason, detail: drops.append((reason, detail)),
                             **kwargs)


def _tf_synchronizer(stream, drops: list, live: LiveTransforms | None = None) -> tuple[LiveTransforms,
                                                                                       FrameSynchronizer]:
    """A synchroniser whose poses come from `live` (LiveTransforms("map") by default) holding the static chain
    and one odometry transform at the stream's t0; the stream's camera_info already received."""
    live = live if live is not None else LiveTransforms("map")
    live.add(static_tf(), "/tf_static")
    live.add(odom_tf(stream.t0, stream.t0), "/tf")
    sync = _synchronizer(drops, pose_lookup=live.pose_at)
    sync.add_camera_info(stream.camera_info(0))
    return live, sync


def test_live_tf_gives_the_same_poses_as_replay_and_the_hand_composed_chain(synthetic_stream):
    """The same transforms fed live (LiveTransforms -> pose_lookup) and as replay does (TfPoses -> add_pose)."""
    stream = synthetic_stream(t0=100.0, dt=0.1)
    t0 = stream.t0
    live = LiveTransforms("map")
    live.add(static_tf(), "/tf_static")
    live_drops: list = []
    live_sync = _synchronizer(live_drops, pose_lookup=live.pose_at)
    replay_live = LiveTransforms("map")  # the replay side: the tree of a bag holding the same messages
    replay_live.add(static_tf(), "/tf_static")
    replay_drops: list = []
    replay_sync = _synchronizer(replay_drops)
    live_sync.add_camera_info(stream.camera_info(0))
    replay_sync.add_camera_info(stream.camera_info(0))
    for k in range(12):  # TF every 0.1 s, offset by 0.05 s from the images: every image pose is interpolated
        live.add(odom_tf(t0 - 0.05 + 0.1 * k, t0), "/tf")
        replay_live.add(odom_tf(t0 - 0.05 + 0.1 * k, t0), "/tf")
    replay = TfPoses(replay_live.tree, "map", "cam_optical")
    for i in range(10):
        image = stream.image(i)
        (got,) = live_sync.add_image(image)
        replay_sync.add_pose(replay.pose_at(image, 0.15))
        (want,) = replay_sync.add_image(image)
        assert np.array_equal(got.cam_to_world, want.cam_to_world)  # bit for bit
        np.testing.assert_allclose(got.cam_to_world, expected_cam_to_world(stream.stamp(i), t0), atol=1e-9)
    assert live_drops == [] and replay_drops == []


def test_an_image_newer_than_the_transforms_waits_for_them(synthetic_stream):
    stream = synthetic_stream(t0=50.0, dt=0.1)
    drops: list = []
    live, sync = _tf_synchronizer(stream, drops)
    assert sync.add_image(stream.image(1)) == [] and sync.pending_count == 1  # 50.1 s: TF only reaches 50.0 s
    live.add(odom_tf(50.15, 50.0), "/tf")
    (frame,) = sync.retry_pending()
    assert frame.stamp == pytest.approx(50.1) and drops == [] and sync.pending_count == 0
    np.testing.assert_allclose(frame.cam_to_world[:3, 3], [5.0, -2 + 0.1, 0.2], atol=1e-9)  # x 0.1 m in odom


def test_a_missing_link_is_a_counted_drop_naming_the_frames_seen(synthetic_stream):
    stream = synthetic_stream(t0=10.0, frame_id="camera_link_optical")
    drops: list = []
    _, sync = _tf_synchronizer(stream, drops)
    assert sync.add_image(stream.image(0)) == [] and sync.pending_count == 0
    ((reason, detail),) = drops
    assert reason == "no_transform" and "'camera_link_optical'" in detail
    assert "frames seen: base_link, cam_optical, map, odom" in detail


def test_camera_frame_overrides_the_image_frame(synthetic_stream):
    stream = synthetic_stream(t0=10.0, frame_id="")
    drops: list = []
    _, sync = _tf_synchronizer(stream, drops, LiveTransforms("/map", camera_frame="base_link"))
    (frame,) = sync.add_image(stream.image(0))
    np.testing.assert_allclose(frame.cam_to_world, MAP_FROM_ODOM, atol=1e-12)  # base_link at odom's origin


def test_a_clock_jump_keeps_the_static_transforms_and_forgets_the_stamped_ones():
    live = LiveTransforms("map")
    live.add(static_tf(), "/tf_static")
    live.add(odom_tf(100.0, 100.0), "/tf")
    live.clear()
    np.testing.assert_allclose(live.tree.lookup("odom", "map", 3.0), np.linalg.inv(MAP_FROM_ODOM), atol=1e-12)
    live.add(odom_tf(1.0, 1.0), "/tf")  # 99 s older than before the clear: taken, not refused as old data
    np.testing.assert_allclose(live.tree.lookup("map", "base_link", 1.0), MAP_FROM_ODOM, atol=1e-12)
    assert live.tree.refused["old_data"] == 0


# ---------------------------------------------------------------------------- frame checks, no DDS

def _odometry(child: str, frame: str = "map"):
    from nav_msgs.msg import Odometry

    msg = Odometry()
    msg.header.frame_id, msg.child_frame_id = frame, child
    msg.pose.pose.orientation.w = 1.0
    return msg


def test_odometry_child_frame_is_checked_against_camera_from_pose_frame():
    identity = PoseFrameCheck(identity_extrinsic=True)
    assert identity.check(_odometry("cam_optical"), "cam_optical") is None
    first = identity.check(_odometry("base_link"), "cam_optical")
    assert "child_frame_id 'base_link' is not the camera frame 'cam_optical'" in first
    assert identity.check(_odometry("base_link"), "cam_optical") is None  # said once, counted always
    assert identity.counts[POSE_CHILD_FRAME] == 2 and "(2 pose messages" in identity.warnings[0]
    extrinsic = PoseFrameCheck(identity_extrinsic=False)
    assert extrinsic.check(_odometry("base_link"), "cam_optical") is None
    assert "moves the camera a second time" in extrinsic.check(_odometry("cam_optical"), "cam_optical")
    assert extrinsic.counts == {POSE_CHILD_FRAME: 1}


# ------------------------------------------------------------------------------------- over DDS

def _stamp(seconds: float) -> Time:
    return cv.seconds_to_stamp(seconds)


@pytest.fixture
def tf_node(tiny_checkpoint):
    namespace = unique_namespace("riav_tf")
    proc = dds_node(tiny_checkpoint, "-p", "pose_source:=tf", "-p", "max_pose_gap:=0.15", namespace=namespace)
    yield proc, namespace
    proc.stop()


def _tf_publishers(node):
    static_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
    return (node.create_publisher(TFMessage, "/tf", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)),
            node.create_publisher(TFMessage, "/tf_static", static_qos))


@pytest.mark.ros
@pytest.mark.timeout(240)
def test_the_node_predicts_from_tf_over_dds_and_counts_a_missing_link(tf_node, synthetic_stream):
    proc, namespace = tf_node
    ctx = Context()
    rclpy.init(context=ctx)
    tester = Tester(ctx, namespace)
    try:
        pub_tf, pub_static = _tf_publishers(tester.node)
        pub_static.publish(static_tf())  # before the node subscribes: transient local delivers it later
        stream = synthetic_stream(t0=300.0, dt=0.1)
        t0 = stream.t0
        assert tester.spin_until(lambda: proc.proc.poll() is None and pub_tf.get_subscription_count() > 0
                                 and pub_static.get_subscription_count() > 0
                                 and tester.pub_image.get_subscription_count() > 0, 90.0), proc.output
        hashes = {str(info.topic_type_hash) for topic in ("/tf", "/tf_static")
                  for info in tester.node.get_subscriptions_info_by_topic(topic)}
        assert hashes == {UPSTREAM_TF_HASH}, hashes  # the node's subscriptions carry the upstream type hash
        assert tester.spin_until(lambda: tester.status("inference") is not None, 30.0), proc.output
        tester.spin_for(0.5)

        def send(i: int) -> None:
            tester.pub_info.publish(stream.camera_info(i))
            pub_tf.publish(odom_tf(stream.stamp(i) - 0.05, t0))
            pub_tf.publish(odom_tf(stream.stamp(i) + 0.05, t0))
            tester.spin_for(0.03)
            tester.pub_image.publish(stream.image(i))

        predicted = None
        for i in range(8):
            send(i)
            stamp = stream.image(i).header.stamp
            if tester.spin_until(lambda: stamp in tester.depth_stamps(), 15.0 if i else 2.0):
                predicted = i
                break
        assert predicted is not None, proc.output
        assert tester.spin_until(lambda: int(tester.value("inputs", "pose received", "0")) >= 2, 10.0)
        # an image of a frame no transform names: counted as no_transform, the node keeps running
        lost = stream.image(predicted + 1)
        lost.header.frame_id = "camera_link_optical"
        tester.pub_info.publish(stream.camera_info(predicted + 1))
        pub_tf.publish(odom_tf(stream.stamp(predicted + 1) + 0.05, t0))
        tester.spin_for(0.03)
        tester.pub_image.publish(lost)
        assert tester.spin_until(lambda: tester.value("inference", "drops no_transform") == "1", 20.0), \
            (tester.status("inference"), proc.output)
        assert any("no_transform" in line and "frames seen: base_link, cam_optical, map, odom" in line
                   for line in proc.lines), proc.output
        assert proc.proc.poll() is None, proc.output
    finally:
        tester.close()
        rclpy.try_shutdown(context=ctx)


@pytest.mark.ros
@pytest.mark.timeout(180)
def test_a_pose_in_another_frame_is_a_warning_once_and_a_counter_over_dds(tiny_checkpoint, synthetic_stream):
    namespace = unique_namespace("riav_frames")
    proc = dds_node(tiny_checkpoint, namespace=namespace)
    ctx = Context()
    rclpy.init(context=ctx)
    tester = Tester(ctx, namespace)
    try:
        tester.wait_connected(proc)
        stream = synthetic_stream(t0=700.0)
        for i in range(3):
            tester.pub_pose.publish(stream.pose(i))
            tester.spin_for(0.05)
        for i in range(3, 5):
            pose = stream.pose(i)
            pose.header.frame_id = "odom"  # a second SLAM output, in its own world frame
            tester.pub_pose.publish(pose)
            tester.spin_for(0.05)
        assert tester.spin_until(lambda: f"counted as {POSE_FRAME_CHANGED}" in tester.value("inputs", "input warnings",
                                                                                             ""), 20.0), proc.output
        status = tester.status("inputs")
        assert status.level == DiagnosticStatus.WARN
        assert "a pose in frame 'odom' after poses in 'map'" in status.message
        assert tester.spin_until(lambda: "(2 pose messages" in tester.value("inputs", "input warnings", ""), 10.0)
        logged = [line for line in proc.lines if "a pose in frame 'odom'" in line]
        assert len(logged) == 1 and "WARN" in logged[0], proc.output
    finally:
        tester.close()
        rclpy.try_shutdown(context=ctx)
        proc.stop()
