"""riav-bag-play as a subprocess, received over (loopback) DDS in the test process.

Each test: a fresh rclpy Context, a sliced spin loop with bounded waits, and the player in its own process
group (teardown: SIGINT, then SIGKILL of that group only).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sysconfig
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

from conftest import stop_process_group, unique_namespace

REPO = Path(__file__).resolve().parents[1]
PLAYER = Path(sysconfig.get_path("scripts")) / "riav-bag-play"  # the console script of this interpreter's env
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
    ns = unique_namespace("bag_play")  # the bag's topics: no other run sharing the domain publishes them
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    with BagWriter(bag) as w:
        w.add_topic(f"{ns}/cam/image_raw", Image, qos=qos_profile_sensor_data)
        w.add_topic(f"{ns}/cam/camera_info", CameraInfo, qos=latched)
        for i in range(8):
            t = T0 + i * 40_000_000  # 25 Hz
            w.write(f"{ns}/cam/image_raw", _image(i, "rgb8"), t)
            w.write(f"{ns}/cam/depth", _image(i, "32FC1"), t + 1)
            w.write(f"{ns}/cam/camera_info", CameraInfo(width=32, height=24), t + 2)
            w.write(f"{ns}/cam/pose", PoseStamped(), t + 3)
    recorded = {}
    for m in BagReader(bag).raw_messages():
        recorded.setdefault(m.topic, []).append(m.data)

    n, ex = node
    got: dict[str, list[bytes]] = {f"{ns}/cam/image_raw": [], f"{ns}/remapped/depth": [], f"{ns}/cam/camera_info": [],
                                   f"{ns}/cam/pose": []}
    qos = {f"{ns}/cam/image_raw": QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT),
           f"{ns}/cam/camera_info": QoSProfile(depth=50, durability=DurabilityPolicy.TRANSIENT_LOCAL)}
    types = {f"{ns}/cam/image_raw": Image, f"{ns}/remapped/depth": Image, f"{ns}/cam/camera_info": CameraInfo,
             f"{ns}/cam/pose": PoseStamped}
    for topic, cls in types.items():
        n.create_subscription(cls, topic, lambda data, t=topic: got[t].append(data),
                              qos.get(topic, QoSProfile(depth=50)), raw=True)

    p = player(str(bag), "--start-paused", "--wait-for-subscribers", "--remap", f"{ns}/cam/depth:={ns}/remapped/depth",
               "--topics", f"{ns}/cam/image_raw", f"{ns}/cam/depth", f"{ns}/cam/camera_info")
    played = (f"{ns}/cam/image_raw", f"{ns}/remapped/depth", f"{ns}/cam/camera_info")
    assert spin_until(ex, lambda: all(n.count_publishers(t) for t in played), 20), _log(p)
    # the recorded QoS is offered again: sensor data stays best effort, the latched topic transient local
    pub_qos = {t: n.get_publishers_info_by_topic(t)[0].qos_profile for t in played}
    assert pub_qos[f"{ns}/cam/image_raw"].reliability == ReliabilityPolicy.BEST_EFFORT
    assert pub_qos[f"{ns}/remapped/depth"].reliability == ReliabilityPolicy.RELIABLE
    assert pub_qos[f"{ns}/cam/camera_info"].durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert n.count_publishers(f"{ns}/cam/depth") == 0 and n.count_publishers(f"{ns}/cam/pose") == 0

    spin_until(ex, lambda: False, 0.3)
    assert not any(got.values()), "played while paused"
    p.stdin.write(b"\n")
    p.stdin.flush()
    assert spin_until(ex, lambda: all(len(got[t]) == 8 for t in played), 20), ({t: len(v) for t, v in got.items()},
                                                                              _log(p))
    assert got[f"{ns}/cam/image_raw"] == recorded[f"{ns}/cam/image_raw"]  # the recorded CDR, unchanged, in order
    assert got[f"{ns}/remapped/depth"] == recorded[f"{ns}/cam/depth"]
    assert [_unpad(g, r) for g, r in zip(got[f"{ns}/cam/camera_info"], recorded[f"{ns}/cam/camera_info"])] \
        == recorded[f"{ns}/cam/camera_info"]  # 309 bytes recorded; DDS pads the payload to 312
    assert got[f"{ns}/cam/pose"] == []  # filtered out
    assert p.wait(10) == 0, _log(p)
    assert "published 24 messages" in _log(p)


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_clock_rate_loop_and_sigterm(tmp_path: Path, node, player) -> None:
    """Looping and /clock. The pace itself is wall-clock timing, which a loaded machine stretches at will, so it
    is not asserted here: only the order of the messages and the clock values, which no delay can change."""
    bag = tmp_path / "poses"
    period = 200_000_000
    topic = f"{unique_namespace('bag_play')}/pose"
    with BagWriter(bag) as w:
        for i in range(5):
            msg = PoseStamped()
            msg.pose.position.x = float(i)
            w.write(topic, msg, T0 + i * period)
    n, ex = node
    xs: list[float] = []
    clocks: list[int] = []
    n.create_subscription(PoseStamped, topic, lambda m: xs.append(m.pose.position.x), QoSProfile(depth=50))
    n.create_subscription(Clock, "/clock", lambda m: clocks.append(m.clock.sec * 1_000_000_000 + m.clock.nanosec),
                          QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT))

    p = player(str(bag), "--clock", "--rate", "2", "--loop", "--wait-for-subscribers")
    assert spin_until(ex, lambda: len(xs) >= 12, 30), (len(xs), _log(p))
    first = xs.index(0.0)
    assert xs[first:first + 10] == [0.0, 1.0, 2.0, 3.0, 4.0] * 2  # looped, in order
    assert clocks and all(T0 <= c <= T0 + 4 * period for c in clocks)
    assert len(set(clocks)) > 10  # ticks between messages too, not only one per message

    p.send_signal(signal.SIGTERM)
    assert p.wait(10) == 0, _log(p)


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_sigint_while_paused_exits_cleanly(tmp_path: Path, player) -> None:
    bag = tmp_path / "p.mcap"
    with BagWriter(bag) as w:
        w.write(f"{unique_namespace('bag_play')}/pose", PoseStamped(), T0)
    p = player(str(bag), "--start-paused")
    end = time.monotonic() + 20
    while "paused" not in _log(p) and time.monotonic() < end:
        time.sleep(0.05)
    assert "paused" in _log(p)
    p.send_signal(signal.SIGINT)
    assert p.wait(10) == 0, _log(p)
    bad = player(str(tmp_path / "missing.mcap"))
    assert bad.wait(20) == 1 and "cannot open" in _log(bad)
