"""Action chunks: validation of raw policy output into one internal representation."""

from dataclasses import dataclass
import math
from typing import Optional, Sequence

import numpy as np

from .config import LipoConfig

# A chunk this long (about a minute at 30 Hz) is a malformed message, not a policy output.
MAX_CHUNK_STEPS = 2000
# time_from_start is carried in nanoseconds; a microsecond covers rounding in any publisher.
TIME_TOLERANCE_S = 1e-6


class ChunkError(ValueError):
    """A chunk was rejected; ``reason`` is a short stable key used for counters and logs."""

    reason = 'invalid'


class EmptyChunkError(ChunkError):
    """The chunk has no actions."""

    reason = 'empty'


class ChunkShapeError(ChunkError):
    """The chunk is not an H x J array for the configured joints."""

    reason = 'wrong_shape'


class ChunkLengthError(ChunkError):
    """The chunk is too short for the blend zone (or absurdly long)."""

    reason = 'too_short'


class NonFiniteChunkError(ChunkError):
    """The chunk contains NaN or inf."""

    reason = 'non_finite'


class ChunkTimingError(ChunkError):
    """time_from_start is non-monotonic, non-uniform, or its dt is not the configured one."""

    reason = 'bad_timing'


class JointNameError(ChunkError):
    """Joint names are missing, duplicated or unknown."""

    reason = 'joint_names'


class JointLimitError(ChunkError):
    """Targets lie beyond the configured joint limits (more than the tolerance)."""

    reason = 'beyond_limits'


class ImplausibleChunkError(ChunkError):
    """A target exceeds max_abs_position_rad: not a joint angle (wrong units, garbage)."""

    reason = 'implausible_position'


class RampTooFarError(ChunkError):
    """At rest, the chunk starts farther from the arm than a ramp may go."""

    reason = 'ramp_too_far'


class RampTooLongError(ChunkError):
    """At rest, the rate-bounded ramp to the chunk would take longer than allowed."""

    reason = 'ramp_too_long'


class StaleChunkError(ChunkError):
    """The chunk is older than the running plan, or arrived too late to be used."""

    reason = 'stale'


class FutureChunkError(ChunkError):
    """The chunk's observation stamp lies in the future beyond the tolerance."""

    reason = 'future_stamp'


class OutOfOrderChunkError(ChunkError):
    """The chunk's observation is not newer than the last accepted chunk's."""

    reason = 'out_of_order'


class ChunkJumpError(ChunkError):
    """The chunk's first usable action is farther than the jump limit from the plan."""

    reason = 'jump_too_large'


class HoldingError(ChunkError):
    """The operator put the smoother on hold; chunks are ignored until resume."""

    reason = 'holding'


@dataclass(frozen=True)
class Chunk:
    """A validated chunk: action k (row k of ``positions``) is the target at obs + k*dt."""

    positions: np.ndarray
    obs_time_s: float
    dt_s: float

    @property
    def num_steps(self) -> int:
        """Return the number of actions H."""
        return self.positions.shape[0]


def map_joint_names(names: Sequence[str], configured: Sequence[str]) -> np.ndarray:
    """
    Return, for each configured joint, its column in a message with ``names``.

    Extra joints in the message are ignored; missing or duplicated names raise JointNameError.
    """
    names = list(names)
    if len(set(names)) != len(names):
        duplicates = sorted({n for n in names if names.count(n) > 1})
        raise JointNameError(f'duplicate joint names {duplicates}')
    index = {n: i for i, n in enumerate(names)}
    missing = [n for n in configured if n not in index]
    if missing:
        raise JointNameError(f'missing joints {missing} (got {names})')
    return np.array([index[n] for n in configured], dtype=int)


