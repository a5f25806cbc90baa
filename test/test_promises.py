"""What the README promises about the node, its parameters, its drop reasons and riav-replay, one test each.

Pipeline-level promises run DepthPipeline with the tiny random-weight model of conftest.py; node-level ones
run a real DepthNode (in this process, or the console script in a subprocess) over loopback DDS, every wait
a sliced spin with a deadline and every input resent until it has been seen.
"""
from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from riav_ros.messages import conversions as cv
from riav_ros.bag import BagReader, BagWriter
from riav_ros.tools.demo import BAG_NAME, DEMO_TOPICS, OUTPUT_NAME, make_demo_bag
from riav_ros.pipeline.params import NodeParams
from riav_ros.pipeline.depth_pipeline import DepthPipeline
from riav_ros.tools.replay import main as replay_main, make_params, replay

from conftest import unique_namespace
from node_process import TINY_NODE, NodeProcess
from replay_process import signal_after_first_progress

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

pytestmark = pytest.mark.usefixtures("single_torch_thread")


# -------------------------------------------------------------------------------------- riav-replay CLI

@pytest.fixture(scope="module")
def small_bag(tmp_path_factory) -> Path:
    return make_demo_bag(tmp_path_factory.mktemp("promises") / "in.mcap", frames=10, width=96, height=64,
                         fps=3.0).path


def _tiny_args(checkpoint: Path) -> list[str]:
    return ["-p", f"checkpoint:={checkpoint}", *[a for k, v in TINY_NODE.items() for a in ("-p", f"{k}:={v}")], "-q"]


@pytest.mark.parametrize("args, message", [
    (["-p", "no_such_parameter:=1"], "unknown parameter"),
    (["-p", "gru_iters:=0"], "gru_iters=0 is outside"),
    (["-p", "gru_iters"], "name:=value"),
    (["--params-file", "/nonexistent/params.yaml"], "No such file"),
    (["--params-file", "BAD_YAML"], "parameter error"),
    (["--params-file", "BAD_VALUE"], "inference_width=100 must be a multiple of 32"),
])
def test_replay_exits_2_on_a_bad_parameter_or_params_file(small_bag, tmp_path, capsys, args, message):
    bad_yaml, bad_value = tmp_path / "bad.yaml", tmp_path / "bad_value.yaml"
    bad_yaml.write_text("/**:\n  ros__parameters: [1, 2\n")
    bad_value.write_text("/**:\n  ros__parameters:\n    inference_width: 100\n")
    args = [{"BAD_YAML": str(bad_yaml), "BAD_VALUE": str(bad_value)}.get(a, a) for a in args]
    out = tmp_path / "out.mcap"
    assert replay_main([str(small_bag), "-o", str(out), "-q", *args]) == 2
    assert message in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize("args, message", [
    (["--image", "/no/such/image"], "no image topic '/no/such/image'"),
    (["--image", DEMO_TOPICS.pose], "image topic /camera/pose has type geometry_msgs/msg/PoseStamped"),
    (["--pose", DEMO_TOPICS.image], "pose topic /camera/image_raw has type sensor_msgs/msg/Image"),
    (["--gt-depth", "/no/truth"], "no gt-depth topic"),
])
def test_replay_exits_1_on_a_missing_or_mistyped_topic(small_bag, tmp_path, capsys, tiny_checkpoint, args, message):
    out = tmp_path / "out.mcap"
    assert replay_main([str(small_bag), "-o", str(out), *_tiny_args(tiny_checkpoint), *args]) == 1
    assert message in capsys.readouterr().err and not out.exists()


def test_replay_namespace_prefixes_every_output_topic(small_bag, tmp_path, tiny_checkpoint):
    out = tmp_path / "ns.mcap"
    args = [str(small_bag), "-o", str(out), "--namespace", "/robot/front", *_tiny_args(tiny_checkpoint)]
    assert replay_main(args) == 0
    with BagReader(out) as reader:
        topics = set(reader.topics)
        depth = [m for m in reader.messages() if m.topic == "/robot/front/depth/image"]
    assert topics == {"/robot/front/depth/image", "/robot/front/depth/camera_info", "/robot/front/points"}
    assert len(depth) >= 3


def _shift_ground_truth(source: Path, target: Path, shift_ns: int) -> None:
    with BagReader(source) as reader, BagWriter(target) as writer:
        for m in reader.messages():
            msg = m.msg
            if m.topic == DEMO_TOPICS.gt_depth:
                total = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec + shift_ns
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(total, 10**9)
            writer.write(m.topic, msg, m.log_time_ns)


