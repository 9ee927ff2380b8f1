"""
Lyapunov analysis of a recorded ROS run: does V decrease, where does energy go, what do impacts do.

``analyze(log)`` evaluates the Lyapunov function V (8)-(11) (shifted for xd != 0) at every
recorded state, with the parameters of the log's ``impact_sim_ros.parameters`` metadata (or of
a given scenario, which wins) and a new segment at every parameter change on
``/parameter_events``. It reports

- the verdict: ``violated`` if the per-sample decrease check (below) fails, else ``degraded``
  if the loop's hold undoes the damping (below), else ``decrease``; with every violation;
- the loop: the command delay, the share of ticks that held a fresh command, and the hold
  share (``loop`` in the JSON);
- the energy balance: V's drop against the integrated dissipation terms (14)/(20), with the
  control-work mismatch of the held force included so that the balance closes;
- one entry per contact interval: start and end (interpolated between samples), approach and
  rebound velocity, measured restitution against (A15)/(A16), peak force and penetration, and
  V's change across it;
- convergence: V(end)/V(0), when V settles below 1e-3 V(0), whether the last contact is
  permanent and, for xd != 0, the final contact force against the equilibrium's.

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
2. The integrator. The plant integrates each tick with DOP853 at ``rtol``/``atol`` (the core
   ``Plant`` defaults 1e-10 / 1e-13 unless the log's parameters say otherwise), so each state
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

The force held in each tick is the one the plant recorded for it on ``/plant/applied``
(``core.realtime``: the message stamped t_k, ``vector.x``), in both modes: with it the check of
a realtime log is the exact one of a lockstep log. A tick without that message (a log recorded
before the plant published it, or a lost message, counted and warned about) falls back to the
rules below: in lockstep (``plant.mode`` = lockstep, or unknown) the command stamped with the
state's stamp, else the latest earlier command, else the law at the state.

Realtime logs without ``/plant/applied``
----------------------------------------
Then the log does not say which command a tick held. The plant held the last command
it has taken from its subscription (the commands come in their stamp order) and f = 0 once that
one is older than ``command_timeout``; a late tick integrates the missed ticks in a burst with
the command held then. When the plant took a command is in no log. The plant now takes every
queued command at each tick, by its DDS reception time; plants before that took them one per
executor cycle, so on a loaded machine they held commands that arrived seconds before (3.4 s
seen), each fresh by its taking, whatever its stamp. The check holds for both. So the
candidates of tick k -> k+1 are 0 and the commands

a. answering a state published before the tick was computed: stamp <= t_k;
b. that had reached the plant before it published state k+1. A command reaches the plant and
   the recorder at nearly the same time, and the recorder's log time is the DDS reception
   time, which its executor does not delay: the recorder received them before it received
   state k+1, give or take ``RECEIPT_MARGIN``;
c. not older than a command the plant held at an earlier tick: the held command only moves
   forward.

The check passes if some sequence of held forces, each a candidate of its tick and the commands
in order, explains every tick. That is decided exactly, tick by tick: the earliest command the
plant can still hold moves forward only at a tick that neither it nor 0 explains, to the first
command that does; a tick that no candidate explains is a violation. The check is weaker than in
lockstep: it catches energy that no command the plant can have held explains (an impulse, a rise
beyond ``2 max|F| |dx1|``), not a held force that is off by less than the spread of the
candidates. The excess and the energy balance reported for a realtime log are those of one
explaining candidate per tick, the one of a few (0, the command the check settled on, the newest
ones) that closes the tick's energy balance best.

The digital loop: command delay, hold share and the degraded verdict
---------------------------------------------------------------------
The per-sample check accepts every rise of V that the held force's work explains, however
large; a delayed loop can so pass it while its hold undoes the damping (``MODEL.md``, "The
digital loop"). The ``loop`` figures say how far:

- the command delay, t_k - t_answered, of every tick that had a command (fresh or stale), as
  p50, p99 and max, in seconds and in ticks (times ``rate_hz``), and the counts of fresh, stale
  and none ticks with ``fresh_share``; from ``/plant/applied``, or for a lockstep log without
  it from the exact command matches (delay 0); a realtime log without it has none;
- ``hold_work`` = the sum of M_k over the ticks checked (the mismatch work of the held force
  against the law), ``dissipated`` = the sum of D_k, and ``hold_share`` = their ratio (inf if
  nothing dissipates but the hold puts energy in). For a realtime log without the topic the
  forces are those the candidate check settled on, and the share is an estimate.

The loop is ``degraded`` when ``hold_share`` > ``DEGRADED_SHARE`` = 0.25, or when V grew: the
net change of V within the segments is above the sum of the ticks' tolerances. The threshold
was measured with an offline delayed sampled loop (1 kHz, 10 s, the force held over
``[t_k, t_k+1)`` the law at state k - d, f = 0 while k < d), hold_share by d:

    d         0       1       2      5      10     20     50     100              300
    case 2    0.014   0.042   0.070  0.15   0.29   0.52   0.92   1.02 (V grows)
    case 3    0.0023  0.0070  0.012  0.027  0.053  0.11   0.35   0.84             1.06 (V 214x)
    case 5    0.0021  0.0067  0.012  0.029  0.066  0.17   0.73   1.02 (V 1.8x)

(case 2 has no dampers, only the contact dissipates; case 4 is about case 3; at d = 100 case 3
ends at V(10)/V(0) = 0.017 against 0.0025 at d = 0). A healthy loop (d <= 2) stays below
``HEALTHY_SHARE`` = 0.07 in every Table 1 case; at share 1 the hold puts in all the dampers
take out and V stops decaying. 0.25 flags a loop well before that, with 3.5x margin over the
healthy worst case. The share grows with the tick too (the hold of d = 0 lags half a tick):
case 2 in lockstep at 50 Hz gives 0.21.

Each time the plant held f = 0 because the controller had been silent for longer than
``command_timeout`` after a state (``command_outages``: the plant's rule on the recorder's
receive times) is listed ("controller silent" in the summary): a controller that died or
stalled, or none yet at the start.

Energy balance
--------------
``residual_k = dV_k + T_k[D] - M_k`` with ``T_k`` the trapezoid over the tick, the contact
terms only over the part of the tick in contact (the crossing interpolated linearly). Its
running sum compared with V(0) of the segment is ``max_residual_rel``; it is the quadrature
error of the passive dissipation and shrinks as h^2. A tick where contact ends by the velocity
condition (u > 0 at both samples) drops the Hertz term of V at once (Appendix 2); its residual is
reported as ``jump_loss`` and left out of the running sum.
"""

