"""What the plain and the lifecycle node both run: the parameters, the cameras and /diagnostics.

Parameters are declared from NodeParams (changes validated through it); each camera (CameraStream) has its
DepthPipeline and, while open, its QoS-overridable subscriptions and publishers; every camera of a node
shares one model and one inference worker (DepthCameras), which also publishes /diagnostics. The node
classes (riav_ros.node.depth_node, riav_ros.node.lifecycle_node) decide only when these open and close.
"""
from __future__ import annotations

import contextlib
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType,
                                SetParametersResult)
from rclpy.exceptions import ParameterException, ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSPolicyKind, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_srvs.srv import Trigger

from riav_ros.node.diagnostics import DiagnosticsBuilder
from riav_ros.pipeline.inference_worker import InferenceWorker
from riav_ros.pipeline.params import OUTPUT_KEYS, OUTPUT_TOPICS, NodeParams, ParamError, ParamSpec
from riav_ros.pipeline.depth_pipeline import DepthPipeline
from riav_ros.inputs.tf_live import TF_STATIC_TOPIC, TF_TOPIC, tf_message_type

__all__ = ["DepthCameras", "CameraStream", "declare_node_params", "NODE_NAME", "START_UP_ERRORS",
           "WORKER_STOP_TIMEOUT_S"]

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
START_UP_ERRORS = (ParamError, ParameterException, FileNotFoundError, ValueError, RuntimeError)
WORKER_STOP_TIMEOUT_S = 2.0  # how long a stop waits for the prediction in progress (its result is unused)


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
    elif spec.element is str:
        ptype = ParameterType.PARAMETER_STRING_ARRAY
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


def _parameter_value(node: Node, spec: ParamSpec) -> Any:
    """The parameter's value; an unset string array (no override, or ``[]`` in a params file) is its default."""
    try:
        return node.get_parameter(spec.name).value
    except ParameterUninitializedException:
        return spec.default


def declare_node_params(node: Node) -> NodeParams:
    """Refuse unknown overrides, declare every NodeParams field not declared yet, and read them validated.

    Shared by the plain node (at construction) and the lifecycle node (at each configure).
    """
    # rclpy keeps every -p / params-file value for this node here, declared or not (no public accessor).
    NodeParams.refuse_unknown(node._parameter_overrides)
    for spec in NodeParams.specs():
        if node.has_parameter(spec.name):
            continue
        if spec.element is str:  # rclpy cannot type an empty default list: declare the type, unset
            node.declare_parameter(spec.name, Parameter.Type.STRING_ARRAY, _descriptor(spec))
        else:
            node.declare_parameter(spec.name, spec.default, _descriptor(spec))
    return NodeParams.from_dict({spec.name: _parameter_value(node, spec) for spec in NodeParams.specs()})


