"""The MCAP log reader and rosbag2's message definitions, on logs written by the tests."""

import os
import re
import struct

from impact_sim_ros.bag import cdr
from impact_sim_ros.bag.msgdefs import DELIMITER, field_dependencies, full_definition
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.bag.scan import scan_log
from impact_sim_ros.contract import (
    APPLIED_FRESH, APPLIED_NONE, APPLIED_STALE, APPLIED_TOPIC, APPLIED_TYPE)
from impact_sim_ros.errors import DefinitionNotFoundError, LogError
from impact_sim_ros.model.scenario import preset
from mcap.records import Schema
from mcap.writer import CompressionType, IndexType
from mcap_fixtures import (
    applied_message, applied_payloads, APPLIED_SIZE, APPLIED_VECTOR, case_run, command_message,
    command_payloads, delayed_run, encoders, lockstep_run, log_bytes, state_message,
    state_payloads, STATE_POSITION, STATE_VELOCITY, write_log, write_other_package_log)
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.reader import read_ros2_messages
import numpy as np
import pytest
from rosbags.typesys.msg import get_types_from_msg

VENV_PREFIX = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), '.venv')
LOG_TYPES = ('sensor_msgs/msg/JointState', 'geometry_msgs/msg/WrenchStamped',
             'rosgraph_msgs/msg/Clock', 'diagnostic_msgs/msg/DiagnosticArray',
             'rcl_interfaces/msg/ParameterEvent', 'geometry_msgs/msg/Vector3Stamped')


def delimited(text):
    return [line[5:] for line in text.split('\n') if line.startswith('MSG: ')]


@pytest.fixture(scope='module')
def run3():
    return case_run(3, 20.0)


@pytest.fixture(scope='module')
def log3(run3, tmp_path_factory):
    path = tmp_path_factory.mktemp('reader') / 'case3.mcap'
    write_log(path, run3)
    return str(path)


# -- msgdefs -----------------------------------------------------------------------------------

def test_joint_state_definition_is_rosbag2s_concatenation():
    text = full_definition('sensor_msgs/msg/JointState')
    share = os.path.join(VENV_PREFIX, 'share')

    def msg(package, name):
        with open(os.path.join(share, package, 'msg', name + '.msg'), 'rb') as stream:
            return stream.read().decode()
    expected = (msg('sensor_msgs', 'JointState') + '\n' + DELIMITER + 'MSG: std_msgs/Header\n'
                + msg('std_msgs', 'Header') + '\n' + DELIMITER + 'MSG: builtin_interfaces/Time\n'
                + msg('builtin_interfaces', 'Time'))
    assert text == expected
    assert DELIMITER == '=' * 80 + '\n'


def test_dependencies_are_depth_first_in_set_order():
    # As rosbag2 writes PoseStamped: Pose (and what it needs) sorts before std_msgs/Header.
    assert delimited(full_definition('geometry_msgs/msg/PoseStamped')) == [
        'geometry_msgs/Pose', 'geometry_msgs/Point', 'geometry_msgs/Quaternion',
        'std_msgs/Header', 'builtin_interfaces/Time']
    assert delimited(full_definition('geometry_msgs/msg/WrenchStamped')) == [
        'geometry_msgs/Wrench', 'geometry_msgs/Vector3', 'std_msgs/Header',
        'builtin_interfaces/Time']
    assert delimited(full_definition(APPLIED_TYPE)) == [
        'geometry_msgs/Vector3', 'std_msgs/Header', 'builtin_interfaces/Time']
    assert delimited(full_definition('rcl_interfaces/msg/ParameterEvent')) == [
        'builtin_interfaces/Time', 'rcl_interfaces/Parameter', 'rcl_interfaces/ParameterValue']


@pytest.mark.parametrize('type_name', LOG_TYPES)
def test_definitions_parse_with_mcap_ros2_and_rosbags(type_name):
    text = full_definition(type_name)
    assert type_name in get_types_from_msg(text, type_name)
    decoder = DecoderFactory().decoder_for(
        'cdr', Schema(id=1, name=type_name, encoding='ros2msg', data=text.encode()))
    assert decoder is not None