from dataclasses import dataclass, field
import inspect
import math
from typing import Dict, List, Optional, Sequence, Tuple

from impact_sim_ros.contract import (
    APPLIED_FRESH, APPLIED_NONE, APPLIED_STALE, APPLIED_TOPIC, DEFAULT_COMMAND_TIMEOUT)
from impact_sim_ros.errors import AnalysisError
from impact_sim_ros.model.dynamics import contact_force, contact_state
from impact_sim_ros.model.lyapunov import (
    dissipation, equilibrium, lyapunov, SETTLE_FRACTION, settle_time)
from impact_sim_ros.model.params import ControllerGains, PlantParams, stability_conditions
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.model.restitution import restitution_coefficient
import numpy as np

EPS = float(np.finfo(float).eps)
# A step between stamps longer than this many median periods is a gap in the log.
GAP_FACTOR = 1.5
# Safety factors of the tolerance (see the module docstring).
ROUNDING_FACTOR = 16.0
INTEGRATOR_FACTOR = 8.0
# Ticks up to this long [s] get the budget of 4 integrator steps; longer ones proportionally more.
STEP_BUDGET_PERIOD = 0.005
# A loop whose held force's mismatch work exceeds this share of the dissipation is degraded;
# a healthy one (delay <= 2 ticks) stays below HEALTHY_SHARE (module docstring).
DEGRADED_SHARE = 0.25
HEALTHY_SHARE = 0.07
# Violations listed in full in to_json(); the count is always complete.
MAX_LISTED_VIOLATIONS = 1000
_PLANT_DEFAULTS = inspect.signature(Plant.__init__).parameters
DEFAULT_RTOL = float(_PLANT_DEFAULTS['rtol'].default)
DEFAULT_ATOL = float(_PLANT_DEFAULTS['atol'].default)
# Realtime logs: the plant and the recorder receive a command at (nearly) the same time; the
# recorder's receive time (the log time) may lag the plant's by at most this [s].
RECEIPT_MARGIN = 0.005
MAX_LISTED_OUTAGES = 10
# The plant's command_timeout when the log does not say [s] (the node's default).
# Realtime check: commands tried one by one before the rest of a tick's candidates at once, and
# the newest candidates tried for the force reported.
_SCAN_AHEAD = 32
_REPORT_DEPTH = 8
_CONTROLLER_DEFAULTS = {'Kf': 0.0, 'xd': 0.0}


@dataclass(frozen=True)
class Segment:
    """Samples ``start`` .. ``stop - 1`` analysed with one set of parameters."""

    index: int
    start: int
    stop: int
    t_start: float
    t_end: float
    plant: PlantParams
    gains: ControllerGains
    changes: Tuple[str, ...] = ()


@dataclass(frozen=True)
class Impact:
    """
    One contact interval.

    Times are interpolated between the samples around each contact change: a cubic Hermite
    interpolant of u (u and u' are both recorded) for a change at u = 0, linear in u' for one
    by the velocity condition. Velocities are relative (u' = x1' - x2'); ``v_approach`` > 0 at
    the start, ``v_rebound`` = -u' > 0 at the end. ``dV`` = V(first sample after) - V(last
    sample before), negative when the contact took energy.
    """

    t_start: float
    t_end: float
    v_approach: Optional[float]
    v_rebound: Optional[float]
    e_measured: Optional[float]
    e_predicted: Optional[float]
    peak_force: float
    peak_penetration: float
    dV: Optional[float]
    start_cause: str  # 'penetration', 'velocity' or 'log start'
    end_cause: str  # 'penetration', 'velocity' or 'ongoing'
    samples: int

    @property
    def duration(self) -> float:
        return self.t_end - self.t_start

    @property
    def ongoing(self) -> bool:
        return self.end_cause == 'ongoing'


def _finite(value) -> Optional[float]:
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
    impacts: List[Impact]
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
            'v_approach': _finite(impact.v_approach), 'v_rebound': _finite(impact.v_rebound),
            'e_measured': _finite(impact.e_measured),
            'e_predicted': _finite(impact.e_predicted), 'peak_force': impact.peak_force,
            'peak_penetration': impact.peak_penetration, 'dV': _finite(impact.dV),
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
        lines += self._loop_lines()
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
        impacts = [impact for impact in self.impacts if impact.start_cause != 'log start']
        lines.append(f'contacts:       {len(self.impacts)} interval(s), {len(impacts)} impact(s)')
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
        convergence = self.convergence
        settle = convergence['settled_at']
        if settle is not None:
            lines.append(f'settles:        V < {SETTLE_FRACTION:g} V(0) from t = {settle:.6g} s')
        else:
            lines.append(f'settles:        V not below {SETTLE_FRACTION:g} V(0) at the end')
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
        return '\n'.join(lines)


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
        return _finite(value)
    return value


# -- parameters --------------------------------------------------------------------------------

