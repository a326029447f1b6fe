"""
Task-space deviation bound (paper Sec. III-D): how far the tip can move because of eps.

The paper bounds ||f(q + eps) - f(q)|| by ||J(q)|| ||eps|| to first order. Here the bound holds
exactly (not only to first order) for every eps in the box |eps_i| <= eps_bar_i, and uses the
per-joint bounds. It is the smaller of two bounds, each of which holds on its own:

  chord bound     sum_i r_i c_i,  r_i = ||J_i(q)||,  c_i = 2 sin(eps_bar_i / 2) (revolute) or
                  eps_bar_i (prismatic). Move the joints one at a time, base first: joint i
                  swings the tip on a circle about its axis whose radius depends only on the
                  joints after it, which are still at q, so it is r_i(q) (the distance of the
                  tip from axis i); the chord is r_i c_i; the triangle inequality sums them.
  vertex bound    max over the box corners of ||J(q) eps|| (the exact first-order worst case:
                  a convex function peaks at a corner), plus the second-order remainder of the
                  same one-at-a-time sum: joint i's chord differs from eps_i J_i(q) by at most
                  r_i g(eps_bar_i), g(t) = sqrt((t - sin t)^2 + (1 - cos t)^2) (arc vs
                  tangent), plus r_i eps_bar_i 2 sin(min(phi_i, pi) / 2), phi_i = sum of the
                  revolute eps_bar_j before i: the earlier joints turn column i rigidly by
                  their combined rotation, whose angle is at most the sum of theirs (the
                  triangle inequality for rotation angles), and ||R - I|| = 2 sin(angle / 2).

The chord bound is tight for a stretched-out arm (parallel columns); the vertex bound is tight
when the columns point different ways (a real 6-DoF arm: about 25 % lower there). The corners
are enumerated for chains of up to MAX_VERTEX_JOINTS joints; longer chains use the chord bound.
A revolute eps_bar beyond pi is taken as pi (a turn by more reaches no new posture); prismatic
eps_bar (metres) is used as it is.
"""

from dataclasses import dataclass
import functools
import itertools
import math
from typing import Callable, Optional, Sequence, Tuple

import numpy as np

from .kinematics import chain_columns, SerialChain

MM_PER_M = 1000.0
MAX_VERTEX_JOINTS = 10
# limit_eps_bound aims this far below the tolerance, so float rounding never lands above it.
TOLERANCE_MARGIN = 1e-9


@functools.lru_cache(maxsize=None)
def _box_corners(num_joints: int) -> np.ndarray:
    """Return the sign patterns of the box corners, shape (n, 2^(n-1)) (+-eps count once)."""
    corners = np.array([(1.0,) + signs for signs in
                        itertools.product((-1.0, 1.0), repeat=num_joints - 1)]).T
    corners.setflags(write=False)
    return corners


def effective_eps(eps_bar: np.ndarray, prismatic: np.ndarray) -> np.ndarray:
    """Return |eps_bar| with revolute entries capped at pi (no posture beyond half a turn)."""
    eps_bar = np.abs(np.asarray(eps_bar, dtype=float))
    return np.where(prismatic, eps_bar, np.minimum(eps_bar, math.pi))


def chord_lengths(eps_bar: np.ndarray, prismatic: np.ndarray) -> np.ndarray:
    """Return the largest tip displacement per unit lever arm for |eps| <= eps_bar."""
    eps_bar = effective_eps(eps_bar, prismatic)
    return np.where(prismatic, eps_bar, 2.0 * np.sin(eps_bar / 2.0))


def _first_order_worst(jacobian: np.ndarray, eps_bar: np.ndarray) -> np.ndarray:
    """Return max ||J eps|| over the corners of the box |eps_i| <= eps_bar_i, per row."""
    scaled = jacobian * eps_bar[..., None, :]
    return np.max(np.linalg.norm(scaled @ _box_corners(jacobian.shape[-1]), axis=-2), axis=-1)


def _revolute_turn_before(eps_bar: np.ndarray, prismatic: np.ndarray):
    """Return (revolute eps, sum of the revolute eps of the joints before each joint)."""
    revolute = np.where(prismatic, 0.0, eps_bar)
    return revolute, np.cumsum(revolute, axis=-1) - revolute


