"""
Tests written to kill the survivors of qp.py's mutation run (docs/testing.md).

Each test checks behaviour the docstrings state: the jerk stencil, the certificate's bound,
the infeasibility relaxations and their rounding allowance (in favour of "feasible"), the
repair's feasibility, the trivial shapes, the validation messages (field and rule), the
round-budget rule and the set-up cache. Kept fast: mutmut runs this file once per mutant.
"""

import math
import re

from lipo_ros.core import qp
from lipo_ros.core.qp import HISTORY_STEPS, jerk_objective, JerkSmoother
import numpy as np
import osqp
import pytest
from scipy import sparse
from test_qp import _fake_solve, _smoother_with, bench_qp, SlowClock, smooth_instance
from test_qp_rate_limits import _count_setups, limit_excess


def _box_instance(seed=0, num_joints=3):
    rng = np.random.default_rng(seed)
    return bench_qp.transition_instance(rng, 'offset 1 joint', num_joints=num_joints)


# --- the jerk stencil ---------------------------------------------------------------------

def test_third_differences_are_the_jerk_stencil():
    x = np.random.default_rng(1).normal(size=(9, 2))
    np.testing.assert_allclose(qp._third_differences(x), np.diff(x, n=3, axis=0),
                               rtol=0, atol=1e-12)
    assert jerk_objective(x[:3]) == 0.0           # no third difference in three rows
    np.testing.assert_allclose(jerk_objective(x[:4]), float(np.sum(np.diff(x[:4], 3, 0) ** 2)),
                               rtol=1e-12)


