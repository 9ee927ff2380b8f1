"""
The realtime loop with real processes: fresh feedback beside a busy process, old feedback judged.

Each test records a realtime run of case 3 (recorder, plant, controller as processes, the plant
started paused and resumed once the recorder is ready) and reads the log: ``/plant/applied``
says which force each tick held and how old the state its command answered was.

- Beside a CPU-bound process the newest-state rule holds: the controller never answers a state
  older than one it answered already, the plant never holds an older command after a newer
  one, a tick holds a command only while its delay is within ``max_command_delay``, and every
  other tick holds f = 0 and is counted stale. The delay stays bounded instead of growing into
  a backlog (the old 1000-deep queue gave a second).
- A controller that answers late (``late_controller.py``, not the package's node) makes a loop
  that the analysis judges ``degraded``, with its figures, and ``impact-sim analyze`` exits 1.
"""

import math
import os
import signal
import subprocess
import sys

from diagnostic_msgs.msg import DiagnosticArray
from impact_sim_ros.analysis import analyze
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.contract import (
    APPLIED_FRESH, APPLIED_NONE, APPLIED_STALE, DIAGNOSTICS_TOPIC, STATE_TOPIC)
import numpy as np
import pytest
from ros_helpers import config_file, diagnostics_of, node_environment
from std_srvs.srv import SetBool

HERE = os.path.dirname(os.path.abspath(__file__))
LATE_CONTROLLER = os.path.join(HERE, 'late_controller.py')
RATE = 1000.0
PLANT_STATUS = 'plant: loop'
MAX_COMMAND_DELAY = 0.005  # the plant's default [s]
# Beside a busy process, with normal scheduling, on the 2-core machine: delays of 10-100 ms
# were seen (p99 59 ms). A backlog grows past this within a second and never comes back.
DELAY_BOUND = 0.3


def _record_realtime_loop(ros, tmp_path, duration, controller, plant_arguments=()):
    """Run the realtime loop for ``duration`` s of simulation time; return the log."""
    params = config_file(3)
    output = tmp_path / 'recording.mcap'
    diagnostics = ros.record(DiagnosticArray, DIAGNOSTICS_TOPIC, 50)
    recorder = ros.start('recorder', ['--ros-args', '-p', f'output:={output}'])
    controller(params)
    ros.start('plant', ['--ros-args', '--params-file', params, '-p', 'mode:=realtime',
                        '-p', f'duration:={float(duration)!r}', '-p', 'start_paused:=true',
                        '-p', 'min_subscribers:=2', *plant_arguments])
    ros.wait_until(lambda: 'recorder' in {
        info.node_name for info in ros.node.get_publishers_info_by_topic(DIAGNOSTICS_TOPIC)},
        30.0, 'the recorder ready (its /diagnostics publisher)')
    ros.wait_for_graph(STATE_TOPIC, publishers=1, subscribers=2)
    assert ros.call(SetBool, '/plant/pause', SetBool.Request(data=False)).success
    ros.wait_until(lambda: any(status[1] == 'finished'
                               for status in diagnostics_of(diagnostics, PLANT_STATUS)),
                   duration + 30.0, 'the plant finished')
    recorder.interrupt()
    assert recorder.stop(30.0) == 0, recorder.log()
    return read_log(str(output)), str(output)


@pytest.fixture
def busy_process():
    """Run a plain Python busy loop beside the test, stopped at its end."""
    process = subprocess.Popen([sys.executable, '-c', 'while True: pass'])
    try:
        yield process
    finally:
        process.kill()
        process.wait()


def _fifo_allowed() -> bool:
    """Return whether this process may use SCHED_FIFO (root or CAP_SYS_NICE), asked in a child."""
    probe = ('import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))')
    return subprocess.run([sys.executable, '-c', probe], capture_output=True).returncode == 0


