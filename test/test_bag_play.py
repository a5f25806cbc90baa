"""riav-bag-play as a subprocess, received over (loopback) DDS in the test process.

Each test: a fresh rclpy Context, a sliced spin loop with bounded waits, and the player in its own process
group (teardown: SIGINT, then SIGKILL of that group only).
"""
from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image

from riav_ros.bag import BagReader, BagWriter

from conftest import stop_process_group

REPO = Path(__file__).resolve().parents[1]
PLAYER = REPO / ".venv" / "bin" / "riav-bag-play"
T0 = 1_700_000_000_000_000_000


@pytest.fixture
def node() -> Iterator[tuple[Node, SingleThreadedExecutor]]:
    ctx = Context()
    rclpy.init(context=ctx)
    n = rclpy.create_node("bag_play_test", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(n)
    try:
        yield n, ex
    finally:
        ex.shutdown(timeout_sec=1.0)
        n.destroy_node()
        rclpy.try_shutdown(context=ctx)


def spin_until(ex: SingleThreadedExecutor, pred: Callable[[], bool], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end and not pred():
        ex.spin_once(timeout_sec=0.02)
    return pred()


@pytest.fixture
def player(tmp_path: Path) -> Iterator[Callable[..., subprocess.Popen]]:
    procs: list[subprocess.Popen] = []

    def start(*args: str) -> subprocess.Popen:
        env = os.environ.copy()  # keeps the loopback DDS profile and this run's ROS_DOMAIN_ID
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
        log = open(tmp_path / f"player{len(procs)}.log", "wb")
        p = subprocess.Popen([str(PLAYER), *args], stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT,
                             env=env, start_new_session=True)
        p.log_path = log.name  # type: ignore[attr-defined]
        procs.append(p)
        return p

    yield start
    for p in procs:
        stop_process_group(p, 5)


def _log(p: subprocess.Popen) -> str:
    return Path(p.log_path).read_text(errors="replace")  # type: ignore[attr-defined]


def _unpad(received: bytes, recorded: bytes) -> bytes:
    """The wire carries the CDR zero-padded to a multiple of 4 bytes; strip exactly that padding."""
    pad = received[len(recorded):]
    return received[:len(recorded)] if len(pad) < 4 and not any(pad) else received


def _image(i: int, encoding: str) -> Image:
    rng = np.random.default_rng(i)
    if encoding == "rgb8":
        m = Image(height=24, width=32, encoding="rgb8", step=96)
        m.data = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8).tobytes()
    else:
        m = Image(height=24, width=32, encoding="32FC1", step=128)
        m.data = rng.uniform(0.1, 10, (24, 32)).astype(np.float32).tobytes()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(T0 + i, 1_000_000_000)
    return m


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_plays_recorded_bytes_with_qos_remap_and_filter(tmp_path: Path, node, player) -> None:
    bag = tmp_path / "cam.mcap"
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    with BagWriter(bag) as w:
        w.add_topic("/cam/image_raw", Image, qos=qos_profile_sensor_data)
        w.add_topic("/cam/camera_info", CameraInfo, qos=latched)
        for i in range(8):
            t = T0 + i * 40_000_000  # 25 Hz
            w.write("/cam/image_raw", _image(i, "rgb8"), t)
            w.write("/cam/depth", _image(i, "32FC1"), t + 1)
            w.write("/cam/camera_info", CameraInfo(width=32, height=24), t + 2)
            w.write("/cam/pose", PoseStamped(), t + 3)
    recorded = {}
    for m in BagReader(bag).raw_messages():
        recorded.setdefault(m.topic, []).append(m.data)

    n, ex = node
    got: dict[str, list[bytes]] = {"/cam/image_raw": [], "/remapped/depth": [], "/cam/camera_info": [], "/cam/pose": []}
    qos = {"/cam/image_raw": QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT),
           "/cam/camera_info": QoSProfile(depth=50, durability=DurabilityPolicy.TRANSIENT_LOCAL)}
    types = {"/cam/image_raw": Image, "/remapped/depth": Image, "/cam/camera_info": CameraInfo,
             "/cam/pose": PoseStamped}
    for topic, cls in types.items():
        n.create_subscription(cls, topic, lambda data, t=topic: got[t].append(data),
                              qos.get(topic, QoSProfile(depth=50)), raw=True)

    p = player(str(bag), "--start-paused", "--wait-for-subscribers", "--remap", "/cam/depth:=/remapped/depth",
               "--topics", "/cam/image_raw", "/cam/depth", "/cam/camera_info")
    played = ("/cam/image_raw", "/remapped/depth", "/cam/camera_info")
    assert spin_until(ex, lambda: all(n.count_publishers(t) for t in played), 20), _log(p)
    # the recorded QoS is offered again: sensor data stays best effort, the latched topic transient local
    pub_qos = {t: n.get_publishers_info_by_topic(t)[0].qos_profile for t in played}
    assert pub_qos["/cam/image_raw"].reliability == ReliabilityPolicy.BEST_EFFORT
    assert pub_qos["/remapped/depth"].reliability == ReliabilityPolicy.RELIABLE
    assert pub_qos["/cam/camera_info"].durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert n.count_publishers("/cam/depth") == 0 and n.count_publishers("/cam/pose") == 0

    spin_until(ex, lambda: False, 0.3)
    assert not any(got.values()), "played while paused"
    p.stdin.write(b"\n")
    p.stdin.flush()
    assert spin_until(ex, lambda: all(len(got[t]) == 8 for t in played), 20), ({t: len(v) for t, v in got.items()},
                                                                              _log(p))
    assert got["/cam/image_raw"] == recorded["/cam/image_raw"]  # the recorded CDR unchanged, in order
    assert got["/remapped/depth"] == recorded["/cam/depth"]
    assert [_unpad(g, r) for g, r in zip(got["/cam/camera_info"], recorded["/cam/camera_info"])] \
        == recorded["/cam/camera_info"]  # 309 bytes recorded; DDS pads the payload to 312
    assert got["/cam/pose"] == []  # filtered out
    assert p.wait(10) == 0, _log(p)
    assert "published 24 messages" in _log(p)


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_clock_rate_loop_and_sigterm(tmp_path: Path, node, player) -> None:
    bag = tmp_path / "poses"
    period = 200_000_000
    with BagWriter(bag) as w:
        for i in range(5):
            msg = PoseStamped()
            msg.pose.position.x = float(i)
            w.write("/pose", msg, T0 + i * period)
    n, ex = node
    poses: list[tuple[float, float]] = []
    clocks: list[int] = []
    n.create_subscription(PoseStamped, "/pose", lambda m: poses.append((time.monotonic(), m.pose.position.x)),
                          QoSProfile(depth=50))
    n.create_subscription(Clock, "/clock", lambda m: clocks.append(m.clock.sec * 1_000_000_000 + m.clock.nanosec),
                          QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT))

    p = player(str(bag), "--clock", "--rate", "2", "--loop", "--wait-for-subscribers")
    assert spin_until(ex, lambda: len(poses) >= 12, 30), (len(poses), _log(p))
    xs = [x for _, x in poses]
    first = xs.index(0.0)
    assert xs[first:first + 10] == [0.0, 1.0, 2.0, 3.0, 4.0] * 2  # looped, in order
    gaps = [b[0] - a[0] for a, b in zip(poses[first:first + 4], poses[first + 1:first + 5])]
    assert 0.05 < float(np.median(gaps)) < 0.3  # 0.2 s of bag time at rate 2
    assert clocks and all(T0 <= c <= T0 + 4 * period for c in clocks)
    assert len(set(clocks)) > 10  # ticks between messages too, not only one per message

    p.send_signal(signal.SIGTERM)
    assert p.wait(10) == 0, _log(p)


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_sigint_while_paused_exits_cleanly(tmp_path: Path, player) -> None:
    bag = tmp_path / "p.mcap"
    with BagWriter(bag) as w:
        w.write("/pose", PoseStamped(), T0)
    p = player(str(bag), "--start-paused")
    end = time.monotonic() + 20
    while "paused" not in _log(p) and time.monotonic() < end:
        time.sleep(0.05)
    assert "paused" in _log(p)
    p.send_signal(signal.SIGINT)
    assert p.wait(10) == 0, _log(p)
    bad = player(str(tmp_path / "missing.mcap"))
    assert bad.wait(20) == 1 and "cannot open" in _log(bad)
