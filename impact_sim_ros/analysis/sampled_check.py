"""
The decrease check of a sampled loop: V may rise by the work of the force held in each tick.

``check_segments`` checks every segment of a trajectory (``analyze``); which force each tick
held is ``held_force``'s.

Sampled control and the decrease check
--------------------------------------
The ROS loop holds the force ``F_k`` computed from state k over the tick ``[t_k, t_k+1]``. With
a held force V is not non-increasing: along the trajectory

    dV/dt = -D(x) + 2 x1' (F_k - f_law(x(t)))

where D is the sum of the dissipation terms (14)/(20) (``lyapunov.dissipation``) and
``f_law = -Kp (x1 - xd) - Kv x1' - Kf fw x1'``. The second term, the control-work mismatch,
is positive on average: a zero-order-held spring lags by half a tick and pumps energy in, about
``Kp x1'^2 h^2`` per tick (case 2 between impacts gains V steadily in sampled control). The
conditions (13)-(22) make D >= 0, so the correct per-sample statement is

    V(t_k+1) - V(t_k) <= M_k,      M_k = integral over the tick of 2 x1' (F_k - f_law).

M_k is known almost in closed form. Because V = 2 E_plant + Kp (x1 - xd)^2 + const (E_plant the
plant's mechanical energy) and the held force does the work ``F_k (x1(t_k+1) - x1(t_k))``:

    M_k = 2 F_k dx1 + Kp ((x1_k+1 - xd)^2 - (x1_k - xd)^2) + integral 2 (Kv + Kf fw) x1'^2
        = dx1 (Kp dx1 + 2 (F_k - f_law(x_k)) - 2 (Kv + Kf fw_k) x1'_k) + integral ...

exactly, whatever happens inside the tick (contact or not). Only the last integral, the
controller's own dissipation, needs a quadrature; it is taken by the trapezoid rule from the two
samples. The check is therefore ``excess_k = dV_k - M_k <= tolerance_k``. For a correct log
``excess_k = -(integral of the plant's passive dissipation 2 c1 x1'^2 + 2 c2 x2'^2 +
2 p H u^(3/2) u'^2) - (trapezoid of the controller's) <= 0``, up to rounding and the
integrator's error; a violation is energy that neither the held force nor the model's terms
explain (a bug, a corrupted log, a gain breaking (15)/(18), a return into contact at positive
penetration).

Tolerance
---------
``tolerance_k`` is the sum of three bounds, evaluated at the log's own magnitudes:

1. Rounding of V at both samples and of M_k. V is a sum of five non-negative terms, each a
   square of a state difference (x1 - x1*, x2 - x2*, u) times a constant. Every term carries a
   few ulps of itself, and the subtractions carry ``eps |x|`` each, which the squares amplify by
   their gradient: ``|dV| <= eps (8 V + 2 (k1+Kp) |x1-x1*| |x1| + 2 k2 |x2-x2*| |x2|
   + 2 |H u^(3/2) - fw*| (|x1| + |x2|))``; the bound used is twice that per sample, plus
   ``8 eps`` times the magnitudes in M_k (``|dx1| (|F_k| + |f_law| terms)`` and the trapezoid).
2. The integrator. The plant integrates each tick with DOP853 at ``rtol``/``atol`` (the
   integrator's ``DEFAULT_RTOL`` / ``DEFAULT_ATOL``, 1e-11 / 1e-14, with which the plant node
   and the offline simulation run, unless ``analyze`` is given others), so each state
   component at the end of a tick may be off by ``rtol |x_i| + atol`` per step. ``excess``
   depends on the end state through the plant's energy gradient
   ``(2 (k1 x1 + H u^(3/2) - F_k), 2 m1 x1', 2 (k2 x2 - H u^(3/2)), 2 m2 x2')``; the bound is
   that gradient times the per-component error, times 8 (2 because the error norm is an RMS
   over four components, 4 steps per tick) for ticks up to 5 ms, proportionally more for
   longer ticks. In Table 1 the plant takes about one DOP853 step per 1-ms contact tick and at
   most 6 per 20-ms tick; the largest excess of a lockstep log is 7e-5 of this bound at 1 kHz
   and 0.07 at 50 Hz (case 1, the one without any dissipation to hide behind).
3. The trapezoid of the controller's dissipation, only when Kv < 0 or Kf < 0 (then that
   integral has no sign and its quadrature error matters): ``(2/3) h |Kv-| (dx1'^2 +
   |x1'| |d^2 x1'|)``, from the trapezoid error ``h^3/12 (x1'^2)''``.

For Table 1 at 1 kHz the tolerance is at most ~4e-9 V(0) (1e-9 J; median 1e-12 to 4e-10 J):
any increase of physical size is caught, while the ZOH increases of V itself (up to 4e-6 J per
tick in cases 1 and 2) are explained by M_k and not flagged. The check does not see an anomaly
smaller than the tick's own dissipation (V still falls): the energy balance residual does.
"""

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

