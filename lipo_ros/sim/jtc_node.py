"""
Controller doubles on the real topics, driving the simulated arm in-process.

- ``JtcDoubleNode``: lipo_ros/sim/jtc.py's Jazzy joint_trajectory_controller double behind
  ``/<controller>/joint_trajectory``, updated by a timer at the controller rate (500 Hz by
  default), reading and commanding its joints of a ``SimulatedArm`` (lipo_ros/nodes/
  simulation.py, made with ``command_topic=None``).
- ``ForwardCommandDoubleNode``: forward_command_controller (forward_position_controller)
  behind ``/<controller>/commands``: the latest Float64MultiArray is written at every update,
  no interpolation, no timeout; a size mismatch is an error of that update
  (ros2_controllers jazzy ed360c97d6e9, forward_command_controller/src/
  forward_controllers_base.cpp:151-190).

Both record what they commanded at their own rate (``commands``) and count what they
accepted and rejected, for the stall tests and the demo.
"""

from collections import deque
from typing import Deque, Optional, Sequence, Tuple

from lipo_ros.conversions import jtc_trajectory_from_msg
from lipo_ros.core.chunk import map_joint_names
from lipo_ros.nodes.common import COMMAND_QOS
from lipo_ros.nodes.simulation import SimulatedArm
from lipo_ros.sim.jtc import JointTrajectoryControllerDouble, JtcSettings
import numpy as np
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

# (controller time, positions, velocities, accelerations) of each update that wrote.
CommandRecord = Tuple[float, np.ndarray, np.ndarray, np.ndarray]


def _claim_columns(arm: SimulatedArm, joints: Sequence[str]) -> np.ndarray:
    columns = np.asarray(map_joint_names(arm.joint_names, list(joints)), dtype=int)
    if arm.target is None:
        arm.target = arm.position.copy()
    return columns


class JtcDoubleNode(Node):
    """A Jazzy JTC double for ``settings.joints`` of ``arm`` on ``/<controller>/...``."""

    def __init__(self, settings: JtcSettings, arm: SimulatedArm, *,
                 controller_name: str = 'arm_controller', history: int = 200000, **kwargs):
        """Create the node (kwargs go to rclpy's Node); the arm must not subscribe itself."""
        super().__init__(kwargs.pop('node_name', f'{controller_name}_double'), **kwargs)
        self.arm = arm
        self.columns = _claim_columns(arm, settings.joints)
        self.controller = JointTrajectoryControllerDouble(settings, arm.position[self.columns])
        self.commands: Deque[CommandRecord] = deque(maxlen=history)
        self.topic = f'/{controller_name}/joint_trajectory'
        self.subscription = self.create_subscription(JointTrajectory, self.topic,
                                                     self._on_trajectory, COMMAND_QOS)
        self.create_timer(settings.update_period_s, self._update)

    @property
    def counters(self):
        """Return the controller's accepted/rejected/timeout counters."""
        return self.controller.counters

    def _now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        if not self.controller.receive(jtc_trajectory_from_msg(msg), self._now_s()):
            self.get_logger().error(f'{self.topic}: {self.counters.last_rejection}',
                                    throttle_duration_sec=1.0)

    def _update(self) -> None:
        t = self._now_s()
        command = self.controller.update(t, self.arm.position[self.columns],
                                         self.arm.velocity[self.columns])
        if command is None:
            return
        self.arm.target[self.columns] = command.positions
        self.commands.append((t, command.positions, command.velocities,
                              command.accelerations))


class ForwardCommandDoubleNode(Node):
    """A forward_position_controller double for ``joints`` of ``arm``."""

    def __init__(self, joints: Sequence[str], arm: SimulatedArm, *,
                 controller_name: str = 'gripper_controller', update_rate_hz: float = 500.0,
                 history: int = 200000, **kwargs):
        """Create the node (kwargs go to rclpy's Node)."""
        super().__init__(kwargs.pop('node_name', f'{controller_name}_double'), **kwargs)
        self.arm = arm
        self.joints = list(joints)
        self.columns = _claim_columns(arm, joints)
        self.latest: Optional[np.ndarray] = None
        self.messages = 0
        self.failed_updates = 0
        self.commands: Deque[Tuple[float, np.ndarray]] = deque(maxlen=history)
        self.topic = f'/{controller_name}/commands'
        self.subscription = self.create_subscription(Float64MultiArray, self.topic,
                                                     self._on_command, COMMAND_QOS)
        self.create_timer(1.0 / update_rate_hz, self._update)

    def _on_command(self, msg: Float64MultiArray) -> None:
        self.latest = np.asarray(msg.data, dtype=float)
        self.messages += 1

    def _update(self) -> None:
        if self.latest is None:
            return
        if self.latest.shape != (len(self.joints),):
            # forward_controllers_base.cpp:169-176: the update fails, nothing is written.
            self.failed_updates += 1
            self.get_logger().error(
                f'{self.topic}: command size ({self.latest.size}) does not match number of '
                f'interfaces ({len(self.joints)})', throttle_duration_sec=1.0)
            return
        self.arm.target[self.columns] = self.latest
        self.commands.append((self.get_clock().now().nanoseconds * 1e-9, self.latest.copy()))
