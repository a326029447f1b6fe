"""package.xml, setup.py and setup.cfg agree and describe an installable ament_python package."""

import ast
import configparser
import importlib
from pathlib import Path

from catkin_pkg.package import parse_package
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGE_NAME = 'lipo_ros'
REQUIRED_EXEC_DEPENDS = {
    'rclpy', 'trajectory_msgs', 'sensor_msgs', 'std_msgs', 'std_srvs', 'diagnostic_msgs',
    'builtin_interfaces', 'rosgraph_msgs', 'rcl_interfaces', 'python3-numpy', 'python3-scipy',
}
REQUIRED_TEST_DEPENDS = {'ament_flake8', 'ament_pep257', 'python3-pytest'}
EXPECTED_EXECUTABLES = {'smoother', 'chunk_receiver', 'interpolator', 'replay', 'demo',
                        'task_space_bound'}


def _setup_keywords():
    """Return the literal keyword arguments of the setup() call in setup.py, without running it."""
    tree = ast.parse((REPO_ROOT / 'setup.py').read_text(encoding='utf-8'))
    calls = [
        node for node in ast.walk(tree)
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == 'setup']
    assert len(calls) == 1, 'setup.py must call setup() exactly once'
    keywords = {}
    for keyword in calls[0].keywords:
        try:
            keywords[keyword.arg] = ast.literal_eval(keyword.value)
        except ValueError:
            keywords[keyword.arg] = None  # computed (globs, names): checked at install time
    return keywords


def _console_scripts():
    entry_points = _setup_keywords()['entry_points']
    assert entry_points, 'setup.py declares no entry_points'
    scripts = {}
    for line in entry_points['console_scripts']:
        name, target = (part.strip() for part in line.split('='))
        scripts[name] = target
    return scripts


def test_package_xml_is_a_valid_format_3_ament_python_package():
    package = parse_package(str(REPO_ROOT / 'package.xml'))
    package.validate()
    assert package.package_format == 3
    assert package.name == PACKAGE_NAME
    assert package.get_build_type() == 'ament_python'
    assert package.licenses == ['Apache-2.0']
    assert package.maintainers and package.maintainers[0].email
    exec_depends = {dependency.name for dependency in package.exec_depends}
    assert REQUIRED_EXEC_DEPENDS <= exec_depends, REQUIRED_EXEC_DEPENDS - exec_depends
    test_depends = {dependency.name for dependency in package.test_depends}
    assert REQUIRED_TEST_DEPENDS <= test_depends, REQUIRED_TEST_DEPENDS - test_depends


def test_package_xml_says_how_to_get_osqp():
    # rosdep has no key for osqp, so package.xml can only document it.
    text = (REPO_ROOT / 'package.xml').read_text(encoding='utf-8')
    assert 'pip install "osqp>=1.0,<2"' in text


def test_setup_py_matches_package_xml():
    package = parse_package(str(REPO_ROOT / 'package.xml'))
    keywords = _setup_keywords()
    assert keywords['version'] == package.version
    assert keywords['license'] == 'Apache-2.0'


def test_ament_index_marker_exists():
    marker = REPO_ROOT / 'resource' / PACKAGE_NAME
    assert marker.is_file()


def test_setup_cfg_puts_executables_where_ros2_run_looks():
    config = configparser.ConfigParser(interpolation=None)
    config.read(REPO_ROOT / 'setup.cfg')
    assert config['develop']['script_dir'] == f'$base/lib/{PACKAGE_NAME}'
    assert config['install']['install_scripts'] == f'$base/lib/{PACKAGE_NAME}'


def test_the_expected_executables_are_declared():
    assert set(_console_scripts()) == EXPECTED_EXECUTABLES


@pytest.mark.parametrize('executable', sorted(EXPECTED_EXECUTABLES))
def test_console_script_resolves_to_a_callable(executable):
    target = _console_scripts()[executable]
    module_name, _, attribute = target.partition(':')
    module = importlib.import_module(module_name)
    entry = getattr(module, attribute, None)
    assert callable(entry), f'{executable} = {target}: {attribute} is not a callable'


def test_every_ros_package_the_code_imports_is_an_exec_depend():
    # rosdep installs only what package.xml names; an interface package imported but not
    # listed works here (the wheels bring it along) and fails on a clean ROS install.
    imported = set()
    for path in (REPO_ROOT / PACKAGE_NAME).rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                imported.add(node.module.split('.')[0])
            elif isinstance(node, ast.Import):
                imported.update(alias.name.split('.')[0] for alias in node.names)
    ros_packages = {name for name in imported
                    if name == 'rclpy' or name.endswith(('_msgs', '_srvs', '_interfaces'))}
    assert {'rclpy', 'rcl_interfaces', 'trajectory_msgs'} <= ros_packages
    exec_depends = {dependency.name
                    for dependency in parse_package(str(REPO_ROOT / 'package.xml')).exec_depends}
    assert ros_packages <= exec_depends, ros_packages - exec_depends
