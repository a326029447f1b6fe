"""
Synthetic task motions and a synthetic learned policy, for tests, benchmarks and the demo.

Nothing here touches ROS; it needs numpy only (plus the core's quintic coefficients). Three
pieces, each seeded with ``np.random.default_rng`` so a seed reproduces a stream exactly:

1. **Task motions** (:class:`TaskMotion`): smooth joint-space trajectories built from
   waypoints with quintic segments (C2: position, velocity and acceleration are continuous,
   jerk is piecewise smooth). :func:`pick_and_place`, :func:`throw` and :func:`reach` append the
   usual manipulation phases to a :class:`MotionBuilder`; :func:`task_stream` strings random
   ones together after a start-up hold, always with at least one throw. The throw is the hard
   case of the LiPo paper: a wind-up, a fast swing that reaches its peak velocity at release
   (about 3-5 rad/s on the shoulder, elbow and wrist pitch), a follow-through that brakes in
   0.3 s, and a slow return.

2. **The policy** (:class:`SyntheticPolicy`): asked at observation time ``t_obs`` it returns an
   H x J chunk whose action k is the target for ``t_obs + k * dt``: the true motion from the
   task phase on, corrupted the way a learned policy's chunks are (see :class:`PolicyErrors`
   for the defaults and the reasons behind them):

   * a per-chunk bias: one constant offset per joint for the whole chunk. It is read from a
     random process indexed by the task phase (Ornstein-Uhlenbeck, correlation time 0.2 s),
     so chunks inferred a few frames apart see nearly the same observation and share most of
     their error, while chunks 0.8 s apart (one LiPo cycle) get practically independent ones.
     That keeps the error model the same whatever rate a method queries the policy at;
   * a per-chunk drift: a constant velocity error from a process of the same kind, so the
     error grows along the chunk as open-loop predictions do;
   * mode switches: episodes (Poisson in the task phase) during which an inference follows a
     different but plausible variant of the motion, either time-shifted (the policy hesitates
     or anticipates) or offset on a few joints (another grasp). Each inference inside an
     episode takes the variant with probability ``mode_probability`` (sampling policies flip
     between modes; a deterministic policy would be 1.0) and keeps it for its whole chunk;
   * per-action white noise.

   The optional gripper-like last column (``gripper=True``) carries open/close commands that
   are passed through unsmoothed by LiPo: it gets the time shift of a mode and the noise, but
   no bias, drift or offset.

3. **Latency and the closed loop** (:class:`LatencyModel`, :class:`ClosedLoopPolicySource`):
   inference latency is lognormal (median 0.1 s, log-sd 0.3, so p99 about 0.2 s), with rare
   spikes (1 %, x3: a GC pause or a busy GPU) and a slow first inference (0.7 s: warm-up,
   as reported for LeRobot's async inference). The source answers each request after a
   sampled latency with a chunk observed at the request time, which is what the offline
   runner's closed loop needs (``on_request(t)`` / ``arrivals_until(t)``).

Every random draw of one inference comes from a generator seeded by (seed, request time), so
two methods that ask at the same time get the same chunk and the same latency; the
phase-indexed processes (bias, drift, mode episodes) are drawn once from the seed.
"""

from dataclasses import dataclass, field
import math
from typing import List, Optional, Sequence, Tuple

from lipo_ros.core.spline import quintic_hermite_coefficients
import numpy as np

DEFAULT_NUM_JOINTS = 7
DEFAULT_HORIZON_STEPS = 50
DEFAULT_ACTION_PERIOD_S = 1.0 / 30.0
GRIPPER_OPEN_RAD = 0.0
GRIPPER_CLOSED_RAD = 0.8
# The random processes are tabulated on this grid (far finer than any query spacing that
# matters: 30 Hz inference) and interpolated linearly in between.
_PROCESS_GRID_S = 1.0 / 240.0
# Arrivals this close after a query time count as due (float sums of simulated tick periods).
TIME_TOLERANCE_S = 1e-9
# Request times are rounded to this resolution for the per-inference seed, so float noise in a
# simulated clock cannot change a chunk.
_SEED_TIME_RESOLUTION_S = 1e-6


# --------------------------------------------------------------------------------- motions
def joint_names(num_joints: int = DEFAULT_NUM_JOINTS, gripper: bool = False) -> List[str]:
    """Return the names ``joint1..jointJ`` (plus ``gripper``) used by the synthetic streams."""
    names = [f'joint{i + 1}' for i in range(int(num_joints))]
    return names + ['gripper'] if gripper else names


