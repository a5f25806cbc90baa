"""ros2 launch riav_ros riav_depth.launch.py [namespace:=/robot] [params_file:=...] [image:=...] ...

Starts riav-depth-node with a parameters file (default: the installed config/riav_node.yaml), the three
input remaps and an optional namespace. Arguments:

  namespace         namespace of the node and its outputs (default: none)
  params_file       node parameters YAML (default: share/riav_ros/config/riav_node.yaml)
  image             colour image topic (base name; with image_transport:=compressed the node reads IMAGE/compressed)
  camera_info       camera_info topic of that image
  pose              camera pose topic (PoseStamped or Odometry, see pose_msg_type in the params file)
  image_transport   raw or compressed
  use_sim_time      true when the clock comes from a bag (riav-bag-play --clock, ros2 bag play --clock)
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    arguments = [
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the node and its outputs"),
        DeclareLaunchArgument("params_file", description="node parameters YAML",
                              default_value=PathJoinSubstitution([FindPackageShare("riav_ros"), "config",
                                                                  "riav_node.yaml"])),
        DeclareLaunchArgument("image", default_value="/camera/image_raw", description="colour image topic"),
        DeclareLaunchArgument("camera_info", default_value="/camera/camera_info", description="camera_info topic"),
        DeclareLaunchArgument("pose", default_value="/camera/pose", description="camera pose topic"),
        DeclareLaunchArgument("image_transport", default_value="raw", choices=["raw", "compressed"],
                              description="raw Image, or CompressedImage on <image>/compressed"),
        DeclareLaunchArgument("use_sim_time", default_value="false", choices=["true", "false"],
                              description="use /clock (bag playback)"),
    ]
    node = Node(
        package="riav_ros",
        executable="riav-depth-node",
        name="riav_depth_node",
        namespace=LaunchConfiguration("namespace"),
        parameters=[LaunchConfiguration("params_file"),
                    {"image_transport": LaunchConfiguration("image_transport"),
                     "use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"), value_type=bool)}],
        remappings=[("image", LaunchConfiguration("image")), ("camera_info", LaunchConfiguration("camera_info")),
                    ("pose", LaunchConfiguration("pose"))],
        output="screen",
        emulate_tty=True,
    )
    return LaunchDescription([*arguments, node])
