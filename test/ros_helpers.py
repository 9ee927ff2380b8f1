"""
Helpers for the tests that run the nodes as real processes and talk to them over real DDS.

Design
------
- DDS isolation: ``isolate_dds`` (called once by conftest.py, before any rclpy import) picks a
  random ``ROS_DOMAIN_ID`` for the test session and sets ``ROS_AUTOMATIC_DISCOVERY_RANGE`` to
  ``LOCALHOST`` in ``os.environ``; ``node_environment`` copies them into every subprocess.
- One ``rclpy.init()`` per session (conftest's ``ros_context`` fixture). Each test gets a
  ``Harness``: a fresh probe node in its own ``SingleThreadedExecutor``, spun only by the test
  thread inside the wait loops (``wait_until``). Nothing spins in the background, so creating
  and destroying entities is never racing an executor thread.
- Every wait is a poll of a predicate with a deadline; discovery is awaited by counting matched
  endpoints or graph entries, never by a fixed sleep. While waiting, the processes the test
  started are watched: one that exits early fails the test at once, with its log.
- Every process started by a harness is an ``impact_sim_ros.orchestration`` child, stopped
  by the harness finalizer as ``impact-sim run`` stops its own (``stop_children``: in the
  reverse start order, SIGINT, wait, SIGKILL), also when the test fails.
"""

import math
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, Set

from impact_sim_ros.orchestration.closed_loop import (
    CONTROLLER_ENDPOINTS, missing_endpoints, PLANT_ENDPOINTS)
# cpu_seconds: the tests take it from here.
from impact_sim_ros.orchestration.processes import (  # noqa: F401
    Child, cpu_seconds, find_executable, stop_children, STOP_TIMEOUT)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = 'impact_sim_ros'
# The venv is the prefix the ROS wheels and this package's ament index entry are installed to.
VENV_PREFIX = sys.prefix
DOMAIN_ID_RANGE = (1, 101)
ROS2_MISSING = ('the ROS 2 command-line tools are not on PATH (source a Jazzy installation, or '
                '../shared/ros2-tools/install.sh DIR && source DIR/env.sh)')
RESEND_AFTER = 2.0


def isolate_dds(environ=os.environ) -> int:
    """Give this test session its own DDS domain, restricted to this host; return the id."""
    domain_id = random.SystemRandom().randint(*DOMAIN_ID_RANGE)
    environ['ROS_DOMAIN_ID'] = str(domain_id)
    environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    # Deprecated in Jazzy and overriding the discovery range when set: keep it out.
    environ.pop('ROS_LOCALHOST_ONLY', None)
    environ.pop('ROS_STATIC_PEERS', None)
    environ.setdefault('AMENT_PREFIX_PATH', VENV_PREFIX)
    return domain_id


def node_environment(extra: Optional[Dict[str, str]] = None) -> Dict[str, str]:
    """Return the environment of a node process: the session's DDS isolation, explicitly."""
    env = dict(os.environ)
    for name in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
        if name not in env:
            raise RuntimeError(f'{name} is not set: conftest.py must call isolate_dds()')
    env['PYTHONUNBUFFERED'] = '1'
    env.pop('ROS_LOCALHOST_ONLY', None)
    if extra:
        env.update(extra)
    for name in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
        env[name] = os.environ[name]
    return env


def executable(name: str, prefix: Optional[str] = None) -> str:
    """Return the executable ``name`` of the package as ``ros2 run`` finds it (ament index)."""
    if prefix is None:
        return find_executable(name)
    # A given prefix (a colcon install): the same layout, without the ament index.
    path = os.path.join(prefix, 'lib', PACKAGE, name)
    if not (os.path.isfile(path) and os.access(path, os.X_OK)):
        raise FileNotFoundError(f'{path} is not an executable file (run `make venv`)')
    return path


