"""How depth degrades with pose error: checkpoints and the plane sweep on the synthetic benchmark, per noise level.

    python benchmarks/pose_noise_table.py                                      # packaged weights + plane sweep
    python benchmarks/pose_noise_table.py --checkpoint candidate=runs/x/model_averaged.pt --max-predictions 64

A SLAM or VIO pose errs by about a degree and a few centimetres per frame; the learned model's pose net is
there to correct that, the plane sweep has nothing to correct it with. Every level renders the held-out
benchmark scenes (seeds 10^6 ...) with independent errors of that size on each *given* pose (the rotation's
std in degrees, the camera centre's per axis in metres) while ground truth stays exact. Keyframes are chosen
on the true poses, so every level scores the same predictions: the ratio to the noise-free row is paired.

With --pose-correction every method is also scored on poses re-estimated from SIFT matches first
(riav_core.pose_correction), and the exact matches are triangulated with those poses as well.

The "exact matches, given poses" row triangulates every pixel's exact correspondences (true depth and poses)
with the given poses (riav_core.evaluation.exact_matching): the error the poses alone cause a method that
trusts them, however well it matches. It is a bound, not a method, so its ratio column is empty.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from riav_core import load_model  # noqa: E402
from riav_core.evaluation import benchmark as bm  # noqa: E402
from riav_core.evaluation.exact_matching import evaluate_exact_matching  # noqa: E402
from riav_core.pose_alignment import PoseAlignmentConfig  # noqa: E402
from riav_core.pose_correction import correct_poses_from_matches  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stamp import measurement_stamp  # noqa: E402

DEFAULT_LEVELS = "0,0;0.25,0.005;0.5,0.01;1,0.02"
SWEEP = "plane sweep"
EXACT = "exact matches, given poses"
EXACT_CORRECTED = "exact matches, corrected poses"


def parse_levels(text: str) -> list[tuple[float, float]]:
    """'DEG,METRES;DEG,METRES;...' -> [(deg, m), ...]; the first level should be 0,0 (the ratios' reference)."""
    levels = []
    for part in text.split(";"):
        deg, metres = (float(v) for v in part.split(","))
        if deg < 0 or metres < 0:
            raise argparse.ArgumentTypeError(f"pose noise must be >= 0, got {part!r}")
        levels.append((deg, metres))
    return levels


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", action="append", default=[], metavar="[LABEL=]PATH",
                   help="weights to score (repeatable; default: the packaged weights)")
    p.add_argument("--levels", type=parse_levels, default=parse_levels(DEFAULT_LEVELS),
                   help=f"'DEG,METRES;...' per-frame pose noise levels (default {DEFAULT_LEVELS})")
    p.add_argument("--size", default="320x256", help="WIDTHxHEIGHT")
    p.add_argument("--iters", type=int, default=4, help="GRU iterations")
    p.add_argument("--sequences", type=int, default=8)
    p.add_argument("--max-predictions", type=int, default=None, help="cap per level, round-robin over sequences")
    p.add_argument("--no-sweep", action="store_true", help="leave the plane sweep out")
    p.add_argument("--pose-alignment", action="store_true",
                   help="also score each checkpoint with photometric pose alignment (riav_core.pose_alignment)")
    p.add_argument("--pose-correction", action="store_true",
                   help="also score each method on poses corrected from image features (riav_core.pose_correction)")
    p.add_argument("--alignment-rounds", type=int, default=PoseAlignmentConfig().rounds,
                   help="with --pose-alignment: at most this many align-and-predict rounds")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cache-dir", type=Path, default=bm.DEFAULT_CACHE_DIR, help="where rendered levels are kept")
    return p.parse_args(argv)


def checkpoints(entries: list[str]) -> dict[str, str | None]:
    """LABEL -> path (None = the packaged weights)."""
    if not entries:
        return {"packaged weights": None}
    named = {}
    for entry in entries:
        label, _, path = entry.rpartition("=")
        named[label or Path(path).name] = path
    return named


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.size.lower().split("x"))
    models = {label: load_model(path).eval() for label, path in checkpoints(args.checkpoint).items()}
    depth_range = next(iter(models.values())).config.trained_depth_range
    methods = {label: bm.model_method(model, args.iters) for label, model in models.items()}
    if args.pose_alignment:
        methods.update({f"{label} + pose alignment": bm.model_method(model, args.iters,
                                                                      pose_alignment=PoseAlignmentConfig(rounds=args.alignment_rounds))
                        for label, model in models.items()})
    if not args.no_sweep:
        methods[SWEEP] = bm.plane_sweep_method(depth_range, 64)
    if args.pose_correction:
        methods.update({f"{label} + pose correction": bm.pose_corrected(method) for label, method in list(methods.items())})
    started = time.monotonic()
    results: dict[tuple[float, float], dict[str, dict]] = {}
    predictions = 0
    for level in args.levels:
        config = bm.BenchmarkConfig(num_sequences=args.sequences, height=height, width=width, iters=args.iters,
                                    pose_rotation_deg=level[0], pose_translation_m=level[1],
                                    max_predictions=args.max_predictions)
        frames = bm.build_benchmark(config, args.cache_dir)
        predictions = len(frames)
        results[level] = {}
        for name, method in methods.items():
            results[level][name] = bm.evaluate_method(method, frames)[1]
            print(f"{level[0]:g} deg, {100 * level[1]:g} cm: {name} abs-rel {results[level][name]['abs_rel']:.4f} "
                  f"({time.monotonic() - started:.0f} s)", file=sys.stderr, flush=True)
        results[level][EXACT] = evaluate_exact_matching(frames, frames.metrics_config)
        if args.pose_correction:
            corrected = [dataclasses.replace(s, cam_to_world=correct_poses_from_matches(s.images, s.intrinsics, s.cam_to_world)[0])
                         for s in frames]
            results[level][EXACT_CORRECTED] = evaluate_exact_matching(corrected, frames.metrics_config)

    print(measurement_stamp(args.threads))
    print(f"{args.iters} GRU iterations, plane sweep 64 planes over {depth_range[0]:g}-{depth_range[1]:g} m; "
          f"{predictions} benchmark predictions per level, {width}x{height}, {time.monotonic() - started:.0f} s\n")
    print("| pose noise per frame | method | abs-rel | × noise-free | δ<1.25 |")
    print("|---|---|---|---|---|")
    reference = results[args.levels[0]]
    for level in args.levels:
        for name in [*methods, EXACT, *([EXACT_CORRECTED] if args.pose_correction else [])]:
            m, noise_free = results[level][name], reference[name]["abs_rel"]
            ratio = "–" if name in (EXACT, EXACT_CORRECTED) else f"{m['abs_rel'] / noise_free:.2f}×"
            print(f"| {level[0]:g}°, {100 * level[1]:g} cm | {name} | {m['abs_rel']:.4f} | {ratio} | "
                  f"{m['a1']:.4f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
