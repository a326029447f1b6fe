"""
How the executables end on signals (spin_node_main), in a child process of its own.

One signal: a clean exit with status 0 after the nodes' cleanup. A second one while the
cleanup runs (Ctrl-C twice, or launch escalating SIGINT to SIGTERM): an immediate exit with
128 + the signal number and one line on stderr, never a traceback.
"""

import contextlib
import os
import signal
import time

import pytest
from ros_helpers import child_process

CHILD = r"""
import sys, time
from lipo_ros.nodes.common import spin_node_main
from rclpy.node import Node


class SlowToStop(Node):
    def __init__(self):
        super().__init__('slow_to_stop')
        self.declare_parameter('events_executor', sys.argv[2] == 'events')

    def shutdown(self):
        print('cleanup started', flush=True)
        time.sleep(float(sys.argv[1]))
        print('cleanup finished', flush=True)


def make():
    node = SlowToStop()
    node.create_timer(0.05, lambda: print('spinning', flush=True))
    return node


spin_node_main(make, args=[])
"""


@contextlib.contextmanager
def _started(cleanup_s, ros_env, executor='single'):
    # ros_env reserved a domain and exported ROS_DOMAIN_ID: the child joins that one.
    assert os.environ['ROS_DOMAIN_ID'] == str(ros_env.domain_id)
    with child_process(CHILD, str(cleanup_s), executor) as process:
        assert process.stdout.readline().strip() == 'spinning', process.stderr.read()
        yield process


@pytest.mark.parametrize('executor', ['single', 'events'])
@pytest.mark.parametrize('first', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_one_signal_ends_cleanly_after_the_cleanup(first, ros_env, executor):
    with _started(0.2, ros_env, executor) as process:
        process.send_signal(first)
        out, err = process.communicate(timeout=10)
    assert process.returncode == 0, err
    assert 'cleanup finished' in out
    assert 'Traceback' not in err, err


@pytest.mark.parametrize('second', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_second_signal_during_the_cleanup_exits_at_once_without_traceback(second, ros_env):
    with _started(5.0, ros_env) as process:
        process.send_signal(signal.SIGINT)
        while process.stdout.readline().strip() != 'cleanup started':
            pass
        started = time.monotonic()
        process.send_signal(second)
        out, err = process.communicate(timeout=10)
    assert time.monotonic() - started < 2.0, 'waited for the cleanup'
    assert process.returncode == 128 + second, err
    assert f'second signal ({second.name})' in err
    assert 'Traceback' not in err, err
