"""ROS message <-> NumPy conversion: the only module that reads or fills message payloads.

Every function here is pure (no node, no clock, no logging) so the live node, the offline replay and the
tests share exactly one implementation. Conversions never assign a NumPy array to ``msg.data`` (the
generated setter would copy it element by element, ~60 ms/MB): payloads go through ``array.array``.
Errors are raised as :class:`ConversionError` subclasses carrying a short ``reason`` code that callers
count in diagnostics.
"""
from __future__ import annotations

import array
import math
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField
from std_msgs.msg import Header

from riav_core.text import clip_repr
from riav_ros.messages.drop_error import DropError

__all__ = [
    "ConversionError", "ImageError", "CameraInfoError", "PoseError",
    "IMAGE_ENCODINGS", "COLOR_ENCODINGS", "DISTORTION_COEFFICIENTS", "CameraModel",
    "DEFAULT_MAX_IMAGE_PIXELS", "CAMERA_PIXELS_FACTOR", "image_pixel_limit", "check_image_pixels",
    "stamp_to_seconds", "seconds_to_stamp", "copy_header",
    "image_to_numpy", "image_to_rgb8", "numpy_to_image", "depth_to_image", "depth_to_millimetres",
    "DEPTH_ENCODINGS", "MAX_DEPTH_MM",
    "camera_info_to_camera", "make_camera_info",
    "depth_to_pointcloud", "pointcloud_to_numpy", "pack_rgb", "unpack_rgb",
    "quaternion_to_matrix", "matrix_to_quaternion", "transform_from_xyz_quat",
    "check_rigid_transform", "pose_msg_to_cam_to_world", "cam_to_world_to_pose_msg",
]


class ConversionError(DropError, ValueError):
    """A message that cannot be converted; ``reason`` is a short, stable code for drop counters."""


class ImageError(ConversionError):
    """Malformed or unsupported sensor_msgs/Image."""


class CameraInfoError(ConversionError):
    """Unusable sensor_msgs/CameraInfo (intrinsics missing, non-finite or non-positive)."""


class PoseError(ConversionError):
    """A pose that is not finite or not a rigid transform."""


# encoding -> (dtype of one channel, channels). REP 104 / sensor_msgs image_encodings names.
IMAGE_ENCODINGS: dict[str, tuple[np.dtype, int]] = {
    "rgb8": (np.dtype(np.uint8), 3),
    "bgr8": (np.dtype(np.uint8), 3),
    "rgba8": (np.dtype(np.uint8), 4),
    "bgra8": (np.dtype(np.uint8), 4),
    "mono8": (np.dtype(np.uint8), 1),
    "mono16": (np.dtype(np.uint16), 1),
    "8UC1": (np.dtype(np.uint8), 1),
    "8UC3": (np.dtype(np.uint8), 3),
    "16UC1": (np.dtype(np.uint16), 1),
    "32FC1": (np.dtype(np.float32), 1),
}
# Encodings the depth model accepts as its colour input. 16UC1 is left out on purpose: by convention it
# carries depth in millimetres, not intensity, and feeding it to a photometric matcher is never intended.
COLOR_ENCODINGS = frozenset({"rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16"})


# ---------------------------------------------------------------------------------------------- time

