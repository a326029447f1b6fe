"""
The plan the arm follows: samples on a uniform grid, ending in a smooth stop and a hold.

Rate-bounded stops and ramps. The stop tail is a minimum-jerk continuation of the last three
samples to rest; its length is the configured ``stop_tail_steps`` or, when that would
decelerate harder than the acceleration limit (or than DEFAULT_STOP_ACCELERATION_RAD_S2 with
no limit configured), the shortest of a geometric series of longer tails (factor 1.5, up to
MAX_STOP_TAIL_STEPS) that stays within the velocity and acceleration limits. The check runs
on the samples' finite differences with RATE_MARGIN headroom: the quintic spline the
interpolator lays through them (five-point knot derivatives) overshoots the differences of a
tail or a ramp by at most a few per cent (test_core_timeline checks the spline at 400 Hz).
A start-up or resume ramp is a minimum-jerk move whose duration meets both bounds: its peak
velocity is 1.875 D / T and its peak acceleration 10 / sqrt(3) D / T^2 (5.77 D / T^2).
"""

from dataclasses import dataclass
import functools
import math
from typing import Optional, Tuple

import numpy as np

from .qp import HISTORY_STEPS


def third_difference_matrix(num_samples: int) -> np.ndarray:
    """Return the dense (n - 3) x n operator taking positions to their third differences."""
    matrix = np.zeros((max(num_samples - 3, 0), num_samples))
    for row in range(num_samples - 3):
        matrix[row, row:row + 4] = (-1.0, 3.0, -3.0, 1.0)
    return matrix


# With no acceleration limit configured, a stop decelerates at most this hard (about a third
# of what a typical 7-dof arm allows): 15 steps suffice up to about 1.7 rad/s at 30 Hz.
DEFAULT_STOP_ACCELERATION_RAD_S2 = 5.0
# The longest stop tail (10 s at 30 Hz): a plan's length stays bounded whatever its speed.
MAX_STOP_TAIL_STEPS = 300
STOP_TAIL_GROWTH = 1.5
# Sampled rates are sized to this fraction of a limit: the 400 Hz spline's headroom.
RATE_MARGIN = 0.9
# Peak velocity and acceleration of a minimum-jerk move of distance D in time T, over D / T
# and D / T^2 (10 s^3 - 15 s^4 + 6 s^5: 30/16 and 10 / sqrt(3)).
MIN_JERK_PEAK_VELOCITY = 1.875
MIN_JERK_PEAK_ACCELERATION = 10.0 / math.sqrt(3.0)


@functools.lru_cache(maxsize=64)
def _stop_tail_operator(tail_steps: int) -> np.ndarray:
    """
    Map the last three samples to a minimum-jerk tail that ends at rest.

    The tail x_1..x_K continues [a, b, c] and is followed by two more copies of x_K, so
    velocity and acceleration reach zero; the map is linear, and translation invariant.
    """
    count = HISTORY_STEPS + tail_steps + 2
    selection = np.zeros((count, HISTORY_STEPS + tail_steps))
    selection[:HISTORY_STEPS + tail_steps, :] = np.eye(HISTORY_STEPS + tail_steps)
    selection[-2:, -1] = 1.0
    jerk = third_difference_matrix(count) @ selection
    known, unknown = jerk[:, :HISTORY_STEPS], jerk[:, HISTORY_STEPS:]
    operator = -np.linalg.lstsq(unknown, known, rcond=None)[0]
    operator.setflags(write=False)
    return operator


@dataclass(frozen=True)
class RateLimits:
    """Per-joint velocity and acceleration bounds of stops and ramps (None: not bounded)."""

    dt_s: float
    velocity_rad_s: Optional[np.ndarray] = None
    acceleration_rad_s2: Optional[np.ndarray] = None

    def excess(self, samples: np.ndarray, first_row: int) -> Tuple[float, float]:
        """
        Return (velocity, acceleration) of ``samples`` over RATE_MARGIN times their limits.

        Only differences that involve a row at or after ``first_row`` count (what came
        before is given). Values <= 1 are within the limits; an absent limit gives 0.
        """
        ratios = []
        for order, limit in ((1, self.velocity_rad_s), (2, self.acceleration_rad_s2)):
            if limit is None:
                ratios.append(0.0)
                continue
            rates = np.diff(samples[max(first_row - order, 0):], n=order, axis=0) / (
                self.dt_s ** order)
            ratios.append(float(np.max(np.abs(rates) / (RATE_MARGIN * limit), initial=0.0)))
        return ratios[0], ratios[1]


