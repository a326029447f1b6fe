"""python -m lipo_ros.replay: rosbag2 (sqlite3 and mcap) and npz input, OUT.npz, plot, errors."""

import os
import subprocess
import sys

from lipo_ros import metrics
from lipo_ros import replay
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores

JOINTS = ['j1', 'j2', 'j3']
DT = 1.0 / 30.0
NS = 1_000_000_000
# Bag stamps are epoch-like; replay measures times from the whole second before the first.
EPOCH_NS = 1_700_000_000 * NS
TOPIC = '/policy/action_chunk'
TRAJECTORY = 'trajectory_msgs/msg/JointTrajectory'
CONTRACT = ('t_s', 'q', 'qd', 'qdd', 'action_t_s', 'action_q', 'solve_time_s', 'status',
            'max_abs_eps')
BOUND_ATOL = 1e-12
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def truth(t):
    t = np.asarray(t, dtype=float)[..., None]
    phase = np.arange(3) * 0.7
    return 0.4 * np.sin(1.3 * t + phase) + 0.25 * np.sin(4.0 * t + 2 * phase)


def make_stream(count=6, seed=0):
    """Chunks every 25 steps, 0.1 s latency, a per-chunk bias: times in integer ns."""
    rng = np.random.default_rng(seed)
    obs_ns = [int(0.5 * NS) + k * 25 * NS // 30 for k in range(count)]
    arrival_ns = [t + int(0.1 * NS) + int(rng.integers(0, 5_000_000)) for t in obs_ns]
    chunks = np.array([truth(t / NS + DT * np.arange(50)) + rng.uniform(-0.03, 0.03, 3)
                       for t in obs_ns])
    return obs_ns, arrival_ns, chunks


def trajectory_message(stamp_ns, names, positions, with_offsets=True):
    types = TYPESTORE.types
    points = []
    for k, row in enumerate(positions):
        offset_ns = int(round(k * DT * NS)) if with_offsets else 0
        points.append(types['trajectory_msgs/msg/JointTrajectoryPoint'](
            positions=np.asarray(row, dtype=float), velocities=np.zeros(0),
            accelerations=np.zeros(0), effort=np.zeros(0),
            time_from_start=types['builtin_interfaces/msg/Duration'](
                sec=offset_ns // NS, nanosec=offset_ns % NS)))
    header = types['std_msgs/msg/Header'](
        stamp=types['builtin_interfaces/msg/Time'](sec=stamp_ns // NS, nanosec=stamp_ns % NS),
        frame_id='')
    return types[TRAJECTORY](header=header, joint_names=list(names), points=points)


def write_bag(path, storage, stream, topic=TOPIC, names=JOINTS, columns=None, extra=(),
              stamp_epoch_ns=EPOCH_NS):
    """
    Write the stream as JointTrajectory messages (log time = arrival) plus extra topics.

    ``stamp_epoch_ns=None`` leaves header.stamp zero (an unstamped publisher).
    """
    obs_ns, arrival_ns, chunks = stream
    plugin = {'sqlite3': StoragePlugin.SQLITE3, 'mcap': StoragePlugin.MCAP}[storage]
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        connection = writer.add_connection(topic, TRAJECTORY, typestore=TYPESTORE)
        for stamp, arrival, chunk in zip(obs_ns, arrival_ns, chunks):
            positions = chunk if columns is None else columns(chunk)
            stamp_ns = 0 if stamp_epoch_ns is None else stamp_epoch_ns + stamp
            msg = trajectory_message(stamp_ns, names, positions)
            writer.write(connection, EPOCH_NS + arrival,
                         TYPESTORE.serialize_cdr(msg, TRAJECTORY))
        for extra_topic, msgtype, msg in extra:
            other = writer.add_connection(extra_topic, msgtype, typestore=TYPESTORE)
            writer.write(other, EPOCH_NS + arrival_ns[0], TYPESTORE.serialize_cdr(msg, msgtype))
    return str(path)


def write_npz(path, stream, **overrides):
    obs_ns, arrival_ns, chunks = stream
    arrays = {'chunks': chunks, 'obs_time_s': np.array(obs_ns) / NS,
              'arrival_time_s': np.array(arrival_ns) / NS, 'dt_s': DT,
              'joint_names': np.array(JOINTS)}
    arrays.update(overrides)
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    return str(path)


def run_main(argv, capsys):
    code = replay.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope='module')
def stream():
    return make_stream()


@pytest.fixture(scope='module')
def params_file(tmp_path_factory):
    # A generous solver budget keeps replays of one stream identical on a loaded machine.
    path = tmp_path_factory.mktemp('params') / 'lipo.yaml'
    path.write_text('/**:\n  ros__parameters:\n    joint_names: [j1, j2, j3]\n'
                    '    solver_time_limit_s: 1.0\n')
    return str(path)


@pytest.fixture(scope='module')
def npz_replay(tmp_path_factory, stream, params_file):
    folder = tmp_path_factory.mktemp('npz')
    source = write_npz(folder / 'chunks.npz', stream)
    out = folder / 'out.npz'
    assert replay.main([source, '--params', params_file, '--out', str(out)]) == 0
    return dict(np.load(out))


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_bag_replay_writes_the_output_contract(tmp_path, storage, stream, params_file,
                                               npz_replay, capsys):
    bag = write_bag(tmp_path / 'bag', storage, stream)
    out = tmp_path / 'out.npz'
    code, text, err = run_main([bag, '--params', params_file, '--out', out], capsys)
    assert code == 0, err
    assert 'RMS jerk' in text and 'solve time p50 / p99' in text
    result = np.load(out)
    assert set(CONTRACT) <= set(result.files)
    num_samples, num_steps = result['t_s'].shape[0], result['action_t_s'].shape[0]
    assert result['q'].shape == result['qd'].shape == result['qdd'].shape == (num_samples, 3)
    assert result['action_q'].shape == (num_steps, 3)
    assert result['solve_time_s'].shape == result['status'].shape == (6,)
    assert result['max_abs_eps'].shape == (6, 3)
    assert result['status'].dtype.kind == 'U'
    for key in ('t_s', 'q', 'qd', 'qdd', 'action_t_s', 'action_q', 'solve_time_s',
                'max_abs_eps'):
        assert result[key].dtype == np.float64, key
    assert result['time_origin_s'] == EPOCH_NS // NS
    # The bag and the npz of the same stream give the same plan and the same stream.
    for key in ('action_t_s', 'action_q', 't_s', 'q', 'max_abs_eps'):
        np.testing.assert_array_equal(result[key], npz_replay[key], err_msg=key)


def test_a_single_mcap_file_and_joints_mapped_by_name(tmp_path, stream, params_file, npz_replay,
                                                      capsys):
    # Columns in another order plus a joint the configuration does not know.
    names = ['j3', 'gripper', 'j1', 'j2']

    def columns(chunk):
        return np.column_stack([chunk[:, 2], np.zeros(len(chunk)), chunk[:, 0], chunk[:, 1]])

    folder = write_bag(tmp_path / 'bag', 'mcap', stream, names=names, columns=columns)
    mcap_files = [f for f in os.listdir(folder) if f.endswith('.mcap')]
    out = tmp_path / 'out.npz'
    code, _, err = run_main([os.path.join(folder, mcap_files[0]), '--params', params_file,
                             '--out', out], capsys)
    assert code == 0, err
    np.testing.assert_array_equal(np.load(out)['action_q'], npz_replay['action_q'])


def test_unstamped_chunks_are_observed_array_latency_before_arrival(tmp_path, stream, capsys):
    bag = write_bag(tmp_path / 'bag', 'sqlite3', stream, stamp_epoch_ns=None)
    params = tmp_path / 'p.yaml'
    params.write_text('/**:\n  ros__parameters:\n    array_latency_s: 0.12\n'
                      '    solver_time_limit_s: 1.0\n')
    result, _ = replay.replay(bag, str(params))
    assert len(result.accepted) == 6
    np.testing.assert_allclose(result.latency_s, 0.12, atol=1e-9)


def test_stamps_on_another_clock_are_refused(tmp_path, stream, capsys):
    # Stamps from a simulation clock near zero, log times from the wall clock.
    bag = write_bag(tmp_path / 'bag', 'mcap', stream, stamp_epoch_ns=0)
    code, _, err = run_main([bag], capsys)
    assert code == 2 and 'not on one clock' in err


def test_output_keeps_the_bounds_and_is_smoother_than_raw(tmp_path, stream, params_file):
    result, _ = replay.replay(write_npz(tmp_path / 'c.npz', stream), params_file)
    assert result.max_bound_excess_rad() <= BOUND_ATOL
    eps_blend = result.config.array('eps_blend_rad')
    assert np.all(result.max_abs_eps <= eps_blend + BOUND_ATOL)
    assert np.all(result.max_eps_by_zone()['path']
                  <= result.config.array('eps_path_rad') + BOUND_ATOL)
    raw = metrics.jerk_stats(result.raw_q, DT)['rms']
    assert raw / metrics.jerk_stats(result.action_q, DT)['rms'] > 3.0


def test_node_section_overrides_the_wildcard(tmp_path, stream):
    params = tmp_path / 'p.yaml'
    params.write_text('/**:\n  ros__parameters:\n    eps_path_rad: [0.003]\n'
                      '    solver_time_limit_s: 1.0\n'
                      'lipo_smoother:\n  ros__parameters:\n    eps_path_rad: [0.001]\n')
    result, _ = replay.replay(write_npz(tmp_path / 'c.npz', stream), str(params))
    np.testing.assert_allclose(result.config.array('eps_path_rad'), 0.001)
    assert np.max(result.max_eps_by_zone()['path']) <= 0.001 + BOUND_ATOL
    # Joint names come from the recording when the YAML does not set them.
    assert result.config.joint_names == tuple(JOINTS)


def test_plot_is_a_png(tmp_path, stream, params_file, capsys):
    plot = tmp_path / 'replay.png'
    code, _, err = run_main([write_npz(tmp_path / 'c.npz', stream), '--params', params_file,
                             '--plot', plot], capsys)
    assert code == 0, err
    with open(plot, 'rb') as image:
        assert image.read(8) == b'\x89PNG\r\n\x1a\n'
    assert os.path.getsize(plot) > 20_000


def test_module_runs_as_a_script(tmp_path, stream, params_file):
    source = write_npz(tmp_path / 'c.npz', stream)
    out = tmp_path / 'out.npz'
    completed = subprocess.run(
        [sys.executable, '-m', 'lipo_ros.replay', source, '--params', params_file, '--out',
         str(out)], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert completed.returncode == 0, completed.stderr
    assert 'RMS jerk' in completed.stdout
    assert set(CONTRACT) <= set(np.load(out).files)
    bad = subprocess.run([sys.executable, '-m', 'lipo_ros.replay', str(tmp_path / 'none.npz')],
                         capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert bad.returncode == 2
    assert 'no such file' in bad.stderr and 'Traceback' not in bad.stderr


def _string_message():
    return TYPESTORE.types['std_msgs/msg/String'](data='hello')


BAD_NPZ = {
    'missing array': ({'arrival_time_s': None}, 'missing array(s) arrival_time_s'),
    'chunks not 3-D': ({'chunks': np.zeros((6, 50))}, 'chunks must have shape (K, H, J)'),
    'obs times per chunk': ({'obs_time_s': np.zeros(4)}, 'obs_time_s must have shape (6,)'),
    'dt not a scalar': ({'dt_s': np.array([DT, DT])}, 'dt_s must be one positive number'),
    'joint names count': ({'joint_names': np.array(['a', 'b'])},
                          'joint_names has 2 names for J = 3'),
}


@pytest.mark.parametrize('case', sorted(BAD_NPZ))
def test_bad_npz_names_the_problem(tmp_path, stream, capsys, case):
    overrides, message = BAD_NPZ[case]
    code, _, err = run_main([write_npz(tmp_path / 'bad.npz', stream, **overrides)], capsys)
    assert code == 2
    assert message in err and 'Traceback' not in err


def test_bad_bags_name_the_problem(tmp_path, stream, capsys):
    extra = [('/chatter', 'std_msgs/msg/String', _string_message())]
    bag = write_bag(tmp_path / 'other_topic', 'mcap', stream, topic='/elsewhere', extra=extra)
    code, _, err = run_main([bag], capsys)
    assert code == 2
    assert f'topic {TOPIC} not in bag' in err
    assert '/elsewhere (trajectory_msgs/msg/JointTrajectory)' in err and '/chatter' in err

    code, _, err = run_main([bag, '--topic', '/chatter'], capsys)
    assert code == 2
    assert 'std_msgs/msg/String' in err and f'expected {TRAJECTORY}' in err

    for name in ('garbage.mcap', 'garbage.db3'):
        garbage = tmp_path / name
        garbage.write_bytes(b'not a bag at all' * 10)
        code, _, err = run_main([garbage], capsys)
        assert code == 2 and 'cannot read the rosbag2' in err and 'Traceback' not in err

    empty_folder = tmp_path / 'empty_folder'
    empty_folder.mkdir()
    code, _, err = run_main([empty_folder], capsys)
    assert code == 2 and 'cannot read the rosbag2' in err


def test_bad_input_paths_and_files(tmp_path, capsys):
    code, _, err = run_main([tmp_path / 'missing.npz'], capsys)
    assert code == 2 and 'no such file or directory' in err
    text = tmp_path / 'chunks.csv'
    text.write_text('1,2,3\n')
    code, _, err = run_main([text], capsys)
    assert code == 2 and 'not a rosbag2 directory, .db3, .mcap or .npz' in err
    broken = tmp_path / 'broken.npz'
    broken.write_bytes(b'PK\x03\x04 truncated')
    code, _, err = run_main([broken], capsys)
    assert code == 2 and 'not a readable .npz file' in err


def test_bad_parameters_name_the_problem(tmp_path, stream, capsys):
    source = write_npz(tmp_path / 'c.npz', stream)
    cases = {
        'syntax.yaml': ('/**:\n  ros__parameters: [unclosed\n', 'bad parameters file'),
        'no_section.yaml': ('other_node:\n  ros__parameters:\n    delay_steps: 3\n',
                            'no ros__parameters'),
        'rule.yaml': ('/**:\n  ros__parameters:\n    delay_steps: 12\n',
                      'blend_end_steps: must be > delay_steps'),
        'rate.yaml': ('/**:\n  ros__parameters:\n    action_rate_hz: 50.0\n',
                      'sets action_rate_hz 50.0 (dt 0.020000 s)'),
        'joints.yaml': ('/**:\n  ros__parameters:\n    joint_names: [a, b, c]\n',
                        'no valid chunk'),
    }
    for name, (content, message) in cases.items():
        params = tmp_path / name
        params.write_text(content)
        code, _, err = run_main([source, '--params', params], capsys)
        assert code == 2, name
        assert message in err and 'Traceback' not in err, (name, err)
    code, _, err = run_main([source, '--params', tmp_path / 'absent.yaml'], capsys)
    assert code == 2 and 'absent.yaml: no such file' in err
    code, _, err = run_main([source, '--out', tmp_path / 'no' / 'dir' / 'o.npz'], capsys)
    assert code == 2 and 'does not exist' in err
