"""
The figures of one simulated trajectory that a parameter study maps.

``trajectory_metrics(result)`` returns one value per ``METRICS`` entry, from the trajectory
sampled at the output rate and the exact contact intervals of the ``SimulationResult``:

verdict, max_increase, t_max_increase
    Whether V decreases and the largest ``V[k+1] - V[k]``. In continuous control V' <= 0
    holds along the solution, and ``decrease.check_decrease`` checks it sample by sample. In
    sampled control V legitimately rises by the work of the held force, so the trajectory goes
    through the analysis of a log (``analysis.analyze``) as the lockstep log the ROS loop would
    record, which accepts exactly that work; it calls the point ``'degraded'`` when that work
    adds up to more than ``loop_figures.DEGRADED_SHARE`` of the dissipation or V grew (the
    sampled loop undoes the damping: a low rate, or no damping to speak of, as in case 1).
    ``'diverged'``: the state or V left the floating point range (the integrator could not
    follow it); ``'undefined'``: k1 + Kp <= 0, so there is no Lyapunov function (13).
V0, V_end, V_ratio
    V at the start and the end [J, twice the energy], and V(end)/V(0).
settle_time
    The time from which V stays below ``SETTLE_FRACTION`` V(0) to the end, as
    ``impact-sim analyze`` reports it; empty if V is above it at the end.
impacts, permanent_contact_since
    Contacts begun after t = 0, and the start of the last contact if it lasts to the end
    (permanent within the run), as ``impact-sim simulate`` reports them.
peak_force
    The largest contact force fw at the output samples [N].
E_contact, E_damping, contact_share
    The time integrals of the terms of -V' (14)/(20) (``lyapunov.dissipation``): the contact's,
    ``contact_loss + impact_control`` (2 p H u^(3/2) u'^2 + 2 Kf fw x1'^2), and the dampers',
    ``damping_manipulator + damping_wall`` (2 (c1 + Kv) x1'^2 + 2 c2 x2'^2), in J (of V), by the
    trapezoid rule, the contact terms over the part of each tick in contact as the log analysis
    integrates them. Their sum equals V(0) - V(end) in continuous control up to the quadrature
    error, unless contact ends by the velocity condition (Appendix 2: V then drops by the Hertz
    term, which is in neither). contact_share = E_contact / (E_contact + E_damping).
violated_conditions
    The paper's stability conditions (13), (15), (18) that the point's parameters violate.
hold_work, hold_share
    Sampled control: the energy the hold (and the loop's delay) put in, against what the
    model dissipated, as the analysis's ``degraded`` verdict counts it (``loop_figures``, the
    ``loop`` section of ``analyze``): ``hold_work`` = the sum over the ticks of the held
    force's mismatch work M_k [J of V], ``hold_share`` = hold_work over the dissipation's sum
    (inf when nothing dissipates but the hold puts energy in). The point is ``'degraded'``
    when hold_share > ``loop_figures.DEGRADED_SHARE`` (or V grew), so the map of hold_share
    and that of the verdict agree. Empty in continuous control (nothing is held).
"""

from dataclasses import dataclass
import math
from typing import Dict, Optional, Tuple

from impact_sim_ros.analysis import analyze
from impact_sim_ros.analysis.decrease import check_decrease, SETTLE_FRACTION, settle_time
from impact_sim_ros.analysis.loop_figures import DEGRADED_SHARE
from impact_sim_ros.analysis.report import finite_or_none
from impact_sim_ros.analysis.sampled_check import contact_fraction
from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.integrate.sample_law import dissipation_columns
from impact_sim_ros.model.params import stability_conditions
import numpy as np

# 'degraded' last: the heatmap colours the categories in this order.
VERDICTS = ('decrease', 'violated', 'diverged', 'undefined', 'degraded')


