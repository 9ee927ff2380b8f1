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

The loop is compiled (``jit.njit``): ``advance_kernel`` and its phases run as machine code
with the state as float tuples; ``Integrator`` checks the input, holds the kernel's memory
(the step size, the work counters) in small arrays and turns a failure code into an
``IntegrationError`` with the same message as ever. ``ticks_kernel`` runs all the ticks of a
sampled loop in one call, each as ``advance`` runs one for ``Plant.step``, with the law (3) of
``tick_law`` evaluated in between. ``NUMBA_DISABLE_JIT=1`` runs the same source as Python.
"""

from dataclasses import dataclass
import math
from typing import List, Optional, Sequence, Tuple

from impact_sim_ros.errors import IntegrationError, ParameterError
from impact_sim_ros.model.integrate.contact_stepper import (
    derivative, derivative_w, step, step_w, StepConstants)
from impact_sim_ros.model.integrate.dense_output import (
    fill_contact, fill_free, fill_layer, NO_CONTACT, NO_FILLED, NO_STATES, NO_TIMES, OutputSink)
from impact_sim_ros.model.integrate.events import (
    CAUSES, ContactEvent, exit_cause, exit_function, exit_slope, may_touch, PENETRATION,
    VELOCITY)
from impact_sim_ros.model.integrate.free_flight import (
    expansion_state, first_contact, INTERVAL_PHASE, is_accurate, max_interval, propagate,
    taylor, transition)
from impact_sim_ros.model.integrate.jit import njit
from impact_sim_ros.model.integrate.tick_law import contact_force_at, control_law
from impact_sim_ros.model.params import ControllerGains, PlantParams
import numpy as np

State = Tuple[float, float, float, float]

EVENT_TIME_TOLERANCE = 1e-13  # s; the issue asks for 1e-9 s
_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.9, 0.2, 10.0
_ERROR_EXPONENT = -1.0 / 8.0  # DOP853's error estimator is of order 7
# Steps (free-flight intervals, accepted and rejected contact steps) one ``advance`` may take
# by default: minutes of work, far above any run of the valid model seen, yet finite.
MAX_STEPS_PER_CALL = 10_000_000
# DOP853's tolerances inside contact unless a caller gives others: those of the plant node,
# the offline simulation and (the bound of its integrator term) the log analysis.
DEFAULT_RTOL = 1e-11  # keeps case 1's V within 1e-10 of its start over 20 s (1e-10: 5.6e-10)
DEFAULT_ATOL = 1e-14  # m, m/s
_MAX_SWITCHES_IN_PLACE = 16
# Halvings of a free-flight interval whose Taylor expansion disagrees with the exact solution;
# 2^-200 of an interval is below any time that can still be added to t.
_MAX_HALVINGS = 200
# The w stepper crosses the part of a contact with u below this fraction of its peak.
LAYER_FRACTION = 0.1


@njit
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


@njit
def _free_rate(c) -> float:
    F0, K1, C1, Kf, inv_m1, k2, c2, inv_m2, H, p = c
    return max(body_rate(inv_m1, K1, C1), body_rate(inv_m2, k2, c2))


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


# The kernel's int64 counters: its failure code, the steps left of the call, the contact flag
# of the state, the work counts.
STATUS, STEPS_LEFT, CONTACT, CONTACT_STEPS, REJECTED_STEPS, FREE_INTERVALS, EVENTS = range(7)
_COUNTERS = 7
# Its float64 input, output and memory: the state, the interval, the right-hand side's
# constants (``StepConstants``), the tolerances, the next contact step (NaN: none yet) and the
# layer's first step, and what a failure's message names. Arrays, not tuples: numba's call of
# a compiled function reads an array's type at once, a tuple's element by element.
STATE = slice(0, 4)
T0, T1 = 4, 5
CONSTANTS = slice(6, 16)
H_CONSTANT, P_CONSTANT = 14, 15  # StepConstants' H and p within io
RTOL, ATOL, STEP_MEMORY, LAYER_STEP_MEMORY = 16, 17, 18, 19
INFO = 20
# The free flight's transitions of recent interval lengths (``_cached_transition``): the
# constants they belong to, the next slot to fill, and per slot the length and the entries.
TRANSITION_SLOTS, _SLOT = 16, 11
CACHED_CONSTANTS, NEXT_SLOT, SLOTS = 32, 38, 39
TRANSITION_CACHE = slice(CACHED_CONSTANTS, SLOTS + TRANSITION_SLOTS * _SLOT)
_IO = TRANSITION_CACHE.stop
# Failure codes; ``info`` holds the times and states their messages name.
(OK, NOT_FINITE_AT_START, NOT_FINITE, NO_PROGRESS, BUDGET_SPENT, FREE_FLIGHT_TOO_STIFF,
 NO_TAYLOR_EXPANSION, NO_FINITE_DEPTH, STEP_UNDERFLOW) = range(9)


@njit
def _fail(counters, info, code, t, x, first=math.nan):
    counters[STATUS] = code
    info[INFO], info[INFO + 1] = first, t
    info[INFO + 2], info[INFO + 3], info[INFO + 4], info[INFO + 5] = x


@njit
def _spend(counters, info, t) -> bool:
    """Count one step; on the call's budget used up set ``BUDGET_SPENT`` and return False."""
    counters[STEPS_LEFT] -= 1
    if counters[STEPS_LEFT] < 0:
        counters[STATUS] = BUDGET_SPENT
        info[INFO + 1] = t
        return False
    return True


