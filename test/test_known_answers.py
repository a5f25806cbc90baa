"""Known answers through the real path: the geometry that reaches the model, and what the outputs contain.

Every expected value is written here or derived independently (OpenCV's own projection, transforms written
out by hand), never with the function under test. The pipeline runs with the real model; where the depth
values themselves matter (the replay accuracy test) it is the packaged weights.
"""
from __future__ import annotations

import array
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo

from riav_core.model.depth_head import PlaneLogits, depth_confidence
from riav_ros.messages import conversions as cv
from riav_ros.pipeline.params import NodeParams
from riav_ros.pipeline.depth_pipeline import DepthPipeline

pytestmark = pytest.mark.usefixtures("single_torch_thread")

T0 = 2000.0  # stamp of frame 0, seconds


class RecordingModel:
    """The real model; every call's inputs are kept (the geometry that actually reached it)."""

    def __init__(self, model) -> None:
        self.model = model
        self.calls: list[dict[str, np.ndarray]] = []
        self.variant, self.has_confidence, self.config = model.variant, model.has_confidence, model.config

    def __call__(self, images, intrinsics, cam_to_world, **kwargs):
        self.calls.append({"K": intrinsics[0].numpy().copy(),
                           "cam_to_world": cam_to_world[0].numpy().astype(np.float64)})
        return self.model(images, intrinsics, cam_to_world, **kwargs)


class Recorder:
    """A pipeline whose sink keeps every output message, with helpers to feed hand-made frames."""

    def __init__(self, model, **params) -> None:
        self.outputs: list[tuple[str, object]] = []
        self.model = RecordingModel(model)
        self.pipeline = DepthPipeline(NodeParams.from_dict(params), lambda k, m: self.outputs.append((k, m)),
                                      model=self.model)

    def of(self, key: str) -> list:
        return [m for k, m in self.outputs if k == key]

    def feed(self, stamp: float, rgb: np.ndarray, info: CameraInfo, pose) -> None:
        info.header.stamp = cv.seconds_to_stamp(stamp)
        pose.header.stamp = cv.seconds_to_stamp(stamp)
        self.pipeline.on_camera_info(info)
        self.pipeline.on_pose(pose)
        image = cv.numpy_to_image(rgb, "rgb8")
        image.header.stamp = cv.seconds_to_stamp(stamp)
        image.header.frame_id = "cam"
        self.pipeline.on_image(image)
        self.pipeline.process_pending()


def camera_info(K, width: int, height: int, d=(), model: str = "plumb_bob") -> CameraInfo:
    msg = CameraInfo(width=width, height=height, distortion_model=model)
    msg.header.frame_id = "cam"
    msg.k = np.asarray(K, dtype=np.float64).reshape(9)
    msg.d = array.array("d", d)
    return msg


def pose_stamped(x: float) -> PoseStamped:
    """The optical frame at (x, 0, 0) with world axes: a camera sliding to its right."""
    msg = PoseStamped()
    msg.pose.position.x = float(x)
    msg.pose.orientation.w = 1.0
    return msg


