#!/usr/bin/env python3
"""
Motion quality at the 400 Hz output: LiPo against the usual ways of executing action chunks.

Every method runs on the same synthetic task streams (``lipo_ros.synthetic``: pick-and-place,
reaches and fast throws; per-chunk bias and drift, mode switches, noise; lognormal latency with
a cold start), each seed giving the same policy and latency model to every method, and each
method is measured on what it would send to the arm at 400 Hz:

(a) ``stop_and_go``: request, wait for the chunk, execute all H actions, request again.
(b) ``naive_switch``: LiPo's scheduler (a request every ``execution_horizon_steps``), each new
    chunk replaces the old one at the first step not yet committed; no blend, no QP, no jump
    limit (the timeline's bypass with the jump check out of the way).
(c) ``temporal_ensemble``: ACT temporal ensembling as LeRobot's ACTTemporalEnsembler: an
    inference at every action step, every action step the weighted mean of all predictions
    for it, weights exp(-0.01 i), i = 0 for the oldest.
(d) ``lerobot_async``: LeRobot async inference: an observation is sent when the action queue
    holds at most 0.5 H actions, and the new chunk's overlap with the queue is merged as
    0.3 old + 0.7 new (the default ``weighted_average``).
(e) ``linear_blend``: LiPo with the QP's bounds at zero: freeze, linear blend, new chunk.
(f) ``lipo_linear``: LiPo's plan, joined linearly between action samples at 400 Hz.
(g) ``lipo_quintic``: LiPo as the package runs it (``OfflineRunner``: Timeline + PlanFollower).

How the 400 Hz stream is made is kept apart from how chunks are stitched: (a)-(e) and (g) all
use the package's C2 quintic (``QuinticSpline`` through the stitched action sequence for the
methods implemented here, ``PlanFollower`` inside ``OfflineRunner`` for (b), (e), (g); both
give the same spline between plan switches), (f) is linear on purpose. Every method obeys the
same commit rule: a chunk arriving at t can change only action steps after
``floor((t + commit_lookahead_s) / dt) + 2``, the samples a quintic interpolator may already
have used, so each stream is one that a causal 400 Hz interpolator could have produced.

Latency, modelled honestly for each method:

- (a) blocks: the arm holds while each inference runs, and the task waits for it (the policy
  is asked at the task phase the arm reached: a real scene waits for a stopped arm), so its
  tracking error is taken against the true motion at its own phase, and its stall shows as
  time stalled and a later completion.
- (c) cannot run an inference per 33 ms step with ~0.1 s inference unless the server runs them
  in parallel. It is given exactly that (the most favourable reading): one inference starts at
  every action step and its prediction joins the ensemble when it arrives, a latency later;
  actions for steps already committed are dropped. A single sequential GPU would give it one
  prediction per latency instead.
- (d) has one inference in flight at a time (LeRobot's server keeps only the newest pending
  observation); duplicate inferences while the queue is below the threshold are not charged.

Metrics (per stream; the table shows the median over streams, ratios are to naive switching):
RMS and peak jerk (third differences at 400 Hz, rad/s^3); acceleration discontinuity at seams
(the largest change of 400 Hz acceleration between two ticks within two action periods of the
step where a new chunk takes effect, rad/s^2, median over seams and the worst); max deviation
from the policy's actions (at each action step, the distance to the nearest action for that
step among the chunks that arrived in time to change it: 0 for following some policy output
exactly, half the gap in the middle of a blend, more for an average of modes that no
inference asked for); tracking error against the true motion (RMS and max over samples and
joints); time stalled (arm slower than 0.02 rad/s on every joint while the true motion at its
phase moves faster); inference calls per second.

Run ``python benchmarks/bench_motion.py --out results.json --plot fig.png``; ``--quick`` is
the smoke version for CI (two short streams, a few seconds).
"""

import argparse
from dataclasses import asdict, dataclass, field
import json
import math
import os
from pathlib import Path
import platform
import sys
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from lipo_ros import metrics
from lipo_ros.core.config import LipoConfig
from lipo_ros.core.spline import QuinticSpline
from lipo_ros.offline import OfflineResult, OfflineRunner, STALL_SPEED_RAD_S
from lipo_ros.synthetic import (ClosedLoopPolicySource, joint_names, LatencyModel, make_policy,
                                PolicyErrors, swing_joints, SyntheticPolicy)
import numpy as np

OUTPUT_RATE_HZ = 400.0
TEMPORAL_ENSEMBLE_COEFF = 0.01
LEROBOT_QUEUE_THRESHOLD = 0.5
LEROBOT_OLD_WEIGHT = 0.3
# Float sums of simulated periods: times this close count as equal.
TIME_TOLERANCE_S = 1e-9
# The seam window: two action periods either side of the first step a new chunk changed.
SEAM_WINDOW_STEPS = 2

METHODS: Tuple[Tuple[str, str], ...] = (
    ('stop_and_go', '(a) sync stop-and-go'),
    ('naive_switch', '(b) naive switch'),
    ('temporal_ensemble', '(c) ACT temporal ens.'),
    ('lerobot_async', '(d) LeRobot async avg'),
    ('linear_blend', '(e) linear blend only'),
    ('lipo_linear', '(f) LiPo + linear'),
    ('lipo_quintic', '(g) LiPo + quintic'),
)

# (key, column title, format) of the printed table; every key is also in the JSON.
TABLE_COLUMNS = (
    ('rms_jerk', 'RMS jerk', '{:.4g}'),
    ('peak_jerk', 'peak jerk', '{:.4g}'),
    ('seam_accel_jump_median', 'seam dA med', '{:.3g}'),
    ('seam_accel_jump_max', 'seam dA max', '{:.3g}'),
    ('max_policy_deviation', 'max dev pol', '{:.3f}'),
    ('tracking_rms', 'track RMS', '{:.4f}'),
    ('tracking_max', 'track max', '{:.3f}'),
    ('stalled_s', 'stalled s', '{:.2f}'),
    ('calls_per_s', 'calls/s', '{:.2f}'),
)

# Ratios to naive switching are printed for these; naive switching follows the policy's
# actions exactly (deviation ~0) and never stalls, so a ratio would say nothing there.
RATIO_KEYS = ('rms_jerk', 'peak_jerk', 'seam_accel_jump_median', 'seam_accel_jump_max',
              'tracking_rms', 'tracking_max', 'calls_per_s')


