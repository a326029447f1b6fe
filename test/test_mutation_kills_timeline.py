"""
Timeline behaviours the mutation run of core/timeline.py found untested (docs/testing.md).

Each test checks what the timing model (shared/timing-model.md) or a documented contract of
core/timeline.py promises: the bypass rate limiter (fractions of the limits, braking in time,
position limits, the frozen window kept), the start-up ramp (where it starts and goes, its
bounds, requests while it runs, what follows it), the operator hold, the request rules at
their exact boundaries, starvation counting, the configuration swap and the latency
estimator's reconfiguration, and the QP shapes prepared ahead of the chunk path.

From the 89b0a24 run (docs/mutation_survivors.md): the state before reset and the hold flag,
reset's check, the latency window, whole-step windows and transition zones, a configured blend
shorter than the minimum, a ramp's rest, the smoother's cache reservation, and the exact
boundaries of the future-stamp and staleness checks.
"""

import math

from lipo_ros.core import chunk as chunk_errors
from lipo_ros.core.chunk import validate_chunk
from lipo_ros.core.config import LipoConfig
from lipo_ros.core.qp import HISTORY_STEPS, JerkSmoother
from lipo_ros.core.spline import QuinticSpline
from lipo_ros.core.timeline import _discrete_braking_speed
from lipo_ros.core.timeline import (BYPASS_ACCELERATION_MARGIN, BYPASS_VELOCITY_MARGIN,
                                    LatencyEstimator, QP_ACCELERATION_MARGIN, STATE_RAMPING,
                                    STATE_WAITING,
                                    SWITCH_SUPPORT_STEPS, Timeline)
import numpy as np
import pytest

JOINTS = ('j1', 'j2', 'j3')
DT = 1.0 / 30.0
ROUNDING = 1e-9


def rates(samples):
    """Return the per-step |velocity| and |acceleration| of 30 Hz samples, (N-1, J), (N-2, J)."""
    samples = np.asarray(samples)
    return (np.abs(np.diff(samples, axis=0)) / DT,
            np.abs(np.diff(samples, n=2, axis=0)) / DT ** 2)


def assert_400_hz_within(plan, velocity, acceleration):
    """Assert the plan's 400 Hz spline within the rates (to ROUNDING); return its qd, qdd."""
    spline = QuinticSpline.through_samples(plan.start_time_s - HISTORY_STEPS * DT, DT,
                                           plan.samples)
    _, qd, qdd = spline.evaluate_many(np.arange(spline.start_time_s, spline.end_time_s,
                                                1.0 / 400.0))
    assert np.all(np.abs(qd) <= velocity + ROUNDING)
    assert np.all(np.abs(qdd) <= acceleration + ROUNDING)
    return qd, qdd


def line_chunk(t_obs, start, velocity, steps=50):
    """Return chunk positions moving from ``start`` at ``velocity`` rad/s from t_obs on."""
    return np.asarray(start) + np.outer(np.arange(steps) * DT, velocity)


# --------------------------------------------------------------------------------- bypass
def bypass_timeline(**limits):
    """Return a bypass timeline at rest at zero."""
    config = LipoConfig(joint_names=JOINTS, **limits)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    timeline.smoothing_enabled = False
    return timeline, config


def test_bypass_tracks_an_offset_within_its_fractions_of_the_limits():
    # Module docstring: bypass tracks the raw chunk with at most BYPASS_*_MARGIN of the
    # limits on its samples. (Both limits: with one alone bypass raises 'plan samples must
    # be finite' or a numpy shape error, defects reported with the mutation run.)
    timeline, config = bypass_timeline(velocity_limit_rad_s=0.5, acceleration_limit_rad_s2=6.0)
    chunk = np.zeros((50, 3))
    chunk[:, 0] = 0.3
    chunk[:, 1] = -0.2
    outcome = timeline.on_chunk(0.05, validate_chunk(chunk, 0.0, config))
    assert outcome.smooth is None
    speed, accel = rates(outcome.plan.samples[:HISTORY_STEPS + outcome.plan.motion_steps])
    assert np.all(speed <= BYPASS_VELOCITY_MARGIN * 0.5 + ROUNDING)
    assert np.all(accel <= BYPASS_ACCELERATION_MARGIN * 6.0 + ROUNDING)
    # A tracker, not a crawl: it arrives where the chunk is.
    np.testing.assert_allclose(outcome.plan.steps[outcome.plan.motion_steps - 1],
                               chunk[-1], rtol=0, atol=1e-6)


def moving_bypass(speed, velocity_limit=1.0, acceleration_limit=10.0, limits=None):
    """
    Return (timeline, config, plan): a smoothed plan moving at ``speed`` on joint 0, then bypass.

    The moving plan is made with smoothing on and twice the velocity limit (a plan the QP
    could not make within the bypass's own limits: from rest with the chunk's latency it
    has to catch up faster than the chunk, and the QP keeps 0.9 of the limit); then the
    configuration with ``velocity_limit`` is swapped in and the next chunk is turned into a
    plan with smoothing off.
    """
    def make_config(velocity):
        return LipoConfig(joint_names=JOINTS, velocity_limit_rad_s=velocity,
                          acceleration_limit_rad_s2=acceleration_limit,
                          solver_time_limit_s=1.0, **(limits or {}))

    config = make_config(velocity_limit)
    timeline = Timeline(make_config(2.0 * velocity_limit))
    timeline.reset(0.0, np.zeros(3))
    first = line_chunk(0.0, np.zeros(3), [speed, -speed, 0.0])
    timeline.on_chunk(0.05, validate_chunk(first, 0.0, config))
    timeline.set_config(config)
    timeline.smoothing_enabled = False
    return timeline, config, timeline.plan


def test_bypass_from_a_moving_arm_reverses_within_the_acceleration_limit():
    # The arm moves up at 0.6 rad/s; the chunk wants it back at 0.3 rad: the tracker brakes
    # at the acceleration margin, never in one step, and keeps the frozen window.
    timeline, config, before = moving_bypass(0.6)
    t_obs = 20 * DT
    position_now = before.positions_at_steps(20, 1)[0]
    chunk = np.tile([0.3, -0.3, 0.0], (50, 1))      # joint 1 (moving down) the mirror image
    outcome = timeline.on_chunk(t_obs + 0.05, validate_chunk(chunk, t_obs, config))
    plan = outcome.plan
    d = outcome.delay_steps
    assert position_now[0] > 0.35 and position_now[1] < -0.35
    # Frozen window and history: the old plan's samples, bit for bit.
    np.testing.assert_array_equal(plan.samples[:HISTORY_STEPS + d + 1],
                                  before.positions_at_steps(20 - HISTORY_STEPS,
                                                            HISTORY_STEPS + d + 1))
    speed, accel = rates(plan.samples[HISTORY_STEPS + d - 1:HISTORY_STEPS + plan.motion_steps])
    assert np.all(accel <= BYPASS_ACCELERATION_MARGIN * 10.0 + ROUNDING)
    assert np.all(speed <= 1.0 + ROUNDING)
    np.testing.assert_allclose(plan.steps[plan.motion_steps - 1, :2], [0.3, -0.3], atol=1e-3)


def test_bypass_slows_a_faster_arm_to_its_velocity_fraction():
    # The smoothed plan runs at 0.95 rad/s, above bypass's 0.8 x 1 rad/s: every step the
    # tracker makes after the frozen window is within the fraction.
    # Joint 0 up, joint 1 down.
    timeline, config, before = moving_bypass(0.95)
    t_obs = 20 * DT
    now = before.positions_at_steps(20, 1)[0]
    chunk = line_chunk(t_obs, now, [0.95, -0.95, 0.0])
    outcome = timeline.on_chunk(t_obs + 0.05, validate_chunk(chunk, t_obs, config))
    plan = outcome.plan
    d = outcome.delay_steps
    frozen_speed = np.diff(plan.steps[:d + 1, :2], axis=0) / DT
    assert np.max(frozen_speed[:, 0]) > BYPASS_VELOCITY_MARGIN * 1.0 + 0.1
    tracked = np.diff(plan.steps[d:plan.motion_steps, :2], axis=0) / DT
    assert np.all(np.abs(tracked) <= BYPASS_VELOCITY_MARGIN * 1.0 + ROUNDING)
    assert np.min(tracked[:, 1]) < -0.5


def test_bypass_toward_a_position_limit_stays_inside_within_the_velocity_fraction():
    # The chunk runs into the upper limit 0.2 and stays there. (The tracker overshot a held
    # target by a few per cent, which the position clip then cut: -6.2 rad/s^2 against the
    # 5 rad/s^2 limit here, found by the mutation run; it brakes in discrete steps now.)
    timeline, config = bypass_timeline(velocity_limit_rad_s=1.0, acceleration_limit_rad_s2=5.0,
                                       position_lower_rad=(-1.0, -1.0, -1.0),
                                       position_upper_rad=(0.2, 1.0, 1.0))
    chunk = np.minimum(line_chunk(0.0, [0.0, 0.0, 0.0], [0.9, 0.0, 0.0]), 0.2)
    outcome = timeline.on_chunk(0.05, validate_chunk(chunk, 0.0, config))
    plan = outcome.plan
    samples = plan.samples[:HISTORY_STEPS + plan.motion_steps]
    assert np.all(samples[:, 0] <= 0.2)
    speed, accel = rates(samples)
    assert np.all(speed <= BYPASS_VELOCITY_MARGIN * 1.0 + ROUNDING)
    assert np.all(accel <= BYPASS_ACCELERATION_MARGIN * 5.0 + ROUNDING)
    np.testing.assert_allclose(plan.steps[plan.motion_steps - 1, 0], 0.2, atol=1e-6)


@pytest.mark.parametrize('limits', [{'velocity_limit_rad_s': 1.0},
                                    {'acceleration_limit_rad_s2': 5.0}])
