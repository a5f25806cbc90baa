"""The posed camera stream the node benchmarks feed riav-depth-node: one textured wall, one camera moving along x.

One definition, so that the latency, soak and multi-camera numbers are measured on the same input: camera_info,
PoseStamped and rgb8 images of a 640x480 camera sliding in front of a wall ``depth`` metres away, back and forth
between x = 0 and ``travel``. The image content is the texture shifted by exactly the pose's x, so the poses
agree with the pixels and the node's keyframe selection sees the motion the poses report.
"""
from __future__ import annotations

import numpy as np


class WallStream:
    """Frame ``i`` is stamped ``t0 + i / rate_hz``, with the camera at ``x(i)`` (``speed`` m/s, triangle wave)."""

    t0 = 1000.0

    def __init__(self, rate_hz: float, speed: float, width: int = 640, height: int = 480, depth: float = 2.0,
                 travel: float = 2.0) -> None:
        rng = np.random.default_rng(0)
        self.width, self.height, self.fx, self.depth = width, height, 0.8 * width, depth
        span = width + int(self.fx * travel / depth) + 8
        coarse = rng.integers(0, 256, size=(height // 8 + 1, span // 8 + 1, 3), dtype=np.uint8)
        self.texture = np.repeat(np.repeat(coarse, 8, axis=0), 8, axis=1)[:height]
        self.dt, self.speed, self.travel = 1.0 / rate_hz, speed, travel

    def x(self, i: int) -> float:
        """Camera position in metres: a triangle wave between 0 and ``travel``."""
        distance = (self.speed * i * self.dt) % (2 * self.travel)
        return distance if distance <= self.travel else 2 * self.travel - distance

    def messages(self, i: int):
        """(CameraInfo, PoseStamped, Image) of frame ``i``, all with the image's stamp: the order a camera
        driver and SLAM deliver them, and the order of ``stream_publishers``."""
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import CameraInfo

        from riav_ros.messages import conversions as cv

        stamp = cv.seconds_to_stamp(self.t0 + i * self.dt)
        x = self.x(i)
        shift = int(round(self.fx * x / self.depth))
        image = cv.numpy_to_image(np.ascontiguousarray(self.texture[:, shift:shift + self.width]), "rgb8")
        image.header.stamp, image.header.frame_id = stamp, "camera_optical"
        info = CameraInfo(width=self.width, height=self.height, distortion_model="plumb_bob")
        info.header = image.header
        info.k = np.array([self.fx, 0, (self.width - 1) / 2, 0, self.fx, (self.height - 1) / 2, 0, 0, 1.0])
        pose = PoseStamped()
        pose.header.stamp, pose.header.frame_id = stamp, "map"
        pose.pose.position.x = x
        pose.pose.orientation.w = 1.0
        return info, pose, image


def stream_publishers(node, prefix: str = "", depth: int = 5) -> tuple:
    """Publishers of ``prefix``camera_info, pose and image on ``node``, in the order of ``WallStream.messages``."""
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CameraInfo, Image

    return (node.create_publisher(CameraInfo, f"{prefix}camera_info", depth),
            node.create_publisher(PoseStamped, f"{prefix}pose", depth),
            node.create_publisher(Image, f"{prefix}image", depth))
