"""
A real Foxglove WebSocket client for the tests: ``foxglove_client/client.cjs`` under Node.

The client is ``@foxglove/ws-protocol`` 0.8's ``FoxgloveClient`` over the ``ws`` package,
installed by ``foxglove_client/install.sh`` into a cache outside the clone (``.ci/run`` does
it; the tests skip, saying so, when node or the modules are absent). ``ViewClient`` drives one
connection: commands go to the script's stdin, its events (JSON lines) are read by a thread
into ``events``, the messages decoded into a list per subscription, so that a wait costs as
little at the 1000th message as at the first. Every wait polls with a deadline and calls
``idle`` in between: a test's probe node spins there, or it falls behind the loop. The process
is stopped by its id (SIGKILL of its pid) when the test leaves the ``with`` block, also on
failure.

``decode(channel, data)`` decodes a message with the schema the channel advertised (mcap_ros2's
decoder generated from that ``ros2msg`` text), so a test also proves the schema complete.
"""

import base64
import json
import os
import shutil
import signal
import subprocess
import threading
import time
from typing import Callable, Dict, List, NamedTuple, Optional

HERE = os.path.dirname(os.path.abspath(__file__))
CLIENT_DIR = os.path.join(HERE, 'foxglove_client')
SCRIPT = os.path.join(CLIENT_DIR, 'client.cjs')
INSTALL = os.path.join(CLIENT_DIR, 'install.sh')
MODULES_VARIABLE = 'IMPACT_SIM_FOXGLOVE_CLIENT_DIR'


def install_dir() -> str:
    """Return where install.sh puts the client's node_modules (the same rule as install.sh)."""
    configured = os.environ.get(MODULES_VARIABLE)
    if configured:
        return configured
    cache = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return os.path.join(cache, 'impact_sim_ros', 'foxglove-client')


def missing() -> Optional[str]:
    """Return why the Node client cannot run here, or None."""
    if shutil.which('node') is None:
        return 'node is not on PATH (the Foxglove client tests need Node.js and npm)'
    modules = os.path.join(install_dir(), 'node_modules')
    for package in ('@foxglove/ws-protocol', 'ws'):
        if not os.path.isfile(os.path.join(modules, package, 'package.json')):
            return (f'{package} is not installed in {modules}: run '
                    f'test/foxglove_client/install.sh (as .ci/run does)')
    return None


class Message(NamedTuple):
    log_time: int
    data: bytes
    arrival: float  # time.monotonic() in the test process


