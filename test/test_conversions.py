"""Known-answer and round-trip tests of riav_ros.messages.conversions (no DDS)."""
from __future__ import annotations

import array
import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Header

from riav_core.geometry import resize_intrinsics
from riav_ros.messages import conversions as cv

HEADER = Header(frame_id="cam_optical")
HEADER.stamp.sec, HEADER.stamp.nanosec = 1_700_000_000, 123_456_789


def _random(shape, dtype, seed=0):
    rng = np.random.default_rng(seed)
    if np.dtype(dtype).kind == "f":
        return rng.standard_normal(shape).astype(dtype)
    return rng.integers(0, np.iinfo(dtype).max, size=shape, dtype=dtype)


# ------------------------------------------------------------------------------------------------ images

@pytest.mark.parametrize("encoding", sorted(cv.IMAGE_ENCODINGS))
@pytest.mark.parametrize("padding", [0, 7])
@pytest.mark.parametrize("big_endian", [False, True])
def test_image_round_trip_every_encoding_padded_and_big_endian(encoding, padding, big_endian):
    dtype, channels = cv.IMAGE_ENCODINGS[encoding]
    shape = (5, 7, channels) if channels > 1 else (5, 7)
    pixels = _random(shape, dtype)
    row = 7 * channels * dtype.itemsize
    msg = cv.numpy_to_image(pixels, encoding, HEADER, step=row + padding, big_endian=big_endian)
    assert (msg.height, msg.width, msg.step, msg.is_bigendian) == (5, 7, row + padding, int(big_endian))
    assert isinstance(msg.data, array.array) and len(msg.data) == msg.step * 5
    assert msg.header.stamp == HEADER.stamp and msg.header.frame_id == "cam_optical"
    back = cv.image_to_numpy(msg)
    assert back.dtype == dtype and back.shape == shape
    np.testing.assert_array_equal(back, pixels)


def test_big_endian_bytes_on_the_wire_are_big_endian():
    msg = cv.numpy_to_image(np.array([[0x0102]], dtype=np.uint16), "mono16", big_endian=True)
    assert bytes(msg.data) == b"\x01\x02"
    assert cv.image_to_numpy(msg)[0, 0] == 0x0102


def test_unpadded_native_image_is_a_zero_copy_view():
    msg = cv.numpy_to_image(_random((4, 6, 3), np.uint8), "rgb8")
    view = cv.image_to_numpy(msg)
    view[0, 0, 0] ^= 0xFF
    assert msg.data[0] == view[0, 0, 0]


def test_colour_conversion_to_rgb8():
    rgb = _random((3, 4, 3), np.uint8)
    alpha = np.full((3, 4, 1), 9, np.uint8)
    expected = {
        "rgb8": rgb, "bgr8": rgb[..., ::-1], "rgba8": np.concatenate([rgb, alpha], 2),
        "bgra8": np.concatenate([rgb[..., ::-1], alpha], 2),
    }
    for encoding, wire in expected.items():
        out = cv.image_to_rgb8(cv.numpy_to_image(wire, encoding))
        assert out.flags.c_contiguous and out.dtype == np.uint8
        np.testing.assert_array_equal(out, rgb, err_msg=encoding)
    mono = _random((3, 4), np.uint8)
    np.testing.assert_array_equal(cv.image_to_rgb8(cv.numpy_to_image(mono, "mono8")), np.dstack([mono] * 3))
    mono16 = np.array([[0, 255, 256, 65535]], dtype=np.uint16)
    out = cv.image_to_rgb8(cv.numpy_to_image(mono16, "mono16", big_endian=True))
    np.testing.assert_array_equal(out[..., 0], [[0, 0, 1, 255]])


