"""
The digital loop's rules without ROS (``model.loop``).

Realtime: newest state, freshness, the delay window. Lockstep: the answer each tick holds with
a fixed delay of d ticks (``LockstepAnswers``).
"""

import math

from impact_sim_ros.contract import APPLIED_FRESH, APPLIED_NONE, APPLIED_STALE
from impact_sim_ros.errors import LoopError
from impact_sim_ros.model.loop import (
    Applied, Command, CommandFreshness, DelayWindow, held_force, LockstepAnswers, max_delay_ns,
    newest_valid)
import pytest

TICK = 1_000_000  # 1 kHz [ns]


def _parse(message: str) -> str:
    if message.startswith('bad'):
        raise ValueError(f'{message} breaks the contract')
    return message.upper()


@pytest.mark.parametrize('taken, answered, skipped, ignored', [
    ([], None, 0, []),
    (['a'], 'A', 0, []),
    (['a', 'b', 'c'], 'C', 2, []),
    # The newest valid one; the invalid newer ones are ignored, the older ones skipped unread.
    (['bad1', 'a', 'b', 'bad2', 'bad3'], 'B', 2, ['bad3', 'bad2']),
    (['bad1', 'bad2'], None, 0, ['bad2', 'bad1']),
])
def test_the_newest_valid_state_is_answered_and_the_rest_accounted(
        taken, answered, skipped, ignored):
    sample, count, errors = newest_valid(taken, _parse)
    assert (sample, count) == (answered, skipped)
    assert [str(error).split()[0] for error in errors] == ignored
    # Every message taken is answered, skipped or ignored.
    assert (sample is not None) + count + len(errors) == len(taken)


def test_a_fresh_command_is_held_until_it_is_older_than_the_bound():
    rule = CommandFreshness(max_delay_ns(0.005))
    assert rule.apply(0) == Applied(0.0, None, APPLIED_NONE)
    assert rule.offer(Command(0, 2.5), published_ns=0)
    for tick in range(6):
        assert rule.apply(tick * TICK) == Applied(2.5, tick * TICK, APPLIED_FRESH)
    # 6 ticks after its state: stale, f = 0, the delay still reported.
    assert rule.apply(6 * TICK) == Applied(0.0, 6 * TICK, APPLIED_STALE)
    assert rule.apply(6 * TICK).delay_s == pytest.approx(0.006)
    # A newer answer makes it fresh again.
    assert rule.offer(Command(5 * TICK, -1.0), published_ns=6 * TICK)
    assert rule.apply(6 * TICK) == Applied(-1.0, TICK, APPLIED_FRESH)


def test_the_bound_is_inclusive_to_the_nanosecond():
    rule = CommandFreshness(max_delay_ns(0.002))
    rule.offer(Command(0, 1.0), published_ns=0)
    assert rule.apply(2_000_000).code == APPLIED_FRESH
    assert rule.apply(2_000_001).code == APPLIED_STALE


@pytest.mark.parametrize('stamp, published, reason', [
    (5 * TICK, 4 * TICK, 'answers a state not published yet'),
    (2 * TICK, 9 * TICK, 'older than the command held'),
])
def test_commands_the_plant_cannot_use_are_refused(stamp, published, reason):
    rule = CommandFreshness(max_delay_ns(0.005))
    assert rule.offer(Command(3 * TICK, 1.0), published_ns=3 * TICK)
    assert not rule.offer(Command(stamp, 7.0), published_ns=published), reason
    assert rule.held == Command(3 * TICK, 1.0)


def test_commands_from_before_a_reset_never_count():
    rule = CommandFreshness(max_delay_ns(0.005))
    rule.offer(Command(10 * TICK, 1.0), published_ns=10 * TICK)
    rule.restart(10 * TICK + 1)
    assert rule.apply(10 * TICK) == Applied(0.0, None, APPLIED_NONE)
    assert not rule.offer(Command(10 * TICK, 1.0), published_ns=10 * TICK)
    assert rule.offer(Command(11 * TICK, 2.0), published_ns=11 * TICK)
    assert rule.apply(11 * TICK).force == 2.0


def test_a_late_tick_burst_goes_stale_past_the_bound():
    # The plant stalled 10 ticks and integrates them at once with the newest command: only
    # those within max_command_delay of its state hold it.
    rule = CommandFreshness(max_delay_ns(0.003))
    rule.offer(Command(20 * TICK, 4.0), published_ns=20 * TICK)
    codes = [rule.apply((20 + k) * TICK).code for k in range(10)]
    assert codes == [APPLIED_FRESH] * 4 + [APPLIED_STALE] * 6


def test_the_delay_window_reports_quantiles_and_counts_then_starts_anew():
    window = DelayWindow()
    for delay in range(100):
        window.add(Applied(1.0, delay * TICK, APPLIED_FRESH))
    window.add(Applied(0.0, 200 * TICK, APPLIED_STALE))
    window.add(Applied(0.0, None, APPLIED_NONE))
    report = window.report()
    assert report['command_delay_p50_s'] == pytest.approx(0.050)
    assert report['command_delay_p99_s'] == pytest.approx(0.099)
    assert report['command_delay_max_s'] == pytest.approx(0.200)
    assert (report['window_ticks'], report['window_fresh_ticks'], report['window_stale_ticks'],
            report['window_no_command_ticks']) == (102, 100, 1, 1)
    assert report['fresh_share'] == pytest.approx(100 / 102)
    empty = window.report()
    assert empty['window_ticks'] == 0 and math.isnan(empty['command_delay_p50_s'])
    assert math.isnan(empty['fresh_share'])


