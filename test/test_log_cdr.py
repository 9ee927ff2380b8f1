"""The vectorised CDR decoding (``bag.cdr``), against mcap_ros2's decoder."""

import struct

from impact_sim_ros.bag import cdr
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.contract import (
    APPLIED_FRESH, APPLIED_NONE, APPLIED_STALE, APPLIED_TOPIC, APPLIED_TYPE)
from impact_sim_ros.model.scenario import preset
from mcap_fixtures import (
    applied_message, applied_payloads, APPLIED_SIZE, APPLIED_VECTOR, case_run, command_message,
    delayed_run, encoders, short_run, state_message, state_payloads, STATE_POSITION,
    STATE_VELOCITY, write_log)
from mcap_ros2.reader import read_ros2_messages
import numpy as np
import pytest


@pytest.fixture(scope='module')
def run3():
    return case_run(3, 20.0)


@pytest.fixture(scope='module')
def log3(run3, tmp_path_factory):
    path = tmp_path_factory.mktemp('reader') / 'case3.mcap'
    write_log(path, run3)
    return str(path)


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
