"""
The interpolator's time under wall time: a steady clock plus a slewed offset to ROS time.

The 400 Hz schedule sleeps on the steady (monotonic) clock; the spline used to be evaluated at
ROS time, which is the system clock without sim time. A system clock that chrony or NTP
steps, or slews, then moved the spline time with it: a step of +1.5 s moved the command
1.164 rad in one tick, and a step smaller than the clock-jump threshold (or any step back
below the 50 ms read-out tolerance) went through unnoticed, as a position step or a stretch of
trajectory run backwards. Here the spline time is ``steady + offset``. The offset follows
``ROS - steady`` at a bounded rate: proportionally, with SLEW_TIME_CONSTANT_S, and never
faster than MAX_SLEW seconds per second, so the spline time runs at 1 +- MAX_SLEW times the
steady rate: it never steps, never runs backwards, and a late tick (both clocks moved) stays
on the trajectory. A difference beyond the step thresholds is a clock step: the offset is set
to it at once and the caller resets (the clock-jump path). ROS time is kept for stamps
(the offset is the difference). Under sim time the spline follows /clock (not this class).

Rates chosen: chrony slews at up to 83 333 ppm only to correct large offsets it is told not to
step, ntpd at 500 ppm; a MAX_SLEW of 1 % absorbs ntpd-rate slews exactly and chrony's usual
ones (far below its maximum) with a lag that stays below the 50 ms step tolerance, while a
1 % change of the spline rate changes the commanded velocity by at most 1 % (0.01 rad/s at
1 rad/s, below one 400 Hz tick's velocity change of a 5 rad/s^2 stop). Reads of the two clocks
one after the other differ by up to milliseconds under load (common.ClockStepDetector); with
the 1 s time constant such a skew moves the offset by 0.25 % of itself per 2.5 ms tick.

Core code: no clock is read here, the caller passes both times.
"""

import math
from typing import Optional, Tuple

MAX_SLEW = 0.01
SLEW_TIME_CONSTANT_S = 1.0


class SteadyTimeBase:
    """Maps steady-clock seconds to a spline time that follows ROS time without steps."""

    def __init__(self, forward_step_s: float, backward_step_s: float,
                 max_slew: float = MAX_SLEW,
                 time_constant_s: float = SLEW_TIME_CONSTANT_S):
        """
        Create a time base; ROS - steady moving by > ``forward_step_s`` (or back) is a step.

        Back: by more than ``backward_step_s``. ``max_slew``: the largest rate of the offset
        (s/s, in [0, 0.5)); ``time_constant_s``: how fast a difference is followed below
        that rate (> 0).
        """
        for name, value in (('forward_step_s', forward_step_s),
                            ('backward_step_s', backward_step_s),
                            ('time_constant_s', time_constant_s)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be finite and > 0, got {value}')
        if not (math.isfinite(max_slew) and 0.0 <= max_slew < 0.5):
            raise ValueError(f'max_slew must be in [0, 0.5), got {max_slew}')
        self._forward_step_s = float(forward_step_s)
        self._backward_step_s = float(backward_step_s)
        self._max_slew = float(max_slew)
        self._time_constant_s = float(time_constant_s)
        # The offset is _base_s + _slew_s: the difference at the start (or the last step) and
        # what was slewed since, kept apart so that the small slews do not round at the
        # resolution of an epoch-sized offset (2.4e-7 s; 1200 of them lost 1 % of a slew).
        self._base_s: Optional[float] = None
        self._slew_s = 0.0
        self._steady_s = -math.inf
        self.steps = 0

    @property
    def offset_s(self) -> Optional[float]:
        """Return spline time - steady time (None before the first update)."""
        return None if self._base_s is None else self._base_s + self._slew_s

    def update(self, steady_s: float, ros_s: float) -> Tuple[float, bool]:
        """
        Return (spline time at ``steady_s``, whether ROS time stepped) after reading both clocks.

        The first call starts at ROS time. ``steady_s`` must not go back (a monotonic clock);
        a call with an earlier one does not move the offset.
        """
        if not (math.isfinite(steady_s) and math.isfinite(ros_s)):
            raise ValueError(f'times must be finite, got steady {steady_s}, ROS {ros_s}')
        if self._base_s is None:
            self._base_s, self._slew_s, self._steady_s = ros_s - steady_s, 0.0, steady_s
            return ros_s, False
        error = ((ros_s - steady_s) - self._base_s) - self._slew_s
        stepped = error > self._forward_step_s or error < -self._backward_step_s
        if stepped:
            self.steps += 1
            self._base_s, self._slew_s = ros_s - steady_s, 0.0
        else:
            elapsed = max(steady_s - self._steady_s, 0.0)
            limit = self._max_slew * elapsed
            change = error * min(elapsed / self._time_constant_s, 1.0)
            self._slew_s += min(max(change, -limit), limit)
        self._steady_s = max(self._steady_s, steady_s)
        return (steady_s + self._base_s) + self._slew_s, stepped

    def time_at(self, steady_s: float) -> Optional[float]:
        """Return the spline time at ``steady_s`` with the current offset (None before any)."""
        if self._base_s is None:
            return None
        return (steady_s + self._base_s) + self._slew_s
