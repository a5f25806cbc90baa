"""Fault injection on the live path: the inference worker and the executor survive every failure, and the
console-script node exits 0 on SIGINT/SIGTERM from any state.

The pipeline tests log through a real rclpy logger (what the node hands the pipeline): rclpy refuses a
second severity from one call site, so a drop logged at WARN and then at ERROR through a shared site
raised inside the worker or the executor.
"""
from __future__ import annotations

import itertools
import signal
import threading
import time
from pathlib import Path

import pytest
import rclpy.logging

from riav_ros.pipeline.params import NodeParams
from riav_ros.pipeline.depth_pipeline import DepthPipeline

from node_process import NodeProcess

_logger_names = (f"riav_faults_{n}" for n in itertools.count())  # a fresh rclpy logger (call-site table) per test


class RaisesOnce:
    """The real tiny model, except that its first call raises (a CUDA OOM or a model bug on odd input)."""

    def __init__(self, model) -> None:
        self.model = model
        self.calls = 0
        self.variant, self.has_confidence, self.config = model.variant, model.has_confidence, model.config

    def __call__(self, *args, **kwargs):
        self.calls += 1
        if self.calls == 1:
            raise RuntimeError("injected failure in the first prediction")
        return self.model(*args, **kwargs)


def _pipeline(tiny_checkpoint, model, outputs: list) -> DepthPipeline:
    params = NodeParams.from_dict(dict(checkpoint=str(tiny_checkpoint), inference_width=96, inference_height=64,
                                       gru_iters=2, n_measurement_frames=1))
    return DepthPipeline(params, lambda key, msg: outputs.append((key, msg)), model=model,
                         logger=rclpy.logging.get_logger(next(_logger_names)))


def _wait(predicate, timeout: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.02)
    return bool(predicate())


def test_worker_survives_a_model_error_after_a_warning_and_predicts_the_next_keyframe(
        tiny_checkpoint, tiny_model, synthetic_stream, single_torch_thread, capfd):
    outputs: list = []
    model = RaisesOnce(tiny_model)
    pipeline = _pipeline(tiny_checkpoint, model, outputs)
    stream = synthetic_stream()
    pipeline.start_worker()
    try:
        pipeline.on_pose(stream.pose(0))
        pipeline.on_image(stream.image(0))  # no camera_info yet: a WARN drop before the ERROR one
        for i in range(3):  # frame 0 starts the buffer, 1 and 2 are keyframes: predicted one after the other
            pipeline.on_camera_info(stream.camera_info(i))
            pipeline.on_pose(stream.pose(i))
            pipeline.on_image(stream.image(i))
            assert _wait(lambda: model.calls >= i), f"frame {i} never ran"  # taken from the slot: no drop
        assert _wait(lambda: pipeline.stats.snapshot().predictions == 1)
    finally:
        pipeline.stop_worker()
    snap = pipeline.stats.snapshot()
    assert snap.drops == {"no_camera_info": 1, "model_error": 1} and snap.predictions == 1
    assert [msg.header.stamp for key, msg in outputs if key == "depth"] == [stream.image(2).header.stamp]
    err = capfd.readouterr().err
    assert "no_camera_info" in err and "injected failure in the first prediction" in err


def test_executor_survives_a_warning_then_a_camera_info_with_too_few_coefficients(
        tiny_checkpoint, tiny_model, synthetic_stream, single_torch_thread, capfd):
    """A yuv422 image (WARN), then posed frames whose plumb_bob camera_info has 3 D coefficients."""
    outputs: list = []
    pipeline = _pipeline(tiny_checkpoint, tiny_model, outputs)
    stream = synthetic_stream()
    unknown = stream.image(0)
    unknown.encoding = "yuv422"
    pipeline.on_image(unknown)
    for i in range(3):
        pipeline.on_camera_info(stream.camera_info(i, d=(-0.2, 0.05, 0.001)))
        pipeline.on_pose(stream.pose(i))
        pipeline.on_image(stream.image(i))
        pipeline.process_pending()
    assert pipeline.stats.snapshot().drops == {"unknown_encoding": 1, "camera_info_invalid": 3,
                                               "no_camera_info": 3}
    for i in range(3, 5):  # a good camera_info again: the stream is predicted
        pipeline.on_camera_info(stream.camera_info(i, d=(-0.2, 0.05, 0.001, 0.0, 0.0)))
        pipeline.on_pose(stream.pose(i))
        pipeline.on_image(stream.image(i))
        pipeline.process_pending()
    assert pipeline.stats.snapshot().predictions == 1
    assert "plumb_bob" in capfd.readouterr().err