def _number(key: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise AnalysisError(f'parameter {key} = {value!r} is not a number')
    return float(value)


def _initial_parameters(values: Dict[str, object], scenario):
    """(plant, gains, source) from the metadata or the scenario."""
    if scenario is not None:
        return scenario.plant, scenario.gains, 'scenario'
    if not values:
        raise AnalysisError('the log has no impact_sim_ros.parameters metadata; give the '
                            'parameters (--params-file)')
    plant_names = PlantParams.names()
    missing = [f'plant.{name}' for name in plant_names if f'plant.{name}' not in values]
    missing += [f'controller.{name}' for name in ControllerGains.names()
                if f'controller.{name}' not in values and name not in _CONTROLLER_DEFAULTS]
    if missing:
        raise AnalysisError(f'the log\'s parameters lack {", ".join(missing)}; give the '
                            'parameters (--params-file)')
    try:
        plant = PlantParams(**{name: _number(f'plant.{name}', values[f'plant.{name}'])
                               for name in plant_names})
        gains = ControllerGains(**{
            name: _number(f'controller.{name}',
                          values.get(f'controller.{name}', _CONTROLLER_DEFAULTS.get(name)))
            for name in ControllerGains.names()})
    except ValueError as error:
        raise AnalysisError(f"the log's parameters are invalid: {error}") from None
    return plant, gains, 'log metadata'


def _segments(log, plant: PlantParams, gains: ControllerGains,
              warnings: List[str]) -> List[Segment]:
    """Split the samples at every parameter change that changes a value."""
    states = log.states
    n = len(states)
    current: Dict[str, object] = dict(log.parameters.initial)
    current.update({f'plant.{k}': v for k, v in plant.to_dict().items()})
    current.update({f'controller.{k}': v for k, v in gains.to_dict().items()})
    model_keys = ({f'plant.{k}' for k in PlantParams.names()}
                  | {f'controller.{k}' for k in ControllerGains.names()})
    log_times = np.maximum.accumulate(states.log_time_ns)
    segments: List[Segment] = []
    start, notes = 0, []
    for change in log.parameters.changes:
        section = change.node.rstrip('/').split('/')[-1]
        key = f'{section}.{change.name}'
        if key in current and current[key] == change.value:
            continue
        if key not in current and key not in model_keys:
            # A node parameter the start record does not list (declared later): no change of
            # anything the analysis knows, so no new segment.
            current[key] = change.value
            continue
        new_plant, new_gains = plant, gains
        if key in model_keys:
            try:
                value = _number(key, change.value)
                if key.startswith('plant.'):
                    new_plant = plant.replace(**{change.name: value})
                else:
                    new_gains = gains.replace(**{change.name: value})
            except ValueError as error:
                warnings.append(f'ignored the parameter change {key} = {change.value!r} at '
                                f'log time {change.t_log:.6f} s: {error}')
                continue
        current[key] = change.value
        note = f'{key} = {change.value!r}'
        index = int(np.searchsorted(log_times, change.log_time_ns, side='right'))
        if index >= n:
            warnings.append(f'parameter change {note} after the last state: no effect here')
            continue
        if index > start:
            segments.append(_segment(len(segments), start, index, states, plant, gains, notes))
            start, notes = index, []
        notes.append(note)
        plant, gains = new_plant, new_gains
    segments.append(_segment(len(segments), start, n, states, plant, gains, notes))
    return segments


def _segment(index, start, stop, states, plant, gains, notes) -> Segment:
    return Segment(index=index, start=start, stop=stop, t_start=float(states.t[start]),
                   t_end=float(states.t[stop - 1]), plant=plant, gains=gains,
                   changes=tuple(notes))


# -- the held force ----------------------------------------------------------------------------

def _held_forces(stamp_ns: np.ndarray, commands, law: np.ndarray, counts: Dict[str, int],
                 counted: np.ndarray) -> np.ndarray:
    """
    Force held over each tick k -> k+1 of a lockstep log (module docstring), one per tick.

    Only the ticks ``counted`` (those without an applied message) go into ``counts``.
    """
    ticks = stamp_ns[:-1]
    if len(commands) == 0:
        counts['law'] += int(np.count_nonzero(counted))
        return law[:-1].copy()
    cstamp, cforce = commands.stamp_ns, commands.f
    latest = np.searchsorted(cstamp, ticks, side='right') - 1
    has = latest >= 0
    safe = np.maximum(latest, 0)
    exact = has & (cstamp[safe] == ticks)
    counts['exact'] += int(np.count_nonzero(exact & counted))
    counts['held'] += int(np.count_nonzero(has & ~exact & counted))
    counts['law'] += int(np.count_nonzero(~has & counted))
    return np.where(has, cforce[safe], law[:-1])


@dataclass
class _Held:
    """What the realtime check carries from one segment to the next."""

    # The earliest command the plant can still hold (index into the log's commands): the
    # plant holds commands in the order it receives them, which is their stamp order.
    earliest: int = 0


def _newest_receivable(stamp_ns: np.ndarray, log_time_ns: np.ndarray, commands) -> np.ndarray:
    """
    Per tick k -> k+1: the newest command the plant can have applied in it (-1: none).

    That command answers a state published before the tick was computed (stamp <= the tick's
    stamp) and reached the plant before state k+1 was published, so the recorder received it
    before state k+1 (log times), within ``RECEIPT_MARGIN`` for the two receptions.
    """
    by_stamp = np.searchsorted(commands.stamp_ns, stamp_ns[:-1], side='right') - 1
    # Largest j with log_time[j] <= limit: search the suffix minima (non-decreasing).
    suffix_minimum = np.minimum.accumulate(commands.log_time_ns[::-1])[::-1]
    limit = log_time_ns[1:] + int(RECEIPT_MARGIN * 1e9)
    by_receipt = np.searchsorted(suffix_minimum, limit, side='right') - 1
    return np.maximum.accumulate(np.minimum(by_stamp, by_receipt))


def _realtime_forces(excess0: np.ndarray, dx1: np.ndarray, tolerance: np.ndarray,
                     newest: np.ndarray, force: np.ndarray, residual0: np.ndarray,
                     held: _Held) -> np.ndarray:
    """
    Force taken for each tick of a realtime log (see the module docstring), one per tick.

    A force F explains tick k if ``excess0[k] - 2 F dx1[k] <= tolerance[k]`` (the excess is
    linear in the held force). The candidates of tick k are 0 and the commands ``earliest ..
    newest[k]``; the plant's commands go in order, so ``earliest`` only moves forward, to the
    first command that explains a tick that neither it nor 0 explains (the least it must have
    reached: a check that some monotone sequence of held commands explains every tick).
    Ticks with a non-finite excess are left alone.

    Returned: the force of each tick (for the reported excess and the energy balance). Of an
    explained tick, the candidate that closes the tick's energy balance best (``residual0`` is
    its residual with F = 0; F adds ``-2 F dx1``) among those that explain it: 0, the command
    the check settled on and the last ``_REPORT_DEPTH`` candidates (among them the one held
    when the loop keeps up). Of an unexplained tick (a violation), the candidate that explains
    the most.
    """
    ticks = excess0.size
    forces = force.tolist()
    low = np.empty(ticks, dtype=np.int64)  # ``earliest`` at each tick
    choice = np.full(ticks, -1, dtype=np.int64)  # command index, -1 for 0
    unexplained: List[int] = []
    earliest = held.earliest
    for k, (e0, d, tol, top) in enumerate(zip(excess0.tolist(), dx1.tolist(),
                                              tolerance.tolist(), newest.tolist())):
        low[k] = earliest
        if not (math.isfinite(e0) and math.isfinite(tol)):
            continue
        if earliest <= top and e0 - 2.0 * forces[earliest] * d <= tol:
            choice[k] = earliest
            continue
        if e0 <= tol:
            continue  # 0: the command held had gone stale, or none had come yet
        found = -1
        end = min(top, earliest + _SCAN_AHEAD)
        for j in range(earliest + 1, end + 1):
            if e0 - 2.0 * forces[j] * d <= tol:
                found = j
                break
        if found < 0 and top > end:
            rest = np.flatnonzero(e0 - 2.0 * force[end + 1:top + 1] * d <= tol)
            if rest.size:
                found = end + 1 + int(rest[0])
        if found < 0:
            unexplained.append(k)
            continue
        earliest = found
        low[k] = earliest
        choice[k] = found
    held.earliest = earliest

    # Reported: of the explaining candidates tried, the one with the smallest residual.
    values = np.where(choice >= 0, force[np.clip(choice, 0, max(force.size - 1, 0))], 0.0)
    explained = np.isfinite(excess0) & np.isfinite(tolerance) & np.isfinite(residual0)
    explained[unexplained] = False
    score = np.where(explained, np.abs(residual0 - 2.0 * values * dx1), np.inf)
    better = explained & (excess0 <= tolerance) & (np.abs(residual0) < score)
    values[better], score[better] = 0.0, np.abs(residual0[better])
    for depth in range(_REPORT_DEPTH):
        candidate = newest - depth
        usable = explained & (candidate >= low) & (candidate >= 0)
        if not np.any(usable):
            break
        tried = force[np.clip(candidate, 0, force.size - 1)]
        fit = np.abs(residual0 - 2.0 * tried * dx1)
        better = usable & (excess0 - 2.0 * tried * dx1 <= tolerance) & (fit < score)
        values[better], score[better] = tried[better], fit[better]
    for k in unexplained:
        span = force[low[k]:newest[k] + 1] if newest[k] >= low[k] else force[:0]
        best = 0.0
        if span.size:
            extreme = float(span.max() if dx1[k] > 0.0 else span.min())
            if extreme * dx1[k] > 0.0:
                best = extreme
        values[k] = best
    return values


# -- one segment -------------------------------------------------------------------------------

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


def _tolerance(segment: Segment, x1, v1, x2, v2, fw, V, rest, hertz, h, dx1, own_trapezoid,
               force_size, force: Optional[np.ndarray], rtol: float,
               atol: float) -> np.ndarray:
    """
    Return the tolerance of each tick (module docstring) for the held ``force``.

    ``force_size`` is ``|force|``; with ``force`` None (a realtime log, the force not known)
    it is a bound on ``|force|`` and the spring term takes ``|k1 x1 + H u^1.5| + force_size``.
    """
    plant, gains = segment.plant, segment.gains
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
        + np.abs(own_trapezoid))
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


