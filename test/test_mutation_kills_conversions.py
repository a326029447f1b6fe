"""
conversions.py behaviours that test_conversions.py leaves to the node tests (mutation run).

Float64MultiArray chunks, the JTC double's message, the trajectory windows, the unstamped
chunk rule, plans with a late first point, rclpy's big-endian path and the exact messages of
each rejection. Written from the mutants that survived test_conversions.py alone; see
docs/testing.md.
"""

import struct

from builtin_interfaces.msg import Duration
from lipo_ros import conversions
from lipo_ros.conversions import (array_to_float64_multiarray, chunk_from_float64_array,
                                  chunk_from_joint_trajectory, jtc_trajectory_from_msg,
                                  plan_from_joint_trajectory, seconds_to_duration,
                                  trajectory_arrays, trajectory_positions, WindowEncoder)
from lipo_ros.core.chunk import Chunk, ChunkError, ChunkShapeError, EmptyChunkError
from lipo_ros.core.config import LipoConfig
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

CONFIG = LipoConfig(joint_names=('a', 'b', 'c'))
DT = CONFIG.action_period_s


@pytest.fixture(autouse=True)
def empty_caches(monkeypatch):
    # Joint orders and point layouts are cached per process: start each test without them,
    # so that the mapping and layout code runs here (and is not skipped on a warm cache).
    monkeypatch.setattr(conversions, '_COLUMNS', {})
    monkeypatch.setattr(conversions, '_POINT_LAYOUTS', {})


def chunk_positions(steps=20, seed=0):
    """Real-looking chunk: a ramp on every joint plus 0-5 mrad of noise, seeded."""
    rng = np.random.default_rng(seed)
    ramp = np.linspace(0.0, 0.2, steps)[:, None] * np.array([1.0, -0.5, 0.25])
    return ramp + rng.uniform(0.0, 0.005, size=(steps, 3))


def trajectory(positions, names=('a', 'b', 'c'), sec=0, nanosec=0, first_time_s=0.0):
    msg = JointTrajectory()
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    msg.joint_names = list(names)
    for k, row in enumerate(positions):
        msg.points.append(JointTrajectoryPoint(
            positions=row.tolist(), time_from_start=seconds_to_duration(first_time_s + k * DT)))
    return msg


def test_array_chunk_round_trip_keeps_layout_and_values():
    positions = chunk_positions()
    msg = array_to_float64_multiarray(positions)
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [
        ('steps', 20, 60), ('joints', 3, 3)]
    assert list(msg.data) == positions.ravel().tolist()
    chunk = chunk_from_float64_array(msg, CONFIG, arrival_s=10.0, latency_s=0.25)
    np.testing.assert_array_equal(chunk.positions, positions)
    assert chunk.obs_time_s == pytest.approx(9.75, abs=1e-12)


def test_array_chunk_layout_with_data_offset_and_flat_data():
    positions = chunk_positions()
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='steps', size=20, stride=60),
                      MultiArrayDimension(label='joints', size=3, stride=3)]
    msg.layout.data_offset = 2
    msg.data = [9.0, 9.0] + positions.ravel().tolist() + [7.0] * 3
    np.testing.assert_array_equal(chunk_from_float64_array(msg, CONFIG, 1.0, 0.0).positions,
                                  positions)
    flat = Float64MultiArray(data=positions.ravel().tolist())
    np.testing.assert_array_equal(chunk_from_float64_array(flat, CONFIG, 1.0, 0.0).positions,
                                  positions)
    # A single dimension is not a layout: the data is read flat, J from the configuration.
    flat.layout.dim = [MultiArrayDimension(label='values', size=60, stride=60)]
    np.testing.assert_array_equal(chunk_from_float64_array(flat, CONFIG, 1.0, 0.0).positions,
                                  positions)


def array_message(data, dims=(), data_offset=0):
    msg = Float64MultiArray(data=[float(v) for v in data])
    msg.layout.dim = [MultiArrayDimension(size=size) for size in dims]
    msg.layout.data_offset = data_offset
    return msg


@pytest.mark.parametrize('msg, error, message', [
    (array_message([]), EmptyChunkError, 'array chunk has no data'),
    (array_message([0.0] * 40, (20, 2)), ChunkShapeError, 'layout has 2 joints, configured 3'),
    (array_message([0.0] * 60, (20, 3), 1), ChunkShapeError,
     'layout [20, 3] needs 60 values, got 59'),
    (array_message([0.0] * 59), ChunkShapeError, '59 values are not a multiple of 3 joints'),
])
def test_bad_array_chunks_say_what_is_wrong(msg, error, message):
    with pytest.raises(error) as raised:
        chunk_from_float64_array(msg, CONFIG, 1.0, 0.0)
    assert str(raised.value) == message


