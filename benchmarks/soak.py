#!/usr/bin/env python3
"""
Soak benchmark (not in CI): the real chain at 400 Hz in wall-clock time for many minutes.

A policy stand-in answers requests with random latencies (lognormal around 0.1 s, sometimes
0.4-0.8 s late), goes silent for a few seconds every minute, and a fault injector publishes a
bad chunk every ~2 s (NaN, missing joint, future stamp, stale stamp, jump, wrong dt, too short,
duplicate names). Measured over the whole run, from every 400 Hz command:

- jumps: per-tick position change vs what the commanded velocity explains, and velocity change
  vs acceleration, against fixed thresholds; ticks of very high jerk are counted apart;
- drift: achieved rate per minute, and the tracking error to the policy's own motion in the
  first vs the last minutes (it must not grow);
- memory: process RSS every 10 s (start, end, max, slope per minute);
- counters: chunks accepted, rejects by reason, starvation events, QP fallbacks.

  python benchmarks/soak.py [--minutes 10] [--out soak.json]
"""

import argparse
import json
import os
import sys
import time

import numpy as np

JOINTS = ['joint1', 'joint2', 'joint3', 'joint4', 'joint5', 'joint6', 'joint7']
DT = 1.0 / 30.0
TICK = 1.0 / 400.0
# A jump: a tick whose position (velocity) change the commanded velocity (acceleration) does
# not explain, far beyond what the smooth motions here produce per 2.5 ms tick.
MAX_POSITION_RESIDUAL_RAD = 1e-3     # |dq - qd * tick| per tick
MAX_VELOCITY_RESIDUAL_RAD_S = 0.05   # |dqd - qdd * tick| per tick
# Not a jump but worth counting: a tick whose acceleration change means jerk > 4000 rad/s^3.
MAX_ACCEL_STEP_RAD_S2 = 10.0


def rss_mib():
    """Return this process's resident set size in MiB."""
    with open('/proc/self/statm', encoding='utf-8') as stream:
        pages = int(stream.read().split()[1])
    return pages * os.sysconf('SC_PAGE_SIZE') / 2 ** 20


def truth(t):
    """Return the policy's underlying motion (rad) at times t: smooth, all joints moving."""
    t = np.asarray(t, dtype=float)[..., None]
    phase = np.arange(len(JOINTS)) * 0.7
    return 0.5 * np.sin(0.9 * t + phase) + 0.15 * np.sin(2.3 * t + 2 * phase)


class SoakPolicy:
    """A closed-loop policy: continues from where the arm is after it had to stop."""

    def __init__(self, interpolator, rng):
        self.interpolator = interpolator
        self.rng = rng
        self.offset = np.zeros(len(JOINTS))

    def infer(self, t_obs):
        """Return one chunk (50 x 7) observed at t_obs."""
        command = self.interpolator.last_command
        if command is not None:
            gap = command[1] - (truth(t_obs) + self.offset)
            if np.max(np.abs(gap)) > 0.2:
                # The arm is not where the motion is (it stopped): re-plan from the arm.
                self.offset = self.offset + gap
        bias = self.rng.uniform(-0.015, 0.015, len(JOINTS))
        noise = self.rng.normal(0.0, 0.001, (50, len(JOINTS)))
        return truth(t_obs + DT * np.arange(50)) + self.offset + bias + noise

    def latency(self):
        """Return the next inference latency: mostly ~0.1 s, sometimes very late."""
        if self.rng.random() < 0.03:
            return float(self.rng.uniform(0.4, 0.8))
        return float(np.clip(self.rng.lognormal(np.log(0.1), 0.25), 0.03, 0.3))


