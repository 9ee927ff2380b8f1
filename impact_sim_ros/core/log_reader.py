"""
Read a recorded MCAP log of the ROS loop into numpy arrays, fast and tolerant of truncation.

The log is what the recorder (and ``ros2 bag record`` with the MCAP storage) writes: profile
``ros2``, ``ros2msg`` schemas, CDR messages on

- ``/plant/state`` (sensor_msgs/msg/JointState): name = [manipulator, wall],
  position = [x1, x2], velocity = [x1', x2'], effort = [-fw, fw], header.stamp = simulation time;
- ``/controller/command`` (geometry_msgs/msg/WrenchStamped): wrench.force.x = f, header.stamp =
  the stamp of the state it answers;
- ``/parameter_events`` (rcl_interfaces/msg/ParameterEvent): later parameter changes;
- ``/clock``, ``/diagnostics`` and anything else: counted only;

plus a metadata record ``impact_sim_ros.parameters`` (the parameters when recording started, keys
``plant.<name>`` and ``controller.<name>``) and rosbag2's own metadata record ``rosbag2``.

Reading. The file is read front to back, one record at a time, like mcap's non-seeking
``StreamReader``, but with the truncation handled: a recorder killed with SIGKILL leaves no
summary and a partial last record, so the reader stops at the first record that runs past the
end of the file, keeps everything before it and sets ``truncated`` with a warning. A chunk that
fails to decompress or whose CRC is wrong is skipped with a warning.

Decoding. Messages are not turned into Python objects. The records inside each chunk are walked
for their offsets only; the payloads of a topic are then grouped by length. Within a group, one
message is parsed by a small CDR walker, which gives the layout (the byte offsets of the stamp
and of the float64 arrays) and checks the topic contract (joint names, array lengths). Every
message of the group whose other bytes (CDR header, frame_id, names, sequence lengths, padding)
equal that message's has, byte for byte, the same layout, so its values are read for the whole
group at once with ``numpy`` at fixed offsets. Messages that differ are parsed the same way as
a group of their own, and after a few layouts one at a time; messages that break the contract or
are not valid CDR are skipped with a warning.
"""

from dataclasses import dataclass, field
import io
import os
import struct
from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple
import zlib

from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Header, Metadata, Schema
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
import yaml

STATE_TOPIC = '/plant/state'
COMMAND_TOPIC = '/controller/command'
PARAMETER_EVENTS_TOPIC = '/parameter_events'
STATE_TYPE = 'sensor_msgs/msg/JointState'
COMMAND_TYPE = 'geometry_msgs/msg/WrenchStamped'
PARAMETER_EVENT_TYPE = 'rcl_interfaces/msg/ParameterEvent'
PARAMETERS_METADATA = 'impact_sim_ros.parameters'
ROSBAG2_METADATA = 'rosbag2'
JOINT_NAMES = ('manipulator', 'wall')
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
# ParameterValue.type -> field holding the value (rcl_interfaces/msg/ParameterType).
_PARAMETER_FIELDS = {1: 'bool_value', 2: 'integer_value', 3: 'double_value', 4: 'string_value',
                     5: 'byte_array_value', 6: 'bool_array_value', 7: 'integer_array_value',
                     8: 'double_array_value', 9: 'string_array_value'}


class LogError(ValueError):
    """The file is no usable log (not MCAP, empty, no /plant/state ...); one-line message."""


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


def _wrench_layout(payload: bytes) -> _Layout:
    """Layout of a WrenchStamped payload with columns force xyz, torque xyz."""
    walker = _CdrWalker(payload)
    walker._take(8)
    walker.string()
    offset = walker.doubles(6)
    return _Layout(order=walker.order, doubles=((offset, 6),), size=walker.finish())


@dataclass
class _Decoded:
    """Values of the decodable messages of one topic, in the order of the input rows."""

    rows: np.ndarray  # indices into the input
    stamp_ns: np.ndarray
    values: np.ndarray  # (rows, columns) float64
    stats: DecodeStats
    rejected: Dict[str, int]


