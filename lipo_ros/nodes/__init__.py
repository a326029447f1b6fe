"""Thin rclpy nodes over the lipo_ros core."""
