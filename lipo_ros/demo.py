"""
The README's first command: the whole LiPo chain on a simulated arm, with a summary and plots.

``python -m lipo_ros.demo`` (or ``ros2 run lipo_ros demo``) runs the real chunk receiver,
smoother and interpolator nodes in this process, in real (wall) time, the interpolator in its
real-time thread as users run it. A synthetic policy (lipo_ros.synthetic: a pick and a throw,
chunked, with the per-chunk bias, mode switches, noise and inference latency of a learned
policy, and a slow first inference) answers the smoother's chunk requests, and a simulated
position-controlled arm follows the 400 Hz commands. One rclpy Context on its own ROS domain,
localhost-only discovery: headless, no robot, no network, no GPU.

Recorded: every chunk as it reached the receiver, every plan the interpolator switched to, every
400 Hz command (time, q, qd, qdd) and the arm's joint states. Afterwards the replay summary
(lipo_ros.offline) is printed for raw chunks against LiPo, plus the 400 Hz comparison the
controller sees: the same chunks stitched naively (the newest chunk from its arrival on) through
the same quintic interpolation, against the nodes' recorded output. Plots (PNG) and the recording
(npz, replayable with ``python -m lipo_ros.replay``) go to ``--out``.
"""

import argparse
import contextlib
import dataclasses
import math
import os
import signal
import sys
import threading
import time
import types
from typing import Dict, List, Optional, Sequence, Tuple

from lipo_ros import metrics, synthetic
from lipo_ros.core.chunk import ChunkError
from lipo_ros.core.spline import quintic_hermite_coefficients, QuinticSpline
from lipo_ros.offline import (_RawStitcher, AcceptedChunk, active_window, chunk_from_recorded,
                              format_summary, OfflineResult, RecordedChunk, RejectedChunk,
                              summarize)
import numpy as np

DEFAULT_DURATION_S = 15.0
DEFAULT_OUT_DIR = 'demo_out'
DEFAULT_SEED = 0
# Without domain_coordinator, a fixed domain away from the default 0 (localhost-only anyway).
FALLBACK_DOMAIN_ID = 77
# Discovery inside one process takes well under a second; this only bounds a broken setup.
DISCOVERY_TIMEOUT_S = 10.0
SPIN_SLICE_S = 0.02
# The policy stand-in checks for due answers this often (adds half of it to the latency).
POLICY_CHECK_PERIOD_S = 0.005
# The synthetic task is built a little longer than the run, so the policy never runs out.
TASK_MARGIN_S = 5.0
# Plans received by the interpolator are matched to the smoother's outcomes by start time.
PLAN_MATCH_TOLERANCE_S = 1e-5
PLOT_NAME = 'lipo_demo.png'
STREAM_PLOT_NAME = 'lipo_demo_400hz.png'
RECORDING_NAME = 'lipo_demo_recording.npz'
# The JTC doubles (lipo_ros/sim/jtc.py) with README -> Connecting the controller's settings.
DEMO_CONTROLLER = 'arm_controller'
DEMO_POINT_CONTROLLER = 'arm_controller_point_mode'
DEMO_JTC_SETTINGS = {'allow_nonzero_velocity_at_trajectory_end': True,
                     'interpolate_from_desired_state': True, 'cmd_timeout_s': 0.05}
# A controller update counts as a stop when its command did not move (at most this, rad) while
# the interpolator's own trajectory moved by more than STOP_MOVING_RAD between the updates.
STOP_STILL_RAD = 1e-9
STOP_MOVING_RAD = 1e-5
EXIT_FAILED = 1
EXIT_INTERRUPTED = 130


# ------------------------------------------------------------------------------- recording
@dataclasses.dataclass
class Recording:
    """What one demo run recorded, times in seconds on the ROS clock (epoch)."""

    origin_s: float = math.nan
    end_s: float = math.nan
    domain_id: int = -1
    interrupted: bool = False
    config: object = None          # the smoother's LipoConfig
    rate_hz: float = math.nan      # the interpolator's rate
    # (arrival, observation stamp, positions H x J in controller order, time_from_start H)
    chunks: List[Tuple[float, float, np.ndarray, np.ndarray]] = dataclasses.field(
        default_factory=list)
    # (t, q, qd, qdd) of every command the interpolator published
    commands: List[Tuple[float, np.ndarray, np.ndarray, np.ndarray]] = dataclasses.field(
        default_factory=list)
    # (switch time, plan start, dt, positions) of every plan the interpolator switched to
    plans: List[Tuple[float, float, float, np.ndarray]] = dataclasses.field(
        default_factory=list)
    joint_states: List[Tuple[float, np.ndarray]] = dataclasses.field(default_factory=list)
    # the smoother's timeline: (t, q) resets, (t, TickResult) ticks,
    # (t_arrival, chunk, previous plan, outcome) accepted chunks
    resets: List[tuple] = dataclasses.field(default_factory=list)
    ticks: List[tuple] = dataclasses.field(default_factory=list)
    outcomes: List[tuple] = dataclasses.field(default_factory=list)
    timeline_rejects: List[tuple] = dataclasses.field(default_factory=list)
    policy_answers: List[synthetic.PolicyChunk] = dataclasses.field(default_factory=list)
    interpolator_statistics: Dict[str, float] = dataclasses.field(default_factory=dict)
    smoother_diagnostics: Dict[str, object] = dataclasses.field(default_factory=dict)
    receiver_rejects: Dict[str, int] = dataclasses.field(default_factory=dict)
    smoother_rejects: Dict[str, int] = dataclasses.field(default_factory=dict)
    requests_answered: int = 0
    clamped_samples: int = 0
    # output mode -> what its JTC double commanded (controller_numbers)
    controllers: Dict[str, Dict[str, float]] = dataclasses.field(default_factory=dict)


