"""MCAP records read with the ``mcap`` library's record classes, bounded so damage raises _Corrupt, not worse.

The layer under BagReader's salvage. The record classes (``mcap.records``) and their ``read`` methods are
the library's. What the library lacks, and damaged or hostile files need, is here: reading one record at any
offset of a mapped file without running past its end, testing whether a chunk header is plausible (to
resynchronise after garbage), and decompressing a chunk, also one that the end of the file cut short, with
a bounded output. Why not the library's ``get_chunk_data_stream``: it allocates whatever size the zstd
frame states and decompresses lz4 without limit, so an 8 KB chunk could claim gigabytes.
"""
from __future__ import annotations

import zlib
from typing import Any, Callable, Container, NamedTuple

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.reader import FOOTER_SIZE
from mcap.records import Channel, Chunk, Footer, McapRecord, Message, MessageIndex, Metadata, Schema

from riav_ros.bag.limits import BagLimits

MAGIC = b"\x89MCAP0\r\n"
DATA_END_HEADER = bytes([Opcode.DATA_END]) + (4).to_bytes(8, "little")  # opcode and length of DataEnd
CHUNK_HEADER_MAX = 9 + 8 * 3 + 4 + 4 + 8 + 8  # opcode/length, fields, longest compression name
_CHUNK_COMPRESSIONS = ("", "lz4", "zstd")
_READ_BLOCK = 4 << 20  # decompressed bytes asked for at once: memory follows the output, not the claim
__all__ = ["MAGIC", "DATA_END_HEADER", "CHUNK_HEADER_MAX", "FOOTER_SIZE", "ChunkHeader", "Corrupt",
           "DecompressionLimit", "bounded_decompress", "chunk_header", "chunk_records", "is_opcode", "read_record"]


class Corrupt(Exception):
    """A record does not parse within its bounds."""


class DecompressionLimit(Exception):
    """A chunk (or message, or file) would decompress to more than the budget; nothing beyond it was produced."""

    def __init__(self, limit: int, claimed: int | None = None) -> None:
        what = (f"claims {claimed} bytes uncompressed, over" if claimed is not None else
                "decompresses to more than")
        super().__init__(f"{what} the budget of {limit} bytes (max_decompressed_bytes)")
        self.limit, self.claimed = limit, claimed


def bounded_decompress(compression: str, data: bytes, max_out: int) -> tuple[bytes, bool]:
    """(at most ``max_out`` decompressed bytes, whether more would follow) of a zstd/lz4 stream ('' = stored).

    A stream cut short yields what its complete blocks hold; damage raises the codec's own error."""
    if compression == "":
        return data[:max_out], len(data) > max_out
    if compression == "zstd":
        reader = zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True)
        read: Callable[[int], bytes] = reader.read
    elif compression == "lz4":
        lz4_stream = lz4.frame.LZ4FrameDecompressor()
        pending = [data]

        def read(n: int) -> bytes:
            return b"" if lz4_stream.eof else lz4_stream.decompress(pending.pop() if pending else b"", max_length=n)
    else:
        raise Corrupt(f"unsupported compression {compression[:16]!r}")
    parts: list[bytes] = []
    total = 0
    while total <= max_out:
        block = read(min(_READ_BLOCK, max_out + 1 - total))
        if not block:
            break
        parts.append(block)
        total += len(block)
    out = b"".join(parts)
    return out[:max_out], total > max_out


class _Window:
    """``read(n)`` over ``data[pos:end]`` (an mmap or bytes), copying only what is read."""

    __slots__ = ("data", "pos", "end")

    def __init__(self, data: Any, pos: int, end: int) -> None:
        self.data, self.pos, self.end = data, pos, end

    def read(self, n: int) -> bytes:
        stop = self.end if n < 0 else min(self.end, self.pos + n)
        out = bytes(self.data[self.pos:stop])
        self.pos += len(out)
        return out


class _BoundedStream(ReadDataStream):
    """The library's record stream, except that a read past the record's end raises Corrupt."""

    def read(self, length: int) -> bytes:
        try:
            data = super().read(length)
        except EndOfFile:
            data = b""
        if len(data) != length:
            raise Corrupt("record shorter than its fields")
        return data


