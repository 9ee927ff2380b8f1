"""The compiled columns of a trajectory (``sample_law``) are the bits of the NumPy laws."""

import json
import os
import subprocess
import sys

from impact_sim_ros.model.control import control_force
from impact_sim_ros.model.dynamics import contact_force
from impact_sim_ros.model.integrate.sample_law import dissipation_columns, sample_columns
from impact_sim_ros.model.lyapunov import dissipation, equilibrium, HERTZ_WEIGHT, lyapunov
from impact_sim_ros.model.params import ControllerGains, PlantParams
from impact_sim_ros.model.scenario import CASES, preset
from impact_sim_ros.model.simulation import simulate
import numpy as np
import pytest

SAMPLES = 2000


def _bits(array) -> np.ndarray:
    return np.asarray(array, dtype=float).view(np.uint64)


def _random_trajectory(seed: int, p_zero: bool):
    """Return states around the wall, flags, a plant and gains without pre-load (xd <= 0)."""
    rng = np.random.default_rng(seed)
    plant = PlantParams(m1=rng.uniform(0.5, 2.0), k1=rng.uniform(0.0, 20.0),
                        c1=rng.uniform(0.0, 1.0), m2=rng.uniform(1.0, 20.0),
                        k2=rng.uniform(0.0, 500.0), c2=rng.uniform(0.0, 1.0),
                        H=10.0 ** rng.uniform(3.0, 8.0),
                        p=0.0 if p_zero else rng.uniform(0.5, 2.0))
    gains = ControllerGains(Kp=rng.uniform(0.0, 50.0), Kv=rng.uniform(-1.0, 5.0),
                            Kf=rng.uniform(0.0, 3.0), xd=rng.uniform(-0.2, 0.0))
    x1, x2 = rng.uniform(-1e-2, 1e-2, SAMPLES), rng.uniform(-1e-2, 1e-2, SAMPLES)
    v1, v2 = rng.uniform(-3.0, 3.0, SAMPLES), rng.uniform(-3.0, 3.0, SAMPLES)
    x2[:10] = x1[:10]  # u = 0 exactly
    contact = rng.integers(2, size=SAMPLES).astype(bool)
    return (x1, v1, x2, v2), contact, plant, gains


def _columns(states, contact, plant, gains, with_law=True, with_V=True):
    n = len(contact)
    fw, f, V = np.empty(n), np.empty(n if with_law else 0), np.empty(n if with_V else 0)
    rest = equilibrium(plant, gains)
    constants = (plant.k1 + gains.Kp, rest.x1, plant.m1, plant.k2, rest.x2, plant.m2,
                 HERTZ_WEIGHT * plant.H)
    sample_columns(*states, contact, plant.H, plant.p,
                   (gains.Kp, gains.Kv, gains.Kf, gains.xd), constants, fw, f, V)
    return fw, f, V


@pytest.mark.parametrize('seed', [1, 2, 3])
@pytest.mark.parametrize('p_zero', [False, True])
def test_columns_are_the_numpy_laws_to_the_bit(seed, p_zero):
    states, contact, plant, gains = _random_trajectory(seed, p_zero)
    fw, f, V = _columns(states, contact, plant, gains)
    x1, v1, x2, v2 = states
    expected_fw = np.zeros(SAMPLES)
    expected_fw[contact] = contact_force(x1[contact], v1[contact], x2[contact], v2[contact],
                                         plant)
    np.testing.assert_array_equal(_bits(fw), _bits(expected_fw))
    np.testing.assert_array_equal(_bits(f), _bits(control_force(x1, v1, expected_fw, gains)))
    np.testing.assert_array_equal(_bits(V), _bits(lyapunov(*states, contact, plant, gains)))
    # The inputs reach every branch: the force cut at 0, contact at and inside the wall.
    u, factor = x1 - x2, 1.0 + plant.p * (v1 - v2)
    assert np.any(contact & (u > 0.0) & (expected_fw > 0.0))
    assert np.any(contact & (u == 0.0))
    if not p_zero:
        assert np.any(contact & (u > 0.0) & (factor < 0.0))


