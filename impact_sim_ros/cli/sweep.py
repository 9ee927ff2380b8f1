"""
``impact-sim sweep``: a parameter study over a grid, each point simulated offline, on Dask.

The grid is the cartesian product of the ``--grid NAME=START:STOP:COUNT`` axes over the
scenario's parameters (``impact_sim_ros.sweeps.grid``). The points run in batches on a Dask
cluster: by default a ``LocalCluster`` of one worker process per core that this command starts
and stops, with ``--scheduler ADDRESS`` an existing cluster of any size (the same code). Rows
stream into ``DIR/sweep.csv`` in point order as batches finish; at the end come one heatmap
per metric and pair of axes and ``DIR/summary.json``. Ctrl-C (or SIGTERM) cancels the
batches, stops the cluster, keeps the rows written and writes the summary (which counts exactly
the rows the table has); exit code 130. The study itself is
``impact_sim_ros.sweeps.study.sweep``: this verb turns the arguments into its options and
prints its result.
"""

import argparse
import os
import sys
from typing import Dict, List

from impact_sim_ros.cli import (
    add_scenario_arguments, default_run_folder, positive_float, prepare_output, scenario_from_args)
from impact_sim_ros.errors import ClusterError, CommandError, ParameterError
from impact_sim_ros.model.simulation import CONTROL_MODES
from impact_sim_ros.plotting.heatmap import write_heatmaps
from impact_sim_ros.sweeps.cluster import default_workers
from impact_sim_ros.sweeps.grid import check_loop_axes, Grid, PARAMETERS, parse_axis
from impact_sim_ros.sweeps.metrics import HEATMAP_METRICS, METRICS
from impact_sim_ros.sweeps.points import DEFAULT_DURATION, DEFAULT_RATE, Settings, SweepSpec
from impact_sim_ros.sweeps.slices import slice_indices
from impact_sim_ros.sweeps.study import check_folder, heatmap_metrics, SUMMARY_FILE, sweep
from impact_sim_ros.sweeps.study import SweepResult, TABLE_FILE
from impact_sim_ros.sweeps.summary import best_lines, boundary_lines

NAME = 'sweep'
NO_HEATMAPS = 'none'
INTERRUPTED = 130
FAILED = 1

DESCRIPTION = f"""\
Simulate the closed loop at every point of a grid over plant, controller or initial-state
parameters and map where it settles fast, where it chatters and where V stops decreasing.
Each --grid NAME=START:STOP:COUNT adds an axis of COUNT evenly spaced values from START to
STOP (both included); two or more axes are needed. Parameters: {', '.join(
    f'{name} [{parameter.unit}]' for name, parameter in PARAMETERS.items())}. The last two are
the digital loop's, with --control sampled: rate, the controller's sample rate (instead of
--rate), and delay, the whole ticks from a state to the tick that first holds the command
answering it (0: lockstep; 1: the best a realtime loop does); the summary names, for every
value of the other axes, the lowest rate and the largest delay at which V still decreases.

The points run in batches on Dask: a local cluster of --workers processes (default one per
core) started and stopped here, or the existing cluster of --scheduler. Written to DIR:
{TABLE_FILE} (one row per point in point order: index, the axis values, status ok | invalid |
failed, error, and the metrics below), one heatmap-METRIC-X-Y.png per metric and pair of axes
(the other axes at their first value or --slice) and {SUMMARY_FILE}. A point whose parameters
are invalid (e.g. m1 <= 0) is recorded with its error. Ctrl-C stops cleanly: the rows written
stay, and the summary says so.

metrics: {'; '.join(f'{entry.label}: {entry.description}' for entry in METRICS)}."""


def _axis(text: str):
    try:
        return parse_axis(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


_axis.__name__ = 'NAME=START:STOP:COUNT'


def _slice(text: str):
    name, equals, value = text.partition('=')
    if not equals or not name.strip():
        raise argparse.ArgumentTypeError(f'{text!r}: expected NAME=VALUE')
    try:
        number = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text}: {value!r} is not a number') from None
    return name.strip(), number


