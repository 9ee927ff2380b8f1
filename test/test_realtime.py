"""The realtime loop's rules without ROS: newest state, freshness, the delay window."""

import math

from impact_sim_ros.contract import APPLIED_FRESH, APPLIED_NONE, APPLIED_STALE
from impact_sim_ros.model.loop import (
    Applied, Command, CommandFreshness, DelayWindow, max_delay_ns, newest_valid)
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
