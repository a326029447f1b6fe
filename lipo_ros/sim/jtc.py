"""
A test double of ROS 2 Jazzy's joint_trajectory_controller (JTC), topic interface only.

Written from the behaviour of ros2_controllers, branch ``jazzy`` at commit ed360c97d6e9
(2026-08-16), files ``joint_trajectory_controller/src/trajectory.cpp`` (``trajectory.cpp``
below) and ``joint_trajectory_controller/src/joint_trajectory_controller.cpp``
(``jtc.cpp``). No code is copied; each behaviour cites the upstream lines it follows.

Pure logic: numpy only, no clock reads. The caller passes the controller's time to
``update(t, ...)`` and the arrival time to ``receive(msg, now_s)``; lipo_ros/sim/jtc_node.py
runs it on a ROS topic at the controller rate.

What it models (the parts that decide what a streamed command becomes):

- replacement: a valid message replaces the running trajectory at the *next* update, a second
  message before that update replaces the first one unseen (jtc.cpp:1385-1399 writes a
  realtime buffer, jtc.cpp:274-284 takes it at the start of update());
- the time base: stamp 0 starts the trajectory at its first sample (trajectory.cpp:126-134),
  a non-zero stamp is absolute;
- the point before the trajectory, set at the first sample: the measured state, or with
  ``interpolate_from_desired_state`` the last command and the time of the update that wrote it
  (jtc.cpp:297-315, trajectory.cpp:50-70: missing velocities/accelerations become zeros);
- the spline per segment: linear with positions only, cubic with velocities, quintic with
  velocities and accelerations (trajectory.cpp:256-407); the command written is the sample
  one update period ahead (jtc.cpp:326-329);
- after the last point it holds that point, velocities and accelerations *as given* in the
  point (trajectory.cpp:208-253), so with a non-zero end velocity the position stops while
  the commanded velocity stays;
- ``cmd_timeout``: once the last point is older than the timeout the controller switches to
  holding the measured position (jtc.cpp:352-369, 1839-1849, hold message 2063-2087);
  ignored unless it exceeds ``goal_time`` (jtc.cpp:1232-1250);
- validate_trajectory_msg (jtc.cpp:1671-1816): joint count without
  ``allow_partial_joints_goal``, empty names/points, a foreign joint, non-zero end velocity
  without ``allow_nonzero_velocity_at_trajectory_end`` (|v| > float epsilon), a non-zero
  stamp whose end is in the past, non-increasing times, field sizes, effort fields;
- partial goals: missing joints are filled with the current position command and zero
  velocity/acceleration (jtc.cpp:1522-1601), then the joints are sorted into the
  controller's order (jtc.cpp:1603-1650).

Not modelled (none of them is reached by lipo_ros's output at the defaults): the action
interface, path/goal tolerances (default 0 = unchecked), PID adapters and speed scaling (1),
``decelerate_to_hold_position`` on timeout (needs ``max_deceleration_on_cancel`` > 0; the
double always holds), angle wraparound, integration of velocity-only points
(``allow_integration_in_goal_trajectories``), effort interfaces, and the monotonic segment
search (an optimisation with the same result).

One upstream quirk is kept on purpose: a segment whose two ends have accelerations but not
both velocities matches none of the three interpolation cases and yields zero positions
(trajectory.cpp:315-406). lipo_ros always sends the three fields together.
"""

from dataclasses import dataclass, field, replace
from typing import List, Optional, Sequence, Tuple

import numpy as np

# std::numeric_limits<float>::epsilon(), the threshold of jtc.cpp:1721 and 302.
FLOAT_EPSILON = float(np.finfo(np.float32).eps)
UPSTREAM_COMMIT = 'ed360c97d6e9e74cb884e3e39a949d987cd15c11'


@dataclass(frozen=True)
class JtcPoint:
    """One trajectory point; a field left empty upstream is None here."""

    time_from_start_s: float
    positions: np.ndarray
    velocities: Optional[np.ndarray] = None
    accelerations: Optional[np.ndarray] = None
    effort: Optional[np.ndarray] = None


@dataclass(frozen=True)
class JtcTrajectory:
    """A JointTrajectory message: joint names, header stamp (0 = start now), points."""

    joint_names: Tuple[str, ...]
    stamp_s: float
    points: Tuple[JtcPoint, ...]