def home_position(num_joints: int = DEFAULT_NUM_JOINTS) -> np.ndarray:
    """Return a plausible arm-up home configuration (rad) for a 6- or 7-joint arm."""
    _check_num_joints(num_joints)
    shoulder, elbow, wrist = swing_joints(num_joints)
    home = np.zeros(num_joints)
    home[shoulder] = -0.3
    home[elbow] = -1.5
    home[wrist] = 1.2
    return home


def swing_joints(num_joints: int) -> Tuple[int, int, int]:
    """Return the (shoulder pitch, elbow, wrist pitch) joint indices a throw swings."""
    _check_num_joints(num_joints)
    return 1, num_joints // 2, num_joints - 2


def _check_num_joints(num_joints: int) -> None:
    if int(num_joints) != num_joints or num_joints < 4:
        raise ValueError(f'num_joints must be an integer >= 4 (a throw needs a shoulder, '
                         f'elbow and wrist), got {num_joints}')


@dataclass(frozen=True)
class Waypoint:
    """A state the motion passes: position and velocity at a time, acceleration zero."""

    time_s: float
    position: np.ndarray
    velocity: np.ndarray


class TaskMotion:
    """
    A C2 joint trajectory through waypoints: one quintic per pair, held at both ends.

    Waypoints carry position and velocity; acceleration is zero at every waypoint, which makes
    the motion C2 whatever the velocities. The first and last waypoints must be at rest.
    """

    def __init__(self, waypoints: Sequence[Waypoint]):
        """Build the segments; raises ValueError for fewer than two or unordered waypoints."""
        if len(waypoints) < 2:
            raise ValueError('a motion needs at least two waypoints')
        times = np.array([w.time_s for w in waypoints], dtype=float)
        if np.any(np.diff(times) <= 0):
            raise ValueError('waypoint times must be strictly increasing')
        positions = np.array([w.position for w in waypoints], dtype=float)
        velocities = np.array([w.velocity for w in waypoints], dtype=float)
        if np.any(velocities[0] != 0) or np.any(velocities[-1] != 0):
            raise ValueError('a motion must start and end at rest')
        zeros = np.zeros_like(positions[1:])
        self._times = times
        self._durations = np.diff(times)
        self._coefficients = quintic_hermite_coefficients(
            self._durations, positions[:-1], velocities[:-1], zeros, positions[1:],
            velocities[1:], zeros)
        self._first_position = positions[0].copy()
        self._last_position = positions[-1].copy()
        self.waypoints = tuple(waypoints)

    @property
    def num_joints(self) -> int:
        """Return the number of columns (arm joints, plus the gripper when present)."""
        return self._first_position.shape[0]

    @property
    def start_time_s(self) -> float:
        """Time of the first waypoint (the motion holds its start before)."""
        return float(self._times[0])

    @property
    def duration_s(self) -> float:
        """Time of the last waypoint (the motion holds its end after)."""
        return float(self._times[-1])

    def evaluate(self, times, derivatives: int = 3) -> Tuple[np.ndarray, ...]:
        """
        Return position and its first ``derivatives`` time derivatives at each time.

        ``times`` is any array of K times; the result is a tuple of ``derivatives + 1`` arrays
        of shape (K, J): position, velocity, acceleration, jerk (rad, rad/s, rad/s^2, rad/s^3).
        """
        times = np.asarray(times, dtype=float).reshape(-1)
        index = np.clip(np.searchsorted(self._times, times, side='right') - 1, 0,
                        self._durations.size - 1)
        duration = self._durations[index]
        s = np.clip((times - self._times[index]) / duration, 0.0, 1.0)
        coefficients = self._coefficients[index]                     # (K, 6, J)
        results = []
        powers = np.arange(6)
        for order in range(derivatives + 1):
            # d^order/dt^order of sum_k b_k s^k, with ds/dt = 1 / duration.
            factor = np.ones(6)
            for n in range(order):
                factor = factor * np.maximum(powers - n, 0)
            exponent = np.maximum(powers - order, 0)
            basis = factor * s[:, None] ** exponent / duration[:, None] ** order
            results.append(np.einsum('kc,kcj->kj', basis, coefficients))
        before, after = times < self._times[0], times > self._times[-1]
        results[0][before] = self._first_position
        results[0][after] = self._last_position
        for derivative in results[1:]:
            derivative[before | after] = 0.0
        return tuple(results)

    def positions(self, times) -> np.ndarray:
        """Return the (K, J) positions at the given times."""
        return self.evaluate(times, derivatives=0)[0]


