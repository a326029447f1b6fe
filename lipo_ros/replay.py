"""
Replay recorded action chunks through LiPo offline: ``python -m lipo_ros.replay INPUT ...``.

INPUT is a rosbag2 (directory, or a single ``.db3`` / ``.mcap`` file) with
trajectory_msgs/msg/JointTrajectory chunks on ``--topic`` (observation time = header.stamp,
arrival = the bag's log time), or an ``.npz`` with ``chunks`` (K x H x J, rad), ``obs_time_s``
(K), ``arrival_time_s`` (K), ``dt_s`` (scalar) and optionally ``joint_names`` (J).

The chunks run through the same timeline and follower as the smoother and interpolator nodes
(lipo_ros.offline), configured from the same YAML file (``--params``). The output npz holds
the 400 Hz stream, the executed plan at the action rate and per-chunk solver results; a
summary of raw stitching against LiPo is printed; ``--plot`` draws it (needs matplotlib).

Bag times are taken relative to the whole second before the first observation (kept as
``time_origin_s`` in the output): epoch stamps in float seconds carry only ~0.2 us, too coarse
for the timeline's grid.
"""

import argparse
from dataclasses import dataclass
import os
import sys
from typing import List, Optional, Sequence

from lipo_ros.offline import format_summary, OfflineRunner, RecordedChunk, summarize
from lipo_ros.parameters import config_from_values, DEFAULT_JOINTS, load_parameters_yaml
import numpy as np

DEFAULT_TOPIC = '/policy/action_chunk'
TRAJECTORY_TYPE = 'trajectory_msgs/msg/JointTrajectory'
SMOOTHER_NODE = 'lipo_smoother'
INTERPOLATOR_NODE = 'lipo_interpolator'
DEFAULT_RATE_HZ = 400.0
DEFAULT_UNSTAMPED_LATENCY_S = 0.1
# Arrival minus observation beyond this means the two come from different clocks.
MAX_PLAUSIBLE_LATENCY_S = 60.0
EXIT_INPUT_ERROR = 2
NANOSECONDS = 1_000_000_000
BAG_SUFFIXES = ('.db3', '.mcap')
TIME_LIMIT_STATUS = 'fallback_time_limit'


class ReplayInputError(Exception):
    """An input file, topic or parameter file cannot be used; the message says why."""


@dataclass
class ChunkStream:
    """Chunks read from a file, before they meet a configuration."""

    chunks: List[RecordedChunk]
    dt_s: Optional[float]
    joint_names: Optional[List[str]]
    time_origin_s: float = 0.0
    source: str = ''


# ------------------------------------------------------------------------------- npz input
def load_npz(path: str) -> ChunkStream:
    """Read an npz chunk recording; raise ReplayInputError naming a missing or bad array."""
    try:
        archive = np.load(path, allow_pickle=False)
    except Exception as error:  # zipfile, OSError, ValueError, EOFError for a bad file
        raise ReplayInputError(f'{path}: not a readable .npz file ({error})') from None
    if not hasattr(archive, 'files'):
        raise ReplayInputError(f'{path}: holds a single array, not an .npz archive of named '
                               'arrays')
    with archive:
        required = ('chunks', 'obs_time_s', 'arrival_time_s', 'dt_s')
        missing = [name for name in required if name not in archive.files]
        if missing:
            raise ReplayInputError(f'{path}: missing array(s) {", ".join(missing)} (has '
                                   f'{", ".join(sorted(archive.files)) or "none"})')
        try:
            chunks = np.asarray(archive['chunks'], dtype=float)
            obs = np.asarray(archive['obs_time_s'], dtype=float)
            arrival = np.asarray(archive['arrival_time_s'], dtype=float)
            dt_array = np.asarray(archive['dt_s'], dtype=float)
            names = None
            if 'joint_names' in archive.files:
                names = [str(n) for n in np.asarray(archive['joint_names']).reshape(-1)]
        except Exception as error:  # object arrays (pickle refused), damaged members
            raise ReplayInputError(f'{path}: an array cannot be read ({_first_line(error)})'
                                   ) from None
    if chunks.ndim != 3 or 0 in chunks.shape:
        raise ReplayInputError(f'{path}: chunks must have shape (K, H, J), got {chunks.shape}')
    count, _, num_joints = chunks.shape
    for name, values in (('obs_time_s', obs), ('arrival_time_s', arrival)):
        if values.shape != (count,):
            raise ReplayInputError(f'{path}: {name} must have shape ({count},) (one per chunk), '
                                   f'got {values.shape}')
        if not np.all(np.isfinite(values)):
            raise ReplayInputError(f'{path}: {name} contains NaN or inf')
    if dt_array.size != 1 or not (np.isfinite(dt_array.item()) and dt_array.item() > 0):
        raise ReplayInputError(f'{path}: dt_s must be one positive number, got '
                               f'{dt_array.reshape(-1)[:3].tolist()}')
    if names is not None and len(names) != num_joints:
        raise ReplayInputError(f'{path}: joint_names has {len(names)} names for J = '
                               f'{num_joints} columns')
    recorded = [RecordedChunk(arrival_s=float(arrival[k]), obs_s=float(obs[k]),
                              positions=chunks[k], joint_names=names)
                for k in range(count)]
    return ChunkStream(chunks=recorded, dt_s=float(dt_array.item()), joint_names=names,
                       source=path)