@pytest.mark.parametrize('priority', [
    0,
    pytest.param(80, marks=pytest.mark.skipif(
        not _fifo_allowed(), reason='SCHED_FIFO not allowed here (needs root or CAP_SYS_NICE)')),
], ids=['normal-scheduling', 'realtime-priority'])
def test_beside_a_busy_process_the_loop_acts_on_fresh_feedback(ros, tmp_path, busy_process,
                                                               priority):
    log, _ = _record_realtime_loop(
        ros, tmp_path, 3.0,
        lambda params: ros.start('controller', [
            '--ros-args', '--params-file', params, '-p', f'realtime_priority:={priority}']),
        ('-p', f'realtime_priority:={priority}'))
    applied, commands = log.applied, log.commands
    states = log.states
    # One decision per tick, each recorded.
    assert applied.stamp_ns.tolist() == states.stamp_ns[:-1].tolist()
    # The controller answers the newest state: its answers go forward only.
    order = np.argsort(commands.log_time_ns, kind='stable')
    assert np.all(np.diff(commands.stamp_ns[order]) > 0)
    # The plant holds commands in order too, fresh ones only within max_command_delay.
    fresh = applied.code == APPLIED_FRESH
    stale = applied.code == APPLIED_STALE
    assert not np.any(applied.code == APPLIED_NONE), 'the loop started before an answer'
    answered = applied.stamp_ns - np.round(applied.delay_s * 1e9).astype(np.int64)
    assert np.all(np.diff(answered) >= 0)
    assert np.all(applied.delay_s[fresh] <= MAX_COMMAND_DELAY + 1e-12)
    assert np.all(applied.delay_s[stale] > MAX_COMMAND_DELAY)
    assert np.all(applied.f[stale] == 0.0)
    # A fresh tick holds exactly the command answering the state it names.
    force_of = dict(zip(commands.stamp_ns.tolist(), commands.f.tolist()))
    assert all(force_of[stamp] == force
               for stamp, force in zip(answered[fresh].tolist(), applied.f[fresh].tolist()))
    # Stale ticks are counted by the plant (its last report may precede the last ticks).
    values = diagnostics_of_log(log)
    assert int(values['stale_commands']) <= int(np.count_nonzero(stale))
    # Bounded: no backlog builds up, in the last second as in the first.
    assert np.nanmax(applied.delay_s) < DELAY_BOUND, np.nanmax(applied.delay_s)
    last = applied.t >= applied.t[-1] - 1.0
    assert np.nanpercentile(applied.delay_s[last], 99) < DELAY_BOUND
    if priority:
        # Beside the busy process it still closes the loop on fresh feedback (normal
        # scheduling shares the cores with it: a third of the ticks fresh was seen).
        assert np.count_nonzero(fresh) >= 0.5 * fresh.size
    analysis = analyze(log)
    loop = analysis.to_json()['loop']
    assert loop['source'] == '/plant/applied'
    assert loop['fresh_ticks'] == int(np.count_nonzero(fresh))
    assert analysis.violation_count == 0


def diagnostics_of_log(log):
    """Return the plant's last diagnostics values in the log, read with mcap_ros2."""
    from mcap_ros2.reader import read_ros2_messages
    values = {}
    for message in read_ros2_messages(log.path, topics=[DIAGNOSTICS_TOPIC]):
        for status in message.ros_msg.status:
            if status.name == PLANT_STATUS:
                values = {item.key: item.value for item in status.values}
    return values


@pytest.mark.parametrize('delay, plant_arguments, applied_code', [
    # Answers 100 ms late, let through: the hold's work outgrows what the dampers take out.
    (0.1, ('-p', 'max_command_delay:=0.2'), APPLIED_FRESH),
    # Answers 50 ms late, refused as stale: the loop runs open, f = 0 held.
    (0.05, (), APPLIED_STALE),
], ids=['late-applied', 'late-refused'])
def test_a_late_controller_makes_a_degraded_loop(ros, tmp_path, delay, plant_arguments,
                                                 applied_code):
    def late_controller(params):
        ros.start('late-controller', [LATE_CONTROLLER, '--delay', repr(delay), '--ros-args',
                                      '--params-file', params], program=sys.executable)

    log, path = _record_realtime_loop(ros, tmp_path, 3.0, late_controller, plant_arguments)
    analysis = analyze(log)
    loop = analysis.to_json()['loop']
    assert analysis.verdict == 'degraded', analysis.summary()
    assert 'hold_share' in loop['degraded_by'], loop
    assert loop['hold_share'] > 0.25
    codes = log.applied.code[log.applied.t > 0.5]
    assert np.count_nonzero(codes == applied_code) >= 0.9 * codes.size
    assert loop['command_delay_p50_s'] == pytest.approx(delay, abs=0.03)
    assert math.isclose(loop['command_delay_p50_ticks'], loop['command_delay_p50_s'] * RATE)
    # The user's view: the CLI says it and exits 1.
    result = subprocess.run([sys.executable, '-m', 'impact_sim_ros.cli.main', 'analyze', path],
                            capture_output=True, text=True, env=node_environment(),
                            timeout=120)
    assert result.returncode == 1, result.stdout + result.stderr
    assert 'DEGRADED' in result.stdout


