"""
``ros2 launch impact_sim_ros impact_sim.launch.py`` as a ROS user runs it, and stops it: Ctrl-C.

Needs ``ros2`` on PATH (see test_ros2_tools.py); without it every test here is skipped with
that reason. The launch file is found by package name, in this venv's share/ (``make venv``).

A Ctrl-C in a terminal is SIGINT to the whole foreground process group: ``ros2 launch`` and
every node at once (each node then gets a second SIGINT, forwarded by launch). SIGINT to the
launch process alone (``kill -INT PID``) is forwarded by launch to each node. (SIGTERM to
``ros2 launch`` is not a stop: launch 3.4 then dies at once and leaves the nodes running,
ros2/launch#666.) Either way ``ros2 launch`` must exit 0, launch must report every node it
started as "finished cleanly" (none "died", none escalated to SIGTERM or SIGKILL), no line may
show a traceback or an error, no node may outlive launch, and the recording must be complete:
read without a warning (also by ``impact-sim analyze``), every state from t = 0 to at least the
last one that the plant had reported before the stop.

The stop loop starts and stops the launch ``LAUNCH_STOP_ROUNDS`` times per mode (default 2;
``benchmarks/launch_stops.py`` runs it with 20) at random moments from a seeded generator,
once launch has started the nodes (``STOP_AFTER``): the nodes importing, building themselves,
connecting, or the loop running. The last test runs the launch_testing test of the launch
file (test/launch/) with ``launch_test``.
"""

import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from typing import List, Optional

import pytest
from ros_helpers import config_file, node_environment, NodeProcess, PACKAGE, REPO

ROS2 = shutil.which('ros2')
pytestmark = [pytest.mark.ros, pytest.mark.skipif(
    ROS2 is None, reason='the ROS 2 command-line tools are not on PATH (source a Jazzy '
    'installation, or ../shared/ros2-tools/install.sh DIR && source DIR/env.sh)')]

LAUNCH_FILE = 'impact_sim.launch.py'
# Start-up of three nodes beside other tests on 2 cores.
START_TIMEOUT = 60.0
# launch escalates a node that ignores SIGINT to SIGTERM after 5 s, to SIGKILL 5 s later.
STOP_TIMEOUT = 30.0
# The simulated time the loop must have run before a stop of a running loop [s].
RUNNING_FOR = 0.5
LAUNCH_STOP_ROUNDS = int(os.environ.get('LAUNCH_STOP_ROUNDS', '2'))
# The stop loop's moments, after launch started the nodes: they import and build themselves,
# connect, and the loop runs from some 2-4 s. Earlier moments are the Python interpreters' own
# start (launch's, then each node's site and .pth files with the ROS wheels' re-exec), before
# any code of the package runs: a SIGINT there is Python's KeyboardInterrupt, a traceback
# from launch as from any node.
STOP_AFTER = (0.5, 5.0)
BAD_LINE = re.compile(r'Traceback|\[ERROR\]|: error|Error:|exception', re.IGNORECASE)
STARTED = re.compile(r'^\[INFO\] \[([a-z]+-\d+)\]: process started with pid \[(\d+)\]', re.M)
FINISHED = re.compile(r'^\[INFO\] \[([a-z]+-\d+)\]: process has finished cleanly', re.M)
ESCALATED = re.compile(r"sending signal 'SIG(TERM|KILL)'|process has died")