@dataclass(frozen=True)
class JtcSettings:
    """The controller parameters the double reads (upstream names, seconds in ``_s``)."""

    joints: Tuple[str, ...]
    update_rate_hz: float = 500.0
    interpolate_from_desired_state: bool = False
    allow_partial_joints_goal: bool = False
    allow_nonzero_velocity_at_trajectory_end: bool = False
    cmd_timeout_s: float = 0.0
    goal_time_s: float = 0.0
    # Whether the hardware exports a velocity state interface (the measured state then
    # carries velocities, jtc.cpp:609-628).
    velocity_state_interface: bool = True

    def __post_init__(self):
        """Check the settings (the upstream parameter validation, in short)."""
        if not self.joints or len(set(self.joints)) != len(self.joints):
            raise ValueError(f'joints: must be non-empty and unique, got {self.joints!r}')
        if not self.update_rate_hz > 0.0:
            raise ValueError(f'update_rate_hz: must be > 0, got {self.update_rate_hz}')
        if self.cmd_timeout_s < 0.0 or self.goal_time_s < 0.0:
            raise ValueError('cmd_timeout_s, goal_time_s: must be >= 0')

    @property
    def update_period_s(self) -> float:
        """Return the controller's update period."""
        return 1.0 / self.update_rate_hz

    @property
    def effective_cmd_timeout_s(self) -> float:
        """Return the timeout in force: 0 unless it exceeds goal_time (jtc.cpp:1232-1250)."""
        return self.cmd_timeout_s if self.cmd_timeout_s > self.goal_time_s else 0.0


@dataclass
class JtcState:
    """A sampled or measured state: positions and optional velocities/accelerations."""

    positions: np.ndarray
    velocities: Optional[np.ndarray] = None
    accelerations: Optional[np.ndarray] = None


@dataclass
class JtcCommand:
    """What one update wrote to the command interfaces, and when."""

    t: float
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray


@dataclass
class JtcCounters:
    """Messages accepted/rejected (with the last reason) and command timeouts."""

    accepted: int = 0
    rejected: int = 0
    timeouts: int = 0
    replaced_unseen: int = 0
    last_rejection: str = ''
    rejections: List[str] = field(default_factory=list)


def _copy(array: Optional[np.ndarray]) -> Optional[np.ndarray]:
    return None if array is None else np.array(array, dtype=float)


def interpolate_between_points(t_a: float, a: JtcState, t_b: float, b: JtcState,
                               t: float) -> JtcState:
    """
    Sample the segment from state ``a`` at ``t_a`` to ``b`` at ``t_b`` at time ``t``.

    trajectory.cpp:256-407. The degree follows the fields both ends carry: positions only is
    linear, + velocities cubic, + velocities and accelerations quintic (the quintic's
    coefficients match position, velocity and acceleration at both ends). Outside the segment
    the time is clamped to it and the segment is sampled linearly (trajectory.cpp:282-291).
    The output always has all three fields (zeros where the case leaves them).
    """
    duration = t_b - t_a
    elapsed = t - t_a
    dim = len(a.positions)
    has_velocity = a.velocities is not None and b.velocities is not None
    has_acceleration = a.accelerations is not None and b.accelerations is not None
    if elapsed < 0.0:
        elapsed, has_velocity, has_acceleration = 0.0, False, False
    if elapsed > duration:
        elapsed, has_velocity, has_acceleration = duration, False, False
    positions, velocities, accelerations = np.zeros(dim), np.zeros(dim), np.zeros(dim)
    p0, p1 = np.asarray(a.positions, float), np.asarray(b.positions, float)
    if not has_velocity and not has_acceleration:
        slope = (p1 - p0) / duration if duration != 0.0 else np.zeros(dim)
        positions = p0 + elapsed * slope
        velocities = slope
    elif has_velocity and not has_acceleration:
        v0, v1 = a.velocities, b.velocities
        c2 = c3 = np.zeros(dim)
        if duration != 0.0:
            c2 = (3.0 * (p1 - p0) - (2.0 * v0 + v1) * duration) / duration ** 2
            c3 = (2.0 * (p0 - p1) + (v0 + v1) * duration) / duration ** 3
        positions = p0 + v0 * elapsed + c2 * elapsed ** 2 + c3 * elapsed ** 3
        velocities = v0 + 2.0 * c2 * elapsed + 3.0 * c3 * elapsed ** 2
        accelerations = 2.0 * c2 + 6.0 * c3 * elapsed
    elif has_velocity and has_acceleration:
        v0, v1, a0, a1 = a.velocities, b.velocities, a.accelerations, b.accelerations
        c3 = c4 = c5 = np.zeros(dim)
        if duration != 0.0:
            T = duration
            dp = p1 - p0
            c3 = (20.0 * dp - (12.0 * v0 + 8.0 * v1) * T - (3.0 * a0 - a1) * T ** 2) / (2 * T ** 3)
            c4 = (-30.0 * dp + (16.0 * v0 + 14.0 * v1) * T + (3.0 * a0 - 2.0 * a1) * T ** 2) \
                / (2 * T ** 4)
            c5 = (12.0 * dp - 6.0 * (v0 + v1) * T - (a0 - a1) * T ** 2) / (2 * T ** 5)
        s = elapsed
        positions = p0 + v0 * s + 0.5 * a0 * s ** 2 + c3 * s ** 3 + c4 * s ** 4 + c5 * s ** 5
        velocities = v0 + a0 * s + 3.0 * c3 * s ** 2 + 4.0 * c4 * s ** 3 + 5.0 * c5 * s ** 4
        accelerations = a0 + 6.0 * c3 * s + 12.0 * c4 * s ** 2 + 20.0 * c5 * s ** 3
    # else: accelerations without velocities, no upstream case: zeros (see module docstring).
    return JtcState(positions, velocities, accelerations)


