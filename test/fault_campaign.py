"""
The fault campaign (issue 13): many random bad chunks over the real topics, the output checked.

``run_campaign`` starts the chain in sim time (faults_harness.unhurried_chain), drives the arm
through its states (moving, stopping and at rest with the policy silent, ramping toward a far
start, holding), and in each publishes random chunks from the whole input space: shapes, joint
names, stamps (past, future, equal, invalid nanoseconds), time_from_start patterns, values over
the float range (subnormals, +-1e308, NaN, inf, 1e3, degrees for radians, offsets up to 1 rad),
Float64MultiArray layouts and byte-corrupted CDR (published raw). It returns the counts; the
checks (alive, finite, continuous, within the position limits, never toward an absurd target)
are in ``check_output``. CI runs a few hundred chunks (test_faults_campaign.py), the benchmark
(benchmarks/fault_campaign.py) 10 000.
"""

from collections import Counter

from faults_harness import (ChunkInjector, ClosedLoop, float64_array, good_actions,
                            OutputProbe, trajectory, unhurried_chain)
from lipo_ros.conversions import seconds_to_time
from lipo_ros.core.guard import POSITION_TOLERANCE_RAD, VELOCITY_TOLERANCE_RAD_S
from node_harness import DT, JOINTS, run_for, TICK
import numpy as np
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from std_srvs.srv import Trigger

LOWER = [-1.0, -1.2, -0.8]
UPPER = [1.2, 1.0, 1.3]
LIMITS = [Parameter('position_lower_rad', value=LOWER),
          Parameter('position_upper_rad', value=UPPER),
          Parameter('velocity_limit_rad_s', value=[2.0, 2.0, 2.0]),
          Parameter('acceleration_limit_rad_s2', value=[20.0, 20.0, 20.0])]
# (the same values as arrays below)
SPECIAL_VALUES = (np.nan, np.inf, -np.inf, 1e308, -1e308, 5e-324, -5e-324, 1e3, -1e3, 12.6)
# Per-tick output bounds (issue 13): with limits configured, every 400 Hz command is within
# them: |qd| <= V, |qdd| <= A and |qd change| <= A x tick, to LIMIT_TOLERANCE (relative:
# rounding, and the plan between the rate guard's 400 Hz check points). The first runs of
# this campaign measured velocity steps of 0.22-0.26 rad/s in one tick (86-102 rad/s^2) with
# the 20 rad/s^2 limit on; the causes (test_faults_campaign.py has them) were plans whose
# samples broke the limits (the QP's fallback without them, 535 rad/s^2 from one outlier
# sample) and the quintic through samples at the limit (up to 1.25x between samples); the
# interpolator's rate guard (core/guard.py) now holds the limits whatever the plan does.
# Without limits the plan is followed at its own rates; the bounds are the rate guard's
# continuity tolerances: position against the commanded velocity (trapezoid rule; a jump
# breaks it by its size, fast motion does not: seed 7674, 0.0108 rad per tick at 4.33 rad/s,
# 1e-7 off) and velocity against the commanded acceleration. Both also hold with limits.
LIMIT_TOLERANCE = 1e-3
POSITION_JUMP_RAD = POSITION_TOLERANCE_RAD
VELOCITY_JUMP_RAD_S = VELOCITY_TOLERANCE_RAD_S
VELOCITY_LIMIT_RAD_S = np.array([2.0, 2.0, 2.0])
ACCELERATION_LIMIT_RAD_S2 = np.array([20.0, 20.0, 20.0])
# The arm stays near the truth's range plus a ramp (max_ramp_distance_rad 3.2): a chunk of
# 1e3 rad or of degrees that was followed would leave it.
SANE_POSITION_RAD = 4.5
PHASES = ('moving', 'stopping', 'at_rest', 'ramping', 'holding')


def _values(rng, t_obs):
    actions = good_actions(t_obs)
    kind = rng.integers(6)
    if kind == 0:      # special values at random places
        count = rng.integers(1, 10)
        rows, cols = rng.integers(50, size=count), rng.integers(3, size=count)
        actions[rows, cols] = rng.choice(SPECIAL_VALUES, size=count)
    elif kind == 1:    # degrees instead of radians
        actions = np.degrees(actions)
    elif kind == 2:    # one value everywhere, from the whole float range
        actions[:] = rng.choice(SPECIAL_VALUES)
    elif kind == 3:    # a plausible offset: sub-threshold jumps, ramp targets, beyond limits
        actions = actions + rng.uniform(-1.0, 1.0, 3) * rng.choice([0.05, 0.3, 1.0])
    elif kind == 4:    # random floats of any magnitude
        actions = rng.standard_normal(actions.shape) * 10.0 ** rng.integers(-300, 300)
    return actions