@pytest.mark.parametrize("mutate, reason", [
    (lambda m: setattr(m, "encoding", "yuv422"), "unknown_encoding"),
    (lambda m: setattr(m, "step", m.step - 1), "bad_size"),
    (lambda m: setattr(m, "height", m.height + 1), "bad_size"),
    (lambda m: setattr(m, "data", array.array("B", bytes(len(m.data) - 3))), "bad_size"),
    (lambda m: setattr(m, "width", 0), "bad_size"),
])
def test_malformed_images_raise_with_a_reason(mutate, reason):
    msg = cv.numpy_to_image(_random((4, 6, 3), np.uint8), "rgb8")
    mutate(msg)
    with pytest.raises(cv.ImageError) as err:
        cv.image_to_rgb8(msg)
    assert err.value.reason == reason


def test_depth_encodings_are_not_colour_input():
    for encoding in ("16UC1", "32FC1"):
        msg = cv.numpy_to_image(np.zeros((2, 2), cv.IMAGE_ENCODINGS[encoding][0]), encoding)
        with pytest.raises(cv.ImageError, match="unknown_encoding"):
            cv.image_to_rgb8(msg)


def test_depth_to_image_is_rep118_32fc1():
    depth = np.array([[1.5, np.nan], [0.25, 20.0]], dtype=np.float32)
    msg = cv.depth_to_image(depth, HEADER)
    assert (msg.encoding, msg.step, msg.is_bigendian, msg.width, msg.height) == ("32FC1", 8, 0, 2, 2)
    np.testing.assert_array_equal(np.frombuffer(msg.data, "<f4").reshape(2, 2), depth)


# ----------------------------------------------------------------------------------------------- cameras

def _camera_info(fx=100.0, fy=110.0, cx=79.5, cy=63.5, width=160, height=128, d=(), model="plumb_bob"):
    msg = CameraInfo(width=width, height=height, distortion_model=model)
    msg.header = HEADER
    msg.k = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64)
    msg.d = array.array("d", d)
    return msg


def test_camera_info_to_camera():
    cam = cv.camera_info_to_camera(_camera_info(d=(0.0,) * 5))
    np.testing.assert_array_equal(cam.K, [[100, 0, 79.5], [0, 110, 63.5], [0, 0, 1]])
    assert (cam.width, cam.height, cam.frame_id, cam.has_distortion) == (160, 128, "cam_optical", False)
    assert cv.camera_info_to_camera(_camera_info(d=(0.1, 0, 0, 0, 0))).has_distortion


@pytest.mark.parametrize("kwargs", [dict(fx=0.0), dict(fy=-1.0), dict(cx=math.nan), dict(d=(math.inf,))])
def test_unusable_camera_info_raises(kwargs):
    with pytest.raises(cv.CameraInfoError):
        cv.camera_info_to_camera(_camera_info(**kwargs))


@pytest.mark.parametrize("model, n_coefficients", [
    ("plumb_bob", 3), ("plumb_bob", 4), ("plumb_bob", 8), ("rational_polynomial", 5), ("equidistant", 5),
    ("fisheye", 2)])
def test_d_of_the_wrong_length_for_its_model_is_refused(model, n_coefficients):
    with pytest.raises(cv.CameraInfoError) as err:
        cv.camera_info_to_camera(_camera_info(d=(0.01,) * n_coefficients, model=model))
    assert err.value.reason == "camera_info_invalid" and f"got {n_coefficients}" in err.value.detail


@pytest.mark.parametrize("model, n_coefficients", [
    ("plumb_bob", 5), ("rational_polynomial", 8), ("equidistant", 4), ("fisheye", 4), ("plumb_bob", 0),
    ("equidistant", 0), ("kannala_brandt_unknown", 3)])
def test_d_that_fits_its_model_or_an_empty_d_is_accepted(model, n_coefficients):
    cam = cv.camera_info_to_camera(_camera_info(d=(0.01,) * n_coefficients, model=model))
    assert (cam.distortion_model, cam.D.size) == (model, n_coefficients)  # unknown models: unsupported_distortion


def test_all_zero_camera_info_is_rejected():
    with pytest.raises(cv.CameraInfoError):
        cv.camera_info_to_camera(CameraInfo())


def test_resize_intrinsics_keeps_the_image_centre_at_the_centre():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    K2 = resize_intrinsics(K, (640, 480), (320, 240))
    np.testing.assert_allclose(K2, [[250, 0, 159.5], [0, 250, 119.5], [0, 0, 1]])


