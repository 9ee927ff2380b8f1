"""
Event-located integration of the manipulator-wall dynamics over an interval.

Noncontact stretches are propagated exactly (``free_flight``); contact stretches are integrated
by an adaptive DOP853 (``contact_stepper``). Every change of the contact condition (7), by
penetration (u = 0) or by velocity (u' = -1/p), is located by root finding and the force law is
switched there, so no step ever straddles the kink of u^(3/2):

- entering contact: a root of the exact solution's Taylor polynomial, to the last ulp;
- leaving contact: a safeguarded Newton iteration on the length of one real DOP853 step, to
  ``EVENT_TIME_TOLERANCE``.

Every call does bounded work: it raises ``IntegrationError`` when it would need more than
``Integrator.max_steps`` steps (a plant far too stiff for the interval, checked up front for the
free flight) or when the state leaves the floating-point range, instead of looping for ever or
returning NaN.
"""

from dataclasses import dataclass
import math
from typing import List, Optional, Sequence, Tuple

from impact_sim_ros.errors import IntegrationError, ParameterError
from impact_sim_ros.model.integrate.contact_stepper import (
    derivative, derivative_w, step, step_w, StepConstants)
from impact_sim_ros.model.integrate.dense_output import OutputSink
from impact_sim_ros.model.integrate.events import (
    ContactEvent, exit_cause, exit_function, exit_slope, may_touch)
from impact_sim_ros.model.integrate.free_flight import (
    first_contact, FreeFlight, INTERVAL_PHASE, linear_key)
from impact_sim_ros.model.params import ControllerGains, PlantParams

State = Tuple[float, float, float, float]

EVENT_TIME_TOLERANCE = 1e-13  # s; the issue asks for 1e-9 s
_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.9, 0.2, 10.0
_ERROR_EXPONENT = -1.0 / 8.0  # DOP853's error estimator is of order 7
# Steps (free-flight intervals, accepted and rejected contact steps) one ``advance`` may take
# by default: minutes of work, far above any run of the valid model seen, yet finite.
MAX_STEPS_PER_CALL = 10_000_000
# DOP853's tolerances inside contact unless a caller gives others: those of the plant node,
# the offline simulation and (the bound of its integrator term) the log analysis.
DEFAULT_RTOL = 1e-10
DEFAULT_ATOL = 1e-13  # m, m/s
_MAX_SWITCHES_IN_PLACE = 16
# Halvings of a free-flight interval whose Taylor expansion disagrees with the exact solution;
# 2^-200 of an interval is below any time that can still be added to t.
_MAX_HALVINGS = 200
# The w stepper crosses the part of a contact with u below this fraction of its peak.
LAYER_FRACTION = 0.1


def body_rate(inv_m: float, k: float, c: float) -> float:
    """
    Return the fastest rate of one free body, max(sqrt(|k|/m), |c|/m) [1/s] (inf on overflow).

    It is what bounds a free-flight interval (``FreeFlight.max_interval``): the modulus of an
    underdamped pair of eigenvalues is sqrt(k/m), an overdamped body's fast rate is below c/m
    (and with k < 0, an unstable loop, within a factor 2 of the bound).
    """
    if inv_m == math.inf:
        return math.inf
    return max(math.sqrt(abs(k) * inv_m), abs(c) * inv_m)


def _free_rate(c: StepConstants) -> float:
    return max(body_rate(c.inv_m1, c.K1, c.C1), body_rate(c.inv_m2, c.k2, c.c2))