@dataclass
class UsedChunk:
    """A chunk a method took in: action k is meant for ``start_s + k * dt``."""

    start_s: float
    arrival_s: float
    positions: np.ndarray


@dataclass
class MethodRun:
    """What one method sent to the arm at 400 Hz, and what it needed to know to do it."""

    t_s: np.ndarray
    q: np.ndarray
    phase_s: np.ndarray
    seam_times_s: List[float]
    used: List[UsedChunk]
    inference_calls: int
    completion_s: float
    extra: Dict[str, object] = field(default_factory=dict)


@dataclass(frozen=True)
class Setup:
    """One stream: its policy and latency model, and the shared timing parameters."""

    policy: SyntheticPolicy
    latency: LatencyModel
    config: LipoConfig
    end_s: float

    @property
    def dt(self) -> float:
        """Return the action period."""
        return self.config.action_period_s

    @property
    def horizon(self) -> int:
        """Return the chunk length H."""
        return self.config.chunk_length_steps

    @property
    def q0(self) -> np.ndarray:
        """Return where every method starts: the true motion's start."""
        return self.policy.true_positions([0.0])[0]

    def first_free_step(self, arrival_s: float) -> int:
        """Return the first action step a chunk arriving at ``arrival_s`` may change."""
        lookahead = self.config.commit_lookahead_s
        return int(math.floor((arrival_s + lookahead) / self.dt + 1e-7)) + 3

    def output_times(self, end_s: Optional[float] = None) -> np.ndarray:
        """Return the 400 Hz tick times from 0 to ``end_s`` (default the stream's end)."""
        end = self.end_s if end_s is None else end_s
        return np.arange(int(math.floor(end * OUTPUT_RATE_HZ + 1e-6)) + 1) / OUTPUT_RATE_HZ


def spline_output(setup: Setup, actions: np.ndarray, end_s: float) -> Tuple[np.ndarray, ...]:
    """Return (t, q) of the C2 quintic through an action sequence on the grid k * dt."""
    times = setup.output_times(end_s)
    spline = QuinticSpline.through_samples(0.0, setup.dt, actions)
    return times, spline.evaluate_many(times)[0]


# --------------------------------------------------------------------------------- methods
def run_stop_and_go(setup: Setup) -> MethodRun:
    """Run (a): request, wait (holding), execute the whole chunk, request again."""
    dt, horizon = setup.dt, setup.horizon
    phase = {'now': 0.0}
    source = ClosedLoopPolicySource(setup.policy, setup.latency, phase_of=lambda t: phase['now'])
    actions: List[np.ndarray] = []
    phases: List[float] = []
    held, held_phase = setup.q0, 0.0
    task_phase = 0.0
    used, seams = [], []
    motion_end = setup.policy.motion.duration_s
    while task_phase < motion_end:
        request_step = len(actions)
        phase['now'] = task_phase
        answer = source.on_request(request_step * dt)
        source.arrivals_until(answer.arrival_s)
        first = max(request_step, setup.first_free_step(answer.arrival_s))
        while len(actions) < first:
            actions.append(held)
            phases.append(held_phase)
        for k in range(horizon):
            actions.append(answer.positions[k])
            phases.append(task_phase + k * dt)
        used.append(UsedChunk(first * dt, answer.arrival_s, answer.positions))
        seams.append(first * dt)
        held, held_phase = answer.positions[-1], task_phase + (horizon - 1) * dt
        task_phase += horizon * dt
    completion_s = (len(actions) - 1) * dt
    settle_steps = int(math.ceil(0.5 / dt))
    actions.extend([held] * settle_steps)
    phases.extend([held_phase] * settle_steps)
    end_s = (len(actions) - 1) * dt
    times, q = spline_output(setup, np.array(actions), end_s)
    phase_s = np.interp(times, dt * np.arange(len(phases)), phases)
    return MethodRun(times, q, phase_s, seams, used, source.num_requests, completion_s)


def run_temporal_ensemble(setup: Setup) -> MethodRun:
    """Run (c): an inference per action step, pipelined; each step the weighted mean."""
    dt, horizon = setup.dt, setup.horizon
    source = ClosedLoopPolicySource(setup.policy, setup.latency)
    num_steps = int(math.floor(setup.end_s / dt + 1e-7)) + 1
    predictions = []
    for step in range(num_steps):
        answer = source.on_request(step * dt)
        predictions.append((setup.first_free_step(answer.arrival_s), answer))
    weights = np.exp(-TEMPORAL_ENSEMBLE_COEFF * np.arange(horizon))
    actions = np.empty((num_steps, setup.q0.size))
    last = setup.q0
    for step in range(num_steps):
        # Oldest observation first: i = 0 gets weight 1 (the ensembler's order).
        rows = [answer.positions[step - origin]
                for origin in range(max(0, step - horizon + 1), step + 1)
                for first, answer in (predictions[origin],) if first <= step]
        if rows:
            last = weights[:len(rows)] @ np.array(rows) / weights[:len(rows)].sum()
        actions[step] = last
    source.arrivals_until(math.inf)
    seams = sorted({first * dt for first, _ in predictions if first < num_steps})
    used = [UsedChunk(origin * dt, answer.arrival_s, answer.positions)
            for origin, (_, answer) in enumerate(predictions)]
    times, q = spline_output(setup, actions, setup.end_s)
    return MethodRun(times, q, times.copy(), seams, used, source.num_requests, setup.end_s)


def run_lerobot_async(setup: Setup) -> MethodRun:
    """Run (d): queue-threshold requests; overlaps merged as 0.3 old + 0.7 new."""
    dt, horizon = setup.dt, setup.horizon
    source = ClosedLoopPolicySource(setup.policy, setup.latency)
    num_steps = int(math.floor(setup.end_s / dt + 1e-7)) + 1
    queue: Dict[int, np.ndarray] = {}
    actions = np.empty((num_steps, setup.q0.size))
    last = setup.q0
    used, seams = [], []
    for step in range(num_steps):
        for answer in source.arrivals_until(step * dt):
            origin = int(round(answer.obs_s / dt))
            first = max(step, setup.first_free_step(answer.arrival_s))
            for k in range(max(0, first - origin), horizon):
                target = origin + k
                new = answer.positions[k]
                queue[target] = (LEROBOT_OLD_WEIGHT * queue[target]
                                 + (1 - LEROBOT_OLD_WEIGHT) * new) if target in queue else new
            used.append(UsedChunk(origin * dt, answer.arrival_s, answer.positions))
            seams.append(first * dt)
        if step in queue:
            last = queue.pop(step)
        actions[step] = last
        waiting = sum(1 for target in queue if target > step)
        if source.outstanding == 0 and waiting / horizon <= LEROBOT_QUEUE_THRESHOLD:
            source.on_request(step * dt)
    times, q = spline_output(setup, actions, setup.end_s)
    return MethodRun(times, q, times.copy(), seams, used, source.num_requests, setup.end_s)


