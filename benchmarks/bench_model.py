"""Model speed and memory: variant × GRU iterations × resolution -> median latency, peak RSS (and GPU memory).

    python benchmarks/bench_model.py                      # the full table (several minutes on 2 cores)
    python benchmarks/bench_model.py --quick              # 320x256 only, 2 repeats
    python benchmarks/bench_model.py --variants full --iters 12 --sizes 320x256 --naive
    python benchmarks/bench_model.py --quick --onnxruntime # + onnxruntime rows on the same inputs

Each configuration runs in its own subprocess so its peak RSS is its own. `--naive` also times, in the same
process and on the same inputs, an emulation of the authors' execution order (the whole depth pass recomputed
for the corrected poses, the full 256-plane softmax, the whole attention matrix) to show what the restructuring
saves; the authors' own timings on this machine type (torch 2.14.1, recorded apart) are printed alongside.
`--onnxruntime` also runs the model's ONNX export under onnxruntime in the same process, on the same inputs,
its repeats interleaved with torch's; its peak RSS is the process's high-water mark over its own calls (reset
before them; it includes the torch model the backend keeps for further exports). The export itself (first use)
is timed apart.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from riav_core import build_model  # noqa: E402
from riav_core.geometry import pose_from_axis_angle  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stamp import measurement_stamp  # noqa: E402

# Authors' implementation, full / base at 320x256 on a 2-core AMD EPYC VM, torch 2.14.1, 2 threads (median of 3).
OFFICIAL_SECONDS = {("full", 8): 8.8, ("full", 12): 10.9, ("full", 24): 15.3,
                    ("base", 8): 2.3, ("base", 12): 2.9, ("base", 24): 4.6}
PAPER_PARAMS = {"F-Net": 2.9545, "C-Net": 4.3212, "Transformer": 0.3438, "Pose net": 13.0120, "GRUs": 6.9501}
BLOCKS = {
    "F-Net": ("depth.feature_extractor", "depth.feature_shrinker", "depth.spf", "depth.feature_fusion"),
    "C-Net": ("depth.cnet",),
    "Transformer": ("depth.f1_att", "depth.f1_aggregator"),
    "Pose net": ("pose_encoder", "pose"),
    "GRUs": ("depth.update_block", "depth.context_zqr_convs", "depth.prob_net"),
}


def inputs(height: int, width: int, device: str):
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, 3, 3, height, width, generator=g)
    fx = 577.87 / 640 * width
    K = torch.tensor([[fx, 0, width / 2], [0, 577.87 / 480 * height, height / 2], [0, 0, 1]]).expand(1, 3, 3, 3)
    c2w = pose_from_axis_angle(torch.randn(1, 3, 3, generator=g) * 0.03, torch.randn(1, 3, 3, generator=g) * 0.1)
    return images.to(device), K.clone().to(device), c2w.to(device)


def naive_forward(model, images, K, c2w, iters):
    """The authors' order: every pass from scratch, full softmax over planes, whole attention matrix."""
    from riav_core.geometry import pyramid_intrinsics, relative_poses, warp_with_depth
    from riav_core.model.pose_net import residual_pose

    depth_net = model.depth
    bins, fine = model.bins((0.25, 20.0), images.device)
    Kq = pyramid_intrinsics(K, 0.25, 0.25)
    T = relative_poses(c2w)

    def one_pass(T_):
        depth_net.attention_query_block = images.shape[-1] * images.shape[-2] // 16  # whole [B,4,HW,HW] at once
        enc = depth_net.encode(images)
        depth_net.attention_query_block = 1024
        result = depth_net.refine(enc, T_, Kq, bins, fine, iters)
        planes = depth_net.prob_net(enc.hidden[0])
        torch.softmax(planes.logits, dim=1)  # the materialised 256-plane softmax the authors compute
        for _ in range(iters - 1):  # the mask head the authors evaluate at every iteration
            depth_net.update_block.upsample_mask(enc.hidden[0])
        return result

    first = one_pass(T)
    if not model.config.use_pose_net:
        return first.depth
    deltas = []
    for j in range(images.shape[1] - 1):
        warped = warp_with_depth(images[:, j + 1], first.depth, T[:, j], K[:, j + 1], K[:, 0])
        deltas.append(residual_pose(model.pose_encoder, model.pose, images[:, 0], warped)[0])
    return one_pass(torch.stack(deltas, 1) @ T).depth


