"""
The smoother and interpolator nodes' loop in simulated time, for replay, demo and benchmarks.

``OfflineRunner.run`` does what the nodes do, with the same core objects:

- the smoother's timer calls ``Timeline.tick(t)`` at the action rate, on the grid the timeline
  was reset on; a tick that asks for a chunk calls ``source.on_request(t)``;
- a chunk is validated and handed to ``Timeline.on_chunk(t_arrival, chunk)`` at its arrival
  time; a rejected chunk (``ChunkError``) is counted by its ``reason`` and the run goes on;
- each accepted plan reaches the interpolator at its next 400 Hz tick, which calls
  ``PlanFollower.set_plan(t_tick + lead, plan.start_time_s, plan.dt_s, plan.steps)`` (the
  switch then happens at the plan's first knot at or after that time);
- the interpolator samples ``PlanFollower.sample(t + lead)`` on every 400 Hz tick, ``lead``
  being ``config.command_lead_s`` (the node's point_time_from_start_s).

At equal times a chunk arrival is handled before the timeline tick, and a plan handed over at a
400 Hz tick is switched to before that tick's sample. Simulated time never advances while a QP
solves (its wall time is measured and reported), so a run is deterministic for a given stream.

Chunk sources
-------------
A source is anything with the two methods of ``ChunkSource``. ``RecordedStream`` replays a
recorded list of chunks and ignores requests; a closed-loop source (a synthetic policy) answers
``on_request(t)`` by scheduling a chunk that ``arrivals_until`` returns once its arrival time
has come. A source may also define ``observe(t, q)``: it is then called just before
``on_request(t)`` with the interpolator's output position at ``t`` (what a policy would see).
"""

from dataclasses import dataclass, field
import math
from typing import Dict, List, Optional, Protocol, runtime_checkable, Sequence

from lipo_ros import metrics
from lipo_ros.core.chunk import (Chunk, ChunkError, ChunkShapeError, map_joint_names,
                                 validate_chunk)
from lipo_ros.core.config import LipoConfig
from lipo_ros.core.follower import PlanFollower
from lipo_ros.core.plan import Plan
from lipo_ros.core.qp import JerkSmoother
from lipo_ros.core.timeline import ChunkOutcome, Timeline
import numpy as np

# Event times closer than this count as simultaneous (float sums of dt and 1 / rate).
TIME_TOLERANCE_S = 1e-9
# Without an end time, a recorded replay stops this long after the last plan came to rest.
DEFAULT_SETTLE_S = 0.2
# ... and never simulates more than this past the last arrival (a plan always ends at rest).
MAX_RUN_AFTER_LAST_ARRIVAL_S = 120.0
# The smoother node runs at most one QP per this many action periods (newest chunk wins).
MIN_PROCESS_GAP_PERIODS = 0.5
# Below this joint speed (every joint) the arm counts as standing still in the summary.
STALL_SPEED_RAD_S = 0.02


@dataclass(frozen=True)
class RecordedChunk:
    """
    One chunk as it reached the smoother: when it arrived, its observation time, actions.

    ``positions`` is H x J. Without ``joint_names`` its columns are in the configuration's joint
    order; with them, columns are mapped by name (extra joints are ignored). ``time_from_start_s``
    (H), when the message carried it, is checked like the chunk receiver does.
    """

    arrival_s: float
    obs_s: float
    positions: np.ndarray
    joint_names: Optional[Sequence[str]] = None
    time_from_start_s: Optional[np.ndarray] = None


@runtime_checkable
class ChunkSource(Protocol):
    """Where the offline runner's chunks come from (a recording or a closed-loop policy)."""

    def on_request(self, t: float) -> None:
        """Record that the smoother asked for a chunk at simulated time t."""

    def arrivals_until(self, t: float) -> List[RecordedChunk]:
        """
        Return the chunks with arrival_s <= t not returned before, in any order.

        Items need ``arrival_s``, ``obs_s`` and ``positions`` (H x J); the optional
        ``joint_names`` and ``time_from_start_s`` of RecordedChunk are read when present.
        """


