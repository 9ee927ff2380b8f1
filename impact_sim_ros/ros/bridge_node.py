"""
The bridge node: the ROS graph's topics over the Foxglove WebSocket protocol, as raw CDR.

``ros2 run impact_sim_ros bridge`` (node ``bridge``; ``impact-sim run --view`` starts it beside
the loop). Built on the official ``foxglove-sdk``; it serves as the C++ foxglove_bridge does:

- Channels. Every ``graph_period`` s it reads the graph and advertises one channel per
  (topic, type) that some node publishes and whose name matches a ``topic_whitelist`` pattern,
  with the type's complete ``ros2msg`` definition as schema (``bag.msgdefs.full_definition``,
  the text the recorder writes into MCAP) and ``cdr`` encoding; topics that appear later are
  picked up, a topic whose publishers are gone is withdrawn (``bridge_channels.ChannelTable``).
- Client-chosen. The node subscribes to a topic in ROS only while some client subscribes to
  its channel, and releases the subscription when the last one unsubscribes or disconnects
  (``bridge_channels.SubscriptionBook``): nobody watching costs the loop nothing, not even a
  DDS reader for its writers to serve.
- No re-encoding. The subscriptions are raw (``raw=True``): each message's serialized bytes
  go to ``Channel.log`` unchanged, logged at their DDS reception time.
- Cannot push back. The subscriptions are best effort with ``queue_depth`` messages of history
  (``bridge_channels.viewer_qos``: latched topics excepted), polled every ``POLL_PERIOD`` s in
  a group the executor never waits on (as the recorder's, ``support.PolledGroup``): a slow
  bridge or client drops samples of its own, the loop's writers never wait for it. Each
  client's queue in the server holds at most ``message_backlog`` messages (oldest dropped).
  The server's listener only books a change and wakes the executor (a guard condition); the
  poll timer runs only while some topic is subscribed.

Ready once the server listens: it then creates its ``/diagnostics`` publisher (what
``impact-sim run --view`` waits for) and logs the URL. The server binds ``host`` (default
127.0.0.1: this machine only) and ``port`` (default 8765, 0: any free port). A host or port
that cannot be bound is one line on stderr and exit code 1.
"""

import sys
import time
from typing import Dict, List, Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import foxglove
from impact_sim_ros.bag.msgdefs import full_definition
from impact_sim_ros.contract import DIAGNOSTICS_TOPIC
from impact_sim_ros.errors import BridgeError
from impact_sim_ros.ros.bridge_channels import (
    ChannelSpec, ChannelTable, check_host, DEFAULT_HOST, DEFAULT_PORT, SubscriptionBook,
    view_url, VIEWER_DEPTH, viewer_qos)
from impact_sim_ros.ros.messages import INTERFACE_KINDS, message_class, qos_profile
from impact_sim_ros.ros.parameters import (
    declare, DeclaredTypes, ParameterSpec, validate_change)
from impact_sim_ros.ros.support import (
    diagnostics, idle_scheduling, PolledGroup, spin_node, take_waiting)
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidHandle
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

NODE_NAME = 'bridge'
SPECS = (
    ParameterSpec('host', DEFAULT_HOST,
                  'address the WebSocket server binds (127.0.0.1: this machine only; 0.0.0.0: '
                  'every interface)', rule=None, read_only=True),
    ParameterSpec('port', DEFAULT_PORT, 'TCP port of the WebSocket server (0: any free port)',
                  rule='0..65535', read_only=True),
    ParameterSpec('topic_whitelist', ['.*'],
                  'regular expressions; a topic is served when one matches its whole name',
                  rule=None, read_only=True),
    ParameterSpec('queue_depth', VIEWER_DEPTH,
                  'history of each ROS subscription: messages that may wait between polls',
                  rule='> 0', read_only=True),
    ParameterSpec('message_backlog', 1024,
                  "messages queued per client before the oldest is dropped (the server's)",
                  rule='> 0', read_only=True),
    ParameterSpec('graph_period', 0.5, 'how often the ROS graph is read for new topics', 's',
                  rule='> 0'),
    ParameterSpec('idle_scheduling', True,
                  'run every thread with SCHED_IDLE: the bridge takes only CPU that no other '
                  'process wants, and drops what it cannot forward (false: normal scheduling)',
                  rule=None, read_only=True),
)
SPEC_BY_NAME = {spec.name: spec for spec in SPECS}
# Wall-clock periods [s].
# The subscriptions are polled this often [s]: 50 Hz, above a display's 30 Hz, and each wake
# of rclpy's executor costs far more than a message (a client on the five loop topics, some
# 3,800 messages a second: the bridge took 20 % of a core at 10 ms, 15.5 % at 20 ms, 13.5 % at
# 50 ms; the forwarding itself, about 7 us a message).
POLL_PERIOD = 0.02
DIAGNOSTICS_PERIOD = 1.0
# A poll takes at most this many messages of one subscription (queue_depth bounds it anyway).
TAKE_LIMIT = 10000


