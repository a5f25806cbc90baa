"""int8 on the CPU, side by side in one run: torch fp32, onnxruntime fp32 and onnxruntime int8 (the statically
quantised graph of riav_core.export.quantize) -> median latency, and abs-rel of each on the same predictions.

    python benchmarks/bench_int8.py                                   # full, T=12, 320x256
    python benchmarks/bench_int8.py --variants full,base --sizes 320x256,640x480
    python benchmarks/bench_int8.py --real data/real/redkitchen       # + abs-rel on held-out real frames
    python benchmarks/bench_int8.py --profile                         # + onnxruntime per-operator time

Latency: the three runs of one repeat go back to back on the same inputs (a synthetic benchmark prediction),
repeats interleaved, median reported; timing starts only once the 1-minute load average is below --max-load
(the machine may be shared) and the load before and after is printed. Accuracy: abs-rel against ground truth
on --sequences synthetic benchmark sequences (capped at --predictions) and, with --real, on --real-predictions
keyframe predictions of frames --real-frames of that recording (the int8 calibration never sees them: it uses
synthetic training sequences and, with --calibration-folder, frames 0-499). Graph exports and quantisations
(first use, cached under --cache-dir) are timed apart.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from riav_core.model.checkpoint import DEFAULT_WEIGHTS, load_model  # noqa: E402
from riav_core.data.rgbd_folder import parse_frame_range  # noqa: E402
from riav_core.evaluation.benchmark import BenchmarkConfig, build_benchmark, evaluate_method  # noqa: E402
from riav_core.evaluation.datasets_eval import DatasetEvalConfig, SceneBenchmark  # noqa: E402
from riav_core.export.cache import default_cache_dir  # noqa: E402
from riav_core.export.quantize import CalibrationSet  # noqa: E402
from riav_core.export.runtime import OnnxRuntimeModel  # noqa: E402
from riav_core.model.config import DEFAULT_ITERS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stamp import measurement_stamp  # noqa: E402

METHODS = ("torch fp32", "onnxruntime fp32", "onnxruntime int8")


def wait_for_quiet(max_load: float, wait_s: float) -> float:
    """Sleep until the 1-minute load average is below max_load (at most wait_s); returns the load then."""
    deadline = time.monotonic() + wait_s
    while os.getloadavg()[0] >= max_load and time.monotonic() < deadline:
        print(f"load {os.getloadavg()[0]:.2f} >= {max_load}: waiting", file=sys.stderr, flush=True)
        time.sleep(20)
    return os.getloadavg()[0]


def methods(model, runtime: OnnxRuntimeModel, iters: int):
    """name -> callable(images, K, cam_to_world) -> depth [1,1,H,W] on the CPU."""
    def torch_fp32(images, K, cam_to_world):
        with torch.inference_mode():
            return model(images, K, cam_to_world, iters=iters)["depth"]

    def onnx(precision):
        return lambda images, K, cam_to_world: runtime(images, K, cam_to_world, iters=iters,
                                                       precision=precision)["depth"]

    return dict(zip(METHODS, (torch_fp32, onnx("fp32"), onnx("int8"))))


def prepare(runtime: OnnxRuntimeModel, sample, iters: int) -> dict[str, float]:
    """Export and quantise the graphs of `sample`'s shape now (seconds each), so no timed call does."""
    seconds = {}
    for precision in ("fp32", "int8"):
        started = time.perf_counter()
        runtime(sample.images, sample.intrinsics, sample.cam_to_world, iters=iters, precision=precision)
        seconds[precision] = time.perf_counter() - started
    return seconds


def time_methods(runs, sample, repeats: int) -> dict[str, float]:
    """Median seconds per method, repeats interleaved over the methods (one warm-up call each first)."""
    seconds = collections.defaultdict(list)
    for repeat in range(repeats + 1):
        for name, run in runs.items():
            started = time.perf_counter()
            run(sample.images, sample.intrinsics, sample.cam_to_world)
            if repeat:
                seconds[name].append(time.perf_counter() - started)
    return {name: statistics.median(values) for name, values in seconds.items()}


def profile_int8(runtime: OnnxRuntimeModel, sample, iters: int, top: int = 12) -> dict[str, list]:
    """Per-operator-type milliseconds of one call of each onnxruntime graph (onnxruntime's profiler)."""
    import onnxruntime as ort

    from riav_core.export.onnx_file import ExportSpec, weights_sha256
    from riav_core.export.quantize import graph_feeds

    n, _, height, width = sample.images.shape[1:]
    out, weights = {}, weights_sha256(runtime.model)
    for precision in ("fp32", "int8"):
        spec = ExportSpec(iters, width, height, n, runtime.opset, precision,
                          runtime.calibration if precision == "int8" else None)
        entry = runtime.cache.get(runtime.model, spec, weights)
        with tempfile.TemporaryDirectory() as work:
            options = ort.SessionOptions()
            options.intra_op_num_threads = runtime.threads or torch.get_num_threads()
            options.enable_profiling = True
            options.profile_file_prefix = str(Path(work) / "profile")
            profiled = ort.InferenceSession(str(entry.onnx), options, providers=["CPUExecutionProvider"])
            feeds = graph_feeds(sample.images.numpy(), sample.intrinsics.numpy(), sample.cam_to_world.numpy(),
                           runtime.config.trained_depth_range)
            profiled.run(None, feeds)
            events = json.loads(Path(profiled.end_profiling()).read_text())
        by_op = collections.Counter()
        for event in events:
            if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
                by_op[event["args"]["op_name"]] += event["dur"] / 1000.0
        total = sum(by_op.values())
        out[precision] = [(op, round(ms), round(100 * ms / total, 1)) for op, ms in by_op.most_common(top)]
    return out


