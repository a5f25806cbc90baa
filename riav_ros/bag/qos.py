"""QoS as rosbag2 stores it (``offered_qos_profiles``, v9 YAML) and the profile to play a topic back with."""
from __future__ import annotations

import logging
from typing import Any, Sequence

import yaml
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)

log = logging.getLogger("riav_ros.bag")  # the package's one documented logger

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