class MotionBuilder:
    """Append holds and moves to a motion, then ``build()`` it into a :class:`TaskMotion`."""

    def __init__(self, start_position, start_time_s: float = 0.0):
        """Start at rest at ``start_position`` (J,) at ``start_time_s``."""
        start = np.array(start_position, dtype=float).reshape(-1)
        self._waypoints = [Waypoint(float(start_time_s), start, np.zeros_like(start))]

    @property
    def time_s(self) -> float:
        """Time of the last waypoint so far."""
        return self._waypoints[-1].time_s

    @property
    def position(self) -> np.ndarray:
        """Position of the last waypoint so far (a copy)."""
        return self._waypoints[-1].position.copy()

    @property
    def velocity(self) -> np.ndarray:
        """Velocity of the last waypoint so far (a copy)."""
        return self._waypoints[-1].velocity.copy()

    def hold(self, duration_s: float) -> 'MotionBuilder':
        """Stay at the current position for ``duration_s``; the motion must be at rest."""
        if np.any(self._waypoints[-1].velocity != 0):
            raise ValueError('hold needs the motion at rest')
        return self.move_to(self.position, duration_s)

    def move_to(self, position, duration_s: float, end_velocity=None) -> 'MotionBuilder':
        """Move to ``position`` in ``duration_s``, arriving with ``end_velocity`` (default 0)."""
        position = np.array(position, dtype=float).reshape(-1)
        if duration_s <= 0:
            raise ValueError(f'duration_s must be > 0, got {duration_s}')
        velocity = (np.zeros_like(position) if end_velocity is None
                    else np.array(end_velocity, dtype=float).reshape(-1))
        self._waypoints.append(Waypoint(self.time_s + float(duration_s), position, velocity))
        return self

    def set_column(self, column: int, value: float, duration_s: float) -> 'MotionBuilder':
        """Move one column (e.g. the gripper) to ``value`` in ``duration_s``, others held."""
        target = self.position
        target[column] = value
        return self.move_to(target, duration_s)

    def build(self) -> TaskMotion:
        """Return the motion through the waypoints added so far."""
        return TaskMotion(self._waypoints)


def _arm(position: np.ndarray, num_joints: int) -> np.ndarray:
    """Return the arm joints of a row (the gripper column, if any, is the last one)."""
    return position[:num_joints]


def _with_arm(builder: MotionBuilder, arm: np.ndarray) -> np.ndarray:
    """Return the builder's current row with the arm joints replaced (the gripper kept)."""
    row = builder.position
    row[:arm.shape[0]] = arm
    return row


def reach(builder: MotionBuilder, rng: np.random.Generator, num_joints: int,
          amplitude_rad: float = 0.5) -> MotionBuilder:
    """Append a smooth point-to-point move to a random pose near home, and a short pause."""
    home = home_position(num_joints)
    target = home + rng.uniform(-amplitude_rad, amplitude_rad, num_joints)
    distance = float(np.max(np.abs(target - _arm(builder.position, num_joints))))
    # A human-demonstrated reach: about 0.6 rad/s mean speed, never shorter than 0.8 s.
    builder.move_to(_with_arm(builder, target), max(0.8, distance / 0.6))
    return builder.hold(rng.uniform(0.2, 0.5))


def pick_and_place(builder: MotionBuilder, rng: np.random.Generator, num_joints: int,
                   gripper_column: Optional[int] = None, place: bool = True) -> MotionBuilder:
    """
    Append reach, descend, grasp, lift (and, with ``place``, move, descend, release, lift).

    The descent bends shoulder and elbow by about 0.12-0.25 rad: a few centimetres at the
    gripper. The gripper column, when given, closes in 0.3 s while the arm holds.
    """
    shoulder, elbow, wrist = swing_joints(num_joints)
    descend = np.zeros(num_joints)
    descend[shoulder] = rng.uniform(0.12, 0.2)
    descend[elbow] = rng.uniform(0.15, 0.25)
    descend[wrist] = -0.5 * descend[elbow]

    def grasp_or_release(value: float):
        reach(builder, rng, num_joints)
        above = _arm(builder.position, num_joints)
        builder.move_to(_with_arm(builder, above + descend), rng.uniform(0.6, 0.9))
        builder.hold(0.15)
        if gripper_column is not None:
            builder.set_column(gripper_column, value, 0.3)
        else:
            builder.hold(0.3)
        builder.hold(0.1)
        builder.move_to(_with_arm(builder, above), rng.uniform(0.6, 0.9))

    grasp_or_release(GRIPPER_CLOSED_RAD)
    if place:
        grasp_or_release(GRIPPER_OPEN_RAD)
    return builder


