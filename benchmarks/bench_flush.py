"""Cost of closing and fsyncing an MCAP chunk after every prediction (what makes a killed replay keep them).

    riav-replay demo_in.mcap -o replayed.mcap --max-frames 60 -p inference_width:=160 -p inference_height:=128
    python benchmarks/bench_flush.py replayed.mcap [--repeats 5]

Rewrites a replay's output messages, grouped by prediction (their log time), once with chunks closed only
when they fill and once with `BagWriter.flush()` after each prediction; prints the median writing time per
prediction, the flush's share and the file sizes.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from riav_ros.bag import BagReader, BagWriter

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stamp import measurement_stamp  # noqa: E402


def rewrite(groups: dict[int, list], topics: dict, path: Path, flush_each: bool) -> tuple[float, float]:
    """(seconds in total, seconds in flush()) for one rewrite of every prediction's messages."""
    flush_s = 0.0
    start = time.perf_counter()
    writer = BagWriter(path, flush_period_s=1e9, overwrite=True)
    for name, info in topics.items():
        writer.add_topic(name, info.type, qos=info.qos or None)
    for log_time, messages in groups.items():
        for message in messages:
            writer.write(message.topic, message.data, log_time)
        if flush_each:
            tick = time.perf_counter()
            writer.flush()
            flush_s += time.perf_counter() - tick
    writer.close()
    return time.perf_counter() - start, flush_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("replayed", type=Path, help="an OUTPUT bag of riav-replay")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    with BagReader(args.replayed) as reader:
        raws, topics = list(reader.raw_messages()), reader.topics
    groups: dict[int, list] = {}
    for message in raws:
        groups.setdefault(message.log_time_ns, []).append(message)
    print(measurement_stamp(1))
    print(f"{len(groups)} predictions, {sum(len(m.data) for m in raws) / len(groups) / 1e3:.0f} kB per prediction")
    print("| chunks | writing per prediction (ms) | of which flush (ms) | file (bytes) |\n|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for flush_each in (False, True):
            path = Path(tmp) / f"flush_{flush_each}.mcap"
            runs = [rewrite(groups, topics, path, flush_each) for _ in range(args.repeats)]
            total = statistics.median(r[0] for r in runs) / len(groups) * 1e3
            flush = statistics.median(r[1] for r in runs) / len(groups) * 1e3
            label = "closed and fsynced after each prediction" if flush_each else "closed when 4 MiB fill"
            print(f"| {label} | {total:.1f} | {flush:.1f} | {path.stat().st_size:,} |")


if __name__ == "__main__":
    main()
