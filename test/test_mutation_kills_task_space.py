"""
Tests written against the surviving mutants of core/task_space.py (issue 16).

Each asserts what a user of the task-space bound relies on: the eps bounds it hands back keep
the tip within the tolerance and are not needlessly small (within 1 % of the largest that
the bound allows, found by bisection), on batches and on one posture, on chains shorter than,
equal to and longer than MAX_VERTEX_JOINTS, with slides; and the plan report measures the tip
with the exact forward kinematics, in millimetres, at the step where it happens.
"""

import math

from lipo_ros.core.kinematics import SerialChain
from lipo_ros.core.task_space import (largest_scale, MAX_VERTEX_JOINTS, MM_PER_M,
                                      TaskSpaceBound)
import numpy as np
from numpy.testing import assert_allclose
import pytest
from urdf_fixtures import planar_arm_urdf, random_chain_urdf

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
