"""
The cells of a sweep's heatmaps: for every pair of axes, the slice where the other axes are held.

``HeatmapCollector`` takes every row as the table is written and keeps only the cells of each
pair's slice (the points whose other axes sit at the slice's indices), so a grid of any size
needs only ``count_x x count_y`` numbers per pair and metric. ``slice_indices`` turns the
values the other axes are held at (``--slice``) into their indices. The drawing is
``impact_sim_ros.plotting.heatmap``'s; this module needs no matplotlib.
"""

from dataclasses import dataclass
import itertools
import math
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

from impact_sim_ros.sweeps.grid import Axis, Grid
from impact_sim_ros.sweeps.metrics import Metric, metric
import numpy as np


@dataclass(frozen=True)
class PairSlice:
    """The cells of one pair of axes: x and y by position in the grid, the rest fixed."""

    x: int
    y: int
    fixed: Tuple[Tuple[int, int], ...]  # (axis position, value index) of every other axis

    def cell(self, indices: Sequence[int]) -> Optional[Tuple[int, int]]:
        """Return ``(row, column)`` of a point in this slice, None if it is outside."""
        for position, index in self.fixed:
            if indices[position] != index:
                return None
        return indices[self.y], indices[self.x]


def slice_indices(grid: Grid, slices: Mapping[str, float]) -> Dict[str, int]:
    """
    Return the index each axis is held at when it is not drawn (0 unless ``slices`` says).

    Raises
    ------
    ValueError
        If a name is no axis or a value is not on its axis.

    """
    held = {axis.name: 0 for axis in grid.axes}
    for name, value in slices.items():
        held[name] = grid.axis(name).position(value)
    return held


class HeatmapCollector:
    """
    Keep the heatmap cells of ``metrics`` for every pair of axes as rows arrive.

    Parameters
    ----------
    grid : Grid
        The sweep's grid.
    columns : sequence of str
        Table columns (the rows are tuples in this order).
    metrics : sequence of str
        Metric names to draw (``metrics.HEATMAP_METRICS`` entries).
    held : mapping of str to int
        Index each axis is held at outside its pairs (``slice_indices``).

    """

    def __init__(self, grid: Grid, columns: Sequence[str], metrics: Sequence[str],
                 held: Mapping[str, int]):
        self.grid = grid
        self.metrics: List[Metric] = [metric(name) for name in metrics]
        self.held = dict(held)
        self._column = {name: position for position, name in enumerate(columns)}
        self.pairs: List[PairSlice] = []
        for x, y in itertools.combinations(range(len(grid.axes)), 2):
            fixed = tuple((position, self.held[axis.name])
                          for position, axis in enumerate(grid.axes) if position not in (x, y))
            self.pairs.append(PairSlice(x, y, fixed))
        self.values: Dict[Tuple[int, str], np.ndarray] = {}
        self.errors: Dict[int, np.ndarray] = {}
        for number, pair in enumerate(self.pairs):
            shape = (grid.axes[pair.y].count, grid.axes[pair.x].count)
            self.errors[number] = np.zeros(shape, dtype=bool)
            for entry in self.metrics:
                self.values[number, entry.name] = np.full(shape, np.nan)

    def _number(self, entry: Metric, value) -> float:
        if value is None or value == '':
            return math.nan
        if entry.categories:
            return float(entry.categories.index(value))
        return float(value)

    def add(self, row: Sequence) -> None:
        """Take one table row."""
        indices = self.grid.indices(row[0])
        failed = row[self._column['status']] != 'ok'
        for number, pair in enumerate(self.pairs):
            cell = pair.cell(indices)
            if cell is None:
                continue
            self.errors[number][cell] = failed
            for entry in self.metrics:
                self.values[number, entry.name][cell] = self._number(
                    entry, row[self._column[entry.name]])

    def pair_axes(self, number: int) -> Tuple[Axis, Axis]:
        pair = self.pairs[number]
        return self.grid.axes[pair.x], self.grid.axes[pair.y]

    def held_text(self, number: int) -> str:
        """Describe where the other axes are held, e.g. ``'k2 = 300 N/m'`` ('' if none)."""
        parts = []
        for position, index in self.pairs[number].fixed:
            axis = self.grid.axes[position]
            parts.append(f'{axis.name} = {axis.values[index]:.6g} {axis.unit}')
        return ', '.join(parts)
