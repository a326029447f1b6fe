"""
The proof of issue 14: what Jazzy's JTC (the double) commands at 500 Hz when ticks are late.

The interpolator's real ticks and encoders (jtc_stall_harness) feed the JTC double with a
seeded 0.3-0.7 ms transport delay; stalls of 5, 10, 30 and 50 ms are injected with the node's
own hook. Measured on the controller's commanded positions (what a position-interface robot
is driven with): the per-update velocity change and the lowest speed during the stall, with
a plan whose joints never stop (0.15-0.45 rad/s).
"""

import os

from jtc_stall_harness import make_interpolator, run, START_S
from lipo_ros.parameters import load_parameters_yaml, output_groups_from_values
from lipo_ros.sim.jtc import JtcSettings
import numpy as np
import pytest
from rclpy.parameter import Parameter

JOINTS = ['j1', 'j2', 'j3']
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STALL_AT_S = 0.4
SETTLED_S = 0.15     # after the controller's start from rest
# The streaming settings README -> Connecting the controller gives for both JTC modes.
STREAMING = {'allow_nonzero_velocity_at_trajectory_end': True,
             'interpolate_from_desired_state': True}


def arm_group(mode, time_base='absolute', window_s=0.1):
    return [Parameter('output_groups', value=['arm']), Parameter('arm.joints', value=JOINTS),
            Parameter('arm.topic', value='/arm_controller/joint_trajectory'),
            Parameter('arm.mode', value=mode),
            Parameter('window_time_base', value=time_base),
            Parameter('window_duration_s', value=window_s)]


def controller_run(ros_env, mode, stall_s, time_base='absolute', **settings):
    node = make_interpolator(ros_env, JOINTS, arm_group(mode, time_base),
                             name=f'interp_{mode}_{time_base}_{int(stall_s * 1e3)}')
    try:
        stalls = [(STALL_AT_S, stall_s)] if stall_s else []
        jtc = JtcSettings(tuple(JOINTS), **{**STREAMING, **settings})
        return run(node, {'arm': jtc}, 0.8, stalls=stalls)['arm']
    finally:
        node.destroy_node()


def measures(result, stall_s):
    """Return max per-update velocity change and the lowest j1 speed around the stall."""
    velocity = result.velocity_from_positions()
    times = result.times[1:]
    settled = times > START_S + SETTLED_S
    max_change = float(np.max(np.abs(np.diff(velocity[settled], axis=0))))
    around = (times >= START_S + STALL_AT_S) & (times <= START_S + STALL_AT_S + stall_s + 0.01)
    lowest_speed = float(np.min(np.abs(velocity[around, 0])))
    return max_change, lowest_speed


@pytest.mark.parametrize('stall_s', [0.005, 0.01, 0.03, 0.05])
def test_window_mode_has_no_stop_and_the_same_per_update_change(ros_env, stall_s):
    baseline_change, _ = measures(controller_run(ros_env, 'jtc_window', 0.0), 0.0)
    result = controller_run(ros_env, 'jtc_window', stall_s)
    change, lowest_speed = measures(result, stall_s)
    assert result.rejected == 0 and result.accepted > 250
    # Nominal speed of j1 is 0.15-0.45 rad/s: no stop, not even a dip.
    assert lowest_speed > 0.14
    # Measured: 0.0009 rad/s per 2 ms update with and without stalls (acceleration x 2 ms);
    # single points: 0.44 without stalls, 1.2 / 2.1 / 5.5 / 8.8 with 5 / 10 / 30 / 50 ms.
    assert change <= 1.05 * baseline_change
    assert baseline_change < 0.005


