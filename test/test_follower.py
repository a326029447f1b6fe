"""Tests of PlanFollower: the interpolator's plan switches, sampling and position guard."""

from lipo_ros.core.follower import PlanFollower
from lipo_ros.core.spline import QuinticSpline
import numpy as np
from numpy.testing import assert_allclose
import pytest

DT = 1.0 / 30.0
TICK = 1.0 / 400.0
SEEDS = [0, 1, 2]


def random_plan(rng, num_joints, num_moving=30, num_tail=4):
    """Return smooth random positions (num_moving + num_tail, J) ending in a held tail."""
    times = np.arange(num_moving)[:, None] * DT
    frequency = rng.uniform(0.3, 1.5, num_joints) * 2.0 * np.pi
    moving = (rng.uniform(-1, 1, num_joints)
              + rng.uniform(0.1, 0.6, num_joints) * np.sin(frequency * times))
    return np.vstack([moving, np.repeat(moving[-1:], num_tail, axis=0)])


def assert_same_state(got, expected, atol=1e-12):
    """Assert (q, qd, qdd) tuples agree."""
    for got_part, expected_part in zip(got, expected):
        assert_allclose(got_part, expected_part, rtol=0, atol=atol)


def test_sample_before_any_trajectory_raises():
    follower = PlanFollower(3)
    assert not follower.has_plan
    with pytest.raises(RuntimeError, match='reset'):
        follower.sample(0.0)
    with pytest.raises(RuntimeError):
        follower.plan_end_time_s


def test_reset_holds_and_clears_the_plan():
    follower = PlanFollower(2)
    follower.set_plan(0.0, 0.0, DT, np.ones((5, 2)))
    assert follower.has_plan
    follower.reset(1.0, [0.3, -0.4])
    assert not follower.has_plan
    for t in (0.0, 1.0, 7.0):
        q, qd, qdd = follower.sample(t)
        assert_allclose(q, [0.3, -0.4], rtol=0, atol=0)
        assert not qd.any() and not qdd.any()
    assert follower.plan_end_time_s == 1.0


@pytest.mark.parametrize('bad', [np.zeros(3), np.zeros((4, 2)), np.zeros((0, 3)),
                                 np.array([[0.0, 0.0, np.nan]] * 4), np.full((2, 3), np.inf)])
def test_bad_plan_positions_raise_value_error(bad):
    follower = PlanFollower(3)
    follower.reset(0.0, np.zeros(3))
    with pytest.raises(ValueError):
        follower.set_plan(0.1, 0.0, DT, bad)
    assert follower.num_switches == 0 and not follower.has_plan


def test_first_plan_without_reset_is_followed_as_is():
    rng = np.random.default_rng(20)
    positions = random_plan(rng, 4)
    follower = PlanFollower(4)
    follower.set_plan(5.0, 5.0, DT, positions)
    times = 5.0 + np.arange(len(positions)) * DT
    q = np.array([follower.sample(t)[0] for t in times])
    assert_allclose(q, positions, rtol=0, atol=1e-12)


@pytest.mark.parametrize('seed', SEEDS)
def test_switch_to_a_different_plan_is_c2(seed):
    rng = np.random.default_rng(seed)
    num_joints = int(rng.integers(1, 8))
    old_plan = random_plan(rng, num_joints, num_moving=40)
    follower = PlanFollower(num_joints)
    follower.reset(0.0, old_plan[0])
    follower.set_plan(0.0, 0.0, DT, old_plan)
    # A LiPo-like successor: starts 6 steps later on the grid, shares 5 frozen samples, then
    # jumps away (the blend would not be this abrupt; the switch must cope anyway).
    new_t0 = 6 * DT
    new_plan = old_plan[6:36].copy()
    new_plan[5:] += rng.uniform(-0.3, 0.3, num_joints)
    t_switch = new_t0 + 1.3 * DT + rng.uniform(0, TICK)
    before_switch = follower.sample(t_switch)
    just_before = follower.sample(t_switch - 1e-10)
    follower.set_plan(t_switch, new_t0, DT, new_plan)
    assert follower.num_switches == 2
    assert_same_state(follower.sample(t_switch), before_switch)
    # Limits from both sides: 1e-10 s times the jerk (< 1e5 rad/s^3 here) is below these.
    just_after = follower.sample(t_switch + 1e-10)
    for left, right, atol in zip(just_before, just_after, (1e-9, 1e-7, 1e-4)):
        assert_allclose(left, right, rtol=0, atol=atol)
    # Samples before the switch time still come from the old trajectory.
    old_spline = QuinticSpline.through_samples(0.0, DT, old_plan)
    assert_same_state(follower.sample(t_switch - 0.01), old_spline.evaluate(t_switch - 0.01))
    # After the switch the trajectory runs exactly through the new plan's samples.
    later_times = new_t0 + np.arange(3, len(new_plan)) * DT
    q = np.array([follower.sample(t)[0] for t in later_times])
    assert_allclose(q, new_plan[3:], rtol=0, atol=1e-12)


def test_switch_at_a_time_the_new_plan_disagrees_with_is_still_c2():
    rng = np.random.default_rng(21)
    follower = PlanFollower(3)
    follower.set_plan(0.0, 0.0, DT, random_plan(rng, 3))
    t_switch = 0.4
    state = follower.sample(t_switch)
    unrelated_plan = random_plan(rng, 3) + 0.5
    follower.set_plan(t_switch, 0.2, DT, unrelated_plan)
    assert_same_state(follower.sample(t_switch), state)


