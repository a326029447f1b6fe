"""Chunk validation into the one internal representation, with a specific error per fault."""

from lipo_ros.core import chunk as chunk_module
from lipo_ros.core.chunk import map_joint_names, validate_chunk
from lipo_ros.core.config import LipoConfig
import numpy as np
import pytest

CONFIG = LipoConfig(joint_names=('a', 'b'), position_lower_rad=(-1.0, -1.0),
                    position_upper_rad=(1.0, 1.0))
DT = CONFIG.action_period_s


def good(steps=50):
    return np.zeros((steps, 2)) + np.linspace(0, 0.5, steps)[:, None]


def test_valid_chunk_is_read_only_and_keeps_values():
    chunk = validate_chunk(good(), 3.0, CONFIG, DT * np.arange(50))
    assert chunk.num_steps == 50 and chunk.obs_time_s == 3.0 and chunk.dt_s == DT
    np.testing.assert_array_equal(chunk.positions, good())
    with pytest.raises(ValueError):
        chunk.positions[0, 0] = 1.0


@pytest.mark.parametrize('positions, times, error', [
    (np.zeros((0, 2)), None, chunk_module.EmptyChunkError),
    (np.zeros((50, 3)), None, chunk_module.ChunkShapeError),
    (np.zeros(50), None, chunk_module.ChunkShapeError),
    ([['x', 'y']] * 50, None, chunk_module.ChunkShapeError),
    (np.zeros((11, 2)), None, chunk_module.ChunkLengthError),
    (np.where(np.arange(100).reshape(50, 2) == 7, np.nan, 0.0), None,
     chunk_module.NonFiniteChunkError),
    (np.full((50, 2), np.inf), None, chunk_module.NonFiniteChunkError),
    (good(), DT * np.arange(50)[::-1], chunk_module.ChunkTimingError),
    (good(), DT * np.arange(50) ** 1.01, chunk_module.ChunkTimingError),
    (good(), 0.05 * np.arange(50), chunk_module.ChunkTimingError),
    (good(), DT * np.arange(49), chunk_module.ChunkTimingError),
    (good() + 1.5, None, chunk_module.JointLimitError),
])
def test_each_fault_has_its_own_error(positions, times, error):
    with pytest.raises(error) as raised:
        validate_chunk(positions, 1.0, CONFIG, times)
    assert raised.value.reason == error.reason
    assert isinstance(raised.value, ValueError)


def test_reasons_are_distinct():
    reasons = [cls.reason for cls in vars(chunk_module).values()
               if isinstance(cls, type) and issubclass(cls, chunk_module.ChunkError)]
    assert len(reasons) == len(set(reasons)) >= 12


def test_targets_just_beyond_limits_are_clamped():
    positions = good()
    positions[10, 0] = 1.0 + CONFIG.limit_tolerance_rad / 2
    chunk = validate_chunk(positions, 0.0, CONFIG)
    assert chunk.positions[10, 0] == 1.0


def test_first_time_from_start_offsets_the_observation():
    chunk = validate_chunk(good(), 2.0, CONFIG, 0.1 + DT * np.arange(50))
    assert chunk.obs_time_s == pytest.approx(2.1, abs=1e-12)


def test_non_finite_observation_time():
    with pytest.raises(chunk_module.ChunkTimingError):
        validate_chunk(good(), float('nan'), CONFIG)


@pytest.mark.parametrize('bad', [float('nan'), float('inf')])
@pytest.mark.parametrize('where', [0, 7])
def test_non_finite_time_from_start(bad, where):
    # A NaN offset used to pass every timing comparison and give the chunk a NaN stamp.
    times = DT * np.arange(50)
    times[where] = bad
    with pytest.raises(chunk_module.ChunkTimingError, match='not finite'):
        validate_chunk(good(), 1.0, CONFIG, times)


def test_joint_name_mapping():
    np.testing.assert_array_equal(map_joint_names(['x', 'b', 'a'], ['a', 'b']), [2, 1])
    with pytest.raises(chunk_module.JointNameError, match='missing'):
        map_joint_names(['a'], ['a', 'b'])
    with pytest.raises(chunk_module.JointNameError, match='duplicate'):
        map_joint_names(['a', 'a', 'b'], ['a', 'b'])


# The messages go to the log the user reads when a chunk is dropped: each names the fault and
# the numbers behind it, exactly (a mangled or empty message is a defect too).
NAN_IN_ROWS_3_AND_12 = np.where(np.isin(np.arange(100).reshape(50, 2), (7, 24)), np.nan, 0.0)
NAN_IN_TWELVE_ROWS = np.where(np.arange(100).reshape(50, 2) % 8 == 1, np.nan, 0.0)
REPEATED_STAMP = np.concatenate([[0.0], DT * np.arange(49)])


