"""Tests of the Lyapunov function, its derivative and the decrease check."""

import math

from hypothesis import assume, given, settings
from hypothesis import strategies as st
from impact_sim_ros.analysis.decrease import check_decrease
from impact_sim_ros.model.dynamics import contact_force, contact_state
from impact_sim_ros.model.lyapunov import dissipation, Equilibrium, equilibrium, lyapunov
from impact_sim_ros.model.params import ControllerGains, PlantParams
import numpy as np
import pytest
from scipy.integrate import solve_ivp

EPS = float(np.finfo(float).eps)
# Table 1, case 3 (case 5 is the same with xd = 0.3).
CASE3 = PlantParams(m1=1.0, k1=10.0, c1=0.2, m2=10.0, k2=300.0, c2=0.5, H=1e4, p=0.1)
SETPOINTS = [0.0, 0.3, -0.2, 1.0, 1e-6]


def gains_for(xd, Kf=0.5, Kp=15.0, Kv=3.0):
    return ControllerGains(Kp=Kp, Kv=Kv, Kf=Kf, xd=xd)


def random_states(seed, n=2000, speed=1.0):
    rng = np.random.default_rng(seed)
    x1 = rng.uniform(-0.1, 0.1, n)
    x2 = rng.uniform(-0.05, 0.05, n)
    v1 = rng.uniform(-speed, speed, n)
    v2 = rng.uniform(-speed, speed, n)
    return x1, v1, x2, v2


def energy(x1, v1, x2, v2, contact, plant, gains):
    """Mechanical energy incl. the controller's virtual spring, summed naively."""
    u = np.maximum(x1 - x2, 0.0)
    return (0.5 * plant.k1 * x1 ** 2 + 0.5 * gains.Kp * (x1 - gains.xd) ** 2
            + 0.5 * plant.m1 * v1 ** 2 + 0.5 * plant.k2 * x2 ** 2 + 0.5 * plant.m2 * v2 ** 2
            + np.where(contact, 0.4 * plant.H * u ** 2.5, 0.0))


@pytest.mark.parametrize('plant', [CASE3, CASE3.replace(p=0.0), CASE3.replace(k2=0.0)])
@pytest.mark.parametrize('Kf', [0.0, 0.5])
def test_reduces_to_the_paper_for_zero_setpoint(plant, Kf):
    gains = gains_for(0.0, Kf=Kf)
    # Speeds up to 30 m/s reach u' < -1/p, so velocity-ended contacts are in the sample.
    x1, v1, x2, v2 = random_states(1, speed=30.0)
    contact = contact_state(x1, v1, x2, v2, plant.p)
    u = x1 - x2
    assert np.any(contact) and np.any(~contact & (u > 0)) == (plant.p > 0)
    paper = ((plant.k1 + gains.Kp) * x1 ** 2 + plant.m1 * v1 ** 2 + plant.k2 * x2 ** 2
             + plant.m2 * v2 ** 2 + 0.8 * plant.H * np.where(contact, u, 0.0) ** 2.5)
    np.testing.assert_allclose(lyapunov(x1, v1, x2, v2, contact, plant, gains), paper,
                               rtol=4 * EPS, atol=0.0)


@pytest.mark.parametrize('xd', SETPOINTS)
def test_is_twice_the_energy_above_the_rest_state(xd):
    gains = gains_for(xd)
    rest = equilibrium(CASE3, gains)
    x1, v1, x2, v2 = random_states(2, speed=30.0)
    contact = contact_state(x1, v1, x2, v2, CASE3.p)
    reference = 2.0 * (energy(x1, v1, x2, v2, contact, CASE3, gains)
                       - energy(rest.x1, 0.0, rest.x2, 0.0, rest.contact, CASE3, gains))
    # The naive energy difference cancels; its rounding is ~eps times the energies involved.
    scale = 1.0 + energy(x1, v1, x2, v2, contact, CASE3, gains)
    np.testing.assert_allclose(lyapunov(x1, v1, x2, v2, contact, CASE3, gains, rest),
                               reference, rtol=0.0, atol=1e-13 * scale.max())


