"""
The rate-limited jerk QP: every velocity / acceleration limit holds exactly, at the default budget.

"Every step" includes the seam with the frozen part: the first differences that touch a free
sample reach back to the frozen rows (and, right after a switch, to the history rows). The
exact reference is piqp with the limits as inequalities (benchmarks/bench_qp.py).
"""

from lipo_ros.core import qp
from lipo_ros.core.qp import HISTORY_STEPS, jerk_objective, JerkSmoother
import numpy as np
import pytest
from test_qp import bench_qp, SlowClock  # the benchmark's instance generators

DEFAULT_BUDGET_S = 0.02      # LipoConfig.solver_time_limit_s


def limit_excess(positions, free_from, step_limit, second_limit):
    """Return the largest excess over the limits of any difference touching a free row."""
    excess = 0.0
    for order, limit in ((1, step_limit), (2, second_limit)):
        if limit is None:
            continue
        # Differences that end at row free_from .. N-1: the first ones start in frozen rows.
        differences = np.diff(positions[free_from - order:], n=order, axis=0)
        excess = max(excess, float(np.max(np.abs(differences) - limit, initial=-np.inf)))
    return excess


def assert_box_and_frozen(result, free_from, eps_lower, eps_upper):
    assert np.all(result.eps[:free_from] == 0.0)
    assert np.all(result.eps[free_from:] >= eps_lower[free_from:])
    assert np.all(result.eps[free_from:] <= eps_upper[free_from:])


def test_limits_hold_exactly_on_realistic_transitions_at_the_default_budget():
    # Issue 13 item 3: every chunk ended in fallback_time_limit at the default 20 ms budget.
    rng = np.random.default_rng(20241301)
    instances = bench_qp.rate_limited_instances(rng, 60)
    smoother = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S)
    for x_ref, free_from, *_ in instances:     # as the timeline prepares its shapes
        smoother.prepare(*x_ref.shape[:1], free_from, x_ref.shape[1], rate_limit_orders=(1, 2))
    exact = {}
    over_a_limit = solved = feasible = 0
    gaps = []
    for instance in instances:
        x_ref, free_from, lower, upper, step, second = instance
        key = (x_ref.shape[0], free_from, x_ref.shape[1])
        exact.setdefault(key, bench_qp.ExactRateSolver(*key))
        optimum_eps = exact[key].solve(*instance)
        over_a_limit += limit_excess(x_ref, free_from, step, second) > 0.0
        result = smoother.solve_rate_limited(*instance)
        assert not result.used_fallback, result.status
        assert_box_and_frozen(result, free_from, lower, upper)
        if result.status == 'solved':
            solved += 1
            # Exactly: no tolerance, every difference that touches a free row.
            assert limit_excess(x_ref + result.eps, free_from, step, second) <= 0.0
        if optimum_eps is not None:
            feasible += 1
            if result.status == 'solved':
                optimum = jerk_objective(x_ref + optimum_eps)
                gaps.append((result.objective - optimum) / optimum)
    assert over_a_limit >= 20        # the references themselves break the limits, a little
    # Dropping the limits is for problems nothing can make feasible; greedy repair may miss a
    # barely feasible one (measured: 1 of 80).
    assert solved >= feasible - 2
    assert max(gaps) <= 0.01, f'worst gap {max(gaps):.2e}'


def _seam_instance(num_joints=3, free_from=HISTORY_STEPS + 6, num_rows=HISTORY_STEPS + 50):
    """Return a frozen part at 0.95 of the step limit and a reference that steps past it."""
    step, second = np.full(num_joints, 0.06), np.full(num_joints, 0.02)
    rows = np.arange(num_rows, dtype=float)[:, None]
    x_ref = 0.95 * step * rows * np.ones((1, num_joints))
    # The reference's first free sample is 5 mrad too far: step and second difference both
    # break at the seam (and only there); the 20 mrad box can fix it.
    x_ref[free_from:] += 0.005
    bound = np.zeros_like(x_ref)
    bound[free_from:] = 0.02
    return x_ref, free_from, -bound, bound, step, second


def test_the_seam_with_the_frozen_rows_is_limited_too():
    x_ref, free_from, lower, upper, step, second = _seam_instance()
    assert limit_excess(x_ref, free_from, step, second) > 1e-3
    # Inside the free part alone the reference keeps the limits: only the seam can fail.
    assert np.max(np.abs(np.diff(x_ref[free_from:], axis=0))) < step.min()
    result = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S).solve_rate_limited(
        x_ref, free_from, lower, upper, step, second)
    assert result.status == 'solved'
    assert_box_and_frozen(result, free_from, lower, upper)
    assert limit_excess(x_ref + result.eps, free_from, step, second) <= 0.0


