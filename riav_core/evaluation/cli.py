"""`riav-eval`: score the learned model and the plane-sweep baseline on the same frames, print one table.

    riav-eval [--checkpoint PATH] [--benchmark synthetic | --data FOLDER | --bag BAG --gt-topic TOPIC]
              [--iters 12] [--size 320x256] [--max-predictions N] [--methods model,plane_sweep] [--json out.json]

stdout gets only the markdown table (method x metrics, median seconds per prediction, number of scored
predictions, relative abs-rel gain over the plane sweep); progress goes to stderr. `--bag` delegates to the
ROS layer's bag replay (`riav_ros.replay.replay` with its ground-truth evaluation), imported only then.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from riav_core.checkpoint import DEFAULT_WEIGHTS, load_model
from riav_core.evaluation.benchmark import (
    DEFAULT_CACHE_DIR, BenchmarkConfig, EvalSet, build_benchmark, evaluate_method, metrics_by_baseline,
    model_method, plane_sweep_method, relative_improvement, renderer_fingerprint, selection_fingerprint,
)
from riav_core.evaluation.metrics import METRIC_NAMES

METHODS = ("model", "plane_sweep")
FALLBACK_WEIGHTS = Path(__file__).resolve().parents[2] / "runs" / "default_weights" / "model.pt"
HEADERS = {"abs_rel": "abs-rel", "abs": "abs", "sq_rel": "sq-rel", "rmse": "rmse", "rmse_log": "rmse-log",
           "a1": "δ<1.25", "a2": "δ<1.25²", "a3": "δ<1.25³"}


def default_checkpoint() -> Path | None:
    """The packaged default weights, else the training run's output while they are being trained."""
    for path in (DEFAULT_WEIGHTS, FALLBACK_WEIGHTS):
        if path.exists():
            return path
    return None


