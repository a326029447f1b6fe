"""
The interpolator's rate guard (core/guard.py): its own guarding law against ruckig, side by side.

Both run inside the same RateGuard schedule (the same cuts, checks and return rule); only the
law that moves the output while it guards differs: the own law (a two-step deadbeat / braking
curve on a linear acceleration per 400 Hz segment) or ruckig (``pip install ruckig``: a
jerk-limited time-optimal trajectory from the output's state to the reference's state at the
segment's end, re-planned at every cut, evaluated inside the segment). Scenarios (7 joints,
2 rad/s, 20 rad/s^2): an outlier sample of 0.3 rad in a smooth plan, a plan 4x faster than
the limits, a reset while moving at 1 rad/s (a clock jump's hold), and a 0.05 rad step of the
reference (a reset elsewhere). Printed per law and scenario: how long it guarded, the lag
while it guarded (max and RMS |q - q_plan|), the largest acceleration change per tick, and
the CPU time per guarded and per unguarded sample. Usage:

    python benchmarks/bench_guard.py [--repeats 3]
"""

import argparse
import json
import os
import sys
import time

REPO = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..')
sys.path.insert(0, REPO)

from lipo_ros.core import guard as guard_module  # noqa: E402
from lipo_ros.core.follower import PlanFollower  # noqa: E402
import numpy as np  # noqa: E402

DT = 1.0 / 30.0
TICK = 1.0 / 400.0
JOINTS = 7
VELOCITY = np.full(JOINTS, 2.0)
ACCELERATION = np.full(JOINTS, 20.0)


class RuckigGuard(guard_module.RateGuard):
    """RateGuard with ruckig as the guarding law (the rest of the schedule unchanged)."""

    def __init__(self, *args, jerk_rad_s3=4000.0, **kwargs):
        import ruckig
        self._ruckig = ruckig
        super().__init__(*args, **kwargs)
        self._otg = ruckig.Ruckig(self._num_joints)
        self._input = ruckig.InputParameter(self._num_joints)
        self._input.max_velocity = np.minimum(self._velocity, 1e6).tolist()
        self._input.max_acceleration = self._tracking_acceleration.tolist()
        self._input.max_jerk = [jerk_rad_s3] * self._num_joints
        self._input.synchronization = ruckig.Synchronization.No
        self.failures = 0

    def _decide_guarding(self):
        # The guard's own segment ends and rejoin decision; only the law differs.
        b, e, h, state, reference_start, reference_end = self._segment_ends()
        if self._rejoined(b, e, h, state, reference_start, reference_end):
            return
        eq, eqd, eqdd = reference_end
        a = self._tracking_acceleration
        inp = self._input
        inp.current_position = state[0].tolist()
        inp.current_velocity = np.clip(state[1], -self._velocity, self._velocity).tolist()
        inp.current_acceleration = np.clip(state[2], -a, a).tolist()
        inp.target_position = eq.tolist()
        inp.target_velocity = np.clip(eqd, -self._velocity, self._velocity).tolist()
        inp.target_acceleration = np.clip(eqdd, -a, a).tolist()
        # Arrive at the segment's end where that is feasible (else as early as it is): a
        # time-optimal arrival later than the cut lags the moving reference for good.
        inp.minimum_duration = h
        trajectory = self._ruckig.Trajectory(self._num_joints)
        # A target state that must exceed a limit after it (at the velocity limit while still
        # accelerating) is refused: retried without its acceleration, then at rest.
        for attempt in range(3):
            try:
                result = self._otg.calculate(inp, trajectory)
                break
            except self._ruckig.RuckigError:
                self.failures += 1
                inp.target_acceleration = [0.0] * self._num_joints
                if attempt == 1:
                    inp.target_velocity = [0.0] * self._num_joints
        if result not in (self._ruckig.Result.Working, self._ruckig.Result.Finished):
            self.failures += 1
        self._append(b, guard_module.GUARDING, state, trajectory)
        self._end_s = e
        self._end_state = self._at(trajectory, h)

    @staticmethod
    def _at(trajectory, tau):
        p, v, acc = trajectory.at_time(min(tau, trajectory.duration))
        return np.array(p), np.array(v), np.array(acc)

    def _output(self, index, t):
        if self._kinds[index] == guard_module.REFERENCE:
            return self._reference(t)
        return self._at(self._controls[index], t - self._starts[index])