def test_array_chunk_exactly_as_long_as_its_layout_is_accepted():
    msg = array_message(np.arange(60) / 600.0, (20, 3))
    assert chunk_from_float64_array(msg, CONFIG, 1.0, 0.0).num_steps == 20


def test_jtc_message_keeps_every_field_and_marks_empty_ones():
    msg = JointTrajectory(joint_names=['a', 'b'])
    msg.header.stamp.sec, msg.header.stamp.nanosec = 3, 500_000_000
    msg.points = [
        JointTrajectoryPoint(positions=[0.1, 0.2], velocities=[1.0, 2.0],
                             time_from_start=Duration(sec=0, nanosec=2_500_000)),
        JointTrajectoryPoint(positions=[0.3, 0.4], accelerations=[5.0, 6.0], effort=[7.0, 8.0],
                             time_from_start=Duration(sec=1, nanosec=0))]
    jtc = jtc_trajectory_from_msg(msg)
    assert jtc.joint_names == ('a', 'b') and jtc.stamp_s == 3.5
    first, second = jtc.points
    assert first.time_from_start_s == 0.0025 and second.time_from_start_s == 1.0
    np.testing.assert_array_equal(first.positions, [0.1, 0.2])
    np.testing.assert_array_equal(first.velocities, [1.0, 2.0])
    assert first.accelerations is None and first.effort is None
    assert second.velocities is None
    np.testing.assert_array_equal(second.positions, [0.3, 0.4])
    np.testing.assert_array_equal(second.accelerations, [5.0, 6.0])
    np.testing.assert_array_equal(second.effort, [7.0, 8.0])
    assert first.positions.dtype == float


@pytest.mark.parametrize('stamp_s, sec, nanosec', [(12.25, 12, 250_000_000), (0.0, 0, 0)])
def test_window_bytes_deserialize_to_the_window(stamp_s, sec, nanosec):
    rng = np.random.default_rng(4)
    names = ['a', 'b', 'c']
    encoder = WindowEncoder(names, 4, 0.0025)
    q, qd, qdd = (rng.normal(size=(4, 3)) for _ in range(3))
    msg = deserialize_message(encoder.encode(stamp_s, q, qd, qdd), JointTrajectory)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (sec, nanosec)
    assert msg.header.frame_id == '' and list(msg.joint_names) == names
    assert [(p.time_from_start.sec, p.time_from_start.nanosec) for p in msg.points] == [
        (0, 0), (0, 2_500_000), (0, 5_000_000), (0, 7_500_000)]
    for k, point in enumerate(msg.points):
        assert list(point.positions) == q[k].tolist()
        assert list(point.velocities) == qd[k].tolist()
        assert list(point.accelerations) == qdd[k].tolist()
        assert list(point.effort) == []


def test_trajectory_positions_are_in_the_requested_order():
    positions = chunk_positions(5)
    msg = JointTrajectory(joint_names=['c', 'x', 'a', 'b'])
    msg.points = [JointTrajectoryPoint(positions=[row[2], 9.0, row[0], row[1]])
                  for row in positions]
    for data in (msg, serialize_message(msg)):
        np.testing.assert_array_equal(trajectory_positions(data, ['a', 'b', 'c']), positions)
        np.testing.assert_array_equal(trajectory_positions(data, ['c', 'x', 'a', 'b']),
                                      [[r[2], 9.0, r[0], r[1]] for r in positions])


@pytest.mark.parametrize('sec, nanosec, latency_s, unstamped, obs_time_s', [
    (0, 0, 0.2, True, 9.8),           # no stamp: observation = arrival - latency
    (0, 0, None, False, 0.0),         # no latency to assume: the zero stamp is taken
    (0, 5, 0.2, False, 5e-9),         # any stamp at all is the observation time
    (1, 0, 0.2, False, 1.0),
])
def test_only_a_zero_stamp_with_a_latency_is_unstamped(sec, nanosec, latency_s, unstamped,
                                                       obs_time_s):
    msg = trajectory(chunk_positions(), sec=sec, nanosec=nanosec)
    chunk, was_unstamped = chunk_from_joint_trajectory(msg, CONFIG, 10.0, latency_s)
    assert was_unstamped is unstamped
    assert chunk.obs_time_s == pytest.approx(obs_time_s, abs=1e-12)


