#!/usr/bin/env python3
"""
Benchmark the LiPo jerk QP: lipo_ros's JerkSmoother against Clarabel, an exact solver, a floor.

    python benchmarks/bench_qp.py [--quick] [--out results.json] [--instances N]
                                  [--compare-with OTHER/lipo_ros/core/qp.py]

Solvers, all on the same random LiPo-like instances (smooth motion, a chunk switch that jumps by
0.01-0.1 rad per joint plus policy jitter, blended over 5 steps; the paper's delay window of 5
steps, blend bound 0.02 rad, path bound 0.003 rad):

* ``lipo_ros``: ``lipo_ros.core.qp.JerkSmoother`` with its defaults (OSQP rounds until the
  duality gap is certified within 1 %).
* ``lipo r1``: the same with ``max_rounds=1`` (``qp_max_rounds: 1``): a fixed 34 iterations.
* ``compare``: with ``--compare-with``, the defaults of the ``JerkSmoother`` in another copy of
  ``core/qp.py`` (e.g. the previous commit's), for before/after numbers from one run.
* ``clarabel``: the paper's solver at its default settings on the paper's form of the QP (every
  step a variable, the delay window as equality constraints), set up once per shape and then
  only updated, as a fair deployment would.
* ``exact``: piqp on the reduced QP at 1e-10 tolerances (also set up once, then updated): the
  reference that objective gaps are measured against.
* ``floor``: a prefactored banded Cholesky solve of the unconstrained problem (bounds ignored),
  i.e. the least work any method needs; its gap and violation are not meaningful.

Rows of 50 x 7 real-looking transitions follow (``transition_instance``: offsets of
0.02-0.2 rad on one or two joints, a gripper step, 0-5 mrad noise, delay 5-9 steps), then
``policy``: the QPs that the timeline actually poses while following ``lipo_ros.synthetic``'s
closed-loop policy (run through ``lipo_ros.offline.OfflineRunner``): smooth chunks whose
optimum removes nearly all of the reference's jerk, the hardest case for a relative gap.

The last row, ``limits on``, solves 50 x 7 transitions (offsets on one or two joints, noise)
with the example limits of config/lipo.yaml (2 rad/s, 20 rad/s^2 at 30 Hz) and motion whose
fastest joint peaks at 0.5-1.05x the velocity limit, so that many references break a limit a
little: ``JerkSmoother.solve_rate_limited`` at the default 20 ms budget against piqp with the
limits as inequalities (gaps over the instances piqp finds feasible), with the fallbacks, the
times the limits had to be dropped, and the largest limit excess of any answer that kept them.

Timing is interleaved: every instance is solved by every solver, in an order that rotates from
instance to instance, so that background load affects all solvers alike. Times are wall times
of one call from Python (``time.perf_counter``), including each method's own data preparation.
On the limits-on row the package's problems are set up for every shape first, as a node's
``Timeline`` does (at ``reset`` and in ``tick``, outside the chunk path), and each instance is
solved three ways:

* ``stream`` (the "median" / "p99" columns, the ones the targets apply to): what every chunk of
  a running stream pays. The smoother has solved the other instances before (its OSQP
  workspaces, factorisations and rho carried over; the iterate is reset to zero for every
  problem, the solver's design), and piqp and the other smoother ran since, as other work runs
  between two chunks. The same instance is then solved ``RATE_TIMING_REPEATS`` - 1 more times
  in a row: "p99 best" is over each instance's fastest call, a floor with warm caches (and,
  for OSQP, its own last rho), not what a chunk pays.
  The stream calls are also timed in this thread's CPU time ("stream CPU"): on a loaded machine
  the wall-time p99 is mostly other processes' time slices (piqp's too), the CPU time is the
  solver's own work.
* ``start-up``: the first call of a new smoother with every shape prepared (the first chunk
  after ``Timeline.reset``, or after a change of the solver settings or of which limits are
  on, once the next tick has set the new problems up). Its answer is compared with the
  stream's: they must be equal.
* ``unprepared``: the first call of a new smoother with nothing set up, so the OSQP set-up of
  the box and the rate-limited problem runs inside the call: what a chunk pays whose delay
  window the node did not prepare (a latency outside the predicted range). Before 2026-12-18
  the benchmark's own warm-up left some shapes like that, and those set-ups were the
  first-call p99 (5-7 ms).

``--limits-only`` runs that row alone (and the next).

``budget overrun`` (review Q5): the limits-on instances again, prepared, with ``time_limit_s``
of 1 and 2 ms, and each call's wall and thread CPU time over the budget (p50 / p99 / max, and
how many calls end past it), with the gaps of the answers: how hard the budget is, and what it
costs. ``--no-overrun`` skips it.
"""

import argparse
import json
import os
from pathlib import Path
import platform
import sys
import time

import clarabel
import numpy as np
import piqp
from scipy import linalg, sparse

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from lipo_ros.core.qp import jerk_objective, JerkSmoother  # noqa: E402, I100
from lipo_ros.synthetic import qp_instance  # noqa: E402, I100

