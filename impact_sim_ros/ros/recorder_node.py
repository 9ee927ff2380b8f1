"""
The recorder node: the loop's topics into one MCAP file that ``ros2 bag`` and Foxglove open.

Subscribes, serialized (``raw=True``: no message is deserialized), to ``topics`` (default
/plant/state, /controller/command, /plant/applied, /clock, /diagnostics, /parameter_events)
and writes ``output`` as rosbag2_storage_mcap does (``impact_sim_ros.bag.writer``), plus
rosbag2's ``metadata.yaml`` beside it (``metadata_yaml``), which makes the folder a rosbag2 bag.

Self-describing. At the start the full parameter sets of ``plant_node`` and
``controller_node`` are fetched through their parameter services (list_parameters, then
get_parameters) and stored as the metadata record ``impact_sim_ros.parameters``: keys
``plant.<name>`` and ``controller.<name>``, values as text (floats as ``repr``). Every later
change is in the recorded ``/parameter_events``.

Ready. The recorder creates its ``/diagnostics`` publisher only once that record is on disk and
its subscriptions have matched their publishers (``_unmatched_topics``): every publisher of a
recorded topic the graph shows with a compatible QoS, and at least one of the states and the
clock when it fetched the plant's parameters, of the commands when it fetched the controller's,
and of the scene node's markers and energy with ``wait_for_scene`` (``impact-sim run --scene``,
which records them too). ``impact-sim run`` waits for that publisher before it starts the loop.
A parameter service answering is not enough: a node creates its parameter services before its
own publishers, and discovery announces them in that order, so the recorder may have heard from
the controller's services and not yet from its command publisher (a test once lost the first
second of commands that way on a loaded machine). Topics whose type is not known (not one of
the loop's) are subscribed once the graph shows their type.

Nothing lost, little work per message. The subscriptions are in a callback group that the
executor never puts in its wait set (``lifecycle.PolledGroup``): rclpy's executor takes one
message per wait of its whole wait set, far more work than the message itself, so a timer polls
them every ``POLL_PERIOD`` s and takes every queued message in a row with the executor's own call
(``Subscription.handle.take_message``). Each message only goes into the open batch as (topic,
DDS reception time, bytes). A batch is handed to a writer thread (which turns it into an MCAP
chunk, compresses it, writes it and flushes the file) when its oldest message is
``chunk_duration`` old, checked at every message taken and by a timer, so an idle recorder
flushes too. A SIGKILL thus loses at most the batch being collected (``chunk_duration`` plus a
poll period), the one being written, and what DDS had not delivered yet. The subscriptions
are reliable (best effort only for a topic whose every publisher offers best effort when it is
subscribed) with ``queue_depth`` messages of history, so the recorder may stall that long
without loss. SIGINT and SIGTERM (a second one: no waiting) stop it cleanly: it first takes
what DDS received before the signal (until every active topic delivered a message received
after it, or none came for ``DRAIN_IDLE`` s, at most ``DRAIN_LIMIT`` s), then writes the last
chunk, the counts, the summary and ``metadata.yaml``, and logs the number of messages per
topic. The counts are in its diagnostics too.

An output that cannot be created (or exists: nothing is overwritten) is one line on stderr
and exit code 1.
"""

import os
import sys
import threading
import time
import traceback
from typing import Dict, List, Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from impact_sim_ros.bag.writer import BAG_METADATA_FILE, COMPRESSIONS, McapRecording
from impact_sim_ros.contract import (
    APPLIED_TOPIC, CLOCK_TOPIC, COMMAND_TOPIC, DIAGNOSTICS_TOPIC, ENERGY_TOPIC, MARKERS_TOPIC,
    PARAMETER_EVENTS_TOPIC, PARAMETERS_METADATA, STATE_TOPIC, TOPIC_TYPES)
from impact_sim_ros.errors import ImpactSimError, ParameterError, RecorderError
from impact_sim_ros.ros.entry import stop_requested
from impact_sim_ros.ros.messages import INTERFACE_KINDS, message_class
from impact_sim_ros.ros.parameters import declare, ParameterSpec, validate_change
from impact_sim_ros.ros.recording import ChunkWriter, ParameterFetch, qos_of
from impact_sim_ros.ros.support import diagnostics, PolledGroup
from impact_sim_ros.signals import StopSignals
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

DEFAULT_TOPICS = (STATE_TOPIC, COMMAND_TOPIC, APPLIED_TOPIC, CLOCK_TOPIC, DIAGNOSTICS_TOPIC,
                  PARAMETER_EVENTS_TOPIC)
