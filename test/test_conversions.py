"""
Serialized JointTrajectory read and written without rclpy's message objects.

rclpy (Fast DDS's type support) is the reference: what PlanEncoder and
chunk_to_serialized_trajectory write must deserialize to the message the old code built, and
what rclpy serializes must decode to the same arrays as the message itself. Padding bytes are
not compared: rclpy leaves them uninitialised.
"""

import struct

from builtin_interfaces.msg import Duration
from hypothesis import given, settings, strategies as st
from lipo_ros import conversions
from lipo_ros.conversions import (chunk_from_joint_trajectory, chunk_to_joint_trajectory,
                                  chunk_to_serialized_trajectory, clock_nanoseconds,
                                  CommandEncoder,
                                  plan_from_joint_trajectory, PlanEncoder, seconds_to_duration,
                                  seconds_to_time, trajectory_arrays)
from lipo_ros.core.chunk import Chunk, ChunkError, ChunkShapeError
from lipo_ros.core.config import LipoConfig
from lipo_ros.core.spline import knot_derivatives
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint


def _plan_message(start_s, dt, samples, first_row, joint_names, frame_id=''):
    """Build the plan message as PlanEncoder did before it wrote bytes."""
    velocities, accelerations = knot_derivatives(samples, dt)
    msg = JointTrajectory()
    msg.header.stamp = seconds_to_time(start_s)
    msg.header.frame_id = frame_id
    msg.joint_names = list(joint_names)
    for k in range(samples.shape[0] - first_row):
        row = first_row + k
        msg.points.append(JointTrajectoryPoint(
            positions=samples[row].tolist(), velocities=velocities[row].tolist(),
            accelerations=accelerations[row].tolist(),
            time_from_start=seconds_to_duration(k * dt)))
    return msg


def _random_trajectory(rng, width=None):
    """Make a JointTrajectory with every field used, arrays of varying (also 0) lengths."""
    width = int(rng.integers(0, 9)) if width is None else width
    msg = JointTrajectory()
    msg.header.stamp.sec = int(rng.integers(0, 2**31 - 1))
    msg.header.stamp.nanosec = int(rng.integers(0, 10**9))
    msg.header.frame_id = 'base_link' * int(rng.integers(0, 3))
    msg.joint_names = [f'joint_{i}' + 'x' * int(rng.integers(0, 4)) + 'é' * (i % 2)
                       for i in range(width)]
    for k in range(int(rng.integers(0, 70))):
        def values(count):
            return rng.normal(size=count).tolist()
        msg.points.append(JointTrajectoryPoint(
            positions=values(width), velocities=values(int(rng.choice([0, width, 3]))),
            accelerations=values(int(rng.choice([0, width, 1]))),
            effort=values(int(rng.choice([0, 0, 2]))),
            time_from_start=Duration(sec=k, nanosec=int(rng.integers(0, 10**9)))))
    return msg


def test_serialized_trajectories_decode_like_the_messages():
    rng = np.random.default_rng(31)
    for _ in range(200):
        msg = _random_trajectory(rng)
        from_bytes = trajectory_arrays(serialize_message(msg))
        from_message = trajectory_arrays(msg)
        assert from_bytes.joint_names == from_message.joint_names == list(msg.joint_names)
        assert (from_bytes.stamp_sec, from_bytes.stamp_nanosec) == (
            msg.header.stamp.sec, msg.header.stamp.nanosec)
        assert from_bytes.positions.shape == (len(msg.points), len(msg.joint_names))
        # Bit for bit: the same doubles, the same float arithmetic on the times.
        assert np.array_equal(from_bytes.positions, from_message.positions)
        assert np.array_equal(from_bytes.times_from_start_s, from_message.times_from_start_s)


def test_points_of_one_shape_are_read_at_once_and_like_the_messages(monkeypatch):
    # What policies send: every point with the same array sizes. Odd sizes (1 or 3 doubles)
    # make the layout alternate between the two 8-byte phases, even ones keep it.
    def point_by_point_not_used(*args):
        raise AssertionError('points of one shape went through the point-by-point reader')

    rng = np.random.default_rng(37)
    for _ in range(120):
        width = int(rng.integers(1, 9))
        sizes = [int(rng.choice([0, width, 1, 3])) for _ in range(3)]
        msg = _random_trajectory(rng, width)
        for point in msg.points:
            point.velocities, point.accelerations, point.effort = (
                rng.normal(size=size).tolist() for size in sizes)
        data = serialize_message(msg)
        monkeypatch.setattr(conversions, '_points_one_by_one', point_by_point_not_used)
        try:
            from_bytes = trajectory_arrays(data)
        except AssertionError:
            assert not msg.points     # no point 0 to take the shape from
            continue
        finally:
            monkeypatch.undo()
        from_message = trajectory_arrays(msg)
        assert np.array_equal(from_bytes.positions, from_message.positions)
        assert np.array_equal(from_bytes.times_from_start_s, from_message.times_from_start_s)
        # One point of another shape: read point by point, still right.
        if len(msg.points) > 1:
            msg.points[-1].velocities = rng.normal(size=sizes[0] + 1).tolist()
            odd_one_out = trajectory_arrays(serialize_message(msg))
            assert np.array_equal(odd_one_out.positions, from_message.positions)
            assert np.array_equal(odd_one_out.times_from_start_s,
                                  from_message.times_from_start_s)


