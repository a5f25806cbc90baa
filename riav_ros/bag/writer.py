"""BagWriter, and the atexit hook that finishes writers still open, so no Python exit path leaves an unindexed file."""
from __future__ import annotations

import atexit
import contextlib
import logging
import os
import threading
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import yaml
from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer
from rclpy.qos import QoSProfile
from rclpy.serialization import serialize_message

from riav_core.text import clip_repr

from riav_ros.bag.output_safety import bag_files, check_bag_output, write_atomically
from riav_ros.bag.qos import _dump_qos, qos_to_dicts
from riav_ros.bag.schema import message_class, message_definition, normalize_type_name, type_hash

log = logging.getLogger("riav_ros.bag")  # the package's one documented logger

LIBRARY = "riav_ros.bag/0.1"
ROS_DISTRO = "jazzy"
METADATA_VERSION = 9

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE,
                "": CompressionType.NONE}
_OPEN_WRITERS: "weakref.WeakSet[BagWriter]" = weakref.WeakSet()


@atexit.register
def _finish_open_writers() -> None:
    """Finish every writer still open at interpreter exit, so no exit path leaves an unindexed file."""
    for writer in list(_OPEN_WRITERS):
        try:
            writer.close()
        except Exception as exc:  # noqa: BLE001 - best effort at exit
            log.warning("could not finish %s at exit: %s", writer.path, exc)


class BagWriteError(OSError):
    """Writing the bag file failed (disk full, file too large, I/O error): the writer takes no more messages.

    ``close()`` still ends the file after the last chunk written whole, so everything before the failure
    stays readable; ``kept_messages`` is then the number of messages the file holds.
    """

    def __init__(self, path: Path, cause: OSError) -> None:
        super().__init__(cause.errno, cause.strerror or str(cause), str(path))
        self.cause = cause
        self.kept_messages = 0

    def __str__(self) -> str:
        return f"could not write {self.filename}: {self.strerror}"


class _UnbufferedFile:
    """The bag file as the mcap Writer sees it: every write goes to the OS at once.

    A buffered file could fail on a later call while holding bytes taken for written; here each Writer call
    that returns has put whole records on disk, so ``position`` after it is a record boundary to cut back to.
    """

    def __init__(self, path: Path) -> None:
        self.raw = open(path, "xb", buffering=0)  # exclusive: never clobber a file that appeared meanwhile
        self.position = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data).cast("B")
        while view:
            written = self.raw.write(view)
            self.position += written
            view = view[written:]
        return len(data)

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        """Nothing is buffered here; durability is BagWriter.flush's fsync."""

    def fileno(self) -> int:
        return self.raw.fileno()

    def cut(self, size: int) -> None:
        """Drop everything after ``size`` bytes (what a failed write left half done)."""
        os.ftruncate(self.raw.fileno(), size)
        self.raw.seek(size)
        self.position = size

    def close(self) -> None:
        self.raw.close()


@dataclass
class _WTopic:
    name: str
    type: str
    msg_class: type | None
    channel_id: int
    qos: list[dict]
    hash: str
    count: int = 0