def test_bypass_with_one_rate_limit_holds_it(limits):
    # With only one of the two limits the tracker raised on every chunk (sqrt(inf * 0) = NaN
    # on a joint at its target; np.minimum.reduce of a scalar and arrays), found by the
    # mutation run.
    timeline, config = bypass_timeline(**limits)
    chunk = line_chunk(0.0, [0.0, 0.0, 0.0], [0.5, -0.3, 0.0])
    outcome = timeline.on_chunk(0.05, validate_chunk(chunk, 0.0, config))
    samples = outcome.plan.samples[:HISTORY_STEPS + outcome.plan.motion_steps]
    assert np.all(np.isfinite(samples))
    speed, accel = rates(samples)
    last = outcome.plan.steps[outcome.plan.motion_steps - 1]
    if 'velocity_limit_rad_s' in limits:
        # Slower than the fraction: the chunk itself, to its end.
        assert np.all(speed <= BYPASS_VELOCITY_MARGIN * 1.0 + ROUNDING)
        np.testing.assert_allclose(last, chunk[-1], atol=1e-6)
    else:
        # From rest at 0.4 x 5 rad/s^2 it lags the chunk, then catches up with it.
        assert np.all(accel <= BYPASS_ACCELERATION_MARGIN * 5.0 + ROUNDING)
        assert np.abs(last - chunk[-1]).max() < 0.1


# ------------------------------------------------------------------- QP shapes set up ahead
class RecordingSmoother(JerkSmoother):
    """A JerkSmoother that records every solve whose OSQP problem was not set up before it."""

    def __init__(self, **settings):
        super().__init__(**settings)
        self.solves = 0
        self.unprepared = []

    def solve(self, x_ref, free_from, eps_lower, eps_upper):
        key = (x_ref.shape[0], int(free_from), x_ref.shape[1])
        self._record(key)
        return super().solve(x_ref, free_from, eps_lower, eps_upper)

    def solve_rate_limited(self, x_ref, free_from, eps_lower, eps_upper, max_step_change=None,
                           max_second_difference=None):
        orders = tuple(order for order, limit in ((1, max_step_change),
                                                  (2, max_second_difference))
                       if limit is not None)
        self._record(('rate', x_ref.shape[0], int(free_from), x_ref.shape[1], orders))
        return super().solve_rate_limited(x_ref, free_from, eps_lower, eps_upper,
                                          max_step_change, max_second_difference)

    def _record(self, key):
        self.solves += 1
        if key not in self._problems:
            self.unprepared.append(key)


def stream(config, latency_s, phase_steps, chunks=6, ticks=True, smoother=None):
    """
    Return the smoother after a stream of chunks at latency_s, observed off the grid.

    ``latency_s`` is one latency for every chunk or a list of one per chunk.
    """
    smoother = smoother or RecordingSmoother(time_limit_s=1.0)
    timeline = Timeline(config, smoother)
    timeline.reset(0.0, np.zeros(config.num_joints))
    t_obs = phase_steps * DT
    arrivals = []
    latencies = latency_s if isinstance(latency_s, list) else [latency_s] * chunks
    for latency in latencies:
        arrivals.append((t_obs + latency, t_obs))
        t_obs += config.execution_horizon_steps * DT
    t = 0.0
    for arrival, obs in arrivals:
        while ticks and t + DT <= arrival:
            t += DT
            timeline.tick(t)
        velocity = np.array([0.1, -0.05, 0.02][:config.num_joints])
        positions = line_chunk(obs, velocity * obs, velocity, steps=config.chunk_length_steps)
        timeline.on_chunk(arrival, validate_chunk(positions, obs, config))
    return smoother


@pytest.mark.parametrize('latency_steps', [12.0, 12.6, 14.3])
@pytest.mark.parametrize('phase_steps', [0.0, 0.5])
@pytest.mark.parametrize('limits', [{}, {'velocity_limit_rad_s': 2.0,
                                         'acceleration_limit_rad_s2': 40.0}])
def test_every_chunk_finds_its_qp_set_up_before_it_arrives(latency_steps, phase_steps, limits):
    # _prepare_next_shapes: a set-up inside on_chunk costs about the whole time budget, so
    # the ticks before a chunk set up every delay its latency can give (on and off the grid,
    # one step either side). Windows of 13-16 steps: past the ones reset() prepares (5-10).
    config = LipoConfig(joint_names=JOINTS, initial_latency_s=latency_steps * DT, **limits)
    smoother = stream(config, latency_steps * DT, phase_steps)
    assert smoother.solves >= 6
    assert smoother.unprepared == []


def test_a_chunk_up_to_a_step_faster_than_measured_finds_its_qp_set_up():
    # "One step either side for jitter and the grid phase": after chunks at 13 steps, one at
    # 12.1 steps observed half a step off the grid needs the window one below the measured.
    config = LipoConfig(joint_names=JOINTS, initial_latency_s=13.0 * DT)
    smoother = stream(config, [13.0 * DT] * 4 + [12.1 * DT], 0.5)
    assert smoother.solves == 5
    assert smoother.unprepared == []


def test_the_longest_window_a_chunk_can_hold_is_set_up_too():
    # A 20-step chunk holds a window of 15 steps with the shortest blend (3) and the last two
    # steps; at 13.5 steps of latency on the grid that is the window it gets.
    config = LipoConfig(joint_names=JOINTS, chunk_length_steps=20, execution_horizon_steps=8,
                        initial_latency_s=13.5 * DT)
    smoother = stream(config, 13.5 * DT, 0.0, chunks=1)
    assert smoother.solves == 1
    assert smoother.unprepared == []


@pytest.mark.parametrize('phase_steps', [0.0, 0.5])
def test_the_first_chunk_after_reset_finds_its_qp_set_up_without_a_tick(phase_steps):
    # _prepare_solver: reset() sets up the shapes of the first chunks (delay_steps and the
    # next ones, on and off the grid), for a chunk that comes before the first tick.
    for latency_steps in (1.0, 4.2, 7.5):
        config = LipoConfig(joint_names=JOINTS, velocity_limit_rad_s=2.0,
                            acceleration_limit_rad_s2=40.0)
        smoother = stream(config, latency_steps * DT, phase_steps, chunks=1, ticks=False)
        assert smoother.solves == 1
        assert smoother.unprepared == []
    # Only the smoothed joints are in the QP: a pass-through joint's shape is not needed.
    config = LipoConfig(joint_names=JOINTS, passthrough_joints=('j3',))
    smoother = stream(config, 2.0 * DT, phase_steps, chunks=1, ticks=False)
    assert (smoother.solves, smoother.unprepared) == (1, [])
    config = config.replace(initial_latency_s=13.0 * DT)
    smoother = stream(config, 13.0 * DT, phase_steps, chunks=3)
    assert smoother.unprepared == []


# ---------------------------------------------------------------------- start-up ramp
def resting_timeline(config, q, t_rest=2.0):
    """Return a timeline that has held ``q`` since 0 and was ticked until t_rest."""
    timeline = Timeline(config)
    timeline.reset(0.0, q)
    for t in np.arange(0.0, t_rest, DT):
        timeline.tick(t)
    return timeline


def test_a_ramp_goes_to_the_chunks_first_action_within_its_bounds():
    # _startup_ramp: at rest, a chunk far from the arm is reached by a rate-bounded ramp to
    # its first action, from where the arm is (not from zero).
    config = LipoConfig(joint_names=JOINTS, velocity_limit_rad_s=1.0,
                        acceleration_limit_rad_s2=2.0,
                        startup_max_velocity_rad_s=1.0, startup_max_acceleration_rad_s2=2.0)
    start = np.array([1.0, -0.8, 0.3])
    timeline = resting_timeline(config, start)
    chunk = line_chunk(0.0, start + np.array([-0.7, 0.9, 0.0]), [0.2, 0.1, -0.1])
    t_obs = 1.9
    outcome = timeline.on_chunk(2.0, validate_chunk(chunk, t_obs, config))
    assert outcome.ramp
    plan = outcome.plan
    np.testing.assert_array_equal(plan.samples[:HISTORY_STEPS + 1],
                                  np.tile(start, (HISTORY_STEPS + 1, 1)))
    np.testing.assert_allclose(plan.final_position, chunk[0], rtol=0, atol=1e-12)
    velocity, acceleration = timeline.ramp_limits()
    speed, accel = rates(plan.samples)
    assert np.all(speed <= velocity + ROUNDING) and np.all(accel <= acceleration + ROUNDING)
    qd, qdd = assert_400_hz_within(plan, velocity, acceleration)
    # A ramp, not a crawl: one bound is nearly used.
    assert max(np.max(np.abs(qd) / velocity), np.max(np.abs(qdd) / acceleration)) > 0.8
    # It ends at rest: the last samples are the target (zero velocity and acceleration).
    np.testing.assert_array_equal(plan.samples[-3:], np.tile(plan.final_position, (3, 1)))
    # What the outcome reports describes the plan: no frozen window or blend beyond its
    # first step, no perturbation, the ramp is the reference, the chunk on the grid is kept.
    assert (outcome.delay_steps, outcome.blend_end_steps) == (0, 0)
    assert outcome.latency_s == pytest.approx(2.0 - t_obs, abs=1e-12)
    np.testing.assert_array_equal(outcome.q_new, chunk)
    np.testing.assert_array_equal(outcome.q_ref, plan.steps[:plan.motion_steps])
    np.testing.assert_array_equal(outcome.eps, np.zeros_like(outcome.q_ref))
    np.testing.assert_array_equal(outcome.eps_bound, np.zeros_like(outcome.q_ref))
    assert outcome.smooth is None and outcome.max_abs_eps.shape == (3,)


