"""
Invariants of the timing model (shared/timing-model.md), over random rates, latencies and phases.

These drive the core Timeline and PlanFollower the way the smoother and interpolator nodes do
(a 400 Hz interpolator that switches a plan in at its next tick after the chunk was processed,
samples point_time_from_start_s ahead) and check what the model promises, not the timeline's
own bookkeeping:

- nothing the interpolator may already have sampled (or sent ahead) changes at a switch, and
  the new plan equals the old one on every sample up to the switch knot, bit for bit;
- the delay window is the smallest that guarantees this: the switch knot is the window's last
  step whenever the window is longer than delay_steps;
- the blend zone keeps its configured length, shorter only where the chunk cannot hold it;
- a chunk arriving at the measured latency never finds the plan run out;
- the stop tail brings the arm to rest in its stated time;
- the output is continuous in q, qd and qdd across every switch.

Chunks are real-looking: a smooth motion plus per-chunk offsets of 0.02-0.2 rad on one or two
joints, a gripper-like step column, and up to 5 mrad of noise.
"""

from dataclasses import dataclass, field
import math
from typing import List

from hypothesis import given, HealthCheck, settings, strategies as st
from lipo_ros.core.chunk import validate_chunk
from lipo_ros.core.config import LipoConfig
from lipo_ros.core.follower import PlanFollower
from lipo_ros.core.plan import (DEFAULT_STOP_ACCELERATION_RAD_S2, HISTORY_STEPS,
                                MAX_STOP_TAIL_STEPS)
from lipo_ros.core.timeline import SWITCH_SUPPORT_STEPS, Timeline
import numpy as np
import pytest

TICK_S = 1.0 / 400.0
JOINTS = ('j1', 'j2', 'j3', 'gripper')
# The trajectory is probed this far either side of a switch: a C2 switch changes q, qd, qdd
# there by what 2e-9 s of the spline's own motion does (< 5 rad/s, 500 rad/s^2 and, on a
# gripper step at 50 Hz, 3e5 rad/s^3), a switch that is not C2 by the size of the offsets
# (0.02-0.2 rad: rad/s and tens of rad/s^2).
SWITCH_PROBE_S = 1e-9
SWITCH_TOLERANCES = (2e-8, 2e-6, 2e-3)


def motion(t):
    """Return the policy's intended smooth motion at times t, (N, 4)."""
    t = np.asarray(t, dtype=float)[:, None]
    phase = np.arange(4) * 0.9
    return 0.3 * np.sin(0.8 * t + phase) + 0.1 * np.sin(2.1 * t + 2 * phase)


@dataclass
class RealLookingPolicy:
    """Answers a request after a latency with the motion, offsets, a gripper step and noise."""

    config: LipoConfig
    latency_s: float
    jitter_steps: float
    seed: int
    pending: list = field(default_factory=list)

    def __post_init__(self):
        self.rng = np.random.default_rng(self.seed)

    def request(self, t_obs: float) -> None:
        config = self.config
        steps = config.chunk_length_steps
        times = t_obs + config.action_period_s * np.arange(steps)
        actions = motion(times)
        # One or two joints offset by 0.02-0.2 rad (a policy's chunk-to-chunk disagreement).
        offset_joints = self.rng.choice(3, size=self.rng.integers(1, 3), replace=False)
        actions[:, offset_joints] += (self.rng.uniform(0.02, 0.2, offset_joints.size)
                                      * self.rng.choice([-1.0, 1.0], offset_joints.size))
        # The gripper closes or opens (a step) at a random step of some chunks.
        if self.rng.random() < 0.5:
            at = int(self.rng.integers(1, steps))
            actions[at:, 3] += self.rng.choice([-0.04, 0.04])
        actions += self.rng.uniform(-0.005, 0.005, actions.shape)
        jitter = self.rng.uniform(-1.0, 1.0) * self.jitter_steps * config.action_period_s
        latency = max(self.latency_s + jitter, 0.0)
        self.pending.append((t_obs + latency, t_obs, actions))

    def arrivals_until(self, t: float):
        ready = sorted((p for p in self.pending if p[0] <= t), key=lambda p: p[0])
        self.pending = [p for p in self.pending if p[0] > t]
        return ready


