"""rosbag2-compatible MCAP bags without a ROS install: write them, read them (also damaged ones), replay them.

Writing (``ros2 bag record`` layout by default)::

    from riav_ros.bag import BagWriter
    with BagWriter('run1') as w:                         # run1/run1_0.mcap + run1/metadata.yaml
        w.add_topic('/cam/image_raw', 'sensor_msgs/msg/Image', qos=qos_profile_sensor_data)
        w.write('/cam/image_raw', image_msg, log_time_ns)   # a message, or CDR bytes as recorded
        w.write('/cam/pose', pose_msg, log_time_ns)         # add_topic is implicit for messages
    BagWriter('run1.mcap')                               # one bare file (a '.mcap' path means bare_file)
    BagWriter(path, overwrite=True)                      # replace an existing output (refused otherwise)

Reading (a bag directory with or without metadata.yaml, or a bare .mcap)::

    from riav_ros.bag import BagReader
    with BagReader('run1') as r:
        r.topics                     # {'/cam/image_raw': TopicInfo(type=..., count=..., qos=[...], ...)}
        for topic, type_name, t_ns, msg in r.messages(topics=['/cam/image_raw'], start_ns=a, end_ns=b):
            ...                      # log-time order, start_ns <= t_ns < end_ns, rclpy message objects
        for raw in r.raw_messages():
            raw.data                 # the recorded CDR bytes (what a raw publisher sends)
        r.skipped                    # Counter of what the last pass could not deliver, by reason

What the files contain, and why: schemas are ``ros2msg`` with the full definition text built exactly as
rosbag2 builds it from the ``.msg`` files that the message wheels install under ``<prefix>/share``
(readers without a type store, e.g. rosbags' AnyReader, decode from that text); messages are CDR from
``rclpy.serialization``; channels carry ``offered_qos_profiles`` (rosbag2 v9 YAML) and ``topic_type_hash``;
the ``rosbag2`` metadata record and the Statistics record are what ``ros2 bag play`` of a bare file needs.

Damaged bags never raise out of iteration: a missing or inconsistent summary/index (recorder killed, file
cut short, bytes shifted) switches to a linear scan of the data section, corrupt chunks (CRC, decompression)
are dropped, garbage is skipped up to the next valid chunk, a chunk cut by the end of the file is salvaged up
to its last complete message, and messages of unknown channels/types or that fail to deserialize are
dropped. Each case is counted in ``reader.skipped`` (keys below), described in ``reader.problems`` and
logged as a warning on the ``riav_ros.bag`` logger.

``skipped`` keys: ``corrupt_chunk``, ``truncated_chunk`` (salvaged up to the cut), ``lost_messages`` (in
dropped chunks, when the index can count them), ``garbage_bytes``, ``truncated_record``,
``unknown_channel``, ``unknown_schema``, ``unsupported_encoding``, ``unknown_type``, ``deserialize_error``.

Open writers are finished at interpreter exit (atexit) and when a ``with`` block ends by an exception,
KeyboardInterrupt included. A SIGTERM only gets there if the program turns it into an exception (rclpy's
handler does: ``ExternalShutdownException`` out of ``spin``); a SIGKILLed writer leaves a file without
summary, which the reader still reads up to the last complete message.
"""
from __future__ import annotations

import atexit
import functools
import heapq
import importlib
import itertools
import json
import logging
import mmap
import os
import re
import struct
import sysconfig
import threading
import weakref
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, NamedTuple, Sequence

import yaml
from mcap.writer import CompressionType, Writer
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)
from rclpy.serialization import deserialize_message, serialize_message

try:
    import zstandard
except ImportError:  # pragma: no cover - mcap depends on it
    zstandard = None
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover - mcap depends on it
    lz4_frame = None

__all__ = ["BagWriter", "BagReader", "BagMessage", "RawMessage", "TopicInfo", "message_definition",
           "type_hash", "message_class", "normalize_type_name", "qos_to_dicts", "playback_qos"]

log = logging.getLogger(__name__)

LIBRARY = "riav_ros.bag/0.1"
ROS_DISTRO = "jazzy"
METADATA_VERSION = 9