def bad_chunk(kind, now_s, rng):
    """Return a crafted bad JointTrajectory chunk of the given kind."""
    from lipo_ros.conversions import seconds_to_duration, seconds_to_time
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    names = list(JOINTS)
    steps, dt, stamp = 50, DT, now_s - 0.1
    positions = truth(stamp + DT * np.arange(steps))
    if kind == 'non_finite':
        positions[rng.integers(steps), rng.integers(len(JOINTS))] = np.nan
    elif kind == 'missing_joint':
        names, positions = names[:-1], positions[:, :-1]
    elif kind == 'duplicate_names':
        names[1] = names[0]
    elif kind == 'future_stamp':
        stamp = now_s + 5.0
    elif kind == 'stale':
        stamp = now_s - 30.0
    elif kind == 'jump':
        positions = positions + 1.0
    elif kind == 'wrong_dt':
        dt = 0.05
    elif kind == 'too_short':
        steps, positions = 5, positions[:5]
    msg = JointTrajectory()
    msg.header.stamp = seconds_to_time(max(stamp, 0.0))
    msg.joint_names = names
    msg.points = [JointTrajectoryPoint(positions=row.tolist(),
                                       time_from_start=seconds_to_duration(k * dt))
                  for k, row in enumerate(positions)]
    return msg