@dataclass
class Switch:
    """One plan switch at the interpolator, with what the model needs to check it."""

    outcome: object
    previous_plan: object
    arrival_s: float
    t_first_unused_s: float
    switch_s: float
    old_samples: np.ndarray       # the old trajectory at dense times before the switch
    new_samples: np.ndarray       # the follower's trajectory at the same times after it
    dense_times: np.ndarray
    left: tuple                   # (q, qd, qdd) just before the switch time
    right: tuple                  # and just after it


@dataclass
class Run:
    config: LipoConfig
    timeline: Timeline
    switches: List[Switch] = field(default_factory=list)
    samples: list = field(default_factory=list)    # (t, q, qd, qdd) at 400 Hz
    rejects: list = field(default_factory=list)
    request_times: list = field(default_factory=list)


def drive(config: LipoConfig, policy, duration_s: float, processing_s: float = 0.0,
          stop_answering_s: float = math.inf, obs_phase_s: float = 0.0,
          latest_handoff: bool = False) -> Run:
    """
    Run timeline + follower like the nodes for duration_s (all times simulated).

    A plan reaches the interpolator processing_s after its chunk arrived and switches in at
    the next 400 Hz tick; with ``latest_handoff`` it reaches it as late as the timeline allows
    for (max(commit_lookahead_s, processing_s) after arrival), the worst case.
    """
    timeline = Timeline(config)
    q0 = motion(np.array([0.0]))[0]
    timeline.reset(0.0, q0)
    follower = PlanFollower(config.num_joints)
    follower.reset(0.0, q0)
    run = Run(config, timeline)
    lead = config.command_lead_s
    handed = []    # (time the plan reaches the interpolator, outcome, previous plan, arrival)
    last_sample = -math.inf
    action_ticks = 0
    for k in range(int(round(duration_s / TICK_S)) + 1):
        t = k * TICK_S
        for arrival, t_obs, actions in policy.arrivals_until(t):
            previous = timeline.plan
            try:
                chunk = validate_chunk(actions, t_obs, config)
                outcome = timeline.on_chunk(arrival, chunk, processing_s)
            except Exception as error:   # noqa: B902 - every reject is recorded and checked
                run.rejects.append((arrival, error))
                continue
            delay = (max(config.commit_lookahead_s, processing_s) if latest_handoff
                     else processing_s)
            handed.append((arrival + delay, outcome, previous, arrival))
        while handed and handed[0][0] <= t:
            handoff, outcome, previous, arrival = handed.pop(0)
            plan = outcome.plan
            t_first = max(last_sample + 1e-9, (handoff if latest_handoff else t) + lead)
            dense = t_first + np.linspace(0.0, 2.0 * config.action_period_s, 41)
            old = np.array([follower.sample(x)[0] for x in dense])
            switch_s = follower.set_plan(t_first, plan.start_time_s, plan.dt_s, plan.steps)
            new = np.array([follower.sample(x)[0] for x in dense])
            left = follower.sample(switch_s - SWITCH_PROBE_S)
            right = follower.sample(switch_s + SWITCH_PROBE_S)
            run.switches.append(Switch(outcome, previous, arrival, t_first, switch_s, old, new,
                                       dense, left, right))
        while action_ticks * config.action_period_s <= t + 1e-12:
            t_action = action_ticks * config.action_period_s
            result = timeline.tick(t_action)
            if result.request_chunk:
                run.request_times.append(t_action)
                if t_action < stop_answering_s:
                    policy.request(t_action + obs_phase_s)
            action_ticks += 1
        sample_t = t + lead
        q, qd, qdd = follower.sample(sample_t)
        last_sample = sample_t
        run.samples.append((sample_t, q, qd, qdd))
    return run


