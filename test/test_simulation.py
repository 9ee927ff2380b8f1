"""Closed-loop simulations: the paper's cases, the Lyapunov derivative, sampled control."""

import contextlib
import math

from hypothesis import example, given, HealthCheck, settings, strategies as st
from impact_sim_ros.analysis.decrease import check_decrease
from impact_sim_ros.errors import IntegrationError, ParameterError
from impact_sim_ros.model.control import control_force
from impact_sim_ros.model.lyapunov import dissipation, equilibrium
from impact_sim_ros.model.params import ControllerGains, InitialState, PlantParams
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.model.scenario import preset, Scenario
from impact_sim_ros.model.simulation import output_grid, simulate
import numpy as np
from physics_helpers import assert_decreases_but_for_returns
import pytest
from scipy.integrate import solve_ivp
from tick_loop import python_loop


@pytest.fixture(scope='module')
def paper_cases():
    return {case: simulate(preset(case), 20.0, output_rate=200.0) for case in (1, 2, 3, 4, 5)}


def test_case1_conserves_V(paper_cases):
    result = paper_cases[1]
    drift = np.max(np.abs(result.V / result.V[0] - 1.0))
    assert drift <= 1e-9
    assert len(result.contact_intervals) >= 20  # periodic impacts, none lost


def test_case2_decays_by_collisions_alone(paper_cases):
    result = paper_cases[2]
    ratio = result.V[-1] / result.V[0]
    assert 0.05 < ratio < 0.2  # MODEL.md: near 0.1 V(0) after 20 s
    # No damping: V changes only while in contact.
    free = ~result.contact[:-1] & ~result.contact[1:]
    steps = np.diff(result.V)
    np.testing.assert_allclose(steps[free], 0.0, atol=1e-9 * result.V[0])
    assert check_decrease(result.t, result.V, contact=result.contact,
                          u=result.x1 - result.x2).verdict == 'decrease'


def test_cases_3_and_4_converge_and_larger_p_decays_faster(paper_cases):
    ratio3 = paper_cases[3].V[-1] / paper_cases[3].V[0]
    ratio4 = paper_cases[4].V[-1] / paper_cases[4].V[0]
    assert ratio3 < 1e-4 and ratio4 < 1e-4
    assert ratio4 < ratio3
    # Both still bounce near t = 19 s (MODEL.md).
    for case in (3, 4):
        assert any(i.end > 18.5 and not i.ongoing for i in paper_cases[case].contact_intervals)


def test_case5_reaches_permanent_contact_soon(paper_cases):
    since = paper_cases[5].permanent_contact_since
    assert since is not None and since < 2.0
    assert paper_cases[3].permanent_contact_since is None
    # The contact force settles at the equilibrium's.
    result = paper_cases[5]
    eq = equilibrium(result.scenario.plant, result.scenario.gains)
    np.testing.assert_allclose(result.fw[-1], eq.fw, rtol=1e-2)  # V(end) ~ 1e-4 V(0)


@pytest.mark.parametrize('case', [1, 2, 3, 4, 5])
def test_V_never_increases(paper_cases, case):
    result = paper_cases[case]
    check = check_decrease(result.t, result.V, contact=result.contact, u=result.x1 - result.x2)
    assert check.verdict == 'decrease', check.violations[:3]


@pytest.mark.parametrize('xd, Kf', [(0.0, 0.5), (0.3, 0.5), (0.0, 0.0)])
def test_V_derivative_equals_the_dissipation_terms(xd, Kf):
    scenario = preset(3)
    scenario = Scenario(scenario.plant, scenario.gains.replace(xd=xd, Kf=Kf), scenario.initial)
    rate = 20000.0
    result = simulate(scenario, 1.5, output_rate=rate)
    dt = 1.0 / rate
    # Fourth-order central differences away from the contact boundaries, where V is smooth.
    V = result.V
    dV = (V[:-4] - 8.0 * V[1:-3] + 8.0 * V[3:-1] - V[4:]) / (12.0 * dt)
    centre = slice(2, -2)
    u = result.x1 - result.x2
    du = result.v1 - result.v2
    terms = dissipation(result.v1, result.v2, u, du, result.fw, result.contact,
                        scenario.plant, scenario.gains)
    predicted = -terms.total[centre]
    window = np.ones(len(V), dtype=bool)
    for interval in result.contact_intervals:
        window &= np.abs(result.t - interval.start) > 5e-3
        window &= np.abs(result.t - interval.end) > 5e-3
    window = window[centre]
    assert window.sum() > 0.8 * len(window)
    scale = np.max(np.abs(predicted))
    np.testing.assert_allclose(dV[window], predicted[window], atol=1e-6 * scale)
    # The contact loss term is exercised.
    assert np.max(terms.contact_loss) > 0.02 * scale


