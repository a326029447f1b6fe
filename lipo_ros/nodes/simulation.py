"""
Stand-ins for the world: a policy answering chunk requests, a position-controlled arm.

Used by the demo and by the node tests, so both exercise the real nodes over real topics.
"""

from collections import deque
from typing import Callable, Deque, Optional, Sequence, Tuple

from lipo_ros.conversions import array_to_float64_multiarray, seconds_to_duration, seconds_to_time
from lipo_ros.core.chunk import map_joint_names
from lipo_ros.nodes.common import CHUNK_QOS, COMMAND_QOS, REQUEST_QOS
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

Inference = Callable[[float], np.ndarray]


class PolicyStandIn(Node):
    """
    Answers each policy/chunk_request after a latency with a chunk from ``infer(t_obs)``.

    The chunk is stamped with the request time (the observation it was "inferred" from).
    ``latency`` is the inference latency in seconds, or a callable returning the next one.
    ``joint_names`` is the order the policy publishes in (it may differ from the
    controller's: the receiver maps by name). With ``as_array`` the chunk goes out as
    Float64MultiArray (no stamp).
    """

    def __init__(self, infer: Inference, latency,
                 joint_names: Sequence[str], dt: float, *, as_array: bool = False,
                 check_period_s: float = 0.0025, node_name: str = 'policy_stand_in',
                 request_topic: str = 'policy/chunk_request',
                 chunk_topic: str = 'policy/action_chunk',
                 array_topic: str = 'policy/action_chunk_array', **kwargs):
        super().__init__(node_name, **kwargs)
        self._infer = infer
        self.latency = latency
        self.joint_names = list(joint_names)
        self.dt = dt
        self.as_array = as_array
        self.enabled = True
        self.requests: Deque[float] = deque(maxlen=10000)
        self.sent: Deque[Tuple[float, float]] = deque(maxlen=10000)
        self._due: list = []
        self._trajectory_publisher = self.create_publisher(JointTrajectory, chunk_topic,
                                                           CHUNK_QOS)
        self._array_publisher = self.create_publisher(Float64MultiArray, array_topic,
                                                      CHUNK_QOS)
        self.request_subscription = self.create_subscription(Header, request_topic,
                                                             self._on_request, REQUEST_QOS)
        self.create_timer(check_period_s, self._deliver_due)

    @property
    def chunk_publisher(self):
        """Return the publisher chunks go out on (for matched-subscriber waits)."""
        return self._array_publisher if self.as_array else self._trajectory_publisher

    def _now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_request(self, msg: Header) -> None:
        if not self.enabled:
            return
        t_obs = msg.stamp.sec + msg.stamp.nanosec * 1e-9
        self.requests.append(t_obs)
        actions = np.asarray(self._infer(t_obs), dtype=float)
        latency = self.latency() if callable(self.latency) else self.latency
        self._due.append((t_obs + float(latency), t_obs, actions))

    def _deliver_due(self) -> None:
        now = self._now_s()
        ready = [d for d in self._due if d[0] <= now]
        self._due = [d for d in self._due if d[0] > now]
        for _, t_obs, actions in ready:
            self.publish_chunk(t_obs, actions)

    def publish_chunk(self, t_obs: float, actions: np.ndarray) -> None:
        """Publish one chunk observed at t_obs (also usable directly by tests)."""
        self.sent.append((self._now_s(), t_obs))
        if self.as_array:
            self._array_publisher.publish(array_to_float64_multiarray(actions))
            return
        msg = JointTrajectory()
        msg.header.stamp = seconds_to_time(t_obs)
        msg.joint_names = self.joint_names
        msg.points = [JointTrajectoryPoint(positions=row.tolist(),
                                           time_from_start=seconds_to_duration(k * self.dt))
                      for k, row in enumerate(actions)]
        self._trajectory_publisher.publish(msg)


class SimulatedArm(Node):
    """
    A position-controlled arm: follows streamed commands with a first-order lag.

    Publishes joint_states at ``rate_hz``; reads single-point JointTrajectory commands,
    or, with ``command_topic=None``, takes ``target`` from a controller double in-process
    (lipo_ros/sim/jtc_node.py).
    """

    def __init__(self, joint_names: Sequence[str], initial_positions, *, rate_hz: float = 100.0,
                 time_constant_s: float = 0.02, node_name: str = 'simulated_arm',
                 command_topic: Optional[str] = 'arm_controller/joint_trajectory',
                 joint_states_topic: str = 'joint_states', **kwargs):
        super().__init__(node_name, **kwargs)
        self.joint_names = list(joint_names)
        self.position = np.asarray(initial_positions, dtype=float).copy()
        self.target: Optional[np.ndarray] = None
        self.time_constant_s = time_constant_s
        self.commands: Deque[Tuple[float, np.ndarray]] = deque(maxlen=100000)
        self._last_s: Optional[float] = None
        self._publisher = self.create_publisher(JointState, joint_states_topic, 10)
        self.command_subscription = None
        if command_topic is not None:
            self.command_subscription = self.create_subscription(
                JointTrajectory, command_topic, self._on_command, COMMAND_QOS)
        self.create_timer(1.0 / rate_hz, self._step)

    def _now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    @property
    def velocity(self) -> np.ndarray:
        """Return the joint velocities of the first-order lag (zero before any target)."""
        if self.target is None:
            return np.zeros_like(self.position)
        return (self.target - self.position) / self.time_constant_s

    def _on_command(self, msg: JointTrajectory) -> None:
        if not msg.points:
            return
        columns = map_joint_names(list(msg.joint_names), self.joint_names)
        self.target = np.asarray(msg.points[0].positions, dtype=float)[columns]
        self.commands.append((self._now_s(), self.target))

    def _step(self) -> None:
        now = self._now_s()
        if self.target is not None and self._last_s is not None:
            gain = 1.0 - np.exp(-(now - self._last_s) / self.time_constant_s)
            self.position = self.position + gain * (self.target - self.position)
        self._last_s = now
        msg = JointState()
        msg.header.stamp = seconds_to_time(now)
        msg.name = self.joint_names
        msg.position = self.position.tolist()
        self._publisher.publish(msg)
