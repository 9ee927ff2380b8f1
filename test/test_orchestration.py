"""The ROS-free orchestration pieces: stop signals, child processes and their stop sequence."""

import os
import signal
import sys
import threading
import time

from impact_sim_ros.orchestration.processes import Child, cpu_seconds, stop_children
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