def test_plan_bytes_deserialize_to_the_plan_message():
    rng = np.random.default_rng(32)
    encoder = PlanEncoder()
    for trial in range(60):
        # One encoder for all: its buffer layout must follow every change of shape and dt.
        steps, width = int(rng.integers(2, 60)), int(rng.integers(1, 9))
        names = [f'j{i}' * int(rng.integers(1, 4)) for i in range(width)]
        samples = rng.normal(size=(steps + 3, width))
        dt = float(rng.choice([1 / 30, 0.05, 0.1]))
        start_s = float(rng.uniform(0.0, 1e6))
        frame_id = 'world' if trial % 3 == 0 else ''
        encoded = encoder.encode(start_s, dt, samples, 3, names, frame_id)
        assert isinstance(encoded, bytes)
        expected = _plan_message(start_s, dt, samples, 3, names, frame_id)
        assert deserialize_message(encoded, JointTrajectory) == expected
        start, plan_dt, positions = plan_from_joint_trajectory(encoded, names)
        assert (start, plan_dt) == plan_from_joint_trajectory(expected, names)[:2]
        assert np.array_equal(positions, samples[3:])


def test_a_returned_plan_is_not_changed_by_the_next_encode():
    encoder = PlanEncoder()
    names = ['a', 'b']
    first = encoder.encode(1.0, 0.1, np.zeros((8, 2)), 3, names)
    kept = bytes(first)
    encoder.encode(2.0, 0.1, np.ones((8, 2)), 3, names)
    assert first == kept


def test_command_bytes_deserialize_to_the_single_point_command():
    rng = np.random.default_rng(37)
    for width in (1, 6, 7):
        names = [f'arm_joint_{i}' for i in range(width)]
        lead = seconds_to_duration(0.0025)
        encoder = CommandEncoder(names, lead)
        for _ in range(5):
            q, qd, qdd = rng.normal(size=(3, width))
            expected = JointTrajectory(joint_names=names, points=[JointTrajectoryPoint(
                positions=q.tolist(), velocities=qd.tolist(), accelerations=qdd.tolist(),
                time_from_start=lead)])
            assert deserialize_message(encoder.encode(q, qd, qdd), JointTrajectory) == expected


def test_validated_chunk_bytes_match_the_chunk_message():
    rng = np.random.default_rng(33)
    names = [f'joint_{i}' for i in range(6)]
    for _ in range(20):
        chunk = Chunk(positions=rng.normal(size=(int(rng.integers(1, 60)), 6)),
                      obs_time_s=float(rng.uniform(0, 1e5)), dt_s=1 / 30)
        assert (deserialize_message(chunk_to_serialized_trajectory(chunk, names),
                                    JointTrajectory)
                == chunk_to_joint_trajectory(chunk, names))


def test_chunk_from_bytes_equals_chunk_from_message():
    rng = np.random.default_rng(34)
    config = LipoConfig(joint_names=('a', 'b', 'c'))
    msg = JointTrajectory(joint_names=['c', 'extra', 'a', 'b'])   # reordered, one extra
    msg.header.stamp = seconds_to_time(123.25)
    for k in range(50):
        msg.points.append(JointTrajectoryPoint(
            positions=(0.1 * rng.normal(size=4)).tolist(),
            time_from_start=seconds_to_duration(k * config.action_period_s)))
    from_bytes, unstamped_bytes = chunk_from_joint_trajectory(serialize_message(msg), config,
                                                              200.0)
    from_message, unstamped_message = chunk_from_joint_trajectory(msg, config, 200.0)
    assert np.array_equal(from_bytes.positions, from_message.positions)
    assert from_bytes.obs_time_s == from_message.obs_time_s == 123.25
    assert not unstamped_bytes and not unstamped_message


def test_a_point_count_the_bytes_cannot_hold_is_rejected_without_laying_it_out(monkeypatch):
    # One real point, a header claiming as many points as there are bytes: rejected as a
    # ChunkError, and the one-struct reader neither lays out nor caches that many points.
    def points(count):
        msg = JointTrajectory(joint_names=['a', 'b', 'c'])
        msg.points = [JointTrajectoryPoint(positions=[0.1, 0.2, 0.3])] * count
        return serialize_message(msg)

    one, two = points(1), points(2)
    count_offset = next(offset for offset in range(4, len(one) - 3, 4)
                        if struct.unpack_from('<I', one, offset)[0] == 1
                        and struct.unpack_from('<I', two, offset)[0] == 2)
    lying = bytearray(one + bytes(4000))
    struct.pack_into('<I', lying, count_offset, len(lying))

    def not_laid_out(*args):
        raise AssertionError('an impossible point count was laid out')

    monkeypatch.setattr(conversions, '_lay_out_points', not_laid_out)
    layouts = dict(conversions._POINT_LAYOUTS)
    with pytest.raises(ChunkError):
        trajectory_arrays(bytes(lying))
    assert conversions._POINT_LAYOUTS == layouts


