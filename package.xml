<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>riav_ros</name>
  <version>0.1.0</version>
  <description>Live multi-view metric depth from a posed camera stream with RIAV-MVS (CVPR 2023).</description>
  <maintainer email="dev@riav-ros.invalid">riav_ros developers</maintainer>
  <license>MIT</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <!-- pose_source:=tf subscribes /tf and /tf_static (a pip install builds TFMessage: scripts/build_tf2_msgs.sh) -->
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- rosbags: sqlite3 bags and message types only a bag defines; the rosdep key installs it with pip -->
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- No rosdep key exists for these runtime imports; they come from pip (setup.py install_requires):
       torch (install it first with pip, pinned: see README), mcap (the MCAP reader and writer, >= 1.5),
       zstandard and lz4 (chunk decompression in riav_ros.bag.mcap_records). -->
  <!-- Optional, not declared: onnx and onnxruntime (pip extra "onnx") are imported only for ONNX export and
       backend:=onnxruntime; the key python3-onnxruntime-pip exists for those who want it from rosdep. -->

  <test_depend>python3-pytest</test_depend>
  <!-- the tests also read bags with mcap-ros2-support (rosdep key of the same name, installed with pip) -->
  <test_depend>mcap-ros2-support</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
