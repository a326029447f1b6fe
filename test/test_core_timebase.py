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
    with pytest.raises(ValueError, match=field):
        SteadyTimeBase(**arguments)