def run_offline(setup: Setup, config: LipoConfig, smoothing_enabled: bool
                ) -> Tuple[OfflineResult, ClosedLoopPolicySource]:
    """
    Run the package's OfflineRunner on the stream with ``config``.

    The QP runs without its wall-clock time limit: simulated time stands still while it
    solves, and a limit would make the motion depend on how busy this machine is (a solve
    past the limit falls back to the blended reference). How many solves took longer than the
    node's limit is reported instead (``slow_solves``); real-time behaviour is bench_runtime's.
    """
    source = ClosedLoopPolicySource(setup.policy, setup.latency)
    runner = OfflineRunner(config, rate_hz=OUTPUT_RATE_HZ, smoothing_enabled=smoothing_enabled)
    # The runner's own timeline: the config's QP rounds, no wall-clock QP budget.
    result = runner.run(source, t_start_s=0.0, q0=setup.q0, end_s=setup.end_s)
    return result, source


def method_run_from_result(setup: Setup, result: OfflineResult, source: ClosedLoopPolicySource,
                           interpolation: str) -> MethodRun:
    """Turn an OfflineResult into a MethodRun (the plan joined linearly for 'linear')."""
    dt = setup.dt
    if interpolation == 'linear':
        times = result.t_s
        q = np.column_stack([np.interp(times, result.action_t_s, result.action_q[:, j])
                             for j in range(result.action_q.shape[1])])
    else:
        times, q = result.t_s, result.q
    used, seams = [], []
    for accepted in result.accepted:
        plan = accepted.outcome.plan
        used.append(UsedChunk(plan.start_time_s, accepted.arrival_s, accepted.outcome.q_new))
        seams.append(plan.start_time_s + (accepted.outcome.delay_steps + 1) * dt)
    extra = {'accepted': len(result.accepted), 'rejected': result.rejects_by_reason,
             'starvation_events': result.starvation_events,
             'solver_statuses': sorted(set(result.status.tolist())),
             'fallbacks': int(sum(a.used_fallback for a in result.accepted)),
             'slow_solves': int(np.count_nonzero(
                 result.solve_time_s > setup.config.solver_time_limit_s))}
    return MethodRun(times, q, times.copy(), seams, used, int(result.request_times_s.size),
                     setup.end_s, extra)


def lipo_runs(setup: Setup) -> Dict[str, MethodRun]:
    """Run (b), (e), (f), (g) through the package; (f) and (g) share one run."""
    config = setup.config
    runs = {}
    # No jump limit: a naive executor takes whatever chunk comes.
    naive = config.replace(max_chunk_jump_rad=1e6)
    result, source = run_offline(setup, naive, smoothing_enabled=False)
    runs['naive_switch'] = method_run_from_result(setup, result, source, 'quintic')
    blend_only = config.replace(eps_blend_rad=0.0, eps_path_rad=0.0)
    result, source = run_offline(setup, blend_only, smoothing_enabled=True)
    runs['linear_blend'] = method_run_from_result(setup, result, source, 'quintic')
    result, source = run_offline(setup, config, smoothing_enabled=True)
    runs['lipo_quintic'] = method_run_from_result(setup, result, source, 'quintic')
    runs['lipo_linear'] = method_run_from_result(setup, result, source, 'linear')
    solve_ms = 1e3 * result.solve_time_s
    runs['lipo_quintic'].extra['solve_ms_p50_p99'] = (
        [float(v) for v in np.percentile(solve_ms, [50, 99])] if solve_ms.size else [])
    return runs


RUNNERS: Dict[str, Callable[[Setup], MethodRun]] = {
    'stop_and_go': run_stop_and_go,
    'temporal_ensemble': run_temporal_ensemble,
    'lerobot_async': run_lerobot_async,
}


# --------------------------------------------------------------------------------- metrics
def seam_acceleration_jumps(run: MethodRun, dt: float) -> np.ndarray:
    """Return, per seam, the largest tick-to-tick acceleration change near it (rad/s^2)."""
    tick = 1.0 / OUTPUT_RATE_HZ
    jumps = []
    for seam_s in run.seam_times_s:
        first = int(math.floor((seam_s - SEAM_WINDOW_STEPS * dt) / tick))
        last = int(math.ceil((seam_s + SEAM_WINDOW_STEPS * dt) / tick))
        indices = np.arange(max(first, 2), min(last, run.q.shape[0] - 2) + 1)
        if indices.size == 0:
            continue
        window = metrics.acceleration_seam_jumps(run.q, tick, indices)
        jumps.append(float(np.nanmax(window)))
    return np.array(jumps)


def policy_deviation(run: MethodRun, setup: 'Setup') -> float:
    """
    Return the largest distance from the output to what any arrived chunk asked for (rad).

    At every action step the output is compared with each chunk that had arrived early enough
    to change that step (the commit rule) and has an action for it; the nearest one counts
    (max over joints). Following any one policy
    output exactly scores 0; blending two outputs scores up to half their gap; an average of
    two modes that neither asked for scores the distance to the nearer mode.
    """
    dt = setup.dt
    num_steps = int(math.floor(run.t_s[-1] / dt + 1e-7)) + 1
    action_times = dt * np.arange(num_steps)
    output = np.column_stack([np.interp(action_times, run.t_s, run.q[:, j])
                              for j in range(run.q.shape[1])])
    nearest = np.full(num_steps, np.inf)
    for chunk in run.used:
        origin = int(round(chunk.start_s / dt))
        first = max(origin, setup.first_free_step(chunk.arrival_s), 0)
        last = min(origin + chunk.positions.shape[0] - 1, num_steps - 1)
        if last < first:
            continue
        steps = np.arange(first, last + 1)
        distance = np.max(np.abs(output[steps] - chunk.positions[steps - origin]), axis=1)
        nearest[steps] = np.minimum(nearest[steps], distance)
    covered = np.isfinite(nearest)
    return float(np.max(nearest[covered])) if np.any(covered) else math.nan