def test_gt_tolerance_decides_which_ground_truth_matches_a_prediction(small_bag, tmp_path, tiny_checkpoint):
    shifted = tmp_path / "shifted.mcap"
    _shift_ground_truth(small_bag, shifted, 3_000_000)  # ground truth stamped 3 ms after its image
    results = {}
    runs = (("default", []), ("wide", ["--gt-tolerance", "0.005"]), ("narrow", ["--gt-tolerance", "0.002"]))
    for name, extra in runs:
        out = tmp_path / f"{name}.mcap"
        assert replay_main([str(shifted), "-o", str(out), "--gt-depth", DEMO_TOPICS.gt_depth,
                            *_tiny_args(tiny_checkpoint), *extra]) == 0
        results[name] = json.loads((tmp_path / f"{name}_metrics.json").read_text())
    predictions = len(results["wide"]["per_prediction"])
    assert predictions >= 3
    assert results["default"]["scored"] == 0 and results["narrow"]["scored"] == 0  # 1 ms, 2 ms < 3 ms
    assert results["wide"]["scored"] == predictions


def test_any_other_error_still_finishes_the_output_and_the_metrics(small_bag, tmp_path, tiny_model, monkeypatch):
    """An unexpected exception in the read loop (here from the pipeline's pose input, after two predictions)
    propagates, but only after OUTPUT and the metrics of the frames done so far have been finished."""
    from rosbags.highlevel import AnyReader

    out = tmp_path / "failed.mcap"
    seen: list[str] = []
    on_pose = DepthPipeline.on_pose

    def failing_on_pose(self, msg):
        if seen.count("points") >= 2:
            raise RuntimeError("disk on fire")
        on_pose(self, msg)

    monkeypatch.setattr(DepthPipeline, "on_pose", failing_on_pose)
    with pytest.raises(RuntimeError, match="disk on fire"):
        replay(small_bag, out, topics=DEMO_TOPICS, params=make_params(overrides=TINY_NODE), model=tiny_model,
               on_output=lambda key, msg: seen.append(key))
    with AnyReader([out]) as reader:  # an independent reader opens the finished file
        counts: dict[str, int] = {}
        for connection, _, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
    assert counts == {"/depth/image": 2, "/depth/camera_info": 2, "/points": 2}
    metrics = json.loads((tmp_path / "failed_metrics.json").read_text())
    assert len(metrics["per_prediction"]) == 2


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_replay_cli_exits_130_on_sigterm_with_a_finished_output(small_bag, tmp_path, tiny_checkpoint):
    out = tmp_path / "sigterm.mcap"
    args = _tiny_args(tiny_checkpoint)[:-1] + ["-p", "gru_iters:=64", "--threads", "1"]  # slow: still running
    returncode, stdout, stderr = signal_after_first_progress(
        [str(BIN / "riav-replay"), str(small_bag), "-o", str(out), *args], signal.SIGTERM, timeout=90)
    assert returncode == 130, stderr
    assert "INTERRUPTED" in stdout
    from mcap.reader import make_reader

    with open(out, "rb") as fh:  # finished: an independent reader finds the summary section
        summary = make_reader(fh).get_summary()
    assert summary is not None
    assert {c.topic for c in summary.channels.values()} <= {"/depth/image", "/depth/camera_info", "/points"}


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_demo_cli_exits_130_on_sigterm_with_a_finished_output(small_bag, tmp_path, tiny_checkpoint):
    out_dir = tmp_path / "demo"
    out_dir.mkdir()
    (out_dir / BAG_NAME).write_bytes(small_bag.read_bytes())  # riav-demo replays a bag it finds in place
    nodes = [a for k, v in TINY_NODE.items() if k != "gru_iters" for a in ("-p", f"{k}:={v}")]
    returncode, stdout, stderr = signal_after_first_progress(
        [str(BIN / "riav-demo"), "--output-dir", str(out_dir), "--checkpoint", str(tiny_checkpoint), *nodes,
         "-p", "gru_iters:=64"], signal.SIGTERM, timeout=90)
    assert returncode == 130, stderr
    from mcap.reader import make_reader

    with open(out_dir / OUTPUT_NAME, "rb") as fh:  # finished: an independent reader finds the summary section
        assert make_reader(fh).get_summary() is not None
    assert (out_dir / "demo_depth_metrics.json").is_file()


# ------------------------------------------------------------------------------------------- the pipeline

