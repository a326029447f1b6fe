"""
The jerk QP: exact box and frozen rows, near-optimal against an exact solver, safe fallbacks.

The exact reference is Clarabel (an interior-point solver, test-only dependency) on the *full*
problem: every row is a variable, the frozen rows are equality constraints. It therefore also
checks the smoother's elimination of the frozen rows, not only its solver.
"""

import importlib.util
import os
import signal
import threading
import time
from types import SimpleNamespace

import clarabel
from hypothesis import given, HealthCheck, settings, strategies as st
from lipo_ros.core import qp
from lipo_ros.core.config import LipoConfig
from lipo_ros.core.qp import HISTORY_STEPS, jerk_objective, JerkSmoother
from lipo_ros.synthetic import qp_instance as lipo_instance
import numpy as np
import osqp
import pytest
from scipy import sparse

DT_S = 1.0 / 30.0
EPS_BLEND_RAD = 0.02
EPS_PATH_RAD = 0.003
BLEND_ROWS = 5


def _load_bench_qp():
    """Import benchmarks/bench_qp.py: its instance generator is the one the benchmark uses."""
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                        'benchmarks', 'bench_qp.py')
    spec = importlib.util.spec_from_file_location('bench_qp', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench_qp = _load_bench_qp()


def smooth_instance(rng, chunk_steps=50, num_joints=7):
    """
    Return a chunk switch like the ones a closed-loop policy produces: the hard case.

    Slow motion, a per-chunk bias of 2-20 mrad and a drift: the box can absorb nearly all of
    the reference's jerk, so the optimum is tiny (a few % of the reference's jerk) and a
    relative gap asks for a small absolute error.
    """
    delay_steps = int(rng.integers(0, 11))
    num_rows = HISTORY_STEPS + chunk_steps
    t = (np.arange(num_rows) - HISTORY_STEPS) * DT_S
    amplitude = rng.uniform(0.1, 0.6, (2, num_joints))
    frequency = rng.uniform(0.05, 0.4, (2, num_joints))
    phase = rng.uniform(0.0, 2 * np.pi, (2, num_joints))
    past = np.sum(amplitude * np.sin(2 * np.pi * frequency * t[:, None, None] + phase), axis=1)
    bias = rng.uniform(0.002, 0.02, num_joints) * rng.choice([-1.0, 1.0], num_joints)
    new = past + rng.normal(0.0, 0.05, num_joints) * t[:, None] + bias
    free_from = HISTORY_STEPS + delay_steps + 1
    alpha = np.clip((np.arange(num_rows) - free_from + 1) / BLEND_ROWS, 0.0, 1.0)[:, None]
    x_ref = (1.0 - alpha) * past + alpha * new
    bound = np.zeros((num_rows, num_joints))
    bound[free_from:free_from + BLEND_ROWS] = EPS_BLEND_RAD
    bound[free_from + BLEND_ROWS:] = EPS_PATH_RAD
    return x_ref, free_from, -bound, bound


def exact_eps(x_ref, free_from, eps_lower, eps_upper):
    """Solve the full QP (all rows variables, frozen rows as equalities) with Clarabel."""
    num_rows, num_joints = x_ref.shape
    jerk = sparse.csc_matrix(np.diff(np.eye(num_rows), 3, axis=0))
    hessian = (jerk.T @ jerk).tocsc()
    P = sparse.kron(sparse.identity(num_joints), hessian, format='csc')   # joint-major order
    q = np.concatenate([hessian @ x_ref[:, j] for j in range(num_joints)])
    frozen = np.zeros((num_rows, num_joints), dtype=bool)
    frozen[:free_from] = True
    frozen_idx = np.flatnonzero(frozen.T.ravel())
    free_idx = np.flatnonzero(~frozen.T.ravel())
    identity = sparse.identity(num_rows * num_joints, format='csr')
    A = sparse.vstack([identity[frozen_idx], identity[free_idx], -identity[free_idx]]).tocsc()
    b = np.concatenate([np.zeros(frozen_idx.size), eps_upper.T.ravel()[free_idx],
                        -eps_lower.T.ravel()[free_idx]])
    options = clarabel.DefaultSettings()
    options.verbose = False
    options.tol_gap_abs = options.tol_gap_rel = options.tol_feas = 1e-10
    options.max_iter = 500
    cones = [clarabel.ZeroConeT(frozen_idx.size), clarabel.NonnegativeConeT(2 * free_idx.size)]
    solution = clarabel.DefaultSolver(sparse.triu(P, format='csc'), q, A, b, cones,
                                      options).solve()
    # 'AlmostSolved' (reduced accuracy, ~1e-6 here) is still exact enough to measure 1e-2 gaps.
    assert str(solution.status) in ('Solved', 'AlmostSolved')
    eps = np.array(solution.x).reshape(num_joints, num_rows).T
    eps[:free_from] = 0.0
    return np.clip(eps, eps_lower, eps_upper)


def assert_box_and_frozen(result, free_from, eps_lower, eps_upper):
    """Check frozen rows are exactly 0 and the box holds exactly (no tolerance)."""
    assert np.all(result.eps[:free_from] == 0.0)
    assert np.all(result.eps[free_from:] >= eps_lower[free_from:])
    assert np.all(result.eps[free_from:] <= eps_upper[free_from:])


@pytest.fixture(scope='module')
def smoother():
    return JerkSmoother()


def test_objective_within_one_percent_of_exact_on_lipo_instances(smoother):
    rng = np.random.default_rng(20240601)
    gaps = []
    for index in range(220):
        chunk_steps = 50 if index < 200 else 100
        num_joints = int(rng.choice([6, 7])) if index < 200 else 7
        x_ref, free_from, lower, upper = lipo_instance(rng, chunk_steps, num_joints)
        result = smoother.solve(x_ref, free_from, lower, upper)
        assert result.status == 'solved' and not result.used_fallback
        assert_box_and_frozen(result, free_from, lower, upper)
        optimum = jerk_objective(x_ref + exact_eps(x_ref, free_from, lower, upper))
        gaps.append((result.objective - optimum) / optimum)
    gaps = np.array(gaps)
    # The exact solver's own tolerance lets the smoother come out a hair below it.
    assert gaps.min() > -1e-6
    assert gaps.max() <= 0.01, f'worst gap {gaps.max():.2e}'
    # Far inside the 1 % target on a typical instance (measured: median ~1e-4).
    assert np.median(gaps) <= 1e-3


def tiny_optimum_gaps(smoother):
    """Return relative gaps and kept jerk fractions on 100 QPs whose optimum is tiny."""
    rng = np.random.default_rng(20240602)
    gaps, kept = [], []
    for _ in range(100):
        x_ref, free_from, lower, upper = smooth_instance(rng)
        result = smoother.solve(x_ref, free_from, lower, upper)
        assert result.status == 'solved'
        assert_box_and_frozen(result, free_from, lower, upper)
        assert result.objective <= jerk_objective(x_ref)
        optimum = jerk_objective(x_ref + exact_eps(x_ref, free_from, lower, upper))
        gaps.append((result.objective - optimum) / optimum)
        kept.append(optimum / jerk_objective(x_ref))
    assert np.median(kept) < 0.1      # the regime these tests are about
    return np.array(gaps)


def test_objective_within_one_percent_when_the_optimum_is_tiny():
    gaps = tiny_optimum_gaps(JerkSmoother())
    assert gaps.max() <= 0.01, f'worst gap {gaps.max():.2e}'


def test_the_default_rounds_are_the_fewest_that_keep_one_percent():
    # Issue 12: qp_max_rounds 6 cost chunk -> plan time in the nodes; 3 is the fewest rounds
    # that keep every measured family within 1 % (core/qp.py). On these 100 tiny-optimum QPs
    # 2 rounds leave 6 over 1 % (worst 1.4 %), 3 rounds none (worst 0.7 %).
    assert qp.DEFAULT_MAX_ROUNDS == 3
    assert tiny_optimum_gaps(JerkSmoother(max_rounds=qp.DEFAULT_MAX_ROUNDS - 1)).max() > 0.01
    assert tiny_optimum_gaps(JerkSmoother()).max() <= 0.01


def test_one_round_is_a_fixed_budget_and_says_how_far_it_may_be():
    # max_rounds=1: 34 iterations whatever the certificate says; the bound it reports is honest.
    smoother = JerkSmoother(max_rounds=1)
    rng = np.random.default_rng(20240603)
    for _ in range(20):
        instance = smooth_instance(rng)
        result = smoother.solve(*instance)
        assert result.iterations == qp.DEFAULT_OSQP_SETTINGS['max_iter']
        optimum = jerk_objective(instance[0] + exact_eps(*instance))
        assert (result.objective - optimum) / optimum <= result.gap_bound + 1e-6


def test_rounds_continue_until_the_gap_is_certified():
    rng = np.random.default_rng(18)
    budget = qp.DEFAULT_OSQP_SETTINGS['max_iter']
    easy = JerkSmoother().solve(*lipo_instance(rng))
    assert easy.iterations == budget and easy.gap_bound <= qp.GAP_TARGET
    hard_instance = smooth_instance(rng)
    assert JerkSmoother(max_rounds=1).solve(*hard_instance).gap_bound > qp.GAP_TARGET
    hard = JerkSmoother().solve(*hard_instance)
    assert budget < hard.iterations <= qp.DEFAULT_MAX_ROUNDS * budget
    assert hard.gap_bound <= qp.GAP_TARGET


@pytest.mark.parametrize('family', ['lipo', 'tiny optimum'] + list(
    bench_qp.TRANSITION_FAMILIES))
def test_gap_bound_is_an_upper_bound_of_the_true_gap(family):
    # The certificate is what decides when to stop: it must never claim less than the truth.
    rng = np.random.default_rng(20240604)
    smoother = JerkSmoother()
    one_round = JerkSmoother(max_rounds=1)
    for _ in range(15):
        if family == 'lipo':
            instance = lipo_instance(rng)
        elif family == 'tiny optimum':
            instance = smooth_instance(rng)
        else:
            instance = bench_qp.transition_instance(rng, family)
        optimum = jerk_objective(instance[0] + exact_eps(*instance))
        for result in (smoother.solve(*instance), one_round.solve(*instance)):
            gap = (result.objective - optimum) / optimum
            # Clarabel's own tolerance (~1e-8 relative here) is the slack.
            assert gap <= result.gap_bound + 1e-6, (gap, result.gap_bound)


@pytest.mark.parametrize('family', bench_qp.TRANSITION_FAMILIES)
def test_objective_within_one_percent_on_real_transitions(family):
    # Issue 12: one OSQP round left up to 9.7 % on such transitions (the gripper step here: 8.6 %
    # with the previous rule, which stopped after one round).
    rng = np.random.default_rng(20240605)
    smoother = JerkSmoother()
    gaps = []
    for _ in range(40):
        instance = bench_qp.transition_instance(rng, family)
        result = smoother.solve(*instance)
        assert result.status == 'solved'
        assert_box_and_frozen(result, *instance[1:])
        optimum = jerk_objective(instance[0] + exact_eps(*instance))
        gaps.append((result.objective - optimum) / optimum)
    assert max(gaps) <= 0.01, f'worst gap {max(gaps):.2e}'


def test_default_rounds_are_the_configuration_default():
    config_default = LipoConfig(joint_names=('a',)).qp_max_rounds
    assert JerkSmoother().max_rounds == qp.DEFAULT_MAX_ROUNDS == config_default


def test_reported_objective_is_the_jerk_of_the_result(smoother):
    rng = np.random.default_rng(3)
    x_ref, free_from, lower, upper = lipo_instance(rng)
    result = smoother.solve(x_ref, free_from, lower, upper)
    np.testing.assert_allclose(result.objective, jerk_objective(x_ref + result.eps), rtol=1e-12)
    assert result.iterations > 0
    assert result.solve_time_s > 0.0


def test_smoothed_jerk_never_exceeds_the_reference_jerk(smoother):
    rng = np.random.default_rng(4)
    for _ in range(50):
        x_ref, free_from, lower, upper = lipo_instance(rng)
        result = smoother.solve(x_ref, free_from, lower, upper)
        assert result.objective <= jerk_objective(x_ref)
    # The seam with the history rows is what LiPo smooths: the gain there is large.
    x_ref, free_from, lower, upper = lipo_instance(np.random.default_rng(5), delay_steps=0)
    result = smoother.solve(x_ref, free_from, lower, upper)
    assert result.objective < 0.7 * jerk_objective(x_ref)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), chunk_steps=st.integers(1, 80),
       num_joints=st.integers(1, 8), free_offset=st.integers(0, 80),
       bound_scale=st.floats(1e-4, 0.5), asymmetric=st.booleans())