def test_point_with_wrong_number_of_positions_is_rejected_by_name():
    msg = _random_trajectory(np.random.default_rng(35), width=3)
    msg.points = msg.points[:5] or [JointTrajectoryPoint(positions=[0.0] * 3)] * 5
    msg.points[2] = JointTrajectoryPoint(positions=[0.0, 1.0])
    with pytest.raises(ChunkShapeError, match='point 2 has 2 positions for 3 joint names'):
        trajectory_arrays(serialize_message(msg))


def test_truncated_or_corrupted_bytes_raise_chunk_errors_only():
    rng = np.random.default_rng(36)
    names = ['a', 'bb', 'ccc', 'dddd']
    # The writer's output ends with the last point's time_from_start (rclpy's has padding).
    data = chunk_to_serialized_trajectory(Chunk(rng.normal(size=(6, 4)), 5.0, 0.1), names)
    assert trajectory_arrays(data).positions.shape == (6, 4)
    # Every cut is an error, a ChunkError, never another exception type (the callback would
    # crash) and never a silently shorter chunk.
    for length in range(len(data)):
        with pytest.raises(ChunkError):
            trajectory_arrays(data[:length])
    for position in range(len(data)):       # a string's terminator overwritten
        if data[position] == 0 and data[position - 1:position] in (b'a', b'b', b'c', b'd'):
            with pytest.raises(ChunkError, match='string of'):
                trajectory_arrays(data[:position] + b'X' + data[position + 1:])
    with pytest.raises(ChunkError, match='not a CDR encapsulation'):
        trajectory_arrays(b'\x01\x07' + data[2:])
    for _ in range(300):
        corrupted = bytearray(data)
        for position in rng.integers(4, len(data), size=3):
            corrupted[position] = int(rng.integers(0, 256))
        try:
            trajectory_arrays(bytes(corrupted))
        except ChunkError:
            pass


class _EmptyStringsWithoutTerminator(conversions._CdrWriter):
    """Writes '' as a CDR string of length 0 (no terminator), which rclpy reads as ''."""

    def string(self, text):
        if text:
            super().string(text)
        else:
            self.uint32(0)


@pytest.mark.parametrize('width', [2, 3])
def test_a_zero_length_frame_id_decodes_as_rclpy_reads_it(monkeypatch, width):
    # Writers other than Fast DDS's (and hand-made bridges) may send an empty string as length
    # 0 without the terminator; rclpy accepts that, so the fast path must too. Widths 2 and 3
    # put the doubles on both 8-byte phases after the 4 bytes the terminator would have used.
    rng = np.random.default_rng(40 + width)
    names = [f'joint_{i}' for i in range(width)]
    monkeypatch.setattr(conversions, '_CdrWriter', _EmptyStringsWithoutTerminator)
    data = chunk_to_serialized_trajectory(Chunk(rng.normal(size=(7, width)), 12.5, 0.1), names)
    assert struct.unpack_from('<I', data, 12) == (0,)     # header.frame_id: length 0
    reference = deserialize_message(data, JointTrajectory)
    assert reference.header.frame_id == ''
    from_bytes = trajectory_arrays(data)
    from_message = trajectory_arrays(reference)
    assert from_bytes.joint_names == from_message.joint_names == names
    assert (from_bytes.stamp_sec, from_bytes.stamp_nanosec) == (
        reference.header.stamp.sec, reference.header.stamp.nanosec)
    assert np.array_equal(from_bytes.positions, from_message.positions)
    assert np.array_equal(from_bytes.times_from_start_s, from_message.times_from_start_s)


@settings(max_examples=200, deadline=None)
@given(sec=st.integers(-2**31, 2**31 - 1), nanosec=st.integers(0, 10**9 - 1))
def test_clock_bytes_give_the_messages_time_in_nanoseconds(sec, nanosec):
    # The chain's /clock subscription is raw: the stamp is read from the bytes in place.
    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = sec, nanosec
    data = serialize_message(msg)
    assert data[:2] == conversions.CDR_LITTLE_ENDIAN_HEADER[:2]
    assert clock_nanoseconds(data) == sec * 10**9 + nanosec
    # Big-endian CDR (not read in place) goes through rclpy, with the same result.
    big_endian = b'\x00\x00\x00\x00' + struct.pack('>iI', sec, nanosec)
    assert deserialize_message(big_endian, Clock).clock.sec == sec
    assert clock_nanoseconds(big_endian) == sec * 10**9 + nanosec
