"""The offline runner: node semantics in simulated time (timeline, hand-over, rejects)."""

import math

from lipo_ros import metrics
from lipo_ros.core.chunk import validate_chunk
from lipo_ros.core.config import LipoConfig
from lipo_ros.core.follower import PlanFollower
from lipo_ros.core.plan import HISTORY_STEPS
from lipo_ros.core.timeline import Timeline
from lipo_ros.offline import (ChunkSource, format_summary, OfflineRunner, RecordedChunk,
                              RecordedStream, summarize)
import numpy as np
import pytest

JOINTS = ('j1', 'j2', 'j3')
DT = 1.0 / 30.0
RATE_HZ = 400.0
TICK_S = 1.0 / RATE_HZ
# Bounds are enforced by clipping in the solver; float sums add at most a few ulps.
BOUND_ATOL = 1e-12


def truth(t, joints=3):
    """Return a smooth motion with a fast swing, like a throw."""
    t = np.asarray(t, dtype=float)[..., None]
    phase = np.arange(joints) * 0.7
    return 0.4 * np.sin(1.3 * t + phase) + 0.25 * np.sin(4.0 * t + 2 * phase)


def recorded_stream(count=8, latency_s=0.1, first_obs_s=0.5, period_steps=25, seed=0,
                    bias_rad=0.03, horizon=50):
    """Chunks of the true motion plus a per-chunk bias, observed every period_steps."""
    rng = np.random.default_rng(seed)
    chunks = []
    for k in range(count):
        obs = first_obs_s + k * period_steps * DT
        actions = truth(obs + DT * np.arange(horizon)) + rng.uniform(-1, 1, 3) * bias_rad
        chunks.append(RecordedChunk(arrival_s=obs + latency_s, obs_s=obs, positions=actions))
    return chunks


class ClosedLoopPolicy:
    """Answers each request after a fixed latency with a chunk observed at the request."""

    def __init__(self, latency_s=0.12, bias_rad=0.03, seed=1):
        self.latency_s = latency_s
        self.bias_rad = bias_rad
        self.rng = np.random.default_rng(seed)
        self.pending = []
        self.observed = []

    def observe(self, t, q):
        self.observed.append((t, q))

    def on_request(self, t):
        actions = truth(t + DT * np.arange(50)) + self.rng.uniform(-1, 1, 3) * self.bias_rad
        self.pending.append(RecordedChunk(arrival_s=t + self.latency_s, obs_s=t,
                                          positions=actions))

    def arrivals_until(self, t):
        due = [c for c in self.pending if c.arrival_s <= t]
        self.pending = [c for c in self.pending if c.arrival_s > t]
        return due


@pytest.fixture(scope='module')
def config():
    # The QP budget is wall time: a generous one keeps runs identical on a loaded machine.
    return LipoConfig(joint_names=JOINTS, solver_time_limit_s=1.0)


@pytest.fixture(scope='module')
def closed_loop(config):
    policy = ClosedLoopPolicy()
    result = OfflineRunner(config).run(policy, t_start_s=0.0, q0=truth(0.0), end_s=5.0)
    return policy, result


def test_the_policy_stand_in_implements_the_source_protocol():
    assert isinstance(ClosedLoopPolicy(), ChunkSource)
    assert isinstance(RecordedStream([]), ChunkSource)


def test_closed_loop_answers_requests_and_never_starves(closed_loop):
    policy, result = closed_loop
    assert len(result.accepted) >= 5
    assert result.starvation_events == 0
    assert result.rejects_by_reason == {}
    # Every request but possibly the last was answered by an accepted chunk.
    assert result.request_times_s.size - len(result.accepted) in (0, 1)
    # The observe hook saw the output position at each request: the latest command, which
    # is the trajectory command_lead_s after its tick.
    assert [t for t, _ in policy.observed] == result.request_times_s.tolist()
    t_obs, q_obs = policy.observed[2]
    lead = LipoConfig(joint_names=('a',)).command_lead_s
    index = int(np.flatnonzero(result.t_s <= t_obs + lead + 1e-9)[-1])
    np.testing.assert_allclose(q_obs, result.q[index], atol=0.0)


def test_output_arrays_have_the_documented_shapes(closed_loop):
    _, result = closed_loop
    num_samples, num_steps, num_chunks = result.t_s.size, result.action_t_s.size, len(
        result.accepted)
    assert num_samples == int(round(5.0 * RATE_HZ)) + 1
    for array in (result.q, result.qd, result.qdd):
        assert array.shape == (num_samples, 3) and array.dtype == np.float64
    assert result.action_q.shape == (num_steps, 3) and result.raw_q.shape == (num_steps, 3)
    np.testing.assert_allclose(np.diff(result.t_s), TICK_S, rtol=1e-9)
    np.testing.assert_allclose(np.diff(result.action_t_s), DT, rtol=1e-9)
    np.testing.assert_array_equal(result.raw_t_s, result.action_t_s)
    assert result.solve_time_s.shape == (num_chunks,)
    assert result.status.shape == (num_chunks,) and result.status.dtype.kind == 'U'
    assert result.max_abs_eps.shape == (num_chunks, 3)
    assert result.delay_steps.shape == (num_chunks,)
    assert np.all(result.delay_steps >= result.config.delay_steps)


