"""
Lyapunov function (8)-(11) of the closed loop, and its derivative (14)/(20).

V is twice the mechanical energy (kinetic, springs k1 and k2, the controller's virtual spring Kp
and the Hertz potential ``Phi(u) = (2/5) H u^(5/2)`` while in contact) measured from the
equilibrium. For ``xd = 0`` the equilibrium is the origin and V is the paper's

    V = (k1+Kp) x1^2 + m1 x1'^2 + k2 x2^2 + m2 x2'^2 + (4/5) H u^(5/2) [contact];

for ``xd != 0`` it is the shifted V of MODEL.md. Both satisfy ``V' = -total`` of
``dissipation`` inside a contact or noncontact phase, and V jumps down by ``2 Phi(u)`` where
contact ends by the velocity condition (Appendix 2).

The functions here are numpy-vectorised and meant for analysis of logged or computed
trajectories; the contact law (4), (7) is ``impact_sim_ros.model.dynamics``. ``simulate`` and
the sweep's metrics evaluate compiled copies of ``lyapunov`` without pre-load (fw* = 0) and of
``dissipation`` (``integrate.sample_law``): keep them the same operations in the same order
(``test/test_sample_law.py`` holds them equal bit for bit).
"""

from dataclasses import dataclass
import math
from typing import Optional

from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.dynamics import scalar_or_array
from impact_sim_ros.model.params import ControllerGains, PlantParams
import numpy as np
from scipy.optimize import brentq

# The weight a of the Hertz term in V; (21) forces a = 4/5.
HERTZ_WEIGHT = 4.0 / 5.0

_EPS = float(np.finfo(float).eps)
_RTOL = 4.0 * _EPS
_XTOL = 1e-300


@dataclass(frozen=True)
class Equilibrium:
    """
    Rest state of the closed loop: (k1+Kp) x1 + fw = Kp xd, k2 x2 = fw, fw = H u^(3/2).

    Attributes
    ----------
    x1, x2 : float
        Rest positions of manipulator and wall [m].
    fw : float
        Contact force at rest [N]; 0 when the set-point does not press into the wall.
    u : float
        ``x1 - x2`` [m]; <= 0 without contact.

    """

    x1: float
    x2: float
    fw: float
    u: float

    @property
    def contact(self) -> bool:
        """Whether the manipulator rests pressed into the wall (fw > 0)."""
        return self.fw > 0.0


@dataclass(frozen=True)
class Dissipation:
    """
    The four non-negative (when (15), (18), (22) hold) terms of -V', (14) and (20).

    Attributes
    ----------
    damping_manipulator : numpy.ndarray
        ``2 (c1 + Kv) x1'^2`` [W].
    damping_wall : numpy.ndarray
        ``2 c2 x2'^2`` [W].
    contact_loss : numpy.ndarray
        ``2 p H u^(3/2) u'^2`` in contact, else 0 [W].
    impact_control : numpy.ndarray
        ``2 Kf fw x1'^2`` [W].

    """

    damping_manipulator: np.ndarray
    damping_wall: np.ndarray
    contact_loss: np.ndarray
    impact_control: np.ndarray

    @property
    def total(self) -> np.ndarray:
        """Sum of the four terms; ``V' = -total``."""
        return (self.damping_manipulator + self.damping_wall + self.contact_loss
                + self.impact_control)


def _stiffness(plant: PlantParams, gains: ControllerGains) -> float:
    stiffness = plant.k1 + gains.Kp
    if not stiffness > 0.0:
        raise ParameterError(
            f'k1 + Kp = {stiffness!r} must be > 0 (condition (13)): otherwise V is not '
            'positive definite and there is no Lyapunov function')
    return stiffness


