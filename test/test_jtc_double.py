"""
The Jazzy joint_trajectory_controller double (lipo_ros/sim/jtc.py) against hand-computed cases.

Each expected value is worked out by hand from the upstream behaviour the double cites
(ros2_controllers jazzy ed360c97d6e9): the command an update writes is the trajectory sampled
one update period (2 ms at 500 Hz) after the update's time.
"""

from lipo_ros.sim.jtc import (interpolate_between_points, JointTrajectoryControllerDouble,
                              JtcPoint, JtcSettings, JtcState, JtcTrajectory)
import numpy as np
from numpy.testing import assert_allclose
import pytest

TOL = {'rtol': 0.0, 'atol': 1e-12}
PERIOD = 0.002


def point(t, p, v=None, a=None):
    def arr(x):
        return None if x is None else np.atleast_1d(np.asarray(x, dtype=float))
    return JtcPoint(t, arr(p), arr(v), arr(a))


def msg(points, stamp=0.0, names=('j1',)):
    return JtcTrajectory(tuple(names), stamp, tuple(points))


def controller(joints=('j1',), initial=None, **settings):
    initial = np.zeros(len(joints)) if initial is None else initial
    return JointTrajectoryControllerDouble(JtcSettings(tuple(joints), **settings), initial)


# ---- interpolate_between_points -------------------------------------------------------------

def test_quintic_rest_to_rest_is_the_minimum_jerk_polynomial():
    # p = 10 s^3 - 15 s^4 + 6 s^5 on [0, 1] for 0 -> 1 at rest; s = 0.25 and 0.5 by hand.
    a = JtcState(np.array([0.0]), np.array([0.0]), np.array([0.0]))
    b = JtcState(np.array([1.0]), np.array([0.0]), np.array([0.0]))
    out = interpolate_between_points(0.0, a, 1.0, b, 0.25)
    assert_allclose(out.positions, [0.103515625], **TOL)       # 10/64 - 15/256 + 6/1024
    assert_allclose(out.velocities, [1.0546875], **TOL)        # 30/16 - 60/64 + 30/256
    assert_allclose(out.accelerations, [5.625], **TOL)         # 60/4 - 180/16 + 120/64
    out = interpolate_between_points(0.0, a, 1.0, b, 0.5)
    assert_allclose([out.positions[0], out.velocities[0], out.accelerations[0]],
                    [0.5, 1.875, 0.0], **TOL)


def test_cubic_with_velocities_and_linear_with_positions_only():
    a, b = JtcState(np.array([0.0]), np.array([0.0])), JtcState(np.array([1.0]), np.array([0.0]))
    out = interpolate_between_points(0.0, a, 1.0, b, 0.25)    # 3 s^2 - 2 s^3
    assert_allclose([out.positions[0], out.velocities[0], out.accelerations[0]],
                    [0.15625, 1.125, 3.0], **TOL)
    out = interpolate_between_points(2.0, JtcState(np.array([1.0])), 4.0,
                                     JtcState(np.array([2.0])), 2.5)
    assert_allclose([out.positions[0], out.velocities[0], out.accelerations[0]],
                    [1.25, 0.5, 0.0], **TOL)
    # Velocities on one end only: linear (both ends must carry a field).
    out = interpolate_between_points(2.0, a, 4.0, JtcState(np.array([2.0])), 3.0)
    assert_allclose(out.positions, [1.0], **TOL)


def test_quintic_meets_both_end_states():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = JtcState(*rng.normal(size=(3, 4)))
        b = JtcState(*rng.normal(size=(3, 4)))
        duration = rng.uniform(0.002, 0.2)
        start = interpolate_between_points(1.0, a, 1.0 + duration, b, 1.0)
        end = interpolate_between_points(1.0, a, 1.0 + duration, b, 1.0 + duration)
        for got, want in ((start, a), (end, b)):
            assert_allclose(got.positions, want.positions, rtol=0, atol=1e-9)
            assert_allclose(got.velocities, want.velocities, rtol=0, atol=1e-7)
            assert_allclose(got.accelerations, want.accelerations, rtol=0, atol=1e-5)


