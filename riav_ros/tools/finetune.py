"""riav-finetune: fine-tune a checkpoint on recorded bags, supervised with a depth topic, self-supervised without.

    riav-finetune BAG [BAG ...] -o OUT.pt [--checkpoint START] [--gt-depth T] [--image T] [--camera-info T]
                  [--pose T | --pose-frames WORLD CAMERA] [--params-file F] [-p name:=value ...]
                  [--steps N | --minutes M] [--size WxH] [--threads N] [--device D] [--val-fraction F]
                  [--lr LR] [--lr-milestones F,F] [--train-iters N] [--trainable WHICH] [--scale-augment]
                  [--crawler-samples] [--keep auto|best|latest|average]
                  [--work-dir DIR] [--overwrite] [--quiet]

Every bag goes through the live node's own DepthPipeline (sync, undistortion, resizing to --size, DVMVS
keyframe buffer; node parameters from --params-file / -p, as riav-replay), and each keyframe job the node
would predict becomes a training sample: the same reference and measurement frames. With --gt-depth
(32FC1 m or 16UC1 mm, matched to the reference image by stamp) the authors' supervised objective is used,
otherwise the self-supervised photometric one (riav_core.train.self_supervised). The last --val-fraction of
each bag's predictions is held out; OUT.pt never validates worse than the start checkpoint: with --gt-depth
it is the best abs-rel so far, without it the newest weights whose photometric error is no worse than the
start's (--keep). It is what the node (``checkpoint:=OUT.pt``), riav-replay and riav-eval load.

The run's state lives in --work-dir (default OUT.run/): last.pt, model.pt (latest weights), log.csv. Running
the same command again resumes from last.pt; Ctrl-C or SIGTERM stops after the current step (or validation)
and saves first. The work directory is never trusted: last.pt is read as tensors and plain data only, and it
is resumed only when it records the same run (start checkpoint's sha256, bags, topics, training options, the
frames read); otherwise the tool refuses, naming what differs, and --overwrite starts afresh (removing only
the files a run writes there).

Exit status: 0 done, 1 input/topic/model problem, 2 usage or parameter error or a work directory it will not
resume, 130 interrupted.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TextIO

import numpy as np
import torch
import yaml

from riav_core.cli_alias import add_hidden_alias
from riav_core.model.checkpoint import CheckpointError, load_model
from riav_core.keyframes import KeyframeConfig
from riav_core.train.finetune import (OUTPUT_CHOICES, TRAINABLE, UNBOUNDED_STEPS, FinetuneConfig, FinetuneResult,
                                      PosedSequence, RunStateError, plan_resume, prepare, run_identity)
from riav_core.stop_signal import INTERRUPTED_EXIT_CODE, StopRequest
from riav_ros.bag import BagError, open_bag
from riav_ros.tools.evaluate import GT_TOLERANCE_S, GroundTruthIntake, stamp_ns
from riav_ros.pipeline.params import NodeParams, ParamError
from riav_ros.pipeline.depth_pipeline import DepthPipeline, Keyframe
from riav_ros.tools.replay import ReplayError, ReplayTopics, make_params, parse_overrides, resolve_inputs
from riav_ros.tools.topic_args import add_topic_arguments, topics_from_args
from riav_ros.inputs.tf_poses import TransformLookupError

__all__ = ["BagSamples", "read_bag_samples", "finetune_bags", "main"]

log = logging.getLogger(__name__)


class BagSamples:
    """The keyframes and jobs one bag's pipeline produced, as a PosedSequence at the inference size."""

    def __init__(self, size_hw: tuple[int, int], gt_tolerance_s: float) -> None:
        self.size_hw = size_hw
        self.ground_truth = GroundTruthIntake(gt_tolerance_s)  # maps at the inference size, not yet matched
        self.index: dict[int, int] = {}       # reference-image stamp (ns) -> frame index
        self.images: list[np.ndarray] = []
        self.K: list[np.ndarray] = []
        self.poses: list[np.ndarray] = []
        self.stamps: list[float] = []
        self.depth: list[np.ndarray | None] = []
        self.rows: list[tuple[int, ...]] = []

    def _frame(self, keyframe: Keyframe) -> int:
        stamp = stamp_ns(keyframe)
        if stamp not in self.index:
            self.index[stamp] = len(self.images)
            self.images.append(keyframe.rgb_small.copy())
            self.K.append(np.asarray(keyframe.K_small, dtype=np.float64))
            self.poses.append(np.asarray(keyframe.cam_to_world, dtype=np.float64))
            self.stamps.append(float(keyframe.stamp))
            self.depth.append(self.ground_truth.claim(stamp))
        return self.index[stamp]

    def on_job(self, reference: Keyframe, measurements: list[Keyframe]) -> None:
        """DepthPipeline.job_sink: one sample per keyframe the node would predict."""
        self.rows.append(tuple(self._frame(k) for k in (reference, *measurements)))

    def add_ground_truth(self, msg: Any) -> None:
        read = self.ground_truth.read(msg)
        if read is None:
            return
        stamp, depth = read
        height, width = self.size_hw
        rows = np.minimum(((np.arange(height) + 0.5) * depth.shape[0] / height).astype(int), depth.shape[0] - 1)
        cols = np.minimum(((np.arange(width) + 0.5) * depth.shape[1] / width).astype(int), depth.shape[1] - 1)
        small = np.nan_to_num(depth[rows[:, None], cols[None, :]], nan=0.0).astype(np.float32)  # nearest
        match = self.ground_truth.nearest(self.index, stamp)
        if match is not None and self.depth[self.index[match]] is None:
            self.depth[self.index[match]] = small
            return
        self.ground_truth.hold(stamp, small)

    def sequence(self, name: str, with_ground_truth: bool) -> PosedSequence:
        """The recorded frames; without ground truth (or with any reference unmatched) depth is per-frame zeros."""
        if not self.images:
            return PosedSequence(np.zeros((0, *self.size_hw, 3), np.uint8), np.eye(3), np.zeros((0, 4, 4)),
                                 samples=[], name=name)
        depth = None
        if with_ground_truth:
            empty = np.zeros(self.size_hw, np.float32)
            depth = np.stack([d if d is not None else empty for d in self.depth])
        return PosedSequence(np.stack(self.images), np.stack(self.K), np.stack(self.poses), depth=depth,
                             stamps=np.asarray(self.stamps), samples=list(self.rows), name=name)


