"""
The last guard at the 400 Hz output: velocity, acceleration and continuity (issue 13).

Whatever the splines upstream do (a plan whose samples break the rate limits, a spline that
overshoots them between samples, a discontinuous reference after a reset or a limit change),
every sample the interpolator sends stays within the configured ``velocity_limit_rad_s`` and
``acceleration_limit_rad_s2`` (per joint) and continuous, and returns to the plan as soon as
the plan is valid again. On a valid plan it is inactive and the output is the plan's, bit for
bit.

How (``RateGuard``): time is cut at the absolute grid ``k * period_s`` (the 400 Hz tick) and at
every plan switch. Each segment between two cuts is decided once, from what is known at its
start and the reference at its end:

- inactive (the reference itself): when the reference at the segment's end is a valid step from
  its start (``step_is_valid``: velocity and acceleration within the limits, the velocity
  change within acceleration x duration, the position and velocity changes consistent with
  the trapezoid rule to ``POSITION_TOLERANCE_RAD`` / ``VELOCITY_TOLERANCE_RAD_S``, and with an
  acceleration limit and position limits, still able to stop before a limit);
- guarding: otherwise, from the output's state at the segment's start, the acceleration goes
  linearly to the value ``track`` chooses (q cubic, qdd continuous): a two-step deadbeat law
  on the error to the reference (with the reference's own velocity change as feed-forward)
  where that is within reach, else the braking curve (error velocity toward
  sqrt(2 x BRAKING_FRACTION x a x |error|)), clipped to the acceleration limit, to what keeps
  the velocity within its limit inside the segment, and braking at a in time before a
  position limit. So |qdd| <= a, |qd| <= v (for a start inside the limits) and q is the
  integral of qd: continuity holds by construction, between any two sample times;
- back to the reference when the output is within ``RETURN_POSITION_RAD``,
  ``RETURN_VELOCITY_FRACTION`` x a x period and ``RETURN_ACCELERATION_FRACTION`` x a of it
  and the reference's next step is valid.

Decisions depend only on the reference and the cuts, never on when or in which order the
caller samples: a window of points sent ahead (``sample_many``, ``sample(commit=False)``) holds
exactly what the ticks sample later (test_guard), unless a plan switch changes the reference
after its switch time (like the switch itself: what lies before it stays; the sub-segment
before a switch keeps its decision). Inactive runs are checked ``CHECK_BLOCK`` grid points at
a time (one vectorised evaluation), so a tick on a valid plan costs a comparison and the
reference's own evaluation.

Review fixes (2026-12-18), each with a test in test_guard that failed before:

- Position clip carried from segment to segment. A guarded joint's output is clipped to its
  position limits once its chain of guarded segments was inside them at a segment start (what
  the braking leaves past a limit, measured 24 urad at 1 rad/s, is clipped; it stays clipped
  while the plan goes beyond the limit); a joint whose chain starts outside (the measured arm,
  a limit tightened at runtime, the follower's envelope) comes back in unclipped. Each
  segment stores its clip bounds, so a later limit change does not alter what was decided.
  Before, the clip applied where a segment started within 1 mm of the limit: a segment start
  0.1-1 mm outside stepped the output onto the limit in one tick (residual up to 1.5e-3 rad).
  A limit change re-decides from the output under the old limits (``split(t, state)``), not
  from the new reference there (that moved the output onto a tightened limit in one tick).
- Schedule start after a restart: at the restart time (a follower reset; without an output
  yet from the reference there, the hold), but at most ``START_PERIODS`` (8, 20 ms at 400 Hz:
  more than a window's first point lies before its tick) before the first sample and never
  after it. Started at the first sample, that sample was unchecked (a plan joined from rest
  sent 22 rad/s^2 against 20); started at the reset time alone, a reset at t = 0 sampled at
  wall time 1.8e9 s decided 7e11 segments (MemoryError in the tick).
- A window before the first tick (review G3): a schedule begun by a sample sent ahead
  (``sample(commit=False)``, ``sample_many``) before any tick is provisional; the first
  tick begins it again from the same restart request and plan switch times (a limit change
  in between keeps it). Begun at a window point 0.1 s ahead, it started at 0.08 s and the
  first tick (2.5 ms) jumped 0.123 rad and 1.5 rad/s from the hold. That first window may
  differ from what the ticks send later (it was decided from its own start).
- Same instant, same value: a time within ``_same_time`` (1 ns, or 4 ulps of t at wall-clock
  times) of a segment start is that start (guarded segments evaluate their start state, a
  rejoined reference run the reference at its start; inactive runs are one entry, so valid
  plans are untouched). A window point one ulp before a rejoin tick fell into the guarded
  segment before it: 1.5-3e-4 rad/s and up to 0.2 rad/s^2 from what the tick sent. The
  decisions are made up to that tolerance past the time sampled, so a window never reads a
  segment that a later tick decides differently.

- Stopping before a position limit (review G1). The check was qd^2 / 2a + 2 |qd| h <= room
  at a segment's start, with full braking once it failed: it ignored the acceleration toward
  the limit and what the guarding law's own segment adds before braking can begin. From 0.5
  rad at 0.9 rad/s into 1.0 (2 rad/s, 20 rad/s^2) the guard took over 2.8 cm before the
  limit still accelerating, braked one segment late and the clip froze q while qd read 0.29
  rad/s for 22 ticks: residual 6.6e-4 rad, 106 rad/s^2 in the positions' second
  differences. Now the reference's end state (step_is_valid) and the guarding law's
  (track) must be able to stop with braking one period late (``stopping_distance``: the
  acceleration ramps to -a over that period, its travel bounded by the peak velocity, plus
  one more period at the current speed), and track bounds the end acceleration to the
  largest that still can (16 bisection steps per joint near a limit) instead of full
  braking. Over the review's 18 approaches (0.3-1.9 rad/s, three starts) the worst residual
  is 2.1e-5 rad (was 6.6e-4), second differences <= 20.0 rad/s^2 (was up to 106), at most
  4 ticks clipped with |qd| > 0 (there |qd| < 3e-4 rad/s; was up to 32, at 0.29 rad/s).
  Tried and dropped: the new check with full braking (a limit cycle 0.1-0.25 mm before the
  limit, +-13 rad/s^2, for seconds); with full braking only above 2 a h as before (the
  deadbeat law below that ran into the limit at 0.094 rad/s, residual 1.5e-4); the bound
  applied to the last micrometres (at rest on the limit a +-10 rad/s^2 cycle growing from
  rounding: STOP_ALLOWANCE_RAD, 10 um, is left to the deadbeat law and the clip). Cost
  while guarding the approaches (one process per tree, alternated, loaded 2-core machine,
  2 runs): p50 264-268 us per guarded tick against 195-202 us before. A valid plan with
  position limits (7 joints, 4000 ticks, 7 runs alternated): p50 10.9-31 us against
  10.7-25, p99 281-708 us against 236-474 (the block check every CHECK_BLOCK-th tick).
- Rejoin at a reference state within the limits: a rejoin checked only the reference's next
  step, and the reference's own state at the rejoin (within RETURN_ACCELERATION_FRACTION of
  the output's) was sent: 15.028 rad/s^2 against 15 (found by the new approach test).

Review2 fixes (2026-12-18), each with a test in test_guard that fails on the code before:

- Valid plans resting on or near a position limit (F5). The stopping check on the plan's own
  states is the guarding law's bound (``stopping_distance``: a period of delay at the peak
  speed, plus one more period at the current speed), and a plan decelerating onto a limit at
  less than a fails it in its last ticks: a cosine move of 0.6 rad in 0.5 s onto the limit
  (2 rad/s, 20 rad/s^2) was guarded for 24 ticks, 1.3e-4 rad off the plan; at a 100 Hz period
  such plans were guarded up to 1 mm before the limit, 1.7 mm off. Where the bound fails on
  a valid step, the exact travel of braking one period late (``braking_travel``: the
  acceleration linear to -a over the period, then -a) decides, together with the plan
  itself: the state is the plan's if the plan goes on, by valid steps of such states, to
  one that passes the bound within ``LOOKAHEAD_POINTS`` (64) cuts (a plan coming to rest
  stops itself; the longest such run measured on cosine moves at 400 / 100 Hz: 7). So the
  guard takes over only from a state that passes the bound, as before: on plans into a
  limit its output is unchanged (24 cosine approaches 2-30 mm beyond a limit at 400 / 100
  Hz, bit for bit; of review2's scripts only the slowest approaches changed, 0.05 rad/s:
  residual 7.8e-6 -> 1.7e-6 rad, and a zero-width range is now held on it, not 2.6e-7 rad
  outside), where taking over from the exact check alone cycled on the limit at 100 Hz
  (+-15 rad/s^2 per tick, residual 2.8e-4 rad). The review's 18 near-limit cases (gaps
  0-20 mm, 400 Hz) and the 100 Hz ones: no activation, output bit for bit. The bound
  alone is still cheap and holds far from limits, so the exact check and the lookahead
  (one more reference_many of 64 times) run only on blocks near a limit. Caveats: such a
  decision reads the reference up to 64 cuts past its time, so a plan switch applied within
  that range after it was decided keeps it (as any decision before a switch), and whether
  it saw the old or the new plan depends on whether it was decided (by a window, or a
  CHECK_BLOCK ahead) before the switch: the one exception to "decisions depend only on the
  reference and the cuts", near a limit only; the guard can then take over from a state
  that passed only the exact check (it brakes at a, and stops before the limit where the
  old plan braked no more abruptly than that ramp). At a 100 Hz period the trapezoid
  tolerance (POSITION_TOLERANCE_RAD, not scaled with the period) still guards some smooth
  plans whose limit-aware spline bends hard onto a limit (1.3-2.2e-4 rad per 10 ms step):
  they count as invalid (test_guard filters them).
- A limit tightened within a moving joint's stopping distance (F4: a URDF's limits at
  runtime, a re-tune). The output was clipped to the new limit at once: the position frozen
  on it while the velocity still read up to 1.8 rad/s for 17-39 ticks (residual 2-4.8e-3
  rad, 13-38 x a in the positions' second differences). Such a joint is no longer clipped
  while it cannot stop before the limit (``_stop_room``: ``braking_travel`` with the
  guarding law's allowance, at each segment start); it brakes at a until it turns (the law
  alone eased off near the limit: -12 of -30 rad/s^2, 7 % farther than braking at a), and
  comes back in within the rate limits like an output that starts outside. **The effective
  limit meanwhile** is where that braking stops the joint: at most its stopping distance at
  the change (``stopping_distance``) past its position then, so past the new limit by that
  minus the room it had; the new limit is the target (the reference is clipped to it) from
  the change on, and clips the joint again from the first segment start where it is inside
  and can stop. Each such change counts in ``limit_overruns`` (PlanFollower
  ``num_limit_overruns``, the interpolator's ``limit_overruns``, a warning). Measured on the
  review's cases (1.8 -> 2 rad/s, limit 1-80 mm ahead): residual <= 1.4e-5 rad, second
  differences <= 1.00 a, no tick clipped while moving, past the limit by 17-96 mm, back on
  it after about 0.3 s.
- Cost of both (benchmarks/bench_guard.py, no position limits, 10 runs of --repeats 3,
  old and new trees alternated and in both orders, loaded 2-core machine, load 3-5, the
  mutation run paused): every scenario's output identical; median CPU per guarded sample
  194-354 us against 194-291 (typically +2-5 %), per unguarded sample 3.7-7.8 against
  3.5-7.3 us (+0.2 us, on a path whose code did not change). A valid 7-joint plan with
  position limits, resting 0.05 mm from them or 20 mm away (6 runs each, alternated): p50
  10.5-11.3 us per sample against 10.1-10.9; p99 250-2840 us both, too noisy under that
  load to compare.

With no acceleration limit configured, a valid plan is followed at its own acceleration and
only continuity is checked; ``default_acceleration_rad_s2`` (DEFAULT_ACCELERATION_RAD_S2) is
what the guarding law then uses to catch up after a discontinuity. With no velocity limit,
velocity is not bounded (a valid chunk is followed at its own speed).

DECISION, own law vs ruckig (benchmarks/bench_guard.py, 7 joints, 2 rad/s, 20 rad/s^2, one
run on the loaded 2-core machine, ratios side by side): ruckig 0.19.4 (``pip install
ruckig``, installed into the shared venv for this measurement only), re-planned at every cut
from the output's state to the reference's at the segment's end (``Synchronization.No``) in
the same schedule:

=================  ===================================  ===================================
scenario           own law                              ruckig, jerk 4000 / 16000 rad/s^3
=================  ===================================  ===================================
outlier 0.3 rad    back on the plan after 353 ms,       not back after 2.4 s (chasing the
                   lag max 286 mrad, RMS 81             moving reference: each time-optimal
                                                        plan ends after its cut); 16-17
                                                        target states refused
plan 4x too fast   back after 328 ms, lag max 15 mrad   not back after 3.0 s, lag max 82-87
reset at 1 rad/s   back after 115 ms, lag max 2.7 mrad  back after 48-53 ms, lag 2.6-3.3
0.05 rad step      back after 235 ms, lag RMS 19 mrad   back after 93-95 ms, lag RMS 30
qdd step per tick  33.6 rad/s^2 (linear ramp, <= 2a)    10 (jerk 4000) / 35-40 (16000)
CPU per guarded    144-351 us (three runs)              45-102 us
CPU unguarded      2.6-10 us (the same schedule: the reference and a comparison)
=================  ===================================  ===================================

Cost on a valid plan (7 joints, one follower.sample per tick, side by side in one process on
the loaded 2-core machine, 3 x 3000 ticks): p50 5.4-5.8 us against 4.4 us without the guard;
every CHECK_BLOCK-th tick checks the next block (one reference_many of 16 times and
step_is_valid: 0.2-0.55 ms there under that load), so the mean is 35-55 us against 13-16 us
and p99 155-230 us. Checking a new plan's blocks when its switch is prepared, off the 400 Hz
thread, would take that out of the loop (not done yet).

The own law is kept: it returns to the plan in every scenario (ruckig does not on a moving
reference without a predicted target), needs no dependency, and holds the limits by
construction; ruckig's advantages (a real jerk limit, 2-3x less CPU while guarding, faster
return after steps) matter only while a fault lasts, which the unguarded cost (identical)
does not. CPU while guarding is high for numpy on 7-element vectors but well inside a
2.5 ms tick.
"""