DT_S = 1.0 / 30.0
DELAY_STEPS = 5
BLEND_ROWS = 5
EPS_BLEND_RAD = 0.02
EPS_PATH_RAD = 0.003
SIZES = [(50, 6), (50, 7), (100, 6), (100, 7), (200, 6), (200, 7)]
QUICK_SIZES = [(50, 7), (100, 6)]
TARGET_SIZE = (50, 7)
# Issue 12 item 3: on every 50 x 7 row, gap <= 1 %, no bound excess, median time no slower
# than the exact solver (time_vs_exact <= 1), p99 <= 2 ms.
TARGETS = {'p99_ms': 2.0, 'time_vs_exact': 1.0, 'max_gap': 0.01, 'max_violation_rad': 0.0}
RATE_TARGETS = {'p99_ms': 2.0, 'fallbacks': 0, 'max_limit_excess_rad': 0.0,
                'max_violation_rad': 0.0}
SOLVER_TIME_LIMIT_S = 0.02     # the default solver_time_limit_s
RATE_TIMING_REPEATS = 3        # solves of each instance in a row on the limits-on row
SOLVERS = ('lipo_ros', 'lipo r1', 'compare', 'clarabel', 'exact', 'floor')
CLOSED_LOOP = 'policy'   # QPs posed while following lipo_ros.synthetic's policy, 50 x 7


def lipo_instance(rng, chunk_steps, num_joints):
    """Return (x_ref, free_from, eps_lower, eps_upper) for one random LiPo chunk switch."""
    return qp_instance(rng, chunk_steps, num_joints, delay_steps=DELAY_STEPS)


# Transitions like those between consecutive chunks of a real ACT policy (issue 12): smooth
# chunks whose successor is offset by 0.02-0.2 rad on one or two joints, a gripper column that
# steps 0 -> 0.04 rad over 1-2 steps (at a time the two chunks disagree on by up to 3 steps),
# 0-5 mrad of noise; delay window 5-9 steps, a 5-step blend, the default bounds.
TRANSITION_FAMILIES = ('offset 1 joint', 'offset 2 joints', 'gripper step', 'ACT mix')
GRIPPER_CLOSED_RAD = 0.04
# The example limits of config/lipo.yaml.
VELOCITY_LIMIT_RAD_S = 2.0
ACCELERATION_LIMIT_RAD_S2 = 20.0
RATE_LIMITED = 'limits on'
BUDGET_OVERRUN = 'budget overrun'
OVERRUN_BUDGETS_S = (0.001, 0.002)   # short budgets: a loaded node's, or a fast control rate


def transition_instance(rng, family, chunk_steps=50, num_joints=7, delay_steps=None,
                        dt=DT_S, peak_velocity_rad_s=None):
    """
    Return (x_ref, free_from, eps_lower, eps_upper) for one real-looking chunk transition.

    The reference is built as the timeline builds it (``build_reference``: frozen window, linear
    blend over the 5 steps after it, then the new chunk). ``peak_velocity_rad_s`` scales the
    smooth motion so that its fastest joint peaks at that speed (for the rate-limited rows).
    """
    from lipo_ros.core.qp import HISTORY_STEPS
    from lipo_ros.core.reference import build_reference

    if family not in TRANSITION_FAMILIES:
        raise ValueError(f'unknown transition family {family!r}')
    delay = int(rng.integers(5, 10)) if delay_steps is None else int(delay_steps)
    num_rows = HISTORY_STEPS + chunk_steps
    t = (np.arange(num_rows) - HISTORY_STEPS) * dt
    amplitude = rng.uniform(0.05, 0.5, (2, num_joints))
    frequency = rng.uniform(0.1, 1.0, (2, num_joints))
    phase = rng.uniform(0.0, 2 * np.pi, (2, num_joints))
    past = np.sum(amplitude * np.sin(2 * np.pi * frequency * t[:, None, None] + phase), axis=1)
    if peak_velocity_rad_s is not None:
        speed = np.max(np.abs(np.diff(past, axis=0))) / dt
        past *= peak_velocity_rad_s / speed
    # The successor re-plans: a small drift and bias on every joint ...
    new = past + rng.normal(0.0, 0.02, num_joints) * t[:, None] + rng.normal(0.0, 0.003,
                                                                             num_joints)
    gripper = family in ('gripper step', 'ACT mix')
    arm_joints = num_joints - 1 if gripper else num_joints
    # ... and a real offset on one or two joints.
    count = {'offset 1 joint': 1, 'offset 2 joints': 2, 'gripper step': 0,
             'ACT mix': int(rng.integers(1, 3))}[family]
    offset_joints = rng.choice(arm_joints, count, replace=False)
    new[:, offset_joints] += rng.uniform(0.02, 0.2, count) * rng.choice([-1.0, 1.0], count)
    free_from = HISTORY_STEPS + delay + 1
    if gripper:
        closing_row = int(rng.integers(free_from - 2, free_from + 15))
        for samples, row in ((past, closing_row),
                             (new, closing_row + int(rng.integers(-3, 4)))):
            steps = int(rng.integers(1, 3))
            samples[:, -1] = GRIPPER_CLOSED_RAD * np.clip((np.arange(num_rows) - row + 1)
                                                          / steps, 0.0, 1.0)
    noise = rng.uniform(0.0, 0.005)
    past += rng.normal(0.0, noise, past.shape)
    new += rng.normal(0.0, noise, new.shape)
    blend_end = delay + BLEND_ROWS
    q_ref = build_reference(past[HISTORY_STEPS:], new[HISTORY_STEPS:], delay, blend_end)
    x_ref = np.vstack([past[:HISTORY_STEPS], q_ref])
    bound = np.zeros((num_rows, num_joints))
    bound[free_from:free_from + BLEND_ROWS] = EPS_BLEND_RAD
    bound[free_from + BLEND_ROWS:] = EPS_PATH_RAD
    return x_ref, free_from, -bound, bound


