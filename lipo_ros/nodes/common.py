"""What the three nodes share: parameter declaration and validation, QoS, diagnostics, main()."""

from collections import Counter
import copy
import faulthandler
import gc
import os
import signal
import threading
import time
import traceback
from typing import Callable, Dict, Iterable, List, Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from lipo_ros.conversions import clock_nanoseconds
from lipo_ros.parameters import (BOOL, config_from_values, DOUBLE, DOUBLE_ARRAY, INT,
                                 LIPO_PARAMETERS, NODE_PARAMETERS, ParameterSpec, STRING,
                                 STRING_ARRAY)
from lipo_ros.realtime import set_fifo_priority
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
import rclpy
from rclpy.clock import JumpThreshold
from rclpy.clock_type import ClockType
from rclpy.duration import Duration
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, qos_profile_sensor_data, QoSPolicyKind,
                       QoSProfile, ReliabilityPolicy)
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from rclpy.time import Time
from rclpy.time_source import CLOCK_TOPIC, TimeSource
from rosgraph_msgs.msg import Clock

# Chunks are rare and large: reliable so none is lost on the wire, and only the newest few
# are worth queueing (a backlog of old chunks would only be rejected as stale).
CHUNK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
# A late-joining interpolator (split deployment, restart) must get the plan in force now.
PLAN_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Requests are events: a stale one is useless, a lost one is re-sent after request_timeout_s.
REQUEST_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
# Streamed commands: only the newest matters; reliable matches JTC's default subscription.
COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
# Joint states: sensor data (best effort matches both reliable and best-effort publishers).
JOINT_STATE_QOS = qos_profile_sensor_data
DIAGNOSTICS_QOS = 10
# As robot_state_publisher publishes the URDF: latched, so a node started later still gets it.
ROBOT_DESCRIPTION_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                   reliability=ReliabilityPolicy.RELIABLE,
                                   durability=DurabilityPolicy.TRANSIENT_LOCAL)

# The subscriptions that users feed from their own publishers (chunks, joint states, the
# URDF) take start-up overrides of the two policies that decide whether endpoints match at
# all: qos_overrides.<resolved topic>.subscription.reliability / .durability (read-only
# parameters, rclpy's QoSOverridingOptions). History and depth stay as designed above.
FOREIGN_INPUT_OVERRIDES = QoSOverridingOptions(
    policy_kinds=(QoSPolicyKind.RELIABILITY, QoSPolicyKind.DURABILITY))


class ForeignInputs:
    """
    Creates the subscriptions fed by the user's publishers, and says why one hears nothing.

    A best-effort policy publisher (sensor-data QoS) never matches the reliable chunk
    subscription, nor a volatile robot_description publisher the transient-local URDF
    subscription: DDS then delivers nothing. On such a publisher a WARN names the topic, the
    policy and the two fixes, and ``incompatible[topic]`` counts the events.
    """

    def __init__(self, node: Node):
        self._node = node
        self.incompatible: Counter = Counter()

    def subscribe(self, msg_type, topic: str, callback, qos, **kwargs):
        """Create the subscription with QoS overrides and the incompatible-QoS warning."""
        resolved = self._node.resolve_topic_name(topic)
        # A copy: rclpy writes the overrides into the profile it is given, and the profiles
        # here are module constants shared by every node of the process.
        qos = copy.copy(qos) if isinstance(qos, QoSProfile) else QoSProfile(depth=qos)
        holder = []
        events = SubscriptionEventCallbacks(
            incompatible_qos=lambda info: self._on_incompatible(resolved, holder[0], info))
        subscription = self._node.create_subscription(
            msg_type, topic, callback, qos, event_callbacks=events,
            qos_overriding_options=FOREIGN_INPUT_OVERRIDES, **kwargs)
        holder.append(subscription)
        return subscription

    def _on_incompatible(self, topic: str, subscription, info) -> None:
        self.incompatible[topic] += 1
        policy = QoSPolicyKind(info.last_policy_kind).name.lower()
        wanted = {'reliability': subscription.qos_profile.reliability.name.lower(),
                  'durability': subscription.qos_profile.durability.name.lower()}
        self._node.get_logger().warning(
            f'a publisher on {topic} has QoS incompatible with this subscription ({policy}: '
            f'it needs {wanted.get(policy, "a compatible setting")}): nothing it sends '
            f'arrives. Publish with {policy} {wanted.get(policy, "matching")}, or start this '
            f'node with -p qos_overrides.{topic}.subscription.{policy}:=<the value of the '
            f'publisher> ({self.incompatible[topic]} such publishers so far)')


