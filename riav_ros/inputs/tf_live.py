"""Camera poses from live ``/tf`` and ``/tf_static`` (``pose_source: tf``), with the replay's tree and rules.

Why not tf2_ros: its Buffer interpolates across any gap and answers differently from replay, while this
feeds every TFMessage into riav_ros.inputs.tf_tree.TransformTree through riav_ros.inputs.tf_poses.add_tf_message, the
functions ``riav-replay --pose-frames`` uses, and hands each pose over as the same PoseStamped
(riav_ros.inputs.tf_poses.pose_stamped). Live and replay therefore give bit-identical poses for the same
transforms, with the same ``max_pose_gap`` rule. The TFMessage type itself comes from tf2_msgs: a ROS
installation's, or on a pip install the one scripts/build_tf2_msgs.sh builds (same DDS type name and hash).

A lookup is world_frame <- camera frame at the image stamp; the camera frame is ``camera_frame`` or else the
image's ``header.frame_id``. When a link's newest transform is older than the image, the image waits (the
synchroniser keeps it pending, as it does for a late pose topic) until newer TF arrives.
"""
from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped

from riav_core.text import clip_repr
from riav_ros.messages.conversions import stamp_to_seconds
from riav_ros.inputs.sync import PoseLookupError
from riav_ros.inputs.tf_poses import add_tf_message, pose_stamped
from riav_ros.inputs.tf_tree import DEFAULT_BUFFER_DURATION, TransformLookupError, TransformTree

__all__ = ["LiveTransforms", "TF_TOPIC", "TF_STATIC_TOPIC", "tf_message_type"]

TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
# A lookup that fails only because a link's newest transform is older than the image: newer TF may arrive.
_WAIT_REASONS = frozenset({"pose_timeout"})


def tf_message_type() -> type:
    """tf2_msgs.msg.TFMessage, or ImportError saying how to get it on a pip install."""
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError as err:
        raise ImportError("pose_source tf needs the tf2_msgs message package: source a ROS 2 installation, or "
                          "run 'bash scripts/build_tf2_msgs.sh' (pip install: builds TFMessage into the venv)"
                          ) from err
    return TFMessage


class LiveTransforms:
    """The transform tree fed from live TF messages; poses of the camera frame in ``world_frame``."""

    def __init__(self, world_frame: str, camera_frame: str = "",
                 buffer_duration: float = DEFAULT_BUFFER_DURATION) -> None:
        """``camera_frame`` empty: each image's header.frame_id; ``buffer_duration``: stamped history kept."""
        self.world_frame = world_frame.lstrip("/")
        self.camera_frame = camera_frame.lstrip("/")
        self.buffer_duration = float(buffer_duration)
        self.tree = TransformTree(self.buffer_duration)
        self.unusable = 0  # transforms not rigid, naming no frames, or refused by the tree (see tree.refused)
        self.received: Counter[str] = Counter()  # messages per topic
        self._static: list[Any] = []  # every /tf_static message, kept to rebuild the tree after clear()

    def add(self, msg: Any, topic: str = TF_TOPIC) -> None:
        """One TFMessage; ``topic`` ending in tf_static makes its transforms static."""
        self.received[topic] += 1
        try:
            self.unusable += add_tf_message(self.tree, msg, topic)
        except TransformLookupError:  # not TFMessage-shaped: every transform of it is unusable
            self.unusable += 1
            return
        if topic.endswith("tf_static"):
            self._static.append(msg)

    def clear(self) -> None:
        """Forget the stamped transforms (the clock jumped: a bag restarted, sim time reset); keep the static ones."""
        refused = self.tree.refused
        self.tree = TransformTree(self.buffer_duration)
        self.tree.refused = refused
        for msg in self._static:
            add_tf_message(self.tree, msg, TF_STATIC_TOPIC)

    def camera_of(self, image_frame: str) -> str:
        return self.camera_frame or image_frame.lstrip("/")

    def pose_at(self, image_frame: str, stamp: Any, max_gap: float) -> PoseStamped:
        """The camera pose at ``stamp`` (a builtin_interfaces Time) as a PoseStamped in world_frame.

        PoseLookupError reasons: ``pose_not_yet`` (nothing received yet, or TF not yet as new as the image:
        waiting helps), ``no_transform`` (no chain connects the frames; the message names the frames seen),
        ``pose_too_old`` and ``pose_gap`` (riav_ros.inputs.tf_tree's rules, as in replay).
        """
        camera = self.camera_of(image_frame)
        if not camera:
            raise PoseLookupError("no_transform", "the image has no header.frame_id and camera_frame is not set: "
                                  "no camera frame to look up")
        if not self.tree.frames:
            raise PoseLookupError("pose_not_yet", f"no transform received yet on {TF_TOPIC} or {TF_STATIC_TOPIC}")
        try:
            T = self.tree.lookup(self.world_frame, camera, stamp_to_seconds(stamp), max_gap)
        except TransformLookupError as err:
            if err.reason in _WAIT_REASONS:
                raise PoseLookupError("pose_not_yet", err.detail) from None
            if err.reason == "no_path":
                raise PoseLookupError("no_transform", f"world_frame {clip_repr(self.world_frame)} <- camera frame "
                                      f"{clip_repr(camera)}: {err.detail}") from None
            raise PoseLookupError(err.reason, err.detail) from None
        return pose_stamped(np.asarray(T), stamp, self.world_frame)
