"""
Shared harness for node tests: the chain in sim time, a fake policy, a command recorder.

Time is driven by the test: /clock advances in 2.5 ms steps and every due callback runs
before the next step (spin_pending), so runs are deterministic and independent of load.
"""

from lipo_ros.conversions import plan_from_joint_trajectory
from lipo_ros.nodes.bringup import make_chain
from lipo_ros.nodes.simulation import PolicyStandIn
import numpy as np
from rclpy.parameter import Parameter
from ros_helpers import SimClock, spin_pending, wait_for_matched
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

JOINTS = ['j1', 'j2', 'j3']
DT = 1.0 / 30.0
TICK = 1.0 / 400.0
START_S = 100.0


def kw(**values):
    return values


def truth(t):
    # Starts at rest (like a policy's first move), then swings on every joint.
    t = np.asarray(t, dtype=float)[..., None]
    scale = np.array([0.3, -0.2, 0.25])
    return 0.1 * np.arange(len(JOINTS)) + scale * (1.0 - np.cos(1.5 * (t - START_S)))


class Biased:
    """The true motion plus a fresh offset per chunk: discontinuities at every boundary."""

    def __init__(self, seed=0, bias=0.02, order=None):
        self.rng = np.random.default_rng(seed)
        self.bias = bias
        self.order = order or list(range(len(JOINTS)))

    def __call__(self, t_obs):
        actions = truth(t_obs + DT * np.arange(50)) + self.rng.uniform(-1, 1, 3) * self.bias
        return actions[:, self.order]


class Recorder:
    """Collects commands and plans with the sim time at which they arrived."""

    def __init__(self, env, clock):
        self.clock = clock
        self.node = env.create_node('recorder')
        self.commands, self.plans = [], []
        self.command_sub = self.node.create_subscription(
            JointTrajectory, '/arm_controller/joint_trajectory', self._on_command, 10)
        self.plan_sub = self.node.create_subscription(JointTrajectory, '/lipo/plan',
                                                      self._on_plan, 10)

    def _on_command(self, msg):
        point = msg.points[0]
        self.commands.append((self.clock.now_s, list(msg.joint_names), np.array(point.positions),
                              np.array(point.velocities), np.array(point.accelerations)))

    def _on_plan(self, msg):
        self.plans.append((self.clock.now_s, plan_from_joint_trajectory(msg, JOINTS)))


def chain(env, extra=(), policy_kwargs=None, publish_state=True):
    """Start receiver, smoother, interpolator and a fake policy on one sim clock."""
    overrides = [Parameter('use_sim_time', value=True),
                 Parameter('joint_names', value=JOINTS),
                 Parameter('joint_state_timeout_s', value=1.0)] + list(extra)
    receiver, smoother, interpolator = make_chain(context=env.context,
                                                  parameter_overrides=overrides)
    for node in (receiver, smoother, interpolator):
        env.add_node(node)
    policy_kwargs = dict(policy_kwargs or {})
    infer = policy_kwargs.pop('infer', Biased())
    policy = PolicyStandIn(infer, policy_kwargs.pop('latency_s', 0.1),
                           policy_kwargs.pop('joint_names', JOINTS), DT,
                           as_array=policy_kwargs.pop('as_array', False),
                           context=env.context,
                           parameter_overrides=[Parameter('use_sim_time', value=True)])
    env.add_node(policy)
    clock = SimClock(env, start_s=START_S,
                     followers=[receiver, smoother, interpolator, policy])
    recorder = Recorder(env, clock)
    assert wait_for_matched(env.executor, recorder.command_sub, 10.0)
    assert wait_for_matched(env.executor, policy.chunk_publisher, 10.0)
    assert wait_for_matched(env.executor, policy.request_subscription, 10.0)
    if publish_state:
        state_node = env.create_node('state_pub')
        publisher = state_node.create_publisher(JointState, '/joint_states', 10)
        assert wait_for_matched(env.executor, publisher, 10.0)
        publisher.publish(JointState(name=JOINTS, position=truth(START_S).tolist()))
        assert env.spin_until(lambda: smoother.timeline.started, 5.0)
    return receiver, smoother, interpolator, policy, clock, recorder


# Wall time given to messages still in flight to the test's own subscriptions after a tick's
# callbacks ran (DDS may deliver a command a moment after publish() returned; without this the
# recorder stamps it with the next tick's sim time, once in ~10 runs of the 400 Hz test).
DELIVERY_WAIT_S = 0.0003


def run_for(env, clock, seconds):
    for _ in range(int(round(seconds / TICK))):
        clock.advance(TICK)
        spin_pending(env.executor)
        env.executor.spin_once(timeout_sec=DELIVERY_WAIT_S)
        spin_pending(env.executor)


def record_outcomes(smoother):
    outcomes = []
    original = smoother.timeline.on_chunk

    def wrapped(t, chunk, *args):
        outcome = original(t, chunk, *args)
        outcomes.append(outcome)
        return outcome

    smoother.timeline.on_chunk = wrapped
    return outcomes


class MetricsRecorder:
    """Collects /lipo/metrics messages as dicts keyed by the layout's labels."""

    def __init__(self, env):
        self.rows = []
        self.node = env.create_node('metrics_recorder')
        self.subscription = self.node.create_subscription(Float64MultiArray, '/lipo/metrics',
                                                          self._on_metrics, 50)

    def _on_metrics(self, msg):
        names = msg.layout.dim[0].label.split(',')
        self.rows.append(dict(zip(names, msg.data)))