def test_frozen_samples_and_history_equal_the_previous_plan_bit_for_bit(closed_loop):
    _, result = closed_loop
    for accepted in result.accepted:
        plan, old = accepted.outcome.plan, accepted.previous_plan
        d = accepted.outcome.delay_steps
        shift = int(round((plan.start_time_s - old.start_time_s) / DT))
        np.testing.assert_array_equal(
            plan.samples[:HISTORY_STEPS + d + 1],
            old.positions_at_steps(shift - HISTORY_STEPS, HISTORY_STEPS + d + 1))


def test_executed_plan_is_the_plan_in_force_at_each_step(closed_loop):
    _, result = closed_loop
    starts = [a.arrival_s for a in result.accepted]
    for t, q in zip(result.action_t_s, result.action_q):
        in_force = [a for a, arrival in zip(result.accepted, starts) if arrival <= t + 1e-12]
        if not in_force:
            continue
        plan = in_force[-1].outcome.plan
        step = int(round((t - plan.start_time_s) / DT))
        np.testing.assert_array_equal(q, plan.positions_at_steps(step, 1)[0])


def test_stream_passes_through_the_executed_samples(closed_loop):
    _, result = closed_loop
    # 400 Hz and 30 Hz ticks coincide every 0.1 s; the spline is exact at its knots. (The
    # samples are the trajectory command_lead_s after their ticks: none at the first action.)
    common = np.arange(0, result.action_t_s.size, 3)
    common = common[result.action_t_s[common] >= result.t_s[0]]
    stream_index = np.rint((result.action_t_s[common] - result.t_s[0]) / TICK_S).astype(int)
    np.testing.assert_allclose(result.q[stream_index], result.action_q[common], atol=1e-9)


def test_plans_switch_at_the_next_interpolator_tick_and_stay_c2(closed_loop):
    _, result = closed_loop
    switches = result.switch_times_s
    lead = switches - np.array([a.arrival_s for a in result.accepted])
    assert np.all(lead > 0.0) and np.all(lead <= TICK_S + 1e-9)
    # Continuity of the 400 Hz output: acceleration changes per tick are no larger at a plan
    # switch than the spline's own per-tick changes elsewhere (a jump would dwarf them).
    qdd_step = np.max(np.abs(np.diff(result.qdd, axis=0)), axis=1)
    at_switch = np.rint((switches - result.t_s[0]) / TICK_S).astype(int) - 1
    elsewhere = np.delete(qdd_step, at_switch)
    assert np.max(qdd_step[at_switch]) <= 1.5 * np.max(elsewhere)
    qd_step = np.max(np.abs(np.diff(result.qd, axis=0)))
    assert qd_step <= np.max(np.abs(result.qdd)) * TICK_S * 1.01 + 1e-9


def test_output_respects_the_bounds_and_is_smoother_than_raw(closed_loop, config):
    _, result = closed_loop
    assert result.max_bound_excess_rad() <= BOUND_ATOL
    zones = result.max_eps_by_zone()
    assert np.all(zones['blend'] <= config.array('eps_blend_rad') + BOUND_ATOL)
    assert np.all(zones['path'] <= config.array('eps_path_rad') + BOUND_ATOL)
    assert np.all(result.max_abs_eps <= config.array('eps_blend_rad') + BOUND_ATOL)
    raw = metrics.jerk_stats(result.raw_q, DT)['rms']
    smooth = metrics.jerk_stats(result.action_q, DT)['rms']
    assert raw / smooth > 3.0