def _message(rng, now_s):
    """Return (kind, message or bytes) for one random chunk."""
    t_obs = now_s - rng.choice([0.05, 0.1, 0.3])
    kind = str(rng.choice(['values', 'shape', 'names', 'stamp', 'timing', 'array', 'cdr']))
    if kind == 'values':
        return kind, trajectory(t_obs, _values(rng, t_obs))
    if kind == 'shape':
        rows, cols = int(rng.integers(0, 120)), int(rng.integers(0, 6))
        names = (JOINTS + ['j4', 'j5', 'j6'])[:cols]
        return kind, trajectory(t_obs, good_actions(t_obs, max(rows, 1))[:rows, :1].repeat(
            cols, axis=1) if cols else np.zeros((rows, 0)), names=names)
    if kind == 'names':
        names = list(rng.choice(JOINTS + ['elbow', '', 'j1'], size=3))
        return kind, trajectory(t_obs, good_actions(t_obs), names=names)
    if kind == 'stamp':
        msg = trajectory(t_obs, good_actions(t_obs))
        choice = rng.integers(5)
        if choice == 0:
            msg.header.stamp = seconds_to_time(now_s - rng.uniform(0, 50))
        elif choice == 1:
            msg.header.stamp = seconds_to_time(now_s + rng.uniform(0, 50))
        elif choice == 2:
            msg.header.stamp.nanosec = int(rng.integers(10 ** 9, 2 ** 32))   # invalid
        elif choice == 3:
            msg.header.stamp.sec = int(rng.integers(-2 ** 31, 2 ** 31))
        # choice 4: the same stamp twice (equal to the last one), sent below as is
        return kind, msg
    if kind == 'timing':
        offsets = DT * np.arange(50)
        choice = rng.integers(4)
        if choice == 0:
            offsets = offsets[::-1].copy()
        elif choice == 1:
            offsets = offsets + rng.uniform(-0.01, 0.01, 50)
        elif choice == 2:
            offsets = np.zeros(50)
        else:
            offsets = offsets * rng.choice([0.5, 1.5, 1e6])
        return kind, trajectory(t_obs, good_actions(t_obs), offsets=np.abs(offsets))
    if kind == 'array':
        data = _values(rng, t_obs)
        dims = [(50, 3), (3, 50), (150,), (), (49, 3), (50, 3, 1)][rng.integers(6)]
        return kind, float64_array(data, dims, data_offset=int(rng.choice([0, 0, 3])))
    good = serialize_message(trajectory(t_obs, _values(rng, t_obs)))
    corrupted = bytearray(good)
    for _ in range(int(rng.integers(1, 20))):
        corrupted[int(rng.integers(len(corrupted)))] = int(rng.integers(256))
    if rng.random() < 0.3:
        corrupted = corrupted[:int(rng.integers(len(corrupted)))]
    return kind, bytes(corrupted)