def scipy_reference(scenario, duration):
    """Compute an independent tight solution: solve_ivp DOP853 with terminal contact events."""
    P, G = scenario.plant, scenario.gains

    def rhs(t, y, contact):
        x1, v1, x2, v2 = y
        fw = P.H * max(x1 - x2, 0.0) ** 1.5 * (1.0 + P.p * (v1 - v2)) if contact else 0.0
        f = -G.Kp * (x1 - G.xd) - G.Kv * v1 - G.Kf * fw * v1
        return [v1, (-P.k1 * x1 - P.c1 * v1 + f - fw) / P.m1, v2,
                (-P.k2 * x2 - P.c2 * v2 + fw) / P.m2]

    def boundary(t, y, contact):
        return min(y[0] - y[2], y[1] - y[3] + 1.0 / P.p) if P.p > 0 else y[0] - y[2]

    boundary.terminal = True
    t, y, contact = 0.0, np.array(scenario.initial.as_tuple()), False
    while t < duration:
        boundary.direction = -1.0 if contact else 1.0
        solution = solve_ivp(rhs, (t, duration), y, method='DOP853', rtol=1e-13, atol=1e-16,
                             events=boundary, args=(contact,))
        if solution.status == 1:
            t, y = solution.t_events[0][0], solution.y_events[0][0]
            contact = not contact
        else:
            t, y = duration, solution.y[:, -1]
    return y


@pytest.mark.parametrize('case', [3, 5])
def test_agrees_with_an_independent_tight_solution(case):
    duration = 4.0
    ours = simulate(preset(case), duration, output_rate=None)
    np.testing.assert_allclose(ours.final_state, scipy_reference(preset(case), duration),
                               rtol=0.0, atol=1e-9)


def test_sampled_control_converges_to_continuous_at_first_order():
    scenario = preset(3)
    duration = 1.0  # the first impact and rebound
    continuous = np.array(simulate(scenario, duration, output_rate=None).final_state)
    errors = []
    for rate in (250.0, 1000.0, 4000.0):
        sampled = simulate(scenario, duration, control='sampled', sample_rate=rate,
                           output_rate=None)
        errors.append(np.max(np.abs(np.array(sampled.final_state) - continuous)))
    for coarse, fine in zip(errors, errors[1:]):
        assert 2.5 < coarse / fine < 6.0  # zero-order hold: error ~ 1 / rate


def test_sampled_simulation_is_bit_for_bit_repeatable():
    first = simulate(preset(5), 2.0, control='sampled', sample_rate=1000.0)
    second = simulate(preset(5), 2.0, control='sampled', sample_rate=1000.0)
    for name in ('t', 'x1', 'v1', 'x2', 'v2', 'fw', 'f', 'V'):
        assert np.array_equal(getattr(first, name), getattr(second, name)), name


def test_sampled_force_is_the_law_at_each_tick():
    result = simulate(preset(3), 0.5, control='sampled', sample_rate=100.0, output_rate=100.0)
    gains = result.scenario.gains
    expected = -gains.Kp * (result.x1 - gains.xd) - gains.Kv * result.v1
    np.testing.assert_allclose(result.f, expected - gains.Kf * result.fw * result.v1)


def test_result_arrays_and_grid():
    result = simulate(preset(3), 0.5, output_rate=1000.0)
    assert len(result.t) == 501
    np.testing.assert_allclose(result.t, np.arange(501) / 1000.0, rtol=0, atol=1e-15)
    for name in ('x1', 'v1', 'x2', 'v2', 'fw', 'f', 'V', 'contact'):
        assert getattr(result, name).shape == result.t.shape
    assert result.contact.dtype == bool
    np.testing.assert_array_equal(output_grid(0.0025, 1000.0), [0.0, 0.001, 0.002, 0.0025])


def test_contact_intervals_agree_with_the_flags():
    result = simulate(preset(4), 5.0, output_rate=5000.0)
    for interval in result.contact_intervals:
        inside = (result.t > interval.start + 1e-9) & (result.t < interval.end - 1e-9)
        assert result.contact[inside].all()
    outside = np.ones(len(result.t), dtype=bool)
    for interval in result.contact_intervals:
        outside &= (result.t < interval.start - 1e-9) | (result.t > interval.end + 1e-9)
    assert not result.contact[outside].any()