@pytest.mark.parametrize('stall_s', [0.005, 0.01, 0.03, 0.05])
def test_single_point_mode_shows_the_stop(ros_env, stall_s):
    result = controller_run(ros_env, 'jtc_point', stall_s)
    window_change, _ = measures(controller_run(ros_env, 'jtc_window', 0.0), 0.0)
    change, lowest_speed = measures(result, stall_s)
    assert result.rejected == 0
    # Each message is a 2.5 ms trajectory: during the stall JTC holds its point (speed 0),
    # then jumps back to speed; even without stalls the 400 Hz points on 500 Hz updates jerk.
    assert lowest_speed < 0.01
    assert change > 50 * window_change


def test_a_stall_longer_than_the_window_ends_in_the_hold_or_cmd_timeout(ros_env):
    result = controller_run(ros_env, 'jtc_window', 0.15)
    _, lowest_speed = measures(result, 0.15)
    assert lowest_speed < 1e-9           # the last point of the last window is held
    assert result.timeouts == 0
    timed_out = controller_run(ros_env, 'jtc_window', 0.15, cmd_timeout_s=0.02)
    assert timed_out.timeouts == 1
    # Windows shorter than the stall but cmd_timeout never fires for stalls within them.
    assert controller_run(ros_env, 'jtc_window', 0.05, cmd_timeout_s=0.02).timeouts == 0
    # Single points: any stall over the timeout aborts.
    assert controller_run(ros_env, 'jtc_point', 0.03, cmd_timeout_s=0.02).timeouts == 1


def test_absolute_time_base_beats_stamp_zero_under_transport_jitter(ros_env):
    absolute, _ = measures(controller_run(ros_env, 'jtc_window', 0.0, 'absolute'), 0.0)
    zero, _ = measures(controller_run(ros_env, 'jtc_window', 0.0, 'zero'), 0.0)
    # Stamp 0: each window starts at JTC's first sample after arrival, so every replacement
    # shifts the reference by speed x (change of delay): measured 0.43 vs 0.0009 rad/s.
    assert zero > 20 * absolute


def test_default_settings_reject_every_streamed_message(ros_env):
    for mode in ('jtc_point', 'jtc_window'):
        result = controller_run(ros_env, mode, 0.0,
                                allow_nonzero_velocity_at_trajectory_end=False)
        assert result.accepted == 0 and result.rejected > 250
        assert 'is not zero' in result.rejections[0]


def test_output_groups_must_partition_the_joints():
    joints = ['a', 'b', 'g']
    base = {'output_groups': ['arm', 'hand'], 'arm.joints': ['a', 'b'], 'arm.topic': '/x',
            'hand.joints': ['g'], 'hand.topic': '/y', 'hand.mode': 'float64_array'}
    groups = output_groups_from_values(base, joints)
    assert [(g.name, g.joints, g.mode) for g in groups] == [
        ('arm', ('a', 'b'), 'jtc_window'), ('hand', ('g',), 'float64_array')]
    with pytest.raises(ValueError, match=r"joints \['g2'\] are in no output group"):
        output_groups_from_values(base, joints + ['g2'])
    with pytest.raises(ValueError, match='hand.joints: output group .hand. needs at least'):
        output_groups_from_values({**base, 'hand.joints': []}, joints)
    with pytest.raises(ValueError, match=r"\['g'\] are in no output group"):
        output_groups_from_values({**base, 'output_groups': ['arm']}, joints)
    with pytest.raises(ValueError, match="'b' is already published by output group 'arm'"):
        output_groups_from_values({**base, 'hand.joints': ['b', 'g']}, joints)
    with pytest.raises(ValueError, match="'z' is not in joint_names"):
        output_groups_from_values({**base, 'hand.joints': ['g', 'z']}, joints)
    with pytest.raises(ValueError, match='hand.mode: must be one of'):
        output_groups_from_values({**base, 'hand.mode': 'effort'}, joints)
    legacy = output_groups_from_values({'output_mode': 'both'}, joints)
    assert [(g.mode, g.joints) for g in legacy] == [('jtc_point', tuple(joints)),
                                                    ('float64_array', tuple(joints))]


