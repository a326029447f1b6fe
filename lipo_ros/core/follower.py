"""The interpolator's state: the current spline, C2 plan switches and sampling at any time."""

import math

import numpy as np

from .spline import QuinticSpline

# Knots closer than this to the running trajectory count as "the same plan" at a switch.
SWITCH_AGREEMENT_RAD = 1e-6
# Positions past a limit by less than this are float rounding of a spline that touches it
# (measured: 1.1e-16 on limit-aware splines): clipped, but not counted or treated as clamped.
LIMIT_ROUNDING_RAD = 1e-12
# When the position guard clamps a joint, its reported velocity and acceleration fade to zero
# over this time (and back when the joint leaves the limit), instead of stepping in one tick:
# at 400 Hz 8 ticks, so a joint clamped at 1 rad/s changes its qd by 0.125 rad/s per tick.
GUARD_FADE_S = 0.02


class PlanFollower:
    """
    What the 400 Hz interpolator runs: the current spline, C2 switches, an optional clamp.

    ``set_plan(t_switch, ...)`` starts the new spline from the follower's own (q, qd, qdd) at
    ``t_switch``, so the output is continuous in all three across the switch whatever the new
    plan does later. Samples before ``t_switch`` keep coming from the spline that was in force
    there, so a switch time a little after the caller's clock (its next tick) is fine.
    """

    def __init__(self, num_joints: int, *, min_switch_gap_s: float | None = None,
                 lower_limits=None, upper_limits=None):
        """
        Create a follower for ``num_joints`` joints, without a trajectory yet.

        ``min_switch_gap_s`` is passed to ``QuinticSpline.from_state`` (None: a quarter of the
        plan's dt). The optional limits clamp sampled positions as a last-resort guard.
        """
        if int(num_joints) != num_joints or num_joints < 1:
            raise ValueError(f'num_joints must be a positive integer, got {num_joints}')
        self._num_joints = int(num_joints)
        if min_switch_gap_s is not None:
            min_switch_gap_s = float(min_switch_gap_s)
            if not (math.isfinite(min_switch_gap_s) and min_switch_gap_s >= 0.0):
                raise ValueError(f'min_switch_gap_s must be finite and >= 0, got '
                                 f'{min_switch_gap_s}')
        self._min_switch_gap_s = min_switch_gap_s
        self.set_limits(lower_limits, upper_limits)
        self._spline: QuinticSpline | None = None
        self._previous_spline: QuinticSpline | None = None
        self._switch_time_s = -math.inf
        self._has_plan = False
        self._num_switches = 0
        self._num_clamped_samples = 0
        # The guard's per-joint fade factors for qd and qdd (None: all 1, nothing clamped or
        # fading) and the time of the latest sample (see ``sample``).
        self._guard_weights: np.ndarray | None = None
        self._guard_time_s: float | None = None

    def set_limits(self, lower_limits=None, upper_limits=None) -> None:
        """Set (or clear, with None) the position clamp; the spline is kept."""
        lower = self._limit_vector(lower_limits, 'lower_limits', -np.inf)
        upper = self._limit_vector(upper_limits, 'upper_limits', np.inf)
        if np.any(lower > upper):
            raise ValueError('lower_limits must be <= upper_limits for every joint')
        self._lower_limits, self._upper_limits = lower, upper
        self._clamps = lower_limits is not None or upper_limits is not None

    def _limit_vector(self, limits, name: str, default: float) -> np.ndarray:
        """Return limits as a (J,) float array (NaN not allowed, inf allowed) or raise."""
        if limits is None:
            return np.full(self._num_joints, default)
        array = np.array(limits, dtype=float).reshape(-1)
        if array.shape != (self._num_joints,) or np.any(np.isnan(array)):
            raise ValueError(f'{name} must be {self._num_joints} numbers (no NaN), got {limits}')
        return array

    def reset(self, t: float, q) -> None:
        """Forget any plan and hold position q from time t on (and before)."""
        q = np.array(q, dtype=float).reshape(-1)
        if q.shape != (self._num_joints,):
            raise ValueError(f'q must have {self._num_joints} entries, got shape {q.shape}')
        self._spline = QuinticSpline.hold(t, q)
        self._previous_spline = None
        self._switch_time_s = -math.inf
        self._has_plan = False

    def _active_spline(self, t: float) -> QuinticSpline:
        """Return the spline in force at time t."""
        if t < self._switch_time_s and self._previous_spline is not None:
            return self._previous_spline
        return self._spline

    def set_plan(self, t_switch: float, t0: float, dt: float, positions: np.ndarray) -> None:
        """
        Follow the plan ``positions[i]`` at ``t0 + i * dt`` from ``t_switch`` on.

        The new spline starts from the current trajectory's (q, qd, qdd) at ``t_switch``
        (unclamped). Without a previous ``reset`` or plan there is no state to continue from,
        so the plan's own spline is followed as is. Raises ValueError for positions that are not
        a finite (N, J) array with J = num_joints, or for non-finite times.
        """
        positions = np.asarray(positions, dtype=float)
        if positions.ndim != 2 or positions.shape[1] != self._num_joints:
            raise ValueError(f'plan positions must have shape (N, {self._num_joints}), got '
                             f'{positions.shape}')
        t_switch = float(t_switch)
        if not math.isfinite(t_switch):
            raise ValueError(f't_switch must be finite, got {t_switch}')
        if self._spline is None:
            new_spline = QuinticSpline.through_samples(t0, dt, positions,
                                                       lower=self._lower_limits,
                                                       upper=self._upper_limits)
            old_spline = None
        else:
            old_spline = self._active_spline(t_switch)
            q, qd, qdd = old_spline.evaluate(t_switch)
            gap = self._min_switch_gap_s
            if not self._agrees_ahead(old_spline, t_switch, t0, dt, positions):
                # The new plan differs from the running trajectory right after the switch (it
                # arrived after its frozen window, or it is unrelated): connect over at least
                # one full step, so the mismatch costs a gentle curve, not a jerk spike.
                gap = max(gap if gap is not None else 0.0, dt)
            new_spline = QuinticSpline.from_state(t_switch, q, qd, qdd, t0, dt, positions,
                                                  min_first_gap_s=gap, lower=self._lower_limits,
                                                  upper=self._upper_limits)
        self._previous_spline = old_spline
        self._switch_time_s = t_switch if old_spline is not None else -math.inf
        self._spline = new_spline
        self._has_plan = True
        self._num_switches += 1

    @staticmethod
    def _agrees_ahead(old_spline: QuinticSpline, t_switch: float, t0: float, dt: float,
                      positions: np.ndarray) -> bool:
        """Return True if the new plan's next two knots lie on the running trajectory."""
        first = max(int(math.floor((t_switch - t0) / dt)) + 1, 0)
        knots = positions[first:first + 2]
        if knots.shape[0] == 0:
            return True
        times = t0 + dt * np.arange(first, first + knots.shape[0])
        expected, _, _ = old_spline.evaluate_many(times)
        return bool(np.max(np.abs(expected - knots)) <= SWITCH_AGREEMENT_RAD)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return (q, qd, qdd) at time t, q clamped to the limits if any were given.

        The splines are built limit-aware, so plans whose knots are inside the limits never
        reach this guard. If a plan does leave them, the clamped joint's q is held at the
        limit and its qd and qdd (the spline's) are scaled by a factor that falls from 1 to 0
        over ``GUARD_FADE_S`` while it is clamped and rises back at the same rate after it
        leaves the limit: the output stays continuous (q by the clip, qd and qdd by the fade),
        where zeroing them would step the velocity in one tick. The factor advances with the
        time since the previous call (not with earlier times), so it is the only state here.
        Raises RuntimeError before any reset or plan.
        """
        if self._spline is None:
            raise RuntimeError('PlanFollower.sample called before reset() or set_plan(): '
                               'there is no trajectory to sample yet')
        if not math.isfinite(t):
            raise ValueError(f'sample time must be finite, got {t}')
        q, qd, qdd = self._active_spline(t).evaluate(t)
        if not self._clamps:
            return q, qd, qdd
        outside = (q < self._lower_limits) | (q > self._upper_limits)
        weights = self._guard_weights
        if weights is None and not outside.any():
            self._guard_time_s = t
            return q, qd, qdd              # the normal path: inside, nothing fading back
        previous = self._guard_time_s
        elapsed = 0.0 if previous is None else max(t - previous, 0.0)
        self._guard_time_s = t if previous is None else max(t, previous)
        q_inside = np.clip(q, self._lower_limits, self._upper_limits)
        clamped = np.abs(q - q_inside) > LIMIT_ROUNDING_RAD
        if clamped.any():
            self._num_clamped_samples += 1
        if weights is None:
            weights = np.ones(self._num_joints)
        step = elapsed / GUARD_FADE_S
        weights = np.where(clamped, np.maximum(weights - step, 0.0),
                           np.minimum(weights + step, 1.0))
        # None: every factor back at 1, the normal path again.
        self._guard_weights = None if weights.min() == 1.0 else weights
        return q_inside, qd * weights, qdd * weights

    @property
    def num_joints(self) -> int:
        """Return the number of joints J."""
        return self._num_joints

    @property
    def has_plan(self) -> bool:
        """Whether a plan was set since construction or the last reset."""
        return self._has_plan

    @property
    def num_switches(self) -> int:
        """How many plans ``set_plan`` has accepted (never reset)."""
        return self._num_switches

    @property
    def num_clamped_samples(self) -> int:
        """How many samples the position guard had to clamp (a plan bug if not zero)."""
        return self._num_clamped_samples

    @property
    def plan_end_time_s(self) -> float:
        """
        When the current trajectory comes to rest (the hold time after a reset).

        Raises RuntimeError before any reset or plan.
        """
        if self._spline is None:
            raise RuntimeError('PlanFollower has no trajectory yet')
        return self._spline.rest_time_s

    @property
    def spline(self) -> QuinticSpline | None:
        """Return the spline in force since the last switch (None before any reset or plan)."""
        return self._spline
