"""The MCAP container walk (``bag.scan``): layouts, chunks, indexes, truncation."""

import re
import struct

from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.bag.scan import scan_log
from impact_sim_ros.errors import LogError
from mcap.writer import CompressionType, IndexType
from mcap_fixtures import (
    case_run, command_payloads, log_bytes, short_run, state_payloads, write_log,
    write_other_package_log)
import numpy as np
import pytest


@pytest.fixture(scope='module')
def run3():
    return case_run(3, 20.0)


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
