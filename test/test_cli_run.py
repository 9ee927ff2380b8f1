"""
``impact-sim run``: the ROS 2 closed loop against simulate(), the stop paths, the errors.

The tests marked ``ros`` start the nodes: each run gets a random ROS_DOMAIN_ID and
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST in its own environment, so that it meets no other
run. They need the package's executables, found through AMENT_PREFIX_PATH (``make venv``
installs them into .venv, which is used when AMENT_PREFIX_PATH is not set).
"""

import ast
import csv
import json
import os
import py_compile
import queue
import random
import re
import signal
import subprocess
import sys
import threading
import time

from impact_sim_ros.cli.main import default_ament_prefix, main
from impact_sim_ros.errors import CommandError
from impact_sim_ros.model.scenario import load_scenario, preset
from impact_sim_ros.model.simulation import simulate
from impact_sim_ros.orchestration import run as run_library
from impact_sim_ros.orchestration.processes import find_executable
from impact_sim_ros.sweeps.grid import Grid, parse_axis
from impact_sim_ros.sweeps.points import evaluate_point, Settings, SweepSpec
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VENV_PREFIX = os.path.join(ROOT, '.venv')
LAUNCH_FILE = os.path.join(ROOT, 'launch', 'impact_sim.launch.py')
HEADER = ['t', 'x1', 'v1', 'x2', 'v2', 'fw']
ERROR_PREFIX = 'impact-sim run: error: '
EXECUTABLES = ('recorder', 'plant', 'controller')
# Upper bounds on wall time for a subprocess [s]; a run of 1 s takes about 3 s to 7 s.
RUN_TIMEOUT = 60.0


def _prefix_path():
    configured = os.environ.get('AMENT_PREFIX_PATH')
    if configured:
        return configured
    return VENV_PREFIX if os.path.isdir(os.path.join(VENV_PREFIX, 'lib', 'impact_sim_ros')) else ''


def ros_environment():
    """Return the environment of a run: its own ROS domain, discovery on this host only."""
    environment = dict(os.environ)
    environment['ROS_DOMAIN_ID'] = str(random.SystemRandom().randint(1, 101))
    environment['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    environment['AMENT_PREFIX_PATH'] = _prefix_path()
    return environment


def _executables_found():
    prefix = _prefix_path()
    return bool(prefix) and all(
        any(os.access(os.path.join(path, 'lib', 'impact_sim_ros', name), os.X_OK)
            for path in prefix.split(os.pathsep))
        for name in EXECUTABLES)


needs_nodes = pytest.mark.skipif(
    not _executables_found(),
    reason='the executables plant and controller are not installed (run `make venv`)')


def command(*arguments):
    return [sys.executable, '-m', 'impact_sim_ros.cli.main', 'run', *arguments]


def read_csv(path):
    with open(path, newline='', encoding='utf-8') as stream:
        rows = list(csv.reader(stream))
    return rows[0], np.array(rows[1:], dtype=float).reshape(-1, len(rows[0]))


def reference(duration):
    result = simulate(preset(3), duration, control='sampled', sample_rate=1000.0,
                      output_rate=1000.0)
    return np.column_stack([getattr(result, name) for name in HEADER])


def processes_mentioning(text):
    """Return the PIDs of running processes whose command line contains ``text``."""
    found = []
    for entry in os.listdir('/proc'):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            with open(f'/proc/{entry}/cmdline', 'rb') as stream:
                line = stream.read().replace(b'\0', b' ').decode('utf-8', 'replace')
        except OSError:
            continue  # gone meanwhile, or a kernel thread
        if text in line:
            found.append(int(entry))
    return found


def child_pids(stderr):
    """Return {name: pid} from the --verbose lines 'started NAME (pid N): ...'."""
    found = re.findall(r'^started (\w+) \(pid (\d+)\)', stderr, flags=re.MULTILINE)
    return {name: int(pid) for name, pid in found}


def assert_no_children(out_dir, pids):
    assert processes_mentioning(str(out_dir)) == []
    for name, pid in pids.items():
        assert not os.path.exists(f'/proc/{pid}'), f'{name} (pid {pid}) still exists'


def assert_one_error_line(code, err, *fragments):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(ERROR_PREFIX), err
    for fragment in fragments:
        assert fragment in lines[0], err


# -- without ROS ---------------------------------------------------------------------------

def test_help(capsys):
    assert main(['run', '--help']) == 0
    out = capsys.readouterr().out
    for text in ('--case', '--params-file', '--duration', '--mode', 'lockstep', 'realtime',
                 '--rate', '--out', 'params.yaml', 'states.csv', 'AMENT_PREFIX_PATH'):
        assert text in out
    assert main(['--help']) == 0
    assert re.search(r'^\s+run\s', capsys.readouterr().out, flags=re.MULTILINE)


def test_cli_import_stays_free_of_ros():
    code = ('import sys; from impact_sim_ros.cli.main import main, build_parser; '
            'build_parser().parse_args(["run", "--case", "3"]); '
            'print(sorted(m for m in ("rclpy", "ament_index_python", "sensor_msgs") '
            'if m in sys.modules))')
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            check=True, cwd=ROOT)
    assert result.stdout.strip() == '[]'