@dataclass(frozen=True)
class Metric:
    """
    One column of figures.

    Attributes
    ----------
    name : str
        Column name.
    unit : str
        SI unit, '' for a ratio, a count or a category.
    description : str
        One line for help texts and the JSON summary.
    heatmap : bool
        Whether a heatmap of it can be drawn.
    better : str or None
        ``'lower'`` or ``'higher'`` when one end is the better one (the summary's best point),
        else None.
    log : bool
        Draw on a logarithmic colour scale (when all values are positive).
    categories : tuple of str
        For a categorical column, its values in colour order; empty for a number.
    sampled : bool
        Whether it exists in sampled control only (no heatmap of it by default otherwise).

    """

    name: str
    unit: str
    description: str
    heatmap: bool = True
    better: Optional[str] = None
    log: bool = False
    categories: Tuple[str, ...] = ()
    sampled: bool = False

    @property
    def label(self) -> str:
        """``'name [unit]'`` (or the name alone) for plots."""
        return f'{self.name} [{self.unit}]' if self.unit else self.name


METRICS: Tuple[Metric, ...] = (
    Metric('verdict', '', 'Lyapunov verdict: ' + ', '.join(VERDICTS), categories=VERDICTS),
    Metric('max_increase', 'J', 'largest increase of V between two samples (negative if V '
           'decreases at every sample)'),
    Metric('t_max_increase', 's', 'time of max_increase', heatmap=False),
    Metric('V0', 'J', 'V(0)', heatmap=False),
    Metric('V_end', 'J', 'V at the end', heatmap=False),
    Metric('V_ratio', '', 'V(end)/V(0)', better='lower', log=True),
    Metric('settle_time', 's', f'time from which V stays below {SETTLE_FRACTION:g} V(0) '
           '(empty: not below at the end)', better='lower'),
    Metric('impacts', '', 'number of impacts (contacts begun after t = 0)', better='lower'),
    # No better end: for xd = 0 a contact lasting to the end is no goal (cases 3 and 4 settle
    # bouncing), and one that merely runs over the end counts as permanent too.
    Metric('permanent_contact_since', 's', 'start of the last contact if it lasts to the end '
           '(empty: none)'),
    Metric('peak_force', 'N', 'largest contact force at the output samples', better='lower'),
    Metric('E_contact', 'J', "dissipated by the contact: integral of 2 p H u^(3/2) u'^2 + "
           "2 Kf fw x1'^2 (of V)"),
    Metric('E_damping', 'J', "dissipated by the dampers: integral of 2 (c1 + Kv) x1'^2 + "
           "2 c2 x2'^2 (of V)"),
    Metric('contact_share', '', 'E_contact / (E_contact + E_damping)'),
    Metric('violated_conditions', '', 'stability conditions (13), (15), (18) violated '
           '(empty: all hold)', heatmap=False),
    Metric('hold_work', 'J', 'sampled control: mismatch work of the held force against the '
           'law, summed over the ticks (of V)', heatmap=False, sampled=True),
    Metric('hold_share', '', 'sampled control: hold_work over the energy dissipated; '
           f'degraded above {DEGRADED_SHARE:g}', better='lower', log=True, sampled=True),
)
METRIC_NAMES: Tuple[str, ...] = tuple(metric.name for metric in METRICS)
HEATMAP_METRICS: Tuple[str, ...] = tuple(metric.name for metric in METRICS if metric.heatmap)


def metric(name: str) -> Metric:
    """Return the ``METRICS`` entry ``name``."""
    for entry in METRICS:
        if entry.name == name:
            return entry
    raise ParameterError(f'unknown metric {name!r}; valid: {", ".join(METRIC_NAMES)}')


