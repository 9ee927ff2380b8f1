"""
Offline closed-loop simulations: continuous control (the paper's) and sampled control.

``simulate`` returns a ``SimulationResult`` with named arrays on a uniform output grid (or at
the integrator's own step ends) and the exact contact intervals.
"""

import csv
from dataclasses import dataclass, field
import math
import os
from typing import List, Optional, Tuple

from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.integrate.dense_output import OutputSink
from impact_sim_ros.model.integrate.events import ContactEvent, in_contact
from impact_sim_ros.model.integrate.integrator import (
    continuous_constants, DEFAULT_ATOL, DEFAULT_RTOL, Integrator, IntegratorStats)
from impact_sim_ros.model.integrate.sample_law import sample_columns
from impact_sim_ros.model.loop import check_delay
from impact_sim_ros.model.lyapunov import equilibrium, HERTZ_WEIGHT, lyapunov
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.model.scenario import Scenario
import numpy as np

CONTROL_MODES = ('continuous', 'sampled')
CSV_COLUMNS = ('t', 'x1', 'v1', 'x2', 'v2', 'fw', 'f', 'V')
# What ``sample_law.sample_columns`` fills not: an empty column.
NO_SAMPLES = np.empty(0)


@dataclass(frozen=True)
class ContactInterval:
    """One contact, from its first to its last instant [s]."""

    start: float
    end: float
    ongoing: bool = False  # still in contact when the simulation ended

    @property
    def duration(self) -> float:
        return self.end - self.start


@dataclass(frozen=True)
class SimulationResult:
    """
    A simulated trajectory.

    Attributes
    ----------
    t, x1, v1, x2, v2 : numpy.ndarray
        Time [s] and state [m, m/s].
    fw, f : numpy.ndarray
        Contact force (4) [N] and input force [N] (for sampled control, the force held from
        that instant on).
    V : numpy.ndarray
        The Lyapunov function (8)-(11) [J x 2], shifted for xd != 0.
    contact : numpy.ndarray of bool
        The contact condition (7) at each sample.
    contact_intervals : tuple of ContactInterval
        Contact intervals with their exact event times.
    delay : int
        Sampled control: the loop delay [ticks] (0: lockstep).
    law : numpy.ndarray or None
        Sampled control with a delay: the control law at the state of the tick each sample
        lies in, i.e. the command answering that state (``f`` holds it ``delay`` ticks later);
        None otherwise (without a delay it is ``f``).

    """

    t: np.ndarray
    x1: np.ndarray
    v1: np.ndarray
    x2: np.ndarray
    v2: np.ndarray
    fw: np.ndarray
    f: np.ndarray
    V: np.ndarray
    contact: np.ndarray
    contact_intervals: Tuple[ContactInterval, ...]
    scenario: Scenario
    control: str
    sample_rate: Optional[float]
    delay: int = 0
    law: Optional[np.ndarray] = field(default=None, repr=False)
    events: Tuple[ContactEvent, ...] = field(default=(), repr=False)
    stats: IntegratorStats = field(default_factory=IntegratorStats, repr=False)

    @property
    def final_state(self) -> Tuple[float, float, float, float]:
        return (float(self.x1[-1]), float(self.v1[-1]), float(self.x2[-1]), float(self.v2[-1]))

    @property
    def permanent_contact_since(self) -> Optional[float]:
        """Start of the last contact if it lasts to the end, else None."""
        if self.contact_intervals and self.contact_intervals[-1].ongoing:
            return self.contact_intervals[-1].start
        return None

    def columns(self) -> np.ndarray:
        """Return the CSV columns as one (samples, 8) array."""
        return np.column_stack([getattr(self, name) for name in CSV_COLUMNS])

    def to_csv(self, path: str) -> None:
        """Write ``t,x1,v1,x2,v2,fw,f,V``, one row per sample, full float precision."""
        directory = os.path.dirname(os.path.abspath(path))
        os.makedirs(directory, exist_ok=True)
        with open(path, 'w', newline='', encoding='utf-8') as stream:
            writer = csv.writer(stream)
            writer.writerow(CSV_COLUMNS)
            writer.writerows(self.columns().tolist())


def _positive(name: str, value, *, allow_none: bool = False) -> Optional[float]:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f'{name} = {value!r} must be a number')
    if not (math.isfinite(value) and value > 0.0):
        raise ParameterError(f'{name} = {value!r} must be finite and > 0')
    return float(value)


