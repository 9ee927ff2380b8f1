"""
The sampled loop as Python drives it, tick by tick: the reference the compiled loop is held to.

``python_run_sampled`` is ``model.simulation._run_sampled`` as it was before the loop moved into
the kernel (``Plant.run``): per tick ``control_force`` at the plant's state and ``Plant.fw``,
``loop.held_force``, ``Plant.step``, the calls a lockstep ROS loop makes across its processes.
``python_loop`` makes ``simulate`` use it (the benchmarks time it against the kernel).
"""

import contextlib

from impact_sim_ros.model import simulation
from impact_sim_ros.model.control import control_force
from impact_sim_ros.model.loop import held_force
from impact_sim_ros.model.plant import Plant
import numpy as np


def python_run_sampled(scenario, duration, sample_rate, delay, rtol, atol, sink, events, trace,
                       tick_states=None):
    """Run ``_run_sampled``'s loop in Python (same arguments and results)."""
    plant = Plant(scenario.plant, scenario.initial, sample_rate, rtol=rtol, atol=atol)
    ticks = simulation.tick_count(duration, sample_rate)
    forces = np.empty(ticks + 1)
    laws = np.empty(ticks + 1)
    for k in range(ticks):
        laws[k] = control_force(plant.state[0], plant.state[1], plant.fw, scenario.gains)
        forces[k] = held_force(laws, k, delay)
        plant.step(forces[k], end_time=duration, sink=sink, events=events, trace=trace)
        if tick_states is not None:
            tick_states.states[k] = plant.state
            tick_states.contact[k] = plant.contact
    laws[ticks] = control_force(plant.state[0], plant.state[1], plant.fw, scenario.gains)
    forces[ticks] = held_force(laws, ticks, delay)
    tick_times = np.minimum(np.arange(ticks + 1) / sample_rate, duration)
    return plant.integrator.stats, (tick_times, forces), (laws if delay else None)


@contextlib.contextmanager
def python_loop():
    """Within the block, ``simulate(control='sampled')`` runs ``python_run_sampled``."""
    compiled = simulation._run_sampled
    simulation._run_sampled = python_run_sampled
    try:
        yield
    finally:
        simulation._run_sampled = compiled