class Launch(NodeProcess):
    """``ros2 launch`` of the package's launch file in a session (process group) of its own."""

    def __init__(self, directory: str, arguments: List[str], name: str = 'launch'):
        env = node_environment()
        prefixes = [sys.prefix] + [entry for entry in env.get('AMENT_PREFIX_PATH', '').split(
            os.pathsep) if entry and entry != sys.prefix]
        env['AMENT_PREFIX_PATH'] = os.pathsep.join(prefixes)
        super().__init__(name, [ROS2, 'launch', PACKAGE, LAUNCH_FILE, *arguments], env,
                         directory, new_session=True, cwd=directory)
        self.pgid = self.pid

    def ctrl_c(self) -> None:
        """SIGINT to the process group, as Ctrl-C in a terminal: launch and the nodes."""
        self.expected_running = False
        os.killpg(self.pgid, signal.SIGINT)

    def signal_launch(self, signum: int) -> None:
        """``signum`` to the ``ros2 launch`` process alone."""
        self.expected_running = False
        self.process.send_signal(signum)

    def interrupt(self) -> None:
        """Ctrl-C, unless the test has sent its signal already (a second one is not this)."""
        if self.expected_running and self.alive():
            self.ctrl_c()
        self.expected_running = False

    def stop(self, timeout: float = STOP_TIMEOUT, urgent=None) -> Optional[int]:
        """Ctrl-C if not signalled yet, wait, SIGKILL what is left; return the exit code."""
        self.interrupt()
        try:
            return self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
        finally:
            self.kill_group()

    def kill_group(self) -> None:
        """SIGKILL what is left of the group (nodes that outlived launch)."""
        try:
            os.killpg(self.pgid, signal.SIGKILL)
        except ProcessLookupError:
            pass

    def wait_for_nodes(self, count: int, timeout: float = START_TIMEOUT) -> None:
        """Wait until launch reports ``count`` nodes started."""
        deadline = time.monotonic() + timeout
        while len(STARTED.findall(self.log(last=10 ** 7))) < count:
            if not self.alive() or time.monotonic() > deadline:
                raise AssertionError(f'launch did not start {count} nodes\n{self.describe()}')
            time.sleep(0.05)

    def survivors(self) -> List[int]:
        """Return the pids of the nodes launch started that still run in its group."""
        alive = []
        for _, pid in STARTED.findall(self.log(last=10 ** 7)):
            try:
                with open(f'/proc/{pid}/stat') as stream:
                    fields = stream.read().rsplit(')', 1)[1].split()
            except OSError:
                continue
            if fields[0] != 'Z' and int(fields[2]) == self.pgid:
                alive.append(int(pid))
        return alive


def stop_problems(launch: Launch, code) -> List[str]:
    """Return what was not clean in a stopped launch (its exit code and its output)."""
    output = launch.log(last=10 ** 7)
    problems = []
    if code != 0:
        problems.append(f'ros2 launch exited with {code}')
    started = {name for name, _ in STARTED.findall(output)}
    finished = set(FINISHED.findall(output))
    if started - finished:
        problems.append(f'not finished cleanly: {sorted(started - finished)}')
    problems.extend(line for line in output.splitlines()
                    if BAD_LINE.search(line) or ESCALATED.search(line))
    survivors = launch.survivors()
    if survivors:
        problems.append(f'nodes still running after launch exited: {survivors}')
    return problems


def plant_sim_time(diagnostics) -> float:
    """Return the newest simulated time that the plant's diagnostics reported (-1: none)."""
    for entry in reversed(diagnostics.messages):
        for status in entry.message.status:
            if status.name == 'plant: loop':
                values = {item.key: item.value for item in status.values}
                return float(values['sim_time_s'])
    return -1.0


def check_recording(path: str, reported: float, mode: str) -> None:
    """Check a recording stopped by the launch's shutdown: read whole, every state up to then."""
    import numpy as np
    from impact_sim_ros.bag.reader import read_log

    log = read_log(path)
    assert not log.truncated and log.warnings == [], (log.truncated, log.warnings)
    stamps = log.states.stamp_ns
    assert stamps[0] == 0, stamps[:3]
    # Every tick once: the plant publishes each state, the recorder keeps each (reliable).
    assert np.array_equal(stamps, np.arange(len(stamps)) * 1_000_000), (
        f'{len(stamps)} states, gaps at {np.flatnonzero(np.diff(stamps) != 1_000_000)[:5]}')
    # The plant reported `reported` in a diagnostics message before the stop: the state of
    # that time was published before that message.
    assert log.states.t[-1] >= reported - 1e-9, (log.states.t[-1], reported)
    assert len(log.commands) >= (len(stamps) - 1 if mode == 'lockstep' else 1)
    assert log.parameters.initial['plant.mode'] == mode


