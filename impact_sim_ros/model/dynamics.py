"""
The contact law of the manipulator and the wall: the condition (7) and the force (4).

One home for the law that the plant's tick, the offline simulation and the analysis use.
(The integrator's right-hand side in ``integrate/contact_stepper.py`` writes the same formula
inline: it is the hot path, evaluated thirteen times per DOP853 step.)
"""

import math
from typing import Sequence

from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.params import PlantParams, require_real
import numpy as np


def hertz_force(u, du, H: float, p: float):
    """
    Return the force law (4), ``H u^(3/2) (1 + p u')`` [N], for penetrations ``u >= 0``.

    Written as ``u sqrt(u)``, as the integrator's right-hand side has it, so that the force the
    plant publishes, the simulation's and the analysis's agree to the bit. A float gives a
    float (``math.sqrt``: Python's ``u ** 0.5`` is not correctly rounded), an array an array.
    """
    sqrt = np.sqrt if isinstance(u, np.ndarray) else math.sqrt
    return H * u * sqrt(u) * (1.0 + p * du)


def contact_force_at(x: Sequence[float], plant: PlantParams, contact: bool) -> float:
    """
    Return the contact force at one state ``x`` = (x1, x1', x2, x2') [N], 0 outside contact.

    ``contact`` is the integrator's contact state (7), which carries the phase across a tick;
    the scalar path of the plant's tick, without NumPy's per-call cost. The kernel's sampled
    loop has a compiled copy, ``integrate.tick_law.contact_force_at``: keep the two the same
    operations.
    """
    u = x[0] - x[2]
    if not contact or u <= 0.0:
        return 0.0
    return max(0.0, hertz_force(u, x[1] - x[3], plant.H, plant.p))


def scalar_or_array(value: np.ndarray):
    """Plain Python scalar for 0-d results, the array otherwise."""
    return value.item() if value.ndim == 0 else value


def contact_state(x1, v1, x2, v2, p: float):
    """
    Contact condition (7): ``u >= 0`` and ``u' >= -1/p`` (for ``p = 0``: ``u >= 0``).

    The velocity condition is evaluated as ``1 + p u' >= 0``, the sign of the force factor,
    which needs no division and is void for ``p = 0``.

    Parameters
    ----------
    x1, v1, x2, v2 : array_like
        States (broadcast together) [m, m/s, m, m/s].
    p : float
        Energy-loss parameter [s/m], >= 0.

    Returns
    -------
    numpy.ndarray of bool or bool
        True in contact.

    """
    p = require_real('p', p)
    if p < 0.0:
        raise ParameterError(f'p = {p!r} must be >= 0')
    u = np.asarray(x1, dtype=float) - np.asarray(x2, dtype=float)
    du = np.asarray(v1, dtype=float) - np.asarray(v2, dtype=float)
    return scalar_or_array((u >= 0.0) & (1.0 + p * du >= 0.0))


def contact_force(x1, v1, x2, v2, plant: PlantParams):
    """
    Contact force (4): ``H u^(3/2) (1 + p u')`` in contact (7), else 0 [N].

    Parameters
    ----------
    x1, v1, x2, v2 : array_like
        States (broadcast together) [m, m/s, m, m/s].
    plant : PlantParams
        Supplies H and p.

    Returns
    -------
    numpy.ndarray or float
        fw >= 0.

    """
    u = np.asarray(x1, dtype=float) - np.asarray(x2, dtype=float)
    du = np.asarray(v1, dtype=float) - np.asarray(v2, dtype=float)
    contact = np.asarray(contact_state(x1, v1, x2, v2, plant.p))
    force = hertz_force(np.maximum(u, 0.0), du, plant.H, plant.p)
    return scalar_or_array(np.where(contact, force, 0.0))
