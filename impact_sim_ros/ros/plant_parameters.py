"""The plant node's parameters: their specs, and the plant and initial state they make."""

from typing import Dict, Optional

from impact_sim_ros.contract import (
    DEFAULT_COMMAND_TIMEOUT, DEFAULT_MAX_COMMAND_DELAY, DEFAULT_RATE_HZ)
from impact_sim_ros.errors import IntegrationError, ParameterError
from impact_sim_ros.model.integrate.integrator import free_flight_problem
from impact_sim_ros.model.params import InitialState, PlantParams
from impact_sim_ros.model.scenario import INITIAL_STATE_NAMES
from impact_sim_ros.ros.parameters import DELAY_RULE, ParameterSpec

PHYSICS = (
    ParameterSpec('m1', 1.0, 'manipulator mass', 'kg', 'm1', '> 0'),
    ParameterSpec('k1', 10.0, 'manipulator spring constant', 'N/m', 'k1', '>= 0'),
    ParameterSpec('c1', 0.2, 'manipulator damping', 'N s/m', 'c1', '>= 0'),
    ParameterSpec('m2', 10.0, 'equivalent mass of the wall', 'kg', 'm2', '> 0'),
    ParameterSpec('k2', 300.0, 'wall spring constant', 'N/m', 'k2', '>= 0'),
    ParameterSpec('c2', 0.5, 'wall damping', 'N s/m', 'c2', '>= 0'),
    ParameterSpec('H', 1.0e4, 'Hertz contact coefficient', 'N/m^1.5', 'H', '> 0'),
    ParameterSpec('p', 0.1, 'contact energy-loss parameter', 's/m', 'p', '>= 0'),
)
INITIAL = (
    ParameterSpec('x1_0', -0.1, 'initial manipulator position, applied at start and reset',
                  'm', 'x1(0)'),
    ParameterSpec('v1_0', 0.0, 'initial manipulator velocity, applied at start and reset',
                  'm/s', "x1'(0)"),
    ParameterSpec('x2_0', 0.0, 'initial wall position, applied at start and reset', 'm',
                  'x2(0)'),
    ParameterSpec('v2_0', 0.0, 'initial wall velocity, applied at start and reset', 'm/s',
                  "x2'(0)"),
)
LOOP = (
    ParameterSpec('rate_hz', DEFAULT_RATE_HZ, 'plant tick rate', 'Hz', '', '> 0', read_only=True),
    ParameterSpec('mode', 'realtime', 'loop mode', '', '', None, read_only=True,
                  choices=('realtime', 'lockstep')),
    ParameterSpec('delay_ticks', 0,
                  'lockstep: the loop delay, the force held over tick k being the command '
                  'answering the state of tick k - d (f = 0 while k < d); needs a controller '
                  'with answer_every_state true when > 0 (0: plain lockstep; realtime: 0 only, '
                  'its delay is measured, not set)', 'ticks', 'd', DELAY_RULE, read_only=True),
    ParameterSpec('max_command_delay', DEFAULT_MAX_COMMAND_DELAY,
                  'realtime: a command is applied only while the state it answers is at most '
                  'this old (simulation time); an older one is stale and f = 0 is held', 's',
                  '', '> 0'),
    ParameterSpec('command_timeout', DEFAULT_COMMAND_TIMEOUT,
                  'realtime: no command for this long after a state (wall time) is reported '
                  'as the controller gone silent', 's', '', '> 0'),
    ParameterSpec('max_force', 1.0e6, 'commands with |f| above this are rejected', 'N', '',
                  '> 0'),
    ParameterSpec('duration', 0.0,
                  'simulation time after which the loop stops (0: never)', 's', '', '>= 0'),
    ParameterSpec('start_paused', False, 'start paused (resume with ~/pause false)', '', '',
                  None, read_only=True),
    ParameterSpec('min_subscribers', 1,
                  'state subscribers to wait for before the loop starts', '', '',
                  '>= 0', read_only=True),
    ParameterSpec('realtime_priority', 0,
                  'SCHED_FIFO priority of every thread of the node, the loop and the middleware '
                  'threads, with memory locked (0: normal scheduling)', '', '', '0..99',
                  read_only=True),
)
SPECS = {spec.name: spec for spec in PHYSICS + INITIAL + LOOP}
# Exact free-flight steps one tick may need (some 30 ms of work): the plant's fastest rate
# max(sqrt(k/m), c/m) must stay below INTERVAL_PHASE * MAX_FREE_STEPS_PER_TICK * rate_hz,
# 5e6 1/s at 1 kHz. A tiny mass or a huge spring beyond that would take minutes to ages a tick.
MAX_FREE_STEPS_PER_TICK = 10_000
# All steps (free flight and contact) of one tick: a tick that needs more fails instead of
# blocking the node's only thread for long (about a second at most).
MAX_STEPS_PER_TICK = 50_000


def plant_from(values: Dict[str, object]) -> PlantParams:
    """Return the plant of a full set of the node's values."""
    return PlantParams(**{spec.name: values[spec.name] for spec in PHYSICS})


def initial_from(values: Dict[str, object]) -> InitialState:
    """Return the initial state of a full set of the node's values."""
    return InitialState(**{field: values[name] for name, field in INITIAL_STATE_NAMES.items()})


def plant_problem(values: Dict[str, object]) -> Optional[str]:
    """Why the plant's values are unusable (a rule, or a tick too stiff to integrate), or None."""
    if values['delay_ticks'] and values['mode'] != 'lockstep':
        return (f"delay_ticks = {values['delay_ticks']} needs mode lockstep (mode is "
                f"{values['mode']}: a realtime loop's delay is measured, not set)")
    try:
        plant = plant_from(values)
        initial_from(values)
    except (ParameterError, IntegrationError) as error:
        return str(error)
    return free_flight_problem(plant, 1.0 / values['rate_hz'], MAX_FREE_STEPS_PER_TICK)
