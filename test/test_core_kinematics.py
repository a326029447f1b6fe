"""URDF chain, forward kinematics, Jacobian and the task-space deviation bound (core only)."""

import itertools
import math
import os

from lipo_ros.core.kinematics import KinematicsError, rpy_matrix, SerialChain
from lipo_ros.core.task_space import (bound_objective, chord_lengths, largest_scale,
                                      saturation_scale, spectral_objective, TaskSpaceBound,
                                      worst_configuration)
import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy.optimize import minimize
from urdf_fixtures import (planar_arm_urdf, planar_forward, planar_jacobian, PLANAR_LENGTHS_M,
                           random_chain_urdf)

ARM6_URDF = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'config',
                         'arm6_gripper.urdf')
ARM6_JOINTS = ['shoulder_pan', 'shoulder_lift', 'elbow', 'wrist_1', 'wrist_2', 'wrist_3',
               'gripper']


def planar_chain():
    return SerialChain(planar_arm_urdf(), 'world', 'tool')


def test_planar_chain_has_the_movable_joints_base_first():
    chain = planar_chain()
    assert chain.joint_names == ('j1', 'j2', 'j3')
    lower, upper = chain.urdf_limits()
    assert_allclose(lower, [-2.5, -2.5, -math.pi])
    assert_allclose(upper, [2.5, 2.5, math.pi])


def test_planar_forward_kinematics_and_jacobian_match_the_closed_form():
    chain = planar_chain()
    rng = np.random.default_rng(1)
    q = rng.uniform(-2.5, 2.5, size=(200, 3))
    # Tolerance: a few ulp of metre-scale sums of products.
    assert_allclose(chain.forward(q), planar_forward(q), atol=1e-12)
    jacobians = chain.jacobian(q)
    for k in range(q.shape[0]):
        assert_allclose(jacobians[k], planar_jacobian(q[k]), atol=1e-12)
    assert_allclose(chain.forward([0.0, 0.0, 0.0]), [sum(PLANAR_LENGTHS_M), 0.0, 0.0],
                    atol=1e-15)


def test_jacobian_of_a_random_3d_chain_matches_finite_differences():
    rng = np.random.default_rng(2)
    for _ in range(5):
        urdf, names = random_chain_urdf(rng)
        chain = SerialChain(urdf, 'root', 'tip')
        assert chain.joint_names == tuple(names)
        q = rng.uniform(-2.0, 2.0, size=chain.num_joints)
        jacobian = chain.jacobian(q)
        step = 1e-6
        numeric = np.stack([
            (chain.forward(q + step * e) - chain.forward(q - step * e)) / (2 * step)
            for e in np.eye(chain.num_joints)], axis=1)
        # Central differences: error ~ step^2 * third derivative (< 1e-9 for these sizes).
        assert_allclose(jacobian, numeric, atol=1e-8)


def test_rpy_follows_the_urdf_convention():
    # URDF: fixed axes x (roll), then y (pitch), then z (yaw), i.e. R = Rz Ry Rx.
    roll, pitch, yaw = 0.3, -0.7, 1.1
    rx = np.array([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)],
                   [0, math.sin(roll), math.cos(roll)]])
    ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0],
                   [-math.sin(pitch), 0, math.cos(pitch)]])
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0],
                   [0, 0, 1]])
    assert_allclose(rpy_matrix(roll, pitch, yaw), rz @ ry @ rx, atol=1e-15)


def test_prismatic_joint_moves_the_tip_along_its_axis():
    chain = SerialChain(planar_arm_urdf(), 'link3', 'finger')
    assert chain.joint_names == ('finger_joint',)
    assert_allclose(chain.forward([0.03]), [0.0, 0.03, 0.0], atol=1e-15)
    assert_allclose(chain.jacobian([0.01]), [[0.0], [1.0], [0.0]], atol=1e-15)


@pytest.mark.parametrize('base, tip, message', [
    ('world', 'hand', "tip link 'hand' is not a link"),
    ('nowhere', 'tool', "base link 'nowhere' is not a link"),
    ('tool', 'finger', "'tool' is not an ancestor"),
    ('link1', 'base', "'link1' is not an ancestor"),
])
def test_missing_or_wrong_chain_is_a_clear_error(base, tip, message):
    with pytest.raises(KinematicsError, match=message):
        SerialChain(planar_arm_urdf(), base, tip)


