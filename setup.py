"""Setuptools entry point for the lipo_ros ament_python package."""

from glob import glob
import os

from setuptools import find_packages
from setuptools import setup

package_name = 'lipo_ros'
share_dir = os.path.join('share', package_name)

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        (share_dir, ['package.xml']),
        # Empty globs are fine: setuptools then installs nothing for that folder.
        (os.path.join(share_dir, 'config'), sorted(glob('config/*.yaml'))
         + sorted(glob('config/*.urdf'))),
        (os.path.join(share_dir, 'launch'), sorted(glob('launch/*.launch.py'))),
    ],
    # ament_python convention: runtime dependencies live in package.xml (rosdep installs them
    # on a ROS system) and, for pip-wheel setups, in requirements.txt. Repeating numpy/scipy
    # here would let a `pip install .` pull second copies over the apt ones on a ROS machine.
    install_requires=['setuptools'],
    extras_require={
        'plot': ['matplotlib'],
        'bag': ['rosbags'],
        # Newer setuptools drop tests_require; an extra works with both old and new.
        'test': ['pytest'],
    },
    zip_safe=True,
    maintainer='lipo_ros maintainers',
    maintainer_email='maintainers@lipo-ros.dev',
    description='LiPo action-chunk smoothing for ROS 2 (blend, jerk QP, 400 Hz quintic stream).',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'smoother = lipo_ros.nodes.bringup:smoother_main',
            'chunk_receiver = lipo_ros.nodes.chunk_receiver:main',
            'interpolator = lipo_ros.nodes.interpolator:main',
            'replay = lipo_ros.replay:main',
            'task_space_bound = lipo_ros.task_space_tool:main',
            'demo = lipo_ros.demo:main',
        ],
    },
)
