"""
The LiPo jerk QP: the smallest-jerk perturbation of a reference inside a box, on OSQP.

Problem (per joint j, the joints are independent)::

    minimise    sum_k (third difference of x_ref[:, j] + eps[:, j] at row k)^2
    subject to  eps[i, j] = 0                                for i < free_from
                eps_lower[i, j] <= eps[i, j] <= eps_upper[i, j]  for i >= free_from

Rows ``0 .. HISTORY_STEPS - 1`` of ``x_ref`` are samples that already ran, so the cost also
penalises the seam with them. ``eps = 0`` is always feasible.

How it is solved, and why (measured on the 2-core development machine, 50 x 7 unless said):

* The frozen rows are eliminated. Only the third-difference rows that touch a free sample
  depend on ``eps``; there are exactly as many of them as free samples, so per joint the cost is
  ``|L e + r|^2`` with ``L`` unit lower triangular (n x n) and ``r`` the reference's jerk on those
  rows. All joints go into one OSQP problem (one call instead of J), variables sample-major so
  that the (n, J) arrays are OSQP's vectors as they are.
* ``H = L^T L`` is badly conditioned (about n^6), which makes ADMM slow. What helped most is
  choosing OSQP's step size ``rho`` per instance: the best ``rho`` grows with how hard the box
  fights the reference, and ``rho = 0.0168 * s^1.15``, ``s`` = RMS jerk of the reference over the
  RMS half-width of the box, fits the best grid value within a factor of 1.7 on bounds from
  0.001 to 0.05 rad, chunk lengths 50 to 200 and blend zones of 0 to 10 steps. It is rounded
  to a sqrt(2) grid so that consecutive chunks rarely pay for a refactorisation (~15 us).
  OSQP's adaptive rho, at any interval, did worse (worst gaps of several %).
* Rounds of 40 iterations, one termination check at the end of each (a check costs about as
  much as two iterations): ~0.25 ms of OSQP plus ~0.07 ms of Python per round. On chunk
  switches like the issue's (smooth motion, jumps of 0.01-0.1 rad, policy jitter; bounds 0.02 /
  0.003 rad) one round leaves an objective gap to an exact solver of median 9e-5, worst 2.6e-3
  in 1500 instances. When the optimum removes nearly all of the reference's jerk (closed-loop
  runs of ``lipo_ros.synthetic``'s policy: the optimum keeps ~1 % of it) the gap is relative to
  a tiny number and ADMM's slow smooth modes show: after one round median 3e-3, worst 3.8e-2,
  11 % of the QPs above 1 %; even the best rho per instance leaves 5e-3. A second round
  (``max_rounds=2``), continuing from the iterate with rho halved, runs when the answer keeps
  less than 10 % of the reference's jerk: then median 5e-4, worst 5.8e-3 on 120 such QPs, for
  ~0.3 ms more. The default is one round: that gap is relative to a jerk already ~1 % of the
  reference's, and the 400 Hz output is the same (motion benchmark, 12 streams: RMS jerk
  26.62 vs 26.66 rad/s^3 with two), while the chunk -> plan path is 0.25-0.5 ms shorter.
* Every solve starts cold. Warm-starting from the previous chunk's solution, which belongs to a
  different reference and different bounds, turned a 40-iteration solve into 18x the optimal
  jerk on one instance out of 40; starting from zero never did. Same input, same answer.
* Polishing does not pay: OSQP's polish failed on 35 of 40 instances and our own active-set
  polishes (primal-dual active set, projected Newton, primal and dual active-set steps with
  range-space solves) either rarely certified an exact answer or needed 20-40 steps, because the
  iterate's active set is wrong on a few samples per joint and a wrong set on this conditioning
  moves the answer far away. So the answer is OSQP's iterate, projected onto the box (the
  bounds then hold exactly) and checked: if it is not finite, or its jerk is larger than the
  reference's own, the reference is used instead (as the solution when it is at most 1 %
  larger, the reference then being about optimal; as a fallback beyond that).

The iteration budget (``max_iter`` per round, ``max_rounds``) is part of the method: reaching it
is not a failure, the iterate is accepted after the checks above. ``JerkSmoother(max_rounds=1)``
is a fixed 40-iteration budget. OSQP settings passed to ``JerkSmoother`` trade speed for
accuracy: ``max_iter=4000, check_termination=25, eps_abs=1e-7, eps_rel=1e-7`` gives a near-exact
answer (gap < 1e-8) in a median 6 ms, but up to 55 ms.
"""

