#!/usr/bin/env python3
"""
Runtime benchmark: the real nodes in wall-clock time, in both deployment layouts.

Layouts, each run for every scenario in one invocation (side by side):
  one       one process hosts the chain exactly like the ``smoother`` executable (one
            executor (--executors) for receiver + smoother + the interpolator's timer, spun
            at SCHED_FIFO executor_priority; the interpolator's own real-time loop thread;
            plans handed over in-process)
  split     receiver + smoother in one process (``make_chain(with_interpolator=False)``, the
            receiver still hands chunks to the smoother in-process; executor at
            executor_priority), the interpolator in its own process exactly like the
            ``interpolator`` executable: its 400 Hz loop shares no GIL with the QP (its
            executor thread at SCHED_FIFO below the loop, as the executable sets it)
  split-plain  split with both executor threads at normal priority (only the 400 Hz loop
            real-time), for comparison
A further process plays the policy (answers chunk requests after a latency) and the arm's
joint state, so its work does not share the chain's GIL.

Scenarios, each ``--seconds`` long:
  idle      the interpolator streams a hold plan, no chunks
  stream    a policy answers requests (0.1 s latency; a new chunk every 25 steps)
  heavy     a policy answers a request every action step (30 chunks/s, 30x the normal load)
  inputs1k  stream in sim time, with /clock and /joint_states at 1 kHz (a simulator's clock,
            joint_state_broadcaster at a 1 kHz controller rate); the chain runs on
            use_sim_time, so the 400 Hz ticks follow /clock (the interpolator's loop
            thread, woken by the /clock callback of the executor thread). Opt-in
            (--scenarios stream,inputs1k --layouts one); targets against the stream row:
            executor CPU <= 25 %, chunk -> plan p99 within 1.2x, and the 400 Hz period kept as
            far as sim time allows: a tick runs at the first /clock at or after its due time,
            so its periods are whole /clock periods (2 and 3 ms at 1 kHz) and cannot equal the
            stream row's. Kept means: ticks per sim second within 0.5 % of 400 (the rate
            target), and period p99 on the steady clock within one /clock period of the stream
            row's p99 (the executor adds no delay beyond the clock's granularity). The
            period on the ROS clock is reported too.

Reported per scenario and layout: executor thread CPU, interpolator achieved rate, period
p50/p99/max (on the ROS clock in sim time; on the steady clock as well), ticks per second of
the ROS clock (sim seconds in sim time), ticks with
a gap > 5 ms (and > 3 ms), CPU per tick (thread time); chunk -> plan published (receiver
callback entry to the return of the smoother's plan publish(), in the smoother's process),
its stages (decode + validation, timeline incl. QP, plan message, publish), and chunk -> plan
at the interpolator (handed over in-process before the publish in the one-process chain;
received and decoded by its /lipo/plan subscription in the split layout: CLOCK_MONOTONIC is
shared between the processes). Alongside every run a reference process runs a bare Python
loop on the interpolator's schedule (SCHED_FIFO, absolute 2.5 ms deadlines, nothing else):
its gaps in the same seconds are the machine's floor. Targets: period p99 <= 2.75 ms, rate
within 0.5 %, no gap > 5 ms, chunk -> plan published p99 <= 2 ms.

  python benchmarks/bench_runtime.py [--seconds 60] [--quick] [--layouts one,split]
                                     [--out results.json]
"""

import argparse
import json
import os
import platform
import struct
import subprocess
import sys
import time

import numpy as np

# This checkout's lipo_ros, not an installed one (as bench_qp.py does): run as a script,
# sys.path[0] is benchmarks/, and the venv's lipo_ros may be another worktree's.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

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


