"""
The LiPo timeline: chunk scheduling, delay windows, blending, the QP and starvation handling.

The timeline never reads a clock. The smoother node calls ``tick(t)`` from its timer and
``on_chunk(t_arrival, chunk)`` when a chunk arrives; offline replay calls the same methods in
simulated time, so both produce the same plans from the same chunk stream.

Time grid: every plan is sampled on one grid ``anchor + n * dt`` fixed at ``reset``. A chunk
observed at ``t_o`` starts its plan at the first grid time at or after ``t_o``; if that is not
``t_o`` itself the chunk is resampled (cubic) by less than one step. Keeping one grid is what
lets a new plan equal the old one on every committed sample bit for bit, so the interpolator's
plan switch continues the very same spline.
"""

from collections import deque
from dataclasses import dataclass
import math
from typing import Deque, Optional

import numpy as np

from .chunk import (Chunk, ChunkError, ChunkJumpError, FutureChunkError, HoldingError,
                    OutOfOrderChunkError, RampTooFarError, RampTooLongError, StaleChunkError)
from .config import LipoConfig
from .plan import (DEFAULT_STOP_ACCELERATION_RAD_S2, minimum_jerk_ramp, Plan, ramp_duration_s,
                   RateLimits, stop_tail)
from .qp import HISTORY_STEPS, JerkSmoother, MAX_CACHED_SHAPES, SmoothResult
from .reference import build_reference
from .resample import resample_by_fraction
from .task_space import MM_PER_M, TaskSpaceBound

# Grid times closer than this to an observation time count as equal (float rounding of stamps).
GRID_TOLERANCE_S = 1e-7
# The interpolator keeps the running spline up to the first time it has not sampled yet (its
# tick plus the point lead, at most the commit horizon after the chunk arrived) and joins the
# new plan from there, starting from the running spline's state (core/follower.py). The first
# knot at or after the commit horizon, k = ceil(horizon / dt), is therefore committed, and one
# more (SWITCH_SUPPORT_STEPS): the connecting segment ends at a knot whose five-point
# derivatives weigh the next samples, and the running spline's state was aimed at the old
# plan's. So the window is ceil((latency + processing + lead) / dt) + 1 steps (it was
# floor(...) + 2 before, the same for non-integer quotients; the +1 is the overhead the
# timing model allows). Measured on the latency sweep (bench_motion --latency-sweep, 400 Hz
# RMS jerk relative to the paper's offline stitching at 3-9 steps of latency): 1.04-1.16 with
# this; switching at the knot instead with 0 support steps 2.1-2.4, with 1 1.18-1.24; with 2
# (one step later reaction) 1.03-1.08. README: Benchmarks has the table.
SWITCH_SUPPORT_STEPS = 1

# Delay windows set up at reset: delay_steps and the next ones. A cold start's first chunk is
# often several times slower than the rest; its window cannot be known ahead.
STARTUP_PREPARED_DELAYS = 6

# SmoothResult.status of a QP whose rate limits were infeasible (qp.py): the plan is then
# tracked within them (_track_within_rate_limits).
RATE_LIMITS_DROPPED = 'solved_without_rate_limits'
# The QP holds the rate limits on the 30 Hz samples at these fractions of them: the 400 Hz
# quintic through samples at a limit overshoots it between them (fault campaign, issue 13:
# up to 1.25x the acceleration limit and 1.005x the velocity limit on 'solved' plans with
# every sample difference within them), and the interpolator's rate guard would take over.
QP_VELOCITY_MARGIN = 0.9
QP_ACCELERATION_MARGIN = 0.75

# Bypass tracks the raw chunk with at most these fractions of the limits on its samples. Its
# acceleration switches in one step (bang-bang), and the 400 Hz quintic spline through such
# samples overshoots their second differences by up to 2.43x and their first differences by
# up to 1.71x (worst of 300 random +-1 / 0 sequences, five-point knot derivatives); an
# acceleration-limited sequence changes velocity slowly, so 0.8 leaves room for that.
BYPASS_VELOCITY_MARGIN = 0.8
BYPASS_ACCELERATION_MARGIN = 0.4

STATE_WAITING = 'waiting'      # holding still, no chunk yet (start-up) or at rest after a stop
STATE_MOVING = 'moving'        # following chunk-derived samples
STATE_RAMPING = 'ramping'      # start-up ramp from the measured state toward the first chunk
STATE_STOPPING = 'stopping'    # in the stop tail: a chunk was late or the operator asked to hold
STATE_HOLDING = 'holding'      # operator hold: chunks are ignored until resume


@dataclass(frozen=True)
class TickResult:
    """What the timeline says at time t."""

    step: int
    state: str
    request_chunk: bool
    starvation_started: bool


