"""
Chunk receiver: policy chunks in (JointTrajectory or Float64MultiArray), validated chunks out.

Validation (joint mapping by name, shape, NaN/inf, timing, limits) happens here so that a bad
policy message is rejected with its reason before it reaches the smoother, which may run on
another host.
"""

from typing import Union

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lipo_ros.conversions import (chunk_from_float64_array, chunk_from_joint_trajectory,
                                  chunk_to_serialized_trajectory)
from lipo_ros.core.chunk import ChunkError
from lipo_ros.nodes.common import (CHUNK_QOS, DIAGNOSTICS_QOS, ForeignInputs, LipoParameters,
                                   publish_diagnostics, RejectCounter, spin_node_main)
from lipo_ros.parameters import RECEIVER_PARAMETERS
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

NODE_NAME = 'lipo_chunk_receiver'


class ChunkReceiver(Node):
    """Validates policy chunks and republishes them in the configured joint order."""

    def __init__(self, **kwargs):
        super().__init__(kwargs.pop('node_name', NODE_NAME), **kwargs)
        self.parameters = LipoParameters(self, RECEIVER_PARAMETERS, on_config=lambda _: None)
        self.rejects = RejectCounter(self)
        self.accepted = 0
        self._rejects_reported = 0
        # In-process consumers (the one-process chain): called before the chunk is published.
        self.chunk_listeners = []
        self.unstamped = 0
        value = self.parameters.value
        self._publisher = self.create_publisher(JointTrajectory, value('validated_chunk_topic'),
                                                CHUNK_QOS)
        # raw: serialized chunks are decoded with numpy, not converted by rclpy (see
        # conversions); on the chunk -> plan path that is most of the decode time.
        self.foreign_inputs = ForeignInputs(self)
        self.foreign_inputs.subscribe(JointTrajectory, value('chunk_topic'), self._on_trajectory,
                                      CHUNK_QOS, raw=True)
        self.foreign_inputs.subscribe(Float64MultiArray, value('chunk_array_topic'),
                                      self._on_array, CHUNK_QOS)
        self._diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics',
                                                  DIAGNOSTICS_QOS)
        self.create_timer(1.0, self._publish_diagnostics)

    def _now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_trajectory(self, msg: Union[JointTrajectory, bytes]) -> None:
        try:
            self._take_trajectory(msg)
        except Exception:  # one message must never end the node
            self.rejects.internal_error('chunk')

    def _on_array(self, msg: Float64MultiArray) -> None:
        try:
            self._take_array(msg)
        except Exception:  # one message must never end the node
            self.rejects.internal_error('chunk')

    def _take_trajectory(self, msg: Union[JointTrajectory, bytes]) -> None:
        config = self.parameters.config
        try:
            chunk, unstamped = chunk_from_joint_trajectory(
                msg, config, self._now_s(), self.parameters.value('array_latency_s'))
        except ChunkError as error:
            self.rejects.reject(error.reason, str(error))
            return
        if unstamped:
            self.unstamped += 1
            self.get_logger().warning(
                'chunk has header.stamp 0: observation time taken as arrival - '
                'array_latency_s; stamp chunks with their observation time',
                throttle_duration_sec=5.0)
        self._forward(chunk)

    def _take_array(self, msg: Float64MultiArray) -> None:
        config = self.parameters.config
        try:
            chunk = chunk_from_float64_array(msg, config, self._now_s(),
                                             self.parameters.value('array_latency_s'))
        except ChunkError as error:
            self.rejects.reject(error.reason, str(error))
            return
        self._forward(chunk)

    def _forward(self, chunk) -> None:
        self.accepted += 1
        for listener in self.chunk_listeners:
            listener(chunk)
        self._publisher.publish(chunk_to_serialized_trajectory(
            chunk, self.parameters.config.joint_names))

    def _publish_diagnostics(self) -> None:
        level = DiagnosticStatus.OK
        message = 'receiving chunks' if self.accepted else 'no valid chunk yet'
        # WARN for the period that had rejects, like the smoother: one bad chunk an hour ago
        # must not leave the receiver flagged for good (the totals stay in the values).
        new_rejects = self.rejects.total - self._rejects_reported
        self._rejects_reported = self.rejects.total
        if new_rejects:
            level = DiagnosticStatus.WARN
            message = f'{new_rejects} chunks rejected'
        values = {'accepted': self.accepted, 'unstamped': self.unstamped,
                  'rejected': self.rejects.total}
        values.update({f'rejected_{k}': v for k, v in sorted(self.rejects.counts.items())})
        publish_diagnostics(self, self._diagnostics, 'chunks', level, message, values)


def main(args=None):
    """Run the chunk receiver alone (split deployments)."""
    spin_node_main(lambda: ChunkReceiver(), args)


if __name__ == '__main__':
    main()