@pytest.mark.parametrize('config', ['arm6_gripper.yaml', 'aloha_bimanual.yaml'])
def test_every_message_of_the_shipped_configs_is_accepted(ros_env, config):
    values = load_parameters_yaml(os.path.join(REPO, 'config', config), 'lipo_interpolator')
    joints = values['joint_names']
    groups = output_groups_from_values(values, joints)
    names = ['joint_names', 'passthrough_joints', 'action_rate_hz', 'chunk_length_steps',
             'execution_horizon_steps', 'eps_blend_rad', 'eps_path_rad', 'output_groups']
    names += [f'{g.name}.{field}' for g in groups for field in ('joints', 'topic', 'mode')]
    node = make_interpolator(ros_env, joints, [Parameter(n, value=values[n]) for n in names
                                               if n in values and n != 'joint_names'],
                             name=f'interp_{config[:4]}')
    try:
        jtc_groups = [g for g in groups if g.mode.startswith('jtc')]
        array_groups = [g for g in groups if g.mode == 'float64_array']
        assert jtc_groups and array_groups
        # Each JTC double controls its own joints only, as a real arm controller does.
        controllers = {g.name: JtcSettings(g.joints, **STREAMING) for g in jtc_groups}
        runs = run(node, controllers, 0.5, stalls=[(0.2, 0.03)])
        for name, result in runs.items():
            assert result.rejected == 0, (name, result.rejections[:1])
            assert result.accepted > 150
        for output in node.outputs:
            if output.group.mode == 'float64_array':
                assert output.messages > 150
                assert len(output._array_msg.data) == len(output.group.joints)
    finally:
        node.destroy_node()


def test_absolute_windows_lie_on_the_spline_on_the_grid_also_across_plan_switches(ros_env):
    # The 'absolute' window keeps its grid points from tick to tick: every point of every
    # message must still be the trajectory at its own time, also after a plan switch (a
    # stale cached state there would be a step JTC executes).
    from jtc_stall_harness import _Capture, PLAN_DT, plan_positions, replanned_positions
    from rclpy.serialization import deserialize_message
    from rclpy.time import Time
    from trajectory_msgs.msg import JointTrajectory

    node = make_interpolator(ros_env, JOINTS, arm_group('jtc_window'), name='interp_grid')
    reference = make_interpolator(ros_env, JOINTS, arm_group('jtc_point'), name='interp_ref')
    try:
        sent = []
        node.outputs[0].publisher = _Capture(sent, 'arm')
        reference.outputs[0].publisher = _Capture([], 'arm')
        rng = np.random.default_rng(5)
        for follower_node in (node, reference):
            follower_node.submit_plan(START_S, PLAN_DT, plan_positions(len(JOINTS)))
        checked = 0
        for tick in range(400):
            t = START_S + 0.1 + tick / 400.0
            if tick % 90 == 45:   # a new plan (0.02-0.1 rad offsets) every 0.225 s
                offset = rng.uniform(0.02, 0.1, len(JOINTS)) * rng.choice([-1, 1], len(JOINTS))
                plan = replanned_positions(len(JOINTS), t - START_S, offset)
                for follower_node in (node, reference):
                    follower_node.submit_plan(START_S, PLAN_DT, plan)
            sent.clear()
            for follower_node in (node, reference):
                follower_node._tick(Time(nanoseconds=int(round(t * 1e9))))
            msg = deserialize_message(sent[0][1], JointTrajectory)
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            assert stamp <= t + 1e-9 and t - stamp < 0.01 + 1e-9
            assert abs(stamp / 0.01 - round(stamp / 0.01)) < 1e-4        # on the grid
            times = stamp + np.array([p.time_from_start.nanosec * 1e-9 + p.time_from_start.sec
                                      for p in msg.points])
            assert times[-1] - t > 0.09 - 1e-9
            # The node's own trajectory at the points' times (it switches plans after the
            # window segment JTC may be in, the point-mode reference right after its lead).
            expected = node.follower.sample_many(times)
            for field, values in zip(('positions', 'velocities', 'accelerations'), expected):
                got = np.array([getattr(p, field) for p in msg.points])
                np.testing.assert_allclose(got, values, rtol=0, atol=1e-9)
            checked += 1
        assert node.follower.num_switches == 5 and checked == 400
    finally:
        node.destroy_node()
        reference.destroy_node()