# ------------------------------------------------------------------------------- bag input
def load_bag(path: str, topic: str,
             unstamped_latency_s: float = DEFAULT_UNSTAMPED_LATENCY_S) -> ChunkStream:
    """
    Read JointTrajectory chunks on ``topic`` from a rosbag2 (sqlite3 or mcap storage).

    As in the chunk receiver, a zero header.stamp means 'unstamped': the observation time is
    the arrival minus ``unstamped_latency_s`` (the array_latency_s parameter).
    """
    try:
        from rosbags.rosbag2 import Reader
        from rosbags.typesys import get_typestore, Stores
    except ImportError:
        raise ReplayInputError('reading bags needs the rosbags package: pip install '
                               'rosbags') from None

    try:
        with Reader(path) as reader:
            connections = [c for c in reader.connections if c.topic == topic]
            if not connections:
                present = sorted({f'{c.topic} ({c.msgtype})' for c in reader.connections})
                raise ReplayInputError(f'{path}: topic {topic} not in bag; topics present: '
                                       f'{", ".join(present) or "none"}')
            wrong = sorted({c.msgtype for c in connections if c.msgtype != TRAJECTORY_TYPE})
            if wrong:
                raise ReplayInputError(f'{path}: topic {topic} has message type '
                                       f'{", ".join(wrong)}, expected {TRAJECTORY_TYPE}')
            typestore = get_typestore(Stores.ROS2_JAZZY)
            messages = []
            for connection, log_time_ns, raw in reader.messages(connections=connections):
                messages.append((log_time_ns, typestore.deserialize_cdr(raw,
                                                                        connection.msgtype)))
    except ReplayInputError:
        raise
    except Exception as error:  # rosbags and sqlite raise many types for a bad file
        raise ReplayInputError(f'{path}: cannot read the rosbag2 ({type(error).__name__}: '
                               f'{error})') from None
    if not messages:
        raise ReplayInputError(f'{path}: topic {topic} has no messages')
    return _stream_from_messages(messages, path, unstamped_latency_s)


