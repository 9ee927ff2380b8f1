"""
Realtime benchmark: fresh feedback, quiet and beside a busy process, and V falling as in lockstep.

``run()`` returns figures named ``realtime.*`` (targets in ``run_all.py``):

- ``realtime.<scenario>.*``: ``impact-sim run --case 3 --duration 10`` (recorder, plant and
  controller as processes, exactly what a user starts), read back from its recording:

  - ``lockstep``: the baseline, ``--mode lockstep``;
  - ``quiet`` and ``quiet_fifo``: ``--mode realtime`` on an otherwise idle machine, with normal
    scheduling and with ``--realtime-priority 80``;
  - ``busy`` and ``busy_fifo``: the same beside one busy process (``while True: pass``).

  Per scenario: ``command_delay_p50_ms``, ``_p99_ms``, ``_max_ms`` (over the ticks, the age of
  the state whose command the plant had, from ``/plant/applied``), ``fresh_share`` (ticks that
  held a fresh command), ``answered_share`` (states the controller answered: it skips a
  backlog), ``V_ratio`` (V(10)/V(0)) and ``V_ratio_vs_lockstep``, ``hold_share`` (the hold's
  work against the dissipation, the analysis's), ``degraded`` (1 when the analysis says so),
  ``period_p99_ms`` and ``late_ticks`` (the plant's own account).
- ``realtime.controller.*``: the controller alone, fed states at ``FLOOD_RATE`` Hz by this
  process for ``FLOOD_DURATION`` s: ``answered_share`` and ``cpu_us_per_state`` (its CPU time
  per state received, from /proc), so ``states_per_core_s`` is the rate one core sustains.

A scenario that fails is reported on stderr and as ``realtime.<scenario>.failed`` = 1; the
others keep their figures. Every process runs in a DDS domain of its own and is stopped at the
end of its scenario. Run alone with ``.venv/bin/python benchmarks/run_all.py --only realtime``
(about 2 minutes).
"""

import json
import os
import subprocess
import sys
import tempfile
import time
from typing import Dict, Optional

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
DURATION = 10.0
PRIORITY = 80
RUN_TIMEOUT = 120.0
# (mode, realtime priority, beside a busy process)
SCENARIOS = {
    'lockstep': ('lockstep', 0, False),
    'quiet': ('realtime', 0, False),
    'quiet_fifo': ('realtime', PRIORITY, False),
    'busy': ('realtime', 0, True),
    'busy_fifo': ('realtime', PRIORITY, True),
}
FLOOD_RATE = 5000.0
FLOOD_DURATION = 5.0
PLANT_STATUS = 'plant: loop'


class BenchError(RuntimeError):
    """A scenario could not be measured."""


def _busy() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, '-c', 'while True: pass'])


def _environment() -> Dict[str, str]:
    import random
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(random.SystemRandom().randint(1, 101))
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.pop('ROS_LOCALHOST_ONLY', None)
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    return env


def _impact_sim() -> str:
    return os.path.join(os.path.dirname(sys.executable), 'impact-sim')


def _plant_diagnostics(path: str) -> Dict[str, str]:
    from impact_sim_ros.contract import DIAGNOSTICS_TOPIC
    from mcap_ros2.reader import read_ros2_messages
    values: Dict[str, str] = {}
    for message in read_ros2_messages(path, topics=[DIAGNOSTICS_TOPIC]):
        for status in message.ros_msg.status:
            if status.name == PLANT_STATUS:
                values = {item.key: item.value for item in status.values}
    return values


def scenario(folder: str, name: str) -> Dict[str, float]:
    """Run one ``impact-sim run`` scenario and return its figures."""
    from impact_sim_ros.analysis import analyze
    from impact_sim_ros.bag.reader import read_log
    from impact_sim_ros.contract import APPLIED_FRESH

    mode, priority, busy = SCENARIOS[name]
    out = os.path.join(folder, name)
    command = [_impact_sim(), 'run', '--case', '3', '--mode', mode, '--duration',
               repr(DURATION), '--out', out, '--realtime-priority', str(priority)]
    loader: Optional[subprocess.Popen] = _busy() if busy else None
    try:
        result = subprocess.run(command, env=_environment(), capture_output=True, text=True,
                                timeout=RUN_TIMEOUT)
    finally:
        if loader is not None:
            loader.kill()
            loader.wait()
    recording = os.path.join(out, 'recording.mcap')
    if not os.path.exists(recording):
        raise BenchError(f'{name}: no recording (exit {result.returncode}): '
                         f'{result.stderr.strip()[-500:]}')
    log = read_log(recording)
    analysis = analyze(log)
    loop = analysis.to_json()['loop']
    applied = log.applied
    key = f'realtime.{name}.'
    figures = {
        key + 'V_ratio': analysis.V_end / analysis.V0,
        key + 'hold_share': loop['hold_share'] if loop['hold_share'] is not None else np.inf,
        key + 'degraded': int(analysis.verdict == 'degraded'),
        key + 'answered_share': len(log.commands) / max(1, len(log.states) - 1),
        key + 'ticks': len(log.states) - 1,
    }
    if len(applied):
        delays = applied.delay_s[np.isfinite(applied.delay_s)]
        figures.update({
            key + 'command_delay_p50_ms': float(np.percentile(delays, 50)) * 1e3,
            key + 'command_delay_p99_ms': float(np.percentile(delays, 99)) * 1e3,
            key + 'command_delay_max_ms': float(delays.max()) * 1e3,
            key + 'fresh_share': float(np.mean(applied.code == APPLIED_FRESH)),
        })
    values = _plant_diagnostics(recording)
    if values:
        figures[key + 'period_p99_ms'] = float(values['run_period_p99_s']) * 1e3
        figures[key + 'late_ticks'] = int(values['late_ticks'])
    return figures


