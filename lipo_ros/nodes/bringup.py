"""
The ``smoother`` executable: the whole chain (receiver, smoother, interpolator) in one process.

``ros2 run lipo_ros smoother`` is the one command users type. ``--standalone`` (before
``--ros-args``) runs the smoother node alone, for split deployments where ``chunk_receiver``
and ``interpolator`` run on other hosts.
"""

from lipo_ros.nodes.chunk_receiver import ChunkReceiver
from lipo_ros.nodes.common import spin_node_main
from lipo_ros.nodes.interpolator import Interpolator
from lipo_ros.nodes.smoother import Smoother
from rclpy.utilities import remove_ros_args


def make_chain(with_interpolator: bool = True, **kwargs):
    """
    Create the three nodes (kwargs such as context= go to every node).

    In one process the receiver hands validated chunks straight to the smoother (no DDS hop
    on the latency-critical path); it still publishes them on /lipo/chunk for observers.
    ``with_interpolator=False`` leaves the interpolator out (it runs in its own process, e.g.
    on the robot PC: its 400 Hz loop then shares no GIL with the QP).
    """
    receiver = ChunkReceiver(**kwargs)
    smoother = Smoother(subscribe_validated_chunks=False, **kwargs)
    receiver.chunk_listeners.append(smoother.submit_chunk)
    nodes = [receiver, smoother]
    if with_interpolator:
        nodes.append(Interpolator(**kwargs))
    return nodes


def smoother_main(args=None):
    """Entry point of ``ros2 run lipo_ros smoother [--standalone]``."""
    argv = remove_ros_args(args=args)
    standalone = '--standalone' in argv[1:]
    unknown = [a for a in argv[1:] if a != '--standalone']
    if unknown:
        raise SystemExit(f'smoother: unknown arguments {unknown} (use --standalone, and '
                         '--ros-args for ROS arguments)')
    spin_node_main((lambda: Smoother()) if standalone else make_chain, args)


__all__ = ['make_chain', 'smoother_main']
