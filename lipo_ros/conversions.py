"""
The one place where ROS messages become numpy arrays and back.

JointTrajectory chunks and plans, the latency-critical messages, are also read from and
written as serialized bytes (XCDR1 little endian, what Fast DDS and Cyclone DDS put on the
wire): subscriptions with ``raw=True`` and ``publish(bytes)`` skip rclpy's conversion between
C and one Python object per point and per array, which cost more than the arithmetic.
"""

from dataclasses import dataclass
import struct
from typing import List, Optional, Sequence, Tuple, Union

from builtin_interfaces.msg import Duration, Time
from lipo_ros.core.chunk import (Chunk, ChunkError, ChunkShapeError, EmptyChunkError,
                                 map_joint_names, TIME_TOLERANCE_S, validate_chunk)
from lipo_ros.core.config import LipoConfig
from lipo_ros.core.spline import knot_derivatives
from lipo_ros.sim.jtc import JtcPoint, JtcTrajectory
import numpy as np
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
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


@dataclass(frozen=True)
class TrajectoryArrays:
    """A JointTrajectory as arrays, in the message's own joint order."""

    stamp_sec: int
    stamp_nanosec: int
    joint_names: List[str]
    positions: np.ndarray        # (H, W), W = len(joint_names)
    times_from_start_s: np.ndarray  # (H,)

    @property
    def stamp_s(self) -> float:
        """Return header.stamp in seconds."""
        return self.stamp_sec + self.stamp_nanosec * 1e-9


# Encapsulation header of a serialized message: CDR (XCDR1), little endian, no options.
CDR_LITTLE_ENDIAN_HEADER = b'\x00\x01\x00\x00'
# Left to rclpy: big-endian CDR (no DDS on the platforms ROS 2 runs on sends it) and XCDR2.
RCLPY_DECODED_IDS = frozenset({b'\x00\x00'} | {bytes((0, n)) for n in range(6, 12)})
_UINT32 = struct.Struct('<I')
_STAMP = struct.Struct('<iI')


def _padding(offset: int, alignment: int) -> int:
    """Return the pad bytes before a field of this alignment at absolute ``offset``."""
    # CDR aligns relative to the payload, which starts after the 4-byte encapsulation header.
    return -(offset - 4) % alignment


def _malformed(detail: str) -> ChunkShapeError:
    return ChunkShapeError(f'malformed serialized JointTrajectory: {detail}')


