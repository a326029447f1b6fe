"""
C2 quintic Hermite splines through uniformly sampled plans, with C2 starts from a given state.

A plan is sampled at ``t0 + i * dt``. Every knot gets a position, velocity and acceleration
(central differences inside, one-sided second-order formulas at the ends, rest at a held end),
and each segment is the unique quintic matching both ends' (p, v, a). The spline is therefore C2
by construction, exact at the knots and local: segment ``[t_i, t_i+1]`` depends on
``p[i-2..i+3]`` only (five-point knot derivatives), so two plans that agree on the samples
around a time produce the same segments there.

Limits (``lower``/``upper`` on ``through_samples`` and ``from_state``, passed by the follower):
a quintic through knots inside the limits can still pass them between knots (measured before:
2e-5 rad on a clean chunk reaching a limit, up to 1.6e-2 rad on random plans clipped to their
limits with 0-5 mrad noise), and the follower's clamp then stopped the joint in one tick.
``limit_knot_derivatives`` limits the velocity and acceleration of the knots near a limit by a
per-knot condition that provably keeps both adjoining segments inside (its docstring has the
proof), so it needs no iteration and keeps the support above. Knots that meet the condition
(room to the limit at least 0.4 h |v| plus h^2 / 20 times any acceleration toward it) keep
their values bit for bit; with None (the default) nothing changes. Measured on the same
random plans: at most 1.1e-16 rad past a limit (rounding), C2 at the knots to 1e-9 relative.
Cost on a 50x7 plan: ``through_samples`` +25-75 % (about 0.1-0.3 ms on the loaded 2-core
machine), once per plan.
``from_state`` also checks its leading segment (65 points) and limits its end knot further only
if that segment leaves the limits; a start state heading out of them is not changed (C2), so
there the follower's guard remains the last resort.

Switches (``from_state`` with ``smooth_knots``): the follower starts a new spline from the
running one's state and lets the knots right after it take the velocity and acceleration of
least jerk (one small linear solve, ``minimum_jerk_knot_derivatives``) instead of the
five-point values, so the connection does not have to bend within a fraction of a step from a
state aimed at the old plan's samples to derivatives aimed at the new plan's; positions stay
exact at every knot. Measured alternatives: core/follower.py.

Steps (``shape_preserving_knot_derivatives``): five-point derivatives across a step ring (a
gripper step 0 -> 0.04 gave -0.0041 ... 0.0441 rad at 400 Hz; a pulse, a plateau beside a
step likewise). Where a segment passes its two end samples' range and the samples around it
are rough (fourth difference > 1.8 x the nearby second differences) and monotone or with an
exact plateau, both its knots are projected onto a region that provably keeps every segment
between its end samples (v = 0 at extrema and plateaus, |v| <= 2 x the smaller secant, the
acceleration bounded by 8 |v| and 3 x the secants; the cubic's Fritsch-Carlson cap of 3 is
too much for a quintic). Decided by measurement:
- Smooth data keeps the five-point values bit for bit: sinusoids up to 3 Hz at 30 Hz and
  the synthetic task motions at 30 and 50 Hz (20 streams, 0 knots changed), so the support,
  the frozen-window and C2-switch invariants and the 400 Hz jerk are those of before
  (bench_motion --quick, LiPo + quintic RMS jerk 30.65 rad/s^3 before and after, every
  motion metric identical). At 10 Hz 1.2 % of the synthetic knots are shaped: a 0.3 s
  gripper move is 3 samples there, a step. A step's support grows by the shaped knots only.
- Gating by overshoot size cannot tell a step from smooth data: the segment two before a
  step rings by 1.5 % of it, a hold-to-reach start of the synthetic motions by up to 1.9 %
  (4.5 % at 10 Hz). Roughness can: sinusoids (omega dt)^2 (0.18 at 2 Hz), rate-limited starts
  and velocity kinks about 1, the synthetic motions at most 1.62, steps and pulses 2-3.
  Three-sample ramps (0, 0.01, 0.03, 0.04) look like a rate-limited start and are left alone;
  holding a plateau knot's acceleration at 0 broke the bypass rate limits (13 vs 10 rad/s^2),
  so a plateau knot may curve toward its other neighbour (within the samples around it).
- Limits compose: the knots are shaped, limited, then shaped again (that only moves v and a
  toward 0, which keeps the limit condition).
- Cost on a 50x7 plan (loaded 2-core machine, same run): ``knot_derivatives`` about 90 ->
  440 us on smooth data (the roughness test, and the end segments, which the straight
  continuation makes candidates, are checked), about 0.1 -> 1.0 ms with a gripper step;
  ``through_samples`` 2.0x (smooth) and 2.8x (step), 0.3-0.9 ms more per plan.
"""

import functools
import math

import numpy as np

# Each segment is stored in the normalised variable s = (t - t_start) / h, s in [0, 1]: the
# coefficients stay of the order of the position change even for a very short first segment,
# where coefficients in unscaled time would grow like 1 / h**5.
_NUM_COEFFICIENTS = 6
# Points at which from_state checks its leading segment against the limits (65: a spacing of
# 1/64 of the segment, the check costs about 10 us).
_LEADING_CHECK_POINTS = 65
# Knots past a limit by at most this count as on it (a plan clipped to its limits in float).
KNOT_LIMIT_ROUNDING = 1e-12
# evaluate_many with at most this many times builds the basis rows in Python and makes one
# matmul: for the interpolator's window ticks (12 times, 7 joints) that measured 26 us
# against 72 us for the vectorised path (a dozen numpy calls of fixed overhead) and 44 us
# for 12 evaluate calls (ratios held under load: 0.46x at 12 times, 0.70x at 32); the two
# cost the same at about 48 times, above which the vectorised path wins.
_FEW_TIMES = 40
_ZERO_BASIS = (0.0,) * (3 * _NUM_COEFFICIENTS)
# Shape preservation (shape_preserving_knot_derivatives): samples are rough where the fourth
# difference exceeds this times the second (see _shape_candidates for the measurement);
# segments are checked at this many interior points; the projected knots' caps.
_SHAPE_ROUGHNESS = 1.8
_SHAPE_CHECK_POINTS = 15
_SHAPE_CHECK_BASIS = np.vander(np.linspace(0.0, 1.0, _SHAPE_CHECK_POINTS + 2)[1:-1],
                               _NUM_COEFFICIENTS, increasing=True)
_SHAPE_SPEED_CAP = 2.0
_SHAPE_ACCELERATION_CAP = 3.0


