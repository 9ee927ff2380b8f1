"""
Write serialized ROS 2 messages into an MCAP file laid out as ``ros2 bag record`` lays it out.

No ROS is needed here: the recorder node (``impact_sim_ros.ros.recorder_node``) hands over the
CDR bytes it received, and this module turns them into the file that rosbag2_storage_mcap
writes, so that ``ros2 bag info|play``, Foxglove, ``rosbags`` and ``mcap_ros2`` open it:

- Header: profile ``ros2``, library ``LIBRARY`` (rosbag2 writes ``libmcap <version>``; this one
  names the recorder and mcap-python).
- One schema per type: name ``pkg/msg/Type``, encoding ``ros2msg``, data the complete
  concatenated definition (``msgdefs.full_definition``), as rosbag2's
  ``LocalMessageDefinitionSource`` gives it.
- One channel per topic: message encoding ``cdr``, metadata ``offered_qos_profiles`` (the
  publishers' QoS as rosbag2's ``serialize_rclcpp_qos_vector`` writes it, metadata version 9:
  policies as strings, durations as sec/nsec) and ``topic_type_hash``.
- Messages: log time = receive time [ns since the epoch]; publish time = ``header.stamp`` for
  types whose first field is a ``std_msgs/Header`` and ``clock`` for rosgraph_msgs/Clock (the
  first 8 bytes after the CDR encapsulation in both), else the receive time; sequence = the
  message's number in its channel.
- Chunks: only ``flush`` ends a chunk (the mcap ``Writer`` gets a chunk size it never
  reaches), so the caller bounds chunks in time. ``flush`` calls mcap-python's public
  ``Writer.flush`` (mcap 1.6.0, as pinned in requirements/): it finishes the open chunk and its
  message indexes, writes them and flushes the file object, so the chunk's bytes are with the
  OS when it returns (no fsync: they survive the process, not the machine). A process killed
  after that loses only what it had not flushed yet.
- At ``close``: a metadata record ``impact_sim_ros.message_counts`` (topic -> count), the
  metadata record ``rosbag2`` with ``serialized_metadata`` (the bag's metadata YAML, as
  rosbag2's ``MCAPStorage::update_metadata`` writes it at the end of a recording), then the
  summary (schemas, channels, statistics, chunk and metadata indexes) and the footer.
  ``metadata.yaml`` (rosbag2's bag folder file) can be written beside the MCAP too, which makes
  the folder a rosbag2 bag: ``ros2 bag info FOLDER`` and ``rosbags.rosbag2.Reader(FOLDER)``
  need it; both also read the MCAP file itself.
"""

import os
import struct
from typing import Dict, Iterable, List, Mapping, NamedTuple, Optional, Sequence, Tuple

from impact_sim_ros.bag.msgdefs import full_definition
from impact_sim_ros.contract import COUNTS_METADATA, ROSBAG2_METADATA
from impact_sim_ros.errors import ParameterError
import mcap
from mcap.writer import CompressionType, Writer
import yaml

PROFILE = 'ros2'
LIBRARY = f'impact_sim_ros recorder (rosbag2_storage_mcap layout; mcap-python {mcap.__version__})'
SCHEMA_ENCODING = 'ros2msg'
MESSAGE_ENCODING = 'cdr'
STORAGE_IDENTIFIER = 'mcap'
# rosbag2's BagMetadata version of ROS 2 Jazzy.
BAG_METADATA_VERSION = 9
BAG_METADATA_FILE = 'metadata.yaml'
COMPRESSIONS = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                'none': CompressionType.NONE}
# The mcap Writer ends a chunk when its buffer grows past chunk_size; this one never does.
NEVER = 1 << 62
# RMW_DURATION_INFINITE as rosbag2 writes it.
INFINITE_SEC, INFINITE_NSEC = 9223372036, 854775807
_HEADER_TYPES = ('std_msgs/Header', 'std_msgs/msg/Header')
_CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
_STAMP_LE = struct.Struct('<iI')
_STAMP_BE = struct.Struct('>iI')

# A message handed to ``McapRecording.write``: (topic key, receive time [ns], CDR bytes).
Received = Tuple[int, int, bytes]


def duration_yaml(nanoseconds: Optional[int]) -> Dict[str, int]:
    """Return a duration as rosbag2 writes it: ``{sec, nsec}``; None or huge is infinite."""
    if nanoseconds is None or nanoseconds < 0 or nanoseconds >= INFINITE_SEC * 10 ** 9:
        return {'sec': INFINITE_SEC, 'nsec': INFINITE_NSEC}
    sec, nsec = divmod(int(nanoseconds), 10 ** 9)
    return {'sec': sec, 'nsec': nsec}


