"""
The fault campaign, short (issue 13): random bad chunks in every arm state, output checked.

Every 400 Hz command is checked against the configured limits (fault_campaign.check_output).
The first runs measured velocity changes of 0.22-0.26 rad/s in one tick (about 100 rad/s^2)
with a 20 rad/s^2 limit; traced (seeds 100-107, 250 chunks each, every tick over a limit
attributed to the plan and spline in force) to:

1. plans whose samples broke the limits: a chunk the rate-limited QP could not bring within
   them (status solved_without_rate_limits, most often a chunk with one outlier sample, e.g. a
   subnormal among real values) was followed without them: seed 103, 8.8 rad/s and
   535 rad/s^2 at 400 Hz (the worst tick in every limits-on run). Now tracked within the
   limits (core/timeline.py; test_core_timeline, test_output_limits);
2. the quintic through samples held at exactly the limits overshooting them between samples:
   21.5-25 rad/s^2 and 2.01 rad/s on plans solved with the limits, also in the connecting
   segment of a switch and in a stop tail after motion at the limit. Now solved at 0.9 / 0.75
   of them (test_output_limits);
3. not seen in the campaign but found on the way: a reset while moving (a clock jump) held the
   last command with zero velocity, a velocity step of the arm's speed in one tick
   (test_guard).

The interpolator's rate guard (core/guard.py) is the last guard for whatever remains (one
activation in seed 103 after the fixes: the frozen part of a plan 2 % over the acceleration
limit); its activations are reported.
"""

from fault_campaign import Campaign, check_output
from hypothesis import given, HealthCheck, Phase, settings, strategies as st
from ros_helpers import ros_test_env

# Per example: chunks over the real topics, 20 in each arm state in turn. The full 10 000
# run is benchmarks/fault_campaign.py.
CHUNKS_PER_RUN = 120


# No shrinking: one example is a whole campaign (15 s); a failure reports its seed.
@settings(max_examples=4, deadline=None, derandomize=True,
          phases=[Phase.explicit, Phase.generate],
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.integers(0, 2 ** 31), st.booleans())
def test_random_chunks_in_every_arm_state_never_crash_jump_or_leave_the_limits(seed, limits):
    with ros_test_env() as env:
        campaign = Campaign(env, seed, limits)
        campaign.run(CHUNKS_PER_RUN)
        result = check_output(campaign)
        rejects = campaign.rejects()
        # Most random chunks are rejected, each with a reason; none made the node fail.
        assert sum(rejects.values()) >= CHUNKS_PER_RUN // 2, rejects
        assert rejects['internal_error'] == 0, rejects
        assert result['limit_violations'] == 0
