"""
Resampling a chunk by a fraction of a step, without new extrema on steps.

A chunk observed between two grid times is resampled at ``i + f`` (0 < f < 1). Four-point
cubic Lagrange interpolation (``cubic_by_fraction``) is accurate on smooth motion but rings on
steps: a gripper step 0 -> 0.04 becomes -0.0026 ... 0.0426, and pass-through joints get
values they were never sent. ``resample_by_fraction`` keeps the cubic and limits it:

- Written in second differences ``D_k = p[k-1] - 2 p[k] + p[k+1]``, the cubic is the linear
  interpolant minus ``f (1 - f) / 2`` times a weighted mean of ``D_i`` and ``D_i+1``; any
  overshoot is that curvature term.
- Where the data is monotone across the stencil (``p[i-1..i+2]`` never turns), the value is
  clipped to ``[p_i, p_i+1]``. The resampled sequence of monotone data is then monotone, and
  steps, holds and ramps stay inside the values that were sent.
- Where the stencil turns (an extremum), a smooth peak really lies beyond its samples, so the
  value may pass ``[p_i, p_i+1]`` by at most ``KAPPA f (1 - f) / 2 m``, where ``m`` is the
  smallest ``|D_k|`` over ``k = i-1 .. i+2`` if all four agree in sign, else 0 (a minmod).
  A step, a pulse, a plateau or noise has curvatures of both signs within six samples and gets
  no overshoot; a sinusoid at 30 Hz has one sign around its peaks up to 3 Hz (measured: equal
  to the cubic up to 3 Hz; at 3.5 Hz peaks are cut by up to 0.14 % of the amplitude, at 4 Hz
  by 2.4 %).
- The ends are padded by linear extrapolation (as the cubic always was); padded curvatures
  are 0, so the first and last intervals never overshoot.

Clipping is a continuous function of the samples, so the result does not jump when the data
moves slightly across a limiter's threshold.

Measured (accuracy in ``test/test_resample.py``; cost side by side in one run, 2000 calls x 7
repetitions, median, on the 2-core development machine under load):

- Sinusoids of 0.1 to 2 Hz at 30 Hz, random amplitude, phase and fraction: on intervals
  1 .. N-3 the result equals the cubic to 1e-14 (the limiter never engages on smooth motion),
  so the error against the true signal is the cubic's, at most 7.2e-4 of the amplitude at
  2 Hz. In the first and last interval the stencil is padded, and a peak hidden between the
  last two samples is cut to them: at most 1.7 % of the amplitude (the padded cubic: 1.1 %).
  The first interval lies in the frozen window, so only the last one reaches a plan.
- With 1 or 5 mrad of noise on those sinusoids the limiter engages on some samples and moves
  them by less than the noise's standard deviation (max 0.87 and 0.97 of it).
- Cost, old cubic / this function: 50x7 chunk 37 / 141 us, 16x7 32 / 162 us, 50x14
  40 / 174 us, i.e. 4-5x, about 0.15 ms once per off-grid chunk (the QP takes about 1 ms).
"""

import numpy as np

# Allowed overshoot at a turning point, in units of the smallest curvature's parabola. The cubic
# on 0.1-2 Hz sinusoids at 30 Hz needs up to 1.20 (measured: its curvature mean exceeds the
# minimum over the wider stencil); 2 leaves margin so that smooth peaks are never flattened.
KAPPA = 2.0


def _padded(samples: np.ndarray, count: int) -> np.ndarray:
    """Return samples with `count` linearly extrapolated samples added at each end."""
    first_step = samples[1:2] - samples[:1]
    last_step = samples[-1:] - samples[-2:-1]
    ramp = np.arange(count, 0, -1)[:, None]
    before = samples[:1] - ramp * first_step
    after = samples[-1:] + ramp[::-1] * last_step
    return np.vstack([before, samples, after])


