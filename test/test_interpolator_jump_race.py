"""
A sim-time clock jump while the loop thread still runs the ticks of the /clock before it.

The jump callback (executor thread) holds the last command on the new time line; ticks of the
/clock before the jump that the loop thread runs after that (a catch-up after a /clock step
that passed over grid times, or a busy core) sampled the held follower at their old time: the
position stalled for one tick while the velocity read 1 rad/s (2.5 mm trapezoid residual,
444 rad/s^2 in the positions' second differences against a 20 rad/s^2 limit; review3 S1).
The loop thread is held at the first tick of that /clock until the jump callback ran, so the
interleaving is certain, without timing.
"""

import threading

from lipo_ros.nodes.interpolator import Interpolator
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.time import Time

PERIOD_S = 0.0025
VELOCITY, ACCELERATION = 2.0, 20.0
PLAN_DT = 1.0 / 30.0
START_NS = 100_000_000_000
JUMP_NS = 1_000_000_000


def sim_interpolator(ros_env, rate_hz=400.0, lead_s=None):
    """Return an Interpolator under sim time with its loop thread and the test's limits."""
    overrides = [Parameter('use_sim_time', value=True), Parameter('joint_names', value=['j1']),
                 Parameter('realtime_thread', value=True), Parameter('rate_hz', value=rate_hz),
                 Parameter('velocity_limit_rad_s', value=[VELOCITY]),
                 Parameter('acceleration_limit_rad_s2', value=[ACCELERATION])]
    if lead_s is not None:
        overrides.append(Parameter('point_time_from_start_s', value=lead_s))
    return ros_env.add_node(Interpolator(context=ros_env.context,
                                         parameter_overrides=overrides))


class HeldTicks:
    """
    Record ``node``'s commands; once armed, hold the loop thread at its next tick.

    ``commands``: (tick ns, sample time, q, qd) of every command sent. The held tick waits
    until ``released`` is set, so what the executor does meanwhile (a jump callback, a plan
    switch) lands between two ticks for certain, without timing.
    """

    def __init__(self, node):
        self.node = node
        self.commands = []
        self.armed = False
        self.held, self.released = threading.Event(), threading.Event()
        self._original = node._tick
        node._tick = self._tick

    def _tick(self, now):
        if self.armed and threading.current_thread() is self.node._thread:
            self.armed = False
            self.held.set()
            assert self.released.wait(10.0)
        before = self.node.last_command
        self._original(now)
        command = self.node.last_command
        if command is not None and command is not before:
            self.commands.append((now.nanoseconds, command[0], float(command[1][0]),
                                  float(command[2][0])))

    def set_time(self, ns, wait=True):
        """Publish sim time ``ns`` to the node's clock; wait for the loop to handle it."""
        self.node.get_clock().set_ros_time_override(Time(nanoseconds=ns))
        if wait:
            assert self.node.sim_handoff.caught_up(10.0)


def test_ticks_of_a_clock_before_a_jump_that_run_after_it_send_nothing(ros_env):
    node = sim_interpolator(ros_env)
    ticks = HeldTicks(node)
    commands, set_time = ticks.commands, ticks.set_time
    now_ns = START_NS

    set_time(now_ns)
    t = PLAN_DT * np.arange(int(20.0 / PLAN_DT))
    node.submit_plan(now_ns * 1e-9, PLAN_DT, np.where(t < 0.2, 2.5 * t ** 2, t - 0.1)[:, None],
                     now_s=now_ns * 1e-9)       # 1 rad/s from 0.2 s on
    for _ in range(400):                        # /clock at 1 kHz
        now_ns += 1_000_000
        set_time(now_ns)
    ticks.armed = True
    now_ns += 5_000_000         # the executor was busy: the step passes over a grid time
    set_time(now_ns, wait=False)
    assert ticks.held.wait(10.0)
    jump_at = len(commands)
    now_ns += JUMP_NS           # a sim reset / bag loop, handled while the loop is held
    set_time(now_ns, wait=False)
    assert node.clock_jumps == 1
    ticks.released.set()
    assert node.sim_handoff.caught_up(10.0)
    for _ in range(60):
        now_ns += 1_000_000
        set_time(now_ns)
    node.shutdown()
    # Nothing for the times before the jump once it was handled.
    assert all(c[0] >= now_ns - 60_000_000 for c in commands[jump_at:]), commands[jump_at:3]
    # And the stream stays within the rate limits across it (the first command after the
    # jump is one period of motion after the last one before it).
    times = np.array([c[1] for c in commands[100:]])
    q = np.array([c[2] for c in commands[100:]])
    qd = np.array([c[3] for c in commands[100:]])
    h = np.diff(times)
    h[h > 0.5] = PERIOD_S
    slope = np.diff(q) / h
    second = np.abs(2.0 * np.diff(slope) / (h[1:] + h[:-1]))
    assert np.max(second) <= ACCELERATION * (1.0 + 1e-6), np.max(second)
    residual = np.abs(np.diff(q) - 0.5 * (qd[1:] + qd[:-1]) * h)
    assert np.max(residual) <= 1e-4, np.max(residual)