class PolicyServer:
    """
    The synthetic policy behind the stand-in node: one chunk and one latency per request.

    Request stamps are ROS (epoch) times; the task phase is the time since ``origin_s``, the
    moment the arm started. Latencies follow synthetic.LatencyModel (slow first inference).
    """

    def __init__(self, policy: synthetic.SyntheticPolicy,
                 latency: synthetic.LatencyModel = synthetic.LatencyModel()):
        """Serve ``policy`` with latencies drawn from ``latency``."""
        self.source = synthetic.ClosedLoopPolicySource(policy, latency)
        self.origin_s = 0.0
        self._next_latency_s = 0.0

    def infer(self, t_obs: float) -> np.ndarray:
        """Return the chunk inferred from the observation at ``t_obs`` (ROS time)."""
        answer = self.source.on_request(t_obs - self.origin_s)
        # The stand-in node delivers the answer; the source only keeps the record.
        self.source.arrivals_until(math.inf)
        self._next_latency_s = answer.latency_s
        return answer.positions

    def latency(self) -> float:
        """Return the latency of the inference just made (the stand-in asks after infer)."""
        return self._next_latency_s


def _tap(owner, name: str, on_call) -> None:
    """Wrap ``owner.name`` so ``on_call(args, result)`` sees every successful call."""
    # The nodes have no recording hooks; an instance attribute shadows the method for this
    # object only (as test/node_harness.py's record_outcomes does), the classes stay as shipped.
    original = getattr(owner, name)

    def wrapper(*args):
        result = original(*args)
        on_call(args, result)
        return result

    setattr(owner, name, wrapper)


def _tap_timeline(timeline, recording: Recording) -> None:
    """Record the smoother's resets, ticks and accepted chunks (what the plots need)."""
    _tap(timeline, 'reset', lambda args, plan: recording.resets.append((args[0], plan)))
    _tap(timeline, 'tick', lambda args, result: recording.ticks.append((args[0], result)))
    original_on_chunk = timeline.on_chunk

    def on_chunk(t_arrival, chunk, *args):
        previous = timeline.plan
        try:
            outcome = original_on_chunk(t_arrival, chunk, *args)
        except ChunkError as error:
            recording.timeline_rejects.append((t_arrival, chunk.obs_time_s, error))
            raise
        recording.outcomes.append((t_arrival, chunk, previous, outcome))
        return outcome

    timeline.on_chunk = on_chunk


def _tap_interpolator(interpolator, recording: Recording) -> None:
    """Record every tick's command and plan switch of the interpolator (from its thread)."""
    def record_command(args, _):
        command = interpolator.last_command
        if command is not None and (not recording.commands
                                    or recording.commands[-1][0] < command[0]):
            recording.commands.append(command)

    # The tick, not follower.sample: a window tick also samples grid points ahead of it.
    _tap(interpolator, '_tick', record_command)
    follower = interpolator.follower
    _tap(follower, 'apply', lambda args, _: recording.plans.append(
        (args[0].time_s, args[0].plan_start_s, args[0].plan_dt_s,
         np.array(args[0].plan_positions, dtype=float))))


@contextlib.contextmanager
def reserved_domain():
    """Yield a ROS domain id reserved for this process (domain_coordinator, else a fixed one)."""
    try:
        from domain_coordinator import domain_id
    except ImportError:
        yield FALLBACK_DOMAIN_ID
        return
    # Entered and left by hand: domain_coordinator's generator catches OSError around its
    # yield, so an error raised by the demo must not be thrown into it.
    reservation = domain_id()
    value = reservation.__enter__()
    try:
        yield value
    finally:
        reservation.__exit__(None, None, None)


class _SpinThread:
    """Spins an executor in a background thread until stopped."""

    def __init__(self, executor, name: str):
        self._executor = executor
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name=name, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self._executor.context.ok():
            self._executor.spin_once(timeout_sec=SPIN_SLICE_S)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def run_nodes(duration_s: float, seed: int, recording: Recording) -> Recording:
    """
    Run the chain, the policy stand-in and the simulated arm for ``duration_s`` of wall time.

    The chain (receiver, smoother; the interpolator's loop has its own thread) is spun by one
    executor in this thread, as ``ros2 run lipo_ros smoother`` spins it; the world (policy
    stand-in, arm, recorder) by a second one in a background thread, as other processes would
    on a robot, so the arm's 400 Hz command traffic does not queue in front of the chain's
    callbacks. Fills ``recording`` as it goes (so a Ctrl-C keeps what was recorded) and shuts
    everything down cleanly, also on KeyboardInterrupt, which it re-raises after the cleanup.
    """
    # rcl reads these at init: discovery stays on this machine.
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.logging import LoggingSeverity
    from rclpy.parameter import Parameter

    from lipo_ros.nodes.bringup import make_chain
    from lipo_ros.nodes.simulation import PolicyStandIn
    from lipo_ros.parameters import OutputGroup

    joint_names = synthetic.joint_names(synthetic.DEFAULT_NUM_JOINTS)
    with reserved_domain() as domain_id:
        recording.domain_id = domain_id
        context = Context()
        rclpy.init(args=[], context=context, domain_id=domain_id)
        chain_executor = SingleThreadedExecutor(context=context)
        world_executor = SingleThreadedExecutor(context=context)
        chain, world, world_thread, interpolator = [], [], None, None
        controllers = None
        try:
            chain = make_chain(context=context, parameter_overrides=[
                Parameter('joint_names', value=joint_names),
                Parameter('output_groups', value=['arm']),
                Parameter('arm.joints', value=joint_names),
                Parameter('arm.topic', value=f'/{DEMO_CONTROLLER}/joint_trajectory'),
                Parameter('arm.mode', value='jtc_window')])
            receiver, smoother, interpolator = chain
            config = recording.config = smoother.timeline.config
            recording.rate_hz = float(interpolator.rate_hz)
            _tap_timeline(smoother.timeline, recording)
            _tap_interpolator(interpolator, recording)
            policy = synthetic.make_policy(
                seed, duration_s=duration_s + TASK_MARGIN_S, num_joints=len(joint_names),
                horizon_steps=config.chunk_length_steps, action_period_s=config.action_period_s)
            server = PolicyServer(policy)
            stand_in = PolicyStandIn(server.infer, server.latency, joint_names,
                                     config.action_period_s, context=context,
                                     check_period_s=POLICY_CHECK_PERIOD_S)
            recorder = _make_recorder(context, joint_names, recording)
            # The arm and its controllers run in a process of their own, as ros2_control
            # does on a robot (in this one their 500 Hz updates and message decoding took
            # the GIL from the chain: 339 ticks > 5 ms late in 15 s). The arm is driven by
            # the JTC double behind the window output; a second double, on an arm of its
            # own, gets single points from the same ticks, so both modes meet the same
            # late ticks.
            interpolator.add_comparison_output(OutputGroup(
                'point_mode', tuple(joint_names), f'/{DEMO_POINT_CONTROLLER}/joint_trajectory',
                'jtc_point'))
            controllers = ControllerProcess(domain_id, joint_names,
                                            synthetic.home_position(len(joint_names)))
            world = [stand_in, recorder]
            for node in chain + world:
                # Warnings (starvation, rejects, fallbacks) stay visible; state changes do not
                # drown the summary.
                node.get_logger().set_level(LoggingSeverity.WARN)
                (chain_executor if node in chain else world_executor).add_node(node)
            # Discovery runs in the middleware; nothing needs to spin meanwhile. The arm's
            # first joint state starts the smoother, so nothing moves before everyone listens.
            deadline = time.monotonic() + DISCOVERY_TIMEOUT_S
            while not _all_matched(stand_in, recorder, interpolator.outputs):
                if time.monotonic() > deadline:
                    raise RuntimeError(f'the demo nodes did not discover each other within '
                                       f'{DISCOVERY_TIMEOUT_S:.0f} s (ROS domain {domain_id})')
                time.sleep(SPIN_SLICE_S)
            recording.origin_s = smoother.get_clock().now().nanoseconds * 1e-9
            server.origin_s = recording.origin_s
            world_thread = _SpinThread(world_executor, 'lipo_demo_world')
            deadline = time.monotonic() + duration_s
            try:
                while time.monotonic() < deadline:
                    chain_executor.spin_once(timeout_sec=SPIN_SLICE_S)
            except KeyboardInterrupt:
                recording.interrupted = True
            recording.end_s = smoother.get_clock().now().nanoseconds * 1e-9
            interpolator.shutdown()
            world_thread.stop()
            recording.interpolator_statistics = interpolator.statistics.summary()
            recording.clamped_samples = interpolator.follower.num_clamped_samples
            recording.smoother_diagnostics = smoother.diagnostics_values()
            recording.receiver_rejects = dict(receiver.rejects.counts)
            recording.smoother_rejects = dict(smoother.rejects.counts)
            recording.requests_answered = len(stand_in.requests)
            recording.controllers = {
                mode: controller_numbers(commands, counters, recording.commands)
                for mode, (commands, counters) in controllers.finish().items()}
            recording.policy_answers = list(server.source.delivered)
        finally:
            if controllers is not None:
                controllers.finish()
            if interpolator is not None:
                interpolator.shutdown()
            if world_thread is not None:
                world_thread.stop()
            for executor, nodes in ((world_executor, world), (chain_executor, chain)):
                for node in reversed(nodes):
                    with contextlib.suppress(Exception):
                        executor.remove_node(node)
                    node.destroy_node()
                executor.shutdown(timeout_sec=1.0)
            rclpy.try_shutdown(context=context)
            context.destroy()
    if recording.interrupted:
        raise KeyboardInterrupt
    return recording


