"""
The rate-limited jerk QP: every velocity / acceleration limit holds exactly, at the default budget.

"Every step" includes the seam with the frozen part: the first differences that touch a free
sample reach back to the frozen rows (and, right after a switch, to the history rows). The
exact reference is piqp with the limits as inequalities (benchmarks/bench_qp.py).
"""

import math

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
    smoother = JerkSmoother(time_limit_s=None)
    box_only = JerkSmoother(time_limit_s=None)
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
    # slowest solves (136-170 iterations, 2.5-3 ms): one round, then the repair. Rescue rounds
    # run only where the answer that meets the limits stays far from the iterate (5 QPs in
    # 1800, see the thin-corridor tests below); none of these needs one. (Rounds are counted:
    # no wall-time budget, which a loaded machine would let cut a round short.)
    rng = np.random.default_rng(5)
    smoother = JerkSmoother(time_limit_s=None)
    box_only = JerkSmoother(time_limit_s=None)
    round_iterations = qp.DEFAULT_OSQP_SETTINGS['max_iter']
    dropped = box_answers = 0
    for x_ref, free_from, lower, upper, step, second in bench_qp.rate_limited_instances(
            rng, 260):
        result = smoother.solve_rate_limited(x_ref, free_from, lower, upper, step, second)
        assert not result.used_fallback
        # The box-only problem is solved first (its answer is taken where it meets the
        # limits): its iterations, then at most one round on the rate-limited problem.
        box = box_only.solve(x_ref, free_from, lower, upper)
        if result.status == 'solved':
            assert result.iterations - box.iterations in (0, round_iterations)
            box_answers += result.iterations == box.iterations
        else:
            dropped += 1
            assert result.iterations - box.iterations <= round_iterations
    assert dropped >= 40
    assert box_answers < 260 - dropped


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
    # They decide to drop a joint's limits without a solve: only where piqp finds no solution
    # for that joint (the joints are independent).
    rng = np.random.default_rng(20241305)
    instances = _relaxed_instances(rng, 60)
    proven = 0
    for x_ref, free_from, lower, upper, step, second in instances:
        limits = {order: limit for order, limit in ((1, step), (2, second)) if order in orders}
        unreachable = qp._rate_limits_unreachable(x_ref, free_from, lower[free_from:],
                                                  upper[free_from:], limits)
        assert unreachable.shape == (x_ref.shape[1],)
        rows = x_ref.shape[0]
        solver = bench_qp.ExactRateSolver(rows, free_from, 1)
        # piqp with the other limit switched off (a huge limit) where only one is tested.
        huge = np.full(x_ref.shape[1], 1e3)
        for joint in np.flatnonzero(unreachable):
            proven += 1
            column = slice(joint, joint + 1)
            assert solver.solve(x_ref[:, column], free_from, lower[:, column],
                                upper[:, column], limits.get(1, huge)[column],
                                limits.get(2, huge)[column]) is None
    assert proven >= 5


def test_a_seam_no_sample_can_follow_is_recognised_before_any_round():
    # The frozen part moves at twice the step limit (the seam): proven without a QP round.
    x_ref, free_from, lower, upper, step, second = _seam_instance()
    x_ref = 2.0 * x_ref
    assert qp._rate_limits_unreachable(x_ref, free_from, lower[free_from:], upper[free_from:],
                                       {1: step, 2: second}).all()
    result = JerkSmoother(time_limit_s=None).solve_rate_limited(
        x_ref, free_from, lower, upper, step, second)
    box = JerkSmoother(time_limit_s=None).solve(x_ref, free_from, lower, upper)
    assert result.status == 'solved_without_rate_limits'
    assert result.rate_limits_dropped.all()
    assert result.iterations == box.iterations
    np.testing.assert_array_equal(result.eps, box.eps)


