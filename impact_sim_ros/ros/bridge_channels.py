"""
The bookkeeping of the Foxglove bridge (``bridge_node``), without ROS: channels, clients, QoS.

``ChannelTable`` maps what the ROS graph shows (topics with their types and whether anything
publishes them) to the channels the WebSocket server advertises: one per (topic, type) whose
name matches a ``topic_whitelist`` pattern, with the type's complete ``ros2msg`` definition
(``bag.msgdefs.full_definition``, the schema the recorder writes into MCAP) and ``cdr``
encoding. A topic whose publishers are all gone loses its channel; a type without installed
``.msg`` files gets none and is reported once.

``SubscriptionBook`` counts which client subscribes to which channel. The server's listener
calls it from the server's own threads; the node reads ``wanted()`` on its executor thread and
holds a ROS subscription exactly for the channels in it, so a topic is subscribed in ROS only
while some client shows it, and released when the last one unsubscribes or disconnects.

``viewer_qos`` is the subscriptions' QoS, ``view_url`` the address to open.
"""

import ipaddress
import re
import threading
from typing import (
    Callable, Dict, Iterable, List, NamedTuple, Optional, Sequence, Set, Tuple)

from impact_sim_ros.bag.msgdefs import full_definition
from impact_sim_ros.contract import QosSpec
from impact_sim_ros.errors import ParameterError

SCHEMA_ENCODING = 'ros2msg'
MESSAGE_ENCODING = 'cdr'
DEFAULT_PORT = 8765
# Loopback only unless told otherwise: the bridge serves whatever the graph carries.
DEFAULT_HOST = '127.0.0.1'
# Messages kept per viewer subscription between two polls of the bridge: 0.1 s at 1 kHz.
VIEWER_DEPTH = 100
PORT_RANGE = (0, 65535)

ChannelKey = Tuple[str, str]  # (topic, type)


class ChannelSpec(NamedTuple):
    """What one advertised channel carries: a ROS topic of one type, raw CDR."""

    topic: str
    type_name: str
    schema: str
    schema_encoding: str = SCHEMA_ENCODING
    message_encoding: str = MESSAGE_ENCODING

    @property
    def key(self) -> ChannelKey:
        return (self.topic, self.type_name)


def compile_patterns(patterns: Sequence[str]) -> List['re.Pattern']:
    """
    Return the ``topic_whitelist`` patterns compiled (each must match a whole topic name).

    Raises
    ------
    ParameterError
        Naming the pattern that is no regular expression, or if there is none.

    """
    if not patterns:
        raise ParameterError('topic_whitelist: empty; give at least one pattern (".*": all)')
    compiled = []
    for pattern in patterns:
        try:
            compiled.append(re.compile(pattern))
        except re.error as error:
            raise ParameterError(f'topic_whitelist: {pattern!r} is not a regular expression: '
                                 f'{error}') from None
    return compiled


class ChannelTable:
    """
    The channels to advertise for what the ROS graph shows (see the module docstring).

    Parameters
    ----------
    patterns : sequence of str
        Regular expressions; a topic is served when one matches its whole name.
    definition : callable, optional
        ``type name -> ros2msg text``; default ``bag.msgdefs.full_definition``.

    """

    def __init__(self, patterns: Sequence[str],
                 definition: Callable[[str], str] = full_definition):
        self.patterns = compile_patterns(patterns)
        self.definition = definition
        self.channels: Dict[ChannelKey, ChannelSpec] = {}
        self._schemas: Dict[str, str] = {}
        # Types whose definition is not installed, with the reason: tried once each.
        self.unavailable: Dict[str, str] = {}

    def wanted(self, topic: str) -> bool:
        return any(pattern.fullmatch(topic) for pattern in self.patterns)

    def _schema(self, type_name: str) -> Optional[str]:
        if type_name in self._schemas:
            return self._schemas[type_name]
        if type_name in self.unavailable:
            return None
        try:
            text = self.definition(type_name)
        except (LookupError, ValueError, OSError) as error:
            self.unavailable[type_name] = str(error)
            return None
        self._schemas[type_name] = text
        return text

    def update(self, names_and_types: Iterable[Tuple[str, Sequence[str]]],
               published: Set[str]) -> Tuple[List[ChannelSpec], List[ChannelSpec], List[str]]:
        """
        Bring the table in line with the graph; return what changed.

        Parameters
        ----------
        names_and_types : iterable of (str, sequence of str)
            Every topic with its types (``Node.get_topic_names_and_types()``).
        published : set of str
            The topics that some node publishes (a topic with subscribers alone has nothing to
            show).

        Returns
        -------
        added, removed : list of ChannelSpec
            Channels to advertise, and those to withdraw (their topic has no publisher left).
        unavailable : list of str
            Types met for the first time whose definition cannot be found, with the reason.

        """
        seen: Set[ChannelKey] = set()
        added: List[ChannelSpec] = []
        newly_unavailable: List[str] = []
        for topic, types in names_and_types:
            if topic not in published or not self.wanted(topic):
                continue
            for type_name in types:
                key = (topic, type_name)
                seen.add(key)
                if key in self.channels:
                    continue
                known = type_name in self.unavailable
                schema = self._schema(type_name)
                if schema is None:
                    if not known:
                        newly_unavailable.append(
                            f'{type_name} ({topic}): {self.unavailable[type_name]}')
                    continue
                spec = ChannelSpec(topic, type_name, schema)
                self.channels[key] = spec
                added.append(spec)
        removed = [spec for key, spec in self.channels.items() if key not in seen]
        for spec in removed:
            del self.channels[spec.key]
        return added, removed, newly_unavailable