_slice.__name__ = 'NAME=VALUE'


def _metric_list(text: str) -> List[str]:
    names = [name.strip() for name in text.split(',') if name.strip()]
    if names == [NO_HEATMAPS]:
        return []
    try:
        # To the library no names means no heatmaps; here it is a typo: an empty name.
        return heatmap_metrics(names or [''])
    except ParameterError as error:
        raise argparse.ArgumentTypeError(f'{text!r}: {error} or {NO_HEATMAPS}') from None


_metric_list.__name__ = 'NAME[,NAME...]'


def _workers(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be an integer >= 1, got {text!r}')
    return value


_workers.__name__ = 'worker count'


def add_parser(subparsers):
    """Add the ``sweep`` sub-parser to ``subparsers`` and return it."""
    parser = subparsers.add_parser(
        NAME, help='parameter study over a grid, on Dask (heatmaps, table, summary)',
        description=DESCRIPTION)
    add_scenario_arguments(parser, ' (the base scenario; the grid replaces its values)')
    parser.add_argument(
        '--grid', type=_axis, action='append', required=True, metavar='NAME=START:STOP:COUNT',
        help='an axis: COUNT values from START to STOP; give it once per axis (at least 2); '
             'points are ordered row-major, the last axis fastest')
    parser.add_argument(
        '--duration', type=positive_float('s'), default=DEFAULT_DURATION, metavar='S',
        help=f'simulated time per point [s] (default {DEFAULT_DURATION:g})')
    parser.add_argument(
        '--control', choices=CONTROL_MODES, default='continuous',
        help='control law (3) evaluated continuously, or sampled and held at --rate '
             '(default continuous)')
    parser.add_argument(
        '--rate', type=positive_float('Hz'), metavar='HZ',
        help=f'rate of the samples the metrics are computed from [Hz]; with --control sampled '
             f'also the controller rate (default {DEFAULT_RATE:g}; not with a rate axis)')
    parser.add_argument(
        '--metrics', type=_metric_list, metavar='NAME[,NAME...]',
        help=f'metrics to draw heatmaps of, or {NO_HEATMAPS} (default all: '
             f'{", ".join(HEATMAP_METRICS)}); the table always has every metric')
    parser.add_argument(
        '--slice', type=_slice, action='append', default=[], metavar='NAME=VALUE',
        help='hold axis NAME at VALUE (one of its values) in the heatmaps of the pairs it is '
             'not in (default: its first value)')
    parser.add_argument(
        '--out', metavar='DIR',
        help='output folder, created with its parents; must not hold a sweep already '
             '(default: a new folder runs/YYYYmmdd-HHMMSS-sweep-NAME, NAME the case or the '
             'parameter file)')
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        '--workers', type=_workers, metavar='N',
        help=f'worker processes of the local Dask cluster (default one per core, here '
             f'{default_workers()})')
    where.add_argument(
        '--scheduler', metavar='ADDRESS',
        help='run on the existing Dask cluster of this scheduler, e.g. tcp://host:8786; its '
             'workers must have impact_sim_ros installed; it is left running')
    parser.add_argument(
        '--batch-size', type=_workers, metavar='N',
        help='points per task (default: sized to about 1 s of work from the measured speed)')
    parser.add_argument(
        '--no-progress', action='store_true',
        help='no progress bar (it is shown on stderr when that is a terminal)')
    return parser


def _grid(args) -> Grid:
    try:
        grid = Grid(tuple(args.grid))
        check_loop_axes(grid, args.control, rate_given=args.rate is not None)
    except ValueError as error:
        raise CommandError(f'--grid: {error}') from None
    return grid


def _held(args, grid: Grid) -> Dict[str, float]:
    slices = {}
    for name, value in args.slice:
        if name in slices:
            raise CommandError(f'--slice {name}: given more than once')
        slices[name] = value
    try:
        slice_indices(grid, slices)
    except ValueError as error:
        raise CommandError(f'--slice: {error}') from None
    return slices