def equilibrium(plant: PlantParams, gains: ControllerGains) -> Equilibrium:
    """
    Rest state of the closed loop (MODEL.md, "Non-zero set-point").

    Solves ``(k1+Kp) x1 + fw = Kp xd``, ``k2 x2 = fw``, ``fw = H (x1 - x2)^(3/2)`` if
    ``x1 > x2`` else 0, for the penetration ``u = x1 - x2`` with brentq to machine precision.

    Parameters
    ----------
    plant : PlantParams
        Manipulator, wall and contact parameters.
    gains : ControllerGains
        Controller gains and set-point ``xd``.

    Returns
    -------
    Equilibrium
        With ``Kp xd <= 0`` there is no contact: ``x1 = Kp xd / (k1+Kp)``, ``x2 = 0``,
        ``fw = 0``. With ``k2 == 0`` the wall cannot hold a force, so ``fw = 0`` and
        ``x2 = max(x1, 0)``: the wall rests at its origin or, if the set-point pushes, touching
        the manipulator at zero force (with ``x2 = 0`` there V would be negative at u = 0).

    Raises
    ------
    ValueError
        If ``k1 + Kp <= 0`` (condition (13)).

    """
    stiffness = _stiffness(plant, gains)
    push = gains.Kp * gains.xd
    if push <= 0.0:
        x1 = push / stiffness
        return Equilibrium(x1=x1, x2=0.0, fw=0.0, u=x1)
    # Eliminating x1 and x2: F(u) = (k1+Kp) u + H (1 + (k1+Kp)/k2) u^(3/2) - Kp xd = 0,
    # increasing in u >= 0. Each term alone reaches Kp xd at u_lin or u_hertz, so the root lies
    # in [min/2, min] and F has a clear sign at min/4 and 2 min.
    hertz = plant.H * (1.0 + stiffness / plant.k2) if plant.k2 > 0.0 else math.inf
    scale = min(push / stiffness, (push / hertz) ** (2.0 / 3.0))
    if scale == 0.0:
        # k2 = 0, or so small that u* underflows: the wall holds no force, fw* = 0 in doubles.
        x1 = push / stiffness
        return Equilibrium(x1=x1, x2=x1, fw=0.0, u=0.0)

    def residual(u: float) -> float:
        return stiffness * u + hertz * u ** 1.5 - push
    root = brentq(residual, 0.25 * scale, 2.0 * scale, xtol=_XTOL, rtol=_RTOL, maxiter=200)
    fw = plant.H * root ** 1.5
    x2 = fw / plant.k2
    # Not (Kp xd - fw) / (k1+Kp): that difference cancels when the contact carries most of the
    # push, and x1 - x2 would then lose u* in the noise.
    x1 = x2 + root
    # u is stored as the rounded x1 - x2 so that V vanishes exactly at the equilibrium state.
    return Equilibrium(x1=x1, x2=x2, fw=fw, u=x1 - x2)


def positive_power(u: np.ndarray, exponent: float) -> np.ndarray:
    """
    Return ``max(u, 0) ** exponent`` elementwise, the power taken only where u > 0 (or NaN).

    The same values as the expression (0 ** exponent is 0 for exponent > 0), but a trajectory
    is in the wall for a small share of its samples, and a general power costs ten times an
    add: at the 1 kHz output of a sweep's point it was a quarter of the metrics' time.
    """
    u = np.asarray(u, dtype=float)
    out = np.zeros(u.shape)
    inside = ~(u <= 0.0)  # NaN stays NaN, as np.maximum keeps it
    out[inside] = u[inside] ** exponent
    return out


def _hertz_bracket(u: np.ndarray, contact: np.ndarray, hertz: float, rest: float) -> np.ndarray:
    """
    ``Phi(u) [contact] - Phi(u*) - fw* (u - u*)`` for u* = ``rest`` > 0, without cancellation.

    With ``a = sqrt(u)``, ``b = sqrt(u*)`` and ``fw* = H b^3`` the contact branch factors as
    ``H (a - b)^2 (2 a^3 + 4 a^2 b + 6 a b^2 + 3 b^3) / 5`` (>= 0: Phi is convex), and without
    the Hertz term it is ``H b^3 (3/5 b^2 - u)``. Evaluated naively, the difference of the three
    terms near u* would lose every digit and could even come out negative.
    """
    b = math.sqrt(rest)
    in_contact = contact & (u > 0.0)
    a = np.sqrt(np.where(in_contact, u, 0.0))
    # a + b vanishes only outside contact with u* = 0, where the pressed branch is unused.
    total = a + b
    gap = (u - rest) / np.where(total > 0.0, total, 1.0)
    pressed = hertz * gap ** 2 * (((2.0 * a + 4.0 * b) * a + 6.0 * b * b) * a + 3.0 * b ** 3) / 5.0
    released = hertz * b ** 3 * (0.6 * b * b - u)
    return np.where(in_contact, pressed, released)


