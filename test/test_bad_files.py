"""
``impact-sim analyze`` on bad files: exit 2 with one line, or a (partial) analysis with warnings.

Never a traceback, never a stray line (a NumPy warning) on stderr.

Most cases run in-process through ``impact_sim_ros.cli.main.main`` (fast: the many-offsets
truncation and the property-based ones); one test runs the venv's ``impact-sim`` as a process to
check what a user sees. The logs are written like the recorder writes them (mcap_fixtures).
"""

import builtins
import contextlib
import io
import os
import re
import struct
import subprocess
import sys
import threading
from typing import List, NamedTuple, Optional
import warnings

from hypothesis import given, HealthCheck, settings, strategies as st
from impact_sim_ros.bag.msgdefs import full_definition
from impact_sim_ros.cli.main import main
from mcap.writer import CompressionType, Writer
from mcap_fixtures import (
    case_run, encoders, log_bytes, parameters_metadata, state_message, STATE_TYPE, write_log,
    write_other_package_log)
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ERROR_PREFIX = 'impact-sim analyze: error: '
WARNING_PREFIX = 'impact-sim analyze: warning: '
MAGIC = b'\x89MCAP0\r\n'
DURATION = 2.0
STATES = int(DURATION * 1000) + 1
# The catch-all of the CLI: an exception the reader or the analysis did not expect.
UNEXPECTED = re.compile(r'cannot (read|analyse) the log: [A-Za-z_.]*(Error|Exception|Warning)\b'
                        r'|out of memory')
CHUNK = 0x06


class Outcome(NamedTuple):
    code: int
    out: str
    err: str
    caught: List[str]  # warnings raised while it ran (they would print on stderr)

    @property
    def states(self) -> Optional[int]:
        """Return the number of states the summary says were analysed, None without one."""
        match = re.search(r'^samples:\s+(\d+) states', self.out, re.MULTILINE)
        return int(match.group(1)) if match else None


def analyze(path, *options) -> Outcome:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
            warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        code = main(['analyze', str(path), *options])
    return Outcome(code, out.getvalue(), err.getvalue(),
                   [f'{w.category.__name__}: {w.message}' for w in caught])


def assert_contract(outcome: Outcome, what: str = '') -> Outcome:
    """Exit 2 with one error line, or 0/1 with a summary and only warning lines on stderr."""
    where = f'{what}: ' if what else ''
    assert outcome.code in (0, 1, 2), f'{where}exit code {outcome.code}\n{outcome.err}'
    assert 'Traceback' not in outcome.err, f'{where}{outcome.err}'
    assert not outcome.caught, f'{where}warnings leak to stderr: {outcome.caught[:3]}'
    lines = outcome.err.splitlines()
    if outcome.code == 2:
        assert outcome.out == '', f'{where}{outcome.out}'
        assert len(lines) == 1 and lines[0].startswith(ERROR_PREFIX), f'{where}{outcome.err!r}'
        assert not UNEXPECTED.search(lines[0]), f'{where}an unexpected exception: {lines[0]}'
    else:
        assert 'verdict:' in outcome.out, f'{where}{outcome.out}'
        stray = [line for line in lines if not line.startswith(WARNING_PREFIX)]
        assert not stray, f'{where}stray lines on stderr: {stray[:3]}'
    return outcome


def assert_unusable(outcome: Outcome, *words) -> None:
    assert_contract(outcome)
    assert outcome.code == 2, outcome.out + outcome.err
    for word in words:
        assert word in outcome.err, outcome.err


def warned(outcome: Outcome, *words) -> bool:
    return any(line.startswith(WARNING_PREFIX) and all(word in line for word in words)
               for line in outcome.err.splitlines())


def records(data: bytes):
    """Return (offset, opcode, length) of every top-level record after the magic."""
    found, position = [], len(MAGIC)
    while position + 9 <= len(data):
        opcode, length = struct.unpack_from('<BQ', data, position)
        found.append((position, opcode, length))
        position += 9 + length
    return found


@pytest.fixture(scope='module')
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp('bad_files')


@pytest.fixture(scope='module')
def good_bytes():
    # Small chunks: many chunk boundaries to cut at.
    return log_bytes(case_run(3, DURATION), chunk_size=16 * 1024)


@pytest.fixture(scope='module')
def good_log(folder, good_bytes):
    path = folder / 'good.mcap'
    path.write_bytes(good_bytes)
    return path


def test_the_good_log_is_analysed_whole(good_log):
    outcome = assert_contract(analyze(good_log))
    assert outcome.code == 0 and outcome.err == ''
    assert outcome.states == STATES