import bisect
import math

import numpy as np

# Trapezoid-rule residual of a step that counts as continuous: q1 - q0 - (qd0 + qd1) h / 2. A
# quintic's is h^3 / 12 x its jerk: measured up to 3e-5 rad at 400 Hz ticks and 5.9e-5 over
# a 2.47 ms cut on the connecting segments of plan switches (test_interpolator_lead, qdd
# 114 rad/s^2 there); the campaign's jump threshold.
POSITION_TOLERANCE_RAD = 1e-4
# The same for velocity (qd1 - qd0 - (qdd0 + qdd1) h / 2): a quintic's jerk steps at its knots
# (C2), about h^2 / 8 x the step; a normal stream changes qd by < 0.05 rad/s per tick.
VELOCITY_TOLERANCE_RAD_S = 0.05
# Limits hold to this relative rounding (a spline at exactly the limit).
LIMIT_TOLERANCE = 1e-9
# Back on the reference when the output is this close to it (the remaining step is a jump).
RETURN_POSITION_RAD = 1e-7
RETURN_VELOCITY_FRACTION = 0.01
RETURN_ACCELERATION_FRACTION = 0.1
# The braking curve uses this fraction of the acceleration: the rest follows the reference.
BRAKING_FRACTION = 0.5
# The braking curve's linear part near the target: its time constant in segments.
SETTLING_PERIODS = 4.0
# Inactive runs are checked this many grid points at a time.
CHECK_BLOCK = 16
# With no acceleration limit configured, the guarding law (only while it guards) catches up at
# this (transition_max_acceleration_rad_s2's default): its own velocity residual across a
# tick stays below a h / 4 (0.031 rad/s) < VELOCITY_TOLERANCE_RAD_S.
DEFAULT_ACCELERATION_RAD_S2 = 50.0
# Decided segments are kept this long after the last sample (then dropped).
KEEP_S = 0.5
# Cuts closer than this are one cut (float rounding of grid times).
_SAME_TIME_S = 1e-9
# A schedule starts at most this many periods before the first time sampled after a restart
# (a reset far from the first sample: decided from there, its segments cost without end).
START_PERIODS = 8

