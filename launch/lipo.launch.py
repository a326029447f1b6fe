"""Launch the lipo_ros chain as three nodes (use the smoother executable for one process)."""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    """Receiver, smoother and interpolator with one parameter file."""
    default_params = os.path.join(get_package_share_directory('lipo_ros'), 'config',
                                  'lipo.yaml')
    params = LaunchConfiguration('params_file')
    use_sim_time = LaunchConfiguration('use_sim_time')
    common = [params, {'use_sim_time': use_sim_time}]
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='lipo_ros parameter YAML'),
        DeclareLaunchArgument('use_sim_time', default_value='false'),
        Node(package='lipo_ros', executable='chunk_receiver', name='lipo_chunk_receiver',
             parameters=common, output='screen'),
        Node(package='lipo_ros', executable='smoother', name='lipo_smoother',
             arguments=['--standalone'], parameters=common, output='screen'),
        Node(package='lipo_ros', executable='interpolator', name='lipo_interpolator',
             parameters=common, output='screen'),
    ])