def throw(builder: MotionBuilder, rng: np.random.Generator, num_joints: int,
          gripper_column: Optional[int] = None) -> MotionBuilder:
    """
    Append a throw: wind-up, fast swing to release, follow-through, slow return home.

    The swing moves shoulder, elbow and wrist pitch by about 0.7-1.4 rad in 0.35-0.45 s and
    reaches release at 1.5 times its mean speed with zero acceleration (peak velocity at
    release); the follow-through brakes from there to rest in 0.3 s. Amplitudes vary by
    +-20 % per throw. The gripper column, when given, opens in 0.08 s right after release.
    """
    home = home_position(num_joints)
    start = _arm(builder.position, num_joints)
    swing = np.array(swing_joints(num_joints))
    scale = rng.uniform(0.8, 1.2)
    yaw = rng.uniform(-0.3, 0.3)

    wind_up = start.copy()
    wind_up[0] = home[0] + yaw
    wind_up[swing] = home[swing] + scale * np.array([-0.45, -0.45, -0.55])
    builder.move_to(_with_arm(builder, wind_up), rng.uniform(0.8, 1.0))
    builder.hold(rng.uniform(0.1, 0.25))

    release = wind_up.copy()
    release[swing] = home[swing] + scale * np.array([0.4, 0.45, 0.6])
    swing_time_s = rng.uniform(0.35, 0.45)
    release_velocity = np.zeros(num_joints)
    release_velocity[swing] = 1.5 * (release[swing] - wind_up[swing]) / swing_time_s
    row_velocity = np.zeros_like(builder.position)
    row_velocity[:num_joints] = release_velocity
    builder.move_to(_with_arm(builder, release), swing_time_s, end_velocity=row_velocity)

    follow_time_s = 0.3
    # Braking from v to rest with a quintic that starts and ends with zero acceleration
    # covers v * T / 2: the natural stopping distance of a symmetric deceleration.
    stop = release + 0.5 * release_velocity * follow_time_s
    stop_row = _with_arm(builder, stop)
    if gripper_column is not None:
        stop_row[gripper_column] = GRIPPER_OPEN_RAD
    builder.move_to(stop_row, follow_time_s)
    builder.hold(rng.uniform(0.2, 0.4))
    builder.move_to(_with_arm(builder, home), rng.uniform(1.3, 1.7))
    return builder.hold(rng.uniform(0.2, 0.4))


def task_stream(seed: int, duration_s: float = 20.0, num_joints: int = DEFAULT_NUM_JOINTS,
                gripper: bool = False, start_hold_s: float = 1.5) -> TaskMotion:
    """
    Return a random sequence of tasks lasting at least ``duration_s`` (it ends at rest).

    It starts with ``start_hold_s`` at home (longer than the cold-start inference, so the
    first chunk finds the arm where it is), then a pick followed by a throw, then random
    picks-and-places, throws and reaches until ``duration_s`` is reached.
    """
    _check_num_joints(num_joints)
    rng = np.random.default_rng([int(seed), 0])
    home = home_position(num_joints)
    gripper_column = num_joints if gripper else None
    start = np.append(home, GRIPPER_OPEN_RAD) if gripper else home
    builder = MotionBuilder(start).hold(start_hold_s)
    pick_and_place(builder, rng, num_joints, gripper_column, place=False)
    throw(builder, rng, num_joints, gripper_column)
    while builder.time_s < duration_s:
        choice = rng.choice(3, p=[0.45, 0.35, 0.2])
        if choice == 0:
            pick_and_place(builder, rng, num_joints, gripper_column)
        elif choice == 1:
            pick_and_place(builder, rng, num_joints, gripper_column, place=False)
            throw(builder, rng, num_joints, gripper_column)
        else:
            reach(builder, rng, num_joints)
    return builder.hold(0.5).build()


