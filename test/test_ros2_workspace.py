"""
The README's workspace instructions, typed as a ROS user would, with the real ROS 2 tools.

``colcon build`` into a temporary workspace (conftest's ``workspace``), then a shell that has
sourced the tools' setup and ``install/setup.bash`` (``ros2_env``); the nodes are started by
``ros2 run impact_sim_ros ...`` with the presets found through ``ros2 pkg prefix``, and stopped
as Ctrl-C in a terminal would: SIGINT to the process group of ``ros2 run``. Skipped without
``ros2`` on PATH.
"""

import os
import re
import shutil

import pytest
from ros_helpers import (
    check_lockstep_run, commands_of, diagnostics_of, PACKAGE, package_prefix, ROS2_MISSING,
    ros2_run, run_lockstep, start_closed_loop, states_of)
import yaml

pytestmark = [pytest.mark.ros, pytest.mark.skipif(shutil.which('ros2') is None,
                                                  reason=ROS2_MISSING)]
SPIN = ('--no-daemon', '--spin-time', '3')
NODES = ('plant', 'controller')
DURATION = 0.3
TIMEOUT = 60.0
# What a node's output must not hold once it ran and stopped cleanly.
TROUBLE = re.compile(r'Traceback|\[ERROR\]|\berror\b|Exception', re.IGNORECASE)


def _ros2(ros, env, *arguments, timeout=TIMEOUT):
    return ros.run([shutil.which('ros2', path=env['PATH']), *arguments], env, timeout)


def _preset(ros, env, workspace, case=3):
    """Return the preset's path as a user finds it: ``$(ros2 pkg prefix impact_sim_ros)/...``."""
    result = _ros2(ros, env, 'pkg', 'prefix', PACKAGE)
    assert result.returncode == 0, result.stderr
    prefix = result.stdout.strip()
    assert prefix == package_prefix(workspace), result.stdout
    path = os.path.join(prefix, 'share', PACKAGE, 'config', f'case{case}.yaml')
    assert os.path.isfile(path), path
    return path


def _ros2_run_loop(env):
    return {'programs': {name: ros2_run(name, env) for name in ('plant', 'controller')},
            'env': env, 'new_session': True, 'timeout': TIMEOUT}


def _stop_cleanly(ros):
    """SIGINT to every ``ros2 run`` group; each exits 0 with no error in its output."""
    codes = ros.stop_all()
    for process in ros.processes:
        assert codes[process.name] == 0, process.describe()
        assert not TROUBLE.search(process.log(100_000)), process.describe()


def _recorder_ready(ros):
    return 'recorder' in {info.node_name
                          for info in ros.node.get_publishers_info_by_topic('/diagnostics')}


def _recorded_states(diagnostics):
    counts = [int(values['count /plant/state'])
              for _, _, values in diagnostics_of(diagnostics, 'recorder: loop')]
    return max(counts, default=0)


