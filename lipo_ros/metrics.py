"""
Motion-quality metrics shared by replay, the demo and the benchmarks (numpy only, ROS-free).

Every function takes positions as an (N, J) array in rad sampled every ``dt`` seconds (or a
1-D array for one joint) and returns plain floats or (J,) arrays, so raw chunk stitching, the
smoothed plan and the 400 Hz stream are measured by the same definitions.
"""

from typing import Dict, Iterable, Optional, Sequence

import numpy as np


def _as_samples(positions) -> np.ndarray:
    """Return positions as a float (N, J) array (a 1-D input is one joint)."""
    array = np.asarray(positions, dtype=float)
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2:
        raise ValueError(f'positions must be (N, J) or (N,), got shape {array.shape}')
    return array


def _check_period(dt: float) -> float:
    dt = float(dt)
    if not np.isfinite(dt) or dt <= 0.0:
        raise ValueError(f'dt must be a finite number > 0, got {dt}')
    return dt


def velocity(positions, dt: float) -> np.ndarray:
    """Return first differences / dt, shape (N - 1, J), rad/s."""
    return np.diff(_as_samples(positions), n=1, axis=0) / _check_period(dt)


def acceleration(positions, dt: float) -> np.ndarray:
    """Return second differences / dt^2, shape (N - 2, J), rad/s^2."""
    return np.diff(_as_samples(positions), n=2, axis=0) / _check_period(dt) ** 2


def jerk(positions, dt: float) -> np.ndarray:
    """Return third differences / dt^3, shape (N - 3, J), rad/s^3 (empty when N < 4)."""
    return np.diff(_as_samples(positions), n=3, axis=0) / _check_period(dt) ** 3


def jerk_stats(positions, dt: float) -> Dict[str, object]:
    """
    Return RMS and peak |jerk| over all samples and joints, plus the per-joint values.

    Keys: ``rms`` and ``peak`` (floats, rad/s^3), ``rms_per_joint`` and ``peak_per_joint``
    ((J,) arrays). Fewer than four samples have no third difference: everything is NaN then.
    """
    values = jerk(positions, dt)
    if values.shape[0] == 0:
        nan_joints = np.full(values.shape[1], np.nan)
        return {'rms': float('nan'), 'peak': float('nan'), 'rms_per_joint': nan_joints,
                'peak_per_joint': nan_joints.copy()}
    return {'rms': float(np.sqrt(np.mean(values ** 2))),
            'peak': float(np.max(np.abs(values))),
            'rms_per_joint': np.sqrt(np.mean(values ** 2, axis=0)),
            'peak_per_joint': np.max(np.abs(values), axis=0)}


def acceleration_seam_jumps(positions, dt: float, seam_indices: Iterable[int]) -> np.ndarray:
    """
    Return, per seam, the largest change of finite-difference acceleration across it.

    ``seam_indices`` are the first samples of each new chunk in a stitched sequence. The
    acceleration just before the seam uses samples s-2..s, the one after s-1..s+1; a seam
    too close to either end of the sequence gives NaN. Shape (number of seams,), rad/s^2.
    """
    samples = _as_samples(positions)
    accelerations = acceleration(samples, dt)  # row i is centred on sample i + 1
    jumps = []
    for seam in seam_indices:
        seam = int(seam)
        before, after = seam - 2, seam - 1
        if before < 0 or after >= accelerations.shape[0]:
            jumps.append(np.nan)
            continue
        jumps.append(float(np.max(np.abs(accelerations[after] - accelerations[before]))))
    return np.asarray(jumps, dtype=float)


def max_step_change(values) -> float:
    """Return the largest |values[k+1] - values[k]| over samples and joints (0 for N < 2)."""
    array = _as_samples(values)
    if array.shape[0] < 2:
        return 0.0
    return float(np.max(np.abs(np.diff(array, axis=0))))


def stalled_time_s(positions, dt: float, speed_threshold_rad_s: float,
                   reference: Optional[np.ndarray] = None) -> float:
    """
    Return how long the arm stood still while it should have moved, in seconds.

    An interval between two samples counts as stalled when every joint moves slower than
    ``speed_threshold_rad_s``. With ``reference`` (what the policy wanted, sampled at the same
    times) only intervals where the reference moves at least that fast count, so standing
    still where the policy also stands still is not a stall.
    """
    samples = _as_samples(positions)
    if samples.shape[0] < 2:
        return 0.0
    speed = np.max(np.abs(velocity(samples, dt)), axis=1)
    stalled = speed < speed_threshold_rad_s
    if reference is not None:
        reference_speed = np.max(np.abs(velocity(reference, dt)), axis=1)
        if reference_speed.shape != speed.shape:
            raise ValueError(f'reference has {reference_speed.size + 1} samples, positions '
                             f'{speed.size + 1}')
        stalled &= reference_speed >= speed_threshold_rad_s
    return float(np.count_nonzero(stalled) * _check_period(dt))


def max_abs_deviation(positions, reference) -> np.ndarray:
    """Return max |positions - reference| per joint, shape (J,)."""
    first, second = _as_samples(positions), _as_samples(reference)
    if first.shape != second.shape:
        raise ValueError(f'shapes differ: {first.shape} vs {second.shape}')
    if first.shape[0] == 0:
        return np.zeros(first.shape[1])
    return np.max(np.abs(first - second), axis=0)


def percentiles(values, quantiles: Sequence[float] = (50.0, 99.0)) -> np.ndarray:
    """Return the given percentiles of values (NaN for an empty input)."""
    array = np.asarray(values, dtype=float).ravel()
    if array.size == 0:
        return np.full(len(quantiles), np.nan)
    return np.percentile(array, quantiles)


__all__ = ['acceleration', 'acceleration_seam_jumps', 'jerk', 'jerk_stats', 'max_abs_deviation',
           'max_step_change', 'percentiles', 'stalled_time_s', 'velocity']
