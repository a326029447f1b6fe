"""Tests of the shape-preserving fractional resampling (lipo_ros.core.resample)."""

from hypothesis import given, HealthCheck, settings, strategies as st
from lipo_ros.core.resample import cubic_by_fraction, KAPPA, resample_by_fraction
from lipo_ros.core.timeline import resample_by_fraction as timeline_resample
import numpy as np
from numpy.testing import assert_allclose
import pytest

RATE_HZ = 30.0
# Rounding slack of the comparisons below (values are O(1)).
ROUNDING = 1e-12


def neighbourhood(samples):
    """Return (p_i-1, p_i, p_i+1, p_i+2) per interval, ends padded as the resampler does."""
    padded = np.vstack([2 * samples[:1] - samples[1:2], samples,
                        2 * samples[-1:] - samples[-2:-1]])
    count = samples.shape[0] - 1
    return tuple(padded[k:k + count] for k in range(4))


def assert_no_new_extrema(samples, fraction, resampled):
    """
    Assert the property the resampler promises, stated independently of how it is computed.

    Where p_i-1 .. p_i+2 are monotone, the value at i + f lies in [p_i, p_i+1]. Everywhere it
    lies in that range widened by at most KAPPA / 8 times the smaller of the two curvatures
    D_i, D_i+1 (what a smooth peak may pass its samples by), and by nothing where they differ
    in sign (a step, a pulse, noise). The ends are padded by linear extrapolation.
    """
    previous, left, right, following = neighbourhood(samples)
    low, high = np.minimum(left, right), np.maximum(left, right)
    steps = (left - previous, right - left, following - right)
    monotone = (np.all([s >= 0 for s in steps], axis=0)
                | np.all([s <= 0 for s in steps], axis=0))
    slack = ROUNDING * (1.0 + np.abs(samples).max())
    in_range = (resampled >= low - slack) & (resampled <= high + slack)
    assert np.all(in_range[monotone]), 'a value leaves [p_i, p_i+1] on monotone data'
    # D at the first and last sample: the nearest real one (the padding has none of its own).
    curvatures = samples[:-2] - 2 * samples[1:-1] + samples[2:]
    if curvatures.shape[0] == 0:
        curvatures = np.zeros_like(samples[:1])
    curvatures = np.vstack([curvatures[:1], curvatures, curvatures[-1:]])
    curvature_left, curvature_right = curvatures[:-1], curvatures[1:]
    agree = curvature_left * curvature_right > 0
    allowance = np.where(agree, KAPPA / 8 * np.minimum(np.abs(curvature_left),
                                                       np.abs(curvature_right)), 0.0)
    assert np.all(resampled >= low - allowance - slack)
    assert np.all(resampled <= high + allowance + slack)


def gripper_step(num_steps=20, at=9, high=0.04):
    """Return a (num_steps, 1) column stepping from 0 to `high` at sample `at`."""
    column = np.zeros((num_steps, 1))
    column[at:] = high
    return column


