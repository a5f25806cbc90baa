"""`riav-make-bag FOLDER -o OUT.mcap`: a frame-NNNNNN posed RGB-D folder as a bag riav-replay and riav-finetune read.

    riav-make-bag data/real/redkitchen -o redkitchen.mcap [--fps 30] [--frame-range START:END] [--raw-images]
                  [--keep-repeats] [--overwrite]

Why a bag: the node, riav-replay, riav-eval --bag and riav-finetune all take bags, so a folder on disk
(7-Scenes, 3DMatch, the tsdf-fusion samples; riav_core.data.rgbd_folder) becomes every tool's input.

Per kept frame (repeats skipped as rgbd_folder does), all at the frame's stamp START + number / fps (a skipped
frame leaves its gap), in this order so that a replay sees pose and ground truth before the image:
``/camera/camera_info`` (the folder's K, no distortion), ``/camera/pose`` (PoseStamped, camera-to-world in
frame ``map``), ``/camera/depth/ground_truth`` (16UC1 millimetres exactly as in the depth PNG, 0 = invalid) and
the colour image: ``/camera/image_raw/compressed`` carrying the file's own JPEG/PNG bytes (nothing re-encoded),
or with ``--raw-images`` ``/camera/image_raw`` as rgb8. Camera messages use the frame id ``camera_optical_frame``.
Depth is written as stored (registered to colour, as these folders assume).

The bag is written to a temporary file beside OUT and renamed when complete; an existing OUT is refused
unless ``--overwrite`` is given and it is a regular file.
"""
from __future__ import annotations

import argparse
import os
import shutil
import stat
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence, TextIO

import cv2
import numpy as np
from builtin_interfaces.msg import Time
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CompressedImage
from std_msgs.msg import Header

from riav_core.data.rgbd_folder import (CameraRegistration, FrameRange, RepeatConfig, RgbdFolder, parse_frame_range,
                                         read_registration, read_rgbd_folder)
from riav_ros.bag import BagWriter
from riav_ros.messages.conversions import cam_to_world_to_pose_msg, make_camera_info, numpy_to_image
from riav_ros.tools.demo import CAMERA_FRAME, DEMO_TOPICS, START_NS

__all__ = ["MadeBag", "make_bag", "main", "WORLD_FRAME", "COMPRESSED_IMAGE_TOPIC"]

WORLD_FRAME = "map"
COMPRESSED_IMAGE_TOPIC = DEMO_TOPICS.image + "/compressed"  # image_transport's name, found by riav-replay
_FORMATS = {".jpg": "bgr8; jpeg compressed bgr8", ".jpeg": "bgr8; jpeg compressed bgr8",
            ".png": "bgr8; png compressed bgr8"}


class MakeBagError(ValueError):
    """The folder cannot be written as a bag (unreadable image, sizes differ, output refused)."""


@dataclass(frozen=True)
class MadeBag:
    """What make_bag wrote."""

    path: Path
    frames: int
    skipped_repeats: int
    width: int
    height: int
    fps: float
    compressed: bool


def stamp_ns(frame_number: int, fps: float) -> int:
    """The bag stamp of a frame: START_NS + number / fps (a skipped number keeps its time slot)."""
    return START_NS + int(round(frame_number * 1e9 / fps))


def _check_output(output: Path, overwrite: bool) -> None:
    if output.suffix != ".mcap":
        raise MakeBagError(f"{output}: the output must be a .mcap file")
    try:
        mode = os.lstat(output).st_mode
    except FileNotFoundError:
        return
    if not overwrite:
        raise FileExistsError(f"{output} already exists; pass --overwrite to replace it")
    if not stat.S_ISREG(mode):
        raise MakeBagError(f"{output} exists and is not a regular file; refusing to replace it")


def _header(t_ns: int, frame_id: str) -> Header:
    sec, nanosec = divmod(t_ns, 1_000_000_000)
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def _decode_colour(data: bytes, path: Path) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise MakeBagError(f"{path}: not a readable colour image")
    return image