class SubscriptionBook:
    """
    Which client subscribes to which channel; thread-safe (the server calls from its threads).

    A client is counted once per channel however often it subscribes; a channel is wanted
    while at least one client subscribes to it.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._clients: Dict[int, Set[int]] = {}  # channel id -> client ids
        self.subscribes = 0
        self.unsubscribes = 0

    def subscribe(self, client: int, channel: int) -> None:
        with self._lock:
            self._clients.setdefault(channel, set()).add(client)
            self.subscribes += 1

    def unsubscribe(self, client: int, channel: int) -> None:
        with self._lock:
            clients = self._clients.get(channel)
            if clients is not None:
                clients.discard(client)
                if not clients:
                    del self._clients[channel]
            self.unsubscribes += 1

    def wanted(self) -> Set[int]:
        """Return the channels that at least one client subscribes to."""
        with self._lock:
            return set(self._clients)

    def clients(self, channel: int) -> int:
        """Return how many clients subscribe to ``channel``."""
        with self._lock:
            return len(self._clients.get(channel, ()))


def viewer_qos(offers: Sequence[Tuple[bool, bool]], depth: int = VIEWER_DEPTH) -> QosSpec:
    """
    Return the QoS of the bridge's subscription to a topic, given its publishers' offers.

    ``offers`` holds (reliable, transient_local) per publisher. A viewer must never push back
    on the loop: the subscription is best effort, so a publisher neither keeps samples nor
    resends them for it, nor waits for its acknowledgements, and a slow bridge only loses
    samples of its own (``depth`` of them wait between two polls; older ones are dropped). The
    one exception is a latched topic (every publisher transient local, a scene sent once):
    its last sample reaches a late subscriber only over a reliable, transient-local reader.
    Such topics are published rarely by their nature.
    """
    latched = bool(offers) and all(transient for _, transient in offers)
    if latched and all(reliable for reliable, _ in offers):
        return QosSpec(depth=depth, reliable=True, transient_local=True)
    return QosSpec(depth=depth, reliable=False, transient_local=False)


def check_host(host: str, option: str = 'host') -> str:
    """
    Return ``host`` stripped, or raise ``ParameterError`` naming ``option`` and the rule.

    The rule here is the form (a name or an address, no spaces); whether it can be bound is
    known only when the server binds it.
    """
    text = str(host).strip()
    if not text or any(character.isspace() for character in text):
        raise ParameterError(f'{option} {host!r}: must be a host name or an IP address to bind '
                             'the WebSocket server to (e.g. 127.0.0.1, localhost, 0.0.0.0)')
    return text


def check_port(port: int, option: str = 'port', lowest: int = PORT_RANGE[0]) -> int:
    """Return ``port``, or raise ``ParameterError`` unless it is a whole number in range."""
    if isinstance(port, bool) or not isinstance(port, int) or not lowest <= port <= 65535:
        free = ' (0: any free port)' if lowest == 0 else ''
        raise ParameterError(f'{option} {port!r}: must be a whole number from {lowest} to '
                             f'65535{free}')
    return port


def view_url(host: str, port: int) -> str:
    """
    Return the WebSocket URL a viewer on this machine opens for a server bound to ``host``.

    A loopback or wildcard address is reached as ``localhost``; an IPv6 address is bracketed.
    """
    name = host.strip()
    try:
        address = ipaddress.ip_address(name.strip('[]'))
    except ValueError:
        address = None
    local = address is not None and (address.is_loopback or address.is_unspecified)
    if name == 'localhost' or local:
        name = 'localhost'
    elif address is not None and address.version == 6:
        name = f'[{address}]'
    return f'ws://{name}:{port}'