def stop_limits_for(config) -> RateLimits:
    """
    Return the bounds of a stop tail under ``config`` (a LipoConfig): its rate limits.

    With no acceleration limit the tail decelerates at most at
    DEFAULT_STOP_ACCELERATION_RAD_S2 (pass-through joints, e.g. a gripper, then unbounded:
    their own steps must not stretch the arm's stop to seconds); with no velocity limit its
    speed is not checked (a stop only slows down what the plan did). The same rule as
    Timeline.stop_limits, for stops made outside a timeline (the interpolator run alone).
    """
    velocity = (None if config.velocity_limit_rad_s is None
                else config.array('velocity_limit_rad_s'))
    if config.acceleration_limit_rad_s2 is None:
        acceleration = np.where(config.smoothed_joint_mask, DEFAULT_STOP_ACCELERATION_RAD_S2,
                                np.inf)
    else:
        acceleration = config.array('acceleration_limit_rad_s2')
    return RateLimits(config.action_period_s, velocity, acceleration)


def stop_tail(last_samples: np.ndarray, tail_steps: int, lower: Optional[np.ndarray] = None,
              upper: Optional[np.ndarray] = None,
              limits: Optional[RateLimits] = None) -> np.ndarray:
    """
    Return at least tail_steps + 2 samples that bring the motion in ``last_samples`` to rest.

    ``last_samples`` holds (at least) the final three samples, oldest first. The last three
    returned rows are equal (at rest). With ``limits`` the tail is lengthened until it stays
    within them (module docstring); a motion already faster than the velocity limit is
    brought to rest within the acceleration limit. Position limits, when given, clamp the
    tail: an overshoot toward a limit stops at the limit rather than past it.
    """
    history = np.asarray(last_samples, dtype=float)[-HISTORY_STEPS:]
    tail = _tail(history, tail_steps)
    if limits is not None:
        tail = _rate_bounded_tail(history, tail, tail_steps, limits)
    if lower is not None:
        tail = np.clip(tail, lower, upper)
    return tail


# A tail lengthened by STOP_TAIL_GROWTH whose acceleration excess falls by less than this
# factor has reached what the history itself holds.
STOP_TAIL_NO_GAIN = 0.95


def _tail(history: np.ndarray, tail_steps: int) -> np.ndarray:
    tail = _stop_tail_operator(tail_steps) @ history
    return np.vstack([tail, tail[-1:], tail[-1:]])


def _rate_bounded_tail(history: np.ndarray, tail: np.ndarray, tail_steps: int,
                       limits: RateLimits) -> np.ndarray:
    steps = tail_steps
    within_acceleration = None
    previous = None
    while True:
        velocity, acceleration = limits.excess(np.vstack([history, tail]), HISTORY_STEPS)
        if acceleration <= 1.0:
            if velocity <= 1.0:
                return tail
            if within_acceleration is None:
                within_acceleration = tail
        elif previous is not None and acceleration >= STOP_TAIL_NO_GAIN * previous:
            # A longer tail no longer lowers it: the excess is the executed samples' own (a
            # step in the history, e.g. a gripper closing), which no stop can undo. Growing
            # to MAX_STOP_TAIL_STEPS would only make every joint take seconds to stop.
            return within_acceleration if within_acceleration is not None else tail
        if steps >= MAX_STOP_TAIL_STEPS:
            return within_acceleration if within_acceleration is not None else tail
        previous = acceleration
        steps = min(int(math.ceil(steps * STOP_TAIL_GROWTH)), MAX_STOP_TAIL_STEPS)
        tail = _tail(history, steps)


def ramp_duration_s(distance_rad: np.ndarray, velocity_rad_s: np.ndarray,
                    acceleration_rad_s2: np.ndarray) -> float:
    """Return the shortest minimum-jerk duration moving every joint within both bounds."""
    distance = np.abs(np.asarray(distance_rad, dtype=float))
    by_velocity = MIN_JERK_PEAK_VELOCITY * distance / (RATE_MARGIN * velocity_rad_s)
    by_acceleration = np.sqrt(MIN_JERK_PEAK_ACCELERATION * distance
                              / (RATE_MARGIN * acceleration_rad_s2))
    return float(np.max(np.maximum(by_velocity, by_acceleration), initial=0.0))