def _write_frames(writer: BagWriter, folder: RgbdFolder, fps: float, raw_images: bool,
                  progress: TextIO | None) -> tuple[int, int]:
    """Write every kept frame; returns the colour image (width, height)."""
    info_topic, pose_topic, depth_topic = DEMO_TOPICS.camera_info, DEMO_TOPICS.pose, DEMO_TOPICS.gt_depth
    image_topic = DEMO_TOPICS.image if raw_images else COMPRESSED_IMAGE_TOPIC
    writer.add_topic(info_topic, "sensor_msgs/msg/CameraInfo", qos=qos_profile_sensor_data)
    writer.add_topic(pose_topic, "geometry_msgs/msg/PoseStamped")
    if folder.depth_paths is not None:
        writer.add_topic(depth_topic, "sensor_msgs/msg/Image", qos=qos_profile_sensor_data)
    writer.add_topic(image_topic, "sensor_msgs/msg/Image" if raw_images else "sensor_msgs/msg/CompressedImage",
                     qos=qos_profile_sensor_data)
    size: tuple[int, int] | None = None
    for index, number in enumerate(folder.frame_numbers):
        path = folder.color_paths[index]
        data = path.read_bytes()
        bgr = _decode_colour(data, path)
        if size is None:
            size = (bgr.shape[1], bgr.shape[0])
        elif (bgr.shape[1], bgr.shape[0]) != size:
            raise MakeBagError(f"{path}: {bgr.shape[1]}x{bgr.shape[0]}, the frames before are {size[0]}x{size[1]}")
        t_ns = stamp_ns(number, fps)
        camera = _header(t_ns, CAMERA_FRAME)
        writer.write(info_topic, make_camera_info(camera, folder.K, *size), t_ns)
        writer.write(pose_topic, cam_to_world_to_pose_msg(folder.cam_to_world[index], _header(t_ns, WORLD_FRAME)), t_ns)
        if folder.depth_paths is not None:  # millimetres again, registered into the colour camera if asked
            depth_mm = np.rint(folder.load_depth(index) * np.float32(1000.0)).astype(np.uint16)
            writer.write(depth_topic, numpy_to_image(depth_mm, "16UC1", camera), t_ns)
        if raw_images:
            writer.write(image_topic, numpy_to_image(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), "rgb8", camera), t_ns)
        else:
            writer.write(image_topic, CompressedImage(header=camera, format=_FORMATS[path.suffix.lower()],
                                                      data=data), t_ns)
        if progress is not None and ((index + 1) % 100 == 0 or index + 1 == len(folder)):
            progress.write(f"riav-make-bag: {index + 1}/{len(folder)} frames\n")
            progress.flush()
    assert size is not None  # read_rgbd_folder never returns an empty folder
    return size


def make_bag(folder: str | Path, output: str | Path, *, fps: float = 30.0, frames: FrameRange | None = None,
             raw_images: bool = False, keep_repeats: bool = False, overwrite: bool = False,
             registration: CameraRegistration | None = None, progress: TextIO | None = None) -> MadeBag:
    """Write ``folder`` as the bare MCAP ``output`` (layout in the module docstring); atomic (temp + rename)."""
    if not fps > 0:
        raise MakeBagError(f"fps must be > 0, got {fps}")
    output = Path(output)
    _check_output(output, overwrite)
    source = read_rgbd_folder(folder, frames, repeats=None if keep_repeats else RepeatConfig(),
                              registration=registration)
    output.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f".{output.name}.", dir=output.parent))
    try:
        partial = scratch / output.name
        with BagWriter(partial) as writer:
            width, height = _write_frames(writer, source, fps, raw_images, progress)
        _check_output(output, overwrite)  # nothing appeared meanwhile that may not be replaced
        os.replace(partial, output)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)  # only the scratch folder made above
    return MadeBag(output, len(source), len(source.skipped_repeats), width, height, fps, not raw_images)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="riav-make-bag", description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="frame-NNNNNN.{color.jpg|png,depth.png,pose.txt} + camera-intrinsics.txt")
    ap.add_argument("-o", "--output", type=Path, required=True, help="the bag to write (a .mcap file)")
    ap.add_argument("--fps", type=float, default=30.0, help="frame rate of the stamps (default 30, the Kinect's)")
    ap.add_argument("--frame-range", metavar="START:END", help="only frames START..END-1 (frame numbers)")
    ap.add_argument("--raw-images", action="store_true", help="rgb8 Image messages instead of the files' bytes")
    ap.add_argument("--keep-repeats", action="store_true", help="keep frames that repeat the previous one")
    ap.add_argument("--overwrite", action="store_true", help="replace OUTPUT if it is an existing regular file")
    ap.add_argument("--registration", type=Path, metavar="JSON",
                    help="depth-to-colour registration (riav-fit-registration): depth registered into the colour "
                         "camera, colour K and colour-camera poses")
    args = ap.parse_args(argv)
    try:
        registration = None if args.registration is None else read_registration(args.registration)
        bag = make_bag(args.folder, args.output, fps=args.fps, frames=parse_frame_range(args.frame_range),
                       raw_images=args.raw_images, keep_repeats=args.keep_repeats, overwrite=args.overwrite,
                       registration=registration, progress=sys.stderr)
    except (OSError, ValueError) as err:  # missing/unreadable files, bad pose, refused output, full disk
        print(f"riav-make-bag: {err}", file=sys.stderr)
        return 1
    print(f"wrote {bag.path}: {bag.frames} frames {bag.width}x{bag.height} at {bag.fps:g} fps, "
          f"{bag.skipped_repeats} repeated frames skipped, {'compressed' if bag.compressed else 'rgb8'} images")
    return 0


if __name__ == "__main__":
    sys.exit(main())
