"""
The Foxglove bridge (``ros2 run impact_sim_ros bridge``, ``impact-sim run --view``).

Without ROS: the bookkeeping of ``ros.bridge_channels`` (channels from the graph, clients'
subscriptions, the viewer QoS, the URL), the address checks and the options of ``run --view``.

With the nodes and a real client (``view_client.ViewClient``: ``@foxglove/ws-protocol`` 0.8
under Node, skipped with the reason when node or its modules are absent): the channels carry
the ``ros2msg`` schemas and ``cdr``; subscribing yields ``/plant/state`` messages that are the
recorded log's bytes; unsubscribing stops them; bad clients leave the bridge serving, its ROS
subscriptions released, no thread or fd more, and a lockstep loop beside it bit for bit the
offline simulation. Every wait polls with a deadline; ports are free ones picked at random.
"""

import os
import socket
import struct
import subprocess
import sys
import threading
import time

from impact_sim_ros.bag.msgdefs import full_definition
from impact_sim_ros.contract import (
    APPLIED_TOPIC, CLOCK_TOPIC, COMMAND_TOPIC, DIAGNOSTICS_TOPIC, MARKERS_TOPIC, MARKERS_TYPE,
    QosSpec, STATE_TOPIC, TOPIC_TYPES)
from impact_sim_ros.errors import CommandError, ParameterError
from impact_sim_ros.orchestration.inputs import check_view_address
from impact_sim_ros.ros.bridge_channels import (
    ChannelSpec, ChannelTable, check_host, check_port, SubscriptionBook, view_url, viewer_qos)
import pytest
import ros_helpers
from test_layers import BLOCKER, ROS_PACKAGES
import view_client

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LOOP_TOPICS = (STATE_TOPIC, COMMAND_TOPIC, APPLIED_TOPIC, CLOCK_TOPIC, DIAGNOSTICS_TOPIC)
# Messages already on their way when an unsubscribe is sent may still come (the server's
# queue, the socket): this long [s].
IN_FLIGHT = 0.1
# Scene frames checked against the recorded states: 0.3 s at the default 30 Hz.
SCENE_FRAMES = 10
CLIENT_MISSING = view_client.missing()
needs_client = pytest.mark.skipif(CLIENT_MISSING is not None, reason=CLIENT_MISSING or '')
STAMP = struct.Struct('<iI')


def free_port() -> int:
    """Return a TCP port of 127.0.0.1 that nothing listens on now (the OS picks it)."""
    with socket.socket() as probe:
        probe.bind(('127.0.0.1', 0))
        return probe.getsockname()[1]


def cdr_stamp_ns(data: bytes) -> int:
    """Return header.stamp [ns] of a serialized stamped message (after the 4-byte header)."""
    sec, nanosec = STAMP.unpack_from(data, 4)
    return sec * 1_000_000_000 + nanosec


# -- without ROS -----------------------------------------------------------------------------

def fake_definition(type_name):
    if type_name == 'missing_msgs/msg/Nothing':
        raise LookupError('no .msg file for missing_msgs/msg/Nothing')
    return f'definition of {type_name}'


def test_the_table_advertises_published_topics_with_their_definitions():
    table = ChannelTable(['.*'], definition=fake_definition)
    graph = [(STATE_TOPIC, [TOPIC_TYPES[STATE_TOPIC]]),
             ('/only/subscribed', ['std_msgs/msg/Empty']),
             ('/two/types', ['std_msgs/msg/Empty', 'std_msgs/msg/Bool'])]
    added, removed, unavailable = table.update(graph, {STATE_TOPIC, '/two/types'})
    assert [spec.key for spec in added] == [
        (STATE_TOPIC, TOPIC_TYPES[STATE_TOPIC]), ('/two/types', 'std_msgs/msg/Empty'),
        ('/two/types', 'std_msgs/msg/Bool')]
    assert added[0] == ChannelSpec(STATE_TOPIC, TOPIC_TYPES[STATE_TOPIC],
                                   f'definition of {TOPIC_TYPES[STATE_TOPIC]}', 'ros2msg', 'cdr')
    assert removed == [] and unavailable == []
    # The same graph again: nothing new; a topic appearing later is picked up.
    assert table.update(graph, {STATE_TOPIC, '/two/types'}) == ([], [], [])
    graph.append(('/plant/markers', ['visualization_msgs/msg/MarkerArray']))
    added, removed, _ = table.update(graph, {STATE_TOPIC, '/two/types', '/plant/markers'})
    assert [spec.topic for spec in added] == ['/plant/markers'] and removed == []
    # Its publishers gone, a topic is withdrawn (and advertised anew when one comes back).
    added, removed, _ = table.update(graph, {STATE_TOPIC, '/plant/markers'})
    assert added == [] and sorted(spec.type_name for spec in removed) == [
        'std_msgs/msg/Bool', 'std_msgs/msg/Empty']
    assert set(table.channels) == {(STATE_TOPIC, TOPIC_TYPES[STATE_TOPIC]),
                                   ('/plant/markers', 'visualization_msgs/msg/MarkerArray')}