class Feeder:
    """DepthPipeline over conftest's SyntheticStream; ``sink`` may raise to inject a publishing failure."""

    def __init__(self, model, stream, sink=None, **params) -> None:
        self.stream = stream
        self.outputs: list[tuple[str, object]] = []
        self.calls: list[int] = []  # views per model call

        def record(images, intrinsics, cam_to_world, **kwargs):
            self.calls.append(images.shape[1])
            return model(images, intrinsics, cam_to_world, **kwargs)

        record.variant, record.has_confidence, record.config = model.variant, model.has_confidence, model.config
        self.pipeline = DepthPipeline(NodeParams.from_dict({**TINY_NODE, **params}),
                                      sink or (lambda k, m: self.outputs.append((k, m))), model=record)

    def feed(self, indices, info=None) -> None:
        p, s = self.pipeline, self.stream
        for i in indices:
            p.on_camera_info(info(i) if info else s.camera_info(i))
            p.on_pose(s.pose(i))
            p.on_image(s.image(i))
            p.process_pending()

    @property
    def snap(self):
        return self.pipeline.stats.snapshot()


def test_publish_error_is_counted_and_the_next_prediction_is_published(tiny_model, synthetic_stream):
    published: list[str] = []
    failures = iter([True])

    def sink(key, msg):
        if key == "points" and next(failures, False):
            raise OSError("publisher gone")
        published.append(key)

    f = Feeder(tiny_model, synthetic_stream(), sink=sink)
    f.feed(range(3))
    assert f.snap.drops == {"publish_error": 1} and f.snap.predictions == 1
    assert published == ["depth", "depth/camera_info", "depth", "depth/camera_info", "points"]


def test_tracking_lost_timeout_0_is_off(tiny_model, synthetic_stream):
    decisions = {}
    for timeout in (1.0, 0.0):
        f = Feeder(tiny_model, synthetic_stream(), max_pose_gap=5.0, tracking_lost_timeout=timeout)
        f.pipeline.wanted_outputs = frozenset()  # only the keyframe decisions matter
        f.feed([0, 1, 20, 21])  # 1.9 s without a pose between frames 1 and 20
        decisions[timeout] = f.snap.decisions
    assert decisions[1.0] == {"FIRST": 1, "KEYFRAME": 2, "RESTARTED": 1}
    assert decisions[0.0] == {"FIRST": 1, "KEYFRAME": 3}


def test_max_pose_gap_changed_at_runtime_applies_to_the_next_image(tiny_model, synthetic_stream):
    f = Feeder(tiny_model, synthetic_stream())
    p, s = f.pipeline, f.stream
    p.wanted_outputs = frozenset()
    p.on_camera_info(s.camera_info(0))
    for i in (0, 3):  # poses 0.3 s apart
        p.on_pose(s.pose(i))
    p.on_image(s.image(1))
    assert f.snap.drops == {"pose_gap": 1} and f.snap.synced_frames == 0
    p.update_params(p.params.with_changes({"max_pose_gap": 0.5}))
    p.on_pose(s.pose(6))
    p.on_image(s.image(4))
    assert f.snap.drops == {"pose_gap": 1} and f.snap.synced_frames == 1


def test_max_time_jump_changed_at_runtime_applies_to_the_next_stamp(tiny_model, synthetic_stream):
    f = Feeder(tiny_model, synthetic_stream(), tracking_lost_timeout=0.0)
    f.pipeline.wanted_outputs = frozenset()
    f.feed([0, 1, 10])  # 0.9 s forward: under the default 5 s
    assert f.snap.resets == 0
    f.pipeline.update_params(f.pipeline.params.with_changes({"max_time_jump": 0.5}))
    f.feed([11, 20])  # 0.9 s forward again: over 0.5 s now
    assert f.snap.resets == 1
    assert f.snap.decisions == {"FIRST": 2, "KEYFRAME": 3}


def test_pose_buffer_size_bounds_the_poses_kept_for_interpolation(tiny_model, synthetic_stream):
    drops = {}
    for size in (2, 4):
        f = Feeder(tiny_model, synthetic_stream(), pose_buffer_size=size)
        p, s = f.pipeline, f.stream
        p.wanted_outputs = frozenset()
        p.on_camera_info(s.camera_info(0))
        for i in range(4):
            p.on_pose(s.pose(i))
        p.on_image(s.image(0))
        drops[size] = (f.snap.drops, f.snap.synced_frames)
    assert drops == {2: ({"pose_too_old": 1}, 0), 4: ({}, 1)}


