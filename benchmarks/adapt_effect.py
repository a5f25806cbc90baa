"""What online adaptation buys on one recording: the packaged weights with and without riav_core.adapt.

    python benchmarks/adapt_effect.py                                     # 360 frames at 160x128, realism on
    python benchmarks/adapt_effect.py --frames 60 --max-predictions 6     # a smoke run of a few keyframes

A held-out synthetic recording (seed 10^6+6000 ..., neither training, benchmark, validation nor
finetune_effect's scenes) with a consumer camera's realism (finetune_effect.CAMERA) is replayed in time order at
the node's keyframe choices, through the core API only (no ROS), exactly as `riav-replay --adapt` drives it:
before each prediction the predictor takes the adopted weights (`slot.apply_if_newer`), after it the views go
to the learner (`observe`) and the learner runs its steps (`step_now`, synchronous, seeded). Without
adaptation the same predictions run on the packaged weights. Printed: abs-rel over the last third of the
predictions (the part a robot sees after it has learnt for a while), over all of them, the learner's steps,
swaps and validation scores, the wall time of each run, the median / p95 of a prediction and of a learner
step (step_now, with its validations) in milliseconds.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from riav_core import load_model  # noqa: E402
from riav_core.adapt import AdaptConfig, OnlineLearner  # noqa: E402
from riav_core.data import realism, synthetic  # noqa: E402
from riav_core.evaluation import benchmark as bm  # noqa: E402
from riav_core.model.config import DEFAULT_ITERS  # noqa: E402
from riav_core.evaluation.metrics import MetricsAccumulator, MetricsConfig  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from finetune_effect import CAMERA  # noqa: E402
from stamp import measurement_stamp  # noqa: E402

ADAPT_FIRST_SEED = bm.TRAINING_SEED_LIMIT + 6000


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    defaults = AdaptConfig()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=360, help="frames of the recording (30 fps)")
    p.add_argument("--size", default="160x128", help="WIDTHxHEIGHT of the frames (the inference size)")
    p.add_argument("--sequence", type=int, default=0, help="which held-out recording (seed offset)")
    p.add_argument("--no-realism", action="store_true", help="ideal rendered images instead of the consumer camera")
    p.add_argument("--image-noise", type=float, default=0.02, help="std of the sensor noise (images in [0, 1])")
    p.add_argument("--max-predictions", type=int, default=0, help="stop after this many predictions (0 = all)")
    p.add_argument("--eval-iters", type=int, default=DEFAULT_ITERS, help="GRU iterations of the predictions (node default)")
    p.add_argument("--steps-per-keyframe", type=int, default=defaults.steps_per_keyframe)
    p.add_argument("--validate-every", type=int, default=defaults.validate_every)
    p.add_argument("--holdout-every", type=int, default=defaults.holdout_every)
    p.add_argument("--train-iters", type=int, default=defaults.iters)
    p.add_argument("--lr", type=float, default=defaults.lr)
    p.add_argument("--trainable", default=defaults.trainable)
    p.add_argument("--seed", type=int, default=defaults.seed, help="the learner's seed")
    p.add_argument("--threads", type=int, default=1)
    return p.parse_args(argv)


def render(args: argparse.Namespace, height: int, width: int) -> synthetic.SyntheticSequence:
    camera = realism.RealismConfig() if args.no_realism else CAMERA
    return realism.render_realistic(ADAPT_FIRST_SEED + args.sequence, args.frames, height, width, 30.0, camera,
                                    noise=synthetic.NoiseConfig(image_std=args.image_noise))


def replay(sequence: synthetic.SyntheticSequence, predictions: list, iters: int,
           learner_config: AdaptConfig | None) -> dict:
    """Predict every keyframe in time order (adapting between them when `learner_config` is given)."""
    model = load_model()
    learner = OnlineLearner(model, learner_config, log=print) if learner_config is not None else None
    depth_range = model.config.trained_depth_range
    images_u8 = (sequence.images.clamp(0, 1) * 255).round().to(torch.uint8)
    K = sequence.K.float()
    accumulator = MetricsAccumulator(MetricsConfig())
    abs_rel, predict_s, step_s = [], [], []
    started = time.monotonic()
    for reference, measurements in predictions:
        views = [reference, *measurements]
        if learner is not None:
            learner.slot.apply_if_newer(model)
        images = images_u8[views].float().div(255.0)[None]
        intrinsics = K.expand(len(views), 3, 3)[None]
        poses = sequence.cam_to_world[views].float()[None]
        tick = time.perf_counter()
        with torch.inference_mode():
            depth = model(images, intrinsics, poses, iters=iters, depth_range=depth_range)["depth"]
        predict_s.append(time.perf_counter() - tick)
        scored = len(accumulator)
        accumulator.update(depth[0].float(), sequence.depths[reference])
        abs_rel.append(accumulator.frames[-1]["abs_rel"] if len(accumulator) > scored else float("nan"))
        if learner is not None:
            learner.observe(images_u8[views].permute(0, 2, 3, 1).numpy(), intrinsics[0].numpy(), poses[0].numpy())
            tick = time.perf_counter()
            if learner.step_now():
                step_s.append(time.perf_counter() - tick)
    seconds = time.monotonic() - started
    values = np.array(abs_rel, dtype=np.float64)
    last_third = values[len(values) - max(1, len(values) // 3):]
    result = {"abs_rel_last_third": float(np.nanmean(last_third)), "abs_rel_all": float(np.nanmean(values)),
              "predictions": len(values), "seconds": seconds, "predict_ms": median_p95_ms(predict_s),
              "step_ms": median_p95_ms(step_s)}
    if learner is not None:
        status = learner.snapshot()
        learner.close()
        result.update({k: status[k] for k in ("steps", "swaps", "validation_start", "validation_now", "errors")})
    return result


def median_p95_ms(seconds: list[float]) -> tuple[float, float]:
    """(median, p95) in milliseconds; NaN for none."""
    if not seconds:
        return float("nan"), float("nan")
    values = np.asarray(seconds) * 1e3
    return float(np.median(values)), float(np.percentile(values, 95))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.size.split("x"))
    tick = time.monotonic()
    sequence = render(args, height, width)
    predictions = bm.select_predictions(sequence.cam_to_world.double().numpy(), 2)
    if args.max_predictions:
        predictions = predictions[: args.max_predictions]
    print(f"rendered {args.frames} frames at {width}x{height} in {time.monotonic() - tick:.0f} s; "
          f"{len(predictions)} keyframe predictions", flush=True)
    config = AdaptConfig(enabled=True, steps_per_keyframe=args.steps_per_keyframe, validate_every=args.validate_every,
                         holdout_every=args.holdout_every, iters=args.train_iters, lr=args.lr,
                         trainable=args.trainable, seed=args.seed)
    rows = {"packaged weights": replay(sequence, predictions, args.eval_iters, None),
            "adapted online": replay(sequence, predictions, args.eval_iters, config)}
    print(measurement_stamp(args.threads))
    print(f"\n{len(predictions)} predictions, {args.eval_iters} GRU iterations; adaptation: {config}")
    print("| run | abs-rel, last third | abs-rel, all | wall time (s) | prediction ms, median / p95 | "
          "learner step ms, median / p95 | steps | swaps | photometric start → now |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, row in rows.items():
        learnt = (f"{row['steps']} | {row['swaps']} | {row['validation_start']:.4f} → {row['validation_now']:.4f}"
                  if "steps" in row else "– | – | –")
        step = "–" if "steps" not in row else f"{row['step_ms'][0]:.0f} / {row['step_ms'][1]:.0f}"
        print(f"| {name} | {row['abs_rel_last_third']:.4f} | {row['abs_rel_all']:.4f} | {row['seconds']:.1f} | "
              f"{row['predict_ms'][0]:.0f} / {row['predict_ms'][1]:.0f} | {step} | {learnt} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
