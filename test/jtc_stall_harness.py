"""
The interpolator's real ticks feeding the Jazzy JTC double, on explicit time (stall tests).

The Interpolator node is built (sim time, no loop thread) but never spun: the harness calls
its tick at 400 Hz times, captures what each output group publishes (the serialized bytes),
delivers each message to the controller doubles after a seeded transport delay, and runs the
doubles at their own rate (500 Hz). A stall is the node's own test hook: ticks before
``delay_ticks_until_s`` are late and publish nothing, as a tick held up by a GC pause.
"""

from dataclasses import dataclass, field
from typing import Dict, List, Sequence, Tuple

from lipo_ros.conversions import jtc_trajectory_from_msg
from lipo_ros.nodes.interpolator import Interpolator
from lipo_ros.sim.jtc import JointTrajectoryControllerDouble, JtcSettings
import numpy as np
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from rclpy.time import Time
from trajectory_msgs.msg import JointTrajectory

TICK_S = 1.0 / 400.0
CONTROLLER_PERIOD_S = 0.002
START_S = 100.0
PLAN_DT = 1.0 / 30.0


def plan_positions(joints: int, steps: int = 60) -> np.ndarray:
    """Return a plan that never stops a joint (0.15-0.45 rad/s), one row per 1/30 s."""
    t = PLAN_DT * np.arange(steps)[:, None]
    index = np.arange(joints)
    return 0.1 * index + 0.3 * t + 0.05 * np.sin(3.0 * t + 0.5 * index)


def replanned_positions(joints: int, when_s: float, offset: np.ndarray) -> np.ndarray:
    """Return plan_positions blended to ``offset`` from 5 steps after ``when_s`` over 10 steps."""
    t = PLAN_DT * np.arange(60)
    ramp = np.clip((t - when_s - 5 * PLAN_DT) / (10 * PLAN_DT), 0.0, 1.0)
    smooth = ramp * ramp * (3.0 - 2.0 * ramp)
    return plan_positions(joints) + smooth[:, None] * np.asarray(offset)[None, :]


class _Capture:
    def __init__(self, sink: List, name: str):
        self.sink, self.name = sink, name

    def publish(self, message) -> None:
        self.sink.append((self.name, message))


@dataclass
class ControllerRun:
    """What one controller double commanded: times and (updates, joints) arrays."""

    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    accepted: int
    rejected: int
    timeouts: int
    rejections: List[str] = field(default_factory=list)

    def velocity_from_positions(self) -> np.ndarray:
        """Return the velocity a position-interface robot is driven with (differences)."""
        return np.diff(self.positions, axis=0) / np.diff(self.times)[:, None]


def make_interpolator(env, joint_names: Sequence[str], overrides: Sequence[Parameter] = (),
                      name: str = 'lipo_interpolator') -> Interpolator:
    """Build the interpolator in ``env`` on sim time with the given parameters."""
    parameters = [Parameter('use_sim_time', value=True),
                  Parameter('joint_names', value=list(joint_names))] + list(overrides)
    return Interpolator(subscribe_plans=False, context=env.context, node_name=name,
                        parameter_overrides=parameters)


def run(interpolator: Interpolator, controllers: Dict[str, JtcSettings], duration_s: float,
        stalls: Sequence[Tuple[float, float]] = (), delay_s: float = 0.0003,
        jitter_s: float = 0.0004, seed: int = 0,
        controller_phase_s: float = 0.0007, tick_s: float = TICK_S,
        replans: Sequence[Tuple[float, np.ndarray]] = ()) -> Dict[str, ControllerRun]:
    """
    Run ``duration_s`` of ticks and controller updates; return each JTC group's commands.

    ``controllers`` maps a jtc_point/jtc_window group name to its double's settings;
    ``stalls`` are (start offset from the plan start, length) pairs; ``replans`` are (time
    from the plan start, per-joint offset) pairs, each submitted at the tick at or after that
    time as a new plan that agrees with the running one for 5 plan steps and then blends to
    the offset over 10 (as LiPo's frozen window and blend do). The arm follows every
    command exactly (measured = commanded), so what is measured is the controller itself.
    """
    rng = np.random.default_rng(seed)
    names = list(interpolator.joint_names)
    sent: List = []
    for output in interpolator.outputs:
        output.publisher = _Capture(sent, output.group.name)
    interpolator.submit_plan(START_S, PLAN_DT, plan_positions(len(names)))
    doubles = {}
    for output in interpolator.outputs:
        if output.group.name in controllers:
            start = plan_positions(len(names))[0, output.columns]
            doubles[output.group.name] = JointTrajectoryControllerDouble(
                controllers[output.group.name], start)
    records = {name: [] for name in doubles}
    in_flight: List[Tuple[float, str, object]] = []
    tick_times = START_S + tick_s * np.arange(int(round(duration_s / tick_s)))
    pending_plans = sorted(replans, key=lambda r: r[0])
    update_times = START_S + controller_phase_s + CONTROLLER_PERIOD_S * np.arange(
        int(round(duration_s / CONTROLLER_PERIOD_S)))
    tick_index = 0
    for t_update in update_times:
        while tick_index < len(tick_times) and tick_times[tick_index] <= t_update:
            t_tick = tick_times[tick_index]
            for start, length in stalls:
                if START_S + start <= t_tick < START_S + start + length:
                    interpolator.delay_ticks_until_s = START_S + start + length
            while pending_plans and START_S + pending_plans[0][0] <= t_tick:
                when, offset = pending_plans.pop(0)
                interpolator.submit_plan(START_S, PLAN_DT,
                                         replanned_positions(len(names), when, offset),
                                         now_s=t_tick)
            sent.clear()
            interpolator._tick(Time(nanoseconds=int(round(t_tick * 1e9))))
            for name, message in sent:
                arrival = t_tick + delay_s + rng.uniform(0.0, jitter_s)
                in_flight.append((arrival, name, message))
            tick_index += 1
        due = sorted((m for m in in_flight if m[0] <= t_update), key=lambda m: m[0])
        in_flight = [m for m in in_flight if m[0] > t_update]
        for arrival, name, message in due:
            if name in doubles and isinstance(message, bytes):
                trajectory = jtc_trajectory_from_msg(deserialize_message(message,
                                                                         JointTrajectory))
                doubles[name].receive(trajectory, arrival)
        for name, double in doubles.items():
            measured = (double.command.positions if double.command is not None
                        else double.state_current.positions)
            command = double.update(float(t_update), measured)
            if command is not None:
                records[name].append((command.t, command.positions, command.velocities,
                                      command.accelerations))
    runs = {}
    for name, double in doubles.items():
        rows = records[name]
        runs[name] = ControllerRun(
            np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
            np.array([r[2] for r in rows]), np.array([r[3] for r in rows]),
            double.counters.accepted, double.counters.rejected, double.counters.timeouts,
            list(double.counters.rejections))
    return runs