def test_outside_the_segment_the_time_is_clamped_and_sampling_linear():
    a = JtcState(np.array([0.0]), np.array([5.0]), np.array([1.0]))
    b = JtcState(np.array([1.0]), np.array([5.0]), np.array([1.0]))
    out = interpolate_between_points(0.0, a, 2.0, b, 3.0)
    assert_allclose([out.positions[0], out.velocities[0], out.accelerations[0]],
                    [1.0, 0.5, 0.0], **TOL)


# ---- time base and the point before the trajectory -----------------------------------------

def test_zero_stamp_starts_at_the_first_sample_from_the_measured_state():
    jtc = controller()
    assert jtc.receive(msg([point(0.1, 1.0)]), now_s=5.0)
    command = jtc.update(5.01, [0.2])
    # Start 5.01, from the measurement 0.2 to 1.0 at 5.11, linear; sampled at 5.012.
    assert_allclose(command.positions, [0.2 + 0.8 * 0.002 / 0.1], **TOL)
    assert_allclose(command.velocities, [8.0], **TOL)
    assert jtc.trajectory.start_time_s == 5.01


def test_absolute_stamp_is_kept_and_a_late_first_sample_joins_mid_way():
    jtc = controller()
    assert jtc.receive(msg([point(0.0, 0.0), point(0.1, 1.0)], stamp=5.0), now_s=5.0)
    command = jtc.update(5.05, [0.3])
    # The segment 5.0 -> 5.1 between the message's points, sampled at 5.052: not from 0.3.
    assert_allclose(command.positions, [0.52], **TOL)
    assert jtc.trajectory.start_time_s == 5.0


def test_absolute_stamp_in_the_future_interpolates_from_the_state_at_the_first_sample():
    jtc = controller()
    assert jtc.receive(msg([point(0.05, 1.0)], stamp=5.05), now_s=5.0)
    command = jtc.update(5.0, [0.0])
    # From 0.0 at 5.0 to 1.0 at 5.1, sampled at 5.002.
    assert_allclose(command.positions, [0.02], **TOL)


def test_absolute_stamp_that_ends_in_the_past_is_rejected():
    jtc = controller()
    assert not jtc.receive(msg([point(0.01, 1.0)], stamp=5.0), now_s=5.02)
    assert 'non-zero start time (5.000000) that ends in the past (5.010000)' in \
        jtc.counters.last_rejection
    assert jtc.receive(msg([point(0.01, 1.0)], stamp=5.0), now_s=5.005)


def test_interpolate_from_desired_state_starts_from_the_last_command():
    points = [point(0.1, 1.0, 0.0, 0.0)]
    measured, desired = controller(), controller(interpolate_from_desired_state=True)
    for jtc in (measured, desired):
        jtc.receive(msg([point(0.01, 0.5, 0.0, 0.0)]), now_s=0.9)
        for k in range(10):
            jtc.update(1.0 + k * PERIOD, [0.0])       # the arm never moves (measured 0.0)
        last = jtc.command.positions.copy()
        jtc.receive(msg(points), now_s=1.019)
        jtc.update(1.02, [0.0])
    # After 10 updates the first message is over: the last command is its point, 0.5 at rest.
    assert_allclose(last, [0.5], **TOL)
    # Measured: from 0.0 (v 0, a 0 filled in) at 1.02 to 1.0 at 1.12; s = 0.002 of 0.1.
    s = 0.02
    assert_allclose(measured.command.positions, [10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5], **TOL)
    # Desired: from the last command 0.5 at the time of its update (1.018), to 1.0 at 1.12:
    # sampled at 1.022, s = 0.004 / 0.102.
    s = 0.004 / 0.102
    assert_allclose(desired.command.positions,
                    [0.5 + 0.5 * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)], **TOL)


