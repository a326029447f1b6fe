#!/usr/bin/env python3
"""
Mutation testing of one module against the tests that cover it (mutmut 3.x).

    python benchmarks/mutation.py core/reference.py         # run, then print the score
    python benchmarks/mutation.py core/reference.py --diffs # ... and each survivor's diff
    python benchmarks/mutation.py core/reference.py --report # score of the last run only
    python benchmarks/mutation.py core/spline.py --mutants NAME... # only these mutants
    python benchmarks/mutation.py --list                     # the module -> tests table

Install once: ``.venv/bin/python -m pip install -r requirements-mutation.txt`` (mutmut is not
in requirements-dev.txt: CI neither runs nor installs it). Run from the repository root; on a
shared machine prefix ``nice -n 15``.

One run covers one module (``lipo_ros/<module>``) against the test files listed for it in
``COVERING_TESTS``: a whole-package run against the whole suite would take hours on 2 cores.
mutmut reads its fixed settings (``source_paths``) from the ``[mutmut]`` section of setup.cfg;
this script layers the per-module ones on top (``only_mutate``, the test selection and a
mutants directory of its own, ``mutants/<module>``, so that runs of different modules never
mix their results). The mutants directory is deleted before every run unless ``--keep`` is
given: mutmut does not re-copy files that already exist there, so a kept copy can test against
stale sources after a ``git pull``.

``--refresh`` is the incremental run after a change: it deletes every copied file of the
mutants directory but keeps mutmut's verdicts (the module's ``.meta`` file and
``mutmut-stats.json``). mutmut then copies today's sources and tests again, regenerates the
module's mutants, keeps the verdict of every mutant whose function is unchanged (it compares a
hash per function), and re-runs the mutants of changed functions. That is incremental only
for a change of the module's source: mutmut 3.10 counts every test of an edited test file as
changed (a test added to test_mutation_kills_timeline.py: "72 new or changed tests") and
resets the verdicts of every function those tests cover (1185 of 1248 timeline mutants), and a
new ``test_mutation_kills_<module>.py`` changes the test selection, which resets all of them.
To re-check survivors against new tests, use ``--keep --mutants NAME...`` instead.

The score is (killed + timed out) / (all mutants); a mutant that no selected test reaches
("no tests") counts as a survivor. Scores, run times and the equivalent mutants are recorded
in docs/testing.md.
"""

import argparse
import os
from pathlib import Path
import shutil
import sys
import time

# mutmut forks a worker per mutant from a process that has already run the covering tests
# once (its stats run). Where those tests start rclpy, the parent's rcl logging (spdlog) has a
# flush thread, and the forked child's rclpy.init then waits forever for that thread, which
# does not exist in the child (spdlog's periodic_worker destructor, futex_do_wait; reproduced:
# rclpy.init, shutdown, fork, rclpy.init in the child hangs). mutmut's wall-time limit then
# counted such a mutant as killed: task_space's `describe__mutmut_2` (a message change) and
# `_on_chain__mutmut_2` (`dtype=None`), the "stall" of the earlier runs. rcl_logging_spdlog's
# old flushing behaviour starts no such thread.
os.environ.setdefault('RCL_LOGGING_SPDLOG_EXPERIMENTAL_OLD_FLUSHING_BEHAVIOR', '1')

REPO_ROOT = Path(__file__).resolve().parent.parent

