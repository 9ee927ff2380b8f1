"""
View benchmark: what watching the loop live costs the 1 kHz realtime loop, and the bridge's CPU.

``run()`` returns figures named ``view.*``, all from one run of ``impact-sim run --case 3
--mode realtime --duration DURATION`` per scenario (recorder, plant, controller as processes,
exactly what a user starts), ``ROUNDS`` times in this order, interleaved, once with the loop's
normal scheduling and once with the plant and the controller at SCHED_FIFO (``fifo``:
``--realtime-priority 80``, as a realtime measurement is run); the view's processes run as
``impact-sim run`` starts them in both (SCHED_IDLE: ``idle_scheduling``):

- ``none``: the baseline, no view;
- ``view``: ``--view``, the ``scene`` node and the Foxglove bridge beside the loop, the
  recorder recording the scene's topics; no client, so the bridge holds no ROS subscription;
- ``client``: the same, with a Foxglove WebSocket client (test/view_client.py: the Node client
  of the tests, counting messages only) subscribed to every loop topic and to the scene's
  topics, for the whole run: the bridge then holds a DDS reader on each.

Per scenario, from the recording: ``period_p99_ms`` and ``late_ticks`` (the plant's own
account of its 1 kHz timer over the run, its last ``/diagnostics``), ``command_delay_p50_ms``
and ``_p99_ms`` (the age of the state each tick's command answered, ``/plant/applied``);
``plant_cpu_share`` (the plant's CPU seconds over the loop's wall time, from /proc,
``orchestration.processes.cpu_seconds``: a DDS reader more on its topics is work for its
writers, and CPU time is less at the mercy of the machine's load than a period quantile);
with the view ``bridge_cpu_share`` and ``scene_cpu_share`` (the same for the bridge and the
scene node), with the client
``client_messages`` and ``client_cpu_share``.

Each figure is the median over the rounds. Ratios: each round's figure against the baseline of
the same round, their median: ``view.<scenario>.period_p99_ms_ratio``,
``.command_delay_p99_ms_ratio`` and ``.plant_cpu_share_ratio`` (and ``.late_ticks_ratio``,
reported only). The FIFO figures are named ``view.fifo.<scenario>.*``. The target is no change
beyond noise: ``view.noise.<figure>_ratio_band`` is how far the baseline itself moved between
rounds (largest over smallest, at least 1.1), and ``view.<scenario>.<figure>_within_noise`` is
1 when the ratio is within it. The load average before each run is reported
(``view.<scenario>.load_1min``): the 2 cores may be shared. Run alone with
``.venv/bin/python benchmarks/run_all.py --only view`` (about 7 minutes).
"""

import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from typing import Dict, List, Optional

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TESTS = os.path.join(ROOT, 'test')
DURATION = 15.0
RUN_TIMEOUT = 120.0
SCENARIOS = ('none', 'view', 'client')
# The loop's scheduling: normal, and SCHED_FIFO at FIFO_PRIORITY for the plant and the
# controller (``--realtime-priority``), as a realtime measurement is run. The view's processes
# keep normal scheduling in both.
SCHEDULINGS = ('normal', 'fifo')
FIFO_PRIORITY = 80
# Each scenario this often, interleaved (none, view, client, none, ...): the load of a shared
# machine drifts, and the ratios are taken within a round.
ROUNDS = 3
RATIO_FIGURES = ('period_p99_ms', 'command_delay_p99_ms', 'plant_cpu_share')
# Reported as ratios too, but not a target of the issue: a count of a few hundred in 15 s.
REPORTED_RATIOS = ('late_ticks',)
SCENE_TOPICS = ('/plant/markers', '/plant/energy')
CPU_SAMPLE_PERIOD = 0.2
# The smallest noise band of a ratio: 10 % either way.
NOISE_FLOOR = 0.1
STARTED = re.compile(r'^started (\w+) \(pid (\d+)\)', re.MULTILINE)


class BenchError(RuntimeError):
    """A scenario could not be measured."""


def _free_port() -> int:
    import socket
    with socket.socket() as probe:
        probe.bind(('127.0.0.1', 0))
        return probe.getsockname()[1]


