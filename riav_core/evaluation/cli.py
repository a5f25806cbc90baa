"""`riav-eval`: score the learned model and the plane-sweep baseline on the same frames, print one table.

    riav-eval [--checkpoint PATH] [--benchmark synthetic | --data FOLDER [--frame-range START:END]]
              [--gru-iters 12] [--size 320x256] [--max-predictions N] [--methods model,plane_sweep]
              [--json out.json]

stdout gets only the markdown table (method x metrics, median seconds per prediction, number of scored
predictions, relative abs-rel gain over the plane sweep); progress goes to stderr. The installed `riav-eval`
is `riav_ros.tools.eval_cli`, which adds `--bag` (a recorded bag through the node's replay) on top of this module.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Callable

import torch

from riav_core.cli_alias import add_hidden_alias
from riav_core.model.checkpoint import DEFAULT_WEIGHTS, load_model
from riav_core.data.rgbd_folder import FrameRange, parse_frame_range, read_registration
from riav_core.pose_alignment import PoseAlignmentConfig
from riav_core.evaluation.benchmark import (DEFAULT_CACHE_DIR, BenchmarkConfig, EvalSet, build_benchmark,
                                            evaluate_method, metrics_by_baseline, model_method, plane_sweep_method,
                                            pose_corrected,
                                            relative_improvement, renderer_fingerprint, selection_fingerprint)
from riav_core.evaluation.metrics import METRIC_NAMES

METHODS = ("model", "plane_sweep")
HEADERS = {"abs_rel": "abs-rel", "abs": "abs", "sq_rel": "sq-rel", "rmse": "rmse", "rmse_log": "rmse-log",
           "a1": "δ<1.25", "a2": "δ<1.25²", "a3": "δ<1.25³"}


def default_checkpoint() -> Path | None:
    """The packaged default weights, or None if the installation has none."""
    return DEFAULT_WEIGHTS if DEFAULT_WEIGHTS.exists() else None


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


def _frame_range(text: str) -> FrameRange | None:
    try:
        return parse_frame_range(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def parse_pose_noise(text: str) -> tuple[float, float]:
    """'DEG,METRES' -> (rotation std in degrees, translation std per axis in metres)."""
    try:
        rotation, translation = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"pose noise must be DEG,METRES, e.g. 1.0,0.02, got {text!r}") from None
    return rotation, translation


#: Adds further mutually exclusive evaluation sources (the ROS layer's --bag) to the parser and its group.
SourceHook = Callable[[argparse.ArgumentParser, Any], None]


def build_parser(add_sources: SourceHook | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="riav-eval", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, help="model weights (default: the packaged weights)")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--benchmark", choices=["synthetic"], default="synthetic",
                        help="the held-out synthetic benchmark (default)")
    source.add_argument("--data", type=Path, help="a scene folder (DeepVideoMVS export with poses.txt, or "
                        "frame-NNNNNN.{color.jpg,depth.png,pose.txt} + camera-intrinsics.txt), or a folder of them")
    if add_sources is not None:
        add_sources(p, source)
    gru_iters = p.add_argument("--gru-iters", type=int, default=BenchmarkConfig.iters, metavar="N",
                               help=f"GRU iterations per depth pass, the node's gru_iters (default "
                               f"{BenchmarkConfig.iters})")
    add_hidden_alias(p, "--iters", gru_iters)
    p.add_argument("--size", type=parse_size, default=(320, 256), help="WIDTHxHEIGHT (default 320x256)")
    p.add_argument("--max-predictions", type=int, help="cap, taken round-robin over sequences/scenes")
    p.add_argument("--methods", type=parse_methods, default=list(METHODS),
                   help="comma list (default model,plane_sweep)")
    p.add_argument("--json", type=Path, help="write config, overall numbers, latency and per-prediction rows")
    p.add_argument("--sequences", type=int, default=BenchmarkConfig.num_sequences, help="synthetic sequences")
    p.add_argument("--frames", type=int, default=BenchmarkConfig.num_frames, help="frames per synthetic sequence")
    p.add_argument("--frame-range", type=_frame_range, metavar="START:END",
                   help="--data: score only frames START..END-1 (frame numbers; either end may be left out, "
                        "e.g. 800: for the held-out tail of a sequence trained on 0:800)")
    p.add_argument("--registration", type=Path, metavar="JSON",
                   help="--data: depth-to-colour registration (riav-fit-registration's JSON): depth registered "
                        "into the colour camera, colour K and colour-camera poses")
    p.add_argument("--pose-noise", type=parse_pose_noise, default=(0.0, 0.0), metavar="DEG,METRES",
                   help="noise on the given synthetic poses (default 0,0)")
    p.add_argument("--pose-alignment", action="store_true",
                   help="model: align each given pose photometrically to the first depth pass before the pose "
                        "net (riav_core.pose_alignment; a guard against SLAM-level pose error)")
    p.add_argument("--pose-correction", action="store_true",
                   help="every method: re-estimate each measurement frame's rotation and baseline direction from "
                        "SIFT matches first (riav_core.pose_correction; the node's pose_correction)")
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


def log_progress(args: argparse.Namespace, message: str) -> None:
    if not args.quiet:
        print(message, file=sys.stderr, flush=True)


def _eval_set(args: argparse.Namespace) -> tuple[EvalSet, dict[str, Any]]:
    width, height = args.size
    if args.data is not None:
        from riav_core.evaluation.datasets_eval import DatasetEvalConfig, SceneBenchmark

        config = DatasetEvalConfig(height=height, width=width, max_predictions=args.max_predictions,
                                   frames=args.frame_range)
        try:
            registration = None if args.registration is None else read_registration(args.registration)
            scenes = SceneBenchmark(args.data, config, registration=registration)
        except (OSError, ValueError) as err:  # missing folder or file, unreadable or non-rigid pose, empty range
            raise SystemExit(f"riav-eval: --data {args.data}: {err}") from None
        log_progress(args, f"riav-eval: {len(scenes)} predictions from {args.data}"
                           + "".join(f"; {name}: {n} repeated frames skipped"
                                     for name, n in scenes.skipped_repeats.items() if n))
        setup = {"data": str(args.data), **dataclasses.asdict(config), "frames": None if config.frames is None
                 else str(config.frames), "skipped_repeats": scenes.skipped_repeats,
                 "registration": None if args.registration is None else str(args.registration)}
        return scenes, setup
    if args.frame_range is not None:
        raise SystemExit("riav-eval: --frame-range applies to --data only")
    if args.registration is not None:
        raise SystemExit("riav-eval: --registration applies to --data only")
    config = BenchmarkConfig(num_sequences=args.sequences, num_frames=args.frames, height=height, width=width,
                             pose_rotation_deg=args.pose_noise[0], pose_translation_m=args.pose_noise[1],
                             iters=args.gru_iters, max_predictions=args.max_predictions)
    start = time.perf_counter()
    benchmark = build_benchmark(config, None if args.no_cache else args.cache_dir)
    log_progress(args, f"riav-eval: synthetic benchmark, seeds {config.seeds[0]}..{config.seeds[-1]}, "
               f"{len(benchmark)} predictions at {width}x{height} ({time.perf_counter() - start:.1f} s to prepare)")
    return benchmark, {"benchmark": "synthetic", **dataclasses.asdict(config), "renderer": renderer_fingerprint(),
                       "selection": selection_fingerprint()}


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _load(args: argparse.Namespace, device: torch.device) -> tuple[torch.nn.Module, Path]:
    path = args.checkpoint or default_checkpoint()
    if path is None:
        raise SystemExit("riav-eval: no packaged model weights found; pass --checkpoint PATH or use "
                         "--methods plane_sweep")
    log_progress(args, f"riav-eval: model {path}")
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
    return model.config.trained_depth_range


def evaluate(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """Per method: overall metrics, latency stats and per-prediction rows, on the chosen evaluation set."""
    device = resolve_device(args.device)
    model, checkpoint = _load(args, device) if "model" in args.methods else (None, None)
    eval_set, setup = _eval_set(args)
    setup = dict(setup, checkpoint=None if checkpoint is None else str(checkpoint), device=str(device))
    plane_range = _plane_range(args, model)
    setup["plane_range"] = list(plane_range)
    setup["pose_alignment"] = bool(args.pose_alignment)
    setup["pose_correction"] = bool(args.pose_correction)
    planes = args.planes or (model.config.num_bins if model is not None else 64)
    log_progress(args, f"riav-eval: planes {plane_range[0]:g}-{plane_range[1]:g} m; ground truth scored over "
               f"{eval_set.metrics_config.min_depth:g}-{eval_set.metrics_config.max_depth:g} m")
    methods = {
        "model": lambda: model_method(model, args.gru_iters, plane_range,
                                      pose_alignment=PoseAlignmentConfig() if args.pose_alignment else None),
        "plane_sweep": lambda: plane_sweep_method(plane_range, planes, device=device),
    }
    results: dict[str, dict[str, Any]] = {}
    for name in args.methods:
        start = time.perf_counter()
        step = max(1, len(eval_set) // 10)

        def progress(done: int, total: int, name: str = name) -> None:
            if done % step == 0 or done == total:
                log_progress(args, f"  {name}: {done}/{total} ({time.perf_counter() - start:.0f} s)")

        method = pose_corrected(methods[name]()) if args.pose_correction else methods[name]()
        rows, overall, latency = evaluate_method(method, eval_set, progress=progress)
        results[name] = {"overall": overall, "latency": latency, "by_baseline": metrics_by_baseline(rows),
                         "rows": rows, "setup": setup, "wall_s": time.perf_counter() - start}
    return results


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


#: Evaluates another source when its argument was given; returns None to fall through to `evaluate`.
SourceEvaluator = Callable[[argparse.Namespace], "dict[str, dict[str, Any]] | None"]


def main(argv: list[str] | None = None, *, add_sources: SourceHook | None = None,
         evaluate_source: SourceEvaluator | None = None) -> int:
    args = build_parser(add_sources).parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    results = evaluate_source(args) if evaluate_source is not None else None
    if results is None:
        results = evaluate(args)
    report(args, results)
    return 0


def report(args: argparse.Namespace, results: dict[str, dict[str, Any]]) -> None:
    """The table on stdout, the per-baseline table below it, and the JSON file if asked for."""
    print(format_table(results), flush=True)
    by_baseline = format_baseline_table(results)
    if by_baseline:
        print("\n" + by_baseline, flush=True)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1, default=str))
        log_progress(args, f"riav-eval: wrote {args.json}")


if __name__ == "__main__":
    sys.exit(main())