_TYPES = {
    BOOL: Parameter.Type.BOOL, INT: Parameter.Type.INTEGER, DOUBLE: Parameter.Type.DOUBLE,
    STRING: Parameter.Type.STRING, DOUBLE_ARRAY: Parameter.Type.DOUBLE_ARRAY,
    STRING_ARRAY: Parameter.Type.STRING_ARRAY,
}


def descriptor_for(spec: ParameterSpec) -> ParameterDescriptor:
    """Build the ParameterDescriptor (description, range, read-only) of one spec."""
    descriptor = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    if spec.low is not None and spec.kind in (DOUBLE, DOUBLE_ARRAY):
        descriptor.floating_point_range = [FloatingPointRange(
            from_value=float(spec.low), to_value=float(spec.high), step=0.0)]
        if spec.kind == DOUBLE_ARRAY:
            descriptor.additional_constraints = (
                f'every element in [{spec.low}, {spec.high}]')
    if spec.low is not None and spec.kind == INT:
        descriptor.integer_range = [IntegerRange(from_value=int(spec.low),
                                                 to_value=int(spec.high), step=1)]
    return descriptor


def declare_specs(node: Node, specs: Iterable[ParameterSpec]) -> None:
    """Declare every spec with its descriptor and a value (empty arrays typed, not unset)."""
    for spec in specs:
        if node.has_parameter(spec.name):  # declared by another group already
            continue
        if isinstance(spec.default, list) and not spec.default:
            _declare_empty_array(node, spec)
        else:
            node.declare_parameter(spec.name, spec.default, descriptor_for(spec))


def _declare_empty_array(node: Node, spec: ParameterSpec) -> None:
    """
    Declare an array parameter whose default is empty, initialised to a typed empty array.

    rclpy infers [] as a byte array, so such a parameter is declared by type; left like that
    it stays unset, and rclpy's get_parameters service then answers the whole request with an
    empty list: ``ros2 param dump`` printed ``{}`` and rqt_reconfigure showed nothing. rclpy
    cannot declare a typed empty value directly (Jazzy's declare_parameter rejects a
    ParameterValue) and refuses to set a read-only one, so the value is set while the
    parameter is still writable and the read-only descriptor applied afterwards.
    """
    descriptor = descriptor_for(spec)
    writable = ParameterDescriptor()
    writable.description = descriptor.description
    node.declare_parameter(spec.name, _TYPES[spec.kind], writable)
    try:
        node.get_parameter(spec.name)
    except ParameterUninitializedException:  # no override from a params file or the caller
        node.set_parameters([Parameter(spec.name, _TYPES[spec.kind], [])])
    descriptor.type = _TYPES[spec.kind].value
    node.set_descriptor(spec.name, descriptor)


def parameter_values(node: Node, specs: Iterable[ParameterSpec],
                     overrides: Optional[Dict[str, object]] = None) -> Dict[str, object]:
    """Return the specs' parameter values, with proposed overrides applied."""
    values = {}
    for spec in specs:
        try:
            value = node.get_parameter(spec.name).value
        except ParameterUninitializedException:  # an array declared by type, never set
            value = None
        if value is None:
            value = []
        values[spec.name] = list(value) if isinstance(value, (list, tuple)) or hasattr(
            value, 'tolist') else value
    for name, value in (overrides or {}).items():
        values[name] = list(value) if hasattr(value, '__len__') and not isinstance(
            value, str) else value
    return values


def check_array_ranges(specs: Dict[str, ParameterSpec], values: Dict[str, object]) -> str:
    """Return a reason string for the first array element outside its range, else ''."""
    for name, value in values.items():
        spec = specs.get(name)
        if spec is None or spec.kind != DOUBLE_ARRAY or spec.low is None:
            continue
        for element in value or []:
            if not spec.low <= float(element) <= spec.high:
                return f'{name}: element {element} is outside [{spec.low}, {spec.high}]'
    return ''


