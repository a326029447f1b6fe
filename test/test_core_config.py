"""LipoConfig validation: each rule names the field it protects."""

from lipo_ros.core.config import LipoConfig
import numpy as np
import pytest

JOINTS = ('j1', 'j2', 'j3')


def kw(**values):
    return values


def make(**changes):
    return LipoConfig(joint_names=JOINTS, **changes)


def test_defaults_follow_the_paper_step_counts():
    config = make()
    assert (config.chunk_length_steps, config.delay_steps, config.blend_end_steps) == (50, 5, 10)
    assert config.action_period_s == pytest.approx(1 / 30)
    assert config.eps_blend_rad == (0.02,) * 3
    assert config.eps_path_rad == (0.003,) * 3


@pytest.mark.parametrize('changes, field, rule', [
    (kw(blend_end_steps=5), 'blend_end_steps', 'must be > delay_steps'),
    (kw(blend_end_steps=4), 'blend_end_steps', 'must be > delay_steps'),
    (kw(chunk_length_steps=11), 'chunk_length_steps', 'too short for the blend zone'),
    (kw(eps_blend_rad=-0.1), 'eps_blend_rad', 'must be >= 0'),
    (kw(eps_path_rad=float('nan')), 'eps_path_rad', 'must be finite'),
    (kw(eps_path_rad=(0.1, 0.2)), 'eps_path_rad', 'needs 3 values'),
    (kw(eps_path_rad='abc'), 'eps_path_rad', 'one number per joint'),
    (kw(delay_steps=-1), 'delay_steps', 'must be >= 0'),
    (kw(task_space_tolerance_mm=-1.0), 'task_space_tolerance_mm', 'must be >= 0'),
    (kw(delay_steps=2.5), 'delay_steps', 'must be an integer'),
    (kw(action_period_s=0.0), 'action_period_s', 'must be > 0'),
    (kw(action_period_s=float('inf')), 'action_period_s', 'finite number'),
    (kw(passthrough_joints=('gripper',)), 'passthrough_joints', 'not in joint_names'),
    (kw(passthrough_joints=JOINTS), 'passthrough_joints', 'at least one joint'),
    (kw(position_lower_rad=(0, 0, 0)), 'position_lower_rad', 'or neither'),
    (kw(position_lower_rad=(0, 1, 0), position_upper_rad=(1, 1, 1)), 'position_lower_rad',
     "must be < position_upper_rad, not for ['j2']"),
    (kw(velocity_limit_rad_s=0.0), 'velocity_limit_rad_s', 'must be > 0'),
    (kw(stop_tail_steps=2), 'stop_tail_steps', 'must be >= 3'),
    (kw(execution_horizon_steps=51), 'execution_horizon_steps', 'in [1, chunk_length_steps]'),
    (kw(qp_max_rounds=0), 'qp_max_rounds', 'must be in [1, 10]'),
    (kw(qp_max_rounds=1.5), 'qp_max_rounds', 'must be an integer'),
])
def test_invalid_values_name_field_and_rule(changes, field, rule):
    with pytest.raises(ValueError) as error:
        make(**changes)
    message = str(error.value)
    assert message.startswith(field + ':')
    assert rule in message


def test_joint_names_must_be_unique_and_present():
    with pytest.raises(ValueError, match='joint_names: must be unique'):
        LipoConfig(joint_names=('a', 'a'))
    with pytest.raises(ValueError, match='joint_names: must name at least one joint'):
        LipoConfig(joint_names=())


def test_per_joint_values_and_mask():
    config = make(eps_path_rad=[0.001, 0.002, 0.003], passthrough_joints=['j3'],
                  position_lower_rad=[-1, -2, -3], position_upper_rad=[1, 2, 3])
    np.testing.assert_array_equal(config.array('eps_path_rad'), [0.001, 0.002, 0.003])
    np.testing.assert_array_equal(config.smoothed_joint_mask, [True, True, False])
    assert config.has_position_limits
    assert isinstance(config.passthrough_joints, tuple)


def test_config_is_frozen_and_replace_revalidates():
    config = make()
    with pytest.raises(Exception):
        config.delay_steps = 3
    assert config.replace(delay_steps=3).delay_steps == 3
    with pytest.raises(ValueError, match='blend_end_steps'):
        config.replace(delay_steps=10)
