#!/usr/bin/env python3
"""
Runtime benchmark: the real nodes in wall-clock time, as ``ros2 run lipo_ros smoother`` runs them.

One process hosts the chain exactly like the ``smoother`` executable (one SingleThreadedExecutor
for receiver + smoother + the interpolator's subscriptions, the interpolator's own real-time
loop thread). A second process plays the policy (answers chunk requests after a latency) and
the arm's joint state, so its work does not share the chain's GIL.

Scenarios, each ``--seconds`` long, run back to back in one invocation:
  idle      the interpolator streams a hold plan, no chunks
  stream    a policy answers requests (0.1 s latency; a new chunk every 25 steps)
  heavy     a policy answers a request every action step (30 chunks/s, 30x the normal load)

Reported per scenario: interpolator achieved rate, period p50/p99/max, ticks with a gap
> 5 ms, CPU per tick (thread time), and chunk -> plan latency (receiver callback entry to the
smoother's plan publish, both in this process: it includes the receiver -> smoother DDS hop
and the QP). Targets: period p99 <= 2.75 ms, rate within 0.5 %, no gap > 5 ms, chunk -> plan
p99 <= 2 ms.

  python benchmarks/bench_runtime.py [--seconds 60] [--quick] [--out results.json]
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

JOINTS = ['joint1', 'joint2', 'joint3', 'joint4', 'joint5', 'joint6', 'joint7']
DT = 1.0 / 30.0


def machine_description():
    """Return CPU model, core count and Python version as a string."""
    model = platform.processor() or 'unknown CPU'
    try:
        with open('/proc/cpuinfo', encoding='utf-8') as stream:
            for line in stream:
                if line.startswith('model name'):
                    model = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    return f'{model}, {os.cpu_count()} cores, Python {platform.python_version()}'


def motion(t):
    """Return a smooth 7-joint motion in rad at the given times."""
    t = np.asarray(t, dtype=float)[..., None]
    phase = np.arange(len(JOINTS)) * 0.6
    return 0.4 * np.sin(1.2 * t + phase)


def run_policy(latency_s, duration_s):
    """Child process: publish the arm's joint state and answer chunk requests."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from lipo_ros.nodes.simulation import PolicyStandIn

    rclpy.init()
    rng = np.random.default_rng(0)

    def infer(t_obs):
        return motion(t_obs + DT * np.arange(50)) + rng.uniform(-0.01, 0.01, len(JOINTS))

    policy = PolicyStandIn(infer, latency_s, JOINTS, DT) if latency_s >= 0 else None
    state_node = rclpy.create_node('bench_joint_state')
    publisher = state_node.create_publisher(JointState, '/joint_states', 10)

    def publish_state():
        now = time.time()
        publisher.publish(JointState(name=JOINTS, position=motion(now).tolist()))

    state_node.create_timer(0.05, publish_state)
    executor = SingleThreadedExecutor()
    executor.add_node(state_node)
    if policy is not None:
        executor.add_node(policy)
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.01)
    for node in [state_node] + ([policy] if policy else []):
        node.destroy_node()
    rclpy.try_shutdown()


