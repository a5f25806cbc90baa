"""Test harness: loopback-only DDS before anything can import rclpy, a ROS domain per run, shared fixtures.

The DDS settings are mandatory on this machine (no multicast on real interfaces): they are set here at
import time, before any test module imports rclpy, and inherited by every subprocess a test starts.
"""
from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(REPO_ROOT / "config" / "fastdds_localhost.xml")
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
os.environ["ROS_DOMAIN_ID"] = os.environ.get("TEST_ROS_DOMAIN_ID") or str(10 + os.getpid() % 90)
os.environ.setdefault("OMP_NUM_THREADS", "2")
# A subprocess that crashes in C (a segfault) prints every thread's Python stack, so the failure says where.
os.environ.setdefault("PYTHONFAULTHANDLER", "1")

import uuid  # noqa: E402

import pytest  # noqa: E402


def unique_namespace(prefix: str) -> str:
    """A ROS namespace no other test run uses: two runs that share a domain never see each other's topics."""
    return f"/{prefix}_{uuid.uuid4().hex[:10]}"


GOLDEN_DIR = Path(os.environ.get("RIAV_GOLDEN_DIR", REPO_ROOT.parent / "shared" / "reference" / "golden"))


@pytest.fixture(scope="session")
def golden_dir() -> Path:
    if not (GOLDEN_DIR / "parity_full_dev.pt").exists():
        pytest.skip(f"parity fixture not found in {GOLDEN_DIR} (set RIAV_GOLDEN_DIR)")
    return GOLDEN_DIR


# -- riav_ros: a tiny real model and a synthetic posed camera stream (pipeline and node tests) -----------------

TINY_INFERENCE_SIZE = (96, 64)  # (width, height): the smallest multiple-of-32 size that exercises every path


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """A randomly initialised base-variant model saved in the project checkpoint format."""
    import torch

    import riav_core

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("riav_model") / "tiny_base.pt"
    riav_core.save_checkpoint(riav_core.build_model("base"), path)
    return path


@pytest.fixture(scope="session")
def tiny_model(tiny_checkpoint):
    """The tiny checkpoint loaded back (what the node does with `checkpoint:=...`)."""
    import riav_core

    return riav_core.load_model(str(tiny_checkpoint))


@pytest.fixture(scope="session")
def tiny_fp32_graph(tiny_model, tmp_path_factory) -> Path:
    """An ONNX cache folder holding one verified entry: the tiny model's fp32 graph at 96x64, one GRU iteration,
    two views. A test copies it into its own cache (shutil.copytree(..., dirs_exist_ok=True)) instead of
    exporting that graph again: each export of it takes seconds."""
    from riav_core.export import ExportSpec, OnnxCache, weights_sha256

    folder = tmp_path_factory.mktemp("tiny_onnx")
    OnnxCache(folder).get(tiny_model, ExportSpec(1, *TINY_INFERENCE_SIZE, 2), weights_sha256(tiny_model))
    return folder


class SyntheticStream:
    """A camera sliding sideways in front of a textured wall 2 m away: images, camera_info and poses.

    Frame i is at stamp ``t0 + i * dt`` and the camera centre at x = i * step metres (optical frame = world
    axes), so with the default 0.12 m step every frame after the first is a DeepVideoMVS keyframe.
    """

    width, height = 160, 128
    fx = fy = 120.0
    wall_depth = 2.0

    def __init__(self, t0: float = 1000.0, dt: float = 0.1, step: float = 0.12, frame_id: str = "cam_optical",
                 seed: int = 0) -> None:
        import numpy as np

        self.t0, self.dt, self.step, self.frame_id = t0, dt, step, frame_id
        rng = np.random.default_rng(seed)
        coarse = rng.integers(0, 256, size=(self.height // 8 + 1, 400, 3), dtype=np.uint8)
        self._texture = np.repeat(np.repeat(coarse, 8, axis=0), 8, axis=1)[: self.height]
        self.K = np.array([[self.fx, 0, (self.width - 1) / 2], [0, self.fy, (self.height - 1) / 2], [0, 0, 1.0]])

    def stamp(self, i: int) -> float:
        return self.t0 + i * self.dt

    def cam_to_world(self, i: float):
        import numpy as np

        T = np.eye(4)
        T[0, 3] = i * self.step
        return T

    def image(self, i: int, encoding: str = "rgb8"):
        import numpy as np

        from riav_ros.messages import conversions as cv

        shift = int(round(self.fx * i * self.step / self.wall_depth))
        rgb = np.ascontiguousarray(np.roll(self._texture, -shift, axis=1)[:, : self.width])
        pixels = {"rgb8": rgb, "bgr8": rgb[..., ::-1], "mono8": rgb[..., 1]}[encoding]
        msg = cv.numpy_to_image(pixels, encoding)
        msg.header.stamp = cv.seconds_to_stamp(self.stamp(i))
        msg.header.frame_id = self.frame_id
        return msg

    def camera_info(self, i: int = 0, d=(), model: str = "plumb_bob", width: int | None = None):
        import array

        from sensor_msgs.msg import CameraInfo

        from riav_ros.messages import conversions as cv

        msg = CameraInfo(width=width or self.width, height=self.height, distortion_model=model)
        msg.header.stamp = cv.seconds_to_stamp(self.stamp(i))
        msg.header.frame_id = self.frame_id
        msg.k = self.K.reshape(9).copy()
        msg.d = array.array("d", d)
        return msg

    def pose(self, i: float, T=None):
        from geometry_msgs.msg import PoseStamped

        from riav_ros.messages import conversions as cv

        T = self.cam_to_world(i) if T is None else T
        msg = PoseStamped()
        msg.header.stamp = cv.seconds_to_stamp(self.t0 + i * self.dt)
        msg.header.frame_id = "map"
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in T[:3, 3])
        q = cv.matrix_to_quaternion(T[:3, :3])
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in q)
        return msg


@pytest.fixture
def synthetic_stream():
    """Factory for SyntheticStream(t0=..., dt=..., step=...)."""
    return SyntheticStream


@pytest.fixture(scope="module")
def single_torch_thread():
    """Small tensors: one intra-op thread avoids pool wake-ups that dominate on a shared 2-core machine."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def stop_process_group(proc, grace_s: float = 5.0, sig: int | None = None) -> None:
    """Signal a test's subprocess (SIGINT by default), then SIGKILL its whole group if it does not exit within
    `grace_s`."""
    import signal
    import subprocess

    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT if sig is None else sig)
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(5)