class Campaign:
    """The chain, the injector and the counts of one campaign."""

    def __init__(self, env, seed, limits):
        extra = LIMITS if limits else []
        (self.receiver, self.smoother, self.interpolator, self.policy, self.clock,
         self.recorder) = unhurried_chain(env, extra=extra)
        self.env = env
        self.limits = limits
        self.policy._infer = ClosedLoop(self.interpolator, seed=seed)
        self.probe = OutputProbe(self.interpolator)
        self.injector = ChunkInjector(env)
        self.rng = np.random.default_rng(seed)
        self.sent = Counter()
        self.phases = Counter()
        self.phase_starts = []      # (sim time, phase)

    def _publish(self, msg):
        if isinstance(msg, bytes):
            self.injector.trajectory.publish(msg)
        else:
            self.injector.publish(msg)

    def _enter(self, phase):
        smoother, policy = self.smoother, self.policy
        if smoother.timeline.holding:
            smoother._on_resume(Trigger.Request(), Trigger.Response())
        policy.enabled = phase in ('moving', 'ramping')
        if phase == 'holding':
            smoother._on_hold(Trigger.Request(), Trigger.Response())
        elif phase == 'at_rest':
            run_for(self.env, self.clock, 2.5)      # the plan runs out, the stop comes to rest
        elif phase == 'ramping':
            # At rest, then a good chunk far from the arm: a start-up ramp toward it.
            policy.enabled = False
            run_for(self.env, self.clock, 2.5)
            here = self.interpolator.last_command[1]
            target = np.clip(here + self.rng.uniform(-0.6, 0.6, 3), np.array(LOWER) + 0.1,
                             np.array(UPPER) - 0.1)
            t_obs = self.clock.now_s - 0.05
            self._publish(trajectory(t_obs, np.tile(target, (50, 1))))
            run_for(self.env, self.clock, 0.2)
            policy.enabled = True
        else:
            run_for(self.env, self.clock, 0.3)

    def run(self, num_chunks, chunks_per_phase=20):
        """Send num_chunks random chunks, chunks_per_phase in each arm state in turn."""
        run_for(self.env, self.clock, 0.5)
        sent = 0
        while sent < num_chunks:
            phase = PHASES[(sent // chunks_per_phase) % len(PHASES)]
            self.phase_starts.append((self.clock.now_s, phase))
            self._enter(phase)
            for _ in range(min(chunks_per_phase, num_chunks - sent)):
                kind, msg = _message(self.rng, self.clock.now_s)
                self._publish(msg)
                self.sent[kind] += 1
                self.phases[phase] += 1
                sent += 1
                run_for(self.env, self.clock, TICK * int(self.rng.integers(1, 6)))
        run_for(self.env, self.clock, 0.3)

    def rejects(self):
        """Return the reject counts by reason (receiver and smoother together)."""
        return self.receiver.rejects.counts + self.smoother.rejects.counts


def check_output(campaign):
    """Assert the 400 Hz output was alive, finite, continuous and within the limits."""
    t, q, qd, qdd = campaign.probe.arrays()
    assert t.size > 100, 'no output'
    # Alive to the end: the interpolator sampled within the last ticks of the run.
    assert t[-1] >= campaign.clock.now_s - 4 * TICK
    np.testing.assert_allclose(np.diff(t), TICK, rtol=0, atol=1e-6)
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))
    steps = [float(np.max(np.abs(np.diff(x, axis=0)))) for x in (q, qd, qdd)]
    worst_tick = int(np.argmax(np.max(np.abs(np.diff(qd, axis=0)), axis=1)))
    in_phase = [p for s, p in campaign.phase_starts if s <= t[worst_tick]]
    position_jump = float(np.max(np.abs(np.diff(q, axis=0)
                                        - 0.5 * (qd[1:] + qd[:-1]) * TICK)))
    velocity_jump = float(np.max(np.abs(np.diff(qd, axis=0)
                                        - 0.5 * (qdd[1:] + qdd[:-1]) * TICK)))
    assert position_jump < POSITION_JUMP_RAD, f'position jump {position_jump:.4g} rad'
    assert velocity_jump < VELOCITY_JUMP_RAD_S, f'velocity jump {velocity_jump:.4g} rad/s'
    ratios = {}
    if campaign.limits:
        slack = 1.0 + LIMIT_TOLERANCE
        ratios = {'speed': float(np.max(np.abs(qd) / VELOCITY_LIMIT_RAD_S)),
                  'acceleration': float(np.max(np.abs(qdd) / ACCELERATION_LIMIT_RAD_S2)),
                  'qd_step': float(np.max(np.abs(np.diff(qd, axis=0))
                                          / (ACCELERATION_LIMIT_RAD_S2 * TICK)))}
        for name, ratio in ratios.items():
            assert ratio <= slack, f'{name} {ratio:.4g} x its limit'
    assert np.max(np.abs(q)) < SANE_POSITION_RAD, 'the arm went toward an absurd target'
    violations = 0
    if campaign.limits:
        violations = int(np.count_nonzero((q < np.array(LOWER) - 1e-9)
                                          | (q > np.array(UPPER) + 1e-9)))
    assert violations == 0, f'{violations} samples outside the position limits'
    return {'ticks': int(t.size), 'max_q_step_rad': steps[0], 'max_position_jump_rad':
            position_jump, 'max_velocity_jump_rad_s': velocity_jump,
            'max_qd_step_rad_s': steps[1],
            'max_speed_over_limit': ratios.get('speed', 0.0),
            'max_acceleration_over_limit': ratios.get('acceleration', 0.0),
            'max_qd_step_over_limit': ratios.get('qd_step', 0.0),
            'guard_activations': campaign.interpolator.follower.num_guard_activations,
            'guarded_samples': campaign.interpolator.follower.num_guarded_samples,
            'max_qdd_step_rad_s2': steps[2], 'max_period_s': float(np.max(np.diff(t))),
            'max_speed_rad_s': float(np.max(np.abs(qd))),
            'max_acceleration_rad_s2': float(np.max(np.abs(qdd))),
            'limit_violations': violations,
            'max_qd_step_in': in_phase[-1] if in_phase else 'start-up'}