def measure(run: MethodRun, setup: Setup) -> Dict[str, float]:
    """Return every metric of one method on one stream (see the module docstring)."""
    tick = 1.0 / OUTPUT_RATE_HZ
    jerk = metrics.jerk_stats(run.q, tick)
    seams = seam_acceleration_jumps(run, setup.dt)
    truth, truth_velocity = setup.policy.motion.evaluate(run.phase_s, derivatives=1)
    error = np.abs(run.q - truth)
    output_speed = np.max(np.abs(metrics.velocity(run.q, tick)), axis=1)
    # The true motion's speed at the phase each output interval is in.
    true_speed = np.max(np.abs(0.5 * (truth_velocity[1:] + truth_velocity[:-1])), axis=1)
    stalled = (output_speed < STALL_SPEED_RAD_S) & (true_speed >= STALL_SPEED_RAD_S)
    duration = float(run.t_s[-1] - run.t_s[0])
    return {
        'rms_jerk': jerk['rms'],
        'peak_jerk': jerk['peak'],
        'seam_accel_jump_median': float(np.median(seams)) if seams.size else math.nan,
        'seam_accel_jump_max': float(np.max(seams)) if seams.size else math.nan,
        'num_seams': int(len(run.seam_times_s)),
        'max_policy_deviation': policy_deviation(run, setup),
        'tracking_rms': float(np.sqrt(np.mean(error ** 2))),
        'tracking_max': float(np.max(error)),
        'stalled_s': float(np.count_nonzero(stalled) * tick),
        'inference_calls': int(run.inference_calls),
        'calls_per_s': run.inference_calls / duration,
        'duration_s': duration,
        'completion_s': float(run.completion_s),
    }


def truth_reference(setup: Setup) -> Dict[str, float]:
    """Return the true motion's own jerk at 400 Hz (the floor no method can beat by much)."""
    times = setup.output_times()
    jerk = metrics.jerk_stats(setup.policy.true_positions(times), 1.0 / OUTPUT_RATE_HZ)
    return {'rms_jerk': jerk['rms'], 'peak_jerk': jerk['peak']}


# ---------------------------------------------------------------------------------- driver
def make_setup(seed: int, duration_s: float, num_joints: int,
               errors: PolicyErrors = PolicyErrors(),
               latency: LatencyModel = LatencyModel()) -> Setup:
    """Return the stream for ``seed`` (default errors and latency) with LiPo's defaults."""
    config = LipoConfig(joint_names=tuple(joint_names(num_joints)))
    policy = make_policy(seed, duration_s, num_joints, errors=errors,
                         horizon_steps=config.chunk_length_steps,
                         action_period_s=config.action_period_s)
    return Setup(policy=policy, latency=latency, config=config, end_s=policy.motion.duration_s)


# The generator's choices the comparison could hinge on, each changed alone (--sensitivity).
SENSITIVITY_VARIANTS: Tuple[Tuple[str, PolicyErrors, LatencyModel], ...] = (
    ('defaults', PolicyErrors(), LatencyModel()),
    ('no per-action noise', PolicyErrors(noise_std_rad=0.0), LatencyModel()),
    ('noise 3 mrad', PolicyErrors(noise_std_rad=0.003), LatencyModel()),
    ('errors independent per inference (tau 0.01 s)',
     PolicyErrors(error_correlation_time_s=0.01), LatencyModel()),
    ('errors slow (tau 2 s)', PolicyErrors(error_correlation_time_s=2.0), LatencyModel()),
    ('bias 0.03 rad', PolicyErrors(bias_std_rad=0.03), LatencyModel()),
    ('no mode switches', PolicyErrors(mode_rate_per_s=0.0), LatencyModel()),
    ('latency median 0.3 s', PolicyErrors(), LatencyModel(median_s=0.3)),
)
SENSITIVITY_METHODS = ('naive_switch', 'temporal_ensemble', 'lerobot_async', 'linear_blend',
                       'lipo_quintic')


def run_sensitivity(num_seeds: int, duration_s: float, num_joints: int) -> List[Dict]:
    """Return, per variant, median RMS jerk and tracking per method and LiPo's two ratios."""
    rows = []
    for label, errors, latency in SENSITIVITY_VARIANTS:
        per_stream = [run_stream(make_setup(seed, duration_s, num_joints, errors, latency))[1]
                      for seed in range(num_seeds)]
        table = median_table(per_stream)
        row = {'variant': label,
               'rms_jerk': {m: table[m]['rms_jerk'] for m in SENSITIVITY_METHODS},
               'tracking_rms': {m: table[m]['tracking_rms'] for m in SENSITIVITY_METHODS},
               'rejected': int(sum(sum(s['lipo_quintic']['rejected'].values())
                                   for s in per_stream)),
               'starvation_events': int(sum(s['lipo_quintic']['starvation_events']
                                            for s in per_stream))}
        jerk = row['rms_jerk']
        row['lipo_over_naive'] = jerk['lipo_quintic'] / jerk['naive_switch']
        row['lipo_over_ensemble'] = jerk['lipo_quintic'] / jerk['temporal_ensemble']
        rows.append(row)
        print(f'  {label:46}{jerk["naive_switch"]:>8.0f}{jerk["temporal_ensemble"]:>8.0f}'
              f'{jerk["lerobot_async"]:>8.0f}{jerk["linear_blend"]:>8.0f}'
              f'{jerk["lipo_quintic"]:>8.0f}{row["lipo_over_naive"]:>10.3f}'
              f'{row["lipo_over_ensemble"]:>9.2f}{row["tracking_rms"]["temporal_ensemble"]:>10.4f}'
              f'{row["tracking_rms"]["lipo_quintic"]:>10.4f}{row["rejected"]:>5}'
              f'{row["starvation_events"]:>5}', flush=True)
    return rows


def run_stream(setup: Setup) -> Tuple[Dict[str, MethodRun], Dict[str, Dict[str, float]]]:
    """Run every method on one stream; return the runs and their metrics."""
    runs: Dict[str, MethodRun] = {}
    wall: Dict[str, float] = {}
    for name, runner in RUNNERS.items():
        start = time.perf_counter()
        runs[name] = runner(setup)
        wall[name] = time.perf_counter() - start
    start = time.perf_counter()
    runs.update(lipo_runs(setup))
    wall['package_runs'] = time.perf_counter() - start
    results = {}
    for name, _ in METHODS:
        results[name] = measure(runs[name], setup)
        results[name].update(runs[name].extra)
    results['_wall_s'] = wall
    results['_truth'] = truth_reference(setup)
    results['_episodes'] = len(setup.policy.episodes)
    return runs, results