# ---------------------------------------------------------------------------------- policy
@dataclass(frozen=True)
class PolicyErrors:
    """
    How the synthetic policy's chunks differ from the true motion (defaults and why).

    The defaults were chosen before any method was measured, to look like the chunks of an
    ACT or diffusion policy trained on a few dozen demonstrations, and are not tuned to favour
    any method: seams of about 1 cm at the gripper (0.01 rad at a 0.6 m reach) are what the
    LiPo paper's plots show between chunks; the drift doubles that by the end of a 1.7 s
    chunk; a mode switch about every 7 s of task time is rare but happens in almost every
    30 s stream.
    """

    bias_std_rad: float = 0.01
    drift_std_rad_s: float = 0.01
    error_correlation_time_s: float = 0.2
    noise_std_rad: float = 0.001
    mode_rate_per_s: float = 0.15
    mode_duration_s: Tuple[float, float] = (0.4, 1.2)
    mode_time_shift_s: Tuple[float, float] = (0.05, 0.15)
    mode_offset_rad: Tuple[float, float] = (0.02, 0.06)
    mode_probability: float = 0.8

    def __post_init__(self):
        for name in ('bias_std_rad', 'drift_std_rad_s', 'noise_std_rad', 'mode_rate_per_s'):
            if not getattr(self, name) >= 0:
                raise ValueError(f'{name}: must be >= 0, got {getattr(self, name)}')
        if not self.error_correlation_time_s > 0:
            raise ValueError('error_correlation_time_s: must be > 0')
        if not 0 <= self.mode_probability <= 1:
            raise ValueError('mode_probability: must be in [0, 1]')
        for name in ('mode_duration_s', 'mode_time_shift_s', 'mode_offset_rad'):
            low, high = getattr(self, name)
            if not 0 <= low <= high:
                raise ValueError(f'{name}: must be (low, high) with 0 <= low <= high')

    @classmethod
    def none(cls) -> 'PolicyErrors':
        """Return an error model that reproduces the true motion exactly."""
        return cls(bias_std_rad=0.0, drift_std_rad_s=0.0, noise_std_rad=0.0,
                   mode_rate_per_s=0.0)


@dataclass(frozen=True)
class ModeEpisode:
    """A stretch of task phase during which inferences may follow a variant of the motion."""

    start_s: float
    end_s: float
    time_shift_s: float
    offset_rad: np.ndarray


class _PhaseProcess:
    """An Ornstein-Uhlenbeck process per joint, tabulated from a seed, read at any time."""

    def __init__(self, rng: np.random.Generator, end_s: float, std: float, tau_s: float,
                 num_joints: int):
        count = int(math.ceil(end_s / _PROCESS_GRID_S)) + 2
        decay = math.exp(-_PROCESS_GRID_S / tau_s)
        values = np.empty((count, num_joints))
        # Drawn in time order, so a longer stream of the same seed extends a shorter one.
        values[0] = rng.standard_normal(num_joints) * std
        innovations = rng.standard_normal((count, num_joints)) * std * math.sqrt(1 - decay ** 2)
        for i in range(1, count):
            values[i] = decay * values[i - 1] + innovations[i]
        self._values = values

    def __call__(self, t: float) -> np.ndarray:
        position = min(max(t / _PROCESS_GRID_S, 0.0), self._values.shape[0] - 1.0)
        index = min(int(position), self._values.shape[0] - 2)
        fraction = position - index
        return (1 - fraction) * self._values[index] + fraction * self._values[index + 1]


@dataclass(frozen=True)
class ChunkDetails:
    """What went into one chunk (for tests and plots): the corruption, separately."""

    obs_time_s: float
    phase_s: float
    bias_rad: np.ndarray
    drift_rad_s: np.ndarray
    episode: Optional[ModeEpisode]
    in_mode: bool