def config_for(rate_hz: int, latency_steps: float) -> LipoConfig:
    """Return the package's settings for a policy like the ones at this rate."""
    if rate_hz == 10:     # Diffusion-Policy-like: 16 actions at 10 Hz
        shape = {'chunk_length_steps': 16, 'delay_steps': 1, 'blend_end_steps': 4,
                 'execution_horizon_steps': 8}
    else:   # pi0-like (50 actions at 50 Hz) and ACT-like (50 at 30 Hz, the defaults)
        shape = {'chunk_length_steps': 50, 'delay_steps': 5, 'blend_end_steps': 10}
    return LipoConfig(joint_names=JOINTS, action_period_s=1.0 / rate_hz,
                      passthrough_joints=('gripper',),
                      initial_latency_s=latency_steps / rate_hz, **shape)


timing_cases = st.tuples(
    st.sampled_from([10, 30, 50]),
    st.floats(0.0, 1.0),            # latency: fraction of the longest the chunk supports
    st.sampled_from([0.0, 1.0]),    # +- jitter in steps
    st.floats(0.0, 0.004),          # processing time, s
    st.floats(0.0, 0.99),           # observation phase off the grid, in steps
    st.integers(0, 2 ** 16))


def _checks_for(case, latest_handoff=False):
    rate, latency_fraction, jitter, processing, phase, seed = case
    config = config_for(rate, 0.0)
    dt = config.action_period_s
    # Up to 12 steps, or as long as the chunk leaves a blend and a step after it (after the
    # support knot, and one step lost to resampling an off-grid chunk).
    longest = min(12.0, config.chunk_length_steps - 3 - SWITCH_SUPPORT_STEPS - 1
                  - config.min_blend_steps - jitter
                  - (config.commit_lookahead_s + processing + config.command_lead_s) / dt)
    latency_steps = latency_fraction * longest
    config = config.replace(initial_latency_s=latency_steps * dt)
    policy = RealLookingPolicy(config, latency_steps * dt, jitter, seed)
    run = drive(config, policy, 60 * dt + 1.0, processing, obs_phase_s=phase * dt,
                latest_handoff=latest_handoff)
    return config, run


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(timing_cases, st.booleans())
def test_a_switch_never_changes_what_was_sampled_and_the_window_is_the_smallest(
        case, latest_handoff):
    config, run = _checks_for(case, latest_handoff)
    chunk_switches = [s for s in run.switches if not s.outcome.ramp]
    assert chunk_switches, 'the run must switch plans'
    for switch in chunk_switches:
        # Nothing the interpolator sampled or sent ahead changes: the trajectory before the
        # switch is the old one, bit for bit.
        before = switch.dense_times < switch.switch_s
        np.testing.assert_array_equal(switch.new_samples[before], switch.old_samples[before])
        plan, previous = switch.outcome.plan, switch.previous_plan
        dt = config.action_period_s
        # The first knot at or after the switch, and the one after it (whose derivatives the
        # connecting segment ends on), are samples of the old plan...
        knot = math.ceil((switch.switch_s - plan.start_time_s) / dt - 1e-9)
        committed = knot + SWITCH_SUPPORT_STEPS
        delay = switch.outcome.delay_steps
        # ... inside the frozen window (the plan reached the interpolator within the
        # processing time the timeline was told) ...
        assert committed <= delay
        # ... and the new plan equals the old one up to them, bit for bit.
        shift = int(round((plan.start_time_s - previous.start_time_s) / dt))
        np.testing.assert_array_equal(
            plan.samples[:HISTORY_STEPS + committed + 1],
            previous.positions_at_steps(shift - HISTORY_STEPS, HISTORY_STEPS + committed + 1))
        # The smallest window that guarantees this: when the plan comes as late as allowed
        # for, one step less would leave a committed sample free to change.
        if latest_handoff and delay > config.delay_steps:
            assert committed == delay, (committed, delay)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(timing_cases)
