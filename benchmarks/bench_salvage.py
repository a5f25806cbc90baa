"""Messages recovered from damaged bags: riav_ros.bag.BagReader against the mcap library's own readers.

Writes a small demo bag (several chunks), damages copies of it in seeded ways (cut at several offsets,
flipped bytes, zeroed blocks) and counts the messages each reader delivers. A library reader that raises
part-way is shown as ``N!`` (N messages delivered before the exception). BagReader checks every chunk's
CRC and drops a chunk that fails it; the library readers check none unless ``validate_crcs=True``, so
their counts for flipped bytes include messages delivered with the damaged bytes in them.

    python benchmarks/bench_salvage.py [--frames 60] [--seed 0] [--bag BAG.mcap]

``--bag`` damages a given bare .mcap instead (to compare two versions of the reader on the same bytes);
``--keep PATH`` keeps the demo bag written.
"""
from __future__ import annotations

import argparse
import random
import sys
import tempfile
from pathlib import Path
from typing import Callable, Iterator

from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

from riav_ros.bag import BagReader
from riav_ros.tools.demo import make_demo_bag

HEADER_END = 45  # magic + the Header record of a riav_ros.bag file: where the first chunk starts


def damage_cases(size: int, seed: int) -> Iterator[tuple[str, Callable[[bytearray], bytearray]]]:
    """(name, damage) pairs; each damage returns a damaged copy of the file's bytes."""
    for frac in (0.1, 0.25, 0.5, 0.75, 0.9, 0.99):
        cut = int(size * frac)
        yield f"cut at {frac:.0%} (byte {cut})", lambda b, cut=cut: b[:cut]
    for n in (1, 8, 64):
        rng = random.Random(seed * 1000 + n)
        spots = [rng.randrange(HEADER_END, size) for _ in range(n)]

        def flip(b: bytearray, spots=spots) -> bytearray:
            b = bytearray(b)
            for s in spots:
                b[s] ^= 0xFF
            return b
        yield f"{n} flipped byte{'s' if n > 1 else ''} (seed {seed})", flip
    rng = random.Random(seed)
    for at, n in ((HEADER_END, 4096), (size // 2, 4096), (rng.randrange(HEADER_END, size - 65536), 65536)):
        def zero(b: bytearray, at=at, n=n) -> bytearray:
            b = bytearray(b)
            b[at:at + n] = bytes(min(n, len(b) - at))
            return b
        yield f"{n // 1024} KiB zeroed at byte {at}", zero


def _count(messages: Callable[[], Iterator[object]]) -> str:
    n = 0
    try:
        for _ in messages():
            n += 1
    except Exception:  # noqa: BLE001 - a library reader giving up is the figure measured
        return f"{n}!"
    return str(n)


def ours(path: Path) -> str:
    try:
        with BagReader(path) as r:
            return _count(r.raw_messages)
    except Exception:  # noqa: BLE001
        return "0!"


def mcap_seeking(path: Path, validate_crcs: bool = False) -> str:
    with open(path, "rb") as fh:
        try:
            reader = make_reader(fh, validate_crcs=validate_crcs)
        except Exception:  # noqa: BLE001
            return "0!"
        return _count(reader.iter_messages)


def mcap_stream(path: Path) -> str:
    with open(path, "rb") as fh:
        return _count(lambda: (r for r in StreamReader(fh).records if isinstance(r, Message)))


def mcap_ros2(path: Path) -> str:
    with open(path, "rb") as fh:
        try:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        except Exception:  # noqa: BLE001
            return "0!"
        return _count(reader.iter_decoded_messages)


READERS = {"BagReader": ours, "mcap make_reader": mcap_seeking,
           "mcap make_reader, CRCs checked": lambda path: mcap_seeking(path, validate_crcs=True),
           "mcap StreamReader": mcap_stream, "mcap_ros2 decoded": mcap_ros2}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bag", type=Path, help="damage this bare .mcap instead of a new demo bag")
    ap.add_argument("--keep", type=Path, help="write the demo bag here (refused if it exists)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        bag = args.bag or make_demo_bag(args.keep or Path(tmp) / "demo.mcap", frames=args.frames, width=96,
                                        height=64, fps=3.0, chunk_size=32 << 10).path
        original = bytearray(bag.read_bytes())
        print(f"{bag.name}: {ours(bag)} messages, {len(original)} bytes")
        print("| damage | " + " | ".join(READERS) + " |")
        print("|---|" + "---:|" * len(READERS))
        for name, damage in damage_cases(len(original), args.seed):
            damaged = Path(tmp) / "damaged.mcap"
            damaged.write_bytes(damage(original))
            print(f"| {name} | " + " | ".join(read(damaged) for read in READERS.values()) + " |")
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
