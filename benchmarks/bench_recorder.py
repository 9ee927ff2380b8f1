"""
Recorder benchmark: what the recorder loses of a realtime loop at 1 kHz and 5 kHz in 60 s.

``run()`` returns figures named ``recorder.*`` (targets in ``run_all.py``). For each rate the
recorder, the controller and the plant run as the executables (``ros2 run`` layout), the plant
in realtime with ``duration`` = ``DURATION`` s, so that it publishes exactly
``DURATION * rate + 1`` states (a late timer is caught up by publishing the missed ticks, so
the stream has no gap by construction). The plant starts paused and is resumed through
``/plant/pause`` once the recorder is ready (its ``/diagnostics`` publisher exists: start
parameters stored and every loop publisher matched). When the plant reports ``finished`` and
the controller's command count has stopped growing, the recorder gets SIGINT and finishes its
file, which is then read back (``read_log``):

- ``recorder.<rate>.states_published`` / ``states_recorded`` / ``states_lost``: the plant's
  states (published = the plant's tick count, which its diagnostics report, plus state 0);
- ``recorder.<rate>.commands_published`` / ``commands_recorded`` / ``commands_lost``: the
  controller's commands (published = its diagnostics' ``commands`` count). At 5 kHz the
  Python controller may not keep up with the states (its queue is LOOP_QOS's 1000 deep) and
  then answers fewer: that is the controller's figure, not a loss of the recorder;
- ``recorder.<rate>.gaps``: holes in the recorded state stamps (a lost state in the middle);
- ``recorder.<rate>.bytes_per_state``: the file size over the states (every topic counted);
- ``recorder.<rate>.recorder_cpu_share``: the recorder's CPU seconds per second of the run;
- ``recorder.<rate>.plant_late_ticks``: how often the plant's timer fired late (it still
  published every tick, late): how loaded the machine was.

Run alone with ``.venv/bin/python benchmarks/run_all.py --only recorder`` (about 2.5 min).
"""

import os
import tempfile
import time
from typing import Callable, Dict, NamedTuple, Optional

from bench_ros import (
    BenchError, Children, executable, isolated_dds, Probe, READY_TIMEOUT,
    SPIN_PERIOD, STATE_TOPIC)
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.contract import DIAGNOSTICS_TOPIC
from impact_sim_ros.orchestration.processes import cpu_seconds
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
CASE_FILE = os.path.join(os.path.dirname(HERE), 'config', 'case3.yaml')
RATES = {'1khz': 1000.0, '5khz': 5000.0}
DURATION = 60.0  # simulation time, which the realtime plant keeps equal to wall time [s]
CONTROLLER_STATUS = 'controller: loop'
RECORDER_STATUS = 'recorder: loop'
# After the plant finished, the controller's count must stay put this long [s].
SETTLE = 2.5
RECORDER_STOP_TIMEOUT = 30.0


class _Diagnostics:
    """The latest diagnostics values of the controller and the recorder, as they arrive."""

    def __init__(self, probe: Probe):
        from diagnostic_msgs.msg import DiagnosticArray

        self.latest: Dict[str, dict] = {}
        self.subscription = probe.node.create_subscription(
            DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_message, 10)

    def _on_message(self, message) -> None:
        for status in message.status:
            self.latest[status.name] = {item.key: item.value for item in status.values}

    def value(self, status: str, key: str) -> float:
        return float(self.latest.get(status, {}).get(key, 'nan'))


class LoopRun(NamedTuple):
    """What one recorded realtime loop left: the plant's last diagnostics, the log, the rest."""

    plant: dict
    commands_published: int
    log: object  # RecordedLog
    output: str
    elapsed: float
    recorder_cpu: float
    pids: Dict[str, int]


