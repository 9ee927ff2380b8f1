"""
One point or one batch of points of a sweep: the scenario, the simulation and the table row.

Everything a worker needs travels in a ``SweepSpec`` (the base scenario, the grid and the
simulation settings, a few hundred bytes pickled); a batch is the index range
``[start, stop)``. A point whose parameters fail validation gets the row status ``'invalid'``
and the validation error; one whose simulation or analysis raises gets ``'failed'`` and the
exception. Either way the row is written, never dropped, and the sweep goes on.

A grid with a ``rate`` or ``delay`` axis (the digital loop's, ``grid.check_loop_axes``) simulates
each point at its own controller rate and delay; a grid without one takes the settings' rate and
delay 0, as before, without looking for them.

The row of a point depends on nothing but the spec and the index, whichever process computes
it and in whatever batch: that makes the table of a grid the same for any number of workers.
"""

import ctypes
from dataclasses import dataclass
import functools
import math
import time
from typing import Optional, Tuple

from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.scenario import Scenario
from impact_sim_ros.model.simulation import CONTROL_MODES, simulate
from impact_sim_ros.sweeps.grid import apply, check_loop_axes, Grid, LOOP, loop_values
from impact_sim_ros.sweeps.metrics import METRIC_NAMES, trajectory_metrics
import numpy as np

STATUSES = ('ok', 'invalid', 'failed')
DEFAULT_DURATION = 20.0
DEFAULT_RATE = 1000.0
# glibc's mallopt parameters (malloc.h) and the values the point loop sets (see keep_memory).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
TRIM_THRESHOLD = 64 << 20
MMAP_THRESHOLD = 32 << 20  # glibc's largest (HEAP_MAX_SIZE / 2 on 64-bit)
_memory_kept = False


@dataclass(frozen=True)
class Settings:
    """
    How each point is simulated.

    Attributes
    ----------
    duration : float
        Simulated time [s], > 0.
    control : {'continuous', 'sampled'}
        Control law (3) in continuous time, or sampled and held at ``rate``.
    rate : float
        Rate of the samples the metrics are computed from [Hz], > 0; with sampled control
        also the controller's rate (the samples are its ticks, as a lockstep log has them),
        unless the grid has a ``rate`` axis.

    """

    duration: float = DEFAULT_DURATION
    control: str = 'continuous'
    rate: float = DEFAULT_RATE

    def __post_init__(self):
        for name in ('duration', 'rate'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    math.isfinite(value) and value > 0.0):
                raise ParameterError(f'{name} = {value!r} must be a finite number > 0')
            object.__setattr__(self, name, float(value))
        if self.control not in CONTROL_MODES:
            raise ParameterError(f'control = {self.control!r} must be one of '
                                 f'{", ".join(CONTROL_MODES)}')


@dataclass(frozen=True)
class SweepSpec:
    """
    The base scenario, the grid over it and the simulation settings of a sweep.

    Raises
    ------
    ParameterError
        If a ``rate`` or ``delay`` axis breaks its rules (``grid.check_loop_axes``).

    """

    base: Scenario
    grid: Grid
    settings: Settings

    def __post_init__(self):
        check_loop_axes(self.grid, self.settings.control)

    @functools.cached_property
    def digital(self) -> bool:
        """Whether the grid has a ``rate`` or ``delay`` axis."""
        return any(axis.parameter.section == LOOP for axis in self.grid.axes)

    @property
    def columns(self) -> Tuple[str, ...]:
        """Column names of the table: index, the axes, status, error and the metrics."""
        return ('index', *self.grid.names, 'status', 'error', *METRIC_NAMES)

    @property
    def size(self) -> int:
        return self.grid.size


@dataclass(frozen=True)
class Batch:
    """Rows ``start`` .. ``stop - 1`` and the seconds the worker spent computing them."""

    start: int
    stop: int
    rows: Tuple[tuple, ...]
    seconds: float


def simulate_point(spec: SweepSpec, scenario: Scenario, rate: Optional[float] = None,
                   delay: int = 0):
    """
    Run the simulation of one point as the sweep does (see ``Settings``).

    ``rate`` and ``delay``: the point's controller rate [Hz] (default the settings') and loop
    delay [ticks]; the metrics' samples are the controller's ticks.
    """
    settings = spec.settings
    rate = settings.rate if rate is None else rate
    return simulate(scenario, duration=settings.duration, control=settings.control,
                    sample_rate=rate, output_rate=rate, delay=delay)


def evaluate_point(spec: SweepSpec, index: int) -> tuple:
    """
    Return the table row of point ``index`` (values in ``spec.columns`` order).

    Never raises for a bad point: its status and error say what went wrong.
    """
    values = spec.grid.values(index)
    metrics = dict.fromkeys(METRIC_NAMES)
    try:
        scenario = apply(spec.base, dict(zip(spec.grid.names, values)))
    except ValueError as error:
        return (index, *values, 'invalid', str(error), *metrics.values())
    try:
        # A diverging point overflows on its way to inf: that is its verdict, not a warning.
        with np.errstate(over='ignore', invalid='ignore', divide='ignore'):
            if spec.digital:
                result = simulate_point(spec, scenario, *loop_values(spec.grid, values,
                                                                     spec.settings.rate))
            else:
                result = simulate_point(spec, scenario)
            metrics = trajectory_metrics(result)
    except Exception as error:  # noqa: B902 - one failing point must not stop the sweep
        return (index, *values, 'failed', f'{type(error).__name__}: {error}',
                *dict.fromkeys(METRIC_NAMES).values())
    return (index, *values, 'ok', '', *(metrics[name] for name in METRIC_NAMES))


def keep_memory() -> None:
    """
    Have glibc keep the memory a point frees for the next point (once per process).

    A point allocates and frees hundreds of arrays of its 20001 samples (160 kB each). By
    default glibc maps such arrays afresh or hands the freed top of its heap back to the
    system, and the next point faults every page of them in again: measured over the
    benchmark's grid, that was 1.5-1.8 ms of system time per point and more than half of its
    CPU time. With both thresholds raised the arrays come from the heap it keeps, which holds
    no more than one point's peak. Elsewhere than glibc (no ``mallopt``) nothing changes.
    """
    global _memory_kept
    if _memory_kept:
        return
    _memory_kept = True
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (AttributeError, OSError):
        return
    mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
    mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)


def evaluate_batch(spec: SweepSpec, start: int, stop: int) -> Batch:
    """Evaluate points ``start`` .. ``stop - 1`` (a worker's task)."""
    if not 0 <= start < stop <= spec.size:
        raise ValueError(f'batch {start}..{stop} is outside the grid of {spec.size} points')
    keep_memory()
    began = time.perf_counter()
    rows = tuple(evaluate_point(spec, index) for index in range(start, stop))
    return Batch(start=start, stop=stop, rows=rows, seconds=time.perf_counter() - began)
