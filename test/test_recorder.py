"""
The recorder: its MCAP layout (no ROS), and the node with real processes over isolated DDS.

The ``ros`` tests start the recorder before the plant and the controller, wait until it is
ready (its /diagnostics publisher exists once it has stored the start parameters), start the
loop, and compare what it wrote with what the test's probe received: a clean stop (SIGINT,
SIGTERM) keeps every message up to the signal, SIGKILL loses at most the last chunks.
"""

import json
import os
import signal
import subprocess
import sys
import time

from impact_sim_ros.bag.msgdefs import full_definition
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.bag.writer import LIBRARY, McapRecording, qos_profile, qos_yaml, stamped
from impact_sim_ros.contract import APPLIED_TOPIC, COUNTS_METADATA
from impact_sim_ros.model.control import control_force
from impact_sim_ros.model.scenario import preset
from mcap.exceptions import McapError
from mcap.reader import make_reader
import mcap_fixtures as fixtures
import numpy as np
import pytest
import ros_helpers
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOPICS = ('/plant/state', '/controller/command', '/clock', '/diagnostics', '/parameter_events')
# What the recorder records of a running loop: the plant's applied force too.
LOOP_TOPICS = TOPICS + (APPLIED_TOPIC,)
# What a SIGKILL may lose beyond one chunk, in reception time [s]: a flush check (0.05 s) and a
# poll period (0.01 s) late, the write of the chunk before, and the recorder's and the probe's
# DDS threads stamping the same state apart, on a loaded machine.
SIGKILL_SLACK = 0.25
# The wall-clock budget of a run of `impact-sim run` [s].
RUN_TIMEOUT = 90.0


def _summary(path):
    """Return the file's summary section; None if it has none (no footer: not finished)."""
    with open(path, 'rb') as stream:
        try:
            return make_reader(stream).get_summary()
        except McapError:
            return None


def _metadata(path):
    with open(path, 'rb') as stream:
        return {record.name: record.metadata for record in make_reader(stream).iter_metadata()}


def _check_bag(folder, path, counts):
    """Open the recording as rosbags and mcap_ros2 do, decoding every message."""
    from pathlib import Path

    from mcap_ros2.reader import read_ros2_messages
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader

    with Reader(Path(folder)) as bag:
        assert {connection.topic: connection.msgcount for connection in bag.connections
                if connection.msgcount} == {topic: n for topic, n in counts.items() if n}
    decoded = {}
    with AnyReader([Path(folder)]) as reader:
        for connection, _, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)
            decoded[connection.topic] = decoded.get(connection.topic, 0) + 1
    assert decoded == {topic: n for topic, n in counts.items() if n}
    decoded = {}
    for message in read_ros2_messages(path):
        assert message.ros_msg is not None
        decoded[message.channel.topic] = decoded.get(message.channel.topic, 0) + 1
    assert decoded == {topic: n for topic, n in counts.items() if n}


# -- the file, without ROS ------------------------------------------------------------------

def test_qos_yaml_as_rosbag2_writes_it():
    assert qos_yaml([qos_profile('keep_last', 1000)]) == fixtures.QOS_YAML.rstrip('\n')
    assert qos_yaml([]) == '[]'
    profiles = [qos_profile(), qos_profile(reliability='best_effort', deadline_ns=1_500_000_000)]
    two = yaml.safe_load(qos_yaml(profiles))
    assert two[0]['history'] == 'unknown' and two[0]['depth'] == 0
    assert two[1]['reliability'] == 'best_effort'
    assert two[1]['deadline'] == {'sec': 1, 'nsec': 500_000_000}


def test_publish_time_is_the_stamp_of_stamped_types():
    for type_name, expected in (('sensor_msgs/msg/JointState', True),
                                ('geometry_msgs/msg/WrenchStamped', True),
                                ('diagnostic_msgs/msg/DiagnosticArray', True),
                                ('rosgraph_msgs/msg/Clock', True),
                                ('rcl_interfaces/msg/ParameterEvent', False),
                                ('std_msgs/msg/String', False)):
        assert stamped(type_name, full_definition(type_name)) == expected, type_name


