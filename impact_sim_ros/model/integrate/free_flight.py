"""
Exact propagation of the noncontact dynamics, which are linear.

Without contact the two bodies decouple into two damped oscillators, the manipulator's with a
constant force F0 (see ``contact_stepper``). Over an interval tau the state maps as
``x(tau) = Phi(tau) x + Gamma(tau) F0`` with the matrix exponential of the 5 x 5 augmented
system; the matrices for the few interval lengths the integrator uses are cached. Inside one
interval the solution is an entire function whose Taylor polynomial converges fast when the
interval is short against the oscillators' time scales; that polynomial locates contact to
machine precision without any numerical integration.
"""

from typing import Dict, Optional, Sequence, Tuple

from impact_sim_ros.model.integrate.contact_stepper import StepConstants
import numpy as np
from scipy.linalg import expm

State = Tuple[float, float, float, float]

# With |lambda| tau <= 0.5 the Taylor remainder after this many terms is below 1e-24.
TAYLOR_TERMS = 20
# Fraction of the oscillators' shortest time scale that one free-flight interval may span.
INTERVAL_PHASE = 0.5


def linear_key(c: StepConstants) -> Tuple[float, ...]:
    """Return the constants that fix the linear part (everything except the force F0)."""
    return (c.K1, c.C1, c.inv_m1, c.k2, c.c2, c.inv_m2)


class FreeFlight:
    """Exact solutions of the noncontact dynamics for one set of linear constants."""

    def __init__(self, c: StepConstants):
        self.key = linear_key(c)
        a = np.zeros((5, 5))
        a[0, 1] = 1.0
        a[1, 0] = -c.K1 * c.inv_m1
        a[1, 1] = -c.C1 * c.inv_m1
        a[1, 4] = c.inv_m1  # the augmented fifth state is F0 itself, constant
        a[2, 3] = 1.0
        a[3, 2] = -c.k2 * c.inv_m2
        a[3, 3] = -c.c2 * c.inv_m2
        self.augmented = a
        rates = np.abs(np.linalg.eigvals(a[:4, :4]))
        # Also bound by the damping rates so that non-normal (overdamped) blocks stay accurate.
        scale = max(float(rates.max()), c.C1 * c.inv_m1, c.c2 * c.inv_m2, 1e-9)
        self.max_interval = INTERVAL_PHASE / scale
        self._cache: Dict[float, Tuple[float, ...]] = {}

    def transition(self, tau: float) -> Tuple[float, ...]:
        """Return the non-zero entries of the augmented transition matrix over ``tau`` seconds."""
        entries = self._cache.get(tau)
        if entries is None:
            m = expm(self.augmented * tau)
            # Python floats: NumPy scalars would make every later step's arithmetic slower.
            entries = tuple(float(m[i, j]) for i, j in ((0, 0), (0, 1), (0, 4), (1, 0),
                                                        (1, 1), (1, 4), (2, 2), (2, 3),
                                                        (3, 2), (3, 3)))
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[tau] = entries
        return entries

    def propagate(self, x: Sequence[float], F0: float, tau: float) -> State:
        """Return the exact state ``tau`` seconds after ``x``."""
        a00, a01, a04, a10, a11, a14, b22, b23, b32, b33 = self.transition(tau)
        x1, v1, x2, v2 = x
        return (a00 * x1 + a01 * v1 + a04 * F0, a10 * x1 + a11 * v1 + a14 * F0,
                b22 * x2 + b23 * v2, b32 * x2 + b33 * v2)

    def taylor(self, x: Sequence[float], F0: float) -> 'Expansion':
        """Taylor expansion of the exact solution from ``x`` (see ``Expansion``)."""
        a = self.augmented
        p10, p11, q = float(a[1, 0]), float(a[1, 1]), float(a[1, 4]) * F0
        r32, r33 = float(a[3, 2]), float(a[3, 3])
        x1, v1, x2, v2 = (float(value) for value in x)
        columns = ([x1], [v1], [x2], [v2])
        # The recurrence a_(n+1) = A a_n / (n + 1) per body; the force enters at n = 0 only.
        for n in range(1, TAYLOR_TERMS):
            x1, v1, x2, v2 = (v1 / n, (p10 * x1 + p11 * v1 + q) / n,
                              v2 / n, (r32 * x2 + r33 * v2) / n)
            q = 0.0
            columns[0].append(x1)
            columns[1].append(v1)
            columns[2].append(x2)
            columns[3].append(v2)
        return Expansion(columns)

    def sample(self, x: Sequence[float], F0: float, offsets: np.ndarray) -> np.ndarray:
        """
        Exact states at ``offsets`` seconds (increasing, >= 0) after ``x``, vectorised.

        Uniformly spaced offsets are computed with powers of one transition matrix (log2 of
        their number of matrix products); others one by one.
        """
        offsets = np.asarray(offsets, dtype=float)
        out = np.empty((len(offsets), 4))
        if len(offsets) == 0:
            return out
        first = self.propagate(x, F0, float(offsets[0]))
        if len(offsets) == 1:
            out[0] = first
            return out
        spacing = np.diff(offsets)
        delta = float(spacing.mean())
        if np.max(np.abs(spacing - delta)) > 1e-9 * max(delta, 1e-300):
            for i, offset in enumerate(offsets):
                out[i] = self.propagate(x, F0, float(offset))
            return out
        power = expm(self.augmented * delta).T
        ys = np.empty((len(offsets), 5))
        ys[0, :4] = first
        ys[0, 4] = F0
        done = 1
        while done < len(offsets):
            count = min(done, len(offsets) - done)
            # einsum, not @: BLAS would start threads that busy-wait for these tiny products.
            ys[done:done + count] = np.einsum('ij,jk->ik', ys[:count], power)
            done += count
            if done < len(offsets):
                power = np.einsum('ij,jk->ik', power, power)
        return ys[:, :4]


