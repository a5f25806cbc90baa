"""cameras:=[front,left]: one node process, one model, two camera streams over real DDS.

Each camera has its own topics under its name, its own sync, keyframes, outputs and diagnostics; the
one inference worker serves both, so both get depth while both flood keyframes.
"""
from __future__ import annotations

import signal

import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter

from conftest import unique_namespace
from node_process import TINY_NODE, NodeProcess
from test_node_dds import NODE, Tester

pytestmark = pytest.mark.ros

CAMERAS = ("front", "left")


@pytest.fixture
def two_cameras(tiny_checkpoint):
    """The node with cameras front and left (images remapped to <camera>/camera/image_raw) and a tester each."""
    namespace = unique_namespace("riav_cameras")
    remaps = [a for camera in CAMERAS for a in ("-r", f"{camera}/image:={camera}/camera/image_raw")]
    proc = NodeProcess(tiny_checkpoint, "-p", "cameras:=[front, left]", "-p", "diagnostics_period:=0.2",
                       "-p", "stale_input_timeout:=1.0", "-r", f"__node:={NODE}", *remaps, namespace=namespace)
    ctx = Context()
    rclpy.init(context=ctx)
    testers = {}
    try:
        for camera in CAMERAS:
            tester = Tester(ctx, f"{namespace}/{camera}")  # publishes <ns>/<camera>/{camera/image_raw,camera_info,pose}
            tester.fqn = f"{namespace}/{NODE}/{camera}"  # the camera's diagnostics: '<node>/<camera>: inputs', ...
            testers[camera] = tester
        yield proc, testers
    finally:
        for tester in testers.values():
            tester.close()
        rclpy.try_shutdown(context=ctx)
        code = proc.stop(signal.SIGINT)
        assert code == 0, proc.output


def _spin_both(testers, predicate, timeout: float = 30.0) -> bool:
    """Spin every tester's executor in turn until ``predicate`` holds."""
    for _ in range(int(timeout / 0.04)):
        if predicate():
            return True
        for tester in testers.values():
            tester.executor.spin_once(timeout_sec=0.02)
    return bool(predicate())


@pytest.mark.timeout(240)
def test_two_cameras_get_their_own_depth_and_diagnostics_and_share_the_worker_fairly(two_cameras, synthetic_stream):
    proc, testers = two_cameras
    for tester in testers.values():
        tester.wait_connected(proc)
    assert "camera front: image=" in proc.output and "camera left: image=" in proc.output
    streams = {"front": synthetic_stream(t0=7000.0), "left": synthetic_stream(t0=9000.0, seed=1)}

    following = {camera: testers[camera].start_sequence(streams[camera]) for camera in CAMERAS}
    for camera in CAMERAS:  # each camera's depth carries its own images' stamps, on its own topic
        stamps = {m.header.stamp.sec for m in testers[camera].received["depth"]}
        assert stamps and all(int(streams[camera].t0) <= sec < int(streams[camera].t0) + 100 for sec in stamps)

    # both flood: every frame is a keyframe, sent faster than the worker predicts
    before = {camera: len(testers[camera].received["depth"]) for camera in CAMERAS}
    flood = range(0, 12)
    for k in flood:
        for camera in CAMERAS:
            testers[camera].send_frame(streams[camera], following[camera] + k)
    sent = {camera: {streams[camera].image(following[camera] + k).header.stamp.sec * 10**9
                     + streams[camera].image(following[camera] + k).header.stamp.nanosec for k in flood}
            for camera in CAMERAS}

    def flood_depth(camera: str) -> int:
        return sum(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec in sent[camera]
                   for m in testers[camera].received["depth"][before[camera]:])

    assert _spin_both(testers, lambda: all(flood_depth(camera) >= 1 for camera in CAMERAS), 60.0), \
        {camera: flood_depth(camera) for camera in CAMERAS}

    def diagnostics_ready() -> bool:
        return all(int(testers[c].value("inference", "predictions", "0")) >= 2 for c in CAMERAS)

    assert _spin_both(testers, diagnostics_ready, 30.0), proc.output
    for camera in CAMERAS:
        tester = testers[camera]

        def received(t=tester) -> int:
            return int(t.value("inputs", "image received", "0"))

        # Its own counter, not the sum: at most the frames this camera was sent (a shared counter would also
        # hold the other camera's), and most of its flood (best-effort input may lose one; diagnostics lag).
        assert _spin_both(testers, lambda: received() >= len(flood) // 2, 10.0), received()
        assert received() <= following[camera] + len(flood), received()
        assert tester.value("inference", "model_variant") == "base"
        assert tester.status("outputs") is not None


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_cameras_share_one_model_and_one_worker_in_process(tiny_model):
    from riav_ros.node.depth_node import DepthNode

    ctx = Context()
    rclpy.init(context=ctx)
    namespace = unique_namespace("riav_cameras_inproc")
    values = {**TINY_NODE, "cameras": ["front", "left", "rear"]}
    node = DepthNode(model=tiny_model, context=ctx, namespace=namespace,
                     parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])
    try:
        pipelines = [stream.pipeline for stream in node.cameras.streams]
        assert len(pipelines) == 3
        assert all(p.model is tiny_model for p in pipelines)  # one copy of the weights
        assert len({id(p._inference) for p in pipelines}) == 1 and pipelines[0]._inference.running
        topics = {s.topic_name for s in node.subscriptions}
        for camera in ("front", "left", "rear"):
            assert {f"{namespace}/{camera}/image", f"{namespace}/{camera}/camera_info",
                    f"{namespace}/{camera}/pose"} <= topics
        publishers = {p.topic_name for p in node.publishers}
        assert f"{namespace}/rear/depth/image" in publishers and f"{namespace}/depth/image" not in publishers
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_camera_names_are_validated():
    from riav_ros.pipeline.params import NodeParams, ParamError

    assert NodeParams.from_dict({"cameras": ["front", "arm/wrist"]}).cameras == ("front", "arm/wrist")
    for bad, message in ((["front", "front"], "twice"), (["/front"], "not a relative ROS name"),
                         (["9cam"], "not a relative ROS name"), ([1], "cameras expects list")):
        with pytest.raises(ParamError, match=message):
            NodeParams.from_dict({"cameras": bad})
