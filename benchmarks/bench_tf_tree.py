"""Cost of TransformTree lookups and inserts against chain depth (riav_ros.inputs.tf_tree).

    python benchmarks/bench_tf_tree.py [--stamps 20000] [--lookups 2000]

A chain of LINKS frames, ``--stamps`` stamped transforms in all shared among its links, 1 ms apart (the window
keeps all of them), is built once with stamps in order and once with each block of 10 stamps added newest
first; then interpolated lookups from the leaf to the root (``--lookups``, fewer on deep chains). Prints
lookups/s and inserts/s per depth: a lookup costs O(depth * log n) (its time is mostly the slerp of each
link), an insert O(1) in order and amortised O(log n) out of order.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from riav_ros.inputs.tf_tree import TransformTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stamp import measurement_stamp  # noqa: E402


def _stamps(n: int, in_order: bool) -> list[float]:
    order = np.arange(n) if in_order else np.arange(n).reshape(-1, 10)[:, ::-1].ravel()
    return [float(i) * 1e-3 for i in order]


def build(links: int, stamps: int, in_order: bool) -> tuple[TransformTree, float]:
    """The tree and the seconds its inserts took (links * stamps of them)."""
    tree = TransformTree(buffer_duration=float("inf"))
    T = np.eye(4)
    T[0, 3] = 1.0
    order = _stamps(stamps, in_order)
    start = time.perf_counter()
    for stamp in order:
        for k in range(1, links + 1):
            tree.add(f"f{k - 1}", f"f{k}", T, stamp)
    tree.lookup("f0", f"f{links}", order[0])  # merges what arrived out of order: part of the insert cost
    return tree, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stamps", type=int, default=20_000, help="stamped transforms per link (multiple of 10)")
    parser.add_argument("--lookups", type=int, default=2_000)
    args = parser.parse_args()
    stamps = args.stamps - args.stamps % 10
    print(measurement_stamp(1))
    print(f"{stamps} stamped transforms in all per tree, up to {args.lookups} lookups between stamps")
    print("| links | lookups/s | inserts/s in order | inserts/s 10-blocks reversed |\n|---|---|---|---|")
    queries = np.linspace(0.0, (stamps - 1) * 1e-3, args.lookups) + 0.4e-3
    queries = queries[queries < (stamps - 1) * 1e-3]
    for links in (1, 3, 10, 100, 1000):
        n = max(10, stamps // links - stamps // links % 10)  # the same number of inserts at every depth
        tree, in_order_s = build(links, n, True)
        _, reversed_s = build(links, n, False)
        count = max(1, len(queries) // max(1, links // 10))
        start = time.perf_counter()
        for stamp in queries[:count]:
            tree.lookup("f0", f"f{links}", float(stamp) * n / stamps)
        lookup_s = time.perf_counter() - start
        print(f"| {links} | {count / lookup_s:.0f} | {links * n / in_order_s:.0f} | {links * n / reversed_s:.0f} |")


if __name__ == "__main__":
    main()
