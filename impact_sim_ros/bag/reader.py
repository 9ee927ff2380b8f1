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

Reading. ``impact_sim_ros.bag.scan.scan_log`` walks the file (a truncated one too) and
``impact_sim_ros.bag.cdr`` decodes the payloads of the loop's topics; here they are checked
against the topic contracts, sorted and de-duplicated by stamp, and named as our quantities.
"""

from dataclasses import dataclass, field
from typing import Callable, Dict, List, NamedTuple, Sequence

from impact_sim_ros.bag.cdr import (
    decode_payloads, Decoded, DecodeStats, joint_state_layout, Layout, vector3_layout,
    wrench_layout)
from impact_sim_ros.bag.scan import LogMetadataRecord, LogRecords, scan_log
from impact_sim_ros.contract import (
    APPLIED_CODES, APPLIED_FRESH, APPLIED_NONE, APPLIED_STALE, APPLIED_TOPIC, APPLIED_TYPE,
    COMMAND_TOPIC, COMMAND_TYPE, PARAMETER_EVENT_TYPE, PARAMETER_EVENTS_TOPIC,
    PARAMETERS_METADATA, ROSBAG2_METADATA, STATE_TOPIC, STATE_TYPE)
from impact_sim_ros.errors import LogError
from mcap.records import Schema
import numpy as np
import yaml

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


def _reject_warnings(topic: str, decoded: Decoded, warnings: List[str]) -> None:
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
                  layout_of: Callable[[bytes], Layout], topic: str, warnings: List[str],
                  columns: int = 6):
    """Decode the messages ``selected``; return (decoded, stamps, log times, values)."""
    decoded = decode_payloads(raw, records.offset[selected], records.length[selected],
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
        records, raw, selected, vector3_layout, APPLIED_TOPIC, warnings, columns=3)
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


def _states(records: LogRecords, raw: np.ndarray, topics: Dict[str, str],
            warnings: List[str], decode: Dict[str, DecodeStats]) -> StateSamples:
    """Decode ``/plant/state`` (see ``StateSamples``); raise ``LogError`` if none is usable."""
    path = records.path
    truncated_note = ' (the file is truncated)' if records.truncated else ''
    if STATE_TOPIC not in topics:
        listed = ', '.join(sorted(topics)) or 'none'
        raise LogError(f'{path}: no {STATE_TOPIC} topic{truncated_note}; topics: {listed}')
    state_ids = _cdr_channels(records, STATE_TOPIC, STATE_TYPE, warnings, required=True)
    selected = _select(records, state_ids)
    if selected.size == 0:
        raise LogError(f'{path}: no {STATE_TOPIC} messages{truncated_note}')
    decoded, stamp_ns, state_log, values = _decode_topic(
        records, raw, selected, joint_state_layout, STATE_TOPIC, warnings)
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
    decode[STATE_TOPIC] = decoded.stats
    return StateSamples(
        stamp_ns=stamp_ns, t=stamp_ns / 1e9, log_time_ns=state_log, x1=values[0],
        v1=values[2], x2=values[1], v2=values[3], fw=values[5])


def _commands(records: LogRecords, raw: np.ndarray, warnings: List[str],
              decode: Dict[str, DecodeStats]) -> CommandSamples:
    """Decode ``/controller/command`` (see ``CommandSamples``); empty if the log has none."""
    command_ids = _cdr_channels(records, COMMAND_TOPIC, COMMAND_TYPE, warnings,
                                required=False)
    selected = _select(records, command_ids)
    if selected.size == 0:
        empty = np.empty(0, dtype=np.int64)
        return CommandSamples(stamp_ns=empty, t=np.empty(0), f=np.empty(0), log_time_ns=empty)
    decoded, stamp, command_log, values = _decode_topic(
        records, raw, selected, wrench_layout, COMMAND_TOPIC, warnings)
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
    return CommandSamples(stamp_ns=stamp, t=stamp / 1e9, f=force[0].copy(),
                          log_time_ns=command_log)


def _parameters(records: LogRecords, warnings: List[str]) -> RecordedParameters:
    """Return the parameters at the start (metadata record) and their later changes."""
    initial: Dict[str, object] = {}
    for record in records.metadata:
        if record.name == PARAMETERS_METADATA:
            initial.update({key: _parse_value(value) for key, value in record.metadata.items()})
    selected = _select(records, records.topic_channels(PARAMETER_EVENTS_TOPIC))
    changes: List[ParameterChange] = []
    if selected.size:
        changes = _parameter_events(records, selected, warnings)
    return RecordedParameters(initial=initial, changes=changes)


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
    warnings = list(records.warnings)
    raw = records.buffer
    topics = {channel.topic: channel.schema_name for channel in records.channels.values()}
    decode: Dict[str, DecodeStats] = {}
    states = _states(records, raw, topics, warnings, decode)
    commands = _commands(records, raw, warnings, decode)
    applied = _applied(records, raw, warnings, decode)
    parameters = _parameters(records, warnings)
    return RecordedLog(
        path=records.path, profile=records.profile, library=records.library, states=states,
        commands=commands, parameters=parameters, counts=records.counts(),
        truncated=records.truncated, warnings=warnings,
        rosbag2=_rosbag2_metadata(records.metadata, warnings), topics=topics, decode=decode,
        applied=applied)