def run_policy(latency_s, duration_s, input_rate_hz=20.0, publish_clock=False,
               measure_from=None, measure_until=None, out_path=None):
    """
    Child process: publish the arm's joint state and answer chunk requests.

    ``publish_clock``: also publish /clock (the wall time, as a simulator running in real
    time) at ``input_rate_hz``, the rate of the joint states too. ``out_path``: write the
    joint-state rate reached between ``measure_from`` and ``measure_until`` (monotonic)
    there. Above 100 Hz /clock and the joint states each come from a thread of their own on
    absolute deadlines at SCHED_FIFO INPUT_PRIORITY, as a simulator's clock does: from this
    process's executor timer they reached 860-970 of 1000 Hz on the loaded machine, and the
    400 Hz ticks, which follow /clock, inherited its gaps.
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from lipo_ros.nodes.simulation import PolicyStandIn

    rclpy.init()
    rng = np.random.default_rng(0)

    def infer(t_obs):
        return motion(t_obs + DT * np.arange(50)) + rng.uniform(-0.01, 0.01, len(JOINTS))

    policy = PolicyStandIn(infer, latency_s, JOINTS, DT) if latency_s >= 0 else None
    state_node = rclpy.create_node('bench_joint_state')
    publisher = state_node.create_publisher(JointState, '/joint_states', 10)
    clock_publisher = state_node.create_publisher(Clock, '/clock', 10) if publish_clock else None
    state = JointState(name=JOINTS)
    clock = Clock()
    published = [0]
    in_window = [0]

    def publish_clock_message():
        now_ns = time.time_ns()
        clock.clock.sec, clock.clock.nanosec = divmod(now_ns, 10**9)
        clock_publisher.publish(clock)

    def publish_state():
        published[0] += 1
        if measure_from is not None and measure_from <= time.monotonic() < measure_until:
            in_window[0] += 1
        now_ns = time.time_ns()
        state.header.stamp.sec, state.header.stamp.nanosec = divmod(now_ns, 10**9)
        state.position = motion(now_ns * 1e-9).tolist()
        publisher.publish(state)

    def publish_both():
        if clock_publisher is not None:
            publish_clock_message()
        publish_state()

    inputs_threads = []
    if input_rate_hz > 100:
        import threading

        from lipo_ros.realtime import set_fifo_priority, sleep_until_next_tick

        sys.setswitchinterval(0.00005)   # the policy's callbacks must not hold the GIL 5 ms
        period = 1.0 / input_rate_hz

        def publish_inputs(publish, phase_s):
            set_fifo_priority(INPUT_PRIORITY)
            deadline = started + phase_s
            while deadline < started + duration_s:
                deadline = sleep_until_next_tick(deadline, period)
                publish()

        # Two sources, as in a simulation (the simulator's clock, ros2_control's
        # joint_state_broadcaster), not in step: half a period apart, so each message wakes
        # the chain's executor on its own (the case that costs it most).
        inputs_threads.append(threading.Thread(target=publish_inputs, daemon=True,
                                               args=(publish_state, 0.0)))
        if clock_publisher is not None:
            inputs_threads.append(threading.Thread(target=publish_inputs, daemon=True,
                                                   args=(publish_clock_message, 0.5 * period)))
    else:
        state_node.create_timer(1.0 / input_rate_hz, publish_both)
    executor = SingleThreadedExecutor()
    executor.add_node(state_node)
    if policy is not None:
        executor.add_node(policy)
    started = time.monotonic()
    deadline = started + duration_s
    for thread in inputs_threads:
        thread.start()
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.01)
    for thread in inputs_threads:
        thread.join()
    if publish_clock or input_rate_hz > 100:   # can this process keep the rate it was given?
        print(f'input publisher: {published[0] / (time.monotonic() - started):.0f} Hz '
              f'of {input_rate_hz:.0f} Hz', flush=True)
    if out_path:
        with open(out_path, 'w', encoding='utf-8') as stream:
            json.dump({'input_rate_reached_hz': in_window[0] / (measure_until - measure_from)},
                      stream)
    for node in [state_node] + ([policy] if policy else []):
        node.destroy_node()
    rclpy.try_shutdown()


WARMUP_S = 3.0
# SCHED_FIFO priority of the high-rate input publisher: below the 400 Hz loop's and the
# reference loop's 50, above the chain's executor (20).
INPUT_PRIORITY = 30
IDLE_BEFORE_CHUNK_S = 0.05   # path_floor's idle variant (see there)
STAGES = ('decode', 'handover', 'timeline', 'qp', 'encode', 'publish', 'other')
STARTUP_S = 2.0   # a child process needs about 1 s to import rclpy and the nodes


def steal_seconds():
    """
    Return the CPU time the hypervisor took from this VM so far (all CPUs, /proc/stat), in s.

    Steal is time a vCPU wanted to run and the host ran something else: no scheduling in the
    guest, SCHED_FIFO included, can win it back.
    """
    try:
        with open('/proc/stat', encoding='utf-8') as stream:
            fields = stream.readline().split()
        return int(fields[8]) / os.sysconf('SC_CLK_TCK')
    except (OSError, IndexError, ValueError):
        return float('nan')


def header_stamp_s(msg):
    """Return header.stamp of a JointTrajectory, message or serialized (raw subscription)."""
    if isinstance(msg, bytes):
        sec, nanosec = struct.unpack_from('<iI', msg, 4)
        return sec + nanosec * 1e-9
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def percentile_ms(values, q):
    """Return the q-th percentile of seconds in ms, or None without values."""
    return float(np.percentile(values, q) * 1e3) if len(values) else None


def steady_tick_statistics(window):
    """
    Return the interpolator's TickStatistics that also keeps each tick's steady-clock time.

    Under sim time the node records its periods on the ROS clock (/clock); the steady ones
    say how late the executor ran the ticks in real time. ``behind_clock``: under sim time,
    the system time at each tick minus its ROS time: the benchmark's /clock carries the
    system time at its publication, so that is how long after the simulator's clock the tick
    ran (transport + the executor's delay).
    """
    from lipo_ros.nodes.interpolator import TickStatistics

    class SteadyTickStatistics(TickStatistics):
        def __init__(self):
            super().__init__(window=window)
            self.steady = []
            self.behind_clock = []

        def record(self, wall_s, cpu_s):
            super().record(wall_s, cpu_s)
            self.steady.append(time.monotonic())
            self.behind_clock.append(time.time() - wall_s)

    return SteadyTickStatistics()


def tick_summary(statistics):
    """Return an interpolator's TickStatistics summary plus the benchmark's extra numbers."""
    # One snapshot of the periods for every period number: the 400 Hz loop keeps recording
    # while this runs, and the node's own gap counter (summary) may already include a tick
    # that the snapshot does not (seen once: 1 gap counted, max period 3.94 ms).
    periods = np.array(statistics.periods)
    stats = statistics.summary()
    if periods.size == 0:
        return stats
    stats.update({'rate_hz': float(1.0 / np.mean(periods)),
                  'period_p50_ms': percentile_ms(periods, 50),
                  'period_p99_ms': percentile_ms(periods, 99),
                  'period_max_ms': float(np.max(periods) * 1e3),
                  'gaps_over_5ms': int(np.sum(periods > 0.005))})
    stats['period_p999_ms'] = percentile_ms(periods, 99.9)
    stats['gaps_over_3ms'] = int(np.sum(periods > 0.003))
    stats['rate_error_percent'] = abs(stats.get('rate_hz', 0.0) - 400.0) / 400.0 * 100.0
    steady = np.diff(np.array(getattr(statistics, 'steady', [])))
    if steady.size:
        stats.update({'steady_period_p50_ms': percentile_ms(steady, 50),
                      'steady_period_p99_ms': percentile_ms(steady, 99),
                      'steady_period_max_ms': float(np.max(steady) * 1e3),
                      'steady_gaps_over_5ms': int(np.sum(steady > 0.005))})
    behind = np.array(getattr(statistics, 'behind_clock', []))
    if behind.size and np.all(np.abs(behind) < 1.0):   # sim time (wall time: monotonic)
        stats.update({'behind_clock_p50_ms': percentile_ms(behind, 50),
                      'behind_clock_p99_ms': percentile_ms(behind, 99)})
    return stats


OUTPUT_MODES = ('jtc_point', 'jtc_window')


def output_overrides(mode):
    """Return the parameters of one output group with every joint in ``mode`` (jtc_point...)."""
    from rclpy.parameter import Parameter

    return [Parameter('output_groups', value=['arm']), Parameter('arm.joints', value=JOINTS),
            Parameter('arm.topic', value='/arm_controller/joint_trajectory'),
            Parameter('arm.mode', value=mode)]


def _sample_window_point_by_point(follower):
    """Return a sample_many that calls follower.sample per time (the earlier window path)."""
    def sample_many(times):
        rows = [follower.sample(float(t)) for t in times]
        return tuple(np.array(field) for field in zip(*rows))
    return sample_many


def tick_cost_alone(ticks=4000, block=200):
    """
    Measure the interpolator's tick alone (this process, no loop thread, no executor).

    Variants: jtc_point; jtc_window (absolute time base: grid points cached, one new point
    every 4th tick); jtc_window zero (the whole window sampled every tick with one
    follower.sample_many) and the same point by point (11 follower.sample calls per tick,
    the previous code), each an Interpolator node
    on sim time whose ``_tick`` is called at 400 Hz times over a moving plan; the variants
    take turns in blocks of ``block`` ticks, so machine drift hits them alike. Reported: thread
    CPU per tick (mean, p50, p99; the node's own TickStatistics) and the bytes per message
    and per second at 400 Hz that each publishes (the real publisher, no subscriber).
    """
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.time import Time

    from lipo_ros.nodes.interpolator import Interpolator, TickStatistics

    context = rclpy.Context()
    rclpy.init(context=context)
    variants = {'jtc_point': 'jtc_point', 'jtc_window': 'absolute',
                'jtc_window zero': 'zero', 'jtc_window zero by point': 'zero'}
    nodes, sizes = {}, {}
    plan_t = np.arange(0.0, ticks / 400.0 + 2.0, DT)
    try:
        for label, mode in variants.items():
            node = Interpolator(subscribe_plans=False, context=context,
                                node_name=f'bench_tick_{len(nodes)}', parameter_overrides=[
                                    Parameter('use_sim_time', value=True),
                                    Parameter('realtime_thread', value=False),
                                    Parameter('joint_names', value=JOINTS)]
                                + output_overrides('jtc_point' if mode == 'jtc_point'
                                                   else 'jtc_window')
                                + ([Parameter('window_time_base', value=mode)]
                                   if mode != 'jtc_point' else []))
            if label.endswith('by point'):
                node.follower.sample_many = _sample_window_point_by_point(node.follower)
            node.submit_plan(0.0, DT, motion(plan_t))
            node.statistics = TickStatistics(window=ticks + 10)
            output = node.outputs[0]
            original = output.publisher.publish

            def publish(message, original=original, label=label):
                sizes[label] = len(message)
                original(message)

            output.publisher.publish = publish
            nodes[label] = node
        for start in range(0, ticks, block):
            for node in nodes.values():
                for tick in range(start, min(start + block, ticks)):
                    node._tick(Time(nanoseconds=int(0.5e9 + tick * 2.5e6)))
        results = {}
        for label, node in nodes.items():
            cpu = np.array(node.statistics.cpu)
            results[label] = {'cpu_per_tick_mean_us': float(np.mean(cpu) * 1e6),
                              'cpu_per_tick_p50_us': float(np.percentile(cpu, 50) * 1e6),
                              'cpu_per_tick_p99_us': float(np.percentile(cpu, 99) * 1e6),
                              'bytes_per_message': sizes[label],
                              'bytes_per_s_at_400hz': sizes[label] * 400}
        return results
    finally:
        for node in nodes.values():
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def wait_until(executor, monotonic_s):
    """Spin ``executor`` until the monotonic clock reaches ``monotonic_s`` (as spin_node_main)."""
    from lipo_ros.nodes.common import spin_for, SPIN_TIMEOUT_S

    while time.monotonic() < monotonic_s:
        spin_for(executor, min(SPIN_TIMEOUT_S, monotonic_s - time.monotonic()))


def plan_receipt_recorder(interpolator):
    """
    Record (plan start s, perf_counter) whenever a plan reaches the interpolator.

    That is Interpolator.submit_plan: called by its /lipo/plan callback after decoding (its
    own process), or by the smoother before it publishes (the one-process chain).
    """
    receipts = []
    original = interpolator.submit_plan

    def submit_plan(start_s, dt, positions):
        receipts.append((start_s, time.perf_counter()))
        original(start_s, dt, positions)

    interpolator.submit_plan = submit_plan
    return receipts


def run_interpolator(measure_from, measure_until, out_path, plain_executor=False,
                     output_mode='jtc_point'):
    """Child process (split layout): the ``interpolator`` executable's node, measured."""
    import rclpy
    from rclpy.parameter import Parameter

    from lipo_ros.nodes.common import (freeze_startup_objects, make_executor, spin_for,
                                       SPIN_TIMEOUT_S)
    from lipo_ros.nodes.interpolator import Interpolator

    rclpy.init()
    interpolator = Interpolator(parameter_overrides=[Parameter('joint_names', value=JOINTS)]
                                + output_overrides(output_mode))
    if not plain_executor:
        interpolator.prioritise_executor_thread()   # as the interpolator executable does
    receipts = plan_receipt_recorder(interpolator)
    executor = make_executor([interpolator])   # as spin_node_main chooses it
    executor.add_node(interpolator)
    freeze_startup_objects()   # as spin_node_main does
    deadline = measure_from
    while time.monotonic() < deadline:
        spin_for(executor, min(SPIN_TIMEOUT_S, deadline - time.monotonic()))
    interpolator.statistics = steady_tick_statistics(
        int((measure_until - measure_from) * 480) + 1000)
    cpu_start = time.process_time()
    receipts.clear()
    while time.monotonic() < measure_until:   # spun like spin_node_main
        spin_for(executor, min(SPIN_TIMEOUT_S, measure_until - time.monotonic()))
    stats = tick_summary(interpolator.statistics)
    stats['process_cpu_percent'] = ((time.process_time() - cpu_start)
                                    / (measure_until - measure_from) * 100.0)
    stats['plan_receipts'] = list(receipts)
    interpolator.destroy_node()
    rclpy.try_shutdown()
    with open(out_path, 'w', encoding='utf-8') as stream:
        json.dump(stats, stream)


def run_reference_loop(measure_from, measure_until, out_path, priority=50):
    """
    Child process: the machine's floor for the interpolator's timing, measured alongside it.

    A bare Python loop with the interpolator's schedule (SCHED_FIFO at the same priority,
    absolute 2.5 ms deadlines, time.sleep) that does nothing else: no ROS, no other thread,
    no GIL contention. Its gaps are what the machine (VM, kernel, CPython's wake-up) does to
    any such loop in the same seconds; the interpolator's excess over it is the node's own.
    """
    from lipo_ros.realtime import set_fifo_priority, sleep_until_next_tick

    realtime = set_fifo_priority(priority) is None
    period = 0.0025
    while time.monotonic() < measure_from - period:
        time.sleep(0.05)
    starts = []
    deadline = time.monotonic()
    while deadline < measure_until:
        deadline = sleep_until_next_tick(deadline, period)
        starts.append(time.monotonic())
    periods = np.diff(starts)
    with open(out_path, 'w', encoding='utf-8') as stream:
        json.dump({'realtime': realtime,
                   'rate_hz': float(1.0 / np.mean(periods)),
                   'period_p99_ms': percentile_ms(periods, 99),
                   'period_max_ms': float(np.max(periods) * 1e3),
                   'gaps_over_5ms': int(np.sum(periods > 0.005)),
                   'gaps_over_3ms': int(np.sum(periods > 0.003))}, stream)


class ChunkPathProbe:
    """
    perf_counter stamps along the chunk -> plan path of one receiver + smoother pair.

    Stages: receiver callback entry, decode + validation (chunk_from_joint_trajectory),
    the hand-over to the smoother, Timeline.on_chunk (incl. the QP), PlanEncoder.encode,
    the plan publisher's publish(). Wraps the objects' methods; nothing in the nodes changes.
    """

    def __init__(self, receiver, smoother):
        """Wrap the receiver's and the smoother's path (see the class docstring)."""
        import lipo_ros.nodes.chunk_receiver as receiver_module

        self.records = []
        self._arrivals = {}
        self._current = None
        self._smoother = smoother
        original_decode = receiver_module.chunk_from_joint_trajectory

        def decode(msg, *args, **kwargs):
            started = time.perf_counter()
            result = original_decode(msg, *args, **kwargs)
            stamp = header_stamp_s(msg)
            entry = self._arrivals.get(stamp)
            if entry is not None:
                entry['decode'] = time.perf_counter() - started
                entry['decoded_at'] = time.perf_counter()
            return result

        receiver_module.chunk_from_joint_trajectory = decode
        self._restore = (receiver_module, original_decode)
        for subscription in receiver.subscriptions:
            if subscription.topic_name == receiver.resolve_topic_name(
                    receiver.parameters.value('chunk_topic')):
                original_receive = subscription.callback

                def on_trajectory(msg, original=original_receive):
                    arrival = time.perf_counter()
                    self._arrivals[header_stamp_s(msg)] = {'arrival': arrival}
                    original(msg)

                subscription.callback = on_trajectory
        self._wrap(smoother, '_process_pending', self._around_process)
        self._wrap(smoother.timeline, 'on_chunk', self._stage('timeline'))
        self._wrap(smoother._plan_encoder, 'encode', self._stage('encode'))
        self._wrap(smoother._plan_publisher, 'publish', self._stage('publish'))

    @staticmethod
    def _wrap(owner, name, make):
        setattr(owner, name, make(getattr(owner, name)))

    def _stage(self, name):
        def make(original):
            def wrapped(*args, **kwargs):
                started = time.perf_counter()
                result = original(*args, **kwargs)
                if self._current is not None:
                    self._current[name] = time.perf_counter() - started
                    if name == 'timeline':
                        smooth = result.smooth
                        self._current['qp'] = smooth.solve_time_s if smooth else 0.0
                        self._current['stamp'] = args[1].obs_time_s
                        self._current['plan_stamp'] = result.plan.start_time_s
                    elif name == 'publish':
                        self._current['published_at'] = time.perf_counter()
                return result
            return wrapped
        return make

    def _around_process(self, original):
        def wrapped(now_s):
            self._current = {'entered_at': time.perf_counter()}
            try:
                return original(now_s)
            finally:
                record, self._current = self._current, None
                self._finish(record)
        return wrapped

    def _finish(self, record):
        if 'published_at' not in record or 'stamp' not in record:
            return
        arrival = self._arrivals.pop(record['stamp'], None)
        if arrival is None or 'decoded_at' not in arrival:
            return
        record.update(decode=arrival['decode'],
                      handover=record['entered_at'] - arrival['decoded_at'],
                      total=record['published_at'] - arrival['arrival'],
                      arrival=arrival['arrival'])
        record['other'] = record['total'] - sum(record[stage] for stage in (
            'decode', 'handover', 'timeline', 'encode', 'publish'))
        self.records.append(record)
        # Chunks superseded before their QP never get a plan: forget them.
        for stamp in [s for s in self._arrivals if s < record['stamp']]:
            del self._arrivals[stamp]

    def clear(self):
        """Forget everything measured so far (end of the warm-up)."""
        self.records.clear()

    def close(self):
        """Undo the module-level patch."""
        module, original = self._restore
        module.chunk_from_joint_trajectory = original

    def summary(self, plan_receipts):
        """Return chunk -> plan percentiles, the stages' medians / p99 and receipt latency."""
        totals = [r['total'] for r in self.records]
        result = {
            'chunk_to_plan_p50_ms': percentile_ms(totals, 50),
            'chunk_to_plan_p99_ms': percentile_ms(totals, 99),
            'chunk_to_plan_max_ms': float(np.max(totals) * 1e3) if totals else None,
            'chunk_to_plan_samples': len(totals),
        }
        for stage in STAGES:
            values = [r[stage] for r in self.records if stage in r]
            result[f'stage_{stage}_p50_ms'] = percentile_ms(values, 50)
            result[f'stage_{stage}_p99_ms'] = percentile_ms(values, 99)
        by_stamp = {round(r['plan_stamp'], 6): r['arrival'] for r in self.records}
        received = [t - by_stamp[round(stamp, 6)] for stamp, t in plan_receipts
                    if round(stamp, 6) in by_stamp]
        result['chunk_to_interpolator_p50_ms'] = percentile_ms(received, 50)
        result['chunk_to_interpolator_p99_ms'] = percentile_ms(received, 99)
        result['chunk_to_interpolator_max_ms'] = (float(np.max(received) * 1e3) if received
                                                  else None)
        return result


def run_scenario(name, layout, seconds, latency_s, horizon_steps, qp_max_rounds=None,
                 input_rate_hz=20.0, sim_time=False, executor_kind='default',
                 output_mode='jtc_point'):
    """
    Run one layout for ``seconds`` against a policy process; return the measurements.

    ``executor_kind``: 'default' spins the chain's process with the executor its parameters
    select, as the executables do (common.make_executor); 'single' / 'events' force rclpy's
    SingleThreadedExecutor / EventsExecutor (rows '<layout> single' / '<layout> events').
    """
    plain_executor = layout == 'split-plain'
    if plain_executor:
        layout = 'split'

    import tempfile

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from lipo_ros.nodes.bringup import make_chain
    from lipo_ros.nodes.common import freeze_startup_objects, make_executor

    context = rclpy.Context()
    rclpy.init(context=context)
    overrides = [Parameter('joint_names', value=JOINTS),
                 Parameter('execution_horizon_steps', value=horizon_steps)]
    if layout == 'one':
        overrides += output_overrides(output_mode)
    if qp_max_rounds is not None:
        overrides.append(Parameter('qp_max_rounds', value=qp_max_rounds))
    if sim_time:
        overrides.append(Parameter('use_sim_time', value=True))
    nodes = make_chain(with_interpolator=(layout == 'one'), context=context,
                       parameter_overrides=overrides)
    receiver, smoother = nodes[0], nodes[1]
    interpolator = nodes[2] if layout == 'one' else None
    if executor_kind == 'events':
        from rclpy.experimental import EventsExecutor
        executor = EventsExecutor(context=context)
    elif executor_kind == 'single':
        executor = SingleThreadedExecutor(context=context)
    else:
        executor = make_executor(nodes, context=context)
    for node in nodes:
        executor.add_node(node)
    probe = ChunkPathProbe(receiver, smoother)
    receipts = plan_receipt_recorder(interpolator) if interpolator else []
    freeze_startup_objects()   # as the smoother executable does (nodes/common.py)

    measure_from = time.monotonic() + STARTUP_S + WARMUP_S
    measure_until = measure_from + seconds
    rate_path = tempfile.mktemp(prefix='lipo_bench_inputs_', suffix='.json')
    children = [subprocess.Popen([sys.executable, __file__, '--role', 'policy',
                                  '--latency', str(latency_s),
                                  '--input-rate', str(input_rate_hz),
                                  '--measure-from', repr(measure_from),
                                  '--measure-until', repr(measure_until),
                                  '--interpolator-out', rate_path]
                                 + (['--publish-clock'] if sim_time else [])
                                 + ['--seconds', str(measure_until + 1.0 - time.monotonic())])]
    reference_path = tempfile.mktemp(prefix='lipo_bench_reference_', suffix='.json')
    children.append(subprocess.Popen([sys.executable, __file__, '--role', 'reference',
                                      '--measure-from', repr(measure_from),
                                      '--measure-until', repr(measure_until),
                                      '--interpolator-out', reference_path]))
    out_path = None
    if layout == 'split':
        out_path = tempfile.mktemp(prefix='lipo_bench_interpolator_', suffix='.json')
        children.append(subprocess.Popen([sys.executable, __file__, '--role', 'interpolator',
                                          '--measure-from', repr(measure_from),
                                          '--measure-until', repr(measure_until),
                                          '--interpolator-out', out_path,
                                          '--output-mode', output_mode]
                                         + (['--plain-executor'] if plain_executor else [])))
    if not plain_executor:
        # As the smoother executable does; only now: children inherit a parent's scheduling.
        smoother.prioritise_executor_thread(
            below=interpolator.loop_priority if interpolator else None)
    try:
        # Warm-up: joint state, first chunks, discovery. Then measure from a clean slate.
        wait_until(executor, measure_from)
        if interpolator is not None:
            interpolator.statistics = steady_tick_statistics(int(seconds * 480) + 1000)
            ros_start_ns = interpolator.get_clock().now().nanoseconds
        probe.clear()
        receipts.clear()
        accepted_before = smoother.accepted
        cpu_start = time.process_time()
        executor_cpu_start = time.thread_time()   # this thread spins the executor
        steal_start = steal_seconds()
        wait_until(executor, measure_until)
        cpu_percent = (time.process_time() - cpu_start) / seconds * 100.0
        executor_cpu_percent = (time.thread_time() - executor_cpu_start) / seconds * 100.0
        steal_ms_per_s = (steal_seconds() - steal_start) / seconds * 1e3
        accepted = smoother.accepted - accepted_before
        if interpolator is not None:
            ros_s = (interpolator.get_clock().now().nanoseconds - ros_start_ns) * 1e-9
            stats = tick_summary(interpolator.statistics)
            stats['process_cpu_percent'] = cpu_percent
            stats['ros_seconds'] = ros_s
            stats['ticks_per_ros_s'] = (len(interpolator.statistics.steady) / ros_s
                                        if ros_s > 0 else None)
        else:
            # The interpolator process writes its numbers when its window ends.
            while children[-1].poll() is None:
                executor.spin_once(timeout_sec=0.01)
            with open(out_path, encoding='utf-8') as stream:
                stats = json.load(stream)
            os.unlink(out_path)
            stats['interpolator_process_cpu_percent'] = stats.pop('process_cpu_percent')
            stats['smoother_process_cpu_percent'] = cpu_percent
            receipts = stats.pop('plan_receipts')
        stats.update(probe.summary(receipts))
        children[0].wait(timeout=30)
        with open(rate_path, encoding='utf-8') as stream:
            stats.update(json.load(stream))
        os.unlink(rate_path)
        children[1].wait(timeout=30)
        with open(reference_path, encoding='utf-8') as stream:
            stats['reference_loop'] = json.load(stream)
        os.unlink(reference_path)
        diagnostics = smoother.diagnostics_values()
        stats.update({
            'scenario': name,
            'layout': ('split-plain' if plain_executor else layout) + (
                f' r{qp_max_rounds}' if qp_max_rounds is not None else '') + (
                f' {executor_kind}' if executor_kind != 'default' else '') + (
                ' window' if output_mode == 'jtc_window' else ''),
            'output_mode': output_mode,
            'seconds': seconds,
            'executor_cpu_percent': executor_cpu_percent,
            'executor': type(executor).__name__,
            'input_rate_hz': input_rate_hz,
            'sim_time': sim_time,
            'chunks_accepted': accepted,
            'qp_solve_p50_ms': diagnostics['solve_time_p50_ms'],
            'qp_solve_p99_ms': diagnostics['solve_time_p99_ms'],
            'rejects': dict(smoother.rejects.counts),
            'starvation_events': smoother.timeline.starvation_events,
            'load_average': os.getloadavg(),
            'steal_ms_per_s': steal_ms_per_s,
        })
        return stats
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))   # for the next scenario
        for child in children:
            child.wait(timeout=30)
        probe.close()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def path_floor(num_chunks=300, warmup=10, qp_max_rounds=None, idle_s=0.0):
    """
    Measure the chunk -> plan compute alone, in this process: no executor, 400 Hz loop, DDS.

    The scenarios' chunks (same motion and per-chunk bias, a chunk every 25 steps, 0.1 s
    latency) as the receiver gets them, serialized (its subscription is raw): decode +
    validation, Timeline.on_chunk (incl. the QP), PlanEncoder.encode (which writes the bytes
    publish() hands to DDS). The floor under chunk -> plan on this machine. ``idle_s``: sleep
    this long before each chunk. Back to back (0) the caches hold the path; a node gets a
    chunk after tens of ms of other work, and on this VM code and data not run for a few ms
    are gone (50 ms idle makes the same work 1.5-2x slower), so the idle floor is the one to
    compare the nodes with.
    """
    from rclpy.serialization import serialize_message

    from lipo_ros.conversions import (chunk_from_joint_trajectory, chunk_to_joint_trajectory,
                                      PlanEncoder)
    from lipo_ros.core.chunk import Chunk
    from lipo_ros.core.qp import HISTORY_STEPS
    from lipo_ros.core.timeline import Timeline
    from lipo_ros.nodes.common import freeze_startup_objects
    from lipo_ros.parameters import config_from_values

    values = {'joint_names': JOINTS}
    if qp_max_rounds is not None:
        values['qp_max_rounds'] = qp_max_rounds
    config = config_from_values(values)
    timeline = Timeline(config)
    timeline.reset(0.0, motion(0.0))
    encoder = PlanEncoder()
    rng = np.random.default_rng(0)
    freeze_startup_objects()
    stages = {name: [] for name in ('decode', 'timeline', 'qp', 'encode', 'total')}
    tick_s = 0.0
    for index in range(num_chunks + warmup):
        obs_s = index * 25 * DT + 0.005
        arrival_s = obs_s + 0.1
        while tick_s <= arrival_s:
            timeline.tick(tick_s)
            tick_s += DT
        actions = motion(obs_s + DT * np.arange(50)) + rng.uniform(-0.01, 0.01, len(JOINTS))
        msg = serialize_message(chunk_to_joint_trajectory(
            Chunk(positions=actions, obs_time_s=obs_s, dt_s=DT), JOINTS))
        if idle_s:
            time.sleep(idle_s)
        stamps = [time.perf_counter()]
        chunk = chunk_from_joint_trajectory(msg, config, arrival_s)[0]
        stamps.append(time.perf_counter())
        outcome = timeline.on_chunk(arrival_s, chunk, 0.0)
        stamps.append(time.perf_counter())
        plan = outcome.plan
        encoder.encode(plan.start_time_s, plan.dt_s, plan.samples, HISTORY_STEPS,
                       config.joint_names)
        stamps.append(time.perf_counter())
        if index < warmup:
            continue
        for name, value in zip(('decode', 'timeline', 'encode'), np.diff(stamps)):
            stages[name].append(value)
        stages['qp'].append(outcome.smooth.solve_time_s if outcome.smooth else 0.0)
        stages['total'].append(stamps[-1] - stamps[0])
    result = {'chunks': num_chunks, 'idle_s': idle_s, 'load_average': os.getloadavg()}
    for name, values in stages.items():
        result[f'{name}_p50_ms'] = percentile_ms(values, 50)
        result[f'{name}_p99_ms'] = percentile_ms(values, 99)
        result[f'{name}_max_ms'] = float(np.max(values) * 1e3)
    return result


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
        checks.append((f"chunk -> plan published p99 {result['chunk_to_plan_p99_ms']:.3f} ms "
                       '<= 2 ms', result['chunk_to_plan_p99_ms'] <= 2.0))
    return checks


