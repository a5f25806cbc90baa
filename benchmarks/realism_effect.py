"""What each synthetic realism option costs: packaged weights and the plane sweep on validation frames, one at a time.

    python benchmarks/realism_effect.py                                   # 8 validation sequences, 32 predictions
    python benchmarks/realism_effect.py --size 320x256 --max-predictions 40 --rows none,glossy,all

The validation scenes (seeds 10^6+100 ..., neither training nor benchmark, as error_sources.py) are rendered
once per row with one option at the strength below, at the benchmark's keyframe choices (the node's keyframe
buffer on the true poses), so every row scores the same predictions of the same scenes: camera effects
(realism.RealismConfig, the consumer camera of finetune_effect.py plus a mild lens) change only the images;
surface options (synthetic.SceneConfig) change only materials and lighting, never geometry or trajectory.
A row that hurts the learned model more than the sweep is an effect the training data should show it.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from riav_core import load_model  # noqa: E402
from riav_core.data import realism, synthetic  # noqa: E402
from riav_core.evaluation import benchmark as bm  # noqa: E402
from riav_core.model.config import DEFAULT_ITERS  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from error_sources import VALIDATION_FIRST_SEED  # noqa: E402
from finetune_effect import CAMERA  # noqa: E402
from stamp import measurement_stamp  # noqa: E402

Camera, Scene = realism.RealismConfig, synthetic.SceneConfig
#: row name -> (what it sets, camera effects, surfaces); one option per row, then all of them together.
ROWS: dict[str, tuple[str, Camera, Scene]] = {
    "none": ("ideal renderer", Camera(), Scene()),
    "read noise": (f"read_noise_std={CAMERA.read_noise_std}", Camera(read_noise_std=CAMERA.read_noise_std), Scene()),
    "shot noise": (f"shot_noise={CAMERA.shot_noise}", Camera(shot_noise=CAMERA.shot_noise), Scene()),
    "motion blur": (f"motion_blur_shutter={CAMERA.motion_blur_shutter}",
                    Camera(motion_blur_shutter=CAMERA.motion_blur_shutter), Scene()),
    "exposure/WB drift": (f"exposure_std={CAMERA.exposure_std}, white_balance_std={CAMERA.white_balance_std}",
                          Camera(exposure_std=CAMERA.exposure_std, white_balance_std=CAMERA.white_balance_std),
                          Scene()),
    "vignetting": (f"vignetting={CAMERA.vignetting}", Camera(vignetting=CAMERA.vignetting), Scene()),
    "distortion": ("distortion=(-0.05, 0.01), undistorted", Camera(distortion=(-0.05, 0.01)), Scene()),
    "JPEG": (f"jpeg_quality={CAMERA.jpeg_quality}", Camera(jpeg_quality=CAMERA.jpeg_quality), Scene()),
    "low texture": ("low_texture_prob=0.5 (default 0.15)", Camera(), Scene(low_texture_prob=0.5)),
    "glossy": ("glossy_prob=0.5", Camera(), Scene(glossy_prob=0.5)),
    "multi-scale textures": ("multiscale_texture_prob=0.5", Camera(), Scene(multiscale_texture_prob=0.5)),
}
ROWS["all"] = ("every row above at once", Camera(**{**vars(CAMERA), "distortion": (-0.05, 0.01)}),
               Scene(low_texture_prob=0.5, glossy_prob=0.5, multiscale_texture_prob=0.5))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequences", type=int, default=8)
    p.add_argument("--max-predictions", type=int, default=32, help="per row, round-robin over the sequences")
    p.add_argument("--size", default="160x128", help="WIDTHxHEIGHT")
    p.add_argument("--iters", type=int, default=DEFAULT_ITERS, help="GRU iterations (the node's default)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated subset of: {', '.join(ROWS)}")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    rows = [r for r in args.rows.split(",") if r]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        print(f"unknown rows {unknown}; choose from {list(ROWS)}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.size.lower().split("x"))
    config = bm.BenchmarkConfig(num_sequences=args.sequences, first_seed=VALIDATION_FIRST_SEED, height=height,
                                width=width, max_predictions=args.max_predictions, iters=args.iters)
    started = time.monotonic()
    selections = bm.benchmark_selections(config)
    model = load_model().eval()
    methods = {"model": bm.model_method(model, args.iters),
               "sweep": bm.plane_sweep_method(model.config.trained_depth_range, 64)}
    results: dict[str, dict[str, dict]] = {}
    for row in rows:
        _, camera, scene = ROWS[row]
        frames = bm.SyntheticBenchmark(config, [bm.render_sequence(config, seed, preds, camera, scene)
                                                for seed, preds in zip(config.seeds, selections)])
        results[row] = {name: bm.evaluate_method(method, frames)[1] for name, method in methods.items()}
        print(f"{row}: model abs-rel {results[row]['model']['abs_rel']:.4f}, sweep "
              f"{results[row]['sweep']['abs_rel']:.4f} ({time.monotonic() - started:.0f} s)", file=sys.stderr,
              flush=True)

    predictions = sum(len(s) for s in selections)
    print(measurement_stamp(args.threads))
    print(f"packaged weights ({args.iters} GRU iterations) and plane sweep (64 planes): {predictions} validation "
          f"predictions (seeds {config.seeds[0]}..{config.seeds[-1]}), {width}x{height}, "
          f"{time.monotonic() - started:.0f} s\n")
    print("| realism | setting | model abs-rel | Δ | model δ<1.25 | sweep abs-rel | Δ | sweep δ<1.25 |")
    print("|---|---|---|---|---|---|---|---|")
    base = results.get("none")
    for row in rows:
        m, s = results[row]["model"], results[row]["sweep"]
        dm = f"{m['abs_rel'] - base['model']['abs_rel']:+.4f}" if base else "-"
        ds = f"{s['abs_rel'] - base['sweep']['abs_rel']:+.4f}" if base else "-"
        print(f"| {row} | {ROWS[row][0]} | {m['abs_rel']:.4f} | {dm} | {m['a1']:.4f} | {s['abs_rel']:.4f} | {ds} | "
              f"{s['a1']:.4f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
