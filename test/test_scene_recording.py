"""
A run with the scene node (``impact-sim run --scene``), its recording, and the Foxglove layout.

One lockstep run of case 5 (the set-point presses into the wall, so there is contact force
and xd != 0) records the loop with ``/plant/markers`` and ``/plant/energy``. The tests check
the frames against the states they show (the positions, the arrow, V), the display rate in
simulation time, that the recorder's guarantees still hold and ``impact-sim analyze`` reads
the log as before, and that every topic and message path of ``config/foxglove_layout.json``
resolves to a field in that recording. The run has its own ROS domain (``ros_environment``).
"""

import json
import os
import random
import re
import subprocess
import sys

from impact_sim_ros.analysis.scene import energy_row, MANIPULATOR_SIZE, WALL_SIZE
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.contract import (
    DEFAULT_DISPLAY_RATE, DEFAULT_FORCE_SCALE, ENERGY_FIELDS, ENERGY_LABEL, ENERGY_TOPIC,
    MARKER_NAMESPACES, MARKERS_TOPIC, STATE_TOPIC)
from impact_sim_ros.model.scenario import preset
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LAYOUT = os.path.join(ROOT, 'config', 'foxglove_layout.json')
CASE = 5
DURATION = 1.5
RATE_HZ = 1000.0
RUN_TIMEOUT = 90.0
FIELD = {name: index for index, name in enumerate(ENERGY_FIELDS)}
# A message path of the layout: /topic, then .field and [index] parts.
PATH_PART = re.compile(r'\.([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]')


