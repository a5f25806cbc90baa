"""Fixed planes against depth_range_mode auto (planes from the previous prediction) on the synthetic benchmark.

    python benchmarks/auto_depth_range.py --size 160x128 --iters 12 --max-predictions 40 --threads 1

Predictions run in benchmark order (sequence, then frame), as a node sees them; the auto range restarts at
the checkpoint's range with every sequence. Both modes score the same predictions with the paper's metrics.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from riav_core import load_model  # noqa: E402
from riav_core.auto_plane_range import AutoPlaneRange, AutoPlaneRangeConfig  # noqa: E402
from riav_core.evaluation import benchmark as bm  # noqa: E402
from riav_core.evaluation.metrics import MetricsAccumulator  # noqa: E402
from riav_core.model.config import DEFAULT_ITERS  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--size", default="160x128", help="WIDTHxHEIGHT")
    p.add_argument("--iters", type=int, default=DEFAULT_ITERS)
    p.add_argument("--sequences", type=int, default=8)
    p.add_argument("--max-predictions", type=int, default=40)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--near-margin", type=float, default=AutoPlaneRangeConfig.near_margin)
    p.add_argument("--far-margin", type=float, default=AutoPlaneRangeConfig.far_margin)
    p.add_argument("--min-ratio", type=float, default=AutoPlaneRangeConfig.min_ratio)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.size.split("x"))
    config = bm.BenchmarkConfig(num_sequences=args.sequences, height=height, width=width, iters=args.iters,
                                max_predictions=args.max_predictions)
    benchmark = bm.build_benchmark(config, bm.DEFAULT_CACHE_DIR)
    model = load_model(args.checkpoint)
    outer = model.config.trained_depth_range
    scores = {"fixed": MetricsAccumulator(config.metrics_config), "auto": MetricsAccumulator(config.metrics_config)}
    auto = AutoPlaneRange(AutoPlaneRangeConfig(near_margin=args.near_margin, far_margin=args.far_margin,
                                               min_ratio=args.min_ratio))
    sequence, widths = None, []
    for sample in benchmark:
        if sample.sequence != sequence:
            auto.reset()
            sequence = sample.sequence
        planes = {"fixed": outer, "auto": auto.current(outer)}
        widths.append(planes["auto"][1] / planes["auto"][0])
        for mode, depth_range in planes.items():
            with torch.inference_mode():
                out = model(sample.images, sample.intrinsics, sample.cam_to_world, iters=args.iters,
                            depth_range=depth_range)
            scores[mode].update(out["depth"][0], sample.depth[0])
            if mode == "auto":
                confidence = out.get("confidence")
                auto.update(out["depth"][0, 0].numpy(), None if confidence is None else confidence[0, 0].numpy())
    print(f"{len(benchmark)} benchmark predictions at {width}x{height}, {args.iters} GRU iterations, "
          f"planes {outer[0]:g}-{outer[1]:g} m; auto margins {args.near_margin:g}/{args.far_margin:g}, "
          f"min ratio {args.min_ratio:g}: far/near ratio median {np.median(widths):.1f} "
          f"(fixed {outer[1] / outer[0]:.1f}), {auto.resets} resets on low confidence or sequence changes")
    print("| planes | abs-rel | abs (m) | rmse (m) | δ<1.25 |\n|---|---|---|---|---|")
    for mode, accumulator in scores.items():
        m = accumulator.mean()
        print(f"| {mode} | {m['abs_rel']:.4f} | {m['abs']:.4f} | {m['rmse']:.4f} | {m['a1']:.4f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
