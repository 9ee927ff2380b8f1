"""
Compile the integrator kernel into its cache: ``python -m impact_sim_ros.model.integrate.warm``.

``make venv`` and a colcon install (``setup.py``) run it once, so that a node or ``impact-sim``
loads machine code instead of compiling it at start. ``warm()`` makes the calls that every
user of the kernel makes (the same argument types: numba compiles one version per type
signature) and returns the seconds they took; printed, that is the cold compile time when the
cache was empty and the warm start-up time when it was full.
"""

import sys
import time
from types import SimpleNamespace

from impact_sim_ros.model.integrate.dense_output import OutputSink
from impact_sim_ros.model.integrate.events import in_contact
from impact_sim_ros.model.integrate.integrator import (
    body_rate, continuous_constants, Integrator, sampled_constants)
from impact_sim_ros.model.integrate.jit import CACHE
from impact_sim_ros.model.integrate.sample_law import sample_columns
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.model.scenario import preset
import numpy as np


def warm() -> float:
    """Run every compiled entry once, as its callers do; return the seconds it took."""
    start = time.perf_counter()
    scenario = preset(3)
    plant, gains = scenario.plant, scenario.gains
    x0 = scenario.initial.as_tuple()
    in_contact(x0, plant.p)
    body_rate(1.0 / plant.m1, plant.k1, plant.c1)
    constants = continuous_constants(plant, gains)
    # Through a contact (0.1 s from the wall at rest), with and without the output and trace.
    Integrator().advance(x0, False, 0.0, 0.5, constants, sink=OutputSink(np.arange(1, 500) / 1e3),
                         events=[], trace=[])
    Integrator().advance(x0, False, 0.0, 0.5, sampled_constants(plant, 1.0), events=[])
    ticks = Plant(plant, scenario.initial, 1000.0)
    for _ in range(3):
        ticks.step(0.5)
    # The offline sampled loop, all its ticks in one call (with and without the tick states).
    loop = Plant(plant, scenario.initial, 1000.0)
    tick_states = SimpleNamespace(states=np.empty((400, 4)), contact=np.zeros(400, dtype=bool))
    loop.run(gains, 400, delay=1, end_time=0.4, events=[], tick_states=tick_states)
    loop.run(gains, 100, end_time=0.5, sink=OutputSink(np.arange(401, 500) / 1e3), events=[],
             trace=[])
    # The columns of simulate (fw, f, V; an empty f or V has the same type).
    samples = np.linspace(-0.01, 0.01, 4)
    sample_columns(samples, samples, 0.0 * samples, samples, samples > 0.0, plant.H, plant.p,
                   (1.0, 2.0, 3.0, 4.0), (1.0,) * 7, np.empty(4), np.empty(4), np.empty(0))
    return time.perf_counter() - start


def main() -> int:
    """Warm the cache and say how long it took."""
    seconds = warm()
    where = 'cached' if CACHE else 'not cached (no writable cache directory)'
    print(f'integrator kernel ready in {seconds:.2f} s ({where})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