class CameraStream:
    """One camera: its DepthPipeline and, while open, its subscriptions and output publishers.

    ``name`` "" is the unnamed stream at the node's namespace root (image, camera_info, pose, depth/image, ...);
    a name ``front`` puts every topic under ``front/`` and the diagnostics under ``<node>/front``.
    """

    def __init__(self, node: Node, name: str, params: NodeParams, model: Any | None,
                 worker: InferenceWorker) -> None:
        self.node, self.name = node, name
        self._prefix = f"{name}/" if name else ""
        logger = node.get_logger().get_child(name.replace("/", ".")) if name else node.get_logger()
        self.pipeline = DepthPipeline(params, self._publish_output, model=model, logger=logger)
        self.pipeline.use_worker(worker, name)
        fqn = node.get_fully_qualified_name()
        self.diagnostics = DiagnosticsBuilder(f"{fqn}/{name}" if name else fqn)
        self.image_topic = self._resolve("image") + ("/compressed" if params.image_transport == "compressed" else "")
        self._pose_topic = (f"{TF_TOPIC} + {TF_STATIC_TOPIC}" if params.pose_source == "tf"
                            else self._resolve("pose"))
        self._pose_type_warning = ""
        self._publishers_by_key: dict[str, Any] = {}
        self._subscriptions: list[Any] = []

    def _resolve(self, topic: str) -> str:
        return self.node.resolve_topic_name(self._prefix + topic)

    @property
    def is_open(self) -> bool:
        return bool(self._publishers_by_key)

    def open(self) -> None:
        """Create the output publishers, then the input subscriptions (the outputs exist before any input)."""
        if self.is_open:
            return
        node, params = self.node, self.pipeline.params

        def output_qos() -> QoSProfile:  # one object per entity: a qos_overrides parameter edits it in place
            return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                              depth=params.output_queue_depth, durability=DurabilityPolicy.VOLATILE)
        self._publishers_by_key = {
            key: node.create_publisher(_OUTPUT_TYPES[key], self._prefix + OUTPUT_TOPICS[key], output_qos(),
                                       qos_overriding_options=QOS_OVERRIDES) for key in OUTPUT_KEYS}
        reliability = (ReliabilityPolicy.BEST_EFFORT if params.input_reliability == "best_effort"
                       else ReliabilityPolicy.RELIABLE)

        def subscribe(msg_type: type, topic: str, callback: Any) -> None:
            qos = QoSProfile(reliability=reliability, history=HistoryPolicy.KEEP_LAST,
                             depth=params.input_queue_depth, durability=DurabilityPolicy.VOLATILE)
            self._subscriptions.append(node.create_subscription(msg_type, topic, callback, qos,
                                                                qos_overriding_options=QOS_OVERRIDES))

        if params.image_transport == "compressed":  # image_transport's convention: '<base topic>/compressed'
            subscribe(CompressedImage, self.image_topic, self._on_image)
        else:
            subscribe(Image, self._prefix + "image", self._on_image)
        subscribe(CameraInfo, self._prefix + "camera_info", self.pipeline.on_camera_info)
        if params.pose_source == "tf":
            self._subscribe_tf()
        else:
            subscribe(_POSE_TYPES[params.pose_msg_type], self._prefix + "pose", self.pipeline.on_pose)

    def close(self) -> None:
        """Destroy the subscriptions and publishers (the pipeline, its keyframes and the model stay)."""
        for subscription in self._subscriptions:
            with contextlib.suppress(Exception):
                self.node.destroy_subscription(subscription)
        publishers, self._publishers_by_key, self._subscriptions = self._publishers_by_key, {}, []
        for publisher in publishers.values():
            with contextlib.suppress(Exception):
                self.node.destroy_publisher(publisher)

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
            self._subscriptions.append(self.node.create_subscription(
                tf_message, topic, lambda msg, name=topic: self.pipeline.on_transforms(msg, name), qos,
                qos_overriding_options=QOS_OVERRIDES))

    def summary(self) -> str:
        """Where this camera reads and writes, for the start-up line."""
        params = self.pipeline.params
        label = f"camera {self.name}: " if self.name else ""
        return (f"{label}image={self.image_topic} ({params.image_transport}) pose={self._pose_topic} "
                f"({params.pose_msg_type}) depth={self._resolve(OUTPUT_TOPICS['depth'])}")

    # -- callbacks (executor thread) -----------------------------------------------------------------

    def _on_image(self, msg: Image | CompressedImage) -> None:
        # Subscriber counts decide which outputs the next prediction computes.
        self.pipeline.wanted_outputs = frozenset(
            key for key, pub in self._publishers_by_key.items() if pub.get_subscription_count() > 0)
        self.pipeline.on_image(msg)

    def _publish_output(self, key: str, msg: Any) -> None:
        self._publishers_by_key[key].publish(msg)  # called from the worker thread; rclpy publish is thread-safe

    def statuses(self, stamp: Any, uptime_s: float) -> list[Any]:
        """This camera's diagnostic statuses (inputs, inference, outputs)."""
        warning = self._check_pose_publishers()
        pipeline = self.pipeline
        return self.diagnostics.build(
            pipeline.stats.snapshot(), stamp=stamp, model_info=pipeline.model_info,
            stale_timeout=pipeline.params.stale_input_timeout, uptime_s=uptime_s,
            input_warnings=([warning] if warning else []) + pipeline.input_warnings,
            depth_wanted=pipeline.depth_wanted, adaptation=pipeline.adaptation_status() or {}).status

    def _check_pose_publishers(self) -> str:
        """A warning when the pose topic has publishers of another type than ``pose_msg_type``, else "".

        Their messages never reach the subscription, so without this the only symptom is a stale pose.
        Logged when the set of publishers changes, reported in every /diagnostics message.
        """
        if self.pipeline.params.pose_source == "tf":
            return ""
        expected_name = self.pipeline.params.pose_msg_type
        expected = _POSE_TYPE_NAMES[expected_name]
        others = sorted({info.topic_type for info in self.node.get_publishers_info_by_topic(self._pose_topic)}
                        - {expected})
        warning = ""
        if others:
            hint = next((f"; set pose_msg_type:={name}" for name, type_name in _POSE_TYPE_NAMES.items()
                         if type_name in others), "")
            warning = (f"{self._pose_topic} has publishers of {', '.join(others)}, but pose_msg_type is "
                       f"{expected_name} ({expected}): their poses are not received{hint}")
        if warning != self._pose_type_warning:
            if warning:
                self.node.get_logger().warning(warning)
            else:
                self.node.get_logger().info(f"{self._pose_topic}: every publisher is {expected} again")
            self._pose_type_warning = warning
        return warning