@njit
def _event(counters, events, t, entering, cause, x):
    counters[EVENTS] += 1
    events.append((t, 1.0 if entering else 0.0, float(cause), x[0], x[1], x[2], x[3]))


@njit
def _trace(trace, want_trace, t, x, contact):
    if want_trace:
        trace.append((t, x[0], x[1], x[2], x[3], 1.0 if contact else 0.0))


@njit
def _same(a: float, b: float) -> bool:
    """Whether ``a`` and ``b`` are the same float: signed zeros told apart, NaN never."""
    return a == b and (a != 0.0 or math.copysign(1.0, a) == math.copysign(1.0, b))


@njit
def _cached_transition(memory, lin, tau):
    """
    Return ``transition(*lin, tau)``, from the cache in ``memory`` when it holds it.

    The cache holds what ``transition`` returned for the very same inputs, so the entries are
    the same bits, without the two matrix exponentials, which are most of a free-flight
    tick's work: a sampled loop's ticks have a dozen distinct lengths (t_k+1 - t_k differs in
    the last bits), a continuous run's free flight mostly the longest interval.
    """
    for i in range(6):
        if not _same(memory[CACHED_CONSTANTS + i], lin[i]):
            # Other constants (another plant): none of the cached transitions is theirs.
            for j in range(6):
                memory[CACHED_CONSTANTS + j] = lin[j]
            for slot in range(TRANSITION_SLOTS):
                memory[SLOTS + slot * _SLOT] = math.nan
            memory[NEXT_SLOT] = 0.0
            break
    for slot in range(TRANSITION_SLOTS):
        base = SLOTS + slot * _SLOT
        if _same(memory[base], tau):
            return (memory[base + 1], memory[base + 2], memory[base + 3], memory[base + 4],
                    memory[base + 5], memory[base + 6], memory[base + 7], memory[base + 8],
                    memory[base + 9], memory[base + 10])
    K1, C1, inv_m1, k2, c2, inv_m2 = lin
    entries = transition(K1, C1, inv_m1, k2, c2, inv_m2, tau)
    slot = int(memory[NEXT_SLOT])
    base = SLOTS + slot * _SLOT
    memory[base] = tau
    for j in range(10):
        memory[base + 1 + j] = entries[j]
    memory[NEXT_SLOT] = float((slot + 1) % TRANSITION_SLOTS)
    return entries


@njit
def _free(x, t, t1, c, memory, counters, info, out, events, trace, want_trace):
    """Exact free flight from ``(t, x)`` until contact starts or ``t1``."""
    times, states, flags, filled = out
    # Up front: a plant this stiff would spend the whole budget before failing.
    rate = _free_rate(c)
    needed = (t1 - t) * rate / INTERVAL_PHASE
    if needed > counters[STEPS_LEFT]:
        counters[STATUS] = FREE_FLIGHT_TOO_STIFF
        info[INFO], info[INFO + 1], info[INFO + 2], info[INFO + 3] = t, t1, needed, rate
        return x, t, False
    F0, K1, C1, Kf, inv_m1, k2, c2, inv_m2, H, p = c
    lin = (K1, C1, inv_m1, k2, c2, inv_m2)
    longest = max_interval(K1, C1, inv_m1, k2, c2, inv_m2)
    while t < t1:
        if not _spend(counters, info, t):
            return x, t, False
        tau = min(longest, t1 - t)
        to_end = tau == t1 - t
        new = propagate(x, F0, _cached_transition(memory, lin, tau))
        if may_touch(x, new):
            expansion = taylor(x, F0, K1, C1, inv_m1, k2, c2, inv_m2)
            halvings = 0
            while not is_accurate(expansion, new, tau):
                halvings += 1
                if halvings > _MAX_HALVINGS:
                    _fail(counters, info, NO_TAYLOR_EXPANSION, t, x)
                    return x, t, False
                tau *= 0.5
                to_end = False
                new = propagate(x, F0, transition(K1, C1, inv_m1, k2, c2, inv_m2, tau))
            offset, cause = first_contact(expansion, p, tau)
            if offset >= 0.0:
                contact_state = expansion_state(expansion, offset)
                t_event = t + offset
                fill_free(times, states, flags, filled, lin, x, F0, t, t_event)
                _trace(trace, want_trace, t_event, contact_state, False)
                _event(counters, events, t_event, True, cause, contact_state)
                memory[STEP_MEMORY] = math.nan
                return contact_state, t_event, True
        fill_free(times, states, flags, filled, lin, x, F0, t, t1 if to_end else t + tau)
        x = new
        t = t1 if to_end else t + tau
        counters[FREE_INTERVALS] += 1
        _trace(trace, want_trace, t, x, False)
    return x, t, False