@pytest.mark.parametrize('xd', [0.3, 1.0, 1e-6, 1e-12, 50.0])
@pytest.mark.parametrize('hertz, k2', [(1e4, 300.0), (1e9, 300.0), (10.0, 1e6), (1e4, 1e-3)])
def test_equilibrium_satisfies_its_equations(xd, hertz, k2):
    plant = CASE3.replace(H=hertz, k2=k2)
    gains = gains_for(xd)
    rest = equilibrium(plant, gains)
    push = gains.Kp * xd
    assert rest.contact and rest.u > 0.0
    assert abs((plant.k1 + gains.Kp) * rest.x1 + rest.fw - push) <= 1e-12 * push
    assert abs(k2 * rest.x2 - rest.fw) <= 1e-12 * rest.fw
    assert rest.u == rest.x1 - rest.x2
    # x1* and x2* are each rounded to a relative eps; when u* << x1* (a stiff contact or a soft
    # wall) their difference cannot carry u* better than eps max|x| / u* relative, and
    # u^(3/2) amplifies that by 1.5. No pair of doubles does better.
    representable = 1.5 * 2.0 * EPS * max(abs(rest.x1), abs(rest.x2)) / rest.u
    assert abs(rest.fw - hertz * (rest.x1 - rest.x2) ** 1.5) <= (
        (1e-12 + representable) * rest.fw)
    if representable < 1e-13:
        assert abs(rest.fw - hertz * (rest.x1 - rest.x2) ** 1.5) <= 1e-12 * rest.fw


@pytest.mark.parametrize('xd, Kp', [(0.0, 15.0), (-0.2, 15.0), (0.3, 0.0), (0.3, -5.0)])
def test_equilibrium_without_contact(xd, Kp):
    gains = gains_for(xd, Kp=Kp)
    rest = equilibrium(CASE3, gains)
    assert not rest.contact
    assert rest == Equilibrium(x1=Kp * xd / (CASE3.k1 + Kp), x2=0.0, fw=0.0,
                               u=Kp * xd / (CASE3.k1 + Kp))
    assert rest.u <= 0.0


def test_negative_gain_and_setpoint_press_into_the_wall():
    rest = equilibrium(CASE3, gains_for(-0.3, Kp=-5.0))
    assert rest.contact and rest.x1 > rest.x2


def test_wall_without_spring_holds_no_force():
    plant = CASE3.replace(k2=0.0)
    rest = equilibrium(plant, gains_for(0.3))
    np.testing.assert_allclose(rest.x1, 15.0 * 0.3 / 25.0, rtol=EPS)
    assert (rest.fw, rest.u, rest.x2) == (0.0, 0.0, rest.x1)
    # With x2* = 0 instead, V would be negative here (x1 = x1*, u = 0).
    assert lyapunov(rest.x1, 0.0, rest.x1, 0.0, True, plant, gains_for(0.3)) == 0.0
    x1, v1, x2, v2 = random_states(3, speed=30.0)
    contact = contact_state(x1 + rest.x1, v1, x2 + rest.x1, v2, plant.p)
    values = lyapunov(x1 + rest.x1, v1, x2 + rest.x1, v2, contact, plant, gains_for(0.3))
    assert np.all(values >= 0.0)
    assert equilibrium(plant, gains_for(-0.3)).x2 == 0.0


@pytest.mark.parametrize('Kp', [-10.0, -12.0])
def test_condition_13_is_required(Kp):
    gains = gains_for(0.0, Kp=Kp)
    with pytest.raises(ValueError, match=r'k1 \+ Kp = .* must be > 0 \(condition \(13\)\)'):
        equilibrium(CASE3, gains)
    with pytest.raises(ValueError, match=r'condition \(13\)'):
        lyapunov(0.0, 0.0, 0.0, 0.0, False, CASE3, gains)


