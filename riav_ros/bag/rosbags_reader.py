"""RosbagsReader: rosbag2 sqlite3 bags (``.db3`` + ``metadata.yaml``) read with rosbags, behind BagReader's interface.

Why rosbags and not the MCAP code: sqlite3 was rosbag2's default storage before Jazzy, and rosbags reads
it (also zstd file/message compression) without a ROS install. ``open_bag(path)`` (riav_ros.bag.opening)
returns one of these for a sqlite3 bag, so riav-replay, riav-eval and riav-bag-play take either storage
unchanged. MCAP bags stay with BagReader, whose salvage of damaged files rosbags does not have.

A database that fails while being read ends the pass; it is counted as ``corrupt_storage`` in
``skipped``, not raised.

Compressed bags stay within ``BagLimits.max_decompressed_bytes``: per-message zstd is decompressed here, each
message with a bounded output (one over the budget is counted as ``decompression_limit``, one that does
not decompress as ``corrupt_message``, and the next is read); a per-file zstd bag is measured by a bounded
streaming pass before rosbags unpacks it into a temporary directory, and a file over the budget refuses the
bag (BagError). A path with ``?``, ``#`` or ``%`` is refused: rosbags opens the database through an SQLite
``file:`` URI, in which these characters start a query, a fragment or an escape and would open another file.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any, Iterable, Iterator

import yaml
import zstandard
from rosbags.interfaces import MessageDefinitionFormat
from rosbags.rosbag2 import Reader, ReaderError

from riav_core.text import clip_repr

from riav_ros.bag.limits import BagLimits
from riav_ros.bag.mcap_records import DecompressionLimit, bounded_decompress
from riav_ros.bag.qos import qos_to_dicts
from riav_ros.bag.reader_base import BagError, BagReaderBase, RawMessage, TopicInfo, log

__all__ = ["RosbagsReader"]

_URI_CHARACTERS = "?#%"  # special in the SQLite file: URI that rosbags builds from the path
_READ_BLOCK = 4 << 20


def _qos_dict(qos: Any) -> dict[str, Any]:
    """rosbags' Qos tuple -> the v9-style dict TopicInfo.qos holds."""
    def duration(t: Any) -> dict[str, int]:
        return {"sec": int(t.sec), "nsec": int(t.nsec)}
    return {"history": qos.history.name.lower(), "depth": int(qos.depth),
            "reliability": qos.reliability.name.lower(), "durability": qos.durability.name.lower(),
            "deadline": duration(qos.deadline), "lifespan": duration(qos.lifespan),
            "liveliness": qos.liveliness.name.lower(),
            "liveliness_lease_duration": duration(qos.liveliness_lease_duration),
            "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions)}


def _refuse_uri_characters(paths: list[Path]) -> None:
    """BagError for a path that rosbags' ``file:{path}?immutable=1`` URI would misread."""
    for path in paths:
        bad = sorted({c for c in str(path) if c in _URI_CHARACTERS})
        if bad:
            raise BagError(f"cannot open the sqlite3 bag at {clip_repr(str(path), 200)}: its path contains "
                           f"{' '.join(bad)}, which SQLite's file: URI (used by rosbags) reads as a query, "
                           "fragment or escape, so another file would be opened; rename it or link it under "
                           "a name without them")


def _check_file_compression(paths: list[Path], limit: int) -> None:
    """BagError if a per-file zstd storage decompresses to more than ``limit`` bytes (nothing is kept)."""
    for path in paths:
        total = 0
        try:
            with open(path, "rb") as fh:
                reader = zstandard.ZstdDecompressor().stream_reader(fh, read_across_frames=True)
                while total <= limit and (block := reader.read(_READ_BLOCK)):
                    total += len(block)
        except (OSError, zstandard.ZstdError) as exc:
            raise BagError(f"cannot decompress {path}: {clip_repr(exc)}") from None
        if total > limit:
            raise BagError(f"{path} (zstd file compression) refused: it {DecompressionLimit(limit)}")


class RosbagsReader(BagReaderBase):
    """A sqlite3 bag (directory with metadata.yaml, or one ``.db3`` file); the interface is BagReader's."""

    def __init__(self, path: Any, limits: BagLimits | None = None) -> None:
        super().__init__(path, limits)
        target = self.path
        if target.is_dir() and not (target / "metadata.yaml").is_file():
            dbs = sorted(target.glob("*.db3"))
            if len(dbs) != 1:
                raise BagError(f"{target} has {len(dbs)} .db3 files and no metadata.yaml; pass one .db3 file")
            target = dbs[0]
        self._target = target
        if target.is_dir():
            try:
                self.metadata = yaml.safe_load((target / "metadata.yaml").read_text(encoding="utf-8")
                                               )["rosbag2_bagfile_information"]
            except Exception:  # noqa: BLE001 - rosbags reads it too, and reports what is wrong with it
                self.metadata = {}
        _refuse_uri_characters([target, *self.files])
        self._compression = str(self.metadata.get("compression_mode", "") or "").lower()
        if self._compression == "file":
            _check_file_compression(self.files, self.limits.max_decompressed_bytes)
        try:
            self._reader = Reader(target)
            self._reader.open()
        except (ReaderError, OSError, KeyError, ValueError) as exc:
            raise BagError(f"cannot open the sqlite3 bag {self.path}: {clip_repr(exc, 300)}") from None
        if self._compression == "message":  # rosbags then yields the stored bytes; _decompress bounds them
            storage = self._reader.storage
            storage.metadata = storage.metadata._replace(compression_mode=None)

    # -- iteration -------------------------------------------------------------------------------

    def raw_messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                     end_ns: int | None = None) -> Iterator[RawMessage]:
        """Recorded CDR messages in log-time order with ``start_ns <= log_time < end_ns``."""
        skipped = self.skipped = Counter()
        wanted = None if topics is None else set(topics)
        connections = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        if not connections:
            return
        try:
            for conn, t_ns, data in self._reader.messages(connections, start_ns, end_ns):
                raw = RawMessage(conn.topic, conn.msgtype, int(t_ns), int(t_ns), bytes(data))
                if self._compression == "message":
                    raw = self._decompress(raw, skipped)
                if raw is not None:
                    yield raw
        except Exception as exc:  # noqa: BLE001 - apsw/zstd raise their own types for a damaged database
            self._problem(skipped, "corrupt_storage", f"{self.path}: reading stopped ({clip_repr(exc, 200)})")
        finally:
            if skipped:
                log.warning("%s: skipped %s", self.path, dict(skipped))

    def _decompress(self, raw: RawMessage, skipped: Counter[str]) -> RawMessage | None:
        """A per-message zstd message decompressed within the budget; None (counted) when it cannot be."""
        limit = self.limits.max_decompressed_bytes
        where = f"{self.path}: the {clip_repr(raw.type)} message on {clip_repr(raw.topic)} at {raw.log_time_ns} ns"
        try:
            data, more = bounded_decompress("zstd", raw.data, limit)
        except zstandard.ZstdError as exc:
            self._problem(skipped, "corrupt_message", f"{where} does not decompress ({clip_repr(exc)}); skipped")
            return None
        if more:
            self._problem(skipped, "decompression_limit",
                          f"{where} refused: it {DecompressionLimit(limit)}")
            return None
        return raw._replace(data=data)

    def schema_text(self, type_name: str) -> tuple[str, str]:
        for conn in self._reader.connections:
            if conn.msgtype == type_name and conn.msgdef.format != MessageDefinitionFormat.NONE:
                encoding = "ros2msg" if conn.msgdef.format == MessageDefinitionFormat.MSG else "ros2idl"
                return encoding, conn.msgdef.data
        return "", ""

    # -- summary information ---------------------------------------------------------------------

    @property
    def topics(self) -> dict[str, TopicInfo]:
        if self._topics is None:
            out: dict[str, TopicInfo] = {}
            for conn in self._reader.connections:
                prev = out.get(conn.topic)
                qos = prev.qos if prev else qos_to_dicts([_qos_dict(q) for q in conn.ext.offered_qos_profiles])
                out[conn.topic] = TopicInfo(conn.topic, conn.msgtype, conn.msgcount + (prev.count if prev else 0),
                                            qos, conn.digest, conn.ext.serialization_format)
            self._topics = out
        return self._topics

    @property
    def time_range_ns(self) -> tuple[int, int] | None:
        if not self._reader.message_count:
            return None
        return self._reader.start_time, self._reader.end_time - 1  # rosbags' end_time is one past the last

    @property
    def used_index(self) -> bool:
        return True

    @property
    def files(self) -> list[Path]:
        if self._target.is_file():
            return [self._target]
        return [self._target / Path(f).name for f in self.metadata.get("relative_file_paths", [])]

    def close(self) -> None:
        if getattr(self, "_reader", None) is not None and self._reader.is_open:
            self._reader.close()
