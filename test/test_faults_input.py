"""
Fault injection on the input side, through the nodes: bad chunks and a chunk flood.

Crafted messages go onto /policy/action_chunk (and the array topic) in the middle of a good
stream. Each must be dropped with its own reject reason and a log line, produce no plan, and
leave the 400 Hz output continuous and within the eps bounds of the plans that were accepted.
"""

from collections import Counter

from faults_harness import (assert_continuous, assert_within_eps, ChunkInjector, float64_array,
                            good_actions, LogCapture, OutputProbe, run_until, trajectory,
                            unhurried_chain)
from node_harness import Biased, DT, JOINTS, kw, record_outcomes, run_for, START_S, TICK
import numpy as np
from ros_helpers import spin_pending


# Half a second of sim time at 1 kHz: 500 chunks of 50 x 3 through the receiver, several
# times the ~30 it would process a second at the normal rate.
FLOOD_S = 0.5


def settle_after_good_chunk(env, clock, smoother, count):
    """Run until ``count`` chunks were accepted, plus a few ticks for the plan to switch in."""
    assert run_until(env, clock, lambda: smoother.accepted >= count, 3.0)
    run_for(env, clock, 4 * TICK)


def inject_and_count(env, clock, injector, msg, node):
    """Publish msg and return how the node's reject counts changed because of it."""
    before = Counter(node.rejects.counts)
    arrivals = getattr(node, 'chunks_received', None)

    def counted():
        return node.rejects.total > sum(before.values())

    def arrived():
        return counted() or (arrivals is not None and node.chunks_received > arrivals)

    injector.publish(msg)
    # Sim time stands still until the node has it: nothing else can interleave.
    assert env.spin_until(arrived, 5.0)
    # The smoother may defer a chunk to its next tick (latest-wins pacing).
    run_until(env, clock, counted, 2 * DT)
    delta = Counter(node.rejects.counts)
    delta.subtract(before)
    return +delta


def trajectory_cases(t_obs):
    good = good_actions(t_obs)
    nan, inf = good.copy(), good.copy()
    nan[7, 1] = np.nan
    inf[30, 2] = -np.inf
    offsets = DT * np.arange(50)
    swapped = offsets.copy()
    swapped[[20, 21]] = swapped[[21, 20]]
    jittered = offsets.copy()
    jittered[20] += 0.004
    wrong_count = trajectory(t_obs, good)
    for point in wrong_count.points:
        point.positions = point.positions[:2]
    return [
        ('nan', trajectory(t_obs, nan), 'non_finite'),
        ('inf', trajectory(t_obs, inf), 'non_finite'),
        ('fewer_positions_than_joint_names', wrong_count, 'wrong_shape'),
        ('fewer_joints_than_configured', trajectory(t_obs, good[:, :2], names=JOINTS[:2]),
         'joint_names'),
        ('unknown_joint_name', trajectory(t_obs, good, names=['j1', 'j2', 'elbow']),
         'joint_names'),
        ('duplicate_joint_name', trajectory(t_obs, good, names=['j1', 'j2', 'j2']),
         'joint_names'),
        ('empty', trajectory(t_obs, good[:0]), 'empty'),
        ('shorter_than_blend_zone', trajectory(t_obs, good[:11]), 'too_short'),
        ('time_from_start_not_monotonic', trajectory(t_obs, good, offsets=swapped),
         'bad_timing'),
        ('time_from_start_not_uniform', trajectory(t_obs, good, offsets=jittered),
         'bad_timing'),
        # A chunk at another rate is rejected, not resampled: a policy configured for 20 Hz
        # against a 30 Hz smoother is a deployment error to surface, not to paper over.
        ('dt_20hz_instead_of_30hz_rejected_not_resampled',
         trajectory(t_obs, good, offsets=np.arange(50) / 20.0), 'bad_timing'),
    ]