def _extract(matrix: np.ndarray, layout: _Layout) -> Tuple[np.ndarray, np.ndarray]:
    """Stamps [ns] and the float64 columns of rows of equal layout (uint8 matrix)."""
    integer = np.dtype(layout.order + 'i4')
    unsigned = np.dtype(layout.order + 'u4')
    real = np.dtype(layout.order + 'f8')
    sec = np.ascontiguousarray(matrix[:, 4:8]).view(integer)[:, 0].astype(np.int64)
    nanosec = np.ascontiguousarray(matrix[:, 8:12]).view(unsigned)[:, 0].astype(np.int64)
    columns = [np.ascontiguousarray(matrix[:, offset:offset + 8 * count]).view(real)
               for offset, count in layout.doubles]
    values = np.hstack(columns).astype(np.float64) if columns else np.empty((len(matrix), 0))
    return sec * 1_000_000_000 + nanosec, values


def _decode_payloads(buffer: np.ndarray, offsets: np.ndarray, lengths: np.ndarray,
                     layout_of: Callable[[bytes], _Layout], columns: int) -> _Decoded:
    """Decode payloads ``buffer[offsets[i]:offsets[i] + lengths[i]]`` (see the module doc)."""
    rows_out: List[np.ndarray] = []
    stamps_out: List[np.ndarray] = []
    values_out: List[np.ndarray] = []
    rejected: Dict[str, int] = {}
    vectorised = single = skipped = layouts = 0

    def reject(reason: str, count: int) -> None:
        nonlocal skipped
        rejected[reason] = rejected.get(reason, 0) + count
        skipped += count

    for length in np.unique(lengths):
        group = np.flatnonzero(lengths == length)
        length = int(length)
        if length < 12:
            reject('payload shorter than a header', group.size)
            continue
        windows = sliding_window_view(buffer, length)
        matrix = windows[offsets[group]]
        pending = np.arange(group.size)
        attempts = 0
        while pending.size:
            reference = matrix[pending[0]]
            attempts += 1
            try:
                layout = layout_of(reference.tobytes())
            except (_Malformed, _Rejected) as error:
                layout = None
                reason = str(error)
            if attempts > _MAX_GROUP_LAYOUTS:
                chosen = pending[:1]
            else:
                # Rows whose fixed bytes equal the reference's (all bytes if it is no layout).
                rows = matrix if pending.size == group.size else matrix[pending]
                fixed = np.full(length, 0xFF, dtype=np.uint8)
                if layout is not None:
                    fixed[layout.value_mask()] = 0
                differ = np.bitwise_and(np.bitwise_xor(rows, reference), fixed).any(axis=1)
                chosen = pending[~differ]
            if layout is None:
                reject(reason, chosen.size)
            else:
                stamps, values = _extract(matrix[chosen], layout)
                if values.shape[1] != columns:
                    raise AssertionError('layout column count')
                rows_out.append(group[chosen])
                stamps_out.append(stamps)
                values_out.append(values)
                layouts += 1
                if chosen.size > 1:
                    vectorised += chosen.size
                else:
                    single += chosen.size
            pending = np.setdiff1d(pending, chosen, assume_unique=True)
    if rows_out:
        rows = np.concatenate(rows_out)
        order = np.argsort(rows, kind='stable')
        decoded = _Decoded(rows=rows[order], stamp_ns=np.concatenate(stamps_out)[order],
                           values=np.vstack(values_out)[order], stats=DecodeStats(), rejected={})
    else:
        decoded = _Decoded(rows=np.empty(0, dtype=np.int64), stamp_ns=np.empty(0, np.int64),
                           values=np.empty((0, columns)), stats=DecodeStats(), rejected={})
    decoded.stats = DecodeStats(vectorised=vectorised, single=single, skipped=skipped,
                                layouts=layouts)
    decoded.rejected = rejected
    return decoded


# -- MCAP records ------------------------------------------------------------------------------

@dataclass
class _Messages:
    """Offsets of message records in the joined chunk buffer."""

    channel: List[np.ndarray] = field(default_factory=list)
    log_time: List[np.ndarray] = field(default_factory=list)
    offset: List[np.ndarray] = field(default_factory=list)
    length: List[np.ndarray] = field(default_factory=list)


