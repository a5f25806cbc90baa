"""riav-depth-node --lifecycle over real DDS: every transition through the node's change_state service.

The console script runs in a subprocess (tiny model, 96x64); the test drives it with lifecycle_msgs
ChangeState / GetState calls and real image, camera_info and pose messages, and watches depth/image.
"""
from __future__ import annotations

import signal

import pytest
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from std_srvs.srv import Trigger

from conftest import unique_namespace
from node_process import NodeProcess
from test_node_dds import NODE, Tester, make_tester  # noqa: F401 - a fixture

pytestmark = pytest.mark.ros


def lifecycle_node(checkpoint, namespace: str, *extra: str) -> NodeProcess:
    return NodeProcess(checkpoint, "-p", "diagnostics_period:=0.2", "-p", "stale_input_timeout:=1.0",
                       "-r", f"__node:={NODE}", "-r", "image:=camera/image_raw", *extra, namespace=namespace,
                       lifecycle=True)


class LifecycleClient:
    """change_state / get_state of the node under test, called through the tester's executor."""

    def __init__(self, tester: Tester) -> None:
        self.tester = tester
        self.change = tester.node.create_client(ChangeState, f"{tester.fqn}/change_state")
        self.get = tester.node.create_client(GetState, f"{tester.fqn}/get_state")
        self.reset = tester.node.create_client(Trigger, f"{tester.fqn}/adapt_reset")

    def wait_ready(self, proc: NodeProcess) -> None:
        ok = self.tester.spin_until(lambda: all(c.service_is_ready() for c in (self.change, self.get, self.reset)),
                                    60.0)
        assert ok, f"no lifecycle services:\n{proc.output}"

    def _call(self, client, request):
        future = client.call_async(request)
        assert self.tester.spin_until(future.done, 60.0), "no answer from the lifecycle service"
        return future.result()

    def state(self) -> int:
        return self._call(self.get, GetState.Request()).current_state.id

    def transition(self, transition_id: int) -> bool:
        return self._call(self.change, ChangeState.Request(transition=Transition(id=transition_id))).success

    def adapt_reset(self) -> Trigger.Response:
        return self._call(self.reset, Trigger.Request())


def _send_until_depth(tester: Tester, stream, first: int, tries: int = 6) -> int:
    """Send frames first, first+1, ... until one's depth arrives; the index of the next frame to send."""
    for i in range(first, first + tries):
        stamp = stream.image(i).header.stamp
        tester.send_frame(stream, i)
        if tester.spin_until(lambda: stamp in tester.depth_stamps(), 15.0):
            return i + 1
    raise AssertionError("no depth for any frame sent")


@pytest.mark.timeout(240)
def test_configure_activate_deactivate_activate_cleanup_shutdown(tiny_checkpoint, make_tester,  # noqa: F811
                                                                 synthetic_stream):
    namespace = unique_namespace("riav_lifecycle")
    proc = lifecycle_node(tiny_checkpoint, namespace)
    try:
        tester = make_tester(namespace)
        lifecycle = LifecycleClient(tester)
        lifecycle.wait_ready(proc)
        stream = synthetic_stream(t0=5000.0)
        depth_topic = f"{namespace}/depth/image"

        assert lifecycle.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert tester.node.count_publishers(depth_topic) == 0
        refused = lifecycle.adapt_reset()  # no model yet: nothing to reset, and the node says so
        assert not refused.success and "not configured" in refused.message

        assert lifecycle.transition(Transition.TRANSITION_CONFIGURE), proc.output
        assert lifecycle.state() == State.PRIMARY_STATE_INACTIVE
        assert "configured: model base" in proc.output  # the model is loaded at configure
        reset = lifecycle.adapt_reset()  # configured: the pipeline answers (adaptation never ran here)
        assert reset.success and "start weights are in use" in reset.message, reset.message
        # inactive: nothing subscribed, nothing published yet
        assert tester.node.count_publishers(depth_topic) == 0
        assert tester.pub_image.get_subscription_count() == 0

        assert lifecycle.transition(Transition.TRANSITION_ACTIVATE), proc.output
        assert lifecycle.state() == State.PRIMARY_STATE_ACTIVE
        tester.wait_connected(proc)
        following = tester.start_sequence(stream)
        assert tester.value("inference", "model_variant") == "base"

        assert lifecycle.transition(Transition.TRANSITION_DEACTIVATE), proc.output
        assert lifecycle.state() == State.PRIMARY_STATE_INACTIVE
        assert tester.spin_until(lambda: tester.node.count_publishers(depth_topic) == 0
                                 and tester.pub_image.get_subscription_count() == 0, 30.0), proc.output
        depth_before = len(tester.received["depth"])
        for i in range(following, following + 4):  # frames keep coming while inactive
            tester.send_frame(stream, i)
            tester.spin_for(0.2)
        assert len(tester.received["depth"]) == depth_before
        assert proc.proc.poll() is None

        assert lifecycle.transition(Transition.TRANSITION_ACTIVATE), proc.output
        assert lifecycle.state() == State.PRIMARY_STATE_ACTIVE
        tester.wait_connected(proc)
        _send_until_depth(tester, stream, following + 4)
        assert len(tester.received["depth"]) > depth_before

        assert lifecycle.transition(Transition.TRANSITION_DEACTIVATE)
        assert lifecycle.transition(Transition.TRANSITION_CLEANUP), proc.output
        assert lifecycle.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert proc.wait_for(lambda: "the model is released" in proc.output, 10.0)

        assert lifecycle.transition(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN), proc.output
        assert lifecycle.state() == State.PRIMARY_STATE_FINALIZED
        assert proc.proc.poll() is None  # finalized, still up until it is told to stop
    finally:
        code = proc.stop(signal.SIGINT)
    assert code == 0, proc.output
    assert "clean exit" in proc.output


@pytest.mark.timeout(180)
def test_a_refused_parameter_fails_configure_and_the_node_stays_unconfigured(tiny_checkpoint,
                                                                              make_tester):  # noqa: F811
    namespace = unique_namespace("riav_lifecycle_bad")
    # min_confidence needs a confidence head; the tiny base model has none: refused once the model is loaded
    proc = lifecycle_node(tiny_checkpoint, namespace, "-p", "min_confidence:=0.5")
    try:
        tester = make_tester(namespace)
        lifecycle = LifecycleClient(tester)
        lifecycle.wait_ready(proc)
        assert lifecycle.transition(Transition.TRANSITION_CONFIGURE) is False
        assert lifecycle.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert proc.wait_for(lambda: "configure refused: min_confidence=0.5 needs a model with a confidence head"
                             in proc.output, 10.0), proc.output
        assert proc.proc.poll() is None
        assert tester.node.count_publishers(f"{namespace}/depth/image") == 0
    finally:
        code = proc.stop(signal.SIGTERM)
    assert code == 0, proc.output
