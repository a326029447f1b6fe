"""The rate guard (core/guard.py): whatever the plan does, the samples stay within the limits."""

import math

from hypothesis import assume, example, given, HealthCheck, settings, strategies as st
from lipo_ros.core.follower import PlanFollower
from lipo_ros.core.guard import (POSITION_TOLERANCE_RAD, START_PERIODS, stopping_distance,
                                 VELOCITY_TOLERANCE_RAD_S)
import numpy as np
import pytest

DT = 1.0 / 30.0
TICK = 1.0 / 400.0
VELOCITY = np.array([2.0, 1.5, 2.0])
ACCELERATION = np.array([20.0, 15.0, 30.0])
LOWER = np.array([-1.0, -1.2, -0.8])
UPPER = np.array([1.2, 1.0, 1.3])


def guarded(**kwargs):
    return PlanFollower(3, guard_period_s=TICK, velocity_limits=VELOCITY,
                        acceleration_limits=ACCELERATION, **kwargs)


def smooth_plan(t0, steps=100, scale=1.0, phase=0.0):
    """Return a plan from rest well within VELOCITY / ACCELERATION (about 0.5 / 0.7)."""
    t = DT * np.arange(steps)[:, None]
    return scale * np.array([0.3, -0.2, 0.25]) * (1.0 - np.cos(1.5 * t + phase))


def assert_within_limits(times, q, qd, qdd, velocity=VELOCITY, acceleration=ACCELERATION,
                         tolerance=1e-9, residual_rad=POSITION_TOLERANCE_RAD):
    """Assert the samples stay within the limits and continuous between consecutive times."""
    h = np.diff(times)[:, None]
    speed = np.max(np.abs(qd) / velocity)
    assert speed <= 1 + tolerance, f'speed {speed} x the limit'
    assert np.all(np.abs(qdd) <= acceleration * (1 + tolerance))
    assert np.all(np.abs(np.diff(qd, axis=0)) <= acceleration * h * (1 + tolerance) + 1e-12)
    residual = np.diff(q, axis=0) - 0.5 * (qd[1:] + qd[:-1]) * h
    assert np.max(np.abs(residual)) <= residual_rad


def sampled(follower, times):
    rows = [follower.sample(float(t)) for t in times]
    return tuple(np.array([r[k] for r in rows]) for k in range(3))


def test_a_valid_plan_is_followed_bit_for_bit_and_the_guard_never_fires():
    times = 0.0007 + TICK * np.arange(700)
    plain, guard = PlanFollower(3), guarded()
    for follower in (plain, guard):
        follower.reset(0.0, np.zeros(3))
        follower.set_plan(0.0, 0.0, DT, smooth_plan(0.0))
    expected = sampled(plain, times)
    actual = sampled(guard, times)
    for e, a in zip(expected, actual):
        np.testing.assert_array_equal(a, e)
    assert guard.num_guard_activations == 0 and guard.num_guarded_samples == 0


def test_an_outlier_sample_is_followed_within_the_limits_and_then_the_plan_again():
    # The fault campaign's worst case (issue 13 (a)): a chunk with one sample 0.3 rad off (a
    # subnormal or a zero among real values) was accepted, its QP had no rate-limited answer
    # (solved_without_rate_limits), and the 400 Hz spline through it reached 8.8 rad/s and
    # 535 rad/s^2 with 2 rad/s and 20 rad/s^2 configured.
    plan = smooth_plan(0.0)
    plan[20, 1] += 0.3
    times = 0.0007 + TICK * np.arange(800)
    plain, guard = PlanFollower(3), guarded()
    for follower in (plain, guard):
        follower.reset(0.0, np.zeros(3))
        follower.set_plan(0.0, 0.0, DT, plan)
    raw = sampled(plain, times)
    q, qd, qdd = sampled(guard, times)
    assert np.max(np.abs(raw[2][:, 1])) > 10 * ACCELERATION[1]      # the plan breaks them
    assert_within_limits(times, q, qd, qdd)
    assert guard.num_guard_activations >= 1 and guard.num_guarded_samples > 0
    assert not guard.rate_guard_active
    # Back on the plan, bit for bit, once it is valid again (long before the end).
    back = np.nonzero(np.any(q != raw[0], axis=1))[0][-1] + 1
    assert times[back] < 1.2
    for e, a in zip(raw, (q, qd, qdd)):
        np.testing.assert_array_equal(a[back:], e[back:])


def test_a_reset_while_moving_continues_within_the_limits_instead_of_stopping_in_one_tick():
    # A clock jump holds the last command (interpolator._on_clock_jump): follower.reset puts a
    # hold there, qd = 0. Without the guard the output's velocity stepped from the arm's to 0
    # in one tick (0.5 rad/s here); now it brakes within the acceleration limit.
    follower = guarded()
    follower.reset(0.0, np.zeros(3))
    follower.set_plan(0.0, 0.0, DT, smooth_plan(0.0))
    times = 0.0007 + TICK * np.arange(300)
    before = sampled(follower, times)
    q_last = before[0][-1]
    assert np.max(np.abs(before[1][-1])) > 0.3
    jump_s = 50.0
    follower.reset(jump_s, q_last)
    follower.set_plan(jump_s, jump_s, TICK, np.repeat(q_last[None], 2, axis=0))
    after_times = jump_s + TICK * np.arange(1, 400)
    after = sampled(follower, after_times)
    times_all = np.concatenate([times, after_times - jump_s + times[-1]])
    q, qd, qdd = (np.vstack([b, a]) for b, a in zip(before, after))
    assert_within_limits(times_all, q, qd, qdd)
    np.testing.assert_array_equal(after[1][-1], 0.0)        # at rest on the hold, exactly
    # Not a plan's fault: guarded, but no activation (no "plan bug" warning).
    assert follower.num_guarded_samples > 0 and follower.num_guard_activations == 0