from collections import OrderedDict
import ctypes
from dataclasses import dataclass
import math
import os
import signal
import time
from typing import Callable, Optional

import numpy as np
import osqp
from scipy import sparse

HISTORY_STEPS = 3  # already-executed samples before the chunk start that the jerk cost spans

# Third-difference stencil: jerk at row k is x[k+3] - 3 x[k+2] + 3 x[k+1] - x[k].
_STENCIL = np.array([-1.0, 3.0, -3.0, 1.0])

# OSQP settings that reach the speed/accuracy target (see the module docstring).
DEFAULT_OSQP_SETTINGS = {
    'verbose': False,
    'alpha': 1.8,
    'adaptive_rho': False,
    'max_iter': 40,
    'check_termination': 40,   # checking costs as much as a few iterations: once, at the end
    'eps_abs': 1e-3,
    'eps_rel': 1e-3,
    'polishing': False,
    'scaling': 10,
}

# OSQP runs in rounds of max_iter iterations. Another round, continuing from the iterate, follows
# while the answer keeps less than this fraction of the reference's jerk: the optimum is then
# small, and so must be the absolute error for the same relative gap. What is left then are
# slow, smooth modes, which a smaller rho moves faster.
CONTINUE_BELOW_JERK_RATIO = 0.1
CONTINUE_RHO_FACTOR = 0.5
# One round by default: on the motion benchmark the 400 Hz output is as smooth as with two
# (RMS jerk 26.62 vs 26.66 rad/s^3), for 0.25-0.5 ms less on the chunk -> plan path.
DEFAULT_MAX_ROUNDS = 1

# rho = RHO_GAIN * stiffness ** RHO_POWER, fitted on random LiPo-like instances.
RHO_GAIN = 0.0168
RHO_POWER = 1.15
RHO_GRID_RATIO = math.sqrt(2.0)
RHO_RANGE = (1e-5, 1e2)

# An iterate up to this much (relative) jerkier than the reference means the reference is about
# optimal: eps = 0 is returned as the solution. Beyond it the solver has failed.
NO_GAIN_TOLERANCE = 0.01

# The rate-limited path has general constraints: OSQP with tight tolerances and polishing.
RATE_LIMITED_OSQP_SETTINGS = {
    'adaptive_rho': True,
    'max_iter': 20000,
    'check_termination': 25,
    'eps_abs': 1e-8,
    'eps_rel': 1e-8,
    'polishing': True,
    'warm_starting': False,
}

# Problem shapes kept set up at once; a timeline uses one or a few (delay windows vary).
MAX_CACHED_SHAPES = 32

# OSQP statuses whose iterate is used: converged, converged loosely, or the budget is spent.
_ACCEPTED_STATUSES = frozenset({
    osqp.SolverStatus.OSQP_SOLVED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
})
# OSQP statuses with a fallback reason of their own (any other unaccepted one: not converged).
_NAMED_FALLBACKS = {
    osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED: 'fallback_time_limit',
    osqp.SolverStatus.OSQP_SIGINT: 'fallback_interrupted',
}


def _osqp_interrupt_flag() -> Callable[[], int]:
    # OSQP's own record of a Ctrl-C caught during the last solve (exported by its extension).
    try:
        flag = ctypes.CDLL(osqp.ext_builtin.__file__).osqp_is_interrupted
    except (AttributeError, OSError):
        return lambda: 0
    flag.restype = ctypes.c_int
    flag.argtypes = []
    return flag


_osqp_is_interrupted = _osqp_interrupt_flag()