def _analyse_segment(segment: Segment, states, commands, realtime: bool, held: _Held,
                     rtol: float, atol: float, period: float, counts: Dict[str, int],
                     recorded: np.ndarray) -> _Tick:
    """
    Analyse one segment; ``recorded`` is the applied force of each of its ticks (NaN: none).

    A tick with an applied message is checked with that force, exactly, in both modes; the
    others by the rules for logs without ``/plant/applied`` (the lockstep command match, or the
    realtime candidates).
    """
    span = slice(segment.start, segment.stop)
    t = states.t[span]
    x1, v1, x2, v2, fw = (states.x1[span], states.v1[span], states.x2[span], states.v2[span],
                          states.fw[span])
    plant, gains = segment.plant, segment.gains
    n = t.size
    contact = np.asarray(contact_state(x1, v1, x2, v2, plant.p), dtype=bool).reshape(n)
    u = x1 - x2
    du = v1 - v2
    expected = np.asarray(contact_force(x1, v1, x2, v2, plant), dtype=float).reshape(n)
    fw_mismatch = int(np.count_nonzero(
        np.abs(expected - fw) > 1e-9 * np.maximum(1.0, np.abs(expected))))
    try:
        rest = equilibrium(plant, gains)
        V = np.asarray(lyapunov(x1, v1, x2, v2, contact, plant, gains, equilibrium=rest),
                       dtype=float).reshape(n)
        lyapunov_ok = True
    except ValueError:
        rest = None
        V = np.full(n, np.nan)
        lyapunov_ok = False

    h = np.diff(t)
    dx1 = np.diff(x1)
    dV = np.diff(V)
    law = -gains.Kp * (x1 - gains.xd) - gains.Kv * v1 - gains.Kf * fw * v1
    own = 2.0 * (gains.Kv + gains.Kf * fw) * v1 ** 2
    own_trapezoid = 0.5 * h * (own[:-1] + own[1:])
    # A tick longer than 1.5 periods is a gap (lost messages): the held force is unknown there.
    gap = h > GAP_FACTOR * period
    hertz = plant.H * np.where(contact, np.maximum(u, 0.0), 0.0) ** 1.5
    # Dissipation terms; contact terms only over the part of the tick in contact.
    terms = dissipation(v1, v2, u, du, fw, contact, plant, gains)
    smooth = np.broadcast_to(terms.damping_manipulator + terms.damping_wall, (n,))
    impact = np.broadcast_to(terms.contact_loss + terms.impact_control, (n,))
    fraction = contact_fraction(contact, u, 1.0 + plant.p * du)
    impact_sum = np.where(contact[:-1], impact[:-1], 0.0) + np.where(contact[1:], impact[1:], 0.0)
    dissipated = 0.5 * h * (smooth[:-1] + smooth[1:]) + 0.5 * h * fraction * impact_sum
    exact = np.isfinite(recorded)
    counts['applied'] += int(np.count_nonzero(exact))
    candidates = realtime and len(commands) > 0 and not np.all(exact)
    if candidates:
        # The excess falls by 2 F dx1 with the held force F; the tolerance is taken at the
        # largest |F| of any candidate, so that it bounds the one of every candidate.
        excess0 = dV - (dx1 * (gains.Kp * dx1 - 2.0 * law[:-1]
                               - 2.0 * (gains.Kv + gains.Kf * fw[:-1]) * v1[:-1])
                        + own_trapezoid)
        largest = float(np.max(np.abs(commands.f)))
        candidate_tolerance = _tolerance(segment, x1, v1, x2, v2, fw, V, rest, hertz, h, dx1,
                                         own_trapezoid, largest, None, rtol, atol)
        newest = _newest_receivable(states.stamp_ns[span], states.log_time_ns[span], commands)
        # Ticks whose force the log records are left out (NaN): they say nothing about
        # which command the plant had reached.
        candidate = _realtime_forces(np.where(gap | exact, np.nan, excess0), dx1,
                                     candidate_tolerance, newest, commands.f,
                                     excess0 + dissipated, held)
        counts['window'] += int(np.count_nonzero(~exact))
        force = np.where(exact, recorded, candidate)
        # As the candidate check computed them: the excess is linear in the force.
        candidate_excess = excess0 - 2.0 * force * dx1
    else:
        force = _held_forces(states.stamp_ns[span], commands, law, counts, ~exact)
        force = np.where(exact, recorded, force)
    if candidates and not np.any(exact):
        # A log without /plant/applied: the rule for such logs alone, as it always was.
        excess, tolerance = candidate_excess, candidate_tolerance
        mismatch = dV - excess
    else:
        closed_form = dx1 * (gains.Kp * dx1 + 2.0 * (force - law[:-1])
                             - 2.0 * (gains.Kv + gains.Kf * fw[:-1]) * v1[:-1])
        mismatch = closed_form + own_trapezoid
        excess = dV - mismatch
        tolerance = _tolerance(segment, x1, v1, x2, v2, fw, V, rest, hertz, h, dx1,
                               own_trapezoid, np.abs(force), force, rtol, atol)
        if candidates:
            excess = np.where(exact, excess, candidate_excess)
            mismatch = np.where(exact, mismatch, dV - excess)
            tolerance = np.where(exact, tolerance, candidate_tolerance)
    residual = dV + dissipated - mismatch
    penetrated = (u[:-1] > 0.0) & (u[1:] > 0.0)
    jump_down = contact[:-1] & ~contact[1:] & penetrated
    jump_up = ~contact[:-1] & contact[1:] & penetrated
    if np.any(gap):
        excess = np.where(gap, np.nan, excess)
        residual = np.where(gap, 0.0, residual)
    return _Tick(contact=contact, V=V, dV=dV, mismatch=mismatch, dissipated=dissipated,
                 excess=excess, tolerance=tolerance, residual=residual, jump_down=jump_down,
                 jump_up=jump_up, fw_mismatch=fw_mismatch, lyapunov_ok=lyapunov_ok,
                 gaps=int(np.count_nonzero(gap)), estimated=~exact if candidates else
                 np.zeros(n - 1, dtype=bool))


