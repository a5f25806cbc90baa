"""`riav-eval`, with recorded bags: riav_core's evaluation CLI plus `--bag BAG --gt-topic TOPIC`.

    riav-eval --bag run.mcap --gt-topic /camera/depth/ground_truth [--size 320x256] [--iters 12] [--json out.json]

A bag is scored by replaying it through the node's own pipeline (`riav_ros.tools.replay.replay` with its
ground-truth evaluation), so nothing is re-implemented here. The benchmark and folder sources live in
`riav_core.evaluation.cli`, which has no ROS dependency; the replay is imported only when `--bag` is given.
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

__all__ = ["add_bag_source", "evaluate_bag", "main"]


def add_bag_source(parser: argparse.ArgumentParser, sources: Any) -> None:
    sources.add_argument("--bag", type=Path, help="a recorded MCAP or sqlite3 (.db3) bag with ground-truth depth")
    parser.add_argument("--gt-topic", help="ground-truth depth topic of --bag")
    parser.add_argument("--image-topic", help="image topic of --bag (default: riav-replay's)")
    parser.add_argument("--camera-info-topic", help="camera_info topic of --bag (default: riav-replay's)")
    parser.add_argument("--pose-topic", help="pose topic of --bag (default: riav-replay's)")
    parser.add_argument("--pose-frames", nargs=2, metavar=("WORLD", "CAMERA"),
                        help="camera poses of --bag from /tf + /tf_static instead of a pose topic (as riav-replay)")
    parser.add_argument("--bag-output", type=Path,
                        help="keep the replayed depth bag here (default: a temporary file)")


def evaluate_bag(args: argparse.Namespace) -> dict[str, dict[str, Any]] | None:
    """The replay's bag metrics in riav-eval's result layout; None when no --bag was given.

    The latency column is the replay's model time per prediction (comparable with the synthetic rows, which
    time the model call alone); the replay's full per-prediction latency is in the JSON.
    """
    if args.bag is None:
        return None
    if not args.gt_topic:
        raise SystemExit("riav-eval: --bag needs --gt-topic (the ground-truth depth topic)")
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
    values: dict[str, Any] = {"gru_iters": args.iters, "inference_width": width, "inference_height": height,
                              "device": str(core_cli.resolve_device(args.device))}
    checkpoint = args.checkpoint or core_cli.default_checkpoint()
    if checkpoint is not None:
        values["checkpoint"] = str(checkpoint)
    named = {"image": args.image_topic, "camera_info": args.camera_info_topic, "pose": args.pose_topic}
    topics = dataclasses.replace(replay_module.ReplayTopics(), gt_depth=args.gt_topic,
                                 pose_frames=tuple(args.pose_frames) if args.pose_frames else None,
                                 **{k: v for k, v in named.items() if v})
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
