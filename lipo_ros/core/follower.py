"""The interpolator's state: the current spline, C2 plan switches and sampling at any time."""

from dataclasses import dataclass
import math

import numpy as np

from .guard import DEFAULT_ACCELERATION_RAD_S2, RateGuard
from .spline import QuinticSpline

# Knots closer than this to the running trajectory count as "the same plan" at a switch.
SWITCH_AGREEMENT_RAD = 1e-6
# A plan starting farther than this many periods from its switch time is refused.
MAX_PLAN_OFFSET_STEPS = 1e7
# Positions past a limit by less than this are float rounding of a spline that touches it
# (measured: 1.1e-16 on limit-aware splines): clipped, but not counted or treated as clamped.
LIMIT_ROUNDING_RAD = 1e-12
# A switch's new spline chooses the velocity and acceleration of this many plan knots after
# its start to minimise the jerk integral from the running spline's state (QuinticSpline.
# from_state, smooth_knots): the measured alternatives are in PlanFollower's docstring.
JOIN_SMOOTH_KNOTS = 10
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

    ``set_plan(t_first_unused, ...)`` never changes the trajectory before ``t_first_unused``
    (the earliest time the caller will sample from now on: its next tick plus the point
    lead): up to there the spline in force keeps running, bit for bit, so everything already
    sampled or sent ahead stays valid. From there a new spline starts from that spline's
    (q, qd, qdd) and joins the new plan at its first knot at least a quarter step later
    (a full step when the plan disagrees with the running trajectory there: it came after
    its frozen window, or is unrelated), so the output is continuous in all three whatever
    the new plan does; the knots right after the join take the velocity and acceleration of
    least jerk (``JOIN_SMOOTH_KNOTS``), every sample its plan position.

    Where to switch was decided by measurement (bench_motion --latency-sweep, 400 Hz RMS
    jerk / max seam acceleration step relative to the paper's offline stitching at
    latencies of 3-9 steps): switching here, at the first unsampled time, with the plan
    frozen one knot past the commit horizon gave 1.04-1.16 / 1.09-1.33; keeping the old
    spline to the next knot and switching there gave 1.18-1.24 / 1.45-1.75 with the same
    window, because the old spline reaches that knot with derivatives aimed at the old
    plan's next samples (five-point stencils), and 1.03-1.08 / 1.06-1.31 only with a window
    one step longer (33 ms later reaction to every chunk).

    How the new spline joins the plan was decided by measurement next (the same sweep, all 20
    cells: latencies 1-9 steps, +-0/1 of jitter, 4 synthetic streams of 20 s and 2 recorded
    demo streams each; ranges over the cells of the median 400 Hz / seam ratios; (g) is
    bench_motion's synthetic LiPo row, 400 Hz RMS jerk rad/s^3 / seam acceleration step
    max rad/s^2). Splitting every stream's squared 400 Hz jerk by where it falls around each
    switch, against the spline through the samples the arm executed: all of the excess was in
    the join segment (4-28 % of the stream's total on synthetic streams at 3-9 steps, 12-16 %
    on recorded ones), none in the running spline's last steps before the switch and none
    after the join knot: the join has 0.25-1.25 steps to bend from a state aimed at the old
    plan's samples to five-point derivatives aimed at the new plan's. At 1 step of latency
    on the recorded streams (0 excess on synthetic ones) 41-79 % in the join and 14 % in the
    step after it: an off-grid observation moves the plan's start to the next grid step, the
    switch falls 0.2-0.5 steps after it, and the join knot (the plan's second sample) has
    only three-point derivatives, as a plan carries no samples before its start.

    - five-point knots after the join (before): 0.93-1.39 / 0.86-1.37, (g) 24.9 / 1.60.
    - join at least half a step / a full step later: 0.93-1.23 / 0.86-1.20, (g) 23.9 / 1.54;
      0.76-1.01 / 0.37-1.15, (g) 22.4 / 1.20, but a full step skips the next knot, a frozen
      sample, and passed it by up to 2.1 mrad (p99 0.7 mrad; a quarter step 2e-5 rad).
    - minimum-jerk knots (``QuinticSpline.from_state`` with ``smooth_knots`` = K: the v and
      a of the K knots after the join minimise the jerk integral up to the next knot; every
      knot keeps its position, C2): K = 1 0.88-1.04 / 0.68-1.15, (g) 23.5 / 1.35; K = 2
      0.85-1.00 / 0.58-1.15, 22.5 / 1.07; K = 4 0.82-0.96 / 0.52-1.15, 21.9 / 1.03; K = 6
      0.81-0.96 / 0.51-1.06, 21.8 / 1.03; K = 10 0.81-0.95 / 0.51-1.02, 21.7 / 1.03; K = 16
      / 24 at most 0.949 / 0.948, (g) 21.6 / 21.5 (the spline from the switch on becomes the
      least-jerk interpolant of the plan). The join differs from the five-point one by 3e-5
      rad (median; at most 0.65 mrad) whatever K.
    - a full step and K = 3: 0.74-0.96 / 0.31-1.15, (g) 21.3 / 0.89: the skipped knot again.
    - K = 6 only on joints without shape candidates near the join: 0.82-1.02, (g) 22.6 /
      1.17 (most joints near a switch have rough-looking segments the shape check leaves
      alone; the new values go through that check instead).

    So the join is at least a quarter step and ``JOIN_SMOOTH_KNOTS`` = 10 knots are chosen
    for least jerk (that also replaces the three-point knots after a plan's start). With it
    the squared 400 Hz jerk is 0.71-0.89 of that of the spline through the executed samples
    in every cell: no excess is left at any switch, and the 30 Hz plan is 0.98-1.01 of the
    offline stitching's. Part of the gain is the interpolant, not the switch: on synthetic
    streams at 1 step of latency, where the plans agree around the switch and there was no
    excess, it gives 0.88 (the five-point spline is not the least-jerk one through the
    samples). Seam ratios above 0.95 remain only on the recorded streams at 7-9 steps, where
    the spline through lipo_ros's own executed samples has the same step (its window is one
    step longer than the offline stitching's). Costs: about 0.4 ms more per
    ``prepare_switch`` (50x7 plan; off the real-time thread); a stream's largest 400 Hz
    acceleration changed by -8 % to +12 % (the worst at a fast throw two steps after a
    switch; per joint up to +15 %), its peak velocity by -1.4 % to +0.2 %; clipping the new
    knots' accelerations to the five-point ones around them did not lower that (the peak is
    inside a segment) and cost jerk (K = 10: at most 0.968, (g) 22.1 / 1.12).
    """

    def __init__(self, num_joints: int, *, min_switch_gap_s: float | None = None,
                 lower_limits=None, upper_limits=None, guard_period_s: float | None = None,
                 velocity_limits=None, acceleration_limits=None,
                 default_acceleration=DEFAULT_ACCELERATION_RAD_S2):
        """
        Create a follower for ``num_joints`` joints, without a trajectory yet.

        ``min_switch_gap_s`` is passed to ``QuinticSpline.from_state`` (None: a quarter of the
        plan's dt). The
        optional limits clamp sampled positions as a last-resort guard. With
        ``guard_period_s`` (the caller's tick) the rate guard (core/guard.py) keeps every
        sample within ``velocity_limits`` / ``acceleration_limits`` ((J,) or None; without an
        acceleration limit ``default_acceleration``, inf for none) and continuous; the
        position guard then clips without a fade (the rate guard makes the clip continuous).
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
        # t_first_unused, which may lie a little ahead of the caller's clock.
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
        # Where the output last was while outside the limits (None: inside): the guard lets a
        # trajectory that starts outside (a measured start beyond a limit) come back in, and
        # only stops it from going farther out.
        self._outside_q: np.ndarray | None = None
        self._rate_guard: RateGuard | None = None
        self._clipped_at_s = None
        self._num_guard_activations = 0
        if guard_period_s is not None:
            self._rate_guard = RateGuard(
                self._num_joints, guard_period_s, self._reference, self._reference_many,
                velocity_limit_rad_s=velocity_limits,
                acceleration_limit_rad_s2=acceleration_limits,
                default_acceleration_rad_s2=default_acceleration,
                lower_limits=self._lower_limits, upper_limits=self._upper_limits)

    def set_rate_limits(self, velocity_limits=None, acceleration_limits=None,
                        default_acceleration=DEFAULT_ACCELERATION_RAD_S2) -> None:
        """Change the rate guard's limits (from the next unsampled time on); needs a guard."""
        if self._rate_guard is None:
            raise RuntimeError('this follower has no rate guard (guard_period_s)')
        resplit = self._output_before_change()
        self._rate_guard.set_limits(velocity_limits, acceleration_limits,
                                    default_acceleration, self._lower_limits,
                                    self._upper_limits)
        self._resplit_guard(resplit)

    def _output_before_change(self):
        """Return (t, output) where the rate guard re-decides after a change, or None."""
        guard = getattr(self, '_rate_guard', None)
        if guard is None or not guard.started or guard.last_output() is None:
            return None
        t = guard.committed_s + 1e-6
        return t, guard.sample(t, commit=False)

    def _resplit_guard(self, resplit) -> None:
        """Re-decide the rate guard after the last sample (the reference or limits changed)."""
        if resplit is not None:
            # From the output there, under the old limits: new position limits change the
            # reference before that time too (tightened under the output, it moved the
            # output onto the limit in one tick).
            self._rate_guard.split(*resplit)

    def set_limits(self, lower_limits=None, upper_limits=None) -> None:
        """Set (or clear, with None) the position clamp; the spline is kept."""
        lower = self._limit_vector(lower_limits, 'lower_limits', -np.inf)
        upper = self._limit_vector(upper_limits, 'upper_limits', np.inf)
        if np.any(lower > upper):
            raise ValueError('lower_limits must be <= upper_limits for every joint')
        resplit = self._output_before_change()
        self._lower_limits, self._upper_limits = lower, upper
        self._clamps = lower_limits is not None or upper_limits is not None
        guard = getattr(self, '_rate_guard', None)
        if guard is not None:
            guard.set_limits(guard.velocity_limits, guard.configured_acceleration,
                             guard.default_acceleration, lower, upper)
            self._resplit_guard(resplit)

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
        # The arm is at q: where it is outside the limits, it may come back in from there.
        beyond = (q < self._lower_limits) | (q > self._upper_limits)
        self._outside_q = np.where(beyond, q, np.nan) if beyond.any() else None
        self._guard_time_s = float(t)
        self._has_plan = False
        self._last_switch_time_s = -math.inf
        guard = self._rate_guard
        if guard is not None:
            # A reset re-times the trajectory (a clock jump): the output goes on from where it
            # was, within the limits, toward the new hold. Without an output yet the schedule
            # still starts at the reset (the hold), so the first sample is checked: begun at
            # that sample instead, a plan joined from rest was sent at 22 rad/s^2 against a
            # 20 rad/s^2 limit (review). The guard begins at most START_PERIODS before the
            # first sample (a reset at t = 0 sampled at wall time 1.8e9 s: 7e11 segments).
            guard.restart(t, guard.continued_state())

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
        Follow the plan ``positions[i]`` at ``t0 + i * dt`` from ``t_first_unused`` on.

        ``t_first_unused`` is the earliest time the caller samples after this call (for the
        interpolator: its next tick plus the point lead); the trajectory before it is the one
        already in force. Returns the switch time (``t_first_unused``; a first plan without a
        previous ``reset`` is followed as is). Raises ValueError for
        positions that are not a finite (N, J) array with J = num_joints, or for non-finite
        times. Same as ``apply(prepare_switch(...))``.
        """
        switch = self.prepare_switch(t_first_unused, t0, dt, positions)
        self.apply(switch)
        return switch.time_s

    def prepare_switch(self, t_first_unused: float, t0: float, dt: float,
                       positions: np.ndarray,
                       sampled_until_s: float | None = None) -> 'PlanSwitch':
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
        if positions.shape[0] == 0 or not np.all(np.isfinite(positions)):
            raise ValueError(f'plan positions must be a finite, non-empty (N, '
                             f'{self._num_joints}) array')
        t0, dt = float(t0), float(dt)
        if not (math.isfinite(t0) and math.isfinite(dt) and dt > 0.0):
            raise ValueError(f'plan start and period must be finite (period > 0), got t0={t0}, '
                             f'dt={dt}')
        if abs(t0 - t_first_unused) > MAX_PLAN_OFFSET_STEPS * dt:
            # Knot arithmetic this far from now loses float resolution (and means a clock or
            # stamp error, not a plan).
            raise ValueError(f'plan start {t0} is {abs(t0 - t_first_unused):.3g} s from the '
                             f'switch time {t_first_unused}: not a plan for now')
        if self._spline is None:
            new_spline = QuinticSpline.through_samples(t0, dt, positions,
                                                       lower=self._lower_limits,
                                                       upper=self._upper_limits)
            return PlanSwitch(t_first_unused, new_spline, [(-math.inf, new_spline)],
                              self._generation, t0, dt, positions)
        # Never before a switch already applied: that one pruned the splines before it that
        # only an earlier switch would still need (below), so an earlier switch time read a
        # spline before its start, i.e. its start state milliseconds ahead (a 2-5 mrad step
        # at the output). The interpolator's margin shrinks after a fast build, so its next
        # t_first_unused can be earlier (test_interpolator_threads); switching later than the
        # caller's first unused time is always safe.
        switch_s = max(t_first_unused, self._last_switch_time_s)
        old_spline = self._active_spline(switch_s)
        q, qd, qdd = old_spline.evaluate(switch_s)
        gap = self._min_switch_gap_s
        if not self._agrees_ahead(old_spline, switch_s, t0, dt, positions):
            # The new plan differs from the running trajectory right after the switch (it
            # arrived after its frozen window, or it is unrelated): connect over at least one
            # full step, so the mismatch costs a gentle curve, not a jerk spike.
            gap = max(gap if gap is not None else 0.0, dt)
        new_spline = QuinticSpline.from_state(switch_s, q, qd, qdd, t0, dt, positions,
                                              min_first_gap_s=gap,
                                              lower=self._lower_limits, upper=self._upper_limits,
                                              smooth_knots=JOIN_SMOOTH_KNOTS)
        # Splines that start at or after the switch are superseded; those whose successor
        # starts at or before the last time already sampled will never be sampled again.
        # (Not t_first_unused: a caller's margin can put that beyond its next samples, which
        # may still need the spline before a switch already applied: pruning it made them
        # read that switch's spline before its start, a held position, 2 mrad in one tick in
        # test_interpolator_threads.)
        prune_until = t_first_unused if sampled_until_s is None else min(
            t_first_unused, float(sampled_until_s))
        kept = [entry for entry in self._splines if entry[0] < switch_s]
        while len(kept) > 1 and kept[1][0] <= prune_until:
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
        if self._rate_guard is not None:
            self._rate_guard.split(switch.time_s)

    @staticmethod
    def _agrees_ahead(old_spline: QuinticSpline, t_switch: float, t0: float, dt: float,
                      positions: np.ndarray) -> bool:
        """Return True if the new plan's next two knots lie on the running trajectory."""
        first = max(int(math.floor((t_switch - t0) / dt)) + 1, 0)
        knots = positions[first:first + 2]
        if knots.shape[0] == 0:
            # The whole plan is in the past: the spline will come to rest on its last sample,
            # which must be where the trajectory is, or the connection gets a full step
            # (a quarter step to a plan ending 0.2 rad away: 14 rad/s, 1700 rad/s^2).
            here = old_spline.evaluate(t_switch)[0]
            return bool(np.max(np.abs(here - positions[-1])) <= SWITCH_AGREEMENT_RAD)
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
        if self._rate_guard is not None:
            return self._guarded_sample(float(t), commit=True)
        return self._position_guarded_sample(t)

    def sample_ahead(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return (q, qd, qdd) at t for a point sent ahead of the ticks (a window's).

        The same value ``sample`` returns when it gets there (the rate guard decides by time,
        not by call order), but it does not count as sampled. Without a rate guard: sample.
        """
        if self._rate_guard is None:
            return self.sample(t)
        if self._spline is None:
            raise RuntimeError('PlanFollower.sample_ahead called before reset() or set_plan()')
        if not math.isfinite(t):
            raise ValueError(f'sample time must be finite, got {t}')
        return self._guarded_sample(float(t), commit=False)

    def _guarded_sample(self, t: float, commit: bool):
        guard = self._rate_guard
        before = guard.activations
        q, qd, qdd = guard.sample(t, commit=commit)
        self._num_guard_activations += guard.activations - before
        if commit:
            if self._clipped_at_s == t and not guard.active:
                self._num_clamped_samples += 1
            self._track_outside(q)
        return q, qd, qdd

    def _reference(self, t: float):
        """Return the rate guard's reference: the spline at t, clipped to the limits (no fade)."""
        q, qd, qdd = self._active_spline(t).evaluate(t)
        if not self._clamps:
            return q, qd, qdd
        lower, upper = self._envelope()
        outside = (q < lower) | (q > upper)
        if not outside.any():
            return q, qd, qdd
        clamped = np.abs(q - np.clip(q, lower, upper)) > LIMIT_ROUNDING_RAD
        if clamped.any():
            self._clipped_at_s = t
        # Beyond a limit the reference is to rest on it (the guard brakes there).
        return (np.clip(q, lower, upper), np.where(clamped, 0.0, qd),
                np.where(clamped, 0.0, qdd))

    def _reference_many(self, times):
        q, qd, qdd = self._raw_many(times)
        if not self._clamps:
            return q, qd, qdd
        lower, upper = self._envelope()
        clamped = (np.abs(q - np.clip(q, lower, upper)) > LIMIT_ROUNDING_RAD)
        if not np.any((q < lower) | (q > upper)):
            return q, qd, qdd
        return (np.clip(q, lower, upper), np.where(clamped, 0.0, qd),
                np.where(clamped, 0.0, qdd))

    def _envelope(self):
        lower, upper = self._lower_limits, self._upper_limits
        if self._outside_q is not None:
            lower = np.fmin(lower, self._outside_q)
            upper = np.fmax(upper, self._outside_q)
        return lower, upper

    def _position_guarded_sample(self, t: float):
        """Sample without a rate guard: the spline, clamped with the fade (see sample)."""
        q, qd, qdd = self._active_spline(t).evaluate(t)
        if not self._clamps:
            return q, qd, qdd
        lower, upper = self._lower_limits, self._upper_limits
        if self._guard_time_s is None:
            # The first sample is where the arm starts (the smoother starts from the
            # measured state): clipping it would jump, so outside the limits it is the
            # envelope the trajectory may come back in from.
            self._outside_q = np.where((q < lower) | (q > upper), q, np.nan)
        if self._outside_q is not None:
            lower = np.fmin(lower, self._outside_q)
            upper = np.fmax(upper, self._outside_q)
        outside = (q < lower) | (q > upper)
        weights = self._guard_weights
        if weights is None and not outside.any():
            self._guard_time_s = t
            self._track_outside(q)
            return q, qd, qdd              # the normal path: inside, nothing fading back
        previous = self._guard_time_s
        elapsed = 0.0 if previous is None else max(t - previous, 0.0)
        self._guard_time_s = t if previous is None else max(t, previous)
        q_inside = np.clip(q, lower, upper)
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
        self._track_outside(q_inside)
        return q_inside, qd * weights, qdd * weights

    def _track_outside(self, q: np.ndarray) -> None:
        """Record the output where it is outside the limits (NaN where inside), or None."""
        if self._outside_q is None:
            return
        beyond = (q < self._lower_limits) | (q > self._upper_limits)
        self._outside_q = np.where(beyond, q, np.nan) if beyond.any() else None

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
        if self._rate_guard is not None:
            before = self._rate_guard.activations
            result = self._rate_guard.sample_many(times)
            self._num_guard_activations += self._rate_guard.activations - before
            return result
        q, qd, qdd = self._raw_many(times)
        if not self._clamps:
            return q, qd, qdd
        if (self._guard_weights is None and self._outside_q is None
                and self._guard_time_s is not None
                and not np.any((q < self._lower_limits) | (q > self._upper_limits))):
            self._guard_time_s = float(times[-1])    # as K calls of sample would leave it
            return q, qd, qdd
        for row, t in enumerate(times):
            q[row], qd[row], qdd[row] = self.sample(float(t))
        return q, qd, qdd

    def _raw_many(self, times: np.ndarray):
        """Return the splines in force at each of the (K,) times, unclamped."""
        splines = self._splines
        if times.min() >= splines[-1][0]:
            return splines[-1][1].evaluate_many(times)    # the usual case: one spline
        q = np.empty((times.size, self._num_joints))
        qd = np.empty_like(q)
        qdd = np.empty_like(q)
        # Spline i is in force from its start time to the next one's (_active_spline).
        starts = np.array([entry[0] for entry in splines[1:]])
        owner = np.searchsorted(starts, times, side='right')
        for index in np.unique(owner):
            rows = owner == index
            q[rows], qd[rows], qdd[rows] = splines[index][1].evaluate_many(times[rows])
        return q, qd, qdd

    @property
    def num_guard_activations(self) -> int:
        """How often the rate guard took over from the plan (0 on valid plans)."""
        return self._num_guard_activations

    @property
    def num_limit_overruns(self) -> int:
        """
        How many limit changes left a joint outside them or within its stopping distance.

        Such a joint cannot stop before its new limit: it brakes at the acceleration limit,
        past the limit by at most its stopping distance, and comes back inside within the
        rate limits (core/guard.py). Counted by the rate guard (0 without one).
        """
        return 0 if self._rate_guard is None else self._rate_guard.limit_overruns

    @property
    def num_guarded_samples(self) -> int:
        """How many sampled (committed) times the rate guard's output replaced the plan's."""
        return 0 if self._rate_guard is None else self._rate_guard.guarded_samples

    @property
    def rate_guard_active(self) -> bool:
        """Whether the last sample was the rate guard's, not the plan's."""
        return self._rate_guard is not None and self._rate_guard.active

    @property
    def generation(self) -> int:
        """Count of applied switches and resets: a prepared switch is valid while it is equal."""
        return self._generation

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
