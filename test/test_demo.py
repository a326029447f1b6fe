"""
The demo end to end, as a newcomer runs it: ``python -m lipo_ros.demo`` headless.

One short run (4 s of wall time: the cold start, a reach and several chunk seams) is shared by
all tests of this module, so CI pays for it once.
"""

import os
from pathlib import Path
import re
import struct
import subprocess
import sys

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
DURATION_S = 4
PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
PLOTS = ('lipo_demo.png', 'lipo_demo_400hz.png')
RECORDING = 'lipo_demo_recording.npz'
# A figure of several panels with curves is far above this; a blank or truncated one is not.
MIN_PNG_BYTES = 20_000
NUMBER = r'([0-9]+(?:\.[0-9]+)?)'


@pytest.fixture(scope='module')
def demo(tmp_path_factory):
    """Run the demo once; return (completed process, output folder)."""
    out = tmp_path_factory.mktemp('demo_out')
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(
        [str(REPO_ROOT)] + ([env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
    env.pop('DISPLAY', None)  # headless, as in CI
    completed = subprocess.run(
        [sys.executable, '-m', 'lipo_ros.demo', '--duration', str(DURATION_S), '--out',
         str(out)], cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=120)
    return completed, out


def test_demo_exits_cleanly(demo):
    completed, _ = demo
    assert completed.returncode == 0, completed.stdout + completed.stderr
    assert 'Traceback' not in completed.stderr, completed.stderr


def test_demo_writes_valid_pngs(demo):
    completed, out = demo
    for name in PLOTS:
        path = out / name
        assert path.is_file(), f'{name} missing; stdout:\n{completed.stdout}'
        data = path.read_bytes()
        assert data[:8] == PNG_SIGNATURE, f'{name} is not a PNG'
        assert data[12:16] == b'IHDR'
        width, height = struct.unpack('>II', data[16:24])
        assert width >= 800 and height >= 600, (name, width, height)
        assert len(data) > MIN_PNG_BYTES, (name, len(data))
        assert f'wrote {path}' in completed.stdout


def test_summary_shows_lipo_lowers_jerk(demo):
    completed, _ = demo
    # The replay table: raw chunks, LiPo plan (both at the action rate), LiPo stream.
    table = re.search(rf'RMS jerk \(rad/s\^3\)\s+{NUMBER}\s+{NUMBER}\s+{NUMBER}',
                      completed.stdout)
    assert table, completed.stdout
    raw_action, plan_action, stream_rms = (float(x) for x in table.groups())
    assert 0 < plan_action < raw_action
    stream = re.search(rf'RMS jerk at 400 Hz: raw {NUMBER}, LiPo {NUMBER}', completed.stdout)
    assert stream, completed.stdout
    raw_rms, lipo_rms = (float(x) for x in stream.groups())
    assert lipo_rms == pytest.approx(stream_rms, rel=1e-3)
    late = re.search(r'after their frozen window ([0-9]+) of ([0-9]+)', completed.stdout)
    assert late, completed.stdout
    # A plan that reached the interpolator after its frozen window (the machine stalled the
    # process for longer than commit_lookahead_s) is joined with a jerk spike; the demo says
    # so. Without such a stall the 400 Hz stream must be smoother than the raw one.
    if int(late.group(1)) == 0:
        assert 0 < lipo_rms < raw_rms
    else:
        assert 'reached the interpolator after their frozen window' in completed.stdout


def test_summary_reports_the_nodes(demo):
    completed, _ = demo
    rate = re.search(rf'ticks at {NUMBER} Hz; period p50 / p99 / max {NUMBER} / {NUMBER} / '
                     rf'{NUMBER} ms', completed.stdout)
    assert rate, completed.stdout
    assert float(rate.group(1)) > 0
    assert re.search(r'chunk -> plan p99 [0-9.]+ ms', completed.stdout)
    requests = re.search(r'policy: ([0-9]+) requests answered', completed.stdout)
    assert requests and int(requests.group(1)) >= 2  # the cold start and at least one more
    assert re.search(r'starvation events [0-9]+', completed.stdout)


def test_summary_shows_both_jtc_modes_side_by_side_without_rejections(demo):
    completed, _ = demo
    assert re.search(r'controller side \(JTC doubles on 500 Hz timers in their own process, '
                     r'the same ticks, [0-9]+ of them late', completed.stdout), completed.stdout
    assert re.search(r'jtc_window\s+jtc_point', completed.stdout)
    counts = {}
    for label in ('stops', 'messages accepted', 'messages rejected'):
        row = re.search(rf'{label}[^\n]*?\s([0-9]+)\s+([0-9]+)\n', completed.stdout)
        assert row, (label, completed.stdout)
        counts[label] = tuple(int(x) for x in row.groups())
    step = re.search(rf'max per-update delta qd \(rad/s\)\s+{NUMBER}\s+{NUMBER}',
                     completed.stdout)
    assert step, completed.stdout
    # Both doubles got the stream (4 s at 400 Hz) and rejected nothing; whatever the ticks
    # did, single points make JTC change its velocity far more per update than windows.
    assert min(counts['messages accepted']) > 200
    assert counts['messages rejected'] == (0, 0)
    assert float(step.group(2)) > 5 * float(step.group(1))


def test_recording_is_a_replay_input(demo):
    _, out = demo
    with np.load(out / RECORDING, allow_pickle=False) as recording:
        chunks = recording['chunks']
        assert chunks.ndim == 3 and chunks.shape[0] >= 2
        assert recording['obs_time_s'].shape == (chunks.shape[0],)
        assert np.all(recording['arrival_time_s'] > recording['obs_time_s'])
        assert recording['joint_names'].shape == (chunks.shape[2],)
        assert float(recording['dt_s']) > 0
        command_t = recording['command_t_s']
        assert np.all(np.diff(command_t) > 0)
        assert recording['command_q'].shape == (command_t.size, chunks.shape[2])
        assert recording['t_s'].size == recording['q'].shape[0]
        # The simulated arm followed the commands (a 20 ms first-order lag): typically within
        # a few milliradians of the command at its own time stamps.
        state_t, state_q = recording['joint_state_t_s'], recording['joint_state_q']
        moving = (state_t > command_t[0]) & (state_t < command_t[-1])
        commanded = np.column_stack([np.interp(state_t[moving], command_t, column)
                                     for column in recording['command_q'].T])
        assert np.median(np.abs(state_q[moving] - commanded)) < 0.05
        assert np.ptp(state_q[moving], axis=0).max() > 0.1  # and it did move


def test_resampling_the_recorded_stream_is_exact_on_the_spline():
    # The interpolator samples its quintic spline at jittered tick times; resampling those
    # (q, qd, qdd) samples onto the uniform 400 Hz grid must reproduce the spline there.
    from lipo_ros import metrics
    from lipo_ros.core.spline import QuinticSpline
    from lipo_ros.demo import resample_stream

    rng = np.random.default_rng(7)
    dt = 1.0 / 30.0
    positions = np.cumsum(rng.normal(scale=0.02, size=(40, 3)), axis=0)
    spline = QuinticSpline.through_samples(0.0, dt, positions)
    ticks = np.arange(0.0, 1.2, 0.0025)
    jittered = np.sort(ticks + rng.uniform(0.0, 0.002, ticks.size))
    q, qd, qdd = spline.evaluate_many(jittered)
    uniform = np.arange(jittered[0], jittered[-1], 0.0025)
    expected = spline.evaluate_many(uniform)
    resampled = resample_stream(jittered, q, qd, qdd, uniform)
    # Exact inside a spline segment; across a knot (the jerk jumps there) the quintic through
    # two states 2.5 ms apart is off by about jerk jump * h^3 / 100: well below 1e-5 rad even
    # for this random plan, and the jerk statistic the demo prints is unchanged.
    np.testing.assert_allclose(resampled[0], expected[0], atol=2e-6)
    np.testing.assert_allclose(resampled[1], expected[1], atol=5e-3)
    resampled_jerk = metrics.jerk_stats(resampled[0], 0.0025)['rms']
    exact_jerk = metrics.jerk_stats(expected[0], 0.0025)['rms']
    assert resampled_jerk == pytest.approx(exact_jerk, rel=5e-3)
    # Taking the jittered samples as uniform instead would multiply it many times over.
    assert metrics.jerk_stats(q, 0.0025)['rms'] > 5 * exact_jerk
