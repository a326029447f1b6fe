"""The synthetic task motions, policy, latency model and closed-loop source; the motion bench."""

import json
import math
from pathlib import Path
import subprocess
import sys

from lipo_ros.synthetic import (ClosedLoopPolicySource, GRIPPER_CLOSED_RAD, GRIPPER_OPEN_RAD,
                                home_position, joint_names, LatencyModel, make_policy,
                                MotionBuilder, PolicyErrors, swing_joints, SyntheticPolicy,
                                task_stream)
import numpy as np
from numpy.testing import assert_allclose
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
DT = 1.0 / 30.0


def test_same_seed_same_stream_other_seed_other_stream():
    first, again, other = make_policy(3, 12.0), make_policy(3, 12.0), make_policy(4, 12.0)
    for t_obs in (0.0, 2.5, 7.1):
        assert_allclose(first.chunk(t_obs), again.chunk(t_obs), rtol=0, atol=0)
    assert np.max(np.abs(first.chunk(2.5) - other.chunk(2.5))) > 1e-3
    assert [e.start_s for e in first.episodes] == [e.start_s for e in again.episodes]


def test_a_longer_stream_of_a_seed_extends_the_shorter_one():
    short, long = make_policy(5, 10.0), make_policy(5, 30.0)
    # The common part: motion, errors and inference draws are the same (exactly).
    assert_allclose(short.chunk(4.0), long.chunk(4.0), rtol=0, atol=0)
    common = [e.start_s for e in short.episodes if e.start_s < 8.0]
    assert common == [e.start_s for e in long.episodes if e.start_s < 8.0]


@pytest.mark.parametrize('num_joints, gripper', [(6, False), (7, False), (7, True), (6, True)])
def test_chunk_shapes_and_names(num_joints, gripper):
    policy = make_policy(0, 10.0, num_joints, gripper=gripper, horizon_steps=40)
    columns = num_joints + int(gripper)
    assert policy.chunk(1.0).shape == (40, columns)
    assert len(joint_names(num_joints, gripper)) == columns
    assert policy.true_positions([0.0, 1.0]).shape == (2, columns)


def test_motion_is_c2_and_its_derivatives_are_consistent():
    motion = task_stream(1, 15.0)
    times = np.arange(0.0, motion.duration_s, 1e-3)
    q, qd, qdd, qddd = motion.evaluate(times)
    step = 1e-3
    # Central differences of the analytic values reproduce the next derivative: to O(h^2)
    # inside segments; at a waypoint jerk may jump (C2, not C3), worth up to |jerk| * h / 2.
    jerk_bound = np.max(np.abs(qddd))
    assert_allclose((q[2:] - q[:-2]) / (2 * step), qd[1:-1], atol=2e-3)
    assert_allclose((qd[2:] - qd[:-2]) / (2 * step), qdd[1:-1], atol=0.5 * jerk_bound * step)
    # C2: acceleration never jumps between samples by more than jerk * h allows.
    assert np.max(np.abs(np.diff(qdd, axis=0))) <= np.max(np.abs(qddd)) * step * 1.01
    assert np.all(np.isfinite(qddd))
    start, end = motion.evaluate([0.0, motion.duration_s + 1.0], derivatives=1)[1]
    assert_allclose(start, 0.0, atol=1e-12)
    assert_allclose(end, 0.0, atol=1e-12)


def test_every_stream_has_a_fast_throw_and_slower_pick_motions():
    for seed in range(4):
        motion = task_stream(seed, 10.0)
        times = np.arange(0.0, motion.duration_s, 2.5e-3)
        velocity = motion.evaluate(times, derivatives=1)[1]
        shoulder, elbow, wrist = swing_joints(7)
        peak = np.max(np.abs(velocity[:, [shoulder, elbow, wrist]]), axis=0)
        assert np.all(peak > 2.5), f'seed {seed}: swing peaks {peak} rad/s'
        assert np.max(np.abs(velocity)) < 8.0
        assert_allclose(motion.positions([0.0])[0], home_position(7), atol=1e-12)


def test_motion_builder_rejects_bad_input():
    builder = MotionBuilder(np.zeros(4))
    with pytest.raises(ValueError):
        builder.move_to(np.ones(4), 0.0)
    builder.move_to(np.ones(4), 1.0, end_velocity=np.ones(4))
    with pytest.raises(ValueError, match='at rest'):
        builder.hold(1.0)
    with pytest.raises(ValueError, match='at rest'):
        builder.build()


