"""Soak test of riav-depth-node: a posed 640x480 stream at 30 Hz for N minutes, then SIGINT.

    ROS_DOMAIN_ID=31 .venv/bin/python benchmarks/soak_node.py                     # 10 minutes, default weights
    ROS_DOMAIN_ID=31 .venv/bin/python benchmarks/soak_node.py --minutes 1 --threads 2 --csv soak_1min.csv

The console script runs in a subprocess with the packaged weights (or --checkpoint) at the node's default
settings; this process publishes camera_info, PoseStamped and rgb8 images of a camera moving back and forth
in front of a textured wall 2 m away (--speed m/s, so a keyframe every keyframe_pose_distance metres).
Every --sample-period seconds it records the node's resident memory (/proc/<pid>/status VmRSS), and from
the latest /diagnostics the predictions, the drops by reason and the end-to-end (image received -> depth
published) latency median and p95. It subscribes to depth and points (the node computes only outputs
someone subscribes to) and counts the depth images it receives. At the end it sends SIGINT and records
the exit code and how long the exit took. It prints a table and a summary, and writes every sample to a
CSV file (refused if it exists).
"""
from __future__ import annotations

import argparse
import collections
import csv
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(REPO / "config" / "fastdds_localhost.xml")
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
sys.path.insert(0, str(Path(__file__).resolve().parent))

from synthetic_publisher import WallStream, stream_publishers  # noqa: E402

NODE_NAME = "riav_soak_node"
COLUMNS = ("elapsed_s", "rss_mb", "frames_sent", "image_rate_hz", "keyframes", "predictions",
           "depth_received", "e2e_median_ms", "e2e_p95_ms", "model_median_ms", "drops_total", "drops",
           "adapt_steps", "adapt_buffer", "adapt_buffer_bytes")  # the adapt_* columns: with -p adapt:=true


