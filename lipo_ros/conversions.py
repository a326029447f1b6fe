"""The one place where ROS messages become numpy arrays and back."""

from typing import Optional, Sequence, Tuple

from builtin_interfaces.msg import Duration, Time
from lipo_ros.core.chunk import (Chunk, ChunkShapeError, EmptyChunkError, map_joint_names,
                                 validate_chunk)
from lipo_ros.core.config import LipoConfig
from lipo_ros.core.spline import knot_derivatives
import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

NANOSECONDS = 1_000_000_000


def time_to_seconds(stamp: Time) -> float:
    """Convert builtin_interfaces/Time (or Duration) to float seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_to_time(seconds: float) -> Time:
    """Convert float seconds (>= 0) to builtin_interfaces/Time."""
    total = int(round(seconds * NANOSECONDS))
    return Time(sec=total // NANOSECONDS, nanosec=total % NANOSECONDS)


def seconds_to_duration(seconds: float) -> Duration:
    """Convert float seconds to builtin_interfaces/Duration (negative borrows from sec)."""
    total = int(round(seconds * NANOSECONDS))
    return Duration(sec=total // NANOSECONDS, nanosec=total % NANOSECONDS)


def is_zero_stamp(stamp: Time) -> bool:
    """Return True for an unset header stamp."""
    return stamp.sec == 0 and stamp.nanosec == 0


def trajectory_positions(msg: JointTrajectory, joint_names: Sequence[str]) -> np.ndarray:
    """
    Return the positions of every point as (H, J) in ``joint_names`` order.

    Joints are mapped by name; extra joints are ignored, missing or duplicated ones raise
    JointNameError. Points whose positions do not match the message's joint_names raise
    ChunkShapeError.
    """
    if not msg.points:
        raise EmptyChunkError('trajectory has no points')
    columns = map_joint_names(list(msg.joint_names), joint_names)
    width = len(msg.joint_names)
    rows = []
    for index, point in enumerate(msg.points):
        if len(point.positions) != width:
            raise ChunkShapeError(f'point {index} has {len(point.positions)} positions for '
                                  f'{width} joint names')
        rows.append(point.positions)
    return np.asarray(rows, dtype=float)[:, columns]


def chunk_from_joint_trajectory(msg: JointTrajectory, config: LipoConfig, arrival_s: float,
                                unstamped_latency_s: Optional[float] = None
                                ) -> Tuple[Chunk, bool]:
    """
    Validate a JointTrajectory chunk; return it and whether the stamp was missing.

    header.stamp is the observation time. With ``unstamped_latency_s`` given, a zero stamp
    is treated like an unstamped array chunk (observation = arrival - unstamped_latency_s).
    """
    positions = trajectory_positions(msg, config.joint_names)
    offsets = [time_to_seconds(p.time_from_start) for p in msg.points]
    unstamped = unstamped_latency_s is not None and is_zero_stamp(msg.header.stamp)
    obs_s = arrival_s - unstamped_latency_s if unstamped else time_to_seconds(msg.header.stamp)
    return validate_chunk(positions, obs_s, config, offsets), unstamped


def chunk_from_float64_array(msg: Float64MultiArray, config: LipoConfig, arrival_s: float,
                             latency_s: float) -> Chunk:
    """
    Validate a Float64MultiArray chunk: layout dims [H, J], or flat H*J with J from config.

    The message has no stamp: the observation time is arrival - latency_s.
    """
    data = np.asarray(msg.data, dtype=float)
    if data.size == 0:
        raise EmptyChunkError('array chunk has no data')
    num_joints = config.num_joints
    dims = msg.layout.dim
    if len(dims) >= 2:
        steps, width = dims[0].size, dims[1].size
        if width != num_joints:
            raise ChunkShapeError(f'layout has {width} joints, configured {num_joints}')
        if steps * width + msg.layout.data_offset > data.size:
            raise ChunkShapeError(f'layout [{steps}, {width}] needs {steps * width} values, '
                                  f'got {data.size - msg.layout.data_offset}')
        start = msg.layout.data_offset
        positions = data[start:start + steps * width].reshape(steps, width)
    else:
        if data.size % num_joints:
            raise ChunkShapeError(f'{data.size} values are not a multiple of {num_joints} '
                                  'joints')
        positions = data.reshape(-1, num_joints)
    return validate_chunk(positions, arrival_s - latency_s, config)


def chunk_to_joint_trajectory(chunk: Chunk, joint_names: Sequence[str]) -> JointTrajectory:
    """Encode a validated chunk (stamp = observation time, time_from_start = k * dt)."""
    msg = JointTrajectory()
    msg.header.stamp = seconds_to_time(chunk.obs_time_s)
    msg.joint_names = list(joint_names)
    for k, row in enumerate(chunk.positions):
        msg.points.append(JointTrajectoryPoint(
            positions=row.tolist(), time_from_start=seconds_to_duration(k * chunk.dt_s)))
    return msg


def array_to_float64_multiarray(positions: np.ndarray) -> Float64MultiArray:
    """Encode an (H, J) array with layout dims [H, J]."""
    positions = np.asarray(positions, dtype=float)
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='steps', size=positions.shape[0],
                                          stride=positions.size),
                      MultiArrayDimension(label='joints', size=positions.shape[1],
                                          stride=positions.shape[1])]
    msg.data = positions.ravel().tolist()
    return msg


class PlanEncoder:
    """
    Encodes plans: stamp = plan start, points from step 0 with velocities/accelerations.

    ``samples`` may carry history rows before ``first_step_row``; they only serve the
    derivative estimate of the first points and are not sent. One JointTrajectory is reused
    (the chunk-to-plan path is latency-bound).

    rclpy serialises a message when it is published, so reusing it afterwards is safe.
    Point objects and their time_from_start values are built once and kept.
    """

    def __init__(self):
        self._msg = JointTrajectory()
        self._dt = None

    def encode(self, start_time_s: float, dt: float, samples: np.ndarray, first_step_row: int,
               joint_names: Sequence[str], frame_id: str = '') -> JointTrajectory:
        """Fill the message with the plan and return it."""
        velocities, accelerations = knot_derivatives(samples, dt)
        msg = self._msg
        count = samples.shape[0] - first_step_row
        if dt != self._dt:
            msg.points = []
            self._dt = dt
        while len(msg.points) < count:
            msg.points.append(JointTrajectoryPoint(
                time_from_start=seconds_to_duration(len(msg.points) * dt)))
        if len(msg.points) > count:
            msg.points = msg.points[:count]
        msg.header.stamp = seconds_to_time(start_time_s)
        msg.header.frame_id = frame_id
        msg.joint_names = list(joint_names)
        rows = samples[first_step_row:].tolist()
        rows_v = velocities[first_step_row:].tolist()
        rows_a = accelerations[first_step_row:].tolist()
        for point, q, v, a in zip(msg.points, rows, rows_v, rows_a):
            point.positions = q
            point.velocities = v
            point.accelerations = a
        return msg


def plan_from_joint_trajectory(msg: JointTrajectory,
                               joint_names: Sequence[str]) -> Tuple[float, float, np.ndarray]:
    """Decode a plan message into (start_time_s, dt, positions (N, J) in joint_names order)."""
    positions = trajectory_positions(msg, joint_names)
    if len(msg.points) < 2:
        raise ChunkShapeError('plan needs at least two points')
    dt = time_to_seconds(msg.points[1].time_from_start) - time_to_seconds(
        msg.points[0].time_from_start)
    if not dt > 0:
        raise ChunkShapeError('plan points are not increasing in time')
    if not np.all(np.isfinite(positions)):
        raise ChunkShapeError('plan has non-finite positions')
    start = time_to_seconds(msg.header.stamp) + time_to_seconds(msg.points[0].time_from_start)
    return start, dt, positions


def command_point(joint_names: Sequence[str], q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
                  time_from_start: Duration, msg: Optional[JointTrajectory] = None
                  ) -> JointTrajectory:
    """Fill (or build) a single-point JointTrajectory command, stamp 0 = start now."""
    if msg is None:
        msg = JointTrajectory()
        msg.joint_names = list(joint_names)
        msg.points = [JointTrajectoryPoint()]
    point = msg.points[0]
    point.positions = q.tolist()
    point.velocities = qd.tolist()
    point.accelerations = qdd.tolist()
    point.time_from_start = time_from_start
    return msg