def test_a_second_reset_before_the_next_sample_continues_from_the_same_output():
    # The interpolator holds the last command at a clock jump, then anchors that hold again
    # at the first tick after it (review2 F2): two resets with no sample in between. The
    # second one restarted from the reference (qd = 0, a velocity step in one tick) because
    # the first had cleared the last output; it continues from the output as one reset does.
    results = []
    for anchors in ([50.0], [49.99, 50.0]):
        follower = guarded()
        follower.reset(0.0, np.zeros(3))
        follower.set_plan(0.0, 0.0, DT, smooth_plan(0.0))
        before = sampled(follower, 0.0007 + TICK * np.arange(300))
        q_last = before[0][-1]
        assert np.max(np.abs(before[1][-1])) > 0.3
        for anchor in anchors:
            follower.reset(anchor, q_last)
            follower.set_plan(anchor, anchor, TICK, np.repeat(q_last[None], 2, axis=0))
        results.append(sampled(follower, 50.0 + TICK * np.arange(1, 100)))
    for once, twice in zip(*results):
        np.testing.assert_allclose(twice, once, rtol=0, atol=1e-12)


def test_windows_sent_ahead_hold_what_the_ticks_sample_later():
    # A window (sample_ahead / sample_many) is sent before the ticks reach its points; the
    # guard decides each segment once, by time, so the ticks that reach those times later
    # sample the same values, bit for bit, through an activation and the return to the plan
    # (sample_many evaluates the plan vectorised: equal to float rounding, as without the
    # guard).
    plan = smooth_plan(0.0)
    plan[12, 0] -= 0.25
    follower = guarded()
    follower.reset(0.0, np.zeros(3))
    follower.set_plan(0.0, 0.0, DT, plan)
    sent, ticked = {}, {}
    for tick in range(1, 600):
        ahead = 4 * (tick // 4) + 4 * np.arange(11)           # window points, in ticks
        times = TICK * ahead
        vectorised = tick % 7 == 0
        if vectorised:
            q, qd, qdd = follower.sample_many(times)
        else:
            q, qd, qdd = (np.array(x) for x in zip(*[follower.sample_ahead(x) for x in times]))
        for row, index in enumerate(ahead):
            sent.setdefault(int(index), []).append((vectorised, (q[row], qd[row], qdd[row])))
        ticked[tick] = follower.sample(TICK * tick)
    assert follower.num_guard_activations >= 1 and follower.num_guarded_samples > 20
    checked = 0
    for index, values in sent.items():
        if index not in ticked:
            continue
        for vectorised, value in values:
            for e, v in zip(ticked[index], value):
                if vectorised:
                    np.testing.assert_allclose(v, e, rtol=1e-9, atol=1e-12)
                else:
                    np.testing.assert_array_equal(v, e)
            checked += 1
    assert checked > 1000


def test_a_plan_switch_keeps_what_was_sent_before_its_switch_time():
    plan = smooth_plan(0.0)
    plan[10, 2] += 0.2
    follower = guarded()
    follower.reset(0.0, np.zeros(3))
    follower.set_plan(0.0, 0.0, DT, plan)
    times = 0.0003 + TICK * np.arange(120)
    for t in times:
        follower.sample(float(t))
    assert follower.rate_guard_active or follower.num_guard_activations >= 1
    ahead = times[-1] + TICK * np.arange(1, 30)
    before = follower.sample_many(ahead)
    switch_s = follower.set_plan(float(ahead[10]), 0.0, DT, smooth_plan(0.0, scale=1.1))
    after = follower.sample_many(ahead)
    kept = ahead < switch_s
    for b, a in zip(before, after):
        np.testing.assert_array_equal(a[kept], b[kept])
    rest = ahead[-1] + TICK * np.arange(1, 600)
    q, qd, qdd = sampled(follower, np.concatenate([ahead, rest]))
    assert_within_limits(np.concatenate([ahead, rest]), q, qd, qdd)


def test_a_plan_beyond_a_position_limit_stops_on_it_within_the_rate_limits():
    follower = guarded(lower_limits=LOWER, upper_limits=UPPER)
    follower.reset(0.0, np.zeros(3))
    # 1.4 rad on joint 0 (upper 1.2) reached at about 1.5 rad/s.
    t = DT * np.arange(60)
    plan = np.zeros((60, 3))
    plan[:, 0] = 1.4 * (1.0 - np.cos(np.minimum(t, 1.5) * np.pi / 1.5)) / 2.0
    follower.set_plan(0.0, 0.0, DT, plan)
    times = 0.0003 + TICK * np.arange(900)
    q, qd, qdd = sampled(follower, times)
    assert_within_limits(times, q, qd, qdd)
    assert np.max(q[:, 0]) <= UPPER[0] + 1e-9
    assert np.max(q[:, 0]) > UPPER[0] - 0.01


def test_a_plan_into_a_position_limit_is_stopped_within_the_rate_limits():
    # A plan from 0.5 rad at 0.9 rad/s straight beyond the upper limit 1.0 (the limit-aware
    # spline bends onto it within one plan step). The guard took over 2.8 cm before the
    # limit, still accelerating toward it, braked one segment late and the position clip
    # stopped the joint on the limit at 0.29 rad/s: q frozen while qd said 0.29 rad/s
    # (trapezoid residual 6.6e-4 rad), 106 rad/s^2 in the positions' second differences
    # against 20 (found by review). The stopping check now counts the acceleration toward
    # the limit and the segment before braking begins.
    follower = PlanFollower(1, guard_period_s=TICK, velocity_limits=[2.0],
                            acceleration_limits=[20.0], lower_limits=[-1.0], upper_limits=[1.0])
    follower.reset(0.0, [0.5])
    tt = DT * np.arange(120)
    plan = 0.5 + 0.9 * np.where(tt < 0.3, tt * tt / 0.6, tt - 0.15)
    follower.set_plan(0.0, 0.0, DT, plan[:, None])
    rows = [follower.sample(k * TICK) for k in range(1, 1400)]
    q = np.array([r[0][0] for r in rows])
    qd = np.array([r[1][0] for r in rows])
    residual = np.diff(q) - 0.5 * (qd[1:] + qd[:-1]) * TICK
    assert np.max(q) <= 1.0
    assert np.max(np.abs(residual)) <= POSITION_TOLERANCE_RAD
    assert np.max(np.abs(np.diff(q, 2))) / TICK ** 2 <= 20.0 * 1.05


@st.composite
def limit_approaches(draw):
    """1-3 joints, each driven at 0.1..v rad/s, accelerating toward a limit, beyond it."""
    joints = draw(st.integers(1, 3))
    velocity, acceleration = VELOCITY[:joints], ACCELERATION[:joints]
    speed = np.array([draw(st.floats(0.1, 1.0)) for _ in range(joints)]) * velocity
    toward = np.array([draw(st.floats(0.0, 1.0)) for _ in range(joints)]) * acceleration
    direction = np.array([draw(st.sampled_from([-1.0, 1.0])) for _ in range(joints)])
    # Time from reaching the speed to the (unlimited) plan's crossing of the limit.
    cruise = np.array([draw(st.floats(0.0, 0.3)) for _ in range(joints)])
    return joints, speed, toward, direction, cruise


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(limit_approaches())
# Found by this test: the guard rejoined a plan whose own acceleration there was 15.028
# rad/s^2 (limit 15, within RETURN_ACCELERATION_FRACTION of the output's), so it sent that.
@example((2, np.array([1.0, 0.15234375]), np.array([0.0, 13.0078125]), np.array([-1.0, -1.0]),
          np.array([0.25, 0.25])))
def test_plans_accelerating_into_a_position_limit_stop_on_it_within_the_rate_limits(case):
    # Each joint ramps up to its speed at a / 2 from rest, then accelerates toward its limit
    # at `toward` (up to the velocity limit) and goes on beyond it: every sample within the
    # limits, continuous, never past the limit, and the positions' second differences (what
    # a position-controlled drive sees) within the acceleration limit.
    joints, speed, toward, direction, cruise = case
    velocity, acceleration = VELOCITY[:joints], ACCELERATION[:joints]
    lower, upper = LOWER[:joints], UPPER[:joints]
    fine = 1e-4
    t = fine * np.arange(int(1.6 / fine))[:, None]
    ramp = speed / (0.5 * acceleration)
    qd = np.where(t < ramp, 0.5 * acceleration * t,
                  np.minimum(speed + toward * (t - ramp), velocity))
    travel = np.concatenate([np.zeros((1, joints)),
                             np.cumsum(0.5 * (qd[1:] + qd[:-1]) * fine, axis=0)])
    crossing = np.round((ramp + cruise) / fine).astype(int)
    reach = travel[crossing, np.arange(joints)]
    limit = np.where(direction > 0.0, upper, lower)
    start = limit - direction * reach
    plan = start + direction * travel[::int(round(DT / fine))]
    follower = PlanFollower(joints, guard_period_s=TICK, velocity_limits=velocity,
                            acceleration_limits=acceleration, lower_limits=lower,
                            upper_limits=upper)
    follower.reset(0.0, start)
    follower.set_plan(0.0, 0.0, DT, plan)
    times = TICK * np.arange(1, int((np.max(ramp + cruise) + 0.5) / TICK))
    q, qd, qdd = sampled(follower, times)
    assert_within_limits(times, q, qd, qdd, velocity=velocity, acceleration=acceleration)
    assert np.all((q >= lower - 1e-9) & (q <= upper + 1e-9))
    second = np.max(np.abs(np.diff(q, 2, axis=0)) / acceleration) / TICK ** 2
    assert second <= 1.0 + 1e-6, f'second differences {second} x the acceleration limit'
    # The joints reach their limits and stop there.
    np.testing.assert_allclose(q[-1], limit, atol=1e-6)
    np.testing.assert_allclose(qd[-1], 0.0, atol=1e-6)


@st.composite
def bad_plans(draw):
    """Plans that break the limits in every way: outliers, steps, fast moves, jumps."""
    seed = draw(st.integers(0, 2 ** 31))
    rng = np.random.default_rng(seed)
    steps = int(rng.integers(8, 60))
    kind = draw(st.sampled_from(['outliers', 'steps', 'fast', 'noise']))
    base = smooth_plan(0.0, steps, scale=float(rng.uniform(0.0, 1.5)))
    if kind == 'outliers':
        rows = rng.integers(steps, size=int(rng.integers(1, 4)))
        base[rows, rng.integers(3, size=rows.size)] += rng.uniform(-0.5, 0.5, rows.size)
    elif kind == 'steps':
        base[int(rng.integers(steps)):] += rng.uniform(-0.4, 0.4, 3)
    elif kind == 'fast':
        base = base * float(rng.uniform(3.0, 12.0))
    else:
        base = base + rng.normal(0.0, float(rng.uniform(0.001, 0.05)), base.shape)
    return base, seed


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(bad_plans(), min_size=1, max_size=4), st.integers(0, 2 ** 31),
       st.booleans())
