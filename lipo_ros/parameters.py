"""
The one parameter table: names, types, defaults, ranges and descriptions for every node.

ROS-free on purpose: the nodes build ParameterDescriptors from it, and offline tools (replay,
benchmarks) read the same YAML file into the same LipoConfig through it.
"""

from dataclasses import dataclass
from typing import Any, Dict, Iterable, Optional, Tuple

from lipo_ros.core.config import LipoConfig

BOOL, INT, DOUBLE, STRING, DOUBLE_ARRAY, STRING_ARRAY = (
    'bool', 'int', 'double', 'string', 'double_array', 'string_array')

DEFAULT_JOINTS = ('joint1', 'joint2', 'joint3', 'joint4', 'joint5', 'joint6', 'joint7')


@dataclass(frozen=True)
class ParameterSpec:
    """One ROS parameter: how it is declared and, if it feeds LipoConfig, which field."""

    name: str
    kind: str
    default: Any
    description: str
    low: Optional[float] = None
    high: Optional[float] = None
    read_only: bool = False
    config_field: Optional[str] = None


_S = ParameterSpec

# Parameters shared by all three nodes (the LiPo model and the joint set).
LIPO_PARAMETERS: Tuple[ParameterSpec, ...] = (
    _S('joint_names', STRING_ARRAY, list(DEFAULT_JOINTS),
       'Joints in controller order; chunks are mapped to it by name.', read_only=True,
       config_field='joint_names'),
    _S('passthrough_joints', STRING_ARRAY, [],
       'Joints not smoothed by the QP (e.g. a gripper): they follow the blended reference.',
       read_only=True, config_field='passthrough_joints'),
    _S('action_rate_hz', DOUBLE, 30.0, 'Policy action rate (1 / dt) in Hz.', 1.0, 1000.0,
       read_only=True),
    _S('chunk_length_steps', INT, 50, 'Expected actions per chunk (H).', 12, 2000,
       config_field='chunk_length_steps'),
    _S('delay_steps', INT, 5, 'Minimum inference-delay window t_d in steps (frozen, eps = 0).',
       0, 500, config_field='delay_steps'),
    _S('blend_end_steps', INT, 10, 'End of the linear blend zone t_b in steps (> delay_steps).',
       1, 1000, config_field='blend_end_steps'),
    _S('min_blend_steps', INT, 3,
       'Blend steps kept when latency pushes the delay window past blend_end_steps.', 1, 100,
       config_field='min_blend_steps'),
    _S('eps_blend_rad', DOUBLE_ARRAY, [0.02],
       'Deviation bound in the blend zone, rad; one value or one per joint.', 0.0, 1.0,
       config_field='eps_blend_rad'),
    _S('eps_path_rad', DOUBLE_ARRAY, [0.003],
       'Deviation bound after the blend zone, rad; one value or one per joint.', 0.0, 1.0,
       config_field='eps_path_rad'),
    _S('position_lower_rad', DOUBLE_ARRAY, [],
       'Joint lower position limits, rad, one per joint; empty = no limits.', -100.0, 100.0,
       config_field='position_lower_rad'),
    _S('position_upper_rad', DOUBLE_ARRAY, [],
       'Joint upper position limits, rad, one per joint; empty = no limits.', -100.0, 100.0,
       config_field='position_upper_rad'),
    _S('limit_tolerance_rad', DOUBLE, 0.02,
       'Chunk targets this far beyond a limit are clamped; farther rejects the chunk.', 0.0, 1.0,
       config_field='limit_tolerance_rad'),
    _S('velocity_limit_rad_s', DOUBLE_ARRAY, [],
       'Optional joint velocity limits inside the QP, rad/s; empty = none.', 0.0, 1000.0,
       config_field='velocity_limit_rad_s'),
    _S('acceleration_limit_rad_s2', DOUBLE_ARRAY, [],
       'Optional joint acceleration limits inside the QP, rad/s^2; empty = none.', 0.0, 1e5,
       config_field='acceleration_limit_rad_s2'),
    _S('execution_horizon_steps', INT, 25,
       'Request the next chunk after this many steps of the current one (closed-loop rate).',
       1, 2000, config_field='execution_horizon_steps'),
    _S('request_margin_s', DOUBLE, 0.05,
       'Extra lead when requesting before the plan runs out, s.', 0.0, 10.0,
       config_field='request_margin_s'),
    _S('request_timeout_s', DOUBLE, 1.0, 'Ask again if a request is unanswered this long, s.',
       0.01, 60.0, config_field='request_timeout_s'),
    _S('initial_latency_s', DOUBLE, 0.1, 'Latency assumed until chunks were measured, s.',
       0.0, 10.0, config_field='initial_latency_s'),
    _S('latency_window', INT, 20, 'Chunks in the latency estimate.', 1, 10000,
       config_field='latency_window'),
    _S('latency_percentile', DOUBLE, 90.0, 'Percentile of recent latencies planned with.',
       1.0, 100.0, config_field='latency_percentile'),
    _S('commit_lookahead_s', DOUBLE, 0.01,
       'How far ahead of now the interpolator may have used the plan when a new one reaches '
       'it (raised on the fly to the measured chunk-to-plan time), s.', 0.0, 1.0,
       config_field='commit_lookahead_s'),
    _S('stop_tail_steps', INT, 15, 'Steps of the smooth stop appended to every plan.', 3, 1000,
       config_field='stop_tail_steps'),
    _S('max_future_stamp_s', DOUBLE, 0.05,
       'Chunks stamped further than this in the future are rejected, s.', 0.0, 10.0,
       config_field='max_future_stamp_s'),
    _S('max_chunk_jump_rad', DOUBLE, 0.5,
       'Reject a chunk whose first usable action is this far from the plan, rad.', 0.001, 10.0,
       config_field='max_chunk_jump_rad'),
    _S('startup_max_velocity_rad_s', DOUBLE, 0.5,
       'Peak joint speed of the start-up ramp to a far first chunk, rad/s.', 0.001, 100.0,
       config_field='startup_max_velocity_rad_s'),
    _S('solver_time_limit_s', DOUBLE, 0.02,
       'QP time budget; on overrun the blended reference is used, s.', 1e-5, 1.0,
       config_field='solver_time_limit_s'),
    _S('qp_max_rounds', INT, 1,
       'Rounds of 40 OSQP iterations per QP (a second one runs only when the answer keeps '
       'under 10 % of the reference jerk): 2 = nearer the optimum, 0.25-0.5 ms slower.', 1, 10,
       config_field='qp_max_rounds'),
    _S('task_space_tolerance_mm', DOUBLE, 0.0,
       'With a kinematic chain (kinematics_tip_link), shrink eps per step so the worst-case '
       'tip deviation stays within this, mm; 0 = only report it.', 0.0, 10000.0,
       config_field='task_space_tolerance_mm'),
)

