"""
Read a recorded MCAP log of the ROS loop into numpy arrays, fast and tolerant of truncation.

The log is what the recorder (and ``ros2 bag record`` with the MCAP storage) writes: profile
``ros2``, ``ros2msg`` schemas, CDR messages on

- ``/plant/state`` (sensor_msgs/msg/JointState): name = [manipulator, wall],
  position = [x1, x2], velocity = [x1', x2'], effort = [-fw, fw], header.stamp = simulation time;
- ``/controller/command`` (geometry_msgs/msg/WrenchStamped): wrench.force.x = f, header.stamp =
  the stamp of the state it answers;
- ``/plant/applied`` (geometry_msgs/msg/Vector3Stamped, the contract of ``core.realtime``): what
  the plant held over each tick, header.stamp = t_k, vector = (f, delay t_k - t_answered [s] or
  NaN, code 0 fresh / 1 none / 2 stale); logs recorded before the plant published it have none;
- ``/parameter_events`` (rcl_interfaces/msg/ParameterEvent): later parameter changes;
- ``/clock``, ``/diagnostics`` and anything else: counted only;

plus a metadata record ``impact_sim_ros.parameters`` (the parameters when recording started, keys
``plant.<name>`` and ``controller.<name>``) and rosbag2's own metadata record ``rosbag2``.

Reading. The file is read front to back, one record at a time, like mcap's non-seeking
``StreamReader``, but with the truncation handled: a recorder killed with SIGKILL leaves no
summary and a partial last record, so the reader stops at the first record that runs past the
end of the file, keeps everything before it and sets ``truncated`` with a warning. A chunk that
fails to decompress, whose size is not the one its record states or whose CRC is wrong is
skipped with a warning. The chunks are then decompressed (zstd straight into place: their sizes
are known) into one buffer that holds every payload, padded so that each can be read as whole
8-byte words. A chunk's message index records say where its messages are; they are checked
for all chunks at once (each offset a message record inside its chunk, none overlapping the
next, the bytes between them, schemas and channels, walked) and a chunk whose index does not
hold is walked record by record instead. ``scan_log`` stops here: every message's channel, log
time and payload, undecoded (what ``impact-sim replay`` publishes).

Decoding. Messages are not turned into Python objects. The payloads of a topic are grouped by
length. Within a group, one message is parsed by a small CDR walker, which gives the layout (the
byte offsets of the stamp and of the float64 arrays) and checks the topic contract (joint names,
array lengths). Every message of the group whose other bytes (CDR header, frame_id, names,
sequence lengths, padding) equal that message's has, byte for byte, the same layout: the group
is compared with it as 8-byte words under a mask of those bytes, in blocks of rows that stay in
the cache, and the stamps and values of the matching rows are read from strided views of the
block at fixed offsets. Messages that differ are parsed the same way as a group of their own,
and after a few layouts one at a time; messages that break the contract or are not valid CDR
are skipped with a warning.
"""

from dataclasses import dataclass, field
import io
import mmap
import os
import struct
from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple
import zlib

from impact_sim_ros.contract import (
    APPLIED_CODES, APPLIED_FRESH, APPLIED_NONE, APPLIED_STALE, APPLIED_TOPIC, APPLIED_TYPE,
    COMMAND_TOPIC, COMMAND_TYPE, JOINT_NAMES, PARAMETER_EVENT_TYPE, PARAMETER_EVENTS_TOPIC,
    PARAMETERS_METADATA, STATE_TOPIC, STATE_TYPE)
from impact_sim_ros.errors import LogError
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Header, Metadata, Schema
import numpy as np
import yaml

ROSBAG2_METADATA = 'rosbag2'
MAGIC = b'\x89MCAP0\r\n'

_OP_HEADER = 0x01
_OP_FOOTER = 0x02
_OP_SCHEMA = 0x03
_OP_CHANNEL = 0x04
_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_MESSAGE_INDEX = 0x07
_OP_METADATA = 0x0C
_OP_DATA_END = 0x0F
_OPCODE_NAMES = {0x01: 'HEADER', 0x02: 'FOOTER', 0x03: 'SCHEMA', 0x04: 'CHANNEL',
                 0x05: 'MESSAGE', 0x06: 'CHUNK', 0x07: 'MESSAGE_INDEX', 0x08: 'CHUNK_INDEX',
                 0x09: 'ATTACHMENT', 0x0A: 'ATTACHMENT_INDEX', 0x0B: 'STATISTICS',
                 0x0C: 'METADATA', 0x0D: 'METADATA_INDEX', 0x0E: 'SUMMARY_OFFSET',
                 0x0F: 'DATA_END'}
_RECORD_HEAD = struct.Struct('<BQ')
# Message record body: channel_id u16, sequence u32, log_time u64, publish_time u64, data.
_MESSAGE_HEAD = 22
# Distinct layouts of one payload length decoded as groups before the rest go one by one.
_MAX_GROUP_LAYOUTS = 16
# Payloads are compared in blocks of this many rows (a few MB: the block stays in the cache).
_BLOCK_ROWS = 1 << 15
# Zero bytes after the last payload of ``LogRecords.buffer``: every payload can be read as
# whole 8-byte words.
PAYLOAD_PADDING = 8
# The most output per byte of a zstd frame: a 4-byte RLE block regenerates up to 128 KiB.
_ZSTD_MAX_RATIO = (128 * 1024) // 4
# ParameterValue.type -> field holding the value (rcl_interfaces/msg/ParameterType).
_PARAMETER_FIELDS = {1: 'bool_value', 2: 'integer_value', 3: 'double_value', 4: 'string_value',
                     5: 'byte_array_value', 6: 'bool_array_value', 7: 'integer_array_value',
                     8: 'double_array_value', 9: 'string_array_value'}


@dataclass(frozen=True)
class StateSamples:
    """
    The decoded ``/plant/state`` messages, sorted by stamp, one per stamp.

    Attributes
    ----------
    stamp_ns : numpy.ndarray of int64
        header.stamp [ns] (simulation time).
    t : numpy.ndarray of float64
        ``stamp_ns / 1e9`` [s].
    log_time_ns : numpy.ndarray of int64
        MCAP log time of each message [ns].
    x1, v1, x2, v2 : numpy.ndarray of float64
        position[0], velocity[0], position[1], velocity[1] [m, m/s].
    fw : numpy.ndarray of float64
        effort[1], the contact force [N].

    """

    stamp_ns: np.ndarray
    t: np.ndarray
    log_time_ns: np.ndarray
    x1: np.ndarray
    v1: np.ndarray
    x2: np.ndarray
    v2: np.ndarray
    fw: np.ndarray

    def __len__(self) -> int:
        return int(self.t.size)


@dataclass(frozen=True)
class CommandSamples:
    """
    The decoded ``/controller/command`` messages, sorted by stamp, one per stamp.

    Attributes
    ----------
    stamp_ns : numpy.ndarray of int64
        header.stamp [ns]: the stamp of the state each command answers.
    t : numpy.ndarray of float64
        ``stamp_ns / 1e9`` [s].
    f : numpy.ndarray of float64
        wrench.force.x [N].
    log_time_ns : numpy.ndarray of int64
        MCAP log time [ns].

    """

    stamp_ns: np.ndarray
    t: np.ndarray
    f: np.ndarray
    log_time_ns: np.ndarray

    def __len__(self) -> int:
        return int(self.t.size)