def test_decoder_from_the_definition_reads_the_payloads():
    decoder = DecoderFactory().decoder_for('cdr', Schema(
        id=1, name='sensor_msgs/msg/JointState', encoding='ros2msg',
        data=full_definition('sensor_msgs/msg/JointState').encode()))
    payload = encoders()['sensor_msgs/msg/JointState'](
        state_message(1_500_000_000, -0.1, 0.25, 0.0, -0.5, 3.0))
    message = decoder(bytes(payload))
    assert list(message.name) == ['manipulator', 'wall']
    assert list(message.position) == [-0.1, 0.0]
    assert list(message.velocity) == [0.25, -0.5]
    assert list(message.effort) == [-3.0, 3.0]
    assert (message.header.stamp.sec, message.header.stamp.nanosec) == (1, 500_000_000)


def test_search_paths_relative_names_and_errors(tmp_path):
    package = tmp_path / 'demo_msgs' / 'msg'
    package.mkdir(parents=True)
    (package / 'Outer.msg').write_text('# outer\nInner a\nInner[] many\nstd_msgs/Empty e\n'
                                       'int32 X=3\nstring<=5 s\n')
    (package / 'Inner.msg').write_text('float64 v\n')
    (tmp_path / 'std_msgs' / 'msg').mkdir(parents=True)
    (tmp_path / 'std_msgs' / 'msg' / 'Empty.msg').write_text('')
    assert field_dependencies('Inner a\nInner[] many\nstd_msgs/Empty e\n', 'demo_msgs') == [
        'demo_msgs/Inner', 'std_msgs/Empty']
    text = full_definition('demo_msgs/msg/Outer', search_paths=[str(tmp_path)])
    assert text == ('# outer\nInner a\nInner[] many\nstd_msgs/Empty e\nint32 X=3\nstring<=5 s\n'
                    '\n' + DELIMITER + 'MSG: demo_msgs/Inner\nfloat64 v\n'
                    '\n' + DELIMITER + 'MSG: std_msgs/Empty\n')
    with pytest.raises(DefinitionNotFoundError, match='demo_msgs/msg/Missing'):
        full_definition('demo_msgs/msg/Missing', search_paths=[str(tmp_path)])
    with pytest.raises(ValueError, match='pkg/msg/Type'):
        full_definition('not a type')


# -- reading -----------------------------------------------------------------------------------

def test_round_trip_of_every_state_and_command(run3, log3):
    log = read_log(log3)
    assert log.profile == 'ros2'
    assert not log.truncated and log.warnings == []
    states = log.states
    assert len(states) == len(run3)
    np.testing.assert_array_equal(states.stamp_ns, run3.stamp_ns)
    np.testing.assert_array_equal(states.t, run3.stamp_ns / 1e9)
    for name in ('x1', 'v1', 'x2', 'v2', 'fw'):
        np.testing.assert_array_equal(getattr(states, name), getattr(run3, name), err_msg=name)
    np.testing.assert_array_equal(log.commands.stamp_ns, run3.stamp_ns)
    np.testing.assert_array_equal(log.commands.f, run3.force)
    assert log.counts['/plant/state'] == len(run3) == log.counts['/controller/command']
    assert log.counts['/clock'] == (len(run3) + 9) // 10
    assert log.decode['/plant/state'].vectorised == len(run3)
    assert log.parameters.initial['plant.k2'] == 300.0
    assert log.parameters.initial['controller.Kv'] == 3.0
    assert log.parameters.initial['plant.mode'] == 'lockstep'
    assert log.parameters.changes == []
    info = log.rosbag2['serialized_metadata']['rosbag2_bagfile_information']
    assert info['storage_identifier'] == 'mcap'
    assert log.topics['/plant/state'] == 'sensor_msgs/msg/JointState'