class RecordedStream:
    """A recorded chunk stream: chunks arrive when they arrived; requests change nothing."""

    def __init__(self, chunks: Sequence[RecordedChunk]):
        """Hold the chunks, sorted by arrival time (ties keep their recorded order)."""
        self._chunks = sorted(chunks, key=lambda c: c.arrival_s)
        self._next = 0

    @property
    def chunks(self) -> List[RecordedChunk]:
        """All chunks, in arrival order."""
        return list(self._chunks)

    @property
    def exhausted(self) -> bool:
        """Return whether every chunk was returned by arrivals_until."""
        return self._next >= len(self._chunks)

    @property
    def last_arrival_s(self) -> float:
        """Arrival time of the last chunk (-inf for an empty stream)."""
        return self._chunks[-1].arrival_s if self._chunks else -math.inf

    def on_request(self, t: float) -> None:
        """Ignore the request: the recording already fixed what arrives when."""

    def arrivals_until(self, t: float) -> List[RecordedChunk]:
        """Return the chunks that arrived at or before t and were not returned yet."""
        start = self._next
        while (self._next < len(self._chunks)
               and self._chunks[self._next].arrival_s <= t + TIME_TOLERANCE_S):
            self._next += 1
        return self._chunks[start:self._next]


@dataclass(frozen=True)
class AcceptedChunk:
    """
    A chunk the timeline turned into a plan, with when the interpolator switched to it.

    ``processed_s`` is when the smoother handed it to the timeline: its arrival, or the next
    timer tick when it came less than half an action period after the previous chunk.
    """

    arrival_s: float
    obs_s: float
    switch_time_s: float
    outcome: ChunkOutcome
    previous_plan: Plan
    processed_s: Optional[float] = None

    @property
    def status(self) -> str:
        """Solver status, or 'ramp' (start-up ramp) / 'bypass' (smoothing disabled)."""
        if self.outcome.smooth is not None:
            return str(self.outcome.smooth.status)
        return 'ramp' if self.outcome.ramp else 'bypass'

    @property
    def solve_time_s(self) -> float:
        """Wall time of the QP solve (0 when no QP ran)."""
        if self.outcome.smooth is None:
            return 0.0
        return float(self.outcome.smooth.solve_time_s)

    @property
    def used_fallback(self) -> bool:
        """Return whether the solver failed and the plan is the blended reference."""
        return bool(self.outcome.smooth is not None and self.outcome.smooth.used_fallback)


@dataclass(frozen=True)
class RejectedChunk:
    """A chunk the validation or the timeline refused."""

    arrival_s: float
    obs_s: float
    reason: str
    message: str