def _horner(coefficients, s: float) -> float:
    """Polynomial with coefficients lowest order first, at ``s``."""
    result = 0.0
    for coefficient in reversed(coefficients):
        result = result * s + coefficient
    return result


class Expansion:
    """
    Taylor polynomials of the four state components, lowest order first.

    Within one free-flight interval (a phase of at most ``INTERVAL_PHASE`` of the fastest
    oscillator) every component has at most one extremum, which is what ``first_contact``
    relies on.
    """

    def __init__(self, columns):
        self.columns = columns
        self.u = [a - b for a, b in zip(columns[0], columns[2])]
        self.du = [a - b for a, b in zip(columns[1], columns[3])]

    def state(self, s: float) -> State:
        """Return the state at offset ``s``."""
        return tuple(_horner(column, s) for column in self.columns)

    def is_accurate(self, exact: Sequence[float], tau: float) -> bool:
        """Whether the expansion at ``tau`` agrees with the exact transition to rounding."""
        approx = self.state(tau)
        scale = max(max(abs(column[0]) for column in self.columns),
                    max(abs(value) for value in exact), 1e-300)
        error = max(abs(a - b) for a, b in zip(approx, exact))
        return error <= 1e-12 * scale


def first_contact(expansion: Expansion, p: float, tau: float) -> Optional[float]:
    """
    Return the first time in (0, tau] at which the contact condition (7) starts to hold.

    Contact needs u >= 0 and 1 + p u' >= 0. From outside the wall (u < 0 at the start) the
    first root of u is the answer, if u reaches zero in the interval at its end or at its one
    maximum; there u' >= 0, so the velocity condition holds. A free flight inside the wall
    (after a velocity-condition exit) is sampled for both conditions.

    Returns
    -------
    float or None
        The offset of contact, or None if the condition never starts to hold in (0, tau].

    """
    u_poly, du_poly = expansion.u, expansion.du
    u_start, u_end = u_poly[0], _horner(u_poly, tau)
    # Just after a contact ended at u = 0, rounding may leave u a few ulps above zero while
    # the bodies separate: that is outside the wall, not a free flight inside it.
    scale = max(abs(column[0]) for column in expansion.columns)
    separating = du_poly[0] < 0.0 and u_start <= 1e-12 * scale
    if u_start < 0.0 or separating:
        if separating and u_end >= 0.0:
            # Pushed back within the interval: the new contact begins after the minimum of u,
            # not at the boundary the bodies just left (which would repeat the same event).
            if _horner(du_poly, tau) <= 0.0:
                return None
            bottom = _first_root(du_poly, 0.0, tau, 0.0)
            if _horner(u_poly, bottom) >= 0.0:
                return None
            return _first_root(u_poly, bottom, tau, 0.0)
        if u_end >= 0.0:
            return _first_root(u_poly, 0.0, tau, 0.0)
        if du_poly[0] > 0.0 and _horner(du_poly, tau) < 0.0:
            peak = _first_root([-a for a in du_poly], 0.0, tau, 0.0)
            if _horner(u_poly, peak) >= 0.0:
                return _first_root(u_poly, 0.0, peak, 0.0)
        return None
    return _first_contact_inside(expansion, p, tau)