def test_box_and_frozen_rows_hold_exactly(smoother, seed, chunk_steps, num_joints, free_offset,
                                          bound_scale, asymmetric):
    rng = np.random.default_rng(seed)
    num_rows = HISTORY_STEPS + chunk_steps
    free_from = min(HISTORY_STEPS + free_offset, num_rows)
    x_ref = np.cumsum(rng.normal(0.0, 0.05, (num_rows, num_joints)), axis=0)
    x_ref[rng.random(num_rows) < 0.1] += rng.normal(0.0, 0.1, num_joints)   # chunk-like jumps
    upper = rng.uniform(0.0, bound_scale, (num_rows, num_joints))
    lower = -rng.uniform(0.0, bound_scale, (num_rows, num_joints)) if asymmetric else -upper
    # Some rows pinned (zero width) and some one-sided, as joint limits make them.
    upper[rng.random((num_rows, num_joints)) < 0.05] = 0.0
    lower[rng.random((num_rows, num_joints)) < 0.05] = 0.0
    # Rows before free_from are ignored, even when they would be invalid.
    lower[:free_from] = np.nan
    result = smoother.solve(x_ref, free_from, lower, upper)
    assert result.eps.shape == x_ref.shape
    assert not result.used_fallback
    assert_box_and_frozen(result, free_from, lower, upper)
    assert result.objective <= jerk_objective(x_ref)


