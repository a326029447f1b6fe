"""
Tools for the fault-injection tests: output probes, log and diagnostics capture, crafted chunks.

Built on node_harness.py (the chain in sim time, a fake policy, a command recorder). Every
fault test asserts two things: the evidence (a counter, a log line, a /diagnostics value) and
the safety of the output (the interpolator's commands stay continuous and within bounds).
"""

from diagnostic_msgs.msg import DiagnosticArray
from lipo_ros.conversions import seconds_to_duration, seconds_to_time
from lipo_ros.core.qp import JerkSmoother
from lipo_ros.nodes.common import CHUNK_QOS
from node_harness import chain, DT, JOINTS, TICK, truth
import numpy as np
from ros_helpers import spin_pending, wait_for_matched
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

# Per-tick change limits of the 400 Hz output in a normal stream (test_nodes.py uses the same):
# a jump in q, q-dot or q-ddot shows up as one tick exceeding these.
Q_STEP_RAD = 0.01
QD_STEP_RAD_S = 0.05
QDD_STEP_RAD_S2 = 3.0


def unhurried_chain(env, **kwargs):
    """
    Start node_harness.chain with the smoother's QP free of its wall-clock budget.

    Whether a solve meets the budget depends on the machine's load, and a miss changes the
    plan (q_ref instead of the QP's answer); tests about other faults must not depend on it.
    The budget itself is tested on its own.
    """
    nodes = chain(env, **kwargs)
    nodes[1].timeline._smoother = JerkSmoother(time_limit_s=None)
    return nodes


class OutputProbe:
    """Records what the interpolator sampled, with the exact clock time of each tick."""

    def __init__(self, interpolator):
        self.samples = []
        original = interpolator.follower.sample

        def sample(t):
            result = original(t)
            self.samples.append((t,) + tuple(np.array(x) for x in result))
            return result

        interpolator.follower.sample = sample

    def arrays(self, start_s=-np.inf, end_s=np.inf):
        """Return (t, q, qd, qdd) of the samples in [start_s, end_s] as arrays."""
        rows = [s for s in self.samples if start_s <= s[0] <= end_s]
        if not rows:
            return np.zeros(0), np.zeros((0, len(JOINTS))), np.zeros((0, len(JOINTS))), \
                np.zeros((0, len(JOINTS)))
        return tuple(np.array([r[i] for r in rows]) for i in range(4))


def command_arrays(recorder, first=0):
    """Return (q, qd, qdd) of the commands the recorder received (from index first), in order."""
    commands = recorder.commands[first:]
    q = np.array([c[2] for c in commands])
    qd = np.array([c[3] for c in commands])
    qdd = np.array([c[4] for c in commands])
    return q, qd, qdd


def output_steps(recorder, first=0):
    """Return the largest per-message change of q, qd and qdd in the recorded commands."""
    q, qd, qdd = command_arrays(recorder, first)
    return tuple(float(np.max(np.abs(np.diff(x, axis=0)))) for x in (q, qd, qdd))


def assert_continuous(recorder, probe=None, q_step=Q_STEP_RAD, qd_step=QD_STEP_RAD_S,
                      qdd_step=QDD_STEP_RAD_S2, max_residual_rad=1e-5, first=0):
    """
    Assert that the recorded commands (from index ``first``) never jump.

    With a probe (exact sample times) the positions must also integrate the published
    velocities: a jump that happened to stay under ``q_step`` would still break this.
    """
    commands = recorder.commands[first:]
    assert len(commands) > 10, 'no output to check'
    names = {tuple(c[1]) for c in commands}
    assert names == {tuple(JOINTS)}
    q, qd, qdd = command_arrays(recorder, first)
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))
    steps = output_steps(recorder, first)
    assert steps[0] < q_step, f'position jump {steps[0]:.4g} rad in one tick'
    assert steps[1] < qd_step, f'velocity jump {steps[1]:.4g} rad/s in one tick'
    assert steps[2] < qdd_step, f'acceleration jump {steps[2]:.4g} rad/s^2 in one tick'
    if probe is not None:
        t, pq, pqd, _ = (x[first:] for x in probe.arrays())
        # The recorder's messages are the probe's samples, in order (test_nodes.py proves it).
        assert len(t) >= len(q)
        np.testing.assert_array_equal(pq[:len(q)], q)
        residual = np.diff(pq, axis=0) - 0.5 * (pqd[1:] + pqd[:-1]) * np.diff(t)[:, None]
        assert np.max(np.abs(residual)) < max_residual_rad


def assert_within_eps(outcomes, atol=1e-12):
    """Assert every accepted plan stays within its eps bounds of q_ref (0 on the frozen part)."""
    for outcome in outcomes:
        steps = outcome.plan.steps[:outcome.plan.motion_steps]
        assert np.all(np.abs(steps - outcome.q_ref) <= outcome.eps_bound + atol)
        assert np.all(outcome.eps[:outcome.delay_steps + 1] == 0.0)


