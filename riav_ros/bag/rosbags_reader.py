"""RosbagsReader: rosbag2 sqlite3 bags (``.db3`` + ``metadata.yaml``) read with rosbags, behind BagReader's interface.

Why rosbags and not the MCAP code: sqlite3 was rosbag2's default storage before Jazzy, and rosbags reads
it (also zstd file/message compression) without a ROS install. ``BagReader(path)`` returns one of these
for a sqlite3 bag, so riav-replay, riav-eval and riav-bag-play take either storage unchanged. MCAP bags
stay with BagReader, whose salvage of damaged files rosbags does not have.

A database that fails while being read ends the pass; it is counted as ``corrupt_storage`` in
``skipped``, not raised.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any, Iterable, Iterator

import yaml
from rosbags.interfaces import MessageDefinitionFormat
from rosbags.rosbag2 import Reader, ReaderError

from .qos import qos_to_dicts
from .reader import BagError, BagReader, RawMessage, TopicInfo, log

__all__ = ["RosbagsReader", "is_sqlite3_bag"]

_SQLITE_MAGIC = b"SQLite format 3\x00"


def _is_sqlite_file(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            return fh.read(len(_SQLITE_MAGIC)) == _SQLITE_MAGIC
    except OSError:
        return False


def is_sqlite3_bag(path: Path) -> bool:
    """A ``.db3`` file, or a bag directory whose metadata.yaml names sqlite3 (or that holds only .db3 files)."""
    if path.is_file():
        return _is_sqlite_file(path)
    if not path.is_dir():
        return False
    meta = path / "metadata.yaml"
    if meta.is_file():
        try:
            info = yaml.safe_load(meta.read_text(encoding="utf-8"))["rosbag2_bagfile_information"]
            return info.get("storage_identifier") == "sqlite3"
        except Exception:  # noqa: BLE001 - an unreadable metadata.yaml is BagReader's case to report
            return False
    return not any(path.glob("*.mcap")) and any(path.glob("*.db3"))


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


class RosbagsReader(BagReader):
    """A sqlite3 bag (directory with metadata.yaml, or one ``.db3`` file); the interface is BagReader's."""

    def __init__(self, path: Any) -> None:
        self._init_state(path)
        target = self.path
        if target.is_dir() and not (target / "metadata.yaml").is_file():
            dbs = sorted(target.glob("*.db3"))
            if len(dbs) != 1:
                raise BagError(f"{target} has {len(dbs)} .db3 files and no metadata.yaml; pass one .db3 file")
            target = dbs[0]
        self._target = target
        try:
            self._reader = Reader(target)
            self._reader.open()
        except (ReaderError, OSError, KeyError, ValueError) as exc:
            raise BagError(f"cannot open the sqlite3 bag {self.path}: {exc}") from None
        if target.is_dir():
            try:
                self.metadata = yaml.safe_load((target / "metadata.yaml").read_text(encoding="utf-8")
                                               )["rosbag2_bagfile_information"]
            except Exception:  # noqa: BLE001 - rosbags has just read it; this copy is informational
                self.metadata = {}
        self.skipped = Counter()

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
                yield RawMessage(conn.topic, conn.msgtype, int(t_ns), int(t_ns), bytes(data))
        except Exception as exc:  # noqa: BLE001 - apsw/zstd raise their own types for a damaged database
            self._problem(skipped, "corrupt_storage", f"{self.path}: reading stopped ({type(exc).__name__}: "
                          f"{str(exc)[:200]})")
        finally:
            if skipped:
                log.warning("%s: skipped %s", self.path, dict(skipped))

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