@pytest.mark.parametrize('xd', SETPOINTS)
def test_vanishes_at_the_rest_state(xd):
    gains = gains_for(xd)
    rest = equilibrium(CASE3, gains)
    contact = contact_state(rest.x1, 0.0, rest.x2, 0.0, CASE3.p)
    assert contact == (rest.u >= 0.0)
    value = lyapunov(rest.x1, 0.0, rest.x2, 0.0, contact, CASE3, gains)
    assert isinstance(value, float)
    assert value == 0.0


def _offset(limit):
    magnitude = st.floats(1e-6, limit)
    return st.one_of(st.just(0.0), magnitude, magnitude.map(lambda x: -x))


@settings(max_examples=300, deadline=None)
@given(dx1=_offset(0.5), dv1=_offset(20.0), dx2=_offset(0.5), dv2=_offset(20.0),
       xd=st.sampled_from(SETPOINTS), p=st.sampled_from([0.0, 0.1, 1.0]))
def test_positive_away_from_the_rest_state(dx1, dv1, dx2, dv2, xd, p):
    assume(any(value != 0.0 for value in (dx1, dv1, dx2, dv2)))
    plant = CASE3.replace(p=p)
    gains = gains_for(xd)
    rest = equilibrium(plant, gains)
    x1, x2 = rest.x1 + dx1, rest.x2 + dx2
    contact = contact_state(x1, dv1, x2, dv2, p)
    assert lyapunov(x1, dv1, x2, dv2, contact, plant, gains, rest) > 0.0


def test_hertz_term_counts_only_in_contact():
    gains = gains_for(0.3)
    rest = equilibrium(CASE3, gains)
    x1, x2 = rest.x1 + 0.01, rest.x2
    pressed = lyapunov(x1, 0.0, x2, 0.0, True, CASE3, gains)
    released = lyapunov(x1, 0.0, x2, 0.0, False, CASE3, gains)
    # The Appendix-2 jump: exactly 2 Phi(u) = (4/5) H u^(5/2).
    np.testing.assert_allclose(pressed - released, 0.8 * CASE3.H * (x1 - x2) ** 2.5,
                               rtol=1e-12)
    # At u < 0 the flag is irrelevant.
    assert (lyapunov(-0.05, 1.0, 0.0, 0.0, True, CASE3, gains)
            == lyapunov(-0.05, 1.0, 0.0, 0.0, False, CASE3, gains))


def closed_loop(plant, gains):
    """Right-hand side of (1)-(3) for a state that stays in one contact phase."""

    def rhs(_, y):
        x1, v1, x2, v2 = y
        u, du = x1 - x2, v1 - v2
        touching = u >= 0.0 and 1.0 + plant.p * du >= 0.0
        fw = plant.H * u ** 1.5 * (1.0 + plant.p * du) if touching else 0.0
        f = -gains.Kp * (x1 - gains.xd) - gains.Kv * v1 - gains.Kf * fw * v1
        return [v1, (-plant.k1 * x1 - plant.c1 * v1 + f - fw) / plant.m1,
                v2, (-plant.k2 * x2 - plant.c2 * v2 + fw) / plant.m2]
    return rhs


def contact_phase(plant, gains, t_end=1.0):
    """Integrate from just inside contact (u = 1e-6, u' = 0.3) until contact ends."""

    def separated(_, y):
        return y[0] - y[2]

    def released(_, y):
        return 1.0 + plant.p * (y[1] - y[3])

    for event in (separated, released):
        event.terminal = True
        event.direction = -1.0
    solution = solve_ivp(closed_loop(plant, gains), (0.0, t_end), [1e-6, 0.3, 0.0, 0.0],
                         method='DOP853', rtol=1e-12, atol=1e-14, dense_output=True,
                         events=(separated, released))
    assert solution.success
    return solution


def lyapunov_along(solution, times, plant, gains):
    x1, v1, x2, v2 = solution.sol(times)
    contact = contact_state(x1, v1, x2, v2, plant.p)
    assert np.all(contact), 'a sample left the contact phase'
    return lyapunov(x1, v1, x2, v2, contact, plant, gains)