def output_grid(duration: float, rate: float) -> np.ndarray:
    """
    Return the times k / rate for k = 0, 1, ... up to ``duration``.

    ``duration`` itself is the last time: it replaces the last multiple of 1 / rate if that
    is within 1e-9 / rate of it, else it is appended.
    """
    count = int(math.floor(duration * rate * (1.0 + 1e-12)))
    times = np.arange(count + 1) / rate
    if duration - times[-1] > 1e-9 / rate:
        times = np.append(times, duration)
    else:
        times[-1] = duration
    return times


def simulate(scenario: Scenario, duration: float = 20.0, control: str = 'continuous',
             sample_rate: float = 1000.0, output_rate: Optional[float] = 1000.0,
             rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL,
             delay: int = 0) -> SimulationResult:
    """
    Simulate the closed loop of ``scenario``.

    Parameters
    ----------
    scenario : Scenario
        Plant, controller gains and initial state.
    duration : float
        Simulated time [s], > 0.
    control : {'continuous', 'sampled'}
        Continuous-time control law (3), or the law sampled at ``sample_rate`` with the force
        held between samples (what the ROS loop does).
    sample_rate : float
        Controller rate [Hz] for sampled control.
    output_rate : float or None
        Rate of the output samples [Hz]; None returns the integrator's own step ends and event
        points instead (the cheapest output).
    rtol, atol : float
        The contact integrator's tolerances (``Integrator``).
    delay : int
        Sampled control: the loop delay d [whole ticks] of ``MODEL.md``, "The digital loop":
        the force held over tick k is the law at the state of tick k - d, and 0 while k < d
        (``loop.held_force``). 0 is lockstep.

    Returns
    -------
    SimulationResult

    """
    duration = _positive('duration', duration)
    if control not in CONTROL_MODES:
        raise ParameterError(f'control = {control!r} must be one of {", ".join(CONTROL_MODES)}')
    sample_rate = _positive('sample_rate', sample_rate)
    delay = check_delay(delay)
    if delay and control != 'sampled':
        raise ParameterError(f'delay = {delay} needs sampled control (control = {control!r} '
                             'holds no force)')
    output_rate = _positive('output_rate', output_rate, allow_none=True)
    plant, gains = scenario.plant, scenario.gains
    x0 = scenario.initial.as_tuple()
    contact0 = in_contact(x0, plant.p)
    events: List[ContactEvent] = []
    sink = trace = tick_states = None
    if output_rate is None:
        trace = []
    else:
        times = output_grid(duration, output_rate)
        if control == 'sampled' and output_rate == sample_rate:
            # At the loop's own rate the output is the ticks' end states themselves, as the
            # plant node publishes them: a lockstep run then reproduces this bit for bit (the
            # dense output at the same times may differ in the last bit).
            tick_states = TickStates(tick_count(duration, sample_rate))
        else:
            sink = OutputSink(times[1:])
    if control == 'continuous':
        integrator = Integrator(rtol=rtol, atol=atol)
        integrator.advance(x0, contact0, 0.0, duration, continuous_constants(plant, gains),
                           sink, events, trace)
        stats = integrator.stats
        forces = laws = None
    else:
        stats, forces, laws = _run_sampled(scenario, duration, sample_rate, delay, rtol, atol,
                                           sink, events, trace, tick_states)
        if tick_states is not None:
            if len(tick_states.states) != len(times) - 1:
                raise AssertionError(f'{len(tick_states.states)} ticks for {len(times) - 1} '
                                     'outputs')
            sink = tick_states

    # One contiguous array per state component, x0 first: the columns of the (samples, 4)
    # array are strided, and every pass over them after this (the force, V, the metrics) costs
    # twice as much as over a contiguous one. One copy, straight from the kernel's samples.
    if sink is not None:
        columns = np.empty((4, len(times)))
        columns[:, 0] = x0
        columns[:, 1:] = np.asarray(sink.states).reshape(-1, 4).T
        contact = np.empty(len(times), dtype=bool)
        contact[0] = contact0
        contact[1:] = sink.contact
    else:
        rows = np.vstack([[0.0, *x0, float(contact0)], *trace])
        times, contact = rows[:, 0], rows[:, 5] == 1.0
        columns = np.ascontiguousarray(rows[:, 1:5].T)
    x1, v1, x2, v2 = columns
    fw, f, V = _columns(x1, v1, x2, v2, contact, scenario, forces is None)
    if forces is not None:
        ticks, tick_forces = forces
        index = np.clip(np.searchsorted(ticks, times * (1.0 + 1e-12) + 1e-15, side='right') - 1,
                        0, len(tick_forces) - 1)
        f = tick_forces[index]
        if laws is not None:
            laws = laws[index]
    return SimulationResult(
        t=times, x1=x1, v1=v1, x2=x2, v2=v2, fw=fw, f=f, V=V, contact=contact,
        contact_intervals=contact_intervals(events, contact0, duration),
        scenario=scenario, control=control,
        sample_rate=sample_rate if control == 'sampled' else None, delay=delay, law=laws,
        events=tuple(events), stats=stats)


