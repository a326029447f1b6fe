"""
lipo_ros.core must stay importable without ROS: only stdlib, numpy, scipy and osqp.

Two independent checks: a static one (every import statement under lipo_ros/core, including
imports inside functions and importlib/__import__ calls with a literal name) and a dynamic one
(importing every core module in a fresh interpreter loads no ROS or plotting module).
"""

import ast
import os
from pathlib import Path
import subprocess
import sys
import textwrap

REPO_ROOT = Path(__file__).resolve().parents[1]
CORE_DIR = REPO_ROOT / 'lipo_ros' / 'core'
CORE_PACKAGE = 'lipo_ros.core'
ALLOWED_THIRD_PARTY = {'numpy', 'scipy', 'osqp'}


def _is_ros_or_plotting(module_name):
    """Name the rule a module breaks when it is a ROS or plotting module, else None."""
    top = module_name.split('.')[0]
    if top in {'rclpy', 'builtin_interfaces', 'matplotlib', 'rcl_interfaces'}:
        return f'{top} is a ROS/plotting package'
    if top.startswith('rosidl'):
        return 'rosidl* is ROS message machinery'
    if top.endswith('_msgs') or top.endswith('_srvs'):
        return 'message/service packages belong to lipo_ros/conversions.py and the nodes'
    return None


def _violation(module_name):
    """Explain why an absolute import is not allowed in the core, or return None."""
    ros_reason = _is_ros_or_plotting(module_name)
    if ros_reason:
        return ros_reason
    top = module_name.split('.')[0]
    if top in sys.stdlib_module_names or top in ALLOWED_THIRD_PARTY:
        return None
    if module_name == CORE_PACKAGE or module_name.startswith(CORE_PACKAGE + '.'):
        return None
    return 'core may import only stdlib, numpy, scipy, osqp and lipo_ros.core'


def _resolve_relative(path, level, module):
    """Turn ``from <dots><module> import ...`` in ``path`` into an absolute module name."""
    # A module's package is its folder, for an __init__.py as well as for any other file.
    package = list(path.relative_to(REPO_ROOT).parent.parts)
    if level - 1 > len(package):
        return None
    base = package[:len(package) - (level - 1)]
    return '.'.join(base + ([module] if module else []))


def _literal_dynamic_import(node):
    """Return the literal module name of importlib.import_module('x') / __import__('x')."""
    if not isinstance(node, ast.Call) or not node.args:
        return None
    func = node.func
    is_dynamic = (
        (isinstance(func, ast.Name) and func.id in {'__import__', 'import_module'})
        or (isinstance(func, ast.Attribute) and func.attr == 'import_module'))
    first = node.args[0]
    if is_dynamic and isinstance(first, ast.Constant) and isinstance(first.value, str):
        return first.value
    return None


def _imports_of(path):
    """Yield (line, absolute module name or None, source text) for every import in a file."""
    tree = ast.parse(path.read_text(encoding='utf-8'), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, f'import {alias.name}'
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                name = _resolve_relative(path, node.level, node.module)
                dots = '.' * node.level
                yield node.lineno, name, f'from {dots}{node.module or ""} import ...'
            else:
                yield node.lineno, node.module, f'from {node.module} import ...'
        else:
            name = _literal_dynamic_import(node)
            if name:
                yield node.lineno, name, f'dynamic import of {name!r}'


def _core_files():
    files = sorted(CORE_DIR.rglob('*.py'))
    assert files, (
        f'{CORE_DIR} has no .py files: the core library is missing, so the import boundary '
        'cannot be checked')
    return files


def test_core_sources_import_only_stdlib_numpy_scipy_osqp():
    problems = []
    for path in _core_files():
        for line, name, source in _imports_of(path):
            if name is None:
                reason = 'relative import climbs above the repository'
            else:
                reason = _violation(name)
            if reason:
                location = f'{path.relative_to(REPO_ROOT)}:{line}'
                problems.append(f'{location}: {source} ({reason})')
    assert not problems, 'lipo_ros/core import boundary broken:\n' + '\n'.join(problems)


def test_checker_flags_what_it_must():
    # The static check is only worth something if it rejects the imports it is meant to.
    core_file = CORE_DIR / 'example.py'
    assert _violation('rclpy.node')
    assert _violation('trajectory_msgs.msg')
    assert _violation('std_srvs.srv')
    assert _violation('rosidl_runtime_py')
    assert _violation('builtin_interfaces.msg')
    assert _violation('matplotlib.pyplot')
    assert _violation('lipo_ros.conversions')
    assert _violation('yaml')
    assert _violation('numpy.linalg') is None
    assert _violation('scipy.sparse') is None
    assert _violation('osqp') is None
    assert _violation('dataclasses') is None
    assert _resolve_relative(core_file, 1, 'spline') == 'lipo_ros.core.spline'
    assert _resolve_relative(core_file, 2, 'conversions') == 'lipo_ros.conversions'
    assert _violation(_resolve_relative(core_file, 2, 'conversions'))
    call = ast.parse("importlib.import_module('rclpy')").body[0].value
    assert _literal_dynamic_import(call) == 'rclpy'


def test_importing_core_loads_no_ros_or_plotting_module():
    module_names = sorted(
        CORE_PACKAGE + '.' + '.'.join(path.relative_to(CORE_DIR).with_suffix('').parts)
        for path in _core_files() if path.name != '__init__.py')
    probe = textwrap.dedent(f"""
        import importlib
        import sys
        for name in {[CORE_PACKAGE] + module_names!r}:
            importlib.import_module(name)
        print('\\n'.join(sorted(sys.modules)))
    """)
    result = subprocess.run(
        [sys.executable, '-c', probe], cwd=REPO_ROOT, capture_output=True, text=True,
        timeout=120, env={**os.environ, 'PYTHONPATH': str(REPO_ROOT)})
    assert result.returncode == 0, f'importing lipo_ros.core failed:\n{result.stderr}'
    loaded = result.stdout.split()
    assert CORE_PACKAGE in loaded
    offending = sorted(name for name in loaded if _is_ros_or_plotting(name))
    assert not offending, f'import lipo_ros.core loaded: {offending}'