class LipoParameters:
    """
    Declares the shared LiPo parameters on a node and validates every change as a whole.

    Cross-field rules live in LipoConfig; a proposed change is rejected with its reason
    (SetParametersResult) before it takes effect, and ``on_config`` runs after it did.
    """

    def __init__(self, node: Node, extra_specs: Iterable[ParameterSpec],
                 on_config: Callable[[object], None],
                 extra_check: Optional[Callable[[Dict[str, object]], str]] = None):
        self._node = node
        self._specs = {s.name: s for s in
                       list(LIPO_PARAMETERS) + list(extra_specs) + list(NODE_PARAMETERS)}
        self._on_config = on_config
        self._extra_check = extra_check
        declare_specs(node, self._specs.values())
        values = parameter_values(node, self._specs.values())
        reason = check_array_ranges(self._specs, values) or (
            extra_check(values) if extra_check else '')
        if reason:
            raise ValueError(reason)
        self.config = config_from_values(values)
        node.add_on_set_parameters_callback(self._validate)
        node.add_post_set_parameters_callback(self._apply)

    def value(self, name: str):
        """Return the value of one parameter (arrays as lists, unset arrays as [])."""
        return parameter_values(self._node, [self._specs[name]])[name]

    def check(self, parameters: List[Parameter]) -> SetParametersResult:
        """Validate a proposed change as this node would, without applying it."""
        return self._validate(parameters)

    def _validate(self, parameters: List[Parameter]) -> SetParametersResult:
        changes = {p.name: p.value for p in parameters if p.name in self._specs}
        if not changes:
            return SetParametersResult(successful=True)
        values = parameter_values(self._node, self._specs.values(), changes)
        reason = check_array_ranges(self._specs, changes)
        if not reason and self._extra_check:
            reason = self._extra_check(values)
        if not reason:
            try:
                config_from_values(values)
            except ValueError as error:
                reason = str(error)
        if reason:
            self._node.get_logger().warning(f'rejected parameter change: {reason}')
        return SetParametersResult(successful=not reason, reason=reason)

    def _apply(self, parameters: List[Parameter]) -> None:
        if not any(p.name in self._specs for p in parameters):
            return
        self.config = config_from_values(parameter_values(self._node, self._specs.values()))
        self._on_config(self.config)


# Reject reason of a message whose processing raised an unexpected exception.
INTERNAL_ERROR = 'internal_error'


class RejectCounter:
    """Counts rejects by reason and throttles their log lines per reason."""

    def __init__(self, node: Node, throttle_s: float = 2.0):
        self._node = node
        self._throttle_s = throttle_s
        self.counts: Counter = Counter()
        self._last_log: Dict[str, float] = {}

    def reject(self, reason: str, message: str) -> None:
        """Count one reject and log it unless the same reason logged recently."""
        self.counts[reason] += 1
        now = time.monotonic()
        if now - self._last_log.get(reason, -1e9) >= self._throttle_s:
            self._last_log[reason] = now
            self._node.get_logger().warning(
                f'chunk rejected ({reason}, {self.counts[reason]} so far): {message}')

    def internal_error(self, what: str) -> None:
        """
        Count the exception being handled as an ``internal_error`` reject of ``what``.

        The first one logs its traceback (a bug to report), later ones one throttled line:
        a message that trips the same bug at 30 Hz must not flood the log.
        """
        if not self.counts[INTERNAL_ERROR]:
            self.counts[INTERNAL_ERROR] += 1
            self._node.get_logger().error(
                f'{what} rejected (internal_error): the node keeps running; please report '
                f'this traceback:\n{traceback.format_exc()}')
            self._last_log[INTERNAL_ERROR] = time.monotonic()
            return
        self.reject(INTERNAL_ERROR, f'{what}: {traceback.format_exc(limit=0).strip()}')

    @property
    def total(self) -> int:
        """Return the number of rejects so far."""
        return sum(self.counts.values())


def publish_diagnostics(node: Node, publisher, component: str, level: bytes, message: str,
                        values: Dict[str, object]) -> None:
    """
    Publish one DiagnosticArray with a status named '<fully qualified node name>: <component>'.

    The namespace in the name and the hardware_id tell robots apart on the one /diagnostics
    topic they share (two robots' '/robot1/lipo_smoother: smoother' and
    '/robot2/lipo_smoother: smoother'; before, both were 'lipo_smoother: smoother').
    """
    array = DiagnosticArray()
    array.header.stamp = node.get_clock().now().to_msg()
    array.status = [diagnostic_status(f'{node.get_fully_qualified_name()}: {component}',
                                      hardware_id(node), level, message, values)]
    publisher.publish(array)