def smooth(steps=150, scale=1.0):
    t = DT * np.arange(steps)[:, None]
    phases = np.linspace(0.0, 1.0, JOINTS)
    return scale * 0.3 * (1.0 - np.cos(1.5 * t + phases)) * np.linspace(1.0, 0.5, JOINTS)


def scenario(name):
    """Return (plan, reset) for a scenario; reset: (time, offset) or None."""
    plan = smooth()
    if name == 'outlier':
        plan[20, 1] += 0.3
        return plan, None
    if name == 'too_fast':
        return smooth(scale=4.0), None
    if name == 'reset_moving':
        return plan, (0.6, 0.0)
    return plan, (0.6, 0.05)         # step


def run(name, law, jerk=4000.0):
    plan, reset = scenario(name)
    follower = PlanFollower(JOINTS, guard_period_s=TICK, velocity_limits=VELOCITY,
                            acceleration_limits=ACCELERATION)
    if law == 'ruckig':
        follower._rate_guard = RuckigGuard(
            JOINTS, TICK, follower._reference, follower._reference_many,
            velocity_limit_rad_s=VELOCITY, acceleration_limit_rad_s2=ACCELERATION,
            jerk_rad_s3=jerk)
    plain = PlanFollower(JOINTS)
    for f in (follower, plain):
        f.reset(0.0, plan[0])
        f.set_plan(0.0, 0.0, DT, plan)
    times = 0.0004 + TICK * np.arange(1200)
    out, ref, costs, guarded = [], [], [], []
    for t in times:
        if reset is not None and abs(t - reset[0]) < TICK / 2:
            for f in (follower, plain):
                q = (f.sample(t)[0] if f is plain else out[-1][0]) + reset[1]
                f.reset(t, q)
                f.set_plan(t, t, TICK, np.repeat(q[None], 2, axis=0))
        start = time.perf_counter()
        sample = follower.sample(float(t))
        costs.append(time.perf_counter() - start)
        guarded.append(follower.rate_guard_active)
        out.append(sample)
        ref.append(plain.sample(float(t)))
    q = np.array([o[0] for o in out])
    qdd = np.array([o[2] for o in out])
    q_ref = np.array([r[0] for r in ref])
    guarded = np.array(guarded)
    costs = np.array(costs)
    lag = np.abs(q - q_ref).max(axis=1)[guarded] if guarded.any() else np.zeros(1)
    return {'guarded_ms': float(guarded.sum() * TICK * 1e3),
            'lag_max_mrad': float(lag.max() * 1e3),
            'lag_rms_mrad': float(np.sqrt(np.mean(lag ** 2)) * 1e3),
            'max_qdd_step_per_tick': float(np.max(np.abs(np.diff(qdd, axis=0)))),
            'us_per_guarded_sample': float(np.median(costs[guarded]) * 1e6)
            if guarded.any() else 0.0,
            'us_per_plain_sample': float(np.median(costs[~guarded]) * 1e6),
            'back_on_plan': bool(not guarded[-1]),
            'law_failures': int(getattr(follower._rate_guard, 'failures', 0))}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--repeats', type=int, default=3)
    args = parser.parse_args()
    rows = {}
    for name in ('outlier', 'too_fast', 'reset_moving', 'step'):
        for law, jerk in (('own', None), ('ruckig', 4000.0), ('ruckig', 16000.0)):
            key = f'{name}/{law}' + (f'/j{int(jerk)}' if jerk else '')
            results = [run(name, law, jerk or 0.0) for _ in range(args.repeats)]
            row = dict(results[0])
            for cost in ('us_per_guarded_sample', 'us_per_plain_sample'):
                values = [r[cost] for r in results]
                row[cost] = f'{min(values):.1f}-{max(values):.1f}'
            rows[key] = row
    print(json.dumps(rows, indent=1))


if __name__ == '__main__':
    main()