def test_a_ramp_starts_after_what_is_committed_and_never_changes_it():
    # A stop came to rest just now; the chunk (observed 0.3 s ago) is far away. The ramp
    # starts at the first knot the interpolator may still change (not at the observation,
    # which is in the past) and equals the stopped plan before it, history included.
    config = LipoConfig(joint_names=JOINTS)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    first = line_chunk(0.0, np.zeros(3), [0.3, -0.2, 0.1])
    timeline.on_chunk(0.05, validate_chunk(first, 0.0, config))
    stopped = timeline.hold(0.5)
    timeline.resume(stopped.rest_time_s - 0.35)
    arrival = stopped.rest_time_s
    t_obs = arrival - 0.3
    far = np.tile(stopped.final_position + np.array([0.8, 0.0, -0.6]), (50, 1))
    outcome = timeline.on_chunk(arrival, validate_chunk(far, t_obs, config))
    assert outcome.ramp
    ramp = outcome.plan
    horizon = config.commit_lookahead_s + config.command_lead_s
    assert ramp.start_time_s >= arrival + horizon - ROUNDING
    assert ramp.start_time_s < arrival + horizon + DT
    shift = int(round((ramp.start_time_s - stopped.start_time_s) / DT))
    np.testing.assert_array_equal(
        ramp.samples[:HISTORY_STEPS + 1],
        stopped.positions_at_steps(shift - HISTORY_STEPS, HISTORY_STEPS + 1))


def test_a_ramp_is_rejected_for_its_distance_and_duration_from_where_the_arm_is():
    config = LipoConfig(joint_names=JOINTS, max_ramp_distance_rad=1.0, max_ramp_duration_s=3.0)
    # 1.2 rad from the arm at 1.0 (0.2 rad from zero): too far.
    timeline = resting_timeline(config, np.array([1.0, 0.0, 0.0]))
    with pytest.raises(chunk_errors.RampTooFarError):
        timeline.on_chunk(2.0, validate_chunk(np.tile([-0.2, 0.0, 0.0], (50, 1)), 1.95,
                                              config))
    # 0.9 rad from the arm at -0.5: within the distance, but 0.9 rad at 0.5 rad/s and
    # 1 rad/s^2 takes 3.75 s, longer than the 3 s allowed.
    timeline = resting_timeline(config, np.array([-0.5, 0.0, 0.0]))
    with pytest.raises(chunk_errors.RampTooLongError):
        timeline.on_chunk(2.0, validate_chunk(np.tile([0.4, 0.0, 0.0], (50, 1)), 1.95, config))
    # 0.6 rad from the arm at 0.5 (1.1 rad from -0.5): accepted, bounded by the ramp limits.
    timeline = resting_timeline(config, np.array([0.5, 0.0, 0.0]))
    outcome = timeline.on_chunk(2.0, validate_chunk(np.tile([1.1, 0.0, 0.0], (50, 1)), 1.95,
                                                    config))
    assert outcome.ramp
    velocity, acceleration = timeline.ramp_limits()
    speed, accel = rates(outcome.plan.samples)
    assert np.all(speed <= velocity + ROUNDING) and np.all(accel <= acceleration + ROUNDING)
    assert np.max(speed[:, 0]) > 0.8 * velocity[0] or np.max(accel[:, 0]) > 0.8 * acceleration[0]


def test_short_ramps_keep_the_ramp_limits():
    # _ramp_steps: ceil(duration / dt) + 1 samples; shorter ramps exceed the bounds.
    config = LipoConfig(joint_names=JOINTS, startup_max_velocity_rad_s=3.0,
                        startup_max_acceleration_rad_s2=30.0, max_chunk_jump_rad=0.1)
    velocity, acceleration = Timeline(config).ramp_limits()
    for distance in (0.12, 0.2, 0.3):
        timeline = resting_timeline(config, np.zeros(3))
        outcome = timeline.on_chunk(2.0, validate_chunk(np.tile([distance, 0, 0], (50, 1)),
                                                        1.95, config))
        assert outcome.ramp
        plan = outcome.plan
        assert_400_hz_within(plan, velocity, acceleration)


def test_a_start_just_outside_a_limit_ramps_inside_in_four_samples():
    # reset(): a q outside the limits ramps inside; the shortest ramp is four samples.
    config = LipoConfig(joint_names=JOINTS, position_lower_rad=(-1.0, -1.0, -1.0),
                        position_upper_rad=(1.0, 1.0, 1.0))
    timeline = Timeline(config)
    plan = timeline.reset(0.0, np.array([1.0005, 0.0, 0.0]))
    assert plan.source == 'ramp'
    assert plan.steps[0, 0] == 1.0005
    np.testing.assert_allclose(plan.steps[3], [1.0, 0.0, 0.0], rtol=0, atol=1e-15)
    assert np.all(plan.steps[1:3, 0] > 1.0)


def test_requests_while_ramping_leave_the_latency_and_margin_before_the_ramp_ends():
    # tick(): while ramping, the next chunk is asked for when the ramp's end is within the
    # latency estimate plus the margin, so it arrives before the ramp is over.
    config = LipoConfig(joint_names=JOINTS, initial_latency_s=0.2, request_margin_s=0.05)
    timeline = resting_timeline(config, np.zeros(3))
    outcome = timeline.on_chunk(2.0, validate_chunk(np.tile([0.8, 0, 0], (50, 1)), 1.95,
                                                    config))
    assert outcome.ramp
    end = outcome.plan.motion_end_time_s
    lead = timeline.latency.estimate_s + config.request_margin_s
    tick_s = 1.0 / 400.0
    ticks = 2.0 + tick_s * np.arange(int((end - 2.0) / tick_s) + 10)
    requests = []
    for t in ticks:
        result = timeline.tick(float(t))
        if result.request_chunk:
            requests.append(float(t))
        elif t < end:
            assert result.state == STATE_RAMPING
    assert requests
    assert end - requests[0] <= lead + 1e-12
    assert end - (requests[0] - tick_s) > lead
    # A chunk answering it continues the ramp: accepted, the frozen part from the ramp.
    t_obs = requests[0]
    chunk = np.tile([0.8, 0.0, 0.0], (50, 1))
    after = timeline.on_chunk(t_obs + 0.2, validate_chunk(chunk, t_obs, config))
    assert not after.ramp
    # ... and an older observation than the ramp's chunk is out of order.
    with pytest.raises(chunk_errors.OutOfOrderChunkError):
        timeline.on_chunk(t_obs + 0.25, validate_chunk(chunk, 1.9, config))


def test_after_a_ramp_the_next_chunk_is_accepted_and_the_latency_counted():
    config = LipoConfig(joint_names=JOINTS, initial_latency_s=0.3)
    timeline = resting_timeline(config, np.zeros(3))
    timeline.latency.add(5.0)       # the cold start, left out of the estimate
    outcome = timeline.on_chunk(2.0, validate_chunk(np.tile([0.8, 0, 0], (50, 1)), 1.9,
                                                    config))
    assert outcome.ramp
    assert timeline.latency.num_samples == 1
    assert timeline.latency.estimate_s == pytest.approx(0.1)
    # A chunk observed at the ramp's start is not stale (the ramp moved the origin there)...
    ramp = outcome.plan
    t_obs = ramp.start_time_s + DT
    chunk = ramp.positions_at_steps(1, 50)
    with pytest.raises(chunk_errors.StaleChunkError):
        timeline.on_chunk(t_obs + 0.1, validate_chunk(chunk, ramp.start_time_s - 2 * DT,
                                                      config))
    after = timeline.on_chunk(t_obs + 0.1, validate_chunk(chunk, t_obs, config))
    assert not after.ramp
    shift = int(round((after.plan.start_time_s - ramp.start_time_s) / DT))
    d = after.delay_steps
    np.testing.assert_array_equal(after.plan.samples[:HISTORY_STEPS + d + 1],
                                  ramp.positions_at_steps(shift - HISTORY_STEPS,
                                                          HISTORY_STEPS + d + 1))


# ------------------------------------------------------------------------- operator hold
def moving_line(config, velocity=(0.6, -0.3, 0.2), t_obs=0.0):
    """Return a timeline following a straight line from zero from t_obs on (no ramp)."""
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    chunk = line_chunk(t_obs, np.zeros(3), velocity)
    outcome = timeline.on_chunk(t_obs + 0.05, validate_chunk(chunk, t_obs, config))
    assert not outcome.ramp
    return timeline


def test_a_hold_stops_right_after_what_is_committed():
    # hold(t): the samples the interpolator may have used (the first knot at or after
    # t + the commit horizon, and the support step after it) are kept; the stop starts there.
    config = LipoConfig(joint_names=JOINTS)
    timeline = moving_line(config, t_obs=12 * DT)
    before = timeline.plan
    assert before.start_time_s == pytest.approx(12 * DT)
    t = 1.0 + 0.3 * DT
    held = timeline.hold(t)
    horizon = config.commit_lookahead_s + config.command_lead_s
    knot = math.ceil((t + horizon - before.start_time_s) / DT - 1e-9)
    kept = HISTORY_STEPS + knot + SWITCH_SUPPORT_STEPS + 1
    np.testing.assert_array_equal(held.samples[:kept], before.samples[:kept])
    assert np.all(held.samples[kept + 1] != before.samples[kept + 1])
    assert held.motion_steps == knot + SWITCH_SUPPORT_STEPS + 1


def test_a_hold_near_a_position_limit_stops_inside_it():
    config = LipoConfig(joint_names=JOINTS, position_lower_rad=(-1.0, -1.0, -1.0),
                        position_upper_rad=(0.62, 1.0, 1.0))
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    chunk = np.minimum(line_chunk(0.0, np.zeros(3), (0.6, -0.3, 0.2)), 0.62)
    timeline.on_chunk(0.05, validate_chunk(chunk, 0.0, config))
    plan = timeline.plan
    t = 0.6 / 0.6 - 4 * DT         # 4 steps before joint 0 reaches 0.6 rad
    assert plan.positions_at_steps(int(t / DT), 1)[0, 0] < 0.6
    held = timeline.hold(t)
    assert np.all(held.samples[:, 0] <= 0.62)
    assert held.final_position[0] <= 0.62


