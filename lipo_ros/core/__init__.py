"""ROS-free core of lipo_ros: configuration, chunks, reference, jerk QP, splines, timeline."""
