"""
The replay of ``impact-sim replay``: the messages of a recorded MCAP log again, raw, over ROS 2.

The messages are not decoded: each CDR payload of the log is published as it was recorded
(``rclpy`` publishes ``bytes`` as a serialized message), by a publisher of the type that the
log's schema names (``sensor_msgs/msg/JointState`` -> ``sensor_msgs.msg.JointState``, imported
from the installed message packages). So a recorded ``/plant/state`` stream can drive a live
controller, or a recording be watched again with ``ros2 topic echo`` or rviz.

Reading. The log is read by the log reader's record walker
(``impact_sim_ros.bag.scan.scan_log``): a truncated log (killed recorder) is replayed
up to its last complete record, with a warning; chunks that are corrupt are skipped with a
warning. The messages are replayed in log-time order.

Timing. With ``--rate-scale X`` (default 1) message ``i`` is published at
``start + (log_time[i] - log_time[0]) / X`` on the steady clock (``time.monotonic``);
``--rate-scale 0`` or ``--fast`` publishes as fast as possible. Every publisher is reliable,
volatile, keep-last with the loop's depth (``LOOP_QOS``, 1000). At the end the replay waits
(at most ``ACK_TIMEOUT`` s) until the subscribers have acknowledged every message, so that
none is lost when the node goes; that can take up to Fast DDS's heartbeat period (3 s), which
is also why acknowledgements are no use as flow control while publishing.

Losses. A reliable publisher keeps its last 1000 messages for a subscriber that has not
acknowledged them, and a subscriber keeps at most its queue depth of messages it has not
taken yet. So ``--fast`` loses messages to a node that takes them more slowly than they are
sent, once its queue is full. ``--pace-topic TOPIC`` prevents that for a node that answers
each message, as the controller answers each state with a command: at most ``--window``
(default 500) messages of the primary topic are then published ahead of the messages
received on TOPIC (subscribed with the type its publishers show in the ROS graph, counted
raw). With a timing, nothing is lost as long as the subscriber keeps up with the
(scaled) rate of the log.

Start. The primary topic is the first one given with ``--topics``, else ``/plant/state`` if it
is replayed, else the first replayed topic in name order. Before the first message the replay
waits until the primary topic's publisher has matched ``--wait-for`` subscriptions (default 1
with ``--fast``, 0 with a timing, which, like a live plant, does not wait for anyone: a node
that appears later misses the messages before it), and with ``--pace-topic`` until a
publisher of TOPIC has matched this node's subscription. A subscriber whose side of the match
is still being set up when the first messages go out gets them from the publisher's queue
once it is.

Exit codes: 0 when every message was published, 1 when a wait timed out or the pacing stalled,
2 for an unusable log or option (one line on stderr), 130 on Ctrl-C (SIGINT), 143 on SIGTERM.
"""

from dataclasses import dataclass, field
import os
import sys
from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, TYPE_CHECKING

from impact_sim_ros.contract import PARAMETER_EVENTS_TOPIC, ROSOUT_TOPIC, STATE_TOPIC
from impact_sim_ros.errors import CommandError, one_line, ReplayError
from impact_sim_ros.orchestration.inputs import check_domain_id, read_log_file
from impact_sim_ros.orchestration.progress import ProgressLine
from impact_sim_ros.ros.replayer import QUEUE_DEPTH
from impact_sim_ros.signals import StopSignals
import numpy as np

if TYPE_CHECKING:  # imported when a log is read: mcap and yaml are not needed for --help
    from impact_sim_ros.bag.scan import LogRecords

# Never replayed unless named with --topics: the nodes' own parameter and log traffic.
EXCLUDED_TOPICS = (PARAMETER_EVENTS_TOPIC, ROSOUT_TOPIC)
DEFAULT_WINDOW = 500


class ReplayOptions(NamedTuple):
    """
    Everything that decides a replay (the arguments of ``impact-sim replay``).

    Attributes
    ----------
    log : str
        The MCAP file.
    topics : sequence of str or None
        Replay only these, the first the primary topic; None: every topic of the log except
        ``EXCLUDED_TOPICS``.
    rate_scale : float
        Speed factor on the log time; 0: as fast as possible.
    wait_for : int or None
        Matched subscriptions of the primary topic to wait for; None: 1 as fast as possible,
        else 0.
    wait_timeout : float or None
        The longest wait for them [s]; None: until a signal.
    pace_topic : str or None
        The topic whose messages pace the primary topic's, None for no pacing.
    window : int or None
        With ``pace_topic``: the primary topic's messages that may be unanswered; None:
        ``DEFAULT_WINDOW``.

    """

    log: str
    topics: Optional[Sequence[str]] = None
    rate_scale: float = 1.0
    wait_for: Optional[int] = None
    wait_timeout: Optional[float] = None
    pace_topic: Optional[str] = None
    window: Optional[int] = None


