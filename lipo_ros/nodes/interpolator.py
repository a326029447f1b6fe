"""
Interpolator node: samples the quintic spline of the current plan at 400 Hz.

Every tick samples the spline at the current clock time (a late tick is still on the
trajectory) and publishes it to each output group (parameters.output_groups_from_values),
every group of a tick from the same spline time:

- ``jtc_point``: one JointTrajectory point with positions, velocities and accelerations,
  ``point_time_from_start_s`` ahead (stamp 0);
- ``jtc_window``: ``window_duration_s`` of the spline, one point every
  ``window_point_spacing_s``, with positions, velocities and accelerations, so a late tick
  finds the controller still moving along the previous window;
- ``float64_array``: positions only, for forward_position_controller and gripper controllers.

A new plan is switched in right after everything already sampled, C2-continuously
(core PlanFollower); its spline is built on the executor thread and handed to the loop under a
lock. "Sampled" is the tick's time + the point lead also for windows: a window's points past
the next tick are provisional, JTC replaces the window with the next message before it gets
there (unless that tick is late: then it runs on the window it has, which is the point).
Committing whole windows would delay every plan switch by the window length.

Window time base (``window_time_base``), chosen by test/test_jtc_stalls.py with the JTC
double (lipo_ros/sim): 'absolute' puts the points on the absolute grid k * spacing (point 0
at the last grid time <= the tick, which is the stamp), so JTC executes every point at its
own time whatever the transport delay and whichever of its updates first samples the
message, and a replacement changes nothing JTC has not executed yet except past a plan
switch. With 'zero' (points at the tick + k * spacing, stamp 0) JTC starts the window at its
first sample after arrival, so each window is shifted by that delay (transport + up to one
controller period) and every replacement moves the reference by velocity x the change of
that delay.

Window cost (benchmarks/bench_runtime.py, tick alone, 7 joints, 11 points, side by side on
the loaded 2-core machine): sampling the whole window every tick cost 106-145 us per tick
against 16-26 us for a single point (5-7x), with one follower.sample_many as with 11
follower.sample calls (the spline's evaluate_many, vectorised, has a dozen numpy calls of
fixed cost; its few-times path made it 0.46x at 12 times, still 5x a point tick). On the
absolute grid a point's state does not depend on the tick, so the 'absolute' window keeps
its points and samples one new one every 4th tick (and the whole grid after a plan
switch): 27 us per tick mean, 18 us p50 (1.36x / 1.1x the single point). 'zero' cannot be
cached (its points move with the tick) and keeps the 5x cost.

Timing: with wall time the loop runs in its own thread on absolute deadlines (a drift-free
schedule, not a chain of relative sleeps), with a short GIL switch interval so the executor
thread cannot hold it for Python's default 5 ms. With use_sim_time the same thread runs the
ticks of the sim-time grid (k * period), woken by every change of the ROS time (a clock jump
callback, i.e. the /clock callback on the executor thread, hands the time over under a lock:
SimTimeHandoff): a tick at the first /clock at or after its grid time, sampled at that time,
one per /clock when /clock is slower (60 Hz: 60 ticks per sim second, the command rate
follows /clock), and grid times that one step of /clock passed over while /clock was faster
than the ticks (the executor thread busy with a chunk's QP, 2-5 ms, the /clock subscription
keeping one message) each at its own time, at most MAX_CATCH_UP_TICKS. bench_runtime
inputs1k (/clock and joint states at 1 kHz, 3 runs each side by side, shared machine): 399.8-
400.0 ticks per sim second against 394.8-396.5 as an executor timer (SimTimeTimer: a tick
waited for any callback that ran, and a due time passed over was lost). What it cannot
change: /clock itself is taken on the executor thread, so during a QP no time is handed over
and the steady-clock period across it stays the QP's length (steady p99 5.0-9.8 ms against
4.0-4.5 on that loaded machine, 3.69 in a quieter run; README Benchmarks); the loop is woken
only when a tick is due (SimTimeHandoff). ``realtime_thread: false`` keeps the ticks an
executor timer under either
clock (SimTimeTimer under sim time: one thread for everything; tests that step /clock and
call nothing else use it). Under wall time the spline is
evaluated on a steady time base too (core/timebase.py): the monotonic clock plus an offset
that follows ROS time at most 1 % faster or slower, so a system clock that is slewed or
stepped (chrony, NTP at boot) never steps the spline time or runs it backwards; a step beyond
clock_jump_forward_s (or back beyond 50 ms) is a clock jump (hold, then the re-anchored
plan). ROS time stamps the windows (grid time + the offset's current difference). Before,
the spline ran at ROS time: a step of +0.3 s (below the jump threshold) moved the command 0.3 s
along the trajectory in one tick, one of -30 ms ran it backwards (test_interpolator_timebase).

Shutdown: run alone (split deployment), SIGINT / SIGTERM switch in a stop tail to rest
(begin_smooth_stop; within the velocity / acceleration limits or the default stop
deceleration) before the process exits; in the one-process chain the smoother's stop does it.
"""

from collections import deque
import math
import os
import signal
import sys
import threading
import time
import traceback
from typing import Deque, Optional, Union

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lipo_ros.conversions import (CommandEncoder, plan_from_joint_trajectory,
                                  seconds_to_duration, WindowEncoder)
from lipo_ros.core.chunk import ChunkError
from lipo_ros.core.follower import PlanFollower
from lipo_ros.core.guard import DEFAULT_ACCELERATION_RAD_S2
from lipo_ros.core.plan import stop_limits_for, stop_tail
from lipo_ros.core.timebase import SteadyTimeBase
from lipo_ros.nodes.common import (CLOCK_STEP_BACKWARD_S, COMMAND_QOS, declare_specs,
                                   DIAGNOSTICS_QOS, first_grid_time_ns,
                                   LipoParameters, parameter_values, PLAN_QOS,
                                   prioritise_calling_thread, publish_diagnostics,
                                   SimTimeTimer, spin_node_main, STOP_MARGIN_S,
                                   watch_clock_jumps, watch_every_time_change)
