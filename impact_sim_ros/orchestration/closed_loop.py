"""
The closed loop of ``impact-sim run``: its processes, the wait until ready, the start.

Which processes (``loop_processes``), when they are ready (``missing_endpoints``: the one rule
by which ``impact-sim run``, the tests and the benchmarks wait; ``wait_until_ready``), how the
plant is resumed and the run followed to its end.
"""

import os
import sys
import time
from typing import Dict, Iterable, List, NamedTuple, Sequence, Tuple

from impact_sim_ros.contract import (
    APPLIED_TOPIC, CLOCK_TOPIC, COMMAND_TOPIC, DIAGNOSTICS_TOPIC, ENERGY_TOPIC, MARKERS_TOPIC,
    PARAMETER_EVENTS_TOPIC, PAUSE_SERVICE, STATE_TOPIC)
from impact_sim_ros.errors import RunError
from impact_sim_ros.orchestration.processes import (
    check_alive, Child, find_executable, stop_children)
from impact_sim_ros.ros.monitor import Monitor, NODE_NAME
from impact_sim_ros.signals import StopSignals

RECORDING_FILE = 'recording.mcap'
# The graph's name for the node of an endpoint whose node is not known yet (rmw_dds_common).
UNKNOWN_NODE = '_NODE_NAME_UNKNOWN_'
# Wall-clock limits [s].
READY_TIMEOUT = 30.0
# An unanswered resume request is sent again after this long [s].
RESUME_RESEND = 2.0
STALL_TIMEOUT = 10.0


class Endpoint(NamedTuple):
    """A topic endpoint that a process must show in the ROS graph before the loop starts."""

    topic: str
    kind: str  # 'publisher' or 'subscription'
    node: str

    def __str__(self):
        return f'{self.kind} of /{self.node} on {self.topic}'


class Process(NamedTuple):
    """One process of the run: the executable of the package and its ROS arguments."""

    name: str
    executable: str
    ros_arguments: Tuple[str, ...]
    ready: Tuple[Endpoint, ...]


# What each node of the loop shows in the ROS graph once it is up, by its node's name.
PLANT_ENDPOINTS = (Endpoint(STATE_TOPIC, 'publisher', 'plant'),
                   Endpoint(APPLIED_TOPIC, 'publisher', 'plant'),
                   Endpoint(DIAGNOSTICS_TOPIC, 'publisher', 'plant'))
CONTROLLER_ENDPOINTS = (Endpoint(STATE_TOPIC, 'subscription', 'controller'),
                        Endpoint(COMMAND_TOPIC, 'publisher', 'controller'),
                        Endpoint(DIAGNOSTICS_TOPIC, 'publisher', 'controller'))
# The bridge creates its /diagnostics publisher once its WebSocket server listens (it holds no
# subscription until a client subscribes: see impact_sim_ros.ros.bridge_node).
BRIDGE_ENDPOINTS = (Endpoint(DIAGNOSTICS_TOPIC, 'publisher', 'bridge'),)
RECORDER_ENDPOINTS = (
    *(Endpoint(topic, 'subscription', 'recorder') for topic in (
        STATE_TOPIC, COMMAND_TOPIC, APPLIED_TOPIC, CLOCK_TOPIC, DIAGNOSTICS_TOPIC,
        PARAMETER_EVENTS_TOPIC)),
    # Created once the start parameters are stored (see impact_sim_ros.ros.recorder_node).
    Endpoint(DIAGNOSTICS_TOPIC, 'publisher', 'recorder'))
# The scene node creates its publishers once it has the plant's and the controller's
# parameters (see impact_sim_ros.ros.scene_node).
SCENE_ENDPOINTS = (Endpoint(STATE_TOPIC, 'subscription', 'scene'),
                   Endpoint(MARKERS_TOPIC, 'publisher', 'scene'),
                   Endpoint(ENERGY_TOPIC, 'publisher', 'scene'))
# What the recorder records when the run has a scene node (``--scene``).
SCENE_RECORDED_TOPICS = (STATE_TOPIC, COMMAND_TOPIC, APPLIED_TOPIC, CLOCK_TOPIC,
                         DIAGNOSTICS_TOPIC, PARAMETER_EVENTS_TOPIC, MARKERS_TOPIC, ENERGY_TOPIC)