@dataclass(frozen=True)
class AppliedSamples:
    """
    The decoded ``/plant/applied`` messages, sorted by stamp, one per stamp (one per tick).

    Attributes
    ----------
    stamp_ns : numpy.ndarray of int64
        header.stamp [ns]: t_k, the stamp of the state the tick starts from.
    t : numpy.ndarray of float64
        ``stamp_ns / 1e9`` [s].
    f : numpy.ndarray of float64
        vector.x, the force held over ``[t_k, t_k+1)`` [N] (0 unless ``code`` is fresh).
    delay_s : numpy.ndarray of float64
        vector.y, ``t_k - t_answered`` of the newest command the plant had [s]; NaN with code
        ``APPLIED_NONE``.
    code : numpy.ndarray of int64
        vector.z: ``APPLIED_FRESH`` (0), ``APPLIED_NONE`` (1) or ``APPLIED_STALE`` (2).
    log_time_ns : numpy.ndarray of int64
        MCAP log time [ns].

    """

    stamp_ns: np.ndarray
    t: np.ndarray
    f: np.ndarray
    delay_s: np.ndarray
    code: np.ndarray
    log_time_ns: np.ndarray

    def __len__(self) -> int:
        return int(self.t.size)


def no_applied() -> AppliedSamples:
    """Return the ``AppliedSamples`` of a log without ``/plant/applied``."""
    empty = np.empty(0, dtype=np.int64)
    return AppliedSamples(stamp_ns=empty, t=np.empty(0), f=np.empty(0), delay_s=np.empty(0),
                          code=empty.copy(), log_time_ns=empty.copy())


class ParameterChange(NamedTuple):
    """One parameter change from ``/parameter_events``."""

    t_log: float  # log time [s]
    node: str  # e.g. '/plant'
    name: str  # e.g. 'Kv'
    value: object
    log_time_ns: int


@dataclass(frozen=True)
class RecordedParameters:
    """
    Parameters as recorded.

    Attributes
    ----------
    initial : dict
        The ``impact_sim_ros.parameters`` metadata when recording started, keys
        ``plant.<name>`` / ``controller.<name>``, values parsed to float (or bool) where they
        are numbers, else kept as strings. Empty if the log has no such record.
    changes : list of ParameterChange
        Changes of the plant's and the controller's parameters, in log order.

    """

    initial: Dict[str, object]
    changes: List[ParameterChange]


@dataclass(frozen=True)
class DecodeStats:
    """How the messages were decoded: in vectorised groups, singly, or skipped."""

    vectorised: int = 0
    single: int = 0
    skipped: int = 0
    layouts: int = 0


@dataclass(frozen=True)
class RecordedLog:
    """
    Everything ``read_log`` takes from a log.

    Attributes
    ----------
    path : str
        The file.
    profile, library : str
        From the MCAP header ('' if there was none).
    states : StateSamples
        ``/plant/state``.
    commands : CommandSamples
        ``/controller/command`` (possibly empty).
    parameters : RecordedParameters
        Start parameters and later changes.
    counts : dict of str to int
        Messages per topic, as read (before de-duplication).
    truncated : bool
        The file ended before its data section did (a killed recorder); only the complete
        records before the cut were read.
    warnings : list of str
        One line each: truncation, skipped chunks or messages, re-sent states, ...
    rosbag2 : dict
        The ``rosbag2`` metadata record's entries; ``serialized_metadata`` parsed from YAML where
        possible.
    topics : dict of str to str
        Topic -> schema (type) name.
    decode : dict of str to DecodeStats
        Per decoded topic.
    applied : AppliedSamples
        ``/plant/applied`` (empty if the log has none: recorded before the plant published it,
        or without that topic).

    """

    path: str
    profile: str
    library: str
    states: StateSamples
    commands: CommandSamples
    parameters: RecordedParameters
    counts: Dict[str, int]
    truncated: bool
    warnings: List[str]
    rosbag2: Dict[str, object] = field(default_factory=dict)
    topics: Dict[str, str] = field(default_factory=dict)
    decode: Dict[str, DecodeStats] = field(default_factory=dict)
    applied: AppliedSamples = field(default_factory=no_applied)


# -- CDR layouts -------------------------------------------------------------------------------

class _Malformed(Exception):
    """A payload that is no valid CDR of the expected type."""


class _Rejected(Exception):
    """Valid CDR that breaks the topic contract (names, array lengths)."""


@dataclass(frozen=True)
class _Layout:
    """Where a message's values lie; every other byte must match the group's reference."""

    order: str  # '<' or '>'
    doubles: Tuple[Tuple[int, int], ...]  # (offset, count) of float64 runs, in column order
    size: int

    def column_offsets(self) -> List[int]:
        """Return the byte offset of each float64 value, in column order."""
        return [offset + 8 * index for offset, count in self.doubles for index in range(count)]

    def value_mask(self) -> np.ndarray:
        mask = np.zeros(self.size, dtype=bool)
        mask[4:12] = True  # header.stamp
        for offset, count in self.doubles:
            mask[offset:offset + 8 * count] = True
        return mask


class _CdrWalker:
    """Minimal CDR (XCDR1, plain) reader that records offsets; alignment is from byte 4."""

    def __init__(self, payload: bytes):
        if len(payload) < 4 or payload[0] != 0 or payload[1] not in (0, 1):
            raise _Malformed('not plain CDR (encapsulation header)')
        self.data = payload
        self.order = '<' if payload[1] == 1 else '>'
        self.pos = 4

    def align(self, size: int) -> None:
        self.pos += (-(self.pos - 4)) % size

    def _take(self, size: int) -> int:
        start = self.pos
        if start + size > len(self.data):
            raise _Malformed('payload too short')
        self.pos += size
        return start

    def uint32(self) -> int:
        self.align(4)
        return struct.unpack_from(self.order + 'I', self.data, self._take(4))[0]

    def string(self) -> str:
        length = self.uint32()
        start = self._take(length)
        raw = self.data[start:start + length]
        if length and raw[-1] != 0:
            raise _Malformed('string without terminating NUL')
        try:
            return raw[:-1].decode('utf-8') if length else ''
        except UnicodeDecodeError:
            raise _Malformed('string is not UTF-8') from None

    def doubles(self, count: int) -> int:
        if count:
            self.align(8)
        return self._take(8 * count)

    def finish(self) -> int:
        # Some DDS implementations pad the serialized size to a multiple of 4.
        if len(self.data) - self.pos > 7:
            raise _Malformed(f'{len(self.data) - self.pos} unexpected trailing bytes')
        return len(self.data)


def _joint_state_layout(payload: bytes) -> _Layout:
    """Layout of a JointState payload with columns x1 x2 v1 v2 -fw fw."""
    walker = _CdrWalker(payload)
    walker._take(8)  # stamp: sec int32, nanosec uint32 at bytes 4..12
    walker.string()  # frame_id
    count = walker.uint32()
    if count > len(payload):
        raise _Malformed('name sequence longer than the payload')
    names = tuple(walker.string() for _ in range(count))
    runs = []
    counts = []
    for _ in range(3):
        length = walker.uint32()
        if 8 * length > len(payload):
            raise _Malformed('float64 sequence longer than the payload')
        runs.append((walker.doubles(length), length))
        counts.append(length)
    size = walker.finish()
    if names != JOINT_NAMES:
        raise _Rejected(f'name = {list(names)} must be {list(JOINT_NAMES)}')
    if counts != [2, 2, 2]:
        raise _Rejected(f'position/velocity/effort have {counts[0]}/{counts[1]}/{counts[2]} '
                        'entries, must have 2 each')
    return _Layout(order=walker.order, doubles=tuple(runs), size=size)