def lyapunov(x1, v1, x2, v2, contact, plant: PlantParams, gains: ControllerGains,
             equilibrium: Optional[Equilibrium] = None):
    """
    Lyapunov function V, (8)-(11) with a = 4/5, shifted to the equilibrium for xd != 0.

    ``V = (k1+Kp)(x1-x1*)^2 + m1 v1^2 + k2 (x2-x2*)^2 + m2 v2^2
    + 2 [Phi(u) [contact] - Phi(u*) - fw* (u - u*)]`` with ``Phi(u) = (2/5) H max(u, 0)^(5/2)``.
    Only ``Phi(u)`` carries the contact flag: the other two terms of the bracket come from the
    springs' pre-load at the equilibrium and are there in both phases. Without contact at rest
    (``fw* = 0``, e.g. ``xd = 0``) this is the paper's V evaluated term by term.

    Parameters
    ----------
    x1, v1, x2, v2 : array_like
        States (broadcast together) [m, m/s, m, m/s].
    contact : array_like of bool
        Contact flag of each state, as the simulation had it (see ``contact_state``); it
        matters only where ``u > 0``.
    plant : PlantParams
        Plant parameters.
    gains : ControllerGains
        Controller gains and set-point.
    equilibrium : Equilibrium, optional
        Precomputed ``equilibrium(plant, gains)``; computed when omitted.

    Returns
    -------
    numpy.ndarray or float
        V [J, twice the energy], a float for scalar inputs.

    Raises
    ------
    ValueError
        If ``k1 + Kp <= 0`` (condition (13)).

    Notes
    -----
    V >= 0 in contact and wherever ``u <= 0``. With ``fw* > 0`` and a velocity-ended contact
    (``u > 0``, ``u' < -1/p``) V is bounded below by
    ``m1 m2 / (m1 + m2) / p^2 - fw*^2 (1/(k1+Kp) + 1/k2) - 2 Phi(u*)``, positive unless the
    set-point presses very hard.

    """
    stiffness = _stiffness(plant, gains)
    rest = _equilibrium_of(plant, gains) if equilibrium is None else equilibrium
    x1 = np.asarray(x1, dtype=float)
    v1 = np.asarray(v1, dtype=float)
    x2 = np.asarray(x2, dtype=float)
    v2 = np.asarray(v2, dtype=float)
    contact = np.asarray(contact, dtype=bool)
    u = x1 - x2
    quadratic = (stiffness * (x1 - rest.x1) ** 2 + plant.m1 * v1 ** 2
                 + plant.k2 * (x2 - rest.x2) ** 2 + plant.m2 * v2 ** 2)
    if rest.fw > 0.0:
        hertz = 2.0 * _hertz_bracket(u, contact, plant.H, rest.u)
    else:
        # u* <= 0 and fw* = 0: the bracket is Phi(u) alone, as in the paper.
        hertz = np.where(contact, HERTZ_WEIGHT * plant.H * positive_power(u, 2.5), 0.0)
    return scalar_or_array(quadratic + hertz)


def dissipation(v1, v2, u, du, fw, contact, plant: PlantParams,
                gains: ControllerGains) -> Dissipation:
    """
    Terms of ``-V'`` along a trajectory, (14) noncontact and (20) contact.

    Parameters
    ----------
    v1, v2 : array_like
        Velocities x1', x2' [m/s].
    u, du : array_like
        Penetration ``x1 - x2`` [m] and its rate [m/s].
    fw : array_like
        Contact force as the controller saw it [N] (0 outside contact).
    contact : array_like of bool
        Contact flag.
    plant : PlantParams
        Plant parameters.
    gains : ControllerGains
        Controller gains.

    Returns
    -------
    Dissipation
        Arrays broadcast from the inputs; ``V' = -Dissipation.total``.

    """
    v1 = np.asarray(v1, dtype=float)
    v2 = np.asarray(v2, dtype=float)
    u = np.asarray(u, dtype=float)
    du = np.asarray(du, dtype=float)
    fw = np.asarray(fw, dtype=float)
    contact = np.asarray(contact, dtype=bool)
    loss = 2.0 * plant.p * plant.H * positive_power(u, 1.5) * du ** 2
    return Dissipation(
        damping_manipulator=np.asarray(2.0 * (plant.c1 + gains.Kv) * v1 ** 2),
        damping_wall=np.asarray(2.0 * plant.c2 * v2 ** 2),
        contact_loss=np.asarray(np.where(contact, loss, 0.0)),
        impact_control=np.asarray(2.0 * gains.Kf * fw * v1 ** 2))


_equilibrium_of = equilibrium