def free_flight_problem(plant: PlantParams, interval: float, max_steps: int) -> Optional[str]:
    """
    Say why the free flight of ``plant`` cannot cross ``interval`` seconds in ``max_steps``.

    A free-flight step spans at most ``INTERVAL_PHASE`` / rate of the faster body, so a body
    whose rate is huge (a tiny mass, a huge spring or damper) needs that many exact steps per
    interval. Returns None when the steps fit, else a message naming the body's parameters
    and the rate they must stay below.
    """
    limit = INTERVAL_PHASE * max_steps / interval
    for body, m, k, c in (('manipulator', 'm1', 'k1', 'c1'), ('wall', 'm2', 'k2', 'c2')):
        values = {name: getattr(plant, name) for name in (m, k, c)}
        rate = body_rate(1.0 / values[m], values[k], values[c])
        if rate > limit:
            given = ', '.join(f'{name} = {value!r}' for name, value in values.items())
            return (f'{given}: the {body} moves at a rate max(sqrt({k}/{m}), {c}/{m}) = '
                    f'{rate:.3g} 1/s, must be <= {limit:.3g} 1/s (one exact free-flight step '
                    f'spans at most {INTERVAL_PHASE} / rate; at most {max_steps} steps per '
                    f'{interval:g} s)')
    return None


def sampled_constants(plant: PlantParams, force: float) -> StepConstants:
    """Right-hand-side constants with the input force ``force`` held (what a ROS tick does)."""
    return StepConstants(F0=force, K1=plant.k1, C1=plant.c1, Kf=0.0, inv_m1=1.0 / plant.m1,
                         k2=plant.k2, c2=plant.c2, inv_m2=1.0 / plant.m2, H=plant.H, p=plant.p)


def continuous_constants(plant: PlantParams, gains: ControllerGains) -> StepConstants:
    """Right-hand-side constants of the closed loop with the control law (3) in continuous time."""
    return StepConstants(F0=gains.Kp * gains.xd, K1=plant.k1 + gains.Kp, C1=plant.c1 + gains.Kv,
                         Kf=gains.Kf, inv_m1=1.0 / plant.m1, k2=plant.k2, c2=plant.c2,
                         inv_m2=1.0 / plant.m2, H=plant.H, p=plant.p)


@dataclass
class IntegratorStats:
    """Work counters, for benchmarks and diagnostics."""

    contact_steps: int = 0
    rejected_steps: int = 0
    free_intervals: int = 0
    events: int = 0


