"""Memory of one riav-depth-node serving 1 vs 3 cameras (``cameras`` parameter): one model copy either way.

For each camera count a node process starts with the packaged weights at the default size, every camera
gets a few posed 640x480 frames of a sliding wall (each a keyframe), and the table gives the process's
resident memory once ready (model loaded, nothing received), after the frames (VmRSS) and its peak
(VmHWM), plus the depth images each camera got.

    ROS_DOMAIN_ID=151 .venv/bin/python benchmarks/bench_multi_camera.py [--frames 6] [--threads 2]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(REPO / "config" / "fastdds_localhost.xml")
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
sys.path.insert(0, str(Path(__file__).resolve().parent))

from soak_node import rss_mb  # noqa: E402
from stamp import measurement_stamp  # noqa: E402
from synthetic_publisher import WallStream, stream_publishers  # noqa: E402

NODE_NAME = "riav_multi_camera_bench"


def _status_kib(pid: int, key: str) -> float:
    """A /proc/<pid>/status memory line in MiB (VmHWM: the peak resident size)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def measure(cameras: list[str], frames: int, threads: int, timeout_s: float) -> dict:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    cmd = [str(Path(sys.executable).parent / "riav-depth-node"), "--ros-args", "--params-file",
           str(REPO / "config" / "riav_node.yaml"), "-r", f"__node:={NODE_NAME}",
           "-p", f"cameras:=[{', '.join(cameras)}]", "-p", f"torch_threads:={threads}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(line.rstrip() for line in proc.stdout), daemon=True)
    reader.start()
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("riav_multi_camera_bench_sender", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    depth: dict[str, int] = {camera: 0 for camera in cameras}
    pubs = {}
    for camera in cameras:
        pubs[camera] = stream_publishers(node, f"/{camera}/")
        node.create_subscription(Image, f"/{camera}/depth/image",
                                 lambda msg, c=camera: depth.__setitem__(c, depth[c] + 1),
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))

    def spin_until(predicate, seconds: float) -> bool:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not predicate() and proc.poll() is None:
            executor.spin_once(timeout_sec=0.05)
        return predicate()

    try:
        ready = spin_until(lambda: any("ready:" in line for line in lines)
                           and all(p[2].get_subscription_count() > 0 for p in pubs.values()), timeout_s)
        if not ready:
            raise RuntimeError("the node did not come up:\n" + "\n".join(lines[-20:]))
        spin_until(lambda: False, 1.0)
        idle = rss_mb(proc.pid)
        stream = WallStream(rate_hz=5.0, speed=0.6)  # 0.12 m between frames: every frame a keyframe
        for i in range(frames):
            for camera in cameras:
                for pub, msg in zip(pubs[camera], stream.messages(i)):
                    pub.publish(msg)
            spin_until(lambda: False, stream.dt)
        spin_until(lambda: all(n >= frames - 2 for n in depth.values()), timeout_s)
        return {"cameras": len(cameras), "ready_mb": idle, "after_mb": rss_mb(proc.pid),
                "peak_mb": _status_kib(proc.pid, "VmHWM"), "depth": dict(depth)}
    finally:
        proc.terminate()
        proc.wait(30)
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=6, help="frames per camera")
    parser.add_argument("--threads", type=int, default=2, help="torch_threads of the node")
    parser.add_argument("--timeout", type=float, default=180.0, help="seconds to wait for start-up and depth")
    args = parser.parse_args(argv)
    if "ROS_DOMAIN_ID" not in os.environ:
        parser.error("set ROS_DOMAIN_ID (a domain no other graph uses)")
    rows = [measure(["cam0"], args.frames, args.threads, args.timeout),
            measure(["cam0", "cam1", "cam2"], args.frames, args.threads, args.timeout)]
    print(f"riav-depth-node memory, packaged weights at the default size, {args.frames} frames (640x480) per camera")
    print(measurement_stamp(args.threads))
    print(f"{'cameras':>7} {'RSS ready MiB':>14} {'RSS after MiB':>14} {'peak MiB':>9}  depth images per camera")
    for row in rows:
        print(f"{row['cameras']:>7} {row['ready_mb']:>14.0f} {row['after_mb']:>14.0f} {row['peak_mb']:>9.0f}  "
              + ", ".join(f"{c}={n}" for c, n in row["depth"].items()))
    extra = rows[1]["peak_mb"] - rows[0]["peak_mb"]
    print(f"two more cameras: {extra:+.0f} MiB peak ({extra / 2:+.0f} MiB each)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