def test_runner_produces_the_plans_of_the_timeline_driven_directly(config):
    chunks = recorded_stream(count=6)
    result = OfflineRunner(config).run_recorded(chunks)
    t_start = chunks[0].obs_s - DT
    timeline = Timeline(config)
    timeline.reset(t_start, chunks[0].positions[0])
    follower = PlanFollower(3)
    follower.reset(t_start, chunks[0].positions[0])
    for recorded, accepted in zip(chunks, result.accepted):
        outcome = timeline.on_chunk(recorded.arrival_s,
                                    validate_chunk(recorded.positions, recorded.obs_s, config))
        np.testing.assert_array_equal(outcome.plan.samples, accepted.outcome.plan.samples)
        assert outcome.plan.start_time_s == accepted.outcome.plan.start_time_s
    assert len(result.accepted) == len(chunks)
    # ... and the follower fed like the interpolator node gives the same stream (each sample
    # is the trajectory command_lead_s after its tick, where plans are taken over).
    switches = {a.switch_time_s: a.outcome.plan for a in result.accepted}
    expected = []
    for t in result.t_s:
        tick = t - config.command_lead_s
        for t_switch in [s for s in switches if abs(s - tick) < 1e-9]:
            plan = switches.pop(t_switch)
            follower.set_plan(t, plan.start_time_s, plan.dt_s, plan.steps)
        expected.append(follower.sample(t)[0])
    np.testing.assert_array_equal(np.array(expected), result.q)


def test_recorded_replay_ends_at_rest_after_the_last_chunk(config):
    chunks = recorded_stream(count=4)
    result = OfflineRunner(config).run_recorded(chunks)
    last_plan = result.accepted[-1].outcome.plan
    assert result.t_s[-1] >= last_plan.rest_time_s
    np.testing.assert_allclose(result.qd[-1], 0.0, atol=1e-12)
    np.testing.assert_allclose(result.q[-1], last_plan.final_position, atol=1e-12)
    # The recording stops, so the plan runs out once, into its smooth stop.
    assert result.starvation_events == 1
    # A recording ignores requests but they are still counted.
    assert result.request_times_s.size >= 1


def test_rejects_are_counted_by_reason_and_the_run_goes_on(config):
    chunks = recorded_stream(count=6)
    bad_values = chunks[1].positions.copy()
    bad_values[4, 1] = np.nan
    extra = [
        RecordedChunk(chunks[1].arrival_s + 0.001, chunks[1].obs_s + DT, bad_values),
        # Older than the chunk accepted just before it.
        RecordedChunk(chunks[2].arrival_s + 0.002, chunks[2].obs_s - 3 * DT,
                      chunks[2].positions),
        RecordedChunk(chunks[3].arrival_s + 0.001, chunks[3].obs_s + DT,
                      chunks[3].positions, joint_names=['j1', 'j2', 'elbow']),
        RecordedChunk(chunks[4].arrival_s + 0.001, chunks[4].obs_s + DT,
                      chunks[4].positions[:, :2]),
    ]
    result = OfflineRunner(config).run_recorded(chunks + extra)
    assert result.rejects_by_reason == {'joint_names': 1, 'non_finite': 1, 'out_of_order': 1,
                                        'wrong_shape': 1}
    assert len(result.accepted) == len(chunks)
    messages = {r.reason: r.message for r in result.rejected}
    assert 'elbow' in messages['joint_names'] or 'j3' in messages['joint_names']


def test_chunks_closer_than_half_a_period_wait_for_the_tick_and_newest_wins(config):
    chunks = recorded_stream(count=4)
    second = chunks[1]
    tick_grid = chunks[0].obs_s - DT        # the smoother's timer is on the reset grid
    arrival = tick_grid + (math.floor((second.arrival_s - tick_grid) / DT) + 0.2) * DT
    early = RecordedChunk(arrival, second.obs_s, second.positions)
    soon = RecordedChunk(arrival + 0.004, second.obs_s + DT, second.positions)
    newest = RecordedChunk(arrival + 0.008, second.obs_s + 2 * DT, second.positions)
    result = OfflineRunner(config).run_recorded([chunks[0], early, soon, newest] + chunks[2:])
    assert result.superseded == [soon]
    by_obs = {a.obs_s: a for a in result.accepted}
    assert by_obs[early.obs_s].processed_s == early.arrival_s
    next_tick = tick_grid + math.ceil((newest.arrival_s - tick_grid) / DT) * DT
    np.testing.assert_allclose(by_obs[newest.obs_s].processed_s, next_tick, atol=1e-9)
    np.testing.assert_allclose(by_obs[newest.obs_s].outcome.latency_s,
                               next_tick - newest.obs_s, atol=1e-9)
    assert len(result.accepted) == 5 and not result.rejected


def test_joint_names_map_columns_and_ignore_extra_joints(config):
    chunks = recorded_stream(count=4)
    order = [2, 0, 1]
    named = [RecordedChunk(c.arrival_s, c.obs_s,
                           np.column_stack([c.positions[:, order], np.ones(50)]),
                           joint_names=[JOINTS[i] for i in order] + ['gripper'])
             for c in chunks]
    plain = OfflineRunner(config).run_recorded(chunks)
    mapped = OfflineRunner(config).run_recorded(named)
    np.testing.assert_array_equal(mapped.action_q, plain.action_q)
    np.testing.assert_array_equal(mapped.q, plain.q)


