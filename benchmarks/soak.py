"""
Soak: the recorded realtime loop at 1 kHz for 10 minutes; memory, loss and timing figures.

Not part of the test run nor of ``run_all.py`` (it takes ten minutes): ``make soak``, or
``.venv/bin/python benchmarks/soak.py [--duration S] [--rate HZ] [--output FILE]``. The
figures (``soak.*``) are merged into ``bench-results.json`` (the other figures there are
kept) and printed:

- ``soak.<node>.rss_start_mb`` / ``rss_end_mb`` / ``rss_growth``: resident memory of the
  plant, the controller and the recorder (``VmRSS``), ``WARMUP`` s after the loop started
  and at its end; growth = end / start - 1 (target under 0.10). ``rss_max_mb`` is the
  largest sample (one every ``SAMPLE_PERIOD`` s);
- the recorder's loss figures of ``bench_recorder`` (``soak.states_lost``, ...; target 0);
- ``soak.file_bytes``, ``soak.late_ticks``, ``soak.stale_commands`` and the plant's timer
  periods over the whole run (``soak.period_p99_ms``, ``soak.period_max_ms``);
- ``soak.analysis_ok``: 1 if ``impact-sim analyze`` finds that V decreases along the log.
"""

import argparse
import json
import os
import sys
import tempfile
import time
from typing import Dict, List

from bench_recorder import loss_figures, record_realtime_loop
from bench_ros import isolated_dds
from impact_sim_ros.analysis import analyze

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_OUTPUT = os.path.join(os.path.dirname(HERE), 'bench-results.json')
DURATION = 600.0
RATE = 1000.0
WARMUP = 10.0
SAMPLE_PERIOD = 10.0
NODES = ('plant', 'controller', 'recorder')


def rss_mb(pid: int) -> float:
    """Return the resident set size of process ``pid`` [MB], or nan if it is gone."""
    try:
        with open(f'/proc/{pid}/status') as stream:
            for line in stream:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float('nan')


class MemorySamples:
    """RSS of each node every SAMPLE_PERIOD s from WARMUP s on (called from the wait loop)."""

    def __init__(self):
        self.started = time.monotonic()
        self.next_at = self.started + WARMUP
        self.samples: Dict[str, List[float]] = {name: [] for name in NODES}

    def __call__(self, pids: Dict[str, int]) -> None:
        now = time.monotonic()
        if now < self.next_at:
            return
        self.next_at = now + SAMPLE_PERIOD
        for name in NODES:
            self.samples[name].append(rss_mb(pids[name]))

    def figures(self) -> Dict[str, float]:
        figures = {}
        for name, values in self.samples.items():
            if len(values) < 2:
                raise RuntimeError(f'soak: only {len(values)} memory sample(s) of {name}; '
                                   f'run for more than {WARMUP + SAMPLE_PERIOD:g} s')
            figures[f'soak.{name}.rss_start_mb'] = values[0]
            figures[f'soak.{name}.rss_end_mb'] = values[-1]
            figures[f'soak.{name}.rss_max_mb'] = max(values)
            figures[f'soak.{name}.rss_growth'] = values[-1] / values[0] - 1.0
        return figures


def soak(duration: float, rate: float) -> Dict[str, float]:
    """Run the loop for ``duration`` s at ``rate`` Hz; return the ``soak.*`` figures."""
    memory = MemorySamples()
    with isolated_dds(), tempfile.TemporaryDirectory(prefix='soak-') as log_dir:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        context = rclpy.Context()
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        try:
            run = record_realtime_loop(context, log_dir, 'soak', rate, duration, memory)
        finally:
            rclpy.try_shutdown(context=context)
        figures = loss_figures(run, rate, 'soak.')
        figures.update(memory.figures())
        analysis = analyze(run.log)
        plant = run.plant
        figures.update({
            'soak.duration_s': duration,
            'soak.rate_hz': rate,
            'soak.wall_time_s': run.elapsed,
            'soak.file_bytes': os.path.getsize(run.output),
            'soak.late_ticks': int(plant['late_ticks']),
            'soak.stale_commands': int(plant['stale_commands']),
            'soak.period_p99_ms': float(plant['run_period_p99_s']) * 1e3,
            'soak.period_max_ms': float(plant['run_period_max_s']) * 1e3,
            'soak.analysis_ok': int(analysis.ok),
        })
    return figures


def merge(path: str, figures: Dict[str, float]) -> None:
    """Write ``figures`` into the JSON results file ``path``, keeping its other figures."""
    existing = {}
    if os.path.exists(path):
        with open(path, encoding='utf-8') as stream:
            existing = json.load(stream)
    existing.update(figures)
    with open(path, 'w', encoding='utf-8') as stream:
        json.dump(existing, stream, sort_keys=True, indent=2, allow_nan=False)
        stream.write('\n')


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--duration', type=float, default=DURATION, help='seconds (600)')
    parser.add_argument('--rate', type=float, default=RATE, help='plant rate [Hz] (1000)')
    parser.add_argument('--output', default=DEFAULT_OUTPUT, help='results file (JSON)')
    args = parser.parse_args(argv)
    if not args.duration > WARMUP + SAMPLE_PERIOD:
        parser.error(f'--duration must be more than {WARMUP + SAMPLE_PERIOD:g} s')
    figures = soak(args.duration, args.rate)
    merge(args.output, figures)
    for name, value in sorted(figures.items()):
        print(f'{name} = {value!r}')
    growth = max(figures[f'soak.{name}.rss_growth'] for name in NODES)
    lost = figures['soak.states_lost'] + figures['soak.commands_lost'] + figures['soak.gaps']
    print(f'largest RSS growth {growth:.1%} (target < 10 %), {lost} lost (target 0); '
          f'written to {args.output}')
    return 0 if growth < 0.10 and lost == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
