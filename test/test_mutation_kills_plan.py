"""
core/plan.py's Plan and stop tail directly (the timeline tests reach them only through plans).

Written from the mutants that survived test_core_timeline.py and test_timing_invariants.py;
see docs/testing.md.
"""

from lipo_ros.core.plan import HISTORY_STEPS, Plan, third_difference_matrix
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
