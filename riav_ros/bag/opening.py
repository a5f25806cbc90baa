"""``open_bag(path)``: the reader a bag's content needs, MCAP (BagReader) or sqlite3 (RosbagsReader).

Why by content and not by the caller: riav-replay, riav-eval, riav-finetune and riav-bag-play take either
storage unchanged, and a path says nothing reliable (a bag directory, a bare file of any name). Only a
sqlite3 bag goes to rosbags; everything else, a damaged or unknown file included, goes to BagReader, whose
salvage and errors handle it.
"""
from __future__ import annotations

import os
from pathlib import Path

import yaml

from riav_ros.bag.limits import BagLimits
from riav_ros.bag.reader import BagReader
from riav_ros.bag.reader_base import BagReaderBase

__all__ = ["open_bag", "is_sqlite3_bag"]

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


def open_bag(path: str | os.PathLike, limits: BagLimits | None = None) -> BagReaderBase:
    """A reader for the bag at ``path`` (directory, bare .mcap or .db3); BagError when it cannot be opened."""
    if is_sqlite3_bag(Path(path)):
        from riav_ros.bag.rosbags_reader import RosbagsReader  # rosbags only for the bags that need it

        return RosbagsReader(path, limits)
    return BagReader(path, limits)