def test_large_problem_and_single_joint(smoother):
    rng = np.random.default_rng(6)
    for chunk_steps, num_joints in ((200, 7), (50, 1)):
        x_ref, free_from, lower, upper = lipo_instance(rng, chunk_steps, num_joints)
        result = smoother.solve(x_ref, free_from, lower, upper)
        assert result.status == 'solved'
        assert_box_and_frozen(result, free_from, lower, upper)
        optimum = jerk_objective(x_ref + exact_eps(x_ref, free_from, lower, upper))
        assert result.objective <= 1.01 * optimum


def test_joint_with_zero_bounds_is_left_alone(smoother):
    x_ref, free_from, lower, upper = lipo_instance(np.random.default_rng(7))
    lower[:, 2] = upper[:, 2] = 0.0       # e.g. a gripper passed through
    result = smoother.solve(x_ref, free_from, lower, upper)
    assert np.all(result.eps[:, 2] == 0.0)
    assert np.any(result.eps[:, 0] != 0.0)


def test_nothing_free_returns_zeros():
    smoother = JerkSmoother()
    x_ref, _, lower, upper = lipo_instance(np.random.default_rng(8))
    everything_frozen = smoother.solve(x_ref, x_ref.shape[0], lower, upper)
    assert everything_frozen.status == 'solved'
    assert np.all(everything_frozen.eps == 0.0)
    np.testing.assert_allclose(everything_frozen.objective, jerk_objective(x_ref), rtol=1e-12)
    no_room = smoother.solve(x_ref, 9, np.zeros_like(x_ref), np.zeros_like(x_ref))
    assert no_room.status == 'solved' and np.all(no_room.eps == 0.0)


