"""
What the scene node costs the 1 kHz loop: the plant's period and command delay with and without.

The realtime loop (case 3, 1 kHz, plant and controller as processes, normal scheduling) runs
``DURATION`` s once without and once with the ``scene`` executable, ``PAIRS`` times
alternating, so that a drift of the machine's load hits both alike. Per run:

- the plant's timer period over the whole run (p50, p99, max), from its cumulative
  diagnostics (``run_period_*``), and its late ticks;
- the command delay of every tick, from ``/plant/applied`` (``vector.y``: the delay of the
  newest command the plant held [s], read from the serialized message), p50, p99 and max;
- the CPU share of the plant, the controller and the scene node (CPU seconds per second);
- with the scene, the frames it published (``/plant/markers`` received here): 30 a second.

It prints each run's figures, the medians over the pairs, and the ratios with / without
(1.0: no change). Run with ``.venv/bin/python benchmarks/bench_scene.py [DURATION]``
(AMENT_PREFIX_PATH naming the venv, as ``make bench`` sets it). Not a test: the figures depend
on the machine and what else it runs, which the output reports (the load average).
"""

import os
import statistics
import struct
import sys
import tempfile
import time
from typing import Dict, List

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from bench_ros import (  # noqa: E402 - the benchmarks' shared helpers, beside this file
    _controller_argv, _plant_argv, BenchError, Children, DIAGNOSTICS_PERIOD, executable,
    isolated_dds, Probe, READY_TIMEOUT, SPIN_PERIOD)
from impact_sim_ros.contract import APPLIED_TOPIC, MARKERS_TOPIC  # noqa: E402
from impact_sim_ros.orchestration.closed_loop import (  # noqa: E402
    CONTROLLER_ENDPOINTS, missing_endpoints, PLANT_ENDPOINTS, SCENE_ENDPOINTS)
from impact_sim_ros.orchestration.processes import cpu_seconds  # noqa: E402

RATE = 1000.0
DURATION = 20.0
PAIRS = 3
_LENGTH = struct.Struct('<I')
_DOUBLE = struct.Struct('<d')


def applied_delay(data: bytes) -> float:
    """Return ``vector.y`` of a serialized (little-endian CDR) Vector3Stamped [s]."""
    # Header: stamp (8 bytes), frame_id (length, characters with the NUL); then the doubles,
    # aligned to 8 from the start of the body (after the 4-byte encapsulation header).
    length, = _LENGTH.unpack_from(data, 4 + 8)
    offset = 8 + 4 + length
    offset += -offset % 8
    return _DOUBLE.unpack_from(data, 4 + offset + 8)[0]


def _quantile(values: List[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))] if ordered else float('nan')


