"""
Run every benchmark module, write bench-results.json and print the figures and their targets.

A benchmark is a module ``benchmarks/bench_*.py`` with a function ``run() -> dict`` mapping
figure names to numbers. Usage::

    .venv/bin/python benchmarks/run_all.py [--only NAME] [--output PATH]

``--only offline`` (or ``bench_offline``) runs that module alone. The results file is written
fresh from this run's figures (sorted keys, indent 2), at the repository root by default. BLAS
runs single-threaded unless ``OPENBLAS_NUM_THREADS`` (etc.) is set.
"""

import argparse
from dataclasses import dataclass
import fnmatch
import glob
import importlib
import json
import math
import operator
import os
import re
import sys
import time
from typing import Callable, Dict, List, Optional, Tuple

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
DEFAULT_OUTPUT = os.path.join(ROOT, 'bench-results.json')
PREFIX = 'bench_'
# Single-threaded BLAS: OpenBLAS's worker threads spin between calls, and on this shared 2-core
# machine a stalled worker made one 1 kHz-output run take 3 s instead of 0.13 s.
BLAS_THREAD_VARIABLES = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')
CASE_KEY = re.compile(r'^(?P<group>.+)\.case(?P<case>\d+)\.(?P<metric>.+)$')


@dataclass(frozen=True)
class Target:
    """A bound on every figure whose name matches ``pattern`` (fnmatch syntax)."""

    pattern: str
    relation: str  # '>=' or '<='
    bound: float
    label: str

    def check(self, value: float) -> bool:
        compare: Callable[[float, float], bool] = {
            '>=': operator.ge, '<=': operator.le}[self.relation]
        return compare(value, self.bound)


TARGETS: Tuple[Target, ...] = (
    # Issue 13's targets (the compiled kernel): >= 50x at equal or better accuracy (our tolerance
    # matched to the baseline's final error) on every case, at most 1 ms per 20 s case with
    # events only, case-1 V drift <= 1e-10, the plant's tick <= 5 us in free flight and 20 us in
    # contact. The same-rtol speedups are reported beside them, untargeted.
    Target('offline.case*.speedup_at_equal_accuracy_vs_baseline_*', '>=', 50.0,
           'speedup >= 50 at equal accuracy'),
    Target('offline.min_speedup_at_equal_accuracy_vs_baseline_*', '>=', 50.0,
           'speedup >= 50 at equal accuracy'),
    Target('offline.median_speedup_at_equal_accuracy_vs_baseline_*', '>=', 50.0,
           'speedup >= 50 at equal accuracy'),
    Target('offline.case*.accuracy_at_least_baseline_*', '>=', 1, 'accuracy >= baseline'),
    Target('offline.case*.time_ours_events_only_ms', '<=', 1.0, '<= 1 ms per 20 s case'),
    Target('offline.max_time_ours_events_only_ms', '<=', 1.0, '<= 1 ms per 20 s case'),
    Target('offline.case1.V_drift_ours', '<=', 1e-10, 'case-1 V drift <= 1e-10'),
    Target('offline.tick_us_free_flight*', '<=', 5.0, 'free-flight tick <= 5 us'),
    Target('offline.tick_us_contact*', '<=', 20.0, 'contact tick <= 20 us'),
    # The ROS loop (bench_ros): lockstep at least 80 % of a bare rclpy ping-pong of the same
    # messages; realtime 1 kHz with a steady timer and every state delivered.
    Target('ros.lockstep_vs_pingpong', '>=', 0.8, 'lockstep >= 0.8 x ping-pong'),
    Target('ros.realtime_1khz.period_p99_ms', '<=', 1.5, 'realtime 1 kHz p99 period <= 1.5 ms'),
    Target('ros.realtime_1khz.lost_ticks', '<=', 0, 'realtime 1 kHz: no lost tick'),
    Target('ros.realtime_1khz_fifo.period_p99_ms', '<=', 1.5,
           'realtime 1 kHz with realtime_priority: p99 period <= 1.5 ms'),
    # Fresh feedback (bench_realtime): beside one busy process, with realtime_priority, the
    # command delay p99 within 5 ms and case 3's V(10)/V(0) within 2x of lockstep's; the
    # controller answers 5,000 states a second on one core.
    Target('realtime.busy_fifo.command_delay_p99_ms', '<=', 5.0,
           'beside a busy process: command delay p99 <= 5 ms'),
    Target('realtime.busy_fifo.V_ratio_vs_lockstep', '<=', 2.0,
           'beside a busy process: V(10)/V(0) within 2x of lockstep'),
    Target('realtime.controller.states_per_core_s', '>=', 5000.0,
           'controller: >= 5000 states/s on one core'),
    # The recorder (bench_recorder): nothing lost of a 60 s realtime loop at 1 and 5 kHz.
    Target('recorder.*.states_lost', '<=', 0, 'recorder: no state lost'),
    Target('recorder.*.commands_lost', '<=', 0, 'recorder: no command lost'),
    Target('recorder.*.gaps', '<=', 0, 'recorder: no gap in the states'),
    # The log analysis (bench_log): read_log + analyze of 1M states at least 10x the states
    # per second of decoding them with mcap_ros2's read_ros2_messages (also if extrapolated).
    Target('log.analysis_vs_read_ros2_messages*', '>=', 10.0,
           'analysis >= 10 x read_ros2_messages'),
    # The sweep (bench_sweep): a 20 x 20 grid of 20 s case-3 points on Dask, 2 workers at
    # least 1.8x the points per second of 1, and the Dask path under 5 % slower per point than
    # a plain loop; the tables must be the same bytes whatever ran them.
    Target('sweep.dask_2.points_per_s', '>=', 500.0, 'sweep >= 500 points/s on 2 workers'),
    Target('sweep.scaling_2_vs_1_workers', '>=', 1.8, 'sweep 2 workers >= 1.8 x 1 worker'),
    Target('sweep.dask_overhead_vs_loop', '<=', 0.05, 'sweep Dask overhead <= 5 % per point'),
    Target('sweep.tables_identical', '>=', 1, 'sweep tables identical'),
    # The live view (bench_view): the realtime loop's period p99 and command delay p99 with
    # the bridge, and with a subscribed client, change no more than its own baseline did.
    Target('view.*_within_noise', '>=', 1, 'view: no change beyond noise'),
)


