"""ROS message types as rosbag2 records them: names, ``.msg`` definition text, type hashes, rclpy classes.

One place for what the writer puts in a schema and the reader resolves from it.
"""
from __future__ import annotations

import functools
import importlib
import json
import os
import re
import sysconfig
from pathlib import Path

from riav_core.text import clip_repr

_TYPE_RE = re.compile(r"^([A-Za-z0-9_]+)/(?:msg/)?([A-Za-z0-9_]+)$")
# rosbag2's field-type pattern (LocalMessageDefinitionSource), kept identical so the text is too.
_FIELD_TYPE_RE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
                         "int32", "uint32", "int64", "uint64", "string"})


def _split_type(type_name: str) -> tuple[str, str]:
    m = _TYPE_RE.match(type_name)
    if not m:
        raise ValueError(f"not a ROS message type name: {clip_repr(type_name)} (expected 'pkg/msg/Type')")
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
