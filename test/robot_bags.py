"""Bags as robots record them, written by the independent ``rosbags`` library (MCAP or sqlite3).

The scene is the demo bag's (riav_core's synthetic renderer, same seed, frame stamps and intrinsics), so a
replay of one of these bags can be compared with a replay of ``make_demo_bag``. What differs is the robot
side: images as CompressedImage (PNG is lossless, JPEG is not), ground truth as raw 32FC1 or as
``compressedDepth`` PNG (16UC1 millimetres), and camera poses only through TF: ``/tf_static`` holds
map->odom and base_link->camera_optical, ``/tf`` a moving odom->base_link at every image stamp plus one
half-way between frames.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from riav_core.data.synthetic import make_sequence
from riav_ros.messages.conversions import matrix_to_quaternion, quaternion_to_matrix
from riav_ros.tools.demo import DEMO_SEED, START_NS

STORE = get_typestore(Stores.ROS2_JAZZY)
T = STORE.types
WORLD, ODOM, BASE, CAMERA = "map", "odom", "base_link", "camera_optical"
# base_link (x forward, z up) -> optical (z forward, x right, y down), mounted 0.1 m ahead and 0.3 m up
BASE_FROM_CAMERA = np.eye(4)
BASE_FROM_CAMERA[:3, :3] = quaternion_to_matrix((-0.5, 0.5, -0.5, 0.5))
BASE_FROM_CAMERA[:3, 3] = (0.1, 0.0, 0.3)
MAP_FROM_ODOM = np.eye(4)
MAP_FROM_ODOM[:3, :3] = quaternion_to_matrix((0.0, 0.0, np.sin(0.15), np.cos(0.15)))
MAP_FROM_ODOM[:3, 3] = (2.0, -1.0, 0.0)
_INF = QosTime(0, 0)
LATCHED = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, _INF, _INF,
              QosLiveliness.AUTOMATIC, _INF, False)


@dataclass
class RobotBag:
    path: Path
    stamps_ns: list[int]
    rgb: np.ndarray            # (N, H, W, 3) uint8, as rendered
    depth: np.ndarray          # (N, H, W) float32 metres, 0 = no surface
    cam_to_world: np.ndarray   # (N, 4, 4), the camera optical frame in map
    K: np.ndarray
    topics: dict[str, str] = field(default_factory=dict)


def _header(t_ns: int, frame: str):
    sec, nanosec = divmod(t_ns, 1_000_000_000)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame)


def _transform(t_ns: int, parent: str, child: str, M: np.ndarray):
    q = matrix_to_quaternion(M[:3, :3])
    tr = T["geometry_msgs/msg/Transform"](
        translation=T["geometry_msgs/msg/Vector3"](x=float(M[0, 3]), y=float(M[1, 3]), z=float(M[2, 3])),
        rotation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
    return T["geometry_msgs/msg/TransformStamped"](header=_header(t_ns, parent), child_frame_id=child, transform=tr)


def _tf(*transforms):
    return T["tf2_msgs/msg/TFMessage"](transforms=list(transforms))


def _compressed(t_ns: int, rgb: np.ndarray, image_format: str):
    ext, fmt = {"png": (".png", "rgb8; png compressed bgr8"),
                "jpeg": (".jpg", "rgb8; jpeg compressed bgr8")}[image_format]
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return T["sensor_msgs/msg/CompressedImage"](header=_header(t_ns, CAMERA), format=fmt, data=buf.reshape(-1))


def _raw_image(t_ns: int, array: np.ndarray, encoding: str):
    data = np.ascontiguousarray(array).view(np.uint8).reshape(-1)
    h, w = array.shape[:2]
    return T["sensor_msgs/msg/Image"](header=_header(t_ns, CAMERA), height=h, width=w, encoding=encoding,
                                      is_bigendian=0, step=data.size // h, data=data)


def compressed_depth_png(depth_m: np.ndarray, t_ns: int = 0):
    """compressedDepth 16UC1 PNG as compressed_depth_image_transport writes it: 12-byte header, then the PNG."""
    mm = np.where(np.isfinite(depth_m) & (depth_m > 0), np.round(depth_m * 1000.0), 0).astype(np.uint16)
    ok, png = cv2.imencode(".png", mm)
    assert ok
    payload = struct.pack("<iff", 0, 0.0, 0.0) + png.tobytes()
    return T["sensor_msgs/msg/CompressedImage"](header=_header(t_ns, CAMERA), format="16UC1; compressedDepth png",
                                                data=np.frombuffer(payload, np.uint8))


def camera_info(t_ns: int, K: np.ndarray, width: int, height: int, d=(0.0,) * 5, P: np.ndarray | None = None):
    P = np.hstack([K, np.zeros((3, 1))]) if P is None else P
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return T["sensor_msgs/msg/CameraInfo"](
        header=_header(t_ns, CAMERA), height=height, width=width, distortion_model="plumb_bob",
        d=np.asarray(d, np.float64), k=np.asarray(K, np.float64).reshape(9), r=np.eye(3).reshape(9),
        p=np.asarray(P, np.float64).reshape(12), binning_x=0, binning_y=0, roi=roi)


def write_robot_bag(path: Path, *, storage: str = "sqlite3", frames: int = 6, width: int = 96, height: int = 64,
                    fps: float = 3.0, image_format: str = "png", gt: str | None = None,
                    image_topic: str = "/camera/image_raw/compressed", d=(0.0,) * 5,
                    P: np.ndarray | None = None, tf: bool = True, image_stamp_offset_ns: int = 0) -> RobotBag:
    """Render the demo scene and write it with rosbags; ``gt`` is None, 'raw' (32FC1) or 'compressedDepth'.

    ``image_stamp_offset_ns`` stamps camera_info, images and ground truth that much after the transforms."""
    seq = make_sequence(DEMO_SEED, frames, height=height, width=width, fps=fps)
    K = seq.K.double().numpy()
    rgb = (seq.images * 255.0).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
    depth = seq.depths[:, 0].numpy()
    poses = seq.cam_to_world_noisy.double().numpy()
    stamps = [START_NS + int(round(i * 1e9 / fps)) for i in range(frames)]
    topics = {"image": image_topic, "camera_info": "/camera/camera_info"}
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    odom_from_camera = [np.linalg.inv(MAP_FROM_ODOM) @ P_ for P_ in poses]
    odom_from_base = [M @ np.linalg.inv(BASE_FROM_CAMERA) for M in odom_from_camera]
    with Writer(path, version=9, storage_plugin=plugin) as w:
        image_type = "sensor_msgs/msg/CompressedImage" if image_format in ("png", "jpeg") else "sensor_msgs/msg/Image"
        conn = {"camera_info": w.add_connection(topics["camera_info"], "sensor_msgs/msg/CameraInfo", typestore=STORE),
                "image": w.add_connection(image_topic, image_type, typestore=STORE)}
        if tf:
            conn["tf_static"] = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=STORE,
                                                 offered_qos_profiles=[LATCHED])
            conn["tf"] = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=STORE)
            w.write(conn["tf_static"], stamps[0] - 1, STORE.serialize_cdr(
                _tf(_transform(stamps[0], WORLD, ODOM, MAP_FROM_ODOM),
                    _transform(stamps[0], BASE, CAMERA, BASE_FROM_CAMERA)), "tf2_msgs/msg/TFMessage"))
        if gt == "raw":
            topics["gt"] = "/camera/depth/ground_truth"
            conn["gt"] = w.add_connection(topics["gt"], "sensor_msgs/msg/Image", typestore=STORE)
        elif gt == "compressedDepth":
            topics["gt"] = "/camera/depth/image_raw/compressedDepth"
            conn["gt"] = w.add_connection(topics["gt"], "sensor_msgs/msg/CompressedImage", typestore=STORE)
        for i, tf_ns in enumerate(stamps):
            t_ns = tf_ns + image_stamp_offset_ns
            if tf:
                w.write(conn["tf"], tf_ns, STORE.serialize_cdr(_tf(_transform(tf_ns, ODOM, BASE, odom_from_base[i])),
                                                               "tf2_msgs/msg/TFMessage"))
            w.write(conn["camera_info"], t_ns, STORE.serialize_cdr(camera_info(t_ns, K, width, height, d, P),
                                                                   "sensor_msgs/msg/CameraInfo"))
            if gt == "raw":
                gt_m = np.where(depth[i] > 0, depth[i], np.float32(np.nan)).astype(np.float32)
                w.write(conn["gt"], t_ns, STORE.serialize_cdr(_raw_image(t_ns, gt_m, "32FC1"), "sensor_msgs/msg/Image"))
            elif gt == "compressedDepth":
                w.write(conn["gt"], t_ns, STORE.serialize_cdr(compressed_depth_png(depth[i], t_ns),
                                                              "sensor_msgs/msg/CompressedImage"))
            image = (_compressed(t_ns, rgb[i], image_format) if image_format in ("png", "jpeg")
                     else _raw_image(t_ns, rgb[i], "rgb8"))
            w.write(conn["image"], t_ns, STORE.serialize_cdr(image, image_type))
            if tf and i + 1 < frames:  # a transform half-way to the next frame (not at an image stamp)
                mid = (tf_ns + stamps[i + 1]) // 2
                w.write(conn["tf"], mid, STORE.serialize_cdr(
                    _tf(_transform(mid, ODOM, BASE, odom_from_base[i])), "tf2_msgs/msg/TFMessage"))
    return RobotBag(Path(path), [t + image_stamp_offset_ns for t in stamps], rgb, depth, poses, K, topics)