def test_a_frame_that_cannot_be_prepared_leaves_the_keyframe_buffer_as_it_was(tiny_checkpoint, tiny_model,
                                                                               synthetic_stream,
                                                                               single_torch_thread):
    """Keyframes 0 and 1 are stored, 2 fails in preparation (too wide for cv2.remap), 3 is still predicted
    from the keyframes before the failure: the failure costs one frame, not the buffer's history."""
    import numpy as np

    from riav_ros.messages import conversions as cv

    outputs: list = []
    pipeline = _pipeline(tiny_checkpoint, tiny_model, outputs)
    stream = synthetic_stream()
    for i in range(4):
        if i == 2:
            image = cv.numpy_to_image(np.zeros((2, 33_000, 3), np.uint8), "rgb8")
            image.header = stream.image(i).header
            info = stream.camera_info(i, d=(-0.2, 0.05, 0.001, 0.0, 0.0), width=33_000)
            info.height = 2
        else:
            image, info = stream.image(i), stream.camera_info(i)
        pipeline.on_camera_info(info)
        pipeline.on_pose(stream.pose(i))
        pipeline.on_image(image)
        pipeline.process_pending()
    snap = pipeline.stats.snapshot()
    assert snap.drops == {"preprocess_error": 1} and snap.predictions == 2
    assert [msg.header.stamp for key, msg in outputs if key == "depth"] == [stream.image(1).header.stamp,
                                                                           stream.image(3).header.stamp]
    assert [kf.stamp for kf in pipeline.keyframes.frames] == pytest.approx([stream.stamp(k) for k in (0, 1, 3)])


def test_executor_survives_a_preprocess_error_after_a_warning(tiny_checkpoint, tiny_model, synthetic_stream,
                                                             single_torch_thread, capfd):
    """OpenCV cannot remap images 32,767 px or wider: a distorted 33,000 x 2 frame fails in preparation."""
    import numpy as np

    from riav_ros.messages import conversions as cv

    outputs: list = []
    pipeline = _pipeline(tiny_checkpoint, tiny_model, outputs)
    stream = synthetic_stream()
    unknown = stream.image(0)
    unknown.encoding = "yuv422"
    pipeline.on_image(unknown)  # WARN
    for i in range(2):
        wide = cv.numpy_to_image(np.zeros((2, 33_000, 3), np.uint8), "rgb8")
        wide.header = stream.image(i).header
        info = stream.camera_info(i, d=(-0.2, 0.05, 0.001, 0.0, 0.0), width=33_000)
        info.height = 2
        pipeline.on_camera_info(info)
        pipeline.on_pose(stream.pose(i))
        pipeline.on_image(wide)  # ERROR: the remap fails
    for i in range(2, 4):
        pipeline.on_camera_info(stream.camera_info(i))
        pipeline.on_pose(stream.pose(i))
        pipeline.on_image(stream.image(i))
        pipeline.process_pending()
    snap = pipeline.stats.snapshot()
    assert snap.drops == {"unknown_encoding": 1, "preprocess_error": 2} and snap.predictions == 1
    assert [msg.header.stamp for key, msg in outputs if key == "depth"] == [stream.image(3).header.stamp]
    assert "could not prepare frame" in capfd.readouterr().err

# -- SIGINT / SIGTERM of the console-script node --------------------------------------------------------

NAMESPACE = "/riav_faults"


def _node(checkpoint: Path, name: str, *extra: str) -> NodeProcess:
    """A node in the stream's namespace, publishing diagnostics every 0.05 s (more timers to interrupt)."""
    return NodeProcess(checkpoint, "-p", "diagnostics_period:=0.05", "-r", f"__node:={name}", *extra,
                       namespace=NAMESPACE)


