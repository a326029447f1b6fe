"""The parameter table, the YAML files and the descriptors every node declares."""

import glob
import os

from lipo_ros.nodes.bringup import make_chain
from lipo_ros.parameters import (config_from_values, DOUBLE, DOUBLE_ARRAY, INT,
                                 INTERPOLATOR_PARAMETERS, LIPO_PARAMETERS, load_parameters_yaml,
                                 output_group_specs, output_groups_from_values,
                                 RECEIVER_PARAMETERS, SMOOTHER_PARAMETERS)
import pytest
from rcl_interfaces.msg import ParameterType

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ALL_SPECS = LIPO_PARAMETERS + RECEIVER_PARAMETERS + SMOOTHER_PARAMETERS + INTERPOLATOR_PARAMETERS


def test_every_spec_has_a_description_and_numeric_ones_a_range():
    for spec in ALL_SPECS:
        assert spec.description.endswith('.'), spec.name
        if spec.kind in (INT, DOUBLE, DOUBLE_ARRAY):
            assert spec.low is not None and spec.low < spec.high, spec.name


@pytest.mark.parametrize('path', sorted(glob.glob(os.path.join(REPO, 'config', '*.yaml'))))
def test_shipped_yaml_files_give_valid_configs_and_name_only_known_parameters(path):
    values = load_parameters_yaml(path, 'lipo_smoother')
    known = {spec.name for spec in ALL_SPECS} | {'use_sim_time'}
    known |= {spec.name for group in values.get('output_groups', [])
              for spec in output_group_specs(group)}
    assert set(values) <= known, set(values) - known
    config = config_from_values(values)
    assert config.num_joints == len(values['joint_names'])
    assert output_groups_from_values(values, config.joint_names)   # a partition, or raises


def test_default_yaml_equals_the_built_in_defaults():
    values = load_parameters_yaml(os.path.join(REPO, 'config', 'lipo.yaml'), 'lipo_smoother')
    for spec in ALL_SPECS:
        if spec.name in values:
            assert values[spec.name] == spec.default, spec.name


def test_config_from_values_maps_arrays_and_rules():
    config = config_from_values({'joint_names': ['a', 'b'], 'eps_path_rad': [0.001, 0.002],
                                 'eps_blend_rad': [0.05], 'action_rate_hz': 50.0})
    assert config.eps_path_rad == (0.001, 0.002)
    assert config.eps_blend_rad == (0.05, 0.05)
    assert config.action_period_s == pytest.approx(0.02)
    assert config.position_lower_rad is None
    with pytest.raises(ValueError, match='blend_end_steps: must be > delay_steps'):
        config_from_values({'joint_names': ['a'], 'delay_steps': 10})


def test_yaml_errors_are_specific(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('- just\n- a list\n')
    with pytest.raises(ValueError, match='not a ROS 2 parameters file'):
        load_parameters_yaml(str(bad))
    other = tmp_path / 'other.yaml'
    other.write_text('some_node:\n  ros__parameters:\n    delay_steps: 3\n')
    with pytest.raises(ValueError, match='no ros__parameters'):
        load_parameters_yaml(str(other), 'lipo_smoother')
    assert load_parameters_yaml(str(other), 'some_node') == {'delay_steps': 3}


def test_nodes_declare_every_parameter_with_a_descriptor(ros_env):
    for node in make_chain(context=ros_env.context):
        ros_env.add_node(node)
        names = node._parameters.keys() - {'use_sim_time', 'start_type_description_service'}
        assert names, node.get_name()
        for descriptor in node.describe_parameters(sorted(names)):
            assert descriptor.description, (node.get_name(), descriptor.name)
            if descriptor.type in (ParameterType.PARAMETER_DOUBLE,
                                   ParameterType.PARAMETER_DOUBLE_ARRAY):
                assert descriptor.floating_point_range, descriptor.name
            if descriptor.type == ParameterType.PARAMETER_INTEGER:
                assert descriptor.integer_range, descriptor.name
