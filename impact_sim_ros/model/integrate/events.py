"""
The contact condition (7) and its changes: where contact starts, where it ends, and why.

The tests of the condition are compiled (``jit.njit``): the integrator's kernel calls them at
every step.
"""

from typing import NamedTuple, Sequence, Tuple

from impact_sim_ros.model.integrate.jit import njit

State = Tuple[float, float, float, float]
# Why contact changes, as the kernel codes it: an index into CAUSES.
PENETRATION, VELOCITY = 0, 1
CAUSES = ('penetration', 'velocity')


class ContactEvent(NamedTuple):
    """A change of the contact condition, located in time (a tuple: cheap to make by the 1000)."""

    t: float
    entering: bool
    cause: str  # 'penetration' (u = 0) or 'velocity' (u' = -1/p)
    state: State


@njit
def in_contact(x: Sequence[float], p: float) -> bool:
    """
    Tell whether the contact condition (7) holds at a state.

    On the boundary u = 0 the state counts as in contact when it is entering (u' > 0): that is
    where the force law takes over.
    """
    u = x[0] - x[2]
    du = x[1] - x[3]
    if 1.0 + p * du < 0.0:
        return False
    return u > 0.0 or (u == 0.0 and du > 0.0)


@njit
def exit_function(x: Sequence[float], p: float) -> float:
    """Return a function positive in contact: the first of u and 1/p + u' to reach 0 ends it."""
    u = x[0] - x[2]
    if p > 0.0:
        return min(u, 1.0 / p + (x[1] - x[3]))
    return u


@njit
def exit_slope(x: Sequence[float], dx: Sequence[float], p: float) -> float:
    """Return the time derivative of ``exit_function`` at ``x``, whose derivative is ``dx``."""
    u = x[0] - x[2]
    if p > 0.0 and 1.0 / p + (x[1] - x[3]) < u:
        return dx[1] - dx[3]
    return dx[0] - dx[2]


@njit
def exit_cause(x: Sequence[float], p: float) -> int:
    """Return why contact ends at ``x``: ``VELOCITY`` (u' = -1/p) or ``PENETRATION`` (u = 0)."""
    u = x[0] - x[2]
    if p > 0.0 and u > 0.0 and 1.0 / p + (x[1] - x[3]) <= u:
        return VELOCITY
    return PENETRATION


@njit
def may_touch(a: Sequence[float], b: Sequence[float]) -> bool:
    """Whether contact may start between two free-flight states of one short interval."""
    ua = a[0] - a[2]
    ub = b[0] - b[2]
    if ua >= 0.0 or ub >= 0.0:
        return True
    # u has a maximum inside: it may graze zero between the two samples.
    return a[1] - a[3] > 0.0 and b[1] - b[3] < 0.0
