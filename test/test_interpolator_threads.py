"""The plan hand-off between the executor thread and the 400 Hz loop (issue 13, item 7)."""

import sys
import threading
import time

from lipo_ros.nodes.interpolator import Interpolator
import numpy as np
from rclpy.parameter import Parameter
from rclpy.time import Time
from ros_helpers import SimClock

DT = 1.0 / 30.0
TICK_S = 1.0 / 400.0
JOINTS = ['j1', 'j2']
NUM_TICKS = 3000
# Every interpreter thread switch point is a chance to interleave: 1 us makes the threads
# switch between almost every few bytecodes (the default is 5 ms).
SWITCH_INTERVAL_S = 1e-6
# The plans keep the running motion this far past the loop's time when they were made (the
# smoother freezes its measured hand-off time), and the loop, several times faster than real
# time here, waits when it runs LOOP_LEAD_MAX_S ahead of the latest plan's time: a switch
# then joins where the plans still agree, however slow the build under 1 us switching.
FROZEN_AHEAD_S = 0.3
LOOP_LEAD_MAX_S = 0.15


def base(times):
    times = np.asarray(times, dtype=float)[:, None]
    return 0.3 * np.sin(1.5 * times + np.array([0.0, 1.0]))


def test_plans_submitted_while_the_loop_ticks_switch_in_continuously(ros_env):
    node = ros_env.add_node(Interpolator(context=ros_env.context, parameter_overrides=[
        Parameter('use_sim_time', value=True), Parameter('joint_names', value=JOINTS),
        Parameter('realtime_thread', value=False)]))
    clock = SimClock(ros_env, start_s=100.0, followers=[node])
    start = clock.now_s
    node.submit_plan(start, DT, base(start + DT * np.arange(60)))
    rng = np.random.default_rng(7)
    latest_tick_s = [start]
    plan_basis_s = [start]
    done = threading.Event()
    errors = []
    outputs = []
    submitted = [1]

    blends = []     # (start time, offset) of every plan's blend, as the smoother keeps them

    def offsets(times):
        total = np.zeros((times.size, 2))
        for blend_start_s, offset in blends:
            total += np.clip((times - blend_start_s) / (5 * DT), 0.0, 1.0)[:, None] * offset
        return total

    def submit_plans():
        # As the smoother does: the running motion (every earlier plan's blends) up to a few
        # steps past the loop's time, then a 0.02-0.1 rad offset blended in over five steps.
        try:
            while not done.is_set():
                now_s = latest_tick_s[0]
                plan_basis_s[0] = now_s
                t0 = start + DT * np.floor((now_s - start) / DT)
                times = t0 + DT * np.arange(60)
                frozen = int(np.ceil((now_s + FROZEN_AHEAD_S - t0) / DT)) + 1
                blends.append((t0 + frozen * DT,
                               rng.uniform(0.02, 0.1, 2) * rng.choice([-1, 1], 2)))
                node.submit_plan(t0, DT, base(times) + offsets(times))
                submitted[0] += 1
        except Exception as error:  # the assertion below reports it
            errors.append(error)

    def tick():
        try:
            for k in range(NUM_TICKS):
                if errors:
                    break
                t = start + k * TICK_S
                while t > plan_basis_s[0] + LOOP_LEAD_MAX_S:
                    time.sleep(0)
                latest_tick_s[0] = t
                node._tick(Time(nanoseconds=int(round(t * 1e9))))
                outputs.append(node.last_command)
        except Exception as error:
            errors.append(error)
        finally:
            done.set()

    old_interval = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        threads = [threading.Thread(target=submit_plans), threading.Thread(target=tick)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=120.0)
    finally:
        sys.setswitchinterval(old_interval)

    assert not errors, errors
    assert not any(thread.is_alive() for thread in threads)
    assert len(outputs) == NUM_TICKS
    # Every plan was applied or counted as dropped; plenty switched in mid-stream.
    assert submitted[0] == node.plans_received
    assert node.follower.num_switches + node.plans_rejected == node.plans_received
    assert node.follower.num_switches > 20
    t = np.array([o[0] for o in outputs])
    q, qd, qdd = (np.array([o[k] for o in outputs]) for k in (1, 2, 3))
    np.testing.assert_allclose(np.diff(t), TICK_S, rtol=0, atol=1e-9)
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))
    # One trajectory across every switch (test_interpolator_lead's trapezoid check; measured
    # up to 3e-5 rad and 0.02 rad/s). On the old follower a switch earlier than one already
    # applied read a pruned spline: 1e-3-5e-3 rad steps in 3 of 10 runs.
    q_error = np.abs(np.diff(q, axis=0) - 0.5 * (qd[1:] + qd[:-1]) * TICK_S)
    qd_error = np.abs(np.diff(qd, axis=0) - 0.5 * (qdd[1:] + qdd[:-1]) * TICK_S)
    assert np.max(q_error) < 1e-4, np.max(q_error)
    assert np.max(qd_error) < 5e-2, np.max(qd_error)
    assert np.max(np.abs(np.diff(q, axis=0))) < 0.02