RECEIVER_PARAMETERS: Tuple[ParameterSpec, ...] = (
    _S('chunk_topic', STRING, 'policy/action_chunk',
       'JointTrajectory chunks in (header.stamp = observation time).', read_only=True),
    _S('chunk_array_topic', STRING, 'policy/action_chunk_array',
       'Float64MultiArray chunks in (layout [H, J] or flat H*J).', read_only=True),
    _S('array_latency_s', DOUBLE, 0.1,
       'Float64MultiArray chunks carry no stamp: observation = arrival - this latency, s.',
       0.0, 10.0),
    _S('validated_chunk_topic', STRING, 'lipo/chunk',
       'Validated chunks out, in joint_names order.', read_only=True),
)

SMOOTHER_PARAMETERS: Tuple[ParameterSpec, ...] = (
    _S('validated_chunk_topic', STRING, 'lipo/chunk', 'Validated chunks in.', read_only=True),
    _S('plan_topic', STRING, 'lipo/plan', 'Smoothed plan out (for the interpolator).',
       read_only=True),
    _S('request_topic', STRING, 'policy/chunk_request',
       'std_msgs/Header published when the next chunk should be inferred.', read_only=True),
    _S('joint_states_topic', STRING, 'joint_states', 'Measured joint states in.',
       read_only=True),
    _S('joint_state_timeout_s', DOUBLE, 5.0,
       'Warn (ERROR diagnostic) when no joint state came within this time, s.', 0.1, 3600.0),
    _S('initial_positions', DOUBLE_ARRAY, [],
       'Start here when no joint state arrives before the timeout; empty = keep waiting.',
       -100.0, 100.0),
    _S('diagnostics_period_s', DOUBLE, 1.0, 'Period of /diagnostics and metrics, s.', 0.05,
       60.0),
    _S('kinematics_base_link', STRING, '',
       'Base link of the chain for the task-space bound; empty = no task-space bound.',
       read_only=True),
    _S('kinematics_tip_link', STRING, '',
       'Tip link (e.g. tool0) whose deviation is bounded; empty = no task-space bound.',
       read_only=True),
    _S('urdf_path', STRING, '',
       'URDF file of the robot; empty = read robot_description_topic.', read_only=True),
    _S('robot_description_topic', STRING, 'robot_description',
       'URDF as std_msgs/String (transient local, as robot_state_publisher publishes it).',
       read_only=True),
    _S('executor_priority', INT, 20,
       'SCHED_FIFO priority of the thread that spins the smoother executable (the chunk -> '
       "plan path; keep it below the interpolator's realtime_priority); 0 = normal "
       'scheduling; falls back with a warning when not permitted.', 0, 98, read_only=True),
)

