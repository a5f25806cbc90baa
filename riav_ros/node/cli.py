"""The riav-depth-node console script, the node's one entry point, in the order it runs:

1. ``--help``: usage and the parameter table from NodeParams, printed at once, without importing rclpy,
   starting ROS or loading a model (plain text built from the one typed parameter source);
2. SIGINT/SIGTERM handling (riav_core.stop_signal), installed before the slow imports of rclpy and the
   model: the first signal is one KeyboardInterrupt, never a traceback (SIGINT) or an abrupt kill (SIGTERM);
   rclpy, initialised later, chains its own handler to it;
3. the plain node (riav_ros.node.depth_node) or, with ``--lifecycle``, the managed one
   (riav_ros.node.lifecycle_node), run by riav_ros.node.runner: 0 on a signal once ready, 130 before.
"""
from __future__ import annotations

import sys
from typing import Sequence

from riav_core.stop_signal import INTERRUPTED_EXIT_CODE, StopRequest

__all__ = ["usage", "wants_help", "wants_lifecycle", "main"]

USAGE = """\
usage: riav-depth-node [--help] [--lifecycle] [--ros-args [-p NAME:=VALUE] [--params-file FILE] [-r FROM:=TO] ...]

Live multi-view metric depth (RIAV-MVS) as a ROS 2 node.

  --lifecycle  run as a managed (lifecycle) node: it starts unconfigured; configure loads the model,
               activate subscribes and publishes, deactivate pauses, cleanup releases the model
               (`ros2 lifecycle set /riav_depth_node configure`, then `... activate`)

  subscribes  image (sensor_msgs/Image; with image_transport:=compressed, image/compressed as
              sensor_msgs/CompressedImage), camera_info, pose (PoseStamped or Odometry)
  publishes   depth/image, depth/camera_info, points, confidence/image, /diagnostics
  cameras     -p "cameras:=[front, left]" serves several cameras on one model: camera front reads
              front/image, front/camera_info, front/pose and publishes front/depth/image, ...

example:
  riav-depth-node --ros-args --params-file config/riav_node.yaml -p gru_iters:=8 \\
      -r image:=/camera/color/image_raw -r camera_info:=/camera/color/camera_info -r pose:=/slam/camera_pose

QoS: every input and output takes -p qos_overrides.<resolved topic>.subscription|publisher.<policy>:=VALUE
  (policies: reliability, durability, history, depth), e.g.
  -p qos_overrides./camera/image_raw.subscription.reliability:=reliable

Exit status: 0 on SIGINT/SIGTERM and for --help, 2 when a parameter (or the device) is refused at start-up
  (with --lifecycle a refusal fails the configure transition instead, and the node stays unconfigured).

parameters (rw: changeable at runtime with `ros2 param set`; ro: read-only after start-up):"""


def _own_arguments(argv: Sequence[str]) -> list[str]:
    """The node's own arguments: those before ``--ros-args`` (after it, everything is ROS's)."""
    own = list(argv[1:])
    return own[:own.index("--ros-args")] if "--ros-args" in own else own


def wants_help(argv: Sequence[str]) -> bool:
    """``-h``/``--help`` among the node's own arguments."""
    own = _own_arguments(argv)
    return "-h" in own or "--help" in own


def wants_lifecycle(argv: Sequence[str]) -> bool:
    """``--lifecycle`` among the node's own arguments: the managed node instead of the plain one."""
    return "--lifecycle" in _own_arguments(argv)


def usage() -> str:
    from riav_ros.node.param_table import parameter_rows  # NodeParams imports torch: only for --help

    rows = parameter_rows()
    width = max(len(row.name) for row in rows)
    dwidth = max(len(row.default) for row in rows)
    lines = [f"  {row.name:<{width}}  {row.default:<{dwidth}}  {'rw' if row.runtime else 'ro'}  {row.description}"
             + (f" ({row.limits})" if row.limits else "") for row in rows]
    return USAGE + "\n" + "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``riav-depth-node [--help] [--lifecycle] [--ros-args ...]``: the help text, or the node."""
    argv = list(sys.argv if argv is None else argv)
    if wants_help(argv):
        try:
            print(usage(), flush=True)
        except BrokenPipeError:  # `riav-depth-node --help | head`: the reader has what it wanted
            sys.stdout = None  # nothing left to flush at exit
        return 0
    stop = StopRequest()
    stop.install()  # for the rest of the process: the node's clean-up disarms it, nothing restores it
    # A signal only sets the event during the imports: a KeyboardInterrupt raised inside a C extension's
    # initialisation (torch's) can abort the whole process instead of unwinding.
    with stop.deferred():
        from riav_ros.node.runner import run_node  # rclpy, torch and the model only when the node runs

        if wants_lifecycle(argv):
            from riav_ros.node.lifecycle_node import DepthLifecycleNode as node_class
        else:
            from riav_ros.node.depth_node import DepthNode as node_class
    try:
        if stop.event.is_set():
            raise KeyboardInterrupt
        return run_node(node_class, argv, stop)  # handles every signal from its first statement on
    except KeyboardInterrupt:  # during the imports, or before run_node's first statement
        stop.disarm()
        print(f"riav-depth-node: interrupted during start-up ({stop.name}); exiting", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE


if __name__ == "__main__":
    sys.exit(main())
