"""SteadyTimeBase (core/timebase.py): the interpolator's spline time under wall time."""

import math

from lipo_ros.core.timebase import MAX_SLEW, SteadyTimeBase
import numpy as np
import pytest

TICK = 0.0025


def test_the_node_tests_bound_is_the_time_bases():
    from test_interpolator_timebase import MAX_SLEW as NODE_TEST_SLEW
    assert NODE_TEST_SLEW == MAX_SLEW


def test_time_base_never_steps_and_never_runs_backwards():
    base = SteadyTimeBase(0.5, 0.05)
    times = []
    rng = np.random.default_rng(3)
    ros_minus_steady = 100.0
    for k in range(4000):
        steady = 10.0 + k * TICK
        if k == 1000:
            ros_minus_steady += 0.2           # a step below the threshold
        if k == 2000:
            ros_minus_steady -= 0.04
        skew = rng.uniform(-0.002, 0.002)     # the two clocks read one after the other
        t, stepped = base.update(steady, steady + ros_minus_steady + skew)
        assert not stepped
        times.append(t)
    rates = np.diff(times) / TICK
    assert rates.min() >= 1.0 - MAX_SLEW - 1e-9 and rates.max() <= 1.0 + MAX_SLEW + 1e-9
    assert base.steps == 0
    # A step is measured from where the offset is (a 0.2 s step takes 20 s to slew out).
    steady = 10.0 + 4000 * TICK
    t, stepped = base.update(steady, steady + base.offset_s - 0.06)
    assert stepped and base.steps == 1
    assert t == pytest.approx(times[-1] - 0.06 + TICK, abs=1e-9)


@pytest.mark.parametrize('field, kwargs', [
    ('forward_step_s', {'forward_step_s': 0.0}),
    ('backward_step_s', {'backward_step_s': math.nan}),
    ('time_constant_s', {'time_constant_s': -1.0}),
    ('max_slew', {'max_slew': 0.5}),
])
def test_time_base_rejects_bad_settings_naming_the_field(field, kwargs):
    arguments = {'forward_step_s': 0.5, 'backward_step_s': 0.05}
    arguments.update(kwargs)
    with pytest.raises(ValueError, match=f'^{field} must be'):
        SteadyTimeBase(**arguments)


def test_time_base_accepts_no_slew_and_then_only_steps():
    base = SteadyTimeBase(0.5, 0.05, max_slew=0.0)   # [0, 0.5): 0 is allowed
    base.update(0.0, 100.0)
    t, stepped = base.update(1.0, 101.04)            # 0.04 s off, below the step threshold
    assert (t, stepped) == (101.0, False)


@pytest.mark.parametrize('steady, ros', [(math.nan, 1.0), (1.0, math.inf), (-math.inf, 1.0)])
def test_time_base_rejects_a_non_finite_time_of_either_clock(steady, ros):
    base = SteadyTimeBase(0.5, 0.05)
    with pytest.raises(ValueError, match='^times must be finite'):
        base.update(steady, ros)


def test_time_base_step_thresholds_are_exclusive():
    # Exactly representable differences: a difference equal to a threshold is not a step.
    base = SteadyTimeBase(0.5, 0.25)
    base.update(0.0, 0.0)
    assert base.update(1.0, 1.5)[1] is False
    base = SteadyTimeBase(0.5, 0.25)
    base.update(0.0, 0.0)
    assert base.update(1.0, 0.75)[1] is False


def test_time_base_counts_every_step():
    base = SteadyTimeBase(0.5, 0.05)
    base.update(0.0, 0.0)
    base.update(1.0, 2.0)
    base.update(2.0, 0.0)
    assert base.steps == 2
    assert base.offset_s == -2.0                     # set to the difference at the step


def test_time_base_follows_the_difference_proportionally_within_the_rate_bound():
    # From its definition: each update moves the offset by error * min(elapsed / tau, 1),
    # clipped to +-max_slew * elapsed, and the moves add up. Tolerance: float rounding.
    tau, slew = 2.0, 0.01
    base = SteadyTimeBase(0.5, 0.05, max_slew=slew, time_constant_s=tau)
    base.update(0.0, 100.0)
    expected, previous = 100.0, 0.0
    # (steady time, ROS - steady): proportional moves, one longer than tau (the factor is
    # 1), and the last one clipped by the rate bound.
    steps = [(0.1, 100.004), (0.2, 100.004), (0.5, 99.99), (3.5, 99.99), (6.5, 100.0),
             (7.0, 99.95)]
    for steady, difference in steps:
        elapsed, previous = steady - previous, steady
        error = difference - expected
        expected += float(np.clip(error * min(elapsed / tau, 1.0), -slew * elapsed,
                                  slew * elapsed))
        t, stepped = base.update(steady, steady + difference)
        assert not stepped
        np.testing.assert_allclose(t, steady + expected, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(base.offset_s, expected, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(base.time_at(steady + 0.25), steady + 0.25 + expected,
                                   rtol=0.0, atol=1e-12)


def test_time_base_has_no_time_before_its_first_update():
    base = SteadyTimeBase(0.5, 0.05)
    assert base.time_at(1.0) is None and base.offset_s is None
    base.update(1.0, 11.0)
    assert base.time_at(3.0) == 13.0
