"""
Coefficient of restitution of the lossy Hertz contact (MODEL.md, Appendix 1, (A15)/(A16)).

Two free bodies that meet at approach speed ``v0 > 0`` separate at ``-e v0``, where, with
``V0 = p v0``,

    (1 + e) V0 + ln((1 - e V0) / (1 + V0)) = 0                          (A16)

and ``e = 1`` when ``V0 = 0``.

Which root is the physical one. Call the left side g(e). ``e = -1`` is always a root (the bodies
never met). ``g'(e) = -e V0^2 / (1 - e V0)``, so g rises on (-1, 0), peaks at
``g(0) = V0 - ln(1 + V0) > 0`` and falls to -inf as ``e -> 1/V0`` (g(1) < 0 if V0 < 1). So the
physical root is the only root in ``(0, min(1, 1/V0))``. Along it e decreases strictly from 1
(``V0 -> 0``) to 0 (``e ~ 1/V0`` for large V0), so ``loss_parameter`` is well defined.

Numerics. With ``s = e V0`` and ``t = -ln(1 - s)``, (A16) becomes

    chi(t) = t - 1 + exp(-t) = V0 - ln(1 + V0) = phi(V0)

whose two sides are computed without cancellation (series for small arguments), and
``e = (1 - exp(-t)) / V0``. Solving in t rather than in e keeps full relative precision both for
tiny V0, where ``1 - e ~ (2/3) V0`` would drown in the rounding of e, and for large V0, where
``1 - e V0 = exp(-t)`` underflows. The result is within a few ulps of the exact root for every
finite V0. Below ``V0 = 1e-5`` the Taylor series ``e = 1 - 2/3 V0 + 4/9 V0^2 - 44/135 V0^3`` is
used; its truncation error, of order ``V0^4``, is about 1e-20 there, far below an ulp.
"""

import math

from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.params import require_real
import numpy as np
from scipy.optimize import brentq

_EPS = float(np.finfo(float).eps)
# brentq's smallest accepted rtol; with a negligible xtol it stops at machine precision.
_RTOL = 4.0 * _EPS
_XTOL = 1e-300
_SERIES_V0 = 1e-5
_SERIES_X = 0.25
_SERIES_TERMS = 40
_SERIES_T = 0.5
_EXP_TERMS = 20
# V0 at which loss_parameter switches from the series in V0 to the t form (see _loss_product).
_SPLIT_V0 = 0.5
_SPLIT_TERMS = 60


def _nonnegative(name: str, value) -> float:
    result = require_real(name, value)
    if result < 0.0:
        raise ParameterError(f'{name} = {value!r} must be >= 0')
    return result


def _x_minus_log1p(x: float) -> float:
    """phi(x) = x - ln(1 + x) for x >= 0, accurate to a few ulps."""
    if x < _SERIES_X:
        # x - log1p(x) loses all digits for small x; the series sum_{n>=2} (-x)^n / n does not.
        total = 0.0
        for n in range(_SERIES_TERMS, 1, -1):
            total = total * x + (-1.0) ** n / n
        return total * x * x
    return x - math.log1p(x)


def _chi(t: float) -> float:
    """chi(t) = t - 1 + exp(-t) for t >= 0, accurate to a few ulps."""
    if t < _SERIES_T:
        total = 0.0
        for n in range(_EXP_TERMS, 1, -1):
            total = total * t + (-1.0) ** n / math.factorial(n)
        return total * t * t
    return t + math.expm1(-t)


def _solve_chi(c: float) -> float:
    """Return the t > 0 with chi(t) = c > 0."""
    # chi(t) <= t^2 / 2 always; chi(t) >= t^2 / 3 for t <= 1; chi(t) >= t - 1 always.
    lower = math.sqrt(2.0 * c)
    upper = math.sqrt(3.0 * c) if c < 1.0 / 3.0 else c + 1.0
    return brentq(lambda t: _chi(t) - c, lower, upper, xtol=_XTOL, rtol=_RTOL, maxiter=200)


def restitution_coefficient(p: float, v0: float) -> float:
    """
    Coefficient of restitution e of a collision at approach speed ``v0``, (A16).

    Parameters
    ----------
    p : float
        Energy-loss parameter of the contact [s/m], finite and >= 0.
    v0 : float
        Approach speed (relative velocity at first touch) [m/s], finite and >= 0.

    Returns
    -------
    float
        The physical root e of (A16), in (0, 1]; 1 when ``p * v0 == 0``. e depends on the
        product ``p * v0`` only. If the product overflows to inf, 0.0 (the limit of
        ``e ~ 1 / (p v0)``) is returned.

    Raises
    ------
    ValueError
        If ``p`` or ``v0`` is negative, non-finite or not a real number.

    """
    p = _nonnegative('p', p)
    v0 = _nonnegative('v0', v0)
    product = p * v0
    if product == 0.0:
        return 1.0
    if math.isinf(product):
        return 0.0
    if product < _SERIES_V0:
        return 1.0 + product * (-2.0 / 3.0 + product * (4.0 / 9.0 - product * 44.0 / 135.0))
    t = _solve_chi(_x_minus_log1p(product))
    return -math.expm1(-t) / product