@njit
def _initial_step(x, c) -> float:
    # Hertz contact duration for the approach speed: the time scale of the whole contact.
    inv_mass = c[4] + c[7]
    H = c[8]
    speed = max(abs(x[1] - x[3]), 1e-9)
    scale = inv_mass * inv_mass * H * H * speed
    if scale == 0.0:
        return math.inf  # H below 1e-150: a contact too soft to have a time scale
    duration = (1.0 / scale) ** 0.2
    return duration / 50.0


@njit
def _step_factor(error: float) -> float:
    if error == 0.0:
        return _MAX_FACTOR
    return min(_MAX_FACTOR, max(_MIN_FACTOR, _SAFETY * error ** _ERROR_EXPONENT))


@njit
def _contact(x, t, t1, c, rtol, atol, memory, counters, info, out, events, trace, want_trace):
    """DOP853 in time (the w stepper across the boundary layer) until contact ends or ``t1``."""
    times, states, flags, filled = out
    p = c[9]
    d = derivative(x[0], x[1], x[2], x[3], c)
    h = memory[STEP_MEMORY]
    layer_allowed = True
    while t < t1:
        if not _spend(counters, info, t):
            return x, t, True
        u, du = x[0] - x[2], x[1] - x[3]
        depth = _layer_depth(x, d, c)
        if not math.isfinite(depth):
            _fail(counters, info, NO_FINITE_DEPTH, t, x)
            return x, t, True
        if layer_allowed and u < depth:
            x, t, contact, h_layer = _layer(x, t, t1, c, depth, rtol, atol, memory, counters,
                                            info, out, events, trace, want_trace)
            if counters[STATUS] != OK or not contact or t >= t1:
                return x, t, contact
            d = derivative(x[0], x[1], x[2], x[3], c)
            if math.isnan(h):
                h = h_layer
            layer_allowed = False
            continue
        if math.isnan(h):
            h = _initial_step(x, c)
        remaining = t1 - t
        clipped = h >= remaining
        h_step = remaining if clipped else h
        if not t + h_step > t:
            _fail(counters, info, STEP_UNDERFLOW, t, x, h_step)
            return x, t, True
        new, d_new, error, stages = step(x[0], x[1], x[2], x[3], d[0], d[1], d[2], d[3],
                                         h_step, c, rtol, atol)
        u_new = new[0] - new[2]
        if depth > 0.0 and new[1] - new[3] < 0.0 and u_new < 0.5 * depth:
            # The step would pass through the boundary layer: end it inside the layer
            # instead, where the w stepper takes over.
            counters[REJECTED_STEPS] += 1
            h = min(0.5 * h_step, max(u - 0.75 * depth, 0.0) / max(-du, 1e-300))
            if h > 1e-9 * h_step:
                continue
            h = 0.5 * h_step
        if exit_function(new, p) < 0.0:
            found, tau, new, d_new, stages = _locate_exit(x, d, h_step, c, rtol, atol)
            if not found:
                # Too long a step to the exit for the tolerance: shorten and go on.
                h = h_step * _MIN_FACTOR
                counters[REJECTED_STEPS] += 1
                continue
            if tau > 0.0:
                fill_contact(times, states, flags, filled, x, new, stages, t, tau, c)
            t_event = t + tau
            _trace(trace, want_trace, t_event, new, True)
            counters[CONTACT_STEPS] += 1
            _event(counters, events, t_event, False, exit_cause(new, p), new)
            memory[STEP_MEMORY] = math.nan
            return new, t_event, False
        if not error <= 1.0:
            # A NaN error (a trial step that overflowed) is refined like a large one.
            h = h_step * (max(_MIN_FACTOR, _SAFETY * error ** _ERROR_EXPONENT)
                          if math.isfinite(error) else _MIN_FACTOR)
            counters[REJECTED_STEPS] += 1
            continue
        fill_contact(times, states, flags, filled, x, new, stages, t, h_step, c)
        counters[CONTACT_STEPS] += 1
        t = t1 if clipped else t + h_step
        x, d = new, d_new
        _trace(trace, want_trace, t, x, True)
        layer_allowed = True
        factor = _step_factor(error)
        # A step cut short by the interval's end says little about the next one.
        h = max(h, h_step * factor) if clipped else h_step * factor
    memory[STEP_MEMORY] = h
    return x, t, True