def test_any_plans_switches_and_resets_give_samples_within_the_limits(plans, seed, limits):
    # Random bad plans switched in at random times (as the interpolator does: after what was
    # sampled), sometimes a reset (a clock jump) in between, sampled at jittered ticks and
    # with windows sent ahead: every sample within the limits and continuous; after a final
    # valid plan, the output is that plan's, bit for bit.
    rng = np.random.default_rng(seed)
    kwargs = {'lower_limits': LOWER, 'upper_limits': UPPER} if limits else {}
    follower = guarded(**kwargs)
    follower.reset(0.0, np.zeros(3))
    t = 0.0
    times, rows = [], []

    def tick():
        nonlocal t
        t += TICK * float(rng.uniform(0.7, 1.3))
        if rng.random() < 0.2:
            follower.sample_many(t + 0.01 * np.arange(11))
        times.append(t)
        rows.append(follower.sample(t))

    for plan, _ in plans:
        for _ in range(int(rng.integers(1, 120))):
            tick()
        if rng.random() < 0.15:
            here = rows[-1][0]
            follower.reset(t, here)
            follower.set_plan(t, t, TICK, np.repeat(here[None], 2, axis=0))
        start = t - DT * float(rng.uniform(0.0, 3.0))
        here = rows[-1][0]
        follower.set_plan(t + 0.001, start, DT, plan - plan[0] + here)
    for _ in range(int(rng.integers(20, 200))):
        tick()
    q, qd, qdd = (np.array([r[k] for r in rows]) for k in range(3))
    assert_within_limits(np.array(times), q, qd, qdd)
    if limits:
        assert np.all((q >= LOWER - 1e-9) & (q <= UPPER + 1e-9))
    # A valid plan (a hold where the output is) brings it back on the plan.
    here = np.clip(rows[-1][0], LOWER, UPPER) if limits else rows[-1][0]
    follower.set_plan(t + 0.001, t, DT, np.repeat(here[None], 4, axis=0))
    for _ in range(2000):
        tick()
    assert not follower.rate_guard_active
    final = follower.sample(t + 1.0)
    np.testing.assert_array_equal(final[1], 0.0)