def ros2_run(name: str, env: Optional[Dict[str, str]] = None) -> List[str]:
    """Return ``ros2 run impact_sim_ros <name>``, with ``ros2`` as found on ``env``'s PATH."""
    path = (env or os.environ).get('PATH')
    ros2 = shutil.which('ros2', path=path)
    if ros2 is None:
        raise FileNotFoundError(f'no ros2 on PATH={path}')
    return [ros2, 'run', PACKAGE, name]


def config_file(case: int) -> str:
    return os.path.join(REPO, 'config', f'case{case}.yaml')


def install_layout(workspace) -> str:
    return (workspace / 'install' / '.colcon_install_layout').read_text().strip()


def package_prefix(workspace) -> str:
    install = workspace / 'install'
    return str(install / PACKAGE) if install_layout(workspace) == 'isolated' else str(install)


# -- processes ------------------------------------------------------------------------------


class NodeProcess(Child):
    """A node started as a subprocess (``orchestration.processes.Child``), its output in a log."""

    def __init__(self, name: str, argv: Sequence[str], env: Dict[str, str], log_dir: str,
                 new_session: bool = False, cwd: Optional[str] = None):
        # A launcher such as `ros2 run` does not pass a signal on to the node it started: like
        # a terminal's Ctrl-C, the signals then go to the process group it leads.
        log_path = os.path.join(log_dir, f'{name}.log')
        # A new log: a test that clears its processes starts the same names again.
        open(log_path, 'wb').close()
        super().__init__(name, argv, log_path, env=env, own_group=False, session=new_session,
                         cwd=cwd)
        self.expected_running = True

    @property
    def argv(self) -> List[str]:
        return self.command

    @property
    def process(self) -> subprocess.Popen:
        return self.popen

    def alive(self) -> bool:
        return self.poll() is None

    def log(self, last: int = 4000) -> str:
        return self.output(last)

    def interrupt(self) -> None:
        """Send SIGINT (the node's clean shutdown) if it is still running."""
        self.expected_running = False
        super().interrupt()

    def stop(self, timeout: float = STOP_TIMEOUT, urgent=None) -> Optional[int]:
        """SIGINT (unless sent already), wait, then SIGKILL; return the exit code."""
        self.expected_running = False
        return super().stop(timeout, urgent)

    def describe(self) -> str:
        return (f'{self.name} (pid {self.pid}, exit code {self.process.poll()}): '
                f'{" ".join(self.argv)}\n--- log ---\n{self.log()}')


def thread_scheduling(pid: int) -> Dict[int, tuple]:
    """Return {thread id: (scheduling policy, nice value)} of every thread of process ``pid``."""
    found = {}
    for name in os.listdir(f'/proc/{pid}/task'):
        try:
            found[int(name)] = (os.sched_getscheduler(int(name)),
                                os.getpriority(os.PRIO_PROCESS, int(name)))
        except (ProcessLookupError, OSError):
            pass  # the thread ended meanwhile
    return found


# The probe's subscriptions hold this many messages: 20 s of a 1 kHz stream. The probe takes
# one message per spin in Python, and a loaded machine (CI beside other work) starves it for
# seconds: with the loop's own depth (1000) the reader's history then overflowed and the
# probe missed states that the lockstep loop did publish (477 of 10,001 once). DDS's own
# threads fill this history meanwhile, so the plant's writer never overwrites unacknowledged
# states.
PROBE_DEPTH = 20000


class RecordedMessage(NamedTuple):
    message: object
    arrival: float  # time.monotonic() in the test process
    received_ns: int  # DDS's reception time (system clock) [ns]: when DDS had it, not Python