# Types of the loop's topics, so that they are subscribed before any publisher exists.
KNOWN_TYPES = TOPIC_TYPES
# What the plant and the controller publish for the loop, by the prefix of their parameters:
# the recorder is ready only once it has matched a publisher of each that it records.
LOOP_PUBLISHED_TYPES = {
    'plant': (KNOWN_TYPES[STATE_TOPIC], KNOWN_TYPES[APPLIED_TOPIC], KNOWN_TYPES[CLOCK_TOPIC]),
    'controller': (KNOWN_TYPES[COMMAND_TOPIC],),
}
# What the scene node publishes (``wait_for_scene``).
SCENE_PUBLISHED_TYPES = (KNOWN_TYPES[MARKERS_TOPIC], KNOWN_TYPES[ENERGY_TOPIC])
SPECS = (
    ParameterSpec('output', 'recording.mcap',
                  'the MCAP file to write (relative to the working directory; missing folders '
                  'are created; an existing file is never overwritten)', '', '', None,
                  read_only=True),
    ParameterSpec('topics', list(DEFAULT_TOPICS), 'the topics to record', '', '', None,
                  read_only=True),
    ParameterSpec('compression', 'zstd', 'chunk compression', '', '', None, read_only=True,
                  choices=tuple(COMPRESSIONS)),
    ParameterSpec('chunk_duration', 1.0,
                  'a chunk is written when its oldest message is this old: what a crash can '
                  'lose', 's', '', '> 0'),
    ParameterSpec('queue_depth', 10000,
                  'history depth of each subscription: messages that may wait for the recorder',
                  '', '', '> 0', read_only=True),
    ParameterSpec('plant_node', '/plant',
                  'node whose parameters are stored as plant.<name> ("" for none)', '', '',
                  None, read_only=True),
    ParameterSpec('controller_node', '/controller',
                  'node whose parameters are stored as controller.<name> ("" for none)', '', '',
                  None, read_only=True),
    ParameterSpec('wait_for_scene', False,
                  "ready only once a publisher of the scene node's markers and energy is "
                  'matched (when they are recorded: `impact-sim run --scene`)', '', '', None,
                  read_only=True),
    ParameterSpec('metadata_yaml', True,
                  "write rosbag2's metadata.yaml beside the file (unless one exists)", '', '',
                  None, read_only=True),
)
SPEC_BY_NAME = {spec.name: spec for spec in SPECS}
# Wall-clock periods and limits [s].
FLUSH_CHECK_PERIOD = 0.05
STARTUP_PERIOD = 0.1
DIAGNOSTICS_PERIOD = 1.0
WAITING_LOG_PERIOD = 5.0
SPIN_PERIOD = 0.1
# The subscriptions are polled this often [s]; a poll takes at most TAKE_LIMIT messages of a
# topic (queue_depth bounds what may wait between polls).
POLL_PERIOD = 0.01
TAKE_LIMIT = 5000
DRAIN_IDLE = 0.1
DRAIN_LIMIT = 3.0
# A topic is still active at the stop if it delivered a message this recently [s].
DRAIN_ACTIVE = 1.0