def qos_profile(history: str = 'unknown', depth: int = 0, reliability: str = 'reliable',
                durability: str = 'volatile', deadline_ns: Optional[int] = None,
                lifespan_ns: Optional[int] = None, liveliness: str = 'automatic',
                liveliness_lease_duration_ns: Optional[int] = None,
                avoid_ros_namespace_conventions: bool = False) -> Dict[str, object]:
    """
    Return one QoS profile in rosbag2's (metadata version 9) form and key order.

    Policies are the strings of rmw's ``rmw_qos_*_policy_to_str`` ('keep_last', 'reliable',
    'transient_local', 'automatic', ...) or 'unknown'; durations in nanoseconds, None for
    infinite. DDS does not tell a subscriber the publisher's history and depth: rosbag2 then
    records 'unknown' and 0, as the defaults here.
    """
    return {
        'history': history,
        'depth': int(depth),
        'reliability': reliability,
        'durability': durability,
        'deadline': duration_yaml(deadline_ns),
        'lifespan': duration_yaml(lifespan_ns),
        'liveliness': liveliness,
        'liveliness_lease_duration': duration_yaml(liveliness_lease_duration_ns),
        'avoid_ros_namespace_conventions': bool(avoid_ros_namespace_conventions),
    }


def qos_yaml(profiles: Sequence[Mapping[str, object]]) -> str:
    """Return the ``offered_qos_profiles`` string of a channel (block YAML, as yaml-cpp dumps)."""
    if not profiles:
        return '[]'
    return yaml.safe_dump([dict(profile) for profile in profiles], sort_keys=False,
                          default_flow_style=False).rstrip('\n')


def first_field_type(definition: str) -> str:
    """Return the type of the first field of a ``.msg`` text ('' if it has none)."""
    for line in definition.split('\n'):
        if line.startswith('=' * 80):
            break  # the dependencies follow
        line = line.split('#', 1)[0].strip()
        if not line:
            continue
        if '=' in line and len(line.split('=', 1)[0].split()) == 2:
            continue  # a constant: TYPE NAME=VALUE
        return line.split()[0]
    return ''


def stamped(type_name: str, definition: str) -> bool:
    """Tell whether a message starts with its time stamp (a std_msgs/Header, or Clock's clock)."""
    return type_name == _CLOCK_TYPE or first_field_type(definition) in _HEADER_TYPES


def stamp_ns(data: bytes) -> Optional[int]:
    """Return the time stamp at the start of a CDR message [ns], None if there is none."""
    if len(data) < 12 or data[0] != 0:
        return None
    sec, nanosec = (_STAMP_LE if data[1] & 1 else _STAMP_BE).unpack_from(data, 4)
    if sec < 0 or nanosec >= 10 ** 9:
        return None
    return sec * 1_000_000_000 + nanosec


class TopicInfo(NamedTuple):
    """A recorded topic as the bag metadata lists it."""

    name: str
    type_name: str
    qos_profiles: List[Dict[str, object]]
    type_hash: str = ''


