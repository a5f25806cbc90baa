"""Cost of robot inputs per frame: CompressedImage decoding at 640x480 and TF lookups (one line each).

Usage: PYTHONPATH=. .venv/bin/python benchmarks/bench_inputs.py [--repeats 200] [--threads 1]

Images are a rendered 640x480 frame of the synthetic scene (riav_core's renderer, the demo seed), encoded
with OpenCV as image_transport does (JPEG quality 95 = compressed_image_transport's default, PNG level 3 =
its default); "decode" is riav_ros.messages.image_codec (bytes -> RGB array), what the pipeline pays per image
before anything else. TF: a map->odom->base_link->camera_optical chain with odom->base_link at 100 Hz over
60 s (6000 stamped transforms) and two static links; a lookup between stamps interpolates (slerp) one link.
"""
from __future__ import annotations

import argparse
import math
import time

import cv2
import numpy as np
import torch
from sensor_msgs.msg import CompressedImage

from riav_core.data.synthetic import make_sequence
from riav_ros.messages.conversions import image_to_rgb8, numpy_to_image
from riav_ros.tools.demo import DEMO_SEED
from riav_ros.messages.image_codec import compressed_depth_to_metres, compressed_to_rgb8
from riav_ros.inputs.tf_tree import TransformTree


def _timed(fn, repeats: int) -> tuple[float, float]:
    """(median, p95) milliseconds of ``repeats`` calls after two warm-up calls."""
    fn(), fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1e3)
    return float(np.median(samples)), float(np.percentile(samples, 95))


def _compressed(fmt: str, payload: bytes) -> CompressedImage:
    msg = CompressedImage(format=fmt)
    msg.data = payload
    return msg


def _yaw(x: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[0, 3] = x
    return T


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1, help="OpenCV and torch threads (default 1)")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    torch.set_num_threads(args.threads)
    seq = make_sequence(DEMO_SEED, 1, height=480, width=640)
    rgb = (seq.images[0] * 255.0).round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).numpy()
    depth_mm = np.where(seq.depths[0, 0].numpy() > 0, np.round(seq.depths[0, 0].numpy() * 1000), 0).astype(np.uint16)
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    png = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])[1].tobytes()
    depth_png = b"\x00" * 12 + cv2.imencode(".png", depth_mm, [cv2.IMWRITE_PNG_COMPRESSION, 3])[1].tobytes()
    raw = numpy_to_image(rgb, "rgb8")
    cases = [
        ("raw rgb8 Image (reference)", rgb.nbytes, lambda: image_to_rgb8(raw)),
        ("JPEG q95 CompressedImage", len(jpeg),
         lambda m=_compressed("rgb8; jpeg compressed bgr8", jpeg): compressed_to_rgb8(m)),
        ("PNG level 3 CompressedImage", len(png),
         lambda m=_compressed("rgb8; png compressed bgr8", png): compressed_to_rgb8(m)),
        ("compressedDepth 16UC1 PNG (ground truth)", len(depth_png),
         lambda m=_compressed("16UC1; compressedDepth png", depth_png): compressed_depth_to_metres(m)),
    ]
    print(f"640x480, {args.repeats} repeats, {args.threads} thread(s), torch {torch.__version__}, "
          f"OpenCV {cv2.__version__}")
    print("| input | bytes | median ms | p95 ms |\n|---|---|---|---|")
    for name, size, fn in cases:
        median, p95 = _timed(fn, args.repeats)
        print(f"| {name} | {size} | {median:.3f} | {p95:.3f} |")

    tree = TransformTree(buffer_duration=math.inf)  # all 60 s of stamps kept, as replay keeps a whole bag
    tree.add("map", "odom", _yaw(2.0, 0.3), static=True)
    tree.add("base_link", "camera_optical", _yaw(0.1, 0.0), static=True)
    for i in range(6000):
        tree.add("odom", "base_link", _yaw(0.01 * i, 0.001 * i), 1000.0 + 0.01 * i)
    stamps = iter(np.linspace(1001.0, 1059.0, 10 ** 6))
    exact = iter(1000.0 + 0.01 * np.arange(100, 5900).repeat(200))
    print("\n| TF lookup map <- camera_optical (3 links, 6000 stamped) | median ms | p95 ms |\n|---|---|---|")
    for name, source in (("between stamps (slerp)", stamps), ("at a stamp", exact)):
        median, p95 = _timed(lambda s=source: tree.lookup("map", "camera_optical", next(s)), args.repeats)
        print(f"| {name} | {median:.3f} | {p95:.3f} |")


if __name__ == "__main__":
    main()
