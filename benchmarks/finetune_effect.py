"""What fine-tuning on a recording buys: packaged weights vs self-supervised vs supervised fine-tuning vs the sweep.

    python benchmarks/finetune_effect.py --minutes 20 --size 160x128 --threads 1
    python benchmarks/finetune_effect.py --minutes 5 --modes self_supervised --trainable refinement --lr 1e-4

Held-out synthetic recordings (seeds 10^6+5000 ..., neither training, benchmark nor validation scenes) are
rendered with sensor noise (with --realism also the camera effects of realism.py) and treated like a user's
bags: each sequence's frames go through the node's keyframe buffer; the first (1 - val_fraction) of its
predictions train, the tail is held out. Each fine-tuning mode starts from the packaged weights with the same
wall-clock budget; the table scores every method on the held-out tail's predictions and on the training
part's (the frames of the same recordings a robot would fine-tune on and then see again), with the paper's
metrics at the node's keyframe choices.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from riav_core import load_model  # noqa: E402
from riav_core.data import realism, synthetic  # noqa: E402
from riav_core.evaluation import benchmark as bm  # noqa: E402
from riav_core.model.config import DEFAULT_ITERS  # noqa: E402
from riav_core.evaluation.metrics import MetricsConfig  # noqa: E402
from riav_core.train.finetune import (OUTPUT_CHOICES, UNBOUNDED_STEPS, FinetuneConfig, PosedSequence,  # noqa: E402
                                      build_samples, prepare)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stamp import measurement_stamp  # noqa: E402

FINETUNE_FIRST_SEED = bm.TRAINING_SEED_LIMIT + 5000


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequences", type=int, default=2)
    p.add_argument("--frames", type=int, default=240, help="frames per sequence (30 fps)")
    p.add_argument("--size", default="160x128", help="WIDTHxHEIGHT of training and evaluation")
    p.add_argument("--image-noise", type=float, default=0.02, help="std of the sensor noise (images in [0, 1])")
    p.add_argument("--realism", action="store_true", help="also the camera effects of CAMERA (blur, exposure and "
                   "white-balance drift, vignetting, JPEG)")
    p.add_argument("--minutes", type=float, default=20.0, help="training wall time per fine-tuning mode")
    p.add_argument("--steps", type=int, default=0, help="optimiser steps per mode (0 = until --minutes); a "
                   "step budget gives the same result on a loaded and an idle machine")
    p.add_argument("--modes", default="self_supervised,supervised")
    p.add_argument("--lr", type=float, default=FinetuneConfig.lr)
    p.add_argument("--lr-milestones", default="", help="comma-separated fractions of --steps where the learning "
                   "rate halves (default: constant)")
    p.add_argument("--keep", default="auto", choices=OUTPUT_CHOICES,
                   help="which validated weights each run's best.pt holds (riav-finetune --keep)")
    p.add_argument("--average-start", type=float, default=None,
                   help="also score the weight average (SWA) of the checkpoints from this fraction of --steps on")
    p.add_argument("--train-iters", type=int, default=4)
    p.add_argument("--eval-iters", type=int, default=DEFAULT_ITERS, help="GRU iterations at evaluation (the node's default)")
    p.add_argument("--trainable", default=FinetuneConfig.trainable)
    p.add_argument("--scale-augment", action="store_true", help="supervised runs: also scale the recordings "
                   "(×0.67–1.5, as pre-training; riav-finetune --scale-augment)")
    p.add_argument("--seed", type=int, default=FinetuneConfig.seed, help="training seed (sample order, "
                   "augmentation): repeat a setting with another seed to see the run-to-run spread")
    p.add_argument("--val-fraction", type=float, default=0.25)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out-dir", default="runs/finetune_effect")
    p.add_argument("--tag", default="", help="suffix of the run folders (compare settings side by side)")
    p.add_argument("--resume", action="store_true", help="continue the run folders of an interrupted run "
                   "(same arguments; finished modes are only scored)")
    p.add_argument("--no-baselines", action="store_true", help="score only the fine-tuned weights")
    p.add_argument("--no-sweep", action="store_true", help="leave out the plane sweep (the slowest method to "
                   "score; the packaged weights are still scored)")
    return p.parse_args(argv)


#: A hand-held consumer camera: noticeable noise, some blur, auto-exposure drift, a cheap lens, JPEG frames.
CAMERA = realism.RealismConfig(read_noise_std=0.01, shot_noise=0.02, motion_blur_shutter=0.3, exposure_std=0.08,
                               white_balance_std=0.03, vignetting=0.25, jpeg_quality=85)


def render(seed: int, frames: int, height: int, width: int, image_noise: float,
           camera: realism.RealismConfig) -> PosedSequence:
    seq = realism.render_realistic(seed, frames, height, width, 30.0, camera,
                                   noise=synthetic.NoiseConfig(image_std=image_noise))
    images = (seq.images.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return PosedSequence(images, seq.K.double().numpy(), seq.cam_to_world.double().numpy(),
                         depth=seq.depths[:, 0].numpy(), name=f"seed{seed}")


def eval_samples(sequences: list[PosedSequence], rows: list[tuple[int, ...]]) -> list[bm.EvalSample]:
    out = []
    for s, *frames in rows:
        seq = sequences[s]
        images = torch.from_numpy(seq.images[frames]).permute(0, 3, 1, 2).float() / 255.0
        out.append(bm.EvalSample(seq.name, frames[0], tuple(frames[1:]), images[None],
                                 torch.from_numpy(seq.K).float().expand(len(frames), 3, 3)[None].clone(),
                                 torch.from_numpy(seq.cam_to_world[frames]).float()[None],
                                 torch.from_numpy(seq.depth[frames[0]]).float()[None, None]))
    return out


def score(method, samples: list[bm.EvalSample]) -> dict:
    return bm.evaluate_method(method, samples, MetricsConfig())[1]


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.size.split("x"))
    started = time.monotonic()
    camera = CAMERA if args.realism else realism.RealismConfig()
    sequences = [render(FINETUNE_FIRST_SEED + k, args.frames, height, width, args.image_noise, camera)
                 for k in range(args.sequences)]
    print(f"rendered {args.sequences} x {args.frames} frames at {width}x{height} in "
          f"{time.monotonic() - started:.0f} s", flush=True)
    milestones = tuple(float(m) for m in args.lr_milestones.split(",") if m)
    base = FinetuneConfig(height=height, width=width, val_fraction=args.val_fraction, lr=args.lr,
                          lr_milestones=milestones, output_choice=args.keep, average_start=args.average_start,
                          iters=args.train_iters, val_iters=args.train_iters, trainable=args.trainable,
                          steps=args.steps or UNBOUNDED_STEPS, max_minutes=args.minutes if not args.steps else 0.0,
                          scale_augment=args.scale_augment, seed=args.seed, num_threads=args.threads,
                          log_every=10)
    train_rows, val_rows = build_samples(sequences, base)
    splits = {"held-out tail": eval_samples(sequences, val_rows),
              "training part": eval_samples(sequences, train_rows)}
    print(f"{len(train_rows)} training / {len(val_rows)} held-out predictions", flush=True)
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    start_model = load_model()
    depth_range = start_model.config.trained_depth_range
    methods = {}
    if not (args.no_baselines or args.no_sweep):
        methods["plane sweep"] = bm.plane_sweep_method(depth_range, 64)
    if not args.no_baselines:
        methods["packaged weights"] = bm.model_method(start_model, args.eval_iters)
    runs = {}
    for mode in [m for m in args.modes.split(",") if m]:
        run_dir = out_dir / f"{mode}{args.tag}"
        config = dataclasses.replace(base, out_dir=str(run_dir), output=str(run_dir / "best.pt"), supervision=mode,
                                     resume=args.resume)
        # Self-supervised fine-tuning must not see depth: hand it the sequences without.
        given = sequences if mode == "supervised" else [
            PosedSequence(s.images, s.K, s.cam_to_world, name=s.name) for s in sequences]
        tick = time.monotonic()
        result = prepare(given, config, overwrite=True)
        result.trainer.run()
        runs[mode] = {"steps": result.trainer.step, "train_s": time.monotonic() - tick, "best": result.best,
                      "validations": result.trainer.validations}
        print(f"{mode}: {result.trainer.step} steps in {time.monotonic() - tick:.0f} s, best {result.best}",
              flush=True)
        methods[f"{mode} fine-tuned{args.tag}"] = bm.model_method(load_model(run_dir / "best.pt"), args.eval_iters)
        if args.average_start is not None:
            methods[f"{mode} weight average{args.tag}"] = bm.model_method(
                load_model(run_dir / "model_averaged.pt"), args.eval_iters)
    table = {split: {name: score(method, samples) for name, method in methods.items()}
             for split, samples in splits.items()}
    stamp = measurement_stamp(args.threads)
    report = {"stamp": stamp, "args": vars(args), "runs": runs, "table": table, "torch": torch.__version__,
              "train_predictions": len(train_rows), "held_out_predictions": len(val_rows),
              "total_s": time.monotonic() - started}
    (out_dir / f"report{args.tag}.json").write_text(json.dumps(report, indent=2, default=float))
    print(stamp)
    for split, rows in table.items():
        print(f"\n{split} ({len(splits[split])} predictions, {args.eval_iters} GRU iterations)")
        print("| method | abs-rel | abs (m) | rmse (m) | δ<1.25 |\n|---|---|---|---|---|")
        for name, m in rows.items():
            print(f"| {name} | {m['abs_rel']:.4f} | {m['abs']:.4f} | {m['rmse']:.4f} | {m['a1']:.4f} |")
    for mode, run in runs.items():
        print(f"{mode}: {run['steps']} steps, {run['train_s'] / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