# --------------------------------------------------------------------------------------------------
# Message types and their definitions
# --------------------------------------------------------------------------------------------------

_TYPE_RE = re.compile(r"^([A-Za-z0-9_]+)/(?:msg/)?([A-Za-z0-9_]+)$")
# rosbag2's field-type pattern (LocalMessageDefinitionSource), kept identical so the text is too.
_FIELD_TYPE_RE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
                         "int32", "uint32", "int64", "uint64", "string"})


def _split_type(type_name: str) -> tuple[str, str]:
    m = _TYPE_RE.match(type_name)
    if not m:
        raise ValueError(f"not a ROS message type name: {type_name!r} (expected 'pkg/msg/Type')")
    return m.group(1), m.group(2)


def normalize_type_name(msg_type: str | type) -> str:
    """'sensor_msgs/Image', 'sensor_msgs/msg/Image' or the class -> 'sensor_msgs/msg/Image'."""
    if isinstance(msg_type, type):
        parts = msg_type.__module__.split(".")
        if len(parts) < 2 or parts[1] != "msg":
            raise TypeError(f"{msg_type!r} is not a generated ROS message class")
        return f"{parts[0]}/msg/{msg_type.__name__}"
    pkg, name = _split_type(msg_type)
    return f"{pkg}/msg/{name}"


def _share_dirs() -> list[Path]:
    """Where '<pkg>/msg/<Type>.msg' live: every AMENT_PREFIX_PATH entry, then this interpreter's prefix."""
    dirs = [Path(p) / "share" for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    dirs.append(Path(sysconfig.get_path("data")) / "share")
    return list(dict.fromkeys(dirs))


def _interface_file(pkg: str, name: str, ext: str) -> Path | None:
    for share in _share_dirs():
        path = share / pkg / "msg" / f"{name}{ext}"
        if path.is_file():
            return path
    return None


@functools.lru_cache(maxsize=None)
def _msg_text(pkg: str, name: str) -> str:
    path = _interface_file(pkg, name, ".msg")
    if path is None:
        raise LookupError(f"no definition {pkg}/msg/{name}.msg under {[str(d) for d in _share_dirs()]}"
                          " (is the message package installed?)")
    return path.read_text(encoding="utf-8")


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """Full ``ros2msg`` schema text, byte for byte what rosbag2 (Jazzy) writes for this type.

    The root .msg text, then every dependency once, depth-first in sorted order, each as
    ``"\\n" + "=" * 80 + "\\nMSG: pkg/Type\\n" + text``.
    """
    pkg, name = _split_type(type_name)
    seen: set[str] = set()

    def expand(pkg: str, name: str) -> str:
        text = _msg_text(pkg, name)
        deps = set()
        for m in _FIELD_TYPE_RE.finditer(text):
            dep = m.group(1)
            if dep not in _PRIMITIVES:
                deps.add(dep if "/" in dep else f"{pkg}/{dep}")
        parts = [text]
        for dep in sorted(deps):
            if dep in seen:
                continue
            seen.add(dep)
            parts.append("\n" + "=" * 80 + "\nMSG: " + dep + "\n" + expand(*_split_type(dep)))
        return "".join(parts)

    return expand(pkg, name)


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """The RIHS01 type hash rosbag2 stores as ``topic_type_hash`` (from the wheel's .json), or ''."""
    full = normalize_type_name(type_name)
    pkg, name = _split_type(full)
    path = _interface_file(pkg, name, ".json")
    if path is None:
        return ""
    try:
        hashes = json.loads(path.read_text(encoding="utf-8")).get("type_hashes", [])
        return next((h["hash_string"] for h in hashes if h.get("type_name") == full), "")
    except (ValueError, KeyError, TypeError, AttributeError):
        return ""


@functools.lru_cache(maxsize=None)
def message_class(type_name: str) -> type | None:
    """The generated rclpy class for 'pkg/msg/Type', or None when that package is not installed."""
    try:
        pkg, name = _split_type(type_name)
        return getattr(importlib.import_module(f"{pkg}.msg"), name)
    except (ValueError, ImportError, AttributeError):
        return None


# --------------------------------------------------------------------------------------------------
# QoS as rosbag2 stores it
# --------------------------------------------------------------------------------------------------

_INFINITE = {"sec": 9223372036, "nsec": 854775807}  # RMW_DURATION_INFINITE, as recorded bags show it
_POLICIES = {"history": HistoryPolicy, "reliability": ReliabilityPolicy,
             "durability": DurabilityPolicy, "liveliness": LivelinessPolicy}


def _default_qos_dict() -> dict[str, Any]:
    """What a default rclpy publisher offers (reliable, volatile, keep_last 10), durations infinite."""
    return {"history": "keep_last", "depth": 10, "reliability": "reliable", "durability": "volatile",
            "deadline": dict(_INFINITE), "lifespan": dict(_INFINITE), "liveliness": "automatic",
            "liveliness_lease_duration": dict(_INFINITE), "avoid_ros_namespace_conventions": False}


def _policy_name(kind: str, value: Any) -> str:
    """v8 bags store policies as ints, v9 as rmw strings; normalise to the v9 strings."""
    if isinstance(value, str):
        return value.lower()
    try:
        return _POLICIES[kind](int(value)).name.lower()
    except (ValueError, TypeError):
        return "unknown"


def _duration(value: Any) -> dict[str, int]:
    if hasattr(value, "nanoseconds"):
        ns = int(value.nanoseconds)
        return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}
    if isinstance(value, dict):
        return {"sec": int(value.get("sec", 0)), "nsec": int(value.get("nsec", 0))}
    return dict(_INFINITE)


