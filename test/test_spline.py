"""Tests of the C2 quintic Hermite spline through uniformly sampled plans."""

from hypothesis import example, given, HealthCheck, settings, strategies as st
from lipo_ros.core.spline import (knot_derivatives, limit_knot_derivatives,
                                  quintic_hermite_coefficients, QuinticSpline)
import numpy as np
from numpy.testing import assert_allclose
import pytest

DT = 1.0 / 30.0
SEEDS = [0, 1, 2]


def random_plan(rng, num_moving=30, num_tail=4, num_joints=None):
    """Return (t0, positions): smooth random motion, then a held stop tail."""
    if num_joints is None:
        num_joints = int(rng.integers(1, 8))
    times = np.arange(num_moving)[:, None] * DT
    amplitude = rng.uniform(0.1, 0.8, num_joints)
    frequency = rng.uniform(0.3, 1.5, num_joints) * 2.0 * np.pi
    phase = rng.uniform(0, 2 * np.pi, num_joints)
    moving = rng.uniform(-1, 1, num_joints) + amplitude * np.sin(frequency * times + phase)
    positions = np.vstack([moving, np.repeat(moving[-1:], num_tail, axis=0)])
    return float(rng.uniform(-5.0, 100.0)), positions


def knot_times(t0, num_samples):
    """Return the plan's sample times."""
    return t0 + np.arange(num_samples) * DT


def left_right(spline, times, eps=1e-10):
    """Return the spline's (q, qd, qdd) just before and just after each time."""
    return spline.evaluate_many(times - eps), spline.evaluate_many(times + eps)


# A C1-only spline jumps in acceleration by O(1) rad/s^2 at knots; these bounds are far below
# that and far above what eps = 1e-10 s times the jerk (< 1e4 rad/s^3 here) can change.
CONTINUITY_ATOL = (1e-8, 1e-6, 1e-4)


def assert_continuous(left, right):
    """Assert that (q, qd, qdd) agree on both sides within CONTINUITY_ATOL."""
    for side_left, side_right, atol in zip(left, right, CONTINUITY_ATOL):
        assert_allclose(side_left, side_right, rtol=0, atol=atol)


def test_hermite_coefficients_reproduce_any_quintic():
    rng = np.random.default_rng(10)
    num_joints = 3
    h = 0.05
    coefficients = rng.normal(size=(6, num_joints))   # q(tau) = sum c_k tau^k

    def state(tau):
        powers = tau ** np.arange(6)
        q = powers @ coefficients
        qd = (np.arange(1, 6) * powers[:5]) @ coefficients[1:]
        qdd = (np.arange(2, 6) * np.arange(1, 5) * powers[:4]) @ coefficients[2:]
        return q, qd, qdd

    normalised = quintic_hermite_coefficients(h, *state(0.0), *state(h))
    expected = coefficients * (h ** np.arange(6))[:, None]
    assert_allclose(normalised, expected, rtol=1e-9, atol=1e-12)


def test_knot_derivatives_exact_for_quadratics():
    rng = np.random.default_rng(11)
    c0, c1, c2 = rng.normal(size=(3, 4))
    t = np.arange(12)[:, None] * DT
    positions = c0 + c1 * t + c2 * t * t
    velocities, accelerations = knot_derivatives(positions, DT)
    # Interior central differences and both one-sided ends are exact for quadratics.
    assert_allclose(velocities, c1 + 2 * c2 * t, rtol=0, atol=1e-10)
    assert_allclose(accelerations, np.broadcast_to(2 * c2, positions.shape), rtol=0, atol=1e-8)


def test_knot_derivatives_on_a_cubic_have_the_known_errors():
    rng = np.random.default_rng(12)
    c0, c1, c2, c3 = rng.normal(size=(4, 3))
    t = np.arange(10)[:, None] * DT
    positions = c0 + c1 * t + c2 * t ** 2 + c3 * t ** 3
    velocities, accelerations = knot_derivatives(positions, DT)
    exact_velocity = c1 + 2 * c2 * t + 3 * c3 * t ** 2
    exact_acceleration = 2 * c2 + 6 * c3 * t
    # Five-point central differences (knots 2..N-3) are exact for cubics.
    assert_allclose(velocities[2:-2], exact_velocity[2:-2], rtol=0, atol=1e-9)
    # The three-point ones next to the ends: velocity error c3 dt^2 exactly.
    for knot in (1, -2):
        assert_allclose(velocities[knot], exact_velocity[knot] + c3 * DT ** 2, rtol=0,
                        atol=1e-10)
    # Second differences and the four-point one-sided formulas are exact for cubics.
    assert_allclose(accelerations, exact_acceleration, rtol=0, atol=1e-7)
    # The one-sided second-order velocity of t^3 is off by -2 c3 dt^2 at the first knot.
    assert_allclose(velocities[0], exact_velocity[0] - 2 * c3 * DT ** 2, rtol=0, atol=1e-10)


def test_five_point_derivatives_are_exact_for_quartics_and_quintics():
    t = np.arange(12)[:, None] * DT
    positions = 0.3 * t ** 5 - t ** 4 + 2 * t ** 3
    velocities, accelerations = knot_derivatives(positions, DT)
    # Velocity: exact for quartics, so only the t^5 term leaves an error, -4 * 0.3 dt^4.
    exact_velocity = 1.5 * t ** 4 - 4 * t ** 3 + 6 * t ** 2
    assert_allclose(velocities[2:-2], (exact_velocity - 1.2 * DT ** 4)[2:-2], rtol=0,
                    atol=1e-10)
    exact_acceleration = 6 * t ** 3 - 12 * t ** 2 + 12 * t
    assert_allclose(accelerations[2:-2], exact_acceleration[2:-2], rtol=0, atol=1e-8)


def test_spline_jerk_matches_a_smooth_motion():
    # Why five points: the 400 Hz jerk of a sampled sinusoid stays close to the true jerk
    # (three-point knot derivatives gave about 4.5 times the true RMS jerk).
    omega = 3.0
    grid = np.arange(0.0, 3.0, DT)
    spline = QuinticSpline.through_samples(0.0, DT, np.sin(omega * grid)[:, None])
    times = np.arange(0.5, 2.5, 1.0 / 400.0)
    _, _, qdd = spline.evaluate_many(times)
    jerk = np.diff(qdd[:, 0]) * 400.0
    rms_ratio = np.sqrt(np.mean(jerk ** 2)) / (omega ** 3 / np.sqrt(2.0))
    assert 0.8 < rms_ratio < 1.25
    assert_allclose(qdd[:, 0], -omega ** 2 * np.sin(omega * times), rtol=0, atol=0.01)