@dataclass
class OfflineResult:
    """
    Everything a run produced. Arrays are float64; times in s, positions in rad.

    ``t_s, q, qd, qdd``: the interpolator's 400 Hz output. ``action_t_s, action_q``: the
    executed plan on the action grid (for each step, the sample of the plan in force when it
    ran). ``raw_t_s, raw_q``: naive stitching of the same validated chunks on the same grid
    (each step takes the newest arrived chunk, held at its last action; the start position
    before the first arrival; ``raw_held`` marks those holds). ``valid_chunks``: every chunk
    that passed validation, in arrival order, whether or not the timeline used it;
    ``superseded``: chunks a newer one replaced before the smoother got to them (the node
    drops those silently); ``states``: the timeline state at each action step.
    """

    config: LipoConfig
    rate_hz: float
    smoothing_enabled: bool
    t_s: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    action_t_s: np.ndarray
    action_q: np.ndarray
    raw_t_s: np.ndarray
    raw_q: np.ndarray
    accepted: List[AcceptedChunk]
    rejected: List[RejectedChunk]
    request_times_s: np.ndarray
    starvation_times_s: np.ndarray
    states: List[str] = field(default_factory=list)
    valid_chunks: List[Chunk] = field(default_factory=list)
    superseded: List[RecordedChunk] = field(default_factory=list)
    raw_held: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    num_clamped_samples: int = 0

    @property
    def action_period_s(self) -> float:
        """Return the action period dt."""
        return self.config.action_period_s

    @property
    def rejects_by_reason(self) -> Dict[str, int]:
        """Count of rejected chunks per ChunkError reason."""
        counts: Dict[str, int] = {}
        for reject in self.rejected:
            counts[reject.reason] = counts.get(reject.reason, 0) + 1
        return dict(sorted(counts.items()))

    @property
    def starvation_events(self) -> int:
        """How many times a plan ran out of chunk motion before the next chunk came."""
        return int(self.starvation_times_s.size)

    @property
    def solve_time_s(self) -> np.ndarray:
        """QP wall time per accepted chunk, shape (K,)."""
        return np.array([a.solve_time_s for a in self.accepted], dtype=float)

    @property
    def status(self) -> np.ndarray:
        """Solver status per accepted chunk, shape (K,), strings."""
        return np.array([a.status for a in self.accepted], dtype=str)

    @property
    def max_abs_eps(self) -> np.ndarray:
        """Largest |eps| per accepted chunk and joint, shape (K, J)."""
        if not self.accepted:
            return np.zeros((0, self.config.num_joints))
        return np.array([a.outcome.max_abs_eps for a in self.accepted], dtype=float)

    @property
    def delay_steps(self) -> np.ndarray:
        """Delay window d per accepted chunk, shape (K,)."""
        return np.array([a.outcome.delay_steps for a in self.accepted], dtype=int)

    @property
    def latency_s(self) -> np.ndarray:
        """Arrival minus observation time per accepted chunk, shape (K,)."""
        return np.array([a.outcome.latency_s for a in self.accepted], dtype=float)

    @property
    def switch_times_s(self) -> np.ndarray:
        """When the interpolator switched to each accepted plan, shape (K,)."""
        return np.array([a.switch_time_s for a in self.accepted], dtype=float)

    def max_eps_by_zone(self) -> Dict[str, np.ndarray]:
        """
        Largest |eps| per joint in the blend zone and on the path after it, over all chunks.

        Keys ``blend`` and ``path``, each (J,); zero where no chunk had such a zone.
        """
        num_joints = self.config.num_joints
        blend, path = np.zeros(num_joints), np.zeros(num_joints)
        for accepted in self.accepted:
            outcome = accepted.outcome
            if outcome.ramp:
                continue
            eps = np.abs(outcome.eps)
            d, b = outcome.delay_steps, outcome.blend_end_steps
            if eps[d + 1:b + 1].size:
                blend = np.maximum(blend, eps[d + 1:b + 1].max(axis=0))
            if eps[b + 1:].size:
                path = np.maximum(path, eps[b + 1:].max(axis=0))
        return {'blend': blend, 'path': path}

    def max_bound_excess_rad(self) -> float:
        """Largest |plan - q_ref| beyond the eps bound at any action sample (<= 0 when kept)."""
        excess = -math.inf
        for accepted in self.accepted:
            outcome = accepted.outcome
            steps = outcome.plan.steps[:outcome.plan.motion_steps]
            deviation = np.abs(steps - outcome.q_ref)
            excess = max(excess, float(np.max(deviation - outcome.eps_bound)))
        return excess if self.accepted else 0.0

    def to_npz_dict(self) -> Dict[str, np.ndarray]:
        """Return the replay OUT.npz contract (plus a few extra keys)."""
        return {
            't_s': self.t_s, 'q': self.q, 'qd': self.qd, 'qdd': self.qdd,
            'action_t_s': self.action_t_s, 'action_q': self.action_q,
            'solve_time_s': self.solve_time_s, 'status': self.status,
            'max_abs_eps': self.max_abs_eps,
            'raw_t_s': self.raw_t_s, 'raw_q': self.raw_q,
            'delay_steps': self.delay_steps, 'latency_s': self.latency_s,
            'arrival_time_s': np.array([a.arrival_s for a in self.accepted], dtype=float),
            'obs_time_s': np.array([a.obs_s for a in self.accepted], dtype=float),
            'switch_time_s': self.switch_times_s,
            'request_time_s': self.request_times_s,
            'starvation_time_s': self.starvation_times_s,
            'joint_names': np.array(self.config.joint_names, dtype=str),
            'dt_s': np.float64(self.config.action_period_s),
            'rate_hz': np.float64(self.rate_hz),
        }