def number(value, digits=2):
    """Format a number or '-' for None."""
    return '-' if value is None else f'{value:.{digits}f}'


def print_table(results):
    """Print both layouts of every scenario side by side."""
    print('\nscenario layout      rate Hz  period p50/p99/p99.9/max ms  >5ms >3ms  '
          'CPU/tick mean/p99 us  chunk->plan p50/p99/max ms  ->interp p50/p99 ms  chunks  '
          'reference loop max ms >5ms >3ms  steal ms/s  load  executor CPU %')
    for r in results:
        reference = r['reference_loop']
        print(f"{r['scenario']:<8} {r['layout']:<11} {number(r.get('rate_hz'))} "
              f"  {number(r.get('period_p50_ms'))}/{number(r.get('period_p99_ms'))}/"
              f"{number(r.get('period_p999_ms'))}/{number(r.get('period_max_ms'))}"
              f"  {r.get('gaps_over_5ms'):>4} {r.get('gaps_over_3ms'):>4}"
              f"  {number(r.get('cpu_per_tick_mean_us'), 0):>6} / "
              f"{number(r.get('cpu_per_tick_p99_us'), 0):<6}"
              f"  {number(r['chunk_to_plan_p50_ms'])}/{number(r['chunk_to_plan_p99_ms'])}/"
              f"{number(r['chunk_to_plan_max_ms'])}"
              f"  {number(r['chunk_to_interpolator_p50_ms'])}/"
              f"{number(r['chunk_to_interpolator_p99_ms'])}  {r['chunks_accepted']:>6}  "
              f"{number(reference['period_max_ms'])} "
              f"{reference['gaps_over_5ms']:>4} {reference['gaps_over_3ms']:>4}"
              f"  {number(r['steal_ms_per_s'], 1)}  {number(r['load_average'][0])}"
              f"  {number(r['executor_cpu_percent'], 1)}")
    print('\nchunk -> plan stages p50 / p99 ms (decode = receiver decode + validation, '
          'handover = receiver -> smoother, timeline incl. qp, encode = plan message, '
          'publish = publish() of the plan, other = the rest of the callbacks)')
    for r in results:
        if r['chunk_to_plan_p50_ms'] is None:
            continue
        stages = '  '.join(
            f"{stage} {number(r[f'stage_{stage}_p50_ms'])}/{number(r[f'stage_{stage}_p99_ms'])}"
            for stage in STAGES)
        print(f"{r['scenario']:<8} {r['layout']:<11} {stages}")