class SyntheticPolicy:
    """
    A stand-in for a learned chunking policy: true motion plus realistic chunk errors.

    ``chunk(t_obs)`` returns ``horizon_steps`` x J actions, action k being the target for
    ``t_obs + k * dt``. The task phase defaults to ``t_obs`` (the arm kept up with the task);
    a method that stopped the arm (stop-and-go) passes the phase it has reached instead, as
    a real policy would see a scene that waited for the arm.
    """

    def __init__(self, motion: TaskMotion, seed: int, *, errors: PolicyErrors = PolicyErrors(),
                 horizon_steps: int = DEFAULT_HORIZON_STEPS,
                 action_period_s: float = DEFAULT_ACTION_PERIOD_S,
                 num_arm_joints: Optional[int] = None):
        """
        Draw the phase-indexed error processes and mode episodes from ``seed``.

        ``num_arm_joints`` columns get bias, drift and offsets (default: all but a gripper
        column is not known, so all of them; :func:`make_policy` sets it).
        """
        if int(horizon_steps) != horizon_steps or horizon_steps < 2:
            raise ValueError(f'horizon_steps must be an integer >= 2, got {horizon_steps}')
        if not action_period_s > 0:
            raise ValueError(f'action_period_s must be > 0, got {action_period_s}')
        self.motion = motion
        self.seed = int(seed)
        self.errors = errors
        self.horizon_steps = int(horizon_steps)
        self.action_period_s = float(action_period_s)
        self.num_columns = motion.num_joints
        self.num_arm_joints = self.num_columns if num_arm_joints is None else int(num_arm_joints)
        end_s = motion.duration_s + self.horizon_steps * self.action_period_s + 5.0
        tau = errors.error_correlation_time_s
        # One generator per process: the same seed gives the same errors over the common part
        # of a short and a long stream.
        self._bias = _PhaseProcess(np.random.default_rng([self.seed, 1, 0]), end_s,
                                   errors.bias_std_rad, tau, self.num_arm_joints)
        self._drift = _PhaseProcess(np.random.default_rng([self.seed, 1, 1]), end_s,
                                    errors.drift_std_rad_s, tau, self.num_arm_joints)
        self.episodes = self._draw_episodes(np.random.default_rng([self.seed, 1, 2]), end_s)

    def _draw_episodes(self, rng: np.random.Generator, end_s: float) -> Tuple[ModeEpisode, ...]:
        errors = self.errors
        episodes = []
        if errors.mode_rate_per_s <= 0:
            return ()
        t = rng.exponential(1.0 / errors.mode_rate_per_s)
        while t < end_s:
            length = rng.uniform(*errors.mode_duration_s)
            offset = np.zeros(self.num_arm_joints)
            shift = 0.0
            if rng.random() < 0.5:
                shift = rng.choice([-1.0, 1.0]) * rng.uniform(*errors.mode_time_shift_s)
            else:
                joints = rng.choice(self.num_arm_joints, size=rng.integers(1, 4), replace=False)
                offset[joints] = (rng.choice([-1.0, 1.0], size=joints.size)
                                  * rng.uniform(*errors.mode_offset_rad, size=joints.size))
            episodes.append(ModeEpisode(t, t + length, float(shift), offset))
            t += length + rng.exponential(1.0 / errors.mode_rate_per_s)
        return tuple(episodes)

    def episode_at(self, phase_s: float) -> Optional[ModeEpisode]:
        """Return the mode episode covering task phase ``phase_s``, if any."""
        for episode in self.episodes:
            if episode.start_s <= phase_s < episode.end_s:
                return episode
        return None

    def errors_at(self, phase_s: float) -> Tuple[np.ndarray, np.ndarray]:
        """Return (bias, drift) of a chunk inferred at task phase ``phase_s``, each (J_arm,)."""
        return self._bias(phase_s), self._drift(phase_s)

    def inference_rng(self, t_obs: float, stream: int = 0) -> np.random.Generator:
        """Return the generator for one inference at ``t_obs`` (same time, same draws)."""
        ticks = int(round(t_obs / _SEED_TIME_RESOLUTION_S))
        return np.random.default_rng([self.seed, 2 + int(stream), ticks & 0xFFFFFFFFFFFF,
                                      int(ticks < 0)])

    def chunk_with_details(self, t_obs: float,
                           phase_s: Optional[float] = None) -> Tuple[np.ndarray, ChunkDetails]:
        """Return (chunk, details) for an observation at ``t_obs`` (see :meth:`chunk`)."""
        phase = float(t_obs if phase_s is None else phase_s)
        rng = self.inference_rng(t_obs)
        errors = self.errors
        episode = self.episode_at(phase)
        in_mode = episode is not None and rng.random() < errors.mode_probability
        steps = np.arange(self.horizon_steps) * self.action_period_s
        shift = episode.time_shift_s if in_mode else 0.0
        actions = self.motion.positions(phase + shift + steps)
        arm = slice(0, self.num_arm_joints)
        bias, drift = self.errors_at(phase)
        actions[:, arm] += bias + steps[:, None] * drift
        if in_mode:
            actions[:, arm] += episode.offset_rad
        actions += rng.standard_normal(actions.shape) * errors.noise_std_rad
        details = ChunkDetails(obs_time_s=float(t_obs), phase_s=phase, bias_rad=bias,
                               drift_rad_s=drift, episode=episode, in_mode=in_mode)
        return actions, details

    def chunk(self, t_obs: float, phase_s: Optional[float] = None) -> np.ndarray:
        """Return the (horizon_steps, J) chunk inferred from an observation at ``t_obs``."""
        return self.chunk_with_details(t_obs, phase_s)[0]

    def true_positions(self, times) -> np.ndarray:
        """Return the true motion at the given task phases, (K, J)."""
        return self.motion.positions(times)