def _all_matched(stand_in, recorder, outputs) -> bool:
    return (stand_in.chunk_publisher.get_subscription_count() >= 2      # receiver, recorder
            and stand_in.request_subscription.get_publisher_count() >= 1  # smoother
            and all(o.publisher.get_subscription_count() >= 1              # the controllers
                    for o in outputs)
            and recorder.joint_state_subscription.get_publisher_count() >= 1)   # the arm


def _make_recorder(context, joint_names: Sequence[str], recording: Recording):
    """Return a node recording chunks as they reach the receiver, and the arm's joint states."""
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from lipo_ros.conversions import time_to_seconds, trajectory_positions

    # Deep queues: the recorder must not lose a message while the executor is busy.
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    node = Node('lipo_demo_recorder', context=context)

    def now_s() -> float:
        return node.get_clock().now().nanoseconds * 1e-9

    def on_chunk(msg: JointTrajectory) -> None:
        arrival = now_s()
        try:
            positions = trajectory_positions(msg, joint_names)
        except ChunkError:
            return  # the receiver rejects and counts it
        offsets = np.array([time_to_seconds(p.time_from_start) for p in msg.points])
        recording.chunks.append((arrival, time_to_seconds(msg.header.stamp), positions,
                                 offsets))

    def on_joint_state(msg: JointState) -> None:
        index = {name: i for i, name in enumerate(msg.name)}
        recording.joint_states.append((time_to_seconds(msg.header.stamp),
                                       np.array([msg.position[index[n]] for n in joint_names])))

    node.chunk_subscription = node.create_subscription(JointTrajectory, '/policy/action_chunk',
                                                       on_chunk, qos)
    node.joint_state_subscription = node.create_subscription(JointState, '/joint_states',
                                                             on_joint_state, qos)
    return node


# -------------------------------------------------------------------------------- analysis
@dataclasses.dataclass
class DemoAnalysis:
    """The run as an OfflineResult (times from the run's start) plus the 400 Hz comparison."""

    result: OfflineResult
    stream_t_s: np.ndarray        # uniform 400 Hz grid
    raw_stream: Tuple[np.ndarray, np.ndarray, np.ndarray]   # raw chunks, q / qd / qdd
    command_t_s: np.ndarray       # the recorded command times (not uniform)
    command_q: np.ndarray
    joint_state_t_s: np.ndarray
    joint_state_q: np.ndarray
    recorded_chunks: List[RecordedChunk]
    plan_switch_t_s: np.ndarray
    plan_start_t_s: np.ndarray
    plan_positions: List[np.ndarray]