def third_difference(num_rows):
    """Return the dense third-difference operator, (num_rows - 3) x num_rows."""
    return np.diff(np.eye(num_rows), 3, axis=0)


class LipoSolver:
    """A JerkSmoother behind the benchmark's solve(x_ref, free_from, lower, upper) -> eps."""

    def __init__(self, smoother):
        self.smoother = smoother

    def solve(self, x_ref, free_from, lower, upper):
        return self.smoother.solve(x_ref, free_from, lower, upper).eps


def load_smoother_class(path):
    """Return the JerkSmoother class of another copy of core/qp.py (for --compare-with)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location('compared_qp', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.JerkSmoother


class ClarabelSolver:
    """Clarabel at its defaults on the paper's QP: all steps variables, frozen ones equal 0."""

    def __init__(self, rows, free_from, joints):
        jerk = sparse.csc_matrix(third_difference(rows))
        self.hessian = (jerk.T @ jerk).tocsc()
        frozen = np.zeros((rows, joints), dtype=bool)
        frozen[:free_from] = True
        self.frozen_idx = np.flatnonzero(frozen.T.ravel())
        self.free_idx = np.flatnonzero(~frozen.T.ravel())
        identity = sparse.identity(rows * joints, format='csr')
        A = sparse.vstack([identity[self.frozen_idx], identity[self.free_idx],
                           -identity[self.free_idx]]).tocsc()
        P = sparse.triu(sparse.kron(sparse.identity(joints), self.hessian), format='csc')
        self.cones = [clarabel.ZeroConeT(self.frozen_idx.size),
                      clarabel.NonnegativeConeT(2 * self.free_idx.size)]
        options = clarabel.DefaultSettings()
        options.verbose = False
        size = rows * joints
        self.solver = clarabel.DefaultSolver(P, np.zeros(size), A, self._b(
            np.zeros(size), np.zeros(size)), self.cones, options)
        self.rows, self.joints, self.free_from = rows, joints, free_from

    def _b(self, lower_flat, upper_flat):
        return np.concatenate([np.zeros(self.frozen_idx.size), upper_flat[self.free_idx],
                               -lower_flat[self.free_idx]])

    def solve(self, x_ref, free_from, lower, upper):
        q = (self.hessian @ x_ref).T.ravel()
        self.solver.update(q=q, b=self._b(lower.T.ravel(), upper.T.ravel()))
        solution = self.solver.solve()
        eps = np.array(solution.x).reshape(self.joints, self.rows).T
        eps[:free_from] = 0.0
        return eps


def exact_reduced_qp(rows, free_from, joints):
    """
    Return (linear_map, P, size, solver) of the reduced QP for an exact piqp solve.

    The frozen rows are eliminated; ``linear_map @ x_ref`` is the linear term per joint, P the
    (joint-major) Hessian, and the piqp solver comes with 1e-10 tolerances, not yet set up.
    """
    jerk_rows = third_difference(rows)[free_from - 3:]
    free_block = jerk_rows[:, free_from:]
    P = sparse.kron(sparse.identity(joints), sparse.csc_matrix(free_block.T @ free_block))
    solver = piqp.SparseSolver()
    options = solver.settings
    options.eps_abs = options.eps_rel = 1e-10
    options.eps_duality_gap_abs = options.eps_duality_gap_rel = 1e-10
    options.max_iter = 500
    return free_block.T @ jerk_rows, sparse.triu(P, format='csc'), (rows - free_from) * joints, (
        solver)


class ExactSolver:
    """piqp on the reduced QP (frozen rows eliminated) at 1e-10 tolerances."""

    def __init__(self, rows, free_from, joints):
        self.linear_map, P, size, self.solver = exact_reduced_qp(rows, free_from, joints)
        self.solver.setup(P, np.zeros(size), x_l=-np.ones(size), x_u=np.ones(size))
        self.rows, self.joints = rows, joints

    def solve(self, x_ref, free_from, lower, upper):
        self.solver.update(c=(self.linear_map @ x_ref).T.ravel(),
                           x_l=lower[free_from:].T.ravel(), x_u=upper[free_from:].T.ravel())
        status = self.solver.solve()
        if status != piqp.PIQP_SOLVED:
            raise RuntimeError(f'exact reference failed: {status}')
        eps = np.zeros((self.rows, self.joints))
        eps[free_from:] = self.solver.result.x.reshape(self.joints, -1).T
        return eps


def difference_rows(num_rows, free_from, order):
    """Return (D, first): the order-th differences of rows first.. that touch a free row."""
    first = max(free_from - order, 0)
    full = np.diff(np.eye(num_rows), order, axis=0)[first:]
    return full, first


def rate_limit_excess(x, free_from, step_limit, second_limit):
    """Return how far x (N, J) breaks the limits on differences touching free rows, rad."""
    excess = 0.0
    for order, limit in ((1, step_limit), (2, second_limit)):
        if limit is None:
            continue
        first = max(free_from - order, 0)
        differences = np.abs(np.diff(x, order, axis=0)[first:])
        excess = max(excess, float(np.max(differences - limit, initial=0.0)))
    return excess


