"""
The contact law of the manipulator and the wall: the condition (7) and the force (4).

One home for the law that the plant's tick, the offline simulation and the analysis use.
(The integrator's right-hand side in ``integrate/contact_stepper.py`` writes the same formula
inline: it is the hot path, evaluated thirteen times per DOP853 step.)
"""

from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.params import PlantParams, require_real
import numpy as np


def _output(value: np.ndarray):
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
    return _output((u >= 0.0) & (1.0 + p * du >= 0.0))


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
    force = plant.H * np.maximum(u, 0.0) ** 1.5 * (1.0 + plant.p * du)
    return _output(np.where(contact, force, 0.0))
