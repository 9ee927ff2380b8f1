"""
``impact-sim replay``: a recorded /plant/state stream drives a fresh controller; the errors.

The regression test of the controller: a lockstep case-3 log (``mcap_fixtures``), and the logs
of ``test/data`` recorded by the package (cases 2, 3, 5), are replayed,
/plant/state only, into a controller process started from the installed executable; the
commands it answers with, recorded here, must be those of the log, stamp by stamp and bit for
bit. The tests marked ``ros`` run in the session's isolated DDS domain (conftest.py).
"""

import os
import signal
import struct
import subprocess
import sys

from impact_sim_ros.bag.msgdefs import full_definition
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.cli.main import main
from impact_sim_ros.contract import COMMAND_TOPIC, STATE_TOPIC
from impact_sim_ros.orchestration import replay
from mcap.writer import CompressionType, Writer
from mcap_fixtures import case_run, log_bytes, write_log
import pytest
import ros_helpers

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ERROR_PREFIX = 'impact-sim replay: error: '
DURATION = 1.0
STATES = 1001
# Wall-time bounds [s]: generous, the machine is shared.
REPLAY_TIMEOUT = 60.0


@pytest.fixture(scope='module')
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp('cli_replay')


@pytest.fixture(scope='module')
def case3_log(folder):
    """Write a lockstep case-3 run of 1 s (one contact): states, commands, clock, diagnostics."""
    path = folder / 'case3.mcap'
    write_log(path, case_run(3, DURATION))
    return str(path)


def assert_one_error_line(code, err, *fragments, prefix=ERROR_PREFIX):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(prefix), err
    assert 'Traceback' not in err
    for fragment in fragments:
        assert fragment in lines[0], err


# -- without ROS ---------------------------------------------------------------------------

def test_help(capsys):
    assert main(['replay', '--help']) == 0
    out = capsys.readouterr().out
    for text in ('--topics', '--rate-scale', '--fast', '--wait-for', '--wait-timeout',
                 '--pace-topic', '--window', '/parameter_events', '/rosout', '130'):
        assert text in out, text
    assert main(['--help']) == 0
    assert '    replay ' in capsys.readouterr().out


def test_cli_import_stays_free_of_ros():
    code = ('import sys; from impact_sim_ros.cli.main import build_parser; '
            'build_parser().parse_args(["replay", "x.mcap", "--fast"]); '
            'print(sorted(m for m in ("rclpy", "sensor_msgs") if m in sys.modules))')
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            check=True, cwd=ROOT)
    assert result.stdout.strip() == '[]'


def test_plan_selects_topics_in_log_time_order(case3_log):
    from impact_sim_ros.ros.messages import message_class
    plan = replay.load_plan(case3_log, resolve=message_class)
    # /parameter_events has no message here, and is never replayed by default anyway.
    assert [topic.name for topic in plan.topics] == [
        STATE_TOPIC, '/clock', COMMAND_TOPIC, '/diagnostics']
    assert [topic.count for topic in plan.topics] == [STATES, 101, STATES, 2]
    assert len(plan) == 2 * STATES + 101 + 2
    assert all(b >= a for a, b in zip(plan.log_time[:-1], plan.log_time[1:]))
    assert plan.topics[0].message_type.__name__ == 'JointState'
    only = replay.load_plan(case3_log, [COMMAND_TOPIC, STATE_TOPIC])
    assert only.primary.name == COMMAND_TOPIC
    assert len(only) == 2 * STATES
    # The payloads are the log's bytes: the first state is the fixture's state 0.
    log = read_log(case3_log)
    assert only.topic_index[:2].tolist() == [1, 0]
    first = only.payload(0)
    assert struct.unpack_from('<d', first, 60)[0] == log.states.x1[0]


