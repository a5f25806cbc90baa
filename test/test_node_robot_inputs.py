"""riav-depth-node with a robot's camera stream over real DDS: CompressedImage on ``<image>/compressed``
(image_transport:=compressed) and a rectified stream (input_rectified:=true: intrinsics from P, D ignored);
and the console script's --help and its refusal of a device this torch cannot use."""
from __future__ import annotations

import os
import subprocess

import cv2
import numpy as np
import pytest
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from sensor_msgs.msg import CompressedImage

from riav_ros.messages import conversions as cv

from node_process import CONSOLE_SCRIPT
from test_node_dds import NAMESPACE, dds_node, make_tester, stream, tester  # noqa: F401 - fixtures


def _compressed(image) -> CompressedImage:
    rgb = cv.image_to_rgb8(image)
    msg = CompressedImage(format="rgb8; png compressed bgr8")
    msg.header = image.header
    msg.data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
    return msg


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_compressed_rectified_stream_over_dds(tiny_checkpoint, tester, stream):  # noqa: F811
    image = f"{NAMESPACE}/camera/image_raw/compressed"
    proc = dds_node(tiny_checkpoint, "-p", "image_transport:=compressed", "-p", "input_rectified:=true",
                    "-p", "torch_threads:=1",
                    "-p", f"qos_overrides.{image}.subscription.reliability:=reliable",
                    "-p", f"qos_overrides.{NAMESPACE}/depth/image.publisher.durability:=transient_local")
    try:
        tester.pub_image = tester.node.create_publisher(CompressedImage, image, 10)
        tester.wait_connected(proc)
        assert tester.node.count_subscribers(f"{NAMESPACE}/camera/image_raw") == 0  # only the compressed one
        # qos_overrides reach exactly the entity they name; the others keep the node's defaults
        (sub,) = tester.node.get_subscriptions_info_by_topic(image)
        assert sub.qos_profile.reliability == ReliabilityPolicy.RELIABLE  # (depth is not visible in the graph)
        (info_sub,) = tester.node.get_subscriptions_info_by_topic(f"{NAMESPACE}/camera_info")
        assert info_sub.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT  # input_reliability's default
        (depth_pub,) = tester.node.get_publishers_info_by_topic(f"{NAMESPACE}/depth/image")
        (points_pub,) = tester.node.get_publishers_info_by_topic(f"{NAMESPACE}/points")
        assert depth_pub.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
        assert points_pub.qos_profile.durability == DurabilityPolicy.VOLATILE
        # a rectified stream: the raw camera's K and D, and the rectified projection P (what image_rect uses)
        P = np.array([[100.0, 0.0, 82.0, 0.0], [0.0, 101.0, 60.0, 0.0], [0.0, 0.0, 1.0, 0.0]])

        def info(i):
            msg = stream.camera_info(i, d=(0.3, -0.2, 0.01, 0.0, 0.05))
            msg.p = P.reshape(12)
            return msg

        predicted = None
        for i in range(8):
            stamp = stream.image(i).header.stamp
            tester.send_frame(stream, i, image=_compressed(stream.image(i)), info=info(i))
            infos = tester.received["depth/camera_info"]
            if i and tester.spin_until(lambda: any(m.header.stamp == stamp for m in infos), 20.0):
                predicted = stamp
                break
        assert predicted is not None, proc.output
        out = next(m for m in tester.received["depth/camera_info"] if m.header.stamp == predicted)
        # P's intrinsics scaled from 160x128 to 96x64 (pixel-centre convention: c' = (c + 0.5) s - 0.5)
        sx, sy = 96 / 160, 64 / 128
        expected = np.array([[100.0 * sx, 0.0, (82.0 + 0.5) * sx - 0.5], [0.0, 101.0 * sy, (60.0 + 0.5) * sy - 0.5],
                             [0.0, 0.0, 1.0]])
        np.testing.assert_allclose(out.k.reshape(3, 3), expected, atol=1e-9)
        depth = next(m for m in tester.received["depth"] if m.header.stamp == predicted)
        assert np.isfinite(cv.image_to_numpy(depth)).any()
        assert tester.value("inference", "drops unknown_encoding") is None
        assert f"image={NAMESPACE}/camera/image_raw/compressed (compressed)" in proc.output
    finally:
        assert proc.stop() == 0, proc.output


def test_help_prints_the_parameter_table_without_starting_ros():
    done = subprocess.run([CONSOLE_SCRIPT, "--help"], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, ROS_DOMAIN_ID="232"))  # a domain nobody uses: nothing may start
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("usage: riav-depth-node")
    rows = {line.split()[0]: line.split() for line in lines if line.startswith("  ") and len(line.split()) > 2}
    assert rows["gru_iters"][1:3] == ["12", "rw"] and rows["image_transport"][1:3] == ["raw", "ro"]
    assert rows["torch_threads"][1:3] == ["0", "ro"] and rows["input_rectified"][1:3] == ["false", "ro"]
    assert "[INFO]" not in done.stdout + done.stderr  # no node, no logging


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a torch that cannot use CUDA")
def test_cuda_on_a_cpu_only_torch_exits_2_with_a_clear_message():
    done = subprocess.run([CONSOLE_SCRIPT, "--ros-args", "-p", "device:=cuda"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2
    assert "device='cuda', but" in done.stderr + done.stdout and "Traceback" not in done.stderr


@pytest.mark.ros
@pytest.mark.slow
def test_a_bad_qos_override_exits_2_naming_it():
    override = "qos_overrides./camera_info.subscription.reliability:=often"
    done = subprocess.run([CONSOLE_SCRIPT, "--ros-args", "-p", override], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "often" in done.stderr + done.stdout and "Traceback" not in done.stderr
