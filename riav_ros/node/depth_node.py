"""riav-depth-node: the live ROS 2 node, a thin shell around DepthPipeline.

The node opens its cameras (riav_ros.node.cameras: parameters, QoS, subscriptions, publishers, the
inference worker and /diagnostics) when it is built and closes them when destroyed; riav_ros.node.runner
spins it and stops it cleanly on SIGINT/SIGTERM (exit code 0), riav_ros.node.cli starts it.

    riav-depth-node --ros-args --params-file config/riav_node.yaml -p gru_iters:=8 \\
        -r image:=/camera/color/image_raw -r camera_info:=/camera/color/camera_info -r pose:=/slam/camera_pose
"""
from __future__ import annotations

from typing import Any

from rclpy.node import Node
from std_srvs.srv import Trigger

from riav_ros.node.cameras import NODE_NAME, WORKER_STOP_TIMEOUT_S, DepthCameras, declare_node_params
from riav_ros.pipeline.depth_pipeline import DepthPipeline

__all__ = ["DepthNode"]


class DepthNode(Node):
    """Subscribes image/camera_info/pose, publishes depth/image, depth/camera_info, points,
    confidence/image, depth/image/compressedDepth, rgb/image_rect, rgb/camera_info (OUTPUT_TOPICS) and
    /diagnostics; with ``cameras`` set, the same under each camera's name.

    ``model`` (optional) injects an already built model; otherwise ``checkpoint``/``device`` are loaded.
    Other keyword arguments go to rclpy's Node (context, parameter_overrides, namespace, ...).
    """

    def __init__(self, *, model: Any | None = None, node_name: str = NODE_NAME, **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self.cameras = DepthCameras(self, declare_node_params(self), model)
        self.add_on_set_parameters_callback(self.cameras.on_set_parameters)
        self.create_service(Trigger, "~/adapt_reset", self.cameras.on_adapt_reset)
        self.cameras.open()
        if not getattr(self.pipeline.model, "has_confidence", False):
            self.get_logger().info("the model has no confidence head: 'confidence' is never published")

    @property
    def pipeline(self) -> DepthPipeline:
        """The first camera's pipeline (the only one without ``cameras``)."""
        return self.cameras.streams[0].pipeline

    def log_ready(self) -> None:
        """The start-up summary; main logs it once a signal would exit 0 (start-up is over)."""
        self.get_logger().info(f"ready: {self.cameras.summary()}")

    def stop_inference(self, timeout: float = WORKER_STOP_TIMEOUT_S) -> bool:
        """Stop the worker and the ROS entities; False when a prediction still ran after ``timeout``."""
        return self.cameras.close(timeout)

    def destroy_node(self) -> None:
        self.cameras.close()
        super().destroy_node()
