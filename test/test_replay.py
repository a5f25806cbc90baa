"""riav-replay: the live node's DepthPipeline over a bag, offline; its evaluation; and the live node itself
fed the same messages over DDS for comparison.

The input is a tiny demo bag (riav_ros.tools.demo.make_demo_bag: 10 frames, 96x64, 3 fps so most frames are
keyframes) with small MCAP chunks so that a truncated copy keeps a readable prefix; the model is the tiny
random-weight base checkpoint of conftest.py at 96x64 with 2 GRU iterations. Torch runs on one thread in
these tests: on a shared 2-core machine two OpenMP threads are many times slower, not faster.
"""
from __future__ import annotations

import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from riav_ros.messages import conversions as cv
from riav_ros.bag import BagReader, BagWriter
from riav_ros.tools.demo import DEMO_TOPICS, make_demo_bag
from riav_ros.tools.evaluate import DepthEvaluator, write_results
from riav_ros.tools.replay import ReplayTopics, main as replay_main, make_params, replay
from riav_core.evaluation.metrics import METRIC_NAMES, MetricsConfig
from riav_core.stop_signal import StopRequest

from conftest import unique_namespace
from node_process import NodeProcess
from replay_process import signal_after_first_progress

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
FRAMES, WIDTH, HEIGHT, FPS = 10, 96, 64, 3.0
TINY = {"inference_width": 96, "inference_height": 64, "gru_iters": 2}


pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def bag_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("replay")


@pytest.fixture(scope="module")
def input_bag(bag_dir) -> Path:
    return make_demo_bag(bag_dir / "in.mcap", frames=FRAMES, width=WIDTH, height=HEIGHT, fps=FPS,
                         chunk_size=32 << 10).path


@pytest.fixture(scope="module")
def params(tiny_checkpoint):
    return make_params(overrides={"checkpoint": str(tiny_checkpoint), **TINY})


@pytest.fixture(scope="module")
def first_run(input_bag, bag_dir, params, tiny_model):
    out = bag_dir / "out.mcap"
    return replay(input_bag, out, topics=DEMO_TOPICS, params=params, model=tiny_model), out


def _messages(path: Path) -> list:
    with BagReader(path) as r:
        return list(r.messages())


def _decoded(path: Path) -> list[tuple[str, int, object]]:
    """Decoded, not raw: rclpy's CDR leaves alignment padding uninitialised, so equal messages' bytes differ."""
    return [(m.topic, m.log_time_ns, m.msg) for m in _messages(path)]


def _by_topic(messages: list, topic: str) -> list:
    return [m.msg for m in messages if m.topic == topic]