def test_limits_must_be_positive():
    with pytest.raises(ValueError, match='velocity_limit_rad_s'):
        PlanFollower(3, guard_period_s=TICK, velocity_limits=[1.0, 0.0, 1.0])
    with pytest.raises(ValueError, match='period_s'):
        PlanFollower(3, guard_period_s=0.0)


def outside_start_follower(start):
    """Return a 1-joint guarded follower (upper limit 1.0) at rest at start, and its output."""
    follower = PlanFollower(1, guard_period_s=TICK, velocity_limits=[2.0],
                            acceleration_limits=[20.0], lower_limits=[-1.0],
                            upper_limits=[1.0])
    follower.reset(0.0, [start])
    follower.set_plan(0.0, 0.0, DT, np.full((3, 1), start))
    return follower, [follower.sample(TICK * k) for k in range(1, 5)]


@pytest.mark.parametrize('start', [1.3, 1.3013, 1.3027, 1.3041, 1.0015, 1.0008])
def test_an_output_outside_a_limit_comes_back_in_continuously_and_is_then_kept_inside(start):
    # The measured arm beyond the upper limit (1.0), then a plan that returns inside faster
    # than 2 rad/s allow, later turns outward again beyond the limit. The guard's position
    # clip applied only where a segment started within 1 mm of the limit: a segment start
    # 0.1-1 mm outside stepped the output onto the limit in one tick (residual up to 1e-3
    # rad; found by review). The starts shift where the 5 mm ticks land by a quarter tick.
    follower, rows = outside_start_follower(start)
    back = np.concatenate([np.linspace(start, 0.8, 4), np.full(14, 0.8),
                           np.linspace(0.8, 1.2, 4), np.full(12, 1.2)])
    follower.set_plan(4 * TICK, 4 * TICK, DT, back[:, None])
    times = TICK * np.arange(1, 700)
    rows += [follower.sample(t) for t in times[4:]]
    q, qd, qdd = (np.array([r[k] for r in rows]) for k in range(3))
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))
    assert follower.num_guarded_samples > 0
    assert_within_limits(times, q, qd, qdd, velocity=np.array([2.0]),
                         acceleration=np.array([20.0]))
    assert np.max(q) <= start
    inside = int(np.argmax(q[:, 0] <= 1.0))
    assert 0 < inside < 200
    # Once inside it stays inside, also while the plan goes beyond the limit (clipped there).
    assert np.max(q[inside:]) <= 1.0
    assert np.max(q[-100:]) == 1.0 and np.all(qd[-100:] == 0.0)


