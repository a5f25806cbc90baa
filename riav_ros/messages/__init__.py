"""ROS messages <-> arrays: images, camera models, poses, depth outputs (pure, no rclpy)."""
