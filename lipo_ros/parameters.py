"""
The one parameter table: names, types, defaults, ranges and descriptions for every node.

ROS-free on purpose: the nodes build ParameterDescriptors from it, and offline tools (replay,
benchmarks) read the same YAML file into the same LipoConfig through it.
"""

from dataclasses import dataclass
from typing import Any, Dict, Iterable, Optional, Sequence, Tuple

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
       read_only=True, config_field='position_lower_rad'),
    _S('position_upper_rad', DOUBLE_ARRAY, [],
       'Joint upper position limits, rad, one per joint; empty = no limits.', -100.0, 100.0,
       read_only=True, config_field='position_upper_rad'),
    _S('limit_tolerance_rad', DOUBLE, 0.02,
       'Chunk targets this far beyond a limit are clamped; farther rejects the chunk.', 0.0, 1.0,
       read_only=True, config_field='limit_tolerance_rad'),
    _S('velocity_limit_rad_s', DOUBLE_ARRAY, [],
       'Optional joint velocity limits inside the QP, rad/s; empty = none.', 0.0, 1000.0,
       read_only=True, config_field='velocity_limit_rad_s'),
    _S('acceleration_limit_rad_s2', DOUBLE_ARRAY, [],
       'Optional joint acceleration limits inside the QP, rad/s^2; empty = none.', 0.0, 1e5,
       read_only=True, config_field='acceleration_limit_rad_s2'),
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
    _S('point_time_from_start_s', DOUBLE, 0.0025,
       'time_from_start of the streamed point (stamp 0 = now); the point is the trajectory at '
       'now + this, so the lead adds no lag, s. Shared: the smoother freezes it too (every '
       'sample sent ahead is committed). Read-only: the frozen window depends on it.',
       0.0, 1.0, read_only=True, config_field='command_lead_s'),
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
       read_only=True, config_field='max_chunk_jump_rad'),
    _S('startup_max_velocity_rad_s', DOUBLE, 0.5,
       'Peak joint speed of the start-up ramp to a far first chunk, rad/s.', 0.001, 100.0,
       read_only=True, config_field='startup_max_velocity_rad_s'),
    _S('solver_time_limit_s', DOUBLE, 0.02,
       'QP time budget; on overrun the blended reference is used, s.', 1e-5, 1.0,
       config_field='solver_time_limit_s'),
    _S('qp_max_rounds', INT, 3,
       'Most rounds of 34 OSQP iterations per QP; they stop once a duality-gap bound certifies '
       'the answer within 1 % of the optimum. 1 = a fixed 34-iteration budget.', 1, 10,
       config_field='qp_max_rounds'),
    _S('task_space_tolerance_mm', DOUBLE, 0.0,
       'With a kinematic chain (kinematics_tip_link), shrink eps per step so the worst-case '
       'tip deviation stays within this, mm; 0 = only report it.', 0.0, 10000.0,
       config_field='task_space_tolerance_mm'),
    _S('max_abs_position_rad', DOUBLE, 12.57,
       'Plausibility bound that holds without limits: a chunk target beyond +-this on any '
       'joint (1e3 rad, degrees for radians) is rejected, rad.', 0.1, 1000.0, read_only=True,
       config_field='max_abs_position_rad'),
    _S('max_ramp_distance_rad', DOUBLE, 3.2,
       'At rest, a chunk starting farther from the arm than this is rejected, not ramped to, '
       'rad.', 0.001, 100.0, read_only=True, config_field='max_ramp_distance_rad'),
    _S('max_ramp_duration_s', DOUBLE, 15.0,
       'A start-up / resume ramp that would take longer is rejected, s.', 0.1, 600.0,
       read_only=True, config_field='max_ramp_duration_s'),
    _S('startup_max_acceleration_rad_s2', DOUBLE, 1.0,
       'Peak joint acceleration of the start-up / resume ramp, rad/s^2.', 0.001, 1e4,
       read_only=True, config_field='startup_max_acceleration_rad_s2'),
    _S('transition_max_velocity_rad_s', DOUBLE, 3.0,
       'Peak joint velocity of the blend into a chunk near the plan (a larger gap gets a '
       'longer blend), rad/s.', 0.001, 1e4, read_only=True,
       config_field='transition_max_velocity_rad_s'),
    _S('transition_max_acceleration_rad_s2', DOUBLE, 50.0,
       'Peak joint acceleration of the blend into a chunk near the plan, rad/s^2.', 0.001,
       1e5, read_only=True, config_field='transition_max_acceleration_rad_s2'),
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
    _S('allow_bypass', BOOL, False,
       'Whether ~/bypass may switch the smoothing off (limits hold in bypass too).',
       read_only=True),
    _S('limits_from_urdf', BOOL, False,
       'Take position and velocity limits from the URDF (urdf_path or robot_description_topic);'
       ' a non-empty limit parameter overrides the URDF for every joint.', read_only=True),
    _S('reanchor_max_mismatch_rad', DOUBLE, 0.2,
       '~/resume re-anchors the plan at the measured joint state when the arm is at rest; a '
       'measurement further than this from where the plan rests (any joint) is refused with '
       'the reason (the arm was moved far, or the state is wrong), rad.', 0.0, 10.0),
    _S('path_tolerance_rad', DOUBLE, 0.1,
       'WARN on /diagnostics when a measured joint state differs from the commanded '
       'trajectory by more than this while moving (like JTC path tolerances); 0 = off, rad.',
       0.0, 10.0),
    _S('clock_jump_forward_s', DOUBLE, 0.5,
       'A forward clock jump larger than this (and any backward jump) resets the plan at the '
       'measured joint state, s.', 0.01, 100.0, read_only=True),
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
    _S('realtime_thread', BOOL, True,
       'Run the 400 Hz loop in a dedicated thread: on absolute deadlines, or under sim time '
       'woken by /clock on the sim-time grid; false: an executor timer.',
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
    _S('events_executor', BOOL, True,
       "Spin the executable's process with rclpy.experimental.EventsExecutor (default) or, "
       'false, with the SingleThreadedExecutor: with /clock and /joint_states at 1 kHz the '
       'executor thread used 17.5-21.6 % of a core instead of 21-41 %, and kept 354-398 of '
       'the 400 sim-time ticks/s instead of 114-258 (bench_runtime inputs1k, 7 runs); '
       'any node of the process setting it false selects the SingleThreadedExecutor.',
       read_only=True),
)

