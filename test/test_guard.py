"""The rate guard (core/guard.py): whatever the plan does, the samples stay within the limits."""

from hypothesis import given, HealthCheck, settings, strategies as st
from lipo_ros.core.follower import PlanFollower
from lipo_ros.core.guard import POSITION_TOLERANCE_RAD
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
                         tolerance=1e-9):
    """Assert the samples stay within the limits and continuous between consecutive times."""
    h = np.diff(times)[:, None]
    speed = np.max(np.abs(qd) / velocity)
    assert speed <= 1 + tolerance, f'speed {speed} x the limit'
    assert np.all(np.abs(qdd) <= acceleration * (1 + tolerance))
    assert np.all(np.abs(np.diff(qd, axis=0)) <= acceleration * h * (1 + tolerance) + 1e-12)
    residual = np.diff(q, axis=0) - 0.5 * (qd[1:] + qd[:-1]) * h
    assert np.max(np.abs(residual)) <= POSITION_TOLERANCE_RAD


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