def minimum_jerk_ramp(start: np.ndarray, target: np.ndarray, num_steps: int) -> np.ndarray:
    """Return num_steps samples from start to target (both included) on a minimum-jerk path."""
    s = np.linspace(0.0, 1.0, num_steps)[:, None]
    profile = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    return start + profile * (target - start)


@dataclass(frozen=True)
class Plan:
    """
    Samples at start_time_s + i * dt_s for i = -HISTORY_STEPS .. num_steps - 1.

    Row ``HISTORY_STEPS + i`` of ``samples`` is step i. Steps [0, motion_steps) come from
    chunks; the rest is the stop tail and at least two at-rest samples. Beyond its last sample
    a plan holds its final position.
    """

    start_time_s: float
    dt_s: float
    samples: np.ndarray
    motion_steps: int
    frozen_steps: int = 0
    source: str = 'hold'
    sequence: int = 0

    def __post_init__(self):
        if self.samples.ndim != 2 or self.samples.shape[0] < HISTORY_STEPS + 3:
            raise ValueError(f'plan samples must be (>= {HISTORY_STEPS + 3}, J), '
                             f'got {self.samples.shape}')
        if not np.all(np.isfinite(self.samples)):
            raise ValueError('plan samples must be finite')
        self.samples.setflags(write=False)

    @classmethod
    def hold(cls, t: float, dt: float, q, sequence: int = 0) -> 'Plan':
        """Return a plan that holds q from time t on."""
        q = np.asarray(q, dtype=float).reshape(1, -1)
        return cls(start_time_s=float(t), dt_s=dt,
                   samples=np.repeat(q, HISTORY_STEPS + 3, axis=0), motion_steps=0,
                   source='hold', sequence=sequence)

    @property
    def num_steps(self) -> int:
        """Return the number of steps from step 0 on, stop tail included."""
        return self.samples.shape[0] - HISTORY_STEPS

    @property
    def num_joints(self) -> int:
        """Return the number of joints."""
        return self.samples.shape[1]

    @property
    def steps(self) -> np.ndarray:
        """Return the samples from step 0 on (no history), read-only."""
        return self.samples[HISTORY_STEPS:]

    @property
    def motion_end_time_s(self) -> float:
        """Return the time of the last chunk-derived sample (the stop tail follows)."""
        return self.start_time_s + (self.motion_steps - 1) * self.dt_s

    @property
    def rest_time_s(self) -> float:
        """Return the time from which the plan holds its final position."""
        return self.start_time_s + (self.num_steps - 1) * self.dt_s

    @property
    def final_position(self) -> np.ndarray:
        """Return where the plan comes to rest."""
        return self.samples[-1]

    def step_at(self, t: float) -> float:
        """Return the fractional step index of time t."""
        return (t - self.start_time_s) / self.dt_s

    def positions_at_steps(self, first_step: int, count: int) -> np.ndarray:
        """Return steps first_step .. first_step + count - 1, held at both ends of the plan."""
        first_row = first_step + HISTORY_STEPS
        if first_row >= 0 and first_row + count <= self.samples.shape[0]:
            return self.samples[first_row:first_row + count].copy()   # the usual case
        rows = np.clip(np.arange(first_row, first_row + count), 0, self.samples.shape[0] - 1)
        return self.samples[rows]

    def stopped_at(self, step: int, tail_steps: int, lower=None, upper=None,
                   sequence: int = 0, limits: Optional[RateLimits] = None) -> 'Plan':
        """Return this plan cut after ``step`` and brought to rest by a (rate-bounded) tail."""
        step = int(np.clip(step, 0, self.num_steps - 1))
        kept = self.samples[:HISTORY_STEPS + step + 1]
        samples = np.vstack([kept, stop_tail(kept, tail_steps, lower, upper, limits)])
        return Plan(start_time_s=self.start_time_s, dt_s=self.dt_s, samples=samples,
                    motion_steps=min(step + 1, self.motion_steps),
                    frozen_steps=min(self.frozen_steps, step + 1), source='stop',
                    sequence=sequence)
