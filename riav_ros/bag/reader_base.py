"""What every bag reader shares, whatever its storage: the message tuples, BagError, counted problems, decoding.

Why a module of its own: the MCAP reader (riav_ros.bag.reader.BagReader) and the sqlite3 reader
(riav_ros.bag.rosbags_reader.RosbagsReader) both build on it and riav_ros.bag.opening.open_bag picks
between them, so neither reader imports the other.
"""
from __future__ import annotations

import abc
import logging
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, NamedTuple

from rclpy.serialization import deserialize_message

from riav_core.text import clip_repr

from riav_ros.bag.dynamic_types import DecodeLimit, SchemaDecoders
from riav_ros.bag.limits import BagLimits
from riav_ros.bag.schema import message_class

__all__ = ["BagReaderBase", "BagError", "RawMessage", "BagMessage", "TopicInfo", "log"]

log = logging.getLogger("riav_ros.bag")  # the package's one documented logger

_MAX_LOGGED = 5  # warnings per reason and reader; the counters keep counting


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


class BagReaderBase(abc.ABC):
    """The reader interface (riav_ros.bag's module doc) and what it keeps: ``path``, ``limits``, ``metadata``,
    ``skipped`` (counters of the last pass), ``problems`` (the first few descriptions per reason)."""

    def __init__(self, path: str | os.PathLike, limits: BagLimits | None = None) -> None:
        self.path = Path(path)
        self.limits = limits or BagLimits()
        self.problems: list[str] = []
        self.metadata: dict[str, Any] = {}
        self.skipped: Counter[str] = Counter()
        self._logged: Counter[str] = Counter()
        self._seen: set[str] = set()
        self._topics: dict[str, TopicInfo] | None = None
        self._decoders = SchemaDecoders(self.limits.max_decoded_objects)

    def _problem(self, counter: Counter[str] | None, reason: str, detail: str, count: int = 1) -> None:
        """Count a problem under ``reason``; describe (and log) the first few distinct ones per reason."""
        if counter is not None:
            counter[reason] += count
        if detail not in self._seen and self._logged[reason] < _MAX_LOGGED:
            self._seen.add(detail)
            self._logged[reason] += 1
            self.problems.append(detail)
            log.warning("%s", detail)

    # -- what each storage provides --------------------------------------------------------------

    @abc.abstractmethod
    def raw_messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                     end_ns: int | None = None) -> Iterator[RawMessage]:
        """Recorded CDR messages in log-time order with ``start_ns <= log_time < end_ns``."""

    @abc.abstractmethod
    def schema_text(self, type_name: str) -> tuple[str, str]:
        """(schema encoding, definition text) the bag records for a type; ('', '') when it has none."""

    @property
    @abc.abstractmethod
    def topics(self) -> dict[str, TopicInfo]:
        """Topics with type, message count and recorded QoS."""

    @property
    @abc.abstractmethod
    def time_range_ns(self) -> tuple[int, int] | None:
        """(first, last) log time; None for an empty bag."""

    @property
    @abc.abstractmethod
    def used_index(self) -> bool:
        """True when the bag was read through its index (False: a linear scan of a damaged file)."""

    @property
    @abc.abstractmethod
    def files(self) -> list[Path]:
        """The storage files read."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the files (idempotent)."""

    # -- the same for every storage --------------------------------------------------------------

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[BagMessage]:
        """Deserialized ``(topic, type, log_time_ns, msg)`` in log-time order (filters as raw_messages).

        Types without an installed rclpy class (e.g. tf2_msgs) are decoded from the bag's own schema
        (riav_ros.bag.dynamic_types) into rosbags objects with the same field names.
        """
        for raw in self.raw_messages(topics, start_ns, end_ns):
            message = self.decode(raw)
            if message is not None:
                yield message

    def decode(self, raw: RawMessage) -> BagMessage | None:
        """One message of ``raw_messages`` deserialized, as ``messages`` yields it; None (counted in ``skipped``
        as unknown_type or deserialize_error) when it cannot be."""
        cls = message_class(raw.type)
        decode = None if cls is not None else self._decoders.get(raw.type, *self.schema_text(raw.type))
        if cls is None and decode is None:
            self._problem(self.skipped, "unknown_type", f"{self.path}: type {clip_repr(raw.type)} "
                          f"({clip_repr(raw.topic)}) is not installed and the bag does not define it; message skipped")
            return None
        try:
            msg = deserialize_message(raw.data, cls) if cls is not None else decode(raw.data)
        except DecodeLimit as exc:
            self._problem(self.skipped, "object_limit", f"{self.path}: a {clip_repr(raw.type)} message on "
                          f"{clip_repr(raw.topic)} at {raw.log_time_ns} ns refused: {exc}")
            return None
        except Exception as exc:  # noqa: BLE001 - rclpy raises RMWError and friends
            self._problem(self.skipped, "deserialize_error", f"{self.path}: a {clip_repr(raw.type)} message on "
                          f"{clip_repr(raw.topic)} at {raw.log_time_ns} ns does not deserialize ({clip_repr(exc)}); "
                          "skipped")
            return None
        return BagMessage(raw.topic, raw.type, raw.log_time_ns, msg)

    __iter__ = messages

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    def __enter__(self) -> "BagReaderBase":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
