"""
The ROS-free orchestration pieces: signals, child processes, the readiness rule, the options.

The stop signals, child processes and their stop sequence, the closed loop's readiness rule
(on a fake graph) and the options the verbs make of their arguments.
"""

import os
import signal
import sys
import threading
import time

from impact_sim_ros.cli.main import build_parser
from impact_sim_ros.cli.replay import replay_options
from impact_sim_ros.cli.run import run_options
from impact_sim_ros.errors import CommandError
from impact_sim_ros.orchestration.closed_loop import (
    CONTROLLER_ENDPOINTS, Endpoint, loop_processes, missing_endpoints, PLANT_ENDPOINTS,
    UNKNOWN_NODE)
from impact_sim_ros.orchestration.processes import Child, cpu_seconds, stop_children
from impact_sim_ros.orchestration.replay import _checked, DEFAULT_WINDOW
from impact_sim_ros.signals import ignore, StopSignals
import pytest


class Stop(Exception):
    def __init__(self, number):
        super().__init__(number)
        self.number = number


def test_a_signal_is_a_stop_request_noted_and_restored():
    before = signal.getsignal(signal.SIGTERM)
    with StopSignals() as stop:
        assert not stop.requested and stop.first is None and stop.first_ns == 0
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.requested and not stop.urgent
        assert stop.first == signal.SIGTERM and stop.first_ns > 0
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.urgent and stop.received == [signal.SIGTERM, signal.SIGINT]
    assert signal.getsignal(signal.SIGTERM) is before


def test_raise_as_raises_at_the_first_signal_only():
    with StopSignals(raise_as=Stop) as stop:
        with pytest.raises(Stop) as raised:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)
        assert raised.value.number == signal.SIGINT
        os.kill(os.getpid(), signal.SIGTERM)  # noted, not raised
        assert stop.received == [signal.SIGINT, signal.SIGTERM]


def test_every_raises_each_time_but_never_inside_deferred():
    with StopSignals(raise_as=lambda number: KeyboardInterrupt(), every=True) as stop:
        for _ in range(2):
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1.0)
        done = []
        with pytest.raises(KeyboardInterrupt):
            with stop.deferred():
                os.kill(os.getpid(), signal.SIGTERM)
                done.append('the block ran to its end')
        assert done == ['the block ran to its end']


def test_ignore_leaves_the_signals_ignored():
    with StopSignals():
        ignore()
        os.kill(os.getpid(), signal.SIGINT)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN


IGNORES_SIGINT = ('import signal, sys, time\n'
                  'signal.signal(signal.SIGINT, signal.SIG_IGN)\n'
                  'print("ready", flush=True)\n'
                  'time.sleep(60)\n')
STOPS_ON_SIGINT = ('import sys, time\n'
                   'print("ready", flush=True)\n'
                   'try:\n    time.sleep(60)\n'
                   'except KeyboardInterrupt:\n    print("stopped", file=sys.stderr)\n')


def _started(tmp_path, name, code, **options) -> Child:
    child = Child(name, [sys.executable, '-c', code], str(tmp_path / f'{name}.log'), **options)
    deadline = time.monotonic() + 20.0
    while 'ready' not in child.output():
        assert child.poll() is None and time.monotonic() < deadline, child.output()
        time.sleep(0.02)
    return child


def test_stop_is_sigint_then_sigkill_after_the_timeout(tmp_path, capsys):
    child = _started(tmp_path, 'stubborn', IGNORES_SIGINT)
    started = time.monotonic()
    assert child.stop(timeout=0.5) == -signal.SIGKILL
    assert 0.5 <= time.monotonic() - started < 5.0
    assert child.exit_text() == 'was killed by SIGKILL'
    assert 'did not stop after SIGINT: killing it' in capsys.readouterr().err


def test_a_child_that_obeys_stops_on_sigint_alone(tmp_path):
    child = _started(tmp_path, 'obedient', STOPS_ON_SIGINT, tee=True)
    assert child.stop(timeout=10.0) == 0
    assert child.last_line() == 'stopped'
    assert 'stopped' in child.output()


