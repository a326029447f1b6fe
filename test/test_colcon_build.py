"""
`colcon build` installs a package that `ros2 run lipo_ros smoother` can start.

What this mirrors and the quirks found while writing it (colcon from PyPI, ROS from wheels):
- colcon-common-extensions + ros-jazzy-ament-package from PyPI build ament_python packages with
  the interpreter colcon runs under, so the installed executables' shebang is this venv's
  Python. Nothing is downloaded: colcon installs with --single-version-externally-managed.
- ``--merge-install`` gives the one-prefix layout the assertions read (install/lib/lipo_ros,
  install/share/...); an isolated install would put the same files under install/lipo_ros/.
- The entry-point script finds its distribution through PYTHONPATH, which install/setup.bash
  sets (as on a ROS machine), so the node is started through ``bash -c 'source ...; exec ...'``
  (exec: SIGINT reaches the Python process itself). There is no ``ros2`` CLI among the wheels;
  ``ros2 run lipo_ros smoother`` executes exactly install/lib/lipo_ros/smoother.
- colcon writes ./log by default: ``--log-base`` keeps the build out of the repository.
- The node gets a reserved ROS_DOMAIN_ID (the ros_env fixture exports it) and, via conftest,
  loopback-only discovery. The test plays the arm and the policy: it publishes /joint_states
  and periodic chunks so the chain has something to smooth, whatever it waits for first.
"""

import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest
from rclpy.duration import Duration
from rclpy.qos import QoSProfile
from rclpy.qos import ReliabilityPolicy
from ros_helpers import spin_until
from sensor_msgs.msg import JointState
from std_msgs.msg import Header
from trajectory_msgs.msg import JointTrajectory
from trajectory_msgs.msg import JointTrajectoryPoint
import yaml

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGE = 'lipo_ros'
COMMAND_TOPIC = '/arm_controller/joint_trajectory'
CHUNK_TOPIC = '/policy/action_chunk'
REQUEST_TOPIC = '/policy/chunk_request'
JOINT_STATES_TOPIC = '/joint_states'
BUILD_TIMEOUT_S = 300.0
FIRST_COMMAND_TIMEOUT_S = 20.0
EXIT_TIMEOUT_S = 10.0
# Fallbacks when the installed YAML does not name them (defaults from the paper).
DEFAULT_CHUNK_STEPS = 50
DEFAULT_ACTION_PERIOD_S = 1.0 / 30.0


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory):
    """Build the repository with colcon once for this module; return the install prefix."""
    workdir = tmp_path_factory.mktemp('colcon')
    install = workdir / 'install'
    colcon = Path(sys.executable).parent / 'colcon'
    assert colcon.exists(), f'colcon not found next to {sys.executable}: run setup_venv.sh'
    env = dict(os.environ)
    env['PATH'] = f'{colcon.parent}{os.pathsep}{env.get("PATH", "")}'
    command = [
        str(colcon), '--log-base', str(workdir / 'log'), 'build',
        '--base-paths', str(REPO_ROOT),
        '--build-base', str(workdir / 'build'),
        '--install-base', str(install),
        '--merge-install',
        '--event-handlers', 'console_direct-', 'console_cohesion+',
    ]
    result = subprocess.run(
        command, cwd=workdir, env=env, capture_output=True, text=True,
        timeout=BUILD_TIMEOUT_S, stdin=subprocess.DEVNULL)
    assert result.returncode == 0, \
        f'colcon build failed:\n{result.stdout[-6000:]}\n{result.stderr[-6000:]}'
    return install


def test_install_has_ament_index_entry_config_and_executable(colcon_install):
    share = colcon_install / 'share' / PACKAGE
    marker = colcon_install / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE
    assert marker.is_file()
    assert (share / 'package.xml').is_file()
    assert sorted((share / 'config').glob('*.yaml')), 'no config/*.yaml installed'
    assert (share / 'config' / 'lipo.yaml').is_file()
    smoother = colcon_install / 'lib' / PACKAGE / 'smoother'
    assert smoother.is_file()
    assert os.access(smoother, os.X_OK)
    for executable in ('chunk_receiver', 'interpolator', 'task_space_bound'):
        assert os.access(colcon_install / 'lib' / PACKAGE / executable, os.X_OK)
    assert (share / 'config' / 'arm6_gripper.urdf').is_file()


