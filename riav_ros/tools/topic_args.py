"""The input topics of the bag tools (riav-replay, riav-finetune, riav-eval --bag): names, defaults and flags.

Why one module: the three tools read the same topics, so they spell every topic flag alike and share the
defaults (docs/replay.md, "Names used across the tools"). It imports nothing from ROS on purpose: riav-eval
builds its parser where the ROS wheels may be missing (it imports the replay only when --bag is given).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

from riav_core.cli_alias import add_hidden_alias

__all__ = ["ReplayTopics", "add_topic_arguments", "topics_from_args"]


@dataclass(frozen=True)
class ReplayTopics:
    """Input topic names; the defaults are the demo bag's (riav-make-demo-bag).

    ``pose_frames = (WORLD, CAMERA)`` takes the camera poses from ``/tf`` + ``/tf_static`` instead of ``pose``.
    """

    image: str = "/camera/image_raw"
    camera_info: str = "/camera/camera_info"
    pose: str = "/camera/pose"
    gt_depth: str | None = None  # ground-truth depth (32FC1 m or 16UC1 mm, raw or compressedDepth)
    pose_frames: tuple[str, str] | None = None


#: Second spellings of the topic flags (ReplayTopics field -> flag), accepted but not listed in --help.
HIDDEN_ALIASES = {"image": "--image-topic", "camera_info": "--camera-info-topic", "pose": "--pose-topic",
                  "gt_depth": "--gt-topic"}


def add_topic_arguments(parser: argparse.ArgumentParser, *, gt_depth_use: str,
                        title: str = "input topics") -> argparse._ArgumentGroup:
    """--image, --camera-info, --pose, --pose-frames and --gt-depth as one argument group of ``parser``.

    ``gt_depth_use`` ends the help of --gt-depth: what the tool does with ground truth.
    """
    defaults = ReplayTopics()
    group = parser.add_argument_group(title)
    flags = {
        "image": group.add_argument("--image", default=defaults.image, help="image topic, Image or "
                                    f"CompressedImage, colour (default {defaults.image})"),
        "camera_info": group.add_argument("--camera-info", default=defaults.camera_info,
                                          help=f"camera_info topic (default {defaults.camera_info})"),
        "pose": group.add_argument("--pose", default=defaults.pose, help="pose topic, PoseStamped or Odometry "
                                   f"(detected from the bag; default {defaults.pose})"),
        "gt_depth": group.add_argument("--gt-depth", help="ground-truth depth topic (32FC1 m or 16UC1 mm, raw or "
                                       f"compressedDepth): {gt_depth_use}"),
    }
    group.add_argument("--pose-frames", nargs=2, metavar=("WORLD", "CAMERA"),
                       help="take the camera poses from /tf and /tf_static: the pose of frame CAMERA (the optical "
                       "frame) in WORLD at each image stamp, instead of --pose")
    for field_name, alias in HIDDEN_ALIASES.items():
        add_hidden_alias(group, alias, flags[field_name])
    return group


def topics_from_args(args: Any) -> ReplayTopics:
    """The ReplayTopics of a namespace parsed with add_topic_arguments."""
    return ReplayTopics(args.image, args.camera_info, args.pose, args.gt_depth,
                        tuple(args.pose_frames) if args.pose_frames else None)