def _value(value) -> str:
    """Return ``value`` as a ``-p name:=value`` literal of the parameter's declared type."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        # repr keeps a '.' or an exponent: '1000.0', not '1000', which ROS reads as integer.
        return repr(value)
    if isinstance(value, (list, tuple)):
        # A YAML flow sequence; the items here are topic names, which need no quotes.
        return '[' + ', '.join(_value(item) for item in value) + ']'
    return str(value)


def ros_arguments(params_path: str, overrides: Dict[str, object]) -> Tuple[str, ...]:
    arguments = ['--ros-args', '--params-file', params_path]
    for name, value in overrides.items():
        arguments += ['-p', f'{name}:={_value(value)}']
    return tuple(arguments)


def loop_processes(args, scenario, params_path: str) -> List[Process]:
    """
    Return the processes of the run in their start order (they stop in the reverse order).

    A recorder goes before the plant, so that it is stopped after it, with its
    ``/plant/state`` subscription in ``ready``: ``min_subscribers`` of the plant counts the
    ``ready`` subscriptions on ``/plant/state`` of every other process, plus this node. With
    ``args.scene`` the scene node goes between them and the recorder records its topics too,
    ready only once it has matched the scene's publishers (``wait_for_scene``).
    """
    recording = os.path.join(os.path.dirname(params_path), RECORDING_FILE)
    scene = getattr(args, 'scene', False)
    recorded = {'topics': list(SCENE_RECORDED_TOPICS), 'wait_for_scene': True} if scene else {}
    recorder = Process(
        'recorder', 'recorder',
        # No use_sim_time: a time source would deserialize every /clock message as well.
        ros_arguments(params_path, {'output': recording, **recorded}), RECORDER_ENDPOINTS)
    before_plant: List[Process] = [recorder]
    if scene:
        # The plant's and the controller's parameters come from the nodes themselves. SCHED_IDLE
        # only in realtime: a lockstep loop may leave no CPU spare, and must show every frame.
        scene_parameters = {'idle_scheduling': args.mode == 'realtime'}
        before_plant.append(Process('scene', 'scene', ros_arguments(params_path, scene_parameters),
                                    SCENE_ENDPOINTS))
    controller = Process(
        'controller', 'controller',
        ros_arguments(params_path, {
            # No use_sim_time: a /clock subscription at the loop rate cost the controller's
            # executor as much as the states, and its answering thread the GIL (61 % of the
            # states answered in realtime instead of 90 %). Its logs and diagnostics carry
            # wall time; its commands carry the stamps of the states they answer.
            # The plant's k1 and c1, for the controller's check of the stability conditions.
            'k1': float(scenario.plant.k1), 'c1': float(scenario.plant.c1),
            'realtime_priority': args.realtime_priority,
            # A plant with a delay runs that many states ahead and needs every one answered.
            **({'answer_every_state': True} if args.delay else {})}),
        CONTROLLER_ENDPOINTS)
    after_plant = [controller]
    state_subscribers = 1 + sum(  # 1: this node
        1 for process in before_plant + after_plant for endpoint in process.ready
        if endpoint.topic == STATE_TOPIC and endpoint.kind == 'subscription')
    loop = {'realtime_priority': args.realtime_priority}
    if args.delay:
        loop['delay_ticks'] = args.delay
    if args.max_command_delay is not None:
        loop['max_command_delay'] = float(args.max_command_delay)
    plant = Process(
        'plant', 'plant',
        ros_arguments(params_path, {
            **loop,
            'mode': args.mode, 'rate_hz': float(args.rate), 'duration': float(args.duration),
            # The clock's source: no use_sim_time, which would make it subscribe to its own
            # /clock and deserialize every message it publishes there (up to +48 % CPU a
            # step in lockstep, benchmarks/bench_ros.py). Its timers run on the steady clock.
            'start_paused': True,
            'min_subscribers': state_subscribers}),
        PLANT_ENDPOINTS)
    return [*before_plant, plant, *after_plant]


def _yaml_string(text: str) -> str:
    """Return ``text`` as a YAML string literal (a host such as '1' must stay a string)."""
    return "'" + text.replace("'", "''") + "'"


def view_processes(host: str, port: int, params_path: str) -> List[Process]:
    """
    Return the processes of the live view (``impact-sim run --view``), in their start order.

    They start after the loop's (and so stop before them), and no subscriber of theirs counts
    in the plant's ``min_subscribers``: the bridge subscribes only while a client watches.
    The scene node the view shows is one of ``loop_processes`` (``scene``): the recorder
    waits for its publishers.
    """
    return [
        Process('bridge', 'bridge',
                ros_arguments(params_path, {'host': _yaml_string(host), 'port': port}),
                BRIDGE_ENDPOINTS),
    ]


def start_children(processes: List[Process], folder: str, verbose: bool) -> List[Child]:
    """Start ``processes`` in order, each logging to ``<folder>/<name>.log``; stop all on error."""
    children = []
    try:
        for process in processes:
            command = [find_executable(process.executable), *process.ros_arguments]
            child = Child(process.name, command, os.path.join(folder, f'{process.name}.log'),
                          tee=True, verbose=verbose)
            children.append(child)
            if verbose:
                print(f'started {process.name} (pid {child.pid}): {" ".join(command)}',
                      file=sys.stderr, flush=True)
    except BaseException:
        stop_children(children, None, verbose=verbose)
        raise
    return children


def missing_endpoints(graph, endpoints: Iterable[Endpoint],
                      matched: Sequence[Tuple[str, object]] = (),
                      services: Sequence[Tuple[str, object]] = ()) -> List[str]:
    """
    Return what of the closed loop is not ready yet: empty once it can start.

    The one rule of ``impact-sim run``, the tests' ``start_closed_loop`` and the benchmarks.
    An endpoint is found by its node's name. The name of a node reaches the graph in a message
    of its own (ros_discovery_info), at times seconds after the endpoint itself; until then
    the endpoint's node is '_NODE_NAME_UNKNOWN_', and each such endpoint stands in for one
    expected endpoint of the same topic and kind.

    Parameters
    ----------
    graph : rclpy.node.Node
        The node whose view of the ROS graph is asked (``get_publishers_info_by_topic``,
        ``get_subscriptions_info_by_topic``).
    endpoints : iterable of Endpoint
        What the processes must show, e.g. ``PLANT_ENDPOINTS``.
    matched : sequence of (str, subscription)
        Subscriptions of ``graph`` that must have matched a publisher, each with what it is
        called while it has not.
    services : sequence of (str, client)
        Clients of ``graph`` whose service must be served, each with the service's name.

    Returns
    -------
    list of str
        What is missing, in the order given.

    """
    missing = []
    found = {}
    for endpoint in endpoints:
        key = (endpoint.topic, endpoint.kind)
        if key not in found:
            if endpoint.kind == 'publisher':
                infos = graph.get_publishers_info_by_topic(endpoint.topic)
            else:
                infos = graph.get_subscriptions_info_by_topic(endpoint.topic)
            names = [info.node_name for info in infos]
            found[key] = (set(names), [names.count(UNKNOWN_NODE)])
        names, unknown = found[key]
        if endpoint.node in names:
            continue
        if unknown[0] > 0:
            unknown[0] -= 1
            continue
        missing.append(str(endpoint))
    missing.extend(what for what, subscription in matched
                   if subscription.get_publisher_count() < 1)
    missing.extend(f'service {name}' for name, client in services
                   if not client.service_is_ready())
    return missing


class Interrupted(Exception):
    """SIGINT or SIGTERM arrived while waiting."""


def wait_until_ready(monitor: Monitor, processes, children, signals: StopSignals) -> float:
    started = time.monotonic()
    while True:
        if signals.first is not None:
            raise Interrupted()
        check_alive(children)
        missing = missing_endpoints(
            monitor.node, [endpoint for process in processes for endpoint in process.ready],
            matched=[(f'this node ({NODE_NAME}) matched to the plant on {STATE_TOPIC}',
                      monitor.subscription)],
            services=[(PAUSE_SERVICE, monitor.pause_client)])
        if not missing:
            intruders = monitor.intruders()
            if intruders:
                domain = os.environ.get('ROS_DOMAIN_ID', '0 (ROS_DOMAIN_ID unset)')
                raise RunError(f'another simulation in ROS domain {domain}: '
                               f'{"; ".join(intruders)}; stop it or set another ROS_DOMAIN_ID')
            return time.monotonic() - started
        if time.monotonic() - started > READY_TIMEOUT:
            raise RunError(f'not ready after {READY_TIMEOUT:g} s, waiting for: '
                           f'{", ".join(missing)}')
        monitor.spin_once()


def resume_plant(monitor: Monitor, children, signals: StopSignals) -> None:
    request = monitor._set_bool.Request(data=False)
    futures = [monitor.pause_client.call_async(request)]
    started = sent_at = time.monotonic()
    while not any(future.done() for future in futures):
        if signals.first is not None:
            raise Interrupted()
        check_alive(children)
        now = time.monotonic()
        if now - started > READY_TIMEOUT:
            raise RunError(f'no answer from {PAUSE_SERVICE} after {READY_TIMEOUT:g} s')
        if now - sent_at > RESUME_RESEND:
            # A response can be lost while the plant's response writer is still matching the
            # client's reader ("failed to send response (timeout)" in the plant's log); a
            # second resume is harmless, the plant answers it like the first.
            futures.append(monitor.pause_client.call_async(request))
            sent_at = now
        monitor.spin_once()
    response = next(future for future in futures if future.done()).result()
    if response is None or not response.success:
        message = response.message if response is not None else 'no response'
        raise RunError(f'{PAUSE_SERVICE} refused to start the plant: {message}')


def follow(monitor: Monitor, children, signals: StopSignals, progress, duration: float,
           rate: float) -> None:
    # The plant stops at the first tick within half a tick of the duration (its _done).
    end = duration - 0.5 / rate
    resumed_at = time.monotonic()
    while True:
        if signals.first is not None:
            raise Interrupted()
        if monitor.rows and monitor.rows[-1][0] >= end:
            return
        check_alive(children)
        now = time.monotonic()
        silent_since = monitor.last_at if monitor.last_at is not None else resumed_at
        if now - silent_since > STALL_TIMEOUT:
            where = (f'after t = {monitor.rows[-1][0]:.6g} s' if monitor.rows
                     else 'since the start')
            raise RunError(f'no state on {STATE_TOPIC} for {STALL_TIMEOUT:g} s {where} '
                           f'(see the logs in {os.path.dirname(children[0].log_path)})')
        progress.update(monitor)
        monitor.spin_once()