def _write(path, run, chunk_ticks, finish=True):
    """Record ``run`` as the node does: batches of ``chunk_ticks`` ticks, each flushed."""
    recording = McapRecording(str(path))
    for key, topic in enumerate(TOPICS):
        recording.add_topic(key, topic, fixtures.TOPICS[topic], [qos_profile('keep_last', 10)])
    recording.add_metadata('impact_sim_ros.parameters',
                           fixtures.parameters_metadata(run.scenario, run.rate))
    encode = fixtures.encoders()
    states = fixtures.state_payloads(run)
    commands = fixtures.command_payloads(run)
    batch = []
    for k in range(len(run)):
        wall = fixtures.WALL_START_NS + int(run.stamp_ns[k])
        clock = bytes(encode[fixtures.CLOCK_TYPE]({'clock': fixtures._stamp(run.stamp_ns[k])}))
        batch += [(2, wall + 1000, clock), (0, wall + 2000, states[k].tobytes()),
                  (1, wall + 5000, commands[k].tobytes())]
        if k == 100:
            event = fixtures.parameter_event(wall, '/controller', 'Kv', 3.0)
            batch.append((4, wall + 3000, bytes(encode[fixtures.PARAMETER_EVENT_TYPE](event))))
        if k % chunk_ticks == chunk_ticks - 1:
            recording.write(batch)
            recording.flush()
            batch = []
    recording.write(batch)
    if finish:
        recording.close(metadata_yaml=True)
    else:
        recording.abort()
    return recording


def test_file_round_trip(tmp_path):
    run = fixtures.case_run(3, 1.0)
    path = tmp_path / 'recording.mcap'
    recording = _write(path, run, chunk_ticks=300)
    assert recording.chunks == 4
    log = read_log(str(path))
    assert log.profile == 'ros2' and log.library == LIBRARY
    assert not log.truncated and log.warnings == []
    np.testing.assert_array_equal(log.states.stamp_ns, run.stamp_ns)
    np.testing.assert_array_equal(log.states.x1, run.x1)
    np.testing.assert_array_equal(log.commands.f, run.force)
    assert log.parameters.initial['plant.mode'] == 'lockstep'
    assert [(change.node, change.name) for change in log.parameters.changes] == [
        ('/controller', 'Kv')]
    counts = {'/plant/state': 1001, '/controller/command': 1001, '/clock': 1001,
              '/diagnostics': 0, '/parameter_events': 1}
    assert {topic: log.counts.get(topic, 0) for topic in TOPICS} == counts

    summary = _summary(path)
    assert summary is not None and summary.statistics.chunk_count == 4
    for schema in summary.schemas.values():
        assert schema.encoding == 'ros2msg'
        assert schema.data.decode() == full_definition(schema.name)
    for channel in summary.channels.values():
        assert channel.message_encoding == 'cdr'
        assert yaml.safe_load(channel.metadata['offered_qos_profiles'])[0]['depth'] == 10
    with open(path, 'rb') as stream:
        times = {message.channel_id: (message.log_time, message.publish_time)
                 for _, _, message in make_reader(stream).iter_messages()}
    # Publish time: the stamp of a JointState (the last one: 1 s), the log time of an event.
    assert times[1] == (fixtures.WALL_START_NS + 1_000_002_000, 1_000_000_000)
    assert times[5][0] == times[5][1]
    records = _metadata(path)
    assert records[COUNTS_METADATA] == {topic: str(n) for topic, n in counts.items()}
    bag = yaml.safe_load(records['rosbag2']['serialized_metadata'])
    assert bag['version'] == 9 and bag['storage_identifier'] == 'mcap'
    assert bag['message_count'] == sum(counts.values())
    assert bag['relative_file_paths'] == ['recording.mcap']
    assert {entry['topic_metadata']['name']: entry['message_count']
            for entry in bag['topics_with_message_count']} == counts
    with open(tmp_path / 'metadata.yaml', encoding='utf-8') as stream:
        assert yaml.safe_load(stream) == {'rosbag2_bagfile_information': bag}
    _check_bag(tmp_path, str(path), counts)