# Module (under lipo_ros/) -> the test files that cover it. Node tests (test_nodes.py and
# friends) are left out on purpose: they cover everything a little, take minutes, and flake
# under load, which would turn survivors into timeouts rather than kills.
COVERING_TESTS = {
    'core/reference.py': ['test/test_core_reference.py'],
    'core/timeline.py': ['test/test_core_timeline.py', 'test/test_timing_invariants.py',
                         'test/test_core_transition.py', 'test/test_core_envelope.py'],
    'core/qp.py': ['test/test_qp.py', 'test/test_qp_rate_limits.py'],
    'core/spline.py': ['test/test_spline.py', 'test/test_core_envelope.py'],
    'core/follower.py': ['test/test_follower.py', 'test/test_output_limits.py',
                         'test/test_guard.py'],
    'core/guard.py': ['test/test_guard.py', 'test/test_follower.py',
                      'test/test_output_limits.py'],
    'core/timebase.py': ['test/test_core_timebase.py'],
    'core/resample.py': ['test/test_resample.py'],
    'core/chunk.py': ['test/test_core_chunk.py', 'test/test_core_envelope.py'],
    'core/plan.py': ['test/test_core_timeline.py', 'test/test_timing_invariants.py',
                     'test/test_core_envelope.py'],
    'core/config.py': ['test/test_core_config.py', 'test/test_core_envelope.py'],
    'core/task_space.py': ['test/test_core_kinematics.py', 'test/test_task_space_tool.py'],
    'core/kinematics.py': ['test/test_core_kinematics.py', 'test/test_task_space_tool.py',
                           'test/test_core_envelope.py'],
    'conversions.py': ['test/test_conversions.py'],
}

# Directories a module's tests read besides setup.cfg's ``also_copy`` (test_qp.py loads
# benchmarks/bench_qp.py's instance families). Per module, so that the other modules'
# configuration, and with it their cached verdicts, stays as it was.
EXTRA_COPIES = {
    'core/qp.py': ['benchmarks'],
}

# Files of mutation-killing tests are picked up for their module automatically.
EXTRA_TESTS_PATTERN = 'test/test_mutation_kills_{stem}.py'

KILLED_STATUSES = ('killed', 'timeout')

# mutmut stops a mutant's tests after (their measured time + 1 s) x timeout_multiplier of wall
# time (twice that of CPU time), and counts the mutant as killed (timeout). Keep its default,
# 15, on this shared machine: at 4x, with the run at nice 19 under a load of 5, task_space's
# largest_scale tests (12 s) ran past 52 s under mutants that change nothing (dtype=float ->
# None, range(200) -> range(201)): 18 false kills in 268 mutants. ``--timeout-multiplier`` is
# for a quiet machine; changing it makes mutmut re-run the mutants that timed out.


def covering_tests(module: str) -> list:
    """Return the test files for ``module``: the table's, plus its mutation-kill file if any."""
    tests = list(COVERING_TESTS[module])
    extra = EXTRA_TESTS_PATTERN.format(stem=Path(module).stem)
    if (REPO_ROOT / extra).exists() and extra not in tests:
        tests.append(extra)
    return tests


def mutants_dir_for(module: str) -> Path:
    """Return the mutants directory of ``module`` (relative to the repository root)."""
    return Path('mutants') / module.replace('/', '.').removesuffix('.py')


def remove_copies_keep_verdicts(module: str) -> None:
    """Delete the copied files of ``module``'s mutants directory but not mutmut's verdicts."""
    directory = mutants_dir_for(module)
    kept = {directory / 'mutmut-stats.json',
            directory / 'lipo_ros' / (module + '.meta')}
    for path in sorted(directory.rglob('*'), reverse=True):
        if path in kept:
            continue
        if path.is_dir():
            if not any(path.iterdir()):
                path.rmdir()
        else:
            path.unlink()


def configure_mutmut(module: str, timeout_multiplier=None) -> None:
    """Make mutmut's configuration, read from setup.cfg, mutate ``module`` only."""
    from mutmut import configuration

    overrides = {
        'only_mutate': ['lipo_ros/' + module],
        'pytest_add_cli_args_test_selection': covering_tests(module),
        'mutants_dir': str(mutants_dir_for(module)),
    }
    if timeout_multiplier is not None:
        overrides['timeout_multiplier'] = float(timeout_multiplier)
    read_setup_cfg = configuration._config_reader

    def reader_with_overrides():
        read = read_setup_cfg()

        def value(key, default):
            if key == 'also_copy':
                return list(read(key, default)) + EXTRA_COPIES.get(module, [])
            return overrides[key] if key in overrides else read(key, default)
        return value

    # mutmut 3.x has no command-line switch for these; its reader is the one seam it offers.
    configuration._config_reader = reader_with_overrides
    configuration.reset_config()