def rss_mb(pid: int) -> float:
    """Resident set size of a process in MiB (nan once it has exited)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


class Publisher(threading.Thread):
    """Publishes the stream at its rate on its own thread (camera_info and pose just before each image)."""

    def __init__(self, node, stream: WallStream) -> None:
        super().__init__(daemon=True)
        self.pubs = stream_publishers(node)
        self.stream = stream
        self.sent = 0
        self.stop = threading.Event()

    def run(self) -> None:
        due = time.monotonic()
        while not self.stop.is_set():
            for pub, msg in zip(self.pubs, self.stream.messages(self.sent)):
                pub.publish(msg)
            self.sent += 1
            due += self.stream.dt
            self.stop.wait(max(0.0, due - time.monotonic()))


def _node_command(args) -> list[str]:
    cmd = [str(Path(sys.executable).parent / "riav-depth-node"), "--ros-args",
           "--params-file", str(REPO / "config" / "riav_node.yaml"), "-r", f"__node:={NODE_NAME}"]
    if args.checkpoint:
        cmd += ["-p", f"checkpoint:={args.checkpoint}"]
    for item in args.param:
        cmd += ["-p", item]
    return cmd


def soak(args, writer: csv.DictWriter, out) -> dict:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image, PointCloud2

    env = os.environ.copy()
    if args.threads:
        env["OMP_NUM_THREADS"] = str(args.threads)
    proc = subprocess.Popen(_node_command(args), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, env=env)
    log: collections.deque[str] = collections.deque(maxlen=40)
    log_counts: collections.Counter[str] = collections.Counter()

    def read_log() -> None:
        for line in proc.stdout:
            log.append(line.rstrip())
            log_counts.update(level for level in ("[WARN]", "[ERROR]", "[FATAL]", "Traceback") if level in line)

    reader = threading.Thread(target=read_log, daemon=True)
    reader.start()
    rclpy.init(args=[sys.argv[0]])  # the benchmark's own -p options are not ROS arguments
    node = rclpy.create_node("riav_soak_driver")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    status: dict[str, dict[str, str]] = {}

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for s in msg.status:
            if s.name.startswith(f"/{NODE_NAME}: "):
                status[s.name.rsplit(": ", 1)[1]] = {kv.key: kv.value for kv in s.values}

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
    received = collections.Counter()  # a consumer on depth and points, or the node computes nothing
    reliable = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Image, "depth/image", lambda msg: received.update(["depth"]), reliable)
    node.create_subscription(PointCloud2, "points", lambda msg: received.update(["points"]), reliable)
    publisher = Publisher(node, WallStream(args.rate, args.speed))
    samples: list[dict] = []
    try:
        deadline = time.monotonic() + 180.0
        while "inference" not in status and proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        if "inference" not in status:
            raise RuntimeError("the node did not come up:\n" + "\n".join(log))
        publisher.start()
        started = time.monotonic()
        next_sample = started
        end = started + args.minutes * 60.0
        while proc.poll() is None:
            now = time.monotonic()
            if now >= next_sample:
                samples.append(_sample(now - started, proc.pid, publisher.sent, received["depth"], status))
                writer.writerow(samples[-1])
                out.flush()
                print(_row(samples[-1]), flush=True)
                if now >= end:
                    break
                next_sample = min(next_sample + args.sample_period, end)
            executor.spin_once(timeout_sec=0.05)
    finally:
        publisher.stop.set()
        if publisher.is_alive():
            publisher.join(5)
        stop_sent = time.monotonic()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            code = f"killed after 60 s ({proc.wait(5)})"
        exit_s = time.monotonic() - stop_sent
        reader.join(5)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return {"samples": samples, "exit_code": code, "exit_s": exit_s, "log": list(log),
            "log_counts": dict(log_counts)}


def _sample(elapsed: float, pid: int, sent: int, depth_received: int, status: dict[str, dict[str, str]]) -> dict:
    inference, inputs, adapt = status.get("inference", {}), status.get("inputs", {}), status.get("adaptation", {})
    drops = {k[len("drops "):]: int(v) for k, v in inference.items() if k.startswith("drops ") and k != "drops total"}
    return {"elapsed_s": round(elapsed, 1), "rss_mb": round(rss_mb(pid), 1), "frames_sent": sent,
            "image_rate_hz": inputs.get("image rate (Hz)", ""), "keyframes": inference.get("keyframes", ""),
            "predictions": inference.get("predictions", ""), "depth_received": depth_received,
            "e2e_median_ms": inference.get("end-to-end latency median (ms)", ""),
            "e2e_p95_ms": inference.get("end-to-end latency p95 (ms)", ""),
            "model_median_ms": inference.get("model latency median (ms)", ""),
            "drops_total": inference.get("drops total", ""),
            "drops": ";".join(f"{reason}={n}" for reason, n in sorted(drops.items())),
            "adapt_steps": adapt.get("steps", ""), "adapt_buffer": adapt.get("buffer", ""),
            "adapt_buffer_bytes": adapt.get("buffer bytes", "")}


def _row(sample: dict) -> str:
    return (f"{sample['elapsed_s']:>8} {sample['rss_mb']:>8} {sample['frames_sent']:>7} "
            f"{sample['image_rate_hz']:>7} {sample['keyframes']:>6} {sample['predictions']:>6} "
            f"{sample['depth_received']:>6} "
            f"{sample['e2e_median_ms']:>10} {sample['e2e_p95_ms']:>10} {sample['model_median_ms']:>10}  "
            f"{sample['drops'] or '-'}"
            + (f"  adapt: {sample['adapt_steps']} steps, buffer {sample['adapt_buffer']} "
               f"({sample['adapt_buffer_bytes']} B)" if sample["adapt_steps"] != "" else ""))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=30.0, help="stream rate in Hz")
    parser.add_argument("--speed", type=float, default=1.0, help="camera speed in m/s")
    parser.add_argument("--sample-period", type=float, default=10.0, help="seconds between samples")
    parser.add_argument("--checkpoint", default="", help="node checkpoint (default: the packaged weights)")
    parser.add_argument("--threads", type=int, default=0, help="OMP_NUM_THREADS of the node (0: inherit)")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="another node parameter, as after --ros-args -p")
    parser.add_argument("--csv", default="soak_node.csv", help="samples file; refused if it exists")
    args = parser.parse_args()
    if "ROS_DOMAIN_ID" not in os.environ:
        parser.error("set ROS_DOMAIN_ID (a domain no other graph uses)")
    try:
        out = open(args.csv, "x", newline="", encoding="utf-8")
    except FileExistsError:
        parser.error(f"{args.csv} exists; choose another --csv")
    with out:
        writer = csv.DictWriter(out, fieldnames=COLUMNS)
        writer.writeheader()
        print(f"{'time s':>8} {'RSS MiB':>8} {'frames':>7} {'img Hz':>7} {'keyfr':>6} {'pred':>6} {'depth':>6} "
              f"{'e2e med ms':>10} {'e2e p95 ms':>10} {'model ms':>10}  drops by reason")
        result = soak(args, writer, out)
    _print_summary(args, result)
    return 0 if result["exit_code"] == 0 else 1


def _print_summary(args, result: dict) -> None:
    import torch

    samples = result["samples"]
    rss = [s["rss_mb"] for s in samples[1:]] or [s["rss_mb"] for s in samples]  # the first: before the stream
    last = samples[-1] if samples else {}
    print(f"\nriav-depth-node soak: {args.minutes:g} min, 640x480 rgb8 at {args.rate:g} Hz, camera {args.speed:g} m/s, "
          f"checkpoint {args.checkpoint or '(default weights)'}, params {' '.join(args.param) or '(defaults)'}, "
          f"OMP_NUM_THREADS {args.threads or os.environ.get('OMP_NUM_THREADS', '(unset)')}, "
          f"{os.cpu_count()} CPUs, torch {torch.__version__}, load average {os.getloadavg()[0]:.1f}")
    if rss:
        print(f"  RSS MiB             first {rss[0]:.0f}, min {min(rss):.0f}, max {max(rss):.0f}, last {rss[-1]:.0f}")
    print(f"  frames sent         {last.get('frames_sent', 0)}")
    print(f"  keyframes           {last.get('keyframes', '')}")
    print(f"  predictions         {last.get('predictions', '')} ({last.get('depth_received', 0)} depth images "
          f"received here)")
    print(f"  drops by reason     {last.get('drops') or 'none'}")
    print(f"  end-to-end latency  median {last.get('e2e_median_ms', '')} ms, p95 {last.get('e2e_p95_ms', '')} ms "
          f"(last 200 predictions); model median {last.get('model_median_ms', '')} ms")
    print(f"  node log            {result['log_counts'] or 'no warnings or errors'}")
    print(f"  final SIGINT        exit code {result['exit_code']} after {result['exit_s']:.1f} s")
    print(f"  samples written to  {args.csv}")
    if result["exit_code"] != 0:
        print("  last node output:\n    " + "\n    ".join(result["log"]))


if __name__ == "__main__":
    sys.exit(main())