class RawStitcher:
    """
    Naive chunk execution, the baseline: each step takes the newest arrived chunk.

    A chunk is held at its last action when it runs out; before the first chunk the start
    position is held. ``held`` tells, after each ``sample``, whether the value was such a hold.
    """

    def __init__(self, q0: np.ndarray, dt: float):
        """Start holding q0; chunks are sampled every dt from their observation time."""
        self._current: Optional[np.ndarray] = None
        self._obs_s = 0.0
        self._q0 = np.array(q0, dtype=float)
        self._dt = dt
        self.held = True

    def add(self, chunk: Chunk) -> None:
        """Execute ``chunk`` from now on (it replaces the previous one)."""
        self._current = chunk.positions
        self._obs_s = chunk.obs_time_s

    def sample(self, t: float) -> np.ndarray:
        """Return the stitched target at t; ``held`` says whether it is a hold (no data)."""
        self.held = True
        if self._current is None:
            return self._q0.copy()
        index = (t - self._obs_s) / self._dt
        last = self._current.shape[0] - 1
        self.held = index > last + TIME_TOLERANCE_S
        index = min(max(index, 0.0), float(last))
        lower = int(math.floor(index + TIME_TOLERANCE_S))
        lower = min(lower, last)
        fraction = index - lower
        if fraction <= TIME_TOLERANCE_S or lower == last:
            return self._current[lower].copy()
        # Chunk actions between grid steps (stamps off the grid) are joined linearly: naive.
        return (1.0 - fraction) * self._current[lower] + fraction * self._current[lower + 1]


class OfflineRunner:
    """Run the smoother's timeline and the interpolator's follower in simulated time."""

    def __init__(self, config: LipoConfig, rate_hz: float = 400.0, smoothing_enabled: bool = True,
                 handoff_delay_s: float = 0.0, solver_time_limit_s: Optional[float] = None):
        """
        Prepare a runner for ``config``.

        ``rate_hz`` is the interpolator rate. ``smoothing_enabled=False`` is the timeline's
        A/B bypass (no blend, no QP). ``handoff_delay_s`` delays when a plan reaches the
        interpolator after its chunk arrived (transport and solve time; 0 = its next tick).
        The QP's time budget is wall time: by default the runner solves without one, so a run
        does not depend on how loaded the machine is (the one place offline differs from the
        nodes). ``solver_time_limit_s`` imposes a budget, e.g. to study fallbacks.
        """
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f'rate_hz must be a finite number > 0, got {rate_hz}')
        if not (math.isfinite(handoff_delay_s) and handoff_delay_s >= 0):
            raise ValueError(f'handoff_delay_s must be finite and >= 0, got {handoff_delay_s}')
        if solver_time_limit_s is not None:
            config = config.replace(solver_time_limit_s=solver_time_limit_s)
        self._solver_time_limit_s = solver_time_limit_s
        self.config = config
        self.rate_hz = float(rate_hz)
        self.smoothing_enabled = bool(smoothing_enabled)
        self.handoff_delay_s = float(handoff_delay_s)

    # ------------------------------------------------------------------ convenience
    def run_recorded(self, chunks: Sequence[RecordedChunk], q0=None,
                     t_start_s: Optional[float] = None,
                     end_s: Optional[float] = None) -> OfflineResult:
        """Replay recorded chunks (see ``start_for``) until the arm is at rest after the last."""
        stream = RecordedStream(chunks)
        start_s, start_q = self.start_for(stream.chunks)
        return self.run(stream, t_start_s=start_s if t_start_s is None else t_start_s,
                        q0=start_q if q0 is None else q0, end_s=end_s)

    def start_for(self, chunks: Sequence[RecordedChunk]):
        """
        Return (t_start_s, q0) for a recording: where and when the arm starts holding.

        The arm starts at the first valid chunk's first action, one action period before that
        chunk's observation, so the timeline's grid lines up with the observation stamps.
        Raises ValueError naming the first chunk's problem when no chunk is valid.
        """
        first_error = None
        for recorded in sorted(chunks, key=lambda c: c.arrival_s):
            try:
                chunk = chunk_from_recorded(recorded, self.config)
            except ChunkError as error:
                first_error = first_error or error
                continue
            return chunk.obs_time_s - self.config.action_period_s, chunk.positions[0].copy()
        if first_error is None:
            raise ValueError('no chunks to replay')
        raise ValueError(f'no valid chunk in the stream; the first is rejected as '
                         f'{first_error.reason}: {first_error}')

    # ------------------------------------------------------------------------ run
    def run(self, source: ChunkSource, *, t_start_s: float, q0, end_s: Optional[float] = None,
            timeline: Optional[Timeline] = None) -> OfflineResult:
        """
        Simulate from ``t_start_s`` (timeline and follower reset to ``q0``) to ``end_s``.

        Without ``end_s`` the source must be a RecordedStream: the run ends DEFAULT_SETTLE_S
        after its last chunk arrived and the plan came to rest. ``timeline`` lets a caller
        supply a prepared Timeline (e.g. with its own smoother); it is reset here.
        """
        if end_s is None and not isinstance(source, RecordedStream):
            raise ValueError('end_s is required for a closed-loop source')
        if timeline is None:
            timeline = Timeline(self.config,
                                JerkSmoother(time_limit_s=self._solver_time_limit_s,
                                             max_rounds=self.config.qp_max_rounds))
        state = _Simulation(self, source, timeline, float(t_start_s),
                            np.array(q0, dtype=float).reshape(-1))
        dt = self.config.action_period_s
        tick_period = 1.0 / self.rate_hz
        sample_index = action_index = 0
        while True:
            t_sample = t_start_s + sample_index * tick_period
            t_action = t_start_s + action_index * dt
            if end_s is not None:
                if min(t_sample, t_action) > end_s + TIME_TOLERANCE_S:
                    break
            elif self._recorded_run_done(source, state.timeline, min(t_sample, t_action)):
                break
            if t_action <= t_sample + TIME_TOLERANCE_S:
                state.smoother_tick(t_action)
                action_index += 1
            else:
                state.interpolator_tick(t_sample)
                sample_index += 1
        return state.result()

    @staticmethod
    def _recorded_run_done(source: RecordedStream, timeline: Timeline, now: float) -> bool:
        if now > source.last_arrival_s + MAX_RUN_AFTER_LAST_ARRIVAL_S:
            return True
        return (now > source.last_arrival_s + TIME_TOLERANCE_S and source.exhausted
                and now > timeline.plan.rest_time_s + DEFAULT_SETTLE_S)