@pytest.mark.parametrize('kwargs, field', [
    ({'duration': 0.0}, 'duration'), ({'duration': math.inf}, 'duration'),
    ({'control': 'fast'}, 'control'), ({'sample_rate': -1.0}, 'sample_rate'),
    ({'output_rate': 0.0}, 'output_rate'), ({'duration': '1'}, 'duration'),
])
def test_invalid_arguments(kwargs, field):
    with pytest.raises(ValueError, match=field):
        simulate(preset(3), **kwargs)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    m1=st.floats(0.2, 5.0), m2=st.floats(0.5, 20.0), k1=st.floats(0.0, 50.0),
    k2=st.floats(0.0, 1000.0), c1=st.floats(0.0, 2.0), c2=st.floats(0.0, 2.0),
    H=st.floats(1e3, 1e6), p=st.floats(0.0, 5.0), Kp=st.floats(0.5, 40.0),
    Kv=st.floats(0.0, 5.0), Kf=st.floats(0.0, 2.0), xd=st.floats(-0.05, 0.3),
    x1_0=st.floats(-0.2, -0.01), v1_0=st.floats(-0.5, 1.0),
)
# Found by hypothesis on a clean-clone CI run: a return into contact inside the wall at
# t = 0.34 s, where V rises by 5.1e-6 J (the Hertz term's jump).
@example(m1=0.3125, m2=1.0, k1=18.0, k2=55.0, c1=0.0, c2=0.0, H=1000.0, p=5.0, Kp=0.5, Kv=0.0,
         Kf=2.0, xd=0.25, x1_0=-0.1875, v1_0=0.0)
def test_V_never_increases_for_random_valid_parameters(m1, m2, k1, k2, c1, c2, H, p, Kp, Kv,
                                                       Kf, xd, x1_0, v1_0):
    scenario = Scenario(PlantParams(m1=m1, k1=k1, c1=c1, m2=m2, k2=k2, c2=c2, H=H, p=p),
                        ControllerGains(Kp=Kp, Kv=Kv, Kf=Kf, xd=xd),
                        InitialState(x1=x1_0, v1=v1_0, x2=0.0, v2=0.0))
    result = simulate(scenario, 2.0, output_rate=500.0)
    assert np.all(np.isfinite(result.V))
    check = check_decrease(result.t, result.V, rtol=1e-8, contact=result.contact,
                           u=result.x1 - result.x2)
    # The one rise the model has: a return into contact inside the wall.
    assert_decreases_but_for_returns(result, check)


def test_unstable_gains_simulate_without_a_lyapunov_function():
    scenario = preset(3)
    scenario = Scenario(scenario.plant, scenario.gains.replace(Kp=-20.0), scenario.initial)
    result = simulate(scenario, 1.0, output_rate=100.0)
    assert np.all(np.isnan(result.V))
    assert np.all(np.isfinite(result.x1))


def test_contact_that_ends_and_is_pushed_back_within_one_free_interval():
    # Found by hypothesis: the bodies part at u = 0 and the push brings them back together
    # within one free-flight interval; the re-entry was once found at the parting point
    # itself, and the loop switched modes without moving time on.
    scenario = Scenario(
        PlantParams(m1=1.5, k1=37.94583354712147, c1=0.0197250569845379, m2=11.270221148252855,
                    k2=892.0990028684192, c2=0.782890022847649, H=770593.2327776521,
                    p=4.616894550277731),
        ControllerGains(Kp=31.202617734963628, Kv=0.0, Kf=0.1730750212157788,
                        xd=0.14353008471915518),
        InitialState(x1=-0.08135742825493017, v1=0.561378032391441, x2=0.0, v2=0.0))
    result = simulate(scenario, 2.0, output_rate=500.0)
    assert result.t[-1] == 2.0
    check = check_decrease(result.t, result.V, rtol=1e-8, contact=result.contact,
                           u=result.x1 - result.x2)
    assert check.verdict == 'decrease'


