"""
Helpers for launch-free rclpy tests: one Context per test, one executor, explicit spinning.

The team's rules for node tests:
- every test gets a fresh ``rclpy.Context`` initialised on a ROS domain reserved with
  ``domain_coordinator.domain_id()``, so parallel test runs on one machine never cross-talk;
- all nodes of a test are spun by one executor bound to ctx, and the test decides when
  callbacks run (``spin_until``, ``spin_pending``, ``spin_future``). It is the
  SingleThreadedExecutor unless ``LIPO_TEST_EXECUTOR=events`` asks for rclpy's
  EventsExecutor, the executables' default (common.make_executor); .ci/run runs
  test_nodes.py with it as a second pass;
- time-dependent behaviour is driven with ``use_sim_time`` and :class:`SimClock`, never by
  sleeping; waits on the wall clock are upper bounds for "it never happened", not measurements.

Jazzy's ``rclpy.init()`` is not a context manager: :func:`ros_test_env` pairs init and shutdown.
"""

import contextlib
import os
import subprocess
import sys
import time

from domain_coordinator import domain_id as reserve_domain_id
import rclpy
from rclpy.clock_type import ClockType
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from rclpy.executors import ShutdownException
from rclpy.executors import SingleThreadedExecutor
from rclpy.executors import TimeoutException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile
from rclpy.qos import ReliabilityPolicy
from rclpy.subscription import Subscription
from rclpy.time import Time
from rosgraph_msgs.msg import Clock

# Longest single wait inside the spin loops, so a predicate is re-checked often.
_SPIN_SLICE_S = 0.05
# The executors the tests can spin: rclpy's EventsExecutor (the executables' default,
# common.make_executor) and the SingleThreadedExecutor (``events_executor: false``).
EXECUTORS = ('events', 'single')
# Which executor the tests spin: 'single' (default) or 'events' (LIPO_TEST_EXECUTOR). The
# node test files run with both; the suite defaults to the SingleThreadedExecutor because
# spin_pending has to spin the EventsExecutor for a fixed time (2-4x slower files), and
# .ci/run runs test_nodes.py with the EventsExecutor, the executables' default, once more.
TEST_EXECUTOR = os.environ.get('LIPO_TEST_EXECUTOR', 'single')
# spin_pending under the EventsExecutor: it cannot say whether a callback is ready (no
# wait_for_ready_callbacks, and a spin of 0 s runs nothing), so it runs what is ready for this
# long of wall time.
_EVENTS_PENDING_S = 0.005


def make_test_executor(context, kind=None):
    """Return the executor ``kind`` (default TEST_EXECUTOR), bound to ``context``."""
    kind = TEST_EXECUTOR if kind is None else kind
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if kind != 'single':
        raise ValueError(f"LIPO_TEST_EXECUTOR must be 'single' or 'events', got {kind!r}")
    return SingleThreadedExecutor(context=context)


class RosTestEnv:
    """A fresh rclpy Context on its own domain, one executor, and the nodes to clean up."""

    def __init__(self, domain_id, executor=None):
        """Initialise a new Context on ``domain_id`` and an ``executor`` kind bound to it."""
        self.domain_id = domain_id
        self.context = Context()
        # No arguments: pytest's own command line is not for rcl.
        rclpy.init(args=[], context=self.context, domain_id=domain_id)
        self.executor = make_test_executor(self.context, executor)
        self._nodes = []

    def create_node(self, name, **node_kwargs):
        """Create a node in this Context, add it to the executor and destroy it at close."""
        node = Node(name, context=self.context, **node_kwargs)
        return self.add_node(node)

    def create_sim_time_node(self, name, **node_kwargs):
        """Create a node whose clock follows /clock (``use_sim_time`` = true)."""
        overrides = list(node_kwargs.pop('parameter_overrides', []))
        overrides.append(Parameter('use_sim_time', value=True))
        return self.create_node(name, parameter_overrides=overrides, **node_kwargs)

    def nodes(self):
        """Return the nodes added to this environment so far."""
        return list(self._nodes)

    def add_node(self, node):
        """Spin ``node`` in this environment's executor and destroy it at close; return it."""
        if node.context is not self.context:
            raise ValueError(
                f'node {node.get_name()!r} belongs to another Context; create it with '
                'context=env.context')
        self.executor.add_node(node)
        self._nodes.append(node)
        return node

    def spin_until(self, predicate, timeout_s):
        """Spin this environment's executor until ``predicate()``; see :func:`spin_until`."""
        return spin_until(self.executor, predicate, timeout_s)

    def close(self):
        """Destroy the nodes, the executor and the Context (safe to call twice)."""
        for node in reversed(self._nodes):
            with contextlib.suppress(Exception):
                self.executor.remove_node(node)
            node.destroy_node()
        self._nodes.clear()
        self.executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=self.context)
        self.context.destroy()


