"""Image-in -> depth-out latency of riav-depth-node over DDS, next to the bare model latency, in one run.

    .venv/bin/python benchmarks/bench_node_latency.py                       # 320x256, 12 GRU iterations, 2 meas.
    .venv/bin/python benchmarks/bench_node_latency.py --width 96 --height 64 --iters 2 --n-meas 1 --frames 10
    .venv/bin/python benchmarks/bench_node_latency.py --variant full -p backend:=onnxruntime   # any node parameter

1. Bare model: model(images [1, 1 + n_meas, 3, H, W], ...) on random input, after warm-up, timed on one
   long-lived worker thread as the node runs it, and on the main thread. (On a loaded 2-core machine the
   main-thread number was several times slower, and noisier, than the worker-thread one.)
2. Node: the console script in a subprocess (random-weight checkpoint of the chosen variant, same settings),
   fed a synthetic 640x480 rgb8 stream with camera_info and PoseStamped (every frame a keyframe). Closed
   loop: the next frame is sent only after the previous depth arrived, so the numbers are latency, not
   queueing. Latency = depth received - image published (same clock), plus the node's own end-to-end and
   model medians from /diagnostics.
The two are interleaved (one bare forward, then one frame through the node, ...) and never run at the same
time, so on a shared machine both see the same background load.
"""
from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(REPO / "config" / "fastdds_localhost.xml")
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(20, 89)))

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stamp import measurement_stamp  # noqa: E402
from synthetic_publisher import WallStream, stream_publishers  # noqa: E402

STEP_M = 0.12  # camera travel between frames: every frame a keyframe


def _summary(seconds: list[float]) -> str:
    ms = np.asarray(seconds) * 1e3
    return f"median {np.median(ms):8.1f} ms   p95 {np.percentile(ms, 95):8.1f} ms   (n={len(ms)})"


class BareModel:
    """One timed forward per call on fixed random input of the node's shape."""

    def __init__(self, model, args) -> None:
        views = 1 + args.n_meas
        h, w = args.height, args.width
        self.model, self.iters = model, args.iters
        self.images = torch.rand(1, views, 3, h, w)
        self.K = torch.tensor([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1.0]]).expand(1, views, 3, 3).clone()
        self.poses = torch.eye(4).expand(1, views, 4, 4).clone()
        self.poses[0, :, 0, 3] = torch.arange(views) * 0.12

        self._worker = ThreadPoolExecutor(max_workers=1)  # one long-lived thread, like the node's worker

    def _forward(self) -> float:
        with torch.inference_mode():
            start = time.perf_counter()
            self.model(self.images, self.K, self.poses, iters=self.iters, depth_range=(0.25, 20.0))
            return time.perf_counter() - start

    def __call__(self) -> tuple[float, float]:
        """(worker-thread seconds, main-thread seconds) of one forward each."""
        return self._worker.submit(self._forward).result(), self._forward()


