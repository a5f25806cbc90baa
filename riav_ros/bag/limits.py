"""How much work one piece of a bag may cost the reader: the bounds that keep a hostile bag from exhausting memory.

Why: a few kilobytes of a bag can ask for gigabytes. A zstd or lz4 chunk of 8 KB decompresses to hundreds of
MiB; a message schema nesting fixed arrays of empty structs turns a 4-byte message into millions of objects.
Each chunk (MCAP), each message (sqlite3 bags compressed per message) or each storage file (sqlite3 bags
compressed per file) is decompressed at most up to ``max_decompressed_bytes``; each message decoded from a
schema the bag defines may create at most ``max_decoded_objects`` objects. What exceeds a bound is refused
with a clear error, counted in ``BagReader.skipped``, and the rest of the bag is still read.
"""
from __future__ import annotations

from dataclasses import dataclass

from riav_core.text import clip_repr

__all__ = ["BagLimits", "MIB"]

MIB = 1 << 20


@dataclass(frozen=True)
class BagLimits:
    """Bounds per chunk / message; the defaults are far above what recorded bags need."""

    max_decompressed_bytes: int = 512 * MIB   # one MCAP chunk, one compressed message, one compressed file
    max_decoded_objects: int = 1_000_000      # per message decoded from the bag's own schema

    def __post_init__(self) -> None:
        for name in ("max_decompressed_bytes", "max_decoded_objects"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"BagLimits.{name} must be a positive integer, not {clip_repr(value)}")