from lipo_ros.parameters import (check_window, INTERPOLATOR_PARAMETERS, output_group_specs,
                                 output_groups_from_values, OUTPUT_MODES, OutputGroup)
from lipo_ros.realtime import sleep_until_next_tick
import numpy as np
from rclpy.node import Node
from rclpy.time import Time
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

NODE_NAME = 'lipo_interpolator'
# The GIL is handed over at least this often, so a busy executor thread delays a tick by at
# most about this much (Python's default is 5 ms, two 400 Hz periods). Measured here (idle /
# chunk stream, 15 s each): 0.2 ms gave period p99 2.77 / 2.82 ms, 0.05 ms gave 2.63 / 2.61 ms.
GIL_SWITCH_INTERVAL_S = 0.00005
GAP_WARN_S = 0.005
# SCHED_FIFO priority of the executor thread when the interpolator has a process of its own
# (below the loop's realtime_priority). That thread holds the GIL while it takes and decodes a
# plan; as an ordinary thread it was preempted there by other processes, and the 400 Hz loop
# waited for the GIL: measured here with 30 plans/s, GIL waits up to 2.9 ms (1.1 ms with it).
EXECUTOR_PRIORITY = 10
# A plan switches in after the last sampled time: at least this much after it (1e-9 s is below
# a float's resolution at epoch times, 2.4e-7 s: a switch put on the sampled time itself was
# refused and, in an earlier knot-based design, the plan dropped; 1 us is far below a tick).
SWITCH_AFTER_LAST_SAMPLE_S = 1e-6
MAX_SWITCH_ATTEMPTS = 4
MIN_SWITCH_MARGIN_S = 0.0005
# clock_jump_forward_s's default (a smoother parameter), for an interpolator run alone.
CLOCK_JUMP_FORWARD_S = 0.5
# Sim time, loop thread: grid ticks that fell due between two /clock values the thread saw
# are run (each at its own grid time) only if /clock came faster than the tick rate within
# the last CLOCK_STEPS_KEPT steps (so they were missed for the executor's delay, not for a
# slow clock), and at most this many: a chunk's QP holds the executor thread 2-5 ms, during
# which no /clock is taken (its subscription keeps one message).
MAX_CATCH_UP_TICKS = 4
CLOCK_STEPS_KEPT = 8


class SimTimeHandoff:
    """
    The newest sim time, from the /clock callback (executor thread) to the 400 Hz loop thread.

    ``offer`` (executor thread: a clock jump callback on every change of the node's ROS time)
    stores it under the condition's lock and wakes the loop if a tick may be due; ``take``
    (loop thread) waits for a time it has not handled yet; ``handled`` records that the loop
    ran its ticks for it and when the next is due, so a test can wait for that
    (``caught_up``). No value crosses the threads outside the lock.

    An offer before the next due time, the loop idle, wakes nothing (it is handled at once):
    every wake takes the interpreter lock from the executor thread, and waking the loop at
    each 1 kHz /clock instead of at the 400 Hz due times made that thread take /clock late
    more often (/clock intervals over 3 ms: 346-376 against 85-98 with the executor timer,
    bench_runtime inputs1k, 20 s). ``take`` also says whether /clock came faster than the
    ticks over the last CLOCK_STEPS_KEPT steps (the loop's catch-up condition).
    """

    def __init__(self, period_ns: int):
        self._condition = threading.Condition()
        self._period_ns = period_ns
        self._offered_ns: Optional[int] = None
        self._last_ns: Optional[int] = None
        self._steps: Deque[int] = deque(maxlen=CLOCK_STEPS_KEPT)
        self._offers = 0          # counts offers: a time offered again (a jump back) is new
        self._handled = 0
        self._due_ns: Optional[int] = None
        self._stopped = False

    @property
    def offers(self) -> int:
        """Return how many times were offered so far."""
        with self._condition:
            return self._offers

    def offer(self, now_ns: int) -> None:
        """Store the newest sim time and wake the loop thread if a tick may be due."""
        with self._condition:
            last, self._last_ns = self._last_ns, now_ns
            if last is not None and now_ns > last:
                self._steps.append(now_ns - last)
            elif last is not None:
                self._steps.clear()
            self._offered_ns = now_ns
            self._offers += 1
            if (self._handled == self._offers - 1 and self._due_ns is not None
                    and last is not None and last <= now_ns < self._due_ns):
                self._handled = self._offers     # the loop is idle and nothing is due
            self._condition.notify_all()

    def take(self, timeout_s: float) -> Optional[tuple]:
        """Return (offer count, sim time ns, /clock faster than the ticks), or None."""
        with self._condition:
            if not self._condition.wait_for(
                    lambda: self._stopped or self._offers != self._handled, timeout_s):
                return None
            if self._stopped:
                return None
            fast = bool(self._steps) and min(self._steps) < self._period_ns
            return self._offers, self._offered_ns, fast

    def handled(self, offers: int, due_ns: Optional[int]) -> None:
        """Record that the loop ran every tick due up to offer ``offers``; next due at due_ns."""
        with self._condition:
            self._handled = max(self._handled, offers)
            self._due_ns = due_ns
            self._condition.notify_all()

    def caught_up(self, timeout_s: float = 0.0) -> bool:
        """Return whether the loop handled the newest offer (waiting up to ``timeout_s``)."""
        with self._condition:
            return self._condition.wait_for(
                lambda: self._stopped or self._offers == self._handled, timeout_s)

    def stop(self) -> None:
        """Make ``take`` return None from now on."""
        with self._condition:
            self._stopped = True
            self._condition.notify_all()