def resample_stream(t, q, qd, qdd, t_new) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Return (q, qd, qdd) at ``t_new`` from samples of a C2 trajectory at increasing times ``t``.

    Each interval gets the quintic matching (q, qd, qdd) at both ends: exact inside one segment
    of the interpolator's quintic spline, so real-time jitter in the recorded tick times does
    not turn into fake jerk. Times outside [t[0], t[-1]] take the nearest end sample.
    """
    t = np.asarray(t, dtype=float)
    t_new = np.clip(np.asarray(t_new, dtype=float), t[0], t[-1])
    index = np.clip(np.searchsorted(t, t_new, side='right') - 1, 0, t.size - 2)
    h = t[index + 1] - t[index]
    coefficients = quintic_hermite_coefficients(h, q[index], qd[index], qdd[index],
                                                q[index + 1], qd[index + 1], qdd[index + 1])
    s = (t_new - t[index]) / h
    powers = s[:, None] ** np.arange(6)
    k = np.arange(1, 6)
    position = np.einsum('kc,kcj->kj', powers, coefficients)
    velocity = np.einsum('kc,kcj->kj', powers[:, :-1] * k / h[:, None], coefficients[:, 1:])
    acceleration = np.einsum('kc,kcj->kj', powers[:, :-2] * (k[1:] * k[:-1]) / h[:, None] ** 2,
                             coefficients[:, 2:])
    return position, velocity, acceleration


def raw_through_spline(action_t_s: np.ndarray, raw_q: np.ndarray, t_samples: np.ndarray,
                       dt: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Return (q, qd, qdd) at ``t_samples`` of the naive stitching rendered at the stream rate.

    The stitched targets on the action grid go through the interpolator's quintic spline
    (QuinticSpline.through_samples): the same rendering LiPo's plan gets, without blend or QP.
    """
    spline = QuinticSpline.through_samples(float(action_t_s[0]), dt, raw_q)
    return spline.evaluate_many(t_samples)


def _shift_outcome(outcome, offset_s: float):
    plan = dataclasses.replace(outcome.plan, start_time_s=outcome.plan.start_time_s - offset_s)
    return dataclasses.replace(outcome, plan=plan)


def analyse(recording: Recording, config, rate_hz: float) -> DemoAnalysis:
    """Turn the recording into an OfflineResult the replay summary and plots understand."""
    origin = recording.origin_s
    dt = config.action_period_s
    num_joints = config.num_joints

    def stack(rows):
        return np.array(rows, dtype=float).reshape(-1, num_joints)

    if not recording.commands:
        raise RuntimeError('the interpolator published no command (no plan reached it)')
    commands = sorted(recording.commands, key=lambda c: c[0])
    command_t = np.array([c[0] for c in commands]) - origin
    keep = np.concatenate(([True], np.diff(command_t) > 0))
    command_t = command_t[keep]
    command_q, command_qd, command_qdd = (np.array([c[k] for c in commands])[keep]
                                          for k in (1, 2, 3))
    reset_t, hold_plan = recording.resets[0]
    q0 = hold_plan.steps[0].copy()
    # The smoother's action grid, and the 400 Hz grid inside it: past the last action sample
    # the raw spline would hold still, which is no motion of the raw stitching.
    anchor = reset_t - origin
    action_t = anchor + dt * np.arange(int(math.floor((command_t[-1] - anchor) / dt)) + 1)
    period = 1.0 / rate_hz
    stream_t = command_t[0] + period * np.arange(
        int(math.floor((action_t[-1] - command_t[0]) / period)) + 1)
    q, qd, qdd = resample_stream(command_t, command_q, command_qd, command_qdd, stream_t)

    recorded = [RecordedChunk(arrival_s=arrival - origin, obs_s=obs - origin,
                              positions=positions, time_from_start_s=offsets)
                for arrival, obs, positions, offsets in recording.chunks]
    valid = []
    for chunk in recorded:
        try:
            valid.append((chunk.arrival_s, chunk_from_recorded(chunk, config), chunk))
        except ChunkError:
            continue  # rejected by the receiver too; counted there

    # The executed plan and the naive stitching on the action grid.
    outcomes = [(t_arrival - origin, chunk, dataclasses.replace(
        previous, start_time_s=previous.start_time_s - origin), _shift_outcome(outcome, origin))
        for t_arrival, chunk, previous, outcome in recording.outcomes]
    hold = dataclasses.replace(hold_plan, start_time_s=hold_plan.start_time_s - origin)
    stitcher = _RawStitcher(q0, dt)
    action_q, raw_q, raw_held = [], [], []
    plan, next_outcome, next_valid = hold, 0, 0
    for t in action_t:
        while next_outcome < len(outcomes) and outcomes[next_outcome][0] <= t:
            plan = outcomes[next_outcome][3].plan
            next_outcome += 1
        while next_valid < len(valid) and valid[next_valid][0] <= t:
            stitcher.add(valid[next_valid][1])
            next_valid += 1
        action_q.append(plan.positions_at_steps(int(round((t - plan.start_time_s) / dt)), 1)[0])
        raw_q.append(stitcher.sample(t))
        raw_held.append(stitcher.held)

    raw_stream = raw_through_spline(action_t, stack(raw_q), stream_t, dt)
    plan_switch = np.array([p[0] for p in recording.plans]) - origin
    plan_start = np.array([p[1] for p in recording.plans]) - origin
    accepted = []
    next_plan = 0
    for t_arrival, chunk, previous, outcome in outcomes:
        switch = t_arrival
        for index in range(next_plan, plan_start.size):
            if abs(plan_start[index] - outcome.plan.start_time_s) < PLAN_MATCH_TOLERANCE_S:
                switch, next_plan = float(plan_switch[index]), index + 1
                break
        accepted.append(AcceptedChunk(arrival_s=t_arrival, obs_s=chunk.obs_time_s - origin,
                                      switch_time_s=switch, outcome=outcome,
                                      previous_plan=previous))
    rejected = [RejectedChunk(math.nan, math.nan, reason, f'rejected by the {node}')
                for node, counts in (('chunk receiver', recording.receiver_rejects),
                                     ('smoother', recording.smoother_rejects))
                for reason, count in sorted(counts.items()) for _ in range(count)]
    # The smoother keeps only the newest chunk waiting for its tick; older ones are dropped.
    handled = ([outcome[1].obs_time_s for outcome in recording.outcomes]
               + [reject[1] for reject in recording.timeline_rejects])
    superseded = [recorded_chunk for _, chunk, recorded_chunk in valid
                  if not any(abs(chunk.obs_time_s + origin - obs) < PLAN_MATCH_TOLERANCE_S
                             for obs in handled)]
    ticks = recording.ticks
    joint_states = sorted(recording.joint_states, key=lambda s: s[0])

    result = OfflineResult(
        config=config, rate_hz=rate_hz, smoothing_enabled=True, t_s=stream_t, q=q, qd=qd,
        qdd=qdd, action_t_s=action_t, action_q=stack(action_q), raw_t_s=action_t.copy(),
        raw_q=stack(raw_q), accepted=accepted, rejected=rejected,
        request_times_s=np.array([t for t, r in ticks if r.request_chunk]) - origin,
        starvation_times_s=np.array([t for t, r in ticks if r.starvation_started]) - origin,
        states=[r.state for _, r in ticks], valid_chunks=[entry[1] for entry in valid],
        superseded=superseded, raw_held=np.array(raw_held, dtype=bool),
        num_clamped_samples=recording.clamped_samples)
    return DemoAnalysis(
        result=result, stream_t_s=stream_t, raw_stream=raw_stream, command_t_s=command_t,
        command_q=command_q,
        joint_state_t_s=np.array([s[0] for s in joint_states]) - origin,
        joint_state_q=stack([s[1] for s in joint_states]), recorded_chunks=recorded,
        plan_switch_t_s=plan_switch, plan_start_t_s=plan_start,
        plan_positions=[p[3] for p in recording.plans])


