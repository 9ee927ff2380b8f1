"""
Exact propagation of the noncontact dynamics, which are linear (compiled, ``jit.njit``).

Without contact the two bodies decouple into two damped oscillators, the manipulator's with a
constant force F0 (see ``contact_stepper``). Over an interval tau the state maps as
``x(tau) = Phi(tau) x + Gamma(tau) F0``, the matrix exponential of each body's augmented
system (``transition``: scaling and squaring of its Taylor series). Inside one interval the
solution is an entire function whose Taylor polynomial converges fast when the interval is
short against the oscillators' time scales; that polynomial locates contact to machine
precision without any numerical integration (``first_contact``).
"""

import math

from impact_sim_ros.model.integrate.events import PENETRATION, VELOCITY
from impact_sim_ros.model.integrate.jit import njit
import numpy as np

# With |lambda| tau <= 0.5 the Taylor remainder after this many terms is below 1e-24.
TAYLOR_TERMS = 20
# Fraction of the oscillators' shortest time scale that one free-flight interval may span.
INTERVAL_PHASE = 0.5
# The exponential's series is summed for a matrix of norm at most this, then squared back.
_SERIES_NORM = 0.5
_SERIES_TERMS = 20
# Samples of the contact condition along a free flight that starts inside the wall.
_INSIDE_SAMPLES = 64


@njit
def _pair_modulus(a: float, b: float) -> float:
    """Largest |lambda| of lambda^2 + b lambda + a = 0, the modes of x'' = -a x - b x'."""
    scale = max(abs(b), math.sqrt(abs(a)))
    if scale == 0.0:
        return 0.0
    # Scaled, so that b^2 cannot overflow for a huge damping.
    bs, as_ = b / scale, a / (scale * scale)
    discriminant = bs * bs - 4.0 * as_
    if discriminant < 0.0:
        return scale * math.sqrt(as_)
    return scale * 0.5 * (abs(bs) + math.sqrt(discriminant))


@njit
def max_interval(K1, C1, inv_m1, k2, c2, inv_m2) -> float:
    """
    Return the longest free-flight interval [s]: ``INTERVAL_PHASE`` / the fastest rate.

    The rates are the moduli of the eigenvalues of both bodies, bounded below by the damping
    rates so that non-normal (overdamped) blocks stay accurate.
    """
    scale = max(_pair_modulus(K1 * inv_m1, C1 * inv_m1), _pair_modulus(k2 * inv_m2, c2 * inv_m2),
                C1 * inv_m1, c2 * inv_m2, 1e-9)
    return INTERVAL_PHASE / scale


@njit
def _exp_body(m01, m10, m11, m12):
    """
    Exponential of one body's augmented matrix [[0, m01, 0], [m10, m11, m12], [0, 0, 0]].

    Taylor series of the matrix scaled to a norm of at most ``_SERIES_NORM``, then squared
    back, on scalars (no arrays: this runs at every free-flight interval). Returns the 2 x 2
    block and the force column: ``(e00, e01, e10, e11, g0, g1)``.
    """
    norm = max(abs(m10), abs(m01) + abs(m11), abs(m12))
    squarings = 0
    scale = 1.0
    # A non-finite norm would never come below the threshold.
    while norm * scale > _SERIES_NORM and squarings < 2100:
        scale *= 0.5
        squarings += 1
    b01, b10, b11, g1 = m01 * scale, m10 * scale, m11 * scale, m12 * scale
    # term = B^k / k!; the force column's term is B^(k-1) g / k!, g = (0, g1).
    t00, t01, t10, t11 = 1.0, 0.0, 0.0, 1.0
    e00, e01, e10, e11 = 1.0, 0.0, 0.0, 1.0
    f0, f1 = 0.0, 0.0
    for k in range(1, _SERIES_TERMS):
        f0 += t01 * g1 / k
        f1 += t11 * g1 / k
        t00, t01, t10, t11 = ((t01 * b10) / k, (t00 * b01 + t01 * b11) / k,
                              (t11 * b10) / k, (t10 * b01 + t11 * b11) / k)
        e00 += t00
        e01 += t01
        e10 += t10
        e11 += t11
    for _ in range(squarings):
        # [[E, f], [0, 1]]^2 = [[E E, E f + f], [0, 1]]
        f0, f1 = e00 * f0 + e01 * f1 + f0, e10 * f0 + e11 * f1 + f1
        e00, e01, e10, e11 = (e00 * e00 + e01 * e10, e00 * e01 + e01 * e11,
                              e10 * e00 + e11 * e10, e10 * e01 + e11 * e11)
    return e00, e01, e10, e11, f0, f1