class Integrator:
    """
    Advances the plant over intervals with event location; keeps only step-size memory.

    Parameters
    ----------
    rtol, atol : float
        DOP853's local error tolerances inside contact (relative, and absolute in m and m/s).
        Free flight is exact whatever they are.
    max_steps : int
        Steps one ``advance`` may take (attribute of the same name, may be changed later);
        more raise ``IntegrationError``.

    """

    def __init__(self, rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL,
                 max_steps: int = MAX_STEPS_PER_CALL):
        if not (math.isfinite(rtol) and rtol > 0.0):
            raise ParameterError(f'rtol = {rtol!r} must be finite and > 0')
        if not (math.isfinite(atol) and atol > 0.0):
            raise ParameterError(f'atol = {atol!r} must be finite and > 0')
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ParameterError(f'max_steps = {max_steps!r} must be an integer >= 1')
        self.rtol = rtol
        self.atol = atol
        self.max_steps = max_steps
        self._steps_left = max_steps
        self.stats = IntegratorStats()
        self._flight: Optional[FreeFlight] = None
        self._h: Optional[float] = None
        # First w step as a fraction of the layer, learnt from the last layer crossed.
        self._layer_step_fraction = 0.25

    def reset(self) -> None:
        """Forget the step-size memory, so that a rerun repeats the same steps."""
        self._h = None

    def flight(self, c: StepConstants) -> FreeFlight:
        """Get the exact free-flight propagator for these constants (rebuilt when they change)."""
        if self._flight is None or self._flight.key != linear_key(c):
            self._flight = FreeFlight(c)
        return self._flight

    def advance(self, x: Sequence[float], contact: bool, t0: float, t1: float,
                c: StepConstants, sink: Optional[OutputSink] = None,
                events: Optional[List[ContactEvent]] = None,
                trace: Optional[list] = None) -> Tuple[State, bool]:
        """
        Integrate from ``(t0, x)`` to ``t1`` with the constants ``c`` held.

        Parameters
        ----------
        x : sequence of 4 floats
            State (x1, x1', x2, x2') at ``t0``.
        contact : bool
            Whether the state is in contact (``in_contact`` gives it for a fresh state).
        t0, t1 : float
            Start and end time [s].
        c : StepConstants
            Right-hand-side constants, held over the interval.
        sink : OutputSink, optional
            Receives the states at its times in (t0, t1].
        events : list, optional
            ``ContactEvent`` s are appended to it.
        trace : list, optional
            Every step end is appended as ``(t, state, contact)``.

        Returns
        -------
        (state, contact)
            At ``t1``.

        Raises
        ------
        IntegrationError
            When the interval needs more than ``max_steps`` steps, or the state is or becomes
            non-finite (values beyond the floating-point range).

        """
        x = tuple(float(value) for value in x)
        t = float(t0)
        self._check_finite(x, t, 'at the start')
        self._steps_left = self.max_steps
        stalled = 0
        while True:
            if t >= t1:
                return x, contact
            before, start = t, x
            if contact:
                x, t, contact = self._contact(x, t, t1, c, sink, events, trace)
            else:
                x, t, contact = self._free(x, t, t1, c, sink, events, trace)
            self._check_finite(x, t, f'after t = {float(before)!r} s (from {start})')
            # Mode switches that do not move time on would loop for ever: fail loudly instead.
            stalled = stalled + 1 if t == before else 0
            if stalled > _MAX_SWITCHES_IN_PLACE:
                raise IntegrationError(f'the contact condition switches without progress at '
                                       f't = {float(t)!r} s, state {x}')

    @staticmethod
    def _check_finite(x, t, where: str) -> None:
        if not (math.isfinite(t) and all(math.isfinite(value) for value in x)):
            raise IntegrationError(f'the state is not finite {where}: t = {float(t)!r} s, '
                                   f'state {x}; the values left the floating-point range')

    def _spend(self, t: float) -> None:
        """Count one step; raise ``IntegrationError`` when the call's budget is used up."""
        self._steps_left -= 1
        if self._steps_left < 0:
            raise IntegrationError(
                f'more than {self.max_steps} steps in one interval, stopped at '
                f't = {float(t)!r} s: the contact is too stiff for the floating-point '
                'resolution of the state')

    def _event(self, events, t, entering, cause, x):
        self.stats.events += 1
        if events is not None:
            events.append(ContactEvent(t=t, entering=entering, cause=cause, state=x))

    def _free(self, x, t, t1, c, sink, events, trace):
        # Up front: a plant this stiff would spend the whole budget before failing.
        rate = _free_rate(c)
        needed = (t1 - t) * rate / INTERVAL_PHASE
        if needed > self._steps_left:
            raise IntegrationError(
                f'the free flight from t = {float(t)!r} s to {float(t1)!r} s needs about '
                f'{needed:.3g} steps, more than the {self.max_steps} of one call: the plant is '
                f'too stiff (fastest '
                f'rate {rate:.3g} 1/s)')
        flight = self.flight(c)
        F0 = c.F0
        p = c.p
        while t < t1:
            self._spend(t)
            tau = min(flight.max_interval, t1 - t)
            to_end = tau == t1 - t
            new = flight.propagate(x, F0, tau)
            if may_touch(x, new):
                expansion = flight.taylor(x, F0)
                halvings = 0
                while not expansion.is_accurate(new, tau):
                    halvings += 1
                    if halvings > _MAX_HALVINGS:
                        raise IntegrationError(
                            f'the free flight from t = {float(t)!r} s, state {x}, has no accurate '
                            'Taylor expansion on any interval: the values are beyond the '
                            'floating-point range')
                    tau *= 0.5
                    to_end = False
                    new = flight.propagate(x, F0, tau)
                offset = first_contact(expansion, p, tau)
                if offset is not None:
                    offset = float(offset)  # a NumPy scalar would slow every later step
                    contact_state = expansion.state(offset)
                    t_event = t + offset
                    if sink is not None:
                        sink.free(flight, x, F0, t, t_event)
                    if trace is not None:
                        trace.append((t_event, contact_state, False))
                    u = contact_state[0] - contact_state[2]
                    cause = 'velocity' if u > 0.0 else 'penetration'
                    self._event(events, t_event, True, cause, contact_state)
                    self._h = None
                    return contact_state, t_event, True
            if sink is not None:
                sink.free(flight, x, F0, t, t1 if to_end else t + tau)
            x = new
            t = t1 if to_end else t + tau
            self.stats.free_intervals += 1
            if trace is not None:
                trace.append((t, x, False))
        return x, t, False

    def _initial_step(self, x, c: StepConstants) -> float:
        # Hertz contact duration for the approach speed: the time scale of the whole contact.
        inv_mass = c.inv_m1 + c.inv_m2
        speed = max(abs(x[1] - x[3]), 1e-9)
        scale = inv_mass * inv_mass * c.H * c.H * speed
        if scale == 0.0:
            return math.inf  # H below 1e-150: a contact too soft to have a time scale
        duration = (1.0 / scale) ** 0.2
        return duration / 50.0

    def _contact(self, x, t, t1, c, sink, events, trace):
        rtol, atol, p = self.rtol, self.atol, c.p
        d = derivative(*x, c)
        h = self._h
        layer_allowed = True
        while t < t1:
            self._spend(t)
            u, du = x[0] - x[2], x[1] - x[3]
            depth = _layer_depth(x, d, c)
            if not math.isfinite(depth):
                raise IntegrationError(
                    f'the contact at t = {float(t)!r} s, state {x}, has no finite depth: the '
                    'values are beyond the floating-point range')
            if layer_allowed and u < depth:
                x, t, contact, h_layer = self._layer(x, t, t1, c, depth, sink, events, trace)
                if not contact or t >= t1:
                    return x, t, contact
                d = derivative(*x, c)
                if h is None:
                    h = h_layer
                layer_allowed = False
                continue
            if h is None:
                h = self._initial_step(x, c)
            remaining = t1 - t
            clipped = h >= remaining
            h_step = remaining if clipped else h
            if not t + h_step > t:
                raise IntegrationError(
                    f'the contact step fell to h = {h_step!r} s at t = {float(t)!r} s, state {x}, '
                    'without an acceptable step: the contact is beyond the floating-point '
                    'resolution')
            new, d_new, error, stages = step(*x, *d, h_step, c, rtol, atol)
            u_new = new[0] - new[2]
            if depth > 0.0 and new[1] - new[3] < 0.0 and u_new < 0.5 * depth:
                # The step would pass through the boundary layer: end it inside the layer
                # instead, where the w stepper takes over.
                self.stats.rejected_steps += 1
                h = min(0.5 * h_step, max(u - 0.75 * depth, 0.0) / max(-du, 1e-300))
                if h > 1e-9 * h_step:
                    continue
                h = 0.5 * h_step
            if exit_function(new, p) < 0.0:
                located = self._locate_exit(x, d, h_step, c)
                if located is None:
                    # Too long a step to the exit for the tolerance: shorten and go on.
                    h = h_step * _MIN_FACTOR
                    self.stats.rejected_steps += 1
                    continue
                tau, new, d_new, stages = located
                if sink is not None and tau > 0.0:
                    sink.contact_step(x, new, stages, t, tau, c)
                t_event = t + tau
                if trace is not None:
                    trace.append((t_event, new, True))
                self.stats.contact_steps += 1
                self._event(events, t_event, False, exit_cause(new, p), new)
                self._h = None
                return new, t_event, False
            if not error <= 1.0:
                # A NaN error (a trial step that overflowed) is refined like a large one.
                h = h_step * (max(_MIN_FACTOR, _SAFETY * error ** _ERROR_EXPONENT)
                              if math.isfinite(error) else _MIN_FACTOR)
                self.stats.rejected_steps += 1
                continue
            if sink is not None:
                sink.contact_step(x, new, stages, t, h_step, c)
            self.stats.contact_steps += 1
            t = t1 if clipped else t + h_step
            x, d = new, d_new
            if trace is not None:
                trace.append((t, x, True))
            layer_allowed = True
            factor = _MAX_FACTOR if error == 0.0 else min(
                _MAX_FACTOR, max(_MIN_FACTOR, _SAFETY * error ** _ERROR_EXPONENT))
            # A step cut short by the interval's end says little about the next one.
            h = max(h, h_step * factor) if clipped else h_step * factor
        self._h = h
        return x, t, True

    def _layer(self, x, t, t1, c, depth, sink, events, trace):
        """
        Integrate across the boundary layer in w = sqrt(u) (``contact_stepper.step_w``).

        Entering (u' > 0) it goes up to w = sqrt(depth); leaving, down to w = 0, which is the
        contact's end. It stops early at ``t1``, at a velocity-condition exit, or where u'
        loses half of its value (the w stepper needs u' away from zero).

        Returns
        -------
        (state, t, contact, time step hint or None)

        """
        rtol, atol, p = self.rtol, self.atol, c.p
        du0 = x[1] - x[3]
        w = math.sqrt(max(x[0] - x[2], 0.0))
        w_end = math.sqrt(depth) if du0 > 0.0 else 0.0
        y = (x[0], x[1], x[2], x[3], 0.0)
        dy = derivative_w(x[0], x[1], x[2], x[3], w, c)
        hw = (w_end - w) * self._layer_step_fraction
        t_limit = t1 - t
        minimum = 1e-9 * abs(w_end - w)
        first_step = True
        while w != w_end:
            self._spend(t + y[4])
            if abs(hw) >= abs(w_end - w):
                hw = w_end - w
            new, d_new, error, stages = step_w(*y, *dy, w, hw, c, rtol, atol)
            du = new[1] - new[3]
            if du * du0 <= 0.0 or abs(du) < 0.5 * abs(du0) or not math.isfinite(error):
                hw *= 0.5
                self.stats.rejected_steps += 1
                if abs(hw) < minimum:
                    break  # u' is slowing down too much: the time stepper continues
                continue
            crossed_limit = new[4] > t_limit
            velocity_exit = p > 0.0 and 1.0 + p * du < 0.0
            if crossed_limit or velocity_exit:
                located = self._locate_in_layer(y, dy, w, hw, c, t_limit if crossed_limit
                                                else None)
                if located is None:
                    hw *= _MIN_FACTOR
                    self.stats.rejected_steps += 1
                    continue
                h_hit, new, d_new, stages, at_limit = located
                self._layer_output(sink, trace, y, new, stages, w, h_hit, c, t)
                state = new[:4]
                if at_limit:
                    return state, t1, True, None
                t_event = t + new[4]
                self._event(events, t_event, False, 'velocity', state)
                self._h = None
                return state, t_event, False, None
            if error > 1.0:
                hw *= max(_MIN_FACTOR, _SAFETY * error ** _ERROR_EXPONENT)
                self.stats.rejected_steps += 1
                continue
            self._layer_output(sink, trace, y, new, stages, w, hw, c, t)
            if first_step:
                self._layer_step_fraction = min(1.0, max(0.02, hw / (w_end - w)))
                first_step = False
            w = w_end if hw == w_end - w else w + hw
            y, dy = new, d_new
            factor = _MAX_FACTOR if error == 0.0 else min(
                _MAX_FACTOR, max(_MIN_FACTOR, _SAFETY * error ** _ERROR_EXPONENT))
            hw *= factor
        state = y[:4]
        t_now = t + y[4]
        if w == w_end and du0 < 0.0:
            self._event(events, t_now, False, 'penetration', state)
            self._h = None
            return state, t_now, False, None
        # Hand over to the time stepper with a step of the layer's own duration.
        return state, t_now, True, max(y[4], 1e-12)

    def _layer_output(self, sink, trace, y, new, stages, w, hw, c, t_base):
        self.stats.contact_steps += 1
        if sink is not None:
            sink.layer_step(y, new, stages, w, hw, c, t_base)
        if trace is not None:
            trace.append((t_base + new[4], new[:4], True))

    def _locate_in_layer(self, y, dy, w, hw, c, tau_target):
        """
        Step length in w, within (0, hw], to the time ``tau_target`` or, if None, to 1 + p u' = 0.

        Returns ``(h, new, derivative, stages, at_time_target)``, or None when that step is
        too long for the tolerance.
        """
        rtol, atol, p = self.rtol, self.atol, c.p

        def g(state, slope):
            if tau_target is not None:
                return state[4] - tau_target, slope[4]
            return 1.0 / p + (state[1] - state[3]), slope[1] - slope[3]

        lo, hi = 0.0, hw
        value, _ = g(y, dy)
        h = hw
        new, d_new, error, stages = step_w(*y, *dy, w, h, c, rtol, atol)
        value, slope = g(new, d_new)
        for _ in range(100):
            candidate = h - value / slope if slope != 0.0 else 0.5 * (lo + hi)
            if not (min(lo, hi) < candidate < max(lo, hi)):
                candidate = 0.5 * (lo + hi)
            previous, h = h, candidate
            new, d_new, error, stages = step_w(*y, *dy, w, h, c, rtol, atol)
            value, slope = g(new, d_new)
            # Before the target, the function has the sign it has at the layer's start.
            if (value < 0.0) == (tau_target is not None):
                lo = h
            else:
                hi = h
            if abs(h - previous) <= 1e-15 * abs(hw) or abs(hi - lo) <= 1e-15 * abs(hw):
                break
        if error > 1.0:
            return None
        return h, new, d_new, stages, tau_target is not None

    def _locate_exit(self, x, d, h, c):
        """
        Find the length tau in [0, h] of the step from ``x`` that ends on the contact boundary.

        Returns None when the step to the boundary is too long for the error tolerance.
        """
        rtol, atol, p = self.rtol, self.atol, c.p

        def trial(tau):
            return step(*x, *d, tau, c, rtol, atol)

        lo, hi = 0.0, h
        g_lo = exit_function(x, p)
        if g_lo <= 0.0:
            # Contact just began on the boundary: find any point of the step still inside.
            probe = h
            for _ in range(60):
                probe *= 0.5
                g_probe = exit_function(trial(probe)[0], p)
                if g_probe > 0.0:
                    lo, g_lo = probe, g_probe
                    break
                hi = probe
            else:
                # A grazing touch: the contact ends where it began.
                new, d_new, _, stages = trial(0.0)
                return 0.0, x, d, stages
        new, d_new, error, stages = trial(hi)
        g = exit_function(new, p)
        tau = hi
        for _ in range(100):
            slope = exit_slope(new, d_new, p)
            candidate = tau - g / slope if slope != 0.0 else 0.5 * (lo + hi)
            if not lo < candidate < hi:
                candidate = 0.5 * (lo + hi)
            previous = tau
            tau = candidate
            new, d_new, error, stages = trial(tau)
            g = exit_function(new, p)
            if g > 0.0:
                lo = tau
            else:
                hi = tau
            if abs(tau - previous) <= EVENT_TIME_TOLERANCE or hi - lo <= EVENT_TIME_TOLERANCE:
                break
        if g > 0.0:
            # End on the outside of the boundary so the new mode is consistent with the state.
            tau = hi
            new, d_new, error, stages = trial(tau)
        if error > 1.0:
            return None
        return tau, new, d_new, stages


def _layer_depth(x: Sequence[float], d: Sequence[float], c: StepConstants) -> float:
    """
    Depth of the boundary layer that the w stepper crosses, or 0 where it does not apply.

    Half the peak penetration that the relative motion's energy reaches (springs and losses
    neglected), provided u' changes by less than a quarter across the layer.
    """
    du = x[1] - x[3]
    if du == 0.0:
        return 0.0
    u = max(x[0] - x[2], 0.0)
    inv_mass = c.inv_m1 + c.inv_m2
    peak = (u * u * math.sqrt(u) + 1.25 * du * du / (inv_mass * c.H)) ** 0.4
    depth = LAYER_FRACTION * peak
    relative_acceleration = abs(d[1] - d[3])
    if relative_acceleration * depth > 0.25 * du * du:
        return 0.0
    return depth