def deviation_bound(jacobian: np.ndarray, eps_bar: np.ndarray,
                    prismatic: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return (exact bound, first-order worst case) of the tip deviation, metres.

    ``jacobian`` (..., 3, n) and ``eps_bar`` (..., n) in chain order (base first). The first
    value holds for every |eps_i| <= eps_bar_i (module docstring); the second is
    max ||J eps|| over the box, what the worst eps achieves to first order (the chord bound
    stands in for it on chains longer than MAX_VERTEX_JOINTS).
    """
    eps_bar = effective_eps(eps_bar, prismatic)
    arms = np.linalg.norm(jacobian, axis=-2)
    chord = np.sum(arms * chord_lengths(eps_bar, prismatic), axis=-1)
    if jacobian.shape[-1] > MAX_VERTEX_JOINTS:
        return chord, chord
    first_order = _first_order_worst(jacobian, eps_bar)
    revolute, turned_before = _revolute_turn_before(eps_bar, prismatic)
    tangent_gap = np.hypot(revolute - np.sin(revolute), 1.0 - np.cos(revolute))
    column_turn = 2.0 * np.sin(np.minimum(turned_before, math.pi) / 2.0)
    remainder = np.sum(arms * (tangent_gap + eps_bar * column_turn), axis=-1)
    return np.minimum(chord, first_order + remainder), first_order


def _scale_within(jacobian: np.ndarray, eps_bar: np.ndarray, prismatic: np.ndarray,
                  tolerance_m: float) -> np.ndarray:
    """
    Return per row a scale s <= 1 whose bound for s * eps_bar is <= tolerance_m.

    ``eps_bar`` as effective_eps returns it (revolute entries <= pi). A closed-form lower
    estimate of the largest such s (within a few per cent of it), from bound(s) <= min(s L,
    s V + s^2 Q): L the linear chord sum, V the first-order worst case, Q the remainder
    coefficient (t - sin t <= t^3 / 6, 1 - cos t <= t^2 / 2 and sin x <= x make every term at
    most quadratic in s).
    """
    tolerance_m = tolerance_m * (1.0 - TOLERANCE_MARGIN)
    arms = np.linalg.norm(jacobian, axis=-2)
    linear = np.sum(arms * eps_bar, axis=-1)
    scale = np.where(linear > tolerance_m, tolerance_m / np.maximum(linear, 1e-300), 1.0)
    if jacobian.shape[-1] <= MAX_VERTEX_JOINTS:
        first_order = _first_order_worst(jacobian, eps_bar)
        revolute, turned_before = _revolute_turn_before(eps_bar, prismatic)
        quadratic = (0.5 * revolute ** 2 * np.sqrt(1.0 + revolute ** 2 / 9.0)
                     + eps_bar * turned_before)
        q_coefficient = np.sum(arms * quadratic, axis=-1)
        # The positive root of Q s^2 + V s = tolerance, written without cancellation.
        root = 2.0 * tolerance_m / np.maximum(
            first_order + np.sqrt(first_order ** 2 + 4.0 * q_coefficient * tolerance_m),
            1e-300)
        scale = np.maximum(scale, np.minimum(root, 1.0))
    return scale


@dataclass(frozen=True)
class TaskSpaceReport:
    """The task-space view of one plan, in millimetres."""

    bound_mm: float          # worst case the eps bounds allow along the plan
    deviation_mm: float      # what the applied eps actually moved the tip (exact FK)
    bound_step: int          # step of the plan where the bound is largest
    deviation_step: int


class TaskSpaceBound:
    """A serial chain mapped onto the configured joint order, with bounds per plan step."""

    def __init__(self, chain: SerialChain, joint_names: Sequence[str]):
        self.chain = chain
        self.joint_names = tuple(joint_names)
        self.columns = chain_columns(chain.joint_names, self.joint_names)

    def describe(self) -> str:
        """Return a one-line description of the chain for logs and diagnostics."""
        return (f'{self.chain.base_link} -> {self.chain.tip_link} '
                f'({self.chain.num_joints} joints: {", ".join(self.chain.joint_names)})')

    def _on_chain(self, values) -> np.ndarray:
        """Return the chain joints' columns of per-joint values in joint_names order."""
        return np.asarray(values, dtype=float)[..., self.columns]

    def lever_arms(self, q) -> np.ndarray:
        """Return r_i = ||J_i(q)|| per chain joint, shape (..., n), metres."""
        return np.linalg.norm(self.chain.jacobian(self._on_chain(q)), axis=-2)

    def bound_m(self, q_ref, eps_bound) -> np.ndarray:
        """Return the worst-case tip deviation per row for |eps| <= eps_bound, metres."""
        jacobian = self.chain.jacobian(self._on_chain(q_ref))
        return deviation_bound(jacobian, self._on_chain(eps_bound), self.chain.prismatic)[0]

    def deviation_m(self, q_ref, eps) -> np.ndarray:
        """Return ||f(q_ref + eps) - f(q_ref)|| per row, metres (exact forward kinematics)."""
        q_chain = self._on_chain(q_ref)
        moved = self.chain.forward(q_chain + self._on_chain(eps))
        return np.linalg.norm(moved - self.chain.forward(q_chain), axis=-1)

    def report(self, q_ref, eps_bound, eps) -> TaskSpaceReport:
        """Return the bound and the actual deviation along one plan (rows = steps)."""
        # One walk of the chain at q_ref gives the tip and the Jacobian (bound_m and
        # deviation_m each would walk it again).
        q_chain = self._on_chain(q_ref)
        tip, jacobian = self.chain.forward_and_jacobian(q_chain)
        bound = deviation_bound(jacobian, self._on_chain(eps_bound), self.chain.prismatic)[0]
        moved = self.chain.forward(q_chain + self._on_chain(eps))
        deviation = np.linalg.norm(moved - tip, axis=-1)
        bound_step, deviation_step = int(np.argmax(bound)), int(np.argmax(deviation))
        return TaskSpaceReport(bound_mm=float(bound[bound_step]) * MM_PER_M,
                               deviation_mm=float(deviation[deviation_step]) * MM_PER_M,
                               bound_step=bound_step, deviation_step=deviation_step)

    def limit_eps_bound(self, q_ref, eps_bound, tolerance_m: float) -> np.ndarray:
        """
        Return eps_bound scaled down per row so that the bound is <= tolerance_m.

        Joints off the chain (a gripper) keep their bounds: they do not move the tip.
        """
        eps_bound = np.array(eps_bound, dtype=float)
        jacobian = self.chain.jacobian(self._on_chain(q_ref))
        eps_bar = effective_eps(self._on_chain(eps_bound), self.chain.prismatic)
        scale = _scale_within(jacobian, eps_bar, self.chain.prismatic, tolerance_m)
        eps_bound[..., self.columns] = eps_bar * scale[..., None]
        return eps_bound


@dataclass(frozen=True)
class WorstCase:
    """The largest value of an objective found over the joint limits, and where."""

    value: float                 # e.g. metres of tip deviation, or ||J||_2
    configuration: np.ndarray    # chain joint positions where it was found
    candidates: int              # configurations evaluated before the local ascent


def bound_objective(chain: SerialChain, eps_bar: np.ndarray,
                    first_order: bool = False) -> Callable[[np.ndarray], np.ndarray]:
    """Return q -> the deviation bound (or the first-order worst case) for (N, n) postures."""
    eps_bar = np.asarray(eps_bar, dtype=float)
    index = 1 if first_order else 0
    return lambda q: deviation_bound(chain.jacobian(q), eps_bar, chain.prismatic)[index]


def spectral_objective(chain: SerialChain) -> Callable[[np.ndarray], np.ndarray]:
    """Return q -> ||J(q)||_2 (largest singular value) for (N, n) chain configurations."""
    return lambda q: np.linalg.norm(chain.jacobian(q), ord=2, axis=(-2, -1))


def worst_configuration(chain: SerialChain, objective: Callable[[np.ndarray], np.ndarray],
                        lower: np.ndarray, upper: np.ndarray, rng: np.random.Generator,
                        samples: int = 20000, refine: int = 8) -> WorstCase:
    """
    Maximise an objective over the box lower <= q <= upper (chain joint order).

    Candidates: uniform samples, the zero configuration, and the limits, midpoints and zero of
    the proximal joints combined (stretched-out postures), then a bounded local ascent from
    the best few. The result is a lower estimate of the true maximum that the local ascent
    makes tight in practice; the offline tool reports it as found, with where.
    """
    from scipy.optimize import minimize  # only the offline tool needs the optimiser

    num_joints = chain.num_joints
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    levels = np.stack([lower, 0.5 * (lower + upper), upper,
                       np.clip(np.zeros_like(lower), lower, upper)])
    proximal = min(num_joints, 5)
    grid = np.array(np.meshgrid(*[levels[:, i] for i in range(proximal)],
                                indexing='ij')).reshape(proximal, -1).T
    rest = np.broadcast_to(levels[3, proximal:], (grid.shape[0], num_joints - proximal))
    candidates = np.vstack([rng.uniform(lower, upper, size=(samples, num_joints)),
                            np.clip(np.zeros((1, num_joints)), lower, upper),
                            np.hstack([grid, rest])])
    values = objective(candidates)
    best = np.argsort(values)[::-1][:refine]
    best_value, best_q = float(values[best[0]]), candidates[best[0]]
    for start in candidates[best]:
        result = minimize(lambda q: -float(objective(q[None])[0]), start, method='L-BFGS-B',
                          bounds=list(zip(lower, upper)))
        if -result.fun > best_value:
            best_value, best_q = float(-result.fun), np.clip(result.x, lower, upper)
    return WorstCase(value=best_value, configuration=best_q,
                     candidates=int(candidates.shape[0]))


def largest_scale(chain: SerialChain, configuration: np.ndarray, eps_shape: np.ndarray,
                  tolerance_m: float) -> float:
    """
    Return the largest s whose deviation bound for s * eps_shape is <= tolerance_m at one q.

    Chain joint order. The bound grows with s, so bisection is exact to float precision. On an
    all-revolute chain the bound stops growing once the largest eps reaches pi; if even that
    stays within the tolerance, the s that reaches pi is returned (``saturation_scale``).
    """
    jacobian = chain.jacobian(np.asarray(configuration, dtype=float)[None])
    eps_shape = np.abs(np.asarray(eps_shape, dtype=float))

    def deviation(scale: float) -> float:
        return float(deviation_bound(jacobian, scale * eps_shape, chain.prismatic)[0][0])

    cap = saturation_scale(chain, eps_shape)
    if math.isfinite(cap) and deviation(cap) <= tolerance_m:
        return cap
    low, high = 0.0, 1.0
    while deviation(high) < tolerance_m and high < cap:
        high *= 2.0
    high = min(high, cap)
    for _ in range(200):
        middle = 0.5 * (low + high)
        if deviation(middle) <= tolerance_m:
            low = middle
        else:
            high = middle
    return low


def saturation_scale(chain: SerialChain, eps_shape: np.ndarray) -> float:
    """Return the s at which s * eps_shape stops moving the tip further (inf with a slide)."""
    eps_shape = np.abs(np.asarray(eps_shape, dtype=float))
    if np.any(chain.prismatic & (eps_shape > 0)) or not np.any(eps_shape > 0):
        return math.inf
    return math.pi / float(np.max(np.where(chain.prismatic, 0.0, eps_shape)))


def chain_limits(bound: TaskSpaceBound, lower: Optional[np.ndarray],
                 upper: Optional[np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
    """Return the chain's joint box: the configured limits when set, else the URDF's."""
    if lower is not None and upper is not None:
        return (np.asarray(lower, dtype=float)[bound.columns],
                np.asarray(upper, dtype=float)[bound.columns])
    return bound.chain.urdf_limits()


__all__ = ['bound_objective', 'chain_limits', 'chord_lengths', 'deviation_bound',
           'effective_eps', 'largest_scale', 'MAX_VERTEX_JOINTS', 'MM_PER_M',
           'saturation_scale', 'spectral_objective', 'TaskSpaceBound', 'TaskSpaceReport',
           'worst_configuration', 'WorstCase']
