"""
The interpolator's 400 Hz ticks under sim time: one per period from the first /clock on.

Under rclpy's EventsExecutor the plain ROS-clock timer ticked at the first /clock steps of
the chain test at 100.0, 100.0025, 100.0025, 100.0075: two ticks at one sim time, then a
skipped period. The executor dispatched the timer twice for one expiry (nodes/common.py,
SimTimeTimer) when a /clock arrived while a timer callback was still queued: here the tick
and the 1 Hz diagnostics timer are both due at the first /clock and the executor runs only
one callback before the next /clock, as an executor lagging a simulator's clock does. Both
executors are run, whatever LIPO_TEST_EXECUTOR says.

With ``realtime_thread`` (the default) the sim-time ticks run on the interpolator's loop
thread, woken by every /clock (so a chunk's QP on the executor thread no longer runs in their
place); SimClock.advance waits until that thread ran the ticks due. ``realtime_thread: false``
keeps them an executor timer (SimTimeTimer, which the smoother's step timer uses too).
"""

import threading

from lipo_ros.nodes.common import SimTimeTimer
from lipo_ros.nodes.interpolator import Interpolator, MAX_CATCH_UP_TICKS
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.time import Time
from ros_helpers import EXECUTORS, ros_test_env, SimClock, spin_pending
from rosgraph_msgs.msg import Clock

TICK_NS = 2_500_000
START_NS = 100_000_000_000
JOINTS = ['j1', 'j2']


def start_interpolator(env, realtime_thread=True, threads=None):
    """Start an interpolator with a plan on sim time; return it, the clock, its tick times."""
    node = env.add_node(Interpolator(context=env.context, parameter_overrides=[
        Parameter('use_sim_time', value=True), Parameter('joint_names', value=JOINTS),
        Parameter('realtime_thread', value=realtime_thread)]))
    ticks = []
    original = node._tick

    def tick(now):
        ticks.append(now.nanoseconds)
        if threads is not None:
            threads.add(threading.current_thread())
        original(now)

    node._tick = tick
    clock = SimClock(env, start_s=START_NS * 1e-9, followers=[node])
    node.submit_plan(clock.now_s, 1.0 / 30.0, np.zeros((60, len(JOINTS))))
    # The tick (due since sim time 0) and the diagnostics timer are both due now: run one
    # callback before the next /clock.
    env.executor.spin_once(timeout_sec=0.05)
    return node, clock, ticks


def run(env, clock, steps, step_s):
    for _ in range(steps):
        clock.advance(step_s)
        spin_pending(env.executor)


