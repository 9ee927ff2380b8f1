"""
Faults with real processes over real DDS: nodes killed, restarted or missing (issue 5).

- A controller killed during a realtime run: the plant holds f = 0 within ``command_timeout``,
  says so in its diagnostics and its log, and closes the loop again with a new controller;
  the analysis of the recording lists the episode.
- No controller in lockstep, at the start and after one was killed: the plant waits without
  spinning a core, says why, and goes on when a controller appears; the run, restart
  included, is still the offline sampled simulation state for state.
- The plant killed: the controller and the recorder keep running quietly, and the recording
  stays a complete, valid file.

The recorder's own signals (SIGINT, SIGTERM, SIGKILL) are in test_recorder.py.
"""

import math
import signal

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from impact_sim_ros.analysis import analyze
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.contract import COMMAND_TOPIC, DIAGNOSTICS_TOPIC, STATE_TOPIC
import pytest
from ros_helpers import (
    commands_of, config_file, cpu_seconds, diagnostics_of, last_stamp, loop_closed,
    offline_simulation, states_of, tick_ns)
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

pytestmark = pytest.mark.ros

RATE = 1000.0
PLANT_STATUS = 'plant: loop'
WARN = ord(DiagnosticStatus.WARN)
# A waiting plant may use at most this share of one core (the issue: under 10 %).
IDLE_CPU_SHARE = 0.10
IDLE_WINDOW = 2.0  # s
COMMAND_TIMEOUT = 0.05


def _diagnostics(ros):
    return ros.record(DiagnosticArray, DIAGNOSTICS_TOPIC, 50)


def _plant_status(diagnostics, start=0):
    return diagnostics_of(diagnostics, PLANT_STATUS, start)


def _cpu_share(ros, process, seconds: float) -> float:
    """Return the CPU seconds per second ``process`` used while the probe spun ``seconds``."""
    before = cpu_seconds(process.pid)
    ros.spin_for(seconds)
    return (cpu_seconds(process.pid) - before) / seconds


def _start_recorder(ros, output):
    recorder = ros.start('recorder', ['--ros-args', '-p', f'output:={output}'])
    return recorder


def _wait_recorder_ready(ros):
    ros.wait_until(lambda: 'recorder' in {
        info.node_name for info in ros.node.get_publishers_info_by_topic(DIAGNOSTICS_TOPIC)},
        30.0, 'the recorder ready (its /diagnostics publisher)')


def _log_lines(process, since: int = 0):
    return [line for line in process.log(last=10 ** 7)[since:].splitlines() if line.strip()]


# -- the controller killed and restarted in realtime -----------------------------------------


def test_controller_restart_in_realtime(ros, tmp_path):
    params = config_file(3)
    diagnostics = _diagnostics(ros)
    output = tmp_path / 'recording.mcap'
    recorder = _start_recorder(ros, output)
    states = ros.record(JointState, STATE_TOPIC)
    commands = ros.record(WrenchStamped, COMMAND_TOPIC)
    controller = ros.start('controller', ['--ros-args', '--params-file', params])
    plant = ros.start('plant', [
        '--ros-args', '--params-file', params, '-p', 'mode:=realtime',
        '-p', f'command_timeout:={COMMAND_TIMEOUT!r}', '-p', 'start_paused:=true'])
    _wait_recorder_ready(ros)
    ros.wait_for_graph(STATE_TOPIC, publishers=1, subscribers=3)
    assert ros.call(SetBool, '/plant/pause', SetBool.Request(data=False)).success
    ros.wait_until(lambda: any(loop_closed(*status) for status in _plant_status(diagnostics)),
                   15.0, 'a plant status while running with commands arriving')
    ros.wait_until(lambda: len(commands) >= 500, 15.0, '0.5 s of commands')

    # Killed, not stopped: no goodbye, the plant only notices that commands stop.
    controller.expected_running = False
    controller.process.send_signal(signal.SIGKILL)
    controller.process.wait(10.0)
    killed_at = len(commands)
    plant_log = len(plant.log(last=10 ** 7))
    mark = len(diagnostics)

    def holding():
        return [status for status in _plant_status(diagnostics, mark)
                if status[0] == WARN and 'holding f = 0' in status[1]]

    ros.wait_until(holding, 10.0, 'a WARN plant status holding f = 0')
    assert float(holding()[0][2]['command_silence_s']) > COMMAND_TIMEOUT
    assert int(holding()[0][2]['stale_commands']) > 0
    ros.wait_until(lambda: 'holding f = 0' in plant.log(last=10 ** 7)[plant_log:], 5.0,
                   'the plant logging that it holds f = 0')
    last_command_stamp = commands_of(commands)[-1][0]

    # A new controller: the plant takes its commands from its first one on.
    mark = len(diagnostics)
    ros.start('controller', ['--ros-args', '--params-file', params])
    ros.wait_until(lambda: len(commands) >= killed_at + 500, 20.0,
                   '0.5 s of commands of the new controller')
    ros.wait_until(lambda: any(loop_closed(*status)
                               for status in _plant_status(diagnostics, mark)),
                   10.0, 'a plant status with commands arriving again')
    assert 'commands again' in plant.log(last=10 ** 7)[plant_log:], plant.log()

    recorder.interrupt()
    assert recorder.stop(30.0) == 0, recorder.log()
    log = read_log(str(output))
    assert not log.truncated
    analysis = analyze(log)
    # The episode: from the last command of the first controller to the first of the second.
    # It is the outage that covers a moment the controller was surely dead. A plant starved of
    # CPU catches up on the wall clock in bursts of ticks that no command can answer in time:
    # more outages, before and after, are then true too, and the test does not forbid them.
    dead = last_command_stamp / 1e9 + 0.5 * COMMAND_TIMEOUT
    outages = analysis.to_json()['command_outages']
    covering = [outage for outage in outages
                if outage['t_start'] <= dead <= outage['t_end']]
    assert len(covering) == 1, outages
    outage = covering[0]
    assert outage['t_start'] == pytest.approx(last_command_stamp / 1e9, abs=0.05)
    assert outage['duration'] > COMMAND_TIMEOUT and not outage['ongoing']
    assert outage['wall_s'] > COMMAND_TIMEOUT
    assert f'controller silent: t = {outage["t_start"]:.6g} s' in analysis.summary()
    # No repeats but of the first state, which the plant sends until the controller answers.
    stamps = [state.stamp_ns for state in states_of(states)]
    assert stamps == [0] * stamps.count(0) + sorted(set(stamps) - {0})