class ExactRateSolver:
    """piqp on the reduced QP with the velocity and acceleration rows as inequalities."""

    def __init__(self, rows, free_from, joints):
        self.linear_map, P, size, self.solver = exact_reduced_qp(rows, free_from, joints)
        blocks = []
        for order in (1, 2):
            full, _ = difference_rows(rows, free_from, order)
            blocks.append(sparse.kron(sparse.identity(joints),
                                      sparse.csc_matrix(full[:, free_from:])))
        self.G = sparse.vstack(blocks, format='csc')
        self.solver.setup(P, np.zeros(size), G=self.G,
                          h_l=-np.ones(self.G.shape[0]), h_u=np.ones(self.G.shape[0]),
                          x_l=-np.ones(size), x_u=np.ones(size))
        self.rows, self.joints, self.free_from = rows, joints, free_from

    def solve(self, x_ref, free_from, lower, upper, step_limit, second_limit):
        """Return eps, or None when the limits make the QP infeasible."""
        low, high = [], []
        for order, limit in ((1, step_limit), (2, second_limit)):
            _, first = difference_rows(self.rows, free_from, order)
            reference = np.diff(x_ref, order, axis=0)[first:]
            low.append((-limit - reference).T.ravel())
            high.append((limit - reference).T.ravel())
        self.solver.update(c=(self.linear_map @ x_ref).T.ravel(), h_l=np.concatenate(low),
                           h_u=np.concatenate(high), x_l=lower[free_from:].T.ravel(),
                           x_u=upper[free_from:].T.ravel())
        status = self.solver.solve()
        if status != piqp.PIQP_SOLVED:
            return None
        eps = np.zeros((self.rows, self.joints))
        eps[free_from:] = self.solver.result.x.reshape(self.joints, -1).T
        return eps


class FloorSolver:
    """Unconstrained minimiser with a prefactored banded Cholesky factor (bounds ignored)."""

    def __init__(self, rows, free_from, joints):
        jerk_rows = third_difference(rows)[free_from - 3:]
        free_block = jerk_rows[:, free_from:]
        hessian = free_block.T @ free_block
        num_free = rows - free_from
        banded = np.zeros((4, num_free))
        for offset in range(4):
            banded[3 - offset, offset:] = np.diagonal(hessian, offset)
        self.factor = linalg.cholesky_banded(banded)
        self.linear_map = free_block.T @ jerk_rows

    def solve(self, x_ref, free_from, lower, upper):
        eps = np.zeros_like(x_ref)
        eps[free_from:] = linalg.cho_solve_banded((self.factor, False),
                                                  -(self.linear_map @ x_ref),
                                                  check_finite=False)
        return eps


def violation(eps, free_from, lower, upper):
    """Return the largest bound or frozen-row violation of eps, rad."""
    frozen = float(np.max(np.abs(eps[:free_from]), initial=0.0))
    over = np.maximum(eps[free_from:] - upper[free_from:], lower[free_from:] - eps[free_from:])
    return max(frozen, float(np.max(over, initial=0.0)), 0.0)


def run_instances(instances, compare_class=None):
    """Solve every instance with every solver, interleaved; return the stats per solver."""
    lipo = LipoSolver(JerkSmoother())
    one_round = LipoSolver(JerkSmoother(max_rounds=1))
    compare = None if compare_class is None else LipoSolver(compare_class())
    names = [name for name in SOLVERS if name != 'compare' or compare is not None]
    per_shape = {}
    for instance in instances:
        rows, joints = instance[0].shape
        key = (rows, instance[1], joints)
        if key not in per_shape:
            per_shape[key] = {'lipo_ros': lipo, 'lipo r1': one_round, 'compare': compare,
                              'clarabel': ClarabelSolver(*key),
                              'exact': ExactSolver(*key), 'floor': FloorSolver(*key)}
            for name in names:   # set-up and first calls are not measured
                per_shape[key][name].solve(*instance)
    times = {name: [] for name in names}
    objectives = {name: [] for name in names}
    violations = {name: [] for name in names}
    for index, instance in enumerate(instances):
        rows, joints = instance[0].shape
        solvers = per_shape[(rows, instance[1], joints)]
        order = names[index % len(names):] + names[:index % len(names)]
        for name in order:
            start = time.perf_counter()
            eps = solvers[name].solve(*instance)
            times[name].append(time.perf_counter() - start)
            objectives[name].append(jerk_objective(instance[0] + eps))
            violations[name].append(violation(eps, *instance[1:]))
    optimum = np.array(objectives['exact'])
    reference = np.array([jerk_objective(instance[0]) for instance in instances])
    stats = {}
    for name in names:
        t_ms = 1e3 * np.array(times[name])
        gaps = (np.array(objectives[name]) - optimum) / optimum
        stats[name] = {'median_ms': float(np.median(t_ms)),
                       'p99_ms': float(np.percentile(t_ms, 99)),
                       'median_gap': float(np.median(gaps)), 'max_gap': float(np.max(gaps)),
                       'max_violation_rad': float(np.max(violations[name]))}
    stats['lipo_ros']['median_optimum_over_reference_jerk'] = float(np.median(optimum / reference))
    for name in names:
        stats[name]['speedup_vs_clarabel'] = (stats['clarabel']['median_ms']
                                              / stats[name]['median_ms'])
        stats[name]['time_vs_exact'] = stats[name]['median_ms'] / stats['exact']['median_ms']
    return stats


