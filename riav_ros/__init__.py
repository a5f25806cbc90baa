"""The rclpy layer around riav_core: message conversion, synchronisation, the depth pipeline and the live node."""
