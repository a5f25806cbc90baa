"""Write/read throughput of riav_ros.bag on a 300-frame 320x256 rgb8 + 32FC1 bag (one line per compression).

Usage: PYTHONPATH=. .venv/bin/python benchmarks/bench_bag.py [--frames 300] [--out /tmp/bench_bag]
Write = build messages (``msg.data = arr.tobytes()``) + serialize + MCAP; read = BagReader.messages()
(decompress + CRC + deserialize) + ``np.frombuffer`` views. Reads come from a hot page cache.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from sensor_msgs.msg import Image

from riav_ros.bag import BagReader, BagWriter

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stamp import measurement_stamp  # noqa: E402

H, W = 256, 320


def _frames(n: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Synthetic but compressible like camera data: gradients plus a little noise."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:H, 0:W]
    rgb, depth = [], []
    for i in range(n):
        base = (xx + yy + 3 * i) % 256
        noise = rng.integers(-8, 9, (H, W, 3))
        rgb.append(np.clip(base[..., None] + noise, 0, 255).astype(np.uint8))
        depth.append((1.0 + 0.01 * xx + 0.001 * i + rng.normal(0, 0.002, (H, W))).astype(np.float32))
    return rgb, depth


def _image(arr: np.ndarray, encoding: str, stamp_ns: int) -> Image:
    m = Image(height=H, width=W, encoding=encoding, step=W * arr.itemsize * (arr.shape[2] if arr.ndim == 3 else 1))
    m.header.frame_id = "camera_optical"
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    m.data = arr.tobytes()
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--out", type=Path, default=None, help="scratch directory (default: a temp dir)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_bag_"))
    out.mkdir(parents=True, exist_ok=True)
    rgb, depth = _frames(args.frames)
    payload = sum(a.nbytes for a in rgb) + sum(a.nbytes for a in depth)
    print(measurement_stamp())
    print(f"{args.frames} frames of rgb8 + 32FC1 {W}x{H}: {payload / 1e6:.1f} MB of pixels")
    print(f"{'compression':>11} | {'write MB/s':>10} {'pairs/s':>8} | {'file MB':>8} | {'read MB/s':>9} {'pairs/s':>8}")
    for comp in ("none", "lz4", "zstd"):
        path = out / f"bench_{comp}.mcap"
        t0 = time.perf_counter()
        with BagWriter(path, compression=comp, overwrite=True) as w:
            for i in range(args.frames):
                t = 1_000_000_000 + i * 33_333_333
                w.write("/cam/image_raw", _image(rgb[i], "rgb8", t), t)
                w.write("/cam/depth", _image(depth[i], "32FC1", t), t)
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        n, checksum = 0, 0.0
        with BagReader(path) as r:
            for _, _, _, msg in r.messages():
                a = np.frombuffer(msg.data, np.float32 if msg.encoding == "32FC1" else np.uint8)
                checksum += float(a[0])
                n += 1
        t_read = time.perf_counter() - t0
        assert n == 2 * args.frames, n
        size = path.stat().st_size
        print(f"{comp:>11} | {payload / t_write / 1e6:10.0f} {args.frames / t_write:8.0f} | {size / 1e6:8.1f} | "
              f"{payload / t_read / 1e6:9.0f} {args.frames / t_read:8.0f}")
    if args.out is None:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