class _Simulation:
    """The mutable state of one run: the smoother node's and the interpolator node's."""

    def __init__(self, runner: OfflineRunner, source: ChunkSource, timeline: Timeline,
                 t_start_s: float, q0: np.ndarray):
        self.runner = runner
        self.config = runner.config
        self.source = source
        self.timeline = timeline
        self.t_start_s = t_start_s
        self.tick_period_s = 1.0 / runner.rate_hz
        timeline.smoothing_enabled = runner.smoothing_enabled
        timeline.reset(t_start_s, q0)
        start_q = timeline.plan.steps[0]
        lower, upper = self.config.position_limits()
        self.follower = PlanFollower(self.config.num_joints, lower_limits=lower,
                                     upper_limits=upper)
        self.follower.reset(t_start_s, start_q)
        self.raw = RawStitcher(start_q, self.config.action_period_s)
        self.last_q = start_q.copy()
        # The smoother node keeps only the newest unprocessed chunk and runs at most one QP
        # per half action period; a chunk that comes sooner waits for the next timer tick.
        self.pending: Optional[RecordedChunk] = None
        self.last_processed_s = -math.inf
        self.pending_plans: List[tuple] = []   # (switch time, plan), oldest first
        self.samples: List[tuple] = []          # (t, q, qd, qdd) at the interpolator rate
        self.actions: List[tuple] = []          # (t, executed q, raw q) at the action rate
        self.states: List[str] = []
        self.raw_held: List[bool] = []
        self.accepted: List[AcceptedChunk] = []
        self.rejected: List[RejectedChunk] = []
        self.superseded: List[RecordedChunk] = []
        self.valid_chunks: List[Chunk] = []
        self.requests: List[float] = []
        self.starvations: List[float] = []

    # ------------------------------------------------------------------------ events
    def deliver_until(self, t: float) -> None:
        """Handle every chunk that arrived by t, at its own arrival time."""
        for recorded in sorted(self.source.arrivals_until(t), key=lambda c: c.arrival_s):
            self.arrive(recorded)

    def arrive(self, recorded: RecordedChunk) -> None:
        arrival_s = float(recorded.arrival_s)
        try:
            # The naive baseline executes every valid chunk on arrival, whatever LiPo does.
            chunk = chunk_from_recorded(recorded, self.config)
            self.raw.add(chunk)
            self.valid_chunks.append(chunk)
        except ChunkError:
            pass
        if self.pending is not None:
            self.superseded.append(self.pending)
        self.pending = recorded
        if arrival_s - self.last_processed_s >= MIN_PROCESS_GAP_PERIODS * (
                self.config.action_period_s):
            self.process_pending(arrival_s)

    def process_pending(self, now_s: float) -> None:
        """Validate the pending chunk and hand it to the timeline at now_s, as the node does."""
        recorded, self.pending = self.pending, None
        if recorded is None:
            return
        self.last_processed_s = now_s
        arrival_s, obs_s = float(recorded.arrival_s), float(recorded.obs_s)
        previous = self.timeline.plan
        try:
            chunk = chunk_from_recorded(recorded, self.config)
            outcome = self.timeline.on_chunk(now_s, chunk)
        except ChunkError as error:
            self.rejected.append(RejectedChunk(arrival_s, obs_s, error.reason, str(error)))
            return
        handoff_s = now_s + self.runner.handoff_delay_s
        # The plan reaches the interpolator, which takes it over at its next tick.
        index = math.floor((handoff_s - self.t_start_s) / self.tick_period_s
                           + TIME_TOLERANCE_S) + 1
        switch_s = self.t_start_s + index * self.tick_period_s
        self.pending_plans.append((switch_s, outcome.plan))
        self.accepted.append(AcceptedChunk(
            arrival_s=arrival_s, obs_s=chunk.obs_time_s, switch_time_s=switch_s,
            outcome=outcome, previous_plan=previous, processed_s=now_s))

    def smoother_tick(self, t: float) -> None:
        """Run the smoother's action-rate timer: late chunk work, then the timeline tick."""
        self.deliver_until(t)
        if self.pending is not None:
            self.process_pending(t)
        tick = self.timeline.tick(t)
        plan = self.timeline.plan
        step = int(round((t - plan.start_time_s) / self.config.action_period_s))
        self.actions.append((t, plan.positions_at_steps(step, 1)[0], self.raw.sample(t)))
        self.raw_held.append(self.raw.held)
        self.states.append(tick.state)
        if tick.starvation_started:
            self.starvations.append(t)
        if tick.request_chunk:
            self.requests.append(t)
            observe = getattr(self.source, 'observe', None)
            if observe is not None:
                observe(t, self.last_q.copy())
            self.source.on_request(t)

    def interpolator_tick(self, t: float) -> None:
        """Run the interpolator's tick: take over the plans that reached it, then sample."""
        self.deliver_until(t)
        # As the node: the sample is the trajectory command_lead_s ahead (the controller
        # reaches it then), and a plan switches in after everything sampled so far.
        sample_t = t + self.config.command_lead_s
        while self.pending_plans and self.pending_plans[0][0] <= t + TIME_TOLERANCE_S:
            _, plan = self.pending_plans.pop(0)
            self.follower.set_plan(sample_t, plan.start_time_s, plan.dt_s, plan.steps)
        q, qd, qdd = self.follower.sample(sample_t)
        self.last_q = q
        self.samples.append((sample_t, q, qd, qdd))

    # ------------------------------------------------------------------------ result
    def result(self) -> OfflineResult:
        num_joints = self.config.num_joints

        def column(rows, index, joints=True):
            values = np.array([row[index] for row in rows], dtype=float)
            return values.reshape(-1, num_joints) if joints else values.reshape(-1)

        action_t = column(self.actions, 0, joints=False)
        return OfflineResult(
            config=self.config, rate_hz=self.runner.rate_hz,
            smoothing_enabled=self.runner.smoothing_enabled,
            t_s=column(self.samples, 0, joints=False), q=column(self.samples, 1),
            qd=column(self.samples, 2), qdd=column(self.samples, 3),
            action_t_s=action_t, action_q=column(self.actions, 1),
            raw_t_s=action_t.copy(), raw_q=column(self.actions, 2),
            accepted=self.accepted, rejected=self.rejected,
            request_times_s=np.array(self.requests, dtype=float),
            starvation_times_s=np.array(self.starvations, dtype=float), states=self.states,
            valid_chunks=self.valid_chunks, superseded=self.superseded,
            raw_held=np.array(self.raw_held, dtype=bool),
            num_clamped_samples=self.follower.num_clamped_samples)


