"""
The decrease check of a sampled V(t) alone, and when V settles.

``check_decrease`` checks that a sampled V(t) never increases by more than a tolerance: the
continuous-control statement V' <= 0, which holds along a solution of the paper's loop. In
sampled control V rises legitimately by the work of the held force: that check is
``sampled_check``'s. ``settle_time`` says from when V stays below a fraction of V(0).
"""

from dataclasses import dataclass
import math
from typing import List, Optional, Tuple

from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.params import require_real
import numpy as np

EPS = float(np.finfo(float).eps)
# Rounding budget of the default atol of check_decrease, in units of eps * max|V|.
_ROUNDING_ULPS = 64.0


@dataclass(frozen=True)
class DecreaseCheck:
    """
    Verdict of ``check_decrease`` on a sampled V(t).

    Attributes
    ----------
    verdict : str
        ``'decrease'`` if no sample-to-sample increase exceeds ``tolerance``, else
        ``'violated'``.
    tolerance : float
        Largest increase of V between two samples that is accepted [same unit as V].
    violations : list of (float, float)
        ``(t[k+1], V[k+1] - V[k])`` for every increase above ``tolerance``.
    max_increase : (float, float)
        ``(t[k+1], V[k+1] - V[k])`` of the largest difference, violation or not (negative when
        V decreases at every sample).
    jumps_down : list of float
        ``t[k+1]`` where contact ends while ``u > 0`` at both samples: the velocity condition
        ended it and V may drop by the Hertz term (Appendix 2). Empty without ``contact``/``u``.
    jumps_up : list of float
        ``t[k+1]`` where contact starts while ``u > 0`` at both samples: a return into contact
        at positive penetration, which the paper argues never happens. Reported, but a
        violation only if the increase exceeds ``tolerance``.

    """

    verdict: str
    tolerance: float
    violations: List[Tuple[float, float]]
    max_increase: Tuple[float, float]
    jumps_down: List[float]
    jumps_up: List[float]

    @property
    def ok(self) -> bool:
        """Whether the verdict is ``'decrease'``."""
        return self.verdict == 'decrease'


def _samples(name: str, values, length: Optional[int] = None) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f'{name} must be a 1-D array of real numbers') from None
    if array.ndim != 1:
        raise ParameterError(f'{name} must be 1-D, got shape {array.shape}')
    if length is None and array.size < 2:
        raise ParameterError(f'{name} must have at least 2 samples, got {array.size}')
    if length is not None and array.size != length:
        raise ParameterError(f'{name} must have the same length as t ({length}), got {array.size}')
    if not np.all(np.isfinite(array)):
        bad = int(np.flatnonzero(~np.isfinite(array))[0])
        raise ParameterError(f'{name} must be finite, got {array[bad]!r} at index {bad}')
    return array


def _flags(name: str, values, length: int) -> np.ndarray:
    array = np.asarray(values)
    if array.ndim != 1 or array.size != length:
        raise ParameterError(
            f'{name} must be 1-D with the same length as t ({length}), got shape {array.shape}')
    if array.dtype != bool:
        if not np.all((array == 0) | (array == 1)):
            raise ParameterError(f'{name} must hold booleans (or 0/1)')
        array = array.astype(bool)
    return array


def check_decrease(t, V, *, rtol: float = 1e-9, atol: Optional[float] = None,
                   contact=None, u=None) -> DecreaseCheck:
    """
    Check that a sampled V(t) never increases by more than a tolerance.

    Every ``dV = V[k+1] - V[k] > tol`` is a violation, with ``tol = atol + rtol * |V[0]|``.

    Parameters
    ----------
    t : array_like
        Sample times [s], 1-D, non-decreasing, at least 2 samples, finite.
    V : array_like
        V at ``t``, same length, finite.
    rtol : float, optional
        Accepted increase per sample relative to ``|V[0]|``; covers the integrator's
        truncation error (a 1e-12 rtol integrator drifts far less than 1e-9 V(0) per sample).
    atol : float, optional
        Absolute part of the tolerance. Default ``64 eps max|V|``: one V sample is a sum of
        five non-negative terms, each from a square of a state that is itself rounded, so it
        carries a rounding error of about ``10 eps max|V|``; a difference of two samples twice
        that. 64 leaves a factor ~3 of headroom and is still ~1e-14 relative, far below any
        physical increase.
    contact : array_like of bool, optional
        Contact flag at each sample; with ``u``, enables the jump report.
    u : array_like, optional
        Penetration ``x1 - x2`` at each sample [m].

    Returns
    -------
    DecreaseCheck
        Verdict, tolerance, violations, largest increase and Appendix-2 jumps.

    Raises
    ------
    ValueError
        On malformed input (the message names the argument), or if only one of ``contact``
        and ``u`` is given.

    """
    t = _samples('t', t)
    V = _samples('V', V, length=t.size)
    if np.any(np.diff(t) < 0.0):
        bad = int(np.flatnonzero(np.diff(t) < 0.0)[0])
        raise ParameterError(f't must be non-decreasing: t[{bad + 1}] = {t[bad + 1]!r} < '
                             f't[{bad}] = {t[bad]!r}')
    rtol = require_real('rtol', rtol)
    if rtol < 0.0:
        raise ParameterError(f'rtol = {rtol!r} must be >= 0')
    if atol is None:
        atol = _ROUNDING_ULPS * EPS * float(np.max(np.abs(V)))
    else:
        atol = require_real('atol', atol)
        if atol < 0.0:
            raise ParameterError(f'atol = {atol!r} must be >= 0')
    tolerance = atol + rtol * abs(float(V[0]))

    increase = np.diff(V)
    violations = [(float(t[k + 1]), float(increase[k]))
                  for k in np.flatnonzero(increase > tolerance)]
    largest = int(np.argmax(increase))
    max_increase = (float(t[largest + 1]), float(increase[largest]))

    if (contact is None) != (u is None):
        missing = 'u' if u is None else 'contact'
        raise ParameterError(f'{missing} must be given too: the jump report needs contact and u')
    jumps_down: List[float] = []
    jumps_up: List[float] = []
    if contact is not None:
        contact = _flags('contact', contact, t.size)
        u = _samples('u', u, length=t.size)
        # Both samples at u > 0: a switch there cannot be the geometric one at u = 0.
        penetrated = (u[:-1] > 0.0) & (u[1:] > 0.0)
        left = contact[:-1] & ~contact[1:] & penetrated
        entered = ~contact[:-1] & contact[1:] & penetrated
        jumps_down = [float(t[k + 1]) for k in np.flatnonzero(left)]
        jumps_up = [float(t[k + 1]) for k in np.flatnonzero(entered)]

    return DecreaseCheck(
        verdict='violated' if violations else 'decrease',
        tolerance=tolerance,
        violations=violations,
        max_increase=max_increase,
        jumps_down=jumps_down,
        jumps_up=jumps_up)


# V has settled once it stays below this fraction of V(0).
SETTLE_FRACTION = 1e-3


def settle_time(t: np.ndarray, V: np.ndarray,
                fraction: float = SETTLE_FRACTION) -> Optional[float]:
    """
    Return the first time from which V stays below ``fraction`` V(0) to the end.

    None if V(0) is not positive or V is not below it at the last sample.
    """
    V0 = float(V[0])
    if not (math.isfinite(V0) and V0 > 0.0):
        return None
    below = V < fraction * V0
    if not below[-1]:
        return None
    above = np.flatnonzero(~below)
    return float(t[above[-1] + 1]) if above.size else float(t[0])
