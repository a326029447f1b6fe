"""
The 400 Hz spline time under wall time: steady, following ROS time without steps (issue 15).

The interpolator used to evaluate the spline at ROS time, the system clock: a clock step below
the clock-jump threshold (forward < 0.5 s, or back < 50 ms) went straight into the command
as a position step, or ran the trajectory backwards. Now the spline time is the steady clock
plus an offset that follows ROS time at a bounded rate (core/timebase.py). The node is driven
in explicit time: the test gives every tick its ROS time and injects the steady clock.
"""

import math

from lipo_ros.nodes.interpolator import Interpolator
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.time import Time

JOINTS = ['j1', 'j2', 'j3']
TICK = 0.0025
VELOCITY = 0.1       # rad/s of j1 along the plan
PLAN_DT = 1.0 / 30.0
STEADY_START_S = 5000.0
ROS_MINUS_STEADY_S = 1.797e9   # an epoch-like ROS time
# The spline time runs at 1 +- this times the steady rate (core/timebase.py MAX_SLEW; not
# imported, so that this file runs, and fails on its assertions, against the old node).
MAX_SLEW = 0.01


def _interpolator(ros_env):
    node = Interpolator(context=ros_env.context, parameter_overrides=[
        Parameter('joint_names', value=JOINTS), Parameter('realtime_thread', value=False)])
    ros_env.add_node(node)    # never spun: every tick is called by the test
    return node


def _run(node, ros_minus_steady, ticks, late=()):
    """Tick ``ticks`` times (every TICK of steady time; ``late`` ticks come 50 ms late)."""
    steady = [STEADY_START_S]
    node.steady_clock = lambda: steady[0]
    commands = []
    for k in range(ticks):
        steady[0] += 0.05 if k in late else TICK
        ros_s = steady[0] + ROS_MINUS_STEADY_S + ros_minus_steady(k)
        node._tick(Time(nanoseconds=int(round(ros_s * 1e9))))
        if k == 0:
            # A constant-velocity plan from now on: j1 = VELOCITY * (t - t0).
            # (The spline time starts at the first tick's ROS time.)
            times = PLAN_DT * np.arange(int(60.0 / PLAN_DT))
            positions = np.zeros((times.size, len(JOINTS)))
            positions[:, 0] = VELOCITY * times
            node.submit_plan(ros_s - 0.1, PLAN_DT, positions, now_s=ros_s)
        elif node.last_command is not None:
            commands.append((steady[0], node.last_command[1].copy(),
                             node.last_command[2].copy()))
    return commands


def _steps(commands):
    steady = np.array([c[0] for c in commands])
    q = np.array([c[1][0] for c in commands])
    return np.diff(steady), np.diff(q), np.array([c[2][0] for c in commands])


@pytest.mark.parametrize('step_s', [0.3, -0.03], ids=['forward_0.3s', 'backward_30ms'])
def test_a_small_system_clock_step_does_not_move_the_command(ros_env, step_s):
    # Below both clock-jump thresholds: before, the command moved 0.3 s of trajectory in one
    # tick (30 mrad here), or went back 30 ms of it.
    node = _interpolator(ros_env)
    commands = _run(node, lambda k: step_s if k >= 400 else 0.0, 1600)
    elapsed, dq, qd = _steps(commands)
    assert len(commands) > 1500
    # Every tick moves along the plan by its elapsed time, at most 1 % faster or slower:
    # never a step, never backwards.
    assert np.all(dq >= VELOCITY * elapsed * (1.0 - MAX_SLEW) - 1e-7), dq.min()
    assert np.all(dq <= VELOCITY * elapsed * (1.0 + MAX_SLEW) + 1e-7), dq.max()
    assert np.max(np.abs(np.diff(qd))) < 0.01 * VELOCITY + 1e-9
    assert node.clock_jumps == 0
    # The offset follows the step, at most 1 % of the 3 s since (0.3 s takes 30 s).
    followed = node.time_base.offset_s - ROS_MINUS_STEADY_S
    assert 0.5 * min(abs(step_s), MAX_SLEW * 3.0) < followed / math.copysign(1.0, step_s)
    assert abs(followed) <= MAX_SLEW * 1200 * TICK + 1e-6


