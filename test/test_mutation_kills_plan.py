"""
core/plan.py's Plan and stop tail directly (the timeline tests reach them only through plans).

Written from the mutants that survived test_core_timeline.py and test_timing_invariants.py;
see docs/testing.md.
"""

import math

from lipo_ros.core.config import LipoConfig
from lipo_ros.core.plan import (DEFAULT_STOP_ACCELERATION_RAD_S2, HISTORY_STEPS,
                                MAX_STOP_TAIL_STEPS, Plan, RATE_MARGIN, RateLimits,
                                stop_limits_for, stop_tail, STOP_TAIL_GROWTH,
                                third_difference_matrix)
import numpy as np
from numpy.testing import assert_allclose
import pytest

DT = 1.0 / 30.0


def moving_plan(motion_steps=12, frozen_steps=4, sequence=7):
    """Return a plan ramping two joints (0.02 rad per step on one, -0.01 on the other)."""
    steps = np.arange(-HISTORY_STEPS, motion_steps + 4)
    ramp = np.clip(steps, 0, motion_steps - 1)[:, None] * np.array([0.02, -0.01]) + 0.3
    return Plan(start_time_s=5.0, dt_s=DT, samples=ramp, motion_steps=motion_steps,
                frozen_steps=frozen_steps, source='chunk', sequence=sequence)


@pytest.mark.parametrize('num_samples', [2, 3, 4, 6])
def test_third_differences_of_every_window(num_samples):
    matrix = third_difference_matrix(num_samples)
    assert matrix.shape == (max(num_samples - 3, 0), num_samples)
    positions = np.arange(num_samples, dtype=float) ** 3        # third difference 6
    assert_allclose(matrix @ positions, np.full(max(num_samples - 3, 0), 6.0), rtol=0,
                    atol=1e-12)
    for row in range(num_samples - 3):
        expected = np.zeros(num_samples)
        expected[row:row + 4] = (-1.0, 3.0, -3.0, 1.0)
        np.testing.assert_array_equal(matrix[row], expected)


def test_plan_rejections_say_what_is_wrong():
    with pytest.raises(ValueError) as raised:
        Plan(start_time_s=0.0, dt_s=DT, samples=np.zeros((HISTORY_STEPS + 2, 2)),
             motion_steps=0)
    assert str(raised.value) == (f'plan samples must be (>= {HISTORY_STEPS + 3}, J), '
                                 f'got ({HISTORY_STEPS + 2}, 2)')
    with pytest.raises(ValueError) as raised:
        Plan(start_time_s=0.0, dt_s=DT, samples=np.zeros(HISTORY_STEPS + 3), motion_steps=0)
    assert str(raised.value) == (f'plan samples must be (>= {HISTORY_STEPS + 3}, J), '
                                 f'got ({HISTORY_STEPS + 3},)')
    samples = np.zeros((HISTORY_STEPS + 3, 2))
    samples[-1, 1] = np.nan
    with pytest.raises(ValueError) as raised:
        Plan(start_time_s=0.0, dt_s=DT, samples=samples, motion_steps=0)
    assert str(raised.value) == 'plan samples must be finite'


def test_the_shortest_plan_is_accepted_and_read_only():
    plan = Plan(start_time_s=0.0, dt_s=DT, samples=np.zeros((HISTORY_STEPS + 3, 2)),
                motion_steps=0)
    assert plan.num_steps == 3
    with pytest.raises(ValueError):
        plan.samples[0, 0] = 1.0


def test_a_hold_plan_holds_its_position():
    plan = Plan.hold(2.0, DT, [0.1, -0.2])
    assert (plan.source, plan.sequence) == ('hold', 0)
    assert (plan.motion_steps, plan.frozen_steps) == (0, 0)
    assert plan.samples.shape == (HISTORY_STEPS + 3, 2) and plan.num_steps == 3
    np.testing.assert_array_equal(plan.samples, np.tile([0.1, -0.2], (HISTORY_STEPS + 3, 1)))
    assert Plan.hold(2.0, DT, [[0.1], [-0.2]], sequence=3).sequence == 3
    assert plan.rest_time_s == pytest.approx(2.0 + 2 * DT, abs=1e-12)


def test_positions_at_steps_hold_the_ends():
    plan = moving_plan()
    rows = plan.samples
    np.testing.assert_array_equal(plan.positions_at_steps(-HISTORY_STEPS, 2), rows[:2])
    np.testing.assert_array_equal(plan.positions_at_steps(-HISTORY_STEPS - 2, 3),
                                  rows[[0, 0, 0]])
    np.testing.assert_array_equal(plan.positions_at_steps(plan.num_steps - 2, 2), rows[-2:])
    np.testing.assert_array_equal(plan.positions_at_steps(plan.num_steps - 1, 3),
                                  rows[[-1, -1, -1]])
    copy = plan.positions_at_steps(0, 3)
    copy[0, 0] = 9.0                       # a copy: the plan stays as it was
    assert plan.samples[HISTORY_STEPS, 0] == 0.3