def hardware_id(node: Node) -> str:
    """Return the hardware_id parameter, or the namespace without '/' when it is empty."""
    configured = node.get_parameter('hardware_id').value if node.has_parameter(
        'hardware_id') else ''
    return configured or node.get_namespace().strip('/') or 'lipo_ros'


def diagnostic_status(name: str, hardware_id: str, level: bytes, message: str,
                      values: Dict[str, object]) -> DiagnosticStatus:
    """Build a DiagnosticStatus with its key values as strings."""
    return DiagnosticStatus(
        level=level, name=name, message=message, hardware_id=hardware_id,
        values=[KeyValue(key=k, value=_format(v)) for k, v in values.items()])


def _format(value) -> str:
    if isinstance(value, float):
        return f'{value:.6g}'
    return str(value)


# A backward step of the ROS clock under wall time smaller than this is not acted on.
CLOCK_STEP_BACKWARD_S = 0.05


class ClockStepDetector:
    """
    Sees a step of the ROS clock under wall time, which rcl reports to no jump callback.

    rcl calls jump callbacks only for the ROS time override (sim time); a system clock step
    (NTP at boot on a robot without an RTC) changes ROS time between two ticks by more (or
    less) than the steady clock did. ``check`` compares the two between calls: a late tick
    moves both equally, so load is not a jump.
    """

    def __init__(self, forward_threshold_s: float):
        """Detect steps forward beyond ``forward_threshold_s`` and any step backward."""
        self._forward_threshold_s = forward_threshold_s
        self._last: Optional[tuple] = None

    def check(self, ros_s: float, steady_s: float) -> bool:
        """Return True if ROS time jumped since the last call (ROS and steady seconds)."""
        last, self._last = self._last, (ros_s, steady_s)
        if last is None:
            return False
        step_s = (ros_s - last[0]) - (steady_s - last[1])
        # Backward only beyond CLOCK_STEP_BACKWARD_S: the two clocks are read one after the
        # other, and a thread preempted between the reads (the 400 Hz loop takes the GIL every
        # 50 us) sees a difference of milliseconds. With 1 ms a loaded demo run took one such
        # read-out for a step and restarted the plan at the measured state, a 0.18 rad jerk.
        return step_s > self._forward_threshold_s or step_s < -CLOCK_STEP_BACKWARD_S


def watch_clock_jumps(node: Node, forward_s: float, on_jump: Callable):
    """
    Call ``on_jump(jump)`` after the node's ROS time jumps; return (handler, step detector).

    rcl reports a backward jump, or a forward one beyond ``forward_s``, of the ROS time
    override (sim time) to the callback; keep the handler alive. Under wall time no callback
    comes for a system clock step: the returned ClockStepDetector (None under sim time) is for
    the caller's tick to compare ROS time with the steady clock.
    """
    handler = node.get_clock().create_jump_callback(
        JumpThreshold(min_forward=Duration(seconds=forward_s),
                      min_backward=Duration(nanoseconds=-1), on_clock_change=True),
        post_callback=on_jump)
    detector = (None if node.get_parameter('use_sim_time').value
                else ClockStepDetector(forward_s))
    return handler, detector