def test_ros2_run_records_a_lockstep_run_that_is_the_offline_simulation(
        ros, workspace, ros2_env, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from impact_sim_ros.bag.reader import read_log

    preset = _preset(ros, ros2_env, workspace)
    output = tmp_path / 'recording.mcap'
    diagnostics = ros.record(DiagnosticArray, '/diagnostics', 100)
    recorder = ros.start('recorder', ['--ros-args', '-p', f'output:={output}'],
                         program=ros2_run('recorder', ros2_env), env=ros2_env,
                         new_session=True)
    # The recorder is the third state subscriber, ready once it matched the nodes.
    loop = run_lockstep(ros, preset, DURATION, plant_arguments=['-p', 'min_subscribers:=3'],
                        ready=lambda: _recorder_ready(ros), **_ros2_run_loop(ros2_env))
    states = check_lockstep_run(loop, preset, DURATION)
    ros.wait_until(lambda: _recorded_states(diagnostics) >= len(states), TIMEOUT,
                   f'the recorder counting {len(states)} states in its diagnostics')
    for process in (loop.plant, loop.controller, recorder):
        assert process.argv[:3] == [shutil.which('ros2', path=ros2_env['PATH']), 'run',
                                    PACKAGE]
    _stop_cleanly(ros)

    log = read_log(str(output))
    assert not log.truncated and log.warnings == [], log.warnings
    assert log.states.stamp_ns.tolist() == [state.stamp_ns for state in states]
    for name in ('x1', 'v1', 'x2', 'v2', 'fw'):
        assert getattr(log.states, name).tolist() == [getattr(state, name) for state in states]
    # Every command the probe got, and one for each state.
    recorded = dict(zip(log.commands.stamp_ns.tolist(), log.commands.f.tolist()))
    final = states[-1].stamp_ns
    assert {stamp: recorded[stamp] for stamp in recorded if stamp != final} == _forces(
        loop, final)
    assert len(recorded) == len(states)
    assert log.parameters.initial['plant.mode'] == 'lockstep'
    analyzed = _ros2(ros, ros2_env, 'run', PACKAGE, 'impact-sim', 'analyze', str(output),
                     '--params-file', preset)
    assert analyzed.returncode == 0, analyzed.stdout + analyzed.stderr
    assert 'V decreases' in analyzed.stdout, analyzed.stdout


def _forces(loop, final_ns):
    """Return {stamp: force} of the commands, without the answer to the final state."""
    # The finished plant ignores that answer, and the probe may not have had it yet.
    return {stamp: force for stamp, force, _ in commands_of(loop.commands) if stamp != final_ns}


def _dump(ros, env, path):
    """``ros2 param dump`` the plant and the controller into files; return what they hold."""
    ros2 = shutil.which('ros2', path=env['PATH'])
    results = ros.run_together([[ros2, 'param', 'dump', f'/{node}', *SPIN] for node in NODES],
                               env, TIMEOUT)
    dumps = {}
    for node, result in zip(NODES, results):
        assert result.returncode == 0, result.stdout + result.stderr
        (path / f'{node}.yaml').write_text(result.stdout, encoding='utf-8')
        dumps[node] = yaml.safe_load(result.stdout)
    return dumps


def test_param_dump_fed_back_reproduces_the_run_bit_for_bit(
        ros, workspace, ros2_env, tmp_path):
    preset = _preset(ros, ros2_env, workspace)
    first = run_lockstep(ros, preset, DURATION, **_ros2_run_loop(ros2_env))
    states = check_lockstep_run(first, preset, DURATION)
    (tmp_path / 'first').mkdir()
    dumps = _dump(ros, ros2_env, tmp_path / 'first')
    assert dumps['plant']['/plant']['ros__parameters']['mode'] == 'lockstep'
    assert dumps['plant']['/plant']['ros__parameters']['use_sim_time'] is False
    assert dumps['controller']['/controller']['ros__parameters']['Kp'] == 15.0
    _stop_cleanly(ros)

    # The dumps alone: everything in them is taken at start-up, read-only parameters too.
    second = run_lockstep(ros, preset, DURATION, **_ros2_run_loop(ros2_env), argv={
        node: ['--ros-args', '--params-file', str(tmp_path / 'first' / f'{node}.yaml')]
        for node in NODES})
    assert states_of(second.states) == states
    final = states[-1].stamp_ns
    assert _forces(second, final) == _forces(first, final)
    (tmp_path / 'second').mkdir()
    assert _dump(ros, ros2_env, tmp_path / 'second') == dumps
    _stop_cleanly(ros)


def _echo_once(result):
    assert result.returncode == 0, result.stdout + result.stderr
    return yaml.safe_load(result.stdout.split('\n---')[0])


def test_topic_hz_and_echo_of_the_realtime_loop(ros, workspace, ros2_env):
    from impact_sim_ros.model.control import control_force
    from impact_sim_ros.model.dynamics import contact_force
    from impact_sim_ros.model.scenario import load_scenario
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    preset = _preset(ros, ros2_env, workspace)
    scenario = load_scenario(preset)
    # 60 s of states: the probe falls behind while the tools start, and must lose none.
    deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=60_000,
                      reliability=ReliabilityPolicy.RELIABLE)
    states = ros.record(JointState, '/plant/state', deep)
    loop = start_closed_loop(ros, preset, mode='realtime', **_ros2_run_loop(ros2_env))
    ros.wait_until(lambda: len(loop.commands) >= 200, TIMEOUT, 'the realtime loop running')

    ros2 = shutil.which('ros2', path=ros2_env['PATH'])
    echo = [ros2, 'topic', 'echo', '--once', *SPIN]
    state, command, diagnostics = (_echo_once(result) for result in ros.run_together([
        [*echo, '/plant/state'], [*echo, '/controller/command'],
        [*echo, '/diagnostics', '--filter', "m.status[0].name == 'plant: loop'"]],
        ros2_env, TIMEOUT))
    # Alone: its best-effort subscription drops what a starved ros2 process cannot take, and
    # its rate is then its own, not the plant's.
    hz = ros.start('hz', ['topic', 'hz', '/plant/state', '--spin-time', '3'], program=[ros2],
                   env=ros2_env, new_session=True)

    def rates():
        return [float(value) for value in re.findall(r'average rate: ([0-9.]+)', hz.log())]
    ros.wait_until(lambda: len(rates()) >= 3, TIMEOUT, 'three rates from ros2 topic hz')
    hz.stop()
    ros.processes.remove(hz)  # a tool, not a node: its exit code after Ctrl-C is its own
    # The machine is loaded, so only a broad band: the loop's 1000 Hz, not 10x off either way.
    assert 500.0 <= rates()[-1] <= 1100.0, hz.log()

    assert state['header']['frame_id'] == 'world'
    assert state['name'] == ['manipulator', 'wall']
    assert [len(state[field]) for field in ('position', 'velocity', 'effort')] == [2, 2, 2]
    stamp = state['header']['stamp']['sec'] * 10 ** 9 + state['header']['stamp']['nanosec']
    assert stamp % 10 ** 6 == 0 and stamp > 0, stamp  # a tick of 1 kHz
    received = {sample.stamp_ns: sample for sample in states_of(states)}
    sample = received[stamp]
    # The echo prints repr of each double: the values are the probe's, bit for bit.
    assert state['position'] == [sample.x1, sample.x2]
    assert state['velocity'] == [sample.v1, sample.v2]
    assert state['effort'] == [-sample.fw, sample.fw]
    assert abs(sample.fw - contact_force(*sample.x, scenario.plant)) <= 1e-9 * (1 + sample.fw)

    assert command['header']['frame_id'] == 'world'
    stamp = (command['header']['stamp']['sec'] * 10 ** 9
             + command['header']['stamp']['nanosec'])
    received = {sample.stamp_ns: sample for sample in states_of(states)}
    answered = received[stamp]
    wrench = command['wrench']
    assert wrench['force']['x'] == control_force(answered.x1, answered.v1, answered.fw,
                                                 scenario.gains)
    assert [wrench['force']['y'], wrench['force']['z']] == [0.0, 0.0]
    assert list(wrench['torque'].values()) == [0.0, 0.0, 0.0]

    [status] = diagnostics['status']
    assert status['hardware_id'] == 'impact_sim_ros'
    values = {item['key']: item['value'] for item in status['values']}
    assert values['mode'] == 'realtime' and values['rate_hz'] == '1000.0'
    assert values['max_command_delay_s'] == '0.005' and values['failure'] == ''
    assert values['paused'] == 'False' and values['finished'] == 'False'
    # A report window after a late one integrates the missed ticks too (simulation time stays
    # locked to wall time): after a stall of S s it counts S s of ticks more (1132 and 1706
    # seen under load). So only a band that a plant off by a factor of 2 or 10 would leave.
    assert 500.0 <= float(values['achieved_rate_hz']) <= 3000.0, values
    assert int(values['ticks']) > 0 and float(values['sim_time_s']) > 0.0
    _stop_cleanly(ros)