def _stamped_doubles_layout(payload: bytes, count: int) -> _Layout:
    """Layout of a Header followed by ``count`` float64 (the stamped geometry messages)."""
    walker = _CdrWalker(payload)
    walker._take(8)
    walker.string()
    offset = walker.doubles(count)
    return _Layout(order=walker.order, doubles=((offset, count),), size=walker.finish())


def _wrench_layout(payload: bytes) -> _Layout:
    """Layout of a WrenchStamped payload with columns force xyz, torque xyz."""
    return _stamped_doubles_layout(payload, 6)


def _vector3_layout(payload: bytes) -> _Layout:
    """Layout of a Vector3Stamped payload with columns x, y, z."""
    return _stamped_doubles_layout(payload, 3)


@dataclass
class _Decoded:
    """Values of the messages of one topic, in the order of the input rows."""

    decoded: np.ndarray  # bool per input row: decoded (else skipped)
    stamp_ns: np.ndarray  # int64 per input row (0 where not decoded)
    values: np.ndarray  # (columns, rows) float64 (undefined where not decoded)
    stats: DecodeStats
    rejected: Dict[str, int]


def _fixed_words(length: int, width: int, layout: Optional[_Layout]) -> np.ndarray:
    """
    Return the bytes a row must share with the reference, as a mask of ``width // 8`` words.

    That is every byte of the payload but the stamp and the float64 values (every byte if
    there is no layout); the bytes after the payload, up to ``width``, are not compared.
    """
    fixed = np.zeros(width, dtype=np.uint8)
    fixed[:length] = 0xFF
    if layout is not None:
        fixed[:layout.size][layout.value_mask()] = 0
    return fixed.view(np.uint64)


def _rows(raw: np.ndarray, starts: np.ndarray, width: int) -> np.ndarray:
    """Return the ``width`` bytes at each of ``starts`` as a (starts, width) uint8 matrix."""
    # A gather of one-item records is faster than one of a 2-D window view.
    records = np.ndarray((raw.size - width + 1,), dtype=f'V{width}', buffer=raw,
                         strides=(1,))
    return records[starts].view(np.uint8).reshape(starts.size, width)


