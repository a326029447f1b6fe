"""
Interpolator node: samples the quintic spline of the current plan at 400 Hz.

Every tick samples the spline at the current clock time (a late tick is still on the
trajectory) and publishes one JointTrajectory point with positions, velocities and
accelerations (and/or a Float64MultiArray for forward_position_controller). A new plan is
switched in at the next tick, C2-continuously (core PlanFollower).

Timing: with wall time the loop runs in its own thread on absolute deadlines (a drift-free
schedule, not a chain of relative sleeps), with a short GIL switch interval so the executor
thread cannot hold it for Python's default 5 ms; with use_sim_time an rclpy timer on the ROS
clock drives it, so tests can step /clock deterministically.
"""

from collections import deque
import os
import signal
import sys
import threading
import time
import traceback
from typing import Deque, Optional, Union

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lipo_ros.conversions import (CommandEncoder, plan_from_joint_trajectory,
                                  seconds_to_duration)
from lipo_ros.core.chunk import ChunkError
from lipo_ros.core.follower import PlanFollower
from lipo_ros.nodes.common import (COMMAND_QOS, DIAGNOSTICS_QOS, LipoParameters, PLAN_QOS,
                                   prioritise_calling_thread, publish_diagnostics,
                                   spin_node_main)
from lipo_ros.parameters import INTERPOLATOR_PARAMETERS, OUTPUT_MODES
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
        self._pending_plan = None
        mode = value('output_mode')
        self._trajectory_publisher = None
        self._array_publisher = None
        if mode in ('joint_trajectory', 'both'):
            self._trajectory_publisher = self.create_publisher(
                JointTrajectory, value('command_topic'), COMMAND_QOS)
        if mode in ('float64_array', 'both'):
            self._array_publisher = self.create_publisher(
                Float64MultiArray, value('array_command_topic'), COMMAND_QOS)
        self._point_lead_s = value('point_time_from_start_s')
        self._command_encoder = CommandEncoder(self.joint_names,
                                               seconds_to_duration(self._point_lead_s))
        self._array_msg = Float64MultiArray()
        if subscribe_plans:
            # raw: the callback decodes the bytes with numpy (far less GIL time than rclpy's
            # conversion to one Python object per point, taken from the 400 Hz loop).
            self.create_subscription(JointTrajectory, value('plan_topic'), self._on_plan,
                                     PLAN_QOS, raw=True)
        self._diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics',
                                                  DIAGNOSTICS_QOS)
        self.create_timer(1.0, self._publish_diagnostics)

        self._stop = threading.Event()
        self._thread = None
        use_sim_time = self.get_parameter('use_sim_time').value
        # On a simulated clock the tick period is a matter of sim time; the wall time between
        # ticks only measures how fast the simulation runs.
        self._periods_on_ros_clock = bool(use_sim_time)
        if value('realtime_thread') and not use_sim_time:
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
            self._thread = threading.Thread(target=self._run_loop, name='lipo_interpolator',
                                            daemon=True)
            self._thread.start()
        else:
            self.create_timer(1.0 / self.rate_hz, lambda: self._tick(self.get_clock().now()))

    def _check_output_mode(self, values) -> str:
        if values.get('output_mode', OUTPUT_MODES[0]) not in OUTPUT_MODES:
            return f'output_mode: must be one of {OUTPUT_MODES}, got {values["output_mode"]!r}'
        return ''

    def _make_follower(self, config) -> PlanFollower:
        lower, upper = config.position_limits()
        return PlanFollower(config.num_joints, lower_limits=lower, upper_limits=upper)

    def _on_config(self, config) -> None:
        # Limits may change at runtime; the follower keeps its spline, only the clamp changes.
        self.follower.set_limits(*config.position_limits())

    def _on_plan(self, msg: Union[JointTrajectory, bytes]) -> None:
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

    def submit_plan(self, start_s: float, dt: float, positions: np.ndarray) -> None:
        """Take a plan (from /lipo/plan, or in-process in the one-process chain)."""
        # Handed to the tick (the only place the follower is touched, whatever thread it
        # runs on); a plan superseded before the tick is simply replaced.
        self._pending_plan = (start_s, dt, positions)
        self.plans_received += 1

    def _tick(self, now: Time) -> None:
        """Sample the current plan at ``now`` (+ the point lead) and publish the command."""
        wall = time.monotonic()
        cpu = time.thread_time()
        t = now.nanoseconds * 1e-9
        plan, self._pending_plan = self._pending_plan, None
        if plan is not None:
            start_s, dt, positions = plan
            self.follower.set_plan(t, start_s, dt, positions)
        if not self.follower.has_plan:
            return
        # The point is to be reached point_time_from_start_s from now, so it is the trajectory
        # at that time: the lead smooths JTC's hand-over without adding a lag.
        sample_t = t + self._point_lead_s
        q, qd, qdd = self.follower.sample(sample_t)
        self.last_command = (sample_t, q, qd, qdd)
        if self._trajectory_publisher is not None:
            self._trajectory_publisher.publish(self._command_encoder.encode(q, qd, qdd))
        if self._array_publisher is not None:
            self._array_msg.data = q.tolist()
            self._array_publisher.publish(self._array_msg)
        self.statistics.record(t if self._periods_on_ros_clock else wall,
                               time.thread_time() - cpu)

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

    def shutdown(self) -> None:
        """Stop the loop thread (called before destroy_node)."""
        self._stop.set()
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
                       'plans_rejected_internal_error': self.plan_internal_errors,
                       'plan_switches': self.follower.num_switches,
                       'clamped_samples': self.follower.num_clamped_samples,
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