class CpuWatch(threading.Thread):
    """Sample a process's CPU seconds from a start event on, until it exits or is stopped."""

    def __init__(self):
        super().__init__(daemon=True)
        self.pid: Optional[int] = None
        self.first = None  # (wall, cpu)
        self.last = None
        self.stopping = threading.Event()

    def run(self) -> None:
        from impact_sim_ros.orchestration.processes import cpu_seconds
        while not self.stopping.wait(CPU_SAMPLE_PERIOD):
            if self.pid is None:
                continue
            cpu = cpu_seconds(self.pid)
            if cpu != cpu:  # nan: the process is gone
                return
            sample = (time.monotonic(), cpu)
            self.first = self.first or sample
            self.last = sample

    def share(self) -> float:
        if self.first is None or self.last is None or self.last[0] <= self.first[0]:
            return float('nan')
        return (self.last[1] - self.first[1]) / (self.last[0] - self.first[0])


def scenario(folder: str, name: str, round_: int, scheduling: str = 'normal'
             ) -> Dict[str, float]:
    """Measure the scenario ``name`` (one of ``SCENARIOS``) once; return its figures."""
    from bench_realtime import _environment, _impact_sim, _plant_diagnostics
    import numpy as np

    from impact_sim_ros.bag.reader import read_log

    view = name in ('view', 'client')
    out = os.path.join(folder, f'{scheduling}-{name}-{round_}')
    port = _free_port()
    command = [_impact_sim(), 'run', '--case', '3', '--mode', 'realtime', '--duration',
               repr(DURATION), '--out', out, '--verbose']
    if scheduling == 'fifo':
        command += ['--realtime-priority', str(FIFO_PRIORITY)]
    if view:
        command += ['--view', '--view-port', str(port)]
    env = _environment()
    figures: Dict[str, float] = {'load_1min': os.getloadavg()[0]}
    lines: List[str] = []
    bridge_cpu = CpuWatch()
    client_cpu = CpuWatch()
    plant_cpu = CpuWatch()
    scene_cpu = CpuWatch()
    client = None
    counts = {}
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
    reader = threading.Thread(target=lambda: lines.extend(process.stderr), daemon=True)
    reader.start()
    try:
        plant_cpu.start()
        deadline = time.monotonic() + 60.0
        # The loop runs from the 'started:' line on; the start-up is not counted.
        while not any(line.startswith('started:') for line in lines):
            if process.poll() is not None or time.monotonic() > deadline:
                raise BenchError(f'{name}: the run did not start: {"".join(lines)[-800:]}')
            time.sleep(0.02)
        pids = {match[0]: int(match[1]) for match in STARTED.findall(''.join(lines))}
        # The plant's own CPU: each DDS reader more on its topics is work for its writers.
        plant_cpu.pid = pids['plant']
        if view:
            bridge_cpu.start()
            bridge_cpu.pid = pids['bridge']
            scene_cpu.start()
            scene_cpu.pid = pids['scene']
        if name == 'client':
            sys.path.insert(0, TESTS)
            import view_client
            reason = view_client.missing()
            if reason:
                raise BenchError(f'client: {reason}')
            client = view_client.ViewClient(f'ws://localhost:{port}', folder, 'bench-client',
                                            count_only=True)
            topics = ['/plant/state', '/controller/command', '/plant/applied', '/clock',
                      '/diagnostics']
            subscriptions = {topic: client.subscribe(topic) for topic in topics}
            for topic in SCENE_TOPICS:
                subscriptions[topic] = client.subscribe(topic)
            client_cpu.pid = client.pid
            client_cpu.start()
        code = process.wait(timeout=RUN_TIMEOUT)
        if client is not None:
            counts = client.counts()
    finally:
        bridge_cpu.stopping.set()
        client_cpu.stopping.set()
        plant_cpu.stopping.set()
        scene_cpu.stopping.set()
        if process.poll() is None:
            process.kill()
            process.wait()
        if client is not None:
            client.kill()
        reader.join(timeout=5.0)
    recording = os.path.join(out, 'recording.mcap')
    if code != 0 or not os.path.exists(recording):
        raise BenchError(f'{name}: exit {code}: {"".join(lines)[-800:]}')
    log = read_log(recording)
    delays = log.applied.delay_s[np.isfinite(log.applied.delay_s)]
    figures.update({
        'command_delay_p50_ms': float(np.percentile(delays, 50)) * 1e3,
        'command_delay_p99_ms': float(np.percentile(delays, 99)) * 1e3,
        'ticks': len(log.states) - 1,
    })
    values = _plant_diagnostics(recording)
    if values:
        figures['period_p99_ms'] = float(values['run_period_p99_s']) * 1e3
        figures['late_ticks'] = int(values['late_ticks'])
    figures['plant_cpu_share'] = plant_cpu.share()
    if view:
        figures['bridge_cpu_share'] = bridge_cpu.share()
        figures['scene_cpu_share'] = scene_cpu.share()
    if client is not None:
        figures['client_messages'] = sum(counts.values())
        figures['client_cpu_share'] = client_cpu.share()
    return figures


