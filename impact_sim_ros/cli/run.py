"""
``impact-sim run``: the ROS 2 closed loop, recorded: recorder, plant, controller as processes.

The processes are the executables that ``ros2 run impact_sim_ros <exe>`` starts, found the
same way: ``<prefix>/lib/impact_sim_ros/<exe>``, the prefix from the ament index (so
AMENT_PREFIX_PATH must name the install or venv prefix). The verb itself is an rclpy node in
this process: it receives ``/plant/state``, shows the progress, and stops the processes when
the plant has reached ``duration``. rclpy is imported only when the verb runs, so that
``impact-sim simulate`` stays free of ROS. The ROS environment (ROS_DOMAIN_ID,
ROS_AUTOMATIC_DISCOVERY_RANGE, RMW_IMPLEMENTATION, ...) is passed on unchanged.

Start sequence (``_start`` and ``_wait_until_ready``):

1. The run folder gets ``params.yaml``, the only parameter file the processes read.
2. This node subscribes to ``/plant/state`` before any state exists.
3. The processes of ``_processes`` start in that order: the recorder (writing
   ``recording.mcap`` into the run folder), the plant, the controller. The plant starts paused
   (``start_paused:=true``) and, in lockstep, with ``min_subscribers`` = every
   ``/plant/state`` subscriber of the run, this node and the recorder included.
4. Ready: every process is alive, the endpoints each one lists in ``ready`` are in the ROS
   graph (see ``Monitor.missing_endpoints``), this node's subscription is matched to the
   plant, ``/plant/pause`` is served, and no second plant or controller is in the domain. The
   recorder creates its ``/diagnostics`` publisher only once it has stored the plant's and the
   controller's parameters and its subscriptions have matched their publishers (see
   ``impact_sim_ros.ros.recorder_node``); the plant's and the controller's ``/diagnostics``
   publishers are listed too, so that one whose node name is not known yet cannot stand in
   for the recorder's.
5. ``/plant/pause false`` starts the loop. In lockstep the plant then also waits until it has
   matched ``min_subscribers`` state subscribers itself, so no subscriber misses state 0.

The pause is the gate rather than ``min_subscribers`` alone because the realtime mode ignores
``min_subscribers``, and because only a process's endpoints (not a subscriber count) tell that
a given process, such as a recorder with its file open, is ready. The recorder is one more
``Process`` in ``_processes`` (before the plant, with its subscriptions in ``ready``): it is
started, waited for and counted in ``min_subscribers`` like the controller.

Stop sequence (``_stop``): when the last state received is stamped at the duration, on Ctrl-C
(SIGINT), on SIGTERM, when a process exits early or a wait times out. Each process gets SIGINT
in the reverse order of starting (the controller, the plant, then the recorder, which so sees
every message and then finishes its file) and STOP_TIMEOUT s to exit, then SIGKILL; a second
Ctrl-C kills at once. The processes run in process groups of their own, so a Ctrl-C in the
terminal reaches only this process, which stops them in that order; on Linux they also get
SIGTERM if this process dies without stopping them (PR_SET_PDEATHSIG).

Results: ``states.csv`` (the states this node received) and, after a complete run, the
analysis of the recording (``impact_sim_ros.analysis``, as ``impact-sim analyze``):
its summary printed, ``analysis.json`` and ``analysis.png`` beside the log. The verdict does
not change the exit code (0 for a complete run; ``impact-sim analyze LOG`` exits 1 on a
violation or a degraded loop): a realtime run's verdict depends on the machine it ran on as
much as on the code. A recording that is missing or cannot be analysed is an error (exit code
1).
"""

import argparse
import collections
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import Dict, List, NamedTuple, Optional, Tuple

from impact_sim_ros.cli import (
    add_scenario_arguments, analyze as analyze_verb, check_domain_id, default_run_folder,
    die_with_parent, one_line, positive_float, prepare_output, ProgressLine, scenario_from_args)
from impact_sim_ros.contract import (
    APPLIED_TOPIC, CLOCK_TOPIC, COMMAND_TOPIC, DIAGNOSTICS_TOPIC, PARAMETER_EVENTS_TOPIC,
    PAUSE_SERVICE, STATE_TOPIC)
from impact_sim_ros.errors import CommandError, RunError