class Recorder:
    """Every message of one subscription, in arrival order."""

    def __init__(self, node, message_type, topic: str, qos):
        self.messages: List[RecordedMessage] = []
        self._stamps: Set[int] = set()
        self._stamped = 0
        self.subscription = node.create_subscription(message_type, topic, self._on_message, qos)

    def _on_message(self, message, info):
        self.messages.append(RecordedMessage(message, time.monotonic(),
                                             info['received_timestamp'] or time.time_ns()))

    def __len__(self):
        return len(self.messages)

    def since(self, index: int) -> List[object]:
        return [entry.message for entry in self.messages[index:]]

    def stamps(self) -> Set[int]:
        """
        Return the header stamps [ns] of the messages so far.

        Updated from the last call on: a wait loop may poll it at every message. A predicate
        that decodes every message at each spin falls behind a 1 kHz stream, and the
        subscription's queue then drops states the test looks for.
        """
        for entry in self.messages[self._stamped:]:
            self._stamps.add(stamp_ns(entry.message))
        self._stamped = len(self.messages)
        return self._stamps

    def publisher_count(self) -> int:
        return self.subscription.get_publisher_count()


class Harness:
    """The probe node of one test, the processes it started and the wait loops."""

    def __init__(self, log_dir: str, name: str = 'probe'):
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        self.log_dir = log_dir
        suffix = random.SystemRandom().randrange(16 ** 6)
        self.node = Node(f'{name}_{suffix:06x}', start_parameter_services=False)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.processes: List[NodeProcess] = []

    # -- processes --

    def start(self, name: str, arguments: Sequence[str] = (), *, program=None,
              env: Optional[Dict[str, str]] = None, new_session: bool = False) -> NodeProcess:
        """
        Start ``program`` (default: the executable ``name`` from the ament index).

        ``program`` is a path, or the start of a command line (``ros2_run(name)``);
        ``new_session`` makes the process lead a process group, which gets the signals.
        """
        if program is None:
            program = executable(name)
        prefix = [program] if isinstance(program, str) else list(program)
        process = NodeProcess(f'{name}-{len(self.processes)}', [*prefix, *arguments],
                              env if env is not None else node_environment(), self.log_dir,
                              new_session)
        self.processes.append(process)
        return process

    def check_processes(self) -> None:
        for process in self.processes:
            if process.expected_running and not process.alive():
                raise AssertionError(f'a node exited unexpectedly: {process.describe()}')

    def stop_all(self) -> Dict[str, Optional[int]]:
        """Stop every process as a run stops its own (``stop_children``); return the codes."""
        return stop_children(self.processes, timeout=STOP_TIMEOUT)

    def close(self) -> None:
        try:
            self.stop_all()
        finally:
            self.executor.remove_node(self.node)
            self.node.destroy_node()
            self.executor.shutdown()

    def run(self, argv: Sequence[str], env: Dict[str, str], timeout: float = 60.0):
        """
        Run a command to its end while the probe spins; return a ``CompletedProcess``.

        A command of the ROS 2 tools takes seconds, far longer than the probe's queues hold at
        the loop's rate: the probe must go on taking its messages meanwhile.
        """
        return self.run_together([argv], env, timeout)[0]

    def run_together(self, commands: Sequence[Sequence[str]], env: Dict[str, str],
                     timeout: float = 60.0) -> list:
        """Run ``commands`` at the same time, as ``run`` does; return their results in order."""
        started = []
        for argv in commands:
            name = f'command-{len(self.processes)}-{len(started)}'
            paths = [os.path.join(self.log_dir, f'{name}.{kind}') for kind in ('out', 'err')]
            with open(paths[0], 'wb') as out, open(paths[1], 'wb') as err:
                started.append((list(argv), paths, subprocess.Popen(
                    list(argv), env=env, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                    start_new_session=True)))
        try:
            self.wait_until(lambda: all(process.poll() is not None for _, _, process in started),
                            timeout, f'{len(started)} command(s) to finish: {commands}')
        finally:
            for _, _, process in started:
                if process.poll() is None:
                    os.killpg(process.pid, signal.SIGKILL)
                    process.wait()
        results = []
        for argv, paths, process in started:
            out, err = (open(path, encoding='utf-8', errors='replace').read() for path in paths)
            results.append(subprocess.CompletedProcess(argv, process.returncode, out, err))
        return results

    def logs(self) -> str:
        return '\n'.join(process.describe() for process in self.processes)

    # -- waiting --

    def spin_for(self, seconds: float) -> None:
        """Process callbacks for ``seconds`` (to observe that something does NOT happen)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.02, max(0.0, end - time.monotonic())))

    def wait_until(self, predicate: Callable[[], object], timeout: float, what):
        """
        Spin until ``predicate()`` is truthy and return its value; fail after ``timeout``.

        ``what`` names what is awaited: a string, or a callable returning one when it fails.
        """
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value:
                return value
            self.check_processes()
            if time.monotonic() > deadline:
                what = what() if callable(what) else what
                raise AssertionError(f'timed out after {timeout:g} s waiting for {what}\n'
                                     + self.logs())
            self.executor.spin_once(timeout_sec=0.02)

    def wait_for_graph(self, topic: str, *, publishers: int = 0, subscribers: int = 0,
                       timeout: float = 20.0) -> None:
        """Wait until the graph shows at least that many publishers and subscribers."""
        self.wait_until(
            lambda: (self.node.count_publishers(topic) >= publishers
                     and self.node.count_subscribers(topic) >= subscribers),
            timeout, f'{publishers} publisher(s) and {subscribers} subscriber(s) on {topic}')

    def wait_until_loop_ready(self, endpoints, matched=(), timeout: float = 20.0) -> None:
        """Wait until the closed loop's readiness rule (``missing_endpoints``) misses nothing."""
        missing = ['the first look at the graph']

        def ready():
            missing[:] = missing_endpoints(self.node, endpoints, matched)
            return not missing
        self.wait_until(ready, timeout, lambda: 'the closed loop ready: ' + ', '.join(missing))

    def wait_future(self, future, timeout: float, what: str):
        self.wait_until(future.done, timeout, what)
        return future.result()

    # -- entities --

    def record(self, message_type, topic: str, qos=None) -> Recorder:
        if qos is None:
            from impact_sim_ros.contract import QosSpec
            from impact_sim_ros.ros.messages import qos_profile
            qos = qos_profile(QosSpec(depth=PROBE_DEPTH))
        return Recorder(self.node, message_type, topic, qos)

    def call(self, service_type, name: str, request, timeout: float = 10.0,
             idempotent: bool = True):
        """
        Call a service: wait for the server (polling the graph), then for the response.

        A request that got no response in ``RESEND_AFTER`` s is sent again if ``idempotent``:
        a server may drop a response when its writer has not matched the client's reader yet.
        """
        client = self.node.create_client(service_type, name)
        try:
            self.wait_until(client.service_is_ready, timeout, f'the service {name}')
            deadline = time.monotonic() + timeout
            futures = [client.call_async(request)]
            sent_at = time.monotonic()
            while True:
                done = [future for future in futures if future.done()]
                if done:
                    return done[0].result()
                self.check_processes()
                now = time.monotonic()
                if now > deadline:
                    raise AssertionError(f'no response from {name} in {timeout:g} s\n'
                                         + self.logs())
                if idempotent and now - sent_at > RESEND_AFTER:
                    futures.append(client.call_async(request))
                    sent_at = now
                self.executor.spin_once(timeout_sec=0.02)
        finally:
            self.node.destroy_client(client)

    def parameter_client(self, remote: str, timeout: float = 10.0):
        from rclpy.parameter_client import AsyncParameterClient
        client = AsyncParameterClient(self.node, remote)
        self.wait_until(client.services_are_ready, timeout, f'the parameter services of {remote}')
        return client

    def set_parameter(self, client, name: str, value, type_=None, timeout: float = 10.0):
        """Set one parameter through the node's set_parameters service; return the result."""
        from rclpy.parameter import Parameter
        parameter = Parameter(name, value=value) if type_ is None else Parameter(
            name, type_, value)
        response = self.wait_future(client.set_parameters([parameter]), timeout,
                                    f'set_parameters {name} on {client.remote_node_name}')
        assert len(response.results) == 1
        return response.results[0]

    def get_parameter(self, client, name: str, timeout: float = 10.0):
        from rclpy.parameter import parameter_value_to_python
        response = self.wait_future(client.get_parameters([name]), timeout,
                                    f'get_parameters {name} on {client.remote_node_name}')
        assert len(response.values) == 1
        return parameter_value_to_python(response.values[0])

    def get_parameters(self, client, names: Sequence[str], timeout: float = 10.0):
        """Read parameters in one get_parameters call; return {name: (type, value)}."""
        from rclpy.parameter import Parameter, parameter_value_to_python
        response = self.wait_future(client.get_parameters(list(names)), timeout,
                                    f'get_parameters on {client.remote_node_name}')
        assert len(response.values) == len(names)
        return {name: (Parameter.Type(value.type), parameter_value_to_python(value))
                for name, value in zip(names, response.values)}

    def set_parameters(self, client, parameters, atomic: bool = False,
                       timeout: float = 10.0) -> list:
        """
        Send ``parameters`` (rclpy Parameters) in one set_parameters call; return the results.

        ``atomic`` uses set_parameters_atomically instead: one result for all of them.
        """
        method = client.set_parameters_atomically if atomic else client.set_parameters
        response = self.wait_future(method(list(parameters)), timeout,
                                    f'set_parameters on {client.remote_node_name}')
        results = [response.result] if atomic else list(response.results)
        assert len(results) == (1 if atomic else len(parameters))
        return results