def read_bag_samples(path: str | Path, topics: ReplayTopics, params: NodeParams, model: Any,
                     gt_tolerance_s: float = GT_TOLERANCE_S, stop: Any = None) -> tuple[PosedSequence, BagSamples]:
    """Run one bag through the node's pipeline (at params' inference size) and keep its keyframe jobs."""
    reader = open_bag(path)
    try:
        topics, params, tf_poses = resolve_inputs(reader, topics, params)
        pipeline = DepthPipeline(params, lambda key, msg: None, model=model, logger=log)
        samples = BagSamples((params.inference_height, params.inference_width), gt_tolerance_s)
        pipeline.job_sink = samples.on_job
        pose_topic = topics.pose if tf_poses is None else None
        wanted = [t for t in (topics.image, topics.camera_info, pose_topic, topics.gt_depth) if t is not None]
        for topic, _, _, msg in reader.messages(topics=wanted):
            if stop is not None and stop.is_set():
                raise KeyboardInterrupt
            if topic == topics.gt_depth:
                samples.add_ground_truth(msg)
            elif topic == topics.camera_info:
                pipeline.on_camera_info(msg)
            elif topic == topics.image:
                if tf_poses is not None:
                    try:
                        pipeline.on_pose(tf_poses.pose_at(msg, pipeline.params.max_pose_gap))
                    except TransformLookupError as err:  # no camera pose at this stamp: a counted drop
                        pipeline.stats.drop(err.reason)
                        continue
                pipeline.on_image(msg)
            else:
                pipeline.on_pose(msg)
    finally:
        reader.close()
    return samples.sequence(Path(path).name, topics.gt_depth is not None), samples


# ------------------------------------------------------------------------------------------ progress

