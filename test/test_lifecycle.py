"""
The smoother's states on a real robot (issue 15 item 2 and 3).

Shutdown: SIGINT / SIGTERM mid-motion runs the stop tail to rest before exiting. Resume
(activate) re-anchors at the measured joint state, refusing a large mismatch. A measured
state off the commanded trajectory while moving is a WARN. Clock jumps (sim reset, a clock
step) restart the plan at the measured state, so chunks are accepted again at once.
"""

import signal

from diagnostic_msgs.msg import DiagnosticStatus
from lipo_ros.nodes.common import ClockStepDetector, stop_motion_smoothly
from node_harness import chain, JOINTS, run_for, START_S, TICK, truth
import numpy as np
from numpy.testing import assert_allclose
import pytest
from ros_helpers import child_process
from ros_helpers import signal_and_wait_for_exit
from ros_helpers import spin_until, wait_for_matched
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

# Velocity change between two 400 Hz commands of a smooth stop (the stop tail decelerates at
# most at the default 5 rad/s^2 stop acceleration: 0.0125 rad/s per 400 Hz tick).
SMOOTH_VELOCITY_STEP_RAD_S = 0.1


def _velocities(recorder):
    return np.array([c[3] for c in recorder.commands])


def test_shutdown_stop_brings_the_commands_to_rest_continuously(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    run_for(ros_env, clock, 1.5)
    moving = np.abs(_velocities(recorder)[-1])
    assert np.max(moving) > 0.2, 'the arm must be moving when the signal comes'
    before = len(recorder.commands)

    # What spin_node_main runs after the first signal, with the spin stepping sim time.
    came_to_rest = stop_motion_smoothly(
        [receiver, smoother, interpolator], lambda: run_for(ros_env, clock, TICK),
        wall_clock=lambda: clock.now_s)

    assert came_to_rest
    velocities = _velocities(recorder)[before - 1:]
    assert len(velocities) > 10
    # Continuous: no velocity step anywhere in the stop, and at rest at the end.
    assert np.max(np.abs(np.diff(velocities, axis=0))) < SMOOTH_VELOCITY_STEP_RAD_S
    assert_allclose(velocities[-1], 0.0, atol=1e-9)
    # Within the stop tail (15 steps at 30 Hz) plus what was committed.
    assert clock.now_s - recorder.commands[before - 1][0] < 1.0


CHAIN_CHILD = r"""
import numpy as np
from lipo_ros.nodes.bringup import make_chain
from lipo_ros.nodes.common import spin_node_main
from lipo_ros.nodes.simulation import PolicyStandIn
from rclpy.parameter import Parameter

JOINTS = ['j1', 'j2', 'j3']


def infer(t_obs):
    t = t_obs + np.arange(50)[:, None] / 30.0
    return 0.3 * np.sin(1.5 * t) * np.array([1.0, -0.7, 0.8])


def make():
    nodes = make_chain(parameter_overrides=[
        Parameter('joint_names', value=JOINTS), Parameter('joint_state_timeout_s', value=0.2),
        Parameter('initial_positions', value=[0.0, 0.0, 0.0]),
        Parameter('realtime_priority', value=0), Parameter('executor_priority', value=0)])
    return list(nodes) + [PolicyStandIn(infer, 0.05, JOINTS, 1.0 / 30.0)]


spin_node_main(make, args=[])
"""


def test_sigterm_mid_motion_streams_the_stop_then_exits_cleanly(ros_env):
    listener = ros_env.create_node('command_listener')
    commands = []
    subscription = listener.create_subscription(
        JointTrajectory, '/arm_controller/joint_trajectory',
        lambda msg: commands.append(np.array(msg.points[0].velocities)), 100)
    with child_process(CHAIN_CHILD) as process:
        assert wait_for_matched(ros_env.executor, subscription, 20.0)
        # Moving: the policy's sine has been followed for a while.
        assert spin_until(ros_env.executor, lambda: len(commands) > 400
                          and np.max(np.abs(commands[-1])) > 0.1, 30.0), len(commands)
        err, _ = signal_and_wait_for_exit(ros_env.executor, process, signal.SIGTERM)
    assert process.returncode == 0, err
    assert 'Traceback' not in err, err
    # The stream ended at rest, not mid-motion (before: JTC held the last moving point).
    assert_allclose(commands[-1], 0.0, atol=1e-6)
    last = np.array(commands[-100:])
    # Under load ticks may be late, so the bound is loose: a stop, not a step of 0.1+ rad/s.
    assert np.max(np.abs(np.diff(last, axis=0))) < 3 * SMOOTH_VELOCITY_STEP_RAD_S


def _publish_state(ros_env, q):
    node = getattr(ros_env, '_state_node', None)
    if node is None:
        node = ros_env._state_node = ros_env.create_node('measured_state')
        ros_env._state_publisher = node.create_publisher(JointState, '/joint_states', 10)
        assert wait_for_matched(ros_env.executor, ros_env._state_publisher, 10.0)
    ros_env._state_publisher.publish(JointState(name=JOINTS, position=list(q)))


def _hold_until_at_rest(ros_env, smoother, clock):
    success, _ = smoother.resume(clock.now_s)  # not holding: nothing happens
    assert success
    smoother.timeline.hold(clock.now_s)
    run_for(ros_env, clock, 1.0)
    assert clock.now_s > smoother.timeline.plan.rest_time_s
    return smoother.timeline.plan.final_position.copy()


def test_resume_reanchors_at_the_measured_state_after_hand_guiding(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    run_for(ros_env, clock, 1.0)
    rest = _hold_until_at_rest(ros_env, smoother, clock)
    # Hand-guided while held: 0.08 rad on one joint, 0.03 on another, 3 mrad noise.
    rng = np.random.default_rng(4)
    moved = rest + np.array([0.08, -0.03, 0.0]) + rng.uniform(-0.003, 0.003, 3)
    _publish_state(ros_env, moved)
    assert ros_env.spin_until(
        lambda: np.allclose(smoother.measured_positions(), moved), 5.0)

    success, message = smoother.resume(clock.now_s)

    assert success, message
    assert 're-anchored' in message
    assert smoother.reanchors == 1 and not smoother.timeline.holding
    assert_allclose(smoother.timeline.plan.final_position, moved, atol=1e-12)
    run_for(ros_env, clock, 0.3)
    # The interpolator switched from its rest to the measured position, then follows
    # chunks from there (accepted, not stale: chunk requests go out again).
    accepted = smoother.accepted
    run_for(ros_env, clock, 1.0)
    assert smoother.accepted >= accepted + 1, (smoother.rejects.counts,
                                               receiver.rejects.counts)


def test_resume_refuses_a_large_mismatch_and_keeps_holding(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    run_for(ros_env, clock, 1.0)
    rest = _hold_until_at_rest(ros_env, smoother, clock)
    _publish_state(ros_env, rest + np.array([0.0, 0.35, 0.0]))
    assert ros_env.spin_until(
        lambda: abs(smoother.measured_positions()[1] - rest[1] - 0.35) < 1e-9, 5.0)

    success, message = smoother.resume(clock.now_s)

    assert not success
    assert 'reanchor_max_mismatch_rad' in message and 'j2' in message
    assert smoother.timeline.holding
    assert_allclose(smoother.timeline.plan.final_position, rest, atol=1e-12)


def test_measured_state_off_the_trajectory_while_moving_is_a_warning(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    run_for(ros_env, clock, 0.5)
    assert smoother.path_tolerance_violations == 0
    # The controller stopped following (a fault, a collision): the arm stays at the start,
    # and joint_state_broadcaster says so (20 Hz of sim time).
    for _ in range(20):
        _publish_state(ros_env, truth(START_S))
        run_for(ros_env, clock, 0.05)
    assert smoother.path_tolerance_violations > 0
    assert smoother.path_deviation_rad > 0.1
    statuses = []
    original = smoother._diagnostics.publish
    smoother._diagnostics.publish = lambda array: statuses.extend(array.status)
    smoother._path_violations_reported = 0
    smoother._publish_diagnostics()
    smoother._diagnostics.publish = original
    assert statuses[0].level == DiagnosticStatus.WARN
    assert 'commanded trajectory' in statuses[0].message


def _positions(recorder):
    return np.array([c[2] for c in recorder.commands])


def test_backward_clock_jump_resets_and_chunks_are_accepted_at_once(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    run_for(ros_env, clock, 0.5)    # sim time 100.5 s
    q_commanded = _positions(recorder)[-1]
    _publish_state(ros_env, q_commanded)
    assert ros_env.spin_until(
        lambda: np.allclose(smoother.measured_positions(), q_commanded), 5.0)
    accepted, rejected = smoother.accepted, smoother.rejects.total
    before = len(recorder.commands)

    clock.set_time(0.5)       # the simulator was reset
    run_for(ros_env, clock, 1.0)

    assert smoother.clock_jumps == 1 and interpolator.clock_jumps == 1
    # Chunks at once again (before: every one rejected as out of order for 100 s).
    assert smoother.accepted >= accepted + 2, smoother.rejects.counts
    assert smoother.rejects.total - rejected <= 2, smoother.rejects.counts
    # The command never jumped: from where it was, along the new plans.
    positions = _positions(recorder)[before - 1:]
    assert np.max(np.abs(np.diff(positions, axis=0))) < 0.01


def test_forward_clock_step_does_not_move_the_command_in_one_tick(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    run_for(ros_env, clock, 0.5)
    q_commanded = _positions(recorder)[-1]
    _publish_state(ros_env, q_commanded)
    assert ros_env.spin_until(
        lambda: np.allclose(smoother.measured_positions(), q_commanded), 5.0)
    before = len(recorder.commands)
    accepted = smoother.accepted

    clock.advance(1.5)        # a clock step (NTP at boot)
    run_for(ros_env, clock, 1.0)

    positions = _positions(recorder)[before - 1:]
    # Before: 1.164 rad in one tick.
    assert np.max(np.abs(np.diff(positions, axis=0))) < 0.01
    assert smoother.clock_jumps == 1
    assert smoother.accepted >= accepted + 2, smoother.rejects.counts


def test_clock_step_detector_sees_steps_not_late_ticks():
    detector = ClockStepDetector(0.5)
    assert not detector.check(10.0, 1000.0)
    assert not detector.check(10.0025, 1000.0025)
    assert not detector.check(10.2, 1000.2)       # a tick 200 ms late: both clocks moved
    assert detector.check(11.7025, 1000.2025)     # NTP stepped the clock +1.5 s
    assert not detector.check(11.705, 1000.205)
    assert detector.check(11.0, 1000.2075)        # stepped back


def test_wall_time_clock_step_restarts_the_smoother_at_the_measured_state(ros_env):
    # Under wall time rcl calls no jump callback for a system clock step; the smoother's tick
    # compares ROS time with the steady clock. Ticks are driven by hand with chosen times.
    from lipo_ros.nodes.smoother import Smoother
    from rclpy.parameter import Parameter
    from rclpy.time import Time
    smoother = ros_env.add_node(Smoother(context=ros_env.context, parameter_overrides=[
        Parameter('joint_names', value=JOINTS),
        Parameter('initial_positions', value=[0.1, 0.2, 0.3])]))
    start_s = smoother.get_clock().now().nanoseconds * 1e-9
    smoother._start(start_s, np.array([0.1, 0.2, 0.3]), 'test position')
    smoother._tick(Time(nanoseconds=int(start_s * 1e9)))
    assert smoother.clock_jumps == 0
    smoother._tick(Time(nanoseconds=int((start_s + 1.5) * 1e9)))
    assert smoother.clock_jumps == 1
    # The reset plan starts at the stepped time (requests resume at once).
    assert smoother.timeline.plan.start_time_s == pytest.approx(start_s + 1.5, abs=1e-6)


def test_the_wall_clock_step_detector_ignores_read_out_skew_and_late_ticks():
    from lipo_ros.nodes.common import ClockStepDetector
    detector = ClockStepDetector(0.5)
    assert not detector.check(100.0, 5.0)
    # A tick 200 ms late moves both clocks; a thread preempted between the two reads sees them
    # a few ms apart either way (a loaded demo run: a 1 ms backward tolerance restarted the
    # plan at the measured state).
    assert not detector.check(100.2, 5.2)
    assert not detector.check(100.23, 5.234)
    assert not detector.check(100.26, 5.26)
    # Real steps: NTP forward by 1.5 s, or backward by a second.
    assert detector.check(101.79, 5.29)
    assert detector.check(100.8, 5.32)
