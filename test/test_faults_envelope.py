"""
The safety envelope through the nodes (issue 13): no message ends a node.

Also: absurd chunks at rest are refused, limits come from the URDF and cannot be loosened at
runtime, bypass is off unless allowed, and the one-process chain follows only its own plans.

Sim time, a fresh Context per test on its own domain (node_harness.py, faults_harness.py).
"""

from faults_harness import (assert_continuous, ChunkInjector, ClosedLoop, good_actions,
                            LogCapture, OutputProbe, run_until, trajectory, unhurried_chain)
import lipo_ros.nodes.chunk_receiver as chunk_receiver_module
from lipo_ros.nodes.common import PLAN_QOS, ROBOT_DESCRIPTION_QOS
import lipo_ros.nodes.interpolator as interpolator_module
from lipo_ros.nodes.interpolator import Interpolator
from node_harness import chain, DT, JOINTS, kw, run_for, START_S, truth
import numpy as np
from rclpy.parameter import Parameter
from ros_helpers import spin_future, wait_for_matched
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool
from trajectory_msgs.msg import JointTrajectory
from urdf_fixtures import planar_arm_urdf


def silent_at_rest(env, clock, policy, silent_s=3.0):
    """Let the policy go silent until the arm is at rest (the issue's reproduction)."""
    policy.enabled = False
    run_for(env, clock, silent_s)


def count_commands(recorder):
    return len(recorder.commands)


# ------------------------------------------------------------- item 1: no message ends a node
def test_an_exception_while_processing_a_chunk_rejects_it_and_the_stream_goes_on(ros_env):
    # Old code: the exception left the subscription callback, spin() re-raised it and the
    # process exited (the issue: np.linspace 'Maximum allowed size exceeded').
    # A policy that plans from where the arm is, so that it resumes from the rest position.
    policy_infer = ClosedLoop(None)
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(
        ros_env, policy_kwargs=kw(infer=policy_infer))
    policy_infer.interpolator = interpolator
    probe = OutputProbe(interpolator)
    logs = LogCapture(smoother)
    receiver_logs = LogCapture(receiver)
    assert run_until(ros_env, clock, lambda: smoother.accepted >= 2, 3.0)
    silent_at_rest(ros_env, clock, policy)
    injector = ChunkInjector(ros_env)

    original = smoother.timeline.on_chunk
    failures = []

    def broken(*args):
        failures.append(args)
        raise ValueError('Maximum allowed size exceeded')

    smoother.timeline.on_chunk = broken
    for attempt in range(3):
        t_obs = clock.now_s - 0.02
        injector.publish(trajectory(t_obs, good_actions(t_obs)))
        assert ros_env.spin_until(lambda: len(failures) == attempt + 1, 5.0)
        run_for(ros_env, clock, 0.1)
    assert smoother.rejects.counts['internal_error'] == 3
    assert smoother.diagnostics_values()['rejected_internal_error'] == 3
    tracebacks = [m for m in logs.having('error', 'internal_error') if 'Traceback' in m]
    assert len(tracebacks) == 1 and 'Maximum allowed size exceeded' in tracebacks[0]

    # The receiver: a decoder that raises (say, on corrupted CDR) is one reject too.
    def broken_decode(*args, **kwargs):
        raise IndexError('index 7 is out of bounds')

    chunk_receiver_module.chunk_from_joint_trajectory, decode = (
        broken_decode, chunk_receiver_module.chunk_from_joint_trajectory)
    try:
        injector.publish(trajectory(clock.now_s, good_actions(clock.now_s)))
        assert ros_env.spin_until(lambda: receiver.rejects.counts['internal_error'] == 1, 5.0)
    finally:
        chunk_receiver_module.chunk_from_joint_trajectory = decode
    assert [m for m in receiver_logs.having('error', 'internal_error') if 'Traceback' in m]

    # The stream never stopped, and a good chunk afterwards is used.
    smoother.timeline.on_chunk = original
    commands = count_commands(recorder)
    policy.enabled = True
    accepted = smoother.accepted
    assert run_until(ros_env, clock, lambda: smoother.accepted > accepted, 3.0)
    run_for(ros_env, clock, 0.3)
    assert count_commands(recorder) > commands + 100
    assert_continuous(recorder, probe)


