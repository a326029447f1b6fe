"""The plan the arm follows: samples on a uniform grid, ending in a smooth stop and a hold."""

from dataclasses import dataclass
import functools
from typing import Optional

import numpy as np

from .qp import HISTORY_STEPS


def third_difference_matrix(num_samples: int) -> np.ndarray:
    """Return the dense (n - 3) x n operator taking positions to their third differences."""
    matrix = np.zeros((max(num_samples - 3, 0), num_samples))
    for row in range(num_samples - 3):
        matrix[row, row:row + 4] = (-1.0, 3.0, -3.0, 1.0)
    return matrix


@functools.lru_cache(maxsize=16)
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


def stop_tail(last_samples: np.ndarray, tail_steps: int, lower: Optional[np.ndarray] = None,
              upper: Optional[np.ndarray] = None) -> np.ndarray:
    """
    Return tail_steps + 2 samples that bring the motion in ``last_samples`` to rest.

    ``last_samples`` holds (at least) the final three samples, oldest first. The last three
    returned rows are equal (at rest). Limits, when given, clamp the tail: an overshoot toward
    a limit stops at the limit rather than past it.
    """
    history = np.asarray(last_samples, dtype=float)[-HISTORY_STEPS:]
    tail = _stop_tail_operator(tail_steps) @ history
    tail = np.vstack([tail, tail[-1:], tail[-1:]])
    if lower is not None:
        tail = np.clip(tail, lower, upper)
    return tail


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
                   sequence: int = 0) -> 'Plan':
        """Return this plan cut after ``step`` and brought to rest by a stop tail."""
        step = int(np.clip(step, 0, self.num_steps - 1))
        kept = self.samples[:HISTORY_STEPS + step + 1]
        samples = np.vstack([kept, stop_tail(kept, tail_steps, lower, upper)])
        return Plan(start_time_s=self.start_time_s, dt_s=self.dt_s, samples=samples,
                    motion_steps=min(step + 1, self.motion_steps),
                    frozen_steps=min(self.frozen_steps, step + 1), source='stop',
                    sequence=sequence)