def test_stop_children_goes_in_reverse_start_order(tmp_path):
    children = [_started(tmp_path, name, STOPS_ON_SIGINT) for name in ('first', 'second')]
    stopped = []
    for child in children:
        original = child.stop

        def stop(timeout, urgent=None, original=original, name=child.name):
            stopped.append(name)
            return original(timeout, urgent)
        child.stop = stop
    stop_children(children, timeout=10.0)
    assert stopped == ['second', 'first']
    assert [child.poll() for child in children] == [0, 0]


def test_a_second_signal_cuts_the_wait_short(tmp_path):
    child = _started(tmp_path, 'stubborn', IGNORES_SIGINT)
    with StopSignals() as stop:
        os.kill(os.getpid(), signal.SIGINT)  # the Ctrl-C that stops the run
        second = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT))
        started = time.monotonic()
        second.start()
        stop_children([child], signals=stop, timeout=30.0)
        second.join()
    assert time.monotonic() - started < 10.0
    assert child.poll() == -signal.SIGKILL


def test_cpu_seconds_of_a_busy_child_grows(tmp_path):
    child = _started(tmp_path, 'busy', 'print("ready", flush=True)\nwhile True: pass\n')
    try:
        first = cpu_seconds(child.pid)
        time.sleep(0.5)
        assert cpu_seconds(child.pid) > first
    finally:
        child.stop(timeout=0.1)
        child.close()
    assert cpu_seconds(child.pid) != cpu_seconds(child.pid)  # nan once it is gone


# -- the readiness rule ------------------------------------------------------------------

class Info:
    def __init__(self, node_name):
        self.node_name = node_name


class FakeGraph:
    """What ``missing_endpoints`` asks of a node: the endpoints' node names per topic."""

    def __init__(self, publishers=None, subscriptions=None):
        self.publishers = publishers or {}
        self.subscriptions = subscriptions or {}

    def get_publishers_info_by_topic(self, topic):
        return [Info(name) for name in self.publishers.get(topic, ())]

    def get_subscriptions_info_by_topic(self, topic):
        return [Info(name) for name in self.subscriptions.get(topic, ())]


class Matched:
    def __init__(self, count):
        self.count = count

    def get_publisher_count(self):
        return self.count


class Client:
    def __init__(self, ready):
        self.ready = ready

    def service_is_ready(self):
        return self.ready


def _loop_graph(**replace):
    publishers = {'/plant/state': ['plant'], '/plant/applied': ['plant'],
                  '/controller/command': ['controller'], '/diagnostics': ['plant', 'controller']}
    subscriptions = {'/plant/state': ['controller']}
    for topic, names in replace.items():
        publishers[topic.replace('_', '/')] = names
    return FakeGraph(publishers, subscriptions)


def test_the_loop_is_ready_when_every_endpoint_shows_by_node_name():
    endpoints = (*PLANT_ENDPOINTS, *CONTROLLER_ENDPOINTS)
    assert missing_endpoints(_loop_graph(), endpoints) == []
    assert missing_endpoints(_loop_graph(), endpoints, [('matched', Matched(1))],
                             [('/plant/pause', Client(True))]) == []
    assert missing_endpoints(FakeGraph(), endpoints) == [str(endpoint) for endpoint in endpoints]


def test_what_is_missing_is_named_in_order():
    graph = _loop_graph(_diagnostics=['plant'])
    missing = missing_endpoints(graph, (*PLANT_ENDPOINTS, *CONTROLLER_ENDPOINTS),
                                [('this node matched', Matched(0)), ('other', Matched(2))],
                                [('/plant/pause', Client(False))])
    assert missing == ['publisher of /controller on /diagnostics', 'this node matched',
                       'service /plant/pause']


def test_an_endpoint_of_an_unnamed_node_stands_in_for_one_expected_endpoint():
    expected = (Endpoint('/diagnostics', 'publisher', 'plant'),
                Endpoint('/diagnostics', 'publisher', 'controller'),
                Endpoint('/diagnostics', 'publisher', 'recorder'))
    graph = FakeGraph({'/diagnostics': ['plant', UNKNOWN_NODE]})
    assert missing_endpoints(graph, expected) == ['publisher of /recorder on /diagnostics']
    # Another node's endpoint stands in for none.
    graph = FakeGraph({'/diagnostics': ['plant', 'probe', 'other']})
    assert len(missing_endpoints(graph, expected)) == 2