def _available(type_name: str) -> str:
    """Return the definition of a type that can also be subscribed (its class imports)."""
    message_class(type_name, INTERFACE_KINDS)
    return full_definition(type_name)


class _Listener:
    """
    The server's listener (``foxglove.websocket.ServerListener``): called on its threads.

    It only books the change and wakes the executor (``changed``, a guard condition's
    ``trigger``, which any thread may call): ROS entities are created and destroyed on the
    executor's thread alone.
    """

    def __init__(self, book: SubscriptionBook, changed):
        self.book = book
        self.changed = changed

    def on_subscribe(self, client, channel) -> None:
        self.book.subscribe(client.id, channel.id)
        self.changed()

    def on_unsubscribe(self, client, channel) -> None:
        self.book.unsubscribe(client.id, channel.id)
        self.changed()


class _Served:
    """One advertised channel, and its ROS subscription while a client watches it."""

    def __init__(self, spec: ChannelSpec, channel):
        self.spec = spec
        self.channel = channel
        self.subscription = None
        self.messages = 0
        self.bytes = 0


class BridgeNode(DeclaredTypes, Node):
    """Serve the graph's topics to Foxglove WebSocket clients (see the module docstring)."""

    parameter_specs = SPEC_BY_NAME

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        values = declare(self, SPECS)
        if values['idle_scheduling']:
            refused = idle_scheduling()  # before the server's threads start: they inherit it
            if refused:
                self.get_logger().warn(f'idle_scheduling not granted: {refused}')
        self.host = check_host(values['host'])
        self.depth = values['queue_depth']
        self.table = ChannelTable(values['topic_whitelist'], definition=_available)
        self.book = SubscriptionBook()
        self.served: Dict[int, _Served] = {}  # by channel id
        self.by_key: Dict[tuple, int] = {}
        self.group = PolledGroup()
        self.context_fg = foxglove.Context()
        # Woken by the listener; polled only while some topic is subscribed, so that a bridge
        # nobody watches costs two graph reads a second and nothing else.
        self.wake = self.create_guard_condition(self.reconcile)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.poll_timer = self.create_timer(POLL_PERIOD, self.poll, clock=steady)
        self.poll_timer.cancel()
        # The CPU time of the executor's forwarding (the rest of the bridge's is DDS's and the
        # server's threads), for the diagnostics.
        self.poll_cpu_s = 0.0
        try:
            self.server = foxglove.start_server(
                name=f'impact_sim_ros {self.get_fully_qualified_name()}', host=self.host,
                port=values['port'], server_listener=_Listener(self.book, self._wake),
                context=self.context_fg, message_backlog_size=values['message_backlog'])
        except Exception as error:  # noqa: B902 - the SDK raises RuntimeError (FoxgloveError)
            raise BridgeError(f'cannot serve on host {self.host!r}, port {values["port"]}: '
                              f'{str(error).removeprefix("FoxgloveError: ")}') from None
        self.port = self.server.port
        self.url = view_url(self.host, self.port)
        self.add_on_set_parameters_callback(
            lambda parameters: validate_change(parameters, SPEC_BY_NAME,
                                               describe=self.describe_parameter))
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.graph_timer = self.create_timer(values['graph_period'], self.update_channels,
                                             clock=steady)
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics, clock=steady)
        self.update_channels()
        # Ready: the server listens (impact-sim run --view waits for this publisher).
        self.diagnostics_publisher = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC,
                                                           10)
        self.get_logger().info(f'serving the ROS graph on {self.url} (Foxglove WebSocket, '
                               f'bound to {self.host}:{self.port})')

    def _apply_parameters(self, parameters) -> None:
        for parameter in parameters:
            if parameter.name == 'graph_period':
                self.graph_timer.timer_period_ns = int(parameter.value * 1e9)

    # -- channels -------------------------------------------------------------------------

    def update_channels(self) -> None:
        """Advertise the graph's new topics and withdraw those without a publisher."""
        names_and_types = self.get_topic_names_and_types()
        published = {name for name, _ in names_and_types if self.table.wanted(name)
                     and self.count_publishers(name) > 0}
        added, removed, unavailable = self.table.update(names_and_types, published)
        for text in unavailable:
            self.get_logger().warn(f'not served, its type is not available: {text}')
        for spec in removed:
            channel_id = self.by_key.pop(spec.key)
            served = self.served.pop(channel_id)
            self._unsubscribe(served)
            served.channel.close()
            self.get_logger().info(f'withdrew {spec.topic} ({spec.type_name}): no publisher')
        for spec in added:
            channel = foxglove.Channel(
                spec.topic, schema=foxglove.Schema(
                    name=spec.type_name, encoding=spec.schema_encoding,
                    data=spec.schema.encode('utf-8')),
                message_encoding=spec.message_encoding, context=self.context_fg)
            self.served[channel.id()] = _Served(spec, channel)
            self.by_key[spec.key] = channel.id()
            self.get_logger().info(f'advertised {spec.topic} ({spec.type_name})')
        if removed:
            self.reconcile()

    # -- subscriptions and messages -------------------------------------------------------

    def _subscribe(self, served: _Served) -> None:
        spec = served.spec
        offers = [(info.qos_profile.reliability == ReliabilityPolicy.RELIABLE,
                   info.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL)
                  for info in self.get_publishers_info_by_topic(spec.topic)
                  if info.topic_type == spec.type_name]
        served.subscription = self.create_subscription(
            message_class(spec.type_name, INTERFACE_KINDS), spec.topic, self._never_called,
            qos_profile(viewer_qos(offers, self.depth)), raw=True, callback_group=self.group)
        self.get_logger().info(f'subscribed to {spec.topic}: a client shows it')

    def _unsubscribe(self, served: _Served) -> None:
        if served.subscription is not None:
            self.destroy_subscription(served.subscription)
            served.subscription = None
            self.get_logger().info(f'unsubscribed from {served.spec.topic}: no client shows it')

    @staticmethod
    def _never_called(data, info=None):
        """Stand in for a callback: the executor never runs those of polled subscriptions."""

    def _wake(self) -> None:
        try:
            self.wake.trigger()
        except Exception:  # noqa: B902 - the node is being destroyed: nothing to wake
            pass

    def reconcile(self) -> None:
        """Hold a ROS subscription exactly for the channels some client subscribes to."""
        wanted = self.book.wanted()
        for channel_id, served in self.served.items():
            if channel_id in wanted and served.subscription is None:
                self._subscribe(served)
            elif channel_id not in wanted and served.subscription is not None:
                self._unsubscribe(served)
        if any(served.subscription is not None for served in self.served.values()):
            if self.poll_timer.is_canceled():
                self.poll_timer.reset()
        elif not self.poll_timer.is_canceled():
            self.poll_timer.cancel()

    def poll(self) -> int:
        """Forward every message waiting on the subscriptions; return how many."""
        started = time.thread_time()
        try:
            return self._forward()
        finally:
            self.poll_cpu_s += time.thread_time() - started

    def _forward(self) -> int:
        total = 0
        now_ns = time.time_ns
        for served in self.served.values():
            subscription = served.subscription
            if subscription is None:
                continue
            try:
                waiting = take_waiting(subscription, TAKE_LIMIT)
            except InvalidHandle:
                continue
            log = served.channel.log
            for data, info in waiting:
                log(data if type(data) is bytes else bytes(data),
                    log_time=info['received_timestamp'] or now_ns())
                served.bytes += len(data)
            served.messages += len(waiting)
            total += len(waiting)
        return total

    # -- diagnostics and the end ----------------------------------------------------------

    def subscribed_topics(self) -> List[str]:
        return sorted(served.spec.topic for served in self.served.values()
                      if served.subscription is not None)

    def _publish_diagnostics(self) -> None:
        figures = {'url': self.url, 'host': self.host, 'port': self.port,
                   'channels': len(self.served),
                   'subscribed_topics': ' '.join(self.subscribed_topics()),
                   'client_subscribes': self.book.subscribes,
                   'client_unsubscribes': self.book.unsubscribes,
                   'messages': sum(served.messages for served in self.served.values()),
                   'bytes': sum(served.bytes for served in self.served.values()),
                   'forwarding_cpu_s': round(self.poll_cpu_s, 6)}
        figures.update({f'messages {served.spec.topic}': served.messages
                        for served in self.served.values() if served.messages})
        self.diagnostics_publisher.publish(
            diagnostics(self, DiagnosticStatus.OK, 'serving', figures))

    def destroy_node(self) -> None:
        server: Optional[object] = getattr(self, 'server', None)
        if server is not None:
            server.stop()
            self.server = None
        for served in getattr(self, 'served', {}).values():
            served.channel.close()
        super().destroy_node()


def main(args=None):
    return spin_node(BridgeNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