from impact_sim_ros.analysis.decrease import EPS
from impact_sim_ros.analysis.held_force import (
    lockstep_forces, newest_receivable, realtime_forces, RealtimeProgress, recorded_forces)
from impact_sim_ros.analysis.trajectory import Segment
from impact_sim_ros.model.dynamics import contact_force, contact_state
from impact_sim_ros.model.lyapunov import dissipation, Equilibrium, equilibrium, lyapunov
from impact_sim_ros.model.params import stability_conditions
import numpy as np

# A step between stamps longer than this many median periods is a gap in the log.
GAP_FACTOR = 1.5
# Safety factors of the tolerance (see the module docstring).
ROUNDING_FACTOR = 16.0
INTEGRATOR_FACTOR = 8.0
# Ticks up to this long [s] get the budget of 4 integrator steps; longer ones proportionally more.
STEP_BUDGET_PERIOD = 0.005
# Violations listed in full in to_json(); the count is always complete.
MAX_LISTED_VIOLATIONS = 1000


@dataclass
class _Tick:
    """Per-sample and per-tick arrays of one segment."""

    contact: np.ndarray
    V: np.ndarray
    dV: np.ndarray
    mismatch: np.ndarray
    dissipated: np.ndarray
    excess: np.ndarray
    tolerance: np.ndarray
    residual: np.ndarray
    jump_down: np.ndarray
    jump_up: np.ndarray
    fw_mismatch: int
    lyapunov_ok: bool
    gaps: int
    estimated: np.ndarray  # per tick: the force is a candidate's (realtime, none recorded)


@dataclass
class _Samples:
    """One segment's states and what every part of its check computes from them."""

    x1: np.ndarray
    v1: np.ndarray
    x2: np.ndarray
    v2: np.ndarray
    fw: np.ndarray
    u: np.ndarray
    du: np.ndarray
    contact: np.ndarray
    V: np.ndarray
    rest: Optional[Equilibrium]  # None: k1 + Kp <= 0, no V
    fw_mismatch: int
    hertz: np.ndarray  # H u^(3/2) in contact
    h: np.ndarray  # per tick: its length, x1's and V's change
    dx1: np.ndarray
    dV: np.ndarray
    law: np.ndarray  # the control law at each state
    own_trapezoid: np.ndarray  # per tick: trapezoid of the controller's dissipation