# -- lockstep with a fixed delay ---------------------------------------------------------------


def _law(tick: int) -> float:
    """Return the controller's answer to the state of ``tick`` in these tests [N]."""
    return 1.0 + 0.5 * tick


def _run_lockstep(rule: LockstepAnswers, ticks: int, first_tick: int = 0) -> list:
    """
    Step ``ticks`` ticks the way the plant node does, answering each state once it is sent.

    The controller answers every state in order, one step behind (the answer to a state comes
    after the plant published it): so the plant steps d ticks at once, then one per answer.
    Return what each tick held.
    """
    held = []
    tick = first_tick
    rule.publish(tick * TICK, f'state {tick}')
    answered = first_tick
    while len(held) < ticks:
        applied = rule.held(tick * TICK)
        if applied is None:
            assert rule.awaited_ns == answered * TICK
            assert rule.offer(Command(answered * TICK, _law(answered - first_tick)))
            answered += 1
            continue
        held.append(applied)
        rule.stepped()
        tick += 1
        rule.publish(tick * TICK, f'state {tick}')
    return held


@pytest.mark.parametrize('delay', [0, 1, 3])
def test_each_tick_holds_zero_then_the_answer_to_the_state_d_ticks_back(delay):
    held = _run_lockstep(LockstepAnswers(delay), 12)
    laws = [_law(tick) for tick in range(12)]
    assert [applied.force for applied in held] == [held_force(laws, k, delay) for k in range(12)]
    assert held[:delay] == [Applied(0.0, None, APPLIED_NONE)] * delay
    # Delay 0 is plain lockstep: each tick holds its own state's answer, delay 0, fresh.
    assert held[delay:] == [Applied(_law(k - delay), delay * TICK, APPLIED_FRESH)
                            for k in range(delay, 12)]


def test_the_plant_runs_d_states_ahead_of_the_controller():
    rule = LockstepAnswers(3)
    rule.publish(0, 'state 0')
    for tick in range(3):
        assert rule.held(tick * TICK) == Applied(0.0, None, APPLIED_NONE)
        rule.stepped()
        rule.publish((tick + 1) * TICK, f'state {tick + 1}')
    # Tick 3 needs the answer to state 0: the plant waits, with states 0-3 unanswered.
    assert rule.held(3 * TICK) is None and rule.awaited_ns == 0
    assert rule.waiting() == ['state 0', 'state 1', 'state 2', 'state 3']
    # What went out before a given state (a resume re-sends only those, not what it sends).
    assert rule.waiting(before=2) == ['state 0', 'state 1']
    assert rule.offer(Command(0, 2.0)) and rule.waiting() == ['state 1', 'state 2', 'state 3']
    # An answer that comes before its tick needs it is kept for that tick.
    assert rule.offer(Command(TICK, 3.0))
    assert rule.held(3 * TICK) == Applied(2.0, 3 * TICK, APPLIED_FRESH)
    rule.stepped()
    rule.publish(4 * TICK, 'state 4')
    assert rule.held(4 * TICK) == Applied(3.0, 3 * TICK, APPLIED_FRESH)
    rule.stepped()
    rule.publish(5 * TICK, 'state 5')
    assert rule.held(5 * TICK) is None and rule.awaited_ns == 2 * TICK


def test_a_restart_counts_the_ticks_afresh_and_ignores_the_old_answers():
    rule = LockstepAnswers(2)
    _run_lockstep(rule, 5)  # ticks 0-4 stepped, state 5 sent, states 3-5 unanswered
    rule.restart()
    assert rule.newest_ns is None and rule.waiting() == []
    assert not rule.offer(Command(3 * TICK, 9.0)), 'an answer from before the reset counts'
    # After the restart the initial state takes the next stamp: f = 0 for 2 ticks again.
    held = _run_lockstep(rule, 4, first_tick=6)
    assert [applied.code for applied in held] == [APPLIED_NONE] * 2 + [APPLIED_FRESH] * 2
    assert [applied.force for applied in held] == [0.0, 0.0, _law(0), _law(1)]


def test_an_answer_twice_is_ignored_and_a_skipped_state_is_a_clear_error():
    rule = LockstepAnswers(2)
    _run_lockstep(rule, 3)  # state 3 sent; states 1-3 unanswered, tick 3 needs state 1's
    assert not rule.offer(Command(0, 1.0)), 'a second answer to state 0 counts'
    # The newest-state controller answers state 3 and never 1: no hang, an error.
    with pytest.raises(LoopError, match=r'answered the state stamped 0\.003000 s before the '
                       r'state stamped 0\.001000 s.*delay_ticks = 2.*answer_every_state:=true'):
        rule.offer(Command(3 * TICK, 4.0))


@pytest.mark.parametrize('delay', [-1, 1.0, True, '2'])
def test_a_delay_that_is_no_whole_number_of_ticks_is_refused(delay):
    with pytest.raises(ValueError, match=r'delay = .* must be a whole number of ticks >= 0'):
        LockstepAnswers(delay)
