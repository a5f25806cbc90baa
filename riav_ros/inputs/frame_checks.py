"""Frame names on the pose topic checked against what the node assumes, so a mix-up shows instead of bad depth.

A pose message is used by its numbers alone; its frame names are never looked up. Two mistakes then give
silently wrong depth: poses in another world frame mixed in (two SLAM publishers, a map and an odom frame),
and an Odometry whose ``child_frame_id`` is not the frame ``camera_from_pose_frame`` assumes. That parameter
is the pose of the camera optical frame in the frame the pose describes: identity means the message already
describes the camera's optical frame (``child_frame_id`` is the image's ``header.frame_id``); anything else
means it describes another frame (``base_link``), so ``child_frame_id`` is not the image's frame.

Each kind of mismatch is counted, logged once as a WARN and reported in the ``input warnings`` of the
diagnostics (with its count) from then on. The poses are still used: a frame name alone does not prove
the numbers wrong.
"""
from __future__ import annotations

from collections import Counter
from typing import Any

from riav_core.text import clip_repr

__all__ = ["PoseFrameCheck", "POSE_FRAME_CHANGED", "POSE_CHILD_FRAME"]

POSE_FRAME_CHANGED = "pose_frame_changed"
POSE_CHILD_FRAME = "pose_child_frame_mismatch"


class PoseFrameCheck:
    """Counts pose messages whose frames contradict the first world frame seen or camera_from_pose_frame."""

    def __init__(self, identity_extrinsic: bool = True) -> None:
        self.identity_extrinsic = identity_extrinsic  # camera_from_pose_frame is identity
        self.counts: Counter[str] = Counter()
        self._world: str | None = None
        self._first: dict[str, str] = {}  # kind -> the text of its first occurrence

    def check(self, msg: Any, image_frame: str) -> str | None:
        """Record one pose message; the warning text the first time a kind of mismatch occurs, else None.

        ``image_frame``: the camera's frame (the images' header.frame_id), "" while none is known.
        """
        first = None
        world = str(msg.header.frame_id).lstrip("/")
        if self._world is None:
            self._world = world
        elif world != self._world:
            first = self._count(POSE_FRAME_CHANGED, f"a pose in frame {clip_repr(world)} after poses in "
                                f"{clip_repr(self._world)}: poses of two world frames are mixed")
        child = getattr(msg, "child_frame_id", None)  # Odometry
        if child is not None and child.lstrip("/") and image_frame:
            child, camera = child.lstrip("/"), image_frame.lstrip("/")
            if self.identity_extrinsic and child != camera:
                first = self._count(POSE_CHILD_FRAME, f"Odometry child_frame_id {clip_repr(child)} is not the camera "
                                    f"frame {clip_repr(camera)}, but camera_from_pose_frame is identity (the pose is "
                                    f"taken as the camera's): set camera_from_pose_frame to the pose of "
                                    f"{clip_repr(camera)} in {clip_repr(child)}") or first
            elif not self.identity_extrinsic and child == camera:
                first = self._count(POSE_CHILD_FRAME, f"Odometry child_frame_id is the camera frame "
                                    f"{clip_repr(camera)} itself, but camera_from_pose_frame is not identity: it "
                                    f"moves the camera a second time (set it to identity)") or first
        return first

    def _count(self, kind: str, text: str) -> str | None:
        self.counts[kind] += 1
        if kind in self._first:
            return None
        self._first[kind] = text
        return text

    @property
    def warnings(self) -> list[str]:
        """One line per kind of mismatch seen so far, with its count (for the diagnostics' input warnings)."""
        return [f"{text} ({self.counts[kind]} pose messages, counted as {kind})" for kind, text in self._first.items()]
