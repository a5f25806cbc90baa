"""Which bag topics riav-replay reads: the names asked for, checked against the bag, and a careful fallback.

Why careful: robots record many image streams (colour, depth, ground truth, compressed copies), and a
colour input that is really depth makes every frame drop as ``unknown_encoding`` while the replay "succeeds".
So the image topic's first message must be a colour image, a default name missing from the bag falls back
only to a single unambiguous candidate, and anything else is a ReplayError that lists the candidates.

Image topics may be ``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage``; ``/camera/image_raw`` also
finds ``/camera/image_raw/compressed`` (the image_transport name), and the camera_info default prefers the
image's sibling ``.../camera_info``.
"""
from __future__ import annotations

import logging
import posixpath
from typing import Any

from riav_core.text import clip_repr
from riav_ros.bag import BagReaderBase, TopicInfo
from riav_ros.messages.conversions import COLOR_ENCODINGS
from riav_ros.messages.image_codec import COMPRESSED_IMAGE_TYPE, is_compressed, is_compressed_depth
from riav_ros.inputs.tf_poses import TF_TOPICS, TF_TYPE
from riav_ros.tools.topic_args import ReplayTopics

__all__ = ["ReplayTopics", "ReplayError", "resolve_topics", "IMAGE_TYPE", "IMAGE_TYPES", "CAMERA_INFO_TYPE",
           "POSE_TYPES"]

log = logging.getLogger("riav_ros.tools.replay")

IMAGE_TYPE, CAMERA_INFO_TYPE = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"
IMAGE_TYPES = frozenset({IMAGE_TYPE, COMPRESSED_IMAGE_TYPE})
POSE_TYPES = {"geometry_msgs/msg/PoseStamped": "PoseStamped", "nav_msgs/msg/Odometry": "Odometry"}
_SHOWN = 20  # topics listed in an error


class ReplayError(RuntimeError):
    """The bag cannot be replayed as asked (missing topic, wrong type, ambiguous choice, output equals input, ...)."""


def _shown(name: str) -> str:
    """A topic or type name from the bag for a message: as it is up to 80 characters, else clipped."""
    return name if len(name) <= 80 else clip_repr(name)


def _listing(names: list[str], available: dict[str, TopicInfo]) -> str:
    shown = [f"{_shown(t)} [{_shown(available[t].type)}]" for t in sorted(names)[:_SHOWN]]
    return ", ".join(shown) + (f", ... ({len(names)} in all)" if len(names) > _SHOWN else "") if shown else "(none)"


def _first_message(reader: BagReaderBase, topic: str) -> Any | None:
    messages = reader.messages(topics=[topic])
    try:
        return next(messages).msg
    except StopIteration:
        return None
    finally:
        messages.close()


def _image_kind(msg: Any) -> str:
    """What the first message of an image topic shows: 'colour', or a description of the depth it is."""
    if is_compressed(msg):
        return f"compressedDepth ({str(msg.format)[:40]!r})" if is_compressed_depth(msg) else "colour"
    encoding = str(msg.encoding)
    return "colour" if encoding in COLOR_ENCODINGS else f"encoding {encoding[:20]!r}"


def _pick_image(reader: BagReaderBase, name: str, default: str, exclude: set[str]) -> str:
    available = reader.topics
    images = [t for t, i in available.items() if i.type in IMAGE_TYPES]
    chosen = None
    if name in available:
        if available[name].type not in IMAGE_TYPES:
            raise ReplayError(f"image topic {_shown(name)} has type {_shown(available[name].type)}, expected "
                                   f"{IMAGE_TYPE} or {COMPRESSED_IMAGE_TYPE}")
        chosen = name
    elif available.get(name + "/compressed", TopicInfo("", "", 0, [])).type == COMPRESSED_IMAGE_TYPE:
        chosen = name + "/compressed"
    elif name == default:
        candidates = [t for t in images if t not in exclude]
        colour = [t for t in candidates if (m := _first_message(reader, t)) is not None and _image_kind(m) == "colour"]
        if len(colour) > 1:
            raise ReplayError(f"no image topic {clip_repr(name)} in the bag and several colour image topics could be "
                                   f"it: {_listing(colour, available)}; name one with --image")
        if not colour:
            raise ReplayError(f"no image topic {clip_repr(name)} and no colour image topic in the bag (image topics: "
                                   f"{_listing(images, available)}); name it with --image")
        chosen = colour[0]
    if chosen is None:
        raise ReplayError(f"no image topic {clip_repr(name)} in the bag (image topics: {_listing(images, available)}); "
                               "name it with --image")
    first = _first_message(reader, chosen)
    if first is not None and (kind := _image_kind(first)) != "colour":
        others = [t for t in images if t != chosen and t not in exclude]
        raise ReplayError(f"image topic {_shown(chosen)} carries {kind}, a depth image, not colour; name the colour "
                               f"topic with --image (other image topics: {_listing(others, available)})")
    if chosen != name:
        log.info("image topic %s not in the bag; using %s", _shown(name), _shown(chosen))
    return chosen


def _pick(available: dict[str, TopicInfo], role: str, name: str, default: str, types: set[str],
          preferred: str | None = None) -> str:
    """A named topic of one of ``types``; a missing default falls back to ``preferred``, then to the only one."""
    if name in available:
        if available[name].type not in types:
            raise ReplayError(f"{role} topic {_shown(name)} has type {_shown(available[name].type)}, "
                                   f"expected {' or '.join(sorted(types))}")
        return name
    candidates = [t for t, i in available.items() if i.type in types]
    if name == default:
        if preferred in candidates:
            chosen = preferred
        elif len(candidates) == 1:
            chosen = candidates[0]
        elif candidates:
            raise ReplayError(f"no {role} topic {clip_repr(name)} in the bag and several could be it: "
                                   f"{_listing(candidates, available)}; name one with --{role}")
        else:
            chosen = None
        if chosen is not None:
            log.info("%s topic %s not in the bag; using %s", role, _shown(name), _shown(chosen))
            return chosen
    raise ReplayError(f"no {role} topic {clip_repr(name)} in the bag ({role} candidates: "
                           f"{_listing(candidates, available)}); name it with --{role}")


def resolve_topics(reader: BagReaderBase, topics: ReplayTopics) -> tuple[ReplayTopics, list[str]]:
    """The checked topics, and the TF topics to read when ``pose_frames`` is set (else an empty list)."""
    defaults, available = ReplayTopics(), reader.topics
    gt = topics.gt_depth
    if gt is not None:
        gt = _pick(available, "gt-depth", gt, "", set(IMAGE_TYPES))
    image = _pick_image(reader, topics.image, defaults.image, {gt} if gt else set())
    if gt == image:
        raise ReplayError("--gt-depth must differ from --image")
    sibling = posixpath.join(posixpath.dirname(image.removesuffix("/compressed")), "camera_info")
    info = _pick(available, "camera-info", topics.camera_info, defaults.camera_info, {CAMERA_INFO_TYPE}, sibling)
    tf_topics: list[str] = []
    pose = topics.pose
    if topics.pose_frames is None:
        pose = _pick(available, "pose", topics.pose, defaults.pose, set(POSE_TYPES))
    else:
        tf_topics = [t for t in TF_TOPICS if t in available and available[t].type == TF_TYPE]
        if not tf_topics:
            raise ReplayError(f"--pose-frames needs /tf or /tf_static ({TF_TYPE}) in the bag; topics: "
                                   f"{_listing(list(available), available)}")
    return ReplayTopics(image, info, pose, gt, topics.pose_frames), tf_topics