def test_without_errors_a_chunk_is_the_true_motion():
    policy = make_policy(2, 10.0, errors=PolicyErrors.none())
    t_obs = 3.3
    expected = policy.true_positions(t_obs + DT * np.arange(policy.horizon_steps))
    assert_allclose(policy.chunk(t_obs), expected, rtol=0, atol=1e-12)
    # With a phase given (a stopped arm), the chunk continues the task from that phase.
    phase = 2.0
    expected = policy.true_positions(phase + DT * np.arange(policy.horizon_steps))
    assert_allclose(policy.chunk(t_obs, phase_s=phase), expected, rtol=0, atol=1e-12)


def test_bias_is_constant_per_chunk_and_drift_grows_along_it():
    errors = PolicyErrors(noise_std_rad=0.0, mode_rate_per_s=0.0)
    policy = make_policy(7, 20.0, errors=errors)
    steps = DT * np.arange(policy.horizon_steps)
    for t_obs in (1.0, 5.0, 9.0):
        chunk, details = policy.chunk_with_details(t_obs)
        error = chunk - policy.true_positions(t_obs + steps)
        expected = details.bias_rad + steps[:, None] * details.drift_rad_s
        assert_allclose(error, expected, rtol=0, atol=1e-12)


def test_bias_statistics_and_correlation_across_observation_times():
    policy = make_policy(11, 200.0, errors=PolicyErrors(noise_std_rad=0.0, mode_rate_per_s=0.0))
    times = np.arange(0.0, 190.0, 0.01)
    bias = np.array([policy.errors_at(t)[0] for t in times[::10]])
    # 1900 samples 0.1 s apart of a process with tau 0.2 s: the sd is within 15 % of 0.01.
    assert abs(np.std(bias) - 0.01) < 0.0015
    # A frame apart, chunks share most of their bias; one LiPo cycle (0.8 s) apart, almost none.
    series = np.array([policy.errors_at(t)[0][0] for t in times])

    def correlation(lag_s):
        lag = int(round(lag_s / 0.01))
        return np.corrcoef(series[:-lag], series[lag:])[0, 1]

    assert correlation(DT) > 0.75
    assert abs(correlation(0.8)) < 0.2


def test_mode_switches_change_the_chunk_inside_an_episode():
    errors = PolicyErrors(bias_std_rad=0.0, drift_std_rad_s=0.0, noise_std_rad=0.0,
                          mode_rate_per_s=0.5, mode_probability=1.0)
    policy = make_policy(0, 30.0, errors=errors)
    assert len(policy.episodes) >= 3
    assert any(e.time_shift_s != 0 for e in policy.episodes)
    assert any(np.any(e.offset_rad != 0) for e in policy.episodes)
    steps = DT * np.arange(policy.horizon_steps)
    for episode in policy.episodes[:6]:
        t_obs = 0.5 * (episode.start_s + episode.end_s)
        chunk, details = policy.chunk_with_details(t_obs)
        assert details.in_mode and details.episode is episode
        expected = policy.true_positions(t_obs + episode.time_shift_s + steps)
        expected += episode.offset_rad
        assert_allclose(chunk, expected, rtol=0, atol=1e-12)
    outside = policy.episodes[0].start_s - 0.01
    assert not policy.chunk_with_details(outside)[1].in_mode


def test_mode_probability_makes_inferences_flip():
    errors = PolicyErrors(mode_rate_per_s=0.5, mode_probability=0.5)
    policy = make_policy(0, 30.0, errors=errors)
    episode = max(policy.episodes, key=lambda e: e.end_s - e.start_s)
    times = np.linspace(episode.start_s, episode.end_s, 40, endpoint=False)
    in_mode = [policy.chunk_with_details(t)[1].in_mode for t in times]
    assert 5 <= sum(in_mode) <= 35


def test_gripper_column_gets_noise_only():
    errors = PolicyErrors(noise_std_rad=0.0, mode_rate_per_s=0.0)
    policy = make_policy(1, 12.0, num_joints=6, gripper=True, errors=errors)
    times = np.arange(0.0, policy.motion.duration_s, 0.05)
    gripper = policy.true_positions(times)[:, 6]
    assert np.min(gripper) == pytest.approx(GRIPPER_OPEN_RAD)
    assert np.max(gripper) == pytest.approx(GRIPPER_CLOSED_RAD)
    t_obs = 4.0
    chunk = policy.chunk(t_obs)
    truth = policy.true_positions(t_obs + DT * np.arange(policy.horizon_steps))
    assert_allclose(chunk[:, 6], truth[:, 6], rtol=0, atol=1e-12)
    assert np.max(np.abs(chunk[:, :6] - truth[:, :6])) > 1e-4


