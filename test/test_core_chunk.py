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