# -- contact intervals -------------------------------------------------------------------------

def _hermite(s, ua, da, ub, db, h):
    """Cubic Hermite interpolant of u on [0, 1] (u' = d) and its time derivative at s."""
    s2, s3 = s * s, s * s * s
    value = ((2 * s3 - 3 * s2 + 1) * ua + (s3 - 2 * s2 + s) * h * da
             + (-2 * s3 + 3 * s2) * ub + (s3 - s2) * h * db)
    slope = ((6 * s2 - 6 * s) * ua / h + (3 * s2 - 4 * s + 1) * da
             + (-6 * s2 + 6 * s) * ub / h + (3 * s2 - 2 * s) * db)
    return value, slope


def _crossings(ta, tb, ua, da, ub, db, p) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Time and u' where contact changes between samples a and b, and whether by penetration.

    Element-wise over arrays, one element per contact change: a change of sign of u is found
    by bisection of the Hermite interpolant (80 halvings, all elements at once), else the
    velocity condition 1 + p u' = 0 is interpolated linearly.
    """
    h = tb - ta
    by_u = ((ua < 0.0) != (ub < 0.0)) & (h > 0.0)
    width = np.where(h > 0.0, h, 1.0)
    low = np.zeros(ta.size)
    high = np.ones(ta.size)
    negative_at_low = ua < 0.0
    for _ in range(80):
        middle = 0.5 * (low + high)
        value, _ = _hermite(middle, ua, da, ub, db, width)
        below = (value < 0.0) == negative_at_low
        low = np.where(below, middle, low)
        high = np.where(below, high, middle)
    s_u = 0.5 * (low + high)
    slope_u = _hermite(s_u, ua, da, ub, db, width)[1]
    wa, wb = 1.0 + p * da, 1.0 + p * db
    same = wa == wb
    s_v = np.where(same, 0.5, wa / np.where(same, 1.0, wa - wb))
    s_v = np.minimum(np.maximum(s_v, 0.0), 1.0)
    t = np.where(by_u, ta + s_u * h, ta + s_v * h)
    slope = np.where(by_u, slope_u, da + s_v * (db - da))
    return t, slope, by_u


def _impacts(t, u, du, contact, fw, V, p) -> List[Impact]:
    n = t.size
    edges = np.diff(contact.astype(np.int8))
    starts = np.flatnonzero(edges == 1) + 1
    stops = np.flatnonzero(edges == -1)
    if contact[0]:
        starts = np.concatenate([[0], starts])
    if contact[-1]:
        stops = np.concatenate([stops, [n - 1]])
    # The changes into contact (sample first - 1 -> first) and out of it (last -> last + 1).
    enter = starts[starts > 0]
    t_in, v_in, u_in = _crossings(t[enter - 1], t[enter], u[enter - 1], du[enter - 1],
                                  u[enter], du[enter], p[enter])
    leave = stops[stops < n - 1]
    t_out, slope_out, u_out = _crossings(t[leave], t[leave + 1], u[leave], du[leave],
                                         u[leave + 1], du[leave + 1], p[leave])
    entering = dict(zip(enter.tolist(), zip(t_in.tolist(), v_in.tolist(), u_in.tolist())))
    leaving = dict(zip(leave.tolist(), zip(t_out.tolist(), slope_out.tolist(),
                                           u_out.tolist())))
    cause = {True: 'penetration', False: 'velocity'}
    impacts = []
    for first, last in zip(starts.tolist(), stops.tolist()):
        if first == 0:
            t_start, v_approach, start_cause = float(t[0]), None, 'log start'
        else:
            t_start, v_approach, penetration = entering[first]
            start_cause = cause[penetration]
        if last == n - 1:
            t_end, v_rebound, end_cause = float(t[-1]), None, 'ongoing'
        else:
            t_end, slope, penetration = leaving[last]
            v_rebound, end_cause = -slope, cause[penetration]
        e_measured = e_predicted = None
        if v_approach is not None and v_approach > 0.0:
            e_predicted = restitution_coefficient(float(p[first]), float(v_approach))
            if v_rebound is not None:
                e_measured = v_rebound / v_approach
        before = V[first - 1] if first > 0 else np.nan
        after = V[last + 1] if last < n - 1 else np.nan
        impacts.append(Impact(
            t_start=float(t_start), t_end=float(t_end),
            v_approach=None if v_approach is None else float(v_approach),
            v_rebound=None if v_rebound is None else float(v_rebound),
            e_measured=None if e_measured is None else float(e_measured),
            e_predicted=e_predicted, peak_force=float(np.max(fw[first:last + 1])),
            peak_penetration=float(np.max(u[first:last + 1])),
            dV=_finite(after - before), start_cause=start_cause, end_cause=end_cause,
            samples=last - first + 1))
    return impacts


# -- the loop: delays, hold energy, degraded -----------------------------------------------------

def _recorded_forces(stamp_ns: np.ndarray, applied) -> np.ndarray:
    """Return, per state, the force the applied message stamped with it held (NaN: none)."""
    forces = np.full(stamp_ns.size, np.nan)
    if len(applied):
        index = np.minimum(np.searchsorted(applied.stamp_ns, stamp_ns), len(applied) - 1)
        match = applied.stamp_ns[index] == stamp_ns
        forces[match] = applied.f[index[match]]
    return forces


def _quantile(ordered: np.ndarray, q: float) -> Optional[float]:
    """Return the ``q`` quantile of sorted values by the plant's rule (``DelayWindow``)."""
    if not ordered.size:
        return None
    return float(ordered[min(ordered.size - 1, int(q * ordered.size))])


