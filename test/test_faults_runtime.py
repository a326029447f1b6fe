"""
Fault injection at run time, through the nodes.

Starvation, start-up, limits, re-tuning, solver failure, observability, operator services.

Each test asserts the evidence (counters, log lines, /diagnostics values) and that the 400 Hz
output stays continuous and within bounds. Sim time throughout (see node_harness.py).
"""

import dataclasses

from diagnostic_msgs.msg import DiagnosticStatus
from faults_harness import (assert_continuous, assert_within_eps, ChunkInjector, ClosedLoop,
                            command_arrays, DiagnosticsRecorder, good_actions, LogCapture,
                            output_steps, OutputProbe, RequestRecorder, run_until, trajectory,
                            unhurried_chain)
from lipo_ros.core.qp import HISTORY_STEPS
from lipo_ros.core.timeline import QP_VELOCITY_MARGIN, STATE_MOVING, STATE_WAITING
from lipo_ros.nodes.smoother import METRIC_NAMES, RATE_LIMITS_DROPPED
from node_harness import (Biased, chain, DT, JOINTS, kw, MetricsRecorder, record_outcomes,
                          run_for, START_S, TICK)
import numpy as np
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from ros_helpers import spin_future, spin_pending, wait_for_matched
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


def closed_loop_chain(env, extra=(), **kwargs):
    """Start the chain with a policy that plans from where the arm is (see ClosedLoop)."""
    policy_infer = ClosedLoop(None)
    nodes = unhurried_chain(env, extra=extra, policy_kwargs=kw(infer=policy_infer), **kwargs)
    policy_infer.interpolator = nodes[2]
    return nodes


def at_rest_from(probe, start_s):
    """Return the first sample time from which the output never moves again, or None."""
    t, q, qd, qdd = probe.arrays(start_s)
    moving = np.nonzero(np.any(qd != 0.0, axis=1) | np.any(qdd != 0.0, axis=1)
                        | np.any(q != q[-1], axis=1))[0]
    if moving.size == 0:
        return t[0]
    return t[moving[-1] + 1] if moving[-1] + 1 < len(t) else None


def max_jerk(probe, start_s=-np.inf, end_s=np.inf):
    """Return the largest |d qdd / dt| between consecutive samples in the window."""
    t, _, _, qdd = probe.arrays(start_s, end_s)
    return float(np.max(np.abs(np.diff(qdd, axis=0)) / np.diff(t)[:, None]))