def controller_capacity(folder: str) -> Dict[str, float]:
    """Feed the controller states at ``FLOOD_RATE`` Hz; return its answered share and cost."""
    from impact_sim_ros.orchestration.processes import cpu_seconds

    env = _environment()
    os.environ.update({name: env[name] for name in (
        'ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'AMENT_PREFIX_PATH')})
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import JointState

    from impact_sim_ros.contract import COMMAND_TOPIC, STATE_TOPIC
    from impact_sim_ros.ros.messages import LOOP_QOS, state_message

    executable = os.path.join(sys.prefix, 'lib', 'impact_sim_ros', 'controller')
    log_path = os.path.join(folder, 'controller.log')
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    with open(log_path, 'wb') as log:
        controller = subprocess.Popen(
            [executable, '--ros-args', '--params-file', os.path.join(ROOT, 'config',
                                                                     'case3.yaml')],
            env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        node = rclpy.create_node('bench_realtime_feeder', context=context)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        answers = []
        node.create_subscription(WrenchStamped, COMMAND_TOPIC,
                                 lambda message: answers.append(message), LOOP_QOS, raw=True)
        publisher = node.create_publisher(JointState, STATE_TOPIC, LOOP_QOS)
        deadline = time.monotonic() + 30.0
        while publisher.get_subscription_count() < 1 or node.count_publishers(COMMAND_TOPIC) < 1:
            if time.monotonic() > deadline or controller.poll() is not None:
                raise BenchError('the controller did not match the feeder')
            executor.spin_once(timeout_sec=0.05)
        executor.spin_once(timeout_sec=0.5)
        before = cpu_seconds(controller.pid)
        start = time.monotonic()
        sent = 0
        while True:
            now = time.monotonic()
            if now - start >= FLOOD_DURATION:
                break
            due = int((now - start) * FLOOD_RATE)
            while sent < due:
                publisher.publish(state_message(sent * 200_000, (-0.1, 0.0, 0.0, 0.0), 0.0))
                sent += 1
            executor.spin_once(timeout_sec=0.0)
        cpu = cpu_seconds(controller.pid) - before
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
    finally:
        controller.terminate()
        try:
            controller.wait(5.0)
        except subprocess.TimeoutExpired:
            controller.kill()
            controller.wait()
        rclpy.try_shutdown(context=context)
    per_state = cpu / max(sent, 1)
    return {
        'realtime.controller.states_sent': sent,
        'realtime.controller.answered_share': len(answers) / max(sent, 1),
        'realtime.controller.cpu_us_per_state': per_state * 1e6,
        'realtime.controller.states_per_core_s': 1.0 / per_state if per_state > 0 else np.inf,
    }


def _part(figures: Dict[str, float], name: str, function, *args) -> None:
    try:
        figures.update(function(*args))
    except Exception as error:  # noqa: B902 - a failed scenario is reported, the rest go on
        print(f'bench_realtime: {name} failed: {type(error).__name__}: {error}',
              file=sys.stderr)
        figures[f'realtime.{name}.failed'] = 1


def run() -> Dict[str, float]:
    """Measure every scenario (about 2 minutes)."""
    if HERE not in sys.path:
        sys.path.insert(0, HERE)
    figures: Dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix='bench_realtime-') as folder:
        for name in SCENARIOS:
            _part(figures, name, scenario, folder, name)
        _part(figures, 'controller', controller_capacity, folder)
    baseline = figures.get('realtime.lockstep.V_ratio')
    for name in SCENARIOS:
        ratio = figures.get(f'realtime.{name}.V_ratio')
        if baseline and ratio is not None:
            figures[f'realtime.{name}.V_ratio_vs_lockstep'] = ratio / baseline
    return figures


if __name__ == '__main__':
    print(json.dumps(run(), indent=2, sort_keys=True))