# ---- replacement, hold, timeout ------------------------------------------------------------

def test_replacement_takes_effect_at_the_next_update_and_the_latest_wins():
    jtc = controller()
    jtc.receive(msg([point(1.0, 1.0)]), now_s=0.0)
    jtc.update(0.0, [0.0])
    jtc.receive(msg([point(1.0, -1.0)]), now_s=0.001)
    assert jtc.trajectory.msg.points[0].positions[0] == 1.0   # still the first one
    jtc.receive(msg([point(1.0, 2.0)]), now_s=0.0015)          # replaces it unseen
    command = jtc.update(PERIOD, [0.0])
    assert jtc.trajectory.msg.points[0].positions[0] == 2.0
    assert_allclose(command.positions, [2.0 * PERIOD], **TOL)  # from 0 at 0.002, at 0.004
    assert jtc.counters.accepted == 3


def test_after_the_last_point_the_point_is_held_with_its_velocity_as_given():
    jtc = controller(allow_nonzero_velocity_at_trajectory_end=True)
    jtc.receive(msg([point(0.01, 1.0, 0.7, 0.0)]), now_s=0.0)
    for k in range(20):
        command = jtc.update(k * PERIOD, [0.0])
    assert_allclose([command.positions[0], command.velocities[0], command.accelerations[0]],
                    [1.0, 0.7, 0.0], **TOL)


def test_cmd_timeout_holds_the_measured_position_after_the_last_point():
    jtc = controller(cmd_timeout_s=0.021)
    jtc.receive(msg([point(0.01, 1.0)]), now_s=0.0)
    times = np.arange(30) * PERIOD
    for t in times:
        jtc.update(t, [0.6])
        if jtc.counters.timeouts:
            break
    # Last point at 0.01; the timeout fires at the first update with traj time - 0.01 > 0.021.
    assert_allclose(t, 0.032, atol=1e-12)
    jtc.update(t + PERIOD, [0.6])
    assert_allclose(jtc.command.positions, [0.6], **TOL)
    assert_allclose(jtc.command.velocities, [0.0], **TOL)
    assert jtc.is_holding and jtc.counters.timeouts == 1


def test_cmd_timeout_not_above_goal_time_is_ignored():
    jtc = controller(cmd_timeout_s=0.02, goal_time_s=0.05)
    jtc.receive(msg([point(0.01, 1.0)]), now_s=0.0)
    for k in range(100):
        jtc.update(k * PERIOD, [0.6])
    assert jtc.counters.timeouts == 0
    assert_allclose(jtc.command.positions, [1.0], **TOL)


# ---- validate_trajectory_msg -----------------------------------------------------------------

def test_nonzero_end_velocity_is_rejected_unless_allowed():
    jtc = controller()
    assert not jtc.receive(msg([point(0.01, 1.0, 0.1)]), now_s=0.0)
    assert jtc.counters.last_rejection == \
        'Velocity of last trajectory point of joint j1 is not zero: 0.100000000000000'
    assert jtc.receive(msg([point(0.01, 1.0, 1e-8)]), now_s=0.0)    # below float epsilon
    assert jtc.receive(msg([point(0.01, 1.0, 0.1), point(0.02, 1.0, 0.0)]), now_s=0.0)
    assert controller(allow_nonzero_velocity_at_trajectory_end=True).receive(
        msg([point(0.01, 1.0, 0.1)]), now_s=0.0)


def test_foreign_joint_is_rejected_even_with_partial_goals():
    for partial in (False, True):
        jtc = controller(('j1', 'j2'), allow_partial_joints_goal=partial)
        assert not jtc.receive(msg([point(0.01, [1.0, 2.0])], names=('j1', 'gripper')), 0.0)
        assert jtc.counters.last_rejection == \
            "Incoming joint gripper doesn't match the controller's joints."
    jtc = controller(('j1', 'j2'))
    assert not jtc.receive(msg([point(0.01, [1.0, 2.0, 0.0])], names=('j1', 'j2', 'g')), 0.0)
    assert jtc.counters.last_rejection == \
        "Joints on incoming trajectory don't match the controller joints."