def test_reference_already_optimal_returns_zero_as_solved(smoother):
    # The jerk wants eps < 0 at the one free sample but the box only allows eps >= 0.
    x_ref = np.array([[0.0], [0.03], [-0.07], [0.16]])
    lower = np.array([[0.0], [0.0], [0.0], [0.0]])
    upper = np.array([[0.0], [0.0], [0.0], [0.01]])
    result = smoother.solve(x_ref, HISTORY_STEPS, lower, upper)
    assert result.status == 'solved'
    assert np.all(result.eps == 0.0)
    assert result.objective == jerk_objective(x_ref)


def test_set_up_once_per_shape_then_only_updated(monkeypatch):
    setups = []
    original_setup = osqp.OSQP.setup

    def counting_setup(self, *args, **kwargs):
        setups.append(args[0].shape)
        return original_setup(self, *args, **kwargs)

    smoother = JerkSmoother()
    monkeypatch.setattr(osqp.OSQP, 'setup', counting_setup)
    rng = np.random.default_rng(9)
    for _ in range(5):
        smoother.solve(*lipo_instance(rng, delay_steps=5))
    assert len(setups) == 1
    smoother.solve(*lipo_instance(rng, delay_steps=6))
    assert len(setups) == 2


def test_prepare_moves_the_set_up_out_of_the_first_solve(monkeypatch):
    smoother = JerkSmoother()
    instance = lipo_instance(np.random.default_rng(17), delay_steps=5)
    smoother.prepare(instance[0].shape[0], instance[1], instance[0].shape[1])
    setups = []
    monkeypatch.setattr(osqp.OSQP, 'setup', lambda self, *args, **kwargs: setups.append(1))
    assert smoother.solve(*instance).status == 'solved'
    assert setups == []


