"""The exact CPU rewrites, one by one, each timed beside the formulation it replaced: same inputs, same run.

    python benchmarks/bench_headroom.py                      # full and base, 320x256, T=12, 2 threads
    python benchmarks/bench_headroom.py --variants base --iters 8 --repeats 5

For every variant the forward runs as the project writes it and with one straightforward formulation put back at
a time (and with all of them at once), interleaved repeat by repeat so that load on a shared machine hits every
configuration alike. The table gives the median, the slow-down of putting the straightforward form back (= the
speed-up of the rewrite) and the largest |Δdepth| against the current code: every rewrite is exact up to float
rounding. The replaced formulations below exist only to be measured against.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import statistics
import sys
import time
from pathlib import Path
from unittest import mock

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import riav_core.model.depth_net as depth_net  # noqa: E402
from riav_core import build_model  # noqa: E402
import riav_core.model.cost_volume as cost_volume  # noqa: E402
from riav_core.model.update_block import ConvGRU  # noqa: E402
from riav_core.model.config import DEFAULT_ITERS
from bench_model import inputs  # noqa: E402


class GridSampleMatchingPyramid:
    """The lookup as grid_sample on 1-row images, one call per level (replaced by one gather + lerp)."""

    def __init__(self, volume: torch.Tensor, levels: int = 4, radius: int = 4):
        b, d, h, w = volume.shape
        self.shape, self.radius = (b, h, w), radius
        signal = volume.permute(0, 2, 3, 1).reshape(b * h * w, 1, 1, d)
        self.levels = [signal]
        for _ in range(levels - 1):
            signal = F.avg_pool2d(signal, (1, 2), stride=(1, 2))
            self.levels.append(signal)

    def lookup(self, index: torch.Tensor) -> torch.Tensor:
        b, h, w = self.shape
        taps = torch.arange(-self.radius, self.radius + 1, dtype=index.dtype, device=index.device)
        centre = index.reshape(b * h * w, 1)
        out = []
        for level, signal in enumerate(self.levels):
            x = centre / 2 ** level + taps
            grid_x = 2 * x / (signal.shape[-1] - 1) - 1
            grid = torch.stack([grid_x, torch.zeros_like(grid_x)], -1).view(b * h * w, 1, -1, 2)
            sampled = F.grid_sample(signal, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
            out.append(sampled.view(b, h, w, -1))
        return torch.cat(out, -1).permute(0, 3, 1, 2).contiguous()


def out_of_place_attention(fmap, weights, aggregator, query_block=1024):
    """Position terms added out of place (two new logits blocks per query block), results written by slice."""
    b, _, h, w = fmap.shape
    q, k = weights.queries_keys(fmap)
    emb_h, emb_w = weights.pos_emb(h, w)
    pos_rows = torch.einsum("bnxyd,xud->bnxyu", q, emb_h)
    pos_cols = torch.einsum("bnxyd,yvd->bnxyv", q, emb_w)
    heads, hw = weights.heads, h * w
    q = q.reshape(b, heads, hw, -1)
    k_t = k.reshape(b, heads, hw, -1).transpose(-1, -2)
    pos_rows = pos_rows.reshape(b, heads, hw, h, 1)
    pos_cols = pos_cols.reshape(b, heads, hw, 1, w)
    v = aggregator.value_conv(fmap).view(b, heads, -1, hw).transpose(-1, -2)
    out = torch.empty_like(v)
    for start in range(0, hw, query_block):
        rows = slice(start, min(start + query_block, hw))
        logits = (q[:, :, rows] @ k_t).view(b, heads, -1, h, w)
        logits = logits + pos_rows[:, :, rows] + pos_cols[:, :, rows]
        out[:, :, rows] = logits.view(b, heads, -1, hw).softmax(dim=-1) @ v
    out = out.transpose(-1, -2).reshape(b, -1, h, w)
    return fmap + aggregator.scale_factor * aggregator.projection_layer(out)


def three_op_gru_forward(self, h, context, *inputs):
    """The GRU state update as (1 − z)·h + z·q (three kernels, two temporaries; replaced by one lerp)."""
    cz, cr, cq = context
    x = torch.cat(inputs, 1)
    hx = torch.cat([h, x], 1)
    zr = F.conv2d(hx, torch.cat([self.convz.weight, self.convr.weight]),
                  torch.cat([self.convz.bias, self.convr.bias]), padding=1)
    z_logit, r_logit = zr.split(h.shape[1], dim=1)
    z = torch.sigmoid(z_logit + cz)
    r = torch.sigmoid(r_logit + cr)
    q = torch.tanh(self.convq(torch.cat([r * h, x], 1)) + cq)
    return (1 - z) * h + z * q


OLD_FORMS = {
    "cost volume: grid_sample": lambda: mock.patch.object(
        depth_net, "plane_sweep_correlation", functools.partial(cost_volume.plane_sweep_correlation, form="sampling")),
    "lookup: grid_sample": lambda: mock.patch.object(depth_net, "MatchingPyramid", GridSampleMatchingPyramid),
    "attention: out-of-place adds": lambda: mock.patch.object(depth_net, "asymmetric_attention",
                                                              out_of_place_attention),
    "GRU: (1-z)h + zq": lambda: mock.patch.object(ConvGRU, "forward", three_op_gru_forward),
}


@contextlib.contextmanager
def old_forms(names: tuple[str, ...]):
    with contextlib.ExitStack() as stack:
        for name in names:
            stack.enter_context(OLD_FORMS[name]())
        yield


def measure(variant: str, iters: int, height: int, width: int, repeats: int) -> list[tuple[str, float, float]]:
    torch.manual_seed(0)
    model = build_model(variant)
    images, K, c2w = inputs(height, width, "cpu")
    relevant = tuple(n for n in OLD_FORMS if variant == "full" or not n.startswith("attention"))
    configs = {"current": ()} | {f"straightforward {n}": (n,) for n in relevant} | {"all straightforward": relevant}
    times: dict[str, list[float]] = {name: [] for name in configs}
    depth: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        for repeat in range(repeats + 1):  # the first round warms up every configuration
            for name, forms in configs.items():
                with old_forms(forms):
                    start = time.perf_counter()
                    depth[name] = model(images, K, c2w, iters=iters)["depth"]
                    if repeat:
                        times[name].append(time.perf_counter() - start)
    return [(name, statistics.median(times[name]), (depth[name] - depth["current"]).abs().max().item())
            for name in configs]


def lookup_alone(height: int, width: int, repeats: int) -> tuple[float, float, float]:
    """One lookup at the GRU resolution (64 planes), new vs grid_sample: median ms and max |Δ|."""
    g = torch.Generator().manual_seed(0)
    volume = torch.randn(1, 64, height // 4, width // 4, generator=g)
    index = torch.rand(1, 1, height // 4, width // 4, generator=g) * 70 - 3
    new, old = depth_net.MatchingPyramid(volume), GridSampleMatchingPyramid(volume)
    t_new, t_old = [], []
    for _ in range(repeats):
        for pyramid, sink in ((new, t_new), (old, t_old)):
            start = time.perf_counter()
            pyramid.lookup(index)
            sink.append(time.perf_counter() - start)
    diff = (new.lookup(index) - old.lookup(index)).abs().max().item()
    return statistics.median(t_new) * 1e3, statistics.median(t_old) * 1e3, diff


def gru_update_alone(height: int, width: int, repeats: int) -> tuple[float, float]:
    """The state update (1 − z)·h + z·q at the 1/4 resolution, 128 channels: lerp vs three ops, median ms."""
    g = torch.Generator().manual_seed(0)
    h, q, z = (torch.rand(1, 128, height // 4, width // 4, generator=g) for _ in range(3))
    t_new, t_old = [], []
    for _ in range(repeats):
        for update, sink in ((lambda: torch.lerp(h, q, z), t_new), (lambda: (1 - z) * h + z * q, t_old)):
            start = time.perf_counter()
            update()
            sink.append(time.perf_counter() - start)
    return statistics.median(t_new) * 1e3, statistics.median(t_old) * 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="full,base")
    parser.add_argument("--iters", type=int, default=DEFAULT_ITERS)
    parser.add_argument("--size", default="320x256")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    width, height = map(int, args.size.split("x"))
    print(f"cpu, {args.threads} threads, torch {torch.__version__}, {args.size}, T={args.iters}, "
          f"median of {args.repeats} (interleaved)\n")
    new_ms, old_ms, diff = lookup_alone(height, width, 20)
    print(f"pyramid lookup alone: {new_ms:.2f} ms (gather + lerp) vs {old_ms:.2f} ms (grid_sample), "
          f"{old_ms / new_ms:.2f}x, max |Δ| {diff:.1e}")
    new_ms, old_ms = gru_update_alone(height, width, 20)
    print(f"GRU state update alone: {new_ms:.2f} ms (lerp) vs {old_ms:.2f} ms ((1-z)h + zq), {old_ms / new_ms:.2f}x\n")
    print("| variant | configuration | forward (s) | vs current | max abs depth diff (m) |")
    print("|---|---|---|---|---|")
    for variant in filter(None, args.variants.split(",")):  # --variants "" prints the single-operation rows only
        rows = measure(variant, args.iters, height, width, args.repeats)
        current = rows[0][1]
        for name, seconds, err in rows:
            print(f"| {variant} | {name} | {seconds:.2f} | {seconds / current:.2f}x | {err:.1e} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