class Stopped(Exception):
    """SIGINT or SIGTERM arrived."""

    def __init__(self, number: int):
        super().__init__(number)
        self.number = number


# -- the log (no ROS) ---------------------------------------------------------------------

@dataclass
class Topic:
    """One replayed topic."""

    name: str
    type_name: str
    channels: List[int]
    count: int
    message_type: object = None


@dataclass
class Plan:
    """
    What ``replay`` publishes, in order.

    Attributes
    ----------
    topics : list of Topic
        The replayed topics, the primary one first.
    buffer : numpy.ndarray of uint8
        The log's payloads (``LogRecords.buffer``); payload ``i`` is
        ``buffer[offset[i]:offset[i] + length[i]]``.
    topic_index, offset, length, log_time : numpy.ndarray of int64
        Per message, in replay (log-time) order: its topic (index into ``topics``), payload
        position and MCAP log time [ns].
    counts : dict of str to int
        Messages per topic of the whole log.
    warnings : list of str
        Truncation, skipped chunks, topics left out.

    """

    path: str
    topics: List[Topic]
    buffer: np.ndarray
    topic_index: np.ndarray
    offset: np.ndarray
    length: np.ndarray
    log_time: np.ndarray
    counts: Dict[str, int]
    truncated: bool
    warnings: List[str] = field(default_factory=list)

    @property
    def primary(self) -> Topic:
        """Return the topic that --wait-for and --pace-topic refer to."""
        return self.topics[0]

    def __len__(self) -> int:
        return int(self.offset.size)

    def payload(self, index: int) -> bytes:
        """Return the CDR payload of message ``index`` (replay order) as ``bytes``."""
        start = int(self.offset[index])
        return self.buffer[start:start + int(self.length[index])].tobytes()

    @property
    def span_ns(self) -> int:
        """Log time from the first to the last replayed message [ns]."""
        return int(self.log_time[-1] - self.log_time[0]) if len(self) else 0


def _read(path: str) -> 'LogRecords':
    from impact_sim_ros.bag.scan import scan_log
    return read_log_file(path, lambda: scan_log(path))


def _problem(records: 'LogRecords', topic: str, channels: List[int], resolve) -> tuple:
    """Return (type name, message class, problem or '') of a topic of the log."""
    encodings = sorted({records.channels[cid].message_encoding for cid in channels})
    if encodings != ['cdr']:
        return '', None, f'message encoding {", ".join(encodings)}: only cdr can be replayed'
    names = {records.channels[cid].schema_name for cid in channels}
    if '' in names:
        return '', None, 'no schema: the message type is unknown'
    if len(names) > 1:
        return '', None, f'several message types ({", ".join(sorted(names))})'
    type_name = names.pop()
    if resolve is None:
        return type_name, None, ''
    try:
        return type_name, resolve(type_name), ''
    except ValueError as error:
        return type_name, None, str(error)