def test_vectorised_decode_equals_mcap_ros2(log3):
    log = read_log(log3)
    stamps, log_times, columns, forces = [], [], [], []
    for message in read_ros2_messages(log3, topics=['/plant/state', '/controller/command']):
        stamp = message.ros_msg.header.stamp
        if message.channel.topic == '/plant/state':
            stamps.append(stamp.sec * 1_000_000_000 + stamp.nanosec)
            log_times.append(message.log_time_ns)
            ros = message.ros_msg
            columns.append((ros.position[0], ros.velocity[0], ros.position[1], ros.velocity[1],
                            ros.effort[1]))
        else:
            forces.append(message.ros_msg.wrench.force.x)
    columns = np.array(columns)
    np.testing.assert_array_equal(log.states.stamp_ns, stamps)
    np.testing.assert_array_equal(log.states.log_time_ns, log_times)
    for index, name in enumerate(('x1', 'v1', 'x2', 'v2', 'fw')):
        np.testing.assert_array_equal(getattr(log.states, name), columns[:, index])
    np.testing.assert_array_equal(log.commands.f, forces)


def test_fixture_payloads_are_mcap_ros2_encodings(run3):
    matrix = state_payloads(run3)
    encode = encoders()
    for k in (0, 1, 401, len(run3) - 1):
        expected = encode['sensor_msgs/msg/JointState'](state_message(
            run3.stamp_ns[k], run3.x1[k], run3.v1[k], run3.x2[k], run3.v2[k], run3.fw[k]))
        assert matrix[k].tobytes() == bytes(expected)
    command = encode['geometry_msgs/msg/WrenchStamped'](command_message(7, 1.25))
    assert struct.unpack_from('<d', bytes(command), 28)[0] == 1.25


@pytest.mark.parametrize('options', [
    {'compression': CompressionType.NONE},
    {'compression': CompressionType.LZ4},
    {'index_types': IndexType.NONE},
    {'use_chunking': False},
], ids=['uncompressed', 'lz4', 'no-index', 'unchunked'])
def test_file_layouts(tmp_path, options):
    run = case_run(3, 20.0)
    short = run.copy(**{name: getattr(run, name)[:1500] for name in (
        'stamp_ns', 'x1', 'v1', 'x2', 'v2', 'fw', 'force')})
    path = tmp_path / 'log.mcap'
    write_log(path, short, **options)
    log = read_log(str(path))
    np.testing.assert_array_equal(log.states.v1, short.v1)
    np.testing.assert_array_equal(log.commands.f, short.force)
    assert not log.truncated


def big_endian_state(stamp_ns, x1, v1, x2, v2, fw, frame='world'):
    body = bytearray()

    def align(size):
        body.extend(b'\x00' * ((-len(body)) % size))

    def string(text):
        align(4)
        raw = text.encode() + b'\x00'
        body.extend(struct.pack('>I', len(raw)) + raw)
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    body.extend(struct.pack('>iI', sec, nanosec))
    string(frame)
    align(4)
    body.extend(struct.pack('>I', 2))
    string('manipulator')
    string('wall')
    for pair in ((x1, x2), (v1, v2), (-fw, fw)):
        align(4)
        body.extend(struct.pack('>I', 2))
        align(8)
        body.extend(struct.pack('>2d', *pair))
    return b'\x00\x00\x00\x00' + bytes(body)