def test_last_knot_rests_only_for_joints_whose_tail_is_held():
    positions = np.array([[0.0, 0.0], [0.1, 0.2], [0.3, 0.5], [0.4, 0.9], [0.4, 1.2]])
    velocities, accelerations = knot_derivatives(positions, DT)
    assert velocities[-1, 0] == 0.0 and accelerations[-1, 0] == 0.0
    expected_velocity = (3 * 1.2 - 4 * 0.9 + 0.5) / (2 * DT)
    assert_allclose(velocities[-1, 1], expected_velocity, rtol=1e-12)


@pytest.mark.parametrize('seed', SEEDS)
def test_exact_at_knots(seed):
    rng = np.random.default_rng(seed)
    t0, positions = random_plan(rng)
    spline = QuinticSpline.through_samples(t0, DT, positions)
    times = knot_times(t0, len(positions))
    q, _, _ = spline.evaluate_many(times)
    assert_allclose(q, positions, rtol=0, atol=1e-12)
    for time, sample in zip(times, positions):
        assert_allclose(spline.evaluate(time)[0], sample, rtol=0, atol=1e-12)
    _, qd, qdd = spline.evaluate_many(times[1:-1])
    velocities, accelerations = knot_derivatives(positions, DT)
    assert_allclose(qd, velocities[1:-1], rtol=1e-9, atol=1e-9)
    assert_allclose(qdd, accelerations[1:-1], rtol=1e-9, atol=1e-7)


@pytest.mark.parametrize('seed', SEEDS)
def test_c2_at_interior_knots(seed):
    rng = np.random.default_rng(seed)
    t0, positions = random_plan(rng)
    spline = QuinticSpline.through_samples(t0, DT, positions)
    left, right = left_right(spline, knot_times(t0, len(positions))[1:-1])
    assert_continuous(left, right)


@pytest.mark.parametrize('seed', SEEDS)
def test_derivatives_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    t0, positions = random_plan(rng)
    spline = QuinticSpline.through_samples(t0, DT, positions)
    times = rng.uniform(t0, spline.end_time_s - 1e-3, 200)
    step = 1e-6
    q_plus, qd_plus, _ = spline.evaluate_many(times + step)
    q_minus, qd_minus, _ = spline.evaluate_many(times - step)
    _, qd, qdd = spline.evaluate_many(times)
    # Central differences: truncation step^2 * jerk / 6 < 1e-8, rounding ~1e-16 / step.
    assert_allclose((q_plus - q_minus) / (2 * step), qd, rtol=0, atol=1e-7)
    assert_allclose((qd_plus - qd_minus) / (2 * step), qdd, rtol=0, atol=1e-5)


@pytest.mark.parametrize('seed', SEEDS)
@pytest.mark.parametrize('num_random_times', [3, 12, 100])
def test_evaluate_many_equals_evaluate(seed, num_random_times):
    # 3 and 12 random times (+ the start) take the few-times path, 100 (+ knots) the vectorised.
    rng = np.random.default_rng(seed)
    t0, positions = random_plan(rng)
    spline = QuinticSpline.from_state(t0 + 0.1, rng.normal(size=positions.shape[1]),
                                      rng.normal(size=positions.shape[1]),
                                      rng.normal(size=positions.shape[1]), t0, DT, positions)
    knots = knot_times(t0, len(positions)) if num_random_times == 100 else []
    times = np.concatenate([rng.uniform(t0 - 0.5, spline.end_time_s + 0.5, num_random_times),
                            knots, [spline.start_time_s, spline.end_time_s]])
    many = spline.evaluate_many(times)
    single = [np.array([spline.evaluate(time)[k] for time in times]) for k in range(3)]
    for batch, looped in zip(many, single):
        assert batch.shape == (len(times), positions.shape[1])
        assert_allclose(batch, looped, rtol=1e-12, atol=1e-9)


def test_state_before_start_and_after_end():
    rng = np.random.default_rng(3)
    t0, positions = random_plan(rng, num_tail=0)
    spline = QuinticSpline.through_samples(t0, DT, positions)
    velocities, accelerations = knot_derivatives(positions, DT)
    for time in (t0 - 10.0, t0 - 1e-9):
        q, qd, qdd = spline.evaluate(time)
        assert_allclose(q, positions[0], rtol=0, atol=1e-15)
        assert_allclose(qd, velocities[0], rtol=0, atol=1e-15)
        assert_allclose(qdd, accelerations[0], rtol=0, atol=1e-15)
    assert spline.end_time_s == pytest.approx(t0 + (len(positions) - 1) * DT, abs=1e-12)
    for time in (spline.end_time_s, spline.end_time_s + 1e3):
        q, qd, qdd = spline.evaluate(time)
        assert_allclose(q, positions[-1], rtol=0, atol=1e-15)
        assert not qd.any() and not qdd.any()


def test_hold_is_constant_everywhere():
    q_hold = np.array([0.1, -0.2, 0.3])
    spline = QuinticSpline.hold(2.0, q_hold)
    assert spline.num_segments == 0 and spline.rest_time_s == 2.0
    q, qd, qdd = spline.evaluate_many(np.array([-1.0, 2.0, 5.0]))
    assert_allclose(q, np.tile(q_hold, (3, 1)), rtol=0, atol=0)
    assert not qd.any() and not qdd.any()


def test_rest_time_is_where_the_held_tail_begins():
    rng = np.random.default_rng(4)
    t0, positions = random_plan(rng, num_moving=20, num_tail=5, num_joints=3)
    spline = QuinticSpline.through_samples(t0, DT, positions)
    # The motion stops abruptly at sample 19, which is held from there on. The five-point
    # rule rang into the held tail up to the knot whose two neighbours on each side are held
    # (21); the shape rule stops at 19 (v = 0, curving back toward the motion only) and holds
    # from the next knot on, the first inside the plateau.
    assert spline.rest_time_s == pytest.approx(t0 + 20 * DT, abs=1e-12)
    q, qd, qdd = spline.evaluate_many(np.linspace(spline.rest_time_s, spline.end_time_s, 20))
    assert_allclose(q, np.tile(positions[-1], (20, 1)), rtol=0, atol=1e-15)
    # At the rest time itself the previous segment may be picked (s = 1): round-off only.
    assert np.abs(qd).max() < 1e-12 and np.abs(qdd).max() < 1e-9
    _, qd_before, _ = spline.evaluate(spline.rest_time_s - 0.5 * DT)
    assert np.abs(qd_before).max() > 1e-3


