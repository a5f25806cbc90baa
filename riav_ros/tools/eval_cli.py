"""`riav-eval`, with recorded bags: riav_core's evaluation CLI plus `--bag BAG --gt-depth TOPIC`.

    riav-eval --bag run.mcap --gt-depth /camera/depth/ground_truth [--image T] [--camera-info T]
              [--pose T | --pose-frames WORLD CAMERA] [--size 320x256] [--gru-iters 12] [--json out.json]

A bag is scored by replaying it through the node's own pipeline (`riav_ros.tools.replay.replay` with its
ground-truth evaluation), so nothing is re-implemented here. The benchmark and folder sources live in
`riav_core.evaluation.cli`, which has no ROS dependency; the replay is imported only when `--bag` is given.
The topic flags are riav-replay's own (riav_ros.tools.topic_args).
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from riav_core.evaluation import cli as core_cli
from riav_ros.tools.topic_args import add_topic_arguments, topics_from_args

__all__ = ["add_bag_source", "evaluate_bag", "main"]


def add_bag_source(parser: argparse.ArgumentParser, sources: Any) -> None:
    sources.add_argument("--bag", type=Path, help="a recorded MCAP or sqlite3 (.db3) bag with ground-truth depth")
    add_topic_arguments(parser, gt_depth_use="what --bag is scored against (needed with --bag)",
                        title="input topics of --bag")
    parser.add_argument("--bag-output", type=Path,
                        help="keep the replayed depth bag here (default: a temporary file)")


def evaluate_bag(args: argparse.Namespace) -> dict[str, dict[str, Any]] | None:
    """The replay's bag metrics in riav-eval's result layout; None when no --bag was given.

    The latency column is the replay's model time per prediction (comparable with the synthetic rows, which
    time the model call alone); the replay's full per-prediction latency is in the JSON.
    """
    if args.bag is None:
        return None
    if not args.gt_depth:
        raise SystemExit("riav-eval: --bag needs --gt-depth (the ground-truth depth topic)")
    if args.frame_range is not None:
        raise SystemExit("riav-eval: --frame-range applies to --data only (riav-replay --max-frames limits a bag)")
    if args.registration is not None:
        raise SystemExit("riav-eval: --registration applies to --data only (a bag carries its own camera_info)")
    try:
        replay_module = importlib.import_module("riav_ros.tools.replay")  # only now: it needs the ROS wheels
    except ImportError as exc:
        raise SystemExit(f"riav-eval: --bag needs riav_ros.tools.replay (the ROS layer's bag replay), which cannot be "
                         f"imported here: {exc}") from None
    width, height = args.size
    values: dict[str, Any] = {"gru_iters": args.gru_iters, "inference_width": width, "inference_height": height,
                              "device": str(core_cli.resolve_device(args.device)),
                              "pose_alignment": bool(args.pose_alignment),
                              "pose_correction": bool(args.pose_correction)}
    checkpoint = args.checkpoint or core_cli.default_checkpoint()
    if checkpoint is not None:
        values["checkpoint"] = str(checkpoint)
    topics = topics_from_args(args)
    if args.max_predictions is not None:
        core_cli.log_progress(args, "riav-eval: --max-predictions does not apply to --bag "
                                    "(riav-replay --max-frames does)")
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="riav-eval-") as tmp:
        output = args.bag_output or Path(tmp) / "replay.mcap"
        try:
            params = replay_module.make_params(overrides=values)
            summary = replay_module.replay(args.bag, output, topics=topics, params=params,
                                           progress=None if args.quiet else sys.stderr)
        except (RuntimeError, ValueError, OSError) as err:  # ReplayError, ParamError, BagError, missing files
            raise SystemExit(f"riav-eval: bag replay failed: {err}") from None
    evaluation = summary.evaluation
    if evaluation is None:
        raise SystemExit("riav-eval: the replay scored nothing (no ground-truth evaluation in its summary)")
    scored = evaluation.scored
    overall = dict(evaluation.overall, predictions=scored, skipped=len(evaluation.frames) - scored)
    model_median_ms, model_p95_ms = summary.model_median_p95_ms
    latency = {"median_s": model_median_ms / 1000.0, "p95_s": model_p95_ms / 1000.0,
               "total_s": sum(summary.model_ms) / 1000.0, "count": len(summary.model_ms),
               "pipeline_median_s": summary.latency_median_p95_ms[0] / 1000.0}
    return {"model": {"overall": overall, "latency": latency, "rows": evaluation.to_json()["per_prediction"],
                      "wall_s": time.perf_counter() - start,
                      "setup": {"bag": str(args.bag), "topics": dataclasses.asdict(topics), "params": values}}}


def main(argv: list[str] | None = None) -> int:
    return core_cli.main(argv, add_sources=add_bag_source, evaluate_source=evaluate_bag)


if __name__ == "__main__":
    sys.exit(main())