def _stream_from_messages(messages, path: str, unstamped_latency_s: float) -> ChunkStream:
    """Turn (log time ns, JointTrajectory) pairs into recorded chunks with relative times."""
    messages.sort(key=lambda item: item[0])
    latency_ns = int(round(unstamped_latency_s * NANOSECONDS))
    stamps_ns = []
    for log_time_ns, msg in messages:
        stamp_ns = msg.header.stamp.sec * NANOSECONDS + msg.header.stamp.nanosec
        stamps_ns.append(stamp_ns if stamp_ns else log_time_ns - latency_ns)
    origin_ns = (min(stamps_ns) // NANOSECONDS) * NANOSECONDS
    recorded, dt_s, names = [], None, None
    for (log_time_ns, msg), stamp_ns in zip(messages, stamps_ns):
        rows = [np.asarray(p.positions, dtype=float) for p in msg.points]
        lengths = {row.shape[0] for row in rows}
        positions = np.array(rows) if len(lengths) == 1 else rows
        offsets_ns = [p.time_from_start.sec * NANOSECONDS + p.time_from_start.nanosec
                      for p in msg.points]
        # Checked by validate_chunk exactly as the receiver checks them (unset ones reject).
        offsets = np.array(offsets_ns, dtype=float) / NANOSECONDS
        if dt_s is None and len(offsets) > 1 and np.all(np.diff(offsets) > 0):
            # Nanosecond offsets cannot hold 1/30 s exactly; the rate, rounded to 1 uHz, is
            # what the publisher meant (a ns error would shift the grid over a long run).
            dt_s = 1.0 / round(1.0 / float(np.mean(np.diff(offsets))), 6)
        if names is None:
            names = [str(n) for n in msg.joint_names]
        recorded.append(RecordedChunk(
            arrival_s=(log_time_ns - origin_ns) / NANOSECONDS,
            obs_s=(stamp_ns - origin_ns) / NANOSECONDS, positions=positions,
            joint_names=list(msg.joint_names), time_from_start_s=offsets))
    return ChunkStream(chunks=recorded, dt_s=dt_s, joint_names=names,
                       time_origin_s=origin_ns / NANOSECONDS, source=path)


def load_input(path: str, topic: str = DEFAULT_TOPIC,
               unstamped_latency_s: float = DEFAULT_UNSTAMPED_LATENCY_S) -> ChunkStream:
    """Read INPUT: an .npz recording, or a rosbag2 directory / .db3 / .mcap file."""
    if not os.path.exists(path):
        raise ReplayInputError(f'{path}: no such file or directory')
    if os.path.isdir(path) or path.endswith(BAG_SUFFIXES):
        return load_bag(path, topic, unstamped_latency_s)
    if path.endswith('.npz'):
        return load_npz(path)
    raise ReplayInputError(f'{path}: not a rosbag2 directory, .db3, .mcap or .npz file')


# ------------------------------------------------------------------------------ parameters
def read_parameters(params_path: Optional[str]):
    """
    Return (smoother values, interpolator values) from a ROS 2 parameters file.

    Wildcard sections apply to both; the ``lipo_smoother`` / ``lipo_interpolator`` sections
    override them, as for the nodes. No file gives two empty dicts.
    """
    if params_path is None:
        return {}, {}
    if not os.path.isfile(params_path):
        raise ReplayInputError(f'--params {params_path}: no such file')
    try:
        values = load_parameters_yaml(params_path, SMOOTHER_NODE)
    except Exception as error:  # yaml errors, OSError, ValueError
        raise ReplayInputError(f'--params {params_path}: bad parameters file '
                               f'({_first_line(error)})') from None
    try:
        interpolator_values = load_parameters_yaml(params_path, INTERPOLATOR_NODE)
    except ValueError:
        interpolator_values = {}  # a file with only a smoother section is fine
    return values, interpolator_values


def make_config(values: dict, interpolator_values: dict, stream: ChunkStream,
                params_path: Optional[str] = None):
    """
    Return (LipoConfig, interpolator rate in Hz) for the parameter values and the recording.

    Values the file leaves out come from the recording where it knows them (joint names,
    action rate) and from the parameter defaults otherwise.
    """
    values = dict(values)
    if 'joint_names' not in values:
        if stream.joint_names is not None:
            values['joint_names'] = list(stream.joint_names)
        else:
            num_joints = _num_columns(stream)
            values['joint_names'] = (list(DEFAULT_JOINTS) if num_joints == len(DEFAULT_JOINTS)
                                     else [f'joint{i + 1}' for i in range(num_joints)])
    where = f'--params {params_path}' if params_path else 'parameters'
    if stream.dt_s is not None:
        if 'action_rate_hz' not in values:
            values['action_rate_hz'] = 1.0 / stream.dt_s
        else:
            try:
                file_dt = 1.0 / float(values['action_rate_hz'])
            except (TypeError, ValueError, ZeroDivisionError):
                raise ReplayInputError(f'{where}: action_rate_hz must be a number > 0') from None
            if abs(file_dt - stream.dt_s) > 1e-6:
                raise ReplayInputError(
                    f'the recording has dt {stream.dt_s:.6f} s but {where} sets '
                    f'action_rate_hz {values["action_rate_hz"]} (dt {file_dt:.6f} s)')
    try:
        config = config_from_values(values)
    except (ValueError, TypeError, ZeroDivisionError) as error:
        raise ReplayInputError(f'{where}: {error}') from None
    rate = interpolator_values.get('rate_hz', values.get('rate_hz', DEFAULT_RATE_HZ))
    try:
        rate = float(rate)
    except (TypeError, ValueError):
        raise ReplayInputError(f'{where}: rate_hz must be a number') from None
    if not (np.isfinite(rate) and rate > 0):
        raise ReplayInputError(f'{where}: rate_hz must be > 0, got {rate}')
    return config, rate


def check_clocks(stream: ChunkStream) -> None:
    """Refuse a recording whose arrival times and stamps cannot share one clock."""
    latencies = np.array([c.arrival_s - c.obs_s for c in stream.chunks], dtype=float)
    if latencies.size and abs(float(np.median(latencies))) > MAX_PLAUSIBLE_LATENCY_S:
        raise ReplayInputError(
            f'{stream.source}: arrival minus observation time is {np.median(latencies):.1f} s '
            f'(median): the stamps and the arrival (bag log) times are not on one clock '
            f'(sim time stamps in a wall-clock recording?)')


def _num_columns(stream: ChunkStream) -> int:
    for chunk in stream.chunks:
        positions = np.asarray(chunk.positions, dtype=object)
        if positions.ndim == 2:
            return positions.shape[1]
    return len(DEFAULT_JOINTS)


def _first_line(error: Exception) -> str:
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__


# ------------------------------------------------------------------------------------ main
def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='python -m lipo_ros.replay',
        description='Replay recorded action chunks through LiPo offline (same timeline and '
                    'parameters as the nodes) and compare with raw chunk stitching.')
    parser.add_argument('input', metavar='INPUT',
                        help='rosbag2 directory or .db3/.mcap file, or an .npz recording')
    parser.add_argument('--params', metavar='YAML',
                        help='ROS 2 parameters file the nodes read (ros__parameters)')
    parser.add_argument('--topic', default=DEFAULT_TOPIC,
                        help=f'JointTrajectory chunk topic in the bag (default {DEFAULT_TOPIC})')
    parser.add_argument('--out', metavar='OUT.npz', help='write the replay result here')
    parser.add_argument('--plot', metavar='OUT.png', help='draw the replay (needs matplotlib)')
    return parser


