"""Image <-> camera_info <-> pose matching without message_filters or tf2: messages in, NumPy out.

Poses usually arrive later than the image they belong to (SLAM latency) and at a different rate, so an
image waits in a small pending queue until a pose newer than its stamp arrives; its pose is then
interpolated between the two bracketing poses (linear translation, slerp rotation). Every buffer is
bounded. A stamp that goes backwards or leaps forward (bag restart, sim time reset) clears the
time-indexed buffers and is reported through ``on_reset`` so the caller can reset what it keeps too.
Nothing here logs or counts: drops go to ``on_drop(reason, detail)`` and the caller decides.
"""
from __future__ import annotations

import bisect
import math
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from riav_ros.messages.conversions import (CameraModel, ConversionError, camera_info_to_camera, check_rigid_transform,
                                            copy_header, image_pixel_limit, matrix_to_quaternion,
                                            pose_msg_to_cam_to_world, quaternion_to_matrix, stamp_to_seconds)
from riav_ros.messages.drop_error import DropError
from riav_ros.messages.image_codec import any_image_to_rgb8

__all__ = ["SyncedFrame", "PoseLookupError", "slerp", "interpolate_pose", "PoseBuffer", "CameraInfoCache",
           "TimeJumpDetector", "FrameSynchronizer"]

DropCallback = Callable[[str, str], None]
ResetCallback = Callable[[str], None]
# (camera frame, image stamp, max_pose_gap) -> a PoseStamped of the camera at that stamp, or PoseLookupError.
PoseLookup = Callable[[str, Any, float], Any]

# Stamps closer than this are the same instant (float64 seconds at epoch scale resolve ~0.2 us).
_SAME_STAMP_S = 1e-6


@dataclass(frozen=True)
class SyncedFrame:
    """One image with everything needed to use it: RGB pixels, its intrinsics and its camera-to-world pose."""

    header: Header
    stamp: float  # seconds
    rgb: np.ndarray  # (H, W, 3) uint8
    camera: CameraModel
    cam_to_world: np.ndarray  # (4, 4) float64, OpenCV optical frame -> world
    receipt_time: float  # caller's clock when the image arrived (for end-to-end latency)


class PoseLookupError(DropError, LookupError):
    """No usable pose for a stamp; ``reason`` tells whether waiting could still help (``pose_not_yet``)."""


# ------------------------------------------------------------------------------------ interpolation

def slerp(q0: np.ndarray, q1: np.ndarray, alpha: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (x, y, z, w) along the shorter arc."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:  # q and -q are the same rotation; flip to take the short way round
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly parallel: normalised lerp is exact to ~1e-7 and avoids 0/0
        q = q0 + alpha * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(min(1.0, dot))
    sin_theta = math.sin(theta)
    return (math.sin((1.0 - alpha) * theta) * q0 + math.sin(alpha * theta) * q1) / sin_theta


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, alpha: float) -> np.ndarray:
    """Rigid transform a fraction ``alpha`` of the way from T0 to T1 (lerp translation, slerp rotation)."""
    T = np.eye(4)
    q = slerp(matrix_to_quaternion(T0[:3, :3]), matrix_to_quaternion(T1[:3, :3]), alpha)
    T[:3, :3] = quaternion_to_matrix(q)
    T[:3, 3] = (1.0 - alpha) * T0[:3, 3] + alpha * T1[:3, 3]
    return T


# ------------------------------------------------------------------------------------------ buffers