def dissipated_energies(result) -> Tuple[float, float]:
    """Return ``(E_contact, E_damping)`` of ``result`` [J of V] (see the module docstring)."""
    plant, gains = result.scenario.plant, result.scenario.gains
    n = result.t.size
    # The terms of lyapunov.dissipation at every sample in one compiled pass (the same bits as
    # its arrays; 0 outside contact for the contact's), and the switching functions of (7).
    u, w, damping, in_contact = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    constants = (2.0 * (plant.c1 + gains.Kv), 2.0 * plant.c2, 2.0 * plant.p * plant.H,
                 2.0 * gains.Kf)
    dissipation_columns(result.x1, result.v1, result.x2, result.v2, result.fw, result.contact,
                        float(plant.p), tuple(map(float, constants)), u, w, damping, in_contact)
    h = np.diff(result.t)
    fraction = contact_fraction(result.contact, u, w)
    E_contact = float(np.sum(0.5 * h * fraction * (in_contact[:-1] + in_contact[1:])))
    E_damping = float(np.sum(0.5 * h * (damping[:-1] + damping[1:])))
    return E_contact, E_damping


def _decrease(result, values: Dict[str, object]) -> None:
    """Set the verdict, the largest increase and the hold's figures of a finite trajectory."""
    if result.control == 'sampled':
        analysis = analyze(result)
        increase, loop = analysis.max_increase, analysis.loop
        values['verdict'], values['max_increase'] = analysis.verdict, increase['dV']
        values['t_max_increase'] = increase['t']
        # The loop section's own figures: the map and the verdict count the same energy.
        values['hold_work'] = finite_or_none(loop['hold_work'])
        values['hold_share'] = loop['hold_share']
        return
    # Without contact and u: the jump report they enable is no metric.
    check = check_decrease(result.t, result.V)
    values['verdict'] = check.verdict
    values['t_max_increase'], values['max_increase'] = check.max_increase


def trajectory_metrics(result) -> Dict[str, object]:
    """
    Return the ``METRICS`` of a ``SimulationResult`` (None where a figure does not exist).

    Parameters
    ----------
    result : SimulationResult
        With sampled control it must be output at the controller's rate (``output_rate =
        sample_rate``), which the held-force check needs.

    Returns
    -------
    dict
        ``METRIC_NAMES`` -> float, int, str or None.

    """
    t, V = result.t, result.V
    # Per sample, without stacking the four columns into a copy first.
    finite_states = (np.isfinite(result.x1) & np.isfinite(result.v1) & np.isfinite(result.x2)
                     & np.isfinite(result.v2))
    undefined = bool(np.all(np.isnan(V)))
    values: Dict[str, object] = dict.fromkeys(METRIC_NAMES)
    if not np.all(finite_states) or not (undefined or np.all(np.isfinite(V))):
        values['verdict'] = 'diverged'
        values['max_increase'] = math.inf
        bad = np.flatnonzero(~(finite_states & (np.isfinite(V) | undefined)))
        values['t_max_increase'] = float(t[bad[0]])
    elif undefined:
        values['verdict'] = 'undefined'
    else:
        _decrease(result, values)
    if not undefined:
        V0, V_end = float(V[0]), float(V[-1])
        values['V0'] = finite_or_none(V0)
        values['V_end'] = V_end if not math.isnan(V_end) else None
        if V0 > 0.0 and not math.isnan(V_end):
            values['V_ratio'] = V_end / V0
        values['settle_time'] = settle_time(t, V)
    values['impacts'] = sum(1 for interval in result.contact_intervals
                            if interval.start > float(t[0]))
    values['permanent_contact_since'] = result.permanent_contact_since
    values['peak_force'] = finite_or_none(float(np.max(result.fw)))
    E_contact, E_damping = dissipated_energies(result)
    values['E_contact'] = finite_or_none(E_contact)
    values['E_damping'] = finite_or_none(E_damping)
    total = E_contact + E_damping
    if math.isfinite(total) and total > 0.0:
        values['contact_share'] = E_contact / total
    values['violated_conditions'] = '; '.join(
        f'{condition.expression} {condition.equation}'
        for condition in stability_conditions(result.scenario.plant, result.scenario.gains)
        if not condition.holds)
    return values
