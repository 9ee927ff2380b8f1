"""Event location and accuracy of the integrator against problems with known answers."""

import math

from impact_sim_ros.model.integrate.dense_output import OutputSink
from impact_sim_ros.model.integrate.events import in_contact
from impact_sim_ros.model.integrate.free_flight import propagate, transition
from impact_sim_ros.model.integrate.integrator import (
    continuous_constants, EVENT_TIME_TOLERANCE, Integrator, sampled_constants)
from impact_sim_ros.model.params import ControllerGains, InitialState, PlantParams
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.model.restitution import restitution_coefficient
import numpy as np
import pytest
from scipy.special import beta

FREE_MASSES = {'m1': 1.0, 'k1': 0.0, 'c1': 0.0, 'm2': 10.0, 'k2': 0.0, 'c2': 0.0, 'H': 1.0e4}


def hertz_contact_duration(m1, m2, H, v0):
    """Return the closed form for two free masses, p = 0: 2 u_max / v0 * (2/5) B(2/5, 1/2)."""
    m_eff = m1 * m2 / (m1 + m2)
    u_max = (5.0 * m_eff * v0 * v0 / (4.0 * H)) ** 0.4
    return 2.0 * u_max / v0 * 0.4 * beta(0.4, 0.5)


def run_collision(p, v0, duration=0.5):
    plant = PlantParams(p=p, **FREE_MASSES)
    integrator = Integrator()
    events = []
    x0 = (-0.01, v0, 0.0, 0.0)
    state, contact = integrator.advance(x0, False, 0.0, duration,
                                        sampled_constants(plant, 0.0), events=events)
    return events, state, contact


@pytest.mark.parametrize('speed', [0.05, 0.3, 2.0])
def test_contact_start_in_uniform_motion(speed):
    plant = PlantParams(m1=1.0, k1=0.0, c1=0.0, m2=10.0, k2=300.0, c2=0.5, H=1e4, p=0.1)
    events = []
    Integrator().advance((-0.1, speed, 0.0, 0.0), False, 0.0, 0.1 / speed + 0.01,
                         sampled_constants(plant, 0.0), events=events)
    assert events[0].entering
    assert events[0].cause == 'penetration'
    assert abs(events[0].t - 0.1 / speed) <= 1e-12


def test_contact_start_of_an_oscillator():
    # x1(t) = -0.1 cos(5 t) reaches the wall (at rest at 0) at t = pi / 10.
    plant = PlantParams(m1=1.0, k1=25.0, c1=0.0, m2=10.0, k2=300.0, c2=0.0, H=1e4, p=0.0)
    events = []
    Integrator().advance((-0.1, 0.0, 0.0, 0.0), False, 0.0, 0.5,
                         sampled_constants(plant, 0.0), events=events)
    assert abs(events[0].t - math.pi / 10.0) <= 1e-12


def test_no_contact_when_the_manipulator_stops_short():
    plant = PlantParams(m1=1.0, k1=25.0, c1=0.0, m2=10.0, k2=300.0, c2=0.0, H=1e4, p=0.0)
    events = []
    # Rest position 1 mm before the wall: the oscillation turns 0.1 mm before it.
    state, contact = Integrator().advance((-0.0019, 0.0, 0.0, 0.0), False, 0.0, 3.0,
                                          sampled_constants(plant, -0.025), events=events)
    assert events == []
    assert not contact


def test_grazing_contact_between_two_samples_is_found():
    # The turning point of x1 lies 1 um inside the wall, between the ends of a free interval.
    plant = PlantParams(m1=1.0, k1=25.0, c1=0.0, m2=10.0, k2=0.0, c2=0.0, H=1e4, p=0.0)
    amplitude = 0.05
    offset = -amplitude + 1e-6
    x0 = (offset - amplitude, 0.0, 0.0, 0.0)
    events = []
    Integrator().advance(x0, False, 0.0, 1.0, sampled_constants(plant, 25.0 * offset),
                         events=events)
    assert events and events[0].entering
    expected = math.acos(offset / amplitude) / 5.0  # the first x1 = 0
    assert abs(events[0].t - expected) < 1e-9


@pytest.mark.parametrize('v0', [0.01, 0.3, 3.0])
def test_elastic_collision_duration_and_rebound(v0):
    events, state, contact = run_collision(p=0.0, v0=v0, duration=0.01 / v0 + 1.0)
    start, end = events[0], events[1]
    assert start.entering and not end.entering
    assert end.cause == 'penetration'
    expected = hertz_contact_duration(1.0, 10.0, 1e4, v0)
    assert abs((end.t - start.t) - expected) <= 1e-9
    rebound = end.state[1] - end.state[3]
    np.testing.assert_allclose(rebound, -v0, rtol=1e-9)


@pytest.mark.parametrize('p, v0', [(0.1, 0.3), (1.0, 0.5), (2.0, 0.4)])
def test_lossy_collision_restitution_matches_a15(p, v0):
    events, state, contact = run_collision(p=p, v0=v0, duration=1.0)
    end = events[1]
    e_measured = -(end.state[1] - end.state[3]) / v0
    assert abs(e_measured - restitution_coefficient(p, v0)) <= 1e-9