# -- the verbs' options ------------------------------------------------------------------

def test_run_options_are_the_arguments():
    args = build_parser().parse_args(['run', '--case', '3', '--duration', '2', '--mode',
                                      'realtime', '--rate', '500', '--out', 'here', '-v'])
    options = run_options(args)
    assert options.scenario.name == 'case3' and options.params_file is None
    assert (options.out, options.duration, options.mode, options.rate) == (
        'here', 2.0, 'realtime', 500.0)
    assert (options.realtime_priority, options.max_command_delay, options.verbose) == (
        0, None, True)


@pytest.mark.parametrize('mode, idle', [('realtime', 'true'), ('lockstep', 'false')])
def test_the_scene_yields_the_cpu_only_in_realtime(mode, idle):
    # A lockstep loop may leave no CPU spare, and its recording must have every frame.
    args = build_parser().parse_args(['run', '--case', '3', '--mode', mode, '--scene'])
    options = run_options(args)
    processes = loop_processes(options, options.scenario, '/nowhere/params.yaml')
    scene = next(process for process in processes if process.name == 'scene')
    assert f'idle_scheduling:={idle}' in scene.ros_arguments


def test_replay_options_and_their_defaults():
    parse = build_parser().parse_args
    options = replay_options(parse(['replay', 'log.mcap', '--fast']))
    assert options.log == 'log.mcap' and options.rate_scale == 0.0
    assert _checked(options) == (1, DEFAULT_WINDOW)
    assert _checked(replay_options(parse(['replay', 'log.mcap']))) == (0, DEFAULT_WINDOW)
    paced = replay_options(parse(['replay', 'log.mcap', '--topics', '/plant/state',
                                  '--pace-topic', '/controller/command', '--window', '7',
                                  '--wait-for', '3']))
    assert _checked(paced) == (3, 7)
    for argv, message in ((['--window', '7'], '--window needs --pace-topic'),
                          (['--pace-topic', '/a', '--window', '100000'], 'at most the queue'),
                          (['--topics', '/a', '--pace-topic', '/a'], 'is replayed too')):
        with pytest.raises(CommandError, match=message):
            _checked(replay_options(parse(['replay', 'log.mcap', *argv])))


def test_two_outputs_naming_one_file_are_refused(tmp_path):
    from impact_sim_ros.errors import CommandError
    from impact_sim_ros.orchestration.inputs import prepare_outputs

    same = str(tmp_path / 'a.png')
    with pytest.raises(CommandError, match=f'--out and --plot name the same file {same}'):
        prepare_outputs([('--out', same, None), ('--plot', same, '.png')])
    prepare_outputs([('--out', str(tmp_path / 'a.csv'), None), ('--plot', same, '.png'),
                     ('--json', None, None)])
    with pytest.raises(CommandError, match='must end in .png'):
        prepare_outputs([('--plot', str(tmp_path / 'a.csv'), '.png')])


def test_an_unanswered_resume_is_sent_again(monkeypatch):
    """A lost service response must not end the run: the resume is re-sent."""
    from types import SimpleNamespace

    from impact_sim_ros.orchestration import closed_loop
    from impact_sim_ros.signals import StopSignals

    class Future:
        def __init__(self, answered):
            self.answered = answered

        def done(self):
            return self.answered

        def result(self):
            return SimpleNamespace(success=True, message='running at t = 0 s')

    sent = []

    def call_async(request):
        sent.append(request)
        return Future(answered=len(sent) > 1)  # the first response is lost

    monitor = SimpleNamespace(
        _set_bool=SimpleNamespace(Request=lambda data: ('SetBool', data)),
        pause_client=SimpleNamespace(call_async=call_async), spin_once=lambda: None)
    monkeypatch.setattr(closed_loop, 'RESUME_RESEND', 0.01)
    closed_loop.resume_plant(monitor, [], StopSignals())
    assert sent == [('SetBool', False), ('SetBool', False)]