def _scipy_matrices(num_rows, free_from, num_joints, orders):
    """Return the set-up's matrices as scipy's kron/vstack/diags built them before."""
    from scipy import sparse

    num_free = num_rows - free_from
    stencil_rows = sparse.diags(qp._STENCIL, [0, 1, 2, 3], shape=(num_free, num_free + 3))
    jerk_rows = sparse.hstack([sparse.csr_matrix((num_free, free_from - 3)), stencil_rows],
                              format='csr')
    free_block = jerk_rows[:, free_from:].tocsc()
    data_map = sparse.vstack([free_block.T @ jerk_rows, jerk_rows], format='csr')
    hessian = sparse.triu(sparse.kron(free_block.T @ free_block, sparse.identity(num_joints),
                                      format='csc'), format='csc')
    blocks = [sparse.identity(num_free * num_joints, format='csr')]
    for order in orders:
        stencil = np.diff(np.eye(order + 1), n=order, axis=0)[0]
        rows = sparse.diags(list(stencil), list(range(order + 1)),
                            shape=(num_free, num_free + order)).tocsc()[:, order:]
        blocks.append(sparse.kron(rows, sparse.identity(num_joints), format='csr'))
    return (data_map.toarray(), (free_block.T @ free_block).toarray(), hessian,
            sparse.vstack(blocks, format='csc'))


def _assert_same_csc(actual, expected):
    # The same structure, not only the same values: OSQP's ordering and factorisation, and so
    # its iterates, follow the stored pattern.
    expected = expected.tocsc()
    assert actual.format == 'csc' and actual.shape == expected.shape
    np.testing.assert_array_equal(actual.indptr, expected.indptr)
    np.testing.assert_array_equal(actual.indices, expected.indices)
    np.testing.assert_array_equal(actual.data, expected.data)


@pytest.mark.parametrize('shape', [(53, 9, 7), (53, 13, 7), (52, 10, 6), (203, 12, 7),
                                   (6, 5, 1), (4, 3, 2), (53, 52, 3)])
def test_the_set_up_matrices_are_scipys_bit_for_bit(shape):
    # The set-up builds them from numpy (2-9 ms less per shape); anything else would change
    # every iterate the method was measured with. 203 x 7 takes the sparse branches.
    from scipy import sparse

    matrices = qp._ShapeMatrices(*shape)
    for orders in ((), (1,), (2,), (1, 2)):
        data_map, free_hessian, hessian, constraints = _scipy_matrices(*shape, orders)
        actual_map = matrices.data_map
        if sparse.issparse(actual_map):
            assert shape[0] == 203
            actual_map = actual_map.toarray()
        np.testing.assert_array_equal(actual_map, data_map)
        actual_hessian = matrices.free_hessian
        if sparse.issparse(actual_hessian):
            actual_hessian = actual_hessian.toarray()
        np.testing.assert_array_equal(actual_hessian, free_hessian)
        _assert_same_csc(matrices.hessian_upper, hessian)
        _assert_same_csc(matrices.constraints(orders), constraints)


def test_a_shapes_box_and_rate_problems_share_one_set_of_matrices():
    smoother = JerkSmoother()
    smoother.prepare(53, 10, 7, rate_limit_orders=(1, 2))
    smoother.prepare(53, 10, 7, rate_limit_orders=(1,))
    box = smoother._problem(53, 10, 7)
    for orders in ((1, 2), (1,)):
        rate = smoother._rate_problem(53, 10, 7, orders)
        assert rate is not box
        assert rate.data_map is box.data_map and rate.free_hessian is box.free_hessian
    assert len(smoother._shape_matrices) == 1


def test_set_up_asks_for_no_other_osqp_backend(monkeypatch):
    # Without the algebra named, every osqp.OSQP() tried to import the CUDA and MKL backends
    # first (two failed imports, 0.8-0.9 ms of a 2 ms set-up).
    import osqp.interface

    tried = []
    real_import = osqp.interface.importlib.import_module

    def recording_import(name, *args, **kwargs):
        tried.append(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(osqp.interface.importlib, 'import_module', recording_import)
    smoother = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S)
    smoother.prepare(53, 10, 7, rate_limit_orders=(1, 2))
    assert len(smoother._problems) == 2
    assert tried and set(tried) == {'osqp.ext_builtin'}


def test_a_prepared_problem_gives_the_answer_of_a_new_one_whatever_it_solved_before():
    # The rate-limited problem is set up and factorised once per shape and limit orders, then
    # only its vectors (and rho) change: every instance, after any others, gets the answer a
    # new smoother gives it, bit for bit (no time limit, so that the set-up inside the new
    # smoother's first solve cannot cut it short).
    rng = np.random.default_rng(20241331)
    instances = bench_qp.rate_limited_instances(rng, 24)
    # Other limit values on some: the vectors change, the problem stays.
    for index in range(0, len(instances), 3):
        x_ref, free_from, lower, upper, step, second = instances[index]
        instances[index] = (x_ref, free_from, lower, upper, 0.7 * step, 1.3 * second)
    kept = JerkSmoother()
    statuses = set()
    for instance in instances:
        cached = kept.solve_rate_limited(*instance)
        fresh = JerkSmoother().solve_rate_limited(*instance)
        assert (cached.status, cached.iterations) == (fresh.status, fresh.iterations)
        np.testing.assert_array_equal(cached.eps, fresh.eps)
        statuses.add(cached.status)
    assert statuses == {'solved', 'solved_without_rate_limits'}