@dataclass(frozen=True)
class ChunkOutcome:
    """A chunk accepted into a new plan, with what the plots and metrics need."""

    plan: Plan
    delay_steps: int
    blend_end_steps: int
    latency_s: float
    q_new: np.ndarray        # the chunk on the plan grid (steps 0..n-1)
    q_ref: np.ndarray        # blended reference on the same steps
    eps_bound: np.ndarray    # |eps| bound per step and joint (0 on the frozen window)
    eps: np.ndarray          # applied perturbation per step and joint
    smooth: Optional[SmoothResult]
    ramp: bool = False

    @property
    def max_abs_eps(self) -> np.ndarray:
        """Return the largest |eps| per joint."""
        return np.max(np.abs(self.eps), axis=0)


class LatencyEstimator:
    """A high percentile of recent chunk latencies, leaving the cold-start inference out."""

    def __init__(self, initial_s: float, window: int, percentile: float):
        self.initial_s = initial_s
        self._percentile = percentile
        self._samples: Deque[float] = deque(maxlen=window)
        self._seen_first = False
        self._estimate_s: Optional[float] = None   # cached: read every tick, changes per chunk
        self.last_s: Optional[float] = None

    def add(self, latency_s: float) -> None:
        """Record one arrival latency (t_arrival - t_observation)."""
        self.last_s = latency_s
        if not self._seen_first:
            # The first inference warms caches and GPU kernels: often several times slower.
            self._seen_first = True
            return
        self._samples.append(latency_s)
        self._estimate_s = None

    @property
    def percentile(self) -> float:
        """Return the percentile of the window that is the estimate (fixed; see reconfigured)."""
        return self._percentile

    @property
    def estimate_s(self) -> float:
        """Return the latency the scheduler plans with."""
        if not self._samples:
            return self.initial_s
        if self._estimate_s is None:
            self._estimate_s = float(np.percentile(self._samples, self._percentile))
        return self._estimate_s

    def reconfigured(self, initial_s: float, window: int,
                     percentile: float) -> 'LatencyEstimator':
        """Return an estimator with new settings that keeps what was measured so far."""
        estimator = LatencyEstimator(initial_s, window, percentile)
        estimator._samples.extend(self._samples)
        estimator._seen_first = self._seen_first
        estimator.last_s = self.last_s
        return estimator

    @property
    def num_samples(self) -> int:
        """Return the number of latencies in the window."""
        return len(self._samples)


def _smoother_for(config: LipoConfig) -> JerkSmoother:
    return JerkSmoother(time_limit_s=config.solver_time_limit_s,
                        max_rounds=config.qp_max_rounds)


def _discrete_braking_speed(distance: np.ndarray, acceleration: np.ndarray,
                            dt: float) -> np.ndarray:
    """
    Return the fastest speed v that still stops within ``distance`` braking by a dt per step.

    The steps then move v dt, (v - a dt) dt, ... while positive: with n = floor(v / (a dt))
    that is dt ((n + 1) v - a dt n (n + 1) / 2), linear in v for each n, so the largest v is
    exact. (The continuous sqrt(2 a d) overshot a held target: 0.416 for 0.4 rad, and the
    position clip then stopped the joint in one step, -6.2 vs 5 rad/s^2; v^2 / 2a + v dt / 2
    still overshot by up to a dt^2 / 8 between multiples of a dt, found by review.)
    """
    step = acceleration * dt
    n = np.floor(0.5 * (np.sqrt(1.0 + 8.0 * distance / (step * dt)) - 1.0))
    # Float rounding of the square root may put n one too high: the distance at v = n a dt
    # (a dt^2 n (n + 1) / 2) must not exceed the room.
    n = np.where(0.5 * step * dt * n * (n + 1.0) > distance, n - 1.0, n)
    speed = (distance / dt + 0.5 * step * n * (n + 1.0)) / (n + 1.0)
    return np.minimum(speed, (n + 1.0) * step)


