"""riav-depth-node: the live ROS 2 node, a thin shell around DepthPipeline.

This module only translates between ROS and the pipeline: parameters (declared from NodeParams, changes
validated through it), QoS, subscriptions, publishers, the inference worker thread, the diagnostics timer
and a clean shutdown on SIGINT/SIGTERM (exit code 0; see riav_ros.stop_signals).

    riav-depth-node --ros-args --params-file config/riav_node.yaml -p gru_iters:=8 \\
        -r image:=/camera/color/image_raw -r camera_info:=/camera/color/camera_info -r pose:=/slam/camera_pose
"""
from __future__ import annotations

import contextlib
import os
import sys
import time
import traceback
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType,
                                SetParametersResult)
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSPolicyKind, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2

from riav_ros.diagnostics import DiagnosticsBuilder
from riav_ros.params import OUTPUT_KEYS, OUTPUT_TOPICS, NodeParams, ParamError, ParamSpec
from riav_ros.pipeline import DepthPipeline
from riav_ros.stop_signals import INTERRUPTED_EXIT_CODE, StopSignals
from riav_ros.tf_live import TF_STATIC_TOPIC, TF_TOPIC, tf_message_type

__all__ = ["DepthNode", "main", "NODE_NAME"]

NODE_NAME = "riav_depth_node"
_OUTPUT_TYPES = {"depth": Image, "depth/camera_info": CameraInfo, "points": PointCloud2, "confidence": Image,
                 "depth/compressedDepth": CompressedImage, "image_rect": Image, "image_rect/camera_info": CameraInfo}
_POSE_TYPES = {"PoseStamped": PoseStamped, "Odometry": Odometry}
# ``-p qos_overrides.<resolved topic>.subscription|publisher.<policy>:=value`` for every input and output,
# as image_pipeline nodes take them (read-only, start-up only).
QOS_OVERRIDES = QoSOverridingOptions([QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH, QoSPolicyKind.RELIABILITY,
                                      QoSPolicyKind.DURABILITY])
_POSE_TYPE_NAMES = {"PoseStamped": "geometry_msgs/msg/PoseStamped", "Odometry": "nav_msgs/msg/Odometry"}
# A refused configuration; RuntimeError is rclpy's refusal of a qos_overrides value (reliability:=often).
_START_UP_ERRORS = (ParamError, ParameterException, FileNotFoundError, ValueError, RuntimeError)
_WORKER_STOP_TIMEOUT_S = 2.0  # how long a stop waits for the prediction in progress (its result is unused)


def _descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """ParameterDescriptor (type, range, read-only flag, description) from the NodeParams metadata."""
    default = spec.default
    if isinstance(default, bool):
        ptype = ParameterType.PARAMETER_BOOL
    elif isinstance(default, int):
        ptype = ParameterType.PARAMETER_INTEGER
    elif isinstance(default, float):
        ptype = ParameterType.PARAMETER_DOUBLE
    elif isinstance(default, str):
        ptype = ParameterType.PARAMETER_STRING
    else:
        ptype = ParameterType.PARAMETER_DOUBLE_ARRAY
    descriptor = ParameterDescriptor(name=spec.name, type=ptype, description=spec.description,
                                     additional_constraints=spec.constraints, read_only=not spec.runtime)
    if spec.min is not None and ptype == ParameterType.PARAMETER_INTEGER:
        descriptor.integer_range = [IntegerRange(from_value=int(spec.min), to_value=int(spec.max),
                                                 step=int(spec.step or 1))]
    elif spec.min is not None and ptype == ParameterType.PARAMETER_DOUBLE:
        descriptor.floating_point_range = [FloatingPointRange(from_value=float(spec.min), to_value=float(spec.max),
                                                              step=0.0)]
    return descriptor