@pytest.mark.parametrize('case', [1, 3, 5])
def test_sampled_output_at_the_loop_rate_is_the_plant_tick_bit_for_bit(case):
    """What a lockstep ROS run publishes: Plant.step's end states, not the dense output."""
    scenario = preset(case)
    result = simulate(scenario, 0.5, control='sampled', sample_rate=1000.0, output_rate=1000.0)
    plant = Plant(scenario.plant, scenario.initial, 1000.0)
    states = [plant.state]
    for _ in range(500):
        plant.step(control_force(plant.state[0], plant.state[1], plant.fw, scenario.gains))
        states.append(plant.state)
    np.testing.assert_array_equal(np.column_stack([result.x1, result.v1, result.x2, result.v2]),
                                  np.array(states))


def _delayed_loop(scenario, duration, rate, delay):
    """Run the loop of MODEL.md, "The digital loop", by hand: f_k = law(x(t_k-d)), 0 for k < d."""
    plant = Plant(scenario.plant, scenario.initial, rate)
    states, laws, held = [plant.state], [], []
    for k in range(int(round(duration * rate))):
        laws.append(control_force(plant.state[0], plant.state[1], plant.fw, scenario.gains))
        held.append(laws[k - delay] if k >= delay else 0.0)
        plant.step(held[k])
        states.append(plant.state)
    return np.array(states), np.array(laws), np.array(held)