@st.composite
def columns(draw):
    """Return a (N, J) array of pieces users send: holds, steps, ramps, noise, sinusoids."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    num_steps = draw(st.integers(2, 60))
    num_joints = draw(st.integers(1, 4))
    out = np.empty((num_steps, num_joints))
    for joint in range(num_joints):
        kind = draw(st.sampled_from(['steps', 'hold', 'noise', 'sine+noise', 'ramp+step']))
        t = np.arange(num_steps) / RATE_HZ
        if kind == 'steps':
            levels = rng.choice([0.0, 0.04, -0.3, 1.0], size=rng.integers(1, 5))
            edges = np.sort(rng.integers(0, num_steps, size=levels.size))
            column = np.zeros(num_steps)
            for edge, level in zip(edges, levels):
                column[edge:] = level
        elif kind == 'hold':
            column = np.full(num_steps, rng.uniform(-2, 2))
        elif kind == 'noise':
            column = rng.normal(0.0, rng.uniform(1e-4, 5e-3), num_steps)
        elif kind == 'sine+noise':
            column = (rng.uniform(0.05, 0.5) * np.sin(2 * np.pi * rng.uniform(0.1, 4) * t
                                                      + rng.uniform(0, 2 * np.pi))
                      + rng.normal(0.0, rng.uniform(0, 5e-3), num_steps))
        else:
            column = rng.uniform(-0.5, 0.5) * t
            column[rng.integers(0, num_steps):] += rng.uniform(-0.2, 0.2)
        out[:, joint] = column
    return out


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(samples=columns(), fraction=st.floats(0.001, 0.999))
def test_no_new_extrema_on_anything_users_send(samples, fraction):
    resampled = resample_by_fraction(samples, fraction)
    assert resampled.shape == (samples.shape[0] - 1, samples.shape[1])
    assert_no_new_extrema(samples, fraction, resampled)


@pytest.mark.parametrize('fraction', [0.1, 0.37, 0.5, 0.58, 0.9])
def test_a_gripper_step_stays_within_what_was_sent(fraction):
    # The cubic rings to about -0.0026 .. 0.0426 on this step (the defect).
    samples = gripper_step()
    resampled = resample_by_fraction(samples, fraction)
    assert resampled.min() == 0.0 and resampled.max() == 0.04
    assert np.all(np.diff(resampled[:, 0]) >= 0.0)
    assert_no_new_extrema(samples, fraction, resampled)


def test_a_gripper_pulse_and_a_two_sample_plateau_do_not_overshoot():
    # A plateau of two samples looks like a peak to four samples; the six-sample curvature
    # check sees curvatures of both signs and allows no overshoot.
    for column in ([0, 0, 0, 0.04, 0, 0, 0], [0, 0, 0, 0.04, 0.04, 0, 0, 0]):
        samples = np.array(column, dtype=float)[:, None]
        for fraction in (0.25, 0.5, 0.75):
            resampled = resample_by_fraction(samples, fraction)
            assert resampled.min() >= 0.0 and resampled.max() <= 0.04


def test_the_timeline_resamples_with_the_limited_version():
    samples = gripper_step()
    assert_allclose(timeline_resample(samples, 0.58), resample_by_fraction(samples, 0.58),
                    rtol=0, atol=0)


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_equals_the_cubic_on_smooth_motion_and_keeps_its_accuracy(seed):
    # 30 Hz actions, motion of 0.1 to 2 Hz: inside (intervals 1 .. N-3) the limiter never
    # engages. The first and last intervals lean on padding; a peak hidden between the first
    # two samples is cut to them there (measured: at most 1.7 % of the amplitude at 2 Hz,
    # the padded cubic 1.1 %).
    rng = np.random.default_rng(seed)
    times = np.arange(50) / RATE_HZ
    for _ in range(200):
        frequency_hz = rng.uniform(0.1, 2.0)
        amplitude = rng.uniform(0.05, 1.0)
        phase = rng.uniform(0, 2 * np.pi)
        fraction = rng.uniform(0.01, 0.99)
        samples = amplitude * np.sin(2 * np.pi * frequency_hz * times + phase)[:, None]
        truth = amplitude * np.sin(2 * np.pi * frequency_hz * (times[:-1] + fraction / RATE_HZ)
                                   + phase)[:, None]
        resampled = resample_by_fraction(samples, fraction)
        cubic = cubic_by_fraction(samples, fraction)
        assert_allclose(resampled[1:-1], cubic[1:-1], rtol=0, atol=1e-14)
        # The cubic's own error at 2 Hz: (w dt)**4 * 0.0234 = 7.2e-4 of the amplitude.
        assert np.max(np.abs(resampled[1:-1] - truth[1:-1])) <= 7.5e-4 * amplitude
        assert np.max(np.abs(resampled - truth)) <= 0.018 * amplitude


def test_noise_moves_values_by_less_than_its_own_size():
    rng = np.random.default_rng(7)
    times = np.arange(50) / RATE_HZ
    noise_rad = 5e-3
    for _ in range(200):
        samples = (0.3 * np.sin(2 * np.pi * rng.uniform(0.1, 2.0) * times)
                   + rng.normal(0.0, noise_rad, 50))[:, None]
        fraction = rng.uniform(0.01, 0.99)
        change = resample_by_fraction(samples, fraction) - cubic_by_fraction(samples, fraction)
        assert np.max(np.abs(change[1:-1])) <= noise_rad


def test_cubic_reference_is_exact_for_cubics_inside():
    steps = np.arange(20.0)[:, None]
    cubic = 0.01 * steps ** 3 - 0.2 * steps ** 2 + steps
    times = np.arange(19.0)[:, None] + 0.37
    expected = 0.01 * times ** 3 - 0.2 * times ** 2 + times
    assert_allclose(cubic_by_fraction(cubic, 0.37)[1:-1], expected[1:-1], rtol=0, atol=1e-12)
    assert_allclose(resample_by_fraction(cubic, 0.37)[1:-1], expected[1:-1], rtol=0,
                    atol=1e-12)


def test_two_samples_and_the_fraction_ends():
    samples = np.array([[0.0, 1.0], [0.04, -1.0]])
    assert_allclose(resample_by_fraction(samples, 0.25), [[0.01, 0.5]], rtol=0, atol=1e-15)
    assert_allclose(resample_by_fraction(gripper_step(), 0.0), gripper_step()[:-1], atol=0)
    assert_allclose(resample_by_fraction(gripper_step(), 1.0), gripper_step()[1:], atol=0)


@pytest.mark.parametrize('samples, fraction', [(np.zeros((1, 2)), 0.5), (np.zeros(5), 0.5),
                                               (np.zeros((4, 2)), 1.5),
                                               (np.zeros((4, 2)), -0.1)])
def test_bad_arguments_raise(samples, fraction):
    with pytest.raises(ValueError):
        resample_by_fraction(samples, fraction)


@pytest.mark.parametrize('samples, fraction, message', [
    (np.zeros(5), 0.5, 'samples must have shape (N, J) with N >= 2, got (5,)'),
    (np.zeros((1, 2)), 0.5, 'samples must have shape (N, J) with N >= 2, got (1, 2)'),
    (np.zeros((4, 2)), 1.5, 'fraction must be in [0, 1], got 1.5'),
])
def test_bad_arguments_say_what_is_wrong(samples, fraction, message):
    with pytest.raises(ValueError) as raised:
        resample_by_fraction(samples, fraction)
    assert str(raised.value) == message


def test_integer_samples_resample_like_floats():
    # A gripper command sent as integers (0 closed, 1 open) next to a joint at rest.
    samples = [[0, 2], [0, 2], [1, 2], [1, 2], [1, 3], [0, 3]]
    for fraction in (0.25, 0.5, 0.8):
        assert_allclose(resample_by_fraction(samples, fraction),
                        resample_by_fraction(np.asarray(samples, dtype=float), fraction),
                        rtol=0, atol=0)


def test_three_samples_turning_smoothly_keep_the_cubic():
    # The shortest chunk with a turning point: its one real curvature D_1 gives the allowance,
    # so the cubic's rounding over the top (above both samples) is kept, not cut flat.
    samples = np.array([[0.0], [1.0], [0.95]])
    resampled = resample_by_fraction(samples, 0.5)
    assert resampled[1, 0] > 1.0
    assert_allclose(resampled, cubic_by_fraction(samples, 0.5), rtol=0, atol=1e-15)
