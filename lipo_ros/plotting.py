"""
Plots of an offline run, in the spirit of the LiPo paper's Fig. 6 and 7 (needs matplotlib).

matplotlib is an optional extra (``pip install lipo_ros[plot]``) imported inside the functions
only, with the Agg canvas and no pyplot, so importing this module costs nothing, works
headless and leaves a caller's own matplotlib backend alone.
"""

from typing import Optional, Sequence, Tuple

from lipo_ros.offline import OfflineResult
import numpy as np

# Chunks shown in the zoomed panels (the whole run is in the lower panels).
ZOOM_CHUNKS = 3


def pick_joints(result: OfflineResult, count: int = 2) -> Tuple[int, ...]:
    """Return the indices of the ``count`` joints that move most (largest range) in the plan."""
    if result.action_q.size == 0:
        return tuple(range(min(count, result.config.num_joints)))
    motion = np.ptp(result.action_q, axis=0)
    return tuple(int(j) for j in np.argsort(-motion)[:count])


def seam_gap_rad(accepted) -> float:
    """Return how far the raw chunk jumps from the running plan where the new plan starts."""
    outcome = accepted.outcome
    step = outcome.delay_steps
    if outcome.ramp or step >= outcome.q_new.shape[0]:
        return 0.0
    return float(np.max(np.abs(outcome.q_new[step] - outcome.plan.steps[step])))