@njit
def _layer(x, t, t1, c, depth, rtol, atol, memory, counters, info, out, events, trace,
           want_trace):
    """
    Integrate across the boundary layer in w = sqrt(u) (``contact_stepper.step_w``).

    Entering (u' > 0) it goes up to w = sqrt(depth); leaving, down to w = 0, which is the
    contact's end. It stops early at ``t1``, at a velocity-condition exit, or where u'
    loses half of its value (the w stepper needs u' away from zero).

    Returns
    -------
    (state, t, contact, time step hint or NaN)

    """
    times, states, flags, filled = out
    p = c[9]
    du0 = x[1] - x[3]
    w = math.sqrt(max(x[0] - x[2], 0.0))
    w_end = math.sqrt(depth) if du0 > 0.0 else 0.0
    y = (x[0], x[1], x[2], x[3], 0.0)
    dy = derivative_w(x[0], x[1], x[2], x[3], w, c)
    hw = (w_end - w) * memory[LAYER_STEP_MEMORY]
    t_limit = t1 - t
    minimum = 1e-9 * abs(w_end - w)
    first_step = True
    while w != w_end:
        if not _spend(counters, info, t + y[4]):
            return x, t, True, math.nan
        if abs(hw) >= abs(w_end - w):
            hw = w_end - w
        new, d_new, error, stages = step_w(y[0], y[1], y[2], y[3], y[4], dy[0], dy[1], dy[2],
                                           dy[3], dy[4], w, hw, c, rtol, atol)
        du = new[1] - new[3]
        if du * du0 <= 0.0 or abs(du) < 0.5 * abs(du0) or not math.isfinite(error):
            hw *= 0.5
            counters[REJECTED_STEPS] += 1
            if abs(hw) < minimum:
                break  # u' is slowing down too much: the time stepper continues
            continue
        crossed_limit = new[4] > t_limit
        velocity_exit = p > 0.0 and 1.0 + p * du < 0.0
        if crossed_limit or velocity_exit:
            found, h_hit, new, d_new, stages = _locate_in_layer(
                y, dy, w, hw, c, rtol, atol, crossed_limit, t_limit)
            if not found:
                hw *= _MIN_FACTOR
                counters[REJECTED_STEPS] += 1
                continue
            counters[CONTACT_STEPS] += 1
            fill_layer(times, states, flags, filled, y, new, stages, w, h_hit, c, t)
            state = (new[0], new[1], new[2], new[3])
            _trace(trace, want_trace, t + new[4], state, True)
            if crossed_limit:
                return state, t1, True, math.nan
            t_event = t + new[4]
            _event(counters, events, t_event, False, VELOCITY, state)
            memory[STEP_MEMORY] = math.nan
            return state, t_event, False, math.nan
        if error > 1.0:
            hw *= max(_MIN_FACTOR, _SAFETY * error ** _ERROR_EXPONENT)
            counters[REJECTED_STEPS] += 1
            continue
        counters[CONTACT_STEPS] += 1
        fill_layer(times, states, flags, filled, y, new, stages, w, hw, c, t)
        _trace(trace, want_trace, t + new[4], (new[0], new[1], new[2], new[3]), True)
        if first_step:
            memory[LAYER_STEP_MEMORY] = min(1.0, max(0.02, hw / (w_end - w)))
            first_step = False
        w = w_end if hw == w_end - w else w + hw
        y, dy = new, d_new
        hw *= _step_factor(error)
    state = (y[0], y[1], y[2], y[3])
    t_now = t + y[4]
    if w == w_end and du0 < 0.0:
        _event(counters, events, t_now, False, PENETRATION, state)
        memory[STEP_MEMORY] = math.nan
        return state, t_now, False, math.nan
    # Hand over to the time stepper with a step of the layer's own duration.
    return state, t_now, True, max(y[4], 1e-12)


@njit
def _layer_target(state, slope, p, to_time, tau_target):
    if to_time:
        return state[4] - tau_target, slope[4]
    return 1.0 / p + (state[1] - state[3]), slope[1] - slope[3]