def _ns(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _open_with_rosbags(path: Path) -> dict[str, int]:
    """rosbags' AnyReader (types from the bag's own schema text) opens and decodes every message."""
    from rosbags.highlevel import AnyReader

    counts: dict[str, int] = {}
    with AnyReader([path]) as reader:
        for connection, _, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
    return counts


def test_outputs_are_stamped_like_the_reference_images_and_open_in_rosbags(first_run, input_bag):
    summary, out = first_run
    inputs = _messages(input_bag)
    image_stamps = [m.msg.header.stamp for m in inputs if m.topic == DEMO_TOPICS.image]
    outputs = _messages(out)
    depth, info, points = (_by_topic(outputs, t) for t in ("/depth/image", "/depth/camera_info", "/points"))
    assert summary.frames == FRAMES and summary.drops == {} and not summary.interrupted
    assert summary.predictions == len(depth) == len(info) == len(points) >= 5
    assert summary.keyframes == summary.predictions + 1  # the first keyframe only starts the buffer
    for msgs in (depth, info, points):
        assert [m.header.stamp for m in msgs] == [m.header.stamp for m in depth]
        assert all(m.header.frame_id == "camera_optical_frame" for m in msgs)
    assert {(m.header.stamp.sec, m.header.stamp.nanosec) for m in depth} <= {(s.sec, s.nanosec) for s in image_stamps}
    stamps_ns = [_ns(m) for m in depth]
    assert [m.log_time_ns for m in outputs if m.topic == "/depth/image"] == stamps_ns  # logged with their input
    assert all((m.encoding, m.width, m.height) == ("32FC1", WIDTH, HEIGHT) for m in depth)
    assert all(np.isfinite(cv.image_to_numpy(m)).all() for m in depth)
    assert all((m.width, m.height) == (WIDTH, HEIGHT) for m in info)
    assert all((m.width, m.height) == (WIDTH, HEIGHT) for m in points)
    assert _open_with_rosbags(out) == {"/depth/image": len(depth), "/depth/camera_info": len(depth),
                                       "/points": len(depth)}
    assert summary.outputs == {"depth": len(depth), "depth/camera_info": len(depth), "points": len(depth)}
    lat = summary.latency_median_p95_ms
    assert 0 < lat[0] <= lat[1] and summary.predictions_per_s > 0 and summary.bag_s == pytest.approx(9 / FPS)
    assert "predictions/s" in summary.format() and "p95" in summary.format()


def test_evaluation_files_and_previews_are_written_next_to_the_output(first_run, bag_dir):
    summary, out = first_run
    ev = summary.evaluation
    assert ev is not None and ev.scored == summary.predictions and ev.ground_truth_messages == FRAMES
    assert all(math.isfinite(ev.overall[k]) for k in METRIC_NAMES)
    import csv
    import json

    data = json.loads((bag_dir / "out_metrics.json").read_text())
    assert data["scored"] == summary.predictions and len(data["per_prediction"]) == summary.predictions
    assert data["overall"]["abs_rel"] == pytest.approx(ev.overall["abs_rel"])
    rows = list(csv.DictReader(open(bag_dir / "out_metrics.csv")))
    assert len(rows) == summary.predictions + 1 and rows[-1]["row"] == "overall"
    assert float(rows[-1]["rmse"]) == pytest.approx(ev.overall["rmse"], rel=1e-5)
    previews = sorted((bag_dir / "out_previews").glob("*.png"))
    assert [p.name.split("_")[1] for p in previews] == ["first", "middle", "last"]


def test_replaying_twice_gives_identical_bags(first_run, input_bag, bag_dir, params, tiny_model):
    _, out = first_run
    again = bag_dir / "again.mcap"
    replay(input_bag, again, topics=DEMO_TOPICS, params=params, model=tiny_model)
    first, second = _decoded(out), _decoded(again)
    assert len(first) == len(second) > 0 and first == second  # message __eq__ compares every field


@pytest.mark.slow
def test_onnxruntime_backend_replays_the_torch_depths(first_run, input_bag, bag_dir, tiny_model, tiny_checkpoint,
                                                      tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    params = make_params(overrides={"checkpoint": str(tiny_checkpoint), **TINY, "backend": "onnxruntime",
                                    "onnx_providers": "CPUExecutionProvider"})
    out = bag_dir / "onnxruntime.mcap"
    summary = replay(input_bag, out, topics=DEMO_TOPICS, params=params, model=tiny_model)
    torch_depth = _by_topic(_messages(first_run[1]), "/depth/image")
    ort_depth = _by_topic(_messages(out), "/depth/image")
    assert summary.predictions == first_run[0].predictions == len(ort_depth) and summary.drops == {}
    assert [m.header.stamp for m in ort_depth] == [m.header.stamp for m in torch_depth]
    ours = np.stack([cv.image_to_numpy(m) for m in ort_depth])
    theirs = np.stack([cv.image_to_numpy(m) for m in torch_depth])
    assert np.array_equal(np.isnan(ours), np.isnan(theirs))
    close = np.abs(ours - theirs)[~np.isnan(theirs)] <= 1e-4  # bin-boundary pixels may pick a neighbour plane
    assert close.mean() >= 0.995, close.mean()
    # The first prediction has one measurement frame, the later ones two: one export each, in the tmp cache.
    names = sorted(p.name for p in (tmp_path / "riav_ros" / "onnx").glob("*.onnx"))
    assert [n.split("-")[2:5] for n in names] == [["T2", "96x64", "N2"], ["T2", "96x64", "N3"]]


def test_window_max_frames_and_copied_inputs(input_bag, bag_dir, params, tiny_model):
    out = bag_dir / "window"  # a bag directory this time
    summary = replay(input_bag, out, topics=ReplayTopics(), params=params, model=tiny_model, start=1.0,
                     duration=1.5, copy_inputs=True, max_frames=4)  # default topics: no ground truth
    assert (out / "metadata.yaml").is_file() and summary.frames == 4
    msgs = _messages(out)
    images = _by_topic(msgs, DEMO_TOPICS.image)
    t0 = 1_700_000_000
    assert [cv.stamp_to_seconds(m.header.stamp) - t0 for m in images] == pytest.approx([1.0, 4 / 3, 5 / 3, 2.0])
    # the 5th frame's camera_info and pose precede its image, which is where max_frames stops the replay
    assert len(_by_topic(msgs, DEMO_TOPICS.pose)) == 5 and not _by_topic(msgs, DEMO_TOPICS.gt_depth)
    assert summary.evaluation is None
    assert len(_by_topic(msgs, "/depth/image")) == summary.predictions >= 1


def test_truncated_input_replays_its_readable_prefix(first_run, input_bag, bag_dir, params, tiny_model):
    full_summary, full_out = first_run
    cut = bag_dir / "cut.mcap"
    data = input_bag.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    out = bag_dir / "cut_out.mcap"
    summary = replay(cut, out, topics=DEMO_TOPICS, params=params, model=tiny_model)
    assert 0 < summary.frames < FRAMES and summary.input_skipped
    assert "input damage" in summary.format()
    full = {_ns(m): cv.image_to_numpy(m) for m in _by_topic(_messages(full_out), "/depth/image")}
    got = _by_topic(_messages(out), "/depth/image")
    assert 1 <= len(got) < full_summary.predictions
    for m in got:  # the prefix is predicted exactly as in the full replay
        np.testing.assert_array_equal(cv.image_to_numpy(m), full[_ns(m)])
    assert _open_with_rosbags(out)["/depth/image"] == len(got)


def test_existing_output_is_refused_unless_overwrite(input_bag, bag_dir, params, tiny_model, capsys):
    out = bag_dir / "exists.mcap"
    out.write_bytes(b"precious")
    with pytest.raises(FileExistsError):
        replay(input_bag, out, topics=DEMO_TOPICS, params=params, model=tiny_model)
    assert replay_main([str(input_bag), "-o", str(out), "-q"]) == 1
    assert "already exists" in capsys.readouterr().err and out.read_bytes() == b"precious"
    summary = replay(input_bag, out, topics=DEMO_TOPICS, params=params, model=tiny_model, overwrite=True,
                     max_frames=3)
    assert len(_by_topic(_messages(out), "/depth/image")) == summary.predictions
    with pytest.raises(Exception, match="must not be the INPUT"):
        replay(input_bag, input_bag, overwrite=True)


def test_interrupt_from_the_sink_leaves_a_finished_output(input_bag, bag_dir, params, tiny_model):
    out = bag_dir / "interrupted.mcap"
    seen = []

    def stop_after_two(key, msg):
        seen.append(key)
        if seen.count("points") == 2:
            raise KeyboardInterrupt

    summary = replay(input_bag, out, topics=DEMO_TOPICS, params=params, model=tiny_model,
                     on_output=stop_after_two)
    assert summary.interrupted and "INTERRUPTED" in summary.format()
    assert _open_with_rosbags(out) == {"/depth/image": 2, "/depth/camera_info": 2, "/points": 2}
    assert (bag_dir / "interrupted_metrics.json").is_file()  # metrics of what was done are kept too


@pytest.mark.timeout(120)
def test_cli_sigint_exits_130_with_a_finished_output(input_bag, bag_dir, tiny_checkpoint):
    out = bag_dir / "sigint.mcap"
    params_file = REPO / "config" / "riav_node.yaml"
    cmd = [str(BIN / "riav-replay"), str(input_bag), "-o", str(out), "--gt-depth", DEMO_TOPICS.gt_depth,
           "--params-file", str(params_file), "-p", f"checkpoint:={tiny_checkpoint}", "-p", "inference_width:=96",
           "-p", "inference_height:=64", "-p", "gru_iters:=12", "--threads", "1"]
    returncode, stdout, stderr = signal_after_first_progress(cmd, signal.SIGINT, timeout=60)
    assert returncode == 130, stderr
    assert "INTERRUPTED" in stdout and "sigint_metrics.json" in stdout
    counts = _open_with_rosbags(out)
    assert counts.get("/depth/image", 0) < FRAMES - 1


# ------------------------------------------------------------------------------------------- evaluation

def _header(stamp_ns: int) -> Header:
    sec, nanosec = divmod(stamp_ns, 10**9)
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id="cam")


def _depth_msg(values: np.ndarray, stamp_ns: int, encoding: str = "32FC1") -> Image:
    return cv.numpy_to_image(values, encoding, _header(stamp_ns))


def _black(stamp_ns: int) -> Image:
    return cv.numpy_to_image(np.zeros((64, 96, 3), np.uint8), "rgb8", _header(stamp_ns))


def test_evaluation_of_hand_made_depth_maps(tmp_path):
    gt = np.repeat(np.repeat(np.array([[1.0, 2.0], [4.0, 8.0]], np.float32), 32, 0), 48, 1)  # 64x96
    small = gt[::2, ::2] * 1.1  # a prediction at half the size: nearest resize restores the blocks
    ev = DepthEvaluator(MetricsConfig(min_depth=0.25, max_depth=20.0), preview_dir=tmp_path / "prev",
                        middle_stamp_ns=2 * 10**9)
    for i in range(3):
        stamp = (i + 1) * 10**9
        if i == 1:  # ground truth after its prediction: matched all the same
            ev.add_image(_black(stamp))
            ev.add_prediction(_depth_msg(small, stamp))
            ev.add_ground_truth(_depth_msg(gt, stamp))
        else:  # ground truth 0.2 ms off the prediction's stamp: within the 1 ms tolerance
            ev.add_ground_truth(_depth_msg(gt, stamp - 200_000))
            ev.add_image(_black(stamp))
            ev.add_prediction(_depth_msg(small, stamp))
    ev.add_prediction(_depth_msg(small, 9 * 10**9))  # no ground truth at all
    # 16UC1 millimetres, a quarter of it invalid (0): prediction 2.2 m vs 2.0 m
    mm = np.full((64, 96), 2000, np.uint16)
    mm[:16] = 0
    ev.add_ground_truth(_depth_msg(mm, 10 * 10**9, "16UC1"))
    ev.add_prediction(_depth_msg(np.full((64, 96), 2.2, np.float32), 10 * 10**9))
    ev.add_ground_truth(_depth_msg(np.zeros((4, 4), np.float32), 11 * 10**9))  # <= 100 valid pixels
    ev.add_prediction(_depth_msg(np.ones((4, 4), np.float32), 11 * 10**9))
    result = ev.finish()
    assert [f.status for f in result.frames] == ["scored"] * 3 + ["no_ground_truth", "scored", "few_valid_pixels"]
    assert [f.stamp for f in result.frames][:3] == ["1.000000000", "2.000000000", "3.000000000"]
    first, mm_frame = result.frames[0].metrics, result.frames[4].metrics
    assert first["abs_rel"] == pytest.approx(0.1) and first["a1"] == 1.0
    assert first["abs"] == pytest.approx(0.1 * 15 / 4)
    assert first["rmse"] == pytest.approx(0.1 * math.sqrt((1 + 4 + 16 + 64) / 4))
    assert first["rmse_log"] == pytest.approx(math.log(1.1))
    assert mm_frame["abs_rel"] == pytest.approx(0.1) and mm_frame["abs"] == pytest.approx(0.2)
    assert result.overall["abs_rel"] == pytest.approx(0.1)
    assert result.overall["abs"] == pytest.approx((3 * 0.1 * 15 / 4 + 0.2) / 4)
    assert len(result.previews) == 3 and all(p.is_file() for p in result.previews)
    json_path, csv_path = write_results(result, tmp_path / "run.mcap")
    assert json_path.name == "run_metrics.json" and csv_path.name == "run_metrics.csv"
    last = csv_path.read_text().strip().splitlines()[-1].split(",")
    assert last[0] == "overall" and float(last[3]) == pytest.approx(0.1)


def test_odometry_poses_16uc1_ground_truth_and_other_topic_names(first_run, input_bag, bag_dir, params,
                                                                  tiny_model):
    """The same frames with Odometry poses, millimetre ground truth and non-default names (found by type)."""
    from nav_msgs.msg import Odometry

    renamed = {DEMO_TOPICS.image: "/cam/rgb", DEMO_TOPICS.camera_info: "/cam/info", DEMO_TOPICS.pose: "/odom",
               DEMO_TOPICS.gt_depth: "/cam/depth_mm"}
    variant = bag_dir / "variant.mcap"
    with BagReader(input_bag) as r, BagWriter(variant) as w:
        for m in r.messages():
            msg = m.msg
            if m.topic == DEMO_TOPICS.gt_depth:
                metres = np.nan_to_num(cv.image_to_numpy(msg), nan=0.0)
                msg = cv.numpy_to_image(np.round(metres * 1000).astype(np.uint16), "16UC1", msg.header)
            elif m.topic == DEMO_TOPICS.pose:
                odom = Odometry(header=msg.header, child_frame_id="camera_optical_frame")
                odom.pose.pose = msg.pose
                msg = odom
            w.write(renamed[m.topic], msg, m.log_time_ns)
    summary = replay(variant, bag_dir / "variant_out.mcap", topics=ReplayTopics(gt_depth="/cam/depth_mm"),
                     params=params, model=tiny_model)
    reference, out = first_run
    got = _by_topic(_messages(bag_dir / "variant_out.mcap"), "/depth/image")
    assert [_ns(m) for m in got] == [_ns(m) for m in _by_topic(_messages(out), "/depth/image")]
    assert all(a.data == b.data for a, b in zip(got, _by_topic(_messages(out), "/depth/image")))
    for name in METRIC_NAMES:  # millimetre rounding moves the metrics by far less than 0.2 %
        assert summary.evaluation.overall[name] == pytest.approx(reference.evaluation.overall[name],
                                                                 rel=2e-3, abs=2e-3), name


# ------------------------------------------------------------------------------------- live node vs replay

@pytest.mark.ros
@pytest.mark.timeout(120)
def test_live_node_over_dds_predicts_the_same_frames_and_depths(first_run, input_bag, params,
                                                                 tiny_checkpoint):
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo

    summary, out = first_run
    replayed = {_ns(m): cv.image_to_numpy(m) for m in _by_topic(_messages(out), "/depth/image")}
    ns = unique_namespace("riav_replay_cmp")
    env = dict(os.environ, OMP_NUM_THREADS="1")  # the replay above ran on one torch thread too
    n_meas = params.n_measurement_frames  # the replay's, where TINY_NODE has fewer
    node_process = NodeProcess(tiny_checkpoint, "-p", f"n_measurement_frames:={n_meas}",
                               "-p", "input_reliability:=reliable", "-p", "input_queue_depth:=20", namespace=ns,
                               env=env)
    proc = node_process.proc
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("riav_replay_cmp_feeder", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    try:
        reliable = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)
        pubs = {DEMO_TOPICS.image: node.create_publisher(Image, f"{ns}/image", reliable),
                DEMO_TOPICS.camera_info: node.create_publisher(CameraInfo, f"{ns}/camera_info", reliable),
                DEMO_TOPICS.pose: node.create_publisher(PoseStamped, f"{ns}/pose", reliable)}
        live: dict[int, np.ndarray] = {}

        def on_depth(msg: Image) -> None:
            live[_ns(msg)] = cv.image_to_numpy(msg).copy()

        node.create_subscription(Image, f"{ns}/depth/image", on_depth, reliable)

        def spin_until(predicate, timeout: float) -> bool:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and not predicate():
                executor.spin_once(timeout_sec=0.02)
            return bool(predicate())

        assert spin_until(lambda: proc.poll() is None and all(p.get_subscription_count() for p in pubs.values())
                          and node.count_publishers(f"{ns}/depth/image") > 0, 90.0), node_process.output
        spin_until(lambda: False, 0.5)  # let the remaining endpoint matches settle
        for m in _messages(input_bag):
            if m.topic not in pubs:
                continue
            pubs[m.topic].publish(m.msg)
            if m.topic == DEMO_TOPICS.image:  # slowly: the node's worker is idle before the next frame
                stamp = _ns(m.msg)
                if stamp in replayed:
                    assert spin_until(lambda: stamp in live, 30.0), node_process.output
                else:
                    spin_until(lambda: False, 0.3)
            else:
                spin_until(lambda: False, 0.02)
        spin_until(lambda: False, 1.0)
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        node_process.stop()
    assert sorted(live) == sorted(replayed)
    for stamp, depth in replayed.items():
        np.testing.assert_allclose(live[stamp], depth, rtol=1e-5, atol=1e-5)


def test_a_stop_request_whose_interrupt_was_swallowed_still_stops_the_read_loop(input_bag, bag_dir, params,
                                                                                tiny_model):
    """The CLI's signal handler sets an event besides raising KeyboardInterrupt: if CPython drops the exception
    (it happens inside some internal callbacks), the next message still ends the replay, output finished."""
    stop = StopRequest()
    out = bag_dir / "flagged.mcap"

    def request_after_first_depth(key, msg):
        if key == "depth":
            stop.event.set()    # as the handler does, minus the (lost) exception

    summary = replay(input_bag, out, topics=DEMO_TOPICS, params=params, model=tiny_model,
                     on_output=request_after_first_depth, stop=stop.event)
    assert summary.interrupted and summary.outputs["depth"] == 1
    assert _open_with_rosbags(out)["/depth/image"] == 1