def _match_rows(raw: np.ndarray, starts: np.ndarray, length: int, reference: np.ndarray,
                layout: Optional[_Layout], stamp_ns: np.ndarray, values: np.ndarray,
                rows: np.ndarray) -> np.ndarray:
    """
    Compare the payloads at ``starts`` with ``reference``; decode those that match.

    Rows are read as whole 8-byte words (``width`` = ``length`` rounded up to 8; ``raw`` has
    the padding for that after its last payload), in blocks that stay in the cache, and
    compared word by word through a mask of the fixed bytes. The stamp and the values of the
    matching rows are written to ``stamp_ns[rows]`` and ``values[:, rows]`` from strided views
    of the block (no copy of the columns). Returns the mask of the rows that differ.
    """
    width = -(-length // 8) * 8
    reference_words = np.zeros(width, dtype=np.uint8)
    reference_words[:length] = reference
    reference_words = reference_words.view(np.uint64)
    mask = _fixed_words(length, width, layout)
    differ = np.zeros(starts.size, dtype=bool)
    if layout is not None:
        integer = np.dtype(layout.order + 'i4')
        unsigned = np.dtype(layout.order + 'u4')
        real = np.dtype(layout.order + 'f8')
        columns = layout.column_offsets()
    for begin in range(0, starts.size, _BLOCK_ROWS):
        end = min(begin + _BLOCK_ROWS, starts.size)
        block = _rows(raw, starts[begin:end], width)
        # Whole rows: a column selection would cost more than the words it leaves out.
        changed = np.bitwise_xor(block.view(np.uint64), reference_words)
        np.bitwise_and(changed, mask, out=changed)
        odd = changed.any(axis=1)
        differ[begin:end] = odd
        if layout is None:
            continue
        target = rows[begin:end]
        if target[-1] - target[0] == end - begin - 1:
            target = slice(int(target[0]), int(target[-1]) + 1)  # consecutive rows
        if odd.any():
            keep = ~odd
            block = block[keep]
            target = rows[begin:end][keep]
        stamp_ns[target] = (_column(block, 4, integer).astype(np.int64) * 1_000_000_000
                            + _column(block, 8, unsigned).astype(np.int64))
        for index, offset in enumerate(columns):
            values[index, target] = _column(block, offset, real)
    return differ


def _column(block: np.ndarray, offset: int, dtype: np.dtype) -> np.ndarray:
    """Return the ``dtype`` value at byte ``offset`` of each row of ``block``, as a view."""
    return np.ndarray((block.shape[0],), dtype=dtype, buffer=block, offset=offset,
                      strides=(block.shape[1],))


def _decode_payloads(raw: np.ndarray, offsets: np.ndarray, lengths: np.ndarray,
                     layout_of: Callable[[bytes], _Layout], columns: int) -> _Decoded:
    """Decode payloads ``raw[offsets[i]:offsets[i] + lengths[i]]`` (see the module doc)."""
    count = offsets.size
    stamp_ns = np.zeros(count, dtype=np.int64)
    values = np.empty((columns, count))
    decoded = np.zeros(count, dtype=bool)
    rejected: Dict[str, int] = {}
    vectorised = single = skipped = layouts = 0

    def reject(reason: str, number: int) -> None:
        nonlocal skipped
        rejected[reason] = rejected.get(reason, 0) + number
        skipped += number

    if count and lengths.min() == lengths.max():
        groups = [(int(lengths[0]), np.arange(count))]
    else:
        groups = [(int(length), np.flatnonzero(lengths == length))
                  for length in np.unique(lengths)]
    for length, group in groups:
        if length < 12:
            reject('payload shorter than a header', group.size)
            continue
        pending = group
        attempts = 0
        while pending.size:
            first = int(offsets[pending[0]])
            reference = raw[first:first + length]
            attempts += 1
            try:
                layout = layout_of(reference.tobytes())
                if len(layout.column_offsets()) != columns:
                    raise AssertionError('layout column count')
            except (_Malformed, _Rejected) as error:
                layout = None
                reason = str(error)
            # Past a few layouts, one message at a time (its own rows only).
            rows = pending[:1] if attempts > _MAX_GROUP_LAYOUTS else pending
            differ = _match_rows(raw, offsets[rows], length, reference, layout, stamp_ns,
                                 values, rows)
            chosen = rows[~differ] if differ.any() else rows
            if layout is None:
                reject(reason, chosen.size)
            else:
                decoded[chosen] = True
                layouts += 1
                if chosen.size > 1:
                    vectorised += chosen.size
                else:
                    single += chosen.size
            if rows.size == pending.size:
                pending = rows[differ]
            else:
                pending = pending[1:]
    return _Decoded(decoded=decoded, stamp_ns=stamp_ns, values=values,
                    stats=DecodeStats(vectorised=vectorised, single=single, skipped=skipped,
                                      layouts=layouts),
                    rejected=rejected)


# -- MCAP records ------------------------------------------------------------------------------

@dataclass(frozen=True)
class LogChannel:
    """
    One channel of a log, with its schema.

    Attributes
    ----------
    channel_id : int
        The channel's id, which the messages refer to.
    topic, message_encoding : str
        As recorded (``message_encoding`` 'cdr' for ROS 2).
    schema_id : int
        0 if the channel has no schema.
    schema_name, schema_encoding : str
        The schema's type name (``sensor_msgs/msg/JointState``) and encoding (``ros2msg``);
        '' if the channel has no schema or its schema record is not in the log.
    schema_data : bytes
        The schema's text (the message definition).
    metadata : dict of str to str
        The channel's metadata (rosbag2: ``offered_qos_profiles``).

    """

    channel_id: int
    topic: str
    message_encoding: str
    schema_id: int
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    metadata: Dict[str, str]


class LogMetadataRecord(NamedTuple):
    """One metadata record: its name and its string map."""

    name: str
    metadata: Dict[str, str]


@dataclass(frozen=True)
class LogRecords:
    """
    The messages of an MCAP log, not decoded: what ``scan_log`` returns.

    The arrays hold one entry per message record, in file order.

    Attributes
    ----------
    path : str
        The file.
    profile, library : str
        From the MCAP header ('' if there was none).
    channels : dict of int to LogChannel
        By channel id.
    metadata : list of LogMetadataRecord
        The metadata records, in file order.
    channel_id, log_time_ns : numpy.ndarray of int64
        Per message: its channel and its MCAP log time [ns].
    offset, length : numpy.ndarray of int64
        Per message: where its payload lies in ``buffer``.
    buffer : numpy.ndarray of uint8
        Every payload; message ``i``'s is ``buffer[offset[i]:offset[i] + length[i]]``
        (``payload(i)``). ``PAYLOAD_PADDING`` zero bytes follow the last one.
    truncated : bool
        The file ended before its data section did (see the module docstring).
    warnings : list of str
        Truncation, skipped chunks and records, one line each.
    chunks : int
        Chunks read.

    """

    path: str
    profile: str
    library: str
    channels: Dict[int, LogChannel]
    metadata: List[LogMetadataRecord]
    channel_id: np.ndarray
    log_time_ns: np.ndarray
    offset: np.ndarray
    length: np.ndarray
    buffer: np.ndarray
    truncated: bool
    warnings: List[str]
    chunks: int

    def __len__(self) -> int:
        return int(self.offset.size)

    def payload(self, index: int) -> bytes:
        """Return the payload of message ``index`` as ``bytes``."""
        start = int(self.offset[index])
        return self.buffer[start:start + int(self.length[index])].tobytes()

    def topic_channels(self, topic: str) -> List[int]:
        """Return the ids of the channels of ``topic``, sorted."""
        return sorted(cid for cid, channel in self.channels.items() if channel.topic == topic)

    def counts(self) -> Dict[str, int]:
        """Return the number of messages per topic (``<unknown channel N>`` without one)."""
        result: Dict[str, int] = {}
        ids, tallies = np.unique(self.channel_id, return_counts=True)
        for cid, tally in zip(ids.tolist(), tallies.tolist()):
            record = self.channels.get(cid)
            topic = record.topic if record is not None else f'<unknown channel {cid}>'
            result[topic] = result.get(topic, 0) + tally
        return result


@dataclass
class _Chunk:
    """A chunk record of the data section, decompressed later, and its message indexes."""

    position: int
    compression: str
    uncompressed_size: int
    crc: int
    data: memoryview
    indexes: List[Optional[np.ndarray]] = field(default_factory=list)
    records: Optional[bytes] = None  # decompressed already (lz4)


class _Scanner:
    """Walk the records of one MCAP file front to back (see the module docstring)."""

    def __init__(self, path: str):
        self.path = path
        self.schemas: Dict[int, Schema] = {}
        self.channels: Dict[int, Channel] = {}
        self.metadata: List[Metadata] = []
        self.header: Optional[Header] = None
        self.warnings: List[str] = []
        self.truncated = False
        self.complete = False
        self.chunks = 0
        # The data section's chunks and loose message records (body views), in file order.
        self.items: List[object] = []
        self.buffer = np.zeros(PAYLOAD_PADDING, dtype=np.uint8)
        self.starts: List[np.ndarray] = []  # message record bodies in ``buffer``
        self.ends: List[np.ndarray] = []
        self._decompressor = None

    # Small records: parsed by mcap's own record classes.
    def _small(self, opcode: int, body) -> None:
        stream = ReadDataStream(io.BytesIO(body))
        try:
            if opcode == _OP_SCHEMA:
                schema = Schema.read(stream)
                self.schemas[schema.id] = schema
            elif opcode == _OP_CHANNEL:
                channel = Channel.read(stream)
                self.channels[channel.id] = channel
            elif opcode == _OP_METADATA:
                self.metadata.append(Metadata.read(stream))
            elif opcode == _OP_HEADER:
                self.header = Header.read(stream)
        except (struct.error, UnicodeDecodeError, EOFError, Exception) as error:
            # mcap raises its own EndOfFile (not an EOFError) on a short record.
            self.warnings.append(f'skipped a malformed {_OPCODE_NAMES[opcode]} record '
                                 f'({type(error).__name__})')

    def scan(self) -> None:
        try:
            stream = open(self.path, 'rb')
        except OSError as error:
            raise LogError(f'{self.path}: cannot read: {error.strerror or error}') from None
        with stream:
            mapped = None
            try:
                # Mapped, not read: the records are only looked at or decompressed once.
                if os.fstat(stream.fileno()).st_size:
                    mapped = mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ)
            except (OSError, ValueError):
                mapped = None  # not a regular file: read it
            try:
                data = mapped if mapped is not None else stream.read()
            except OSError as error:
                raise LogError(f'{self.path}: cannot read: {error.strerror or error}') from None
        view = memoryview(data)
        try:
            self._scan(view)
        finally:
            self._assemble()
            try:
                view.release()
                if mapped is not None:
                    mapped.close()
            except BufferError:  # a view still held after an error: the collector closes it
                pass

    def _scan(self, data: memoryview) -> None:
        size = len(data)
        if size == 0:
            raise LogError(f'{self.path}: empty file')
        if data[:len(MAGIC)] != MAGIC:
            raise LogError(f'{self.path}: not an MCAP file (no MCAP magic at the start)')
        position = len(MAGIC)
        unpack = _RECORD_HEAD.unpack_from
        chunk: Optional[_Chunk] = None  # the chunk that message index records follow
        while True:
            if position == size:
                self.truncated = True
                self.warnings.append(
                    f'the file ends at byte {position} without a data end or footer record '
                    '(the recording did not finish)')
                return
            if size - position < 9:
                self._cut(position, 'record header', 9, size - position)
                return
            opcode, length = unpack(data, position)
            if length > size - position - 9:
                self._cut(position, _OPCODE_NAMES.get(opcode, f'opcode {opcode:#x}'),
                          length, size - position - 9)
                return
            body = data[position + 9:position + 9 + length]
            if opcode == _OP_MESSAGE_INDEX:
                if chunk is not None:
                    chunk.indexes.append(_message_index(body))
            else:
                chunk = None
                if opcode in (_OP_DATA_END, _OP_FOOTER):
                    self.complete = True
                    return
                if opcode == _OP_CHUNK:
                    chunk = self._chunk(body, position)
                elif opcode == _OP_MESSAGE:
                    if length >= _MESSAGE_HEAD:
                        self.items.append(body)
                elif opcode in (_OP_SCHEMA, _OP_CHANNEL, _OP_METADATA, _OP_HEADER):
                    self._small(opcode, body)
            position += 9 + length

    def _cut(self, position: int, what: str, expected: int, available: int) -> None:
        if position == len(MAGIC) and what != 'record header':
            raise LogError(f'{self.path}: not a valid MCAP file (the first record after the '
                           f'magic claims {expected} bytes, {available} are left)')
        self.truncated = True
        self.warnings.append(
            f'the file is truncated: the {what} record at byte {position} needs {expected} '
            f'bytes, {max(available, 0)} are left; read up to the last complete record '
            f'({self._complete_chunks()} chunk(s))')

    def _complete_chunks(self) -> int:
        return sum(1 for item in self.items if isinstance(item, _Chunk))

    def _chunk(self, body: memoryview, offset: int) -> Optional[_Chunk]:
        try:
            uncompressed_size, crc = struct.unpack_from('<QI', body, 16)
            (name_length,) = struct.unpack_from('<I', body, 28)
            compression = bytes(body[32:32 + name_length]).decode('utf-8')
            (data_length,) = struct.unpack_from('<Q', body, 32 + name_length)
            start = 40 + name_length
            data = body[start:start + data_length]
            if len(data) != data_length:
                raise ValueError('records run past the chunk')
        except (struct.error, UnicodeDecodeError, ValueError) as error:
            self.warnings.append(f'skipped a malformed chunk at byte {offset}: {error}')
            return None
        chunk = _Chunk(position=offset, compression=compression,
                       uncompressed_size=uncompressed_size, crc=crc, data=data)
        if not self._size_holds(chunk):
            return None
        self.items.append(chunk)
        return chunk

    def _size_holds(self, chunk: _Chunk) -> bool:
        """
        Check the chunk's uncompressed size before the buffer is allocated for it.

        The size of the records without compression, the zstd frame's content size (or, if
        the frame has none, the most a zstd frame of that length can give: a 4-byte RLE block
        gives at most 128 KiB), the size of the lz4 records (decompressed here). A chunk that
        fails is skipped with a warning, so a corrupt size costs that chunk only.
        """
        compression, offset, size = chunk.compression, chunk.position, chunk.uncompressed_size
        try:
            if compression == '':
                holds = len(chunk.data) == size
            elif compression == 'zstd':
                import zstandard
                content = zstandard.frame_content_size(chunk.data)
                holds = (content == size if content >= 0
                         else size <= _ZSTD_MAX_RATIO * len(chunk.data))
            elif compression == 'lz4':
                import lz4.frame
                chunk.records = lz4.frame.decompress(chunk.data)
                holds = len(chunk.records) == size
            else:
                self.warnings.append(f'skipped a chunk at byte {offset}: unsupported '
                                     f'compression {compression!r}')
                return False
        except ImportError as error:
            self.warnings.append(f'skipped a {compression} chunk at byte {offset}: {error}')
            return False
        except Exception as error:  # zstandard.ZstdError, RuntimeError from lz4
            self.warnings.append(f'skipped a chunk at byte {offset}: cannot decompress '
                                 f'({type(error).__name__})')
            return False
        if not holds:
            self.warnings.append(f'skipped a corrupt chunk at byte {offset} '
                                 '(size or CRC mismatch)')
        return holds

    # -- after the walk: every payload into one buffer ----------------------------------------

    def _assemble(self) -> None:
        """Decompress the chunks into one buffer and register their message records."""
        total = PAYLOAD_PADDING
        for item in self.items:
            total += item.uncompressed_size if isinstance(item, _Chunk) else len(item)
        buffer = np.empty(total, dtype=np.uint8)
        view = memoryview(buffer)
        indexed: List[Tuple[int, _Chunk]] = []
        base = 0
        for item in self.items:
            if isinstance(item, _Chunk):
                size = item.uncompressed_size
                if not self._records(item, view[base:base + size]):
                    continue
                if item.indexes and all(index is not None for index in item.indexes):
                    indexed.append((base, item))
                else:
                    self._walk_chunk(view, base, item)
            else:
                size = len(item)
                view[base:base + size] = item
                self.starts.append(np.full(1, base, dtype=np.int64))
                self.ends.append(np.full(1, base + size, dtype=np.int64))
            base += size
        self.items = []
        buffer[base:base + PAYLOAD_PADDING] = 0
        self.buffer = buffer[:base + PAYLOAD_PADDING]
        if indexed:
            self._use_indexes(view, indexed)

    def _walk_chunk(self, view: memoryview, base: int, chunk: _Chunk) -> None:
        starts: List[int] = []
        ends: List[int] = []
        if not self._walk(view, base, base + chunk.uncompressed_size, starts, ends):
            self.warnings.append(f'chunk at byte {chunk.position}: a record runs past the '
                                 'chunk; the rest of the chunk was skipped')
        self.starts.append(np.asarray(starts, dtype=np.int64))
        self.ends.append(np.asarray(ends, dtype=np.int64))

    def _use_indexes(self, view: memoryview, indexed: List[Tuple[int, _Chunk]]) -> None:
        """
        Register the messages of the chunks from their message indexes, all chunks at once.

        A chunk's indexes are used if every byte of the chunk is accounted for: each indexed
        offset is a message record inside the chunk, none overlaps the next, and what lies
        between them (schemas, channels) is walked. Else the chunk is walked whole.
        """
        bases = np.array([base for base, _ in indexed], dtype=np.int64)
        sizes = np.array([chunk.uncompressed_size for _, chunk in indexed], dtype=np.int64)
        parts = [np.concatenate(chunk.indexes) for _, chunk in indexed]
        owner = np.repeat(np.arange(len(indexed)), [part.size for part in parts])
        local = np.concatenate(parts)
        bad = np.zeros(len(indexed), dtype=bool)
        bad[np.bincount(owner, minlength=len(indexed)) == 0] = True
        bad[owner[(local < 0) | (local + 9 > sizes[owner])]] = True
        keep = ~bad[owner]
        offsets = local[keep] + bases[owner[keep]]
        order = np.argsort(offsets, kind='stable')  # a merge of the sorted per-channel runs
        offsets = offsets[order]
        owner = owner[keep][order]
        if offsets.size > 1:
            first = np.concatenate([[True], offsets[1:] != offsets[:-1]])
            if not np.all(first):
                offsets, owner = offsets[first], owner[first]
        if offsets.size == 0:
            for chunk in range(len(indexed)):
                self._walk_chunk(view, int(bases[chunk]), indexed[chunk][1])
            return
        heads = _rows(self.buffer, offsets, 9)
        length = np.ndarray((offsets.size,), dtype='<u8', buffer=heads, offset=1,
                            strides=(9,)).astype(np.int64)
        ends = offsets + 9 + length
        chunk_end = bases[owner] + sizes[owner]
        broken = ((heads[:, 0] != _OP_MESSAGE) | (length < _MESSAGE_HEAD)
                  | (length > sizes[owner]) | (ends > chunk_end))
        bad[owner[broken]] = True
        same = owner[1:] == owner[:-1]
        bad[owner[:-1][same & (ends[:-1] > offsets[1:])]] = True
        # Bytes no index covers: before each message (from the chunk's start or the end of
        # the message before it) and after the last message of each chunk.
        opening = np.concatenate([[True], ~same])
        closing = np.concatenate([~same, [True]])
        before = np.where(opening, bases[owner], np.concatenate([[0], ends[:-1]]))
        gap_start = np.concatenate([before, ends[closing]])
        gap_end = np.concatenate([offsets, chunk_end[closing]])
        gap_owner = np.concatenate([owner, owner[closing]])
        gaps = np.flatnonzero((gap_end > gap_start) & ~bad[gap_owner])
        extra: Dict[int, Tuple[List[int], List[int]]] = {}  # unindexed messages per chunk
        for gap in gaps.tolist():
            chunk = int(gap_owner[gap])
            if bad[chunk]:
                continue
            found = extra.setdefault(chunk, ([], []))
            if not self._walk(view, int(gap_start[gap]), int(gap_end[gap]), *found):
                bad[chunk] = True
        keep = ~bad[owner]
        self.starts.append(offsets[keep] + 9)
        self.ends.append(ends[keep])
        for chunk, (found_starts, found_ends) in extra.items():
            if not bad[chunk] and found_starts:
                self.starts.append(np.asarray(found_starts, dtype=np.int64))
                self.ends.append(np.asarray(found_ends, dtype=np.int64))
        for chunk in np.flatnonzero(bad).tolist():
            self._walk_chunk(view, int(bases[chunk]), indexed[chunk][1])

    def _records(self, chunk: _Chunk, target: memoryview) -> bool:
        """Decompress the chunk's records into ``target``; check size and CRC (else False)."""
        compression, offset = chunk.compression, chunk.position
        size = len(target)
        try:
            if compression == '':
                complete = len(chunk.data) == size
                if complete:
                    target[:] = chunk.data
            elif compression == 'zstd':
                if self._decompressor is None:
                    import zstandard  # imported when the size was checked
                    self._decompressor = zstandard.ZstdDecompressor()
                # Straight into the buffer: the size is known from the chunk record.
                with self._decompressor.stream_reader(chunk.data) as reader:
                    filled = 0
                    while filled < size:
                        count = reader.readinto(target[filled:])
                        if not count:
                            break
                        filled += count
                    complete = filled == size and not reader.read(1)
            else:  # lz4, decompressed when its size was checked
                complete = len(chunk.records) == size
                if complete:
                    target[:] = chunk.records
                chunk.records = None
        except Exception as error:  # zstandard.ZstdError, RuntimeError from lz4
            self.warnings.append(f'skipped a chunk at byte {offset}: cannot decompress '
                                 f'({type(error).__name__})')
            return False
        if not complete or (chunk.crc and zlib.crc32(target) != chunk.crc):
            self.warnings.append(f'skipped a corrupt chunk at byte {offset} '
                                 '(size or CRC mismatch)')
            return False
        self.chunks += 1
        return True

    def _walk(self, records, position: int, stop: int, starts: List[int],
              ends: List[int]) -> bool:
        """Walk the records in ``records[position:stop]``; False if one runs past ``stop``."""
        unpack = _RECORD_HEAD.unpack_from
        while position + 9 <= stop:
            opcode, length = unpack(records, position)
            body = position + 9
            end = body + length
            if end > stop:
                return False
            if opcode == _OP_MESSAGE:
                if length >= _MESSAGE_HEAD:
                    starts.append(body)
                    ends.append(end)
            elif opcode in (_OP_SCHEMA, _OP_CHANNEL):
                self._small(opcode, records[body:end])
            position = end
        return position == stop

    def records(self) -> LogRecords:
        """Return what the walk found (after ``scan``)."""
        if self.starts:
            starts = np.concatenate(self.starts)
            ends = np.concatenate(self.ends)
            if starts.size > 1 and not np.all(starts[1:] > starts[:-1]):
                order = np.argsort(starts, kind='stable')  # back to file order
                starts, ends = starts[order], ends[order]
        else:
            starts = ends = np.empty(0, dtype=np.int64)
        channel_id = log_time = np.empty(0, dtype=np.int64)
        if starts.size:
            # Message record body: channel_id u16, sequence u32, log_time u64, publish_time
            # u64, data.
            head = _rows(self.buffer, starts, 14)
            channel_id = np.ndarray((starts.size,), dtype='<u2', buffer=head, offset=0,
                                    strides=(14,)).astype(np.int64)
            log_time = np.ndarray((starts.size,), dtype='<u8', buffer=head, offset=6,
                                  strides=(14,)).astype(np.int64)
        channels = {}
        for cid, channel in self.channels.items():
            schema = self.schemas.get(channel.schema_id)
            channels[cid] = LogChannel(
                channel_id=cid, topic=channel.topic, message_encoding=channel.message_encoding,
                schema_id=channel.schema_id,
                schema_name=schema.name if schema is not None else '',
                schema_encoding=schema.encoding if schema is not None else '',
                schema_data=bytes(schema.data) if schema is not None else b'',
                metadata=dict(channel.metadata))
        header = self.header
        return LogRecords(
            path=self.path, profile=header.profile if header else '',
            library=header.library if header else '', channels=channels,
            metadata=[LogMetadataRecord(record.name, dict(record.metadata))
                      for record in self.metadata],
            channel_id=channel_id, log_time_ns=log_time, offset=starts + _MESSAGE_HEAD,
            length=ends - starts - _MESSAGE_HEAD, buffer=self.buffer,
            truncated=self.truncated, warnings=list(self.warnings), chunks=self.chunks)