def texture(width: int, height: int, seed: int = 0, block: int = 8) -> np.ndarray:
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, size=(height // block + 1, width // block + 1, 3), dtype=np.uint8)
    return np.ascontiguousarray(np.repeat(np.repeat(coarse, block, 0), block, 1)[:height, :width])


def cloud_xyz_rgb(msg) -> tuple[np.ndarray, np.ndarray]:
    points = cv.pointcloud_to_numpy(msg)
    xyz = np.stack([points["x"], points["y"], points["z"]], -1).astype(np.float64)
    return xyz, cv.unpack_rgb(points["rgb"])


# ------------------------------------------------------------------------------------------- intrinsics

def test_intrinsics_after_a_non_uniform_resize_reach_the_model_camera_info_and_cloud(tiny_model):
    """640x360 -> 320x256 scales x by 1/2 and y by 32/45; the centre follows the pixel-centre convention."""
    K = [[500.0, 0.0, 300.0], [0.0, 480.0, 170.0], [0.0, 0.0, 1.0]]
    rec = Recorder(tiny_model, inference_width=320, inference_height=256, gru_iters=1,
                   n_measurement_frames=1)
    for i in range(2):
        rec.feed(T0 + 0.1 * i, texture(640, 360, seed=i), camera_info(K, 640, 360), pose_stamped(0.12 * i))
    # fx' = 500 * 0.5, fy' = 480 * 256/360, cx' = (300 + 0.5) * 0.5 - 0.5, cy' = (170 + 0.5) * 256/360 - 0.5
    expected = np.array([[250.0, 0.0, 149.75], [0.0, 341.333333, 120.744444], [0.0, 0.0, 1.0]])
    (call,) = rec.model.calls
    for view_K in call["K"]:
        np.testing.assert_allclose(view_K, expected, atol=1e-4)
    (info,) = rec.of("depth/camera_info")
    assert (info.width, info.height) == (320, 256)
    np.testing.assert_allclose(np.reshape(info.k, (3, 3)), expected, atol=1e-5)
    np.testing.assert_allclose(np.reshape(info.p, (3, 4))[:, :3], expected, atol=1e-5)
    (cloud,) = rec.of("points")
    xyz, _ = cloud_xyz_rgb(cloud)
    z = xyz[..., 2]
    valid = np.isfinite(z)
    assert valid.sum() > 1000
    v, u = np.nonzero(valid)
    np.testing.assert_allclose(xyz[valid, 0] / z[valid], (u - 149.75) / 250.0, atol=1e-5)
    np.testing.assert_allclose(xyz[valid, 1] / z[valid], (v - 120.744444) / 341.333333, atol=1e-5)


# ---------------------------------------------------------------------------- cloud = back-projected depth

@pytest.mark.parametrize("resolution, stride", [("camera", 1), ("camera", 3), ("model", 2)])
def test_cloud_is_the_depth_back_projected_through_the_published_k_with_the_image_colours(tiny_model, resolution,
                                                                                           stride):
    K = [[150.0, 0.0, 90.0], [0.0, 140.0, 70.0], [0.0, 0.0, 1.0]]
    rec = Recorder(tiny_model, inference_width=96, inference_height=64, gru_iters=1,
                   n_measurement_frames=1, output_resolution=resolution, points_stride=stride,
                   points_max_depth=1000.0)
    frames = [texture(192, 128, seed=i, block=4) for i in range(2)]
    for i, rgb in enumerate(frames):
        rec.feed(T0 + 0.1 * i, rgb, camera_info(K, 192, 128), pose_stamped(0.12 * i))
    (depth_msg,), (info,), (cloud,) = rec.of("depth"), rec.of("depth/camera_info"), rec.of("points")
    depth = cv.image_to_numpy(depth_msg).astype(np.float64)
    Kp = np.reshape(info.k, (3, 3))
    if resolution == "camera":
        assert depth.shape == (128, 96 * 2) and np.array_equal(Kp, np.array(K))
        colours = frames[1]  # no distortion, no resize: the image's own pixels
    else:
        assert depth.shape == (64, 96)
        # 192x128 -> 96x64 is a uniform 1/2: fx' = 75, fy' = 70, cx' = 90.5/2 - 0.5, cy' = 70.5/2 - 0.5
        np.testing.assert_allclose(Kp, [[75.0, 0, 44.75], [0, 70.0, 34.75], [0, 0, 1]])
        colours = cv2.resize(frames[1], (96, 64), interpolation=cv2.INTER_AREA)
    xyz, rgb = cloud_xyz_rgb(cloud)
    rows, cols = np.arange(0, depth.shape[0], stride), np.arange(0, depth.shape[1], stride)
    assert xyz.shape[:2] == (len(rows), len(cols))
    z = depth[::stride, ::stride]
    assert np.isfinite(z).all()
    u, v = np.meshgrid(cols, rows)
    np.testing.assert_allclose(xyz[..., 2], z, rtol=1e-6)
    np.testing.assert_allclose(xyz[..., 0], (u - Kp[0, 2]) / Kp[0, 0] * z, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(xyz[..., 1], (v - Kp[1, 2]) / Kp[1, 1] * z, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(rgb, colours[::stride, ::stride])


def test_points_outside_the_points_depth_band_are_nan_and_the_rest_kept(tiny_model):
    """points_min_depth / points_max_depth cut the cloud where the published depth is outside the band."""
    K = [[150.0, 0.0, 47.5], [0.0, 150.0, 31.5], [0.0, 0.0, 1.0]]
    frames = [texture(96, 64, seed=i, block=4) for i in range(2)]

    def run(**band) -> tuple[np.ndarray, np.ndarray]:
        rec = Recorder(tiny_model, inference_width=96, inference_height=64, gru_iters=1,
                       n_measurement_frames=1, **band)
        for i, rgb in enumerate(frames):
            rec.feed(T0 + 0.1 * i, rgb, camera_info(K, 96, 64), pose_stamped(0.12 * i))
        (depth_msg,), (cloud,) = rec.of("depth"), rec.of("points")
        return cv.image_to_numpy(depth_msg), cloud_xyz_rgb(cloud)[0][..., 2]

    depth, z_all = run(points_max_depth=1000.0)
    assert np.isfinite(z_all).all()
    lo, hi = (float(np.quantile(depth, q)) for q in (0.3, 0.8))
    assert lo < hi
    same_depth, z = run(points_min_depth=lo, points_max_depth=hi)
    np.testing.assert_array_equal(same_depth, depth)  # the band changes the cloud only
    inside = (depth >= lo) & (depth <= hi)
    assert 0.3 < inside.mean() < 0.7
    assert np.isnan(z[~inside]).all()
    np.testing.assert_array_equal(z[inside], depth[inside])


# ------------------------------------------------------------------------------------------- undistortion

def _blobs(width: int, height: int, centres: np.ndarray, sigma: float = 1.2) -> np.ndarray:
    """White Gaussian dots with sub-pixel centres on black, as rgb8."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    image = np.zeros((height, width))
    for x, y in centres:
        image += np.exp(-((xs - x) ** 2 + (ys - y) ** 2) / (2 * sigma ** 2))
    grey = np.clip(image * 255.0, 0, 255).round().astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)


def _centroid(grey: np.ndarray, x: float, y: float, radius: int = 4) -> tuple[float, float]:
    x0, y0 = int(round(x)), int(round(y))
    patch = grey[y0 - radius:y0 + radius + 1, x0 - radius:x0 + radius + 1].astype(np.float64)
    ys, xs = np.mgrid[y0 - radius:y0 + radius + 1, x0 - radius:x0 + radius + 1]
    return float((patch * xs).sum() / patch.sum()), float((patch * ys).sum() / patch.sum())


@pytest.mark.parametrize("model, d", [("plumb_bob", (-0.28, 0.09, 0.002, -0.0015, 0.0)),
                                      ("equidistant", (0.08, -0.03, 0.01, 0.0))])
def test_undistortion_puts_points_distorted_by_opencv_back_where_the_pinhole_sees_them(tiny_model, model, d):
    """Dots drawn where cv2.projectPoints (or its fisheye twin) puts known rays come out at K·ray."""
    width, height = 192, 128
    K = np.array([[150.0, 0.0, 95.5], [0.0, 150.0, 63.5], [0.0, 0.0, 1.0]])
    grid = np.array([(u, v) for u in (22.0, 60.3, 95.5, 131.7, 170.0) for v in (18.0, 40.6, 63.5, 86.2, 110.0)])
    rays = np.stack([(grid[:, 0] - K[0, 2]) / K[0, 0], (grid[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(grid))], 1)
    if model == "equidistant":
        distorted, _ = cv2.fisheye.projectPoints(rays[None], np.zeros(3), np.zeros(3), K, np.array(d))
    else:
        distorted, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, np.array(d))
    distorted = distorted.reshape(-1, 2)
    moved = np.linalg.norm(distorted - grid, axis=1)
    assert moved.max() > 4.0  # the corners move by several pixels: a wrong direction cannot pass
    image = _blobs(width, height, distorted)
    rec = Recorder(tiny_model, inference_width=96, inference_height=64, gru_iters=1,
                   n_measurement_frames=1, output_resolution="camera", points_max_depth=1000.0)
    for i in range(2):
        rec.feed(T0 + 0.1 * i, image, camera_info(K, width, height, d, model), pose_stamped(0.12 * i))
    (cloud,) = rec.of("points")
    undistorted = cloud_xyz_rgb(cloud)[1][..., 0]  # the cloud's colours: the undistorted camera image
    for u, v in grid:  # measured: within 0.05 px of the pinhole position; D with the wrong sign misses by > 8 px
        got = _centroid(undistorted, u, v)
        assert math.dist(got, (u, v)) < 0.35, ((u, v), got)


# ----------------------------------------------------------------------------------------------- poses

# camera_from_pose_frame: the optical frame 0.2 m ahead of and 0.1 m above the body origin, looking along
# the body's x axis (REP 103 body: x forward, y left, z up).
CAMERA_IN_BODY = [0.2, 0.0, 0.1, -0.5, 0.5, -0.5, 0.5]


def odometry_of_body(y: float) -> Odometry:
    """The body at (0, y, 0), yawed +90 deg: it faces and drives along world +y."""
    msg = Odometry()
    msg.header.frame_id, msg.child_frame_id = "odom", "base_link"
    msg.pose.pose.position.y = float(y)
    msg.pose.pose.orientation.z = msg.pose.pose.orientation.w = math.sqrt(0.5)
    return msg


def test_odometry_of_the_body_with_camera_from_pose_frame_gives_the_camera_pose(tiny_model):
    """The camera poses the model receives, written out: optical x = world x, y = -world z, z = world y."""
    rec = Recorder(tiny_model, inference_width=96, inference_height=64, gru_iters=1,
                   n_measurement_frames=1, pose_msg_type="Odometry", camera_from_pose_frame=CAMERA_IN_BODY)
    for i in range(3):
        rec.feed(T0 + 0.1 * i, texture(96, 64, seed=i), camera_info([[80, 0, 47.5], [0, 80, 31.5], [0, 0, 1]],
                 96, 64), odometry_of_body(0.15 * i))
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

    def camera(i: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = (0.0, 0.15 * i + 0.2, 0.1)  # body position + R_body (0.2, 0, 0.1)
        return T

    assert len(rec.model.calls) == 2
    for i, call in zip((1, 2), rec.model.calls):
        reference, measurement = call["cam_to_world"]
        np.testing.assert_allclose(reference, camera(i), atol=1e-6)
        np.testing.assert_allclose(measurement, camera(i - 1), atol=1e-6)
        # seen from the reference, the measurement camera sits 0.15 m behind it on the optical axis
        np.testing.assert_allclose(np.linalg.inv(reference) @ measurement[:, 3], [0, 0, -0.15, 1], atol=1e-6)


def test_camera_from_pose_frame_changed_at_runtime_applies_to_the_next_poses(tiny_model):
    rec = Recorder(tiny_model, inference_width=96, inference_height=64, gru_iters=1,
                   n_measurement_frames=1)
    K = [[80, 0, 47.5], [0, 80, 31.5], [0, 0, 1]]
    rec.feed(T0, texture(96, 64, seed=0), camera_info(K, 96, 64), odometry_of_body(0.0))
    rec.pipeline.update_params(rec.pipeline.params.with_changes({"camera_from_pose_frame": CAMERA_IN_BODY}))
    rec.feed(T0 + 0.1, texture(96, 64, seed=1), camera_info(K, 96, 64), odometry_of_body(0.15))
    reference = rec.model.calls[0]["cam_to_world"][0]
    np.testing.assert_allclose(reference[:3, :3], [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-6)
    np.testing.assert_allclose(reference[:3, 3], [0.0, 0.35, 0.1], atol=1e-6)


# ------------------------------------------------------------------------------------------- confidence

def test_confidence_is_the_sum_of_the_four_plane_probabilities_around_the_index():
    """Planes trunc(index) - 1 ... trunc(index) + 2; planes outside the range count as zero."""
    p = torch.tensor([0.05, 0.05, 0.10, 0.20, 0.30, 0.10, 0.10, 0.10], dtype=torch.float64)
    logits = p.log().view(1, 8, 1, 1).expand(1, 8, 1, 3).contiguous()
    planes = PlaneLogits(logits, torch.logsumexp(logits, dim=1, keepdim=True))
    index = torch.tensor([3.7, 0.4, 6.2], dtype=torch.float64).view(1, 1, 1, 3)
    got = depth_confidence(planes, index).flatten().tolist()
    # 3.7: planes 2..5 = 0.1 + 0.2 + 0.3 + 0.1; 0.4: planes 0..2 (-1 is outside); 6.2: planes 5..7 (8 is outside)
    assert got == pytest.approx([0.70, 0.20, 0.30], abs=1e-12)


# ------------------------------------------------------------------------------ replay accuracy (packaged)

def _distort_bag(source: Path, target: Path, d: tuple[float, ...]) -> None:
    """The demo bag as a plumb_bob camera with coefficients ``d`` would have seen it (depth truth unchanged)."""
    from riav_ros.bag import BagReader, BagWriter
    from riav_ros.tools.demo import DEMO_TOPICS

    maps: tuple[np.ndarray, np.ndarray] | None = None
    with BagReader(source) as reader, BagWriter(target) as writer:
        for m in reader.messages():
            msg = m.msg
            if m.topic == DEMO_TOPICS.camera_info:
                msg.d = array.array("d", d)
                K = np.reshape(msg.k, (3, 3))
                ys, xs = np.mgrid[0:msg.height, 0:msg.width].astype(np.float64)
                pixels = np.stack([xs.ravel(), ys.ravel()], 1)[:, None]
                # for every distorted pixel, where the ideal pinhole image has that ray
                ideal = cv2.undistortPoints(pixels, K, np.array(d), None, None, K,
                                            (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-6))
                ideal = ideal.reshape(msg.height, msg.width, 2).astype(np.float32)
                maps = (ideal[..., 0], ideal[..., 1])
            elif m.topic == DEMO_TOPICS.image:
                rgb = cv.image_to_numpy(msg)
                msg = cv.numpy_to_image(cv2.remap(rgb, maps[0], maps[1], cv2.INTER_LINEAR), "rgb8", msg.header)
            writer.write(m.topic, msg, m.log_time_ns)


# The held-out demo sequence at 320x160 seen through a barrel lens, replayed at 160x128: x shrinks by 1/2 and
# y by 4/5, so K, the resize and the undistortion all matter. Measured with the packaged weights (torch 2.13
# CPU): abs-rel 0.257, delta<1.25 0.612, confidence up to 0.611. The same replay with the model fed
# world-to-camera poses: abs-rel 0.928 / delta 0.117; with the resize's x and y scale factors swapped:
# 0.608 / 0.191; with the sign of D flipped: 0.392 / 0.545; with no undistortion at all: 0.326 / 0.569.
# A confidence computed as the mean of the four plane probabilities cannot exceed sigmoid(1/4) = 0.562.
FRAMES, FPS, WIDTH, HEIGHT = 10, 3.0, 320, 160
DISTORTION = (-0.2, 0.05, 0.0, 0.0, 0.0)
ABS_REL_BOUND = 0.30  # 0.043 above the measured value, 0.069 below the nearest wrong geometry
A1_BOUND = 0.58  # 0.032 below the measured value, 0.011 above the nearest wrong geometry
CONFIDENCE_BOUND = 0.58


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_replay_of_a_distorted_resized_demo_bag_with_the_packaged_weights_is_accurate(tmp_path):
    import riav_core
    from riav_ros.tools.demo import DEMO_TOPICS, make_demo_bag
    from riav_ros.tools.replay import make_params, replay

    clean = make_demo_bag(tmp_path / "clean.mcap", frames=FRAMES, width=WIDTH, height=HEIGHT, fps=FPS).path
    distorted = tmp_path / "distorted.mcap"
    _distort_bag(clean, distorted, DISTORTION)
    params = make_params(overrides={"inference_width": 160, "inference_height": 128, "gru_iters": 4})
    confidence: list[np.ndarray] = []
    summary = replay(distorted, tmp_path / "out.mcap", topics=DEMO_TOPICS, params=params,
                     model=riav_core.load_model(),
                     on_output=lambda key, msg: confidence.append(cv.image_to_numpy(msg))
                     if key == "confidence" else None)
    ev = summary.evaluation
    assert ev is not None and ev.scored == summary.predictions == len(confidence) == 5
    assert ev.overall["abs_rel"] < ABS_REL_BOUND, ev.overall
    assert ev.overall["a1"] > A1_BOUND, ev.overall
    assert max(float(np.nanmax(c)) for c in confidence) > CONFIDENCE_BOUND


# ----------------------------------------------------------------------------------------------- bags

def test_bag_times_window_and_metadata_are_the_ones_written(tmp_path):
    """Publish times, the [start, end) window and rosbag2's start/duration, read back by independent readers."""
    import yaml
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    from riav_ros.bag import BagReader, BagWriter

    start = 1_700_000_000_000_000_000
    log_times = [start, start + 500_000_000, start + 1_500_000_000]
    with BagWriter(tmp_path / "b") as writer:
        for i, t in enumerate(log_times):
            writer.write("/pose", pose_stamped(i), t, publish_time_ns=t - 1_000 * (i + 1))
        writer.write("/pose", pose_stamped(3), start + 2_000_000_000)  # no publish time: the log time
    expected_publish = [start - 1_000, start + 500_000_000 - 2_000, start + 1_500_000_000 - 3_000,
                        start + 2_000_000_000]
    with open(tmp_path / "b" / "b_0.mcap", "rb") as fh:
        assert [m.publish_time for _, _, m in make_reader(fh).iter_messages()] == expected_publish
    with BagReader(tmp_path / "b") as reader:
        assert [m.publish_time_ns for m in reader.raw_messages()] == expected_publish
        window = [m.log_time_ns for m in reader.raw_messages(start_ns=log_times[1], end_ns=log_times[2])]
        assert window == [log_times[1]]  # start inclusive, end exclusive
    info = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["starting_time"]["nanoseconds_since_epoch"] == start
    assert info["duration"]["nanoseconds"] == 2_000_000_000
    assert info["files"][0]["duration"]["nanoseconds"] == 2_000_000_000
    with Reader(tmp_path / "b") as independent:
        assert independent.start_time == start and independent.message_count == 4
        assert independent.end_time == start + 2_000_000_000 + 1  # rosbags' end is exclusive: last + 1 ns
