"""
Spline behaviours the mutation run of core/spline.py found untested (docs/testing.md).

The leading segment of ``QuinticSpline.from_state``: its end knot is limited by the per-knot
condition of ``limit_knot_derivatives`` for a duration of one step, but the leading segment can
last up to two (the follower connects a plan that disagrees with the running trajectory over
at least a full step, ``min_first_gap_s = dt``). The per-knot bound ``h |v| <= 2.5 r`` only
tightens with h, so a knot at the bound for dt can carry the segment past the limit over a
longer lead: from rest on the upper limit into a plan stepping away from it, 1.7e-4 rad past
the limit without the re-limiting of the first knot (``_limited_first_knot``), 0 with it.

Also (the 89b0a24 run, docs/mutation_survivors.md): the shape-preserving projection's
documented region and the overshoot check it relies on, steps inside slow ramps, one-joint and
integer-valued plans, the knot acceleration cap and knots at rest on a limit, the rest time of
one-segment splines and evaluate_many past the end on its vectorised path.
"""

from lipo_ros.core import spline as spline_module
from lipo_ros.core.spline import (limit_knot_derivatives, minimum_jerk_knot_derivatives,
                                  QuinticSpline)
import numpy as np
import pytest

DT = 1.0 / 30.0
LIMIT_ROUNDING = 1e-12


def _away_from_limit(limit, direction, room=0.01, slope=3.0):
    """Return samples held on ``limit``, then stepping away (``direction`` -1 from an upper)."""
    steps = np.array([0.0, 0.0, 0.0, 1.0, 1.0 + slope, 1.0 + 2 * slope, 1.0 + 3 * slope,
                      1.0 + 4 * slope])
    return limit + direction * room * steps


def _leading_spline(lead_steps, gap_s=DT, sides=('upper', 'lower')):
    """
    Return (spline, positions, lower, upper, t): a from_state start ``lead_steps`` before knot 3.

    Joint 0 rests on its upper limit and its plan steps down, joint 1 the mirror image at its
    lower limit, joint 2 moves the same way far from its limits. A side not in ``sides`` has
    its joint moved away from that limit (to the middle of a wide range).
    """
    positions = np.stack([_away_from_limit(1.0, -1.0), _away_from_limit(-1.0, 1.0),
                          _away_from_limit(0.0, -1.0)], axis=1)
    lower = np.array([-2.0, -1.0, -5.0])
    upper = np.array([1.0, 2.0, 5.0])
    if 'upper' not in sides:
        upper[0] = 4.0
    if 'lower' not in sides:
        lower[1] = -4.0
    t = 3 * DT - lead_steps * DT
    spline = QuinticSpline.from_state(t, positions[0], np.zeros(3), np.zeros(3), 0.0, DT,
                                      positions, min_first_gap_s=gap_s, lower=lower,
                                      upper=upper)
    return spline, positions, lower, upper, t


@pytest.mark.parametrize('sides', [('upper', 'lower'), ('upper',), ('lower',)])
@pytest.mark.parametrize('lead_steps', [1.5, 1.9, 1.99])
def test_a_long_leading_segment_from_rest_on_a_limit_stays_inside(lead_steps, sides):
    # Each side alone too: the segment is checked against both limits.
    spline, positions, lower, upper, t = _leading_spline(lead_steps, sides=sides)
    first_knot_s = 3 * DT
    assert spline.end_time_s == pytest.approx((len(positions) - 1) * DT)
    times = np.linspace(t, first_knot_s + DT, 2001)
    q, _, _ = spline.evaluate_many(times)
    assert np.all(q <= upper + LIMIT_ROUNDING), np.max(q - upper)
    assert np.all(q >= lower - LIMIT_ROUNDING), np.max(lower - q)
    # Still a spline through the plan's knots from the given state, C2 at the first knot.
    np.testing.assert_allclose(spline.evaluate(first_knot_s)[0], positions[3], atol=1e-12)
    before = spline.evaluate(first_knot_s - 1e-9)
    after = spline.evaluate(first_knot_s + 1e-9)
    for left, right, atol in zip(before, after, (1e-8, 1e-5, 1e-2)):
        np.testing.assert_allclose(left, right, rtol=0, atol=atol)


