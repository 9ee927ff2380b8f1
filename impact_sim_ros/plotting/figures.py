"""
Figures of a simulation in the layout of the paper's Figs. 2-6, written as PNG.

The figure stacks panels on one time axis: x1 and x2 [m], the contact force fw [N] and the
Lyapunov function V [J] on a log axis, with every contact interval shaded in all of them. Any
number of extra panels (``Panel``) can be stacked below, e.g. dV/dt from a log analysis, each
with an optional text box (``Panel.note``).

Only matplotlib's object-oriented API with the Agg canvas is used: no pyplot, so no global
figure registry, no GUI backend and no interference with a caller that uses pyplot itself.

The building blocks (``draw_positions``, ``draw_force``, ``draw_lyapunov``, ``draw_panel``,
``shade_contacts``) take plain arrays and a matplotlib ``Axes``; ``figure_from_arrays`` composes
them, ``plot_arrays`` writes the file and ``plot_result`` does it for a ``SimulationResult``.
"""

from dataclasses import dataclass
import math
import os
from typing import Iterable, List, Optional, Sequence, Tuple

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch
import numpy as np

# 1200 px wide, 300 px per panel: the three standard panels give 1200 x 900 px.
DPI = 100
WIDTH_IN = 12.0
PANEL_HEIGHT_IN = 3.0
CONTACT_COLOR = '#f4a582'
CONTACT_ALPHA = 0.35
# Least span of a log axis [decades], so that a (nearly) constant V reads as constant.
MIN_LOG_DECADES = 2.0


@dataclass(frozen=True)
class Panel:
    """
    One extra panel below the standard ones.

    Attributes
    ----------
    ylabel : str
        Axis label with the unit, e.g. ``'dV/dt [W]'``.
    curves : sequence of (str, array_like)
        ``(legend label, values at t)`` per curve; a label of ``''`` gets no legend entry.
    yscale : str
        ``'linear'`` or ``'log'``; on a log axis non-positive values are left out.
    note : str
        Text drawn in a box in the panel's upper left corner (e.g. a verdict and its
        figures); '' for none.

    """

    ylabel: str
    curves: Tuple[Tuple[str, object], ...]
    yscale: str = 'linear'
    note: str = ''

    def __post_init__(self):
        if self.yscale not in ('linear', 'log'):
            raise ValueError(f"yscale = {self.yscale!r} must be 'linear' or 'log'")
        object.__setattr__(self, 'curves', tuple(tuple(curve) for curve in self.curves))


def interval_bounds(intervals: Iterable) -> List[Tuple[float, float]]:
    """
    Return ``(start, end)`` pairs of contact intervals given as objects or pairs.

    Parameters
    ----------
    intervals : iterable
        ``ContactInterval``-like objects (attributes ``start`` and ``end`` [s]) or
        ``(start, end)`` pairs.

    Returns
    -------
    list of (float, float)
        The bounds, in the given order.

    """
    bounds = []
    for interval in intervals:
        if hasattr(interval, 'start') and hasattr(interval, 'end'):
            start, end = interval.start, interval.end
        else:
            start, end = interval
        bounds.append((float(start), float(end)))
    return bounds