def _environment():
    environment = dict(os.environ)
    environment['ROS_DOMAIN_ID'] = str(random.SystemRandom().randint(1, 101))
    environment['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    environment.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    return environment


def _scene_installed() -> bool:
    prefixes = os.environ.get('AMENT_PREFIX_PATH', sys.prefix).split(os.pathsep)
    return any(os.access(os.path.join(prefix, 'lib', 'impact_sim_ros', name), os.X_OK)
               for prefix in prefixes for name in ('scene',))


pytestmark = pytest.mark.skipif(not _scene_installed(),
                                reason='the executable scene is not installed (make venv)')


@pytest.fixture(scope='module')
def run_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp('scene-run') / 'run'
    result = subprocess.run(
        [sys.executable, '-m', 'impact_sim_ros.cli.main', 'run', '--case', str(CASE),
         '--mode', 'lockstep', '--duration', repr(DURATION), '--scene', '--out', str(folder)],
        env=_environment(), capture_output=True, text=True, timeout=RUN_TIMEOUT)
    assert result.returncode == 0, result.stdout + result.stderr
    return folder


def _decoded(path, topics):
    """Return {topic: [(log_time_ns, message)]} of ``topics`` in the MCAP file ``path``."""
    found = {topic: [] for topic in topics}
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(topics=list(topics)):
            found[channel.topic].append((message.log_time, decoded))
    return found


@pytest.fixture(scope='module')
def recording(run_folder):
    path = str(run_folder / 'recording.mcap')
    return path, read_log(path), _decoded(path, (MARKERS_TOPIC, ENERGY_TOPIC))


def _ns(stamp):
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def test_frames_are_the_first_states_at_each_display_period(recording):
    _, log, decoded = recording
    stamps = [_ns(message.markers[0].header.stamp) for _, message in decoded[MARKERS_TOPIC]]
    # One frame per 1/30 s of simulation time, 0 s and 1.5 s included, each shown once.
    expected = [next(int(stamp) for stamp in log.states.stamp_ns
                     if stamp * DEFAULT_DISPLAY_RATE >= k * 1e9)
                for k in range(int(DURATION * DEFAULT_DISPLAY_RATE) + 1)]
    assert stamps == expected
    energy_t = [message.data[FIELD['t']] for _, message in decoded[ENERGY_TOPIC]]
    assert energy_t == [stamp / 1e9 for stamp in expected]


def test_markers_show_the_state_of_their_stamp(recording):
    _, log, decoded = recording
    states = {int(stamp): index for index, stamp in enumerate(log.states.stamp_ns)}
    xd = preset(CASE).gains.xd
    contact_frames = 0
    for _, message in decoded[MARKERS_TOPIC]:
        markers = {marker.ns: marker for marker in message.markers}
        assert list(markers) == list(MARKER_NAMESPACES)
        stamp = _ns(message.markers[0].header.stamp)
        i = states[stamp]
        x1, x2, fw = log.states.x1[i], log.states.x2[i], log.states.fw[i]
        for marker in message.markers:
            assert marker.header.frame_id == 'world'
            assert _ns(marker.header.stamp) == stamp
        manipulator, wall = markers['manipulator'], markers['wall']
        assert manipulator.pose.position.x + 0.5 * MANIPULATOR_SIZE[0] == pytest.approx(
            x1, abs=1e-15)
        assert wall.pose.position.x - 0.5 * WALL_SIZE[0] == pytest.approx(x2, abs=1e-15)
        assert markers['set_point'].pose.position.x == xd
        assert markers['wall_rest'].pose.position.x == 0.0
        arrow = markers['contact_force']
        if fw > 0.0:
            contact_frames += 1
            assert arrow.action == 0  # ADD
            start, end = arrow.points
            assert start.x == x2
            assert end.x - start.x == pytest.approx(DEFAULT_FORCE_SCALE * fw, rel=1e-12)
        else:
            assert arrow.action == 2  # DELETE
    assert contact_frames > 5  # case 5 presses into the wall


def test_energy_is_v_of_the_state_shown(recording):
    _, log, decoded = recording
    states = {int(stamp): index for index, stamp in enumerate(log.states.stamp_ns)}
    scenario = preset(CASE)
    for _, message in decoded[ENERGY_TOPIC]:
        assert message.layout.dim[0].label == ENERGY_LABEL
        assert message.layout.dim[0].size == len(ENERGY_FIELDS)
        stamp = round(message.data[FIELD['t']] * 1e9)
        i = states[stamp]
        x = (log.states.x1[i], log.states.v1[i], log.states.x2[i], log.states.v2[i])
        row = energy_row(stamp, x, log.states.fw[i], scenario.plant, scenario.gains)
        assert list(message.data) == pytest.approx(list(row), rel=1e-12, abs=1e-300)
    values = [message.data[FIELD['V']] for _, message in decoded[ENERGY_TOPIC]]
    assert values[-1] < 0.5 * values[0]


def test_the_recorder_still_records_every_state_once(recording):
    _, log, decoded = recording
    ticks = int(round(DURATION * RATE_HZ)) + 1
    assert len(log.states) == ticks
    assert sorted(set(log.states.stamp_ns.tolist())) == log.states.stamp_ns.tolist()
    assert log.counts[STATE_TOPIC] == ticks
    assert log.counts[MARKERS_TOPIC] == len(decoded[MARKERS_TOPIC])
    assert log.counts[ENERGY_TOPIC] == len(decoded[ENERGY_TOPIC])
    assert not log.truncated


def test_analyze_reads_a_log_with_the_scene_topics(run_folder):
    out = run_folder / 'again.json'
    result = subprocess.run(
        [sys.executable, '-m', 'impact_sim_ros.cli.main', 'analyze',
         str(run_folder / 'recording.mcap'), '--json', str(out)],
        capture_output=True, text=True, timeout=RUN_TIMEOUT)
    assert result.returncode == 0, result.stdout + result.stderr
    again = json.loads(out.read_text())
    assert again['verdict'] == 'decrease'
    # The parameters the scene node mirrored from the loop start no segment of their own.
    assert len(again['segments']) == 1


def _layout_paths(layout):
    """Return every topic ('/plant/markers') and message path ('/plant/state.x[0]')."""
    paths = []
    for key, config in layout['configById'].items():
        for series in config.get('paths', []):
            paths.append(series['value'])
        paths.extend(topic for topic in config.get('topics', {}))
        if config.get('topicToRender'):
            paths.append(config['topicToRender'])
    return paths


def _resolve(path, topics):
    topic = max((name for name in topics if path == name or path.startswith(name + '.')),
                key=len, default=None)
    assert topic is not None, f'{path}: no recorded topic'
    value = topics[topic]
    rest = path[len(topic):]
    position = 0
    for match in PATH_PART.finditer(rest):
        assert match.start() == position, f'{path}: cannot parse {rest[position:]!r}'
        position = match.end()
        if match.group(1):
            assert hasattr(value, match.group(1)), f'{path}: no field {match.group(1)}'
            value = getattr(value, match.group(1))
        else:
            assert int(match.group(2)) < len(value), f'{path}: index out of range'
            value = value[int(match.group(2))]
    assert position == len(rest), f'{path}: cannot parse {rest[position:]!r}'
    return value


def test_the_layout_parses_and_names_its_panels():
    with open(LAYOUT, encoding='utf-8') as stream:
        layout = json.load(stream)

    def leaves(node):
        if isinstance(node, str):
            return [node]
        assert node['direction'] in ('row', 'column')
        return leaves(node['first']) + leaves(node['second'])
    assert sorted(leaves(layout['layout'])) == sorted(layout['configById'])
    kinds = {key.split('!')[0] for key in layout['configById']}
    assert kinds == {'3D', 'Plot', 'DiagnosticSummary'}


def test_every_path_of_the_layout_resolves_in_the_recording(recording):
    path, _, _ = recording
    with open(LAYOUT, encoding='utf-8') as stream:
        layout = json.load(stream)
    paths = _layout_paths(layout)
    topics = sorted({re.match(r'/[A-Za-z0-9_/]+?(?=\.|\[|$)', p).group(0) for p in paths})
    with open(path, 'rb') as stream:
        recorded = {channel.topic for channel in
                    make_reader(stream).get_summary().channels.values()}
    candidates = [topic for topic in recorded
                  if any(p == topic or p.startswith(topic + '.') for p in paths)]
    first = {topic: messages[0][1] for topic, messages in _decoded(path, candidates).items()
             if messages}
    for series in paths:
        value = _resolve(series, first)
        if series not in first:  # a plotted field: a number
            assert isinstance(value, (int, float)), f'{series}: {value!r} is not a number'
    assert topics  # the layout references topics at all
    plotted = {series for series in paths if '.' in series}
    assert {'/plant/state.position[0]', '/plant/state.position[1]', '/plant/state.effort[1]',
            '/controller/command.wrench.force.x',
            f'/plant/energy.data[{FIELD["log10_V"]}]'} <= plotted