NAME = 'run'
PACKAGE = 'impact_sim_ros'
MODES = ('lockstep', 'realtime')
DEFAULT_DURATION = 20.0
DEFAULT_RATE = 1000.0
DEFAULT_MODE = 'lockstep'
PARAMS_FILE = 'params.yaml'
STATES_FILE = 'states.csv'
RECORDING_FILE = 'recording.mcap'
ANALYSIS_JSON = 'analysis.json'
ANALYSIS_PLOT = 'analysis.png'
EXECUTABLES = ('recorder', 'plant', 'controller')
CSV_HEADER = ('t', 'x1', 'v1', 'x2', 'v2', 'fw')
NODE_NAME = 'impact_sim_run'
# The graph's name for the node of an endpoint whose node is not known yet (rmw_dds_common).
UNKNOWN_NODE = '_NODE_NAME_UNKNOWN_'
# Wall-clock limits [s].
READY_TIMEOUT = 30.0
STALL_TIMEOUT = 10.0
STOP_TIMEOUT = 5.0
# Progress: how often the line is redrawn on a terminal, and printed otherwise [s].
# The executor's wait: the longest a signal or a dead process goes unnoticed [s].
SPIN_PERIOD = 0.05
# The verb's own receive queue: deep enough for 10 s at 1 kHz, should printing stall it.
STATE_QUEUE_DEPTH = 10000

DESCRIPTION = """\
Run the closed loop as ROS 2 nodes: the recorder, the plant and the controller in processes of
their own (the executables 'ros2 run impact_sim_ros recorder|plant|controller' starts), this
command as a fourth node that follows /plant/state. It starts the recorder first and the plant
paused, waits until every node is up and matched, starts the loop, shows the progress and
stops the processes when the plant reaches --duration (or on Ctrl-C), the recorder last. The
run folder receives params.yaml (the scenario the nodes read), states.csv (t [s], x1 [m],
v1 [m/s], x2 [m], v2 [m/s], fw [N] of every state received), recording.mcap (every message of
the loop, a ROS 2 bag with metadata.yaml beside it), the analysis of the recording as
'impact-sim analyze' makes it (printed, analysis.json, analysis.png) and the nodes' output
(recorder.log, plant.log, controller.log). Needs AMENT_PREFIX_PATH to name the prefix the
package is installed into; ROS_DOMAIN_ID and the other ROS variables apply as usual."""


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


def add_parser(subparsers):
    """Add the ``run`` sub-parser to ``subparsers`` and return it."""
    parser = subparsers.add_parser(
        NAME, help='run the ROS 2 nodes (plant, controller) in closed loop and record the states',
        description=DESCRIPTION)
    add_scenario_arguments(parser, '; copied into the run folder')
    parser.add_argument(
        '--duration', type=positive_float('s'), default=DEFAULT_DURATION, metavar='S',
        help=f'simulated time [s]: the plant stops there and the run ends '
             f'(default {DEFAULT_DURATION:g})')
    parser.add_argument(
        '--mode', choices=MODES, default=DEFAULT_MODE,
        help='lockstep: each state waits for its command, deterministic, as fast as the nodes '
             'go; realtime: the plant ticks on the wall clock and holds the latest command '
             f'(default {DEFAULT_MODE})')
    parser.add_argument(
        '--rate', type=positive_float('Hz'), default=DEFAULT_RATE, metavar='HZ',
        help=f'plant tick rate [Hz], one state and one command per tick '
             f'(default {DEFAULT_RATE:g})')
    parser.add_argument(
        '--realtime-priority', type=_priority, default=0, metavar='N',
        help='SCHED_FIFO priority 1-99 for the loop threads of the plant and the controller, '
             'with their memory locked (needs root or CAP_SYS_NICE; refused: one warning and '
             'normal scheduling); 0: normal scheduling (default 0)')
    parser.add_argument(
        '--max-command-delay', type=positive_float('s'), default=None, metavar='S',
        help='realtime: the plant applies a command only while the state it answers is at '
             'most this old [s of simulation time], else holds f = 0 (default: the plant '
             "parameter's, 0.005)")
    parser.add_argument(
        '--out', metavar='DIR',
        help='run folder, created with its parents; must not hold a run already (default: a '
             'new folder runs/YYYYmmdd-HHMMSS-NAME under the current directory, NAME the case '
             'or the parameter file)')
    parser.add_argument(
        '-v', '--verbose', action='store_true',
        help="print the processes' command lines and PIDs, and echo their output")
    return parser