@pytest.mark.parametrize('case, rate, delay', [
    (3, 1000.0, 0), (5, 200.0, 0), (3, 1000.0, 1), (3, 1000.0, 7), (5, 200.0, 3), (2, 500.0, 40),
])
def test_sampled_delay_is_the_hand_written_delayed_loop_state_by_state(case, rate, delay):
    scenario = preset(case)
    result = simulate(scenario, 0.6, control='sampled', sample_rate=rate, output_rate=rate,
                      delay=delay)
    states, laws, held = _delayed_loop(scenario, 0.6, rate, delay)
    simulated = np.column_stack([result.x1, result.v1, result.x2, result.v2])
    np.testing.assert_allclose(simulated, states, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(result.f[:-1], held, rtol=0.0, atol=1e-12)
    assert result.delay == delay and len(result.contact_intervals) >= 1
    if delay == 0:
        # Lockstep is the loop it always was, to the bit.
        np.testing.assert_array_equal(simulated, states)
        np.testing.assert_array_equal(result.f[:-1], held)
        assert result.law is None
    else:
        np.testing.assert_allclose(result.law[:-1], laws, rtol=0.0, atol=1e-12)
        np.testing.assert_array_equal(result.f[:delay], 0.0)
        assert not np.allclose(simulated, _delayed_loop(scenario, 0.6, rate, 0)[0])


def test_delay_zero_is_todays_sampled_simulation_bit_for_bit():
    before = simulate(preset(4), 2.0, control='sampled', sample_rate=500.0, output_rate=1000.0)
    after = simulate(preset(4), 2.0, control='sampled', sample_rate=500.0, output_rate=1000.0,
                     delay=0)
    for name in ('t', 'x1', 'v1', 'x2', 'v2', 'fw', 'f', 'V', 'contact'):
        assert np.array_equal(getattr(before, name), getattr(after, name)), name
    assert before.contact_intervals == after.contact_intervals


@pytest.mark.parametrize('delay, low, high', [
    (0, 2e-3, 4e-3), (1, 2e-3, 4e-3), (5, 2e-3, 4e-3), (100, 1e-2, 3e-2), (1000, 1.0, math.inf),
])
def test_model_md_digital_loop_figures(delay, low, high):
    # MODEL.md, "The digital loop": case 3 at 1 kHz for 10 s gives V(10)/V(0) of about 3e-3
    # for d = 0-5, about 2e-2 for d = 100, and diverges for d of about 1,000.
    result = simulate(preset(3), 10.0, control='sampled', sample_rate=1000.0, delay=delay)
    assert low <= result.V[-1] / result.V[0] <= high


@pytest.mark.parametrize('kwargs, message', [
    ({'delay': -1}, r'delay = -1 must be a whole number of ticks >= 0'),
    ({'delay': 1.5}, r'delay = 1.5 must be a whole number'),
    ({'delay': True}, r'delay = True must be a whole number'),
    ({'delay': 2, 'control': 'continuous'}, r'delay = 2 needs sampled control'),
])
def test_invalid_delay(kwargs, message):
    with pytest.raises(ValueError, match=message):
        simulate(preset(3), 0.1, **{'control': 'sampled', **kwargs})


def _assert_bits(compiled, reference, name):
    compiled, reference = np.asarray(compiled), np.asarray(reference)
    np.testing.assert_array_equal(compiled, reference, err_msg=name)
    if compiled.dtype == float:
        # assert_array_equal takes -0.0 for 0.0 and NaN for NaN: the bits themselves.
        np.testing.assert_array_equal(compiled.view(np.int64), reference.view(np.int64),
                                      err_msg=name)


def _event_rows(result):
    return np.array([(event.t, event.entering, *event.state) for event in result.events])


def assert_same_simulation(compiled, reference):
    """Check two simulations for the same bits in every array, event and counter."""
    for name in ('t', 'x1', 'v1', 'x2', 'v2', 'fw', 'f', 'V', 'contact'):
        _assert_bits(getattr(compiled, name), getattr(reference, name), name)
    assert (compiled.law is None) == (reference.law is None)
    if reference.law is not None:
        _assert_bits(compiled.law, reference.law, 'law')
    _assert_bits(_event_rows(compiled), _event_rows(reference), 'events')
    assert [event.cause for event in compiled.events] == [
        event.cause for event in reference.events]
    assert compiled.stats == reference.stats
    assert compiled.contact_intervals == reference.contact_intervals


def _both_loops(scenario, duration, **kwargs):
    compiled = simulate(scenario, duration, control='sampled', **kwargs)
    with python_loop():
        reference = simulate(scenario, duration, control='sampled', **kwargs)
    return compiled, reference


@pytest.mark.parametrize('delay', [0, 1, 7])
@pytest.mark.parametrize('rate', [1000.0, 333.0])  # 0.9 s at 333 Hz: the last tick is cut
@pytest.mark.parametrize('case', [1, 2, 3, 4, 5])
def test_the_compiled_loop_is_the_python_tick_loop_bit_for_bit(case, rate, delay):
    # The tick states themselves (a sweep's points), the dense output and the step ends.
    for output_rate in (rate, 250.0, None):
        compiled, reference = _both_loops(preset(case), 0.9, sample_rate=rate,
                                          output_rate=output_rate, delay=delay)
        assert compiled.events and compiled.stats.events == len(compiled.events)
        assert_same_simulation(compiled, reference)


@pytest.mark.parametrize('delay', [0, 3])
def test_the_compiled_loop_is_the_python_tick_loop_for_a_stiff_wall_and_set_point(delay):
    base = preset(5)
    scenario = Scenario(base.plant.replace(H=1e8, p=0.5), base.gains.replace(Kf=0.7),
                        base.initial)
    compiled, reference = _both_loops(scenario, 2.0, sample_rate=2000.0, output_rate=2000.0,
                                      delay=delay)
    assert compiled.stats.contact_steps > 500
    assert_same_simulation(compiled, reference)


@pytest.mark.parametrize('plant_changes, gains_changes, error, words', [
    ({}, {'Kp': -1e4}, ParameterError, 'force = np.float64(-inf) must be finite'),  # diverges
    ({'H': 1e50}, {}, IntegrationError, 'the contact step fell to'),
])
@pytest.mark.parametrize('delay', [0, 7])
def test_a_failing_point_fails_as_in_the_python_tick_loop(plant_changes, gains_changes, error,
                                                          words, delay):
    base = preset(3)
    scenario = Scenario(base.plant.replace(**plant_changes), base.gains.replace(**gains_changes),
                        base.initial)
    messages = []
    for loop in (contextlib.nullcontext, python_loop):
        with loop(), pytest.raises(error) as raised:
            simulate(scenario, 20.0, control='sampled', sample_rate=1000.0, delay=delay)
        messages.append((type(raised.value), str(raised.value)))
    assert messages[0] == messages[1]
    assert words in messages[0][1]


def test_a_failed_run_keeps_the_plants_state_and_tick():
    scenario = preset(3)
    plant = Plant(scenario.plant, scenario.initial, 1000.0)
    plant.run(scenario.gains, 100)
    before = (plant.state, plant.contact, plant.tick)
    with pytest.raises(ParameterError, match='force'):
        plant.run(scenario.gains.replace(Kp=-1e4), 20000)
    assert (plant.state, plant.contact, plant.tick) == before
    # It goes on from there as a fresh plant at that state does.
    fresh = Plant(scenario.plant, scenario.initial, 1000.0)
    fresh.state, fresh.contact, fresh.tick = before
    assert plant.run(scenario.gains, 10)[0].tolist() == fresh.run(scenario.gains, 10)[0].tolist()
    assert plant.state == fresh.state