def test_resume_accepts_chunks_from_the_resume_time_on():
    config = LipoConfig(joint_names=JOINTS)
    timeline = moving_line(config)
    timeline.hold(1.0)
    with pytest.raises(chunk_errors.HoldingError,
                       match='^operator hold is on; call resume to accept chunks$'):
        timeline.on_chunk(1.2, validate_chunk(np.tile(timeline.plan.final_position, (50, 1)),
                                              1.15, config))
    timeline.resume(1.5)
    assert not timeline.holding
    with pytest.raises(chunk_errors.StaleChunkError):
        timeline.on_chunk(1.6, validate_chunk(np.tile(timeline.plan.final_position, (50, 1)),
                                              1.5 - 1.5 * DT, config))
    position = timeline.plan.final_position
    outcome = timeline.on_chunk(1.6, validate_chunk(np.tile(position, (50, 1)), 1.5, config))
    assert not outcome.ramp


# ------------------------------------------------------------------------ tick and requests
def test_the_step_at_grid_times_is_that_grid_step():
    config = LipoConfig(joint_names=JOINTS)
    timeline = moving_line(config)
    plan = timeline.plan
    for k in (0, 1, 7, 30, 49):
        t = plan.start_time_s + k * DT
        assert timeline.tick(t).step == k
        assert timeline.tick(t + 0.5 * DT).step == k


def test_starvation_starts_after_the_last_chunk_sample_and_is_counted_each_time():
    config = LipoConfig(joint_names=JOINTS, execution_horizon_steps=50)
    timeline = moving_line(config)
    plan = timeline.plan
    end = plan.motion_end_time_s
    assert not timeline.tick(end).starvation_started
    assert timeline.tick(end + 1e-6).starvation_started
    assert not timeline.tick(end + DT).starvation_started
    assert timeline.starvation_events == 1
    # A second chunk plan that runs out is a second event.
    t_obs = end + 0.5
    position = plan.final_position
    timeline.on_chunk(t_obs + 0.05, validate_chunk(np.tile(position, (50, 1)), t_obs, config))
    later = timeline.plan.motion_end_time_s + 1e-6
    assert timeline.tick(later).starvation_started
    assert timeline.starvation_events == 2


def test_the_closed_loop_request_comes_exactly_one_execution_horizon_after_the_observation():
    # Binary-exact times (dt = 1/32 s) so that the tick at the horizon is exactly on it.
    config = LipoConfig(joint_names=JOINTS, action_period_s=1.0 / 32.0,
                        execution_horizon_steps=10, request_timeout_s=0.01)
    dt = config.action_period_s
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    t_obs = 0.5
    timeline.on_chunk(t_obs + 0.0625, validate_chunk(np.zeros((50, 3)), t_obs, config))
    assert not timeline.tick(t_obs + 10 * dt - 1.0 / 1024.0).request_chunk
    assert timeline.tick(t_obs + 10 * dt).request_chunk


@pytest.mark.parametrize('margin_s', [0.05, 0.2])
def test_the_lead_request_leaves_latency_blend_and_margin_before_the_chunk_part_ends(margin_s):
    # Without the closed-loop rate (execution horizon = H) the next chunk is asked for when
    # the chunk part ends within L_est + b dt + margin (timing model), not later.
    config = LipoConfig(joint_names=JOINTS, execution_horizon_steps=50, request_margin_s=margin_s)
    timeline = moving_line(config)
    end = timeline.plan.motion_end_time_s
    lead = (timeline.latency.estimate_s + config.blend_end_steps * DT + margin_s)
    tick_s = 1.0 / 400.0
    first = None
    t = 0.1
    while t < end:
        if timeline.tick(t).request_chunk:
            first = t
            break
        t += tick_s
    assert first is not None
    assert end - first <= lead + 1e-12
    assert end - (first - tick_s) > lead


# --------------------------------------------------------------- configuration and latency
def test_set_config_rejects_new_joint_names_and_uses_the_new_values():
    config = LipoConfig(joint_names=JOINTS)
    timeline = moving_line(config)
    with pytest.raises(ValueError, match='^joint_names cannot change at runtime$'):
        timeline.set_config(LipoConfig(joint_names=('a', 'b', 'c')))
    longer = config.replace(delay_steps=9, blend_end_steps=14)
    timeline.set_config(longer)
    assert timeline.config is longer
    t_obs = 0.5
    position = timeline.plan.positions_at_steps(15, 1)[0]
    outcome = timeline.on_chunk(t_obs + 0.05, validate_chunk(np.tile(position, (50, 1)),
                                                             t_obs, longer))
    assert (outcome.delay_steps, outcome.blend_end_steps) == (9, 14)


def test_set_config_retunes_the_latency_estimate_only_when_its_settings_change():
    config = LipoConfig(joint_names=JOINTS, latency_window=20, latency_percentile=90.0)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    for latency_s in (9.0, 0.1, 0.2, 0.3, 0.4, 0.5):
        timeline.latency.add(latency_s)
    estimator = timeline.latency
    timeline.set_config(config.replace(max_chunk_jump_rad=0.4))
    assert timeline.latency is estimator                  # unrelated change: kept as is
    timeline.set_config(config.replace(latency_window=3, latency_percentile=1.0))
    # Keeps the newest three measured latencies and estimates with the new percentile.
    assert timeline.latency.num_samples == 3
    assert timeline.latency.estimate_s == pytest.approx(np.percentile([0.3, 0.4, 0.5], 1.0))
    timeline.latency.add(0.6)
    assert timeline.latency.num_samples == 3
    assert timeline.latency.estimate_s == pytest.approx(np.percentile([0.4, 0.5, 0.6], 1.0))
    # A new initial latency is what it plans with before any measurement.
    fresh = Timeline(config)
    fresh.reset(0.0, np.zeros(3))
    fresh.set_config(config.replace(initial_latency_s=0.25))
    assert fresh.latency.estimate_s == 0.25


def test_a_reconfigured_estimator_still_leaves_out_the_cold_start_only_once():
    estimator = LatencyEstimator(initial_s=0.1, window=4, percentile=100.0)
    estimator.add(3.0)                                    # the cold start
    reconfigured = estimator.reconfigured(initial_s=0.2, window=2, percentile=100.0)
    assert reconfigured.estimate_s == 0.2
    reconfigured.add(0.3)
    assert reconfigured.num_samples == 1 and reconfigured.estimate_s == 0.3
    for latency_s in (0.5, 0.4):
        reconfigured.add(latency_s)
    assert reconfigured.num_samples == 2 and reconfigured.estimate_s == 0.5
    assert reconfigured.last_s == 0.4


def test_states_at_the_boundaries_of_a_plan():
    # state_at: waiting from reset on and from the rest time on, moving up to and including
    # the last chunk sample, stopping after it and throughout a stop plan.
    config = LipoConfig(joint_names=JOINTS)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    assert timeline.state_at(0.0) == STATE_WAITING
    assert timeline.state_at(DT) == STATE_WAITING
    timeline = moving_line(config)
    plan = timeline.plan
    assert timeline.state_at(plan.motion_end_time_s) == 'moving'
    assert timeline.state_at(plan.motion_end_time_s + 1e-6) == 'stopping'
    assert timeline.state_at(plan.rest_time_s - 1e-6) == 'stopping'
    assert timeline.state_at(plan.rest_time_s) == STATE_WAITING
    # A stop plan (operator hold, then resumed at once) is stopping until it rests, even
    # before its last motion sample.
    stop = timeline.hold(0.5)
    timeline.resume(0.5 + 1e-3)
    assert stop.motion_end_time_s > 0.5 + 1e-3
    assert timeline.state_at(0.5 + 1e-3) == 'stopping'


def test_a_chunk_observed_before_a_ramps_chunk_is_out_of_order():
    # The ramp's chunk was stamped 20 ms in the future (within max_future_stamp_s); a later
    # arrival observed before it, though not older than the ramp's start, is out of order.
    config = LipoConfig(joint_names=JOINTS)
    timeline = resting_timeline(config, np.zeros(3))
    far = np.tile([0.8, 0.0, 0.0], (50, 1))
    outcome = timeline.on_chunk(2.0, validate_chunk(far, 2.02, config))
    assert outcome.ramp
    assert outcome.plan.start_time_s - DT <= 2.01
    near = np.zeros((50, 3))
    with pytest.raises(chunk_errors.OutOfOrderChunkError):
        timeline.on_chunk(2.05, validate_chunk(near, 2.01, config))