def print_window_cost(results):
    """Print each window-mode row against the point-mode row of its scenario and layout."""
    pairs = []
    for window in (r for r in results if r.get('output_mode') == 'jtc_window'):
        layout = window['layout'][:-len(' window')]
        point = [r for r in results if r['scenario'] == window['scenario']
                 and r['layout'] == layout]
        if point:
            pairs.append((point[0], window))
    if not pairs:
        return
    print('\nwindow vs point mode, same run (window / point): CPU per tick mean, period p99, '
          'chunk -> plan p99')
    for point, window in pairs:
        cells = []
        for key in ('cpu_per_tick_mean_us', 'period_p99_ms', 'chunk_to_plan_p99_ms'):
            a, b = window.get(key), point.get(key)
            cells.append(f'{number(a)} / {number(b)} = {number(a / b if a and b else None)}')
        print(f"  {point['scenario']:<8} {point['layout']:<11} " + '   '.join(cells))


def input_rate_checks(row, quiet):
    """
    Return issue 15's targets for an inputs1k row against its layout's stream row.

    (text, met) pairs: executor CPU <= 25 %; chunk -> plan p99 <= 1.2x the stream row's;
    the 400 Hz period as far as sim time allows it (module docstring): ticks per sim second
    within 0.5 % of 400, and period p99 on the steady clock <= the stream row's + one /clock
    period. ``quiet`` None: the CPU target only.
    """
    checks = [(f"executor CPU {row['executor_cpu_percent']:.1f} % <= 25 %",
               row['executor_cpu_percent'] <= 25.0)]
    if quiet is None:
        return checks
    if row['chunk_to_plan_p99_ms'] and quiet['chunk_to_plan_p99_ms']:
        ratio = row['chunk_to_plan_p99_ms'] / quiet['chunk_to_plan_p99_ms']
        checks.append((f"chunk -> plan p99 {row['chunk_to_plan_p99_ms']:.3f} ms = {ratio:.2f}x "
                       f"the stream row ({quiet['chunk_to_plan_p99_ms']:.3f} ms) <= 1.2x",
                       ratio <= 1.2))
    ticks = row.get('ticks_per_ros_s')
    if ticks is not None:
        error = abs(ticks - 400.0) / 400.0 * 100.0
        checks.append((f'ticks per sim second {ticks:.1f} within 0.5 % of 400 ({error:.2f} %; '
                       f"inputs reached {row.get('input_rate_reached_hz', float('nan')):.0f} "
                       f"of {row['input_rate_hz']:.0f} Hz)", error <= 0.5))
    steady, reference = row.get('steady_period_p99_ms'), quiet.get('period_p99_ms')
    if steady is not None and reference is not None:
        limit = reference + 1e3 / row['input_rate_hz']
        checks.append((f'period p99 {steady:.3f} ms on the steady clock <= the stream row '
                       f'p99 {reference:.3f} ms + one /clock period = {limit:.3f} ms (on the ROS '
                       f"clock {row.get('period_p99_ms', float('nan')):.3f} ms; ticks ran "
                       f"{row.get('behind_clock_p50_ms', float('nan')):.2f} / "
                       f"{row.get('behind_clock_p99_ms', float('nan')):.2f} ms p50 / p99 after "
                       'the /clock stamp)', steady <= limit))
    return checks