def parse_size(text: str) -> tuple[int, int]:
    """'320x256' (width x height) -> (width, height)."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, e.g. 320x256, got {text!r}") from None
    if width < 8 or height < 8:
        raise argparse.ArgumentTypeError(f"size too small: {text}")
    return width, height


def parse_methods(text: str) -> list[str]:
    methods = [m.strip() for m in text.split(",") if m.strip()]
    unknown = sorted(set(methods) - set(METHODS))
    if unknown or not methods:
        raise argparse.ArgumentTypeError(f"methods must be a comma list of {', '.join(METHODS)}, got {text!r}")
    return methods


def parse_pose_noise(text: str) -> tuple[float, float]:
    """'DEG,METRES' -> (rotation std in degrees, translation std per axis in metres)."""
    try:
        rotation, translation = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"pose noise must be DEG,METRES, e.g. 1.0,0.02, got {text!r}") from None
    return rotation, translation


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="riav-eval", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, help="model weights (default: packaged weights, else "
                                                   "runs/default_weights/model.pt)")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--benchmark", choices=["synthetic"], default="synthetic",
                        help="the held-out synthetic benchmark (default)")
    source.add_argument("--data", type=Path, help="a DeepVideoMVS-layout scene folder, or a folder of them")
    source.add_argument("--bag", type=Path, help="an MCAP or sqlite3 (.db3) bag with ground-truth depth (needs "
                        "riav_ros.replay)")
    p.add_argument("--gt-topic", help="ground-truth depth topic of --bag")
    p.add_argument("--image-topic", help="image topic of --bag (default: riav-replay's)")
    p.add_argument("--camera-info-topic", help="camera_info topic of --bag (default: riav-replay's)")
    p.add_argument("--pose-topic", help="pose topic of --bag (default: riav-replay's)")
    p.add_argument("--pose-frames", nargs=2, metavar=("WORLD", "CAMERA"),
                   help="camera poses of --bag from /tf + /tf_static instead of a pose topic (as riav-replay)")
    p.add_argument("--bag-output", type=Path, help="keep the replayed depth bag here (default: a temporary file)")
    p.add_argument("--iters", type=int, default=12, help="GRU iterations per depth pass (default 12)")
    p.add_argument("--size", type=parse_size, default=(320, 256), help="WIDTHxHEIGHT (default 320x256)")
    p.add_argument("--max-predictions", type=int, help="cap, taken round-robin over sequences/scenes")
    p.add_argument("--methods", type=parse_methods, default=list(METHODS),
                   help="comma list (default model,plane_sweep)")
    p.add_argument("--json", type=Path, help="write config, overall numbers, latency and per-prediction rows")
    p.add_argument("--sequences", type=int, default=BenchmarkConfig.num_sequences, help="synthetic sequences")
    p.add_argument("--frames", type=int, default=BenchmarkConfig.num_frames, help="frames per synthetic sequence")
    p.add_argument("--pose-noise", type=parse_pose_noise, default=(0.0, 0.0), metavar="DEG,METRES",
                   help="noise on the given synthetic poses (default 0,0)")
    p.add_argument("--planes", type=int, help="plane-sweep planes (default: the model's coarse bins, else 64)")
    p.add_argument("--plane-range", type=float, nargs=2, metavar=("MIN", "MAX"),
                   help="depth range of both methods' planes, metres (default: the checkpoint's trained range, "
                        "else 0.25 20); ground truth is scored over 0.25-20 m either way")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch default)")
    p.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR, help="where rendered benchmarks are kept")
    p.add_argument("--no-cache", action="store_true", help="render the benchmark without reading/writing a cache")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return p


def _log(args: argparse.Namespace, message: str) -> None:
    if not args.quiet:
        print(message, file=sys.stderr, flush=True)


def _eval_set(args: argparse.Namespace) -> tuple[EvalSet, dict[str, Any]]:
    width, height = args.size
    if args.data is not None:
        from riav_core.evaluation.datasets_eval import DatasetEvalConfig, SceneBenchmark

        config = DatasetEvalConfig(height=height, width=width, max_predictions=args.max_predictions)
        return SceneBenchmark(args.data, config), {"data": str(args.data), **dataclasses.asdict(config)}
    config = BenchmarkConfig(num_sequences=args.sequences, num_frames=args.frames, height=height, width=width,
                             pose_rotation_deg=args.pose_noise[0], pose_translation_m=args.pose_noise[1],
                             iters=args.iters, max_predictions=args.max_predictions)
    start = time.perf_counter()
    benchmark = build_benchmark(config, None if args.no_cache else args.cache_dir)
    _log(args, f"riav-eval: synthetic benchmark, seeds {config.seeds[0]}..{config.seeds[-1]}, "
               f"{len(benchmark)} predictions at {width}x{height} ({time.perf_counter() - start:.1f} s to prepare)")
    return benchmark, {"benchmark": "synthetic", **dataclasses.asdict(config), "renderer": renderer_fingerprint(),
                       "selection": selection_fingerprint()}


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _load(args: argparse.Namespace, device: torch.device) -> tuple[torch.nn.Module, Path]:
    path = args.checkpoint or default_checkpoint()
    if path is None:
        raise SystemExit("riav-eval: no model weights found (packaged or runs/default_weights/model.pt); "
                         "pass --checkpoint PATH or use --methods plane_sweep")
    _log(args, f"riav-eval: model {path}")
    return load_model(path, device=device), path


def _plane_range(args: argparse.Namespace, model: torch.nn.Module | None) -> tuple[float, float]:
    """Both methods sweep the same planes: --plane-range, else the checkpoint's trained range (read from the
    checkpoint even when only the plane sweep runs, so its rows stay comparable), else the ScanNet 0.25-20 m."""
    if args.plane_range is not None:
        lo, hi = args.plane_range
        if not 0 < lo < hi:
            raise SystemExit(f"riav-eval: --plane-range needs 0 < MIN < MAX, got {lo} {hi}")
        return float(lo), float(hi)
    if model is None:
        path = args.checkpoint or default_checkpoint()
        model = load_model(path) if path is not None else None
    if model is None:
        return 0.25, 20.0
    return float(model.config.min_depth), float(model.config.max_depth)


def evaluate(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """Per method: overall metrics, latency stats and per-prediction rows, on the chosen evaluation set."""
    device = _device(args.device)
    model, checkpoint = _load(args, device) if "model" in args.methods else (None, None)
    eval_set, setup = _eval_set(args)
    setup = dict(setup, checkpoint=None if checkpoint is None else str(checkpoint), device=str(device))
    plane_range = _plane_range(args, model)
    setup["plane_range"] = list(plane_range)
    planes = args.planes or (model.config.num_bins if model is not None else 64)
    _log(args, f"riav-eval: planes {plane_range[0]:g}-{plane_range[1]:g} m; ground truth scored over "
               f"{eval_set.metrics_config.min_depth:g}-{eval_set.metrics_config.max_depth:g} m")
    methods = {
        "model": lambda: model_method(model, args.iters, plane_range),
        "plane_sweep": lambda: plane_sweep_method(plane_range, planes, device=device),
    }
    results: dict[str, dict[str, Any]] = {}
    for name in args.methods:
        start = time.perf_counter()
        step = max(1, len(eval_set) // 10)

        def progress(done: int, total: int, name: str = name) -> None:
            if done % step == 0 or done == total:
                _log(args, f"  {name}: {done}/{total} ({time.perf_counter() - start:.0f} s)")

        rows, overall, latency = evaluate_method(methods[name](), eval_set, progress=progress)
        results[name] = {"overall": overall, "latency": latency, "by_baseline": metrics_by_baseline(rows),
                         "rows": rows, "setup": setup, "wall_s": time.perf_counter() - start}
    return results


def evaluate_bag(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """Delegate to riav_ros.replay (the node's own pipeline and its bag metrics); nothing is re-implemented.

    The latency column is the replay's model time per prediction (comparable with the synthetic rows, which
    time the model call alone); the replay's full per-prediction latency is in the JSON.
    """
    if not args.gt_topic:
        raise SystemExit("riav-eval: --bag needs --gt-topic (the ground-truth depth topic)")
    try:
        replay_module = importlib.import_module("riav_ros.replay")
    except ImportError as exc:
        raise SystemExit(f"riav-eval: --bag needs riav_ros.replay (the ROS layer's bag replay), which cannot be "
                         f"imported here: {exc}") from None
    width, height = args.size
    values: dict[str, Any] = {"gru_iters": args.iters, "inference_width": width, "inference_height": height,
                              "device": str(_device(args.device))}
    checkpoint = args.checkpoint or default_checkpoint()
    if checkpoint is not None:
        values["checkpoint"] = str(checkpoint)
    named = {"image": args.image_topic, "camera_info": args.camera_info_topic, "pose": args.pose_topic}
    topics = dataclasses.replace(replay_module.ReplayTopics(), gt_depth=args.gt_topic,
                                 pose_frames=tuple(args.pose_frames) if args.pose_frames else None,
                                 **{k: v for k, v in named.items() if v})
    if args.max_predictions is not None:
        _log(args, "riav-eval: --max-predictions does not apply to --bag (riav-replay --max-frames does)")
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


def _cell(value: Any, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def format_table(results: dict[str, dict[str, Any]]) -> str:
    """One markdown table: method x metrics, median s/prediction, scored predictions, abs-rel gain."""
    baseline = results.get("plane_sweep", {}).get("overall", {}).get("abs_rel")
    header = ["method", *(HEADERS[m] for m in METRIC_NAMES), "latency (median s)", "predictions",
              "abs-rel gain vs plane sweep"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, result in results.items():
        overall = result["overall"]
        gain = "—"
        if name != "plane_sweep" and baseline is not None:
            gain = f"{100.0 * relative_improvement(overall['abs_rel'], baseline):+.1f} %"
        cells = [name, *(_cell(overall.get(m)) for m in METRIC_NAMES),
                 _cell(result["latency"].get("median_s"), 3), _cell(overall.get("predictions")), gain]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_baseline_table(results: dict[str, dict[str, Any]]) -> str:
    """Abs-rel and δ<1.25 of each method per baseline band (empty when no result has bands, e.g. a bag)."""
    banded = {name: r["by_baseline"] for name, r in results.items() if r.get("by_baseline")}
    if not banded:
        return ""
    lines = ["| method | largest baseline | predictions | abs-rel | δ<1.25 |", "|---|---|---|---|---|"]
    for name, bands in banded.items():
        lines += [f"| {name} | {b['band']} | {b['predictions']} | {_cell(b['abs_rel'])} | {_cell(b['a1'])} |"
                  for b in bands]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    results = evaluate_bag(args) if args.bag is not None else evaluate(args)
    print(format_table(results), flush=True)
    by_baseline = format_baseline_table(results)
    if by_baseline:
        print("\n" + by_baseline, flush=True)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1, default=str))
        _log(args, f"riav-eval: wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
