"""
Sweep benchmark: points per second on Dask with 1 and 2 workers against a plain loop.

``run()`` returns figures named ``sweep.*`` (see ``run_all.py`` for the targets). The grid is
the issue's: 20 x 20 points (Kv 0..6 N s/m, p 0..1 s/m) of 20 s case-3 simulations in
continuous control, metrics from 1 kHz samples, as ``impact-sim sweep`` runs them. The same
400 points are computed three ways in this one run, each writing the same CSV table:

- ``loop``: ``points.evaluate_batch`` called in a plain loop (the baseline), in a process of
  its own that does nothing else, as a Dask worker process does (in this process the two
  clusters' scheduler, nanny and client threads would take the GIL from the loop);
- ``dask_1`` and ``dask_2``: ``BatchRunner`` on a ``LocalCluster`` of 1 and 2 worker
  processes (one thread each), the command's own path, batches sized adaptively.

Cluster start-up and the workers' first imports are one-off costs, not per-point ones: both
clusters are started and warmed up with one point per worker before any clock starts. Other
jobs on this shared machine slow some runs by a factor of 2 or 3, so the three ways are timed
in ``ROUNDS`` interleaved rounds (the order rotating) and each figure takes its fastest round,
the one least disturbed. The figures:

- ``sweep.<way>.points_per_s`` and ``sweep.<way>.s``;
- ``sweep.scaling_2_vs_1_workers``: the 2-worker rate over the 1-worker rate (the issue's
  target is at least 1.8 on 2 cores);
- ``sweep.dask_overhead_vs_loop``: ``(t_dask_1 - t_loop) / t_loop``, the per-point overhead of
  the Dask path as a fraction of a point's cost (target under 5 %), and
  ``sweep.dask_overhead_ms_per_point`` the same in ms;
- ``sweep.dask_1.overhead_vs_compute``: the 1-worker wall time over the worker's own compute
  time of the same points, minus 1 (scheduling, transfers, waiting), from one run and so
  hardly touched by the load;
- ``sweep.<way>.cpu_s`` and ``sweep.dask_1.cpu_overhead_vs_loop``: the CPU time of every
  process involved (for Dask the workers and this one, which runs the scheduler and the
  client), which other jobs disturb less than the wall time;
- ``sweep.tables_identical``: 1 if the three tables are the same bytes;
- ``sweep.pure_python.points_per_s``: the plain loop over the first ``PURE_PYTHON_POINTS``
  points with the kernel not compiled (``NUMBA_DISABLE_JIT=1``, the debugging path), and
  ``sweep.loop_speedup_vs_pure_python`` / ``sweep.dask_2_speedup_vs_pure_python``: the
  compiled loop's and the 2-worker rate over it;
- ``sweep.load_average_*``: the 1-minute load before and after. The machine is shared: other
  jobs slow the 2-worker run most (it needs both cores), so read the scaling with the load.
"""

from contextlib import closing, contextmanager
import filecmp
import itertools
import multiprocessing
import os
import tempfile
import time
from typing import Dict, Tuple

from impact_sim_ros.model.scenario import preset
from impact_sim_ros.sweeps.cluster import connect
from impact_sim_ros.sweeps.grid import Grid, parse_axis
from impact_sim_ros.sweeps.points import evaluate_batch, Settings, SweepSpec
from impact_sim_ros.sweeps.runner import BatchRunner, serial_batches
from impact_sim_ros.sweeps.table import TableWriter

AXES = ('Kv=0:6:20', 'p=0:1:20')
DURATION = 20.0
RATE = 1000.0
ROUNDS = 3
PURE_PYTHON_POINTS = 10


def _spec() -> SweepSpec:
    return SweepSpec(base=preset(3), grid=Grid(tuple(parse_axis(axis) for axis in AXES)),
                     settings=Settings(duration=DURATION, control='continuous', rate=RATE))


def _write(batches, path: str, spec: SweepSpec) -> float:
    """Write every batch to ``path``; return the wall time from the first request [s]."""
    start = time.perf_counter()
    with TableWriter(path, spec.columns) as writer:
        for batch in batches:
            writer.write(batch.rows)
    return time.perf_counter() - start


def _cpu() -> float:
    """Return the CPU time this process has used [s]."""
    times = os.times()
    return times.user + times.system


def _loop(spec: SweepSpec, path: str) -> Tuple[float, float]:
    """Time the plain loop (run in the baseline's own process); return (wall, CPU) [s]."""
    cpu = _cpu()
    elapsed = _write(serial_batches(spec, batch_size=1), path, spec)
    return elapsed, _cpu() - cpu


def _pure_python_loop(spec: SweepSpec, path: str) -> float:
    """Time the first ``PURE_PYTHON_POINTS`` points in a loop; return the wall time [s]."""
    return _write(itertools.islice(serial_batches(spec, batch_size=1), PURE_PYTHON_POINTS), path,
                  spec)


