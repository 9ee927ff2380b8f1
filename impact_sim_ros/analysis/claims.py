"""
The paper's claims about Table 1's cases, each judged on a simulation against a stated tolerance.

Every evaluator takes what it judges (a ``SimulationResult``, its impacts from
``impacts.simulation_impacts``) and returns a ``Claim``: the statement, the figure measured, the
tolerance with the reason for it, and pass or fail. The claims are those of MODEL.md's Table 1
("what it shows") and its "Figures ... for orientation" paragraph, plus (A15)/(A16).
The tolerances are module constants so that a test can tighten one and see the claim fail.
"""

from dataclasses import dataclass
import math
from typing import Optional, Sequence

from impact_sim_ros.analysis.decrease import check_decrease
from impact_sim_ros.model.lyapunov import dissipation, equilibrium
from impact_sim_ros.model.params import ControllerGains, InitialState
from impact_sim_ros.model.restitution import restitution_coefficient
from impact_sim_ros.model.scenario import Scenario
from impact_sim_ros.model.simulation import simulate
import numpy as np

# Relative change of V allowed where the model conserves it: the integrator keeps case 1's V
# within 2e-10 V(0) over 20 s (README, "How the simulation is exact"); 1e-8 leaves a factor 50
# for another machine's rounding and is still far below the 0.1 % a lossy impact takes.
DRIFT_TOLERANCE = 1e-8
# Spread (max - min) of the times between impacts against their mean, case 1.
PERIOD_SPREAD = 0.02
# MODEL.md gives case 2's V(20)/V(0) to one significant digit: 'near 0.1'.
CASE2_RATIO = 0.1
# MODEL.md: cases 3 and 4 end below 1e-4 V(0).
SETTLED_RATIO = 1e-4
# MODEL.md: cases 3 and 4 still bounce near t = 19 s.
LAST_BOUNCE_NEAR = 19.0
LAST_BOUNCE_WITHIN = 1.0
# MODEL.md: case 5's contact becomes permanent within about 1-2 s.
PERMANENT_WITHIN = 2.0
# Case 5's contact force over the last second of the run, peak to peak, against fw*.
FORCE_SETTLED_SHARE = 0.01
FORCE_WINDOW = 1.0
# |e(free collision) - e(A16)|: the contact integrator's tolerances are 1e-11 (relative).
FREE_COLLISION_TOLERANCE = 1e-8
# |e measured - e(A16)| per impact where no damper acts during contact (cases 1 and 2).
RESTITUTION_TOLERANCE = 0.02


@dataclass(frozen=True)
class Claim:
    """
    One claim judged.

    Attributes
    ----------
    case : str
        The case(s) it is about, e.g. ``'1'`` or ``'3, 4'``.
    statement : str
        What the paper (or MODEL.md) says.
    measured : str
        What we measured, with its numbers.
    tolerance : str
        The rule of pass, with its numbers.
    why : str
        Why that tolerance.
    passed : bool
        Whether the measurement meets the tolerance.

    """

    case: str
    statement: str
    measured: str
    tolerance: str
    why: str
    passed: bool


def _ratio(result) -> float:
    return float(result.V[-1] / result.V[0])


def v_conserved(case: int, result, tolerance: float = DRIFT_TOLERANCE) -> Claim:
    """V is constant: the largest |V(t) - V(0)| / V(0) over the run."""
    drift = float(np.max(np.abs(result.V - result.V[0])) / result.V[0])
    return Claim(
        str(case), 'marginally stable: V is constant (neither grows nor decays)',
        f'max |V(t) - V(0)| / V(0) = {drift:.3g}', f'<= {tolerance:g}',
        'the integrator holds a conserved V to about 2e-10 V(0) over 20 s; the margin covers '
        'rounding on another machine and is far below what any lossy impact takes',
        drift <= tolerance)


