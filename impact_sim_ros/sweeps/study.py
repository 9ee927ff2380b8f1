"""
A parameter study from start to end: ``sweep(scenario, grid, folder=...)``.

The points of the grid run in batches on a Dask cluster (``cluster.connect``: a local one
started and stopped here, or an existing scheduler); their rows stream into ``FOLDER/sweep.csv``
in point order as batches come back (``runner``, ``table``), and into the summary and the
heatmap cells (``summary``, ``slices``). When every point is done, the caller's ``draw``
(``impact_sim_ros.plotting.heatmap.write_heatmaps`` for ``impact-sim sweep``) draws the heatmaps;
this layer draws nothing, since plotting sits above it. ``FOLDER/summary.json`` is written
however the study ends.

SIGINT and SIGTERM stop the study at once (``signals.StopSignals``, at every signal, so that a
second one also cuts the cluster's shutdown short), except while a batch's rows are being
written: the table, the summary and the heatmap cells always hold the same whole rows. The
rows written stay, and the result says ``'interrupted'``.
"""

from contextlib import closing
from dataclasses import dataclass, field
import os
import time
from typing import Callable, Dict, List, Mapping, Optional, Sequence

from impact_sim_ros.errors import ClusterError, ParameterError, SweepError
from impact_sim_ros.signals import StopSignals
from impact_sim_ros.sweeps.cluster import connect
from impact_sim_ros.sweeps.grid import Grid
from impact_sim_ros.sweeps.metrics import HEATMAP_METRICS, metric
from impact_sim_ros.sweeps.points import Settings, SweepSpec
from impact_sim_ros.sweeps.runner import BatchRunner
from impact_sim_ros.sweeps.slices import HeatmapCollector, slice_indices
from impact_sim_ros.sweeps.summary import SummaryCollector, write_summary
from impact_sim_ros.sweeps.table import TableWriter

TABLE_FILE = 'sweep.csv'
SUMMARY_FILE = 'summary.json'


@dataclass(frozen=True)
class SweepResult:
    """
    How a study ended and what it wrote.

    Attributes
    ----------
    status : {'complete', 'interrupted', 'failed'}
        Every point done; stopped by SIGINT or SIGTERM; stopped by an error (``error``).
    error : str or None
        Why it failed (one line).
    spec : SweepSpec
        The base scenario, the grid and the settings.
    folder : str
        Where the files are.
    table : str or None
        The CSV table, None if the cluster never came up (no point computed).
    summary_path : str
        ``summary.json``, written however the study ended.
    summary : dict
        What ``summary.json`` holds.
    files : list of str
        Every file written: the table, the heatmaps (only when complete) and the summary.
    rows : int
        Points done, i.e. rows in the table.
    wall_time : float
        Seconds from the first batch submitted to the last row written (0 if none).
    startup_seconds : float or None
        Seconds the cluster took to come up (None if it did not).
    cluster : str
        Where it ran, e.g. ``'local cluster, 2 worker(s)'``; ``'not started'`` if nowhere.

    """

    status: str
    error: Optional[str]
    spec: SweepSpec
    folder: str
    table: Optional[str]
    summary_path: str
    summary: dict
    files: List[str]
    rows: int
    wall_time: float
    startup_seconds: Optional[float]
    cluster: str

    @property
    def heatmaps(self) -> List[str]:
        """Return the heatmap PNGs among ``files``."""
        return [path for path in self.files if os.path.basename(path).startswith('heatmap-')]


@dataclass
class _Progress:
    """What a study has got to: filled in as it goes, read however it ends."""

    started: float = field(default_factory=time.perf_counter)
    began: Optional[float] = None
    description: str = 'not started'
    writer: Optional[TableWriter] = None
    runner: Optional[BatchRunner] = None


def check_folder(folder: str) -> None:
    """
    Refuse an empty folder name, or a folder that holds a sweep already.

    Raises
    ------
    ParameterError
        Naming the folder and the file found in it.

    """
    if not folder:
        raise ParameterError('empty folder name')
    for used in (TABLE_FILE, SUMMARY_FILE):
        if os.path.isdir(folder) and os.path.lexists(os.path.join(folder, used)):
            raise ParameterError(f'{folder}: holds a sweep already ({used}); choose a new '
                                 'folder')