def contact_fraction(contact: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Fraction of each tick spent in contact (linear interpolation of the switching function)."""
    fraction = np.where(contact[:-1] & contact[1:], 1.0, 0.0)
    changed = contact[:-1] != contact[1:]
    if np.any(changed):
        index = np.flatnonzero(changed)
        ua, ub = u[index], u[index + 1]
        wa, wb = w[index], w[index + 1]
        by_u = (ua < 0.0) != (ub < 0.0)
        num = np.where(by_u, ua, wa)
        den = np.where(by_u, ua - ub, wa - wb)
        cross = np.clip(np.divide(num, den, out=np.full(index.size, 0.5), where=den != 0.0),
                        0.0, 1.0)
        entering = contact[index + 1]
        fraction[index] = np.where(entering, 1.0 - cross, cross)
    return fraction


def _tolerance(segment: Segment, s: _Samples, force_size, force: Optional[np.ndarray],
               rtol: float, atol: float) -> np.ndarray:
    """
    Return the tolerance of each tick (module docstring) for the held ``force``.

    ``force_size`` is ``|force|``; with ``force`` None (a realtime log, the force not known)
    it is a bound on ``|force|`` and the spring term takes ``|k1 x1 + H u^1.5| + force_size``.
    """
    plant, gains = segment.plant, segment.gains
    x1, v1, x2, v2, fw, V, rest, hertz, h, dx1 = (s.x1, s.v1, s.x2, s.v2, s.fw, s.V, s.rest,
                                                  s.hertz, s.h, s.dx1)
    n = x1.size
    if rest is not None:
        stiffness = plant.k1 + gains.Kp
        rounding = 2.0 * EPS * (
            8.0 * np.abs(V) + 2.0 * stiffness * np.abs(x1 - rest.x1) * np.abs(x1)
            + 2.0 * plant.k2 * np.abs(x2 - rest.x2) * np.abs(x2)
            + 2.0 * np.abs(hertz - rest.fw) * (np.abs(x1) + np.abs(x2)))
    else:
        rounding = np.zeros(n)
    mismatch_rounding = ROUNDING_FACTOR / 2.0 * EPS * (
        np.abs(dx1) * (force_size + abs(gains.Kp) * (np.abs(x1[:-1]) + abs(gains.xd))
                       + np.abs(gains.Kv * v1[:-1]) + np.abs(gains.Kf * fw[:-1] * v1[:-1])
                       + abs(gains.Kp) * np.abs(dx1))
        + np.abs(s.own_trapezoid))
    end = slice(1, None)
    steps = np.maximum(1.0, h / STEP_BUDGET_PERIOD)
    spring = plant.k1 * x1[end] + hertz[end]
    spring = np.abs(spring - force) if force is not None else np.abs(spring) + force_size
    integrator = INTEGRATOR_FACTOR * steps * (
        2.0 * spring * (rtol * np.abs(x1[end]) + atol)
        + 2.0 * plant.m1 * np.abs(v1[end]) * (rtol * np.abs(v1[end]) + atol)
        + 2.0 * np.abs(plant.k2 * x2[end] - hertz[end]) * (rtol * np.abs(x2[end]) + atol)
        + 2.0 * plant.m2 * np.abs(v2[end]) * (rtol * np.abs(v2[end]) + atol))
    tolerance = rounding[:-1] + rounding[1:] + mismatch_rounding + integrator
    negative = max(-gains.Kv, 0.0) + max(-gains.Kf, 0.0) * np.maximum(fw[:-1], fw[1:])
    if np.any(negative > 0.0) and n > 2:
        dv1 = np.diff(v1)
        curvature = np.zeros(n - 1)
        curvature[1:] = np.abs(np.diff(dv1))
        curvature[:-1] = np.maximum(curvature[:-1], np.abs(np.diff(dv1)))
        tolerance = tolerance + (2.0 / 3.0) * h * negative * (
            dv1 ** 2 + np.abs(v1[:-1]) * curvature)
    return tolerance


def _segment_samples(segment: Segment, trajectory) -> _Samples:
    """Return the samples of ``segment`` with their contact flags, V and per-tick changes."""
    span = slice(segment.start, segment.stop)
    t = trajectory.t[span]
    x1, v1, x2, v2, fw = (trajectory.x1[span], trajectory.v1[span], trajectory.x2[span],
                          trajectory.v2[span], trajectory.fw[span])
    plant, gains = segment.plant, segment.gains
    n = t.size
    contact = np.asarray(contact_state(x1, v1, x2, v2, plant.p), dtype=bool).reshape(n)
    u = x1 - x2
    expected = np.asarray(contact_force(x1, v1, x2, v2, plant), dtype=float).reshape(n)
    fw_mismatch = int(np.count_nonzero(
        np.abs(expected - fw) > 1e-9 * np.maximum(1.0, np.abs(expected))))
    try:
        rest = equilibrium(plant, gains)
        V = np.asarray(lyapunov(x1, v1, x2, v2, contact, plant, gains, equilibrium=rest),
                       dtype=float).reshape(n)
    except ValueError:
        rest = None
        V = np.full(n, np.nan)
    h = np.diff(t)
    own = 2.0 * (gains.Kv + gains.Kf * fw) * v1 ** 2
    return _Samples(
        x1=x1, v1=v1, x2=x2, v2=v2, fw=fw, u=u, du=v1 - v2, contact=contact, V=V, rest=rest,
        fw_mismatch=fw_mismatch,
        hertz=plant.H * np.where(contact, np.maximum(u, 0.0), 0.0) ** 1.5,
        h=h, dx1=np.diff(x1), dV=np.diff(V),
        law=-gains.Kp * (x1 - gains.xd) - gains.Kv * v1 - gains.Kf * fw * v1,
        own_trapezoid=0.5 * h * (own[:-1] + own[1:]))


def _dissipated(segment: Segment, s: _Samples) -> np.ndarray:
    """Return the trapezoid of D over each tick, the contact terms over its part in contact."""
    terms = dissipation(s.v1, s.v2, s.u, s.du, s.fw, s.contact, segment.plant, segment.gains)
    n = s.x1.size
    smooth = np.broadcast_to(terms.damping_manipulator + terms.damping_wall, (n,))
    impact = np.broadcast_to(terms.contact_loss + terms.impact_control, (n,))
    contact, h = s.contact, s.h
    fraction = contact_fraction(contact, s.u, 1.0 + segment.plant.p * s.du)
    impact_sum = np.where(contact[:-1], impact[:-1], 0.0) + np.where(contact[1:], impact[1:], 0.0)
    return 0.5 * h * (smooth[:-1] + smooth[1:]) + 0.5 * h * fraction * impact_sum


def _held_check(segment: Segment, s: _Samples, trajectory, held: RealtimeProgress, rtol: float,
                atol: float, counts: Dict[str, int], recorded: np.ndarray, gap: np.ndarray,
                dissipated: np.ndarray):
    """
    Return ``(mismatch, excess, tolerance, estimated)`` of each tick of a segment.

    A tick with an applied message (``recorded`` finite) is checked with that force, exactly,
    in both modes; the others by the rules for logs without ``/plant/applied`` (the lockstep
    command match, or the realtime candidates).
    """
    gains, commands = segment.gains, trajectory.commands
    dV, dx1, law, v1, fw = s.dV, s.dx1, s.law, s.v1, s.fw
    exact = np.isfinite(recorded)
    counts['applied'] += int(np.count_nonzero(exact))
    candidates = trajectory.realtime and len(commands) > 0 and not np.all(exact)
    span = slice(segment.start, segment.stop)
    if candidates:
        # The excess falls by 2 F dx1 with the held force F; the tolerance is taken at the
        # largest |F| of any candidate, so that it bounds the one of every candidate.
        excess0 = dV - (dx1 * (gains.Kp * dx1 - 2.0 * law[:-1]
                               - 2.0 * (gains.Kv + gains.Kf * fw[:-1]) * v1[:-1])
                        + s.own_trapezoid)
        largest = float(np.max(np.abs(commands.f)))
        candidate_tolerance = _tolerance(segment, s, largest, None, rtol, atol)
        newest = newest_receivable(trajectory.stamp_ns[span], trajectory.log_time_ns[span],
                                   commands)
        # Ticks whose force the log records are left out (NaN): they say nothing about
        # which command the plant had reached.
        candidate = realtime_forces(np.where(gap | exact, np.nan, excess0), dx1,
                                    candidate_tolerance, newest, commands.f,
                                    excess0 + dissipated, held)
        counts['window'] += int(np.count_nonzero(~exact))
        force = np.where(exact, recorded, candidate)
        # As the candidate check computed them: the excess is linear in the force.
        candidate_excess = excess0 - 2.0 * force * dx1
    else:
        force = lockstep_forces(trajectory.stamp_ns[span], commands, law, counts, ~exact)
        force = np.where(exact, recorded, force)
    estimated = ~exact if candidates else np.zeros(dV.size, dtype=bool)
    if candidates and not np.any(exact):
        # A log without /plant/applied: the rule for such logs alone, as it always was.
        return dV - candidate_excess, candidate_excess, candidate_tolerance, estimated
    closed_form = dx1 * (gains.Kp * dx1 + 2.0 * (force - law[:-1])
                         - 2.0 * (gains.Kv + gains.Kf * fw[:-1]) * v1[:-1])
    mismatch = closed_form + s.own_trapezoid
    excess = dV - mismatch
    tolerance = _tolerance(segment, s, np.abs(force), force, rtol, atol)
    if candidates:
        excess = np.where(exact, excess, candidate_excess)
        mismatch = np.where(exact, mismatch, dV - excess)
        tolerance = np.where(exact, tolerance, candidate_tolerance)
    return mismatch, excess, tolerance, estimated


def _analyse_segment(segment: Segment, trajectory, held: RealtimeProgress, rtol: float,
                     atol: float, period: float, counts: Dict[str, int],
                     recorded: np.ndarray) -> _Tick:
    """Analyse one segment; ``recorded`` is the applied force of each of its ticks (NaN: none)."""
    s = _segment_samples(segment, trajectory)
    # A tick longer than 1.5 periods is a gap (lost messages): the held force is unknown there.
    gap = s.h > GAP_FACTOR * period
    dissipated = _dissipated(segment, s)
    mismatch, excess, tolerance, estimated = _held_check(
        segment, s, trajectory, held, rtol, atol, counts, recorded, gap, dissipated)
    residual = s.dV + dissipated - mismatch
    u, contact = s.u, s.contact
    penetrated = (u[:-1] > 0.0) & (u[1:] > 0.0)
    jump_down = contact[:-1] & ~contact[1:] & penetrated
    jump_up = ~contact[:-1] & contact[1:] & penetrated
    if np.any(gap):
        excess = np.where(gap, np.nan, excess)
        residual = np.where(gap, 0.0, residual)
    return _Tick(contact=contact, V=s.V, dV=s.dV, mismatch=mismatch, dissipated=dissipated,
                 excess=excess, tolerance=tolerance, residual=residual, jump_down=jump_down,
                 jump_up=jump_up, fw_mismatch=s.fw_mismatch, lyapunov_ok=s.rest is not None,
                 gaps=int(np.count_nonzero(gap)), estimated=estimated)


def check_segments(trajectory, rtol: float, atol: float, period: float,
                   counts: Dict[str, int]) -> List[_Tick]:
    """
    Check every segment of ``trajectory`` with the held force; return their ticks.

    ``period`` is the median step of the stamps; ``counts`` counts the ticks by how their held
    force was found (``held_force.held_force_counts``).
    """
    held = RealtimeProgress()
    recorded = recorded_forces(trajectory.stamp_ns, trajectory.applied)
    return [_analyse_segment(segment, trajectory, held, rtol, atol, period, counts,
                             recorded[segment.start:segment.stop - 1])
            for segment in trajectory.segments]


@dataclass
class Joined:
    """
    The segments' arrays end to end.

    ``contact`` and ``V`` per sample; the others per tick k at t[k+1], NaN (or False) at sample
    0 and at each segment's first sample. ``violated``: the ticks checked (finite excess and
    tolerance) whose excess exceeds the tolerance.
    """

    contact: np.ndarray
    V: np.ndarray
    dV: np.ndarray
    mismatch: np.ndarray
    dissipated: np.ndarray
    excess: np.ndarray
    tolerances: np.ndarray
    jump_down: np.ndarray
    jump_up: np.ndarray
    checked: np.ndarray
    violated: np.ndarray


def join_ticks(ticks: Sequence[_Tick]) -> Joined:
    """Return the arrays of ``ticks`` joined (see ``Joined``)."""
    nan = np.full(1, np.nan)

    def joined(name: str) -> np.ndarray:
        return np.concatenate([np.concatenate([nan, getattr(tick, name)]) for tick in ticks])

    def flags(name: str) -> np.ndarray:
        return np.concatenate([np.concatenate([[False], getattr(tick, name)]) for tick in ticks])

    excess, tolerances = joined('excess'), joined('tolerance')
    checked = np.isfinite(excess) & np.isfinite(tolerances)
    return Joined(
        contact=np.concatenate([tick.contact for tick in ticks]),
        V=np.concatenate([tick.V for tick in ticks]), dV=joined('dV'),
        mismatch=joined('mismatch'), dissipated=joined('dissipated'), excess=excess,
        tolerances=tolerances, jump_down=flags('jump_down'), jump_up=flags('jump_up'),
        checked=checked, violated=checked & (excess > tolerances))


def value_warnings(segments: Sequence[Segment], ticks: Sequence[_Tick]) -> List[str]:
    """Return the warnings on the recorded values: V overflowing, fw not the contact law's."""
    warnings = []
    overflow = sum(int(np.count_nonzero(~np.isfinite(tick.V))) for tick in ticks
                   if tick.lyapunov_ok)
    if overflow:
        warnings.append(f'V is not finite at {overflow} state(s) (values beyond its '
                        'floating-point range): the ticks next to them are not checked')
    for segment, tick in zip(segments, ticks):
        if tick.fw_mismatch:
            warnings.append(f'segment {segment.index}: the recorded fw differs from the contact '
                            f'law (4) at {tick.fw_mismatch} state(s): are these the parameters '
                            'the plant ran with?')
    return warnings