@dataclass
class _Sample:
    state: JtcState
    start_index: int          # start_segment_itr (index into the points)
    before_last_point: bool   # end_segment_itr != end()


class Trajectory:
    """The running trajectory: trajectory.cpp's Trajectory for one message."""

    def __init__(self, msg: JtcTrajectory):
        """Take a message (trajectory.cpp:101-107: not sampled yet, start = its stamp)."""
        self.msg = msg
        self.start_time_s = msg.stamp_s
        self.sampled_already = False
        self.time_before_s = 0.0
        self.state_before: Optional[JtcState] = None

    def set_point_before(self, t: float, state: JtcState) -> None:
        """
        Set the state the trajectory starts from (trajectory.cpp:50-70).

        Missing velocities/accelerations become zeros when point 0 has them, so the first
        segment has the degree of the rest.
        """
        first = self.msg.points[0]
        velocities, accelerations = _copy(state.velocities), _copy(state.accelerations)
        if velocities is None and first.velocities is not None:
            velocities = np.zeros(len(first.velocities))
        if accelerations is None and first.accelerations is not None:
            accelerations = np.zeros(len(first.accelerations))
        self.time_before_s = t
        self.state_before = JtcState(np.array(state.positions, dtype=float), velocities,
                                     accelerations)

    def sample(self, t: float) -> Optional[_Sample]:
        """
        Sample at time ``t`` (trajectory.cpp:109-254); None where upstream returns false.

        The first call fixes a zero stamp to ``t`` (126-134). Before ``time_before_s``
        nothing (137-140); before point 0 the segment from the point before (148-169);
        between points their segment (172-206); after the last point that point (208-253).
        """
        points = self.msg.points
        if not self.sampled_already:
            if self.start_time_s == 0.0:
                self.start_time_s = t
            self.sampled_already = True
        if t < self.time_before_s:
            return None
        first_time = self.start_time_s + points[0].time_from_start_s
        if t < first_time:
            state = interpolate_between_points(self.time_before_s, self.state_before,
                                               first_time, _as_state(points[0]), t)
            return _Sample(state, 0, True)
        for index in range(len(points) - 1):
            t0 = self.start_time_s + points[index].time_from_start_s
            t1 = self.start_time_s + points[index + 1].time_from_start_s
            if t0 <= t < t1:
                state = interpolate_between_points(t0, _as_state(points[index]), t1,
                                                   _as_state(points[index + 1]), t)
                return _Sample(state, index, True)
        last = points[-1]
        dim = len(last.positions)
        state = JtcState(np.array(last.positions, dtype=float),
                         _copy(last.velocities) if last.velocities is not None
                         else np.zeros(dim),
                         _copy(last.accelerations) if last.accelerations is not None
                         else np.zeros(dim))
        return _Sample(state, len(points) - 1, False)


