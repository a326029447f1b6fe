"""
The ``smoother`` executable: the whole chain (receiver, smoother, interpolator) in one process.

``ros2 run lipo_ros smoother`` is the one command users type. ``--standalone`` (before
``--ros-args``) runs the smoother node alone, for split deployments where ``chunk_receiver``
and ``interpolator`` run on other hosts.
"""

from functools import partial
from typing import List

from lipo_ros.conversions import seconds_to_duration, seconds_to_time, time_to_seconds
from lipo_ros.core.qp import HISTORY_STEPS
from lipo_ros.nodes.chunk_receiver import ChunkReceiver
from lipo_ros.nodes.common import spin_node_main, use_clock_time_source
from lipo_ros.nodes.interpolator import Interpolator
from lipo_ros.nodes.smoother import make_prioritised_smoother, Smoother
from lipo_ros.parameters import LIPO_PARAMETERS
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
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
    prefix = remapped_node_name(**kwargs)
    receiver = ChunkReceiver(**_named(kwargs, prefix, ChunkReceiver))
    smoother = Smoother(subscribe_validated_chunks=False, **_named(kwargs, prefix, Smoother))
    receiver.chunk_listeners.append(smoother.submit_chunk)
    nodes = [receiver, smoother]
    if with_interpolator:
        interpolator = Interpolator(subscribe_plans=False,
                                    **_named(kwargs, prefix, Interpolator))
        smoother.plan_listeners.append(lambda plan: interpolator.submit_plan(*plan_as_sent(plan)))
        nodes.append(interpolator)
    SharedParameters(nodes)
    share_time_source(nodes, owner=smoother)
    if prefix:
        smoother.get_logger().info(
            f'__node:={prefix} names the chain: '
            + ', '.join(node.get_fully_qualified_name() for node in nodes))
    return nodes


def share_time_source(nodes: List[Node], owner: Node) -> None:
    """
    Drive the clocks of all nodes from ``owner``'s time source: one /clock subscription.

    With use_sim_time every rclpy node subscribes to /clock itself; in the one-process chain
    that was three subscriptions taking and converting every /clock message (executor CPU
    93 % at Gazebo's 1 kHz, issue 15). The other nodes' time sources are detached (their
    /clock subscriptions destroyed) and their clocks attached to the owner's, which then sets
    every clock on each message; timers and clock jump callbacks of every node still run on
    their own clock. The owner's is a common.ClockTimeSource, which takes /clock as raw
    bytes. Only for nodes whose use_sim_time equals the owner's (the same params file): a
    node configured otherwise keeps its own time source. rclpy has no public accessor for a
    node's TimeSource, hence Node._time_source.
    """
    sim_time = owner.get_parameter('use_sim_time').value
    source = use_clock_time_source(owner)
    for node in nodes:
        if node is owner or node.get_parameter('use_sim_time').value != sim_time:
            continue
        node._time_source.detach_node()
        source.attach_clock(node.get_clock())


# The default node names are this prefix and one suffix per node (lipo_smoother, ...).
DEFAULT_PREFIX = 'lipo'
_SUFFIXES = {ChunkReceiver: '_chunk_receiver', Smoother: '_smoother',
             Interpolator: '_interpolator'}
_PROBE_NAME = 'lipo_chain_name_probe'


def remapped_node_name(context=None, cli_args=None, use_global_arguments=True,
                       **_) -> str:
    """
    Return the name a ``__node:=`` remap gives every node of this context, or '' if none.

    rcl applies such a remap to every node in the process: ``smoother --ros-args -r
    __node:=arm`` made all three nodes ``/arm`` (their services and parameters collided). A
    probe node that is never spun shows whether the remap is there; the chain then takes the
    remapped name as the prefix of its three names (arm_chunk_receiver, arm_smoother,
    arm_interpolator) and gives each node its own remap, which rcl applies before the
    global one. ``__node:=lipo`` thus gives the default names.
    """
    probe = Node(_PROBE_NAME, context=context, cli_args=cli_args,
                 use_global_arguments=use_global_arguments, enable_rosout=False,
                 start_parameter_services=False)
    name = probe.get_name()
    probe.destroy_node()
    return '' if name == _PROBE_NAME else name


def _named(kwargs: dict, prefix: str, node_class) -> dict:
    """Return the node's kwargs, with a node-local name remap when the chain is renamed."""
    if not prefix:
        return kwargs
    named = dict(kwargs)
    named['cli_args'] = list(kwargs.get('cli_args') or []) + [
        '--ros-args', '-r', f'__node:={prefix}{_SUFFIXES[node_class]}']
    return named


class SharedParameters:
    """
    Keeps the writable LiPo parameters equal on the nodes of the one-process chain.

    Each node declares them (each uses some: the receiver validates chunks against the limits
    and the timing rules, the interpolator clamps to the limits, the smoother uses them all),
    so a change on one node alone left the others on the old values: ``ros2 param set
    /lipo_smoother position_upper_rad ...`` moved the smoother's limits but not the
    receiver's clamp or the interpolator's. Now a change on any of them is validated on every
    node first (rejected as a whole, with the node and the reason, if one refuses it) and
    then applied to all. In split deployments each process has its own copy: set it on each.
    """

    NAMES = frozenset(spec.name for spec in LIPO_PARAMETERS if not spec.read_only)

    def __init__(self, nodes: List[Node]):
        self._nodes = list(nodes)
        self._forwarding = False
        for node in self._nodes:
            node.add_on_set_parameters_callback(partial(self._check, node))
            node.add_post_set_parameters_callback(partial(self._forward, node))

    def _shared(self, parameters: List[Parameter]) -> List[Parameter]:
        return [p for p in parameters if p.name in self.NAMES]

    def _check(self, origin: Node, parameters: List[Parameter]) -> SetParametersResult:
        shared = self._shared(parameters)
        if self._forwarding or not shared:
            return SetParametersResult(successful=True)
        # The node that was asked first (rclpy runs this callback before the node's own): a
        # change it refuses is refused, and logged, there, as without the other nodes.
        result = origin.parameters.check(parameters)
        if not result.successful:
            return result
        for node in self._nodes:
            if node is origin:
                continue
            result = node.parameters.check(shared)
            if not result.successful:
                return SetParametersResult(
                    successful=False, reason=f'{node.get_name()} (same process): '
                                             f'{result.reason}')
        return SetParametersResult(successful=True)

    def _forward(self, origin: Node, parameters: List[Parameter]) -> None:
        shared = self._shared(parameters)
        if self._forwarding or not shared:
            return
        self._forwarding = True
        try:
            for node in self._nodes:
                if node is origin:
                    continue
                result = node.set_parameters_atomically(shared)
                if not result.successful:  # checked above, so only if a node changed since
                    node.get_logger().error(f'shared parameter change from '
                                            f'{origin.get_name()} not applied here: '
                                            f'{result.reason}')
        finally:
            self._forwarding = False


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


__all__ = ['make_chain', 'make_prioritised_chain', 'remapped_node_name', 'share_time_source',
           'SharedParameters', 'smoother_main']