def first_grid_time_ns(now_ns: int, period_ns: int) -> int:
    """Return the first grid time k * period_ns at or after ``now_ns`` (integer arithmetic)."""
    return -(-now_ns // period_ns) * period_ns


def watch_every_time_change(node: Node, callback: Callable[[object], None]):
    """
    Call ``callback(jump)`` on every change of ``node``'s ROS time; return the handle to keep.

    A jump callback with thresholds of 1 ns either way: under sim time that is every /clock
    message, on the thread that sets the clock (the executor's).
    """
    return node.get_clock().create_jump_callback(
        JumpThreshold(min_forward=Duration(nanoseconds=1),
                      min_backward=Duration(nanoseconds=-1), on_clock_change=True),
        post_callback=callback)


class SimTimeTimer:
    """
    A timer on the node's sim time: its callback runs once per grid time k * period.

    It runs at the first ROS time at or after each grid time (so at most once per /clock: at
    60 Hz /clock a 400 Hz timer runs 60 times a sim second); after a jump back the grid goes
    on from the new time. Not an rcl timer: rclpy's EventsExecutor (Jazzy 7.1.6,
    timers_manager.cpp) enqueues one DispatchTimer per UpdateTimers pass that finds a timer
    due, without looking whether one is queued already, and its DispatchTimer calls
    rcl_timer_call, which does not check that the timer is due and moves the next call a
    period on. A pass left queued by the previous dispatch plus the one of the /clock that
    made the timer due dispatched it twice: two ticks at one sim time, the next a period late
    (the interpolator's first ticks: 100.0025, 100.0025, 100.0075). The rcl timer re-armed
    (period set to the remainder, reset) after such an early call kept the grid, but a reset
    queues another pass: re-armed on every early call the early calls multiplied (7122 instead
    of 212 in test_interpolator_lead), re-armed once per tick a second early call in a tick
    left the timer a period late (140 of those 212).

    Here a clock jump callback (every change of the node's ROS time, i.e. the /clock callback,
    on the executor thread) queues a task in the node's executor when a grid time is due, at
    most one until it ran (Jazzy's EventsExecutor supports no guard conditions); the task runs
    ``callback(now)`` if a grid time is still due. A call with none due (``early_calls``) runs
    nothing, and there is no rcl state to put back.
    """

    def __init__(self, node: Node, period_s: float, callback: Callable[[object], None]):
        """Call ``callback(now)`` (the ROS time) every ``period_s`` of the node's ROS clock."""
        self._node = node
        self._callback = callback
        self._period_ns = int(round(period_s * 1e9))
        self.early_calls = 0
        # Both callbacks run on the thread that sets the clock and the executor's: a lock,
        # not the interpreter's bytecode boundaries, keeps the grid state consistent.
        self._lock = threading.Lock()
        self._next_ns: Optional[int] = None   # the next grid time due; None: the first time
        self._last_ns: Optional[int] = None
        self._queued = False
        self._jump_handle = watch_every_time_change(node, self._on_time)

    def _on_time(self, jump) -> None:
        now_ns = self._node.get_clock().now().nanoseconds
        with self._lock:
            if self._last_ns is not None and now_ns < self._last_ns:
                # A jump back: the next grid time at or after the new time.
                self._next_ns = first_grid_time_ns(now_ns, self._period_ns)
            self._last_ns = now_ns
            executor = self._node.executor
            if (self._queued or executor is None
                    or (self._next_ns is not None and now_ns < self._next_ns)):
                return
            self._queued = True
        executor.create_task(self._on_due)

    def _on_due(self) -> None:
        now = self._node.get_clock().now()
        with self._lock:
            self._queued = False
            now_ns = now.nanoseconds
            if self._next_ns is not None and now_ns < self._next_ns:
                self.early_calls += 1
                return
            self._next_ns = (now_ns // self._period_ns + 1) * self._period_ns
        self._callback(now)


class ClockTimeSource(TimeSource):
    """
    rclpy's TimeSource with /clock taken as raw bytes: one subscription sets many clocks.

    The one-process chain's three clocks follow one /clock subscription (bringup
    share_time_source). rclpy's own converts every message to a Clock and a Time message
    object, then to an rclpy Time, before it sets each clock through its Python wrapper;
    at a simulator's 1 kHz that Python work ran on the executor thread for every message.
    Here the stamp is read from the bytes (conversions.clock_nanoseconds), one rclpy Time
    is made and the clocks' handles are set directly. The rest is rclpy's: the QoS (best
    effort, depth 1), use_sim_time switching the subscription on and off, the last time
    given to a clock attached later. With spin_for (below): executor thread CPU 16.2-19.9 %
    instead of 21.2-31.2 % with /clock and joint states at 1 kHz (bench_runtime inputs1k, four
    runs side by side, README Benchmarks).
    """

    _handles: tuple = ()

    def _subscribe_to_clock_topic(self) -> None:
        if self._clock_sub is None:
            node = self._get_node()
            if node is not None:
                self._clock_sub = node.create_subscription(
                    Clock, CLOCK_TOPIC, self._on_clock_bytes,
                    QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT), raw=True)

    def attach_clock(self, clock) -> None:
        """Attach a ROS clock (as rclpy's) and keep its handle for the per-message set."""
        super().attach_clock(clock)
        self._handles = tuple(c.handle for c in self._associated_clocks)

    def _on_clock_bytes(self, data: bytes) -> None:
        time = Time(nanoseconds=clock_nanoseconds(data), clock_type=ClockType.ROS_TIME)
        self._last_time_set = time
        point = time._time_handle
        for handle in self._handles:
            # What ROSClock.set_ros_time_override does after its type check.
            with handle:
                handle.set_ros_time_override(point)


def use_clock_time_source(node: Node) -> ClockTimeSource:
    """
    Replace ``node``'s rclpy TimeSource by a ClockTimeSource driving the same clock.

    rclpy has no public accessor for a node's TimeSource, hence Node._time_source. The old
    one's /clock subscription and its use_sim_time callback go with it.
    """
    old = node._time_source
    old.detach_node()
    node.remove_on_set_parameters_callback(old._on_parameter_event)
    source = ClockTimeSource(node=node)
    source.attach_clock(node.get_clock())
    node._time_source = source
    return source


SPIN_TIMEOUT_S = 0.1


def spin_for(executor, seconds: float) -> None:
    """
    Run ``executor``'s callbacks for ``seconds`` of wall time, in one call into it.

    spin_once returns after every callback: with a simulator's /clock and joint states at
    1 kHz the loop around it ran 2000-2400 times a second, each time rclpy.ok(), a clock
    read and the way back into the executor. spin_until_future_complete with a future that
    never completes stays in the executor until the timeout (rclpy's EventsExecutor: in C++,
    the GIL released while it waits); the same wait for the SingleThreadedExecutor.
    """
    if seconds > 0.0:
        executor.spin_until_future_complete(Future(), timeout_sec=seconds)


def freeze_startup_objects() -> None:
    """
    Move everything allocated at start-up out of the garbage collector's reach.

    With rclpy and the nodes loaded, a full (generation 2) collection takes about 30 ms here,
    holding the GIL: twelve missed 400 Hz ticks. After gc.freeze() it takes microseconds.
    """
    gc.collect()
    gc.freeze()


def prioritise_calling_thread(node: Node, priority: int, thread: str, otherwise: str) -> None:
    """Put the calling thread under SCHED_FIFO ``priority`` (0 = leave it); warn if refused."""
    if priority <= 0:
        return
    error = set_fifo_priority(priority)
    if error:
        node.get_logger().warning(
            f'could not enable SCHED_FIFO priority {priority} for {thread} ({error}); '
            f'{otherwise} (grant CAP_SYS_NICE or set rtprio in /etc/security/limits.conf)')


class StopRequest:
    """
    Remember SIGINT / SIGTERM in a flag that the spin loop polls, instead of raising.

    Python's default SIGINT handler raises KeyboardInterrupt wherever the main thread happens
    to be. Inside rclpy's pybind11 take (converting a message to Python) it surfaces as
    ``RuntimeError: Unable to convert call argument`` while rclpy's own handler, which shuts
    the context down from a thread of its own, has not run yet: about one Ctrl-C in ten here
    ended in a traceback and exit status 1. A flag is read only between spins.
    spin_node_main starts rclpy without its own handlers (SignalHandlerOptions.NO): they shut
    the context down at once, and the smooth stop after the first signal needs it.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signal_number: Optional[int] = None
        # Never put back: a signal that arrives while the nodes shut down (Python may run its
        # handler only then) must not raise from the cleanup code.
        for number in self.SIGNALS:
            signal.signal(number, self._on_signal)

    def _on_signal(self, number, frame) -> None:
        if self.signal_number is not None:
            # A second signal (Ctrl-C twice, launch escalating SIGINT to SIGTERM): the caller
            # does not want to wait for the clean shutdown. Leave now, without a traceback.
            os.write(2, f'second signal ({signal.Signals(number).name}): exiting without '
                        'cleanup\n'.encode())
            os._exit(128 + number)
        self.signal_number = number

    @property
    def requested(self) -> bool:
        """Whether SIGINT or SIGTERM has arrived."""
        return self.signal_number is not None


def make_executor(nodes: Iterable[Node], context=None):
    """
    Return rclpy's EventsExecutor unless a node sets ``events_executor`` false.

    The SingleThreadedExecutor rebuilds its wait set in Python on every wake-up; at a
    simulator's 1 kHz /clock plus joint_state_broadcaster at 1 kHz that took 21-41 % of a
    core (while its process took only 378-766 of the 1000 messages a second), and under sim
    time the 400 Hz ticks (a timer in the executor) came at 114-258 per second. The
    EventsExecutor (C++, one event per message) took 17.5-21.6 % with 354-398 ticks per
    second (bench_runtime inputs1k, 7 runs, each side by side; README Benchmarks). It was
    opt-in while it was experimental in Jazzy; it is the default now (the node test files
    run with either, LIPO_TEST_EXECUTOR=events|single; .ci/run runs test_nodes.py with both),
    and ``events_executor: false`` is the way back. Under sim
    time it dispatched a due timer twice when a /clock arrived while a dispatch was queued
    (two ticks at one sim time, then a skipped period): the sim-time timers are SimTimeTimer
    (no rcl timer) or, for the interpolator's ticks, its loop thread. A node without the
    parameter does not vote.
    """
    nodes = list(nodes)
    if any(node.has_parameter('events_executor')
           and not node.get_parameter('events_executor').value for node in nodes):
        return rclpy.executors.SingleThreadedExecutor(context=context)
    from rclpy.experimental import EventsExecutor
    return EventsExecutor(context=context)


# Wall time a smooth stop on SIGINT / SIGTERM may take beyond its stop tail: well inside
# launch's 5 s between SIGINT and SIGTERM (and SIGTERM and SIGKILL).
STOP_MARGIN_S = 0.5
MAX_STOP_WAIT_S = 4.0


def stop_motion_smoothly(nodes: Iterable[Node], spin_once: Callable[[], None],
                         wall_clock: Callable[[], float] = time.monotonic) -> bool:
    """
    Bring every node that drives motion to rest, spinning meanwhile; True if all came to rest.

    A node drives motion if it has ``begin_smooth_stop()`` (it starts a stop tail from what
    is committed and returns the wall time that may take, 0 if at rest) and ``at_rest()``
    (the Smoother). Before, SIGINT / SIGTERM ended the command stream at once and JTC held
    the last point: a velocity step. ``spin_once`` runs callbacks (the 400 Hz stream goes
    on); the wait is bounded by the longest budget.
    """
    movers = [node for node in nodes if hasattr(node, 'begin_smooth_stop')]
    budget_s = max([node.begin_smooth_stop() for node in movers], default=0.0)
    if budget_s <= 0.0:
        return True
    deadline = wall_clock() + min(budget_s, MAX_STOP_WAIT_S)
    while not all(node.at_rest() for node in movers):
        if wall_clock() > deadline:
            for node in movers:
                if not node.at_rest():
                    node.get_logger().error('shutdown: not at rest within '
                                            f'{min(budget_s, MAX_STOP_WAIT_S):.2f} s; exiting')
            return False
        spin_once()
    return True


def spin_node_main(node_factory: Callable[..., Node], args=None) -> None:
    """
    Run nodes like demos' talker.py: clean exit on Ctrl-C, SIGTERM and external shutdown.

    On the first SIGINT / SIGTERM the arm is brought to rest first (stop_motion_smoothly),
    then the nodes are destroyed; a second signal exits at once (StopRequest).
    """
    # `kill -USR1 <pid>` prints every thread's stack: what a stuck node is doing, on demand.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    stop = StopRequest()
    # rclpy's own handler would shut the context down on the first signal: no publishing
    # after it, so no smooth stop. The flag is the only reaction to the first signal.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    nodes = []
    try:
        nodes = node_factory()
        if not isinstance(nodes, (list, tuple)):
            nodes = [nodes]
        executor = make_executor(nodes)
        for node in nodes:
            executor.add_node(node)
        freeze_startup_objects()
        # Not executor.spin(): the loop must look at the stop flag, and a bounded spin does so
        # at least every SPIN_TIMEOUT_S (nothing wakes the executor on a signal).
        while rclpy.ok() and not stop.requested:
            spin_for(executor, SPIN_TIMEOUT_S)
        if rclpy.ok():
            stop_motion_smoothly(nodes, lambda: executor.spin_once(timeout_sec=0.01))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # The signal shut the context down while the executor was taking a message: rclpy then
        # raises from the take (seen as RuntimeError) instead of ExternalShutdownException.
    finally:
        for node in nodes:
            shutdown = getattr(node, 'shutdown', None)
            if shutdown is not None:
                shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