def test_contact_ends_by_the_velocity_condition():
    # In contact, the manipulator is pulled back hard: u' falls below -1/p while u > 0.
    plant = PlantParams(m1=1.0, k1=0.0, c1=0.0, m2=10.0, k2=0.0, c2=0.0, H=1e4, p=2.0)
    events = []
    x0 = (1e-3, -0.45, 0.0, 0.0)
    assert in_contact(x0, plant.p)
    state, contact = Integrator().advance(x0, True, 0.0, 0.05,
                                          sampled_constants(plant, -500.0), events=events)
    end = events[0]
    assert not end.entering and end.cause == 'velocity'
    u = end.state[0] - end.state[2]
    assert u > 0.0
    assert abs(1.0 + plant.p * (end.state[1] - end.state[3])) <= 1e-10
    assert not contact


def test_event_time_tolerance_is_within_the_issue_bound():
    assert EVENT_TIME_TOLERANCE <= 1e-9


def test_one_advance_equals_many_ticks():
    plant = PlantParams(m1=1.0, k1=10.0, c1=0.2, m2=10.0, k2=300.0, c2=0.5, H=1e4, p=0.1)
    constants = sampled_constants(plant, 2.0)
    x0 = (-0.01, 0.2, 0.0, 0.0)
    whole, _ = Integrator().advance(x0, False, 0.0, 0.3, constants)
    integrator = Integrator()
    x, contact = x0, False
    for k in range(300):
        x, contact = integrator.advance(x, contact, k * 1e-3, (k + 1) * 1e-3, constants)
    np.testing.assert_allclose(x, whole, rtol=1e-9, atol=1e-10)


def test_output_sink_matches_a_direct_advance():
    plant = PlantParams(m1=1.0, k1=10.0, c1=0.2, m2=10.0, k2=300.0, c2=0.5, H=1e4, p=0.1)
    gains = ControllerGains(Kp=15.0, Kv=3.0, Kf=0.5, xd=0.0)
    constants = continuous_constants(plant, gains)
    x0 = (-0.1, 0.0, 0.0, 0.0)
    times = np.linspace(0.01, 1.0, 100)
    sink = OutputSink(times)
    Integrator().advance(x0, False, 0.0, 1.0, constants, sink=sink)
    assert sink.filled == len(times)
    for index in (10, 35, 47, 99):
        direct, _ = Integrator().advance(x0, False, 0.0, float(times[index]), constants)
        np.testing.assert_allclose(sink.states[index], direct, rtol=1e-8, atol=1e-11)


def test_advance_is_deterministic():
    plant = PlantParams(m1=1.0, k1=10.0, c1=0.2, m2=10.0, k2=300.0, c2=0.5, H=1e4, p=0.1)
    gains = ControllerGains(Kp=15.0, Kv=3.0, Kf=0.0, xd=0.3)
    constants = continuous_constants(plant, gains)
    runs = [Integrator().advance((-0.1, 0.0, 0.0, 0.0), False, 0.0, 3.0, constants)
            for _ in range(2)]
    assert runs[0] == runs[1]


@pytest.mark.parametrize('rtol, atol', [(0.0, 1e-13), (1e-10, -1.0), (math.nan, 1e-13)])
def test_invalid_tolerances(rtol, atol):
    with pytest.raises(ValueError, match='rtol|atol'):
        Integrator(rtol=rtol, atol=atol)


# Far from the wall (it is at 0): every tick is one exact free-flight interval.
FREE_TICKS_START = InitialState(x1=-0.3, v1=0.5, x2=0.0, v2=0.0)


def test_cached_transitions_are_the_transitions_themselves():
    # A tick's interval t_k+1 - t_k takes a dozen values that the cache keeps: each tick must
    # still be the exact transition over its own interval, to the bit.
    plant = PlantParams(m1=1.0, k1=10.0, c1=0.2, m2=10.0, k2=300.0, c2=0.5, H=1e4, p=0.1)
    ticks = Plant(plant, FREE_TICKS_START, 1000.0)
    x = FREE_TICKS_START.as_tuple()
    for k in range(300):
        force = -5.0 - 0.01 * k
        ticks.step(force)
        tau = (k + 1) / 1000.0 - k / 1000.0
        x = propagate(x, force, transition(10.0, 0.2, 1.0, 300.0, 0.5, 0.1, tau))
        assert ticks.state == x, k
    assert ticks.integrator.stats.free_intervals == 300


def test_new_plant_parameters_do_not_reuse_the_old_transitions():
    plant = PlantParams(m1=1.0, k1=10.0, c1=0.2, m2=10.0, k2=300.0, c2=0.5, H=1e4, p=0.1)
    stiffer = plant.replace(k1=20.0, k2=310.0)
    ticks = Plant(plant, FREE_TICKS_START, 1000.0)
    for _ in range(100):
        ticks.step(-5.0)
    ticks.set_params(stiffer)
    fresh = Plant(stiffer, FREE_TICKS_START, 1000.0)
    fresh.state, fresh.tick = ticks.state, ticks.tick
    for _ in range(100):
        assert ticks.step(-5.0) == fresh.step(-5.0)
