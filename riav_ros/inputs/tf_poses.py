"""Camera poses for replay from a bag's ``/tf`` and ``/tf_static`` (``riav-replay --pose-frames WORLD CAMERA``).

Why load the whole tree first: offline, every transform of the bag is known before the first image is
replayed, so a lookup never depends on whether a transform was logged before or after the image, and a
missing link is reported before anything runs. Memory: about 300 bytes per stamped transform.

Each image then gets the pose of CAMERA in WORLD at its stamp (riav_ros.inputs.tf_tree: chains, static and
dynamic links, interpolation under ``max_pose_gap``), handed to the pipeline as a PoseStamped at exactly
that stamp, just before the image.
"""
from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
from std_msgs.msg import Header

from riav_core.text import clip_repr
from riav_ros.bag import BagReaderBase
from riav_ros.messages.conversions import (ConversionError, cam_to_world_to_pose_msg, stamp_to_seconds,
                                           transform_from_xyz_quat)
from riav_ros.inputs.tf_tree import TransformLookupError, TransformTree

__all__ = ["TF_TYPE", "TF_TOPICS", "add_tf_message", "pose_stamped", "load_transform_tree", "TfPoses",
           "TransformLookupError"]

log = logging.getLogger(__name__)

TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf", "/tf_static")


def _matrix(transform: Any) -> np.ndarray:
    t, q = transform.translation, transform.rotation
    return transform_from_xyz_quat((t.x, t.y, t.z, q.x, q.y, q.z, q.w))


def _malformed(topic: str, what: str, exc: Exception | None = None) -> TransformLookupError:
    because = f" ({clip_repr(str(exc))})" if exc is not None else ""
    return TransformLookupError("bad_tf_message", f"{clip_repr(topic)}: {what}{because}; the bag's schema for "
                                f"{TF_TYPE} lacks its fields (transforms[].header.frame_id, .stamp, "
                                "child_frame_id, transform.translation, transform.rotation)")


def add_tf_message(tree: TransformTree, msg: Any, topic: str) -> int:
    """Every transform of one TFMessage into ``tree`` (static when ``topic`` ends in tf_static); returns how
    many were unusable (not rigid, no frame names, refused by the tree: those counted in ``tree.refused``).

    One function for replay and live input, so both build the same tree from the same messages. A message
    without the fields of a TFMessage is TransformLookupError ``bad_tf_message``.
    """
    static = topic.endswith("tf_static")
    transforms = getattr(msg, "transforms", None)
    if transforms is None or isinstance(transforms, (str, bytes)) or not hasattr(transforms, "__iter__"):
        raise _malformed(topic, "a message has no list 'transforms'")
    bad = 0
    for ts in transforms:
        try:
            parent, child = str(ts.header.frame_id).lstrip("/"), str(ts.child_frame_id).lstrip("/")
            stamp, matrix = stamp_to_seconds(ts.header.stamp), _matrix(ts.transform)
        except ConversionError:
            bad += 1
            continue
        except (AttributeError, TypeError, ValueError) as exc:
            raise _malformed(topic, "a transform lacks a field or has one of another type", exc) from None
        try:
            tree.add(parent, child, matrix, stamp, static=static)
        except ValueError:  # TransformRefusedError included: counted in tree.refused
            bad += 1
    return bad


def pose_stamped(world_from_camera: np.ndarray, stamp: Any, world: str) -> PoseStamped:
    """A looked-up pose as the PoseStamped the pipeline takes: ``stamp`` (a Time) copied, frame ``world``."""
    header = Header(stamp=Time(sec=int(stamp.sec), nanosec=int(stamp.nanosec)), frame_id=world)
    return cam_to_world_to_pose_msg(world_from_camera, header)


def load_transform_tree(reader: BagReaderBase, topics: list[str],
                        buffer_duration: float = math.inf) -> tuple[TransformTree, int]:
    """Every transform on ``topics`` (``/tf_static`` ones static); returns the tree and how many were unusable.

    ``buffer_duration`` is the tree's window; replay reads the whole bag before the first image, so it keeps
    every transform (inf): a window behind the newest stamp would leave only the bag's last seconds. Transforms
    that are not rigid, name no frames or are refused by the tree (a loop, too deep) are counted and logged;
    a message without the fields of a TFMessage is TransformLookupError ``bad_tf_message``.
    """
    tree, bad = TransformTree(buffer_duration), 0
    for message in reader.messages(topics=topics):
        bad += add_tf_message(tree, message.msg, message.topic)
    if bad:
        refused = ", ".join(f"{reason}: {n}" for reason, n in sorted(tree.refused.items()))
        log.warning("%d transforms in %s are not rigid, name no frames or were refused%s; ignored", bad,
                    ", ".join(topics), f" ({refused})" if refused else "")
    return tree, bad


class TfPoses:
    """Poses of ``camera`` in ``world`` at image stamps, as PoseStamped messages for DepthPipeline.on_pose."""

    def __init__(self, tree: TransformTree, world: str, camera: str, topics: tuple[str, ...] = ()) -> None:
        """``topics``: the bag topics the tree was loaded from (what a copy of the inputs must carry)."""
        self.tree, self.world, self.camera = tree, world.lstrip("/"), camera.lstrip("/")
        self.topics = tuple(topics)
        if not tree.path_exists(self.world, self.camera):
            tree.lookup(self.world, self.camera, 0.0)  # raises the no_path error that lists the frames

    def pose_at(self, image: Any, max_gap: float) -> PoseStamped:
        """The camera pose at the image's stamp; TransformLookupError (reason, detail) when TF cannot give it."""
        stamp = stamp_to_seconds(image.header.stamp)
        T = self.tree.lookup(self.world, self.camera, stamp, max_gap)
        return pose_stamped(T, image.header.stamp, self.world)
