"""
Lyapunov analysis of a recorded ROS run: does V decrease, where does energy go, what do impacts do.

``analyze(log)`` evaluates the Lyapunov function V (8)-(11) (shifted for xd != 0) at every
recorded state, with the parameters of the log's ``impact_sim_ros.parameters`` metadata (or of
a given scenario, which wins) and a new segment at every parameter change on
``/parameter_events``. It reports

- the verdict: ``violated`` if the per-sample decrease check (``decrease``) fails, else
  ``degraded`` if the loop's hold undoes the damping (``loop_figures``), else ``decrease``;
  with every violation;
- the loop: the command delay, the share of ticks that held a fresh command, and the hold
  share (``loop`` in the JSON);
- the energy balance: V's drop against the integrated dissipation terms (14)/(20), with the
  control-work mismatch of the held force included so that the balance closes;
- one entry per contact interval: start and end (interpolated between samples), approach and
  rebound velocity, measured restitution against (A15)/(A16), peak force and penetration, and
  V's change across it;
- convergence: V(end)/V(0), when V settles below 1e-3 V(0), whether the last contact is
  permanent and, for xd != 0, the final contact force against the equilibrium's.

The method is documented with the checks: ``decrease`` (the per-sample check, its tolerance and
the energy balance), ``held_force`` (which force each tick held) and ``loop_figures`` (the
command delay, the hold share and the degraded verdict).
"""

from typing import Dict, List, Optional

from impact_sim_ros.analysis.decrease import (
    _analyse_segment, check_decrease, DecreaseCheck, GAP_FACTOR, SETTLE_FRACTION, settle_time)
from impact_sim_ros.analysis.held_force import _Held, _recorded_forces
from impact_sim_ros.analysis.impacts import _impacts, Impact
from impact_sim_ros.analysis.loop_figures import (
    _degraded_reasons, _hold_figures, _loop_figures, applied_outages, command_outages,
    DEGRADED_SHARE, HEALTHY_SHARE)
from impact_sim_ros.analysis.report import (
    Analysis, dvdt_curves, hold_curves, hold_note, impact_intervals)
from impact_sim_ros.analysis.trajectory import Trajectory, trajectory_of
from impact_sim_ros.contract import APPLIED_TOPIC
from impact_sim_ros.model.integrate.integrator import DEFAULT_ATOL, DEFAULT_RTOL
from impact_sim_ros.model.lyapunov import equilibrium
from impact_sim_ros.model.params import stability_conditions
import numpy as np

__all__ = [
    'analyze', 'Analysis', 'applied_outages', 'check_decrease', 'command_outages',
    'DecreaseCheck', 'DEGRADED_SHARE', 'dvdt_curves', 'HEALTHY_SHARE', 'hold_curves',
    'hold_note', 'Impact', 'impact_intervals', 'SETTLE_FRACTION', 'settle_time', 'Trajectory']

# Violations listed in full in to_json(); the count is always complete.
MAX_LISTED_VIOLATIONS = 1000


def _point(t: np.ndarray, dV: np.ndarray, excess: np.ndarray, index: int,
           tolerance: Optional[np.ndarray] = None) -> Dict[str, float]:
    point = {'t': float(t[index]), 'dV': float(dV[index]), 'excess': float(excess[index])}
    if tolerance is not None:
        point['tolerance'] = float(tolerance[index])
    return point