# -- the state and command streams ---------------------------------------------------------


def stamp_ns(message) -> int:
    from impact_sim_ros.ros.messages import ns_from_stamp
    return ns_from_stamp(message.header.stamp)


def state_sample(message):
    """Return the ``ros.messages.PlantSample`` of a state message, unchecked."""
    from impact_sim_ros.ros.messages import PlantSample
    return PlantSample(stamp_ns(message), message.position[0], message.velocity[0],
                       message.position[1], message.velocity[1], message.effort[1])


def states_of(recorder: Recorder, start: int = 0) -> list:
    return [state_sample(message) for message in recorder.since(start)]


def commands_of(recorder: Recorder, start: int = 0):
    """Return (stamp_ns, force, message) of each recorded command."""
    return [(stamp_ns(message), message.wrench.force.x, message)
            for message in recorder.since(start)]


def last_stamp(recorder: Recorder) -> Optional[int]:
    return stamp_ns(recorder.messages[-1].message) if recorder.messages else None


def tick_ns(tick: int, rate_hz: float = 1000.0) -> int:
    from impact_sim_ros.model.plant import tick_stamp_ns
    return tick_stamp_ns(tick, rate_hz)


def diagnostics_of(recorder: Recorder, status_name: str, start: int = 0):
    """Return (level, message, values dict) of each status named ``status_name``."""
    result = []
    for message in recorder.since(start):
        for status in message.status:
            if status.name == status_name:
                level = status.level if isinstance(status.level, int) else ord(status.level)
                result.append((level, status.message,
                               {item.key: item.value for item in status.values}))
    return result