class PoseBuffer:
    """Time-ordered, bounded camera-to-world poses with bracketing interpolation."""

    def __init__(self, max_size: int = 400) -> None:
        self._stamps: deque[float] = deque(maxlen=max_size)
        self._poses: deque[np.ndarray] = deque(maxlen=max_size)

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def newest_stamp(self) -> float | None:
        return self._stamps[-1] if self._stamps else None

    @property
    def oldest_stamp(self) -> float | None:
        return self._stamps[0] if self._stamps else None

    def clear(self) -> None:
        self._stamps.clear()
        self._poses.clear()

    def add(self, stamp: float, cam_to_world: np.ndarray) -> None:
        """Append a pose; a pose at the newest stamp replaces it. Stamps must not go backwards (caller resets)."""
        if self._stamps and stamp <= self._stamps[-1] + _SAME_STAMP_S:
            if abs(stamp - self._stamps[-1]) <= _SAME_STAMP_S:
                self._poses[-1] = cam_to_world
                return
            raise ValueError(f"pose stamp {stamp:.6f} is older than the newest {self._stamps[-1]:.6f}")
        self._stamps.append(stamp)
        self._poses.append(cam_to_world)

    def lookup(self, stamp: float, max_gap: float) -> np.ndarray:
        """Pose at ``stamp``, interpolated between the bracketing poses if they are at most ``max_gap`` apart."""
        if not self._stamps:
            raise PoseLookupError("pose_not_yet", "no pose received yet")
        newest, oldest = self._stamps[-1], self._stamps[0]
        if stamp > newest + _SAME_STAMP_S:
            raise PoseLookupError("pose_not_yet", f"newest pose is {stamp - newest:.3f} s older than the image")
        if stamp < oldest - _SAME_STAMP_S:
            raise PoseLookupError("pose_too_old", f"image is {oldest - stamp:.3f} s older than the pose buffer")
        stamps = list(self._stamps)
        i = bisect.bisect_left(stamps, stamp)
        if i < len(stamps) and abs(stamps[i] - stamp) <= _SAME_STAMP_S:
            return self._poses[i].copy()
        if i > 0 and abs(stamps[i - 1] - stamp) <= _SAME_STAMP_S:
            return self._poses[i - 1].copy()
        t0, t1 = stamps[i - 1], stamps[i]
        if t1 - t0 > max_gap + _SAME_STAMP_S:
            raise PoseLookupError("pose_gap", f"bracketing poses are {t1 - t0:.3f} s apart (max_pose_gap {max_gap} s)")
        return interpolate_pose(self._poses[i - 1], self._poses[i], (stamp - t0) / (t1 - t0))


class CameraInfoCache:
    """The last few camera_infos by stamp: an exact-stamp match wins, otherwise the newest one is used.

    Intrinsics rarely change, so a camera_info that arrives a little after its image, or a driver that
    publishes camera_info once, still serves every image.
    """

    def __init__(self, max_size: int = 8) -> None:
        self._by_stamp: OrderedDict[float, CameraModel] = OrderedDict()
        self._max_size = max_size

    def __len__(self) -> int:
        return len(self._by_stamp)

    def add(self, stamp: float, camera: CameraModel) -> None:
        self._by_stamp.pop(stamp, None)
        self._by_stamp[stamp] = camera
        while len(self._by_stamp) > self._max_size:
            self._by_stamp.popitem(last=False)

    def lookup(self, stamp: float) -> CameraModel | None:
        for cached_stamp in reversed(self._by_stamp):
            if abs(cached_stamp - stamp) <= _SAME_STAMP_S:
                return self._by_stamp[cached_stamp]
        return next(reversed(self._by_stamp.values()), None)

    def keep_latest_only(self) -> None:
        """Forget stamps after a time jump but keep the intrinsics (they did not change with the clock)."""
        if self._by_stamp:
            stamp, camera = self._by_stamp.popitem(last=True)
            self._by_stamp.clear()
            self._by_stamp[stamp] = camera


class TimeJumpDetector:
    """Flags a stream whose stamps go backwards, or forwards by more than ``max_forward_jump`` seconds."""

    def __init__(self, max_forward_jump: float) -> None:
        self.max_forward_jump = max_forward_jump
        self._last: float | None = None

    def check(self, stamp: float) -> str | None:
        """Record ``stamp``; return a description of the jump, or None for a normal step."""
        last, self._last = self._last, stamp
        if last is None:
            return None
        if stamp < last - _SAME_STAMP_S:
            return f"stamp went backwards by {last - stamp:.3f} s"
        if stamp - last > self.max_forward_jump:
            return f"stamp jumped forward by {stamp - last:.3f} s (max_time_jump {self.max_forward_jump} s)"
        return None

    def reset(self) -> None:
        self._last = None