# --------------------------------------------------------------------------------- latency
@dataclass(frozen=True)
class LatencyModel:
    """
    Inference latency: lognormal around ``median_s`` with spikes and a slow first call.

    Defaults: median 0.1 s, log-sd 0.3 (p99 about 0.2 s), 1 % spikes three times as long, the
    first inference 0.7 s (warm-up), never below ``min_s``.
    """

    median_s: float = 0.1
    log_sigma: float = 0.3
    spike_probability: float = 0.01
    spike_factor: float = 3.0
    cold_start_s: float = 0.7
    min_s: float = 0.02

    def __post_init__(self):
        if not (self.median_s > 0 and self.log_sigma >= 0 and self.min_s >= 0
                and self.cold_start_s >= 0 and self.spike_factor >= 1
                and 0 <= self.spike_probability <= 1):
            raise ValueError(f'invalid latency model {self}')

    def sample(self, rng: np.random.Generator, first: bool = False) -> float:
        """Return one latency in seconds (the cold-start value when ``first``)."""
        if first:
            return max(self.cold_start_s, self.min_s)
        latency = self.median_s * math.exp(self.log_sigma * rng.standard_normal())
        if rng.random() < self.spike_probability:
            latency *= self.spike_factor
        return max(latency, self.min_s)

    @classmethod
    def constant(cls, latency_s: float) -> 'LatencyModel':
        """Return a model that always answers after ``latency_s`` (no cold start)."""
        return cls(median_s=latency_s, log_sigma=0.0, spike_probability=0.0,
                   cold_start_s=latency_s, min_s=0.0)


@dataclass(frozen=True)
class PolicyChunk:
    """
    A chunk delivered by the source, with where it came from.

    It carries the fields of ``lipo_ros.offline.RecordedChunk`` that the offline runner reads
    (``arrival_s``, ``obs_s``, ``positions``, ``joint_names``, ``time_from_start_s``), so the
    runner takes it as is, without this module importing the timeline and solver stack. The
    observation is taken at the request, so ``obs_s == request_s``.
    """

    arrival_s: float
    obs_s: float
    positions: np.ndarray
    request_s: float
    details: Optional[ChunkDetails] = field(default=None, repr=False, compare=False)
    joint_names: Optional[Sequence[str]] = None
    time_from_start_s: Optional[np.ndarray] = None

    @property
    def latency_s(self) -> float:
        """Arrival minus observation time."""
        return self.arrival_s - self.obs_s


class ClosedLoopPolicySource:
    """
    The policy behind an inference server: answers each request after a sampled latency.

    ``on_request(t)`` takes the observation at ``t`` (the chunk is inferred from it) and
    schedules the answer at ``t + latency``; ``arrivals_until(t)`` returns, oldest first, the
    answers due by ``t`` that were not returned yet. The first request is the cold start.
    Requests can overlap (a pipelined server); callers that want one at a time ask only when
    ``outstanding == 0``. ``phase_of`` maps a request time to the task phase the policy sees
    (default: the same time).
    """

    def __init__(self, policy: SyntheticPolicy, latency: LatencyModel = LatencyModel(),
                 phase_of=None):
        """Wrap ``policy``; latencies come from ``latency`` and the per-request generator."""
        self.policy = policy
        self.latency = latency
        self.phase_of = phase_of
        self._pending: List[PolicyChunk] = []
        self.num_requests = 0
        self.delivered: List[PolicyChunk] = []

    def on_request(self, t: float) -> PolicyChunk:
        """Start an inference on the observation at time t; return what will arrive."""
        t = float(t)
        rng = self.policy.inference_rng(t, stream=1)
        latency_s = self.latency.sample(rng, first=self.num_requests == 0)
        self.num_requests += 1
        phase = None if self.phase_of is None else self.phase_of(t)
        positions, details = self.policy.chunk_with_details(t, phase)
        arrival = PolicyChunk(arrival_s=t + latency_s, obs_s=t, positions=positions,
                              request_s=t, details=details)
        self._pending.append(arrival)
        self._pending.sort(key=lambda a: a.arrival_s)
        return arrival

    def arrivals_until(self, t: float) -> List[PolicyChunk]:
        """Return the answers with arrival time <= t not returned before, oldest first."""
        due = [a for a in self._pending if a.arrival_s <= t + TIME_TOLERANCE_S]
        if due:
            self._pending = [a for a in self._pending if a.arrival_s > t + TIME_TOLERANCE_S]
            self.delivered.extend(due)
        return due

    @property
    def outstanding(self) -> int:
        """Return how many requests have an answer not returned yet."""
        return len(self._pending)

    @property
    def next_arrival_time_s(self) -> float:
        """When the next pending answer arrives (inf when none is pending)."""
        return self._pending[0].arrival_s if self._pending else math.inf


