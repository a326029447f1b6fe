"""The offline task-space command: worst-case deviation over the joint box, and the inverse."""

import io
import os

from lipo_ros.core.kinematics import SerialChain
from lipo_ros.core.task_space import TaskSpaceBound
from lipo_ros.parameters import config_from_values, load_parameters_yaml
from lipo_ros.task_space_tool import main, report, TaskSpaceStudy
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.node import Node
from ros_helpers import reserve_domain_id
import yaml

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
URDF = os.path.join(REPO, 'config', 'arm6_gripper.urdf')
PARAMS = os.path.join(REPO, 'config', 'arm6_gripper.yaml')


def parameters_as_rcl_reads_them(path):
    """Load a params file the way a node started with --params-file does (rcl's parser)."""
    with reserve_domain_id() as domain_id:
        context = Context()
        rclpy.init(args=['--ros-args', '--params-file', str(path)], context=context,
                   domain_id=domain_id)
        try:
            node = Node('lipo_smoother', context=context,
                        automatically_declare_parameters_from_overrides=True)
            values = {name: list(node.get_parameter(name).value)
                      for name in ('eps_blend_rad', 'eps_path_rad')}
            node.destroy_node()
            return values
        finally:
            rclpy.try_shutdown(context=context)


def arm6_study(values=None, samples=4000):
    with open(URDF, encoding='utf-8') as stream:
        chain = SerialChain(stream.read(), 'base_link', 'tool0')
    config = config_from_values(values or load_parameters_yaml(PARAMS, 'lipo_smoother'))
    return TaskSpaceStudy(TaskSpaceBound(chain, config.joint_names), config, samples, 0)


def sampled_worst_mm(bound, eps, lower, upper, seed):
    """Independent check: the bound's maximum over fresh uniform samples of the joint box."""
    q = np.random.default_rng(seed).uniform(lower, upper, size=(20000, len(lower)))
    return 1e3 * np.max(bound.bound_m(q, np.broadcast_to(eps, q.shape)))


def test_worst_case_found_is_at_least_what_fresh_samples_find():
    study = arm6_study()
    values = load_parameters_yaml(PARAMS, 'lipo_smoother')
    config = config_from_values(values)
    lower, upper = config.position_limits()
    eps = np.array(config.eps_blend_rad)
    found = study.worst(study.eps_blend).value * 1e3
    assert found >= sampled_worst_mm(study.bound, eps, lower, upper, seed=99)
    # And it is a real posture's value, not an over-estimate.
    q = np.zeros(7)
    q[study.bound.columns] = study.worst(study.eps_blend).configuration
    np.testing.assert_allclose(study.bound.bound_m(q, eps) * 1e3, found, rtol=1e-9)


def test_tolerance_gives_yaml_whose_eps_keep_the_tip_within_it(tmp_path):
    out = io.StringIO()
    study = arm6_study()
    report(study, 5.0, 1.0, out=out)
    text = out.getvalue()
    assert 'worst-case tip deviation' in text and 'paper estimate' in text
    block = yaml.safe_load(text[text.index('/**:'):])
    values = load_parameters_yaml(PARAMS, 'lipo_smoother')
    values.update(block['/**']['ros__parameters'])
    pasted = tmp_path / 'pasted.yaml'
    pasted.write_text(text[text.index('/**:'):])
    assert parameters_as_rcl_reads_them(pasted) == block['/**']['ros__parameters']
    config = config_from_values(values)          # valid parameters, as printed
    lower, upper = config.position_limits()
    blend, path = np.array(config.eps_blend_rad), np.array(config.eps_path_rad)
    assert blend[-1] == 0.0 and path[-1] == 0.0  # the gripper keeps its value
    # Ratios between joints are kept: wrist bounds stay 1.5x the proximal ones.
    np.testing.assert_allclose(blend[3] / blend[0], 1.5, rtol=1e-5)
    assert sampled_worst_mm(study.bound, blend, lower, upper, seed=5) <= 5.0
    assert sampled_worst_mm(study.bound, path, lower, upper, seed=6) <= 1.0
    # Largest: 2 % more eps would break the tolerance at the worst posture found.
    worse = arm6_study(values).worst(1.02 * blend[study.bound.columns]).value * 1e3
    assert worse > 5.0


def test_command_line_runs_and_reports_errors(capsys, tmp_path):
    assert main(['--urdf', URDF, '--base', 'base_link', '--tip', 'tool0', '--params-file',
                 PARAMS, '--samples', '2000', '--tolerance-mm', '3']) == 0
    printed = capsys.readouterr().out
    assert printed.startswith('chain: base_link -> tool0 (6 joints')
    assert 'eps_blend_rad: [' in printed
    assert main(['--urdf', URDF, '--base', 'base_link', '--tip', 'flange']) == 2
    assert "tip link 'flange' is not a link" in capsys.readouterr().err
    assert main(['--urdf', str(tmp_path / 'missing.urdf'), '--base', 'a', '--tip', 'b']) == 2
    assert 'No such file' in capsys.readouterr().err
    assert main(['--urdf', URDF, '--base', 'base_link', '--tip', 'tool0',
                 '--tolerance-mm', '-1']) == 2
    assert 'must be a positive number' in capsys.readouterr().err
    # Without a parameters file the chain's joints and the built-in eps are used.
    assert main(['--urdf', URDF, '--base', 'base_link', '--tip', 'tool0',
                 '--samples', '500']) == 0
    assert 'eps [0.02, 0.02, 0.02, 0.02, 0.02, 0.02] rad' in capsys.readouterr().out


@pytest.mark.parametrize('joint', ['elbow', 'wrist_2'])
def test_params_without_a_chain_joint_is_an_input_error(capsys, tmp_path, joint):
    values = load_parameters_yaml(PARAMS, 'lipo_smoother')
    index = values['joint_names'].index(joint)
    for name in ('joint_names', 'eps_blend_rad', 'eps_path_rad', 'position_lower_rad',
                 'position_upper_rad'):
        values[name] = [v for k, v in enumerate(values[name]) if k != index]
    path = tmp_path / 'params.yaml'
    path.write_text(yaml.safe_dump({'/**': {'ros__parameters': values}}))
    assert main(['--urdf', URDF, '--base', 'base_link', '--tip', 'tool0', '--params-file',
                 str(path)]) == 2
    assert f"['{joint}'] of the kinematic chain are not in joint_names" in (
        capsys.readouterr().err)


def test_a_tolerance_beyond_the_reach_says_so_instead_of_printing_eps(capsys):
    assert main(['--urdf', URDF, '--base', 'base_link', '--tip', 'tool0', '--params-file',
                 PARAMS, '--samples', '500', '--tolerance-mm', '20000']) == 0
    printed = capsys.readouterr().out
    assert 'more than any eps can move the tip' in printed
    assert 'eps_blend_rad:' not in printed


def test_path_eps_larger_than_blend_eps_is_scaled_to_the_tolerance_too():
    values = load_parameters_yaml(PARAMS, 'lipo_smoother')
    values['eps_path_rad'] = [0.03] * 6 + [0.0]      # path looser than the blend, on purpose
    study = arm6_study(values, samples=2000)
    out = io.StringIO()
    report(study, 4.0, None, out=out)
    block = yaml.safe_load(out.getvalue()[out.getvalue().index('/**:'):])
    path = np.array(block['/**']['ros__parameters']['eps_path_rad'])
    config = config_from_values(values)
    lower, upper = config.position_limits()
    assert sampled_worst_mm(study.bound, path, lower, upper, seed=3) <= 4.0