@njit
def transition(K1, C1, inv_m1, k2, c2, inv_m2, tau):
    """
    Return the non-zero entries of the transition over ``tau`` seconds.

    ``(a00, a01, a04, a10, a11, a14, b22, b23, b32, b33)``: the manipulator's rows with the
    force's column (index 4, the augmented state F0), the wall's block.
    """
    a00, a01, a10, a11, a04, a14 = _exp_body(tau, -K1 * inv_m1 * tau, -C1 * inv_m1 * tau,
                                             inv_m1 * tau)
    b22, b23, b32, b33, _, _ = _exp_body(tau, -k2 * inv_m2 * tau, -c2 * inv_m2 * tau, 0.0)
    return (a00, a01, a04, a10, a11, a14, b22, b23, b32, b33)


@njit
def propagate(x, F0, entries):
    """Return the exact state after the transition ``entries`` (``transition``) from ``x``."""
    a00, a01, a04, a10, a11, a14, b22, b23, b32, b33 = entries
    x1, v1, x2, v2 = x
    return (a00 * x1 + a01 * v1 + a04 * F0, a10 * x1 + a11 * v1 + a14 * F0,
            b22 * x2 + b23 * v2, b32 * x2 + b33 * v2)


@njit
def taylor(x, F0, K1, C1, inv_m1, k2, c2, inv_m2):
    """
    Taylor expansion of the exact solution from ``x``: a (4, ``TAYLOR_TERMS``) array.

    Row i holds the coefficients of state component i, lowest order first. Within one
    free-flight interval (a phase of at most ``INTERVAL_PHASE`` of the fastest oscillator)
    every component has at most one extremum, which is what ``first_contact`` relies on.
    """
    p10, p11, q = -K1 * inv_m1, -C1 * inv_m1, inv_m1 * F0
    r32, r33 = -k2 * inv_m2, -c2 * inv_m2
    columns = np.empty((4, TAYLOR_TERMS))
    x1, v1, x2, v2 = x
    columns[0, 0], columns[1, 0], columns[2, 0], columns[3, 0] = x1, v1, x2, v2
    # The recurrence a_(n+1) = A a_n / (n + 1) per body; the force enters at n = 0 only.
    for n in range(1, TAYLOR_TERMS):
        x1, v1, x2, v2 = (v1 / n, (p10 * x1 + p11 * v1 + q) / n,
                          v2 / n, (r32 * x2 + r33 * v2) / n)
        q = 0.0
        columns[0, n], columns[1, n], columns[2, n], columns[3, n] = x1, v1, x2, v2
    return columns


@njit
def horner(coefficients, s: float) -> float:
    """Polynomial with coefficients lowest order first, at ``s``."""
    result = 0.0
    for i in range(len(coefficients) - 1, -1, -1):
        result = result * s + coefficients[i]
    return result


@njit
def expansion_state(columns, s: float):
    """Return the state of the expansion ``columns`` at offset ``s``."""
    return (horner(columns[0], s), horner(columns[1], s), horner(columns[2], s),
            horner(columns[3], s))


@njit
def is_accurate(columns, exact, tau: float) -> bool:
    """Whether the expansion at ``tau`` agrees with the exact transition to rounding."""
    approx = expansion_state(columns, tau)
    scale = 1e-300
    error = 0.0
    for i in range(4):
        scale = max(scale, abs(columns[i, 0]), abs(exact[i]))
        error = max(error, abs(approx[i] - exact[i]))
    return error <= 1e-12 * scale