INTERPOLATOR_PARAMETERS: Tuple[ParameterSpec, ...] = (
    _S('plan_topic', STRING, 'lipo/plan', 'Smoothed plan in.', read_only=True),
    _S('rate_hz', DOUBLE, 400.0, 'Command rate to the controller, Hz.', 1.0, 2000.0,
       read_only=True),
    _S('output_mode', STRING, 'joint_trajectory',
       "'joint_trajectory' (JTC), 'float64_array' (forward_position_controller) or 'both'.",
       read_only=True),
    _S('command_topic', STRING, 'arm_controller/joint_trajectory',
       'JointTrajectory commands out (single point, positions + velocities + accelerations).',
       read_only=True),
    _S('array_command_topic', STRING, 'forward_position_controller/commands',
       'Float64MultiArray position commands out.', read_only=True),
    _S('point_time_from_start_s', DOUBLE, 0.0025,
       'time_from_start of the streamed point (stamp 0 = now); the point is the trajectory at '
       'now + this, so the lead adds no lag, s.', 0.0, 1.0, read_only=True),
    _S('realtime_thread', BOOL, True,
       'Run the loop in a dedicated thread with absolute-time scheduling (off with sim time).',
       read_only=True),
    _S('realtime_priority', INT, 50,
       'SCHED_FIFO priority of the loop thread (0 = normal scheduling); falls back with a '
       'warning when not permitted.', 0, 99, read_only=True),
)

# Declared by every node: how it presents itself next to other robots.
NODE_PARAMETERS: Tuple[ParameterSpec, ...] = (
    _S('hardware_id', STRING, '',
       "hardware_id of this node's /diagnostics statuses, which tells robots apart; empty = "
       "the node's namespace without the leading slash ('lipo_ros' in the root namespace).",
       read_only=True),
    _S('events_executor', BOOL, False,
       "Spin the executable's process with rclpy.experimental.EventsExecutor instead of the "
       'SingleThreadedExecutor (experimental in Jazzy): with /clock and /joint_states at '
       '1 kHz the executor thread used 19 % of a core instead of 49 % (bench_runtime '
       'inputs1k); any node of the process asking for it selects it.', read_only=True),
)

OUTPUT_MODES = ('joint_trajectory', 'float64_array', 'both')


def specs_by_name(*groups: Iterable[ParameterSpec]) -> Dict[str, ParameterSpec]:
    """Merge parameter groups; a name may appear in several groups with one meaning."""
    merged: Dict[str, ParameterSpec] = {}
    for group in groups:
        for spec in group:
            merged.setdefault(spec.name, spec)
    return merged


def default_values(*groups: Iterable[ParameterSpec]) -> Dict[str, Any]:
    """Return the defaults of the given groups as a plain dict."""
    return {name: spec.default for name, spec in specs_by_name(*groups).items()}


def config_from_values(values: Dict[str, Any]) -> LipoConfig:
    """
    Build a LipoConfig from parameter values (missing ones take their defaults).

    Raises ValueError naming the parameter and the rule broken.
    """
    merged = default_values(LIPO_PARAMETERS)
    merged.update(values)
    kwargs: Dict[str, Any] = {'action_period_s': 1.0 / float(merged['action_rate_hz'])}
    for spec in LIPO_PARAMETERS:
        if spec.config_field is None:
            continue
        value = merged[spec.name]
        if spec.kind == DOUBLE_ARRAY:
            value = [float(v) for v in value]
            if not value:
                value = None
            elif len(value) == 1 and spec.name not in ('position_lower_rad',
                                                       'position_upper_rad'):
                value = value[0]
        elif spec.kind == STRING_ARRAY:
            value = tuple(str(v) for v in value)
        kwargs[spec.config_field] = value
    if kwargs['position_lower_rad'] is None and kwargs['position_upper_rad'] is not None:
        kwargs['position_lower_rad'] = None
    return LipoConfig(**kwargs)


def load_parameters_yaml(path: str, node_name: str = '') -> Dict[str, Any]:
    """
    Read ``ros__parameters`` from a ROS 2 params file for ``node_name``.

    Wildcard sections (``/**``) apply to every node; a section for the node's own name
    overrides them, as rcl does.
    """
    import yaml  # PyYAML ships with rclpy's dependencies; imported lazily for the core tools.

    with open(path, 'r', encoding='utf-8') as stream:
        document = yaml.safe_load(stream) or {}
    if not isinstance(document, dict):
        raise ValueError(f'{path}: not a ROS 2 parameters file (top level is not a mapping)')
    values: Dict[str, Any] = {}
    names = ['/**', '**']
    if node_name:
        names += [node_name, '/' + node_name]
    for key in names:
        section = document.get(key)
        if section is None:
            continue
        if not isinstance(section, dict) or 'ros__parameters' not in section:
            raise ValueError(f'{path}: section {key!r} has no ros__parameters')
        values.update(section['ros__parameters'] or {})
    if not values and document:
        raise ValueError(f'{path}: no ros__parameters for /** or {node_name!r}')
    return values