# -- random bytes and corruption -------------------------------------------------------------

@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(head=st.sampled_from([b'', MAGIC, MAGIC + b'\x01', MAGIC[:5]]),
       body=st.binary(max_size=3000))
def test_random_bytes(folder, head, body):
    path = folder / 'random.mcap'
    path.write_bytes(head + body)
    outcome = assert_contract(analyze(path))
    assert outcome.code == 2


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(compression=st.sampled_from([CompressionType.ZSTD, CompressionType.NONE]),
       flips=st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True),
                                st.integers(0, 255)), min_size=1, max_size=20))
def test_corrupted_bytes_in_a_good_log(folder, compression, flips):
    # Derandomized: the examples are fixed, so a run can only fail on a real defect; see
    # test_a_corrupt_chunk_size_costs_one_chunk for one that random flips can hit.
    data = bytearray(corrupt_base(compression))
    for fraction, value in flips:
        data[int(fraction * len(data))] = value
    path = folder / 'corrupted.mcap'
    path.write_bytes(bytes(data))
    outcome = assert_contract(analyze(path))
    if outcome.code != 2:
        assert 0 < outcome.states <= 1001


_CORRUPT_BASE = {}


def corrupt_base(compression) -> bytes:
    if compression not in _CORRUPT_BASE:
        _CORRUPT_BASE[compression] = log_bytes(case_run(3, 1.0), compression=compression,
                                               chunk_size=8 * 1024)
    return _CORRUPT_BASE[compression]


# -- truncation ------------------------------------------------------------------------------