def test_odd_messages_are_decoded_one_by_one_or_skipped(tmp_path):
    run = case_run(3, 20.0).copy()
    run = run.copy(**{name: getattr(run, name)[:300] for name in (
        'stamp_ns', 'x1', 'v1', 'x2', 'v2', 'fw', 'force')})
    encode = encoders()['sensor_msgs/msg/JointState']
    half = 500_000
    odd_frame = bytes(encode({**state_message(run.stamp_ns[10] + half, 1.0, 2.0, 3.0, 4.0, 5.0),
                              'header': {'stamp': {'sec': 0, 'nanosec': 10_500_000},
                                         'frame_id': 'odom'}}))
    reversed_names = bytes(encode({**state_message(run.stamp_ns[20] + half, 0, 0, 0, 0, 0),
                                   'name': ['wall', 'manipulator']}))
    three = bytes(encode({**state_message(run.stamp_ns[30] + half, 0, 0, 0, 0, 0),
                          'position': [0.0, 0.0, 0.0]}))
    big = big_endian_state(int(run.stamp_ns[40] + half), 0.5, -0.25, 0.125, 2.0, 7.5)
    garbage = b'\x00\x01\x00\x00' + b'\xff' * 40
    path = tmp_path / 'odd.mcap'
    write_log(path, run, extra_messages=[
        ('/plant/state', 10, odd_frame), ('/plant/state', 20, reversed_names),
        ('/plant/state', 30, three), ('/plant/state', 40, big), ('/plant/state', 50, garbage)])
    log = read_log(str(path))
    states = log.states
    assert len(states) == len(run) + 2
    odd = np.flatnonzero(states.stamp_ns == run.stamp_ns[10] + half)[0]
    assert (states.x1[odd], states.x2[odd], states.v1[odd], states.v2[odd],
            states.fw[odd]) == (1.0, 3.0, 2.0, 4.0, 5.0)
    odd = np.flatnonzero(states.stamp_ns == run.stamp_ns[40] + half)[0]
    assert (states.x1[odd], states.v1[odd], states.x2[odd], states.v2[odd],
            states.fw[odd]) == (0.5, -0.25, 0.125, 2.0, 7.5)
    regular = np.isin(states.stamp_ns, run.stamp_ns)
    np.testing.assert_array_equal(states.x1[regular], run.x1)
    text = ' | '.join(log.warnings)
    assert "name = ['wall', 'manipulator'] must be ['manipulator', 'wall']" in text
    assert '3/2/2 entries' in text
    assert log.decode['/plant/state'].skipped == 3


def short_run(ticks):
    run = case_run(3, 20.0)
    return run.copy(**{name: getattr(run, name)[:ticks] for name in (
        'stamp_ns', 'x1', 'v1', 'x2', 'v2', 'fw', 'force')})


def patched(payload, offset, value):
    data = bytearray(payload)
    data[offset] = value
    return bytes(data)