def _priority(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(f'{text!r} must be a whole number from 0 to 99')
    return value


# -- preparation (no ROS) -----------------------------------------------------------------

def find_executable(executable: str, package: str = PACKAGE) -> str:
    """
    Return the path of ``executable`` of ``package``, found as ``ros2 run`` finds it.

    That is the one executable file named ``executable`` under ``<prefix>/lib/<package>/``
    (sub-folders included, except those whose name starts with a dot), ``<prefix>`` being
    ``ament_index_python.packages.get_package_prefix(package)``.

    Raises
    ------
    CommandError
        If AMENT_PREFIX_PATH is not set, the package is not in the index, or it has no such
        executable (or more than one).

    """
    from ament_index_python.packages import get_package_prefix, PackageNotFoundError
    try:
        prefix = get_package_prefix(package)
    except PackageNotFoundError:
        searched = os.environ.get('AMENT_PREFIX_PATH', '')
        raise CommandError(
            f'package {package!r} not found in AMENT_PREFIX_PATH={searched}: source the '
            'setup script of its install, or run `make venv` and set AMENT_PREFIX_PATH to '
            'the venv') from None
    except OSError:
        raise CommandError(
            f'cannot find the executables of package {package!r}: AMENT_PREFIX_PATH is not '
            'set (source the ROS and workspace setup scripts, or set it to the prefix the '
            'package is installed into, e.g. .venv)') from None
    base = os.path.join(prefix, 'lib', package)
    found = []
    for directory, subdirectories, names in os.walk(base):
        subdirectories[:] = sorted(name for name in subdirectories if not name.startswith('.'))
        for name in sorted(names):
            path = os.path.join(directory, name)
            if name == executable and os.access(path, os.X_OK):
                found.append(path)
    if not found:
        raise CommandError(f'no executable {executable!r} in package {package!r} '
                           f'(looked in {base})')
    if len(found) > 1:
        raise CommandError(f'several executables {executable!r} in package {package!r}: '
                           f'{", ".join(found)}')
    return found[0]


def _run_folder(args, name: str) -> str:
    """Return the run folder, created (with its parents) and checked writable and unused."""
    folder = args.out if args.out is not None else default_run_folder(name)
    if not folder:
        raise CommandError('--out: empty folder name')
    for used in (PARAMS_FILE, STATES_FILE, RECORDING_FILE):
        if os.path.isdir(folder) and os.path.lexists(os.path.join(folder, used)):
            raise CommandError(f'--out {folder}: holds a run already ({used}); choose a new '
                               'folder')
    # The folder is the parent of params.yaml: the shared check creates and tests it.
    prepare_output(os.path.join(folder, PARAMS_FILE), '--out')
    return folder


def _write_params(args, scenario, folder: str) -> str:
    path = os.path.join(folder, PARAMS_FILE)
    try:
        if args.params_file is not None:
            shutil.copyfile(args.params_file, path)
        else:
            with open(path, 'w', encoding='utf-8') as stream:
                stream.write(scenario.to_yaml())
    except OSError as error:
        raise CommandError(f'--out {folder}: cannot write {PARAMS_FILE}: '
                           f'{error.strerror or error}') from None
    return path


def _value(value) -> str:
    """Return ``value`` as a ``-p name:=value`` literal of the parameter's declared type."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        # repr keeps a '.' or an exponent: '1000.0', not '1000', which ROS reads as integer.
        return repr(value)
    return str(value)


def _ros_arguments(params_path: str, overrides: Dict[str, object]) -> Tuple[str, ...]:
    arguments = ['--ros-args', '--params-file', params_path]
    for name, value in overrides.items():
        arguments += ['-p', f'{name}:={_value(value)}']
    return tuple(arguments)


def _processes(args, scenario, params_path: str) -> List[Process]:
    """
    Return the processes of the run in their start order (they stop in the reverse order).

    A recorder goes before the plant, so that it is stopped after it, with its
    ``/plant/state`` subscription in ``ready``: ``min_subscribers`` of the plant counts the
    ``ready`` subscriptions on ``/plant/state`` of every other process, plus this node.
    """
    recording = os.path.join(os.path.dirname(params_path), RECORDING_FILE)
    recorder = Process(
        'recorder', 'recorder',
        # No use_sim_time: a time source would deserialize every /clock message as well.
        _ros_arguments(params_path, {'output': recording}),
        (*(Endpoint(topic, 'subscription', 'recorder') for topic in (
            STATE_TOPIC, COMMAND_TOPIC, APPLIED_TOPIC, CLOCK_TOPIC, DIAGNOSTICS_TOPIC,
            PARAMETER_EVENTS_TOPIC)),
         # Created once the start parameters are stored (see the module docstring).
         Endpoint(DIAGNOSTICS_TOPIC, 'publisher', 'recorder')))
    before_plant: List[Process] = [recorder]
    controller = Process(
        'controller', 'controller',
        _ros_arguments(params_path, {
            # No use_sim_time: a /clock subscription at the loop rate cost the controller's
            # executor as much as the states, and its answering thread the GIL (61 % of the
            # states answered in realtime instead of 90 %). Its logs and diagnostics carry
            # wall time; its commands carry the stamps of the states they answer.
            # The plant's k1 and c1, for the controller's check of the stability conditions.
            'k1': float(scenario.plant.k1), 'c1': float(scenario.plant.c1),
            'realtime_priority': args.realtime_priority}),
        (Endpoint(STATE_TOPIC, 'subscription', 'controller'),
         Endpoint(COMMAND_TOPIC, 'publisher', 'controller'),
         Endpoint(DIAGNOSTICS_TOPIC, 'publisher', 'controller')))
    after_plant = [controller]
    state_subscribers = 1 + sum(  # 1: this node
        1 for process in before_plant + after_plant for endpoint in process.ready
        if endpoint.topic == STATE_TOPIC and endpoint.kind == 'subscription')
    loop = {'realtime_priority': args.realtime_priority}
    if args.max_command_delay is not None:
        loop['max_command_delay'] = float(args.max_command_delay)
    plant = Process(
        'plant', 'plant',
        _ros_arguments(params_path, {
            **loop,
            'mode': args.mode, 'rate_hz': float(args.rate), 'duration': float(args.duration),
            # The clock's source: no use_sim_time, which would make it subscribe to its own
            # /clock and deserialize every message it publishes there (up to +48 % CPU a
            # step in lockstep, benchmarks/bench_ros.py). Its timers run on the steady clock.
            'start_paused': True,
            'min_subscribers': state_subscribers}),
        (Endpoint(STATE_TOPIC, 'publisher', 'plant'),
         Endpoint(APPLIED_TOPIC, 'publisher', 'plant'),
         Endpoint(DIAGNOSTICS_TOPIC, 'publisher', 'plant')))
    return [*before_plant, plant, *after_plant]


# -- processes ----------------------------------------------------------------------------

class Child:
    """A started process: its output goes to ``<folder>/<name>.log``, the last lines kept."""

    def __init__(self, process: Process, command: List[str], folder: str, verbose: bool):
        self.name = process.name
        self.command = command
        self.verbose = verbose
        self.lines = collections.deque(maxlen=20)
        self.log_path = os.path.join(folder, f'{process.name}.log')
        self.log = open(self.log_path, 'ab', buffering=0)
        environment = dict(os.environ, PYTHONUNBUFFERED='1')
        try:
            self.popen = subprocess.Popen(
                command, stdin=subprocess.DEVNULL, stdout=self.log, stderr=subprocess.PIPE,
                env=environment, process_group=0, preexec_fn=die_with_parent())
        except OSError as error:
            self.log.close()
            raise RunError(f'cannot start {self.name} ({command[0]}): '
                           f'{error.strerror or error}') from None
        self.pid = self.popen.pid
        self.reader = threading.Thread(target=self._read, name=f'{self.name}-stderr',
                                       daemon=True)
        self.reader.start()

    def _read(self):
        for raw in self.popen.stderr:
            self.log.write(raw)
            line = raw.decode('utf-8', 'replace').rstrip()
            if line.strip():
                self.lines.append(line)
                if self.verbose:
                    print(f'[{self.name}] {line}', file=sys.stderr, flush=True)

    def poll(self) -> Optional[int]:
        """Return the exit code, or None while the process runs."""
        return self.popen.poll()

    def last_line(self) -> str:
        """Return the process's last non-empty line of stderr, once all of it is read."""
        self.reader.join(timeout=2.0)
        return self.lines[-1].strip() if self.lines else '(no output)'

    def exit_text(self) -> str:
        """Describe how the process ended, e.g. 'exited with code 1'."""
        code = self.popen.returncode
        if code is not None and code < 0:
            try:
                return f'was killed by {signal.Signals(-code).name}'
            except ValueError:
                return f'was killed by signal {-code}'
        return f'exited with code {code}'

    def close(self):
        """Release the pipe and the log file (after the process has ended)."""
        self.reader.join(timeout=2.0)
        if self.popen.stderr is not None:
            self.popen.stderr.close()
        self.log.close()


class Signals:
    """SIGINT and SIGTERM, turned into a flag the loops poll (and restored afterwards)."""

    def __init__(self):
        self.received: List[int] = []
        self.previous = {}

    def __enter__(self):
        for number in (signal.SIGINT, signal.SIGTERM):
            try:
                self.previous[number] = signal.signal(number, self._handle)
            except ValueError:
                # Not the main thread: signals stay as they were.
                pass
        return self

    def _handle(self, number, frame):
        self.received.append(number)

    def __exit__(self, *exc_info):
        for number, handler in self.previous.items():
            signal.signal(number, handler)
        return False

    @property
    def first(self) -> Optional[int]:
        """Return the first signal received, or None."""
        return self.received[0] if self.received else None


def _start(processes: List[Process], folder: str, verbose: bool) -> List[Child]:
    children = []
    try:
        for process in processes:
            command = [find_executable(process.executable), *process.ros_arguments]
            child = Child(process, command, folder, verbose)
            children.append(child)
            if verbose:
                print(f'started {process.name} (pid {child.pid}): {" ".join(command)}',
                      file=sys.stderr, flush=True)
    except BaseException:
        _stop(children, None, verbose)
        raise
    return children


def _stop(children: List[Child], signals: Optional[Signals], verbose: bool) -> None:
    """SIGINT each child in the reverse start order, wait STOP_TIMEOUT s, then SIGKILL."""
    urgent = len(signals.received) if signals is not None else 0
    for child in reversed(children):
        if child.poll() is None:
            child.popen.send_signal(signal.SIGINT)
            deadline = time.monotonic() + STOP_TIMEOUT
            while child.poll() is None and time.monotonic() < deadline:
                # A second Ctrl-C (or SIGTERM) while stopping: no more waiting.
                if signals is not None and len(signals.received) > max(urgent, 1):
                    break
                try:
                    child.popen.wait(timeout=0.05)
                except subprocess.TimeoutExpired:
                    pass
            if child.poll() is None:
                print(f'{child.name} (pid {child.pid}) did not stop after SIGINT: killing it',
                      file=sys.stderr, flush=True)
                child.popen.kill()
                child.popen.wait()
        if verbose:
            print(f'{child.name} (pid {child.pid}) {child.exit_text()}', file=sys.stderr,
                  flush=True)
    for child in children:
        child.close()


def _check_alive(children: List[Child]) -> None:
    for child in children:
        if child.poll() is not None:
            raise RunError(f'{child.name} {child.exit_text()} before the end of the run: '
                           f'{child.last_line()} (see {child.log_path})')


# -- the verb's node ----------------------------------------------------------------------

class Monitor:
    """This process's node: receives the states, serves the progress, starts the plant."""

    def __init__(self, context, rate: float):
        # rclpy and the message packages load here, not when the CLI starts.
        from impact_sim_ros.ros.messages import LOOP_QOS, parse_state
        from impact_sim_ros.ros.support import PolledGroup, take_waiting
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import QoSProfile
        from sensor_msgs.msg import JointState
        from std_srvs.srv import SetBool

        self._parse_state = parse_state
        self._take_waiting = take_waiting
        self._set_bool = SetBool
        self.period_ns = 1e9 / rate
        self.node = Node(NODE_NAME, context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        qos = QoSProfile(history=LOOP_QOS.history, depth=STATE_QUEUE_DEPTH,
                         reliability=LOOP_QOS.reliability, durability=LOOP_QOS.durability)
        # Polled, not taken by the executor (``spin_once``): an executor wake per state cost
        # this process a fifth of a core at 1 kHz, which the realtime loop beside it lacked.
        self.subscription = self.node.create_subscription(
            JointState, STATE_TOPIC, self._on_state, qos, callback_group=PolledGroup())
        self.pause_client = self.node.create_client(SetBool, PAUSE_SERVICE)
        self.rows: List[Tuple[float, ...]] = []
        self.last_stamp_ns: Optional[int] = None
        self.duplicates = 0
        self.missing = 0
        self.invalid = 0
        self.first_at: Optional[float] = None
        self.last_at: Optional[float] = None

    def _on_state(self, message):
        try:
            sample = self._parse_state(message)
        except ValueError:
            self.invalid += 1
            return
        if self.last_stamp_ns is not None:
            if sample.stamp_ns <= self.last_stamp_ns:
                # Lockstep re-sends a state that waited long for its command.
                self.duplicates += 1
                return
            self.missing += max(
                0, round((sample.stamp_ns - self.last_stamp_ns) / self.period_ns) - 1)
        now = time.monotonic()
        if self.first_at is None:
            self.first_at = now
        self.last_at = now
        self.last_stamp_ns = sample.stamp_ns
        self.rows.append((sample.stamp_ns / 1e9, sample.x1, sample.v1, sample.x2, sample.v2,
                          sample.fw))

    def spin_once(self):
        """Handle what is ready, waiting at most SPIN_PERIOD s for something; take the states."""
        self.executor.spin_once(timeout_sec=SPIN_PERIOD)
        for message, _ in self._take_waiting(self.subscription):
            self._on_state(message)

    def missing_endpoints(self, processes: List[Process]) -> List[str]:
        """
        Return what is not ready yet (empty once the loop can start).

        An endpoint is found by its node's name. The name of a node reaches the graph in a
        message of its own (ros_discovery_info), at times seconds after the endpoint itself;
        until then the endpoint's node is '_NODE_NAME_UNKNOWN_', and each such endpoint stands
        in for one expected endpoint of the same topic and kind.
        """
        node = self.node
        missing = []
        found = {}
        for process in processes:
            for endpoint in process.ready:
                key = (endpoint.topic, endpoint.kind)
                if key not in found:
                    if endpoint.kind == 'publisher':
                        infos = node.get_publishers_info_by_topic(endpoint.topic)
                    else:
                        infos = node.get_subscriptions_info_by_topic(endpoint.topic)
                    names = [info.node_name for info in infos]
                    found[key] = (set(names), [names.count(UNKNOWN_NODE)])
                names, unknown = found[key]
                if endpoint.node in names:
                    continue
                if unknown[0] > 0:
                    unknown[0] -= 1
                    continue
                missing.append(str(endpoint))
        if self.subscription.get_publisher_count() < 1:
            missing.append(f'this node ({NODE_NAME}) matched to the plant on {STATE_TOPIC}')
        if not self.pause_client.service_is_ready():
            missing.append(f'service {PAUSE_SERVICE}')
        return missing

    def intruders(self) -> List[str]:
        """Return nodes other than ours that would take part in the loop."""
        found = []
        for topic, ours in ((STATE_TOPIC, 'plant'), (COMMAND_TOPIC, 'controller')):
            names = [info.node_namespace.rstrip('/') + '/' + info.node_name
                     for info in self.node.get_publishers_info_by_topic(topic)]
            if len(names) > 1:
                found.append(f'{len(names)} publishers on {topic} ({", ".join(names)}), '
                             f'expected only /{ours}')
        return found

    def destroy(self):
        """Destroy the node and the executor."""
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown(timeout_sec=0.0)


class Interrupted(Exception):
    """SIGINT or SIGTERM arrived while waiting."""


def _wait_until_ready(monitor: Monitor, processes, children, signals: Signals) -> float:
    started = time.monotonic()
    while True:
        if signals.first is not None:
            raise Interrupted()
        _check_alive(children)
        missing = monitor.missing_endpoints(processes)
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


def _resume_plant(monitor: Monitor, children, signals: Signals) -> None:
    request = monitor._set_bool.Request(data=False)
    future = monitor.pause_client.call_async(request)
    started = time.monotonic()
    while not future.done():
        if signals.first is not None:
            raise Interrupted()
        _check_alive(children)
        if time.monotonic() - started > READY_TIMEOUT:
            raise RunError(f'no answer from {PAUSE_SERVICE} after {READY_TIMEOUT:g} s')
        monitor.spin_once()
    response = future.result()
    if response is None or not response.success:
        message = response.message if response is not None else 'no response'
        raise RunError(f'{PAUSE_SERVICE} refused to start the plant: {message}')


class Progress(ProgressLine):
    """The run's progress: simulation time reached, states received, steps per second."""

    def __init__(self, duration: float, stream=None):
        super().__init__(stream)
        self.duration = duration

    def text(self, monitor: Monitor, now: float) -> str:
        """Return the progress of ``monitor``'s states at wall time ``now``."""
        count = len(monitor.rows)
        t = monitor.rows[-1][0] if monitor.rows else 0.0
        rate = self.rate(now, count)
        return (f'progress: t = {t:.3f} s of {self.duration:g} s '
                f'({100.0 * t / self.duration:3.0f} %), {count} states, {rate:.0f} steps/s')

    def update(self, monitor: Monitor, force: bool = False) -> None:
        """Show the progress if its period has passed (or ``force``)."""
        now = self.due(force)
        if now is not None:
            self.show(self.text(monitor, now))


def _follow(monitor: Monitor, children, signals: Signals, progress: Progress, duration: float,
            rate: float) -> None:
    # The plant stops at the first tick within half a tick of the duration (its _done).
    end = duration - 0.5 / rate
    resumed_at = time.monotonic()
    while True:
        if signals.first is not None:
            raise Interrupted()
        if monitor.rows and monitor.rows[-1][0] >= end:
            return
        _check_alive(children)
        now = time.monotonic()
        silent_since = monitor.last_at if monitor.last_at is not None else resumed_at
        if now - silent_since > STALL_TIMEOUT:
            where = (f'after t = {monitor.rows[-1][0]:.6g} s' if monitor.rows
                     else 'since the start')
            raise RunError(f'no state on {STATE_TOPIC} for {STALL_TIMEOUT:g} s {where} '
                           f'(see the logs in {os.path.dirname(children[0].log_path)})')
        progress.update(monitor)
        monitor.spin_once()


# -- results ------------------------------------------------------------------------------

def contact_intervals(rows) -> List[Tuple[float, Optional[float]]]:
    """Return (start, end) of each run of states with fw != 0; end None if still in contact."""
    intervals = []
    start = None
    for row in rows:
        if row[5] != 0.0 and start is None:
            start = row[0]
        elif row[5] == 0.0 and start is not None:
            intervals.append((start, row[0]))
            start = None
    if start is not None:
        intervals.append((start, None))
    return intervals


def write_csv(path: str, rows) -> None:
    """Write ``rows`` with the header t,x1,v1,x2,v2,fw, every value exact (shortest repr)."""
    with open(path, 'w', encoding='utf-8', newline='') as stream:
        stream.write(','.join(CSV_HEADER) + '\n')
        for row in rows:
            stream.write(','.join(repr(float(value)) for value in row) + '\n')


def summary(monitor: Monitor, scenario, args) -> str:
    """Return the summary of a finished run printed by ``run``."""
    rows = monitor.rows
    lines = [
        f'scenario:       {scenario.name}',
        f'mode:           {args.mode} at {args.rate:g} Hz, duration {args.duration:g} s',
    ]
    count = f'states:         {len(rows)} received'
    if rows:
        count += f' (t = {rows[0][0]:.6g} .. {rows[-1][0]:.6g} s)'
    extras = [f'{number} {what}' for number, what in (
        (monitor.missing, 'missing'), (monitor.duplicates, 'duplicate(s) dropped'),
        (monitor.invalid, 'invalid')) if number]
    lines.append(count + (f'; {", ".join(extras)}' if extras else ''))
    if len(rows) > 1 and monitor.last_at > monitor.first_at:
        wall = monitor.last_at - monitor.first_at
        steps = (len(rows) - 1) / wall
        lines.append(f'achieved:       {steps:.0f} steps/s over {wall:.3g} s of wall time '
                     f'({(rows[-1][0] - rows[0][0]) / wall:.3g} x real time)')
    intervals = contact_intervals(rows)
    if not intervals:
        lines.append('contact:        none (fw = 0 in every state)')
    else:
        last_start, last_end = intervals[-1]
        last = (f'ongoing at the end (since t = {last_start:.6g} s)' if last_end is None
                else f'last ended at t = {last_end:.6g} s')
        lines.append(f'contact:        {len(intervals)} interval(s) with fw != 0; first at '
                     f't = {intervals[0][0]:.6g} s; {last}')
    if rows:
        t, x1, v1, x2, v2, fw = rows[-1]
        lines.append(f"final state:    t = {t:.6g} s: x1 = {x1:.6g} m, x1' = {v1:.6g} m/s, "
                     f"x2 = {x2:.6g} m, x2' = {v2:.6g} m/s, fw = {fw:.6g} N")
    return '\n'.join(lines)


def _prog(args) -> str:
    return getattr(args, 'handler_prog', None) or f'impact-sim {NAME}'


# -- the verb -----------------------------------------------------------------------------

def run(args) -> int:
    """Carry out ``impact-sim run`` (see the module docstring) and return the exit code."""
    scenario = scenario_from_args(args)
    check_domain_id()
    # Every executable before anything is written or started: a wrong environment fails here.
    for executable in EXECUTABLES:
        find_executable(executable)
    folder = _run_folder(args, scenario.name)
    params_path = _write_params(args, scenario, folder)
    processes = _processes(args, scenario, os.path.abspath(params_path))
    print(f'run folder:     {folder}', file=sys.stderr, flush=True)

    failure = None
    completed = False
    with Signals() as signals:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        context = rclpy.Context()
        try:
            rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        except Exception as error:  # rclpy's RCLError, e.g. a bad ROS environment variable
            raise CommandError(f'cannot initialize ROS: {error}') from None
        monitor = None
        children: List[Child] = []
        progress = None
        try:
            monitor = Monitor(context, args.rate)
            children = _start(processes, folder, args.verbose)
            waited = _wait_until_ready(monitor, processes, children, signals)
            _resume_plant(monitor, children, signals)
            print(f'started:        {", ".join(child.name for child in children)} ready '
                  f'after {waited:.2f} s; loop running ({args.mode}, {args.rate:g} Hz)',
                  file=sys.stderr, flush=True)
            progress = Progress(args.duration)
            _follow(monitor, children, signals, progress, args.duration, args.rate)
            completed = True
            progress.update(monitor, force=True)
        except Interrupted:
            pass
        except RunError as error:
            failure = str(error)
        finally:
            if progress is not None:
                progress.end()
            _stop(children, signals, args.verbose)
            if monitor is not None:
                monitor.destroy()
            rclpy.try_shutdown(context=context)
        # A signal during the stop after a complete run does not spoil the result.
        interrupted = None if completed else signals.first

    rows = monitor.rows
    states_path = os.path.join(folder, STATES_FILE)
    wrote = False
    if rows or (failure is None and interrupted is None):
        try:
            write_csv(states_path, rows)
            wrote = True
        except OSError as error:
            raise CommandError(f'--out {folder}: cannot write {STATES_FILE}: '
                               f'{error.strerror or error}') from None
    if failure is not None or interrupted is not None:
        kept = (f'; wrote {states_path} ({len(rows)} states, up to t = {rows[-1][0]:.6g} s)'
                if wrote else '')
        if failure is not None:
            print(f'{_prog(args)}: error: {one_line(failure)}{kept}', file=sys.stderr)
            return 1
        reached = f'at t = {rows[-1][0]:.6g} s' if rows else 'before the first state'
        print(f'{_prog(args)}: interrupted by {signal.Signals(interrupted).name} {reached}'
              f'{kept}', file=sys.stderr)
        # 130 for SIGINT, as main returns on KeyboardInterrupt; 143 for SIGTERM.
        return 128 + int(interrupted)
    print(summary(monitor, scenario, args))
    print(f'wrote:          {states_path}', flush=True)
    return _analyze_recording(children, folder, args)


def _analyze_recording(children, folder: str, args) -> int:
    """
    Analyse the recording of a complete run as ``impact-sim analyze`` does; return 0 or 1.

    The summary goes to stdout, then the files written (the log, analysis.json and
    analysis.png). Any verdict (decrease, degraded, violated) gives 0; a recorder that failed
    or a log that cannot be analysed is an error (1).
    """
    log_path = os.path.join(folder, RECORDING_FILE)
    recorder = next((child for child in children if child.name == 'recorder'), None)
    if recorder is not None and recorder.popen.returncode != 0:
        print(f'{_prog(args)}: error: recorder {recorder.exit_text()}: {recorder.last_line()} '
              f'(see {recorder.log_path})', file=sys.stderr)
        return 1
    request = argparse.Namespace(
        log=log_path, params_file=None, json=os.path.join(folder, ANALYSIS_JSON),
        plot=os.path.join(folder, ANALYSIS_PLOT), handler_prog=_prog(args))
    print(f'wrote:          {log_path}', flush=True)
    try:
        analyze_verb.run(request)
        return 0
    except CommandError as error:
        print(f'{_prog(args)}: error: analysis of {log_path}: {one_line(error)}',
              file=sys.stderr)
        return 1