def reset_peak_rss() -> bool:
    """Reset the process's resident high-water mark (Linux); False where that is not possible."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def peak_rss_mb() -> float:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_one(variant: str, iters: int, height: int, width: int, repeats: int, device: str, naive: bool,
            onnxruntime: bool = False, precision: str = "fp32") -> dict:
    torch.manual_seed(0)
    model = build_model(variant, device=device)
    images, K, c2w = inputs(height, width, device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    def timed(fn):
        with torch.no_grad():
            fn()  # warm-up
            sync()
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                fn()
                sync()
                times.append(time.perf_counter() - start)
        return statistics.median(times)

    row = {"variant": variant, "iters": iters, "size": f"{width}x{height}", "precision": precision,
           "seconds": timed(lambda: model(images, K, c2w, iters=iters, precision=precision))}
    row["peak_rss_mb"] = peak_rss_mb()
    if onnxruntime:
        row.update(onnxruntime_rows(model, images, K, c2w, iters, repeats, device, sync))
    if device.startswith("cuda"):
        row["peak_gpu_mb"] = torch.cuda.max_memory_allocated() / 2 ** 20
    if naive:
        row["naive_seconds"] = timed(lambda: naive_forward(model, images, K, c2w, iters))
        row["naive_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return row


def onnxruntime_rows(model, images, K, c2w, iters: int, repeats: int, device: str, sync) -> dict:
    """The ONNX export under onnxruntime beside torch: export time, interleaved medians, its own peak RSS."""
    import tempfile

    from riav_core.export import DEFAULT_PROVIDERS, OnnxRuntimeModel

    providers = os.environ.get("RIAV_BENCH_ORT_PROVIDERS", ",".join(DEFAULT_PROVIDERS)).split(",")
    with tempfile.TemporaryDirectory(prefix="riav_bench_onnx_") as cache, torch.no_grad():
        runtime = OnnxRuntimeModel(model, device=device, providers=providers, cache_dir=cache)
        start = time.perf_counter()
        runtime(images, K, c2w, iters=iters)  # export + onnxruntime InferenceSession + first run
        first_s = time.perf_counter() - start
        calls = {"torch": lambda: model(images, K, c2w, iters=iters),
                 "onnxruntime": lambda: runtime(images, K, c2w, iters=iters)}
        times = {name: [] for name in calls}
        for _ in range(repeats):
            for name, call in calls.items():
                start = time.perf_counter()
                call()
                sync()
                times[name].append(time.perf_counter() - start)
        rss_reset = reset_peak_rss()
        calls["onnxruntime"]()
        ort_rss = peak_rss_mb() if rss_reset else float("nan")
        active = runtime.providers_in_use[0]
    return {"ort_seconds": statistics.median(times["onnxruntime"]),
            "torch_seconds_interleaved": statistics.median(times["torch"]), "ort_peak_rss_mb": ort_rss,
            "ort_first_call_s": first_s, "ort_provider": active.replace("ExecutionProvider", "")}


def parameter_table() -> str:
    counts = {n: p.numel() for n, p in build_model("full").named_parameters()}
    lines = ["| block | ours (M) | paper (M) |", "|---|---|---|"]
    total = 0
    for block, prefixes in BLOCKS.items():
        n = sum(v for k, v in counts.items() if any(k.startswith(p + ".") for p in prefixes))
        total += n
        lines.append(f"| {block} | {n / 1e6:.4f} | {PAPER_PARAMS[block]:.4f} |")
    lines.append(f"| total (full) | {total / 1e6:.4f} | 27.5816 |")
    base = sum(p.numel() for p in build_model("base").parameters())
    lines.append(f"| released base config | {base / 1e6:.4f} | (14.5696 = full − pose net) |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="full,pose,base")
    parser.add_argument("--iters", default="8,12,24")
    parser.add_argument("--sizes", default="320x256,640x480")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--naive", action="store_true", help="also time the authors' execution order")
    parser.add_argument("--quick", action="store_true", help="320x256 only, 2 repeats")
    parser.add_argument("--onnxruntime", action="store_true",
                        help="also run the ONNX export under onnxruntime (providers: $RIAV_BENCH_ORT_PROVIDERS)")
    parser.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "fp16"),
                        help="torch autocast precision (onnxruntime rows are always fp32)")
    parser.add_argument("--json", type=Path, help="also write the rows to this JSON file")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one configuration, print JSON
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.one:
        variant, iters, size = args.one.split(":")
        width, height = map(int, size.split("x"))
        print(json.dumps(run_one(variant, int(iters), height, width, args.repeats, args.device, args.naive,
                                 args.onnxruntime, args.precision)))
        return 0
    if args.quick:
        args.sizes, args.repeats = "320x256", 2
    rows = []
    for size in args.sizes.split(","):
        for variant in args.variants.split(","):
            for iters in map(int, args.iters.split(",")):
                cmd = [sys.executable, __file__, "--one", f"{variant}:{iters}:{size}", "--precision", args.precision,
                       "--repeats", str(args.repeats), "--device", args.device, "--threads", str(args.threads)]
                cmd += ["--naive"] * args.naive + ["--onnxruntime"] * args.onnxruntime
                out = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
                if out.returncode:
                    print(out.stderr, file=sys.stderr)
                    continue
                rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
                print(f"  measured {variant} {iters} it {size}: {rows[-1]['seconds']:.2f} s", file=sys.stderr)
    print(measurement_stamp(args.threads))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    print(f"device {args.device}, {args.threads} threads, torch {torch.__version__}, {args.precision}, "
          f"median of {args.repeats}\n")
    head = "| variant | iters | size | latency (s) | peak RSS (MB) |"
    sep = "|---|---|---|---|---|"
    if args.device.startswith("cuda"):
        head, sep = head + " peak GPU (MB) |", sep + "---|"
    if args.naive:
        head, sep = head + " authors' order (s) | speed-up |", sep + "---|---|"
    head, sep = head + " authors' code, recorded (s) | ratio |", sep + "---|---|"
    print(head)
    print(sep)
    for r in rows:
        line = f"| {r['variant']} | {r['iters']} | {r['size']} | {r['seconds']:.2f} | {r['peak_rss_mb']:.0f} |"
        if args.device.startswith("cuda"):
            line += f" {r['peak_gpu_mb']:.0f} |"
        if args.naive:
            line += f" {r['naive_seconds']:.2f} | {r['naive_seconds'] / r['seconds']:.2f}× |"
        official = OFFICIAL_SECONDS.get((r["variant"], r["iters"])) if r["size"] == "320x256" else None
        line += f" {official:.1f} | {official / r['seconds']:.2f}× |" if official else " – | – |"
        print(line)
    if args.onnxruntime:
        print("\nonnxruntime beside torch (same process, same inputs, repeats interleaved):\n")
        print("| variant | iters | size | torch (s) | onnxruntime (s) | provider | torch/onnxruntime | "
              "ort peak RSS (MB) | export + first call (s) |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['variant']} | {r['iters']} | {r['size']} | {r['torch_seconds_interleaved']:.2f} | "
                  f"{r['ort_seconds']:.2f} | {r['ort_provider']} | "
                  f"{r['torch_seconds_interleaved'] / r['ort_seconds']:.2f}x | {r['ort_peak_rss_mb']:.0f} | "
                  f"{r['ort_first_call_s']:.1f} |")
    print("\nParameters per block (the paper's table rows):\n")
    print(parameter_table())
    return 0


if __name__ == "__main__":
    sys.exit(main())