# ---------------------------------------------------------------------------------------- matching

@dataclass
class _PendingImage:
    header: Header
    stamp: float
    rgb: np.ndarray
    receipt_time: float


class FrameSynchronizer:
    """Matches every image to a camera_info and to a pose at the image stamp.

    ``add_image`` and ``add_pose`` return the frames that became complete (in stamp order); incomplete
    images wait in a queue of ``max_pending_images`` (the oldest is dropped as ``pose_timeout`` when it
    overflows). Drop reasons: the ConversionError reasons of riav_ros.messages.conversions and riav_ros.messages.image_codec
    (``image_too_large`` above ``image_pixel_limit``), plus ``pose_too_old``, ``pose_gap``, ``pose_timeout``,
    ``no_camera_info``, ``intrinsics_mismatch``.

    ``pose_lookup`` replaces the pose topic by another source of poses (riav_ros.inputs.tf_live: TF): each pending
    image asks it for a PoseStamped at its stamp, which goes through the same conversion as a pose message;
    ``retry_pending`` resolves the waiting images once that source has news. Its PoseLookupError reasons are
    drops, except ``pose_not_yet`` (the image keeps waiting).
    """

    def __init__(
        self,
        *,
        max_pose_gap: float = 0.1,
        max_time_jump: float = 5.0,
        pose_buffer_size: int = 400,
        max_pending_images: int = 8,
        pose_from_camera: np.ndarray | None = None,
        rectified_input: bool = False,
        max_image_pixels: int = 0,
        pose_lookup: PoseLookup | None = None,
        on_drop: DropCallback | None = None,
        on_reset: ResetCallback | None = None,
    ) -> None:
        self.max_pose_gap = max_pose_gap
        self.pose_from_camera = pose_from_camera
        self.rectified_input = rectified_input  # camera_info intrinsics from P, no distortion
        self.max_image_pixels = max_image_pixels  # 0: the automatic rule of image_pixel_limit
        self._largest_camera_pixels = 0  # of every valid camera_info seen, kept across resets
        self.poses = PoseBuffer(pose_buffer_size)
        self._pose_lookup = pose_lookup
        self.cameras = CameraInfoCache()
        self._pending: deque[_PendingImage] = deque()
        self._max_pending = max_pending_images
        self._image_clock = TimeJumpDetector(max_time_jump)
        self._pose_clock = TimeJumpDetector(max_time_jump)
        self._on_drop = on_drop or (lambda reason, detail: None)
        self._on_reset = on_reset or (lambda reason: None)

    @property
    def max_time_jump(self) -> float:
        return self._image_clock.max_forward_jump

    @max_time_jump.setter
    def max_time_jump(self, seconds: float) -> None:
        self._image_clock.max_forward_jump = seconds
        self._pose_clock.max_forward_jump = seconds

    @property
    def image_pixel_limit(self) -> int:
        """The most pixels an image may have now (max_image_pixels, or 4x the largest camera_info seen)."""
        return image_pixel_limit(self.max_image_pixels, self._largest_camera_pixels)

    @property
    def pending_count(self) -> int:
        return len(self._pending)

    def reset(self, reason: str) -> None:
        """Clear poses, pending images and clock history; keep the newest intrinsics."""
        self.poses.clear()
        self._pending.clear()
        self.cameras.keep_latest_only()
        self._image_clock.reset()
        self._pose_clock.reset()
        self._on_reset(reason)

    # -- inputs ------------------------------------------------------------------------------------

    def add_camera_info(self, msg: CameraInfo) -> None:
        try:
            camera = camera_info_to_camera(msg, rectified=self.rectified_input)
        except ConversionError as err:
            self._on_drop(err.reason, err.detail)
            return
        self._largest_camera_pixels = max(self._largest_camera_pixels, camera.width * camera.height)
        self.cameras.add(stamp_to_seconds(msg.header.stamp), camera)

    def add_image(self, msg: Image | Any, receipt_time: float = 0.0) -> list[SyncedFrame]:
        """A raw Image or a CompressedImage (decoded here, once)."""
        try:
            rgb = any_image_to_rgb8(msg, self.image_pixel_limit)
        except ConversionError as err:
            self._on_drop(err.reason, err.detail)
            return []
        stamp = self._stamp_after_jump_check(self._image_clock, msg, "image")
        self._pending.append(_PendingImage(copy_header(msg.header), stamp, rgb, receipt_time))
        ready = self._resolve_pending()
        while len(self._pending) > self._max_pending:
            dropped = self._pending.popleft()
            self._on_drop("pose_timeout", f"no pose after the image at {dropped.stamp:.3f} s arrived in time")
        return ready

    def add_pose(self, msg: Any) -> list[SyncedFrame]:
        """PoseStamped or Odometry (anything with header + pose) of the pose frame in the world frame."""
        try:
            cam_to_world = check_rigid_transform(pose_msg_to_cam_to_world(msg, self.pose_from_camera))
        except ConversionError as err:
            self._on_drop(err.reason, err.detail)
            return []
        stamp = self._stamp_after_jump_check(self._pose_clock, msg, "pose")
        self.poses.add(stamp, cam_to_world)
        return self._resolve_pending()

    def _stamp_after_jump_check(self, clock: TimeJumpDetector, msg: Any, stream: str) -> float:
        """The message's stamp (s); a jump of ``stream``'s clock resets the synchroniser first (a bag restarted,
        a simulator reset), and the clock then starts again from this stamp."""
        stamp = stamp_to_seconds(msg.header.stamp)
        jump = clock.check(stamp)
        if jump is not None:
            self.reset(f"{stream} {jump}")
            clock.check(stamp)
        return stamp

    def retry_pending(self) -> list[SyncedFrame]:
        """The pending images that ``pose_lookup`` can now give a pose (call it when new transforms arrive)."""
        return self._resolve_pending()

    # -- matching ----------------------------------------------------------------------------------

    def _pose_of(self, pending: _PendingImage) -> np.ndarray:
        """cam_to_world at the image stamp from the pose topic's buffer or from ``pose_lookup``."""
        if self._pose_lookup is None:
            return self.poses.lookup(pending.stamp, self.max_pose_gap)
        frame_id = pending.header.frame_id
        if not frame_id:  # some drivers only fill camera_info's frame_id
            camera = self.cameras.lookup(pending.stamp)
            frame_id = camera.frame_id if camera is not None else ""
        msg = self._pose_lookup(frame_id, pending.header.stamp, self.max_pose_gap)
        try:
            return check_rigid_transform(pose_msg_to_cam_to_world(msg, self.pose_from_camera))
        except ConversionError as err:
            raise PoseLookupError(err.reason, err.detail) from None

    def _resolve_pending(self) -> list[SyncedFrame]:
        """Complete every pending image whose pose is now known; keep those still waiting for a pose."""
        ready: list[SyncedFrame] = []
        waiting: deque[_PendingImage] = deque()
        for pending in self._pending:
            try:
                cam_to_world = self._pose_of(pending)
            except PoseLookupError as err:
                if err.reason == "pose_not_yet":
                    waiting.append(pending)
                else:
                    self._on_drop(err.reason, err.detail)
                continue
            frame = self._complete(pending, cam_to_world)
            if frame is not None:
                ready.append(frame)
        self._pending = waiting
        return ready

    def _complete(self, pending: _PendingImage, cam_to_world: np.ndarray) -> SyncedFrame | None:
        camera = self.cameras.lookup(pending.stamp)
        if camera is None:
            self._on_drop("no_camera_info", "no camera_info received yet")
            return None
        height, width = pending.rgb.shape[:2]
        if camera.width and camera.height and (camera.width, camera.height) != (width, height):
            self._on_drop("intrinsics_mismatch",
                          f"camera_info is {camera.width}x{camera.height} but the image is {width}x{height}")
            return None
        if not pending.header.frame_id:  # some drivers only fill camera_info's frame_id
            pending.header.frame_id = camera.frame_id
        return SyncedFrame(pending.header, pending.stamp, pending.rgb, camera, cam_to_world, pending.receipt_time)
