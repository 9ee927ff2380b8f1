"""
The grid of a parameter study: axes ``NAME=START:STOP:COUNT`` and the scenario at each point.

An axis takes COUNT evenly spaced values from START to STOP, both included (``numpy.linspace``;
COUNT = 1 gives START alone). Any parameter of the plant, the controller or the initial state
can be an axis, by the name a ROS parameter file gives it (``x1_0`` for the initial x1). So can
the digital loop's ``rate`` (the controller's sample rate [Hz]) and ``delay`` (whole ticks from a
state to the tick that holds its command), which are no part of the scenario: ``loop_values``
takes them out of a point, and ``check_loop_axes`` holds them to their rules (sampled control,
rate > 0, delay a whole number >= 0).

The points are the cartesian product of the axes in row-major order over the axes as given:
the last axis varies fastest, and point ``index`` has the axis values
``numpy.unravel_index(index, shape)``. The values are computed from START, STOP and COUNT
alone, so every process that builds the same grid gets the same numbers to the bit.
"""

from dataclasses import dataclass, field
import math
from typing import Dict, Mapping, Sequence, Tuple

from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.params import ControllerGains, PlantParams
from impact_sim_ros.model.scenario import INITIAL_STATE_NAMES, Scenario
import numpy as np

PLANT, CONTROLLER, INITIAL, LOOP = 'plant', 'controller', 'initial', 'loop'
RATE, DELAY = 'rate', 'delay'
UNITS = {
    'm1': 'kg', 'k1': 'N/m', 'c1': 'N s/m', 'm2': 'kg', 'k2': 'N/m', 'c2': 'N s/m',
    'H': 'N/m^1.5', 'p': 's/m', 'Kp': 'N/m', 'Kv': 'N s/m', 'Kf': 's/m', 'xd': 'm',
    'x1_0': 'm', 'v1_0': 'm/s', 'x2_0': 'm', 'v2_0': 'm/s', RATE: 'Hz', DELAY: 'ticks',
}
# The issue asks for maps over two or more axes: a heatmap needs a pair.
MIN_AXES = 2
# A larger grid is almost surely a typo in COUNT (it would run for days on one machine).
MAX_POINTS = 10_000_000


@dataclass(frozen=True)
class Parameter:
    """A parameter a grid axis can vary: its section of the scenario and its field there."""

    name: str
    section: str
    field: str
    unit: str


def _parameters() -> Dict[str, Parameter]:
    table = {}
    for name in PlantParams.names():
        table[name] = Parameter(name, PLANT, name, UNITS[name])
    for name in ControllerGains.names():
        table[name] = Parameter(name, CONTROLLER, name, UNITS[name])
    for name, field_name in INITIAL_STATE_NAMES.items():
        table[name] = Parameter(name, INITIAL, field_name, UNITS[name])
    for name in (RATE, DELAY):
        table[name] = Parameter(name, LOOP, name, UNITS[name])
    return table


PARAMETERS: Dict[str, Parameter] = _parameters()


