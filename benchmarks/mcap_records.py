"""MCAP files written record by record: chunks that lie about their size, decompression bombs, bags without a
summary. benchmarks/hostile_inputs.py measures what they cost, test/test_hostile_bags.py checks the reader's
limits on them.

Each generator imports what it needs when it runs: hostile_inputs.py takes every case's memory baseline after
that case's own imports, so importing this module adds nothing to it.
"""
from __future__ import annotations

import zlib
from typing import Any

MIB = 1 << 20
MCAP_MAGIC = b"\x89MCAP0\r\n"
STRING = "std_msgs/msg/String"


def zstd_bomb(size: int, prefix: bytes = b"", content_size: bool = False) -> bytes:
    """``prefix`` and then 0xFF bytes up to ``size`` (0xFF never parses as a record), as one zstd frame of a few
    KB, streamed 1 MiB at a time so the bomb is never held whole; ``content_size``: the frame states ``size``."""
    import zstandard

    compressor = zstandard.ZstdCompressor(write_content_size=content_size).compressobj(
        size=size if content_size else -1)
    block = b"\xff" * MIB
    parts, left = [compressor.compress(prefix)], size - len(prefix)
    while left > 0:
        parts.append(compressor.compress(block[:min(left, MIB)]))
        left -= MIB
    parts.append(compressor.flush())
    return b"".join(parts)


def cdr_string(text: str) -> bytes:
    """A std_msgs/String message as CDR bytes."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    return bytes(serialize_message(String(data=text)))


def mcap_messages(*messages: tuple[int, int, bytes]) -> bytes:
    """Message records (channel id, log time, CDR) as they sit inside a chunk."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import Message

    builder = RecordBuilder()
    for channel, t, data in messages:
        Message(channel_id=channel, sequence=0, log_time=t, publish_time=t, data=data).write(builder)
    return bytes(builder.end())


def mcap_chunk(records: bytes, t: int, compression: str = "", compressed: bytes | None = None,
               claimed: int | None = None) -> bytes:
    """A chunk record holding ``records`` uncompressed, or ``compressed`` data that claims ``claimed`` bytes."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk

    builder = RecordBuilder()
    Chunk(message_start_time=t, message_end_time=t,
          uncompressed_size=len(records) if claimed is None else claimed,
          uncompressed_crc=zlib.crc32(records) if compressed is None else 0, compression=compression,
          data=records if compressed is None else compressed).write(builder)
    return bytes(builder.end())


def mcap_head(*definitions: Any) -> bytes:
    """Magic, Header and the given Schema/Channel records."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import Header

    builder = RecordBuilder()
    Header(profile="ros2", library="hostile_inputs").write(builder)
    for record in definitions:
        record.write(builder)
    return MCAP_MAGIC + bytes(builder.end())


def mcap_end() -> bytes:
    """DataEnd and the closing magic, no summary: readers scan the data section."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import DataEnd

    builder = RecordBuilder()
    DataEnd(data_section_crc=0).write(builder)
    return bytes(builder.end()) + MCAP_MAGIC


def string_channel(cid: int = 1, topic: str = "/good") -> list[Any]:
    """The std_msgs/String schema (id 1) and a CDR channel ``cid`` on ``topic`` using it."""
    from mcap.records import Channel, Schema

    return [Schema(id=1, name=STRING, encoding="ros2msg", data=b"string data\n"),
            Channel(id=cid, topic=topic, message_encoding="cdr", schema_id=1, metadata={})]
