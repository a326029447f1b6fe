"""
The full fault campaign (issue 13): 10 000 random chunks over the real topics, counts printed.

Runs test/fault_campaign.py's Campaign in sim time, alternating runs with and without
position / velocity / acceleration limits, and prints the chunks sent (by kind and arm
state), the rejects by reason, crashes (internal errors), limit violations, the largest
per-tick output changes and the largest period. Usage:

    python benchmarks/fault_campaign.py [--chunks 10000] [--per-run 500] [--seed 0]
"""

import argparse
from collections import Counter
import json
import os
import sys
import time

REPO = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..')
# This checkout's lipo_ros (not an installed one) and the test harness.
sys.path[:0] = [REPO, os.path.join(REPO, 'test')]

from fault_campaign import Campaign, check_output  # noqa: E402
from ros_helpers import ros_test_env  # noqa: E402


# Counts summed over the runs (the rest of check_output's results: the worst run's).
SUMMED = ('guard_activations', 'guarded_samples')


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--chunks', type=int, default=10000)
    parser.add_argument('--per-run', type=int, default=500)
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args()
    totals = {'sent': Counter(), 'phases': Counter(), 'rejects': Counter(),
              'guard': Counter()}
    worst, failures, runs, sent = {}, [], 0, 0
    start = time.monotonic()
    while sent < args.chunks:
        count = min(args.per_run, args.chunks - sent)
        limits = runs % 2 == 1
        with ros_test_env() as env:
            campaign = Campaign(env, args.seed + runs, limits)
            campaign.run(count)
            try:
                result = check_output(campaign)
            except AssertionError as error:
                failures.append(f'run {runs} (seed {args.seed + runs}, limits {limits}): '
                                f'{error}')
                result = {}
            for key, value in result.items():
                if isinstance(value, str):
                    worst.setdefault(key, Counter())[value] += 1
                elif key in SUMMED:
                    totals['guard'][f'{key}_limits_{"on" if limits else "off"}'] += value
                else:
                    worst[key] = max(worst.get(key, value), value)
            totals['sent'].update(campaign.sent)
            totals['phases'].update(campaign.phases)
            totals['rejects'].update(campaign.rejects())
        runs += 1
        sent += count
        print(f'{sent} chunks, {time.monotonic() - start:.0f} s', file=sys.stderr)
    report = {'chunks_sent': sent, 'runs': runs, 'by_kind': dict(totals['sent']),
              'by_arm_state': dict(totals['phases']),
              'rejected_by_reason': dict(totals['rejects']),
              'rejected_total': sum(totals['rejects'].values()),
              'crashes': totals['rejects'].get('internal_error', 0),
              'rate_guard': dict(totals['guard']),
              'check_failures': failures, 'worst': worst,
              'wall_s': round(time.monotonic() - start, 1)}
    print(json.dumps(report, indent=1))
    return 1 if failures else 0


if __name__ == '__main__':
    sys.exit(main())
