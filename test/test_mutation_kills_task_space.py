"""
Tests written against the surviving mutants of core/task_space.py (issue 16).

Each asserts what a user of the task-space bound relies on: the eps bounds it hands back keep
the tip within the tolerance and are not needlessly small (within 1 % of the largest that
the bound allows, found by bisection), on batches and on one posture, on chains shorter than,
equal to and longer than MAX_VERTEX_JOINTS, with slides; and the plan report measures the tip
with the exact forward kinematics, in millimetres, at the step where it happens.

The second part (after the first complete mutation run) covers the offline tool's functions:
the worst-posture search stays within the joint box and reports a posture's own value, the
objectives it maximises are the ones named, saturation at half a turn, the joint box read from
the configuration or the URDF, the chain's description.
"""

import itertools
import math

from lipo_ros.core.kinematics import SerialChain
from lipo_ros.core.task_space import (bound_objective, chain_limits, chord_lengths,
                                      deviation_bound, largest_scale, MAX_VERTEX_JOINTS,
                                      MM_PER_M, saturation_scale, spectral_objective,
                                      TaskSpaceBound, worst_configuration)
import numpy as np
from numpy.testing import assert_allclose
import pytest
from urdf_fixtures import planar_arm_urdf, random_chain_urdf, slide_then_turn_urdf

TOLERANCE_M = 0.05
# The closed-form scale's shortfall from the exact largest one: measured <= 0.2 % on random
# 6-joint chains with eps of 0.2-1 rad (seed 11); 1 % leaves room and still catches every
# coefficient of the estimate made 10 % or more conservative.
TIGHTNESS = 0.99


def random_bound(seed, num_joints, with_prismatic):
    """Return a TaskSpaceBound of a random chain and its joint names (chain order)."""
    urdf, names = random_chain_urdf(np.random.default_rng(seed), num_joints=num_joints,
                                    with_prismatic=with_prismatic)
    return TaskSpaceBound(SerialChain(urdf, 'root', 'tip'), names), names


def exact_scales(bound, q_ref, shape, tolerance_m):
    """Return the largest s per row whose bound for s * shape is <= tolerance_m (bisection)."""
    return np.array([largest_scale(bound.chain, q, s, tolerance_m)
                     for q, s in zip(np.atleast_2d(q_ref), np.atleast_2d(shape))])


def assert_scaled_within_and_tight(bound, q_ref, shape, tolerance_m=TOLERANCE_M):
    limited = bound.limit_eps_bound(q_ref, shape, tolerance_m)
    assert np.shape(limited) == np.shape(shape)
    assert np.all(bound.bound_m(q_ref, limited) <= tolerance_m)
    scale = np.atleast_2d(limited)[:, 0] / np.atleast_2d(shape)[:, 0]
    # One scale per row for every joint of the chain.
    assert_allclose(np.atleast_2d(limited), scale[:, None] * np.atleast_2d(shape), rtol=1e-12)
    exact = exact_scales(bound, q_ref, shape, tolerance_m)
    assert np.all(exact < 1.0)                  # the test does shrink every row
    assert np.all(scale >= TIGHTNESS * exact), np.min(scale / exact)
    return scale


@pytest.mark.parametrize('with_prismatic', [False, True])
def test_large_eps_are_scaled_within_one_percent_of_the_largest_allowed(with_prismatic):
    # Large eps (0.2-1 rad, slides 0.2-1 m) make the second-order terms of the closed form
    # matter: each of its coefficients made more conservative, or a slide counted as a turn,
    # shrinks the eps by more than 1 %.
    rng = np.random.default_rng(21)
    for seed in range(4):
        bound, _ = random_bound(100 + seed, 6, with_prismatic)
        q_ref = rng.uniform(-2.0, 2.0, size=(12, 6))
        shape = rng.uniform(0.2, 1.0, size=(12, 6))
        assert_scaled_within_and_tight(bound, q_ref, shape)