def test_same_input_gives_the_same_answer():
    # Every solve starts cold, so a result never depends on what was solved before.
    smoother = JerkSmoother()
    rng = np.random.default_rng(10)
    instance = lipo_instance(rng, delay_steps=5)
    first = smoother.solve(*instance)
    smoother.solve(*lipo_instance(rng, delay_steps=5))
    again = smoother.solve(*instance)
    np.testing.assert_array_equal(first.eps, again.eps)


def test_tiny_time_limit_gives_a_checked_answer_or_the_reference():
    x_ref, free_from, lower, upper = lipo_instance(np.random.default_rng(11))
    result = JerkSmoother(time_limit_s=1e-9).solve(x_ref, free_from, lower, upper)
    # OSQP stops at its first check; that iterate is used only if it passes the checks.
    assert result.status in ('solved_time_limited', 'fallback_time_limit')
    assert_box_and_frozen(result, free_from, lower, upper)
    assert result.objective <= jerk_objective(x_ref)
    if result.used_fallback:
        assert np.all(result.eps == 0.0)
        np.testing.assert_allclose(result.objective, jerk_objective(x_ref), rtol=1e-12)


class SlowClock:
    """A perf_counter whose every reading is ``step_s`` after the previous one."""

    def __init__(self, step_s):
        self.now = 0.0
        self.step_s = step_s

    def __call__(self):
        self.now += self.step_s
        return self.now


def test_an_answer_finished_past_the_budget_is_used_not_thrown_away(monkeypatch):
    # Issue 12 item 4: the check of the whole call against the budget discarded a finished,
    # checked solution (eps = 0) once the wall time had passed the budget.
    instance = bench_qp.transition_instance(np.random.default_rng(21), 'ACT mix')
    unhurried = JerkSmoother(max_rounds=1).solve(*instance)
    monkeypatch.setattr(qp.time, 'perf_counter', SlowClock(0.025))  # the budget gone at once
    result = JerkSmoother(time_limit_s=0.02, max_rounds=1).solve(*instance)
    assert result.status == 'solved' and not result.used_fallback
    assert_box_and_frozen(result, *instance[1:])
    assert result.solve_time_s > 0.02
    # OSQP's own time limit reads the real clock: the same 40 iterations, the same answer.
    np.testing.assert_array_equal(result.eps, unhurried.eps)


def test_a_slow_round_ends_the_rounds_with_the_best_answer(monkeypatch):
    instance = smooth_instance(np.random.default_rng(22))
    monkeypatch.setattr(qp.time, 'perf_counter', SlowClock(0.004))
    result = JerkSmoother(time_limit_s=0.02).solve(*instance)
    assert result.status == 'solved'
    assert_box_and_frozen(result, *instance[1:])
    # Each round "takes" several readings of 4 ms: not all six rounds fit in 20 ms.
    assert result.iterations < qp.DEFAULT_MAX_ROUNDS * qp.DEFAULT_OSQP_SETTINGS['max_iter']
    assert result.objective <= jerk_objective(instance[0])


