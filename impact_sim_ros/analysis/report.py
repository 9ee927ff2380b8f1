"""The result of ``analyze``: JSON, the text summary and the curves of the plots."""

from dataclasses import dataclass, field
import math
from typing import Dict, List, Optional, Sequence, Tuple, TYPE_CHECKING

from impact_sim_ros.analysis.decrease import SETTLE_FRACTION
from impact_sim_ros.analysis.loop_figures import counted_ticks, DEGRADED_SHARE
from impact_sim_ros.contract import APPLIED_TOPIC
from impact_sim_ros.model.params import stability_conditions
import numpy as np

if TYPE_CHECKING:
    from impact_sim_ros.analysis.impacts import Impact

MAX_LISTED_OUTAGES = 10


def finite_or_none(value) -> Optional[float]:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


@dataclass
class Analysis:
    """Result of ``analyze``; ``to_json()`` for machines, ``summary()`` for people."""

    verdict: str
    reasons: List[str]
    samples: int
    V0: float
    V_end: float
    tolerance: float
    tolerance_median: float
    violation_count: int
    violations: List[Dict[str, float]]
    max_increase: Dict[str, float]
    max_excess: Dict[str, float]
    energy_balance: Dict[str, object]
    impacts: List['Impact']
    convergence: Dict[str, object]
    # Realtime: each time the commands stopped for longer than command_timeout (f = 0 held).
    command_outages: List[Dict[str, object]]
    # The loop: command delays, freshness, hold energy and why it is degraded.
    loop: Dict[str, object]
    segments: List[Dict[str, object]]
    params: Dict[str, object]
    log: Dict[str, object]
    warnings: List[str]
    # Per-sample arrays for plots and tests (not in the JSON).
    t: np.ndarray = field(repr=False)
    x1: np.ndarray = field(repr=False)
    x2: np.ndarray = field(repr=False)
    fw: np.ndarray = field(repr=False)
    V: np.ndarray = field(repr=False)
    contact: np.ndarray = field(repr=False)
    dV: np.ndarray = field(repr=False)  # V[k+1] - V[k] at t[k+1], NaN at k = 0 and at seams
    mismatch: np.ndarray = field(repr=False)  # M_k at t[k+1]
    dissipated: np.ndarray = field(repr=False)  # trapezoid of D over tick k at t[k+1]
    excess: np.ndarray = field(repr=False)  # dV - M at t[k+1]
    tolerances: np.ndarray = field(repr=False)  # tolerance of tick k at t[k+1]

    @property
    def ok(self) -> bool:
        return self.verdict == 'decrease'

    def impact_json(self) -> List[Dict[str, object]]:
        return [{
            't_start': impact.t_start, 't_end': impact.t_end, 'duration': impact.duration,
            'v_approach': finite_or_none(impact.v_approach),
            'v_rebound': finite_or_none(impact.v_rebound),
            'e_measured': finite_or_none(impact.e_measured),
            'e_predicted': finite_or_none(impact.e_predicted), 'peak_force': impact.peak_force,
            'peak_penetration': impact.peak_penetration, 'dV': finite_or_none(impact.dV),
            'start_cause': impact.start_cause, 'end_cause': impact.end_cause,
            'samples': impact.samples} for impact in self.impacts]

    def to_json(self) -> Dict[str, object]:
        """Return the analysis as a JSON-ready dict (no NaN: missing values are None)."""
        return _clean({
            'verdict': self.verdict,
            'reasons': list(self.reasons),
            'samples': self.samples,
            'V0': self.V0,
            'V_end': self.V_end,
            'V_ratio': self.V_end / self.V0 if self.V0 > 0.0 else None,
            'tolerance': self.tolerance,
            'tolerance_median': self.tolerance_median,
            'violation_count': self.violation_count,
            'violations': self.violations,
            'max_increase': self.max_increase,
            'max_excess': self.max_excess,
            'energy_balance': self.energy_balance,
            'impacts': self.impact_json(),
            'convergence': self.convergence,
            'command_outages': self.command_outages,
            'loop': self.loop,
            'segments': self.segments,
            'params': self.params,
            'log': self.log,
            'warnings': list(self.warnings),
        })

    def _loop_lines(self) -> List[str]:
        """Return the summary's lines on the command delay and the hold energy."""
        loop = self.loop
        ticks = loop['ticks']
        if loop['source'] is None:
            lines = [f'loop:           no command delay figures (the log has no '
                     f'{APPLIED_TOPIC})']
        else:
            names = ('p50', 'p99', 'max')
            if loop['command_delay_max_s'] is None:
                delay = 'no tick held a command'
            else:
                ticks_text = ', '.join(f'{name} {loop[f"command_delay_{name}_ticks"]:.3g}'
                                       for name in names)
                ms_text = ', '.join(f'{1e3 * loop[f"command_delay_{name}_s"]:.3g}'
                                    for name in names)
                delay = f'command delay {ticks_text} tick(s) ({ms_text} ms)'

            share = loop['fresh_share']
            fresh = f'{100.0 * share:.4g}%' if share is not None else 'n/a'
            lines = [f'loop:           {delay}; fresh {fresh} of {ticks} tick(s) '
                     f'({loop["stale_ticks"]} stale, {loop["none_ticks"]} without a command; '
                     f'from {loop["source"]})']
        share = loop['hold_share']
        shown = 'inf' if loop['hold_share_infinite'] else f'{share:.3g}'
        estimate = ', estimated' if loop['hold_share_estimated'] else ''
        lines.append(f'hold:           hold share {shown}{estimate}: mismatch work '
                     f'{loop["hold_work"]:.3g} J against {loop["dissipated"]:.3g} J dissipated '
                     f'(degraded above {DEGRADED_SHARE:g})')
        return lines

    def summary(self) -> str:
        """Return a human-readable report of a few dozen lines."""
        lines = self._head_lines()
        lines += self._loop_lines()
        lines += self._check_lines()
        lines += self._contact_lines()
        lines += self._convergence_lines()
        return '\n'.join(lines)

    def _head_lines(self) -> List[str]:
        """Return the summary's lines on the log, the parameters, V and the verdict."""
        log = self.log
        lines = [f'log:            {log["path"]}',
                 f'samples:        {self.samples} states, t = {self.t[0]:.6g} .. '
                 f'{self.t[-1]:.6g} s; {log["commands"]} commands']
        if log['truncated']:
            lines.append('                TRUNCATED: analysed up to the last complete record')
        lines.append(f'parameters:     from {self.params["source"]}, mode '
                     f'{self.params.get("mode") or "unknown"}; {len(self.segments)} segment(s)')
        ratio = f'{self.V_end / self.V0:.6g}' if self.V0 > 0.0 else 'n/a'
        lines += [f'V(0):           {self.V0:.6g} J',
                  f'V(end):         {self.V_end:.6g} J (V(end)/V(0) = {ratio})']
        check = f'per-sample check with the held force, tolerance up to {self.tolerance:.3g} J'
        if self.verdict == 'degraded':
            lines.append(f'verdict:        DEGRADED: the loop undoes the damping ({check}: '
                         'passed)')
        else:
            verdict = 'V decreases' if self.ok else 'VIOLATED'
            lines.append(f'verdict:        {verdict} ({check})')
        for reason in self.reasons:
            lines.append(f'                {reason}')
        return lines

    def _check_lines(self) -> List[str]:
        """Return the summary's lines on the largest increase, the violations, the balance."""
        lines = []
        increase = self.max_increase
        if increase.get('t') is not None:
            lines.append(f'largest dV:     {increase["dV"]:.3g} J at t = {increase["t"]:.6g} s '
                         f'(excess over the control mismatch {increase["excess"]:.3g} J)')
        for violation in self.violations[:5]:
            lines.append(f'  violation:    t = {violation["t"]:.6g} s, dV = '
                         f'{violation["dV"]:.3g} J, excess {violation["excess"]:.3g} J > '
                         f'{violation["tolerance"]:.3g} J')
        if self.violation_count > 5:
            lines.append(f'  ... {self.violation_count - 5} more violation(s)')
        balance = self.energy_balance
        lines.append(f'energy balance: largest residual {balance["max_residual_rel"]:.3g} V(0); '
                     f'dissipated {balance["dissipated"]:.6g} J, sampling work '
                     f'{balance["sampling_work"]:.6g} J')
        return lines

    def _contact_lines(self) -> List[str]:
        """Return the summary's lines on the contacts, one per contact for the first 12."""
        impacts = [impact for impact in self.impacts if impact.start_cause != 'log start']
        lines = [f'contacts:       {len(self.impacts)} interval(s), {len(impacts)} impact(s)']
        for impact in self.impacts[:12]:
            if impact.e_measured is not None:
                restitution = (f'e = {impact.e_measured:.5f} (A15: {impact.e_predicted:.5f})')
            else:
                restitution = f'e n/a ({impact.end_cause})'
            dv = f'{impact.dV:.3g} J' if impact.dV is not None else 'n/a'
            lines.append(f'  t = {impact.t_start:9.5f} .. {impact.t_end:9.5f} s  {restitution}'
                         f'  peak fw {impact.peak_force:.4g} N  peak u '
                         f'{impact.peak_penetration:.3g} m  dV {dv}')
        if len(self.impacts) > 12:
            lines.append(f'  ... {len(self.impacts) - 12} more')
        return lines

    def _convergence_lines(self) -> List[str]:
        """Return the summary's lines on convergence and on the controller's outages."""
        convergence = self.convergence
        settle = convergence['settled_at']
        if settle is not None:
            lines = [f'settles:        V < {SETTLE_FRACTION:g} V(0) from t = {settle:.6g} s']
        else:
            lines = [f'settles:        V not below {SETTLE_FRACTION:g} V(0) at the end']
        since = convergence['permanent_contact_since']
        if since is not None:
            lines.append(f'last contact:   permanent since t = {since:.6g} s')
        else:
            lines.append('last contact:   not permanent')
        pressed = convergence.get('final_force')
        if pressed is not None:
            lines.append(f'final force:    fw = {pressed["fw_end"]:.6g} N, equilibrium '
                         f'{pressed["fw_equilibrium"]:.6g} N')
        for outage in self.command_outages[:MAX_LISTED_OUTAGES]:
            end = ('the end of the log' if outage['ongoing']
                   else f't = {outage["t_end"]:.6g} s')
            lines.append(f'controller silent: t = {outage["t_start"]:.6g} s .. {end} '
                         f'({outage["wall_s"]:.3g} s without a fresh command, over '
                         f'command_timeout {outage["command_timeout"]:g} s; f = 0 held)')
        if len(self.command_outages) > MAX_LISTED_OUTAGES:
            lines.append(f'  ... {len(self.command_outages) - MAX_LISTED_OUTAGES} more')
        return lines