def _stream(data: Any, pos: int, end: int) -> _BoundedStream:
    return _BoundedStream(_Window(data, pos, end))  # type: ignore[arg-type]


_READERS: dict[int, Callable[[ReadDataStream, int], McapRecord]] = {
    Opcode.SCHEMA: lambda s, _: Schema.read(s),
    Opcode.CHANNEL: lambda s, _: Channel.read(s),
    Opcode.MESSAGE: Message.read,
    Opcode.METADATA: lambda s, _: Metadata.read(s),
    Opcode.MESSAGE_INDEX: lambda s, _: MessageIndex.read(s),
    Opcode.FOOTER: lambda s, _: Footer.read(s),
}


def is_opcode(op: int) -> bool:
    return 0x01 <= op <= 0x0F or op >= 0x80  # spec opcodes, and the private range


def read_record(data: Any, pos: int, limit: int,
                decode: Container[int] = _READERS) -> tuple[int, McapRecord | None, int]:
    """(opcode, record, end offset) of the record at ``pos``, which must end by ``limit``.

    Only opcodes in ``decode`` are parsed; other records are skipped by their length (record None).
    Corrupt if the record does not fit or its fields do not parse within its length."""
    if limit - pos < 9:
        raise Corrupt("record header cut short")
    op = data[pos]
    length = int.from_bytes(data[pos + 1:pos + 9], "little")
    end = pos + 9 + length
    if end > limit:
        raise Corrupt("record longer than what holds it")
    reader = _READERS.get(op) if op in decode else None
    if reader is None:
        return op, None, end
    try:
        return op, reader(_stream(data, pos + 9, end), length), end
    except UnicodeDecodeError as exc:
        raise Corrupt("string is not UTF-8") from exc


class ChunkHeader(NamedTuple):
    start: int               # message start/end time (ns)
    end: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    records_pos: int         # where the compressed records start in the file, and their length
    records_len: int

    def chunk(self, records: bytes) -> Chunk:
        """The library's Chunk record for these compressed records."""
        return Chunk(compression=self.compression, data=records, message_end_time=self.end,
                     message_start_time=self.start, uncompressed_crc=self.uncompressed_crc,
                     uncompressed_size=self.uncompressed_size)


def chunk_header(data: Any, pos: int, size: int) -> ChunkHeader | None:
    """The header of a plausible chunk at ``pos`` (fields in the order of ``Chunk.read``), else None.

    Reads the header only, not the records, so probing every 0x06 byte of a damaged region stays cheap."""
    try:
        s = _stream(data, pos, size)
        if s.read1() != Opcode.CHUNK:
            return None
        length = s.read8()
        start, end, usize, crc = s.read8(), s.read8(), s.read8(), s.read4()
        clen = s.read4()
        if clen > 8:
            return None
        comp = s.read(clen).decode("ascii")
        rlen = s.read8()
    except (Corrupt, UnicodeDecodeError):
        return None
    if comp not in _CHUNK_COMPRESSIONS or start > end or length != 8 * 3 + 4 + 4 + clen + 8 + rlen:
        return None
    return ChunkHeader(start, end, usize, crc, comp, pos + s.count, rlen)


def chunk_records(hdr: ChunkHeader, records: bytes, partial: bool, limit: int | None = None) -> bytes:
    """The uncompressed records of a chunk, never more than its header's ``uncompressed_size``.

    A whole chunk must decompress to exactly that size and match its CRC (Corrupt otherwise); of one cut short
    (``partial``), as much as the decompressor gets out of what is there. A header claiming more than
    ``limit`` (default ``BagLimits().max_decompressed_bytes``) raises DecompressionLimit before any work."""
    limit = BagLimits().max_decompressed_bytes if limit is None else limit
    if hdr.uncompressed_size > limit:
        raise DecompressionLimit(limit, claimed=hdr.uncompressed_size)
    data, more = bounded_decompress(hdr.compression, records, hdr.uncompressed_size)
    if more:
        raise Corrupt(f"inflates past the {hdr.uncompressed_size} bytes it claims")
    if partial:
        return data
    if len(data) != hdr.uncompressed_size:
        raise Corrupt("size mismatch")
    if hdr.uncompressed_crc and zlib.crc32(data) != hdr.uncompressed_crc:
        raise Corrupt("CRC mismatch")
    return data
