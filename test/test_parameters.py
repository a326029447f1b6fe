"""The parameter table, the YAML files and the descriptors every node declares."""

import glob
import os

from diagnostic_msgs.msg import DiagnosticArray
from lipo_ros.nodes.bringup import make_chain
from lipo_ros.parameters import (config_from_values, DOUBLE, DOUBLE_ARRAY, INT,
                                 INTERPOLATOR_PARAMETERS, LIPO_PARAMETERS, load_parameters_yaml,
                                 NODE_PARAMETERS, output_group_specs,
                                 output_groups_from_values, RECEIVER_PARAMETERS,
                                 SMOOTHER_PARAMETERS)
from node_harness import chain, run_for, TICK
import numpy as np
from numpy.testing import assert_allclose
import pytest
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.parameter import Parameter, parameter_value_to_python
from ros_helpers import spin_future

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ALL_SPECS = (LIPO_PARAMETERS + RECEIVER_PARAMETERS + SMOOTHER_PARAMETERS + INTERPOLATOR_PARAMETERS
             + NODE_PARAMETERS)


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


def _set(node, name, value):
    return node.set_parameters([Parameter(name, value=value)])[0]


def test_a_shared_parameter_set_on_one_chain_node_applies_to_every_node(ros_env):
    receiver, smoother, interpolator = [ros_env.add_node(node) for node in make_chain(
        context=ros_env.context, parameter_overrides=[
            Parameter('joint_names', value=['a', 'b']),
            Parameter('position_lower_rad', value=[-1.0, -2.0]),
            Parameter('position_upper_rad', value=[1.0, 2.0])])]
    assert _set(smoother, 'eps_path_rad', [0.005, 0.004]).successful
    assert _set(interpolator, 'eps_blend_rad', [0.01, 0.015]).successful
    assert _set(receiver, 'max_future_stamp_s', 0.02).successful
    for node in (receiver, smoother, interpolator):
        assert list(node.get_parameter('eps_path_rad').value) == [0.005, 0.004], node.get_name()
        config = node.parameters.config
        assert config.eps_path_rad == (0.005, 0.004), node.get_name()
        assert config.eps_blend_rad == (0.01, 0.015), node.get_name()
        assert config.position_lower_rad == (-1.0, -2.0), node.get_name()
        assert config.position_upper_rad == (1.0, 2.0), node.get_name()
        assert config.max_future_stamp_s == 0.02, node.get_name()
        # The limits are the safety envelope: read-only on every node.
        assert not _set(node, 'position_upper_rad', [5.0, 5.0]).successful, node.get_name()
    assert smoother.timeline.config.position_upper_rad == (1.0, 2.0)
    # What the limits are for on each node: the receiver clamps chunks, the interpolator its
    # output, so a command outside them never reaches the controller.
    interpolator.follower.reset(0.0, [0.0, 0.0])
    interpolator.follower.set_plan(0.0, 0.0, 0.1, np.full((20, 2), 5.0))
    assert interpolator.follower.sample(0.5)[0].tolist() == [1.0, 2.0]
    # A change that breaks a rule is refused as a whole: no node takes it.
    result = _set(receiver, 'delay_steps', 12)
    assert not result.successful and 'blend_end_steps' in result.reason
    for node in (receiver, smoother, interpolator):
        assert node.get_parameter('delay_steps').value == 5, node.get_name()
        assert node.parameters.config.delay_steps == 5, node.get_name()


def test_parameters_that_cannot_change_at_runtime_are_read_only(ros_env):
    # The interpolator builds its command encoder with the point lead once: a change that is
    # accepted but ignored would mislead (the lead stays what it was at start-up).
    interpolator = ros_env.add_node(make_chain(context=ros_env.context)[2])
    result = _set(interpolator, 'point_time_from_start_s', 0.01)
    assert not result.successful and 'read-only' in result.reason
    assert interpolator.get_parameter('point_time_from_start_s').value == 0.0025


def test_a_new_diagnostics_period_takes_effect(ros_env):
    receiver, smoother, interpolator, policy, clock, recorder = chain(ros_env)
    statuses = []
    listener = ros_env.create_node('diagnostics_listener')
    listener.create_subscription(
        DiagnosticArray, '/diagnostics',
        lambda msg: statuses.extend((clock.now_s, s.name) for s in msg.status), 50)
    assert _set(smoother, 'diagnostics_period_s', 0.2).successful
    changed_s = clock.now_s
    run_for(ros_env, clock, 1.5)
    times = np.array([t for t, name in statuses if name.endswith('smoother')])
    times = times[times > changed_s + 0.25]      # after the first period at the new rate
    assert len(times) >= 5, times
    assert_allclose(np.diff(times), 0.2, atol=2 * TICK)