class PosedStream:
    """camera_info, pose and image of a SyntheticStream at ``rate_hz`` on the node's topics, from a thread,
    and a subscriber on depth."""

    def __init__(self, stream, rate_hz: float = 30.0) -> None:
        from geometry_msgs.msg import PoseStamped
        from rclpy.context import Context
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image

        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("riav_faults_stream", context=self.context)
        self._pubs = (self.node.create_publisher(CameraInfo, f"{NAMESPACE}/camera_info", 10),
                      self.node.create_publisher(PoseStamped, f"{NAMESPACE}/pose", 10),
                      self.node.create_publisher(Image, f"{NAMESPACE}/image", 10))
        # A depth subscriber makes the node run the model (it computes only outputs someone subscribes to);
        # nothing spins it: keep-last history, so the node's reliable publisher never waits for it.
        self.node.create_subscription(Image, f"{NAMESPACE}/depth/image", lambda msg: None,
                                      QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
        self._stream, self._period = stream, 1.0 / rate_hz
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        info, pose, image = self._pubs
        s, due = self._stream, time.monotonic()
        for i in itertools.count():
            info.publish(s.camera_info(i))
            pose.publish(s.pose(i))
            image.publish(s.image(i))
            due += self._period
            if self._stop.wait(max(0.0, due - time.monotonic())):
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def posed_stream(synthetic_stream):
    stream = PosedStream(synthetic_stream(dt=1 / 30, step=0.02))  # a keyframe (prediction) every 5th frame
    yield stream
    stream.close()


def _ready(node: NodeProcess) -> bool:
    return any("ready:" in line for line in node.lines)


def _stop_cycles(checkpoint: Path, lane: int, cycles: range, failures: list[str]) -> None:
    """Start a node, let it run a moment that differs per cycle (0 to 0.8 s), stop it; record bad exits."""
    for cycle in cycles:
        sig = (signal.SIGINT, signal.SIGTERM)[cycle % 2]
        node = _node(checkpoint, f"lane{lane}_cycle{cycle}")
        if not node.wait_for(lambda: _ready(node)):
            failures.append(f"cycle {cycle}: never ready\n{node.output}")
            node.stop(signal.SIGKILL)
            continue
        time.sleep(0.2 * (cycle // 2 % 5))
        code = node.stop(sig, timeout=30.0)
        if code != 0 or "Traceback" in node.output or "clean exit" not in node.output:
            failures.append(f"cycle {cycle}, {signal.Signals(sig).name}: exit {code}\n{node.output}")


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_sigint_and_sigterm_exit_0_at_any_moment_under_a_posed_stream(tiny_checkpoint, posed_stream):
    """20 start/stop cycles with diagnostics every 0.05 s, in two lanes of nodes running side by side."""
    failures: list[str] = []
    lanes = [threading.Thread(target=_stop_cycles, args=(tiny_checkpoint, lane, range(lane, 20, 2), failures))
             for lane in range(2)]
    for lane in lanes:
        lane.start()
    for lane in lanes:
        lane.join()
    assert not failures, "\n\n".join(failures)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_signal_during_start_up_exits_0_or_130_with_a_message(tiny_checkpoint):
    """Signals spread over the start-up (imports, rclpy, model load): exit 0 or 130, never a traceback.

    The first run measures how long start-up takes on this machine now; the others signal at fractions of it.
    """
    outcomes = []
    for run, fraction in enumerate((None, 0.1, 0.3, 0.5, 0.7, 0.9)):
        sig = (signal.SIGINT, signal.SIGTERM)[run % 2]
        node = _node(tiny_checkpoint, "start_up")
        assert node.wait_for(node.handles_sigterm, 30.0), node.output
        handlers_installed = time.monotonic()
        if fraction is None:
            assert node.wait_for(lambda: _ready(node)), node.output
            start_up_s = time.monotonic() - handlers_installed
        else:
            time.sleep(fraction * start_up_s)
        code = node.stop(sig, timeout=30.0)
        expected_text = "clean exit" if code == 0 else "interrupted during start-up"
        assert code in (0, 130) and expected_text in node.output and "Traceback" not in node.output, \
            f"{signal.Signals(sig).name} after {fraction} of {start_up_s:.1f} s: exit {code}\n{node.output}"
        outcomes.append(code)
    assert outcomes[0] == 0 and 130 in outcomes  # at least the earliest signal came before ready


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(180)
def test_sigint_during_a_long_prediction_exits_0_promptly(tiny_checkpoint, posed_stream):
    """640x480 and 64 GRU iterations: each prediction takes many seconds, so the signal lands inside one."""
    node = _node(tiny_checkpoint, "long_prediction", "-p", "inference_width:=640",
                 "-p", "inference_height:=480", "-p", "gru_iters:=64")
    assert node.wait_for(lambda: _ready(node)), node.output
    time.sleep(3.0)  # the stream has reached the node and the worker is inside the first prediction
    signalled = time.monotonic()
    code = node.stop(signal.SIGINT, timeout=60.0)
    assert code == 0 and "clean exit" in node.output and "terminate" not in node.output, \
        f"exit {code} after {time.monotonic() - signalled:.1f} s\n{node.output}"
    assert "a prediction was still running" in node.output, node.output