def _clean(value):
    """Replace NaN/inf by None and numpy scalars by Python ones, recursively."""
    if isinstance(value, dict):
        return {key: _clean(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(item) for item in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return finite_or_none(value)
    return value


def impact_intervals(analysis: Analysis) -> List[Tuple[float, float]]:
    """Return ``(t_start, t_end)`` of every contact interval, for plot shading."""
    return [(impact.t_start, impact.t_end) for impact in analysis.impacts]


def dvdt_curves(analysis: Analysis) -> Sequence[Tuple[str, np.ndarray]]:
    """Curves of the dV/dt panel: the recorded dV/dt and the model's -D + mismatch rate."""
    step = np.concatenate([[np.nan], np.diff(analysis.t)])
    with np.errstate(invalid='ignore', divide='ignore'):
        recorded = analysis.dV / step
        model = (analysis.mismatch - analysis.dissipated) / step
    return (('dV/dt (log)', recorded), ('-D + mismatch', model))


def hold_curves(analysis: Analysis) -> Sequence[Tuple[str, np.ndarray]]:
    """
    Curves of the hold panel: the running sums of the hold work M_k and of the dissipation.

    With the dissipation's ``DEGRADED_SHARE``: a hold work above that line at the end is a
    degraded loop.
    """
    counted = counted_ticks(analysis)
    work = np.cumsum(np.where(counted, analysis.mismatch, 0.0))
    taken = np.cumsum(np.where(counted, analysis.dissipated, 0.0))
    return (('hold work (running sum)', work), ('dissipated (running sum)', taken),
            (f'{DEGRADED_SHARE:g} x dissipated (degraded above)', DEGRADED_SHARE * taken))


def hold_note(analysis: Analysis) -> str:
    """Return the hold panel's text: the verdict, the hold share and the command delay."""
    loop = analysis.loop
    share = 'inf' if loop['hold_share_infinite'] else f'{loop["hold_share"]:.3g}'
    estimate = ' (estimated)' if loop['hold_share_estimated'] else ''
    lines = [f'verdict {analysis.verdict}',
             f'hold share {share}{estimate}, degraded above {DEGRADED_SHARE:g}']
    if loop['command_delay_p99_ticks'] is not None:
        lines.append(f'command delay p99 {loop["command_delay_p99_ticks"]:.3g} tick(s), '
                     f'fresh {100.0 * loop["fresh_share"]:.4g}%')
    if loop['V_grew']:
        lines.append(f'V grew by {loop["V_change"]:.3g} J')
    return '\n'.join(lines)


def params_json(trajectory, rtol: float, atol: float) -> Dict[str, object]:
    """Return the ``params`` section: the start parameters, the rates, the changes."""
    first = trajectory.segments[0]
    step = np.diff(trajectory.t)
    return {
        'source': trajectory.source, 'mode': trajectory.mode, 'plant': first.plant.to_dict(),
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


def log_json(trajectory, counts: Dict[str, int]) -> Dict[str, object]:
    """Return the ``log`` section: the file, its messages and how the held forces were found."""
    return {
        'path': trajectory.path, 'profile': trajectory.profile, 'library': trajectory.library,
        'truncated': trajectory.truncated, 'counts': dict(trajectory.counts),
        'commands': len(trajectory.commands), 'held_force': dict(counts),
        'decode': {topic: vars(stats) for topic, stats in trajectory.decode.items()},
    }