def _validated_positions(positions) -> np.ndarray:
    """Return positions as a float (N, J) array, N >= 1, J >= 1, all finite, or raise."""
    array = np.asarray(positions, dtype=float)
    if array.ndim != 2 or array.shape[0] < 1 or array.shape[1] < 1:
        raise ValueError(f'plan positions must have shape (N, J) with N, J >= 1, '
                         f'got shape {array.shape}')
    if not np.all(np.isfinite(array)):
        raise ValueError('plan positions contain NaN or infinite values')
    return array


def _validated_time(value: float, name: str) -> float:
    """Return value as a finite float or raise ValueError naming it."""
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f'{name} must be finite, got {value}')
    return value


def _validated_period(dt: float) -> float:
    """Return dt as a finite positive float or raise ValueError."""
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f'dt must be finite and > 0, got {dt}')
    return dt


def _validated_joint_vector(value, num_joints: int, name: str) -> np.ndarray:
    """Return value as a finite float (J,) array (a copy) or raise ValueError naming it."""
    array = np.array(value, dtype=float).reshape(-1)
    if array.shape != (num_joints,):
        raise ValueError(f'{name} must have {num_joints} entries, got shape {np.shape(value)}')
    if not np.all(np.isfinite(array)):
        raise ValueError(f'{name} contains NaN or infinite values')
    return array