def test_one_posture_is_scaled_like_a_row_of_a_batch():
    # A single posture (1-D arrays, as a tool checking one configuration passes it) gives the
    # scale its row gets in a batch; the batch's rows differ (no scale shared across rows).
    rng = np.random.default_rng(22)
    bound, _ = random_bound(7, 6, True)
    q_ref = rng.uniform(-2.0, 2.0, size=(5, 6))
    shape = rng.uniform(0.2, 1.0, size=(5, 6))
    batch = assert_scaled_within_and_tight(bound, q_ref, shape)
    assert np.ptp(batch) > 0.05 * np.max(batch)
    for k in range(5):
        single = assert_scaled_within_and_tight(bound, q_ref[k], shape[k])
        assert_allclose(single, batch[k], rtol=1e-12)


@pytest.mark.parametrize('num_joints', [MAX_VERTEX_JOINTS, MAX_VERTEX_JOINTS + 1])
def test_chains_at_and_beyond_the_corner_enumeration_are_scaled_within_and_tight(num_joints):
    # At MAX_VERTEX_JOINTS the bound is the corner bound (tighter than the chord sum on a
    # random chain): the scale must use it. Beyond, the bound is the chord sum alone: a scale
    # from the corner bound would put the chord sum over the tolerance.
    rng = np.random.default_rng(23)
    bound, _ = random_bound(31, num_joints, False)
    q_ref = rng.uniform(-2.0, 2.0, size=(6, num_joints))
    shape = rng.uniform(0.01, 0.05, size=(6, num_joints))
    assert_scaled_within_and_tight(bound, q_ref, shape, tolerance_m=0.02)


def test_a_slide_is_scaled_onto_the_tolerance_but_never_past_it():
    # A prismatic joint's bound is linear in its eps: the closed form is exact there, so only
    # the margin below the tolerance keeps it from landing on or past it.
    slide = TaskSpaceBound(SerialChain(planar_arm_urdf(), 'link3', 'finger'), ['finger_joint'])
    shape = np.array([[0.3], [0.07], [1.9]])
    limited = slide.limit_eps_bound(np.zeros((3, 1)), shape, 0.01)
    after = slide.bound_m(np.zeros((3, 1)), limited)
    assert np.all(after <= 0.01)
    assert_allclose(after, 0.01, rtol=1e-8)


def test_integer_eps_bounds_are_scaled_as_floats():
    bound = TaskSpaceBound(SerialChain(planar_arm_urdf(), 'world', 'tool'), ['j1', 'j2', 'j3'])
    q_ref = np.array([[0.1, 0.4, -0.3], [0.0, 0.2, 0.9]])
    as_floats = bound.limit_eps_bound(q_ref, np.ones((2, 3)), 0.01)
    as_ints = bound.limit_eps_bound(q_ref, [[1, 1, 1], [1, 1, 1]], 0.01)
    assert np.all(as_floats < 1.0) and np.all(as_floats > 0.0)
    assert_allclose(as_ints, as_floats, rtol=0.0, atol=0.0)


def test_report_measures_the_tip_with_forward_kinematics_where_it_moves_most():
    # The plan's deviation is ||f(q + eps) - f(q)||: with eps = -x the tip moves differently
    # than with +x (an arm is not symmetric), in millimetres, at the step where it is largest
    # (here not the first); the bound's step likewise.
    rng = np.random.default_rng(24)
    bound, names = random_bound(41, 6, True)
    # Joints in another order than the chain's: the columns follow the names.
    order = names[::-1]
    q_chain = rng.uniform(-1.5, 1.5, size=(30, 6))
    eps_chain = rng.uniform(-0.05, 0.05, size=(30, 6))
    eps_chain[17] *= 6.0
    eps_bound_chain = np.abs(eps_chain) + 0.01
    eps_bound_chain[9] += 0.4
    reordered = TaskSpaceBound(bound.chain, order)
    q_ref, eps, eps_bound = (x[:, ::-1] for x in (q_chain, eps_chain, eps_bound_chain))
    expected = np.linalg.norm(bound.chain.forward(q_chain + eps_chain)
                              - bound.chain.forward(q_chain), axis=-1)
    assert_allclose(reordered.deviation_m(q_ref, eps), expected, rtol=1e-12)
    mirrored = np.linalg.norm(bound.chain.forward(q_chain - eps_chain)
                              - bound.chain.forward(q_chain), axis=-1)
    assert np.max(np.abs(mirrored - expected)) > 1e-4
    report = reordered.report(q_ref, eps_bound, eps)
    assert report.deviation_step == int(np.argmax(expected)) == 17
    assert_allclose(report.deviation_mm, expected[17] * MM_PER_M, rtol=1e-12)
    bounds = reordered.bound_m(q_ref, eps_bound)
    assert report.bound_step == int(np.argmax(bounds)) == 9
    assert_allclose(report.bound_mm, bounds[9] * MM_PER_M, rtol=1e-12)
    assert math.isfinite(report.bound_mm) and report.bound_mm >= report.deviation_mm