def test_reproduces_a_global_quadratic():
    # Every knot derivative is exact for a quadratic, so each segment's quintic is that
    # quadratic (six end conditions fix it): the spline equals it everywhere, not just at knots.
    rng = np.random.default_rng(5)
    c0, c1, c2 = rng.normal(size=(3, 5))
    t0 = 1.5
    positions = c0 + c1 * (np.arange(25)[:, None] * DT) + c2 * (np.arange(25)[:, None] * DT) ** 2
    spline = QuinticSpline.through_samples(t0, DT, positions)
    # Up to, not at, the end: from end_time_s on the spline holds with zero velocity.
    times = np.linspace(t0, spline.end_time_s, 301)[:-1]
    tau = (times - t0)[:, None]
    q, qd, qdd = spline.evaluate_many(times)
    assert_allclose(q, c0 + c1 * tau + c2 * tau ** 2, rtol=0, atol=1e-11)
    assert_allclose(qd, c1 + 2 * c2 * tau, rtol=0, atol=1e-9)
    assert_allclose(qdd, np.broadcast_to(2 * c2, q.shape), rtol=0, atol=1e-6)


def test_quintic_velocity_error_is_fourth_order():
    # Not exact for quintics: the five-point knot velocities are off by O(dt^4), so the
    # spline's velocity error should shrink about sixteen-fold when dt halves.
    def max_velocity_error(dt):
        c5 = 2.0
        num = int(round(1.0 / dt)) + 1
        grid = np.arange(num)[:, None] * dt
        spline = QuinticSpline.through_samples(0.0, dt, c5 * grid ** 5)
        times = np.linspace(4 * dt, 1.0 - 4 * dt, 500)   # away from the lower-order ends
        _, qd, _ = spline.evaluate_many(times)
        return np.abs(qd[:, 0] - 5 * c5 * times ** 4).max()

    coarse = max_velocity_error(DT)
    fine = max_velocity_error(DT / 2)
    assert 0 < coarse < 10.0 * DT ** 4
    assert 12.0 < coarse / fine < 20.0


@pytest.mark.parametrize('seed', SEEDS)
def test_from_state_starts_exactly_in_the_given_state_and_is_c2(seed):
    rng = np.random.default_rng(seed)
    t0, positions = random_plan(rng)
    num_joints = positions.shape[1]
    t_start = t0 + 0.31
    # Off the plan's own state by a few cm, dm/s, m/s^2 so the first segment's jerk (and with
    # it what 1e-10 s can change) stays moderate.
    on_plan = QuinticSpline.through_samples(t0, DT, positions).evaluate(t_start)
    q, qd, qdd = (x + rng.uniform(-1, 1, num_joints) * scale
                  for x, scale in zip(on_plan, (0.02, 0.2, 2.0)))
    spline = QuinticSpline.from_state(t_start, q, qd, qdd, t0, DT, positions)
    start = spline.evaluate(t_start)
    for got, requested in zip(start, (q, qd, qdd)):
        assert_allclose(got, requested, rtol=0, atol=1e-12)
    # 0.31 s = 9.3 steps: knot 10 is 0.7 dt away (more than the 0.25 dt gap), so it comes first.
    times = knot_times(t0, len(positions))
    assert spline.start_time_s == t_start
    first_kept = 10
    assert_allclose(spline.evaluate_many(times[first_kept:])[0], positions[first_kept:],
                    rtol=0, atol=1e-12)
    left, right = left_right(spline, times[first_kept:-1])
    assert_continuous(left, right)


def test_from_state_skips_a_knot_closer_than_the_gap():
    rng = np.random.default_rng(6)
    t0, positions = random_plan(rng, num_joints=2)
    t_start = t0 + 9.9 * DT   # knot 10 is 0.1 dt away
    q, qd, qdd = np.array([5.0, 5.0]), np.zeros(2), np.zeros(2)
    skipping = QuinticSpline.from_state(t_start, q, qd, qdd, t0, DT, positions)
    assert np.abs(skipping.evaluate(t0 + 10 * DT)[0] - positions[10]).max() > 1e-3
    assert_allclose(skipping.evaluate(t0 + 11 * DT)[0], positions[11], rtol=0, atol=1e-12)
    no_gap = QuinticSpline.from_state(t_start, q, qd, qdd, t0, DT, positions, min_first_gap_s=0)
    assert_allclose(no_gap.evaluate(t0 + 10 * DT)[0], positions[10], rtol=0, atol=1e-12)


def test_from_state_after_the_plan_comes_to_rest_at_its_last_sample():
    positions = np.array([[0.0], [0.2], [0.3], [0.3]])
    t_start = 10 * DT
    spline = QuinticSpline.from_state(t_start, [0.5], [1.0], [0.0], 0.0, DT, positions)
    assert spline.end_time_s == pytest.approx(11 * DT, abs=1e-12)
    q, qd, qdd = spline.evaluate(spline.end_time_s - 1e-9)
    assert_allclose(q, [0.3], atol=1e-9)
    assert_allclose(qd, [0.0], atol=1e-6)
    assert_allclose(qdd, [0.0], atol=1e-3)


@pytest.mark.parametrize('seed', SEEDS)
def test_from_state_equals_the_old_spline_on_the_shared_window(seed):
    # LiPo's new plan starts later on the same grid and copies the old plan's frozen samples;
    # past them it goes elsewhere. Started from the old spline's state, the new spline must be
    # the old one on every segment whose six samples are shared, and differ after.
    rng = np.random.default_rng(seed)
    t0_old, old_positions = random_plan(rng, num_moving=40)
    num_joints = old_positions.shape[1]
    old = QuinticSpline.through_samples(t0_old, DT, old_positions)
    offset, num_shared = 2, 10
    new_positions = old_positions[offset:offset + 30].copy()
    new_positions[num_shared:] += rng.uniform(0.2, 0.4, num_joints)
    t0_new = t0_old + offset * DT
    t_switch = t0_new + 1.4 * DT   # next knot 0.6 dt away, not skipped
    new = QuinticSpline.from_state(t_switch, *old.evaluate(t_switch), t0_new, DT, new_positions)
    # A segment [k, k+1] depends on samples k-2 .. k+3 (five-point knot derivatives).
    shared_end = t0_new + (num_shared - 4) * DT
    shared_times = np.linspace(t_switch, shared_end, 200)
    for got, expected in zip(new.evaluate_many(shared_times), old.evaluate_many(shared_times)):
        assert_allclose(got, expected, rtol=1e-12, atol=1e-9)
    later = np.linspace(shared_end + 0.2 * DT, shared_end + 3 * DT, 20)
    assert np.abs(new.evaluate_many(later)[0] - old.evaluate_many(later)[0]).max() > 1e-3


@pytest.mark.parametrize('num_samples', [1, 2, 3])
def test_short_plans(num_samples):
    positions = np.array([[0.0, 1.0], [0.5, 1.0], [0.7, 1.0]])[:num_samples]
    spline = QuinticSpline.through_samples(0.0, DT, positions)
    q, qd, qdd = spline.evaluate_many(knot_times(0.0, num_samples))
    assert_allclose(q, positions, rtol=0, atol=1e-12)
    assert np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))
    assert_allclose(spline.evaluate(10.0)[0], positions[-1], rtol=0, atol=0)


