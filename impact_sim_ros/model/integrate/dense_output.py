"""States at requested output times, taken from the integrator's exact and DOP853 steps."""

from impact_sim_ros.model.integrate.contact_stepper import dense, dense_w, StepConstants
from impact_sim_ros.model.integrate.free_flight import FreeFlight
import numpy as np


class OutputSink:
    """Collects states at requested times while the integrator passes them."""

    def __init__(self, times: np.ndarray):
        self.times = np.asarray(times, dtype=float)
        self.states = np.empty((len(self.times), 4))
        self.contact = np.zeros(len(self.times), dtype=bool)
        self.filled = 0

    def _upto(self, t_end: float) -> int:
        return int(np.searchsorted(self.times, t_end, side='right'))

    def free(self, flight: FreeFlight, x, F0: float, t_start: float, t_end: float) -> None:
        end = self._upto(t_end)
        if end > self.filled:
            offsets = self.times[self.filled:end] - t_start
            self.states[self.filled:end] = flight.sample(x, F0, np.maximum(offsets, 0.0))
            self.filled = end

    def contact_step(self, x, new, stages, t_start: float, h: float, c: StepConstants) -> None:
        end = self._upto(t_start + h)
        if end > self.filled:
            coefficients = np.array(dense(*x, new, stages, h, c))
            theta = np.clip((self.times[self.filled:end] - t_start) / h, 0.0, 1.0)
            values, _ = _contd8(coefficients, theta)
            self.states[self.filled:end] = values + np.asarray(x)
            self.contact[self.filled:end] = True
            self.filled = end

    def layer_step(self, y, new, stages, w: float, hw: float, c: StepConstants,
                   t_base: float) -> None:
        end = self._upto(t_base + new[4])
        if end > self.filled:
            coefficients = np.array(dense_w(*y, new, stages, w, hw, c))
            target = self.times[self.filled:end] - t_base - y[4]
            span = new[4] - y[4]
            theta = np.clip(target / span, 0.0, 1.0) if span > 0.0 else np.ones_like(target)
            # The time offset is monotonic in w: Newton on the interpolant's time component.
            for _ in range(8):
                value, slope = _contd8(coefficients[4:5], theta)
                correction = np.where(slope[:, 0] != 0.0,
                                      (value[:, 0] - target) / slope[:, 0], 0.0)
                theta = np.clip(theta - correction, 0.0, 1.0)
            values, _ = _contd8(coefficients[:4], theta)
            self.states[self.filled:end] = values + np.asarray(y[:4])
            self.contact[self.filled:end] = True
            self.filled = end


def _contd8(coefficients: np.ndarray, theta: np.ndarray):
    """
    Evaluate DOP853 interpolants (rows: components) and their theta-derivatives at ``theta``.

    Returns increments from the step's start, shape (len(theta), components), twice.
    """
    values = np.zeros((len(theta), len(coefficients)))
    slopes = np.zeros_like(values)
    one_minus = 1.0 - theta
    for i, column in enumerate(coefficients.T[::-1]):
        values += column
        if i % 2 == 0:
            slopes = slopes * theta[:, None] + values
            values *= theta[:, None]
        else:
            slopes = slopes * one_minus[:, None] - values
            values *= one_minus[:, None]
    return values, slopes