@pytest.mark.parametrize('arguments, fragments', [
    (['--case', '9'], ['--case', 'invalid choice']),
    (['--case', 'x'], ['--case']),
    (['--case', '3', '--duration', '-1'], ['--duration', '> 0 [s]']),
    (['--case', '3', '--duration', 'nan'], ['--duration']),
    (['--case', '3', '--rate', '0'], ['--rate', '> 0 [Hz]']),
    (['--case', '3', '--mode', 'fast'], ['--mode', 'invalid choice']),
    (['--case', '3', '--delay', '-1'], ['--delay', 'whole number of ticks from 0 to 999']),
    (['--case', '3', '--delay', '1000'], ['--delay', 'whole number of ticks from 0 to 999']),
    (['--case', '3', '--delay', '2.0'], ['--delay', 'whole number of ticks from 0 to 999']),
    (['--case', '3', '--mode', 'realtime', '--delay', '2'],
     ['--delay 2: only with --mode lockstep', 'measured, not set']),
    (['--case', '3', '--params-file', 'x.yaml'], ['not allowed with']),
    ([], ['one of the arguments --case --params-file is required']),
])
def test_argument_errors(arguments, fragments, capsys):
    code = main(['run', *arguments])
    assert_one_error_line(code, capsys.readouterr().err, *fragments)