def test_bad_documents_are_clear_errors():
    with pytest.raises(KinematicsError, match='not valid XML'):
        SerialChain('<robot><link name="a"', 'a', 'b')
    with pytest.raises(KinematicsError, match='not <robot>'):
        SerialChain('<sdf/>', 'a', 'b')
    floating = ('<robot name="r"><link name="a"/><link name="b"/><joint name="free" '
                'type="floating"><parent link="a"/><child link="b"/></joint></robot>')
    with pytest.raises(KinematicsError, match="type 'floating'"):
        SerialChain(floating, 'a', 'b')
    only_fixed = ('<robot name="r"><link name="a"/><link name="b"/><joint name="f" '
                  'type="fixed"><parent link="a"/><child link="b"/></joint></robot>')
    with pytest.raises(KinematicsError, match='no movable joint'):
        SerialChain(only_fixed, 'a', 'b')
    bad_origin = planar_arm_urdf().replace('<origin xyz="0.4', '<origin xyz="0.4 x')
    with pytest.raises(KinematicsError, match="joint 'j2' origin xyz"):
        SerialChain(bad_origin, 'world', 'tool')


def test_chain_joints_missing_from_the_configured_joints_are_an_error():
    with pytest.raises(KinematicsError, match=r"\['j2'\] of the kinematic chain"):
        TaskSpaceBound(planar_chain(), ['j1', 'j3', 'gripper'])


def planar_bound_closed_form(q_chain, chain_eps):
    """Both bounds of lipo_ros.core.task_space written out for the planar arm, by hand."""
    jacobian = planar_jacobian(q_chain)
    arms = np.linalg.norm(jacobian, axis=0)
    chord = arms @ (2 * np.sin(chain_eps / 2))
    corners = max(np.linalg.norm(jacobian @ (np.array(signs) * chain_eps))
                  for signs in itertools.product((-1, 1), repeat=3))
    tangent_gap = np.sqrt((chain_eps - np.sin(chain_eps)) ** 2
                          + (1 - np.cos(chain_eps)) ** 2)
    turned_before = np.array([0.0, chain_eps[0], chain_eps[0] + chain_eps[1]])
    remainder = arms @ (tangent_gap + chain_eps * 2 * np.sin(turned_before / 2))
    return chord, corners + remainder


def test_bound_matches_the_closed_form_of_the_planar_arm():
    # Configured order differs from the chain's and has an extra joint: mapped by name.
    bound = TaskSpaceBound(planar_chain(), ['gripper', 'j3', 'j1', 'j2'])
    eps_bar = np.array([0.5, 0.003, 0.02, 0.01])     # per configured joint
    chain_eps = np.array([0.02, 0.01, 0.003])
    winners = set()
    for q_chain in ([0.3, -0.8, 1.2], [0.0, 0.0, 0.0], [0.2, 2.0, 1.0]):
        q_chain = np.array(q_chain)
        q = np.array([0.01, q_chain[2], q_chain[0], q_chain[1]])
        chord, corner = planar_bound_closed_form(q_chain, chain_eps)
        assert_allclose(bound.lever_arms(q), np.linalg.norm(planar_jacobian(q_chain), axis=0),
                        atol=1e-12)
        assert_allclose(bound.bound_m(q, eps_bar), min(chord, corner), rtol=1e-12)
        winners.add('chord' if chord < corner else 'corner')
    assert winners == {'chord', 'corner'}   # both halves of the bound were checked
    # The lever arm of joint i is the distance from its axis to the tip.
    q_chain = np.array([0.3, -0.8, 1.2])
    tip = planar_forward(q_chain)
    elbow = np.array([PLANAR_LENGTHS_M[0] * math.cos(q_chain[0]),
                      PLANAR_LENGTHS_M[0] * math.sin(q_chain[0]), 0.0])
    assert_allclose(bound.lever_arms([0.0, q_chain[2], q_chain[0], q_chain[1]])[1],
                    np.linalg.norm(tip - elbow), rtol=1e-12)


