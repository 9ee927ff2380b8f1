"""
Extreme but valid physics, and values beyond what can be integrated (core only, no ROS).

The issue's extremes: H from 1e2 to 1e9 N/m^1.5, p from 0 to 100 s/m, sampled control from
100 Hz to 10 kHz. No NaN anywhere, V decreases in the continuous simulation, and the integrator
refines its steps inside a stiff contact instead of failing. Values beyond that (a mass of
1e-300 kg, a state of 1e300 m, H = 1e50) must end in a clear ``IntegrationError`` (a
``ValueError``) after bounded work: before the fix they hung for ever or returned NaN.
"""

import math
import signal

from hypothesis import given, settings, strategies as st
from impact_sim_ros.analysis.decrease import check_decrease
from impact_sim_ros.cli.main import main
from impact_sim_ros.errors import IntegrationError
from impact_sim_ros.model.integrate.integrator import Integrator, sampled_constants
from impact_sim_ros.model.lyapunov import HERTZ_WEIGHT
from impact_sim_ros.model.params import InitialState
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.model.scenario import preset, Scenario
from impact_sim_ros.model.simulation import simulate
import numpy as np
from physics_helpers import assert_decreases_but_for_returns
import pytest

H_RANGE = (1e2, 1e9)
P_RANGE = (0.0, 100.0)
ARRAYS = ('t', 'x1', 'v1', 'x2', 'v2', 'fw', 'f', 'V')
# A failing case must fail within this wall time; it hung for ever before the fix.
HANG_LIMIT_S = 60


def scenario(case: int, H: float, p: float, initial: InitialState = None) -> Scenario:
    base = preset(case)
    return Scenario(base.plant.replace(H=H, p=p), base.gains,
                    base.initial if initial is None else initial)


def assert_finite(result):
    for name in ARRAYS:
        values = getattr(result, name)
        assert np.all(np.isfinite(values)), f'{name} has {np.count_nonzero(~np.isfinite(values))}'
    assert np.all(result.fw >= 0.0)


@pytest.fixture
def hang_guard():
    """Fail a test that does not finish in HANG_LIMIT_S (the integrator used to loop)."""
    def expired(signum, frame):
        raise AssertionError(f'still integrating after {HANG_LIMIT_S} s: a hang')

    previous = signal.signal(signal.SIGALRM, expired)
    signal.alarm(HANG_LIMIT_S)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


# -- the extremes: continuous control ----------------------------------------------

CORNERS = [(H, p) for H in H_RANGE for p in P_RANGE]
INTERIOR = [(1e4, 0.1), (1e6, 10.0), (3e7, 1.0), (3e3, 50.0)]


@pytest.mark.parametrize('case', [3, 5])
@pytest.mark.parametrize('H, p', CORNERS + INTERIOR)
def test_continuous_V_decreases_over_the_range(case, H, p):
    result = simulate(scenario(case, H, p), 2.0, output_rate=1000.0)
    assert_finite(result)
    assert result.contact_intervals, 'the manipulator never reached the wall'
    check = check_decrease(result.t, result.V, contact=result.contact,
                           u=result.x1 - result.x2)
    assert check.verdict == 'decrease', (check.violations[:3], check.max_increase)
    assert result.V[-1] < result.V[0]


@pytest.mark.parametrize('p', P_RANGE)
def test_a_stiff_contact_is_refined_not_failed(p):
    soft = simulate(scenario(3, H_RANGE[0], p), 2.0, output_rate=None)
    stiff = simulate(scenario(3, H_RANGE[1], p), 2.0, output_rate=None)

    def mean_contact_step(result):
        contact_time = sum(interval.duration for interval in result.contact_intervals)
        return contact_time / result.stats.contact_steps

    for result in (soft, stiff):
        assert result.stats.contact_steps > 0 and result.stats.rejected_steps > 0
    # The Hertz contact lasts ~ H^(-2/5): 600 times shorter at 1e9 than at 1e2. The steps
    # shrink with it (rejected ones included), so each contact still takes a few dozen.
    assert mean_contact_step(stiff) < mean_contact_step(soft) / 100.0
    for result in (soft, stiff):
        assert result.stats.contact_steps <= 60 * len(result.contact_intervals)


@settings(max_examples=40, deadline=None)
@given(log_H=st.floats(math.log10(H_RANGE[0]), math.log10(H_RANGE[1])),
       p=st.one_of(st.sampled_from(P_RANGE), st.floats(*P_RANGE)),
       x1_0=st.floats(-0.2, -0.01), v1_0=st.floats(0.0, 1.0),
       case=st.sampled_from([1, 2, 3, 4, 5]))
def test_V_never_increases_anywhere_in_the_range(log_H, p, x1_0, v1_0, case):
    # test_simulation's property test draws H in 1e3..1e6 and p in 0..5: this one the issue's
    # full range, on the Table 1 cases (undamped ones included). At large p the contact can end
    # by the velocity condition and come back inside the wall even from rest (found here:
    # case 1, H = 562, p = 100, x1(0) = -0.125 m: V rises by 1.6e-6 J, 4e-6 V(0), at the
    # return, the same at rtol 1e-12): that jump is the model's, not the integrator's.
    initial = InitialState(x1=x1_0, v1=v1_0, x2=0.0, v2=0.0)
    result = simulate(scenario(case, 10.0 ** log_H, p, initial), 2.0, output_rate=500.0)
    assert_finite(result)
    check = check_decrease(result.t, result.V, rtol=1e-8, contact=result.contact,
                           u=result.x1 - result.x2)
    assert_decreases_but_for_returns(result, check)