@pytest.mark.parametrize('every', [False, True], ids=['newest', 'answer_every_state'])
def test_the_controller_answers_the_newest_state_of_a_backlog(ros, every):
    from geometry_msgs.msg import WrenchStamped
    from impact_sim_ros.contract import COMMAND_TOPIC
    from impact_sim_ros.ros.messages import LOOP_QOS, state_message
    from ros_helpers import commands_of, tick_ns
    from sensor_msgs.msg import JointState

    diagnostics = ros.record(DiagnosticArray, DIAGNOSTICS_TOPIC, 50)
    commands = ros.record(WrenchStamped, COMMAND_TOPIC)
    publisher = ros.node.create_publisher(JointState, STATE_TOPIC, LOOP_QOS)
    controller = ros.start('controller', ['--ros-args', '--params-file', config_file(3),
                                          '-p', f'answer_every_state:={str(every).lower()}'])
    ros.wait_until(lambda: publisher.get_subscription_count() >= 1
                   and commands.publisher_count() >= 1, 20.0, 'the controller matched')
    publisher.publish(state_message(0, (-0.1, 0.0, 0.0, 0.0), 0.0))
    ros.wait_until(lambda: len(commands) >= 1, 10.0, 'the answer to a first state')
    # A backlog: 200 states wait while the controller is stopped (SIGSTOP), as they would for
    # a controller that fell behind.
    controller.process.send_signal(signal.SIGSTOP)
    try:
        for tick in range(1, 201):
            publisher.publish(state_message(tick_ns(tick), (-0.1 + 1e-4 * tick, 0.0, 0.0, 0.0),
                                            0.0))
        ros.spin_for(0.2)
    finally:
        controller.process.send_signal(signal.SIGCONT)
    ros.wait_until(lambda: commands_of(commands)[-1][0] == tick_ns(200), 10.0,
                   'the answer to the newest state')
    ros.spin_for(0.3)
    answered = [stamp for stamp, _, _ in commands_of(commands)]
    values = {}

    def reported():
        nonlocal values
        statuses = diagnostics_of(diagnostics, 'controller: loop')
        values = statuses[-1][2] if statuses else {}
        return values and int(values['commands']) == len(answered)

    ros.wait_until(reported, 5.0, 'the controller reporting its answers')
    if every:
        assert answered == [tick_ns(tick) for tick in range(201)]
        assert int(values['skipped_states']) == 0
    else:
        # The first state, the newest of the backlog, and at most a few the controller took
        # before the stop came into effect.
        assert answered[0] == 0 and answered[-1] == tick_ns(200) and len(answered) <= 5
        assert int(values['skipped_states']) == 201 - len(answered)


def test_a_pause_is_not_silence(ros):
    from ros_helpers import start_closed_loop

    loop = start_closed_loop(ros, config_file(3), mode='realtime', rate_hz=RATE)
    ros.wait_until(lambda: len(loop.commands) >= 300, 20.0, '300 commands')
    assert ros.call(SetBool, '/plant/pause', SetBool.Request(data=True)).success
    ros.spin_for(1.0)  # 20 command_timeouts
    mark = len(loop.plant.log(last=10 ** 7))
    count = len(loop.commands)
    assert ros.call(SetBool, '/plant/pause', SetBool.Request(data=False)).success
    ros.wait_until(lambda: len(loop.commands) >= count + 300, 20.0, '300 commands after it')
    after = loop.plant.log(last=10 ** 7)[mark:]
    assert 'no command for' not in after, after


def test_a_refused_realtime_priority_is_one_warning_and_normal_scheduling(ros):
    # Without CAP_SYS_NICE and CAP_IPC_LOCK (and with the default limits) neither SCHED_FIFO
    # nor locked memory is allowed: the nodes say so once and run as usual.
    setpriv = '/usr/bin/setpriv'
    if not os.access(setpriv, os.X_OK):
        pytest.skip('setpriv (util-linux) is needed to drop the capabilities')
    from ros_helpers import executable, start_closed_loop

    wrappers = {}
    for name in ('plant', 'controller'):
        path = os.path.join(ros.log_dir, f'unprivileged-{name}')
        with open(path, 'w', encoding='utf-8') as script:
            script.write(f'#!/bin/sh\nexec {setpriv} --bounding-set -sys_nice,-ipc_lock '
                         f'{executable(name)} "$@"\n')
        os.chmod(path, 0o755)
        wrappers[name] = path
    loop = start_closed_loop(
        ros, config_file(3), mode='realtime', rate_hz=RATE,
        plant_arguments=['-p', 'realtime_priority:=50'],
        controller_arguments=['-p', 'realtime_priority:=50'], programs=wrappers)
    ros.wait_until(lambda: len(loop.commands) >= 300, 20.0, '300 commands')
    for process in (loop.plant, loop.controller):
        warnings = [line for line in process.log(last=10 ** 7).splitlines()
                    if 'realtime_priority 50' in line]
        assert len(warnings) == 1 and '[WARN]' in warnings[0], warnings
        assert 'SCHED_FIFO' in warnings[0] and 'locking memory' in warnings[0], warnings
        assert os.sched_getscheduler(process.pid) == os.SCHED_OTHER