@pytest.mark.parametrize('xd', [0.0, 0.3])
def test_rate_equals_minus_dissipation(xd):
    gains = gains_for(xd)
    solution = contact_phase(CASE3, gains)
    duration = solution.t[-1]
    times = np.linspace(0.1 * duration, 0.9 * duration, 17)
    h = 1e-3 * duration
    # Fourth-order central difference: truncation ~h^4 and rounding ~eps V / h are both below
    # the ~4e-10 relative floor set by the derivative of the dense output; 1e-8 leaves margin.
    samples = [lyapunov_along(solution, times + k * h, CASE3, gains) for k in (-2, -1, 1, 2)]
    rate = (samples[0] - 8.0 * samples[1] + 8.0 * samples[2] - samples[3]) / (12.0 * h)
    x1, v1, x2, v2 = solution.sol(times)
    fw = contact_force(x1, v1, x2, v2, CASE3)
    loss = dissipation(v1, v2, x1 - x2, v1 - v2, fw, np.ones_like(x1, dtype=bool), CASE3,
                       gains)
    assert np.all(loss.contact_loss > 0.0) and np.all(loss.impact_control > 0.0)
    scale = np.max(np.abs(loss.total))
    np.testing.assert_allclose(rate, -loss.total, rtol=0.0, atol=1e-8 * scale)
    # The same trajectory passes the decrease check, sampled densely.
    # The end point is the located exit, where u may round to just below 0.
    dense = np.linspace(0.0, duration, 2001)[:-1]
    check = check_decrease(dense, lyapunov_along(solution, dense, CASE3, gains))
    assert check.verdict == 'decrease' and check.max_increase[1] < 0.0


def test_dissipation_terms():
    plant = CASE3
    gains = gains_for(0.0, Kf=0.5)
    loss = dissipation([0.5, 0.5], [0.2, 0.2], [0.01, 0.01], [-0.3, -0.3], [7.0, 0.0],
                       [True, False], plant, gains)
    np.testing.assert_allclose(loss.damping_manipulator, 2 * 3.2 * 0.25)
    np.testing.assert_allclose(loss.damping_wall, 2 * 0.5 * 0.04)
    np.testing.assert_allclose(loss.contact_loss, [2 * 0.1 * 1e4 * 1e-3 * 0.09, 0.0])
    np.testing.assert_allclose(loss.impact_control, [2 * 0.5 * 7.0 * 0.25, 0.0])
    np.testing.assert_allclose(loss.total, loss.damping_manipulator + loss.damping_wall
                               + loss.contact_loss + loss.impact_control)


@pytest.mark.parametrize('u, du, p, expected', [
    (0.0, -5.0, 0.0, True), (-1e-12, 1.0, 0.0, False), (1e-3, -1e6, 0.0, True),
    (1e-3, -2.0, 0.5, True), (1e-3, -2.0000001, 0.5, False), (0.0, 0.0, 0.5, True),
    (-1e-12, 0.0, 0.5, False),
])
def test_contact_state(u, du, p, expected):
    assert contact_state(u, du, 0.0, 0.0, p) is expected
    shifted = contact_state(np.array([u + 0.5]), np.array([du + 1.0]), 0.5, 1.0, p)
    assert shifted.dtype == bool and shifted.shape == (1,)


def test_contact_force():
    plant = CASE3.replace(p=0.5)
    x1 = np.array([-1e-3, 1e-3, 1e-3, 1e-3])
    v1 = np.array([0.0, 0.4, -2.0, -3.0])
    expected = [0.0, 1e4 * 1e-3 ** 1.5 * 1.2, 0.0, 0.0]
    np.testing.assert_allclose(contact_force(x1, v1, 0.0, 0.0, plant), expected, rtol=1e-15)
    with pytest.raises(ValueError, match=r'^p = '):
        contact_state(0.0, 0.0, 0.0, 0.0, -0.1)


def test_decreasing_sequence_passes():
    t = np.linspace(0.0, 5.0, 101)
    V = 3.0 * np.exp(-t)
    check = check_decrease(t, V)
    assert check.verdict == 'decrease' and check.ok
    assert check.violations == []
    assert check.max_increase == (t[-1], V[-1] - V[-2])
    np.testing.assert_allclose(check.tolerance, 64 * EPS * 3.0 + 1e-9 * 3.0)


