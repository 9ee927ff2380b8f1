"""
The JSON summary of a sweep: grid, settings, counts, best points per metric and files.

``SummaryCollector`` takes every row as the table is written (so it never holds the table):
it counts statuses and verdicts and keeps, for every numeric metric, the points with the lowest
and the highest value (the first one in index order on a tie). A metric with a better end
(``Metric.better``) names its best point: the one at that end among the points where V
decreases (verdict ``'decrease'``), since a point where it does not (``'violated'``, or
``'degraded'``: the sampled loop undoes the damping) is no candidate for tuning.
``SummaryCollector.to_json`` adds what only the caller knows (wall time, cluster, files, how
the run ended).

A grid with a ``rate`` or ``delay`` axis (the digital loop's) also gets ``loop_boundaries``: for
every value of the other axes, the lowest rate and the largest delay at which V still decreases
(verdict ``'decrease'``: the sampled check holds and the hold does not undo the damping). The
boundary is where the map's stable region ends: the lowest rate from which every higher rate of
the axis decreases, the largest delay up to which every smaller one does (None if even the
highest rate, or delay 0, does not; a point not computed ends the walk, as unknown).
"""

import json
import math
from typing import Dict, List, Optional, Sequence

from impact_sim_ros.sweeps.grid import base_value, DELAY, RATE
from impact_sim_ros.sweeps.metrics import METRICS
from impact_sim_ros.sweeps.points import STATUSES, SweepSpec
import numpy as np

# The boundary of each loop axis: its name in the summary and which end of the axis is safe.
BOUNDARIES = {RATE: ('lowest_rate', 'high'), DELAY: ('largest_delay', 'low')}
# Boundary lines the command prints (the summary has them all).
MAX_BOUNDARY_LINES = 40