def test_a_clock_step_of_exactly_the_jump_threshold_starts_the_grid_again(ros_env):
    # rcl reports a forward jump at delta >= min_forward (clock_jump_forward_s, 0.5 s): the
    # jump handler held the command, but the loop thread took the step for a fast /clock's
    # and caught up four grid times before the new time (10 ms of commands sent at once,
    # stamped in the past; review3 S2).
    node = ros_env.add_node(Interpolator(context=ros_env.context, parameter_overrides=[
        Parameter('use_sim_time', value=True), Parameter('joint_names', value=['j1']),
        Parameter('realtime_thread', value=True)]))
    clock = node.get_clock()
    ticks = []
    original = node._tick

    def tick(now):
        ticks.append(now.nanoseconds)
        original(now)

    node._tick = tick
    now_ns = START_NS

    def set_time(ns):
        clock.set_ros_time_override(Time(nanoseconds=ns))
        assert node.sim_handoff.caught_up(10.0)

    set_time(now_ns)
    t = PLAN_DT * np.arange(600)
    node.submit_plan(now_ns * 1e-9, PLAN_DT, (0.5 * np.sin(t))[:, None], now_s=now_ns * 1e-9)
    for _ in range(200):
        now_ns += 1_000_000
        set_time(now_ns)
    before, catch_up = len(ticks), node.catch_up_ticks
    now_ns += 500_000_000
    set_time(now_ns)
    assert node.clock_jumps == 1
    assert node.catch_up_ticks == catch_up
    assert ticks[before:] == [now_ns]       # on the grid: the new time is a grid time
    node.shutdown()


@pytest.mark.parametrize('rate_hz, lead_s', [(400.0, None), (100.0, 0.015)])
def test_a_plan_switching_in_between_a_jump_and_the_first_tick_joins_one_period_on(
        ros_env, rate_hz, lead_s):
    # The jump handler holds the last command; the first tick after the jump comes at the
    # first grid time at or after the new time. When the re-anchored plan switches in before
    # that tick, the tick does not anchor the hold again, so the hold's own anchor decides:
    # at the jump time it was up to two periods before the first sample (4.85 mm and
    # 1.52 a x period in one tick at 400 Hz, review3 S3). The jump lands 0.1 ms past a grid
    # time; the loop thread is held at its first tick until the plan has switched in.
    period_s = 1.0 / rate_hz
    period_ns = int(round(1e9 * period_s))
    node = sim_interpolator(ros_env, rate_hz, lead_s)
    ticks = HeldTicks(node)
    commands, set_time = ticks.commands, ticks.set_time
    now_ns = START_NS

    set_time(now_ns)
    t = PLAN_DT * np.arange(int(20.0 / PLAN_DT))
    node.submit_plan(now_ns * 1e-9, PLAN_DT, np.where(t < 0.2, 2.5 * t ** 2, t - 0.1)[:, None],
                     now_s=now_ns * 1e-9)       # 1 rad/s from 0.2 s on
    for _ in range(int(0.4 * rate_hz)):
        now_ns += period_ns
        set_time(now_ns)
    jump_at = len(commands)
    q_last = commands[-1][2]
    ticks.armed = True
    now_ns += JUMP_NS + 100_000
    set_time(now_ns, wait=False)
    assert node.clock_jumps == 1
    # The re-anchored plan, as the smoother sends it: 1 rad/s from the held position on.
    node.submit_plan(now_ns * 1e-9, PLAN_DT, q_last + t[:, None])
    ticks.released.set()
    assert node.sim_handoff.caught_up(10.0)
    for _ in range(20):
        now_ns += period_ns
        set_time(now_ns)
    node.shutdown()
    (_, _, q0, qd0), (_, _, q1, qd1) = commands[jump_at - 1], commands[jump_at]
    # A velocity change within the acceleration limit, and one period of motion: the hold is
    # anchored at the grid time, the tick samples at its /clock's time, 0.1 ms later here
    # (any tick at a /clock off the grid has that offset), hence qd x 0.1 ms more. Before:
    # 1.52 a x period and a second period of motion (+2.4 mm at 400 Hz).
    assert abs(qd1 - qd0) <= ACCELERATION * period_s * (1.0 + 1e-6), (qd0, qd1)
    offset_s = 100e-6
    # Tolerance: the trapezoid's error with the acceleration changing within the period,
    # at most a h^2 / 6 (the guard's own bound, 2.1e-5 rad at 400 Hz, 3.3e-4 at 100 Hz).
    np.testing.assert_allclose(q1 - q0, 0.5 * (qd0 + qd1) * period_s + qd1 * offset_s,
                               rtol=0.0, atol=ACCELERATION * period_s ** 2 / 6.0)