# A plan's state that only the exact stopping check passes is the plan's if the plan reaches,
# within this many cuts by valid steps, a state that passes the bound (see _stoppable).
LOOKAHEAD_POINTS = 64

# Bisection steps for the largest end acceleration that can still stop before a limit
# (2 a / 2^16: 6e-4 rad/s^2 at 20 rad/s^2).
BISECTIONS = 16

# The guarding law's end state may need this much more room to stop than it has (the position
# clip takes what it leaves past the limit): near rest on a limit the bound alone is
# unstable (a 10 um, +-10 rad/s^2 limit cycle growing from rounding), the deadbeat law settles.
STOP_ALLOWANCE_RAD = 1e-5
# ... and at least this times a h^2 for the segment's reach h: at a 100 Hz period the
# bounded end acceleration chattered at +-a in a range narrower than ~0.1 mm (lower = upper:
# a locked joint; review2 F1); 0.08 a h^2 is STOP_ALLOWANCE_RAD at 400 Hz and 20 rad/s^2.
ALLOWANCE_PER_A_H2 = 0.08

REFERENCE, GUARDING = 0, 1


def _same_time(t: float) -> float:
    """Return how close to t a time is the same instant: _SAME_TIME_S or a few ulps of t."""
    return max(_SAME_TIME_S, 4.0 * math.ulp(t))


def _vector(value, num_joints: int, name: str) -> np.ndarray:
    """Return a (J,) positive float vector (inf: no limit) or raise ValueError."""
    array = np.array(np.inf if value is None else value, dtype=float).reshape(-1)
    if array.size == 1:
        array = np.full(num_joints, float(array[0]))
    if array.shape != (num_joints,) or np.any(np.isnan(array)) or np.any(array <= 0.0):
        raise ValueError(f'{name} must be {num_joints} positive numbers (inf: none), got '
                         f'{value}')
    return array


def stopping_distance(qd, qdd, h, acceleration):
    """
    Bound how far toward +q a state still moves when braking starts one segment of h late.

    Over that segment the acceleration goes linearly from ``qdd`` to -``acceleration`` (the
    guard's ramp), then stays there until the velocity is 0. The first segment's travel is
    bounded by its peak velocity (qd + qdd^2 h / 2 (qdd + a) while qdd > 0) x h, so the bound
    grows with h (a shorter segment before a plan switch never needs more room). For -q,
    pass (-qd, -qdd). Arrays broadcast.
    """
    a = acceleration
    toward = np.maximum(qdd, 0.0)
    peak = qd + toward * toward * h / (2.0 * (toward + a))
    end = qd + 0.5 * (qdd - a) * h
    return np.maximum(peak, 0.0) * h + np.maximum(end, 0.0) ** 2 / (2.0 * a)


def braking_travel(qd, qdd, h, acceleration):
    """
    Return how far toward +q a state moves at most when braking starts one segment h late.

    The exact counterpart of ``stopping_distance``: the acceleration goes linearly from
    ``qdd`` to -``acceleration`` over h (the guard's ramp), then stays there; the result is
    the largest position reached from the state's (>= 0). For -q, pass (-qd, -qdd). Arrays
    broadcast.
    """
    a = acceleration
    qd, qdd = np.broadcast_arrays(np.asarray(qd, dtype=float), np.asarray(qdd, dtype=float))
    h = np.broadcast_to(np.asarray(h, dtype=float), qd.shape)
    # Over the ramp v(tau) = qd + qdd tau - k tau^2, k = (a + qdd) / 2h.
    k = (a + qdd) / (2.0 * h)
    end_qd = qd + qdd * h - k * h * h
    end_q = h * (qd + h * (0.5 * qdd - k * h / 3.0))
    after_ramp = end_q + np.maximum(end_qd, 0.0) ** 2 / (2.0 * a)
    # Where v turns negative inside the ramp: its last root there (the larger one for k > 0,
    # the only one for k <= 0 with qd > 0), where the position peaks.
    with np.errstate(invalid='ignore', divide='ignore'):
        root = np.where(np.abs(k) > 1e-300,
                        (qdd + np.sqrt(np.maximum(qdd * qdd + 4.0 * k * qd, 0.0)))
                        / (2.0 * np.where(np.abs(k) > 1e-300, k, 1.0)),
                        np.where(qdd < 0.0, -qd / np.where(qdd < 0.0, qdd, -1.0), h))
    root = np.where(k < 0.0, (qdd - np.sqrt(np.maximum(qdd * qdd + 4.0 * k * qd, 0.0)))
                    / (2.0 * np.where(k < 0.0, k, 1.0)), root)
    root = np.clip(np.nan_to_num(root, nan=0.0), 0.0, h)
    inside = h * 0.0 + root * (qd + root * (0.5 * qdd - k * root / 3.0))
    peak = np.where(end_qd > 0.0, after_ramp, inside)
    return np.maximum(peak, 0.0)