def rate_limited_instances(rng, num_instances):
    """Return (x_ref, free_from, lower, upper, step_limit, second_limit) tuples, 50 x 7."""
    instances = []
    for index in range(num_instances):
        family = TRANSITION_FAMILIES[index % 2]   # offsets on one or two joints
        peak = rng.uniform(0.5, 1.05) * VELOCITY_LIMIT_RAD_S
        x_ref, free_from, lower, upper = transition_instance(rng, family,
                                                             peak_velocity_rad_s=peak)
        joints = x_ref.shape[1]
        instances.append((x_ref, free_from, lower, upper,
                          np.full(joints, VELOCITY_LIMIT_RAD_S * DT_S),
                          np.full(joints, ACCELERATION_LIMIT_RAD_S2 * DT_S ** 2)))
    return instances


def _shape(instance):
    return (instance[0].shape[0], instance[1], instance[0].shape[1])


def _prepared(smoother_class, shapes):
    """Return a smoother with every shape set up as ``Timeline`` does (box and rate problems)."""
    smoother = smoother_class(time_limit_s=SOLVER_TIME_LIMIT_S)
    for shape in shapes:
        smoother.prepare(*shape, rate_limit_orders=(1, 2))
    return smoother


def _timed(function, *args):
    start = time.perf_counter()
    value = function(*args)
    return time.perf_counter() - start, value


def _timed_cpu(function, *args):
    """Return (wall time, this thread's CPU time, value) of one call."""
    start, start_cpu = time.perf_counter(), time.thread_time()
    value = function(*args)
    return time.perf_counter() - start, time.thread_time() - start_cpu, value


def run_rate_limited(instances, compare_class=None):
    """
    Solve with the limits by the package (default budget) and by piqp, interleaved.

    Three kinds of call per instance and package solver (see the module docstring): ``stream``
    (prepared problems that have solved other instances: every chunk of a stream after the
    first), ``start-up`` (a new smoother with every shape prepared: the first chunk after
    ``Timeline.reset`` or after a change of the solver settings) and ``unprepared`` (a new
    smoother without any set-up: a delay window the node did not prepare, set up inside the
    call).
    """
    classes = {'lipo_ros': JerkSmoother}
    if compare_class is not None:
        classes['compare'] = compare_class
    shapes = sorted({_shape(instance) for instance in instances})
    # As a node: every shape is set up before the first chunk (Timeline.reset and tick), then
    # one call per shape so that the code paths are warm (neither is measured).
    smoothers = {name: _prepared(cls, shapes) for name, cls in classes.items()}
    exact = {shape: ExactRateSolver(*shape) for shape in shapes}
    unwarmed = set(shapes)
    for instance in instances:
        if _shape(instance) in unwarmed:
            unwarmed.remove(_shape(instance))
            exact[_shape(instance)].solve(*instance)
            for smoother in smoothers.values():
                smoother.solve_rate_limited(*instance)
    names = list(smoothers) + ['exact']
    records = {name: [] for name in names}
    for index, instance in enumerate(instances):
        order = names[index % len(names):] + names[:index % len(names)]
        for name in order:
            if name == 'exact':
                elapsed = [_timed(exact[_shape(instance)].solve, *instance)
                           for _ in range(RATE_TIMING_REPEATS)]
                eps = elapsed[0][1]
                records[name].append({
                    'stream': elapsed[0][0], 'best': min(time for time, _ in elapsed),
                    'status': 'infeasible' if eps is None else 'solved',
                    'eps': np.zeros_like(instance[0]) if eps is None else eps})
                continue
            stream, stream_cpu, result = _timed_cpu(smoothers[name].solve_rate_limited,
                                                    *instance)
            elapsed = [(stream, result)] + [
                _timed(smoothers[name].solve_rate_limited, *instance)
                for _ in range(RATE_TIMING_REPEATS - 1)]
            fresh = _prepared(classes[name], shapes)
            startup, startup_result = _timed(fresh.solve_rate_limited, *instance)
            unprepared, _ = _timed(classes[name](time_limit_s=SOLVER_TIME_LIMIT_S)
                                   .solve_rate_limited, *instance)
            records[name].append({
                'stream': elapsed[0][0], 'best': min(time for time, _ in elapsed),
                'status': result.status, 'eps': result.eps, 'startup': startup,
                'stream_cpu': stream_cpu,
                'unprepared': unprepared,
                # Every solve starts from zero: a prepared problem that solved others gives
                # the answer of a new one.
                'startup_differs': not np.array_equal(startup_result.eps, result.eps)})
    stats = {}
    feasible = [record['status'] == 'solved' for record in records['exact']]
    optimum = np.array([jerk_objective(instance[0] + record['eps'])
                        for instance, record in zip(instances, records['exact'])])
    for name in names:
        def ms(kind):
            return 1e3 * np.array([record[kind] for record in records[name]])
        t_ms, best_ms = ms('stream'), ms('best')
        statuses = [record['status'] for record in records[name]]
        gaps, excess = [], [0.0]
        for instance, ok, best, record in zip(instances, feasible, optimum, records[name]):
            if record['status'] == 'solved':
                excess.append(rate_limit_excess(instance[0] + record['eps'], instance[1],
                                                *instance[4:]))
                if ok:
                    gaps.append((jerk_objective(instance[0] + record['eps']) - best) / best)
        feasible_ms = t_ms[np.array(feasible)]
        stats[name] = {
            'median_ms': float(np.median(t_ms)), 'p99_ms': float(np.percentile(t_ms, 99)),
            'p99_best_ms': float(np.percentile(best_ms, 99)),
            'median_best_ms': float(np.median(best_ms)),
            'p99_feasible_ms': float(np.percentile(feasible_ms, 99)) if feasible_ms.size
            else float('nan'),
            'fallbacks': sum(status.startswith('fallback') for status in statuses),
            'limits_dropped': sum(status == 'solved_without_rate_limits'
                                  for status in statuses),
            'infeasible': sum(status == 'infeasible' for status in statuses),
            'median_gap': float(np.median(gaps)) if gaps else float('nan'),
            'max_gap': float(np.max(gaps)) if gaps else float('nan'),
            'max_limit_excess_rad': float(max(excess)),
            'max_violation_rad': float(max(violation(record['eps'], *instance[1:4])
                                           for instance, record
                                           in zip(instances, records[name]))),
            'references_over_a_limit': sum(rate_limit_excess(instance[0], instance[1],
                                                             *instance[4:]) > 0.0
                                           for instance in instances)}
        if name != 'exact':
            stats[name]['p99_cpu_ms'] = float(np.percentile(ms('stream_cpu'), 99))
            stats[name]['median_cpu_ms'] = float(np.median(ms('stream_cpu')))
            for kind in ('startup', 'unprepared'):
                stats[name][f'median_{kind}_ms'] = float(np.median(ms(kind)))
                stats[name][f'p99_{kind}_ms'] = float(np.percentile(ms(kind), 99))
            stats[name]['startup_answers_differing'] = sum(
                record['startup_differs'] for record in records[name])
    return stats


