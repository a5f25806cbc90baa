"""riav_ros.inputs.sync: interpolation, bounded buffers, image <-> camera_info <-> pose matching, time jumps (no DDS)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo

from riav_ros.messages import conversions as cv
from riav_ros.inputs.sync import (CameraInfoCache, FrameSynchronizer, PoseBuffer, PoseLookupError, TimeJumpDetector,
                                  interpolate_pose, slerp)


def _rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return T


def _pose_T(x: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    T = _rot_z(yaw_deg)
    T[0, 3] = x
    return T


def _pose_msg(t: float, T: np.ndarray, cls=PoseStamped):
    msg = cls()
    msg.header.stamp = cv.seconds_to_stamp(t)
    msg.header.frame_id = "map"
    pose = msg.pose.pose if cls is Odometry else msg.pose
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in T[:3, 3])
    q = cv.matrix_to_quaternion(T[:3, :3])
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in q)
    return msg


def _image_msg(t: float, width: int = 8, height: int = 6, encoding: str = "rgb8"):
    msg = cv.numpy_to_image(np.full((height, width, 3), int(t * 10) % 256, np.uint8), encoding)
    msg.header.stamp = cv.seconds_to_stamp(t)
    msg.header.frame_id = "cam"
    return msg


def _info_msg(t: float = 0.0, width: int = 8, height: int = 6):
    msg = CameraInfo(width=width, height=height, distortion_model="plumb_bob")
    msg.header.stamp = cv.seconds_to_stamp(t)
    msg.k = np.array([5.0, 0, 3.5, 0, 5.0, 2.5, 0, 0, 1])
    return msg


class _Recorder:
    def __init__(self) -> None:
        self.drops: list[str] = []
        self.resets: list[str] = []

    def drop(self, reason: str, detail: str) -> None:
        assert detail
        self.drops.append(reason)


def _sync(rec: _Recorder, **kwargs) -> FrameSynchronizer:
    return FrameSynchronizer(on_drop=rec.drop, on_reset=rec.resets.append, **kwargs)


# -------------------------------------------------------------------------------------- interpolation

def test_slerp_halfway_between_0_and_90_degrees_is_45():
    q0 = cv.matrix_to_quaternion(np.eye(3))
    q1 = cv.matrix_to_quaternion(_rot_z(90)[:3, :3])
    np.testing.assert_allclose(cv.quaternion_to_matrix(slerp(q0, q1, 0.5)), _rot_z(45)[:3, :3], atol=1e-12)
    np.testing.assert_allclose(slerp(q0, q1, 0.0), q0, atol=1e-12)
    np.testing.assert_allclose(slerp(q0, q1, 1.0), q1, atol=1e-12)


def test_slerp_takes_the_short_arc_when_signs_differ():
    q0 = cv.matrix_to_quaternion(_rot_z(10)[:3, :3])
    q1 = -cv.matrix_to_quaternion(_rot_z(30)[:3, :3])  # same rotation, opposite hemisphere
    np.testing.assert_allclose(cv.quaternion_to_matrix(slerp(q0, q1, 0.5)), _rot_z(20)[:3, :3], atol=1e-12)


def test_interpolate_pose_lerps_translation_and_slerps_rotation():
    T = interpolate_pose(_pose_T(0.0, 0.0), _pose_T(1.0, 60.0), 0.25)
    np.testing.assert_allclose(T, _pose_T(0.25, 15.0), atol=1e-12)


# ------------------------------------------------------------------------------------------ buffers

def test_pose_buffer_lookup_exact_interpolated_gap_and_bounds():
    buf = PoseBuffer(max_size=3)
    with pytest.raises(PoseLookupError, match="pose_not_yet"):
        buf.lookup(1.0, 0.1)
    buf.add(1.0, _pose_T(0.0))
    np.testing.assert_allclose(buf.lookup(1.0, 0.1), _pose_T(0.0))  # exact, even with a single pose
    buf.add(1.1, _pose_T(1.0))
    np.testing.assert_allclose(buf.lookup(1.075, 0.1), _pose_T(0.75), atol=1e-9)
    buf.add(1.5, _pose_T(2.0))
    with pytest.raises(PoseLookupError) as err:
        buf.lookup(1.3, 0.1)
    assert err.value.reason == "pose_gap"
    with pytest.raises(PoseLookupError) as err:
        buf.lookup(1.6, 0.1)
    assert err.value.reason == "pose_not_yet"
    buf.add(1.6, _pose_T(3.0))  # evicts the pose at 1.0 (bounded)
    assert len(buf) == 3 and buf.oldest_stamp == pytest.approx(1.1)
    with pytest.raises(PoseLookupError) as err:
        buf.lookup(1.0, 10.0)
    assert err.value.reason == "pose_too_old"


def test_pose_buffer_refuses_going_backwards_and_replaces_same_stamp():
    buf = PoseBuffer()
    buf.add(2.0, _pose_T(0.0))
    buf.add(2.0, _pose_T(5.0))
    assert len(buf) == 1
    np.testing.assert_allclose(buf.lookup(2.0, 0.1), _pose_T(5.0))
    with pytest.raises(ValueError):
        buf.add(1.0, _pose_T(0.0))


def test_camera_info_cache_prefers_exact_stamp_then_latest_and_is_bounded():
    cache = CameraInfoCache(max_size=2)
    cams = [cv.camera_info_to_camera(_info_msg(width=w)) for w in (8, 9, 10)]
    for t, cam in zip((1.0, 2.0, 3.0), cams):
        cache.add(t, cam)
    assert len(cache) == 2
    assert cache.lookup(2.0) is cams[1]
    assert cache.lookup(1.0) is cams[2]  # evicted stamp: the newest one serves
    cache.keep_latest_only()
    assert len(cache) == 1 and cache.lookup(0.0) is cams[2]


def test_time_jump_detector():
    det = TimeJumpDetector(max_forward_jump=5.0)
    assert det.check(10.0) is None and det.check(10.1) is None and det.check(14.0) is None
    assert "backwards" in det.check(13.0)
    assert det.check(13.1) is None
    assert "forward" in det.check(30.0)
    det.reset()
    assert det.check(0.0) is None


# ---------------------------------------------------------------------------------------- matching

def test_image_waits_for_a_later_pose_and_gets_the_interpolated_pose():
    rec = _Recorder()
    sync = _sync(rec)
    sync.add_camera_info(_info_msg())
    assert sync.add_pose(_pose_msg(1.00, _pose_T(0.0))) == []
    assert sync.add_image(_image_msg(1.02), receipt_time=7.0) == []  # pose at 1.02 not known yet
    assert sync.pending_count == 1
    frames = sync.add_pose(_pose_msg(1.04, _pose_T(0.4, 20.0)))
    assert len(frames) == 1 and sync.pending_count == 0 and rec.drops == []
    frame = frames[0]
    np.testing.assert_allclose(frame.cam_to_world, _pose_T(0.2, 10.0), atol=1e-9)
    assert frame.stamp == pytest.approx(1.02) and frame.header.frame_id == "cam" and frame.receipt_time == 7.0
    assert frame.rgb.shape == (6, 8, 3) and frame.camera.width == 8


def test_image_after_its_pose_is_matched_immediately():
    rec = _Recorder()
    sync = _sync(rec)
    sync.add_camera_info(_info_msg())
    sync.add_pose(_pose_msg(1.0, _pose_T(0.0)))
    sync.add_pose(_pose_msg(1.1, _pose_T(1.0)))
    frames = sync.add_image(_image_msg(1.05))
    assert len(frames) == 1
    np.testing.assert_allclose(frames[0].cam_to_world, _pose_T(0.5), atol=1e-9)


def test_drop_reasons():
    rec = _Recorder()
    sync = _sync(rec, max_pose_gap=0.05, max_pending_images=2)
    sync.add_pose(_pose_msg(1.0, _pose_T(0.0)))
    sync.add_image(_image_msg(1.0))
    assert rec.drops == ["no_camera_info"]
    sync.add_camera_info(_info_msg(width=16))
    sync.add_image(_image_msg(1.0))
    assert rec.drops[-1] == "intrinsics_mismatch"
    sync.add_camera_info(_info_msg())
    sync.add_pose(_pose_msg(1.2, _pose_T(1.0)))
    sync.add_image(_image_msg(1.1))
    assert rec.drops[-1] == "pose_gap"
    sync.add_image(_image_msg(0.5))  # backwards: this resets (tested below), then waits for a pose
    rec.resets.clear()
    for t in (0.6, 0.7):
        sync.add_image(_image_msg(t))
    assert rec.drops[-1] == "pose_timeout" and sync.pending_count == 2
    sync.add_image(_image_msg(0.8, encoding="bgr8"))
    bad = _image_msg(0.9)
    bad.step -= 1
    sync.add_image(bad)
    assert rec.drops[-1] == "bad_size"
    bad_info = _info_msg()
    bad_info.k[0] = math.nan
    sync.add_camera_info(bad_info)
    assert rec.drops[-1] == "camera_info_invalid"
    nan_pose = _pose_msg(1.0, _pose_T(0.0))
    nan_pose.pose.position.y = math.nan
    sync.add_pose(nan_pose)
    assert rec.drops[-1] == "pose_not_finite"
    scaled = _pose_msg(1.0, _pose_T(0.0))
    scaled.pose.orientation.w = 2.0
    sync.add_pose(scaled)
    assert rec.drops[-1] == "pose_not_rigid"


def test_backwards_and_forward_jumps_reset_the_buffers():
    rec = _Recorder()
    sync = _sync(rec, max_time_jump=5.0)
    sync.add_camera_info(_info_msg())
    for t in (100.0, 100.1):
        sync.add_pose(_pose_msg(t, _pose_T(t)))
    sync.add_image(_image_msg(100.2))
    assert sync.pending_count == 1 and rec.resets == []
    sync.add_pose(_pose_msg(0.0, _pose_T(0.0)))  # bag restart
    assert len(rec.resets) == 1 and "backwards" in rec.resets[0]
    assert sync.pending_count == 0 and len(sync.poses) == 1
    assert len(sync.cameras) == 1  # intrinsics survive the reset
    sync.add_pose(_pose_msg(0.1, _pose_T(0.1)))
    assert len(sync.add_image(_image_msg(0.05))) == 1  # works right after the reset
    sync.add_image(_image_msg(60.0))
    assert len(rec.resets) == 2 and "forward" in rec.resets[1]


def test_odometry_of_the_body_with_a_static_camera_transform():
    body_from_optical = cv.transform_from_xyz_quat([0.2, 0.0, 0.5, -0.5, 0.5, -0.5, 0.5])
    rec = _Recorder()
    sync = _sync(rec, pose_from_camera=body_from_optical)
    sync.add_camera_info(_info_msg())
    world_from_body = _pose_T(1.0, 90.0)
    sync.add_pose(_pose_msg(1.0, world_from_body, cls=Odometry))
    frames = sync.add_image(_image_msg(1.0))
    assert len(frames) == 1
    T = frames[0].cam_to_world
    np.testing.assert_allclose(T, world_from_body @ body_from_optical, atol=1e-12)
    # the optical axis (z) looks along the body's forward axis, which the 90 degree yaw turned to world +y
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1.0, 0.2, 0.5], atol=1e-12)


def test_an_image_without_frame_id_takes_the_camera_info_frame_id():
    rec = _Recorder()
    sync = _sync(rec)
    info = _info_msg()
    info.header.frame_id = "camera_color_optical_frame"
    sync.add_camera_info(info)
    sync.add_pose(_pose_msg(1.0, _pose_T(0.0)))
    image = _image_msg(1.0)
    image.header.frame_id = ""
    (frame,) = sync.add_image(image)
    assert frame.header.frame_id == "camera_color_optical_frame"
