"""riav-depth-node --lifecycle: the depth node as a ROS 2 managed (lifecycle) node.

Why: a robot's bring-up (nav2's lifecycle manager, a launch file with lifecycle events) starts every
process first and then configures and activates them in order, so the model is loaded before the cameras
stream and inference can be paused without unloading it. The node runs the same DepthCameras as the plain
node (riav_ros.node.cameras); only when things happen differs:

    unconfigured --configure--> inactive   parameters declared and validated, the model loaded; nothing
                                           is subscribed or published (a refusal: FAILURE, the reason
                                           logged, still unconfigured)
    inactive --activate--> active          subscriptions, publishers, /diagnostics, the inference worker
    active --deactivate--> inactive        worker stopped, subscriptions and publishers destroyed; the
                                           model and each camera's keyframes stay
    inactive --cleanup--> unconfigured     the model released
    any --shutdown--> finalized            everything released; the process exits on SIGINT/SIGTERM (0)

``~/adapt_reset`` (std_srvs/Trigger) exists in every state, as in the plain node: configured (inactive or
active) it returns online adaptation to the start weights; unconfigured it answers success=false, since
there is no model to reset.
"""
from __future__ import annotations

import gc
import traceback
from typing import Any

from rcl_interfaces.msg import SetParametersResult
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from riav_ros.node.cameras import NODE_NAME, START_UP_ERRORS, WORKER_STOP_TIMEOUT_S, DepthCameras, declare_node_params
from riav_ros.pipeline.params import NodeParams, ParamError

__all__ = ["DepthLifecycleNode"]


class DepthLifecycleNode(LifecycleNode):
    """The managed node; ``model`` (optional) injects an already built model for every configure."""

    def __init__(self, *, model: Any | None = None, node_name: str = NODE_NAME, **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self._model = model
        self.cameras: DepthCameras | None = None
        self._params: NodeParams | None = None  # as read at the latest configure
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.create_service(Trigger, "~/adapt_reset", self._on_adapt_reset)

    # -- transitions (executor thread) -------------------------------------------------------------

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._params = declare_node_params(self)
            self.cameras = DepthCameras(self, self._params, self._model)
        except START_UP_ERRORS as err:
            self.get_logger().error(f"configure refused: {err}")  # bounded: the messages clip what they echo
            self._release()
            return TransitionCallbackReturn.FAILURE
        except Exception:  # a model that cannot load for another reason: still a refusal, never a crash
            self.get_logger().error(f"configure failed:\n{traceback.format_exc(limit=5)}")
            self._release()
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info(f"configured: {self.cameras.summary()}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        assert self.cameras is not None  # the state machine activates only a configured node
        self.cameras.open()
        self.get_logger().info("active: subscribed and publishing")
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self.cameras is not None:
            self.cameras.close()
        self.get_logger().info("inactive: not subscribed, not publishing; the model stays loaded")
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        self.get_logger().info("unconfigured: the model is released")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        self.get_logger().info("finalized")
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        return TransitionCallbackReturn.SUCCESS  # back to unconfigured: a configure may try again

    def _release(self, timeout: float = WORKER_STOP_TIMEOUT_S) -> bool:
        """Stop and drop the cameras and the model; False when a prediction still ran after ``timeout``."""
        cameras, self.cameras = self.cameras, None
        stopped = cameras.close(timeout) if cameras is not None else True
        del cameras
        gc.collect()  # the model's tensors go now, not at some later collection
        return stopped

    # -- parameters -------------------------------------------------------------------

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        if self.cameras is not None:
            return self.cameras.on_set_parameters(parameters)
        names = set(NodeParams.names())
        changes = {p.name: p.value for p in parameters if p.name in names}
        if changes and self._params is not None:  # unconfigured after a configure: still validated
            try:
                self._params = self._params.with_changes(changes)
            except ParamError as err:
                return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def _on_adapt_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.cameras is None:
            response.success = False
            response.message = "not configured: no model is loaded, nothing to reset"
            return response
        return self.cameras.on_adapt_reset(request, response)

    # -- what main() calls -------------------------------------------------------------------------

    @property
    def pipeline(self) -> Any:
        return None if self.cameras is None else self.cameras.streams[0].pipeline

    def log_ready(self) -> None:
        self.get_logger().info(f"ready (lifecycle): unconfigured; configure with "
                               f"`ros2 lifecycle set {self.get_fully_qualified_name()} configure`")

    def stop_inference(self, timeout: float = WORKER_STOP_TIMEOUT_S) -> bool:
        return self._release(timeout)
