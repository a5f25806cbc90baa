"""Camera poses for replay from a bag's ``/tf`` and ``/tf_static`` (``riav-replay --pose-frames WORLD CAMERA``).

Why load the whole tree first: offline, every transform of the bag is known before the first image is
replayed, so a lookup never depends on whether a transform was logged before or after the image, and a
missing link is reported before anything runs. Memory: about 300 bytes per stamped transform.

Each image then gets the pose of CAMERA in WORLD at its stamp (riav_ros.tf_tree: chains, static and
dynamic links, interpolation under ``max_pose_gap``), handed to the pipeline as a PoseStamped at exactly
that stamp, just before the image.
"""
from __future__ import annotations

import logging
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped

from riav_ros.bag import BagReader
from riav_ros.conversions import ConversionError, matrix_to_quaternion, stamp_to_seconds, transform_from_xyz_quat
from riav_ros.tf_tree import TransformLookupError, TransformTree

__all__ = ["TF_TYPE", "TF_TOPICS", "load_transform_tree", "TfPoses", "TransformLookupError"]

log = logging.getLogger(__name__)

TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf", "/tf_static")


def _matrix(transform: Any) -> np.ndarray:
    t, q = transform.translation, transform.rotation
    return transform_from_xyz_quat((t.x, t.y, t.z, q.x, q.y, q.z, q.w))


def load_transform_tree(reader: BagReader, topics: list[str]) -> tuple[TransformTree, int]:
    """Every transform on ``topics`` (``/tf_static`` ones static); returns the tree and how many were unusable."""
    tree, bad = TransformTree(), 0
    for message in reader.messages(topics=topics):
        static = message.topic.endswith("tf_static")
        for ts in message.msg.transforms:
            try:
                tree.add(str(ts.header.frame_id).lstrip("/"), str(ts.child_frame_id).lstrip("/"),
                         _matrix(ts.transform), stamp_to_seconds(ts.header.stamp), static=static)
            except (ConversionError, ValueError):
                bad += 1
    if bad:
        log.warning("%d transforms in %s are not rigid or name no frames; ignored", bad, ", ".join(topics))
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
        msg = PoseStamped()
        msg.header.stamp = Time(sec=int(image.header.stamp.sec), nanosec=int(image.header.stamp.nanosec))
        msg.header.frame_id = self.world
        p, o = msg.pose.position, msg.pose.orientation
        p.x, p.y, p.z = (float(v) for v in T[:3, 3])
        o.x, o.y, o.z, o.w = (float(v) for v in matrix_to_quaternion(T[:3, :3]))
        return msg