def test_the_table_reports_a_type_without_definition_once_and_keeps_the_whitelist():
    table = ChannelTable([r'/plant/.*', '/diagnostics'], definition=fake_definition)
    graph = [('/plant/odd', ['missing_msgs/msg/Nothing']), ('/plant/state', ['a/msg/B']),
             ('/rosout', ['rcl_interfaces/msg/Log']), ('/diagnostics_x', ['a/msg/B']),
             ('/diagnostics', ['a/msg/B'])]
    published = {name for name, _ in graph}
    added, _, unavailable = table.update(graph, published)
    assert [spec.topic for spec in added] == ['/plant/state', '/diagnostics']
    assert len(unavailable) == 1 and 'missing_msgs/msg/Nothing (/plant/odd)' in unavailable[0]
    assert table.update(graph, published) == ([], [], [])
    with pytest.raises(ParameterError, match=r"topic_whitelist: '\[' is not a regular"):
        ChannelTable(['['])
    with pytest.raises(ParameterError, match='topic_whitelist: empty'):
        ChannelTable([])


def test_the_schemas_are_the_recorders_definitions():
    # The real source: what bag.writer puts into MCAP schemas.
    table = ChannelTable(['.*'])
    graph = [(topic, [TOPIC_TYPES[topic]]) for topic in LOOP_TOPICS]
    added, _, unavailable = table.update(graph, set(LOOP_TOPICS))
    assert unavailable == []
    for spec in added:
        assert spec.schema == full_definition(spec.type_name)
    assert 'MSG: std_msgs/Header' in table.channels[(STATE_TOPIC, TOPIC_TYPES[STATE_TOPIC])].schema


