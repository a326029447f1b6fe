"""The blend into a chunk near the plan respects the transition limits (issue 13, item 4)."""

from hypothesis import given, HealthCheck, settings, strategies as st
from lipo_ros.core import chunk as chunk_errors
from lipo_ros.core.chunk import validate_chunk
from lipo_ros.core.config import LipoConfig
from lipo_ros.core.qp import HISTORY_STEPS
from lipo_ros.core.spline import QuinticSpline
from lipo_ros.core.timeline import Timeline
import numpy as np
import pytest

JOINTS = ('j1', 'j2', 'j3')
# The 400 Hz spline through the samples overshoots their differences by a few per cent; the
# zone is sized with a 0.9 margin (core/plan.py RATE_MARGIN), so the limit itself must hold.
SPLINE_TOLERANCE = 1.0
LIMITED = {'velocity_limit_rad_s': 2.0, 'acceleration_limit_rad_s2': 20.0}


def _peaks(plan):
    """Return (sampled velocity, sampled acceleration, 400 Hz velocity, 400 Hz acceleration)."""
    dt = plan.dt_s
    samples = plan.samples
    spline = QuinticSpline.through_samples(plan.start_time_s - HISTORY_STEPS * dt, dt, samples)
    times = np.arange(spline.start_time_s, spline.end_time_s, 1.0 / 400.0)
    _, qd, qdd = spline.evaluate_many(times)
    return (np.abs(np.diff(samples, axis=0)).max(axis=0) / dt,
            np.abs(np.diff(samples, 2, axis=0)).max(axis=0) / dt ** 2,
            np.abs(qd).max(axis=0), np.abs(qdd).max(axis=0))


def _transition(offset, velocity_rad_s=0.0, **overrides):
    """Return (timeline, outcome) of a chunk ``offset`` from a plan moving at velocity_rad_s."""
    config = LipoConfig(joint_names=JOINTS, **overrides)
    dt = config.action_period_s
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))

    def chunk_at(t_obs, shift):
        times = t_obs + dt * np.arange(config.chunk_length_steps)
        return validate_chunk(velocity_rad_s * times[:, None] + shift, t_obs, config)

    timeline.on_chunk(0.1, chunk_at(0.0, np.zeros(3)))
    # Moving (the first plan has not run out): the blend, not a start-up ramp.
    return timeline, timeline.on_chunk(0.5, chunk_at(0.4, np.asarray(offset)))


def _limits(config):
    velocity = min(config.transition_max_velocity_rad_s,
                   config.velocity_limit_rad_s[0] if config.velocity_limit_rad_s else np.inf)
    acceleration = min(config.transition_max_acceleration_rad_s2,
                       config.acceleration_limit_rad_s2[0]
                       if config.acceleration_limit_rad_s2 else np.inf)
    return velocity, acceleration


@pytest.mark.parametrize('overrides', [{}, LIMITED], ids=['defaults', 'limits_2_20'])
@pytest.mark.parametrize('gap', [0.02, 0.1, 0.2, 0.3, 0.4, 0.49, 0.5])
def test_blend_of_a_gap_up_to_the_jump_threshold_stays_within_the_limits(gap, overrides):
    # On the old code 0.49 rad was blended over the 5-step zone: 3.68 rad/s, 99.6 rad/s^2.
    timeline, outcome = _transition([gap, -0.5 * gap, 0.0], **overrides)
    assert not outcome.ramp
    velocity, acceleration = _limits(timeline.config)
    sampled_v, sampled_a, spline_v, spline_a = _peaks(outcome.plan)
    assert np.all(sampled_v <= velocity) and np.all(spline_v <= velocity * SPLINE_TOLERANCE)
    assert np.all(sampled_a <= acceleration)
    assert np.all(spline_a <= acceleration * SPLINE_TOLERANCE)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
# Up to 0.45 rad: the moving plan and chunk differ by a few mrad more at the first free step.
@given(st.lists(st.floats(-0.45, 0.45), min_size=3, max_size=3),
       st.floats(-0.3, 0.3), st.booleans())
def test_random_gaps_on_a_moving_arm_stay_within_the_limits(offset, velocity, limited):
    overrides = LIMITED if limited else {}
    timeline, outcome = _transition(offset, velocity, **overrides)
    max_velocity, max_acceleration = _limits(timeline.config)
    # The chunk's own motion adds to the blend's: |velocity| on top of the transition.
    sampled_v, sampled_a, spline_v, spline_a = _peaks(outcome.plan)
    assert np.all(spline_v <= max_velocity + abs(velocity) * 1.05)
    assert np.all(spline_a <= max_acceleration * SPLINE_TOLERANCE)
    assert np.all(sampled_a <= max_acceleration)


@pytest.mark.parametrize('gap', [0.02, 0.05, 0.1, 0.2])
def test_small_offsets_keep_the_configured_blend_at_the_default_settings(gap):
    # Real-looking transitions are not slowed down: bit for bit the plan without the bounds.
    _, outcome = _transition([gap, 0.0, -gap])
    _, unbounded = _transition([gap, 0.0, -gap], transition_max_velocity_rad_s=1e4,
                               transition_max_acceleration_rad_s2=1e5)
    config = LipoConfig(joint_names=JOINTS)
    assert outcome.blend_end_steps - outcome.delay_steps == (config.blend_end_steps
                                                             - config.delay_steps)
    np.testing.assert_array_equal(outcome.plan.samples, unbounded.plan.samples)


def test_a_gap_too_large_for_the_chunk_is_rejected_while_moving_and_ramped_at_rest():
    # At 0.3 rad/s, 0.45 rad needs 3.1 s of blend; a 50-step chunk leaves 1.4 s.
    overrides = {'velocity_limit_rad_s': 0.3}
    with pytest.raises(chunk_errors.ChunkJumpError, match='transition limits'):
        _transition([0.45, 0.0, 0.0], **overrides)

    config = LipoConfig(joint_names=JOINTS, **overrides)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    far = np.tile([0.45, 0.0, 0.0], (config.chunk_length_steps, 1))
    outcome = timeline.on_chunk(0.5, validate_chunk(far, 0.4, config))
    assert outcome.ramp
    sampled_v, sampled_a, spline_v, spline_a = _peaks(outcome.plan)
    assert np.all(spline_v <= 0.3) and np.all(spline_a <= config.startup_max_acceleration_rad_s2)
