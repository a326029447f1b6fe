"""
Spline behaviours the mutation run of core/spline.py found untested (docs/testing.md).

The leading segment of ``QuinticSpline.from_state``: its end knot is limited by the per-knot
condition of ``limit_knot_derivatives`` for a duration of one step, but the leading segment can
last up to two (the follower connects a plan that disagrees with the running trajectory over
at least a full step, ``min_first_gap_s = dt``). The per-knot bound ``h |v| <= 2.5 r`` only
tightens with h, so a knot at the bound for dt can carry the segment past the limit over a
longer lead: from rest on the upper limit into a plan stepping away from it, 1.7e-4 rad past
the limit without the re-limiting of the first knot (``_limited_first_knot``), 0 with it.
"""

from lipo_ros.core.spline import QuinticSpline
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