def diagnostics_probe(ros):
    from diagnostic_msgs.msg import DiagnosticArray
    from impact_sim_ros.contract import DIAGNOSTICS_TOPIC
    return ros.record(DiagnosticArray, DIAGNOSTICS_TOPIC, qos=10)


@pytest.mark.parametrize('mode, record, stop', [
    ('lockstep', True, 'ctrl-c'),
    ('lockstep', False, 'sigint to launch'),
    ('realtime', True, 'sigint to launch'),
    ('realtime', False, 'ctrl-c'),
])
def test_ctrl_c_stops_the_running_launch_cleanly(ros, tmp_path, mode, record, stop):
    output = tmp_path / 'recording.mcap'
    diagnostics = diagnostics_probe(ros)
    launch = Launch(str(tmp_path), [f'mode:={mode}', f'record:={str(record).lower()}',
                                    f'output:={output}', f'params_file:={config_file(3)}'])
    ros.processes.append(launch)
    ros.wait_until(lambda: plant_sim_time(diagnostics) >= RUNNING_FOR, START_TIMEOUT,
                   f'the plant reporting t >= {RUNNING_FOR} s')
    reported = plant_sim_time(diagnostics)
    if stop == 'ctrl-c':
        launch.ctrl_c()
    else:
        launch.signal_launch(signal.SIGINT)
    code = launch.stop()
    problems = stop_problems(launch, code)
    assert not problems, '\n'.join(problems) + '\n' + launch.describe()
    started = sorted(name for name, _ in STARTED.findall(launch.log(last=10 ** 7)))
    if record:
        assert started == ['controller-3', 'plant-2', 'recorder-1'], started
        check_recording(str(output), reported, mode)
        analyzed = subprocess.run(
            [os.path.join(sys.prefix, 'bin', 'impact-sim'), 'analyze', str(output)],
            env=node_environment(), capture_output=True, text=True, timeout=120)
        assert analyzed.returncode == 0, analyzed.stdout + analyzed.stderr
        assert 'warning' not in (analyzed.stdout + analyzed.stderr).lower(), analyzed.stdout
    else:
        assert started == ['controller-2', 'plant-1'], started
        assert not output.exists()


@pytest.mark.parametrize('mode', ['lockstep', 'realtime'])
def test_launch_stops_cleanly_at_any_moment(tmp_path, mode):
    draw = random.Random(f'launch-stops-{mode}')
    # Not SIGTERM to ros2 launch: launch 3.4 then dies at once (no Python handler, so its
    # signal manager never hears of it) and leaves the nodes running, ros2/launch#666.
    stops = ('ctrl-c', 'sigint to launch')
    failures = []
    for round_ in range(LAUNCH_STOP_ROUNDS):
        stop = stops[round_ % len(stops)]
        directory = tmp_path / f'round-{round_}'
        directory.mkdir()
        output = directory / 'recording.mcap'
        launch = Launch(str(directory), [f'mode:={mode}', f'output:={output}'])
        try:
            launch.wait_for_nodes(3)
            time.sleep(draw.uniform(*STOP_AFTER))
            if stop == 'ctrl-c':
                launch.ctrl_c()
            else:
                launch.signal_launch(signal.SIGINT)
            code = launch.stop()
        finally:
            launch.kill_group()
        problems = stop_problems(launch, code)
        if output.exists():
            try:
                check_recording_readable(str(output))
            except AssertionError as error:
                problems.append(f'the recording: {error}')
        if problems:
            failures.append(f'round {round_} ({stop}, log {launch.log_path}):\n'
                            + '\n'.join(problems[:8]))
    print(f'{mode}: {len(failures)} failed stops of {LAUNCH_STOP_ROUNDS}')
    assert not failures, (f'{len(failures)} failed stops of {LAUNCH_STOP_ROUNDS}:\n'
                          + '\n'.join(failures))