def run_budget_overrun(instances, compare_class=None, budgets_s=OVERRUN_BUDGETS_S):
    """
    Solve the limits-on instances at short budgets: how far past ``time_limit_s`` a call ends.

    Per budget, a smoother per package solver with every shape prepared (a stream, as in
    ``run_rate_limited``), the solvers interleaved per instance; each call's wall and thread
    CPU time over the budget, and the gaps of the answers against piqp (the quality that the
    budget leaves).
    """
    classes = {'lipo_ros': JerkSmoother}
    if compare_class is not None:
        classes['compare'] = compare_class
    shapes = sorted({_shape(instance) for instance in instances})
    exact = {shape: ExactRateSolver(*shape) for shape in shapes}
    optimum = []
    for instance in instances:
        eps = exact[_shape(instance)].solve(*instance)
        optimum.append(None if eps is None else jerk_objective(instance[0] + eps))
    stats = {}
    for budget in budgets_s:
        smoothers = {}
        for name, cls in classes.items():
            smoothers[name] = smoother = cls(time_limit_s=budget)
            for shape in shapes:
                smoother.prepare(*shape, rate_limit_orders=(1, 2))
            for instance in {_shape(instance): instance for instance in instances}.values():
                smoother.solve_rate_limited(*instance)      # warm, not measured
        names = list(smoothers)
        records = {name: [] for name in names}
        for index, instance in enumerate(instances):
            for name in names[index % len(names):] + names[:index % len(names)]:
                wall, cpu, result = _timed_cpu(smoothers[name].solve_rate_limited, *instance)
                gap = (None if optimum[index] is None or result.status != 'solved'
                       else (result.objective - optimum[index]) / optimum[index])
                records[name].append((wall / budget, cpu / budget, gap, result.status,
                                      rate_limit_excess(instance[0] + result.eps, instance[1],
                                                        *instance[4:])
                                      if result.status == 'solved' else 0.0))
        for name in names:
            wall = np.array([record[0] for record in records[name]])
            cpu = np.array([record[1] for record in records[name]])
            gaps = [record[2] for record in records[name] if record[2] is not None]
            stats[f'{name} {budget * 1e3:g} ms'] = {
                'budget_ms': budget * 1e3,
                'wall_over_budget_p50': float(np.median(wall)),
                'wall_over_budget_p99': float(np.percentile(wall, 99)),
                'wall_over_budget_max': float(np.max(wall)),
                'cpu_over_budget_p50': float(np.median(cpu)),
                'cpu_over_budget_p99': float(np.percentile(cpu, 99)),
                'cpu_over_budget_max': float(np.max(cpu)),
                'calls_over_budget_cpu': int(np.sum(cpu > 1.0)),
                'calls': len(cpu),
                'fallbacks': sum(record[3].startswith('fallback') for record in records[name]),
                'max_gap': float(np.max(gaps)) if gaps else float('nan'),
                'median_gap': float(np.median(gaps)) if gaps else float('nan'),
                'max_limit_excess_rad': float(max(record[4] for record in records[name]))}
    return stats


def random_instances(chunk_steps, num_joints, num_instances, seed):
    """Return num_instances random LiPo chunk switches of one size."""
    rng = np.random.default_rng(seed)
    return [lipo_instance(rng, chunk_steps, num_joints) for _ in range(num_instances)]


def closed_loop_instances(num_runs, duration_s):
    """
    Return the QPs that the timeline poses while following lipo_ros.synthetic's policy.

    The synthetic policy's chunks are smooth with a per-chunk bias and drift, so the optimum
    removes nearly all of the reference's jerk; relative gaps are then measured against a
    very small optimum, which is the hardest case for a first-order solver.
    """
    from lipo_ros.core.config import LipoConfig
    from lipo_ros.core.timeline import Timeline
    from lipo_ros.offline import OfflineRunner
    from lipo_ros.synthetic import (ClosedLoopPolicySource, home_position, joint_names,
                                    make_policy)

    class RecordingSmoother(JerkSmoother):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.problems = []

        def solve(self, x_ref, free_from, eps_lower, eps_upper):
            self.problems.append((np.array(x_ref), free_from, np.array(eps_lower),
                                  np.array(eps_upper)))
            return super().solve(x_ref, free_from, eps_lower, eps_upper)

    instances = []
    for seed in range(num_runs):
        config = LipoConfig(joint_names=tuple(joint_names(7)))
        recorder = RecordingSmoother()
        source = ClosedLoopPolicySource(make_policy(seed, duration_s, 7))
        OfflineRunner(config).run(source, t_start_s=0.0, q0=home_position(7), end_s=duration_s,
                                  timeline=Timeline(config, smoother=recorder))
        instances.extend(recorder.problems)
    return instances