OUTPUT_MODES = ('joint_trajectory', 'float64_array', 'both')

# Output groups: one policy, several controllers (README -> Connecting the controller).
OUTPUT_GROUP_PARAMETERS: Tuple[ParameterSpec, ...] = (
    _S('output_groups', STRING_ARRAY, [],
       'Names of the output groups, each with <group>.joints, <group>.topic and '
       '<group>.mode; together they publish every joint once. Empty = one group with every '
       'joint, as output_mode / command_topic / array_command_topic say.', read_only=True),
    _S('window_duration_s', DOUBLE, 0.1,
       'jtc_window: the stretch of the spline each message carries, s.', 0.005, 2.0,
       read_only=True),
    _S('window_point_spacing_s', DOUBLE, 0.01,
       'jtc_window: time between the points of a window, s.', 0.001, 0.5, read_only=True),
    _S('window_time_base', STRING, 'absolute',
       "jtc_window: 'absolute' (header.stamp = the tick's time, exact when the controller "
       "shares the clock) or 'zero' (stamp 0 = start at the controller's first sample).",
       read_only=True),
)
INTERPOLATOR_PARAMETERS = INTERPOLATOR_PARAMETERS + OUTPUT_GROUP_PARAMETERS

OUTPUT_GROUP_MODES = ('jtc_point', 'jtc_window', 'float64_array')
WINDOW_TIME_BASES = ('absolute', 'zero')
GROUP_FIELDS = ('joints', 'topic', 'mode')


@dataclass(frozen=True)
class OutputGroup:
    """One controller the interpolator feeds: its joints, topic and message mode."""

    name: str
    joints: Tuple[str, ...]
    topic: str
    mode: str