def test_missing_joint_is_rejected_unless_partial_goals_then_it_holds_its_command():
    jtc = controller(('j1', 'j2'), initial=np.array([0.0, 0.4]))
    assert not jtc.receive(msg([point(0.01, 1.0)], names=('j1',)), 0.0)
    assert jtc.counters.rejected == 1
    jtc = controller(('j1', 'j2'), initial=np.array([0.0, 0.4]), allow_partial_joints_goal=True)
    jtc.update(0.0, [0.0, 0.4])                                  # holds 0.0, 0.4
    assert jtc.receive(msg([point(0.01, 1.0)], names=('j1',)), 0.001)
    for k in range(1, 20):
        jtc.update(k * PERIOD, [0.0, 0.4])
    assert_allclose(jtc.command.positions, [1.0, 0.4], **TOL)


def test_joints_in_another_order_are_sorted_into_the_controllers():
    jtc = controller(('j1', 'j2'))
    assert jtc.receive(msg([point(0.002, [2.0, 1.0], [0.0, 0.0])], names=('j2', 'j1')), 0.0)
    for k in range(5):
        jtc.update(k * PERIOD, [0.0, 0.0])
    assert_allclose(jtc.command.positions, [1.0, 2.0], **TOL)


@pytest.mark.parametrize('bad, reason', [
    (msg([]), 'Empty trajectory received.'),
    (msg([point(0.02, 1.0), point(0.02, 2.0)]), 'not strictly increasing'),
    (msg([point(0.02, [1.0, 2.0])]), 'Mismatch between joint_names size (1) and positions (2)'),
    (msg([point(0.02, 1.0, [0.0, 0.0])]), 'velocities (2) at point #0'),
])
def test_malformed_messages_are_rejected_with_upstreams_reason(bad, reason):
    jtc = controller()
    assert not jtc.receive(bad, 0.0)
    assert reason in jtc.counters.last_rejection
    jtc.update(0.0, [0.3])                 # still holding the activation position
    assert_allclose(jtc.command.positions, [0.0], **TOL)


def test_settings_are_checked():
    with pytest.raises(ValueError, match='joints'):
        JtcSettings(('a', 'a'))
    with pytest.raises(ValueError, match='update_rate_hz'):
        JtcSettings(('a',), update_rate_hz=0.0)


# ---- the node, on the real topic ---------------------------------------------------------------

def test_node_runs_the_double_on_the_topic_at_its_rate_and_drives_the_arm(ros_env):
    from lipo_ros.nodes.simulation import SimulatedArm
    from lipo_ros.sim.jtc_node import JtcDoubleNode
    from rclpy.parameter import Parameter
    from ros_helpers import SimClock, spin_pending, wait_for_matched
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    from lipo_ros.conversions import seconds_to_duration

    sim = [Parameter('use_sim_time', value=True)]
    arm = ros_env.add_node(SimulatedArm(['j1', 'j2', 'gripper'], [0.0, 0.0, 0.0],
                                        rate_hz=500.0, command_topic=None,
                                        context=ros_env.context, parameter_overrides=sim))
    jtc = ros_env.add_node(JtcDoubleNode(JtcSettings(('j1', 'j2')), arm,
                                         context=ros_env.context, parameter_overrides=sim))
    clock = SimClock(ros_env, start_s=10.0, followers=[arm, jtc])
    sender = ros_env.create_node('sender')
    publisher = sender.create_publisher(JointTrajectory, '/arm_controller/joint_trajectory', 1)
    assert wait_for_matched(ros_env.executor, publisher, 5.0)

    def send(names, positions):
        message = JointTrajectory(joint_names=names)
        message.points = [JointTrajectoryPoint(positions=positions,
                                               time_from_start=seconds_to_duration(0.1))]
        publisher.publish(message)
        assert ros_env.spin_until(lambda: jtc.counters.accepted + jtc.counters.rejected
                                  >= sent[0], 5.0)

    sent = [1]
    send(['j1', 'j2', 'gripper'], [1.0, 1.0, 1.0])       # the gripper too: rejected
    sent[0] += 1
    send(['j2', 'j1'], [-0.5, 0.5])
    for _ in range(100):
        clock.advance(PERIOD)
        spin_pending(ros_env.executor)
    assert jtc.counters.rejected == 1 and jtc.counters.accepted == 1
    assert "don't match the controller joints" in jtc.counters.last_rejection
    times = np.array([record[0] for record in jtc.commands])
    assert len(times) >= 95
    assert_allclose(np.diff(times), PERIOD, rtol=0, atol=1e-9)
    assert_allclose(jtc.commands[-1][1], [0.5, -0.5], **TOL)   # held after the last point
    assert_allclose(arm.target, [0.5, -0.5, 0.0], **TOL)       # the gripper is not its joint
    assert abs(arm.position[0] - 0.5) < 0.05