@pytest.mark.parametrize('bad', [np.zeros(3), np.zeros((0, 2)), np.zeros((3, 0)),
                                 np.array([[0.0, np.nan]]), np.array([[np.inf]])])
def test_invalid_positions_raise(bad):
    with pytest.raises(ValueError):
        QuinticSpline.through_samples(0.0, DT, bad)
    with pytest.raises(ValueError):
        QuinticSpline.from_state(0.0, [0.0], [0.0], [0.0], 0.0, DT, bad)


def test_invalid_arguments_raise():
    positions = np.zeros((4, 2))
    for dt in (0.0, -DT, np.nan):
        with pytest.raises(ValueError):
            QuinticSpline.through_samples(0.0, dt, positions)
    with pytest.raises(ValueError):
        QuinticSpline.from_state(0.0, [0.0], [0.0, 0.0], [0.0, 0.0], 0.0, DT, positions)
    with pytest.raises(ValueError):
        QuinticSpline.from_state(0.0, [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], 0.0, DT, positions,
                                 min_first_gap_s=-1.0)
    with pytest.raises(ValueError):
        QuinticSpline.hold(np.nan, [0.0])


# --- Limit-aware knot derivatives (issue 12, item 6) ---

def segment_end_states(spline):
    """Return (q, qd, qdd) at the start and at the end of every segment, each (M, J)."""
    # Read from the coefficients: comparing both sides of a knot to 1e-9 relative needs the
    # exact end values, which sampling at t_k -/+ eps cannot give.
    coefficients = spline._coefficients
    inverse_h = spline._segment_inverse_durations[:, None]
    k = np.arange(6)[None, :, None]
    start = (coefficients[:, 0], coefficients[:, 1] * inverse_h,
             2.0 * coefficients[:, 2] * inverse_h ** 2)
    end = (coefficients.sum(axis=1), (k * coefficients).sum(axis=1) * inverse_h,
           (k * (k - 1) * coefficients).sum(axis=1) * inverse_h ** 2)
    return start, end


def assert_c2_at_knots(spline):
    """Assert q, qd, qdd agree on both sides of every interior knot to 1e-9 relative."""
    start, end = segment_end_states(spline)
    for after, before in zip(start, end):
        scale = 1.0 + np.abs(before[:-1])
        assert np.all(np.abs(after[1:] - before[:-1]) <= 1e-9 * scale)


def dense_times(spline, per_segment=40):
    """Return times covering every segment densely, knots included."""
    return np.linspace(spline.start_time_s, spline.end_time_s,
                       per_segment * max(spline.num_segments, 1) + 1)


