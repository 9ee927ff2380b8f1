"""
The peer method: SciPy's DOP853 with event location on the continuous closed loop.

``solve_ivp(method='DOP853', rtol=..., atol=..., events=...)`` integrates one contact mode at a
time. A single terminal event function ``g = min(u, u' + 1/p)`` (``g = u`` for ``p = 0``) ends
the mode: rising through zero out of contact (the contact begins), falling through zero in
contact (it ends, by penetration or by velocity). solve_ivp is then restarted at the event with
the contact flag toggled, which reaches the right-hand side through ``args``.
"""

from dataclasses import dataclass
import math
from typing import Optional, Tuple

from impact_sim_ros.model.scenario import Scenario
import numpy as np
from scipy.integrate import solve_ivp

# A 20 s run of Table 1 has fewer than 100 contact changes; far more means the restarts loop.
MAX_EVENTS = 100_000
# An event this close to the restart time made no progress: the mode change was spurious.
RESTART_TIME_TOLERANCE = 1e-14
# Consecutive zero-progress events tolerated before the run is declared an event loop.
MAX_ZERO_PROGRESS_EVENTS = 4


@dataclass(frozen=True)
class BaselineResult:
    """
    What a baseline run returns.

    Attributes
    ----------
    final_state : tuple of 4 floats
        (x1, x1', x2, x2') at the end.
    steps : int
        Accepted DOP853 steps, summed over the restarts.
    nfev : int
        Right-hand-side evaluations, including the three per step that the dense output for
        the event check costs.
    events : int
        Contact changes (restarts).
    zero_progress_events : int
        Events at the restart time itself (spurious toggles); 0 in a healthy run.
    t, V : numpy.ndarray or None
        Step points and the Lyapunov function at them, when asked for.

    """

    final_state: Tuple[float, float, float, float]
    steps: int
    nfev: int
    events: int
    zero_progress_events: int
    t: Optional[np.ndarray] = None
    V: Optional[np.ndarray] = None


def _model(scenario: Scenario):
    plant, gains = scenario.plant, scenario.gains
    m1, k1, c1 = plant.m1, plant.k1, plant.c1
    m2, k2, c2 = plant.m2, plant.k2, plant.c2
    H, p = plant.H, plant.p
    Kp, Kv, Kf, xd = gains.Kp, gains.Kv, gains.Kf, gains.xd
    inv_m1, inv_m2 = 1.0 / m1, 1.0 / m2

    def rhs(t, y, contact):
        # Python floats: arithmetic on numpy scalars would make the baseline ~20% slower.
        x1, v1, x2, v2 = y.tolist()
        fw = 0.0
        if contact:
            u = x1 - x2
            if u > 0.0:
                # u * sqrt(u) rather than u ** 1.5: the same value, a cheaper call.
                fw = H * u * math.sqrt(u) * (1.0 + p * (v1 - v2))
        f = -Kp * (x1 - xd) - Kv * v1 - Kf * fw * v1
        return [v1, (-k1 * x1 - c1 * v1 + f - fw) * inv_m1, v2,
                (-k2 * x2 - c2 * v2 + fw) * inv_m2]

    if p > 0.0:
        inv_p = 1.0 / p

        def boundary(t, y, contact):
            return min(y[0] - y[2], y[1] - y[3] + inv_p)
    else:
        def boundary(t, y, contact):
            return y[0] - y[2]

    # One event function per mode, so that no attribute is mutated between restarts.
    def entering(t, y, contact):
        return boundary(t, y, contact)

    def leaving(t, y, contact):
        return boundary(t, y, contact)

    entering.terminal = leaving.terminal = True
    entering.direction = 1.0
    leaving.direction = -1.0
    return rhs, entering, leaving


def _initial_contact(y, p: float) -> bool:
    # As the project's in_contact: on u = 0 the state is in contact when it is entering.
    u, du = y[0] - y[2], y[1] - y[3]
    if 1.0 + p * du < 0.0:
        return False
    return u > 0.0 or (u == 0.0 and du > 0.0)