def test_forward_command_double_writes_the_latest_command_at_its_rate(ros_env):
    # forward_position_controller: no interpolation, the latest command is written at every
    # update; a command of the wrong size fails the update (nothing written, counted, logged)
    # and the next good one is taken again.
    from lipo_ros.nodes.simulation import SimulatedArm
    from lipo_ros.sim.jtc_node import ForwardCommandDoubleNode
    from rclpy.parameter import Parameter
    from ros_helpers import SimClock, spin_pending, wait_for_matched
    from std_msgs.msg import Float64MultiArray

    sim = [Parameter('use_sim_time', value=True)]
    arm = ros_env.add_node(SimulatedArm(['j1', 'j2', 'gripper'], [0.1, 0.2, 0.0],
                                        rate_hz=500.0, command_topic=None,
                                        context=ros_env.context, parameter_overrides=sim))
    gripper = ros_env.add_node(ForwardCommandDoubleNode(['gripper'], arm,
                                                        context=ros_env.context,
                                                        parameter_overrides=sim))
    clock = SimClock(ros_env, start_s=20.0, followers=[arm, gripper])
    sender = ros_env.create_node('gripper_sender')
    publisher = sender.create_publisher(Float64MultiArray, '/gripper_controller/commands', 1)
    assert wait_for_matched(ros_env.executor, publisher, 5.0)

    def send(values):
        before = gripper.messages
        publisher.publish(Float64MultiArray(data=values))
        assert ros_env.spin_until(lambda: gripper.messages > before, 5.0)

    def run_updates(count):
        for _ in range(count):
            clock.advance(PERIOD)
            spin_pending(ros_env.executor)

    run_updates(5)
    assert not gripper.commands                 # nothing received: nothing written
    assert_allclose(arm.target, [0.1, 0.2, 0.0], **TOL)
    send([0.04])
    run_updates(20)
    times = np.array([record[0] for record in gripper.commands])
    assert len(times) >= 19
    assert_allclose(np.diff(times), PERIOD, rtol=0, atol=1e-9)
    assert all(record[1][0] == 0.04 for record in gripper.commands)   # the value as sent
    assert_allclose(arm.target, [0.1, 0.2, 0.04], **TOL)   # its joint only
    written = len(gripper.commands)
    send([0.5, 0.5])                            # two values for one interface
    run_updates(10)
    assert gripper.failed_updates >= 9 and len(gripper.commands) == written
    assert_allclose(arm.target, [0.1, 0.2, 0.04], **TOL)   # kept: the arm never jumps
    send([0.02])
    run_updates(5)
    assert_allclose(arm.target, [0.1, 0.2, 0.02], **TOL)
    assert gripper.commands[-1][1][0] == 0.02