def make_policy(seed: int, duration_s: float = 20.0, num_joints: int = DEFAULT_NUM_JOINTS,
                gripper: bool = False, errors: PolicyErrors = PolicyErrors(),
                horizon_steps: int = DEFAULT_HORIZON_STEPS,
                action_period_s: float = DEFAULT_ACTION_PERIOD_S) -> SyntheticPolicy:
    """Return the policy for :func:`task_stream` ``(seed, ...)`` with the given errors."""
    motion = task_stream(seed, duration_s, num_joints, gripper)
    return SyntheticPolicy(motion, seed, errors=errors, horizon_steps=horizon_steps,
                           action_period_s=action_period_s, num_arm_joints=num_joints)


__all__ = ['qp_instance', 'ChunkDetails', 'ClosedLoopPolicySource', 'LatencyModel', 'ModeEpisode',
           'MotionBuilder', 'PolicyChunk', 'PolicyErrors', 'SyntheticPolicy', 'TaskMotion',
           'Waypoint', 'home_position', 'joint_names', 'make_policy', 'pick_and_place', 'reach',
           'swing_joints', 'task_stream', 'throw']


# --------------------------------------------------------------------------------- QP cases
QP_BLEND_ROWS = 5
QP_EPS_BLEND_RAD = 0.02
QP_EPS_PATH_RAD = 0.003


def qp_instance(rng, chunk_steps: int = 50, num_joints: int = 7,
                delay_steps: Optional[int] = None, jump_rad=(0.01, 0.1), jitter: bool = True,
                dt: float = 1.0 / 30.0):
    """
    Return (x_ref, free_from, eps_lower, eps_upper) shaped like a LiPo chunk switch.

    A smooth past plan, a new chunk that jumps by ``jump_rad`` per joint and carries policy
    jitter, linearly blended over the blend zone as the paper does; blend bound on the 5 rows
    after the frozen ones, path bound after that. ``delay_steps`` None draws it in 0..10.
    The QP tests and the QP benchmark share this generator.
    """
    from lipo_ros.core.qp import HISTORY_STEPS

    if delay_steps is None:
        delay_steps = int(rng.integers(0, 11))
    num_rows = HISTORY_STEPS + chunk_steps
    t = (np.arange(num_rows) - HISTORY_STEPS) * dt
    amplitude = rng.uniform(0.05, 0.5, (3, num_joints))
    frequency = rng.uniform(0.1, 1.5, (3, num_joints))
    phase = rng.uniform(0.0, 2 * np.pi, (3, num_joints))
    past = np.sum(amplitude * np.sin(2 * np.pi * frequency * t[:, None, None] + phase), axis=1)
    jump = rng.uniform(*jump_rad, num_joints) * rng.choice([-1.0, 1.0], num_joints)
    new = past + rng.normal(0.0, 0.05, num_joints) * t[:, None] + jump
    if jitter:
        new += rng.normal(0.0, 0.002, (num_rows, num_joints)) * rng.uniform(0.0, 1.0)
    free_from = HISTORY_STEPS + delay_steps + 1
    alpha = np.clip((np.arange(num_rows) - free_from + 1) / QP_BLEND_ROWS, 0.0, 1.0)[:, None]
    x_ref = (1.0 - alpha) * past + alpha * new
    bound = np.zeros((num_rows, num_joints))
    bound[free_from:free_from + QP_BLEND_ROWS] = QP_EPS_BLEND_RAD
    bound[free_from + QP_BLEND_ROWS:] = QP_EPS_PATH_RAD
    return x_ref, free_from, -bound, bound
