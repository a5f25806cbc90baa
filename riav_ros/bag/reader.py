"""BagReader: bag directories and bare .mcap files, read through the summary or salvaged by a linear scan."""
from __future__ import annotations

import heapq
import itertools
import mmap
import os
import re
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import yaml
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Footer, McapRecord, Message, MessageIndex, Metadata, Schema

from riav_core.text import clip_repr

from riav_ros.bag.mcap_records import (CHUNK_HEADER_MAX, DATA_END_HEADER, FOOTER_SIZE, MAGIC, Corrupt,
                                        DecompressionLimit, chunk_header, chunk_records, is_opcode, read_record)
from riav_ros.bag.limits import BagLimits
from riav_ros.bag.qos import _parse_qos
from riav_ros.bag.reader_base import BagError, BagReaderBase, RawMessage, TopicInfo, log


@dataclass(frozen=True)
class _Segment:
    """A unit of the data section to load: a chunk, or one message stored outside chunks."""

    offset: int
    start: int
    end: int
    is_chunk: bool
    channels: frozenset[int] | None = None          # channel ids inside (known from the index)
    index_offsets: tuple[int, ...] = ()              # its message index records (to count losses)


@dataclass
class _File:
    path: Path
    mm: Any
    size: int
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    segments: list[_Segment] = field(default_factory=list)
    counts: dict[int, int] | None = None             # per channel, from Statistics
    time_range: tuple[int, int] | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    indexed: bool = False
    # definitions of a summary that failed its CRC: used only for channels the data section does not define
    unverified_schemas: dict[int, Schema] = field(default_factory=dict)
    unverified_channels: dict[int, Channel] = field(default_factory=dict)

    def take_definition(self, record: McapRecord | None) -> bool:
        """Register a Schema or Channel record (first definition of an id wins); False for other records.

        Both places that meet these records — the top-level scan and the chunk contents — go through here."""
        if isinstance(record, Schema):
            self.schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            self.channels.setdefault(record.id, record)
        else:
            return False
        return True

    def adopt_unverified(self, cid: int) -> bool:
        """Take channel ``cid`` (and its schema) from the damaged summary if nothing else defines it."""
        channel = self.unverified_channels.get(cid)
        if cid in self.channels or channel is None:
            return False
        self.channels[cid] = channel
        schema = self.unverified_schemas.get(channel.schema_id)
        if schema is not None:
            self.schemas.setdefault(schema.id, schema)
        return True


_SCANNED = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.METADATA)  # what a linear scan decodes


def _record_or_none(data: Any, pos: int, limit: int) -> McapRecord | None:
    """The record at ``pos`` (None for a record BagReader skips, or a damaged one)."""
    try:
        return read_record(data, pos, limit)[1]
    except Corrupt:
        return None


class _StaleIndex(Corrupt):
    """The summary parsed (and passed its CRC), but its index does not match the data section."""


class _DamagedSummary(Corrupt):
    """The summary parsed but failed its CRC: its definitions are a last resort, its index is not used."""

    def __init__(self, schemas: dict[int, Schema], channels: dict[int, Channel]) -> None:
        super().__init__("summary CRC mismatch")
        self.schemas, self.channels = schemas, channels


def _salvage_file(f: _File, exc: Corrupt) -> tuple[_File, list[_Segment]]:
    """A fresh _File for a linear scan, and the chunks the summary indexed (none unless only the index failed).

    When only the index failed, the fresh file keeps the summary's schemas and channels. Why: the writer
    stores each definition once, in the chunk that was open when it was registered; if that chunk is
    damaged, the summary's copy is the only one left, and without it every later message would be on an
    unknown channel.
    """
    salvaged = _File(f.path, f.mm, f.size)
    if isinstance(exc, _DamagedSummary):
        salvaged.unverified_schemas, salvaged.unverified_channels = exc.schemas, exc.channels
    if not isinstance(exc, _StaleIndex):
        return salvaged, []
    salvaged.schemas, salvaged.channels = dict(f.schemas), dict(f.channels)
    return salvaged, list(f.segments)


def _has_message_index(f: _File, seg: _Segment) -> bool:
    """True if a message index record of one of the chunk's channels is where the summary says it is."""
    for off in seg.index_offsets:
        index = _message_index(f, off)
        if index is not None and (seg.channels is None or index.channel_id in seg.channels):
            return True
    return False


def _message_index(f: _File, offset: int) -> MessageIndex | None:
    """The MessageIndex record at ``offset``, None if there is none (or it is damaged)."""
    record = _record_or_none(f.mm, offset, f.size)
    return record if isinstance(record, MessageIndex) else None


