"""Tests of PlanFollower: the interpolator's plan switches, sampling and position guard."""

from hypothesis import given, HealthCheck, settings, strategies as st
from lipo_ros.core.follower import GUARD_FADE_S, JOIN_SMOOTH_KNOTS, PlanFollower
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
    earlier = follower.sample(t_switch - 0.01)
    follower.set_plan(t_switch, new_t0, DT, new_plan)
    assert follower.num_switches == 2
    assert_same_state(follower.sample(t_switch), before_switch)
    # Limits from both sides: 1e-10 s times the jerk (< 1e5 rad/s^3 here) is below these.
    just_after = follower.sample(t_switch + 1e-10)
    for left, right, atol in zip(just_before, just_after, (1e-9, 1e-7, 1e-4)):
        assert_allclose(left, right, rtol=0, atol=atol)
    # Samples before the switch time still come from the old trajectory (which runs through
    # the old plan's samples after the full step it took to leave the held start).
    assert_same_state(follower.sample(t_switch - 0.01), earlier)
    old_times = np.arange(2, 7) * DT
    assert_allclose([follower.sample(t)[0] for t in old_times], old_plan[2:7], rtol=0,
                    atol=1e-12)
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


def sample_at_400_hz(follower, start, end):
    """Return the follower's (q, qd, qdd) at 400 Hz ticks in [start, end), each (K, J)."""
    times = np.arange(start, end, TICK)
    samples = [follower.sample(t) for t in times]
    return times, tuple(np.array(part) for part in zip(*samples))


def test_a_clamped_joint_fades_its_motion_and_back_continuously():
    # A plan that leaves the upper limit of joint 0 (a plan bug the guard must survive): it
    # goes through 0.5 at about 3 rad/s, stays out for 0.3 s and comes back.
    lower = np.array([-1.0, -1.0])
    upper = np.array([0.5, 1.0])
    follower = PlanFollower(2, lower_limits=lower, upper_limits=upper)
    times = np.arange(30) * DT                    # one peak, at 0.25 s
    positions = np.column_stack([0.3 + 0.35 * np.sin(2 * np.pi * 1.0 * times),
                                 np.linspace(0.0, 0.3, 30)])
    follower.set_plan(0.0, 0.0, DT, positions)
    spline = follower.spline
    ticks, (q, qd, qdd) = sample_at_400_hz(follower, 0.0, spline.end_time_s)
    raw_q, raw_qd, raw_qdd = spline.evaluate_many(ticks)
    outside = raw_q[:, 0] > upper[0]
    assert outside.sum() > 50
    assert follower.num_clamped_samples == outside.sum()
    first_out, last_out = np.flatnonzero(outside)[[0, -1]]
    assert np.all(outside[first_out:last_out + 1])         # one excursion
    assert np.all(q <= upper) and np.all(q >= lower)
    assert_allclose(q[outside, 0], 0.5, rtol=0, atol=0)
    # Joint 1 never reaches a limit and is not touched.
    # (evaluate and evaluate_many round differently: 1e-12 relative.)
    for got, expected in zip((q, qd, qdd), (raw_q, raw_qd, raw_qdd)):
        assert_allclose(got[:, 1], expected[:, 1], rtol=1e-12, atol=1e-15)
    # Bounded per-tick changes: the spline's own plus the fade (|qd| * tick / fade time).
    fade = TICK / GUARD_FADE_S
    for got, raw in ((qd, raw_qd), (qdd, raw_qdd)):
        bound = np.abs(raw[:-1, 0]) * fade + np.abs(np.diff(raw[:, 0])) + 1e-12
        assert np.all(np.abs(np.diff(got[:, 0])) <= bound)
    # Zeroing would step qd by the full velocity at the limit (about 3 rad/s); the fade by an
    # eighth of it per tick.
    assert np.max(np.abs(np.diff(qd[:, 0]))) < 0.2 * np.max(np.abs(raw_qd[:, 0]))
    # Once the fade is over the clamped joint reports no motion; after it left the limit and
    # faded back it reports the spline's exactly.
    fade_ticks = int(round(GUARD_FADE_S / TICK)) + 1     # + 1: the ratio rounds
    assert np.all(qd[first_out + fade_ticks:last_out + 1, 0] == 0.0)
    assert np.all(qdd[first_out + fade_ticks:last_out + 1, 0] == 0.0)
    back = last_out + 1 + fade_ticks
    assert_allclose(qd[back:, 0], raw_qd[back:, 0], rtol=1e-12, atol=1e-15)
    assert_allclose(qdd[back:, 0], raw_qdd[back:, 0], rtol=1e-12, atol=1e-15)


def test_rounding_at_a_touched_limit_is_not_a_clamp():
    follower = PlanFollower(1, lower_limits=[0.0], upper_limits=[0.5])
    follower.reset(0.0, [0.5])
    q, qd, qdd = follower.sample(1.0)
    assert q[0] == 0.5 and follower.num_clamped_samples == 0