def median_table(per_stream: List[Dict]) -> Dict[str, Dict[str, float]]:
    """Return the median over streams of every numeric metric, per method."""
    table = {}
    for name, _ in METHODS:
        table[name] = {}
        for key in per_stream[0][name]:
            values = [stream[name][key] for stream in per_stream]
            if all(isinstance(v, (int, float)) for v in values):
                table[name][key] = float(np.nanmedian(np.array(values, dtype=float)))
    table['true_motion'] = {key: float(np.median([s['_truth'][key] for s in per_stream]))
                            for key in per_stream[0]['_truth']}
    return table


def ratios_to_naive(table: Dict[str, Dict[str, float]]) -> Dict[str, Dict[str, float]]:
    """Return each method's median metrics divided by naive switching's."""
    naive = table['naive_switch']
    ratios = {}
    for name, _ in METHODS:
        ratios[name] = {}
        for key, _, _ in TABLE_COLUMNS:
            if key not in RATIO_KEYS:
                continue
            base = naive.get(key, math.nan)
            value = table[name].get(key, math.nan)
            ratios[name][key] = value / base if base not in (0.0,) and np.isfinite(base) \
                else math.nan
    return ratios


def check_targets(table: Dict, per_stream: List[Dict]) -> List[Dict]:
    """Return the issue's targets with the measured values and whether each was met."""
    lipo, naive = table['lipo_quintic'], table['naive_switch']
    ensemble = table['temporal_ensemble']
    per_stream_jerk_ratio = [s['lipo_quintic']['rms_jerk'] / s['naive_switch']['rms_jerk']
                             for s in per_stream]
    targets = [
        {'name': 'LiPo + quintic RMS jerk <= 1/5 of naive switching',
         'value': lipo['rms_jerk'] / naive['rms_jerk'], 'limit': 0.2,
         'streams_met': int(sum(r <= 0.2 for r in per_stream_jerk_ratio))},
        {'name': 'LiPo + quintic RMS jerk lower than temporal ensembling',
         'value': lipo['rms_jerk'] / ensemble['rms_jerk'], 'limit': 1.0,
         'streams_met': int(sum(s['lipo_quintic']['rms_jerk'] < s['temporal_ensemble']['rms_jerk']
                                for s in per_stream))},
        {'name': 'LiPo inference calls <= 1/20 of temporal ensembling',
         'value': lipo['calls_per_s'] / ensemble['calls_per_s'], 'limit': 0.05,
         'streams_met': int(sum(s['lipo_quintic']['calls_per_s']
                                <= 0.05 * s['temporal_ensemble']['calls_per_s']
                                for s in per_stream))},
    ]
    for target in targets:
        strict = target['limit'] == 1.0
        value = target['value']
        target['met'] = bool(value < target['limit'] if strict else value <= target['limit'])
        target['streams'] = len(per_stream)
    return targets


def machine_description() -> Dict[str, object]:
    """Return what the numbers were measured on."""
    cpu = platform.processor() or 'unknown'
    try:
        with open('/proc/cpuinfo') as cpuinfo:
            names = [line.split(':', 1)[1].strip() for line in cpuinfo
                     if line.startswith('model name')]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    import osqp
    import scipy
    return {
        'platform': platform.platform(), 'cpu': cpu, 'cpus': os.cpu_count(),
        'python': platform.python_version(), 'numpy': np.__version__,
        'scipy': scipy.__version__, 'osqp': getattr(osqp, '__version__', 'unknown'),
        'load_average': [round(v, 2) for v in os.getloadavg()],
    }


def format_table(table: Dict, ratios: Dict) -> str:
    """Return the medians (with ratios to naive switching) as a fixed-width table."""
    header = f'{"method":24}' + ''.join(f'{title:>13}' for _, title, _ in TABLE_COLUMNS)
    lines = [header]
    for name, label in METHODS:
        row = f'{label:24}'
        ratio_row = f'{"  x naive":24}'
        for key, _, style in TABLE_COLUMNS:
            value = table[name].get(key, math.nan)
            row += f'{style.format(value):>13}'
            ratio = ratios[name].get(key, math.nan)
            ratio_row += f'{"" if not np.isfinite(ratio) else f"{ratio:.3g}":>13}'
        lines += [row, ratio_row]
    truth = table['true_motion']
    lines.append(f'{"true motion":24}{truth["rms_jerk"]:>13.4g}{truth["peak_jerk"]:>13.4g}')
    return '\n'.join(lines)