def test_new_limit_values_reuse_the_problem_and_other_limit_orders_set_one_up(monkeypatch):
    # Limit values are OSQP bounds (vectors); which limits are on is the constraint matrix.
    rng = np.random.default_rng(20241332)
    instances = [instance for instance in bench_qp.rate_limited_instances(rng, 40)
                 if (instance[0].shape[0], instance[1]) == (53, 10)][:3]
    assert len(instances) == 3
    smoother = JerkSmoother()     # no time limit: answers comparable bit for bit
    smoother.prepare(53, 10, 7, rate_limit_orders=(1, 2))
    setups = []
    real_setup = qp.osqp.OSQP.setup

    def counting_setup(self, *args, **kwargs):
        setups.append(args[2].shape[0] // args[2].shape[1])    # constraint blocks
        return real_setup(self, *args, **kwargs)

    monkeypatch.setattr(qp.osqp.OSQP, 'setup', counting_setup)
    x_ref, free_from, lower, upper, step, second = instances[0]
    for factor in (1.0, 0.5, 2.0):
        smoother.solve_rate_limited(x_ref, free_from, lower, upper, factor * step,
                                    factor * second)
    assert setups == []
    # A limit switched off (or on) is another problem: set up once, then kept.
    kept_setups = []
    for instance in instances:
        x_ref, free_from, lower, upper, step, second = instance
        before = len(setups)
        only_velocity = smoother.solve_rate_limited(x_ref, free_from, lower, upper, step)
        both = smoother.solve_rate_limited(*instance)
        kept_setups.append(setups[before:])
        for result, limits in ((only_velocity, (step, None)), (both, (step, second))):
            reference = JerkSmoother().solve_rate_limited(x_ref, free_from, lower, upper,
                                                          *limits)
            assert (result.status, result.iterations) == (reference.status,
                                                          reference.iterations)
            np.testing.assert_array_equal(result.eps, reference.eps)
    # Set up once (where the box-only answer meets the velocity limit, not yet).
    assert sum(kept_setups, []) == [2]
    assert ('rate', 53, 10, 7, (1,)) in smoother._problems


def _thin_corridor_instance():
    """Return bench_qp's limits-on instance 25 of seed 0, whose iterate cannot be repaired."""
    rng = np.random.default_rng(1)      # bench_qp --seed 0 draws the limits-on row after ...
    for family in bench_qp.TRANSITION_FAMILIES:    # ... 300 instances of each family
        for _ in range(300):
            bench_qp.transition_instance(rng, family, *bench_qp.TARGET_SIZE)
    return bench_qp.rate_limited_instances(rng, 26)[25]


@pytest.mark.parametrize('pulls, rescue_rounds, worst_ratio, rounds', [
    (qp.RATE_RESCUE_PULLS, qp.RATE_RESCUE_ROUNDS, 1.01, 4),    # the default: within 1 %
    ((), qp.RATE_RESCUE_ROUNDS, 1.01, 4),                      # rescue rounds alone
    (qp.RATE_RESCUE_PULLS, 0, 1.1, 1),                         # pulled repairs alone: 6 %
])
def test_an_iterate_the_repair_cannot_follow_still_ends_near_the_optimum(
        monkeypatch, pulls, rescue_rounds, worst_ratio, rounds):
    # Issue 13 item 3 (gap <= 1 %): the optimum rides on the box and on the limits on
    # consecutive samples, so the greedy repair of OSQP's iterate (0.09 % above the optimum,
    # 0.25 mrad over a limit) finds no way through; the repaired reference, which was the
    # answer, keeps 5.3x the optimal jerk.
    x_ref, free_from, lower, upper, step, second = instance = _thin_corridor_instance()
    shape = (x_ref.shape[0], free_from, x_ref.shape[1])
    optimum = jerk_objective(x_ref + bench_qp.ExactRateSolver(*shape).solve(*instance))
    limits = {1: step, 2: second}
    reference = qp._repair_rate_limits(x_ref, free_from, np.zeros_like(x_ref[free_from:]),
                                       lower[free_from:], upper[free_from:], limits)
    assert jerk_objective(x_ref + reference) > 5.0 * optimum
    monkeypatch.setattr(qp, 'RATE_RESCUE_PULLS', pulls)
    monkeypatch.setattr(qp, 'RATE_RESCUE_ROUNDS', rescue_rounds)
    # No wall-time budget: the rounds, not the machine's load, decide (a loaded machine cut
    # the 20 ms budget's fourth round here).
    result = JerkSmoother(time_limit_s=None).solve_rate_limited(*instance)
    assert result.status == 'solved'
    assert_box_and_frozen(result, free_from, lower, upper)
    assert limit_excess(x_ref + result.eps, free_from, step, second) <= 0.0
    assert result.objective == jerk_objective(x_ref + result.eps)
    assert optimum <= result.objective <= worst_ratio * optimum
    # Box-only rounds first (until one breaks the limits), then rescue rounds until the answer
    # is close to the iterate (here three), not all four.
    box = JerkSmoother(time_limit_s=None).solve(*instance[:4])
    box_iterations = result.iterations - rounds * qp.DEFAULT_OSQP_SETTINGS['max_iter']
    assert qp.DEFAULT_OSQP_SETTINGS['max_iter'] <= box_iterations <= box.iterations


def test_pulled_repairs_keep_an_answer_that_is_already_close():
    x_ref, free_from, lower, upper, step, second = _thin_corridor_instance()
    limits = {1: step, 2: second}
    every_joint = np.ones(x_ref.shape[1], dtype=bool)
    candidates = qp._RateCandidates(x_ref, free_from, lower[free_from:], upper[free_from:],
                                    limits)
    assert candidates.repair(np.zeros_like(x_ref[free_from:]), every_joint).all()
    eps = candidates.eps.copy()
    objective = jerk_objective(x_ref + eps)
    np.testing.assert_allclose(candidates.jerk.sum(), objective, rtol=1e-12)
    # The answer itself as the iterate: close, kept as it is.
    assert candidates.pull(eps[free_from:], every_joint, lambda: True)
    np.testing.assert_array_equal(candidates.eps, eps)
    # An iterate far from it (the mirror image): pulled, repaired, and taken only if better.
    far = -eps[free_from:]
    candidates.pull(far, every_joint, lambda: True)
    pulled = candidates.eps
    assert jerk_objective(x_ref + pulled) <= objective
    np.testing.assert_allclose(candidates.jerk.sum(), jerk_objective(x_ref + pulled),
                               rtol=1e-12)
    assert limit_excess(x_ref + pulled, free_from, step, second) <= 0.0
    # Without time left nothing is pulled (an iterate 0.9 of the way to the mirror image,
    # whose pulled repair would be taken above).
    candidates = qp._RateCandidates(x_ref, free_from, lower[free_from:], upper[free_from:],
                                    limits)
    candidates.repair(np.zeros_like(x_ref[free_from:]), every_joint)
    candidates.pull(far, every_joint, lambda: False)
    np.testing.assert_array_equal(candidates.eps, eps)


def test_rescue_rounds_stop_when_the_budget_is_used(monkeypatch):
    # Each rescue round starts only if one like the last fits in the budget: with the budget
    # gone at once the thin corridor keeps its first round and the pulled repairs (the first
    # round of each problem has OSQP's whole budget: it buys the answer's quality).
    instance = _thin_corridor_instance()
    monkeypatch.setattr(qp.time, 'perf_counter', SlowClock(0.025))
    result = JerkSmoother(time_limit_s=DEFAULT_BUDGET_S).solve_rate_limited(*instance)
    assert result.status == 'solved'
    # One round of the box-only problem first (the budget stops its rounds too), one of this.
    assert result.iterations == 2 * qp.DEFAULT_OSQP_SETTINGS['max_iter']
    assert limit_excess(instance[0] + result.eps, instance[1], *instance[4:]) <= 0.0
    assert_box_and_frozen(result, *instance[1:4])


def test_set_up_matrices_are_kept_for_the_most_recent_shapes():
    smoother = JerkSmoother()
    delays = range(qp.MAX_CACHED_SHAPES + 1)
    for delay in delays:
        smoother.prepare(100, HISTORY_STEPS + 1 + delay, 2)
    first = smoother._matrices(100, HISTORY_STEPS + 1 + delays[-1], 2)
    assert len(smoother._shape_matrices) == qp.MAX_CACHED_SHAPES
    assert (100, HISTORY_STEPS + 1, 2) not in smoother._shape_matrices    # the oldest went
    # A look-up makes a shape the most recent: the next new one evicts another.
    smoother._matrices(100, HISTORY_STEPS + 2, 2)
    smoother.prepare(100, 90, 2)
    assert (100, HISTORY_STEPS + 2, 2) in smoother._shape_matrices
    assert (100, HISTORY_STEPS + 3, 2) not in smoother._shape_matrices
    assert smoother._matrices(100, HISTORY_STEPS + 1 + delays[-1], 2) is first


@pytest.mark.parametrize('family', ['gripper step', 'ACT mix'])
def test_rate_limits_that_do_not_bind_keep_the_gap_target(family):
    # Review Q1 (2026-12-18): limits at 10x the example ones never bind on these transitions,
    # so the rate-limited optimum is the box optimum. solve() reaches it within 0.32 %
    # (certificate); the rate-limited path alone (one 34-iteration round, repaired, no
    # certificate) left up to 2.3 % (gripper step) and 4.7 % (ACT mix). The box-only answer
    # is now taken where it meets the limits.
    rng = np.random.default_rng(3)
    smoother = JerkSmoother(time_limit_s=None)
    gaps = []
    for _ in range(30):
        x_ref, free_from, lower, upper = bench_qp.transition_instance(rng, family)
        joints = x_ref.shape[1]
        exact = bench_qp.ExactSolver(x_ref.shape[0], free_from, joints)
        best = jerk_objective(x_ref + exact.solve(x_ref, free_from, lower, upper))
        step = np.full(joints, 10 * 2.0 / 30.0)
        second = np.full(joints, 10 * 20.0 / 30.0 ** 2)
        result = smoother.solve_rate_limited(x_ref, free_from, lower, upper, step, second)
        assert result.status == 'solved'
        assert limit_excess(x_ref + result.eps, free_from, step, second) <= 0.0
        assert_box_and_frozen(result, free_from, lower, upper)
        gaps.append((result.objective - best) / best)
    assert max(gaps) <= qp.GAP_TARGET, f'worst gap {max(gaps):.4f}'


def test_a_box_answer_that_meets_the_limits_is_returned_with_its_certificate():
    rng = np.random.default_rng(4)
    x_ref, free_from, lower, upper = bench_qp.transition_instance(rng, 'ACT mix')
    joints = x_ref.shape[1]
    box = JerkSmoother().solve(x_ref, free_from, lower, upper)
    loose = JerkSmoother().solve_rate_limited(x_ref, free_from, lower, upper,
                                              np.full(joints, 10.0), np.full(joints, 10.0))
    np.testing.assert_array_equal(loose.eps, box.eps)
    assert (loose.status, loose.iterations, loose.gap_bound) == ('solved', box.iterations,
                                                                 box.gap_bound)
    # Limits the box answer breaks: the rate-limited path after it, the limits hold.
    broken = solved = 0
    for x_ref, free_from, lower, upper, step, second in bench_qp.rate_limited_instances(
            rng, 40):
        box = JerkSmoother().solve(x_ref, free_from, lower, upper)
        if limit_excess(x_ref + box.eps, free_from, step, second) <= 0.0:
            continue
        broken += 1
        result = JerkSmoother().solve_rate_limited(x_ref, free_from, lower, upper, step,
                                                   second)
        if result.status == 'solved':
            solved += 1
            assert result.iterations > box.iterations
            assert limit_excess(x_ref + result.eps, free_from, step, second) <= 0.0
        else:       # limits infeasible on some joints: about the box-only answer there
            assert result.status == 'solved_without_rate_limits'
            dropped = result.rate_limits_dropped
            # The best box point at hand for those joints (the box answer or a projected
            # rate-limited iterate): measured 0.9991-1.00025x the box answer's jerk there.
            assert (qp._joint_jerk(x_ref + result.eps)[dropped].sum()
                    <= 1.001 * qp._joint_jerk(x_ref + box.eps)[dropped].sum())
            assert limit_excess((x_ref + result.eps)[:, ~dropped], free_from, step[~dropped],
                                second[~dropped]) <= 0.0
    assert broken >= 10 and solved >= 3, (broken, solved)


def _count_setups(monkeypatch):
    setups = []
    original = qp._ShapeProblem.__init__

    def counting(self, *args, **kwargs):
        setups.append(1)
        original(self, *args, **kwargs)

    monkeypatch.setattr(qp._ShapeProblem, '__init__', counting)
    return setups


def test_a_tick_preparing_more_shapes_than_the_cache_holds_does_not_set_them_up_again(
        monkeypatch):
    # Review Q3 (2026-12-18): a Timeline tick prepares 4 problems per delay window (two chunk
    # lengths, box and rate-limited); from 9 delays on (36 > the old bound of 32) the LRU
    # missed on every access of that cycle and every tick set all 36-44 problems up again
    # (33-42 ms of CPU per tick on the smoother's executor thread).
    smoother = JerkSmoother(time_limit_s=0.02)
    setups = _count_setups(monkeypatch)

    def tick(delays):
        for delay in delays:
            for steps in (50, 49):
                smoother.prepare(HISTORY_STEPS + steps, HISTORY_STEPS + delay + 1, 7, (1, 2))

    tick(range(5, 14))
    first = len(setups)
    tick(range(5, 14))
    assert first == 36
    assert len(setups) == first, f'{len(setups) - first} set-ups in the second tick'
    # A caller that prepares more reserves room for them: 25 delays, 100 problems.
    smoother.reserve_shapes(100 + qp.MAX_CACHED_SHAPES)
    tick(range(5, 30))
    first = len(setups)
    tick(range(5, 30))
    assert len(setups) == first
    smoother.reserve_shapes(1)      # the bound only grows
    tick(range(5, 30))
    assert len(setups) == first


def test_a_steady_timeline_tick_sets_up_nothing_after_the_first(monkeypatch):
    # End to end (review/timeline_thrash.py): a policy slowing from 0.1 to 0.45 s latency
    # widens the delay windows a tick prepares to 19 set-ups; before, 10 Timeline ticks then
    # set up 34-46 problems each (up to 42 ms of CPU per tick). Now only the first of them.
    from lipo_ros.core import timeline
    from lipo_ros.core.config import LipoConfig
    from lipo_ros.offline import OfflineRunner, RecordedChunk

    dt = 1.0 / 30.0
    rng = np.random.default_rng(0)
    phase = np.arange(7) * 0.7
    chunks = []
    for k in range(24):
        obs = 0.5 + k * 10 * dt
        t = (obs + dt * np.arange(50))[:, None]
        actions = 0.3 * np.sin(1.3 * t + phase) + rng.uniform(-0.02, 0.02, 7)
        chunks.append(RecordedChunk(arrival_s=obs + (0.45 if k >= 8 else 0.1), obs_s=obs,
                                    positions=actions))
    setups = _count_setups(monkeypatch)
    per_tick = []
    original_tick = timeline.Timeline.tick

    def counted_tick(self, t):
        before = len(setups)
        result = original_tick(self, t)
        per_tick.append(len(setups) - before)
        return result

    monkeypatch.setattr(timeline.Timeline, 'tick', counted_tick)
    config = LipoConfig(joint_names=tuple(f'j{i}' for i in range(1, 8)),
                        solver_time_limit_s=0.02, velocity_limit_rad_s=(2.0,) * 7,
                        acceleration_limit_rad_s2=(20.0,) * 7)
    result = OfflineRunner(config).run_recorded(chunks)
    assert len(result.accepted) == 24
    busy = [count for count in per_tick if count]
    assert len(per_tick) > 200
    assert len(busy) == 1, busy


def test_one_joint_that_cannot_meet_its_limits_keeps_the_others_limits():
    # Review Q4 (2026-12-18): a gripper step that no point of its box can take within the
    # limits made solve_rate_limited drop the limits of all seven joints (the plan then
    # tracked every joint at 0.8 v / 0.4 a); the arm joints alone were solvable within theirs
    # (review/qp_one_joint_drops_all.py: 46 of 104 such QPs). The joints are independent: only
    # the gripper loses its limits, the arm keeps them and about its own optimum.
    rng = np.random.default_rng(11)
    smoother = JerkSmoother(time_limit_s=None)
    dt = bench_qp.DT_S
    step, second = np.full(7, 2.0 * dt), np.full(7, 20.0 * dt * dt)
    checked = 0
    for _ in range(60):
        x_ref, free_from, lower, upper = bench_qp.transition_instance(
            rng, 'gripper step', peak_velocity_rad_s=rng.uniform(0.9, 1.05) * 2.0)
        result = smoother.solve_rate_limited(x_ref, free_from, lower, upper, step, second)
        assert_box_and_frozen(result, free_from, lower, upper)
        if result.status != 'solved_without_rate_limits':
            assert result.status == 'solved' and result.rate_limits_dropped is None
            continue
        dropped = result.rate_limits_dropped
        assert dropped.shape == (7,) and dropped.any()
        kept = ~dropped
        assert limit_excess((x_ref + result.eps)[:, kept], free_from, step[kept],
                            second[kept]) <= 0.0
        arm = smoother.solve_rate_limited(x_ref[:, :6], free_from, lower[:, :6],
                                          upper[:, :6], step[:6], second[:6])
        if arm.status != 'solved':
            continue
        checked += 1
        assert dropped.tolist() == [False] * 6 + [True]
        # About the arm-only answer (both are OSQP rounds repaired; measured 0.9998-1.021).
        arm_jerk = jerk_objective((x_ref + result.eps)[:, :6])
        assert arm_jerk <= 1.05 * jerk_objective(x_ref[:, :6] + arm.eps)
    assert checked >= 10, checked


def _saved_instance(index):
    """Return a review's saved limits-on instance (review/qp_big_gaps.py, qp_stress.py)."""
    data = np.load(f'{__file__.rsplit("/", 1)[0]}/data/qp_instance_{index}.npz')
    return (data['x_ref'], int(data['free_from']), data['lower'], data['upper'], data['step'],
            data['second'])


@pytest.mark.parametrize('index, rescue_rounds, worst_gap', [
    (1797, 0, 0.06),    # one rate-limited round (a short budget): 212 % before, 5.4 % now
    (1797, qp.RATE_RESCUE_ROUNDS, 0.005),   # 3.05 % before, 0.12 % now
    (673, 0, 0.40),     # one joint, a thin corridor: 39 % either way, and now bounded
    (673, qp.RATE_RESCUE_ROUNDS, 0.03),     # 2.79 % either way
])
def test_saved_large_gap_instances_end_no_worse_than_any_known_answer_and_are_bounded(
        monkeypatch, index, rescue_rounds, worst_gap):
    # Review Q2 (2026-12-18): two saved instances kept 2.8-3.05 % gaps, and with the rescue
    # rounds cut by a loaded 20 ms budget 1797 came back at 212 % (the repaired reference,
    # for all six joints, where the iterate's repair failed on some). The budget here is in
    # rounds, not wall time. Each joint now takes the best of its candidates; the answer's
    # gap_bound (against the box-only problem's lower bound, a relaxation) bounds its gap.
    x_ref, free_from, lower, upper, step, second = instance = _saved_instance(index)
    shape = (x_ref.shape[0], free_from, x_ref.shape[1])
    optimum = jerk_objective(x_ref + bench_qp.ExactRateSolver(*shape).solve(*instance))
    monkeypatch.setattr(qp, 'RATE_RESCUE_ROUNDS', rescue_rounds)
    result = JerkSmoother(time_limit_s=None).solve_rate_limited(*instance)
    assert result.status == 'solved'
    assert_box_and_frozen(result, free_from, lower, upper)
    assert limit_excess(x_ref + result.eps, free_from, step, second) <= 0.0
    gap = (result.objective - optimum) / optimum
    assert gap <= worst_gap, f'gap {gap:.4f}'
    assert gap <= result.gap_bound < math.inf
    # Never jerkier, joint by joint, than the repaired reference (the answer of before).
    limits = {1: step, 2: second}
    eps, ok = qp._repair_joints(x_ref, free_from, np.zeros_like(x_ref[free_from:]),
                                lower[free_from:], upper[free_from:], limits)
    answer_jerk = qp._joint_jerk(x_ref + result.eps)
    reference_jerk = qp._joint_jerk(x_ref + eps)
    assert np.all(answer_jerk[ok] <= reference_jerk[ok])