def load_plan(path: str, topics: Optional[Sequence[str]] = None,
              resolve: Optional[Callable[[str], object]] = None) -> Plan:
    """
    Read the log at ``path`` and select what to replay (see the module docstring).

    Parameters
    ----------
    path : str
        The MCAP file.
    topics : sequence of str, optional
        Replay only these (``--topics``); default every topic except ``EXCLUDED_TOPICS``.
    resolve : callable, optional
        ``type name -> message class`` (``message_class``), raising ``ValueError``; a topic
        whose type it rejects is an error if named in ``topics`` and left out with a warning
        otherwise. None: types are not checked (no ROS needed).

    Raises
    ------
    CommandError
        If the file is no MCAP file, a topic of ``topics`` is not in the log, has no message
        or cannot be replayed, or there is no message to replay.

    """
    path = os.fspath(path)
    records = _read(path)
    warnings = list(records.warnings)
    channel, log_time = records.channel_id, records.log_time_ns
    offset, length = records.offset, records.length

    by_topic: Dict[str, List[int]] = {}
    for cid, record in sorted(records.channels.items()):
        by_topic.setdefault(record.topic, []).append(cid)
    ids, tallies = np.unique(channel, return_counts=True)
    per_channel = dict(zip(ids.tolist(), tallies.tolist()))
    counts = {topic: sum(per_channel.get(cid, 0) for cid in cids)
              for topic, cids in by_topic.items()}
    orphans = sum(tally for cid, tally in per_channel.items() if cid not in records.channels)
    if orphans:
        warnings.append(f'{orphans} message(s) on channels without a channel record; '
                        'not replayed')
    truncated_note = ' (the file is truncated)' if records.truncated else ''
    listed = ', '.join(f'{topic} ({counts[topic]})' for topic in sorted(by_topic)) or 'none'

    explicit = topics is not None
    if explicit:
        wanted = list(dict.fromkeys(topics))
        for topic in wanted:
            if topic not in by_topic:
                raise CommandError(f'--topics {topic}: not in the log{truncated_note}; its '
                                   f'topics (messages): {listed}')
            if counts[topic] == 0:
                raise CommandError(f'--topics {topic}: no messages in the log'
                                   f'{truncated_note}')
    else:
        wanted = sorted(topic for topic in by_topic
                        if topic not in EXCLUDED_TOPICS and counts[topic] > 0)
        if STATE_TOPIC in wanted:
            wanted.remove(STATE_TOPIC)
            wanted.insert(0, STATE_TOPIC)
    selected: List[Topic] = []
    for topic in wanted:
        type_name, cls, problem = _problem(records, topic, by_topic[topic], resolve)
        if problem:
            if explicit:
                raise CommandError(f'--topics {topic}: cannot be replayed: {problem}')
            warnings.append(f'{topic}: not replayed: {problem}')
            continue
        selected.append(Topic(name=topic, type_name=type_name, channels=by_topic[topic],
                              count=counts[topic], message_type=cls))
    if not selected:
        raise CommandError(f'{path}: no messages to replay{truncated_note}; topics '
                           f'(messages): {listed}')

    lookup = np.full(max(max(records.channels, default=0), int(channel.max(initial=0))) + 1,
                     -1, dtype=np.int64)
    for index, topic in enumerate(selected):
        lookup[topic.channels] = index
    topic_index = lookup[channel] if channel.size else channel
    chosen = np.flatnonzero(topic_index >= 0)
    order = chosen[np.argsort(log_time[chosen], kind='stable')]
    return Plan(path=path, topics=selected, buffer=records.buffer,
                topic_index=topic_index[order], offset=offset[order], length=length[order],
                log_time=log_time[order], counts=counts, truncated=records.truncated,
                warnings=warnings)


# -- ROS ----------------------------------------------------------------------------------

class Progress(ProgressLine):
    """The replay's progress: messages sent, log time reached, messages per second."""

    def __init__(self, plan: Plan, stream=None):
        super().__init__(stream)
        self.plan = plan

    def update(self, sent: int, force: bool = False) -> None:
        """Show the progress after ``sent`` messages if its period has passed (or ``force``)."""
        now = self.due(force)
        if now is None:
            return
        plan = self.plan
        total = len(plan)
        rate = self.rate(now, sent)
        at = (int(plan.log_time[sent - 1] - plan.log_time[0]) / 1e9) if sent else 0.0
        self.show(f'progress: {sent} of {total} messages ({100.0 * sent / total:3.0f} %), log '
                  f'time {at:.3f} s of {plan.span_ns / 1e9:.3f} s, {rate:.0f} messages/s')


# -- the replay ---------------------------------------------------------------------------

def summary(plan: Plan, replayer, wall: float, scale: float) -> str:
    """Return the summary printed when every message was published."""
    total = sum(plan.counts.values())
    span = plan.span_ns / 1e9
    lines = [f'log:            {plan.path} ({total} messages, {len(plan)} replayed, log time '
             f'{span:.6g} s{"; truncated" if plan.truncated else ""})']
    per_topic = ', '.join(f'{topic.name} {count}'
                          for topic, count in zip(plan.topics, replayer.sent_per_topic))
    lines.append(f'replayed:       {per_topic}')
    timing = 'as fast as possible' if scale == 0.0 else f'rate scale {scale:g}'
    rate = f'{len(plan) / wall:.0f} messages/s, ' if wall > 0.0 else ''
    speed = f'; {span / wall:.3g} x the log time' if wall > 0.0 and span > 0.0 else ''
    lines.append(f'wall time:      {wall:.3f} s ({rate}{timing}{speed})')
    if replayer.pace_topic is not None:
        lines.append(f'paced by:       {replayer.pace_topic} ({replayer.pace_type}), '
                     f'{replayer.answers} messages received, window {replayer.window}')
    return '\n'.join(lines)


