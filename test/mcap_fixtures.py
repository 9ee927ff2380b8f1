"""
Write rosbag2-like MCAP logs of a lockstep ROS run, for the log reader and analysis tests.

A lockstep run publishes state k (stamp k / rate) and waits for the command answering it, which
is the control law at that state; the plant then holds that force for one tick. ``run_from_result``
takes these from a ``simulate(..., control='sampled')`` result sampled at the tick rate;
``lockstep_run`` steps the core ``Plant`` itself (the code path of the plant node), which also
allows parameter changes during the run; ``realtime_run`` steps it as the realtime plant nodes
before ``/plant/applied`` did, stalls and catch-up bursts included, with the recorder's receive
times; ``delayed_run`` steps it with the force from state k - d chosen by the plant node's rule
(``core.realtime.CommandFreshness``) and records what each tick held, as the plant publishes it
on ``/plant/applied`` (``with_applied`` adds those of a lockstep run). ``write_log``
writes what the recorder would: profile ``ros2``, ``ros2msg`` schemas from
``msgdefs.full_definition``, CDR payloads, channel metadata ``offered_qos_profiles``, the
``impact_sim_ros.parameters`` metadata at the start, /clock, /diagnostics and
/parameter_events, and rosbag2's ``rosbag2`` metadata record at the end.

State, command and applied payloads are built from a template with numpy (fast); the
templates' field offsets are checked against mcap_ros2's encoder in the tests. A run's
``/plant/applied`` messages are written only if it has them (``Run.applied``): the other logs
are those recorded before the plant published it.
"""

from dataclasses import dataclass, field, replace
import functools
import io
import os
from typing import Dict, List, Optional, Sequence, Tuple

from impact_sim_ros.bag.msgdefs import full_definition
from impact_sim_ros.contract import (
    APPLIED_FRESH, APPLIED_TOPIC, APPLIED_TYPE, COMMAND_TYPE, DEFAULT_MAX_COMMAND_DELAY,
    PARAMETER_EVENT_TYPE, STATE_TYPE)
from impact_sim_ros.model.control import control_force
from impact_sim_ros.model.loop import Command, CommandFreshness, max_delay_ns
from impact_sim_ros.model.plant import Plant, tick_stamp_ns
from impact_sim_ros.model.scenario import preset
from impact_sim_ros.model.simulation import simulate
from mcap.writer import CompressionType, Writer
from mcap_ros2._dynamic import serialize_dynamic
import numpy as np
import yaml

CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
DIAGNOSTICS_TYPE = 'diagnostic_msgs/msg/DiagnosticArray'
TOPICS = {
    '/plant/state': STATE_TYPE,
    '/controller/command': COMMAND_TYPE,
    '/clock': CLOCK_TYPE,
    '/diagnostics': DIAGNOSTICS_TYPE,
    '/parameter_events': PARAMETER_EVENT_TYPE,
    APPLIED_TOPIC: APPLIED_TYPE,
}
# The topics of a log recorded before the plant published /plant/applied.
LEGACY_TOPICS = tuple(topic for topic in TOPICS if topic != APPLIED_TOPIC)
FRAME = 'world'
WALL_START_NS = 1_700_000_000_000_000_000
# Byte offsets in the payloads (CDR header included) of the templates below.
STATE_SIZE = 124
STATE_POSITION, STATE_VELOCITY, STATE_EFFORT = 60, 84, 108
COMMAND_SIZE = 76
COMMAND_FORCE = 28
APPLIED_SIZE = 52
APPLIED_VECTOR = 28
QOS_YAML = """\
- history: keep_last
  depth: 1000
  reliability: reliable
  durability: volatile
  deadline:
    sec: 9223372036
    nsec: 854775807
  lifespan:
    sec: 9223372036
    nsec: 854775807
  liveliness: automatic
  liveliness_lease_duration:
    sec: 9223372036
    nsec: 854775807
  avoid_ros_namespace_conventions: false
"""