@pytest.mark.parametrize('mode', ['jtc_point', 'jtc_window'])
def test_a_plan_arriving_when_the_last_sample_is_on_a_knot_is_not_dropped(ros_env, mode):
    # The switch goes just after the last sampled time. When that time is a knot (the tick +
    # point lead landing on one: here 0.3 s = 9 plan steps), an earlier, knot-based switch
    # rule put the switch on the sampled time itself (1e-9 s was inside its knot tolerance),
    # and the plan was refused three times and dropped.
    from jtc_stall_harness import PLAN_DT, plan_positions, replanned_positions
    from rclpy.time import Time

    node = make_interpolator(ros_env, JOINTS, arm_group(mode), name=f'interp_knot_{mode}')
    try:
        for output in node.outputs:
            output.publisher = type('Sink', (), {'publish': lambda self, message: None})()
        node.submit_plan(START_S, PLAN_DT, plan_positions(len(JOINTS)))
        last_tick_s = START_S + 9 * PLAN_DT - node._point_lead_s
        for tick in range(120):
            t = START_S + tick / 400.0
            node._tick(Time(nanoseconds=int(round(t * 1e9))))
        assert abs(t - last_tick_s) < 1e-9
        node.submit_plan(START_S, PLAN_DT, replanned_positions(len(JOINTS), 0.3,
                                                               np.full(len(JOINTS), 0.05)))
        assert node.plans_rejected == 0 and node.follower.num_switches == 2
        assert node.follower.last_switch_time_s > node._last_sample_s
    finally:
        node.destroy_node()


@pytest.mark.parametrize('rate_hz', [100.0, 200.0])
def test_windows_at_a_lower_message_rate_give_the_controller_the_same_trajectory(ros_env,
                                                                                 rate_hz):
    # README -> Connecting the controller: with every group jtc_window, a lower rate_hz with
    # point_time_from_start_s = one period + 5 ms (so that what JTC runs of a window before
    # the next one arrives is committed) gives JTC the same trajectory as 400 Hz, under plan
    # switches every 0.1 s (0.02-0.1 rad offsets, frozen 5 steps, blended over 10) and a
    # 30 ms stall. Measured: 0.0080-0.0081 rad/s per update at 400 Hz and at 100 / 200 Hz so
    # (the switches' connecting segments; 0.0022 with the earlier switch-at-a-knot design).
    replans = [(0.3 + 0.1 * k, np.array([0.02, -0.05, 0.1]) * (-1) ** k) for k in range(5)]
    results = {}
    for rate in (400.0, rate_hz):
        lead = ([Parameter('point_time_from_start_s', value=1.0 / rate + 0.005)]
                if rate < 400 else [])
        node = make_interpolator(ros_env, JOINTS, arm_group('jtc_window') + lead,
                                 name=f'interp_rate_{int(rate)}')
        try:
            jtc = JtcSettings(tuple(JOINTS), **STREAMING)
            results[rate] = run(node, {'arm': jtc}, 0.8, stalls=[(STALL_AT_S, 0.03)],
                                tick_s=1.0 / rate, replans=replans)['arm']
            assert node.plans_rejected == 0 and node.follower.num_switches == 6
        finally:
            node.destroy_node()
    (full, full_lowest), (low, low_lowest) = (measures(results[r], 0.03)
                                              for r in (400.0, rate_hz))
    assert results[rate_hz].rejected == 0
    assert low <= 1.05 * full and low_lowest > 0.14
    # 0.008 rad/s per 2 ms update = 4 rad/s^2: the connecting segments of the plan switches
    # (no stop: a stop of this motion is 0.3 rad/s in one update).
    assert full < 0.01