class TrainingProgress:
    """One status line (step, loss, s/step, ETA): redrawn in place on a TTY, a plain line every 10 s otherwise."""

    def __init__(self, stream: TextIO | None, first_step: int, steps: int | None, minutes: float | None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.stream, self.first_step, self.steps, self.minutes = stream, first_step, steps, minutes
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())
        self.period = 0.5 if self.tty else 10.0
        self.clock = clock
        self.started = clock()
        self._last = -math.inf
        self._losses: list[float] = []

    def eta_s(self, step: int) -> float:
        elapsed = self.clock() - self.started
        done = step - self.first_step
        by_time = 60 * self.minutes - elapsed if self.minutes else math.inf
        by_steps = (self.steps - step) * elapsed / done if self.steps and done > 0 else math.inf
        return max(0.0, min(by_time, by_steps))

    def __call__(self, row: dict[str, float]) -> None:
        self._losses = (self._losses + [row["loss"]])[-20:]
        now = self.clock()
        if self.stream is None or now - self._last < self.period:
            return
        self._last = now
        step = int(row["step"])
        eta = self.eta_s(step)
        total = f"/{self.steps}" if self.steps else ""
        text = (f"finetune step {step}{total} | loss {np.mean(self._losses):.4f} (mean of last "
                f"{len(self._losses)}) | {row['seconds']:.1f} s/step | ETA "
                + (f"{eta / 60:.1f} min" if math.isfinite(eta) else "?"))
        self.stream.write(("\r" + text.ljust(100)) if self.tty else text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.stream is not None and self.tty:
            self.stream.write("\n")
            self.stream.flush()


# ------------------------------------------------------------------------------------------ the run

#: The FinetuneConfig fields that are riav-finetune options: each flag's argparse dest is the field's name and
#: its default the field's default. The other fields follow from the node parameters, topics and request.
TRAINING_OPTIONS = ("val_fraction", "lr", "lr_milestones", "iters", "trainable", "seed", "scale_augment",
                    "crawler_samples", "output_choice")


@dataclass(frozen=True)
class FinetuneRequest:
    """What riav-finetune was asked to do: which bags, read how, starting from and written to what.

    ``training`` holds FinetuneConfig fields by name (the TRAINING_OPTIONS given on the command line); a field
    it leaves out keeps FinetuneConfig's default, so no default is restated here.
    """

    bags: tuple[str, ...]
    output: str
    checkpoint: str = ""
    topics: ReplayTopics = ReplayTopics()
    params: NodeParams = NodeParams()
    steps: int | None = None
    minutes: float | None = None
    work_dir: str | None = None
    overwrite: bool = False
    gt_tolerance_s: float = GT_TOLERANCE_S
    training: Mapping[str, Any] = field(default_factory=dict)

    @property
    def run_dir(self) -> Path:
        return Path(self.work_dir) if self.work_dir else Path(self.output).with_suffix(".run")


def _config(request: FinetuneRequest) -> FinetuneConfig:
    """The FinetuneConfig of a request; --overwrite starts afresh, so it never resumes."""
    params = request.params
    keyframe_config = KeyframeConfig(buffer_size=params.keyframe_buffer_size,
                                     keyframe_pose_distance=params.keyframe_pose_distance,
                                     optimal_t_score=params.optimal_t_score, optimal_R_score=params.optimal_R_score,
                                     tracking_lost_timeout_s=params.tracking_lost_timeout or None)
    return FinetuneConfig(
        init_checkpoint=request.checkpoint, output=request.output, out_dir=str(request.run_dir),
        height=params.inference_height, width=params.inference_width, device=params.device,
        steps=request.steps if request.steps else UNBOUNDED_STEPS, max_minutes=request.minutes or 0.0,
        val_iters=params.gru_iters, n_measurement_frames=params.n_measurement_frames,
        keyframe_config=keyframe_config,
        supervision="supervised" if request.topics.gt_depth else "self_supervised", resume=not request.overwrite,
        **request.training)


def _source(request: FinetuneRequest) -> dict[str, Any]:
    """The run's identity entries only the CLI knows (run_identity's `source`): what is read, and how."""
    return {"bags": [str(Path(bag).resolve()) for bag in request.bags],
            "topics": dataclasses.asdict(request.topics), "gt_tolerance_s": request.gt_tolerance_s}


def finetune_bags(request: FinetuneRequest, progress: TextIO | None = None,
                  stop: StopRequest | None = None) -> FinetuneResult:
    """Read the bags through the pipeline, then fine-tune (resuming the work dir's run when it is this run).

    ``stop``: the CLI's installed StopRequest; while training, a signal ends the run after the current step.
    RunStateError: the work directory holds something else (checked before any bag is read, and again with
    the frames read)."""
    run_dir = request.run_dir
    config = _config(request)
    model = load_model(request.checkpoint or None, device=request.params.device)
    plan_resume(run_dir, run_identity(config, source=_source(request)), request.overwrite, config.resume)
    sequences = []
    for bag in request.bags:
        sequence, samples = read_bag_samples(bag, request.topics, request.params, model, request.gt_tolerance_s,
                                             stop.event if stop is not None else None)
        if progress is not None:
            gt = (f", ground truth {samples.ground_truth.messages} messages"
                  f" ({samples.ground_truth.errors} unreadable)" if request.topics.gt_depth else "")
            progress.write(f"riav-finetune: {bag}: {len(sequence.samples)} keyframe predictions, "
                           f"{len(sequence)} keyframes{gt}\n")
        sequences.append(sequence)
    params = request.params
    result = prepare(sequences, config, overwrite=request.overwrite, source=_source(request))
    trainer = result.trainer
    bar = TrainingProgress(progress, trainer.step, request.steps, request.minutes)
    trainer.on_step = bar
    if stop is not None:
        trainer.stop_event = stop.event
    if progress is not None:
        progress.write(f"riav-finetune: {'supervised' if result.supervised else 'self-supervised'}, "
                       f"{result.train_samples} training / {result.val_samples} validation samples at "
                       f"{config.width}x{config.height}, {config.iters} GRU iterations (validation "
                       f"{params.gru_iters}), from step {trainer.step}, state in {run_dir}\n")
    try:
        with stop.deferred() if stop is not None else contextlib.nullcontext():
            trainer.run()
    finally:
        bar.close()
    return result


# ----------------------------------------------------------------------------------------------- CLI

def _size(text: str) -> tuple[int, int]:
    width, sep, height = text.lower().partition("x")
    if not sep or not width.isdigit() or not height.isdigit():
        raise argparse.ArgumentTypeError(f"--size expects WIDTHxHEIGHT, e.g. 160x128, got {text[:40]!r}")
    return int(width), int(height)


def _fractions(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        values = ()
    if not values or not all(0.0 < v < 1.0 for v in values):
        raise argparse.ArgumentTypeError(f"expects comma-separated fractions in (0, 1), e.g. 0.5,0.8, "
                                         f"got {text[:40]!r}")
    return tuple(sorted(values))


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="riav-finetune", description="Fine-tune a RIAV-MVS checkpoint on recorded "
                                 "bags: supervised with a ground-truth depth topic, self-supervised without.")
    ap.add_argument("bags", nargs="+", help="input bags (directories or .mcap files)")
    ap.add_argument("-o", "--output", required=True, help="the fine-tuned checkpoint to write (see --keep)")
    ap.add_argument("--checkpoint", default="", help="start from these weights (default: the packaged weights)")
    add_topic_arguments(ap, gt_depth_use="supervised fine-tuning (without it, self-supervised)")
    ap.add_argument("--params-file", help="node parameters YAML: keyframe rules, camera_from_pose_frame, ...")
    ap.add_argument("-p", dest="overrides", action="append", default=[], metavar="NAME:=VALUE",
                    help="node parameter (after --params-file; repeatable)")
    ap.add_argument("--steps", type=int, help="optimiser steps in all (a resumed run continues to this many)")
    ap.add_argument("--minutes", type=float, help="stop after this much training time (with or without --steps)")
    ap.add_argument("--size", type=_size, help="training size WIDTHxHEIGHT, multiples of 32 (default: the node's "
                    "inference_width x inference_height)")
    ap.add_argument("--threads", type=int, help="torch CPU threads (1 is fastest on a shared machine)")
    ap.add_argument("--device", help="torch device (default: the node's device parameter, cpu)")
    ap.add_argument("--val-fraction", type=float, default=FinetuneConfig.val_fraction,
                    help="held-out tail of each bag's predictions used for validation (default %(default)s)")
    ap.add_argument("--lr", type=float, default=FinetuneConfig.lr, help="learning rate (default %(default)g)")
    ap.add_argument("--lr-milestones", type=_fractions, default=FinetuneConfig.lr_milestones, metavar="F,F",
                    help="fractions of --steps at which the learning rate halves, e.g. 0.5,0.8 (default: constant)")
    train_iters = ap.add_argument("--train-iters", dest="iters", type=int, default=FinetuneConfig.iters, metavar="N",
                                  help="GRU iterations per training step (default %(default)s); validation uses "
                                  "the node's gru_iters (-p gru_iters:=N)")
    add_hidden_alias(ap, "--iters", train_iters)
    ap.add_argument("--trainable", choices=TRAINABLE, default=FinetuneConfig.trainable,
                    help="parameters that learn: all, no_features (F-Net frozen), refinement (GRU and heads); "
                    "default %(default)s")
    ap.add_argument("--scale-augment", action="store_true", help="with --gt-depth: also train on the recordings "
                    "scaled by 0.67-1.5, as pre-training does (default: their own metric scale)")
    ap.add_argument("--crawler-samples", action="store_true", help="also train on the DVMVS training crawler's "
                    "triplets over the keyframes (needs n_measurement_frames 2)")
    ap.add_argument("--keep", dest="output_choice", choices=OUTPUT_CHOICES, default=FinetuneConfig.output_choice,
                    help="what OUTPUT holds: best (lowest validation score), latest (the newest weights that "
                    "validate no worse than the start), average (as latest, but from half-way through the run the "
                    "mean of the weights validated since; needs --steps), auto (best with --gt-depth, else "
                    "latest; default)")
    ap.add_argument("--work-dir", help="run state for resuming (default: OUTPUT with suffix .run)")
    ap.add_argument("--gt-tolerance", type=float, default=GT_TOLERANCE_S,
                    help="largest stamp difference between an image and its ground truth, s (default %(default)s)")
    ap.add_argument("--seed", type=int, default=FinetuneConfig.seed,
                    help="random seed (sample order, augmentation)")
    ap.add_argument("--overwrite", action="store_true", help="replace OUTPUT / a foreign --work-dir")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    args = ap.parse_args(argv)
    if args.steps is None and args.minutes is None:
        ap.error("give --steps N or --minutes M (or both)")
    if (args.steps is not None and args.steps < 1) or (args.minutes is not None and args.minutes <= 0):
        ap.error("--steps must be >= 1 and --minutes > 0")
    if args.lr_milestones and args.steps is None:
        ap.error("--lr-milestones are fractions of the run: give --steps")
    if args.output_choice == "average" and args.steps is None:
        ap.error("--keep average starts half-way through the run: give --steps")
    if not 0 <= args.val_fraction < 1:
        ap.error("--val-fraction must be in [0, 1)")
    if args.threads is not None and args.threads < 1:
        ap.error("--threads must be >= 1")
    if args.lr <= 0 or args.iters < 1:
        ap.error("--lr must be > 0 and --train-iters >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Console-script entry point; see the module docstring for options and exit status."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = _parse_args(argv)
    base: dict[str, Any] = {}
    if args.size is not None:
        base.update(inference_width=args.size[0], inference_height=args.size[1])
    if args.device is not None:
        base["device"] = args.device
    try:
        params = make_params(args.params_file, parse_overrides(args.overrides))
        params = params.with_changes(base, allow_read_only=True)
    except (ParamError, OSError, yaml.YAMLError) as err:
        print(f"riav-finetune: parameter error: {err}", file=sys.stderr)
        return 2
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    request = FinetuneRequest(
        bags=tuple(args.bags), output=args.output, checkpoint=args.checkpoint, topics=topics_from_args(args),
        params=params, steps=args.steps, minutes=args.minutes, work_dir=args.work_dir, overwrite=args.overwrite,
        gt_tolerance_s=args.gt_tolerance, training={name: getattr(args, name) for name in TRAINING_OPTIONS})
    # SIGINT/SIGTERM: while bags are read, KeyboardInterrupt; while training, stop after the current step and
    # save (riav_core.stop_signal, shared with riav-train).
    stop = StopRequest()
    try:
        with stop.installed():
            result = finetune_bags(request, progress=None if args.quiet else sys.stderr, stop=stop)
    except KeyboardInterrupt:
        print(f"riav-finetune: interrupted; state saved in {request.run_dir} (run the command again to resume)"
              if (request.run_dir / "last.pt").exists() else "riav-finetune: interrupted", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE
    except RunStateError as err:
        print(f"riav-finetune: {err}", file=sys.stderr)
        return 2
    except (ReplayError, BagError, ParamError, CheckpointError, ValueError, OSError) as err:
        print(f"riav-finetune: {err}", file=sys.stderr)
        return 1
    trainer = result.trainer
    if trainer.stop_requested:
        print(f"riav-finetune: stopped by {stop.name} at step {trainer.step}; state saved in {request.run_dir}",
              file=sys.stderr)
        return INTERRUPTED_EXIT_CODE
    best = result.best or {}
    print(f"riav-finetune: {trainer.step} steps; output = validation at step {best.get('step')} "
          f"({trainer.output_choice}): photometric "
          f"{best.get('photometric', math.nan):.4f}"
          + (f", abs-rel {best['abs_rel']:.4f}, delta<1.25 {best['a1']:.4f}" if best.get("scored") else "")
          + f"; wrote {request.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