def _columns(x1, v1, x2, v2, contact, scenario: Scenario, with_law: bool):
    """
    Return fw (4), f (3) (None unless ``with_law``) and V (8)-(11) at every sample.

    In one pass of ``sample_law.sample_columns``: the same bits as ``dynamics.contact_force``
    where the flag says contact, ``control.control_force`` and ``lyapunov.lyapunov``, which
    stays the one for a V with the springs' pre-load (fw* > 0). NaN for V when k1 + Kp <= 0:
    there is no Lyapunov function (13), but the trajectory is still valid.
    """
    plant, gains = scenario.plant, scenario.gains
    n = len(x1)
    fw, f = np.empty(n), (np.empty(n) if with_law else NO_SAMPLES)
    try:
        rest = equilibrium(plant, gains)
    except ValueError:
        rest = None
    compiled_V = rest is not None and not rest.fw > 0.0
    V = np.empty(n) if compiled_V else NO_SAMPLES
    # Without a compiled V the constants are unused; NaN keeps their type.
    constants = ((plant.k1 + gains.Kp, rest.x1, plant.m1, plant.k2, rest.x2, plant.m2,
                  HERTZ_WEIGHT * plant.H) if compiled_V else (math.nan,) * 7)
    # Floats only: an int would compile the loop anew for its type.
    sample_columns(x1, v1, x2, v2, contact, float(plant.H), float(plant.p),
                   tuple(map(float, (gains.Kp, gains.Kv, gains.Kf, gains.xd))),
                   tuple(map(float, constants)), fw, f, V)
    if rest is None:
        V = np.full(n, np.nan)
    elif not compiled_V:
        V = np.asarray(lyapunov(x1, v1, x2, v2, contact, plant, gains, equilibrium=rest),
                       dtype=float)
    return fw, (f if with_law else None), V


class TickStates:
    """The state and contact flag at the end of every tick, as the plant node publishes them."""

    def __init__(self, ticks: int):
        self.states = np.empty((ticks, 4))
        self.contact = np.zeros(ticks, dtype=np.bool_)


def tick_count(duration: float, sample_rate: float) -> int:
    """Return the ticks of a sampled simulation: the last one is cut at ``duration``."""
    return int(math.ceil(duration * sample_rate * (1.0 - 1e-12)))


def _run_sampled(scenario: Scenario, duration: float, sample_rate: float, delay: int,
                 rtol: float, atol: float, sink, events, trace,
                 tick_states: Optional[TickStates] = None):
    """
    Zero-order-hold loop of ``delay`` ticks, all of it in one call of the kernel (``Plant.run``).

    Returns the stats, the tick times with the force held from each, and the law at each
    tick's state (None for delay 0, where it is the force held).
    """
    plant = Plant(scenario.plant, scenario.initial, sample_rate, rtol=rtol, atol=atol)
    ticks = tick_count(duration, sample_rate)
    forces, laws = plant.run(scenario.gains, ticks, delay, end_time=duration, sink=sink,
                             events=events, trace=trace, tick_states=tick_states)
    tick_times = np.minimum(np.arange(ticks + 1) / sample_rate, duration)
    return plant.integrator.stats, (tick_times, forces), (laws if delay else None)


def contact_intervals(events, contact0: bool, duration: float) -> Tuple[ContactInterval, ...]:
    """Pair entering and leaving events into intervals (open ones end at ``duration``)."""
    intervals = []
    start = 0.0 if contact0 else None
    for event in events:
        if event.entering:
            start = event.t
        elif start is not None:
            intervals.append(ContactInterval(start=start, end=event.t))
            start = None
    if start is not None:
        intervals.append(ContactInterval(start=start, end=duration, ongoing=True))
    return tuple(intervals)