def test_keyframe_buffer_size_bounds_the_measurement_frames(tiny_model, synthetic_stream):
    views = {}
    for size in (2, 30):
        f = Feeder(tiny_model, synthetic_stream(), keyframe_buffer_size=size, n_measurement_frames=3)
        f.feed(range(5))
        views[size] = f.calls
    assert views == {2: [2, 2, 2, 2], 30: [2, 3, 4, 4]}


# --------------------------------------------------------------------------------------- precision (model)

@pytest.fixture(scope="module")
def packaged_run():
    """The packaged weights (depth values that mean something) on 2 frames of the demo sequence, fp32."""
    import riav_core
    from riav_core.data.synthetic import make_sequence

    model = riav_core.load_model()
    seq = make_sequence(1_000_007, 2, height=32, width=64, fps=3.0)
    inputs = (seq.images[None], seq.K.expand(2, 3, 3)[None].float(), seq.cam_to_world[None].float())
    with torch.inference_mode():
        return model, inputs, model(*inputs, iters=1)


@pytest.mark.slow  # torch's CPU autocast runs these convolutions through its slow reference kernel
@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_reduced_precision_stays_close_to_fp32(packaged_run, precision, monkeypatch):
    """The autocast numerics, on any CPU: the native-support probe is told yes, so the emulated path runs."""
    import riav_core.model.precision

    monkeypatch.setattr(riav_core.model.precision, "cpu_has_native", lambda name: True)
    model, inputs, reference = packaged_run
    with torch.inference_mode():
        reduced = model(*inputs, iters=1, precision=precision)
    assert reduced["depth"].dtype == torch.float32 and torch.isfinite(reduced["depth"]).all()
    relative = ((reduced["depth"] - reference["depth"]).abs() / reference["depth"]).median().item()
    assert relative < 0.05, relative  # measured: median 0.022 (bf16) and 0.0024 (fp16) relative to fp32
    assert 0.5 <= reduced["confidence"].min().item() and reduced["confidence"].max().item() <= 0.7311


# ------------------------------------------------------------------------------ the node over loopback DDS

