"""The MCAP log reader and rosbag2's message definitions, on logs written by the tests."""

import os

from impact_sim_ros.bag.msgdefs import DELIMITER, field_dependencies, full_definition
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.contract import APPLIED_NONE, APPLIED_TOPIC, APPLIED_TYPE
from impact_sim_ros.errors import DefinitionNotFoundError
from impact_sim_ros.model.scenario import preset
from mcap.records import Schema
from mcap_fixtures import (
    applied_message, applied_payloads, case_run, delayed_run, encoders, lockstep_run,
    state_message, state_payloads, write_log)
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
from rosbags.typesys.msg import get_types_from_msg

VENV_PREFIX = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), '.venv')
LOG_TYPES = ('sensor_msgs/msg/JointState', 'geometry_msgs/msg/WrenchStamped',
             'rosgraph_msgs/msg/Clock', 'diagnostic_msgs/msg/DiagnosticArray',
             'rcl_interfaces/msg/ParameterEvent', 'geometry_msgs/msg/Vector3Stamped')


def delimited(text):
    return [line[5:] for line in text.split('\n') if line.startswith('MSG: ')]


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