def test_exact_deviation_never_exceeds_the_bound_on_random_plans():
    rng = np.random.default_rng(3)
    tighter_rows = 0
    for trial in range(20):
        urdf, names = random_chain_urdf(rng, with_prismatic=trial % 2 == 0)
        order = list(rng.permutation(names)) + ['gripper']
        bound = TaskSpaceBound(SerialChain(urdf, 'root', 'tip'), order)
        steps = 50
        q_ref = np.cumsum(rng.normal(0.0, 0.05, size=(steps, len(order))), axis=0)
        eps_bound = np.zeros((steps, len(order)))
        eps_bound[5:10] = rng.uniform(0.0, 0.3, len(order))   # blend zone, big on purpose
        eps_bound[10:] = rng.uniform(0.0, 0.05, len(order))
        # Corners of the box are where the deviation is largest; mix corners and interiors.
        signs = rng.choice([-1.0, 1.0], size=eps_bound.shape)
        eps = signs * eps_bound * np.where(rng.random(eps_bound.shape) < 0.7, 1.0,
                                           rng.random(eps_bound.shape))
        limit = bound.bound_m(q_ref, eps_bound)
        actual = bound.deviation_m(q_ref, eps)
        assert np.all(actual <= limit * (1 + 1e-12) + 1e-15), np.max(actual - limit)
        chain_eps = eps_bound[:, bound.columns]
        chord = np.sum(bound.lever_arms(q_ref) * chord_lengths(chain_eps, bound.chain.prismatic),
                       axis=1)
        tighter_rows += int(np.sum(limit < 0.99 * chord))
        report = bound.report(q_ref, eps_bound, eps)
        assert report.deviation_mm <= report.bound_mm
        assert_allclose(report.bound_mm, 1000 * np.max(limit), rtol=1e-12)
        assert np.all(limit[:5] == 0.0)
    # The corner-plus-remainder bound (not only the chord sum) was what these rows checked.
    assert tighter_rows > 100


def test_bound_is_tight_for_a_stretched_out_arm():
    # All columns parallel: every joint turning the same way adds its whole chord.
    bound = TaskSpaceBound(planar_chain(), ['j1', 'j2', 'j3'])
    eps_bar = np.full(3, 0.02)
    q = np.zeros(3)
    limit = bound.bound_m(q, eps_bar)
    actual = bound.deviation_m(q, eps_bar)
    assert actual <= limit
    assert actual / limit > 0.999
    # Folded back the lever arms shrink, and so does the bound.
    assert bound.bound_m([0.0, 2.5, 0.0], eps_bar) < 0.7 * limit


def test_paper_first_order_bound_compared():
    # The paper's ||J||_2 * ||eps||_2 with ||eps||_2 <= sqrt(n) eps_bar is first order only;
    # the chord bound holds exactly and is within it for the stretched-out planar arm.
    bound = TaskSpaceBound(planar_chain(), ['j1', 'j2', 'j3'])
    q = np.zeros(3)
    eps_bar = 0.02
    paper = np.linalg.norm(planar_jacobian(q), 2) * math.sqrt(3) * eps_bar
    assert bound.bound_m(q, np.full(3, eps_bar)) <= paper


def test_limit_eps_bound_keeps_the_tip_within_the_tolerance():
    rng = np.random.default_rng(4)
    bound = TaskSpaceBound(planar_chain(), ['j1', 'j2', 'j3', 'gripper'])
    q_ref = rng.uniform(-1.0, 1.0, size=(40, 4))
    eps_bound = np.zeros((40, 4))
    eps_bound[5:10, :3], eps_bound[10:, :3] = 0.02, 0.003
    eps_bound[:, 3] = 0.01
    tolerance = 0.005
    limited = bound.limit_eps_bound(q_ref, eps_bound, tolerance)
    assert np.all(bound.bound_m(q_ref, limited) <= tolerance)
    assert np.all(limited <= eps_bound)
    assert_allclose(limited[:, 3], 0.01)                  # not on the chain: untouched
    loose = bound.bound_m(q_ref, eps_bound) <= tolerance
    assert_allclose(limited[loose], eps_bound[loose])     # already within: untouched
    assert np.any(~loose[5:10])                           # the test does shrink something


