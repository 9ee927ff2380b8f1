"""The plant loop's period histogram and counters (ros/loop_statistics.py), without rclpy.init."""

from impact_sim_ros.ros.loop_statistics import (
    ERROR, LoopStatistics, OK, plant_status, RunPeriods, WARN)
import numpy as np
import pytest


@pytest.mark.parametrize('q', [0.5, 0.9, 0.99])
def test_run_quantiles_are_within_half_a_percent(q):
    periods = np.random.default_rng(5).lognormal(np.log(1e-3), 0.3, 20000)
    run = RunPeriods()
    for period in periods:
        run.add(float(period))
    exact = np.sort(periods)[int(q * len(periods))]
    assert run.quantile(q) == pytest.approx(exact, rel=0.005)
    assert run.max == periods.max()


def test_an_empty_run_reports_zero():
    assert RunPeriods().quantile(0.99) == 0.0


def test_periods_count_for_the_run_from_the_first_tick():
    stats = LoopStatistics()
    stats.periods.append(0.5)
    assert stats.periods.run.count == 0 and stats.run_wall_time == 0.0
    stats.ticks = 1
    stats.periods.append(0.001)
    stats.ticks = 2
    assert stats.periods.run.count == 1 and len(stats.periods) == 2
    assert stats.ticks == 2 and stats.run_wall_time >= 0.0


FRESH = {'window_ticks': 1000, 'fresh_share': 1.0}


@pytest.mark.parametrize('kwargs, level, message', [
    ({}, OK, 'running'),
    ({'failed': True}, ERROR, 'running'),
    ({'silent': True}, WARN, 'running; no command for 0.250 s: holding f = 0'),
    ({'silent': True, 'realtime': False}, OK, 'running'),
    ({'status': 'waiting for a controller'}, WARN, 'waiting for a controller'),
    ({'delays': {'window_ticks': 1000, 'fresh_share': 0.5}}, WARN,
     'running; only 50 % of the ticks held a fresh command (max_command_delay 0.005 s)'),
    ({'delays': {'window_ticks': 0, 'fresh_share': 0.0}}, OK, 'running'),
    ({'behind': 0.2}, WARN, 'running; 0.200 s behind the wall clock'),
])
def test_plant_status_levels(kwargs, level, message):
    arguments = {'status': 'running', 'failed': False, 'realtime': True, 'silent': False,
                 'silence': 0.25, 'delays': FRESH, 'max_delay': 0.005, 'behind': 0.0}
    arguments.update(kwargs)
    status = arguments.pop('status')
    assert plant_status(status, **arguments) == (level, message)


def test_a_window_reports_its_rate_and_periods_and_starts_afresh():
    stats = LoopStatistics()
    stats.window_start = 10.0
    stats.window_ticks = 500
    for period in (0.001, 0.002, 0.003, 0.004):
        stats.periods.append(period)
    window = stats.take_window(10.5)
    assert window == {'achieved_rate_hz': 1000.0, 'period_p50_s': 0.003,
                      'period_p99_s': 0.004, 'period_max_s': 0.004}
    assert stats.take_window(11.5)['period_max_s'] == 0.0