def loop_closed(level: int, message: str, values: Dict[str, str]) -> bool:
    """
    Return whether a realtime plant status says the loop runs on the controller's commands.

    Not paused, not silent, and some ticks of the report's window held a fresh command; the
    level may be WARN on a loaded machine, where some commands come too late.
    """
    return (values.get('paused') == 'False' and 'no command for' not in message
            and level != 2 and int(values.get('window_fresh_ticks', 0)) > 0)


# -- closed loop ----------------------------------------------------------------------------


class ClosedLoop(NamedTuple):
    states: Recorder
    commands: Recorder
    plant: NodeProcess
    controller: NodeProcess


def start_closed_loop(harness: Harness, params_file: str, *, mode: str = 'lockstep',
                      rate_hz: float = 1000.0, duration: float = 0.0,
                      plant_arguments: Sequence[str] = (),
                      controller_arguments: Sequence[str] = (),
                      prefix: Optional[str] = None, env: Optional[Dict[str, str]] = None,
                      timeout: float = 20.0,
                      programs: Optional[Dict[str, object]] = None, new_session: bool = False,
                      ready: Optional[Callable[[], object]] = None,
                      argv: Optional[Dict[str, Sequence[str]]] = None) -> ClosedLoop:
    """
    Start the plant and the controller and let the loop run once everything is discovered.

    The probe records /plant/state and /controller/command from before the first state: the
    plant starts paused and with ``min_subscribers`` 2 (the controller and the probe); the
    probe resumes it by ``~/pause`` once the loop is ready by the rule of ``impact-sim run``
    (``missing_endpoints``: every endpoint of the plant and the controller by node name, the
    probe's subscriptions matched), the controller has answered a service call and ``ready()``
    (if given: another node ready) is true. ``programs`` and ``new_session`` are
    ``Harness.start``'s, per node. ``argv`` replaces a node's arguments (params file and
    settings) as a whole: they must still start the plant paused and waiting for 2
    subscribers.
    """
    from geometry_msgs.msg import WrenchStamped
    from impact_sim_ros.contract import COMMAND_TOPIC, STATE_TOPIC
    from rcl_interfaces.srv import GetParameters
    from sensor_msgs.msg import JointState
    from std_srvs.srv import SetBool

    states = harness.record(JointState, STATE_TOPIC)
    commands = harness.record(WrenchStamped, COMMAND_TOPIC)
    programs = programs or {name: executable(name, prefix) if prefix else None
                            for name in ('plant', 'controller')}
    arguments = {
        'controller': ['--ros-args', '--params-file', params_file, *controller_arguments],
        'plant': ['--ros-args', '--params-file', params_file, '-p', f'mode:={mode}',
                  '-p', f'rate_hz:={float(rate_hz)!r}', '-p', f'duration:={float(duration)!r}',
                  '-p', 'min_subscribers:=2', '-p', 'start_paused:=true', *plant_arguments],
        **(argv or {})}
    controller = harness.start('controller', arguments['controller'],
                               program=programs['controller'], env=env,
                               new_session=new_session)
    plant = harness.start('plant', arguments['plant'], program=programs['plant'], env=env,
                          new_session=new_session)
    # The rule impact-sim run waits by: the nodes' endpoints by name, the probe's matched.
    harness.wait_until_loop_ready((*PLANT_ENDPOINTS, *CONTROLLER_ENDPOINTS), [
        (f'the probe matched to the plant on {STATE_TOPIC}', states.subscription),
        (f'the probe matched to the controller on {COMMAND_TOPIC}', commands.subscription)],
        timeout)
    # The probe matching the controller's command writer does not mean that writer matched the
    # probe's reader yet (a command sent before would be lost to the probe). A response from the
    # controller does: its response writer matched a reader the probe created after the command
    # reader, and a participant processes another's endpoints in creation order (reliable,
    # ordered discovery data).
    harness.call(GetParameters, '/controller/get_parameters', GetParameters.Request(names=['Kp']),
                 timeout)
    if ready is not None:
        harness.wait_until(ready, timeout, 'the other nodes of the run ready')
    response = harness.call(SetBool, '/plant/pause', SetBool.Request(data=False), timeout)
    assert response.success, response.message
    return ClosedLoop(states, commands, plant, controller)