def test_truncated_at_many_offsets(folder, good_bytes):
    size = len(good_bytes)
    offsets = {size * k // 100 for k in range(100)} | set(range(0, 64))
    # Around the boundaries of the records near the start and of every chunk.
    for position, opcode, length in records(good_bytes):
        if position < 4096 or opcode == CHUNK:
            offsets |= {position - 1, position, position + 1, position + 9, position + 9 + 16}
    path = folder / 'cut.mcap'
    seen = []
    for offset in sorted(offset for offset in offsets if 0 <= offset < size):
        path.write_bytes(good_bytes[:offset])
        outcome = assert_contract(analyze(path), f'cut at byte {offset} of {size}')
        if outcome.code == 2:
            seen.append((offset, 'unusable', 0))
            continue
        states = outcome.states
        if states < STATES:
            # A cut inside a record or at a boundary: either way a warning and the summary
            # say that the analysis is partial.
            assert outcome.err, f'cut at {offset}: a partial analysis without a warning'
            assert 'TRUNCATED' in outcome.out, f'cut at {offset}: {outcome.out}'
        seen.append((offset, 'partial' if states < STATES else 'whole', states))
    kinds = {kind for _, kind, _ in seen}
    assert kinds == {'unusable', 'partial', 'whole'}, kinds
    # More bytes never give fewer states; the analysed part grows with the cut.
    counts = [states for _, kind, states in seen if kind != 'unusable']
    assert counts == sorted(counts)
    assert len(set(counts)) >= 10


# -- files that are no logs ------------------------------------------------------------------

def test_empty_file_directory_and_missing_file(folder):
    empty = folder / 'empty.mcap'
    empty.write_bytes(b'')
    assert_unusable(analyze(empty), 'empty')
    assert_unusable(analyze(folder), 'directory')
    assert_unusable(analyze(folder / 'missing.mcap'), 'no such file')
    assert_unusable(analyze(''), '')


def test_unreadable_file(folder, good_log, monkeypatch):
    # chmod 000 does not stop root (this machine's tests may run as root): refuse the open.
    target = os.path.abspath(good_log)
    real_open = builtins.open

    def refusing_open(file, *args, **kwargs):
        if isinstance(file, (str, os.PathLike)) and os.path.abspath(file) == target:
            raise PermissionError(13, 'Permission denied', str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, 'open', refusing_open)
    monkeypatch.setattr(io, 'open', refusing_open)
    assert_unusable(analyze(good_log), 'Permission denied')


@pytest.mark.skipif(os.geteuid() == 0, reason='root reads a file whatever its mode')
def test_file_without_read_permission(folder, good_bytes):
    path = folder / 'locked.mcap'
    path.write_bytes(good_bytes)
    path.chmod(0)
    try:
        assert_unusable(analyze(path), 'Permission denied')
    finally:
        path.chmod(0o600)


def test_a_pipe_is_read_like_a_file(good_bytes):
    read_end, write_end = os.pipe()

    def feed():
        try:
            with os.fdopen(write_end, 'wb') as stream:
                stream.write(good_bytes)
        except BrokenPipeError:
            pass  # the reader gave up: its outcome says why

    writer = threading.Thread(target=feed, daemon=True)
    writer.start()
    try:
        outcome = assert_contract(analyze(f'/dev/fd/{read_end}'))
    finally:
        os.close(read_end)
        writer.join(10.0)
    assert outcome.code == 0 and outcome.states == STATES


# -- logs that are not what the analysis needs ----------------------------------------------

@pytest.mark.parametrize('topics, words', [
    (['/controller/command', '/clock', '/diagnostics'], ('no /plant/state topic',)),
    ([], ('no /plant/state topic',)),
])
def test_log_without_states_is_unusable(folder, topics, words):
    path = folder / 'no_states.mcap'
    write_log(path, case_run(3, DURATION), topics=topics)
    assert_unusable(analyze(path), *words)


@pytest.mark.parametrize('topics', [
    ['/plant/state'], ['/plant/state', '/clock', '/diagnostics', '/parameter_events']])
def test_log_without_commands_is_analysed_with_a_warning(folder, topics):
    path = folder / 'no_commands.mcap'
    write_log(path, case_run(3, DURATION), topics=topics)
    outcome = assert_contract(analyze(path))
    assert outcome.code == 0 and outcome.states == STATES
    assert warned(outcome, '/controller/command')


def test_log_without_parameters_needs_a_params_file(folder):
    path = folder / 'no_parameters.mcap'
    write_log(path, case_run(3, DURATION), parameters=False)
    assert_unusable(analyze(path), '--params-file')
    outcome = assert_contract(analyze(path, '--params-file',
                                      os.path.join(ROOT, 'config', 'case3.yaml')))
    assert outcome.code == 0 and outcome.states == STATES


@pytest.mark.parametrize('changes, words', [
    ({'plant.m1': 'abc'}, ('plant.m1', 'not a number')),
    ({'plant.m1': '-1.0'}, ('m1', '> 0')),
    ({'plant.H': 'nan'}, ('H', 'finite')),
    ({'controller.Kp': 'inf'}, ('Kp', 'finite')),
    ({'controller.Kv': ''}, ('Kv',)),
])
def test_bad_parameters_in_the_log(folder, monkeypatch, changes, words):
    import mcap_fixtures

    def spoiled(scenario, rate, mode='lockstep'):
        return {**parameters_metadata(scenario, rate, mode), **changes}

    monkeypatch.setattr(mcap_fixtures, 'parameters_metadata', spoiled)
    path = folder / 'bad_parameters.mcap'
    write_log(path, case_run(3, DURATION))
    assert_unusable(analyze(path), *words)


def test_log_from_another_package(folder):
    path = folder / 'other.mcap'
    write_other_package_log(path)
    assert_unusable(analyze(path), 'no /plant/state topic', '/chatter')


def _write_foreign(path, schema_name, schema_encoding, definition, message_encoding, payload,
                   profile='ros2'):
    with open(path, 'wb') as stream:
        writer = Writer(stream, compression=CompressionType.NONE)
        writer.start(profile=profile, library='another tool')
        schema = writer.register_schema(schema_name, schema_encoding, definition)
        channel = writer.register_channel('/plant/state', message_encoding, schema)
        for k in range(50):
            writer.add_message(channel, log_time=k * 1_000_000, publish_time=k * 1_000_000,
                               data=payload)
        writer.finish()


@pytest.mark.parametrize('schema_name, schema_encoding, definition, encoding, payload', [
    # Another package's /plant/state: a std_msgs/String.
    ('std_msgs/msg/String', 'ros2msg', full_definition('std_msgs/msg/String').encode(), 'cdr',
     b'\x00\x01\x00\x00\x03\x00\x00\x00hi\x00'),
    # The right type name, but JSON (Foxglove-style) instead of CDR.
    (STATE_TYPE, 'jsonschema', b'{"type": "object"}', 'json', b'{"name": ["manipulator"]}'),
    # The right type and encoding, but payloads that are not JointStates.
    (STATE_TYPE, 'ros2msg', full_definition(STATE_TYPE).encode(), 'cdr', b'\x00\x01\x00\x00'),
])
def test_a_plant_state_topic_of_another_kind_is_unusable(
        folder, schema_name, schema_encoding, definition, encoding, payload):
    path = folder / 'foreign.mcap'
    _write_foreign(path, schema_name, schema_encoding, definition, encoding, payload)
    assert_unusable(analyze(path), '/plant/state')


def test_odd_messages_inside_a_good_log_are_skipped_with_a_warning(folder):
    encode = encoders()[STATE_TYPE]
    wrong_names = state_message(5_000_000, 0, 0, 0, 0, 0)
    wrong_names['name'] = ['wall', 'manipulator']
    short = state_message(6_000_000, 0, 0, 0, 0, 0)
    short['position'] = [0.0]
    extra = [('/plant/state', 5, bytes(encode(wrong_names))),
             ('/plant/state', 6, bytes(encode(short))),
             ('/plant/state', 7, b'\x00\x01\x00\x00garbage'),
             ('/controller/command', 8, b'\x00\x01')]
    path = folder / 'odd.mcap'
    write_log(path, case_run(3, DURATION), extra_messages=extra)
    outcome = assert_contract(analyze(path))
    assert outcome.code == 0 and outcome.states == STATES
    assert warned(outcome, '/plant/state', 'skipped')


# -- defects found here (log_reader.py, log_analysis.py), fixed meanwhile by their owner -----

def test_states_beyond_the_floating_point_range_of_V(folder):
    # Was: V = inf everywhere, the verdict "V decreases" (exit 0) and ~15 NumPy
    # RuntimeWarnings (overflow in lyapunov.py and log_analysis.py) on stderr.
    run = case_run(3, DURATION).copy()
    run.x1[:] = 1e300
    run.v1[:] = 1e300
    path = folder / 'huge.mcap'
    write_log(path, run)
    outcome = assert_contract(analyze(path))
    assert outcome.code == 2 or warned(outcome, 'finite'), outcome.out


def test_commands_with_a_non_finite_force_are_reported(folder):
    # Was: dropped without a warning (non-finite states had one); the analysis then said
    # "no /controller/command messages" although the log has 2001 of them.
    run = case_run(3, DURATION).copy()
    run.force[:] = np.inf
    path = folder / 'inf_commands.mcap'
    write_log(path, run)
    outcome = assert_contract(analyze(path))
    assert warned(outcome, '/controller/command', 'finite'), outcome.err


@pytest.mark.parametrize('size', [
    # Found here: the reader allocated np.empty(total) from the claimed size, so 2^40 raised
    # MemoryError ("out of memory while reading the log": the whole log lost for one chunk)
    # and 2^63 - 1 "ValueError: Maximum allowed dimension exceeded" (the CLI's catch-all).
    2 ** 40, 2 ** 63 - 1,
    10 ** 7,  # wrong but allocatable: that chunk alone is skipped
    5,
])
def test_a_corrupt_chunk_size_costs_one_chunk(folder, good_bytes, size):
    chunks = [position for position, opcode, _ in records(good_bytes) if opcode == CHUNK]
    assert len(chunks) >= 8
    data = bytearray(good_bytes)
    # Chunk body: message_start_time u64, message_end_time u64, uncompressed_size u64, ...
    struct.pack_into('<Q', data, chunks[3] + 9 + 16, size)
    path = folder / 'chunk_size.mcap'
    path.write_bytes(bytes(data))
    outcome = assert_contract(analyze(path))
    assert outcome.code == 0 and 0 < outcome.states < STATES
    assert warned(outcome, 'chunk'), outcome.err


# -- what a user sees: the installed command as a process ---------------------------------

def test_the_command_never_prints_a_traceback(folder, good_bytes):
    program = os.path.join(sys.prefix, 'bin', 'impact-sim')
    if os.access(program, os.X_OK):
        argv = [program]
    else:
        argv = [sys.executable, '-m', 'impact_sim_ros.cli.main']
    noise = folder / 'process_noise.mcap'
    noise.write_bytes(MAGIC + np.random.default_rng(11).bytes(5000))
    cut = folder / 'process_cut.mcap'
    cut.write_bytes(good_bytes[:len(good_bytes) // 2])
    environment = dict(os.environ, PYTHONPATH=ROOT)
    for path, codes in ((noise, {2}), (folder, {2}), (cut, {0, 1})):
        result = subprocess.run([*argv, 'analyze', str(path)], capture_output=True, text=True,
                                env=environment, check=False, timeout=120)
        assert result.returncode in codes, result.stderr
        assert 'Traceback' not in result.stderr
        lines = result.stderr.splitlines()
        if result.returncode == 2:
            assert len(lines) == 1 and lines[0].startswith(ERROR_PREFIX), result.stderr
        else:
            assert lines and all(line.startswith(WARNING_PREFIX) for line in lines), (
                result.stderr)
