"""
The task-space bound through the nodes: a 6-DoF arm with a gripper, URDF on robot_description.

The URDF is published transient-local before the smoother exists (as robot_state_publisher
does at start-up), so the smoother must pick it up late. Time is sim time driven by the test.
"""

import os

from faults_harness import DiagnosticsRecorder, LogCapture
from lipo_ros.core.kinematics import SerialChain
from lipo_ros.core.task_space import TaskSpaceBound
from lipo_ros.nodes.bringup import make_chain
from lipo_ros.nodes.common import ROBOT_DESCRIPTION_QOS
from lipo_ros.nodes.simulation import PolicyStandIn
from lipo_ros.nodes.smoother import Smoother
from node_harness import MetricsRecorder, record_outcomes, run_for
import numpy as np
from numpy.testing import assert_allclose
from rclpy.parameter import Parameter
from ros_helpers import SimClock, wait_for_matched
from sensor_msgs.msg import JointState
from std_msgs.msg import String

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
URDF_PATH = os.path.join(REPO, 'config', 'arm6_gripper.urdf')
JOINTS = ['shoulder_pan', 'shoulder_lift', 'elbow', 'wrist_1', 'wrist_2', 'wrist_3', 'gripper']
EPS_BLEND = [0.02, 0.02, 0.02, 0.03, 0.03, 0.03, 0.0]
EPS_PATH = [0.003, 0.003, 0.003, 0.005, 0.005, 0.005, 0.0]
DT = 1.0 / 30.0
START_S = 50.0
HOME = np.array([0.0, -1.2, 1.0, -1.4, -1.57, 0.0, 0.02])


def urdf_text():
    with open(URDF_PATH, encoding='utf-8') as stream:
        return stream.read()


def motion(t):
    t = np.asarray(t, dtype=float)[..., None]
    swing = np.array([0.4, 0.3, -0.3, 0.4, 0.3, 0.5, 0.0])
    gripper = np.zeros(len(JOINTS))
    gripper[-1] = 0.03
    return HOME + swing * (1.0 - np.cos(1.3 * (t - START_S))) + gripper * np.sin(t - START_S)


class BiasedArm:
    """The arm motion plus a fresh offset per chunk: a discontinuity at every boundary."""

    def __init__(self):
        self.rng = np.random.default_rng(11)

    def __call__(self, t_obs):
        bias = self.rng.uniform(-0.02, 0.02, len(JOINTS))
        bias[-1] = 0.0
        return motion(t_obs + DT * np.arange(50)) + bias


def publish_description(env, text):
    node = env.create_node('robot_state_publisher_stand_in')
    publisher = node.create_publisher(String, '/robot_description', ROBOT_DESCRIPTION_QOS)
    publisher.publish(String(data=text))
    return publisher


def arm_chain(env, extra=()):
    overrides = [Parameter('use_sim_time', value=True), Parameter('joint_names', value=JOINTS),
                 Parameter('passthrough_joints', value=['gripper']),
                 Parameter('eps_blend_rad', value=EPS_BLEND),
                 Parameter('eps_path_rad', value=EPS_PATH),
                 Parameter('kinematics_base_link', value='base_link'),
                 Parameter('kinematics_tip_link', value='tool0')] + list(extra)
    receiver, smoother, interpolator = make_chain(context=env.context,
                                                  parameter_overrides=overrides)
    for node in (receiver, smoother, interpolator):
        env.add_node(node)
    policy = PolicyStandIn(BiasedArm(), 0.1, JOINTS, DT, context=env.context,
                           parameter_overrides=[Parameter('use_sim_time', value=True)])
    env.add_node(policy)
    clock = SimClock(env, start_s=START_S, followers=[receiver, smoother, interpolator, policy])
    assert wait_for_matched(env.executor, policy.chunk_publisher, 10.0)
    assert wait_for_matched(env.executor, policy.request_subscription, 10.0)
    return smoother, clock


def start_arm(env, smoother):
    node = env.create_node('joint_state_publisher')
    publisher = node.create_publisher(JointState, '/joint_states', 10)
    assert wait_for_matched(env.executor, publisher, 10.0)
    publisher.publish(JointState(name=JOINTS, position=motion(START_S).tolist()))
    assert env.spin_until(lambda: smoother.timeline.started, 5.0)


def independent_bound():
    return TaskSpaceBound(SerialChain(urdf_text(), 'base_link', 'tool0'), JOINTS)


def test_six_dof_bound_from_a_latched_robot_description(ros_env):
    publish_description(ros_env, urdf_text())
    smoother, clock = arm_chain(ros_env)
    metrics = MetricsRecorder(ros_env)
    assert wait_for_matched(ros_env.executor, metrics.subscription, 10.0)
    assert ros_env.spin_until(lambda: smoother.timeline.task_space is not None, 10.0)
    assert smoother.kinematics_status.startswith('base_link -> tool0 (6 joints')
    outcomes = record_outcomes(smoother)
    start_arm(ros_env, smoother)
    run_for(ros_env, clock, 2.5)

    assert len(outcomes) >= 3 and smoother.rejects.total == 0
    ros_env.spin_until(lambda: len(metrics.rows) >= len(outcomes), 5.0)
    reference = independent_bound()
    for row, outcome in zip(metrics.rows, outcomes):
        expected = reference.report(outcome.q_ref, outcome.eps_bound, outcome.eps)
        # Same formula on the same arrays: equal to float rounding.
        assert_allclose(row['task_bound_mm'], expected.bound_mm, rtol=1e-12)
        assert_allclose(row['task_deviation_mm'], expected.deviation_mm, rtol=1e-12)
        assert 0.0 < row['task_deviation_mm'] <= row['task_bound_mm']
        # The exact deviation of the plan the arm follows, step by step, within the bound.
        steps = outcome.plan.steps[:outcome.plan.motion_steps]
        tip = reference.chain.forward(steps[:, :6])
        ref_tip = reference.chain.forward(outcome.q_ref[:, :6])
        assert np.max(np.linalg.norm(tip - ref_tip, axis=1)) * 1e3 <= row['task_bound_mm']
    # With eps up to 0.02-0.03 rad on a 0.9 m arm the bound is centimetres, as README says.
    assert 5.0 < max(r['task_bound_mm'] for r in metrics.rows) < 60.0
    values = smoother.diagnostics_values()
    assert values['task_bound_mm_max'] == max(r['task_bound_mm'] for r in metrics.rows)
    assert values['task_deviation_mm_max'] == max(r['task_deviation_mm'] for r in metrics.rows)
    assert values['task_space_chain'] == smoother.kinematics_status


