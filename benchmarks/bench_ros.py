"""
ROS benchmark: the closed loop as real processes over DDS, against a bare rclpy ping-pong.

``run()`` returns figures named ``ros.*`` (targets in ``run_all.py``), all from one run:

- ``ros.pingpong_*``: the baseline, ``pingpong.py``: two processes exchanging the loop's two
  message types (JointState out, WrenchStamped back) with the loop's QoS, one at a time:
  round trips per second and their latency (p50, p99, max). It runs for
  ``PINGPONG_DURATION`` s before the first lockstep run and after each one; each lockstep run
  is compared with the two runs around it (``ros.lockstep.*.pingpong_round_trips_per_s``),
  ``ros.pingpong_*`` are the two around the headline one, and
  ``ros.pingpong_runs_max_over_min`` tells how much the load drifted.
- ``ros.lockstep_*``: the plant and the controller executables in lockstep at 1 kHz (case 3,
  ``LOCKSTEP_DURATION`` s of simulation time, started paused and resumed by ``/plant/pause``);
  steps per second from the plant's cumulative diagnostics (``ticks`` - 1 steps in
  ``run_wall_time_s``, from the first advanced tick to the last), read once it reports
  ``finished``. The only ``/plant/state`` subscriber is the controller; this process watches
  ``/diagnostics`` (1 Hz). Once per ``use_sim_time`` setting of the two nodes
  (``ros.lockstep.sim_time_<off|controller|plant|both>.*``): with it the node subscribes to
  ``/clock``, which the plant publishes every tick; ``both`` is what ``impact-sim run`` starts.
  ``ros.lockstep_steps_per_s`` and ``ros.lockstep_vs_pingpong`` are those of ``off``, the
  nodes' defaults. The CPU time of the processes per step (``*cpu_us_per_step``, from
  /proc) against that of the ping-pong per round trip (``*cpu_vs_pingpong``) says the same
  with less dependence on what else the machine runs.
- ``ros.realtime_<1|5>khz.*``: the plant in realtime at 1 and 5 kHz with the controller for
  ``REALTIME_DURATION`` s; this process subscribes to ``/plant/state`` (raw, reading only the
  stamps, taking every waiting message per executor pass) and counts the states and the gaps
  between their stamps (lost ticks); the timer periods over the whole run (p50, p99, max),
  late ticks and stale commands come from the plant's cumulative diagnostics; the CPU share
  of each process (plant, controller, this one) tells how busy the machine was.

Every process runs in a ROS domain of its own (a random ``ROS_DOMAIN_ID``,
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``), discovery is awaited by the closed loop's rule
(``missing_endpoints``, as ``impact-sim run``) and service responses, and every child process
is stopped at the end of its part (SIGINT, then SIGKILL), also on an error. Run alone with
``.venv/bin/python benchmarks/run_all.py --only ros``; it takes about two and a half minutes.
"""

import contextlib
import json
import os
import random
import struct
import sys
import tempfile
import time
from typing import Callable, Dict, List, Optional, Sequence

from impact_sim_ros.contract import DIAGNOSTICS_TOPIC, PAUSE_SERVICE, STATE_TOPIC
from impact_sim_ros.errors import CommandError
from impact_sim_ros.orchestration.closed_loop import (
    CONTROLLER_ENDPOINTS, missing_endpoints, PLANT_ENDPOINTS)
from impact_sim_ros.orchestration.processes import (
    Child, cpu_seconds, find_executable, stop_children)

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
PACKAGE = 'impact_sim_ros'
CASE_FILE = os.path.join(ROOT, 'config', 'case3.yaml')
PINGPONG = os.path.join(HERE, 'pingpong.py')
PINGPONG_DURATION = 5.0  # each of the ping-pong runs
PINGPONG_WARMUP = 1.0
LOCKSTEP_RATE = 1000.0
LOCKSTEP_DURATION = 10.0  # simulation time [s]
# name: (plant use_sim_time, controller use_sim_time); the first is the headline figure.
LOCKSTEP_SIM_TIME = {
    'off': (False, False),
    'controller': (False, True),
    'plant': (True, False),
    'both': (True, True),
}
# Realtime parts: name -> (rate [Hz], realtime_priority of the plant and the controller).
REALTIME_PARTS = {'1khz': (1000.0, 0), '1khz_fifo': (1000.0, 80), '5khz': (5000.0, 0)}
REALTIME_DURATION = 30.0
DOMAIN_ID_RANGE = (1, 101)
READY_TIMEOUT = 30.0
STOP_TIMEOUT = 5.0
SPIN_PERIOD = 0.02
PLANT_STATUS = 'plant: loop'
DIAGNOSTICS_PERIOD = 1.0  # the plant's
# This process's receive queue for /plant/state: 2 s at 5 kHz, should it stall.
STATE_QUEUE_DEPTH = 10000
# A serialized message: a 4-byte CDR encapsulation header (0x00 0x01: little endian), then
# std_msgs/Header, whose stamp (int32 sec, uint32 nanosec) comes first.
CDR_LITTLE_ENDIAN = b'\x00\x01'
STAMP = struct.Struct('<iI')


