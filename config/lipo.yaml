# lipo_ros parameters: one file for every node (receiver, smoother, interpolator) and for the
# offline replay tool (python -m lipo_ros.replay ... --params config/lipo.yaml).
# Defaults follow the LiPo paper: T = 50 steps at 30 Hz, delay window 5 steps, blend zone to
# step 10, eps_blend 0.02 rad, eps_path 0.003 rad. Ranges are in each parameter's descriptor
# (ros2 param describe /lipo_smoother <name>).
/**:
  ros__parameters:
    # --- joints -------------------------------------------------------------------------
    # Controller joint order; chunks are mapped to it by name (extra joints are ignored,
    # missing ones reject the chunk). Read-only at runtime.
    joint_names: [joint1, joint2, joint3, joint4, joint5, joint6, joint7]
    # Joints that follow the blended reference without the QP (e.g. a gripper). Uncomment:
    # passthrough_joints: [gripper]

    # --- the LiPo model -----------------------------------------------------------------
    action_rate_hz: 30.0            # policy action rate, 1/dt (read-only at runtime)
    chunk_length_steps: 50          # expected actions per chunk, T
    delay_steps: 5                  # minimum inference-delay window t_d (frozen, eps = 0)
    blend_end_steps: 10             # end of the linear blend zone t_b (> delay_steps)
    min_blend_steps: 3              # blend steps kept when latency eats the blend zone
    eps_blend_rad: [0.02]           # |eps| bound in the blend zone; 1 value or 1 per joint
    eps_path_rad: [0.003]           # |eps| bound after the blend zone; 1 value or 1 per joint
    solver_time_limit_s: 0.02       # QP budget; on overrun the blended reference is used
    qp_max_rounds: 3                # most OSQP rounds of 34 iterations; they stop once the
                                    # answer is certified within 1 % of the QP optimum (3: the
                                    # fewest that keep every benchmark family within 1 %)
    # Task space (needs kinematics_tip_link below): shrink eps per step so that the worst-case
    # tip deviation stays within this many mm. 0 = only report it (diagnostics, /lipo/metrics).
    task_space_tolerance_mm: 0.0

    # --- limits (optional; read-only at runtime) ----------------------------------------
    # Joint position limits, one per joint; they always hold at the output. Uncomment:
    # position_lower_rad: [-2.9, -1.8, -2.9, -3.0, -2.9, -0.1, -2.9]
    # position_upper_rad: [2.9, 1.8, 2.9, 0.0, 2.9, 3.7, 2.9]
    limit_tolerance_rad: 0.02       # chunk targets this far past a limit are clamped
    # Velocity / acceleration limits inside the QP (rad/s, rad/s^2). Uncomment:
    # velocity_limit_rad_s: [2.0]
    # acceleration_limit_rad_s2: [20.0]
    # Position and velocity limits from the URDF (urdf_path, else robot_description_topic);
    # a limit list given above wins over the URDF for every joint. No start before the URDF.
    limits_from_urdf: false

    # --- scheduling ---------------------------------------------------------------------
    execution_horizon_steps: 25     # request the next chunk after this many steps
    request_margin_s: 0.05          # extra lead when the plan is about to run out
    request_timeout_s: 1.0          # re-request when a request stays unanswered
    initial_latency_s: 0.1          # latency assumed before any was measured
    latency_window: 20              # chunks in the latency estimate
    latency_percentile: 90.0        # percentile of recent latencies planned with
    commit_lookahead_s: 0.01        # how far ahead the interpolator may have sampled when a
                                    # new plan reaches it (raised to the measured delay)

    # --- safety -------------------------------------------------------------------------
    stop_tail_steps: 15             # smooth stop appended to every plan (0.5 s at 30 Hz)
    max_future_stamp_s: 0.05        # reject chunks stamped further in the future
    max_chunk_jump_rad: 0.5         # reject a chunk this far from the running plan
    startup_max_velocity_rad_s: 0.5 # peak speed of the start-up ramp to a far first chunk
    startup_max_acceleration_rad_s2: 1.0  # peak acceleration of that ramp
    max_abs_position_rad: 12.57     # plausibility bound (4 pi): farther targets are rejected
    max_ramp_distance_rad: 3.2      # at rest, a chunk farther away is rejected, not ramped to
    max_ramp_duration_s: 15.0       # a ramp that would take longer is rejected
    allow_bypass: false             # ~/bypass may switch smoothing off (limits still hold)
    transition_max_velocity_rad_s: 3.0       # a blend to a new chunk is lengthened to stay
    transition_max_acceleration_rad_s2: 50.0 # within these (and the rate limits, if set)
    joint_state_timeout_s: 5.0      # ERROR diagnostic when no joint state came by then
    reanchor_max_mismatch_rad: 0.2  # ~/resume re-anchors at the measured state up to this
    path_tolerance_rad: 0.1         # WARN when the measured state is farther from the command
    clock_jump_forward_s: 0.5       # a forward clock step beyond this (or any back) resets
    # Start without joint states (simulation only) from here. Uncomment:
    # initial_positions: [0.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0]

    # --- topics (read-only; remap or set here) ------------------------------------------
    # Relative names resolve in the node's namespace (__ns:=/robot1 -> /robot1/joint_states);
    # a leading slash pins a topic to the root. /diagnostics is always absolute.
    chunk_topic: policy/action_chunk               # JointTrajectory chunks in
    chunk_array_topic: policy/action_chunk_array   # Float64MultiArray chunks in
    array_latency_s: 0.1            # unstamped array chunks: observation = arrival - this
    validated_chunk_topic: lipo/chunk              # receiver -> smoother
    request_topic: policy/chunk_request            # std_msgs/Header: infer the next chunk
    joint_states_topic: joint_states
    plan_topic: lipo/plan                          # smoother -> interpolator
    diagnostics_period_s: 1.0
    hardware_id: ''                 # of the /diagnostics statuses; '' = the namespace
    events_executor: true           # rclpy's EventsExecutor (false: SingleThreadedExecutor):
                                    # far less executor CPU with 1 kHz inputs (README)
    # Task-space deviation bound (paper Sec. III-D): the chain base -> tip of the robot's URDF.
    # Empty tip link = off. The URDF comes from urdf_path, or else from robot_description_topic
    # (std_msgs/String, transient local, as robot_state_publisher publishes it).
    kinematics_base_link: ''
    kinematics_tip_link: ''
    urdf_path: ''
    robot_description_topic: robot_description
    executor_priority: 20           # SCHED_FIFO of the smoother executable's executor thread
                                    # (chunk -> plan); below realtime_priority; 0 = normal

    # --- interpolator -------------------------------------------------------------------
    rate_hz: 400.0                  # command rate to the controller
    output_mode: joint_trajectory   # joint_trajectory | float64_array | both
    command_topic: arm_controller/joint_trajectory
    array_command_topic: forward_position_controller/commands
    point_time_from_start_s: 0.0025 # JTC: stamp 0, the point is the trajectory at now + this
    output_groups: []               # [] = one group with every joint, as output_mode says;
                                    # else names, each with <name>.joints / .topic / .mode
                                    # (jtc_point | jtc_window | float64_array), see
                                    # arm6_gripper.yaml and aloha_bimanual.yaml
    window_duration_s: 0.1          # jtc_window: stretch of the spline per message
    window_point_spacing_s: 0.01    # jtc_window: time between its points
    window_time_base: absolute      # jtc_window: absolute (stamp = tick) | zero (stamp 0)
    realtime_thread: true           # loop thread (sim time: woken by /clock); false: timer
    realtime_priority: 50           # SCHED_FIFO priority of that thread; 0 = normal