def zoom_window(result: OfflineResult, num_chunks: int = ZOOM_CHUNKS) -> Tuple[float, float]:
    """
    Return a time window around the accepted chunk with the largest seam gap.

    The window runs from a little before the previous chunk's blend zone to the end of the
    following chunk's blend zone, ``num_chunks`` chunks in all when the run has them.
    """
    if not result.accepted:
        return float(result.action_t_s[0]), float(result.action_t_s[-1])
    dt = result.action_period_s
    gaps = [seam_gap_rad(a) for a in result.accepted]
    centre = int(np.argmax(gaps))
    first = max(0, centre - (num_chunks - 1) // 2)
    last = min(len(result.accepted) - 1, first + num_chunks - 1)
    first = max(0, last - num_chunks + 1)
    start = result.accepted[first].outcome.plan.start_time_s - 2 * dt
    if last + 1 < len(result.accepted):
        following = result.accepted[last + 1].outcome
        end = following.plan.start_time_s + (following.blend_end_steps + 2) * dt
    else:
        plan = result.accepted[last].outcome.plan
        end = plan.start_time_s + (plan.motion_steps - 1) * dt
    return start, end


def plot_replay(result: OfflineResult, path: str, joints: Optional[Sequence[int]] = None,
                window_s: Optional[Tuple[float, float]] = None, title: str = '') -> None:
    """
    Write a PNG of the run to ``path``.

    Top: for one or two joints, over a zoom window, the raw chunks (one colour each), the
    blended reference of each plan while it was in force, the eps band around it, the blend
    zones, the executed plan (dots) and the 400 Hz output. Bottom: position, velocity and
    acceleration of the first joint over the whole run, raw stitching against LiPo.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    joints = tuple(pick_joints(result) if joints is None else joints)
    window = zoom_window(result) if window_s is None else window_s
    names = result.config.joint_names
    figure = Figure(figsize=(12, 3.2 * (len(joints) + 3)), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.subplots(len(joints) + 3, 1)
    for row, joint in enumerate(joints):
        _draw_chunks(axes[row], result, joint, window)
        axes[row].set_ylabel(f'{names[joint]} (rad)')
    axes[0].legend(loc='upper right', fontsize=8, ncol=3)
    axes[0].set_title(f'LiPo replay{": " + title if title else ""} - chunks, blended reference, '
                      f'eps bands (zoom)')
    axes[len(joints) - 1].set_xlabel('time (s)')
    _draw_derivatives(axes[len(joints):], result, joints[0])
    figure.tight_layout()
    figure.savefig(path, format='png')


def _draw_chunks(axis, result: OfflineResult, joint: int, window: Tuple[float, float]) -> None:
    dt = result.action_period_s
    start, end = window
    colours = ['tab:blue', 'tab:orange', 'tab:green', 'tab:red', 'tab:purple', 'tab:brown',
               'tab:pink', 'tab:olive', 'tab:cyan']
    labelled = False
    for index, chunk in enumerate(result.valid_chunks):
        times = chunk.obs_time_s + dt * np.arange(chunk.num_steps)
        inside = (times >= start) & (times <= end)
        if not np.any(inside):
            continue
        axis.plot(times[inside], chunk.positions[inside, joint],
                  color=colours[index % len(colours)],
                  linewidth=1.0, alpha=0.75, marker='.', markersize=3,
                  label=None if labelled else 'raw chunks (one colour each)')
        labelled = True
    in_force_until = [a.switch_time_s for a in result.accepted[1:]] + [np.inf]
    labelled = blend_labelled = False
    for accepted, until in zip(result.accepted, in_force_until):
        outcome = accepted.outcome
        plan = outcome.plan
        times = plan.start_time_s + dt * np.arange(outcome.q_ref.shape[0])
        shown = (times <= until + dt) & (times >= start) & (times <= end)
        if not np.any(shown) or outcome.ramp:
            continue
        reference = outcome.q_ref[shown, joint]
        bound = outcome.eps_bound[shown, joint]
        axis.fill_between(times[shown], reference - bound, reference + bound, color='0.6',
                          alpha=0.35, linewidth=0, label=None if labelled else 'eps band')
        axis.plot(times[shown], reference, color='0.3', linestyle='--', linewidth=1.0,
                  label=None if labelled else 'blended reference')
        blend_from = plan.start_time_s + outcome.delay_steps * dt
        blend_to = plan.start_time_s + outcome.blend_end_steps * dt
        if blend_from < end and blend_to > start:
            axis.axvspan(blend_from, blend_to, color='gold', alpha=0.15, linewidth=0,
                         label=None if blend_labelled else 'blend zone')
            blend_labelled = True
        labelled = True
    shown = (result.action_t_s >= start) & (result.action_t_s <= end)
    axis.plot(result.action_t_s[shown], result.action_q[shown, joint], 'k.', markersize=4,
              label='LiPo plan (executed)')
    stream = (result.t_s >= start) & (result.t_s <= end)
    axis.plot(result.t_s[stream], result.q[stream, joint], color='k', linewidth=1.2,
              label='LiPo 400 Hz output')
    axis.set_xlim(start, end)
    axis.grid(True, alpha=0.3)


def _draw_derivatives(axes, result: OfflineResult, joint: int) -> None:
    dt = result.action_period_s
    raw_t, raw_q = result.raw_t_s, result.raw_q[:, joint]
    raw = [(raw_t, raw_q)]
    if raw_q.size >= 2:
        raw.append((raw_t[:-1] + dt / 2, np.diff(raw_q) / dt))
    if raw_q.size >= 3:
        raw.append((raw_t[1:-1], np.diff(raw_q, n=2) / dt ** 2))
    lipo = [result.q[:, joint], result.qd[:, joint], result.qdd[:, joint]]
    labels = ['position (rad)', 'velocity (rad/s)', 'acceleration (rad/s^2)']
    name = result.config.joint_names[joint]
    for index, axis in enumerate(axes):
        if index < len(raw):
            axis.plot(*raw[index], color='tab:red', linewidth=0.9, alpha=0.8,
                      label='without LiPo (raw chunks stitched)')
        axis.plot(result.t_s, lipo[index], color='k', linewidth=1.1, label='with LiPo (400 Hz)')
        axis.set_ylabel(labels[index])
        axis.grid(True, alpha=0.3)
    axes[0].set_title(f'{name}: with and without LiPo (whole run)')
    axes[0].legend(loc='upper right', fontsize=8)
    axes[-1].set_xlabel('time (s)')


__all__ = ['pick_joints', 'plot_replay', 'zoom_window']