def test_a_slewing_clock_is_followed_and_a_late_tick_stays_on_the_trajectory(ros_env):
    # chrony slewing at 0.5 % for 2 s (10 ms), and three ticks 50 ms late meanwhile.
    node = _interpolator(ros_env)

    def slew(k):
        return 0.005 * TICK * min(max(k - 200, 0), 800)

    late = (300, 600, 900)
    commands = _run(node, slew, 2400, late=late)
    elapsed, dq, _ = _steps(commands)
    assert np.all(dq >= VELOCITY * elapsed * (1.0 - MAX_SLEW) - 1e-7)
    assert np.all(dq <= VELOCITY * elapsed * (1.0 + MAX_SLEW) + 1e-7)
    # A late tick moved by its own 50 ms along the trajectory, not one tick's worth.
    assert np.sum(elapsed > 0.04) == len(late)
    assert np.all(dq[elapsed > 0.04] > 0.9 * VELOCITY * 0.05)
    assert node.clock_jumps == 0
    # The slew was followed: the spline time ends within a few ms of ROS time.
    assert node.time_base.offset_s - ROS_MINUS_STEADY_S == pytest.approx(0.01, abs=0.004)


def test_a_large_clock_step_is_a_clock_jump(ros_env):
    node = _interpolator(ros_env)
    commands = _run(node, lambda k: 1.5 if k >= 400 else 0.0, 600)
    _, dq, _ = _steps(commands)
    assert node.clock_jumps == 1          # the existing reset path: hold the last command
    assert np.max(np.abs(dq)) < 0.001     # before the smoother's new plan: no jump either
    assert node.time_base.offset_s - ROS_MINUS_STEADY_S == pytest.approx(1.5, abs=1e-6)


@pytest.mark.parametrize('rate_hz, lead_s', [(400.0, 0.0025), (100.0, 0.015), (200.0, 0.0085),
                                             (400.0, 0.0)])
def test_a_clock_jump_holds_the_last_command_without_a_step_at_any_point_lead(
        ros_env, rate_hz, lead_s):
    # The last command was the trajectory at the previous tick + the point lead; the follower
    # was reset at the new tick's time, so the guard placed it (lead - period) too early and
    # the first command after the jump moved a lead's worth of motion in one period (review:
    # 8.9 mm at 100 Hz with a 15 ms lead, the README's jtc_window setting; a frozen tick with
    # no lead). Here j1 moves at 1 rad/s when the system clock steps +1.5 s.
    period = 1.0 / rate_hz
    node = Interpolator(context=ros_env.context, parameter_overrides=[
        Parameter('joint_names', value=JOINTS), Parameter('realtime_thread', value=False),
        Parameter('rate_hz', value=rate_hz), Parameter('point_time_from_start_s', value=lead_s),
        Parameter('velocity_limit_rad_s', value=[2.0, 2.0, 2.0]),
        Parameter('acceleration_limit_rad_s2', value=[20.0, 20.0, 20.0])])
    ros_env.add_node(node)
    steady = [STEADY_START_S]
    node.steady_clock = lambda: steady[0]
    commands = []
    jump_tick = int(round(0.5 / period))
    for k in range(int(round(1.0 / period))):
        steady[0] += period
        ros_s = steady[0] + ROS_MINUS_STEADY_S + (1.5 if k >= jump_tick else 0.0)
        node._tick(Time(nanoseconds=int(round(ros_s * 1e9))))
        if k == 0:
            times = PLAN_DT * np.arange(int(60.0 / PLAN_DT))
            positions = np.zeros((times.size, len(JOINTS)))
            positions[:, 0] = np.where(times < 0.2, 2.5 * times ** 2, times - 0.1)   # 1 rad/s
            node.submit_plan(ros_s - 0.1, PLAN_DT, positions, now_s=ros_s)
        elif node.last_command is not None:
            commands.append((node.last_command[1][0], node.last_command[2][0]))
    assert node.clock_jumps == 1
    q, qd = (np.array(c) for c in zip(*commands))
    assert qd[jump_tick - 2] == pytest.approx(1.0, abs=1e-6)     # moving when the clock steps
    # Every command moves by what its velocity says, the jump included: the trapezoid, up to
    # what an acceleration changing by at most 2a within one period adds (h^2 2a / 12).
    residual = np.diff(q) - 0.5 * (qd[1:] + qd[:-1]) * period
    allowed = period ** 2 * 2 * 20.0 / 12 + 1e-6
    assert np.max(np.abs(residual)) <= allowed, (np.argmax(np.abs(residual)), residual.min())
    # Within the acceleration limit per tick (to the rounding of epoch-size times: 1e-4).
    assert np.max(np.abs(np.diff(qd))) <= 20.0 * period * (1 + 1e-4)