def check_recording_readable(path: str) -> None:
    """Check a recording stopped at any moment: complete (not cut), every state from t = 0."""
    import numpy as np
    from impact_sim_ros.bag.reader import read_log
    from impact_sim_ros.errors import LogError

    try:
        log = read_log(path)
    except LogError as error:
        # Stopped before the first state: a finished file without one is complete too.
        assert 'no /plant/state' in str(error) and 'truncated' not in str(error), str(error)
        return
    assert not log.truncated and log.warnings == [], (log.truncated, log.warnings)
    stamps = log.states.stamp_ns
    assert np.array_equal(stamps, np.arange(len(stamps)) * 1_000_000), stamps[:5]


LAUNCH_TEST = os.path.join(os.path.dirname(ROS2 or ''), 'launch_test')
LAUNCH_TEST_FILE = os.path.join(REPO, 'test', 'launch', 'test_impact_sim_launch.py')


@pytest.mark.skipif(not os.access(LAUNCH_TEST, os.X_OK),
                    reason='launch_test (launch_testing) is not beside ros2')
@pytest.mark.parametrize('mode', ['lockstep', 'realtime'])
def test_launch_testing_test_of_the_launch_file(tmp_path, mode):
    output = tmp_path / 'recording.mcap'
    env = node_environment()
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        [sys.prefix, *(entry for entry in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
                       if entry and entry != sys.prefix)])
    result = subprocess.run(
        [LAUNCH_TEST, LAUNCH_TEST_FILE, f'mode:={mode}', f'output:={output}',
         '--junit-xml', str(tmp_path / 'results.xml')],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=180)
    text = result.stdout + result.stderr
    assert result.returncode == 0, text
    # Both the active tests (2) and the post-shutdown tests (3) ran and passed.
    assert re.findall(r'^Ran (\d+) tests? in', text, re.M) == ['2', '3'], text
    assert '(failures=' not in text and '(errors=' not in text, text
    from impact_sim_ros.bag.reader import read_log
    log = read_log(str(output))
    assert not log.truncated and log.warnings == []
    assert log.states.t[-1] >= 1.0


@pytest.mark.parametrize('mode, idle', [('realtime', True), ('lockstep', False)])
def test_view_starts_the_scene_beside_the_loop(ros, tmp_path, mode, idle):
    from impact_sim_ros.contract import MARKERS_TOPIC
    from visualization_msgs.msg import MarkerArray

    markers = ros.record(MarkerArray, MARKERS_TOPIC, qos=100)
    launch = Launch(str(tmp_path), [f'mode:={mode}', 'record:=false', 'view:=true',
                                    f'params_file:={config_file(5)}'])
    ros.processes.append(launch)
    ros.wait_until(lambda: len(markers) >= 3, START_TIMEOUT, 'three frames of the scene')
    set_point = {marker.ns: marker for marker in markers.messages[-1].message.markers}
    assert set_point['set_point'].pose.position.x == 0.3  # case 5's xd, from /controller
    # SCHED_IDLE only in realtime: a lockstep scene must show every frame.
    assert ros.get_parameter(ros.parameter_client('/scene'), 'idle_scheduling') is idle
    launch.ctrl_c()
    code = launch.stop()
    problems = stop_problems(launch, code)
    assert not problems, '\n'.join(problems) + '\n' + launch.describe()
    started = sorted(name for name, _ in STARTED.findall(launch.log(last=10 ** 7)))
    assert started == ['controller-2', 'plant-1', 'scene-3'], started