def test_step_at_counts_from_the_plan_start():
    plan = moving_plan()
    assert plan.step_at(5.0 + 2.5 * DT) == pytest.approx(2.5, abs=1e-9)


@pytest.mark.parametrize('step', [-3, 0, 5, 1000])
def test_a_stopped_plan_keeps_the_past_and_comes_to_rest(step):
    plan = moving_plan()
    stopped = plan.stopped_at(step, 4, sequence=9)
    cut = int(np.clip(step, 0, plan.num_steps - 1))
    np.testing.assert_array_equal(stopped.samples[:HISTORY_STEPS + cut + 1],
                                  plan.samples[:HISTORY_STEPS + cut + 1])
    assert stopped.samples.shape[0] == HISTORY_STEPS + cut + 1 + 4 + 2
    np.testing.assert_array_equal(stopped.samples[-3], stopped.samples[-1])
    assert (stopped.source, stopped.sequence) == ('stop', 9)
    assert stopped.motion_steps == min(cut + 1, plan.motion_steps)
    assert stopped.frozen_steps == min(plan.frozen_steps, cut + 1)
    assert (stopped.start_time_s, stopped.dt_s) == (plan.start_time_s, plan.dt_s)
    assert plan.stopped_at(step, 4).sequence == 0


def test_a_stop_toward_a_limit_ends_at_the_limit_on_either_side():
    plan = moving_plan()
    lower, upper = np.array([-1.0, 0.24]), np.array([0.45, 1.0])
    stopped = plan.stopped_at(8, 6, lower=lower, upper=upper)
    tail = stopped.samples[HISTORY_STEPS + 9:]
    assert np.all(tail <= upper) and np.all(tail >= lower)
    free = plan.stopped_at(8, 6)
    free_tail = free.samples[HISTORY_STEPS + 9:]
    assert free_tail[:, 0].max() > upper[0] and free_tail[:, 1].min() < lower[1]
    assert tail[:, 0].max() == upper[0] and tail[:, 1].min() == lower[1]


def test_positions_at_steps_hold_the_first_and_last_row_of_any_samples():
    # Rows all different (a valid plan's first rows and last rows repeat, which would hide
    # a clip to the second or the second-to-last row).
    samples = np.arange(2.0 * (HISTORY_STEPS + 5)).reshape(-1, 2) ** 2
    plan = Plan(start_time_s=0.0, dt_s=DT, samples=samples, motion_steps=3)
    np.testing.assert_array_equal(plan.positions_at_steps(-HISTORY_STEPS - 2, 4),
                                  samples[[0, 0, 0, 1]])
    np.testing.assert_array_equal(plan.positions_at_steps(plan.num_steps - 2, 4),
                                  samples[[-2, -1, -1, -1]])


def test_rate_excess_is_each_difference_over_the_margin_times_its_limit():
    # Rows 0..4 with first differences 3, 0, 1, 2 and second differences -3, 1, 1 (dt 0.5):
    # velocities 6, 0, 2, 4 rad/s, accelerations -12, 4, 4 rad/s^2.
    samples = np.array([[0.0], [3.0], [3.0], [4.0], [6.0]])
    limits = RateLimits(0.5, np.array([2.0]), np.array([8.0]))
    margin = RATE_MARGIN
    # From row 0: every difference counts.
    np.testing.assert_allclose(limits.excess(samples, 0), (6.0 / (2.0 * margin),
                                                           12.0 / (8.0 * margin)), rtol=1e-12)
    # From row 3: the differences that involve row 3 or 4 (velocity 2, 4; acceleration 4, 4).
    np.testing.assert_allclose(limits.excess(samples, 3), (4.0 / (2.0 * margin),
                                                           4.0 / (8.0 * margin)), rtol=1e-12)
    # From row 2: velocities 0, 2, 4 and accelerations -12 (rows 0-2), 4, 4.
    np.testing.assert_allclose(limits.excess(samples, 2), (4.0 / (2.0 * margin),
                                                           12.0 / (8.0 * margin)), rtol=1e-12)
    # Nothing at or after first_row: nothing exceeds (0, not 1: well within).
    assert limits.excess(samples, 5) == (0.0, 0.0)
    assert RateLimits(0.5).excess(samples, 0) == (0.0, 0.0)        # no limits, no excess
    assert RateLimits(0.5, acceleration_rad_s2=np.array([8.0])).excess(samples, 3)[0] == 0.0
    assert RateLimits(0.5, velocity_rad_s=np.array([2.0])).excess(samples, 3)[1] == 0.0