def test_a_crash_keeps_the_flushed_chunks(tmp_path):
    run = fixtures.case_run(3, 1.0)
    path = tmp_path / 'killed.mcap'
    _write(path, run, chunk_ticks=400, finish=False)
    assert _summary(path) is None
    log = read_log(str(path))
    # Chunks of ticks 0..399 and 400..799 were flushed; the batch of 800..1000 was not.
    np.testing.assert_array_equal(log.states.stamp_ns, run.stamp_ns[:800])
    assert log.parameters.initial['controller.Kp'] == preset(3).gains.Kp


def test_an_existing_file_is_never_overwritten(tmp_path):
    path = tmp_path / 'recording.mcap'
    path.write_bytes(b'precious')
    with pytest.raises(FileExistsError):
        McapRecording(str(path))
    assert path.read_bytes() == b'precious'


# -- the node -------------------------------------------------------------------------------

def _recorder_args(output, *extra):
    return ['--ros-args', '-p', f'output:={output}', *extra]


def test_unwritable_output_is_one_line(tmp_path):
    blocker = tmp_path / 'file'
    blocker.write_text('not a folder', encoding='utf-8')
    existing = tmp_path / 'old.mcap'
    existing.write_bytes(b'old')
    for output, fragment in ((blocker / 'recording.mcap', 'is not a directory'),
                             (existing, 'exists already'), (tmp_path, 'is a directory')):
        result = subprocess.run(
            [ros_helpers.executable('recorder'), *_recorder_args(output)],
            env=ros_helpers.node_environment(), capture_output=True, text=True, timeout=30)
        assert result.returncode == 1, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith('recorder: error: output '), result.stderr
        assert fragment in lines[0], result.stderr
    assert existing.read_bytes() == b'old'


def _start_recorded_loop(ros, folder, mode, *recorder_extra):
    """Start recorder, controller and plant (paused); wait until all are ready; resume."""
    from geometry_msgs.msg import WrenchStamped
    from rcl_interfaces.srv import GetParameters
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_srvs.srv import SetBool

    output = folder / 'recording.mcap'
    recorder = ros.start('recorder', _recorder_args(output, *recorder_extra))
    states = ros.record(JointState, '/plant/state')
    commands = ros.record(WrenchStamped, '/controller/command')
    clock = ros.record(Clock, '/clock')
    params = ros_helpers.config_file(3)
    controller = ros.start('controller', ['--ros-args', '--params-file', params])
    plant = ros.start('plant', ['--ros-args', '--params-file', params, '-p', f'mode:={mode}',
                                '-p', 'start_paused:=true', '-p', 'min_subscribers:=3'])
    ros.wait_until(lambda: 'recorder' in {
        info.node_name for info in ros.node.get_publishers_info_by_topic('/diagnostics')},
        30.0, 'the recorder ready (its /diagnostics publisher)')
    ros.wait_until(lambda: states.publisher_count() and commands.publisher_count()
                   and clock.publisher_count(), 20.0, 'the probe matched')
    ros.wait_for_graph('/plant/state', publishers=1, subscribers=3)
    # As ros_helpers.start_closed_loop: the controller's command writer has matched the probe.
    ros.call(GetParameters, '/controller/get_parameters', GetParameters.Request(names=['Kp']))
    assert ros.call(SetBool, '/plant/pause', SetBool.Request(data=False)).success
    return recorder, plant, controller, states, commands, clock, output


def _stamps(recorder_of_probe):
    return [ros_helpers.stamp_ns(entry.message) for entry in recorder_of_probe.messages]


def _clock_stamps(path):
    from mcap_ros2.reader import read_ros2_messages
    return [message.ros_msg.clock.sec * 10 ** 9 + message.ros_msg.clock.nanosec
            for message in read_ros2_messages(path, topics=['/clock'])]


