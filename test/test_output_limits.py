"""End to end: chunks that reach the position limits never trip the interpolator's guard."""

from lipo_ros.core.config import LipoConfig
from lipo_ros.offline import OfflineRunner, RecordedChunk
import numpy as np
import pytest

JOINTS = ('j1', 'j2', 'j3')
DT = 1.0 / 30.0


def biased_stream(seed=0, count=6, latency_s=0.1, period_steps=25, bias=0.03, clip_rad=None):
    """
    Chunks of a smooth motion, each with a fresh offset of up to ``bias`` rad per joint.

    ``clip_rad``: the actions clipped to +-clip_rad (clean input at the position limits).
    With period_steps 10 and bias 0.15 the motion reaches 2 rad/s.
    """
    rng = np.random.default_rng(seed)
    phase = np.arange(3) * 0.7
    chunks = []
    for k in range(count):
        obs = 0.5 + k * period_steps * DT
        t = (obs + DT * np.arange(50))[:, None]
        actions = (0.4 * np.sin(1.3 * t + phase) + 0.25 * np.sin(4.0 * t + 2 * phase)
                   + rng.uniform(-bias, bias, 3))
        if clip_rad is not None:
            actions = np.clip(actions, -clip_rad, clip_rad)
        chunks.append(RecordedChunk(arrival_s=obs + latency_s, obs_s=obs, positions=actions))
    return chunks


@pytest.mark.parametrize('limit_rad', [0.55, 0.5, 0.4])
def test_chunks_clipped_to_the_limits_are_followed_without_clamping(limit_rad):
    # Before the limit-aware splines the 400 Hz output passed the limits between knots and the
    # guard clamped 37, 51 and 164 samples here (stopping the joint in one tick each time).
    config = LipoConfig(joint_names=JOINTS, solver_time_limit_s=1.0,
                        position_lower_rad=(-limit_rad,) * 3,
                        position_upper_rad=(limit_rad,) * 3)
    result = OfflineRunner(config).run_recorded(biased_stream(clip_rad=limit_rad))
    assert len(result.accepted) == 6
    assert result.num_clamped_samples == 0
    assert np.all(np.abs(result.q) <= limit_rad)
    # The plans do reach the limits (the test is about something).
    assert np.sum(np.abs(result.q) >= limit_rad - 1e-6) > 50


@pytest.mark.parametrize('seed', range(6))
def test_the_plans_themselves_hold_the_rate_limits_at_400_hz(seed):
    # Issue 13 (a), the sources of the fault campaign's acceleration steps with 2 rad/s and
    # 20 rad/s^2 configured, measured on the plain 400 Hz spline (OfflineRunner: no rate
    # guard): (1) a QP whose rate limits were infeasible was followed without them (status
    # solved_without_rate_limits; here 1.06-1.20x the velocity limit); (2) the QP held the
    # limits exactly on the 30 Hz samples and the quintic between them overshot (here up to
    # 1.21x the acceleration limit on a plan solved with them). Now (1) is tracked within the
    # limits and (2) solved at 0.9 / 0.75 of them: 0.62-0.92x here.
    velocity, acceleration = 2.0, 20.0
    config = LipoConfig(joint_names=JOINTS, solver_time_limit_s=1.0,
                        velocity_limit_rad_s=(velocity,) * 3,
                        acceleration_limit_rad_s2=(acceleration,) * 3)
    stream = biased_stream(seed, count=12, period_steps=10, bias=0.15)   # up to 2 rad/s
    result = OfflineRunner(config).run_recorded(stream)
    assert len(result.accepted) == 12
    assert np.max(np.abs(result.qd)) <= velocity
    assert np.max(np.abs(result.qdd)) <= acceleration
