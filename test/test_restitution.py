"""Tests of the coefficient of restitution (A15)/(A16) and its inverse."""

from decimal import Decimal, localcontext
import math

from impact_sim_ros.model.restitution import (
    loss_parameter, loss_parameters, restitution_coefficient, restitution_coefficients)
import numpy as np
import pytest
from scipy.integrate import solve_ivp

EPS = float(np.finfo(float).eps)
A15_PRODUCTS = [1e-9, 1e-3, 0.1, 1.0, 10.0, 100.0]


def reference_restitution(product: float) -> Decimal:
    """
    Root of (A16) in (0, min(1, 1/V0)) by bisection in 80-digit decimal arithmetic.

    Bisection on g(e) itself, independent of the t-substitution the module uses.
    """
    with localcontext() as context:
        context.prec = 80
        one = Decimal(1)
        v = Decimal(product)
        low, high = Decimal(0), min(one, one / v)
        log_approach = (one + v).ln()
        for _ in range(270):
            middle = (low + high) / 2
            argument = one - middle * v
            if argument > 0 and (one + middle) * v + argument.ln() - log_approach > 0:
                low = middle
            else:
                high = middle
        return (low + high) / 2


def restitution_slope(e: float, product: float) -> float:
    """de/dV0 along (A16), by implicit differentiation."""
    return (1.0 + e) * (1.0 - e - e * product) / ((1.0 + product) * e * product)


@pytest.mark.parametrize('p, v0', [(0.0, 0.3), (0.5, 0.0), (0.0, 0.0), (0, 2)])
def test_no_loss_is_elastic(p, v0):
    assert restitution_coefficient(p, v0) == 1.0


@pytest.mark.parametrize('v0', [0.0, 1e-3, 1.0, 7.0])
def test_e_equal_one_gives_no_loss(v0):
    assert loss_parameter(1.0, v0) == 0.0


def test_small_loss_series_is_second_order():
    products = np.array([1e-2, 3e-3, 1e-3, 3e-4, 1e-4])
    e = restitution_coefficients(products, 1.0)
    error = e - (1.0 - 2.0 / 3.0 * products)
    slope = np.polyfit(np.log(products), np.log(np.abs(error)), 1)[0]
    assert abs(slope - 2.0) < 0.01
    # The next coefficient is 4/9 (derived by hand); the -44/135 V0^3 term bounds the deviation.
    deviation = np.abs(error / products ** 2 - 4.0 / 9.0)
    assert np.all(deviation <= 44.0 / 135.0 * products * 1.01)
    assert np.all(deviation >= 44.0 / 135.0 * products * 0.98)


@pytest.mark.parametrize('product', A15_PRODUCTS)
def test_residual_of_a15(product):
    e = restitution_coefficient(product, 1.0)
    assert 0.0 < e < 1.0
    # (A15) as exp(-(1+e) V0) = (1 - e V0) / (1 + V0). In log form the residual's slope in e,
    # e V0^2 / (1 - e V0), is ~1e44 at V0 = 100, so no double e could meet 1e-12 there; this
    # form has slope e V0^2 <= V0.
    residual = (1.0 - e * product) - (1.0 + product) * math.exp(-(1.0 + e) * product)
    assert abs(residual) < 1e-12
    if product <= 1.0:
        log_residual = (1.0 + e) * product + math.log1p(-e * product) - math.log1p(product)
        assert abs(log_residual) < 1e-12


@pytest.mark.parametrize('product', [1e-12, 1e-9, 9.9999e-6, 1e-5, 1.0001e-5, 1e-3, 0.1,
                                     0.25, 1.0, 10.0, 100.0, 1e3])
def test_matches_high_precision_root(product):
    e = restitution_coefficient(product, 1.0)
    reference = reference_restitution(product)
    ulps = abs(Decimal(e) - reference) / Decimal(np.spacing(float(reference)))
    assert ulps <= 4


def test_monotone_in_the_product():
    products = np.logspace(-12, 3, 200)
    e = restitution_coefficients(products, 1.0)
    assert np.all(np.diff(e) < 0.0)
    assert np.all((e > 0.0) & (e < 1.0))


@pytest.mark.parametrize('product', [1e-6, 0.03, 0.7, 4.0, 50.0])
def test_depends_on_the_product_only(product):
    # Power-of-two rescalings keep the product bit-identical.
    values = [restitution_coefficient(product * 2.0 ** k, 2.0 ** -k) for k in range(-4, 5)]
    assert len(set(values)) == 1
    np.testing.assert_allclose(restitution_coefficient(product / 0.3, 0.3), values[0],
                               rtol=8 * EPS)