def intervals_from_flags(t, contact) -> List[Tuple[float, float]]:
    """
    Contact intervals of a sampled contact flag, to the resolution of the samples.

    For a log that has only a per-sample flag (a simulation result has exact event times in
    ``contact_intervals``). An interval runs from its first to its last contact sample.

    Parameters
    ----------
    t : array_like
        Sample times [s].
    contact : array_like of bool
        Contact flag at each sample.

    Returns
    -------
    list of (float, float)
        ``(start, end)`` [s] per run of contact samples.

    """
    t = np.asarray(t, dtype=float)
    flags = np.asarray(contact, dtype=bool)
    if t.shape != flags.shape or t.ndim != 1:
        raise ValueError(
            f't and contact must be 1-D of the same length, got {t.shape} and {flags.shape}')
    edges = np.diff(np.concatenate(([0], flags.astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return [(float(t[i]), float(t[j])) for i, j in zip(starts, ends)]


def shade_contacts(ax, intervals: Sequence[Tuple[float, float]]) -> None:
    """Shade each ``(start, end)`` contact interval [s] on ``ax`` behind the curves."""
    for start, end in intervals:
        ax.axvspan(start, end, color=CONTACT_COLOR, alpha=CONTACT_ALPHA, linewidth=0, zorder=0)


def _positive(values) -> np.ndarray:
    """Return ``values`` as floats with every non-positive or non-finite value set to NaN."""
    values = np.asarray(values, dtype=float)
    # NaN compares False without a warning, so it is dropped together with V <= 0.
    keep = np.isfinite(values) & (values > 0.0)
    return np.where(keep, values, np.nan)


def _plot_log(ax, t, values, **style) -> None:
    """Plot ``values`` > 0 on a log axis; an empty panel says so instead of warning."""
    shown = _positive(values)
    ax.set_yscale('log')
    finite = shown[np.isfinite(shown)]
    if finite.size:
        ax.plot(t, shown, **style)
        low, high = float(finite.min()), float(finite.max())
        if high < low * 10.0 ** MIN_LOG_DECADES:
            # A conserved V (case 1) would otherwise be zoomed into its rounding noise, with
            # every tick labelled alike; centre the data in MIN_LOG_DECADES decades instead.
            middle = math.sqrt(low * high)
            half = 10.0 ** (MIN_LOG_DECADES / 2.0)
            ax.set_ylim(min(low, middle / half), max(high, middle * half))
    else:
        # Autoscaling a log axis with no positive data warns and picks arbitrary limits.
        ax.set_ylim(0.1, 10.0)
        ax.text(0.5, 0.5, 'no positive values', transform=ax.transAxes,
                ha='center', va='center', color='0.4')


def draw_positions(ax, t, x1, x2) -> None:
    """Plot x1 (manipulator) and x2 (wall) [m] against t [s] with a legend."""
    ax.plot(t, x1, label='x1 (manipulator)', color='tab:blue', linewidth=1.2)
    ax.plot(t, x2, label='x2 (wall)', color='tab:red', linewidth=1.2)
    ax.axhline(0.0, color='0.6', linewidth=0.6, zorder=1)
    ax.set_ylabel('x [m]')


def draw_force(ax, t, fw) -> None:
    """Plot the contact force fw [N] against t [s]."""
    ax.plot(t, fw, color='tab:green', linewidth=1.0, label='fw')
    ax.set_ylabel('fw [N]')


def draw_lyapunov(ax, t, V) -> None:
    """Plot V [J] against t [s] on a log axis, leaving out V <= 0 (and NaN)."""
    _plot_log(ax, t, V, color='tab:purple', linewidth=1.0, label='V')
    ax.set_ylabel('V [J] (log)')


def draw_panel(ax, t, panel: Panel) -> None:
    """Draw an extra ``Panel``'s curves against t [s]."""
    labelled = False
    for label, values in panel.curves:
        style = {'linewidth': 1.0, 'label': label or None}
        if panel.yscale == 'log':
            _plot_log(ax, t, values, **style)
        else:
            ax.plot(t, np.asarray(values, dtype=float), **style)
        labelled = labelled or bool(label)
    ax.set_ylabel(panel.ylabel)
    if labelled:
        ax.legend(loc='upper right', fontsize='small')
    if panel.note:
        # Upper left: the legend takes the upper right.
        ax.text(0.01, 0.95, panel.note, transform=ax.transAxes, ha='left', va='top',
                fontsize='small', zorder=5,
                bbox={'boxstyle': 'round', 'facecolor': 'white', 'edgecolor': '0.6',
                      'alpha': 0.9})


def _check_lengths(t: np.ndarray, **series) -> None:
    for name, values in series.items():
        if np.shape(values) != t.shape:
            raise ValueError(
                f'{name} must have the shape of t {t.shape}, got {np.shape(values)}')


def figure_from_arrays(t, x1, x2, fw, V, intervals=(), *, title: Optional[str] = None,
                       extra_panels: Sequence[Panel] = ()) -> Figure:
    """
    Build the stacked figure from arrays (no file is written).

    Parameters
    ----------
    t : array_like
        Time [s], 1-D.
    x1, x2 : array_like
        Manipulator and wall displacement [m] at ``t``.
    fw : array_like
        Contact force [N] at ``t``.
    V : array_like
        Lyapunov function [J] at ``t``; values <= 0 are not drawn (log axis).
    intervals : iterable, optional
        Contact intervals to shade: ``ContactInterval``-like objects or ``(start, end)`` [s].
    title : str, optional
        Figure title.
    extra_panels : sequence of Panel, optional
        Panels stacked below V, in order.

    Returns
    -------
    matplotlib.figure.Figure
        The figure, attached to an Agg canvas.

    Raises
    ------
    ValueError
        If an array's shape differs from ``t``'s or ``t`` is empty.

    """
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f't must be a non-empty 1-D array, got shape {t.shape}')
    _check_lengths(t, x1=x1, x2=x2, fw=fw, V=V)
    for index, panel in enumerate(extra_panels):
        _check_lengths(t, **{f'extra_panels[{index}] {label!r}': values
                             for label, values in panel.curves})
    bounds = interval_bounds(intervals)

    count = 3 + len(extra_panels)
    figure = Figure(figsize=(WIDTH_IN, PANEL_HEIGHT_IN * count), dpi=DPI, layout='constrained')
    FigureCanvasAgg(figure)
    axes = figure.subplots(count, 1, sharex=True, squeeze=False)[:, 0]

    draw_positions(axes[0], t, x1, x2)
    draw_force(axes[1], t, fw)
    draw_lyapunov(axes[2], t, V)
    for ax, panel in zip(axes[3:], extra_panels):
        draw_panel(ax, t, panel)
    for ax in axes:
        shade_contacts(ax, bounds)
        ax.grid(True, which='major', color='0.85', linewidth=0.6)
    handles, labels = axes[0].get_legend_handles_labels()
    if bounds:
        handles.append(Patch(color=CONTACT_COLOR, alpha=CONTACT_ALPHA))
        labels.append('contact')
    # Above the top panel, not inside: x1 and x2 fill the whole panel in the paper's cases.
    axes[0].legend(handles, labels, loc='lower right', bbox_to_anchor=(1.0, 1.0),
                   ncol=len(handles), fontsize='small', frameon=False, borderaxespad=0.2)
    if t[-1] > t[0]:
        axes[-1].set_xlim(t[0], t[-1])
    axes[-1].set_xlabel('t [s]')
    if title:
        figure.suptitle(title)
    return figure


def save_png(figure: Figure, path) -> None:
    """Write ``figure`` as PNG to ``path`` at the figure's own size, creating parent dirs."""
    directory = os.path.dirname(os.fspath(path))
    if directory:
        os.makedirs(directory, exist_ok=True)
    canvas = figure.canvas
    if not isinstance(canvas, FigureCanvasAgg):
        canvas = FigureCanvasAgg(figure)
    # No bbox_inches='tight': the file keeps the exact pixel size the layout was made for.
    canvas.print_png(os.fspath(path))


def plot_arrays(path, t, x1, x2, fw, V, intervals=(), *, title: Optional[str] = None,
                extra_panels: Sequence[Panel] = ()) -> None:
    """Write ``figure_from_arrays(...)`` as PNG to ``path`` (see there for the arguments)."""
    figure = figure_from_arrays(t, x1, x2, fw, V, intervals, title=title,
                                extra_panels=extra_panels)
    save_png(figure, path)


def paper_figure(t, x1, x2, fw, intervals=(), *, title: Optional[str] = None) -> Figure:
    """
    Build the figure as the paper draws Figs. 2-6: x1 and x2 [m], then fw [N], against t [s].

    The arguments are those of ``figure_from_arrays`` without V, which the paper does not plot.
    """
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f't must be a non-empty 1-D array, got shape {t.shape}')
    _check_lengths(t, x1=x1, x2=x2, fw=fw)
    bounds = interval_bounds(intervals)
    figure = Figure(figsize=(WIDTH_IN, 2 * PANEL_HEIGHT_IN), dpi=DPI, layout='constrained')
    FigureCanvasAgg(figure)
    axes = figure.subplots(2, 1, sharex=True)
    draw_positions(axes[0], t, x1, x2)
    draw_force(axes[1], t, fw)
    for ax in axes:
        shade_contacts(ax, bounds)
        ax.grid(True, which='major', color='0.85', linewidth=0.6)
    axes[0].legend(loc='upper right', fontsize='small')
    axes[1].set_xlim(t[0], t[-1])
    axes[1].set_xlabel('t [s]')
    if title:
        figure.suptitle(title)
    return figure


def plot_case_figure(run, path) -> None:
    """
    Write the paper's figure of one reproduced case (``analysis.reproduction.CaseRun``).

    The PNG carries no software version, so the same figure gives the same bytes.
    """
    result = run.result
    title = (f'Fig. {run.figure}: case {run.case}, continuous control\n'
             f'{scenario_caption(result.scenario)}')
    figure = paper_figure(result.t, result.x1, result.x2, result.fw,
                          result.contact_intervals, title=title)
    directory = os.path.dirname(os.fspath(path))
    if directory:
        os.makedirs(directory, exist_ok=True)
    figure.canvas.print_png(os.fspath(path), metadata={'Software': None})


def _format_number(value: float) -> str:
    return f'{value:g}' if math.isfinite(value) else str(value)


def scenario_caption(scenario) -> str:
    """One line with the scenario's plant, gains and initial state, for a figure title."""
    values = {**scenario.plant.to_dict(), **scenario.gains.to_dict()}
    parts = [f'{name}={_format_number(value)}' for name, value in values.items()]
    initial = scenario.initial
    parts.append(f'x0=({_format_number(initial.x1)}, {_format_number(initial.v1)}, '
                 f'{_format_number(initial.x2)}, {_format_number(initial.v2)})')
    return '  '.join(parts)


def default_title(result) -> str:
    """Return a title naming the result's scenario and control mode, plus a parameter line."""
    control = result.control
    if control == 'sampled' and result.sample_rate is not None:
        control = f'sampled control at {result.sample_rate:g} Hz'
    else:
        control = f'{control} control'
    return f'{result.scenario.name}: {control}\n{scenario_caption(result.scenario)}'


def plot_result(result, path, title: Optional[str] = None,
                extra_panels: Sequence[Panel] = ()) -> None:
    """
    Write the paper-style figure of a simulation result as PNG.

    Parameters
    ----------
    result : SimulationResult
        The simulation (arrays t, x1, x2, fw, V; contact_intervals; scenario; control).
    path : str or os.PathLike
        Output file; parent directories are created.
    title : str, optional
        Figure title; by default the scenario name, the control mode and the parameters.
    extra_panels : sequence of Panel, optional
        Panels stacked below V.

    """
    if title is None:
        title = default_title(result)
    plot_arrays(path, result.t, result.x1, result.x2, result.fw, result.V,
                result.contact_intervals, title=title, extra_panels=extra_panels)
