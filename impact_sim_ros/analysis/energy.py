"""
Where V's energy goes and where V ends: the energy balance of each segment, convergence.

Energy balance
--------------
``residual_k = dV_k + T_k[D] - M_k`` with ``T_k`` the trapezoid over the tick, the contact
terms only over the part of the tick in contact (the crossing interpolated linearly). Its
running sum compared with V(0) of the segment is ``max_residual_rel``; it is the quadrature
error of the passive dissipation and shrinks as h^2. A tick where contact ends by the velocity
condition (u > 0 at both samples) drops the Hertz term of V at once (Appendix 2); its residual is
reported as ``jump_loss`` and left out of the running sum.

Convergence: V(end)/V(0), when V settles below ``SETTLE_FRACTION`` V(0), whether the last contact
is permanent and, for xd != 0, the final contact force against the equilibrium's.
"""

from typing import Dict, List, Sequence, Tuple

from impact_sim_ros.analysis.decrease import SETTLE_FRACTION, settle_time
from impact_sim_ros.analysis.sampled_check import Joined
from impact_sim_ros.model.lyapunov import equilibrium
import numpy as np


def energy_balance(trajectory, ticks: Sequence, joined: Joined,
                   gaps: int) -> Tuple[Dict[str, object], List[Dict[str, object]]]:
    """
    Return the ``energy_balance`` section and the ``segments`` entries (module docstring).

    Per segment the running sum of the residuals against the segment's V(0); ``gaps`` is the
    number of ticks not checked for a gap in the stamps.
    """
    t, V = trajectory.t, joined.V
    segment_json = []
    worst_balance = (0.0, None)
    jump_loss = 0.0
    for segment, tick in zip(trajectory.segments, ticks):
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
        seg_violations = int(np.count_nonzero(joined.violated[segment.start:segment.stop]))
        segment_json.append({
            'index': segment.index, 't_start': segment.t_start, 't_end': segment.t_end,
            'samples': segment.stop - segment.start, 'changes': list(segment.changes),
            'plant': segment.plant.to_dict(), 'controller': segment.gains.to_dict(),
            'verdict': 'violated' if (seg_violations or not tick.lyapunov_ok) else 'decrease',
            'V0': float(tick.V[0]), 'V_end': float(tick.V[-1]), 'violations': seg_violations,
            'max_residual_rel': relative})
    balance = {
        'max_residual_rel': worst_balance[0], 't_max_residual': worst_balance[1],
        'dissipated': float(np.nansum(joined.dissipated)),
        'sampling_work': float(np.nansum(joined.mismatch)),
        'V_drop': float(V[0] - V[-1]) if np.isfinite(V[0] - V[-1]) else None,
        'jump_loss': jump_loss, 'gaps': gaps,
        'jumps_down': [float(x) for x in t[joined.jump_down]],
        'jumps_up': [float(x) for x in t[joined.jump_up]],
    }
    return balance, segment_json


def convergence(trajectory, V: np.ndarray, impacts: Sequence) -> Dict[str, object]:
    """Return the ``convergence`` section (module docstring)."""
    V0, V_end = float(V[0]), float(V[-1])
    permanent = impacts[-1].t_start if impacts and impacts[-1].ongoing else None
    figures: Dict[str, object] = {
        'V_ratio': V_end / V0 if V0 > 0.0 else None, 'settled_at': settle_time(trajectory.t, V),
        'settle_fraction': SETTLE_FRACTION, 'last_contact_ongoing': permanent is not None,
        'permanent_contact_since': permanent, 'final_force': None}
    last = trajectory.segments[-1]
    if last.gains.xd != 0.0:
        try:
            rest = equilibrium(last.plant, last.gains)
            fw_end = float(trajectory.fw[-1])
            figures['final_force'] = {
                'fw_end': fw_end, 'fw_equilibrium': rest.fw,
                'rel_error': abs(fw_end - rest.fw) / rest.fw if rest.fw > 0.0 else None,
                'x1_end': float(trajectory.x1[-1]), 'x1_equilibrium': rest.x1}
        except ValueError:
            pass
    return figures