def print_input_rate_checks(results):
    """Compare each inputs1k row with the stream row of its layout (issue 15's targets)."""
    quiet = {r['layout']: r for r in results if r['scenario'] == 'stream'}
    for r in results:
        if r['scenario'] != 'inputs1k':
            continue
        print(f"\ninputs1k / {r['layout']}: /clock and /joint_states at "
              f"{r['input_rate_hz']:.0f} Hz, executor CPU {r['executor_cpu_percent']:.1f} %")
        for text, met in input_rate_checks(r, quiet.get(r['layout'])):
            print(f"  {'met   ' if met else 'MISSED'} {text}")


def main(argv=None):
    """Run the scenarios and print (and optionally write) the results."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--seconds', type=float, default=60.0)
    parser.add_argument('--quick', action='store_true', help='5 s per scenario (CI smoke)')
    parser.add_argument('--layouts', default=None,
                        help='comma-separated: one (the smoother executable), split, '
                        'split-plain (split, both executor threads at normal priority); '
                        'default all three, --quick: one,split')
    parser.add_argument('--scenarios', default='idle,stream,heavy')
    parser.add_argument('--qp-max-rounds', default=None,
                        help='comma-separated qp_max_rounds values, each run for every layout '
                        '(rows "<layout> r<N>"); default: the configured value only')
    parser.add_argument('--executors', default='default',
                        help="comma-separated executors for the chain's process, each run for "
                        'every layout and scenario: default (what the parameters select, as '
                        'the executables), single (SingleThreadedExecutor), events '
                        '(rclpy.experimental.EventsExecutor); rows "<layout> single" / '
                        '"<layout> events"')
    parser.add_argument('--events-executor', action='store_true',
                        help='same as --executors events')
    parser.add_argument('--out', help='write results JSON here')
    parser.add_argument('--role', default='bench', help=argparse.SUPPRESS)
    parser.add_argument('--latency', type=float, default=0.1, help=argparse.SUPPRESS)
    parser.add_argument('--measure-from', type=float, help=argparse.SUPPRESS)
    parser.add_argument('--measure-until', type=float, help=argparse.SUPPRESS)
    parser.add_argument('--interpolator-out', help=argparse.SUPPRESS)
    parser.add_argument('--plain-executor', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--input-rate', type=float, default=20.0, help=argparse.SUPPRESS)
    parser.add_argument('--publish-clock', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--output-mode', default='jtc_point', help=argparse.SUPPRESS)
    parser.add_argument('--window-scenarios', default=None,
                        help='comma-separated scenarios also run with the output in '
                        "jtc_window mode (rows '<layout> window'); default stream, "
                        "'none' for none")
    args = parser.parse_args(argv)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if args.role == 'policy':
        run_policy(args.latency, args.seconds, args.input_rate, args.publish_clock,
                   args.measure_from, args.measure_until, args.interpolator_out)
        return 0
    if args.role == 'interpolator':
        run_interpolator(args.measure_from, args.measure_until, args.interpolator_out,
                         args.plain_executor, args.output_mode)
        return 0
    if args.role == 'reference':
        run_reference_loop(args.measure_from, args.measure_until, args.interpolator_out)
        return 0
    if 'ROS_DOMAIN_ID' not in os.environ:
        os.environ['ROS_DOMAIN_ID'] = str(60 + os.getpid() % 40)
    seconds = 5.0 if args.quick else args.seconds
    layouts = (args.layouts or ('one,split' if args.quick else 'one,split,split-plain')).split(',')
    unknown = set(layouts) - {'one', 'split', 'split-plain'}
    if unknown:
        parser.error(f'unknown layouts {sorted(unknown)}')
    executor_kinds = ['events'] if args.events_executor else args.executors.split(',')
    unknown = set(executor_kinds) - {'default', 'single', 'events'}
    if unknown:
        parser.error(f'unknown executors {sorted(unknown)}')
    try:
        qp_rounds = ([int(r) for r in args.qp_max_rounds.split(',')] if args.qp_max_rounds
                     else [None])
    except ValueError:
        parser.error(f'--qp-max-rounds: comma-separated integers, got {args.qp_max_rounds!r}')
    print(f'machine: {machine_description()}')
    print(f'load average before: {os.getloadavg()}')
    # latency, horizon, input rate (/joint_states and, in sim time, /clock), sim time
    scenarios = {'idle': (-1.0, 25, 20.0, False), 'stream': (0.1, 25, 20.0, False),
                 'heavy': (0.1, 1, 20.0, False), 'inputs1k': (0.1, 25, 1000.0, True)}
    window_scenarios = ('stream' if args.window_scenarios is None
                        else args.window_scenarios).split(',')
    results = []
    for name in args.scenarios.split(','):
        latency, horizon, input_rate, sim_time = scenarios[name]
        modes = OUTPUT_MODES if name in window_scenarios else OUTPUT_MODES[:1]
        for layout, rounds, mode, kind in [(la, r, m, k) for la in layouts for r in qp_rounds
                                           for m in modes for k in executor_kinds]:
            result = run_scenario(name, layout, seconds, latency, horizon, rounds,
                                  input_rate, sim_time, kind, mode)
            results.append(result)
            print(f"\n[{name} / {result['layout']}] {seconds:.0f} s, load average "
                  f"{result['load_average'][0]:.2f}")
            for text, met in verdicts(result):
                print(f"  {'met   ' if met else 'MISSED'} {text}")
    print_table(results)
    print_window_cost(results)
    print_input_rate_checks(results)
    tick_cost = tick_cost_alone(2000 if args.quick else 8000)
    print('\ntick alone (this process, sim time, the variants take turns in blocks of 200 '
          'ticks): CPU per tick mean / p50 / p99 us, bytes per message, bytes/s at 400 Hz')
    for label, cost in tick_cost.items():
        print(f"  {label:<26} {cost['cpu_per_tick_mean_us']:6.1f} / "
              f"{cost['cpu_per_tick_p50_us']:6.1f} / {cost['cpu_per_tick_p99_us']:6.1f}"
              f"  {cost['bytes_per_message']:6d}  {cost['bytes_per_s_at_400hz']:8d}")
    ratio = (tick_cost['jtc_window']['cpu_per_tick_mean_us']
             / tick_cost['jtc_point']['cpu_per_tick_mean_us'])
    print(f"  {'met   ' if ratio <= 1.5 else 'MISSED'} window / point CPU per tick "
          f'{ratio:.2f} <= 1.5')
    floors = {}
    for rounds, idle_s in [(r, i) for r in qp_rounds for i in (0.0, IDLE_BEFORE_CHUNK_S)]:
        floor = floors[rounds, idle_s] = path_floor(60 if args.quick else 300,
                                                    qp_max_rounds=rounds, idle_s=idle_s)
        label = f' (qp_max_rounds {rounds})' if rounds is not None else ''
        timing = (f'{idle_s * 1e3:.0f} ms idle before each chunk' if idle_s
                  else 'back to back')
        print(f'\nchunk -> plan compute alone{label}, {timing} (this process, no executor / '
              f"400 Hz loop / DDS; {floor['chunks']} chunks, load average "
              f"{floor['load_average'][0]:.2f}), p50 / p99 / max ms:")
        print('  ' + '  '.join(
            f"{name} {number(floor[f'{name}_p50_ms'])}/{number(floor[f'{name}_p99_ms'])}/"
            f"{number(floor[f'{name}_max_ms'])}"
            for name in ('decode', 'timeline', 'qp', 'encode', 'total')))
        met = floor['total_p99_ms'] <= 2.0
        print(f"  {'met   ' if met else 'MISSED'} compute alone p99 "
              f"{floor['total_p99_ms']:.3f} ms <= 2 ms (the floor under chunk -> plan published)")
    floor = floors[qp_rounds[0], IDLE_BEFORE_CHUNK_S]
    print(f'\nload average after: {os.getloadavg()}')
    if args.out:
        with open(args.out, 'w', encoding='utf-8') as stream:
            json.dump({'machine': machine_description(), 'results': results,
                       'tick_cost': tick_cost,
                       'path_floor': floor,
                       'path_floors': {f'r{r} idle {i}': v for (r, i), v in floors.items()}},
                      stream, indent=2)
        print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
