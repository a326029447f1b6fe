"""
The safety envelope in the core (issue 13): plausible chunks, bounded rate-limited ramps.

Also: stop tails within the velocity / acceleration limits, a start outside the limits, the
rate limits in bypass, the URDF's joint limits.

Rates are checked on the 30 Hz plan and on the quintic spline the interpolator lays through
it, sampled at 400 Hz (QuinticSpline.through_samples, the follower's spline).
"""

from hypothesis import given, HealthCheck, settings, strategies as st
from lipo_ros.core import chunk as chunk_errors
from lipo_ros.core.chunk import validate_chunk
from lipo_ros.core.config import LipoConfig
from lipo_ros.core.kinematics import KinematicsError, urdf_joint_limits
from lipo_ros.core.plan import (DEFAULT_STOP_ACCELERATION_RAD_S2, MAX_STOP_TAIL_STEPS,
                                RateLimits, stop_tail)
from lipo_ros.core.qp import HISTORY_STEPS
from lipo_ros.core.spline import QuinticSpline
from lipo_ros.core.timeline import STATE_RAMPING, Timeline
import numpy as np
import pytest
from urdf_fixtures import planar_arm_urdf

JOINTS = ('j1', 'j2', 'j3')
DT = 1.0 / 30.0
RATE_400HZ_S = 1.0 / 400.0
# The 400 Hz spline may exceed a limit by float rounding only.
RATE_RTOL = 1e-9


def spline_rates(plan, from_s=-np.inf):
    """Return (q, qd, qdd) of the plan's quintic spline at 400 Hz from from_s on."""
    spline = QuinticSpline.through_samples(plan.start_time_s - HISTORY_STEPS * plan.dt_s,
                                           plan.dt_s, np.asarray(plan.samples))
    times = np.arange(max(spline.start_time_s, from_s), spline.end_time_s, RATE_400HZ_S)
    return spline.evaluate_many(times)


def sample_rates(samples, first_row=0):
    """Return the largest |velocity| and |acceleration| per joint of 30 Hz samples."""
    samples = np.asarray(samples)[first_row:]
    return (np.max(np.abs(np.diff(samples, axis=0)), axis=0) / DT,
            np.max(np.abs(np.diff(samples, n=2, axis=0)), axis=0) / DT ** 2)


def at_rest(timeline, q, t_rest=3.0):
    """Reset at q, then let the timeline idle (no chunk) until t_rest."""
    timeline.reset(0.0, q)
    for t in np.arange(0.0, t_rest, 1.0 / 30.0):
        timeline.tick(t)
    return t_rest


def assert_within(rates, velocity, acceleration):
    _, qd, qdd = rates
    assert np.all(np.abs(qd) <= np.asarray(velocity) * (1 + RATE_RTOL)), np.max(np.abs(qd))
    assert np.all(np.abs(qdd) <= np.asarray(acceleration) * (1 + RATE_RTOL)), (
        np.max(np.abs(qdd)))


# ------------------------------------------------------------------------- plausibility
@pytest.mark.parametrize('value', [1e200, -1e308, 1e3, 57.3 * 0.5, 12.6])
def test_a_chunk_beyond_the_plausibility_bound_is_rejected_without_limits(value):
    # Old code: validated, then ramped to at rest (1e3 rad: an hour-long ramp; 1e200: the
    # ramp's np.linspace raised and ended the node).
    config = LipoConfig(joint_names=JOINTS)
    assert not config.has_position_limits
    positions = np.zeros((50, 3))
    positions[10:, 1] = value
    with pytest.raises(chunk_errors.ImplausibleChunkError, match='max_abs_position_rad') as info:
        validate_chunk(positions, 0.0, config)
    assert info.value.reason == 'implausible_position' and "'j2'" in str(info.value)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=3,
                max_size=3),
       st.floats(min_value=0.1, max_value=100.0))
def test_plausibility_bound_rejects_exactly_what_exceeds_it(row, bound):
    config = LipoConfig(joint_names=JOINTS, max_abs_position_rad=bound)
    positions = np.tile(np.asarray(row), (50, 1))
    if np.max(np.abs(row)) > bound:
        with pytest.raises(chunk_errors.ImplausibleChunkError):
            validate_chunk(positions, 0.0, config)
    else:
        np.testing.assert_array_equal(validate_chunk(positions, 0.0, config).positions,
                                      positions)


# --------------------------------------------------------------------------- ramp bounds
def test_at_rest_a_chunk_beyond_the_ramp_distance_is_rejected_not_ramped_to():
    config = LipoConfig(joint_names=JOINTS)
    timeline = Timeline(config)
    t = at_rest(timeline, np.zeros(3))
    plan = timeline.plan
    far = np.full((50, 3), 0.1)
    far[:, 0] = config.max_ramp_distance_rad + 0.5    # plausible, but a 3.7 rad trip
    with pytest.raises(chunk_errors.RampTooFarError, match='max_ramp_distance_rad'):
        timeline.on_chunk(t, validate_chunk(far, t - 0.05, config))
    assert timeline.plan is plan