def _qos_dict(q: QoSProfile | dict) -> dict[str, Any]:
    base = _default_qos_dict()

    def get(key: str) -> Any:
        return getattr(q, key) if isinstance(q, QoSProfile) else q.get(key, base[key])
    return {"history": _policy_name("history", get("history")), "depth": int(get("depth")),
            "reliability": _policy_name("reliability", get("reliability")),
            "durability": _policy_name("durability", get("durability")),
            "deadline": _duration(get("deadline")), "lifespan": _duration(get("lifespan")),
            "liveliness": _policy_name("liveliness", get("liveliness")),
            "liveliness_lease_duration": _duration(get("liveliness_lease_duration")),
            "avoid_ros_namespace_conventions": bool(get("avoid_ros_namespace_conventions"))}


def qos_to_dicts(qos: QoSProfile | dict | Sequence[QoSProfile | dict] | str | None) -> list[dict]:
    """Normalise a profile, a dict, a list of them or offered_qos_profiles YAML to v9-style dicts."""
    if qos is None:
        return [_default_qos_dict()]
    if isinstance(qos, str):
        if not qos.strip():
            return []
        loaded = yaml.safe_load(qos)
        qos = loaded if isinstance(loaded, list) else [loaded]
    if isinstance(qos, (QoSProfile, dict)):
        qos = [qos]
    return [_qos_dict(q) for q in qos]


def _dump_qos(profiles: list[dict]) -> str:
    return yaml.safe_dump(profiles, sort_keys=False, default_flow_style=False).rstrip("\n")


def _parse_qos(text: str) -> list[dict]:
    try:
        return qos_to_dicts(text)
    except (yaml.YAMLError, TypeError, ValueError, AttributeError, KeyError) as exc:
        log.warning("unreadable offered_qos_profiles (%s); playback will use the default QoS", exc)
        return []


def playback_qos(profiles: Sequence[dict]) -> QoSProfile:
    """The QoS to republish a recorded topic with (what rosbag2's player adapts to).

    Best effort if any recorded publisher was best effort (a best-effort subscriber matched them all),
    transient local only if all were; deadline/lifespan/liveliness are left at their defaults.
    Without recorded profiles: reliable, volatile, keep_last 10 (matches any subscriber).
    """
    if not profiles:
        return QoSProfile(depth=10)
    best_effort = any(p.get("reliability") == "best_effort" for p in profiles)
    latched = all(p.get("durability") == "transient_local" for p in profiles)
    depth = max(int(p.get("depth") or 0) for p in profiles) or 10  # keep_all/unknown bags record depth 0
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