@njit
def _locate_in_layer(y, dy, w, hw, c, rtol, atol, to_time, tau_target):
    """
    Step length in w, within (0, hw], to the time ``tau_target`` or else to 1 + p u' = 0.

    Returns ``(found, h, new, derivative, stages)``; not found when that step is too long for
    the tolerance.
    """
    p = c[9]
    lo, hi = 0.0, hw
    h = hw
    new, d_new, error, stages = step_w(y[0], y[1], y[2], y[3], y[4], dy[0], dy[1], dy[2],
                                       dy[3], dy[4], w, h, c, rtol, atol)
    value, slope = _layer_target(new, d_new, p, to_time, tau_target)
    for _ in range(100):
        candidate = h - value / slope if slope != 0.0 else 0.5 * (lo + hi)
        if not (min(lo, hi) < candidate < max(lo, hi)):
            candidate = 0.5 * (lo + hi)
        previous, h = h, candidate
        new, d_new, error, stages = step_w(y[0], y[1], y[2], y[3], y[4], dy[0], dy[1], dy[2],
                                           dy[3], dy[4], w, h, c, rtol, atol)
        value, slope = _layer_target(new, d_new, p, to_time, tau_target)
        # Before the target, the function has the sign it has at the layer's start.
        if (value < 0.0) == to_time:
            lo = h
        else:
            hi = h
        if abs(h - previous) <= 1e-15 * abs(hw) or abs(hi - lo) <= 1e-15 * abs(hw):
            break
    return not error > 1.0, h, new, d_new, stages


@njit
def _locate_exit(x, d, h, c, rtol, atol):
    """
    Find the length tau in [0, h] of the step from ``x`` that ends on the contact boundary.

    Returns ``(found, tau, new, derivative, stages)``; not found when the step to the boundary
    is too long for the error tolerance.
    """
    p = c[9]
    lo, hi = 0.0, h
    g_lo = exit_function(x, p)
    if g_lo <= 0.0:
        # Contact just began on the boundary: find any point of the step still inside.
        probe = h
        inside = False
        for _ in range(60):
            probe *= 0.5
            g_probe = exit_function(step(x[0], x[1], x[2], x[3], d[0], d[1], d[2], d[3],
                                         probe, c, rtol, atol)[0], p)
            if g_probe > 0.0:
                lo, g_lo = probe, g_probe
                inside = True
                break
            hi = probe
        if not inside:
            # A grazing touch: the contact ends where it began.
            new, d_new, _, stages = step(x[0], x[1], x[2], x[3], d[0], d[1], d[2], d[3],
                                         0.0, c, rtol, atol)
            return True, 0.0, x, d, stages
    new, d_new, error, stages = step(x[0], x[1], x[2], x[3], d[0], d[1], d[2], d[3], hi, c,
                                     rtol, atol)
    g = exit_function(new, p)
    tau = hi
    for _ in range(100):
        slope = exit_slope(new, d_new, p)
        candidate = tau - g / slope if slope != 0.0 else 0.5 * (lo + hi)
        if not lo < candidate < hi:
            candidate = 0.5 * (lo + hi)
        previous = tau
        tau = candidate
        new, d_new, error, stages = step(x[0], x[1], x[2], x[3], d[0], d[1], d[2], d[3], tau,
                                         c, rtol, atol)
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
        new, d_new, error, stages = step(x[0], x[1], x[2], x[3], d[0], d[1], d[2], d[3], tau,
                                         c, rtol, atol)
    return not error > 1.0, tau, new, d_new, stages


@njit
def _layer_depth(x, d, c) -> float:
    """
    Depth of the boundary layer that the w stepper crosses, or 0 where it does not apply.

    Half the peak penetration that the relative motion's energy reaches (springs and losses
    neglected), provided u' changes by less than a quarter across the layer.
    """
    du = x[1] - x[3]
    if du == 0.0:
        return 0.0
    u = max(x[0] - x[2], 0.0)
    inv_mass = c[4] + c[7]
    peak = (u * u * math.sqrt(u) + 1.25 * du * du / (inv_mass * c[8])) ** 0.4
    depth = LAYER_FRACTION * peak
    relative_acceleration = abs(d[1] - d[3])
    if relative_acceleration * depth > 0.25 * du * du:
        return 0.0
    return depth


@njit
def _finite(x, t) -> bool:
    return (math.isfinite(t) and math.isfinite(x[0]) and math.isfinite(x[1])
            and math.isfinite(x[2]) and math.isfinite(x[3]))


@njit
def _rows(entries, width):
    # One array for Python: numba hands a list over element by element.
    rows = np.empty((len(entries), width))
    for i, entry in enumerate(entries):
        for j in range(width):
            rows[i, j] = entry[j]
    return rows