def test_a_chunk_whose_first_action_is_late_is_shifted_by_its_time_from_start():
    msg = trajectory(chunk_positions(), sec=4, first_time_s=0.1)
    chunk, _ = chunk_from_joint_trajectory(serialize_message(msg), CONFIG, 10.0)
    assert chunk.obs_time_s == pytest.approx(4.1, abs=1e-9)


def test_plan_with_a_late_first_point_starts_at_that_point():
    positions = chunk_positions(6)
    msg = trajectory(positions, sec=2, first_time_s=0.5)
    start_s, dt, decoded = plan_from_joint_trajectory(serialize_message(msg), ['a', 'b', 'c'])
    assert start_s == pytest.approx(2.5, abs=1e-9)
    assert dt == pytest.approx(DT, abs=1e-9)
    np.testing.assert_array_equal(decoded, positions)


@pytest.mark.parametrize('times_s, positions, message', [
    ([0.0], [[0.0, 0.0, 0.0]], 'plan needs at least two points'),
    ([0.1, 0.1], [[0.0] * 3] * 2, 'plan points are not increasing in time'),
    ([0.0, 0.1], [[0.0] * 3, [np.nan, 0.0, 0.0]], 'plan has non-finite positions'),
    # Knots are followed dt = t1 - t0 apart: an uneven plan would be retimed silently.
    ([0.0, 0.1, 0.3], [[0.0] * 3] * 3,
     'plan points are not evenly spaced in time (steps 0.100000..0.200000 s)'),
    ([0.0, 0.1, 0.2, 0.15], [[0.0] * 3] * 4,
     'plan points are not evenly spaced in time (steps -0.050000..0.100000 s)'),
])
def test_bad_plans_say_what_is_wrong(times_s, positions, message):
    msg = JointTrajectory(joint_names=['a', 'b', 'c'])
    msg.points = [JointTrajectoryPoint(positions=row, time_from_start=seconds_to_duration(t))
                  for t, row in zip(times_s, positions)]
    with pytest.raises(ChunkShapeError) as raised:
        plan_from_joint_trajectory(msg, ['a', 'b', 'c'])
    assert str(raised.value) == message


def test_empty_trajectory_and_short_bytes_say_what_is_wrong():
    with pytest.raises(EmptyChunkError) as raised:
        trajectory_positions(JointTrajectory(joint_names=['a']), ['a'])
    assert str(raised.value) == 'trajectory has no points'
    for data, shown in ((b'', 'no data'), (b'\x00\x01\x00', '000100'),
                        (b'\x01\x07\x00\x00\x05', '01070000')):
        with pytest.raises(ChunkShapeError) as raised:
            trajectory_arrays(data)
        assert str(raised.value) == ('malformed serialized JointTrajectory: not a CDR '
                                     f'encapsulation: {shown}')
    msg = JointTrajectory(joint_names=['a', 'b', 'c'])
    msg.points = [JointTrajectoryPoint(positions=[0.0, 1.0])]
    with pytest.raises(ChunkShapeError) as raised:
        trajectory_arrays(msg)
    assert str(raised.value) == 'point 0 has 2 positions for 3 joint names'


def big_endian_trajectory(sec, nanosec, name):
    """Return a JointTrajectory without points in big-endian CDR (left to rclpy to decode)."""
    encoded = name.encode() + b'\x00'
    padding = b'\x00' * (-len(encoded) % 4)
    return (b'\x00\x00\x00\x00' + struct.pack('>iI', sec, nanosec) + struct.pack('>I', 1)
            + b'\x00\x00\x00\x00' + struct.pack('>I', 1) + struct.pack('>I', len(encoded))
            + encoded + padding + struct.pack('>I', 0))


def test_big_endian_bytes_are_decoded_by_rclpy():
    arrays = trajectory_arrays(big_endian_trajectory(7, 250, 'ab'))
    assert (arrays.stamp_sec, arrays.stamp_nanosec) == (7, 250)
    assert arrays.joint_names == ['ab'] and arrays.positions.shape == (0, 1)
    with pytest.raises(ChunkError) as raised:
        trajectory_arrays(big_endian_trajectory(7, 250, 'ab')[:14])
    detail = str(raised.value).removeprefix('malformed serialized JointTrajectory: ')
    assert detail and detail != str(raised.value) and detail != 'None'