def _message_index(body: memoryview) -> Optional[np.ndarray]:
    """Return the record offsets of a message index record (None if it is malformed)."""
    if len(body) < 6:
        return None
    (length,) = struct.unpack_from('<I', body, 2)
    if length % 16 or 6 + length > len(body):
        return None
    pairs = np.frombuffer(body, dtype='<u8', count=length // 8, offset=6).reshape(-1, 2)
    return pairs[:, 1].astype(np.int64)


def scan_log(path: str) -> LogRecords:
    """
    Walk the records of the MCAP log at ``path``; decode no message.

    What ``read_log`` starts with, for tools that handle the payloads themselves (``impact-sim
    replay`` publishes them raw). The walk is the one of the module docstring: tolerant of a
    truncated file, skipping chunks that fail to decompress or whose CRC is wrong, with a
    warning each.

    Parameters
    ----------
    path : str
        An MCAP file.

    Returns
    -------
    LogRecords
        Channels, metadata and every message record's channel, log time and payload.

    Raises
    ------
    LogError
        If the file cannot be read, is empty or is not MCAP; one line naming the file.

    """
    path = os.fspath(path)
    scanner = _Scanner(path)
    scanner.scan()
    return scanner.records()


# -- assembling the log ------------------------------------------------------------------------

def _parse_value(text: str) -> object:
    if text in ('True', 'true'):
        return True
    if text in ('False', 'false'):
        return False
    try:
        return float(text)
    except ValueError:
        return text


def _sorted_unique(stamp_ns: np.ndarray, log_time_ns: np.ndarray, values: np.ndarray,
                   topic: str, warnings: List[str]):
    """Sort by stamp (stable) and keep the first message of each stamp (values by column)."""
    step = np.diff(stamp_ns)
    if step.size == 0 or step.min() > 0:
        return stamp_ns, log_time_ns, values  # the usual case: in order, no repeats
    backwards = int(np.count_nonzero(step < 0))
    if backwards:
        warnings.append(f'{topic}: {backwards} message(s) out of stamp order; sorted by stamp')
        order = np.argsort(stamp_ns, kind='stable')
        stamp_ns, log_time_ns, values = stamp_ns[order], log_time_ns[order], values[:, order]
    keep = np.ones(stamp_ns.size, dtype=bool)
    keep[1:] = stamp_ns[1:] != stamp_ns[:-1]
    if not np.all(keep):
        first = np.maximum.accumulate(np.where(keep, np.arange(keep.size), 0))
        reference = values[:, first]
        # NaN (an applied message's delay without a command) repeats itself.
        same = (values == reference) | (np.isnan(values) & np.isnan(reference))
        differing = ~keep & ~np.all(same, axis=0)
        note = (f'; {int(np.count_nonzero(differing))} of them with other values than the '
                'first' if np.any(differing) else ' (re-sent, identical)')
        warnings.append(f'{topic}: dropped {int(np.count_nonzero(~keep))} message(s) with a '
                        f'repeated stamp{note}')
        stamp_ns, log_time_ns, values = stamp_ns[keep], log_time_ns[keep], values[:, keep]
    return stamp_ns, log_time_ns, values


def _select(records: LogRecords, channel_ids: Sequence[int]) -> np.ndarray:
    """Return the indices of the messages on ``channel_ids``, in file order."""
    if not channel_ids:
        return np.empty(0, dtype=np.int64)
    channel = records.channel_id
    top = max(max(channel_ids), int(channel.max(initial=0))) + 1
    wanted = np.zeros(top, dtype=bool)
    wanted[list(channel_ids)] = True
    return np.flatnonzero(wanted[channel])


def _parameter_events(records: LogRecords, selected: np.ndarray,
                      warnings: List[str]) -> List[ParameterChange]:
    """Decode the (few) parameter events with mcap_ros2's dynamic decoder."""
    from mcap_ros2.decoder import DecoderFactory

    from impact_sim_ros.bag.msgdefs import full_definition

    factory = DecoderFactory()
    decoders = {}
    changes: List[ParameterChange] = []
    failures = 0
    log_times = records.log_time_ns[selected]
    for index in selected[np.argsort(log_times, kind='stable')].tolist():
        cid = int(records.channel_id[index])
        if cid not in decoders:
            channel = records.channels[cid]
            decoder = None
            try:
                if channel.schema_name == PARAMETER_EVENT_TYPE:
                    decoder = factory.decoder_for(channel.message_encoding, Schema(
                        id=channel.schema_id, name=channel.schema_name,
                        encoding=channel.schema_encoding, data=channel.schema_data))
                if decoder is None and channel.message_encoding == 'cdr':
                    text = full_definition(PARAMETER_EVENT_TYPE).encode()
                    decoder = factory.decoder_for(
                        'cdr', Schema(id=-1 - cid, name=PARAMETER_EVENT_TYPE,
                                      encoding='ros2msg', data=text))
            except Exception as error:  # a broken schema text, no .msg files
                warnings.append(f'{PARAMETER_EVENTS_TOPIC}: cannot decode ({error}); '
                                'parameter changes are ignored')
            decoders[cid] = decoder
        decoder = decoders[cid]
        if decoder is None:
            continue
        try:
            event = decoder(records.payload(index))
            node = str(event.node)
            parameters = list(event.new_parameters) + list(event.changed_parameters)
        except Exception:
            failures += 1
            continue
        if node.rstrip('/').split('/')[-1] not in ('plant', 'controller'):
            continue
        for parameter in parameters:
            name = _PARAMETER_FIELDS.get(int(parameter.value.type))
            if name is None:
                continue
            value = getattr(parameter.value, name)
            if isinstance(value, (list, tuple)):
                value = list(value)
            log_time = int(records.log_time_ns[index])
            changes.append(ParameterChange(t_log=log_time / 1e9, node=node,
                                           name=str(parameter.name), value=value,
                                           log_time_ns=log_time))
    if failures:
        warnings.append(f'{PARAMETER_EVENTS_TOPIC}: {failures} message(s) could not be decoded')
    return changes


def _rosbag2_metadata(records: List[LogMetadataRecord],
                      warnings: List[str]) -> Dict[str, object]:
    result: Dict[str, object] = {}
    for record in records:
        if record.name != ROSBAG2_METADATA:
            continue
        for key, value in record.metadata.items():
            result[key] = value
            if key == 'serialized_metadata':
                try:
                    result[key] = yaml.safe_load(value)
                except yaml.YAMLError:
                    warnings.append('rosbag2 metadata: serialized_metadata is not valid YAML')
    return result


def _reject_warnings(topic: str, decoded: _Decoded, warnings: List[str]) -> None:
    for reason, count in decoded.rejected.items():
        warnings.append(f'{topic}: skipped {count} message(s): {reason}')


def _cdr_channels(records: LogRecords, topic: str, type_name: str, warnings: List[str],
                  required: bool) -> List[int]:
    ids = records.topic_channels(topic)
    usable = []
    for cid in ids:
        channel = records.channels[cid]
        name = channel.schema_name
        if channel.message_encoding != 'cdr':
            problem = f'message encoding {channel.message_encoding!r}, expected cdr'
        elif name and name != type_name:
            problem = f'type {name}, expected {type_name}'
        else:
            usable.append(cid)
            continue
        if required and len(ids) == 1:
            raise LogError(f'{records.path}: {topic} has {problem}')
        warnings.append(f'{topic}: channel {cid} ignored: {problem}')
    return usable


def _decode_topic(records: LogRecords, raw: np.ndarray, selected: np.ndarray,
                  layout_of: Callable[[bytes], _Layout], topic: str, warnings: List[str],
                  columns: int = 6):
    """Decode the messages ``selected``; return (decoded, stamps, log times, values)."""
    decoded = _decode_payloads(raw, records.offset[selected], records.length[selected],
                               layout_of, columns)
    _reject_warnings(topic, decoded, warnings)
    stamp_ns, values = decoded.stamp_ns, decoded.values
    log_time = records.log_time_ns[selected]
    if not np.all(decoded.decoded):
        stamp_ns, log_time = stamp_ns[decoded.decoded], log_time[decoded.decoded]
        values = values[:, decoded.decoded]
    return decoded, stamp_ns, log_time, values


# The checks of /plant/applied messages, in order: (what is wrong, as the warning names it). A
# message that fails one is skipped (its tick falls back to the rules for logs without the
# topic); each is counted under the first it fails.
_APPLIED_RULES = (
    'vector.z (the code) not 0 (fresh), 1 (none) or 2 (stale)',
    'a non-finite vector.x (the force)',
    'vector.x (the force) != 0 with a code other than 0 (fresh): the plant holds f = 0 then',
    'vector.y (the delay) not finite with code 0 or 2 (a command was held or stale)',
    'vector.y (the delay) < 0 (a command answering a state after the tick)',
    'vector.y (the delay) not NaN with code 1 (none: the plant had no command)',
)


def _applied(records: LogRecords, raw: np.ndarray, warnings: List[str],
             decode: Dict[str, DecodeStats]) -> AppliedSamples:
    """Decode ``/plant/applied`` (see ``AppliedSamples``); empty if the log has none."""
    ids = _cdr_channels(records, APPLIED_TOPIC, APPLIED_TYPE, warnings, required=False)
    selected = _select(records, ids)
    if selected.size == 0:
        return no_applied()
    decoded, stamp, log_time, values = _decode_topic(
        records, raw, selected, _vector3_layout, APPLIED_TOPIC, warnings, columns=3)
    decode[APPLIED_TOPIC] = decoded.stats
    force, delay, code = values
    known = np.isin(code, list(APPLIED_CODES))
    held = known & ((code == APPLIED_FRESH) | (code == APPLIED_STALE))
    failures = (
        ~known,
        ~np.isfinite(force),
        (force != 0.0) & (code != APPLIED_FRESH),
        held & ~np.isfinite(delay),
        delay < 0.0,
        (code == APPLIED_NONE) & ~np.isnan(delay),
    )
    usable = np.ones(stamp.size, dtype=bool)
    for rule, failed in zip(_APPLIED_RULES, failures):
        failed = failed & usable
        if np.any(failed):
            warnings.append(f'{APPLIED_TOPIC}: skipped {int(np.count_nonzero(failed))} '
                            f'message(s) with {rule}')
            usable &= ~failed
    if not np.all(usable):
        stamp, log_time, values = stamp[usable], log_time[usable], values[:, usable]
    stamp, log_time, values = _sorted_unique(stamp, log_time, values, APPLIED_TOPIC, warnings)
    return AppliedSamples(stamp_ns=stamp, t=stamp / 1e9, f=values[0].copy(),
                          delay_s=values[1].copy(), code=values[2].astype(np.int64),
                          log_time_ns=log_time)


def read_log(path: str) -> RecordedLog:
    """
    Read the log at ``path`` (see the module docstring).

    Parameters
    ----------
    path : str
        An MCAP file.

    Returns
    -------
    RecordedLog
        The decoded states, commands, applied forces, parameters, counts and warnings.

    Raises
    ------
    LogError
        If the file cannot be read, is empty, is not MCAP, has no ``/plant/state`` topic or no
        usable ``/plant/state`` message (e.g. it was cut before the first chunk was complete).
        The message is one line naming the file.

    """
    records = scan_log(path)
    path = records.path
    warnings = list(records.warnings)
    raw = records.buffer
    counts = records.counts()
    topics = {channel.topic: channel.schema_name for channel in records.channels.values()}

    truncated_note = ' (the file is truncated)' if records.truncated else ''
    if STATE_TOPIC not in topics:
        listed = ', '.join(sorted(topics)) or 'none'
        raise LogError(f'{path}: no {STATE_TOPIC} topic{truncated_note}; topics: {listed}')
    state_ids = _cdr_channels(records, STATE_TOPIC, STATE_TYPE, warnings, required=True)
    selected = _select(records, state_ids)
    if selected.size == 0:
        raise LogError(f'{path}: no {STATE_TOPIC} messages{truncated_note}')
    decoded, stamp_ns, state_log, values = _decode_topic(
        records, raw, selected, _joint_state_layout, STATE_TOPIC, warnings)
    if stamp_ns.size == 0:
        reasons = '; '.join(decoded.rejected) or 'none decodable'
        raise LogError(f'{path}: no usable {STATE_TOPIC} messages: {reasons}')
    finite = np.isfinite(values).all(axis=0)
    if not np.all(finite):
        warnings.append(f'{STATE_TOPIC}: skipped {int(np.count_nonzero(~finite))} message(s) '
                        'with non-finite values')
        stamp_ns, state_log, values = stamp_ns[finite], state_log[finite], values[:, finite]
    stamp_ns, state_log, values = _sorted_unique(stamp_ns, state_log, values, STATE_TOPIC,
                                                 warnings)
    if stamp_ns.size == 0:
        raise LogError(f'{path}: no usable {STATE_TOPIC} messages: all have non-finite values')
    # Rows: position x1 x2, velocity v1 v2, effort -fw fw.
    mismatch = values[4] != -values[5]
    if np.any(mismatch):
        warnings.append(f'{STATE_TOPIC}: {int(np.count_nonzero(mismatch))} message(s) with '
                        'effort[0] != -effort[1]; fw = effort[1] is used')
    states = StateSamples(
        stamp_ns=stamp_ns, t=stamp_ns / 1e9, log_time_ns=state_log, x1=values[0],
        v1=values[2], x2=values[1], v2=values[3], fw=values[5])
    decode = {STATE_TOPIC: decoded.stats}

    command_ids = _cdr_channels(records, COMMAND_TOPIC, COMMAND_TYPE, warnings,
                                required=False)
    selected = _select(records, command_ids)
    if selected.size:
        decoded, stamp, command_log, values = _decode_topic(
            records, raw, selected, _wrench_layout, COMMAND_TOPIC, warnings)
        decode[COMMAND_TOPIC] = decoded.stats
        usable = np.isfinite(values[0])
        if not np.all(usable):
            warnings.append(f'{COMMAND_TOPIC}: skipped {int(np.count_nonzero(~usable))} '
                            'command(s) with a non-finite force')
        others = np.any(values[1:] != 0.0, axis=0) & usable
        if np.any(others):
            warnings.append(f'{COMMAND_TOPIC}: {int(np.count_nonzero(others))} command(s) with '
                            'wrench components other than force.x (the plant rejects them); '
                            'skipped')
        usable &= ~others
        force = values[:1]
        if not np.all(usable):
            stamp, command_log, force = stamp[usable], command_log[usable], force[:, usable]
        stamp, command_log, force = _sorted_unique(stamp, command_log, force, COMMAND_TOPIC,
                                                   warnings)
        commands = CommandSamples(stamp_ns=stamp, t=stamp / 1e9, f=force[0].copy(),
                                  log_time_ns=command_log)
    else:
        empty = np.empty(0, dtype=np.int64)
        commands = CommandSamples(stamp_ns=empty, t=np.empty(0), f=np.empty(0),
                                  log_time_ns=empty)

    applied = _applied(records, raw, warnings, decode)

    initial: Dict[str, object] = {}
    for record in records.metadata:
        if record.name == PARAMETERS_METADATA:
            initial.update({key: _parse_value(value) for key, value in record.metadata.items()})
    selected = _select(records, records.topic_channels(PARAMETER_EVENTS_TOPIC))
    changes: List[ParameterChange] = []
    if selected.size:
        changes = _parameter_events(records, selected, warnings)

    return RecordedLog(
        path=path, profile=records.profile, library=records.library, states=states,
        commands=commands, parameters=RecordedParameters(initial=initial, changes=changes),
        counts=counts, truncated=records.truncated, warnings=warnings,
        rosbag2=_rosbag2_metadata(records.metadata, warnings), topics=topics, decode=decode,
        applied=applied)
