"""The timeline: scheduling, delay windows, bounds, starvation, rejects, start-up and hold."""

import math

from lipo_ros.core import chunk as chunk_errors
from lipo_ros.core.chunk import validate_chunk
from lipo_ros.core.config import LipoConfig
from lipo_ros.core.plan import third_difference_matrix
from lipo_ros.core.qp import HISTORY_STEPS
from lipo_ros.core.timeline import (resample_by_fraction, STATE_MOVING, STATE_STOPPING,
                                    STATE_WAITING, Timeline)
import numpy as np
import pytest

JOINTS = ('j1', 'j2', 'j3')
DT = 1.0 / 30.0
# Bounds are enforced by clipping in the solver; float sums add at most a few ulps.
BOUND_ATOL = 1e-12


def truth(t, joints=3):
    """Return a smooth motion with a fast swing, like a throw."""
    t = np.asarray(t, dtype=float)[..., None]
    phase = np.arange(joints) * 0.7
    return 0.4 * np.sin(1.3 * t + phase) + 0.25 * np.sin(4.0 * t + 2 * phase)


class FakePolicy:
    """Answers requests after a latency with the true motion plus a per-chunk bias."""

    def __init__(self, config, latency_s=0.1, bias_rad=0.03, seed=0, joints=3, clip=None):
        self.config = config
        self.clip = clip
        self.offset = 0.0
        self.continue_from = None
        self.latency_s = latency_s
        self.bias_rad = bias_rad
        self.rng = np.random.default_rng(seed)
        self.joints = joints
        self.pending = []

    def request(self, t):
        if self.continue_from is not None:
            # A policy that sees the arm at rest where it stopped starts from there.
            self.offset = self.continue_from - truth(t, self.joints)
            self.continue_from = None
        self._request(t)

    def _request(self, t):
        times = t + DT * np.arange(self.config.chunk_length_steps)
        actions = (truth(times, self.joints) + self.offset
                   + self.rng.uniform(-1, 1, self.joints) * self.bias_rad)
        if self.clip is not None:
            actions = np.clip(actions, -self.clip, self.clip)
        self.pending.append((t + self.latency_s, t, actions))

    def arrivals(self, t):
        ready = [p for p in self.pending if p[0] <= t]
        self.pending = [p for p in self.pending if p[0] > t]
        return ready


def run(timeline, policy, t_start, duration_s, tick_s=1.0 / 400.0, answer_until=None):
    """Drive the timeline like the smoother node: ticks, requests, arrivals."""
    outcomes, ticks = [], []
    steps = int(round(duration_s / tick_s))
    for k in range(steps + 1):
        t = t_start + k * tick_s
        for t_arrival, t_obs, actions in policy.arrivals(t):
            chunk = validate_chunk(actions, t_obs, timeline.config)
            outcomes.append((t, timeline.plan, timeline.on_chunk(t, chunk)))
        result = timeline.tick(t)
        ticks.append((t, result))
        if result.request_chunk and (answer_until is None or t < answer_until):
            policy.request(t)
    return outcomes, ticks


def started_timeline(config, t0=0.0):
    timeline = Timeline(config)
    timeline.reset(t0, truth(t0, config.num_joints))
    return timeline