def test_truncated_log_is_replayed_up_to_the_cut(folder):
    data = log_bytes(case_run(3, DURATION), chunk_size=4096)
    path = folder / 'cut.mcap'
    path.write_bytes(data[:len(data) // 2])
    plan = replay.load_plan(str(path), [STATE_TOPIC])
    assert plan.truncated
    assert 0 < len(plan) < STATES
    assert any('truncated' in warning for warning in plan.warnings)


@pytest.mark.parametrize('make, arguments, fragments', [
    ('text', [], ['not an MCAP file']),
    ('empty', [], ['empty file']),
    ('missing', [], ['no such file']),
    ('directory', [], ['is a directory']),
    ('case3', ['--topics', '/nope'], ['--topics /nope: not in the log', '/plant/state (1001)']),
    ('case3', ['--topics', '/parameter_events'], ['--topics /parameter_events: no messages']),
    ('events_only', [], ['no messages to replay']),
    ('unknown_type', ['--topics', '/odd'], ['--topics /odd: cannot be replayed',
                                            'no_such_package/msg/Odd is not available']),
    ('case3', ['--topics', 'plant/state'], ['--topics', 'not a topic name']),
    ('case3', ['--topics', '/a-b'], ['--topics', 'not a topic name']),
    ('case3', ['--rate-scale', '-1'], ['--rate-scale', '>= 0']),
    ('case3', ['--rate-scale', 'nan'], ['--rate-scale']),
    ('case3', ['--fast', '--rate-scale', '2'], ['not allowed with']),
    ('case3', ['--wait-for', '-1'], ['--wait-for', '>= 0']),
    ('case3', ['--wait-timeout', '0'], ['--wait-timeout', '> 0']),
    ('case3', ['--window', '10'], ['--window needs --pace-topic']),
    ('case3', ['--pace-topic', COMMAND_TOPIC, '--window', '5000'], ['--window 5000']),
    ('case3', ['--pace-topic', COMMAND_TOPIC], ['--pace-topic', 'is replayed too']),
    ('case3', ['--topics', STATE_TOPIC, '--pace-topic', STATE_TOPIC],
     ['--pace-topic', 'is replayed too']),
])
def test_unusable_log_or_option_exits_2_with_one_line(
        make, arguments, fragments, folder, case3_log, capsys):
    path = folder / f'{make}.input'
    if make == 'text':
        path.write_text('not a log\n', encoding='utf-8')
    elif make == 'empty':
        path.write_bytes(b'')
    elif make == 'directory':
        path.mkdir(exist_ok=True)
    elif make == 'case3':
        path = case3_log
    elif make == 'events_only':
        write_log(path, case_run(3, DURATION), topics=['/parameter_events'])
    elif make == 'unknown_type':
        _write_unknown_type_log(path)
    code = main(['replay', str(path), *arguments])
    out, err = capsys.readouterr()
    assert out == ''
    assert_one_error_line(code, err, *fragments)


def test_log_after_topics_is_explained(case3_log, capsys):
    code = main(['replay', '--topics', STATE_TOPIC, case3_log])
    assert_one_error_line(code, capsys.readouterr().err, 'is not a topic name',
                          'give LOG.mcap before --topics')


def _write_unknown_type_log(path):
    with open(path, 'wb') as stream:
        writer = Writer(stream, compression=CompressionType.NONE)
        writer.start(profile='ros2', library='test')
        schema = writer.register_schema('no_such_package/msg/Odd', 'ros2msg', b'int32 a\n')
        channel = writer.register_channel('/odd', 'cdr', schema)
        writer.add_message(channel, log_time=1, publish_time=1,
                           data=b'\x00\x01\x00\x00\x01\x00\x00\x00')
        clock = writer.register_schema('rosgraph_msgs/msg/Clock', 'ros2msg',
                                       full_definition('rosgraph_msgs/msg/Clock').encode())
        writer.add_message(writer.register_channel('/clock', 'cdr', clock), log_time=2,
                           publish_time=2, data=b'\x00\x01\x00\x00' + bytes(8))
        writer.finish()


def test_a_default_topic_of_unknown_type_is_left_out(folder):
    from impact_sim_ros.ros.messages import message_class
    path = folder / 'odd.mcap'
    _write_unknown_type_log(path)
    plan = replay.load_plan(str(path), resolve=message_class)
    assert [topic.name for topic in plan.topics] == ['/clock']
    assert any(warning.startswith('/odd: not replayed:') for warning in plan.warnings)


# -- with ROS ------------------------------------------------------------------------------

def _replay_command(log, *arguments):
    return ['-m', 'impact_sim_ros.cli.main', 'replay', log, *arguments]


def _start_replay(ros, log, *arguments):
    process = ros.start('replay', _replay_command(log, *arguments), program=sys.executable)
    # It ends by itself: the harness must not take its exit for a crash.
    process.expected_running = False
    return process


def _wait_for_exit(ros, process, timeout=REPLAY_TIMEOUT):
    ros.wait_until(lambda: not process.alive(), timeout, f'the end of {process.name}')
    return process.process.returncode


def _start_controller(ros, case=3):
    """Start a fresh controller; return it and the probe's recorder of its commands."""
    from geometry_msgs.msg import WrenchStamped
    from impact_sim_ros.ros.messages import LOOP_QOS
    from rcl_interfaces.srv import GetParameters
    from rclpy.qos import QoSProfile

    # Deeper than the whole run: the probe is spun only while the test waits.
    qos = QoSProfile(history=LOOP_QOS.history, depth=10 * STATES,
                     reliability=LOOP_QOS.reliability, durability=LOOP_QOS.durability)
    commands = ros.record(WrenchStamped, COMMAND_TOPIC, qos)
    # Every replayed state answered: the replay runs ahead of the controller, which would
    # otherwise answer only the newest state waiting.
    controller = ros.start('controller', [
        '--ros-args', '--params-file', ros_helpers.config_file(case),
        '-p', 'answer_every_state:=true'])
    ros.wait_until(lambda: commands.publisher_count() >= 1, 20.0,
                   'the probe matched to the controller on /controller/command')
    ros.wait_for_graph(STATE_TOPIC, subscribers=1)
    # A response from the controller means its command writer has matched the probe's
    # reader, created before the client (see ros_helpers.start_closed_loop).
    ros.call(GetParameters, '/controller/get_parameters', GetParameters.Request(names=['Kp']))
    return controller, commands


def _summary_value(log_text, label):
    for line in log_text.splitlines():
        if line.startswith(label):
            return line[len(label):].strip()
    raise AssertionError(f'no line {label!r} in:\n{log_text}')


@pytest.mark.ros
@pytest.mark.parametrize('mode, arguments', [
    ('fast, paced by the commands', ['--fast', '--pace-topic', COMMAND_TOPIC]),
    ('original timing x 2', ['--rate-scale', '2', '--wait-for', '1']),
])
def test_replayed_states_give_the_logged_commands(mode, arguments, ros, case3_log):
    log = read_log(case3_log)
    assert len(log.states) == STATES and len(log.commands) == STATES
    controller, commands = _start_controller(ros)
    process = _start_replay(ros, case3_log, '--topics', STATE_TOPIC, '--wait-timeout', '30',
                            *arguments)
    code = _wait_for_exit(ros, process)
    assert code == 0, process.describe()
    ros.wait_until(lambda: len(commands) >= STATES, 20.0, f'{STATES} commands ({mode})')
    # Nothing more comes: one command per replayed state.
    ros.spin_for(0.3)
    assert controller.alive(), controller.describe()

    received = ros_helpers.commands_of(commands)
    stamps = [stamp for stamp, _, _ in received]
    assert stamps == log.commands.stamp_ns.tolist(), (
        f'{mode}: {len(stamps)} commands; first differences at '
        f'{[k for k, (a, b) in enumerate(zip(stamps, log.commands.stamp_ns)) if a != b][:5]}')
    forces = [force for _, force, _ in received]
    logged = log.commands.f.tolist()
    for k, (force, expected) in enumerate(zip(forces, logged)):
        assert abs(force - expected) <= 1e-12 * (1.0 + abs(expected)), (k, force, expected)
    # In fact bit for bit: the same law on the same doubles.
    assert [struct.pack('<d', f) for f in forces] == [struct.pack('<d', f) for f in logged]
    assert case_run(3, DURATION).force.tolist() == logged
    # The contact is in the replayed second: the impact term was exercised.
    assert (log.states.fw != 0.0).sum() > 50

    text = process.log()
    assert _summary_value(text, 'replayed:') == f'{STATE_TOPIC} {STATES}'
    wall = float(_summary_value(text, 'wall time:').split()[0])
    if '--rate-scale' in arguments:
        # The states span 1 s of log time; at twice the speed that is 0.5 s of wall time.
        assert wall >= 0.95 * DURATION / 2.0, text
    else:
        paced = _summary_value(text, 'paced by:')
        assert paced.startswith(f'{COMMAND_TOPIC} (geometry_msgs/msg/WrenchStamped), '), text
        # The first answers may miss the replay's reader: the controller's command writer can
        # match it a moment after the replay's reader matched the writer (DDS discovery runs
        # both ways); the probe above got every command.
        answers = int(paced.split(', ')[1].split()[0])
        assert STATES - 50 <= answers <= STATES, text


@pytest.mark.ros
@pytest.mark.parametrize('case', [2, 3, 5])
def test_recorded_log_replayed_into_a_fresh_controller(case, ros):
    # The logs of test/data, recorded by the package's own nodes (test_recorded_logs.py).
    path = os.path.join(ROOT, 'test', 'data', f'case{case}-lockstep.mcap')
    log = read_log(path)
    controller, commands = _start_controller(ros, case)
    # Twice the log's speed, not as fast as possible: the pacing follows the replayer's own
    # reception of the commands, and the controller's writer keeps the last 1000 for the
    # probe. At 6,500 a second a probe starved for 0.15 s (CI, a loaded machine) lost some.
    process = _start_replay(ros, path, '--topics', STATE_TOPIC, '--wait-timeout', '30',
                            '--rate-scale', '2', '--wait-for', '1',
                            '--pace-topic', COMMAND_TOPIC)
    assert _wait_for_exit(ros, process) == 0, process.describe()
    ros.wait_until(lambda: len(commands) >= len(log.states), 20.0,
                   lambda: f'{len(log.states)} commands (have {len(commands)})')
    received = ros_helpers.commands_of(commands)
    # One per replayed state; the recording may lack the answer to the last state.
    assert [stamp for stamp, _, _ in received] == log.states.stamp_ns.tolist()
    recorded = log.commands
    replayed = [struct.pack('<d', force) for _, force, _ in received[:len(recorded)]]
    assert replayed == [struct.pack('<d', force) for force in recorded.f.tolist()], (
        f'case {case}: the fresh controller answers differently from the recorded one')
    assert controller.alive(), controller.describe()


@pytest.mark.ros
def test_wait_timeout_exits_1(ros, case3_log):
    # Nobody subscribes to /clock in this domain.
    process = _start_replay(ros, case3_log, '--topics', '/clock', '--fast', '--wait-timeout',
                            '1')
    code = _wait_for_exit(ros, process)
    assert code == 1, process.describe()
    last = process.log().strip().splitlines()[-1]
    assert last.startswith(ERROR_PREFIX + 'not ready after 1 s (--wait-timeout), waiting for: '
                                          '1 subscriber(s) on /clock (have 0)'), last
    assert last.endswith('(0 of 101 messages published)'), last


@pytest.mark.ros
def test_ctrl_c_stops_cleanly(ros, case3_log):
    # 1 s of log at a tenth of the speed: 10 s, interrupted after the start.
    process = _start_replay(ros, case3_log, '--topics', STATE_TOPIC, '--rate-scale', '0.1')
    # The first progress line comes 1 s after the start (stderr is no terminal here).
    ros.wait_until(lambda: 'progress:' in process.log() or not process.alive(), 30.0,
                   'the replay to show its progress')
    process.process.send_signal(signal.SIGINT)
    code = _wait_for_exit(ros, process, timeout=10.0)
    assert code == 130, process.describe()
    last = process.log().strip().splitlines()[-1]
    assert last.startswith('impact-sim replay: interrupted by SIGINT after '), last
    sent = int(last.split(' after ')[1].split()[0])
    assert 0 < sent < STATES, last
    assert 'Traceback' not in process.log()