def test_a_limit_tightened_below_the_output_brings_it_back_inside_continuously():
    # The output holds 0.9995 rad; the upper limit is tightened to 0.998 at runtime: the output
    # (now 1.5 mm outside) comes back within the rate limits, no step onto the limit.
    follower = PlanFollower(1, guard_period_s=TICK, velocity_limits=[2.0],
                            acceleration_limits=[20.0], lower_limits=[-1.0],
                            upper_limits=[1.0])
    follower.reset(0.0, [0.9995])
    follower.set_plan(0.0, 0.0, DT, np.full((3, 1), 0.9995))
    times = TICK * np.arange(1, 400)
    rows = [follower.sample(t) for t in times[:10]]
    follower.set_limits([-1.0], [0.998])
    rows += [follower.sample(t) for t in times[10:]]
    q, qd, qdd = (np.array([r[k] for r in rows]) for k in range(3))
    assert_within_limits(times, q, qd, qdd, velocity=np.array([2.0]),
                         acceleration=np.array([20.0]))
    assert np.max(q) <= 0.9995 and np.max(q[-100:]) <= 0.998
    assert follower.num_guarded_samples > 0


@pytest.mark.parametrize('speed', [1.8, 4.0])
def test_the_first_sample_after_a_reset_without_output_is_checked(speed):
    # A reset before any output (start-up), then a plan joined from rest at the reset time:
    # the guard's schedule began at the first sample, so that sample was the plan's, unchecked
    # (22 and 49 rad/s^2 against 20; found by review). Now it begins at the reset (the hold):
    # the first sample is continuous from it and within the limits.
    follower = PlanFollower(1, guard_period_s=TICK, velocity_limits=[2.0],
                            acceleration_limits=[20.0])
    follower.reset(0.0, [0.0])
    follower.set_plan(0.0, 0.0, DT, (speed * DT * np.arange(40))[:, None])
    times = TICK * np.arange(0, 400)
    rows = [(np.zeros(1), np.zeros(1), np.zeros(1))]        # the hold at the reset
    rows += [follower.sample(t) for t in times[1:]]
    q, qd, qdd = (np.array([r[k] for r in rows]) for k in range(3))
    assert_within_limits(times, q, qd, qdd, velocity=np.array([2.0]),
                         acceleration=np.array([20.0]))
    assert follower.num_guarded_samples > 0


def test_a_reset_far_from_the_first_sample_begins_the_schedule_just_before_that_sample():
    # test_parameters resets the follower at t = 0 while the 400 Hz loop samples at wall time
    # (1.8e9 s): a schedule begun at the reset decided 7e11 grid segments (MemoryError in the
    # tick). It begins START_PERIODS before the first sample, and that sample is checked: a
    # plan joined from rest there at 4 rad/s is followed within the limits.
    first_s = 1.8e9 + TICK
    follower = PlanFollower(1, guard_period_s=TICK, velocity_limits=[2.0],
                            acceleration_limits=[20.0], lower_limits=[-1.0],
                            upper_limits=[1.0])
    follower.reset(0.0, [0.0])
    follower.set_plan(1.8e9, 1.8e9, DT, (4.0 * DT * np.arange(40))[:, None] - 0.5)
    times = first_s + TICK * np.arange(400)
    rows = [follower.sample(times[0])]
    guard = follower._rate_guard
    assert guard._starts[0] == pytest.approx(first_s - START_PERIODS * TICK, abs=1e-6)
    assert len(guard._starts) < 20
    # A sample far before the schedule (the test's own thread at t = 0.5) is the plan's.
    np.testing.assert_array_equal(follower.sample(0.5)[0], [0.0])
    rows += [follower.sample(t) for t in times[1:]]
    q, qd, qdd = (np.array([r[k] for r in rows]) for k in range(3))
    assert np.all(np.abs(qdd) <= 20.0) and np.all(np.abs(qd) <= 2.0)
    assert np.max(np.abs(q[0])) < 1e-3                       # from the hold at 0
    # The sample times are rounded to 2.4e-7 s there: checked on the nominal ticks, to 1e-4.
    assert_within_limits(TICK * np.arange(400), q, qd, qdd, velocity=np.array([2.0]),
                         acceleration=np.array([20.0]), tolerance=1e-4)


@pytest.mark.parametrize('origin_ticks', [0, 40_000, 720_000_000_000])
def test_at_the_rejoin_a_point_one_ulp_from_a_tick_holds_the_ticks_value(origin_ticks):
    # The guard rejoins the plan exactly at a grid time. A window point sent ahead at that
    # instant but computed another way (one ulp off) fell into the guarded segment before the
    # rejoin: 1.5-3e-4 rad/s and up to 0.2 rad/s^2 from what the tick sent (found by review,
    # 2.4e-4 rad/s). A time within rounding of a segment start is that start now. Origins:
    # 0, 100 s (sim time) and 1.8e9 s (wall time, ulp 2.4e-7 s).
    rng = np.random.default_rng(origin_ticks % 997)
    t0 = origin_ticks * TICK
    rejoins = guarded_ticks = 0
    for _ in range(3):
        plan = smooth_plan(0.0)
        plan[int(rng.integers(8, 20)), int(rng.integers(3))] += rng.uniform(-0.3, 0.3)
        follower = guarded()
        follower.reset(t0, np.zeros(3))
        follower.set_plan(t0, t0, DT, plan)
        was_active = False
        for k in range(origin_ticks + 1, origin_ticks + 600):
            t = k * TICK
            ahead = [follower.sample_ahead(x) for x in
                     (math.nextafter(t, -math.inf), math.nextafter(t, math.inf))]
            window = follower.sample_many(np.array([math.nextafter(t, -math.inf), t]))
            value = follower.sample(t)
            rejoined = was_active and not follower.rate_guard_active
            rejoins += rejoined
            guarded_ticks += follower.rate_guard_active
            if rejoined or follower.rate_guard_active:
                # (Every guarded tick is a segment start: the same holds there.)
                for point in ahead + [tuple(x[0] for x in window)]:
                    for got, expected in zip(point, value):
                        np.testing.assert_array_equal(got, expected)
            was_active = follower.rate_guard_active
    assert rejoins >= 3 and guarded_ticks > 100


