"""The parameter table, the YAML files and the descriptors every node declares."""

import glob
import os

from lipo_ros.nodes.bringup import make_chain
from lipo_ros.parameters import (config_from_values, DOUBLE, DOUBLE_ARRAY, INT,
                                 INTERPOLATOR_PARAMETERS, LIPO_PARAMETERS, load_parameters_yaml,
                                 RECEIVER_PARAMETERS, SMOOTHER_PARAMETERS)
import pytest
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.parameter import parameter_value_to_python
from ros_helpers import spin_future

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
    assert set(values) <= known, set(values) - known
    config = config_from_values(values)
    assert config.num_joints == len(values['joint_names'])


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


def _plain(value):
    """Return array values (lists, tuples, array.array, numpy) as lists, others unchanged."""
    return list(value) if hasattr(value, '__len__') and not isinstance(value, str) else value


def _dump_parameters(ros_env, client_node, node):
    """Do what ``ros2 param dump`` does: list every name, then get every value; return both."""
    base = node.get_fully_qualified_name()
    lister = client_node.create_client(ListParameters, f'{base}/list_parameters')
    getter = client_node.create_client(GetParameters, f'{base}/get_parameters')
    for client in (lister, getter):
        assert ros_env.spin_until(client.service_is_ready, 10.0), client.srv_name
    listed = spin_future(ros_env.executor, lister.call_async(ListParameters.Request()), 10.0)
    names = list(listed.result.names)
    answer = spin_future(ros_env.executor,
                         getter.call_async(GetParameters.Request(names=names)), 10.0)
    return names, list(answer.values)


@pytest.mark.parametrize('yaml_name', ['lipo.yaml', 'arm6_gripper.yaml'])
def test_parameter_services_return_every_value(ros_env, yaml_name):
    # rclpy answers get_parameters with an empty list if any requested parameter is unset, so
    # one array declared by type only hid every parameter from ros2 param dump and rqt.
    path = os.path.join(REPO, 'config', yaml_name)
    nodes = [ros_env.add_node(node) for node in make_chain(
        context=ros_env.context, cli_args=['--ros-args', '--params-file', path])]
    client_node = ros_env.create_node('param_dump_client')
    expected = load_parameters_yaml(path, 'lipo_smoother')
    for node in nodes:
        names, values = _dump_parameters(ros_env, client_node, node)
        own = {spec.name for spec in ALL_SPECS if node.has_parameter(spec.name)}
        assert own <= set(names), (node.get_name(), own - set(names))
        assert len(values) == len(names), (node.get_name(), len(values), len(names))
        for name, value in zip(names, values):
            assert value.type != ParameterType.PARAMETER_NOT_SET, (node.get_name(), name)
        by_name = {name: _plain(parameter_value_to_python(value))
                   for name, value in zip(names, values)}
        for name in own & set(expected):
            assert by_name[name] == expected[name], (node.get_name(), name)
        for name in own - set(expected):
            spec = next(spec for spec in ALL_SPECS if spec.name == name)
            assert by_name[name] == spec.default, (node.get_name(), name)