class RecorderNode(Node):
    """Record serialized messages into an MCAP file (``impact_sim_ros.bag.writer``)."""

    def __init__(self, **kwargs):
        super().__init__('recorder', **kwargs)
        values = declare(self, SPECS)
        self.chunk_ns = int(values['chunk_duration'] * 1e9)
        names = []
        for topic in values['topics']:
            try:
                names.append(self.resolve_topic_name(topic))
            except Exception as error:
                raise ParameterError(f'topics: {topic!r} is not a valid topic name: '
                                     f'{str(error).splitlines()[0]}') from None
        self.output = os.path.abspath(values['output'] or 'recording.mcap')
        self.recording = self._open(self.output, values['compression'])
        try:
            self._set_up(values, names)
        except BaseException:
            # No half-made recording is left behind.
            self.recording.abort()
            os.remove(self.output)
            raise

    def _set_up(self, values, names) -> None:
        self.metadata_yaml = bool(values['metadata_yaml'])
        beside = os.path.join(os.path.dirname(self.output), BAG_METADATA_FILE)
        if self.metadata_yaml and os.path.lexists(beside):
            self.get_logger().warn(f'{beside} exists: it is left alone and no metadata.yaml '
                                   'is written for this recording')
            self.metadata_yaml = False
        self.lock = threading.Lock()
        self.writer = ChunkWriter(self.recording, self.lock)
        self.writer.start()
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        # The topics: key -> name, type; the batch and the counters are indexed by key.
        self.names: List[str] = []
        self.types: List[Optional[str]] = []
        self.counts: List[int] = []
        self.last_received: List[int] = []
        self.polled: list = []
        self.polled_group = PolledGroup()
        self.depth = values['queue_depth']
        self._batch: list = []
        self._batch_start = 0
        self._unregistered: set = set()
        for name in dict.fromkeys(names):
            key = len(self.names)
            self.names.append(name)
            self.types.append(None)
            self.counts.append(0)
            self.last_received.append(0)
            if name in KNOWN_TYPES:
                self._subscribe(key, KNOWN_TYPES[name])
        # After the subscriptions (see the module docstring: ready means matched).
        self.wait_for_scene = bool(values['wait_for_scene'])
        self.fetches = [ParameterFetch(self, remote, prefix) for remote, prefix in (
            (values['plant_node'], 'plant'), (values['controller_node'], 'controller'))
            if remote]
        self.diagnostics_publisher = None
        self.parameters_stored = False
        self.started_at = time.monotonic()
        self.last_waiting_log = self.started_at
        self.window = (time.monotonic(), 0)
        self.failed: Optional[str] = None
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(POLL_PERIOD, self.poll, clock=steady)
        self.create_timer(FLUSH_CHECK_PERIOD, self._on_flush_timer, clock=steady)
        self.startup_timer = self.create_timer(STARTUP_PERIOD, self._on_startup, clock=steady)
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics, clock=steady)
        self.get_logger().info(
            f'recording {", ".join(self.names)} into {self.output} ({values["compression"]}, '
            f'chunks of at most {values["chunk_duration"]:g} s)')

    # -- set-up ---------------------------------------------------------------------------

    @staticmethod
    def _open(path: str, compression: str) -> McapRecording:
        if os.path.isdir(path):
            raise RecorderError(f'output {path}: is a directory')
        folder = os.path.dirname(path)
        try:
            os.makedirs(folder, exist_ok=True)
        except FileExistsError:
            raise RecorderError(f'output {path}: {folder} is not a directory') from None
        except OSError as error:
            raise RecorderError(f'output {path}: cannot create its folder: '
                                f'{error.strerror or error}') from None
        try:
            return McapRecording(path, compression)
        except FileExistsError:
            raise RecorderError(f'output {path}: exists already (a recording is never '
                                'overwritten): choose another file') from None
        except OSError as error:
            raise RecorderError(f'output {path}: cannot create the file: '
                                f'{error.strerror or error}') from None

    def _subscribe(self, key: int, type_name: str) -> None:
        name = self.names[key]
        reliability = ReliabilityPolicy.RELIABLE
        offers = self.get_publishers_info_by_topic(name)
        if offers and all(info.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
                          for info in offers):
            reliability = ReliabilityPolicy.BEST_EFFORT
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.depth,
                         reliability=reliability, durability=DurabilityPolicy.VOLATILE)
        subscription = self.create_subscription(
            message_class(type_name, INTERFACE_KINDS), name, self._never_called, qos, raw=True,
            callback_group=self.polled_group)
        self.polled.append((key, subscription))
        self.types[key] = type_name
        self._unregistered.add(key)

    @staticmethod
    def _never_called(data, info):
        """Stand in for a callback: the executor never runs those of polled subscriptions."""

    def poll(self) -> int:
        """
        Take every message queued for the subscriptions into the batch; return how many.

        What the executor does for one message per wait of its whole wait set (far more work
        than the message) is done here for all queued messages in a row: take them with
        ``Subscription.handle.take_message`` (the executor's own call), at most TAKE_LIMIT per
        topic and poll. The receive time is the DDS reception time (system clock), or
        time.time_ns() where an RMW has none.
        """
        time_ns = time.time_ns
        chunk_ns = self.chunk_ns
        total = 0
        for key, subscription in self.polled:
            taken = 0
            received = 0
            handle = subscription.handle
            try:
                with handle:
                    take = handle.take_message
                    message_type = subscription.msg_type
                    batch = self._batch
                    while taken < TAKE_LIMIT:
                        result = take(message_type, True)
                        if result is None:
                            break
                        received = result[1]['received_timestamp'] or time_ns()
                        if not batch:
                            self._batch_start = received
                        batch.append((key, received, result[0]))
                        taken += 1
                        if received - self._batch_start >= chunk_ns:
                            self.counts[key] += taken
                            total += taken
                            taken = 0
                            self._hand_off()
                            batch = self._batch
            except InvalidHandle:
                continue
            if taken:
                self.counts[key] += taken
                total += taken
            if received:
                self.last_received[key] = received
        return total

    def _validate_parameters(self, parameters):
        return validate_change(parameters, SPEC_BY_NAME, describe=self.describe_parameter)

    def _apply_parameters(self, parameters):
        for parameter in parameters:
            if parameter.name == 'chunk_duration':
                self.chunk_ns = int(parameter.value * 1e9)

    # -- batches and chunks ---------------------------------------------------------------

    def _register_topics(self, all_subscribed: bool = False) -> None:
        """Queue the channel of each topic with messages (or all, at the end) for the writer."""
        for key in sorted(self._unregistered):
            if not (self.counts[key] or all_subscribed):
                continue
            try:
                offers = self.get_publishers_info_by_topic(self.names[key])
            except Exception:  # the context is gone (an external shutdown)
                offers = []
            type_hash = next((str(info.topic_type_hash) for info in offers
                              if info.topic_type == self.types[key]), '')
            self.writer.items.put(('topic', key, self.names[key], self.types[key],
                                   [qos_of(info) for info in offers], type_hash))
            self._unregistered.discard(key)

    def _hand_off(self) -> None:
        batch = self._batch
        self._batch = []
        if self._unregistered:
            self._register_topics()
        self.writer.items.put(('batch', batch))

    def _on_flush_timer(self) -> None:
        if self._batch and time.time_ns() - self._batch_start >= self.chunk_ns:
            self._hand_off()
        if self.writer.error is not None and self.failed is None:
            self.failed = f'cannot write {self.output}: {self.writer.error}'
            self.get_logger().error(self.failed)

    # -- start-up: the parameter record, then ready ---------------------------------------

    def _on_startup(self) -> None:
        for key, name in enumerate(self.names):
            if self.types[key] is None:
                found = dict(self.get_topic_names_and_types()).get(name)
                if found:
                    try:
                        self._subscribe(key, found[0])
                        self.get_logger().info(f'subscribed to {name} ({found[0]})')
                    except (ImportError, AttributeError, ValueError) as error:
                        self.get_logger().warn(f'cannot record {name} ({found[0]}): {error}',
                                               throttle_duration_sec=10.0)
        if self.diagnostics_publisher is not None:
            if all(self.types):
                self.startup_timer.cancel()
            return
        if not self.parameters_stored:
            pending = [fetch for fetch in self.fetches if not fetch.poll()]
            if pending:
                self._log_waiting(', '.join(fetch.waiting_for for fetch in pending)
                                  + ' (the start parameters of the recording)')
                return
            if not self._store_parameters():
                return
        unmatched = self._unmatched_topics()
        if unmatched:
            self._log_waiting('publishers to match: ' + ', '.join(unmatched))
            return
        self.diagnostics_publisher = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC,
                                                           10)
        stored = ', '.join(f'{fetch.remote} ({len(fetch.values)})' for fetch in self.fetches)
        self.get_logger().info(f'ready after {time.monotonic() - self.started_at:.2f} s; '
                               f'parameters stored: {stored or "none"}')

    def _log_waiting(self, what: str) -> None:
        now = time.monotonic()
        if now - self.last_waiting_log > WAITING_LOG_PERIOD:
            self.last_waiting_log = now
            self.get_logger().info(f'waiting for {what}')

    def _store_parameters(self) -> bool:
        values: Dict[str, str] = {}
        for fetch in self.fetches:
            values.update(fetch.values)
            self.destroy_client(fetch.list_client)
            self.destroy_client(fetch.get_client)
        if values:
            try:
                with self.lock:
                    self.recording.add_metadata(PARAMETERS_METADATA, values)
            except OSError as error:
                self.failed = f'cannot write {self.output}: {error.strerror or error}'
                self.get_logger().error(self.failed)
                return False
        self.parameters_stored = True
        return True

    def _unmatched_topics(self) -> List[str]:
        """
        Return the recorded topics whose publishers are not all matched yet (see "Ready").

        A topic is matched when its subscription has matched at least as many publishers as
        the graph shows with a compatible QoS, and at least one if a fetched node is the loop's
        publisher of its type (the plant's states and clock, the controller's commands), or,
        with ``wait_for_scene``, the scene node is (its markers and energy).
        """
        expected = set()
        for fetch in self.fetches:
            expected.update(LOOP_PUBLISHED_TYPES.get(fetch.prefix, ()))
        if self.wait_for_scene:
            expected.update(SCENE_PUBLISHED_TYPES)
        unmatched = []
        for key, subscription in self.polled:
            name = self.names[key]
            matched = subscription.get_publisher_count()
            # A best-effort publisher never matches a reliable subscription.
            reliable = subscription.qos_profile.reliability == ReliabilityPolicy.RELIABLE
            compatible = sum(
                1 for info in self.get_publishers_info_by_topic(name)
                if not reliable or info.qos_profile.reliability == ReliabilityPolicy.RELIABLE)
            needed = max(compatible, int(self.types[key] in expected))
            if matched < needed:
                unmatched.append(f'{name} ({matched} of {needed})')
        return unmatched

    # -- diagnostics ----------------------------------------------------------------------

    def _publish_diagnostics(self) -> None:
        if self.diagnostics_publisher is None:
            return
        now = time.monotonic()
        total = sum(self.counts)
        window_start, window_total = self.window
        rate = (total - window_total) / max(now - window_start, 1e-9)
        self.window = (now, total)
        backlog = self.writer.items.qsize()
        level = DiagnosticStatus.OK
        message = 'recording'
        if self.failed:
            level, message = DiagnosticStatus.ERROR, self.failed
        elif backlog > 2:
            level, message = DiagnosticStatus.WARN, f'the writer is {backlog} chunks behind'
        figures = {'output': self.output, 'messages': total, 'message_rate_hz': rate,
                   'chunks_written': self.recording.chunks, 'bytes_written': self.recording.size,
                   'writer_backlog_chunks': backlog, 'writer_busy_s': self.writer.busy_s}
        figures.update({f'count {name}': count for name, count in zip(self.names, self.counts)})
        self.diagnostics_publisher.publish(diagnostics(self, level, message, figures))

    # -- the end --------------------------------------------------------------------------

    def take_remaining(self, executor, stop_ns: int, stop) -> None:
        """
        Take what DDS received before ``stop_ns`` (the stop signal's time).

        Done when every topic still active at the stop delivered a message received after it,
        when nothing came for DRAIN_IDLE s, after DRAIN_LIMIT s, or at a second signal.
        """
        active = [key for key, last in enumerate(self.last_received)
                  if last and stop_ns - last < DRAIN_ACTIVE * 1e9]
        deadline = time.monotonic() + DRAIN_LIMIT
        while not stop.urgent:
            if all(self.last_received[key] > stop_ns for key in active):
                return
            newest = max([stop_ns, *self.last_received])
            if time.time_ns() - newest > DRAIN_IDLE * 1e9:
                return
            if time.monotonic() > deadline:
                self.get_logger().warn(f'stopped taking messages after {DRAIN_LIMIT:g} s')
                return
            if not self.poll():
                executor.spin_once(timeout_sec=POLL_PERIOD)

    def finish(self) -> int:
        """Write the rest, the summary and metadata.yaml; log the counts; return the exit code."""
        if self.recording.closed:
            return 0 if self.failed is None else 1
        if self._batch:
            self._hand_off()
        self._register_topics(all_subscribed=True)
        self.writer.stop()
        if self.writer.error is not None and self.failed is None:
            self.failed = f'cannot write {self.output}: {self.writer.error}'
        try:
            with self.lock:
                beside = self.recording.close(metadata_yaml=self.metadata_yaml)
        except Exception as error:  # disk full, a vanished folder
            reason = getattr(error, 'strerror', None) or error
            self.failed = self.failed or f'cannot finish {self.output}: {reason}'
            beside = None
        counts = ', '.join(f'{name} {count}' for name, count in zip(self.names, self.counts))
        size = os.path.getsize(self.output) if os.path.exists(self.output) else 0
        also = f' and {beside}' if beside else ''
        line = (f'wrote {self.output}{also}: {sum(self.counts)} messages ({counts}); '
                f'{self.recording.chunks} chunks, {size} bytes')
        if self.failed:
            self.get_logger().error(f'{self.failed}; {line}')
            return 1
        self.get_logger().info(line)
        return 0


def main(args=None):
    # Not lifecycle.spin_node: rclpy's signal handlers would shut the context down at once,
    # and the messages DDS still holds for the recorder would be lost instead of written.
    stop = StopSignals().install()
    if stop_requested():
        return 0  # before the recorder's own handlers were in place
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    executor = None
    code = 0
    try:
        node = RecorderNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.requested and node.failed is None:
            executor.spin_once(timeout_sec=SPIN_PERIOD)
        if node.failed is None:
            node.take_remaining(executor, stop.first_ns, stop)
    except ImpactSimError as error:
        print(f'recorder: error: {error}', file=sys.stderr)
        code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # a bug: still finish what was recorded
        traceback.print_exc()
        code = 1
    finally:
        if node is not None:
            code = node.finish() or code
            if executor is not None:
                executor.remove_node(node)
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