def _folder(args, name: str) -> str:
    folder = args.out if args.out is not None else default_run_folder(f'sweep-{name}')
    if not folder:
        raise CommandError('--out: empty folder name')
    try:
        check_folder(folder)
    except ParameterError as error:
        raise CommandError(f'--out {error}') from None
    prepare_output(os.path.join(folder, TABLE_FILE), '--out')
    return folder


def _progress_bar(args, total: int):
    from tqdm import tqdm
    # disable=None: shown only when stderr is a terminal.
    return tqdm(total=total, unit='pt', desc='points', file=sys.stderr, smoothing=0.1,
                dynamic_ncols=True, disable=True if args.no_progress else None)


def _describe(spec: SweepSpec) -> str:
    settings = spec.settings
    axes = ' x '.join(f'{axis.name} {axis.count}' for axis in spec.grid.axes)
    control = settings.control
    rate = "each point's rate" if 'rate' in spec.grid.names else f'{settings.rate:g} Hz'
    if control == 'sampled':
        control += f' ({rate})'
    return (f'{spec.base.name}: {axes} = {spec.size} points, {control} control, '
            f'{settings.duration:g} s each, metrics from samples at {rate}')


def run(args) -> int:
    """Carry out ``impact-sim sweep`` (see the module docstring) and return the exit code."""
    grid = _grid(args)
    held = _held(args, grid)
    settings = Settings(duration=args.duration, control=args.control,
                        rate=DEFAULT_RATE if args.rate is None else args.rate)
    scenario = scenario_from_args(args)
    folder = _folder(args, scenario.name)
    bar = _progress_bar(args, grid.size)
    try:
        result = sweep(scenario, grid, folder=folder, settings=settings, workers=args.workers,
                       scheduler=args.scheduler, batch_size=args.batch_size,
                       metrics=args.metrics, held=held, draw=write_heatmaps,
                       on_progress=bar.update)
    except ClusterError as failure:
        raise CommandError(f'--scheduler {args.scheduler}: {failure}') from None
    finally:
        bar.close()
    return _report(args.handler_prog, result)


def _report(prog: str, result: SweepResult) -> int:
    """Print how the sweep ended (stderr unless complete) and return the exit code."""
    kept = (f'{result.rows} of {result.spec.size} points written to {result.table}'
            if result.table is not None else 'no point computed')
    if result.status == 'interrupted':
        print(f'{prog}: interrupted: {kept}; summary in {result.summary_path}', file=sys.stderr)
        return INTERRUPTED
    if result.status == 'failed':
        print(f'{prog}: error: {result.error}; {kept}', file=sys.stderr)
        return FAILED
    counts = result.summary['counts']
    wall_time = result.wall_time
    rate = result.rows / wall_time if wall_time > 0.0 else float('inf')
    verdicts = ', '.join(f'{name} {count}' for name, count in result.summary['verdicts'].items())
    lines = [
        f'sweep:          {_describe(result.spec)}',
        f'cluster:        {result.cluster} (started in {result.startup_seconds:.3g} s)',
        f'points:         {result.rows} done: {counts["ok"]} ok, {counts["invalid"]} '
        f'invalid, {counts["failed"]} failed',
        f'verdicts:       {verdicts or "none"}',
        f'wall time:      {wall_time:.3g} s ({rate:.3g} points/s)',
    ]
    lines += [f'                {line}' for line in best_lines(result.summary)]
    lines += [f'                {line}' for line in boundary_lines(result.summary)]
    heatmaps = result.heatmaps
    lines += [f'wrote:          {path}' for path in result.files if path not in heatmaps]
    if heatmaps:
        folder = os.path.dirname(heatmaps[0])
        lines.append(f'wrote:          {len(heatmaps)} heatmap(s) '
                     f'{os.path.join(folder, "heatmap-*.png")}')
    print('\n'.join(lines))
    return 0
