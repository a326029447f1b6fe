"""The fault campaign, short (issue 13): random bad chunks in every arm state, output checked."""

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