def test_the_first_knot_is_limited_only_where_the_leading_segment_leaves():
    # The joint far from its limits is the same spline as without limits, bit for bit; the
    # two joints at a limit are changed only on the leading segment and the one after it
    # (the knot's derivatives), and from the second knot on they are the plan's spline.
    spline, positions, lower, upper, t = _leading_spline(1.9)
    free = QuinticSpline.from_state(t, positions[0], np.zeros(3), np.zeros(3), 0.0, DT,
                                    positions, min_first_gap_s=DT)
    times = np.linspace(t, spline.end_time_s, 500)
    limited_q, _, _ = spline.evaluate_many(times)
    free_q, _, _ = free.evaluate_many(times)
    np.testing.assert_array_equal(limited_q[:, 2], free_q[:, 2])
    assert np.max(free_q[:, 0] - upper[0]) > 1e-5      # the case is real: unlimited it leaves
    assert np.max(lower[1] - free_q[:, 1]) > 1e-5
    through = QuinticSpline.through_samples(0.0, DT, positions, lower=lower, upper=upper)
    later = np.linspace(4 * DT, spline.end_time_s - 1e-9, 200)
    for got, expected in zip(spline.evaluate_many(later), through.evaluate_many(later)):
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize('lead_steps, gap_s', [(1.0, 0.5 * DT), (0.9, None), (0.5, None)])
def test_a_leading_segment_inside_the_limits_keeps_the_plans_first_knot(lead_steps, gap_s):
    # Up to one step the per-knot condition already holds for the lead (it tightens with the
    # duration only), so the leading segment stays inside and the knot is the plan's own.
    spline, positions, lower, upper, t = _leading_spline(lead_steps, gap_s)
    through = QuinticSpline.through_samples(0.0, DT, positions, lower=lower, upper=upper)
    q, _, _ = spline.evaluate_many(np.linspace(t, 3 * DT, 400))
    assert np.all(q <= upper + LIMIT_ROUNDING) and np.all(q >= lower - LIMIT_ROUNDING)
    got = spline.evaluate(3 * DT + 1e-12)
    expected = through.evaluate(3 * DT + 1e-12)
    for got_x, expected_x, atol in zip(got, expected, (1e-12, 1e-9, 1e-6)):
        np.testing.assert_allclose(got_x, expected_x, rtol=0, atol=atol)


# Survivors of the core/spline.py run of 2026-12-18 (second session; see
# docs/mutation_survivors_today.md).

def _hermite_coefficients_by_solving(h, state):
    """Return the quintic's coefficients in s = t / h for end states (p, v, a) at s = 0, 1."""
    # Rows: p, dp/dt, d2p/dt2 at s = 0 and s = 1 of sum_k c_k s^k (independent of spline.py).
    rows = []
    for s in (0.0, 1.0):
        for order in range(3):
            row = [0.0] * 6
            for k in range(order, 6):
                falling = np.prod(np.arange(k - order + 1, k + 1)) if order else 1.0
                row[k] = falling * s ** (k - order) / h ** order
            rows.append(row)
    return np.linalg.solve(np.array(rows), state)


def _jerk_integral(h, state):
    """Return int_0^h (d3q/dt3)^2 dt of the quintic Hermite segment, by Gauss-Legendre."""
    c = _hermite_coefficients_by_solving(h, state)
    nodes, weights = np.polynomial.legendre.leggauss(6)
    s = (nodes + 1.0) / 2.0
    jerk = (6.0 * c[3] + 24.0 * c[4] * s + 60.0 * c[5] * s ** 2) / h ** 3
    return float(np.sum(weights / 2.0 * jerk ** 2) * h)


@pytest.mark.parametrize('duration_steps', [1.0, 0.4, 1.9])
def test_the_jerk_form_is_the_jerk_integral_of_the_segment(duration_steps):
    # x^T Q x of _segment_jerk_form is the jerk integral over a segment of that many steps,
    # in grid units (v per step, a per step^2); the Gram matrix behind it is recomputed here
    # (it is a module constant, built at import, which a mutation run never reaches).
    rng = np.random.default_rng(int(duration_steps * 10))
    gram = spline_module._hermite_jerk_gram()
    np.testing.assert_array_equal(gram, spline_module._HERMITE_JERK_GRAM)
    form = spline_module._segment_jerk_form(duration_steps)
    for _ in range(20):
        state = rng.normal(size=6)
        expected = _jerk_integral(duration_steps, state)
        assert state @ form @ state == pytest.approx(expected, rel=1e-9, abs=1e-12)
        unit = _jerk_integral(1.0, state)
        assert state @ gram @ state == pytest.approx(unit, rel=1e-9, abs=1e-12)