def periodic(case: int, result, spread: float = PERIOD_SPREAD) -> Claim:
    """Judge periodicity: the times between impact starts against their mean."""
    starts = np.array([interval.start for interval in result.contact_intervals])
    intervals = np.diff(starts)
    period = float(np.mean(intervals)) if intervals.size else math.nan
    measured = (float(np.ptp(intervals)) / period) if intervals.size > 1 else math.inf
    plant, gains = result.scenario.plant, result.scenario.gains
    manipulator = math.sqrt((plant.k1 + gains.Kp) / plant.m1)
    wall = math.sqrt(plant.k2 / plant.m2)
    half_swing = math.pi / manipulator
    contact = float(np.mean([interval.duration for interval in result.contact_intervals]))
    return Claim(
        str(case), 'the motion is periodic',
        f'period T = {period:.4g} s over {intervals.size} impact intervals (half a free swing '
        f'of the manipulator plus the contact: {half_swing + contact:.4g} s); spread of the '
        f'intervals {measured:.3g} T',
        f'spread <= {spread:g} T',
        f'the wall, once struck, rings at its own frequency (sqrt(k2/m2) = {wall:.3g} rad/s '
        f"against the manipulator's {manipulator:.3g} rad/s), so the impacts recur with a "
        'small jitter; 2 % of T is under a line width of a 20 s figure',
        measured <= spread)


def v_never_increases(case: int, result) -> Claim:
    """V' <= 0: ``check_decrease`` of the samples with its default tolerance."""
    check = check_decrease(result.t, result.V, contact=result.contact,
                           u=result.x1 - result.x2)
    t_max, increase = check.max_increase
    return Claim(
        str(case), "V never increases (V' <= 0, (14) and (20))",
        f'largest change of V between samples {increase:.3g} J (t = {t_max:.4g} s); '
        f'{len(check.violations)} sample(s) above the tolerance; {len(check.jumps_up)} '
        'return(s) into contact at u > 0 (Appendix 2: none)',
        f'increase <= {check.tolerance:.3g} J (1e-9 V(0) + rounding), no return',
        "the decrease check of `impact-sim analyze`: the integrator's truncation per sample is "
        'far below 1e-9 V(0), and 64 ulps of max V cover the rounding of V itself',
        check.ok and not check.jumps_up)


def lossless_between_contacts(case: int, result, tolerance: float = DRIFT_TOLERANCE) -> Claim:
    """Without dampers V changes only in contact: its change over noncontact samples."""
    free = ~result.contact[:-1] & ~result.contact[1:]
    change = float(np.sum(np.abs(np.diff(result.V))[free]) / result.V[0])
    impacts = len(result.contact_intervals)
    drop = 1.0 - _ratio(result)
    return Claim(
        str(case), 'the collisions alone stabilise: V is lost in contact only',
        f'V(0) - V(20) = {drop:.4g} V(0) over {impacts} contacts; sum of |dV| between '
        f'contacts {change:.3g} V(0)',
        f'between contacts <= {tolerance:g} V(0), and V(20) below V(0) by more',
        'as case 1: the integrator conserves V between contacts (c1 = c2 = Kv = 0) to about '
        '2e-10 V(0); an elastic contact, which stabilises nothing, loses no more than that',
        change <= tolerance < drop)


def ratio_rounds_to(case: int, result, target: float = CASE2_RATIO) -> Claim:
    """V(20)/V(0) equals ``target`` at one significant digit."""
    ratio = _ratio(result)
    low, high = 0.5 * target, 1.5 * target
    return Claim(
        str(case), f'V ends near {target:g} V(0) after 20 s (MODEL.md)',
        f'V(20)/V(0) = {ratio:.4g}', f'{low:g} <= V(20)/V(0) < {high:g}',
        'MODEL.md gives the figure to one significant digit', low <= ratio < high)


def ratio_below(case: int, result, bound: float = SETTLED_RATIO) -> Claim:
    """Stably controlled: V(20)/V(0) below ``bound``."""
    ratio = _ratio(result)
    return Claim(
        str(case), f'stably controlled: V ends below {bound:g} V(0) (MODEL.md)',
        f'V(20)/V(0) = {ratio:.4g}', f'< {bound:g}', "MODEL.md's own bound, no margin",
        ratio < bound)


def contact_loss(result) -> float:
    """Return the integral over the run of the contact term 2 p H u^(3/2) u'^2 of -V' [J]."""
    terms = dissipation(result.v1, result.v2, result.x1 - result.x2, result.v1 - result.v2,
                        result.fw, result.contact, result.scenario.plant, result.scenario.gains)
    return float(np.trapezoid(terms.contact_loss, result.t))