def test_the_blend_keeps_its_length_and_the_output_is_c2_across_switches(case):
    config, run = _checks_for(case)
    blend_length = config.blend_end_steps - config.delay_steps
    for switch in run.switches:
        outcome = switch.outcome
        if outcome.ramp:
            continue
        steps = outcome.q_new.shape[0]
        expected = max(min(blend_length, steps - 2 - outcome.delay_steps),
                       config.min_blend_steps)
        blend = outcome.blend_end_steps - outcome.delay_steps
        if blend != expected:
            # Longer only for a gap the configured zone cannot blend within the transition
            # limits (core/config.py): at 30 Hz from 0.217 rad (chunks whose offsets of up to
            # 0.2 rad point in opposite directions), at 50 Hz (a 0.1 s zone) from 0.078 rad.
            zone_s = expected * config.action_period_s
            threshold = min(0.9 * config.transition_max_velocity_rad_s * zone_s / 1.875,
                            0.9 * config.transition_max_acceleration_rad_s2 * zone_s ** 2
                            / (10.0 / math.sqrt(3.0)))
            d = outcome.delay_steps
            assert blend > expected
            # q_ref[d] is the plan one step before the gap is measured: half the threshold.
            assert np.max(np.abs(outcome.q_new[d + 1] - outcome.q_ref[d])) > 0.5 * threshold
        for left, right, tolerance in zip(switch.left, switch.right, SWITCH_TOLERANCES):
            np.testing.assert_allclose(right, left, rtol=0, atol=tolerance)


@pytest.mark.parametrize('latency_steps', range(0, 13))
def test_blend_zone_keeps_its_configured_length_at_latencies_of_0_to_12_steps(latency_steps):
    config = config_for(30, latency_steps)
    policy = RealLookingPolicy(config, latency_steps * config.action_period_s, 0.0, 7)
    run = drive(config, policy, 3.0)
    outcomes = [s.outcome for s in run.switches if not s.outcome.ramp]
    assert len(outcomes) >= 4
    for outcome in outcomes:
        assert outcome.delay_steps >= max(config.delay_steps, latency_steps)
        assert outcome.blend_end_steps - outcome.delay_steps == (
            config.blend_end_steps - config.delay_steps)
    assert not run.rejects