# ------------------------------------------------------------------ limits of stops, blends
@pytest.mark.parametrize('limits', [
    {},
    {'velocity_limit_rad_s': (1.0, 2.0, 3.0)},
    {'acceleration_limit_rad_s2': (4.0, 5.0, 6.0)},
    {'velocity_limit_rad_s': 2.5, 'acceleration_limit_rad_s2': 7.0},
])
def test_stop_and_transition_limits_are_the_configured_ones(limits):
    # stop_limits(): the configured rate limits, DEFAULT_STOP_ACCELERATION_RAD_S2 without an
    # acceleration limit (inf for pass-through joints then), no velocity bound without one.
    # transition_limits(): transition_max_* capped by the configured limits, inf for
    # pass-through joints where no limit is configured.
    from lipo_ros.core.plan import DEFAULT_STOP_ACCELERATION_RAD_S2
    config = LipoConfig(joint_names=JOINTS, passthrough_joints=('j3',),
                        transition_max_velocity_rad_s=2.2,
                        transition_max_acceleration_rad_s2=5.5, **limits)
    timeline = Timeline(config)
    stop = timeline.stop_limits()
    assert stop.dt_s == DT
    velocity = limits.get('velocity_limit_rad_s')
    acceleration = limits.get('acceleration_limit_rad_s2')
    if velocity is None:
        assert stop.velocity_rad_s is None
    else:
        np.testing.assert_array_equal(stop.velocity_rad_s, np.broadcast_to(velocity, 3))
    if acceleration is None:
        np.testing.assert_array_equal(stop.acceleration_rad_s2,
                                      [DEFAULT_STOP_ACCELERATION_RAD_S2] * 2 + [np.inf])
    else:
        np.testing.assert_array_equal(stop.acceleration_rad_s2,
                                      np.broadcast_to(acceleration, 3))
    transition_v, transition_a = timeline.transition_limits()
    expected_v = (np.array([2.2, 2.2, np.inf]) if velocity is None
                  else np.minimum(2.2, np.broadcast_to(velocity, 3)))
    expected_a = (np.array([5.5, 5.5, np.inf]) if acceleration is None
                  else np.minimum(5.5, np.broadcast_to(acceleration, 3)))
    np.testing.assert_array_equal(transition_v, expected_v)
    np.testing.assert_array_equal(transition_a, expected_a)


def test_the_qp_gets_the_configured_time_budget():
    config = LipoConfig(joint_names=JOINTS, solver_time_limit_s=0.02, qp_max_rounds=3)
    timeline = Timeline(config)
    assert (timeline._smoother.time_limit_s, timeline._smoother.max_rounds) == (0.02, 3)
    timeline.set_config(config.replace(solver_time_limit_s=0.5))
    assert timeline._smoother.time_limit_s == 0.5


def _offset_chunk(offset_rad):
    """Return (timeline, config, chunk, t_obs): a slowly moving plan, a chunk offset from it."""
    config = LipoConfig(joint_names=JOINTS, transition_max_velocity_rad_s=0.5,
                        transition_max_acceleration_rad_s2=50.0)
    timeline = moving_line(config, velocity=(0.05, 0.0, 0.0))
    t_obs = 10 * DT
    chunk = timeline.plan.positions_at_steps(10, 50) + np.array([offset_rad, 0.0, 0.0])
    return timeline, config, chunk, t_obs


def test_a_gap_whose_blend_fills_the_chunk_exactly_is_accepted_one_step_more_is_not():
    # _transition_blend_end: the zone is the minimum-jerk duration over the gap in steps,
    # and it may reach the last usable step (num_steps - 2), not beyond.
    timeline, config, chunk, t_obs = _offset_chunk(0.0)
    delay = timeline.on_chunk(t_obs + 0.05, validate_chunk(chunk, t_obs, config)).delay_steps
    usable_zone = 50 - 2 - delay
    velocity, _ = timeline.transition_limits()
    from lipo_ros.core.plan import MIN_JERK_PEAK_VELOCITY, RATE_MARGIN
    for zone, accepted in ((usable_zone, True), (usable_zone + 1, False)):
        gap = (zone - 0.5) * DT * RATE_MARGIN * velocity[0] / MIN_JERK_PEAK_VELOCITY
        timeline, config, chunk, t_obs = _offset_chunk(gap)
        if accepted:
            outcome = timeline.on_chunk(t_obs + 0.05, validate_chunk(chunk, t_obs, config))
            assert outcome.delay_steps == delay
            assert outcome.blend_end_steps == delay + zone == 48
        else:
            with pytest.raises(chunk_errors.ChunkJumpError, match='transition limits'):
                timeline.on_chunk(t_obs + 0.05, validate_chunk(chunk, t_obs, config))


def sine_under_an_acceleration_limit_alone():
    """Return the outcome of a 0.02 rad, 3 Hz chunk with only a 4 rad/s^2 limit (eps 0.01)."""
    config = LipoConfig(joint_names=JOINTS, acceleration_limit_rad_s2=4.0,
                        solver_time_limit_s=1.0, eps_path_rad=0.01)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    chunk = np.zeros((50, 3))
    chunk[:, 0] = 0.02 * np.sin(2 * np.pi * 3.0 * np.arange(50) * DT)
    return timeline.on_chunk(0.05, validate_chunk(chunk, 0.0, config))


def test_an_acceleration_limit_alone_goes_into_the_qp():
    outcome = sine_under_an_acceleration_limit_alone()
    assert outcome.smooth.status == 'solved'
    d = outcome.delay_steps
    _, accel = rates(outcome.plan.steps[d:outcome.plan.motion_steps])
    assert np.all(accel <= 4.0 * (1 + 1e-6))


# ------------------------------------------------------------ window, blend, rejects, grid
@pytest.mark.parametrize('latency_steps', [3.0, 8.5, 10.5, 11.5, 12.5, 13.5, 14.5])
def test_the_blend_keeps_its_length_until_the_chunk_cannot_hold_it(latency_steps):
    # Timing model, step 3: the blend runs from d to d + (blend_end_steps - delay_steps); a
    # chunk too short to hold that gets a shorter one, down to min_blend_steps, ending at the
    # last usable step (H - 2); shorter than that is a stale chunk.
    config = LipoConfig(joint_names=JOINTS, chunk_length_steps=20, execution_horizon_steps=8,
                        initial_latency_s=latency_steps * DT)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    chunk = line_chunk(0.0, np.zeros(3), [0.05, -0.02, 0.0], steps=20)
    arrival = latency_steps * DT
    horizon = config.commit_lookahead_s + config.command_lead_s
    delay = max(config.delay_steps, math.ceil((arrival + horizon) / DT - 1e-9) + 1)
    if delay + config.min_blend_steps > 20 - 2:
        with pytest.raises(chunk_errors.StaleChunkError, match='no usable part'):
            timeline.on_chunk(arrival, validate_chunk(chunk, 0.0, config))
        return
    outcome = timeline.on_chunk(arrival, validate_chunk(chunk, 0.0, config))
    assert outcome.delay_steps == delay
    configured = config.blend_end_steps - config.delay_steps
    expected = min(delay + configured, 20 - 2)
    assert outcome.blend_end_steps == max(expected, delay + config.min_blend_steps)


def test_rejections_name_the_reason_with_the_numbers():
    config = LipoConfig(joint_names=JOINTS)
    timeline = moving_line(config)
    plan = timeline.plan
    chunk = plan.positions_at_steps(20, 50)
    with pytest.raises(chunk_errors.FutureChunkError,
                       match=r'^observation stamp 0\.200 s in the future \(tolerance 0\.050 s\)'):
        timeline.on_chunk(1.0, validate_chunk(chunk, 1.2, config))
    timeline.on_chunk(20 * DT + 0.05, validate_chunk(chunk, 20 * DT, config))
    # The same stamp again is not newer: out of order.
    with pytest.raises(chunk_errors.OutOfOrderChunkError,
                       match=r'^observation 0\.6667 s is not newer than the last accepted '
                             r'0\.6667 s$'):
        timeline.on_chunk(20 * DT + 0.06, validate_chunk(chunk, 20 * DT, config))
    jump = chunk + 0.6
    with pytest.raises(chunk_errors.ChunkJumpError,
                       match=r'^first usable action is 0\.6\d\d rad from the plan \(limit '
                             r'0\.500 rad\)$'):
        timeline.on_chunk(21 * DT + 0.05, validate_chunk(jump, 21 * DT, config))


def test_the_jump_is_measured_at_the_first_usable_action_of_a_moving_arm():
    # The gap is |chunk - plan| at the first step after the frozen window, the same step of
    # both: 0.45 rad on two joints moving at +-1 rad/s is accepted (0.5 rad allowed).
    config = LipoConfig(joint_names=JOINTS)
    timeline = moving_line(config, velocity=(1.0, -1.0, 0.0))
    past = timeline.plan.positions_at_steps(10, 50)
    chunk = past + np.array([0.45, 0.45, 0.0])
    outcome = timeline.on_chunk(10 * DT + 0.05, validate_chunk(chunk, 10 * DT, config))
    assert not outcome.ramp
    # Two steps apart the chunk and the plan differ by 0.45 + 0.067 rad on one of the joints.
    d = outcome.delay_steps
    assert np.max(np.abs(chunk[d - 1] - past[d + 1])) > 0.5
    assert np.max(np.abs(chunk[d + 1] - past[d - 1])) > 0.5


def test_an_observation_within_the_grid_tolerance_of_a_grid_time_starts_there():
    # GRID_TOLERANCE_S: a stamp 50 ns after a grid time counts as that grid time.
    config = LipoConfig(joint_names=JOINTS)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    t_obs = 6 * DT + 5e-8
    chunk = line_chunk(t_obs, np.zeros(3), [0.1, 0.0, 0.0])
    outcome = timeline.on_chunk(t_obs + 0.05, validate_chunk(chunk, t_obs, config))
    assert outcome.plan.start_time_s == pytest.approx(6 * DT, abs=1e-12)
    np.testing.assert_array_equal(outcome.q_new, chunk)


def test_an_off_grid_chunk_is_resampled_by_its_offset_from_the_grid():
    # Observed 0.4 steps after a grid time: the plan starts 0.6 steps later, at the next grid
    # time, and the chunk on the grid is the motion there (cubic: exact for a quadratic).
    config = LipoConfig(joint_names=JOINTS, eps_blend_rad=0.0, eps_path_rad=0.0)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    t_obs = 6.4 * DT

    def motion(t):
        return np.outer(t, [0.1, -0.2, 0.0]) + np.outer(t ** 2, [0.3, 0.1, 0.0])

    chunk = motion(t_obs + DT * np.arange(50))
    outcome = timeline.on_chunk(t_obs + 0.05, validate_chunk(chunk, t_obs, config))
    start = outcome.plan.start_time_s
    assert start == pytest.approx(7 * DT, abs=1e-12)
    times = start + DT * np.arange(outcome.q_new.shape[0])
    np.testing.assert_allclose(outcome.q_new[1:-1], motion(times)[1:-1], rtol=0, atol=1e-9)