def test_minimum_jerk_knots_ignore_knots_after_the_last_fixed_one():
    # Knots are (K, J) with K > num_free: those after knot num_free do not enter.
    rng = np.random.default_rng(7)
    knot_p, knot_v, knot_a = (rng.normal(size=(9, 2)) for _ in range(3))
    start = tuple(rng.normal(size=(3, 2)))
    exact = minimum_jerk_knot_derivatives(start, 1.3, knot_p[:4], knot_v[:4], knot_a[:4],
                                          DT, 3)
    longer = minimum_jerk_knot_derivatives(start, 1.3, knot_p, knot_v, knot_a, DT, 3)
    for got, expected in zip(longer, exact):
        np.testing.assert_array_equal(got, expected)
        assert got.shape == (3, 2)


def test_knots_accelerating_toward_a_limit_are_limited_by_the_documented_bound():
    # h |v| <= 2.5 r + h^2 min(alpha, 0) / 8 (alpha the acceleration away from the limit):
    # with alpha = -10 r / h^2 the bound is 1.25 r. A knot at 0.8 of it keeps its values bit
    # for bit; one at 1.06 of it (still inside 2.5 r - 10 r / 9) gets |v| = the bound, its
    # acceleration (within the 20 r / h^2 cap) kept; a knot outside the limits keeps its values.
    h, room = DT, 0.01
    toward = 10.0 * room / h ** 2
    lower, upper = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    positions = np.array([[1.0 - room, -1.0 + room], [1.0 - room, -1.0 + room],
                          [1.0 + 1e-3, -1.0 - 1e-3]])
    speed = np.array([0.8, 1.06, 1.0]) * 1.25 * room / h
    velocities = np.column_stack((speed, -speed))
    accelerations = np.array([[toward, -toward], [toward, -toward], [toward, -toward]])
    limited_v, limited_a = limit_knot_derivatives(positions, velocities, accelerations, h,
                                                  lower, upper)
    for knot in (0, 2):
        np.testing.assert_array_equal(limited_v[knot], velocities[knot])
        np.testing.assert_array_equal(limited_a[knot], accelerations[knot])
    np.testing.assert_array_equal(limited_a[1], accelerations[1])
    np.testing.assert_allclose(limited_v[1], [1.25 * room / h, -1.25 * room / h], rtol=1e-12)


@pytest.mark.parametrize('start_steps, gap_steps, end_steps', [
    (-0.5, 0.25, 0.0), (-1.9, 1.0, 0.0), (0.3, 0.25, 1.0)])