class _Scanner:
    """Walk the records of one MCAP file front to back (see the module docstring)."""

    def __init__(self, path: str):
        self.path = path
        self.schemas: Dict[int, Schema] = {}
        self.channels: Dict[int, Channel] = {}
        self.metadata: List[Metadata] = []
        self.header: Optional[Header] = None
        self.pieces: List[bytes] = []
        self.base = 0
        self.messages = _Messages()
        self.warnings: List[str] = []
        self.truncated = False
        self.complete = False
        self.chunks = 0
        self.pending: Optional[Tuple[bytes, int]] = None
        self.index_offsets: List[Optional[np.ndarray]] = []

    # Small records: parsed by mcap's own record classes.
    def _small(self, opcode: int, body: bytes) -> None:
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

    def _add_piece(self, data: bytes, starts: List[int], ends: List[int]) -> None:
        """Register message records (body ``start``..``end``) of the buffer ``data``."""
        if len(starts):
            body = np.asarray(starts, dtype=np.int64)
            end = np.asarray(ends, dtype=np.int64)
            raw = np.frombuffer(data, dtype=np.uint8)
            head = sliding_window_view(raw, 14)[body]
            self.messages.channel.append(
                np.ascontiguousarray(head[:, 0:2]).view('<u2')[:, 0].astype(np.int64))
            self.messages.log_time.append(
                np.ascontiguousarray(head[:, 6:14]).view('<u8')[:, 0].astype(np.int64))
            self.messages.offset.append(body + _MESSAGE_HEAD + self.base)
            self.messages.length.append(end - body - _MESSAGE_HEAD)
        self.pieces.append(data)
        self.base += len(data)

    def _chunk(self, body: bytes, offset: int) -> None:
        try:
            uncompressed_size, crc = struct.unpack_from('<QI', body, 16)
            (name_length,) = struct.unpack_from('<I', body, 28)
            compression = body[32:32 + name_length].decode('utf-8')
            (data_length,) = struct.unpack_from('<Q', body, 32 + name_length)
            start = 40 + name_length
            data = body[start:start + data_length]
            if len(data) != data_length:
                raise ValueError('records run past the chunk')
        except (struct.error, UnicodeDecodeError, ValueError) as error:
            self.warnings.append(f'skipped a malformed chunk at byte {offset}: {error}')
            return
        try:
            if compression == '':
                records = data
            elif compression == 'zstd':
                import zstandard
                records = zstandard.ZstdDecompressor().decompress(
                    data, max_output_size=uncompressed_size)
            elif compression == 'lz4':
                import lz4.frame
                records = lz4.frame.decompress(data)
            else:
                self.warnings.append(f'skipped a chunk at byte {offset}: unsupported '
                                     f'compression {compression!r}')
                return
        except ImportError as error:
            self.warnings.append(f'skipped a {compression} chunk at byte {offset}: {error}')
            return
        except Exception as error:  # zstandard.ZstdError, RuntimeError from lz4
            self.warnings.append(f'skipped a chunk at byte {offset}: cannot decompress '
                                 f'({type(error).__name__})')
            return
        if len(records) != uncompressed_size or (crc and zlib.crc32(records) != crc):
            self.warnings.append(f'skipped a corrupt chunk at byte {offset} '
                                 '(size or CRC mismatch)')
            return
        self.chunks += 1
        # The message index records that follow the chunk say where its messages are.
        self.pending = (records, offset)
        self.index_offsets = []

    def _message_index(self, body: bytes) -> None:
        if self.pending is None or len(body) < 6:
            return
        (length,) = struct.unpack_from('<I', body, 2)
        if length % 16 or 6 + length > len(body):
            self.index_offsets.append(None)
            return
        pairs = np.frombuffer(body, dtype='<u8', count=length // 8, offset=6).reshape(-1, 2)
        self.index_offsets.append(pairs[:, 1].astype(np.int64))

    def _flush(self) -> None:
        """Register the messages of the last chunk: from its indexes if they hold, else walk."""
        if self.pending is None:
            return
        records, offset = self.pending
        self.pending = None
        indexes, self.index_offsets = self.index_offsets, []
        if indexes and all(index is not None for index in indexes):
            if self._indexed(records, np.unique(np.concatenate(indexes))):
                return
        starts: List[int] = []
        ends: List[int] = []
        if not self._walk(records, 0, len(records), starts, ends):
            self.warnings.append(f'chunk at byte {offset}: a record runs past the chunk; '
                                 'the rest of the chunk was skipped')
        self._add_piece(records, starts, ends)

    def _indexed(self, records: bytes, offsets: np.ndarray) -> bool:
        """Use the index offsets if every byte of the chunk is accounted for (gaps walked)."""
        size = len(records)
        if offsets.size == 0 or offsets[0] < 0 or offsets[-1] + 9 > size:
            return False
        head = sliding_window_view(np.frombuffer(records, dtype=np.uint8), 9)[offsets]
        length = np.ascontiguousarray(head[:, 1:9]).view('<u8')[:, 0]
        if np.any(head[:, 0] != _OP_MESSAGE) or np.any(length < _MESSAGE_HEAD) or np.any(
                length > size):
            return False
        ends = offsets + 9 + length.astype(np.int64)
        if ends[-1] > size or np.any(ends[:-1] > offsets[1:]):
            return False
        starts_extra: List[int] = []
        ends_extra: List[int] = []
        gap_start = np.concatenate([[0], ends])
        gap_end = np.concatenate([offsets, [size]])
        for begin in np.flatnonzero(gap_end > gap_start):
            if not self._walk(records, int(gap_start[begin]), int(gap_end[begin]),
                              starts_extra, ends_extra):
                return False
        starts = np.concatenate([offsets + 9, np.asarray(starts_extra, dtype=np.int64)])
        ends = np.concatenate([ends, np.asarray(ends_extra, dtype=np.int64)])
        order = np.argsort(starts, kind='stable')
        self._add_piece(records, starts[order], ends[order])
        return True

    def _walk(self, records: bytes, position: int, stop: int, starts: List[int],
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

    def scan(self) -> None:
        try:
            stream = open(self.path, 'rb')
        except OSError as error:
            raise LogError(f'{self.path}: cannot read: {error.strerror or error}') from None
        with stream:
            try:
                self._scan(stream)
            finally:
                self._flush()

    def _scan(self, stream) -> None:
        size = os.fstat(stream.fileno()).st_size
        if size == 0:
            raise LogError(f'{self.path}: empty file')
        if stream.read(len(MAGIC)) != MAGIC:
            raise LogError(f'{self.path}: not an MCAP file (no MCAP magic at the start)')
        position = len(MAGIC)
        while True:
            head = stream.read(9)
            if len(head) == 0:
                self.truncated = True
                self.warnings.append(
                    f'the file ends at byte {position} without a data end or footer record '
                    '(the recording did not finish)')
                return
            if len(head) < 9:
                self._cut(position, 'record header', 9, len(head))
                return
            opcode, length = _RECORD_HEAD.unpack(head)
            if length > size - position - 9:
                self._cut(position, _OPCODE_NAMES.get(opcode, f'opcode {opcode:#x}'),
                          length, size - position - 9)
                return
            if opcode == _OP_MESSAGE_INDEX:
                self._message_index(stream.read(length))
                position += 9 + length
                continue
            self._flush()
            if opcode in (_OP_DATA_END, _OP_FOOTER):
                self.complete = True
                return
            if opcode in (_OP_CHUNK, _OP_MESSAGE, _OP_SCHEMA, _OP_CHANNEL, _OP_METADATA,
                          _OP_HEADER):
                body = stream.read(length)
                if opcode == _OP_CHUNK:
                    self._chunk(body, position)
                elif opcode == _OP_MESSAGE:
                    if length >= _MESSAGE_HEAD:
                        self._add_piece(body, [0], [len(body)])
                else:
                    self._small(opcode, body)
            else:
                stream.seek(length, os.SEEK_CUR)
            position += 9 + length

    def _cut(self, position: int, what: str, expected: int, available: int) -> None:
        if position == len(MAGIC) and what != 'record header':
            raise LogError(f'{self.path}: not a valid MCAP file (the first record after the '
                           f'magic claims {expected} bytes, {available} are left)')
        self.truncated = True
        self.warnings.append(
            f'the file is truncated: the {what} record at byte {position} needs {expected} '
            f'bytes, {max(available, 0)} are left; read up to the last complete record '
            f'({self.chunks} chunk(s))')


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
    """Sort by stamp (stable) and keep the first message of each stamp."""
    if stamp_ns.size and np.any(np.diff(stamp_ns) < 0):
        count = int(np.count_nonzero(np.diff(stamp_ns) < 0))
        warnings.append(f'{topic}: {count} message(s) out of stamp order; sorted by stamp')
    order = np.argsort(stamp_ns, kind='stable')
    stamp_ns, log_time_ns, values = stamp_ns[order], log_time_ns[order], values[order]
    keep = np.ones(stamp_ns.size, dtype=bool)
    keep[1:] = stamp_ns[1:] != stamp_ns[:-1]
    if not np.all(keep):
        first = np.maximum.accumulate(np.where(keep, np.arange(keep.size), 0))
        differing = ~keep & np.any(values != values[first], axis=1)
        note = (f'; {int(np.count_nonzero(differing))} of them with other values than the '
                'first' if np.any(differing) else ' (re-sent, identical)')
        warnings.append(f'{topic}: dropped {int(np.count_nonzero(~keep))} message(s) with a '
                        f'repeated stamp{note}')
    return stamp_ns[keep], log_time_ns[keep], values[keep]


def _topic_channels(scanner: _Scanner, topic: str) -> List[int]:
    return sorted(cid for cid, channel in scanner.channels.items() if channel.topic == topic)


def _schema_name(scanner: _Scanner, channel: Channel) -> str:
    schema = scanner.schemas.get(channel.schema_id)
    return schema.name if schema is not None else ''


def _select(channel_ids: Sequence[int], channel: np.ndarray) -> np.ndarray:
    return np.isin(channel, np.asarray(list(channel_ids), dtype=np.int64))


def _parameter_events(scanner: _Scanner, buffer: bytes, offsets: np.ndarray,
                      lengths: np.ndarray, log_times: np.ndarray, channel_ids: np.ndarray,
                      warnings: List[str]) -> List[ParameterChange]:
    """Decode the (few) parameter events with mcap_ros2's dynamic decoder."""
    from mcap_ros2.decoder import DecoderFactory

    from impact_sim_ros.core.msgdefs import full_definition

    factory = DecoderFactory()
    decoders = {}
    changes: List[ParameterChange] = []
    failures = 0
    for index in np.argsort(log_times, kind='stable'):
        cid = int(channel_ids[index])
        if cid not in decoders:
            channel = scanner.channels[cid]
            schema = scanner.schemas.get(channel.schema_id)
            decoder = None
            try:
                if schema is not None and schema.name == PARAMETER_EVENT_TYPE:
                    decoder = factory.decoder_for(channel.message_encoding, schema)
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
        start = int(offsets[index])
        try:
            event = decoder(buffer[start:start + int(lengths[index])])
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
            log_time = int(log_times[index])
            changes.append(ParameterChange(t_log=log_time / 1e9, node=node,
                                           name=str(parameter.name), value=value,
                                           log_time_ns=log_time))
    if failures:
        warnings.append(f'{PARAMETER_EVENTS_TOPIC}: {failures} message(s) could not be decoded')
    return changes


def _rosbag2_metadata(records: List[Metadata], warnings: List[str]) -> Dict[str, object]:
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


def _cdr_channels(scanner: _Scanner, topic: str, type_name: str, warnings: List[str],
                  required: bool) -> List[int]:
    ids = _topic_channels(scanner, topic)
    usable = []
    for cid in ids:
        channel = scanner.channels[cid]
        name = _schema_name(scanner, channel)
        if channel.message_encoding != 'cdr':
            problem = f'message encoding {channel.message_encoding!r}, expected cdr'
        elif name and name != type_name:
            problem = f'type {name}, expected {type_name}'
        else:
            usable.append(cid)
            continue
        if required and len(ids) == 1:
            raise LogError(f'{scanner.path}: {topic} has {problem}')
        warnings.append(f'{topic}: channel {cid} ignored: {problem}')
    return usable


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
        The decoded states, commands, parameters, counts and warnings.

    Raises
    ------
    LogError
        If the file cannot be read, is empty, is not MCAP, has no ``/plant/state`` topic or no
        usable ``/plant/state`` message (e.g. it was cut before the first chunk was complete).
        The message is one line naming the file.

    """
    path = os.fspath(path)
    scanner = _Scanner(path)
    scanner.scan()
    warnings = list(scanner.warnings)
    messages = scanner.messages
    if messages.channel:
        channel = np.concatenate(messages.channel)
        log_time = np.concatenate(messages.log_time)
        offset = np.concatenate(messages.offset)
        length = np.concatenate(messages.length)
    else:
        channel = log_time = offset = length = np.empty(0, dtype=np.int64)
    buffer = b''.join(scanner.pieces)
    scanner.pieces = []
    raw = np.frombuffer(buffer, dtype=np.uint8)

    counts: Dict[str, int] = {}
    ids, tallies = np.unique(channel, return_counts=True)
    for cid, tally in zip(ids.tolist(), tallies.tolist()):
        record = scanner.channels.get(cid)
        topic = record.topic if record is not None else f'<unknown channel {cid}>'
        counts[topic] = counts.get(topic, 0) + tally
    topics = {record.topic: _schema_name(scanner, record)
              for record in scanner.channels.values()}

    truncated_note = ' (the file is truncated)' if scanner.truncated else ''
    if STATE_TOPIC not in topics:
        listed = ', '.join(sorted(topics)) or 'none'
        raise LogError(f'{path}: no {STATE_TOPIC} topic{truncated_note}; topics: {listed}')
    state_ids = _cdr_channels(scanner, STATE_TOPIC, STATE_TYPE, warnings, required=True)
    selected = _select(state_ids, channel)
    if not np.any(selected):
        raise LogError(f'{path}: no {STATE_TOPIC} messages{truncated_note}')
    decoded = _decode_payloads(raw, offset[selected], length[selected], _joint_state_layout, 6)
    _reject_warnings(STATE_TOPIC, decoded, warnings)
    if decoded.rows.size == 0:
        reasons = '; '.join(decoded.rejected) or 'none decodable'
        raise LogError(f'{path}: no usable {STATE_TOPIC} messages: {reasons}')
    values = decoded.values
    finite = np.all(np.isfinite(values), axis=1)
    if not np.all(finite):
        warnings.append(f'{STATE_TOPIC}: skipped {int(np.count_nonzero(~finite))} message(s) '
                        'with non-finite values')
    stamp_ns, state_log, values = _sorted_unique(
        decoded.stamp_ns[finite], log_time[selected][decoded.rows][finite], values[finite],
        STATE_TOPIC, warnings)
    if stamp_ns.size == 0:
        raise LogError(f'{path}: no usable {STATE_TOPIC} messages: all have non-finite values')
    # Columns: position x1 x2, velocity v1 v2, effort -fw fw.
    mismatch = values[:, 4] != -values[:, 5]
    if np.any(mismatch):
        warnings.append(f'{STATE_TOPIC}: {int(np.count_nonzero(mismatch))} message(s) with '
                        'effort[0] != -effort[1]; fw = effort[1] is used')
    states = StateSamples(
        stamp_ns=stamp_ns, t=stamp_ns / 1e9, log_time_ns=state_log,
        x1=values[:, 0].copy(), v1=values[:, 2].copy(), x2=values[:, 1].copy(),
        v2=values[:, 3].copy(), fw=values[:, 5].copy())
    decode = {STATE_TOPIC: decoded.stats}

    command_ids = _cdr_channels(scanner, COMMAND_TOPIC, COMMAND_TYPE, warnings, required=False)
    selected = _select(command_ids, channel)
    if np.any(selected):
        decoded = _decode_payloads(raw, offset[selected], length[selected], _wrench_layout, 6)
        _reject_warnings(COMMAND_TOPIC, decoded, warnings)
        decode[COMMAND_TOPIC] = decoded.stats
        values = decoded.values
        usable = np.isfinite(values[:, 0])
        others = np.any(values[:, 1:] != 0.0, axis=1) & usable
        if np.any(others):
            warnings.append(f'{COMMAND_TOPIC}: {int(np.count_nonzero(others))} command(s) with '
                            'wrench components other than force.x (the plant rejects them); '
                            'skipped')
        usable &= ~others
        stamp, command_log, values = _sorted_unique(
            decoded.stamp_ns[usable], log_time[selected][decoded.rows][usable],
            values[usable][:, :1], COMMAND_TOPIC, warnings)
        commands = CommandSamples(stamp_ns=stamp, t=stamp / 1e9, f=values[:, 0].copy(),
                                  log_time_ns=command_log)
    else:
        empty = np.empty(0, dtype=np.int64)
        commands = CommandSamples(stamp_ns=empty, t=np.empty(0), f=np.empty(0),
                                  log_time_ns=empty)

    initial: Dict[str, object] = {}
    for record in scanner.metadata:
        if record.name == PARAMETERS_METADATA:
            initial.update({key: _parse_value(value) for key, value in record.metadata.items()})
    event_ids = _topic_channels(scanner, PARAMETER_EVENTS_TOPIC)
    selected = _select(event_ids, channel)
    changes: List[ParameterChange] = []
    if np.any(selected):
        changes = _parameter_events(scanner, buffer, offset[selected], length[selected],
                                    log_time[selected], channel[selected], warnings)

    header = scanner.header
    return RecordedLog(
        path=path, profile=header.profile if header else '',
        library=header.library if header else '', states=states, commands=commands,
        parameters=RecordedParameters(initial=initial, changes=changes), counts=counts,
        truncated=scanner.truncated, warnings=warnings,
        rosbag2=_rosbag2_metadata(scanner.metadata, warnings), topics=topics, decode=decode)