def test_stream_never_stalls_and_keeps_every_invariant():
    config = LipoConfig(joint_names=JOINTS)
    timeline = started_timeline(config)
    policy = FakePolicy(config, latency_s=0.12)
    outcomes, ticks = run(timeline, policy, 0.0, 6.0)

    assert len(outcomes) >= 6
    assert timeline.starvation_events == 0
    moving_from = outcomes[0][0] + 0.1
    assert all(r.state == STATE_MOVING for t, r in ticks if t > moving_from)

    for t_arrival, old_plan, outcome in outcomes:
        jerk = third_difference_matrix(HISTORY_STEPS + outcome.plan.motion_steps)
        plan = outcome.plan
        d = outcome.delay_steps
        assert d >= config.delay_steps
        assert plan.start_time_s <= t_arrival
        # Frozen window and history equal the old plan bit for bit.
        shift = int(round((plan.start_time_s - old_plan.start_time_s) / DT))
        old = old_plan.positions_at_steps(shift - HISTORY_STEPS, HISTORY_STEPS + d + 1)
        np.testing.assert_array_equal(plan.samples[:HISTORY_STEPS + d + 1], old)
        # Deviation within the blend / path bounds, zero on the frozen window.
        deviation = np.abs(plan.steps[:plan.motion_steps] - outcome.q_ref)
        assert np.all(deviation <= outcome.eps_bound + BOUND_ATOL)
        assert np.all(outcome.eps[:d + 1] == 0.0)
        if outcome.smooth is not None and not outcome.smooth.used_fallback:
            smoothed = plan.samples[:HISTORY_STEPS + plan.motion_steps]
            reference = np.vstack([plan.samples[:HISTORY_STEPS], outcome.q_ref])
            assert np.sum((jerk @ smoothed) ** 2) <= np.sum((jerk @ reference) ** 2) + 1e-12


def test_requests_follow_the_execution_horizon_with_one_outstanding():
    config = LipoConfig(joint_names=JOINTS, execution_horizon_steps=20)
    timeline = started_timeline(config)
    policy = FakePolicy(config, latency_s=0.1)
    outcomes, ticks = run(timeline, policy, 0.0, 4.0)
    request_times = np.array([t for t, r in ticks if r.request_chunk])
    # After start-up, one request per execution horizon, each answered before the next.
    intervals = np.diff(request_times[1:])
    np.testing.assert_allclose(intervals, 20 * DT, atol=2.0 / 400.0 + 1e-9)
    assert len(request_times) == len(outcomes) or len(request_times) == len(outcomes) + 1


def test_request_timeout_asks_again_when_unanswered():
    config = LipoConfig(joint_names=JOINTS, request_timeout_s=0.5)
    timeline = started_timeline(config)
    requests = [t for t in np.arange(0, 2.0, 0.01) if timeline.tick(t).request_chunk]
    np.testing.assert_allclose(requests, [0.0, 0.5, 1.0, 1.5], atol=0.011)


def test_starvation_ends_in_a_smooth_stop_and_resumes():
    config = LipoConfig(joint_names=JOINTS)
    timeline = started_timeline(config)
    policy = FakePolicy(config, latency_s=0.1)
    outcomes, ticks = run(timeline, policy, 0.0, 6.0, answer_until=2.0)
    assert timeline.starvation_events == 1
    assert sum(r.starvation_started for _, r in ticks) == 1
    states = [r.state for _, r in ticks]
    assert STATE_STOPPING in states and states[-1] == STATE_WAITING
    plan = timeline.plan
    # The stop tail decelerates to rest: last samples equal, velocity decreasing to zero.
    velocity = np.diff(plan.samples, axis=0) / DT
    np.testing.assert_array_equal(plan.samples[-1], plan.samples[-3])
    tail_speed = np.max(np.abs(velocity[HISTORY_STEPS + plan.motion_steps - 1:]), axis=1)
    assert tail_speed[-1] == 0.0 and tail_speed[0] > tail_speed[-3]
    accel = np.diff(plan.samples, 2, axis=0) / DT ** 2
    assert np.max(np.abs(accel)) < 20.0

    # Chunks come back from a policy that sees the arm where it stopped: motion resumes
    # from the held state, the first steps equal to it.
    held = plan.final_position.copy()
    policy.continue_from = held
    outcomes, ticks = run(timeline, policy, 6.0, 4.0)
    first = outcomes[0][2]
    assert not first.ramp
    np.testing.assert_array_equal(first.plan.samples[:HISTORY_STEPS + first.delay_steps + 1],
                                  np.repeat(held[None], HISTORY_STEPS + first.delay_steps + 1, 0))
    assert ticks[-1][1].state == STATE_MOVING
    assert timeline.starvation_events == 1


