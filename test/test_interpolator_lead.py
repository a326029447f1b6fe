"""The interpolator's point lead: plans switch in after everything already sampled ahead."""

from lipo_ros.nodes.interpolator import Interpolator
import numpy as np
import pytest
from rclpy.parameter import Parameter
from ros_helpers import SimClock

DT = 1.0 / 30.0
TICK_S = 1.0 / 400.0
JOINTS = ['j1', 'j2']


def base(times):
    times = np.asarray(times, dtype=float)[:, None]
    return 0.3 * np.sin(1.5 * times + np.array([0.0, 1.0]))


@pytest.mark.parametrize('lead_ticks', [0, 1, 4, 20])
def test_plan_switches_are_c2_at_the_output_whatever_the_point_lead(ros_env, lead_ticks):
    lead = lead_ticks * TICK_S
    node = ros_env.add_node(Interpolator(context=ros_env.context, parameter_overrides=[
        Parameter('use_sim_time', value=True), Parameter('joint_names', value=JOINTS),
        Parameter('point_time_from_start_s', value=lead),
        Parameter('realtime_thread', value=False)]))
    clock = SimClock(ros_env, start_s=100.0, followers=[node])
    start = clock.now_s
    rng = np.random.default_rng(lead_ticks)
    node.submit_plan(start, DT, base(start + DT * np.arange(60)))
    outputs = []
    for tick in range(400):
        clock.set_time(start + tick * TICK_S)
        if tick % 40 == 20:
            # A new plan (as the smoother makes them: equal to the running one up to a few
            # steps past now + lead, then a 0.02-0.1 rad offset blended in over five steps).
            t0 = start + DT * np.floor((clock.now_s - start) / DT)
            steps = np.arange(60)
            plan = base(t0 + DT * steps)
            frozen = int(np.ceil((clock.now_s + lead + 0.01 - t0) / DT)) + 1
            weight = np.clip((steps - frozen) / 5.0, 0.0, 1.0)[:, None]
            plan += weight * rng.uniform(0.02, 0.1, 2) * rng.choice([-1, 1], 2)
            node.submit_plan(t0, DT, plan)
        node._tick(clock.now)
        outputs.append(node.last_command)
    t = np.array([o[0] for o in outputs])
    q, qd, qdd = (np.array([o[k] for o in outputs]) for k in (1, 2, 3))
    np.testing.assert_allclose(np.diff(t), TICK_S, rtol=0, atol=1e-9)
    # Consecutive commands are one trajectory: positions step by the mean velocity and
    # velocities by the mean acceleration over a tick (trapezoid rule: the error is the
    # jerk's, tick^3 / 12 times it; measured up to 3e-5 rad and 5e-3 rad/s at the switches'
    # connecting segments, for every lead). A switch that started the new spline at the
    # tick while the old one had been sent ahead by the lead breaks this by the plan
    # difference: on the old code 1e-3 / 0.34 with a 4-tick lead, 0.019 / 0.65 with 20.
    q_error = np.abs(np.diff(q, axis=0) - 0.5 * (qd[1:] + qd[:-1]) * TICK_S)
    qd_error = np.abs(np.diff(qd, axis=0) - 0.5 * (qdd[1:] + qdd[:-1]) * TICK_S)
    assert np.max(q_error) < 1e-4
    assert np.max(qd_error) < 2e-2
    assert node.follower.num_switches == 11