@njit
def advance_kernel(io, counters, times, states, flags, filled, want_trace):
    """
    Integrate from ``(t0, x)`` to ``t1`` with the constants ``c`` held (see ``Integrator``).

    Reads the state, the interval, the constants and the tolerances from ``io`` and the
    contact flag and the step budget from ``counters``; writes the state and contact at
    ``t1`` (at a failure: the last good ones) back, and ``counters[STATUS]``: ``OK`` or the
    failure code, with the times and states its message names from ``io[INFO]`` on. The
    output samples go into ``states`` and ``flags`` at ``times``, from ``filled[0]`` on.

    Returns
    -------
    (events, trace)
        Arrays: the events as rows ``(t, entering, cause, x1, x1', x2, x2')`` and, if
        ``want_trace``, every step end as a row ``(t, x1, x1', x2, x2', contact)``.

    """
    events = [(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0) for _ in range(0)]
    trace = [(0.0, 0.0, 0.0, 0.0, 0.0, 0.0) for _ in range(0)]
    _advance(io, counters, (times, states, flags, filled), events, trace, want_trace)
    return _rows(events, 7), _rows(trace, 6)


@njit
def advance_tick_kernel(io, counters, times, states, flags, filled):
    """
    Do what ``advance_kernel`` does for a caller that wants no output, events or trace.

    The sampled tick of the ROS plant: it returns only the number of events, because handing
    two empty arrays to Python cost about a fifth of a free-flight tick. The empty output
    arrays come as arguments, not as globals: numba would type globals as read-only arrays
    and compile the whole loop a second time for them.
    """
    events = [(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0) for _ in range(0)]
    trace = [(0.0, 0.0, 0.0, 0.0, 0.0, 0.0) for _ in range(0)]
    _advance(io, counters, (times, states, flags, filled), events, trace, False)
    return len(events)


@njit
def ticks_kernel(io, counters, gains, rate, first_tick, end_time, delay, max_steps, forces, laws,
                 tick_states, tick_contact, times, states, flags, filled, want_trace):
    """
    Run the ticks of the digital loop (``MODEL.md``) as ``Plant.step`` runs them one by one.

    Tick k (k = 0 .. len(forces) - 2, the plant's tick ``first_tick + k``) holds
    ``forces[k]``, the law (3) with ``gains`` = (Kp, Kv, Kf, xd) at the state of tick
    k - ``delay`` (``laws[k - delay]``; 0 while k < delay), over [tick / rate,
    min((tick + 1) / rate, end_time)], with ``max_steps`` steps, from the state, contact flag,
    constants and step-size memory in ``io`` and ``counters`` (see ``advance_kernel``). The
    array of the laws is the delay's buffer. Each tick's end state and contact flag go to
    ``tick_states`` and ``tick_contact`` (when they are not empty), the output samples as in
    ``advance_kernel``. The last entries of ``laws`` and ``forces`` are those at the end state.

    Returns
    -------
    (events, trace, ticks)
        As ``advance_kernel``, and the ticks done: fewer than asked when the next tick
        failed (``counters[STATUS]``) or would hold a force that is not finite (then it is
        not run: ``Plant.step`` refuses such a force).

    """
    events = [(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0) for _ in range(0)]
    trace = [(0.0, 0.0, 0.0, 0.0, 0.0, 0.0) for _ in range(0)]
    out = (times, states, flags, filled)
    ticks = len(forces) - 1
    counters[STATUS] = OK
    done = ticks
    for k in range(ticks + 1):
        x = (io[0], io[1], io[2], io[3])
        fw = contact_force_at(x, counters[CONTACT] != 0, io[H_CONSTANT], io[P_CONSTANT])
        laws[k] = control_law(x[0], x[1], fw, gains)
        forces[k] = laws[k - delay] if k >= delay else 0.0
        if k == ticks or not math.isfinite(forces[k]):
            done = k
            break
        tick = first_tick + k
        t1 = (tick + 1) / rate
        io[CONSTANTS.start] = forces[k]
        io[T0] = tick / rate
        # Python's min(t1, end_time), as Plant.step takes it.
        io[T1] = end_time if end_time < t1 else t1
        counters[STEPS_LEFT] = max_steps
        _advance(io, counters, out, events, trace, want_trace)
        if counters[STATUS] != OK:
            done = k
            break
        if len(tick_states):
            tick_states[k, 0], tick_states[k, 1] = io[0], io[1]
            tick_states[k, 2], tick_states[k, 3] = io[2], io[3]
            tick_contact[k] = counters[CONTACT] != 0
    return _rows(events, 7), _rows(trace, 6), done