def test_rejects_keep_the_running_plan():
    config = LipoConfig(joint_names=JOINTS)
    timeline = started_timeline(config)
    policy = FakePolicy(config, latency_s=0.1, bias_rad=0.0)
    run(timeline, policy, 0.0, 1.0)
    plan = timeline.plan
    t = 1.0
    actions = truth(t - 0.1 + DT * np.arange(50))

    cases = [
        (t + 0.2, chunk_errors.FutureChunkError),                  # stamp in the future
        (plan.start_time_s - 0.5, chunk_errors.OutOfOrderChunkError),  # older than last
    ]
    for t_obs, error in cases:
        with pytest.raises(error):
            timeline.on_chunk(t, validate_chunk(actions, t_obs, config))
        assert timeline.plan is plan
    late = validate_chunk(actions, t - 0.05, config)
    with pytest.raises(chunk_errors.StaleChunkError, match='no usable part'):
        timeline.on_chunk(t - 0.05 + 49 * DT, late)
    jump = validate_chunk(actions + 0.5, t - 0.05, config)
    with pytest.raises(chunk_errors.ChunkJumpError):
        timeline.on_chunk(t, jump)
    assert timeline.plan is plan


def test_stale_chunk_from_before_reset():
    config = LipoConfig(joint_names=JOINTS)
    timeline = started_timeline(config, t0=10.0)
    with pytest.raises(chunk_errors.StaleChunkError, match='older than the running plan'):
        timeline.on_chunk(10.1, validate_chunk(np.zeros((50, 3)), 9.0, config))


def test_startup_ramp_has_bounded_velocity():
    config = LipoConfig(joint_names=JOINTS, startup_max_velocity_rad_s=0.5)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    far = np.full((50, 3), 1.0)
    outcome = timeline.on_chunk(0.5, validate_chunk(far, 0.4, config))
    assert outcome.ramp
    samples = outcome.plan.samples
    speed = np.max(np.abs(np.diff(samples, axis=0))) / DT
    assert speed <= 0.5 * 1.01
    np.testing.assert_allclose(samples[-1], 1.0, atol=1e-12)
    np.testing.assert_array_equal(samples[:HISTORY_STEPS + 1], 0.0)


def test_off_grid_observation_is_resampled_onto_the_plan_grid():
    config = LipoConfig(joint_names=JOINTS, eps_blend_rad=0.0, eps_path_rad=0.0)
    t_obs = 0.3 + 0.4 * DT
    timeline = started_timeline(config, t0=t_obs - 0.2)
    chunk = validate_chunk(truth(t_obs + DT * np.arange(50)), t_obs, config)
    outcome = timeline.on_chunk(t_obs + 0.1, chunk)
    plan = outcome.plan
    grid_steps = (plan.start_time_s - (t_obs - 0.2)) / DT
    assert grid_steps == pytest.approx(round(grid_steps), abs=1e-9)
    assert 0 <= plan.start_time_s - t_obs < DT
    times = plan.start_time_s + DT * np.arange(outcome.q_new.shape[0])
    # Cubic resampling of a smooth motion: error well below the path bound.
    np.testing.assert_allclose(outcome.q_new, truth(times), atol=2e-4)


def test_hold_stops_smoothly_and_ignores_chunks_until_resume():
    config = LipoConfig(joint_names=JOINTS)
    timeline = started_timeline(config)
    policy = FakePolicy(config, latency_s=0.1)
    run(timeline, policy, 0.0, 2.0)
    before = timeline.plan
    plan = timeline.hold(2.0)
    assert timeline.tick(2.01).state == 'holding'
    assert not timeline.tick(2.02).request_chunk
    shift_steps = int(math.floor((2.0 - before.start_time_s) / DT))
    np.testing.assert_array_equal(plan.samples[:HISTORY_STEPS + shift_steps + 2],
                                  before.samples[:HISTORY_STEPS + shift_steps + 2])
    with pytest.raises(chunk_errors.HoldingError):
        timeline.on_chunk(2.1, validate_chunk(truth(2.0 + DT * np.arange(50)), 2.0, config))
    timeline.resume(3.0)
    assert timeline.tick(3.0).request_chunk