def test_extreme_products():
    assert restitution_coefficient(1e-300, 1.0) == 1.0
    np.testing.assert_allclose(restitution_coefficient(1e300, 1.0), 1e-300, rtol=4 * EPS)
    assert restitution_coefficient(1e200, 1e200) == 0.0


@pytest.mark.parametrize('product', np.logspace(-12, 3, 16))
@pytest.mark.parametrize('v0', [0.3, 2.0])
def test_round_trip_p_e_p(product, v0):
    p = product / v0
    e = restitution_coefficient(p, v0)
    # Conditioning of p(e): a rounding of e by eps e moves V0 by eps e / |de/dV0|; that is
    # ~1.5 eps / V0 relative for small V0 (1 - e is all the information), ~eps for large.
    condition = e / (product * abs(restitution_slope(e, product)))
    np.testing.assert_allclose(loss_parameter(e, v0), p, rtol=8 * EPS * (1.0 + condition))


@pytest.mark.parametrize('e', [1.0 - EPS / 2, 1.0 - 1e-12, 0.999, 0.9, 0.75, 0.5, 0.1, 0.01,
                               1e-3, 1e-6])
def test_round_trip_e_p_e(e):
    np.testing.assert_allclose(restitution_coefficient(loss_parameter(e, 0.3), 0.3), e,
                               rtol=4 * EPS)


def test_vectorised_variants_broadcast():
    p = np.array([[0.0], [0.1], [1.0]])
    v0 = np.array([0.3, 3.0])
    e = restitution_coefficients(p, v0)
    assert e.shape == (3, 2)
    assert e[0, 0] == 1.0
    assert e[2, 1] == restitution_coefficient(1.0, 3.0)
    np.testing.assert_allclose(loss_parameters(e, v0), np.broadcast_to(p, (3, 2)), rtol=1e-13)


def collide(m1, m2, hertz, p, v0):
    """Free-mass collision at approach speed v0; returns (e measured, event index)."""

    def rhs(_, y):
        u = y[0] - y[2]
        du = y[1] - y[3]
        fw = hertz * u ** 1.5 * (1.0 + p * du) if u >= 0.0 and 1.0 + p * du >= 0.0 else 0.0
        return [y[1], -fw / m1, y[3], fw / m2]

    def separated(_, y):
        return y[0] - y[2]

    def released(_, y):
        return 1.0 + p * (y[1] - y[3])

    for event in (separated, released):
        event.terminal = True
        event.direction = -1.0
    solution = solve_ivp(rhs, (0.0, 10.0), [0.0, v0, 0.0, 0.0], method='DOP853',
                         rtol=1e-12, atol=1e-14, events=(separated, released))
    assert solution.status == 1, 'the contact never ended'
    fired = [k for k, times in enumerate(solution.t_events) if times.size]
    state = solution.y_events[fired[0]][0]
    return -(state[1] - state[3]) / v0, fired[0]


@pytest.mark.parametrize('m1, m2, hertz', [(1.0, 10.0, 1e4), (2.0, 0.5, 3e5)])
def test_free_collision_rebounds_with_a16(m1, m2, hertz):
    measured, event = collide(m1, m2, hertz, 0.5, 0.3)
    assert event == 0, 'contact must end at u = 0: du/dt = -1/p is invariant for free bodies'
    assert abs(measured - restitution_coefficient(0.5, 0.3)) < 1e-6


@pytest.mark.parametrize('p, v0, name', [
    (-0.1, 0.3, 'p'), (math.nan, 0.3, 'p'), (math.inf, 0.3, 'p'), (True, 0.3, 'p'),
    ('0.1', 0.3, 'p'), (0.1, -0.3, 'v0'), (0.1, math.nan, 'v0'), (0.1, math.inf, 'v0'),
])
def test_restitution_rejects_bad_input(p, v0, name):
    with pytest.raises(ValueError, match=rf'^{name} = '):
        restitution_coefficient(p, v0)


@pytest.mark.parametrize('e, v0, name', [
    (0.0, 0.3, 'e'), (-0.5, 0.3, 'e'), (1.5, 0.3, 'e'), (math.nan, 0.3, 'e'),
    (None, 0.3, 'e'), (0.5, -1.0, 'v0'), (0.5, math.inf, 'v0'), (0.5, 0.0, 'v0'),
    (0.5, 1e-320, 'v0'), (5e-324, 1.0, 'e'),
])
def test_loss_parameter_rejects_bad_input(e, v0, name):
    with pytest.raises(ValueError, match=rf'^{name} = '):
        loss_parameter(e, v0)


def test_messages_state_the_rule():
    with pytest.raises(ValueError, match=r'p = -1\.0 must be >= 0'):
        restitution_coefficient(-1.0, 0.3)
    with pytest.raises(ValueError, match=r'e = 2\.0 must be in \(0, 1\]'):
        loss_parameter(2.0, 0.3)