def heatmap_metrics(names: Optional[Sequence[str]], control: str = 'sampled') -> List[str]:
    """
    Return the metrics to draw: ``names``, or every heatmap metric when None.

    By default a sweep in continuous control draws no map of a metric that only sampled
    control has (``Metric.sampled``: the hold's): it would be empty.

    Raises
    ------
    ParameterError
        If a name is no entry of ``metrics.HEATMAP_METRICS``.

    """
    if names is None:
        return [name for name in HEATMAP_METRICS
                if control == 'sampled' or not metric(name).sampled]
    unknown = [name for name in names if name not in HEATMAP_METRICS]
    if unknown:
        listed = ', '.join(name for name in unknown if name) or '(none given)'
        raise ParameterError(f'unknown metric(s) {listed}; valid: '
                             f'{", ".join(HEATMAP_METRICS)}')
    return list(names)


def _interrupt(number: int) -> KeyboardInterrupt:
    # Every signal: a second Ctrl-C also cuts the cluster's shutdown short.
    return KeyboardInterrupt()


def _compute(spec: SweepSpec, progress: _Progress, collectors, table_path: str, *,
             workers: Optional[int], scheduler: Optional[str], batch_size: Optional[int],
             on_progress: Optional[Callable[[int], None]]) -> None:
    """Run every batch into the table and ``collectors``; the caller handles how it ends."""
    try:
        with StopSignals(raise_as=_interrupt, every=True) as interrupts, connect(
                workers=workers, scheduler=scheduler) as connection:
            progress.description = connection.description
            progress.writer = TableWriter(table_path, spec.columns)
            progress.began = time.perf_counter()
            progress.runner = BatchRunner(connection.client, spec, connection.threads,
                                          batch_size=batch_size, on_finished=on_progress)
            with closing(progress.runner.batches()) as batches:
                for batch in batches:
                    with interrupts.deferred():
                        progress.writer.write(batch.rows)
                        for row in batch.rows:
                            for collector in collectors:
                                collector.add(row)
    finally:
        if progress.writer is not None:
            progress.writer.close()


def _extra(progress: _Progress, ended: float, grid: Grid, held: Mapping[str, int]) -> dict:
    """Return the summary's entries about the run itself (batches, times, the slice)."""
    runner, began, started = progress.runner, progress.began, progress.started
    return {
        'total_seconds': ended - started,
        'startup_seconds': (began - started) if began is not None else None,
        'batches': runner.submitted if runner is not None else 0,
        'retried_batches': runner.retries if runner is not None else 0,
        'compute_seconds': runner.compute_seconds if runner is not None else 0.0,
        'heatmap_slice': {name: grid.axis(name).values[index] for name, index in held.items()},
    }


