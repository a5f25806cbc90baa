"""The arguments of launch/riav_depth.launch.py and what each becomes on riav-depth-node's command line.

Why a module of its own, free of launch and rclpy: which argument overrides what is the launch file's whole
behaviour, and a pip install has no launch / launch_ros. As plain functions of the strings ``ros2 launch``
received, the rules are tested everywhere; the launch file only hands their results to launch_ros.

The rule: the parameters file (``params_file``, default the installed ``config/riav_node.yaml``) gives every
parameter; a launch argument overrides its parameter only when it was passed (non-empty), so a file that sets
``image_transport`` or ``use_sim_time`` keeps its value unless the command line says otherwise.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Mapping

__all__ = ["NOT_PASSED", "LaunchArgument", "LAUNCH_ARGUMENTS", "OVERRIDDEN_PARAMETERS", "PACKAGED_PARAMS_FILE",
           "REMAPPED_INPUTS", "params_file", "parameter_overrides", "remappings", "node_arguments", "ros_arguments"]

NOT_PASSED = ""  # what `ros2 launch` hands over for an argument the user did not give (its declared default)
PACKAGED_PARAMS_FILE = ("config", "riav_node.yaml")  # under the package's share directory


@dataclass(frozen=True)
class LaunchArgument:
    """One ``name:=value`` argument of the launch file, as DeclareLaunchArgument shows it."""

    name: str
    default: str
    description: str


LAUNCH_ARGUMENTS = (
    LaunchArgument("namespace", NOT_PASSED, "namespace of the node and its outputs; empty: none"),
    LaunchArgument("params_file", NOT_PASSED,
                   "node parameters YAML; empty: the installed share/riav_ros/config/riav_node.yaml"),
    LaunchArgument("image", "/camera/image_raw",
                   "colour image topic (with image_transport compressed the node reads IMAGE/compressed)"),
    LaunchArgument("camera_info", "/camera/camera_info", "camera_info topic of that image"),
    LaunchArgument("pose", "/camera/pose", "camera pose topic (PoseStamped or Odometry: pose_msg_type)"),
    LaunchArgument("image_transport", NOT_PASSED, "raw or compressed; empty: the parameters file's value"),
    LaunchArgument("use_sim_time", NOT_PASSED,
                   "true: the clock comes from /clock (a bag played with --clock); empty: the parameters file's value"),
    LaunchArgument("device", NOT_PASSED, "torch device: cpu, cuda, cuda:N, mps; empty: the parameters file's value"),
    LaunchArgument("checkpoint", NOT_PASSED, "model checkpoint path; empty: the parameters file's value"),
    LaunchArgument("pose_source", NOT_PASSED, "topic or tf; empty: the parameters file's value"),
    LaunchArgument("lifecycle", "false", "true: the managed node, started unconfigured (riav-depth-node --lifecycle)"),
    LaunchArgument("log_level", NOT_PASSED, "ROS log level: debug, info, warn, error or fatal; empty: info"),
)
# Launch argument -> the NodeParams (or rclpy) parameter it overrides when passed.
OVERRIDDEN_PARAMETERS = {"image_transport": "image_transport", "use_sim_time": "use_sim_time", "device": "device",
                         "checkpoint": "checkpoint", "pose_source": "pose_source"}
BOOLEAN_ARGUMENTS = frozenset({"use_sim_time", "lifecycle"})
REMAPPED_INPUTS = ("image", "camera_info", "pose")  # the node's input topic names, each a launch argument
_DEFAULTS = {argument.name: argument.default for argument in LAUNCH_ARGUMENTS}


def _given(given: Mapping[str, str], name: str) -> str:
    return given.get(name, NOT_PASSED).strip()


def _flag(given: Mapping[str, str], name: str) -> bool:
    """A true/false argument; the value itself is never echoed (it is whatever the command line held)."""
    value = _given(given, name).lower() or _DEFAULTS[name] or "false"
    if value not in ("true", "false"):
        raise ValueError(f"launch argument {name} takes true or false")
    return value == "true"


def params_file(given: Mapping[str, str], share_directory: str) -> str:
    """The parameters file passed, else the one installed in the package's share directory."""
    return _given(given, "params_file") or os.path.join(share_directory, *PACKAGED_PARAMS_FILE)


def parameter_overrides(given: Mapping[str, str]) -> dict[str, str | bool]:
    """The parameters the user passed as launch arguments (applied after the parameters file); nothing else."""
    overrides: dict[str, str | bool] = {}
    for argument, parameter in OVERRIDDEN_PARAMETERS.items():
        if _given(given, argument):
            overrides[parameter] = _flag(given, argument) if argument in BOOLEAN_ARGUMENTS else _given(given, argument)
    return overrides


def remappings(given: Mapping[str, str]) -> list[tuple[str, str]]:
    """The node's three inputs remapped to the topics given (or the declared defaults)."""
    return [(name, _given(given, name) or _DEFAULTS[name]) for name in REMAPPED_INPUTS]


def node_arguments(given: Mapping[str, str]) -> list[str]:
    """riav-depth-node's own arguments (before ``--ros-args``): ``--lifecycle`` for lifecycle:=true."""
    return ["--lifecycle"] if _flag(given, "lifecycle") else []


def ros_arguments(given: Mapping[str, str]) -> list[str]:
    """ROS arguments of the node: ``--log-level LEVEL`` when log_level was passed."""
    level = _given(given, "log_level")
    return ["--log-level", level] if level else []
