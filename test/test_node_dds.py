"""riav-depth-node end to end over real DDS: the console script in a subprocess, a synthetic posed stream in.

Loopback-only DDS and a domain per run come from conftest.py; every wait is a sliced spin with a deadline
(never a blocking rclpy.spin). The node runs the tiny random-weight base model at 96x64 with 2 GRU
iterations and 1 measurement frame, the smallest settings that still exercise every path.
"""
from __future__ import annotations

import itertools
import signal
import struct
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.srv import SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2

from riav_ros.messages import conversions as cv
from riav_ros.messages.image_codec import compressed_depth_to_metres
from riav_ros.pipeline.params import OUTPUT_TOPICS

from conftest import unique_namespace
from node_process import NodeProcess

pytestmark = pytest.mark.ros

NAMESPACE = unique_namespace("riav_test")  # the module's shared node; no other run sharing the domain uses it
NODE = "depth_under_test"
_stream_bases = itertools.count(1000.0, 100.0)  # every test jumps the clock: the node starts it afresh


def dds_node(checkpoint: Path, *extra: str, namespace: str = NAMESPACE,
             env: dict[str, str] | None = None) -> NodeProcess:
    """The node under test: diagnostics every 0.2 s, inputs stale after 1 s, the image on camera/image_raw."""
    return NodeProcess(checkpoint, "-p", "diagnostics_period:=0.2", "-p", "stale_input_timeout:=1.0",
                       "-r", f"__node:={NODE}", "-r", "image:=camera/image_raw", *extra, namespace=namespace, env=env)


