"""CI smoke run of the benchmarks: every script runs in --quick mode and writes its results."""

import json
import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_run_all_quick_writes_every_result(tmp_path):
    env = dict(os.environ, LIPO_BENCH_OUT=str(tmp_path), PYTHON=sys.executable)
    completed = subprocess.run(['bash', os.path.join(REPO, 'benchmarks', 'run_all.sh'),
                                '--quick'], cwd=REPO, env=env, capture_output=True, text=True,
                               timeout=300)
    assert completed.returncode == 0, completed.stdout[-3000:] + completed.stderr[-3000:]
    assert 'missing:' not in completed.stdout
    for name in ('qp', 'motion', 'runtime'):
        with open(tmp_path / f'{name}.json', encoding='utf-8') as stream:
            assert json.load(stream), name
    runtime = json.loads((tmp_path / 'runtime.json').read_text())
    scenarios = {r['scenario']: r for r in runtime['results']}
    assert set(scenarios) == {'idle', 'stream', 'heavy'}
    # Timing targets are for the benchmark to report, not for CI to enforce; what must hold
    # anywhere is that the 400 Hz loop ran and chunks were turned into plans.
    assert all(r['ticks'] > 1000 for r in scenarios.values())
    assert scenarios['stream']['chunks_accepted'] >= 2
    assert (tmp_path / 'motion.png').stat().st_size > 10000


def test_the_latency_sweep_runs_and_reports_every_cell(tmp_path):
    out = tmp_path / 'motion.json'
    completed = subprocess.run(
        [sys.executable, os.path.join(REPO, 'benchmarks', 'bench_motion.py'), '--quick',
         '--seeds', '1', '--duration', '4', '--latency-sweep', '--out', str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=300)
    assert completed.returncode == 0, completed.stdout[-3000:] + completed.stderr[-3000:]
    sweep = json.loads(out.read_text())['latency_sweep']
    assert {(r['latency_steps'], r['jitter_steps']) for r in sweep} == {
        (latency, jitter) for latency in (1, 3, 5, 7, 9) for jitter in (0, 1)}
    for row in sweep:
        assert all(value > 0 for value in row['ratios'].values()), row
