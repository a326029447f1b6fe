"""LiPo configuration: one frozen dataclass, units in the field names, validated on creation."""

from dataclasses import dataclass, fields
import math
from typing import Optional, Sequence, Tuple, Union

import numpy as np

PerJoint = Union[float, Sequence[float]]


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _is_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


@dataclass(frozen=True)
class LipoConfig:
    """
    Everything the core needs to turn action chunks into a smooth plan.

    Step counts are in action periods (``action_period_s``). Per-joint values accept a scalar
    (same for every joint) or one value per entry of ``joint_names``.
    """

    joint_names: Tuple[str, ...]
    chunk_length_steps: int = 50
    action_period_s: float = 1.0 / 30.0
    # The paper's text swaps t_d and t_b; its step counts (5-step delay, 10-step blend horizon)
    # and the requirement t_d < t_b give these defaults.
    delay_steps: int = 5
    blend_end_steps: int = 10
    # When latency pushes the delay window to or past blend_end_steps, the blend still gets this
    # many steps instead of none, so a late chunk is spliced in smoothly rather than jumped to.
    min_blend_steps: int = 3
    eps_blend_rad: PerJoint = 0.02
    eps_path_rad: PerJoint = 0.003
    passthrough_joints: Tuple[str, ...] = ()
    position_lower_rad: Optional[Tuple[float, ...]] = None
    position_upper_rad: Optional[Tuple[float, ...]] = None
    # Chunk targets beyond the limits by at most this much are clamped; farther is a reject.
    limit_tolerance_rad: float = 0.02
    velocity_limit_rad_s: Optional[PerJoint] = None
    acceleration_limit_rad_s2: Optional[PerJoint] = None
    # Closed-loop rate: request the next chunk once this many steps of the current plan ran.
    execution_horizon_steps: int = 25
    request_margin_s: float = 0.05
    request_timeout_s: float = 1.0
    initial_latency_s: float = 0.1
    latency_window: int = 20
    latency_percentile: float = 90.0
    # How far ahead of the chunk's arrival the interpolator may already have sampled the plan
    # when the new plan reaches it (processing, transport, one 400 Hz tick). The smoother node
    # raises it on the fly to its measured chunk-to-plan time when that is longer.
    commit_lookahead_s: float = 0.01
    # How far ahead of its clock the interpolator samples the spline (a command reaches the
    # controller this much later, so the sample is the trajectory there): part of what is
    # committed when a plan switches in.
    command_lead_s: float = 0.0025
    stop_tail_steps: int = 15
    max_future_stamp_s: float = 0.05
    max_chunk_jump_rad: float = 0.5
    startup_max_velocity_rad_s: float = 0.5
    solver_time_limit_s: float = 0.02
    # Most rounds of 34 OSQP iterations per QP; rounds stop as soon as a duality-gap bound
    # certifies the answer within 1 % of the optimum (core/qp.py: qp.DEFAULT_MAX_ROUNDS).
    # 1 = a fixed 34-iteration budget. 3 (was 6), measured side by side: the fewest that keeps
    # the true gap within 1 % on every bench_qp family (worst on 360 closed-loop QPs with at
    # most 1 / 2 / 3 / 6 rounds: 23 / 2.1 / 0.61 / 0.24 %); in the one-process nodes the QP's
    # p99 on bench_runtime's stream was 1.1-1.4 / 2.4 / 3.1-3.7 ms with 1 / 3 / 6 rounds
    # (load average 4.5-8) and one round vs six left the demo's 400 Hz jerk unchanged (20.58 vs
    # 20.57 rad/s^3): rounds beyond what the 1 % needs only cost chunk -> plan time.
    qp_max_rounds: int = 3
    # With a kinematic chain attached to the timeline, eps is shrunk per step so that the
    # worst-case tip deviation stays within this (0 = only report the deviation).
    task_space_tolerance_mm: float = 0.0
    # Plausibility bound that holds with no limits configured: a chunk target beyond it on any
    # joint (1e3 rad, degrees sent as radians) is rejected. 4 pi rounded up: two turns of a
    # continuous joint and the +-2 pi of arms such as UR's pass.
    max_abs_position_rad: float = 12.57
    # A start-up / resume ramp longer than this (largest joint distance) or lasting longer is
    # rejected: the policy and the arm disagree too much to move there unattended.
    max_ramp_distance_rad: float = 3.2
    max_ramp_duration_s: float = 15.0
    # Peak acceleration of the start-up / resume ramp and of the ramp back inside the limits
    # (with acceleration_limit_rad_s2 the smaller one counts).
    startup_max_acceleration_rad_s2: float = 1.0
    # Bounds of the blend between the plan and a chunk up to max_chunk_jump_rad from it (with
    # velocity / acceleration limits configured the smaller value counts). A gap whose
    # minimum-jerk transition over the blend zone would exceed them gets a longer zone (as far
    # as the chunk allows; beyond that a ramp at rest, else a jump_too_large reject). The
    # defaults leave the blend of a 0.2 rad offset at the default 5-step zone, bit for bit
    # (a 0.2 rad gap needs 2.25 rad/s and 41.5 rad/s^2 by that sizing; the 30 Hz plan reaches
    # 1.39 rad/s, 18.5 rad/s^2, its 400 Hz spline 1.40 rad/s, 24.1 rad/s^2) and lengthen it from
    # 0.217 rad: 0.49 rad gets 11 steps instead of 5, 3.68 -> 1.67 rad/s and 99.6 -> 29.4
    # rad/s^2 on the spline (test_core_transition).
    transition_max_velocity_rad_s: float = 3.0
    transition_max_acceleration_rad_s2: float = 50.0

    def __post_init__(self):
        # Arrays derived from the (immutable) fields, made on first use: they are read on
        # every chunk, and each np.asarray costs more there than its size suggests.
        object.__setattr__(self, '_derived', {})
        object.__setattr__(self, 'joint_names', tuple(str(n) for n in self.joint_names))
        object.__setattr__(self, 'passthrough_joints',
                           tuple(str(n) for n in self.passthrough_joints))
        names = self.joint_names
        if not names:
            raise ValueError('joint_names: must name at least one joint')
        if len(set(names)) != len(names):
            raise ValueError(f'joint_names: must be unique, got {list(names)}')
        unknown = [n for n in self.passthrough_joints if n not in names]
        if unknown:
            raise ValueError(f'passthrough_joints: {unknown} are not in joint_names')
        if len(self.passthrough_joints) == len(names):
            raise ValueError('passthrough_joints: at least one joint must be smoothed')

        for name in ('chunk_length_steps', 'delay_steps', 'blend_end_steps', 'min_blend_steps',
                     'execution_horizon_steps', 'latency_window', 'stop_tail_steps',
                     'qp_max_rounds'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f'{name}: must be an integer, got {value!r}')
            object.__setattr__(self, name, int(value))
        for name in ('action_period_s', 'request_margin_s', 'request_timeout_s',
                     'initial_latency_s', 'latency_percentile', 'commit_lookahead_s',
                     'command_lead_s',
                     'max_future_stamp_s', 'max_chunk_jump_rad', 'limit_tolerance_rad',
                     'startup_max_velocity_rad_s', 'solver_time_limit_s',
                     'task_space_tolerance_mm', 'max_abs_position_rad', 'max_ramp_distance_rad',
                     'max_ramp_duration_s', 'startup_max_acceleration_rad_s2',
                     'transition_max_velocity_rad_s', 'transition_max_acceleration_rad_s2'):
            value = getattr(self, name)
            if not _is_number(value) or not math.isfinite(value):
                raise ValueError(f'{name}: must be a finite number, got {value!r}')
            object.__setattr__(self, name, float(value))

        self._require(self.action_period_s > 0, 'action_period_s', 'must be > 0')
        self._require(self.delay_steps >= 0, 'delay_steps', 'must be >= 0')
        self._require(self.blend_end_steps > self.delay_steps, 'blend_end_steps',
                      f'must be > delay_steps ({self.delay_steps}): the blend zone '
                      '(delay_steps, blend_end_steps] would be empty')
        self._require(self.min_blend_steps >= 1, 'min_blend_steps', 'must be >= 1')
        self._require(self.chunk_length_steps > self.blend_end_steps + 1, 'chunk_length_steps',
                      f'must be > blend_end_steps + 1 ({self.blend_end_steps + 1}): the chunk is '
                      'too short for the blend zone')
        self._require(1 <= self.execution_horizon_steps <= self.chunk_length_steps,
                      'execution_horizon_steps', 'must be in [1, chunk_length_steps]')
        self._require(self.request_margin_s >= 0, 'request_margin_s', 'must be >= 0')
        self._require(self.request_timeout_s > 0, 'request_timeout_s', 'must be > 0')
        self._require(self.initial_latency_s >= 0, 'initial_latency_s', 'must be >= 0')
        self._require(self.latency_window >= 1, 'latency_window', 'must be >= 1')
        self._require(0 < self.latency_percentile <= 100, 'latency_percentile',
                      'must be in (0, 100]')
        self._require(self.commit_lookahead_s >= 0, 'commit_lookahead_s', 'must be >= 0')
        self._require(self.command_lead_s >= 0, 'command_lead_s', 'must be >= 0')
        self._require(self.stop_tail_steps >= 3, 'stop_tail_steps',
                      'must be >= 3 to bring velocity and acceleration to zero')
        self._require(self.max_future_stamp_s >= 0, 'max_future_stamp_s', 'must be >= 0')
        self._require(self.max_chunk_jump_rad > 0, 'max_chunk_jump_rad', 'must be > 0')
        self._require(self.limit_tolerance_rad >= 0, 'limit_tolerance_rad', 'must be >= 0')
        self._require(self.startup_max_velocity_rad_s > 0, 'startup_max_velocity_rad_s',
                      'must be > 0')
        self._require(self.solver_time_limit_s > 0, 'solver_time_limit_s', 'must be > 0')
        self._require(1 <= self.qp_max_rounds <= 10, 'qp_max_rounds', 'must be in [1, 10]')
        self._require(self.task_space_tolerance_mm >= 0, 'task_space_tolerance_mm',
                      'must be >= 0 (0 = report only)')
        for name in ('max_abs_position_rad', 'max_ramp_distance_rad', 'max_ramp_duration_s',
                     'startup_max_acceleration_rad_s2', 'transition_max_velocity_rad_s',
                     'transition_max_acceleration_rad_s2'):
            self._require(getattr(self, name) > 0, name, 'must be > 0')

        object.__setattr__(self, 'eps_blend_rad', self._per_joint('eps_blend_rad',
                                                                  self.eps_blend_rad))
        object.__setattr__(self, 'eps_path_rad', self._per_joint('eps_path_rad',
                                                                 self.eps_path_rad))
        for name in ('velocity_limit_rad_s', 'acceleration_limit_rad_s2'):
            value = getattr(self, name)
            if value is not None:
                value = self._per_joint(name, value)
                self._require(all(v > 0 for v in value), name, 'must be > 0 for every joint')
                object.__setattr__(self, name, value)

        lower, upper = self.position_lower_rad, self.position_upper_rad
        if (lower is None) != (upper is None):
            raise ValueError('position_lower_rad: give both position_lower_rad and '
                             'position_upper_rad, or neither')
        if lower is not None:
            lower = self._per_joint('position_lower_rad', lower, allow_negative=True)
            upper = self._per_joint('position_upper_rad', upper, allow_negative=True)
            bad = [n for n, lo, hi in zip(names, lower, upper) if not lo < hi]
            if bad:
                raise ValueError(f'position_lower_rad: must be < position_upper_rad, '
                                 f'not for {bad}')
            object.__setattr__(self, 'position_lower_rad', lower)
            object.__setattr__(self, 'position_upper_rad', upper)

    @staticmethod
    def _require(condition: bool, name: str, rule: str) -> None:
        if not condition:
            raise ValueError(f'{name}: {rule}')

    def _per_joint(self, name: str, value, allow_negative: bool = False) -> Tuple[float, ...]:
        num_joints = len(self.joint_names)
        if _is_number(value):
            values = (float(value),) * num_joints
        else:
            try:
                values = tuple(float(v) for v in value)
            except (TypeError, ValueError):
                raise ValueError(f'{name}: must be a number or one number per joint, '
                                 f'got {value!r}') from None
            if len(values) != num_joints:
                raise ValueError(f'{name}: needs {num_joints} values (one per joint), '
                                 f'got {len(values)}')
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f'{name}: must be finite (no NaN or inf), got {values}')
        if not allow_negative and any(v < 0 for v in values):
            raise ValueError(f'{name}: must be >= 0, got {values}')
        return values

    # Derived, read-only views used by the timeline.
    @property
    def num_joints(self) -> int:
        """Return the number of joints in the configured order."""
        return len(self.joint_names)

    @property
    def smoothed_joint_mask(self) -> np.ndarray:
        """Boolean (J,) mask (read-only): True for joints the QP smooths, False for passthrough."""
        mask = self._derived.get('smoothed_joint_mask')
        if mask is None:
            mask = self._derived['smoothed_joint_mask'] = _read_only(np.array(
                [n not in self.passthrough_joints for n in self.joint_names]))
        return mask

    @property
    def has_position_limits(self) -> bool:
        """Return True when position limits are configured."""
        return self.position_lower_rad is not None

    def position_limits(self):
        """Return (lower, upper) as (J,) arrays, or (None, None) without position limits."""
        if not self.has_position_limits:
            return None, None
        return self.array('position_lower_rad'), self.array('position_upper_rad')

    def array(self, name: str) -> np.ndarray:
        """Return a per-joint field as a float (J,) array, made once and read-only."""
        array = self._derived.get(name)
        if array is None:
            array = self._derived[name] = _read_only(np.asarray(getattr(self, name),
                                                                dtype=float))
        return array

    def replace(self, **changes) -> 'LipoConfig':
        """Return a validated copy with some fields changed (runtime re-tuning)."""
        current = {f.name: getattr(self, f.name) for f in fields(self)}
        current.update(changes)
        return LipoConfig(**current)


__all__ = ['LipoConfig']