class BagReader(BagReaderBase):
    """Reads a bag directory (metadata.yaml optional) or a bare .mcap; robust to damage (see module doc).

    ``skipped`` holds the counters of the last pass (plus what opening found); ``problems`` the first
    few descriptions per reason; ``used_index`` says whether the summary/index could be used. ``limits``
    bounds the decompressed size of each chunk and the objects decoded per message (riav_ros.bag.limits).
    """

    def __init__(self, path: str | os.PathLike, limits: BagLimits | None = None) -> None:
        super().__init__(path, limits)
        self._open_skipped: Counter[str] = Counter()
        self._files: list[_File] = []
        try:
            for p in self._storage_paths():
                self._files.append(self._open_file(p))
        except BaseException:
            self.close()
            raise
        self.skipped = Counter(self._open_skipped)

    # -- opening ---------------------------------------------------------------------------------

    def _storage_paths(self) -> list[Path]:
        p = self.path
        if p.is_file():
            return [p]
        if not p.is_dir():
            raise BagError(f"no bag at {p}")
        meta_path = p / "metadata.yaml"
        if meta_path.is_file():
            try:
                info = yaml.safe_load(meta_path.read_text(encoding="utf-8"))["rosbag2_bagfile_information"]
                files = [p / Path(f).name for f in info["relative_file_paths"]]
            except Exception as exc:  # noqa: BLE001 - a damaged metadata.yaml must not hide the data
                self._problem(None, "bad_metadata",
                              f"unreadable {meta_path} ({clip_repr(exc)}); reading the *.mcap in {p}")
            else:
                self.metadata = info
                if info.get("storage_identifier", "mcap") != "mcap":
                    raise BagError(f"{p} uses storage {clip_repr(info['storage_identifier'])}; only mcap is supported")
                if str(info.get("compression_mode", "")).lower() not in ("", "none"):
                    raise BagError(f"{p} uses rosbag2 {clip_repr(info['compression_mode'])}-mode compression; "
                                   "decompress it first (chunk compression inside the MCAP is fine)")
                if files and all(f.is_file() for f in files):
                    return files
                self._problem(None, "missing_files", f"{meta_path} lists missing files; reading the *.mcap in {p}")
        files = sorted(p.glob("*.mcap"),
                       key=lambda f: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", f.name)])
        if not files:
            raise BagError(f"{p} holds no .mcap file")
        return files

    def _open_file(self, path: Path) -> _File:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(len(MAGIC))
            if head != MAGIC[:len(head)]:
                raise BagError(f"{path} is not an MCAP file")
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
        f = _File(path, mm, size)
        if size <= len(MAGIC):
            self._problem(self._open_skipped, "truncated_record", f"{path}: empty MCAP (cut after {size} bytes)")
            return f
        try:
            self._read_summary(f)
            f.indexed = True
        except Corrupt as exc:
            f, indexed = _salvage_file(f, exc)
            if str(exc) != "unchunked":
                kept = (" (schemas and channels from its summary)" if f.schemas or f.channels else
                        " (its definitions kept for channels nothing else defines)" if f.unverified_channels else "")
                hint = "" if str(exc) == "no summary section" else (  # a cut file, or a damaged summary
                    f" (run riav-bag-repair {path} -o FIXED.mcap to make it readable by strict readers)")
                self._problem(None, "no_summary", f"{path}: {exc}; reading it with a linear scan{kept}{hint}")
            self._scan_linear(f)
            self._count_unfound_chunks(f, indexed)
        if "rosbag2" in f.metadata and not self.metadata:
            try:
                self.metadata = yaml.safe_load(f.metadata["rosbag2"].get("serialized_metadata", "")) or {}
            except yaml.YAMLError:
                pass
        return f

    def _read_summary(self, f: _File) -> None:
        """Load schemas, channels, chunk index, Statistics and metadata from the summary; Corrupt if unusable.

        The library reads the summary (``get_summary``). Checked here, because it does not check them:
        the closing magic, the footer's bounds, the summary CRC, and that the indexes point at records."""
        mm, size = f.mm, f.size
        if size < len(MAGIC) * 2 + FOOTER_SIZE or mm[size - len(MAGIC):] != MAGIC:
            raise Corrupt("no closing magic (file not finished or cut short)")
        fp = size - len(MAGIC) - FOOTER_SIZE
        footer = _record_or_none(mm, fp, size - len(MAGIC))
        if not isinstance(footer, Footer):
            raise Corrupt("no footer record")
        if footer.summary_start == 0:
            raise Corrupt("no summary section")
        if not len(MAGIC) <= footer.summary_start <= fp:
            raise Corrupt("footer points outside the file")
        crc_ok = not footer.summary_crc or zlib.crc32(mm[footer.summary_start:fp + 1 + 8 + 16]) == footer.summary_crc
        try:
            with open(f.path, "rb") as fh:
                summary = make_reader(fh).get_summary()
        except Exception as exc:  # noqa: BLE001 - a damaged summary raises whatever its parse meets
            raise Corrupt(f"unreadable summary ({type(exc).__name__})" if crc_ok else "summary CRC mismatch") from exc
        if summary is None:
            raise Corrupt("no summary section")
        if not crc_ok:
            raise _DamagedSummary(dict(summary.schemas), dict(summary.channels))
        f.schemas, f.channels = dict(summary.schemas), dict(summary.channels)
        stats = summary.statistics
        if stats is not None and stats.message_count > 0 and not summary.chunk_indexes:
            raise Corrupt("unchunked")  # messages outside chunks: only a scan finds them
        f.segments = [_Segment(ci.chunk_start_offset, ci.message_start_time, ci.message_end_time, True,
                               frozenset(ci.message_index_offsets), tuple(ci.message_index_offsets.values()))
                      for ci in summary.chunk_indexes]
        for ci in summary.chunk_indexes:
            hdr = chunk_header(mm, ci.chunk_start_offset, size)
            chunk_end = ci.chunk_start_offset + ci.chunk_length
            if hdr is None or chunk_end > size or hdr.records_pos + hdr.records_len != chunk_end:
                raise _StaleIndex(f"the chunk index points at no chunk (byte {ci.chunk_start_offset})")
        for mi in summary.metadata_indexes:
            record = _record_or_none(mm, mi.offset, fp)
            if not isinstance(record, Metadata):
                raise _StaleIndex("the metadata index points at no metadata record")
            f.metadata[record.name] = record.metadata
        if stats is not None:
            f.counts = dict(stats.channel_message_counts)
            f.time_range = (stats.message_start_time, stats.message_end_time)

    def _scan_linear(self, f: _File) -> None:
        """Walk the data section by record headers, resynchronising on the next chunk after garbage."""
        mm, size, pos = f.mm, f.size, len(MAGIC)
        while pos < size:
            if size - pos < 9:
                self._problem(self._open_skipped, "truncated_record",
                              f"{f.path}: the file ends inside a record header at byte {pos}")
                return
            op = mm[pos]
            length = int.from_bytes(mm[pos + 1:pos + 9], "little")
            end = pos + 9 + length
            if op == Opcode.CHUNK:
                hdr = chunk_header(mm, pos, size)
                if hdr is not None:
                    f.segments.append(_Segment(pos, hdr.start, hdr.end, True))
                    if end >= size:
                        return  # the last chunk (if cut short, it is salvaged when loaded)
                    pos = end
                    continue
                if size - pos < CHUNK_HEADER_MAX and length < (1 << 40):
                    self._problem(self._open_skipped, "truncated_record",
                                  f"{f.path}: the file ends inside a chunk header at byte {pos}")
                    return
                # else: not a chunk after all (damaged header or garbage) -> resynchronise below
            elif is_opcode(op) and end <= size:
                try:
                    if self._scan_record(f, pos, end):
                        return  # DataEnd or Footer: what follows is the summary we could not use
                    pos = end
                    continue
                except Corrupt:
                    pass
            elif is_opcode(op) and length < (1 << 40):
                self._problem(self._open_skipped, "truncated_record",
                              f"{f.path}: the file ends inside a record at byte {pos} (cut short)")
                return
            nxt = self._resync(mm, pos + 1, size)
            n = (size if nxt is None else nxt) - pos
            self._problem(self._open_skipped, "garbage_bytes", f"{f.path}: {n} unreadable bytes at byte {pos} "
                          + ("skipped" if nxt is not None else "(nothing readable after them)"), count=n)
            if nxt is None:
                return
            pos = nxt

    def _count_unfound_chunks(self, f: _File, indexed: list[_Segment]) -> None:
        """Count as lost the indexed chunks the scan did not find, where their message index is intact.

        An intact message index at the summary's offset shows the data was not shifted, so the chunk
        there really is damaged; its index records tell how many messages it held."""
        found = {s.offset for s in f.segments}
        for seg in indexed:
            if seg.offset not in found and _has_message_index(f, seg):
                self._drop_chunk(f, seg, f"{f.path}: chunk at byte {seg.offset} is corrupt (damaged header)",
                                 self._open_skipped)

    @staticmethod
    def _scan_record(f: _File, pos: int, end: int) -> bool:
        """Take what a record outside chunks offers; True at the end of the data section."""
        op, record, _ = read_record(f.mm, pos, end, decode=_SCANNED)
        if f.take_definition(record):
            return False
        if isinstance(record, Message):
            f.segments.append(_Segment(pos, record.log_time, record.log_time, False))
        elif isinstance(record, Metadata):
            f.metadata[record.name] = record.metadata
        return op in (Opcode.DATA_END, Opcode.FOOTER)

    @staticmethod
    def _resync(mm: Any, pos: int, size: int) -> int | None:
        """Offset of the next plausible chunk header, else of the DataEnd record, else None."""
        p = pos
        while (p := mm.find(b"\x06", p)) >= 0:
            if chunk_header(mm, p, size) is not None:
                return p
            p += 1
        data_end = mm.find(DATA_END_HEADER, pos)
        return data_end if data_end >= 0 else None

    # -- loading ---------------------------------------------------------------------------------

    def _load(self, f: _File, seg: _Segment, skipped: Counter[str]) -> Iterator[tuple[int, int, int, bytes]]:
        """Yield (channel_id, log_time, publish_time, data) of one segment; damage is counted, not raised."""
        mm, size = f.mm, f.size
        where = f"{f.path}: chunk at byte {seg.offset}"
        if not seg.is_chunk:
            record = _record_or_none(mm, seg.offset, size)
            if isinstance(record, Message):
                yield record.channel_id, record.log_time, record.publish_time, record.data
            else:
                self._problem(skipped, "corrupt_chunk", f"{f.path}: the message record at byte {seg.offset} is corrupt")
            return
        hdr = chunk_header(mm, seg.offset, size)
        if hdr is None:
            self._drop_chunk(f, seg, f"{where} is corrupt (damaged header)", skipped)
            return
        truncated = hdr.records_pos + hdr.records_len > size
        try:
            data = chunk_records(hdr, mm[hdr.records_pos:min(size, hdr.records_pos + hdr.records_len)], truncated,
                                 self.limits.max_decompressed_bytes)
        except DecompressionLimit as exc:
            self._drop_chunk(f, seg, f"{where} refused: it {exc}", skipped, "decompression_limit")
            return
        except Exception as exc:  # noqa: BLE001 - zstd/lz4 and the CRC check raise their own error types
            if truncated:
                self._problem(skipped, "truncated_chunk", f"{where} is cut short by the end of the file and "
                              f"its readable part does not decompress ({clip_repr(exc)})")
            else:
                self._drop_chunk(f, seg, f"{where} is corrupt (CRC, size or decompression: {clip_repr(exc)})",
                                 skipped)
            return
        if truncated:
            self._problem(skipped, "truncated_chunk",
                          f"{where} is cut short by the end of the file; reading its complete messages")
        pos, n = 0, len(data)
        while pos < n:
            try:
                _, record, end = read_record(data, pos, n)
            except Corrupt:
                break
            if isinstance(record, Message):
                yield record.channel_id, record.log_time, record.publish_time, record.data
            else:
                f.take_definition(record)
            pos = end
        if pos < n and not truncated:
            self._problem(skipped, "corrupt_chunk", f"{where} is corrupt (malformed records after byte {pos})")

    def _drop_chunk(self, f: _File, seg: _Segment, detail: str, skipped: Counter[str],
                    reason: str = "corrupt_chunk") -> None:
        lost = 0
        for off in seg.index_offsets:  # the chunk's message index records sit after it, outside it
            index = _message_index(f, off)
            lost += len(index.records) if index is not None else 0
        self._problem(skipped, reason, detail + (f"; {lost} messages lost" if lost else "; skipped"))
        if lost:
            skipped["lost_messages"] += lost

    # -- iteration -------------------------------------------------------------------------------

    def _adopt_unverified(self, f: _File, cid: int) -> None:
        if f.adopt_unverified(cid):
            self._problem(None, "unverified_definition", f"{f.path}: channel {cid} "
                          f"({clip_repr(f.channels[cid].topic)}) is defined only by the summary that failed its "
                          "CRC; using that definition")

    def _resolve(self, f: _File, cid: int, skipped: Counter[str]) -> tuple[str, str] | None:
        self._adopt_unverified(f, cid)
        ch = f.channels.get(cid)
        if ch is None:
            self._problem(skipped, "unknown_channel", f"{f.path}: a message on unknown channel {cid} skipped")
            return None
        schema = f.schemas.get(ch.schema_id)
        if schema is None:
            self._problem(skipped, "unknown_schema", f"{f.path}: {clip_repr(ch.topic)} has no schema; message skipped")
            return None
        if ch.message_encoding != "cdr":
            self._problem(skipped, "unsupported_encoding",
                          f"{f.path}: {clip_repr(ch.topic)} is {clip_repr(ch.message_encoding)}, not cdr; "
                          "message skipped")
            return None
        return ch.topic, schema.name

    def raw_messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                     end_ns: int | None = None) -> Iterator[RawMessage]:
        """Recorded CDR messages in log-time order with ``start_ns <= log_time < end_ns``."""
        skipped = self.skipped = Counter(self._open_skipped)
        wanted = None if topics is None else set(topics)
        lo = 0 if start_ns is None else int(start_ns)
        hi = 1 << 64 if end_ns is None else int(end_ns)
        segs: list[tuple[int, int, int, _Segment]] = []
        for fi, f in enumerate(self._files):
            ids = ({c.id for c in f.channels.values() if c.topic in wanted}
                   if wanted is not None and f.indexed and f.channels else None)
            for s in f.segments:
                if s.end < lo or s.start >= hi:
                    continue
                if ids is not None and s.channels is not None and not ids & s.channels:
                    continue
                segs.append((s.start, fi, s.offset, s))
        segs.sort(key=lambda x: x[:3])
        # k-way merge: a message is yielded once every segment that may hold an earlier one is loaded
        heap: list[tuple[int, int, int, int, int, bytes]] = []
        order = itertools.count()
        i = 0
        try:
            while True:
                if i < len(segs) and (not heap or segs[i][0] <= heap[0][0]):
                    _, fi, _, seg = segs[i]
                    i += 1
                    for cid, t, pt, data in self._load(self._files[fi], seg, skipped):
                        if lo <= t < hi:
                            heapq.heappush(heap, (t, next(order), fi, cid, pt, data))
                    continue
                if not heap:
                    return
                t, _, fi, cid, pt, data = heapq.heappop(heap)
                resolved = self._resolve(self._files[fi], cid, skipped)
                if resolved is None or (wanted is not None and resolved[0] not in wanted):
                    continue
                yield RawMessage(resolved[0], resolved[1], t, pt, data)
        finally:
            if skipped:
                log.warning("%s: skipped %s", self.path, dict(skipped))

    def schema_text(self, type_name: str) -> tuple[str, str]:
        """(schema encoding, definition text) the bag records for a type; ('', '') when it has none."""
        for f in self._files:
            for schema in f.schemas.values():
                if schema.name == type_name:
                    return schema.encoding, schema.data.decode("utf-8", "replace")
        return "", ""

    # -- summary information ---------------------------------------------------------------------

    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Topics with type, message count and recorded QoS (one pass over the data without a summary)."""
        if self._topics is None:
            counts: Counter[tuple[int, int]] = Counter()
            if all(f.indexed and f.counts is not None for f in self._files):
                for fi, f in enumerate(self._files):
                    for cid, n in (f.counts or {}).items():
                        counts[fi, cid] += n
            else:
                scratch: Counter[str] = Counter()
                for fi, f in enumerate(self._files):
                    for s in f.segments:
                        for cid, *_ in self._load(f, s, scratch):
                            counts[fi, cid] += 1
                for fi, cid in counts:
                    self._adopt_unverified(self._files[fi], cid)
            out: dict[str, TopicInfo] = {}
            for fi, f in enumerate(self._files):
                for cid, ch in f.channels.items():
                    schema = f.schemas.get(ch.schema_id)
                    prev = out.get(ch.topic)
                    out[ch.topic] = TopicInfo(
                        ch.topic, schema.name if schema else "", counts[fi, cid] + (prev.count if prev else 0),
                        prev.qos if prev else _parse_qos(ch.metadata.get("offered_qos_profiles", "")),
                        ch.metadata.get("topic_type_hash", ""), ch.message_encoding)
            self._topics = out
        return self._topics

    @property
    def time_range_ns(self) -> tuple[int, int] | None:
        """(first, last) log time, from Statistics or chunk headers; None for an empty bag."""
        ranges: list[tuple[int, int]] = []
        for f in self._files:
            if f.indexed and f.time_range is not None:
                if sum((f.counts or {}).values()):
                    ranges.append(f.time_range)
            else:
                ranges += [(s.start, s.end) for s in f.segments]
        if not ranges:
            return None
        return min(r[0] for r in ranges), max(r[1] for r in ranges)

    @property
    def used_index(self) -> bool:
        """True when every file was read through its summary/index (False: linear scan)."""
        return all(f.indexed for f in self._files)

    @property
    def files(self) -> list[Path]:
        return [f.path for f in self._files]

    def close(self) -> None:
        for f in self._files:
            if isinstance(f.mm, mmap.mmap) and not f.mm.closed:
                f.mm.close()
