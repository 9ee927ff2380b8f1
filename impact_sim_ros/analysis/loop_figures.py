"""
The ``loop`` figures of a recorded run, and the times the controller fell silent.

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
"""

import math
from typing import Dict, List, Optional, Tuple

from impact_sim_ros.contract import (
    APPLIED_FRESH, APPLIED_NONE, APPLIED_STALE, APPLIED_TOPIC)
import numpy as np

# A loop whose held force's mismatch work exceeds this share of the dissipation is degraded;
# a healthy one (delay <= 2 ticks) stays below HEALTHY_SHARE (module docstring).
DEGRADED_SHARE = 0.25
HEALTHY_SHARE = 0.07


def _quantile(ordered: np.ndarray, q: float) -> Optional[float]:
    """Return the ``q`` quantile of sorted values by the plant's rule (``DelayWindow``)."""
    if not ordered.size:
        return None
    return float(ordered[min(ordered.size - 1, int(q * ordered.size))])


def _loop_figures(applied, counts: Dict[str, int], ticks: int, rate_hz: float, period: float,
                  realtime: bool) -> Dict[str, object]:
    """
    Return the command delay and freshness figures of the ``loop`` section.

    From ``/plant/applied`` if the log has it (every message, one per tick the plant ran), else
    for a lockstep log from the exact command matches (delay 0), else (a realtime log recorded
    before the topic) none.
    """
    rate = rate_hz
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


def counted_ticks(arrays) -> np.ndarray:
    """
    Return the ticks (at t[k+1]) the hold figures sum over: those checked, with finite terms.

    ``arrays`` has the per-tick ``excess``, ``mismatch``, ``dissipated`` and ``tolerances``
    (``sampled_check.Joined``, ``report.Analysis``).
    """
    return (np.isfinite(arrays.excess) & np.isfinite(arrays.mismatch)
            & np.isfinite(arrays.dissipated) & np.isfinite(arrays.tolerances))


def _hold_figures(ticks, joined) -> Dict[str, object]:
    """
    Return the hold energy figures of the ``loop`` section (module docstring).

    Sums over the ticks checked (not the gaps, not where V is not finite): ``hold_work`` of
    M_k, ``dissipated`` of D_k, their ratio ``hold_share``, and V's net change within the
    segments, ``V_change``, which counts as growth (``V_grew``) beyond the sum of the check's
    tolerances (rounding, when the loop rests).
    """
    counted = counted_ticks(joined)
    mismatch, dissipated, tolerances = joined.mismatch, joined.dissipated, joined.tolerances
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


def loop_section(trajectory, counts: Dict[str, int], ticks, joined,
                 period: float) -> Tuple[Dict[str, object], List[str]]:
    """Return the ``loop`` section and why the loop is degraded (empty: it is not)."""
    loop = _loop_figures(trajectory.applied, counts, len(trajectory) - len(trajectory.segments),
                         trajectory.rate_hz, period, trajectory.realtime)
    loop.update(_hold_figures(ticks, joined))
    return loop, _degraded_reasons(loop)


def outages(trajectory) -> List[Dict[str, object]]:
    """Return the controller's outages of a realtime run (module docstring), else none."""
    if not trajectory.realtime:
        return []
    if len(trajectory.applied):
        return applied_outages(trajectory, trajectory.applied, trajectory.command_timeout)
    return command_outages(trajectory, trajectory.commands, trajectory.command_timeout)