def _spin_until(executor, predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not predicate():
        executor.spin_once(timeout_sec=0.02)
    return bool(predicate())


@pytest.fixture
def ros_context():
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _in_process_node(ctx, model, namespace: str, **overrides):
    from rclpy.parameter import Parameter

    from riav_ros.node.depth_node import DepthNode

    values = {**TINY_NODE, "diagnostics_period": 0.2, **overrides}
    return DepthNode(model=model, context=ctx, namespace=namespace,
                     parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_queue_depths_and_input_reliability_reach_the_node_qos(ros_context, tiny_model):
    from rclpy.qos import ReliabilityPolicy

    ns = unique_namespace("qos")
    node = _in_process_node(ros_context, tiny_model, ns, input_queue_depth=7, output_queue_depth=3,
                            input_reliability="reliable", pose_buffer_size=50, keyframe_buffer_size=5)
    try:
        subs = {s.topic_name: s.qos_profile for s in node.subscriptions}
        pubs = {p.topic_name: p.qos_profile for p in node.publishers}
        for name in ("image", "camera_info", "pose"):
            qos = subs[f"{ns}/{name}"]
            assert (qos.depth, qos.reliability) == (7, ReliabilityPolicy.RELIABLE), name
        for name in ("depth/image", "depth/camera_info", "points", "confidence/image"):
            qos = pubs[f"{ns}/{name}"]
            assert (qos.depth, qos.reliability) == (3, ReliabilityPolicy.RELIABLE), name
        params = node.pipeline.params  # the buffer sizes reach the pipeline (their effect: the tests above)
        assert (params.pose_buffer_size, params.keyframe_buffer_size) == (50, 5)
    finally:
        node.destroy_node()


@pytest.mark.ros
@pytest.mark.timeout(180)
def test_outputs_are_computed_only_for_subscribed_topics(ros_context, tiny_model, synthetic_stream):
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2

    ns = unique_namespace("gating")
    node = _in_process_node(ros_context, tiny_model, ns, input_reliability="reliable")
    tester = rclpy.create_node("gating_tester", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    executor.add_node(tester)
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pubs = [tester.create_publisher(t, f"{ns}/{n}", reliable)
            for t, n in ((CameraInfo, "camera_info"), (PoseStamped, "pose"), (Image, "image"))]
    stream = synthetic_stream()
    frame = iter(range(10_000))
    stats = node.pipeline.stats

    def send_until(predicate, timeout: float = 60.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not predicate():
            i = next(frame)
            for pub, msg in zip(pubs, (stream.camera_info(i), stream.pose(i), stream.image(i))):
                pub.publish(msg)
            _spin_until(executor, predicate, 0.3)
        return bool(predicate())

    try:
        assert _spin_until(executor, lambda: all(p.get_subscription_count() for p in pubs), 20.0)
        # nobody listens: keyframes are made, the model never runs
        assert send_until(lambda: stats.snapshot().skipped_no_subscribers >= 2)
        assert stats.snapshot().predictions == 0
        # depth/camera_info alone needs no model run either
        tester.create_subscription(CameraInfo, f"{ns}/depth/camera_info", lambda m: None, reliable)
        assert _spin_until(executor, lambda: tester.count_subscribers(f"{ns}/depth/camera_info") > 0, 20.0)
        skipped = stats.snapshot().skipped_no_subscribers
        assert send_until(lambda: stats.snapshot().skipped_no_subscribers >= skipped + 2)
        assert stats.snapshot().predictions == 0 and stats.snapshot().outputs == {}
        # a points subscriber: the model runs, only the subscribed outputs are made
        clouds = []
        tester.create_subscription(PointCloud2, f"{ns}/points", clouds.append, reliable)
        assert _spin_until(executor, lambda: tester.count_subscribers(f"{ns}/points") > 0, 20.0)
        assert send_until(lambda: len(clouds) >= 2, 90.0)
        outputs = stats.snapshot().outputs
        assert set(outputs) == {"points", "depth/camera_info"} and outputs["points"] >= 2
    finally:
        executor.shutdown(timeout_sec=1.0)
        tester.destroy_node()
        node.destroy_node()


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(180)
def test_live_node_with_odometry_poses_publishes_depth(ros_context, tiny_checkpoint, synthetic_stream):
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image

    ns = unique_namespace("odom")
    node = NodeProcess(tiny_checkpoint, "-p", "pose_msg_type:=Odometry", namespace=ns)
    tester = rclpy.create_node("odom_tester", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(tester)
    try:
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        pub_info = tester.create_publisher(CameraInfo, f"{ns}/camera_info", reliable)
        pub_odom = tester.create_publisher(Odometry, f"{ns}/pose", reliable)
        pub_image = tester.create_publisher(Image, f"{ns}/image", reliable)
        depth: list = []
        tester.create_subscription(Image, f"{ns}/depth/image", depth.append, reliable)
        assert _spin_until(executor, lambda: node.proc.poll() is None and all(
            p.get_subscription_count() for p in (pub_info, pub_odom, pub_image))
            and tester.count_publishers(f"{ns}/depth/image") > 0, 90.0), node.output
        assert _spin_until(executor, lambda: [i.topic_type for i in tester.get_subscriptions_info_by_topic(
            f"{ns}/pose")] == ["nav_msgs/msg/Odometry"], 20.0)
        stream = synthetic_stream()
        for i in range(60):  # resend frames until depth comes back (a lost first frame only delays it)
            pose = stream.pose(i)
            odom = Odometry(header=pose.header, child_frame_id="cam_optical")
            odom.pose.pose = pose.pose
            pub_info.publish(stream.camera_info(i))
            pub_odom.publish(odom)
            _spin_until(executor, lambda: False, 0.03)
            pub_image.publish(stream.image(i))
            if _spin_until(executor, lambda: len(depth) >= 2, 3.0):
                break
        assert len(depth) >= 2, node.output
        stamps = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in depth}
        assert stamps <= {(stream.image(i).header.stamp.sec, stream.image(i).header.stamp.nanosec)
                          for i in range(60)}
        assert np.isfinite(cv.image_to_numpy(depth[-1])).any()
    finally:
        executor.shutdown(timeout_sec=1.0)
        tester.destroy_node()
        code = node.stop()
    assert code == 0, node.output


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(90)
def test_corrupt_checkpoint_at_start_up_exits_2_with_a_reason(tiny_checkpoint, tmp_path):
    corrupt = tmp_path / "truncated.pt"
    corrupt.write_bytes(tiny_checkpoint.read_bytes()[:4096])
    node = NodeProcess(corrupt, namespace=unique_namespace("corrupt"))
    try:
        code = node.proc.wait(60)
    finally:
        node.stop()
    assert code == 2, node.output
    assert "cannot start" in node.output and "cannot read checkpoint" in node.output
    assert "Traceback" not in node.output