def planar_chain():
    return SerialChain(planar_arm_urdf(), 'world', 'tool')


def test_a_slide_does_not_turn_the_joints_after_it():
    # A slide translates what it carries: the turn after it keeps its axis, so the bound of a
    # slide then a turn is the slide's travel plus the turn's arc, to second order. At q = 0,
    # eps = (1 m, 0.1 rad) the exact worst deviation is attained at a corner (slide -1 m, turn
    # +-0.1 rad): 1.001946 m. The bound is 3.0e-6 above it (relative, measured); counting the
    # slide's metres as radians turned before the turn (and as an arc) gives the chord sum,
    # 1.02998 m (2.8 % above).
    chain = SerialChain(slide_then_turn_urdf(), 'world', 'tip')
    bound = TaskSpaceBound(chain, ['slide', 'turn'])
    eps_bar = np.array([1.0, 0.1])
    slide, turn = np.meshgrid(np.linspace(-1.0, 1.0, 41), np.linspace(-0.1, 0.1, 401))
    eps = np.stack([slide.ravel(), turn.ravel()], axis=-1)
    exact = np.max(bound.deviation_m(np.zeros_like(eps), eps))
    assert_allclose(exact, math.hypot(1.0 + 0.3 * (1.0 - math.cos(0.1)), 0.3 * math.sin(0.1)),
                    rtol=1e-12)
    value = float(bound.bound_m(np.zeros(2), eps_bar))
    assert exact <= value <= exact * (1.0 + 1e-5), value / exact


def test_the_search_objectives_are_the_bound_the_first_order_worst_case_and_the_spectral_norm():
    # What the tool maximises over the joint box: the bound itself (as bound_m gives it, a
    # slide's eps in metres), max ||J eps|| over the box corners (its "first order" line), and
    # ||J||_2, the largest singular value (the paper's measure; not the Frobenius norm, which
    # is larger once the columns point different ways).
    rng = np.random.default_rng(31)
    bound, names = random_bound(51, 6, True)
    chain = bound.chain
    assert chain.prismatic[2] and not chain.prismatic[[0, 1, 3, 4, 5]].any()
    eps_bar = np.array([0.3, 0.2, 0.5, 0.3, 0.4, 0.3])     # the slide (joint 2): 0.5 m
    q = rng.uniform(-2.0, 2.0, size=(20, 6))
    exact = bound_objective(chain, eps_bar)(q)
    assert_allclose(exact, bound.bound_m(q, np.broadcast_to(eps_bar, q.shape)), rtol=1e-12)
    jacobian = chain.jacobian(q)
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=6)))
    worst_corner = np.max(np.linalg.norm(jacobian @ (corners * eps_bar).T, axis=-2), axis=-1)
    first_order = bound_objective(chain, eps_bar, first_order=True)(q)
    assert_allclose(first_order, worst_corner, rtol=1e-12)
    assert np.min(np.abs(first_order - exact) / exact) > 1e-3
    spectral = spectral_objective(chain)(q)
    assert_allclose(spectral, np.linalg.svd(jacobian, compute_uv=False)[:, 0], rtol=1e-12)
    assert np.all(spectral < 0.99 * np.linalg.norm(jacobian, axis=(-2, -1)))