# --------------------------------------------------------------------------------- summary
def stream_comparison(analysis: DemoAnalysis) -> Dict[str, Dict[str, float]]:
    """Return jerk and per-tick acceleration change at 400 Hz, raw and LiPo, in the motion."""
    result = analysis.result
    start, end = active_window(result)
    inside = (analysis.stream_t_s >= start) & (analysis.stream_t_s <= end)
    period = 1.0 / result.rate_hz
    comparison = {}
    for name, (q, qdd) in (('raw', (analysis.raw_stream[0], analysis.raw_stream[2])),
                           ('lipo', (result.q, result.qdd))):
        jerk = metrics.jerk_stats(q[inside], period)
        comparison[name] = {'rms_jerk': jerk['rms'], 'peak_jerk': jerk['peak'],
                            'max_qdd_step': metrics.max_step_change(qdd[inside])}
    return comparison


def late_switches(result: OfflineResult) -> List[AcceptedChunk]:
    """
    Return the chunks whose plan reached the interpolator after its frozen window.

    The spline segment in force at the switch depends on the plan's samples up to two steps
    ahead; if one of them is past the frozen window (delay_steps), the new plan differs there
    and the follower's C2 join onto it adds a jerk spike that a timely switch would not have.
    The smoother's commit_lookahead_s is the budget for arrival -> switch that prevents this.
    """
    dt = result.action_period_s
    late = []
    for accepted in result.accepted:
        outcome = accepted.outcome
        if outcome.ramp:
            continue  # a ramp starts from rest at its own start time
        step = math.floor((accepted.switch_time_s - outcome.plan.start_time_s) / dt + 1e-9)
        if step + 2 > outcome.delay_steps:
            late.append(accepted)
    return late


class ControllerProcess:
    """
    The simulated arm and its two JTC doubles in a child process (``--controllers-process``).

    ``finish()`` closes the child's stdin (its signal to stop), waits for it and returns
    {mode: (commands, counters)}, the (t, q, qd, qdd) updates of each double.
    """

    def __init__(self, domain_id: int, joint_names: Sequence[str], home: np.ndarray):
        """Start the child on ``domain_id``; it publishes /joint_states like the arm did."""
        import subprocess
        import tempfile

        self._out = tempfile.mktemp(prefix='lipo_demo_controllers_', suffix='.npz')
        self._result = None
        self._child = subprocess.Popen(
            [sys.executable, '-m', 'lipo_ros.demo', '--controllers-process', self._out,
             '--domain', str(domain_id), '--joints', ','.join(joint_names),
             '--home', ','.join(repr(float(x)) for x in home)],
            stdin=subprocess.PIPE, env=dict(os.environ), start_new_session=True)

    def finish(self) -> Dict[str, tuple]:
        """Stop the child (once) and return what each double commanded."""
        if self._result is not None:
            return self._result
        self._result = {}
        with contextlib.suppress(OSError):
            self._child.stdin.close()
        try:
            self._child.wait(timeout=10.0)
        except Exception:   # noqa: B902 - a hung child must not hang the demo
            self._child.kill()
            self._child.wait()
        if not os.path.exists(self._out):
            return self._result
        with np.load(self._out) as data:
            for mode in ('jtc_window', 'jtc_point'):
                counters = types.SimpleNamespace(**{
                    key: int(data[f'{mode}_{key}']) for key in ('accepted', 'rejected',
                                                                'timeouts')})
                commands = list(zip(data[f'{mode}_t'], data[f'{mode}_q']))
                self._result[mode] = (commands, counters)
        os.unlink(self._out)
        return self._result


def run_controllers_process(out_path: str, domain_id: int, joint_names: Sequence[str],
                            home: Sequence[float]) -> int:
    """Child process: the arm, a JTC double per output mode; writes their commands at EOF."""
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # the parent stops us (stdin EOF)
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from lipo_ros.nodes.simulation import SimulatedArm
    from lipo_ros.sim.jtc import JtcSettings
    from lipo_ros.sim.jtc_node import JtcDoubleNode

    context = Context()
    rclpy.init(args=[], context=context, domain_id=domain_id)
    executor = SingleThreadedExecutor(context=context)
    arm = SimulatedArm(joint_names, home, context=context, command_topic=None)
    shadow_arm = SimulatedArm(joint_names, home, context=context, command_topic=None,
                              node_name='simulated_arm_point_mode',
                              joint_states_topic='/lipo_demo/point_mode/joint_states')
    settings = JtcSettings(tuple(joint_names), **DEMO_JTC_SETTINGS)
    doubles = {'jtc_window': JtcDoubleNode(settings, arm, context=context,
                                           controller_name=DEMO_CONTROLLER),
               'jtc_point': JtcDoubleNode(settings, shadow_arm, context=context,
                                          controller_name=DEMO_POINT_CONTROLLER)}
    nodes = [arm, shadow_arm] + list(doubles.values())
    for node in nodes:
        executor.add_node(node)
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    while not stop.is_set():
        executor.spin_once(timeout_sec=SPIN_SLICE_S)
    arrays = {}
    for mode, node in doubles.items():
        records = list(node.commands)
        arrays[f'{mode}_t'] = np.array([r[0] for r in records])
        arrays[f'{mode}_q'] = np.array([r[1] for r in records]).reshape(len(records), -1)
        for key in ('accepted', 'rejected', 'timeouts'):
            arrays[f'{mode}_{key}'] = np.array(getattr(node.counters, key))
    np.savez(out_path, **arrays)
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown(context=context)
    return 0