class Tester:
    """The test's side of the graph: publishers for the node's inputs, subscribers for its outputs."""

    __test__ = False  # a helper, not a test class

    def __init__(self, ctx: Context, namespace: str = NAMESPACE) -> None:
        self.namespace, self.fqn = namespace, f"{namespace}/{NODE}"
        self.node = rclpy.create_node("riav_dds_tester", context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        n = self.node
        self.pub_image = n.create_publisher(Image, f"{namespace}/camera/image_raw", 10)
        self.pub_info = n.create_publisher(CameraInfo, f"{namespace}/camera_info", 10)
        self.pub_pose = n.create_publisher(PoseStamped, f"{namespace}/pose", 10)
        self.received: dict[str, list] = {"depth": [], "depth/camera_info": [], "points": [], "confidence": []}
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        for key, msg_type in (("depth", Image), ("depth/camera_info", CameraInfo), ("points", PointCloud2),
                              ("confidence", Image)):
            n.create_subscription(msg_type, f"{namespace}/{OUTPUT_TOPICS[key]}", self.received[key].append, reliable)
        self.diagnostics: list[DiagnosticArray] = []
        n.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        if any(s.name.startswith(self.fqn + ":") for s in msg.status):
            self.diagnostics.append(msg)

    def spin_until(self, predicate, timeout: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not predicate():
            self.executor.spin_once(timeout_sec=0.02)
        return bool(predicate())

    def spin_for(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def wait_connected(self, proc: NodeProcess, timeout: float = 60.0) -> None:
        ok = self.spin_until(lambda: proc.proc.poll() is None and all(
            p.get_subscription_count() > 0 for p in (self.pub_image, self.pub_info, self.pub_pose))
            and self.node.count_publishers(f"{self.namespace}/depth/image") > 0
            and self.node.count_publishers(f"{self.namespace}/points") > 0, timeout)
        assert ok, f"node did not come up:\n{proc.output}"
        # /diagnostics arriving shows the node -> tester direction works; the extra spin lets the remaining
        # endpoint matches settle (a best-effort message sent before the reader matched is simply lost).
        assert self.spin_until(lambda: self.status("inference") is not None, 30.0), proc.output
        self.spin_for(0.5)

    def start_sequence(self, stream, tries: int = 5) -> int:
        """Send frames 0, 1, ... until one is predicted (frame 0 only starts the keyframe buffer).

        Returns the index of the next frame to send; retries cover a frame lost while discovery settles.
        """
        self.send_frame(stream, 0)
        for i in range(1, 1 + tries):
            stamp = stream.image(i).header.stamp
            self.send_frame(stream, i)
            if self.spin_until(lambda: stamp in self.depth_stamps(), 15.0):
                return i + 1
        raise AssertionError("the node never predicted a frame")

    def status(self, kind: str) -> DiagnosticStatus | None:
        for array in reversed(self.diagnostics):
            for status in array.status:
                if status.name == f"{self.fqn}: {kind}":
                    return status
        return None

    def value(self, kind: str, key: str, default: str | None = None) -> str | None:
        status = self.status(kind)
        return default if status is None else {kv.key: kv.value for kv in status.values}.get(key, default)

    def send_frame(self, stream, i: int, *, image: Image | None = None, info: CameraInfo | None = None) -> None:
        """camera_info and pose first, then (a moment later) the image, as a camera + SLAM stack would."""
        self.pub_info.publish(info or stream.camera_info(i))
        self.pub_pose.publish(stream.pose(i))
        self.spin_for(0.03)
        self.pub_image.publish(image or stream.image(i))

    def depth_stamps(self) -> list:
        return [m.header.stamp for m in self.received["depth"]]

    def send_and_wait_for_depth(self, stream, i: int, timeout: float = 60.0) -> Image:
        stamp = stream.image(i).header.stamp
        self.send_frame(stream, i)
        assert self.spin_until(lambda: stamp in self.depth_stamps() and any(
            m.header.stamp == stamp for m in self.received["points"]) and any(
            m.header.stamp == stamp for m in self.received["depth/camera_info"]), timeout), \
            f"no depth for frame {i}"
        return next(m for m in self.received["depth"] if m.header.stamp == stamp)

    def set_parameters(self, **values):
        client = self.node.create_client(SetParameters, f"{self.fqn}/set_parameters")
        assert self.spin_until(client.service_is_ready, 20.0)
        request = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        future = client.call_async(request)
        assert self.spin_until(future.done, 20.0)
        self.node.destroy_client(client)
        return future.result().results

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()


@pytest.fixture(scope="module")
def node_process(tiny_checkpoint):
    proc = dds_node(tiny_checkpoint)
    yield proc
    proc.stop()


@pytest.fixture
def make_tester():
    """Tester factory: the shared node's namespace by default, or a fresh node's own."""
    ctx = Context()
    rclpy.init(context=ctx)
    made: list[Tester] = []

    def make(namespace: str = NAMESPACE) -> Tester:
        made.append(Tester(ctx, namespace))
        return made[-1]

    try:
        yield make
    finally:
        for t in made:
            t.close()
        rclpy.try_shutdown(context=ctx)


@pytest.fixture
def tester(make_tester):
    return make_tester()


@pytest.fixture
def fresh_node(tiny_checkpoint, make_tester):
    """A node process of the test's own, in a namespace of its own, and a tester bound to it."""
    namespace = unique_namespace("riav_fresh")
    proc = dds_node(tiny_checkpoint, namespace=namespace)
    try:
        yield proc, make_tester(namespace)
    finally:
        proc.stop()


@pytest.fixture
def stream(synthetic_stream):
    return synthetic_stream(t0=next(_stream_bases))


@pytest.mark.timeout(180)
def test_depth_points_and_camera_info_over_dds(node_process, tester, stream):
    tester.wait_connected(node_process)
    first = tester.start_sequence(stream)
    for i in (first, first + 1):
        depth = tester.send_and_wait_for_depth(stream, i)
        image = stream.image(i)
        assert depth.header.stamp == image.header.stamp and depth.header.frame_id == "cam_optical"
        assert (depth.encoding, depth.width, depth.height, depth.step, depth.is_bigendian) == ("32FC1", 96, 64, 384, 0)
        values = cv.image_to_numpy(depth)
        assert np.isfinite(values).any() and (values[np.isfinite(values)] > 0).all()
        info = next(m for m in tester.received["depth/camera_info"] if m.header.stamp == image.header.stamp)
        assert info.header.frame_id == "cam_optical" and (info.width, info.height) == (96, 64)
        # 160x128 -> 96x64: fx 120 * 0.6, fy 120 * 0.5, cx (79.5 + 0.5) * 0.6 - 0.5, cy (63.5 + 0.5) * 0.5 - 0.5
        np.testing.assert_allclose(info.k.reshape(3, 3), [[72.0, 0, 47.5], [0, 60.0, 31.5], [0, 0, 1]])
        cloud = next(m for m in tester.received["points"] if m.header.stamp == image.header.stamp)
        assert cloud.header.frame_id == "cam_optical" and (cloud.height, cloud.width) == (64, 96)
        assert [f.name for f in cloud.fields] == ["x", "y", "z", "rgb"] and cloud.point_step == 16
    assert tester.received["confidence"] == []  # the base variant has no confidence head
    assert tester.spin_until(lambda: tester.value("inference", "model_variant") == "base", 10.0)
    assert tester.value("inference", "device") == "cpu"
    assert node_process.proc.poll() is None, node_process.output


@pytest.mark.timeout(180)
def test_gru_iters_changed_through_set_parameters_is_used_by_the_next_prediction(node_process, tester, stream):
    tester.wait_connected(node_process)

    def used_iters(depth: Image) -> str | None:
        stamp = f"{depth.header.stamp.sec}.{depth.header.stamp.nanosec:09d}"
        ok = tester.spin_until(lambda: tester.value("inference", "last prediction stamp") == stamp, 10.0)
        return tester.value("inference", "last prediction gru_iters") if ok else None

    i = tester.start_sequence(stream)
    assert used_iters(tester.received["depth"][-1]) == "2"  # from -p on the command line

    (result,) = tester.set_parameters(gru_iters=3)
    assert result.successful, result.reason
    assert used_iters(tester.send_and_wait_for_depth(stream, i)) == "3"

    (out_of_range,) = tester.set_parameters(gru_iters=99)
    assert not out_of_range.successful and "range" in out_of_range.reason
    (crossed,) = tester.set_parameters(min_depth=30.0)
    assert not crossed.successful and "must be smaller than max_depth" in crossed.reason
    (read_only,) = tester.set_parameters(checkpoint="/elsewhere.pt")
    assert not read_only.successful and "read-only" in read_only.reason
    assert used_iters(tester.send_and_wait_for_depth(stream, i + 1)) == "3"  # rejected changes changed nothing
    (back,) = tester.set_parameters(gru_iters=2)
    assert back.successful


@pytest.mark.timeout(120)
def test_pose_publishers_of_another_type_are_reported_in_the_log_and_diagnostics(node_process, tester):
    tester.wait_connected(node_process)
    context = Context()  # a participant of its own: one participant cannot hold two types on one topic
    rclpy.init(context=context)
    odometry_node = rclpy.create_node("riav_odometry_source", context=context)
    odometry_node.create_publisher(Odometry, f"{NAMESPACE}/pose", 10)  # the node expects PoseStamped
    try:
        assert tester.spin_until(lambda: "nav_msgs/msg/Odometry" in tester.value("inputs", "input warnings", ""),
                                 30.0), tester.status("inputs")
        status = tester.status("inputs")
        assert status.level == DiagnosticStatus.WARN and "but pose_msg_type is PoseStamped" in status.message
        assert "set pose_msg_type:=Odometry" in status.message
        assert tester.spin_until(lambda: f"{NAMESPACE}/pose has publishers of nav_msgs/msg/Odometry"
                                 in node_process.output, 10.0), node_process.output
    finally:
        odometry_node.destroy_node()
        rclpy.try_shutdown(context=context)
    assert tester.spin_until(lambda: tester.value("inputs", "input warnings") == "", 30.0), tester.status("inputs")


@pytest.mark.timeout(180)
def test_compressed_depth_image_rect_16uc1_and_the_outputs_status_over_dds(node_process, tester, stream):
    extra: dict[str, list] = {"depth/compressedDepth": [], "image_rect": [], "image_rect/camera_info": []}
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    for key, msg_type in (("depth/compressedDepth", CompressedImage), ("image_rect", Image),
                          ("image_rect/camera_info", CameraInfo)):
        tester.node.create_subscription(msg_type, f"{NAMESPACE}/{OUTPUT_TOPICS[key]}", extra[key].append, reliable)
    tester.wait_connected(node_process)
    assert tester.spin_until(lambda: all(tester.node.count_publishers(f"{NAMESPACE}/{OUTPUT_TOPICS[key]}") > 0
                                         for key in extra), 20.0)

    def of(key: str, stamp) -> object | None:
        return next((m for m in extra[key] if m.header.stamp == stamp), None)

    i = tester.start_sequence(stream)
    depth = tester.send_and_wait_for_depth(stream, i)
    stamp = depth.header.stamp
    assert tester.spin_until(lambda: all(of(key, stamp) is not None for key in extra), 15.0), \
        {key: len(v) for key, v in extra.items()}
    compressed, rect, rect_info = (of(key, stamp) for key in extra)
    assert compressed.format == "32FC1; compressedDepth png" and compressed.header.frame_id == "cam_optical"
    metres = cv.image_to_numpy(depth).astype(np.float64)
    decoded = compressed_depth_to_metres(compressed).astype(np.float64)
    quant_a = struct.unpack("<iff", bytes(compressed.data)[:12])[1]  # the step is depth**2 / A
    assert (np.abs(decoded - metres) <= 0.5 * metres ** 2 / quant_a * 1.01 + 1e-6).all()
    assert (rect.encoding, rect.width, rect.height, rect.header.frame_id) == ("rgb8", 96, 64, "cam_optical")
    expected = cv2.resize(cv.image_to_rgb8(stream.image(i)), (96, 64), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(cv.image_to_numpy(rect), expected)
    np.testing.assert_allclose(rect_info.k.reshape(3, 3), [[72.0, 0, 47.5], [0, 60.0, 31.5], [0, 0, 1]])

    (refused,) = tester.set_parameters(min_confidence=0.5)  # the tiny model is the base variant
    assert not refused.successful and "needs a model with a confidence head" in refused.reason
    (mm,) = tester.set_parameters(depth_encoding="16UC1")
    assert mm.successful, mm.reason
    try:
        depth_mm = tester.send_and_wait_for_depth(stream, i + 1)
        assert (depth_mm.encoding, depth_mm.step) == ("16UC1", 192)
        assert tester.spin_until(lambda: of("depth/compressedDepth", depth_mm.header.stamp) is not None, 15.0)
        assert of("depth/compressedDepth", depth_mm.header.stamp).format == "16UC1; compressedDepth png"
    finally:
        (back,) = tester.set_parameters(depth_encoding="32FC1")
        assert back.successful
    assert tester.spin_until(lambda: int(tester.value("outputs", "depth published", "0")) >= 2, 10.0)
    status = tester.status("outputs")
    values = {kv.key: kv.value for kv in status.values}
    assert values["depth wanted"] == "true" and float(values["depth rate (Hz)"]) > 0
    assert float(values["depth age (s)"]) < 30.0 and status.message.startswith("depth at ")


@pytest.mark.timeout(90)
def test_sigint_exits_with_code_0(fresh_node):
    proc, tester = fresh_node  # its own process: the module's shared node stays up for the other tests
    tester.wait_connected(proc)
    code = proc.stop(signal.SIGINT)
    assert code == 0 and "clean exit" in proc.output, proc.output
    namespaced_logger = proc.namespace.strip("/").replace("/", ".") + f".{NODE}"
    assert f"[{namespaced_logger}]: clean exit" in proc.output, proc.output


@pytest.mark.timeout(60)
@pytest.mark.parametrize("args, message", [
    (("-p", "inference_width:=100"), "inference_width"),
    (("-p", "checkpoint:=/nonexistent/model.pt"), "checkpoint not found"),
    (("-p", "gru_iter:=4"), "unknown parameter 'gru_iter'; did you mean gru_iters?"),
])
def test_invalid_start_up_parameters_exit_2_with_a_reason(tiny_checkpoint, args, message):
    proc = dds_node(tiny_checkpoint, *args, namespace=unique_namespace("riav_bad_start"))
    try:
        code = proc.proc.wait(45)
    finally:
        proc.stop()
    assert code == 2 and message in proc.output and "cannot start" in proc.output, proc.output


@pytest.mark.timeout(60)
def test_a_misspelt_key_in_a_params_file_exits_2_naming_it(tiny_checkpoint, tmp_path):
    params_file = tmp_path / "robot.yaml"
    params_file.write_text("/**:\n  ros__parameters:\n    gru_iters: 4\n    keyframe_pose_distanse: 0.2\n")
    proc = dds_node(tiny_checkpoint, "--params-file", str(params_file), namespace=unique_namespace("riav_typo"))
    try:
        code = proc.proc.wait(45)
    finally:
        proc.stop()
    assert code == 2 and "unknown parameter 'keyframe_pose_distanse'; did you mean keyframe_pose_distance?" \
        in proc.output, proc.output


@pytest.mark.timeout(240)
def test_bad_inputs_are_counted_the_node_survives_and_sigterm_exits_0(fresh_node, stream):
    proc, tester = fresh_node  # a fresh node: it must never have seen a camera_info
    try:
        tester.wait_connected(proc)
        # nothing published yet: the stale-input warning appears after stale_input_timeout (1 s)
        assert tester.spin_until(lambda: "stale input" in getattr(tester.status("inputs"), "message", ""), 20.0)
        assert tester.status("inputs").level == DiagnosticStatus.WARN

        def expect(reason: str, send) -> None:
            """Resend until the drop is reported: a best-effort message sent once may simply be lost."""
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline:
                send()
                if tester.spin_until(lambda: int(tester.value("inference", f"drops {reason}", "0")) >= 1, 1.0):
                    return
            raise AssertionError(f"drop {reason!r} not reported; diagnostics: {tester.status('inference')}\n"
                                 f"{proc.output}")

        def image_without_camera_info() -> None:  # no camera_info has ever been sent
            tester.pub_pose.publish(stream.pose(0))
            tester.spin_for(0.05)
            tester.pub_image.publish(stream.image(0))

        def image_with(**fields) -> Image:
            image = stream.image(0)
            for name, value in fields.items():
                setattr(image, name, value)
            return image

        def pose_with(**orientation) -> PoseStamped:
            pose = stream.pose(1.5)
            for name, value in orientation.items():
                setattr(pose.pose.orientation, name, value)
            return pose

        expect("no_camera_info", image_without_camera_info)
        expect("bad_size", lambda: tester.pub_image.publish(image_with(step=stream.image(0).step - 3)))
        expect("unknown_encoding", lambda: tester.pub_image.publish(image_with(encoding="yuv422")))
        expect("intrinsics_mismatch", lambda: tester.send_frame(stream, 1, info=stream.camera_info(1, width=320)))
        expect("pose_not_finite", lambda: tester.pub_pose.publish(pose_with(x=float("nan"))))
        expect("pose_not_rigid", lambda: tester.pub_pose.publish(pose_with(w=2.5)))
        expect("unsupported_distortion", lambda: tester.send_frame(
            stream, 2, info=stream.camera_info(2, d=(0.1, 0.2), model="unknown_model")))
        # the node is still alive and predicts once the inputs are good again
        assert proc.proc.poll() is None, proc.output
        good = stream.__class__(t0=stream.stamp(3))  # frames 3, 4, ... of the same clock, from the wall start
        i = tester.start_sequence(good)
        deadline = time.monotonic() + 20.0  # with all inputs flowing again the stale warning clears
        while time.monotonic() < deadline and tester.status("inputs").level != DiagnosticStatus.OK:
            tester.send_frame(good, i)
            tester.spin_for(0.1)
        assert tester.status("inputs").level == DiagnosticStatus.OK, tester.status("inputs")
        assert "dropped input" in proc.output  # each bad input was logged
    finally:
        code = proc.stop(signal.SIGTERM)
    assert code == 0, proc.output