class DepthCameras:
    """Every camera of one node on one model copy and one inference worker (round-robin, latest-wins per
    camera), plus /diagnostics: what the plain node and the lifecycle node both run.

    ``model`` (optional) injects an already built model; otherwise ``checkpoint``/``device`` are loaded once.
    """

    def __init__(self, node: Node, params: NodeParams, model: Any | None = None) -> None:
        self.node = node
        self.worker = InferenceWorker()
        names = params.cameras or ("",)
        first = CameraStream(node, names[0], params, model, self.worker)
        shared = first.pipeline.model  # the backend the first camera made: every other camera runs it
        self.streams = [first] + [CameraStream(node, name, params, shared, self.worker) for name in names[1:]]
        self._diagnostics_pub: Any | None = None
        self._timer: Any | None = None
        self._started = time.monotonic()

    @property
    def params(self) -> NodeParams:
        return self.streams[0].pipeline.params

    @property
    def is_open(self) -> bool:
        return self._timer is not None

    def open(self) -> None:
        """Publishers, subscriptions, the diagnostics timer, then the inference worker."""
        if self.is_open:
            return
        for stream in self.streams:
            stream.open()
        self._diagnostics_pub = self.node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._timer = self.node.create_timer(self.params.diagnostics_period, self.publish_diagnostics)
        for stream in self.streams:
            stream.pipeline.start_worker()

    def close(self, timeout: float = WORKER_STOP_TIMEOUT_S) -> bool:
        """Stop the worker (the prediction in progress is not published), then destroy the ROS entities.

        Returns False when a prediction was still running after ``timeout`` seconds.
        """
        stopped = [stream.pipeline.stop_worker(timeout=timeout) for stream in self.streams]
        if self._timer is not None:
            with contextlib.suppress(Exception):
                self.node.destroy_timer(self._timer)
            with contextlib.suppress(Exception):
                self.node.destroy_publisher(self._diagnostics_pub)
        self._timer = self._diagnostics_pub = None
        for stream in self.streams:
            stream.close()
        return all(stopped)

    def summary(self) -> str:
        info = self.streams[0].pipeline.model_info
        return (f"model {info['model_variant']} on {info['device']} at {info['inference_size']}, "
                + "; ".join(stream.summary() for stream in self.streams))

    def on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """Validate a change once, then apply it to every camera (they share the parameters)."""
        names = set(NodeParams.names())
        changes = {p.name: p.value for p in parameters if p.name in names}
        if not changes:
            return SetParametersResult(successful=True)
        try:
            params = self.params.with_changes(changes)
            for stream in self.streams:  # same model, same checks: a refusal comes from the first camera
                stream.pipeline.update_params(params)
        except ParamError as err:
            return SetParametersResult(successful=False, reason=str(err))
        self.node.get_logger().info("parameters changed: " + ", ".join(f"{k}={v}" for k, v in changes.items()))
        return SetParametersResult(successful=True)

    def on_adapt_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """~/adapt_reset (std_srvs/Trigger): online adaptation's start weights back in use."""
        # the cameras run one model and so share its learner: one reset per learner, not per camera
        pipelines = {id(stream.pipeline.learner): stream.pipeline for stream in self.streams}
        response.message = "; ".join(pipeline.reset_adaptation() for pipeline in pipelines.values())
        response.success = True
        self.node.get_logger().info(f"adapt_reset: {response.message}")
        return response

    def publish_diagnostics(self) -> None:
        stamp = self.node.get_clock().now().to_msg()
        uptime = time.monotonic() - self._started
        array = DiagnosticArray()
        array.header.stamp = stamp
        array.status = [status for stream in self.streams for status in stream.statuses(stamp, uptime)]
        self._diagnostics_pub.publish(array)