@pytest.mark.parametrize('seed', SEEDS)
def test_streaming_switches_at_400_hz_never_jump(seed):
    # A plan every 4 action periods, each switched in at a jittered tick inside the new plan's
    # frozen samples; at every switch the output must be what the old trajectory gave.
    rng = np.random.default_rng(seed)
    num_joints = int(rng.integers(1, 8))
    base = random_plan(rng, num_joints, num_moving=200, num_tail=4)
    follower = PlanFollower(num_joints)
    follower.reset(0.0, base[0])
    follower.set_plan(0.0, 0.0, DT, base[:40])
    tick_time = 0.0
    plan = base[:40]
    plan_t0 = 0.0
    for chunk_index in range(1, 30):
        new_t0 = chunk_index * 4 * DT
        start = chunk_index * 4
        new_plan = base[start:start + 40].copy()
        shift = int(round((new_t0 - plan_t0) / DT))
        new_plan[:5] = plan[shift:shift + 5]   # frozen: copied from the current plan
        new_plan[8:] += rng.normal(scale=0.02, size=num_joints)
        while tick_time < new_t0 + DT:
            tick_time += TICK + rng.uniform(-2e-4, 2e-4)
            follower.sample(tick_time)
        before = follower.sample(tick_time)
        follower.set_plan(tick_time, new_t0, DT, new_plan)
        assert_same_state(follower.sample(tick_time), before)
        plan, plan_t0 = new_plan, new_t0
    assert follower.num_switches == 30


def test_clamp_zeroes_motion_of_clamped_joints_only():
    lower = np.array([-1.0, -1.0])
    upper = np.array([0.5, 1.0])
    follower = PlanFollower(2, lower_limits=lower, upper_limits=upper)
    positions = np.column_stack([np.linspace(0.0, 0.9, 10), np.linspace(0.0, 0.3, 10)])
    follower.set_plan(0.0, 0.0, DT, np.vstack([positions, positions[-1:]]))
    q, qd, qdd = follower.sample(8.5 * DT)
    unclamped = follower.spline.evaluate(8.5 * DT)
    assert q[0] == 0.5 and qd[0] == 0.0 and qdd[0] == 0.0
    assert_allclose(q[1], unclamped[0][1], rtol=0, atol=0)
    assert qd[1] == unclamped[1][1] and qd[1] > 0
    assert follower.num_clamped_samples == 1
    follower.sample(2 * DT)
    assert follower.num_clamped_samples == 1


def test_invalid_limits_raise():
    with pytest.raises(ValueError):
        PlanFollower(2, lower_limits=[0.0, 1.0], upper_limits=[1.0, 0.0])
    with pytest.raises(ValueError):
        PlanFollower(2, lower_limits=[0.0])
    with pytest.raises(ValueError):
        PlanFollower(0)


def test_plan_end_time_is_when_the_plan_comes_to_rest():
    rng = np.random.default_rng(22)
    positions = random_plan(rng, 3, num_moving=20, num_tail=6)
    follower = PlanFollower(3)
    follower.reset(0.0, positions[0])
    follower.set_plan(0.0, 0.0, DT, positions)
    # Knot 21 is the first whose two neighbours on each side all equal the final sample.
    assert follower.plan_end_time_s == pytest.approx(21 * DT, abs=1e-12)
    q, qd, qdd = follower.sample(follower.plan_end_time_s + 0.5 * DT)
    assert_allclose(q, positions[-1], rtol=0, atol=1e-15)
    assert np.abs(qd).max() < 1e-12 and np.abs(qdd).max() < 1e-9


def test_a_late_plan_that_disagrees_is_joined_over_a_full_step():
    # A plan that reaches the interpolator after its frozen window no longer matches the
    # running trajectory at the next knot; joining it within a quarter step would need a
    # huge acceleration, over at least one step it stays moderate (and C2 at the switch).
    rng = np.random.default_rng(5)
    positions = random_plan(rng, 2, num_moving=40)
    follower = PlanFollower(2)
    follower.reset(0.0, positions[0])
    follower.set_plan(0.0, 0.0, DT, positions)
    t_switch = 10.6 * DT                       # next knot 0.4 dt away
    state = follower.sample(t_switch)
    late = positions.copy()
    late[11:] += 0.01                          # differs from the knot right after the switch
    follower.set_plan(t_switch, 0.0, DT, late)
    assert_same_state(follower.sample(t_switch), state)
    times = t_switch + np.arange(1, 40) * (DT / 13.0)
    accelerations = np.array([follower.sample(t)[2] for t in times])
    assert np.max(np.abs(accelerations - state[2])) < 80.0
    # Without the rule (quarter-step join) the same switch needs far more.
    quick = QuinticSpline.from_state(t_switch, *state, 0.0, DT, late, min_first_gap_s=0.25 * DT)
    _, _, quick_acc = quick.evaluate_many(times)
    assert np.max(np.abs(quick_acc - state[2])) > 3 * np.max(np.abs(accelerations - state[2]))
    # A plan that agrees keeps the quarter-step rule and reproduces the running spline.
    follower.set_plan(t_switch + DT, 0.0, DT, late)
    np.testing.assert_allclose(follower.sample(t_switch + 1.5 * DT)[0],
                               QuinticSpline.from_state(t_switch, *state, 0.0, DT, late,
                                                        min_first_gap_s=DT).evaluate(
                                   t_switch + 1.5 * DT)[0], atol=1e-9)