def analyze(source, scenario=None, *, rtol: Optional[float] = None,
            atol: Optional[float] = None) -> Analysis:
    """
    Analyse a recorded log or a sampled-control simulation (see the module docstring).

    Parameters
    ----------
    source : Trajectory, RecordedLog or SimulationResult
        A log from ``read_log``, a ``simulate`` result of sampled control output at the
        controller's ticks (analysed as the lockstep log the ROS loop would record), or either
        made a ``Trajectory``.
    scenario : Scenario, optional
        Plant and gains to use instead of the log's start parameters (parameter changes in the
        log still apply on top) or the simulation's; not with a Trajectory.
    rtol, atol : float, optional
        Tolerances the plant integrated with; default the integrator's ``DEFAULT_RTOL`` and
        ``DEFAULT_ATOL``, those of the plant node (which has no parameter for them) and of
        ``simulate``.

    Returns
    -------
    Analysis
        Verdict ``'decrease'``, ``'degraded'`` or ``'violated'`` and the figures.

    Raises
    ------
    AnalysisError
        If the log has too few states or no usable parameters and no scenario is given, or
        the simulation is of continuous control.

    """
    # Values beyond the floating-point range of V overflow (inf, NaN): reported once below,
    # not as NumPy warnings.
    with np.errstate(over='ignore', invalid='ignore', divide='ignore'):
        return _analyze(trajectory_of(source, scenario), rtol, atol)