def _ros_parameters(params_file):
    """Merge the ros__parameters of every node section of a ROS 2 parameter file."""
    document = yaml.safe_load(params_file.read_text(encoding='utf-8')) or {}
    merged = {}
    for section in document.values():
        if isinstance(section, dict):
            merged.update(section.get('ros__parameters', {}))
    return merged


def _first(params, names, default):
    for name in names:
        if name in params:
            return params[name]
    return default


@pytest.mark.parametrize('stop_signal', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_installed_smoother_publishes_and_stops_on_signal(colcon_install, ros_env, tmp_path,
                                                          stop_signal):
    params_file = colcon_install / 'share' / PACKAGE / 'config' / 'lipo.yaml'
    assert params_file.is_file(), f'{params_file} not installed'
    params = _ros_parameters(params_file)
    joint_names = list(_first(params, ('joint_names', 'joints'), []))
    chunk_steps = int(_first(params, ('chunk_steps', 'chunk_length'), DEFAULT_CHUNK_STEPS))
    dt_s = float(_first(params, ('action_period_s', 'dt_s', 'dt'), DEFAULT_ACTION_PERIOD_S))
    assert joint_names, f'{params_file} names no joints (joint_names)'

    probe = ros_env.create_node('colcon_probe')
    commands = []
    requests = []
    # Best effort subscribers match reliable and best effort publishers alike.
    any_reliability = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    probe.create_subscription(
        JointTrajectory, COMMAND_TOPIC, commands.append, any_reliability)
    probe.create_subscription(Header, REQUEST_TOPIC, requests.append, any_reliability)
    joint_state_publisher = probe.create_publisher(JointState, JOINT_STATES_TOPIC, 10)
    chunk_publisher = probe.create_publisher(JointTrajectory, CHUNK_TOPIC, 10)

    def publish_arm_and_policy():
        now = probe.get_clock().now().to_msg()
        state = JointState(name=joint_names, position=[0.0] * len(joint_names))
        state.header.stamp = now
        joint_state_publisher.publish(state)
        chunk = JointTrajectory(joint_names=joint_names)
        chunk.header.stamp = now
        for step in range(chunk_steps):
            point = JointTrajectoryPoint(
                positions=[0.05 * math.sin(0.1 * step)] * len(joint_names))
            point.time_from_start = Duration(nanoseconds=round(step * dt_s * 1e9)).to_msg()
            chunk.points.append(point)
        chunk_publisher.publish(chunk)

    probe.create_timer(0.2, publish_arm_and_policy)

    stdout_path = tmp_path / 'smoother.stdout'
    stderr_path = tmp_path / 'smoother.stderr'
    shell_command = (
        f'source "{colcon_install}/setup.bash" && '
        f'exec "{colcon_install}/lib/{PACKAGE}/smoother" --ros-args --params-file "{params_file}"')
    with open(stdout_path, 'w') as stdout, open(stderr_path, 'w') as stderr:
        process = subprocess.Popen(
            ['bash', '-c', shell_command], stdout=stdout, stderr=stderr,
            stdin=subprocess.DEVNULL, env=dict(os.environ))
    try:
        published = spin_until(
            ros_env.executor,
            lambda: bool(commands) or process.poll() is not None,
            FIRST_COMMAND_TIMEOUT_S)
        assert process.poll() is None, \
            f'smoother exited early ({process.returncode}):\n{stderr_path.read_text()}'
        assert published, (
            f'no message on {COMMAND_TOPIC} within {FIRST_COMMAND_TIMEOUT_S} s '
            f'({len(requests)} chunk requests seen on {REQUEST_TOPIC}):\n'
            f'{stderr_path.read_text()[-4000:]}')
        assert set(commands[0].joint_names) <= set(joint_names), commands[0].joint_names

        process.send_signal(stop_signal)
        try:
            returncode = process.wait(timeout=EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            # The smoother prints every thread's stack on SIGUSR1 (faulthandler): where the
            # shutdown is stuck is then in the failure message.
            process.send_signal(signal.SIGUSR1)
            time.sleep(1.0)
            pytest.fail(f'smoother still running {EXIT_TIMEOUT_S} s after {stop_signal.name}:\n'
                        f'{stderr_path.read_text()[-12000:]}')
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    errors = stderr_path.read_text()
    assert returncode == 0, (f'smoother exited with {returncode} on {stop_signal.name}:\n'
                             f'{errors[-4000:]}')
    assert 'Traceback' not in errors, errors[-4000:]