def _room_to_stop(q, qd, qdd, h, acceleration, lower, upper, checked=None, allowance=0.0,
                  margin=True):
    """
    Tell (up, down) where a state can still stop before its limits with braking one h late.

    A margin of one more segment at the current speed keeps room for the last ticks, which
    the deadbeat law closes onto the limit (the guarding law's own states). ``checked``: (up,
    down) sides to check; None: the sides the state is inside of (beyond a limit the guard
    brings it back in from there). ``allowance``: how much further than the room the state
    may still need (rad). ``margin`` False (a plan's states): no margin, and where the bound
    (``stopping_distance``) fails the exact ``braking_travel`` decides (the bound alone
    guarded valid plans coming to rest within 0.1 mm of a limit, review2 F5).
    """
    up_room = upper - q
    down_room = q - lower
    if checked is None:
        checked = (up_room >= 0.0, down_room >= 0.0)
    extra = h if margin else 0.0
    up = stopping_distance(qd, qdd, h, acceleration) + np.maximum(qd, 0.0) * extra
    down = stopping_distance(-qd, -qdd, h, acceleration) + np.maximum(-qd, 0.0) * extra
    slack = 1.0 + LIMIT_TOLERANCE
    up_ok = ~checked[0] | (up <= up_room * slack + 1e-12 + allowance)
    down_ok = ~checked[1] | (down <= down_room * slack + 1e-12 + allowance)
    if not margin and not (np.all(up_ok) and np.all(down_ok)):
        # The bound is cheap and holds on almost every state; the exact travel (>= 0, at
        # most the bound) only where it fails, i.e. near a limit.
        up_ok = up_ok | (braking_travel(qd, qdd, h, acceleration)
                         <= up_room * slack + 1e-12 + allowance)
        down_ok = down_ok | (braking_travel(-qd, -qdd, h, acceleration)
                             <= down_room * slack + 1e-12 + allowance)
    return up_ok, down_ok


def _fits(q, qd, qdd, u, h, reach, a, limit, allowance=STOP_ALLOWANCE_RAD) -> bool:
    """Scalar _room_to_stop toward +q for the end of a segment ending at qdd u (see track)."""
    end_q = q + h * (qd + h * (qdd / 3.0 + u / 6.0))
    end_qd = qd + 0.5 * (qdd + u) * h
    toward = max(u, 0.0)
    peak = end_qd + toward * toward * reach / (2.0 * (toward + a))
    stop = end_qd + 0.5 * (u - a) * reach
    need = max(peak, 0.0) * reach + max(stop, 0.0) ** 2 / (2.0 * a) + max(end_qd, 0.0) * reach
    return need <= (limit - end_q) * (1.0 + LIMIT_TOLERANCE) + 1e-12 + allowance


def step_is_valid(start, end, duration_s, velocity, acceleration, lower=None, upper=None,
                  braking=None, period_s=0.0) -> np.ndarray:
    """
    Tell for each pair of states whether going from ``start`` to ``end`` is a valid step.

    ``start`` and ``end`` are (q, qd, qdd) tuples of (K, J) arrays, ``duration_s`` (K,) or a
    float; ``velocity`` / ``acceleration`` (J,) limits (inf: none). ``braking`` (J,) (with
    finite ``lower`` / ``upper``): the state at ``end`` must be able to stop before a limit
    with that deceleration. ``period_s``: the state at ``end`` keeps room for half a period
    of its acceleration toward the velocity limit (what the next segment may add before its
    acceleration turns: the guarding law's invariant, and a plan peaking between two cuts).
    Returns a (K,) bool array.
    """
    q0, qd0, qdd0 = start
    q1, qd1, qdd1 = end
    h = np.reshape(np.asarray(duration_s, dtype=float), (-1, 1))
    dv = qd1 - qd0
    ok = np.abs(q1 - q0 - 0.5 * (qd0 + qd1) * h) <= POSITION_TOLERANCE_RAD
    ok &= np.abs(dv - 0.5 * (qdd0 + qdd1) * h) <= VELOCITY_TOLERANCE_RAD_S
    slack = 1.0 + LIMIT_TOLERANCE
    ok &= np.abs(qd1) + np.maximum(qdd1 * np.sign(qd1), 0.0) * (0.5 * period_s) <= (
        velocity * slack)
    ok &= np.abs(qdd1) <= acceleration * slack
    ok &= np.abs(dv) <= acceleration * h * slack + 1e-12
    if braking is not None and lower is not None:
        # The end state can still stop before a limit (where inside) if the next segment,
        # at most a period long, turns its acceleration to braking (stopping_distance).
        reach = np.maximum(h, period_s)
        up_ok, down_ok = _room_to_stop(q1, qd1, qdd1, reach, braking, lower, upper)
        ok &= up_ok & down_ok
    return np.all(ok, axis=1)