def test_chord_lengths_for_revolute_and_prismatic():
    assert_allclose(chord_lengths(np.array([0.1, 0.1, -0.2, 7.0]),
                                  np.array([False, True, False, False])),
                    [2 * math.sin(0.05), 0.1, 2 * math.sin(0.1), 2.0], rtol=1e-15)


def test_worst_configuration_of_the_planar_arm_is_stretched_out():
    chain = planar_chain()
    box = np.full(3, -2.5), np.full(3, 2.5)
    eps_bar = np.full(3, 0.01)
    worst = worst_configuration(chain, bound_objective(chain, eps_bar), *box,
                                np.random.default_rng(5), samples=2000)
    l1, l2, l3 = PLANAR_LENGTHS_M
    # Stretched out: r = (l1+l2+l3, l2+l3, l3), the largest lever arms, all chords aligned.
    chord = 2 * math.sin(0.005)
    assert_allclose(worst.value, ((l1 + l2 + l3) + (l2 + l3) + l3) * chord, rtol=1e-9)
    assert_allclose(np.abs(worst.configuration[1:]), 0.0, atol=1e-4)
    # ||J||_2 is largest stretched out too: the columns (l1+l2+l3, l2+l3, l3) are parallel.
    spectral = worst_configuration(chain, spectral_objective(chain), *box,
                                   np.random.default_rng(6), samples=2000)
    expected = math.sqrt((l1 + l2 + l3) ** 2 + (l2 + l3) ** 2 + l3 ** 2)
    assert_allclose(spectral.value, expected, rtol=1e-6)


def test_largest_scale_meets_the_tolerance_exactly():
    bound = TaskSpaceBound(planar_chain(), ['j1', 'j2', 'j3'])
    shape = np.array([0.02, 0.02, 0.03])
    scale = largest_scale(bound.chain, np.zeros(3), shape, 0.002)
    assert_allclose(bound.bound_m(np.zeros(3), scale * shape), 0.002, rtol=1e-9)


def arm6_bound():
    with open(ARM6_URDF, encoding='utf-8') as stream:
        chain = SerialChain(stream.read(), 'base_link', 'tool0')
    return TaskSpaceBound(chain, ARM6_JOINTS)


def test_bound_of_a_6dof_arm_is_nearly_attained_by_the_worst_corner():
    # Small eps: the worst corner's exact deviation must come close to the bound (it is not
    # a loose number), and the corner bound must beat the chord sum (columns not parallel).
    bound = arm6_bound()
    rng = np.random.default_rng(7)
    q = rng.uniform(-3.0, 3.0, size=(30, 7))
    eps_bar = np.array([0.003, 0.003, 0.003, 0.005, 0.005, 0.005, 0.0])
    limit = bound.bound_m(q, np.broadcast_to(eps_bar, q.shape))
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=6)))
    for k in range(q.shape[0]):
        eps = np.zeros((corners.shape[0], 7))
        eps[:, :6] = corners * eps_bar[:6]
        worst = np.max(bound.deviation_m(np.broadcast_to(q[k], eps.shape), eps))
        assert worst <= limit[k]
        assert worst >= 0.97 * limit[k], (k, worst, limit[k])
    arms = bound.lever_arms(q)
    chord = arms[:, :6] @ (2 * np.sin(eps_bar[:6] / 2))
    assert np.median(limit / chord) < 0.9


def test_limit_eps_bound_is_not_overly_conservative_on_a_6dof_arm():
    bound = arm6_bound()
    rng = np.random.default_rng(8)
    q_ref = rng.uniform(-3.0, 3.0, size=(50, 7))
    eps_bound = np.tile([0.02, 0.02, 0.02, 0.03, 0.03, 0.03, 0.0], (50, 1))
    tolerance = 0.01
    limited = bound.limit_eps_bound(q_ref, eps_bound, tolerance)
    after = bound.bound_m(q_ref, limited)
    assert np.all(after <= tolerance)
    shrunk = np.any(limited < eps_bound, axis=1)
    assert shrunk.sum() > 25
    # The closed-form scale lands within a few per cent of the tolerance.
    assert np.all(after[shrunk] >= 0.95 * tolerance), np.min(after[shrunk])