# --------------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------------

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
    unless ``overwrite=True``; an existing *empty* directory is fine. ``close()`` (also run by ``with``,
    at exit and on garbage collection) finishes the file and is idempotent. Thread-safe.
    """

    def __init__(self, path: str | os.PathLike, bare_file: bool | None = None, compression: str = "zstd",
                 overwrite: bool = False, chunk_size: int = 4 << 20) -> None:
        self.path = Path(path)
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', not {compression!r}")
        self.bare_file = self.path.suffix == ".mcap" if bare_file is None else bool(bare_file)
        self.mcap_path = self.path if self.bare_file else self.path / f"{self.path.name}_0.mcap"
        self._prepare_output(overwrite)
        self._lock = threading.RLock()
        self._closed = False
        self._file = open(self.mcap_path, "xb")  # exclusive: never clobber a file that appeared meanwhile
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
        _OPEN_WRITERS.add(self)

    def _prepare_output(self, overwrite: bool) -> None:
        out = self.path
        if self.bare_file:
            if out.is_dir():
                raise IsADirectoryError(f"bag output {out} is a directory; pass a file path for a bare bag")
            if out.exists():
                if not overwrite:
                    raise FileExistsError(f"bag output {out} already exists (pass overwrite=True to replace it)")
                out.unlink()
            out.parent.mkdir(parents=True, exist_ok=True)
            return
        if out.exists() and not out.is_dir():
            raise FileExistsError(f"bag output {out} exists and is not a directory")
        if out.is_dir() and any(out.iterdir()):
            if not overwrite:
                raise FileExistsError(f"bag output {out} already exists (pass overwrite=True to replace it)")
            entries = list(out.iterdir())
            if any(not (e.is_file() and (e.suffix == ".mcap" or e.name.startswith("metadata.yaml")))
                   for e in entries):
                raise FileExistsError(f"{out} holds more than a bag (metadata.yaml, *.mcap); not deleting it")
            for e in entries:
                e.unlink()
        out.mkdir(parents=True, exist_ok=True)

    # -- topics and messages ---------------------------------------------------------------------

    def add_topic(self, topic: str, msg_type: str | type,
                  qos: QoSProfile | dict | Sequence[QoSProfile | dict] | str | None = None) -> None:
        """Declare a topic; ``qos`` is what the publisher offered (default: rclpy's default profile)."""
        type_name = normalize_type_name(msg_type)
        with self._lock:
            self._check_open()
            known = self._topics.get(topic)
            if known is not None:
                if known.type != type_name:
                    raise ValueError(f"topic {topic} already has type {known.type}, not {type_name}")
                return
            if type_name not in self._schemas:
                text = message_definition(type_name)
                self._schemas[type_name] = self._writer.register_schema(
                    name=type_name, encoding="ros2msg", data=text.encode("utf-8"))
            profiles = qos_to_dicts(qos)
            thash = type_hash(type_name)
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
                    raise KeyError(f"add_topic({topic!r}, type) before writing raw CDR bytes to it")
                self.add_topic(topic, type(msg))
                t = self._topics[topic]
            if raw:
                data = bytes(msg)
            else:
                if t.msg_class is not None and not isinstance(msg, t.msg_class):
                    raise TypeError(f"topic {topic} has type {t.type}, got {type(msg).__name__}")
                data = serialize_message(msg)
            log_time = int(log_time_ns)
            if log_time < 0:
                raise ValueError(f"log_time_ns must be >= 0, got {log_time}")
            self._writer.add_message(channel_id=t.channel_id, log_time=log_time, data=data,
                                     publish_time=log_time if publish_time_ns is None else int(publish_time_ns),
                                     sequence=t.count & 0xFFFFFFFF)
            t.count += 1
            self.message_count += 1
            self._t_min = log_time if self._t_min is None else min(self._t_min, log_time)
            self._t_max = log_time if self._t_max is None else max(self._t_max, log_time)

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"BagWriter for {self.path} is closed")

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
        """Finish the file (metadata record, summary, indexes, Statistics) and metadata.yaml. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            _OPEN_WRITERS.discard(self)
            meta = self._metadata()
            try:
                try:
                    body = yaml.safe_dump(meta, sort_keys=False, default_flow_style=False)
                    self._writer.add_metadata("rosbag2", {"serialized_metadata": body})
                finally:
                    self._writer.finish()
            finally:
                self._file.close()
            if not self.bare_file:
                tmp = self.path / "metadata.yaml.tmp"
                tmp.write_text(yaml.safe_dump({"rosbag2_bagfile_information": meta}, sort_keys=False,
                                              default_flow_style=False), encoding="utf-8")
                tmp.replace(self.path / "metadata.yaml")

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


# --------------------------------------------------------------------------------------------------
# MCAP records (spec: https://mcap.dev/spec), parsed with bounds checks so damage is detected, not fatal
# --------------------------------------------------------------------------------------------------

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
    schemas: dict[int, _Schema] = field(default_factory=dict)
    channels: dict[int, _Channel] = field(default_factory=dict)
    segments: list[_Segment] = field(default_factory=list)
    counts: dict[int, int] | None = None             # per channel, from Statistics
    time_range: tuple[int, int] | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    indexed: bool = False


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
    raise _Corrupt(f"unknown chunk compression {comp!r}")


# --------------------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------------------


class RawMessage(NamedTuple):
    topic: str
    type: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes           # CDR, as recorded


class BagMessage(NamedTuple):
    topic: str
    type: str
    log_time_ns: int
    msg: Any


@dataclass(frozen=True)
class TopicInfo:
    name: str
    type: str
    count: int                   # messages in the bag (readable ones, for a bag read by linear scan)
    qos: list[dict]              # offered_qos_profiles, v9-style dicts (see playback_qos)
    type_hash: str = ""
    encoding: str = "cdr"


class BagError(ValueError):
    """The path is not something this reader can open at all (missing, not MCAP, unsupported layout)."""


_MAX_LOGGED = 5  # warnings per reason and reader; the counters keep counting


class BagReader:
    """Reads a bag directory (metadata.yaml optional) or a bare .mcap; robust to damage (see module doc).

    ``skipped`` holds the counters of the last pass (plus what opening found); ``problems`` the first
    few descriptions per reason; ``used_index`` says whether the summary/index could be used.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.problems: list[str] = []
        self.metadata: dict[str, Any] = {}
        self._open_skipped: Counter[str] = Counter()
        self._logged: Counter[str] = Counter()
        self._seen: set[str] = set()
        self._files: list[_File] = []
        self._topics: dict[str, TopicInfo] | None = None
        try:
            for p in self._storage_paths():
                self._files.append(self._open_file(p))
        except BaseException:
            self.close()
            raise
        self.skipped: Counter[str] = Counter(self._open_skipped)

    # -- opening ---------------------------------------------------------------------------------

    def _problem(self, counter: Counter[str] | None, reason: str, detail: str, count: int = 1) -> None:
        """Count a problem under ``reason``; describe (and log) the first few distinct ones per reason."""
        if counter is not None:
            counter[reason] += count
        if detail not in self._seen and self._logged[reason] < _MAX_LOGGED:
            self._seen.add(detail)
            self._logged[reason] += 1
            self.problems.append(detail)
            log.warning("%s", detail)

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
                self._problem(None, "bad_metadata", f"unreadable {meta_path} ({exc}); reading the *.mcap in {p}")
            else:
                self.metadata = info
                if info.get("storage_identifier", "mcap") != "mcap":
                    raise BagError(f"{p} uses storage {info['storage_identifier']!r}; only mcap is supported")
                if str(info.get("compression_mode", "")).lower() not in ("", "none"):
                    raise BagError(f"{p} uses rosbag2 {info['compression_mode']!r}-mode compression; "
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
        except _Corrupt as exc:
            f = _File(path, mm, size)  # forget whatever the unusable summary offered
            if str(exc) != "unchunked":
                self._problem(None, "no_summary", f"{path}: {exc}; reading it with a linear scan")
            self._scan_linear(f)
        if "rosbag2" in f.metadata and not self.metadata:
            try:
                self.metadata = yaml.safe_load(f.metadata["rosbag2"].get("serialized_metadata", "")) or {}
            except yaml.YAMLError:
                pass
        return f

    def _read_summary(self, f: _File) -> None:
        """Load schemas, channels, chunk index, Statistics and metadata from the summary; _Corrupt if unusable."""
        mm, size = f.mm, f.size
        if size < len(MAGIC) * 2 + _FOOTER_LEN or mm[size - len(MAGIC):] != MAGIC:
            raise _Corrupt("no closing magic (file not finished or cut short)")
        fp = size - len(MAGIC) - _FOOTER_LEN
        b = _Buf(mm, fp, size - len(MAGIC))
        if b.raw(1)[0] != OP_FOOTER or b.u64() != 20:
            raise _Corrupt("no footer record")
        summary_start, _, summary_crc = b.u64(), b.u64(), b.u32()
        if summary_start == 0:
            raise _Corrupt("no summary section")
        if not len(MAGIC) <= summary_start <= fp:
            raise _Corrupt("footer points outside the file")
        if summary_crc and zlib.crc32(mm[summary_start:fp + 1 + 8 + 16]) != summary_crc:
            raise _Corrupt("summary CRC mismatch")
        pos, stats, chunk_indexes, meta_offsets = summary_start, None, [], []
        while pos < fp:
            r = _Buf(mm, pos, fp)
            op, length = r.raw(1)[0], r.u64()
            r.end = r.pos + length
            if r.end > fp:
                raise _Corrupt("summary record runs past the footer")
            if op == OP_SCHEMA:
                s = _parse_schema(r)
                f.schemas[s.id] = s
            elif op == OP_CHANNEL:
                c = _parse_channel(r)
                f.channels[c.id] = c
            elif op == OP_CHUNK_INDEX:
                start, end, offset, clen = r.u64(), r.u64(), r.u64(), r.u64()
                stop, idx = r.pos + r.u32(), {}
                while r.pos < stop:
                    cid = r.u16()
                    idx[cid] = r.u64()
                chunk_indexes.append((start, end, offset, clen, idx))
            elif op == OP_STATISTICS:
                count = r.u64()
                r.u16(), r.u32(), r.u32(), r.u32(), r.u32()  # schema/channel/attachment/metadata/chunk counts
                t0, t1 = r.u64(), r.u64()
                stop, counts = r.pos + r.u32(), {}
                while r.pos < stop:
                    cid = r.u16()
                    counts[cid] = r.u64()
                stats = (count, t0, t1, counts)
            elif op == OP_METADATA_INDEX:
                meta_offsets.append(r.u64())
            pos = r.end
        if stats is not None and stats[0] > 0 and not chunk_indexes:
            raise _Corrupt("unchunked")  # messages outside chunks: only a scan finds them
        for start, end, offset, clen, idx in chunk_indexes:
            if (_chunk_header(mm, offset, size) is None or offset + clen > size
                    or struct.unpack_from("<Q", mm, offset + 1)[0] != clen - 9):
                raise _Corrupt(f"the chunk index points at no chunk (byte {offset})")
            f.segments.append(_Segment(offset, start, end, True, frozenset(idx), tuple(idx.values())))
        for offset in meta_offsets:
            r = _Buf(mm, offset, fp)
            if r.raw(1)[0] != OP_METADATA:
                raise _Corrupt("the metadata index points at no metadata record")
            length = r.u64()
            r.end = min(fp, r.pos + length)
            name = r.string()
            f.metadata[name] = r.str_map()
        if stats is not None:
            f.counts, f.time_range = stats[3], (stats[1], stats[2])

    def _scan_linear(self, f: _File) -> None:
        """Walk the data section by record headers, resynchronising on the next chunk after garbage."""
        mm, size, pos = f.mm, f.size, len(MAGIC)
        while pos < size:
            if size - pos < 9:
                self._problem(self._open_skipped, "truncated_record",
                              f"{f.path}: the file ends inside a record header at byte {pos}")
                return
            op = mm[pos]
            (length,) = struct.unpack_from("<Q", mm, pos + 1)
            end = pos + 9 + length
            if op == OP_CHUNK:
                hdr = _chunk_header(mm, pos, size)
                if hdr is not None:
                    f.segments.append(_Segment(pos, hdr[0], hdr[1], True))
                    if end >= size:
                        return  # the last chunk (if cut short, it is salvaged when loaded)
                    pos = end
                    continue
                if size - pos < _CHUNK_HEADER_MAX and length < (1 << 40):
                    self._problem(self._open_skipped, "truncated_record",
                                  f"{f.path}: the file ends inside a chunk header at byte {pos}")
                    return
                # else: not a chunk after all (damaged header or garbage) -> resynchronise below
            elif _is_opcode(op) and end <= size:
                try:
                    if self._scan_record(f, op, pos, end):
                        return  # DataEnd or Footer: what follows is the summary we could not use
                    pos = end
                    continue
                except _Corrupt:
                    pass
            elif _is_opcode(op) and length < (1 << 40):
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

    @staticmethod
    def _scan_record(f: _File, op: int, pos: int, end: int) -> bool:
        """Take what a record outside chunks offers; True at the end of the data section."""
        b = _Buf(f.mm, pos + 9, end)
        if op == OP_SCHEMA:
            s = _parse_schema(b)
            f.schemas.setdefault(s.id, s)
        elif op == OP_CHANNEL:
            c = _parse_channel(b)
            f.channels.setdefault(c.id, c)
        elif op == OP_MESSAGE:
            b.u16(), b.u32()
            t = b.u64()
            b.u64()
            f.segments.append(_Segment(pos, t, t, False))
        elif op == OP_METADATA:
            name = b.string()
            f.metadata[name] = b.str_map()
        return op in (OP_DATA_END, OP_FOOTER)

    @staticmethod
    def _resync(mm: Any, pos: int, size: int) -> int | None:
        """Offset of the next plausible chunk header, else of the DataEnd record, else None."""
        p = pos
        while (p := mm.find(b"\x06", p)) >= 0:
            if _chunk_header(mm, p, size) is not None:
                return p
            p += 1
        data_end = mm.find(_DATA_END_HEADER, pos)
        return data_end if data_end >= 0 else None

    # -- loading ---------------------------------------------------------------------------------

    def _load(self, f: _File, seg: _Segment, skipped: Counter[str]) -> Iterator[tuple[int, int, int, bytes]]:
        """Yield (channel_id, log_time, publish_time, data) of one segment; damage is counted, not raised."""
        mm, size = f.mm, f.size
        where = f"{f.path}: chunk at byte {seg.offset}"
        if not seg.is_chunk:
            try:
                (length,) = struct.unpack_from("<Q", mm, seg.offset + 1)
                b = _Buf(mm, seg.offset + 9, seg.offset + 9 + length)
                cid, _, t, pt = b.u16(), b.u32(), b.u64(), b.u64()
                yield cid, t, pt, b.raw(b.end - b.pos)
            except _Corrupt:
                self._problem(skipped, "corrupt_chunk", f"{f.path}: the message record at byte {seg.offset} is corrupt")
            return
        hdr = _chunk_header(mm, seg.offset, size)
        if hdr is None:
            self._drop_chunk(f, seg, f"{where} is corrupt (damaged header)", skipped)
            return
        _, _, usize, crc, comp, rpos, rlen = hdr
        truncated = rpos + rlen > size
        try:
            data = _decompress(comp, mm[rpos:min(size, rpos + rlen)], usize, truncated)
        except Exception as exc:  # noqa: BLE001 - zstd/lz4 raise their own error types
            if truncated:
                self._problem(skipped, "truncated_chunk", f"{where} is cut short by the end of the file and "
                              f"its readable part does not decompress ({exc})")
            else:
                self._drop_chunk(f, seg, f"{where} is corrupt (does not decompress: {exc})", skipped)
            return
        if not truncated and (len(data) != usize or (crc and zlib.crc32(data) != crc)):
            self._drop_chunk(f, seg, f"{where} is corrupt (CRC or size mismatch)", skipped)
            return
        if truncated:
            self._problem(skipped, "truncated_chunk",
                          f"{where} is cut short by the end of the file; reading its complete messages")
        pos, n = 0, len(data)
        while n - pos >= 9:
            op = data[pos]
            (length,) = struct.unpack_from("<Q", data, pos + 1)
            end = pos + 9 + length
            if end > n:
                break
            b = _Buf(data, pos + 9, end)
            try:
                if op == OP_MESSAGE:
                    cid, _, t, pt = b.u16(), b.u32(), b.u64(), b.u64()
                    yield cid, t, pt, data[b.pos:end]
                elif op == OP_SCHEMA:
                    s = _parse_schema(b)
                    f.schemas.setdefault(s.id, s)
                elif op == OP_CHANNEL:
                    c = _parse_channel(b)
                    f.channels.setdefault(c.id, c)
            except _Corrupt:
                break
            pos = end
        if pos < n and not truncated:
            self._problem(skipped, "corrupt_chunk", f"{where} is corrupt (malformed records after byte {pos})")

    def _drop_chunk(self, f: _File, seg: _Segment, detail: str, skipped: Counter[str]) -> None:
        lost = 0
        for off in seg.index_offsets:  # the chunk's message index records sit after it, outside it
            try:
                b = _Buf(f.mm, off, f.size)
                if b.raw(1)[0] == OP_MESSAGE_INDEX:
                    b.u64(), b.u16()
                    lost += b.u32() // 16
            except _Corrupt:
                pass
        self._problem(skipped, "corrupt_chunk", detail + (f"; {lost} messages lost" if lost else "; skipped"))
        if lost:
            skipped["lost_messages"] += lost

    # -- iteration -------------------------------------------------------------------------------

    def _resolve(self, f: _File, cid: int, skipped: Counter[str]) -> tuple[str, str] | None:
        ch = f.channels.get(cid)
        if ch is None:
            self._problem(skipped, "unknown_channel", f"{f.path}: a message on unknown channel {cid} skipped")
            return None
        schema = f.schemas.get(ch.schema_id)
        if schema is None:
            self._problem(skipped, "unknown_schema", f"{f.path}: {ch.topic} has no schema; message skipped")
            return None
        if ch.encoding != "cdr":
            self._problem(skipped, "unsupported_encoding",
                          f"{f.path}: {ch.topic} is {ch.encoding!r}, not cdr; message skipped")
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

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[BagMessage]:
        """Deserialized ``(topic, type, log_time_ns, msg)`` in log-time order (filters as raw_messages)."""
        for raw in self.raw_messages(topics, start_ns, end_ns):
            cls = message_class(raw.type)
            if cls is None:
                self._problem(self.skipped, "unknown_type",
                              f"{self.path}: type {raw.type} ({raw.topic}) is not installed; message skipped")
                continue
            try:
                msg = deserialize_message(raw.data, cls)
            except Exception as exc:  # noqa: BLE001 - rclpy raises RMWError and friends
                self._problem(self.skipped, "deserialize_error", f"{self.path}: a {raw.type} message on "
                              f"{raw.topic} at {raw.log_time_ns} ns does not deserialize ({exc}); skipped")
                continue
            yield BagMessage(raw.topic, raw.type, raw.log_time_ns, msg)

    __iter__ = messages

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
            out: dict[str, TopicInfo] = {}
            for fi, f in enumerate(self._files):
                for cid, ch in f.channels.items():
                    schema = f.schemas.get(ch.schema_id)
                    prev = out.get(ch.topic)
                    out[ch.topic] = TopicInfo(
                        ch.topic, schema.name if schema else "", counts[fi, cid] + (prev.count if prev else 0),
                        prev.qos if prev else _parse_qos(ch.metadata.get("offered_qos_profiles", "")),
                        ch.metadata.get("topic_type_hash", ""), ch.encoding)
            self._topics = out
        return self._topics

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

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

    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
