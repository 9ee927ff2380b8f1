"""
Lyapunov analysis of a recorded ROS run: does V decrease, where does energy go, what do impacts do.

``analyze(log)`` evaluates the Lyapunov function V (8)-(11) (shifted for xd != 0) at every
recorded state, with the parameters of the log's ``impact_sim_ros.parameters`` metadata (or of
a given scenario, which wins) and a new segment at every parameter change on
``/parameter_events``. It reports

- the verdict: ``violated`` if the per-sample decrease check (``sampled_check``) fails, else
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

The method is documented with the checks: ``sampled_check`` (the per-sample check and its
tolerance), ``energy`` (the energy balance), ``held_force`` (which force each tick held) and
``loop_figures`` (the command delay, the hold share and the degraded verdict).
"""

from typing import Optional

from impact_sim_ros.analysis.decrease import (
    check_decrease, DecreaseCheck, SETTLE_FRACTION, settle_time)
from impact_sim_ros.analysis.energy import convergence, energy_balance
from impact_sim_ros.analysis.held_force import held_force_counts, held_force_warnings
from impact_sim_ros.analysis.impacts import contact_intervals, Impact
from impact_sim_ros.analysis.loop_figures import (
    applied_outages, command_outages, DEGRADED_SHARE, HEALTHY_SHARE, loop_section, outages)
from impact_sim_ros.analysis.report import (
    Analysis, dvdt_curves, hold_curves, hold_note, impact_intervals, log_json, params_json)
from impact_sim_ros.analysis.sampled_check import (
    check_segments, decrease_reasons, extremes, GAP_FACTOR, join_ticks, value_warnings)
from impact_sim_ros.analysis.trajectory import Trajectory, trajectory_of
from impact_sim_ros.model.integrate.integrator import DEFAULT_ATOL, DEFAULT_RTOL
import numpy as np

__all__ = [
    'analyze', 'Analysis', 'applied_outages', 'check_decrease', 'command_outages',
    'DecreaseCheck', 'DEGRADED_SHARE', 'dvdt_curves', 'HEALTHY_SHARE', 'hold_curves',
    'hold_note', 'Impact', 'impact_intervals', 'SETTLE_FRACTION', 'settle_time', 'Trajectory']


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
    rtol = DEFAULT_RTOL if rtol is None else rtol
    atol = DEFAULT_ATOL if atol is None else atol
    segments = trajectory.segments
    warnings = list(trajectory.warnings)
    counts = held_force_counts()
    period = float(np.median(np.diff(trajectory.t)))
    ticks = check_segments(trajectory, rtol, atol, period, counts)
    gaps = sum(tick.gaps for tick in ticks)
    if gaps:
        warnings.append(f'{gaps} gap(s) in the state stream (a step over {GAP_FACTOR:g} '
                        'periods): not checked')
    warnings += held_force_warnings(trajectory, counts)
    joined = join_ticks(ticks)
    warnings += value_warnings(segments, ticks)
    reasons = decrease_reasons(segments, ticks, joined)
    loop, degraded = loop_section(trajectory, counts, ticks, joined, period)
    reasons += degraded
    if np.any(joined.violated) or not all(tick.lyapunov_ok for tick in ticks):
        verdict = 'violated'
    else:
        verdict = 'degraded' if degraded else 'decrease'
    max_increase, max_excess, violations = extremes(trajectory.t, joined)
    balance, segment_json = energy_balance(trajectory, ticks, joined, gaps)
    V = joined.V
    impacts = contact_intervals(trajectory, joined.contact, V)
    tolerances = joined.tolerances
    finite_tolerance = tolerances[np.isfinite(tolerances)]
    return Analysis(
        verdict=verdict, reasons=reasons, samples=len(trajectory), V0=float(V[0]),
        V_end=float(V[-1]),
        tolerance=float(finite_tolerance.max()) if finite_tolerance.size else 0.0,
        tolerance_median=float(np.median(finite_tolerance)) if finite_tolerance.size else 0.0,
        violation_count=int(np.count_nonzero(joined.violated)), violations=violations,
        max_increase=max_increase, max_excess=max_excess, energy_balance=balance,
        impacts=impacts, convergence=convergence(trajectory, V, impacts),
        command_outages=outages(trajectory), loop=loop, segments=segment_json,
        params=params_json(trajectory, rtol, atol), log=log_json(trajectory, counts),
        warnings=warnings, t=trajectory.t, x1=trajectory.x1, x2=trajectory.x2,
        fw=trajectory.fw, V=V, contact=joined.contact, dV=joined.dV, mismatch=joined.mismatch,
        dissipated=joined.dissipated, excess=joined.excess, tolerances=tolerances)