def test_truncated_little_endian_bytes_give_the_reader_error():
    data = serialize_message(trajectory(chunk_positions(3)))
    with pytest.raises(ChunkError) as raised:
        trajectory_arrays(data[:7])
    detail = str(raised.value).removeprefix('malformed serialized JointTrajectory: ')
    assert detail and detail != str(raised.value) and detail != 'None'


# Survivors of the conversions.py run of 2026-12-18 (second session, 78 survivors): see
# docs/mutation_survivors_today.md for the ones these tests kill and the equivalent rest.

def test_negative_and_out_of_range_times_from_start_decode_like_the_messages():
    # Duration.sec is an int32 (a negative time_from_start borrows from sec) and nanosec a
    # uint32 on the wire: the one-struct reader must read them as rclpy does, whatever a
    # publisher puts there (4294967295 ns is out of the message's documented range, not of
    # its type).
    msg = trajectory(chunk_positions(4))
    for point, (sec, nanosec) in zip(msg.points, [(-2, 500_000_000), (-1, 0),
                                                  (0, 2**31), (1, 2**32 - 1)]):
        point.time_from_start = Duration(sec=sec, nanosec=nanosec)
    from_bytes = trajectory_arrays(serialize_message(msg))
    np.testing.assert_array_equal(from_bytes.times_from_start_s,
                                  trajectory_arrays(msg).times_from_start_s)
    np.testing.assert_allclose(from_bytes.times_from_start_s,
                               [-1.5, -1.0, 2.147483648, 5.294967295], rtol=0, atol=1e-9)


class _EmptyStringsAsLengthZero(conversions._CdrWriter):
    """Writes every '' as a CDR string of length 0 without terminator (rclpy reads '')."""

    def string(self, text):
        if text:
            super().string(text)
        else:
            self.uint32(0)


def test_an_empty_joint_name_of_length_zero_decodes_as_rclpy_reads_it(monkeypatch):
    # An extra joint named '' (ignored by the mapping) written without its terminator.
    monkeypatch.setattr(conversions, '_CdrWriter', _EmptyStringsAsLengthZero)
    names = ['c', '', 'a', 'b']
    positions = chunk_positions(5)
    data = conversions.chunk_to_serialized_trajectory(
        Chunk(positions[:, [2, 0, 0, 1]], 3.0, DT), names)
    assert list(deserialize_message(data, JointTrajectory).joint_names) == names
    assert trajectory_arrays(data).joint_names == names
    np.testing.assert_array_equal(trajectory_positions(data, ['a', 'b', 'c']), positions)


def test_bytes_cut_right_after_a_whole_string_do_not_blame_the_string():
    # frame_id and the last joint name are complete: what is missing is the count after them.
    data = conversions.chunk_to_serialized_trajectory(
        Chunk(chunk_positions(3), 1.0, DT), ['a', 'b', 'c'])
    frame_id_end = 4 + 8 + 4 + 1                     # header, stamp, length 1, terminator
    last_name_end = data.index(b'c\x00') + 2
    for cut in (frame_id_end, last_name_end):
        with pytest.raises(ChunkShapeError) as raised:
            trajectory_arrays(data[:cut])
        assert str(raised.value).startswith('malformed serialized JointTrajectory: ')
        assert 'string of' not in str(raised.value)


@pytest.mark.parametrize('field', ['joint names', 'points'])
def test_a_count_beyond_the_bytes_is_rejected_with_the_count_and_the_size(field):
    msg = trajectory(chunk_positions(2))
    data = bytearray(serialize_message(msg))
    names_offset = 4 + 8 + 8      # header, stamp, frame_id '' (length 1, terminator, pad 3)
    assert struct.unpack_from('<I', data, names_offset) == (3,)
    points_offset = names_offset + 4 + 3 * 8          # three names of one letter, padded
    assert struct.unpack_from('<I', data, points_offset) == (2,)
    struct.pack_into('<I', data, names_offset if field == 'joint names' else points_offset,
                     2**32 - 1)
    with pytest.raises(ChunkShapeError) as raised:
        trajectory_arrays(bytes(data))
    assert str(raised.value) == ('malformed serialized JointTrajectory: '
                                 f'4294967295 {field} in {len(data)} bytes')