def faster_with_larger_p(slow_case: int, slow, fast_case: int, fast) -> Claim:
    """Case ``fast_case`` (larger p) ends with a smaller V(20)/V(0), by a larger contact loss."""
    ratios = (_ratio(slow), _ratio(fast))
    losses = (contact_loss(slow), contact_loss(fast))
    p = (slow.scenario.plant.p, fast.scenario.plant.p)
    return Claim(
        f'{slow_case}, {fast_case}',
        f'case {fast_case} converges faster than case {slow_case} because p is larger '
        f'({p[1]:g} against {p[0]:g} s/m)',
        f"V(20)/V(0) = {ratios[1]:.4g} against {ratios[0]:.4g}; the contact term of -V' "
        f'took {losses[1]:.4g} J against {losses[0]:.4g} J',
        f"V(20)/V(0) of case {fast_case} below, its contact loss above case {slow_case}'s",
        'strict comparisons: the claim is an order, not a size',
        ratios[1] < ratios[0] and losses[1] > losses[0])


def still_bouncing(case: int, result, near: float = LAST_BOUNCE_NEAR,
                   within: float = LAST_BOUNCE_WITHIN) -> Claim:
    """No permanent contact within the run: the last contact ends, and starts near ``near``."""
    last = result.contact_intervals[-1] if result.contact_intervals else None
    if last is None:
        measured, passed = 'no contact at all', False
    elif last.ongoing:
        measured, passed = f'last contact from t = {last.start:.4g} s, ongoing at the end', False
    else:
        measured = f'last contact from t = {last.start:.4g} s, ended at t = {last.end:.4g} s'
        passed = abs(last.start - near) <= within
    return Claim(
        str(case), f'still bounces near t = {near:g} s (MODEL.md): no permanent contact',
        measured, f'starts within {within:g} s of {near:g} s and ends before 20 s',
        'MODEL.md says "near"; one second is the spacing of the late impacts', passed)


def permanent_contact_within(case: int, result, bound: float = PERMANENT_WITHIN) -> Claim:
    """Permanent contact is reached by ``bound``: the last contact lasts to the end."""
    since = result.permanent_contact_since
    measured = ('no permanent contact' if since is None
                else f'permanent contact from t = {since:.4g} s')
    return Claim(
        str(case), f'pushing: continuous contact is reached much sooner (than in cases 3 and '
        f'4), within about 1-{bound:g} s (MODEL.md)',
        f'{measured} ({len(result.contact_intervals) - 1} impacts before)',
        f'permanent from t <= {bound:g} s', "MODEL.md's upper figure",
        since is not None and since <= bound)


def at_equilibrium(case: int, result) -> Claim:
    """x1(20), x2(20) against the closed form, within the distance that V(20) allows."""
    plant, gains = result.scenario.plant, result.scenario.gains
    rest = equilibrium(plant, gains)
    V_end = max(float(result.V[-1]), 0.0)
    # V >= (k1+Kp)(x1 - x1*)^2 + k2 (x2 - x2*)^2 (the Hertz bracket is >= 0: Phi is convex).
    bound1 = math.sqrt(V_end / (plant.k1 + gains.Kp))
    bound2 = math.sqrt(V_end / plant.k2)
    error1 = abs(float(result.x1[-1]) - rest.x1)
    error2 = abs(float(result.x2[-1]) - rest.x2)
    return Claim(
        str(case), 'contact at the equilibrium of MODEL.md ("Non-zero set-point")',
        f'x1(20) = {result.x1[-1]:.5g} m against x1* = {rest.x1:.5g} m (off {error1:.3g} m); '
        f'x2(20) = {result.x2[-1]:.5g} m against x2* = {rest.x2:.5g} m (off {error2:.3g} m)',
        f'|x1 - x1*| <= sqrt(V(20)/(k1+Kp)) = {bound1:.3g} m, |x2 - x2*| <= sqrt(V(20)/k2) '
        f'= {bound2:.3g} m',
        'V measured from the equilibrium bounds the distance to it; a wrong x1* or x2* (or a '
        'loop that settles elsewhere) breaks the bound',
        error1 <= bound1 and error2 <= bound2)