def test_make_camera_info_is_distortion_free_and_matches_k():
    K = np.array([[50.0, 0, 47.5], [0, 55.0, 31.5], [0, 0, 1]])
    msg = cv.make_camera_info(HEADER, K, 96, 64)
    assert (msg.width, msg.height, msg.distortion_model) == (96, 64, "plumb_bob")
    assert list(msg.d) == [0.0] * 5 and msg.header.frame_id == "cam_optical"
    np.testing.assert_array_equal(msg.k.reshape(3, 3), K)
    np.testing.assert_array_equal(msg.p.reshape(3, 4)[:, :3], K)
    np.testing.assert_array_equal(msg.r.reshape(3, 3), np.eye(3))


# ------------------------------------------------------------------------------------------ point clouds

def test_pointcloud_back_projects_in_the_optical_frame():
    K = np.array([[10.0, 0, 1.0], [0, 20.0, 1.0], [0, 0, 1]])
    depth = np.full((3, 4), 2.0, dtype=np.float32)
    depth[0, 0] = np.nan
    depth[2, 3] = 50.0  # beyond max_depth
    rgb = np.zeros((3, 4, 3), np.uint8)
    rgb[1, 2] = (255, 128, 1)
    msg = cv.depth_to_pointcloud(depth, K, HEADER, rgb, max_depth=10.0)
    assert (msg.height, msg.width, msg.point_step, msg.row_step, msg.is_dense) == (3, 4, 16, 64, False)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "rgb"]
    assert msg.header.frame_id == "cam_optical"
    pts = cv.pointcloud_to_numpy(msg)
    # pixel (u=2, v=1): x = (2 - 1) / 10 * 2 = 0.2, y = (1 - 1) / 20 * 2 = 0, z = 2
    np.testing.assert_allclose([pts["x"][1, 2], pts["y"][1, 2], pts["z"][1, 2]], [0.2, 0.0, 2.0], rtol=1e-6)
    np.testing.assert_allclose(pts["y"][2, 0], (2 - 1) / 20 * 2, rtol=1e-6)
    assert np.isnan(pts["x"][0, 0]) and np.isnan(pts["z"][2, 3])
    assert cv.unpack_rgb(pts["rgb"][1, 2]).tolist() == [255, 128, 1]
    assert pts["rgb"][1, 2].view(np.uint32) == 0x00FF8001


def test_pointcloud_stride_keeps_an_organised_grid():
    K = np.array([[10.0, 0, 5.0], [0, 10.0, 5.0], [0, 0, 1]])
    depth = np.arange(1, 1 + 7 * 9, dtype=np.float32).reshape(7, 9) / 10
    pts = cv.pointcloud_to_numpy(cv.depth_to_pointcloud(depth, K, HEADER, stride=4, max_depth=100))
    assert pts.shape == (2, 3)
    np.testing.assert_allclose(pts["z"], depth[::4, ::4])
    np.testing.assert_allclose(pts["x"][1, 2], (8 - 5) / 10 * depth[4, 8], rtol=1e-6)


# ------------------------------------------------------------------------------------------------- poses