def test_a_ramp_for_a_gap_the_transition_cannot_blend_is_accounted_like_any_ramp():
    # At rest, 0.45 rad at 0.3 rad/s cannot be blended within a 50-step chunk: it is ramped
    # to, and the ramp's chunk counts as the last accepted (stamp, latency) like any other.
    config = LipoConfig(joint_names=JOINTS, velocity_limit_rad_s=0.3)
    timeline = resting_timeline(config, np.zeros(3))
    timeline.latency.add(5.0)                           # the cold start, left out
    far = np.tile([0.45, 0.0, 0.0], (50, 1))
    outcome = timeline.on_chunk(2.0, validate_chunk(far, 2.02, config))
    assert outcome.ramp
    assert timeline.latency.num_samples == 1
    assert timeline.latency.estimate_s == pytest.approx(-0.02)
    with pytest.raises(chunk_errors.OutOfOrderChunkError):
        timeline.on_chunk(2.05, validate_chunk(np.zeros((50, 3)), 2.01, config))


def test_a_gap_the_transition_cannot_blend_while_moving_names_the_steps_left():
    config = LipoConfig(joint_names=JOINTS, velocity_limit_rad_s=0.3)
    timeline = moving_line(config, velocity=(0.1, 0.0, 0.0))
    chunk = timeline.plan.positions_at_steps(10, 50) + np.array([0.45, 0.0, 0.0])
    arrival = 10 * DT + 0.05
    horizon = config.commit_lookahead_s + config.command_lead_s
    delay = max(config.delay_steps, math.ceil((0.05 + horizon) / DT - 1e-9) + 1)
    with pytest.raises(chunk_errors.ChunkJumpError,
                       match=f'needs more than the {50 - 2 - delay} steps the chunk leaves '
                             'after the delay window$'):
        timeline.on_chunk(arrival, validate_chunk(chunk, 10 * DT, config))


def test_eps_bounds_follow_the_zones_and_pass_through_joints_get_none():
    # Timing model, step 4: eps = 0 on the frozen window, the blend bound on (d, b'], the path
    # bound after; a pass-through joint follows its chunk (bound 0 everywhere).
    config = LipoConfig(joint_names=JOINTS, passthrough_joints=('j3',), eps_blend_rad=0.02,
                        eps_path_rad=0.004)
    timeline = moving_line(config, velocity=(0.2, -0.1, 0.05))
    chunk = timeline.plan.positions_at_steps(10, 50) + np.array([0.01, -0.01, 0.0])
    outcome = timeline.on_chunk(10 * DT + 0.05, validate_chunk(chunk, 10 * DT, config))
    d, b = outcome.delay_steps, outcome.blend_end_steps
    bound = outcome.eps_bound
    np.testing.assert_array_equal(bound[:d + 1], 0.0)
    np.testing.assert_array_equal(bound[d + 1:b + 1, :2], 0.02)
    np.testing.assert_array_equal(bound[b + 1:, :2], 0.004)
    np.testing.assert_array_equal(bound[:, 2], 0.0)


def test_a_chunk_during_the_ramp_in_from_outside_the_limits_is_inside_after_the_window():
    # reset() outside the limits ramps inside; a chunk arriving during that ramp blends from
    # the ramp, and every step after the frozen window is inside the limits.
    config = LipoConfig(joint_names=JOINTS, position_lower_rad=(-1.0, -1.0, -1.0),
                        position_upper_rad=(1.0, 1.0, 1.0))
    timeline = Timeline(config)
    timeline.reset(0.0, np.array([-1.3, 1.3, 0.0]))
    chunk = np.tile([-0.95, 0.95, 0.0], (50, 1))
    outcome = timeline.on_chunk(0.1, validate_chunk(chunk, 0.05, config))
    assert not outcome.ramp
    d = outcome.delay_steps
    free = outcome.plan.steps[d + 1:]
    assert np.min(outcome.plan.steps[:d + 1, 0]) < -1.0           # the ramp is still outside
    assert np.all(free >= -1.0) and np.all(free <= 1.0)


def test_a_task_space_tolerance_below_a_millimetre_is_enforced():
    from lipo_ros.core.kinematics import SerialChain
    from lipo_ros.core.task_space import TaskSpaceBound
    from urdf_fixtures import planar_arm_urdf

    bound = TaskSpaceBound(SerialChain(planar_arm_urdf(), 'world', 'tool'), list(JOINTS))
    config = LipoConfig(joint_names=JOINTS, task_space_tolerance_mm=0.5)
    timeline = moving_line(config, velocity=(0.2, -0.1, 0.05))
    timeline.task_space = bound
    chunk = timeline.plan.positions_at_steps(10, 50) + np.array([0.01, -0.01, 0.0])
    outcome = timeline.on_chunk(10 * DT + 0.05, validate_chunk(chunk, 10 * DT, config))
    assert np.max(bound.bound_m(outcome.q_ref, outcome.eps_bound)) <= 0.0005 * (1 + 1e-12)


@pytest.mark.parametrize('acceleration_limit', [5.0, 10.0, 20.0])
def test_bypass_into_a_position_limit_brakes_within_the_acceleration_fraction(
        acceleration_limit):
    # Stopping distances of the tracker's braking are exact for every speed, not only at whole
    # multiples of a dt: v^2 / 2a + v dt / 2 overshot a held target by up to a dt^2 / 8, and the
    # position clip then stopped the joint at 1.125x the fraction (found by review).
    worst = 0.0
    for upper in np.linspace(0.05, 0.6, 23):
        timeline, config = bypass_timeline(velocity_limit_rad_s=2.0,
                                           acceleration_limit_rad_s2=acceleration_limit,
                                           position_lower_rad=(-1.0, -1.0, -1.0),
                                           position_upper_rad=(float(upper), 1.0, 1.0))
        chunk = np.minimum(line_chunk(0.0, [0.0, 0.0, 0.0], [1.5, 0.0, 0.0], steps=60), upper)
        samples = timeline.on_chunk(0.05, validate_chunk(chunk, 0.0, config)).plan.samples
        assert samples[:, 0].max() <= upper
        worst = max(worst, float(rates(samples[:, :1])[1].max()))
    assert worst <= BYPASS_ACCELERATION_MARGIN * acceleration_limit * (1 + 1e-9)
    assert worst >= 0.9 * BYPASS_ACCELERATION_MARGIN * acceleration_limit   # it does brake


def test_an_acceleration_limit_alone_binds_in_the_qp_at_its_margin():
    # A 0.02 rad, 3 Hz motion (6.5 rad/s^2 on its samples) with only a 4 rad/s^2 limit: the QP
    # brings it to its margin of the limit within eps_path 0.01 and no further (the mutation
    # run had no case where this limit alone binds, so its units could be wrong unnoticed).
    outcome = sine_under_an_acceleration_limit_alone()
    assert outcome.smooth.status == 'solved'
    _, accel = rates(outcome.plan.samples[:, :1])
    bound = QP_ACCELERATION_MARGIN * 4.0
    assert accel.max() <= bound * (1 + 1e-6)
    assert accel.max() >= 0.95 * bound


def _braking_distance(speed, acceleration, dt):
    """Distance of the bypass tracker's discrete braking from ``speed`` (steps v dt, ...)."""
    step = acceleration * dt
    n = np.floor(speed / step)
    return dt * ((n + 1.0) * speed - step * n * (n + 1.0) / 2.0)


@pytest.mark.parametrize('dt', [1.0 / 10.0, 1.0 / 30.0, 1.0 / 50.0])
def test_the_discrete_braking_speed_is_the_fastest_that_stops_within_the_distance(dt):
    # From its definition, not its formula: braking by a dt per step from the speed covers at
    # most the distance, and 1e-9 faster covers more. Also at the distances where the speed
    # is a whole number of steps (a dt^2 n (n + 1) / 2, where the square root may round n
    # one too high): there it is exactly n a dt.
    rng = np.random.default_rng(20261218)
    acceleration = rng.uniform(0.5, 50.0, 3000)
    distance = rng.uniform(0.0, 2.0, 3000) ** 2
    speed = _discrete_braking_speed(distance, acceleration, dt)
    covered = _braking_distance(speed, acceleration, dt)
    assert np.all(covered <= distance * (1 + 1e-12) + 1e-15)
    assert np.all(_braking_distance(speed * (1 + 1e-9) + 1e-12, acceleration, dt) > distance)
    n = np.arange(0, 400, dtype=float)
    step = 7.5 * dt
    exact = _discrete_braking_speed(step * dt * n * (n + 1.0) / 2.0, np.full(n.size, 7.5), dt)
    np.testing.assert_allclose(exact, n * step, rtol=1e-12, atol=1e-15)


# ------------------------------------------------- second timeline run (89b0a24, mutkill2)
def test_a_timeline_before_reset_is_not_started_and_has_no_plan():
    # The smoother node waits for a joint state before reset(): until then `started` is what
    # it checks, and any use of the plan must say that reset comes first.
    timeline = Timeline(LipoConfig(joint_names=JOINTS))
    assert timeline.started is False
    with pytest.raises(RuntimeError, match=r'reset\(t, q\) must be called before use'):
        timeline.plan
    with pytest.raises(RuntimeError, match=r'reset\(t, q\) must be called before use'):
        timeline.tick(0.0)
    timeline.reset(0.0, np.zeros(3))
    assert timeline.started is True


def test_holding_is_false_until_a_hold_and_again_after_resume():
    # /diagnostics publishes `holding` as str(value): it must read False, not None.
    timeline = Timeline(LipoConfig(joint_names=JOINTS))
    timeline.reset(0.0, np.zeros(3))
    assert timeline.holding is False
    timeline.hold(0.5)
    assert timeline.holding is True
    timeline.resume(1.0)
    assert timeline.holding is False


