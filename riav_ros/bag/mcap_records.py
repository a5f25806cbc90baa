"""MCAP records read with the ``mcap`` library's record classes, bounded so damage raises _Corrupt, not worse.

The layer under BagReader's salvage. The record classes (``mcap.records``), their ``read`` methods and
the chunk decompression with CRC check (``mcap.stream_reader.get_chunk_data_stream``) are the library's.
What the library lacks, and damaged files need, is here: reading one record at any offset of a mapped file
without running past its end, testing whether a chunk header is plausible (to resynchronise after
garbage), and decompressing a chunk that the end of the file cut short.
"""
from __future__ import annotations

from typing import Any, Callable, Container, NamedTuple

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.reader import FOOTER_SIZE
from mcap.records import Channel, Chunk, Footer, McapRecord, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import get_chunk_data_stream

MAGIC = b"\x89MCAP0\r\n"
DATA_END_HEADER = bytes([Opcode.DATA_END]) + (4).to_bytes(8, "little")  # opcode and length of DataEnd
CHUNK_HEADER_MAX = 9 + 8 * 3 + 4 + 4 + 8 + 8  # opcode/length, fields, longest compression name
_CHUNK_COMPRESSIONS = ("", "lz4", "zstd")
__all__ = ["MAGIC", "DATA_END_HEADER", "CHUNK_HEADER_MAX", "FOOTER_SIZE", "ChunkHeader", "Corrupt",
           "chunk_header", "chunk_records", "is_opcode", "read_record"]


class Corrupt(Exception):
    """A record does not parse within its bounds."""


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


def chunk_records(hdr: ChunkHeader, records: bytes, partial: bool) -> bytes:
    """The uncompressed records of a chunk: the library's decompression and CRC check for a whole one;
    for one cut short (``partial``), as much as a streaming decompressor gets out of what is there."""
    if not partial:
        stream, n = get_chunk_data_stream(hdr.chunk(records), validate_crc=True)
        if n != hdr.uncompressed_size:
            raise Corrupt("size mismatch")
        return stream.read(n)
    if hdr.compression == "zstd":
        return zstandard.ZstdDecompressor().decompressobj().decompress(records)
    if hdr.compression == "lz4":
        return lz4.frame.LZ4FrameDecompressor().decompress(records)
    return records