def _first_contact_inside(expansion: Expansion, p: float, tau: float,
                          samples: int = 64) -> Optional[float]:
    s = np.linspace(0.0, tau, samples + 1)
    u = np.polyval(expansion.u[::-1], s)
    g2 = 1.0 + p * np.polyval(expansion.du[::-1], s)
    holds = (u >= 0.0) & (g2 >= 0.0)
    # The interval starts in noncontact by construction, even if rounding says otherwise at 0.
    holds[0] = False
    hits = np.flatnonzero(holds)
    if not len(hits):
        return None
    k = int(hits[0])
    lo, hi = float(s[k - 1]), float(s[k])
    root = lo
    if u[k - 1] < 0.0:
        root = max(root, _first_root(expansion.u, lo, hi, 0.0))
    if g2[k - 1] < 0.0:
        root = max(root, _first_root([p * a for a in expansion.du], lo, hi, 1.0))
    return root


def _first_root(poly, lo: float, hi: float, offset: float) -> float:
    """
    Find the s in [lo, hi] where offset + poly(s) turns >= 0, given < 0 at lo and >= 0 at hi.

    Safeguarded Newton, then the last ulps by bisection so that the result is on the side
    where the condition holds.
    """
    slopes = [n * a for n, a in enumerate(poly)][1:]

    def g(s):
        return offset + _horner(poly, s)

    # Start at the secant point: from an end where the slope vanishes (a peak), Newton stalls.
    g_lo, g_hi = g(lo), g(hi)
    s = lo + (hi - lo) * (-g_lo / (g_hi - g_lo)) if g_hi > g_lo else 0.5 * (lo + hi)
    for _ in range(50):
        value = g(s)
        if value >= 0.0:
            hi = s
        else:
            lo = s
        slope = _horner(slopes, s)
        candidate = s - value / slope if slope > 0.0 else 0.5 * (lo + hi)
        if not lo < candidate < hi:
            candidate = 0.5 * (lo + hi)
        if abs(candidate - s) <= 4.0 * np.spacing(s):
            break
        s = candidate
    # Newton closes in from one side: bracket its result tightly before the last bisections.
    width = 8.0 * np.spacing(max(abs(s), 1e-300))
    if g(s) >= 0.0:
        if lo < s - width and g(s - width) < 0.0:
            lo, hi = s - width, s
    elif s + width < hi and g(s + width) >= 0.0:
        lo, hi = s, s + width
    while True:
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            return hi
        if g(mid) >= 0.0:
            hi = mid
        else:
            lo = mid
