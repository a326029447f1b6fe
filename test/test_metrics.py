"""Motion metrics against cases with a known answer (polynomials, steps, holds)."""

from lipo_ros import metrics
import numpy as np
import pytest

DT = 0.01
# Finite differences of polynomials in float64: a few hundred ulps of the values divided by dt^3.
POLY_RTOL = 1e-6


def times(count):
    return DT * np.arange(count)


def test_third_differences_of_a_cubic_are_its_constant_jerk():
    t = times(50)
    positions = np.column_stack([2.0 * t ** 3 - t, -0.5 * t ** 3 + 4 * t ** 2])
    jerk = metrics.jerk(positions, DT)
    assert jerk.shape == (47, 2)
    np.testing.assert_allclose(jerk[:, 0], 12.0, rtol=POLY_RTOL)
    np.testing.assert_allclose(jerk[:, 1], -3.0, rtol=POLY_RTOL)
    stats = metrics.jerk_stats(positions, DT)
    np.testing.assert_allclose(stats['rms_per_joint'], [12.0, 3.0], rtol=POLY_RTOL)
    np.testing.assert_allclose(stats['peak_per_joint'], [12.0, 3.0], rtol=POLY_RTOL)
    np.testing.assert_allclose(stats['peak'], 12.0, rtol=POLY_RTOL)
    np.testing.assert_allclose(stats['rms'], np.sqrt((12.0 ** 2 + 3.0 ** 2) / 2), rtol=POLY_RTOL)


def test_quadratic_has_no_jerk_and_constant_acceleration():
    t = times(30)
    positions = 3.0 * t ** 2 + 1.0
    np.testing.assert_allclose(metrics.jerk(positions, DT), 0.0, atol=1e-6)
    np.testing.assert_allclose(metrics.acceleration(positions, DT), 6.0, rtol=POLY_RTOL)
    np.testing.assert_allclose(metrics.velocity(positions, DT)[:, 0],
                               3.0 * (t[1:] + t[:-1]), rtol=POLY_RTOL)


def test_jerk_stats_need_four_samples():
    stats = metrics.jerk_stats(np.zeros((3, 2)), DT)
    assert np.isnan(stats['rms']) and np.isnan(stats['peak'])
    assert stats['rms_per_joint'].shape == (2,)


def test_a_position_step_at_a_seam_shows_as_twice_the_step_over_dt_squared():
    step_rad = 0.01
    positions = np.zeros((20, 2))
    positions[10:, 1] = step_rad
    jumps = metrics.acceleration_seam_jumps(positions, DT, [10, 1, 19])
    np.testing.assert_allclose(jumps[0], 2 * step_rad / DT ** 2, rtol=1e-12)
    # Seams without a full stencil on both sides have no defined jump.
    assert np.isnan(jumps[1]) and np.isnan(jumps[2])


def test_smooth_motion_has_no_seam_jump_beyond_its_jerk():
    t = times(40)
    positions = np.sin(t)[:, None]
    jumps = metrics.acceleration_seam_jumps(positions, DT, [10, 20])
    # The acceleration of sin changes by at most |jerk| * dt = dt between neighbours.
    assert np.all(jumps <= DT * 1.01)


def test_stalled_time_counts_standstill_only_where_the_reference_moves():
    hold = np.zeros(101)                       # 1 s still
    move = np.linspace(0.0, 1.0, 101)[1:]      # then 1 rad/s for 1 s
    positions = np.concatenate([hold, move])[:, None]
    np.testing.assert_allclose(metrics.stalled_time_s(positions, DT, 0.1), 1.0, rtol=1e-12)
    moving_reference = np.linspace(0.0, 2.0, positions.shape[0])[:, None]
    np.testing.assert_allclose(
        metrics.stalled_time_s(positions, DT, 0.1, reference=moving_reference), 1.0, rtol=1e-12)
    np.testing.assert_allclose(
        metrics.stalled_time_s(positions, DT, 0.1, reference=positions), 0.0, atol=0.0)
    assert metrics.stalled_time_s(positions[:1], DT, 0.1) == 0.0
    with pytest.raises(ValueError, match='reference'):
        metrics.stalled_time_s(positions, DT, 0.1, reference=positions[:-1])


def test_a_single_moving_joint_keeps_the_arm_from_stalling():
    positions = np.zeros((50, 3))
    positions[:, 2] = np.linspace(0.0, 1.0, 50)
    assert metrics.stalled_time_s(positions, DT, 0.5) == 0.0


def test_max_abs_deviation_is_per_joint():
    rng = np.random.default_rng(3)
    reference = rng.normal(size=(30, 3))
    offset = np.zeros((30, 3))
    offset[7, 0], offset[12, 2] = -0.25, 0.5
    np.testing.assert_allclose(metrics.max_abs_deviation(reference + offset, reference),
                               [0.25, 0.0, 0.5], atol=1e-15)
    with pytest.raises(ValueError, match='shapes differ'):
        metrics.max_abs_deviation(reference, reference[:-1])


def test_max_step_change_and_percentiles():
    values = np.array([[0.0], [1.0], [-2.0], [-2.5]])
    assert metrics.max_step_change(values) == 3.0
    assert metrics.max_step_change(values[:1]) == 0.0
    np.testing.assert_allclose(metrics.percentiles(np.arange(101.0), (50, 99)), [50.0, 99.0])
    assert np.all(np.isnan(metrics.percentiles([], (50, 99))))


@pytest.mark.parametrize('dt', [0.0, -1.0, np.nan, np.inf])
def test_bad_period_is_rejected(dt):
    with pytest.raises(ValueError, match='dt'):
        metrics.jerk(np.zeros((5, 1)), dt)