def run_mutmut(max_children: int, mutant_names=()) -> int:
    """Run ``mutmut run`` (on ``mutant_names`` only, if given) here; return its exit status."""
    from mutmut.__main__ import cli
    try:
        cli.main(['run', '--max-children', str(max_children), *mutant_names],
                 standalone_mode=False)
    except SystemExit as stop:
        return int(stop.code or 0)
    return 0


def collect_results() -> dict:
    """Return {mutant name: status} for the configured module's last run."""
    from mutmut.mutation.data import SourceFileMutationData
    from mutmut.stats import status_by_exit_code
    from mutmut.utils.file_utils import walk_mutatable_files

    statuses = {}
    for path in walk_mutatable_files():
        data = SourceFileMutationData(path=path)
        data.load()
        for name, exit_code in data.exit_code_by_key.items():
            statuses[name] = status_by_exit_code[exit_code]
    return statuses


def print_report(module: str, statuses: dict, elapsed_s, show_diffs: bool) -> float:
    """Print the score and the survivors; return the score in percent."""
    killed = sum(status in KILLED_STATUSES for status in statuses.values())
    total = len(statuses)
    score = 100.0 * killed / total if total else 0.0
    survivors = sorted(name for name, status in statuses.items()
                       if status not in KILLED_STATUSES)
    print()
    print(f'module: lipo_ros/{module}')
    print(f'tests: {" ".join(covering_tests(module))}')
    if elapsed_s is not None:
        print(f'run time: {elapsed_s:.0f} s')
    print(f'score: {killed} / {total} killed = {score:.1f} %')
    for name in survivors:
        print(f'  {statuses[name]}: {name}')
        if show_diffs:
            from mutmut.mutation.diff_apply import get_diff_for_mutant
            print(get_diff_for_mutant(name))
    return score


def main(argv=None) -> int:
    """Parse the command line, run mutmut on one module, print its score."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('module', nargs='?', choices=sorted(COVERING_TESTS),
                        help='module under lipo_ros/, e.g. core/reference.py')
    parser.add_argument('--list', action='store_true', help='print the module -> tests table')
    parser.add_argument('--report', action='store_true',
                        help='print the score of the last run, do not run')
    parser.add_argument('--diffs', action='store_true', help="print each survivor's diff")
    parser.add_argument('--keep', action='store_true',
                        help="reuse the module's mutants directory (mutmut's cache)")
    parser.add_argument('--refresh', action='store_true',
                        help="keep mutmut's verdicts but copy today's sources and tests: an "
                             'incremental run after a change (see the module docstring)')
    parser.add_argument('--mutants', nargs='+', default=(), metavar='NAME',
                        help='run only these mutants (names as printed, globs allowed): a '
                             'quick re-check of the survivors; the score then counts only them')
    parser.add_argument('--max-children', type=int, default=os.cpu_count() or 2,
                        help='parallel mutant workers (default: the number of cores)')
    parser.add_argument('--timeout-multiplier', type=float, default=None,
                        help="wall-time limit per mutant in units of its tests' measured time "
                             "(default: mutmut's 15; see the note at KILLED_STATUSES)")
    args = parser.parse_args(argv)
    if args.list:
        for module in sorted(COVERING_TESTS):
            print(f'{module}: {" ".join(covering_tests(module))}')
        return 0
    if args.module is None:
        parser.error('name a module (or --list)')

    os.chdir(REPO_ROOT)
    configure_mutmut(args.module, args.timeout_multiplier)
    elapsed_s = None
    if not args.report:
        if args.refresh:
            remove_copies_keep_verdicts(args.module)
        elif not args.keep:
            shutil.rmtree(mutants_dir_for(args.module), ignore_errors=True)
        start = time.monotonic()
        status = run_mutmut(args.max_children, args.mutants)
        elapsed_s = time.monotonic() - start
        if status != 0:
            print(f'mutmut run failed (exit status {status})', file=sys.stderr)
            return status
    statuses = collect_results()
    if args.mutants:
        import fnmatch
        statuses = {name: status for name, status in statuses.items()
                    if any(fnmatch.fnmatchcase(name, pattern) for pattern in args.mutants)}
    print_report(args.module, statuses, elapsed_s, args.diffs)
    return 0


if __name__ == '__main__':
    sys.exit(main())
