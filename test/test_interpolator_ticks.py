"""
The interpolator's 400 Hz ticks under sim time: one per period from the first /clock on.

Under rclpy's EventsExecutor the plain ROS-clock timer ticked at the first /clock steps of
the chain test at 100.0, 100.0025, 100.0025, 100.0075: two ticks at one sim time, then a
skipped period. The executor dispatched the timer twice for one expiry (nodes/common.py,
SimTimeTimer) when a /clock arrived while a timer callback was still queued: here the tick
and the 1 Hz diagnostics timer are both due at the first /clock and the executor runs only
one callback before the next /clock, as an executor lagging a simulator's clock does. Both
executors are run, whatever LIPO_TEST_EXECUTOR says.
"""

from lipo_ros.nodes.common import SimTimeTimer
from lipo_ros.nodes.interpolator import Interpolator
import numpy as np
import pytest
from rclpy.parameter import Parameter
from ros_helpers import EXECUTORS, ros_test_env, SimClock, spin_pending

TICK_NS = 2_500_000
START_NS = 100_000_000_000
JOINTS = ['j1', 'j2']


def start_interpolator(env):
    """Start an interpolator with a plan on sim time; return it, the clock, its tick times."""
    node = env.add_node(Interpolator(context=env.context, parameter_overrides=[
        Parameter('use_sim_time', value=True), Parameter('joint_names', value=JOINTS)]))
    ticks = []
    original = node._tick

    def tick(now):
        ticks.append(now.nanoseconds)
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


@pytest.mark.parametrize('executor', EXECUTORS)
def test_one_tick_per_period_from_the_first_clock_on(executor):
    with ros_test_env(executor=executor) as env:
        node, clock, ticks = start_interpolator(env)
        run(env, clock, 40, TICK_NS * 1e-9)
        assert_one_tick_per_period(ticks, 40)
        # /clock steps of one period: every tick at its due time, none twice.
        assert ticks[1:] == list(range(ticks[1], START_NS + 41 * TICK_NS, TICK_NS))
        assert node.last_command is not None


@pytest.mark.parametrize('executor', EXECUTORS)
def test_one_tick_per_period_with_a_1khz_clock(executor):
    # A simulator's /clock: 1 ms steps, two or three to a period. rcl's timer fires at the
    # first clock value at or past its due time: one tick per period, less than 1 ms late.
    with ros_test_env(executor=executor) as env:
        node, clock, ticks = start_interpolator(env)
        run(env, clock, 100, 0.001)
        assert_one_tick_per_period(ticks, 40)
        late_ns = [t - START_NS - ((t - START_NS) // TICK_NS) * TICK_NS for t in ticks]
        assert all(0 <= late < 1_000_000 for late in late_ns), late_ns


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
    # What the EventsExecutor does: rcl_timer_call on a timer not due yet (here 1 ms after a
    # tick), which moves its next call a period too far. SimTimeTimer skips that call and
    # puts the next call back on its due time.
    timer, calls, clock = _timer_1ms_after_a_tick(ros_env, 'early_call')
    timer.timer.handle.call_timer()                     # the early dispatch
    assert timer.timer.time_until_next_call() == TICK_NS + 1_500_000
    timer.timer.callback()
    assert calls == [START_NS] and timer.early_calls == 1
    assert timer.timer.time_until_next_call() == 1_500_000
    assert timer.timer.timer_period_ns == TICK_NS
    for _ in range(2):
        clock.advance(0.0005)
        spin_pending(ros_env.executor)
    assert calls == [START_NS]                          # 100.002: not due
    for step_s in (0.0005, 0.0025, 0.0025):
        clock.advance(step_s)
        spin_pending(ros_env.executor)
    assert calls == [START_NS + k * TICK_NS for k in range(4)]


@pytest.mark.xfail(strict=True, reason='open defect: SimTimeTimer re-arms once per tick')
def test_a_second_early_call_in_one_tick_also_keeps_the_grid(ros_env):
    # Review suspicion (code reading), confirmed: SimTimeTimer re-arms once per tick, but every
    # early rcl_timer_call moves the next call one period on, so a second early dispatch in
    # the same tick leaves the timer a period late (here 4.0 ms to the next call instead of
    # 1.5). It happens under the EventsExecutor: in test_interpolator_lead 140 of its 212
    # early calls were second ones in a tick (rcl's next call 5-7.5 ms away at the tick
    # time). A re-arm per early call keeps the grid but each reset is followed by another
    # early call there (7122 early calls instead of 212): not fixed yet.
    timer, calls, clock = _timer_1ms_after_a_tick(ros_env, 'early_calls')
    for count in (1, 2, 3):
        timer.timer.handle.call_timer()                 # an early dispatch
        timer.timer.callback()
        assert timer.early_calls == count
        assert timer.timer.time_until_next_call() == 1_500_000, count
        assert timer.timer.timer_period_ns == TICK_NS
    assert calls == [START_NS]
    for step_s in (0.0015, 0.0025, 0.0025):
        clock.advance(step_s)
        spin_pending(ros_env.executor)
    assert calls == [START_NS + k * TICK_NS for k in range(4)]