def one_run(context, log_dir: str, label: str, scene: bool, duration: float) -> Dict[str, float]:
    """Run the realtime loop for ``duration`` s, with or without the scene node."""
    from geometry_msgs.msg import Vector3Stamped
    from visualization_msgs.msg import MarkerArray

    delays: List[float] = []
    frames = [0]
    with Children(log_dir, label) as children:
        probe = Probe(context, children)
        try:
            applied = None

            def on_applied(data):
                delays.append(applied_delay(data))
                handle = applied.handle
                with handle:
                    while True:
                        taken = handle.take_message(applied.msg_type, True)
                        if taken is None:
                            return
                        delays.append(applied_delay(taken[0]))

            applied = probe.node.create_subscription(Vector3Stamped, APPLIED_TOPIC, on_applied,
                                                     1000, raw=True)
            markers = probe.node.create_subscription(
                MarkerArray, MARKERS_TOPIC, lambda data: frames.__setitem__(0, frames[0] + 1),
                100, raw=True)
            probe.create_pause_client()
            controller = children.start('controller', _controller_argv(False))
            plant = children.start('plant', _plant_argv('realtime', RATE, 0.0, False))
            processes = [plant, controller]
            endpoints = [*PLANT_ENDPOINTS, *CONTROLLER_ENDPOINTS]
            matched = [(f'this node matched to the plant on {APPLIED_TOPIC}', applied)]
            if scene:
                processes.append(children.start('scene', [executable('scene')]))
                endpoints += SCENE_ENDPOINTS
                matched.append((f'this node matched to the scene on {MARKERS_TOPIC}', markers))
            services = [('/plant/pause', probe.pause_client)]
            probe.wait_until(lambda: not missing_endpoints(probe.node, endpoints, matched,
                                                           services),
                             READY_TIMEOUT, 'the loop ready (missing_endpoints)')
            probe.set_paused(True)
            probe.check_state_subscribers(2 if scene else 1)
            cpu_before = [cpu_seconds(process.pid) for process in processes]
            delays.clear()
            frames[0] = 0
            probe.set_paused(False)
            start = time.monotonic()
            end = start + duration
            while time.monotonic() < end:
                children.check()
                probe.executor.spin_once(timeout_sec=SPIN_PERIOD)
            elapsed = time.monotonic() - start
            shares = [(cpu_seconds(process.pid) - before) / elapsed
                      for process, before in zip(processes, cpu_before)]
            values = probe.plant_values_after(end, 3.0 * DIAGNOSTICS_PERIOD,
                                              'the plant diagnostics at the end')
        finally:
            probe.close()
    fresh = [delay for delay in delays if delay == delay]  # NaN: no command yet
    if len(fresh) < duration * RATE * 0.5:
        raise BenchError(f'{label}: only {len(fresh)} ticks with a command delay')
    figures = {
        'period_p50_ms': float(values['run_period_p50_s']) * 1e3,
        'period_p99_ms': float(values['run_period_p99_s']) * 1e3,
        'period_max_ms': float(values['run_period_max_s']) * 1e3,
        'late_ticks': int(values['late_ticks']),
        'ticks': int(values['ticks']),
        'command_delay_p50_ms': _quantile(fresh, 0.5) * 1e3,
        'command_delay_p99_ms': _quantile(fresh, 0.99) * 1e3,
        'command_delay_max_ms': max(fresh) * 1e3,
        'plant_cpu_share': shares[0],
        'controller_cpu_share': shares[1],
    }
    if scene:
        figures['scene_cpu_share'] = shares[2]
        figures['frames_per_s'] = frames[0] / elapsed
    return figures


def run(duration: float = DURATION, pairs: int = PAIRS) -> Dict[str, float]:
    """Measure ``pairs`` runs without and with the scene; return the medians and ratios."""
    runs = {False: [], True: []}
    with isolated_dds(), tempfile.TemporaryDirectory(prefix='bench_scene-') as log_dir:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        context = rclpy.Context()
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        try:
            for pair in range(pairs):
                for scene in (False, True):
                    label = f'{"with" if scene else "without"}-{pair}'
                    figures = one_run(context, log_dir, label, scene, duration)
                    runs[scene].append(figures)
                    print(f'{label}: ' + ', '.join(f'{name} {value:.4g}'
                                                   for name, value in figures.items()),
                          flush=True)
        finally:
            rclpy.try_shutdown(context=context)
    result: Dict[str, float] = {}
    for scene, name in ((False, 'without'), (True, 'with')):
        for figure in runs[scene][0]:
            result[f'scene.{name}.{figure}'] = statistics.median(
                run_figures[figure] for run_figures in runs[scene])
    for figure in ('period_p99_ms', 'period_max_ms', 'late_ticks', 'command_delay_p50_ms',
                   'command_delay_p99_ms', 'plant_cpu_share', 'controller_cpu_share'):
        without = result[f'scene.without.{figure}']
        # The delays come in whole ticks: a median of 0 ms has no ratio (and no figure).
        if without > 0:
            result[f'scene.ratio.{figure}'] = result[f'scene.with.{figure}'] / without
    result['scene.load_average_1min'] = os.getloadavg()[0]
    return result


if __name__ == '__main__':
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else DURATION
    print(f'load average before: {os.getloadavg()}', flush=True)
    for name, value in sorted(run(seconds).items()):
        print(f'{name} = {value!r}')