def lyapunov_xd0(y: np.ndarray, contact: bool, scenario: Scenario) -> np.ndarray:
    """
    V of MODEL.md (8)-(11) with a = 4/5, for xd = 0, at the columns of ``y`` (4, n).

    Written out here rather than taken from the project so that the baseline's figure does
    not depend on the code under test.
    """
    plant, gains = scenario.plant, scenario.gains
    if gains.xd != 0.0:
        raise ValueError('lyapunov_xd0 needs xd = 0')
    x1, v1, x2, v2 = y
    V = ((plant.k1 + gains.Kp) * x1 ** 2 + plant.m1 * v1 ** 2
         + plant.k2 * x2 ** 2 + plant.m2 * v2 ** 2)
    if contact:
        V = V + 0.8 * plant.H * np.maximum(x1 - x2, 0.0) ** 2.5
    return V


def run(scenario: Scenario, duration: float = 20.0, rtol: float = 1e-10,
        atol: Optional[float] = None, with_lyapunov: bool = False) -> BaselineResult:
    """
    Integrate ``scenario``'s continuous closed loop with solve_ivp's DOP853 and events.

    Parameters
    ----------
    scenario : Scenario
        Plant, gains (continuous control law (3)) and initial state.
    duration : float
        Simulated time [s].
    rtol : float
        solve_ivp's rtol.
    atol : float or None
        solve_ivp's atol; None leaves solve_ivp's default (1e-6), as the issue's call does.
    with_lyapunov : bool
        Also return V at every step point (needs xd = 0).

    Returns
    -------
    BaselineResult

    Raises
    ------
    RuntimeError
        On an event loop (more than ``MAX_EVENTS`` events, or repeated events at the restart
        time) or a solver failure.

    """
    rhs, entering, leaving = _model(scenario)
    options = {'rtol': rtol} if atol is None else {'rtol': rtol, 'atol': atol}
    t0 = 0.0
    y = np.array(scenario.initial.as_tuple(), dtype=float)
    contact = _initial_contact(y, scenario.plant.p)
    steps = nfev = events = zero_progress = streak = 0
    times, values = [], []
    if with_lyapunov:
        times.append(np.array([t0]))
        values.append(lyapunov_xd0(y[:, None], contact, scenario))
    while t0 < duration:
        event = leaving if contact else entering
        sol = solve_ivp(rhs, (t0, duration), y, method='DOP853', events=[event],
                        args=(contact,), **options)
        if sol.status < 0:
            raise RuntimeError(f'solve_ivp failed at t = {t0}: {sol.message}')
        steps += len(sol.t) - 1
        nfev += sol.nfev
        if with_lyapunov:
            times.append(sol.t[1:])
            values.append(lyapunov_xd0(sol.y[:, 1:], contact, scenario))
        if sol.status == 1:
            t_event = float(sol.t_events[0][0])
            y = np.array(sol.y_events[0][0], dtype=float)
            events += 1
            if t_event - t0 <= RESTART_TIME_TOLERANCE * max(1.0, abs(t0)):
                zero_progress += 1
                streak += 1
                if streak > MAX_ZERO_PROGRESS_EVENTS:
                    raise RuntimeError(f'event loop at t = {t0}: {streak} events without '
                                       'progress')
            else:
                streak = 0
            if events > MAX_EVENTS:
                raise RuntimeError(f'more than {MAX_EVENTS} events by t = {t_event}')
            t0 = t_event
            contact = not contact
            if with_lyapunov:
                # The state after the toggle, at the same instant: V's jump, if any, shows.
                times.append(np.array([t0]))
                values.append(lyapunov_xd0(y[:, None], contact, scenario))
        else:
            t0 = duration
            y = sol.y[:, -1]
    final = (float(y[0]), float(y[1]), float(y[2]), float(y[3]))
    if with_lyapunov:
        return BaselineResult(final, steps, nfev, events, zero_progress,
                              np.concatenate(times), np.concatenate(values))
    return BaselineResult(final, steps, nfev, events, zero_progress)