def test_a_window_point_sent_before_the_first_tick_after_a_reset_changes_nothing():
    # Decisions never depend on the order of sampling. After a reset without output, a
    # window point 0.1 s ahead sampled before the first tick began the schedule at that point
    # minus START_PERIODS (0.08 s): the first tick (2.5 ms) then got the plan's state at
    # 0.08 s, 0.123 rad and 1.5 rad/s from the hold in one tick (found by review). Such a
    # schedule is provisional now: the first tick begins it again from the reset.
    def run(window_first):
        follower = PlanFollower(1, guard_period_s=TICK, velocity_limits=[2.0],
                                acceleration_limits=[20.0])
        follower.reset(0.0, [0.0])
        follower.set_plan(0.0, 0.0, DT, (1.5 * DT * np.arange(60))[:, None])
        if window_first:
            follower.sample_ahead(0.1)
            follower.sample_many(np.array([0.05, 0.15]))
        rows = [follower.sample(k * TICK) for k in range(1, 60)]
        return rows, follower.num_guard_activations

    (got, got_activations), (expected, expected_activations) = run(True), run(False)
    assert got_activations == expected_activations == 1
    for row, expected_row in zip(got, expected):
        for a, b in zip(row, expected_row):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize('first_window_s', [0.1, 0.3])
def test_a_window_before_the_start_of_a_provisional_schedule_begins_it_again(first_window_s):
    # Before any tick: a window at 0.1 s began the guard's schedule at 0.08 s (provisional);
    # after a plan switch at 0.004 s a window at 0.05 s found no segment before that start
    # and raised IndexError (review F3). Now it begins the schedule again, and the ticks are
    # those of a run without any window, bit for bit.
    t = DT * np.arange(100)[:, None]

    def run(windows):
        follower = PlanFollower(2, guard_period_s=TICK, velocity_limits=[2.0, 2.0],
                                acceleration_limits=[20.0, 20.0])
        follower.reset(0.0, np.zeros(2))
        follower.set_plan(0.0, 0.0, DT, np.repeat(0.3 * (1 - np.cos(2 * t)), 2, 1))
        if windows:
            follower.sample_many(first_window_s + TICK * np.arange(10))
        follower.set_plan(0.004, 0.0, DT, np.repeat(0.2 * (1 - np.cos(2 * t)), 2, 1))
        early = follower.sample_many(0.05 + TICK * np.arange(10)) if windows else None
        return early, [follower.sample(TICK * k) for k in range(1, 200)]

    early, ticks = run(windows=True)
    _, alone = run(windows=False)
    assert all(np.all(np.isfinite(x)) for x in early)
    for got, expected in zip(ticks, alone):
        for a, b in zip(got, expected):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize('width', [0.0, 1e-9, 1e-5, 1e-4])
@pytest.mark.parametrize('speed', [0.15, 0.3])
def test_a_narrow_range_at_100_hz_is_reached_and_held_at_rest(width, speed):
    # review2 F1: at a 100 Hz guard period a plan driving through a range narrower than
    # ~0.1 mm (lower == upper: a locked joint) left the output cycling at +-a, |qd| up to
    # 0.08 rad/s and q up to 1.2 mm outside the range, for seconds; at 400 Hz it settled.
    tick = 0.01
    t = DT * np.arange(200)[:, None]
    follower = PlanFollower(1, guard_period_s=tick, velocity_limits=[2.0],
                            acceleration_limits=[30.0], lower_limits=[0.0],
                            upper_limits=[width])
    follower.reset(0.0, [-0.2])
    follower.set_plan(0.0, 0.0, DT, -0.2 + np.minimum(speed * t, 5.0))
    rows = [follower.sample(k * tick) for k in range(1, 600)]
    q, qd, qdd = (np.array([r[i][0] for r in rows]) for i in range(3))
    last = slice(-200, None)        # the last 2 s
    assert np.max(np.abs(qd[last])) <= 1e-9
    assert np.max(np.abs(qdd[last])) <= 1e-9
    assert -1e-6 <= q[-1] <= width + 1e-6
    assert np.max(np.abs(qdd)) <= 30.0 * (1 + 1e-9)


