"""ros2 launch riav_ros riav_depth.launch.py [namespace:=/robot] [params_file:=...] [image:=...] ... [lifecycle:=true]

Starts riav-depth-node with a parameters file (default: the installed config/riav_node.yaml), the three
input remaps and an optional namespace. Arguments (`ros2 launch riav_ros riav_depth.launch.py --show-args`):

  namespace         namespace of the node and its outputs (default: none)
  params_file       node parameters YAML (default: share/riav_ros/config/riav_node.yaml)
  image             colour image topic (base name; with image_transport compressed the node reads IMAGE/compressed)
  camera_info       camera_info topic of that image
  pose              camera pose topic (PoseStamped or Odometry, see pose_msg_type in the params file)
  image_transport   raw or compressed
  use_sim_time      true when the clock comes from a bag (riav-bag-play --clock, ros2 bag play --clock)
  device            torch device (cpu, cuda, cuda:N, mps)
  checkpoint        model checkpoint path
  pose_source       topic or tf
  lifecycle         true: the managed node (riav-depth-node --lifecycle), started unconfigured
  log_level         ROS log level (debug, info, warn, error, fatal)

image_transport, use_sim_time, device, checkpoint and pose_source override the parameters file only when
given; left out, the file's value (or the node's default) stands. The rules are riav_ros/node/launch_args.py.
"""
from launch import LaunchContext, LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from riav_ros.node import launch_args


def _node(context: LaunchContext) -> list[Node]:
    """The node from the values given on the command line (or the declared defaults)."""
    given = {argument.name: context.launch_configurations.get(argument.name, argument.default)
             for argument in launch_args.LAUNCH_ARGUMENTS}
    return [Node(
        package="riav_ros",
        executable="riav-depth-node",
        name="riav_depth_node",
        namespace=given["namespace"],
        parameters=[launch_args.params_file(given, FindPackageShare("riav_ros").perform(context)),
                    launch_args.parameter_overrides(given)],
        remappings=launch_args.remappings(given),
        arguments=launch_args.node_arguments(given),
        ros_arguments=launch_args.ros_arguments(given),
        output="screen",
        emulate_tty=True,
    )]


def generate_launch_description() -> LaunchDescription:
    arguments = [DeclareLaunchArgument(argument.name, default_value=argument.default, description=argument.description)
                 for argument in launch_args.LAUNCH_ARGUMENTS]
    return LaunchDescription([*arguments, OpaqueFunction(function=_node)])
