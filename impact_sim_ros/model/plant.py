"""
The plant as a stateful object advanced tick by tick with a held force.

This is the one code path of sampled control: the ROS plant node calls ``Plant.step`` once per
tick with the controller's force; the offline sampled simulation calls ``Plant.run``, which runs
all its ticks, the law (3) included, in one call of the compiled kernel and does for each tick
what ``step`` does, to the bit, so a lockstep ROS run reproduces the offline result bit for bit.
"""

import math
from typing import List, Optional, Tuple

from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.dynamics import contact_force_at
from impact_sim_ros.model.integrate.dense_output import OutputSink
from impact_sim_ros.model.integrate.events import ContactEvent, in_contact
from impact_sim_ros.model.integrate.integrator import (
    DEFAULT_ATOL, DEFAULT_RTOL, Integrator, sampled_constants)
from impact_sim_ros.model.loop import check_delay
from impact_sim_ros.model.params import ControllerGains, InitialState, PlantParams
import numpy as np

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

    def run(self, gains: ControllerGains, ticks: int, delay: int = 0,
            end_time: Optional[float] = None, sink: Optional[OutputSink] = None,
            events: Optional[List[ContactEvent]] = None, trace: Optional[list] = None,
            tick_states=None) -> Tuple[np.ndarray, np.ndarray]:
        """
        Run ``ticks`` ticks of the digital loop of ``MODEL.md`` in one call of the kernel.

        Tick k holds the law (3) of ``gains`` at the state of tick k - ``delay`` (0 while
        k < ``delay``, counted from this call's first tick), as ``step`` would hold it given
        ``control_force(x1, x1', fw, gains)`` and ``loop.held_force``, and does what ``step``
        does, to the bit. ``tick_states``: an object whose ``states`` (ticks, 4) and
        ``contact`` (ticks,) arrays receive each tick's end state and contact flag.

        Returns
        -------
        (forces, laws) : numpy.ndarray
            ticks + 1 each: the force held over each tick and the law at each tick's state,
            the last ones at the end state.

        Raises
        ------
        ParameterError, IntegrationError
            As ``step`` raises them for the tick that fails; the plant then keeps its state
            and tick from before the call.

        """
        if isinstance(ticks, bool) or not isinstance(ticks, int) or ticks < 0:
            raise ParameterError(f'ticks = {ticks!r} must be a whole number >= 0')
        delay = check_delay(delay)
        forces, laws = np.empty(ticks + 1), np.empty(ticks + 1)
        state, contact, done = self.integrator.advance_ticks(
            self.state, self.contact, self._constants, gains, self.rate_hz, self.tick,
            math.inf if end_time is None else end_time, delay, forces, laws, sink, events, trace,
            tick_states)
        if done < ticks:
            _check_force(forces[done])
        self.state, self.contact = state, contact
        self.tick += ticks
        return forces, laws