class BenchError(RuntimeError):
    """A part of the benchmark failed: a process died, a wait timed out."""


# -- environment and processes ---------------------------------------------------------------

@contextlib.contextmanager
def isolated_dds():
    """
    Give this process and its children a DDS domain of their own, restricted to this host.

    Sets a random ``ROS_DOMAIN_ID`` and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (and
    ``AMENT_PREFIX_PATH`` to the venv if unset) in ``os.environ`` and restores it afterwards.
    """
    saved = dict(os.environ)
    domain_id = random.SystemRandom().randint(*DOMAIN_ID_RANGE)
    os.environ['ROS_DOMAIN_ID'] = str(domain_id)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    # Deprecated in Jazzy and overriding the discovery range when set: keep them out.
    os.environ.pop('ROS_LOCALHOST_ONLY', None)
    os.environ.pop('ROS_STATIC_PEERS', None)
    os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    try:
        yield domain_id
    finally:
        os.environ.clear()
        os.environ.update(saved)


def executable(name: str) -> str:
    """Return the executable ``name`` of the package, found as ``ros2 run`` finds it."""
    try:
        return find_executable(name)
    except CommandError as error:
        raise BenchError(f'{error} (run `make venv`)') from None


class Children:
    """
    The processes of one part of the benchmark, each logging to a file of its own.

    Each is an ``impact_sim_ros.orchestration.processes.Child``.

    A context manager: on leaving, every process still running is stopped as ``impact-sim
    run`` stops its own (``stop_children``: reverse start order, SIGINT, ``STOP_TIMEOUT`` s,
    SIGKILL).
    """

    def __init__(self, log_dir: str, label: str):
        self.log_dir = log_dir
        self.label = label
        self.processes: List[Child] = []
        self.finished_ok: set = set()

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.stop_all()
        return False

    def log_path(self, name: str) -> str:
        return os.path.join(self.log_dir, f'{self.label}-{name}.log')

    def start(self, name: str, argv: Sequence[str]) -> Child:
        process = Child(name, argv, self.log_path(name))
        self.processes.append(process)
        return process

    def log(self, name: str, last: Optional[int] = 3000) -> str:
        """Return the last ``last`` characters of a process's output (all of it if None)."""
        return next(process for process in self.processes if process.name == name).output(last)

    def describe(self) -> str:
        return '\n'.join(f'--- {process.name} (exit code {process.poll()}) ---\n'
                         f'{process.output(3000)}' for process in self.processes)

    def check(self) -> None:
        """Raise ``BenchError`` if a process exited that should still run."""
        for process in self.processes:
            if process.name not in self.finished_ok and process.poll() is not None:
                raise BenchError(f'{self.label}: {process.name} exited early\n'
                                 f'{self.describe()}')

    def stop_all(self) -> None:
        stop_children(self.processes, timeout=STOP_TIMEOUT)


# -- this process's node --------------------------------------------------------------------