@st.composite
def plans_resting_near_a_limit(draw):
    """1-3 joints, each a cosine move that comes to rest on, or up to 1 mm from, a limit."""
    joints = draw(st.integers(1, 3))
    tick = draw(st.sampled_from([TICK, 0.01]))
    velocity, acceleration = VELOCITY[:joints], ACCELERATION[:joints]
    distance = np.array([draw(st.floats(0.05, 0.8)) for _ in range(joints)])
    # Peak velocity D pi / 2T and acceleration D pi^2 / 2T^2 up to 0.8 / 0.5 x the limits
    # (the 400 Hz quintic overshoots the cosine's samples' acceleration by up to 1.4x).
    shortest = np.maximum(distance * np.pi / (2.0 * 0.8 * velocity),
                          np.sqrt(distance * np.pi ** 2 / (2.0 * 0.5 * acceleration)))
    duration = shortest * np.array([draw(st.floats(1.0, 3.0)) for _ in range(joints)])
    gap = np.array([draw(st.sampled_from([0.0, 1e-9, 1e-7, 1e-6, 1e-5, 3e-5, 1e-4, 3e-4,
                                          1e-3])) for _ in range(joints)])
    direction = np.array([draw(st.sampled_from([-1.0, 1.0])) for _ in range(joints)])
    offset = draw(st.floats(0.0, 1.0))
    return joints, tick, distance, duration, gap, direction, offset


def near_limit_run(case, beyond=0.0, guard=True):
    """Return the (q, qd, qdd) samples and the follower of a plans_resting_near_a_limit case."""
    joints, tick, distance, duration, gap, direction, offset = case
    lower, upper = LOWER[:joints], UPPER[:joints]
    limit = np.where(direction > 0.0, upper, lower)
    goal = limit - direction * (gap - beyond)
    t = DT * np.arange(int((duration.max() + 1.0) / DT))[:, None]
    s = np.clip(t / duration, 0.0, 1.0)
    plan = goal - direction * distance * 0.5 * (1.0 + np.cos(np.pi * s))
    kwargs = {'guard_period_s': tick, 'velocity_limits': VELOCITY[:joints],
              'acceleration_limits': ACCELERATION[:joints]} if guard else {}
    follower = PlanFollower(joints, lower_limits=lower, upper_limits=upper, **kwargs)
    follower.reset(0.0, plan[0])
    follower.set_plan(0.0, 0.0, DT, plan)
    times = tick * (offset + np.arange(1, int((duration.max() + 0.8) / tick)))
    if not guard:
        times = np.concatenate([[0.0], times])      # from the reset on (the guard's start)
    return times, sampled(follower, times), follower


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plans_resting_near_a_limit())
# review2 F5: a cosine move onto the limit (0.6 rad in 0.5 s, 400 Hz) was guarded, 1.3e-4 rad
# off the plan; at 100 Hz such plans were guarded up to 1 mm before the limit, 1.7 mm off.
@example((1, TICK, np.array([0.6]), np.array([0.5]), np.array([0.0]), np.array([1.0]), 0.28))
@example((1, 0.01, np.array([0.6]), np.array([0.8]), np.array([1e-4]), np.array([1.0]), 0.07))
def test_a_valid_plan_coming_to_rest_at_a_limit_is_followed_bit_for_bit(case):
    # The stopping check on the plan's own states used a bound with margins (a period of
    # delay at the peak speed, one more period at the current speed): a plan decelerating
    # onto a limit at less than the acceleration limit failed it in its last ticks. A valid
    # plan is the guard's to leave alone, however close to a limit it rests.
    joints = case[0]
    times, plain, _ = near_limit_run(case, guard=False)
    q, qd, qdd = plain
    h = np.diff(times)[:, None]
    # Only valid plans: the plain 400 / 100 Hz spline within every limit and continuous (the
    # guard's tolerances, README) at every tick. The limit-aware spline of a hard stop right
    # on a limit can bend beyond the acceleration limit, or (100 Hz) by more than the
    # trapezoid tolerance per tick (1.3e-4 rad), and then the guard must act.
    assume(np.all(np.abs(qd) <= VELOCITY[:joints]) and np.all(
        np.abs(qdd) <= ACCELERATION[:joints]))
    assume(np.all(np.abs(np.diff(qd, axis=0)) <= ACCELERATION[:joints] * h))
    assume(np.all(np.abs(np.diff(q, axis=0) - 0.5 * (qd[1:] + qd[:-1]) * h)
                  <= POSITION_TOLERANCE_RAD))
    assume(np.all(np.abs(np.diff(qd, axis=0) - 0.5 * (qdd[1:] + qdd[:-1]) * h)
                  <= VELOCITY_TOLERANCE_RAD_S))
    assert np.all((q >= LOWER[:joints]) & (q <= UPPER[:joints]))
    _, actual, follower = near_limit_run(case)
    assert follower.num_guard_activations == 0 and follower.num_guarded_samples == 0
    for e, a in zip(plain, actual):
        np.testing.assert_array_equal(a, e[1:])


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plans_resting_near_a_limit(), st.floats(2e-3, 3e-2))
@example((3, TICK, np.array([0.5, 0.685652, 0.5]), np.array([0.49672941, 1.43977546, 0.49087385]),
          np.array([0.0, 3e-4, 0.0]), -np.ones(3), 0.5), 0.02232046368147006)