def _single_threaded_blas() -> None:
    # Read when numpy is first imported, which only the benchmark modules do.
    if 'numpy' in sys.modules:
        print('warning: numpy already imported; BLAS threads not limited', file=sys.stderr)
    for name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(name, '1')


def _block_matplotlib() -> None:
    # No benchmark plots; importing matplotlib would only add start-up time (and an
    # accidental import through impact_sim_ros.plotting should fail loudly, not cost seconds).
    sys.modules.setdefault('matplotlib', None)


def discover() -> List[str]:
    """List the module names of ``benchmarks/bench_*.py``, sorted."""
    paths = glob.glob(os.path.join(HERE, PREFIX + '*.py'))
    return sorted(os.path.splitext(os.path.basename(path))[0] for path in paths)


def _select(modules: List[str], only: Optional[str]) -> List[str]:
    if only is None:
        return modules
    name = only if only.startswith(PREFIX) else PREFIX + only
    name = name[:-3] if name.endswith('.py') else name
    if name not in modules:
        raise SystemExit(f'--only {only}: no module {name} (have: {", ".join(modules)})')
    return [name]


def _numbers(module: str, figures) -> Dict[str, float]:
    if not isinstance(figures, dict):
        raise TypeError(f'{module}.run() returned {type(figures).__name__}, not a dict')
    clean: Dict[str, float] = {}
    for name, value in figures.items():
        if isinstance(value, bool):
            value = int(value)
        if not isinstance(value, (int, float)):
            raise TypeError(f'{module}: figure {name} = {value!r} is not a number')
        if isinstance(value, float) and not math.isfinite(value):
            # JSON has no NaN or infinity: the figure is reported missing instead.
            print(f'warning: {module}: figure {name} = {value} left out', file=sys.stderr)
            continue
        clean[str(name)] = value
    return clean