def test_planted_increase_is_flagged_at_its_time():
    t = np.linspace(0.0, 5.0, 101)
    V = 3.0 * np.exp(-t)
    V[37] += 0.1
    check = check_decrease(t, V)
    assert check.verdict == 'violated' and not check.ok
    assert len(check.violations) == 1
    when, rise = check.violations[0]
    assert when == t[37]
    np.testing.assert_allclose(rise, V[37] - V[36])
    assert check.max_increase == check.violations[0]


@pytest.mark.parametrize('factor, flagged', [(0.5, False), (2.0, True)])
def test_tolerance_boundary(factor, flagged):
    t = np.arange(4.0)
    V = np.full(4, 2.0)
    tolerance = check_decrease(t, V).tolerance
    V[2] += factor * tolerance
    assert (check_decrease(t, V).verdict == 'violated') is flagged


def test_zero_tolerance_flags_one_ulp():
    V = np.array([1.0, np.nextafter(1.0, 2.0)])
    check = check_decrease([0.0, 1.0], V, rtol=0.0, atol=0.0)
    assert check.tolerance == 0.0 and check.violations == [(1.0, V[1] - V[0])]


def test_jumps_are_detected():
    t = np.arange(10.0)
    contact = [False, False, True, True, True, False, False, True, True, False]
    u = [-1.0, -0.5, 0.1, 0.2, 0.1, 0.05, 0.02, 0.03, 0.01, -0.1]
    V = np.linspace(10.0, 1.0, 10)
    check = check_decrease(t, V, contact=contact, u=u)
    # 1 -> 2 is an ordinary impact and 8 -> 9 an ordinary separation (u <= 0 on one side).
    assert check.jumps_down == [5.0]
    assert check.jumps_up == [7.0]
    assert check.verdict == 'decrease'
    # A return into contact is a violation only if V rises beyond the tolerance there.
    V[7] = V[6] + 0.5
    check = check_decrease(t, V, contact=np.array(contact, dtype=int), u=u)
    assert check.jumps_up == [7.0] and check.violations == [(7.0, 0.5)]
    assert check_decrease(t, V).jumps_up == []


@pytest.mark.parametrize('kwargs, name', [
    ({'t': [0.0, 1.0], 'V': [1.0, 0.5, 0.2]}, 'V'),
    ({'t': [0.0], 'V': [1.0]}, 't'),
    ({'t': [0.0, 1.0], 'V': [1.0, math.nan]}, 'V'),
    ({'t': [0.0, math.inf], 'V': [1.0, 0.5]}, 't'),
    ({'t': [[0.0, 1.0]], 'V': [1.0, 0.5]}, 't'),
    ({'t': [1.0, 0.0], 'V': [1.0, 0.5]}, 't'),
    ({'t': [0.0, 1.0], 'V': ['a', 'b']}, 'V'),
    ({'t': [0.0, 1.0], 'V': [1.0, 0.5], 'rtol': -1.0}, 'rtol'),
    ({'t': [0.0, 1.0], 'V': [1.0, 0.5], 'atol': math.nan}, 'atol'),
    ({'t': [0.0, 1.0], 'V': [1.0, 0.5], 'contact': [True, False]}, 'u'),
    ({'t': [0.0, 1.0], 'V': [1.0, 0.5], 'u': [0.1, 0.1]}, 'contact'),
    ({'t': [0.0, 1.0], 'V': [1.0, 0.5], 'contact': [True], 'u': [0.1, 0.1]}, 'contact'),
    ({'t': [0.0, 1.0], 'V': [1.0, 0.5], 'contact': [2, 0], 'u': [0.1, 0.1]}, 'contact'),
    ({'t': [0.0, 1.0], 'V': [1.0, 0.5], 'contact': [True, False], 'u': [0.1]}, 'u'),
])
def test_check_decrease_rejects_bad_input(kwargs, name):
    t, V = kwargs.pop('t'), kwargs.pop('V')
    with pytest.raises(ValueError, match=rf'^{name} '):
        check_decrease(t, V, **kwargs)