@contextlib.contextmanager
def ros_test_env(executor=None):
    """
    Yield a :class:`RosTestEnv` on a reserved domain; ROS_DOMAIN_ID is set meanwhile.

    ``executor`` ('events' or 'single') overrides TEST_EXECUTOR for this environment.

    The environment variable matters for subprocesses a test starts (a node under test run
    as an executable); the in-process Context gets the domain id explicitly.
    """
    # domain_coordinator's generator catches OSError around its yield (to try the next port),
    # so an OSError raised by the test body must not be thrown into it: it is entered and
    # left by hand, always with a clean exit.
    reservation = reserve_domain_id()
    domain_id = reservation.__enter__()
    previous = os.environ.get('ROS_DOMAIN_ID')
    os.environ['ROS_DOMAIN_ID'] = str(domain_id)
    try:
        env = RosTestEnv(domain_id, executor)
        try:
            yield env
        finally:
            env.close()
    finally:
        if previous is None:
            os.environ.pop('ROS_DOMAIN_ID', None)
        else:
            os.environ['ROS_DOMAIN_ID'] = previous
        reservation.__exit__(None, None, None)


def spin_until(executor, predicate, timeout_s):
    """
    Run callbacks until ``predicate()`` is true; return False if ``timeout_s`` ran out.

    The predicate is checked before the first spin, so an already true condition returns at
    once without running any callback.
    """
    deadline = time.monotonic() + timeout_s
    while not predicate():
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            return bool(predicate())
        executor.spin_once(timeout_sec=min(remaining, _SPIN_SLICE_S))
    return True


def spin_pending(executor, max_callbacks=10000):
    """
    Run every callback that is ready right now, without waiting; return how many ran.

    This is how a test lets timers fire after :meth:`SimClock.advance` without letting more
    wall time pass than the callbacks take. Under the EventsExecutor (which cannot tell what
    is ready) it spins for _EVENTS_PENDING_S of wall time and returns None.
    """
    if not hasattr(executor, 'wait_for_ready_callbacks'):
        # Jazzy's EventsExecutor.spin() takes no timeout; spin_once runs at most one callback.
        deadline = time.monotonic() + _EVENTS_PENDING_S
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=_EVENTS_PENDING_S / 10)
        return None
    for ran in range(max_callbacks):
        try:
            handler, _, _ = executor.wait_for_ready_callbacks(timeout_sec=0.0)
        except (TimeoutException, ShutdownException, ExternalShutdownException):
            return ran
        handler()
        if handler.exception() is not None:
            raise handler.exception()
    raise AssertionError(f'callbacks still ready after {max_callbacks}: a callback storm?')


def _matched_count(endpoint):
    """Return how many peers are matched on the other side of a publisher or subscription."""
    if isinstance(endpoint, Publisher):
        return endpoint.get_subscription_count()
    if isinstance(endpoint, Subscription):
        return endpoint.get_publisher_count()
    raise TypeError(f'expected an rclpy Publisher or Subscription, got {type(endpoint)!r}')


def wait_for_matched(executor, endpoint, timeout_s, count=1):
    """
    Spin until ``endpoint`` (publisher or subscription) has ``count`` peers; return bool.

    Publish only after this: DDS discovery is asynchronous, and a message sent before the
    subscriber is matched is simply lost (volatile durability).
    """
    return spin_until(executor, lambda: _matched_count(endpoint) >= count, timeout_s)


def spin_future(executor, future, timeout_s):
    """Spin until ``future`` is done, assert that it is, and return its result."""
    executor.spin_until_future_complete(future, timeout_sec=timeout_s)
    assert future.done(), f'future not done after {timeout_s} s'
    return future.result()