def test_bad_trajectory_chunks_are_dropped_by_reason_other_dt_rejected_not_resampled(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(ros_env)
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    injector = ChunkInjector(ros_env)
    logs = LogCapture(receiver)
    settle_after_good_chunk(ros_env, clock, smoother, 2)
    accepted, plans = smoother.accepted, interpolator.plans_received
    switches = interpolator.follower.num_switches

    cases = trajectory_cases(clock.now_s - 0.05)
    for name, msg, reason in cases:
        forwarded = receiver.accepted
        assert inject_and_count(ros_env, clock, injector, msg, receiver) == {reason: 1}, name
        assert receiver.accepted == forwarded, f'{name} was forwarded to the smoother'
        run_for(ros_env, clock, 2 * TICK)
    # None of them became a plan: the interpolator is still on the plan it had.
    assert (smoother.accepted, interpolator.plans_received) == (accepted, plans)
    assert interpolator.follower.num_switches == switches
    assert smoother.rejects.total == 0
    for reason in {case[2] for case in cases}:
        assert logs.having('warning', f'chunk rejected ({reason},'), reason

    # Throttled: a second NaN chunk right away is counted but not logged again.
    lines = len(logs.having('warning', 'chunk rejected (non_finite,'))
    assert inject_and_count(ros_env, clock, injector, cases[0][1], receiver) == {
        'non_finite': 1}
    assert len(logs.having('warning', 'chunk rejected (non_finite,')) == lines

    # An extra joint the controller does not have is ignored (mapping is by name), not a fault.
    t_obs = clock.now_s - 0.01
    extra = np.hstack([good_actions(t_obs), np.zeros((50, 1))])
    forwarded = receiver.accepted
    injector.publish(trajectory(t_obs, extra, names=JOINTS + ['gripper']))
    assert ros_env.spin_until(lambda: receiver.accepted > forwarded, 5.0)

    run_for(ros_env, clock, 1.5)
    assert smoother.accepted >= accepted + 2
    assert smoother.timeline.starvation_events == 0
    assert_continuous(recorder, probe)
    assert_within_eps(outcomes)


def test_invalid_float64_array_chunks_are_dropped_by_reason(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(ros_env)
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    injector = ChunkInjector(ros_env)
    settle_after_good_chunk(ros_env, clock, smoother, 2)
    accepted, plans = smoother.accepted, interpolator.plans_received
    good = good_actions(clock.now_s - 0.1)
    nan = good.copy()
    nan[3, 0] = np.nan
    cases = [
        ('layout_joint_dim_is_not_the_joint_count', float64_array(good[:, :2], (50, 2)),
         'wrong_shape'),
        ('layout_needs_more_data_than_sent', float64_array(good[:40], (50, 3)), 'wrong_shape'),
        ('data_offset_pushes_layout_past_the_data', float64_array(good, (50, 3), 3),
         'wrong_shape'),
        ('flat_data_not_a_multiple_of_the_joints', float64_array(good.ravel()[:-1]),
         'wrong_shape'),
        ('no_data', float64_array([]), 'empty'),
        ('layout_of_zero_steps', float64_array(good, (0, 3)), 'empty'),
        ('flat_data_shorter_than_blend_zone', float64_array(good[:5]), 'too_short'),
        ('nan_in_array', float64_array(nan, (50, 3)), 'non_finite'),
    ]
    for name, msg, reason in cases:
        assert inject_and_count(ros_env, clock, injector, msg, receiver) == {reason: 1}, name
        run_for(ros_env, clock, 2 * TICK)
    assert receiver.accepted == smoother.accepted + smoother.rejects.total
    assert (smoother.accepted, interpolator.plans_received) == (accepted, plans)

    run_for(ros_env, clock, 1.0)
    assert smoother.accepted >= accepted + 1
    assert_continuous(recorder, probe)
    assert_within_eps(outcomes)


def test_chunks_the_timeline_cannot_use_are_dropped_by_reason_and_the_plan_runs_on(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(ros_env)
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    injector = ChunkInjector(ros_env)
    logs = LogCapture(smoother)

    # Stale, older than the running plan: observed before the smoother even started.
    old = START_S - 0.5
    assert inject_and_count(ros_env, clock, injector, trajectory(old, good_actions(old)),
                            smoother) == {'stale': 1}

    settle_after_good_chunk(ros_env, clock, smoother, 2)
    accepted, plans = smoother.accepted, interpolator.plans_received
    last_obs = policy.sent[-1][1]
    now = clock.now_s
    jump = good_actions(now - 0.02)
    jump[:, 0] += 0.5
    cases = [
        ('stamp_in_the_future_beyond_tolerance',
         trajectory(now + 0.2, good_actions(now + 0.2)), 'future_stamp'),
        ('same_observation_as_the_last_accepted',
         trajectory(last_obs, good_actions(last_obs)), 'out_of_order'),
        ('older_than_the_last_accepted', trajectory(last_obs - 0.2, good_actions(last_obs - 0.2)),
         'out_of_order'),
        ('first_action_farther_than_max_chunk_jump_rad', trajectory(now - 0.02, jump),
         'jump_too_large'),
    ]
    for name, msg, reason in cases:
        assert inject_and_count(ros_env, clock, injector, msg, smoother) == {reason: 1}, name
        run_for(ros_env, clock, 2 * TICK)

    # Stale by latency: a short chunk (15 steps) observed after the last accepted one but
    # 0.5 s before it arrives: its delay window covers the whole blend, no usable part is left.
    assert run_until(ros_env, clock, lambda: clock.now_s >= last_obs + 0.6, 1.0)
    short_obs = last_obs + 0.1
    assert inject_and_count(ros_env, clock, injector,
                            trajectory(short_obs, good_actions(short_obs, steps=15)),
                            smoother) == {'stale': 1}
    assert (smoother.accepted, interpolator.plans_received) == (accepted, plans)
    assert receiver.rejects.total == 0
    for reason in ('stale', 'future_stamp', 'out_of_order', 'jump_too_large'):
        assert logs.having('warning', f'chunk rejected ({reason},'), reason

    run_for(ros_env, clock, 1.0)
    assert smoother.accepted >= accepted + 1
    assert smoother.timeline.starvation_events == 0
    assert_continuous(recorder, probe)
    assert_within_eps(outcomes)


def test_a_1khz_chunk_flood_neither_starves_the_output_nor_the_cpu(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(
        ros_env, policy_kwargs=kw(infer=Biased(bias=0.005)))
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    observed = []
    on_chunk = smoother.timeline.on_chunk

    def recording_on_chunk(t, chunk, *args):
        observed.append(chunk.obs_time_s)
        return on_chunk(t, chunk, *args)

    smoother.timeline.on_chunk = recording_on_chunk
    settle_after_good_chunk(ros_env, clock, smoother, 1)
    policy.enabled = False  # the flood is the only source from here on
    flood = Biased(seed=1, bias=0.005)
    flood_start = clock.now_s
    received, processed = smoother.chunks_received, smoother.accepted + smoother.rejects.total
    published = 0
    last_obs = None
    while clock.now_s < flood_start + FLOOD_S - 1e-9:
        clock.advance(0.001)
        last_obs = clock.now_s - 0.1
        policy.publish_chunk(last_obs, flood(last_obs))
        published += 1
        spin_pending(ros_env.executor)
    ros_env.spin_until(lambda: receiver.accepted + receiver.rejects.total >= published, 5.0)
    spin_pending(ros_env.executor)
    flood_end = clock.now_s

    # The 400 Hz output kept coming: 1 ms clock steps, so a tick is at most 3 ms late.
    t, _, _, _ = probe.arrays(flood_start, flood_end)
    assert np.max(np.diff(t)) <= 0.003 + 1e-9
    assert len(t) >= 0.97 * (flood_end - flood_start) / TICK

    # Latest wins: the smoother saw most of the flood but ran the QP at most once per half
    # action period; the chunks it skipped were superseded, not queued.
    received = smoother.chunks_received - received
    processed = smoother.accepted + smoother.rejects.total - processed
    assert received >= 0.5 * published
    assert processed <= (flood_end - flood_start) / (0.5 * DT) + 2
    assert smoother.chunks_superseded >= received - processed - 2
    assert smoother.rejects.total == 0 and receiver.rejects.total == 0
    # And the one it ran last was (nearly) the newest published.
    assert observed[-1] >= last_obs - 0.5 * DT - 0.003
    print(f'flood: published {published}, smoother received {received}, processed '
          f'{processed}, superseded {smoother.chunks_superseded}')

    policy.enabled = True
    run_for(ros_env, clock, 0.5)
    assert smoother.timeline.starvation_events == 0
    assert_continuous(recorder, probe)
    assert_within_eps(outcomes)