class ReplayResult(NamedTuple):
    """
    How a replay ended.

    Attributes
    ----------
    plan : Plan
        What was to be published.
    replayer : Replayer or None
        The node (destroyed): what it sent, the answers it received, the topics not
        acknowledged; None if it could not be made.
    wall : float or None
        Wall time of the publishing [s], None if it did not end.
    failure : str or None
        Why the replay failed (a wait timed out, the pacing stalled), None otherwise.
    stopped : int or None
        The signal that stopped it, None otherwise.

    """

    plan: Plan
    replayer: object
    wall: Optional[float]
    failure: Optional[str]
    stopped: Optional[int]

    @property
    def sent(self) -> int:
        """Return the number of messages published."""
        return self.replayer.sent if self.replayer is not None else 0


def _checked(options: ReplayOptions) -> tuple:
    """Return (wait_for, window) of ``options``, their defaults resolved; check the options."""
    wait_for = options.wait_for
    if wait_for is None:
        wait_for = 1 if options.rate_scale == 0.0 else 0
    if options.window is not None and options.pace_topic is None:
        raise CommandError('--window needs --pace-topic')
    window = options.window if options.window is not None else DEFAULT_WINDOW
    if window > QUEUE_DEPTH:
        raise CommandError(f'--window {window}: at most the queue depth {QUEUE_DEPTH}')
    if options.topics is not None and options.pace_topic in options.topics:
        raise CommandError(f'--pace-topic {options.pace_topic}: is replayed too (--topics)')
    return wait_for, window


def replay_log(options: ReplayOptions, warn: Callable[[str], None]) -> ReplayResult:
    """
    Replay the log of ``options`` as the module docstring describes; return how it ended.

    ``warn`` receives each warning (a truncated log, topics left out, other publishers). The
    start is written to stderr, and the progress while the messages go out.

    Raises
    ------
    CommandError
        For an option, a ROS_DOMAIN_ID or a log that cannot be used, before anything is sent.

    """
    wait_for, window = _checked(options)
    check_domain_id()
    from impact_sim_ros.ros.messages import message_class
    plan = load_plan(options.log, options.topics, resolve=message_class)
    pace_topic = options.pace_topic
    if pace_topic is not None and pace_topic in [topic.name for topic in plan.topics]:
        raise CommandError(f'--pace-topic {pace_topic}: is replayed too; name the '
                           'replayed topics with --topics')
    for warning in plan.warnings:
        warn(warning)
    scale = options.rate_scale
    topics = ', '.join(topic.name for topic in plan.topics)
    timing = ('as fast as possible' if scale == 0.0
              else f'at {scale:g} x the log timing ({plan.span_ns / 1e9 / scale:.3g} s)')
    print(f'replaying:      {len(plan)} messages on {topics} from {plan.path}, {timing}',
          file=sys.stderr, flush=True)
    return _publish(plan, options, wait_for, window, warn)


def _publish(plan: Plan, options: ReplayOptions, wait_for: int, window: int, warn):
    """Make the node, wait for the subscribers, publish ``plan``; return the result."""
    failure = None
    stopped = None
    wall = None
    replayer = None
    progress = None
    with StopSignals(raise_as=Stopped):
        try:
            import rclpy
            from rclpy.signals import SignalHandlerOptions

            context = rclpy.Context()
            try:
                rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
            except Exception as error:  # rclpy's RCLError, e.g. a bad ROS environment variable
                raise CommandError(f'cannot initialize ROS: {one_line(error)}') from None
            from impact_sim_ros.ros.replayer import Replayer

            try:
                replayer = Replayer(context, plan, options.pace_topic, window)
                waited = replayer.wait_until_ready(wait_for, options.wait_timeout, sys.stderr)
                others = replayer.other_publishers()
                if others:
                    warn(f'other nodes publish on {", ".join(others)}: subscribers get both '
                         'streams')
                print(f'started:        after {waited:.2f} s; '
                      f'{replayer.publishers[0].get_subscription_count()} subscriber(s) on '
                      f'{plan.primary.name}', file=sys.stderr, flush=True)
                progress = Progress(plan)
                wall = replayer.publish_all(options.rate_scale, progress)
                progress.update(replayer.sent, force=True)
                replayer.flush()
            except ReplayError as error:
                failure = str(error)
            finally:
                if progress is not None:
                    progress.end()
                if replayer is not None:
                    replayer.destroy()
                rclpy.try_shutdown(context=context)
        except Stopped as stop:
            stopped = stop.number
            if progress is not None:
                progress.end()
    return ReplayResult(plan, replayer, wall, failure, stopped)