def test_kron_with_the_identity_keeps_empty_rows_and_columns():
    # The matrix's last row and column are empty: the shape must still be kron's.
    matrix = np.array([[1.0, 0.0, 2.0, 0.0], [0.0, -3.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    for joints in (1, 3):
        built = qp._kron_identity_csc(matrix, joints)
        expected = sparse.kron(sparse.csc_matrix(matrix), sparse.identity(joints)).tocsc()
        assert built.shape == expected.shape == (3 * joints, 4 * joints)
        np.testing.assert_array_equal(built.toarray(), expected.toarray())


# --- the certificate ----------------------------------------------------------------------

def _certificate_for(x_ref, free_from, lower, upper):
    smoother = JerkSmoother()
    problem = smoother._problem(x_ref.shape[0], free_from, x_ref.shape[1])
    num_free = x_ref.shape[0] - free_from
    data = problem.data_map @ x_ref
    return qp._GapCertificate(problem.free_hessian, data[:num_free], jerk_objective(x_ref),
                              lower[free_from:], upper[free_from:])


def test_the_certificate_is_a_lower_bound_tight_at_the_optimum_on_an_asymmetric_box():
    # Joint limits make the box asymmetric (the middle term of the bound).
    x_ref, free_from, lower, upper = _box_instance(2)
    lower = 0.3 * lower
    shape = (x_ref.shape[0], free_from, x_ref.shape[1])
    optimum_eps = bench_qp.ExactSolver(*shape).solve(x_ref, free_from, lower, upper)
    optimum = jerk_objective(x_ref + optimum_eps)
    rng = np.random.default_rng(3)
    certificate = _certificate_for(x_ref, free_from, lower, upper)
    for _ in range(5):
        certificate.add(rng.uniform(-0.05, 0.05, optimum_eps[free_from:].shape))
        bound = certificate._fixed + float(certificate.lower_bound.sum())
        assert bound <= optimum * (1 + 1e-9)
    # At the optimum pushed outward on its active samples the projection is the optimum:
    # its bound is the optimum itself (KKT), the raw point's is lower.
    free = optimum_eps[free_from:]
    outward = np.where(free >= upper[free_from:] - 1e-12, 0.01,
                       np.where(free <= lower[free_from:] + 1e-12, -0.01, 0.0))
    assert np.any(outward)
    certificate = _certificate_for(x_ref, free_from, lower, upper)
    certificate.add(free + outward)
    bound = certificate._fixed + float(certificate.lower_bound.sum())
    np.testing.assert_allclose(bound, optimum, rtol=1e-6)
    np.testing.assert_allclose(certificate.objective(), optimum, rtol=1e-9)
    # A worse point later does not replace the best one.
    certificate.add(np.zeros_like(free))
    np.testing.assert_allclose(certificate.best_eps, np.clip(free + outward, lower[free_from:],
                                                             upper[free_from:]), atol=0)
    np.testing.assert_allclose(certificate.objective(), optimum, rtol=1e-9)


def test_a_reference_without_jerk_is_certified_with_a_zero_gap():
    x_ref = np.zeros((20, 2))
    bound = np.full_like(x_ref, 0.01)
    result = JerkSmoother().solve(x_ref, 8, -bound, bound)
    assert result.status == 'solved'
    assert result.objective == 0.0
    assert result.gap_bound == 0.0


# --- rounds, budget, settings ---------------------------------------------------------------

def test_rounds_continue_from_the_iterate_until_certified():
    # Rounds continue OSQP's iteration (warm start from its iterate): a smooth closed-loop
    # chunk, which needs several rounds, is certified within 1 %; 34-iteration restarts never.
    instance = smooth_instance(np.random.default_rng(30))
    result = JerkSmoother(max_rounds=6).solve(*instance)
    assert result.iterations > qp.DEFAULT_OSQP_SETTINGS['max_iter']
    assert result.gap_bound <= qp.GAP_TARGET


def test_a_second_round_continues_the_first():
    # With a fixed rho, two rounds of 34 iterations are one run of 68 (the iterate carried
    # over): the answer is at least as good as 68 iterations at once, not a restart's.
    instance = smooth_instance(np.random.default_rng(31))
    rounds = JerkSmoother(rho=0.05, max_rounds=2).solve(*instance)
    assert rounds.iterations == 2 * qp.DEFAULT_OSQP_SETTINGS['max_iter']
    straight = JerkSmoother(rho=0.05, max_rounds=1, max_iter=68).solve(*instance)
    first = JerkSmoother(rho=0.05, max_rounds=1).solve(*instance)
    assert straight.objective < first.objective
    assert rounds.objective <= straight.objective * (1 + 1e-9)


def test_a_budget_that_started_long_after_the_clock_still_allows_rounds(monkeypatch):
    # "Another round only if it fits": elapsed time, not the clock's reading, decides.
    instance = smooth_instance(np.random.default_rng(30))
    unhurried = JerkSmoother(max_rounds=6).solve(*instance)
    clock = SlowClock(1e-5)
    clock.now = 1000.0
    monkeypatch.setattr(qp.time, 'perf_counter', clock)
    result = JerkSmoother(time_limit_s=0.02, max_rounds=6).solve(*instance)
    assert result.iterations == unhurried.iterations
    np.testing.assert_array_equal(result.eps, unhurried.eps)


def test_a_fixed_rho_is_used_instead_of_the_fitted_one():
    instance = _box_instance(4)
    small = JerkSmoother(rho=1e-3, max_rounds=1).solve(*instance)
    large = JerkSmoother(rho=10.0, max_rounds=1).solve(*instance)
    assert not np.array_equal(small.eps, large.eps)


def test_the_rho_schedule_is_the_documented_fit():
    # Round 0: STIFF_JOINT_RHO_FACTOR x the stiffest joint's fit; round k: the RMS fit x
    # SMOOTH_MODES_RHO_FACTOR ** k; stiffness = 2 sqrt(sum r^2 / sum width^2).
    jerk = np.array([[0.3, 0.01], [-0.4, 0.02]])
    width_squared = np.array([0.02, 0.03])
    rho = JerkSmoother()._round_rho_schedule(jerk, width_squared)
    stiffest = 2.0 * math.sqrt(0.25 / 0.02)
    overall = 2.0 * math.sqrt(float(np.sum(jerk ** 2)) / 0.05)
    assert rho(0) == min(qp._rho_for(stiffest) * qp.STIFF_JOINT_RHO_FACTOR, qp.RHO_RANGE[1])
    for k in (1, 2, 3):
        assert rho(k) == max(qp._rho_for(overall) * qp.SMOOTH_MODES_RHO_FACTOR ** k,
                             qp.RHO_RANGE[0])


def test_time_left_is_the_fraction_of_the_budget_not_yet_used(monkeypatch):
    monkeypatch.setattr(qp.time, 'perf_counter', lambda: 10.25)
    assert JerkSmoother()._time_left(10.0, 0.5)                       # no budget
    budgeted = JerkSmoother(time_limit_s=0.5)
    assert budgeted._time_left(10.0, 0.5)                            # 0.25 of 0.5: exactly half
    assert not budgeted._time_left(10.0, 0.25)
    assert budgeted._time_left(10.125, 0.25)


# --- fallbacks and trivial shapes -----------------------------------------------------------

def test_fallbacks_report_the_iterations_spent(monkeypatch):
    instance = _box_instance(5)
    result = _smoother_with(_fake_solve(status=osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE),
                            instance).solve(*instance)
    assert (result.status, result.iterations) == ('fallback_not_converged', 7)
    assert result.used_fallback and np.all(result.eps == 0.0)
    assert result.eps.shape == instance[0].shape

    def failing_setup(self, *args, **kwargs):
        raise osqp.OSQPException(1)

    smoother = JerkSmoother()
    monkeypatch.setattr(osqp.OSQP, 'setup', failing_setup)
    result = smoother.solve(*_box_instance(6))
    assert (result.status, result.iterations) == ('fallback_solver_error', 0)


def test_no_iterate_from_osqp_is_a_nonfinite_fallback():
    instance = _box_instance(7)
    result = _smoother_with(_fake_solve(x=lambda size: None), instance).solve(*instance)
    assert result.status == 'fallback_nonfinite'


def test_an_iterate_clearly_jerkier_than_the_reference_is_no_improvement():
    x_ref, free_from, lower, upper = instance = _box_instance(8)
    width = upper[free_from:] - lower[free_from:]
    half_width = 0.5 * math.sqrt(float(np.vdot(width, width)) / width.size)
    reference = jerk_objective(x_ref)
    # An alternating eps inside the box: pick an amplitude 1.3-1.9x as jerky as the reference.
    pattern = (-1.0) ** np.arange(width.size).reshape(width.shape) * np.minimum(
        -lower[free_from:], upper[free_from:])
    for scale in np.linspace(0.0, 1.0, 2001):
        eps = np.zeros_like(x_ref)
        eps[free_from:] = scale * pattern
        if 1.3 <= jerk_objective(x_ref + eps) / reference <= 1.9:
            break
    else:
        pytest.fail('no amplitude gives 1.3-1.9x the reference jerk')
    fake = _fake_solve(x=lambda size: (scale * pattern).ravel() / half_width)
    result = _smoother_with(fake, instance).solve(*instance)
    # Three rounds of the fake's 7 iterations (it never certifies).
    assert (result.status, result.iterations) == ('fallback_no_improvement',
                                                  7 * qp.DEFAULT_MAX_ROUNDS)


def test_a_budget_that_ran_out_before_any_gain_is_a_time_limit_fallback():
    instance = _box_instance(9)
    fake = _fake_solve(status=osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED)   # the iterate 0
    result = _smoother_with(fake, instance).solve(*instance)
    assert (result.status, result.used_fallback, result.iterations) == (
        'fallback_time_limit', True, 7)
    assert result.eps.shape == instance[0].shape and np.all(result.eps == 0.0)
    assert result.objective == jerk_objective(instance[0])


def test_trivial_shapes_are_solved_without_iterations():
    x_ref, free_from, lower, upper = _box_instance(10)
    rows = x_ref.shape[0]
    for args in ((x_ref, rows, lower, upper),                        # nothing free
                 (x_ref[:, :0], free_from, lower[:, :0], upper[:, :0]),   # no joint
                 (x_ref, free_from, 0.0 * lower, 0.0 * upper)):      # a box of width 0
        for result in (JerkSmoother().solve(*args),
                       JerkSmoother().solve_rate_limited(*args, np.full(args[0].shape[1], 0.01),
                                                         np.full(args[0].shape[1], 0.001))):
            assert (result.status, result.iterations) == ('solved', 0) or (
                result.status == 'solved_without_rate_limits')
            assert result.eps.shape == args[0].shape and np.all(result.eps == 0.0)
            assert result.objective == jerk_objective(args[0])
            if result.status == 'solved':
                assert result.gap_bound == 0.0


def test_four_rows_with_one_free_row_are_solved():
    # The smallest shape with a jerk row: moving the free sample removes jerk.
    x_ref = np.array([[0.0], [0.0], [0.0], [0.01]])
    bound = np.array([[0.0], [0.0], [0.0], [0.02]])
    result = JerkSmoother().solve(x_ref, HISTORY_STEPS, -bound, bound)
    assert result.objective < 0.01 * jerk_objective(x_ref)
    # With a step limit the seam breaks, it is met (not dropped).
    limited = JerkSmoother().solve_rate_limited(x_ref, HISTORY_STEPS, -bound, bound,
                                                np.array([0.005]))
    assert limited.status == 'solved'
    assert limit_excess(x_ref + limited.eps, HISTORY_STEPS, np.array([0.005]), None) <= 0.0


def test_without_limits_the_rate_limited_call_is_the_box_solve():
    instance = _box_instance(11)
    plain = JerkSmoother().solve(*instance)
    for result in (JerkSmoother().solve_rate_limited(*instance),
                   JerkSmoother().solve_rate_limited(*instance, None, None)):
        assert (result.status, result.iterations) == (plain.status, plain.iterations)
        np.testing.assert_array_equal(result.eps, plain.eps)


def test_a_rate_limited_answer_reports_its_objective_and_time():
    x_ref, free_from, lower, upper = _box_instance(12)
    joints = x_ref.shape[1]
    before = qp.time.perf_counter()
    result = JerkSmoother().solve_rate_limited(x_ref, free_from, 0.0 * lower, 0.0 * upper,
                                               np.full(joints, 1e-4), np.full(joints, 1e-5))
    elapsed = qp.time.perf_counter() - before
    # A box of width 0 cannot meet limits the reference breaks: dropped, eps 0.
    assert result.status == 'solved_without_rate_limits' and not result.used_fallback
    assert np.all(result.eps == 0.0)
    assert result.objective == jerk_objective(x_ref + result.eps)
    assert 0.0 <= result.solve_time_s <= elapsed


# --- validation -----------------------------------------------------------------------------

@pytest.mark.parametrize('change, message', [
    (lambda x, lo, up: (np.where(x == x.max(), np.nan, x), lo, up),
     'x_ref contains NaN or inf'),
    (lambda x, lo, up: (x, lo, up + np.inf),
     'eps_lower / eps_upper contain NaN or inf on free rows'),
    (lambda x, lo, up: (x, lo + 1.0, up + 1.0),
     'need eps_lower <= 0 <= eps_upper on free rows (eps = 0 must be feasible)'),
])
def test_validation_messages_name_the_field_and_the_rule(change, message):
    x_ref, free_from, lower, upper = _box_instance(13)
    x_ref, lower, upper = change(x_ref, lower, upper)
    with pytest.raises(ValueError, match=f'^{re.escape(message)}$'):
        JerkSmoother().solve(x_ref, free_from, lower, upper)


def test_huge_finite_bounds_are_not_reported_as_inf():
    x_ref, free_from, lower, upper = _box_instance(14)
    # Their sums are finite; the sum of the lower minus the upper's would not be.
    lower, upper = lower.copy(), upper.copy()
    lower[free_from, 0] = -1e308
    upper[free_from, 0] = 1e308
    result = JerkSmoother().solve(x_ref, free_from, lower, upper)
    assert result.eps.shape == x_ref.shape


@pytest.mark.parametrize('which, name', [(0, 'max_step_change'),
                                         (1, 'max_second_difference')])
def test_rate_limit_validation_names_the_limit(which, name):
    x_ref, free_from, lower, upper = _box_instance(15)
    limits = [np.full(x_ref.shape[1], 0.1), np.full(x_ref.shape[1], 0.01)]
    limits[which] = -limits[which]
    with pytest.raises(ValueError, match=f'^{name} must be finite and >= 0'):
        JerkSmoother().solve_rate_limited(x_ref, free_from, lower, upper, *limits)
    limits[which] = np.zeros(x_ref.shape[1])        # zero is a limit (a joint held still)
    result = JerkSmoother().solve_rate_limited(x_ref, free_from, lower, upper, *limits)
    assert result.status in ('solved', 'solved_without_rate_limits')


# --- the infeasibility relaxations ---------------------------------------------------------

def test_pairwise_relaxation_allows_rounding_and_catches_a_fall_too_steep():
    tolerance = qp.UNREACHABLE_TOLERANCE_RAD
    # An interval empty by no more than the rounding allowance counts as feasible.
    assert not np.any(qp._pairwise_unreachable(np.array([[tolerance]]), np.array([[0.0]]),
                                               np.array([1.0])))
    # From 5 to at most 3.5 in one step of at most 1: the constraint between rows 1 and 2.
    low = np.array([[-10.0], [5.0], [3.5]])
    high = np.array([[10.0], [5.0], [3.5]])
    assert np.all(qp._pairwise_unreachable(low, high, np.array([1.0])))
    assert not np.any(qp._pairwise_unreachable(low, high, np.array([1.5])))


def _reach_instance(target):
    """Return a joint at rest that must be at ``target`` after four steps (box 0 there)."""
    x_ref = np.zeros((HISTORY_STEPS + 4, 1))
    x_ref[-1] = target
    bound = np.zeros_like(x_ref)
    bound[HISTORY_STEPS:-1] = 10.0
    return x_ref, HISTORY_STEPS, -bound, bound


@pytest.mark.parametrize('sign', [1.0, -1.0])
def test_the_reach_relaxation_counts_the_velocity_growth_capped_by_the_step_limit(sign):
    # From rest with a = 0.25 and a step limit of 0.5: at most 0.25 + 0.5 + 0.5 + 0.5 = 1.75
    # in four steps (uncapped growth would allow 2.5, the step limit alone 2.0).
    limits = {1: np.array([0.5]), 2: np.array([0.25])}

    def unreachable(target):
        x_ref, free_from, lower, upper = _reach_instance(sign * target)
        return bool(np.any(qp._rate_limits_unreachable(x_ref, free_from, lower[free_from:],
                                                       upper[free_from:], limits)))

    assert unreachable(1.8)
    assert not unreachable(1.75)                 # exactly reachable
    assert not unreachable(1.75 + qp.UNREACHABLE_TOLERANCE_RAD)   # within the allowance


# --- the repair -----------------------------------------------------------------------------

def _repaired(x_ref, free_from, eps_free, lower, upper, limits):
    eps = qp._repair_rate_limits(x_ref, free_from, eps_free, lower[free_from:],
                                 upper[free_from:], limits)
    assert eps is not None
    assert np.all(eps[:free_from] == 0.0)
    assert np.all(eps[free_from:] >= lower[free_from:])
    assert np.all(eps[free_from:] <= upper[free_from:])
    assert limit_excess(x_ref + eps, free_from, limits.get(1), limits.get(2)) <= 0.0
    return eps


def _jump_instance(rows=30, jump=0.05):
    """Return a joint at rest whose reference jumps by ``jump`` at row 10, box +-0.1."""
    x_ref = np.zeros((rows, 1))
    x_ref[10:] = jump
    bound = np.zeros_like(x_ref)
    bound[HISTORY_STEPS + 1:] = 0.1
    return x_ref, HISTORY_STEPS + 1, -bound, bound


@pytest.mark.parametrize('jump', [0.05, -0.05])
def test_a_repair_follows_a_jump_through_the_acceleration_limit(jump):
    # The clamps propagate many rows past the jump (a ramp within 0.004 per step^2).
    x_ref, free_from, lower, upper = _jump_instance(jump=jump)
    eps = _repaired(x_ref, free_from, np.zeros_like(x_ref[free_from:]), lower, upper,
                    {1: np.array([0.02]), 2: np.array([0.004])})
    assert np.count_nonzero(eps) > 6


def test_a_repair_with_only_a_second_difference_limit():
    x_ref, free_from, lower, upper = _jump_instance()
    _repaired(x_ref, free_from, np.zeros_like(x_ref[free_from:]), lower, upper,
              {2: np.array([0.004])})


def test_a_repair_passes_a_sample_whose_box_has_no_width():
    # Rows 12-13 are held (a box of width 0: a locked sample) where the ramp that the repair
    # clamps after the jump at row 10 (0.02, 0.04, ...) arrives: its interval is one point.
    x_ref, free_from, lower, upper = _jump_instance()
    lower, upper = lower.copy(), upper.copy()
    lower[12:14] = upper[12:14] = 0.0
    eps = _repaired(x_ref, free_from, np.zeros_like(x_ref[free_from:]), lower, upper,
                    {1: np.array([0.02])})
    assert np.all(eps[12:14] == 0.0) and eps[10, 0] != 0.0


def test_a_repair_fixes_what_the_iterate_breaks_on_a_reference_within_the_limits():
    # Joint 1 ramps at 0.009 per step (limit 0.01); the iterate adds 3 mrad on one sample:
    # the step into it breaks the limit (the positions are x_ref + eps).
    x_ref = np.zeros((20, 2))
    x_ref[:, 1] = 0.009 * np.arange(20)
    bound = np.zeros_like(x_ref)
    bound[HISTORY_STEPS + 1:] = 0.05
    iterate = np.zeros_like(x_ref[HISTORY_STEPS + 1:])
    iterate[6, 1] = 0.003
    eps = _repaired(x_ref, HISTORY_STEPS + 1, iterate, -bound, bound,
                    {1: np.array([0.01, 0.01])})
    assert np.any(eps[:, 1] != 0.0) and np.all(eps[:, 0] == 0.0)


# --- prepare and the cache ------------------------------------------------------------------

def test_prepare_sets_up_the_smallest_shapes_and_ignores_empty_ones(monkeypatch):
    setups = _count_setups(monkeypatch)
    smoother = JerkSmoother()
    smoother.prepare(4, HISTORY_STEPS, 1)            # one free row: set up
    smoother.prepare(20, 20, 2)                      # nothing free: ignored
    assert len(setups) == 1
    x_ref = np.array([[0.0], [0.0], [0.0], [0.01]])
    bound = np.array([[0.0], [0.0], [0.0], [0.02]])
    smoother.solve(x_ref, HISTORY_STEPS, -bound, bound)
    assert len(setups) == 1                         # prepared: no set-up in the solve


def test_the_cache_keeps_its_bound_of_problems_and_evicts_the_oldest(monkeypatch):
    setups = _count_setups(monkeypatch)
    smoother = JerkSmoother()
    shapes = [(HISTORY_STEPS + 4, HISTORY_STEPS + 1 + delay % 3, 1 + delay // 3)
              for delay in range(qp.MAX_CACHED_SHAPES)]
    for shape in shapes:
        smoother.prepare(*shape)
    for shape in shapes:
        smoother.prepare(*shape)                     # all still there
    assert len(setups) == qp.MAX_CACHED_SHAPES
    smoother.prepare(HISTORY_STEPS + 5, HISTORY_STEPS + 1, 1)     # one more: the oldest goes
    smoother.prepare(*shapes[-1])
    assert len(setups) == qp.MAX_CACHED_SHAPES + 1
    smoother.prepare(*shapes[0])
    assert len(setups) == qp.MAX_CACHED_SHAPES + 2