def node_latency(checkpoint: Path, args, bare: BareModel) -> tuple[list[float], list[tuple[float, float]],
                                                                  dict[str, str], str]:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    cmd = [str(Path(sys.executable).parent / "riav-depth-node"), "--ros-args",
           "--params-file", str(REPO / "config" / "riav_node.yaml"), "-p", f"checkpoint:={checkpoint}",
           "-p", f"inference_width:={args.width}", "-p", f"inference_height:={args.height}",
           "-p", f"gru_iters:={args.iters}", "-p", f"n_measurement_frames:={args.n_meas}",
           *(arg for param in args.node_params for arg in ("-p", param)), "-r", "__node:=riav_bench_node"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, start_new_session=True,
                            env=os.environ.copy())
    rclpy.init(args=[sys.argv[0]])  # the benchmark's own -p options are not ROS arguments
    node = rclpy.create_node("riav_latency_bench")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    received: dict[tuple[int, int], float] = {}
    diagnostics: dict[str, str] = {}

    def on_depth(msg: Image) -> None:
        received[(msg.header.stamp.sec, msg.header.stamp.nanosec)] = time.perf_counter()

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.endswith("riav_bench_node: inference"):
                diagnostics.update({kv.key: kv.value for kv in status.values})
            elif status.name.endswith("riav_bench_node: adaptation"):  # with -p adapt:=true
                diagnostics.update({f"adaptation {kv.key}": kv.value for kv in status.values})

    pub_info, pub_pose, pub_image = stream_publishers(node)
    node.create_subscription(Image, "depth/image", on_depth,
                             QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)

    def spin_until(predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not predicate():
            executor.spin_once(timeout_sec=0.005)
        return predicate()

    try:
        if not spin_until(lambda: pub_image.get_subscription_count() > 0 and bool(diagnostics), 120.0):
            raise RuntimeError("the node did not come up")
        spin_until(lambda: False, 0.5)
        frames = args.warmup + args.frames + 1
        stream = WallStream(rate_hz=10.0, speed=10.0 * STEP_M, travel=STEP_M * frames)  # one way, never back
        latencies, bare_times = [], []
        for i in range(frames):
            if i > 0:
                bare_seconds = bare()  # the node is idle now (closed loop)
            info, pose, image = stream.messages(i)
            pub_info.publish(info)
            pub_pose.publish(pose)
            spin_until(lambda: False, 0.02)  # a camera's camera_info and SLAM's pose precede the image here
            key = (image.header.stamp.sec, image.header.stamp.nanosec)
            sent = time.perf_counter()
            pub_image.publish(image)
            if i == 0:  # FIRST keyframe: nothing to predict
                spin_until(lambda: False, 0.2)
                continue
            if not spin_until(lambda: key in received, 300.0):
                raise RuntimeError(f"no depth for frame {i}")
            if i > args.warmup:
                latencies.append(received[key] - sent)
                bare_times.append(bare_seconds)
            spin_until(lambda: False, 0.1)
        spin_until(lambda: False, 1.5)  # one more diagnostics period
        return latencies, bare_times, dict(diagnostics), f"{stream.width}x{stream.height} rgb8"
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", default="base", choices=("base", "pose", "full"))
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--iters", type=int, default=12)
    parser.add_argument("--n-meas", type=int, default=2)
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("-p", dest="node_params", action="append", default=[], metavar="NAME:=VALUE",
                        help="a further node parameter, e.g. -p backend:=onnxruntime or -p adapt:=true (repeatable)")
    args = parser.parse_args()

    import riav_core

    torch.manual_seed(0)
    model = riav_core.build_model(args.variant)
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = riav_core.save_checkpoint(model, Path(tmp) / f"bench_{args.variant}.pt")
        model = riav_core.load_model(str(checkpoint))  # the weights the node will load (float16 round trip)
        bare_model = BareModel(model, args)
        for _ in range(args.warmup):
            bare_model()
        e2e, bare, diag, camera = node_latency(checkpoint, args, bare_model)
    print(measurement_stamp())
    print(f"riav-depth-node latency: variant {args.variant}, inference {args.width}x{args.height}, "
          f"gru_iters {args.iters}, {1 + args.n_meas} views, camera {camera}, torch threads "
          f"{torch.get_num_threads()}, {os.cpu_count()} CPUs, torch {torch.__version__}"
          + "".join(f", -p {param}" for param in args.node_params))
    worker, main_thread = [b[0] for b in bare], [b[1] for b in bare]
    print(f"  bare model, worker thread          {_summary(worker)}")
    print(f"  bare model, main thread            {_summary(main_thread)}")
    print(f"  image published -> depth received  {_summary(e2e)}")
    ratio = np.asarray(e2e) / np.asarray(worker)
    print(f"  end-to-end / bare (worker thread)  median of the paired ratios {np.median(ratio):6.2f}")
    print(f"  node-internal (diagnostics)        end-to-end median {diag.get('end-to-end latency median (ms)')} ms, "
          f"model median {diag.get('model latency median (ms)')} ms, predictions {diag.get('predictions')}, "
          f"drops total {diag.get('drops total')}")
    if "adaptation steps" in diag:
        print(f"  adaptation (diagnostics)           learner steps {diag['adaptation steps']}")


if __name__ == "__main__":
    main()