class Probe:
    """This process's node for one part: its subscriptions, the pause client and the waits."""

    def __init__(self, context, children: Children):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        self.children = children
        suffix = random.SystemRandom().randrange(16 ** 6)
        self.node = Node(f'bench_ros_{suffix:06x}', context=context,
                         start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.plant_diagnostics: List[tuple] = []  # (arrival, values)
        self.diagnostics = self.node.create_subscription(
            DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, 10)
        self.pause_client = None

    def close(self) -> None:
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown(timeout_sec=0.0)

    def _on_diagnostics(self, message) -> None:
        now = time.monotonic()
        for status in message.status:
            if status.name == PLANT_STATUS:
                values = {item.key: item.value for item in status.values}
                self.plant_diagnostics.append((now, values))

    def create_pause_client(self) -> None:
        from std_srvs.srv import SetBool
        self.pause_client = self.node.create_client(SetBool, PAUSE_SERVICE)

    def wait_until(self, predicate: Callable[[], object], timeout: float, what: str):
        """Spin until ``predicate()`` is truthy and return it; raise after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value:
                return value
            self.children.check()
            if time.monotonic() > deadline:
                raise BenchError(f'{self.children.label}: timed out after {timeout:g} s '
                                 f'waiting for {what}\n{self.children.describe()}')
            self.executor.spin_once(timeout_sec=SPIN_PERIOD)

    def wait_until_loop_ready(self, matched=()) -> None:
        """Wait until the plant and the controller are ready by ``impact-sim run``'s rule."""
        endpoints = (*PLANT_ENDPOINTS, *CONTROLLER_ENDPOINTS)
        services = [(PAUSE_SERVICE, self.pause_client)]
        matched = [(f'this node matched on {DIAGNOSTICS_TOPIC}', self.diagnostics), *matched]
        self.wait_until(lambda: not missing_endpoints(self.node, endpoints, matched, services),
                        READY_TIMEOUT, 'the closed loop ready (missing_endpoints)')

    def set_paused(self, paused: bool) -> None:
        """Call ``/plant/pause``; a response also shows the plant matched this node's readers."""
        from std_srvs.srv import SetBool
        self.wait_until(self.pause_client.service_is_ready, READY_TIMEOUT, PAUSE_SERVICE)
        # Pausing is idempotent: re-send when a response is lost (Fast DDS drops the reply of
        # a service whose response writer has not matched this client's reader yet).
        deadline = time.monotonic() + READY_TIMEOUT
        response = None
        while response is None:
            future = self.pause_client.call_async(SetBool.Request(data=paused))
            attempt_end = min(deadline, time.monotonic() + 2.0)
            while not future.done() and time.monotonic() < attempt_end:
                self.executor.spin_once(timeout_sec=SPIN_PERIOD)
            if future.done():
                response = future.result()
            elif time.monotonic() >= deadline:
                raise BenchError(f'{self.children.label}: no response of {PAUSE_SERVICE} '
                                 f'in {READY_TIMEOUT:g} s')
        if not response.success:
            raise BenchError(f'{PAUSE_SERVICE} {paused}: {response.message}')

    def check_state_subscribers(self, expected: int) -> None:
        """Raise if ``/plant/state`` has another subscriber count than ``expected``."""
        found = self.node.get_subscriptions_info_by_topic(STATE_TOPIC)
        if len(found) != expected:
            names = ', '.join(f'{info.node_namespace}/{info.node_name}' for info in found)
            raise BenchError(f'{len(found)} subscriber(s) on {STATE_TOPIC} ({names}), '
                             f'expected {expected}')

    def plant_values_after(self, moment: float, timeout: float, what: str,
                           condition: Callable[[dict], bool] = lambda values: True) -> dict:
        """Wait for a plant diagnostics report received after ``moment`` meeting ``condition``."""
        def found():
            for arrival, values in reversed(self.plant_diagnostics):
                if arrival < moment:
                    return None
                if condition(values):
                    return values
            return None
        return self.wait_until(found, timeout, what)


def _boolean(value: bool) -> str:
    return 'true' if value else 'false'


def _plant_argv(mode: str, rate: float, duration: float, use_sim_time: bool,
                priority: int = 0) -> List[str]:
    return [executable('plant'), '--ros-args', '--params-file', CASE_FILE,
            '-p', f'mode:={mode}', '-p', f'rate_hz:={float(rate)!r}',
            '-p', f'duration:={float(duration)!r}', '-p', 'start_paused:=true',
            '-p', 'min_subscribers:=1', '-p', f'use_sim_time:={_boolean(use_sim_time)}',
            '-p', f'realtime_priority:={priority}']


def _controller_argv(use_sim_time: bool, priority: int = 0) -> List[str]:
    return [executable('controller'), '--ros-args', '--params-file', CASE_FILE,
            '-p', f'use_sim_time:={_boolean(use_sim_time)}',
            '-p', f'realtime_priority:={priority}']


# -- the parts ------------------------------------------------------------------------------

def pingpong(log_dir: str, label: str) -> dict:
    """Run the ping-pong baseline once; return what ``pingpong.py ping`` reports."""
    with Children(log_dir, label) as children:
        pong = children.start('pong', [sys.executable, PINGPONG, 'pong'])
        ping = children.start('ping', [sys.executable, PINGPONG, 'ping',
                                       '--duration', repr(PINGPONG_DURATION),
                                       '--warmup', repr(PINGPONG_WARMUP),
                                       '--pong-pid', str(pong.pid)])
        children.finished_ok.add('ping')
        deadline = time.monotonic() + PINGPONG_DURATION + PINGPONG_WARMUP + 2 * READY_TIMEOUT
        while ping.poll() is None:
            children.check()
            if time.monotonic() > deadline:
                raise BenchError(f'pingpong: ping did not finish\n{children.describe()}')
            time.sleep(0.1)
        lines = [line for line in children.log('ping', None).splitlines()
                 if line.startswith('{')]
        if ping.poll() != 0 or not lines:
            raise BenchError(f'{label}: ping failed\n{children.describe()}')
    return json.loads(lines[-1])


def _pingpong_figures(runs: Sequence[dict], prefix: str) -> Dict[str, float]:
    """Return the round trips per second and the latency quantiles of ``runs`` together."""
    latencies = sorted(value for run in runs for value in run['latencies_us'])
    count = len(latencies)

    def quantile(q):
        return latencies[min(count - 1, int(q * count))] * 1e-3

    cpu = sum(run['ping_cpu_s'] + run['pong_cpu_s'] for run in runs)
    return {
        prefix + 'round_trips_per_s': count / sum(run['elapsed_s'] for run in runs),
        prefix + 'cpu_us_per_round_trip': cpu / count * 1e6,
        prefix + 'round_trips': count,
        prefix + 'latency_p50_ms': quantile(0.5),
        prefix + 'latency_p99_ms': quantile(0.99),
        prefix + 'latency_max_ms': latencies[-1] * 1e-3,
    }


def lockstep(context, log_dir: str, name: str, plant_sim_time: bool,
             controller_sim_time: bool) -> Dict[str, float]:
    """Run one lockstep loop to its duration; return its steps/s, wall and CPU time."""
    label = f'lockstep-{name}'
    with Children(log_dir, label) as children:
        probe = Probe(context, children)
        try:
            probe.create_pause_client()
            controller = children.start('controller', _controller_argv(controller_sim_time))
            plant = children.start('plant', _plant_argv(
                'lockstep', LOCKSTEP_RATE, LOCKSTEP_DURATION, plant_sim_time))
            probe.wait_until_loop_ready()
            probe.set_paused(True)
            probe.check_state_subscribers(1)
            cpu_before = [cpu_seconds(process.pid) for process in (plant, controller)]
            probe.set_paused(False)
            resumed = time.monotonic()
            timeout = READY_TIMEOUT + LOCKSTEP_DURATION * LOCKSTEP_RATE / 200.0
            values = probe.plant_values_after(
                resumed, timeout, 'the plant reporting finished',
                lambda values: values.get('finished') == 'True')
            # From the resume to the report: includes up to a second of the finished plant
            # idling (its 50 Hz watchdog, about 0.1 % of the run's CPU time).
            cpu = [cpu_seconds(process.pid) - before
                   for process, before in zip((plant, controller), cpu_before)]
            probe.check_state_subscribers(1)
        finally:
            probe.close()
    ticks = int(values['ticks'])
    wall = float(values['run_wall_time_s'])
    expected = int(round(LOCKSTEP_DURATION * LOCKSTEP_RATE))
    if ticks != expected or wall <= 0.0:
        raise BenchError(f'{label}: {ticks} ticks in {wall} s, expected {expected} ticks')
    key = f'ros.lockstep.sim_time_{name}.'
    return {key + 'steps_per_s': (ticks - 1) / wall, key + 'run_wall_time_s': wall,
            key + 'plant_cpu_us_per_step': cpu[0] / ticks * 1e6,
            key + 'controller_cpu_us_per_step': cpu[1] / ticks * 1e6,
            key + 'cpu_us_per_step': sum(cpu) / ticks * 1e6}


class StateStream:
    """The stamps of the states received (serialized), their count, gaps and arrivals."""

    def __init__(self, rate: float):
        self.period_ns = 1e9 / rate
        self.count = 0
        self.last_ns: Optional[int] = None
        self.lost = 0
        self.gaps = 0
        self.out_of_order = 0
        self.first_at: Optional[float] = None
        self.last_at: Optional[float] = None
        self.subscription = None

    def on_message(self, data: bytes) -> None:
        """Take this message and every other one waiting (one executor pass for all)."""
        self._add(data)
        handle = self.subscription.handle
        with handle:
            while True:
                taken = handle.take_message(self.subscription.msg_type, True)
                if taken is None:
                    return
                self._add(taken[0])

    def _add(self, data: bytes) -> None:
        now = time.monotonic()
        if data[:2] != CDR_LITTLE_ENDIAN:
            raise BenchError(f'unexpected CDR encapsulation {data[:4]!r}')
        sec, nanosec = STAMP.unpack_from(data, 4)
        stamp = sec * 1_000_000_000 + nanosec
        if self.last_ns is None:
            self.first_at = now
        elif stamp <= self.last_ns:
            self.out_of_order += 1
            return
        else:
            missing = round((stamp - self.last_ns) / self.period_ns) - 1
            if missing > 0:
                self.lost += missing
                self.gaps += 1
        self.last_ns = stamp
        self.last_at = now
        self.count += 1


def realtime(context, log_dir: str, name: str, rate: float, priority: int) -> Dict[str, float]:
    """Run the realtime loop for ``REALTIME_DURATION`` s; return its figures."""
    from rclpy.qos import QoSProfile
    from sensor_msgs.msg import JointState

    from impact_sim_ros.ros.messages import LOOP_QOS
    label = f'realtime-{name}'
    stream = StateStream(rate)
    qos = QoSProfile(history=LOOP_QOS.history, depth=STATE_QUEUE_DEPTH,
                     reliability=LOOP_QOS.reliability, durability=LOOP_QOS.durability)
    with Children(log_dir, label) as children:
        probe = Probe(context, children)
        try:
            # Before the pause client: the plant answering the client has matched this reader.
            states = probe.node.create_subscription(JointState, STATE_TOPIC, stream.on_message,
                                                    qos, raw=True)
            stream.subscription = states
            probe.create_pause_client()
            controller = children.start('controller', _controller_argv(False, priority))
            plant = children.start('plant', _plant_argv('realtime', rate, 0.0, False, priority))
            probe.wait_until_loop_ready(
                [(f'this node matched to the plant on {STATE_TOPIC}', states)])
            probe.set_paused(True)
            probe.check_state_subscribers(2)
            processes = (plant, controller)
            cpu_before = [cpu_seconds(process.pid) for process in processes]
            cpu_before.append(time.process_time())
            probe.set_paused(False)
            start = time.monotonic()
            end = start + REALTIME_DURATION
            while time.monotonic() < end:
                children.check()
                probe.executor.spin_once(timeout_sec=SPIN_PERIOD)
            cpu = [cpu_seconds(process.pid) for process in processes] + [time.process_time()]
            elapsed = time.monotonic() - start
            shares = [(after - before) / elapsed for after, before in zip(cpu, cpu_before)]
            values = probe.plant_values_after(end, 3.0 * DIAGNOSTICS_PERIOD,
                                              'the plant diagnostics at the end')
        finally:
            probe.close()
    ticks = int(values['ticks'])
    wall = float(values['run_wall_time_s'])
    if stream.count < 2 or ticks < 2 or wall <= 0.0:
        raise BenchError(f'{label}: {stream.count} states received, {ticks} ticks in {wall} s')
    key = f'ros.realtime_{name}.'
    return {
        key + 'achieved_rate_hz': (ticks - 1) / wall,
        key + 'received_rate_hz': (stream.count - 1) / (stream.last_at - stream.first_at),
        key + 'period_p50_ms': float(values['run_period_p50_s']) * 1e3,
        key + 'period_p99_ms': float(values['run_period_p99_s']) * 1e3,
        key + 'period_max_ms': float(values['run_period_max_s']) * 1e3,
        key + 'periods': int(values['run_period_count']),
        key + 'ticks': ticks,
        key + 'late_ticks': int(values['late_ticks']),
        key + 'stale_commands': int(values['stale_commands']),
        key + 'realtime_priority': priority,
        key + 'states_received': stream.count,
        key + 'lost_ticks': stream.lost,
        key + 'gaps': stream.gaps,
        key + 'out_of_order_states': stream.out_of_order,
        # CPU seconds per second of the timed part (1.0: a whole core).
        key + 'plant_cpu_share': shares[0],
        key + 'controller_cpu_share': shares[1],
        key + 'bench_cpu_share': shares[2],
    }


def _part(figures: Dict[str, float], name: str, function, *args):
    """
    Run one part; if it fails, say so on stderr and in ``ros.<name>.failed`` and go on.

    One scenario that times out must not take the figures of the others with it.
    """
    try:
        return function(*args)
    except Exception as error:  # noqa: B902 - any failure of a part is reported, not raised
        print(f'bench_ros: {name} failed: {type(error).__name__}: {error}', file=sys.stderr)
        figures[f'ros.{name}.failed'] = 1
        return {}


def run() -> Dict[str, float]:
    """Measure every figure of this benchmark; one call takes about two and a half minutes."""
    figures: Dict[str, float] = {}
    pingpongs: List[dict] = []
    with isolated_dds(), tempfile.TemporaryDirectory(prefix='bench_ros-') as log_dir:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        context = rclpy.Context()
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        try:
            # Ping-pong before and after each lockstep run: the load of this shared machine
            # drifts, and each lockstep run is compared with the two ping-pongs around it.
            pingpongs.append(_part(figures, 'pingpong_0', pingpong, log_dir, 'pingpong-0'))
            for name, (plant_sim_time, controller_sim_time) in LOCKSTEP_SIM_TIME.items():
                figures.update(_part(figures, f'lockstep.sim_time_{name}', lockstep, context,
                                     log_dir, name, plant_sim_time, controller_sim_time))
                label = f'pingpong-{len(pingpongs)}'
                pingpongs.append(_part(figures, label.replace('-', '_'), pingpong, log_dir,
                                       label))
            for name, (rate, priority) in REALTIME_PARTS.items():
                figures.update(_part(figures, f'realtime_{name}', realtime, context, log_dir,
                                     name, rate, priority))
        finally:
            rclpy.try_shutdown(context=context)
    if not all(pingpongs):
        return figures  # no baseline for every lockstep part: those figures stand alone
    for index, name in enumerate(LOCKSTEP_SIM_TIME):
        key = f'ros.lockstep.sim_time_{name}.'
        if key + 'steps_per_s' not in figures:
            continue
        around = _pingpong_figures(pingpongs[index:index + 2], key + 'pingpong_')
        rate = around[key + 'pingpong_round_trips_per_s']
        figures[key + 'pingpong_round_trips_per_s'] = rate
        figures[key + 'vs_pingpong'] = figures[key + 'steps_per_s'] / rate
        figures[key + 'cpu_vs_pingpong'] = (around[key + 'pingpong_cpu_us_per_round_trip']
                                            / figures[key + 'cpu_us_per_step'])
    rates = [run['round_trips_per_s'] for run in pingpongs]
    figures['ros.pingpong_runs_max_over_min'] = max(rates) / min(rates)
    # The headline: the nodes' defaults, and the 2 x PINGPONG_DURATION s of ping-pong around.
    headline = f'ros.lockstep.sim_time_{next(iter(LOCKSTEP_SIM_TIME))}.'
    figures.update(_pingpong_figures(pingpongs[:2], 'ros.pingpong_'))
    if headline + 'vs_pingpong' not in figures:
        return figures
    figures['ros.lockstep_steps_per_s'] = figures[headline + 'steps_per_s']
    figures['ros.lockstep_vs_pingpong'] = figures[headline + 'vs_pingpong']
    figures['ros.lockstep_vs_pingpong_cpu'] = figures[headline + 'cpu_vs_pingpong']
    return figures


if __name__ == '__main__':
    for figure, value in sorted(run().items()):
        print(f'{figure} = {value!r}')