def _trajectory_arrays_from_cdr(data: bytes) -> TrajectoryArrays:
    # Offsets are absolute (see _padding).
    size = len(data)
    offset = 4
    sec, nanosec = _STAMP.unpack_from(data, offset)
    offset += 8

    def read_string(offset):
        offset += _padding(offset, 4)
        length, = _UINT32.unpack_from(data, offset)
        if length == 0:
            # '' without its terminator: Fast CDR (so rclpy) reads it as the empty string.
            return '', offset + 4
        end = offset + 4 + length
        if end > size or data[end - 1] != 0:
            raise _malformed(f'string of {length} bytes at offset {offset}')
        return data[offset + 4:end - 1].decode('utf-8'), end

    _, offset = read_string(offset)       # header.frame_id (not used)
    offset += _padding(offset, 4)
    num_names, = _UINT32.unpack_from(data, offset)
    offset += 4
    if num_names > size:
        raise _malformed(f'{num_names} joint names in {size} bytes')
    names = []
    for _ in range(num_names):
        name, offset = read_string(offset)
        names.append(name)
    offset += _padding(offset, 4)
    num_points, = _UINT32.unpack_from(data, offset)
    offset += 4
    if num_points > size:
        raise _malformed(f'{num_points} points in {size} bytes')
    width = len(names)
    uniform = _uniform_points(data, offset, num_points, width)
    if uniform is not None:
        position_index, times, offset = uniform
    else:
        starts, times, offset = _points_one_by_one(data, offset, num_points, width)
        position_index = _position_index(starts, width)
    if offset > size:
        raise _malformed(f'{offset} bytes needed, {size} received')
    if width and num_points:
        doubles = np.frombuffer(data, dtype='<f8', count=(size - 4) // 8, offset=4)
        positions = doubles[position_index]
    else:
        positions = np.empty((num_points, width))
    return TrajectoryArrays(sec, nanosec, names, positions, times)


def _position_index(starts: np.ndarray, width: int) -> np.ndarray:
    """Return (H, W) indices of the positions in the 8-byte grid after the header."""
    return ((starts - 4) // 8)[:, None] + np.arange(width)


# Point layouts seen recently: (offset, points, array sizes) -> (struct, position indices).
_POINT_LAYOUTS = {}
_MAX_POINT_LAYOUTS = 16


def _uniform_points(data: bytes, offset: int, num_points: int, width: int):
    """
    Read the points at once when all have point 0's array sizes (what policies send).

    Return (position indices, times from start, end offset), or None when the points
    differ or the bytes run out: the point-by-point reader then says what is wrong. One
    struct, laid out from point 0's sizes and cached, unpacks every count and
    time_from_start in one call (doubles skipped as pad bytes): a few calls instead of five
    per point, which matters more than the arithmetic when the caches are cold (a chunk
    arrives after tens of ms of other work).
    """
    size = len(data)
    counts = []
    probe = offset
    for _ in range(4):
        if probe + 4 > size:
            return None
        count, = _UINT32.unpack_from(data, probe)
        counts.append(count)
        probe += 4
        if count:
            probe += _padding(probe, 8) + 8 * count
    if not num_points or counts[0] != width:
        return None
    # A point of these sizes takes at least its four counts, time_from_start and doubles: a
    # count of points the bytes cannot hold is a lie, and laying it out would take time and
    # memory in proportion to it (the point-by-point reader stops at the first missing one).
    if num_points * (24 + 8 * sum(counts)) > size - offset:
        return None
    key = (offset, num_points, tuple(counts))
    layout = _POINT_LAYOUTS.get(key)
    if layout is None:
        layout = _lay_out_points(offset, num_points, counts)
        if len(_POINT_LAYOUTS) >= _MAX_POINT_LAYOUTS:
            _POINT_LAYOUTS.clear()
        _POINT_LAYOUTS[key] = layout
    points, position_index = layout
    if offset + points.size > size:
        return None
    values = points.unpack_from(data, offset)
    # Per point: four counts, then time_from_start (sec, nanosec).
    for field, count in enumerate(counts):
        if values[field::6].count(count) != num_points:
            return None
    times = [sec + nanosec * 1e-9 for sec, nanosec in zip(values[4::6], values[5::6])]
    return position_index, np.array(times), offset + points.size


def _lay_out_points(offset: int, num_points: int, counts: Sequence[int]):
    """Return the struct of ``num_points`` points with these array sizes, and position indices."""
    fields = []
    starts = np.empty(num_points, dtype=np.int64)
    position = offset
    for index in range(num_points):
        for field, count in enumerate(counts):
            fields.append('I')
            position += 4
            if count:
                padding = _padding(position, 8)
                if field == 0:
                    starts[index] = position + padding
                fields.append(f'{padding + 8 * count}x')
                position += padding + 8 * count
        fields.append('iI')
        position += 8
    return struct.Struct('<' + ''.join(fields)), _position_index(starts, counts[0])


def _points_one_by_one(data: bytes, offset: int, num_points: int, width: int):
    """Read the points in turn, raising ChunkShapeError at the first that does not fit."""
    starts = np.empty(num_points, dtype=np.int64)
    times = np.empty(num_points)
    unpack_count = _UINT32.unpack_from
    for index in range(num_points):
        # positions, velocities, accelerations, effort: uint32 count, then the doubles
        # aligned to 8 (no padding for an empty array); offsets stay 4-aligned throughout.
        for field in range(4):
            count, = unpack_count(data, offset)
            offset += 4
            if count:
                offset += _padding(offset, 8)
                if field == 0:
                    starts[index] = offset
                offset += 8 * count
            if field == 0 and count != width:
                raise ChunkShapeError(f'point {index} has {count} positions for {width} '
                                      'joint names')
        sec_from_start, nanosec_from_start = _STAMP.unpack_from(data, offset)
        offset += 8
        times[index] = sec_from_start + nanosec_from_start * 1e-9
    return starts, times, offset


def trajectory_arrays(msg: Union[JointTrajectory, bytes]) -> TrajectoryArrays:
    """
    Return a JointTrajectory (message or serialized bytes) as arrays.

    Points whose positions do not match the message's joint_names raise ChunkShapeError, as
    do malformed bytes. Big-endian CDR and XCDR2 are converted by rclpy.
    """
    if isinstance(msg, (bytes, bytearray, memoryview)):
        data = bytes(msg)
        if len(data) < 4 or (data[:2] != CDR_LITTLE_ENDIAN_HEADER[:2]
                             and data[:2] not in RCLPY_DECODED_IDS):
            raise _malformed(f'not a CDR encapsulation: {data[:4].hex() or "no data"}')
        if data[:2] in RCLPY_DECODED_IDS:
            try:
                message = deserialize_message(data, JointTrajectory)
            except (RuntimeError, ValueError) as error:
                raise _malformed(str(error)) from None
            return trajectory_arrays(message)
        try:
            return _trajectory_arrays_from_cdr(data)
        except ChunkError:
            raise
        except (struct.error, UnicodeDecodeError, ValueError, IndexError) as error:
            raise _malformed(str(error)) from None
    width = len(msg.joint_names)
    rows = []
    for index, point in enumerate(msg.points):
        if len(point.positions) != width:
            raise ChunkShapeError(f'point {index} has {len(point.positions)} positions for '
                                  f'{width} joint names')
        rows.append(point.positions)
    positions = np.asarray(rows, dtype=float).reshape(len(rows), width)
    times = np.array([time_to_seconds(p.time_from_start) for p in msg.points], dtype=float)
    return TrajectoryArrays(msg.header.stamp.sec, msg.header.stamp.nanosec,
                            list(msg.joint_names), positions, times)


def trajectory_positions(msg: Union[JointTrajectory, bytes],
                         joint_names: Sequence[str]) -> np.ndarray:
    """
    Return the positions of every point as (H, J) in ``joint_names`` order.

    Joints are mapped by name; extra joints are ignored, missing or duplicated ones raise
    JointNameError. Points whose positions do not match the message's joint_names raise
    ChunkShapeError.
    """
    return _positions_in_order(trajectory_arrays(msg), joint_names)


# Joint orders seen recently: (message names, configured names) -> columns, None if the same.
_COLUMNS = {}
_MAX_COLUMNS = 16
_NOT_MAPPED = object()


def _positions_in_order(arrays: TrajectoryArrays, joint_names: Sequence[str]) -> np.ndarray:
    if not arrays.positions.shape[0]:
        raise EmptyChunkError('trajectory has no points')
    # A policy sends the same names every time: map them once (map_joint_names raises for
    # missing or duplicate names, and such a mapping is not kept).
    key = (tuple(arrays.joint_names), tuple(joint_names))
    columns = _COLUMNS.get(key, _NOT_MAPPED)
    if columns is _NOT_MAPPED:
        columns = map_joint_names(arrays.joint_names, joint_names)
        if np.array_equal(columns, np.arange(len(arrays.joint_names))):
            columns = None
        if len(_COLUMNS) >= _MAX_COLUMNS:
            _COLUMNS.clear()
        _COLUMNS[key] = columns
    return arrays.positions if columns is None else arrays.positions[:, columns]


def chunk_from_joint_trajectory(msg: Union[JointTrajectory, bytes], config: LipoConfig,
                                arrival_s: float, unstamped_latency_s: Optional[float] = None
                                ) -> Tuple[Chunk, bool]:
    """
    Validate a JointTrajectory chunk (message or serialized); return it and whether unstamped.

    header.stamp is the observation time. With ``unstamped_latency_s`` given, a zero stamp
    is treated like an unstamped array chunk (observation = arrival - unstamped_latency_s).
    """
    arrays = trajectory_arrays(msg)
    positions = _positions_in_order(arrays, config.joint_names)
    unstamped = (unstamped_latency_s is not None
                 and arrays.stamp_sec == 0 and arrays.stamp_nanosec == 0)
    obs_s = arrival_s - unstamped_latency_s if unstamped else arrays.stamp_s
    return validate_chunk(positions, obs_s, config, arrays.times_from_start_s), unstamped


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


def chunk_to_serialized_trajectory(chunk: Chunk, joint_names: Sequence[str]) -> bytes:
    """Encode a validated chunk like chunk_to_joint_trajectory, as serialized bytes."""
    times = [seconds_to_duration(k * chunk.dt_s) for k in range(chunk.num_steps)]
    writer, slots = _trajectory_layout(seconds_to_time(chunk.obs_time_s), '', joint_names,
                                       times, filled_fields=1)
    writer.doubles_view()[slots[0]] = chunk.positions
    return bytes(writer.buffer)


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
    Encodes plans as serialized JointTrajectory bytes, ready for ``publish()``.

    Stamp = plan start; points from step 0 with positions, velocities and accelerations;
    ``samples`` may carry history rows before ``first_step_row``, which only serve the
    derivative estimate of the first points and are not sent. The bytes are what rclpy would
    serialise from the equivalent message (test_conversions checks it), but written into a
    buffer laid out once per (points, dt, joints): numpy fills the doubles in place instead of
    rclpy converting 3 x H Python lists.
    """

    def __init__(self):
        self._layout_key = None
        self._buffer = bytearray()
        self._doubles = np.empty(0)
        self._rows = None           # (3, H, J) indices into _doubles: q, qd, qdd

    def encode(self, start_time_s: float, dt: float, samples: np.ndarray, first_step_row: int,
               joint_names: Sequence[str], frame_id: str = '') -> bytes:
        """Return the plan as serialized JointTrajectory (little-endian CDR)."""
        velocities, accelerations = knot_derivatives(samples, dt)
        count = samples.shape[0] - first_step_row
        key = (count, dt, tuple(joint_names), frame_id)
        if key != self._layout_key:
            self._lay_out(count, dt, list(joint_names), frame_id)
            self._layout_key = key
        stamp = seconds_to_time(start_time_s)
        _STAMP.pack_into(self._buffer, 4, stamp.sec, stamp.nanosec)
        doubles, rows = self._doubles, self._rows
        doubles[rows[0]] = samples[first_step_row:]
        doubles[rows[1]] = velocities[first_step_row:]
        doubles[rows[2]] = accelerations[first_step_row:]
        return bytes(self._buffer)

    def _lay_out(self, count: int, dt: float, joint_names: List[str], frame_id: str) -> None:
        times = [seconds_to_duration(k * dt) for k in range(count)]
        writer, self._rows = _trajectory_layout(Time(), frame_id, joint_names, times,
                                                filled_fields=3)
        self._buffer = writer.buffer
        self._doubles = writer.doubles_view()


def _trajectory_layout(stamp: Time, frame_id: str, joint_names: Sequence[str],
                       times_from_start: Sequence[Duration],
                       filled_fields: int) -> Tuple['_CdrWriter', np.ndarray]:
    """
    Lay out a serialized JointTrajectory with one point per ``times_from_start``.

    Each point carries the first ``filled_fields`` of positions, velocities, accelerations
    (one double per joint, zeros for now), the remaining arrays and effort empty. Return the
    writer and the slots (filled_fields, points, joints) of those doubles in its
    doubles_view(), for the caller to fill.
    """
    writer = _CdrWriter()
    writer.stamp(stamp.sec, stamp.nanosec)
    writer.string(frame_id)
    writer.uint32(len(joint_names))
    for name in joint_names:
        writer.string(name)
    writer.uint32(len(times_from_start))
    slots = np.empty((filled_fields, len(times_from_start), len(joint_names)), dtype=np.int64)
    for index, duration in enumerate(times_from_start):
        for field in range(4):
            if field < filled_fields:
                slots[field, index] = writer.doubles(len(joint_names))
            else:
                writer.uint32(0)
        writer.stamp(duration.sec, duration.nanosec)
    return writer, slots


class _CdrWriter:
    """Builds a little-endian CDR buffer; doubles() reserves zeros and returns their slots."""

    def __init__(self):
        self.buffer = bytearray(CDR_LITTLE_ENDIAN_HEADER)

    def _align(self, size: int) -> None:
        self.buffer.extend(bytes(_padding(len(self.buffer), size)))

    def uint32(self, value: int) -> None:
        self._align(4)
        self.buffer.extend(_UINT32.pack(value))

    def stamp(self, sec: int, nanosec: int) -> None:
        self._align(4)
        self.buffer.extend(_STAMP.pack(sec, nanosec))

    def string(self, text: str) -> None:
        encoded = text.encode('utf-8') + b'\x00'
        self.uint32(len(encoded))
        self.buffer.extend(encoded)

    def doubles_view(self) -> np.ndarray:
        """Return the buffer as float64 on the 8-byte grid after the header (writable)."""
        return np.frombuffer(self.buffer, dtype='<f8', count=(len(self.buffer) - 4) // 8,
                             offset=4)

    def doubles(self, count: int) -> np.ndarray:
        """Reserve ``count`` doubles; return their indices in the 8-byte grid after the header."""
        self.uint32(count)
        if not count:
            return np.empty(0, dtype=np.int64)
        self._align(8)
        first = (len(self.buffer) - 4) // 8
        self.buffer.extend(bytes(8 * count))
        return np.arange(first, first + count)


def plan_from_joint_trajectory(msg: Union[JointTrajectory, bytes],
                               joint_names: Sequence[str]) -> Tuple[float, float, np.ndarray]:
    """Decode a plan (message or serialized) into (start_s, dt, positions (N, J) in order)."""
    arrays = trajectory_arrays(msg)
    positions = _positions_in_order(arrays, joint_names)
    if positions.shape[0] < 2:
        raise ChunkShapeError('plan needs at least two points')
    times = arrays.times_from_start_s
    dt = float(times[1] - times[0])
    if not dt > 0:
        raise ChunkShapeError('plan points are not increasing in time')
    # The follower puts knots dt apart: a plan spaced otherwise would be retimed, not followed.
    steps = np.diff(times)
    if not np.all(np.abs(steps - dt) <= TIME_TOLERANCE_S * 10):
        raise ChunkShapeError(f'plan points are not evenly spaced in time (steps '
                              f'{float(steps.min()):.6f}..{float(steps.max()):.6f} s)')
    if not np.all(np.isfinite(positions)):
        raise ChunkShapeError('plan has non-finite positions')
    return arrays.stamp_s + float(times[0]), dt, positions


def clock_nanoseconds(data: bytes) -> int:
    """
    Return the time of a serialized rosgraph_msgs/Clock in integer nanoseconds.

    The chain's /clock subscription is raw (nodes/common.ClockTimeSource): a simulator sends
    1000 a second, and rclpy's conversion of each to a Clock and a Time object, then to an
    rclpy Time, was most of the Python work per message. Little-endian CDR is read in place
    (the stamp right after the encapsulation header); anything else is left to rclpy.
    """
    if data[:2] == CDR_LITTLE_ENDIAN_HEADER[:2] and len(data) >= 12:
        sec, nanosec = _STAMP.unpack_from(data, 4)
    else:
        stamp = deserialize_message(bytes(data), Clock).clock
        sec, nanosec = stamp.sec, stamp.nanosec
    return sec * NANOSECONDS + nanosec


class CommandEncoder:
    """
    Single-point JointTrajectory commands (stamp 0 = start now) as serialized bytes.

    The 400 Hz loop writes q, qd, qdd into a fixed buffer instead of filling a message that
    rclpy converts from Python lists every tick.
    """

    def __init__(self, joint_names: Sequence[str], time_from_start: Duration):
        writer, slots = _trajectory_layout(Time(), '', joint_names, [time_from_start],
                                           filled_fields=3)
        # Each array's doubles are contiguous: slices write faster than index arrays.
        self._slots = [slice(int(field[0, 0]), int(field[0, -1]) + 1) if field.size
                       else slice(0, 0) for field in slots]
        self._buffer = writer.buffer
        self._doubles = writer.doubles_view()

    def encode(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> bytes:
        """Return the command for positions q, velocities qd and accelerations qdd."""
        doubles = self._doubles
        positions, velocities, accelerations = self._slots
        doubles[positions] = q
        doubles[velocities] = qd
        doubles[accelerations] = qdd
        return bytes(self._buffer)


def jtc_trajectory_from_msg(msg: JointTrajectory) -> JtcTrajectory:
    """Return a JointTrajectory as the JTC double's message (empty fields become None)."""
    def field(values):
        return np.asarray(values, dtype=float) if len(values) else None

    points = tuple(JtcPoint(time_to_seconds(p.time_from_start), np.asarray(p.positions, float),
                            field(p.velocities), field(p.accelerations), field(p.effort))
                   for p in msg.points)
    return JtcTrajectory(tuple(msg.joint_names), time_to_seconds(msg.header.stamp), points)


class WindowEncoder:
    """
    JointTrajectory windows (the next stretch of the spline) as serialized bytes.

    Points at ``k * spacing_s`` for k = 0..N with positions, velocities and accelerations;
    the stamp is set per message (0 = start at the controller's first sample).
    """

    def __init__(self, joint_names: Sequence[str], num_points: int, spacing_s: float):
        times = [seconds_to_duration(k * spacing_s) for k in range(num_points)]
        writer, self._slots = _trajectory_layout(Time(), '', joint_names, times,
                                                 filled_fields=3)
        self._buffer = writer.buffer
        self._doubles = writer.doubles_view()

    def encode(self, stamp_s: float, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> bytes:
        """Return the window with (points, joints) arrays q, qd, qdd stamped ``stamp_s``."""
        stamp = seconds_to_time(stamp_s) if stamp_s else Time()
        _STAMP.pack_into(self._buffer, 4, stamp.sec, stamp.nanosec)
        doubles = self._doubles
        doubles[self._slots[0]] = q
        doubles[self._slots[1]] = qd
        doubles[self._slots[2]] = qdd
        return bytes(self._buffer)