def run() -> Dict[str, float]:
    """Measure every scenario ``ROUNDS`` times per scheduling, interleaved (about 6 minutes)."""
    if HERE not in sys.path:
        sys.path.insert(0, HERE)
    figures: Dict[str, float] = {'view.rounds': ROUNDS}
    with tempfile.TemporaryDirectory(prefix='bench_view-') as folder:
        for scheduling in SCHEDULINGS:
            prefix = 'view.' if scheduling == 'normal' else f'view.{scheduling}.'
            figures.update(_summary(prefix, _rounds(folder, scheduling, prefix, figures)))
    return figures


def _rounds(folder: str, scheduling: str, prefix: str, figures: Dict[str, float]
            ) -> List[Dict[str, Dict[str, float]]]:
    """Return rounds[r][name], the figures of scenario ``name`` in round r; count failures."""
    rounds: List[Dict[str, Dict[str, float]]] = [{} for _ in range(ROUNDS)]
    for round_ in range(ROUNDS):
        for name in SCENARIOS:
            try:
                rounds[round_][name] = scenario(folder, name, round_, scheduling)
            except Exception as error:  # noqa: B902 - a failed run is reported, not fatal
                print(f'bench_view: {name} ({scheduling}, round {round_ + 1}) failed: '
                      f'{type(error).__name__}: {error}', file=sys.stderr)
                failed = f'{prefix}{name}.failed'
                figures[failed] = figures.get(failed, 0) + 1
    return rounds


def _summary(prefix: str, rounds: List[Dict[str, Dict[str, float]]]) -> Dict[str, float]:
    """Return the medians, the ratios to the same round's baseline and the noise band."""
    import numpy as np

    figures: Dict[str, float] = {}
    for name in SCENARIOS:
        measured = [result[name] for result in rounds if name in result]
        for metric in sorted({metric for result in measured for metric in result}):
            values = [result[metric] for result in measured if metric in result]
            figures[f'{prefix}{name}.{metric}'] = float(np.median(values))
    for figure in RATIO_FIGURES + REPORTED_RATIOS:
        # Each round's figure against the baseline of the same round, then the median.
        for name in SCENARIOS[1:]:
            ratios = [result[name][figure] / result['none'][figure] for result in rounds
                      if figure in result.get(name, {}) and result.get('none', {}).get(figure)]
            if ratios:
                figures[f'{prefix}{name}.{figure}_ratio'] = float(np.median(ratios))
    for figure in RATIO_FIGURES:
        # The noise band: how far the baseline moved between rounds (at least NOISE_FLOOR).
        baselines = [result['none'][figure] for result in rounds
                     if result.get('none', {}).get(figure)]
        if len(baselines) > 1:
            spread = max(baselines) / min(baselines)
            noise = max(spread, 1.0 + NOISE_FLOOR)
            figures[f'{prefix}noise.{figure}_ratio_band'] = noise
            for name in SCENARIOS[1:]:
                ratio = figures.get(f'{prefix}{name}.{figure}_ratio')
                if ratio is not None:
                    figures[f'{prefix}{name}.{figure}_within_noise'] = int(ratio <= noise)
    return figures


if __name__ == '__main__':
    print(json.dumps(run(), indent=2, sort_keys=True))