def test_passthrough_joint_follows_the_blended_reference_and_limits_hold():
    config = LipoConfig(joint_names=JOINTS, passthrough_joints=('j3',),
                        position_lower_rad=(-0.3, -2, -2), position_upper_rad=(0.3, 2, 2))
    timeline = started_timeline(config)
    policy = FakePolicy(config, latency_s=0.1, bias_rad=0.05, clip=0.3)
    timeline.reset(0.0, np.clip(truth(0.0), -0.3, 0.3))
    outcomes, _ = run(timeline, policy, 0.0, 5.0)
    assert outcomes
    for _, _, outcome in outcomes:
        np.testing.assert_array_equal(outcome.eps[:, 2], 0.0)
        np.testing.assert_array_equal(outcome.plan.steps[:outcome.plan.motion_steps, 2],
                                      outcome.q_ref[:, 2])
        assert np.all(np.abs(outcome.plan.samples[:, 0]) <= 0.3)


def test_bypass_uses_the_raw_chunk_after_the_frozen_window():
    config = LipoConfig(joint_names=JOINTS)
    timeline = started_timeline(config)
    timeline.smoothing_enabled = False
    policy = FakePolicy(config, latency_s=0.1)
    outcomes, _ = run(timeline, policy, 0.0, 2.0)
    for _, _, outcome in outcomes[1:]:
        d = outcome.delay_steps
        np.testing.assert_array_equal(outcome.plan.steps[d + 1:outcome.plan.motion_steps],
                                      outcome.q_new[d + 1:])
        assert outcome.smooth is None


def test_fractional_resampling_is_exact_for_cubics_inside():
    steps = np.arange(20.0)[:, None]
    cubic = 0.01 * steps ** 3 - 0.2 * steps ** 2 + steps + np.array([0.0, 1.0])
    fraction = 0.37
    resampled = resample_by_fraction(cubic, fraction)
    times = np.arange(19.0)[:, None] + fraction
    expected = 0.01 * times ** 3 - 0.2 * times ** 2 + times + np.array([0.0, 1.0])
    assert resampled.shape == (19, 2)
    # Interior intervals use four true samples: exact up to rounding.
    np.testing.assert_allclose(resampled[1:-1], expected[1:-1], atol=1e-12)


def test_a_rejected_answer_frees_the_request_at_once():
    config = LipoConfig(joint_names=JOINTS, request_timeout_s=5.0)
    timeline = started_timeline(config)
    policy = FakePolicy(config, latency_s=0.1, bias_rad=0.0)
    run(timeline, policy, 0.0, 1.0)
    t = 1.0
    while not timeline.tick(t).request_chunk:
        t += 1.0 / 400.0
    assert not timeline.tick(t + 0.01).request_chunk      # outstanding
    far = validate_chunk(truth(t + DT * np.arange(50)) + 1.0, t, config)
    with pytest.raises(chunk_errors.ChunkJumpError):
        timeline.on_chunk(t + 0.1, far)
    assert timeline.tick(t + 0.11).request_chunk          # asked again without the timeout
    # An old chunk (not an answer to the request) does not free it.
    assert not timeline.tick(t + 0.12).request_chunk
    with pytest.raises(chunk_errors.OutOfOrderChunkError):
        timeline.on_chunk(t + 0.13, validate_chunk(truth(DT * np.arange(50)), 0.2, config))
    assert not timeline.tick(t + 0.14).request_chunk


