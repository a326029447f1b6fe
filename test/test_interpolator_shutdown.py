"""
The interpolator run alone (split deployment) on SIGINT / SIGTERM: it brings the arm to rest.

Before, only the smoother's process stopped smoothly; an interpolator stopped alone ended its
stream mid-motion, and JTC held the last moving point (a velocity step). Now it switches in a
stop tail from the trajectory in force (C2, within the stop deceleration) and exits with
status 0 once the stream is at rest. Run like test_signals.py: the executable's main loop
(spin_node_main) in a child process, the plans and the command recorder in this one.
"""

import signal
import time

from lipo_ros.conversions import PlanEncoder
from lipo_ros.core.plan import DEFAULT_STOP_ACCELERATION_RAD_S2
from lipo_ros.nodes.common import PLAN_QOS
import numpy as np
from numpy.testing import assert_allclose
import pytest
from ros_helpers import child_process
from ros_helpers import signal_and_wait_for_exit
from ros_helpers import spin_until, wait_for_matched
from trajectory_msgs.msg import JointTrajectory

JOINTS = ['j1', 'j2', 'j3']
DT = 1.0 / 30.0
AMPLITUDE = np.array([0.3, -0.21, 0.24])   # rad; at 1.5 rad/s up to 0.45 rad/s

INTERPOLATOR_CHILD = r"""
from lipo_ros.nodes.common import spin_node_main
from lipo_ros.nodes.interpolator import Interpolator
from rclpy.parameter import Parameter


def make():
    return Interpolator(parameter_overrides=[
        Parameter('joint_names', value=['j1', 'j2', 'j3']),
        Parameter('realtime_priority', value=0)])


spin_node_main(make, args=[])
"""


def _plan_bytes(start_s, seconds):
    """Return /lipo/plan bytes of a sine motion from ``start_s`` for ``seconds``."""
    steps = np.arange(int(seconds / DT))
    samples = AMPLITUDE * np.sin(1.5 * steps[:, None] * DT + 0.3)
    return PlanEncoder().encode(start_s, DT, samples, 0, JOINTS)


@pytest.mark.parametrize('number', [signal.SIGTERM, signal.SIGINT], ids=['SIGTERM', 'SIGINT'])
def test_interpolator_alone_stops_smoothly_on_a_signal(ros_env, number):
    node = ros_env.create_node('split_smoother_stand_in')
    commands = []     # (receipt monotonic s, positions, velocities, accelerations)
    subscription = node.create_subscription(
        JointTrajectory, '/arm_controller/joint_trajectory',
        lambda msg: commands.append((time.monotonic(), np.array(msg.points[0].positions),
                                     np.array(msg.points[0].velocities),
                                     np.array(msg.points[0].accelerations))), 1000)
    plans = node.create_publisher(JointTrajectory, '/lipo/plan', PLAN_QOS)
    with child_process(INTERPOLATOR_CHILD) as process:
        assert wait_for_matched(ros_env.executor, subscription, 20.0)
        assert wait_for_matched(ros_env.executor, plans, 20.0)
        now_s = node.get_clock().now().nanoseconds * 1e-9
        plans.publish(_plan_bytes(now_s - 0.1, 60.0))
        assert spin_until(ros_env.executor, lambda: len(commands) > 400
                          and np.max(np.abs(commands[-1][2])) > 0.1, 30.0), len(commands)
        before = len(commands)
        err, exited_after_s = signal_and_wait_for_exit(ros_env.executor, process, number)
    assert process.returncode == 0, err
    assert 'Traceback' not in err, err
    # Well inside launch's 5 s between SIGINT and SIGTERM (the tail is 0.5 s at 30 Hz).
    assert exited_after_s < 3.0
    stop = commands[before - 1:]
    q = np.array([c[1] for c in stop])
    qd = np.array([c[2] for c in stop])
    qdd = np.array([c[3] for c in stop])
    # At rest at the end (before: the stream ended mid-motion, JTC held a moving point).
    assert_allclose(qd[-1], 0.0, atol=1e-6)
    assert_allclose(qdd[-1], 0.0, atol=1e-6)
    assert len(stop) > 100, len(stop)   # the stop was streamed (0.5 s at 400 Hz)
    # Continuous in q, qd and qdd from tick to tick. Ticks may be late under load, so the
    # bounds allow several periods: a stop, not a step.
    assert np.max(np.abs(np.diff(q, axis=0))) < 0.01
    assert np.max(np.abs(np.diff(qd, axis=0))) < 0.3
    assert np.max(np.abs(np.diff(qdd, axis=0))) < 3.0
    # Within the default stop deceleration (no acceleration limit configured).
    assert np.max(np.abs(qdd)) <= 1.1 * DEFAULT_STOP_ACCELERATION_RAD_S2
    assert 'stopping smoothly' in err, err