def record_realtime_loop(context, log_dir: str, label: str, rate: float, duration: float,
                         watch: Optional[Callable[[Dict[str, int]], None]] = None) -> LoopRun:
    """
    Run recorder, controller and plant (realtime, ``duration`` s) and read the recording back.

    ``watch(pids)``, if given, is called at every pass of the wait for the plant to finish
    (about every ``SPIN_PERIOD`` s), with the PIDs of the three processes by name.
    """
    output = os.path.join(log_dir, f'{label}.mcap')
    with Children(log_dir, label) as children:
        probe = Probe(context, children)
        try:
            seen = _Diagnostics(probe)
            probe.create_pause_client()
            recorder = children.start('recorder', [
                executable('recorder'), '--ros-args', '-p', f'output:={output}',
                '-p', 'metadata_yaml:=false'])
            controller = children.start('controller', [
                executable('controller'), '--ros-args', '--params-file', CASE_FILE])
            plant = children.start('plant', [
                executable('plant'), '--ros-args', '--params-file', CASE_FILE,
                '-p', 'mode:=realtime', '-p', f'rate_hz:={rate!r}',
                '-p', f'duration:={duration!r}', '-p', 'start_paused:=true'])
            pids = {'recorder': recorder.pid, 'controller': controller.pid, 'plant': plant.pid}
            probe.wait_until(lambda: RECORDER_STATUS in seen.latest, READY_TIMEOUT,
                             'the recorder ready (its diagnostics)')
            probe.wait_for_graph(STATE_TOPIC, 1, 2)
            recorder_cpu = cpu_seconds(recorder.pid)
            probe.set_paused(False)
            start = time.monotonic()

            def finished(values):
                if watch is not None:
                    watch(pids)
                return values.get('finished') == 'True'

            values = probe.plant_values_after(start, duration + 60.0, 'the plant to finish',
                                              finished)
            # The controller's count settles once the last state has been answered.
            stable_since, count = time.monotonic(), seen.value(CONTROLLER_STATUS, 'commands')
            while time.monotonic() - stable_since < SETTLE:
                probe.executor.spin_once(timeout_sec=SPIN_PERIOD)
                now_count = seen.value(CONTROLLER_STATUS, 'commands')
                if now_count != count:
                    stable_since, count = time.monotonic(), now_count
            elapsed = time.monotonic() - start
            recorder_cpu = cpu_seconds(recorder.pid) - recorder_cpu
            if watch is not None:
                watch(pids)
            children.finished_ok.add('recorder')
            code = recorder.stop(RECORDER_STOP_TIMEOUT)
            if code != 0:
                raise BenchError(f'{label}: the recorder exited with {code}\n'
                                 f'{children.describe()}')
        finally:
            probe.close()
    log = read_log(output)
    if log.truncated or log.warnings:
        raise BenchError(f'{label}: the recording is not clean: {log.warnings}')
    return LoopRun(plant=values, commands_published=int(count), log=log, output=output,
                   elapsed=elapsed, recorder_cpu=recorder_cpu, pids=pids)


def loss_figures(run: LoopRun, rate: float, key: str) -> Dict[str, float]:
    """Return the loss figures of one loop (module docstring), named ``key`` + name."""
    log = run.log
    # ``ticks`` counts the advances; state 0 is published before the first.
    published = int(run.plant['ticks']) + 1
    stamps = log.states.stamp_ns
    step_ns = round(1e9 / rate)
    gaps = int(np.count_nonzero(np.diff(stamps) > 1.5 * step_ns)) if stamps.size > 1 else 0
    return {
        key + 'states_published': published,
        key + 'states_recorded': len(log.states),
        key + 'states_lost': published - len(log.states),
        key + 'commands_published': run.commands_published,
        key + 'commands_recorded': len(log.commands),
        key + 'commands_lost': run.commands_published - len(log.commands),
        key + 'gaps': gaps,
        key + 'bytes_per_state': os.path.getsize(run.output) / max(len(log.states), 1),
        key + 'recorder_cpu_share': run.recorder_cpu / run.elapsed,
        key + 'plant_late_ticks': int(run.plant['late_ticks']),
    }


def run() -> Dict[str, float]:
    """Measure every figure of this benchmark; about two and a half minutes."""
    figures: Dict[str, float] = {}
    with isolated_dds(), tempfile.TemporaryDirectory(prefix='bench_recorder-') as log_dir:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        context = rclpy.Context()
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        try:
            for name, rate in RATES.items():
                run = record_realtime_loop(context, log_dir, f'recorder-{name}', rate, DURATION)
                figures.update(loss_figures(run, rate, f'recorder.{name}.'))
        finally:
            rclpy.try_shutdown(context=context)
    return figures


if __name__ == '__main__':
    for figure, value in sorted(run().items()):
        print(f'{figure} = {value!r}')