def test_the_book_counts_clients_per_channel_across_threads():
    book = SubscriptionBook()
    book.subscribe(1, 10)
    book.subscribe(1, 10)  # the same client twice counts once
    book.subscribe(2, 10)
    book.subscribe(2, 11)
    assert book.wanted() == {10, 11} and book.clients(10) == 2
    book.unsubscribe(1, 10)
    assert book.wanted() == {10, 11}
    book.unsubscribe(2, 10)
    book.unsubscribe(2, 12)  # never subscribed: harmless
    assert book.wanted() == {11} and book.clients(10) == 0

    def churn(client):
        for _ in range(500):
            book.subscribe(client, 20)
            book.unsubscribe(client, 20)
    threads = [threading.Thread(target=churn, args=(client,)) for client in range(100, 108)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert book.wanted() == {11}


def test_the_viewer_qos_cannot_push_back():
    reliable_volatile = (True, False)
    assert viewer_qos([reliable_volatile, reliable_volatile], 50) == QosSpec(50, False, False)
    assert viewer_qos([(False, False)]) == QosSpec(100, False, False)
    assert viewer_qos([]) == QosSpec(100, False, False)
    # Latched topics only: reliable and transient local, or the last sample never comes.
    assert viewer_qos([(True, True)]) == QosSpec(100, True, True)
    assert viewer_qos([(True, True), (True, False)]) == QosSpec(100, False, False)


@pytest.mark.parametrize('host, port, url', [
    ('127.0.0.1', 8765, 'ws://localhost:8765'), ('localhost', 1, 'ws://localhost:1'),
    ('0.0.0.0', 9000, 'ws://localhost:9000'), ('::1', 8765, 'ws://localhost:8765'),
    ('192.168.1.5', 8765, 'ws://192.168.1.5:8765'), ('fe80::1', 80, 'ws://[fe80::1]:80'),
    ('robot.local', 8765, 'ws://robot.local:8765')])
def test_view_url(host, port, url):
    assert view_url(host, port) == url


def test_host_and_port_rules():
    assert check_host(' localhost ') == 'localhost'
    for bad in ('', ' ', 'two words'):
        with pytest.raises(ParameterError, match='host .* must be a host name or an IP'):
            check_host(bad)
    assert check_port(0) == 0 and check_port(65535) == 65535
    for bad in (-1, 65536, 1.5, True, '80'):
        with pytest.raises(ParameterError, match='port .* must be a whole number from 0 to'):
            check_port(bad)
    with pytest.raises(ParameterError, match='from 1 to 65535'):
        check_port(0, lowest=1)


def test_the_bookkeeping_imports_without_ros():
    result = subprocess.run(
        [sys.executable, '-c', BLOCKER.format(blocked=ROS_PACKAGES,
                                              modules=['impact_sim_ros.ros.bridge_channels'])],
        capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_the_view_address_is_checked_before_the_run():
    with socket.socket() as taken:
        taken.bind(('127.0.0.1', 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(CommandError, match=f'--view-port {port}: already in use'):
            check_view_address('127.0.0.1', port)
    check_view_address('127.0.0.1', free_port())
    with pytest.raises(CommandError, match='--view-host nowhere.invalid: cannot be resolved'):
        check_view_address('nowhere.invalid', 8765)


@pytest.mark.parametrize('arguments, fragments', [
    (['--view', '--view-port', '0'], ['--view-port', "'0' must be a whole number from 1 to"]),
    (['--view', '--view-port', '65536'], ['--view-port', 'from 1 to 65535']),
    (['--view', '--view-port', 'http'], ['--view-port', 'whole number']),
    (['--view', '--view-host', 'a b'], ['--view-host', 'host name or an IP address']),
    (['--view-port', '9000'], ['--view-port: only with --view']),
    (['--view-host', 'localhost'], ['--view-host: only with --view']),
])
def test_run_view_argument_errors(arguments, fragments, capsys):
    from impact_sim_ros.cli.main import main
    code = main(['run', '--case', '3', *arguments])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert err.startswith('impact-sim run: error: ')
    for fragment in fragments:
        assert fragment in err, err


def test_run_view_options():
    from impact_sim_ros.cli.main import build_parser
    from impact_sim_ros.cli.run import run_options
    from impact_sim_ros.orchestration.closed_loop import view_processes

    options = run_options(build_parser().parse_args(['run', '--case', '3', '--view']))
    assert (options.view.host, options.view.port, options.view.url) == (
        '127.0.0.1', 8765, 'ws://localhost:8765')
    assert run_options(build_parser().parse_args(['run', '--case', '3'])).view is None
    options = run_options(build_parser().parse_args(
        ['run', '--case', '3', '--view', '--view-host', '0.0.0.0', '--view-port', '9001']))
    assert options.view.url == 'ws://localhost:9001'
    bridge, = view_processes('0.0.0.0', 9001, '/run/params.yaml')
    assert bridge.executable == 'bridge'
    assert bridge.ros_arguments == ('--ros-args', '--params-file', '/run/params.yaml', '-p',
                                    "host:='0.0.0.0'", '-p', 'port:=9001')
    assert [str(endpoint) for endpoint in bridge.ready] == [
        'publisher of /bridge on /diagnostics']


# -- the node, with a real client ---------------------------------------------------------------

def bridge_arguments(port, *extra):
    return ['--ros-args', '-p', f'port:={port}', *extra]


def start_bridge(ros, port, *extra):
    from impact_sim_ros.orchestration.closed_loop import BRIDGE_ENDPOINTS
    bridge = ros.start('bridge', bridge_arguments(port, *extra))
    ros.wait_until_loop_ready(BRIDGE_ENDPOINTS)
    return bridge


def bridge_subscribers(ros, topic=STATE_TOPIC) -> int:
    return sum(1 for info in ros.node.get_subscriptions_info_by_topic(topic)
               if info.node_name == 'bridge')


def spin(ros):
    """Return what a client's wait does meanwhile: spin the probe, which takes the states."""
    return lambda: ros.executor.spin_once(timeout_sec=0.01)


def resources(pid):
    return (len(os.listdir(f'/proc/{pid}/fd')), len(os.listdir(f'/proc/{pid}/task')))


@pytest.mark.ros
@pytest.mark.parametrize('arguments, fragment', [
    (['-p', 'port:=70000'], 'port = 70000 must be in 0..65535'),
    (['-p', 'port:=-1'], 'port = -1 must be in 0..65535'),
    (['-p', 'port:="8765"'], 'parameter port: must be of type int'),
    (['-p', "host:='no such host'"], "host 'no such host': must be a host name or an IP"),
    (['-p', 'host:=nowhere.invalid'], "cannot serve on host 'nowhere.invalid'"),
    (['-p', "topic_whitelist:=['(']"], "topic_whitelist: '(' is not a regular expression"),
])
def test_bad_parameters_are_one_line_and_exit_1(ros, arguments, fragment):
    result = subprocess.run([ros_helpers.executable('bridge'), '--ros-args', *arguments],
                            env=ros_helpers.node_environment(), capture_output=True,
                            text=True, timeout=30)
    assert result.returncode == 1, result.stderr
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith('bridge: error: ') and fragment in lines[-1], result.stderr
    assert 'Traceback' not in result.stderr


@pytest.mark.ros
def test_a_port_in_use_is_one_line_and_exit_1(ros):
    with socket.socket() as taken:
        taken.bind(('127.0.0.1', 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = subprocess.run([ros_helpers.executable('bridge'), *bridge_arguments(port)],
                                env=ros_helpers.node_environment(), capture_output=True,
                                text=True, timeout=30)
    assert result.returncode == 1, result.stderr
    assert (f"bridge: error: cannot serve on host '127.0.0.1', port {port}: Failed to bind "
            'port: Address already in use') in result.stderr, result.stderr


@pytest.mark.ros
@needs_client
def test_run_view_serves_the_loop_as_recorded(tmp_path):
    """impact-sim run --view: the channels, /plant/state as recorded, unsubscribe, the scene."""
    from impact_sim_ros.bag.reader import read_log
    from mcap.reader import make_reader

    port = free_port()
    out = tmp_path / 'run'
    env = ros_helpers.node_environment()
    run = subprocess.Popen(
        [sys.executable, '-m', 'impact_sim_ros.cli.main', 'run', '--case', '3', '--mode',
         'realtime', '--duration', '3', '--view', '--view-port', str(port), '--out', str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(run.stderr), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 60
        while not any(line.startswith('view:') for line in lines):
            assert run.poll() is None and time.monotonic() < deadline, ''.join(lines)
            time.sleep(0.02)
        url = f'ws://localhost:{port}'
        assert f'view:           {url} ' in ''.join(lines)
        with view_client.ViewClient(url, str(tmp_path)) as client:
            assert client.wait_event(lambda event: event['event'] == 'open', 10,
                                     'the connection')['protocol'] == 'foxglove.sdk.v1'
            for topic in LOOP_TOPICS:
                channel = client.wait_channel(topic)
                assert channel['encoding'] == 'cdr'
                assert channel['schemaEncoding'] == 'ros2msg'
                assert channel['schemaName'] == TOPIC_TYPES[topic]
                assert channel['schema'] == full_definition(TOPIC_TYPES[topic])
            subscription = client.subscribe(STATE_TOPIC)
            received = client.wait_messages(subscription, 300)
            sent_ns = client.unsubscribe(subscription)
            client.wait_event(lambda event: event['event'] == 'unsubscribed', 10,
                              'the unsubscribe sent')
            # A bounded wait, then: nothing the bridge received more than IN_FLIGHT after the
            # unsubscribe was sent (log time: its reception time), whenever the client read it.
            time.sleep(IN_FLIGHT + 0.5)
            late = [message for message in client.messages(subscription)
                    if message.log_time > sent_ns + IN_FLIGHT * 1e9]
            assert late == [], (f'{len(late)} states received by the bridge more than '
                                f'{IN_FLIGHT} s after the unsubscribe were forwarded')
            received = client.messages(subscription)
            channel = client.channels()[STATE_TOPIC]
            # The scene --view runs beside the loop, through the same bridge.
            markers = client.subscribe(MARKERS_TOPIC)
            shown = client.wait_messages(markers, SCENE_FRAMES)
            marker_channel = client.channels()[MARKERS_TOPIC]
            assert marker_channel['schemaName'] == MARKERS_TYPE
            assert marker_channel['schema'] == full_definition(MARKERS_TYPE)
        code = run.wait(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
        run.wait()
        reader.join(timeout=5)
    assert code == 0, ''.join(lines)

    # The recorder's bytes of the same states: the bridge passed them on unchanged.
    with open(out / 'recording.mcap', 'rb') as stream:
        recorded = {cdr_stamp_ns(message.data): message.data
                    for _, _, message in make_reader(stream).iter_messages(topics=[STATE_TOPIC])}
    log = read_log(str(out / 'recording.mcap'))
    rows = {int(round(t * 1e9)): index for index, t in enumerate(log.states.t)}
    assert len(received) >= 300
    for message in received:
        stamp = cdr_stamp_ns(message.data)
        assert message.data == recorded[stamp], f'state stamped {stamp} ns differs'
        decoded = view_client.decode(channel, message.data)
        row = rows[stamp]
        assert tuple(decoded.position) == (log.states.x1[row], log.states.x2[row])
        assert tuple(decoded.velocity) == (log.states.v1[row], log.states.v2[row])
        assert decoded.header.frame_id == 'world'
    assert len({cdr_stamp_ns(message.data) for message in received}) == len(received)
    _assert_markers_at_their_states(marker_channel, shown, log, rows)


def _assert_markers_at_their_states(channel, shown, log, rows):
    """Check each MarkerArray's bodies against x1 and x2 of the state at its stamp."""
    assert len(shown) >= SCENE_FRAMES
    for message in shown:
        frame = view_client.decode(channel, message.data)
        by_ns = {marker.ns: marker for marker in frame.markers}
        manipulator, wall = by_ns['manipulator'], by_ns['wall']
        stamp = (manipulator.header.stamp.sec * 1_000_000_000
                 + manipulator.header.stamp.nanosec)
        row = rows[stamp]
        assert manipulator.header.frame_id == 'world'
        # The manipulator's +x face is at x1, the wall's -x face at x2 (the README's table).
        assert manipulator.pose.position.x + 0.5 * manipulator.scale.x == pytest.approx(
            log.states.x1[row], abs=1e-15)
        assert wall.pose.position.x - 0.5 * wall.scale.x == pytest.approx(
            log.states.x2[row], abs=1e-15)


@pytest.mark.ros
@needs_client
def test_bad_clients_leave_the_bridge_serving_and_the_loop_alone(ros, tmp_path):
    """A dropped client, a malformed one, 10 that come and go; then no leak, the loop exact."""
    port = free_port()
    url = f'ws://localhost:{port}'
    bridge = start_bridge(ros, port)
    duration = 10.0
    params = ros_helpers.config_file(3)
    loop = ros_helpers.start_closed_loop(ros, params, mode='lockstep', duration=duration)
    assert bridge_subscribers(ros) == 0  # nobody watches: no DDS reader on the loop
    before = resources(bridge.pid)
    started = time.monotonic()

    # 1. Subscribed, then the TCP connection cut mid-stream.
    with view_client.ViewClient(url, str(tmp_path), 'dropped', spin(ros)) as client:
        subscription = client.subscribe(STATE_TOPIC)
        client.wait_messages(subscription, 20)
        ros.wait_until(lambda: bridge_subscribers(ros) == 1, 10, 'the bridge subscribed')
        client.drop()
        client.wait_event(lambda event: event['event'] == 'close', 10, 'the close')
    ros.wait_until(lambda: bridge_subscribers(ros) == 0, 10,
                   'the bridge releasing /plant/state after the dropped client')

    # 2. Malformed messages: not JSON, a JSON op that does not exist, a subscription to no
    # channel, binary garbage; the same connection then still subscribes and receives.
    with view_client.ViewClient(url, str(tmp_path), 'malformed', spin(ros)) as client:
        client.wait_channel(STATE_TOPIC)
        client.send_text('{this is not json')
        client.send_text('{"op": "explode"}')
        client.send_text('{"op": "subscribe", "subscriptions": [{"id": 7, "channelId": 99999}]}')
        client.send_binary(b'\xff\x00\x01')
        subscription = client.subscribe(STATE_TOPIC)
        client.wait_messages(subscription, 20)
        client.close()
        client.wait_event(lambda event: event['event'] == 'close', 10, 'the close')

    # 3. Ten clients at once, each subscribed; half close cleanly, half are killed.
    clients = [view_client.ViewClient(url, str(tmp_path), f'many-{index}', spin(ros))
               for index in range(10)]
    try:
        subscriptions = [client.subscribe(STATE_TOPIC, timeout=30) for client in clients]
        subscriptions += [client.subscribe(APPLIED_TOPIC, timeout=30) for client in clients]
        for client, subscription in zip(clients, subscriptions):
            client.wait_messages(subscription, 5)
        ros.wait_until(lambda: bridge_subscribers(ros) == 1, 10, 'one bridge subscription')
        for index, client in enumerate(clients):
            if index % 2:
                client.close()
            else:
                client.kill()
    finally:
        for client in clients:
            client.kill()
    ros.wait_until(lambda: bridge_subscribers(ros) == 0
                   and bridge_subscribers(ros, APPLIED_TOPIC) == 0, 10,
                   'the bridge releasing its subscriptions after the 10 clients')
    ros.wait_until(lambda: resources(bridge.pid)[0] <= before[0]
                   and resources(bridge.pid)[1] <= before[1], 10,
                   lambda: f'the fds and threads of the bridge back to {before}: '
                           f'{resources(bridge.pid)}')
    operations = time.monotonic() - started

    # Still serving, and the loop went on exactly as offline.
    with view_client.ViewClient(url, str(tmp_path), 'last', spin(ros)) as client:
        assert client.wait_channel(STATE_TOPIC)['encoding'] == 'cdr'
    final = ros_helpers.tick_ns(int(round(duration * 1000)))
    ros.wait_until(lambda: (ros_helpers.last_stamp(loop.states) or -1) >= final, 60,
                   'the last state')
    ros.wait_until(lambda: (ros_helpers.last_stamp(loop.commands) or -1)
                   >= final - ros_helpers.tick_ns(1), 30, 'the last command')
    ros_helpers.check_lockstep_run(loop, params, duration)
    assert bridge.alive()
    assert bridge.stop() == 0, bridge.describe()  # SIGINT: a clean exit
    print(f'client operations took {operations:.1f} s')


@pytest.mark.ros
def test_graph_period_is_checked_when_set(ros):
    start_bridge(ros, 0)
    client = ros.parameter_client('/bridge')
    refused = ros.set_parameter(client, 'graph_period', 0.0)
    assert not refused.successful and refused.reason == 'graph_period = 0.0 must be > 0'
    refused = ros.set_parameter(client, 'graph_period', -1.0)  # rclpy's range check
    assert not refused.successful and 'graph_period' in refused.reason
    refused = ros.set_parameter(client, 'graph_period', 1)
    assert not refused.successful and 'must be of type float' in refused.reason
    refused = ros.set_parameter(client, 'port', 9000)
    assert not refused.successful
    assert ros.set_parameter(client, 'graph_period', 0.25).successful
    assert ros.get_parameter(client, 'graph_period') == 0.25


@pytest.mark.parametrize('extra, policy', [
    ((), os.SCHED_IDLE),
    (('-p', 'idle_scheduling:=false'), os.SCHED_OTHER),
])
def test_every_thread_of_the_bridge_yields_to_the_loop(ros, extra, policy):
    bridge = start_bridge(ros, 0, *extra)  # ready: its WebSocket server's threads run
    threads = ros_helpers.thread_scheduling(bridge.pid)
    assert len(threads) > 3
    assert {scheduling[0] for scheduling in threads.values()} == {policy}, threads
