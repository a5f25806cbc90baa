"""Where the learned model's depth error comes from: the paper's metrics of its intermediate depths.

    python benchmarks/error_sources.py                                  # packaged weights, 80 validation predictions
    python benchmarks/error_sources.py --checkpoint runs/x/model.pt --max-predictions 40 --iters 12
    python benchmarks/error_sources.py --size 320x256 --sequences 16 --baseline-band 0,0.08 --max-predictions 48

Scored on *validation* scenes (seeds 10^6+100 ..., neither training nor benchmark), so that choosing what to
train next does not tune to the benchmark. Rows, from the matching to the output:

- cost volume winner-take-all: the best of the 64 coarse planes at 1/4 resolution (nearest upsampling);
- iteration 0 (soft-argmin): where the GRU starts;
- coarse index after the last iteration, bilinearly upsampled: what the GRU found, before convex upsampling;
- fine plane at the upsampled index: convex upsampling, without the probability-weighted 9-tap read-out;
- final: the model's output;
- final, per-frame median scaled: the final depth times median(GT / prediction) of its frame, i.e. the error
  that is left once each frame's overall scale is right. A large gap to "final" means a per-frame scale error
  (for example from training with 1 cm of per-frame pose noise on ~10 cm baselines).

``--baseline-band LO,HI`` keeps only predictions whose largest baseline (m) is in [LO, HI): the unfiltered
validation scenes have few below 8 cm (~19 %, the benchmark ~27 %), too few to compare checkpoints there.

Below the table: the spread of the per-frame scale median(prediction / GT), and abs-rel on depth edges (a GT
depth jump above 10 % within 2 px) against the rest.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from riav_core import load_model  # noqa: E402
from riav_core.model.depth_head import sample_bins  # noqa: E402
from riav_core.evaluation import benchmark as bm  # noqa: E402
from riav_core.evaluation.metrics import MetricsAccumulator  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stamp import measurement_stamp  # noqa: E402

VALIDATION_FIRST_SEED = bm.TRAINING_SEED_LIMIT + 100
ROWS = ("cost volume winner-take-all", "iteration 0 (soft-argmin)", "coarse index, last iteration",
        "fine plane at upsampled index", "final", "final, per-frame median scaled")
EDGE_JUMP = 1.1  # max/min GT depth ratio within a 5x5 window that makes a pixel an edge pixel


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None, help="weights (default: the packaged ones)")
    p.add_argument("--iters", type=int, default=4)
    p.add_argument("--max-predictions", type=int, default=80)
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--size", default="160x128", help="WIDTHxHEIGHT")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--baseline-band", default=None, metavar="LO,HI",
                   help="keep predictions whose largest baseline (m) is in [LO, HI), e.g. 0,0.08")
    return p.parse_args(argv)


def intermediate_depths(model: torch.nn.Module, sample: bm.EvalSample, iters: int) -> dict[str, torch.Tensor]:
    """The depths of ROWS (but the scaled one) for one prediction, each [1,H,W] at the GT's resolution."""
    with torch.inference_mode():
        out = model(sample.images, sample.intrinsics, sample.cam_to_world, iters=iters, keep_debug=True,
                    return_iterations=True)
    bins, fine_bins = model.bins(model.config.trained_depth_range, sample.images.device)
    size = tuple(sample.depth.shape[-2:])
    last_pass = "pass2" if model.config.use_pose_net else "pass1"
    volume = out[f"cost_volume_{last_pass}"]                           # [1,64,h,w] matching scores
    index = out[f"index_iters_{last_pass}"][-1]                        # [1,1,h,w] coarse plane index
    coarse = sample_bins(bins, index).clamp(float(bins[0]), float(bins[-1]))
    fine = sample_bins(fine_bins, out["index_up_iters"][-1]).clamp(float(fine_bins[0]), float(fine_bins[-1]))
    return {
        ROWS[0]: F.interpolate(bins[volume.argmax(1, keepdim=True)], size=size, mode="nearest")[0],
        ROWS[1]: out["depth_iters"][0][0],
        ROWS[2]: F.interpolate(coarse, size=size, mode="bilinear", align_corners=True)[0],
        ROWS[3]: fine[0],
        ROWS[4]: out["depth"][0],
    }


def edge_mask(gt: torch.Tensor) -> torch.Tensor:
    """[1,H,W] GT -> pixels within 2 px of a depth jump above EDGE_JUMP."""
    high = F.max_pool2d(gt[None], 5, 1, 2)[0]
    low = -F.max_pool2d(-gt[None], 5, 1, 2)[0]
    return high / low.clamp(min=1e-3) > EDGE_JUMP


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.size.lower().split("x"))
    band = tuple(float(v) for v in args.baseline_band.split(",")) if args.baseline_band else None
    config = bm.BenchmarkConfig(num_sequences=args.sequences, first_seed=VALIDATION_FIRST_SEED, height=height,
                                width=width, max_predictions=args.max_predictions, baseline_band_m=band)
    frames = bm.build_benchmark(config, bm.DEFAULT_CACHE_DIR)
    model = load_model(args.checkpoint).eval()
    scoring = frames.metrics_config
    accumulators = {row: MetricsAccumulator(scoring) for row in ROWS}
    scales, edge_errors, flat_errors = [], [], []
    for sample in frames:
        gt = sample.depth[0]
        valid = (gt > scoring.min_depth) & (gt < scoring.max_depth)
        depths = intermediate_depths(model, sample, args.iters)
        final = depths[ROWS[4]]
        scale = float((final[valid] / gt[valid]).median()) if valid.any() else 1.0
        depths[ROWS[5]] = final / scale
        for row, depth in depths.items():
            accumulators[row].update(depth, gt)
        scales.append(scale)
        relative = (final - gt).abs() / gt.clamp(min=1e-3)
        edges = edge_mask(gt) & valid
        if edges.any():
            edge_errors.append(float(relative[edges].mean()))
        if (valid & ~edges).any():
            flat_errors.append(float(relative[valid & ~edges].mean()))

    print(measurement_stamp())
    print(f"{args.checkpoint or 'packaged weights'}: {len(frames)} validation predictions "
          f"(seeds {config.seeds[0]}..{config.seeds[-1]}), {width}x{height}, {args.iters} iterations"
          f"{f', baselines {band[0]:g}-{band[1]:g} m' if band else ''}\n")
    print(f"| {'depth':32s} | abs-rel | rmse-log | δ<1.25 | δ<1.25² |")
    print(f"|{'-' * 34}|---------|----------|--------|---------|")
    for row in ROWS:
        m = accumulators[row].mean()
        print(f"| {row:32s} | {m['abs_rel']:7.4f} | {m['rmse_log']:8.4f} | {m['a1']:6.4f} | {m['a2']:7.4f} |")
    s = np.asarray(scales)
    print(f"\nper-frame scale median(prediction / GT): median {np.median(s):.3f}, "
          f"10-90 % {np.percentile(s, 10):.3f}-{np.percentile(s, 90):.3f}")
    print(f"abs-rel on depth edges {np.mean(edge_errors):.4f}, elsewhere {np.mean(flat_errors):.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