@pytest.mark.parametrize('orders', [(1,), (2,), (1, 2)])
def test_each_limit_alone_holds(orders):
    rng = np.random.default_rng(20241302)
    smoother = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S)
    for instance in bench_qp.rate_limited_instances(rng, 12):
        x_ref, free_from, lower, upper, step, second = instance
        step = step if 1 in orders else None
        second = second if 2 in orders else None
        result = smoother.solve_rate_limited(x_ref, free_from, lower, upper, step, second)
        assert not result.used_fallback
        assert_box_and_frozen(result, free_from, lower, upper)
        if result.status == 'solved':
            assert limit_excess(x_ref + result.eps, free_from, step, second) <= 0.0


def test_repair_reaches_back_to_the_frozen_rows():
    # The last guarantee is the repair: from an answer that breaks the seam, it must fix it.
    x_ref, free_from, lower, upper, step, second = _seam_instance()
    eps = qp._repair_rate_limits(x_ref, free_from, np.zeros_like(x_ref[free_from:]),
                                 lower[free_from:], upper[free_from:], {1: step, 2: second})
    assert eps is not None
    assert limit_excess(x_ref + eps, free_from, step, second) <= 0.0
    assert np.all(eps[free_from:] >= lower[free_from:])
    assert np.all(eps[free_from:] <= upper[free_from:])


def test_prepare_sets_up_the_rate_limited_problem(monkeypatch):
    import osqp

    x_ref, free_from, lower, upper, step, second = _seam_instance()
    smoother = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S)
    smoother.prepare(x_ref.shape[0], free_from, x_ref.shape[1], rate_limit_orders=(1, 2))
    setups = []
    monkeypatch.setattr(osqp.OSQP, 'setup', lambda self, *args, **kwargs: setups.append(1))
    assert smoother.solve_rate_limited(x_ref, free_from, lower, upper, step,
                                       second).status == 'solved'
    assert setups == []
    with pytest.raises(ValueError, match='rate_limit_orders'):
        smoother.prepare(x_ref.shape[0], free_from, x_ref.shape[1], rate_limit_orders=(3,))


def test_limits_nothing_can_meet_are_dropped_visibly():
    # The frozen part already moves at twice the step limit: no free sample can follow it.
    x_ref, free_from, lower, upper, step, second = _seam_instance()
    x_ref = 2.0 * x_ref
    result = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S).solve_rate_limited(
        x_ref, free_from, lower, upper, step, second)
    assert result.status == 'solved_without_rate_limits'
    assert not result.used_fallback
    assert_box_and_frozen(result, free_from, lower, upper)


@pytest.mark.parametrize('limit', [np.nan, np.inf, -1.0])
def test_invalid_limits_raise_value_error(limit):
    x_ref, free_from, lower, upper, step, second = _seam_instance()
    with pytest.raises(ValueError, match='max_step_change'):
        JerkSmoother().solve_rate_limited(x_ref, free_from, lower, upper,
                                          np.full_like(step, limit), second)


def test_an_answer_finished_past_the_budget_is_used_not_thrown_away(monkeypatch):
    # Issue 12 item 4 on this path: the final check of the wall time against the budget
    # replaced a finished, checked answer by eps = 0.
    x_ref, free_from, lower, upper, step, second = _seam_instance()
    smoother = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S)
    smoother.prepare(x_ref.shape[0], free_from, x_ref.shape[1], rate_limit_orders=(1, 2))
    monkeypatch.setattr(qp.time, 'perf_counter', SlowClock(0.025))   # the budget gone at once
    result = smoother.solve_rate_limited(x_ref, free_from, lower, upper, step, second)
    assert result.status == 'solved' and not result.used_fallback
    assert result.solve_time_s > DEFAULT_BUDGET_S
    assert_box_and_frozen(result, free_from, lower, upper)
    assert limit_excess(x_ref + result.eps, free_from, step, second) <= 0.0


