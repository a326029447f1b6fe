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


# Every scalar rule at its boundary: the last valid value is accepted, the first invalid one is
# rejected with the exact message (field, colon, rule) that the node logs at start-up.
@pytest.mark.parametrize('field, valid, invalid, message', [
    ('action_period_s', 1e-3, 0.0, 'action_period_s: must be > 0'),
    ('delay_steps', 0, -1, 'delay_steps: must be >= 0'),
    ('min_blend_steps', 1, 0, 'min_blend_steps: must be >= 1'),
    ('chunk_length_steps', 12, 11, 'chunk_length_steps: must be > blend_end_steps + 1 (11): '
     'the chunk is too short for the blend zone'),
    ('execution_horizon_steps', 1, 0, 'execution_horizon_steps: '
     'must be in [1, chunk_length_steps]'),
    ('execution_horizon_steps', 50, 51, 'execution_horizon_steps: '
     'must be in [1, chunk_length_steps]'),
    ('request_margin_s', 0.0, -1e-3, 'request_margin_s: must be >= 0'),
    ('request_timeout_s', 1e-3, 0.0, 'request_timeout_s: must be > 0'),
    ('initial_latency_s', 0.0, -1e-3, 'initial_latency_s: must be >= 0'),
    ('latency_window', 1, 0, 'latency_window: must be >= 1'),
    ('latency_percentile', 0.5, 0.0, 'latency_percentile: must be in (0, 100]'),
    ('latency_percentile', 100.0, 100.5, 'latency_percentile: must be in (0, 100]'),
    ('commit_lookahead_s', 0.0, -1e-3, 'commit_lookahead_s: must be >= 0'),
    ('command_lead_s', 0.0, -1e-3, 'command_lead_s: must be >= 0'),
    ('stop_tail_steps', 3, 2, 'stop_tail_steps: must be >= 3 to bring velocity and '
     'acceleration to zero'),
    ('max_future_stamp_s', 0.0, -1e-3, 'max_future_stamp_s: must be >= 0'),
    ('max_chunk_jump_rad', 1e-3, 0.0, 'max_chunk_jump_rad: must be > 0'),
    ('limit_tolerance_rad', 0.0, -1e-3, 'limit_tolerance_rad: must be >= 0'),
    ('startup_max_velocity_rad_s', 1e-3, 0.0, 'startup_max_velocity_rad_s: must be > 0'),
    ('max_abs_position_rad', 1e-3, 0.0, 'max_abs_position_rad: must be > 0'),
    ('max_ramp_distance_rad', 1e-3, 0.0, 'max_ramp_distance_rad: must be > 0'),
    ('max_ramp_duration_s', 1e-3, 0.0, 'max_ramp_duration_s: must be > 0'),
    ('startup_max_acceleration_rad_s2', 1e-3, 0.0, 'startup_max_acceleration_rad_s2: must be > 0'),
    ('transition_max_velocity_rad_s', 1e-3, 0.0, 'transition_max_velocity_rad_s: must be > 0'),
    ('transition_max_acceleration_rad_s2', 1e-3, 0.0,
     'transition_max_acceleration_rad_s2: must be > 0'),
    ('solver_time_limit_s', 1e-4, 0.0, 'solver_time_limit_s: must be > 0'),
    ('qp_max_rounds', 1, 0, 'qp_max_rounds: must be in [1, 10]'),
    ('qp_max_rounds', 10, 11, 'qp_max_rounds: must be in [1, 10]'),
    ('task_space_tolerance_mm', 0.0, -1e-3, 'task_space_tolerance_mm: must be >= 0 '
     '(0 = report only)'),
    ('velocity_limit_rad_s', 0.5, 0.0, 'velocity_limit_rad_s: must be > 0 for every joint'),
    ('acceleration_limit_rad_s2', (1.0, 0.5, 2.0), (1.0, 0.0, 2.0),
     'acceleration_limit_rad_s2: must be > 0 for every joint'),
])
def test_each_rule_at_its_boundary(field, valid, invalid, message):
    # A 12-step chunk needs an execution horizon that fits in it.
    others = kw(execution_horizon_steps=12) if field == 'chunk_length_steps' else {}
    assert np.all(np.equal(getattr(make(**others, **{field: valid}), field), valid))
    with pytest.raises(ValueError) as error:
        make(**others, **{field: invalid})
    assert str(error.value) == message


def test_blend_zone_rule_and_missing_joints_give_their_exact_message():
    with pytest.raises(ValueError) as error:
        make(blend_end_steps=5)
    assert str(error.value) == ('blend_end_steps: must be > delay_steps (5): the blend zone '
                                '(delay_steps, blend_end_steps] would be empty')
    with pytest.raises(ValueError) as error:
        LipoConfig(joint_names=())
    assert str(error.value) == 'joint_names: must name at least one joint'
    with pytest.raises(ValueError) as error:
        make(position_upper_rad=(1.0, 1.0, 1.0))
    assert str(error.value) == ('position_lower_rad: give both position_lower_rad and '
                                'position_upper_rad, or neither')


def test_limits_are_stored_one_float_per_joint():
    # Scalars and lists given by a launch file end up as per-joint tuples of floats.
    config = LipoConfig(joint_names=[1, 2, 3], velocity_limit_rad_s=2,
                        acceleration_limit_rad_s2=[4, 5, 6], position_lower_rad=[-3, -2, -1],
                        position_upper_rad=-0.5)
    assert config.joint_names == ('1', '2', '3')
    assert config.velocity_limit_rad_s == (2.0, 2.0, 2.0)
    assert config.acceleration_limit_rad_s2 == (4.0, 5.0, 6.0)
    assert config.position_lower_rad == (-3.0, -2.0, -1.0)
    assert config.position_upper_rad == (-0.5, -0.5, -0.5)
    lower, upper = config.position_limits()
    np.testing.assert_array_equal(lower, [-3.0, -2.0, -1.0])
    np.testing.assert_array_equal(upper, [-0.5, -0.5, -0.5])
    assert make().position_limits() == (None, None)


@pytest.mark.parametrize('field', ['position_lower_rad', 'position_upper_rad',
                                   'velocity_limit_rad_s', 'acceleration_limit_rad_s2'])
def test_bad_per_joint_limits_name_their_field(field):
    limits = {'position_lower_rad': -1.0, 'position_upper_rad': 1.0, field: 'abc'}
    with pytest.raises(ValueError) as error:
        make(**limits)
    assert str(error.value) == (f'{field}: must be a number or one number per joint, '
                                "got 'abc'")


def test_per_joint_arrays_are_made_once_read_only_and_float():
    config = make(eps_path_rad=[1, 2, 3])
    array = config.array('eps_path_rad')
    assert config.array('eps_path_rad') is array
    assert array.dtype == float and not array.flags.writeable
    assert not config.smoothed_joint_mask.flags.writeable