class TickStatistics:
    """Periods and CPU time of recent ticks (for diagnostics and benchmarks)."""

    def __init__(self, window: int = 4000):
        self.periods: Deque[float] = deque(maxlen=window)
        self.cpu: Deque[float] = deque(maxlen=window)
        self.ticks = 0
        self.gaps = 0
        self._last: Optional[float] = None

    def record(self, wall_s: float, cpu_s: float) -> None:
        """Record one tick that started at wall_s (monotonic) and used cpu_s."""
        if self._last is not None:
            period = wall_s - self._last
            self.periods.append(period)
            if period > GAP_WARN_S:
                self.gaps += 1
        self._last = wall_s
        self.cpu.append(cpu_s)
        self.ticks += 1

    def summary(self) -> dict:
        """Return rate, period percentiles, gaps and CPU per tick."""
        periods = np.array(self.periods)
        cpu = np.array(self.cpu)
        if periods.size == 0:
            return {'ticks': self.ticks}
        return {
            'ticks': self.ticks,
            'rate_hz': float(1.0 / np.mean(periods)),
            'period_p50_ms': float(np.percentile(periods, 50) * 1e3),
            'period_p99_ms': float(np.percentile(periods, 99) * 1e3),
            'period_max_ms': float(np.max(periods) * 1e3),
            'gaps_over_5ms': self.gaps,
            'cpu_per_tick_mean_us': float(np.mean(cpu) * 1e6),
            'cpu_per_tick_p99_us': float(np.percentile(cpu, 99) * 1e6),
        }


class GroupOutput:
    """One output group's publisher and message encoder, and its columns of joint_names."""

    def __init__(self, node: Node, group: OutputGroup, joint_names, point_lead_s: float,
                 window_points: int, window_spacing_s: float):
        self.group = group
        self.columns = np.array([list(joint_names).index(j) for j in group.joints], dtype=int)
        self._all_joints = np.array_equal(self.columns, np.arange(len(joint_names)))
        self.messages = 0
        if group.mode == 'float64_array':
            self.publisher = node.create_publisher(Float64MultiArray, group.topic, COMMAND_QOS)
            self._array_msg = Float64MultiArray()
        else:
            self.publisher = node.create_publisher(JointTrajectory, group.topic, COMMAND_QOS)
        if group.mode == 'jtc_point':
            self.encoder = CommandEncoder(group.joints, seconds_to_duration(point_lead_s))
        elif group.mode == 'jtc_window':
            self.encoder = WindowEncoder(group.joints, window_points, window_spacing_s)

    def publish_point(self, q, qd, qdd) -> None:
        """Publish the tick's sample (jtc_point and float64_array groups)."""
        c = self.columns
        if self.group.mode == 'float64_array':
            self._array_msg.data = q[c].tolist()
            self.publisher.publish(self._array_msg)
        else:
            self.publisher.publish(self.encoder.encode(q[c], qd[c], qdd[c]))
        self.messages += 1

    def publish_window(self, stamp_s: float, window) -> None:
        """
        Publish the tick's window: (q, qd, qdd) (points, joints) arrays of every joint.

        ``window`` None: the same message as the previous tick's (the grid did not advance).
        """
        if window is not None:
            q, qd, qdd = window
            if not self._all_joints:
                c = self.columns
                q, qd, qdd = q[:, c], qd[:, c], qdd[:, c]
            self._window_bytes = self.encoder.encode(stamp_s, q, qd, qdd)
        self.publisher.publish(self._window_bytes)
        self.messages += 1