def run_lockstep(harness: Harness, params_file: str, duration: float, rate_hz: float = 1000.0,
                 timeout: float = 30.0, **kwargs) -> ClosedLoop:
    """Run a lockstep closed loop until the plant published the state at ``duration``."""
    loop = start_closed_loop(harness, params_file, mode='lockstep', rate_hz=rate_hz,
                             duration=duration, **kwargs)
    final = tick_ns(int(round(duration * rate_hz)), rate_hz)
    harness.wait_until(lambda: (last_stamp(loop.states) or -1) >= final, timeout,
                       f'the state stamped {final} ns')
    # The controller's answer to the last state (ignored by the finished plant), if it comes.
    harness.wait_until(lambda: (last_stamp(loop.commands) or -1) >= final - tick_ns(1, rate_hz),
                       timeout, 'the command answering the last state but one')
    return loop


def offline_simulation(params_file: str, duration: float, rate_hz: float = 1000.0,
                       delay: int = 0):
    """Return the offline sampled simulation (of ``delay`` ticks) a lockstep loop reproduces."""
    from impact_sim_ros.model.scenario import load_scenario
    from impact_sim_ros.model.simulation import simulate
    return simulate(load_scenario(params_file), duration, control='sampled',
                    sample_rate=rate_hz, output_rate=rate_hz, delay=delay)