def controller_numbers(commands, counters, stream) -> Dict[str, float]:
    """
    Return what a JTC double commanded: stops, max per-update change of velocity, counters.

    ``commands`` are its (t, q, ...) updates, ``stream`` the interpolator's (t, q, ...)
    ticks. The velocity is the commanded positions' differences (what a position-interface
    arm is driven with); a stop is an update whose command did not move while the
    interpolator's trajectory did (STOP_STILL_RAD, STOP_MOVING_RAD).
    """
    numbers = {'updates': len(commands), 'accepted': counters.accepted,
               'rejected': counters.rejected, 'timeouts': counters.timeouts}
    if len(commands) < 3 or len(stream) < 2:
        return numbers
    t = np.array([c[0] for c in commands])
    q = np.array([c[1] for c in commands])
    stream_t = np.array([c[0] for c in stream])
    stream_q = np.array([c[1] for c in stream])
    # From the first update inside the stream on (before it the controller holds the start).
    inside = (t >= stream_t[0]) & (t <= stream_t[-1])
    t, q = t[inside], q[inside]
    if t.size < 3:
        return numbers
    reference = np.column_stack([np.interp(t, stream_t, column) for column in stream_q.T])
    still = np.max(np.abs(np.diff(q, axis=0)), axis=1) <= STOP_STILL_RAD
    moving = np.max(np.abs(np.diff(reference, axis=0)), axis=1) > STOP_MOVING_RAD
    velocity = np.diff(q, axis=0) / np.diff(t)[:, None]
    numbers.update({'update_rate_hz': float((t.size - 1) / (t[-1] - t[0])),
                    'stops': int(np.sum(still & moving)),
                    'max_velocity_step': float(np.max(np.abs(np.diff(velocity, axis=0))))})
    return numbers


def _controller_lines(controllers: Dict[str, Dict[str, float]], gaps: int) -> List[str]:
    if not controllers:
        return []
    lines = [f'controller side (JTC doubles on 500 Hz timers in their own process, the same '
             f'ticks, {gaps} of them late by > 5 ms):',
             f'{"":34}{"jtc_window":>12}{"jtc_point":>12}']
    rows = (('updates per second achieved', 'update_rate_hz', '.0f'),
            ('stops (command held while moving)', 'stops', 'd'),
            ('max per-update delta qd (rad/s)', 'max_velocity_step', '.3f'),
            ('messages accepted', 'accepted', 'd'), ('messages rejected', 'rejected', 'd'),
            ('cmd_timeout holds', 'timeouts', 'd'))
    for label, key, form in rows:
        cells = ''.join(format(controllers.get(m, {}).get(key, math.nan), f'>12{form}')
                        if key in controllers.get(m, {}) else f'{"-":>12}'
                        for m in ('jtc_window', 'jtc_point'))
        lines.append(f'{label:34}{cells}')
    return lines


def format_demo_summary(analysis: DemoAnalysis, recording: Recording) -> str:
    """Return the replay summary plus the 400 Hz comparison and the nodes' own numbers."""
    result = analysis.result
    comparison = stream_comparison(analysis)
    raw, lipo = comparison['raw'], comparison['lipo']
    ratio = raw['rms_jerk'] / lipo['rms_jerk'] if lipo['rms_jerk'] > 0 else math.inf
    timing = recording.interpolator_statistics
    diagnostics = recording.smoother_diagnostics
    latencies = np.array([a.latency_s for a in recording.policy_answers])
    handoff_ms = np.array([a.switch_time_s - a.arrival_s for a in result.accepted]) * 1e3
    late = late_switches(result)
    lines = [
        format_summary(summarize(result)),
        '',
        '400 Hz command stream (what the controller gets): the raw stitching through the same '
        "quintic spline vs the nodes' output:",
        f'{"":34}{"raw chunks":>12}{"LiPo":>12}',
        f'{"RMS jerk (rad/s^3)":34}{raw["rms_jerk"]:>12.1f}{lipo["rms_jerk"]:>12.1f}',
        f'{"peak jerk (rad/s^3)":34}{raw["peak_jerk"]:>12.1f}{lipo["peak_jerk"]:>12.1f}',
        f'{"max |delta qdd| per tick (rad/s^2)":34}{raw["max_qdd_step"]:>12.2f}'
        f'{lipo["max_qdd_step"]:>12.2f}',
        f'RMS jerk at 400 Hz: raw {raw["rms_jerk"]:.1f}, LiPo {lipo["rms_jerk"]:.1f} rad/s^3 '
        f'({ratio:.1f}x lower with LiPo)',
        '',
        _interpolator_line(timing),
        f'smoother: chunk -> plan p99 {diagnostics.get("chunk_to_plan_p99_ms", math.nan):.2f} ms'
        f' (QP p50 / p99 {diagnostics.get("solve_time_p50_ms", math.nan):.2f} / '
        f'{diagnostics.get("solve_time_p99_ms", math.nan):.2f} ms); chunk arrival -> '
        f'interpolator switch p50 / max {_percentile(handoff_ms, 50):.1f} / '
        f'{_max(handoff_ms):.1f} ms; plans switched to after their frozen window '
        f'{len(late)} of {len(result.accepted)}; latency estimate '
        f'{diagnostics.get("latency_estimate_s", math.nan):.3f} s',
        f'policy: {recording.requests_answered} requests answered (smoother sent '
        f'{diagnostics.get("requests_sent", 0)}), inference latency p50 / p99 / max '
        f'{_percentile(latencies, 50):.3f} / {_percentile(latencies, 99):.3f} / '
        f'{_max(latencies):.3f} s (the first is the cold start); chunks received '
        f'{len(recording.chunks)}, accepted {diagnostics.get("chunks_accepted", 0)}, rejected '
        f'{diagnostics.get("chunks_rejected", 0) + sum(recording.receiver_rejects.values())}'
        + _counts(recording.receiver_rejects, recording.smoother_rejects)
        + f'; starvation events {diagnostics.get("starvation_events", 0)}; QP fallbacks '
          f'{diagnostics.get("qp_fallbacks", 0)}',
    ]
    lines += _controller_lines(recording.controllers, int(timing.get('gaps_over_5ms', 0)))
    if late:
        lines.append(
            f'note: {len(late)} plan(s) reached the interpolator after their frozen window '
            f'(chunk arrival -> switch up to {_max(handoff_ms):.0f} ms against '
            f'commit_lookahead_s = {result.config.commit_lookahead_s:g} s: this machine was '
            'busy); each such switch adds a jerk spike to the LiPo stream')
    return '\n'.join(lines)