def _number(text: str, what: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ParameterError(f'{spec}: {what} {text!r} is not a number') from None
    if not math.isfinite(value):
        raise ParameterError(f'{spec}: {what} {text!r} must be finite')
    return value


@dataclass(frozen=True)
class Axis:
    """
    One axis of the grid.

    Attributes
    ----------
    name : str
        A key of ``PARAMETERS``.
    start, stop : float
        First and last value (finite).
    count : int
        Number of values, >= 1.
    values : tuple of float
        ``numpy.linspace(start, stop, count)`` as Python floats.

    """

    name: str
    start: float
    stop: float
    count: int
    values: Tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.name not in PARAMETERS:
            raise ParameterError(f'unknown parameter {self.name!r}; valid: '
                                 f'{", ".join(PARAMETERS)}')
        for what in ('start', 'stop'):
            value = getattr(self, what)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                    not math.isfinite(value)):
                raise ParameterError(f'{self.name}: {what} = {value!r} must be a finite number')
            object.__setattr__(self, what, float(value))
        if isinstance(self.count, bool) or not isinstance(self.count, (int, np.integer)) or (
                self.count < 1):
            raise ParameterError(f'{self.name}: count = {self.count!r} must be an integer >= 1')
        object.__setattr__(self, 'count', int(self.count))
        values = np.linspace(self.start, self.stop, self.count)
        object.__setattr__(self, 'values', tuple(float(value) for value in values))

    @property
    def parameter(self) -> Parameter:
        return PARAMETERS[self.name]

    @property
    def unit(self) -> str:
        return self.parameter.unit

    @property
    def label(self) -> str:
        """``'name [unit]'`` for plots."""
        return f'{self.name} [{self.unit}]'

    def spec(self) -> str:
        """Return the axis as ``NAME=START:STOP:COUNT`` (round-trips through ``parse_axis``)."""
        return f'{self.name}={self.start!r}:{self.stop!r}:{self.count}'

    def position(self, value: float) -> int:
        """
        Return the index of ``value`` among the axis values.

        A value within 1e-9 of the axis spacing (or of its magnitude) of a grid value matches
        it, so ``0.3`` finds ``linspace``'s ``0.30000000000000004``.

        Raises
        ------
        ValueError
            If ``value`` is not one of the values, listing them.

        """
        values = np.asarray(self.values)
        spacing = abs(self.stop - self.start) / max(self.count - 1, 1)
        tolerance = 1e-9 * max(spacing, abs(value), 1e-300)
        index = int(np.argmin(np.abs(values - value)))
        if abs(values[index] - value) > tolerance:
            listed = ', '.join(f'{item:g}' for item in self.values[:20])
            more = ', ...' if self.count > 20 else ''
            raise ParameterError(f'{self.name} = {value!r} is not on the axis; its values are '
                                 f'{listed}{more}')
        return index


def parse_axis(text: str) -> Axis:
    """
    Parse ``NAME=START:STOP:COUNT``.

    Raises
    ------
    ValueError
        Naming the part that is wrong; an unknown NAME lists the valid ones.

    """
    name, equals, rest = text.partition('=')
    name = name.strip()
    if not equals or not name:
        raise ParameterError(f'{text!r}: expected NAME=START:STOP:COUNT')
    parts = rest.split(':')
    if len(parts) != 3:
        raise ParameterError(f'{text}: expected NAME=START:STOP:COUNT (three fields after =)')
    if name not in PARAMETERS:
        raise ParameterError(f'{text}: unknown parameter {name!r}; valid: {", ".join(PARAMETERS)}')
    start = _number(parts[0], 'START', text)
    stop = _number(parts[1], 'STOP', text)
    try:
        count = int(parts[2])
    except ValueError:
        raise ParameterError(f'{text}: COUNT {parts[2]!r} must be an integer >= 1') from None
    if count < 1:
        raise ParameterError(f'{text}: COUNT {count} must be an integer >= 1')
    return Axis(name, start, stop, count)


@dataclass(frozen=True)
class Grid:
    """The cartesian product of ``axes`` (at least ``MIN_AXES``, distinct names)."""

    axes: Tuple[Axis, ...]

    def __post_init__(self):
        axes = tuple(self.axes)
        object.__setattr__(self, 'axes', axes)
        if len(axes) < MIN_AXES:
            raise ParameterError(f'a sweep needs at least {MIN_AXES} axes (--grid given '
                                 f'{len(axes)} time(s))')
        names = [axis.name for axis in axes]
        repeated = sorted({name for name in names if names.count(name) > 1})
        if repeated:
            raise ParameterError(f'parameter(s) {", ".join(repeated)} given as more than one axis')
        if self.size > MAX_POINTS:
            raise ParameterError(f'the grid has {self.size} points '
                                 f'({" x ".join(map(str, self.shape))}); at most {MAX_POINTS}')

    @classmethod
    def parse(cls, texts: Sequence[str]) -> 'Grid':
        """
        Return the grid of the axes ``texts``, each ``NAME=START:STOP:COUNT`` (``--grid``).

        E.g. ``Grid.parse(['Kv=0:6:13', 'p=0:1:11'])``: 13 x 11 points, p varying fastest.

        Raises
        ------
        ValueError
            From ``parse_axis`` or for fewer than ``MIN_AXES`` axes or a repeated name.

        """
        return cls(tuple(parse_axis(text) for text in texts))

    @property
    def names(self) -> Tuple[str, ...]:
        return tuple(axis.name for axis in self.axes)

    @property
    def shape(self) -> Tuple[int, ...]:
        return tuple(axis.count for axis in self.axes)

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    def axis(self, name: str) -> Axis:
        for axis in self.axes:
            if axis.name == name:
                return axis
        raise ParameterError(f'{name!r} is no axis of the grid (axes: {", ".join(self.names)})')

    def indices(self, index: int) -> Tuple[int, ...]:
        """Return the per-axis indices of point ``index`` (row-major, last axis fastest)."""
        if not 0 <= index < self.size:
            raise IndexError(f'point {index} is outside the grid of {self.size} points')
        return tuple(int(i) for i in np.unravel_index(index, self.shape))

    def index(self, indices: Sequence[int]) -> int:
        """Return the point index of the per-axis ``indices`` (inverse of ``indices``)."""
        return int(np.ravel_multi_index(tuple(indices), self.shape))

    def values(self, index: int) -> Tuple[float, ...]:
        """Return the axis values of point ``index``, in axis order."""
        return tuple(axis.values[i] for axis, i in zip(self.axes, self.indices(index)))