def test_a_plan_coming_to_rest_beyond_a_limit_is_still_guarded(case, beyond):
    # The same moves aimed 2-30 mm beyond the limit: they reach it still moving, and the
    # guard stops them on it within the rate limits, sampled on the guard's grid (between
    # grid points the plan's quintic, where it is rejoined, can pass the limits slightly:
    # 1.0055 x a here at half a tick off the grid, on main too).
    # (At a 100 Hz period the guard's own segments, acceleration linear over 10 ms, have a
    # trapezoid residual up to h^2 x 2a / 12: 5e-4 rad at 30 rad/s^2; main's too.)
    joints, tick = case[0], case[1]
    times, (q, qd, qdd), follower = near_limit_run(case[:-1] + (0.0,), beyond=beyond)
    assert follower.num_guard_activations >= 1
    residual = max(POSITION_TOLERANCE_RAD, tick * tick * 2.0 * ACCELERATION.max() / 12.0 + 1e-9)
    assert_within_limits(times, q, qd, qdd, velocity=VELOCITY[:joints],
                         acceleration=ACCELERATION[:joints], residual_rad=residual)
    assert np.all((q >= LOWER[:joints] - 1e-9) & (q <= UPPER[:joints] + 1e-9))


@st.composite
def limits_tightened_ahead(draw):
    """1-3 joints moving at 0.2..v rad/s, accelerating or braking; a new limit ahead of each."""
    joints = draw(st.integers(1, 3))
    velocity, acceleration = VELOCITY[:joints], ACCELERATION[:joints]
    speed = np.array([draw(st.floats(0.2, 1.0)) for _ in range(joints)]) * velocity
    toward = np.array([draw(st.floats(-0.3, 1.0)) for _ in range(joints)]) * acceleration
    direction = np.array([draw(st.sampled_from([-1.0, 1.0])) for _ in range(joints)])
    # Where the new limit lies, as a fraction of the stopping distance at the change.
    fraction = np.array([draw(st.floats(0.0, 0.8)) for _ in range(joints)])
    cruise = draw(st.floats(0.0, 0.2))
    return joints, speed, toward, direction, fraction, cruise


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(limits_tightened_ahead())
# review2 F4: 1.8 rad/s (here 2, the guard catching up with the plan), the limit 1 mm ahead.
@example((1, np.array([1.8]), np.array([0.0]), np.array([1.0]), np.array([0.01]), 0.2))
def test_a_limit_tightened_within_the_stopping_distance_is_reached_within_the_rate_limits(
        case):
    # A position limit moved inside a moving joint's stopping distance (a URDF's limits at
    # runtime, a re-tune through the interpolator's limit transition) was clipped hard: the
    # position frozen on the new limit while the velocity still read up to 1.8 rad/s for
    # 17-39 ticks (trapezoid residual 4.8e-3 rad, 32 x a in the positions' second
    # differences). The joint cannot stop before it: it brakes at a from the change, stops
    # past the limit by at most its stopping distance and comes back inside.
    joints, speed, toward, direction, fraction, cruise = case
    velocity, acceleration = VELOCITY[:joints], ACCELERATION[:joints]
    wide = np.full(joints, 5.0)
    ramp = speed / (0.5 * acceleration)
    t = DT * np.arange(120)[:, None]
    qd = np.where(t < ramp, 0.5 * acceleration * t,
                  np.clip(speed + toward * (t - ramp), 0.1 * velocity, velocity))
    travel = np.concatenate([np.zeros((1, joints)), np.cumsum(0.5 * (qd[1:] + qd[:-1]) * DT,
                                                              axis=0)])
    follower = PlanFollower(joints, guard_period_s=TICK, velocity_limits=velocity,
                            acceleration_limits=acceleration, lower_limits=-wide,
                            upper_limits=wide)
    follower.reset(0.0, np.zeros(joints))
    follower.set_plan(0.0, 0.0, DT, direction * travel)
    change = int(round((ramp.max() + cruise) / TICK)) + 1
    times = TICK * np.arange(1, change + 900)
    rows = [follower.sample(float(x)) for x in times[:change]]
    q0, qd0, qdd0 = (direction * x for x in rows[-1])       # toward the new limit: +
    stop = stopping_distance(qd0, qdd0, TICK, acceleration)
    new_limit = q0 + fraction * stop                          # (in +direction coordinates)
    follower.set_limits(np.where(direction > 0, -wide, direction * new_limit),
                        np.where(direction > 0, new_limit, wide))
    rows += [follower.sample(float(x)) for x in times[change:]]
    q, qd, qdd = (np.array([r[k] for r in rows]) for k in range(3))
    assert_within_limits(times, q, qd, qdd, velocity=velocity, acceleration=acceleration)
    second = np.max(np.abs(np.diff(q, 2, axis=0)) / acceleration) / TICK ** 2
    assert second <= 1.0 + 1e-6, f'second differences {second} x the acceleration limit'
    ahead = direction * q[change:]
    # Braking at a from the first tick after the change on.
    np.testing.assert_allclose(direction * qdd[change], -acceleration, rtol=1e-9)
    # It stops past the new limit by at most its stopping distance at the change (the bound
    # that counts one period of delay), and comes back inside to rest on the limit.
    assert np.all(np.max(ahead, axis=0) - q0 <= stop + 1e-9)
    assert np.all(np.max(ahead, axis=0) > new_limit)            # (it could not stop before)
    assert np.all(ahead[-1] <= new_limit + 1e-9)
    np.testing.assert_allclose(ahead[-1], new_limit, atol=1e-9)
    np.testing.assert_allclose(qd[-1], 0.0, atol=1e-9)
    assert not follower.rate_guard_active
    assert follower.num_limit_overruns == 1