def _series_residual(e: float):
    """
    G(V0) = [phi(V0) - psi(e V0)] / V0^2 as a power series in V0, accurate for e near 1.

    ``psi(s) = -s - ln(1 - s)``; (A16) is ``G(V0) = 0``. The coefficients
    ``((-1)^n - e^n) / n`` of ``V0^(n-2)`` are formed from ``d = 1 - e``, which is exact, so the
    even ones (``~ n d``) keep their digits even when e is within an ulp of 1.
    """
    log_e = math.log1p(-(1.0 - e))
    coefficients = []
    for n in range(_SPLIT_TERMS, 1, -1):
        if n % 2 == 0:
            coefficients.append(-math.expm1(n * log_e) / n)
        else:
            coefficients.append(-(1.0 + math.exp(n * log_e)) / n)

    def residual(product: float) -> float:
        total = 0.0
        for coefficient in coefficients:
            total = total * product + coefficient
        return total
    return residual


def _loss_product(e: float) -> float:
    """Return the product V0 = p v0 > 0 at which (A16) gives ``e`` in (0, 1)."""
    residual = _series_residual(e)
    # G > 0 below the root and < 0 above it (e decreases strictly in V0).
    if residual(_SPLIT_V0) <= 0.0:
        return brentq(residual, 0.0, _SPLIT_V0, xtol=_XTOL, rtol=_RTOL, maxiter=200)
    # V0 > 1/2: solve chi(t) = phi(V0(t)) with V0(t) = (1 - exp(-t)) / e, which stays finite
    # where 1 - e V0 underflows. V0(t_low) = 1/4 is safely below the root; at t_high,
    # chi(t_high) >= t_high - 1 > phi(1/e) >= phi(V0).
    t_low = -math.log1p(-0.25 * e)
    t_high = _x_minus_log1p(1.0 / e) + 2.0

    def mismatch(t: float) -> float:
        return _chi(t) - _x_minus_log1p(-math.expm1(-t) / e)
    t = brentq(mismatch, t_low, t_high, xtol=_XTOL, rtol=_RTOL, maxiter=200)
    return -math.expm1(-t) / e


def loss_parameter(e: float, v0: float) -> float:
    """
    Energy-loss parameter p that gives restitution ``e`` at approach speed ``v0``.

    The inverse of ``restitution_coefficient`` in its first argument.

    Parameters
    ----------
    e : float
        Coefficient of restitution, in (0, 1].
    v0 : float
        Approach speed [m/s], finite and >= 0; > 0 unless ``e == 1``.

    Returns
    -------
    float
        p [s/m], >= 0; 0.0 when ``e == 1``.

    Raises
    ------
    ValueError
        If ``e`` is outside (0, 1] or not finite, if ``v0`` is negative or non-finite, if
        ``v0 == 0`` with ``e < 1`` (no finite p), or if ``p`` overflows.

    Notes
    -----
    For e near 1 the inverse is ill conditioned: ``p v0 ~ (3/2) (1 - e)``, and a double e near 1
    carries ``1 - e`` to an absolute ``1.1e-16`` only. The answer is accurate for the e given; a
    round trip ``p -> e -> p`` therefore loses about ``eps / (p v0)`` relative accuracy.

    """
    e = require_real('e', e)
    if not 0.0 < e <= 1.0:
        raise ParameterError(f'e = {e!r} must be in (0, 1]')
    v0 = _nonnegative('v0', v0)
    if e == 1.0:
        return 0.0
    if v0 == 0.0:
        raise ParameterError(f'v0 = {v0!r} must be > 0 when e < 1 (e = {e!r}): no finite p')
    if math.isinf(1.0 / e):
        raise ParameterError(f'e = {e!r} is too small: p v0 ~ 1/e overflows')
    p = _loss_product(e) / v0
    if math.isinf(p):
        raise ParameterError(f'v0 = {v0!r} is too small: p = (p v0) / v0 overflows for e = {e!r}')
    return p


_restitution_elementwise = np.vectorize(restitution_coefficient, otypes=[float])
_loss_elementwise = np.vectorize(loss_parameter, otypes=[float])


def restitution_coefficients(p, v0) -> np.ndarray:
    """Element-wise ``restitution_coefficient`` over broadcast arrays ``p`` and ``v0``."""
    return _restitution_elementwise(np.asarray(p, dtype=float), np.asarray(v0, dtype=float))


def loss_parameters(e, v0) -> np.ndarray:
    """Element-wise ``loss_parameter`` over broadcast arrays ``e`` and ``v0``."""
    return _loss_elementwise(np.asarray(e, dtype=float), np.asarray(v0, dtype=float))