def validate_chunk(positions, obs_time_s: float, config: LipoConfig,
                   time_from_start_s: Optional[Sequence[float]] = None) -> Chunk:
    """
    Check raw chunk data against the configuration and return a Chunk.

    ``positions`` must already be in the configured joint order (see map_joint_names).
    ``time_from_start_s``, when the message carries it, must be k * action_period_s.
    Targets beyond the joint limits by at most ``limit_tolerance_rad`` are clamped.
    """
    try:
        array = np.array(positions, dtype=float)
    except (TypeError, ValueError) as error:
        raise ChunkShapeError(f'positions are not numeric: {error}') from None
    if array.size == 0:
        raise EmptyChunkError('chunk has no actions')
    if array.ndim != 2 or array.shape[1] != config.num_joints:
        raise ChunkShapeError(f'expected shape (H, {config.num_joints}), got {array.shape}')
    steps = array.shape[0]
    min_steps = config.blend_end_steps + 2
    if steps < min_steps:
        raise ChunkLengthError(f'{steps} actions, need at least {min_steps} '
                               f'(blend_end_steps + 2)')
    if steps > MAX_CHUNK_STEPS:
        raise ChunkLengthError(f'{steps} actions, more than {MAX_CHUNK_STEPS}')
    # The sum is finite when every element is (short of overflowing near 1e308, which the
    # element check then clears): one reduction instead of two on every chunk.
    if not math.isfinite(float(array.sum())) and not np.all(np.isfinite(array)):
        bad_rows = np.unique(np.nonzero(~np.isfinite(array))[0])
        raise NonFiniteChunkError(f'NaN or inf in actions {bad_rows[:10].tolist()}')
    largest = float(np.max(np.abs(array)))
    if largest > config.max_abs_position_rad:
        joints = [config.joint_names[j] for j in np.unique(
            np.nonzero(np.abs(array) > config.max_abs_position_rad)[1])]
        raise ImplausibleChunkError(
            f'target {largest:.4g} rad on {joints} exceeds max_abs_position_rad '
            f'{config.max_abs_position_rad:g}: not a joint angle in rad (degrees? garbage?)')
    if not isinstance(obs_time_s, (int, float, np.floating)) or not math.isfinite(obs_time_s):
        raise ChunkTimingError(f'observation time is not finite: {obs_time_s!r}')

    dt = config.action_period_s
    if time_from_start_s is not None:
        offsets = np.asarray(time_from_start_s, dtype=float)
        if offsets.shape != (steps,):
            raise ChunkTimingError(f'{offsets.size} time_from_start values for {steps} actions')
        if not math.isfinite(float(offsets.sum())):
            raise ChunkTimingError('time_from_start is not finite')
        steps_dt = np.diff(offsets)
        shortest, longest = float(steps_dt.min()), float(steps_dt.max())
        if shortest <= 0:
            raise ChunkTimingError('time_from_start is not strictly increasing')
        if longest - shortest > TIME_TOLERANCE_S * 10:
            raise ChunkTimingError(
                f'time_from_start is not uniform (steps {shortest:.6f}..{longest:.6f} s)')
        mean_dt = float(offsets[-1] - offsets[0]) / (steps - 1)
        if abs(mean_dt - dt) > TIME_TOLERANCE_S * 10:
            raise ChunkTimingError(f'chunk dt {mean_dt:.6f} s differs from '
                                   f'action_period_s {dt:.6f} s')
        # A chunk whose first action is not at its observation time is shifted, not rejected:
        # action k is the target for obs_time + time_from_start[k].
        obs_time_s = float(obs_time_s) + float(offsets[0])

    if config.has_position_limits:
        lower = config.array('position_lower_rad')
        upper = config.array('position_upper_rad')
        tolerance = config.limit_tolerance_rad
        beyond = (array < lower - tolerance) | (array > upper + tolerance)
        if np.any(beyond):
            joints = [config.joint_names[j] for j in np.unique(np.nonzero(beyond)[1])]
            raise JointLimitError(f'targets beyond joint limits for {joints}')
        array = np.clip(array, lower, upper)

    array.setflags(write=False)
    return Chunk(positions=array, obs_time_s=float(obs_time_s), dt_s=dt)