def run_modules(names: List[str]) -> Tuple[Dict[str, float], Dict[str, float]]:
    """Import and run each module; return the merged figures and each one's wall time [s]."""
    if HERE not in sys.path:
        sys.path.insert(0, HERE)
    figures: Dict[str, float] = {}
    elapsed: Dict[str, float] = {}
    failed: List[str] = []
    for name in names:
        module = importlib.import_module(name)
        print(f'running {name} ...', flush=True)
        start = time.perf_counter()
        try:
            result = _numbers(name, module.run())
        except Exception as error:  # noqa: B902 - one failing module must not lose the rest
            print(f'error: {name} failed: {type(error).__name__}: {error}', file=sys.stderr)
            failed.append(name)
            continue
        elapsed[name] = time.perf_counter() - start
        clashes = sorted(set(result) & set(figures))
        if clashes:
            raise ValueError(f'{name}: figures already reported by another module: {clashes}')
        figures.update(result)
    return figures, elapsed, failed


def _format(value: float) -> str:
    if isinstance(value, int):
        return str(value)
    return f'{value:.4g}'


def _table(rows: List[List[str]], header: List[str]) -> str:
    widths = [max(len(row[i]) for row in [header] + rows) for i in range(len(header))]
    lines = ['  '.join(cell.ljust(width) for cell, width in zip(header, widths)).rstrip(),
             '  '.join('-' * width for width in widths)]
    lines += ['  '.join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip()
              for row in rows]
    return '\n'.join(lines)


def _targets_of(name: str) -> List[Target]:
    return [target for target in TARGETS if fnmatch.fnmatchcase(name, target.pattern)]


def report(figures: Dict[str, float]) -> Tuple[str, int]:
    """Render the readable tables; also return how many targets were missed."""
    out = []
    per_case: Dict[str, Dict[str, Dict[int, float]]] = {}
    others = []
    for name in sorted(figures):
        match = CASE_KEY.match(name)
        if match:
            group = per_case.setdefault(match['group'], {})
            group.setdefault(match['metric'], {})[int(match['case'])] = figures[name]
        else:
            others.append(name)
    for group, metrics in sorted(per_case.items()):
        cases = sorted({case for values in metrics.values() for case in values})
        rows = [[metric] + [_format(values[case]) if case in values else '-' for case in cases]
                for metric, values in sorted(metrics.items())]
        out.append(_table(rows, [group] + [f'case{case}' for case in cases]))
    if others:
        out.append(_table([[name, _format(figures[name])] for name in others],
                          ['figure', 'value']))

    rows = []
    missed = 0
    for name in sorted(figures):
        for target in _targets_of(name):
            met = target.check(figures[name])
            missed += not met
            rows.append([name, _format(figures[name]), f'{target.relation} {target.bound:g}',
                         'met' if met else 'MISSED'])
    if rows:
        out.append(_table(rows, ['target', 'value', 'bound', 'status']))
    return '\n\n'.join(out), missed


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--only', metavar='NAME', help='run one module (offline, bench_offline)')
    parser.add_argument('--output', default=DEFAULT_OUTPUT, help='results file (JSON)')
    args = parser.parse_args(argv)
    _block_matplotlib()
    _single_threaded_blas()
    names = _select(discover(), args.only)
    if not names:
        raise SystemExit(f'no {PREFIX}*.py module in {HERE}')
    load_before = os.getloadavg()[0]
    figures, elapsed, failed = run_modules(names)
    # Merged into what is there: `--only` and `soak.py` replace their own figures only.
    stored = {}
    if os.path.exists(args.output):
        with open(args.output, encoding='utf-8') as stream:
            stored = json.load(stream)
    stored.update(figures)
    with open(args.output, 'w', encoding='utf-8') as stream:
        json.dump(stored, stream, sort_keys=True, indent=2, allow_nan=False)
        stream.write('\n')
    text, missed = report(figures)
    print()
    print(text)
    print()
    for name, seconds in elapsed.items():
        print(f'{name}: {seconds:.1f} s')
    # Other jobs on this machine slow every figure down: the load says how quiet it was.
    threads = ', '.join(f'{name}={os.environ.get(name)}' for name in BLAS_THREAD_VARIABLES)
    print(f'BLAS threads: {threads}')
    print(f'load average (1 min) before {load_before:.2f}, after {os.getloadavg()[0]:.2f}')
    print(f'{len(figures)} figures written to {args.output}; {missed} target(s) missed')
    if failed:
        print(f'failed (no figures): {", ".join(failed)}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
