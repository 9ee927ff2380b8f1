"""
Heatmaps of a sweep: one PNG per metric and pair of axes, the other axes held at a slice.

``HeatmapCollector`` takes every row as the table is written and keeps only the cells of each
pair's slice (the points whose other axes sit at the slice's indices), so a grid of any size
needs only ``count_x x count_y`` numbers per pair and metric. ``write_heatmaps`` then draws them
with matplotlib's object-oriented API on the Agg canvas (no pyplot, no GUI backend):

- x is the pair's first axis as given on the command line, y the second; each cell is one
  point, labelled with the axis values and, on grids up to ``ANNOTATE_CELLS`` cells, its value;
- a colour bar with the metric's name and unit (a logarithmic scale for V(end)/V(0) when all
  its values are positive; the verdict as five categories);
- a point that failed validation or simulation is drawn hatched in red, one without a value
  of this metric (e.g. V never settles) in light grey, both named in the legend.

Each PNG carries text chunks ``x axis``, ``y axis`` and ``shape`` (``rows x columns``, i.e. the
y and x counts), so a reader can check what it shows without decoding the picture.
"""

from dataclasses import dataclass
import itertools
import math
import os
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

from impact_sim_ros.sweeps.grid import Axis, Grid
from impact_sim_ros.sweeps.metrics import Metric, metric
import numpy as np

DPI = 100
FIGSIZE_IN = (8.0, 6.5)
ANNOTATE_CELLS = 144
MAX_TICK_LABELS = 12
UNDEFINED_COLOR = '#d9d9d9'
ERROR_EDGE = '#b2182b'
# In the order of metrics.VERDICTS: decrease, violated, diverged, undefined, degraded.
VERDICT_COLORS = ('#1a9850', '#d73027', '#7b3294', '#969696', '#fdae61')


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


def file_name(metric_name: str, x: Axis, y: Axis) -> str:
    """Return the PNG's file name, ``heatmap-<metric>-<x>-<y>.png``."""
    return f'heatmap-{metric_name}-{x.name}-{y.name}.png'


def _ticks(axis: Axis) -> Tuple[np.ndarray, List[str]]:
    step = max(1, math.ceil(axis.count / MAX_TICK_LABELS))
    positions = np.arange(0, axis.count, step)
    return positions, [f'{axis.values[i]:.4g}' for i in positions]


def _norm(entry: Metric, values: np.ndarray):
    from matplotlib.colors import BoundaryNorm, LogNorm, Normalize
    if entry.categories:
        bounds = np.arange(len(entry.categories) + 1) - 0.5
        return BoundaryNorm(bounds, len(entry.categories))
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return Normalize(0.0, 1.0)
    low, high = float(finite.min()), float(finite.max())
    if entry.log and low > 0.0:
        if high <= low:
            low, high = low / 2.0, high * 2.0
        return LogNorm(low, high)
    if high <= low:
        pad = abs(low) * 0.5 or 0.5
        low, high = low - pad, high + pad
    return Normalize(low, high)


def _cell_text(value: float) -> str:
    if not math.isfinite(value):
        return 'inf' if value == math.inf else ''
    return f'{value:.3g}'


def draw_heatmap(path: str, entry: Metric, x: Axis, y: Axis, values: np.ndarray,
                 errors: np.ndarray, held: str = '') -> None:
    """
    Write the heatmap of ``values`` (shape ``(y.count, x.count)``) as a PNG at ``path``.

    ``errors`` marks the points that failed (drawn hatched); NaN cells of points without a value
    are grey.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import ListedColormap
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch, Rectangle
    import matplotlib

    if values.shape != (y.count, x.count) or errors.shape != values.shape:
        raise ValueError(f'values of shape {values.shape} for a {y.count} x {x.count} grid')
    figure = Figure(figsize=FIGSIZE_IN, dpi=DPI)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot(1, 1, 1)
    if entry.categories:
        colormap = ListedColormap(VERDICT_COLORS[:len(entry.categories)])
    else:
        colormap = matplotlib.colormaps['viridis']
    colormap = colormap.with_extremes(bad=UNDEFINED_COLOR)
    plotted = np.where(errors, np.nan, values)
    # inf (a diverged point) is drawn at the top of the scale rather than as "no value".
    finite = plotted[np.isfinite(plotted)]
    plotted = np.where(np.isposinf(plotted), finite.max() if finite.size else np.nan, plotted)
    shown = np.ma.masked_invalid(plotted)
    norm = _norm(entry, plotted)
    edges_x = np.arange(x.count + 1) - 0.5
    edges_y = np.arange(y.count + 1) - 0.5
    mesh = axes.pcolormesh(edges_x, edges_y, shown, cmap=colormap, norm=norm, shading='flat')
    for row, column in zip(*np.nonzero(errors)):
        axes.add_patch(Rectangle((column - 0.5, row - 0.5), 1.0, 1.0, facecolor='white',
                                 edgecolor=ERROR_EDGE, hatch='xx', linewidth=0.0))
    if x.count * y.count <= ANNOTATE_CELLS and not entry.categories:
        for row in range(y.count):
            for column in range(x.count):
                if errors[row, column]:
                    continue
                # Dark text on the light end of the colour map, light text on the dark end.
                red, green, blue, _ = colormap(norm(plotted[row, column])) if np.isfinite(
                    plotted[row, column]) else (1.0, 1.0, 1.0, 1.0)
                light = 0.299 * red + 0.587 * green + 0.114 * blue > 0.5
                axes.text(column, row, _cell_text(values[row, column]), ha='center',
                          va='center', fontsize=7, color='black' if light else 'white')
    colorbar = figure.colorbar(mesh, ax=axes)
    colorbar.set_label(entry.label)
    if entry.categories:
        colorbar.set_ticks(range(len(entry.categories)))
        colorbar.set_ticklabels(entry.categories)
    positions, labels = _ticks(x)
    axes.set_xticks(positions, labels, rotation=45 if x.count > 6 else 0)
    positions, labels = _ticks(y)
    axes.set_yticks(positions, labels)
    axes.set_xlim(-0.5, x.count - 0.5)
    axes.set_ylim(-0.5, y.count - 0.5)
    axes.set_xlabel(x.label)
    axes.set_ylabel(y.label)
    title = entry.description if len(entry.description) <= 70 else entry.name
    axes.set_title(f'{title}\n{held}' if held else title, fontsize=10)
    legend = [Patch(facecolor='white', edgecolor=ERROR_EDGE, hatch='xx',
                    label='invalid or failed point'),
              Patch(facecolor=UNDEFINED_COLOR, label='no value')]
    axes.legend(handles=legend, loc='upper center', bbox_to_anchor=(0.5, -0.14), ncol=2,
                fontsize=8, frameon=False)
    figure.tight_layout()
    metadata = {'Software': 'impact_sim_ros sweep', 'Title': f'{entry.name} over {x.name}, '
                f'{y.name}', 'x axis': x.spec(), 'y axis': y.spec(),
                'shape': f'{y.count}x{x.count}'}
    figure.savefig(path, format='png', metadata=metadata)


def write_heatmaps(collector: HeatmapCollector, directory: str) -> List[str]:
    """Draw every pair and metric of ``collector`` into ``directory``; return the paths."""
    paths = []
    for number in range(len(collector.pairs)):
        x, y = collector.pair_axes(number)
        for entry in collector.metrics:
            path = os.path.join(directory, file_name(entry.name, x, y))
            draw_heatmap(path, entry, x, y, collector.values[number, entry.name],
                         collector.errors[number], collector.held_text(number))
            paths.append(path)
    return paths