def test_stop_limits_come_from_the_config_or_the_default_stop_deceleration():
    config = LipoConfig(joint_names=('arm', 'gripper'), passthrough_joints=('gripper',))
    limits = stop_limits_for(config)
    assert limits.dt_s == config.action_period_s and limits.velocity_rad_s is None
    np.testing.assert_array_equal(limits.acceleration_rad_s2,
                                  [DEFAULT_STOP_ACCELERATION_RAD_S2, np.inf])
    limited = config.replace(velocity_limit_rad_s=(1.5, 2.5),
                             acceleration_limit_rad_s2=(10.0, 30.0))
    limits = stop_limits_for(limited)
    np.testing.assert_array_equal(limits.velocity_rad_s, [1.5, 2.5])
    np.testing.assert_array_equal(limits.acceleration_rad_s2, [10.0, 30.0])


def series_of_tail_lengths(first):
    """Return the stop tail lengths stop_tail tries: first, then x 1.5 up to the maximum."""
    lengths = [first]
    while lengths[-1] < MAX_STOP_TAIL_STEPS:
        lengths.append(min(int(math.ceil(lengths[-1] * STOP_TAIL_GROWTH)),
                           MAX_STOP_TAIL_STEPS))
    return lengths


def excess_of(history, tail, limits):
    return limits.excess(np.vstack([history, tail]), HISTORY_STEPS)


@pytest.mark.parametrize('speed', [0.4, 0.8, 1.3])
def test_a_rate_bounded_stop_is_the_shortest_of_the_series_within_both_limits(speed):
    # From a steady speed (0.4-1.3 rad/s, below the 1.5 rad/s limit) the configured 4-step
    # tail decelerates too hard for 2 rad/s^2: the stop is the first longer tail of the
    # series that meets both limits (module docstring).
    history = np.array([[0.0], [speed * DT], [2 * speed * DT]])
    limits = RateLimits(DT, np.array([1.5]), np.array([2.0]))
    tail = stop_tail(history, 4, limits=limits)
    within = [n for n in series_of_tail_lengths(4)
              if max(excess_of(history, stop_tail(history, n), limits)) <= 1.0]
    assert within and within[0] > 4
    assert len(tail) == within[0] + 2
    assert max(excess_of(history, tail, limits)) <= 1.0


def test_a_stop_from_beyond_the_velocity_limit_is_the_shortest_within_acceleration():
    # Already at 2 rad/s with a 1 rad/s limit: no stop meets the velocity limit (its first
    # sample moves on at the speed it has); the stop is the shortest tail of the series
    # within the acceleration limit, not one of seconds.
    speed = 2.0
    history = np.array([[0.0], [speed * DT], [2 * speed * DT]])
    limits = RateLimits(DT, np.array([1.0]), np.array([4.0]))
    tail = stop_tail(history, 4, limits=limits)
    lengths = series_of_tail_lengths(4)
    excesses = [excess_of(history, stop_tail(history, n), limits) for n in lengths]
    assert all(velocity > 1.0 for velocity, _ in excesses)
    first_within = next(n for n, (_, acceleration) in zip(lengths, excesses)
                        if acceleration <= 1.0)
    assert first_within > 4
    assert len(tail) == first_within + 2
    assert excess_of(history, tail, limits)[1] <= 1.0


def test_a_stop_after_a_step_in_the_executed_samples_does_not_grow_to_seconds():
    # A gripper that closed in one step: the executed samples' own second difference is far
    # beyond the limit and no tail can undo it; the stop stays short (one growth step at
    # most: the second try shows no gain) instead of MAX_STOP_TAIL_STEPS.
    history = np.array([[0.0], [0.0], [0.04]])
    limits = RateLimits(DT, None, np.array([2.0]))
    tail = stop_tail(history, 4, limits=limits)
    assert excess_of(history, tail, limits)[1] > 1.0
    assert len(tail) <= series_of_tail_lengths(4)[1] + 2


def test_a_stop_no_tail_can_make_gentle_enough_is_the_longest_tail():
    # 3 rad/s against 0.01 rad/s^2: even MAX_STOP_TAIL_STEPS (10 s) decelerates far harder,
    # and each longer try still gains: the longest tail is returned (a stop, not nothing).
    history = np.array([[0.0], [3.0 * DT], [6.0 * DT]])
    limits = RateLimits(DT, None, np.array([0.01]))
    tail = stop_tail(history, 4, limits=limits)
    assert tail.shape == (MAX_STOP_TAIL_STEPS + 2, 1)
    assert np.all(np.isfinite(tail)) and tail[-1, 0] == tail[-3, 0]