def test_a_passthrough_slide_saturates_at_half_a_turn_of_the_revolute_joints():
    # saturation_scale: the s at which s * eps_shape reaches pi on the largest revolute eps;
    # inf once a slide has eps (it moves the tip ever further), but a slide with eps 0 (a
    # passthrough joint) moves nothing. A shape of zeros moves nothing at any s: inf.
    bound, _ = random_bound(52, 6, True)
    chain = bound.chain
    shape = np.array([0.02, 0.05, 0.0, 0.01, 0.03, 0.02])
    assert saturation_scale(chain, shape) == math.pi / 0.05
    assert saturation_scale(chain, -shape) == math.pi / 0.05
    with_slide = shape.copy()
    with_slide[2] = 0.001
    assert saturation_scale(chain, with_slide) == math.inf
    assert saturation_scale(chain, np.zeros(6)) == math.inf
    # And beyond the reach, the scale returned is that one (the tool's "no eps limit follows").
    assert largest_scale(chain, np.zeros(6), shape, 100.0) == math.pi / 0.05


def test_the_joint_box_is_the_configured_limits_on_the_chain_columns_else_the_urdfs():
    # Configured limits are per configured joint (here another order than the chain's, with a
    # joint off the chain); without them the URDF's box, continuous joints at +-pi.
    bound = TaskSpaceBound(planar_chain(), ['j3', 'gripper', 'j1', 'j2'])
    lower = np.array([-3.0, 0.0, -1.0, -2.0])
    upper = np.array([3.0, 0.04, 1.0, 0.5])
    box = chain_limits(bound, lower, upper)
    assert_allclose(box[0], [-1.0, -2.0, -3.0], rtol=0.0, atol=0.0)
    assert_allclose(box[1], [1.0, 0.5, 3.0], rtol=0.0, atol=0.0)
    box = chain_limits(bound, None, None)
    assert_allclose(box[0], [-2.5, -2.5, -math.pi], rtol=0.0, atol=0.0)
    assert_allclose(box[1], [2.5, 2.5, math.pi], rtol=0.0, atol=0.0)


def test_the_description_names_the_chain_and_every_joint():
    bound = TaskSpaceBound(planar_chain(), ['j3', 'gripper', 'j1', 'j2'])
    assert bound.describe() == 'world -> tool (3 joints: j1, j2, j3)'


@pytest.mark.parametrize('elbow', [(2.0, 2.5), (-2.5, -2.0)])
def test_the_worst_case_found_lies_within_the_joint_box_and_is_the_value_there(elbow):
    # A box whose elbow (j2) is bent one way or the other keeps the arm from stretching out:
    # postures outside it (a midpoint or zero computed wrongly, samples past a limit, an
    # unbounded ascent) have larger bounds than any inside. What the search reports is a
    # posture inside the box and the objective's value there, at least what fresh samples of
    # the box find.
    chain = planar_chain()
    lower, upper = np.array([-2.5, elbow[0], -math.pi]), np.array([2.5, elbow[1], math.pi])
    objective = bound_objective(chain, np.full(3, 0.05))
    worst = worst_configuration(chain, objective, lower, upper, np.random.default_rng(41),
                                samples=200)
    assert np.all(lower <= worst.configuration) and np.all(worst.configuration <= upper)
    assert_allclose(worst.value, objective(worst.configuration[None])[0], rtol=1e-12)
    fresh = np.random.default_rng(42).uniform(lower, upper, size=(5000, 3))
    assert worst.value >= np.max(objective(fresh))


def test_a_worst_case_on_a_corner_of_the_box_is_reported_at_that_corner():
    # The objective's maximum is the upper corner, one of the candidates, where no ascent can
    # improve on it: the posture reported must be that corner, not the runner-up.
    chain = planar_chain()
    lower, upper = np.array([-2.5, -1.0, -0.5]), np.array([2.0, 1.5, 0.25])
    worst = worst_configuration(chain, lambda q: np.sum(q, axis=-1), lower, upper,
                                np.random.default_rng(43), samples=50)
    assert_allclose(worst.configuration, upper, rtol=0.0, atol=1e-12)
    assert_allclose(worst.value, np.sum(upper), rtol=1e-12)


class RecordingObjective:
    """A smooth objective with a peak inside the box that records every batch it is given."""

    def __init__(self, peak):
        self.peak = np.asarray(peak, dtype=float)
        self.batches = []

    def value(self, q):
        return -np.sum(np.sin(q - self.peak) ** 2, axis=-1) + 0.01 * np.sum(q, axis=-1)

    def __call__(self, q):
        self.batches.append(np.array(q))
        return self.value(q)