@pytest.mark.parametrize('q', [np.zeros(2), np.zeros(4), np.zeros((1, 3)),
                               [0.0, np.nan, 0.0], [np.inf, 0.0, 0.0]])
@pytest.mark.parametrize('limits', [{}, {'position_lower_rad': (-1.0,) * 3,
                                         'position_upper_rad': (1.0,) * 3}])
def test_reset_rejects_a_position_of_the_wrong_shape_or_not_finite_by_name(q, limits):
    # A wrong-length joint state or a NaN must not become the plan; the node logs the message.
    timeline = Timeline(LipoConfig(joint_names=JOINTS, **limits))
    with pytest.raises(ValueError, match=r'^reset position must be 3 finite values, got '):
        timeline.reset(0.0, q)
    assert not timeline.started


def follow(config, latencies_s, dt=DT):
    """Return (timeline, outcomes): line chunks observed every execution horizon, on the grid."""
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    velocity = np.array([0.1, -0.05, 0.02])
    outcomes = []
    for index, latency in enumerate(latencies_s):
        t_obs = index * config.execution_horizon_steps * dt
        positions = velocity * t_obs + np.outer(np.arange(config.chunk_length_steps) * dt,
                                                velocity)
        outcomes.append(timeline.on_chunk(t_obs + latency,
                                          validate_chunk(positions, t_obs, config)))
    return timeline, outcomes


def test_the_latency_estimate_forgets_chunks_older_than_its_window():
    # "A high percentile of recent chunk latencies": with a window of 4 and the 100th
    # percentile, four fast chunks after slow ones bring the estimate (and with it the
    # request lead time) down to their latency. The outcome reports each chunk's own latency.
    config = LipoConfig(joint_names=JOINTS, latency_window=4, latency_percentile=100.0)
    latencies = [0.4, 0.3, 0.3, 0.3, 0.1, 0.1, 0.1, 0.1]
    timeline, outcomes = follow(config, latencies)
    for outcome, latency in zip(outcomes, latencies):
        assert outcome.latency_s == pytest.approx(latency, abs=1e-12)
    assert timeline.latency.estimate_s == pytest.approx(0.1, abs=1e-12)
    assert timeline.latency.num_samples == 4


@pytest.mark.parametrize('rate_hz', [10.0, 30.0, 50.0])
@pytest.mark.parametrize('latency_steps', [3, 6, 11])
def test_a_whole_step_latency_gets_the_smallest_window_that_covers_it(rate_hz, latency_steps):
    # Timing model: the window is ceil((latency + lookahead + lead) / dt) + 1 steps. A
    # latency plus horizon of exactly k steps (a simulated policy answering on its grid)
    # has sampled k steps, so the window is k + 1, not k + 2 (float rounding of k dt counts
    # as k: GRID_TOLERANCE_S). The same at a hold: it stops right after step k.
    dt = 1.0 / rate_hz
    config = LipoConfig(joint_names=JOINTS, action_period_s=dt, commit_lookahead_s=2 * dt,
                        command_lead_s=0.0, delay_steps=2, blend_end_steps=6)
    _, outcomes = follow(config, [latency_steps * dt] * 3, dt=dt)
    for outcome in outcomes:
        assert outcome.delay_steps == latency_steps + 2 + SWITCH_SUPPORT_STEPS


def test_a_gap_needing_a_whole_number_of_steps_gets_a_zone_of_that_many():
    # _transition_blend_end: a gap whose minimum-jerk duration is exactly k steps (to float
    # rounding) is closed in k steps, not k + 1; at k = the usable rest of the chunk it is
    # still accepted.
    from lipo_ros.core.plan import MIN_JERK_PEAK_VELOCITY, RATE_MARGIN
    timeline, config, chunk, t_obs = _offset_chunk(0.0)
    delay = timeline.on_chunk(t_obs + 0.05, validate_chunk(chunk, t_obs, config)).delay_steps
    velocity, _ = timeline.transition_limits()
    for zone in (20, 27, 50 - 2 - delay):
        gap = zone * DT * RATE_MARGIN * velocity[0] / MIN_JERK_PEAK_VELOCITY
        timeline, config, chunk, t_obs = _offset_chunk(gap)
        outcome = timeline.on_chunk(t_obs + 0.05, validate_chunk(chunk, t_obs, config))
        assert (outcome.delay_steps, outcome.blend_end_steps) == (delay, delay + zone)


def test_a_configured_blend_shorter_than_the_minimum_is_kept_where_the_chunk_holds_it():
    # blend_zone: min_blend_steps is the floor for a chunk too short for the configured blend;
    # a configured blend of 1 step that exactly reaches the last usable step stays 1 step.
    config = LipoConfig(joint_names=JOINTS, chunk_length_steps=12, delay_steps=5,
                        blend_end_steps=6, min_blend_steps=3, execution_horizon_steps=6)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    # 7.5 steps of latency on the grid: 8 steps committed, a window of 9, blend end 10.
    outcome = timeline.on_chunk(7.5 * DT, validate_chunk(np.zeros((12, 3)), 0.0, config))
    assert (outcome.delay_steps, outcome.blend_end_steps) == (9, 10)
    with pytest.raises(chunk_errors.StaleChunkError, match='no usable part is left'):
        timeline.on_chunk(6 * DT + 8.5 * DT, validate_chunk(np.zeros((12, 3)), 6 * DT, config))


def test_a_ramp_is_at_rest_two_steps_after_its_last_motion_step():
    # A ramp reaches its target at its last motion step; the plan then holds two samples
    # there (the Plan contract's minimum: the spline through them is at rest from the second
    # on). From then on the timeline says waiting, and a far chunk is ramped to again (at
    # rest) instead of rejected as a jump; one step before, it is still ramping.
    config = LipoConfig(joint_names=JOINTS)
    timeline = resting_timeline(config, np.zeros(3))
    outcome = timeline.on_chunk(2.0, validate_chunk(np.full((50, 3), 0.9), 1.9, config))
    assert outcome.ramp
    plan = outcome.plan
    spline = QuinticSpline.through_samples(plan.start_time_s - HISTORY_STEPS * DT, DT,
                                           plan.samples)
    at_rest = plan.motion_end_time_s + 2 * DT
    q, qd, qdd = spline.evaluate_many(np.arange(at_rest, at_rest + 0.1, 1.0 / 400.0))
    np.testing.assert_allclose(q, np.tile(plan.final_position, (q.shape[0], 1)), atol=1e-12)
    np.testing.assert_allclose(np.hstack([qd, qdd]), 0.0, atol=1e-9)
    assert timeline.state_at(at_rest - DT) == STATE_RAMPING
    assert timeline.state_at(at_rest + 1e-9) == STATE_WAITING
    far = validate_chunk(np.full((50, 3), -0.5), at_rest - 0.05, config)
    assert timeline.on_chunk(at_rest + 1e-9, far).ramp


def test_every_shape_the_measured_latencies_span_stays_set_up_for_the_next_chunk():
    # _prepare_next_shapes reserves room in the smoother's cache for all the shapes it sets
    # up: chunks at 40 steps of latency, then one at 4, span about 40 windows, 4 OSQP
    # problems each with both rate limits (160, more than the 64 the cache keeps by
    # default). After one tick, the next chunk at 4 steps must find its problem set up.
    config = LipoConfig(joint_names=JOINTS, chunk_length_steps=100, execution_horizon_steps=45,
                        velocity_limit_rad_s=2.0, acceleration_limit_rad_s2=40.0,
                        initial_latency_s=40 * DT)
    smoother = RecordingSmoother(time_limit_s=1.0)
    timeline = Timeline(config, smoother)
    timeline.reset(0.0, np.zeros(3))
    velocity = np.array([0.1, -0.05, 0.02])
    latencies = [40, 40, 40, 40, 4, 4]
    for index, latency in enumerate(latencies):
        t_obs = index * 45 * DT
        if index == len(latencies) - 1:
            timeline.tick(t_obs)
            smoother.unprepared = []
        positions = velocity * t_obs + np.outer(np.arange(100) * DT, velocity)
        timeline.on_chunk(t_obs + latency * DT, validate_chunk(positions, t_obs, config))
    assert smoother.unprepared == []


def test_the_first_chunk_at_the_longest_window_reset_prepares_needs_no_set_up():
    # _prepare_solver: reset() sets up delay_steps .. delay_steps + 5 wherever the chunk
    # can hold the window and the shortest blend (d + min_blend_steps <= steps - 2). A 15-step
    # chunk at 8.5 steps of latency, on the grid, gets d = 10 = 15 - 2 - 3: the last one.
    config = LipoConfig(joint_names=JOINTS, chunk_length_steps=15, execution_horizon_steps=8)
    smoother = stream(config, 8.5 * DT, 0.0, chunks=1, ticks=False)
    assert (smoother.solves, smoother.unprepared) == (1, [])


def test_a_chunk_stamped_at_its_arrival_is_not_from_the_future_even_with_no_tolerance():
    # max_future_stamp_s = 0 (allowed: synchronised clocks) rejects stamps after the arrival
    # only; a policy that stamps its observation at the arrival time (zero latency) is fine.
    config = LipoConfig(joint_names=JOINTS, max_future_stamp_s=0.0)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    outcome = timeline.on_chunk(0.5, validate_chunk(np.zeros((50, 3)), 0.5, config))
    assert outcome.latency_s == 0.0
    with pytest.raises(chunk_errors.FutureChunkError, match='in the future'):
        timeline.on_chunk(0.6, validate_chunk(np.zeros((50, 3)), 0.6 + 1e-6, config))