def test_a_leading_segment_to_the_plans_last_knot_with_limits_ends_there(
        start_steps, gap_steps, end_steps):
    # One knot left after the gap (the plan's last, or beyond it the held last sample one
    # grid step later): with limits, the spline runs from the state to that sample and ends.
    positions = _away_from_limit(1.0, -1.0)[:, None]
    last_s = (len(positions) - 1) * DT
    t = last_s + start_steps * DT
    spline = QuinticSpline.from_state(t, positions[-3], np.zeros(1), np.zeros(1), 0.0, DT,
                                      positions, min_first_gap_s=gap_steps * DT,
                                      lower=np.array([-2.0]), upper=np.array([1.0]))
    assert spline.num_segments == 1
    assert spline.end_time_s == pytest.approx(last_s + end_steps * DT, abs=1e-12)
    q, _, _ = spline.evaluate_many(np.linspace(t, spline.end_time_s, 400))
    assert np.all(q <= 1.0 + LIMIT_ROUNDING) and np.all(q >= -2.0 - LIMIT_ROUNDING)
    np.testing.assert_allclose(spline.evaluate(spline.end_time_s)[0], positions[-1],
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize('slope, lead_steps', [(1.5, 1.9), (3.0, 1.5)])
def test_a_long_leading_segment_that_stays_inside_keeps_the_plans_first_knot(
        slope, lead_steps):
    # Longer than a step, so the knot fails the per-knot condition for the lead's duration,
    # but the segment itself (checked densely on [0, 1]) stays inside: only a segment that
    # leaves the limits has its end knot limited again, so the knot is the plan's own.
    # Joint 0 from rest on its upper limit, joint 1 the mirror image at its lower one.
    positions = np.stack([_away_from_limit(1.0, -1.0, slope=slope),
                          _away_from_limit(-1.0, 1.0, slope=slope)], axis=1)
    lower, upper = np.array([-2.0, -1.0]), np.array([1.0, 2.0])
    t = 3 * DT - lead_steps * DT
    spline = QuinticSpline.from_state(t, positions[0], np.zeros(2), np.zeros(2), 0.0, DT,
                                      positions, min_first_gap_s=DT, lower=lower, upper=upper)
    q, _, _ = spline.evaluate_many(np.linspace(t, 3 * DT, 400))
    assert np.all(q <= upper + LIMIT_ROUNDING) and np.all(q >= lower - LIMIT_ROUNDING)
    through = QuinticSpline.through_samples(0.0, DT, positions, lower=lower, upper=upper)
    got, expected = spline.evaluate(3 * DT + 1e-12), through.evaluate(3 * DT + 1e-12)
    for got_x, expected_x, atol in zip(got, expected, (1e-12, 1e-9, 1e-6)):
        np.testing.assert_allclose(got_x, expected_x, rtol=0, atol=atol)


@pytest.mark.parametrize('start_steps, smooth_knots', [
    (-0.5, 3), (0.2, 6), (4.4, 1), (9.3, 6), (13.6, 6), (14.5, 4)])
def test_smooth_knots_are_the_least_jerk_ones_after_the_start_and_the_plans_elsewhere(
        start_steps, smooth_knots):
    # The definition in from_state's docstring, on a smooth plan without limits: the first
    # smooth_knots knots after t (fewer near the plan's end: its last knot stays fixed) get
    # minimum_jerk_knot_derivatives' (v, a), every other knot the plan's own; from before the
    # plan's first sample to its last knot, smooth_knots = 1 included.
    # Monotone, gently curved samples: no segment passes its end samples, so the shape check
    # (which the new values also go through) changes nothing, at the plan's ends either.
    rng = np.random.default_rng(int(10 * start_steps) + 100 + smooth_knots)
    steps = np.arange(16)[:, None]
    positions = 0.02 * steps * [1.0, -0.5] + 0.0004 * steps ** 2 * [1.0, 1.0]
    t = start_steps * DT
    plain = QuinticSpline.through_samples(0.0, DT, positions)
    state = tuple(x + rng.normal(0.0, scale, 2)
                  for x, scale in zip(plain.evaluate(t), (0.0, 0.05, 1.0)))
    spline = QuinticSpline.from_state(t, *state, 0.0, DT, positions, smooth_knots=smooth_knots)
    first = max(0, int(np.floor(start_steps + 0.25)) + 1)
    num_free = min(smooth_knots, len(positions) - 1 - first)
    knot_times = np.arange(first, len(positions)) * DT
    # The plan's own knot values (what through_samples uses; evaluate() at the last knot
    # would give the rest after the end).
    plan_v, plan_a = spline_module._plan_knot_derivatives(positions, DT, None)
    knot_v, knot_a = plan_v[first:], plan_a[first:]
    expected_v, expected_a = knot_v.copy(), knot_a.copy()
    if num_free > 0:
        free_v, free_a = minimum_jerk_knot_derivatives(
            state, (first * DT - t) / DT, positions[first:], knot_v, knot_a, DT, num_free)
        expected_v[:num_free], expected_a[:num_free] = free_v, free_a
    if num_free == 0:      # the join is at the plan's last knot: nothing to smooth
        unsmoothed = QuinticSpline.from_state(t, *state, 0.0, DT, positions)
        times = np.linspace(t, spline.end_time_s, 50)
        for got_x, expected_x in zip(spline.evaluate_many(times), unsmoothed.evaluate_many(times)):
            np.testing.assert_array_equal(got_x, expected_x)
        return
    got = [spline.evaluate(s) for s in knot_times[:-1]]
    np.testing.assert_allclose([g[0] for g in got], positions[first:-1], rtol=0, atol=1e-12)
    np.testing.assert_allclose([g[1] for g in got], expected_v[:-1], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose([g[2] for g in got], expected_a[:-1], rtol=1e-9, atol=1e-7)


# ----------------------------------------------- the shape-preserving projection (89b0a24)
def _shape_region(positions, dt):
    """
    Return the region of _projected_knots' docstring, per knot: (monotone, sign, bounds).

    bounds = (V_max, A_low(V), A_high(V)) for monotone knots (V = sign h v, A = sign h^2 a),
    and (toward, room) for the others (v = 0, 0 <= toward h^2 a <= 3 room).
    """
    differences = np.diff(positions, axis=0)
    left = np.vstack((differences[:1], differences))
    right = np.vstack((differences, differences[-1:]))
    sign = np.sign(left)
    monotone = sign * np.sign(right) > 0.0
    smaller = np.minimum(np.abs(left), np.abs(right))
    toward = np.where(right != 0.0, np.sign(right), -sign)
    room = np.where(left == 0.0, np.abs(right), np.where(right == 0.0, np.abs(left), smaller))
    return monotone, sign, left, right, smaller, toward, room


def _stepped_plan(rng, num_samples=40, num_joints=4):
    """Return samples mixing held levels, one-sample steps, pulses, ramps and extrema."""
    columns = []
    for _ in range(num_joints):
        column = []
        while len(column) < num_samples:
            kind = rng.integers(4)
            if kind == 0:        # a held level
                column += [rng.choice([0.0, 0.04, rng.uniform(-0.2, 0.2)])] * int(
                    rng.integers(1, 5))
            elif kind == 1:      # a ramp, either way
                start = column[-1] if column else 0.0
                column += list(start + np.cumsum(rng.uniform(0.005, 0.06, int(
                    rng.integers(2, 6))) * rng.choice([-1.0, 1.0])))
            else:                # single samples: steps, pulses, extrema
                column.append(rng.uniform(-0.2, 0.2))
        columns.append(column[:num_samples])
    return np.array(columns).T


@pytest.mark.parametrize('seed', range(6))
def test_projected_knots_lie_in_the_documented_region_and_knots_inside_it_stay(seed):
    # shape_preserving_knot_derivatives with every knot marked projects every knot
    # (_projected_knots): monotone knots into 0 <= V <= 2 min(|left|, |right|),
    # max(-8 V, -3 |left|) <= A <= min(8 V, 3 |right|); the others to v = 0 and a curving
    # toward the non-equal neighbours by at most 3 times the smaller change (a = 0 inside a
    # plateau). A knot already inside keeps its values (to rounding); one outside ends on
    # the region's edge, not inside it (a projection). This region is what the docstring's
    # proof needs for segments that stay within their samples.
    from lipo_ros.core.spline import shape_preserving_knot_derivatives
    rng = np.random.default_rng(seed)
    dt = (1.0 / 10.0, 1.0 / 30.0, 1.0 / 50.0)[seed % 3]
    h, h2 = dt, dt * dt
    positions = _stepped_plan(rng)
    monotone, sign, left, right, smaller, toward, room = _shape_region(positions, dt)
    scale = np.maximum(smaller, 0.01)
    # Half the knots drawn inside the region, half anywhere (both signs, up to 4x outside).
    inside_draw = rng.random(positions.shape) < 0.5
    big_v = rng.uniform(-4.0, 4.0, positions.shape) * scale / h
    big_a = rng.uniform(-16.0, 16.0, positions.shape) * scale / h2
    v_in = rng.uniform(0.0, 2.0, positions.shape) * smaller
    low_in = np.maximum(-8.0 * v_in, -3.0 * np.abs(left))
    high_in = np.minimum(8.0 * v_in, 3.0 * np.abs(right))
    a_in = low_in + rng.random(positions.shape) * (high_in - low_in)
    curve_in = rng.random(positions.shape) * 3.0 * room
    velocities = np.where(inside_draw, np.where(monotone, sign * v_in / h, 0.0), big_v)
    accelerations = np.where(inside_draw, np.where(monotone, sign * a_in, toward * curve_in)
                             / h2, big_a)
    shaped = np.ones(positions.shape, dtype=bool)
    got_v, got_a, got_shaped = shape_preserving_knot_derivatives(
        positions, velocities, accelerations, dt, shaped.copy())
    assert got_shaped.all()
    tol = 1e-12
    V, A = sign * got_v * h, sign * got_a * h2
    low, high = np.maximum(-8.0 * V, -3.0 * np.abs(left)), np.minimum(8.0 * V, 3.0 * np.abs(right))
    m = monotone
    assert np.all(V[m] >= -tol) and np.all(V[m] <= 2.0 * smaller[m] + tol)
    assert np.all(A[m] >= low[m] - tol) and np.all(A[m] <= high[m] + tol)
    curve = toward * got_a * h2
    assert np.all(got_v[~m] == 0.0)
    assert np.all(curve[~m] >= -tol) and np.all(curve[~m] <= 3.0 * room[~m] + tol)
    assert np.all(got_a[~m & (toward == 0.0)] == 0.0)
    # Inside stays: compared in h v and h^2 a (rad), to rounding.
    V_in, A_in = sign * velocities * h, sign * accelerations * h2
    inside = np.where(m, (V_in >= 0.0) & (V_in <= 2.0 * smaller)
                      & (A_in >= np.maximum(-8.0 * V_in, -3.0 * np.abs(left)))
                      & (A_in <= np.minimum(8.0 * V_in, 3.0 * np.abs(right))),
                      (velocities == 0.0) & (toward * accelerations * h2 >= 0.0)
                      & (toward * accelerations * h2 <= 3.0 * room))
    assert inside.sum() > positions.size // 3
    np.testing.assert_allclose((got_v * h)[inside], (velocities * h)[inside], rtol=0, atol=tol)
    np.testing.assert_allclose((got_a * h2)[inside], (accelerations * h2)[inside], rtol=0,
                               atol=tol)
    # Outside: on the edge in the coordinate that was out (V first, then A within V's range).
    over = m & (V_in > 2.0 * smaller)
    under = m & (V_in < 0.0)
    np.testing.assert_allclose(V[over], 2.0 * smaller[over], rtol=0, atol=tol)
    np.testing.assert_allclose(V[under], 0.0, rtol=0, atol=tol)
    a_out = m & ~inside & (V_in >= 0.0) & (V_in <= 2.0 * smaller)
    on_edge = np.isclose(A, low, rtol=0, atol=tol) | np.isclose(A, high, rtol=0, atol=tol)
    assert np.all(on_edge[a_out])
    assert over.any() and under.any() and a_out.any()


@pytest.mark.parametrize('seed', range(6))
def test_segments_between_projected_knots_stay_within_their_samples(seed):
    # The docstring's proof: a segment whose two knots are both in the region stays within
    # the range of its end samples when they differ (and, between equal samples, within the
    # samples around it). Spline through the projected knots, checked at 400 points each.
    from lipo_ros.core.spline import quintic_hermite_coefficients, \
        shape_preserving_knot_derivatives
    rng = np.random.default_rng(100 + seed)
    dt = (1.0 / 10.0, 1.0 / 30.0, 1.0 / 50.0)[seed % 3]
    positions = _stepped_plan(rng)
    scale = 0.1
    velocities = rng.uniform(-4.0, 4.0, positions.shape) * scale / dt
    accelerations = rng.uniform(-16.0, 16.0, positions.shape) * scale / dt ** 2
    v, a, _ = shape_preserving_knot_derivatives(positions, velocities, accelerations, dt,
                                                np.ones(positions.shape, dtype=bool))
    coefficients = quintic_hermite_coefficients(np.full(positions.shape[0] - 1, dt),
                                                positions[:-1], v[:-1], a[:-1],
                                                positions[1:], v[1:], a[1:])
    s = np.linspace(0.0, 1.0, 400)
    values = np.einsum('sc,kcj->ksj', np.vander(s, 6, increasing=True), coefficients)
    p0, p1 = positions[:-1, None, :], positions[1:, None, :]
    padded = np.vstack((positions[:1], positions, positions[-1:]))
    around = np.stack([padded[k:k + positions.shape[0] - 1] for k in range(4)])
    differ = (p0 != p1)[:, 0, :]
    above = (values - np.maximum(p0, p1)).max(axis=1)
    below = (np.minimum(p0, p1) - values).max(axis=1)
    assert np.all(np.maximum(above, below)[differ] <= 1e-12)
    assert np.all((values.max(axis=1) - around.max(axis=0))[~differ] <= 1e-12)
    assert np.all((around.min(axis=0) - values.min(axis=1))[~differ] <= 1e-12)


def test_a_single_joint_step_stays_between_its_samples():
    # A plan of one joint (a gripper on its own controller) is shaped like any other: the
    # step neither overshoots nor undershoots (five-point alone: 0.0041 rad past 0.04).
    column = np.array([0.0] * 10 + [0.04] * 10)[:, None]
    spline = QuinticSpline.through_samples(0.0, DT, column)
    q = spline.evaluate_many(np.arange(0.0, spline.end_time_s, 1.0 / 400.0))[0]
    assert q.min() >= -1e-12 and q.max() <= 0.04 + 1e-12


def test_the_overshoot_check_measures_the_segment_that_is_built():
    # _segment_excess: how far the segment [i, i+1] passes the range of its end samples at
    # _SHAPE_CHECK_POINTS interior points, for the quintic that through_samples builds
    # (quintic_hermite_coefficients). Random knots, both signs of excess.
    from lipo_ros.core.spline import quintic_hermite_coefficients
    rng = np.random.default_rng(7)
    positions = rng.uniform(-0.1, 0.1, (30, 3))
    velocities = rng.uniform(-3.0, 3.0, (30, 3))
    accelerations = rng.uniform(-100.0, 100.0, (30, 3))
    rows, columns = np.nonzero(np.ones((29, 3), dtype=bool))
    excess = spline_module._segment_excess(positions, velocities, accelerations, DT, rows,
                                           columns)
    coefficients = quintic_hermite_coefficients(
        np.full(29, DT), positions[:-1], velocities[:-1], accelerations[:-1],
        positions[1:], velocities[1:], accelerations[1:])
    s = np.linspace(0.0, 1.0, spline_module._SHAPE_CHECK_POINTS + 2)[1:-1]
    values = np.einsum('sc,kcj->ksj', np.vander(s, 6, increasing=True), coefficients)
    p0, p1 = positions[:-1], positions[1:]
    expected = np.maximum(values.max(axis=1) - np.maximum(p0, p1),
                          np.minimum(p0, p1) - values.min(axis=1))
    np.testing.assert_allclose(excess, expected[rows, columns], rtol=0, atol=1e-12)
    assert (excess > 0).any() and (excess < 0).any()


@pytest.mark.parametrize('direction', [1.0, -1.0])
@pytest.mark.parametrize('dt', [1.0 / 10.0, 1.0 / 30.0, 1.0 / 50.0])
def test_a_step_inside_a_slow_ramp_stays_between_its_samples(direction, dt):
    # "Monotone (equal ones allowed)": samples that never repeat but jump inside a slow
    # ramp (a gripper command while the arm creeps) are rough and monotone; the spline stays
    # within each segment's samples, rising and falling.
    ramp = 0.001 * np.arange(20)
    column = direction * (ramp + np.where(np.arange(20) >= 10, 0.04, 0.0))
    positions = np.column_stack((column, 0.2 * np.sin(np.arange(20) * 0.2)))
    spline = QuinticSpline.through_samples(0.0, dt, positions)
    times = np.arange(0.0, spline.end_time_s, dt / 40.0)
    q = spline.evaluate_many(times)[0][:, 0]
    index = np.minimum((times / dt).astype(int), 18)
    low = np.minimum(column[index], column[index + 1])
    high = np.maximum(column[index], column[index + 1])
    assert np.all(q >= low - 1e-12) and np.all(q <= high + 1e-12)


def test_integer_samples_give_the_same_spline_as_their_floats():
    # _validated_positions returns a float array: a plan written in whole numbers (a test
    # fixture, a script's targets) must not be truncated in the knot derivatives.
    samples = [[0, 2], [1, 2], [1, 3], [3, 3], [4, 1], [4, 1]]
    as_int = QuinticSpline.through_samples(0.0, DT, samples)
    as_float = QuinticSpline.through_samples(0.0, DT, np.array(samples, dtype=float))
    times = np.linspace(-DT, 6 * DT, 50)
    for got, expected in zip(as_int.evaluate_many(times), as_float.evaluate_many(times)):
        np.testing.assert_array_equal(got, expected)
    from lipo_ros.core.spline import five_point_knot_derivatives, knot_derivatives
    for function in (five_point_knot_derivatives, knot_derivatives):
        for got, expected in zip(function(samples, DT),
                                 function(np.array(samples, dtype=float), DT)):
            np.testing.assert_array_equal(got, expected)


def test_a_knot_accelerating_into_a_limit_beyond_the_cap_gets_the_cap():
    # limit_knot_derivatives: "the acceleration toward each limit is capped at 20 r / h^2",
    # then |v| at the bound for that acceleration; for either limit.
    h, room = DT, 0.01
    lower, upper = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    positions = np.array([[1.0 - room, -1.0 + room]])
    velocities = np.array([[2.0 * room / h, -2.0 * room / h]])
    accelerations = np.array([[30.0 * room / h ** 2, -30.0 * room / h ** 2]])
    limited_v, limited_a = limit_knot_derivatives(positions, velocities, accelerations, h,
                                                  lower, upper)
    cap = 20.0 * room / h ** 2
    np.testing.assert_allclose(limited_a[0], [cap, -cap], rtol=1e-12)
    bound = (2.5 * room - h ** 2 * cap / 8.0) / h          # 2.5 r - 20 r / 8 = 0
    np.testing.assert_allclose(limited_v[0], [bound, -bound], rtol=0, atol=1e-12)


def test_knots_resting_on_a_limit_meet_the_condition_and_are_returned_as_given():
    # "A knot already meeting the condition keeps its values bit for bit (the inputs are
    # returned when all do)": at rest on a limit (v = 0, no acceleration toward it) the
    # condition h |v| <= 2.5 r holds with equality.
    positions = np.array([[1.0, -1.0], [1.0, -1.0], [1.0, -1.0]])
    velocities = np.zeros((3, 2))
    accelerations = np.array([[0.0, 0.0], [-3.0, 3.0], [0.0, 0.0]])   # away from the limits
    limited_v, limited_a = limit_knot_derivatives(positions, velocities, accelerations, DT,
                                                  np.array([-2.0, -1.0]), np.array([1.0, 2.0]))
    assert limited_v is velocities and limited_a is accelerations


@pytest.mark.parametrize('samples', [[[0.0], [0.5]], [[0.0], [0.5], [0.5], [0.5]]])
def test_a_spline_with_one_moving_segment_rests_where_that_segment_ends(samples):
    # rest_time_s: the time from which the spline is constant. A single-segment move rests at
    # its end; a move into a held tail whose knots keep the motion in one segment rests after
    # it, not at the start.
    spline = QuinticSpline.through_samples(0.0, DT, samples)
    q, qd, _ = spline.evaluate_many(np.array([spline.rest_time_s - 1e-6]))
    assert spline.rest_time_s > 0.0
    assert np.abs(qd).max() > 0.0 or np.abs(q - spline.final_position).max() > 0.0
    hold = QuinticSpline.hold(0.5, [0.1])
    assert hold.rest_time_s == hold.start_time_s == 0.5


def test_many_times_past_the_end_of_a_plan_still_moving_hold_its_final_position():
    # From end_time_s on the spline holds its final position at rest, also on evaluate_many's
    # vectorised path (more than _FEW_TIMES times), and also when the plan's last knot is
    # still moving: the same as evaluate at each time.
    positions = np.column_stack((0.1 * np.arange(8), np.sin(np.arange(8) * 0.4)))
    spline = QuinticSpline.through_samples(0.0, DT, positions)
    assert np.abs(spline.evaluate(spline.end_time_s - 1e-6)[1]).max() > 0.1
    times = np.concatenate((np.linspace(0.0, spline.end_time_s, 50),
                            spline.end_time_s + np.linspace(0.0, 0.5, 50)))
    assert times.size > spline_module._FEW_TIMES
    q, qd, qdd = spline.evaluate_many(times)
    after = times >= spline.end_time_s
    np.testing.assert_array_equal(q[after], np.tile(positions[-1], (after.sum(), 1)))
    np.testing.assert_array_equal(qd[after], 0.0)
    np.testing.assert_array_equal(qdd[after], 0.0)
    for index in np.flatnonzero(after)[:3]:
        for many, one in zip((q, qd, qdd), spline.evaluate(times[index])):
            np.testing.assert_array_equal(many[index], one)