def force_settles(case: int, result, share: float = FORCE_SETTLED_SHARE,
                  window: float = FORCE_WINDOW) -> Claim:
    """Judge that fw oscillates in permanent contact, then settles at fw*."""
    rest = equilibrium(result.scenario.plant, result.scenario.gains)
    since = result.permanent_contact_since
    after = result.fw[result.t > since] if since is not None else np.zeros(0)
    peaks = int(np.sum((after[1:-1] > after[:-2]) & (after[1:-1] > after[2:])))
    late = result.fw[result.t >= result.t[-1] - window]
    swing = float(np.ptp(late)) / rest.fw
    return Claim(
        str(case), 'the contact force oscillates, then settles (at fw*)',
        f'{peaks} maxima of fw in permanent contact; over the last {window:g} s fw swings by '
        f'{swing:.3g} fw* about {np.mean(late):.4g} N (fw* = {rest.fw:.4g} N)',
        f'at least 2 maxima, and the swing <= {share:g} fw*',
        "1 % of fw* is under a line width of the figure's force axis",
        peaks >= 2 and swing <= share)


def free_collision(case: int, scenario: Scenario, v0: float,
                   tolerance: float = FREE_COLLISION_TOLERANCE) -> Claim:
    """(A15): two free masses of the case's plant, simulated, rebound with (A16)'s e."""
    plant = scenario.plant.replace(k1=0.0, k2=0.0, c1=0.0, c2=0.0)
    gains = ControllerGains(Kp=0.0, Kv=0.0, Kf=0.0, xd=0.0)
    # 1 mm apart: the first contact event carries the approach state.
    free = Scenario(plant=plant, gains=gains,
                    initial=InitialState(x1=-1e-3, v1=v0, x2=0.0, v2=0.0), name='free')
    events = simulate(free, duration=1.0, output_rate=None).events
    e_model = _event_restitution(events)
    e_a16 = restitution_coefficient(plant.p, v0)
    error = abs(e_model - e_a16) if e_model is not None else math.inf
    measured = 'no complete contact' if e_model is None else f'e = {e_model:.10g}'
    return Claim(
        str(case), '(A15): two free masses separate at -e v0, e from (A16)',
        f'm1 = {plant.m1:g} kg, m2 = {plant.m2:g} kg, p = {plant.p:g} s/m, v0 = {v0:.4g} m/s: '
        f'{measured} against (A16) {e_a16:.10g}', f'|difference| <= {tolerance:g}',
        "the contact integrator's relative tolerance is 1e-11", error <= tolerance)


def _event_restitution(events) -> Optional[float]:
    """Return rebound over approach relative speed of the first whole contact, or None."""
    if len(events) < 2 or not events[0].entering or events[1].entering:
        return None
    approach = events[0].state[1] - events[0].state[3]
    return -(events[1].state[1] - events[1].state[3]) / approach


def _measured(impacts: Sequence) -> list:
    return [impact for impact in impacts
            if impact.e_measured is not None and impact.e_predicted is not None]


def restitution_close(case: int, impacts: Sequence,
                      tolerance: float = RESTITUTION_TOLERANCE) -> Claim:
    """(A15) per impact where nothing damps the contact: |e measured - e(A16)|."""
    measured = _measured(impacts)
    errors = [impact.e_measured - impact.e_predicted for impact in measured]
    worst = max(errors, key=abs) if errors else math.nan
    return Claim(
        str(case), "(A15) in the loop: each impact's e differs from (A16) by a small amount "
        '(MODEL.md: the springs act during contact)',
        f'{len(errors)} impacts; largest e - e(A16) = {worst:.3g}',
        f'|e - e(A16)| <= {tolerance:g} at every impact',
        'MODEL.md says only "small"; 0.02 is under a tenth of the loss 1 - e = 0.25 of '
        "case 2's first impact, and every impact is listed below",
        bool(errors) and all(abs(error) <= tolerance for error in errors))


def restitution_below(case: int, impacts: Sequence) -> Claim:
    """(A15) per impact in a damped loop: the measured e is below (A16)'s."""
    measured = _measured(impacts)
    errors = [impact.e_measured - impact.e_predicted for impact in measured]
    worst = min(errors) if errors else math.nan
    closest = max(errors) if errors else math.nan
    return Claim(
        str(case), '(A15) in a damped loop: the dampers (c1 + Kv, c2) take energy during '
        "contact besides p, so each impact's e is below (A16)'s",
        f'{len(errors)} impacts; e - e(A16) from {worst:.3g} to {closest:.3g}',
        'e < e(A16) at every impact',
        'a strict order; the size of the gap is not small here (see the note on (A15))',
        bool(errors) and all(error < 0.0 for error in errors))
