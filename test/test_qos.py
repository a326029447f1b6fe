"""QoS of the subscriptions users feed: a warning that names the fix, and start-up overrides."""

from lipo_ros.conversions import seconds_to_duration
from lipo_ros.nodes.chunk_receiver import ChunkReceiver
from lipo_ros.nodes.smoother import Smoother
import numpy as np
import pytest
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data, QoSProfile, ReliabilityPolicy
from ros_helpers import wait_for_matched
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

JOINTS = ['j1', 'j2']
RELIABILITY_OVERRIDE = 'qos_overrides./policy/action_chunk.subscription.reliability'


def _chunk(node, rng):
    msg = JointTrajectory()
    msg.header.stamp = node.get_clock().now().to_msg()
    msg.joint_names = JOINTS
    msg.points = [JointTrajectoryPoint(positions=(0.1 * k + rng.uniform(-0.005, 0.005, 2))
                                       .tolist(), time_from_start=seconds_to_duration(k / 30.0))
                  for k in range(50)]
    return msg


def _rosout_warnings(ros_env):
    warnings = []
    listener = ros_env.create_node('rosout_listener')
    listener.create_subscription(
        Log, '/rosout', lambda msg: warnings.append(msg.msg) if msg.level == Log.WARN else None,
        QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    return warnings


def test_a_best_effort_chunk_publisher_gets_a_warning_naming_the_fix(ros_env):
    # A policy publishing with sensor-data QoS (best effort) never matches the reliable chunk
    # subscription: DDS delivers nothing. The receiver must say so, and how to fix it.
    warnings = _rosout_warnings(ros_env)
    receiver = ros_env.add_node(ChunkReceiver(
        context=ros_env.context, parameter_overrides=[Parameter('joint_names', value=JOINTS)]))
    policy = ros_env.create_node('best_effort_policy')
    policy.create_publisher(JointTrajectory, 'policy/action_chunk', qos_profile_sensor_data)
    topic = '/policy/action_chunk'
    assert ros_env.spin_until(lambda: receiver.foreign_inputs.incompatible[topic] >= 1, 10.0)
    assert ros_env.spin_until(lambda: any(topic in w for w in warnings), 5.0), warnings
    warning = next(w for w in warnings if topic in w and 'incompatible' in w)
    assert 'reliability' in warning and 'reliable' in warning
    assert RELIABILITY_OVERRIDE + ':=' in warning


@pytest.mark.parametrize('override', [True, False])
def test_the_reliability_override_lets_best_effort_chunks_in(ros_env, override):
    overrides = [Parameter('joint_names', value=JOINTS)]
    if override:
        overrides.append(Parameter(RELIABILITY_OVERRIDE, value='best_effort'))
    receiver = ros_env.add_node(ChunkReceiver(context=ros_env.context,
                                              parameter_overrides=overrides))
    policy = ros_env.create_node('best_effort_policy')
    publisher = policy.create_publisher(JointTrajectory, 'policy/action_chunk',
                                        qos_profile_sensor_data)
    topic = '/policy/action_chunk'
    if not override:
        assert ros_env.spin_until(lambda: receiver.foreign_inputs.incompatible[topic], 10.0)
        assert publisher.get_subscription_count() == 0
        return
    assert wait_for_matched(ros_env.executor, publisher, 10.0)
    assert receiver.get_parameter(RELIABILITY_OVERRIDE).value == 'best_effort'
    rng = np.random.default_rng(7)
    for _ in range(3):
        publisher.publish(_chunk(receiver, rng))
        ros_env.spin_until(lambda: False, 0.05)
    assert ros_env.spin_until(lambda: receiver.accepted >= 1, 5.0), receiver.rejects.counts
    assert receiver.rejects.total == 0 and receiver.foreign_inputs.incompatible[topic] == 0


def test_a_volatile_robot_description_publisher_is_reported(ros_env):
    # robot_state_publisher latches the URDF (transient local); a volatile publisher does not
    # match the smoother's transient-local subscription, so the task-space bound never loads.
    smoother = ros_env.add_node(Smoother(context=ros_env.context, parameter_overrides=[
        Parameter('joint_names', value=JOINTS), Parameter('kinematics_base_link', value='base'),
        Parameter('kinematics_tip_link', value='tool0')]))
    publisher_node = ros_env.create_node('volatile_description')
    publisher_node.create_publisher(String, 'robot_description', 1)
    topic = '/robot_description'
    assert ros_env.spin_until(lambda: smoother.foreign_inputs.incompatible[topic] >= 1, 10.0)
    assert smoother.kinematics_status == 'waiting for the URDF on /robot_description'