def test_velocity_and_acceleration_limits_inside_the_qp():
    # Limits a little below what the blended stream needs: the QP must honour them on every
    # free step (within the solver's tolerance), using the eps box to do it.
    # The rate-limited solve takes tens of ms: a wall-clock budget would make this test load-
    # dependent, and the budget is not what it checks.
    base = LipoConfig(joint_names=JOINTS, eps_blend_rad=0.05, eps_path_rad=0.01,
                      solver_time_limit_s=1.0)
    free = started_timeline(base)
    outcomes, _ = run(free, FakePolicy(base, latency_s=0.1, bias_rad=0.03), 0.0, 2.0)
    needed = max(np.max(np.abs(np.diff(o.plan.steps[o.delay_steps:o.plan.motion_steps],
                                       axis=0))) / DT for _, _, o in outcomes[1:])
    limit = 0.97 * needed
    config = base.replace(velocity_limit_rad_s=limit, acceleration_limit_rad_s2=40.0)
    limited = started_timeline(config)
    outcomes, _ = run(limited, FakePolicy(config, latency_s=0.1, bias_rad=0.03), 0.0, 2.0)
    assert len(outcomes) >= 2
    for _, _, outcome in outcomes[1:]:
        assert outcome.smooth.status == 'solved'
        d = outcome.delay_steps
        steps = outcome.plan.steps[d:outcome.plan.motion_steps]
        assert np.max(np.abs(np.diff(steps, axis=0))) / DT <= limit * (1 + 1e-4)
        assert np.max(np.abs(np.diff(steps, 2, axis=0))) / DT ** 2 <= 40.0 * (1 + 1e-3)
        deviation = np.abs(outcome.plan.steps[:outcome.plan.motion_steps] - outcome.q_ref)
        assert np.all(deviation <= outcome.eps_bound + BOUND_ATOL)


def test_infeasible_rate_limits_are_held_by_tracking_the_box_only_answer():
    config = LipoConfig(joint_names=JOINTS, velocity_limit_rad_s=0.05, solver_time_limit_s=1.0)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    # The chunk itself moves at 0.1 rad/s, faster than 0.05: no eps within the box can fix
    # that. (Its start, 0.02 rad from the plan, is blended within the limit over 25 steps; a
    # policy much faster than the limit gets rejects and ramps: test_core_transition.)
    line = np.outer(np.arange(50) * DT, [0.1, -0.1, 0.05])
    outcome = timeline.on_chunk(0.1, validate_chunk(line, 0.0, config))
    assert outcome.smooth.status == 'solved_without_rate_limits'
    # The limits come first (issue 13): the plan tracks the box-only answer within them (at
    # BYPASS_VELOCITY_MARGIN), lagging the chunk; before, it followed the chunk at 0.1 rad/s.
    steps = outcome.plan.steps[outcome.delay_steps:outcome.plan.motion_steps]
    assert np.max(np.abs(np.diff(steps, axis=0))) / DT <= 0.05 * (1 + 1e-9)
    np.testing.assert_allclose(outcome.plan.steps[:outcome.plan.motion_steps],
                               outcome.q_ref + outcome.eps, atol=1e-12)


def test_a_joint_whose_limits_are_infeasible_leaves_the_others_to_the_qp():
    # Review Q4: one joint faster than its limit (0.1 rad/s against 0.05) dropped the rate
    # limits of every joint in the QP, and the plan tracked all of them at 0.8 v: joints at
    # 0.03 rad/s, whose blend after the 0.1 s latency needs 0.065 rad/s, had the QP bring
    # them within 0.9 v inside their box and were then tracked at 0.8 v, off their box.
    # Now only that joint is tracked; the others keep the QP's answer within their eps box.
    config = LipoConfig(joint_names=JOINTS, velocity_limit_rad_s=0.05, solver_time_limit_s=1.0)
    timeline = Timeline(config)
    timeline.reset(0.0, np.zeros(3))
    line = np.outer(np.arange(50) * DT, [0.1, -0.03, 0.03])
    outcome = timeline.on_chunk(0.1, validate_chunk(line, 0.0, config))
    assert outcome.smooth.status == 'solved_without_rate_limits'
    assert outcome.smooth.rate_limits_dropped.tolist() == [True, False, False]
    steps = outcome.plan.steps[:outcome.plan.motion_steps]
    d = outcome.delay_steps
    assert np.max(np.abs(np.diff(steps[d:, 0]))) / DT <= 0.05 * (1 + 1e-9)
    assert np.max(np.abs(np.diff(steps[d:, 1:], axis=0))) / DT <= 0.05 * (1 + 1e-9)
    deviation = np.abs(steps[:, 1:] - outcome.q_ref[:, 1:])
    assert np.all(deviation <= outcome.eps_bound[:, 1:] + BOUND_ATOL)
    np.testing.assert_allclose(steps, outcome.q_ref + outcome.eps, atol=1e-12)