def test_a_ramp_longer_than_max_ramp_duration_is_rejected_and_accepted_ones_are_bounded():
    config = LipoConfig(joint_names=JOINTS, startup_max_velocity_rad_s=0.1)
    timeline = Timeline(config)
    t = at_rest(timeline, np.zeros(3))
    plan = timeline.plan
    # 3 rad at 0.1 rad/s: a 62 s ramp.
    with pytest.raises(chunk_errors.RampTooLongError, match='max_ramp_duration_s'):
        timeline.on_chunk(t, validate_chunk(np.full((50, 3), 3.0), t - 0.05, config))
    assert timeline.plan is plan
    # The longest accepted ramp at the defaults: max_ramp_distance_rad, bounded in length.
    config = LipoConfig(joint_names=JOINTS)
    timeline = Timeline(config)
    t = at_rest(timeline, np.zeros(3))
    outcome = timeline.on_chunk(t, validate_chunk(np.full((50, 3), 3.2), t - 0.05, config))
    assert outcome.ramp
    assert outcome.plan.num_steps <= config.max_ramp_duration_s / DT + 4


@pytest.mark.parametrize('velocity, acceleration, startup', [
    (2.0, 5.0, {'startup_max_velocity_rad_s': 2.0, 'startup_max_acceleration_rad_s2': 20.0}),
    (None, None, {}),   # the defaults: 0.5 rad/s, 1 rad/s^2
])
def test_the_ramp_stays_within_velocity_and_acceleration_at_30hz_and_400hz(
        velocity, acceleration, startup):
    # Old code sized the ramp from the velocity only: 0.6 rad at 2 rad/s peaked at
    # 10.9 rad/s^2, past a 5 rad/s^2 limit (and past 1 rad/s^2 at the defaults: 2.7).
    config = LipoConfig(joint_names=JOINTS, velocity_limit_rad_s=velocity,
                        acceleration_limit_rad_s2=acceleration, **startup)
    timeline = Timeline(config)
    t = at_rest(timeline, np.zeros(3))
    target = np.array([0.6, -0.3, 0.05])
    outcome = timeline.on_chunk(t, validate_chunk(np.tile(target, (50, 1)), t - 0.05, config))
    assert outcome.ramp
    v_max, a_max = timeline.ramp_limits()
    np.testing.assert_allclose(outcome.plan.final_position, target, rtol=0, atol=1e-12)
    speed, accel = sample_rates(outcome.plan.samples)
    assert np.all(speed <= v_max) and np.all(accel <= a_max)
    assert_within(spline_rates(outcome.plan), v_max, a_max)
    # It is a ramp, not a crawl: one of the bounds is nearly used.
    _, qd, qdd = spline_rates(outcome.plan)
    assert max(np.max(np.abs(qd)) / v_max[0], np.max(np.abs(qdd)) / a_max[0]) > 0.8


# ----------------------------------------------------------------------------- stop tail
def moving_timeline(config, speed):
    """Return a timeline following a straight line at ``speed`` rad/s (joints 1, 2)."""
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    times = np.arange(50) * DT
    line = np.zeros((50, 3))
    line[:, 0] = speed * times
    line[:, 1] = -0.5 * speed * times
    # The first chunk starts at the arm (no ramp): the plan follows the line from step 0.
    outcome = timeline.on_chunk(0.1, validate_chunk(line, 0.0, config))
    assert not outcome.ramp
    return timeline, outcome


@pytest.mark.parametrize('velocity, acceleration, speed', [(3.0, 4.0, 1.8), (None, None, 2.2)])
def test_stop_tails_stay_within_the_limits_or_the_default_deceleration(
        velocity, acceleration, speed):
    # Old code: the 15-step tail always, decelerating at 2.65 rad/s^2 per rad/s on its
    # samples: 4.8 rad/s^2 from 1.8 rad/s (limit 4), 5.8 from 2.2 (5 without limits).
    config = LipoConfig(joint_names=JOINTS, velocity_limit_rad_s=velocity,
                        acceleration_limit_rad_s2=acceleration, solver_time_limit_s=1.0)
    v_max = np.inf if velocity is None else velocity
    a_max = DEFAULT_STOP_ACCELERATION_RAD_S2 if acceleration is None else acceleration
    timeline, outcome = moving_timeline(config, speed)
    plan = outcome.plan
    tail_from = HISTORY_STEPS + plan.motion_steps
    # Starvation: the chunk plan's own tail.
    assert plan.num_steps > plan.motion_steps + config.stop_tail_steps
    speed, accel = sample_rates(plan.samples, tail_from - 2)
    assert np.all(speed <= v_max) and np.all(accel <= a_max)
    assert_within(spline_rates(plan, plan.motion_end_time_s), v_max, a_max)
    # Operator hold on the straight line (the blend from rest into the moving line, longer
    # with the transition limits, is over by 1.1 s; during it see test_core_transition).
    held = timeline.hold(1.2)
    cut = HISTORY_STEPS + held.motion_steps
    speed, accel = sample_rates(held.samples, cut - 2)
    assert np.all(speed <= v_max) and np.all(accel <= a_max)
    assert_within(spline_rates(held, held.start_time_s + (held.motion_steps - 1) * DT),
                  v_max, a_max)
    assert held.num_steps < held.motion_steps + MAX_STOP_TAIL_STEPS + 3


