"""
Walk the records of an MCAP log front to back, tolerant of truncation; decode no message.

The container layer of the logs, which (like mcap's own reader) knows nothing of CDR:
records, chunks (zstd, lz4), message indexes, schemas, channels and metadata. What the
payloads hold is ``impact_sim_ros.bag.cdr``'s business, what they mean
``impact_sim_ros.bag.reader``'s. (A little over 600 lines: the scanner's record handlers and
its truncation rules are one state machine, clearer in one module than split.)

The file is read front to back, one record at a time, like mcap's non-seeking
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
"""

from dataclasses import dataclass, field
import io
import mmap
import os
import struct
from typing import Dict, List, NamedTuple, Optional, Tuple
import zlib

from impact_sim_ros.errors import LogError
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Header, Metadata, Schema
import numpy as np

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
# Zero bytes after the last payload of ``LogRecords.buffer``: every payload can be read as
# whole 8-byte words.
PAYLOAD_PADDING = 8
# The most output per byte of a zstd frame: a 4-byte RLE block regenerates up to 128 KiB.
_ZSTD_MAX_RATIO = (128 * 1024) // 4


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
        heads = gather_rows(self.buffer, offsets, 9)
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
            head = gather_rows(self.buffer, starts, 14)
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


def gather_rows(raw: np.ndarray, starts: np.ndarray, width: int) -> np.ndarray:
    """Return the ``width`` bytes at each of ``starts`` as a (starts, width) uint8 matrix."""
    # A gather of one-item records is faster than one of a 2-D window view.
    records = np.ndarray((raw.size - width + 1,), dtype=f'V{width}', buffer=raw,
                         strides=(1,))
    return records[starts].view(np.uint8).reshape(starts.size, width)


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