@pytest.mark.ros
@pytest.mark.parametrize('stop_signal', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_a_signal_finishes_the_file_with_every_message(ros, tmp_path, stop_signal):
    recorder, plant, controller, states, commands, clock, output = _start_recorded_loop(
        ros, tmp_path, 'realtime')
    # Realtime ticks from the start: on a loaded machine the controller may match the plant
    # only later, so wait for the commands too.
    ros.wait_until(lambda: len(states) >= 1500 and len(commands) >= 1500, 30.0,
                   '1.5 s of states and commands')
    signalled_ns = time.time_ns()
    recorder.expected_running = False
    recorder.process.send_signal(stop_signal)
    ros.wait_until(lambda: recorder.process.poll() is not None, 15.0, 'the recorder to stop')
    assert recorder.process.returncode == 0, recorder.log()
    assert _summary(output) is not None
    log = read_log(str(output))
    assert not log.truncated and log.warnings == [], log.warnings
    ros.wait_until(lambda: len(states) >= len(log.states) and len(commands) >= len(log.commands)
                   and len(clock) >= log.counts['/clock'], 10.0, 'the probe to catch up')
    # Every message up to the stop, none lost on the way, and one received after the signal
    # (so every earlier one was taken). The realtime plant publishes every tick.
    states_recorded = log.states.stamp_ns.tolist()
    assert states_recorded == _gapless(states_recorded[-1])
    for topic, received in (('/plant/state', _stamps(states)),
                            ('/controller/command', _stamps(commands))):
        samples = log.states if topic == '/plant/state' else log.commands
        recorded = samples.stamp_ns.tolist()
        assert log.counts[topic] == len(recorded) > 1500
        _assert_holds_what_the_probe_got(recorded, received, topic)
        assert samples.log_time_ns[-1] > signalled_ns, topic
    clocks = _clock_stamps(str(output))
    assert clocks == _gapless(clocks[-1]) and len(clocks) > 1500
    _assert_holds_what_the_probe_got(clocks, _stamps_clock(clock), '/clock')
    counts = _metadata(output)[COUNTS_METADATA]
    assert {topic: int(counts[topic]) for topic in LOOP_TOPICS} == {
        topic: log.counts.get(topic, 0) for topic in LOOP_TOPICS}
    assert 'wrote ' in recorder.log() and f'/plant/state {len(log.states)}' in recorder.log()
    _check_bag(tmp_path, str(output), {topic: log.counts.get(topic, 0) for topic in LOOP_TOPICS})
    # The start parameters, from the nodes' parameter services.
    initial = log.parameters.initial
    assert initial['plant.mode'] == 'realtime' and initial['plant.rate_hz'] == 1000.0
    assert initial['controller.Kp'] == preset(3).gains.Kp


def _gapless(last_stamp_ns: int, period_ns: int = 1_000_000):
    return list(range(0, last_stamp_ns + 1, period_ns))


def _assert_holds_what_the_probe_got(recorded, received, topic):
    """
    Check that ``recorded`` is ordered, unique and has every stamp the probe received.

    Up to its end; not simply equal to the probe's: on a loaded machine the probe, a Python
    subscription beside the test's waits, may itself miss messages that the recorder has.
    """
    assert recorded == sorted(set(recorded)), topic
    missing = sorted({stamp for stamp in received if stamp <= recorded[-1]} - set(recorded))
    assert not missing, f'{topic}: {len(missing)} received by the probe but not recorded, ' \
                        f'the first at {missing[0]} ns'


def _stamps_clock(clock):
    return [entry.message.clock.sec * 10 ** 9 + entry.message.clock.nanosec
            for entry in clock.messages]


@pytest.mark.ros
def test_sigkill_loses_at_most_the_last_chunk(ros, tmp_path):
    from std_srvs.srv import SetBool

    chunk_duration = 2.0
    rate = 1000.0
    recorder, plant, controller, states, commands, clock, output = _start_recorded_loop(
        ros, tmp_path, 'realtime', '-p', f'chunk_duration:={chunk_duration!r}')
    ros.wait_until(lambda: len(states) >= 3500, 30.0, '3.5 s of states')
    # Paused, the plant has published exactly the states up to its tick: the figure to hold
    # the recording against, however far behind the probe is.
    response = ros.call(SetBool, '/plant/pause', SetBool.Request(data=True))
    published = int(response.message.rsplit('tick ', 1)[1].rstrip(')')) + 1
    recorder.expected_running = False
    killed_ns = time.time_ns()
    recorder.process.kill()
    recorder.process.wait(10.0)
    log = read_log(str(output))
    assert log.truncated
    recorded = log.states.stamp_ns.tolist()
    # What the file keeps is the run from its start, without a gap.
    assert recorded == _gapless(recorded[-1])
    _assert_holds_what_the_probe_got(recorded, _stamps(states), '/plant/state')
    ros.wait_until(lambda: len(states) >= published, 30.0, 'every state at the probe')
    lost = [entry.received_ns for entry in states.messages
            if ros_helpers.stamp_ns(entry.message) > recorded[-1]]
    assert len(lost) == published - len(recorded)
    # The chunk is cut by reception time, not by count: a realtime plant that fell behind
    # catches up faster than its rate, so a chunk may hold more than chunk_duration * rate.
    span = (killed_ns - min(lost, default=killed_ns)) * 1e-9
    print(f'SIGKILL after {published} states: {len(recorded)} recorded, {len(lost)} lost, '
          f'received over the last {span:.3f} s (chunk_duration {chunk_duration} s at '
          f'{rate:g} Hz)')
    # At most one chunk: the batch being collected, which goes to the writer once its oldest
    # message is chunk_duration old, plus what came while the one before was being written.
    assert span <= chunk_duration + SIGKILL_SLACK, (span, len(lost))
    assert log.parameters.initial['plant.mode'] == 'realtime'
    # The analysis of what is left: the complete chunks, with a warning, never exit code 2.
    result = subprocess.run(
        [sys.executable, '-m', 'impact_sim_ros.cli.main', 'analyze', str(output)],
        capture_output=True, text=True, env=ros_helpers.node_environment(), timeout=60)
    assert result.returncode in (0, 1), result.stderr
    assert 'warning: the file ends at byte' in result.stderr, result.stderr
    assert f'{len(recorded)} states' in result.stdout, result.stdout


@pytest.mark.ros
def test_impact_sim_run_records_and_analyses(tmp_path):
    out = tmp_path / 'run'
    env = dict(ros_helpers.node_environment())
    result = subprocess.run(
        [sys.executable, '-m', 'impact_sim_ros.cli.main', 'run', '--case', '3', '--mode',
         'lockstep', '--duration', '1', '--out', str(out)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=RUN_TIMEOUT)
    assert result.returncode == 0, result.stderr
    path = out / 'recording.mcap'
    log = read_log(str(path))
    assert not log.truncated and log.warnings == [], log.warnings
    # Every state once, 0 .. 1 s, exactly as the verb received them (states.csv).
    expected = [ros_helpers.tick_ns(k) for k in range(1001)]
    assert log.states.stamp_ns.tolist() == expected
    assert log.counts['/plant/state'] == 1001 and log.counts['/clock'] == 1001
    csv = np.loadtxt(out / 'states.csv', delimiter=',', skiprows=1)
    np.testing.assert_array_equal(csv[:, 1], log.states.x1)
    np.testing.assert_array_equal(csv[:, 5], log.states.fw)
    # One command per state (the controller answers the last one too), by the control law.
    gains = preset(3).gains
    # (The controller may be stopped before it answers the last state.)
    assert log.commands.stamp_ns.tolist() in (expected, expected[:-1])
    law = [control_force(x1, v1, fw, gains) for x1, v1, fw in zip(
        log.states.x1, log.states.v1, log.states.fw)][:len(log.commands)]
    np.testing.assert_allclose(log.commands.f, law, rtol=1e-12, atol=0.0)
    assert log.counts['/diagnostics'] >= 1
    initial = log.parameters.initial
    assert initial['plant.mode'] == 'lockstep' and initial['plant.rate_hz'] == 1000.0
    assert initial['controller.Kv'] == gains.Kv
    assert _summary(path) is not None
    _check_bag(out, str(path), {topic: log.counts.get(topic, 0) for topic in LOOP_TOPICS})
    # The analysis: printed, and written beside the log.
    assert 'verdict:        V decreases' in result.stdout, result.stdout
    with open(out / 'analysis.json', encoding='utf-8') as stream:
        assert json.load(stream)['verdict'] == 'decrease'
    assert (out / 'analysis.png').stat().st_size > 0
    for name in ('recording.mcap', 'analysis.json', 'analysis.png', 'states.csv'):
        assert f'wrote:          {out / name}' in result.stdout
    assert 'recorder' in result.stderr and 'started:' in result.stderr