def test_an_optimiser_cannot_push_the_deviation_past_the_bound():
    # Adversarial: maximise exact / bound over eps in the box, from the worst corner, on
    # chains with slides, big bounds (revolute beyond pi, prismatic beyond pi metres) and
    # joints that may not move at all.
    rng = np.random.default_rng(9)
    worst_ratio = 0.0
    for trial in range(6):
        urdf, names = random_chain_urdf(rng, num_joints=5, with_prismatic=trial % 3 != 2)
        bound = TaskSpaceBound(SerialChain(urdf, 'root', 'tip'), names)
        for _ in range(3):
            q = rng.uniform(-2.0, 2.0, 5)
            eps_bar = rng.choice([0.0, 0.05, 0.8, 4.5], size=5)
            limit = float(bound.bound_m(q, eps_bar))
            if limit == 0.0:
                continue
            corners = np.array(list(itertools.product((-1.0, 1.0), repeat=5))) * eps_bar
            moved = bound.deviation_m(np.broadcast_to(q, corners.shape), corners)
            start = corners[int(np.argmax(moved))]
            result = minimize(lambda e: -float(bound.deviation_m(q, e)) / limit, start,
                              method='L-BFGS-B', bounds=[(-b, b) for b in eps_bar])
            worst_ratio = max(worst_ratio, -result.fun, float(np.max(moved)) / limit)
    assert worst_ratio <= 1.0 + 1e-12
    assert worst_ratio > 0.8   # the attack got close: the bound is not loose by design


def test_tree_errors_and_lenient_parts_off_the_chain():
    urdf = planar_arm_urdf()
    twice = urdf.replace('name="j3"', 'name="j2"')
    with pytest.raises(KinematicsError, match="joint name 'j2' is used twice"):
        SerialChain(twice, 'world', 'tool')
    two_parents = urdf.replace('<child link="finger"/>', '<child link="tool"/>')
    with pytest.raises(KinematicsError, match="link 'tool' has two parent joints"):
        SerialChain(two_parents, 'world', 'tool')
    # A flaw in a joint that is not on the chain does not matter for this chain.
    broken_finger = urdf.replace('axis xyz="0.0 1.0 0.0"', 'axis xyz="0.0 0.0 0.0"')
    assert broken_finger != urdf
    assert SerialChain(broken_finger, 'world', 'tool').joint_names == ('j1', 'j2', 'j3')
    with pytest.raises(KinematicsError, match="joint 'finger_joint': axis is zero"):
        SerialChain(broken_finger, 'link3', 'finger')


def test_urdf_limits_refuse_what_cannot_be_searched():
    no_limit = planar_arm_urdf().replace(
        '<limit lower="0.0" upper="0.04" effort="1" velocity="1"/>', '')
    with pytest.raises(KinematicsError, match="prismatic joint 'finger_joint' has no <limit>"):
        SerialChain(no_limit, 'link3', 'finger').urdf_limits()
    inverted = planar_arm_urdf().replace('lower="-2.5" upper="2.5"', 'lower="1.0" upper="0.5"')
    with pytest.raises(KinematicsError, match="joint 'j1': limit lower 1.0 > upper 0.5"):
        SerialChain(inverted, 'world', 'tool').urdf_limits()


def test_largest_scale_stops_where_more_eps_reaches_no_new_posture():
    chain = planar_chain()
    shape = np.array([0.02, 0.02, 0.01])
    cap = saturation_scale(chain, shape)
    assert_allclose(cap * 0.02, math.pi)
    assert largest_scale(chain, np.zeros(3), shape, 100.0) == cap   # 100 m: beyond the reach
    slide = SerialChain(planar_arm_urdf(), 'link3', 'finger')
    assert saturation_scale(slide, np.array([0.01])) == math.inf
    assert_allclose(largest_scale(slide, np.zeros(1), np.array([0.01]), 5.0) * 0.01, 5.0)