def check_lockstep_run(loop: ClosedLoop, params_file: str, duration: float,
                       rate_hz: float = 1000.0, tolerance: float = 0.0, delay: int = 0) -> list:
    """
    Check a finished lockstep run (plant ``delay_ticks`` = ``delay``) against ``simulate``.

    Every state 0..N appears exactly once and in order, each matches the offline sampled
    simulation of that delay within ``tolerance`` in x1, v1, x2, v2 (default 0: on one
    machine, bit for bit), every command equals the control law (3) of the state it answers,
    and the force the simulation held over tick k is the command answering state k - d (0
    while k < d). Return the states.
    """
    from impact_sim_ros.model.control import control_force
    from impact_sim_ros.model.loop import held_force
    from impact_sim_ros.model.scenario import load_scenario

    scenario = load_scenario(params_file)
    states = states_of(loop.states)
    ticks = int(round(duration * rate_hz))
    expected = [tick_ns(k, rate_hz) for k in range(ticks + 1)]
    stamps = [state.stamp_ns for state in states]
    assert stamps == expected, _stamp_report(stamps, expected)

    sim = offline_simulation(params_file, duration, rate_hz, delay)
    assert len(sim.t) == ticks + 1
    worst = 0.0
    for k, state in enumerate(states):
        reference = (sim.x1[k], sim.v1[k], sim.x2[k], sim.v2[k], sim.fw[k])
        error = max(abs(a - b) for a, b in zip((*state.x, state.fw), reference))
        worst = max(worst, error)
        assert error <= tolerance, (
            f'state {k} ({k / rate_hz:g} s) differs from the offline simulation by {error:g}: '
            f'{state.x} vs {reference}')
        assert all(math.isfinite(value) for value in state)

    by_stamp = {state.stamp_ns: state for state in states}
    commands = commands_of(loop.commands)
    answered = {}
    for stamp, force, _ in commands:
        assert stamp in by_stamp, f'a command stamped {stamp} ns answers no state'
        state = by_stamp[stamp]
        law = control_force(state.x1, state.v1, state.fw, scenario.gains)
        # The controller evaluates the same law on the same doubles.
        assert force == law, f'command stamped {stamp} ns: f = {force!r}, the law gives {law!r}'

        answered.setdefault(stamp, force)
    missing = [stamp for stamp in expected[:-1] if stamp not in answered]
    assert not missing, f'no command recorded for {len(missing)} states, first {missing[:5]}'
    laws = [answered[stamp] for stamp in expected[:-1]]
    for k in range(ticks):
        held = held_force(laws, k, delay)
        assert abs(held - sim.f[k]) <= tolerance * (1.0 + abs(sim.f[k])), (
            f'tick {k}: the command held {held!r} vs the force held offline {sim.f[k]!r}')
    return states


def _stamp_report(stamps: List[int], expected: List[int]) -> str:
    seen = set()
    duplicates = sorted({stamp for stamp in stamps if stamp in seen or seen.add(stamp)})
    missing = sorted(set(expected) - set(stamps))
    extra = sorted(set(stamps) - set(expected))
    return (f'{len(stamps)} states, {len(expected)} expected; duplicates {duplicates[:10]}, '
            f'missing {missing[:10]}, unexpected {extra[:10]}')