class ViewClient:
    """One connection of the Node client to ``url``; a context manager that kills it at exit."""

    def __init__(self, url: str, log_dir: str, name: str = 'client',
                 idle: Optional[Callable[[], None]] = None, count_only: bool = False):
        self.url = url
        # What a wait does between two looks: by default sleep; a test with a probe node must
        # spin it instead (Harness: its queues would overflow at the loop's rate).
        self.idle = idle or (lambda: time.sleep(0.01))
        self.log_path = os.path.join(log_dir, f'{name}.log')
        # Every event but the messages, in order; the messages by subscription, decoded once
        # by the reader: a wait must cost the same at the 1000th message as at the first (a
        # test's probe spins between two looks, and it falls behind the loop otherwise).
        self.events: List[dict] = []
        self._messages: Dict[int, List[Message]] = {}
        self.lock = threading.Lock()
        env = dict(os.environ, NODE_PATH=os.path.join(install_dir(), 'node_modules'))
        with open(self.log_path, 'ab') as log:
            self.process = subprocess.Popen(
                ['node', SCRIPT, url, *(['--count-only'] if count_only else [])],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                stderr=log, env=env)
        self.pid = self.process.pid
        self.reader = threading.Thread(target=self._read, daemon=True, name=f'{name}-reader')
        self.reader.start()

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.kill()
        return False

    def _read(self) -> None:
        for line in self.process.stdout:
            event = json.loads(line)
            arrival = time.monotonic()
            if event['event'] == 'message':
                message = Message(int(event['logTime']), base64.b64decode(event['data']),
                                  arrival)
                with self.lock:
                    self._messages.setdefault(event['subscription'], []).append(message)
                continue
            event['arrival'] = arrival
            with self.lock:
                self.events.append(event)

    # -- commands --

    def send(self, **command) -> None:
        self.process.stdin.write((json.dumps(command) + '\n').encode())
        self.process.stdin.flush()

    def subscribe(self, topic: str, timeout: float = 20.0) -> int:
        """Subscribe to the channel of ``topic`` once advertised; return the subscription id."""
        channel = self.wait_channel(topic, timeout)
        self.send(op='subscribe', channel=channel['id'])
        event = self.wait_event(lambda event: event['event'] == 'subscribed'
                                and event['channel'] == channel['id'], timeout,
                                f'the subscription to {topic}')
        return event['subscription']

    def unsubscribe(self, subscription: int) -> int:
        """
        Unsubscribe; return time.time_ns() when the request went out.

        The wall clock: a message's log time is the bridge's DDS reception time, on the same
        clock of the same machine.
        """
        sent_ns = time.time_ns()
        self.send(op='unsubscribe', subscription=subscription)
        return sent_ns

    def send_text(self, text: str) -> None:
        self.send(op='send_text', text=text)

    def send_binary(self, data: bytes) -> None:
        self.send(op='send_binary', hex=data.hex())

    def counts(self, timeout: float = 10.0) -> Dict[int, int]:
        """Return the messages received so far per subscription (also with ``count_only``)."""
        asked = len(self.snapshot())
        try:
            closed = any(event['event'] == 'close' for event in self.snapshot())
            if not closed:
                self.send(op='stats')
        except BrokenPipeError:
            closed = True
        if closed or self.process.poll() is not None:
            # Closed: the counts it wrote out at the close are the last.
            self.process.wait(timeout)
            self.reader.join(timeout=2.0)
            stats = [event for event in self.snapshot() if event['event'] == 'stats']
            if not stats:
                raise AssertionError(f'{self.url}: the client ended without its counts')
            return {int(key): value for key, value in stats[-1]['messages'].items()}
        event = self.wait_event(lambda event: event['event'] == 'stats', timeout, 'the counts',
                                start=asked)
        return {int(key): value for key, value in event['messages'].items()}

    def close(self) -> None:
        """Close the connection cleanly (a close frame)."""
        self.send(op='close')

    def drop(self) -> None:
        """Cut the TCP connection without a close frame, as a crashed viewer would."""
        self.send(op='drop')

    def kill(self) -> None:
        """Stop the process by its id (SIGKILL) and reap it."""
        if self.process.poll() is None:
            os.kill(self.pid, signal.SIGKILL)
        self.process.wait()
        self.reader.join(timeout=2.0)
        self.process.stdout.close()
        if self.process.stdin:
            try:
                self.process.stdin.close()
            except BrokenPipeError:
                pass

    # -- what came --

    def snapshot(self) -> List[dict]:
        with self.lock:
            return list(self.events)

    def log(self) -> str:
        try:
            with open(self.log_path, encoding='utf-8', errors='replace') as stream:
                return stream.read()[-3000:]
        except OSError:
            return ''

    def wait_event(self, predicate: Callable[[dict], bool], timeout: float, what: str,
                   start: int = 0) -> dict:
        """Return the first event from index ``start`` on that satisfies ``predicate``."""
        deadline = time.monotonic() + timeout
        checked = start
        while True:
            with self.lock:
                new = self.events[checked:]
            for event in new:
                if predicate(event):
                    return event
            checked += len(new)
            if time.monotonic() > deadline or self.process.poll() is not None:
                if self.process.poll() is not None:
                    # Events the reader had not taken yet.
                    self.reader.join(timeout=2.0)
                    for event in self.snapshot()[checked:]:
                        if predicate(event):
                            return event
                raise AssertionError(
                    f'{self.url}: timed out after {timeout:g} s waiting for {what} (client '
                    f'exit code {self.process.poll()}); last events '
                    f'{[event["event"] for event in self.snapshot()[-10:]]}\n{self.log()}')
            self.idle()

    def channels(self) -> Dict[str, dict]:
        """Return the channels advertised and not withdrawn, by topic."""
        by_id: Dict[int, dict] = {}
        for event in self.snapshot():
            if event['event'] == 'advertise':
                by_id.update({channel['id']: channel for channel in event['channels']})
            elif event['event'] == 'unadvertise':
                for channel_id in event['channels']:
                    by_id.pop(channel_id, None)
        return {channel['topic']: channel for channel in by_id.values()}

    def wait_channel(self, topic: str, timeout: float = 20.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            channel = self.channels().get(topic)
            if channel is not None:
                return channel
            if time.monotonic() > deadline or self.process.poll() is not None:
                raise AssertionError(f'{self.url}: no channel {topic} advertised after '
                                     f'{timeout:g} s; have {sorted(self.channels())}\n'
                                     f'{self.log()}')
            self.idle()

    def messages(self, subscription: int) -> List[Message]:
        """Return the messages of ``subscription`` so far, in arrival order."""
        with self.lock:
            return list(self._messages.get(subscription, ()))

    def message_count(self, subscription: int) -> int:
        with self.lock:
            return len(self._messages.get(subscription, ()))

    def wait_messages(self, subscription: int, count: int, timeout: float = 20.0
                      ) -> List[Message]:
        deadline = time.monotonic() + timeout
        while True:
            if self.message_count(subscription) >= count:
                return self.messages(subscription)
            if time.monotonic() > deadline or self.process.poll() is not None:
                messages = self.messages(subscription)
                raise AssertionError(f'{self.url}: {len(messages)} of {count} messages on '
                                     f'subscription {subscription} after {timeout:g} s\n'
                                     f'{self.log()}')
            self.idle()


_decoders: Dict[tuple, Callable] = {}


def decode(channel: dict, data: bytes):
    """Decode ``data`` with the ``ros2msg`` schema that ``channel`` advertised."""
    from mcap_ros2._dynamic import generate_dynamic

    key = (channel['schemaName'], channel['schema'])
    if key not in _decoders:
        _decoders[key] = generate_dynamic(channel['schemaName'], channel['schema'])
    return _decoders[key][channel['schemaName']](data)