class Interpolator(Node):
    """Streams the smoothed plan to the arm controller at the command rate."""

    def __init__(self, subscribe_plans: bool = True, **kwargs):
        """
        Create the node; ``subscribe_plans=False`` when plans come in-process (submit_plan).

        kwargs go to rclpy's Node (context=, parameter_overrides=, node_name=).
        """
        super().__init__(kwargs.pop('node_name', NODE_NAME), **kwargs)
        self.parameters = LipoParameters(self, INTERPOLATOR_PARAMETERS,
                                         on_config=self._on_config,
                                         extra_check=self._check_output_mode)
        value = self.parameters.value
        config = self.parameters.config
        self.joint_names = config.joint_names
        self.rate_hz = value('rate_hz')
        self.follower = self._make_follower(config)
        self.statistics = TickStatistics()
        self.plans_received = 0
        self.plans_rejected = 0
        self.plan_internal_errors = 0
        self.last_command = None
        self._guard_activations_logged = 0
        # The follower is shared by the executor thread (plan switches) and the 400 Hz loop
        # (samples): every access goes through this lock, held for microseconds.
        self._follower_lock = threading.Lock()
        self._last_sample_s = -math.inf    # latest spline time sampled (under the lock)
        self.switch_times: Deque[tuple] = deque(maxlen=1000)   # (plan received, switch) s
        self._last_build_s = 0.0
        self.late_switch_builds = 0
        self._point_lead_s = value('point_time_from_start_s')
        self.output_groups = self._declare_output_groups()
        spacing = value('window_point_spacing_s')
        # Points at 0, spacing, ..., window_duration_s (rounded to whole spacings).
        window_points = int(round(value('window_duration_s') / spacing)) + 1
        self._window_spacing_s = spacing
        self._window_offsets_s = spacing * np.arange(window_points)
        # 'absolute': the window's points on the grid k * spacing, cached from tick to tick
        # (_sample_grid_window): their (points, 3, joints) states, the grid index of the first
        # and the follower.num_switches they were sampled under.
        self._grid_states = np.zeros((window_points, 3, len(self.joint_names)))
        self._grid_first = None
        self._grid_switches = -1
        self._window_stamped = value('window_time_base') == 'absolute'
        self._window_points = window_points
        self.outputs = [GroupOutput(self, group, self.joint_names, self._point_lead_s,
                                    window_points, spacing) for group in self.output_groups]
        self._point_outputs = [o for o in self.outputs if o.group.mode != 'jtc_window']
        self._window_outputs = [o for o in self.outputs if o.group.mode == 'jtc_window']
        # Test hook (stall injection): ticks before this time are late, they publish nothing.
        self.delay_ticks_until_s = -np.inf
        # Shutdown stop (begin_smooth_stop): run alone (plans from the topic), the interpolator
        # brings the arm to rest itself; in the one-process chain the smoother does.
        self._stops_alone = subscribe_plans
        self._stop_rest_s: Optional[float] = None   # spline time at rest, once stopping
        self.plans_ignored_stopping = 0
        if subscribe_plans:
            # raw: the callback decodes the bytes with numpy (far less GIL time than rclpy's
            # conversion to one Python object per point, taken from the 400 Hz loop).
            self.create_subscription(JointTrajectory, value('plan_topic'), self._on_plan,
                                     PLAN_QOS, raw=True)
        self._diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics',
                                                  DIAGNOSTICS_QOS)
        self.create_timer(1.0, self._publish_diagnostics)
        self.clock_jumps = 0
        # A clock jump (sim reset, bag loop, a clock step) makes the spline's times
        # meaningless: sampled at the new time it jumps (a step of +1.5 s moved the command
        # 1.164 rad in one tick). Hold the current output instead until the smoother's
        # plan re-anchored at the new time arrives. Same forward threshold as the smoother.
        forward_s = (value('clock_jump_forward_s') if self.has_parameter('clock_jump_forward_s')
                     else CLOCK_JUMP_FORWARD_S)
        # Under wall time no callback comes for a system clock step: the steady time base
        # below sees it (its own step detection replaces the ClockStepDetector here).
        self._jump_handler, _ = watch_clock_jumps(self, forward_s, self._on_clock_jump)
        self._clock_jump_forward_s = forward_s
        use_sim_time = self.get_parameter('use_sim_time').value
        # The spline's time under wall time: the steady clock plus a slewed offset to ROS time
        # (core/timebase.py); under sim time the ROS clock (/clock). ``steady_clock`` is the
        # steady clock read (time.monotonic; tests inject their own).
        self.steady_clock = time.monotonic
        self.time_base = (None if use_sim_time
                          else SteadyTimeBase(forward_s, CLOCK_STEP_BACKWARD_S))

        self._stop = threading.Event()
        self._thread = None
        self._sim_timer: Optional[SimTimeTimer] = None
        self.sim_handoff: Optional[SimTimeHandoff] = None
        # A clock jump's held command is anchored at the first tick after it (_on_clock_jump):
        # (follower generation, switches, loop offers) at the jump. ``_tick_offer``: the
        # handoff offer the sim-time loop thread is ticking for (only that thread uses it).
        self._jump_reanchor: Optional[tuple] = None
        self._tick_offer = math.inf
        self.catch_up_ticks = 0
        # On a simulated clock the tick period is a matter of sim time; the wall time between
        # ticks only measures how fast the simulation runs.
        self._periods_on_ros_clock = bool(use_sim_time)
        if value('realtime_thread'):
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
            target = self._run_loop
            if use_sim_time:
                # Ticks on the sim-time grid, run by this thread, woken by every change of the
                # ROS time (the /clock callback on the executor thread). As an executor timer
                # a tick waited for whatever callback ran (a chunk's QP, 2-5 ms). Added after
                # watch_clock_jumps' handler: rcl calls a clock's jump callbacks in the order
                # they were added, so a jump's reset comes before the ticks at the new time.
                self.sim_handoff = SimTimeHandoff(int(round(1e9 / self.rate_hz)))
                self._sim_wake = watch_every_time_change(self, self._on_sim_time)
                target = self._run_sim_loop
            self._thread = threading.Thread(target=target, name='lipo_interpolator',
                                            daemon=True)
            self._thread.start()
        elif use_sim_time:
            # realtime_thread false: the ticks are an executor timer (one thread for
            # everything, deterministic under a test's stepped /clock). Not a plain
            # create_timer: under sim time the EventsExecutor called it twice at one sim time
            # and then skipped a period (common.SimTimeTimer). A lambda, so a test's
            # replacement of _tick takes effect.
            self._sim_timer = SimTimeTimer(self, 1.0 / self.rate_hz,
                                           lambda now: self._tick(now))
        else:
            self.create_timer(1.0 / self.rate_hz, lambda: self._tick(self.get_clock().now()))

    def add_comparison_output(self, group: OutputGroup) -> GroupOutput:
        """
        Publish also to ``group``, beyond the partition of the output groups.

        For side-by-side comparisons of output modes on the same ticks (the demo feeds a
        second controller double this way); a robot's joints belong in output_groups.
        """
        output = GroupOutput(self, group, self.joint_names, self._point_lead_s,
                             self._window_points, self._window_spacing_s)
        self.outputs.append(output)
        with self._follower_lock:
            self._grid_first = None      # the next tick encodes the whole window for it too
            # Appended, not rebuilt: the loop thread may be iterating over these lists.
            (self._window_outputs if group.mode == 'jtc_window'
             else self._point_outputs).append(output)
        return output

    def _check_output_mode(self, values) -> str:
        if values.get('output_mode', OUTPUT_MODES[0]) not in OUTPUT_MODES:
            return f'output_mode: must be one of {OUTPUT_MODES}, got {values["output_mode"]!r}'
        return check_window(values)

    def _declare_output_groups(self):
        """Declare <group>.joints/topic/mode and return the groups (ValueError if no partition)."""
        specs = [spec for name in self.parameters.value('output_groups')
                 for spec in output_group_specs(name)]
        declare_specs(self, specs)
        values = parameter_values(self, list(INTERPOLATOR_PARAMETERS) + specs)
        try:
            return output_groups_from_values(values, self.joint_names)
        except ValueError as error:
            self.get_logger().fatal(f'output groups: {error}')
            raise

    def _make_follower(self, config) -> PlanFollower:
        lower, upper = config.position_limits()
        velocity, acceleration, default = self._rate_limits(config)
        return PlanFollower(config.num_joints, lower_limits=lower, upper_limits=upper,
                            guard_period_s=1.0 / self.rate_hz, velocity_limits=velocity,
                            acceleration_limits=acceleration, default_acceleration=default)

    @staticmethod
    def _rate_limits(config):
        """Return the rate guard's (velocity, acceleration, default acceleration) limits."""
        velocity = (None if config.velocity_limit_rad_s is None
                    else config.array('velocity_limit_rad_s'))
        acceleration = (None if config.acceleration_limit_rad_s2 is None
                        else config.array('acceleration_limit_rad_s2'))
        return velocity, acceleration, DEFAULT_ACCELERATION_RAD_S2

    def _on_config(self, config) -> None:
        # Limits may change at runtime; the follower keeps its spline, only the guards change
        # (from the next unsampled time on, continuously: the rate guard takes the step).
        with self._follower_lock:
            overruns = self.follower.num_limit_overruns
            self.follower.set_limits(*config.position_limits())
            self.follower.set_rate_limits(*self._rate_limits(config))
            self._grid_first = None     # the window's points ahead are decided again
            overran = self.follower.num_limit_overruns > overruns
        if overran:
            self.get_logger().warning(
                'new limits put a joint outside them or within its stopping distance: it '
                'brakes at the acceleration limit, past the new limit by at most that '
                'distance, and comes back inside within the rate limits (limit_overruns)')

    def _on_plan(self, msg: Union[JointTrajectory, bytes]) -> None:
        if self._stop_rest_s is not None:
            # Shutting down: the own stop tail is in force (a smoother stopping too sends a
            # hold plan of its own; both would be stops, the one in force stays).
            self.plans_ignored_stopping += 1
            return
        try:
            plan = plan_from_joint_trajectory(msg, self.joint_names)
        except ChunkError as error:
            self.plans_rejected += 1
            self.get_logger().error(f'plan rejected: {error}', throttle_duration_sec=2.0)
            return
        except Exception:  # one message must never end the node (and its 400 Hz stream)
            self.plans_rejected += 1
            self.plan_internal_errors += 1
            if self.plan_internal_errors == 1:
                self.get_logger().error('plan rejected (internal_error); streaming on; please '
                                        f'report this traceback:\n{traceback.format_exc()}')
            else:
                self.get_logger().error('plan rejected (internal_error, '
                                        f'{self.plan_internal_errors} so far): '
                                        f'{traceback.format_exc(limit=0).strip()}',
                                        throttle_duration_sec=2.0)
            return
        self.submit_plan(*plan)

    def submit_plan(self, start_s: float, dt: float, positions: np.ndarray,
                    now_s: Optional[float] = None) -> None:
        """
        Take a plan (from /lipo/plan, or in-process in the one-process chain).

        Runs on the executor thread: the new spline is built here, off the 400 Hz loop, and
        handed over under ``_follower_lock`` (the loop samples under the same lock). The switch
        happens just after the latest time the loop will have sampled (clock + point lead +
        a margin for the build), so the trajectory already sent never changes
        (core/follower.py). If the loop sampled past it while the spline was being built, it
        is built again further ahead (counted in late_switch_builds). ``now_s`` (default: the
        node's clock) is for tests that drive the node in explicit time.
        """
        self.plans_received += 1
        explicit_time = now_s is not None      # tests drive the node in explicit time
        if not explicit_time:
            now_s = self.spline_now_s()
        # The loop goes on sampling while the spline is built: switch a little after what it
        # will have sampled by then (twice the last build's time, at least MIN_SWITCH_MARGIN_S;
        # not a tick: at a low message rate a tick is 10 ms of reaction).
        margin = max(MIN_SWITCH_MARGIN_S, 2.0 * self._last_build_s)
        for attempt in range(MAX_SWITCH_ATTEMPTS):
            build_start = time.perf_counter()
            with self._follower_lock:
                sampled_until = self._last_sample_s
            t_first_unused = max(sampled_until + SWITCH_AFTER_LAST_SAMPLE_S,
                                 now_s + self._point_lead_s) + margin
            if self._window_outputs and self._window_stamped:
                # JTC interpolates between window points: the segment it is in (up to the grid
                # point after what was sampled and the clock's now + lead) stays as it was sent.
                spacing = self._window_spacing_s
                t_first_unused = spacing * (math.floor(t_first_unused / spacing) + 1) + (
                    SWITCH_AFTER_LAST_SAMPLE_S)
            try:
                switch = self.follower.prepare_switch(t_first_unused, start_s, dt, positions,
                                                      sampled_until_s=sampled_until)
            except ValueError as error:     # a plan built in-process skips the decoder's checks
                self.plans_rejected += 1
                self.get_logger().error(f'plan rejected: {error}', throttle_duration_sec=2.0)
                return
            self._last_build_s = time.perf_counter() - build_start
            with self._follower_lock:
                if (self._last_sample_s < switch.time_s
                        and switch.generation == self.follower.generation):
                    self.follower.apply(switch)
                    self.switch_times.append((now_s, switch.time_s))
                    return
            # Sampled past it meanwhile, or the follower was reset (a clock jump) or switched
            # by another caller since: prepare it again on the trajectory now in force.
            self.late_switch_builds += 1
            if not explicit_time:
                now_s = self.spline_now_s()
            margin *= 4.0
        self.plans_rejected += 1
        self.get_logger().error('plan dropped: the 400 Hz loop kept sampling past its switch '
                                'time while the spline was built', throttle_duration_sec=2.0)

    # ------------------------------------------------------------------------- shutdown
    def begin_smooth_stop(self) -> float:
        """
        Bring the arm to rest from the trajectory in force; return the wall time it may take.

        Called once after SIGINT / SIGTERM (common.stop_motion_smoothly) when the interpolator
        runs alone (split deployment): before, its stream ended where it was and JTC held the
        last point, a velocity step. The stop is the smoother's stop tail (core plan.py:
        minimum-jerk to rest within the configured velocity / acceleration limits, or
        DEFAULT_STOP_ACCELERATION_RAD_S2), continued from the spline's (q, qd, qdd) after
        what was sampled and switched in like any plan (C2, core PlanFollower); plans that
        arrive afterwards are ignored (``plans_ignored_stopping``). In the one-process chain
        the smoother stops the arm (0 here: nothing to wait for).
        """
        if not self._stops_alone:
            return 0.0
        with self._follower_lock:
            if not self.follower.has_plan:
                return 0.0
            spline = self.follower.spline
            # The latest spline is in force from its switch time on.
            start_s = max(self._last_sample_s, self.follower.last_switch_time_s)
        now_s = self.spline_now_s()
        if not math.isfinite(start_s):
            start_s = now_s + self._point_lead_s
        config = self.parameters.config
        dt = config.action_period_s
        q, qd, qdd = spline.evaluate(start_s)
        # The motion at start_s as the last three samples of a plan (second-order Taylor).
        offsets = dt * np.array([-2.0, -1.0, 0.0])
        history = q + offsets[:, None] * qd + 0.5 * (offsets ** 2)[:, None] * qdd
        tail = stop_tail(history, config.stop_tail_steps, *config.position_limits(),
                         limits=stop_limits_for(config))
        positions = np.vstack([history, tail])
        switches = self.follower.num_switches
        self._stop_rest_s = start_s + (positions.shape[0] - 3) * dt
        self.submit_plan(start_s - 2.0 * dt, dt, positions)
        if self.follower.num_switches == switches:
            self.get_logger().error('shutting down: the stop could not be switched in; the '
                                    'stream ends on the trajectory in force')
            self._stop_rest_s = -math.inf
            return 0.0
        self.get_logger().info(f'shutting down: stopping smoothly (at rest in '
                               f'{self._stop_rest_s - now_s:.3f} s)')
        return self._stop_rest_s - now_s + STOP_MARGIN_S

    def at_rest(self) -> bool:
        """Return True once the loop sampled one period past the shutdown stop's rest time."""
        if self._stop_rest_s is None:
            return True
        return self._last_sample_s >= self._stop_rest_s + 1.0 / self.rate_hz

    def spline_now_s(self) -> float:
        """
        Return the spline time now: the steady time base under wall time, else ROS time.

        Plans are stamped in ROS time; the time base follows it (module timebase), so plan
        times and the spline time agree up to the offset's slew lag.
        """
        if self.time_base is not None:
            now_s = self.time_base.time_at(self.steady_clock())
            if now_s is not None:
                return now_s
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_clock_jump(self, jump, now_s: Optional[float] = None) -> None:
        """Hold the last command from the new time on; plans stamped before are superseded."""
        if now_s is None:
            now_s = self.get_clock().now().nanoseconds * 1e-9
        with self._follower_lock:
            if self.last_command is None:
                return
            self.clock_jumps += 1
            # The last command was the trajectory at the previous tick + the point lead: on
            # the new time line it sits one period before the next tick's sample (tick +
            # lead). Reset at now instead, the guard placed it (lead - period) too early, and
            # the first command after the jump moved a lead's worth of motion in one period
            # (review: 4.9 mm at 100 Hz with a 15 ms lead; a frozen tick without a lead).
            # Under wall time this runs in the tick (now is its time); under sim time in the
            # jump handler, between ticks: the next tick comes up to a period after now (a
            # jump back: at the next grid time), and anchored at now the first command moved
            # up to a period more than its velocity says (review2 F2: 9.4 mm at 100 Hz with a
            # 15 ms lead). So the hold starts here (plans may switch in before the next tick)
            # and the first tick anchors it again at its own sample time - period, unless a
            # plan switched in meanwhile.
            period_s = 1.0 / self.rate_hz
            first_tick_s = now_s
            if self.sim_handoff is not None:
                # The loop thread's first tick after a jump is at the first grid time at or
                # after the new time (_run_sim_loop): anchored there, a plan that switches in
                # before that tick (so the tick does not anchor again) joins the hold one
                # period before the first sample, not up to two (review3 S3: 4.85 mm and
                # 1.52 a x period in one tick at 400 Hz, 16.9 mm at 100 Hz / 15 ms lead).
                period_ns = int(round(1e9 * period_s))
                now_ns = int(round(now_s * 1e9))
                first_tick_s = first_grid_time_ns(now_ns, period_ns) * 1e-9
            self._hold_last_command(first_tick_s + self._point_lead_s - period_s)
            # Offers up to this one were times before the jump: a tick for one of them that
            # runs now (the loop thread was behind) is no tick after the jump.
            offers = -1 if self.sim_handoff is None else self.sim_handoff.offers
            self._jump_reanchor = (self.follower.generation, self.follower.num_switches,
                                   offers)
        self.get_logger().warning(f'clock jumped to {now_s:.3f} s: holding the last command '
                                  'until the re-anchored plan arrives')

    def _hold_last_command(self, anchor_s: float) -> None:
        """Reset the follower to hold the last command from anchor_s on (under the lock)."""
        q = self.last_command[1]
        self.follower.reset(anchor_s, q)
        # A hold plan, so the stream goes on (a reset follower has no plan to sample).
        self.follower.set_plan(anchor_s, anchor_s, 1.0 / self.rate_hz,
                               np.repeat(q[None, :], 2, 0))
        self._last_sample_s = -math.inf

    def _tick(self, now: Time) -> None:
        """
        Sample the current plan at the spline time + the point lead and publish the command.

        ``now`` is the ROS time of the tick. Under wall time the spline time is the steady
        time base's (a ROS clock step is a clock jump, a slew is followed at a bounded rate,
        module timebase); ROS time then only stamps the windows.
        """
        wall = self.steady_clock()
        cpu = time.thread_time()
        ros_t = now.nanoseconds * 1e-9
        t = ros_t
        if self.time_base is not None:
            t, stepped = self.time_base.update(wall, ros_t)
            if stepped:
                self._on_clock_jump(None, t)
        if t < self.delay_ticks_until_s:
            return
        # The point is to be reached point_time_from_start_s from now, so it is the trajectory
        # at that time: the lead smooths JTC's hand-over without adding a lag.
        # Every group of this tick is sampled from the same spline time t (+ its offsets).
        sample_t = t + self._point_lead_s
        window_outputs = tuple(self._window_outputs)   # add_comparison_output may append
        with self._follower_lock:
            if not self.follower.has_plan:
                return
            reanchor = self._jump_reanchor
            if reanchor is not None and self._tick_offer <= reanchor[2]:
                # A tick for a /clock before the jump that runs after it (the loop thread was
                # still in that offer's ticks): the follower holds on the new time line now,
                # sampled at the old time it stalled the position for a tick (review3 S1).
                return
            if reanchor is not None and self._tick_offer > reanchor[2]:
                # The first tick after a clock jump: the held command one period before its
                # sample, unless a plan (the re-anchored one) switched in since the jump.
                if reanchor[:2] == (self.follower.generation, self.follower.num_switches):
                    self._hold_last_command(sample_t - 1.0 / self.rate_hz)
                self._jump_reanchor = None
            # Under the lock: a plan switch cannot land between a tick's samples.
            q, qd, qdd = self.follower.sample(sample_t)
            if window_outputs and self._window_stamped:
                stamp_s, window = self._sample_grid_window(t)
            elif window_outputs:
                stamp_s = 0.0
                window = self.follower.sample_many(t + self._window_offsets_s)
            self._last_sample_s = max(self._last_sample_s, sample_t)
            self.last_command = (sample_t, q, qd, qdd)   # read by _on_clock_jump
        if self.follower.num_guard_activations != self._guard_activations_logged:
            self._log_guard_activation()
        for output in self._point_outputs:
            output.publish_point(q, qd, qdd)
        if window_outputs and self._window_stamped:
            stamp_s += ros_t - t    # the grid time as ROS time (JTC's clock)
        for output in window_outputs:
            output.publish_window(stamp_s, window)
        self.statistics.record(t if self._periods_on_ros_clock else wall,
                               time.thread_time() - cpu)

    def _log_guard_activation(self) -> None:
        """Log the rate guard's activations: the first one in full, then throttled."""
        count = self.follower.num_guard_activations
        first = self._guard_activations_logged == 0
        self._guard_activations_logged = count
        message = ('last guard: the plan broke the velocity/acceleration limits or continuity '
                   f'({count} times so far); the output follows it within the limits and '
                   'returns to it when it is valid again (a plan bug upstream: please report)')
        if first:
            self.get_logger().warning(message)
        else:
            self.get_logger().warning(message, throttle_duration_sec=5.0)

    def _sample_grid_window(self, t: float):
        """
        Return the 'absolute' window's stamp and (q, qd, qdd), or None if unchanged.

        The points lie on the absolute grid k * window_point_spacing_s, point 0 at the last
        grid time <= t, which is the stamp (points at time_from_start k * spacing): JTC
        samples inside the window (the last point is 90-100 ms ahead at the defaults), never
        before point 0. A grid point's state does not depend on the tick, so it is sampled
        once and kept while no plan switch is applied: a tick samples only the grid points
        new since the previous one (one every 4 ticks at the defaults) and, when there are
        none, sends the previous message again. Sampling the whole window every tick cost
        5-7x a single-point tick (module docstring). Any switch (one per chunk) samples the
        whole grid again, so no cached state outlives the spline it came from. Call under
        the follower lock.
        """
        follower = self.follower
        spacing = self._window_spacing_s
        states = self._grid_states
        count = states.shape[0]
        first = math.floor(t / spacing + 1e-9)
        reuse = 0
        if self._grid_first is not None and follower.num_switches == self._grid_switches:
            if first == self._grid_first:
                return first * spacing, None
            if self._grid_first < first < self._grid_first + count:
                reuse = self._grid_first + count - first
                states[:reuse] = states[first - self._grid_first:]
        if reuse:
            # Usually one new point: sample() has less fixed cost than sample_many.
            for row in range(reuse, count):
                states[row] = follower.sample_ahead((first + row) * spacing)
        else:
            states[:] = np.stack(follower.sample_many(
                spacing * np.arange(first, first + count)), axis=1)
        self._grid_first = first
        self._grid_switches = follower.num_switches
        return first * spacing, (states[:, 0], states[:, 1], states[:, 2])

    def _enable_realtime_priority(self) -> None:
        prioritise_calling_thread(self, self.parameters.value('realtime_priority'),
                                  'the 400 Hz loop', 'running with normal scheduling')

    @property
    def loop_priority(self) -> int:
        """Return the SCHED_FIFO priority the 400 Hz loop asks for (0: none, or no thread)."""
        return self.parameters.value('realtime_priority') if self._thread is not None else 0

    def prioritise_executor_thread(self) -> None:
        """
        Give the calling thread (the one spinning this node) SCHED_FIFO below the loop.

        For the interpolator's own process (the ``interpolator`` executable): its executor
        thread then cannot be preempted by ordinary processes while it holds the GIL that the
        400 Hz loop needs. In the one-process chain the executor runs the QP: the smoother
        sets its priority there, below ``loop_priority`` (bringup.make_prioritised_chain).
        """
        # Without a loop thread loop_priority is 0: nothing to stay below, no priority.
        prioritise_calling_thread(self, min(EXECUTOR_PRIORITY, self.loop_priority - 1),
                                  'the executor thread',
                                  'plan callbacks may delay 400 Hz ticks on a busy machine')

    def _run_loop(self) -> None:
        # Signals belong to the main thread (rclpy's shutdown handling lives there).
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        self._enable_realtime_priority()
        period = 1.0 / self.rate_hz
        deadline = time.monotonic()
        while not self._stop.is_set():
            # Sampling by clock time keeps a resynchronised (late) tick on the trajectory.
            deadline = sleep_until_next_tick(deadline, period)
            if self._stop.is_set():
                break
            try:
                self._tick(self.get_clock().now())
            except Exception as error:  # keep streaming; a crash here would freeze the arm
                if not self.context.ok():
                    break  # shutting down: the publishers are gone, not an error
                self.get_logger().error(f'interpolator tick failed: {error!r}',
                                        throttle_duration_sec=1.0)

    def _on_sim_time(self, jump) -> None:
        """Hand the new ROS time to the loop thread (executor thread, every /clock)."""
        self.sim_handoff.offer(self.get_clock().now().nanoseconds)

    def _run_sim_loop(self) -> None:
        """
        Under sim time: run the ticks of the sim-time grid as /clock reaches them.

        The grid is k * period of sim time (what the executor timer gave with the node made
        before the first /clock). A tick runs at the first sim time handed over at or after
        its grid time, sampled at that time (as the timer did): one per grid time, and one
        per /clock when /clock is slower than the tick rate (60 Hz: 60 ticks per sim
        second). Grid times that a single step of the handed-over time passed over are run
        too, each at its own grid time and before the tick at the new time, when /clock came
        faster than the tick rate (so they were missed because the executor thread was busy
        and /clock, depth 1, dropped), at most MAX_CATCH_UP_TICKS; a step back starts the grid
        again at the new time (a clock jump: _on_clock_jump has reset the plan).
        """
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        self._enable_realtime_priority()
        period_ns = int(round(1e9 / self.rate_hz))
        jump_ns = int(round(self._clock_jump_forward_s * 1e9))
        last_ns: Optional[int] = None
        next_ns: Optional[int] = None      # the next grid time not ticked yet
        while not self._stop.is_set():
            offer = self.sim_handoff.take(0.1)
            if offer is None:
                continue
            offers, now_ns, fast = offer
            try:
                step_ns = None if last_ns is None else now_ns - last_ns
                last_ns = now_ns
                if step_ns is None:
                    next_ns = now_ns        # the first /clock: tick now, as the timer did
                elif step_ns < 0 or step_ns >= jump_ns:
                    # (>=: rcl reports a forward jump at delta >= min_forward, review3 S2.)
                    # A clock jump (_on_clock_jump held the last command): the next tick at
                    # the first grid time at or after the new time. The first command after
                    # it moves one period of motion (_tick), so with a jump of whole periods
                    # the stream keeps its period across it.
                    next_ns = first_grid_time_ns(now_ns, period_ns)
                    fast = False
                self._tick_offer = offers
                if now_ns >= next_ns:
                    due = (now_ns - next_ns) // period_ns + 1
                    last_due_ns = next_ns + (due - 1) * period_ns
                    if due > 1 and fast:
                        for k in range(min(due - 1, MAX_CATCH_UP_TICKS), 0, -1):
                            self.catch_up_ticks += 1
                            self._tick(Time(nanoseconds=last_due_ns - k * period_ns))
                    next_ns = (now_ns // period_ns + 1) * period_ns
                    self._tick(Time(nanoseconds=now_ns))
            except Exception as error:  # keep streaming; a crash here would freeze the arm
                if not self.context.ok():
                    break  # shutting down: the publishers are gone, not an error
                self.get_logger().error(f'interpolator tick failed: {error!r}',
                                        throttle_duration_sec=1.0)
            finally:
                self.sim_handoff.handled(offers, next_ns)

    def shutdown(self) -> None:
        """Stop the loop thread (called before destroy_node)."""
        self._stop.set()
        if self.sim_handoff is not None:
            self.sim_handoff.stop()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def destroy_node(self):
        """Stop the loop thread, then destroy the node."""
        self.shutdown()
        return super().destroy_node()

    def _publish_diagnostics(self) -> None:
        values = self.statistics.summary()
        values.update({'plans_received': self.plans_received,
                       'plans_rejected': self.plans_rejected,
                       'late_switch_builds': self.late_switch_builds,
                       'plans_rejected_internal_error': self.plan_internal_errors,
                       'plan_switches': self.follower.num_switches,
                       'clock_jumps': self.clock_jumps,
                       'plans_ignored_stopping': self.plans_ignored_stopping,
                       'clamped_samples': self.follower.num_clamped_samples,
                       'guard_activations': self.follower.num_guard_activations,
                       'guarded_samples': self.follower.num_guarded_samples,
                       'limit_overruns': self.follower.num_limit_overruns,
                       'early_timer_calls': (self._sim_timer.early_calls
                                             if self._sim_timer is not None else 0),
                       'catch_up_ticks': self.catch_up_ticks,
                       'target_rate_hz': self.rate_hz,
                       'pid': os.getpid()})
        level, message = DiagnosticStatus.OK, 'streaming'
        if not self.follower.has_plan:
            level, message = DiagnosticStatus.WARN, 'no plan yet'
        elif values.get('period_p99_ms', 0.0) > 2.75 * 400.0 / self.rate_hz:
            level, message = DiagnosticStatus.WARN, 'period jitter high'
        publish_diagnostics(self, self._diagnostics, 'interpolator', level, message, values)


def main(args=None):
    """Run the interpolator alone (e.g. on the robot PC)."""
    def make_node():
        node = Interpolator()
        node.prioritise_executor_thread()   # this (main) thread spins the executor
        return node

    spin_node_main(make_node, args)


if __name__ == '__main__':
    main()