def knot_derivatives(positions: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """
    Return (velocities, accelerations), each (N, J), at the knots of a uniform sampling.

    The five-point rule below (``five_point_knot_derivatives``), made shape-preserving where
    the samples are not smooth (``shape_preserving_knot_derivatives``): smooth data keeps the
    five-point values bit for bit, steps, pulses and plateaus do not overshoot.
    """
    p = _validated_positions(positions)
    dt = _validated_period(dt)
    velocities, accelerations = five_point_knot_derivatives(p, dt)
    velocities, accelerations, _ = shape_preserving_knot_derivatives(p, velocities,
                                                                     accelerations, dt)
    return velocities, accelerations


def five_point_knot_derivatives(positions: np.ndarray,
                                dt: float) -> tuple[np.ndarray, np.ndarray]:
    """
    Return (velocities, accelerations), each (N, J), from finite differences of the samples.

    Interior knots use five-point central differences (velocity exact for quartics,
    acceleration exact for quintics); the knots next to the ends use three-point central
    differences. Fourth-order accuracy matters: a quintic Hermite segment's jerk depends on its
    end velocities through 1/dt**2, so three-point estimates (error ~dt**2) make the 400 Hz jerk
    several times the true one, five-point estimates (error ~dt**4) reproduce it. The first
    knot uses one-sided second-order formulas (exact for quadratics and cubics
    respectively). At the last knot a joint whose last two samples are equal is at rest
    (v = a = 0: the plan's stop tail); otherwise the mirrored one-sided formulas are used. With
    fewer than four samples the one-sided formulas fall back to the highest order available.
    """
    p = _validated_positions(positions)
    dt = _validated_period(dt)
    num_samples = p.shape[0]
    velocities = np.zeros_like(p)
    accelerations = np.zeros_like(p)
    if num_samples == 1:
        return velocities, accelerations
    if num_samples >= 3:
        velocities[1:-1] = (p[2:] - p[:-2]) / (2.0 * dt)
        accelerations[1:-1] = (p[2:] - 2.0 * p[1:-1] + p[:-2]) / (dt * dt)
    if num_samples >= 5:
        velocities[2:-2] = (8.0 * (p[3:-1] - p[1:-3]) - (p[4:] - p[:-4])) / (12.0 * dt)
        # Written in differences from the centre sample so that a held (constant) stretch
        # gives exactly zero, which is what marks the spline's rest time.
        centre = p[2:-2]
        accelerations[2:-2] = (16.0 * ((p[3:-1] - centre) + (p[1:-3] - centre))
                               - ((p[4:] - centre) + (p[:-4] - centre))) / (12.0 * dt * dt)

    def one_sided(first, second, third, fourth):
        """Return (v, a) at sample `first` from it and the next samples (reversed for the end)."""
        if num_samples == 2:
            return (second - first) / dt, np.zeros_like(first)
        velocity = (-3.0 * first + 4.0 * second - third) / (2.0 * dt)
        if num_samples == 3:
            return velocity, (first - 2.0 * second + third) / (dt * dt)
        return velocity, (2.0 * first - 5.0 * second + 4.0 * third - fourth) / (dt * dt)

    fourth_first = p[3] if num_samples >= 4 else None
    velocities[0], accelerations[0] = one_sided(p[0], p[1], p[min(2, num_samples - 1)],
                                                fourth_first)
    fourth_last = p[-4] if num_samples >= 4 else None
    # Going backwards in time flips the sign of odd derivatives.
    velocity_end, acceleration_end = one_sided(p[-1], p[-2], p[max(-3, -num_samples)],
                                               fourth_last)
    at_rest = p[-1] == p[-2]
    velocities[-1] = np.where(at_rest, 0.0, -velocity_end)
    accelerations[-1] = np.where(at_rest, 0.0, acceleration_end)
    return velocities, accelerations


def _segment_excess(positions: np.ndarray, velocities: np.ndarray, accelerations: np.ndarray,
                    dt: float, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """
    Return (K,): how far segments [rows, rows + 1] of columns pass their end samples' range.

    Checked at ``_SHAPE_CHECK_POINTS`` interior points (<= 0: the segment stays inside).
    """
    flat = np.stack((positions, velocities * dt, accelerations * (dt * dt)))
    p0, v0h, a0h2 = flat[:, rows, columns]
    p1, v1h, a1h2 = flat[:, rows + 1, columns]
    change = p1 - p0
    # The coefficients of quintic_hermite_coefficients, for (K,) segments.
    coefficients = np.stack((
        p0, v0h, 0.5 * a0h2,
        10.0 * change - 6.0 * v0h - 4.0 * v1h - 1.5 * a0h2 + 0.5 * a1h2,
        -15.0 * change + 8.0 * v0h + 7.0 * v1h + 1.5 * a0h2 - a1h2,
        6.0 * change - 3.0 * v0h - 3.0 * v1h - 0.5 * a0h2 + 0.5 * a1h2))
    values = _SHAPE_CHECK_BASIS @ coefficients
    return np.maximum(values.max(axis=0) - np.maximum(p0, p1),
                      np.minimum(p0, p1) - values.min(axis=0))


def _shape_candidates(positions: np.ndarray) -> np.ndarray:
    """
    Return (N-1, J) booleans: segments where the samples are not those of a smooth extremum.

    A segment [i, i+1] qualifies if the samples i-1..i+2 are monotone (equal ones allowed)
    or two of them are exactly equal (a plateau, a pulse), and the samples are rough at one
    of the knots i-1..i+2: the fourth difference more than ``_SHAPE_ROUGHNESS`` times the largest
    second difference at the knot and its neighbours. Measured ratios: a sampled sinusoid
    (omega dt)^2, 0.18 at 2 Hz and 30 Hz; a kink in the velocity or a start from rest with
    constant acceleration (rate-limited plans) 1; steps in one or two samples and pulses 2-3;
    the synthetic task motions near segments that pass their samples at most 1.62 at 30 Hz,
    1.25 at 50 Hz, but 2.43 at 10 Hz (a 0.3 s gripper move in 3 samples, step-like there).
    The samples are continued past each end by point reflection (a straight line); plans of
    fewer than three samples count as rough. A smooth extremum, whose segment rightly passes
    its end samples, never qualifies, even when its two samples come out equal in float (a
    peak midway between them) or it is the plan's last segment.
    """
    num_samples = positions.shape[0]
    if num_samples >= 3:
        # Extended by point reflection at each end (a straight continuation, no kink).
        p = np.concatenate((2.0 * positions[0] - positions[2:0:-1], positions,
                            2.0 * positions[-1] - positions[-2:-4:-1]))
        second = np.abs(np.diff(p, 2, axis=0))
        curvature = np.maximum(np.maximum(second[:-2], second[1:-1]), second[2:])
        # Rounding-level differences in a hold (1e-17 rad) are not rough.
        rough = (np.abs(np.diff(p, 4, axis=0))
                 > _SHAPE_ROUGHNESS * curvature + KNOT_LIMIT_ROUNDING)
        if not rough.any():
            return np.zeros((num_samples - 1, positions.shape[1]), dtype=bool)
    else:
        rough = np.ones(positions.shape, dtype=bool)
    # A step's foot is rough, the knot before it is not (its fourth difference only equals
    # the curvature beside it), yet its segment rings too: knots i-1..i+2 count.
    padded_rough = np.concatenate((rough[:1], rough, rough[-1:]))
    near_rough = padded_rough[:-3] | padded_rough[1:-2] | padded_rough[2:-1] | padded_rough[3:]
    differences = np.diff(positions, axis=0)
    padded = np.concatenate((differences[:1], differences, differences[-1:]))
    window = np.stack((padded[:-2], padded[1:-1], padded[2:]))
    monotone = np.all(window >= 0.0, axis=0) | np.all(window <= 0.0, axis=0)
    plateau = np.any(window == 0.0, axis=0)
    return (monotone | plateau) & near_rough


def _projected_knots(positions: np.ndarray, velocities: np.ndarray, accelerations: np.ndarray,
                     dt: float) -> tuple[np.ndarray, np.ndarray]:
    """
    Return every knot's (v, a) projected onto the shape-preserving region (see below).

    With the changes ``left`` (into the knot) and ``right`` (out of it; an end knot uses its
    one segment for both), and ``V = sign * h v``, ``A = sign * h^2 a`` in their direction
    when they share a sign: ``0 <= V <= 2 min(|left|, |right|)`` and
    ``max(-8 V, -3 |left|) <= A <= min(8 V, 3 |right|)``. Otherwise (a local extremum of the
    samples, or a plateau on one side) v = 0 and the knot may only curve toward its non-equal
    neighbours, by at most 3 times the smaller of their changes over h^2: a peak bends down,
    the foot of a step bends up into it, its top down into it; inside a plateau a = 0.
    """
    h = float(dt)
    h2 = h * h
    differences = np.diff(positions, axis=0)
    left = np.vstack((differences[:1], differences))
    right = np.vstack((differences, differences[-1:]))
    sign = np.sign(left)
    monotone = (sign * np.sign(right)) > 0.0
    smaller = np.minimum(np.abs(left), np.abs(right))
    speed = np.clip(sign * velocities * h, 0.0, _SHAPE_SPEED_CAP * smaller)
    along = np.clip(sign * accelerations * h2,
                    np.maximum(-8.0 * speed, -_SHAPE_ACCELERATION_CAP * np.abs(left)),
                    np.minimum(8.0 * speed, _SHAPE_ACCELERATION_CAP * np.abs(right)))
    toward = np.where(right != 0.0, np.sign(right), -sign)
    room = np.where(left == 0.0, np.abs(right), np.where(right == 0.0, np.abs(left), smaller))
    curving = np.clip(toward * accelerations * h2, 0.0, _SHAPE_ACCELERATION_CAP * room)
    return (np.where(monotone, sign * speed / h, 0.0),
            np.where(monotone, sign * along, toward * curving) / h2)


def shape_preserving_knot_derivatives(positions: np.ndarray, velocities: np.ndarray,
                                      accelerations: np.ndarray, dt: float,
                                      shaped: np.ndarray | None = None
                                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Return (velocities, accelerations, shaped): knots limited where a segment would overshoot.

    A segment overshoots if it passes the range of its two end samples (by more than
    rounding) where the samples around it are rough and monotone or have a plateau
    (``_shape_candidates``: never a smooth motion or extremum). Both its knots are then
    projected (``_projected_knots``) and marked in ``shaped`` (N, J); segments beside a
    projected knot are checked again, until none overshoots. Knots not marked keep their
    values bit for bit (all of them on smooth data).

    Why a segment between two projected knots stays inside its end samples' range when they
    differ: with ``D = p1 - p0`` and ``x = h v / D``, ``y = h^2 a / D`` at each end, the
    segment minus p0, divided by D, is ``H1 + x1 G1 + y1 K1`` plus ``x0 G0 + y0 K0`` (Hermite
    basis functions), and one minus it is the mirror image. Each knot's two parts are >= 0 on
    [0, 1] when ``x >= 0`` and ``y <= 8 x`` (the parts vanishing with s^3 resp. (1-s)^3 keep
    their sign) and ``(10 - 15 s + 6 s^2) - x (1 - s)(4 - 3 s) + y (1 - s)^2 / 2 >= 0``,
    which is linear in (x, y); on the polygon 0 <= x <= 2, -3 <= y <= 8 x its minimum over s
    and the four corners is 0.5 (at (2, -3)), so the whole polygon is inside. The projection
    maps every knot into it for both adjoining segments (time-reversed for the right one),
    hence both parts hold. A Fritsch-Carlson cap of 3 (the cubic's) is not enough for a
    quintic: at x = 3 the condition fails at s = 0. A segment between equal samples has
    v = 0 at both ends and ``q - p0 = h^2 (a0 K0 + a1 K1)``: each knot curves it toward its
    other neighbour, by at most 3 * 0.0173 (max K) of that neighbour's change, so it stays
    within the range of the samples around it and never passes a plateau away from its
    neighbours (holding it exactly flat would make a rest-to-ramp start, as rate limits
    produce, 30 % over the acceleration limit: measured 13 vs 10 rad/s^2). ``shaped`` passed
    in marks knots to project again first (after the limits changed them), then the check
    runs as above.
    """
    num_samples = positions.shape[0]
    if num_samples < 2:
        return velocities, accelerations, np.zeros(positions.shape, dtype=bool)
    projected_v = projected_a = None
    if shaped is None:
        shaped = np.zeros(positions.shape, dtype=bool)
    elif shaped.any():
        projected_v, projected_a = _projected_knots(positions, velocities, accelerations, dt)
        velocities = np.where(shaped, projected_v, velocities)
        accelerations = np.where(shaped, projected_a, accelerations)
    # Only candidate segments are checked (none on smooth data: the common case costs the
    # candidate test alone), and after the first round only those beside new projections.
    rows, columns = np.nonzero(_shape_candidates(positions))
    while rows.size:
        excess = _segment_excess(positions, velocities, accelerations, dt, rows, columns)
        # Rounding: a held stretch's one-sided end formulas leave ~1e-17 rad.
        over = (excess > KNOT_LIMIT_ROUNDING) & ~(shaped[rows, columns]
                                                  & shaped[rows + 1, columns])
        if not over.any():
            break
        if projected_v is None:
            projected_v, projected_a = _projected_knots(positions, velocities,
                                                        accelerations, dt)
        new = np.zeros_like(shaped)
        new[rows[over], columns[over]] = True
        new[rows[over] + 1, columns[over]] = True
        new &= ~shaped
        shaped |= new
        velocities = np.where(new, projected_v, velocities)
        accelerations = np.where(new, projected_a, accelerations)
        beside = new[rows, columns] | new[rows + 1, columns]
        rows, columns = rows[beside], columns[beside]
    return velocities, accelerations, shaped


def _plan_knot_derivatives(positions: np.ndarray, dt: float,
                           limits: tuple[np.ndarray, np.ndarray] | None
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Return the knot (v, a) of a plan: shape-preserving, then limited, then shaped again."""
    velocities, accelerations = five_point_knot_derivatives(positions, dt)
    return _shaped_and_limited(positions, velocities, accelerations, dt, limits)


def _shaped_and_limited(positions: np.ndarray, velocities: np.ndarray,
                        accelerations: np.ndarray, dt: float,
                        limits: tuple[np.ndarray, np.ndarray] | None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Return knot (v, a) shaped on steps, then limited, then shaped again."""
    velocities, accelerations, shaped = shape_preserving_knot_derivatives(
        positions, velocities, accelerations, dt)
    if limits is None:
        return velocities, accelerations
    limited_v, limited_a = limit_knot_derivatives(positions, velocities, accelerations, dt,
                                                  *limits)
    if limited_v is velocities and limited_a is accelerations:
        return velocities, accelerations
    # The limits shrink |v| and keep or lessen a toward a limit, but the shape region ties a
    # to v (|A| <= 8 V), and a knot whose v the limits stopped may now make its segment pass
    # its samples: shape again. That only moves v and a toward 0 (every bound brackets 0),
    # which keeps the limit condition met (it only loosens as they shrink).
    velocities, accelerations, _ = shape_preserving_knot_derivatives(
        positions, limited_v, limited_a, dt, shaped)
    return velocities, accelerations


def _validated_limits(lower, upper, num_joints: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Return (lower, upper) as (J,) arrays (None: -inf / inf), or None if both are None."""
    if lower is None and upper is None:
        return None
    arrays = []
    for value, name, default in ((lower, 'lower', -np.inf), (upper, 'upper', np.inf)):
        array = (np.full(num_joints, default) if value is None
                 else np.array(value, dtype=float).reshape(-1))
        if array.shape != (num_joints,) or np.any(np.isnan(array)):
            raise ValueError(f'{name} must be {num_joints} numbers (no NaN), got {value}')
        arrays.append(array)
    if np.any(arrays[0] > arrays[1]):
        raise ValueError('lower must be <= upper for every joint')
    return arrays[0], arrays[1]


def limit_knot_derivatives(positions: np.ndarray, velocities: np.ndarray,
                           accelerations: np.ndarray, dt: float, lower: np.ndarray,
                           upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Return knot (velocities, accelerations) limited so that no segment leaves [lower, upper].

    Knots inside the limits give segments inside the limits; a knot already meeting the
    condition below keeps its values bit for bit (the inputs are returned when all do).

    Why it is enough, per knot and without iterating: with room ``r = upper - p`` at both ends,
    a quintic Hermite segment's room is ``r0 H0 - h v0 G0 - h^2 a0 K0`` (the first knot's part)
    plus the mirrored part of the second knot, where H0 = (1-s)^3 (1 + 3s + 6s^2),
    G0 = s (1-s)^3 (1 + 3s), K0 = s^2 (1-s)^3 / 2 are the Hermite basis functions on s in
    [0, 1]. If each part is >= 0 the segment stays inside. Divided by (1-s)^3, a part is
    ``r (1 + 3s + 6s^2) - h |v| s (1 + 3s) + h^2 alpha s^2 / 2`` with alpha the acceleration
    away from the limit; since (1 + 3s + 6s^2) >= 2.5 s (1 + 3s) and s / (1 + 3s) <= 1/4 on
    [0, 1], it is >= 0 whenever ``h |v| <= 2.5 r + h^2 min(alpha, 0) / 8``. The same holds for
    the lower limit with the signs mirrored, and for a knot as the end of its left segment
    (time reversed: the sign of v does not matter). So the condition is local: it uses the
    knot's own (p, v, a) and keeps the spline's support, which plan switches rely on.

    A knot that fails it is projected onto it continuously: the acceleration toward each limit
    is capped at ``20 r / h^2`` (what the room can absorb), then |v| at the bound above. At a
    knot on a limit that means v = 0 and no acceleration toward it. Knots outside the limits
    (by more than ``KNOT_LIMIT_ROUNDING``) keep their values: their segments cannot be kept
    inside, and stopping at each of them would only make the motion the guard sees rougher.
    """
    h = float(dt)
    room_up = upper - positions
    room_down = positions - lower
    inside = (room_up >= -KNOT_LIMIT_ROUNDING) & (room_down >= -KNOT_LIMIT_ROUNDING)
    room_up = np.maximum(room_up, 0.0)
    room_down = np.maximum(room_down, 0.0)
    speed_h = np.abs(velocities) * h
    h2 = h * h

    def speed_bound(acceleration):
        """Return the largest allowed h |v| for each knot and joint given its acceleration."""
        return np.minimum(2.5 * room_up + h2 * np.minimum(-acceleration, 0.0) / 8.0,
                          2.5 * room_down + h2 * np.minimum(acceleration, 0.0) / 8.0)

    failing = (speed_h > speed_bound(accelerations)) & inside
    if not failing.any():
        return velocities, accelerations
    # The caps bracket 0 (rooms are >= 0), so both limits can be met at once.
    capped = np.maximum(np.minimum(accelerations, 20.0 * room_up / h2), -20.0 * room_down / h2)
    bound = np.maximum(speed_bound(capped), 0.0) / h
    limited_v = np.clip(velocities, -bound, bound)
    return (np.where(failing, limited_v, velocities),
            np.where(failing, capped, accelerations))


def _leaves_limits(coefficients: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> bool:
    """Return True if the (6, J) segment, sampled densely, passes a limit by over 1e-12."""
    s = np.linspace(0.0, 1.0, _LEADING_CHECK_POINTS)
    q = np.vander(s, _NUM_COEFFICIENTS, increasing=True) @ coefficients
    return bool(np.any(q > upper + 1e-12) or np.any(q < lower - 1e-12))


def _limited_first_knot(start_state, lead_s: float, dt: float, knot_p: np.ndarray,
                        knot_v: np.ndarray, knot_a: np.ndarray, lower: np.ndarray,
                        upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Return knot (v, a) with the first knot limited further if the leading segment leaves.

    The leading segment of ``from_state`` lasts up to 1.25 dt (or longer after a skipped
    knot), and the per-knot condition of ``limit_knot_derivatives`` depends on the duration.
    Only if the segment, checked densely, does leave the limits is its end knot limited again
    with the longer of the two durations (the condition only tightens with the duration, so
    the next segment stays inside). A leading segment that continues an older spline through
    the same knots is a piece of that spline and is left alone, which keeps switches C2.
    """
    if knot_p.shape[0] == 0 or lead_s <= 0.0:
        return knot_v, knot_a
    lead = quintic_hermite_coefficients(lead_s, *start_state, knot_p[0], knot_v[0], knot_a[0])
    if not _leaves_limits(lead, lower, upper):
        return knot_v, knot_a
    first_v, first_a = limit_knot_derivatives(knot_p[:1], knot_v[:1], knot_a[:1],
                                              max(lead_s, dt), lower, upper)
    knot_v, knot_a = knot_v.copy(), knot_a.copy()
    knot_v[0], knot_a[0] = first_v[0], first_a[0]
    return knot_v, knot_a


def _segment_jerk_form(duration_steps: float) -> np.ndarray:
    """
    Return the (6, 6) Q with ``x^T Q x`` the jerk integral of a quintic Hermite segment.

    ``x = (p0, v0, a0, p1, v1, a1)`` in units of the grid: time in steps (velocity times dt,
    acceleration times dt^2), the segment ``duration_steps`` long; the integral is then in
    rad^2 / step^5 (a constant factor from rad^2 / s^5, so the same minimiser).
    """
    h = float(duration_steps)
    scale = np.array([1.0, h, h * h, 1.0, h, h * h])
    return _HERMITE_JERK_GRAM * np.outer(scale, scale) / h ** 5


@functools.lru_cache(maxsize=16)
def _unit_step_jerk_system(num_free: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Return (free-free, free-fixed, fixed) of ``minimum_jerk_knot_derivatives`` without lead.

    The states are (start, knots 0..num_free), three each (q, v, a); the hessian sums the
    one-step segments 1..num_free; the blocks are read-only, ``fixed`` indexes the states
    that are not free (each knot's v and a but the last's are free).
    """
    size = 3 * (num_free + 2)
    hessian = np.zeros((size, size))
    unit = _segment_jerk_form(1.0)
    for segment in range(1, num_free + 1):
        hessian[3 * segment:3 * segment + 6, 3 * segment:3 * segment + 6] += unit
    free = np.ravel(np.column_stack((4 + 3 * np.arange(num_free), 5 + 3 * np.arange(num_free))))
    fixed = np.setdiff1d(np.arange(size), free)
    blocks = (hessian[np.ix_(free, free)], hessian[np.ix_(free, fixed)], fixed)
    for array in blocks:
        array.flags.writeable = False
    return blocks


def minimum_jerk_knot_derivatives(start_state, lead_steps: float, knot_p: np.ndarray,
                                  knot_v: np.ndarray, knot_a: np.ndarray, dt: float,
                                  num_free: int) -> tuple[np.ndarray, np.ndarray]:
    """
    Return (v, a) of knots 0..num_free-1 that minimise the jerk integral after a start state.

    The trajectory runs from ``start_state`` (q, qd, qdd) over ``lead_steps`` steps to knot
    0, then over one step per knot; knot ``num_free`` keeps its given (v, a) (the plan's),
    and every knot keeps its position. The jerk integral over these ``num_free + 1`` quintic
    Hermite segments is quadratic in the free (v, a), so the minimum is one linear solve of
    size 2 num_free, the same matrix for every joint. Knots are (K, J) arrays with K >
    num_free >= 1; the returned arrays are (num_free, J).
    """
    unit_free, unit_fixed, fixed = _unit_step_jerk_system(num_free)
    # The lead segment couples the start state (fixed: 0, 1, 2) and knot 0 (p fixed: 3;
    # v, a free: the first two free unknowns).
    lead = _segment_jerk_form(lead_steps)
    free_free = unit_free.copy()
    free_free[:2, :2] += lead[4:, 4:]
    free_fixed = unit_fixed.copy()
    free_fixed[:2, :4] += lead[4:, :4]
    states = np.empty((3 * (num_free + 2), knot_p.shape[1]))
    states[0], states[1], states[2] = start_state[0], start_state[1] * dt, start_state[2] * dt * dt
    states[3::3] = knot_p[:num_free + 1]
    states[4::3] = knot_v[:num_free + 1] * dt
    states[5::3] = knot_a[:num_free + 1] * (dt * dt)
    solution = -np.linalg.solve(free_free, free_fixed @ states[fixed])
    return solution[0::2] / dt, solution[1::2] / (dt * dt)


def _join_knot_derivatives(positions: np.ndarray, velocities: np.ndarray,
                           accelerations: np.ndarray, dt: float, first: int, start_state,
                           lead_s: float, smooth_knots: int,
                           limits: tuple[np.ndarray, np.ndarray] | None
                           ) -> tuple[np.ndarray, np.ndarray]:
    """
    Return the plan's knot (v, a) with knots first..first+smooth_knots-1 of minimum jerk.

    See ``from_state``. Only joints whose knots first..first+smooth_knots kept their
    five-point values (not shaped, not limited) are changed; then the shape and the limit
    conditions are enforced again as in ``_plan_knot_derivatives`` (shaped, limited, shaped),
    so a knot that the new values would make overshoot a step or leave the limits is
    projected like any other. Where no segment beside the new knots is a shape candidate
    (smooth data) the shape check could change nothing and the limits only the new knots, so
    only those are checked (the same result, a third of the cost).
    """
    num_free = min(smooth_knots, positions.shape[0] - 1 - first)
    if num_free <= 0:
        return velocities, accelerations
    knots = slice(first, first + num_free + 1)
    # Five-point values need two samples on either side, the shape candidates of segments
    # first-1..first+num_free-1 three before to four after them, and a slice's reflected
    # ends reach two samples in: with 6 more on either side the slice gives the plan's.
    low = max(first - 7, 0)
    window = positions[low:first + num_free + 7]
    five_v, five_a = five_point_knot_derivatives(window, dt)
    local = slice(first - low, first - low + num_free + 1)
    plain = np.all((five_v[local] == velocities[knots])
                   & (five_a[local] == accelerations[knots]), axis=0)
    if not plain.any():
        return velocities, accelerations
    free_v, free_a = minimum_jerk_knot_derivatives(
        start_state, lead_s / dt, positions[knots], velocities[knots], accelerations[knots],
        dt, num_free)
    velocities, accelerations = velocities.copy(), accelerations.copy()
    free = slice(first, first + num_free)
    # A knot beside an exact plateau (a held gripper, a joint at rest) keeps its value: the
    # least-jerk one would curve through the hold (11 urad beside a gripper step, found by
    # test_a_smooth_join_keeps_steps_between_their_samples_and_inside_the_limits), and far
    # from the step the samples are not rough, so the shape check would not see it.
    steps = np.diff(positions[max(first - 1, 0):first + num_free + 1], axis=0)
    if first == 0:
        steps = np.vstack((np.ones_like(steps[:1]), steps))
    held = (steps[:-1] == 0.0) | (steps[1:] == 0.0)
    change = plain & ~held
    velocities[free] = np.where(change, free_v, velocities[free])
    accelerations[free] = np.where(change, free_a, accelerations[free])
    beside = slice(max(first - 1, 0) - low, first + num_free - low)
    if not np.any(_shape_candidates(window)[beside][:, plain]):
        if limits is not None:
            velocities[free], accelerations[free] = limit_knot_derivatives(
                positions[free], velocities[free], accelerations[free], dt, *limits)
        return velocities, accelerations
    return _shaped_and_limited(positions, velocities, accelerations, dt, limits)


def quintic_hermite_coefficients(duration_s, p0, v0, a0, p1, v1, a1) -> np.ndarray:
    """
    Return the (..., 6, J) coefficients b_k of q(s) = sum_k b_k s**k, s = (t - t_start) / h.

    The quintic matches (p0, v0, a0) at s = 0 and (p1, v1, a1) at s = 1, derivatives taken in
    time t. Inputs broadcast: ``duration_s`` is (...,) and the states are (..., J).
    """
    h = np.asarray(duration_s, dtype=float)[..., None]
    p0, v0, a0, p1, v1, a1 = (np.asarray(x, dtype=float) for x in (p0, v0, a0, p1, v1, a1))
    change = p1 - p0
    v0h = v0 * h
    v1h = v1 * h
    a0h2 = a0 * h * h
    a1h2 = a1 * h * h
    return np.stack([
        np.broadcast_to(p0, change.shape),
        np.broadcast_to(v0h, change.shape),
        np.broadcast_to(0.5 * a0h2, change.shape),
        10.0 * change - 6.0 * v0h - 4.0 * v1h - 1.5 * a0h2 + 0.5 * a1h2,
        -15.0 * change + 8.0 * v0h + 7.0 * v1h + 1.5 * a0h2 - a1h2,
        6.0 * change - 3.0 * v0h - 3.0 * v1h - 0.5 * a0h2 + 0.5 * a1h2,
    ], axis=-2)


def _hermite_jerk_gram() -> np.ndarray:
    """Return the (6, 6) jerk Gram matrix of a unit quintic Hermite segment in its end states."""
    # Column k: the coefficients of the segment whose k-th end value is 1, the others 0.
    unit = np.eye(_NUM_COEFFICIENTS)[:, :, None]
    coefficients = quintic_hermite_coefficients(
        np.ones(_NUM_COEFFICIENTS), unit[:, 0], unit[:, 1], unit[:, 2],
        unit[:, 3], unit[:, 4], unit[:, 5])[:, :, 0].T
    # int_0^1 of the third derivatives of s^i and s^j.
    powers = np.arange(_NUM_COEFFICIENTS)
    third = powers * (powers - 1) * (powers - 2)
    exponent = np.maximum(powers[:, None] + powers[None, :] - 5, 1)
    moments = np.where((powers[:, None] >= 3) & (powers[None, :] >= 3),
                       np.outer(third, third) / exponent, 0.0)
    return coefficients.T @ moments @ coefficients


_HERMITE_JERK_GRAM = _hermite_jerk_gram()


class QuinticSpline:
    """
    A C2 piecewise quintic in time: an optional first segment, then segments on a uniform grid.

    Build it with ``through_samples``, ``from_state`` or ``hold``. Before ``start_time_s`` it
    returns the start state (q, qd, qdd as at the start, constant in time, so the output is
    continuous if a clock jitters slightly backwards); from ``end_time_s`` on it holds the last
    position with zero velocity and acceleration.
    """

    def __init__(self, *, start_time_s: float, start_state, final_position: np.ndarray,
                 segment_start_times_s: np.ndarray, segment_durations_s: np.ndarray,
                 coefficients: np.ndarray, num_leading_segments: int,
                 uniform_origin_s: float, uniform_dt_s: float, end_time_s: float):
        """
        Store precomputed segments; use the classmethods rather than calling this directly.

        Segments ``num_leading_segments..`` start at ``uniform_origin_s + m * uniform_dt_s``
        (m = 0, 1, ...), which lets ``evaluate`` find its segment arithmetically.
        """
        self._start_time_s = float(start_time_s)
        self._start_state = tuple(np.array(x, dtype=float) for x in start_state)
        self._final_position = np.array(final_position, dtype=float)
        self._segment_start_times_s = np.asarray(segment_start_times_s, dtype=float)
        self._segment_inverse_durations = 1.0 / np.asarray(segment_durations_s, dtype=float)
        self._coefficients = np.ascontiguousarray(coefficients, dtype=float)
        self._num_segments = int(self._coefficients.shape[0])
        self._num_leading_segments = int(num_leading_segments)
        self._uniform_origin_s = float(uniform_origin_s)
        self._uniform_inverse_dt = 1.0 / float(uniform_dt_s)
        self._end_time_s = float(end_time_s)
        self._num_joints = int(self._final_position.shape[0])
        # Python floats and ints: indexing numpy arrays for scalars in the 400 Hz path is slower.
        self._segment_starts_list = self._segment_start_times_s.tolist()
        self._inverse_durations_list = self._segment_inverse_durations.tolist()
        self._rest_time_s = self._compute_rest_time()

    def _compute_rest_time(self) -> float:
        """Return the time from which the spline is constant at its final position."""
        if self._num_segments == 0:
            return self._start_time_s
        moving = (np.any(self._coefficients[:, 1:, :] != 0.0, axis=(1, 2))
                  | np.any(self._coefficients[:, 0, :] != self._final_position, axis=1))
        moving_indices = np.flatnonzero(moving)
        if moving_indices.size == 0:
            return self._start_time_s
        last = int(moving_indices[-1])
        if last == self._num_segments - 1:
            return self._end_time_s
        return float(self._segment_start_times_s[last + 1])

    @classmethod
    def through_samples(cls, t0: float, dt: float, positions: np.ndarray, *, lower=None,
                        upper=None) -> 'QuinticSpline':
        """
        Return the spline through ``positions[i]`` at ``t0 + i * dt``.

        Knot velocities and accelerations come from ``knot_derivatives``. With ``lower`` and/or
        ``upper`` ((J,) limits; None: none) they are limited by ``limit_knot_derivatives`` so
        that knots inside the limits give a spline inside them; knots not near a limit keep
        their values bit for bit.
        """
        p = _validated_positions(positions)
        t0 = _validated_time(t0, 't0')
        dt = _validated_period(dt)
        limits = _validated_limits(lower, upper, p.shape[1])
        velocities, accelerations = _plan_knot_derivatives(p, dt, limits)
        num_segments = p.shape[0] - 1
        starts = t0 + np.arange(num_segments) * dt
        durations = np.full(num_segments, dt)
        coefficients = quintic_hermite_coefficients(
            durations, p[:-1], velocities[:-1], accelerations[:-1],
            p[1:], velocities[1:], accelerations[1:])
        return cls(start_time_s=t0, start_state=(p[0], velocities[0], accelerations[0]),
                   final_position=p[-1], segment_start_times_s=starts,
                   segment_durations_s=durations, coefficients=coefficients,
                   num_leading_segments=0, uniform_origin_s=t0, uniform_dt_s=dt,
                   end_time_s=t0 + num_segments * dt)

    @classmethod
    def from_state(cls, t: float, q, qd, qdd, t0: float, dt: float, positions: np.ndarray,
                   min_first_gap_s: float | None = None, *, lower=None,
                   upper=None, smooth_knots: int = 0) -> 'QuinticSpline':
        """
        Return a spline that starts at time ``t`` in state (q, qd, qdd) and joins the plan.

        The first segment runs from (t, q, qd, qdd) to the first plan knot later than
        ``t + min_first_gap_s`` (default a quarter of ``dt``: a closer knot would mean a huge
        jerk over a tiny interval), whose velocity and acceleration come from the plan's own
        neighbours, so pass the whole plan, samples before ``t`` included. After that the
        segments are those of ``through_samples``: if (q, qd, qdd) is the state of an older
        spline at ``t`` and both plans share the samples around ``t``, the result coincides
        with the older spline there (the quintic through six end conditions is unique).

        Calling it with ``t = t0`` gives the spline through the samples with a caller-given
        start state. If no plan knot is later than ``t + min_first_gap_s``, the plan is extended
        by holding its last sample (what a spline does after its end) and the spline comes to
        rest at the first such grid time.

        ``lower``/``upper`` limit the plan's knot derivatives as in ``through_samples`` (the
        same knots, so the C2 coincidence above still holds). The first segment starts from the
        given state, which is not changed: if that state is heading out of the limits the first
        segment may leave them (the follower's guard then acts).

        ``smooth_knots`` > 0 (the follower's join, ``JOIN_SMOOTH_KNOTS``): the velocity and
        acceleration of the first ``smooth_knots`` knots after ``t`` are those that minimise
        the jerk integral from the start state to the knot after them, which keeps the plan's
        values (``minimum_jerk_knot_derivatives``); positions stay the plan's, so the spline
        still runs through every sample and is C2. A joint whose knots there were shaped or
        limited keeps them, and the new values go through the shape and limit checks like any
        others. The start state of a switch was aimed at the old plan's samples; five-point
        values at the join knot make the join segment bend to the new plan within 0.25-1.25
        steps, which was where all of the 400 Hz excess over the offline stitching came from
        (see the follower's docstring). The coincidence with an older spline above no longer
        holds on those segments (they are smoother instead); from the knot after them on the
        spline is the plan's.
        """
        p = _validated_positions(positions)
        num_samples, num_joints = p.shape
        t = _validated_time(t, 't')
        t0 = _validated_time(t0, 't0')
        dt = _validated_period(dt)
        gap = 0.25 * dt if min_first_gap_s is None else float(min_first_gap_s)
        if not (math.isfinite(gap) and gap >= 0.0):
            raise ValueError(f'min_first_gap_s must be finite and >= 0, got {min_first_gap_s}')
        if int(smooth_knots) != smooth_knots or smooth_knots < 0:
            raise ValueError(f'smooth_knots must be an integer >= 0, got {smooth_knots}')
        smooth_knots = int(smooth_knots)
        start_state = tuple(_validated_joint_vector(x, num_joints, name)
                            for x, name in ((q, 'q'), (qd, 'qd'), (qdd, 'qdd')))
        limits = _validated_limits(lower, upper, num_joints)

        earliest = t + gap
        first = max(0, math.floor((earliest - t0) / dt) + 1)
        # floor() of a rounded quotient can be one off; fix it against the actual knot times.
        while t0 + first * dt <= earliest:
            first += 1
        while first > 0 and t0 + (first - 1) * dt > earliest:
            first -= 1

        if first >= num_samples:
            knot_p = p[-1:]
            knot_v = np.zeros((1, num_joints))
            knot_a = np.zeros((1, num_joints))
        else:
            velocities, accelerations = _plan_knot_derivatives(p, dt, limits)
            if smooth_knots:
                velocities, accelerations = _join_knot_derivatives(
                    p, velocities, accelerations, dt, first, start_state,
                    t0 + first * dt - t, smooth_knots, limits)
            knot_p = p[first:]
            knot_v = velocities[first:]
            knot_a = accelerations[first:]
        first_knot_time = t0 + first * dt
        num_uniform = knot_p.shape[0] - 1
        starts = np.concatenate(([t], first_knot_time + np.arange(num_uniform) * dt))
        durations = np.concatenate(([first_knot_time - t], np.full(num_uniform, dt)))
        if limits is not None:
            knot_v, knot_a = _limited_first_knot(start_state, durations[0], dt, knot_p,
                                                 knot_v, knot_a, *limits)
        segment_p0 = np.vstack((start_state[0], knot_p[:-1]))
        segment_v0 = np.vstack((start_state[1], knot_v[:-1]))
        segment_a0 = np.vstack((start_state[2], knot_a[:-1]))
        coefficients = quintic_hermite_coefficients(
            durations, segment_p0, segment_v0, segment_a0, knot_p, knot_v, knot_a)
        return cls(start_time_s=t, start_state=start_state, final_position=knot_p[-1],
                   segment_start_times_s=starts, segment_durations_s=durations,
                   coefficients=coefficients, num_leading_segments=1,
                   uniform_origin_s=first_knot_time, uniform_dt_s=dt,
                   end_time_s=first_knot_time + num_uniform * dt)

    @classmethod
    def hold(cls, t: float, q) -> 'QuinticSpline':
        """Return a spline that stays at position ``q`` (zero velocity and acceleration)."""
        t = _validated_time(t, 't')
        q = np.array(q, dtype=float).reshape(-1)
        if q.size < 1 or not np.all(np.isfinite(q)):
            raise ValueError(f'hold position must be a non-empty finite vector, got {q}')
        zeros = np.zeros_like(q)
        return cls(start_time_s=t, start_state=(q, zeros, zeros), final_position=q,
                   segment_start_times_s=np.zeros(0), segment_durations_s=np.ones(0),
                   coefficients=np.zeros((0, _NUM_COEFFICIENTS, q.size)),
                   num_leading_segments=0, uniform_origin_s=t, uniform_dt_s=1.0,
                   end_time_s=t)

    @property
    def start_time_s(self) -> float:
        """Time of the start state; earlier times return it unchanged."""
        return self._start_time_s

    @property
    def end_time_s(self) -> float:
        """Time of the last knot; from here on the spline holds the last position."""
        return self._end_time_s

    @property
    def rest_time_s(self) -> float:
        """Time from which the spline no longer moves (at most ``end_time_s``)."""
        return self._rest_time_s

    @property
    def num_joints(self) -> int:
        """Return the number of joints J."""
        return self._num_joints

    @property
    def num_segments(self) -> int:
        """Return the number of quintic segments (0 for a hold)."""
        return self._num_segments

    @property
    def final_position(self) -> np.ndarray:
        """Return the position held after ``end_time_s`` (a copy)."""
        return self._final_position.copy()

    def _segment_index(self, t: float) -> int:
        """Return the segment containing t, for start_time_s <= t < end_time_s."""
        if t < self._uniform_origin_s:
            return 0
        index = self._num_leading_segments + int(
            (t - self._uniform_origin_s) * self._uniform_inverse_dt)
        return min(index, self._num_segments - 1)

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (q, qd, qdd) at time t: (J,) views of one new array, safe to keep."""
        if t < self._start_time_s:
            return tuple(x.copy() for x in self._start_state)
        if t >= self._end_time_s:
            zeros = np.zeros(self._num_joints)
            return self._final_position.copy(), zeros, zeros.copy()
        index, row = self._basis_row(t)
        # One (3, 6) @ (6, J) product gives q, qd, qdd: the cheapest form from Python.
        state = np.dot(np.array(row).reshape(3, _NUM_COEFFICIENTS), self._coefficients[index])
        return state[0], state[1], state[2]

    def _basis_row(self, t: float) -> tuple[int, tuple]:
        """Return the segment of t and the 18 values of its (q, qd, qdd) basis rows."""
        index = self._segment_index(t)
        inverse_h = self._inverse_durations_list[index]
        s = (t - self._segment_starts_list[index]) * inverse_h
        s2 = s * s
        s3 = s2 * s
        s4 = s3 * s
        inverse_h2 = inverse_h * inverse_h
        return index, (
            1.0, s, s2, s3, s4, s4 * s,
            0.0, inverse_h, 2.0 * s * inverse_h, 3.0 * s2 * inverse_h, 4.0 * s3 * inverse_h,
            5.0 * s4 * inverse_h,
            0.0, 0.0, 2.0 * inverse_h2, 6.0 * s * inverse_h2, 12.0 * s2 * inverse_h2,
            20.0 * s3 * inverse_h2)

    def evaluate_many(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (q, qd, qdd) at each of the K times, each a (K, J) array."""
        times = np.asarray(times, dtype=float).reshape(-1)
        num_times = times.shape[0]
        if num_times <= _FEW_TIMES:
            return self._evaluate_few(times.tolist())
        q = np.empty((num_times, self._num_joints))
        qd = np.empty_like(q)
        qdd = np.empty_like(q)
        before = times < self._start_time_s
        after = ~before & (times >= self._end_time_s)
        inside = ~(before | after)
        q[before], qd[before], qdd[before] = self._start_state
        q[after] = self._final_position
        qd[after] = 0.0
        qdd[after] = 0.0
        if np.any(inside):
            t_inside = times[inside]
            uniform_index = self._num_leading_segments + np.floor(
                (t_inside - self._uniform_origin_s) * self._uniform_inverse_dt).astype(np.int64)
            index = np.where(t_inside < self._uniform_origin_s, 0,
                             np.minimum(uniform_index, self._num_segments - 1))
            inverse_h = self._segment_inverse_durations[index]
            s = (t_inside - self._segment_start_times_s[index]) * inverse_h
            powers = s[:, None] ** np.arange(_NUM_COEFFICIENTS)
            coefficients = self._coefficients[index]
            k = np.arange(1, _NUM_COEFFICIENTS)
            q[inside] = np.einsum('kc,kcj->kj', powers, coefficients)
            qd[inside] = np.einsum('kc,kcj->kj', powers[:, :-1] * k * inverse_h[:, None],
                                   coefficients[:, 1:])
            k2 = k[1:] * k[:-1]
            qdd[inside] = np.einsum('kc,kcj->kj',
                                    powers[:, :-2] * k2 * (inverse_h ** 2)[:, None],
                                    coefficients[:, 2:])
        return q, qd, qdd

    def _evaluate_few(self, times: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return ``evaluate_many(times)`` for a few times: the basis rows in Python, one matmul.

        The rows are those of ``evaluate`` (``_basis_row``); see _FEW_TIMES for why.
        """
        rows = []
        indices = []
        fixed = {}     # row -> (q, qd, qdd) before the start or from the end on
        for row, t in enumerate(times):
            if t < self._start_time_s or t >= self._end_time_s:
                fixed[row] = self.evaluate(t)
                rows.extend(_ZERO_BASIS)
                indices.append(0)
                continue
            index, row = self._basis_row(t)
            rows.extend(row)
            indices.append(index)
        if self._num_segments:
            basis = np.array(rows).reshape(len(times), 3, _NUM_COEFFICIENTS)
            state = np.matmul(basis, self._coefficients[indices])
        else:
            state = np.zeros((len(times), 3, self._num_joints))
        for row, values in fixed.items():
            state[row] = values
        return state[:, 0], state[:, 1], state[:, 2]