def machine_description():
    """Return CPU model, core count and load average, as far as the OS tells."""
    model = platform.processor() or 'unknown'
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                model = line.split(':', 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = [round(value, 2) for value in os.getloadavg()]
    except OSError:
        load = None
    return {'cpu': model, 'cores': os.cpu_count(), 'load_average_1_5_15_min': load,
            'python': platform.python_version(), 'platform': platform.platform()}


def missed_targets(stats, targets=TARGETS):
    """Return the names of the targets that the package solver misses on one row."""
    ours = stats['lipo_ros']
    return [key for key, limit in targets.items() if not ours[key] <= limit]


def is_target_row(key):
    """Tell whether a result row is one the 50 x 7 targets apply to."""
    return key != BUDGET_OVERRUN and key not in ('%dx%d' % size for size in SIZES
                                                 if size != TARGET_SIZE)


def print_table(results, machine):
    """Print one row per size and solver, with MISSED next to missed targets."""
    print(f"machine: {machine['cpu']}, {machine['cores']} cores, load average "
          f"{machine['load_average_1_5_15_min']} (1/5/15 min), Python {machine['python']}")
    print('caveat: wall times from Python on a shared machine; other processes add noise, '
          'mostly to the p99. Solvers are interleaved so that load affects all alike.')
    header = (f"{'rows':>15} {'solver':>9} {'median ms':>10} {'p99 ms':>8} {'vs exact':>9} "
              f"{'median gap':>11} {'max gap':>9} {'max viol rad':>13}")
    print(header)
    print('-' * len(header))
    for key, stats in results.items():
        if key in (RATE_LIMITED, BUDGET_OVERRUN):
            continue
        missed = missed_targets(stats) if is_target_row(key) else []
        for name in SOLVERS:
            if name not in stats:
                continue
            row = stats[name]
            meaningful = name != 'floor'
            gap_text = (f"{row['median_gap']:>11.1e} {row['max_gap']:>9.1e}" if meaningful
                        else f"{'-':>11} {'-':>9}")
            line = (f"{key:>15} {name:>9} {row['median_ms']:>10.3f} {row['p99_ms']:>8.3f} "
                    f"{row['time_vs_exact']:>8.2f}x {gap_text} "
                    f"{row['max_violation_rad']:>13.1e}")
            if name == 'lipo_ros' and missed:
                line += '  MISSED: ' + ', '.join(missed)
            print(line)
    if CLOSED_LOOP in results:
        ratio = results[CLOSED_LOOP]['lipo_ros']['median_optimum_over_reference_jerk']
        print(f'{CLOSED_LOOP}: the QPs of 20 s closed-loop runs with lipo_ros.synthetic policy '
              f'(50 x 7, delay from the measured latency); the optimum keeps a median '
              f'{ratio:.1%} of the reference jerk, so gaps are relative to a small number.')
    print(f"targets on every 50x7 row: max gap <= {TARGETS['max_gap']:.0%}, violation 0, "
          f"median time <= exact's, p99 <= {TARGETS['p99_ms']} ms")
    if RATE_LIMITED in results:
        stats = results[RATE_LIMITED]
        exact = stats['exact']
        print(f'\n{RATE_LIMITED} (50x7, {VELOCITY_LIMIT_RAD_S} rad/s, '
              f'{ACCELERATION_LIMIT_RAD_S2} rad/s^2, budget {SOLVER_TIME_LIMIT_S * 1e3:.0f} ms; '
              f'{exact["references_over_a_limit"]} references over a limit, '
              f'{exact["infeasible"]} infeasible for piqp)')
        header = (f"{'solver':>9} {'median ms':>10} {'p99 ms':>8} {'p99 best':>9} {'p99 feas':>9} "
                  f"{'fallbacks':>10} {'dropped':>8} {'median gap':>11} {'max gap':>9} "
                  f"{'limit excess':>13} {'max viol rad':>13}")
        print(header)
        print('-' * len(header))
        for name, row in stats.items():
            line = (f"{name:>9} {row['median_ms']:>10.3f} {row['p99_ms']:>8.3f} "
                    f"{row['p99_best_ms']:>9.3f} "
                    f"{row['p99_feasible_ms']:>9.3f} {row['fallbacks']:>10d} "
                    f"{row['limits_dropped']:>8d} "
                    f"{row['median_gap']:>11.1e} {row['max_gap']:>9.1e} "
                    f"{row['max_limit_excess_rad']:>13.1e} {row['max_violation_rad']:>13.1e}")
            missed = missed_targets(stats, RATE_TARGETS) if name == 'lipo_ros' else []
            if missed:
                line += '  MISSED: ' + ', '.join(missed)
            print(line)
        print('targets, on the stream calls (median / p99 ms: every chunk after the first): '
              f"p99 <= {RATE_TARGETS['p99_ms']} ms, fallbacks 0, limit excess 0, violation 0. "
              'dropped: limits dropped as infeasible; p99 feas: over the instances piqp finds '
              f'feasible; p99 best: each instance solved {RATE_TIMING_REPEATS}x in a row, the '
              'fastest (a floor)')
        header = (f"{'solver':>9} {'stream CPU median / p99 ms':>27} "
                  f"{'start-up median / p99 ms':>25} {'unprepared median / p99 ms':>27} "
                  f"{'answers != stream':>18}")
        print(header)
        print('-' * len(header))
        for name, row in stats.items():
            if 'p99_startup_ms' not in row:
                continue
            print(f"{name:>9} {row['median_cpu_ms']:>14.3f} / {row['p99_cpu_ms']:>9.3f} "
                  f"{row['median_startup_ms']:>12.3f} / {row['p99_startup_ms']:>9.3f} "
                  f"{row['median_unprepared_ms']:>14.3f} / {row['p99_unprepared_ms']:>9.3f} "
                  f"{row['startup_answers_differing']:>18d}")
        print('stream CPU: the stream calls in the thread CPU time (without the time slices '
              'of other processes that land in a call); start-up: the first call of a new '
              'smoother with every shape prepared (the first chunk after a reset or a '
              'solver-settings change); unprepared: a new smoother without set-up (a delay '
              'window the node did not prepare: OSQP set-up inside the call)')

    if BUDGET_OVERRUN in results:
        print(f'\n{BUDGET_OVERRUN} (the limits-on instances, prepared, at short budgets: a '
              'call\'s time over time_limit_s, p50 / p99 / max; gaps of the "solved" answers)')
        header = (f"{'solver, budget':>18} {'wall / budget':>22} {'CPU / budget':>22} "
                  f"{'CPU > budget':>13} {'fallbacks':>10} {'median gap':>11} {'max gap':>9} "
                  f"{'limit excess':>13}")
        print(header)
        print('-' * len(header))
        for name, row in results[BUDGET_OVERRUN].items():
            print(f"{name:>18} {row['wall_over_budget_p50']:>6.2f} / "
                  f"{row['wall_over_budget_p99']:>5.2f} / {row['wall_over_budget_max']:>5.2f} "
                  f"{row['cpu_over_budget_p50']:>6.2f} / {row['cpu_over_budget_p99']:>5.2f} / "
                  f"{row['cpu_over_budget_max']:>5.2f} "
                  f"{row['calls_over_budget_cpu']:>6d} / {row['calls']:<5d} "
                  f"{row['fallbacks']:>10d} {row['median_gap']:>11.1e} {row['max_gap']:>9.1e} "
                  f"{row['max_limit_excess_rad']:>13.1e}")


def main(argv=None):
    """Run the benchmark; return 0 (targets are reported, not enforced)."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true', help='few sizes and instances (CI smoke)')
    parser.add_argument('--out', type=Path, help='write the numbers to this JSON file')
    parser.add_argument('--instances', type=int, help='instances per size (default 300, quick 20)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--limits-only', action='store_true',
                        help='only the limits-on row (side-by-side runs of the rate-limited QP)')
    parser.add_argument('--no-overrun', action='store_true',
                        help='skip the budget-overrun rows (short budgets on the limits-on '
                        'instances)')
    parser.add_argument('--compare-with', type=Path,
                        help="another core/qp.py whose JerkSmoother defaults become 'compare'")
    args = parser.parse_args(argv)
    sizes = QUICK_SIZES if args.quick else SIZES
    num_instances = args.instances or (20 if args.quick else 300)
    compare_class = None if args.compare_with is None else load_smoother_class(args.compare_with)
    machine = machine_description()
    results = {}
    if args.limits_only:
        sizes = []
    for chunk_steps, num_joints in sizes:
        instances = random_instances(chunk_steps, num_joints, num_instances, args.seed)
        results['%dx%d' % (chunk_steps, num_joints)] = run_instances(instances, compare_class)
    rng = np.random.default_rng(args.seed + 1)
    for family in TRANSITION_FAMILIES:
        # Drawn with --limits-only too, so that the limits-on row gets the same instances.
        instances = [transition_instance(rng, family, *TARGET_SIZE)
                     for _ in range(num_instances)]
        if not args.limits_only:
            results[family] = run_instances(instances, compare_class)
    try:
        instances = [] if args.limits_only else closed_loop_instances(1 if args.quick else 5,
                                                                      20.0)
    except Exception as error:  # the offline tools are optional for this benchmark
        print(f'closed-loop scenario skipped: {error!r}')
    else:
        if instances:
            results[CLOSED_LOOP] = run_instances(instances, compare_class)
    limited = rate_limited_instances(rng, num_instances)
    results[RATE_LIMITED] = run_rate_limited(limited, compare_class)
    if not args.no_overrun:
        results[BUDGET_OVERRUN] = run_budget_overrun(limited, compare_class)
    machine['load_average_after'] = machine_description()['load_average_1_5_15_min']
    print_table(results, machine)
    if args.out is not None:
        payload = {'machine': machine, 'instances_per_size': num_instances, 'seed': args.seed,
                   'targets': {'size': '%dx%d' % TARGET_SIZE, **TARGETS},
                   'rate_limited_targets': RATE_TARGETS,
                   'missed': {key: missed_targets(stats, RATE_TARGETS if key == RATE_LIMITED
                                                  else TARGETS)
                              for key, stats in results.items() if is_target_row(key)},
                   'results': results}
        args.out.write_text(json.dumps(payload, indent=2) + '\n')
        print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
