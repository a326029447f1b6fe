"""The paper's blended reference: freeze the past plan, blend linearly, then follow the chunk."""

import numpy as np


def blend_weights(num_steps: int, delay_steps: int, blend_end_steps: int) -> np.ndarray:
    """Return alpha per step: 0 on [0, d], (i - d) / (b - d) on (d, b], 1 after b."""
    if not 0 <= delay_steps < blend_end_steps:
        raise ValueError(f'need 0 <= delay_steps < blend_end_steps, got {delay_steps}, '
                         f'{blend_end_steps}')
    steps = np.arange(num_steps, dtype=float)
    alpha = (steps - delay_steps) / float(blend_end_steps - delay_steps)
    return np.clip(alpha, 0.0, 1.0)


def build_reference(q_past: np.ndarray, q_new: np.ndarray, delay_steps: int,
                    blend_end_steps: int) -> np.ndarray:
    """
    Blend the past plan into a new chunk on the same time grid.

    ``q_new`` is (N, J); ``q_past`` must cover at least steps 0..blend_end_steps (rows past
    that are not used). Rows 0..delay_steps of the result are copies of ``q_past``, bit for
    bit, so the frozen window never changes what already ran or was committed.
    """
    q_new = np.asarray(q_new, dtype=float)
    q_past = np.asarray(q_past, dtype=float)
    num_steps = q_new.shape[0]
    if blend_end_steps >= num_steps:
        raise ValueError(f'blend_end_steps {blend_end_steps} must be < chunk steps {num_steps}')
    if q_past.shape[0] <= blend_end_steps or q_past.shape[1:] != q_new.shape[1:]:
        raise ValueError(f'q_past shape {q_past.shape} does not cover steps 0..{blend_end_steps} '
                         f'of q_new {q_new.shape}')
    # The weights of the zone only (0 before it, 1 after): fewer steps on the chunk path.
    alpha = blend_weights(blend_end_steps, delay_steps, blend_end_steps)[delay_steps + 1:, None]
    q_ref = q_new.copy()
    zone = slice(delay_steps + 1, blend_end_steps)
    q_ref[zone] = (1.0 - alpha) * q_past[zone] + alpha * q_new[zone]
    q_ref[:delay_steps + 1] = q_past[:delay_steps + 1]
    return q_ref