def _cubic_weights(fraction: float) -> tuple[float, float, float, float]:
    """Return the four-point Lagrange weights for p[i-1], p[i], p[i+1], p[i+2] at i + f."""
    f = fraction
    return (-f * (f - 1) * (f - 2) / 6, (f + 1) * (f - 1) * (f - 2) / 2,
            -(f + 1) * f * (f - 2) / 2, (f + 1) * f * (f - 1) / 6)


def _validated(samples, fraction) -> tuple[np.ndarray, float]:
    """Return samples as a float (N, J) array with N >= 2 and f as a float in [0, 1]."""
    array = np.asarray(samples, dtype=float)
    if array.ndim != 2 or array.shape[0] < 2:
        raise ValueError(f'samples must have shape (N, J) with N >= 2, got {array.shape}')
    f = float(fraction)
    # 0 and 1 are harmless (the samples themselves); the timeline passes values strictly inside.
    if not 0.0 <= f <= 1.0:
        raise ValueError(f'fraction must be in [0, 1], got {fraction}')
    return array, f


def cubic_by_fraction(samples: np.ndarray, fraction: float) -> np.ndarray:
    """
    Return samples at i + fraction for i = 0 .. N-2 by four-point cubic Lagrange (unlimited).

    Exact for cubics inside, the ends padded by linear extrapolation. Kept as the reference
    that ``resample_by_fraction`` limits (accuracy tests and the benchmark compare with it).
    """
    samples, f = _validated(samples, fraction)
    padded = _padded(samples, 1)
    count = samples.shape[0] - 1
    return sum(w * padded[k:k + count] for k, w in enumerate(_cubic_weights(f)))


def resample_by_fraction(samples: np.ndarray, fraction: float) -> np.ndarray:
    """
    Return samples at i + fraction (0 < fraction < 1) for i = 0 .. N-2, without new extrema.

    The four-point cubic, clipped to ``[p_i, p_i+1]`` where the data is monotone around the
    interval and to that range widened by a curvature allowance at smooth turning points (see
    the module docstring). Vectorised over samples and joints.
    """
    samples, f = _validated(samples, fraction)
    count = samples.shape[0] - 1
    # Padded by three so that every interval i has p[i-3 .. i+4]; index k of `padded` is
    # sample k - 3.
    padded = _padded(samples, 3)
    steps = np.diff(padded, axis=0)              # steps[k] = p[k-2] - p[k-3]
    curvatures = np.diff(steps, axis=0)          # curvatures[k] = D at sample k - 2
    # The padding's curvatures (zero: it continues the end steps) say nothing about the motion;
    # the turning-point allowance uses the nearest real curvature there instead (D_1, D_N-2).
    if samples.shape[0] >= 3:
        curvatures[:3] = curvatures[3]
        curvatures[-3:] = curvatures[-4]
    else:
        curvatures[:] = 0.0
    left = padded[3:3 + count]                   # p_i
    right = padded[4:4 + count]                  # p_i+1
    cubic = sum(w * padded[2 + k:2 + k + count] for k, w in enumerate(_cubic_weights(f)))

    before, inside, after = steps[2:2 + count], steps[3:3 + count], steps[4:4 + count]
    monotone = ((np.minimum(np.minimum(before, inside), after) >= 0.0)
                | (np.maximum(np.maximum(before, inside), after) <= 0.0))
    # minmod of D_k, k = i-1 .. i+2 (curvatures index k + 2): the smallest magnitude if all
    # four share a sign, else 0. At most one of the two terms below is non-zero.
    lowest = np.minimum(np.minimum(curvatures[1:1 + count], curvatures[2:2 + count]),
                        np.minimum(curvatures[3:3 + count], curvatures[4:4 + count]))
    highest = np.maximum(np.maximum(curvatures[1:1 + count], curvatures[2:2 + count]),
                         np.maximum(curvatures[3:3 + count], curvatures[4:4 + count]))
    smallest = np.maximum(lowest, 0.0) - np.minimum(highest, 0.0)
    allowance = np.where(monotone, 0.0, (KAPPA * 0.5 * f * (1.0 - f)) * smallest)
    low = np.minimum(left, right)
    low -= allowance
    high = np.maximum(left, right)
    high += allowance
    return np.clip(cubic, low, high)