def _analyze(trajectory: Trajectory, rtol: Optional[float], atol: Optional[float]) -> Analysis:
    states = trajectory
    n = len(states)
    warnings = list(trajectory.warnings)
    rtol = DEFAULT_RTOL if rtol is None else rtol
    atol = DEFAULT_ATOL if atol is None else atol
    source, mode, realtime = trajectory.source, trajectory.mode, trajectory.realtime
    segments = trajectory.segments

    counts = {'applied': 0, 'exact': 0, 'held': 0, 'law': 0, 'window': 0}
    period = float(np.median(np.diff(states.t)))
    held = _Held()
    applied = trajectory.applied
    recorded = _recorded_forces(states.stamp_ns, applied)
    ticks = [_analyse_segment(segment, states, trajectory.commands, realtime, held, rtol, atol,
                              period, counts, recorded[segment.start:segment.stop - 1])
             for segment in segments]
    gaps = sum(tick.gaps for tick in ticks)
    if gaps:
        warnings.append(f'{gaps} gap(s) in the state stream (a step over {GAP_FACTOR:g} '
                        'periods): not checked')
    if len(applied):
        unrecorded = counts['exact'] + counts['held'] + counts['law'] + counts['window']
        if unrecorded:
            rule = ('the check accepts 0 or any command the plant can have held in the tick '
                    f'(the rule for realtime logs without {APPLIED_TOPIC})' if counts['window']
                    else 'the command answering their state (else the previous command, else '
                    'the law) is taken as held')
            warnings.append(f'{unrecorded} tick(s) without a {APPLIED_TOPIC} message: {rule}')
    elif len(trajectory.commands) == 0:
        warnings.append('no /controller/command messages: the held force is taken to be the '
                        'control law at each state')
    elif counts['held'] or counts['law']:
        warnings.append(f'{counts["held"] + counts["law"]} tick(s) without the command '
                        'answering their state: the previous command (or the law) is assumed')
    if realtime and not len(applied):
        warnings.append(f'realtime log without {APPLIED_TOPIC} (recorded before the plant '
                        'published the force it held): the held force is not recorded; the '
                        'check accepts 0 or any command the plant can have held in the tick '
                        '(one it had received, in the order it received them); no command '
                        'delay figures, and the hold share is an estimate from the forces that '
                        'check reports')

    t = states.t
    nan = np.full(1, np.nan)
    contact = np.concatenate([tick.contact for tick in ticks])
    V = np.concatenate([tick.V for tick in ticks])
    overflow = sum(int(np.count_nonzero(~np.isfinite(tick.V))) for tick in ticks
                   if tick.lyapunov_ok)
    if overflow:
        warnings.append(f'V is not finite at {overflow} state(s) (values beyond its '
                        'floating-point range): the ticks next to them are not checked')

    def joined(name: str) -> np.ndarray:
        # Per-tick arrays at t[k+1]; NaN at sample 0 and at each segment's first sample.
        return np.concatenate([np.concatenate([nan, getattr(tick, name)]) for tick in ticks])

    dV, mismatch, dissipated = joined('dV'), joined('mismatch'), joined('dissipated')
    excess, tolerances = joined('excess'), joined('tolerance')
    jump_down = np.concatenate([np.concatenate([[False], tick.jump_down]) for tick in ticks])
    jump_up = np.concatenate([np.concatenate([[False], tick.jump_up]) for tick in ticks])
    checked = np.isfinite(excess) & np.isfinite(tolerances)
    violated = checked & (excess > tolerances)
    violation_index = np.flatnonzero(violated)

    reasons: List[str] = []
    for segment, tick in zip(segments, ticks):
        if not tick.lyapunov_ok:
            reasons.append(f'segment {segment.index}: k1 + Kp <= 0 (condition (13)): there is '
                           'no Lyapunov function')
        if tick.fw_mismatch:
            warnings.append(f'segment {segment.index}: the recorded fw differs from the contact '
                            f'law (4) at {tick.fw_mismatch} state(s): are these the parameters '
                            'the plant ran with?')
    for segment in segments:
        for condition in stability_conditions(segment.plant, segment.gains):
            if not condition.holds:
                reasons.append(f'segment {segment.index}: {condition.expression} '
                               f'{condition.equation} does not hold ({condition.value:g})')
    if violation_index.size:
        reasons.append(f'{violation_index.size} tick(s) where V rises by more than the '
                       'mismatch work of the held force explains')
    if np.any(jump_up):
        reasons.append(f'{int(np.count_nonzero(jump_up))} return(s) into contact at u > 0 '
                       '(the paper argues there are none)')
    loop = _loop_figures(applied, counts, n - len(segments), trajectory.rate_hz, period,
                         realtime)
    loop.update(_hold_figures(ticks, mismatch, dissipated, excess, tolerances))
    degraded = _degraded_reasons(loop)
    reasons += degraded
    if violation_index.size or not all(tick.lyapunov_ok for tick in ticks):
        verdict = 'violated'
    else:
        verdict = 'degraded' if degraded else 'decrease'

    finite = np.isfinite(dV)
    if np.any(finite):
        top = int(np.flatnonzero(finite)[np.argmax(dV[finite])])
        max_increase = _point(t, dV, excess, top)
        margin = np.where(checked, excess - tolerances, -np.inf)
        worst = int(np.argmax(margin))
        max_excess = _point(t, dV, excess, worst, tolerances)
    else:
        max_increase = max_excess = {'t': None, 'dV': None, 'excess': None}
    violations = [_point(t, dV, excess, int(index), tolerances)
                  for index in violation_index[:MAX_LISTED_VIOLATIONS]]

    # Energy balance per segment: running sum of the residuals against the segment's V(0).
    segment_json = []
    worst_balance = (0.0, None)
    jump_loss = 0.0
    for segment, tick in zip(segments, ticks):
        span = slice(segment.start + 1, segment.stop)
        jumps = np.concatenate([[False], tick.jump_down])[1:]
        regular = np.where(jumps, 0.0, tick.residual)
        jump_loss += float(np.sum(tick.residual[jumps]))
        running = np.cumsum(regular)
        scale = abs(float(tick.V[0])) if np.isfinite(tick.V[0]) and tick.V[0] != 0.0 else 1.0
        if running.size and np.all(np.isfinite(running)):
            index = int(np.argmax(np.abs(running)))
            relative = abs(float(running[index])) / scale
            if relative > worst_balance[0] or worst_balance[1] is None:
                worst_balance = (relative, float(t[span][index]))
        else:
            relative = None
        seg_violations = int(np.count_nonzero(violated[segment.start:segment.stop]))
        segment_json.append({
            'index': segment.index, 't_start': segment.t_start, 't_end': segment.t_end,
            'samples': segment.stop - segment.start, 'changes': list(segment.changes),
            'plant': segment.plant.to_dict(), 'controller': segment.gains.to_dict(),
            'verdict': 'violated' if (seg_violations or not tick.lyapunov_ok) else 'decrease',
            'V0': float(tick.V[0]), 'V_end': float(tick.V[-1]), 'violations': seg_violations,
            'max_residual_rel': relative})
    energy_balance = {
        'max_residual_rel': worst_balance[0], 't_max_residual': worst_balance[1],
        'dissipated': float(np.nansum(dissipated)), 'sampling_work': float(np.nansum(mismatch)),
        'V_drop': float(V[0] - V[-1]) if np.isfinite(V[0] - V[-1]) else None,
        'jump_loss': jump_loss, 'gaps': gaps,
        'jumps_down': [float(x) for x in t[jump_down]],
        'jumps_up': [float(x) for x in t[jump_up]],
    }

    p = np.concatenate([np.full(s.stop - s.start, s.plant.p) for s in segments])
    u = states.x1 - states.x2
    du = states.v1 - states.v2
    impacts = _impacts(t, u, du, contact, states.fw, V, p)

    V0, V_end = float(V[0]), float(V[-1])
    settled_at = settle_time(t, V)
    permanent = impacts[-1].t_start if impacts and impacts[-1].ongoing else None
    convergence: Dict[str, object] = {
        'V_ratio': V_end / V0 if V0 > 0.0 else None, 'settled_at': settled_at,
        'settle_fraction': SETTLE_FRACTION, 'last_contact_ongoing': permanent is not None,
        'permanent_contact_since': permanent, 'final_force': None}
    last = segments[-1]
    if last.gains.xd != 0.0:
        try:
            rest = equilibrium(last.plant, last.gains)
            fw_end = float(states.fw[-1])
            convergence['final_force'] = {
                'fw_end': fw_end, 'fw_equilibrium': rest.fw,
                'rel_error': abs(fw_end - rest.fw) / rest.fw if rest.fw > 0.0 else None,
                'x1_end': float(states.x1[-1]), 'x1_equilibrium': rest.x1}
        except ValueError:
            pass

    outages = []
    if realtime:
        timeout = trajectory.command_timeout
        if len(applied):
            outages = applied_outages(states, applied, timeout)
        else:
            outages = command_outages(states, trajectory.commands, timeout)

    first = segments[0]
    step = np.diff(t)
    params = {
        'source': source, 'mode': mode, 'plant': first.plant.to_dict(),
        'controller': first.gains.to_dict(),
        'rate_hz': trajectory.rate_hz,
        'sample_period': float(np.median(step)) if step.size else None,
        'integrator_rtol': rtol, 'integrator_atol': atol,
        'stability': [{'condition': c.expression, 'equation': c.equation, 'value': c.value,
                       'holds': c.holds}
                      for c in stability_conditions(first.plant, first.gains)],
        'changes': [{'t_log': c.t_log, 'node': c.node, 'name': c.name, 'value': c.value}
                    for c in trajectory.changes],
    }
    log_json = {
        'path': trajectory.path, 'profile': trajectory.profile, 'library': trajectory.library,
        'truncated': trajectory.truncated, 'counts': dict(trajectory.counts),
        'commands': len(trajectory.commands), 'held_force': dict(counts),
        'decode': {topic: vars(stats) for topic, stats in trajectory.decode.items()},
    }
    finite_tolerance = tolerances[np.isfinite(tolerances)]
    return Analysis(
        verdict=verdict, reasons=reasons, samples=n, V0=V0, V_end=V_end,
        tolerance=float(finite_tolerance.max()) if finite_tolerance.size else 0.0,
        tolerance_median=float(np.median(finite_tolerance)) if finite_tolerance.size else 0.0,
        violation_count=int(violation_index.size), violations=violations,
        max_increase=max_increase, max_excess=max_excess, energy_balance=energy_balance,
        impacts=impacts, convergence=convergence, command_outages=outages, loop=loop,
        segments=segment_json, params=params,
        log=log_json, warnings=warnings, t=t, x1=states.x1, x2=states.x2, fw=states.fw, V=V,
        contact=contact, dV=dV, mismatch=mismatch, dissipated=dissipated, excess=excess,
        tolerances=tolerances)