def sweep(scenario, grid: Grid, *, folder: str, settings: Optional[Settings] = None,
          workers: Optional[int] = None, scheduler: Optional[str] = None,
          batch_size: Optional[int] = None, metrics: Optional[Sequence[str]] = None,
          held: Optional[Mapping[str, float]] = None,
          draw: Optional[Callable[[HeatmapCollector, str], List[str]]] = None,
          on_progress: Optional[Callable[[int], None]] = None) -> SweepResult:
    """
    Simulate ``scenario`` at every point of ``grid`` on Dask; write the table and the summary.

    Parameters
    ----------
    scenario : impact_sim_ros.model.scenario.Scenario
        The base scenario; each point replaces the values of the grid's axes.
    grid : Grid
        Two or more axes: ``Grid.parse(['Kv=0:6:13', 'p=0:1:11'])``, or
        ``Grid((Axis('Kv', 0.0, 6.0, 13), Axis('p', 0.0, 1.0, 11)))``.
    folder : str
        Output folder, created with its parents; must not hold a sweep already.
    settings : Settings, optional
        Simulated time, control law and sample rate of each point (default ``Settings()``:
        20 s, continuous control, 1 kHz).
    workers : int, optional
        Worker processes of the local cluster started here (default one per core).
    scheduler : str, optional
        Address of an existing Dask scheduler instead, e.g. ``'tcp://host:8786'``; left
        running. Not with ``workers``.
    batch_size : int, optional
        Points per task (default: sized to about 1 s of work).
    metrics : sequence of str, optional
        Metrics to draw heatmaps of (default all of ``metrics.HEATMAP_METRICS``).
    held : mapping of str to float, optional
        Value each axis is held at in the heatmaps of the pairs it is not in (default its
        first value).
    draw : callable, optional
        ``(collector, folder) -> paths`` drawing the heatmaps once every point is done, e.g.
        ``impact_sim_ros.plotting.heatmap.write_heatmaps``; None: no heatmaps.
    on_progress : callable, optional
        Called with the number of points of each batch that finishes (a progress bar).

    Returns
    -------
    SweepResult
        How it ended (``'complete'``, ``'interrupted'`` or ``'failed'``) and what it wrote.

    Raises
    ------
    ParameterError
        For a bad folder, metric or held value, before anything is written.
    ClusterError
        If ``scheduler`` cannot be reached (nothing is written); a local cluster that cannot
        start is a ``'failed'`` result instead.

    Examples
    --------
    A 4 x 3 grid of 2 s points of case 3 on two local workers, with the heatmaps:

    >>> from impact_sim_ros.model.scenario import preset
    >>> from impact_sim_ros.plotting.heatmap import write_heatmaps
    >>> from impact_sim_ros.sweeps.grid import Grid
    >>> from impact_sim_ros.sweeps.points import Settings
    >>> from impact_sim_ros.sweeps.study import sweep
    >>> result = sweep(preset(3), Grid.parse(['Kv=0:6:4', 'p=0:1:3']), folder='runs/kv-p',
    ...                settings=Settings(duration=2.0), workers=2,
    ...                draw=write_heatmaps)  # doctest: +SKIP
    >>> result.status, result.rows, result.table  # doctest: +SKIP
    ('complete', 12, 'runs/kv-p/sweep.csv')
    >>> result.summary['best']['V_ratio']['parameters']  # doctest: +SKIP
    {'Kv': 6.0, 'p': 1.0}

    """
    spec = SweepSpec(base=scenario, grid=grid, settings=settings or Settings())
    try:
        indices = slice_indices(grid, held or {})
    except ValueError as error:
        raise ParameterError(f'held: {error}') from None
    drawn = heatmap_metrics(metrics, spec.settings.control)
    heatmaps = HeatmapCollector(grid, spec.columns, drawn, indices)
    check_folder(folder)
    os.makedirs(folder, exist_ok=True)
    table_path = os.path.join(folder, TABLE_FILE)
    summary = SummaryCollector(spec)
    progress = _Progress()
    status, error = 'complete', None
    try:
        _compute(spec, progress, (summary, heatmaps), table_path, workers=workers,
                 scheduler=scheduler, batch_size=batch_size, on_progress=on_progress)
    except KeyboardInterrupt:
        status = 'interrupted'
    except ClusterError as failure:
        if scheduler is not None:
            raise
        status, error = 'failed', str(failure)
    except SweepError as failure:
        status, error = 'failed', str(failure)
    ended = time.perf_counter()
    files = [table_path] if progress.writer is not None else []
    if status == 'complete' and draw is not None:
        files += draw(heatmaps, folder)
    return _finish(spec, folder, status, error, summary, progress, ended, files,
                   _extra(progress, ended, grid, indices))


def _finish(spec: SweepSpec, folder: str, status: str, error: Optional[str],
            summary: SummaryCollector, progress: _Progress, ended: float, files: List[str],
            extra: Dict[str, object]) -> SweepResult:
    """Write ``summary.json`` and return the result."""
    began = progress.began
    wall_time = ended - began if began is not None else 0.0
    summary_path = os.path.join(folder, SUMMARY_FILE)
    result = summary.to_json(status=status, wall_time=wall_time, cluster=progress.description,
                             files=files + [summary_path], error=error, extra=extra)
    write_summary(summary_path, result)
    return SweepResult(
        status=status, error=error, spec=spec, folder=folder,
        table=progress.writer.path if progress.writer is not None else None,
        summary_path=summary_path, summary=result, files=files + [summary_path],
        rows=summary.rows, wall_time=wall_time,
        startup_seconds=(began - progress.started) if began is not None else None,
        cluster=progress.description)