@dataclass
class Run:
    """
    What a lockstep run publishes: one state and one command per tick.

    ``changes`` are ``(tick, node, name, value)``: the parameter took effect before the command
    of that tick (controller) or the step from that tick (plant); the event is logged between
    states ``tick - 1`` and ``tick``.
    """

    scenario: object
    rate: float
    stamp_ns: np.ndarray
    x1: np.ndarray
    v1: np.ndarray
    x2: np.ndarray
    v2: np.ndarray
    fw: np.ndarray
    force: np.ndarray
    changes: List[Tuple[int, str, str, float]] = field(default_factory=list)
    result: object = None
    # Of a realtime run (``realtime_run``), else None: when the recorder received each state
    # and the command answering it [ns from the start of the run], and per tick the state
    # whose command the plant held (-1: none, or stale, so f = 0).
    state_receipt_ns: Optional[np.ndarray] = None
    command_receipt_ns: Optional[np.ndarray] = None
    held_command: Optional[np.ndarray] = None
    # What the plant held over each tick k (from state k to k + 1), as ``/plant/applied`` says:
    # rows (f, delay [s] or NaN, code); None: a log recorded before the plant published it.
    applied: Optional[np.ndarray] = None
    # Per state, whether its command was published (None: all were).
    answered: Optional[np.ndarray] = None
    # The plant's max_command_delay [s], for the parameters record (None: not recorded).
    max_command_delay: Optional[float] = None

    def __len__(self) -> int:
        return int(self.stamp_ns.size)

    def copy(self, **arrays) -> 'Run':
        """Return a copy with some arrays replaced (the others copied)."""
        names = ('stamp_ns', 'x1', 'v1', 'x2', 'v2', 'fw', 'force')
        values = {name: np.array(arrays.get(name, getattr(self, name))) for name in names}
        for name in ('state_receipt_ns', 'command_receipt_ns', 'held_command', 'applied',
                     'answered'):
            value = arrays.get(name, getattr(self, name))
            if value is not None:
                values[name] = np.array(value)
        return replace(self, changes=list(self.changes), **values)


def run_from_result(result) -> Run:
    """Turn a sampled-control ``SimulationResult`` output at the tick rate into a ``Run``."""
    rate = result.sample_rate
    ticks = np.arange(result.t.size)
    if not np.allclose(result.t, ticks / rate, rtol=0.0, atol=1e-9 / rate):
        raise ValueError('the result must be output at the sample rate')
    stamps = np.array([tick_stamp_ns(int(k), rate) for k in ticks], dtype=np.int64)
    return Run(scenario=result.scenario, rate=rate, stamp_ns=stamps, x1=result.x1.copy(),
               v1=result.v1.copy(), x2=result.x2.copy(), v2=result.v2.copy(),
               fw=result.fw.copy(), force=result.f.copy(), result=result)


@functools.lru_cache(maxsize=None)
def case_run(case: int, duration: float, rate: float = 1000.0) -> Run:
    """Table 1 case ``case`` in sampled control at ``rate`` (cached for the whole session)."""
    result = simulate(preset(case), duration, control='sampled', sample_rate=rate,
                      output_rate=rate)
    return run_from_result(result)


def short_run(ticks):
    run = case_run(3, 20.0)
    return run.copy(**{name: getattr(run, name)[:ticks] for name in (
        'stamp_ns', 'x1', 'v1', 'x2', 'v2', 'fw', 'force')})


def lockstep_run(scenario, duration: float, rate: float = 1000.0,
                 changes: Sequence[Tuple[int, str, str, float]] = ()) -> Run:
    """Step the core ``Plant`` tick by tick as the plant node does, with parameter changes."""
    plant = Plant(scenario.plant, scenario.initial, rate)
    gains = scenario.gains
    ticks = int(round(duration * rate))
    out = np.empty((ticks + 1, 6))
    stamps = np.empty(ticks + 1, dtype=np.int64)
    pending = sorted(changes)
    for k in range(ticks + 1):
        for change in [c for c in pending if c[0] == k]:
            _, node, name, value = change
            if node == '/plant':
                plant.set_params(plant.params.replace(**{name: value}))
            else:
                gains = gains.replace(**{name: value})
        x = plant.state
        fw = plant.fw
        force = control_force(x[0], x[1], fw, gains)
        out[k] = (x[0], x[1], x[2], x[3], fw, force)
        stamps[k] = plant.stamp_ns
        if k < ticks:
            plant.step(force)
    return Run(scenario=scenario, rate=rate, stamp_ns=stamps, x1=out[:, 0], v1=out[:, 1],
               x2=out[:, 2], v2=out[:, 3], fw=out[:, 4], force=out[:, 5],
               changes=list(changes))