class McapRecording:
    """
    One MCAP file being recorded: topics, batches of received messages, chunks, the summary.

    Not thread-safe: one thread at a time (the recorder guards it with a lock).

    Parameters
    ----------
    path : str
        The file; it must not exist (opened exclusively, so no recording is overwritten).
    compression : str
        'zstd', 'lz4' or 'none': of each chunk.
    library : str
        The header's library string.

    Raises
    ------
    OSError
        If the file cannot be created.

    """

    def __init__(self, path: str, compression: str = 'zstd', library: str = LIBRARY):
        if compression not in COMPRESSIONS:
            raise ParameterError(f'compression {compression!r} must be one of '
                                 f'{", ".join(COMPRESSIONS)}')
        self.path = os.path.abspath(path)
        self.compression = compression
        self.stream = open(self.path, 'xb')
        self.writer = Writer(self.stream, chunk_size=NEVER, compression=COMPRESSIONS[compression])
        self.writer.start(profile=PROFILE, library=library)
        self.stream.flush()
        self.topics: Dict[int, TopicInfo] = {}
        self._channels: Dict[int, int] = {}
        self._stamped: Dict[int, bool] = {}
        self._schemas: Dict[str, int] = {}
        self.counts: Dict[int, int] = {}
        self.chunks = 0
        self._unflushed = 0
        self.first_ns: Optional[int] = None
        self.last_ns: Optional[int] = None
        self.closed = False

    # -- writing --------------------------------------------------------------------------

    def add_topic(self, key: int, name: str, type_name: str,
                  qos_profiles: Sequence[Mapping[str, object]] = (), type_hash: str = '',
                  definition: Optional[str] = None) -> None:
        """
        Register topic ``name`` under ``key`` (the key the messages of ``write`` carry).

        The schema of ``type_name`` is written once per type; ``definition`` defaults to
        ``full_definition(type_name)`` (which raises if the .msg files are not installed).
        """
        if key in self._channels:
            raise ParameterError(f'topic key {key} is registered already')
        if definition is None:
            definition = full_definition(type_name)
        schema = self._schemas.get(type_name)
        if schema is None:
            schema = self.writer.register_schema(type_name, SCHEMA_ENCODING,
                                                 definition.encode('utf-8'))
            self._schemas[type_name] = schema
        profiles = [dict(profile) for profile in qos_profiles]
        metadata = {'offered_qos_profiles': qos_yaml(profiles), 'topic_type_hash': type_hash}
        self._channels[key] = self.writer.register_channel(name, MESSAGE_ENCODING, schema,
                                                           metadata)
        self._stamped[key] = stamped(type_name, definition)
        self.topics[key] = TopicInfo(name, type_name, profiles, type_hash)
        self.counts[key] = 0

    def has_topic(self, key: int) -> bool:
        """Tell whether ``key`` is registered."""
        return key in self._channels

    def write(self, batch: Iterable[Received]) -> int:
        """Add received messages to the open chunk (their topics registered); return how many."""
        add = self.writer.add_message
        channels = self._channels
        stamped_keys = self._stamped
        counts = self.counts
        written = 0
        first = last = None
        for key, log_time, data in batch:
            publish_time = log_time
            if stamped_keys[key]:
                stamp = stamp_ns(data)
                if stamp is not None:
                    publish_time = stamp
            sequence = counts[key]
            counts[key] = sequence + 1
            add(channels[key], log_time=log_time, data=data, publish_time=publish_time,
                sequence=sequence & 0xFFFFFFFF)
            written += 1
            if first is None or log_time < first:
                first = log_time
            if last is None or log_time > last:
                last = log_time
        self._unflushed += written
        if written:
            self.first_ns = first if self.first_ns is None else min(self.first_ns, first)
            self.last_ns = last if self.last_ns is None else max(self.last_ns, last)
        return written

    def flush(self) -> None:
        """End the open chunk (if it has messages) and hand every written byte to the OS."""
        self.writer.flush()
        if self._unflushed:
            self.chunks += 1
            self._unflushed = 0

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """Write a metadata record now (between chunks) and flush it to the OS."""
        self.writer.add_metadata(name, {str(key): str(value) for key, value in values.items()})
        self.stream.flush()

    @property
    def size(self) -> int:
        """Return the bytes written to the file so far."""
        return self.stream.tell()

    # -- closing --------------------------------------------------------------------------

    def bag_metadata(self) -> Dict[str, object]:
        """Return rosbag2's BagMetadata of the recording (the ``serialized_metadata`` dict)."""
        start = self.first_ns or 0
        duration = (self.last_ns - self.first_ns) if self.first_ns is not None else 0
        total = sum(self.counts.values())
        name = os.path.basename(self.path)
        return {
            'version': BAG_METADATA_VERSION,
            'storage_identifier': STORAGE_IDENTIFIER,
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': total,
            'topics_with_message_count': [
                {'topic_metadata': {
                    'name': topic.name, 'type': topic.type_name,
                    'serialization_format': MESSAGE_ENCODING,
                    'offered_qos_profiles': topic.qos_profiles,
                    'type_description_hash': topic.type_hash},
                 'message_count': self.counts[key]}
                for key, topic in self.topics.items()],
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [name],
            'files': [{'path': name, 'starting_time': {'nanoseconds_since_epoch': start},
                       'duration': {'nanoseconds': duration}, 'message_count': total}],
            'custom_data': None,
            'ros_distro': os.environ.get('ROS_DISTRO') or 'jazzy',
        }

    def message_counts(self) -> Dict[str, int]:
        """Return the messages written per topic name."""
        result: Dict[str, int] = {}
        for key, topic in self.topics.items():
            result[topic.name] = result.get(topic.name, 0) + self.counts[key]
        return result

    def close(self, metadata_yaml: bool = False) -> Optional[str]:
        """
        Finish the file: the last chunk, the counts and rosbag2 records, summary and footer.

        With ``metadata_yaml``, also write rosbag2's ``metadata.yaml`` beside the file
        (replacing it atomically) and return its path.
        """
        if self.closed:
            return None
        self.flush()
        self.add_metadata(COUNTS_METADATA, {name: str(count)
                                            for name, count in self.message_counts().items()})
        info = self.bag_metadata()
        self.add_metadata(ROSBAG2_METADATA, {
            'serialized_metadata': yaml.safe_dump(info, sort_keys=False,
                                                  default_flow_style=False)})
        self.writer.finish()
        self.stream.flush()
        os.fsync(self.stream.fileno())
        self.stream.close()
        self.closed = True
        if not metadata_yaml:
            return None
        target = os.path.join(os.path.dirname(self.path), BAG_METADATA_FILE)
        temporary = target + '.tmp'
        with open(temporary, 'w', encoding='utf-8') as stream:
            yaml.safe_dump({'rosbag2_bagfile_information': info}, stream, sort_keys=False,
                           default_flow_style=False)
        os.replace(temporary, target)
        return target

    def abort(self) -> None:
        """Close the file as it is (no summary): what a crash would leave, for tests."""
        if not self.closed:
            self.stream.close()
            self.closed = True