def test_limits_nothing_can_meet_cost_no_round_on_the_rate_limited_problem():
    # Issue 13 item 3 (p99 with limits on): about one reference in four of the bench family
    # cannot be brought within the limits inside the box, and each paid three rate-limited
    # OSQP rounds and four failed repairs before the box-only problem (136 iterations, 2.5 ms,
    # the p99 of the limits-on row). Relaxations now prove it before any round.
    rng = np.random.default_rng(20241303)
    instances = bench_qp.rate_limited_instances(rng, 80)
    smoother = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S)
    box_only = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S)
    exact = {}
    infeasible = recognised = 0
    for instance in instances:
        x_ref, free_from, lower, upper, step, second = instance
        key = (x_ref.shape[0], free_from, x_ref.shape[1])
        exact.setdefault(key, bench_qp.ExactRateSolver(*key))
        if exact[key].solve(*instance) is not None:
            continue
        infeasible += 1
        result = smoother.solve_rate_limited(*instance)
        assert result.status == 'solved_without_rate_limits'
        assert_box_and_frozen(result, free_from, lower, upper)
        box_iterations = box_only.solve(x_ref, free_from, lower, upper).iterations
        # At most one round of max_iter on the rate-limited problem, usually none.
        assert result.iterations <= box_iterations + qp.DEFAULT_OSQP_SETTINGS['max_iter']
        recognised += result.iterations == box_iterations
    assert infeasible >= 15
    assert recognised >= 0.9 * infeasible, (recognised, infeasible)


def test_at_most_one_round_on_the_rate_limited_problem():
    # After a failed repair, a second and third round (and a repair each) saved 1 QP in 600
    # (measured: its limits held instead of being dropped) and made the limits-on row's
    # slowest solves (136-170 iterations, 2.5-3 ms): one round, then the repair.
    rng = np.random.default_rng(5)
    smoother = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S)
    box_only = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S)
    round_iterations = qp.DEFAULT_OSQP_SETTINGS['max_iter']
    dropped = 0
    for x_ref, free_from, lower, upper, step, second in bench_qp.rate_limited_instances(
            rng, 260):
        result = smoother.solve_rate_limited(x_ref, free_from, lower, upper, step, second)
        assert not result.used_fallback
        if result.status == 'solved':
            assert result.iterations == round_iterations
        else:
            dropped += 1
            box = box_only.solve(x_ref, free_from, lower, upper)
            assert result.iterations - box.iterations <= round_iterations
    assert dropped >= 40


def _relaxed_instances(rng, count):
    """Return rate-limited instances, half of them with limits or bounds tightened."""
    instances = []
    for index, instance in enumerate(bench_qp.rate_limited_instances(rng, count)):
        x_ref, free_from, lower, upper, step, second = instance
        if index % 2:
            factor = rng.uniform(0.3, 1.0)
            step, second = step * factor, second * rng.uniform(0.3, 1.0)
            lower, upper = lower * factor, upper * factor
        instances.append((x_ref, free_from, lower, upper, step, second))
    return instances


@pytest.mark.parametrize('orders', [(1,), (2,), (1, 2)])
def test_the_infeasibility_relaxations_never_reject_a_feasible_problem(orders):
    # They decide to drop the limits without a solve: only where piqp finds no solution.
    rng = np.random.default_rng(20241305)
    instances = _relaxed_instances(rng, 60)
    proven = 0
    for x_ref, free_from, lower, upper, step, second in instances:
        limits = {order: limit for order, limit in ((1, step), (2, second)) if order in orders}
        if not qp._rate_limits_unreachable(x_ref, free_from, lower[free_from:],
                                           upper[free_from:], limits):
            continue
        proven += 1
        rows, joints = x_ref.shape
        solver = bench_qp.ExactRateSolver(rows, free_from, joints)
        # piqp with the other limit switched off (a huge limit) where only one is tested.
        huge = np.full(joints, 1e3)
        assert solver.solve(x_ref, free_from, lower, upper, limits.get(1, huge),
                            limits.get(2, huge)) is None
    assert proven >= 5


def test_a_seam_no_sample_can_follow_is_recognised_before_any_round():
    # The frozen part moves at twice the step limit (the seam): proven without a QP round.
    x_ref, free_from, lower, upper, step, second = _seam_instance()
    x_ref = 2.0 * x_ref
    assert qp._rate_limits_unreachable(x_ref, free_from, lower[free_from:], upper[free_from:],
                                       {1: step, 2: second})
    result = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S).solve_rate_limited(
        x_ref, free_from, lower, upper, step, second)
    box = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S).solve(x_ref, free_from, lower, upper)
    assert result.status == 'solved_without_rate_limits'
    assert result.iterations == box.iterations
    np.testing.assert_array_equal(result.eps, box.eps)
