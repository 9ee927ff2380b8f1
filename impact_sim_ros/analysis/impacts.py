"""
The contact intervals of a trajectory: start and end between samples, velocities, restitution.

Each entry: start and end (interpolated between samples), approach and rebound velocity,
measured restitution against (A15)/(A16), peak force and penetration, and V's change across it.
"""

from dataclasses import dataclass
from typing import List, Optional, Tuple

from impact_sim_ros.analysis.report import finite_or_none
from impact_sim_ros.model.restitution import restitution_coefficient
import numpy as np


@dataclass(frozen=True)
class Impact:
    """
    One contact interval.

    Times are interpolated between the samples around each contact change: a cubic Hermite
    interpolant of u (u and u' are both recorded) for a change at u = 0, linear in u' for one
    by the velocity condition. Velocities are relative (u' = x1' - x2'); ``v_approach`` > 0 at
    the start, ``v_rebound`` = -u' > 0 at the end. ``dV`` = V(first sample after) - V(last
    sample before), negative when the contact took energy.
    """

    t_start: float
    t_end: float
    v_approach: Optional[float]
    v_rebound: Optional[float]
    e_measured: Optional[float]
    e_predicted: Optional[float]
    peak_force: float
    peak_penetration: float
    dV: Optional[float]
    start_cause: str  # 'penetration', 'velocity' or 'log start'
    end_cause: str  # 'penetration', 'velocity' or 'ongoing'
    samples: int

    @property
    def duration(self) -> float:
        return self.t_end - self.t_start

    @property
    def ongoing(self) -> bool:
        return self.end_cause == 'ongoing'


def _hermite(s, ua, da, ub, db, h):
    """Cubic Hermite interpolant of u on [0, 1] (u' = d) and its time derivative at s."""
    s2, s3 = s * s, s * s * s
    value = ((2 * s3 - 3 * s2 + 1) * ua + (s3 - 2 * s2 + s) * h * da
             + (-2 * s3 + 3 * s2) * ub + (s3 - s2) * h * db)
    slope = ((6 * s2 - 6 * s) * ua / h + (3 * s2 - 4 * s + 1) * da
             + (-6 * s2 + 6 * s) * ub / h + (3 * s2 - 2 * s) * db)
    return value, slope


def _crossings(ta, tb, ua, da, ub, db, p) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Time and u' where contact changes between samples a and b, and whether by penetration.

    Element-wise over arrays, one element per contact change: a change of sign of u is found
    by bisection of the Hermite interpolant (80 halvings, all elements at once), else the
    velocity condition 1 + p u' = 0 is interpolated linearly.
    """
    h = tb - ta
    by_u = ((ua < 0.0) != (ub < 0.0)) & (h > 0.0)
    width = np.where(h > 0.0, h, 1.0)
    low = np.zeros(ta.size)
    high = np.ones(ta.size)
    negative_at_low = ua < 0.0
    for _ in range(80):
        middle = 0.5 * (low + high)
        value, _ = _hermite(middle, ua, da, ub, db, width)
        below = (value < 0.0) == negative_at_low
        low = np.where(below, middle, low)
        high = np.where(below, high, middle)
    s_u = 0.5 * (low + high)
    slope_u = _hermite(s_u, ua, da, ub, db, width)[1]
    wa, wb = 1.0 + p * da, 1.0 + p * db
    same = wa == wb
    s_v = np.where(same, 0.5, wa / np.where(same, 1.0, wa - wb))
    s_v = np.minimum(np.maximum(s_v, 0.0), 1.0)
    t = np.where(by_u, ta + s_u * h, ta + s_v * h)
    slope = np.where(by_u, slope_u, da + s_v * (db - da))
    return t, slope, by_u


def _impacts(t, u, du, contact, fw, V, p) -> List[Impact]:
    n = t.size
    edges = np.diff(contact.astype(np.int8))
    starts = np.flatnonzero(edges == 1) + 1
    stops = np.flatnonzero(edges == -1)
    if contact[0]:
        starts = np.concatenate([[0], starts])
    if contact[-1]:
        stops = np.concatenate([stops, [n - 1]])
    # The changes into contact (sample first - 1 -> first) and out of it (last -> last + 1).
    enter = starts[starts > 0]
    t_in, v_in, u_in = _crossings(t[enter - 1], t[enter], u[enter - 1], du[enter - 1],
                                  u[enter], du[enter], p[enter])
    leave = stops[stops < n - 1]
    t_out, slope_out, u_out = _crossings(t[leave], t[leave + 1], u[leave], du[leave],
                                         u[leave + 1], du[leave + 1], p[leave])
    entering = dict(zip(enter.tolist(), zip(t_in.tolist(), v_in.tolist(), u_in.tolist())))
    leaving = dict(zip(leave.tolist(), zip(t_out.tolist(), slope_out.tolist(),
                                           u_out.tolist())))
    cause = {True: 'penetration', False: 'velocity'}
    impacts = []
    for first, last in zip(starts.tolist(), stops.tolist()):
        if first == 0:
            t_start, v_approach, start_cause = float(t[0]), None, 'log start'
        else:
            t_start, v_approach, penetration = entering[first]
            start_cause = cause[penetration]
        if last == n - 1:
            t_end, v_rebound, end_cause = float(t[-1]), None, 'ongoing'
        else:
            t_end, slope, penetration = leaving[last]
            v_rebound, end_cause = -slope, cause[penetration]
        e_measured = e_predicted = None
        if v_approach is not None and v_approach > 0.0:
            e_predicted = restitution_coefficient(float(p[first]), float(v_approach))
            if v_rebound is not None:
                e_measured = v_rebound / v_approach
        before = V[first - 1] if first > 0 else np.nan
        after = V[last + 1] if last < n - 1 else np.nan
        impacts.append(Impact(
            t_start=float(t_start), t_end=float(t_end),
            v_approach=None if v_approach is None else float(v_approach),
            v_rebound=None if v_rebound is None else float(v_rebound),
            e_measured=None if e_measured is None else float(e_measured),
            e_predicted=e_predicted, peak_force=float(np.max(fw[first:last + 1])),
            peak_penetration=float(np.max(u[first:last + 1])),
            dV=finite_or_none(after - before), start_cause=start_cause, end_cause=end_cause,
            samples=last - first + 1))
    return impacts


def contact_intervals(trajectory, contact: np.ndarray, V: np.ndarray) -> List[Impact]:
    """Return the contact intervals of ``trajectory`` with its ``contact`` flags and ``V``."""
    p = np.concatenate([np.full(s.stop - s.start, s.plant.p) for s in trajectory.segments])
    u = trajectory.x1 - trajectory.x2
    du = trajectory.v1 - trajectory.v2
    return _impacts(trajectory.t, u, du, contact, trajectory.fw, V, p)


def simulation_impacts(result) -> List[Impact]:
    """
    Return the contact intervals of a ``SimulationResult`` of one parameter set.

    The same interpolation as a log's (``contact_intervals``), from the result's samples, its
    contact flags and V; for continuous control too, which a ``Trajectory`` does not take.
    """
    p = np.full(result.t.size, result.scenario.plant.p)
    return _impacts(result.t, result.x1 - result.x2, result.v1 - result.v2, result.contact,
                    result.fw, result.V, p)