class LogCapture:
    """
    Records what a node logs, every call of every level, before any throttling.

    The lines are captured instead of logged: rclpy keys its throttle state by call site, and a
    forwarding wrapper would make every line of the node one call site.
    """

    def __init__(self, node):
        self.lines = []
        logger = node.get_logger()  # rclpy returns the node's one logger object
        for level in ('debug', 'info', 'warning', 'error', 'fatal'):
            setattr(logger, level, self._capture(level))

    def _capture(self, level):
        def log(message, **kwargs):
            self.lines.append((level, str(message)))
            return True

        return log

    def having(self, level, text):
        """Return the lines of ``level`` that contain ``text``."""
        return [m for lv, m in self.lines if lv == level and text in m]


class DiagnosticsRecorder:
    """Collects /diagnostics statuses as (stamp in sim time, name, level, message, values)."""

    def __init__(self, env, clock):
        self.clock = clock
        self.statuses = []
        self.node = env.create_node('diagnostics_recorder')
        self.subscription = self.node.create_subscription(DiagnosticArray, '/diagnostics',
                                                          self._on_array, 50)
        assert wait_for_matched(env.executor, self.subscription, 10.0, count=3)

    def _on_array(self, msg):
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            self.statuses.append((stamp, status.name, status.level, status.message, values))

    def of(self, suffix):
        """Return the statuses whose name ends with ``suffix`` (e.g. ': smoother')."""
        return [s for s in self.statuses if s[1].endswith(suffix)]


class RequestRecorder:
    """Records the stamps of the smoother's chunk requests."""

    def __init__(self, env):
        self.stamps = []
        self.node = env.create_node('request_recorder')
        self.subscription = self.node.create_subscription(
            Header, '/policy/chunk_request',
            lambda msg: self.stamps.append(msg.stamp.sec + msg.stamp.nanosec * 1e-9), 50)


class ChunkInjector:
    """A separate 'bad policy' publishing crafted chunks next to the real stream."""

    def __init__(self, env):
        self.env = env
        self.node = env.create_node('bad_policy')
        # Same QoS as a real policy (reliable, keep last 2): nothing is lost on the wire.
        self.trajectory = self.node.create_publisher(JointTrajectory, '/policy/action_chunk',
                                                     CHUNK_QOS)
        self.array = self.node.create_publisher(Float64MultiArray, '/policy/action_chunk_array',
                                                CHUNK_QOS)
        assert wait_for_matched(env.executor, self.trajectory, 10.0)
        assert wait_for_matched(env.executor, self.array, 10.0)

    def publish(self, msg):
        """Publish a JointTrajectory or Float64MultiArray on its topic."""
        if isinstance(msg, JointTrajectory):
            self.trajectory.publish(msg)
        else:
            self.array.publish(msg)


def trajectory(t_obs, positions, names=None, offsets=None):
    """Build a chunk message: stamp t_obs, one point per row, time_from_start k * dt."""
    positions = np.asarray(positions, dtype=float)
    msg = JointTrajectory()
    msg.header.stamp = seconds_to_time(t_obs)
    msg.joint_names = list(JOINTS if names is None else names)
    if offsets is None:
        offsets = DT * np.arange(len(positions))
    msg.points = [JointTrajectoryPoint(positions=[float(v) for v in row],
                                       time_from_start=seconds_to_duration(float(offset)))
                  for row, offset in zip(positions, offsets)]
    return msg


def good_actions(t_obs, steps=50):
    """Return the stream's undisturbed targets for a chunk observed at t_obs."""
    return truth(t_obs + DT * np.arange(steps))


def float64_array(data, dims=(), data_offset=0):
    """Build a Float64MultiArray with the given layout dims (sizes) and data."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=f'dim{i}', size=int(size), stride=0)
                      for i, size in enumerate(dims)]
    msg.layout.data_offset = int(data_offset)
    msg.data = [float(v) for v in np.asarray(data, dtype=float).ravel()]
    return msg


def run_until(env, clock, predicate, max_s, step_s=TICK):
    """Advance sim time in steps until ``predicate()``; return whether it became true."""
    for _ in range(int(round(max_s / step_s))):
        if predicate():
            return True
        clock.advance(step_s)
        spin_pending(env.executor)
    return bool(predicate())


class ClosedLoop:
    """
    A policy that plans from where the arm is: chunk = commanded position + the truth's motion.

    Like a real policy it sees the arm (here the interpolator's last command), so after a stop
    or a hold its chunk starts at the held position instead of where an open-loop script would
    have been by then.
    """

    def __init__(self, interpolator, seed=0, bias=0.005):
        self.interpolator = interpolator
        self.rng = np.random.default_rng(seed)
        self.bias = bias

    def __call__(self, t_obs):
        command = self.interpolator.last_command
        here = truth(t_obs) if command is None else command[1]
        motion = truth(t_obs + DT * np.arange(50)) - truth(t_obs)
        return here + motion + self.rng.uniform(-1, 1, len(JOINTS)) * self.bias