class Timeline:
    """Holds the executing plan and turns chunks into new plans (see module docstring)."""

    def __init__(self, config: LipoConfig, smoother: Optional[JerkSmoother] = None):
        self._config = config
        self._smoother = smoother or _smoother_for(config)
        self.latency = LatencyEstimator(config.initial_latency_s, config.latency_window,
                                        config.latency_percentile)
        self.smoothing_enabled = True
        self._plan: Optional[Plan] = None
        self._anchor_s = 0.0
        self._plan_grid_index = 0
        self._origin_s = 0.0
        self._last_obs_s: Optional[float] = None
        self._request_time_s: Optional[float] = None
        self._operator_hold = False
        self._starved_plan_sequence = -1
        self._sequence = 0
        self._last_handoff_s = 0.0
        self.starvation_events = 0
        self.task_space: Optional[TaskSpaceBound] = None

    # ----------------------------------------------------------------------------- state
    @property
    def config(self) -> LipoConfig:
        """Return the configuration in force."""
        return self._config

    @property
    def plan(self) -> Plan:
        """Return the plan the arm follows now."""
        if self._plan is None:
            raise RuntimeError('Timeline.reset(t, q) must be called before use')
        return self._plan

    @property
    def started(self) -> bool:
        """Return True once reset() gave the timeline a starting state."""
        return self._plan is not None

    @property
    def holding(self) -> bool:
        """Return True while the operator hold is on."""
        return self._operator_hold

    def set_config(self, config: LipoConfig) -> None:
        """Swap the configuration; the running plan is kept, new chunks use the new values."""
        if config.joint_names != self._config.joint_names:
            raise ValueError('joint_names cannot change at runtime')
        if (config.solver_time_limit_s, config.qp_max_rounds) != (
                self._config.solver_time_limit_s, self._config.qp_max_rounds):
            self._smoother = _smoother_for(config)
        if (config.latency_window, config.latency_percentile, config.initial_latency_s) != (
                self._config.latency_window, self._config.latency_percentile,
                self._config.initial_latency_s):
            self.latency = self.latency.reconfigured(config.initial_latency_s,
                                                     config.latency_window,
                                                     config.latency_percentile)
        self._config = config

    def reset(self, t: float, q) -> Plan:
        """
        Start (or restart) at the measured position q from time t, holding there.

        A q outside the position limits is where the arm is, so the plan starts there (no
        jump) and ramps inside with bounded velocity and acceleration (source 'ramp').
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (self._config.num_joints,) or not np.all(np.isfinite(q)):
            raise ValueError(f'reset position must be {self._config.num_joints} finite values, '
                             f'got {q}')
        self._anchor_s = float(t)
        self._plan_grid_index = 0
        self._origin_s = float(t)
        self._last_obs_s = None
        self._request_time_s = None
        lower, upper = self._config.position_limits()
        inside = q if lower is None else np.clip(q, lower, upper)
        if np.array_equal(inside, q):
            self._plan = Plan.hold(t, self._config.action_period_s, q,
                                   sequence=self._next_sequence())
        else:
            history = np.repeat(q[None, :], HISTORY_STEPS, axis=0)
            self._plan = self._ramp_plan(float(t), history, q, inside,
                                         self._ramp_steps(inside - q))
        self._prepare_solver()
        return self._plan

    # ------------------------------------------------------------ rate-bounded stops, ramps
    def stop_limits(self) -> RateLimits:
        """
        Return the bounds of every stop tail: the configured rate limits.

        With no acceleration limit the tail decelerates at most at
        DEFAULT_STOP_ACCELERATION_RAD_S2; with no velocity limit its speed is not checked (a
        stop only slows down what the plan did).
        """
        config = self._config
        velocity = (None if config.velocity_limit_rad_s is None
                    else config.array('velocity_limit_rad_s'))
        acceleration = (np.full(config.num_joints, DEFAULT_STOP_ACCELERATION_RAD_S2)
                        if config.acceleration_limit_rad_s2 is None
                        else config.array('acceleration_limit_rad_s2'))
        if config.acceleration_limit_rad_s2 is None:
            # Pass-through joints (a gripper) follow their chunk's steps unsmoothed; without a
            # configured limit their steps must not stretch the arm's stop to seconds.
            acceleration = np.where(config.smoothed_joint_mask, acceleration, np.inf)
        return RateLimits(config.action_period_s, velocity, acceleration)

    def _stop_tail(self, positions: np.ndarray) -> np.ndarray:
        """Return the rate-bounded stop tail after ``positions`` (module plan.py)."""
        config = self._config
        return stop_tail(positions, config.stop_tail_steps, *config.position_limits(),
                         limits=self.stop_limits())

    def ramp_limits(self):
        """Return the per-joint (velocity, acceleration) bounds of ramps."""
        config = self._config
        velocity = np.full(config.num_joints, config.startup_max_velocity_rad_s)
        acceleration = np.full(config.num_joints, config.startup_max_acceleration_rad_s2)
        if config.velocity_limit_rad_s is not None:
            velocity = np.minimum(velocity, config.array('velocity_limit_rad_s'))
        if config.acceleration_limit_rad_s2 is not None:
            acceleration = np.minimum(acceleration, config.array('acceleration_limit_rad_s2'))
        return velocity, acceleration

    def _bypass_reference(self, history: np.ndarray, q_past: np.ndarray, q_new: np.ndarray,
                          delay: int) -> np.ndarray:
        """
        Return the raw chunk after the frozen window, within the position and rate limits.

        Bypass skips the blend and the QP, not the envelope: with velocity / acceleration
        limits the chunk is tracked by a rate limiter that brakes in time (it never asks for
        more than the acceleration limit to stop at the target).
        """
        q_ref = q_new.copy()
        q_ref[:delay + 1] = q_past[:delay + 1]
        lower, upper = self._config.position_limits()
        if lower is not None:
            q_ref[delay + 1:] = np.clip(q_ref[delay + 1:], lower, upper)
        return self._track_within_rate_limits(history, q_ref, delay)

    def _track_within_rate_limits(self, history: np.ndarray, q_ref: np.ndarray,
                                  delay: int) -> np.ndarray:
        """
        Return q_ref after its frozen steps 0..delay tracked within the rate limits.

        A rate limiter that brakes in time (it never asks for more than the acceleration
        limit to stop at the target), on BYPASS_*_MARGIN of the limits (the 400 Hz spline
        through its bang-bang samples overshoots their differences). Without rate limits
        q_ref itself.
        """
        config = self._config
        if config.velocity_limit_rad_s is None and config.acceleration_limit_rad_s2 is None:
            return q_ref
        dt = config.action_period_s
        velocity_limit = BYPASS_VELOCITY_MARGIN * (
            np.inf if config.velocity_limit_rad_s is None
            else config.array('velocity_limit_rad_s'))
        acceleration_limit = BYPASS_ACCELERATION_MARGIN * (
            np.inf if config.acceleration_limit_rad_s2 is None
            else config.array('acceleration_limit_rad_s2'))
        num_joints = q_ref.shape[1]
        velocity_limit = np.broadcast_to(velocity_limit, (num_joints,))
        acceleration_limit = np.broadcast_to(acceleration_limit, (num_joints,))
        braked = np.isfinite(acceleration_limit)
        x = np.vstack([history, q_ref])
        for row in range(HISTORY_STEPS + delay + 1, x.shape[0]):
            previous_velocity = (x[row - 1] - x[row - 2]) / dt
            error = x[row] - x[row - 1]
            distance = np.abs(error)
            brake = np.where(braked, _discrete_braking_speed(
                distance, np.where(braked, acceleration_limit, 1.0), dt), np.inf)
            wanted = np.sign(error) * np.minimum(np.minimum(distance / dt, velocity_limit),
                                                 brake)
            velocity = np.clip(wanted, previous_velocity - acceleration_limit * dt,
                               previous_velocity + acceleration_limit * dt)
            x[row] = x[row - 1] + np.clip(velocity, -velocity_limit, velocity_limit) * dt
        return x[HISTORY_STEPS:]

    def _ramp_steps(self, distance: np.ndarray) -> int:
        """Return the samples of the minimum-jerk ramp over ``distance`` (at least four)."""
        duration = ramp_duration_s(distance, *self.ramp_limits())
        return max(int(math.ceil(duration / self._config.action_period_s)) + 1, 4)

    def _ramp_plan(self, start_s: float, history: np.ndarray, start: np.ndarray,
                   target: np.ndarray, num_steps: int) -> Plan:
        ramp = minimum_jerk_ramp(start, target, num_steps)
        lower, upper = self._config.position_limits()
        if lower is not None:
            # Toward a target inside the limits the path only leaves them where it started.
            ramp[1:] = np.clip(ramp[1:], np.minimum(lower, ramp[0]), np.maximum(upper, ramp[0]))
        samples = np.vstack([history, ramp, np.repeat(ramp[-1:], 2, axis=0)])
        return Plan(start_time_s=start_s, dt_s=self._config.action_period_s, samples=samples,
                    motion_steps=num_steps, frozen_steps=1, source='ramp',
                    sequence=self._next_sequence())

    def _prepare_solver(self) -> None:
        """Set up the QP for the shapes the first chunks will have (setup is the slow part)."""
        config = self._config
        joints = int(np.count_nonzero(config.smoothed_joint_mask))
        for steps in (config.chunk_length_steps, config.chunk_length_steps - 1):
            for delay in range(config.delay_steps, config.delay_steps + STARTUP_PREPARED_DELAYS):
                if delay + config.min_blend_steps <= steps - 2:
                    self._smoother.prepare(HISTORY_STEPS + steps, HISTORY_STEPS + delay + 1,
                                           joints, self._rate_limit_orders())

    def _rate_limit_orders(self) -> tuple:
        """Return the difference orders the QP limits (1 velocity, 2 acceleration), if any."""
        config = self._config
        return tuple(order for order, limit in ((1, config.velocity_limit_rad_s),
                                                (2, config.acceleration_limit_rad_s2))
                     if limit is not None)

    def _next_sequence(self) -> int:
        self._sequence += 1
        return self._sequence

    def _grid_time(self, index: int) -> float:
        return self._anchor_s + index * self._config.action_period_s

    def _commit_step(self, t: float, handoff_s: float = 0.0) -> int:
        """
        Return the last step of the current plan that a plan made at t can no longer change.

        The new plan reaches the interpolator within max(commit_lookahead_s, handoff_s) of t;
        it has sampled (and sent ahead by command_lead_s) everything before that and switches
        there (core/follower.py). This is the first knot at or after that time.
        """
        return self._commit_step_after(t + self._commit_horizon_s(handoff_s)
                                       - self.plan.start_time_s)

    def _commit_horizon_s(self, handoff_s: float) -> float:
        config = self._config
        return max(config.commit_lookahead_s, handoff_s) + config.command_lead_s

    def _commit_step_after(self, elapsed_s: float) -> int:
        """Return the first step whose time is at or after ``elapsed_s`` from a plan's start."""
        return int(math.ceil(elapsed_s / self._config.action_period_s - GRID_TOLERANCE_S))

    def blend_zone(self, delay: int, num_steps: int) -> int:
        """
        Return the blend end b' for a delay window of ``delay`` steps in a num_steps chunk.

        The blend keeps its configured length (blend_end_steps - delay_steps) when the measured
        window grows past delay_steps: it moves with the window. Only a chunk too short to hold
        it gets a shorter blend, down to min_blend_steps; shorter than that raises
        StaleChunkError. (With b fixed while d grows the blend shrank exactly when latency is
        high: 24-27 % rougher than the paper's fixed window on real ACT data at L = 5 steps.)
        """
        config = self._config
        blend_end = delay + config.blend_end_steps - config.delay_steps
        last_usable = num_steps - 2
        if blend_end > last_usable:
            blend_end = max(last_usable, delay + config.min_blend_steps)
        if blend_end > last_usable:
            raise StaleChunkError(
                f'the delay window ({delay} steps) and the shortest blend '
                f'({self._config.min_blend_steps} steps) reach step {blend_end} of a '
                f'{num_steps}-step chunk: no usable part is left')
        return blend_end

    def transition_limits(self):
        """
        Return the per-joint (velocity, acceleration) bounds of the blend into a chunk.

        transition_max_* capped by the configured rate limits. Pass-through joints (a gripper)
        follow their chunk's steps; without a configured limit they do not lengthen the blend.
        """
        config = self._config
        velocity = np.full(config.num_joints, config.transition_max_velocity_rad_s)
        acceleration = np.full(config.num_joints, config.transition_max_acceleration_rad_s2)
        mask = config.smoothed_joint_mask
        if config.velocity_limit_rad_s is None:
            velocity = np.where(mask, velocity, np.inf)
        else:
            velocity = np.minimum(velocity, config.array('velocity_limit_rad_s'))
        if config.acceleration_limit_rad_s2 is None:
            acceleration = np.where(mask, acceleration, np.inf)
        else:
            acceleration = np.minimum(acceleration, config.array('acceleration_limit_rad_s2'))
        return velocity, acceleration

    def _transition_blend_end(self, delay: int, blend_end: int, num_steps: int,
                              gaps: np.ndarray) -> Optional[int]:
        """
        Return a blend end whose zone closes ``gaps`` within the transition limits, or None.

        The zone is sized as a minimum-jerk move over the gap (ramp_duration_s: peak velocity
        1.875 D / T, acceleration 5.77 D / T^2, 0.9 margin); the linear blend smoothed by the
        QP stays below that (test_core_transition). The configured zone is kept when it is long
        enough; a zone longer than the chunk leaves (num_steps - 2) gives None.
        """
        duration_s = ramp_duration_s(gaps, *self.transition_limits())
        zone = int(math.ceil(duration_s / self._config.action_period_s - GRID_TOLERANCE_S))
        wanted = max(blend_end, delay + zone)
        return wanted if wanted <= num_steps - 2 else None

    def state_at(self, t: float) -> str:
        """Describe what the arm is doing at time t."""
        plan = self.plan
        if self._operator_hold:
            return STATE_HOLDING
        if plan.source == 'hold' or t >= plan.rest_time_s:
            return STATE_WAITING
        if plan.source == 'ramp':
            return STATE_RAMPING
        if plan.source == 'stop' or t > plan.motion_end_time_s:
            return STATE_STOPPING
        return STATE_MOVING

    # ------------------------------------------------------------------------------ tick
    def tick(self, t: float) -> TickResult:
        """Advance to time t: which step executes, and whether to request the next chunk."""
        config = self._config
        plan = self.plan
        step = int(math.floor(plan.step_at(t) + GRID_TOLERANCE_S))
        state = self.state_at(t)
        self._prepare_next_shapes()

        starvation_started = False
        if (plan.source == 'chunk' and t > plan.motion_end_time_s
                and self._starved_plan_sequence != plan.sequence):
            self._starved_plan_sequence = plan.sequence
            self.starvation_events += 1
            starvation_started = True

        request = False
        outstanding = (self._request_time_s is not None
                       and t - self._request_time_s < config.request_timeout_s)
        if not self._operator_hold and not outstanding:
            if state in (STATE_WAITING, STATE_STOPPING):
                request = True
            elif state == STATE_RAMPING:
                request = plan.motion_end_time_s - t <= (self.latency.estimate_s
                                                         + config.request_margin_s)
            else:
                # Counted from the observation the plan was inferred from, not from the grid
                # start it was snapped to, so the closed-loop period does not creep by a step.
                steps_run = (t - self._last_obs_s) / config.action_period_s
                lead_s = (self.latency.estimate_s + config.blend_end_steps
                          * config.action_period_s + config.request_margin_s)
                request = (steps_run >= config.execution_horizon_steps - GRID_TOLERANCE_S
                           or plan.motion_end_time_s - t <= lead_s)
        if request:
            self._request_time_s = t
        return TickResult(step=step, state=state, request_chunk=request,
                          starvation_started=starvation_started)

    def _prepare_next_shapes(self) -> None:
        """
        Set up the QP for the shapes the next chunk can have, outside the chunk path.

        reset() prepares the delays of a fast policy; a slower one (or a latency that grew)
        needs longer delay windows, whose OSQP set-up, paid inside on_chunk, costs about the
        whole time budget (the demo's first chunk: 24 ms, a fallback to eps = 0). Every delay
        the last latency and the estimate can give, one step either side for jitter and the
        grid phase, is set up here; shapes already set up cost a dictionary look-up.
        """
        prepare = getattr(self._smoother, 'prepare', None)
        if prepare is None:
            return
        config = self._config
        latencies = [self.latency.estimate_s]
        if self.latency.last_s is not None:
            latencies.append(self.latency.last_s)
        horizon = self._commit_horizon_s(self._last_handoff_s)
        # The chunk's grid start lies up to one step after its observation.
        lowest = self._commit_step_after(min(latencies) + horizon) - 1
        highest = self._commit_step_after(max(latencies) + horizon) + 1
        delays = range(max(config.delay_steps, lowest), max(config.delay_steps, highest) + 1)
        joints = int(np.count_nonzero(config.smoothed_joint_mask))
        orders = self._rate_limit_orders()
        # On the grid the chunk keeps its length; resampled onto it, it loses one step.
        shapes = [(HISTORY_STEPS + steps, HISTORY_STEPS + delay + 1) for delay in delays
                  for steps in (config.chunk_length_steps, config.chunk_length_steps - 1)
                  if delay + config.min_blend_steps <= steps - 2]
        reserve = getattr(self._smoother, 'reserve_shapes', None)
        if reserve is not None:
            # All of them must fit in the smoother's cache at once, or the LRU evicts each one
            # before the next tick asks for it again and every tick sets all of them up
            # (review Q3: 36-44 set-ups, 33-42 ms of CPU per tick from 9 delays on).
            reserve(len(shapes) * (2 if orders else 1) + MAX_CACHED_SHAPES)
        for num_rows, free_from in shapes:
            prepare(num_rows, free_from, joints, orders)

    # ---------------------------------------------------------------------- operator hold
    def hold(self, t: float) -> Plan:
        """Bring the arm smoothly to rest from what is already committed; ignore chunks."""
        config = self._config
        self._operator_hold = True
        self._request_time_s = None
        self._plan = self.plan.stopped_at(self._commit_step(t) + SWITCH_SUPPORT_STEPS,
                                          config.stop_tail_steps,
                                          *config.position_limits(),
                                          sequence=self._next_sequence(),
                                          limits=self.stop_limits())
        return self._plan

    def resume(self, t: float) -> None:
        """Accept chunks again; the next tick requests one. Without a hold, nothing changes."""
        if not self._operator_hold:
            # Moving the origin would turn the chunk in flight into a stale one.
            return
        self._operator_hold = False
        self._origin_s = float(t)
        self._request_time_s = None

    # ----------------------------------------------------------------------------- chunks
    def on_chunk(self, t_arrival: float, chunk: Chunk, handoff_s: float = 0.0) -> ChunkOutcome:
        """
        Turn a validated chunk that arrived at t_arrival into the new plan.

        Raises a ChunkError subclass (the running plan is kept) when the chunk cannot be used.
        A rejected chunk that answers the outstanding request frees it, so the next tick asks
        again at once instead of waiting for request_timeout_s with the plan running out.
        ``handoff_s`` is the caller's estimate of how long until the interpolator switches to
        the new plan (its measured processing time); the frozen window covers
        max(commit_lookahead_s, handoff_s), so a slow machine freezes more, never too little.
        """
        self._last_handoff_s = float(handoff_s)
        try:
            return self._plan_from_chunk(t_arrival, chunk, handoff_s)
        except ChunkError as error:
            answers_request = (self._request_time_s is not None and chunk.obs_time_s
                               >= self._request_time_s - self._config.action_period_s)
            if answers_request and not isinstance(error, HoldingError):
                self._request_time_s = None
            raise

    def _plan_from_chunk(self, t_arrival: float, chunk: Chunk,
                         handoff_s: float) -> ChunkOutcome:
        config = self._config
        plan = self.plan
        dt = config.action_period_s
        t_obs = chunk.obs_time_s
        if self._operator_hold:
            raise HoldingError('operator hold is on; call resume to accept chunks')
        if t_obs > t_arrival + config.max_future_stamp_s:
            raise FutureChunkError(
                f'observation stamp {t_obs - t_arrival:.3f} s in the future '
                f'(tolerance {config.max_future_stamp_s:.3f} s): clocks out of sync?')
        if self._last_obs_s is not None and t_obs <= self._last_obs_s:
            raise OutOfOrderChunkError(
                f'observation {t_obs:.4f} s is not newer than the last accepted '
                f'{self._last_obs_s:.4f} s')
        if t_obs < self._origin_s - dt:
            raise StaleChunkError(
                f'observation {t_obs:.4f} s is older than the running plan '
                f'(origin {self._origin_s:.4f} s)')

        grid_index = int(math.ceil((t_obs - self._anchor_s) / dt - GRID_TOLERANCE_S / dt))
        start_s = self._grid_time(grid_index)
        q_new = self._chunk_on_grid(chunk, start_s - t_obs)
        num_steps = q_new.shape[0]
        latency_s = t_arrival - t_obs

        shift = grid_index - self._plan_grid_index
        committed = self._commit_step_after(t_arrival + self._commit_horizon_s(handoff_s)
                                            - start_s)
        delay = max(config.delay_steps, committed + SWITCH_SUPPORT_STEPS)
        try:
            blend_end = self.blend_zone(delay, num_steps)
        except StaleChunkError as error:
            raise StaleChunkError(f'latency {latency_s:.3f} s: {error}') from None

        past = plan.positions_at_steps(shift - HISTORY_STEPS, HISTORY_STEPS + blend_end + 1)
        history, q_past = past[:HISTORY_STEPS], past[HISTORY_STEPS:]

        at_rest = t_arrival >= plan.rest_time_s
        gaps = np.abs(q_new[delay + 1] - q_past[delay + 1])
        gap = float(np.max(gaps))
        if gap > config.max_chunk_jump_rad:
            if at_rest:
                return self._startup_ramp(t_arrival, t_obs, grid_index, q_new, latency_s)
            raise ChunkJumpError(
                f'first usable action is {gap:.3f} rad from the plan (limit '
                f'{config.max_chunk_jump_rad:.3f} rad)')
        transition_end = self._transition_blend_end(delay, blend_end, num_steps, gaps)
        if transition_end is None:
            if at_rest:
                return self._startup_ramp(t_arrival, t_obs, grid_index, q_new, latency_s)
            raise ChunkJumpError(
                f'first usable action is {gap:.3f} rad from the plan: blending it within '
                f'the transition limits needs more than the {num_steps - 2 - delay} steps '
                f'the chunk leaves after the delay window')
        if transition_end > blend_end:
            blend_end = transition_end
            past = plan.positions_at_steps(shift - HISTORY_STEPS, HISTORY_STEPS + blend_end + 1)
            history, q_past = past[:HISTORY_STEPS], past[HISTORY_STEPS:]

        lower, upper = self._config.position_limits()
        if self.smoothing_enabled:
            q_ref = build_reference(q_past, q_new, delay, blend_end)
        else:
            # Bypass for A/B comparison: the raw chunk after the frozen window, no blend, no QP.
            q_ref = self._bypass_reference(history, q_past, q_new, delay)
        if lower is not None:
            q_ref[delay + 1:] = np.clip(q_ref[delay + 1:], lower, upper)

        eps_bound = np.zeros_like(q_ref)
        eps_bound[delay + 1:blend_end + 1] = config.array('eps_blend_rad')
        eps_bound[blend_end + 1:] = config.array('eps_path_rad')
        eps_bound[:, ~config.smoothed_joint_mask] = 0.0
        if self.task_space is not None and config.task_space_tolerance_mm > 0:
            eps_bound = self.task_space.limit_eps_bound(
                q_ref, eps_bound, config.task_space_tolerance_mm / MM_PER_M)

        eps = np.zeros_like(q_ref)
        smooth = None
        if self.smoothing_enabled:
            smooth, eps = self._smooth(history, q_ref, delay, eps_bound, lower, upper)
        positions = q_ref + eps
        positions[:delay + 1] = q_past[:delay + 1]
        if smooth is not None and smooth.status == RATE_LIMITS_DROPPED:
            # No eps within the box meets the rate limits (a chunk faster than them, or an
            # outlier sample: one 0.3 rad off gave 535 rad/s^2 at 400 Hz with 20 configured,
            # issue 13): the limits come first, the plan tracks the smoothed chunk within
            # them (lagging it where it is faster; its eps bounds may not hold there). Only
            # the joints that lost their limits in the QP (the others' hold there) and the
            # pass-through joints, as before.
            tracked = self._track_within_rate_limits(history, positions, delay)
            joints = ~config.smoothed_joint_mask
            joints[config.smoothed_joint_mask] = (True if smooth.rate_limits_dropped is None
                                                  else smooth.rate_limits_dropped)
            positions[:, joints] = tracked[:, joints]
            eps = positions - q_ref

        samples = np.vstack([history, positions,
                             self._stop_tail(positions)])
        new_plan = Plan(start_time_s=start_s, dt_s=dt, samples=samples, motion_steps=num_steps,
                        frozen_steps=delay + 1, source='chunk', sequence=self._next_sequence())
        self._accept(new_plan, grid_index, t_obs, latency_s)
        return ChunkOutcome(plan=new_plan, delay_steps=delay, blend_end_steps=blend_end,
                            latency_s=latency_s, q_new=q_new, q_ref=q_ref, eps_bound=eps_bound,
                            eps=eps, smooth=smooth)

    def _smooth(self, history, q_ref, delay, eps_bound, lower, upper):
        mask = self._config.smoothed_joint_mask
        x_ref = np.vstack([history, q_ref])
        bound = np.vstack([np.zeros((HISTORY_STEPS, q_ref.shape[1])), eps_bound])
        every_joint = not self._config.passthrough_joints
        if not every_joint:    # (indexing with an all-true mask would only copy)
            x_ref, bound = x_ref[:, mask], bound[:, mask]
            if lower is not None:
                lower, upper = lower[mask], upper[mask]
        eps_lower, eps_upper = -bound, bound
        if lower is not None:
            # Joint limits tighten the box; q_ref is inside the limits, so 0 stays feasible.
            eps_lower = np.maximum(eps_lower, lower - x_ref)
            eps_upper = np.minimum(eps_upper, upper - x_ref)
            eps_lower = np.minimum(eps_lower, 0.0)
            eps_upper = np.maximum(eps_upper, 0.0)
        config = self._config
        free_from = HISTORY_STEPS + delay + 1
        if config.velocity_limit_rad_s is None and config.acceleration_limit_rad_s2 is None:
            result = self._smoother.solve(x_ref, free_from, eps_lower, eps_upper)
        else:
            dt = config.action_period_s
            step = (None if config.velocity_limit_rad_s is None
                    else QP_VELOCITY_MARGIN * config.array('velocity_limit_rad_s')[mask] * dt)
            second = (None if config.acceleration_limit_rad_s2 is None
                      else QP_ACCELERATION_MARGIN
                      * config.array('acceleration_limit_rad_s2')[mask] * dt * dt)
            result = self._smoother.solve_rate_limited(x_ref, free_from, eps_lower, eps_upper,
                                                       step, second)
        if every_joint:
            return result, result.eps[HISTORY_STEPS:]
        eps = np.zeros_like(q_ref)
        eps[:, mask] = result.eps[HISTORY_STEPS:]
        return result, eps

    def _chunk_on_grid(self, chunk: Chunk, offset_s: float) -> np.ndarray:
        """
        Return the chunk's targets at start + i * dt, where start = obs time + offset_s.

        Off the grid the chunk is resampled by ``core.resample.resample_by_fraction``: the cubic,
        limited so that steps and pass-through joints get no values outside those sent.
        """
        if offset_s <= GRID_TOLERANCE_S:
            return np.array(chunk.positions)
        return resample_by_fraction(chunk.positions, offset_s / chunk.dt_s)

    def _accept(self, plan: Plan, grid_index: int, t_obs: float, latency_s: float) -> None:
        self._plan = plan
        self._plan_grid_index = grid_index
        self._last_obs_s = t_obs
        self._request_time_s = None
        self.latency.add(latency_s)

    def _startup_ramp(self, t_arrival, t_obs, grid_index, q_new, latency_s) -> ChunkOutcome:
        """
        Move from rest to the chunk's first action, velocity- and acceleration-bounded.

        The chunk's timing cannot be honoured from this far away; the arm goes to where the
        policy wants to start and a fresh chunk (inferred near the arm) continues from there.
        Only at rest (start-up, after a hold or a starvation stop), and only up to
        max_ramp_distance_rad and max_ramp_duration_s: farther is a reject, so a plan stays
        short and its spline cheap (450 steps at the defaults).
        """
        config = self._config
        plan = self.plan
        start_index = max(grid_index, self._plan_grid_index
                          + self._commit_step(t_arrival))
        shift = start_index - self._plan_grid_index
        past = plan.positions_at_steps(shift - HISTORY_STEPS, HISTORY_STEPS + 1)
        start_q = past[-1]
        target = q_new[0]
        distance = float(np.max(np.abs(target - start_q)))
        if distance > config.max_ramp_distance_rad:
            raise RampTooFarError(
                f'at rest, the chunk starts {distance:.3f} rad from the arm: farther than a '
                f'ramp may go (max_ramp_distance_rad {config.max_ramp_distance_rad:g})')
        duration_s = ramp_duration_s(target - start_q, *self.ramp_limits())
        if duration_s > config.max_ramp_duration_s:
            raise RampTooLongError(
                f'the rate-bounded ramp to the chunk would take {duration_s:.1f} s '
                f'(max_ramp_duration_s {config.max_ramp_duration_s:g})')
        new_plan = self._ramp_plan(self._grid_time(start_index), past[:HISTORY_STEPS], start_q,
                                   target, self._ramp_steps(target - start_q))
        self._accept(new_plan, start_index, t_obs, latency_s)
        self._origin_s = new_plan.start_time_s
        ramp = np.array(new_plan.steps[:new_plan.motion_steps])
        zeros = np.zeros_like(ramp)
        return ChunkOutcome(plan=new_plan, delay_steps=0, blend_end_steps=0,
                            latency_s=latency_s, q_new=q_new, q_ref=ramp, eps_bound=zeros,
                            eps=zeros, smooth=None, ramp=True)
