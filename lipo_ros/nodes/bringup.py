"""
The ``smoother`` executable: the whole chain (receiver, smoother, interpolator) in one process.

``ros2 run lipo_ros smoother`` is the one command users type. ``--standalone`` (before
``--ros-args``) runs the smoother node alone, for split deployments where ``chunk_receiver``
and ``interpolator`` run on other hosts.
"""

from lipo_ros.conversions import seconds_to_duration, seconds_to_time, time_to_seconds
from lipo_ros.core.qp import HISTORY_STEPS
from lipo_ros.nodes.chunk_receiver import ChunkReceiver
from lipo_ros.nodes.common import spin_node_main
from lipo_ros.nodes.interpolator import Interpolator
from lipo_ros.nodes.smoother import make_prioritised_smoother, Smoother
from rclpy.utilities import remove_ros_args


def make_chain(with_interpolator: bool = True, **kwargs):
    """
    Create the three nodes (kwargs such as context= go to every node).

    In one process the receiver hands validated chunks straight to the smoother and the
    smoother hands plans straight to the interpolator (no DDS hop on the latency-critical
    path); both are still published (/lipo/chunk, /lipo/plan) for observers.
    ``with_interpolator=False`` leaves the interpolator out (it runs in its own process, e.g.
    on the robot PC: its 400 Hz loop then shares no GIL with the QP).
    """
    receiver = ChunkReceiver(**kwargs)
    smoother = Smoother(subscribe_validated_chunks=False, **kwargs)
    receiver.chunk_listeners.append(smoother.submit_chunk)
    nodes = [receiver, smoother]
    if with_interpolator:
        interpolator = Interpolator(subscribe_plans=False, **kwargs)
        smoother.plan_listeners.append(lambda plan: interpolator.submit_plan(*plan_as_sent(plan)))
        nodes.append(interpolator)
    return nodes


def plan_as_sent(plan):
    """
    Return (start_s, dt, positions) of a Plan exactly as /lipo/plan carries it.

    The message drops the history rows and carries the start and the point times in integer
    nanoseconds (the interpolator takes dt from the first two points); the in-process
    hand-over does the same, so both paths give the interpolator the same plan, bit for bit.
    """
    start_s = time_to_seconds(seconds_to_time(plan.start_time_s))
    dt = time_to_seconds(seconds_to_duration(plan.dt_s))
    return start_s, dt, plan.samples[HISTORY_STEPS:]


def smoother_main(args=None):
    """Entry point of ``ros2 run lipo_ros smoother [--standalone]``."""
    argv = remove_ros_args(args=args)
    standalone = '--standalone' in argv[1:]
    unknown = [a for a in argv[1:] if a != '--standalone']
    if unknown:
        raise SystemExit(f'smoother: unknown arguments {unknown} (use --standalone, and '
                         '--ros-args for ROS arguments)')
    spin_node_main(make_prioritised_smoother if standalone else make_prioritised_chain, args)


def make_prioritised_chain():
    """
    Create the chain for the executable: its executor runs in this thread (see Smoother).

    The executor runs the QP, so it stays below the 400 Hz loop's priority (and at normal
    scheduling when the loop is).
    """
    nodes = make_chain()
    interpolator = nodes[2]
    nodes[1].prioritise_executor_thread(below=interpolator.loop_priority)
    return nodes


__all__ = ['make_chain', 'make_prioritised_chain', 'smoother_main']