def replay(input_path: str, params_path: Optional[str] = None, topic: str = DEFAULT_TOPIC):
    """Load INPUT and parameters, run LiPo offline; return (result, stream)."""
    values, interpolator_values = read_parameters(params_path)
    try:
        unstamped_latency_s = float(values.get('array_latency_s', DEFAULT_UNSTAMPED_LATENCY_S))
    except (TypeError, ValueError):
        raise ReplayInputError(f'--params {params_path}: array_latency_s must be a '
                               'number') from None
    stream = load_input(input_path, topic, unstamped_latency_s)
    check_clocks(stream)
    config, rate_hz = make_config(values, interpolator_values, stream, params_path)
    runner = OfflineRunner(config, rate_hz=rate_hz)
    try:
        result = runner.run_recorded(stream.chunks)
    except ValueError as error:
        raise ReplayInputError(f'{input_path}: {error}') from None
    return result, stream


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the replay command line; return the exit code (2 for unusable input)."""
    args = build_parser().parse_args(argv)
    try:
        if args.out:
            _check_writable(args.out, '--out')
        if args.plot:
            _check_writable(args.plot, '--plot')
        result, stream = replay(args.input, args.params, args.topic)
    except ReplayInputError as error:
        print(f'replay: error: {error}', file=sys.stderr)
        return EXIT_INPUT_ERROR

    print(f'{stream.source}: {len(stream.chunks)} chunks, {result.config.num_joints} joints '
          f'({", ".join(result.config.joint_names)}), dt {result.action_period_s:.4f} s, '
          f'interpolator {result.rate_hz:g} Hz')
    print(format_summary(summarize(result)))
    if not result.accepted:
        print('warning: no chunk was accepted; the output only holds the start position',
              file=sys.stderr)
    over_budget = int(np.count_nonzero(result.status == TIME_LIMIT_STATUS))
    if over_budget:
        print(f'note: {over_budget} QP solve(s) exceeded solver_time_limit_s '
              f'({result.config.solver_time_limit_s * 1e3:g} ms of wall time on this machine) '
              f'and used the blended reference; raise solver_time_limit_s in the YAML for a '
              f'replay that does not depend on machine load', file=sys.stderr)
    if args.out:
        arrays = result.to_npz_dict()
        arrays['time_origin_s'] = np.float64(stream.time_origin_s)
        np.savez(args.out, **arrays)
        print(f'wrote {args.out}')
    if args.plot:
        try:
            from lipo_ros.plotting import plot_replay
        except ImportError as error:
            print(f'replay: error: --plot needs matplotlib ({error}); pip install '
                  f'"lipo_ros[plot]" or matplotlib', file=sys.stderr)
            return EXIT_INPUT_ERROR
        plot_replay(result, args.plot, title=os.path.basename(os.path.normpath(args.input)))
        print(f'wrote {args.plot}')
    return 0


def _check_writable(path: str, option: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ReplayInputError(f'{option} {path}: folder {folder} does not exist')


if __name__ == '__main__':
    sys.exit(main())