# --------------------------------------------------------------------- late / missing chunks
def test_policy_stops_answering_smooth_stop_with_warning_then_smooth_resume(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = closed_loop_chain(ros_env)
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    diagnostics = DiagnosticsRecorder(ros_env, clock)
    logs = LogCapture(smoother)
    assert run_until(ros_env, clock, lambda: smoother.accepted >= 2, 2.0)
    run_for(ros_env, clock, 0.2)
    streaming_jerk = max_jerk(probe)
    assert smoother.accepted >= 2 and smoother.timeline.starvation_events == 0

    policy.enabled = False
    silent_from = clock.now_s
    run_for(ros_env, clock, 2.5)
    assert smoother.timeline.starvation_events == 1
    assert logs.having('warning', 'no new chunk before the plan ran out')
    assert smoother.last_state == STATE_WAITING
    # Came to rest smoothly: velocity and acceleration reach exactly zero and stay there,
    # with no more jerk on the way than while streaming.
    rest_s = at_rest_from(probe, silent_from)
    assert rest_s is not None and rest_s < clock.now_s - 0.2
    _, _, qd, qdd = probe.arrays(rest_s)
    assert np.all(qd == 0.0) and np.all(qdd == 0.0)
    stop_jerk = max_jerk(probe, silent_from, rest_s)
    print(f'starvation: jerk streaming {streaming_jerk:.1f}, stopping {stop_jerk:.1f} rad/s^3, '
          f'at rest {rest_s - silent_from:.3f} s after the policy went silent')
    assert stop_jerk <= max(2.0 * streaming_jerk, 50.0)
    warned = [s for s in diagnostics.of(': smoother') if s[0] > silent_from and s[2] == WARN]
    assert warned and all(s[4]['starvation_events'] == '1' for s in warned)
    assert {s[3] for s in warned} <= {'chunk late: stopping smoothly', 'no chunks: holding still'}

    held = probe.arrays(rest_s)[1][-1]
    policy.enabled = True
    resumed_from = len(outcomes)
    run_for(ros_env, clock, 2.0)
    assert len(outcomes) > resumed_from + 1
    assert not any(o.ramp for o in outcomes[resumed_from:])
    assert smoother.last_state == STATE_MOVING
    assert smoother.timeline.starvation_events == 1
    # Motion resumed from the held state: the first moving sample leaves from there.
    t, q, qd, _ = probe.arrays(clock.now_s - 2.0)
    first_move = np.nonzero(np.any(qd != 0.0, axis=1))[0][0]
    np.testing.assert_allclose(q[first_move], held, atol=1e-4)
    assert np.max(np.abs(qd[-200:])) > 0.05
    assert_continuous(recorder, probe)
    assert_within_eps(outcomes)


SILENCE_S = 120.0
SILENT_STEP_S = 0.1


def test_policy_silent_for_minutes_the_arm_holds_exactly_and_nodes_stay_healthy(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = closed_loop_chain(ros_env)
    probe = OutputProbe(interpolator)
    diagnostics = DiagnosticsRecorder(ros_env, clock)
    requests = RequestRecorder(ros_env)
    assert wait_for_matched(ros_env.executor, requests.subscription, 10.0)
    run_for(ros_env, clock, 0.5)
    policy.enabled = False

    # Two minutes of silence in 100 ms steps (the interpolator still publishes on each).
    silence_start = clock.now_s
    commands_before = len(recorder.commands)
    for _ in range(int(round(SILENCE_S / SILENT_STEP_S))):
        clock.advance(SILENT_STEP_S)
        spin_pending(ros_env.executor)
    ros_env.spin_until(lambda: len(recorder.commands) >= len(probe.samples), 5.0)
    silence_end = clock.now_s
    rest_s = at_rest_from(probe, silence_start)
    assert rest_s is not None and rest_s <= silence_start + 2.5
    held = probe.arrays(rest_s)[1][-1]

    # The arm holds exactly: every command of the silence is the held position, at rest.
    t, q, qd, qdd = probe.arrays(rest_s, silence_end)
    assert len(t) >= (silence_end - rest_s) / SILENT_STEP_S - 1
    assert np.all(q == held) and np.all(qd == 0.0) and np.all(qdd == 0.0)
    assert len(recorder.commands) - commands_before >= 0.99 * SILENCE_S / SILENT_STEP_S
    # Requests are re-sent every request_timeout_s (1 s), and nothing else piles up.
    stamps = np.array([s for s in requests.stamps if silence_start <= s <= silence_end])
    assert len(stamps) >= SILENCE_S / (1.0 + SILENT_STEP_S) - 1
    assert np.all(np.diff(stamps) >= 1.0 - 1e-9)
    assert np.all(np.diff(stamps) <= 1.0 + SILENT_STEP_S + 1e-6)
    assert smoother.timeline.starvation_events == 1
    assert smoother.rejects.total == 0 and receiver.rejects.total == 0
    # Every node kept reporting at about 1 Hz, none of them in ERROR.
    for name in (': smoother', ': chunks', ': interpolator'):
        statuses = [s for s in diagnostics.of(name) if silence_start < s[0] <= silence_end]
        assert len(statuses) >= 0.95 * SILENCE_S, name
        assert all(s[2] != ERROR for s in statuses), name
    smoother_levels = {(s[2], s[3]) for s in diagnostics.of(': smoother')
                       if rest_s < s[0] <= silence_end}
    assert smoother_levels == {(WARN, 'no chunks: holding still')}

    policy.enabled = True
    accepted = smoother.accepted
    resumed_at = len(recorder.commands) - 1
    run_for(ros_env, clock, 1.5)
    assert smoother.accepted > accepted
    assert_continuous(recorder, probe, first=resumed_at)


# ------------------------------------------------------------------------------- start-up
def test_without_joint_states_no_output_and_an_error_then_start_at_the_measured_state(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = closed_loop_chain(
        ros_env, publish_state=False)
    probe = OutputProbe(interpolator)
    diagnostics = DiagnosticsRecorder(ros_env, clock)
    logs = LogCapture(smoother)
    injector = ChunkInjector(ros_env)
    # A chunk before the start position is known cannot be used.
    injector.publish(trajectory(START_S, good_actions(START_S)))
    assert ros_env.spin_until(lambda: smoother.rejects.counts['not_started'] == 1, 5.0)

    run_for(ros_env, clock, 2.1)
    assert not smoother.timeline.started
    assert not recorder.commands and not probe.samples
    assert smoother.requests_sent == 0 and not policy.requests
    assert logs.having('error', 'no joint state on /joint_states within 1.0 s')
    states = diagnostics.of(': smoother')
    assert states and all(s[3] == 'waiting for the first joint state' for s in states)
    assert all(s[2] == WARN for s in states if s[0] < START_S + 1.0)
    assert any(s[2] == ERROR for s in states if s[0] >= START_S + 1.0)
    assert all(s[2] == WARN and s[3] == 'no plan yet' for s in diagnostics.of(': interpolator'))

    measured = good_actions(clock.now_s, steps=1)[0] + np.array([0.05, -0.03, 0.02])
    state_node = ros_env.create_node('late_state_pub')
    publisher = state_node.create_publisher(JointState, '/joint_states', 10)
    assert wait_for_matched(ros_env.executor, publisher, 10.0)
    publisher.publish(JointState(name=JOINTS, position=measured.tolist()))
    assert ros_env.spin_until(lambda: smoother.timeline.started, 5.0)
    run_for(ros_env, clock, 1.5)
    np.testing.assert_array_equal(recorder.commands[0][2], measured)
    assert smoother.accepted >= 1 and smoother.ramps == 0
    later = [s for s in diagnostics.of(': smoother') if s[0] > clock.now_s - 1.0]
    assert later and all(s[2] != ERROR for s in later)
    assert_continuous(recorder, probe)


class FarPose:
    """A policy that wants to be near one fixed pose, far from where the arm starts."""

    def __init__(self, pose):
        self.pose = np.asarray(pose, dtype=float)

    def __call__(self, t_obs):
        times = t_obs + DT * np.arange(50)
        return self.pose + 0.02 * np.sin(2.0 * (times - START_S))[:, None]


def test_first_chunk_far_from_the_arm_is_reached_by_a_velocity_bounded_ramp(ros_env):
    start = good_actions(START_S, steps=1)[0]
    pose = start + np.array([0.6, -0.4, 0.25])
    max_speed = 1.0
    # An acceleration bound that leaves the velocity bound the one that counts here.
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(
        ros_env, extra=(Parameter('startup_max_velocity_rad_s', value=max_speed),
                        Parameter('startup_max_acceleration_rad_s2', value=10.0)),
        policy_kwargs=kw(infer=FarPose(pose)))
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    logs = LogCapture(smoother)
    run_for(ros_env, clock, 2.5)

    assert smoother.ramps == 1 and outcomes[0].ramp
    assert logs.having('info', 'first chunk is far from the arm: ramping there')
    assert smoother.rejects.total == 0
    _, q, qd, _ = probe.arrays()
    np.testing.assert_array_equal(q[0], start)
    # Bounded speed at the output, all the way; the ramp is a minimum-jerk move peaking at
    # startup_max_velocity_rad_s (the spline through its samples adds a little).
    peak = float(np.max(np.abs(qd)))
    print(f'ramp: peak speed {peak:.4f} rad/s (limit {max_speed})')
    assert peak <= 1.03 * max_speed
    assert peak >= 0.8 * max_speed  # it did use the allowed speed: a ramp, not a crawl
    # Then the policy's chunks take over near the pose, smoothly.
    assert len(outcomes) >= 3 and not any(o.ramp for o in outcomes[1:])
    np.testing.assert_allclose(q[-1], pose, atol=0.03)
    assert_continuous(recorder, probe, qd_step=0.06)
    assert_within_eps(outcomes[1:])


# --------------------------------------------------------------------------------- limits
LOWER = [-1.0, -0.1, -1.0]
UPPER = [0.3, 1.0, 1.0]


class PushingAgainstLimits:
    """The stream's motion, but targets up to 15 mrad past the limits (within tolerance)."""

    def __init__(self, overshoot=0.015):
        self.stream = Biased(bias=0.005)
        self.overshoot = overshoot

    def __call__(self, t_obs):
        return np.clip(self.stream(t_obs), np.array(LOWER) - self.overshoot,
                       np.array(UPPER) + self.overshoot)


def test_position_limits_hold_at_the_output_while_the_policy_pushes_against_them(ros_env):
    limits = (Parameter('position_lower_rad', value=LOWER),
              Parameter('position_upper_rad', value=UPPER))
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(
        ros_env, extra=limits, policy_kwargs=kw(infer=PushingAgainstLimits()))
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    injector = ChunkInjector(ros_env)
    run_for(ros_env, clock, 1.5)

    # A chunk far beyond a limit (more than limit_tolerance_rad) is a reject, not a clamp.
    t_obs = clock.now_s - 0.02
    beyond = good_actions(t_obs)
    beyond[:, 1] = LOWER[1] - 0.1
    injector.publish(trajectory(t_obs, beyond))
    assert ros_env.spin_until(lambda: receiver.rejects.counts['beyond_limits'] == 1, 5.0)
    run_for(ros_env, clock, 1.5)

    _, q, _, _ = probe.arrays()
    # The policy really pushed: both limited joints sat on their limit.
    assert np.max(q[:, 0]) >= UPPER[0] - 0.002 and np.min(q[:, 1]) <= LOWER[1] + 0.002
    assert np.all(q >= np.array(LOWER)) and np.all(q <= np.array(UPPER))
    command_q = command_arrays(recorder)[0]
    assert np.all(command_q >= np.array(LOWER)) and np.all(command_q <= np.array(UPPER))
    for outcome in outcomes:
        assert np.all(outcome.plan.samples >= np.array(LOWER))
        assert np.all(outcome.plan.samples <= np.array(UPPER))
    print(f'limits: interpolator clamped {interpolator.follower.num_clamped_samples} samples, '
          f'output steps {output_steps(recorder)}')
    assert smoother.timeline.starvation_events == 0
    assert_continuous(recorder)
    assert_within_eps(outcomes)


def joint_speeds_on_free_rows(outcome):
    """Return |x[i+1] - x[i]| / dt of the plan on every difference the QP could change."""
    first = HISTORY_STEPS + outcome.delay_steps
    rows = outcome.plan.samples[first:HISTORY_STEPS + outcome.plan.motion_steps]
    return np.abs(np.diff(rows, axis=0)) / DT


def test_velocity_limits_hold_inside_the_qp_and_infeasible_ones_are_dropped_visibly(ros_env):
    # The stream peaks near 0.45 rad/s; the QP holds QP_VELOCITY_MARGIN (0.9) of the limit,
    # 0.432: it bites, but eps can absorb it (at 0.44, 0.396 in the QP, it cannot).
    limit = 0.48
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(
        ros_env, extra=(Parameter('velocity_limit_rad_s', value=[limit]),),
        policy_kwargs=kw(infer=Biased(bias=0.005)))
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    assert run_until(ros_env, clock, lambda: smoother.accepted >= 3, 3.0)
    run_for(ros_env, clock, 4 * TICK)

    limited = list(outcomes)
    assert {o.smooth.status for o in limited} == {'solved'}
    qp_limit = QP_VELOCITY_MARGIN * limit
    for outcome in limited:
        assert np.max(joint_speeds_on_free_rows(outcome)) <= qp_limit * (1.0 + 1e-6)
    # It bit: the references asked for more than the QP's limit somewhere.
    reference_speed = max(float(np.max(np.abs(np.diff(o.q_ref[o.delay_steps:], axis=0)))) / DT
                          for o in limited)
    assert reference_speed > qp_limit + 0.005
    # And it holds at the 400 Hz output too (the margin covers what the spline adds between
    # samples), without the rate guard.
    _, _, qd, _ = probe.arrays()
    assert np.max(np.abs(qd)) <= limit
    assert interpolator.follower.num_guard_activations == 0

    # The limits are read-only at runtime: nobody on the domain can loosen (or remove) them.
    result, = smoother.set_parameters([Parameter('velocity_limit_rad_s', value=[100.0])])
    assert not result.successful and 'read-only' in result.reason
    assert smoother.timeline.config.velocity_limit_rad_s == (limit,) * 3
    assert_continuous(recorder, probe)
    assert_within_eps(outcomes)


def test_velocity_limits_the_stream_cannot_meet_are_held_visibly(ros_env):
    # A limit the stream cannot meet within eps: the QP is infeasible; the plan tracks the
    # box-only answer within the limits (issue 13: it used to be followed without them), and
    # that is counted and shown. The eps bounds give way there, the limits do not.
    limit = 0.3
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(
        ros_env, extra=(Parameter('velocity_limit_rad_s', value=[limit]),),
        policy_kwargs=kw(infer=Biased(bias=0.005)))
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    diagnostics = DiagnosticsRecorder(ros_env, clock)
    logs = LogCapture(smoother)
    run_for(ros_env, clock, 3.0)
    dropped = [o for o in outcomes if o.smooth.status == RATE_LIMITS_DROPPED]
    assert dropped and smoother.rate_limit_fallbacks == len(dropped)
    assert smoother.qp_fallbacks == 0
    assert logs.having('warning', 'velocity/acceleration limits infeasible for this chunk: '
                       'tracked within them')
    flagged = [s for s in diagnostics.of(': smoother') if s[2] == WARN
               and 'tracked within the infeasible rate limits' in s[3]]
    assert flagged and int(flagged[-1][4]['rate_limit_fallbacks']) >= 1
    # (No acceleration limit: the tracked plan turns its velocity within a step, 3.2 rad/s^2
    # per tick at 400 Hz, which the default 3.0 of a smoothed stream does not allow.)
    assert_continuous(recorder, probe, qdd_step=10.0)
    for outcome in dropped:
        steps = outcome.plan.steps[outcome.delay_steps:outcome.plan.motion_steps]
        assert np.max(np.abs(np.diff(steps, axis=0))) / DT <= limit * (1 + 1e-9)
    _, q, qd, _ = probe.arrays()
    assert np.max(np.abs(qd)) <= limit * (1 + 1e-6)
    assert interpolator.follower.num_guard_activations == 0


# ------------------------------------------------------------------------ runtime re-tuning
def test_runtime_retuning_rejects_invalid_changes_naming_the_field_and_applies_valid_ones(
        ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(ros_env)
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    logs = LogCapture(smoother)
    assert run_until(ros_env, clock, lambda: smoother.accepted >= 2, 3.0)
    run_for(ros_env, clock, 4 * TICK)
    config, plan = smoother.timeline.config, smoother.timeline.plan
    plans, switches = interpolator.plans_received, interpolator.follower.num_switches

    invalid = [
        (Parameter('delay_steps', value=10), ('delay_steps', 'blend_end_steps')),
        (Parameter('blend_end_steps', value=4), ('blend_end_steps', 'delay_steps')),
        (Parameter('eps_path_rad', value=[0.003, -0.001, 0.003]), ('eps_path_rad',)),
        (Parameter('eps_blend_rad', value=[0.02, 0.02]), ('eps_blend_rad', '3 values')),
        (Parameter('chunk_length_steps', value=11), ('chunk_length_steps',)),
        (Parameter('joint_names', value=['a', 'b', 'c']), ('joint_names',)),
    ]
    for parameter, words in invalid:
        result, = smoother.set_parameters([parameter])
        assert not result.successful, parameter.name
        for word in words:
            assert word in result.reason, (parameter.name, result.reason)
    # Nothing changed: same configuration, same plan, nothing sent to the interpolator.
    assert smoother.timeline.config is config
    assert smoother.get_parameter('delay_steps').value == 5
    assert list(smoother.get_parameter('eps_path_rad').value) == [0.003]
    assert smoother.timeline.plan is plan
    # Read-only and range violations are rclpy's own (the caller gets the reason); the
    # cross-field and per-element checks are the node's, and it logs them.
    assert len(logs.having('warning', 'rejected parameter change: ')) == 4

    # A valid change through the node's set_parameters service (what `ros2 param set` calls).
    client_node = ros_env.create_node('param_client')
    client = client_node.create_client(SetParameters, '/lipo_smoother/set_parameters')
    assert client.wait_for_service(timeout_sec=10.0)
    request = SetParameters.Request(
        parameters=[Parameter('eps_path_rad', value=[0.001]).to_parameter_msg()])
    response = spin_future(ros_env.executor, client.call_async(request), 10.0)
    assert [r.successful for r in response.results] == [True]
    assert smoother.timeline.config.eps_path_rad == (0.001,) * 3
    assert logs.having('info', 'parameters updated; they apply from the next chunk')
    # The running plan is untouched until the next chunk.
    assert smoother.timeline.plan is plan
    assert (interpolator.plans_received, interpolator.follower.num_switches) == (plans, switches)

    changed_at = len(outcomes)
    run_for(ros_env, clock, 1.5)
    assert len(outcomes) > changed_at
    for index, outcome in enumerate(outcomes):
        path = outcome.eps_bound[outcome.blend_end_steps + 1:]
        np.testing.assert_array_equal(path, 0.003 if index < changed_at else 0.001)
    assert_continuous(recorder, probe)
    assert_within_eps(outcomes)


# -------------------------------------------------------------------------- solver failure
class FailingSolver:
    """Wraps the real solver and reports a failure (eps = 0) for the next ``count`` solves."""

    def __init__(self, solver, count, status='fallback_injected'):
        self.solver = solver
        self.count = count
        self.status = status

    def prepare(self, *args):
        self.solver.prepare(*args)

    def solve(self, x_ref, free_from, eps_lower, eps_upper):
        result = self.solver.solve(x_ref, free_from, eps_lower, eps_upper)
        if self.count <= 0:
            return result
        self.count -= 1
        return dataclasses.replace(result, eps=np.zeros_like(result.eps), status=self.status,
                                   used_fallback=True)


def check_fallback_plans(outcomes):
    """Return the fallback outcomes after checking each follows q_ref exactly."""
    fallbacks = [o for o in outcomes if o.smooth is not None and o.smooth.used_fallback]
    for outcome in fallbacks:
        np.testing.assert_array_equal(outcome.plan.steps[:outcome.plan.motion_steps],
                                      outcome.q_ref)
    return fallbacks


def test_solver_failure_falls_back_to_q_ref_counted_and_shown(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(
        ros_env, policy_kwargs=kw(infer=Biased(bias=0.01)))
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    diagnostics = DiagnosticsRecorder(ros_env, clock)
    metrics = MetricsRecorder(ros_env)
    assert wait_for_matched(ros_env.executor, metrics.subscription, 10.0)
    logs = LogCapture(smoother)
    assert run_until(ros_env, clock, lambda: smoother.accepted >= 1, 1.0)
    smoother.timeline._smoother = FailingSolver(smoother.timeline._smoother, 2)
    run_for(ros_env, clock, 2.2)

    fallbacks = check_fallback_plans(outcomes)
    assert len(fallbacks) == 2 == smoother.qp_fallbacks
    assert logs.having('warning', 'QP fallback to the blended reference: fallback_injected')
    assert smoother.diagnostics_values()['qp_fallbacks'] == 2
    flagged = [s for s in diagnostics.of(': smoother') if s[2] == WARN
               and s[3].endswith('QP fallbacks')]
    assert flagged and flagged[-1][4]['qp_fallbacks'] == '2'
    ros_env.spin_until(lambda: len(metrics.rows) >= smoother.accepted, 5.0)
    assert [row['qp_fallback'] for row in metrics.rows] == [
        float(o.smooth.used_fallback) for o in outcomes]
    # q_ref is the blended reference: continuous, just not jerk-optimal.
    assert_continuous(recorder, probe, qdd_step=10.0)
    assert_within_eps(outcomes)


def test_a_solver_time_budget_too_small_falls_back_to_q_ref_and_is_counted(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(
        ros_env, extra=(Parameter('solver_time_limit_s', value=1e-5),))
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    run_for(ros_env, clock, 1.5)
    # Every QP hits the budget: an answer that gained nothing falls back to q_ref, one that
    # did is used (a finished answer is never thrown away for the clock); both are counted.
    fallbacks = check_fallback_plans(outcomes)
    statuses = [o.smooth.status for o in outcomes]
    assert len(outcomes) >= 2
    assert set(statuses) <= {'fallback_time_limit', 'solved_time_limited'}, statuses
    assert len(fallbacks) == smoother.qp_fallbacks == statuses.count('fallback_time_limit')
    assert smoother.qp_time_limited == statuses.count('solved_time_limited')
    assert smoother.diagnostics_values()['qp_time_limited'] == smoother.qp_time_limited
    assert_continuous(recorder, probe, qdd_step=10.0)


# --------------------------------------------------------------------------- observability
def test_diagnostics_at_1hz_from_every_node_and_metrics_per_accepted_chunk(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(ros_env)
    outcomes = record_outcomes(smoother)
    diagnostics = DiagnosticsRecorder(ros_env, clock)
    metrics = MetricsRecorder(ros_env)
    injector = ChunkInjector(ros_env)
    assert wait_for_matched(ros_env.executor, metrics.subscription, 10.0)
    run_for(ros_env, clock, 1.2)
    bad = good_actions(clock.now_s)
    bad[4, 0] = np.nan
    injector.publish(trajectory(clock.now_s, bad))
    assert ros_env.spin_until(lambda: receiver.rejects.total == 1, 5.0)
    run_for(ros_env, clock, 3.0)
    spin_pending(ros_env.executor)

    smoother_status = diagnostics.of(': smoother')
    receiver_status = diagnostics.of(': chunks')
    interpolator_status = diagnostics.of(': interpolator')
    for statuses in (smoother_status, receiver_status, interpolator_status):
        times = np.array([s[0] for s in statuses])
        # A diagnostics timer that was due when sim time jumped from 0 to the first /clock
        # fires at once, at start-up: whether it was due depends on when the node's clock
        # was attached to the chain's one time source (bringup.share_time_source; with the
        # raw ClockTimeSource the receiver's and interpolator's timers are, in some runs).
        # After it, every status is one period after the last.
        if times.size > 1 and times[1] - times[0] < 1.0 - 1e-6:
            assert times[0] <= START_S + 2 * TICK, times
            times = times[1:]
        assert len(times) >= 4
        np.testing.assert_allclose(np.diff(times), 1.0, atol=1e-6)
    values = smoother_status[-1][4]
    for key in ('latency_last_s', 'latency_estimate_s', 'solve_time_p50_ms',
                'solve_time_p99_ms', 'eps_on_bound_fraction', 'qp_fallbacks',
                'starvation_events', 'chunks_received', 'chunks_superseded'):
        assert key in values, key
    assert abs(float(values['latency_last_s']) - 0.1) <= TICK
    assert 0.0 < float(values['solve_time_p50_ms']) <= float(values['solve_time_p99_ms'])
    assert 0.0 <= float(values['eps_on_bound_fraction']) <= 1.0
    assert values['starvation_events'] == '0' and values['qp_fallbacks'] == '0'
    assert all(s[2] == OK and s[3] == 'smoothing' for s in smoother_status
               if s[0] > START_S + 0.5)
    # The receiver shows rejects by reason, and WARNs for the period that had one only.
    assert receiver_status[-1][4]['rejected_non_finite'] == '1'
    levels = [s[2] for s in receiver_status]
    assert levels.count(WARN) == 1 and levels[-1] == OK
    # The interpolator reports its tick statistics (jitter), OK while streaming at 400 Hz.
    last = interpolator_status[-1][4]
    for key in ('rate_hz', 'period_p50_ms', 'period_p99_ms', 'period_max_ms', 'plan_switches',
                'clamped_samples'):
        assert key in last, key
    assert all(s[2] == OK for s in interpolator_status[1:])

    # /lipo/metrics: one message per accepted chunk, labelled, matching what was accepted.
    ros_env.spin_until(lambda: len(metrics.rows) >= len(outcomes), 5.0)
    assert len(metrics.rows) == len(outcomes) == smoother.accepted >= 4
    assert set(metrics.rows[0]) == set(METRIC_NAMES)
    for row, outcome in zip(metrics.rows, outcomes):
        assert row['latency_s'] == outcome.latency_s
        assert row['delay_steps'] == outcome.delay_steps
        assert row['blend_end_steps'] == outcome.blend_end_steps
        assert 0.0 <= row['max_eps_ratio'] <= 1.0 + 1e-9


# ---------------------------------------------------------------------- operator services
def call(env, node, srv_type, name, request):
    """Call a service from a client node spun by the test's executor; return the response."""
    client = node.create_client(srv_type, name)
    assert client.wait_for_service(timeout_sec=10.0)
    return spin_future(env.executor, client.call_async(request), 10.0)


def test_hold_brings_the_arm_to_rest_ignores_chunks_and_resume_moves_again(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = closed_loop_chain(ros_env)
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    injector = ChunkInjector(ros_env)
    diagnostics = DiagnosticsRecorder(ros_env, clock)
    operator = ros_env.create_node('operator')
    # A resume without a hold changes nothing, not even for the chunk in flight right now.
    assert run_until(ros_env, clock, lambda: smoother.accepted >= 1
                     and len(policy.requests) > len(policy.sent), 2.0)
    requests = smoother.requests_sent
    response = call(ros_env, operator, Trigger, '/lipo_smoother/resume', Trigger.Request())
    assert response.success and response.message == 'was not holding'
    assert run_until(ros_env, clock, lambda: smoother.accepted >= 2, 1.0)
    assert smoother.rejects.total == 0 and smoother.requests_sent == requests

    # Hold between chunks (none in flight), so the only 'holding' reject is the injected one.
    run_for(ros_env, clock, 4 * TICK)
    assert smoother.last_state == STATE_MOVING

    response = call(ros_env, operator, Trigger, '/lipo_smoother/hold', Trigger.Request())
    assert response.success and 'stopping smoothly' in response.message
    hold_s = clock.now_s
    run_for(ros_env, clock, 1.0)
    # A chunk during the hold is ignored and counted.
    accepted = smoother.accepted
    injector.publish(trajectory(clock.now_s - 0.02, good_actions(clock.now_s - 0.02)))
    assert ros_env.spin_until(lambda: smoother.rejects.counts['holding'] == 1, 5.0)
    run_for(ros_env, clock, 0.5)
    assert smoother.accepted == accepted and smoother.timeline.holding
    assert smoother.diagnostics_values()['holding'] is True
    rest_s = at_rest_from(probe, hold_s)
    assert rest_s is not None and rest_s <= hold_s + 1.0
    # At rest one stop tail after the committed part: lookahead, the spline's two steps, the
    # step in progress, the tail and its two resting samples.
    config = smoother.timeline.config
    assert smoother.timeline.plan.rest_time_s <= hold_s + config.commit_lookahead_s + (
        config.stop_tail_steps + 5) * DT
    held = probe.arrays(rest_s)[1][-1]
    during = [s for s in diagnostics.of(': smoother') if s[0] > hold_s]
    assert during and all((s[2], s[3], s[4]['holding']) == (WARN, 'operator hold', 'True')
                          for s in during)

    response = call(ros_env, operator, Trigger, '/lipo_smoother/resume', Trigger.Request())
    # The harness's joint state is from the start (stale): resumed without re-anchoring.
    assert response.success and response.message.startswith('resumed: requesting chunks')
    resume_s = clock.now_s
    # Stale: observed during the hold, before the resume; the plan origin is the resume.
    stale_obs = resume_s - 0.2
    injector.publish(trajectory(stale_obs, held + good_actions(stale_obs) - good_actions(
        stale_obs, steps=1)[0]))
    assert ros_env.spin_until(lambda: smoother.rejects.counts['stale'] == 1, 5.0)
    run_for(ros_env, clock, 1.5)
    assert smoother.accepted > accepted and not smoother.timeline.holding
    assert smoother.last_state == STATE_MOVING
    t, q, qd, _ = probe.arrays(resume_s)
    first_move = np.nonzero(np.any(qd != 0.0, axis=1))[0][0]
    np.testing.assert_allclose(q[first_move], held, atol=1e-4)
    assert_continuous(recorder, probe)
    assert_within_eps(outcomes)


def test_bypass_switches_without_a_jump_and_passes_the_raw_chunk_after_the_frozen_window(
        ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = unhurried_chain(
        ros_env, extra=(Parameter('allow_bypass', value=True),),
        policy_kwargs=kw(infer=Biased(bias=0.01)))
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    operator = ros_env.create_node('operator')
    # Switch between chunks (none in flight), so that which chunk is bypassed is certain.
    assert run_until(ros_env, clock, lambda: smoother.accepted >= 2, 2.0)
    run_for(ros_env, clock, 4 * TICK)

    switches = interpolator.follower.num_switches
    response = call(ros_env, operator, SetBool, '/lipo_smoother/bypass', SetBool.Request(
        data=True))
    assert response.success and response.message.startswith('bypass on')
    assert smoother.diagnostics_values()['bypass'] is True
    assert interpolator.follower.num_switches == switches  # the switch itself moves nothing
    bypass_from = len(outcomes)
    assert run_until(ros_env, clock, lambda: len(outcomes) >= bypass_from + 2, 3.0)
    run_for(ros_env, clock, 4 * TICK)
    response = call(ros_env, operator, SetBool, '/lipo_smoother/bypass', SetBool.Request(
        data=False))
    assert response.success and response.message.startswith('bypass off')
    bypass_to = len(outcomes)
    assert run_until(ros_env, clock, lambda: len(outcomes) >= bypass_to + 1, 2.0)
    run_for(ros_env, clock, 0.5)

    assert bypass_to - bypass_from >= 2 and len(outcomes) - bypass_to >= 1
    for outcome in outcomes[bypass_from:bypass_to]:
        frozen = outcome.delay_steps + 1
        steps = outcome.plan.steps
        assert outcome.smooth is None
        np.testing.assert_array_equal(steps[frozen:outcome.plan.motion_steps],
                                      outcome.q_new[frozen:])
    for outcome in outcomes[:bypass_from] + outcomes[bypass_to:]:
        assert outcome.smooth is not None and not outcome.smooth.used_fallback
    # No jump at either switch. The raw chunks themselves step by up to 2 x bias between
    # chunks, which the bypassed output reproduces: the looser limits are for that.
    print(f'bypass: output steps {output_steps(recorder)}')
    assert_continuous(recorder, probe, qd_step=0.1, qdd_step=15.0)
    assert_within_eps(outcomes[:bypass_from] + outcomes[bypass_to:])
