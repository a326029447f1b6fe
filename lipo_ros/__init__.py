"""lipo_ros: LiPo smoothing of learned-policy action chunks for ROS 2."""