def _fake_solve(x=None, status=osqp.SolverStatus.OSQP_SOLVED, error=None):
    """Return a stand-in for OSQP's solver (the extension's, which the adapter calls)."""
    class FakeSolver:
        def __init__(self, size):
            self.size = size

        def update_data_vec(self, q, l, u):  # noqa: E741 (OSQP's names)
            pass

        def warm_start(self, x, y):
            pass

        def update_rho(self, rho):
            pass

        def solve(self):
            if error is not None:
                raise error
            self.info = SimpleNamespace(status_val=status, iter=7)
            self.solution = SimpleNamespace(
                x=np.zeros(self.size) if x is None else x(self.size))
    return FakeSolver


def _smoother_with(fake_solver, instance):
    """Return a JerkSmoother whose OSQP for this instance's shape is ``fake_solver``."""
    smoother = JerkSmoother()
    x_ref, free_from = instance[0], instance[1]
    smoother.prepare(x_ref.shape[0], free_from, x_ref.shape[1])
    for problem in smoother._problems.values():
        problem._core = fake_solver(problem.zeros.size)
    return smoother


@pytest.mark.parametrize('fake, expected_status', [
    (_fake_solve(error=osqp.OSQPException(1)), 'fallback_solver_error'),
    (_fake_solve(error=RuntimeError('boom')), 'fallback_solver_error'),
    (_fake_solve(status=osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE), 'fallback_not_converged'),
    (_fake_solve(status=osqp.SolverStatus.OSQP_UNSOLVED), 'fallback_not_converged'),
    # Out of time with an iterate that fails the checks (one that passes is used, see below).
    (_fake_solve(status=osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED,
                 x=lambda size: 1e3 * (-1.0) ** np.arange(size)), 'fallback_time_limit'),
    (_fake_solve(x=lambda size: np.full(size, np.nan)), 'fallback_nonfinite'),
    (_fake_solve(x=lambda size: np.full(size, np.inf)), 'fallback_nonfinite'),
    # A wildly oscillating iterate is clipped into the box but is jerkier than the reference.
    (_fake_solve(x=lambda size: 1e3 * (-1.0) ** np.arange(size)), 'fallback_no_improvement'),
])
def test_solver_problems_fall_back_to_the_reference(fake, expected_status):
    x_ref, free_from, lower, upper = lipo_instance(np.random.default_rng(12), num_joints=1)
    smoother = _smoother_with(fake, (x_ref, free_from))
    result = smoother.solve(x_ref, free_from, lower, upper)
    assert result.status == expected_status
    assert result.used_fallback
    assert np.all(result.eps == 0.0)
    np.testing.assert_allclose(result.objective, jerk_objective(x_ref), rtol=1e-12)


def test_ctrl_c_taken_by_osqp_reaches_the_program():
    # OSQP swallows a SIGINT that arrives while it iterates; the smoother must send it on,
    # or a node whose QP happened to run at that moment ignores Ctrl-C.
    x_ref, free_from, lower, upper = lipo_instance(np.random.default_rng(13), num_joints=2)
    smoother = _smoother_with(_fake_solve(status=osqp.SolverStatus.OSQP_SIGINT),
                              (x_ref, free_from))
    received = []
    previous = signal.signal(signal.SIGINT, lambda number, frame: received.append(number))
    try:
        result = smoother.solve(x_ref, free_from, lower, upper)
        # Python runs the handler at the next bytecode boundary of the main thread.
        deadline = time.monotonic() + 1.0
        while not received and time.monotonic() < deadline:
            time.sleep(0.001)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert received == [signal.SIGINT]
    assert result.status == 'fallback_interrupted'
    assert result.used_fallback
    assert np.all(result.eps == 0.0)