def _loop_figures(applied, counts: Dict[str, int], ticks: int, values: Dict[str, object],
                  period: float, realtime: bool) -> Dict[str, object]:
    """
    Return the command delay and freshness figures of the ``loop`` section.

    From ``/plant/applied`` if the log has it (every message, one per tick the plant ran), else
    for a lockstep log from the exact command matches (delay 0), else (a realtime log recorded
    before the topic) none.
    """
    rate = _float_parameter(values, 'plant.rate_hz', math.nan)
    if not rate > 0.0:
        rate = 1.0 / period if period > 0.0 else math.nan
    unrecorded = counts['held'] + counts['law'] + counts['window']
    figures: Dict[str, object] = {
        'source': None, 'rate_hz': rate, 'ticks': ticks, 'fresh_ticks': None,
        'stale_ticks': None, 'none_ticks': None, 'fresh_share': None,
        'unrecorded_ticks': unrecorded}
    for name in ('p50', 'p99', 'max'):
        figures[f'command_delay_{name}_s'] = None
        figures[f'command_delay_{name}_ticks'] = None
    if len(applied):
        code = applied.code
        delays = np.sort(applied.delay_s[code != APPLIED_NONE])
        figures.update(
            source=APPLIED_TOPIC, ticks=len(applied),
            fresh_ticks=int(np.count_nonzero(code == APPLIED_FRESH)),
            stale_ticks=int(np.count_nonzero(code == APPLIED_STALE)),
            none_ticks=int(np.count_nonzero(code == APPLIED_NONE)))
    elif not realtime:
        # The lockstep plant waits for the command answering each state: delay 0 whenever
        # the log holds that command; of the other ticks the log does not tell.
        delays = np.zeros(counts['exact'])
        figures.update(source='lockstep commands', fresh_ticks=counts['exact'],
                       stale_ticks=0, none_ticks=0)
    else:
        return figures
    ticks = figures['ticks']
    figures['fresh_share'] = figures['fresh_ticks'] / ticks if ticks else None
    for name, q in (('p50', 0.5), ('p99', 0.99), ('max', 1.0)):
        delay = _quantile(delays, q)
        figures[f'command_delay_{name}_s'] = delay
        figures[f'command_delay_{name}_ticks'] = None if delay is None else delay * rate
    return figures