def realtime_run(scenario, duration: float, rate: float = 1000.0,
                 stalls: Sequence[Tuple[int, float]] = (), answer_latency: float = 4e-4,
                 command_timeout: float = 0.05, commands_per_tick: Optional[int] = None,
                 tick_compute: float = 2e-5) -> Run:
    """
    Step the core ``Plant`` as the realtime plant node does, on a simulated wall clock.

    The plant's timer is due every 1 / ``rate`` s of wall time from 0, when state 0 is
    published. A stall ``(tick, seconds)`` delays the callback that would advance from ``tick``
    by ``seconds``; like every callback it integrates every tick due by then, here in a burst
    of ``tick_compute`` s per tick, publishing each state, with the force held. The controller
    answers state k with the control law at it; the answer reaches the plant and the recorder
    ``answer_latency`` s after the state was published. Before a callback advances, the plant
    takes the commands that have reached it, in order, at most ``commands_per_tick`` of them
    (None: all; 1: an executor that takes one message per cycle and has no idle time, as the
    node's on a loaded machine), and holds the last one taken; it applies f = 0 while that
    one was taken more than ``command_timeout`` s before, or none has come. The recorder
    receives each state 20 us after it was published.

    Returns a ``Run`` with ``state_receipt_ns``, ``command_receipt_ns`` and ``held_command``.
    """
    plant = Plant(scenario.plant, scenario.initial, rate)
    gains = scenario.gains
    ticks = int(round(duration * rate))
    period_ns = int(round(1e9 / rate))
    latency_ns = int(round(answer_latency * 1e9))
    timeout_ns = int(round(command_timeout * 1e9))
    compute_ns = int(round(tick_compute * 1e9))
    rows, stamps, published = [], [], []
    held_command = np.full(ticks, -1, dtype=np.int64)

    def publish(now_ns: int) -> None:
        x, fw = plant.state, plant.fw
        rows.append((x[0], x[1], x[2], x[3], fw, control_force(x[0], x[1], fw, gains)))
        stamps.append(plant.stamp_ns)
        published.append(now_ns)

    publish(0)
    late = dict(stalls)
    taken = 0  # commands the plant has taken (answers to states 0 .. taken - 1)
    taken_at: Optional[int] = None
    callback = 1
    while plant.tick < ticks:
        now = callback * period_ns + int(round(late.pop(plant.tick, 0.0) * 1e9))
        limit = len(published) if commands_per_tick is None else taken + commands_per_tick
        while taken < min(limit, len(published)) and published[taken] + latency_ns <= now:
            taken += 1
            taken_at = now
        clock = now
        while plant.tick < min(now // period_ns, ticks):
            fresh = taken_at is not None and now - taken_at <= timeout_ns
            held_command[plant.tick] = taken - 1 if fresh else -1
            plant.step(rows[taken - 1][5] if fresh else 0.0)
            clock += compute_ns
            publish(clock)
        callback = now // period_ns + 1
    out = np.array(rows)
    published = np.array(published, dtype=np.int64)
    return Run(scenario=scenario, rate=rate, stamp_ns=np.array(stamps, dtype=np.int64),
               x1=out[:, 0], v1=out[:, 1], x2=out[:, 2], v2=out[:, 3], fw=out[:, 4],
               force=out[:, 5], state_receipt_ns=published + 20_000,
               command_receipt_ns=published + latency_ns, held_command=held_command)


def with_applied(run: Run) -> Run:
    """Return a lockstep ``run`` with its ``/plant/applied``: each tick the command, delay 0."""
    ticks = len(run) - 1
    applied = np.column_stack([run.force[:ticks], np.zeros(ticks),
                               np.full(ticks, float(APPLIED_FRESH))])
    return run.copy(applied=applied)


def delayed_run(scenario, duration: float, rate: float = 1000.0, delay: int = 1, *,
                max_command_delay: float = DEFAULT_MAX_COMMAND_DELAY,
                lost: Sequence[Tuple[int, int]] = (), wait_for_first: bool = True) -> Run:
    """
    Step the core ``Plant`` with a loop delay of ``delay`` ticks and the plant node's rules.

    The command answering state j (the control law at it) reaches the plant just before tick
    j + ``delay``, except those answering the states of a ``lost`` range ``(first, stop)``,
    which the controller never publishes. At each tick the plant offers what came to
    ``CommandFreshness`` (``max_command_delay`` [s]) and holds what it decides; that decision
    is the tick's ``/plant/applied`` row. With ``wait_for_first`` the loop starts once the
    answer to state 0 came (the realtime node: ticks 0 .. delay - 1 hold it, fresh while it is
    recent enough); without, ticks before ``delay`` hold f = 0 (code none), the loop of
    ``MODEL.md``. Wall clock: state k is published at k / rate + 20 us (later by the wait for
    the first answer from state 1 on), the command answering state j is received half a tick
    before tick j + ``delay`` (0.4 tick after its state for ``delay`` 0), each applied message
    just before the state it leads to.
    """
    plant = Plant(scenario.plant, scenario.initial, rate)
    gains = scenario.gains
    ticks = int(round(duration * rate))
    period_ns = int(round(1e9 / rate))
    rule = CommandFreshness(max_delay_ns(max_command_delay))
    answered = np.ones(ticks + 1, dtype=bool)
    for first, stop in lost:
        answered[first:stop] = False
    rows, stamps = [], []
    applied = np.empty((ticks, 3))
    held_command = np.full(ticks, -1, dtype=np.int64)

    def record() -> None:
        x, fw = plant.state, plant.fw
        rows.append((x[0], x[1], x[2], x[3], fw, control_force(x[0], x[1], fw, gains)))
        stamps.append(plant.stamp_ns)

    record()
    newest = -1  # the state whose command the plant has
    for k in range(ticks):
        j = k - delay
        if j < 0 and wait_for_first:
            j = 0
        if j >= 0 and answered[j] and rule.offer(Command(stamps[j], rows[j][5]), stamps[-1]):
            newest = j
        decision = rule.apply(stamps[k])
        applied[k] = (decision.force, decision.delay_s, decision.code)
        if decision.code == APPLIED_FRESH:
            held_command[k] = newest
        plant.step(decision.force)
        record()
    out = np.array(rows)
    lag = int(round((delay - 0.5) * period_ns)) if delay >= 1 else int(0.4 * period_ns)
    published = np.arange(ticks + 1, dtype=np.int64) * period_ns + 20_000
    if wait_for_first and delay >= 1:
        published[1:] += lag  # the timer starts when the answer to state 0 came
    return Run(scenario=scenario, rate=rate, stamp_ns=np.array(stamps, dtype=np.int64),
               x1=out[:, 0], v1=out[:, 1], x2=out[:, 2], v2=out[:, 3], fw=out[:, 4],
               force=out[:, 5], state_receipt_ns=published + 20_000,
               command_receipt_ns=published + lag, held_command=held_command,
               applied=applied, answered=answered, max_command_delay=max_command_delay)


@functools.lru_cache(maxsize=None)
def encoders() -> Dict[str, object]:
    """mcap_ros2 CDR encoders for the log's types, from msgdefs.full_definition."""
    return {name: serialize_dynamic(name, full_definition(name))[name]
            for name in TOPICS.values()}


def _stamp(ns: int) -> Dict[str, int]:
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return {'sec': sec, 'nanosec': nanosec}


def state_message(stamp_ns: int, x1, v1, x2, v2, fw) -> dict:
    """Return the JointState of the plant node, as a dict for mcap_ros2's encoder."""
    return {'header': {'stamp': _stamp(stamp_ns), 'frame_id': FRAME},
            'name': ['manipulator', 'wall'], 'position': [float(x1), float(x2)],
            'velocity': [float(v1), float(v2)], 'effort': [-float(fw), float(fw)]}


def command_message(stamp_ns: int, force) -> dict:
    """Return the WrenchStamped of the controller node, as a dict for mcap_ros2's encoder."""
    zero = {'x': 0.0, 'y': 0.0, 'z': 0.0}
    return {'header': {'stamp': _stamp(stamp_ns), 'frame_id': FRAME},
            'wrench': {'force': {'x': float(force), 'y': 0.0, 'z': 0.0}, 'torque': zero}}


def applied_message(stamp_ns: int, force, delay, code) -> dict:
    """Return the Vector3Stamped of the plant node's ``/plant/applied``, for mcap_ros2."""
    return {'header': {'stamp': _stamp(stamp_ns), 'frame_id': FRAME},
            'vector': {'x': float(force), 'y': float(delay), 'z': float(code)}}


def _stamp_bytes(matrix: np.ndarray, stamp_ns: np.ndarray) -> None:
    sec, nanosec = np.divmod(stamp_ns.astype(np.int64), 1_000_000_000)
    matrix[:, 4:8] = sec.astype('<i4').view(np.uint8).reshape(-1, 4)
    matrix[:, 8:12] = nanosec.astype('<u4').view(np.uint8).reshape(-1, 4)


def _doubles(matrix: np.ndarray, offset: int, *columns) -> None:
    values = np.column_stack(columns).astype('<f8')
    matrix[:, offset:offset + 8 * len(columns)] = values.view(np.uint8).reshape(len(matrix), -1)


def state_payloads(run: Run) -> np.ndarray:
    """All state payloads as an (n, 124) uint8 matrix (a template patched with numpy)."""
    template = bytes(encoders()[STATE_TYPE](state_message(0, 0, 0, 0, 0, 0)))
    matrix = np.tile(np.frombuffer(template, dtype=np.uint8), (len(run), 1))
    _stamp_bytes(matrix, run.stamp_ns)
    _doubles(matrix, STATE_POSITION, run.x1, run.x2)
    _doubles(matrix, STATE_VELOCITY, run.v1, run.v2)
    _doubles(matrix, STATE_EFFORT, -run.fw, run.fw)
    return matrix


def command_payloads(run: Run) -> np.ndarray:
    """All command payloads as an (n, 76) uint8 matrix."""
    template = bytes(encoders()[COMMAND_TYPE](command_message(0, 0.0)))
    matrix = np.tile(np.frombuffer(template, dtype=np.uint8), (len(run), 1))
    _stamp_bytes(matrix, run.stamp_ns)
    _doubles(matrix, COMMAND_FORCE, run.force)
    return matrix


def applied_payloads(run: Run) -> np.ndarray:
    """Return the ``/plant/applied`` payloads of ``run.applied``, a (ticks, 52) uint8 matrix."""
    template = bytes(encoders()[APPLIED_TYPE](applied_message(0, 0.0, 0.0, 0)))
    rows = run.applied
    matrix = np.tile(np.frombuffer(template, dtype=np.uint8), (len(rows), 1))
    _stamp_bytes(matrix, run.stamp_ns[:len(rows)])
    _doubles(matrix, APPLIED_VECTOR, rows[:, 0], rows[:, 1], rows[:, 2])
    return matrix


def parameters_metadata(scenario, rate: float, mode: str = 'lockstep',
                        max_command_delay: Optional[float] = None) -> Dict[str, str]:
    """Return the ``impact_sim_ros.parameters`` record the recorder writes when it starts."""
    values = {f'plant.{k}': repr(float(v)) for k, v in scenario.plant.to_dict().items()}
    for name, attribute in (('x1_0', 'x1'), ('v1_0', 'v1'), ('x2_0', 'x2'), ('v2_0', 'v2')):
        values[f'plant.{name}'] = repr(float(getattr(scenario.initial, attribute)))
    values['plant.rate_hz'] = repr(float(rate))
    values['plant.mode'] = mode
    values['plant.command_timeout'] = repr(0.05)
    if max_command_delay is not None:
        values['plant.max_command_delay'] = repr(float(max_command_delay))
    values.update({f'controller.{k}': repr(float(v)) for k, v in scenario.gains.to_dict().items()})
    return values


def parameter_event(stamp_ns: int, node: str, name: str, value: float) -> dict:
    """Return a ParameterEvent with one changed double parameter."""
    return {
        'stamp': _stamp(stamp_ns), 'node': node, 'new_parameters': [],
        'changed_parameters': [{'name': name, 'value': {
            'type': 3, 'bool_value': False, 'integer_value': 0, 'double_value': float(value),
            'string_value': '', 'byte_array_value': [], 'bool_array_value': [],
            'integer_array_value': [], 'double_array_value': [], 'string_array_value': []}}],
        'deleted_parameters': []}


def _diagnostics(stamp_ns: int) -> dict:
    return {'header': {'stamp': _stamp(stamp_ns), 'frame_id': ''}, 'status': [{
        'level': 0, 'name': 'plant', 'message': 'running', 'hardware_id': 'sim',
        'values': [{'key': 'tick', 'value': str(stamp_ns)}]}]}


def write_log(target, run: Run, *, topics: Optional[Sequence[str]] = None,
              parameters: bool = True, chunk_size: int = 64 * 1024,
              compression: CompressionType = CompressionType.ZSTD, mode: str = 'lockstep',
              finish: bool = True, extra_messages: Sequence[Tuple[str, int, bytes]] = (),
              **writer_options):
    """
    Write ``run`` as a rosbag2-like MCAP to ``target``.

    Parameters
    ----------
    target : str, os.PathLike or binary stream
        Where to write.
    run : Run
        The states and commands.
    topics : sequence of str, optional
        Topics to write (default all of ``TOPICS``; ``/plant/applied`` only if the run has
        ``applied`` rows).
    parameters : bool
        Write the ``impact_sim_ros.parameters`` metadata record.
    chunk_size, compression
        Of the MCAP writer (small chunks: many chunks to cut a file between).
    mode : str
        ``plant.mode`` in the parameters record.
    finish : bool
        Close the file properly (summary and footer); False leaves the data section open, as a
        killed recorder does (the writer's buffered chunk is lost).
    extra_messages : sequence of (topic, tick, payload)
        Raw payloads written just after the state of ``tick`` (e.g. odd messages).
    writer_options
        Passed on to ``mcap.writer.Writer`` (``use_chunking``, ``index_types``, ...).

    Returns
    -------
    dict
        Message counts per topic.

    """
    if topics is None:
        topics = [topic for topic in TOPICS
                  if topic != APPLIED_TOPIC or run.applied is not None]
    topics = list(topics)
    stream = open(target, 'wb') if isinstance(target, (str, os.PathLike)) else target
    writer = Writer(stream, chunk_size=chunk_size, compression=compression, **writer_options)
    writer.start(profile='ros2', library='rosbag2_storage_mcap (impact_sim_ros test fixture)')
    channels = {}
    for topic in topics:
        type_name = TOPICS[topic]
        schema = writer.register_schema(type_name, 'ros2msg',
                                        full_definition(type_name).encode())
        channels[topic] = writer.register_channel(
            topic, 'cdr', schema, metadata={'offered_qos_profiles': QOS_YAML})
    if parameters:
        # The plant's max_command_delay only where the run has one (tests patch this function
        # with the three-argument form).
        delay = () if run.max_command_delay is None else (run.max_command_delay,)
        writer.add_metadata('impact_sim_ros.parameters',
                            parameters_metadata(run.scenario, run.rate, mode, *delay))
    counts = dict.fromkeys(topics, 0)
    sequence = dict.fromkeys(topics, 0)
    # A realtime run's messages are written in the order the recorder received them.
    timed = run.state_receipt_ns is not None
    received: List[Tuple[int, int, str, bytes]] = []

    def write(topic: str, log_time: int, payload: bytes) -> None:
        writer.add_message(channels[topic], log_time=log_time, data=payload,
                           publish_time=log_time, sequence=sequence[topic])
        sequence[topic] += 1
        counts[topic] += 1

    def add(topic: str, log_time: int, payload: bytes) -> None:
        if topic not in channels:
            return
        if timed:
            received.append((log_time, len(received), topic, payload))
        else:
            write(topic, log_time, payload)

    states = state_payloads(run)
    commands = command_payloads(run)
    applied = applied_payloads(run) if run.applied is not None else np.empty((0, 0))
    extras: Dict[int, List[Tuple[str, bytes]]] = {}
    for topic, tick, payload in extra_messages:
        extras.setdefault(int(tick), []).append((topic, payload))
    events = {}
    for tick, node, name, value in run.changes:
        events.setdefault(int(tick), []).append((node, name, value))
    encode = encoders()
    ticks_per_second = max(int(round(run.rate)), 1)
    for k in range(len(run)):
        stamp = int(run.stamp_ns[k])
        wall = WALL_START_NS + (int(run.state_receipt_ns[k]) - 20_000 if timed else stamp)
        for node, name, value in events.get(k, []):
            add('/parameter_events', wall - 5_000,
                bytes(encode[PARAMETER_EVENT_TYPE](parameter_event(wall - 5_000, node, name,
                                                                   value))))
        if k % 10 == 0:
            add('/clock', wall + 10_000, bytes(encode[CLOCK_TYPE]({'clock': _stamp(stamp)})))
        add('/plant/state', wall + 20_000, states[k].tobytes())
        for topic, payload in extras.get(k, []):
            add(topic, wall + 30_000, payload)
        answered = (WALL_START_NS + int(run.command_receipt_ns[k]) if timed
                    else wall + 60_000)
        if run.answered is None or run.answered[k]:
            add('/controller/command', answered, commands[k].tobytes())
        if k < min(len(applied), len(run) - 1):
            # Published just before the state it leads to.
            held = (WALL_START_NS + int(run.state_receipt_ns[k + 1]) - 1_000 if timed
                    else wall + 70_000)
            add(APPLIED_TOPIC, held, applied[k].tobytes())
        if k % ticks_per_second == 0:
            add('/diagnostics', wall + 80_000,
                bytes(encode[DIAGNOSTICS_TYPE](_diagnostics(stamp))))
    for log_time, _, topic, payload in sorted(received):
        write(topic, log_time, payload)
    if finish:
        end = WALL_START_NS + int(run.stamp_ns[-1]) + 100_000
        info = {'rosbag2_bagfile_information': {
            'version': 9, 'storage_identifier': 'mcap',
            'duration': {'nanoseconds': end - WALL_START_NS},
            'starting_time': {'nanoseconds_since_epoch': WALL_START_NS},
            'message_count': sum(counts.values()),
            'topics_with_message_count': [
                {'topic_metadata': {'name': topic, 'type': TOPICS[topic],
                                    'serialization_format': 'cdr',
                                    'offered_qos_profiles': QOS_YAML},
                 'message_count': counts[topic]} for topic in topics]}}
        writer.add_metadata('rosbag2', {'serialized_metadata': yaml.safe_dump(info),
                                        'ros_distro': 'jazzy'})
        writer.finish()
    else:
        stream.flush()
    if stream is not target:
        stream.close()
    return counts


def log_bytes(run: Run, **options) -> bytes:
    """Return the bytes ``write_log`` would write."""
    buffer = io.BytesIO()
    write_log(buffer, run, **options)
    return buffer.getvalue()


def write_other_package_log(path) -> None:
    """Write an MCAP of 'another package': ROS 2 profile, other topics only."""
    with open(path, 'wb') as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile='ros2', library='someone else')
        schema = writer.register_schema('rosgraph_msgs/msg/Clock', 'ros2msg',
                                        full_definition(CLOCK_TYPE).encode())
        channel = writer.register_channel('/clock', 'cdr', schema)
        for k in range(100):
            writer.add_message(channel, log_time=k, publish_time=k, data=bytes(
                encoders()[CLOCK_TYPE]({'clock': _stamp(k * 1_000_000)})))
        other = writer.register_schema('std_msgs/msg/String', 'ros2msg',
                                       full_definition('std_msgs/msg/String').encode())
        chatter = writer.register_channel('/chatter', 'cdr', other)
        writer.add_message(chatter, log_time=200, publish_time=200,
                           data=b'\x00\x01\x00\x00\x03\x00\x00\x00hi\x00')
        writer.finish()
