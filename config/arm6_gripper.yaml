# Example: a 6-DoF arm with a gripper that is passed through unsmoothed.
# Use: ros2 run lipo_ros smoother --ros-args --params-file config/arm6_gripper.yaml
# Every other parameter keeps its default (see lipo.yaml for all of them, commented).
/**:
  ros__parameters:
    joint_names: [shoulder_pan, shoulder_lift, elbow, wrist_1, wrist_2, wrist_3, gripper]
    passthrough_joints: [gripper]   # follows the policy's blended gripper command, no QP
    # Per-joint bounds: looser on the wrist joints (short lever arms to the tool), none on the
    # gripper (passthrough). Worst-case tool deviation they allow: README -> Task space.
    eps_blend_rad: [0.02, 0.02, 0.02, 0.03, 0.03, 0.03, 0.0]
    eps_path_rad: [0.003, 0.003, 0.003, 0.005, 0.005, 0.005, 0.0]
    position_lower_rad: [-3.14, -3.14, -3.14, -3.14, -3.14, -6.28, 0.0]
    position_upper_rad: [3.14, 3.14, 3.14, 3.14, 3.14, 6.28, 0.085]
    # The arm's six joints to joint_trajectory_controller (a window of the spline per message,
    # which a late tick cannot stop), the gripper to a forward command controller: JTC rejects
    # a message with a joint it does not control, so the two cannot share one topic.
    output_groups: [arm, gripper]
    arm:
      joints: [shoulder_pan, shoulder_lift, elbow, wrist_1, wrist_2, wrist_3]
      topic: arm_controller/joint_trajectory
      mode: jtc_window
    gripper:
      joints: [gripper]
      topic: gripper_controller/commands
      mode: float64_array
    # Task-space bound of the tool flange (diagnostics and /lipo/metrics, in mm). The URDF
    # comes from robot_description (robot_state_publisher); for the example robot set
    # urdf_path to the installed share/lipo_ros/config/arm6_gripper.urdf.
    kinematics_base_link: base_link
    kinematics_tip_link: tool0
