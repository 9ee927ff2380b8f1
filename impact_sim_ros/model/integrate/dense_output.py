"""
States at requested output times, taken from the integrator's exact and DOP853 steps.

``OutputSink`` holds the times and the arrays they fill; the compiled kernel fills them as it
passes (``fill_free``, ``fill_contact``, ``fill_layer``), so that no output sample costs a
call from Python.
"""

from impact_sim_ros.model.integrate.contact_stepper import dense, dense_w
from impact_sim_ros.model.integrate.free_flight import propagate, transition
from impact_sim_ros.model.integrate.jit import njit
import numpy as np


class OutputSink:
    """Collects states at requested (increasing) times while the integrator passes them."""

    def __init__(self, times: np.ndarray):
        self.times = np.ascontiguousarray(times, dtype=float)
        self.states = np.empty((len(self.times), 4))
        self.contact = np.zeros(len(self.times), dtype=np.bool_)
        self.progress = np.zeros(1, dtype=np.int64)  # the kernel's count of filled samples

    @property
    def filled(self) -> int:
        """Return how many of the times have their state."""
        return int(self.progress[0])


# What a call without a sink passes: no times to fill.
NO_TIMES = np.empty(0)
NO_STATES = np.empty((0, 4))
NO_CONTACT = np.zeros(0, dtype=np.bool_)
NO_FILLED = np.zeros(1, dtype=np.int64)


@njit
def fill_free(times, states, contact, filled, lin, x, F0, t_start, t_end):
    """
    Fill the samples in (t_start, t_end] of a free flight from ``x`` at ``t_start``.

    The first is the exact transition to it; uniformly spaced ones after it follow by one
    transition of the spacing each (a rounding error of an ulp per sample, instead of one
    series per sample).
    """
    i = filled[0]
    n = len(times)
    if i >= n or times[i] > t_end:
        return
    K1, C1, inv_m1, k2, c2, inv_m2 = lin
    y = propagate(x, F0, transition(K1, C1, inv_m1, k2, c2, inv_m2, max(times[i] - t_start, 0.0)))
    states[i, 0], states[i, 1], states[i, 2], states[i, 3] = y
    contact[i] = False
    i += 1
    if i < n and times[i] <= t_end:
        delta = times[i] - times[i - 1]
        step = transition(K1, C1, inv_m1, k2, c2, inv_m2, delta)
        while i < n and times[i] <= t_end:
            if abs((times[i] - times[i - 1]) - delta) > 1e-9 * max(delta, 1e-300):
                y = propagate(x, F0, transition(K1, C1, inv_m1, k2, c2, inv_m2,
                                                max(times[i] - t_start, 0.0)))
            else:
                y = propagate(y, F0, step)
            states[i, 0], states[i, 1], states[i, 2], states[i, 3] = y
            contact[i] = False
            i += 1
    filled[0] = i


@njit
def _contd8(row, theta: float):
    """Return a DOP853 interpolant's increment and its theta-derivative at ``theta``."""
    value = 0.0
    slope = 0.0
    one_minus = 1.0 - theta
    # Hairer's contd8: alternate factors theta and (1 - theta), innermost first.
    for i in range(len(row) - 1, -1, -1):
        value += row[i]
        if (len(row) - 1 - i) % 2 == 0:
            slope = slope * theta + value
            value *= theta
        else:
            slope = slope * one_minus - value
            value *= one_minus
    return value, slope


@njit
def fill_contact(times, states, contact, filled, x, new, stages, t_start, h, c):
    """Fill the samples in (t_start, t_start + h] of a DOP853 step in time."""
    i = filled[0]
    n = len(times)
    t_end = t_start + h
    if i >= n or times[i] > t_end:
        return
    rows = dense(x[0], x[1], x[2], x[3], new, stages, h, c)
    while i < n and times[i] <= t_end:
        theta = min(max((times[i] - t_start) / h, 0.0), 1.0)
        for component in range(4):
            states[i, component] = x[component] + _contd8(rows[component], theta)[0]
        contact[i] = True
        i += 1
    filled[0] = i


@njit
def fill_layer(times, states, contact, filled, y, new, stages, w, hw, c, t_base):
    """
    Fill the samples of a DOP853 step in w = sqrt(u) (``contact_stepper.step_w``).

    The step runs from ``t_base + y[4]`` to ``t_base + new[4]``; the time offset is monotonic
    in w, so each sample's fraction of the step is found by Newton on the time interpolant.
    """
    i = filled[0]
    n = len(times)
    if i >= n or times[i] > t_base + new[4]:
        return
    rows = dense_w(y[0], y[1], y[2], y[3], y[4], new, stages, w, hw, c)
    span = new[4] - y[4]
    while i < n and times[i] <= t_base + new[4]:
        target = times[i] - t_base - y[4]
        theta = min(max(target / span, 0.0), 1.0) if span > 0.0 else 1.0
        for _ in range(8):
            value, slope = _contd8(rows[4], theta)
            correction = (value - target) / slope if slope != 0.0 else 0.0
            theta = min(max(theta - correction, 0.0), 1.0)
        for component in range(4):
            states[i, component] = y[component] + _contd8(rows[component], theta)[0]
        contact[i] = True
        i += 1
    filled[0] = i