def plot_stream(runs: Dict[str, MethodRun], setup: Setup, path: str) -> None:
    """
    Save position / velocity / acceleration / jerk of one joint around the first throw.

    One column per method, the true motion in grey behind each; rows share their y range,
    set by the quintic methods, so (f)'s linear spikes are clipped (their size is in the table).
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    joint = swing_joints(setup.policy.num_arm_joints)[2]
    times = setup.output_times()
    _, truth_velocity = setup.policy.motion.evaluate(times, derivatives=1)
    fast = np.flatnonzero(np.abs(truth_velocity[:, joint]) > 2.0)
    centre = times[fast[0]] if fast.size else 0.5 * setup.end_s
    start, end = centre - 1.5, centre + 1.5
    tick = 1.0 / OUTPUT_RATE_HZ

    def derivatives(t, q):
        inside = (t >= start) & (t <= end)
        velocity = np.gradient(q, tick)
        acceleration = np.gradient(velocity, tick)
        jerk = np.gradient(acceleration, tick)
        return t[inside], [x[inside] for x in (q, velocity, acceleration, jerk)]

    series = {name: derivatives(runs[name].t_s, runs[name].q[:, joint]) for name, _ in METHODS}
    # Each method against the true motion at its own task phase (stop-and-go falls behind).
    truths = {name: derivatives(runs[name].t_s,
                                setup.policy.true_positions(runs[name].phase_s)[:, joint])
              for name, _ in METHODS}
    figure, axes = plt.subplots(4, len(METHODS), figsize=(26, 11), sharex=True, sharey='row')
    colours = plt.get_cmap('tab10')
    for column, (name, label) in enumerate(METHODS):
        t, values = series[name]
        truth_t, truth = truths[name]
        for row in range(4):
            axis = axes[row, column]
            axis.plot(truth_t, truth[row], color='black', linewidth=2.5, alpha=0.25)
            axis.plot(t, values[row], color=colours(column), linewidth=0.9)
            axis.grid(alpha=0.3)
        axes[0, column].set_title(label, fontsize=10)
        axes[3, column].set_xlabel('time (s)')
    for row in range(4):
        bound = max(np.max(np.abs(series[name][1][row])) for name, _ in METHODS
                    if name != 'lipo_linear')
        axes[row, 0].set_ylim(-0.05 * bound if row == 0 else -1.05 * bound, 1.05 * bound)
        if row == 0:
            low = min(np.min(series[name][1][0]) for name, _ in METHODS)
            high = max(np.max(series[name][1][0]) for name, _ in METHODS)
            margin = 0.05 * (high - low)
            axes[0, 0].set_ylim(low - margin, high + margin)
    for row, label in enumerate(('position (rad)', 'velocity (rad/s)',
                                 'acceleration (rad/s$^2$)', 'jerk (rad/s$^3$)')):
        axes[row, 0].set_ylabel(label)
    figure.suptitle(f'stream (seed) {setup.policy.seed}, joint {joint + 1} (wrist pitch) '
                    'around the first throw: 400 Hz output of each method (colour), true motion '
                    'at its task phase (grey); derivatives by finite differences; (f) clipped')
    figure.tight_layout()
    figure.savefig(path, dpi=80)
    plt.close(figure)


def to_json(value):
    """Return value with numpy scalars and arrays turned into plain Python."""
    if isinstance(value, dict):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json(value.tolist())
    if isinstance(value, (np.floating, float)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the benchmark; return 0 (missed targets are printed, not an error)."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    parser.add_argument('--quick', action='store_true',
                        help='CI smoke run: 2 short streams (a few seconds)')
    parser.add_argument('--seeds', type=int, default=None,
                        help='number of streams (default 12, quick 2)')
    parser.add_argument('--duration', type=float, default=None,
                        help='task time per stream in s (default 30, quick 8)')
    parser.add_argument('--num-joints', type=int, default=7, choices=(6, 7))
    parser.add_argument('--out', help='write the results as JSON here')
    parser.add_argument('--plot', help='write the figure (PNG) of the first stream here')
    parser.add_argument('--latency-sweep', action='store_true',
                        help='also compare with (h) the paper offline at latencies of 1-9 '
                             'steps, +- 0 / 1 step of jitter')
    parser.add_argument('--recording', help='a demo recording (.npz) for the latency sweep '
                        '(e.g. demo_out/lipo_demo_recording.npz)')
    parser.add_argument('--sensitivity', action='store_true',
                        help='also rerun 6 streams of 20 s with each generator choice changed '
                             'alone (about a minute)')
    args = parser.parse_args(argv)
    num_seeds = args.seeds or (2 if args.quick else 12)
    duration_s = args.duration or (8.0 if args.quick else 30.0)

    machine = machine_description()
    print(f'machine: {machine["cpu"]}, {machine["cpus"]} CPUs, {machine["platform"]}, '
          f'Python {machine["python"]}, numpy {machine["numpy"]}, osqp {machine["osqp"]}, '
          f'load average {machine["load_average"]}')
    print(f'{num_seeds} streams of >= {duration_s:.0f} s task time, {args.num_joints} joints, '
          f'H = 50, dt = 1/30 s, output {OUTPUT_RATE_HZ:.0f} Hz; latency '
          f'{LatencyModel()}')

    started = time.perf_counter()
    per_stream, first_runs, first_setup = [], None, None
    for seed in range(num_seeds):
        setup = make_setup(seed, duration_s, args.num_joints)
        runs, results = run_stream(setup)
        results['_seed'] = seed
        results['_duration_s'] = setup.end_s
        per_stream.append(results)
        if first_runs is None:
            first_runs, first_setup = runs, setup
        lipo, naive = results['lipo_quintic'], results['naive_switch']
        solve_ms = '/'.join(f'{v:.2f}' for v in lipo['solve_ms_p50_p99'])
        limit_ms = 1e3 * setup.config.solver_time_limit_s
        print(f'  stream {seed}: {setup.end_s:.1f} s, {results["_episodes"]} mode episodes; '
              f'LiPo RMS jerk {lipo["rms_jerk"]:.4g} (naive {naive["rms_jerk"]:.4g}), '
              f'chunks {lipo["accepted"]} accepted, rejected {lipo["rejected"] or 0}, '
              f'starvation {lipo["starvation_events"]}, QP p50/p99 {solve_ms} ms, '
              f'{lipo["slow_solves"]} over the node\'s {limit_ms:g} ms limit')

    table = median_table(per_stream)
    ratios = ratios_to_naive(table)
    targets = check_targets(table, per_stream)
    print('\nmedians over streams (jerk rad/s^3, seam dA rad/s^2, deviation/tracking rad):')
    print(format_table(table, ratios))
    print('\ntargets:')
    for target in targets:
        verdict = 'met' if target['met'] else 'MISSED'
        print(f'  {verdict:6} {target["name"]}: {target["value"]:.3g} (limit '
              f'{target["limit"]:g}; met on {target["streams_met"]}/{target["streams"]} '
              f'streams)')

    sensitivity = None
    if args.sensitivity:
        print('\nsensitivity (6 streams of 20 s each; median RMS jerk in rad/s^3, tracking '
              'RMS in rad; rej / stv: LiPo chunks rejected / starvation events, all streams):')
        print(f'  {"variant":46}{"naive":>8}{"TE":>8}{"LeRobot":>8}{"blend":>8}{"LiPo":>8}'
              f'{"LiPo/nv":>10}{"LiPo/TE":>9}{"trk TE":>10}{"trk LiPo":>10}{"rej":>5}'
              f'{"stv":>5}')
        sensitivity = run_sensitivity(6, 20.0, args.num_joints)
    sweep = None
    if args.latency_sweep:
        sweep = run_latency_sweep(min(num_seeds, 6), min(duration_s, 20.0), args.num_joints,
                                  args.recording)
    elapsed = time.perf_counter() - started
    print(f'\nbenchmark time {elapsed:.1f} s')

    if args.plot:
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        plot_stream(first_runs, first_setup, args.plot)
        print(f'figure: {args.plot}')
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        report = {
            'benchmark': 'motion', 'quick': bool(args.quick), 'machine': machine,
            'settings': {'streams': num_seeds, 'duration_s': duration_s,
                         'num_joints': args.num_joints, 'output_rate_hz': OUTPUT_RATE_HZ,
                         'latency': asdict(LatencyModel()),
                         'policy_errors': asdict(PolicyErrors()),
                         'temporal_ensemble_coeff': TEMPORAL_ENSEMBLE_COEFF,
                         'lerobot_threshold': LEROBOT_QUEUE_THRESHOLD,
                         'lerobot_old_weight': LEROBOT_OLD_WEIGHT},
            'methods': dict(METHODS), 'medians': table, 'ratios_to_naive': ratios,
            'targets': targets, 'per_stream': per_stream, 'sensitivity': sensitivity,
            'latency_sweep': sweep,
            'elapsed_s': elapsed,
        }
        with open(args.out, 'w') as handle:
            json.dump(to_json(report), handle, indent=1)
        print(f'results: {args.out}')
    return 0


# --------------------------------------------------------------------------- latency sweep
# Chunks observed every SWEEP_OBSERVATION_STEPS steps (open loop, the same stream for both
# methods), arriving a fixed latency after their observation, +- jitter.
SWEEP_LATENCIES_STEPS = (1, 3, 5, 7, 9)
SWEEP_JITTER_STEPS = (0, 1)
SWEEP_OBSERVATION_STEPS = 25
SWEEP_TARGET_RATIO = 0.95


def paper_offline(chunks: Sequence, config: LipoConfig, q0: np.ndarray,
                  t_start_s: float) -> Tuple[np.ndarray, np.ndarray, List[float]]:
    """
    Return (t, q) at 30 Hz and the seam times of (h), the paper's offline stitching.

    Every chunk gets the fixed window t_d = max(delay_steps, ceil(latency / dt)) and blend end
    t_b = t_d + (blend_end_steps - delay_steps); the reference is frozen / blended / new as in
    the package, the QP is solved exactly (piqp at 1e-10, bench_qp.ExactSolver) with the same
    bounds and three executed samples of history, and the result replaces the sequence from
    the chunk's start on. Chunks are taken in arrival order; an off-grid observation is moved
    to the next grid step with the package's resampling (core.resample).
    """
    from bench_qp import ExactSolver
    from lipo_ros.core.qp import HISTORY_STEPS
    from lipo_ros.core.reference import build_reference
    from lipo_ros.core.resample import resample_by_fraction

    dt = config.action_period_s
    blend_length = config.blend_end_steps - config.delay_steps
    eps_blend, eps_path = config.array('eps_blend_rad'), config.array('eps_path_rad')
    sequence = [np.array(q0, dtype=float)] * (HISTORY_STEPS + 1)  # index n: t_start + (n-3) dt
    solvers: Dict[tuple, object] = {}
    seams = []
    for chunk in sorted(chunks, key=lambda c: c.arrival_s):
        offset = (chunk.obs_s - t_start_s) / dt
        start = int(math.ceil(offset - 1e-7))
        positions = np.asarray(chunk.positions, dtype=float)
        if start - offset > 1e-7:
            positions = resample_by_fraction(positions, (start - offset))
        steps = positions.shape[0]
        delay = max(config.delay_steps,
                    int(math.ceil((chunk.arrival_s - chunk.obs_s) / dt - 1e-9)))
        blend_end = delay + blend_length
        if blend_end > steps - 2:
            continue
        row = start + HISTORY_STEPS
        while len(sequence) < row + blend_end + 1:
            sequence.append(sequence[-1])
        past = np.array(sequence[row - HISTORY_STEPS:row + blend_end + 1])
        q_ref = build_reference(past[HISTORY_STEPS:], positions, delay, blend_end)
        x_ref = np.vstack([past[:HISTORY_STEPS], q_ref])
        bound = np.zeros_like(x_ref)
        bound[HISTORY_STEPS + delay + 1:HISTORY_STEPS + blend_end + 1] = eps_blend
        bound[HISTORY_STEPS + blend_end + 1:] = eps_path
        free_from = HISTORY_STEPS + delay + 1
        key = (x_ref.shape[0], free_from, x_ref.shape[1])
        if key not in solvers:
            solvers[key] = ExactSolver(*key)
        eps = solvers[key].solve(x_ref, free_from, -bound, bound)
        new = x_ref + eps
        del sequence[row:]
        sequence.extend(new[HISTORY_STEPS:])
        seams.append(t_start_s + (start + delay + 1) * dt)
    # The package's stop tail at the end, as lipo_ros's last plan has (an abrupt hold would
    # add a jerk that is not the method's).
    from lipo_ros.core.plan import stop_tail
    sequence.extend(stop_tail(np.array(sequence[-HISTORY_STEPS:]), config.stop_tail_steps))
    sequence.extend([sequence[-1]] * 20)
    q = np.array(sequence[HISTORY_STEPS:])
    return t_start_s + dt * np.arange(q.shape[0]), q, seams


def sweep_stream(chunks: Sequence, config: LipoConfig, q0: np.ndarray,
                 t_start_s: float) -> Dict[str, Dict[str, float]]:
    """Run lipo_ros and (h) on one recorded stream; return their 30 / 400 Hz metrics."""
    from lipo_ros.offline import RecordedChunk  # noqa: F401  (the stream's element type)

    dt = config.action_period_s
    tick = 1.0 / OUTPUT_RATE_HZ
    result = OfflineRunner(config, rate_hz=OUTPUT_RATE_HZ).run(
        _Recorded(chunks), t_start_s=t_start_s, q0=q0)
    # lipo_ros's 30 Hz plan (the samples the arm executed) and its 400 Hz stream.
    lipo_t30, lipo_q30 = result.action_t_s, result.action_q
    lipo_seams = [a.outcome.plan.start_time_s + (a.outcome.delay_steps + 1) * dt
                  for a in result.accepted if not a.outcome.ramp]
    paper_t30, paper_q30, paper_seams = paper_offline(chunks, config, q0, t_start_s)
    end_s = min(lipo_t30[-1], paper_t30[-1])
    spline = QuinticSpline.through_samples(paper_t30[0], dt, paper_q30)
    times = result.t_s[result.t_s <= end_s]
    paper_q400 = spline.evaluate_many(times)[0]
    lipo_q400 = result.q[:times.size]
    rows = {}
    for name, (t30, q30, q400, seams) in (
            ('lipo', (lipo_t30, lipo_q30, lipo_q400, lipo_seams)),
            ('paper', (paper_t30, paper_q30, paper_q400, paper_seams))):
        inside = t30 <= end_s
        run = MethodRun(times, q400, times.copy(), seams, [], 0, end_s)
        jumps = seam_acceleration_jumps(run, dt)
        rows[name] = {
            'rms_jerk_30hz': metrics.jerk_stats(q30[inside], dt)['rms'],
            'rms_jerk_400hz': metrics.jerk_stats(q400, tick)['rms'],
            'seam_accel_jump_max': float(np.max(jumps)) if jumps.size else math.nan,
        }
    rows['lipo']['starvation_events'] = result.starvation_events
    rows['lipo']['rejected'] = sum(result.rejects_by_reason.values())
    rows['lipo']['delays'] = sorted({a.outcome.delay_steps for a in result.accepted})
    return rows


class _Recorded:
    """A RecordedStream built lazily (imported here to keep the module's imports as they were)."""

    def __new__(cls, chunks):
        from lipo_ros.offline import RecordedStream
        return RecordedStream(list(chunks))


def synthetic_sweep_chunks(seed: int, duration_s: float, num_joints: int, latency_steps: float,
                           jitter_steps: float, config: LipoConfig) -> Tuple[list, np.ndarray]:
    """Return (chunks, q0): an open-loop stream of the synthetic policy at a given latency."""
    from lipo_ros.offline import RecordedChunk

    policy = make_policy(seed, duration_s, num_joints, horizon_steps=config.chunk_length_steps,
                         action_period_s=config.action_period_s)
    rng = np.random.default_rng(1000 + seed)
    dt = config.action_period_s
    chunks = []
    for k in range(int(policy.motion.duration_s / (SWEEP_OBSERVATION_STEPS * dt))):
        obs = (1 + k * SWEEP_OBSERVATION_STEPS) * dt
        latency = max(latency_steps + rng.uniform(-1, 1) * jitter_steps, 0.0) * dt
        chunks.append(RecordedChunk(arrival_s=obs + latency, obs_s=obs,
                                    positions=policy.chunk(obs)))
    return chunks, chunks[0].positions[0].copy()


def recorded_sweep_chunks(path: str, latency_steps: float, jitter_steps: float,
                          config: LipoConfig, seed: int = 0) -> Tuple[list, np.ndarray, float]:
    """Return (chunks, q0, t_start) of a recording with its arrivals set to a latency."""
    from lipo_ros.offline import RecordedChunk
    from lipo_ros.replay import load_npz

    stream = load_npz(path)
    rng = np.random.default_rng(seed)
    dt = config.action_period_s
    chunks = []
    for chunk in sorted(stream.chunks, key=lambda c: c.obs_s):
        latency = max(latency_steps + rng.uniform(-1, 1) * jitter_steps, 0.0) * dt
        chunks.append(RecordedChunk(arrival_s=chunk.obs_s + latency, obs_s=chunk.obs_s,
                                    positions=chunk.positions,
                                    joint_names=chunk.joint_names))
    # Keep only chunks observed after the previous one arrived, as the package's one
    # outstanding request would (a recording made at another latency has overlaps).
    kept, last_arrival = [], -math.inf
    for chunk in chunks:
        if chunk.obs_s >= last_arrival:
            kept.append(chunk)
            last_arrival = chunk.arrival_s
    return kept, np.array(kept[0].positions[0], dtype=float), kept[0].obs_s - dt


def run_latency_sweep(num_seeds: int, duration_s: float, num_joints: int,
                      recording: Optional[str]) -> List[Dict]:
    """Print and return lipo_ros / (h) ratios per latency and jitter, per stream family."""
    config = LipoConfig(joint_names=tuple(joint_names(num_joints)))
    rows = []
    families = [('synthetic', None)] + ([('recorded', recording)] if recording else [])
    print(f'\nlatency sweep: lipo_ros / (h) paper offline (exact QP, fixed window '
          f't_d = max({config.delay_steps}, ceil(L / dt)), t_b = t_d + '
          f'{config.blend_end_steps - config.delay_steps}); chunks observed every '
          f'{SWEEP_OBSERVATION_STEPS} steps; target <= {SWEEP_TARGET_RATIO} in every cell')
    print(f'  {"stream":10}{"L":>4}{"+-":>4}{"jerk30":>9}{"jerk400":>9}{"seam dA":>9}'
          f'{"lipo d":>12}{"stv":>5}{"rej":>5}  verdict')
    for family, path in families:
        for latency in SWEEP_LATENCIES_STEPS:
            for jitter in SWEEP_JITTER_STEPS:
                per_stream = []
                if family == 'synthetic':
                    for seed in range(num_seeds):
                        chunks, q0 = synthetic_sweep_chunks(seed, duration_s, num_joints,
                                                            latency, jitter, config)
                        per_stream.append(sweep_stream(chunks, config, q0, 0.0))
                else:
                    chunks, q0, t_start = recorded_sweep_chunks(path, latency, jitter, config)
                    stream_config = config
                    if chunks[0].joint_names is not None:
                        stream_config = config.replace(
                            joint_names=tuple(chunks[0].joint_names))
                    per_stream.append(sweep_stream(chunks, stream_config, q0, t_start))
                ratio = {key: float(np.median([s['lipo'][key] / s['paper'][key]
                                               for s in per_stream]))
                         for key in ('rms_jerk_30hz', 'rms_jerk_400hz', 'seam_accel_jump_max')}
                delays = sorted({d for s in per_stream for d in s['lipo']['delays']})
                starved = sum(s['lipo']['starvation_events'] for s in per_stream)
                rejected = sum(s['lipo']['rejected'] for s in per_stream)
                met = all(v <= SWEEP_TARGET_RATIO for v in ratio.values())
                print(f'  {family:10}{latency:>4}{jitter:>4}{ratio["rms_jerk_30hz"]:>9.3f}'
                      f'{ratio["rms_jerk_400hz"]:>9.3f}{ratio["seam_accel_jump_max"]:>9.3f}'
                      f'{str(delays[0]) + "-" + str(delays[-1]) if delays else "-":>12}'
                      f'{starved:>5}{rejected:>5}  {"met" if met else "MISSED"}', flush=True)
                rows.append({'family': family, 'latency_steps': latency, 'jitter_steps': jitter,
                             'ratios': ratio, 'delays': delays, 'starvation_events': starved,
                             'rejected': rejected, 'met': met,
                             'per_stream': per_stream})
    return rows


if __name__ == '__main__':
    sys.exit(main())