def _interpolator_line(timing: Dict[str, float]) -> str:
    if 'rate_hz' not in timing:
        return f'interpolator: {timing.get("ticks", 0)} ticks'
    return (f'interpolator (real-time thread, wall clock): {timing["ticks"]} ticks at '
            f'{timing["rate_hz"]:.1f} Hz; period p50 / p99 / max {timing["period_p50_ms"]:.2f}'
            f' / {timing["period_p99_ms"]:.2f} / {timing["period_max_ms"]:.2f} ms; '
            f'{timing["gaps_over_5ms"]} gaps > 5 ms; CPU per tick '
            f'{timing["cpu_per_tick_mean_us"]:.0f} us mean')


def _counts(*groups: Dict[str, int]) -> str:
    merged: Dict[str, int] = {}
    for counts in groups:
        for reason, count in counts.items():
            merged[reason] = merged.get(reason, 0) + count
    return f' {dict(sorted(merged.items()))}' if merged else ''


def _percentile(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else math.nan


def _max(values: np.ndarray) -> float:
    return float(np.max(values)) if values.size else math.nan


# ---------------------------------------------------------------------------------- output
def recording_arrays(analysis: DemoAnalysis, recording: Recording) -> Dict[str, np.ndarray]:
    """
    Return the npz contents: replay's input keys (all received chunks) plus what ran.

    ``chunks``, ``obs_time_s``, ``arrival_time_s``, ``dt_s`` and ``joint_names`` make the file a
    valid ``python -m lipo_ros.replay`` input. The replay output keys (``t_s``, ``q``, ...) hold
    the nodes' 400 Hz output resampled on the uniform grid; ``command_*`` the commands as
    recorded, ``raw_stream_*`` the raw chunks through the interpolator, ``plan_*`` every plan the
    interpolator switched to (NaN-padded), ``joint_state_*`` the arm. Times are seconds from
    the run's start, ``origin_s`` being that start on the ROS clock.
    """
    result = analysis.result
    arrays = result.to_npz_dict()
    arrays['accepted_obs_time_s'] = arrays.pop('obs_time_s')
    arrays['accepted_arrival_time_s'] = arrays.pop('arrival_time_s')
    chunks = analysis.recorded_chunks
    num_joints = result.config.num_joints
    arrays.update({
        'chunks': np.array([c.positions for c in chunks], dtype=float).reshape(
            len(chunks), -1, num_joints),
        'obs_time_s': np.array([c.obs_s for c in chunks], dtype=float),
        'arrival_time_s': np.array([c.arrival_s for c in chunks], dtype=float),
        'command_t_s': analysis.command_t_s, 'command_q': analysis.command_q,
        'raw_stream_q': analysis.raw_stream[0], 'raw_stream_qd': analysis.raw_stream[1],
        'raw_stream_qdd': analysis.raw_stream[2],
        'plan_switch_time_s': analysis.plan_switch_t_s,
        'plan_start_time_s': analysis.plan_start_t_s,
        'plan_positions': _padded(analysis.plan_positions, num_joints),
        'joint_state_t_s': analysis.joint_state_t_s, 'joint_state_q': analysis.joint_state_q,
        'origin_s': np.float64(recording.origin_s),
    })
    return arrays


def _padded(rows: List[np.ndarray], num_joints: int) -> np.ndarray:
    length = max((r.shape[0] for r in rows), default=0)
    padded = np.full((len(rows), length, num_joints), np.nan)
    for index, positions in enumerate(rows):
        padded[index, :positions.shape[0]] = positions
    return padded


def plot_stream(analysis: DemoAnalysis, path: str, joint: int) -> None:
    """
    Write a PNG of one joint at 400 Hz: raw chunks through the interpolator against LiPo.

    Rows: position (with the arm's joint states), velocity, acceleration and jerk over the
    whole run, and the same around the largest raw jerk. matplotlib is imported here, Agg only.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    result = analysis.result
    t = analysis.stream_t_s
    period = 1.0 / result.rate_hz
    raw_q, raw_qd, raw_qdd = (x[:, joint] for x in analysis.raw_stream)
    lipo = (result.q[:, joint], result.qd[:, joint], result.qdd[:, joint])
    raw = (raw_q, raw_qd, raw_qdd)
    jerk_t = t[:-1] + period / 2
    raw_jerk, lipo_jerk = np.diff(raw_qdd) / period, np.diff(lipo[2]) / period
    centre = float(jerk_t[int(np.argmax(np.abs(raw_jerk)))]) if raw_jerk.size else 0.0
    zoom = (centre - 0.6, centre + 0.6)
    linear_jerk = max(1.0, float(np.percentile(np.abs(lipo_jerk), 99))) if lipo_jerk.size else 1.0

    figure = Figure(figsize=(14, 11), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.subplots(4, 2, sharex='col')
    labels = ['position (rad)', 'velocity (rad/s)', 'acceleration (rad/s^2)',
              'jerk (rad/s^3, symlog)']
    for column, window in enumerate((None, zoom)):
        shown = np.ones(t.size, bool) if window is None else (t >= window[0]) & (t <= window[1])
        shown_jerk = shown[:-1]
        for row in range(3):
            axis = axes[row, column]
            axis.plot(t[shown], raw[row][shown], color='tab:red', linewidth=0.9,
                      label='without LiPo (raw chunks stitched, same quintic spline)')
            axis.plot(t[shown], lipo[row][shown], color='k', linewidth=1.1,
                      label="with LiPo (the nodes' 400 Hz output)")
        states = ((analysis.joint_state_t_s >= t[shown][0])
                  & (analysis.joint_state_t_s <= t[shown][-1]))
        axes[0, column].plot(analysis.joint_state_t_s[states], analysis.joint_state_q[states,
                                                                                      joint],
                             color='tab:blue', linestyle=':', linewidth=1.2,
                             label='simulated arm (joint states)')
        axes[3, column].plot(jerk_t[shown_jerk], raw_jerk[shown_jerk], color='tab:red',
                             linewidth=0.9)
        axes[3, column].plot(jerk_t[shown_jerk], lipo_jerk[shown_jerk], color='k',
                             linewidth=1.1)
        # Raw seams are orders of magnitude above LiPo's jerk: a linear axis would hide LiPo.
        axes[3, column].set_yscale('symlog', linthresh=linear_jerk)
        for row in range(4):
            axes[row, column].grid(True, alpha=0.3)
            axes[row, column].set_ylabel(labels[row])
        axes[3, column].set_xlabel('time since start (s)')
        if window is not None:
            axes[0, column].set_xlim(*window)
    name = result.config.joint_names[joint]
    axes[0, 0].set_title(f'{name} at 400 Hz, whole run')
    axes[0, 1].set_title(f'{name}, zoom on the largest raw jerk (t = {centre:.2f} s)')
    axes[0, 0].legend(loc='upper right', fontsize=8)
    figure.tight_layout()
    figure.savefig(path, format='png')


def write_outputs(analysis: DemoAnalysis, recording: Recording, out_dir: str) -> List[str]:
    """Write the recording (npz) and the plots (PNG, if matplotlib is there); return paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    recording_path = os.path.join(out_dir, RECORDING_NAME)
    np.savez(recording_path, **recording_arrays(analysis, recording))
    paths.append(recording_path)
    try:
        from lipo_ros.plotting import pick_joints, plot_replay
    except ImportError as error:
        print(f'demo: no plots: they need matplotlib ({error}); pip install "lipo_ros[plot]"',
              file=sys.stderr)
        return paths
    plot_path = os.path.join(out_dir, PLOT_NAME)
    plot_replay(analysis.result, plot_path, title='demo (real nodes, simulated arm)')
    stream_path = os.path.join(out_dir, STREAM_PLOT_NAME)
    plot_stream(analysis, stream_path, pick_joints(analysis.result, 1)[0])
    return [plot_path, stream_path] + paths


# ------------------------------------------------------------------------------------ main
def _positive_duration(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f'must be a number of seconds > 0, got {text}')
    return value


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='python -m lipo_ros.demo',
        description='Run the LiPo nodes in real time on a synthetic policy (a pick and a '
                    'throw, chunked, with latency) and a simulated arm; print raw vs LiPo '
                    'and write plots. Headless: no robot, no network, no GPU.')
    parser.add_argument('--duration', type=_positive_duration, default=DEFAULT_DURATION_S,
                        metavar='SECONDS',
                        help=f'wall time to run (default {DEFAULT_DURATION_S:g}; with seed 0 '
                             'the throw comes about 6 s in)')
    parser.add_argument('--out', default=DEFAULT_OUT_DIR, metavar='DIR',
                        help=f'folder for the plots and the recording (default '
                             f'./{DEFAULT_OUT_DIR})')
    parser.add_argument('--seed', type=int, default=DEFAULT_SEED,
                        help=f'seed of the synthetic task and policy (default {DEFAULT_SEED})')
    # The controllers' child process (ControllerProcess).
    parser.add_argument('--controllers-process', metavar='OUT', help=argparse.SUPPRESS)
    parser.add_argument('--domain', type=int, help=argparse.SUPPRESS)
    parser.add_argument('--joints', help=argparse.SUPPRESS)
    parser.add_argument('--home', help=argparse.SUPPRESS)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the demo; return 0 on success, 1 when the run failed, 130 on Ctrl-C."""
    if argv is None:
        from rclpy.utilities import remove_ros_args
        # ros2 run may append --ros-args ...; the demo sets up its own ROS context.
        argv = remove_ros_args(args=sys.argv)[1:]
    args = build_parser().parse_args(argv)
    if args.controllers_process:
        return run_controllers_process(args.controllers_process, args.domain,
                                       args.joints.split(','),
                                       [float(x) for x in args.home.split(',')])
    # A SIGTERM (a launch file stopping us, a CI timeout) cleans up like Ctrl-C does.
    previous_sigterm = None
    if threading.current_thread() is threading.main_thread():
        previous_sigterm = signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    try:
        return _run(args)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    finally:
        if previous_sigterm is not None:
            signal.signal(signal.SIGTERM, previous_sigterm)


def _raise_keyboard_interrupt(signum, frame):
    raise KeyboardInterrupt


def _run(args) -> int:
    try:
        os.makedirs(args.out, exist_ok=True)  # fail now rather than after the run
    except OSError as error:
        print(f'demo: error: --out {args.out}: {error}', file=sys.stderr)
        return EXIT_FAILED
    print(f'lipo_ros demo: receiver, smoother and interpolator (400 Hz, real-time thread) in '
          f'this process, synthetic policy (seed {args.seed}) and simulated arm, '
          f'{args.duration:g} s of wall time ...', flush=True)
    recording = Recording()
    interrupted = False
    try:
        run_nodes(args.duration, args.seed, recording)
    except KeyboardInterrupt:
        interrupted = True
        print('demo: interrupted; summarising what was recorded', file=sys.stderr)
    except RuntimeError as error:
        print(f'demo: error: {error}', file=sys.stderr)
        return EXIT_FAILED
    return _report(recording, args.out, interrupted)


def _report(recording: Recording, out_dir: str, interrupted: bool) -> int:
    if not recording.resets or not recording.commands:
        print('demo: error: the smoother never started (no joint state or no plan reached '
              'the interpolator)', file=sys.stderr)
        return EXIT_INTERRUPTED if interrupted else EXIT_FAILED
    analysis = analyse(recording, recording.config, recording.rate_hz)
    if not analysis.result.accepted:
        print('demo: error: no chunk was accepted; nothing to compare', file=sys.stderr)
        return EXIT_INTERRUPTED if interrupted else EXIT_FAILED
    print(f'ran {recording.end_s - recording.origin_s:.1f} s on ROS domain '
          f'{recording.domain_id} (localhost only)')
    print(format_demo_summary(analysis, recording))
    for path in write_outputs(analysis, recording, out_dir):
        print(f'wrote {path}')
    print(f'replay the recorded chunks offline: python -m lipo_ros.replay '
          f'{os.path.join(out_dir, RECORDING_NAME)}')
    return EXIT_INTERRUPTED if interrupted else 0


if __name__ == '__main__':
    sys.exit(main())
