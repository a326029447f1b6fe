"""
The three nodes over real topics, in sim time, with a fake policy answering requests.

Time is driven by the test (see node_harness.py), so the runs are deterministic.
"""

import time

from diagnostic_msgs.msg import DiagnosticArray
from domain_coordinator import domain_id as reserved_domain
from lipo_ros.conversions import plan_from_joint_trajectory, seconds_to_time
from lipo_ros.core.follower import JOIN_SMOOTH_KNOTS
from lipo_ros.core.spline import QuinticSpline
from lipo_ros.nodes.bringup import make_chain
from lipo_ros.nodes.simulation import PolicyStandIn
from node_harness import (Biased, chain, DT, JOINTS, kw, record_outcomes, run_for, START_S,
                          TICK, truth)
import numpy as np
from numpy.testing import assert_allclose
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from ros_helpers import SimClock, spin_pending, wait_for_matched
from sensor_msgs.msg import JointState
from std_msgs.msg import Header
from trajectory_msgs.msg import JointTrajectory


def test_chain_streams_at_400hz_without_stalls_within_bounds(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    outcomes = record_outcomes(smoother)
    run_for(ros_env, clock, 3.0)

    # 400 Hz in sim time: one command per tick once the first plan was there.
    times = np.array([c[0] for c in recorder.commands])
    assert len(times) >= 0.97 * 3.0 * 400
    assert np.max(np.diff(times)) <= TICK + 1e-9
    assert len(outcomes) >= 3
    assert receiver.rejects.total == 0 and smoother.rejects.total == 0
    assert smoother.timeline.starvation_events == 0
    assert smoother.requests_sent >= len(outcomes)

    # Bounds: every accepted plan within eps of its reference, eps = 0 on the frozen window.
    for outcome in outcomes:
        steps = outcome.plan.steps[:outcome.plan.motion_steps]
        assert np.all(np.abs(steps - outcome.q_ref) <= outcome.eps_bound + 1e-12)
        assert np.all(outcome.eps[:outcome.delay_steps + 1] == 0.0)

    # C2 at the 400 Hz output: consecutive commands agree with their own derivatives, across
    # every plan switch too (a jump would show as a spike in these residuals).
    q = np.array([c[2] for c in recorder.commands])
    qd = np.array([c[3] for c in recorder.commands])
    qdd = np.array([c[4] for c in recorder.commands])
    assert np.max(np.abs(np.diff(q, axis=0))) < 0.01
    assert np.max(np.abs(np.diff(qd, axis=0))) < 0.05
    assert np.max(np.abs(np.diff(qdd, axis=0))) < 3.0
    velocity_residual = np.diff(q, axis=0) - 0.5 * (qd[1:] + qd[:-1]) * TICK
    assert np.max(np.abs(velocity_residual)) < 1e-5


def test_output_equals_the_core_plan_spline(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    sampled = []
    original_sample = interpolator.follower.sample

    def sample(t):
        result = original_sample(t)
        sampled.append((t, result))
        return result

    interpolator.follower.sample = sample
    run_for(ros_env, clock, 2.5)
    spin_pending(ros_env.executor)
    assert len(recorder.plans) >= 3
    # Every message carries exactly what the spline gave at the tick's clock time (the
    # recorder's own receive time may lag a tick, so messages are matched by order).
    assert len(recorder.commands) == len(sampled)
    for (_, names, q, qd, qdd), (t, (sq, sqd, sqdd)) in zip(recorder.commands, sampled):
        assert names == JOINTS
        np.testing.assert_array_equal(q, sq)
        np.testing.assert_array_equal(qdd, sqdd)
    checked = 0
    for t, (q, qd, qdd) in sampled:
        # Once past the switch's join (its segment and the knots of least jerk after it),
        # the output is exactly the quintic spline of the plan the smoother published last.
        published = [p for p in recorder.plans if p[0] <= t - TICK]
        if not published or t - published[-1][0] < (JOIN_SMOOTH_KNOTS + 2) * DT:
            continue
        plan_time, (start_s, dt, positions) = published[-1]
        if t < start_s + dt:
            continue
        expected = QuinticSpline.through_samples(start_s, dt, positions).evaluate(t)
        np.testing.assert_allclose(q, expected[0], atol=1e-9)
        np.testing.assert_allclose(qd, expected[1], atol=1e-7)
        np.testing.assert_allclose(qdd, expected[2], atol=1e-5)
        checked += 1
    assert checked > 400


def test_joint_names_are_mapped_by_name(ros_env):
    order = [2, 0, 1]
    names = [JOINTS[i] for i in order]
    receiver, smoother, interpolator, policy, clock, recorder = chain(
        ros_env, policy_kwargs=kw(infer=Biased(bias=0.0, order=order), joint_names=names))
    run_for(ros_env, clock, 1.5)
    assert smoother.accepted >= 1
    t, _, q, _, _ = recorder.commands[-1]
    # Smooth and unbiased policy: the output tracks the truth in the configured order.
    np.testing.assert_allclose(q, truth(t), atol=0.01)


def test_float64_array_chunks(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(
        ros_env, extra=[Parameter('array_latency_s', value=0.1)],
        policy_kwargs=kw(as_array=True, infer=Biased(bias=0.0)))
    outcomes = record_outcomes(smoother)
    run_for(ros_env, clock, 1.5)
    assert receiver.accepted >= 2 and smoother.accepted >= 2
    # No stamp: the observation is arrival - array_latency_s, i.e. the request time here.
    requests = list(policy.requests)
    for outcome, t_request in zip(outcomes, requests):
        assert outcome.latency_s == pytest.approx(0.1, abs=TICK + 1e-6)
    assert recorder.commands and np.allclose(recorder.commands[-1][2],
                                             truth(recorder.commands[-1][0]), atol=0.01)


def test_waits_for_joint_states_then_starts_from_initial_positions(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(
        ros_env, extra=[Parameter('initial_positions', value=[0.1, 0.2, 0.3])],
        publish_state=False)
    run_for(ros_env, clock, 0.5)
    assert not smoother.timeline.started and not recorder.commands
    run_for(ros_env, clock, 0.6)
    assert smoother.timeline.started
    np.testing.assert_allclose(recorder.commands[0][2], [0.1, 0.2, 0.3], atol=1e-12)


def test_stamps_round_trip():
    stamp = seconds_to_time(START_S + 0.123456789)
    assert (stamp.sec, stamp.nanosec) == (100, 123456789)


def test_forward_position_controller_output(ros_env):
    from std_msgs.msg import Float64MultiArray
    from ros_helpers import wait_for_matched

    receiver, smoother, interpolator, policy, clock, recorder = chain(
        ros_env, extra=[Parameter('output_mode', value='both')])
    arrays = []
    listener = ros_env.create_node('array_listener')
    subscription = listener.create_subscription(
        Float64MultiArray, '/forward_position_controller/commands',
        lambda msg: arrays.append(list(msg.data)), 10)
    assert wait_for_matched(ros_env.executor, subscription, 10.0)
    run_for(ros_env, clock, 0.5)
    spin_pending(ros_env.executor)
    assert len(arrays) >= 150
    # Same samples on both outputs, in the configured joint order.
    trajectory_positions = [list(c[2]) for c in recorder.commands]
    assert arrays[-50:] == trajectory_positions[-50:]


@pytest.mark.parametrize('priority', [7, 0])
def test_smoother_executor_thread_gets_its_priority(ros_env, priority):
    import os
    import threading

    from lipo_ros.nodes.smoother import Smoother
    from lipo_ros.realtime import set_fifo_priority

    smoother = ros_env.add_node(Smoother(
        context=ros_env.context,
        parameter_overrides=[Parameter('joint_names', value=JOINTS),
                             Parameter('executor_priority', value=priority)]))
    seen = {}

    def spin_thread():
        # A thread of its own: the test's thread keeps its scheduling.
        seen['permitted'] = set_fifo_priority(1) is None
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        smoother.prioritise_executor_thread()
        seen['policy'] = os.sched_getscheduler(0)
        seen['priority'] = os.sched_getparam(0).sched_priority

    thread = threading.Thread(target=spin_thread)
    thread.start()
    thread.join()
    if priority and seen['permitted']:
        assert (seen['policy'], seen['priority']) == (os.SCHED_FIFO, priority)
    else:
        # 0 = normal scheduling; without the permission the node warns and stays normal.
        assert seen['policy'] == os.SCHED_OTHER


@pytest.mark.parametrize('loop_priority, expected', [(10, 9), (50, 20), (0, 0)])
def test_chain_executor_stays_below_the_400hz_loop(ros_env, loop_priority, expected):
    # In the one-process chain the executor runs the QP: it must never outrank the loop.
    import os
    import threading

    from lipo_ros.nodes.bringup import make_chain
    from lipo_ros.realtime import set_fifo_priority

    overrides = [Parameter('joint_names', value=JOINTS),
                 Parameter('realtime_priority', value=loop_priority)]
    nodes = make_chain(context=ros_env.context, parameter_overrides=overrides)
    for node in nodes:
        ros_env.add_node(node)
    smoother, interpolator = nodes[1], nodes[2]
    assert interpolator.loop_priority == loop_priority   # wall clock here: the loop runs
    seen = {}

    def spin_thread():
        seen['permitted'] = set_fifo_priority(1) is None
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        smoother.prioritise_executor_thread(below=interpolator.loop_priority)
        seen['priority'] = os.sched_getparam(0).sched_priority

    thread = threading.Thread(target=spin_thread)
    thread.start()
    thread.join()
    assert seen['priority'] == (expected if seen['permitted'] else 0)


def test_frozen_window_covers_the_qp_budget_until_chunk_times_are_measured(ros_env):
    # The first chunks are the slowest (an OSQP set-up for a new delay window, cold code):
    # without a measurement the smoother assumes the QP's whole time budget, then measures.
    from lipo_ros.nodes.smoother import HANDOFF_MARGIN_S, Smoother

    smoother = ros_env.add_node(Smoother(
        context=ros_env.context,
        parameter_overrides=[Parameter('joint_names', value=JOINTS),
                             Parameter('solver_time_limit_s', value=0.03)]))
    assert smoother._handoff_s == pytest.approx(0.03 + HANDOFF_MARGIN_S, abs=1e-12)
    smoother._process_times.extend([0.001, 0.002, 0.001, 0.003])
    assert smoother._handoff_estimate_s() == pytest.approx(0.03 + HANDOFF_MARGIN_S, abs=1e-12)
    smoother._process_times.append(0.002)
    assert smoother._handoff_estimate_s() == pytest.approx(
        float(np.percentile([0.001, 0.002, 0.001, 0.003, 0.002], 95)) + HANDOFF_MARGIN_S,
        abs=1e-12)


# Robot 2 stands elsewhere: a jump to robot 1's joint states would be far outside any bound.
ROBOT2_OFFSET = np.array([0.3, -0.2, 0.15])


def test_two_namespaced_chains_on_one_domain_stay_apart(ros_env):
    # Two robots, as two launches with __ns:=/robot1 and __ns:=/robot2 would start them, on
    # the default (relative) topic names: each chain must start from its own joint states,
    # answer its own policy and command its own controller, and nothing may reach the root.
    robots = {'/robot1': np.zeros(3), '/robot2': ROBOT2_OFFSET}
    overrides = [Parameter('use_sim_time', value=True), Parameter('joint_names', value=JOINTS),
                 Parameter('joint_state_timeout_s', value=1.0)]
    listener = ros_env.create_node('listener')
    chains, commands, plans, statuses, sim = {}, {}, {}, [], {}
    followers = []
    for seed, (namespace, offset) in enumerate(robots.items()):
        nodes = make_chain(context=ros_env.context, namespace=namespace,
                           parameter_overrides=overrides)
        biased = Biased(seed=seed)
        policy = PolicyStandIn(lambda t, biased=biased, offset=offset: biased(t) + offset, 0.1,
                               JOINTS, DT, context=ros_env.context, namespace=namespace,
                               parameter_overrides=[Parameter('use_sim_time', value=True)])
        for node in nodes + [policy]:
            ros_env.add_node(node)
        chains[namespace] = nodes + [policy]
        followers += nodes + [policy]
        commands[namespace], plans[namespace] = [], []
        listener.create_subscription(
            JointTrajectory, f'{namespace}/arm_controller/joint_trajectory',
            lambda msg, out=commands[namespace]: out.append(
                (sim['clock'].now_s, np.array(msg.points[0].positions))), 10)
        listener.create_subscription(
            JointTrajectory, f'{namespace}/lipo/plan',
            lambda msg, out=plans[namespace]: out.append(plan_from_joint_trajectory(msg, JOINTS)),
            10)
    at_root = []
    for topic in ('/arm_controller/joint_trajectory', '/lipo/plan', '/policy/chunk_request'):
        message_type = Header if topic.endswith('request') else JointTrajectory
        listener.create_subscription(message_type, topic, at_root.append, 10)
    listener.create_subscription(DiagnosticArray, '/diagnostics',
                                 lambda msg: statuses.extend(msg.status), 50)
    clock = sim['clock'] = SimClock(ros_env, start_s=START_S, followers=followers)
    state_node = ros_env.create_node('state_publishers')
    for namespace, offset in robots.items():
        publisher = state_node.create_publisher(JointState, f'{namespace}/joint_states', 10)
        assert wait_for_matched(ros_env.executor, publisher, 10.0)
        publisher.publish(JointState(name=JOINTS, position=(truth(START_S) + offset).tolist()))
    for namespace in robots:
        smoother = chains[namespace][1]
        assert ros_env.spin_until(lambda: smoother.timeline.started, 5.0), namespace
    run_for(ros_env, clock, 2.0)

    for namespace, offset in robots.items():
        receiver, smoother, interpolator, policy = chains[namespace]
        assert smoother.get_fully_qualified_name() == f'{namespace}/lipo_smoother'
        # The hold plan at start-up is this robot's own joint state.
        _, _, first_plan = plans[namespace][0]
        assert_allclose(first_plan[0], truth(START_S) + offset, atol=1e-9)
        # Its own policy's chunks only: one accepted chunk per chunk its policy sent, none
        # rejected (a chunk of the other robot would be 0.2-0.3 rad off: a jump reject).
        assert smoother.accepted >= 3 and smoother.rejects.total == 0, namespace
        assert receiver.accepted == len(policy.sent), namespace
        # Its own controller: the whole stream near this robot's motion, never the other's.
        times = np.array([t for t, _ in commands[namespace]])
        stream = np.array([q for _, q in commands[namespace]])
        assert len(stream) >= 0.9 * 2.0 * 400, namespace
        # Within chunk bias (0.02) plus the lag of the first chunk; the robots are 0.3 apart.
        assert np.max(np.abs(stream - (truth(times) + offset))) < 0.05, namespace
    assert at_root == []
    names = {(status.name, status.hardware_id) for status in statuses}
    for namespace in robots:
        robot = namespace.strip('/')
        for node, component in (('lipo_chunk_receiver', 'chunks'),
                                ('lipo_smoother', 'smoother'),
                                ('lipo_interpolator', 'interpolator')):
            assert (f'{namespace}/{node}: {component}', robot) in names, names


def test_one_process_chain_renamed_with_node_remap_keeps_three_names():
    # smoother --ros-args -r __node:=left_arm: rcl applies the remap to every node of the
    # process, so all three were /left_arm (services and parameters of one name, twice).
    with reserved_domain() as domain:
        context = Context()
        rclpy.init(args=['smoother', '--ros-args', '-r', '__node:=left_arm', '-r',
                         '__ns:=/robot1'], context=context, domain_id=domain)
        try:
            nodes = make_chain(context=context)
            names = [node.get_fully_qualified_name() for node in nodes]
            assert names == ['/robot1/left_arm_chunk_receiver', '/robot1/left_arm_smoother',
                             '/robot1/left_arm_interpolator']
            for node in nodes:
                node.destroy_node()
        finally:
            rclpy.try_shutdown(context=context)


def test_the_one_process_chain_takes_clock_with_one_subscription(ros_env):
    # Each rclpy node with use_sim_time subscribes to /clock itself: three takes and
    # conversions of every /clock message in one process (1 kHz from Gazebo).
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    chain_names = {node.get_name() for node in (receiver, smoother, interpolator)}
    clock_subscribers = [info.node_name for info in
                         smoother.get_subscriptions_info_by_topic('/clock')]
    assert [name for name in clock_subscribers if name in chain_names] == ['lipo_smoother']
    # Every node's clock still follows it: the timers of all three run on sim time.
    run_for(ros_env, clock, 0.5)
    for node in (receiver, smoother, interpolator):
        assert node.get_clock().now().nanoseconds == clock.now.nanoseconds, node.get_name()
    assert len(recorder.commands) >= 0.9 * 0.5 * 400


def test_the_chains_clock_is_taken_raw_and_keeps_the_time_source_contract(ros_env):
    # rclpy's TimeSource converted every /clock to message objects and an rclpy Time on the
    # executor thread (1 kHz from a simulator); the chain's reads the stamp from the bytes.
    from rclpy.clock import ROSClock
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    subscription, = [s for s in smoother.subscriptions if s.topic_name == '/clock']
    assert subscription.raw
    run_for(ros_env, clock, 0.1)
    # As rclpy's: a clock attached later starts at the last /clock time, then follows.
    later = ROSClock()
    smoother._time_source.attach_clock(later)
    assert later.now().nanoseconds == clock.now.nanoseconds
    clock.advance(0.0125)
    for node_clock in (later, receiver.get_clock(), interpolator.get_clock()):
        assert node_clock.now().nanoseconds == clock.now.nanoseconds


def test_joint_states_are_kept_raw_and_decoded_only_on_demand(ros_env):
    # At 1 kHz (joint_state_broadcaster at the controller rate) converting every message cost
    # most of a core; the smoother needs a state only at start-up (or when asked).
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    subscription, = [s for s in smoother.subscriptions if s.topic_name == '/joint_states']
    assert subscription.raw
    state_node = ros_env.create_node('later_state_pub')
    publisher = state_node.create_publisher(JointState, '/joint_states', 10)
    assert wait_for_matched(ros_env.executor, publisher, 10.0)
    later = (truth(START_S) + np.array([0.05, 0.0, -0.02])).tolist()
    publisher.publish(JointState(name=JOINTS, position=later))
    assert ros_env.spin_until(
        lambda: list(smoother.latest_joint_state().position) == later, 5.0)
    assert list(smoother.latest_joint_state().name) == JOINTS


@pytest.mark.parametrize('kind', ['single', 'events'])
def test_spin_for_runs_many_callbacks_in_one_call(ros_env, kind):
    # spin_node_main spins in slices (spin_for): spin_once returned to Python after every
    # callback, 2000-2400 times a second at a simulator's 1 kHz /clock and joint states.
    from lipo_ros.nodes.common import spin_for
    from ros_helpers import make_test_executor
    executor = make_test_executor(ros_env.context, kind)
    node = rclpy.create_node('spin_for_probe', context=ros_env.context)
    calls = []
    node.create_timer(0.001, lambda: calls.append(time.monotonic()))
    executor.add_node(node)
    try:
        spin_for(executor, 0.2)
        assert len(calls) > 1
        spin_for(executor, 0.0)   # nothing to run for: returns at once
    finally:
        executor.remove_node(node)
        node.destroy_node()
        executor.shutdown()


@pytest.mark.parametrize('events', [False, True])
def test_events_executor_is_chosen_by_parameter_and_runs_the_chain(ros_env, events):
    from lipo_ros.nodes.common import make_executor
    from rclpy.executors import SingleThreadedExecutor
    nodes = make_chain(context=ros_env.context, parameter_overrides=[
        Parameter('joint_names', value=JOINTS), Parameter('events_executor', value=events)])
    executor = make_executor(nodes, context=ros_env.context)
    try:
        assert isinstance(executor, SingleThreadedExecutor) != events
        for node in nodes:
            executor.add_node(node)
        listener = ros_env.create_node('command_listener')
        commands = []
        listener.create_subscription(JointTrajectory, '/arm_controller/joint_trajectory',
                                     commands.append, 10)
        publisher = listener.create_publisher(JointState, '/joint_states', 10)
        deadline = time.monotonic() + 10.0
        while len(commands) < 50 and time.monotonic() < deadline:
            if publisher.get_subscription_count():
                publisher.publish(JointState(name=JOINTS, position=truth(START_S).tolist()))
            executor.spin_once(timeout_sec=0.01)
            ros_env.executor.spin_once(timeout_sec=0.001)
        assert nodes[1].timeline.started and len(commands) >= 50
    finally:
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
