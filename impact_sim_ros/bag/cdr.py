"""
Decode the CDR payloads of the stamped float64 messages of the loop, in vectorised groups.

Messages are not turned into Python objects. The payloads of a topic are grouped by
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

from dataclasses import dataclass
import struct
from typing import Callable, Dict, List, Optional, Tuple

from impact_sim_ros.bag.scan import gather_rows
from impact_sim_ros.contract import JOINT_NAMES
import numpy as np

# Distinct layouts of one payload length decoded as groups before the rest go one by one.
_MAX_GROUP_LAYOUTS = 16
# Payloads are compared in blocks of this many rows (a few MB: the block stays in the cache).
_BLOCK_ROWS = 1 << 15


@dataclass(frozen=True)
class DecodeStats:
    """How the messages were decoded: in vectorised groups, singly, or skipped."""

    vectorised: int = 0
    single: int = 0
    skipped: int = 0
    layouts: int = 0


class _Malformed(Exception):
    """A payload that is no valid CDR of the expected type."""


class _Rejected(Exception):
    """Valid CDR that breaks the topic contract (names, array lengths)."""


@dataclass(frozen=True)
class Layout:
    """Where a message's values lie; every other byte must match the group's reference."""

    order: str  # '<' or '>'
    doubles: Tuple[Tuple[int, int], ...]  # (offset, count) of float64 runs, in column order
    size: int

    def column_offsets(self) -> List[int]:
        """Return the byte offset of each float64 value, in column order."""
        return [offset + 8 * index for offset, count in self.doubles for index in range(count)]

    def value_mask(self) -> np.ndarray:
        """Return the bytes of the stamp and of the float64 values, as ``size`` bools."""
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


def joint_state_layout(payload: bytes) -> Layout:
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
    return Layout(order=walker.order, doubles=tuple(runs), size=size)


def _stamped_doubles_layout(payload: bytes, count: int) -> Layout:
    """Layout of a Header followed by ``count`` float64 (the stamped geometry messages)."""
    walker = _CdrWalker(payload)
    walker._take(8)
    walker.string()
    offset = walker.doubles(count)
    return Layout(order=walker.order, doubles=((offset, count),), size=walker.finish())


def wrench_layout(payload: bytes) -> Layout:
    """Layout of a WrenchStamped payload with columns force xyz, torque xyz."""
    return _stamped_doubles_layout(payload, 6)


def vector3_layout(payload: bytes) -> Layout:
    """Layout of a Vector3Stamped payload with columns x, y, z."""
    return _stamped_doubles_layout(payload, 3)


@dataclass
class Decoded:
    """Values of the messages of one topic, in the order of the input rows."""

    decoded: np.ndarray  # bool per input row: decoded (else skipped)
    stamp_ns: np.ndarray  # int64 per input row (0 where not decoded)
    values: np.ndarray  # (columns, rows) float64 (undefined where not decoded)
    stats: DecodeStats
    rejected: Dict[str, int]


def _fixed_words(length: int, width: int, layout: Optional[Layout]) -> np.ndarray:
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


def _match_rows(raw: np.ndarray, starts: np.ndarray, length: int, reference: np.ndarray,
                layout: Optional[Layout], stamp_ns: np.ndarray, values: np.ndarray,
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
        block = gather_rows(raw, starts[begin:end], width)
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


def decode_payloads(raw: np.ndarray, offsets: np.ndarray, lengths: np.ndarray,
                    layout_of: Callable[[bytes], Layout], columns: int) -> Decoded:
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
    return Decoded(decoded=decoded, stamp_ns=stamp_ns, values=values,
                   stats=DecodeStats(vectorised=vectorised, single=single, skipped=skipped,
                                     layouts=layouts),
                   rejected=rejected)