class DepthNode(Node):
    """Subscribes image/camera_info/pose, publishes depth/image, depth/camera_info, points,
    confidence/image, depth/image/compressedDepth, rgb/image_rect, rgb/camera_info (OUTPUT_TOPICS) and
    /diagnostics.

    ``model`` (optional) injects an already built model; otherwise ``checkpoint``/``device`` are loaded.
    Other keyword arguments go to rclpy's Node (context, parameter_overrides, namespace, ...).
    """

    def __init__(self, *, model: Any | None = None, node_name: str = NODE_NAME, **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        # rclpy keeps every -p / params-file value for this node here, declared or not (no public accessor).
        NodeParams.refuse_unknown(self._parameter_overrides)
        for spec in NodeParams.specs():
            self.declare_parameter(spec.name, spec.default, _descriptor(spec))
        params = NodeParams.from_dict({name: self.get_parameter(name).value for name in NodeParams.names()})
        self._started = time.monotonic()
        self.pipeline = DepthPipeline(params, self._publish_output, model=model, logger=self.get_logger())

        def output_qos() -> QoSProfile:  # one object per entity: a qos_overrides parameter edits it in place
            return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                              depth=params.output_queue_depth, durability=DurabilityPolicy.VOLATILE)
        self._publishers_by_key = {key: self.create_publisher(_OUTPUT_TYPES[key], OUTPUT_TOPICS[key], output_qos(),
                                                              qos_overriding_options=QOS_OVERRIDES)
                                   for key in OUTPUT_KEYS}
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._diagnostics = DiagnosticsBuilder(self.get_fully_qualified_name())

        reliability = (ReliabilityPolicy.BEST_EFFORT if params.input_reliability == "best_effort"
                       else ReliabilityPolicy.RELIABLE)

        def subscribe(msg_type: type, topic: str, callback: Any) -> None:
            qos = QoSProfile(reliability=reliability, history=HistoryPolicy.KEEP_LAST,
                             depth=params.input_queue_depth, durability=DurabilityPolicy.VOLATILE)
            self.create_subscription(msg_type, topic, callback, qos, qos_overriding_options=QOS_OVERRIDES)

        if params.image_transport == "compressed":  # image_transport's convention: '<base topic>/compressed'
            self.image_topic = self.resolve_topic_name("image") + "/compressed"
            subscribe(CompressedImage, self.image_topic, self._on_image)
        else:
            self.image_topic = self.resolve_topic_name("image")
            subscribe(Image, "image", self._on_image)
        subscribe(CameraInfo, "camera_info", self.pipeline.on_camera_info)
        if params.pose_source == "tf":
            self._subscribe_tf()
            self._pose_topic = f"{TF_TOPIC} + {TF_STATIC_TOPIC}"
        else:
            subscribe(_POSE_TYPES[params.pose_msg_type], "pose", self.pipeline.on_pose)
            self._pose_topic = self.resolve_topic_name("pose")
        self._pose_type_warning = ""

        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.create_timer(params.diagnostics_period, self._publish_diagnostics)
        self.pipeline.start_worker()
        if not getattr(self.pipeline.model, "has_confidence", False):
            self.get_logger().info("the model has no confidence head: 'confidence' is never published")

    def _subscribe_tf(self) -> None:
        """/tf and /tf_static with tf2_ros's listener QoS (reliable, keep last 100; /tf_static transient local,
        so a static broadcaster that started first still delivers its transforms)."""
        try:
            tf_message = tf_message_type()
        except ImportError as err:
            raise ParamError(str(err)) from None
        for topic, durability in ((TF_TOPIC, DurabilityPolicy.VOLATILE),
                                  (TF_STATIC_TOPIC, DurabilityPolicy.TRANSIENT_LOCAL)):
            qos = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=100,
                             durability=durability)
            # the name, not a remapped one, tells the pipeline which transforms are static
            self.create_subscription(tf_message, topic, lambda msg, name=topic: self.pipeline.on_transforms(msg, name),
                                     qos, qos_overriding_options=QOS_OVERRIDES)

    def log_ready(self) -> None:
        """The start-up summary; main logs it once a signal would exit 0 (start-up is over)."""
        info = self.pipeline.model_info
        self.get_logger().info(
            f"ready: model {info['model_variant']} on {info['device']} at {info['inference_size']}, "
            f"image={self.image_topic} ({self.pipeline.params.image_transport}) pose={self._pose_topic} "
            f"({self.pipeline.params.pose_msg_type}) depth={self.resolve_topic_name(OUTPUT_TOPICS['depth'])}")

    # -- callbacks (executor thread) -----------------------------------------------------------------

    def _on_image(self, msg: Image | CompressedImage) -> None:
        # Subscriber counts decide which outputs the next prediction computes.
        self.pipeline.wanted_outputs = frozenset(
            key for key, pub in self._publishers_by_key.items() if pub.get_subscription_count() > 0)
        self.pipeline.on_image(msg)

    def _publish_output(self, key: str, msg: Any) -> None:
        self._publishers_by_key[key].publish(msg)  # called from the worker thread; rclpy publish is thread-safe

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        names = set(NodeParams.names())
        changes = {p.name: p.value for p in parameters if p.name in names}
        if not changes:
            return SetParametersResult(successful=True)
        try:
            self.pipeline.update_params(self.pipeline.params.with_changes(changes))
        except ParamError as err:
            return SetParametersResult(successful=False, reason=str(err))
        self.get_logger().info("parameters changed: " + ", ".join(f"{k}={v}" for k, v in changes.items()))
        return SetParametersResult(successful=True)

    def _publish_diagnostics(self) -> None:
        warning = self._check_pose_publishers()
        array = self._diagnostics.build(
            self.pipeline.stats.snapshot(), stamp=self.get_clock().now().to_msg(),
            model_info=self.pipeline.model_info, stale_timeout=self.pipeline.params.stale_input_timeout,
            uptime_s=time.monotonic() - self._started,
            input_warnings=([warning] if warning else []) + self.pipeline.input_warnings,
            depth_wanted=self.pipeline.depth_wanted)
        self._diagnostics_pub.publish(array)

    def _check_pose_publishers(self) -> str:
        """A warning when the pose topic has publishers of another type than ``pose_msg_type``, else "".

        Their messages never reach the subscription, so without this the only symptom is a stale pose.
        Logged when the set of publishers changes, reported in every /diagnostics message.
        """
        if self.pipeline.params.pose_source == "tf":
            return ""
        expected_name = self.pipeline.params.pose_msg_type
        expected = _POSE_TYPE_NAMES[expected_name]
        others = sorted({info.topic_type for info in self.get_publishers_info_by_topic(self._pose_topic)}
                        - {expected})
        warning = ""
        if others:
            hint = next((f"; set pose_msg_type:={name}" for name, type_name in _POSE_TYPE_NAMES.items()
                         if type_name in others), "")
            warning = (f"{self._pose_topic} has publishers of {', '.join(others)}, but pose_msg_type is "
                       f"{expected_name} ({expected}): their poses are not received{hint}")
        if warning != self._pose_type_warning:
            if warning:
                self.get_logger().warning(warning)
            else:
                self.get_logger().info(f"{self._pose_topic}: every publisher is {expected} again")
            self._pose_type_warning = warning
        return warning

    def destroy_node(self) -> None:
        self.pipeline.stop_worker()
        super().destroy_node()