def decrease_reasons(segments: Sequence[Segment], ticks: Sequence[_Tick],
                     joined: Joined) -> List[str]:
    """Return why V may not decrease: no V, a stability condition broken, violations, jumps."""
    reasons: List[str] = []
    for segment, tick in zip(segments, ticks):
        if not tick.lyapunov_ok:
            reasons.append(f'segment {segment.index}: k1 + Kp <= 0 (condition (13)): there is '
                           'no Lyapunov function')
    for segment in segments:
        for condition in stability_conditions(segment.plant, segment.gains):
            if not condition.holds:
                reasons.append(f'segment {segment.index}: {condition.expression} '
                               f'{condition.equation} does not hold ({condition.value:g})')
    violations = int(np.count_nonzero(joined.violated))
    if violations:
        reasons.append(f'{violations} tick(s) where V rises by more than the '
                       'mismatch work of the held force explains')
    if np.any(joined.jump_up):
        reasons.append(f'{int(np.count_nonzero(joined.jump_up))} return(s) into contact at u > 0 '
                       '(the paper argues there are none)')
    return reasons


def _point(t: np.ndarray, dV: np.ndarray, excess: np.ndarray, index: int,
           tolerance: Optional[np.ndarray] = None) -> Dict[str, float]:
    point = {'t': float(t[index]), 'dV': float(dV[index]), 'excess': float(excess[index])}
    if tolerance is not None:
        point['tolerance'] = float(tolerance[index])
    return point


def extremes(t: np.ndarray, joined: Joined):
    """
    Return ``(max_increase, max_excess, violations)`` of the ticks.

    The largest dV, the tick nearest to a violation (or the worst one) and the first
    ``MAX_LISTED_VIOLATIONS`` violations.
    """
    dV, excess, tolerances = joined.dV, joined.excess, joined.tolerances
    finite = np.isfinite(dV)
    if np.any(finite):
        top = int(np.flatnonzero(finite)[np.argmax(dV[finite])])
        max_increase = _point(t, dV, excess, top)
        margin = np.where(joined.checked, excess - tolerances, -np.inf)
        worst = int(np.argmax(margin))
        max_excess = _point(t, dV, excess, worst, tolerances)
    else:
        max_increase = max_excess = {'t': None, 'dV': None, 'excess': None}
    violations = [_point(t, dV, excess, int(index), tolerances)
                  for index in np.flatnonzero(joined.violated)[:MAX_LISTED_VIOLATIONS]]
    return max_increase, max_excess, violations