def test_file_errors(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv('AMENT_PREFIX_PATH', _prefix_path() or str(tmp_path))
    out = tmp_path / 'out'
    missing = tmp_path / 'missing.yaml'
    code = main(['run', '--params-file', str(missing), '--out', str(out)])
    assert_one_error_line(code, capsys.readouterr().err, str(missing), 'cannot read')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('plant:\n  ros__parameters:\n    m1: -1.0\n', encoding='utf-8')
    code = main(['run', '--params-file', str(bad), '--out', str(out)])
    assert_one_error_line(code, capsys.readouterr().err, str(bad))
    assert not out.exists(), 'a bad scenario must not create the run folder'


@needs_nodes
def test_output_folder_errors(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv('AMENT_PREFIX_PATH', _prefix_path())
    blocker = tmp_path / 'file'
    blocker.write_text('not a folder', encoding='utf-8')
    code = main(['run', '--case', '3', '--out', str(blocker / 'run')])
    assert_one_error_line(code, capsys.readouterr().err, '--out', 'is not a directory')
    code = main(['run', '--case', '3', '--out', str(blocker)])
    assert_one_error_line(code, capsys.readouterr().err, '--out', 'is not a directory')
    used = tmp_path / 'used'
    used.mkdir()
    (used / 'states.csv').write_text('t\n', encoding='utf-8')
    code = main(['run', '--case', '3', '--out', str(used)])
    assert_one_error_line(code, capsys.readouterr().err, '--out', 'holds a run already')
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / 'locked'
        locked.mkdir(mode=0o500)
        code = main(['run', '--case', '3', '--out', str(locked / 'run')])
        assert_one_error_line(code, capsys.readouterr().err, '--out')


def test_environment_errors(tmp_path, capsys, monkeypatch):
    out = tmp_path / 'out'
    monkeypatch.delenv('AMENT_PREFIX_PATH', raising=False)
    # Not from a venv holding the package (that prefix would be added: the next test).
    monkeypatch.setattr(sys, 'prefix', str(tmp_path / 'elsewhere'))
    code = main(['run', '--case', '3', '--out', str(out)])
    assert_one_error_line(code, capsys.readouterr().err, 'AMENT_PREFIX_PATH is not set')
    empty_prefix = tmp_path / 'prefix'
    empty_prefix.mkdir()
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(empty_prefix))
    code = main(['run', '--case', '3', '--out', str(out)])
    assert_one_error_line(code, capsys.readouterr().err, "package 'impact_sim_ros' not found")
    # Fast DDS would end the process on a domain beyond the RTPS port range.
    monkeypatch.setenv('ROS_DOMAIN_ID', '250')
    code = main(['run', '--case', '3', '--out', str(out)])
    assert_one_error_line(code, capsys.readouterr().err, 'ROS_DOMAIN_ID', '0 to 232')
    assert not out.exists()


@pytest.mark.parametrize('listed, indexed, expected', [
    (None, True, ['PREFIX']),
    ('/opt/ros/jazzy', True, ['PREFIX', '/opt/ros/jazzy']),
    ('PREFIX:/opt/ros/jazzy', True, ['PREFIX', '/opt/ros/jazzy']),
    ('/opt/ros/jazzy', False, ['/opt/ros/jazzy']),
    (None, False, None),
], ids=['unset', 'other-prefix', 'already-listed', 'not-indexed', 'unset-not-indexed'])
def test_an_activated_venv_names_its_prefix(tmp_path, listed, indexed, expected):
    prefix = tmp_path / 'venv'
    if indexed:
        _fake_prefix(prefix, {})
    else:
        prefix.mkdir()
    environ = {} if listed is None else {
        'AMENT_PREFIX_PATH': listed.replace('PREFIX', str(prefix))}
    default_ament_prefix(environ, str(prefix))
    value = environ.get('AMENT_PREFIX_PATH')
    assert (value.split(os.pathsep) if value is not None else None) == (
        None if expected is None else [entry.replace('PREFIX', str(prefix))
                                       for entry in expected])


@pytest.mark.ros
@needs_nodes
def test_run_from_an_activated_venv(tmp_path):
    # What `source .venv/bin/activate` leaves: the venv's bin first on PATH, no
    # AMENT_PREFIX_PATH.
    env = ros_environment()
    env.pop('AMENT_PREFIX_PATH', None)
    env['PATH'] = os.path.dirname(sys.executable) + os.pathsep + env.get('PATH', '')
    env['VIRTUAL_ENV'] = sys.prefix
    out = tmp_path / 'run'
    result = subprocess.run(['impact-sim', 'run', '--case', '3', '--duration', '0.2', '--out',
                             str(out)], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert (out / 'recording.mcap').is_file()


def _fake_prefix(root, executables):
    index = root / 'share' / 'ament_index' / 'resource_index' / 'packages'
    index.mkdir(parents=True)
    (index / 'impact_sim_ros').write_text('', encoding='utf-8')
    for relative, mode in executables.items():
        path = root / 'lib' / 'impact_sim_ros' / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text('#!/bin/sh\n', encoding='utf-8')
        path.chmod(mode)


def test_find_executable_as_ros2_run(tmp_path, monkeypatch):
    prefix = tmp_path / 'prefix'
    _fake_prefix(prefix, {'plant': 0o755, 'sub/controller': 0o755, '.hidden/recorder': 0o755,
                          'notes': 0o644})
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
    assert find_executable('plant') == str(prefix / 'lib' / 'impact_sim_ros' / 'plant')
    assert find_executable('controller').endswith('/sub/controller')
    for name, reason in (('recorder', 'no executable'), ('notes', 'no executable')):
        with pytest.raises(CommandError, match=reason):
            find_executable(name)
    twice = tmp_path / 'twice'
    _fake_prefix(twice, {'plant': 0o755, 'a/plant': 0o755})
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(twice))
    with pytest.raises(CommandError, match='several executables'):
        find_executable('plant')


def test_contact_intervals_and_csv(tmp_path):
    rows = [(0.0, 0, 0, 0, 0, 0.0), (0.1, 0, 0, 0, 0, 2.5), (0.2, 0, 0, 0, 0, 1.0),
            (0.3, 0, 0, 0, 0, 0.0), (0.4, 0, 0, 0, 0, 3.0)]
    assert run_library.state_contact_spans(rows) == [(0.1, 0.3), (0.4, None)]
    assert run_library.state_contact_spans(rows[:1]) == []
    path = tmp_path / 'states.csv'
    exact = (0.1, -0.09999875008437074, 1 / 3, 1e-300, -0.0, 5e-324)
    run_library.write_csv(str(path), [exact])
    header, data = read_csv(path)
    assert header == HEADER
    assert tuple(data[0]) == exact


def test_launch_file_compiles_and_starts_both_nodes(tmp_path):
    py_compile.compile(LAUNCH_FILE, cfile=str(tmp_path / 'launch.pyc'), doraise=True)
    with open(LAUNCH_FILE, encoding='utf-8') as stream:
        tree = ast.parse(stream.read(), LAUNCH_FILE)
    functions = {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}
    assert 'generate_launch_description' in functions
    constants = {node.targets[0].id: node.value.value for node in tree.body
                 if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant)
                 and isinstance(node.targets[0], ast.Name)}

    def value(node):
        if isinstance(node, ast.Constant):
            return node.value
        if isinstance(node, ast.Name):
            return constants.get(node.id)
        return None

    nodes = []
    arguments = set()
    for call in ast.walk(tree):
        if not isinstance(call, ast.Call) or not isinstance(call.func, ast.Name):
            continue
        keywords = {keyword.arg: keyword.value for keyword in call.keywords}
        if call.func.id == 'Node':
            nodes.append((value(keywords.get('package')), value(keywords.get('executable'))))
        elif call.func.id == 'DeclareLaunchArgument':
            arguments.add(value(call.args[0]))
    assert ('impact_sim_ros', 'plant') in nodes
    assert ('impact_sim_ros', 'controller') in nodes
    assert {'params_file', 'mode', 'rate_hz'} <= arguments
    imports = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert {'launch', 'launch_ros.actions', 'launch.actions', 'launch.substitutions'} <= imports


