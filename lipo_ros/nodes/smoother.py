"""
Smoother node: drives the core Timeline from a timer at the action rate.

Validated chunks in, plans out (for the interpolator), chunk requests out (for the policy).
All bookkeeping (delay windows, blending, the QP, starvation) lives in the core timeline; this
node only translates messages, keeps counters and publishes diagnostics.
"""

from collections import deque
import math
import time
from typing import Deque, Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lipo_ros.conversions import chunk_from_joint_trajectory, PlanEncoder
from lipo_ros.core.chunk import Chunk, ChunkError, map_joint_names
from lipo_ros.core.kinematics import (JointLimits, KinematicsError, SerialChain,
                                      urdf_joint_limits)
from lipo_ros.core.qp import HISTORY_STEPS, TIME_LIMITED_STATUS
from lipo_ros.core.task_space import TaskSpaceBound
from lipo_ros.core.timeline import STATE_MOVING, STATE_RAMPING, STATE_STOPPING, Timeline
from lipo_ros.nodes.common import (CHUNK_QOS, DIAGNOSTICS_QOS, ForeignInputs,
                                   JOINT_STATE_QOS, LipoParameters, PLAN_QOS,
                                   prioritise_calling_thread, publish_diagnostics,
                                   RejectCounter, REQUEST_QOS, ROBOT_DESCRIPTION_QOS,
                                   SimTimeTimer, spin_node_main, watch_clock_jumps)
from lipo_ros.parameters import SMOOTHER_PARAMETERS
import numpy as np
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rclpy.time import Time
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension, String
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory

NODE_NAME = 'lipo_smoother'
METRIC_NAMES = ('latency_s', 'latency_estimate_s', 'solve_time_s', 'delay_steps',
                'blend_end_steps', 'max_eps_ratio', 'qp_fallback', 'qp_iterations',
                'task_bound_mm', 'task_deviation_mm')
# One 400 Hz tick plus transport to the interpolator, added to the measured processing time.
HANDOFF_MARGIN_S = 0.005
# SmoothResult.status when the rate limits made the QP infeasible and were dropped.
RATE_LIMITS_DROPPED = 'solved_without_rate_limits'
# Wall time a shutdown stop may take beyond its stop tail (transport, the last ticks).
STOP_MARGIN_S = 0.5
# path_tolerance_rad and the re-anchoring on resume use only a joint state received within
# this (wall) time: an older one says where the arm was.
JOINT_STATE_FRESH_S = 0.5
# |eps| this close to its bound counts as "on the bound" in the diagnostics.
ON_BOUND_RATIO = 0.99
# limits_from_urdf: velocity of a joint the URDF gives none for while it does for others
# (LipoConfig takes one value per joint): the parameter range's top, i.e. unbounded.
UNBOUNDED_VELOCITY_RAD_S = 1000.0


def with_urdf_limits(config, limits: JointLimits, positions_given: bool,
                     velocity_given: bool):
    """
    Return config with the URDF's limits where the parameters give none.

    A non-empty limit parameter wins for every joint (it holds one value per joint). A joint
    without URDF position limits (continuous, or not in the URDF) is bounded by
    +-max_abs_position_rad only.
    """
    changes = {}
    if not positions_given and not np.all(np.isnan(limits.lower_rad)):
        bound = config.max_abs_position_rad
        changes['position_lower_rad'] = tuple(np.where(np.isnan(limits.lower_rad), -bound,
                                                       limits.lower_rad))
        changes['position_upper_rad'] = tuple(np.where(np.isnan(limits.upper_rad), bound,
                                                       limits.upper_rad))
    if not velocity_given and not np.all(np.isnan(limits.velocity_rad_s)):
        changes['velocity_limit_rad_s'] = tuple(np.where(
            np.isnan(limits.velocity_rad_s), UNBOUNDED_VELOCITY_RAD_S, limits.velocity_rad_s))
    return config.replace(**changes) if changes else config


def seconds(stamp: Time) -> float:
    """Return an rclpy Time as float seconds."""
    return stamp.nanoseconds * 1e-9


