"""
The plant as a stateful object advanced tick by tick with a held force.

This is the one code path of sampled control: the offline sampled simulation and the ROS plant
node both call ``Plant.step``, so a lockstep ROS run reproduces the offline result bit for bit.
"""

import math
from typing import List, Optional, Tuple

from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.dynamics import contact_force_at
from impact_sim_ros.model.integrate.dense_output import OutputSink
from impact_sim_ros.model.integrate.events import ContactEvent, in_contact
from impact_sim_ros.model.integrate.integrator import (
    DEFAULT_ATOL, DEFAULT_RTOL, Integrator, sampled_constants)
from impact_sim_ros.model.params import InitialState, PlantParams

State = Tuple[float, float, float, float]


def tick_stamp_ns(tick: int, rate_hz: float) -> int:
    """Return the simulation time of tick ``tick`` in integer nanoseconds (tick / rate)."""
    return int(round(tick * 1e9 / rate_hz))


def _check_force(force: float) -> None:
    if not math.isfinite(force):
        raise ParameterError(f'force = {force!r} must be finite')


class Plant:
    """
    The manipulator and the wall, advanced in ticks of 1 / ``rate_hz`` with the force held.

    Parameters
    ----------
    params : PlantParams
        The plant; ``set_params`` changes it from the next tick on.
    initial : InitialState
        The state at tick 0 and after ``reset``.
    rate_hz : float
        Tick rate [Hz], > 0.

    """

    def __init__(self, params: PlantParams, initial: InitialState, rate_hz: float,
                 rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL):
        if isinstance(rate_hz, bool) or not (isinstance(rate_hz, (int, float))
                                             and math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ParameterError(f'rate_hz = {rate_hz!r} must be finite and > 0')
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.params = params
        self._constants = sampled_constants(params, 0.0)  # the force is each tick's
        self.initial = initial
        self.integrator = Integrator(rtol=rtol, atol=atol)
        self.tick = 0
        self.state: State = initial.as_tuple()
        self.contact = in_contact(self.state, params.p)

    @property
    def time(self) -> float:
        """Return the simulation time of the current state [s]."""
        return self.tick / self.rate_hz

    @property
    def stamp_ns(self) -> int:
        """Return the simulation time of the current state [ns]."""
        return tick_stamp_ns(self.tick, self.rate_hz)

    @property
    def fw(self) -> float:
        """Return the contact force at the current state [N]."""
        return contact_force_at(self.state, self.params, self.contact)

    def set_params(self, params: PlantParams) -> None:
        """Use ``params`` from the next tick on; the state is kept."""
        self.params = params
        self._constants = sampled_constants(params, 0.0)
        # The contact condition depends on p; re-evaluate it for the kept state.
        self.contact = in_contact(self.state, params.p)

    def reset(self, initial: Optional[InitialState] = None) -> None:
        """Return to the initial state; the tick count (simulation time) goes on."""
        if initial is not None:
            self.initial = initial
        self.state = self.initial.as_tuple()
        self.contact = in_contact(self.state, self.params.p)
        self.integrator.reset()

    def step(self, force: float, end_time: Optional[float] = None,
             sink: Optional[OutputSink] = None,
             events: Optional[List[ContactEvent]] = None, trace: Optional[list] = None) -> State:
        """
        Advance one tick with ``force`` [N] held and return the new state.

        ``end_time`` shortens the tick (the last one of a simulation whose duration is not a
        whole number of ticks).
        """
        _check_force(force)
        t0 = self.tick / self.rate_hz
        t1 = (self.tick + 1) / self.rate_hz
        if end_time is not None:
            t1 = min(t1, end_time)
        self.state, self.contact = self.integrator.advance(
            self.state, self.contact, t0, t1, self._constants, sink, events, trace, F0=force)
        self.tick += 1
        return self.state
