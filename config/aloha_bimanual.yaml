# Example: a bimanual ALOHA-style robot. One policy chunk of 14 joints (two 6-joint arms and
# two grippers) feeds four controllers: each arm's joint_trajectory_controller (a window of the
# spline per message) and each gripper's forward command controller (positions only).
# Use: ros2 run lipo_ros smoother --ros-args --params-file config/aloha_bimanual.yaml
# The JTC settings that go with it: README -> Connecting the controller.
/**:
  ros__parameters:
    joint_names: [left_waist, left_shoulder, left_elbow, left_forearm_roll, left_wrist_angle,
                  left_wrist_rotate, left_gripper,
                  right_waist, right_shoulder, right_elbow, right_forearm_roll,
                  right_wrist_angle, right_wrist_rotate, right_gripper]
    passthrough_joints: [left_gripper, right_gripper]   # follow the blended command, no QP
    action_rate_hz: 50.0            # ALOHA records at 50 Hz
    chunk_length_steps: 100         # ACT's chunk size on ALOHA
    execution_horizon_steps: 50
    eps_blend_rad: [0.02, 0.02, 0.02, 0.03, 0.03, 0.03, 0.0,
                    0.02, 0.02, 0.02, 0.03, 0.03, 0.03, 0.0]
    eps_path_rad: [0.003, 0.003, 0.003, 0.005, 0.005, 0.005, 0.0,
                   0.003, 0.003, 0.003, 0.005, 0.005, 0.005, 0.0]
    output_groups: [left_arm, left_gripper, right_arm, right_gripper]
    left_arm:
      joints: [left_waist, left_shoulder, left_elbow, left_forearm_roll, left_wrist_angle,
               left_wrist_rotate]
      topic: left_arm_controller/joint_trajectory
      mode: jtc_window
    left_gripper:
      joints: [left_gripper]
      topic: left_gripper_controller/commands
      mode: float64_array
    right_arm:
      joints: [right_waist, right_shoulder, right_elbow, right_forearm_roll, right_wrist_angle,
               right_wrist_rotate]
      topic: right_arm_controller/joint_trajectory
      mode: jtc_window
    right_gripper:
      joints: [right_gripper]
      topic: right_gripper_controller/commands
      mode: float64_array
