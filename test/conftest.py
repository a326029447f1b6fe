"""Shared pytest fixtures: ROS test environments (see ros_helpers.py for the rules)."""

import os

import pytest

# DDS discovery stays on loopback: tests must not multicast onto the machine's network, and
# localhost-only discovery is also faster and immune to other hosts on the subnet. rcl reads
# this when a Context is initialised, and subprocesses started by tests inherit it.
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')


@pytest.fixture
def ros_env():
    """Yield a RosTestEnv: fresh Context on a reserved domain, executor, node cleanup."""
    # Imported here so that tests which need no ROS (core, lint) never load rclpy.
    from ros_helpers import ros_test_env
    with ros_test_env() as env:
        yield env


@pytest.fixture
def ros_context(ros_env):
    """Yield the fresh rclpy Context of this test (shut down, with its nodes, afterwards)."""
    yield ros_env.context


@pytest.fixture
def executor(ros_env):
    """Yield this test's SingleThreadedExecutor (EventsExecutor if LIPO_TEST_EXECUTOR=events)."""
    yield ros_env.executor