def test_osqp_takes_a_ctrl_c_during_a_solve_and_the_adapter_sends_it_on():
    # A real solve, long enough for a SIGINT from another thread to land inside it.
    size = 2000
    rng = np.random.default_rng(14)
    factor = sparse.random(size, size, density=0.01, random_state=15)
    cost = (factor @ factor.T + sparse.identity(size)).tocsc()
    solver = osqp.OSQP()
    solver.setup(cost, rng.normal(size=size), sparse.identity(size, format='csc'),
                 np.full(size, -0.01), np.full(size, 0.01), verbose=False, eps_abs=1e-15,
                 eps_rel=1e-15, check_termination=0, max_iter=10**7, time_limit=10.0)
    received = []
    previous = signal.signal(signal.SIGINT, lambda number, frame: received.append(number))
    sender = threading.Timer(0.05, os.kill, (os.getpid(), signal.SIGINT))
    try:
        sender.start()
        solution = qp.solve_passing_on_interrupt(solver)
        deadline = time.monotonic() + 1.0
        while not received and time.monotonic() < deadline:
            time.sleep(0.001)
    finally:
        sender.join()
        signal.signal(signal.SIGINT, previous)
    assert solution.info.status_val == osqp.SolverStatus.OSQP_SIGINT
    assert received == [signal.SIGINT]


def test_no_ctrl_c_during_smoothing_is_lost():
    # A SIGINT at a random moment in or around real solves: OSQP sees some at an iteration
    # (status OSQP_SIGINT), others only after its last check (just its flag). Before the flag
    # was read, about 3 % were lost; 0 of 300 may be.
    rng = np.random.default_rng(16)
    instances = [lipo_instance(rng, num_joints=7) for _ in range(10)]
    smoother = JerkSmoother()
    received = []
    previous = signal.signal(signal.SIGINT, lambda number, frame: received.append(number))
    lost = 0
    try:
        for trial in range(300):
            received.clear()
            sender = threading.Timer(float(rng.uniform(0.0, 0.003)), os.kill,
                                     (os.getpid(), signal.SIGINT))
            sender.start()
            deadline = time.monotonic() + 0.2
            while not received and time.monotonic() < deadline:
                smoother.solve(*instances[trial % len(instances)])
            sender.join()
            deadline = time.monotonic() + 0.1
            while not received and time.monotonic() < deadline:
                time.sleep(0.001)
            lost += not received
    finally:
        signal.signal(signal.SIGINT, previous)
    assert lost == 0


def test_osqp_wrapper_and_its_extension_solver_give_the_same_answer():
    # The adapter calls the extension's solver under OSQP's Python wrapper per chunk (fewer
    # Python steps), and the wrapper when an OSQP release lays it out differently.
    rng = np.random.default_rng(19)
    instances = [lipo_instance(rng, num_joints=7) for _ in range(5)] + [
        smooth_instance(rng) for _ in range(5)]
    direct, wrapped = JerkSmoother(max_rounds=2), JerkSmoother(max_rounds=2)
    for instance in instances:
        wrapped.prepare(instance[0].shape[0], instance[1], instance[0].shape[1])
    for problem in wrapped._problems.values():
        assert problem._core is not None      # the pinned OSQP has it
        problem._core = None
    for instance in instances:
        a, b = direct.solve(*instance), wrapped.solve(*instance)
        assert (a.status, a.iterations) == (b.status, b.iterations)
        assert np.array_equal(a.eps, b.eps)


def test_setup_failure_falls_back(monkeypatch):
    smoother = JerkSmoother()

    def failing_setup(self, *args, **kwargs):
        raise osqp.OSQPException(3)

    monkeypatch.setattr(osqp.OSQP, 'setup', failing_setup)
    result = smoother.solve(*lipo_instance(np.random.default_rng(13)))
    assert result.status == 'fallback_solver_error' and np.all(result.eps == 0.0)


def test_default_settings_reach_the_iteration_budget_status_is_still_solved(smoother):
    # The iteration budget is the method (see the module docstring): reaching it is accepted.
    assert osqp.SolverStatus.OSQP_MAX_ITER_REACHED in qp._ACCEPTED_STATUSES
    result = smoother.solve(*lipo_instance(np.random.default_rng(14)))
    assert result.iterations % qp.DEFAULT_OSQP_SETTINGS['max_iter'] == 0
    assert result.status == 'solved'


