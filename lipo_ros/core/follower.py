"""The interpolator's state: the current spline, C2 plan switches and sampling at any time."""

from dataclasses import dataclass
import math

import numpy as np

from .spline import QuinticSpline

# Positions past a limit by less than this are float rounding of a spline that touches it
# (measured: 1.1e-16 on limit-aware splines): clipped, but not counted or treated as clamped.
LIMIT_ROUNDING_RAD = 1e-12
# When the position guard clamps a joint, its reported velocity and acceleration fade to zero
# over this time (and back when the joint leaves the limit), instead of stepping in one tick:
# at 400 Hz 8 ticks, so a joint clamped at 1 rad/s changes its qd by 0.125 rad/s per tick.
GUARD_FADE_S = 0.02


@dataclass(frozen=True)
class PlanSwitch:
    """A prepared plan switch: the new spline and the trajectory list that includes it."""

    time_s: float
    spline: QuinticSpline
    splines: list
    generation: int
    plan_start_s: float
    plan_dt_s: float
    plan_positions: np.ndarray


class PlanFollower:
    """
    What the 400 Hz interpolator runs: the current spline, C2 switches, an optional clamp.

    ``set_plan(t_first_unused, ...)`` never changes the trajectory before the first plan knot at
    or after ``t_first_unused`` (the earliest time the caller will sample from now on): up to
    that knot the spline in force keeps running, bit for bit, and from the knot on a new spline
    starts from its (q, qd, qdd) there and joins the new plan at the next knot. So everything
    already sampled or sent ahead stays valid, the output is continuous in all three across
    the switch whatever the new plan does, and the plan only has to agree with the running
    one up to that knot (the timeline's frozen window, core/timeline.py).

    Why at a knot, not at the caller's time: the knot derivatives are five-point stencils, so
    the segment that contains a time t in [k, k+1] depends on the plan's samples k-2 .. k+3.
    Starting a new spline at t itself (what this class did before) bends the trajectory right
    after t unless the plan is frozen up to k+3, one step more than the commit horizon needs
    (a review measured 1e-4 rad / 1.6 rad/s^2 against the old spline inside the frozen window
    for a 0.01 rad offset, 3.3e-3 rad / 54 rad/s^2 for 0.1 rad). Keeping the old segment to the
    next knot k+1 needs the plan frozen only up to k+1 = ceil(t / dt): zero overhead, and the
    new spline equals the old one on everything used.
    """

    def __init__(self, num_joints: int, *, min_switch_gap_s: float | None = None,
                 lower_limits=None, upper_limits=None):
        """
        Create a follower for ``num_joints`` joints, without a trajectory yet.

        ``min_switch_gap_s`` is passed to ``QuinticSpline.from_state`` (None: a quarter of the
        plan's dt); a switch starts at a knot, so the first new segment is one step long. The
        optional limits clamp sampled positions as a last-resort guard.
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
        # Splines in force from their start times on, oldest first: a switch takes effect at
        # a knot that may lie a few ticks ahead, and another plan may come before it.
        self._splines: list[tuple[float, QuinticSpline]] = []
        self._has_plan = False
        self._num_switches = 0
        self._num_clamped_samples = 0
        self._last_switch_time_s = -math.inf
        self._generation = 0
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
        self._splines = [(-math.inf, self._spline)]
        self._generation += 1
        self._has_plan = False
        self._last_switch_time_s = -math.inf

    def _active_spline(self, t: float) -> QuinticSpline:
        """Return the spline in force at time t."""
        splines = self._splines
        for index in range(len(splines) - 1, 0, -1):
            if t >= splines[index][0]:
                return splines[index][1]
        return splines[0][1]

    def set_plan(self, t_first_unused: float, t0: float, dt: float,
                 positions: np.ndarray) -> float:
        """
        Follow the plan ``positions[i]`` at ``t0 + i * dt`` from its first knot >= t_first_unused.

        ``t_first_unused`` is the earliest time the caller samples after this call (for the
        interpolator: its next tick plus the point lead); the trajectory before the switch knot
        is the one already in force. Returns the switch time (that knot's time; the plan's end
        if it ends before ``t_first_unused``, or ``t_first_unused`` itself for a first plan
        without a previous ``reset``, which is then followed as is). Raises ValueError for
        positions that are not a finite (N, J) array with J = num_joints, or for non-finite
        times. Same as ``apply(prepare_switch(...))``.
        """
        switch = self.prepare_switch(t_first_unused, t0, dt, positions)
        self.apply(switch)
        return switch.time_s

    def prepare_switch(self, t_first_unused: float, t0: float, dt: float,
                       positions: np.ndarray) -> 'PlanSwitch':
        """
        Build the switch to a plan without changing what ``sample`` returns (see set_plan).

        The expensive part (the new spline) happens here, so a caller can do it off its
        real-time thread and hand the result to ``apply`` there, or under a lock. Only
        ``apply`` (or ``reset``) changes the follower; a switch prepared before another
        ``apply`` belongs to a stale trajectory and is refused by ``apply``.
        """
        positions = np.asarray(positions, dtype=float)
        if positions.ndim != 2 or positions.shape[1] != self._num_joints:
            raise ValueError(f'plan positions must have shape (N, {self._num_joints}), got '
                             f'{positions.shape}')
        t_first_unused = float(t_first_unused)
        if not math.isfinite(t_first_unused):
            raise ValueError(f't_first_unused must be finite, got {t_first_unused}')
        if self._spline is None:
            new_spline = QuinticSpline.through_samples(t0, dt, positions,
                                                       lower=self._lower_limits,
                                                       upper=self._upper_limits)
            return PlanSwitch(t_first_unused, new_spline, [(-math.inf, new_spline)],
                              self._generation, t0, dt, positions)
        switch_s = self.switch_time_for(t_first_unused, t0, dt, positions.shape[0])
        q, qd, qdd = self._active_spline(switch_s).evaluate(switch_s)
        new_spline = QuinticSpline.from_state(switch_s, q, qd, qdd, t0, dt, positions,
                                              min_first_gap_s=self._min_switch_gap_s,
                                              lower=self._lower_limits, upper=self._upper_limits)
        # Splines that start at or after the switch are superseded; those whose successor
        # starts before t_first_unused will never be sampled again.
        kept = [entry for entry in self._splines if entry[0] < switch_s]
        while len(kept) > 1 and kept[1][0] <= t_first_unused:
            kept.pop(0)
        kept.append((switch_s, new_spline))
        return PlanSwitch(switch_s, new_spline, kept, self._generation, t0, dt, positions)

    def apply(self, switch: 'PlanSwitch') -> None:
        """Make a prepared switch the trajectory (cheap: safe on a real-time thread)."""
        if switch.generation != self._generation:
            raise RuntimeError('this switch was prepared before another switch or reset was '
                               'applied; prepare it again')
        self._splines = switch.splines
        self._spline = switch.spline
        self._generation += 1
        self._has_plan = True
        self._num_switches += 1
        self._last_switch_time_s = switch.time_s

    @staticmethod
    def switch_time_for(t_first_unused: float, t0: float, dt: float, num_samples: int) -> float:
        """
        Return when a plan at ``t0 + i * dt`` takes over if sampling resumes at t_first_unused.

        The first knot at or after ``t_first_unused`` (knot times within 1e-9 s of it count as
        at it: stamps are integer nanoseconds); the plan's last knot if that is earlier, or
        ``t_first_unused`` when even that is in the past.
        """
        dt = float(dt)
        index = max(math.ceil((t_first_unused - t0) / dt - 1e-9 / dt), 0)
        # ceil() of a rounded quotient can be one off; fix it against the actual knot time.
        while index > 0 and t0 + (index - 1) * dt >= t_first_unused - 1e-9:
            index -= 1
        while t0 + index * dt < t_first_unused - 1e-9:
            index += 1
        if index > num_samples - 1:
            return t_first_unused
        return t0 + index * dt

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

    def sample_many(self, times) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return (q, qd, qdd) at each of the K ``times`` (any order), each a (K, J) array.

        The same values as ``sample`` at each time (to float rounding: one vectorised
        evaluation per spline in force, where ``sample`` costs one Python call per time;
        measured for a 7-joint window of 11 points, benchmarks/bench_runtime.py). When the
        position guard has anything to do (a sample outside the limits, or a factor fading
        back), the times go through ``sample`` one by one, so its fade state is exact.
        Raises RuntimeError before any reset or plan.
        """
        if self._spline is None:
            raise RuntimeError('PlanFollower.sample_many called before reset() or set_plan(): '
                               'there is no trajectory to sample yet')
        times = np.asarray(times, dtype=float).reshape(-1)
        if not np.all(np.isfinite(times)):
            raise ValueError(f'sample times must be finite, got {times}')
        splines = self._splines
        if times.min() >= splines[-1][0]:
            q, qd, qdd = splines[-1][1].evaluate_many(times)    # the usual case: one spline
        else:
            q = np.empty((times.size, self._num_joints))
            qd = np.empty_like(q)
            qdd = np.empty_like(q)
            # Spline i is in force from its start time to the next one's (_active_spline).
            starts = np.array([entry[0] for entry in splines[1:]])
            owner = np.searchsorted(starts, times, side='right')
            for index in np.unique(owner):
                rows = owner == index
                q[rows], qd[rows], qdd[rows] = splines[index][1].evaluate_many(times[rows])
        if not self._clamps:
            return q, qd, qdd
        if self._guard_weights is None and not np.any((q < self._lower_limits)
                                                      | (q > self._upper_limits)):
            self._guard_time_s = float(times[-1])    # as K calls of sample would leave it
            return q, qd, qdd
        for row, t in enumerate(times):
            q[row], qd[row], qdd[row] = self.sample(float(t))
        return q, qd, qdd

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
        """Return the newest trajectory (None before any reset or plan); see last_switch_time_s."""
        return self._spline

    @property
    def last_switch_time_s(self) -> float:
        """Return when the newest spline takes over (-inf before any switch)."""
        return self._last_switch_time_s