class BagWriter:
    """Writes one rosbag2-compatible MCAP: a bag directory (``ros2 bag record`` layout) or a bare file.

    ``bare_file=None`` picks a bare file when ``path`` ends in '.mcap'. An existing output is refused
    unless ``overwrite=True``, which replaces only the files this writer writes (``bag_files``); an
    existing empty directory is fine, one holding other files is refused (see output_safety).
    ``close()`` (also run by ``with``, at exit and on garbage collection) finishes the file and is
    idempotent. Thread-safe.

    Crash safety: messages wait in an open chunk (at most ``chunk_size`` bytes) until it is closed. A
    chunk is closed, written and fsynced by ``flush()``, and by the first write that finds its oldest
    message ``flush_period_s`` old, so after a kill -9 or a power cut the file holds every message
    flushed before it, in complete chunks that streaming readers (and BagReader) read without a summary.
    """

    def __init__(self, path: str | os.PathLike, bare_file: bool | None = None, compression: str = "zstd",
                 overwrite: bool = False, chunk_size: int = 4 << 20, flush_period_s: float = 1.0) -> None:
        self.path = Path(path)
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', not {compression!r}")
        if not flush_period_s >= 0:
            raise ValueError(f"flush_period_s must be >= 0 seconds, not {flush_period_s!r}")
        self.bare_file = self.path.suffix == ".mcap" if bare_file is None else bool(bare_file)
        self.mcap_path = bag_files(self.path, self.bare_file)[0]
        self._prepare_output(overwrite)
        self.flush_period_s = float(flush_period_s)
        self._unflushed_since: float | None = None  # monotonic time of the oldest message not yet flushed
        self._lock = threading.RLock()
        self._closed = False
        self._file = _UnbufferedFile(self.mcap_path)
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression])
            self._writer.start(profile="ros2", library=LIBRARY)
        except BaseException:
            self._file.close()
            raise
        self._topics: dict[str, _WTopic] = {}
        self._schemas: dict[str, int] = {}
        self._t_min: int | None = None
        self._t_max: int | None = None
        self.message_count = 0
        #: The first failed write of the file; from then on every call raises it and close() cuts back to _kept.
        self.error: BagWriteError | None = None
        self._kept = self._on_disk()
        _OPEN_WRITERS.add(self)

    def _prepare_output(self, overwrite: bool) -> None:
        """Refuse an unsafe output; with overwrite, remove this writer's own files of an earlier run."""
        check_bag_output(self.path, self.bare_file, overwrite)
        for own in bag_files(self.path, self.bare_file):
            if os.path.lexists(own):
                own.unlink()  # a symlink is removed, never followed
        (self.path.parent if self.bare_file else self.path).mkdir(parents=True, exist_ok=True)

    # -- topics and messages ---------------------------------------------------------------------

    def add_topic(self, topic: str, msg_type: str | type,
                  qos: QoSProfile | dict | Sequence[QoSProfile | dict] | str | None = None,
                  schema: tuple[str, str] | None = None, topic_type_hash: str | None = None) -> None:
        """Declare a topic; ``qos`` is what the publisher offered (default: rclpy's default profile).

        ``schema`` = (encoding, definition text) to record instead of the installed definition, and
        ``topic_type_hash`` the hash to record: for copying a bag's topic as it was recorded
        (``BagReader.schema_text``, ``TopicInfo.type_hash``), also of a type that is not installed (tf2_msgs).
        """
        type_name = normalize_type_name(msg_type)
        with self._lock:
            self._check_open()
            known = self._topics.get(topic)
            if known is not None:
                if known.type != type_name:
                    raise ValueError(f"topic {clip_repr(topic)} already has type {clip_repr(known.type)}, "
                                     f"not {clip_repr(type_name)}")
                return
            profiles = qos_to_dicts(qos)
            thash = topic_type_hash or type_hash(type_name)
            with self._writing():  # schemas and channels go into the open chunk, which they may fill
                if type_name not in self._schemas:
                    encoding, text = schema if schema and schema[1] else ("ros2msg", message_definition(type_name))
                    self._schemas[type_name] = self._writer.register_schema(
                        name=type_name, encoding=encoding, data=text.encode("utf-8"))
                cid = self._writer.register_channel(
                    topic=topic, message_encoding="cdr", schema_id=self._schemas[type_name],
                    metadata={"offered_qos_profiles": _dump_qos(profiles), "topic_type_hash": thash})
            cls = msg_type if isinstance(msg_type, type) else message_class(type_name)
            self._topics[topic] = _WTopic(topic, type_name, cls, cid, profiles, thash)

    def write(self, topic: str, msg: Any, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append a message (rclpy object, or CDR ``bytes`` as received by a raw subscription)."""
        raw = isinstance(msg, (bytes, bytearray, memoryview))
        with self._lock:
            self._check_open()
            t = self._topics.get(topic)
            if t is None:
                if raw:
                    raise KeyError(f"add_topic({clip_repr(topic)}, type) before writing raw CDR bytes to it")
                self.add_topic(topic, type(msg))
                t = self._topics[topic]
            if raw:
                data = bytes(msg)
            else:
                if t.msg_class is not None and not isinstance(msg, t.msg_class):
                    raise TypeError(f"topic {clip_repr(topic)} has type {clip_repr(t.type)}, got {type(msg).__name__}")
                data = serialize_message(msg)
            log_time = int(log_time_ns)
            if log_time < 0:
                raise ValueError(f"log_time_ns must be >= 0, got {log_time}")
            t.count += 1
            self.message_count += 1
            self._t_min = log_time if self._t_min is None else min(self._t_min, log_time)
            self._t_max = log_time if self._t_max is None else max(self._t_max, log_time)
            with self._writing():  # a full chunk is written out here, this message included
                self._writer.add_message(channel_id=t.channel_id, log_time=log_time, data=data,
                                         publish_time=log_time if publish_time_ns is None else int(publish_time_ns),
                                         sequence=(t.count - 1) & 0xFFFFFFFF)
            now = time.monotonic()
            if self._unflushed_since is None:
                self._unflushed_since = now
            elif now - self._unflushed_since >= self.flush_period_s:
                self.flush()

    def flush(self) -> None:
        """Close the open chunk, write it and fsync the file: what was written survives a kill -9 from now on."""
        with self._lock:
            self._check_open()
            if self._unflushed_since is None:
                return
            with self._writing():
                self._writer.flush()
                os.fsync(self._file.fileno())
            self._unflushed_since = None

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"BagWriter for {self.path} is closed")
        if self.error is not None:
            raise self.error

    # -- write failures --------------------------------------------------------------------------

    def _on_disk(self) -> tuple[int, int, dict[str, int], int | None, int | None]:
        """(file size, messages, per-topic counts, first and last log time) of what the file holds whole."""
        return (self._file.position, self.message_count, {n: t.count for n, t in self._topics.items()},
                self._t_min, self._t_max)

    @contextlib.contextmanager
    def _writing(self) -> Iterator[None]:
        """One Writer call: a failure of the file makes the writer failed; a call that wrote has put every
        message added so far on disk (chunks are written whole, with the messages, schemas and channels
        waiting in them), so the file up to here is kept."""
        before = self._file.position
        try:
            yield
        except OSError as exc:
            self.error = BagWriteError(self.mcap_path, exc)
            raise self.error from exc
        if self._file.position != before:
            self._kept = self._on_disk()

    def _end_after_failure(self) -> None:
        """Cut the file back to its last whole chunk and end it there with DataEnd, a Footer without summary and
        the closing magic, so every MCAP reader reads what precedes (linearly). If even that cannot be
        written, the file ends at the cut: streaming readers and BagReader read it up to there."""
        size, self.message_count, counts, self._t_min, self._t_max = self._kept
        for name, topic in self._topics.items():
            topic.count = counts.get(name, 0)
        self._topics = {name: topic for name, topic in self._topics.items() if name in counts}
        self.error.kept_messages = self.message_count
        self._file.cut(size)
        ending = RecordBuilder()
        DataEnd(data_section_crc=0).write(ending)
        Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(ending)
        try:
            self._file.write(ending.end() + MCAP0_MAGIC)
            os.fsync(self._file.fileno())
        except OSError:
            self._file.cut(size)

    # -- finishing -------------------------------------------------------------------------------

    def _metadata(self) -> dict[str, Any]:
        """The rosbag2 BagMetadata (v9) fields, in rosbag2's order."""
        start = self._t_min or 0
        duration = (self._t_max - self._t_min) if self._t_min is not None else 0
        name = self.mcap_path.name
        return {
            "version": METADATA_VERSION, "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration}, "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self.message_count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": t.name, "type": t.type, "serialization_format": "cdr",
                                    "offered_qos_profiles": t.qos, "type_description_hash": t.hash},
                 "message_count": t.count} for t in self._topics.values()],
            "compression_format": "", "compression_mode": "",
            "relative_file_paths": [name],
            "files": [{"path": name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": self.message_count}],
            "custom_data": None, "ros_distro": ROS_DISTRO,
        }

    def close(self) -> None:
        """Finish the file (metadata record, summary, indexes, Statistics) and metadata.yaml. Idempotent.

        After a write failure (``error``) the file is ended after its last whole chunk instead (see
        ``_end_after_failure``), metadata.yaml counts what it holds, and ``error`` is raised."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            _OPEN_WRITERS.discard(self)
            try:
                if self.error is None:
                    try:
                        with self._writing():
                            self._writer.flush()  # the open chunk first: kept even if the summary cannot be
                        with self._writing():
                            body = yaml.safe_dump(self._metadata(), sort_keys=False, default_flow_style=False)
                            self._writer.add_metadata("rosbag2", {"serialized_metadata": body})
                            self._writer.finish()
                    except BagWriteError:
                        pass  # ended below, after the last whole chunk
                if self.error is not None:
                    self._end_after_failure()
            finally:
                self._file.close()
            if not self.bare_file:
                text = yaml.safe_dump({"rosbag2_bagfile_information": self._metadata()}, sort_keys=False,
                                      default_flow_style=False)
                try:
                    write_atomically(self.path / "metadata.yaml", text.encode("utf-8"), overwrite=True)
                except OSError as exc:
                    if self.error is None:
                        raise
                    log.warning("%s: metadata.yaml not written either (%s); readers scan the .mcap", self.path, exc)
            if self.error is not None:
                raise self.error

    @property
    def topic_counts(self) -> dict[str, int]:
        """Messages written per topic (after a failed write and close: those the file holds)."""
        with self._lock:
            return {name: topic.count for name, topic in self._topics.items()}

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            try:
                self.close()
            except Exception:  # noqa: BLE001 - never raise from a finaliser
                pass
