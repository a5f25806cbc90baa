"""The live ROS 2 node: entry point, plain and lifecycle nodes, diagnostics, parameter table."""