def solve_passing_on_interrupt(solver: osqp.OSQP):
    """
    Run ``solver.solve``; if OSQP took a Ctrl-C meant for the program, send it on.

    OSQP replaces the SIGINT handler while it iterates and puts the old one back at the end: a
    Ctrl-C in that window never reaches Python or rclpy, and a node whose QP was running at
    that moment (about one Ctrl-C in twenty here) kept running. OSQP stops with status
    OSQP_SIGINT when it sees the signal at an iteration, but one that arrives after the last
    check is only recorded in its flag (3 % of Ctrl-Cs during a solve in a review's test), so
    both are asked. Sending SIGINT to the process again hands it to the program's handler.
    The handler OSQP saves is one global: two solves in different threads at once would leave
    OSQP's handler installed (nothing in lipo_ros solves concurrently).
    """
    solution = solver.solve(raise_error=False)
    _pass_on_interrupt(solution.info.status_val)
    return solution


def _pass_on_interrupt(status_val) -> None:
    if status_val == osqp.SolverStatus.OSQP_SIGINT or _osqp_is_interrupted():
        os.kill(os.getpid(), signal.SIGINT)


@dataclass(frozen=True)
class SmoothResult:
    """Outcome of one ``JerkSmoother.solve`` call."""

    eps: np.ndarray          # (M, J) perturbation; exactly 0 on rows < free_from; in the box
    status: str              # 'solved' or 'fallback_<reason>'
    used_fallback: bool      # True -> eps is all zeros (q_ref is used)
    solve_time_s: float      # wall time of the whole solve() call, for metrics only
    iterations: int
    objective: float         # sum of squared third differences of x_ref + eps over all rows


def jerk_objective(x: np.ndarray) -> float:
    """Return the sum over rows and joints of the squared third differences of x (N, J)."""
    x = np.asarray(x, dtype=float)
    if x.shape[0] < 4:
        return 0.0
    jerk = (x[3:] - x[:-3] + 3.0 * (x[1:-2] - x[2:-1])).ravel()
    return float(jerk @ jerk)