@njit
def first_contact(columns, p: float, tau: float):
    """
    Return the first time in (0, tau] at which the contact condition (7) starts to hold.

    Contact needs u >= 0 and 1 + p u' >= 0. From outside the wall (u < 0 at the start) the
    first root of u is the answer, if u reaches zero in the interval at its end or at its one
    maximum; there u' >= 0, so the velocity condition holds. A free flight inside the wall
    (after a velocity-condition exit) is sampled for both conditions.

    Returns
    -------
    (float, int)
        The offset of contact, or -1.0 if the condition never starts to hold in (0, tau], and
        the condition that became true last: ``events.PENETRATION`` (u reached 0) or
        ``events.VELOCITY`` (u' reached -1/p inside the wall).

    """
    u_poly = columns[0] - columns[2]
    du_poly = columns[1] - columns[3]
    u_start, u_end = u_poly[0], horner(u_poly, tau)
    # Just after a contact ended at u = 0, rounding may leave u a few ulps above zero while
    # the bodies separate: that is outside the wall, not a free flight inside it.
    scale = max(abs(columns[0, 0]), abs(columns[1, 0]), abs(columns[2, 0]), abs(columns[3, 0]))
    separating = du_poly[0] < 0.0 and u_start <= 1e-12 * scale
    if u_start < 0.0 or separating:
        if separating and u_end >= 0.0:
            # Pushed back within the interval: the new contact begins after the minimum of u,
            # not at the boundary the bodies just left (which would repeat the same event).
            if horner(du_poly, tau) <= 0.0:
                return -1.0, PENETRATION
            bottom = first_root(du_poly, 0.0, tau, 0.0)
            if horner(u_poly, bottom) >= 0.0:
                return -1.0, PENETRATION
            return first_root(u_poly, bottom, tau, 0.0), PENETRATION
        if u_end >= 0.0:
            return first_root(u_poly, 0.0, tau, 0.0), PENETRATION
        if du_poly[0] > 0.0 and horner(du_poly, tau) < 0.0:
            peak = first_root(-du_poly, 0.0, tau, 0.0)
            if horner(u_poly, peak) >= 0.0:
                return first_root(u_poly, 0.0, peak, 0.0), PENETRATION
        return -1.0, PENETRATION
    return _first_contact_inside(u_poly, du_poly, p, tau)


@njit
def _first_contact_inside(u_poly, du_poly, p: float, tau: float):
    step = tau / _INSIDE_SAMPLES
    s_before = 0.0
    u_before = horner(u_poly, 0.0)
    g2_before = 1.0 + p * horner(du_poly, 0.0)
    # The interval starts in noncontact by construction, even if rounding says otherwise at 0.
    for k in range(1, _INSIDE_SAMPLES + 1):
        s = tau if k == _INSIDE_SAMPLES else k * step
        u = horner(u_poly, s)
        g2 = 1.0 + p * horner(du_poly, s)
        if u >= 0.0 and g2 >= 0.0:
            root, cause = s_before, VELOCITY
            if u_before < 0.0:
                root, cause = max(root, first_root(u_poly, s_before, s, 0.0)), PENETRATION
            if g2_before < 0.0:
                velocity_root = first_root(p * du_poly, s_before, s, 1.0)
                if velocity_root >= root:
                    root, cause = velocity_root, VELOCITY
            return root, cause
        s_before, u_before, g2_before = s, u, g2
    return -1.0, PENETRATION


@njit
def spacing(x: float) -> float:
    """Return the distance from ``x`` to the next float away from zero (``numpy.spacing``)."""
    if x < 0.0:
        return np.nextafter(x, -np.inf) - x
    return np.nextafter(x, np.inf) - x


@njit
def first_root(poly, lo: float, hi: float, offset: float) -> float:
    """
    Find the s in [lo, hi] where offset + poly(s) turns >= 0, given < 0 at lo and >= 0 at hi.

    Safeguarded Newton, then the last ulps by bisection so that the result is on the side
    where the condition holds.
    """
    slopes = np.empty(len(poly) - 1)
    for n in range(1, len(poly)):
        slopes[n - 1] = n * poly[n]
    # Start at the secant point: from an end where the slope vanishes (a peak), Newton stalls.
    g_lo, g_hi = offset + horner(poly, lo), offset + horner(poly, hi)
    s = lo + (hi - lo) * (-g_lo / (g_hi - g_lo)) if g_hi > g_lo else 0.5 * (lo + hi)
    for _ in range(50):
        value = offset + horner(poly, s)
        if value >= 0.0:
            hi = s
        else:
            lo = s
        slope = horner(slopes, s)
        candidate = s - value / slope if slope > 0.0 else 0.5 * (lo + hi)
        if not lo < candidate < hi:
            candidate = 0.5 * (lo + hi)
        if abs(candidate - s) <= 4.0 * spacing(s):
            break
        s = candidate
    # Newton closes in from one side: bracket its result tightly before the last bisections.
    width = 8.0 * spacing(max(abs(s), 1e-300))
    if offset + horner(poly, s) >= 0.0:
        if lo < s - width and offset + horner(poly, s - width) < 0.0:
            lo, hi = s - width, s
    elif s + width < hi and offset + horner(poly, s + width) >= 0.0:
        lo, hi = s, s + width
    while True:
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            return hi
        if offset + horner(poly, mid) >= 0.0:
            hi = mid
        else:
            lo = mid
