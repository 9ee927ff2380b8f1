"""The contact law (4), (7) of model/dynamics.py: one law, the same bits on every path."""

import math

from impact_sim_ros.model.dynamics import (
    contact_force, contact_force_at, contact_state, hertz_force)
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.model.scenario import preset
import numpy as np
import pytest

CASE3 = preset(3).plant


def _states(count: int, seed: int = 7) -> np.ndarray:
    draw = np.random.default_rng(seed)
    # Penetrations of both signs, and approach speeds on both sides of u' = -1/p.
    u = 10.0 ** draw.uniform(-9, -2, count) * draw.choice([-1.0, 1.0], count)
    x2 = draw.uniform(-1e-2, 1e-2, count)
    v2 = draw.uniform(-1.0, 1.0, count)
    v1 = v2 + draw.uniform(-2.0, 2.0, count) / CASE3.p
    return np.stack([x2 + u, v1, x2, v2], axis=1)


def test_the_scalar_and_the_vectorised_law_agree_to_the_bit():
    states = _states(20000)
    vectorised = contact_force(*states.T, CASE3)
    contact = contact_state(*states.T, CASE3.p)
    scalar = np.array([contact_force_at(x, CASE3, bool(c)) for x, c in zip(states, contact)])
    assert contact.any() and not contact.all()
    np.testing.assert_array_equal(scalar, vectorised)


@pytest.mark.parametrize('u, du, expected', [
    (1e-4, 0.0, 1e5 * 1e-6),
    (4e-6, 2.0, 1e5 * 8e-9 * 3.0),
    (0.0, -1.0, 0.0),
])
def test_hertz_force_is_the_paper_law(u, du, expected):
    assert hertz_force(u, du, 1e5, 1.0) == pytest.approx(expected, rel=1e-15)
    assert hertz_force(np.array([u]), du, 1e5, 1.0)[0] == pytest.approx(expected, rel=1e-15)


def test_hertz_force_takes_the_correctly_rounded_square_root():
    # 0.6186... is one of the values where Python's u ** 0.5 and math.sqrt(u) differ.
    draw = np.random.default_rng(3)
    values = draw.random(5000)
    differing = [u for u in values if float(u) ** 0.5 != math.sqrt(float(u))]
    assert differing, 'no value where pow and sqrt differ: the test cannot fail'
    for u in differing:
        assert hertz_force(float(u), 0.0, 1.0, 0.0) == float(u) * math.sqrt(float(u))


def test_the_plant_publishes_the_law_at_its_state():
    scenario = preset(3)
    plant = Plant(scenario.plant, scenario.initial, rate_hz=1000.0)
    forces = []
    while len(forces) < 50:
        plant.step(0.0)
        if plant.contact:
            forces.append((tuple(plant.state), plant.fw))
    for x, fw in forces:
        assert fw == contact_force(*x, scenario.plant)