def output_group_specs(group: str) -> Tuple[ParameterSpec, ...]:
    """Return the parameters of one output group (declared once output_groups is known)."""
    return (
        _S(f'{group}.joints', STRING_ARRAY, [],
           f'Joints output group {group!r} publishes (a subset of joint_names).',
           read_only=True),
        _S(f'{group}.topic', STRING, '',
           f'Topic of output group {group!r} (e.g. /arm_controller/joint_trajectory).',
           read_only=True),
        _S(f'{group}.mode', STRING, 'jtc_window',
           f"Mode of output group {group!r}: {', '.join(OUTPUT_GROUP_MODES)}.",
           read_only=True),
    )


def output_groups_from_values(values: Dict[str, Any],
                              joint_names: Sequence[str]) -> Tuple[OutputGroup, ...]:
    """
    Return the output groups the parameter values describe.

    With no ``output_groups`` the legacy single group: every joint, as ``output_mode`` says
    ('both' = a JTC and a Float64MultiArray group with every joint). Otherwise the groups
    must partition ``joint_names``: a joint in no group, in two groups or not configured
    raises ValueError naming it and the rule.
    """
    names = [str(n) for n in values.get('output_groups') or []]
    joint_names = tuple(joint_names)
    if not names:
        mode = values.get('output_mode', 'joint_trajectory')
        groups = []
        if mode in ('joint_trajectory', 'both'):
            groups.append(OutputGroup('joint_trajectory', joint_names,
                                      values.get('command_topic',
                                                 '/arm_controller/joint_trajectory'),
                                      'jtc_point'))
        if mode in ('float64_array', 'both'):
            groups.append(OutputGroup('float64_array', joint_names,
                                      values.get('array_command_topic',
                                                 '/forward_position_controller/commands'),
                                      'float64_array'))
        return tuple(groups)
    if len(set(names)) != len(names):
        raise ValueError(f'output_groups: names must be unique, got {names}')
    owner: Dict[str, str] = {}
    groups = []
    for name in names:
        joints = tuple(str(j) for j in values.get(f'{name}.joints') or [])
        topic = str(values.get(f'{name}.topic') or '')
        mode = str(values.get(f'{name}.mode') or 'jtc_window')
        if not joints:
            raise ValueError(f'{name}.joints: output group {name!r} needs at least one joint')
        if not topic:
            raise ValueError(f'{name}.topic: output group {name!r} needs a topic')
        if mode not in OUTPUT_GROUP_MODES:
            raise ValueError(f'{name}.mode: must be one of {OUTPUT_GROUP_MODES}, got {mode!r}')
        for joint in joints:
            if joint not in joint_names:
                raise ValueError(f'{name}.joints: {joint!r} is not in joint_names '
                                 f'{list(joint_names)}')
            if joint in owner:
                raise ValueError(f'{name}.joints: {joint!r} is already published by output group '
                                 f'{owner[joint]!r}; the groups must partition joint_names')
            owner[joint] = name
        groups.append(OutputGroup(name, joints, topic, mode))
    missing = [j for j in joint_names if j not in owner]
    if missing:
        raise ValueError(f'output_groups: joints {missing} are in no output group, so no '
                         "controller would receive their commands; add them to a group's "
                         '<group>.joints')
    return tuple(groups)


def check_window(values: Dict[str, Any]) -> str:
    """Return why the window parameters are inconsistent, or ''."""
    base = values.get('window_time_base', 'absolute')
    if base not in WINDOW_TIME_BASES:
        return f'window_time_base: must be one of {WINDOW_TIME_BASES}, got {base!r}'
    duration = float(values.get('window_duration_s', 0.1))
    spacing = float(values.get('window_point_spacing_s', 0.01))
    if spacing > duration:
        return (f'window_point_spacing_s: {spacing} is longer than window_duration_s '
                f'{duration}; a window needs at least two points')
    return ''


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


def _flattened(section: Dict[str, Any], prefix: str = '') -> Dict[str, Any]:
    """Turn nested mappings into dotted names, as rcl reads them (arm: {joints: ..})."""
    flat: Dict[str, Any] = {}
    for key, value in section.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            flat.update(_flattened(value, name + '.'))
        else:
            flat[name] = value
    return flat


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
        values.update(_flattened(section['ros__parameters'] or {}))
    if not values and document:
        raise ValueError(f'{path}: no ros__parameters for /** or {node_name!r}')
    return values