def check_loop_axes(grid: Grid, control: str, rate_given: bool = False) -> None:
    """
    Hold the grid's ``rate`` and ``delay`` axes to their rules.

    Parameters
    ----------
    grid : Grid
        The sweep's grid.
    control : str
        The sweep's control law: the loop axes need ``'sampled'``.
    rate_given : bool
        Whether a single rate was given too (``--rate``), which a rate axis replaces.

    Raises
    ------
    ParameterError
        Naming the axis, the value and the rule it broke.

    """
    loop = [axis for axis in grid.axes if axis.parameter.section == LOOP]
    for axis in loop:
        if control != 'sampled':
            raise ParameterError(f'{axis.name} axis: the {axis.name} of the digital loop needs '
                                 f'sampled control (--control sampled), not {control}')
    for axis in loop:
        if axis.name == RATE:
            if rate_given:
                raise ParameterError('rate axis: give the controller rate either as an axis '
                                     'or as --rate, not both')
            bad = [value for value in axis.values if not value > 0.0]
            if bad:
                raise ParameterError(f'rate axis: rate = {bad[0]!r} Hz must be > 0')
        else:
            bad = [value for value in axis.values if value < 0.0 or value != round(value)]
            if bad:
                raise ParameterError(f'delay axis: delay = {bad[0]!r} must be a whole number '
                                     'of ticks >= 0 (choose START, STOP and COUNT so that '
                                     'the step is a whole number)')


def loop_values(grid: Grid, values: Sequence[float], rate: float) -> Tuple[float, int]:
    """Return ``(rate, delay)`` of a point: its axis values, else ``rate`` and 0."""
    delay = 0
    for name, value in zip(grid.names, values):
        if name == RATE:
            rate = value
        elif name == DELAY:
            delay = int(round(value))
    return rate, delay


def apply(base: Scenario, values: Mapping[str, float]) -> Scenario:
    """
    Return ``base`` with the parameters ``values`` (name -> value) replaced and validated.

    The loop's ``rate`` and ``delay`` are no part of the scenario: they are left out.

    Raises
    ------
    ValueError
        From the parameter classes, naming the field and the rule it broke.

    """
    changes: Dict[str, Dict[str, float]] = {PLANT: {}, CONTROLLER: {}, INITIAL: {}, LOOP: {}}
    for name, value in values.items():
        parameter = PARAMETERS[name]
        changes[parameter.section][parameter.field] = value
    plant, gains, initial = base.plant, base.gains, base.initial
    if changes[PLANT]:
        plant = plant.replace(**changes[PLANT])
    if changes[CONTROLLER]:
        gains = gains.replace(**changes[CONTROLLER])
    if changes[INITIAL]:
        initial = initial.replace(**changes[INITIAL])
    return Scenario(plant=plant, gains=gains, initial=initial, name=base.name)


def base_value(base: Scenario, name: str) -> float:
    """Return the value of parameter ``name`` in ``base``."""
    parameter = PARAMETERS[name]
    section = {PLANT: base.plant, CONTROLLER: base.gains, INITIAL: base.initial}
    return float(getattr(section[parameter.section], parameter.field))