@pytest.mark.parametrize('rate_hz, lead_s', [(400.0, 0.0025), (100.0, 0.015), (200.0, 0.0085),
                                             (400.0, 0.0)])
@pytest.mark.parametrize('jump_periods, phase', [(-600, 0.3), (-2, 0.5), (600, 0.3)])
def test_a_sim_time_jump_through_the_jump_handler_holds_without_a_step(
        ros_env, rate_hz, lead_s, jump_periods, phase):
    # Under sim time the jump handler (rcl's jump callback, on the executor thread) runs
    # between ticks (jumps of 600 periods back and on, of 2 back): it held the last command
    # anchored at the jump's now + lead - period, and the first tick after it came up to a
    # period later (the next grid time), so that command moved up to one period of motion
    # more than its velocity says (review2 F2: 9.4 mm at 100 Hz with a 15 ms lead). Here the
    # sim clock is set as /clock sets it (the ROS time override, which calls the node's jump
    # handler), the jump lands at ``phase`` of a period after a tick and the ticks go on at
    # the grid times of the new time line
    # (jumps of whole periods: the stream keeps its period). j1 moves at 1 rad/s.
    period = 1.0 / rate_hz
    jump_s = jump_periods * period
    node = Interpolator(context=ros_env.context, parameter_overrides=[
        Parameter('joint_names', value=JOINTS), Parameter('realtime_thread', value=False),
        Parameter('use_sim_time', value=True),
        Parameter('rate_hz', value=rate_hz), Parameter('point_time_from_start_s', value=lead_s),
        Parameter('velocity_limit_rad_s', value=[2.0, 2.0, 2.0]),
        Parameter('acceleration_limit_rad_s2', value=[20.0, 20.0, 20.0])])
    ros_env.add_node(node)    # never spun: the test calls every tick
    clock = node.get_clock()
    assert node.time_base is None and clock.ros_time_is_active

    def at(t_s):
        return Time(nanoseconds=int(round(t_s * 1e9)))

    jump_tick = int(round(0.5 / period))
    commands = []
    for k in range(int(round(0.8 / period))):
        t = 100.0 + k * period + (jump_s if k >= jump_tick else 0.0)
        if k == jump_tick:
            clock.set_ros_time_override(at(t - (1.0 - phase) * period))   # the jump
            assert node.clock_jumps == 1
        clock.set_ros_time_override(at(t))
        node._tick(at(t))
        if k == 0:
            times = PLAN_DT * np.arange(int(60.0 / PLAN_DT))
            positions = np.zeros((times.size, len(JOINTS)))
            positions[:, 0] = np.where(times < 0.2, 2.5 * times ** 2, times - 0.1)   # 1 rad/s
            node.submit_plan(t - 0.1, PLAN_DT, positions, now_s=t)
        elif node.last_command is not None:
            commands.append((node.last_command[1][0], node.last_command[2][0]))
    assert node.clock_jumps == 1
    q, qd = (np.array(c) for c in zip(*commands))
    assert qd[jump_tick - 2] == pytest.approx(1.0, abs=1e-6)     # moving when the clock jumps
    # Every command moves by what its velocity says over a period, the first after the jump
    # included (trapezoid, up to what an acceleration changing by at most 2a in one period
    # adds: h^2 2a / 12), and brakes within the acceleration limit.
    residual = np.diff(q) - 0.5 * (qd[1:] + qd[:-1]) * period
    allowed = period ** 2 * 2 * 20.0 / 12 + 1e-6
    assert np.max(np.abs(residual)) <= allowed, (np.argmax(np.abs(residual)), residual.min())
    assert np.max(np.abs(np.diff(qd))) <= 20.0 * period * (1 + 1e-4)