def test_the_stop_tail_keeps_its_configured_length_when_that_is_within_the_limits():
    history = np.array([[0.0], [0.01], [0.02]])   # 0.3 rad/s
    limits = RateLimits(DT, np.array([2.0]), np.array([20.0]))
    np.testing.assert_array_equal(stop_tail(history, 15, limits=limits),
                                  stop_tail(history, 15))
    assert stop_tail(history, 15).shape == (17, 1)


# ------------------------------------------------------------------- start outside limits
def test_a_start_outside_the_limits_begins_at_the_measured_position_and_ramps_inside():
    # Old code: reset clipped 1.3 to 1.0, so the first command jumped by 0.3 rad.
    config = LipoConfig(joint_names=JOINTS, position_lower_rad=[-1.0] * 3,
                        position_upper_rad=[1.0] * 3, velocity_limit_rad_s=0.4,
                        acceleration_limit_rad_s2=0.8)
    timeline = Timeline(config)
    measured = np.array([1.3, 0.2, -1.05])
    plan = timeline.reset(0.0, measured)
    np.testing.assert_array_equal(plan.samples[:HISTORY_STEPS + 1], np.tile(measured, (4, 1)))
    np.testing.assert_array_equal(plan.final_position, [1.0, 0.2, -1.0])
    q, qd, qdd = spline_rates(plan)
    np.testing.assert_array_equal(q[0], measured)
    v_max, a_max = timeline.ramp_limits()
    assert_within((q, qd, qdd), v_max, a_max)
    assert timeline.state_at(0.1) == STATE_RAMPING
    # Never farther out than it started.
    # (up to the 0.4 µrad the five-point knot derivatives undershoot at the start)
    assert np.all(q[:, 0] <= 1.3 + 1e-6) and np.all(q[:, 2] >= -1.05 - 1e-6)
    # Inside the limits: a plain hold, as before.
    assert timeline.reset(0.0, [0.5, 0.2, -0.5]).source == 'hold'


# -------------------------------------------------------------------------------- bypass
def test_bypass_skips_the_blend_and_the_qp_but_not_the_rate_limits():
    # Old code: a 0.45 rad offset in bypass commanded the raw jump (13.5 rad/s on the plan).
    config = LipoConfig(joint_names=JOINTS, velocity_limit_rad_s=1.0,
                        acceleration_limit_rad_s2=10.0)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    timeline.smoothing_enabled = False
    chunk = np.zeros((50, 3))
    chunk[:, 0] = 0.45
    outcome = timeline.on_chunk(0.05, validate_chunk(chunk, 0.0, config))
    assert outcome.smooth is None and not outcome.ramp
    plan = outcome.plan
    speed, accel = sample_rates(plan.samples)
    assert np.all(speed <= 1.0) and np.all(accel <= 10.0)
    assert_within(spline_rates(plan), 1.0, 10.0)
    # It still goes where the chunk says.
    np.testing.assert_allclose(plan.steps[plan.motion_steps - 1], chunk[-1], atol=1e-3)


# ----------------------------------------------------------------------------- URDF limits
def test_urdf_joint_limits_per_joint_nan_where_the_urdf_gives_none():
    limits = urdf_joint_limits(planar_arm_urdf(), ['j1', 'j3', 'finger_joint', 'absent'])
    np.testing.assert_array_equal(limits.lower_rad, [-2.5, np.nan, 0.0, np.nan])
    np.testing.assert_array_equal(limits.upper_rad, [2.5, np.nan, 0.04, np.nan])
    np.testing.assert_array_equal(limits.velocity_rad_s, [1.0, np.nan, 1.0, np.nan])
    with pytest.raises(KinematicsError, match='not valid XML'):
        urdf_joint_limits('<robot', ['j1'])
    bad = planar_arm_urdf().replace('lower="-2.5" upper="2.5"', 'lower="2.5" upper="-2.5"', 1)
    with pytest.raises(KinematicsError, match="joint 'j1'"):
        urdf_joint_limits(bad, ['j1'])
