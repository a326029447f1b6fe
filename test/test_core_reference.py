"""The blended reference exactly as the paper defines it (with its t_d / t_b swap corrected)."""

from lipo_ros.core.reference import blend_weights, build_reference
import numpy as np
import pytest


def test_blend_weights_paper_defaults():
    alpha = blend_weights(50, 5, 10)
    np.testing.assert_array_equal(alpha[:6], 0.0)
    np.testing.assert_allclose(alpha[6:11], [0.2, 0.4, 0.6, 0.8, 1.0], atol=1e-15)
    np.testing.assert_array_equal(alpha[11:], 1.0)


def test_reference_freezes_blends_and_follows():
    rng = np.random.default_rng(0)
    q_past = rng.normal(size=(11, 3))
    q_new = rng.normal(size=(50, 3))
    q_ref = build_reference(q_past, q_new, 5, 10)
    np.testing.assert_array_equal(q_ref[:6], q_past[:6])
    for i in range(6, 10):
        a = (i - 5) / 5
        np.testing.assert_allclose(q_ref[i], (1 - a) * q_past[i] + a * q_new[i], atol=1e-15)
    np.testing.assert_array_equal(q_ref[10:], q_new[10:])


def test_reference_rejects_short_past_and_bad_windows():
    with pytest.raises(ValueError, match='does not cover'):
        build_reference(np.zeros((10, 2)), np.zeros((50, 2)), 5, 10)
    with pytest.raises(ValueError, match='delay_steps < blend_end_steps'):
        build_reference(np.zeros((11, 2)), np.zeros((50, 2)), 10, 10)


def test_reference_is_the_paper_blend_bit_for_bit():
    # build_reference computes the weights on the blend zone only; they must be the same.
    rng = np.random.default_rng(1)
    for _ in range(50):
        delay = int(rng.integers(0, 20))
        blend_end = delay + int(rng.integers(1, 12))
        q_new = rng.normal(size=(blend_end + int(rng.integers(1, 30)), 4))
        q_past = rng.normal(size=(blend_end + 1, 4))
        # The paper's weights, written out (not through blend_weights, which the code uses).
        steps = np.arange(q_new.shape[0], dtype=float)[:, None]
        alpha = np.clip((steps - delay) / float(blend_end - delay), 0.0, 1.0)
        expected = (1.0 - alpha) * q_past[:1].repeat(q_new.shape[0], 0) + alpha * q_new
        expected[:blend_end + 1] = ((1.0 - alpha[:blend_end + 1]) * q_past
                                    + alpha[:blend_end + 1] * q_new[:blend_end + 1])
        assert np.array_equal(build_reference(q_past, q_new, delay, blend_end), expected)


def test_reference_rejects_a_blend_that_ends_on_the_chunk_end():
    # The blend must end inside the chunk; the boundary case is the one a >= vs > mix-up hits.
    with pytest.raises(ValueError, match='blend_end_steps 10 must be < chunk steps 10'):
        build_reference(np.zeros((11, 2)), np.zeros((10, 2)), 5, 10)


def test_reference_of_an_integer_chunk_blends_in_floats():
    # A gripper command given as integers (closed 0 -> open 1): the blend passes through
    # fractions rather than truncating them to the integer grid.
    q_past = np.zeros((11, 1))
    q_new = [[1]] * 20
    q_ref = build_reference(q_past, q_new, 5, 10)
    np.testing.assert_allclose(q_ref[6:10, 0], [0.2, 0.4, 0.6, 0.8], atol=1e-15)
    np.testing.assert_array_equal(q_ref[:6], 0.0)
    np.testing.assert_array_equal(q_ref[10:], 1.0)