class Smoother(Node):
    """The LiPo smoother: timer-driven timeline, QP per chunk, requests, diagnostics."""

    def __init__(self, subscribe_validated_chunks: bool = True, **kwargs):
        super().__init__(kwargs.pop('node_name', NODE_NAME), **kwargs)
        self.parameters = LipoParameters(self, SMOOTHER_PARAMETERS, on_config=self._on_config,
                                         extra_check=self._check_initial_positions)
        config = self.parameters.config
        self.timeline = Timeline(config)
        self.rejects = RejectCounter(self)
        # limits_from_urdf: the URDF's limits (None until read); the node does not start
        # (no plan, every chunk rejected as not_started) before they are known.
        self.urdf_limits: Optional[JointLimits] = None
        self.urdf_limits_status = 'off (limits_from_urdf is false)'

        self.accepted = 0
        self.chunks_received = 0
        self.chunks_superseded = 0
        self.qp_fallbacks = 0
        self.qp_time_limited = 0
        self.rate_limit_fallbacks = 0
        self.ramps = 0
        self.requests_sent = 0
        self.last_outcome = None
        self.last_state = None
        self._solve_times: Deque[float] = deque(maxlen=500)
        self._process_times: Deque[float] = deque(maxlen=500)
        self._on_bound: Deque[float] = deque(maxlen=200)
        self._pending_chunk: Optional[JointTrajectory] = None
        self._plan_encoder = PlanEncoder()
        # In-process consumers of every plan (the one-process chain's interpolator): called
        # with the Plan right after it is published, without the DDS round trip. After, not
        # before: the interpolator's next tick builds the new spline holding the GIL, which
        # would otherwise land on the plan's encode and publish (p99 0.4-0.9 ms of them).
        self.plan_listeners = []
        self._handoff_s = self._handoff_estimate_s()
        self._last_processed_s = -math.inf
        self._started_s: Optional[float] = None
        self._joint_state_warned = False
        self._fallbacks_reported = 0
        self._rate_fallbacks_reported = 0
        self._rejects_reported = 0
        self.task_reports: Deque = deque(maxlen=200)
        self.kinematics_status = 'off (kinematics_tip_link is empty)'

        value = self.parameters.value
        self._plan_publisher = self.create_publisher(JointTrajectory, value('plan_topic'),
                                                     PLAN_QOS)
        self._request_publisher = self.create_publisher(Header, value('request_topic'),
                                                        REQUEST_QOS)
        # Relative like every other topic, so it moves with the namespace (remap to rename).
        self._metrics_publisher = self.create_publisher(Float64MultiArray, 'lipo/metrics', 10)
        self._diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics',
                                                  DIAGNOSTICS_QOS)
        self.foreign_inputs = ForeignInputs(self)
        if subscribe_validated_chunks:
            self.foreign_inputs.subscribe(JointTrajectory, value('validated_chunk_topic'),
                                          self._on_chunk_message, CHUNK_QOS, raw=True)
        # raw: joint_state_broadcaster publishes at the controller rate (1 kHz is common),
        # and converting every message to Python objects cost most of a core; the bytes are
        # kept and decoded only when a state is needed (latest_joint_state()).
        self._joint_state_bytes: Optional[bytes] = None
        self._joint_state_arrival = -math.inf
        self.foreign_inputs.subscribe(JointState, value('joint_states_topic'),
                                      self._on_joint_state, JOINT_STATE_QOS, raw=True)
        self.create_service(Trigger, '~/hold', self._on_hold)
        self.create_service(Trigger, '~/resume', self._on_resume)
        self.create_service(SetBool, '~/bypass', self._on_bypass)
        # Under sim time not a plain create_timer: the EventsExecutor called it twice at one
        # sim time and then skipped a period (common.SimTimeTimer).
        self._sim_timer: Optional[SimTimeTimer] = None
        if self.get_parameter('use_sim_time').value:
            self._sim_timer = SimTimeTimer(self, config.action_period_s,
                                           lambda now: self._tick(now))
        else:
            self.create_timer(config.action_period_s,
                              lambda: self._tick(self.get_clock().now()))
        self._diagnostics_timer = self.create_timer(value('diagnostics_period_s'),
                                                    self._publish_diagnostics)
        # Shutdown (SIGINT / SIGTERM): the rest time of the stop tail run before exiting.
        self._shutdown_rest_s: Optional[float] = None
        self.path_tolerance_violations = 0
        self.path_deviation_rad = 0.0
        self._path_violations_reported = 0
        self.clock_jumps = 0
        self.reanchors = 0
        self._clock_jumped = False
        # Sim time going back (a simulator reset, a bag loop) or a clock step forward: the
        # plan's times are then meaningless, chunks all rejected as out of order (or the
        # command moves a second's worth of trajectory in one tick). rcl calls this after
        # such a jump of the ROS time override; the reset waits for the next tick or chunk.
        # Under wall time no callback comes for a system clock step: compared per tick.
        self._jump_handler, self._clock_steps = watch_clock_jumps(
            self, value('clock_jump_forward_s'), self._on_clock_jump)
        self.add_post_set_parameters_callback(self._on_parameters_set)
        self._set_up_kinematics()
        if self.parameters.value('limits_from_urdf'):
            self._set_up_urdf_limits()

    # ------------------------------------------------------------------------ parameters
    def _check_initial_positions(self, values) -> str:
        initial = values.get('initial_positions') or []
        if initial and len(initial) != len(values['joint_names']):
            return (f'initial_positions: needs {len(values["joint_names"])} values (one per '
                    f'joint) or none, got {len(initial)}')
        return ''

    def _on_parameters_set(self, parameters) -> None:
        for parameter in parameters:
            if parameter.name == 'diagnostics_period_s':
                # reset(): the new period counts from now, not after the old deadline.
                self._diagnostics_timer.timer_period_ns = int(round(parameter.value * 1e9))
                self._diagnostics_timer.reset()

    def _on_config(self, config) -> None:
        # Called between callbacks of this single-threaded node: the swap is atomic with
        # respect to chunk processing, and the running plan is kept (no jump).
        self.timeline.set_config(self._merged_config(config))
        self.get_logger().info('parameters updated; they apply from the next chunk')

    # ----------------------------------------------------------------------- URDF limits
    def _merged_config(self, config):
        if self.urdf_limits is None:
            return config
        value = self.parameters.value
        return with_urdf_limits(config, self.urdf_limits,
                                bool(value('position_lower_rad') or value('position_upper_rad')),
                                bool(value('velocity_limit_rad_s')))

    @property
    def waiting_for_urdf_limits(self) -> bool:
        """Return True while limits_from_urdf is on and the URDF's limits are not known."""
        return self.urdf_limits is None and self.parameters.value('limits_from_urdf')

    def _set_up_urdf_limits(self) -> None:
        path = self.parameters.value('urdf_path')
        if path:
            try:
                with open(path, 'r', encoding='utf-8') as stream:
                    urdf = stream.read()
            except OSError as error:
                self.urdf_limits_status = f'error: cannot read urdf_path: {error}'
                self.get_logger().error(f'limits_from_urdf: cannot read urdf_path ({error}): '
                                        'not starting')
                return
            self.load_urdf_limits(urdf, f'urdf_path {path}')
            return
        topic = self.parameters.value('robot_description_topic')
        self.urdf_limits_status = f'waiting for the URDF on {topic}'
        self.create_subscription(String, topic, lambda msg: self.load_urdf_limits(
            msg.data, topic), ROBOT_DESCRIPTION_QOS)

    def load_urdf_limits(self, urdf: str, source: str) -> bool:
        """Merge the URDF's joint limits into the configuration (parameters win)."""
        if self.timeline.started:
            # The envelope of a running arm does not change under it (README: SROS2).
            self.get_logger().warning(f'new URDF from {source} ignored for limits: they are '
                                      'fixed once the arm started')
            return False
        try:
            limits = urdf_joint_limits(urdf, self.timeline.config.joint_names)
            self.urdf_limits = limits
            config = self._merged_config(self.parameters.config)
        except (KinematicsError, ValueError) as error:
            self.urdf_limits = None
            self.urdf_limits_status = f'error: {error}'
            self.get_logger().error(f'limits_from_urdf: URDF from {source} unusable ({error}): '
                                    'not starting')
            return False
        self.timeline.set_config(config)
        self.urdf_limits_status = (
            f'from {source}: position {config.position_lower_rad} .. '
            f'{config.position_upper_rad}, velocity {config.velocity_limit_rad_s}')
        self.get_logger().info(f'limits_from_urdf: {self.urdf_limits_status}')
        return True

    # ------------------------------------------------------------------------ kinematics
    def _set_up_kinematics(self) -> None:
        value = self.parameters.value
        base, tip = value('kinematics_base_link'), value('kinematics_tip_link')
        if not tip:
            if self.timeline.config.task_space_tolerance_mm > 0:
                self.get_logger().warning('task_space_tolerance_mm is set but '
                                          'kinematics_tip_link is empty: eps is not limited in '
                                          'task space')
            return
        if not base:
            self.kinematics_status = 'error: kinematics_base_link is empty'
            self.get_logger().error('task-space bound off: kinematics_tip_link is set but '
                                    'kinematics_base_link is empty')
            return
        path = value('urdf_path')
        if path:
            try:
                with open(path, 'r', encoding='utf-8') as stream:
                    urdf = stream.read()
            except OSError as error:
                self.kinematics_status = f'error: cannot read urdf_path: {error}'
                self.get_logger().error(f'task-space bound off: cannot read urdf_path: {error}')
                return
            self.load_kinematics(urdf, f'urdf_path {path}')
            return
        topic = self.resolve_topic_name(value('robot_description_topic'))
        self.kinematics_status = f'waiting for the URDF on {topic}'
        self.foreign_inputs.subscribe(String, topic, lambda msg: self.load_kinematics(
            msg.data, topic), ROBOT_DESCRIPTION_QOS)

    def load_kinematics(self, urdf: str, source: str) -> bool:
        """Attach the chain base -> tip of a URDF to the timeline; log why if it cannot be."""
        value = self.parameters.value
        try:
            chain = SerialChain(urdf, value('kinematics_base_link'), value('kinematics_tip_link'))
            bound = TaskSpaceBound(chain, self.timeline.config.joint_names)
        except KinematicsError as error:
            # A bad description must not stop the smoother: joint-space bounds still hold. A
            # chain loaded before stays (its tolerance keeps being enforced) and says so.
            previous = self.timeline.task_space
            if previous is None:
                self.kinematics_status = f'error: {error}'
                self.get_logger().error(f'task-space bound off: URDF from {source}: {error}')
            else:
                self.kinematics_status = (f'error: {error}; kept the previous chain '
                                          f'{previous.describe()}')
                self.get_logger().error(f'new URDF from {source} rejected, keeping the previous '
                                        f'chain {previous.describe()}: {error}')
            return False
        self.timeline.task_space = bound
        self.kinematics_status = bound.describe()
        self.get_logger().info(f'task-space bound on: {bound.describe()} (URDF from {source})')
        return True

    # ---------------------------------------------------------------------------- inputs
    def latest_joint_state(self) -> Optional[JointState]:
        """Return the newest joint state received (decoded now), or None before the first."""
        if self._joint_state_bytes is None:
            return None
        return deserialize_message(self._joint_state_bytes, JointState)

    def measured_positions(self, max_age_s: float = math.inf):
        """
        Return the newest joint state's positions in joint_names order, or a reason str.

        ``max_age_s``: wall time since it arrived beyond which it is not where the arm is now.
        """
        msg = self.latest_joint_state()
        if msg is None:
            return 'no joint state received'
        if time.monotonic() - self._joint_state_arrival > max_age_s:
            return f'no joint state in the last {max_age_s} s'
        try:
            columns = map_joint_names(list(msg.name), self.timeline.config.joint_names)
            q = np.asarray(msg.position, dtype=float)[columns]
        except (ChunkError, IndexError) as error:
            return f'joint state unusable: {error}'
        if not np.all(np.isfinite(q)):
            return 'joint state has NaN/inf positions'
        return q

    def _on_joint_state(self, data: bytes) -> None:
        self._joint_state_bytes = data
        self._joint_state_arrival = time.monotonic()
        if self.timeline.started:
            return
        if self.waiting_for_urdf_limits:
            self.get_logger().warning('limits_from_urdf: waiting for the URDF before starting '
                                      f'({self.urdf_limits_status})', throttle_duration_sec=5.0)
            return
        msg = self.latest_joint_state()
        config = self.timeline.config
        try:
            columns = map_joint_names(list(msg.name), config.joint_names)
            q = np.asarray(msg.position, dtype=float)[columns]
        except (ChunkError, IndexError) as error:
            self.get_logger().warning(f'joint state unusable: {error}',
                                      throttle_duration_sec=5.0)
            return
        if not np.all(np.isfinite(q)):
            self.get_logger().warning('joint state has NaN/inf positions; waiting for a good one',
                                      throttle_duration_sec=5.0)
            return
        self._start(seconds(self.get_clock().now()), q, 'measured joint state')

    def _start(self, now_s: float, q, source: str) -> None:
        plan = self.timeline.reset(now_s, q)
        if plan.source == 'ramp':
            self.get_logger().warning(
                f'the {source} is outside the position limits: starting there and ramping '
                'inside (velocity- and acceleration-bounded); requesting chunks')
        else:
            self.get_logger().info(f'holding at the {source}; requesting chunks')
        self._publish_plan(plan)

    def prioritise_executor_thread(self, below: Optional[int] = None) -> None:
        """
        Give the calling thread (the one that spins this node) SCHED_FIFO executor_priority.

        Ordinary processes (the policy, a browser, the build) then cannot preempt the chunk
        -> plan work (README: split vs split-plain). The work per chunk is bounded by
        solver_time_limit_s, so the thread cannot hog a core. ``below``: a priority the
        thread must stay under (the 400 Hz loop's in the one-process chain; None = no cap,
        0 = a loop at normal scheduling, so no real-time priority here either).
        """
        priority = self.parameters.value('executor_priority')
        if below is not None:
            priority = min(priority, below - 1)
        prioritise_calling_thread(self, priority,
                                  "the smoother's executor thread",
                                  'chunk -> plan latency has a longer tail on a busy machine')

    def submit_chunk(self, chunk: Chunk) -> None:
        """Take a chunk validated in this process (the one-process chain skips a DDS hop)."""
        self._on_chunk_message(chunk)

    def _on_chunk_message(self, msg) -> None:
        # Latest wins: a flood costs one decode per message, but at most one QP per half
        # action period; the rest of the work waits for the timer tick.
        self.chunks_received += 1
        if self._pending_chunk is not None:
            self.chunks_superseded += 1
        self._pending_chunk = msg
        now_s = seconds(self.get_clock().now())
        if now_s - self._last_processed_s >= 0.5 * self.timeline.config.action_period_s:
            self._process_pending(now_s)

    def _process_pending(self, now_s: float) -> None:
        msg, self._pending_chunk = self._pending_chunk, None
        if msg is None:
            return
        self._last_processed_s = now_s
        try:
            self._process(msg, now_s)
        except Exception:  # one message must never end the node (or the 400 Hz stream)
            self.rejects.internal_error('chunk')

    def _process(self, msg, now_s: float) -> None:
        started = time.perf_counter()
        self._reset_after_clock_jump(now_s)
        if not self.timeline.started:
            self.rejects.reject('not_started', 'no joint state yet: the start position is '
                                'unknown')
            return
        config = self.timeline.config
        try:
            chunk = msg if isinstance(msg, Chunk) else chunk_from_joint_trajectory(
                msg, config, now_s)[0]
            outcome = self.timeline.on_chunk(now_s, chunk, self._handoff_s)
        except ChunkError as error:
            self.rejects.reject(error.reason, str(error))
            return
        self._publish_plan(outcome.plan)
        self._process_times.append(time.perf_counter() - started)
        # Updated after the plan is out: the percentile is not on the chunk -> plan path.
        self._handoff_s = self._handoff_estimate_s()
        self._record(outcome)

    def _handoff_estimate_s(self) -> float:
        """Return how long a new plan may take to reach the interpolator, from measurements."""
        if len(self._process_times) < 5:
            # Until there are measurements, the QP's time budget: the first chunks are the
            # slowest (a new delay window's OSQP set-up, cold code), and a plan that reaches
            # the interpolator after its frozen window costs a jerk spike (seen in the demo).
            return self.timeline.config.solver_time_limit_s + HANDOFF_MARGIN_S
        # A high percentile of the recent chunk-to-plan times, plus one 400 Hz tick and
        # transport: on a loaded machine the frozen window grows with the measured delay.
        return float(np.percentile(self._process_times, 95)) + HANDOFF_MARGIN_S

    def _record(self, outcome) -> None:
        self.accepted += 1
        self.last_outcome = outcome
        if outcome.ramp:
            self.ramps += 1
            self.get_logger().info('first chunk is far from the arm: ramping there with bounded '
                                   'velocity, then continuing with fresh chunks')
        smooth = outcome.smooth
        ratio = 0.0
        if smooth is not None:
            self._solve_times.append(smooth.solve_time_s)
            if smooth.used_fallback:
                self.qp_fallbacks += 1
                self.get_logger().warning(f'QP fallback to the blended reference: {smooth.status}',
                                          throttle_duration_sec=2.0)
            elif smooth.status == TIME_LIMITED_STATUS:
                # Used: a checked answer that the budget cut short (not a fallback).
                self.qp_time_limited += 1
            elif smooth.status == RATE_LIMITS_DROPPED:
                # The defined fallback when the velocity/acceleration limits make the QP
                # infeasible: the plan tracks the box-only answer within the rate limits
                # (core/timeline.py); position limits hold, eps bounds may not there.
                self.rate_limit_fallbacks += 1
                self.get_logger().warning(
                    'velocity/acceleration limits infeasible for this chunk: tracked within '
                    'them instead (the plan lags the chunk there; eps bounds may not hold)',
                    throttle_duration_sec=2.0)
            free = outcome.eps_bound > 0
            if np.any(free):
                ratios = np.abs(outcome.eps[free]) / outcome.eps_bound[free]
                ratio = float(np.max(ratios))
                self._on_bound.append(float(np.mean(ratios >= ON_BOUND_RATIO)))
        task_bound_mm = task_deviation_mm = math.nan
        if self.timeline.task_space is not None and not outcome.ramp:
            report = self.timeline.task_space.report(outcome.q_ref, outcome.eps_bound,
                                                     outcome.eps)
            self.task_reports.append(report)
            task_bound_mm, task_deviation_mm = report.bound_mm, report.deviation_mm
        metrics = Float64MultiArray()
        metrics.layout.dim = [MultiArrayDimension(label=','.join(METRIC_NAMES),
                                                  size=len(METRIC_NAMES), stride=1)]
        metrics.data = [outcome.latency_s, self.timeline.latency.estimate_s,
                        smooth.solve_time_s if smooth else 0.0, float(outcome.delay_steps),
                        float(outcome.blend_end_steps), ratio,
                        float(bool(smooth and smooth.used_fallback)),
                        float(smooth.iterations if smooth else 0), task_bound_mm,
                        task_deviation_mm]
        self._metrics_publisher.publish(metrics)

    def _publish_plan(self, plan) -> None:
        self._plan_publisher.publish(self._plan_encoder.encode(
            plan.start_time_s, plan.dt_s, plan.samples, HISTORY_STEPS,
            self.timeline.config.joint_names))
        for listener in self.plan_listeners:
            listener(plan)

    # ------------------------------------------------------------------------------ tick
    def _tick(self, now: Time) -> None:
        """One action period: late chunk work, start-up timeout, requests, starvation."""
        now_s = seconds(now)
        if self._started_s is None:
            self._started_s = now_s
        if self._clock_steps is not None and self._clock_steps.check(now_s, time.monotonic()):
            self._on_clock_jump(None)
        if not self.timeline.started:
            self._check_start_timeout(now_s)
            return
        self._reset_after_clock_jump(now_s)
        if self._pending_chunk is not None:
            self._process_pending(now_s)
        result = self.timeline.tick(now_s)
        if result.request_chunk:
            self.requests_sent += 1
            self._request_publisher.publish(Header(stamp=now.to_msg(), frame_id='lipo_request'))
        if result.starvation_started:
            self.get_logger().warning(
                'no new chunk before the plan ran out: stopping smoothly and holding '
                f'(starvation #{self.timeline.starvation_events}); latency estimate '
                f'{self.timeline.latency.estimate_s:.3f} s')
        if result.state != self.last_state:
            self.get_logger().info(f'state: {result.state}')
            self.last_state = result.state
        self._check_path_tolerance(now_s, result.state)

    def _check_path_tolerance(self, now_s: float, state: str) -> None:
        """Compare the measured joint state with the plan while moving (JTC path tolerance)."""
        tolerance = self.parameters.value('path_tolerance_rad')
        if tolerance <= 0.0 or state not in (STATE_MOVING, STATE_RAMPING, STATE_STOPPING):
            return
        # An old state says where the arm was, not whether it follows now.
        measured = self.measured_positions(JOINT_STATE_FRESH_S)
        if isinstance(measured, str):
            return
        plan = self.timeline.plan
        commanded = plan.positions_at_steps(int(round(plan.step_at(now_s))), 1)[0]
        deviation = np.abs(measured - commanded)
        self.path_deviation_rad = float(np.max(deviation))
        if self.path_deviation_rad > tolerance:
            self.path_tolerance_violations += 1
            joint = self.timeline.config.joint_names[int(np.argmax(deviation))]
            self.get_logger().warning(
                f'measured joint state {self.path_deviation_rad:.3f} rad from the commanded '
                f'trajectory on {joint} (path_tolerance_rad {tolerance}): is the controller '
                'following?', throttle_duration_sec=2.0)

    # ----------------------------------------------------------------------- clock jumps
    def _on_clock_jump(self, jump) -> None:
        # Before the start there is no plan whose times could be wrong.
        if self.timeline.started:
            self._clock_jumped = True
            self.clock_jumps += 1

    def _reset_after_clock_jump(self, now_s: float) -> None:
        """After a clock jump, restart the timeline at the measured state (or the plan's)."""
        if not self._clock_jumped or not self.timeline.started:
            return
        self._clock_jumped = False
        measured = self.measured_positions()
        source = 'measured joint state'
        if isinstance(measured, str):
            # No usable measurement: where the plan is now is the best guess of the arm.
            measured, source = self.timeline.plan.final_position, f'plan ({measured})'
        holding = self.timeline.holding
        plan = self.timeline.reset(now_s, measured)
        self._publish_plan(plan)
        self.get_logger().warning(
            f'clock jumped (#{self.clock_jumps}; now {now_s:.3f} s): plan restarted at the '
            f'{source}{", still on operator hold" if holding else ""}; requesting chunks')

    # ------------------------------------------------------------------------- shutdown
    def begin_smooth_stop(self) -> float:
        """
        Stop smoothly for shutdown; return the wall time it may take, s (0: at rest already).

        Called once after SIGINT / SIGTERM (common.stop_motion_smoothly), which then keeps
        spinning until at_rest(): the interpolator streams the stop tail to rest.
        """
        if not self.timeline.started:
            return 0.0
        now_s = seconds(self.get_clock().now())
        plan = self.timeline.plan
        if now_s < plan.rest_time_s and not self.timeline.holding:
            plan = self.timeline.hold(now_s)
            self._publish_plan(plan)
        if now_s >= plan.rest_time_s:
            return 0.0
        self._shutdown_rest_s = plan.rest_time_s
        self.get_logger().info(f'shutting down: stopping smoothly (at rest in '
                               f'{plan.rest_time_s - now_s:.3f} s)')
        return plan.rest_time_s - now_s + STOP_MARGIN_S

    def at_rest(self) -> bool:
        """Return True once the clock passed the rest time of the plan (the stop tail)."""
        if not self.timeline.started:
            return True
        # One command period past the rest time: the interpolator's tick there sent it.
        return seconds(self.get_clock().now()) >= self.timeline.plan.rest_time_s + 0.005

    def _check_start_timeout(self, now_s: float) -> None:
        if self.waiting_for_urdf_limits:
            return
        timeout = self.parameters.value('joint_state_timeout_s')
        if now_s - self._started_s < timeout:
            return
        initial = self.parameters.value('initial_positions')
        if initial:
            self.get_logger().warning(f'no joint state within {timeout:.1f} s: starting from '
                                      'the configured initial_positions')
            self._start(now_s, np.asarray(initial, dtype=float), 'configured initial position')
        elif not self._joint_state_warned:
            self._joint_state_warned = True
            topic = self.resolve_topic_name(self.parameters.value('joint_states_topic'))
            self.get_logger().error(
                f'no joint state on {topic} within '
                f'{timeout:.1f} s: not moving until one arrives (set initial_positions to '
                'start without one)')

    # -------------------------------------------------------------------------- services
    def _on_hold(self, request, response):
        if not self.timeline.started:
            response.success, response.message = False, 'not started (no joint state yet)'
            return response
        plan = self.timeline.hold(seconds(self.get_clock().now()))
        self._publish_plan(plan)
        response.success = True
        response.message = f'stopping smoothly; at rest from t={plan.rest_time_s:.3f} s'
        self.get_logger().info('hold requested by operator')
        return response

    def _on_resume(self, request, response):
        response.success, response.message = self.resume(seconds(self.get_clock().now()))
        if response.success:
            self.get_logger().info(f'resume requested by operator: {response.message}')
        else:
            self.get_logger().warning(f'resume requested by operator: {response.message}')
        return response

    def resume(self, now_s: float):
        """
        Leave the operator hold (activate); re-anchor at the measured state if at rest there.

        After a controller switch, an e-stop or hand-guiding the arm is not where the plan
        rests; the next command would be a stale target. At rest, a measurement that differs
        from the plan's rest position restarts the timeline there (Timeline.reset: a hold, or
        a ramp back inside the limits); one further than reanchor_max_mismatch_rad is refused
        and the hold stays. Still stopping: resumed as is (the plan is what was commanded).
        Returns (success, message).
        """
        if not self.timeline.holding:
            return True, 'was not holding'
        plan = self.timeline.plan
        anchored = ''
        if now_s >= plan.rest_time_s:
            measured = self.measured_positions(JOINT_STATE_FRESH_S)
            if isinstance(measured, str):
                anchored = f' (not re-anchored: {measured})'
            else:
                mismatch = np.abs(measured - plan.final_position)
                worst = int(np.argmax(mismatch))
                limit = self.parameters.value('reanchor_max_mismatch_rad')
                joint = self.timeline.config.joint_names[worst]
                if mismatch[worst] > limit:
                    return False, (f'refused: the measured joint state is {mismatch[worst]:.3f}'
                                   f' rad from the held position on {joint} (more than '
                                   f'reanchor_max_mismatch_rad {limit}); still holding')
                if mismatch[worst] > 0.0:
                    reset_plan = self.timeline.reset(now_s, measured)
                    self._publish_plan(reset_plan)
                    self.reanchors += 1
                    anchored = (f'; re-anchored at the measured joint state '
                                f'({mismatch[worst]:.4f} rad on {joint})')
                    if reset_plan.source == 'ramp':
                        anchored += ', ramping inside the position limits'
        self.timeline.resume(now_s)
        return True, 'resumed: requesting chunks' + anchored

    def _on_bypass(self, request, response):
        if request.data and not self.parameters.value('allow_bypass'):
            response.success = False
            response.message = ('bypass refused: allow_bypass is false (read-only; set it at '
                                'start-up to allow A/B comparisons)')
            self.get_logger().warning(response.message)
            return response
        self.timeline.smoothing_enabled = not request.data
        response.success = True
        response.message = ('bypass on: raw chunks after the frozen window' if request.data
                            else 'bypass off: LiPo smoothing')
        self.get_logger().info(response.message + ' (from the next chunk)')
        return response

    # ----------------------------------------------------------------------- diagnostics
    def diagnostics_values(self):
        """Return the key values reported on /diagnostics."""
        latency = self.timeline.latency
        solve_ms = np.array(self._solve_times) * 1e3
        process_ms = np.array(self._process_times) * 1e3
        values = {
            'state': self.last_state or 'waiting_for_joint_state',
            'chunks_received': self.chunks_received,
            'chunks_superseded': self.chunks_superseded,
            'chunks_accepted': self.accepted,
            'chunks_rejected': self.rejects.total,
            'requests_sent': self.requests_sent,
            'latency_last_s': latency.last_s if latency.last_s is not None else float('nan'),
            'latency_estimate_s': latency.estimate_s,
            'solve_time_p50_ms': float(np.percentile(solve_ms, 50)) if solve_ms.size else 0.0,
            'solve_time_p99_ms': float(np.percentile(solve_ms, 99)) if solve_ms.size else 0.0,
            'chunk_to_plan_p99_ms': (float(np.percentile(process_ms, 99)) if process_ms.size
                                     else 0.0),
            'eps_on_bound_fraction': (float(np.mean(self._on_bound)) if self._on_bound
                                      else 0.0),
            'qp_fallbacks': self.qp_fallbacks,
            'qp_time_limited': self.qp_time_limited,
            'rate_limit_fallbacks': self.rate_limit_fallbacks,
            'startup_ramps': self.ramps,
            'starvation_events': self.timeline.starvation_events,
            'holding': self.timeline.holding,
            'path_deviation_rad_last': self.path_deviation_rad,
            'path_tolerance_violations': self.path_tolerance_violations,
            'clock_jumps': self.clock_jumps,
            'early_timer_calls': (self._sim_timer.early_calls
                                  if self._sim_timer is not None else 0),
            'reanchors': self.reanchors,
            'bypass': not self.timeline.smoothing_enabled,
            'urdf_limits': self.urdf_limits_status,
        }
        values['task_space_chain'] = self.kinematics_status
        if self.task_reports:
            last = self.task_reports[-1]
            values['task_bound_mm_last'] = last.bound_mm
            values['task_deviation_mm_last'] = last.deviation_mm
            values['task_bound_mm_max'] = max(r.bound_mm for r in self.task_reports)
            values['task_deviation_mm_max'] = max(r.deviation_mm for r in self.task_reports)
        values.update({f'rejected_{k}': v for k, v in sorted(self.rejects.counts.items())})
        return values

    def _publish_diagnostics(self) -> None:
        values = self.diagnostics_values()
        level, message = DiagnosticStatus.OK, 'smoothing'
        state = values['state']
        new_fallbacks = self.qp_fallbacks - self._fallbacks_reported
        new_rejects = self.rejects.total - self._rejects_reported
        new_rate_fallbacks = self.rate_limit_fallbacks - self._rate_fallbacks_reported
        self._fallbacks_reported, self._rejects_reported = self.qp_fallbacks, self.rejects.total
        self._rate_fallbacks_reported = self.rate_limit_fallbacks
        new_path_violations = self.path_tolerance_violations - self._path_violations_reported
        self._path_violations_reported = self.path_tolerance_violations
        if not self.timeline.started:
            level = DiagnosticStatus.ERROR if self._joint_state_warned else DiagnosticStatus.WARN
            message = 'waiting for the first joint state'
        elif new_path_violations:
            level, message = DiagnosticStatus.WARN, (
                f'measured joint state off the commanded trajectory by '
                f'{self.path_deviation_rad:.3f} rad (path_tolerance_rad '
                f'{self.parameters.value("path_tolerance_rad")})')
        elif self.timeline.holding:
            level, message = DiagnosticStatus.WARN, 'operator hold'
        elif state == STATE_STOPPING:
            level, message = DiagnosticStatus.WARN, 'chunk late: stopping smoothly'
        elif state != STATE_MOVING and self.accepted:
            level, message = DiagnosticStatus.WARN, 'no chunks: holding still'
        elif new_fallbacks:
            level, message = DiagnosticStatus.WARN, f'{new_fallbacks} QP fallbacks'
        elif new_rate_fallbacks:
            level, message = DiagnosticStatus.WARN, (
                f'{new_rate_fallbacks} chunks tracked within the infeasible rate limits '
                '(not smoothed without them)')
        elif new_rejects:
            level, message = DiagnosticStatus.WARN, f'{new_rejects} chunks rejected'
        elif self.kinematics_status.startswith('error'):
            prefix = ('task-space bound off: ' if self.timeline.task_space is None
                      else 'new URDF rejected: ')
            level, message = DiagnosticStatus.WARN, prefix + self.kinematics_status
        elif (self.timeline.task_space is None
              and self.timeline.config.task_space_tolerance_mm > 0):
            level, message = DiagnosticStatus.WARN, (
                'task_space_tolerance_mm set but no kinematic chain: ' + self.kinematics_status)
        elif not self.accepted:
            message = 'waiting for the first chunk'
        publish_diagnostics(self, self._diagnostics, 'smoother', level, message, values)


def main(args=None):
    """Run the smoother node alone."""
    spin_node_main(make_prioritised_smoother, args)


def make_prioritised_smoother(**kwargs) -> Smoother:
    """Create a Smoother whose executor runs in this (the calling) thread, prioritised."""
    node = Smoother(**kwargs)
    node.prioritise_executor_thread()
    return node


if __name__ == '__main__':
    main()