# The demo imported the class under its first, private name.
_RawStitcher = RawStitcher


def chunk_from_recorded(recorded: RecordedChunk, config: LipoConfig) -> Chunk:
    """
    Map a recorded chunk's joints by name and validate it, as the chunk receiver does.

    Raises the ChunkError subclass that names the problem.
    """
    try:
        positions = np.asarray(recorded.positions, dtype=float)
    except (TypeError, ValueError):
        raise ChunkShapeError('positions are not a rectangular numeric array (points of '
                              'different lengths?)') from None
    names = getattr(recorded, 'joint_names', None)
    if names is not None and positions.size:
        names = list(names)
        columns = map_joint_names(names, config.joint_names)
        if positions.ndim != 2 or positions.shape[1] != len(names):
            raise ChunkShapeError(f'positions have shape {positions.shape} for {len(names)} '
                                  f'joint names')
        positions = positions[:, columns]
    return validate_chunk(positions, float(recorded.obs_s), config,
                          getattr(recorded, 'time_from_start_s', None))


def active_window(result: OfflineResult) -> tuple:
    """
    Return (start_s, end_s): first valid chunk's observation to the last one's final action.

    Outside this window both the raw stitching and the plan hold still by construction, so
    motion metrics are taken inside it. (0, 0) without valid chunks.
    """
    if not result.valid_chunks:
        return 0.0, 0.0
    dt = result.config.action_period_s
    start = min(c.obs_time_s for c in result.valid_chunks)
    end = max(c.obs_time_s + (c.num_steps - 1) * dt for c in result.valid_chunks)
    return start, end