def test_points_that_all_have_the_wrong_number_of_positions_are_rejected_by_name():
    # Every point alike (so the one-struct reader sees one shape), none matching the names.
    msg = JointTrajectory(joint_names=['a', 'b', 'c'])
    msg.points = [JointTrajectoryPoint(positions=[0.1 * k, 0.2],
                                       time_from_start=seconds_to_duration(k * DT))
                  for k in range(4)]
    with pytest.raises(ChunkShapeError) as raised:
        trajectory_arrays(serialize_message(msg))
    assert str(raised.value) == 'point 0 has 2 positions for 3 joint names'


def test_points_exactly_filling_the_bytes_are_read_at_once(monkeypatch):
    # The writer's own output has no trailing padding; with these names no point has padding
    # either, so the bytes are exactly the points' minimum size: still one shape, one struct.
    names = ['abcde', 'c', 'de']
    positions = chunk_positions(6)
    data = conversions.chunk_to_serialized_trajectory(Chunk(positions, 2.0, DT),
                                                      names)
    # After the last name (length 3, 'de', terminator), its pad byte and the point count.
    points_offset = data.index(b'\x03\x00\x00\x00de\x00') + 7 + 1 + 4
    assert len(data) - points_offset == 6 * (24 + 8 * 3)

    def point_by_point_not_used(*args):
        raise AssertionError('points of one shape went through the point-by-point reader')

    monkeypatch.setattr(conversions, '_points_one_by_one', point_by_point_not_used)
    arrays = trajectory_arrays(data)
    np.testing.assert_array_equal(arrays.positions, positions)
    np.testing.assert_allclose(arrays.times_from_start_s, np.arange(6) * DT, rtol=0,
                               atol=1e-9)


def test_two_points_claimed_where_the_bytes_hold_one_are_not_laid_out(monkeypatch):
    msg = JointTrajectory(joint_names=['a', 'b', 'c'])
    msg.points = [JointTrajectoryPoint(positions=[0.1, 0.2, 0.3])]
    data = bytearray(serialize_message(msg))
    points_offset = 4 + 8 + 8 + 4 + 3 * 8
    assert struct.unpack_from('<I', data, points_offset) == (1,)
    struct.pack_into('<I', data, points_offset, 2)

    def not_laid_out(*args):
        raise AssertionError('a point count the bytes cannot hold was laid out')

    monkeypatch.setattr(conversions, '_lay_out_points', not_laid_out)
    with pytest.raises(ChunkError):
        trajectory_arrays(bytes(data))


@pytest.mark.parametrize('header', [conversions.CDR_LITTLE_ENDIAN_HEADER, b'\x00\x00\x00\x00'])
def test_an_encapsulation_header_alone_is_a_cut_message_not_a_wrong_encapsulation(header):
    # Four bytes are a whole encapsulation header (CDR little or big endian): what is wrong is
    # the missing payload, which the reader (or rclpy) reports.
    with pytest.raises(ChunkShapeError) as raised:
        trajectory_arrays(header)
    assert str(raised.value).startswith('malformed serialized JointTrajectory: ')
    assert 'not a CDR encapsulation' not in str(raised.value)


def test_a_plan_encoded_without_a_frame_id_has_an_empty_frame_id():
    encoded = conversions.PlanEncoder().encode(1.5, DT, chunk_positions(8), 3, ['a', 'b', 'c'])
    assert deserialize_message(encoded, JointTrajectory).header.frame_id == ''


@pytest.mark.parametrize('times_us, even', [
    ([0, 33_333, 66_667, 100_000, 133_333], True),      # 1/30 s rounded to whole us
    ([0, 33_333, 66_666, 99_999, 133_341.5], True),     # one step 9.5 us long
    ([0, 33_333, 66_666, 99_999, 133_342.5], False),    # one step 10.5 us long
])
def test_plan_spacing_tolerance_is_the_chunks_ten_microseconds(times_us, even):
    # A publisher rounding times to microseconds sends an even plan; like the chunk
    # validation (TIME_TOLERANCE_S * 10), the plan allows 10 us of unevenness.
    msg = JointTrajectory(joint_names=['a', 'b', 'c'])
    msg.points = [JointTrajectoryPoint(positions=[0.0, 0.1, 0.2],
                                       time_from_start=Duration(sec=0, nanosec=int(t * 1000)))
                  for t in times_us]
    if even:
        _, dt, positions = plan_from_joint_trajectory(msg, ['a', 'b', 'c'])
        assert dt == pytest.approx(0.033333, abs=1e-12) and positions.shape == (5, 3)
    else:
        with pytest.raises(ChunkShapeError, match='not evenly spaced'):
            plan_from_joint_trajectory(msg, ['a', 'b', 'c'])
