from test_faults_runtime import *
def test_bypass_switches_without_a_jump_and_passes_the_raw_chunk_after_the_frozen_window(
        ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(
        ros_env, extra=UNHURRIED, policy_kwargs=kw(infer=Biased(bias=0.01)))
    probe = OutputProbe(interpolator)
    outcomes = record_outcomes(smoother)
    operator = ros_env.create_node('operator')
    run_for(ros_env, clock, 1.0)

    switches = interpolator.follower.num_switches
    response = call(ros_env, operator, SetBool, '/lipo_smoother/bypass', SetBool.Request(
        data=True))
    assert response.success and response.message.startswith('bypass on')
    assert smoother.diagnostics_values()['bypass'] is True
    assert interpolator.follower.num_switches == switches  # the switch itself moves nothing
    bypass_from = len(outcomes)
    run_for(ros_env, clock, 2.0)
    response = call(ros_env, operator, SetBool, '/lipo_smoother/bypass', SetBool.Request(
        data=False))
    assert response.success and response.message.startswith('bypass off')
    bypass_to = len(outcomes)
    run_for(ros_env, clock, 1.5)

    print('bypass', bypass_from, bypass_to, [(round(o.plan.start_time_s,3), o.smooth is None, o.ramp) for o in outcomes])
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
    # chunks, which the bypassed output reproduces: the looser limits are for that, the
    # smoothed parts meet the normal ones.
    assert_continuous(recorder, probe, qd_step=0.2, qdd_step=30.0)
    smoothed = [c for c, (t, *_) in zip(recorder.commands, probe.samples)
                if t < outcomes[bypass_from].plan.start_time_s]
    assert smoothed
    assert_within_eps(outcomes[:bypass_from] + outcomes[bypass_to:])