def test_retuning_the_latency_estimate_keeps_what_was_measured():
    config = LipoConfig(joint_names=JOINTS)
    timeline = started_timeline(config)
    run(timeline, FakePolicy(config, latency_s=0.12), 0.0, 3.0)
    measured = timeline.latency.num_samples
    assert measured >= 2
    timeline.set_config(config.replace(latency_percentile=50.0, latency_window=50))
    assert timeline.latency.num_samples == measured
    assert timeline.latency.last_s == pytest.approx(0.12, abs=0.003)
    assert timeline.latency.estimate_s == pytest.approx(0.12, abs=0.003)


def test_task_space_tolerance_shrinks_eps_per_step_in_the_timeline():
    from lipo_ros.core.kinematics import SerialChain
    from lipo_ros.core.task_space import TaskSpaceBound
    from urdf_fixtures import planar_arm_urdf

    bound = TaskSpaceBound(SerialChain(planar_arm_urdf(), 'world', 'tool'), ['j1', 'j2', 'j3'])
    results = {}
    for tolerance_mm in (0.0, 3.0):
        config = LipoConfig(joint_names=('j1', 'j2', 'j3'),
                            task_space_tolerance_mm=tolerance_mm)
        timeline = started_timeline(config)
        timeline.task_space = bound
        outcomes, _ = run(timeline, FakePolicy(config, latency_s=0.1, seed=4), 0.0, 3.0)
        assert len(outcomes) >= 3
        results[tolerance_mm] = [o for _, _, o in outcomes]
    for loose, tight in zip(results[0.0], results[3.0]):
        # The configured bounds allow over 10 mm at the tip of this 0.9 m arm; 3 mm is enforced.
        assert np.max(bound.bound_m(loose.q_ref, loose.eps_bound)) > 0.01
        limit = bound.bound_m(tight.q_ref, tight.eps_bound)
        assert np.max(limit) <= 0.003 * (1 + 1e-12)
        assert np.max(bound.deviation_m(tight.q_ref, tight.eps)) <= 0.003
        deviation = np.abs(tight.plan.steps[:tight.plan.motion_steps] - tight.q_ref)
        assert np.all(deviation <= tight.eps_bound + BOUND_ATOL)
        assert np.all(tight.eps_bound <= loose.eps_bound + 1e-15)


def test_latency_estimate_follows_every_new_sample():
    # The estimate is cached between samples (ticks read it at the action rate).
    from lipo_ros.core.timeline import LatencyEstimator
    estimator = LatencyEstimator(initial_s=0.1, window=5, percentile=50)
    estimator.add(9.0)                  # the cold-start inference is left out
    assert estimator.estimate_s == 0.1
    expected = []
    for latency_s in (0.2, 0.4, 0.3, 0.05, 0.5, 0.6, 0.7):
        estimator.add(latency_s)
        expected = (expected + [latency_s])[-5:]
        assert estimator.estimate_s == float(np.median(expected))
        assert estimator.estimate_s == float(np.median(expected))   # read twice: same
    reconfigured = estimator.reconfigured(initial_s=0.1, window=5, percentile=100)
    assert reconfigured.estimate_s == max(expected)


def test_qp_rounds_follow_the_configuration():
    config = LipoConfig(joint_names=('a', 'b'), qp_max_rounds=2)
    timeline = Timeline(config)
    assert timeline._smoother.max_rounds == 2
    timeline.set_config(config.replace(qp_max_rounds=3))
    assert timeline._smoother.max_rounds == 3