def _hold_figures(ticks, mismatch: np.ndarray, dissipated: np.ndarray, excess: np.ndarray,
                  tolerances: np.ndarray) -> Dict[str, object]:
    """
    Return the hold energy figures of the ``loop`` section (module docstring).

    Sums over the ticks checked (not the gaps, not where V is not finite): ``hold_work`` of
    M_k, ``dissipated`` of D_k, their ratio ``hold_share``, and V's net change within the
    segments, ``V_change``, which counts as growth (``V_grew``) beyond the sum of the check's
    tolerances (rounding, when the loop rests).
    """
    counted = (np.isfinite(excess) & np.isfinite(mismatch) & np.isfinite(dissipated)
               & np.isfinite(tolerances))
    hold_work = float(np.sum(mismatch[counted]))
    taken = float(np.sum(dissipated[counted]))
    if taken > 0.0:
        share = hold_work / taken
    else:
        share = math.inf if hold_work > 0.0 else 0.0
    change = 0.0
    for tick in ticks:
        if tick.V.size and np.isfinite(tick.V[0]) and np.isfinite(tick.V[-1]):
            change += float(tick.V[-1] - tick.V[0])
    estimated = bool(any(np.any(tick.estimated) for tick in ticks))
    return {'hold_work': hold_work, 'dissipated': taken, 'hold_share': share,
            'hold_share_infinite': share == math.inf, 'hold_share_estimated': estimated,
            'degraded_share': DEGRADED_SHARE, 'V_change': change,
            'V_grew': change > float(np.sum(tolerances[counted]))}


def _degraded_reasons(loop: Dict[str, object]) -> List[str]:
    """Return why the loop is degraded (empty: it is not); sets ``loop['degraded_by']``."""
    reasons, causes = [], []
    share = loop['hold_share']
    estimate = ' (estimated: the held forces are not recorded)' if (
        loop['hold_share_estimated']) else ''
    if share > DEGRADED_SHARE:
        causes.append('hold_share')
        reasons.append(f'hold share {share:.3g} > {DEGRADED_SHARE:g}{estimate}: the held force '
                       f'did {loop["hold_work"]:.3g} J of mismatch work against the '
                       f'{loop["dissipated"]:.3g} J the model dissipated (a healthy loop, '
                       f'delay <= 2 ticks, stays below {HEALTHY_SHARE:g})')
    if loop['V_grew']:
        causes.append('V_grew')
        reasons.append(f'V grew by {loop["V_change"]:.3g} J over the log: the held force put '
                       'in more than the model dissipated')
    loop['degraded_by'] = causes
    return reasons


# -- the analysis ------------------------------------------------------------------------------

def _float_parameter(values: Dict[str, object], key: str, default: float) -> float:
    value = values.get(key)
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return default


def _point(t: np.ndarray, dV: np.ndarray, excess: np.ndarray, index: int,
           tolerance: Optional[np.ndarray] = None) -> Dict[str, float]:
    point = {'t': float(t[index]), 'dV': float(dV[index]), 'excess': float(excess[index])}
    if tolerance is not None:
        point['tolerance'] = float(tolerance[index])
    return point


def analyze(log, scenario=None, *, rtol: Optional[float] = None,
            atol: Optional[float] = None) -> Analysis:
    """
    Analyse a recorded log (see the module docstring).

    Parameters
    ----------
    log : RecordedLog
        From ``read_log``.
    scenario : Scenario, optional
        Plant and gains to use instead of the log's start parameters (parameter changes in the
        log still apply on top).
    rtol, atol : float, optional
        Tolerances the plant integrated with; default ``plant.rtol``/``plant.atol`` from the
        log's parameters, else the core ``Plant``'s defaults.

    Returns
    -------
    Analysis
        Verdict ``'decrease'``, ``'degraded'`` or ``'violated'`` and the figures.

    Raises
    ------
    AnalysisError
        If the log has too few states or no usable parameters and no scenario is given.

    """
    # Values beyond the floating-point range of V overflow (inf, NaN): reported once below,
    # not as NumPy warnings.
    with np.errstate(over='ignore', invalid='ignore', divide='ignore'):
        return _analyze(log, scenario, rtol, atol)