def test_a_return_into_contact_inside_the_wall_is_the_only_increase():
    # Beyond the paper's argument: p v0 = 1000. The contact ends by the velocity condition
    # with u > 0 and comes back before u reaches 0, and V jumps up by the Hertz term a H u^2.5
    # there (MODEL.md: "an analysis should report it"). Nothing else increases V.
    plant = preset(1).plant.replace(H=1e9, p=100.0)
    result = simulate(Scenario(plant, preset(1).gains, InitialState(-0.1, 10.0, 0.0, 0.0)),
                      0.1, output_rate=None)
    assert_finite(result)
    check = check_decrease(result.t, result.V, contact=result.contact,
                           u=result.x1 - result.x2)
    assert check.violations, 'no return into contact: the case no longer tests it'
    assert_decreases_but_for_returns(result, check)
    for time, increase in check.violations:
        event = max((event for event in result.events if event.entering and event.t <= time),
                    key=lambda event: event.t)
        assert event.cause == 'velocity' and event.state[0] - event.state[2] > 0.0
        # The sample after the return: the jump, less what the contact dissipated since.
        jump = HERTZ_WEIGHT * plant.H * (event.state[0] - event.state[2]) ** 2.5
        assert 0.9 * jump < increase


# -- the extremes: sampled control ----------------------------------------------------

@pytest.mark.parametrize('rate', [100.0, 1000.0, 10000.0])
@pytest.mark.parametrize('case', [3, 5])
@pytest.mark.parametrize('H, p', CORNERS)
def test_sampled_control_stays_finite_and_converges(rate, case, H, p):
    result = simulate(scenario(case, H, p), 1.0, control='sampled', sample_rate=rate,
                      output_rate=1000.0)
    assert_finite(result)
    assert result.contact_intervals
    assert result.V[-1] < result.V[0]


# -- beyond the range: bounded work and a clear error (regressions) ---------------------------

BEYOND = [
    # (plant changes, initial-state changes, words of the error)
    ({'m1': 1e-300}, {}, ('free flight', 'steps')),      # hung: 1e148 free-flight steps a tick
    ({'c2': 1e12}, {}, ('free flight', 'steps')),
    ({'k1': 1e300}, {}, ('free flight', 'steps')),
    ({'m2': 5e-324}, {}, ('free flight', 'steps')),      # was a LinAlgError from expm
    ({'H': 1e50}, {}, ('contact step',)),                # hung: 1e5 steps a tick, then NaN
    ({'p': 1e300}, {}, ('contact step',)),
    ({}, {'x1': 1e300}, ('contact step',)),              # hung in the contact loop
    ({}, {'v1': 1e300}, ('finite depth',)),              # hung in the boundary layer
    ({}, {'x2': 1e300}, ('finite depth',)),              # slow, then the same
    ({}, {'x2': -1e300}, ('contact step',)),
]


@pytest.mark.parametrize('plant_changes, initial_changes, words', BEYOND)
def test_values_beyond_the_range_fail_clearly_and_keep_the_state(
        plant_changes, initial_changes, words, hang_guard):
    base = preset(3)
    initial = base.initial.replace(**initial_changes)
    plant = Plant(base.plant.replace(**plant_changes), initial, 1000.0)
    with pytest.raises(IntegrationError) as raised:
        for _ in range(2000):
            before = (plant.state, plant.tick)
            plant.step(1.0)
    message = str(raised.value)
    for word in words:
        assert word in message, message
    assert isinstance(raised.value, ValueError)
    # The failed tick changed nothing: the caller still holds the last good state.
    assert (plant.state, plant.tick) == before


def test_the_step_budget_of_one_call_is_kept(hang_guard):
    # A stiff contact with a huge loss term: legitimate, but thousands of steps per 0.1 ms.
    constants = sampled_constants(preset(5).plant.replace(H=1e15, p=1e6), 4.5)
    x0 = (0.0, 0.5, 0.0, 0.0)
    unbounded = Integrator()
    whole, _ = unbounded.advance(x0, False, 0.0, 1e-4, constants)
    assert all(math.isfinite(value) for value in whole)
    assert unbounded.stats.contact_steps > 1000
    integrator = Integrator(max_steps=1000)
    with pytest.raises(IntegrationError, match='more than 1000 steps'):
        integrator.advance(x0, False, 0.0, 1e-4, constants)
    assert integrator.stats.contact_steps + integrator.stats.rejected_steps <= 1001


def test_simulate_reports_an_unintegrable_plant_in_one_line(tmp_path, capsys, hang_guard):
    text = preset(3).to_yaml().replace('H: 10000.0', 'H: 1.0e+50')
    assert 'H: 1.0e+50' in text
    path = tmp_path / 'stiff.yaml'
    path.write_text(text)
    code = main(['simulate', '--params-file', str(path), '--duration', '1'])
    _, err = capsys.readouterr()
    assert code == 2
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith('impact-sim simulate: error: '), err
    assert 'contact step' in lines[0]