def _json_number(value):
    """Return ``value`` for JSON: inf and NaN (which JSON lacks) become None."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class SummaryCollector:
    """Count and rank the rows of ``spec``'s table as they arrive (see the module docstring)."""

    def __init__(self, spec: SweepSpec):
        self.spec = spec
        self._column = {name: position for position, name in enumerate(spec.columns)}
        self.counts = dict.fromkeys(STATUSES, 0)
        self.verdicts: Dict[str, int] = {}
        self.rows = 0
        self._numeric = [entry for entry in METRICS
                         if not entry.categories and entry.name != 'violated_conditions']
        self.lowest: Dict[str, Optional[tuple]] = {entry.name: None for entry in self._numeric}
        self.highest: Dict[str, Optional[tuple]] = {entry.name: None for entry in self._numeric}
        # The same over the points where V decreases: a best point must be a stable one.
        self.best_low = dict.fromkeys(self.lowest)
        self.best_high = dict.fromkeys(self.highest)
        # Per point, whether V decreases (-1: not computed), for the loop axes' boundaries.
        self.decreasing = np.full(spec.size, -1, dtype=np.int8) if spec.digital else None

    def add(self, row: Sequence) -> None:
        """Take one table row."""
        self.rows += 1
        self.counts[row[self._column['status']]] += 1
        verdict = row[self._column['verdict']]
        if verdict is not None:
            self.verdicts[verdict] = self.verdicts.get(verdict, 0) + 1
        if self.decreasing is not None:
            self.decreasing[row[0]] = verdict == 'decrease'
        for entry in self._numeric:
            value = row[self._column[entry.name]]
            if value is None or (isinstance(value, float) and math.isnan(value)):
                continue
            self._keep(self.lowest, self.highest, entry.name, value, row[0])
            if verdict == 'decrease':
                self._keep(self.best_low, self.best_high, entry.name, value, row[0])

    @staticmethod
    def _keep(lowest, highest, name: str, value, index: int) -> None:
        low, high = lowest[name], highest[name]
        if low is None or value < low[0]:
            lowest[name] = (value, index)
        if high is None or value > high[0]:
            highest[name] = (value, index)

    def _point(self, found: Optional[tuple]) -> Optional[dict]:
        if found is None:
            return None
        value, index = found
        parameters = dict(zip(self.spec.grid.names, self.spec.grid.values(index)))
        return {'value': _json_number(value), 'index': index, 'parameters': parameters}

    def best(self) -> Dict[str, Optional[dict]]:
        """Return the best point where V decreases of every metric that has a better end."""
        return {entry.name: self._point(self.best_low[entry.name] if entry.better == 'lower'
                                        else self.best_high[entry.name])
                for entry in self._numeric if entry.better is not None}

    def loop_boundaries(self) -> Optional[Dict[str, List[dict]]]:
        """Return the boundary of every loop axis (module docstring); None without one."""
        if self.decreasing is None:
            return None
        grid = self.spec.grid
        flags = self.decreasing.reshape(grid.shape)
        boundaries = {}
        for position, axis in enumerate(grid.axes):
            if axis.name not in BOUNDARIES:
                continue
            key, safe = BOUNDARIES[axis.name]
            order = np.argsort(axis.values, kind='stable')
            if safe == 'high':
                order = order[::-1]
            others = [other for other in grid.axes if other is not axis]
            lines = np.moveaxis(flags, position, -1).reshape(-1, axis.count)
            entries = []
            for indices, line in zip(np.ndindex(*[other.count for other in others]), lines):
                value = None
                for index in order:
                    if line[index] != 1:
                        break
                    value = axis.values[index]
                entries.append({**{other.name: other.values[i]
                                   for other, i in zip(others, indices)}, key: value})
            boundaries[axis.name] = entries
        return boundaries

    def to_json(self, *, status: str, wall_time: float, cluster: str,
                files: Sequence[str], error: Optional[str] = None,
                extra: Optional[dict] = None) -> dict:
        """
        Return the summary as a JSON-ready dict.

        Parameters
        ----------
        status : str
            ``'complete'``, ``'interrupted'`` or ``'failed'``.
        wall_time : float
            Seconds from the first submitted batch to the last row written.
        cluster : str
            Where it ran (``Connection.description``).
        files : sequence of str
            Files written.
        error : str, optional
            Why it failed.
        extra : dict, optional
            More entries (e.g. batch statistics).

        """
        spec = self.spec
        settings = spec.settings
        base = spec.base
        summary = {
            'status': status,
            'error': error,
            'scenario': base.name,
            'base_parameters': {
                'plant': base.plant.to_dict(), 'controller': base.gains.to_dict(),
                'initial': {name: base_value(base, name)
                            for name in ('x1_0', 'v1_0', 'x2_0', 'v2_0')}},
            'grid': [{'name': axis.name, 'unit': axis.unit, 'start': axis.start,
                      'stop': axis.stop, 'count': axis.count, 'values': list(axis.values)}
                     for axis in spec.grid.axes],
            'settings': {'duration': settings.duration, 'control': settings.control,
                         # A rate axis gives each point its own rate.
                         'rate': None if RATE in spec.grid.names else settings.rate},
            'counts': {'points': spec.size, 'done': self.rows, **self.counts},
            'verdicts': dict(sorted(self.verdicts.items())),
            'wall_time': wall_time,
            'points_per_second': self.rows / wall_time if wall_time > 0.0 else None,
            'cluster': cluster,
            'best': self.best(),
            'range': {name: {'min': self._point(self.lowest[name]),
                             'max': self._point(self.highest[name])}
                      for name in self.lowest},
            'columns': {entry.name: {'unit': entry.unit, 'description': entry.description}
                        for entry in METRICS},
            'files': list(files),
        }
        boundaries = self.loop_boundaries()
        if boundaries is not None:
            summary['loop_boundaries'] = boundaries
        if extra:
            summary.update(extra)
        return summary


def write_summary(path: str, summary: dict) -> None:
    """Write ``summary`` as indented JSON (no NaN or infinity: they are None already)."""
    with open(path, 'w', encoding='utf-8') as stream:
        json.dump(summary, stream, indent=2, allow_nan=False)
        stream.write('\n')


def boundary_lines(summary: dict) -> List[str]:
    """Return one line per loop-axis boundary for the command's report (at most 40)."""
    lines = []
    for name, entries in summary.get('loop_boundaries', {}).items():
        key = BOUNDARIES[name][0]
        for entry in entries:
            where = ', '.join(f'{other} = {value:.6g}' for other, value in entry.items()
                              if other != key)
            value = entry[key]
            shown = 'none on the axis' if value is None else f'{value:.6g}'
            lines.append(f'{key.replace("_", " ")} where V decreases: {shown} at {where}')
    if len(lines) > MAX_BOUNDARY_LINES:
        more = len(lines) - MAX_BOUNDARY_LINES
        lines = lines[:MAX_BOUNDARY_LINES] + [f'... {more} more in the summary']
    return lines


def best_lines(summary: dict) -> List[str]:
    """Return one line per best point for the command's report."""
    lines = []
    for name, point in summary['best'].items():
        if point is None:
            continue
        where = ', '.join(f'{key} = {value:.6g}' for key, value in point['parameters'].items())
        value = point['value']
        shown = f'{value:.4g}' if value is not None else 'inf'
        lines.append(f'best {name}: {shown} at {where} (point {point["index"]})')
    return lines