def test_the_search_evaluates_the_samples_the_zero_posture_and_every_proximal_combination():
    # Candidates (docstring): the uniform samples, the zero posture (clipped into the box), and
    # every combination of lower limit, midpoint, upper limit and zero (clipped) of the first
    # five joints, the others at zero: samples + 1 + 4^5 postures for six joints, all inside
    # the box, every one evaluated.
    chain = random_bound(53, 6, False)[0].chain
    lower = np.array([-1.0, 0.5, -2.0, -2.0, -1.5, -2.0])
    upper = np.array([1.0, 1.5, -0.5, 2.0, 1.0, -0.25])
    objective = RecordingObjective(np.zeros(6))
    worst = worst_configuration(chain, objective, lower, upper, np.random.default_rng(44),
                                samples=300)
    assert worst.candidates == 300 + 1 + 4 ** 5
    candidates = objective.batches[0]
    assert candidates.shape == (worst.candidates, 6)
    assert np.all(lower <= candidates) and np.all(candidates <= upper)
    zero = np.clip(np.zeros(6), lower, upper)
    levels = np.stack([lower, 0.5 * (lower + upper), upper, zero], axis=-1)
    expected = {tuple(combination) + tuple(zero[5:])
                for combination in itertools.product(*levels[:5])}
    assert set(map(tuple, candidates[300:])) == expected | {tuple(zero)}
    assert_allclose(candidates[300], zero, rtol=0.0, atol=0.0)
    # The uniform samples fill the box (each joint's range, not some other interval).
    samples = candidates[:300]
    assert np.all(np.min(samples, axis=0) < lower + 0.05 * (upper - lower))
    assert np.all(np.max(samples, axis=0) > upper - 0.05 * (upper - lower))
    # The peak, inside the box near zero, is found by the ascent.
    assert np.all(lower <= worst.configuration) and np.all(worst.configuration <= upper)
    assert_allclose(worst.value, objective(worst.configuration[None])[0], rtol=1e-12)
    # By default 20000 uniform samples.
    default = worst_configuration(chain, RecordingObjective(np.zeros(6)), lower, upper,
                                  np.random.default_rng(45))
    assert default.candidates == 20000 + 1 + 4 ** 5


def test_the_local_ascent_starts_from_each_of_the_best_eight_candidates():
    # "a bounded local ascent from the best few": the default is the best 8 (the tool's report
    # says so), each of them a start (the ascent's first evaluation), and not the ninth.
    chain = planar_chain()
    lower, upper = np.full(3, -2.5), np.full(3, 2.5)
    objective = RecordingObjective([1.5, -1.2, 0.9])
    worst_configuration(chain, objective, lower, upper, np.random.default_rng(46), samples=200)
    candidates = objective.batches[0]
    ranked = candidates[np.argsort(objective.value(candidates))[::-1]]
    assert len(set(map(tuple, ranked[:9]))) == 9
    evaluated = np.concatenate([batch for batch in objective.batches[1:]
                                if batch.shape[0] == 1])
    assert len(evaluated) > 8

    def was_evaluated(q):
        return bool(np.any(np.all(evaluated == q, axis=-1)))

    assert all(was_evaluated(q) for q in ranked[:8])
    assert not was_evaluated(ranked[8])


def test_single_precision_eps_are_bounded_in_double_precision():
    # float32 eps (a caller's arrays) are converted: the bound, the chords and the largest scale
    # are those of the same values as float64, to the last bit.
    rng = np.random.default_rng(47)
    bound, _ = random_bound(54, 6, True)
    chain = bound.chain
    eps32 = rng.uniform(0.01, 0.5, size=6).astype(np.float32)
    eps64 = eps32.astype(float)
    assert_allclose(chord_lengths(eps32, chain.prismatic), chord_lengths(eps64, chain.prismatic),
                    rtol=1e-15, atol=0.0)
    jacobian = chain.jacobian(rng.uniform(-2.0, 2.0, size=(4, 6)))
    assert_allclose(deviation_bound(jacobian, eps32, chain.prismatic),
                    deviation_bound(jacobian, eps64, chain.prismatic), rtol=1e-15, atol=0.0)
    q = rng.uniform(-2.0, 2.0, size=6)
    assert largest_scale(chain, q, eps32, 0.01) == largest_scale(chain, q, eps64, 0.01)
