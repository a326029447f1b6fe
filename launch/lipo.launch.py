"""
Launch the lipo_ros chain: three processes (default) or the one-process ``smoother``.

Arguments: ``namespace`` (one robot's namespace, e.g. robot1: every relative topic moves with
it), ``log_level``, ``one_process`` (true: the ``smoother`` executable with the whole chain),
``params_file`` and ``use_sim_time``. Two robots: launch this twice with two namespaces.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    """Receiver, smoother and interpolator with one parameter file, in one namespace."""
    default_params = os.path.join(get_package_share_directory('lipo_ros'), 'config',
                                  'lipo.yaml')
    params = LaunchConfiguration('params_file')
    use_sim_time = LaunchConfiguration('use_sim_time')
    namespace = LaunchConfiguration('namespace')
    one_process = LaunchConfiguration('one_process')
    common = {'namespace': namespace,
              'parameters': [params, {'use_sim_time': use_sim_time}],
              'ros_arguments': ['--log-level', LaunchConfiguration('log_level')],
              'output': 'screen'}
    split = UnlessCondition(one_process)
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='lipo_ros parameter YAML'),
        DeclareLaunchArgument('use_sim_time', default_value='false'),
        DeclareLaunchArgument('namespace', default_value='',
                              description='namespace of this robot (e.g. robot1); relative '
                                          'topics resolve in it'),
        DeclareLaunchArgument('log_level', default_value='info',
                              description='debug, info, warn, error or fatal'),
        DeclareLaunchArgument('one_process', default_value='false',
                              description='true: the whole chain in one process (the '
                                          'smoother executable), false: three processes'),
        # No name= here: launch would pass __node:=<name>, which the one-process chain
        # takes as the prefix of its three node names (README: Deploying next to
        # ros2_control); without it the nodes keep lipo_chunk_receiver, lipo_smoother and
        # lipo_interpolator, as in the split processes.
        Node(package='lipo_ros', executable='smoother', condition=IfCondition(one_process),
             **common),
        Node(package='lipo_ros', executable='chunk_receiver', name='lipo_chunk_receiver',
             condition=split, **common),
        Node(package='lipo_ros', executable='smoother', name='lipo_smoother',
             arguments=['--standalone'], condition=split, **common),
        Node(package='lipo_ros', executable='interpolator', name='lipo_interpolator',
             condition=split, **common),
    ])