def _valid_input():
    x_ref, free_from, lower, upper = lipo_instance(np.random.default_rng(15), num_joints=3)
    return x_ref, free_from, lower, upper


@pytest.mark.parametrize('mutate, message', [
    (lambda x, f, lo, up: (x[0], f, lo, up), 'must be 2-D'),
    (lambda x, f, lo, up: (x, f, lo[:-1], up), 'must have the shape'),
    (lambda x, f, lo, up: (x, f, lo, up[:, :2]), 'must have the shape'),
    (lambda x, f, lo, up: (x, HISTORY_STEPS - 1, lo, up), 'free_from must be in'),
    (lambda x, f, lo, up: (x, x.shape[0] + 1, lo, up), 'free_from must be in'),
    (lambda x, f, lo, up: (x, 9.0, lo, up), 'free_from must be an integer'),
    (lambda x, f, lo, up: (x, True, lo, up), 'free_from must be an integer'),
    (lambda x, f, lo, up: (np.where(np.arange(x.size).reshape(x.shape) == 5, np.nan, x), f, lo,
                           up), 'x_ref contains NaN or inf'),
    (lambda x, f, lo, up: (x + np.where(np.arange(x.size).reshape(x.shape) == 7, np.inf, 0.0),
                           f, lo, up), 'x_ref contains NaN or inf'),
    (lambda x, f, lo, up: (x, f, np.where(np.arange(lo.size).reshape(lo.shape) == lo.size - 1,
                                          np.nan, lo), up), 'NaN or inf on free rows'),
    (lambda x, f, lo, up: (x, f, lo, up + np.inf), 'NaN or inf on free rows'),
    (lambda x, f, lo, up: (x, f, lo + 0.01, up), 'eps_lower <= 0 <= eps_upper'),
    (lambda x, f, lo, up: (x, f, lo, up - 0.03), 'eps_lower <= 0 <= eps_upper'),
])
def test_invalid_input_raises_value_error(smoother, mutate, message):
    with pytest.raises(ValueError, match=message):
        smoother.solve(*mutate(*_valid_input()))


@pytest.mark.parametrize('kwargs, message', [
    ({'time_limit_s': 0.0}, 'time_limit_s'),
    ({'time_limit_s': float('nan')}, 'time_limit_s'),
    ({'time_limit_s': -1.0}, 'time_limit_s'),
    ({'no_such_setting': 1}, 'invalid OSQP settings'),
    ({'max_rounds': 0}, 'max_rounds'),
    ({'max_rounds': 1.5}, 'max_rounds'),
])
def test_invalid_construction_raises_value_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        JerkSmoother(**kwargs)


def test_prepare_rejects_unfrozen_history_and_ignores_empty_shapes():
    smoother = JerkSmoother()
    with pytest.raises(ValueError, match='cannot prepare'):
        smoother.prepare(53, HISTORY_STEPS - 1, 7)
    smoother.prepare(53, 60, 7)     # a delay window longer than the chunk: nothing to set up
    smoother.prepare(53, 9, 0)
    assert not smoother._problems


def test_osqp_overrides_trade_speed_for_accuracy():
    x_ref, free_from, lower, upper = lipo_instance(np.random.default_rng(16))
    optimum = jerk_objective(x_ref + exact_eps(x_ref, free_from, lower, upper))
    fast = JerkSmoother().solve(x_ref, free_from, lower, upper)
    precise = JerkSmoother(max_iter=4000, check_termination=25, eps_abs=1e-7,
                           eps_rel=1e-7).solve(x_ref, free_from, lower, upper)
    assert precise.status == 'solved'
    assert precise.iterations > fast.iterations
    assert (precise.objective - optimum) / optimum <= 1e-4
    fixed_rho = JerkSmoother(rho=0.02).solve(x_ref, free_from, lower, upper)
    assert fixed_rho.status == 'solved'
    assert_box_and_frozen(fixed_rho, free_from, lower, upper)