def run_scenario(name, seconds, latency_s, horizon_steps):
    """Run the chain for ``seconds`` against a policy process; return the measurements."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from lipo_ros.nodes.bringup import make_chain
    from lipo_ros.nodes.common import freeze_startup_objects
    from lipo_ros.nodes.interpolator import TickStatistics

    context = rclpy.Context()
    rclpy.init(context=context)
    overrides = [Parameter('joint_names', value=JOINTS),
                 Parameter('execution_horizon_steps', value=horizon_steps)]
    receiver, smoother, interpolator = make_chain(context=context,
                                                  parameter_overrides=overrides)
    executor = SingleThreadedExecutor(context=context)
    for node in (receiver, smoother, interpolator):
        executor.add_node(node)
    freeze_startup_objects()   # as the smoother executable does (nodes/common.py)

    arrivals = {}
    chunk_to_plan = []
    original_receive = receiver._on_trajectory
    original_publish = smoother._publish_plan

    def on_trajectory(msg):
        stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        arrivals[stamp] = time.perf_counter()
        original_receive(msg)

    def publish_plan(plan):
        original_publish(plan)
        if plan.source not in ('chunk', 'ramp'):
            return
        stamp_s = plan.start_time_s
        # The plan of a chunk is published inside _process_pending, right after on_chunk.
        for stamp, started in list(arrivals.items()):
            if abs(stamp[0] + stamp[1] * 1e-9 - stamp_s) < DT + 1e-6:
                chunk_to_plan.append(time.perf_counter() - started)
                del arrivals[stamp]

    for subscription in receiver.subscriptions:
        if subscription.topic_name == '/policy/action_chunk':
            subscription.callback = on_trajectory
    smoother._publish_plan = publish_plan

    child_seconds = seconds + 4.0
    child = subprocess.Popen([sys.executable, __file__, '--role', 'policy',
                              '--latency', str(latency_s), '--seconds', str(child_seconds)])
    try:
        # Warm-up: joint state, first chunks, discovery. Then measure from a clean slate.
        warm_until = time.monotonic() + 3.0
        while time.monotonic() < warm_until:
            executor.spin_once(timeout_sec=0.01)
        interpolator.statistics = TickStatistics(window=int(seconds * 400 * 1.2) + 1000)
        chunk_to_plan.clear()
        accepted_before = smoother.accepted
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)
        stats = interpolator.statistics.summary()
        periods = np.array(interpolator.statistics.periods)
        stats.update({
            'scenario': name,
            'seconds': seconds,
            'rate_error_percent': abs(stats.get('rate_hz', 0.0) - 400.0) / 400.0 * 100.0,
            'chunks_accepted': smoother.accepted - accepted_before,
            'chunk_to_plan_p50_ms': (float(np.percentile(chunk_to_plan, 50) * 1e3)
                                     if chunk_to_plan else None),
            'chunk_to_plan_p99_ms': (float(np.percentile(chunk_to_plan, 99) * 1e3)
                                     if chunk_to_plan else None),
            'chunk_to_plan_max_ms': (float(np.max(chunk_to_plan) * 1e3)
                                     if chunk_to_plan else None),
            'qp_solve_p50_ms': smoother.diagnostics_values()['solve_time_p50_ms'],
            'qp_solve_p99_ms': smoother.diagnostics_values()['solve_time_p99_ms'],
            'rejects': dict(smoother.rejects.counts),
            'starvation_events': smoother.timeline.starvation_events,
            'period_p999_ms': float(np.percentile(periods, 99.9) * 1e3) if periods.size else None,
        })
        return stats
    finally:
        child.wait(timeout=30)
        for node in (receiver, smoother, interpolator):
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def verdicts(result):
    """Return target checks for one scenario as (text, met) pairs."""
    checks = [
        (f"period p99 {result.get('period_p99_ms', float('nan')):.3f} ms <= 2.75 ms",
         result.get('period_p99_ms', 1e9) <= 2.75),
        (f"rate error {result['rate_error_percent']:.3f} % <= 0.5 %",
         result['rate_error_percent'] <= 0.5),
        (f"gaps > 5 ms: {result.get('gaps_over_5ms')} == 0", result.get('gaps_over_5ms') == 0),
    ]
    if result['chunk_to_plan_p99_ms'] is not None:
        checks.append((f"chunk -> plan p99 {result['chunk_to_plan_p99_ms']:.3f} ms <= 2 ms",
                       result['chunk_to_plan_p99_ms'] <= 2.0))
    return checks


def main(argv=None):
    """Run the scenarios and print (and optionally write) the results."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--seconds', type=float, default=60.0)
    parser.add_argument('--quick', action='store_true', help='5 s per scenario (CI smoke)')
    parser.add_argument('--out', help='write results JSON here')
    parser.add_argument('--role', default='bench', help=argparse.SUPPRESS)
    parser.add_argument('--latency', type=float, default=0.1, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if args.role == 'policy':
        run_policy(args.latency, args.seconds)
        return 0
    if 'ROS_DOMAIN_ID' not in os.environ:
        os.environ['ROS_DOMAIN_ID'] = str(60 + os.getpid() % 40)
    seconds = 5.0 if args.quick else args.seconds
    print(f'machine: {machine_description()}')
    print(f'load average before: {os.getloadavg()}')
    scenarios = [('idle', -1.0, 25), ('stream', 0.1, 25), ('heavy', 0.1, 1)]
    results = []
    for name, latency, horizon in scenarios:
        result = run_scenario(name, seconds, latency, horizon)
        results.append(result)
        print(f"\n[{name}] {seconds:.0f} s: rate {result.get('rate_hz', 0):.2f} Hz, period "
              f"p50 {result.get('period_p50_ms', 0):.3f} / p99 "
              f"{result.get('period_p99_ms', 0):.3f}"
              f" / p99.9 {result.get('period_p999_ms') or 0:.3f} / max "
              f"{result.get('period_max_ms', 0):.3f} ms, gaps>5ms {result.get('gaps_over_5ms')}, "
              f"CPU/tick mean {result.get('cpu_per_tick_mean_us', 0):.1f} us "
              f"p99 {result.get('cpu_per_tick_p99_us', 0):.1f} us, chunks "
              f"{result['chunks_accepted']}")
        if result['chunk_to_plan_p99_ms'] is not None:
            print(f"  chunk -> plan p50 {result['chunk_to_plan_p50_ms']:.3f} ms, p99 "
                  f"{result['chunk_to_plan_p99_ms']:.3f} ms, max "
                  f"{result['chunk_to_plan_max_ms']:.3f} ms; QP p50 "
                  f"{result['qp_solve_p50_ms']:.3f} ms p99 {result['qp_solve_p99_ms']:.3f} ms")
        for text, met in verdicts(result):
            print(f"  {'met   ' if met else 'MISSED'} {text}")
    print(f'\nload average after: {os.getloadavg()}')
    if args.out:
        with open(args.out, 'w', encoding='utf-8') as stream:
            json.dump({'machine': machine_description(), 'results': results}, stream, indent=2)
        print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
