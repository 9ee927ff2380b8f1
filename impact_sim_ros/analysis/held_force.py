"""
The force held in each tick of a recorded run: recorded, matched, or one of the candidates.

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
"""

from dataclasses import dataclass
import math
from typing import Dict, List

from impact_sim_ros.contract import APPLIED_TOPIC
import numpy as np

# Realtime logs: the plant and the recorder receive a command at (nearly) the same time; the
# recorder's receive time (the log time) may lag the plant's by at most this [s].
RECEIPT_MARGIN = 0.005
# Realtime check: commands tried one by one before the rest of a tick's candidates at once, and
# the newest candidates tried for the force reported.
_SCAN_AHEAD = 32
_REPORT_DEPTH = 8


def lockstep_forces(stamp_ns: np.ndarray, commands, law: np.ndarray, counts: Dict[str, int],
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
class RealtimeProgress:
    """What the realtime check carries from one segment to the next."""

    # The earliest command the plant can still hold (index into the log's commands): the
    # plant holds commands in the order it receives them, which is their stamp order.
    earliest: int = 0


def newest_receivable(stamp_ns: np.ndarray, log_time_ns: np.ndarray, commands) -> np.ndarray:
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


def realtime_forces(excess0: np.ndarray, dx1: np.ndarray, tolerance: np.ndarray,
                    newest: np.ndarray, force: np.ndarray, residual0: np.ndarray,
                    held: RealtimeProgress) -> np.ndarray:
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


def recorded_forces(stamp_ns: np.ndarray, applied) -> np.ndarray:
    """Return, per state, the force the applied message stamped with it held (NaN: none)."""
    forces = np.full(stamp_ns.size, np.nan)
    if len(applied):
        index = np.minimum(np.searchsorted(applied.stamp_ns, stamp_ns), len(applied) - 1)
        match = applied.stamp_ns[index] == stamp_ns
        forces[match] = applied.f[index[match]]
    return forces


def held_force_counts() -> Dict[str, int]:
    """Return the counts of the ticks by how their held force was found, all 0."""
    return {'applied': 0, 'exact': 0, 'held': 0, 'law': 0, 'window': 0}


def held_force_warnings(trajectory, counts: Dict[str, int]) -> List[str]:
    """Return the warnings on the ticks whose held force the log does not record."""
    warnings = []
    if len(trajectory.applied):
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
    if trajectory.realtime and not len(trajectory.applied):
        warnings.append(f'realtime log without {APPLIED_TOPIC} (recorded before the plant '
                        'published the force it held): the held force is not recorded; the '
                        'check accepts 0 or any command the plant can have held in the tick '
                        '(one it had received, in the order it received them); no command '
                        'delay figures, and the hold share is an estimate from the forces that '
                        'check reports')
    return warnings