def test_task_space_tolerance_shrinks_eps_per_step(ros_env):
    publish_description(ros_env, urdf_text())
    smoother, clock = arm_chain(ros_env, extra=[Parameter('task_space_tolerance_mm',
                                                          value=2.0)])
    assert ros_env.spin_until(lambda: smoother.timeline.task_space is not None, 10.0)
    outcomes = record_outcomes(smoother)
    start_arm(ros_env, smoother)
    run_for(ros_env, clock, 2.0)

    assert len(outcomes) >= 3 and smoother.qp_fallbacks == 0
    reference = independent_bound()
    full = np.zeros_like(outcomes[-1].eps_bound)
    for outcome in outcomes:
        bound = reference.bound_m(outcome.q_ref, outcome.eps_bound)
        assert np.max(bound) <= 2.0e-3 * (1 + 1e-12)
        assert np.max(reference.deviation_m(outcome.q_ref, outcome.eps)) <= 2.0e-3
        steps = outcome.plan.steps[:outcome.plan.motion_steps]
        assert np.all(np.abs(steps - outcome.q_ref) <= outcome.eps_bound + 1e-12)
        full = np.zeros_like(outcome.eps_bound)
        full[outcome.delay_steps + 1:outcome.blend_end_steps + 1] = EPS_BLEND
        full[outcome.blend_end_steps + 1:] = EPS_PATH
        # Shrunk where the configured bounds would allow more than 2 mm at the tip.
        assert np.all(outcome.eps_bound <= full + 1e-15)
        assert np.any(outcome.eps_bound[:, :6] < 0.5 * full[:, :6])
    assert smoother.task_reports[-1].bound_mm <= 2.0 + 1e-9


def test_bad_robot_description_is_logged_and_smoothing_goes_on(ros_env):
    publisher = publish_description(ros_env, urdf_text().replace('tool0', 'flange'))
    smoother, clock = arm_chain(ros_env)
    logs = LogCapture(smoother)
    diagnostics = DiagnosticsRecorder(ros_env, clock)
    assert ros_env.spin_until(lambda: smoother.kinematics_status.startswith('error'), 10.0)
    assert "tip link 'tool0' is not a link" in smoother.kinematics_status
    start_arm(ros_env, smoother)
    run_for(ros_env, clock, 1.5)
    assert smoother.accepted >= 2 and smoother.timeline.task_space is None
    warned = [s for s in diagnostics.of(': smoother') if 'task-space bound off' in s[3]]
    assert warned and warned[-1][4]['task_space_chain'].startswith('error')
    # A corrected description (robot_state_publisher restarted) switches the bound on.
    publisher.publish(String(data=urdf_text()))
    assert ros_env.spin_until(lambda: smoother.timeline.task_space is not None, 10.0)
    assert logs.having('info', 'task-space bound on: base_link -> tool0')
    loaded = smoother.timeline.task_space
    # A bad one after a good one keeps the good chain, and says so.
    publisher.publish(String(data=urdf_text().replace('<joint name="elbow" type="revolute">',
                                                      '<joint name="elbow" type="floating">')))
    assert ros_env.spin_until(lambda: smoother.kinematics_status.startswith('error'), 10.0)
    assert smoother.timeline.task_space is loaded
    assert "type 'floating'" in smoother.kinematics_status
    assert 'kept the previous chain base_link -> tool0' in smoother.kinematics_status
    assert logs.having('error', 'rejected, keeping the previous chain')
    run_for(ros_env, clock, 1.1)
    assert [s for s in diagnostics.of(': smoother') if s[3].startswith('new URDF rejected')]


def test_urdf_path_parameter_and_its_errors(ros_env, tmp_path):
    def smoother_with(name, urdf_path):
        overrides = [Parameter('joint_names', value=JOINTS),
                     Parameter('kinematics_base_link', value='base_link'),
                     Parameter('kinematics_tip_link', value='tool0'),
                     Parameter('urdf_path', value=urdf_path)]
        return ros_env.add_node(Smoother(context=ros_env.context, node_name=name,
                                         parameter_overrides=overrides))

    good = smoother_with('smoother_file', URDF_PATH)
    assert good.timeline.task_space is not None
    assert good.timeline.task_space.chain.joint_names == tuple(JOINTS[:6])
    missing = smoother_with('smoother_missing', str(tmp_path / 'none.urdf'))
    assert missing.timeline.task_space is None
    assert missing.kinematics_status.startswith('error: cannot read urdf_path')
    assert missing.diagnostics_values()['task_space_chain'] == missing.kinematics_status