def main(argv: list[str] | None = None, stop: StopSignals | None = None) -> int:
    """Console-script body: 0 on SIGINT/SIGTERM once ready, 130 before, 2 for a refused configuration.

    An exception raised after a signal shut the context down (a publisher, the executor's wait set or the
    diagnostics timer finding the context invalid) is part of that shutdown, not a failure.
    """
    stop = stop or StopSignals.install()
    log = rclpy.logging.get_logger(NODE_NAME)
    context = rclpy.get_default_context()
    node: DepthNode | None = None
    executor: SingleThreadedExecutor | None = None
    initialised = ready = False
    code = 0
    try:
        try:
            rclpy.init(args=sys.argv if argv is None else argv, context=context)
            initialised = True
            node = DepthNode()
            log = node.get_logger()  # the namespaced name ('robot1.riav_depth_node') for the lines below
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            ready = True
            node.log_ready()
            executor.spin()  # returns (or raises) once a signal has shut the context down
        finally:
            stop.disarm()  # clean-up below is bounded and runs to the end whatever else arrives
    except (KeyboardInterrupt, Exception) as err:
        if stop.received is not None or isinstance(err, (KeyboardInterrupt, ExternalShutdownException)) \
                or (initialised and not context.ok()):
            code = 0 if ready else INTERRUPTED_EXIT_CODE
        elif not ready and isinstance(err, _START_UP_ERRORS):
            log.fatal(f"cannot start: {err}")
            code = 2
        else:
            log.fatal(f"stopped by an unexpected error:\n{traceback.format_exc()}")
            code = 1
    finally:
        worker_stopped = _release(executor, node)
    if code == 0:
        log.info("clean exit")
    elif code == INTERRUPTED_EXIT_CODE:
        log.warning(f"interrupted during start-up ({stop.name}); exiting")
    if not worker_stopped:
        # Finalising the interpreter under a running torch operation aborts the process (std::terminate in
        # torch's thread pool), so a prediction still running after the wait ends with the process instead.
        log.info(f"a prediction was still running after {_WORKER_STOP_TIMEOUT_S:g} s; not waiting for it")
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _release(executor: SingleThreadedExecutor | None, node: DepthNode | None) -> bool:
    """Executor, inference worker, node and rclpy, in that order; each step runs even if one before failed.

    Failures here come from a context that a signal has already shut down, so they are not reported.
    Returns False when the inference worker was still inside a prediction at the end of the wait.
    """
    worker_stopped = True
    if executor is not None:
        with contextlib.suppress(Exception):
            executor.shutdown(timeout_sec=1.0)
    if node is not None:
        with contextlib.suppress(Exception):
            worker_stopped = node.pipeline.stop_worker(timeout=_WORKER_STOP_TIMEOUT_S)
        with contextlib.suppress(Exception):
            node.destroy_node()
    with contextlib.suppress(Exception):
        rclpy.try_shutdown()
    return worker_stopped


if __name__ == "__main__":
    from riav_ros.node_cli import main as cli_main
    sys.exit(cli_main())