def test_a_chunk_observed_up_to_one_step_before_a_reset_is_accepted():
    # The staleness check allows one step before the origin (the observation of the tick
    # just before reset); exactly one step is still inside, more is stale.
    config = LipoConfig(joint_names=JOINTS)
    timeline = Timeline(config)
    timeline.reset(1.0, np.zeros(3))
    with pytest.raises(chunk_errors.StaleChunkError, match='older than the running plan'):
        timeline.on_chunk(1.1, validate_chunk(np.zeros((50, 3)), 1.0 - 1.01 * DT, config))
    outcome = timeline.on_chunk(1.1, validate_chunk(np.zeros((50, 3)),
                                                    1.0 - config.action_period_s, config))
    assert not outcome.ramp


# ------------------------------------------------------- review of the equivalents (review-eq)
@pytest.mark.parametrize('horizon, first_obs_steps', [
    ({}, -1),                                                # observed one step before reset
    ({'commit_lookahead_s': 0.0, 'command_lead_s': 0.0}, 0),  # no commit horizon (allowed)
])
def test_a_ramp_from_rest_keeps_the_previous_plans_samples_before_its_start(
        horizon, first_obs_steps):
    # Module docstring: every plan is sampled on one grid and a new plan equals the old one on
    # every sample it shares with it. A start-up ramp after a starvation stop is no exception:
    # its history rows are the stopped plan's samples at the same grid times (the end of its
    # stop tail), bit for bit. The cases are the two where those rows are not all the rest
    # position: a first chunk observed exactly one step before reset (its plan sits one step
    # before the reset's grid index), and a far chunk arriving exactly at the rest time with
    # no commit horizon.
    config = LipoConfig(joint_names=JOINTS, solver_time_limit_s=1.0, **horizon)
    timeline = Timeline(config)
    timeline.reset(1.0, np.zeros(3))
    t_obs = 1.0 + first_obs_steps * config.action_period_s
    moving = line_chunk(t_obs, np.zeros(3), [0.3, -0.2, 0.1])
    stopped = timeline.on_chunk(t_obs + 0.1, validate_chunk(moving, t_obs, config)).plan
    far = validate_chunk(np.full((50, 3), 0.9), stopped.rest_time_s - 0.1, config)
    outcome = timeline.on_chunk(stopped.rest_time_s, far)
    assert outcome.ramp
    ramp = outcome.plan
    first_step = round((ramp.start_time_s - stopped.start_time_s) / DT)
    np.testing.assert_array_equal(
        ramp.samples[:HISTORY_STEPS + 1],
        stopped.positions_at_steps(first_step - HISTORY_STEPS, HISTORY_STEPS + 1))
    # The stop tail still moves within two steps of those rows (else the case tests nothing).
    nearby = stopped.positions_at_steps(first_step - HISTORY_STEPS - 2, HISTORY_STEPS + 3)
    assert np.ptp(nearby[:, 0]) > 1e-5


def test_a_ramp_of_exactly_the_longest_allowed_duration_is_made():
    # _startup_ramp's docstring: ramps go "only up to max_ramp_duration_s: farther is a
    # reject". A ramp whose rate-bounded duration is exactly the maximum (here 3 s, velocity
    # bound: 1.875 d / (0.9 v) = 3 s for d = 0.72 rad at 0.5 rad/s) is made; a hair longer is
    # rejected.
    from lipo_ros.core.plan import MIN_JERK_PEAK_VELOCITY, ramp_duration_s, RATE_MARGIN
    config = LipoConfig(joint_names=JOINTS, max_ramp_duration_s=3.0)
    timeline = resting_timeline(config, np.zeros(3))
    velocity, acceleration = timeline.ramp_limits()
    distance = 3.0 * RATE_MARGIN * velocity[0] / MIN_JERK_PEAK_VELOCITY
    target = np.array([distance, 0.0, 0.0])
    assert ramp_duration_s(target, velocity, acceleration) == 3.0   # the boundary, exactly
    outcome = timeline.on_chunk(2.0, validate_chunk(np.tile(target, (50, 1)), 1.9, config))
    assert outcome.ramp
    np.testing.assert_array_equal(outcome.plan.final_position, target)
    timeline = resting_timeline(config, np.zeros(3))
    longer = np.tile(target * (1.0 + 1e-9), (50, 1))
    with pytest.raises(chunk_errors.RampTooLongError, match='would take 3.0 s'):
        timeline.on_chunk(2.0, validate_chunk(longer, 1.9, config))


def test_a_tick_that_requests_nothing_says_false():
    # TickResult.request_chunk is declared bool (like `holding`, read by the node and the
    # offline tools); a tick with nothing to request returns False, not another falsy value.
    config = LipoConfig(joint_names=JOINTS)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    assert timeline.tick(0.0).request_chunk is True
    assert timeline.tick(DT).request_chunk is False     # the request is outstanding


def first_request_step(timeline, first_step, last_step, dt):
    """Return the first grid step in [first_step, last_step] at which a tick requests."""
    for step in range(first_step, last_step + 1):
        if timeline.tick(step * dt).request_chunk:
            return step
    return None


def test_the_request_goes_out_when_the_plan_ends_exactly_within_the_lead():
    # Timing model: request when the plan's non-tail part ends *within* L_est + b dt + margin.
    # On a 10 Hz grid with whole-step values (simulated time, a policy answering on its grid)
    # the boundary is a tick: a 20-step plan from 0 with 1 + 6 + 1 steps of lead requests at
    # step 11, where exactly 8 steps are left (bit for bit in floats: 1.9 - 1.1 == 0.8 here).
    dt = 0.1
    config = LipoConfig(joint_names=JOINTS, action_period_s=dt, chunk_length_steps=20,
                        delay_steps=5, blend_end_steps=6, execution_horizon_steps=20,
                        initial_latency_s=dt, request_margin_s=dt)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    plan = timeline.on_chunk(dt, validate_chunk(line_chunk(0.0, np.zeros(3), [0.05, 0.0, 0.0],
                                                           steps=20), 0.0, config)).plan
    lead_s = timeline.latency.estimate_s + 6 * dt + config.request_margin_s
    assert plan.motion_end_time_s - 11 * dt == lead_s        # the boundary, exactly
    assert first_request_step(timeline, 2, 19, dt) == 11


def test_a_ramp_requests_when_it_ends_exactly_within_the_latency_and_margin():
    # The same rule while ramping (Timeline.tick: rule (b) without the blend, the ramp's end
    # within L_est + margin): at 10 Hz with 2 + 3 steps (0.2 + 0.3 == 0.5 in floats), the
    # ramp's tick exactly 5 steps before its end requests.
    dt = 0.1
    config = LipoConfig(joint_names=JOINTS, action_period_s=dt, chunk_length_steps=20,
                        delay_steps=5, blend_end_steps=6, execution_horizon_steps=20,
                        initial_latency_s=2 * dt, request_margin_s=3 * dt)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    outcome = timeline.on_chunk(2.0, validate_chunk(np.full((20, 3), 1.5), 1.9, config))
    assert outcome.ramp
    end_step = round(outcome.plan.motion_end_time_s / dt)
    lead_s = timeline.latency.estimate_s + config.request_margin_s
    assert outcome.plan.motion_end_time_s - (end_step - 5) * dt == lead_s   # exactly
    first = round(outcome.plan.start_time_s / dt)
    assert first_request_step(timeline, first, end_step, dt) == end_step - 5


def test_a_rejected_chunk_observed_one_step_before_the_request_frees_it():
    # on_chunk: a rejected chunk that answers the outstanding request frees it, so the next
    # tick asks again at once instead of after request_timeout_s. A chunk answers the request
    # if it was observed at most one step before it (the policy's observation of the tick
    # before); exactly one step before is the policy stamping the previous grid tick.
    config = LipoConfig(joint_names=JOINTS)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    t_request = 1.0
    assert timeline.tick(t_request).request_chunk
    too_far = validate_chunk(np.full((50, 3), 3.5), t_request - config.action_period_s, config)
    with pytest.raises(chunk_errors.RampTooFarError):
        timeline.on_chunk(t_request + 0.1, too_far)
    assert timeline.tick(t_request + 0.1 + DT).request_chunk
    # An older chunk does not answer it: the request stays outstanding until its timeout.
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    assert timeline.tick(t_request).request_chunk
    older = validate_chunk(np.full((50, 3), 3.5), t_request - 1.01 * DT, config)
    with pytest.raises(chunk_errors.RampTooFarError):
        timeline.on_chunk(t_request + 0.1, older)
    assert not timeline.tick(t_request + 0.1 + DT).request_chunk


@pytest.mark.parametrize('how', ['reset outside the limits', 'a far chunk at rest'])
def test_an_operator_hold_during_a_ramp_stops_it_smoothly(how):
    # hold(): "bring the arm smoothly to rest from what is already committed", in every state,
    # ramping included (a ramp after reset outside the limits or to a far chunk). The stop
    # keeps the ramp up to the commit step bit for bit and comes to rest.
    config = LipoConfig(joint_names=JOINTS, position_lower_rad=(-1.0,) * 3,
                        position_upper_rad=(1.0,) * 3)
    if how == 'reset outside the limits':
        timeline = Timeline(config)
        ramp = timeline.reset(0.0, np.array([1.3, 0.0, 0.0]))
    else:
        timeline = resting_timeline(config, np.zeros(3))
        ramp = timeline.on_chunk(2.0, validate_chunk(np.full((50, 3), 0.9), 1.9, config)).plan
    assert ramp.source == 'ramp'
    t = ramp.start_time_s + 10 * DT
    assert timeline.state_at(t) == STATE_RAMPING
    stop = timeline.hold(t)
    assert stop.source == 'stop' and timeline.holding
    kept = HISTORY_STEPS + 11
    np.testing.assert_array_equal(stop.samples[:kept], ramp.samples[:kept])
    np.testing.assert_array_equal(stop.samples[-3:], np.tile(stop.final_position, (3, 1)))