class RateGuard:
    """
    Keeps sampled (q, qd, qdd) within velocity / acceleration limits and continuous.

    ``reference(t)`` returns the plan's (q, qd, qdd) at t ((J,) arrays), ``reference_many``
    the same at (K,) times as (K, J) arrays; both must be pure functions of t (between
    ``split`` calls). See the module docstring.
    """

    def __init__(self, num_joints: int, period_s: float, reference, reference_many, *,
                 velocity_limit_rad_s=None, acceleration_limit_rad_s2=None,
                 default_acceleration_rad_s2=DEFAULT_ACCELERATION_RAD_S2,
                 lower_limits=None, upper_limits=None):
        """Create a guard; ``restart`` gives it its first time (see the class docstring)."""
        self._num_joints = int(num_joints)
        period_s = float(period_s)
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f'period_s must be finite and > 0, got {period_s}')
        self._period_s = period_s
        self._reference = reference
        self._reference_many = reference_many
        self.activations = 0
        self.guarded_samples = 0
        # Limit changes (split with the output's state) that put a joint's output outside
        # them or within its stopping distance of one.
        self.limit_overruns = 0
        self.set_limits(velocity_limit_rad_s, acceleration_limit_rad_s2,
                        default_acceleration_rad_s2, lower_limits, upper_limits)
        self._clear()

    def set_limits(self, velocity_limit_rad_s=None, acceleration_limit_rad_s2=None,
                   default_acceleration_rad_s2=DEFAULT_ACCELERATION_RAD_S2,
                   lower_limits=None, upper_limits=None) -> None:
        """Set the limits (None: not configured); decisions already made are kept."""
        j = self._num_joints
        self.velocity_limits = velocity_limit_rad_s
        self.configured_acceleration = acceleration_limit_rad_s2
        self.default_acceleration = default_acceleration_rad_s2
        self._velocity = _vector(velocity_limit_rad_s, j, 'velocity_limit_rad_s')
        self._acceleration = _vector(acceleration_limit_rad_s2, j, 'acceleration_limit_rad_s2')
        # The guarding law needs a finite acceleration: without a limit the default (only
        # while it guards; a valid plan is followed at its own acceleration).
        default = _vector(default_acceleration_rad_s2, j, 'default_acceleration_rad_s2')
        self._tracking_acceleration = np.where(np.isfinite(self._acceleration),
                                               self._acceleration, default)
        configured = acceleration_limit_rad_s2 is not None
        lower = np.full(j, -np.inf) if lower_limits is None else np.array(
            lower_limits, dtype=float).reshape(j)
        upper = np.full(j, np.inf) if upper_limits is None else np.array(
            upper_limits, dtype=float).reshape(j)
        self._lower, self._upper = lower, upper
        self._position_limited = bool(np.any(np.isfinite(lower) | np.isfinite(upper)))
        bounded = configured and self._position_limited
        self._braking = self._acceleration if bounded else None

    # ------------------------------------------------------------------ schedule
    def _clear(self) -> None:
        # Decided segments: start times, kinds, and for GUARDING ones the state at the start
        # (3, J) and the acceleration (J,). The schedule is decided up to _end_s, where the
        # output arrives with _end_state (the reference's there if the last is REFERENCE).
        self._starts: list = []
        self._kinds: list = []
        self._states: list = []
        self._controls: list = []
        # For GUARDING segments: (J,) bool, where the output is clipped to the position
        # limits; _end_clip is the same carried to the next segment (None: from the state).
        self._clips: list = []
        self._end_clip = None
        self._end_s = None
        self._end_state = None
        self._restart_request = None   # (t, state) of a restart not sampled yet
        # Begun by a window before any tick: (restart request, cuts, activations) to begin
        # again from at the first tick (see _begin).
        self._provisional = None
        self._cuts: list = []          # plan switch times after _end_s, sorted
        self._committed_s = -math.inf
        self._last_output = None
        self._pending_kind = REFERENCE

    def restart(self, t: float, state=None) -> None:
        """
        Start a new schedule at time t (a reset: the reference's times changed).

        ``state`` (q, qd, qdd): where the output is (it continues from there within the
        limits); None: from the reference at t. The schedule begins at the first sample: at
        t, but at most ``START_PERIODS`` before that sample and never after it.
        """
        self._clear()
        state = None if state is None else tuple(np.array(x, dtype=float) for x in state)
        self._restart_request = (float(t), state)

    def _begin(self, first_s: float, commit: bool = True) -> None:
        """
        Begin the schedule requested by ``restart`` (or at first_s) for a first sample.

        Begun by a sample sent ahead (``commit`` False), it is provisional: the first tick
        begins it again from the same request, so the ticks do not depend on whether a
        window came first (begun at a window point 0.1 s ahead, the schedule started at
        0.08 s and the first tick, at 2.5 ms, jumped 0.123 rad from the hold; review G3).
        """
        if not commit:
            self._provisional = (self._restart_request, list(self._cuts), self.activations)
        t, state = self._restart_request or (first_s, None)
        self._restart_request = None
        t = min(max(t, first_s - START_PERIODS * self._period_s), first_s)
        self._end_s = t
        self._end_clip = None
        if state is None:
            self._end_state = tuple(np.array(x, dtype=float) for x in self._reference(t))
            self._pending_kind = REFERENCE
        else:
            self._end_state = state
            self._pending_kind = GUARDING

    def forget(self) -> None:
        """Drop the schedule; the next sample starts from the reference there."""
        self._clear()

    @property
    def committed_s(self) -> float:
        """Return the latest committed sample time (-inf before any)."""
        return self._committed_s

    @property
    def started(self) -> bool:
        """Whether ``restart`` (or a sample) gave the guard a time."""
        return self._end_s is not None or self._restart_request is not None

    def last_output(self):
        """Return the last committed (q, qd, qdd), or None."""
        return self._last_output

    def continued_state(self):
        """
        Return the (q, qd, qdd) the output goes on from: the last output, else a restart's.

        A restart not sampled yet keeps the state it was given: a second restart before the
        next sample (a clock jump's hold anchored again at the first tick after it) continues
        from there too, not from the reference (the command stopped dead in one tick).
        """
        if self._last_output is None and self._restart_request is not None:
            return self._restart_request[1]
        return self._last_output

    def split(self, t: float, state=None) -> None:
        """
        Re-decide what follows t: the reference changes from there on (a plan switch).

        What was decided before t stays (the caller never sampled past its switch time).
        ``state``: the output at t before the change (``sample(t, commit=False)``), for a
        change that also alters the reference before t (new position limits): the output
        goes on from there, not from the new reference (a limit tightened under the output
        moved it onto the limit in one tick).
        """
        t = float(t)
        if self._end_s is None:
            if self._restart_request is not None:
                bisect.insort(self._cuts, t)     # begun later: cuts before its start drop
            return
        if self._provisional is not None:
            if state is None:
                bisect.insort(self._provisional[1], t)
            else:
                self._provisional = None         # a limit change: from the window's output
        given = state
        if t >= self._end_s - _same_time(t) and given is None:
            bisect.insort(self._cuts, t)
            return
        if t >= self._end_s - _same_time(t):
            # Not decided that far yet: decide up to t under the old reference first.
            self._decide_until(t)
        index = max(bisect.bisect_right(self._starts, t) - 1, 0)
        kind = self._kinds[index]
        if self._starts[index] >= t - _same_time(t):
            # The cut is this segment's start: decide it again from its start state.
            state = (self._states[index] if kind == GUARDING
                     else tuple(np.array(x) for x in self._reference(self._starts[index])))
            clip = self._clips[index][0] if kind == GUARDING else None
            t = self._starts[index]
            self._truncate(index)
            self._pending_kind = kind
        else:
            state = self._output(index, t)
            # The clipped output: its regime follows from where it is (under new limits, a
            # joint now outside them comes back in from there).
            clip = None
            self._truncate(index + 1)
            self._pending_kind = kind
            if kind == REFERENCE:
                state = tuple(np.array(x) for x in self._reference(t))
        if given is not None:
            state, clip = tuple(np.array(x, dtype=float) for x in given), None
            self._pending_kind = GUARDING        # back on the reference at once if equal
            beyond = (state[0] < self._lower) | (state[0] > self._upper)
            up, down = self._stop_room(state, self._period_s)
            if np.any(beyond | ~(up & down)):
                # New limits the output cannot obey at once (tightened under it or within its
                # stopping distance): it comes back in within the rate limits.
                self.limit_overruns += 1
        self._end_s, self._end_state, self._end_clip = t, state, clip
        self._cuts = [c for c in self._cuts if c > t + _same_time(t)]

    def _truncate(self, index: int) -> None:
        """Drop the decided segments from ``index`` on."""
        del self._starts[index:], self._kinds[index:]
        del self._states[index:], self._controls[index:], self._clips[index:]

    def _next_cut(self, b: float) -> float:
        same = _same_time(b)
        grid = (math.floor(b / self._period_s + same / self._period_s) + 1) * (
            self._period_s)
        while self._cuts and self._cuts[0] <= b + same:
            self._cuts.pop(0)
        if self._cuts and self._cuts[0] < grid - same:
            return self._cuts[0]
        return grid

    def _append(self, start, kind, state=None, control=None, clip=None) -> None:
        if kind == REFERENCE and self._kinds and self._kinds[-1] == REFERENCE:
            return                       # one entry per run of reference segments
        self._starts.append(start)
        self._kinds.append(kind)
        self._states.append(state)
        self._controls.append(control)
        self._clips.append(clip)

    def _decide_until(self, t: float) -> None:
        """Decide segments until the one containing t is decided."""
        while self._end_s <= t + _same_time(t):
            if self._pending_kind == REFERENCE:
                self._decide_reference_run(t)
            else:
                self._decide_guarding()

    def _decide_reference_run(self, t: float) -> None:
        """From _end_s on the output is the reference: extend the run while it is valid."""
        b = self._end_s
        period = self._period_s
        count = max(CHECK_BLOCK, int(math.ceil((t - b) / period)) + 2)
        same = _same_time(b)
        # The next grid points (as _next_cut gives them), up to the first plan switch.
        first = math.floor(b / period + same / period) + 1
        ends = period * np.arange(first, first + count)
        cuts = self._cuts
        while cuts and cuts[0] <= b + same:
            cuts.pop(0)
        if cuts and cuts[0] < ends[-1] + same:
            index = int(np.searchsorted(ends, cuts[0] - same))
            if index < count and abs(ends[index] - cuts[0]) <= same:
                ends = ends[:index + 1]      # the switch is on a grid point: one cut
            else:
                ends = np.append(ends[:index], cuts[0])
        q, qd, qdd = self._reference_many(ends)
        start = self._end_state
        q0 = np.vstack([start[0][None], q[:-1]])
        qd0 = np.vstack([start[1][None], qd[:-1]])
        qdd0 = np.vstack([start[2][None], qdd[:-1]])
        durations = np.diff(np.concatenate([[b], ends]))
        valid = step_is_valid((q0, qd0, qdd0), (q, qd, qdd), durations, self._velocity,
                              self._acceleration, period_s=self._period_s)
        if self._braking is not None:
            valid = self._stoppable(valid, ends, (q, qd, qdd), durations)
        bad = int(np.argmin(valid)) if not valid.all() else valid.size
        if bad > 0:
            self._append(b, REFERENCE)
            self._end_s = float(ends[bad - 1])
            self._end_state = (q[bad - 1].copy(), qd[bad - 1].copy(), qdd[bad - 1].copy())
            self._end_clip = None
        if bad < valid.size:
            self._pending_kind = GUARDING
            self.activations += 1
            self._on_activation(self._end_s)

    def _stop_checks(self, state, durations):
        """Return the (K,) (bound, exact) stopping checks of the plan's states (see below)."""
        q, qd, qdd = state
        reach = np.maximum(durations, self._period_s)[:, None]
        up, down = _room_to_stop(q, qd, qdd, reach, self._braking, self._lower, self._upper)
        bound = np.all(up & down, axis=1)
        if bound.all():
            return bound, bound
        up, down = _room_to_stop(q, qd, qdd, reach, self._braking, self._lower, self._upper,
                                 margin=False)
        return bound, np.all(up & down, axis=1) | bound

    def _stoppable(self, steps, ends, state, durations):
        """
        Return which of the plan's K steps the guard may leave to the plan near a limit.

        A step is the plan's where it is valid (``steps``) and its end state passes the
        stopping bound (``_room_to_stop``, as the guarding law's own states: what the guard
        takes over from), or, where only the exact check (``braking_travel``) holds, where the
        plan itself goes on by valid steps of such states to one that passes the bound within
        ``LOOKAHEAD_POINTS`` (a plan coming to rest near a limit: it stops itself; review2
        F5). Then the guard takes over (at the first step that is not the plan's) only from a
        state that passes the bound, as before.
        """
        bound, exact = self._stop_checks(state, durations)
        valid = steps & bound
        if valid.all() or not np.any(steps & exact & ~bound):
            return valid
        more = self._lookahead_times(float(ends[-1]), LOOKAHEAD_POINTS)
        mq, mqd, mqdd = self._reference_many(more)
        q, qd, qdd = state
        mdur = np.diff(np.concatenate([[ends[-1]], more]))
        msteps = step_is_valid(
            (np.vstack([q[-1:], mq[:-1]]), np.vstack([qd[-1:], mqd[:-1]]),
             np.vstack([qdd[-1:], mqdd[:-1]])), (mq, mqd, mqdd), mdur, self._velocity,
            self._acceleration, period_s=self._period_s)
        mbound, mexact = self._stop_checks((mq, mqd, mqdd), mdur)
        all_steps = np.concatenate([steps, msteps])
        all_bound = np.concatenate([bound, mbound])
        all_exact = np.concatenate([exact, mexact])
        # Steps from each state to the nearest one that passes the bound, along the plan.
        distance = math.inf
        chained = np.zeros(all_steps.size, dtype=bool)
        for i in range(all_steps.size - 1, -1, -1):
            if all_bound[i]:
                distance = 0
            elif all_exact[i] and i + 1 < all_steps.size and all_steps[i + 1]:
                distance += 1
            else:
                distance = math.inf
            chained[i] = distance <= LOOKAHEAD_POINTS
        return steps & chained[:steps.size]

    def _lookahead_times(self, after: float, count: int) -> np.ndarray:
        """Return the next ``count`` cuts after ``after`` (grid points and plan switches)."""
        period = self._period_s
        same = _same_time(after)
        first = math.floor(after / period + same / period) + 1
        grid = period * np.arange(first, first + count)
        extra = [c for c in self._cuts if after + same < c < grid[-1] - same
                 and np.min(np.abs(grid - c)) > _same_time(c)]
        if not extra:
            return grid
        return np.sort(np.concatenate([grid, extra]))[:count]

    def _on_activation(self, t: float) -> None:
        """Tell the owner (a hook: a log line); called once per activation."""

    def _segment_ends(self):
        """Return (b, e, h, state, reference at b, reference at e) of the next segment."""
        b = self._end_s
        e = self._next_cut(b)
        start = tuple(np.asarray(x) for x in self._reference(b))
        end = tuple(np.asarray(x) for x in self._reference(e))
        return b, e, e - b, self._end_state, start, end

    def _rejoined(self, b, e, h, state, reference_start, reference_end) -> bool:
        """Make the segment the reference's if the output is back on a valid plan; tell."""
        rq, rqd, rqdd = reference_start
        a = self._tracking_acceleration
        close = (np.all(np.abs(state[0] - rq) <= RETURN_POSITION_RAD)
                 and np.all(np.abs(state[1] - rqd) <= RETURN_VELOCITY_FRACTION * a * h)
                 and np.all(np.abs(state[2] - rqdd) <= RETURN_ACCELERATION_FRACTION * a)
                 # The reference's own state there within the limits (the step below checks
                 # only its end): a rejoin sent a plan's 15.028 rad/s^2 against 15.
                 and np.all(np.abs(rqd) <= self._velocity * (1.0 + LIMIT_TOLERANCE))
                 and np.all(np.abs(rqdd) <= self._acceleration * (1.0 + LIMIT_TOLERANCE)))
        if not close or not step_is_valid(
                (rq[None], rqd[None], rqdd[None]), tuple(x[None] for x in reference_end), h,
                self._velocity, self._acceleration, self._lower, self._upper, self._braking,
                self._period_s)[0]:
            return False
        # Back on the plan: this segment is the reference's (decided here, so the run that
        # follows starts from a checked step).
        self._append(b, REFERENCE)
        self._end_s, self._end_state = e, reference_end
        self._end_clip = None
        self._pending_kind = REFERENCE
        return True

    def _decide_guarding(self) -> None:
        """Decide one segment from a state that is not (or no longer) the reference."""
        b, e, h, state, reference_start, reference_end = self._segment_ends()
        if self._rejoined(b, e, h, state, reference_start, reference_end):
            return
        # Position clip: what the braking leaves past a limit (measured: 24 urad at 1 rad/s
        # into one) is clipped, on joints whose chain of guarded segments was inside the
        # limits, and able to stop before them, at a segment start; one that starts outside
        # (the measured arm, a limit tightened at runtime under it) or inside a limit
        # tightened within its stopping distance (review2 F4: clipped, it stopped on the limit
        # in one tick at 1.8 rad/s) comes back in unclipped, and is clipped from the first
        # segment start where it is inside and can stop on. A band instead (clip where the
        # start was within 1 mm of the limit) stepped the output onto the limit by up to 1.8
        # mm in one tick.
        up, down = self._stop_room(state, h)
        if self._position_limited:
            inside = (state[0] >= self._lower) & (state[0] <= self._upper) & up & down
        else:
            inside = up                          # (all True: no limit to be outside of)
        clip = inside if self._end_clip is None else (self._end_clip | inside)
        u = self.track(state, reference_start, reference_end, h)
        # An unclipped joint moving toward a limit it cannot stop before (F4, or farther out
        # beyond one) brakes at a until it turns: the guarding law eased off near the limit
        # (to -12 of -30 rad/s^2 at 0.02 rad/s) and went 4 % farther than braking would.
        if self._position_limited and not (up.all() and down.all()):
            a = self._tracking_acceleration
            u = np.where(~clip & (state[1] > 0.0) & ~up, -a,
                         np.where(~clip & (state[1] < 0.0) & ~down, a, u))
        bounds = (clip, np.where(clip, self._lower, -np.inf), np.where(clip, self._upper, np.inf))
        self._append(b, GUARDING, state, (u - state[2]) / h, bounds)
        self._end_s = e
        self._end_state = self._cubic(state, (u - state[2]) / h, h)
        self._end_clip = clip

    def _stop_room(self, state, h: float):
        """
        Return (J,) (up, down): where braking from the next segment on stops before a limit.

        Exact (``braking_travel``) with the guarding law's allowance, on both sides: beyond
        a limit, moving farther out, a side fails.
        """
        every = np.ones(self._num_joints, dtype=bool)
        if not self._position_limited:
            return every, every
        a = self._tracking_acceleration
        reach = max(h, self._period_s)
        allowance = np.maximum(STOP_ALLOWANCE_RAD, ALLOWANCE_PER_A_H2 * a * reach * reach)
        return _room_to_stop(state[0], state[1], state[2], reach, a, self._lower, self._upper,
                             (every, every), allowance, margin=False)

    def track(self, state, reference_start, reference_end, h: float) -> np.ndarray:
        """
        Return the guarding segment's end acceleration (J,) for a segment of h from ``state``.

        The acceleration goes linearly from the state's to this over the segment (q cubic):
        continuous, and a change of sign inside a tick breaks the trapezoid consistency of q
        by at most h^2 / 12 x the change (2.6e-5 rad for 2 x 100 rad/s^2 at 400 Hz).
        """
        q, qd, qdd = state
        a = self._tracking_acceleration
        v = self._velocity
        lower, upper = self._lower, self._upper
        target_q = np.clip(reference_start[0], lower, upper)
        end_q = np.clip(reference_end[0], lower, upper)
        # Where the reference is beyond a limit the target is to rest on it.
        target_qd = np.where(target_q == reference_start[0],
                             np.clip(reference_start[1], -v, v), 0.0)
        end_qd = np.where(end_q == reference_end[0], np.clip(reference_end[1], -v, v), 0.0)
        feed = np.clip((end_qd - target_qd) / h, -a, a)
        # The reference's deviation from constant acceleration over the segment.
        d = 0.5 * (end_qd - target_qd) * h - (end_q - target_q - target_qd * h)
        # The second-order law gives the mean acceleration over the segment: two-step deadbeat
        # on the error where that is within reach, else the braking curve.
        error = q - target_q
        error_rate = qd - target_qd
        deadbeat = feed - (error + 1.5 * error_rate * h + 2.0 * d) / (h * h)
        following = np.abs(error_rate + (deadbeat - feed) * h) / h
        linear = (np.abs(deadbeat) <= a) & (following <= a)
        # Near the target the curve turns linear (time constant SETTLING_PERIODS x h) and the
        # velocity error is closed over two segments: with the acceleration's one-segment
        # ramp the plain curve and a one-step velocity loop chattered around a target at rest
        # (+-30 rad/s^2, 0.2 mrad off, for seconds).
        wanted = -np.sign(error) * np.minimum(
            np.sqrt(2.0 * BRAKING_FRACTION * a * np.abs(error)),
            np.abs(error) / (SETTLING_PERIODS * h))
        braking = feed + (wanted - error_rate) / (2.0 * h)
        mean = np.clip(np.where(linear, deadbeat, braking), -a, a)
        # The end acceleration that gives that mean over the segment.
        u = np.clip(2.0 * mean - qdd, -a, a)
        # Velocity within its limit inside the segment: the end state keeps room for its own
        # acceleration to come back to 0 within the next segment, at most a period long
        # (qd + max(qdd, 0) period / 2 <= v, and mirrored; with this segment's length a
        # short segment before a switch let the next one pass the limit by 0.05 %).
        reach = 0.5 * (h + self._period_s)
        high = np.where((v - qd - 0.5 * qdd * h) >= 0.0, (v - qd - 0.5 * qdd * h) / reach,
                        np.minimum(0.0, 2.0 * (v - qd) / h - qdd))
        low = np.where((-v - qd - 0.5 * qdd * h) <= 0.0, (-v - qd - 0.5 * qdd * h) / reach,
                       np.maximum(0.0, 2.0 * (-v - qd) / h - qdd))
        high = np.minimum(high, a)
        low = np.maximum(low, -a)
        u = np.where(low <= high, np.clip(u, low, high), np.where(qd > 0.0, -a, a))
        # Toward a position limit: the end state this would reach must still be able to stop
        # (braking from the next segment on, at most a period long), as step_is_valid asks
        # of the reference: the start state could (the invariant), so braking now always
        # can. Where it could not, the end acceleration is bounded to the largest that still
        # can (the room needed grows with it: bisection per joint), not set to full braking
        # (see the module docstring). Sides the start is beyond are not checked.
        reach = max(h, self._period_s)
        allowance = np.maximum(STOP_ALLOWANCE_RAD, ALLOWANCE_PER_A_H2 * a * reach * reach)
        end_q, end_qd, _ = self._cubic(state, (u - qdd) / h, h)
        up_ok, down_ok = _room_to_stop(end_q, end_qd, u, reach, a, lower, upper,
                                       (q <= upper, q >= lower), allowance)
        for j in np.flatnonzero(~(up_ok & down_ok)):
            # Mirrored for the lower limit: the bound is then on -u.
            sign = 1.0 if not up_ok[j] else -1.0
            limit = float(upper[j] if sign > 0.0 else -lower[j])
            args = (sign * float(q[j]), sign * float(qd[j]), sign * float(qdd[j]))
            aj = float(a[j])
            low_u, high_u = -aj, sign * float(u[j])
            for _ in range(BISECTIONS):
                mid = 0.5 * (low_u + high_u)
                if _fits(*args, mid, h, reach, aj, limit, float(allowance[j])):
                    low_u = mid
                else:
                    high_u = mid
            u[j] = sign * low_u
        return u

    # ------------------------------------------------------------------ sampling
    def _output(self, index: int, t: float):
        start = self._starts[index]
        # A time within rounding of a segment's start is its start (see _index): a window
        # point and a tick at the same instant, computed two ways, get the same value. (Not
        # the first entry's: a valid plan's one reference run is sampled as it is.)
        snap = index > 0 and t - start <= _same_time(t)
        if self._kinds[index] == REFERENCE:
            return self._reference(start if snap else t)
        state = self._states[index]
        # Before the schedule's start (a sample before a restart): its start state.
        tau = 0.0 if snap or t < start else t - start
        q, qd, qdd = self._cubic(state, self._controls[index], tau)
        _, lower, upper = self._clips[index]
        return np.clip(q, lower, upper), qd, qdd

    @staticmethod
    def _cubic(state, jerk, tau):
        """Return the state reached from ``state`` after tau at a constant jerk."""
        q, qd, qdd = state
        return (q + tau * (qd + tau * (0.5 * qdd + tau * jerk / 6.0)),
                qd + tau * (qdd + 0.5 * tau * jerk), qdd + tau * jerk)

    def _index(self, t: float) -> int:
        # A time within rounding before a cut belongs to the segment after it.
        t = t + _same_time(t)
        if t >= self._starts[-1]:
            return len(self._starts) - 1
        return max(bisect.bisect_right(self._starts, t) - 1, 0)

    def sample(self, t: float, commit: bool = True):
        """
        Return the guarded (q, qd, qdd) at t.

        ``commit``: t is a sample that was sent now (a tick): earlier decisions may be
        dropped. Samples sent ahead (windows) pass False.
        """
        t = float(t)
        if commit and self._provisional is not None:
            self._forget_provisional()
        elif not commit:
            self._reopen_provisional(t)
        if self._end_s is None:
            self._begin(t, commit)
        self._decide_until(t)
        index = self._index(t)
        result = self._output(index, t)
        if commit:
            guarded = self._kinds[index] == GUARDING
            self.guarded_samples += guarded
            self._last_output = result
            if t > self._committed_s:
                self._committed_s = t
                if index > 64:
                    # Segments that ended KEEP_S before this sample will not be sampled again
                    # (a window's first point lies up to its spacing before the tick).
                    keep = bisect.bisect_right(self._starts, t - KEEP_S) - 1
                    if keep > 0:
                        del self._starts[:keep], self._kinds[:keep]
                        del self._states[:keep], self._controls[:keep], self._clips[:keep]
        return result

    def _forget_provisional(self) -> None:
        """Drop a provisional schedule: begin again from its restart request and cuts."""
        request, cuts, activations = self._provisional
        self._clear()
        self._restart_request, self._cuts = request, list(cuts)
        self.activations = activations   # (the owner counted the window's already)

    def _reopen_provisional(self, earliest: float) -> None:
        """
        Begin a provisional schedule again if a window reaches before its start.

        A window at 0.1 s began it at 0.08 s; after a plan switch a window at 0.05 s found
        no segment before that start (IndexError in _index, review F3).
        """
        if self._provisional is None or self._end_s is None:
            return
        begun = self._starts[0] if self._starts else self._end_s
        if earliest < begun - _same_time(earliest):
            self._forget_provisional()
            self._begin(earliest, commit=False)

    def sample_many(self, times):
        """Return the guarded (q, qd, qdd) at each of the (K,) times as (K, J) arrays."""
        times = np.asarray(times, dtype=float).reshape(-1)
        earliest = float(times.min())
        self._reopen_provisional(earliest)
        if self._end_s is None:
            self._begin(earliest, commit=False)
        self._decide_until(float(times.max()))
        first, last = self._index(earliest), self._index(float(times.max()))
        if (first == last and self._kinds[first] == REFERENCE
                and (first == 0 or earliest - self._starts[first] > _same_time(earliest))):
            return self._reference_many(times)
        q = np.empty((times.size, self._num_joints))
        qd = np.empty_like(q)
        qdd = np.empty_like(q)
        for row, t in enumerate(times):
            q[row], qd[row], qdd[row] = self._output(self._index(float(t)), float(t))
        return q, qd, qdd

    @property
    def active(self) -> bool:
        """Whether the segment of the last committed sample was guarded."""
        if not self._starts:
            return False
        return self._kinds[self._index(self._committed_s)] == GUARDING