@st.composite
def plans_at_limits(draw):
    """Return (positions, lower, upper): plans whose knots are inside and touch the limits."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kind = draw(st.sampled_from(['clipped', 'touching', 'near', 'step to limit',
                                 'stop at limit']))
    num_joints = int(rng.integers(1, 5))
    num_steps = int(rng.integers(3, 50))
    _, positions = random_plan(rng, num_moving=num_steps, num_tail=int(rng.integers(0, 5)),
                               num_joints=num_joints)
    positions = positions + rng.normal(0.0, rng.uniform(0, 5e-3), positions.shape)
    if kind == 'clipped':
        lower = np.quantile(positions, rng.uniform(0, 0.3), axis=0)
        upper = np.quantile(positions, rng.uniform(0.7, 1.0), axis=0)
        positions = np.clip(positions, lower, upper)
    elif kind == 'touching':
        lower, upper = positions.min(axis=0), positions.max(axis=0)
    elif kind == 'near':
        lower = positions.min(axis=0) - rng.uniform(0, 2e-3, num_joints)
        upper = positions.max(axis=0) + rng.uniform(0, 2e-3, num_joints)
    elif kind == 'step to limit':
        lower, upper = np.zeros(num_joints), np.full(num_joints, 0.04)
        positions = np.zeros_like(positions)
        positions[int(rng.integers(0, len(positions))):] = 0.04
    else:
        upper = positions.max(axis=0) - rng.uniform(0, 0.1, num_joints)
        lower = np.minimum(positions.min(axis=0), upper)
        positions = np.minimum(positions, upper)
    return positions, lower, upper


def assert_inside(q, lower, upper):
    """Assert positions lie inside the limits up to float rounding."""
    assert np.all(q <= upper + 1e-12) and np.all(q >= lower - 1e-12), (
        f'leaves the limits by {max(np.max(q - upper), np.max(lower - q)):.3g} rad')


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plan=plans_at_limits(), t0=st.floats(-5.0, 100.0))
def test_plans_that_touch_the_limits_stay_inside_them_and_c2(plan, t0):
    positions, lower, upper = plan
    spline = QuinticSpline.through_samples(t0, DT, positions, lower=lower, upper=upper)
    q, _, _ = spline.evaluate_many(dense_times(spline))
    assert_inside(q, lower, upper)
    assert_c2_at_knots(spline)
    # Still through the samples.
    knots, _, _ = spline.evaluate_many(knot_times(t0, len(positions)))
    assert_allclose(knots, positions, rtol=0, atol=1e-12)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plan=plans_at_limits(), offset_steps=st.floats(0.0, 0.7))
def test_from_state_with_limits_equals_through_samples_on_the_plan(plan, offset_steps):
    # Started from the limit-aware spline's own state, the new spline is that spline: the
    # knots are limited the same way, so plan switches stay C2 and inside. (Offsets up to
    # 0.7 dt: the next knot is not skipped by the quarter-step gap.)
    positions, lower, upper = plan
    if len(positions) < 4:
        return
    old = QuinticSpline.through_samples(0.0, DT, positions, lower=lower, upper=upper)
    t_switch = (1.0 + offset_steps) * DT
    new = QuinticSpline.from_state(t_switch, *old.evaluate(t_switch), 0.0, DT, positions,
                                   lower=lower, upper=upper)
    times = np.linspace(t_switch, old.end_time_s - 1e-9, 300)   # the end times round apart
    for got, expected in zip(new.evaluate_many(times), old.evaluate_many(times)):
        assert_allclose(got, expected, rtol=1e-9, atol=1e-9)
    assert_inside(new.evaluate_many(dense_times(new))[0], lower, upper)
    assert_c2_at_knots(new)


def test_a_clean_chunk_reaching_a_limit_no_longer_overshoots_it():
    # The case: a clean motion that reaches the upper limit and stays there.
    times = np.arange(30) * DT
    upper = np.array([0.5])
    positions = np.minimum(0.3 + 0.25 * np.sin(2 * np.pi * 0.8 * times), upper[0])[:, None]
    unlimited = QuinticSpline.through_samples(0.0, DT, positions)
    limited = QuinticSpline.through_samples(0.0, DT, positions, lower=[-1.0], upper=upper)
    assert unlimited.evaluate_many(dense_times(unlimited))[0].max() > upper[0] + 1e-5
    assert_inside(limited.evaluate_many(dense_times(limited))[0], np.array([-1.0]), upper)
    assert_c2_at_knots(limited)


@pytest.mark.parametrize('seed', SEEDS)
def test_limits_away_from_the_plan_change_nothing_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    t0, positions = random_plan(rng)
    num_joints = positions.shape[1]
    lower = positions.min(axis=0) - 0.05
    upper = positions.max(axis=0) + 0.05
    plain = QuinticSpline.through_samples(t0, DT, positions)
    times = dense_times(plain)
    for limits in ({'lower': lower, 'upper': upper}, {'upper': upper}, {'lower': lower},
                   {'lower': np.full(num_joints, -np.inf), 'upper': np.full(num_joints, np.inf)}):
        limited = QuinticSpline.through_samples(t0, DT, positions, **limits)
        for got, expected in zip(limited.evaluate_many(times), plain.evaluate_many(times)):
            np.testing.assert_array_equal(got, expected)
        state = plain.evaluate(t0 + 3.3 * DT)
        started = QuinticSpline.from_state(t0 + 3.3 * DT, *state, t0, DT, positions, **limits)
        reference = QuinticSpline.from_state(t0 + 3.3 * DT, *state, t0, DT, positions)
        for got, expected in zip(started.evaluate_many(times), reference.evaluate_many(times)):
            np.testing.assert_array_equal(got, expected)


def test_limit_aware_derivatives_at_a_knot_on_the_limit():
    positions = np.array([[0.40], [0.46], [0.49], [0.50], [0.495], [0.48]])
    velocities, accelerations = knot_derivatives(positions, DT)
    assert velocities[3, 0] > 0
    limited_v, limited_a = limit_knot_derivatives(positions, velocities, accelerations, DT,
                                                  np.array([-1.0]), np.array([0.5]))
    assert limited_v[3, 0] == 0.0 and limited_a[3, 0] <= 0.0
    # Knots with room that meet the condition keep their values exactly.
    np.testing.assert_array_equal(limited_v[:2], velocities[:2])


@pytest.mark.parametrize('limits', [{'lower': [0.0]}, {'upper': [0.0, 1.0, 2.0]},
                                    {'lower': [1.0, 1.0], 'upper': [0.0, 2.0]},
                                    {'lower': [np.nan, 0.0]}])
def test_invalid_limits_raise(limits):
    with pytest.raises(ValueError):
        QuinticSpline.through_samples(0.0, DT, np.zeros((4, 2)), **limits)
    with pytest.raises(ValueError):
        QuinticSpline.from_state(0.0, [0, 0], [0, 0], [0, 0], 0.0, DT, np.zeros((4, 2)),
                                 **limits)


# ------------------------------------------------------------------- shape preservation
STEP_COLUMNS = {
    # The case: a gripper closing in one sample (before: -0.0041 ... 0.0441 rad).
    'gripper step': [0.0] * 10 + [0.04] * 10,
    'step in two samples': [0.0] * 10 + [0.02] + [0.04] * 10,
    'pulse': [0.0] * 10 + [0.04] + [0.0] * 10,
    'two-sample pulse': [0.0] * 10 + [0.04] * 2 + [0.0] * 10,
    'step at the last sample': [0.0] * 10 + [0.04],
    'step at the first sample': [0.0] + [0.04] * 10,
    'stairs': [0.0] * 4 + [0.02] * 3 + [0.04] * 4 + [-0.01] * 3,
}


def shape_violation(spline, positions):
    """Return how far the spline passes [min, max] of the samples around each segment."""
    times = dense_times(spline)
    q = spline.evaluate_many(times)[0]
    index = np.clip(np.floor((times - spline.start_time_s) / DT).astype(int), 0,
                    positions.shape[0] - 2)
    padded = np.vstack((positions[:1], positions, positions[-1:]))
    around = np.stack([padded[index + k] for k in range(4)])   # samples i-1 .. i+2
    return np.maximum(q - around.max(axis=0), around.min(axis=0) - q).max(axis=0)


@pytest.mark.parametrize('name', sorted(STEP_COLUMNS))
def test_steps_pulses_and_plateaus_do_not_overshoot(name):
    # Fails on the five-point rule alone (0.0041 rad past a 0.04 rad gripper step).
    column = np.array(STEP_COLUMNS[name])
    positions = np.column_stack((column, 0.3 + 0.2 * np.sin(np.arange(column.size) * 0.3)))
    spline = QuinticSpline.through_samples(0.0, DT, positions)
    q = spline.evaluate_many(np.arange(0.0, spline.end_time_s, 1.0 / 400.0))[0]
    assert q[:, 0].min() >= column.min() - 1e-12 and q[:, 0].max() <= column.max() + 1e-12
    assert shape_violation(spline, positions)[0] <= 1e-12
    assert_c2_at_knots(spline)


def test_smooth_motion_keeps_its_five_point_knot_derivatives_bit_for_bit():
    # Sinusoids at 30 Hz up to 3 Hz (peaks on, between and midway between samples) and the
    # synthetic task motions (holds, reaches, throws, gripper moves): nothing is shaped.
    from lipo_ros import synthetic
    from lipo_ros.core.spline import five_point_knot_derivatives
    plans = []
    for frequency in (0.1, 0.5, 1.0, 2.0, 3.0):
        for phase in np.linspace(0.0, np.pi, 5):
            times = np.arange(120) * DT
            plans.append(np.column_stack((np.sin(2 * np.pi * frequency * times + phase),
                                          0.3 * np.cos(2.6 * np.pi * frequency * times))))
    for seed in range(4):
        motion = synthetic.task_stream(seed, gripper=True)
        plans.append(motion.positions(motion.start_time_s
                                      + np.arange(int(motion.duration_s / DT)) * DT))
    for positions in plans:
        for got, expected in zip(knot_derivatives(positions, DT),
                                 five_point_knot_derivatives(positions, DT)):
            np.testing.assert_array_equal(got, expected)


@st.composite
def steps_beside_smooth(draw):
    """Return (positions, step_columns): piecewise-constant columns and smooth ones."""
    num_samples = draw(st.integers(6, 40))
    num_joints = draw(st.integers(2, 5))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 31)))
    step_columns = rng.random(num_joints) < 0.5
    step_columns[0] = True
    step_columns[-1] = False
    times = np.arange(num_samples) * DT
    positions = (rng.uniform(-1, 1, num_joints)
                 + rng.uniform(0.05, 0.5, num_joints)
                 * np.sin(rng.uniform(0.2, 2.0, num_joints) * 2 * np.pi * times[:, None]
                          + rng.uniform(0, 2 * np.pi, num_joints)))
    for column in np.flatnonzero(step_columns):
        # Levels held at least two samples, jumping in one (a gripper, a pass-through joint).
        # The last one too: past the end the samples continue in a straight line, so a jump
        # into the very last sample after a short hold can look like a smooth peak.
        levels = []
        while len(levels) < num_samples - 1:
            levels += [rng.choice([0.0, 0.04, rng.uniform(-0.2, 0.2)])] * int(rng.integers(2, 7))
        levels = levels[:num_samples - 1]
        positions[:, column] = levels + levels[-1:]
    return positions, step_columns


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plan=steps_beside_smooth(), limited=st.booleans())
def test_step_columns_stay_between_their_samples_and_smooth_columns_are_unchanged(plan,
                                                                                  limited):
    from lipo_ros.core.spline import five_point_knot_derivatives
    positions, step_columns = plan
    limits = ({'lower': positions.min(axis=0), 'upper': positions.max(axis=0)} if limited
              else {})
    spline = QuinticSpline.through_samples(0.0, DT, positions, **limits)
    assert np.all(shape_violation(spline, positions)[step_columns] <= 1e-12)
    assert_c2_at_knots(spline)
    velocities, accelerations = knot_derivatives(positions, DT)
    five_v, five_a = five_point_knot_derivatives(positions, DT)
    smooth = ~step_columns
    np.testing.assert_array_equal(velocities[:, smooth], five_v[:, smooth])
    np.testing.assert_array_equal(accelerations[:, smooth], five_a[:, smooth])
    if limited:
        assert_inside(spline.evaluate_many(dense_times(spline))[0], limits['lower'],
                      limits['upper'])


@pytest.mark.parametrize('offset_steps', [0.0, 3.3, 9.5, 10.2])
def test_from_state_on_a_step_plan_is_the_shaped_spline_and_c2(offset_steps):
    # A switch onto a plan with a gripper step continues the same (shaped) knots: from the
    # first knot on it equals through_samples, so the step does not ring after a switch.
    column = np.array(STEP_COLUMNS['gripper step'])
    positions = np.column_stack((column, 0.3 + 0.2 * np.sin(np.arange(column.size) * 0.3)))
    plain = QuinticSpline.through_samples(0.0, DT, positions)
    t = offset_steps * DT
    started = QuinticSpline.from_state(t, *plain.evaluate(t), 0.0, DT, positions)
    times = np.linspace(t, plain.end_time_s, 400)
    for got, expected in zip(started.evaluate_many(times), plain.evaluate_many(times)):
        assert_allclose(got, expected, rtol=0, atol=1e-9)
    assert_c2_at_knots(started)


# Every rejection names the argument and the value at fault (the follower logs the message).
NAN = float('nan')


@pytest.mark.parametrize('build, message', [
    (lambda: QuinticSpline.through_samples(NAN, DT, np.zeros((4, 2))),
     't0 must be finite, got nan'),
    (lambda: QuinticSpline.through_samples(0.0, 0.0, np.zeros((4, 2))),
     'dt must be finite and > 0, got 0.0'),
    (lambda: QuinticSpline.through_samples(0.0, DT, np.zeros((4, 0))),
     'plan positions must have shape (N, J) with N, J >= 1, got shape (4, 0)'),
    (lambda: QuinticSpline.through_samples(0.0, DT, [[0.0], [np.inf]]),
     'plan positions contain NaN or infinite values'),
    (lambda: QuinticSpline.through_samples(0.0, DT, np.zeros((4, 2)), lower=[0.0]),
     'lower must be 2 numbers (no NaN), got [0.0]'),
    (lambda: QuinticSpline.through_samples(0.0, DT, np.zeros((4, 2)), upper=[0.0, NAN]),
     'upper must be 2 numbers (no NaN), got [0.0, nan]'),
    (lambda: QuinticSpline.through_samples(0.0, DT, np.zeros((4, 2)), lower=[1.0, 1.0],
                                           upper=[0.0, 2.0]),
     'lower must be <= upper for every joint'),
    (lambda: QuinticSpline.from_state(NAN, [0, 0], [0, 0], [0, 0], 0.0, DT, np.zeros((4, 2))),
     't must be finite, got nan'),
    (lambda: QuinticSpline.from_state(0.0, [0, 0], [0, 0], [0, 0], NAN, DT, np.zeros((4, 2))),
     't0 must be finite, got nan'),
    (lambda: QuinticSpline.from_state(0.0, [0, 0], [0, 0], [0, 0], 0.0, DT, np.zeros((4, 2)),
                                      -1.0),
     'min_first_gap_s must be finite and >= 0, got -1.0'),
    (lambda: QuinticSpline.from_state(0.0, [0, 0, 0], [0, 0], [0, 0], 0.0, DT,
                                      np.zeros((4, 2))),
     'q must have 2 entries, got shape (3,)'),
    (lambda: QuinticSpline.from_state(0.0, [0, 0], [[0], [NAN]], [0, 0], 0.0, DT,
                                      np.zeros((4, 2))),
     'qd contains NaN or infinite values'),
    (lambda: QuinticSpline.from_state(0.0, [0, 0], [0, 0], [0], 0.0, DT, np.zeros((4, 2))),
     'qdd must have 2 entries, got shape (1,)'),
    (lambda: QuinticSpline.hold(NAN, [0.0]), 't must be finite, got nan'),
    (lambda: QuinticSpline.hold(0.0, []), 'hold position must be a non-empty finite vector, '
     'got []'),
    (lambda: QuinticSpline.hold(0.0, [0.0, NAN]), 'hold position must be a non-empty finite '
     'vector, got [ 0. nan]'),
])
def test_each_rejection_names_what_is_wrong(build, message):
    with pytest.raises(ValueError) as raised:
        build()
    assert str(raised.value) == message


@pytest.mark.parametrize('q', [[0.7], [[0.1], [-0.2], [0.3]]])
def test_a_hold_stays_at_its_position_at_every_time(q):
    hold = QuinticSpline.hold(2.0, q)
    expected = np.array(q, dtype=float).reshape(-1)
    assert hold.num_segments == 0 and hold.num_joints == expected.size
    assert hold.start_time_s == hold.end_time_s == hold.rest_time_s == 2.0
    np.testing.assert_array_equal(hold.final_position, expected)
    times = np.array([0.0, 2.0, 2.5, 100.0])
    q_many, qd_many, qdd_many = hold.evaluate_many(times)
    np.testing.assert_array_equal(q_many, np.tile(expected, (4, 1)))
    np.testing.assert_array_equal(qd_many, 0.0)
    np.testing.assert_array_equal(qdd_many, 0.0)
    for t in times:
        state = hold.evaluate(t)
        assert [x.shape for x in state] == [expected.shape] * 3
        np.testing.assert_array_equal(state[0], expected)
        np.testing.assert_array_equal(state[1], 0.0)
        np.testing.assert_array_equal(state[2], 0.0)


@pytest.mark.parametrize('num_samples', [2, 3, 4, 5, 6])
def test_short_plans_get_exact_derivatives_where_the_formulas_promise_them(num_samples):
    # A line (two samples), a parabola (three or four) and a quartic (five, six): the
    # one-sided, three-point and five-point formulas are exact for these respectively.
    dt = 0.05
    t = np.arange(num_samples) * dt
    if num_samples == 2:
        p, v, a = 0.1 + 0.3 * t, np.full(2, 0.3), np.zeros(2)
    elif num_samples <= 4:
        p, v, a = 0.1 + 0.3 * t - 1.0 * t ** 2, 0.3 - 2.0 * t, np.full(num_samples, -2.0)
    else:
        p = 0.1 + 0.3 * t - 2.0 * t ** 2 + 5.0 * t ** 4
        v = 0.3 - 4.0 * t + 20.0 * t ** 3
        a = -4.0 + 60.0 * t ** 2
    velocities, accelerations = knot_derivatives(p[:, None], dt)
    if num_samples >= 5:
        # Only the interior five-point knots are exact for a quartic.
        velocities, accelerations, v, a = (x[2:-2] for x in (velocities, accelerations, v, a))
    assert_allclose(velocities[:, 0], v, rtol=0, atol=1e-9)
    assert_allclose(accelerations[:, 0], a, rtol=0, atol=1e-7)


@pytest.mark.parametrize('gap', [None, 0.0])
def test_from_state_joins_the_first_knot_later_than_the_gap(gap):
    # 32 Hz so that knot times, start times and the gap are exact in binary: the start times
    # below put t + gap exactly on knots, just before and just after them, and past the end.
    dt = 1.0 / 32.0
    t0 = 4.0
    positions = np.linspace(0.0, 0.3, 10)[:, None] + np.array([0.0, 0.1])
    num_samples = positions.shape[0]
    used_gap = 0.25 * dt if gap is None else gap
    for knots_after_t0 in (-3.0, -1.0, 0.0, 0.5, 1.0, 2.0, 2.75, 7.0, 8.0, 8.5, 9.0, 12.0):
        t = t0 + knots_after_t0 * dt - used_gap
        for nudge in (-dt / 64, 0.0, dt / 64):
            start = t + nudge
            first = next(k for k in range(num_samples + 20)
                         if t0 + k * dt > start + used_gap)
            q = np.array([0.05, -0.02])
            spline = QuinticSpline.from_state(start, q, [0.1, 0.0], [0.0, 0.0], t0, dt,
                                              positions, gap)
            if first >= num_samples:
                # No knot left: one segment to rest at the last sample, on the grid.
                assert spline.num_segments == 1
                assert spline.end_time_s == t0 + first * dt
                np.testing.assert_array_equal(spline.final_position, positions[-1])
            else:
                assert spline.num_segments == num_samples - first
                assert spline.end_time_s == t0 + (num_samples - 1) * dt
                assert_allclose(spline.evaluate(t0 + first * dt)[0], positions[first],
                                rtol=0, atol=1e-12)
            np.testing.assert_array_equal(spline.evaluate(start)[0], q)


def test_knots_heading_into_either_limit_are_projected_onto_the_bound():
    # A fast approach to the lower limit, checked knot by knot against
    # limit_knot_derivatives' docstring: a knot fails if h |v| > 2.5 r + h^2 min(alpha, 0) / 8
    # (r the room, alpha the acceleration away from the limit, both limits); a failing knot's
    # acceleration toward a limit is capped at 20 r / h^2, then |v| set to the bound.
    approach = np.array([-0.20, -0.30, -0.38, -0.44, -0.495, -0.50, -0.50])
    # Joint 0 runs into its lower limit, joint 1 (mirrored) into its upper one.
    positions = np.stack([approach, -approach], axis=1)
    lower, upper = np.array([-0.5, -1.0]), np.array([1.0, 0.5])
    velocities, accelerations = knot_derivatives(positions, DT)
    limited_v, limited_a = limit_knot_derivatives(positions, velocities, accelerations, DT,
                                                  lower, upper)
    h = DT

    def bound(joint, p, a):
        up, down = upper[joint] - p, p - lower[joint]
        return min(2.5 * up + h * h * min(-a, 0.0) / 8.0, 2.5 * down + h * h * min(a, 0.0) / 8.0)

    projected = 0
    for knot, joint in np.ndindex(positions.shape):
        p, v, a = positions[knot, joint], velocities[knot, joint], accelerations[knot, joint]
        if h * abs(v) <= bound(joint, p, a):
            assert (limited_v[knot, joint], limited_a[knot, joint]) == (v, a)
            continue
        projected += 1
        capped = max(min(a, 20.0 * (upper[joint] - p) / h ** 2),
                     -20.0 * (p - lower[joint]) / h ** 2)
        assert limited_a[knot, joint] == pytest.approx(capped, rel=1e-12, abs=1e-12)
        expected_v = np.sign(v) * max(bound(joint, p, capped), 0.0) / h
        assert limited_v[knot, joint] == pytest.approx(expected_v, rel=1e-12, abs=1e-12)
    assert projected == 4       # per joint: the knot on the limit and the one before it
    spline = QuinticSpline.through_samples(0.0, DT, positions, lower=lower, upper=upper)
    assert_inside(spline.evaluate_many(dense_times(spline))[0], lower, upper)


def jerk_integral(spline, start, end, num=4001):
    """Return the integral of the squared jerk over [start, end] (from dense qdd)."""
    times = np.linspace(start, end, num)
    qdd = spline.evaluate_many(times)[2]
    jerk = np.diff(qdd, axis=0) / np.diff(times)[:, None]
    return float(np.sum(jerk ** 2) * (times[1] - times[0]))


@pytest.mark.parametrize('seed', SEEDS)
def test_smooth_knots_keep_the_start_state_the_knots_and_c2_and_minimise_the_jerk(seed):
    # The follower's join: from a state off the new plan's own spline (the running spline
    # was aimed at the old plan's samples), the knots after the join get the (v, a) of least
    # jerk instead of the five-point values.
    rng = np.random.default_rng(seed)
    t0, positions = random_plan(rng, num_moving=40, num_joints=3)
    t_start = t0 + 9.4 * DT
    on_plan = QuinticSpline.through_samples(t0, DT, positions).evaluate(t_start)
    state = tuple(x + rng.uniform(-1, 1, 3) * scale
                  for x, scale in zip(on_plan, (0.0, 0.05, 2.0)))
    smooth_knots = 6
    plain = QuinticSpline.from_state(t_start, *state, t0, DT, positions)
    smooth = QuinticSpline.from_state(t_start, *state, t0, DT, positions,
                                      smooth_knots=smooth_knots)
    for got, requested in zip(smooth.evaluate(t_start), state):
        assert_allclose(got, requested, rtol=0, atol=1e-12)
    times = knot_times(t0, len(positions))
    assert_allclose(smooth.evaluate_many(times[10:])[0], positions[10:], rtol=0, atol=1e-12)
    assert_c2_at_knots(smooth)
    # From the last fixed knot (10 + smooth_knots) on it is the plan's spline, bit for bit.
    later = np.linspace(times[10 + smooth_knots] + 0.01 * DT, times[-1] - 1e-9, 200)
    for got, expected in zip(smooth.evaluate_many(later), plain.evaluate_many(later)):
        np.testing.assert_array_equal(got, expected)
    end = times[10 + smooth_knots]
    least = jerk_integral(smooth, t_start, end)
    assert least < 0.9 * jerk_integral(plain, t_start, end)
    # A minimum: moving any free knot's (v, a) raises the jerk integral.
    free_v, free_a = (np.array([smooth.evaluate(t)[k] for t in times[10:16]])
                      for k in (1, 2))
    for _ in range(5):
        knot_p = positions[10:]
        v = np.vstack((free_v + rng.normal(0, 0.05, free_v.shape),
                       plain.evaluate_many(times[16:])[1]))
        a = np.vstack((free_a + rng.normal(0, 1.0, free_a.shape),
                       plain.evaluate_many(times[16:])[2]))
        durations = np.concatenate(([times[10] - t_start], np.full(len(knot_p) - 1, DT)))
        coefficients = quintic_hermite_coefficients(
            durations, np.vstack((state[0], knot_p[:-1])), np.vstack((state[1], v[:-1])),
            np.vstack((state[2], a[:-1])), knot_p, v, a)
        moved = QuinticSpline(start_time_s=t_start, start_state=state,
                              final_position=knot_p[-1],
                              segment_start_times_s=np.concatenate(([t_start], times[10:-1])),
                              segment_durations_s=durations, coefficients=coefficients,
                              num_leading_segments=1, uniform_origin_s=times[10],
                              uniform_dt_s=DT, end_time_s=times[-1])
        assert jerk_integral(moved, t_start, end) > least


@pytest.mark.parametrize('offset_steps', [3.3, 8.6, 9.5])
def test_smooth_knots_leave_steps_unshaken_and_stay_inside_the_limits(offset_steps):
    # A gripper step and a joint on its limit next to a smooth joint: the step joint keeps
    # its shaped knots (no ringing), the limited joint stays inside, the smooth one is joined
    # with least jerk; C2 throughout.
    column = np.array(STEP_COLUMNS['gripper step'] * 2)
    smooth_column = 0.3 + 0.2 * np.sin(np.arange(column.size) * 0.3)
    at_limit = np.minimum(0.5 + 0.3 * np.sin(np.arange(column.size) * 0.25), 0.7)
    positions = np.column_stack((column, smooth_column, at_limit))
    lower, upper = np.array([0.0, -1.0, -1.0]), np.array([0.04, 1.0, 0.7])
    old = QuinticSpline.through_samples(0.0, DT, positions + [0.0, 0.0, 0.0], lower=lower,
                                        upper=upper)
    t = offset_steps * DT
    state = old.evaluate(t)
    moved = positions.copy()
    moved[int(offset_steps) + 3:, 1] += 0.02           # the smooth joint's plan changed
    plain = QuinticSpline.from_state(t, *state, 0.0, DT, moved, lower=lower, upper=upper)
    smooth = QuinticSpline.from_state(t, *state, 0.0, DT, moved, lower=lower, upper=upper,
                                      smooth_knots=6)
    times = np.arange(t, smooth.end_time_s, 1.0 / 400.0)
    q = smooth.evaluate_many(times)[0]
    assert_inside(q, lower, upper)
    assert q[:, 0].min() >= 0.0 and q[:, 0].max() <= 0.04
    np.testing.assert_array_equal(q[:, 0], plain.evaluate_many(times)[0][:, 0])
    assert np.abs(q[:, 1] - plain.evaluate_many(times)[0][:, 1]).max() > 1e-6
    assert_c2_at_knots(smooth)


def test_smooth_knots_must_be_a_non_negative_integer():
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match='smooth_knots must be an integer >= 0'):
            QuinticSpline.from_state(0.0, [0.0], [0.0], [0.0], 0.0, DT, np.zeros((4, 1)),
                                     smooth_knots=bad)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plan=steps_beside_smooth(), limited=st.booleans(), offset_steps=st.floats(0.0, 5.0))
# Found by this test after the merge: the least-jerk knots curved a held gripper by 11 urad.
@example(plan=(np.array([[0.06094764, -0.42954912], [0.06094764, -0.41643618],
                         [0.06094764, -0.40336481], [0.0, -0.39038042], [0.0, -0.37752813],
                         [0.0, -0.36485261], [0.0, -0.35239789], [0.0, -0.34020725]]),
               np.array([True, False])), limited=False, offset_steps=3.75)
def test_a_smooth_join_keeps_steps_between_their_samples_and_inside_the_limits(
        plan, limited, offset_steps):
    # The follower's join (smooth_knots) from the plan's own spline state: step columns keep
    # their shape after the join knot, every column stays inside limits touching its samples,
    # the knots keep their positions and the spline is C2.
    positions, step_columns = plan
    limits = ({'lower': positions.min(axis=0), 'upper': positions.max(axis=0)} if limited
              else {})
    old = QuinticSpline.through_samples(0.0, DT, positions, **limits)
    t = offset_steps * DT
    if t >= old.end_time_s - 2 * DT:
        return
    new = QuinticSpline.from_state(t, *old.evaluate(t), 0.0, DT, positions, smooth_knots=10,
                                   **limits)
    first = int(np.floor(offset_steps + 0.25)) + 1
    times = knot_times(0.0, len(positions))[first:]
    assert_allclose(new.evaluate_many(times)[0], positions[first:], rtol=0, atol=1e-12)
    assert_c2_at_knots(new)
    after = np.linspace(times[0], new.end_time_s, 40 * len(times))
    q = new.evaluate_many(after)[0]
    index = np.clip(np.floor(after / DT + 1e-9).astype(int), 0, len(positions) - 2)
    padded = np.vstack((positions[:1], positions, positions[-1:]))
    around = np.stack([padded[index + k] for k in range(4)])   # samples i-1 .. i+2
    excess = np.maximum(q - around.max(axis=0), around.min(axis=0) - q).max(axis=0)
    assert np.all(excess[step_columns] <= 1e-12)
    if limited:
        assert_inside(q, limits['lower'], limits['upper'])