# -- with the nodes ------------------------------------------------------------------------

class Running:
    """A run verb started as a subprocess, its stderr read line by line in a thread."""

    def __init__(self, arguments, cwd):
        self.lines = queue.Queue()
        self.stderr = []
        self.popen = subprocess.Popen(
            command(*arguments), cwd=cwd, env=ros_environment(), stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True)
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.popen.stderr:
            self.stderr.append(line)
            self.lines.put(line)

    def wait_for_line(self, prefix, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.popen.poll() is not None:
                    break
                continue
            if line.startswith(prefix):
                return line
        raise AssertionError(f'no line {prefix!r} within {timeout} s:\n' + ''.join(self.stderr))

    def finish(self, timeout=RUN_TIMEOUT):
        try:
            out = self.popen.stdout.read() if self.popen.wait(timeout) is not None else ''
        finally:
            if self.popen.poll() is None:
                self.popen.kill()
                self.popen.wait()
        self.reader.join(timeout=5.0)
        return self.popen.returncode, out, ''.join(self.stderr)


@pytest.mark.ros
@needs_nodes
def test_lockstep_run_matches_simulate(tmp_path):
    out = tmp_path / 'run'
    running = Running(['--case', '3', '--mode', 'lockstep', '--duration', '1', '--out',
                       str(out), '--verbose'], tmp_path)
    code, stdout, stderr = running.finish()
    assert code == 0, stderr
    header, data = read_csv(out / 'states.csv')
    assert header == HEADER
    assert data.shape == (1001, 6)
    np.testing.assert_allclose(data, reference(1.0), rtol=0.0, atol=1e-9)
    assert load_scenario(str(out / 'params.yaml')) == preset(3)
    pids = child_pids(stderr)
    assert set(pids) == set(EXECUTABLES), stderr
    assert_no_children(out, pids)
    assert 'controller (pid' in stderr and 'exited with code 0' in stderr
    assert (out / 'plant.log').read_text(encoding='utf-8').count('duration reached') == 1
    for text in ('states:         1001 received (t = 0 .. 1 s)', 'achieved:', 'steps/s',
                 'contact:        1 interval(s)', 'final state:    t = 1 s', 'wrote:'):
        assert text in stdout, stdout


@pytest.mark.ros
@needs_nodes
@pytest.mark.parametrize('delay, verdict', [(2, 'decrease'), (10, 'degraded')])
def test_a_delayed_lockstep_recording_agrees_with_the_sweeps_point(tmp_path, capsys, delay,
                                                                   verdict):
    # Case 3 at 200 Hz for 2 s, the point of test_sweep's agreement test on a log written by
    # bag.writer: hold share 0.065 at d = 2, 0.37 at d = 10. Here the nodes record it.
    out = tmp_path / 'run'
    code, _, stderr = Running(['--case', '3', '--mode', 'lockstep', '--rate', '200',
                               '--duration', '2', '--delay', str(delay), '--out', str(out)],
                              tmp_path).finish()
    assert code == 0, stderr
    # The recording is the offline loop of that delay, state by state, bit for bit.
    offline = simulate(preset(3), 2.0, control='sampled', sample_rate=200.0, output_rate=200.0,
                       delay=delay)
    header, data = read_csv(out / 'states.csv')
    assert header == HEADER
    np.testing.assert_array_equal(data, np.column_stack([getattr(offline, name)
                                                         for name in HEADER]))
    # impact-sim analyze of the recording: exit 1 for a degraded loop.
    report = tmp_path / 'analysis.json'
    assert main(['analyze', str(out / 'recording.mcap'), '--json', str(report)]) == (
        1 if verdict == 'degraded' else 0), capsys.readouterr().err
    analysis = json.loads(report.read_text(encoding='utf-8'))
    loop = analysis['loop']
    # /plant/applied says the delay: d ticks with a command, f = 0 without for the first d.
    assert loop['command_delay_p50_ticks'] == loop['command_delay_max_ticks'] == delay
    assert (loop['none_ticks'], loop['stale_ticks'], loop['fresh_ticks']) == (
        delay, 0, 400 - delay)
    # The sweep's evaluation of the same point gives the same verdict and figures.
    spec = SweepSpec(base=preset(3), grid=Grid((parse_axis('rate=200:200:1'),
                                                parse_axis(f'delay={delay}:{delay}:1'))),
                     settings=Settings(duration=2.0, control='sampled'))
    row = dict(zip(spec.columns, evaluate_point(spec, 0)))
    assert analysis['verdict'] == row['verdict'] == verdict
    np.testing.assert_allclose(loop['hold_share'], row['hold_share'], rtol=1e-9)
    np.testing.assert_allclose(loop['hold_work'], row['hold_work'], rtol=1e-9)


@pytest.mark.ros
@needs_nodes
def test_ctrl_c_stops_everything(tmp_path):
    out = tmp_path / 'run'
    running = Running(['--case', '3', '--duration', '20', '--out', str(out), '--verbose'],
                      tmp_path)
    try:
        running.wait_for_line('progress:', timeout=40.0)
        running.popen.send_signal(signal.SIGINT)
    finally:
        code, stdout, stderr = running.finish(timeout=30.0)
    assert code == 130, stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith('impact-sim run: interrupted by SIGINT at t = '), stderr
    assert_no_children(out, child_pids(stderr))
    header, data = read_csv(out / 'states.csv')
    assert header == HEADER
    assert 0 < data.shape[0] < 20001
    # What was received before the interruption is the start of the same trajectory.
    np.testing.assert_allclose(data, reference(data[-1, 0] + 1e-6)[:data.shape[0]],
                               rtol=0.0, atol=1e-9)


@pytest.mark.ros
@needs_nodes
def test_sigterm_stops_a_realtime_run(tmp_path):
    out = tmp_path / 'run'
    running = Running(['--case', '5', '--mode', 'realtime', '--duration', '20', '--out',
                       str(out), '--verbose'], tmp_path)
    try:
        running.wait_for_line('progress:', timeout=40.0)
        running.popen.send_signal(signal.SIGTERM)
    finally:
        code, stdout, stderr = running.finish(timeout=30.0)
    assert code == 128 + signal.SIGTERM, stderr
    assert 'interrupted by SIGTERM at t = ' in stderr.strip().splitlines()[-1], stderr
    assert_no_children(out, child_pids(stderr))
    header, data = read_csv(out / 'states.csv')
    assert data.shape[0] > 1
    # Realtime: one state per tick of the plant, stamped k / rate from 0 on.
    assert data[0, 0] == 0.0
    assert np.all(np.diff(data[:, 0]) > 0.0)
    assert (out / 'params.yaml').exists() and load_scenario(str(out / 'params.yaml')) == preset(5)


@pytest.mark.ros
@needs_nodes
def test_node_failing_at_start_ends_the_run(tmp_path):
    params = tmp_path / 'broken.yaml'
    # The scenario is valid for the CLI, but the plant rejects max_force (a node parameter).
    params.write_text(preset(3).to_yaml().replace(
        'plant:\n  ros__parameters:\n', 'plant:\n  ros__parameters:\n    max_force: -1.0\n'),
        encoding='utf-8')
    out = tmp_path / 'run'
    running = Running(['--params-file', str(params), '--duration', '1', '--out', str(out),
                       '--verbose'], tmp_path)
    code, stdout, stderr = running.finish()
    assert code == 1, stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith(ERROR_PREFIX + 'plant exited with code 1'), stderr
    assert 'max_force' in last, stderr
    assert (out / 'params.yaml').read_text(encoding='utf-8') == params.read_text(
        encoding='utf-8')
    assert_no_children(out, child_pids(stderr))