def summarize(result: OfflineResult, stall_speed_rad_s: float = STALL_SPEED_RAD_S) -> Dict:
    """
    Return the raw-vs-LiPo numbers the replay and demo print (see ``format_summary``).

    Jerk is the third difference of positions: at the action rate for the raw stitching and
    the executed plan (same grid, comparable), and at the interpolator rate for the stream.
    """
    config = result.config
    dt = config.action_period_s
    start, end = active_window(result)
    in_window = ((result.action_t_s >= start - TIME_TOLERANCE_S)
                 & (result.action_t_s <= end + TIME_TOLERANCE_S))
    in_stream = (result.t_s >= start - TIME_TOLERANCE_S) & (result.t_s <= end + TIME_TOLERANCE_S)
    raw_q, plan_q = result.raw_q[in_window], result.action_q[in_window]
    raw_jerk = metrics.jerk_stats(raw_q, dt)
    plan_jerk = metrics.jerk_stats(plan_q, dt)
    stream_jerk = metrics.jerk_stats(result.q[in_stream], 1.0 / result.rate_hz)
    solve_p50, solve_p99 = metrics.percentiles(result.solve_time_s, (50.0, 99.0))
    statuses: Dict[str, int] = {}
    for status in result.status:
        statuses[str(status)] = statuses.get(str(status), 0) + 1
    zones = result.max_eps_by_zone()
    with np.errstate(divide='ignore', invalid='ignore'):
        jerk_ratio = raw_jerk['rms'] / plan_jerk['rms']
    return {
        'window_s': (start, end),
        'raw_jerk': raw_jerk, 'plan_jerk': plan_jerk, 'stream_jerk': stream_jerk,
        'jerk_rms_ratio': float(jerk_ratio),
        'max_eps_blend_rad': zones['blend'], 'max_eps_path_rad': zones['path'],
        'eps_blend_bound_rad': config.array('eps_blend_rad'),
        'eps_path_bound_rad': config.array('eps_path_rad'),
        'eps_blend_fraction': _fraction_of_bound(zones['blend'], config.array('eps_blend_rad')),
        'eps_path_fraction': _fraction_of_bound(zones['path'], config.array('eps_path_rad')),
        'max_bound_excess_rad': result.max_bound_excess_rad(),
        'solve_time_p50_s': float(solve_p50), 'solve_time_p99_s': float(solve_p99),
        'solve_time_max_s': float(np.max(result.solve_time_s)) if result.accepted else math.nan,
        'statuses': dict(sorted(statuses.items())),
        'raw_stopped_s': metrics.stalled_time_s(raw_q, dt, stall_speed_rad_s),
        'plan_stopped_s': metrics.stalled_time_s(plan_q, dt, stall_speed_rad_s),
        # Raw execution stalls when it holds the end of a chunk with no newer one; LiPo when
        # it stands still while the raw chunks still move.
        'raw_stalled_s': float(np.count_nonzero(result.raw_held[in_window]) * dt),
        'plan_stalled_s': metrics.stalled_time_s(plan_q, dt, stall_speed_rad_s,
                                                 reference=raw_q),
        'stall_speed_rad_s': float(stall_speed_rad_s),
        'max_qdd_step_rad_s2': metrics.max_step_change(result.qdd),
        'accepted': len(result.accepted), 'rejects': result.rejects_by_reason,
        'superseded': len(result.superseded),
        'requests': int(result.request_times_s.size),
        'starvation_events': result.starvation_events,
        'smoothing_enabled': result.smoothing_enabled,
    }