@pytest.mark.parametrize('positions, obs_time_s, times, message', [
    (np.zeros((0, 2)), 1.0, None, 'chunk has no actions'),
    ([['x', 'y']] * 50, 1.0, None,
     "positions are not numeric: could not convert string to float: 'x'"),
    (np.zeros((50, 3)), 1.0, None, 'expected shape (H, 2), got (50, 3)'),
    (np.zeros((11, 2)), 1.0, None, '11 actions, need at least 12 (blend_end_steps + 2)'),
    (np.zeros((2001, 2)), 1.0, None, '2001 actions, more than 2000'),
    (NAN_IN_ROWS_3_AND_12, 1.0, None, 'NaN or inf in actions [3, 12]'),
    (NAN_IN_TWELVE_ROWS, 1.0, None,
     'NaN or inf in actions [0, 4, 8, 12, 16, 20, 24, 28, 32, 36]'),
    (good(), float('inf'), None, 'observation time is not finite: inf'),
    (good(), 1.0, DT * np.arange(49), '49 time_from_start values for 50 actions'),
    (good(), 1.0, np.full(50, np.nan), 'time_from_start is not finite'),
    (good(), 1.0, REPEATED_STAMP, 'time_from_start is not strictly increasing'),
    (good(), 1.0, DT * np.arange(50) + np.where(np.arange(50) == 49, 0.001, 0.0),
     'time_from_start is not uniform (steps 0.033333..0.034333 s)'),
    (good(), 1.0, 0.05 * np.arange(50), 'chunk dt 0.050000 s differs from '
     'action_period_s 0.033333 s'),
    (np.where(np.arange(100).reshape(50, 2) == 41, 1.5, 0.0), 1.0, None,
     "targets beyond joint limits for ['b']"),
])
def test_each_rejection_says_what_is_wrong(positions, obs_time_s, times, message):
    with pytest.raises(chunk_module.ChunkError) as raised:
        validate_chunk(positions, obs_time_s, CONFIG, times)
    assert str(raised.value) == message


def test_duplicate_joint_names_are_named_once_each():
    with pytest.raises(chunk_module.JointNameError) as raised:
        map_joint_names(['a', 'b', 'a', 'c'], ['a', 'b'])
    assert str(raised.value) == "duplicate joint names ['a']"


def test_chunk_lengths_at_both_bounds_are_accepted():
    shortest = CONFIG.blend_end_steps + 2
    assert validate_chunk(good(shortest), 1.0, CONFIG).num_steps == shortest
    longest = chunk_module.MAX_CHUNK_STEPS
    assert validate_chunk(np.zeros((longest, 2)), 1.0, CONFIG).num_steps == longest


@pytest.mark.filterwarnings('ignore:overflow encountered in reduce')
def test_huge_finite_targets_are_not_called_non_finite():
    # Their sum overflows to inf; the element check must clear them (no limits configured)
    # and leave them to the plausibility bound, which names the real problem.
    config = LipoConfig(joint_names=('a', 'b'))
    with pytest.raises(chunk_module.ImplausibleChunkError, match='max_abs_position_rad'):
        validate_chunk(np.full((50, 2), 1e308), 1.0, config)


def test_the_plausibility_error_names_only_the_joints_beyond_the_bound():
    config = LipoConfig(joint_names=('a', 'b'))
    positions = np.zeros((50, 2))
    positions[10] = (config.max_abs_position_rad * 2.0, config.max_abs_position_rad)
    with pytest.raises(chunk_module.ImplausibleChunkError, match=r"on \['a'\] exceeds"):
        validate_chunk(positions, 1.0, config)


def test_time_from_start_within_the_tolerance_is_accepted():
    # Publishers round stamps to nanoseconds, and some to microseconds: a few microseconds
    # of unevenness (here +-2 us) or of dt error (5 us) is not a timing fault.
    jitter = 2e-6 * (-1.0) ** np.arange(50)
    chunk = validate_chunk(good(), 1.0, CONFIG, DT * np.arange(50) + jitter)
    assert chunk.obs_time_s == pytest.approx(1.0 + 2e-6, abs=1e-12)
    validate_chunk(good(), 1.0, CONFIG, (DT + 5e-6) * np.arange(50))


def test_time_from_start_just_beyond_the_tolerance_is_rejected():
    # 10.5 us of unevenness in one step, and 10.5 us of dt error: both beyond the 10 us allowed.
    uneven = DT * np.arange(50)
    uneven[-1] += 10.5e-6
    with pytest.raises(chunk_module.ChunkTimingError, match='not uniform'):
        validate_chunk(good(), 1.0, CONFIG, uneven)
    with pytest.raises(chunk_module.ChunkTimingError, match='differs from'):
        validate_chunk(good(), 1.0, CONFIG, (DT + 10.5e-6) * np.arange(50))


def test_targets_within_the_tolerance_of_either_limit_are_clamped_to_it():
    tolerance = CONFIG.limit_tolerance_rad
    positions = good()
    positions[5, 0] = -1.0 - tolerance
    positions[6, 1] = 1.0 + tolerance
    positions[7, 0] = -1.0 + tolerance / 2
    chunk = validate_chunk(positions, 0.0, CONFIG)
    assert chunk.positions[5, 0] == -1.0 and chunk.positions[6, 1] == 1.0
    assert chunk.positions[7, 0] == -1.0 + tolerance / 2