def _as_state(point: JtcPoint) -> JtcState:
    return JtcState(point.positions, point.velocities, point.accelerations)


class JointTrajectoryControllerDouble:
    """
    Jazzy's JTC behind its ``~/joint_trajectory`` topic, driven with explicit times.

    ``receive(msg, now_s)`` is topic_callback (validation, then a pending replacement);
    ``update(t, measured)`` is one controller update, returning the command it wrote (or
    None when it wrote nothing: the command interfaces keep their last value).
    """

    def __init__(self, settings: JtcSettings, initial_positions: Sequence[float]):
        """Activate the controller at rest at ``initial_positions`` (jtc.cpp:1201-1229)."""
        self.settings = settings
        self.dof = len(settings.joints)
        positions = np.array(initial_positions, dtype=float)
        if positions.shape != (self.dof,):
            raise ValueError(f'initial_positions: need {self.dof} values, got {positions.shape}')
        zeros = np.zeros(self.dof)
        self.counters = JtcCounters()
        self.state_current = JtcState(positions.copy(), zeros.copy()
                                      if settings.velocity_state_interface else None)
        self.last_commanded_state = JtcState(positions.copy(), _copy(
            self.state_current.velocities))
        self.last_commanded_time_s = 0.0
        self.command: Optional[JtcCommand] = None
        self.trajectory: Optional[Trajectory] = None
        self.is_holding = True
        self.traj_time_s = 0.0
        self._last_update_s: Optional[float] = None
        # on_activate holds the current position (jtc.cpp:1228-1229).
        self._pending: Optional[JtcTrajectory] = self._hold_message(positions)
        self._pending_is_new = True

    # ---- topic side -----------------------------------------------------------------------

    def validate(self, msg: JtcTrajectory, now_s: float) -> str:
        """Return why validate_trajectory_msg rejects ``msg`` (jtc.cpp:1671-1816), or ''."""
        s = self.settings
        names = list(msg.joint_names)
        if not s.allow_partial_joints_goal and len(names) != self.dof:
            return "Joints on incoming trajectory don't match the controller joints."
        if not names:
            return 'Empty joint names on incoming trajectory.'
        if not msg.points:
            return 'Empty trajectory received.'
        for name in names:
            if name not in s.joints:
                return f"Incoming joint {name} doesn't match the controller's joints."
        last = msg.points[-1]
        if not s.allow_nonzero_velocity_at_trajectory_end and last.velocities is not None:
            for name, velocity in zip(names, last.velocities):
                if abs(velocity) > FLOAT_EPSILON:
                    return (f'Velocity of last trajectory point of joint {name} is not zero: '
                            f'{velocity:.15f}')
        if msg.stamp_s != 0.0:
            end_s = msg.stamp_s + last.time_from_start_s
            if end_s < now_s:
                return (f'Received trajectory with non-zero start time ({msg.stamp_s:f}) that '
                        f'ends in the past ({end_s:f})')
        previous = 0.0
        for index, point in enumerate(msg.points):
            if index > 0 and point.time_from_start_s <= previous:
                return (f'Time between points {index - 1} and {index} is not strictly '
                        f'increasing, it is {previous:f} and {point.time_from_start_s:f} '
                        'respectively')
            previous = point.time_from_start_s
            for label, values, allow_empty in (('positions', point.positions, False),
                                               ('velocities', point.velocities, True),
                                               ('accelerations', point.accelerations, True)):
                size = 0 if values is None else len(values)
                if not (allow_empty and size == 0) and size != len(names):
                    return (f'Mismatch between joint_names size ({len(names)}) and {label} '
                            f'({size}) at point #{index}.')
            if point.effort is not None and len(point.effort):
                return ('Trajectories with effort fields are only supported for controllers '
                        "using the 'effort' command interface.")
        return ''

    def receive(self, msg: JtcTrajectory, now_s: float) -> bool:
        """
        Take a message from the topic (topic_callback, jtc.cpp:1385-1399).

        A valid one becomes the pending trajectory (it replaces any pending one) and ends a
        hold; the running trajectory changes at the next update. Returns whether accepted.
        """
        reason = self.validate(msg, now_s)
        if reason:
            self.counters.rejected += 1
            self.counters.last_rejection = reason
            if len(self.counters.rejections) < 100:
                self.counters.rejections.append(reason)
            return False
        self.counters.accepted += 1
        if self._pending_is_new:
            self.counters.replaced_unseen += 1
        self._pending, self._pending_is_new = msg, True
        self.is_holding = False
        return True

    # ---- controller side ------------------------------------------------------------------

    def _hold_message(self, positions: np.ndarray) -> JtcTrajectory:
        # jtc.cpp:1839-1849 with the message of 2063-2087: stamp 0, one point at 0 s, the
        # position; a position-only command interface leaves velocities empty.
        point = JtcPoint(0.0, np.array(positions, dtype=float))
        return JtcTrajectory(tuple(self.settings.joints), 0.0, (point,))

    def _to_local_order(self, msg: JtcTrajectory) -> JtcTrajectory:
        """Fill a partial goal and sort into the controller's joint order (jtc.cpp:1522-1650)."""
        names = list(msg.joint_names)
        if names == list(self.settings.joints):
            return msg
        hold = (self.command.positions if self.command is not None
                else self.last_commanded_state.positions)
        columns = [names.index(joint) if joint in names else -1
                   for joint in self.settings.joints]

        def remap(values, fill):
            if values is None:
                return None
            values = np.asarray(values, dtype=float)
            return np.array([values[c] if c >= 0 else fill[i] for i, c in enumerate(columns)])

        zeros = np.zeros(self.dof)
        points = tuple(replace(p, positions=remap(p.positions, hold),
                               velocities=remap(p.velocities, zeros),
                               accelerations=remap(p.accelerations, zeros))
                       for p in msg.points)
        return JtcTrajectory(tuple(self.settings.joints), msg.stamp_s, points)

    def update(self, t: float, measured_positions: Sequence[float],
               measured_velocities: Optional[Sequence[float]] = None) -> Optional[JtcCommand]:
        """
        Run one controller update at time ``t`` with the measured state (jtc.cpp:239-582).

        1. A pending message replaces the trajectory (274-284).
        2. At the trajectory's first sample the point before it is set (297-315) and the
           trajectory time restarts at ``t``; later it advances by the period (316-319).
        3. The command is the sample one update period ahead (326-329); it is written, and
           kept as the last command with time ``t`` (429-453).
        4. With cmd_timeout, a trajectory whose last point is older than the timeout is
           replaced by a hold of the measured position at the next update (352-369).
        """
        s = self.settings
        period = s.update_period_s if self._last_update_s is None else t - self._last_update_s
        self._last_update_s = t
        if self._pending_is_new:
            self.trajectory = Trajectory(self._to_local_order(self._pending))
            self._pending_is_new = False
        velocities = None
        if s.velocity_state_interface:
            velocities = (np.zeros(self.dof) if measured_velocities is None
                          else np.array(measured_velocities, dtype=float))
        self.state_current = JtcState(np.array(measured_positions, dtype=float), velocities)
        trajectory = self.trajectory
        if trajectory is None:
            return None
        if not trajectory.sampled_already:
            if s.interpolate_from_desired_state:
                if abs(self.last_commanded_time_s) < FLOAT_EPSILON:
                    self.last_commanded_time_s = t
                trajectory.set_point_before(self.last_commanded_time_s,
                                            self.last_commanded_state)
            else:
                trajectory.set_point_before(t, self.state_current)
            self.traj_time_s = t
        else:
            self.traj_time_s += period
        trajectory.sample(self.traj_time_s)   # state_desired (tolerances only)
        ahead = trajectory.sample(self.traj_time_s + s.update_period_s)
        if ahead is None:
            return None
        segment_time = (trajectory.start_time_s
                        + trajectory.msg.points[ahead.start_index].time_from_start_s)
        since_segment_s = self.traj_time_s - segment_time
        timeout = s.effective_cmd_timeout_s
        if (not ahead.before_last_point and not self.is_holding and timeout > 0.0
                and since_segment_s > timeout):
            self.counters.timeouts += 1
            self._pending = self._hold_message(self.state_current.positions)
            self._pending_is_new = True
            self.is_holding = True
        state = ahead.state
        self.command = JtcCommand(t, state.positions.copy(), state.velocities.copy(),
                                  state.accelerations.copy())
        self.last_commanded_state = JtcState(state.positions.copy(), state.velocities.copy(),
                                             state.accelerations.copy())
        self.last_commanded_time_s = t
        return self.command