def _fraction_of_bound(values: np.ndarray, bounds: np.ndarray) -> float:
    """Return the largest value / bound over joints with a bound > 0 (NaN if none)."""
    bounded = bounds > 0
    if not np.any(bounded):
        return math.nan
    return float(np.max(values[bounded] / bounds[bounded]))


def format_summary(summary: Dict) -> str:
    """Return the summary as a plain-text table (fixed-width, for a terminal or a README)."""
    def number(value, scale=1.0, digits=3):
        return 'n/a' if value is None or not np.isfinite(value) else f'{value * scale:.{digits}f}'

    raw, plan, stream = summary['raw_jerk'], summary['plan_jerk'], summary['stream_jerk']
    start, end = summary['window_s']
    lines = [
        f'motion from {start:.3f} s to {end:.3f} s'
        + ('' if summary['smoothing_enabled'] else '  (smoothing DISABLED: bypass)'),
        f'{"":34}{"raw chunks":>12}{"LiPo plan":>12}{"LiPo stream":>13}',
        f'{"RMS jerk (rad/s^3)":34}{number(raw["rms"], digits=1):>12}'
        f'{number(plan["rms"], digits=1):>12}{number(stream["rms"], digits=1):>13}',
        f'{"peak jerk (rad/s^3)":34}{number(raw["peak"], digits=1):>12}'
        f'{number(plan["peak"], digits=1):>12}{number(stream["peak"], digits=1):>13}',
        f'{"time stopped (s, < %.2f rad/s)" % summary["stall_speed_rad_s"]:34}'
        f'{number(summary["raw_stopped_s"]):>12}{number(summary["plan_stopped_s"]):>12}',
        f'{"time stalled (s)":34}'
        f'{number(summary["raw_stalled_s"]):>12}{number(summary["plan_stalled_s"]):>12}',
        '  (raw: holding a finished chunk, no newer one; LiPo: still while raw moves)',
        f'RMS jerk raw / LiPo plan: {number(summary["jerk_rms_ratio"], digits=1)}x '
        f'(raw and plan at the action rate, stream at the interpolator rate)',
        f'max |eps| blend zone: {number(np.max(summary["max_eps_blend_rad"]), digits=4)} rad '
        f'(bound {number(np.max(summary["eps_blend_bound_rad"]), digits=4)}; worst joint at '
        f'{number(summary["eps_blend_fraction"], 100, 0)}% of its bound)',
        f'max |eps| path:       {number(np.max(summary["max_eps_path_rad"]), digits=4)} rad '
        f'(bound {number(np.max(summary["eps_path_bound_rad"]), digits=4)}; worst joint at '
        f'{number(summary["eps_path_fraction"], 100, 0)}%); largest excess over a bound '
        f'{summary["max_bound_excess_rad"]:.1e} rad',
        f'solve time p50 / p99 / max (ms): {number(summary["solve_time_p50_s"], 1e3)} / '
        f'{number(summary["solve_time_p99_s"], 1e3)} / '
        f'{number(summary["solve_time_max_s"], 1e3)}  statuses {summary["statuses"]}',
        f'max |delta qdd| per stream tick (rad/s^2): '
        f'{number(summary["max_qdd_step_rad_s2"], digits=2)}',
        f'chunks accepted {summary["accepted"]}, rejected '
        f'{sum(summary["rejects"].values())} {summary["rejects"] or ""}'.rstrip()
        + (f', superseded {summary["superseded"]}' if summary.get('superseded') else '')
        + f'; requests {summary["requests"]}; starvation events '
          f'{summary["starvation_events"]}',
    ]
    return '\n'.join(lines)


__all__ = ['AcceptedChunk', 'ChunkSource', 'OfflineResult', 'OfflineRunner', 'RawStitcher',
           'RecordedChunk', 'RecordedStream', 'RejectedChunk', 'active_window',
           'chunk_from_recorded', 'format_summary', 'summarize']