@njit
def _advance(io, counters, out, events, trace, want_trace):
    x = (io[0], io[1], io[2], io[3])
    t, t1 = io[T0], io[T1]
    c = (io[6], io[7], io[8], io[9], io[10], io[11], io[12], io[13], io[14], io[15])
    rtol, atol = io[RTOL], io[ATOL]
    contact = counters[CONTACT] != 0
    counters[STATUS] = OK
    if not _finite(x, t):
        _fail(counters, io, NOT_FINITE_AT_START, t, x)
        return
    stalled = 0
    while t < t1:
        before, start = t, x
        if contact:
            x, t, contact = _contact(x, t, t1, c, rtol, atol, io, counters, io, out, events,
                                     trace, want_trace)
        else:
            x, t, contact = _free(x, t, t1, c, io, counters, io, out, events, trace,
                                  want_trace)
        if counters[STATUS] != OK:
            return
        if not _finite(x, t):
            _fail(counters, io, NOT_FINITE, t, x, before)
            io[INFO + 6], io[INFO + 7], io[INFO + 8], io[INFO + 9] = start
            return
        # Mode switches that do not move time on would loop for ever: fail loudly instead.
        stalled = stalled + 1 if t == before else 0
        if stalled > _MAX_SWITCHES_IN_PLACE:
            _fail(counters, io, NO_PROGRESS, t, x)
            return
        io[0], io[1], io[2], io[3] = x
        counters[CONTACT] = 1 if contact else 0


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
        self.rtol = float(rtol)
        self.atol = float(atol)
        self.max_steps = max_steps
        self._counters = np.zeros(_COUNTERS, dtype=np.int64)
        self._io = np.zeros(_IO)
        self._io[RTOL], self._io[ATOL] = self.rtol, self.atol
        # The next contact step (NaN: none yet) and the first w step as a fraction of the
        # layer, learnt from the last layer crossed.
        self._io[STEP_MEMORY], self._io[LAYER_STEP_MEMORY] = math.nan, 0.25
        self._io[TRANSITION_CACHE] = math.nan  # empty, for no constants
        # The state the last call returned and the constants it was given (both in ``io``).
        self._state_out: Optional[State] = None
        self._constants_in = None

    @property
    def stats(self) -> IntegratorStats:
        """Return the work counters summed over every call so far."""
        counters = self._counters
        return IntegratorStats(int(counters[CONTACT_STEPS]), int(counters[REJECTED_STEPS]),
                               int(counters[FREE_INTERVALS]), int(counters[EVENTS]))

    def reset(self) -> None:
        """Forget the step-size memory, so that a rerun repeats the same steps."""
        self._io[STEP_MEMORY] = math.nan

    def _load(self, x: Sequence[float], c: StepConstants) -> None:
        """Put the state and the constants of a call into ``io``, unless they are there."""
        # A tick goes on from the state and with the constants of the last call: those are in
        # ``io`` already (each write from Python costs as much as the free flight itself).
        io = self._io
        if x is not self._state_out:
            io[STATE] = x
        self._state_out = None
        if c is not self._constants_in:
            io[CONSTANTS] = c
            self._constants_in = c

    def advance(self, x: Sequence[float], contact: bool, t0: float, t1: float,
                c: StepConstants, sink: Optional[OutputSink] = None,
                events: Optional[List[ContactEvent]] = None,
                trace: Optional[list] = None, F0: Optional[float] = None) -> Tuple[State, bool]:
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
            Receives every step end: one (steps, 6) array per call, a row
            ``(t, x1, x1', x2, x2', contact)`` per step (contact 1.0 or 0.0).
        F0 : float, optional
            Replaces ``c.F0``: the force a sampled tick holds, so that its caller keeps one
            ``c`` for every tick.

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
        io, counters = self._io, self._counters
        self._load(x, c)
        io[CONSTANTS.start] = c[0] if F0 is None else F0
        io[T0] = t0
        io[T1] = t1
        counters[CONTACT] = 1 if contact else 0
        counters[STEPS_LEFT] = self.max_steps
        if sink is None and events is None and trace is None:
            advance_tick_kernel(io, counters, NO_TIMES, NO_STATES, NO_CONTACT, NO_FILLED)
        else:
            self._advance_with_output(sink, events, trace)
        if counters[STATUS] != OK:
            raise IntegrationError(self._message(int(counters[STATUS])))
        self._state_out = tuple(io[STATE].tolist())
        return self._state_out, bool(counters[CONTACT])

    def advance_ticks(self, x: Sequence[float], contact: bool, c: StepConstants,
                      gains: ControllerGains, rate: float, first_tick: int, end_time: float,
                      delay: int, forces: np.ndarray, laws: np.ndarray,
                      sink: Optional[OutputSink] = None,
                      events: Optional[List[ContactEvent]] = None, trace: Optional[list] = None,
                      tick_states=None) -> Tuple[State, bool, int]:
        """
        Run the digital loop's ticks in one kernel call (``ticks_kernel``), from ``(x, contact)``.

        Each tick is what ``advance`` with ``F0`` = the held force does for ``Plant.step``, to
        the bit: the law (3) of ``gains`` at each tick's state, held ``delay`` ticks later
        (``laws``, ``forces``: one entry per tick and one for the end state, filled), over
        tick ``first_tick + k`` of ``rate`` [Hz] cut at ``end_time`` [s], with the step-size
        memory carried from tick to tick. ``tick_states``, if given, has ``states`` (ticks, 4)
        and ``contact`` (ticks,) arrays that receive each tick's end; ``sink``, ``events`` and
        ``trace`` (one array for all the ticks) as in ``advance``.

        Returns
        -------
        (state, contact, ticks)
            After the ticks done: all of them, or fewer when the next one's held force is not
            finite (the caller's error to raise, as ``Plant.step`` raises it).

        Raises
        ------
        IntegrationError
            As ``advance``, for the tick that failed.

        """
        io, counters = self._io, self._counters
        self._load(x, c)
        counters[CONTACT] = 1 if contact else 0
        out = ((NO_TIMES, NO_STATES, NO_CONTACT, NO_FILLED) if sink is None else
               (sink.times, sink.states, sink.contact, sink.progress))
        ends = ((NO_STATES, NO_CONTACT) if tick_states is None else
                (tick_states.states, tick_states.contact))
        new_events, new_trace, done = ticks_kernel(
            io, counters, (gains.Kp, gains.Kv, gains.Kf, gains.xd), float(rate), int(first_tick),
            float(end_time), int(delay), self.max_steps, forces, laws, *ends, *out,
            trace is not None)
        self._add_output(new_events, new_trace, events, trace)
        if counters[STATUS] != OK:
            raise IntegrationError(self._message(int(counters[STATUS])))
        self._state_out = tuple(io[STATE].tolist())
        return self._state_out, bool(counters[CONTACT]), done

    def _advance_with_output(self, sink: Optional[OutputSink],
                             events: Optional[List[ContactEvent]],
                             trace: Optional[list]) -> None:
        io, counters = self._io, self._counters
        if sink is None:
            new_events, new_trace = advance_kernel(io, counters, NO_TIMES, NO_STATES, NO_CONTACT,
                                                   NO_FILLED, trace is not None)
        else:
            new_events, new_trace = advance_kernel(io, counters, sink.times, sink.states,
                                                   sink.contact, sink.progress,
                                                   trace is not None)
        self._add_output(new_events, new_trace, events, trace)

    @staticmethod
    def _add_output(new_events: np.ndarray, new_trace: np.ndarray,
                    events: Optional[List[ContactEvent]], trace: Optional[list]) -> None:
        """Append a kernel call's event rows to ``events`` and its trace to ``trace``."""
        if len(new_events) and events is not None:
            events.extend(ContactEvent(t, entering == 1.0, CAUSES[int(cause)], (x1, v1, x2, v2))
                          for t, entering, cause, x1, v1, x2, v2 in new_events.tolist())
        if trace is not None:
            trace.append(new_trace)

    def _message(self, status: int) -> str:
        info = self._io[INFO:].tolist()
        t, x = info[1], tuple(info[2:6])
        if status == NOT_FINITE_AT_START:
            return (f'the state is not finite at the start: t = {t!r} s, state {x}; the values '
                    'left the floating-point range')
        if status == NOT_FINITE:
            return (f'the state is not finite after t = {info[0]!r} s (from {tuple(info[6:10])})'
                    f': t = {t!r} s, state {x}; the values left the floating-point range')
        if status == NO_PROGRESS:
            return (f'the contact condition switches without progress at t = {t!r} s, '
                    f'state {x}')
        if status == BUDGET_SPENT:
            return (f'more than {self.max_steps} steps in one interval, stopped at t = {t!r} s: '
                    'the contact is too stiff for the floating-point resolution of the state')
        if status == FREE_FLIGHT_TOO_STIFF:
            return (f'the free flight from t = {info[0]!r} s to {info[1]!r} s needs about '
                    f'{info[2]:.3g} steps, more than the {self.max_steps} of one call: the plant '
                    f'is too stiff (fastest rate {info[3]:.3g} 1/s)')
        if status == NO_TAYLOR_EXPANSION:
            return (f'the free flight from t = {t!r} s, state {x}, has no accurate Taylor '
                    'expansion on any interval: the values are beyond the floating-point range')
        if status == NO_FINITE_DEPTH:
            return (f'the contact at t = {t!r} s, state {x}, has no finite depth: the values are '
                    'beyond the floating-point range')
        return (f'the contact step fell to h = {info[0]!r} s at t = {t!r} s, state {x}, without '
                'an acceptable step: the contact is beyond the floating-point resolution')