def test_raw_stitching_takes_the_newest_chunk_held_at_its_end(config):
    flat = [RecordedChunk(0.6, 0.5, np.full((20, 3), 0.1)),
            RecordedChunk(1.2, 1.0, np.full((20, 3), 0.2))]
    result = OfflineRunner(config).run_recorded(flat, end_s=3.0)
    before_second = result.raw_t_s < 1.2 - 1e-9
    np.testing.assert_array_equal(result.raw_q[before_second], 0.1)
    np.testing.assert_array_equal(result.raw_q[~before_second], 0.2)
    # Off-grid stamps: the raw chunk is joined linearly between its actions.
    ramp = np.arange(20.0)[:, None] * np.ones(3) * 0.01
    off_grid_obs = 0.5 + 1.5 * DT
    result = OfflineRunner(config).run_recorded(
        [RecordedChunk(0.55, 0.5, np.zeros((20, 3))), RecordedChunk(0.6, off_grid_obs, ramp)],
        end_s=0.75)
    late = result.raw_t_s > 0.6
    assert np.count_nonzero(late) >= 4
    expected = 0.01 * (result.raw_t_s[late] - off_grid_obs) / DT
    np.testing.assert_allclose(result.raw_q[late], expected[:, None] * np.ones(3), rtol=1e-9)
    assert np.all(np.abs(expected / 0.01 % 1.0 - 0.5) < 1e-6)  # really between two actions


def test_position_limits_hold_at_the_output(config):
    limited = config.replace(position_lower_rad=(-0.55,) * 3, position_upper_rad=(0.55,) * 3)
    chunks = [RecordedChunk(c.arrival_s, c.obs_s, np.clip(c.positions, -0.55, 0.55))
              for c in recorded_stream(count=6)]
    result = OfflineRunner(limited).run_recorded(chunks)
    assert len(result.accepted) == 6
    assert np.all(np.abs(result.q) <= 0.55) and np.all(np.abs(result.action_q) <= 0.55)


def test_bypass_runs_the_raw_chunk_after_the_frozen_window(config):
    chunks = recorded_stream(count=6)
    smooth = OfflineRunner(config).run_recorded(chunks)
    bypass = OfflineRunner(config, smoothing_enabled=False).run_recorded(chunks)
    assert set(bypass.status) == {'bypass'}
    assert np.all(bypass.max_abs_eps == 0.0)
    assert not bypass.smoothing_enabled
    assert (metrics.jerk_stats(bypass.action_q, DT)['rms']
            > 3.0 * metrics.jerk_stats(smooth.action_q, DT)['rms'])


def test_solver_budget_can_be_replaced_for_a_run(config):
    runner = OfflineRunner(config, solver_time_limit_s=0.25)
    assert runner.config.solver_time_limit_s == 0.25
    assert runner.config.replace(solver_time_limit_s=1.0) == config


def test_handoff_delay_moves_the_switch(config):
    chunks = recorded_stream(count=3)
    result = OfflineRunner(config, handoff_delay_s=0.004).run_recorded(chunks)
    lead = result.switch_times_s - np.array([a.arrival_s for a in result.accepted])
    assert np.all(lead > 0.004) and np.all(lead <= 0.004 + TICK_S + 1e-9)


def test_summary_reports_raw_against_lipo(config):
    chunks = recorded_stream(count=6)
    bad = chunks[2].positions.copy()
    bad[0, 0] = np.inf
    result = OfflineRunner(config).run_recorded(
        chunks + [RecordedChunk(chunks[2].arrival_s + 0.01, chunks[2].obs_s + DT, bad)])
    summary = summarize(result)
    assert summary['accepted'] == 6 and summary['rejects'] == {'non_finite': 1}
    assert summary['jerk_rms_ratio'] > 3.0
    assert summary['max_bound_excess_rad'] <= BOUND_ATOL
    assert summary['solve_time_p50_s'] <= summary['solve_time_p99_s']
    text = format_summary(summary)
    for needle in ('RMS jerk', 'peak jerk', 'time stalled', 'max |eps|', 'p50 / p99',
                   "'non_finite': 1"):
        assert needle in text


def test_runner_rejects_unusable_arguments(config):
    with pytest.raises(ValueError, match='end_s'):
        OfflineRunner(config).run(ClosedLoopPolicy(), t_start_s=0.0, q0=np.zeros(3))
    with pytest.raises(ValueError, match='rate_hz'):
        OfflineRunner(config, rate_hz=math.nan)
    with pytest.raises(ValueError, match='no valid chunk'):
        OfflineRunner(config).run_recorded([RecordedChunk(0.1, 0.0, np.full((20, 3), np.nan))])
    with pytest.raises(ValueError, match='no chunks'):
        OfflineRunner(config).run_recorded([])