@pytest.mark.parametrize('block_rows', [None, 7], ids=['default-blocks', 'blocks-of-7'])
def test_a_layout_byte_that_differs_splits_the_group(tmp_path, monkeypatch, block_rows):
    # Payloads of one length are compared as 8-byte words with the value bytes masked out.
    # Each message below differs from the regular ones in one byte outside the values, some
    # in a word shared with values (the sequence lengths at 56 and 76 sit next to doubles):
    # none may be decoded with the regular layout.
    if block_rows is not None:
        monkeypatch.setattr(cdr, '_BLOCK_ROWS', block_rows)
    run = short_run(300)
    regular = state_payloads(run)
    half = 500_000

    def variant(tick, offset, value):
        payload = bytearray(regular[tick].tobytes())
        payload[4:12] = regular[tick, 4:12].tobytes()
        stamp = int(run.stamp_ns[tick] + half)
        payload[4:8] = struct.pack('<i', stamp // 1_000_000_000)
        payload[8:12] = struct.pack('<I', stamp % 1_000_000_000)
        return patched(bytes(payload), offset, value), stamp

    other_frame, frame_stamp = variant(100, 16, ord('W'))  # frame_id 'World'
    padded, padded_stamp = variant(120, 22, 0xAB)  # the padding after frame_id
    wrong_name, _ = variant(140, 48, ord('W'))  # name 'Wall'
    three_positions, _ = variant(160, 56, 3)  # position has 3 entries: CDR for another layout
    three_velocities, _ = variant(180, STATE_VELOCITY - 8, 3)  # the word holds x2's end
    assert STATE_POSITION - 4 == 56
    path = tmp_path / 'one_byte.mcap'
    write_log(path, run, extra_messages=[
        ('/plant/state', 100, other_frame), ('/plant/state', 120, padded),
        ('/plant/state', 140, wrong_name), ('/plant/state', 160, three_positions),
        ('/plant/state', 180, three_velocities)])
    log = read_log(str(path))
    states = log.states
    assert len(states) == len(run) + 2
    for tick, stamp in ((100, frame_stamp), (120, padded_stamp)):
        row = np.flatnonzero(states.stamp_ns == stamp)[0]
        assert (states.x1[row], states.v1[row], states.x2[row], states.v2[row],
                states.fw[row]) == (run.x1[tick], run.v1[tick], run.x2[tick], run.v2[tick],
                                    run.fw[tick])
    regular_rows = np.isin(states.stamp_ns, run.stamp_ns)
    for name in ('x1', 'v1', 'x2', 'v2', 'fw'):
        np.testing.assert_array_equal(getattr(states, name)[regular_rows], getattr(run, name))
    stats = log.decode['/plant/state']
    assert stats.skipped == 3
    assert stats.vectorised == len(run) and stats.single == 2
    text = ' | '.join(log.warnings)
    assert "name = ['manipulator', 'Wall']" in text


def test_scan_log_gives_every_message_undecoded(tmp_path):
    run = short_run(1500)
    path = tmp_path / 'scan.mcap'
    counts = write_log(path, run, chunk_size=8192)
    records = scan_log(str(path))
    assert not records.truncated and records.warnings == [] and records.chunks > 10
    assert records.profile == 'ros2'
    assert records.counts() == {topic: count for topic, count in counts.items() if count}
    assert len(records) == sum(counts.values())
    topics = {channel.topic: channel for channel in records.channels.values()}
    assert topics['/plant/state'].schema_name == 'sensor_msgs/msg/JointState'
    assert topics['/plant/state'].message_encoding == 'cdr'
    assert 'offered_qos_profiles' in topics['/plant/state'].metadata
    states = np.flatnonzero(records.channel_id == topics['/plant/state'].channel_id)
    commands = np.flatnonzero(records.channel_id == topics['/controller/command'].channel_id)
    expected_states, expected_commands = state_payloads(run), command_payloads(run)
    for k in (0, 1, 700, len(run) - 1):
        assert records.payload(states[k]) == expected_states[k].tobytes()
        assert records.payload(commands[k]) == expected_commands[k].tobytes()
    assert np.all(np.diff(records.log_time_ns[states]) > 0)
    assert [record.name for record in records.metadata] == ['impact_sim_ros.parameters',
                                                            'rosbag2']
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    cut = scan_log(str(path))
    assert cut.truncated and 0 < len(cut) < len(records)
    np.testing.assert_array_equal(cut.log_time_ns, records.log_time_ns[:len(cut)])


def chunk_records(data):
    """(position, body start, body length) of every top-level chunk record of a log."""
    found, position = [], 8
    while position + 9 <= len(data):
        opcode, length = struct.unpack_from('<BQ', data, position)
        if opcode == 0x06:
            found.append((position, position + 9, length))
        if opcode in (0x0F, 0x02):
            break
        position += 9 + length
    return found


@pytest.mark.parametrize('compression', [CompressionType.ZSTD, CompressionType.NONE],
                         ids=['zstd', 'uncompressed'])
def test_broken_chunks_are_skipped_with_a_warning(tmp_path, compression):
    run = short_run(1500)
    data = bytearray(log_bytes(run, chunk_size=8192, compression=compression))
    chunks = chunk_records(data)
    assert len(chunks) > 10
    # Chunk 3: a flipped byte in its records (CRC mismatch, or no zstd frame any more).
    _, body, length = chunks[3]
    data[body + length - 40] ^= 0xFF
    # Chunks 6 and 8: their uncompressed size claims a byte more, a byte less than there is.
    for chunk, change in ((6, 1), (8, -1)):
        _, body, _ = chunks[chunk]
        size = struct.unpack_from('<Q', data, body + 16)[0]
        struct.pack_into('<Q', data, body + 16, size + change)
    path = tmp_path / 'broken.mcap'
    path.write_bytes(bytes(data))
    log = read_log(str(path))
    assert not log.truncated
    skipped = {int(re.search(r'at byte (\d+)', warning).group(1)): warning
               for warning in log.warnings if warning.startswith('skipped a')}
    assert sorted(skipped) == [chunks[chunk][0] for chunk in (3, 6, 8)], log.warnings
    for chunk in (6, 8):
        assert 'size or CRC mismatch' in skipped[chunks[chunk][0]]
    # Every state of the other chunks is there, in order and exact.
    assert 0.7 * len(run) < len(log.states) < len(run)
    rows = np.searchsorted(run.stamp_ns, log.states.stamp_ns)
    np.testing.assert_array_equal(run.stamp_ns[rows], log.states.stamp_ns)
    np.testing.assert_array_equal(run.x1[rows], log.states.x1)


def test_a_wrong_message_index_falls_back_to_walking_the_chunk(tmp_path):
    run = short_run(1500)
    data = bytearray(log_bytes(run, chunk_size=8192))
    chunks = chunk_records(data)
    # The message index records follow their chunk: shift one entry's offset by a byte.
    position, body, length = chunks[4]
    index = body + length
    opcode, _ = struct.unpack_from('<BQ', data, index)
    assert opcode == 0x07
    offset_field = index + 9 + 2 + 4 + 8  # channel id, array length, first log time
    struct.pack_into('<Q', data, offset_field,
                     struct.unpack_from('<Q', data, offset_field)[0] + 1)
    path = tmp_path / 'index.mcap'
    path.write_bytes(bytes(data))
    log = read_log(str(path))
    assert log.warnings == []
    np.testing.assert_array_equal(log.states.stamp_ns, run.stamp_ns)
    np.testing.assert_array_equal(log.states.v2, run.v2)
    np.testing.assert_array_equal(log.commands.f, run.force)


def test_repeated_stamps_keep_the_first(tmp_path):
    run = lockstep_run(case_run(3, 20.0).scenario, 0.1)
    repeat = state_payloads(run)[5].tobytes()
    path = tmp_path / 'repeat.mcap'
    write_log(path, run, extra_messages=[('/plant/state', 5, repeat)])
    log = read_log(str(path))
    np.testing.assert_array_equal(log.states.stamp_ns, run.stamp_ns)
    assert any('repeated stamp (re-sent, identical)' in warning for warning in log.warnings)


def test_parameter_events_are_read(tmp_path):
    scenario = case_run(3, 20.0).scenario
    run = lockstep_run(scenario, 0.5, changes=[(200, '/controller', 'Kv', 6.0),
                                               (300, '/plant', 'k2', 400.0)])
    path = tmp_path / 'changes.mcap'
    write_log(path, run)
    changes = read_log(str(path)).parameters.changes
    assert [(c.node, c.name, c.value) for c in changes] == [
        ('/controller', 'Kv', 6.0), ('/plant', 'k2', 400.0)]
    assert changes[0].log_time_ns < changes[1].log_time_ns


# -- /plant/applied ----------------------------------------------------------------------------

@pytest.fixture(scope='module')
def applied_log(tmp_path_factory):
    """Write a realtime log with all three codes: none at tick 0, stale while answers are lost."""
    run = delayed_run(preset(2), 0.6, 1000.0, 1, lost=[(300, 350)], wait_for_first=False)
    path = tmp_path_factory.mktemp('applied') / 'applied.mcap'
    write_log(path, run, mode='realtime')
    return run, str(path)


def test_applied_decode_equals_mcap_ros2(applied_log):
    run, path = applied_log
    log = read_log(path)
    assert log.warnings == []
    assert log.topics[APPLIED_TOPIC] == APPLIED_TYPE
    rows = []
    for message in read_ros2_messages(path, topics=[APPLIED_TOPIC]):
        stamp = message.ros_msg.header.stamp
        vector = message.ros_msg.vector
        assert message.ros_msg.header.frame_id == 'world'
        rows.append((stamp.sec * 1_000_000_000 + stamp.nanosec, vector.x, vector.y, vector.z,
                     message.log_time_ns))
    stamp, force, delay, code, log_time = (np.array(column) for column in zip(*rows))
    applied = log.applied
    assert len(applied) == len(rows) == len(run) - 1
    np.testing.assert_array_equal(applied.stamp_ns, stamp)
    np.testing.assert_array_equal(applied.t, stamp / 1e9)
    np.testing.assert_array_equal(applied.f, force)
    np.testing.assert_array_equal(applied.delay_s, delay)  # NaN where code is none
    np.testing.assert_array_equal(applied.code, code)
    np.testing.assert_array_equal(applied.log_time_ns, log_time)
    assert applied.code.dtype == np.int64 and applied.stamp_ns.dtype == np.int64
    # And the fixture's rows: the stamp of the state each tick starts from.
    np.testing.assert_array_equal(applied.stamp_ns, run.stamp_ns[:-1])
    np.testing.assert_array_equal(applied.f, run.applied[:, 0])
    assert set(applied.code.tolist()) == {APPLIED_FRESH, APPLIED_NONE, APPLIED_STALE}
    assert np.isnan(applied.delay_s[applied.code == APPLIED_NONE]).all()
    assert log.decode[APPLIED_TOPIC].vectorised == len(applied)


def test_fixture_applied_payloads_are_mcap_ros2_encodings(applied_log):
    run, _ = applied_log
    matrix = applied_payloads(run)
    assert matrix.shape == (len(run) - 1, APPLIED_SIZE)
    encode = encoders()[APPLIED_TYPE]
    for k in (0, 1, 320, len(run) - 2):
        force, delay, code = run.applied[k]
        assert matrix[k].tobytes() == bytes(encode(applied_message(run.stamp_ns[k], force,
                                                                   delay, code)))
    payload = bytes(encode(applied_message(7, 1.25, 2e-3, 2)))
    assert struct.unpack_from('<3d', payload, APPLIED_VECTOR) == (1.25, 2e-3, 2.0)


NAN, INF = float('nan'), float('inf')


@pytest.mark.parametrize('vector, rule', [
    ((0.5, 1e-3, 0.0), None),  # a valid one: decoded
    ((0.0, NAN, 1.0), None),
    ((0.0, 9e-3, 2.0), None),
    ((0.0, 1e-3, 3.0), 'vector.z (the code) not 0 (fresh), 1 (none) or 2 (stale)'),
    ((0.0, 1e-3, 0.5), 'vector.z (the code) not 0 (fresh), 1 (none) or 2 (stale)'),
    ((0.0, 1e-3, NAN), 'vector.z (the code) not 0 (fresh), 1 (none) or 2 (stale)'),
    ((NAN, 1e-3, 0.0), 'a non-finite vector.x (the force)'),
    ((INF, 1e-3, 0.0), 'a non-finite vector.x (the force)'),
    ((1.0, 9e-3, 2.0), 'vector.x (the force) != 0 with a code other than 0 (fresh)'),
    ((1.0, NAN, 1.0), 'vector.x (the force) != 0 with a code other than 0 (fresh)'),
    ((1.0, NAN, 0.0), 'vector.y (the delay) not finite with code 0 or 2'),
    ((0.0, INF, 2.0), 'vector.y (the delay) not finite with code 0 or 2'),
    ((1.0, -1e-3, 0.0), 'vector.y (the delay) < 0'),
    ((0.0, 1e-3, 1.0), 'vector.y (the delay) not NaN with code 1'),
])
def test_bad_applied_messages_are_skipped(tmp_path, vector, rule):
    run = delayed_run(preset(3), 0.05, 1000.0, 1)
    # Between the applied messages of ticks 9 and 10 (written after state 10): in order.
    odd_stamp = int(run.stamp_ns[9]) + 500_000
    odd = bytes(encoders()[APPLIED_TYPE](applied_message(odd_stamp, *vector)))
    path = tmp_path / 'odd_applied.mcap'
    write_log(path, run, mode='realtime', extra_messages=[(APPLIED_TOPIC, 10, odd)])
    log = read_log(str(path))
    regular = np.isin(log.applied.stamp_ns, run.stamp_ns)
    np.testing.assert_array_equal(log.applied.f[regular], run.applied[:, 0])
    assert np.count_nonzero(regular) == len(run) - 1
    skipped = [warning for warning in log.warnings if warning.startswith(APPLIED_TOPIC)]
    if rule is None:
        assert skipped == [] and len(log.applied) == len(run)
        row = np.flatnonzero(log.applied.stamp_ns == odd_stamp)[0]
        np.testing.assert_array_equal(
            [log.applied.f[row], log.applied.delay_s[row], log.applied.code[row]], vector)
    else:
        assert len(skipped) == 1, log.warnings
        assert skipped[0].startswith(f'{APPLIED_TOPIC}: skipped 1 message(s) with {rule}')
        assert len(log.applied) == len(run) - 1


def test_applied_repeats_and_absence(tmp_path):
    run = delayed_run(preset(3), 0.05, 1000.0, 1, wait_for_first=False)
    assert run.applied[0, 2] == APPLIED_NONE
    repeat = applied_payloads(run)[0].tobytes()  # NaN delay: still identical
    path = tmp_path / 'repeat_applied.mcap'
    write_log(path, run, mode='realtime', extra_messages=[(APPLIED_TOPIC, 3, repeat)])
    log = read_log(str(path))
    np.testing.assert_array_equal(log.applied.stamp_ns, run.stamp_ns[:-1])
    assert log.warnings == [f'{APPLIED_TOPIC}: 1 message(s) out of stamp order; sorted by '
                            'stamp', f'{APPLIED_TOPIC}: dropped 1 message(s) with a repeated '
                            'stamp (re-sent, identical)']
    # A log recorded before the plant published the topic: no applied messages.
    lockstep = tmp_path / 'lockstep.mcap'
    write_log(lockstep, case_run(3, 20.0))
    old = read_log(str(lockstep))
    assert len(old.applied) == 0 and APPLIED_TOPIC not in old.topics
    assert old.applied.code.dtype == np.int64 and APPLIED_TOPIC not in old.decode


# -- truncation and unusable input -------------------------------------------------------------

@pytest.mark.parametrize('fraction', [0.25, 0.5, 0.75, 0.95])
def test_truncated_file_is_read_up_to_the_cut(tmp_path, run3, fraction):
    data = log_bytes(run3)
    path = tmp_path / 'cut.mcap'
    path.write_bytes(data[:int(len(data) * fraction)])
    log = read_log(str(path))
    assert log.truncated
    assert any('truncated' in warning for warning in log.warnings)
    count = len(log.states)
    assert 0 < count < len(run3)
    np.testing.assert_array_equal(log.states.stamp_ns, run3.stamp_ns[:count])
    np.testing.assert_array_equal(log.states.v1, run3.v1[:count])
    # About as much as the cut keeps (the cut chunk of 64 KiB is lost).
    assert count > (fraction - 0.1) * len(run3)


def test_cut_in_the_summary_loses_nothing(tmp_path, run3):
    data = log_bytes(run3)
    path = tmp_path / 'summary_cut.mcap'
    path.write_bytes(data[:-20])
    log = read_log(str(path))
    assert not log.truncated
    np.testing.assert_array_equal(log.states.x1, run3.x1)


def test_killed_recorder_without_summary(tmp_path, run3):
    path = tmp_path / 'killed.mcap'
    write_log(path, run3, finish=False)
    log = read_log(str(path))
    assert log.truncated
    assert any('did not finish' in warning for warning in log.warnings)
    np.testing.assert_array_equal(log.states.x2, run3.x2[:len(log.states)])


def test_cut_before_the_first_chunk_is_unusable(tmp_path, run3):
    data = log_bytes(run3)
    path = tmp_path / 'early.mcap'
    path.write_bytes(data[:3000])
    with pytest.raises(LogError, match='no /plant/state (messages|topic).*truncated'):
        read_log(str(path))


def one_line_error(path):
    with pytest.raises(LogError) as error:
        read_log(str(path))
    message = str(error.value)
    assert '\n' not in message and str(path) in message
    return message


def test_unusable_files(tmp_path):
    empty = tmp_path / 'empty.mcap'
    empty.write_bytes(b'')
    assert 'empty file' in one_line_error(empty)
    noise = tmp_path / 'noise.mcap'
    noise.write_bytes(np.random.default_rng(7).bytes(5000))
    assert 'not an MCAP file' in one_line_error(noise)
    text = tmp_path / 'text.mcap'
    text.write_text('plant:\n  ros__parameters: {}\n')
    assert 'not an MCAP file' in one_line_error(text)
    assert 'cannot read' in one_line_error(tmp_path / 'missing.mcap')
    other = tmp_path / 'other.mcap'
    write_other_package_log(other)
    message = one_line_error(other)
    assert 'no /plant/state topic' in message and '/chatter' in message
    no_state = tmp_path / 'no_state.mcap'
    write_log(no_state, case_run(3, 20.0), topics=['/controller/command', '/clock'])
    assert 'no /plant/state topic' in one_line_error(no_state)