def main(argv=None):
    """Run the soak and print (and optionally write) its numbers."""
    parser = argparse.ArgumentParser(description='lipo_ros soak benchmark')
    parser.add_argument('--minutes', type=float, default=10.0)
    parser.add_argument('--out')
    args = parser.parse_args(argv)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', str(100 + os.getpid() % 50))

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from lipo_ros.nodes.bringup import make_chain
    from lipo_ros.nodes.common import CHUNK_QOS
    from lipo_ros.nodes.simulation import PolicyStandIn

    rng = np.random.default_rng(7)
    context = rclpy.Context()
    rclpy.init(context=context)
    nodes = make_chain(context=context, parameter_overrides=[
        Parameter('joint_names', value=JOINTS)])
    receiver, smoother, interpolator = nodes
    soak_policy = SoakPolicy(interpolator, rng)
    policy = PolicyStandIn(soak_policy.infer, soak_policy.latency, JOINTS, DT, context=context)
    injector = rclpy.create_node('soak_injector', context=context)
    bad_publisher = injector.create_publisher(JointTrajectory, '/policy/action_chunk', CHUNK_QOS)
    state_publisher = injector.create_publisher(JointState, '/joint_states', 10)
    executor = SingleThreadedExecutor(context=context)
    for node in nodes + [policy, injector]:
        executor.add_node(node)

    # Every command is checked as it is produced (no per-sample storage: memory stays flat).
    stats = {'ticks': 0, 'max_position_residual': 0.0, 'max_velocity_residual': 0.0,
             'max_accel_step': 0.0, 'jumps': 0, 'high_jerk_ticks': 0}
    tracking = []          # (elapsed_s, |q - policy motion|) once a second
    rates = []             # ticks per minute
    previous = {}
    jump_events = []
    t_start_ros = smoother.get_clock().now().nanoseconds * 1e-9
    original_tick = interpolator._tick

    def checked_tick(now):
        original_tick(now)
        command = interpolator.last_command
        if command is None or command is previous.get('command'):
            return
        t, q, qd, qdd = command
        last = previous.get('command')
        previous['command'] = command
        stats['ticks'] += 1
        if last is None:
            return
        step = t - last[0]
        position_residual = float(np.max(np.abs(q - last[1] - 0.5 * (qd + last[2]) * step)))
        velocity_residual = float(np.max(np.abs(qd - last[2] - 0.5 * (qdd + last[3]) * step)))
        accel_step = float(np.max(np.abs(qdd - last[3])))
        stats['max_position_residual'] = max(stats['max_position_residual'], position_residual)
        stats['max_velocity_residual'] = max(stats['max_velocity_residual'], velocity_residual)
        stats['max_accel_step'] = max(stats['max_accel_step'], accel_step)
        switches = interpolator.follower.num_switches
        if switches != previous.get('switches'):
            previous['switches'], previous['switch_t'] = switches, t
        jump = (position_residual > MAX_POSITION_RESIDUAL_RAD
                or velocity_residual > MAX_VELOCITY_RESIDUAL_RAD_S)
        stats['jumps'] += int(jump)
        stats['high_jerk_ticks'] += int(accel_step > MAX_ACCEL_STEP_RAD_S2)
        if jump or accel_step > MAX_ACCEL_STEP_RAD_S2:
            if len(jump_events) < 40:
                jump_events.append({'t': round(t - t_start_ros, 4),
                                    'since_switch_s': round(t - previous['switch_t'], 4),
                                    'state': smoother.last_state,
                                    'position_residual': position_residual,
                                    'velocity_residual': velocity_residual,
                                    'accel_step': accel_step})

    interpolator._tick = checked_tick
    kinds = ['non_finite', 'missing_joint', 'duplicate_names', 'future_stamp', 'stale', 'jump',
             'wrong_dt', 'too_short']
    injected = {k: 0 for k in kinds}
    memory = []
    start = time.monotonic()
    end = start + args.minutes * 60.0
    next_fault = start + 2.0
    next_sample = start
    next_memory = start
    minute_ticks = 0
    print(f'soak: {args.minutes:.1f} min, pid {os.getpid()}', flush=True)
    try:
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.005)
            now_wall = time.monotonic()
            now_ros = smoother.get_clock().now().nanoseconds * 1e-9
            if not smoother.timeline.started:
                state_publisher.publish(JointState(name=JOINTS, position=truth(now_ros).tolist()))
            # A silent policy for 4 s every minute (the arm must stop smoothly and resume).
            elapsed = now_wall - start
            policy.enabled = not (elapsed % 60.0 > 50.0 and elapsed % 60.0 < 54.0)
            if now_wall >= next_fault:
                kind = kinds[int(rng.integers(len(kinds)))]
                bad_publisher.publish(bad_chunk(kind, now_ros, rng))
                injected[kind] += 1
                next_fault = now_wall + float(rng.uniform(1.0, 3.0))
            if now_wall >= next_sample:
                command = interpolator.last_command
                if command is not None and policy.enabled and elapsed % 60.0 < 50.0:
                    motion = truth(command[0]) + soak_policy.offset
                    tracking.append((elapsed, float(np.max(np.abs(command[1] - motion)))))
                next_sample = now_wall + 1.0
            if now_wall >= next_memory:
                memory.append((elapsed, rss_mib()))
                rates.append((elapsed, stats['ticks'] - minute_ticks))
                minute_ticks = stats['ticks']
                next_memory = now_wall + 10.0
    finally:
        duration = time.monotonic() - start
        summary = interpolator.statistics.summary()
        for node in nodes + [policy, injector]:
            node.destroy_node()
        rclpy.try_shutdown(context=context)

    memory_arr = np.array(memory)
    slope = (float(np.polyfit(memory_arr[:, 0] / 60.0, memory_arr[:, 1], 1)[0])
             if len(memory_arr) > 2 else 0.0)
    track = np.array(tracking)
    first = track[track[:, 0] < 120.0, 1] if track.size else np.array([])
    last = track[track[:, 0] > track[-1, 0] - 120.0, 1] if track.size else np.array([])
    result = {
        'minutes': duration / 60.0,
        'ticks': stats['ticks'],
        'achieved_rate_hz': stats['ticks'] / duration,
        'interpolator_last_window': summary,
        'max_position_residual_rad': stats['max_position_residual'],
        'max_velocity_residual_rad_s': stats['max_velocity_residual'],
        'max_accel_step_rad_s2': stats['max_accel_step'],
        'jumps': stats['jumps'],
        'high_jerk_ticks': stats['high_jerk_ticks'],
        'tracking_error_first_2min_p50_rad': float(np.median(first)) if first.size else None,
        'tracking_error_last_2min_p50_rad': float(np.median(last)) if last.size else None,
        'rss_start_mib': float(memory_arr[0, 1]), 'rss_end_mib': float(memory_arr[-1, 1]),
        'rss_max_mib': float(memory_arr[:, 1].max()), 'rss_slope_mib_per_min': slope,
        'chunks_accepted': smoother.accepted, 'requests': smoother.requests_sent,
        'receiver_rejects': dict(receiver.rejects.counts),
        'smoother_rejects': dict(smoother.rejects.counts),
        'injected': injected, 'starvation_events': smoother.timeline.starvation_events,
        'qp_fallbacks': smoother.qp_fallbacks, 'startup_ramps': smoother.ramps,
        'jump_events': jump_events,
        'rss_series_mib': [(round(t, 1), round(m, 2)) for t, m in memory],
    }
    print(json.dumps(result, indent=2))
    if args.out:
        with open(args.out, 'w', encoding='utf-8') as stream:
            json.dump(result, stream, indent=2)
    return 0 if stats['jumps'] == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
