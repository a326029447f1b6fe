"""The ROS test fixtures do what node tests rely on: isolation, matching, sim time."""

import os

import rclpy.context
from rclpy.node import Node
import rclpy.task
import rclpy.utilities
from ros_helpers import ros_test_env
from ros_helpers import SimClock
from ros_helpers import spin_future
from ros_helpers import spin_pending
from ros_helpers import spin_until
from ros_helpers import wait_for_matched
from std_msgs.msg import String

TIMEOUT_S = 10.0


def test_context_is_fresh_and_on_reserved_domain(ros_env, ros_context):
    assert ros_context.ok()
    assert ros_context is not rclpy.utilities.get_default_context()
    assert ros_context.get_domain_id() == ros_env.domain_id
    assert 1 <= ros_env.domain_id <= 100


def test_pub_sub_between_two_nodes_in_one_executor(ros_env, executor):
    talker = ros_env.create_node('talker')
    listener = ros_env.create_node('listener')
    received = []
    publisher = talker.create_publisher(String, 'chatter', 10)
    subscription = listener.create_subscription(
        String, 'chatter', lambda msg: received.append(msg.data), 10)

    assert wait_for_matched(executor, publisher, TIMEOUT_S)
    assert wait_for_matched(executor, subscription, TIMEOUT_S)
    for index in range(3):
        publisher.publish(String(data=f'hello {index}'))
    assert spin_until(executor, lambda: len(received) == 3, TIMEOUT_S)
    assert received == ['hello 0', 'hello 1', 'hello 2']


def test_spin_until_reports_a_condition_that_never_holds(ros_env, executor):
    ros_env.create_node('idle')
    assert spin_until(executor, lambda: False, 0.1) is False


def test_spin_future_returns_the_result(ros_env, executor):
    node = ros_env.create_node('future_owner')
    future = rclpy.task.Future(executor=executor)
    node.create_timer(0.01, lambda: future.done() or future.set_result(42))
    assert spin_future(executor, future, TIMEOUT_S) == 42


def test_node_from_another_context_is_refused(ros_env):
    other = rclpy.context.Context()
    rclpy.init(context=other, domain_id=ros_env.domain_id)
    stranger = Node('stranger', context=other)
    try:
        try:
            ros_env.add_node(stranger)
        except ValueError as error:
            assert 'another Context' in str(error)
        else:
            raise AssertionError('a node of another Context was accepted')
    finally:
        stranger.destroy_node()
        rclpy.try_shutdown(context=other)


def test_sim_time_node_follows_the_published_clock(ros_env, executor):
    node = ros_env.create_sim_time_node('sim_timed')
    clock = SimClock(ros_env, start_s=100.0, followers=[node])
    assert node.get_clock().ros_time_is_active
    assert node.get_clock().now().nanoseconds == 100 * 10**9

    clock.advance(0.25)
    assert node.get_clock().now().nanoseconds == 100_250_000_000
    assert node.get_clock().now() == clock.now
    assert clock.now_s == 100.25


def test_sim_time_drives_a_timer_deterministically(ros_env, executor):
    node = ros_env.create_sim_time_node('ticking')
    clock = SimClock(ros_env, start_s=10.0, followers=[node])
    tick_times_ns = []
    period_s = 0.0025
    node.create_timer(
        period_s, lambda: tick_times_ns.append(node.get_clock().now().nanoseconds))
    spin_pending(executor)
    assert tick_times_ns == []

    for _ in range(8):
        clock.advance(period_s)
        spin_pending(executor)
    # One tick per period, each stamped with the simulated time that made it due.
    start_ns = 10 * 10**9
    step_ns = 2_500_000
    assert tick_times_ns == [start_ns + k * step_ns for k in range(1, 9)]


def test_an_oserror_in_the_test_body_propagates_unchanged():
    # domain_coordinator would swallow it and fail with "generator didn't stop after throw()".
    try:
        with ros_test_env():
            raise FileNotFoundError('from the test body')
    except FileNotFoundError as error:
        assert str(error) == 'from the test body'
    else:
        raise AssertionError('the error vanished')


def test_domain_id_is_exported_for_subprocesses(ros_env):
    assert os.environ['ROS_DOMAIN_ID'] == str(ros_env.domain_id)