def test_empty_columns_are_left_alone():
    states, contact, plant, gains = _random_trajectory(4, False)
    fw, f, V = _columns(states, contact, plant, gains, with_law=False, with_V=False)
    full, _, _ = _columns(states, contact, plant, gains)
    assert f.size == 0 and V.size == 0
    np.testing.assert_array_equal(_bits(fw), _bits(full))


@pytest.mark.parametrize('case', CASES)
@pytest.mark.parametrize('output_rate', [None, 1000.0])
def test_simulate_columns_are_those_of_the_laws(case, output_rate):
    # Case 5 presses into the wall at rest (xd = 0.3): its V is NumPy's with the pre-load.
    result = simulate(preset(case), duration=5.0, output_rate=output_rate)
    states = (result.x1, result.v1, result.x2, result.v2)
    plant, gains = result.scenario.plant, result.scenario.gains
    contact = result.contact
    expected_fw = np.zeros(result.t.size)
    expected_fw[contact] = contact_force(*(x[contact] for x in states), plant)
    np.testing.assert_array_equal(_bits(result.fw), _bits(expected_fw))
    np.testing.assert_array_equal(
        _bits(result.f), _bits(control_force(result.x1, result.v1, expected_fw, gains)))
    np.testing.assert_array_equal(_bits(result.V),
                                  _bits(lyapunov(*states, contact, plant, gains)))
    assert np.any(result.fw > 0.0)


def _dissipation_columns(states, fw, contact, plant, gains):
    n = len(contact)
    u, w, damping, in_contact = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    constants = (2.0 * (plant.c1 + gains.Kv), 2.0 * plant.c2, 2.0 * plant.p * plant.H,
                 2.0 * gains.Kf)
    dissipation_columns(*states, fw, contact, plant.p, constants, u, w, damping, in_contact)
    return u, w, damping, in_contact


@pytest.mark.parametrize('seed', [1, 2, 3])
@pytest.mark.parametrize('p_zero', [False, True])
def test_dissipation_columns_are_the_numpy_terms_to_the_bit(seed, p_zero):
    states, contact, plant, gains = _random_trajectory(seed, p_zero)
    fw, _, _ = _columns(states, contact, plant, gains)
    u, w, damping, in_contact = _dissipation_columns(states, fw, contact, plant, gains)
    x1, v1, x2, v2 = states
    terms = dissipation(v1, v2, x1 - x2, v1 - v2, fw, contact, plant, gains)
    np.testing.assert_array_equal(_bits(u), _bits(x1 - x2))
    np.testing.assert_array_equal(_bits(w), _bits(1.0 + plant.p * (v1 - v2)))
    np.testing.assert_array_equal(
        _bits(damping), _bits(terms.damping_manipulator + terms.damping_wall))
    np.testing.assert_array_equal(_bits(in_contact),
                                  _bits(terms.contact_loss + terms.impact_control))
    assert np.all(in_contact[~contact] == 0.0) and np.any(in_contact[contact] > 0.0)


PURE_PYTHON = r"""
import json, sys
sys.path.insert(0, {test_dir!r})
import numpy as np
from test_sample_law import _columns, _dissipation_columns, _random_trajectory
states, contact, plant, gains = _random_trajectory(5, False)
columns = _columns(states, contact, plant, gains)
columns += _dissipation_columns(states, columns[0], contact, plant, gains)
print(json.dumps([column.tolist() for column in columns]))
"""


def test_the_pure_python_path_agrees_bit_for_bit(tmp_path):
    path = tmp_path / 'columns.py'
    path.write_text(PURE_PYTHON.format(test_dir=os.path.dirname(os.path.abspath(__file__))))
    result = subprocess.run([sys.executable, str(path)], capture_output=True, text=True,
                            env=dict(os.environ, NUMBA_DISABLE_JIT='1'), timeout=300,
                            check=False)
    assert result.returncode == 0, result.stderr
    pure = json.loads(result.stdout.strip().splitlines()[-1])
    states, contact, plant, gains = _random_trajectory(5, False)
    columns = _columns(states, contact, plant, gains)
    columns += _dissipation_columns(states, columns[0], contact, plant, gains)
    assert len(pure) == 7 and pure == [column.tolist() for column in columns]