# -- no controller in lockstep ---------------------------------------------------------------


def test_lockstep_waits_for_a_controller_without_spinning(ros):
    params = config_file(3)
    duration = 1.0
    diagnostics = _diagnostics(ros)
    states = ros.record(JointState, STATE_TOPIC)
    plant = ros.start('plant', [
        '--ros-args', '--params-file', params, '-p', 'mode:=lockstep',
        '-p', f'duration:={duration!r}', '-p', 'min_subscribers:=1'])
    ros.wait_until(lambda: _plant_status(diagnostics), 15.0, 'the plant diagnostics')

    def waiting_for_controller(start):
        return [status for status in _plant_status(diagnostics, start)
                if status[0] == WARN and 'controller' in status[1]]

    ros.wait_until(lambda: waiting_for_controller(0), 10.0, 'the plant saying it waits')
    share = _cpu_share(ros, plant, IDLE_WINDOW)
    assert share < IDLE_CPU_SHARE, f'the plant waiting for a controller used {share:.1%}'
    assert 'waiting for a controller' in plant.log(), plant.log()

    first = ros.start('controller', ['--ros-args', '--params-file', params])
    ros.wait_until(lambda: len(states) >= 300, 20.0, '300 states')
    first.expected_running = False
    first.process.send_signal(signal.SIGKILL)
    first.process.wait(10.0)
    mark = len(diagnostics)
    ros.wait_until(lambda: waiting_for_controller(mark), 10.0,
                   'the plant saying it waits for the command of a controller')
    share = _cpu_share(ros, plant, IDLE_WINDOW)
    assert share < IDLE_CPU_SHARE, f'the plant waiting for a command used {share:.1%}'

    ros.start('controller', ['--ros-args', '--params-file', params])
    final = tick_ns(int(round(duration * RATE)))
    ros.wait_until(lambda: (last_stamp(states) or -1) >= final, 30.0,
                   f'the state stamped {final} ns')

    # The plant re-sent the state it waited on: keep one per stamp, all equal.
    by_stamp = {}
    for state in states_of(states):
        assert by_stamp.setdefault(state.stamp_ns, state) == state
    expected = [tick_ns(k) for k in range(int(round(duration * RATE)) + 1)]
    assert sorted(by_stamp) == expected
    simulation = offline_simulation(params, duration, RATE)
    for k, stamp in enumerate(expected):
        reference = (simulation.x1[k], simulation.v1[k], simulation.x2[k], simulation.v2[k])
        error = max(abs(a - b) for a, b in zip(by_stamp[stamp].x, reference))
        assert error <= 1e-9, f'state {k} differs from the offline simulation by {error:g}'


# -- the plant killed ------------------------------------------------------------------------


def test_plant_killed_leaves_the_others_running_quietly(ros, tmp_path):
    params = config_file(3)
    output = tmp_path / 'recording.mcap'
    recorder = _start_recorder(ros, output)
    states = ros.record(JointState, STATE_TOPIC)
    controller = ros.start('controller', ['--ros-args', '--params-file', params])
    plant = ros.start('plant', ['--ros-args', '--params-file', params, '-p', 'mode:=realtime',
                                '-p', 'start_paused:=true'])
    _wait_recorder_ready(ros)
    ros.wait_for_graph(STATE_TOPIC, publishers=1, subscribers=3)
    assert ros.call(SetBool, '/plant/pause', SetBool.Request(data=False)).success
    ros.wait_until(lambda: len(states) >= 500, 15.0, '0.5 s of states')

    plant.expected_running = False
    plant.process.send_signal(signal.SIGKILL)
    plant.process.wait(10.0)
    published = len(states)
    lines = {process.name: len(_log_lines(process)) for process in (controller, recorder)}
    ros.spin_for(3.0)
    assert controller.alive() and recorder.alive()
    for process in (controller, recorder):
        new = _log_lines(process)[lines[process.name]:]
        assert len(new) <= 3, f'{process.name} wrote {len(new)} lines: {new[:10]}'

    recorder.interrupt()
    assert recorder.stop(30.0) == 0, recorder.log()
    log = read_log(str(output))
    # The realtime plant re-sends its first state until the controller answers it (the
    # controller may match after the recorder): identical copies, which the reader drops.
    warnings = [warning for warning in log.warnings if 're-sent, identical' not in warning]
    assert not log.truncated and warnings == [], log.warnings
    recorded = log.states.stamp_ns.tolist()
    # Everything the plant published before it died, up to what was still in flight.
    assert recorded == [tick_ns(k) for k in range(len(recorded))]
    assert len(recorded) >= published - 50
    assert all(math.isfinite(value) for value in log.states.x1)