def stamp_to_seconds(stamp: Time) -> float:
    """builtin_interfaces/Time -> float seconds (float64 keeps ~0.2 us at epoch-sized stamps)."""
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_to_stamp(seconds: float) -> Time:
    """Float seconds -> builtin_interfaces/Time, rounded to the nearest nanosecond."""
    total_ns = int(round(seconds * 1e9))
    return Time(sec=total_ns // 1_000_000_000, nanosec=total_ns % 1_000_000_000)


def copy_header(header: Header) -> Header:
    """A new Header with the same stamp and frame_id (outputs must not alias their input's header)."""
    return Header(stamp=Time(sec=header.stamp.sec, nanosec=header.stamp.nanosec), frame_id=header.frame_id)


def _fill_bytes(buffer: Any) -> array.array:
    """Copy any contiguous buffer into the array.array that message ``data`` setters take as a memcpy."""
    data = array.array("B")
    data.frombytes(buffer)
    return data


# --------------------------------------------------------------------------------------------- images

# Largest image accepted before any camera_info has said how large the camera's images are (an 8K-class
# frame); once one has, images up to CAMERA_PIXELS_FACTOR times its width x height are accepted. Why a limit
# at all: a 65 KB PNG can declare 8192 x 8192 pixels (192 MiB as RGB), and OpenCV's own ceiling is 2**30.
DEFAULT_MAX_IMAGE_PIXELS = 33_000_000
CAMERA_PIXELS_FACTOR = 4


def image_pixel_limit(max_image_pixels: int = 0, largest_camera_pixels: int = 0) -> int:
    """The most pixels an image may have: ``max_image_pixels`` when set (> 0), else the automatic rule
    (CAMERA_PIXELS_FACTOR x the largest camera_info width x height seen, or DEFAULT_MAX_IMAGE_PIXELS before any)."""
    if max_image_pixels > 0:
        return int(max_image_pixels)
    if largest_camera_pixels > 0:
        return CAMERA_PIXELS_FACTOR * int(largest_camera_pixels)
    return DEFAULT_MAX_IMAGE_PIXELS


def check_image_pixels(width: int, height: int, max_pixels: int, what: str) -> None:
    """ImageError ``image_too_large`` when a width x height (from a header, before decoding) exceeds ``max_pixels``."""
    pixels = int(width) * int(height)
    if pixels > max_pixels:
        raise ImageError("image_too_large", f"{what} is {int(width)}x{int(height)} = {pixels} pixels, more than "
                         f"the limit of {max_pixels} (max_image_pixels)")


def image_to_numpy(msg: Image) -> np.ndarray:
    """Image -> (H, W) or (H, W, C) array in native byte order.

    Zero-copy when rows are unpadded and the byte order is native; padded ``step`` and big-endian data are
    copied once. Raises ImageError for unknown encodings and for step/size inconsistencies.
    """
    if msg.encoding not in IMAGE_ENCODINGS:
        raise ImageError("unknown_encoding", f"encoding {clip_repr(msg.encoding)} is not supported")
    dtype, channels = IMAGE_ENCODINGS[msg.encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = width * channels * dtype.itemsize
    if height <= 0 or width <= 0:
        raise ImageError("bad_size", f"image is {width}x{height}")
    if step < row_bytes:
        raise ImageError("bad_size", f"step {step} < width*bytes_per_pixel {row_bytes}")
    if len(msg.data) != step * height:
        raise ImageError("bad_size", f"data has {len(msg.data)} bytes, step*height is {step * height}")
    raw = np.frombuffer(msg.data, dtype=np.uint8).reshape(height, step)[:, :row_bytes]
    if step != row_bytes:
        raw = np.ascontiguousarray(raw)
    wire_dtype = dtype.newbyteorder(">" if msg.is_bigendian else "<")
    pixels = raw.view(wire_dtype)
    if not wire_dtype.isnative:
        pixels = pixels.astype(dtype)
    shape = (height, width, channels) if channels > 1 else (height, width)
    return pixels.reshape(shape)


def image_to_rgb8(msg: Image, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """Any colour encoding in COLOR_ENCODINGS -> contiguous (H, W, 3) uint8 RGB, what the model consumes.

    mono16 keeps its top 8 bits (full-scale mapping, the same for every frame, so photometric matching
    across frames stays consistent; a per-frame normalisation would not). An image of more than
    ``max_pixels`` is refused before its RGB copy is allocated.
    """
    if msg.encoding not in COLOR_ENCODINGS:
        raise ImageError("unknown_encoding", f"encoding {clip_repr(msg.encoding)} is not a colour/mono image encoding")
    check_image_pixels(msg.width, msg.height, max_pixels, "image")
    pixels = image_to_numpy(msg)
    enc = msg.encoding
    if enc == "rgb8":
        return np.ascontiguousarray(pixels)
    if enc == "bgr8":
        return np.ascontiguousarray(pixels[..., ::-1])
    if enc == "rgba8":
        return np.ascontiguousarray(pixels[..., :3])
    if enc == "bgra8":
        return np.ascontiguousarray(pixels[..., 2::-1])
    if enc == "mono16":
        pixels = (pixels >> 8).astype(np.uint8)
    return np.repeat(pixels[..., None], 3, axis=2)


def numpy_to_image(
    array_hw: np.ndarray,
    encoding: str,
    header: Header | None = None,
    *,
    step: int | None = None,
    big_endian: bool = False,
) -> Image:
    """(H, W[, C]) array -> Image with the given encoding.

    ``step`` larger than the packed row width pads every row with zeros and ``big_endian`` byte-swaps the
    payload: both exist so tests can produce the unusual-but-legal messages real drivers send.
    """
    if encoding not in IMAGE_ENCODINGS:
        raise ImageError("unknown_encoding", f"encoding {clip_repr(encoding)} is not supported")
    dtype, channels = IMAGE_ENCODINGS[encoding]
    pixels = np.asarray(array_hw)
    expected_ndim = 3 if channels > 1 else 2
    if pixels.ndim == 3 and channels == 1 and pixels.shape[2] == 1:
        pixels = pixels[..., 0]
    if pixels.ndim != expected_ndim or (channels > 1 and pixels.shape[2] != channels):
        raise ImageError("bad_size", f"array of shape {pixels.shape} does not fit encoding {encoding}")
    height, width = pixels.shape[:2]
    wire = pixels.astype(dtype.newbyteorder(">" if big_endian else "<"), copy=False)
    row_bytes = width * channels * dtype.itemsize
    step = row_bytes if step is None else int(step)
    if step < row_bytes:
        raise ImageError("bad_size", f"step {step} < packed row width {row_bytes}")
    rows = np.ascontiguousarray(wire).reshape(height, row_bytes // dtype.itemsize).view(np.uint8)
    if step != row_bytes:
        padded = np.zeros((height, step), dtype=np.uint8)
        padded[:, :row_bytes] = rows
        rows = padded
    msg = Image(height=height, width=width, encoding=encoding, is_bigendian=int(big_endian), step=step)
    if header is not None:
        msg.header = copy_header(header)
    msg.data = _fill_bytes(np.ascontiguousarray(rows).reshape(-1))
    return msg


DEPTH_ENCODINGS = ("32FC1", "16UC1")  # REP 118: float metres (NaN invalid) or uint16 millimetres (0 invalid)
MAX_DEPTH_MM = 65535  # the farthest 16UC1 depth, 65.535 m


def depth_to_millimetres(metres: np.ndarray) -> np.ndarray:
    """Float metres -> uint16 millimetres, rounded to the nearest; NaN, <= 0 and beyond 65.535 m become 0.

    Why 0 and not the largest value: REP 118 reserves 0 for "no depth", so a depth that does not fit is
    reported as unknown rather than as a wrong, nearer distance.
    """
    values = np.asarray(metres, dtype=np.float64) * 1000.0
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(values) & (values >= 0.5) & (values < MAX_DEPTH_MM + 0.5)
    return np.where(valid, np.rint(np.where(valid, values, 0.0)), 0.0).astype(np.uint16)


def depth_to_image(values: np.ndarray, header: Header, encoding: str = "32FC1") -> Image:
    """(H, W) float metres -> depth Image as REP 118 defines it: 32FC1 metres (NaN invalid) or 16UC1 mm (0 invalid).

    Depth is measured along the optical axis.
    """
    if encoding == "16UC1":
        return numpy_to_image(depth_to_millimetres(values), "16UC1", header)
    if encoding != "32FC1":
        raise ImageError("unknown_encoding", f"depth encoding {clip_repr(encoding)} is not one of "
                         f"{', '.join(DEPTH_ENCODINGS)}")
    return numpy_to_image(np.asarray(values, dtype=np.float32), "32FC1", header)


# ------------------------------------------------------------------------------------------ cameras

# Number of D coefficients of each distortion model the node can undistort (sensor_msgs/CameraInfo:
# plumb_bob k1 k2 t1 t2 k3; rational_polynomial adds k4 k5 k6; equidistant is OpenCV's fisheye k1..k4).
DISTORTION_COEFFICIENTS = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4, "fisheye": 4}


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of one camera_info: K in pixels, distortion model name and coefficients, image size."""

    K: np.ndarray  # (3, 3) float64
    distortion_model: str
    D: np.ndarray  # (n,) float64
    width: int  # 0 when the camera_info leaves it unset
    height: int
    frame_id: str = ""

    @property
    def has_distortion(self) -> bool:
        """True when any coefficient is non-zero, i.e. the image must be undistorted before use."""
        return bool(self.D.size) and bool(np.any(np.abs(self.D) > 1e-12))


def camera_info_to_camera(msg: CameraInfo, rectified: bool = False) -> CameraModel:
    """CameraInfo -> CameraModel, rejecting intrinsics a pinhole projection cannot use and D of the wrong length.

    ``rectified``: the image is already rectified (image_rect), so its intrinsics are P[0:3, 0:3] and there
    is nothing to undistort (D is dropped), as image_pipeline treats a rectified stream.
    """
    if rectified:
        K = np.asarray(msg.p, dtype=np.float64).reshape(3, 4)[:, :3].copy()
        D = np.zeros(0)
        if not np.any(K):
            raise CameraInfoError("camera_info_invalid", "input_rectified needs the projection matrix P, which is zero")
    else:
        K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3).copy()
        D = np.asarray(msg.d, dtype=np.float64).copy()
    if not np.all(np.isfinite(K)) or not np.all(np.isfinite(D)):
        raise CameraInfoError("camera_info_invalid", "K or D contains NaN/inf")
    if K[0, 0] <= 0.0 or K[1, 1] <= 0.0:
        raise CameraInfoError("camera_info_invalid", f"focal lengths must be > 0 (fx={K[0, 0]}, fy={K[1, 1]})")
    if not np.allclose(K[2], (0.0, 0.0, 1.0)):
        raise CameraInfoError("camera_info_invalid", f"last row of K is {K[2].tolist()}, expected [0, 0, 1]")
    expected = DISTORTION_COEFFICIENTS.get(str(msg.distortion_model))
    if D.size and expected is not None and D.size != expected:  # empty D: no distortion, in any model
        raise CameraInfoError("camera_info_invalid", f"{msg.distortion_model} has {expected} D coefficients, "
                              f"got {D.size}")
    return CameraModel(K=K, distortion_model=str(msg.distortion_model), D=D, width=int(msg.width),
                       height=int(msg.height), frame_id=str(msg.header.frame_id))


def make_camera_info(header: Header, K: np.ndarray, width: int, height: int) -> CameraInfo:
    """A distortion-free CameraInfo for an output image: K, identity R, P = [K | 0], zero plumb_bob D."""
    msg = CameraInfo(width=int(width), height=int(height), distortion_model="plumb_bob")
    msg.header = copy_header(header)
    msg.d = array.array("d", [0.0] * 5)
    msg.k = np.asarray(K, dtype=np.float64).reshape(9)
    msg.r = np.eye(3).reshape(9)
    P = np.zeros((3, 4))
    P[:, :3] = K
    msg.p = P.reshape(12)
    return msg


# ----------------------------------------------------------------------------------- point clouds

_CLOUD_DTYPE = np.dtype({"names": ["x", "y", "z", "rgb"], "formats": ["<f4"] * 4,
                         "offsets": [0, 4, 8, 12], "itemsize": 16})
_CLOUD_FIELDS = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                 for i, n in enumerate(("x", "y", "z", "rgb"))]
_POINTFIELD_DTYPES = {PointField.INT8: "i1", PointField.UINT8: "u1", PointField.INT16: "i2",
                      PointField.UINT16: "u2", PointField.INT32: "i4", PointField.UINT32: "u4",
                      PointField.FLOAT32: "f4", PointField.FLOAT64: "f8"}


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 -> (...) float32 whose bits are 0x00RRGGBB (the RViz/PCL packed-rgb convention)."""
    rgb = np.asarray(rgb, dtype=np.uint32)
    packed = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
    return packed.astype(np.uint32).view(np.float32)


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """Inverse of pack_rgb: float32 with 0x00RRGGBB bits -> (..., 3) uint8."""
    bits = np.array(packed, dtype=np.float32).view(np.uint32)
    return np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF], axis=-1).astype(np.uint8)


def depth_to_pointcloud(
    depth: np.ndarray,
    K: np.ndarray,
    header: Header,
    rgb: np.ndarray | None = None,
    *,
    stride: int = 1,
    min_depth: float = 0.0,
    max_depth: float = math.inf,
) -> PointCloud2:
    """Depth (H, W) metres + K (+ RGB (H, W, 3)) -> organised PointCloud2 in the optical frame.

    Fields x, y, z, rgb (float32, 16-byte points). ``stride`` keeps every stride-th pixel in both
    directions; the cloud stays organised (height x width of the kept grid). Pixels with non-finite depth
    or depth outside [min_depth, max_depth] get NaN coordinates (is_dense is False), colour is kept.
    """
    stride = max(1, int(stride))
    depth = np.asarray(depth, dtype=np.float32)
    rows = np.arange(0, depth.shape[0], stride)
    cols = np.arange(0, depth.shape[1], stride)
    z = depth[::stride, ::stride]
    valid = np.isfinite(z) & (z >= min_depth) & (z <= max_depth)
    z = np.where(valid, z, np.float32(np.nan))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    points = np.empty(z.shape, dtype=_CLOUD_DTYPE)
    points["x"] = ((cols[None, :] - cx) / fx).astype(np.float32) * z
    points["y"] = ((rows[:, None] - cy) / fy).astype(np.float32) * z
    points["z"] = z
    if rgb is None:
        points["rgb"] = pack_rgb(np.full(z.shape + (3,), 255, dtype=np.uint8))
    else:
        points["rgb"] = pack_rgb(np.asarray(rgb)[::stride, ::stride, :3])
    msg = PointCloud2(height=z.shape[0], width=z.shape[1], fields=list(_CLOUD_FIELDS), is_bigendian=False,
                      point_step=_CLOUD_DTYPE.itemsize, row_step=_CLOUD_DTYPE.itemsize * z.shape[1],
                      is_dense=False)
    msg.header = copy_header(header)
    msg.data = _fill_bytes(points.reshape(-1).view(np.uint8))
    return msg


def pointcloud_to_numpy(msg: PointCloud2) -> np.ndarray:
    """PointCloud2 -> structured array of shape (height, width) built from its own ``fields``."""
    names, formats, offsets = [], [], []
    endian = ">" if msg.is_bigendian else "<"
    for field in msg.fields:
        names.append(field.name)
        base = endian + _POINTFIELD_DTYPES[field.datatype]
        formats.append(base if field.count == 1 else (base, (field.count,)))
        offsets.append(field.offset)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": msg.point_step})
    rows = np.frombuffer(msg.data, dtype=np.uint8).reshape(msg.height, msg.row_step)
    return np.ascontiguousarray(rows[:, : msg.width * msg.point_step]).view(dtype).reshape(msg.height, msg.width)


# ------------------------------------------------------------------------------------------- poses

def quaternion_to_matrix(q_xyzw: Iterable[float]) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> 3x3 rotation matrix."""
    x, y, z, w = (float(v) for v in q_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> unit quaternion (x, y, z, w) with w >= 0 (Shepperd's branch on the largest term)."""
    R = np.asarray(R, dtype=np.float64)
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


# A quaternion whose norm is this far from 1 is not "a slightly unnormalised rotation" but garbage.
QUATERNION_NORM_TOLERANCE = 1e-2


def _unit_quaternion(q_xyzw: Iterable[float]) -> np.ndarray:
    q = np.asarray(list(q_xyzw), dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise PoseError("pose_not_finite", f"orientation {q.tolist()} is not finite")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise PoseError("pose_not_rigid", f"orientation quaternion has norm {norm:.4f}, so it is not a rotation")
    return q / norm


def transform_from_xyz_quat(values: Iterable[float]) -> np.ndarray:
    """[x, y, z, qx, qy, qz, qw] -> 4x4 rigid transform (the static_transform_publisher argument order)."""
    values = [float(v) for v in values]
    if len(values) != 7:
        raise PoseError("pose_not_rigid", f"expected 7 numbers (x y z qx qy qz qw), got {len(values)}")
    if not all(math.isfinite(v) for v in values[:3]):
        raise PoseError("pose_not_finite", f"translation {values[:3]} is not finite")
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(_unit_quaternion(values[3:]))
    T[:3, 3] = values[:3]
    return T


def check_rigid_transform(T: np.ndarray, tolerance: float = 1e-3) -> np.ndarray:
    """Return T as a float64 4x4 if it is a finite rigid transform (R orthonormal, det +1), else raise PoseError."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise PoseError("pose_not_rigid", f"transform has shape {T.shape}, expected (4, 4)")
    if not np.all(np.isfinite(T)):
        raise PoseError("pose_not_finite", "transform contains NaN/inf")
    R = T[:3, :3]
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0), atol=tolerance):
        raise PoseError("pose_not_rigid", f"last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    if np.max(np.abs(R.T @ R - np.eye(3))) > tolerance or np.linalg.det(R) <= 0.0:
        raise PoseError("pose_not_rigid", "rotation block is not orthonormal with det +1")
    return T


def pose_msg_to_cam_to_world(msg: Any, pose_from_camera: np.ndarray | None = None) -> np.ndarray:
    """PoseStamped / Odometry / PoseWithCovarianceStamped / Pose -> 4x4 camera-to-world (OpenCV optical).

    The message is world_from_pose (the pose of its frame in the fixed world frame). ``pose_from_camera``
    is the static pose of the camera optical frame in that frame (identity when the message already
    describes the optical frame): cam_to_world = world_from_pose @ pose_from_camera.
    """
    pose = msg
    while not hasattr(pose, "orientation"):  # unwrap Odometry.pose.pose, PoseStamped.pose, ...
        if not hasattr(pose, "pose"):
            raise PoseError("pose_not_rigid", f"{type(msg).__name__} carries no pose")
        pose = pose.pose
    p, o = pose.position, pose.orientation
    translation = (p.x, p.y, p.z)
    if not all(math.isfinite(v) for v in translation):
        raise PoseError("pose_not_finite", f"position {translation} is not finite")
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(_unit_quaternion((o.x, o.y, o.z, o.w)))
    T[:3, 3] = translation
    if pose_from_camera is not None:
        T = T @ pose_from_camera
    return T


def cam_to_world_to_pose_msg(cam_to_world: np.ndarray, header: Header) -> PoseStamped:
    """4x4 camera-to-world -> PoseStamped in ``header``'s frame (the inverse of pose_msg_to_cam_to_world)."""
    msg = PoseStamped(header=header)
    p, o = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in cam_to_world[:3, 3])
    o.x, o.y, o.z, o.w = (float(v) for v in matrix_to_quaternion(np.asarray(cam_to_world)[:3, :3]))
    return msg