def _analyze(log, scenario, rtol: Optional[float], atol: Optional[float]) -> Analysis:
    states = log.states
    n = len(states)
    if n < 2:
        raise AnalysisError(f'{log.path}: only {n} usable state(s); the analysis needs 2')
    warnings = list(log.warnings)
    values = log.parameters.initial
    plant, gains, source = _initial_parameters(values, scenario)
    rtol = _float_parameter(values, 'plant.rtol', DEFAULT_RTOL) if rtol is None else rtol
    atol = _float_parameter(values, 'plant.atol', DEFAULT_ATOL) if atol is None else atol
    mode = values.get('plant.mode')
    mode = mode if isinstance(mode, str) else None
    realtime = mode == 'realtime'
    segments = _segments(log, plant, gains, warnings)

    counts = {'applied': 0, 'exact': 0, 'held': 0, 'law': 0, 'window': 0}
    period = float(np.median(np.diff(states.t)))
    held = _Held()
    applied = log.applied
    recorded = _recorded_forces(states.stamp_ns, applied)
    ticks = [_analyse_segment(segment, states, log.commands, realtime, held, rtol, atol,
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
    elif len(log.commands) == 0:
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
    loop = _loop_figures(applied, counts, n - len(segments), values, period, realtime)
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
        timeout = _float_parameter(values, 'plant.command_timeout', DEFAULT_COMMAND_TIMEOUT)
        if len(log.applied):
            outages = applied_outages(states, log.applied, timeout)
        else:
            outages = command_outages(states, log.commands, timeout)

    first = segments[0]
    step = np.diff(t)
    params = {
        'source': source, 'mode': mode, 'plant': first.plant.to_dict(),
        'controller': first.gains.to_dict(),
        'rate_hz': _float_parameter(values, 'plant.rate_hz', float('nan')),
        'sample_period': float(np.median(step)) if step.size else None,
        'integrator_rtol': rtol, 'integrator_atol': atol,
        'stability': [{'condition': c.expression, 'equation': c.equation, 'value': c.value,
                       'holds': c.holds}
                      for c in stability_conditions(first.plant, first.gains)],
        'changes': [{'t_log': c.t_log, 'node': c.node, 'name': c.name, 'value': c.value}
                    for c in log.parameters.changes],
    }
    log_json = {
        'path': log.path, 'profile': log.profile, 'library': log.library,
        'truncated': log.truncated, 'counts': dict(log.counts),
        'commands': len(log.commands), 'held_force': dict(counts),
        'decode': {topic: vars(stats) for topic, stats in log.decode.items()},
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


def _runs(flags: np.ndarray) -> List[Tuple[int, int]]:
    """Return ``(first, stop)`` of every run of True in ``flags``, in order."""
    if not np.any(flags):
        return []
    change = np.diff(flags.astype(np.int8))
    starts = np.flatnonzero(change == 1) + 1
    ends = np.flatnonzero(change == -1) + 1
    if flags[0]:
        starts = np.concatenate([[0], starts])
    if flags[-1]:
        ends = np.concatenate([ends, [flags.size]])
    return list(zip(starts.tolist(), ends.tolist()))


def command_outages(states, commands, timeout: float) -> List[Dict[str, object]]:
    """
    Return the times a realtime plant held f = 0 because the controller had gone silent.

    The plant's rule, on the recorder's receive times (wall clock, within a millisecond of the
    plant's): the tick after state k holds 0 if the newest command received before state k+1
    came more than ``timeout`` before state k was published (or none came yet). A stall of the
    plant itself, during which no state went out, is not silence: the command answering the
    last state before it is held. Each outage is ``t_start`` (the stamp of the last command
    before it, or of the first state), ``t_end`` (the stamp of the state from which commands
    were held again, or of the last state: ``ongoing``), both simulation time [s],
    ``duration`` = t_end - t_start, ``wall_s`` (the longest silence, receive time [s]),
    ``ticks`` (held at 0) and ``command_timeout``.
    """
    n = len(states)
    if n < 2:
        return []
    timeout_ns = int(round(timeout * 1e9))
    order = np.argsort(commands.log_time_ns, kind='stable')
    received = commands.log_time_ns[order]
    answered = commands.stamp_ns[order]
    published = states.log_time_ns
    newest = np.searchsorted(received, published[1:], side='left') - 1
    heard = np.where(newest >= 0, received[np.maximum(newest, 0)], published[0])
    silence = published[:-1] - heard
    stale = (silence > timeout_ns) | (newest < 0)
    outages = []
    for first, stop in _runs(stale):
        index = newest[first]
        start = int(answered[index]) if index >= 0 else int(states.stamp_ns[0])
        end = int(states.stamp_ns[stop])
        outages.append({
            't_start': start / 1e9, 't_end': end / 1e9, 'duration': (end - start) / 1e9,
            'wall_s': float(silence[first:stop].max()) / 1e9, 'ticks': int(stop - first),
            'command_timeout': timeout, 'ongoing': bool(stop == stale.size)})
    return outages


def applied_outages(states, applied, timeout: float) -> List[Dict[str, object]]:
    """
    Return the times a realtime plant held f = 0 for longer than ``timeout``, from its own word.

    ``/plant/applied`` says for every tick whether it held a fresh command; an outage is a run
    of ticks without one (stale or none) longer than ``timeout`` of simulation time. The same
    figures as ``command_outages``: ``t_start`` (the stamp of the state the last command held
    before it answers, or of the first tick), ``t_end`` (the tick from which a fresh command is
    held again, or the last one: ``ongoing``), ``duration``, ``wall_s`` (the recorder's receive
    times of the states at both ends), ``ticks`` and ``command_timeout``.
    """
    from impact_sim_ros.contract import APPLIED_FRESH
    held = applied.code != APPLIED_FRESH
    outages: List[Dict[str, object]] = []
    log_time = dict(zip(states.stamp_ns.tolist(), states.log_time_ns.tolist()))
    timeout_ns = int(round(timeout * 1e9))
    for first, stop in _runs(held):
        ongoing = stop == held.size
        end = int(states.stamp_ns[-1] if ongoing else applied.stamp_ns[stop])
        if end - int(applied.stamp_ns[first]) <= timeout_ns:
            continue  # a few ticks late, not a silent controller
        delay = applied.delay_s[first]
        start = int(applied.stamp_ns[first])
        if math.isfinite(delay):
            start -= int(round(delay * 1e9))
        wall = [log_time.get(stamp) for stamp in (start, end)]
        outages.append({
            't_start': start / 1e9, 't_end': end / 1e9, 'duration': (end - start) / 1e9,
            'wall_s': (wall[1] - wall[0] if None not in wall else end - start) / 1e9,
            'ticks': int(stop - first), 'command_timeout': timeout, 'ongoing': bool(ongoing)})
    return outages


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


def _counted(analysis: Analysis) -> np.ndarray:
    """Return the ticks (at t[k+1]) the hold figures sum over (see ``_hold_figures``)."""
    return (np.isfinite(analysis.excess) & np.isfinite(analysis.mismatch)
            & np.isfinite(analysis.dissipated) & np.isfinite(analysis.tolerances))


def hold_curves(analysis: Analysis) -> Sequence[Tuple[str, np.ndarray]]:
    """
    Curves of the hold panel: the running sums of the hold work M_k and of the dissipation.

    With the dissipation's ``DEGRADED_SHARE``: a hold work above that line at the end is a
    degraded loop.
    """
    counted = _counted(analysis)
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