@contextmanager
def _pure_python_pool(context):
    """Yield a pool of one process in which numba compiles nothing (read at its import)."""
    os.environ['NUMBA_DISABLE_JIT'] = '1'
    try:
        pool = context.Pool(1)
    finally:
        del os.environ['NUMBA_DISABLE_JIT']
    with pool:
        yield pool


def _dask(connection, spec: SweepSpec, path: str) -> Tuple[float, float, float]:
    """Time the sweep on ``connection``; return (wall, worker compute, CPU of all) [s]."""
    client = connection.client
    runner = BatchRunner(client, spec, connection.threads)
    cpu = sum(client.run(_cpu).values()) + _cpu()
    with closing(runner.batches()) as batches:
        elapsed = _write(batches, path, spec)
    cpu = sum(client.run(_cpu).values()) + _cpu() - cpu
    return elapsed, runner.compute_seconds, cpu


def _warm(connection, spec: SweepSpec, workers: int) -> None:
    # One point per worker: the imports and first calls are start-up, not per-point, costs.
    connection.client.gather([connection.client.submit(evaluate_batch, spec, 0, 1, pure=False)
                              for _ in range(workers)])


def run() -> Dict[str, float]:
    """Time the 20 x 20 grid in a loop and on 1 and 2 Dask workers (see the docstring)."""
    spec = _spec()
    figures: Dict[str, float] = {'sweep.points': spec.size, 'sweep.rounds': ROUNDS,
                                 'sweep.load_average_before': os.getloadavg()[0]}
    ways = ('loop', 'dask_1', 'dask_2')
    seconds = {way: [] for way in ways}
    cpu = {way: [] for way in ways}
    compute = []
    identical = True
    context = multiprocessing.get_context('spawn')
    with tempfile.TemporaryDirectory(prefix='bench_sweep_') as folder, \
            context.Pool(1) as baseline, connect(workers=1) as one, connect(workers=2) as two:
        baseline.apply(evaluate_batch, (spec, 0, 1))
        _warm(one, spec, 1)
        _warm(two, spec, 2)
        reference = os.path.join(folder, 'reference.csv')
        for number in range(ROUNDS):
            for way in ways[number % len(ways):] + ways[:number % len(ways)]:
                path = os.path.join(folder, f'{way}-{number}.csv')
                if way == 'loop':
                    elapsed, used = baseline.apply(_loop, (spec, path))
                else:
                    elapsed, worker, used = _dask(one if way == 'dask_1' else two, spec, path)
                    if way == 'dask_1':
                        compute.append(elapsed / worker - 1.0)
                seconds[way].append(elapsed)
                cpu[way].append(used)
                if not os.path.exists(reference):
                    os.rename(path, reference)
                else:
                    identical = identical and filecmp.cmp(reference, path, shallow=False)
    best = {way: min(times) for way, times in seconds.items()}
    for way, elapsed in best.items():
        figures[f'sweep.{way}.s'] = elapsed
        figures[f'sweep.{way}.points_per_s'] = spec.size / elapsed
        figures[f'sweep.{way}.s_slowest_round'] = max(seconds[way])
    figures['sweep.scaling_2_vs_1_workers'] = best['dask_1'] / best['dask_2']
    figures['sweep.dask_overhead_vs_loop'] = (best['dask_1'] - best['loop']) / best['loop']
    figures['sweep.dask_overhead_ms_per_point'] = 1e3 * (best['dask_1'] - best['loop']) / (
        spec.size)
    figures['sweep.dask_1.overhead_vs_compute'] = min(compute)
    for way in ways:
        figures[f'sweep.{way}.cpu_s'] = min(cpu[way])
    figures['sweep.dask_1.cpu_overhead_vs_loop'] = min(cpu['dask_1']) / min(cpu['loop']) - 1.0
    figures['sweep.tables_identical'] = int(identical)
    with tempfile.TemporaryDirectory(prefix='bench_sweep_') as folder, \
            _pure_python_pool(context) as pure:
        pure.apply(evaluate_batch, (spec, 0, 1))
        elapsed = pure.apply(_pure_python_loop, (spec, os.path.join(folder, 'pure.csv')))
    pure_rate = PURE_PYTHON_POINTS / elapsed
    figures['sweep.pure_python.points_per_s'] = pure_rate
    figures['sweep.loop_speedup_vs_pure_python'] = figures['sweep.loop.points_per_s'] / pure_rate
    figures['sweep.dask_2_speedup_vs_pure_python'] = (
        figures['sweep.dask_2.points_per_s'] / pure_rate)
    figures['sweep.load_average_after'] = os.getloadavg()[0]
    return figures
