"""MCAP records (spec: https://mcap.dev/spec), parsed with bounds checks so damage is detected, not fatal.

The byte-level layer under BagReader: opcodes, a bounds-checked buffer, schema/channel records, chunk
headers and chunk decompression (also of a chunk cut short).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

from riav_core.text import clip_repr

try:
    import zstandard
except ImportError:  # pragma: no cover - mcap depends on it
    zstandard = None
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover - mcap depends on it
    lz4_frame = None

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_STATISTICS, OP_METADATA = 0x07, 0x08, 0x0B, 0x0C
OP_METADATA_INDEX, OP_DATA_END = 0x0D, 0x0F
_FOOTER_LEN = 9 + 20
_DATA_END_HEADER = bytes([OP_DATA_END]) + struct.pack("<Q", 4)
_CHUNK_COMPRESSIONS = ("", "lz4", "zstd")
_CHUNK_HEADER_MAX = 9 + 8 * 3 + 4 + 4 + 8 + 8  # opcode/length, fields, longest compression name


class _Corrupt(Exception):
    """A record does not parse within its bounds."""


class _Buf:
    """Little-endian reads over ``data[pos:end]`` that raise _Corrupt instead of reading past ``end``."""

    __slots__ = ("data", "pos", "end")

    def __init__(self, data: Any, pos: int, end: int) -> None:
        self.data, self.pos, self.end = data, pos, end

    def _take(self, fmt: str, n: int) -> Any:
        if self.pos + n > self.end:
            raise _Corrupt("record shorter than its fields")
        (v,) = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += n
        return v

    def u16(self) -> int:
        return self._take("<H", 2)

    def u32(self) -> int:
        return self._take("<I", 4)

    def u64(self) -> int:
        return self._take("<Q", 8)

    def raw(self, n: int) -> bytes:
        if n < 0 or self.pos + n > self.end:
            raise _Corrupt("field longer than its record")
        b = bytes(self.data[self.pos:self.pos + n])
        self.pos += n
        return b

    def string(self) -> str:
        try:
            return self.raw(self.u32()).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise _Corrupt("string is not UTF-8") from exc

    def str_map(self) -> dict[str, str]:
        stop = self.pos + self.u32()
        if stop > self.end:
            raise _Corrupt("map longer than its record")
        out = {}
        while self.pos < stop:
            k = self.string()
            out[k] = self.string()
        return out


@dataclass
class _Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class _Channel:
    id: int
    schema_id: int
    topic: str
    encoding: str
    metadata: dict[str, str]


def _parse_schema(b: _Buf) -> _Schema:
    return _Schema(b.u16(), b.string(), b.string(), b.raw(b.u32()))


def _parse_channel(b: _Buf) -> _Channel:
    return _Channel(b.u16(), b.u16(), b.string(), b.string(), b.str_map())


def _is_opcode(op: int) -> bool:
    return 0x01 <= op <= 0x0F or op >= 0x80  # spec opcodes, and the private range


def _chunk_header(mm: Any, pos: int, size: int) -> tuple[int, int, int, int, str, int, int] | None:
    """(start, end, usize, crc, compression, records_pos, records_len) of a plausible chunk at pos."""
    try:
        b = _Buf(mm, pos, size)
        if b.raw(1)[0] != OP_CHUNK:
            return None
        length = b.u64()
        start, end, usize, crc = b.u64(), b.u64(), b.u64(), b.u32()
        clen = b.u32()
        if clen > 8:
            return None
        comp = b.raw(clen).decode("ascii")
        rlen = b.u64()
    except (_Corrupt, UnicodeDecodeError):
        return None
    if comp not in _CHUNK_COMPRESSIONS or start > end or length != 8 * 3 + 4 + 4 + clen + 8 + rlen:
        return None
    return start, end, usize, crc, comp, b.pos, rlen


def _decompress(comp: str, data: bytes, usize: int, partial: bool) -> bytes:
    if comp == "":
        return data
    if comp == "zstd":
        if zstandard is None:
            raise _Corrupt("zstd chunk, but the zstandard module is missing")
        if partial:
            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
    if comp == "lz4":
        if lz4_frame is None:
            raise _Corrupt("lz4 chunk, but the lz4 module is missing")
        if partial:
            return lz4_frame.LZ4FrameDecompressor().decompress(data)
        return lz4_frame.decompress(data)
    raise _Corrupt(f"unknown chunk compression {clip_repr(comp)}")