def test_quaternion_matrix_round_trip_and_known_rotation():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        q = q if q[3] >= 0 else -q
        R = cv.quaternion_to_matrix(q)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(cv.matrix_to_quaternion(R), q, atol=1e-12)
    # 90 degrees about z maps x to y
    s = math.sqrt(0.5)
    np.testing.assert_allclose(cv.quaternion_to_matrix((0, 0, s, s)) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_body_to_optical_quaternion_documented_in_the_readme():
    # optical z = body x (forward), optical x = -body y (right), optical y = -body z (down)
    T = cv.transform_from_xyz_quat([0.1, 0.0, 0.2, -0.5, 0.5, -0.5, 0.5])
    np.testing.assert_allclose(T[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0.1, 0.0, 0.2])


def _pose_stamped(x=1.0, y=2.0, z=3.0, q=(0.0, 0.0, 0.0, 1.0)):
    msg = PoseStamped(header=HEADER)
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = q
    return msg


def test_pose_stamped_and_odometry_to_cam_to_world():
    s = math.sqrt(0.5)
    T = cv.pose_msg_to_cam_to_world(_pose_stamped(q=(0, 0, s, s)))
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    odom = Odometry(header=HEADER)
    odom.pose.pose = _pose_stamped(q=(0, 0, s, s)).pose
    np.testing.assert_allclose(cv.pose_msg_to_cam_to_world(odom), T)
    body_from_camera = cv.transform_from_xyz_quat([0.5, 0, 0, 0, 0, 0, 1])
    T2 = cv.pose_msg_to_cam_to_world(odom, body_from_camera)
    np.testing.assert_allclose(T2[:3, 3], [1, 2.5, 3], atol=1e-12)  # 0.5 m along the body x, which points to world y


def test_slightly_unnormalised_quaternion_is_normalised():
    T = cv.pose_msg_to_cam_to_world(_pose_stamped(q=(0.0, 0.0, 0.0, 1.004)))
    np.testing.assert_allclose(T[:3, :3], np.eye(3))


@pytest.mark.parametrize("kwargs, reason", [
    (dict(x=math.nan), "pose_not_finite"),
    (dict(q=(0.0, math.nan, 0.0, 1.0)), "pose_not_finite"),
    (dict(q=(0.0, 0.0, 0.0, 0.0)), "pose_not_rigid"),
    (dict(q=(1.0, 1.0, 0.0, 1.0)), "pose_not_rigid"),
])
def test_bad_poses_raise_with_a_reason(kwargs, reason):
    with pytest.raises(cv.PoseError) as err:
        cv.pose_msg_to_cam_to_world(_pose_stamped(**kwargs))
    assert err.value.reason == reason


@pytest.mark.parametrize("matrix", [np.diag([2.0, 1, 1, 1]), np.diag([-1.0, 1, 1, 1]),
                                    np.full((4, 4), np.nan), np.eye(3)])
def test_check_rigid_transform_rejects_non_rotations(matrix):
    with pytest.raises(cv.PoseError):
        cv.check_rigid_transform(matrix)


def test_stamp_conversions():
    assert cv.stamp_to_seconds(HEADER.stamp) == pytest.approx(1_700_000_000.123456789, abs=1e-6)
    stamp = cv.seconds_to_stamp(12.5)
    assert (stamp.sec, stamp.nanosec) == (12, 500_000_000)
    copy = cv.copy_header(HEADER)
    assert copy == HEADER and copy is not HEADER and copy.stamp is not HEADER.stamp


def test_an_unbounded_encoding_string_is_echoed_cut_short():
    msg = cv.numpy_to_image(np.zeros((2, 2, 3), np.uint8), "rgb8")
    msg.encoding = "yuv" * 100_000
    with pytest.raises(cv.ImageError) as err:
        cv.image_to_rgb8(msg)
    assert err.value.reason == "unknown_encoding" and "'yuvyuv" in err.value.detail
    assert len(err.value.detail) < 150, len(err.value.detail)


def test_a_pose_message_round_trips_a_camera_to_world_matrix():
    from std_msgs.msg import Header

    c, s = np.cos(0.3), np.sin(0.3)
    T = np.array([[c, 0.0, s, 1.5], [0.0, 1.0, 0.0, -0.25], [-s, 0.0, c, 2.0], [0.0, 0.0, 0.0, 1.0]])
    msg = cv.cam_to_world_to_pose_msg(T, Header(frame_id="map"))
    assert msg.header.frame_id == "map"
    assert (msg.pose.position.x, msg.pose.position.y, msg.pose.position.z) == (1.5, -0.25, 2.0)
    q = msg.pose.orientation  # a rotation of 0.3 rad about y: (0, sin 0.15, 0, cos 0.15)
    np.testing.assert_allclose([q.x, q.y, q.z, q.w], [0.0, np.sin(0.15), 0.0, np.cos(0.15)], atol=1e-12)
    np.testing.assert_allclose(cv.pose_msg_to_cam_to_world(msg), T, atol=1e-12)
