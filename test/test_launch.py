"""
launch/lipo.launch.py, read with stand-ins for launch and launch_ros (not installed here).

The stand-ins record what the file builds, so the test checks the launch arguments and what
each Node action gets, not that launch itself works (test_colcon_build runs the executables).
"""

import importlib.util
from pathlib import Path
import sys
import types

import pytest

LAUNCH_FILE = Path(__file__).resolve().parents[1] / 'launch' / 'lipo.launch.py'


class _Recorded:
    """An action, substitution or condition: remembers its arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs

    def __eq__(self, other):
        return (type(self) is type(other) and self.args == other.args
                and self.kwargs == other.kwargs)

    def __repr__(self):
        return f'{type(self).__name__}{self.args}{self.kwargs}'


def _stand_in_modules():
    classes = {name: type(name, (_Recorded,), {}) for name in (
        'LaunchDescription', 'DeclareLaunchArgument', 'IfCondition', 'UnlessCondition',
        'LaunchConfiguration', 'Node')}
    modules = {}
    for module_name, names in (('launch', ['LaunchDescription']),
                               ('launch.actions', ['DeclareLaunchArgument']),
                               ('launch.conditions', ['IfCondition', 'UnlessCondition']),
                               ('launch.substitutions', ['LaunchConfiguration']),
                               ('launch_ros', []), ('launch_ros.actions', ['Node'])):
        module = types.ModuleType(module_name)
        for name in names:
            setattr(module, name, classes[name])
        modules[module_name] = module
    packages = types.ModuleType('ament_index_python.packages')
    packages.get_package_share_directory = lambda name: f'/opt/share/{name}'
    modules['ament_index_python.packages'] = packages
    return modules, classes


@pytest.fixture
def described(monkeypatch):
    modules, classes = _stand_in_modules()
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location('lipo_launch', LAUNCH_FILE)
    launch_module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launch_module)
    return launch_module.generate_launch_description(), classes


def test_launch_arguments_for_namespace_log_level_and_process_layout(described):
    description, classes = described
    entities = description.args[0]
    arguments = {e.args[0]: e.kwargs.get('default_value')
                 for e in entities if isinstance(e, classes['DeclareLaunchArgument'])}
    assert arguments == {'params_file': '/opt/share/lipo_ros/config/lipo.yaml',
                         'use_sim_time': 'false', 'namespace': '', 'log_level': 'info',
                         'one_process': 'false'}
    config = classes['LaunchConfiguration']
    nodes = [e for e in entities if isinstance(e, classes['Node'])]
    for node in nodes:
        assert node.kwargs['namespace'] == config('namespace'), node
        assert node.kwargs['ros_arguments'] == ['--log-level', config('log_level')], node
        assert node.kwargs['parameters'][0] == config('params_file'), node
    one_process = [n for n in nodes if n.kwargs['condition'] == classes['IfCondition'](
        config('one_process'))]
    split = [n for n in nodes if n.kwargs['condition'] == classes['UnlessCondition'](
        config('one_process'))]
    assert len(one_process) == 1 and len(split) == 3
    # The whole chain, and no name= (it would become __node:= and rename the three nodes).
    chain = one_process[0].kwargs
    assert chain['executable'] == 'smoother' and 'arguments' not in chain and 'name' not in chain
    assert {n.kwargs['executable']: n.kwargs.get('arguments') for n in split} == {
        'chunk_receiver': None, 'smoother': ['--standalone'], 'interpolator': None}