@pytest.mark.parametrize('rate_hz, latency_s, expected_delay', [
    (10, 0.1, 3),      # DP-like: 0.1 s + 12.5 ms of processing and lead -> 2 steps, + 1
    (10, 0.25, 4),
    (30, 0.2, 8),      # 6 steps + 12.5 ms -> 7, + 1
    (50, 0.1, 7),      # pi0-like: 5 steps + 12.5 ms -> 6, + 1
])
def test_the_frozen_window_adds_at_most_the_commit_horizon_to_the_latency(
        rate_hz, latency_s, expected_delay):
    config = config_for(rate_hz, latency_s * rate_hz)
    dt = config.action_period_s
    policy = RealLookingPolicy(config, latency_s, 0.0, 3)
    run = drive(config, policy, 40 * dt + 1.0)
    horizon = config.commit_lookahead_s + config.command_lead_s
    delays = {s.outcome.delay_steps for s in run.switches if not s.outcome.ramp}
    assert delays == {max(config.delay_steps, expected_delay)}
    assert max(delays) <= math.ceil((latency_s + horizon) / dt - 1e-9) + 1


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from([10, 30, 50]), st.floats(0.0, 1.0), st.integers(0, 2 ** 16))
def test_chunks_at_the_measured_latency_never_starve_and_the_stop_comes_to_rest(
        rate_hz, latency_fraction, seed):
    config = config_for(rate_hz, 0.0)
    dt = config.action_period_s
    # With one request outstanding the next chunk is asked for when the last one arrived at
    # the latest, so chunks at latency L keep the plan going only if 2 L < (H - 1) dt; this
    # draws every latency up to 90 % of that (and the window must leave a blend).
    horizon_steps = (config.commit_lookahead_s + config.command_lead_s) / dt
    latency_steps = latency_fraction * min(
        0.9 * (config.chunk_length_steps - 1) / 2,
        config.chunk_length_steps - 3 - config.min_blend_steps - horizon_steps)
    config = config.replace(initial_latency_s=latency_steps * dt)
    answer_for_s = 30 * dt + 0.5
    policy = RealLookingPolicy(config, latency_steps * dt, 0.0, seed)
    run = drive(config, policy,
                answer_for_s + (config.chunk_length_steps + 4) * dt + 1.5,
                stop_answering_s=answer_for_s)
    timeline = run.timeline
    # While the policy answers, the plan never runs out: a stop only after it went silent.
    assert timeline.starvation_events == 1
    last_arrival = max(s.arrival_s for s in run.switches)
    plan = timeline.plan
    assert plan.motion_end_time_s >= last_arrival
    # The stop tail: at rest after it (at least stop_tail_steps + 2 steps; longer only as far
    # as the stop deceleration asks: on the smoothed joints it decelerates within
    # DEFAULT_STOP_ACCELERATION_RAD_S2, or within what the executed samples before it already
    # did, which no stop can undo).
    tail_steps = plan.num_steps - plan.motion_steps
    assert plan.rest_time_s == pytest.approx(plan.motion_end_time_s + tail_steps * dt)
    assert config.stop_tail_steps + 2 <= tail_steps <= MAX_STOP_TAIL_STEPS + 2
    smoothed = config.smoothed_joint_mask
    second = np.abs(np.diff(plan.samples[:, smoothed], n=2, axis=0)) / dt ** 2
    tail_rows = HISTORY_STEPS + plan.motion_steps - 1
    seam = second[tail_rows - 2:tail_rows].max(axis=0)
    assert np.all(second[tail_rows:].max(axis=0)
                  <= np.maximum(DEFAULT_STOP_ACCELERATION_RAD_S2, seam) + 1e-9)
    at_rest = [s for s in run.samples if s[0] >= plan.rest_time_s + 1e-9]
    assert at_rest
    final = plan.final_position
    for _, q, qd, qdd in at_rest:
        np.testing.assert_allclose(q, final, rtol=0, atol=1e-12)
        assert np.max(np.abs(qd)) == 0.0 and np.max(np.abs(qdd)) == 0.0


@pytest.mark.parametrize('rate_hz', [10, 30, 50])
@pytest.mark.parametrize('latency_fraction', [0.4, 0.7, 1.0])
def test_the_request_lead_alone_keeps_the_plan_going_at_the_measured_latency(
        rate_hz, latency_fraction):
    # No closed-loop rate (execution_horizon_steps = H): only the lead rule asks for chunks,
    # when the plan's chunk part ends within latency + blend + margin. A chunk then arrives
    # with the blend and the margin to spare, for every latency that leaves the next request
    # after the arrival: 2 L <= (H - 1 - b) dt - margin (90 % of that here).
    config = config_for(rate_hz, 0.0)
    config = config.replace(execution_horizon_steps=config.chunk_length_steps)
    dt = config.action_period_s
    longest_s = 0.9 * ((config.chunk_length_steps - 1 - config.blend_end_steps) * dt
                       - config.request_margin_s) / 2
    latency_s = latency_fraction * longest_s
    config = config.replace(initial_latency_s=latency_s)
    policy = RealLookingPolicy(config, latency_s, 0.0, rate_hz)
    answer_for_s = 6 * config.chunk_length_steps * dt
    run = drive(config, policy, answer_for_s + 0.5, stop_answering_s=answer_for_s)
    moving_until = max(s.arrival_s for s in run.switches)
    assert len(run.switches) >= 4
    assert run.timeline.starvation_events == 0 or (
        run.timeline.plan.motion_end_time_s >= moving_until)
    # Every chunk came while the previous plan was still on its chunk part.
    for switch in run.switches[1:]:
        assert switch.arrival_s <= switch.previous_plan.motion_end_time_s + 1e-9