def test_an_exception_while_decoding_a_plan_rejects_it_and_the_interpolator_streams_on(
        ros_env):
    interpolator = ros_env.add_node(Interpolator(
        context=ros_env.context, parameter_overrides=[
            Parameter('joint_names', value=JOINTS), Parameter('realtime_thread', value=False)]))
    publisher = ros_env.create_node('plan_source').create_publisher(
        JointTrajectory, '/lipo/plan', PLAN_QOS)
    assert wait_for_matched(ros_env.executor, publisher, 10.0)

    def broken_decode(*args, **kwargs):
        raise RuntimeError('decoder bug')

    interpolator_module.plan_from_joint_trajectory, decode = (
        broken_decode, interpolator_module.plan_from_joint_trajectory)
    try:
        publisher.publish(trajectory(START_S, good_actions(START_S)))
        assert ros_env.spin_until(lambda: interpolator.plans_rejected == 1, 5.0)
    finally:
        interpolator_module.plan_from_joint_trajectory = decode
    assert interpolator.plan_internal_errors == 1 and interpolator.plans_received == 0
    # Still alive: the next (good) plan is taken.
    publisher.publish(trajectory(START_S, good_actions(START_S)))
    assert ros_env.spin_until(lambda: interpolator.plans_received == 1, 5.0)


# ---------------------------------------------------- item 2: absurd chunks at rest refused
def test_absurd_chunks_at_rest_are_rejected_never_ramped_to(ros_env):
    # Old code: 1e200 rad raised in the ramp (the node died); 1e3 rad and degrees became
    # ramps of an hour; 5 rad a ramp of 19 s. Now each is a reject with its own reason.
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(ros_env)
    probe = OutputProbe(interpolator)
    assert run_until(ros_env, clock, lambda: smoother.accepted >= 2, 3.0)
    silent_at_rest(ros_env, clock, policy)
    held = np.array(interpolator.last_command[1])
    injector = ChunkInjector(ros_env)
    plan = smoother.timeline.plan
    cases = [(1e200, 'implausible_position', receiver), (1e3, 'implausible_position', receiver),
             ('degrees', 'implausible_position', receiver), (5.0, 'ramp_too_far', smoother)]
    for value, reason, node in cases:
        t_obs = clock.now_s - 0.02
        actions = (np.degrees(good_actions(t_obs)) if value == 'degrees'
                   else np.full((50, 3), value))
        before = node.rejects.counts[reason]
        injector.publish(trajectory(t_obs, actions))
        assert ros_env.spin_until(lambda: node.rejects.counts[reason] > before or (
            run_until(ros_env, clock, lambda: node.rejects.counts[reason] > before, DT)), 5.0)
        run_for(ros_env, clock, 0.1)
    assert smoother.timeline.plan is plan and smoother.ramps == 0
    _, q, qd, _ = probe.arrays(clock.now_s - 0.5)
    np.testing.assert_array_equal(q, np.tile(held, (len(q), 1)))
    assert np.all(qd == 0.0)


# ------------------------------------------------------------ item 6: limits from the URDF
def urdf_chain(env, extra=(), publish_state=True):
    return chain(env, extra=(Parameter('limits_from_urdf', value=True),) + tuple(extra),
                 publish_state=publish_state)


def test_limits_from_urdf_path_and_the_parameters_win(ros_env, tmp_path):
    # Old code: no limits_from_urdf, the URDF's limits were never read.
    path = tmp_path / 'arm.urdf'
    path.write_text(planar_arm_urdf())
    nodes = urdf_chain(ros_env, extra=(Parameter('urdf_path', value=str(path)),
                                       Parameter('velocity_limit_rad_s', value=[0.8])))
    smoother = nodes[1]
    config = smoother.timeline.config
    # j3 is continuous: bounded by max_abs_position_rad only.
    assert config.position_lower_rad == (-2.5, -2.5, -config.max_abs_position_rad)
    assert config.position_upper_rad == (2.5, 2.5, config.max_abs_position_rad)
    # The parameter (0.8 for every joint) wins over the URDF's velocity="1".
    assert config.velocity_limit_rad_s == (0.8, 0.8, 0.8)
    assert smoother.diagnostics_values()['urdf_limits'].startswith('from urdf_path')
    # A later re-tuning keeps the URDF's limits (the config is rebuilt from parameters).
    result, = smoother.set_parameters([Parameter('eps_path_rad', value=[0.004])])
    assert result.successful
    assert smoother.timeline.config.position_lower_rad[0] == -2.5


