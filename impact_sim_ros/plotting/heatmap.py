"""
Heatmaps of a sweep: one PNG per metric and pair of axes, the other axes held at a slice.

``impact_sim_ros.sweeps.slices.HeatmapCollector`` keeps the cells of each pair's slice as the
rows arrive; ``write_heatmaps`` then draws them with matplotlib's object-oriented API on the Agg
canvas (no pyplot, no GUI backend):

- x is the pair's first axis as given on the command line, y the second; each cell is one
  point, labelled with the axis values and, on grids up to ``ANNOTATE_CELLS`` cells, its value;
- a colour bar with the metric's name and unit (a logarithmic scale for V(end)/V(0) when all
  its values are positive; the verdict as five categories);
- a point that failed validation or simulation is drawn hatched in red, one without a value
  of this metric (e.g. V never settles) in light grey, both named in the legend.

Each PNG carries text chunks ``x axis``, ``y axis`` and ``shape`` (``rows x columns``, i.e. the
y and x counts), so a reader can check what it shows without decoding the picture.
"""

import math
import os
from typing import List, Tuple

from impact_sim_ros.sweeps.grid import Axis
from impact_sim_ros.sweeps.metrics import Metric
from impact_sim_ros.sweeps.slices import HeatmapCollector
import numpy as np

DPI = 100
FIGSIZE_IN = (8.0, 6.5)
ANNOTATE_CELLS = 144
MAX_TICK_LABELS = 12
UNDEFINED_COLOR = '#d9d9d9'
ERROR_EDGE = '#b2182b'
# In the order of metrics.VERDICTS: decrease, violated, diverged, undefined, degraded.
VERDICT_COLORS = ('#1a9850', '#d73027', '#7b3294', '#969696', '#fdae61')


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