def abs_rel(runs, evalset) -> dict[str, float]:
    return {name: evaluate_method(run, evalset)[1]["abs_rel"] for name, run in runs.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="full")
    parser.add_argument("--sizes", default="320x256")
    parser.add_argument("--iters", type=int, default=DEFAULT_ITERS)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--sequences", type=int, default=2, help="synthetic benchmark sequences scored")
    parser.add_argument("--predictions", type=int, default=8, help="cap on synthetic predictions scored")
    parser.add_argument("--real", type=Path, help="a real recording folder (riav-eval --data layout)")
    parser.add_argument("--real-frames", default="500:1000", help="its frames scored (START:END)")
    parser.add_argument("--real-predictions", type=int, default=8)
    parser.add_argument("--calibration-folder", default="", help="real keyframes (frames 0-499) join calibration")
    parser.add_argument("--cache-dir", type=Path, default=default_cache_dir())
    parser.add_argument("--max-load", type=float, default=1.0, help="time only below this 1-minute load")
    parser.add_argument("--wait", type=float, default=600.0, help="seconds to wait for that load at most")
    parser.add_argument("--no-accuracy", action="store_true")
    parser.add_argument("--profile", action="store_true", help="onnxruntime per-operator time of both graphs")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    calibration = CalibrationSet(real_folder=args.calibration_folder)
    rows = []
    print(measurement_stamp(args.threads))
    for variant in args.variants.split(","):
        model = load_model(DEFAULT_WEIGHTS) if variant == "full" else _variant(variant)
        runtime = OnnxRuntimeModel(model, providers=["CPUExecutionProvider"], cache_dir=args.cache_dir,
                                   threads=args.threads, calibration=calibration)
        runs = methods(model, runtime, args.iters)
        for size in args.sizes.split(","):
            width, height = (int(v) for v in size.split("x"))
            bench = build_benchmark(BenchmarkConfig(num_sequences=args.sequences, width=width, height=height,
                                                    max_predictions=args.predictions),
                                    cache_dir=Path(tempfile.gettempdir()) / "riav_bench_int8")
            sample = next(iter(bench))
            row = {"variant": variant, "size": size, "iters": args.iters, "prepare_s": prepare(runtime, sample,
                                                                                              args.iters)}
            row["load_before"] = wait_for_quiet(args.max_load, args.wait)
            row["seconds"] = time_methods(runs, sample, args.repeats)
            row["load_after"] = os.getloadavg()[0]
            print(json.dumps(row), file=sys.stderr, flush=True)  # the timing survives a later failure
            if not args.no_accuracy:
                row["abs_rel_synthetic"] = abs_rel(runs, bench)
                row["synthetic_predictions"] = len(bench)
                if args.real is not None:
                    real = SceneBenchmark(args.real, DatasetEvalConfig(
                        height=height, width=width, max_predictions=args.real_predictions,
                        frames=parse_frame_range(args.real_frames)))
                    row["abs_rel_real"] = abs_rel(runs, real)
                    row["real_predictions"] = len(real)
            if args.profile:
                row["profile_ms"] = profile_int8(runtime, sample, args.iters)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    print_table(rows)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


def _variant(name: str):
    """A variant other than the packaged one: its configuration with random weights (speed only)."""
    from riav_core import build_model

    torch.manual_seed(0)
    return build_model(name).eval()


def print_table(rows: list[dict]) -> None:
    print("\n| variant | size | T | torch fp32 s | onnxruntime fp32 s | onnxruntime int8 s | int8 speed-up vs torch "
          "| load before/after |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        s = r["seconds"]
        print(f"| {r['variant']} | {r['size']} | {r['iters']} | {s[METHODS[0]]:.2f} | {s[METHODS[1]]:.2f} | "
              f"{s[METHODS[2]]:.2f} | {s[METHODS[0]] / s[METHODS[2]]:.2f}x | {r['load_before']:.2f}/"
              f"{r['load_after']:.2f} |")
    for key, label in (("abs_rel_synthetic", "synthetic"), ("abs_rel_real", "real held-out")):
        scored = [r for r in rows if key in r]
        if not scored:
            continue
        count = "synthetic_predictions" if key == "abs_rel_synthetic" else "real_predictions"
        print(f"\n| variant | size | {label} predictions | abs-rel torch fp32 | onnxruntime fp32 | onnxruntime int8 "
              "| int8 vs torch fp32 |")
        print("|---|---|---|---|---|---|---|")
        for r in scored:
            a = r[key]
            change = 100 * (a[METHODS[2]] / a[METHODS[0]] - 1)
            print(f"| {r['variant']} | {r['size']} | {r[count]} | {a[METHODS[0]]:.4f} | {a[METHODS[1]]:.4f} | "
                  f"{a[METHODS[2]]:.4f} | {change:+.1f} % |")
    for r in rows:
        if "profile_ms" in r:
            print(f"\nonnxruntime per-operator ms, {r['variant']} {r['size']} T={r['iters']}:")
            for precision, ops in r["profile_ms"].items():
                print(f"  {precision}: " + ", ".join(f"{op} {ms} ({share} %)" for op, ms, share in ops))


if __name__ == "__main__":
    sys.exit(main())