def test_limits_from_robot_description_no_start_before_the_urdf(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = urdf_chain(
        ros_env, publish_state=False)
    state = ros_env.create_node('state_pub').create_publisher(JointState, '/joint_states', 10)
    assert wait_for_matched(ros_env.executor, state, 10.0)
    state.publish(JointState(name=JOINTS, position=truth(START_S).tolist()))
    run_for(ros_env, clock, 0.2)
    assert not smoother.timeline.started and smoother.waiting_for_urdf_limits
    description = ros_env.create_node('robot_state_publisher').create_publisher(
        String, '/robot_description', ROBOT_DESCRIPTION_QOS)
    description.publish(String(data=planar_arm_urdf()))
    assert ros_env.spin_until(lambda: smoother.urdf_limits is not None, 5.0)
    state.publish(JointState(name=JOINTS, position=truth(START_S).tolist()))
    assert ros_env.spin_until(lambda: smoother.timeline.started, 5.0)
    config = smoother.timeline.config
    assert config.position_upper_rad[:2] == (2.5, 2.5)
    assert config.velocity_limit_rad_s == (1.0, 1.0, 1000.0)


# -------------------------------------- item 8: re-tuning and services cannot defeat limits
def call(env, node, srv_type, name, request):
    client = node.create_client(srv_type, name)
    assert client.wait_for_service(timeout_sec=10.0)
    return spin_future(env.executor, client.call_async(request), 10.0)


def test_limit_parameters_are_read_only_on_every_node(ros_env):
    # Old code: anyone on the domain could remove or tighten them (the interpolator's output
    # then moved 0.5 rad in one tick).
    limits = (Parameter('position_lower_rad', value=[-1.0] * 3),
              Parameter('position_upper_rad', value=[1.0] * 3))
    nodes = chain(ros_env, extra=limits)
    for node in nodes[:3]:
        for parameter in (Parameter('position_upper_rad', value=[0.5] * 3),
                          Parameter('position_lower_rad', Parameter.Type.DOUBLE_ARRAY, []),
                          Parameter('velocity_limit_rad_s', value=[100.0]),
                          Parameter('max_abs_position_rad', value=1000.0),
                          Parameter('max_chunk_jump_rad', value=10.0)):
            result, = node.set_parameters([parameter])
            assert not result.successful and 'read-only' in result.reason, (
                node.get_name(), parameter.name)
    assert nodes[1].timeline.config.position_upper_rad == (1.0,) * 3


def test_bypass_is_refused_unless_allowed(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    operator = ros_env.create_node('operator')
    response = call(ros_env, operator, SetBool, '/lipo_smoother/bypass',
                    SetBool.Request(data=True))
    assert not response.success and 'allow_bypass' in response.message
    assert smoother.timeline.smoothing_enabled
    # Switching it off is always allowed.
    response = call(ros_env, operator, SetBool, '/lipo_smoother/bypass',
                    SetBool.Request(data=False))
    assert response.success


def test_the_one_process_chain_ignores_plans_it_did_not_make(ros_env):
    # Passes on the old code as well: in the chain the interpolator never subscribed to
    # /lipo/plan (plans arrive through plan_listeners); this keeps it so.
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    assert run_until(ros_env, clock, lambda: smoother.accepted >= 2, 3.0)
    assert interpolator.count_subscribers('/lipo/plan') >= 1   # the recorder's
    plans = interpolator.plans_received
    intruder = ros_env.create_node('intruder').create_publisher(JointTrajectory, '/lipo/plan',
                                                                PLAN_QOS)
    assert wait_for_matched(ros_env.executor, intruder, 10.0)
    policy.enabled = False
    intruder.publish(trajectory(clock.now_s, np.full((50, 3), 2.0)))
    run_for(ros_env, clock, 0.2)
    assert interpolator.plans_received == plans
    assert np.max(np.abs(interpolator.last_command[1])) < 1.5
    assert not [s for s in interpolator.subscriptions if s.topic_name == '/lipo/plan']