def assert_one_tick_per_period(ticks, last_period):
    periods = [(t - START_NS) // TICK_NS for t in ticks]
    # The first at the first /clock, or merged into the next period's tick if it ran after
    # that /clock (a late rcl timer skips what it missed); then every period exactly once.
    assert periods[0] in (0, 1), periods[:5]
    assert periods == list(range(periods[0], last_period + 1)), periods


@pytest.mark.parametrize('realtime_thread', [True, False])
@pytest.mark.parametrize('executor', EXECUTORS)
def test_one_tick_per_period_from_the_first_clock_on(executor, realtime_thread):
    with ros_test_env(executor=executor) as env:
        node, clock, ticks = start_interpolator(env, realtime_thread)
        run(env, clock, 40, TICK_NS * 1e-9)
        assert_one_tick_per_period(ticks, 40)
        # /clock steps of one period: every tick at its due time, none twice.
        assert ticks[1:] == list(range(ticks[1], START_NS + 41 * TICK_NS, TICK_NS))
        assert node.last_command is not None


@pytest.mark.parametrize('realtime_thread', [True, False])
@pytest.mark.parametrize('executor', EXECUTORS)
def test_one_tick_per_period_with_a_1khz_clock(executor, realtime_thread):
    # A simulator's /clock: 1 ms steps, two or three to a period. A tick runs at the first
    # clock value at or past its due time: one tick per period, less than 1 ms late.
    with ros_test_env(executor=executor) as env:
        node, clock, ticks = start_interpolator(env, realtime_thread)
        run(env, clock, 100, 0.001)
        assert_one_tick_per_period(ticks, 40)
        late_ns = [t - START_NS - ((t - START_NS) // TICK_NS) * TICK_NS for t in ticks]
        assert all(0 <= late < 1_000_000 for late in late_ns), late_ns


@pytest.mark.parametrize('executor', EXECUTORS)
def test_the_sim_time_ticks_run_on_the_loop_thread(executor):
    with ros_test_env(executor=executor) as env:
        threads = set()
        node, clock, ticks = start_interpolator(env, threads=threads)
        run(env, clock, 20, 0.001)
        assert node._sim_timer is None and node._thread.is_alive()
        assert threads == {node._thread}
        assert node.loop_priority == node.parameters.value('realtime_priority')


@pytest.mark.parametrize('executor', EXECUTORS)
def test_grid_times_a_clock_step_passed_over_are_ticked_at_their_own_times(executor):
    # /clock at 1 kHz, but now and then the executor thread takes one only after a few
    # milliseconds (a chunk's QP; the subscription keeps one message): the grid times passed
    # over run at their own time, before the tick at the new /clock, each once, in order.
    with ros_test_env(executor=executor) as env:
        node, clock, ticks = start_interpolator(env)
        clock_ns = {clock._now_ns}
        for step_ms in [1] * 10 + [4] + [1] * 5 + [5] + [1] * 5 + [9] + [1] * 6 + [3, 3, 3]:
            clock.advance(step_ms * 1e-3)
            spin_pending(env.executor)
            clock_ns.add(clock._now_ns)
        last_period = (clock._now_ns - START_NS) // TICK_NS
        assert_one_tick_per_period(ticks, last_period)
        assert ticks == sorted(ticks)
        assert node.catch_up_ticks >= 4
        # Each at a /clock time (the first at or after its grid time) or at its grid time.
        assert all(t in clock_ns or (t - START_NS) % TICK_NS == 0 for t in ticks), ticks


@pytest.mark.parametrize('executor', EXECUTORS)
def test_a_60hz_clock_gives_one_tick_per_clock(executor):
    # /clock slower than the tick rate (a simulator rendering at 60 Hz): one tick per /clock at
    # its time, no burst of the 6-7 grid times in between (commands in the past, all sent at
    # once): the command rate follows /clock (README).
    with ros_test_env(executor=executor) as env:
        node, clock, ticks = start_interpolator(env)
        times = []
        for _ in range(30):
            clock.advance(1.0 / 60.0)
            spin_pending(env.executor)
            times.append(clock._now_ns)
        assert ticks[-30:] == times
        assert node.catch_up_ticks == 0


@pytest.mark.parametrize('executor', EXECUTORS)
def test_a_long_stall_catches_up_a_bounded_number_of_grid_times(executor):
    with ros_test_env(executor=executor) as env:
        node, clock, ticks = start_interpolator(env)
        # A step below the jump threshold (0.3 s: 120 grid times) and two of a few periods.
        for steps in (120.3, MAX_CATCH_UP_TICKS + 0.6, MAX_CATCH_UP_TICKS - 1.5):
            run(env, clock, 10, 0.001)
            before, start_ns = len(ticks), clock._now_ns
            clock.advance(steps * TICK_NS * 1e-9)
            spin_pending(env.executor)
            # The grid times in (start, now]: all of them up to MAX_CATCH_UP_TICKS + 1.
            passed = (clock._now_ns - START_NS) // TICK_NS - (start_ns - START_NS) // TICK_NS
            assert passed >= MAX_CATCH_UP_TICKS - 2
            assert len(ticks) - before == min(passed, MAX_CATCH_UP_TICKS + 1)


@pytest.mark.parametrize('executor', EXECUTORS)
def test_after_a_clock_jump_back_the_ticks_follow_the_grid_of_the_new_time(executor):
    with ros_test_env(executor=executor) as env:
        node, clock, ticks = start_interpolator(env)
        run(env, clock, 20, 0.001)
        assert node.clock_jumps == 0
        before = len(ticks)
        restart_ns = START_NS - 1_000_000_000 + 1_300_000      # 1.3 ms after a grid time
        clock.set_time(restart_ns * 1e-9)
        spin_pending(env.executor)
        assert node.clock_jumps == 1 and len(ticks) == before   # next grid time not reached
        run(env, clock, 20, 0.001)
        new = ticks[before:]
        grid = [(t - restart_ns + 1_300_000) // TICK_NS for t in new]
        assert grid == list(range(1, len(new) + 1)), new
        assert node.last_command is not None


@pytest.mark.parametrize('executor', EXECUTORS)
def test_shutdown_stops_the_sim_time_loop_thread(executor):
    with ros_test_env(executor=executor) as env:
        node, clock, ticks = start_interpolator(env)
        run(env, clock, 5, 0.001)
        node.shutdown()
        assert not node._thread.is_alive()
        before = len(ticks)
        run(env, clock, 5, 0.001)
        assert len(ticks) == before


def _timer_1ms_after_a_tick(ros_env, name):
    """Return (SimTimeTimer, its calls, SimClock): it ticked at START_NS, /clock is 1 ms on."""
    node = ros_env.create_sim_time_node(name)
    calls = []
    timer = SimTimeTimer(node, TICK_NS * 1e-9, lambda now: calls.append(now.nanoseconds))
    clock = SimClock(ros_env, start_s=START_NS * 1e-9, followers=[node])
    spin_pending(ros_env.executor)
    assert calls == [START_NS]
    clock.advance(0.001)
    spin_pending(ros_env.executor)
    return timer, calls, clock


def test_an_early_call_between_due_times_runs_nothing_and_keeps_the_grid(ros_env):
    # What the EventsExecutor did to an rcl timer: a dispatch while it is not due (here 1 ms
    # after a tick). SimTimeTimer's callback finds no grid time due and runs nothing.
    timer, calls, clock = _timer_1ms_after_a_tick(ros_env, 'early_call')
    timer._on_due()                                   # the early dispatch
    assert calls == [START_NS] and timer.early_calls == 1
    for _ in range(2):
        clock.advance(0.0005)
        spin_pending(ros_env.executor)
    assert calls == [START_NS]                          # 100.002: not due
    for step_s in (0.0005, 0.0025, 0.0025):
        clock.advance(step_s)
        spin_pending(ros_env.executor)
    assert calls == [START_NS + k * TICK_NS for k in range(4)]


def test_a_second_early_call_in_one_tick_also_keeps_the_grid(ros_env):
    # The rcl-timer SimTimeTimer re-armed once per tick, and every early rcl_timer_call moved
    # its next call one period on: a second early dispatch in the same tick left the timer a
    # period late (4.0 ms to the next call instead of 1.5; under the EventsExecutor 140 of the
    # 212 early calls of test_interpolator_lead). Without an rcl timer no call moves the grid.
    timer, calls, clock = _timer_1ms_after_a_tick(ros_env, 'early_calls')
    for count in (1, 2, 3):
        timer._on_due()                               # an early dispatch
        assert timer.early_calls == count
    assert calls == [START_NS]
    for step_s in (0.0015, 0.0025, 0.0025):
        clock.advance(step_s)
        spin_pending(ros_env.executor)
    assert calls == [START_NS + k * TICK_NS for k in range(4)]


@pytest.mark.parametrize('executor', EXECUTORS)
def test_a_sim_time_timer_keeps_its_grid_with_clock_bursts_and_jumps(executor):
    # /clock in bursts (several values published before the executor runs: a lagging
    # executor, the EventsExecutor's case of a dispatch queued twice) and a jump back: one call
    # per grid time from the first on, each at the first clock value at or after it, none
    # twice; after the jump the grid of the new time.
    with ros_test_env(executor=executor) as env:
        node = env.create_sim_time_node('bursts')
        calls = []
        timer = SimTimeTimer(node, TICK_NS * 1e-9, lambda now: calls.append(now.nanoseconds))
        clock = SimClock(env, start_s=START_NS * 1e-9, followers=[node])
        spin_pending(env.executor)
        for burst in range(20):
            for _ in range(3):
                clock._publisher.publish(Clock(clock=Time(
                    nanoseconds=clock._now_ns + 500_000).to_msg()))
                clock._now_ns += 500_000
            clock.advance(0.001)
            spin_pending(env.executor)
        periods = [(t - START_NS) // TICK_NS for t in calls]
        assert periods == list(range(0, (clock._now_ns - START_NS) // TICK_NS + 1)), periods
        assert timer.early_calls == 0
        restart_ns = START_NS - 10**9 + 1_300_000
        clock.set_time(restart_ns * 1e-9)
        spin_pending(env.executor)
        before = len(calls)
        run(env, clock, 20, 0.001)
        grid = [(t - restart_ns + 1_300_000) // TICK_NS for t in calls[before:]]
        assert grid == list(range(1, len(grid) + 1)), calls[before:]