@st.composite
def plans_touching_limits(draw):
    """Return (positions, lower, upper): plans clipped to or touching their limits."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    num_joints = int(rng.integers(1, 5))
    positions = random_plan(rng, num_joints, num_moving=int(rng.integers(8, 50)),
                            num_tail=int(rng.integers(0, 5)))
    positions = positions + rng.normal(0.0, rng.uniform(0, 5e-3), positions.shape)
    if draw(st.booleans()):
        lower = np.quantile(positions, rng.uniform(0, 0.3), axis=0)
        upper = np.quantile(positions, rng.uniform(0.7, 1.0), axis=0)
        positions = np.clip(positions, lower, upper)
    else:
        lower, upper = positions.min(axis=0), positions.max(axis=0)
    return positions, lower, upper


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plan=plans_touching_limits(), shift=st.integers(1, 5), offset=st.floats(0.0, 0.7))
def test_the_guard_never_fires_on_plans_inside_the_limits(plan, shift, offset):
    # Knots inside the limits (some on them): the limit-aware splines stay inside, through a
    # start from rest and through a switch to a successor that shares the samples.
    positions, lower, upper = plan
    follower = PlanFollower(positions.shape[1], lower_limits=lower, upper_limits=upper)
    follower.reset(0.0, positions[0])
    follower.set_plan(0.0, 0.0, DT, positions)
    t_switch = (shift + offset) * DT
    _, (q_before, _, _) = sample_at_400_hz(follower, 0.0, t_switch)
    follower.set_plan(t_switch, shift * DT, DT, positions[shift:])
    ticks, (q, qd, qdd) = sample_at_400_hz(follower, t_switch, follower.spline.end_time_s)
    assert follower.num_clamped_samples == 0
    assert np.all(q <= upper) and np.all(q >= lower)
    assert np.all(q_before <= upper) and np.all(q_before >= lower)
    # Nothing was changed by the guard (from the switch knot on the newest spline is sampled).
    after = ticks >= follower.last_switch_time_s
    for got, expected in zip((q, qd, qdd), follower.spline.evaluate_many(ticks[after])):
        assert_allclose(got[after], expected, rtol=1e-12, atol=1e-12)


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
    # A plan that agrees keeps the quarter-step rule: joined at the next knot 0.4 dt away.
    later_state = follower.sample(t_switch + DT)
    follower.set_plan(t_switch + DT, 0.0, DT, late)
    for min_gap_s, same in ((0.25 * DT, True), (DT, False)):
        expected = QuinticSpline.from_state(t_switch + DT, *later_state, 0.0, DT, late,
                                            min_first_gap_s=min_gap_s,
                                            smooth_knots=JOIN_SMOOTH_KNOTS)
        difference = np.max(np.abs(follower.sample(t_switch + 1.5 * DT)[0]
                                   - expected.evaluate(t_switch + 1.5 * DT)[0]))
        assert (difference <= 1e-9) == same


def test_a_start_outside_the_limits_comes_back_in_without_a_jump_and_never_goes_farther():
    # The smoother starts from the measured state (1.3 rad, upper limit 1.0) and ramps
    # inside; clipping the first sample to 1.0 would be a 0.3 rad step at the output.
    follower = PlanFollower(1, lower_limits=[-1.0], upper_limits=[1.0])
    ramp = np.linspace(1.3, 0.9, 20)[:, None]
    follower.set_plan(0.0, 0.0, DT, np.vstack([ramp, ramp[-1:], ramp[-1:]]))
    q = np.array([follower.sample(k / 400.0)[0][0] for k in range(300)])
    assert q[0] == 1.3
    assert np.max(np.abs(np.diff(q))) < 0.01
    assert follower.num_clamped_samples == 0
    # A plan that turns outward again is held where it was, not let farther out.
    follower = PlanFollower(1, lower_limits=[-1.0], upper_limits=[1.0])
    out_and_back = np.concatenate([np.linspace(1.3, 1.1, 6), np.linspace(1.1, 1.5, 10)])
    follower.set_plan(0.0, 0.0, DT, np.vstack([out_and_back[:, None]] + [[[1.5]]] * 2))
    q = np.array([follower.sample(k / 400.0)[0][0] for k in range(200)])
    assert q[0] == 1.3 and np.max(q) <= 1.3 + 1e-12
    assert follower.num_clamped_samples > 0


@pytest.mark.parametrize('seed', SEEDS)
def test_sample_many_equals_sample_across_a_switch_and_at_the_guard(seed):
    # A window tick's times (0.1 s of them + the point) straddling a pending switch knot, and
    # a plan that leaves the limits (the guard's fade): the same as one sample() per time.
    rng = np.random.default_rng(seed)
    plan = random_plan(rng, 4)
    lower, upper = plan.min(axis=0) + 0.05, plan.max(axis=0) + 1.0
    looped = PlanFollower(4, lower_limits=lower, upper_limits=upper)
    batched = PlanFollower(4, lower_limits=lower, upper_limits=upper)
    for follower in (looped, batched):
        follower.reset(0.0, plan[0])
        follower.set_plan(0.0, 0.0, DT, plan)
    offsets = np.append(0.01 * np.arange(11), TICK)
    t = 0.2
    while t < 1.2:
        if abs(t - 0.5) < TICK / 2:     # a new plan, switching a knot or more ahead of t
            other = plan + rng.uniform(-0.1, 0.1, plan.shape[1])
            switch = [f.set_plan(t + TICK, 0.0, DT, other) for f in (looped, batched)]
            assert switch[0] == switch[1] and t < switch[0] < t + 0.1
        times = t + offsets
        rows = [looped.sample(float(time)) for time in times]
        expected = tuple(np.array(field) for field in zip(*rows))
        assert_same_state(batched.sample_many(times), expected, atol=1e-12)
        t += TICK
    assert batched.num_clamped_samples == looped.num_clamped_samples > 0


def test_a_plan_entirely_in_the_past_that_ends_elsewhere_is_joined_over_a_full_step():
    # Review finding: no knot ahead counted as agreeing, so the spline came to rest on a last
    # sample 0.2 rad away within a quarter step (14 rad/s, 1700 rad/s^2).
    dt = 0.1
    follower = PlanFollower(1)
    follower.reset(0.0, [0.0])
    follower.set_plan(0.0, 0.0, dt, np.zeros((12, 1)))
    past = np.full((5, 1), 0.2)
    switch = follower.set_plan(1.074, 0.0, dt, past)
    times = switch + np.linspace(0.0, 2 * dt, 401)
    q, qd, qdd = follower.sample_many(times)
    assert np.max(np.abs(qd)) < 4.0 and np.max(np.abs(qdd)) < 100.0
    np.testing.assert_allclose(q[-1], [0.2], atol=1e-12)


@pytest.mark.parametrize('t0, dt', [(np.inf, DT), (0.0, 0.0), (0.0, np.nan), (-1e300, DT)])
def test_bad_plan_times_raise_value_error_before_any_arithmetic(t0, dt):
    follower = PlanFollower(1)
    follower.reset(0.0, [0.0])
    with pytest.raises(ValueError):
        follower.prepare_switch(0.5, t0, dt, np.zeros((5, 1)))


def test_a_switch_prepared_before_a_reset_is_refused_and_the_generation_tells():
    follower = PlanFollower(1)
    follower.reset(0.0, [0.0])
    switch = follower.prepare_switch(0.1, 0.0, DT, np.zeros((10, 1)))
    assert switch.generation == follower.generation
    follower.reset(0.2, [0.0])
    assert switch.generation != follower.generation
    with pytest.raises(RuntimeError):
        follower.apply(switch)


@pytest.mark.parametrize('seed', SEEDS)
def test_a_late_switch_keeps_what_was_sampled_and_joins_no_rougher_than_the_plan(seed):
    # As on the latency sweep: a chunk observed at t_o arrives late, its plan keeps the old
    # samples up to the window d and blends away after; the interpolator switches about 1.4
    # steps before the end of the window, where the running spline's segment already leans
    # on the old plan's sample d + 1. Everything sampled stays bit for bit, the switch is C2,
    # and the 400 Hz jerk around it is below the one of the spline through the samples the
    # arm executes. (With five-point knots after the join, 1.14-1.18 times that spline's.)
    rng = np.random.default_rng(seed)
    num_joints, start, delay = 3, 20, 7
    old_plan = random_plan(rng, num_joints, num_moving=76)
    new_plan = old_plan[start:start + 50].copy()
    s = np.clip((np.arange(50) - delay) / 6.0, 0.0, 1.0)
    new_plan += np.outer(s ** 3 * (10 - 15 * s + 6 * s * s), rng.uniform(-0.1, 0.1, num_joints))
    follower = PlanFollower(num_joints)
    follower.reset(0.0, old_plan[0])
    follower.set_plan(0.0, 0.0, DT, old_plan)
    t_o = start * DT
    ticks = np.arange(round((t_o - DT) / TICK), round((t_o + 20 * DT) / TICK)) * TICK
    t_switch = t_o + (delay - 1.4) * DT
    sampled = ticks[ticks < t_switch]
    before = [follower.sample(t) for t in sampled]
    first_unused = sampled[-1] + TICK
    follower.set_plan(first_unused, t_o, DT, new_plan)
    for t, state in zip(sampled, before):
        assert_same_state(follower.sample(t), state)
    just_before = follower.sample(first_unused - 1e-10)
    just_after = follower.sample(first_unused + 1e-10)
    for left, right, atol in zip(just_before, just_after, (1e-9, 1e-7, 1e-4)):
        assert_allclose(left, right, rtol=0, atol=atol)
    knots = t_o + np.arange(delay, 50) * DT
    assert_allclose([follower.sample(t)[0] for t in knots], new_plan[delay:], rtol=0,
                    atol=1e-12)
    window = ticks[(ticks >= t_switch - DT) & (ticks < t_switch + 3 * DT)]
    q = np.array([follower.sample(t)[0] for t in window])
    executed = QuinticSpline.through_samples(0.0, DT, np.vstack((old_plan[:start], new_plan)))

    def rms_jerk(positions):
        return np.sqrt(np.mean((np.diff(positions, 3, axis=0) / TICK ** 3) ** 2))

    assert rms_jerk(q) < 0.9 * rms_jerk(executed.evaluate_many(window)[0])