@contextlib.contextmanager
def child_process(code, *args):
    """
    Run ``python -c code args`` in a child on this test's domain, localhost only; kill at exit.

    The test's ``ros_env`` exported ROS_DOMAIN_ID, so the child joins that domain. Its stdout
    and stderr are text pipes; whatever the test does, the child does not outlive it.
    """
    environment = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    process = subprocess.Popen([sys.executable, '-c', code, *args], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
                               env=environment)
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()


def signal_and_wait_for_exit(executor, process, number, timeout_s=10.0):
    """
    Send signal ``number`` to ``process``; spin until it exits and 0.2 s more.

    Spinning on meanwhile receives what the child streams while it stops (the last messages
    are in flight after it exited). Return (stderr, seconds from the signal to the exit).
    """
    process.send_signal(number)
    signalled = time.monotonic()
    spin_until(executor, lambda: process.poll() is not None, timeout_s)
    exited_after_s = time.monotonic() - signalled
    spin_until(executor, lambda: False, 0.2)
    _, err = process.communicate(timeout=timeout_s)
    return err, exited_after_s


class SimClock:
    """
    Publishes rosgraph_msgs/Clock on /clock so ``use_sim_time`` nodes run on test time.

    Nodes whose clocks must follow are passed to :meth:`follow` (or to the constructor);
    :meth:`advance` publishes the new time and spins until every followed clock shows it, so
    after it returns the time is certain. Timers that became due fire on the next spin (use
    :func:`spin_pending`). rcl timers skip missed periods, so to see every tick of a timer
    advance in steps no longer than its period.
    """

    def __init__(self, env, start_s=1000.0, followers=(), name='sim_clock'):
        """Create the /clock publisher node in ``env`` and wait until ``followers`` listen."""
        self._env = env
        self.node = env.create_node(name)
        # rclpy's TimeSource subscribes best effort with depth 1; a reliable publisher matches
        # it, and a sample lost anyway is re-sent by _set_time_ns().
        self._publisher = self.node.create_publisher(
            Clock, '/clock', QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
        self._now_ns = int(round(start_s * 1e9))
        self._followers = []
        for follower in followers:
            self.follow(follower)

    @property
    def now_s(self):
        """Return the last published simulated time in seconds."""
        return self._now_ns * 1e-9

    @property
    def now(self):
        """Return the last published simulated time as an rclpy ROS_TIME Time."""
        return Time(nanoseconds=self._now_ns, clock_type=ClockType.ROS_TIME)

    def follow(self, node, timeout_s=10.0):
        """Make ``node`` (with use_sim_time) follow this clock, starting at the current time."""
        self._followers.append(node)
        # Not one /clock subscription per follower: nodes may share a time source (the
        # one-process chain subscribes once); set_time checks that every follower's clock moved.
        assert node.get_parameter('use_sim_time').value, \
            f'{node.get_name()} cannot follow /clock: use_sim_time is false'
        assert wait_for_matched(self._env.executor, self._publisher, timeout_s), \
            'nothing subscribed to /clock'
        self.set_time(self.now_s, timeout_s=timeout_s)

    def advance(self, dt_s, timeout_s=10.0):
        """Move simulated time forward by ``dt_s`` seconds and wait until followers see it."""
        if dt_s < 0.0:
            raise ValueError(f'dt_s must be >= 0, got {dt_s}')
        self._set_time_ns(self._now_ns + int(round(dt_s * 1e9)), timeout_s)

    def set_time(self, t_s, timeout_s=10.0):
        """Publish simulated time ``t_s`` (seconds) and wait until followers see it."""
        self._set_time_ns(int(round(t_s * 1e9)), timeout_s)

    def _set_time_ns(self, now_ns, timeout_s):
        self._now_ns = now_ns
        message = Clock()
        message.clock = Time(nanoseconds=now_ns).to_msg()

        def followers_see_it():
            # And every interpolator's sim-time loop thread ran the ticks due by then (they
            # run on that thread, woken by the /clock callback): after advance() its ticks
            # are certain too, as an executor timer's are after spin_pending().
            return all(
                node.get_clock().now().nanoseconds == now_ns for node in self._followers) and all(
                node.sim_handoff.caught_up() for node in self._env.nodes()
                if getattr(node, 'sim_handoff', None) is not None)

        deadline = time.monotonic() + timeout_s
        while True:
            self._publisher.publish(message)
            if spin_until(self._env.executor, followers_see_it, 0.2):
                return
            if time.monotonic() > deadline:
                raise AssertionError(f'followers did not reach sim time {now_ns} ns')