def test_latency_distribution():
    model = LatencyModel()
    rng = np.random.default_rng(0)
    assert model.sample(rng, first=True) == pytest.approx(0.7)
    samples = np.array([model.sample(rng) for _ in range(20000)])
    assert np.all(samples >= model.min_s)
    assert abs(np.median(samples) - 0.1) < 0.005
    assert 0.17 < np.percentile(samples, 99) < 0.3
    # Spikes: about 1 % of the samples are three times a normal one.
    assert 0.003 < np.mean(samples > 0.1 * math.exp(0.3 * 3.5)) < 0.03
    constant = LatencyModel.constant(0.05)
    assert constant.sample(rng, first=True) == constant.sample(rng) == pytest.approx(0.05)
    with pytest.raises(ValueError):
        LatencyModel(median_s=-1.0)


def test_closed_loop_source_answers_after_the_latency():
    policy = make_policy(0, 10.0)
    source = ClosedLoopPolicySource(policy, LatencyModel())
    first = source.on_request(0.0)
    assert first.latency_s == pytest.approx(0.7)                  # cold start
    second = source.on_request(0.2)
    assert 0.02 <= second.latency_s < 0.5
    assert source.outstanding == 2
    assert source.next_arrival_time_s == pytest.approx(second.arrival_s)
    assert source.arrivals_until(second.arrival_s - 1e-6) == []
    due = source.arrivals_until(second.arrival_s)
    assert [c.obs_s for c in due] == [0.2]
    assert_allclose(due[0].positions, policy.chunk(0.2), rtol=0, atol=0)
    assert source.arrivals_until(0.69) == []
    assert [c.obs_s for c in source.arrivals_until(10.0)] == [0.0]
    assert source.outstanding == 0 and source.num_requests == 2
    assert source.arrivals_until(20.0) == []

    # Another source on the same policy: the same request time gives the same answer.
    other = ClosedLoopPolicySource(policy, LatencyModel())
    other.on_request(0.0)
    again = other.on_request(0.2)
    assert again.arrival_s == second.arrival_s
    assert_allclose(again.positions, second.positions, rtol=0, atol=0)


def test_closed_loop_source_drives_the_offline_runner():
    from lipo_ros.core.config import LipoConfig
    from lipo_ros.offline import OfflineRunner

    policy = make_policy(0, 8.0)
    config = LipoConfig(joint_names=tuple(joint_names(7)))
    source = ClosedLoopPolicySource(policy, LatencyModel())
    start = policy.true_positions([0.0])[0]
    result = OfflineRunner(config).run(source, t_start_s=0.0, q0=start, end_s=6.0)
    assert len(result.accepted) >= 5
    assert source.num_requests == result.request_times_s.size
    for accepted in result.accepted:
        # Each chunk arrived one sampled latency after the request it answers.
        assert accepted.arrival_s - accepted.obs_s >= LatencyModel().min_s
        assert accepted.obs_s in result.request_times_s
    # Following the policy, not standing still: the arm ends near the true motion.
    error = np.abs(result.q[-1] - policy.true_positions([result.t_s[-1]])[0])
    assert np.max(error) < 0.15


def test_invalid_policy_arguments():
    motion = task_stream(0, 5.0)
    with pytest.raises(ValueError):
        SyntheticPolicy(motion, 0, horizon_steps=1)
    with pytest.raises(ValueError):
        PolicyErrors(mode_probability=1.5)
    with pytest.raises(ValueError):
        task_stream(0, 5.0, num_joints=3)


def test_bench_motion_quick_writes_all_seven_methods(tmp_path):
    out = tmp_path / 'motion.json'
    completed = subprocess.run(
        [sys.executable, str(REPO_ROOT / 'benchmarks' / 'bench_motion.py'), '--quick',
         '--seeds', '1', '--out', str(out)],
        capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert completed.returncode == 0, completed.stderr
    report = json.loads(out.read_text())
    methods = ['stop_and_go', 'naive_switch', 'temporal_ensemble', 'lerobot_async',
               'linear_blend', 'lipo_linear', 'lipo_quintic']
    assert list(report['methods']) == methods
    for method in methods:
        medians = report['medians'][method]
        assert medians['rms_jerk'] > 0 and medians['calls_per_s'] > 0
        assert medians['tracking_rms'] < 0.2
    assert [t['name'] for t in report['targets']] and 'machine' in report
    assert 'MISSED' in completed.stdout or 'met' in completed.stdout