class _ShapeProblem:
    """One OSQP workspace for a (rows, free_from, joints) shape, plus its fixed matrices."""

    def __init__(self, num_rows: int, free_from: int, num_joints: int, settings: dict,
                 constraints=None):
        num_free = num_rows - free_from
        # The third-difference rows that touch a free sample, and their free columns: L is
        # n x n, unit lower triangular.
        stencil_rows = sparse.diags(_STENCIL, [0, 1, 2, 3], shape=(num_free, num_free + 3))
        jerk_rows = sparse.hstack([sparse.csr_matrix((num_free, free_from - 3)), stencil_rows],
                                  format='csr')
        free_block = jerk_rows[:, free_from:].tocsc()
        # data_map @ x_ref stacks the linear term L^T r (n, J) on the reference jerk r (n, J).
        data_map = sparse.vstack([free_block.T @ jerk_rows, jerk_rows], format='csr')
        # Dense is faster for small matrices, sparse (7 entries a row) for large ones.
        self.data_map = data_map.toarray() if data_map.shape[0] * num_rows <= 20000 else data_map
        self.num_free = num_free
        # Variables in sample-major order (index i * J + j), so that OSQP's vectors are the
        # row-major (n, J) arrays as they are: no transposes per solve.
        hessian = sparse.kron(free_block.T @ free_block, sparse.identity(num_joints), format='csc')
        size = num_free * num_joints
        self.zeros = np.zeros(size)
        self.solver = osqp.OSQP()
        self.rho = settings.get('rho')
        if constraints is None:
            constraints = sparse.identity(size, format='csc')
        count = constraints.shape[0]
        self.solver.setup(sparse.triu(hessian, format='csc'), np.zeros(size), constraints,
                          -np.ones(count), np.ones(count), **settings)
        self.dual_zeros = self.zeros if count == size else np.zeros(count)
        # The extension's solver under OSQP's Python wrapper, for the per-chunk calls: the
        # wrapper's update() clamps the bounds to OSQP_INFTY (ours are finite) through module
        # lookups and its solve() copies every info field and both iterates, 0.1 ms per chunk
        # when the caches are cold (a chunk comes after tens of ms of other work). Without
        # it (another OSQP 1.x layout) the wrapper is used.
        self._core = getattr(self.solver, '_solver', None)

    def load(self, q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> None:
        """Give OSQP one instance's data and restart its iteration from zero."""
        core = self._core
        if core is None:
            self.solver.update(q=q, l=lower, u=upper)
            self.solver.warm_start(x=self.zeros, y=self.dual_zeros)
        else:
            core.update_data_vec(q=q, l=lower, u=upper)
            core.warm_start(self.zeros, self.dual_zeros)

    def iterate(self):
        """Run OSQP on from its iterate; return (status_val, iterations, x)."""
        core = self._core
        if core is None:
            solution = solve_passing_on_interrupt(self.solver)
            return solution.info.status_val, int(solution.info.iter), solution.x
        core.solve()
        info = core.info
        _pass_on_interrupt(info.status_val)
        return info.status_val, int(info.iter), core.solution.x

    def set_rho(self, rho: float) -> None:
        """Change OSQP's step size (a refactorisation) only when it differs from the current."""
        if rho != self.rho:
            # About two chunks in three move rho to another grid value; the wrapper's
            # update_settings doubles the cost of the refactorisation itself on a cold cache.
            if self._core is None:
                self.solver.update_settings(rho=rho)
            else:
                self._core.update_rho(rho)
            self.rho = rho


class JerkSmoother:
    """
    The jerk QP behind one adapter: set up once per problem shape, then update and solve.

    ``time_limit_s`` bounds the wall time of a ``solve`` call (OSQP's ``time_limit`` plus a check
    of the whole call): past it the reference is used. ``max_rounds`` caps the rounds of
    ``max_iter`` iterations (see ``CONTINUE_BELOW_JERK_RATIO``; 1 = a fixed budget). Other keyword
    arguments are OSQP settings that override ``DEFAULT_OSQP_SETTINGS``; passing ``rho`` fixes
    the step size instead of choosing it per instance.
    """

    def __init__(self, *, time_limit_s: Optional[float] = None,
                 max_rounds: int = DEFAULT_MAX_ROUNDS, **osqp_overrides):
        if time_limit_s is not None and not (math.isfinite(time_limit_s) and time_limit_s > 0):
            raise ValueError(f'time_limit_s must be a positive finite number or None, '
                             f'got {time_limit_s!r}')
        if isinstance(max_rounds, bool) or not isinstance(max_rounds, int) or max_rounds < 1:
            raise ValueError(f'max_rounds must be an integer >= 1, got {max_rounds!r}')
        self.time_limit_s = time_limit_s
        self.max_rounds = max_rounds
        self._fixed_rho = osqp_overrides.pop('rho', None)
        settings = dict(DEFAULT_OSQP_SETTINGS)
        settings.update(osqp_overrides)
        # Rounds continue from OSQP's iterate; each new problem is reset to zero explicitly.
        settings['warm_starting'] = True
        if time_limit_s is not None:
            settings['time_limit'] = float(time_limit_s)
        if self._fixed_rho is not None:
            settings['rho'] = float(self._fixed_rho)
        _check_settings(settings)
        self._settings = settings
        self._problems: 'OrderedDict[tuple, _ShapeProblem]' = OrderedDict()

    def prepare(self, num_rows: int, free_from: int, num_joints: int) -> None:
        """
        Set up the OSQP workspace for a shape ahead of time (the first solve pays otherwise).

        A shape with nothing to solve (no free row, no joint) needs nothing and is ignored.
        """
        if free_from < HISTORY_STEPS:
            raise ValueError(f'cannot prepare free_from={free_from}: the {HISTORY_STEPS} history '
                             f'rows are always frozen')
        if num_rows - free_from > 0 and num_joints > 0 and num_rows >= 4:
            self._problem(int(num_rows), int(free_from), int(num_joints))

    def solve(self, x_ref: np.ndarray, free_from: int, eps_lower: np.ndarray,
              eps_upper: np.ndarray) -> SmoothResult:
        """
        Return the perturbation of x_ref (M, J) with the least jerk inside the box.

        Rows ``< free_from`` are frozen (eps = 0); rows from ``free_from`` on satisfy
        ``eps_lower <= eps <= eps_upper`` exactly. Raises ValueError for inconsistent input
        (shapes, NaN/inf, ``free_from`` out of range, a box that does not contain 0); a solver
        problem never raises, it returns eps = 0 with a ``fallback_<reason>`` status.
        """
        start = time.perf_counter()
        x_ref, lower, upper = _validated(x_ref, free_from, eps_lower, eps_upper)
        free_from = int(free_from)
        num_rows, num_joints = x_ref.shape
        num_free = num_rows - free_from
        eps = np.zeros((num_rows, num_joints))
        if num_free == 0 or num_joints == 0 or num_rows < 4:
            return self._result(start, eps, 'solved', 0, jerk_objective(x_ref))
        lower_free = lower[free_from:]
        upper_free = upper[free_from:]
        width = (upper_free - lower_free).ravel()
        # Half-widths' RMS: scaling eps by it leaves ADMM's iterates unchanged but gives OSQP's
        # absolute tolerances the same meaning for any bound size.
        half_width = 0.5 * math.sqrt(float(width @ width) / width.size)
        if half_width == 0.0:
            return self._result(start, eps, 'solved', 0, jerk_objective(x_ref))
        scale = 1.0 / half_width

        try:
            problem = self._problem(num_rows, free_from, num_joints)
            data = problem.data_map @ x_ref
            rho = self._fixed_rho
            if rho is None:
                reference_jerk = data[num_free:].ravel()
                stiffness = math.sqrt(float(reference_jerk @ reference_jerk)
                                      / reference_jerk.size) * scale
                rho = _rho_for(stiffness)
                problem.set_rho(rho)
            problem.load(data[:num_free].ravel() * scale, lower_free.ravel() * scale,
                         upper_free.ravel() * scale)
        except Exception:  # OSQP raises several types; none may escape into a control loop
            return self._fallback(start, x_ref, 'fallback_solver_error', 0)

        reference_objective = jerk_objective(x_ref)
        eps_free = eps[free_from:]
        iterations = 0
        for round_index in range(self.max_rounds):
            try:
                if round_index == 1 and self._fixed_rho is None:
                    problem.set_rho(rho * CONTINUE_RHO_FACTOR)
                status, round_iterations, x = problem.iterate()
            except Exception:  # as above
                return self._fallback(start, x_ref, 'fallback_solver_error', iterations)
            iterations += round_iterations
            if status in _NAMED_FALLBACKS:
                return self._fallback(start, x_ref, _NAMED_FALLBACKS[status], iterations)
            if status not in _ACCEPTED_STATUSES:
                return self._fallback(start, x_ref, 'fallback_not_converged', iterations)
            if x is None or x.size != num_free * num_joints or not math.isfinite(float(x.sum())):
                return self._fallback(start, x_ref, 'fallback_nonfinite', iterations)
            np.clip(x.reshape(num_free, num_joints) * half_width, lower_free, upper_free,
                    out=eps_free)
            objective = jerk_objective(x_ref + eps)
            stopped_early = round_iterations < self._settings['max_iter']   # OSQP converged
            if (stopped_early or objective >= CONTINUE_BELOW_JERK_RATIO * reference_objective
                    or not self._time_left(start, 0.5)):
                break

        if not objective <= reference_objective:
            if not objective <= reference_objective * (1.0 + NO_GAIN_TOLERANCE):
                # Only an iterate far from converged is clearly jerkier than doing nothing.
                return self._fallback(start, x_ref, 'fallback_no_improvement', iterations)
            # The reference is already (nearly) optimal, e.g. when the box only lets eps move
            # the wrong way; the iterate stopped short of it. Zero is the better answer.
            eps_free[:] = 0.0
            objective = reference_objective
        if not self._time_left(start, 1.0):
            return self._fallback(start, x_ref, 'fallback_time_limit', iterations)
        return self._result(start, eps, 'solved', iterations, objective)

    def solve_rate_limited(self, x_ref: np.ndarray, free_from: int, eps_lower: np.ndarray,
                           eps_upper: np.ndarray, max_step_change=None,
                           max_second_difference=None) -> SmoothResult:
        """
        Solve with joint velocity / acceleration limits inside the QP (the paper's future work).

        ``max_step_change`` (J,) bounds |x[i+1] - x[i]| (velocity limit * dt) and
        ``max_second_difference`` (J,) bounds |x[i+1] - 2 x[i] + x[i-1]| (acceleration limit *
        dt**2) on every difference that touches a free row. These are general linear
        constraints, so this path uses OSQP with tight tolerances and polishing instead of the
        tuned box-only iteration budget. If the limits make the problem infeasible (the
        reference or the frozen samples themselves break them by more than the box can fix),
        the box-only problem is solved instead and the status says
        ``solved_without_rate_limits``: the bounds on eps still hold, the rate limits do not.
        """
        start = time.perf_counter()
        x_ref, lower, upper = _validated(x_ref, free_from, eps_lower, eps_upper)
        free_from = int(free_from)
        num_rows, num_joints = x_ref.shape
        num_free = num_rows - free_from
        if num_free == 0 or num_rows < 4 or (max_step_change is None
                                             and max_second_difference is None):
            return self.solve(x_ref, free_from, lower, upper)
        blocks, lows, highs = [sparse.identity(num_free * num_joints, format='csr')], [
            lower[free_from:].ravel()], [upper[free_from:].ravel()]
        for order, limit in ((1, max_step_change), (2, max_second_difference)):
            if limit is None:
                continue
            limit = np.broadcast_to(np.asarray(limit, dtype=float), (num_joints,))
            first = max(free_from - order, 0)
            stencil = np.array([-1.0, 1.0]) if order == 1 else np.array([1.0, -2.0, 1.0])
            count = num_rows - order - first
            rows = sparse.diags(list(stencil), list(range(order + 1)),
                                shape=(count, num_rows - first)).tocsc()[:, free_from - first:]
            blocks.append(sparse.kron(rows, sparse.identity(num_joints), format='csr'))
            reference = np.diff(x_ref, n=order, axis=0)[first:]
            lows.append((-limit - reference).ravel())
            highs.append((limit - reference).ravel())
        try:
            problem = self._rate_problem(num_rows, free_from, num_joints, blocks)
            data = problem.data_map @ x_ref
            problem.load(data[:num_free].ravel(), np.concatenate(lows), np.concatenate(highs))
            status, iterations, x = problem.iterate()
        except Exception:  # as in solve(): nothing may escape into a control loop
            return self._fallback(start, x_ref, 'fallback_solver_error', 0)
        if status in (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
                      osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
            result = self.solve(x_ref, free_from, lower, upper)
            if result.used_fallback:
                return result
            return SmoothResult(eps=result.eps, status='solved_without_rate_limits',
                                used_fallback=False,
                                solve_time_s=time.perf_counter() - start,
                                iterations=result.iterations, objective=result.objective)
        if status in _NAMED_FALLBACKS:
            return self._fallback(start, x_ref, _NAMED_FALLBACKS[status], iterations)
        if (status not in _ACCEPTED_STATUSES or x is None
                or not math.isfinite(float(np.sum(x)))):
            return self._fallback(start, x_ref, 'fallback_not_converged', iterations)
        if not self._time_left(start, 1.0):
            return self._fallback(start, x_ref, 'fallback_time_limit', iterations)
        eps = np.zeros((num_rows, num_joints))
        np.clip(x.reshape(num_free, num_joints), lower[free_from:], upper[free_from:],
                out=eps[free_from:])
        return self._result(start, eps, 'solved', iterations, jerk_objective(x_ref + eps))

    def _rate_problem(self, num_rows, free_from, num_joints, blocks) -> '_ShapeProblem':
        """Set up (once per shape and constraint set) the rate-limited OSQP problem."""
        key = ('rate', num_rows, free_from, num_joints, len(blocks),
               tuple(b.shape[0] for b in blocks))
        problem = self._problems.get(key)
        if problem is None:
            settings = dict(self._settings)
            settings.update(RATE_LIMITED_OSQP_SETTINGS)
            problem = _ShapeProblem(num_rows, free_from, num_joints, settings,
                                    constraints=sparse.vstack(blocks, format='csc'))
            self._problems[key] = problem
            if len(self._problems) > MAX_CACHED_SHAPES:
                self._problems.popitem(last=False)
        return problem

    def _time_left(self, start: float, fraction: float) -> bool:
        """Tell whether less than ``fraction`` of the time budget has been used."""
        return (self.time_limit_s is None
                or time.perf_counter() - start <= fraction * self.time_limit_s)

    def _problem(self, num_rows: int, free_from: int, num_joints: int) -> _ShapeProblem:
        key = (num_rows, free_from, num_joints)
        problem = self._problems.get(key)
        if problem is None:
            problem = _ShapeProblem(num_rows, free_from, num_joints, self._settings)
            self._problems[key] = problem
            if len(self._problems) > MAX_CACHED_SHAPES:
                self._problems.popitem(last=False)
        else:
            self._problems.move_to_end(key)
        return problem

    @staticmethod
    def _result(start, eps, status, iterations, objective) -> SmoothResult:
        return SmoothResult(eps=eps, status=status, used_fallback=status != 'solved',
                            solve_time_s=time.perf_counter() - start, iterations=iterations,
                            objective=objective)

    def _fallback(self, start, x_ref, status, iterations) -> SmoothResult:
        return self._result(start, np.zeros(x_ref.shape), status, iterations,
                            jerk_objective(x_ref))


def _rho_for(stiffness: float) -> float:
    """Return OSQP's rho for a problem whose reference jerk is ``stiffness`` box widths."""
    raw = RHO_GAIN * max(stiffness, 1e-12) ** RHO_POWER
    snapped = RHO_GRID_RATIO ** round(math.log(raw) / math.log(RHO_GRID_RATIO))
    return min(max(snapped, RHO_RANGE[0]), RHO_RANGE[1])


def _check_settings(settings: dict) -> None:
    """Raise ValueError now, not at the first solve, for an unknown or invalid OSQP setting."""
    probe = osqp.OSQP()
    try:
        probe.setup(sparse.csc_matrix(np.ones((1, 1))), np.zeros(1),
                    sparse.csc_matrix(np.ones((1, 1))), -np.ones(1), np.ones(1), **settings)
    except (ValueError, TypeError, osqp.OSQPException) as error:
        raise ValueError(f'invalid OSQP settings {settings}: {error}') from error


def _validated(x_ref, free_from, eps_lower, eps_upper):
    """Return float arrays (x_ref, lower, upper) or raise ValueError naming the problem."""
    x_ref = np.asarray(x_ref, dtype=float)
    lower = np.asarray(eps_lower, dtype=float)
    upper = np.asarray(eps_upper, dtype=float)
    if x_ref.ndim != 2:
        raise ValueError(f'x_ref must be 2-D (rows, joints), got shape {x_ref.shape}')
    if lower.shape != x_ref.shape or upper.shape != x_ref.shape:
        raise ValueError(f'eps_lower {lower.shape} and eps_upper {upper.shape} must have the '
                         f'shape of x_ref {x_ref.shape}')
    if isinstance(free_from, bool) or not isinstance(free_from, (int, np.integer)):
        raise ValueError(f'free_from must be an integer, got {free_from!r}')
    num_rows = x_ref.shape[0]
    if not HISTORY_STEPS <= free_from <= num_rows:
        raise ValueError(f'free_from must be in [{HISTORY_STEPS}, {num_rows}] (the history rows '
                         f'are always frozen), got {free_from}')
    # A sum is NaN or inf exactly when an element is (short of overflowing near 1e308),
    # and is much cheaper than np.isfinite on every element.
    if not math.isfinite(float(x_ref.sum())):
        raise ValueError('x_ref contains NaN or inf')
    lower_free, upper_free = lower[free_from:], upper[free_from:]
    if lower_free.size:
        if not math.isfinite(float(lower_free.sum()) + float(upper_free.sum())):
            raise ValueError('eps_lower / eps_upper contain NaN or inf on free rows')
        if not (lower_free.max() <= 0.0 <= upper_free.min()):
            raise ValueError('need eps_lower <= 0 <= eps_upper on free rows (eps = 0 must be '
                             'feasible)')
    return x_ref, lower, upper
